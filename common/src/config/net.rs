//! `[net]`: how a process joins the zenoh network.

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};

/// Zenoh session mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NetMode {
    Peer,
    Client,
    Router,
}

/// `[net]`: how a process joins the zenoh network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    /// "peer", "client" (through a router) or "router".
    pub mode: NetMode,
    /// Endpoints to connect to, e.g. ["tcp/10.0.0.5:7447"].
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. ["tcp/0.0.0.0:7447"].
    pub listen: Vec<String>,
    /// UDP multicast scouting (off: explicit endpoints only; multicast does not cross docker
    /// networks or most clouds).
    pub multicast_scouting: bool,
    /// Link lease, ms: a silent peer is declared dead (and its liveliness tokens dropped)
    /// after this long.
    pub lease_ms: u64,
    /// Keep-alive messages per lease.
    pub keep_alive: u32,
    /// Zenoh user name and password for authenticated deployments (empty: none).
    pub user: String,
    pub password: String,
    /// TLS for `tls/HOST:PORT` endpoints: the certificate authority's certificate (PEM), which
    /// every peer's certificate must be signed by (empty: no TLS settings).
    pub tls_ca: String,
    /// This machine's certificate and private key (PEM), presented on both ends of a link.
    pub tls_certificate: String,
    pub tls_private_key: String,
    /// Mutual TLS: a `tls/` listener refuses a peer without a certificate signed by `tls_ca`.
    pub tls_mutual: bool,
}

impl Default for NetConfig {
    /// `[net]` of `config/default.toml`, where every default is written.
    fn default() -> Self {
        super::defaults().net.clone()
    }
}

impl NetConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        for e in self.connect.iter().chain(&self.listen) {
            let Some((proto, addr)) = e.split_once('/') else {
                return Err(invalid(
                    "net.connect",
                    format!("`{e}` is not an endpoint like tcp/HOST:PORT"),
                ));
            };
            if proto.is_empty() || addr.is_empty() {
                return Err(invalid(
                    "net.connect",
                    format!("`{e}` is not an endpoint like tcp/HOST:PORT"),
                ));
            }
        }
        if self.lease_ms < 500 || self.lease_ms > 600_000 {
            return Err(invalid("net.lease_ms", "must be between 500 and 600000"));
        }
        if self.keep_alive == 0 {
            return Err(invalid("net.keep_alive", "must be at least 1"));
        }
        // A user without a password is allowed here (saved configurations leave the password
        // out; it comes from LATENTDRIVE_ZENOH_PASSWORD); opening a session then asks for it.
        if self.user.is_empty() && !self.password.is_empty() {
            return Err(invalid(
                "net.password",
                "a password needs a user (net.user)",
            ));
        }
        self.validate_tls()
    }

    /// Whether an endpoint is one of zenoh's TLS ones.
    pub fn is_tls(endpoint: &str) -> bool {
        endpoint.starts_with("tls/")
    }

    /// The TLS settings against the endpoints (also checked when a session opens, after the
    /// command line has set the endpoints).
    pub fn validate_tls(&self) -> Result<(), ConfigError> {
        if self.tls_certificate.is_empty() != self.tls_private_key.is_empty() {
            return Err(invalid(
                "net.tls_certificate",
                "give a certificate and its private key (net.tls_private_key) together",
            ));
        }
        let has_cert = !self.tls_certificate.is_empty();
        if self.listen.iter().any(|e| Self::is_tls(e)) {
            if !has_cert {
                return Err(invalid(
                    "net.listen",
                    "a tls/ listener needs net.tls_certificate and net.tls_private_key \
                     (scripts/make-certs.sh makes them)",
                ));
            }
            if self.tls_mutual && self.tls_ca.is_empty() {
                return Err(invalid(
                    "net.tls_ca",
                    "mutual TLS (net.tls_mutual) checks peers against an authority: give its certificate",
                ));
            }
        }
        if self.connect.iter().any(|e| Self::is_tls(e)) && self.tls_ca.is_empty() {
            return Err(invalid(
                "net.tls_ca",
                "a tls/ endpoint to connect to needs the authority that signed its certificate",
            ));
        }
        Ok(())
    }
}
