//! The one place where every message on the USG bus is defined: types, key expressions,
//! encodings and the schema version.
//!
//! * Key expressions live under a run namespace, `usg/<run>/…`, built only by [`Keys`].
//! * Bulk topics (transition batches, weights) are bincode 2 behind [`encode_bulk`] /
//!   [`decode_bulk`]; topics a person watches (metrics, status, situation reports,
//!   intentions) are JSON behind [`encode_json`] / [`decode_json`], readable with a stock
//!   Zenoh client.
//! * Every message carries [`SCHEMA_VERSION`]; a message of another version is refused with
//!   an error naming both versions, never decoded as garbage.
//! * Decoding never panics: failures are [`DecodeError`] values that a subscriber counts
//!   and drops. Transition batches are checked for consistent shapes and finite values
//!   ([`TransitionBatch::validate`]) so that nothing non-finite reaches a replay pool.
//!
//! * [`session`] opens a Zenoh session from the options every role takes on its command
//!   line (`--mode`, `--connect`, `--listen`).

pub mod command;
pub mod secure;
pub mod session;

pub use command::{
    CI_FEATURES, CiRecord, CiRecords, GroundTruth, Intention, Order, Requester, SituationReport,
    Source, Supplement, TrueUgv, UavOrder, UavPose, UgvBelief,
};

use serde::{Deserialize, Serialize, de::DeserializeOwned};
use std::collections::BTreeMap;

/// Version of the wire schema. Bumped whenever any message layout changes.
/// 2: float arrays of bulk messages travel as little-endian byte strings.
/// 3: the commander's messages ([`command`]): situation reports with beliefs and requests,
/// intentions with supplements and orders, and the oracle's ground truth.
/// 4: typed role states ([`RoleState`]), the learner's flow control on its own key
/// ([`Flow`]), and weights stamped with the learner's incarnation and scenario.
pub const SCHEMA_VERSION: u16 = 5;

/// The UAV algorithms, as weights messages name them (`Weights::algo`), that run the
/// Continuous Interaction mechanism: their actors ask a commander as the learner's μ_CI
/// says. An actor told nothing about asking takes its rule from this list.
pub const CI_ALGOS: [&str; 3] = ["pdrm-maddpg-ci", "acs-acl", "fre-ale"];

/// Four bytes that open every bulk message: "USG" and a format byte.
const BULK_MAGIC: [u8; 4] = *b"USGb";

/// The largest bulk message a decoder accepts, bytes. Bounds the allocation a malformed
/// length prefix could ask for.
pub const MAX_BULK_BYTES: usize = 64 << 20;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("not a USG bulk message (bad magic bytes)")]
    BadMagic,
    #[error("message has schema version {got}, this build speaks version {want}")]
    Version { got: u16, want: u16 },
    #[error("message is a {got}, expected a {want}")]
    WrongKind {
        got: &'static str,
        want: &'static str,
    },
    #[error("message is larger than {MAX_BULK_BYTES} bytes")]
    TooLarge,
    #[error("malformed message: {0}")]
    Malformed(String),
    #[error("invalid message: {0}")]
    Invalid(String),
}

/// A valid run name: non-empty, at most 64 characters of `[A-Za-z0-9_-.]`, so it is one
/// chunk of a key expression with no wildcard or separator in it.
pub fn check_run_name(run: &str) -> Result<(), String> {
    let ok = !run.is_empty()
        && run.len() <= 64
        && run
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c));
    if ok {
        Ok(())
    } else {
        Err(format!(
            "run name `{run}` is not allowed: use 1–64 characters from A–Z, a–z, 0–9, `_`, `-`, `.`"
        ))
    }
}

/// Which side a message is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Team {
    Uav,
    Ugv,
}

impl Team {
    /// Both teams, UAVs first: the order of arrays indexed by [`Team::index`].
    pub const ALL: [Team; 2] = [Team::Uav, Team::Ugv];

    /// 0 for the UAVs, 1 for the UGVs.
    pub fn index(self) -> usize {
        self as usize
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Team::Uav => "uav",
            Team::Ugv => "ugv",
        }
    }
}

/// Which kind of process publishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Learner,
    Actor,
    Commander,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Learner => "learner",
            Role::Actor => "actor",
            Role::Commander => "commander",
        }
    }
}

/// Every key expression of one run. The only place key strings are built; the access
/// rules of a closed bus are made from its [`grants`](Keys::grants).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    root: String,
}

impl Keys {
    pub fn new(run: &str) -> Result<Self, String> {
        check_run_name(run)?;
        Ok(Keys::rooted(run))
    }
    /// The keys under `usg/<run>`, the name unchecked.
    fn rooted(run: &str) -> Keys {
        Keys {
            root: format!("usg/{run}"),
        }
    }
    /// Transition batches of one team from one actor (binary): the key names the actor, so
    /// a closed bus can let each actor publish under its own id only, and the learner
    /// checks that the batch says the same.
    pub fn transitions(&self, team: Team, actor: u32) -> String {
        format!("{}/transitions/{}/{actor}", self.root, team.as_str())
    }
    /// Every actor's transition batches of one team, for the learner.
    pub fn all_transitions(&self, team: Team) -> String {
        format!("{}/transitions/{}/*", self.root, team.as_str())
    }
    /// The actor a per-actor key of this run belongs to (its last segment: transitions,
    /// metrics and status of an actor, reports, truth, CI records), if it is one.
    pub fn actor_of(&self, key: &str) -> Option<u32> {
        let rest = key.strip_prefix(&self.root)?.strip_prefix('/')?;
        let (head, id) = rest.rsplit_once('/')?;
        let per_actor = head == "transitions/uav"
            || head == "transitions/ugv"
            || head == "metrics/actor"
            || head == "status/actor"
            || head == "reports"
            || head == "truth"
            || head == "ci/records";
        if !per_actor
            || !id.bytes().all(|b| b.is_ascii_digit())
            || (id.len() > 1 && id.starts_with('0'))
        {
            return None;
        }
        id.parse().ok()
    }
    /// Versioned policy weights of one team, from the learner (binary).
    pub fn weights(&self, team: Team) -> String {
        format!("{}/weights/{}", self.root, team.as_str())
    }
    /// Both teams' weights, for the learner's queryable that answers late joiners.
    pub fn all_weights(&self) -> String {
        format!("{}/weights/*", self.root)
    }
    /// Metrics of one process (JSON).
    pub fn metrics(&self, role: Role, id: u32) -> String {
        format!("{}/metrics/{}/{id}", self.root, role.as_str())
    }
    /// The run's root, `usg/<run>/`: what every key of the run starts with.
    pub fn root(&self) -> String {
        format!("{}/", self.root)
    }
    /// Every key of the run, for a monitor.
    pub fn all(&self) -> String {
        format!("{}/**", self.root)
    }
    /// Every liveliness token of the run.
    pub fn all_alive(&self) -> String {
        format!("{}/alive/**", self.root)
    }
    /// The learner's flow control for the actors (JSON, [`Flow`]).
    pub fn flow(&self) -> String {
        format!("{}/flow", self.root)
    }
    /// Every metrics key of the run, for a subscriber.
    pub fn all_metrics(&self) -> String {
        format!("{}/metrics/**", self.root)
    }
    /// Every metrics key of one role (`metrics/actor/*`).
    pub fn role_metrics(&self, role: Role) -> String {
        format!("{}/metrics/{}/*", self.root, role.as_str())
    }
    /// Status of one process (JSON).
    pub fn status(&self, role: Role, id: u32) -> String {
        format!("{}/status/{}/{id}", self.root, role.as_str())
    }
    /// The liveliness token of one process: Zenoh withdraws it when the process ends or
    /// its link is lost, however it died.
    pub fn alive(&self, role: Role, id: u32) -> String {
        format!("{}/alive/{}/{id}", self.root, role.as_str())
    }
    /// Every liveliness token of one role (`alive/actor/*`).
    pub fn role_alive(&self, role: Role) -> String {
        format!("{}/alive/{}/*", self.root, role.as_str())
    }
    /// The process id in a liveliness key of `role` ([`alive`](Self::alive)), if it is one.
    pub fn alive_id(&self, role: Role, key: &str) -> Option<u32> {
        key.strip_prefix(&format!("{}/alive/{}/", self.root, role.as_str()))?
            .parse()
            .ok()
    }
    /// Situation reports from one actor to the commander (JSON, [`SituationReport`]).
    pub fn report(&self, actor: u32) -> String {
        format!("{}/reports/{actor}", self.root)
    }
    /// Every actor's situation reports, for the commander.
    pub fn all_reports(&self) -> String {
        format!("{}/reports/*", self.root)
    }
    /// The commander's answers to one actor (JSON, [`Intention`]).
    pub fn intention(&self, actor: u32) -> String {
        format!("{}/intentions/{actor}", self.root)
    }
    /// Every answer, for a person watching.
    pub fn all_intentions(&self) -> String {
        format!("{}/intentions/*", self.root)
    }
    /// Ground truth of one actor's simulator copies, for an oracle commander only (JSON,
    /// [`GroundTruth`]). Published only in oracle mode; no policy reads it.
    pub fn truth(&self, actor: u32) -> String {
        format!("{}/truth/{actor}", self.root)
    }
    /// Every actor's ground truth, for the oracle commander.
    pub fn all_truth(&self) -> String {
        format!("{}/truth/*", self.root)
    }
    /// One actor's finished requests, for the learner's interaction history D_CI (JSON,
    /// [`CiRecords`]).
    pub fn ci_records(&self, actor: u32) -> String {
        format!("{}/ci/records/{actor}", self.root)
    }
    pub fn all_ci_records(&self) -> String {
        format!("{}/ci/records/*", self.root)
    }
    /// The interaction strategy μ_CI's weights, from the learner (binary [`Weights`] of the
    /// UAV team, algorithm `mu-ci`); outside `weights/*`, so the policy clients never see it.
    pub fn ci_weights(&self) -> String {
        format!("{}/ci/weights", self.root)
    }
    /// The opponent pool of one team: which frozen snapshots it holds (JSON, [`Pool`]).
    pub fn pool(&self, team: Team) -> String {
        format!("{}/pool/{}", self.root, team.as_str())
    }
    /// One snapshot of the pool, answered on request by the learner's queryable (binary
    /// [`Weights`], whose version is the snapshot's id).
    pub fn pool_weights(&self, team: Team, id: u64) -> String {
        format!("{}/pool/{}/{id}", self.root, team.as_str())
    }
    /// Every snapshot of one team's pool, for the learner's queryable.
    pub fn all_pool_weights(&self, team: Team) -> String {
        format!("{}/pool/{}/*", self.root, team.as_str())
    }
    /// Every status key of one role (`status/actor/*`).
    pub fn role_status(&self, role: Role) -> String {
        format!("{}/status/{}/*", self.root, role.as_str())
    }
    /// The keys of every run as patterns (`usg/*/…`), for access rules that bind no run.
    pub fn any_run() -> Keys {
        Keys::rooted("*")
    }

    /// What `who` may do on this run's keys beyond watching them: the table the closed
    /// bus's access rules are made from ([`secure::access_control`]), written with the same
    /// methods the roles publish with, so a key and its rule cannot drift apart.
    pub fn grants(&self, who: Speaker) -> Grants {
        let teams = [Team::Uav, Team::Ugv];
        match who {
            Speaker::Learner => Grants {
                puts: [
                    self.all_weights(),
                    self.flow(),
                    self.ci_weights(),
                    self.role_status(Role::Learner),
                    self.role_metrics(Role::Learner),
                ]
                .into_iter()
                .chain(teams.map(|t| self.pool(t)))
                .collect(),
                answers: [self.all_weights(), self.ci_weights()]
                    .into_iter()
                    .chain(teams.map(|t| self.all_pool_weights(t)))
                    .collect(),
                token: self.role_alive(Role::Learner),
            },
            Speaker::Commander => Grants {
                puts: vec![
                    self.all_intentions(),
                    self.role_status(Role::Commander),
                    self.role_metrics(Role::Commander),
                ],
                answers: Vec::new(),
                token: self.role_alive(Role::Commander),
            },
            Speaker::Actor(a) => Grants {
                puts: teams
                    .map(|t| self.transitions(t, a))
                    .into_iter()
                    .chain([
                        self.report(a),
                        self.truth(a),
                        self.ci_records(a),
                        self.status(Role::Actor, a),
                        self.metrics(Role::Actor, a),
                    ])
                    .collect(),
                answers: Vec::new(),
                token: self.alive(Role::Actor, a),
            },
        }
    }
}

/// An identity of a closed bus that speaks on a run's keys (a monitor and a router only
/// listen and forward).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Speaker {
    Learner,
    Commander,
    Actor(u32),
}

/// What one [`Speaker`] may do on a run's keys beyond watching them ([`Keys::grants`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grants {
    /// Keys it may publish on.
    pub puts: Vec<String>,
    /// Keys it may answer queries on (declare a queryable, reply).
    pub answers: Vec<String>,
    /// The key of its liveliness token.
    pub token: String,
}

/// The attachment a process puts on every transition batch it publishes: its speaker
/// nonce, drawn once per process, 8 bytes little-endian. Two processes that speak as one
/// actor id carry two nonces, and the learner refuses the second ([`speaker_of`]).
pub fn speaker_attachment(nonce: u64) -> [u8; 8] {
    nonce.to_le_bytes()
}

/// The speaker nonce of a batch's attachment; None for no attachment or one of another
/// length (a publisher that names no speaker is a speaker of its own, "none").
pub fn speaker_of(attachment: Option<&[u8]>) -> Option<u64> {
    attachment
        .and_then(|a| <[u8; 8]>::try_from(a).ok())
        .map(u64::from_le_bytes)
}

/// Whether a message that says it is actor `actor_id`'s came on that actor's key (`from`,
/// from [`Keys::actor_of`]; `None`: a key of no actor): an actor cannot speak for another.
pub fn speaks_for(from: Option<u32>, actor_id: u32) -> Result<(), DecodeError> {
    if from == Some(actor_id) {
        return Ok(());
    }
    Err(DecodeError::Invalid(format!(
        "it says it is actor {actor_id}'s, on {}",
        from.map_or("a key of no actor".into(), |a| format!("actor {a}'s key"))
    )))
}

/// A batch of transitions of one team from one actor. Arrays are flat and step-major:
/// `obs[(s * n_agents + a) * obs_dim + k]`.
///
/// # Shapes
/// * `obs`, `next_obs`: `[steps, n_agents, obs_dim]`
/// * `act`: `[steps, n_agents, act_dim]`
/// * `reward`: `[steps, n_agents]` (UAVs: member reward; UGVs: their own)
/// * `team_reward`: `[steps]` (UAVs: the whole reward; UGVs: their mean)
/// * `terminal`: `[steps]` (true only where an episode ended by something other than the
///   time limit, so the critic does not bootstrap past it)
/// * `volition`: `[steps]` (whether the team acted on its own or under a commander's
///   intention: the tag the volition share buffer pool sorts by)
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransitionBatch {
    pub team: Team,
    pub actor_id: u32,
    /// Weights version the actions were taken with.
    pub policy_version: u64,
    /// Sequence number of this batch from this actor, from 0, for counting losses.
    pub seq: u64,
    pub steps: u32,
    pub n_agents: u16,
    pub obs_dim: u16,
    pub act_dim: u16,
    #[serde(with = "f32_le")]
    pub obs: Vec<f32>,
    #[serde(with = "f32_le")]
    pub act: Vec<f32>,
    #[serde(with = "f32_le")]
    pub reward: Vec<f32>,
    #[serde(with = "f32_le")]
    pub team_reward: Vec<f32>,
    #[serde(with = "f32_le")]
    pub next_obs: Vec<f32>,
    pub terminal: Vec<bool>,
    pub volition: Vec<Volition>,
}

/// Where one step's actions came from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Volition {
    /// The team acted on its own.
    #[default]
    Autonomous,
    /// Under the combat intention that answered `request` of the batch's actor.
    Commanded { source: Source, request: u64 },
}

impl TransitionBatch {
    /// A batch of no steps from actor `actor_id` of `team`, of `n` agents with
    /// observations of `obs_dim` and actions of `act_dim` (version and number 0).
    pub fn empty(team: Team, actor_id: u32, n: usize, obs_dim: usize, act_dim: usize) -> Self {
        TransitionBatch {
            team,
            actor_id,
            policy_version: 0,
            seq: 0,
            steps: 0,
            n_agents: n as u16,
            obs_dim: obs_dim as u16,
            act_dim: act_dim as u16,
            obs: Vec::new(),
            act: Vec::new(),
            reward: Vec::new(),
            team_reward: Vec::new(),
            next_obs: Vec::new(),
            terminal: Vec::new(),
            volition: Vec::new(),
        }
    }

    /// Steps taken under a commander's intention.
    pub fn commanded_steps(&self) -> usize {
        self.volition
            .iter()
            .filter(|v| **v != Volition::Autonomous)
            .count()
    }

    /// Checks that every array has the length its shape says and holds only finite values.
    pub fn validate(&self) -> Result<(), DecodeError> {
        // u64 products of a u32 and two u16 cannot overflow (< 2^64).
        let (s, n) = (self.steps as u64, self.n_agents as u64);
        let (o, a) = (self.obs_dim as u64, self.act_dim as u64);
        let want = [
            ("obs", self.obs.len(), s * n * o),
            ("next_obs", self.next_obs.len(), s * n * o),
            ("act", self.act.len(), s * n * a),
            ("reward", self.reward.len(), s * n),
            ("team_reward", self.team_reward.len(), s),
            ("terminal", self.terminal.len(), s),
            ("volition", self.volition.len(), s),
        ];
        for (name, got, expect) in want {
            if got as u64 != expect {
                return Err(DecodeError::Invalid(format!(
                    "`{name}` has {got} values, its shape says {expect}"
                )));
            }
        }
        for (name, v) in [
            ("obs", &self.obs),
            ("next_obs", &self.next_obs),
            ("act", &self.act),
            ("reward", &self.reward),
            ("team_reward", &self.team_reward),
        ] {
            if let Some(k) = first_non_finite(v) {
                return Err(DecodeError::Invalid(format!(
                    "`{name}[{k}]` is {}, not a finite number",
                    v[k]
                )));
            }
        }
        Ok(())
    }
}

/// The ranges a learner takes as plausible for one team's transitions of its game: a
/// batch outside them is well formed but did not come from that game (a bug, or a peer
/// that means harm), and is refused before it reaches the replay pool.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plausible {
    /// Steps in one batch at most.
    pub max_steps: u32,
    /// |observation value| at most (next observations too).
    pub obs: f32,
    /// |action value| at most.
    pub act: f32,
    /// |reward| and |team reward| of one step at most.
    pub reward: f32,
}

/// Why a well-formed transition batch was refused as implausible.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Implausible {
    /// More steps than a batch may hold.
    Steps,
    /// An observation value out of range.
    Observation,
    /// An action value out of range.
    Action,
    /// A reward out of range.
    Reward,
}

impl Implausible {
    pub const ALL: [Implausible; 4] = [
        Implausible::Steps,
        Implausible::Observation,
        Implausible::Action,
        Implausible::Reward,
    ];

    /// The name metrics and logs give it.
    pub fn as_str(self) -> &'static str {
        match self {
            Implausible::Steps => "steps",
            Implausible::Observation => "observation",
            Implausible::Action => "action",
            Implausible::Reward => "reward",
        }
    }

    pub fn index(self) -> usize {
        self as usize
    }
}

impl TransitionBatch {
    /// Checks the batch against `p`: the reason and a sentence naming the first value
    /// outside it. Run after [`validate`](Self::validate) (lengths and finiteness).
    pub fn check_plausible(&self, p: &Plausible) -> Result<(), (Implausible, String)> {
        if self.steps > p.max_steps {
            return Err((
                Implausible::Steps,
                format!("{} steps, more than {} a batch", self.steps, p.max_steps),
            ));
        }
        for (why, name, v, bound) in [
            (Implausible::Observation, "obs", &self.obs, p.obs),
            (Implausible::Observation, "next_obs", &self.next_obs, p.obs),
            (Implausible::Action, "act", &self.act, p.act),
            (Implausible::Reward, "reward", &self.reward, p.reward),
            (
                Implausible::Reward,
                "team_reward",
                &self.team_reward,
                p.reward,
            ),
        ] {
            if let Some(k) = first_beyond(v, bound) {
                return Err((why, format!("`{name}[{k}]` is {}, beyond ±{bound}", v[k])));
            }
        }
        Ok(())
    }
}

/// The index of the first value of `v` whose magnitude exceeds `bound`; one pass without
/// an early exit in the common case, none.
fn first_beyond(v: &[f32], bound: f32) -> Option<usize> {
    let most = v.iter().fold(0f32, |m, x| m.max(x.abs()));
    if most <= bound {
        None
    } else {
        v.iter().position(|x| x.abs() > bound)
    }
}

/// The index of the first value of `v` that is NaN or infinite. The common case, none, is
/// one pass without an early exit, which the compiler vectorises; the position is looked
/// for only when there is one.
fn first_non_finite(v: &[f32]) -> Option<usize> {
    // Exponent bits all set: an infinity or a NaN.
    let bad = v.iter().fold(0u32, |acc, x| {
        acc | u32::from(x.to_bits() & 0x7f80_0000 == 0x7f80_0000)
    });
    if bad == 0 {
        None
    } else {
        v.iter().position(|x| !x.is_finite())
    }
}

/// One network's parameters, by name, flat.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tensor {
    pub name: String,
    pub shape: Vec<u32>,
    #[serde(with = "f32_le")]
    pub data: Vec<f32>,
}

/// Versioned policy weights of one team, as the learner publishes them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Weights {
    pub team: Team,
    /// Increases by one with every publication of a run.
    pub version: u64,
    /// Algorithm that produced them (`maddpg`, `pdrm-maddpg`, `il-ddpg`, …).
    pub algo: String,
    /// Which start of the learner published them ([`Flow::incarnation`]); 0 for weights
    /// read from a file. Versions restart with a learner resumed from an older checkpoint,
    /// so actors order weights by `(incarnation, version)`.
    pub incarnation: u64,
    /// The scenario the learner trains on ([`scenario_fingerprint`]); empty for weights
    /// read from a file. An actor of another scenario refuses them.
    pub scenario: String,
    pub tensors: Vec<Tensor>,
}

impl Weights {
    pub fn validate(&self) -> Result<(), DecodeError> {
        for t in &self.tensors {
            let n = t
                .shape
                .iter()
                .try_fold(1u64, |n, &d| n.checked_mul(d as u64));
            if n != Some(t.data.len() as u64) {
                return Err(DecodeError::Invalid(format!(
                    "tensor `{}` has {} values, its shape {:?} says {}",
                    t.name,
                    t.data.len(),
                    t.shape,
                    n.map_or("more than 2^64".to_string(), |n| n.to_string())
                )));
            }
            if t.data.iter().any(|x| !x.is_finite()) {
                return Err(DecodeError::Invalid(format!(
                    "tensor `{}` holds a non-finite value",
                    t.name
                )));
            }
        }
        Ok(())
    }
}

/// The bulk message kinds, as they travel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Bulk {
    Transitions(TransitionBatch),
    Weights(Weights),
}

impl Bulk {
    fn kind(&self) -> &'static str {
        match self {
            Bulk::Transitions(_) => "transition batch",
            Bulk::Weights(_) => "weights message",
        }
    }
}

/// Float arrays as one little-endian byte string: decoding is a bulk copy rather than one
/// serde call per value, which is most of what a learner's subscriber spends.
mod f32_le {
    use serde::de::{Error, Visitor};
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
        if cfg!(target_endian = "little") {
            // SAFETY: an f32 is 4 bytes with no padding and every byte may be read as a u8;
            // the slice borrows `v` for as long as it is used. On a little-endian machine
            // these are the values' little-endian bytes.
            let b = unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), v.len() * 4) };
            s.serialize_bytes(b)
        } else {
            let mut b = Vec::with_capacity(v.len() * 4);
            for x in v {
                b.extend_from_slice(&x.to_le_bytes());
            }
            s.serialize_bytes(&b)
        }
    }

    /// The little-endian f32 values of `b` (a multiple of 4 bytes long): one copy where the
    /// machine is little-endian, one conversion per value elsewhere.
    pub(super) fn floats(b: &[u8]) -> Vec<f32> {
        let n = b.len() / 4;
        let mut v: Vec<f32> = Vec::with_capacity(n);
        if cfg!(target_endian = "little") {
            // SAFETY: `v` has room for n values, 4n bytes, which `b` holds; the two do not
            // overlap; every bit pattern is a valid f32, so all n values are initialised.
            unsafe {
                std::ptr::copy_nonoverlapping(b.as_ptr(), v.as_mut_ptr().cast::<u8>(), n * 4);
                v.set_len(n);
            }
        } else {
            v.extend(
                b.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
        }
        v
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        struct Floats;
        impl<'de> Visitor<'de> for Floats {
            type Value = Vec<f32>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a byte string of little-endian f32 values")
            }
            fn visit_bytes<E: Error>(self, b: &[u8]) -> Result<Vec<f32>, E> {
                if !b.len().is_multiple_of(4) {
                    return Err(E::custom(format!(
                        "a float array of {} bytes, not a multiple of 4",
                        b.len()
                    )));
                }
                Ok(floats(b))
            }
            fn visit_byte_buf<E: Error>(self, b: Vec<u8>) -> Result<Vec<f32>, E> {
                self.visit_bytes(&b)
            }
        }
        d.deserialize_bytes(Floats)
    }
}

fn bincode_config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<MAX_BULK_BYTES>()
}

/// Encodes a bulk message: magic, schema version (u16 little-endian), bincode body.
pub fn encode_bulk(msg: &Bulk) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(&BULK_MAGIC);
    out.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
    let body = bincode::serde::encode_to_vec(msg, bincode::config::standard())
        .expect("encoding plain data into a Vec cannot fail");
    out.extend_from_slice(&body);
    out
}

/// Decodes and validates a bulk message. Never panics on any input.
pub fn decode_bulk(bytes: &[u8]) -> Result<Bulk, DecodeError> {
    if bytes.len() > MAX_BULK_BYTES + 6 {
        return Err(DecodeError::TooLarge);
    }
    if bytes.len() < 6 || bytes[..4] != BULK_MAGIC {
        return Err(DecodeError::BadMagic);
    }
    let got = u16::from_le_bytes([bytes[4], bytes[5]]);
    if got != SCHEMA_VERSION {
        return Err(DecodeError::Version {
            got,
            want: SCHEMA_VERSION,
        });
    }
    let (msg, used): (Bulk, usize) =
        // Borrowing decode: float arrays are read straight from `bytes`, not copied first.
        bincode::serde::borrow_decode_from_slice(&bytes[6..], bincode_config())
            .map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if used != bytes.len() - 6 {
        return Err(DecodeError::Malformed(format!(
            "{} trailing bytes after the message",
            bytes.len() - 6 - used
        )));
    }
    match &msg {
        Bulk::Transitions(t) => t.validate()?,
        Bulk::Weights(w) => w.validate()?,
    }
    Ok(msg)
}

/// Decodes a bulk message that must be a transition batch.
pub fn decode_transitions(bytes: &[u8]) -> Result<TransitionBatch, DecodeError> {
    match decode_bulk(bytes)? {
        Bulk::Transitions(t) => Ok(t),
        other => Err(DecodeError::WrongKind {
            got: other.kind(),
            want: "transition batch",
        }),
    }
}

/// Decodes a bulk message that must be weights.
pub fn decode_weights(bytes: &[u8]) -> Result<Weights, DecodeError> {
    match decode_bulk(bytes)? {
        Bulk::Weights(w) => Ok(w),
        other => Err(DecodeError::WrongKind {
            got: other.kind(),
            want: "weights message",
        }),
    }
}

/// Metrics of one process at one point: what TensorBoard and a person watching see.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub schema_version: u16,
    pub role: Role,
    pub id: u32,
    /// The process's own step counter (learner: gradient updates; actor: env steps).
    pub step: u64,
    pub values: BTreeMap<String, f64>,
}

/// Where one process is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RoleState {
    /// Up, not yet working: an actor waiting for weights, a learner loading its checkpoint.
    Joining,
    /// Working.
    Running,
    /// This process has stopped (a learner after saving its last checkpoint, an actor after
    /// flushing its last batch); another may take its place. Actors wait for the next
    /// learner.
    Stopped,
    /// The run is over: a learner that has met its episode budget and saved. Its actors
    /// stop on hearing it.
    Finished,
}

/// The value an actor's episode report ([`Metrics`] on `metrics/actor/<id>`) is known by:
/// the UAV team's reward over the episode. A message with it is an episode report.
pub const EPISODE_REWARD: &str = "episode_reward";

/// Every value an episode report may carry, as `episodes.csv` and TensorBoard
/// (`episode/*`) name them: the rewards, the outcome, the opponent drawn, the reward by
/// term (`r_…`) and the commander's exchanges (`ci_…`). A report with any other value is
/// refused, so no peer can make names without bound.
pub const EPISODE_VALUES: &[&str] = &[
    "weights_version",
    "episode_reward",
    "member_reward",
    "ugv_reward",
    "win",
    "lock_events",
    "first_lock_s",
    "scripted_ugvs",
    "noise_std",
    "dense_scale",
    "opponent",
    "opponent_id",
    "r_team_detect",
    "r_team_lock",
    "r_team_all_locked",
    "r_team_lock_event",
    "r_team_separation",
    "r_team_worse_progress",
    "r_member_approach",
    "r_member_lock",
    "r_member_separation",
    "r_member_wall",
    "ci_requests",
    "ci_applied",
    "ci_unanswered",
    "ci_told",
    "ci_error_before_m",
    "ci_error_after_m",
    "ci_error_after_known_m",
    "ci_latency_s",
    "ci_answers",
    "ci_dropped",
];

impl Metrics {
    /// The UAV team's episode reward, if this is an episode report.
    pub fn episode_reward(&self) -> Option<f64> {
        self.values.get(EPISODE_REWARD).copied()
    }
}

/// Liveness and progress of one process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Status {
    pub schema_version: u16,
    pub role: Role,
    pub id: u32,
    pub state: RoleState,
    /// For a person: what the process is doing, or its summary when it stops.
    pub detail: String,
}

/// Lockstep: the schedule that makes a run with `actors` actors reproducible, bit for bit,
/// whatever the machine's pace. The learner takes the batches in a fixed order of
/// *positions* — round r (the actors' batch sequence number) of actor 0, then of actor 1, …,
/// then round r + 1 — each position being one actor's UAV batch and its UGV batch of that
/// round (sent even when empty); it does every update those steps are owed before taking the
/// next position, then publishes weights version `position + 2` (version 1 is the initial
/// weights). Actor `id` acts its round r with exactly version [`Lockstep::version`]: the
/// learner's state once it had taken the position of its own round `r − window`. So
/// `window` rounds of each actor are in flight at most: the actors step while the learner
/// trains, and what each acts with does not depend on who was faster.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lockstep {
    /// Actors in the run, ids 0 … actors − 1; every one must take part.
    pub actors: u32,
    /// Rounds each actor may run ahead of the weights it acts with (≥ 1). The policy lag
    /// is `window × actors` positions, each `envs × flush_steps × updates_per_step` updates.
    pub window: u32,
}

impl Lockstep {
    /// The default window: 4 rounds.
    pub const WINDOW: u32 = 4;

    /// The schedule of `actors` actors with the default window.
    pub fn new(actors: u32) -> Lockstep {
        Lockstep {
            actors,
            window: Self::WINDOW,
        }
    }

    /// How many of the newest versions an actor keeps: those of the rounds in flight and
    /// as many again, and a few more. A version older than that is no longer held, and an
    /// actor that still needs it is not on the schedule.
    pub fn kept_versions(&self) -> u64 {
        (self.window as u64 + 2) * self.actors as u64 + 4
    }

    /// The position of round `round` of actor `id`.
    /// Saturating: a round no run reaches (a sender's sequence number near u64::MAX) is
    /// a position past every other, which the learner refuses as too far ahead.
    pub fn position(&self, id: u32, round: u64) -> u64 {
        round
            .saturating_mul(self.actors as u64)
            .saturating_add(id as u64)
    }

    /// The weights version actor `id` acts its round `round` with.
    pub fn version(&self, id: u32, round: u64) -> u64 {
        match round.checked_sub(self.window as u64) {
            None => 1,
            Some(r) => self.position(id, r).saturating_add(2),
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.actors == 0 || self.window == 0 {
            return Err(format!(
                "lockstep needs at least one actor and a window of at least 1 (got {} actors, window {})",
                self.actors, self.window
            ));
        }
        Ok(())
    }
}

/// The learner's flow control, for every actor, a few times a second: how full its
/// inbound queue is, so that actors hold transitions back instead of having them dropped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Flow {
    pub schema_version: u16,
    /// This start of the learner: microseconds since the UNIX epoch when it started, so a
    /// restarted learner has a larger one than the last (given a clock that does not go
    /// back). Actors follow the weights of the newest incarnation they hear.
    pub incarnation: u64,
    /// The learner's inbound queue, full fraction in [0, 1].
    pub queue_fill: f64,
    /// Episodes reported to the learner so far.
    pub episodes: u64,
    /// Per-actor credit: each actor may have this many batches sent and not yet settled.
    /// The learner sizes it so that every live actor's share fits half its queue.
    pub window: u32,
    /// Batches of each actor (by id) this incarnation has settled: taken from its queue,
    /// or dropped or rejected with the actor named. An actor's batches in flight are those
    /// it sent to this incarnation less these.
    pub settled: BTreeMap<u32, u64>,
}

impl JsonMessage for Flow {
    fn validate(&self) -> Result<(), DecodeError> {
        if !(0.0..=1.0).contains(&self.queue_fill) {
            return Err(DecodeError::Invalid(format!(
                "queue_fill is {}, not a fraction in [0, 1]",
                self.queue_fill
            )));
        }
        if self.window == 0 {
            return Err(DecodeError::Invalid(
                "window is 0: no actor could ever send".into(),
            ));
        }
        Ok(())
    }
}

/// A short, stable name of a scenario configuration: `NAME#HASH`, HASH the 64-bit FNV-1a of
/// its JSON, so two roles can check that they play the same game.
pub fn scenario_fingerprint<T: Serialize>(name: &str, config: &T) -> String {
    let json = serde_json::to_string(config).unwrap_or_default();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in json.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{name}#{h:016x}")
}

/// The frozen past policies of one team that actors may draw as opponents (league /
/// fictitious self-play). Each id is the weights version the snapshot was taken at; its
/// weights are answered on `Keys::pool_weights(team, id)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pool {
    pub schema_version: u16,
    pub team: Team,
    /// Snapshot ids, oldest first: the team's gradient updates when each was taken.
    pub ids: Vec<u64>,
}

/// A JSON message type. Each has a `schema_version` field, which [`decode_json`] checks
/// before anything else, and a [`validate`](JsonMessage::validate) that it runs after.
pub trait JsonMessage: Serialize + DeserializeOwned {
    /// Checks what the layout cannot: ranges, finite numbers, indices.
    fn validate(&self) -> Result<(), DecodeError> {
        Ok(())
    }
}
impl JsonMessage for Metrics {}
impl JsonMessage for Status {}
impl JsonMessage for Pool {}
impl JsonMessage for SituationReport {
    fn validate(&self) -> Result<(), DecodeError> {
        SituationReport::validate(self)
    }
}
impl JsonMessage for Intention {
    fn validate(&self) -> Result<(), DecodeError> {
        Intention::validate(self)
    }
}
impl JsonMessage for CiRecords {
    fn validate(&self) -> Result<(), DecodeError> {
        CiRecords::validate(self)
    }
}
impl JsonMessage for GroundTruth {
    fn validate(&self) -> Result<(), DecodeError> {
        GroundTruth::validate(self)
    }
}

pub fn encode_json<T: JsonMessage>(msg: &T) -> Vec<u8> {
    serde_json::to_vec(msg).expect("serialising plain data to JSON cannot fail")
}

/// Decodes a JSON message, checking the schema version before the rest of the layout, so
/// that a peer of another version gets a version error rather than a field error.
pub fn decode_json<T: JsonMessage>(bytes: &[u8]) -> Result<T, DecodeError> {
    #[derive(Deserialize)]
    struct Probe {
        schema_version: Option<u16>,
    }
    let probe: Probe =
        serde_json::from_slice(bytes).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    match probe.schema_version {
        Some(v) if v == SCHEMA_VERSION => {}
        Some(got) => {
            return Err(DecodeError::Version {
                got,
                want: SCHEMA_VERSION,
            });
        }
        None => return Err(DecodeError::Malformed("no `schema_version` field".into())),
    }
    let msg: T =
        serde_json::from_slice(bytes).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    msg.validate()?;
    Ok(msg)
}
