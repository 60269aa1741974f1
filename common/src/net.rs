//! Joining the zenoh network, and what every role does on it: a liveliness token and a JSON
//! status that is published every second and answered on query. The services' own traffic
//! (transitions, samples, weights) lives in their crates' `service` modules.

use crate::config::{NetConfig, NetMode};
use crate::keys::{Keys, Role};
use serde::Serialize;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Network failures.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("invalid zenoh setting `{key}`: {reason}")]
    Config { key: String, reason: String },
    #[error("cannot open a zenoh session: {0}")]
    Open(String),
    #[error("zenoh: {0}")]
    Zenoh(String),
}

fn zerr(e: impl std::fmt::Display) -> NetError {
    NetError::Zenoh(e.to_string())
}

/// The zenoh configuration of `net`: `ZENOH_CONFIG` (a zenoh JSON5 file) if set, else zenoh's
/// defaults, then the `[net]` settings on top.
pub fn zenoh_config(net: &NetConfig) -> Result<zenoh::Config, NetError> {
    let mut c = if std::env::var_os("ZENOH_CONFIG").is_some() {
        zenoh::Config::from_env().map_err(|e| NetError::Config {
            key: "ZENOH_CONFIG".into(),
            reason: e.to_string(),
        })?
    } else {
        zenoh::Config::default()
    };
    let mode = match net.mode {
        NetMode::Peer => "peer",
        NetMode::Client => "client",
        NetMode::Router => "router",
    };
    let mut set = |key: &str, value: String| {
        c.insert_json5(key, &value).map_err(|e| NetError::Config {
            key: key.into(),
            reason: e.to_string(),
        })
    };
    set("mode", json(mode))?;
    if !net.connect.is_empty() {
        set("connect/endpoints", json(&net.connect))?;
        // Keep trying: a router or peer that is not up yet (or restarts) is waited for.
        set("connect/timeout_ms", "-1".into())?;
        set("connect/exit_on_failure", "false".into())?;
    }
    if !net.listen.is_empty() {
        set("listen/endpoints", json(&net.listen))?;
    }
    set("scouting/multicast/enabled", json(&net.multicast_scouting))?;
    set("transport/link/tx/lease", net.lease_ms.to_string())?;
    set("transport/link/tx/keep_alive", net.keep_alive.to_string())?;
    if !net.user.is_empty() {
        if net.password.is_empty() {
            return Err(NetError::Config {
                key: "net.password".into(),
                reason: format!(
                    "user `{}` has no password: give it in LATENTDRIVE_ZENOH_PASSWORD (or --password)",
                    net.user
                ),
            });
        }
        set("transport/auth/usrpwd/user", json(&net.user))?;
        set("transport/auth/usrpwd/password", json(&net.password))?;
    }
    Ok(c)
}

/// JSON text of a value, for zenoh's `insert_json5`.
fn json<T: Serialize + ?Sized>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

/// Opens a session configured by `net`.
pub fn open(net: &NetConfig) -> Result<zenoh::Session, NetError> {
    let config = zenoh_config(net)?;
    if net.mode == NetMode::Client && !net.connect.is_empty() {
        // A client waits for its router as long as it takes; say so, or a wrong endpoint
        // looks like a hang.
        tracing::info!(
            connect = ?net.connect,
            "connecting; waiting until a router answers at one of these endpoints"
        );
    }
    zenoh::open(config)
        .wait()
        .map_err(|e| NetError::Open(e.to_string()))
}

/// Opens a session configured by `net`, but gives up when no router or peer accepts it within
/// `timeout` (roles wait for theirs forever; a probe or a health check must not).
pub fn open_within(net: &NetConfig, timeout: Duration) -> Result<zenoh::Session, NetError> {
    let mut config = zenoh_config(net)?;
    for (key, value) in [
        ("connect/timeout_ms", timeout.as_millis().to_string()),
        ("connect/exit_on_failure", "true".to_string()),
    ] {
        config
            .insert_json5(key, &value)
            .map_err(|e| NetError::Config {
                key: key.into(),
                reason: e.to_string(),
            })?;
    }
    zenoh::open(config)
        .wait()
        .map_err(|e| NetError::Open(e.to_string()))
}

/// A free TCP port on the loopback interface (for tests and local runs: zenoh does not report
/// the port it picked for `:0` on loopback).
pub fn free_loopback_port() -> std::io::Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")?;
    l.local_addr().map(|a| a.port())
}

/// A role's presence on the network: its liveliness token, and its status — published on
/// `status/<role>/<id>` by [`Presence::publish`] and answered to queries on the same key.
pub struct Presence {
    session: zenoh::Session,
    key: String,
    latest: Arc<Mutex<Vec<u8>>>,
    _token: zenoh::liveliness::LivelinessToken,
    _queryable: zenoh::query::Queryable<()>,
    last_publish: Instant,
}

impl Presence {
    pub fn declare(
        session: &zenoh::Session,
        keys: &Keys,
        role: Role,
        id: &str,
    ) -> Result<Presence, NetError> {
        let token = session
            .liveliness()
            .declare_token(keys.alive(role, id))
            .wait()
            .map_err(zerr)?;
        let key = keys.status(role, id);
        // No answer until the role has a status to give (a query before its first one times
        // out, as for a role that is not up), so that every answer is a whole status.
        let latest = Arc::new(Mutex::new(Vec::new()));
        let answer = latest.clone();
        let reply_key = key.clone();
        let queryable = session
            .declare_queryable(&key)
            .callback(move |query| {
                let body = answer.lock().map(|b| b.clone()).unwrap_or_default();
                if body.is_empty() {
                    return;
                }
                if let Err(e) = query
                    .reply(&reply_key, body)
                    .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                    .wait()
                {
                    tracing::debug!(error = %e, "status reply failed");
                }
            })
            .wait()
            .map_err(zerr)?;
        Ok(Presence {
            session: session.clone(),
            key,
            latest,
            _token: token,
            _queryable: queryable,
            last_publish: Instant::now() - Duration::from_secs(3600),
        })
    }

    /// Records `status` as the latest and publishes it (at most once per `every`, unless
    /// `force`).
    pub fn publish<T: Serialize>(&mut self, status: &T, every: Duration, force: bool) {
        if !force && self.last_publish.elapsed() < every {
            return;
        }
        self.last_publish = Instant::now();
        let body = match serde_json::to_vec(status) {
            Ok(b) => b,
            Err(e) => {
                tracing::warn!(error = %e, "status does not serialize");
                return;
            }
        };
        if let Ok(mut l) = self.latest.lock() {
            *l = body.clone();
        }
        if let Err(e) = self
            .session
            .put(&self.key, body)
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .wait()
        {
            tracing::debug!(error = %e, "status publish failed");
        }
    }
}

/// Laps of a loop's parts, added to the millisecond counters of a status's times.
pub struct Clock(Instant);

impl Clock {
    pub fn start() -> Clock {
        Clock(Instant::now())
    }

    /// Adds the time since the last lap to `counter_ms`; returns it.
    pub fn lap(&mut self, counter_ms: &mut f64) -> Duration {
        let now = Instant::now();
        let lap = now - self.0;
        *counter_ms += lap.as_secs_f64() * 1e3;
        self.0 = now;
        lap
    }
}

/// Milliseconds since the Unix epoch (for status messages).
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_carries_the_net_settings() {
        let net = NetConfig {
            mode: NetMode::Client,
            connect: vec!["tcp/127.0.0.1:7447".into()],
            lease_ms: 2000,
            ..NetConfig::default()
        };
        let c = zenoh_config(&net).unwrap();
        let s = format!("{c}");
        assert!(s.contains("client"), "{s}");
        assert!(s.contains("tcp/127.0.0.1:7447"), "{s}");
        assert!(s.contains("2000"), "{s}");
    }
}
