//! Opening a Zenoh session the way every USG role does.
//!
//! Defaults suit one machine with no router: peer mode, multicast scouting off (so that two
//! runs on one LAN do not find each other by accident), and listening on loopback only
//! (`tcp/127.0.0.1:0` for a peer, where Zenoh's own default is every interface): to be
//! reachable from other machines, say so with `--listen tcp/0.0.0.0:7447`. Toward a
//! `zenohd` router, use `mode = client` and `connect = tcp/ROUTER:7447`. Zenoh drops a
//! reassembled message above [`MAX_MESSAGE_BYTES`] (its own default is 1 GiB).
//! `--zenoh-config FILE` starts from a Zenoh configuration file (JSON5) for everything else
//! (TLS, access control); the options above are then applied over it, and the loopback
//! default only where the file names no listen endpoint. `--secure DIR` closes the bus
//! (TLS with mutual authentication and access control, [`crate::secure`]); the loopback
//! default is then `tls/127.0.0.1:0`.

use serde::{Deserialize, Serialize};

/// Zenoh options of one process, as `--mode`, `--connect` and `--listen` give them.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct BusOptions {
    /// `peer` (default) or `client` (toward a router).
    pub mode: Option<String>,
    /// Endpoints to connect to, e.g. `tcp/127.0.0.1:7447`.
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Turn multicast scouting on (off by default).
    pub multicast_scouting: bool,
    /// A Zenoh configuration file (JSON5) to start from, as `--zenoh-config` gives it.
    #[serde(default)]
    pub config_file: Option<std::path::PathBuf>,
    /// A closed bus: TLS with mutual authentication and access control, as `--secure DIR`
    /// gives it ([`crate::secure`]). Every endpoint must then be `tls/…`.
    #[serde(default)]
    pub secure: Option<crate::secure::Secure>,
    /// How long a `client` waits at the start for its router, milliseconds, as
    /// `--connect-timeout` gives it. `None` keeps Zenoh's client default (0: fail at once if
    /// no router answers); a peer or a router keeps retrying its `connect` endpoints in any
    /// case. Trade-off: a long wait lets a cluster start in any order (docker compose starts
    /// its services together); a short one reports a wrong endpoint sooner.
    #[serde(default)]
    pub connect_timeout_ms: Option<u64>,
}

/// The largest message Zenoh reassembles for a USG role, bytes: the largest bulk message
/// plus room for its header. Zenoh's default, 1 GiB, would let one peer make every
/// subscriber buffer a gigabyte.
pub const MAX_MESSAGE_BYTES: usize = crate::MAX_BULK_BYTES + (1 << 20);

impl BusOptions {
    /// The Zenoh configuration these options stand for. Fails, naming the option, on a
    /// mode or endpoint Zenoh does not accept.
    pub fn config(&self) -> Result<zenoh::Config, String> {
        let mut c = match &self.config_file {
            Some(f) => zenoh::Config::from_file(f)
                .map_err(|e| format!("--zenoh-config {}: {e}", f.display()))?,
            None => zenoh::Config::default(),
        };
        // Whether the file chose listen endpoints of its own (differs from Zenoh's default).
        let file_listens = self.config_file.is_some()
            && c.get_json("listen/endpoints").ok()
                != zenoh::Config::default().get_json("listen/endpoints").ok();
        let mode = self.mode.as_deref().unwrap_or("peer");
        if !["peer", "client", "router"].contains(&mode) {
            return Err(format!(
                "--mode `{mode}` is not one of `peer`, `client`, `router`"
            ));
        }
        let set = |c: &mut zenoh::Config, key: &str, value: String, what: &str| {
            c.insert_json5(key, &value)
                .map_err(|e| format!("{what}: {e}"))
        };
        set(&mut c, "mode", format!("\"{mode}\""), "--mode")?;
        set(
            &mut c,
            "scouting/multicast/enabled",
            self.multicast_scouting.to_string(),
            "scouting",
        )?;
        let list = |v: &[String]| serde_json::to_string(v).expect("strings serialise");
        if !self.connect.is_empty() {
            set(
                &mut c,
                "connect/endpoints",
                list(&self.connect),
                "--connect",
            )?;
        }
        if !self.listen.is_empty() {
            set(&mut c, "listen/endpoints", list(&self.listen), "--listen")?;
        } else if !file_listens {
            let proto = self.scheme();
            let local = match mode {
                "router" => format!("{proto}/127.0.0.1:7447"),
                "peer" => format!("{proto}/127.0.0.1:0"),
                _ => String::new(),
            };
            if !local.is_empty() {
                set(&mut c, "listen/endpoints", list(&[local]), "--listen")?;
            }
        }
        set(
            &mut c,
            "transport/link/rx/max_message_size",
            MAX_MESSAGE_BYTES.to_string(),
            "the largest message",
        )?;
        if let (Some(ms), "client") = (self.connect_timeout_ms, mode) {
            set(
                &mut c,
                "connect/timeout_ms",
                ms.to_string(),
                "--connect-timeout",
            )?;
        }
        if let Some(sec) = &self.secure {
            sec.apply(&mut c)?;
        }
        Ok(c)
    }

    /// The link protocol of this process's endpoints: `tls` on a closed bus, else `tcp`.
    pub fn scheme(&self) -> &'static str {
        if self.secure.is_some() { "tls" } else { "tcp" }
    }

    /// Opens the session.
    pub fn open(&self) -> Result<zenoh::Session, String> {
        use zenoh::Wait;
        let c = self.config()?;
        if let Some(sec) = &self.secure {
            sec.watch_expiry()?;
        }
        let client = self.mode.as_deref() == Some("client");
        let wait_s = self.connect_timeout_ms.unwrap_or(0) as f64 / 1000.0;
        if client {
            tracing::info!(
                "joining the bus as a client of {:?}, waiting up to {wait_s} s for a router",
                self.connect
            );
        }
        zenoh::open(c).wait().map_err(|e| {
            if client {
                format!(
                    "no router answered at {:?} within {wait_s} s (--connect-timeout): {e}",
                    self.connect
                )
            } else {
                format!("opening the Zenoh session ({self:?}): {e}")
            }
        })
    }
}

/// A shutdown signal shared by the services of one process: Ctrl-C, the end of a run, or a
/// test sets it; every loop polls it.
#[derive(Debug, Clone, Default)]
pub struct Shutdown(std::sync::Arc<std::sync::atomic::AtomicBool>);

impl Shutdown {
    pub fn new() -> Shutdown {
        Shutdown::default()
    }
    pub fn trigger(&self) {
        self.0.store(true, std::sync::atomic::Ordering::SeqCst);
    }
    pub fn is_set(&self) -> bool {
        self.0.load(std::sync::atomic::Ordering::SeqCst)
    }
}
