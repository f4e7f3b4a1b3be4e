//! A closed bus: TLS with mutual authentication between every role, and Zenoh's access
//! control so that each role may publish only what is its own.
//!
//! One switch, `--secure DIR`, turns it on for a process. `DIR` holds what `usg certs DIR`
//! made (or the part of it one machine needs):
//!
//! * `ca.pem` — the run's own certificate authority, the only one the roles trust;
//! * `<name>.pem` and `<name>.key` — this process's certificate and private key, whose common
//!   name is its identity: `learner`, `commander`, `actor-<id>`, `monitor`, `router`;
//! * `roles.json` — how many actor identities exist (`{"actors": N}`), for the access rules.
//!
//! Identity is the certificate's common name under the run's CA; host names are not checked
//! (`verify_name_on_connect` is off), so one set of certificates serves any addresses. A
//! link that is not TLS is refused: every endpoint must be `tls/…`.
//!
//! The access rules ([`access_control`]) are the same in every process and enforced by
//! every session on what reaches it (ingress); whatever a session sends is allowed out. Any
//! authenticated process may subscribe, query and watch liveliness under `usg/**`. Beyond
//! that:
//!
//! | identity | may publish | may answer queries on | liveliness token |
//! |---|---|---|---|
//! | `learner` | `weights/*`, `flow`, `pool/**`, `ci/weights`, `status/learner/*`, `metrics/learner/*` | `weights/*`, `pool/**`, `ci/weights` | `alive/learner/*` |
//! | `commander` | `intentions/*`, `status/commander/*`, `metrics/commander/*` | – | `alive/commander/*` |
//! | `actor-<id>` | `transitions/*/<id>`, `reports/<id>`, `truth/<id>`, `ci/records/<id>`, `status/actor/<id>`, `metrics/actor/<id>` | – | `alive/actor/<id>` |
//! | `monitor` | – | – | – |
//! | `router` | everything (it forwards; it enforces the same rules on what it receives) | | |
//!
//! The keys are relative to `usg/<run>/`, for any run. Payloads that name an actor are
//! checked against the key they came on by their readers (the learner's inlet, the
//! commander), so an actor cannot speak for another even inside its own keys.

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

/// The CA certificate's file name in a secure directory.
pub const CA_FILE: &str = "ca.pem";
/// The roles file's name in a secure directory.
pub const ROLES_FILE: &str = "roles.json";
/// The largest number of actor identities a roles file may name.
pub const MAX_ACTORS: u32 = 4096;

/// The identities of a closed bus, as `roles.json` holds them.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Roles {
    /// Actor identities `actor-0` … `actor-<actors - 1>`.
    pub actors: u32,
}

/// The identity of an actor.
pub fn actor_name(id: u32) -> String {
    format!("actor-{id}")
}

/// Every identity of a bus with `actors` actors.
pub fn identities(actors: u32) -> Vec<String> {
    let mut v: Vec<String> = ["learner", "commander", "monitor", "router"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    v.extend((0..actors).map(actor_name));
    v
}

/// One process on a closed bus: the directory of its certificates and its identity.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Secure {
    pub dir: PathBuf,
    /// The certificate's common name, e.g. `actor-3`.
    pub name: String,
}

impl Secure {
    pub fn new(dir: impl Into<PathBuf>, name: impl Into<String>) -> Secure {
        Secure {
            dir: dir.into(),
            name: name.into(),
        }
    }

    /// This identity's certificate and key files.
    pub fn files(&self) -> (PathBuf, PathBuf) {
        identity_files(&self.dir, &self.name)
    }

    /// Reads `roles.json`, naming the file in any error.
    pub fn roles(&self) -> Result<Roles, String> {
        let p = self.dir.join(ROLES_FILE);
        let text = std::fs::read_to_string(&p).map_err(|e| {
            format!(
                "--secure {}: reading {}: {e} (make the directory with `usg certs`)",
                self.dir.display(),
                p.display()
            )
        })?;
        let r: Roles = serde_json::from_str(&text)
            .map_err(|e| format!("--secure: {} is not a roles file: {e}", p.display()))?;
        if r.actors > MAX_ACTORS {
            return Err(format!(
                "--secure: {} names {} actors, more than {MAX_ACTORS}",
                p.display(),
                r.actors
            ));
        }
        Ok(r)
    }

    /// Checks that the files exist and that the identity is one the roles file knows.
    fn check(&self, roles: &Roles) -> Result<(), String> {
        if !identities(roles.actors).contains(&self.name) {
            return Err(format!(
                "--secure {}: `{}` is not an identity of this bus (its roles file has {} \
                 actors: actor-0 … actor-{}); make more with `usg certs --actors N`",
                self.dir.display(),
                self.name,
                roles.actors,
                roles.actors.saturating_sub(1)
            ));
        }
        let (cert, key) = self.files();
        for p in [self.dir.join(CA_FILE), cert, key] {
            if !p.is_file() {
                return Err(format!(
                    "--secure {}: {} is missing (this process is `{}`; `usg certs` makes \
                     every identity's files)",
                    self.dir.display(),
                    p.display(),
                    self.name
                ));
            }
        }
        Ok(())
    }

    /// Applies TLS and access control to `c`: every endpoint must be TLS.
    pub fn apply(&self, c: &mut zenoh::Config) -> Result<(), String> {
        let roles = self.roles()?;
        self.check(&roles)?;
        let mode = c
            .get_json("mode")
            .ok()
            .and_then(|s| serde_json::from_str::<String>(&s).ok())
            .unwrap_or_else(|| "peer".into());
        for what in ["listen/endpoints", "connect/endpoints"] {
            let eps: Vec<String> = c
                .get_json(what)
                .ok()
                .and_then(|s| serde_json::from_str::<Value>(&s).ok())
                .map(|v| endpoint_strings(&v, &mode))
                .unwrap_or_default();
            if let Some(bad) = eps.iter().find(|e| !e.starts_with("tls/")) {
                return Err(format!(
                    "--secure: endpoint `{bad}` is not TLS; on a closed bus every endpoint \
                     is `tls/HOST:PORT`"
                ));
            }
        }
        let (cert, key) = self.files();
        let path = |p: PathBuf| -> Result<String, String> {
            let p = std::fs::canonicalize(&p).map_err(|e| format!("{}: {e}", p.display()))?;
            serde_json::to_string(&p.to_string_lossy()).map_err(|e| e.to_string())
        };
        let ca = path(self.dir.join(CA_FILE))?;
        let (cert, key) = (path(cert)?, path(key)?);
        let mut set = |k: &str, v: &str| {
            c.insert_json5(k, v)
                .map_err(|e| format!("--secure: setting {k}: {e}"))
        };
        set("transport/link/tls/root_ca_certificate", &ca)?;
        set("transport/link/tls/listen_certificate", &cert)?;
        set("transport/link/tls/listen_private_key", &key)?;
        set("transport/link/tls/connect_certificate", &cert)?;
        set("transport/link/tls/connect_private_key", &key)?;
        set("transport/link/tls/enable_mtls", "true")?;
        set("transport/link/tls/verify_name_on_connect", "false")?;
        set("transport/link/tls/close_link_on_expiration", "true")?;
        set("access_control", &access_control(roles.actors).to_string())?;
        Ok(())
    }
}

/// The certificate and key files of identity `name` in `dir`.
pub fn identity_files(dir: &Path, name: &str) -> (PathBuf, PathBuf) {
    (
        dir.join(format!("{name}.pem")),
        dir.join(format!("{name}.key")),
    )
}

/// The endpoints a session in `mode` uses from a Zenoh endpoints value: a list, or a
/// per-mode map of lists (Zenoh's default listens on `tcp/[::]:0` as a peer, on nothing as
/// a client).
fn endpoint_strings(v: &Value, mode: &str) -> Vec<String> {
    match v {
        Value::String(s) => vec![s.clone()],
        Value::Array(a) => a.iter().flat_map(|e| endpoint_strings(e, mode)).collect(),
        Value::Object(m) => m
            .get(mode)
            .map(|e| endpoint_strings(e, mode))
            .unwrap_or_default(),
        _ => Vec::new(),
    }
}

const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
];

/// Zenoh's `access_control` section for a bus with `actors` actor identities (see the
/// module's table). Default deny; only TLS links are subjects at all.
pub fn access_control(actors: u32) -> Value {
    let mut rules = vec![
        json!({"id": "send", "messages": ALL_MESSAGES, "flows": ["egress"],
               "permission": "allow", "key_exprs": ["**"]}),
        json!({"id": "watch", "flows": ["ingress"], "permission": "allow",
               "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber",
                            "liveliness_query"],
               "key_exprs": ["usg/**"]}),
        json!({"id": "forward", "flows": ["ingress"], "permission": "allow",
               "messages": ALL_MESSAGES, "key_exprs": ["**"]}),
    ];
    let own = |id: &str, puts: Vec<String>, answers: Vec<String>, token: String| {
        let mut r = vec![
            json!({"id": format!("{id}-put"), "flows": ["ingress"], "permission": "allow",
                   "messages": ["put"], "key_exprs": puts}),
            json!({"id": format!("{id}-alive"), "flows": ["ingress"], "permission": "allow",
                   "messages": ["liveliness_token", "reply"], "key_exprs": [token]}),
        ];
        if !answers.is_empty() {
            r.push(json!({"id": format!("{id}-answer"), "flows": ["ingress"],
                          "permission": "allow", "messages": ["declare_queryable", "reply"],
                          "key_exprs": answers}));
        }
        r
    };
    let k = |s: &str| format!("usg/*/{s}");
    rules.extend(own(
        "learner",
        [
            "weights/*",
            "flow",
            "pool/**",
            "ci/weights",
            "status/learner/*",
            "metrics/learner/*",
        ]
        .map(k)
        .into(),
        ["weights/*", "pool/**", "ci/weights"].map(k).into(),
        k("alive/learner/*"),
    ));
    rules.extend(own(
        "commander",
        ["intentions/*", "status/commander/*", "metrics/commander/*"]
            .map(k)
            .into(),
        Vec::new(),
        k("alive/commander/*"),
    ));
    let mut subjects = vec![
        json!({"id": "anyone", "link_protocols": ["tls"]}),
        json!({"id": "learner", "link_protocols": ["tls"], "cert_common_names": ["learner"]}),
        json!({"id": "commander", "link_protocols": ["tls"], "cert_common_names": ["commander"]}),
        json!({"id": "router", "link_protocols": ["tls"], "cert_common_names": ["router"]}),
    ];
    let mut policies = vec![
        json!({"rules": ["send", "watch"], "subjects": ["anyone"]}),
        json!({"rules": ["forward"], "subjects": ["router"]}),
        json!({"rules": ["learner-put", "learner-alive", "learner-answer"],
               "subjects": ["learner"]}),
        json!({"rules": ["commander-put", "commander-alive"], "subjects": ["commander"]}),
    ];
    for a in 0..actors {
        let id = actor_name(a);
        rules.extend(own(
            &id,
            vec![
                k(&format!("transitions/*/{a}")),
                k(&format!("reports/{a}")),
                k(&format!("truth/{a}")),
                k(&format!("ci/records/{a}")),
                k(&format!("status/actor/{a}")),
                k(&format!("metrics/actor/{a}")),
            ],
            Vec::new(),
            k(&format!("alive/actor/{a}")),
        ));
        subjects.push(json!({"id": id, "link_protocols": ["tls"], "cert_common_names": [id]}));
        policies.push(
            json!({"rules": [format!("{id}-put"), format!("{id}-alive")],
                             "subjects": [id]}),
        );
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}
