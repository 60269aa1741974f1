//! Joining the zenoh network, and what every role does on it: a liveliness token and a JSON
//! status that is published every second and answered on query. The services' own traffic
//! (transitions, samples, weights) lives in their crates' `service` modules.

use crate::config::{NetConfig, NetMode};
use crate::keys::{Keys, Role};
use serde::Serialize;
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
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
    /// [`open_until`]'s deadline passed with nobody at the endpoints.
    #[error("no {} answered at {endpoints} within {} s", .whom, secs(.waited))]
    NoAnswer {
        whom: &'static str,
        endpoints: String,
        waited: Duration,
    },
    /// [`open_until`]'s stop flag (Ctrl-C, SIGTERM) was set before anybody answered.
    #[error("stopped after {} s: no {} answered at {endpoints}", secs(.waited), .whom)]
    Stopped {
        whom: &'static str,
        endpoints: String,
        waited: Duration,
    },
}

/// Seconds as a short number: `2`, `1.5`.
fn secs(d: &Duration) -> String {
    let s = d.as_secs_f64();
    if (s - s.round()).abs() < 0.05 {
        format!("{s:.0}")
    } else {
        format!("{s:.1}")
    }
}

/// Who a session of `net` waits for, and where: `("router", "tcp/127.0.0.1:7447")`.
pub fn waits_for(net: &NetConfig) -> (&'static str, String) {
    let whom = match net.mode {
        NetMode::Client => "router",
        NetMode::Peer | NetMode::Router => "router or peer",
    };
    let at = if net.connect.is_empty() {
        "any endpoint (multicast scouting)".to_string()
    } else {
        net.connect.join(", ")
    };
    (whom, at)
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
    net.validate_tls().map_err(|e| match e {
        crate::config::ConfigError::Invalid { key, reason } => NetError::Config {
            key: key.into(),
            reason,
        },
        other => NetError::Config {
            key: "net".into(),
            reason: other.to_string(),
        },
    })?;
    set_tls(net, &mut set)?;
    Ok(c)
}

/// Zenoh's `transport/link/tls` settings from `net.tls_*`: the same certificate and key on
/// both ends of a link; a missing file is named here rather than by the link that fails.
fn set_tls(
    net: &NetConfig,
    set: &mut impl FnMut(&str, String) -> Result<(), NetError>,
) -> Result<(), NetError> {
    let files = [
        ("net.tls_ca", &net.tls_ca, &["root_ca_certificate"][..]),
        (
            "net.tls_certificate",
            &net.tls_certificate,
            &["listen_certificate", "connect_certificate"],
        ),
        (
            "net.tls_private_key",
            &net.tls_private_key,
            &["listen_private_key", "connect_private_key"],
        ),
    ];
    let mut any = false;
    for (key, path, zenoh_keys) in files {
        if path.is_empty() {
            continue;
        }
        if let Err(e) = std::fs::metadata(path) {
            return Err(NetError::Config {
                key: key.into(),
                reason: format!("{path}: {e}"),
            });
        }
        for k in zenoh_keys {
            set(&format!("transport/link/tls/{k}"), json(path))?;
        }
        any = true;
    }
    if any {
        set("transport/link/tls/enable_mtls", json(&net.tls_mutual))?;
    }
    Ok(())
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
    zenoh::open(bounded_config(net, Some(timeout))?)
        .wait()
        .map_err(|e| NetError::Open(e.to_string()))
}

/// `net`'s zenoh configuration, giving up connecting after `within` when there is one.
fn bounded_config(net: &NetConfig, within: Option<Duration>) -> Result<zenoh::Config, NetError> {
    let mut config = zenoh_config(net)?;
    if let Some(timeout) = within {
        for (key, value) in [
            ("connect/timeout_ms", timeout.as_millis().max(1).to_string()),
            ("connect/exit_on_failure", "true".to_string()),
        ] {
            config
                .insert_json5(key, &value)
                .map_err(|e| NetError::Config {
                    key: key.into(),
                    reason: e.to_string(),
                })?;
        }
    }
    Ok(config)
}

/// Opens a session configured by `net`, waiting for its router (or peers) at most `within`
/// (without it, as long as it takes), and giving up as soon as `stop` is set (Ctrl-C, SIGTERM):
/// zenoh's own open cannot be interrupted, so it runs on a thread of its own, which is left to
/// end by itself (a session it opens after `stop` is closed at once).
pub fn open_until(
    net: &NetConfig,
    within: Option<Duration>,
    stop: &AtomicBool,
) -> Result<zenoh::Session, NetError> {
    let config = bounded_config(net, within)?;
    let (whom, endpoints) = waits_for(net);
    let connects = net.mode != NetMode::Router && !net.connect.is_empty();
    if connects {
        tracing::info!(
            connect = ?net.connect,
            within = ?within,
            "connecting; waiting until a {whom} answers at one of these endpoints"
        );
    }
    let started = Instant::now();
    let (tx, rx) = mpsc::sync_channel(1);
    std::thread::Builder::new()
        .name("zenoh-open".into())
        .spawn(move || {
            // Nobody listens any more after `stop`: the session is dropped, and closes.
            let _ = tx.send(zenoh::open(config).wait());
        })
        .map_err(|e| NetError::Open(format!("starting zenoh: {e}")))?;
    // zenoh gives up on its own at `within`; this is in case it does not.
    let grace = Duration::from_secs(2);
    loop {
        match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(Ok(session)) => return Ok(session),
            Ok(Err(e)) => {
                let waited = started.elapsed();
                // zenoh says only that it could not connect, once the timeout is over.
                let timed_out = within.is_some_and(|t| waited + Duration::from_millis(100) >= t);
                if connects && timed_out {
                    tracing::debug!(error = %e, "zenoh gave up connecting");
                    return Err(NetError::NoAnswer {
                        whom,
                        endpoints,
                        waited: within.unwrap_or(waited),
                    });
                }
                return Err(NetError::Open(e.to_string()));
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                return Err(NetError::Open(
                    "zenoh's open ended without an answer".into(),
                ));
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
        }
        let waited = started.elapsed();
        if stop.load(Ordering::SeqCst) {
            return Err(NetError::Stopped {
                whom,
                endpoints,
                waited,
            });
        }
        if let Some(t) = within
            && waited > t + grace
        {
            return Err(NetError::NoAnswer {
                whom,
                endpoints,
                waited: t,
            });
        }
    }
}

/// The runs live on the network: those whose roles hold liveliness tokens
/// (`latentdrive/*/alive/**`), as the routers answer within `timeout`.
pub fn live_runs(
    session: &zenoh::Session,
    timeout: Duration,
) -> Result<BTreeSet<String>, NetError> {
    let replies = session
        .liveliness()
        .get(crate::keys::alive_any_run())
        .timeout(timeout)
        .wait()
        .map_err(zerr)?;
    let deadline = Instant::now() + timeout + Duration::from_millis(200);
    let mut runs = BTreeSet::new();
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        // `Err`: every reply is in; `Ok(None)`: the time is up.
        let Ok(Some(reply)) = replies.recv_timeout(left) else {
            break;
        };
        if let Ok(sample) = reply.result()
            && let Some(run) = crate::keys::run_of_alive_key(sample.key_expr().as_str())
        {
            runs.insert(run.to_string());
        }
    }
    Ok(runs)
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

    #[test]
    fn tls_settings_go_to_both_ends_of_a_link_and_a_missing_file_is_named() {
        let dir = std::env::temp_dir().join(format!("latentdrive-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = |name: &str| {
            let p = dir.join(name);
            std::fs::write(&p, "PEM").unwrap();
            p.to_string_lossy().into_owned()
        };
        let net = NetConfig {
            listen: vec!["tls/127.0.0.1:0".into()],
            tls_ca: file("ca.pem"),
            tls_certificate: file("a.pem"),
            tls_private_key: file("a.key"),
            ..NetConfig::default()
        };
        net.validate().unwrap();
        let c = zenoh_config(&net).unwrap();
        let get = |k: &str| c.get_json(&format!("transport/link/tls/{k}")).unwrap();
        assert_eq!(get("root_ca_certificate"), json(&net.tls_ca));
        for k in ["listen_certificate", "connect_certificate"] {
            assert_eq!(get(k), json(&net.tls_certificate));
        }
        for k in ["listen_private_key", "connect_private_key"] {
            assert_eq!(get(k), json(&net.tls_private_key));
        }
        assert_eq!(get("enable_mtls"), "true");

        let missing = NetConfig {
            tls_ca: dir.join("nothing.pem").to_string_lossy().into_owned(),
            ..net.clone()
        };
        match zenoh_config(&missing) {
            Err(NetError::Config { key, reason }) => {
                assert_eq!(key, "net.tls_ca");
                assert!(reason.contains("nothing.pem"), "{reason}");
            }
            other => panic!("{:?}", other.map(|_| ())),
        }
        // A listener without its certificate, a certificate without its key, a mutual
        // listener or a TLS connection without an authority: refused before any link.
        let bad = [
            NetConfig {
                tls_certificate: String::new(),
                tls_private_key: String::new(),
                ..net.clone()
            },
            NetConfig {
                tls_private_key: String::new(),
                ..net.clone()
            },
            NetConfig {
                tls_ca: String::new(),
                ..net.clone()
            },
            NetConfig {
                listen: vec![],
                connect: vec!["tls/10.0.0.5:7447".into()],
                tls_ca: String::new(),
                ..net.clone()
            },
        ];
        for b in bad {
            assert!(b.validate().is_err(), "{b:?}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn client_of_nobody() -> NetConfig {
        let port = free_loopback_port().unwrap();
        NetConfig {
            mode: NetMode::Client,
            connect: vec![format!("tcp/127.0.0.1:{port}")],
            ..NetConfig::default()
        }
    }

    #[test]
    fn a_bounded_open_with_nobody_there_gives_up_and_says_where_it_looked() {
        let net = client_of_nobody();
        let started = Instant::now();
        let e = open_until(&net, Some(Duration::from_secs(1)), &AtomicBool::new(false))
            .err()
            .unwrap();
        assert!(started.elapsed() < Duration::from_secs(4), "{e}");
        assert_eq!(
            e.to_string(),
            format!("no router answered at {} within 1 s", net.connect[0])
        );
    }

    #[test]
    fn an_open_without_deadline_ends_when_stopped() {
        let net = client_of_nobody();
        let stop = Arc::new(AtomicBool::new(false));
        let s2 = stop.clone();
        let setter = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(300));
            s2.store(true, Ordering::SeqCst);
        });
        let started = Instant::now();
        let e = open_until(&net, None, &stop).err().unwrap();
        assert!(started.elapsed() < Duration::from_secs(2), "{e}");
        assert!(matches!(e, NetError::Stopped { .. }), "{e}");
        assert!(e.to_string().contains(&net.connect[0]), "{e}");
        setter.join().unwrap();
    }
}
