//! Every zenoh key expression LatentDrive uses, in one place. All live under
//! `latentdrive/<run>/`:
//!
//! | key | what | who |
//! | --- | --- | --- |
//! | `transitions/<actor>` | transition batches (binary, `wire`) | actors publish, replay subscribes |
//! | `replay/sample` | batch of sampled transitions (query/reply, binary) | learner queries, replay answers |
//! | `replay/flow` | JSON: inserts, global env steps, whether inserts should wait | replay publishes, actors subscribe |
//! | `priorities` | priority updates (binary) | learner publishes, replay subscribes |
//! | `weights` | Q-network weights (binary, safetensors inside); also a queryable answering the latest | learner |
//! | `episodes/<actor>` | JSON episode summaries | actors publish |
//! | `status/<role>/<id>` | JSON status, published every second and answered on query | every role |
//! | `alive/<role>/<id>` | liveliness tokens | every role |

use crate::config::valid_run_name;
use std::fmt;

/// Root of every key.
pub const ROOT: &str = "latentdrive";

/// The roles of a run (in JSON: their names, `"actor"`, `"replay"`, …).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Actor,
    Replay,
    Learner,
    Trainer,
    Monitor,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::Actor => "actor",
            Role::Replay => "replay",
            Role::Learner => "learner",
            Role::Trainer => "trainer",
            Role::Monitor => "monitor",
        }
    }

    /// Every role, in the order they are listed.
    pub const ALL: [Role; 5] = [
        Role::Actor,
        Role::Replay,
        Role::Learner,
        Role::Trainer,
        Role::Monitor,
    ];

    /// The role named `name` (as in keys: `actor`, `replay`, …).
    pub fn from_name(name: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.name() == name)
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Every run's liveliness tokens, `latentdrive/*/alive/**`: which runs are live on a network.
pub fn alive_any_run() -> String {
    format!("{ROOT}/*/alive/**")
}

/// The run of a liveliness key (`latentdrive/<run>/alive/…`); `None` for any other key.
pub fn run_of_alive_key(key: &str) -> Option<&str> {
    let mut parts = key.split('/');
    let (root, run, kind) = (parts.next()?, parts.next()?, parts.next()?);
    (root == ROOT && kind == "alive" && parts.next().is_some() && valid_run_name(run))
        .then_some(run)
}

/// The key expressions of one run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

impl Keys {
    /// Keys of run `run`; `None` if the name cannot appear in a key expression.
    pub fn new(run: &str) -> Option<Keys> {
        valid_run_name(run).then(|| Keys {
            prefix: format!("{ROOT}/{run}"),
        })
    }

    /// `latentdrive/<run>`.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Everything of the run: `latentdrive/<run>/**`.
    pub fn all(&self) -> String {
        format!("{}/**", self.prefix)
    }

    pub fn transitions(&self, actor: u32) -> String {
        format!("{}/transitions/{actor}", self.prefix)
    }

    pub fn transitions_all(&self) -> String {
        format!("{}/transitions/*", self.prefix)
    }

    pub fn replay_sample(&self) -> String {
        format!("{}/replay/sample", self.prefix)
    }

    pub fn replay_flow(&self) -> String {
        format!("{}/replay/flow", self.prefix)
    }

    /// The replay service's acknowledgements of the actors' batches (binary, wire kind 6).
    pub fn replay_acks(&self) -> String {
        format!("{}/replay/acks", self.prefix)
    }

    pub fn priorities(&self) -> String {
        format!("{}/priorities", self.prefix)
    }

    pub fn weights(&self) -> String {
        format!("{}/weights", self.prefix)
    }

    pub fn episodes(&self, actor: u32) -> String {
        format!("{}/episodes/{actor}", self.prefix)
    }

    pub fn episodes_all(&self) -> String {
        format!("{}/episodes/*", self.prefix)
    }

    pub fn status(&self, role: Role, id: &str) -> String {
        format!("{}/status/{role}/{id}", self.prefix)
    }

    pub fn status_all(&self) -> String {
        format!("{}/status/**", self.prefix)
    }

    pub fn alive(&self, role: Role, id: &str) -> String {
        format!("{}/alive/{role}/{id}", self.prefix)
    }

    /// Liveliness tokens of one role (`alive/<role>/*`), or of all (`alive/**`).
    pub fn alive_all(&self, role: Option<Role>) -> String {
        match role {
            Some(r) => format!("{}/alive/{r}/*", self.prefix),
            None => format!("{}/alive/**", self.prefix),
        }
    }

    /// The role and id of a status or liveliness key of this run.
    pub fn parse_role_key<'a>(&self, key: &'a str) -> Option<(&'a str, &'a str)> {
        let rest = key.strip_prefix(self.prefix.as_str())?.strip_prefix('/')?;
        let mut parts = rest.splitn(3, '/');
        let (_kind, role, id) = (parts.next()?, parts.next()?, parts.next()?);
        Some((role, id))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn role_names_round_trip() {
        for r in Role::ALL {
            assert_eq!(Role::from_name(r.name()), Some(r));
        }
        assert_eq!(Role::from_name("router"), None);
    }

    #[test]
    fn keys_follow_the_documented_table() {
        let k = Keys::new("exp-1").unwrap();
        assert_eq!(k.transitions(3), "latentdrive/exp-1/transitions/3");
        assert_eq!(k.transitions_all(), "latentdrive/exp-1/transitions/*");
        assert_eq!(k.weights(), "latentdrive/exp-1/weights");
        assert_eq!(k.replay_sample(), "latentdrive/exp-1/replay/sample");
        assert_eq!(k.replay_acks(), "latentdrive/exp-1/replay/acks");
        assert_eq!(k.priorities(), "latentdrive/exp-1/priorities");
        assert_eq!(
            k.status(Role::Learner, "0"),
            "latentdrive/exp-1/status/learner/0"
        );
        assert_eq!(k.alive(Role::Actor, "2"), "latentdrive/exp-1/alive/actor/2");
        assert_eq!(
            k.alive_all(Some(Role::Actor)),
            "latentdrive/exp-1/alive/actor/*"
        );
        assert_eq!(
            k.parse_role_key("latentdrive/exp-1/alive/actor/2"),
            Some(("actor", "2"))
        );
        assert_eq!(k.parse_role_key("latentdrive/other/alive/actor/2"), None);
        assert!(Keys::new("bad/name").is_none());
        assert!(Keys::new("").is_none());
        assert!(Keys::new("a*").is_none());
    }

    #[test]
    fn the_run_of_a_liveliness_key() {
        assert_eq!(alive_any_run(), "latentdrive/*/alive/**");
        let k = Keys::new("general").unwrap();
        let key = k.alive(Role::Actor, "0");
        assert_eq!(run_of_alive_key(&key), Some("general"));
        assert_eq!(run_of_alive_key("latentdrive/general/status/actor/0"), None);
        assert_eq!(run_of_alive_key("latentdrive/general/alive"), None);
        assert_eq!(run_of_alive_key("other/general/alive/actor/0"), None);
        assert_eq!(run_of_alive_key("latentdrive/a*/alive/actor/0"), None);
    }
}
