//! The commander's messages (JSON): what a UAV group asks, what the commander answers, and
//! the ground truth an oracle commander answers from.
//!
//! The exchange, one request at a time per simulator copy:
//!
//! 1. the actor publishes a [`SituationReport`] on `Keys::report(actor)` when the group's
//!    interaction strategy asks (paper section 3.2: the "recessive" situation it cannot see
//!    well: its beliefs of the UGVs with their uncertainty);
//! 2. in oracle mode only, the actor publishes the same copy's [`GroundTruth`] on
//!    `Keys::truth(actor)`, for the commander; no policy ever reads it;
//! 3. the commander answers with an [`Intention`] on `Keys::intention(actor)`: a
//!    *proofreading supplement* per UGV (a corrected position and velocity, each optional)
//!    and a *combat intention* (a priority UGV and one order per UAV).
//!
//! Positions are metres in the arena frame, velocities m/s, times seconds of simulated
//! time since the episode began. Every message names its simulator copy by
//! `(actor_id, env, episode)`, so an answer that arrives after its episode has ended is
//! recognised and dropped.

use crate::DecodeError;
use serde::{Deserialize, Serialize};

/// One UAV's request to interact: its interaction strategy's output where it asked.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Requester {
    pub uav: u16,
    /// The interaction intensity μ_CI(·) ≥ 0 that crossed the request threshold.
    pub intensity: f64,
}

/// What the UAV group believes of one UGV.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UgvBelief {
    pub ugv: u16,
    /// Some UAV's footprint covers it now.
    pub detected: bool,
    /// Where and how fast it was when last detected or last told; null if never.
    pub pos: Option<[f64; 2]>,
    pub vel: Option<[f64; 2]>,
    /// Seconds since that observation; null if never.
    pub age: Option<f64>,
    /// How far it may be from `pos` now, metres (age × the UGVs' top speed); null if never
    /// seen, where it may be anywhere.
    pub uncertainty: Option<f64>,
}

/// One UAV as the group knows itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UavPose {
    pub uav: u16,
    pub pos: [f64; 2],
    /// Course, radians.
    pub heading: f64,
    /// The UGV it holds within the lock radius now, if any.
    pub locking: Option<u16>,
}

/// A UAV group's request to its commander.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SituationReport {
    pub schema_version: u16,
    pub actor_id: u32,
    pub env: u32,
    /// The episode's seed: names the episode the report belongs to.
    pub episode: u64,
    /// Increases by one with every report of this actor.
    pub request: u64,
    /// Simulated time, seconds.
    pub t: f64,
    pub requesters: Vec<Requester>,
    pub ugvs: Vec<UgvBelief>,
    pub uavs: Vec<UavPose>,
    /// Simultaneous locks of every UGV so far this episode.
    pub lock_events: u32,
    /// The arena's size, metres: `[width, height]` (for a console to draw it).
    pub arena: [f64; 2],
}

/// Where an answer came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// A scripted commander answering from (noisy, delayed) ground truth.
    Oracle,
    /// A person at the console.
    Human,
    /// Replayed from an interaction log.
    Replay,
}

impl Source {
    pub fn as_str(self) -> &'static str {
        match self {
            Source::Oracle => "oracle",
            Source::Human => "human",
            Source::Replay => "replay",
        }
    }
}

/// The commander's correction of what the group believes of one UGV.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Supplement {
    pub ugv: u16,
    /// Corrected position and its 1-σ uncertainty, metres; null where the commander has no
    /// better position.
    pub pos: Option<[f64; 2]>,
    pub pos_sigma: f64,
    /// Corrected velocity and its 1-σ uncertainty, m/s; null where it has none.
    pub vel: Option<[f64; 2]>,
    pub vel_sigma: f64,
    /// Simulated time the correction was observed at, seconds (≤ the answer's `issued`).
    pub observed: f64,
}

/// What one UAV is told to do while the intention holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Order {
    /// Close on and lock this UGV.
    Track { ugv: u16 },
    /// Search the rectangle `[x_min, y_min, x_max, y_max]`, metres.
    Search { rect: [f64; 4] },
}

/// One UAV's order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UavOrder {
    pub uav: u16,
    pub order: Order,
}

/// The commander's answer to one [`SituationReport`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Intention {
    pub schema_version: u16,
    pub actor_id: u32,
    pub env: u32,
    pub episode: u64,
    /// The report's `request`.
    pub request: u64,
    /// Simulated time from which the answer applies, seconds (the report's time plus the
    /// commander's delay).
    pub issued: f64,
    /// Simulated time until which the combat intention holds, seconds.
    pub valid_until: f64,
    pub source: Source,
    pub supplements: Vec<Supplement>,
    /// The UGV to lock first, if any.
    pub priority: Option<u16>,
    pub orders: Vec<UavOrder>,
}

/// One UGV's true state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrueUgv {
    pub pos: [f64; 2],
    pub vel: [f64; 2],
}

/// The true state of one simulator copy at a report's time, for an oracle commander only.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    pub schema_version: u16,
    pub actor_id: u32,
    pub env: u32,
    pub episode: u64,
    /// The report this truth goes with.
    pub request: u64,
    pub t: f64,
    /// Arena size, metres: `[width, height]`.
    pub arena: [f64; 2],
    /// The UGVs' top speed, m/s.
    pub ugv_max_speed: f64,
    pub ugvs: Vec<TrueUgv>,
}

/// The inputs of the interaction strategy μ_CI per UAV (docs/acs-acl.md lists them).
pub const CI_FEATURES: usize = 9;

/// One request as the interaction strategy learns from it: what each requesting UAV saw
/// when it asked, and what came of it. The learner turns it into R_CI (eqs. 16–18).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CiRecord {
    pub env: u32,
    pub episode: u64,
    pub request: u64,
    /// The requesting UAVs, and each one's μ_CI input at the request (`CI_FEATURES` values).
    pub uavs: Vec<u16>,
    pub features: Vec<Vec<f32>>,
    /// Asked by the exploration draw rather than because μ_CI said so.
    pub explored: bool,
    /// An answer applied.
    pub answered: bool,
    /// E_v's measure: metres of UGV position error the answer removed, summed over the
    /// UGVs it corrected (a UGV the group had never seen counts from half the arena's
    /// diagonal). 0 when unanswered.
    pub info_gain_m: f64,
    /// E_e's measure: the team reward summed over the steps the intention held, and those
    /// steps (0 when unanswered).
    pub window_reward: f64,
    pub window_steps: u32,
}

/// A batch of one actor's finished requests (JSON, on `Keys::ci_records(actor)`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CiRecords {
    pub schema_version: u16,
    pub actor_id: u32,
    pub records: Vec<CiRecord>,
}

impl CiRecords {
    pub fn validate(&self) -> Result<(), DecodeError> {
        for r in &self.records {
            if r.uavs.len() != r.features.len() {
                return Err(DecodeError::Invalid(format!(
                    "`records[].features` has {} rows for {} UAVs",
                    r.features.len(),
                    r.uavs.len()
                )));
            }
            indices("records[].uavs", r.uavs.iter().copied(), None)?;
            for f in &r.features {
                if f.len() != CI_FEATURES {
                    return Err(DecodeError::Invalid(format!(
                        "`records[].features[]` has {} values, not {CI_FEATURES}",
                        f.len()
                    )));
                }
                if let Some(v) = f.iter().find(|v| !v.is_finite()) {
                    return Err(DecodeError::Invalid(format!(
                        "`records[].features[]` holds {v}, not a finite number"
                    )));
                }
            }
            // Negative where an answer was worse than what the group held.
            finite("records[].info_gain_m", r.info_gain_m)?;
            finite("records[].window_reward", r.window_reward)?;
        }
        Ok(())
    }
}

fn finite(name: &str, v: f64) -> Result<(), DecodeError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(DecodeError::Invalid(format!(
            "`{name}` is {v}, not a finite number"
        )))
    }
}

fn non_negative(name: &str, v: f64) -> Result<(), DecodeError> {
    finite(name, v)?;
    if v < 0.0 {
        return Err(DecodeError::Invalid(format!("`{name}` is {v}, below 0")));
    }
    Ok(())
}

fn point(name: &str, p: &[f64]) -> Result<(), DecodeError> {
    for (k, v) in p.iter().enumerate() {
        finite(&format!("{name}[{k}]"), *v)?;
    }
    Ok(())
}

/// Every index in `ids` below `n` and none twice.
fn indices(
    name: &str,
    ids: impl Iterator<Item = u16>,
    n: Option<usize>,
) -> Result<(), DecodeError> {
    let mut seen = std::collections::BTreeSet::new();
    for id in ids {
        if let Some(n) = n
            && id as usize >= n
        {
            return Err(DecodeError::Invalid(format!(
                "`{name}` names {id}, but there are {n}"
            )));
        }
        if !seen.insert(id) {
            return Err(DecodeError::Invalid(format!("`{name}` names {id} twice")));
        }
    }
    Ok(())
}

impl SituationReport {
    /// Finite numbers, non-negative times and ages, each UAV and UGV named once, and
    /// requesters and locks naming vehicles the report holds.
    pub fn validate(&self) -> Result<(), DecodeError> {
        non_negative("t", self.t)?;
        let (nu, ng) = (self.uavs.len(), self.ugvs.len());
        indices("uavs[].uav", self.uavs.iter().map(|u| u.uav), Some(nu))?;
        indices("ugvs[].ugv", self.ugvs.iter().map(|g| g.ugv), Some(ng))?;
        indices(
            "requesters[].uav",
            self.requesters.iter().map(|r| r.uav),
            Some(nu),
        )?;
        for r in &self.requesters {
            non_negative("requesters[].intensity", r.intensity)?;
        }
        for g in &self.ugvs {
            if let Some(p) = g.pos {
                point("ugvs[].pos", &p)?;
            }
            if let Some(v) = g.vel {
                point("ugvs[].vel", &v)?;
            }
            if let Some(a) = g.age {
                non_negative("ugvs[].age", a)?;
            }
            if let Some(u) = g.uncertainty {
                non_negative("ugvs[].uncertainty", u)?;
            }
        }
        for u in &self.uavs {
            point("uavs[].pos", &u.pos)?;
            finite("uavs[].heading", u.heading)?;
            if let Some(j) = u.locking
                && j as usize >= ng
            {
                return Err(DecodeError::Invalid(format!(
                    "`uavs[].locking` names UGV {j}, but there are {ng}"
                )));
            }
        }
        Ok(())
    }
}

impl Intention {
    /// Finite numbers, `valid_until ≥ issued ≥ 0`, observations no later than `issued`,
    /// non-negative uncertainties, well-formed rectangles, and each UAV and UGV named at
    /// most once. Indices are checked against the simulator when the answer is applied.
    pub fn validate(&self) -> Result<(), DecodeError> {
        non_negative("issued", self.issued)?;
        finite("valid_until", self.valid_until)?;
        if self.valid_until < self.issued {
            return Err(DecodeError::Invalid(format!(
                "`valid_until` ({}) is before `issued` ({})",
                self.valid_until, self.issued
            )));
        }
        indices(
            "supplements[].ugv",
            self.supplements.iter().map(|s| s.ugv),
            None,
        )?;
        indices("orders[].uav", self.orders.iter().map(|o| o.uav), None)?;
        for s in &self.supplements {
            if let Some(p) = s.pos {
                point("supplements[].pos", &p)?;
            }
            if let Some(v) = s.vel {
                point("supplements[].vel", &v)?;
            }
            non_negative("supplements[].pos_sigma", s.pos_sigma)?;
            non_negative("supplements[].vel_sigma", s.vel_sigma)?;
            non_negative("supplements[].observed", s.observed)?;
            if s.observed > self.issued {
                return Err(DecodeError::Invalid(format!(
                    "`supplements[].observed` ({}) is after `issued` ({})",
                    s.observed, self.issued
                )));
            }
        }
        for o in &self.orders {
            if let Order::Search { rect } = &o.order {
                point("orders[].rect", rect)?;
                if rect[0] >= rect[2] || rect[1] >= rect[3] {
                    return Err(DecodeError::Invalid(format!(
                        "`orders[].rect` {rect:?} is not [x_min, y_min, x_max, y_max] with x_min < x_max and y_min < y_max"
                    )));
                }
            }
        }
        Ok(())
    }
}

impl GroundTruth {
    pub fn validate(&self) -> Result<(), DecodeError> {
        non_negative("t", self.t)?;
        for (k, v) in self.arena.iter().enumerate() {
            non_negative(&format!("arena[{k}]"), *v)?;
        }
        non_negative("ugv_max_speed", self.ugv_max_speed)?;
        for g in &self.ugvs {
            point("ugvs[].pos", &g.pos)?;
            point("ugvs[].vel", &g.vel)?;
        }
        Ok(())
    }
}
