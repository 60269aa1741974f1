//! The JSON messages (readable with stock zenoh tools) that roles consume from each other.
//! Each carries `"v": 1`; receivers check it.

use serde::{Deserialize, Serialize};

/// Version of the JSON messages.
pub const JSON_VERSION: u32 = 1;

/// JSON message failures.
#[derive(Debug, thiserror::Error)]
pub enum JsonError {
    #[error("not valid JSON for this message: {0}")]
    Parse(#[from] serde_json::Error),
    #[error("message version {found}, this build reads {JSON_VERSION}")]
    Version { found: u32 },
}

/// `replay/flow`: the replay service's pace signal, published several times a second.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Flow {
    pub v: u32,
    /// Transitions accepted since the run began: the global environment-step count that
    /// ε's decay follows.
    pub env_steps: u64,
    /// Inserts are ahead of the learner's pace by more than the tolerance: actors should wait.
    pub insert_blocked: bool,
    pub size: usize,
    pub t_ms: u64,
}

/// `episodes/<actor>`: one finished episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    pub v: u32,
    pub actor: u32,
    pub env: usize,
    pub episode: u64,
    pub track: String,
    pub weather: String,
    pub seed: u64,
    #[serde(rename = "return")]
    pub ret: f64,
    pub length: u32,
    pub crashed: bool,
    /// Ended by the step limit, without crashing or leaving the road.
    pub success: bool,
    pub mean_l: f64,
    pub mean_r: f64,
    /// Fraction of steps wholly in the own lane (`l = 0` and `r = 0`).
    pub own_lane_fraction: f64,
    /// Mean |Δsteer| per step.
    pub mean_abs_dsteer: f64,
    pub epsilon: f64,
    pub policy_version: u64,
    pub env_steps: u64,
    pub t_ms: u64,
}

/// Parses a JSON message and checks its version field `v`.
pub fn parse<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> Result<T, JsonError> {
    #[derive(Deserialize)]
    struct Versioned {
        v: u32,
    }
    let head: Versioned = serde_json::from_slice(bytes)?;
    if head.v != JSON_VERSION {
        return Err(JsonError::Version { found: head.v });
    }
    Ok(serde_json::from_slice(bytes)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flow_round_trips_and_versions_are_checked() {
        let f = Flow {
            v: JSON_VERSION,
            env_steps: 10,
            insert_blocked: true,
            size: 5,
            t_ms: 1,
        };
        let bytes = serde_json::to_vec(&f).unwrap();
        assert_eq!(parse::<Flow>(&bytes).unwrap(), f);
        let old = br#"{"v":0,"env_steps":1,"insert_blocked":false,"size":0,"t_ms":0}"#;
        assert!(matches!(
            parse::<Flow>(old),
            Err(JsonError::Version { found: 0 })
        ));
        assert!(parse::<Flow>(b"{not json").is_err());
        assert!(parse::<Flow>(br#"{"v":1}"#).is_err());
    }
}
