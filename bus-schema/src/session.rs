//! Opening a Zenoh session the way every USG role does.
//!
//! Defaults suit one machine with no router: peer mode, multicast scouting off (so that two
//! runs on one LAN do not find each other by accident), and explicit TCP endpoints on
//! loopback. Toward a `zenohd` router, use `mode = client` and `connect = tcp/ROUTER:7447`.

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
}

impl BusOptions {
    /// The Zenoh configuration these options stand for. Fails, naming the option, on a
    /// mode or endpoint Zenoh does not accept.
    pub fn config(&self) -> Result<zenoh::Config, String> {
        let mut c = zenoh::Config::default();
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
        }
        Ok(c)
    }

    /// Opens the session.
    pub fn open(&self) -> Result<zenoh::Session, String> {
        use zenoh::Wait;
        let c = self.config()?;
        zenoh::open(c)
            .wait()
            .map_err(|e| format!("opening the Zenoh session ({self:?}): {e}"))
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
