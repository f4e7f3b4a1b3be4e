//! A closed bus: TLS with mutual authentication between every role, and Zenoh's access
//! control so that each role may publish only what is its own.
//!
//! One switch, `--secure DIR`, turns it on for a process. `DIR` holds what `usg certs DIR`
//! made (or the part of it one machine needs):
//!
//! * `ca.pem` — the run's own certificate authority, the only one the roles trust;
//! * `<name>.pem` and `<name>.key` — this process's certificate and private key, whose common
//!   name is its identity: `learner`, `commander`, `actor-<id>`, `monitor`, `router`;
//! * `roles.json` — how many actor identities exist and, where the set is bound to one run,
//!   its name (`{"actors": N, "run": "NAME"}`), for the access rules.
//!
//! Identity is the certificate's common name under the run's CA; host names are not checked
//! (`verify_name_on_connect` is off), so one set of certificates serves any addresses. A
//! link that is not TLS is refused: every endpoint must be `tls/…`.
//!
//! The access rules ([`access_control`]) are the same in every process and enforced by
//! every session on what reaches it (ingress); whatever a session sends is allowed out. Any
//! authenticated process may subscribe, query and watch liveliness under the run's keys
//! (`usg/**`, or `usg/<run>/**` where the set is bound to a run). Beyond
//! that:
//!
//! | identity | may publish | may answer queries on | liveliness token |
//! |---|---|---|---|
//! | `learner` | `weights/*`, `flow`, `ci/weights`, `status/learner/*`, `metrics/learner/*`, `pool/uav`, `pool/ugv` | `weights/*`, `ci/weights`, `pool/uav/*`, `pool/ugv/*` | `alive/learner/*` |
//! | `commander` | `intentions/*`, `status/commander/*`, `metrics/commander/*` | – | `alive/commander/*` |
//! | `actor-<id>` | `transitions/uav/<id>`, `transitions/ugv/<id>`, `reports/<id>`, `truth/<id>`, `ci/records/<id>`, `status/actor/<id>`, `metrics/actor/<id>` | – | `alive/actor/<id>` |
//! | `monitor` | – | – | – |
//! | `router` | everything (it forwards; it enforces the same rules on what it receives) | | |
//!
//! The table is [`Keys::grants`], written with the methods the roles build their keys with.
//! The keys are relative to `usg/<run>/`: the bound run's alone where `roles.json` names one
//! (`usg certs --run NAME`; a process of another run is refused at start, and its
//! certificate opens nothing in this run), any run where it does not. Payloads that name an actor are
//! checked against the key they came on by their readers (the learner's inlet, the
//! commander), so an actor cannot speak for another even inside its own keys.

use crate::{Keys, Speaker};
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
    /// The one run whose keys the rules open (`usg/<run>/…`); none: every run's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<String>,
}

impl Roles {
    /// Reads and checks `dir`'s roles file, naming it in any error.
    pub fn read(dir: &Path) -> Result<Roles, String> {
        let p = dir.join(ROLES_FILE);
        let text = std::fs::read_to_string(&p).map_err(|e| {
            format!(
                "reading {}: {e} (make the directory with `usg certs`)",
                p.display()
            )
        })?;
        let r: Roles = serde_json::from_str(&text)
            .map_err(|e| format!("{} is not a roles file: {e}", p.display()))?;
        if r.actors > MAX_ACTORS {
            return Err(format!(
                "{} names {} actors, more than {MAX_ACTORS}",
                p.display(),
                r.actors
            ));
        }
        if let Some(run) = &r.run {
            crate::Keys::new(run).map_err(|e| format!("{} binds run `{run}`: {e}", p.display()))?;
        }
        Ok(r)
    }
}

/// How long before its certificate expires a process warns, seconds (a day).
pub const EXPIRY_WARNING_S: i64 = 24 * 3600;

/// The learner's identity.
pub const LEARNER: &str = "learner";
/// The commander's identity.
pub const COMMANDER: &str = "commander";
/// A monitor's identity: it may watch, never publish.
pub const MONITOR: &str = "monitor";
/// A router's identity.
pub const ROUTER: &str = "router";

/// The identity of an actor.
pub fn actor_name(id: u32) -> String {
    format!("actor-{id}")
}

/// Every identity of a bus with `actors` actors.
pub fn identities(actors: u32) -> Vec<String> {
    let mut v: Vec<String> = [LEARNER, COMMANDER, MONITOR, ROUTER]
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
    /// The run this process takes part in, checked against the run `roles.json` binds;
    /// none for a process of no run (a router).
    #[serde(default)]
    pub run: Option<String>,
}

impl Secure {
    pub fn new(dir: impl Into<PathBuf>, name: impl Into<String>) -> Secure {
        Secure {
            dir: dir.into(),
            name: name.into(),
            run: None,
        }
    }

    /// The same identity, taking part in `run`.
    pub fn in_run(mut self, run: impl Into<String>) -> Secure {
        self.run = Some(run.into());
        self
    }

    /// This identity's certificate and key files.
    pub fn files(&self) -> (PathBuf, PathBuf) {
        identity_files(&self.dir, &self.name)
    }

    /// Reads `roles.json`, naming the file in any error.
    pub fn roles(&self) -> Result<Roles, String> {
        Roles::read(&self.dir).map_err(|e| format!("--secure {}: {e}", self.dir.display()))
    }

    /// Checks that the files exist and that the identity is one the roles file knows.
    fn check(&self, roles: &Roles) -> Result<(), String> {
        if let (Some(bound), Some(run)) = (&roles.run, &self.run)
            && bound != run
        {
            return Err(format!(
                "--secure {}: these certificates are for run `{bound}` (roles.json), this \
                 process is in run `{run}`: give it --run {bound}, or make this run's \
                 certificates with `usg certs DIR --run {run}`",
                self.dir.display()
            ));
        }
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
        set("access_control", &access_control(&roles).to_string())?;
        Ok(())
    }

    /// Fails on an expired certificate, warns of one that expires within
    /// [`EXPIRY_WARNING_S`], and otherwise starts a thread that warns that long before it
    /// does (a link closes when its certificate expires: `close_link_on_expiration`).
    pub fn watch_expiry(&self) -> Result<(), String> {
        let (cert, _) = self.files();
        let pem = std::fs::read(&cert)
            .map_err(|e| format!("--secure: reading {}: {e}", cert.display()))?;
        let left = certificate(&pem)
            .map_err(|e| format!("--secure: {}: {e}", cert.display()))?
            .not_after
            - unix_now();
        let name = self.name.clone();
        if left <= 0 {
            return Err(format!(
                "--secure: {}'s certificate {} expired {} h ago; make new ones with `usg certs`",
                name,
                cert.display(),
                -left / 3600
            ));
        }
        if left <= EXPIRY_WARNING_S {
            tracing::warn!(
                "{name}'s certificate {} expires in {:.1} h: its links close then",
                cert.display(),
                left as f64 / 3600.0
            );
            return Ok(());
        }
        let spawned = std::thread::Builder::new()
            .name("cert-expiry".into())
            .spawn(move || {
                let wait = (left - EXPIRY_WARNING_S).max(0) as u64;
                std::thread::sleep(std::time::Duration::from_secs(wait));
                tracing::warn!(
                    "{name}'s certificate {} expires in 24 h: its links close then; make new \
                     ones with `usg certs`",
                    cert.display()
                );
            });
        if let Err(e) = spawned {
            tracing::warn!("no expiry warning for {}: {e}", self.name);
        }
        Ok(())
    }
}

fn unix_now() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64)
}

/// What the roles and `usg certs` read of a certificate.
pub struct CertificateInfo {
    /// The end of its validity, Unix seconds.
    pub not_after: i64,
    /// Its subject public key.
    pub public_key: Vec<u8>,
}

/// Reads a PEM certificate.
pub fn certificate(pem: &[u8]) -> Result<CertificateInfo, String> {
    let (_, pem) =
        x509_parser::pem::parse_x509_pem(pem).map_err(|e| format!("not a PEM certificate: {e}"))?;
    let x = pem
        .parse_x509()
        .map_err(|e| format!("not an X.509 certificate: {e}"))?;
    Ok(CertificateInfo {
        not_after: x.validity().not_after.timestamp(),
        public_key: x.public_key().subject_public_key.data.to_vec(),
    })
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

/// Zenoh's `access_control` section for the identities of `roles` (see the module's
/// table, made from [`Keys::grants`]), under the run it binds or any run. Default deny;
/// only TLS links are subjects.
pub fn access_control(roles: &Roles) -> Value {
    let keys = match roles.run.as_deref() {
        // A roles file's run name is checked when it is read ([`Roles::read`]).
        Some(run) => Keys::rooted(run),
        None => Keys::any_run(),
    };
    let mut rules = vec![
        json!({"id": "send", "messages": ALL_MESSAGES, "flows": ["egress"],
               "permission": "allow", "key_exprs": ["**"]}),
        json!({"id": "watch", "flows": ["ingress"], "permission": "allow",
               "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber",
                            "liveliness_query"],
               "key_exprs": [keys.all()]}),
        json!({"id": "forward", "flows": ["ingress"], "permission": "allow",
               "messages": ALL_MESSAGES, "key_exprs": ["**"]}),
    ];
    let mut subjects = vec![json!({"id": "anyone", "link_protocols": ["tls"]})];
    let mut policies = vec![json!({"rules": ["send", "watch"], "subjects": ["anyone"]})];
    // One identity: its certificate's name as a subject, and the rules of what it may
    // publish, answer queries on and hold a liveliness token on.
    let speakers = [(LEARNER.to_string(), Speaker::Learner)]
        .into_iter()
        .chain([(COMMANDER.to_string(), Speaker::Commander)])
        .chain((0..roles.actors).map(|a| (actor_name(a), Speaker::Actor(a))));
    for (name, who) in speakers {
        let g = keys.grants(who);
        subjects.push(json!({"id": name, "link_protocols": ["tls"], "cert_common_names": [name]}));
        let mut own = vec![
            json!({"id": format!("{name}-put"), "flows": ["ingress"], "permission": "allow",
                   "messages": ["put"], "key_exprs": g.puts}),
            json!({"id": format!("{name}-alive"), "flows": ["ingress"], "permission": "allow",
                   "messages": ["liveliness_token", "reply"], "key_exprs": [g.token]}),
        ];
        if !g.answers.is_empty() {
            own.push(json!({"id": format!("{name}-answer"), "flows": ["ingress"],
                            "permission": "allow", "messages": ["declare_queryable", "reply"],
                            "key_exprs": g.answers}));
        }
        let ids: Vec<Value> = own.iter().map(|r| r["id"].clone()).collect();
        policies.push(json!({"rules": ids, "subjects": [name]}));
        rules.extend(own);
    }
    // The router forwards what it let in: the sessions behind it take all it sends.
    subjects.push(json!({"id": ROUTER, "link_protocols": ["tls"], "cert_common_names": [ROUTER]}));
    policies.push(json!({"rules": ["forward"], "subjects": [ROUTER]}));
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every key expression of the rules, with the id of the rule it is in.
    fn keys(acl: &Value) -> Vec<(String, String)> {
        acl["rules"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| {
                let id = r["id"].as_str().unwrap().to_string();
                r["key_exprs"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(move |k| (id.clone(), k.as_str().unwrap().to_string()))
            })
            .collect()
    }

    #[test]
    fn a_set_bound_to_a_run_opens_that_runs_keys_alone() {
        let bound = Roles {
            actors: 2,
            run: Some("r1".into()),
        };
        let any = Roles {
            actors: 2,
            run: None,
        };
        for (id, k) in keys(&access_control(&bound)) {
            // Only what a session sends, and what the router forwards, is not run-scoped.
            let open = id == "send" || id == "forward";
            assert!(
                k.starts_with("usg/r1/") || (open && k == "**"),
                "rule {id} opens {k}"
            );
        }
        let any_keys = keys(&access_control(&any));
        assert!(any_keys.iter().any(|(_, k)| k == "usg/*/transitions/ugv/1"));
        assert!(
            any_keys
                .iter()
                .any(|(id, k)| id == "watch" && k == "usg/*/**")
        );
    }

    /// Whether `who`'s rules (its own and everyone's) let `msg` in on `key`: with `strict`,
    /// whether any rule's key expression merely intersects it.
    fn allows(acl: &Value, who: &str, msg: &str, key: &str, strict: bool) -> bool {
        use zenoh::key_expr::KeyExpr;
        let key = KeyExpr::try_from(key.to_string()).unwrap();
        let mine = |p: &&Value| {
            p["subjects"]
                .as_array()
                .unwrap()
                .iter()
                .any(|s| s == who || s == "anyone")
        };
        let ids: Vec<&Value> = acl["policies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(mine)
            .flat_map(|p| p["rules"].as_array().unwrap())
            .collect();
        acl["rules"].as_array().unwrap().iter().any(|r| {
            ids.contains(&&r["id"])
                && r["flows"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|f| f == "ingress")
                && r["messages"].as_array().unwrap().iter().any(|m| m == msg)
                && r["key_exprs"].as_array().unwrap().iter().any(|k| {
                    let k = KeyExpr::try_from(k.as_str().unwrap().to_string()).unwrap();
                    if strict {
                        k.intersects(&key)
                    } else {
                        k.includes(&key)
                    }
                })
        })
    }

    /// Every key a role publishes on, answers on or holds its token on is open to that
    /// identity and to no other (not even by a pattern that overlaps it); the monitor may
    /// do none of it.
    #[test]
    fn each_identity_may_use_its_own_keys_and_no_other() {
        use crate::{Role, Team};
        let roles = Roles {
            actors: 3,
            run: Some("r1".into()),
        };
        let acl = access_control(&roles);
        let k = Keys::new("r1").unwrap();
        let (put, answer, token) = ("put", "declare_queryable", "liveliness_token");
        let mut uses: Vec<(String, &str, String)> = Vec::new();
        let learner = LEARNER.to_string();
        for t in [Team::Uav, Team::Ugv] {
            uses.push((learner.clone(), put, k.weights(t)));
            uses.push((learner.clone(), put, k.pool(t)));
            uses.push((learner.clone(), answer, k.all_pool_weights(t)));
            uses.push((learner.clone(), "reply", k.pool_weights(t, 5)));
            uses.push((learner.clone(), "reply", k.weights(t)));
        }
        for key in [k.flow(), k.ci_weights(), k.status(Role::Learner, 0)] {
            uses.push((learner.clone(), put, key));
        }
        uses.push((learner.clone(), put, k.metrics(Role::Learner, 0)));
        uses.push((learner.clone(), answer, k.all_weights()));
        uses.push((learner.clone(), answer, k.ci_weights()));
        uses.push((learner.clone(), token, k.alive(Role::Learner, 0)));
        let commander = COMMANDER.to_string();
        for key in [k.status(Role::Commander, 0), k.metrics(Role::Commander, 0)] {
            uses.push((commander.clone(), put, key));
        }
        uses.push((commander.clone(), token, k.alive(Role::Commander, 0)));
        for a in 0..3 {
            uses.push((commander.clone(), put, k.intention(a)));
            let me = actor_name(a);
            for key in [
                k.transitions(Team::Uav, a),
                k.transitions(Team::Ugv, a),
                k.report(a),
                k.truth(a),
                k.ci_records(a),
                k.status(Role::Actor, a),
                k.metrics(Role::Actor, a),
            ] {
                uses.push((me.clone(), put, key));
            }
            uses.push((me.clone(), token, k.alive(Role::Actor, a)));
        }
        let everyone: Vec<String> = [LEARNER, COMMANDER, MONITOR]
            .map(String::from)
            .into_iter()
            .chain((0..3).map(actor_name))
            .collect();
        for (who, msg, key) in &uses {
            assert!(
                allows(&acl, who, msg, key, false),
                "{who} may not {msg} {key}"
            );
            for other in everyone.iter().filter(|o| *o != who) {
                assert!(
                    !allows(&acl, other, msg, key, true),
                    "{other} may {msg} {key}, which is {who}'s"
                );
            }
        }
        // Nobody may delete, and a wildcard put on a run's keys is nobody's.
        for who in &everyone {
            assert!(
                !allows(&acl, who, "delete", &k.all(), true),
                "{who} deletes"
            );
            assert!(!allows(&acl, who, put, &k.all(), false), "{who} puts on **");
        }
    }

    #[test]
    fn an_old_roles_file_reads_as_any_run_and_a_bound_one_refuses_other_runs() {
        let old: Roles = serde_json::from_str(r#"{"actors": 3}"#).unwrap();
        assert_eq!(old.run, None);
        assert_eq!(serde_json::to_string(&old).unwrap(), r#"{"actors":3}"#);
        let bound = Roles {
            actors: 3,
            run: Some("r1".into()),
        };
        let dir = std::env::temp_dir().join(format!("usg-secure-{}", std::process::id()));
        let me = Secure::new(&dir, "actor-0");
        // The run check comes first: no files are needed to refuse another run.
        let e = me.clone().in_run("r2").check(&bound).unwrap_err();
        assert!(e.contains("for run `r1`") && e.contains("run `r2`"), "{e}");
        // The same run, or a process of no run (a router), gets past it to the files.
        for s in [me.clone().in_run("r1"), Secure::new(&dir, "router")] {
            let e = s.check(&bound).unwrap_err();
            assert!(e.contains("is missing"), "{e}");
        }
    }
}
