//! The status every role publishes on `status/<role>/<id>` each second and answers on query:
//! typed here, once, for the roles that write them and for `train`, `monitor` and the tests that
//! read them. JSON, readable with stock zenoh tools; each carries `"v"` ([`JSON_VERSION`]) and
//! `"role"`, which [`RoleStatus::parse`] checks before it reads the rest.

use crate::keys::Role;
use crate::messages::{JSON_VERSION, JsonError};
use crate::wire::WireStats;
use serde::{Deserialize, Deserializer, Serialize};
use std::collections::BTreeMap;

/// `status/actor/<id>`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActorStatus {
    pub v: u32,
    pub role: Role,
    pub id: u32,
    pub envs: usize,
    /// Environment steps this actor took.
    pub env_steps: u64,
    /// Environment steps of all actors together, as this actor last heard (ε follows it).
    pub global_env_steps: u64,
    pub steps_per_sec: f64,
    pub episodes: u64,
    /// Success rate over this actor's last 100 episodes.
    pub recent_success_rate: f64,
    pub recent_return: f64,
    pub epsilon: f64,
    /// Version of the weights it acts with (0: none yet, actions are random).
    pub policy_version: u64,
    pub weights_received: u64,
    pub rejected_weights: u64,
    /// Pace signals (`replay/flow`) that did not parse.
    #[serde(default)]
    pub rejected_flow: u64,
    /// Acknowledgement messages that did not decode.
    #[serde(default)]
    pub rejected_acks: u64,
    pub transitions_sent: u64,
    pub batches_sent: u64,
    /// Batches waiting for a replay service.
    pub outbox_batches: usize,
    /// Batches sent and not yet acknowledged as received (at least once; 0 at most once).
    #[serde(default)]
    pub unacked_batches: usize,
    /// Times the actor went back to resend from the last acknowledged batch (an ack late, a
    /// replay service restarted).
    #[serde(default)]
    pub resends: u64,
    /// Batches dropped from a full outbox.
    pub dropped_batches: u64,
    pub replay_alive: bool,
    pub paused_for_replay_ms: u64,
    /// Where the loop's time went since the actor started.
    pub time: ActorTimes,
    pub t_ms: u64,
}

/// An actor loop's time by part, milliseconds since it started.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorTimes {
    /// Stepping the environments: physics, reward and rendering the cameras.
    pub render_ms: f64,
    /// The encoder, on every new frame.
    pub encode_ms: f64,
    /// One lane's cameras rendering while the other lane's frames are encoded (`actor.lanes`).
    #[serde(default)]
    pub overlap_ms: f64,
    /// Choosing the actions (the Q-network and ε) and building the transitions.
    pub act_ms: f64,
    /// Publishing transitions, episode summaries and status; taking in weights.
    pub publish_ms: f64,
    /// Waiting for the replay service's rate limiter.
    pub paused_ms: f64,
    /// All of the loop.
    pub total_ms: f64,
}

impl ActorStatus {
    pub fn new(id: u32, envs: usize) -> ActorStatus {
        ActorStatus {
            v: JSON_VERSION,
            role: Role::Actor,
            id,
            envs,
            env_steps: 0,
            global_env_steps: 0,
            steps_per_sec: 0.0,
            episodes: 0,
            recent_success_rate: 0.0,
            recent_return: 0.0,
            epsilon: 0.0,
            policy_version: 0,
            weights_received: 0,
            rejected_weights: 0,
            rejected_flow: 0,
            rejected_acks: 0,
            transitions_sent: 0,
            batches_sent: 0,
            outbox_batches: 0,
            unacked_batches: 0,
            resends: 0,
            dropped_batches: 0,
            replay_alive: false,
            paused_for_replay_ms: 0,
            time: ActorTimes::default(),
            t_ms: 0,
        }
    }
}

/// The replay table's counters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TableStats {
    pub size: usize,
    pub capacity: usize,
    pub prioritized: bool,
    /// Items inserted since the table was created (across restarts).
    pub inserts: u64,
    /// Items sampled, counting every item of every batch.
    pub samples: u64,
    pub sampled_batches: u64,
    /// Items removed to make room.
    pub evictions: u64,
    /// Key of the oldest item held.
    pub oldest_key: Option<u64>,
    /// Key of the newest item held.
    pub newest_key: Option<u64>,
    /// `samples_per_insert * inserts - samples`: samples the inserts so far pay for and that
    /// have not been spent.
    pub rate_diff: f64,
    /// Priority given to new items: the largest seen so far.
    pub max_priority: f64,
    /// Importance-sampling exponent of the next batch.
    pub beta: f64,
    /// Priority updates for keys no longer (or never) in the table.
    pub stale_priority_updates: u64,
    /// Priority updates refused because the priority was NaN or infinite.
    pub non_finite_priorities: u64,
}

/// One actor's delivery record at the replay service (sequence numbers: `sequence`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorRecord {
    pub last_sequence: u64,
    pub incarnation: u64,
    pub batches: u64,
    pub transitions: u64,
    /// Messages missing between consecutive ones (counted by sequence number).
    pub gaps: u64,
    /// Messages seen twice (dropped).
    pub duplicates: u64,
    pub restarts: u64,
    /// Newest weights version that chose an action in this actor's transitions.
    pub max_policy_version: u64,
    /// Which sequence counters the gaps were: inclusive ranges `[first, last]` within an
    /// incarnation, the newest [`MISSING_RANGES_KEPT`].
    #[serde(default)]
    pub missing: Vec<[u64; 2]>,
    /// Batches of an acknowledged sender refused because one before them had not arrived
    /// (the sender resends from the gap); none is lost.
    #[serde(default)]
    pub out_of_order: u64,
    /// Whether its batches come acknowledged (at least once, in order).
    #[serde(default)]
    pub acked: bool,
}

/// Missing-sequence ranges an [`ActorRecord`] keeps.
pub const MISSING_RANGES_KEPT: usize = 32;

impl ActorRecord {
    /// Counts the counters `first..=last` as missing.
    pub fn note_missing(&mut self, first: u64, last: u64) {
        self.gaps += last - first + 1;
        if self.missing.len() == MISSING_RANGES_KEPT {
            self.missing.remove(0);
        }
        self.missing.push([first, last]);
    }
}

/// The replay service's snapshots since it started, and whether everything it accepted is on
/// disk. A snapshot is written on a thread of its own: serving pauses only while the table is
/// copied (`pause_ms`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SnapshotStats {
    /// Snapshots written.
    pub taken: u64,
    /// How long the last one took from start to on disk, and the longest, in milliseconds.
    pub last_ms: f64,
    pub max_ms: f64,
    /// Bytes of the last one.
    pub last_bytes: u64,
    /// The longest the serving thread paused for one (copying the table), in milliseconds.
    #[serde(default)]
    pub pause_ms_max: f64,
    /// Snapshots that could not be written (each is tried again), and the last reason.
    #[serde(default)]
    pub failed: u64,
    #[serde(default)]
    pub last_error: Option<String>,
    /// Accepted batches that are on no disk (appending to the log failed; a snapshot brings
    /// them back): 0 while a crash would lose nothing accepted.
    #[serde(default)]
    pub unlogged_batches: u64,
}

/// `status/replay/<id>`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplayStatus {
    pub v: u32,
    pub role: Role,
    pub id: String,
    pub table: TableStats,
    /// Transitions accepted since the run began: the global environment-step count.
    pub env_steps: u64,
    pub inserts_per_sec: f64,
    pub samples_per_sec: f64,
    pub batches_served: u64,
    /// Batches held back by the rate limiter.
    pub pending_batches: usize,
    /// Sample queries waiting for the rate limiter.
    pub waiting_queries: usize,
    /// Sample queries dropped unanswered after waiting too long.
    pub dropped_queries: u64,
    pub insert_blocked: bool,
    pub actors: BTreeMap<u32, ActorRecord>,
    pub rejected: WireStats,
    pub memory_bytes: u64,
    /// Absent in statuses of services from before it.
    #[serde(default)]
    pub snapshots: SnapshotStats,
    pub t_ms: u64,
}

impl ReplayStatus {
    /// Messages missing from every actor together.
    pub fn gaps(&self) -> u64 {
        self.actors.values().map(|a| a.gaps).sum()
    }
}

/// `status/learner/<id>`. Floats that can stop being finite (a diverged loss, the Q bound of
/// γ = 1) are written as `null` and read back as NaN or infinity.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnerStatus {
    pub v: u32,
    pub role: Role,
    pub id: String,
    pub updates: u64,
    pub updates_per_sec: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub loss: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub mean_q: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub max_q: f64,
    /// The largest Q a return can have, `(1 + novelty bonus) / (1 − γ)` (null for γ = 1).
    #[serde(deserialize_with = "infinite_if_null")]
    pub q_bound: f64,
    /// The last second's max Q was more than the divergence margin above `q_bound`.
    pub q_diverged: bool,
    /// Learner weights version minus the version that chose each sampled action (mean).
    #[serde(deserialize_with = "nan_if_null")]
    pub policy_lag: f64,
    pub weights_version: u64,
    pub checkpoints: u64,
    pub waiting_for_samples_ms: u64,
    /// Where the loop's time went since the learner started.
    pub time: LearnerTimes,
    pub rejected: WireStats,
    pub t_ms: u64,
}

/// A learner loop's time by part, milliseconds since it started.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerTimes {
    /// Getting batches (waiting for the replay service included).
    pub sample_ms: f64,
    /// DQN updates (and priority updates).
    pub update_ms: f64,
    /// Broadcasting weights.
    pub weights_ms: f64,
    /// Writing checkpoints.
    pub checkpoint_ms: f64,
    /// All of the loop.
    pub total_ms: f64,
}

impl LearnerStatus {
    pub fn new(id: &str) -> LearnerStatus {
        LearnerStatus {
            v: JSON_VERSION,
            role: Role::Learner,
            id: id.to_string(),
            updates: 0,
            updates_per_sec: 0.0,
            loss: 0.0,
            mean_q: 0.0,
            max_q: 0.0,
            q_bound: 0.0,
            q_diverged: false,
            policy_lag: 0.0,
            weights_version: 0,
            checkpoints: 0,
            waiting_for_samples_ms: 0,
            time: LearnerTimes::default(),
            rejected: WireStats::default(),
            t_ms: 0,
        }
    }
}

fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

fn infinite_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
}

/// Any role's status, as read off the network.
#[derive(Clone, Debug, PartialEq)]
pub enum RoleStatus {
    Actor(ActorStatus),
    Replay(ReplayStatus),
    Learner(LearnerStatus),
}

impl RoleStatus {
    /// Reads a status message: its version, then its role, then the role's own fields.
    pub fn parse(bytes: &[u8]) -> Result<RoleStatus, JsonError> {
        #[derive(Deserialize)]
        struct Head {
            v: u32,
            role: Role,
        }
        let head: Head = serde_json::from_slice(bytes)?;
        if head.v != JSON_VERSION {
            return Err(JsonError::Version { found: head.v });
        }
        Ok(match head.role {
            Role::Actor => RoleStatus::Actor(serde_json::from_slice(bytes)?),
            Role::Replay => RoleStatus::Replay(serde_json::from_slice(bytes)?),
            Role::Learner => RoleStatus::Learner(serde_json::from_slice(bytes)?),
            Role::Trainer | Role::Monitor => return Err(JsonError::Role(head.role)),
        })
    }

    pub fn role(&self) -> Role {
        match self {
            RoleStatus::Actor(_) => Role::Actor,
            RoleStatus::Replay(_) => Role::Replay,
            RoleStatus::Learner(_) => Role::Learner,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_status_round_trips_and_is_told_apart_by_its_role() {
        let mut actor = ActorStatus::new(3, 8);
        actor.env_steps = 1200;
        actor.epsilon = 0.5;
        let bytes = serde_json::to_vec(&actor).unwrap();
        assert_eq!(RoleStatus::parse(&bytes).unwrap(), RoleStatus::Actor(actor));

        let mut learner = LearnerStatus::new("0");
        learner.updates = 77;
        learner.loss = f64::NAN;
        learner.q_bound = f64::INFINITY;
        let text = serde_json::to_string(&learner).unwrap();
        assert!(text.contains(r#""role":"learner""#), "{text}");
        assert!(text.contains(r#""loss":null"#), "{text}");
        let RoleStatus::Learner(back) = RoleStatus::parse(text.as_bytes()).unwrap() else {
            panic!("not a learner status");
        };
        assert_eq!(back.updates, 77);
        assert!(back.loss.is_nan());
        assert_eq!(back.q_bound, f64::INFINITY);

        let mut actors = BTreeMap::new();
        actors.insert(
            7,
            ActorRecord {
                gaps: 2,
                ..ActorRecord::default()
            },
        );
        let replay = ReplayStatus {
            v: JSON_VERSION,
            role: Role::Replay,
            id: "0".into(),
            table: TableStats {
                size: 5,
                capacity: 10,
                prioritized: false,
                inserts: 5,
                samples: 0,
                sampled_batches: 0,
                evictions: 0,
                oldest_key: Some(0),
                newest_key: Some(4),
                rate_diff: 0.0,
                max_priority: 1.0,
                beta: 0.4,
                stale_priority_updates: 0,
                non_finite_priorities: 0,
            },
            env_steps: 5,
            inserts_per_sec: 1.0,
            samples_per_sec: 0.0,
            batches_served: 0,
            pending_batches: 0,
            waiting_queries: 0,
            dropped_queries: 0,
            insert_blocked: false,
            actors,
            rejected: WireStats::default(),
            memory_bytes: 1 << 20,
            snapshots: SnapshotStats {
                taken: 3,
                last_ms: 12.5,
                max_ms: 40.0,
                last_bytes: 4 << 20,
                pause_ms_max: 3.5,
                failed: 1,
                last_error: Some("snapshot.bin.tmp: No space left on device".into()),
                unlogged_batches: 2,
            },
            t_ms: 9,
        };
        let bytes = serde_json::to_vec(&replay).unwrap();
        let RoleStatus::Replay(back) = RoleStatus::parse(&bytes).unwrap() else {
            panic!("not a replay status");
        };
        assert_eq!(back.gaps(), 2);
        assert_eq!(back, replay);
    }

    #[test]
    fn other_versions_roles_and_missing_fields_are_refused() {
        let actor = serde_json::to_value(ActorStatus::new(1, 2)).unwrap();
        let mut old = actor.clone();
        old["v"] = 0.into();
        assert!(matches!(
            RoleStatus::parse(old.to_string().as_bytes()),
            Err(JsonError::Version { found: 0 })
        ));
        let mut monitor = actor.clone();
        monitor["role"] = "monitor".into();
        assert!(matches!(
            RoleStatus::parse(monitor.to_string().as_bytes()),
            Err(JsonError::Role(Role::Monitor))
        ));
        let mut renamed = actor;
        let steps = renamed["env_steps"].take();
        renamed.as_object_mut().unwrap().remove("env_steps");
        renamed["steps"] = steps;
        assert!(RoleStatus::parse(renamed.to_string().as_bytes()).is_err());
        assert!(RoleStatus::parse(b"{}").is_err());
    }
}
