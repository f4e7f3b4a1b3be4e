//! The scripted commander: it answers a situation report from the copy's ground truth,
//! seen through an intel feed that may be unavailable, late, noisy or blind to a UGV.
//!
//! For each report it answers (probability `availability`):
//! * a *supplement* per UGV it sees (probability `1 − miss` each): the true position and
//!   velocity at the report's time plus Gaussian noise (`pos_noise`, `vel_noise`), observed
//!   at the report's time and applying `delay_s` later, so the intel is at least that old
//!   when the group gets it;
//! * a *combat intention*: the UAVs split evenly over the UGVs, each UAV to the nearest UGV
//!   with room left (greedy over all UAV–UGV distances, nearest pair first, at most
//!   ⌈UAVs / UGVs⌉ to one UGV). A UGV the feed missed is tracked at the group's own belief;
//!   one that neither the feed nor the group has ever seen gets its UAVs as search orders
//!   over the whole arena. The priority is the tracked UGV whose UAVs are nearest on
//!   average. The intention holds `hold_s`.
//!
//! Answers are deterministic: the draws come from `seed` and the report's
//! `(actor_id, env, episode, request)`, so the same report gets the same answer.

use serde::{Deserialize, Serialize};
use usg_bus_schema::{
    GroundTruth, Intention, Order, SCHEMA_VERSION, SituationReport, Source, Supplement, UavOrder,
};
use usg_sim::rng::Rng;

/// How the oracle's intel feed behaves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OracleConfig {
    /// Probability that a request is answered at all, in [0, 1]. Default 1. An unanswered
    /// request is counted by the actor when it expires.
    pub availability: f64,
    /// Simulated seconds from a report to its answer applying, ≥ 0. Default 2 s (20 steps:
    /// at 9.2 m/s a UGV moves 18 m meanwhile, so the intel is useful but not exact).
    pub delay_s: f64,
    /// Standard deviation of the position error per axis, metres, ≥ 0. Default 5 m (three
    /// lock radii; well inside a 30 m footprint).
    pub pos_noise: f64,
    /// Standard deviation of the velocity error per axis, m/s, ≥ 0. Default 1 m/s.
    pub vel_noise: f64,
    /// Probability, per UGV and answer, that the feed has nothing on it, in [0, 1].
    /// Default 0.1.
    pub miss: f64,
    /// How long the combat intention holds after it applies, simulated seconds, > 0.
    /// Default 20 s (an eighth of a 180 s episode).
    pub hold_s: f64,
    /// Seed of the feed's draws. Default 0.
    pub seed: u64,
}

impl Default for OracleConfig {
    fn default() -> Self {
        OracleConfig {
            availability: 1.0,
            delay_s: 2.0,
            pos_noise: 5.0,
            vel_noise: 1.0,
            miss: 0.1,
            hold_s: 20.0,
            seed: 0,
        }
    }
}

impl OracleConfig {
    /// Every field in its range, or an error naming the field and the range.
    pub fn validate(&self) -> Result<(), String> {
        let unit = |name: &str, v: f64| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(format!("oracle.{name} is {v}: it must be in [0, 1]"))
            }
        };
        let non_negative = |name: &str, v: f64, unit: &str| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(format!(
                    "oracle.{name} is {v}: it must be a finite number ≥ 0 ({unit})"
                ))
            }
        };
        unit("availability", self.availability)?;
        unit("miss", self.miss)?;
        non_negative("delay_s", self.delay_s, "s")?;
        non_negative("pos_noise", self.pos_noise, "m")?;
        non_negative("vel_noise", self.vel_noise, "m/s")?;
        if !(self.hold_s.is_finite() && self.hold_s > 0.0) {
            return Err(format!(
                "oracle.hold_s is {}: it must be a finite number > 0 (s)",
                self.hold_s
            ));
        }
        Ok(())
    }
}

/// Why the oracle could not answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NoAnswer {
    /// The feed was unavailable for this request (the `availability` draw).
    #[error("the intel feed was unavailable")]
    Unavailable,
    /// The truth is not this report's (another copy, episode or request).
    #[error("the ground truth is for actor {0} env {1} episode {2} request {3}, not the report's")]
    Mismatch(u32, u32, u64, u64),
    /// Report and truth disagree on the number of UGVs.
    #[error("the report holds {report} UGVs, the ground truth {truth}")]
    UgvCount { report: usize, truth: usize },
}

/// A stream number from the report's identity: the same report, the same draws.
fn stream(r: &SituationReport) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for x in [r.actor_id as u64, r.env as u64, r.episode, r.request] {
        h = (h ^ x).wrapping_mul(0x0000_0100_0000_01b3);
        h ^= h >> 29;
    }
    h
}

/// The scripted commander.
#[derive(Debug, Clone)]
pub struct Oracle {
    pub cfg: OracleConfig,
}

impl Oracle {
    pub fn new(cfg: OracleConfig) -> Result<Oracle, String> {
        cfg.validate()?;
        Ok(Oracle { cfg })
    }

    /// The answer to `report`, from `truth` taken at the report's time.
    pub fn answer(
        &self,
        report: &SituationReport,
        truth: &GroundTruth,
    ) -> Result<Intention, NoAnswer> {
        if (truth.actor_id, truth.env, truth.episode, truth.request)
            != (report.actor_id, report.env, report.episode, report.request)
        {
            return Err(NoAnswer::Mismatch(
                truth.actor_id,
                truth.env,
                truth.episode,
                truth.request,
            ));
        }
        let ng = report.ugvs.len();
        if truth.ugvs.len() != ng {
            return Err(NoAnswer::UgvCount {
                report: ng,
                truth: truth.ugvs.len(),
            });
        }
        let c = &self.cfg;
        let mut rng = Rng::new(c.seed, stream(report));
        if rng.uniform() >= c.availability {
            return Err(NoAnswer::Unavailable);
        }
        let [w, h] = truth.arena;
        let clamp = |p: [f64; 2]| [p[0].clamp(0.0, w), p[1].clamp(0.0, h)];
        let mut supplements = Vec::new();
        // Where the commander believes each UGV is after this answer: its own fix, else the
        // group's belief, else nowhere.
        let mut fix: Vec<Option<[f64; 2]>> = Vec::with_capacity(ng);
        for (j, g) in truth.ugvs.iter().enumerate() {
            let seen = rng.uniform() >= c.miss;
            let noise = [rng.normal(), rng.normal(), rng.normal(), rng.normal()];
            if !seen {
                fix.push(report.ugvs[j].pos);
                continue;
            }
            let pos = clamp([
                g.pos[0] + c.pos_noise * noise[0],
                g.pos[1] + c.pos_noise * noise[1],
            ]);
            let vel = [
                g.vel[0] + c.vel_noise * noise[2],
                g.vel[1] + c.vel_noise * noise[3],
            ];
            fix.push(Some(pos));
            supplements.push(Supplement {
                ugv: j as u16,
                pos: Some(pos),
                pos_sigma: c.pos_noise,
                vel: Some(vel),
                vel_sigma: c.vel_noise,
                observed: report.t,
            });
        }
        let orders = assign(report, &fix, truth);
        let priority = priority(report, &orders, &fix);
        let issued = report.t + c.delay_s;
        Ok(Intention {
            schema_version: SCHEMA_VERSION,
            actor_id: report.actor_id,
            env: report.env,
            episode: report.episode,
            request: report.request,
            issued,
            valid_until: issued + c.hold_s,
            source: Source::Oracle,
            supplements,
            priority,
            orders,
        })
    }
}

/// Each UAV to the nearest UGV with room left (nearest pair first, at most ⌈n / m⌉ each);
/// the UAVs of a UGV with no position search where it may be.
fn assign(
    report: &SituationReport,
    fix: &[Option<[f64; 2]>],
    truth: &GroundTruth,
) -> Vec<UavOrder> {
    let (nu, ng) = (report.uavs.len(), fix.len());
    if ng == 0 {
        return Vec::new();
    }
    let cap = nu.div_ceil(ng);
    let dist = |i: usize, j: usize| match fix[j] {
        Some(p) => {
            let u = report.uavs[i].pos;
            ((u[0] - p[0]).powi(2) + (u[1] - p[1]).powi(2)).sqrt()
        }
        // An unknown UGV is "far": its UAVs are the ones left over.
        None => f64::INFINITY,
    };
    let mut pairs: Vec<(f64, usize, usize)> = (0..nu)
        .flat_map(|i| (0..ng).map(move |j| (i, j)))
        .map(|(i, j)| (dist(i, j), i, j))
        .collect();
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut of_uav: Vec<Option<usize>> = vec![None; nu];
    let mut load = vec![0usize; ng];
    for (_, i, j) in pairs {
        if of_uav[i].is_none() && load[j] < cap {
            of_uav[i] = Some(j);
            load[j] += 1;
        }
    }
    let [w, h] = truth.arena;
    of_uav
        .iter()
        .enumerate()
        .filter_map(|(i, j)| j.map(|j| (i, j)))
        .map(|(i, j)| {
            let order = match fix[j] {
                Some(_) => Order::Track { ugv: j as u16 },
                None => Order::Search {
                    rect: [0.0, 0.0, w, h],
                },
            };
            UavOrder {
                uav: report.uavs[i].uav,
                order,
            }
        })
        .collect()
}

/// The tracked UGV whose assigned UAVs are nearest on average.
fn priority(
    report: &SituationReport,
    orders: &[UavOrder],
    fix: &[Option<[f64; 2]>],
) -> Option<u16> {
    let mut best: Option<(f64, u16)> = None;
    for (j, p) in fix.iter().enumerate() {
        let Some(p) = p else { continue };
        let ds: Vec<f64> = orders
            .iter()
            .filter(|o| o.order == Order::Track { ugv: j as u16 })
            .filter_map(|o| report.uavs.iter().find(|u| u.uav == o.uav))
            .map(|u| ((u.pos[0] - p[0]).powi(2) + (u.pos[1] - p[1]).powi(2)).sqrt())
            .collect();
        if ds.is_empty() {
            continue;
        }
        let mean = ds.iter().sum::<f64>() / ds.len() as f64;
        if best.is_none_or(|(b, _)| mean < b) {
            best = Some((mean, j as u16));
        }
    }
    best.map(|(_, j)| j)
}
