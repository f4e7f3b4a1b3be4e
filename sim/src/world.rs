//! One copy of the confrontation: six UAV searchers against two UGVs on a bounded plane.
//!
//! Everything here follows `docs/scenario.md`; the short version:
//!
//! * kinematics: the unicycle of eq. (1), integrated exactly over each step of ΔT for the
//!   turn rate held constant during the step (the vehicle moves on an arc of radius v/ω);
//! * boundary: a wall with specular reflection — a vehicle that would leave the arena is
//!   mirrored back inside and its heading mirrored, and that step counts as a wall contact;
//! * sensing: the UAV group shares what any member's footprint sees (the paper's fully
//!   connected group); each UGV senses the UAVs within its counter-reconnaissance range
//!   (shared between the UGVs only in scenario 2);
//! * lock: a UGV is locked while some UAV is within the lock radius; a simultaneous lock
//!   event starts when every UGV becomes locked at once (with a re-arm time);
//! * rewards: a team (whole) reward, a member reward per UAV, a reward per UGV.

use crate::config::{Scenario, UAV_ACT_DIM, UGV_ACT_DIM, UGV_SENSED_SLOTS};
use crate::rng::Rng;
use nalgebra::Vector2;
use std::f64::consts::{PI, TAU};

pub type V2 = Vector2<f64>;

/// Distance scale of the squashed distance d/(d + D) in UAV observations, metres: fine
/// resolution near the lock radius, still monotone across the arena.
pub const OBS_DISTANCE_SCALE: f64 = 20.0;
/// Age at which the group's information on a UGV counts as fully stale, seconds.
pub const OBS_MEMORY_S: f64 = 30.0;
/// Random stream ids: the environment and each side's policy draw from separate streams.
pub const STREAM_ENV: u64 = 0;
pub const STREAM_UAV_POLICY: u64 = 1;
pub const STREAM_UGV_POLICY: u64 = 2;

/// State of one vehicle. `turn_rate` and `speed` are the values applied during the last
/// step (for a recording: the ones applied from this step to the next).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Vehicle {
    /// Position, metres.
    pub pos: V2,
    /// Course ψ, radians in (−π, π].
    pub heading: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// Turn rate ω, rad/s.
    pub turn_rate: f64,
}

impl Vehicle {
    pub fn velocity(&self) -> V2 {
        V2::new(self.heading.cos(), self.heading.sin()) * self.speed
    }
}

/// What the UAV group knows of one UGV.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intel {
    /// Some UAV's footprint covers the UGV at this step.
    pub detected: bool,
    /// Step at which it was last detected, if ever.
    pub last_seen_step: Option<u32>,
    /// Position when last detected, metres.
    pub last_pos: V2,
    /// Velocity when last detected, m/s.
    pub last_vel: V2,
}

/// A commander's order to one UAV, while its intention holds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Order {
    /// Close on UGV j: the member's approach reward measures the distance to the group's
    /// belief of j instead of to the nearest known UGV.
    Track(usize),
    /// Search `[x_min, y_min, x_max, y_max]`, metres: the approach reward measures the
    /// distance to that rectangle (0 inside it), so getting there pays and, once inside,
    /// the detection and lock terms do the rest.
    Search([f64; 4]),
}

/// What a member's approach reward measures its distance to.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Target {
    Ugv(usize),
    Rect([f64; 4]),
}

/// The result of one [`World::step`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInfo {
    /// The team (whole) reward of this step.
    pub team_reward: f32,
    /// A simultaneous lock event started at this step.
    pub lock_event: bool,
    /// The episode is over (its last step was this one).
    pub done: bool,
}

/// The rewards of an episode so far, split by term (sums over steps; the member terms are
/// the mean over UAVs). The team terms add up to `EpisodeCounters::team_reward`.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct RewardTerms {
    /// Team: `team_detect` × fraction of UGVs detected.
    pub team_detect: f64,
    /// Team: `team_lock` × fraction of UGVs locked.
    pub team_lock: f64,
    /// Team: `team_all_locked` while every UGV is locked.
    pub team_all_locked: f64,
    /// Team: `team_lock_event` at each simultaneous lock event.
    pub team_lock_event: f64,
    /// Team: −`team_separation` per UAV pair inside the separation.
    pub team_separation: f64,
    /// Team: the potential on the UGV held least (`team_worse_progress`).
    pub team_worse_progress: f64,
    /// Member (mean over UAVs): approach shaping.
    pub member_approach: f64,
    /// Member: `member_lock` while locking some UGV.
    pub member_lock: f64,
    /// Member: −`member_separation`.
    pub member_separation: f64,
    /// Member: −`wall`.
    pub member_wall: f64,
}

impl RewardTerms {
    /// `(name, value)` of every term, team terms first.
    pub fn named(&self) -> [(&'static str, f64); 10] {
        [
            ("team_detect", self.team_detect),
            ("team_lock", self.team_lock),
            ("team_all_locked", self.team_all_locked),
            ("team_lock_event", self.team_lock_event),
            ("team_separation", self.team_separation),
            ("team_worse_progress", self.team_worse_progress),
            ("member_approach", self.member_approach),
            ("member_lock", self.member_lock),
            ("member_separation", self.member_separation),
            ("member_wall", self.member_wall),
        ]
    }
}

/// Per-episode counters, for evaluation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeCounters {
    /// Sum of the team reward over the episode so far.
    pub team_reward: f64,
    /// The team and member rewards so far, by term.
    pub terms: RewardTerms,
    /// Sum over steps of the number of UAV pairs closer than the separation.
    pub uav_separation_pair_steps: u64,
    /// The same for UGV pairs.
    pub ugv_separation_pair_steps: u64,
    /// Steps played so far.
    pub steps: u64,
    /// Steps that ended with some UGVs locked but not all (exactly one, with two UGVs): a
    /// group that holds one UGV and never closes on the other spends most of its steps so.
    pub partial_lock_steps: u64,
    /// UAV action values played so far with |a| > [`SATURATED`]: a tanh actor that
    /// saturates turns at the full rate whatever it sees.
    pub uav_saturated_actions: u64,
    /// UAV action values played so far.
    pub uav_actions: u64,
}

/// The magnitude above which a UAV action counts as saturated (tanh(2.65) ≈ 0.99).
pub const SATURATED: f32 = 0.99;

#[derive(Clone, Debug)]
pub struct World {
    sc: Scenario,
    rng: Rng,
    seed: u64,
    step: u32,
    uavs: Vec<Vehicle>,
    ugvs: Vec<Vehicle>,
    uav_cs: Vec<(f64, f64)>,
    ugv_cs: Vec<(f64, f64)>,
    intel: Vec<Intel>,
    /// Per UGV, a bit mask of the UAVs it knows about at this step.
    ugv_sensed: Vec<u32>,
    locked: Vec<bool>,
    /// Distance UAV i – UGV j at index i * n_ugv + j.
    dist: Vec<f64>,
    uav_wall: Vec<bool>,
    ugv_wall: Vec<bool>,
    uav_sep_violation: Vec<bool>,
    ugv_sep_violation: Vec<bool>,
    /// Nearest other UAV of each UAV, as (index, distance).
    uav_nearest: Vec<Option<(usize, f64)>>,
    /// UAV pairs closer than the separation at this step.
    uav_pairs_now: u64,
    /// Shaping memory: per UAV, what its approach reward measures from and the distance
    /// to it (the last-known position of the nearest known UGV, or its order's target).
    member_track: Vec<Option<(Target, f64)>>,
    /// Per UAV, the commander's order in force, if any.
    orders: Vec<Option<Order>>,
    /// How many times orders were given (a [`World::set_orders`] with at least one).
    orders_given: u64,
    /// Shaping memory: per UGV, (UAV index, distance).
    ugv_track: Vec<Option<(usize, f64)>>,
    all_locked_prev: bool,
    /// The lock potentials' state at the last step (`reward.lock_potential`): the fraction
    /// of UGVs locked, and whether each UAV locked some UGV.
    locked_fraction_prev: f64,
    member_locking_prev: Vec<bool>,
    /// min_j p_j at the last step (`reward.team_worse_progress`; 0 while it is off).
    worse_progress_prev: f64,
    /// The share of the UAVs' dense reward terms paid ([`World::set_dense_scale`]; 1).
    dense_scale: f64,
    last_event_step: Option<u32>,
    lock_events: Vec<f64>,
    counters: EpisodeCounters,
    uav_obs: Vec<f32>,
    ugv_obs: Vec<f32>,
    member_reward: Vec<f32>,
    ugv_reward: Vec<f32>,
}

/// A lock term with coefficient `coef` for a lock state `now` (the fraction of UGVs locked,
/// or 1/0 for whether a UAV locks), `before` the last step's: per step `coef · now`, or with
/// `reward.lock_potential` the potential-based `coef · H · (γ · now − before)`.
fn lock_pay(r: &crate::config::RewardConfig, coef: f64, now: f64, before: f64) -> f64 {
    if r.lock_potential > 0.0 {
        coef * r.lock_potential * (r.shaping_gamma * now - before)
    } else {
        coef * now
    }
}

#[inline]
fn wrap_angle(a: f64) -> f64 {
    let mut a = a % TAU;
    if a > PI {
        a -= TAU;
    } else if a <= -PI {
        a += TAU;
    }
    a
}

/// A non-finite action component counts as 0; a finite one is clamped to [-1, 1].
#[inline]
fn sanitize(a: f32) -> f64 {
    if a.is_finite() {
        (a as f64).clamp(-1.0, 1.0)
    } else {
        0.0
    }
}

/// The turn rate, rad/s, that a UAV action value commands.
#[inline]
pub fn uav_command(sc: &Scenario, a: f32) -> f64 {
    sanitize(a) * sc.uav.max_turn_rate
}

/// The (turn rate rad/s, speed m/s) that a UGV's two action values command.
#[inline]
pub fn ugv_command(sc: &Scenario, turn: f32, speed: f32) -> (f64, f64) {
    let g = &sc.ugv;
    let s = (sanitize(speed) + 1.0) * 0.5;
    (
        sanitize(turn) * g.max_turn_rate,
        g.min_speed + s * (g.max_speed - g.min_speed),
    )
}

/// Integrates eq. (1) over `dt` with the turn rate held constant: exact on the arc.
#[inline]
pub fn integrate_unicycle(v: &mut Vehicle, dt: f64) {
    let (s0, c0) = v.heading.sin_cos();
    let w = v.turn_rate;
    let h1 = v.heading + w * dt;
    if w.abs() > 1e-9 {
        let (s1, c1) = h1.sin_cos();
        let r = v.speed / w;
        v.pos.x += r * (s1 - s0);
        v.pos.y += r * (c0 - c1);
    } else {
        v.pos.x += v.speed * c0 * dt;
        v.pos.y += v.speed * s0 * dt;
    }
    v.heading = wrap_angle(h1);
}

/// Specular reflection at the walls of [0, w] × [0, h]. Returns whether it touched one.
#[inline]
fn reflect(v: &mut Vehicle, w: f64, h: f64) -> bool {
    let mut hit = false;
    if v.pos.x < 0.0 {
        v.pos.x = (-v.pos.x).min(w);
        v.heading = PI - v.heading;
        hit = true;
    } else if v.pos.x > w {
        v.pos.x = (2.0 * w - v.pos.x).max(0.0);
        v.heading = PI - v.heading;
        hit = true;
    }
    if v.pos.y < 0.0 {
        v.pos.y = (-v.pos.y).min(h);
        v.heading = -v.heading;
        hit = true;
    } else if v.pos.y > h {
        v.pos.y = (2.0 * h - v.pos.y).max(0.0);
        v.heading = -v.heading;
        hit = true;
    }
    if hit {
        v.heading = wrap_angle(v.heading);
    }
    hit
}

/// `rel` rotated into the body frame of a vehicle with heading cos/sin `cs`:
/// (forward, left).
#[inline]
fn body(rel: V2, cs: (f64, f64)) -> (f64, f64) {
    let (c, s) = cs;
    (rel.x * c + rel.y * s, -rel.x * s + rel.y * c)
}

impl World {
    /// A world for `scenario`, reset for `seed`. The scenario must be valid
    /// ([`Scenario::validate`]); every constructor of a `Scenario` from text checks it.
    pub fn new(scenario: &Scenario, seed: u64) -> Self {
        let nu = scenario.uav.count;
        let ng = scenario.ugv.count;
        let zero = Vehicle {
            pos: V2::zeros(),
            heading: 0.0,
            speed: 0.0,
            turn_rate: 0.0,
        };
        let mut w = World {
            sc: scenario.clone(),
            rng: Rng::new(seed, STREAM_ENV),
            seed,
            step: 0,
            uavs: vec![zero; nu],
            ugvs: vec![zero; ng],
            uav_cs: vec![(1.0, 0.0); nu],
            ugv_cs: vec![(1.0, 0.0); ng],
            intel: vec![
                Intel {
                    detected: false,
                    last_seen_step: None,
                    last_pos: V2::zeros(),
                    last_vel: V2::zeros(),
                };
                ng
            ],
            ugv_sensed: vec![0; ng],
            locked: vec![false; ng],
            dist: vec![0.0; nu * ng],
            uav_wall: vec![false; nu],
            ugv_wall: vec![false; ng],
            uav_sep_violation: vec![false; nu],
            ugv_sep_violation: vec![false; ng],
            uav_nearest: vec![None; nu],
            uav_pairs_now: 0,
            member_track: vec![None; nu],
            orders: vec![None; nu],
            orders_given: 0,
            ugv_track: vec![None; ng],
            all_locked_prev: false,
            locked_fraction_prev: 0.0,
            worse_progress_prev: 0.0,
            dense_scale: 1.0,
            member_locking_prev: vec![false; nu],
            last_event_step: None,
            lock_events: Vec::new(),
            counters: EpisodeCounters::default(),
            uav_obs: vec![0.0; nu * scenario.uav_obs_dim()],
            ugv_obs: vec![0.0; ng * scenario.ugv_obs_dim()],
            member_reward: vec![0.0; nu],
            ugv_reward: vec![0.0; ng],
        };
        w.reset(seed);
        w
    }

    /// Starts a new episode for `seed`: random positions in the spawn areas (keeping the
    /// separation distances where a few hundred tries allow), random courses in [0, 2π).
    pub fn reset(&mut self, seed: u64) {
        self.seed = seed;
        self.rng = Rng::new(seed, STREAM_ENV);
        self.step = 0;
        let a = self.sc.arena.clone();
        let (uav_speed, uav_sep) = (self.sc.uav.speed, self.sc.uav.separation);
        let (ugv_speed, ugv_sep) = (self.sc.ugv.max_speed, self.sc.ugv.separation);
        let mut placed: Vec<V2> = Vec::new();
        for i in 0..self.uavs.len() {
            let p = Self::spawn_point(&mut self.rng, a.uav_spawn, &placed, uav_sep);
            placed.push(p);
            let heading = wrap_angle(self.rng.range(0.0, TAU));
            self.uavs[i] = Vehicle {
                pos: p,
                heading,
                speed: uav_speed,
                turn_rate: 0.0,
            };
        }
        placed.clear();
        for j in 0..self.ugvs.len() {
            let p = Self::spawn_point(&mut self.rng, a.ugv_spawn, &placed, ugv_sep);
            placed.push(p);
            let heading = wrap_angle(self.rng.range(0.0, TAU));
            self.ugvs[j] = Vehicle {
                pos: p,
                heading,
                speed: ugv_speed,
                turn_rate: 0.0,
            };
        }
        for it in self.intel.iter_mut() {
            *it = Intel {
                detected: false,
                last_seen_step: None,
                last_pos: V2::zeros(),
                last_vel: V2::zeros(),
            };
        }
        self.uav_wall.fill(false);
        self.ugv_wall.fill(false);
        self.member_track.fill(None);
        self.orders.fill(None);
        self.ugv_track.fill(None);
        self.all_locked_prev = false;
        self.last_event_step = None;
        self.lock_events.clear();
        self.counters = EpisodeCounters::default();
        self.member_reward.fill(0.0);
        self.ugv_reward.fill(0.0);
        self.update_trig();
        self.sense();
        self.all_locked_prev = self.locked.iter().all(|&l| l);
        self.locked_fraction_prev = self.locked_fraction();
        self.worse_progress_prev = self.worse_progress();
        for i in 0..self.uavs.len() {
            self.member_locking_prev[i] = self.member_locking(i);
        }
        self.init_tracks();
        self.observe();
    }

    fn spawn_point(rng: &mut Rng, r: [f64; 4], placed: &[V2], sep: f64) -> V2 {
        let mut p = V2::zeros();
        for _ in 0..300 {
            p = V2::new(rng.range(r[0], r[2]), rng.range(r[1], r[3]));
            if placed.iter().all(|q| (p - q).norm() >= sep) {
                break;
            }
        }
        p
    }

    /// Advances one step of ΔT.
    ///
    /// `uav_act`: one value per UAV in [-1, 1], the turn rate as a fraction of its bound.
    /// `ugv_act`: two values per UGV in [-1, 1]: turn-rate fraction, then speed
    /// (−1 = `min_speed`, +1 = `max_speed`). Values outside [-1, 1] are clamped; a
    /// non-finite value counts as 0, so nothing non-finite ever enters the state.
    ///
    /// # Panics
    /// If a slice has the wrong length (a programming error, not data).
    pub fn step(&mut self, uav_act: &[f32], ugv_act: &[f32]) -> StepInfo {
        assert_eq!(
            uav_act.len(),
            self.uavs.len() * UAV_ACT_DIM,
            "uav action length"
        );
        assert_eq!(
            ugv_act.len(),
            self.ugvs.len() * UGV_ACT_DIM,
            "ugv action length"
        );
        let dt = self.sc.episode.dt;
        let (w, h) = (self.sc.arena.width, self.sc.arena.height);
        self.counters.uav_actions += uav_act.len() as u64;
        self.counters.uav_saturated_actions +=
            uav_act.iter().filter(|a| a.abs() > SATURATED).count() as u64;
        for ((v, &a), wall) in self.uavs.iter_mut().zip(uav_act).zip(&mut self.uav_wall) {
            v.turn_rate = uav_command(&self.sc, a);
            integrate_unicycle(v, dt);
            *wall = reflect(v, w, h);
        }
        for j in 0..self.ugvs.len() {
            let v = &mut self.ugvs[j];
            (v.turn_rate, v.speed) = ugv_command(&self.sc, ugv_act[2 * j], ugv_act[2 * j + 1]);
            integrate_unicycle(v, dt);
            self.ugv_wall[j] = reflect(v, w, h);
        }
        self.step += 1;
        self.update_trig();
        self.sense();
        let info = self.reward_and_events();
        self.observe();
        info
    }

    fn update_trig(&mut self) {
        for (cs, v) in self.uav_cs.iter_mut().zip(&self.uavs) {
            let (s, c) = v.heading.sin_cos();
            *cs = (c, s);
        }
        for (cs, v) in self.ugv_cs.iter_mut().zip(&self.ugvs) {
            let (s, c) = v.heading.sin_cos();
            *cs = (c, s);
        }
    }

    /// Distances, detection, the group's intel, UGV sensing, locks and separations.
    fn sense(&mut self) {
        let ng = self.ugvs.len();
        let fp = self.sc.uav.footprint_radius;
        let cr = self.sc.ugv.sensing_radius;
        let lr = self.sc.lock.radius;
        let mut shared = 0u32;
        for j in 0..ng {
            let gp = self.ugvs[j].pos;
            let mut detected = false;
            let mut min_d = f64::INFINITY;
            let mut sensed = 0u32;
            for (i, u) in self.uavs.iter().enumerate() {
                let d = (u.pos - gp).norm();
                self.dist[i * ng + j] = d;
                detected |= d <= fp;
                min_d = min_d.min(d);
                if d <= cr {
                    sensed |= 1 << i;
                }
            }
            self.locked[j] = min_d <= lr;
            self.ugv_sensed[j] = sensed;
            shared |= sensed;
            let it = &mut self.intel[j];
            it.detected = detected;
            if detected {
                it.last_seen_step = Some(self.step);
                it.last_pos = gp;
                it.last_vel = self.ugvs[j].velocity();
            }
        }
        if self.sc.ugv.share_sensing {
            self.ugv_sensed.fill(shared);
        }
        let sep = self.sc.uav.separation;
        self.uav_sep_violation.fill(false);
        self.uav_nearest.fill(None);
        let nu = self.uavs.len();
        let mut pairs = 0u64;
        for i in 0..nu {
            for k in (i + 1)..nu {
                let d = (self.uavs[i].pos - self.uavs[k].pos).norm();
                if d < sep {
                    pairs += 1;
                    self.uav_sep_violation[i] = true;
                    self.uav_sep_violation[k] = true;
                }
                if self.uav_nearest[i].is_none_or(|(_, dn)| d < dn) {
                    self.uav_nearest[i] = Some((k, d));
                }
                if self.uav_nearest[k].is_none_or(|(_, dn)| d < dn) {
                    self.uav_nearest[k] = Some((i, d));
                }
            }
        }
        self.uav_pairs_now = pairs;
        self.counters.uav_separation_pair_steps += if self.step > 0 { pairs } else { 0 };
        let gsep = self.sc.ugv.separation;
        self.ugv_sep_violation.fill(false);
        let mut gpairs = 0u64;
        for j in 0..ng {
            for k in (j + 1)..ng {
                if (self.ugvs[j].pos - self.ugvs[k].pos).norm() < gsep {
                    gpairs += 1;
                    self.ugv_sep_violation[j] = true;
                    self.ugv_sep_violation[k] = true;
                }
            }
        }
        self.counters.ugv_separation_pair_steps += if self.step > 0 { gpairs } else { 0 };
    }

    /// The fraction of UGVs locked at this step.
    fn locked_fraction(&self) -> f64 {
        self.locked.iter().filter(|&&l| l).count() as f64 / self.ugvs.len().max(1) as f64
    }

    /// min over UGVs of p_j (`reward.team_worse_progress`): 1 while UGV j is locked, else
    /// ½ · exp(−d_j / `team_worse_scale`) with d_j its distance to the nearest UAV. 0 while
    /// the term is off (nothing to compute).
    fn worse_progress(&self) -> f64 {
        if self.sc.reward.team_worse_progress <= 0.0 {
            return 0.0;
        }
        let (nu, ng) = (self.uavs.len(), self.ugvs.len());
        let scale = self.sc.reward.team_worse_scale;
        (0..ng)
            .map(|j| {
                if self.locked[j] {
                    1.0
                } else {
                    let d = (0..nu)
                        .map(|i| self.dist[i * ng + j])
                        .fold(f64::INFINITY, f64::min);
                    0.5 * (-d / scale).exp()
                }
            })
            .fold(1.0, f64::min)
    }

    /// Whether UAV i's lock is paid `member_lock` this step (from this step's distances):
    /// while it is within the lock radius of some UGV, or, with `reward.member_lock_sole`,
    /// of some UGV no other UAV is within the lock radius of.
    fn member_locking(&self, i: usize) -> bool {
        let ng = self.ugvs.len();
        let nu = self.uavs.len();
        let r = self.sc.lock.radius;
        let near = |k: usize, j: usize| self.dist[k * ng + j] <= r;
        (0..ng).any(|j| {
            near(i, j)
                && !(self.sc.reward.member_lock_sole && (0..nu).any(|k| k != i && near(k, j)))
        })
    }

    /// The UGV whose last-known position is nearest to UAV i, with that distance.
    fn nearest_known_ugv(&self, i: usize) -> Option<(usize, f64)> {
        let p = self.uavs[i].pos;
        self.intel
            .iter()
            .enumerate()
            .filter(|(_, it)| it.last_seen_step.is_some())
            .map(|(j, it)| (j, (it.last_pos - p).norm()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }

    /// The sensed UAV nearest to UGV j, with its distance.
    fn nearest_sensed_uav(&self, j: usize) -> Option<(usize, f64)> {
        let mask = self.ugv_sensed[j];
        let p = self.ugvs[j].pos;
        (0..self.uavs.len())
            .filter(|i| mask & (1 << i) != 0)
            .map(|i| (i, (self.uavs[i].pos - p).norm()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }

    /// What UAV i's approach reward measures to, with the distance: its order's target
    /// where it has one (a Track order of a UGV never seen falls back), else the nearest
    /// known UGV.
    fn member_target(&self, i: usize) -> Option<(Target, f64)> {
        match self.orders[i] {
            Some(Order::Track(j)) if self.intel[j].last_seen_step.is_some() => {
                Some((Target::Ugv(j), self.target_distance(i, Target::Ugv(j))))
            }
            Some(Order::Search(r)) => {
                Some((Target::Rect(r), self.target_distance(i, Target::Rect(r))))
            }
            _ if self.sc.reward.approach_free => self
                .nearest_free_known_ugv(i)
                .or_else(|| self.nearest_known_ugv(i))
                .map(|(j, d)| (Target::Ugv(j), d)),
            _ => self.nearest_known_ugv(i).map(|(j, d)| (Target::Ugv(j), d)),
        }
    }

    /// Whether some UAV other than UAV i is within the lock radius of UGV j now.
    fn held_by_other(&self, i: usize, j: usize) -> bool {
        let ng = self.ugvs.len();
        (0..self.uavs.len()).any(|k| k != i && self.dist[k * ng + j] <= self.sc.lock.radius)
    }

    /// The known UGV nearest to UAV i among those no other UAV locks, with that distance.
    fn nearest_free_known_ugv(&self, i: usize) -> Option<(usize, f64)> {
        let p = self.uavs[i].pos;
        self.intel
            .iter()
            .enumerate()
            .filter(|(j, it)| it.last_seen_step.is_some() && !self.held_by_other(i, *j))
            .map(|(j, it)| (j, (it.last_pos - p).norm()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }

    fn target_distance(&self, i: usize, t: Target) -> f64 {
        let p = self.uavs[i].pos;
        match t {
            Target::Ugv(j) => (self.intel[j].last_pos - p).norm(),
            Target::Rect([x0, y0, x1, y1]) => {
                let dx = (x0 - p.x).max(0.0).max(p.x - x1);
                let dy = (y0 - p.y).max(0.0).max(p.y - y1);
                (dx * dx + dy * dy).sqrt()
            }
        }
    }

    fn init_tracks(&mut self) {
        for i in 0..self.uavs.len() {
            self.member_track[i] = self.member_target(i);
        }
        for j in 0..self.ugvs.len() {
            self.ugv_track[j] = self.nearest_sensed_uav(j);
        }
    }

    /// Each UAV's member reward this step ([`World::member_reward`]), its dense terms paid
    /// at `dense` of their value, and the members' share of the episode's reward terms.
    fn member_rewards(&mut self, dense: f64) {
        let r = &self.sc.reward;
        let nu = self.uavs.len();
        let per_uav = 1.0 / nu.max(1) as f64;
        let uav_step = self.sc.uav.speed * self.sc.episode.dt;
        for i in 0..nu {
            let mut m = 0.0;
            let locking = self.member_locking(i);
            let track =
                self.member_track[i].map(|(t, d_prev)| (d_prev, self.target_distance(i, t)));
            let terms = &mut self.counters.terms;
            if let Some((d_prev, d_now)) = track {
                let x =
                    dense * (r.member_approach * ((d_prev - d_now) / uav_step).clamp(-2.0, 2.0));
                m += x;
                terms.member_approach += x * per_uav;
            }
            let indicator = |on: bool| if on { 1.0 } else { 0.0 };
            let x = dense
                * lock_pay(
                    r,
                    r.member_lock,
                    indicator(locking),
                    indicator(self.member_locking_prev[i]),
                );
            self.member_locking_prev[i] = locking;
            m += x;
            terms.member_lock += x * per_uav;
            if self.uav_sep_violation[i] {
                m -= r.member_separation;
                terms.member_separation -= r.member_separation * per_uav;
            }
            if self.uav_wall[i] {
                m -= r.wall;
                terms.member_wall -= r.wall * per_uav;
            }
            self.member_reward[i] = m as f32;
        }
    }

    fn reward_and_events(&mut self) -> StepInfo {
        let r = &self.sc.reward;
        let ng = self.ugvs.len();
        let dt = self.sc.episode.dt;
        let all_locked = self.locked.iter().all(|&l| l);
        let locked_fraction = self.locked_fraction();
        self.counters.steps += 1;
        if !all_locked && self.locked.iter().any(|&l| l) {
            self.counters.partial_lock_steps += 1;
        }
        let n_det = self.intel.iter().filter(|it| it.detected).count();
        let mut lock_event = false;
        if all_locked && !self.all_locked_prev {
            let rearmed = self
                .last_event_step
                .is_none_or(|s| (self.step - s) as f64 * dt >= self.sc.lock.rearm_s - 1e-9);
            if rearmed {
                lock_event = true;
                self.last_event_step = Some(self.step);
                self.lock_events.push(self.time());
            }
        }
        self.all_locked_prev = all_locked;
        let violating_pairs = self.uav_pairs_now;
        // The dense terms' share this episode (1 unless `dense_anneal_episodes` is set; a
        // product with 1 is exact, so the rewards are bit for bit what they were).
        let dense = self.dense_scale;
        let t_detect = dense * (r.team_detect * n_det as f64 / ng as f64);
        let t_lock = dense * lock_pay(r, r.team_lock, locked_fraction, self.locked_fraction_prev);
        self.locked_fraction_prev = locked_fraction;
        let t_all = if all_locked { r.team_all_locked } else { 0.0 };
        let t_event = if lock_event { r.team_lock_event } else { 0.0 };
        let t_sep = -r.team_separation * violating_pairs as f64;
        let worse = self.worse_progress();
        let t_worse = if r.team_worse_progress > 0.0 {
            dense * (r.team_worse_progress * (r.shaping_gamma * worse - self.worse_progress_prev))
        } else {
            0.0
        };
        self.worse_progress_prev = worse;
        let team = if r.team_worse_progress > 0.0 {
            t_detect + t_lock + t_all + t_event + t_sep + t_worse
        } else {
            // Off: the sum as it always was (bit for bit).
            t_detect + t_lock + t_all + t_event + t_sep
        };
        let terms = &mut self.counters.terms;
        terms.team_detect += t_detect;
        terms.team_lock += t_lock;
        terms.team_all_locked += t_all;
        terms.team_lock_event += t_event;
        terms.team_separation += t_sep;
        terms.team_worse_progress += t_worse;
        self.member_rewards(dense);
        let r = &self.sc.reward;
        let ugv_step = self.sc.ugv.max_speed * dt;
        for j in 0..ng {
            let mut g = 0.0;
            if let Some((i, d_prev)) = self.ugv_track[j]
                && self.ugv_sensed[j] & (1 << i) != 0
            {
                let d_now = (self.uavs[i].pos - self.ugvs[j].pos).norm();
                g += r.ugv_flee * ((d_now - d_prev) / ugv_step).clamp(-2.0, 2.0);
            }
            if self.locked[j] {
                g -= r.ugv_locked;
            }
            if self.intel[j].detected {
                g -= r.ugv_detected;
            }
            if self.ugv_sep_violation[j] {
                g -= r.ugv_separation;
            }
            if self.ugv_wall[j] {
                g -= r.wall;
            }
            self.ugv_reward[j] = g as f32;
        }
        self.init_tracks();

        self.counters.team_reward += team;
        StepInfo {
            team_reward: team as f32,
            lock_event,
            done: self.step >= self.sc.episode.steps,
        }
    }

    /// Writes every agent's observation (layouts in docs/scenario.md).
    fn observe(&mut self) {
        self.observe_uavs();
        self.observe_ugvs();
    }

    /// Each UAV's observation ([`World::uav_obs`]).
    fn observe_uavs(&mut self) {
        let ng = self.ugvs.len();
        let (w, h) = (self.sc.arena.width, self.sc.arena.height);
        let fp = self.sc.uav.footprint_radius;
        let ud = self.sc.uav_obs_dim();
        let dt = self.sc.episode.dt;
        let sep = self.sc.uav.separation.max(1.0);
        for (i, u) in self.uavs.iter().enumerate() {
            let cs = self.uav_cs[i];
            let o = &mut self.uav_obs[i * ud..(i + 1) * ud];
            o[0] = (2.0 * u.pos.x / w - 1.0) as f32;
            o[1] = (2.0 * u.pos.y / h - 1.0) as f32;
            o[2] = cs.0 as f32;
            o[3] = cs.1 as f32;
            o[4] = (0..ng).any(|j| self.dist[i * ng + j] <= fp) as u8 as f32;
            for (j, it) in self.intel.iter().enumerate() {
                let b = 5 + 4 * j;
                match it.last_seen_step {
                    Some(seen) => {
                        let (f, l) = body(it.last_pos - u.pos, cs);
                        let d = (f * f + l * l).sqrt();
                        let (df, dl) = if d > 1e-9 { (f / d, l / d) } else { (0.0, 0.0) };
                        o[b] = df as f32;
                        o[b + 1] = dl as f32;
                        o[b + 2] = (d / (d + OBS_DISTANCE_SCALE)) as f32;
                        let age = (self.step - seen) as f64 * dt;
                        o[b + 3] = (age / OBS_MEMORY_S).min(1.0) as f32;
                    }
                    None => {
                        o[b] = 0.0;
                        o[b + 1] = 0.0;
                        o[b + 2] = 1.0;
                        o[b + 3] = 1.0;
                    }
                }
            }
            let b = 5 + 4 * ng;
            match self.uav_nearest[i] {
                Some((k, d)) => {
                    let (f, l) = body(self.uavs[k].pos - u.pos, cs);
                    o[b] = (f / (d + sep)) as f32;
                    o[b + 1] = (l / (d + sep)) as f32;
                }
                None => {
                    o[b] = 0.0;
                    o[b + 1] = 0.0;
                }
            }
            if self.sc.uav.observe_velocity {
                // Per UGV: its velocity when last detected, in this UAV's body frame, as a
                // fraction of the UGVs' top speed (zeros for a UGV never seen).
                let vmax = self.sc.ugv.max_speed.max(1e-9);
                for (j, it) in self.intel.iter().enumerate() {
                    let b = 7 + 4 * ng + 2 * j;
                    let (f, l) = match it.last_seen_step {
                        Some(_) => body(it.last_vel, cs),
                        None => (0.0, 0.0),
                    };
                    o[b] = (f / vmax).clamp(-1.0, 1.0) as f32;
                    o[b + 1] = (l / vmax).clamp(-1.0, 1.0) as f32;
                }
            }
        }
        if self.sc.uav.observe_locks {
            // Per UGV: 1 while some other UAV is within the lock radius of it.
            let b = self.sc.uav_lock_obs_offset();
            for i in 0..self.uavs.len() {
                for j in 0..ng {
                    self.uav_obs[i * ud + b + j] = self.held_by_other(i, j) as u8 as f32;
                }
            }
        }
    }

    /// Each UGV's observation ([`World::ugv_obs`]).
    fn observe_ugvs(&mut self) {
        let (w, h) = (self.sc.arena.width, self.sc.arena.height);
        let gd = self.sc.ugv_obs_dim();
        let cr = self.sc.ugv.sensing_radius;
        let gsep = self.sc.ugv.separation.max(1.0);
        let vmax = self.sc.ugv.max_speed;
        for (j, g) in self.ugvs.iter().enumerate() {
            let cs = self.ugv_cs[j];
            let o = &mut self.ugv_obs[j * gd..(j + 1) * gd];
            o[0] = (2.0 * g.pos.x / w - 1.0) as f32;
            o[1] = (2.0 * g.pos.y / h - 1.0) as f32;
            o[2] = cs.0 as f32;
            o[3] = cs.1 as f32;
            o[4] = (g.speed / vmax) as f32;
            let mask = self.ugv_sensed[j];
            o[5] = if self.locked[j] {
                1.0
            } else if mask != 0 {
                0.5
            } else {
                0.0
            };
            // The nearest sensed UAVs, nearest first.
            let mut best = [(usize::MAX, f64::INFINITY); UGV_SENSED_SLOTS];
            for (i, u) in self.uavs.iter().enumerate() {
                if mask & (1 << i) == 0 {
                    continue;
                }
                let d = (u.pos - g.pos).norm();
                if d < best[UGV_SENSED_SLOTS - 1].1 {
                    let mut k = UGV_SENSED_SLOTS - 1;
                    while k > 0 && best[k - 1].1 > d {
                        best[k] = best[k - 1];
                        k -= 1;
                    }
                    best[k] = (i, d);
                }
            }
            for (s, &(i, d)) in best.iter().enumerate() {
                let b = 6 + 3 * s;
                if i == usize::MAX {
                    o[b] = 0.0;
                    o[b + 1] = 0.0;
                    o[b + 2] = 0.0;
                } else {
                    let (f, l) = body(self.uavs[i].pos - g.pos, cs);
                    let (df, dl) = if d > 1e-9 { (f / d, l / d) } else { (0.0, 0.0) };
                    o[b] = df as f32;
                    o[b + 1] = dl as f32;
                    o[b + 2] = (cr / (d + cr)) as f32;
                }
            }
            let mut b = 6 + 3 * UGV_SENSED_SLOTS;
            for (k, other) in self.ugvs.iter().enumerate() {
                if k == j {
                    continue;
                }
                let rel = other.pos - g.pos;
                let d = rel.norm();
                let (f, l) = body(rel, cs);
                o[b] = (f / (d + gsep)) as f32;
                o[b + 1] = (l / (d + gsep)) as f32;
                b += 2;
            }
        }
    }

    /// Pays `scale` of the UAVs' dense reward terms from now on (the scenario's
    /// `reward.dense_anneal_episodes`: an actor sets [`crate::config::RewardConfig::dense_scale`] of
    /// the run's episode count at each episode's start). Kept across [`World::reset`]; 1
    /// (everything paid) until set. Clamped to [0, 1].
    pub fn set_dense_scale(&mut self, scale: f64) {
        self.dense_scale = if scale.is_finite() {
            scale.clamp(0.0, 1.0)
        } else {
            1.0
        };
    }

    /// The share of the UAVs' dense reward terms this world pays ([`World::set_dense_scale`]).
    pub fn dense_scale(&self) -> f64 {
        self.dense_scale
    }

    pub fn scenario(&self) -> &Scenario {
        &self.sc
    }
    /// The seed of the current episode.
    pub fn seed(&self) -> u64 {
        self.seed
    }
    /// Steps taken in this episode.
    pub fn step_index(&self) -> u32 {
        self.step
    }
    /// Simulated time, seconds (rounded to the nanosecond, so 309 × 0.1 reads 30.9).
    pub fn time(&self) -> f64 {
        (self.step as f64 * self.sc.episode.dt * 1e9).round() / 1e9
    }
    pub fn done(&self) -> bool {
        self.step >= self.sc.episode.steps
    }
    pub fn uavs(&self) -> &[Vehicle] {
        &self.uavs
    }
    pub fn ugvs(&self) -> &[Vehicle] {
        &self.ugvs
    }
    /// What the UAV group knows of each UGV.
    pub fn intel(&self) -> &[Intel] {
        &self.intel
    }
    /// Bit mask of the UAVs that UGV j knows about (bit i = UAV i).
    pub fn ugv_sensed(&self, j: usize) -> u32 {
        self.ugv_sensed[j]
    }
    /// Lock state of each UGV at this step.
    pub fn locked(&self) -> &[bool] {
        &self.locked
    }
    /// Distance from UAV i to UGV j, metres.
    pub fn distance(&self, i: usize, j: usize) -> f64 {
        self.dist[i * self.ugvs.len() + j]
    }
    /// Start times of the simultaneous lock events so far, seconds.
    pub fn lock_events(&self) -> &[f64] {
        &self.lock_events
    }
    /// The UAVs have won: enough simultaneous lock events.
    pub fn uav_win(&self) -> bool {
        self.lock_events.len() >= self.sc.lock.win_locks as usize
    }
    pub fn counters(&self) -> &EpisodeCounters {
        &self.counters
    }
    /// UAV observations, `uav_obs_dim()` values per UAV, UAV-major.
    pub fn uav_obs(&self) -> &[f32] {
        &self.uav_obs
    }
    /// UGV observations, `ugv_obs_dim()` values per UGV.
    pub fn ugv_obs(&self) -> &[f32] {
        &self.ugv_obs
    }
    /// Member reward of each UAV at the last step.
    pub fn member_reward(&self) -> &[f32] {
        &self.member_reward
    }
    /// Reward of each UGV at the last step.
    pub fn ugv_reward(&self) -> &[f32] {
        &self.ugv_reward
    }
    /// Which UAVs touched the wall at the last step.
    pub fn uav_wall(&self) -> &[bool] {
        &self.uav_wall
    }
    /// Which UAVs are closer than the separation to another UAV at this step.
    pub fn uav_separation_violation(&self) -> &[bool] {
        &self.uav_sep_violation
    }

    /// Tells the UAV group where UGV `j` was at step `observed` (a commander's proofreading
    /// supplement). The group's intel takes it where it is newer than the group's own last
    /// detection (a UGV in a footprint now is never overwritten), and the observations are
    /// rewritten so the next action sees it; their layout does not change. An unknown
    /// velocity (`None`) is held as zero, as for a UGV never seen. The approach shaping
    /// measures from the new position from the next step on, so the correction itself pays
    /// nothing. Returns whether the intel changed; an index out of range, a step in the
    /// future or a non-finite value changes nothing.
    pub fn tell(&mut self, j: usize, pos: V2, vel: Option<V2>, observed: u32) -> bool {
        let finite = |v: &V2| v.x.is_finite() && v.y.is_finite();
        if j >= self.intel.len()
            || observed > self.step
            || !finite(&pos)
            || vel.as_ref().is_some_and(|v| !finite(v))
        {
            return false;
        }
        let it = &mut self.intel[j];
        if it.detected || it.last_seen_step.is_some_and(|s| s >= observed) {
            return false;
        }
        it.last_seen_step = Some(observed);
        it.last_pos = pos;
        it.last_vel = vel.unwrap_or_else(V2::zeros);
        for i in 0..self.uavs.len() {
            self.member_track[i] = self.member_target(i);
        }
        self.observe();
        true
    }

    /// Sets the commander's orders, one per UAV (`None`: autonomous), until the next call
    /// or the episode's end. An order naming a UGV the world lacks, or a rectangle that is
    /// not finite and ordered, counts as none. Only the member approach reward changes:
    /// it measures from the order's target from the next step on (the change itself pays
    /// nothing). The observations do not show the orders.
    pub fn set_orders(&mut self, orders: &[Option<Order>]) {
        let ng = self.ugvs.len();
        for i in 0..self.uavs.len() {
            self.orders[i] = orders.get(i).copied().flatten().filter(|o| match *o {
                Order::Track(j) => j < ng,
                Order::Search([x0, y0, x1, y1]) => {
                    [x0, y0, x1, y1].iter().all(|v| v.is_finite()) && x0 < x1 && y0 < y1
                }
            });
            self.member_track[i] = self.member_target(i);
        }
        if self.orders.iter().any(Option::is_some) {
            self.orders_given += 1;
        }
    }

    /// How many times orders have been given in this world (never reset): a policy that
    /// folds orders into its state sees a new intention's orders by this count changing.
    pub fn orders_given(&self) -> u64 {
        self.orders_given
    }

    /// The commander's orders in force, per UAV.
    pub fn orders(&self) -> &[Option<Order>] {
        &self.orders
    }

    /// The orders as one value per UAV, what a commander's intention writes into the ALE
    /// channel: tracking UGV j is (j + 1) / UGVs (0.5 and 1 with two), searching an area
    /// −1, no order 0.
    pub fn order_codes(&self) -> Vec<f32> {
        let ng = self.ugvs.len().max(1) as f32;
        self.orders
            .iter()
            .map(|o| match o {
                Some(Order::Track(j)) => (*j as f32 + 1.0) / ng,
                Some(Order::Search(_)) => -1.0,
                None => 0.0,
            })
            .collect()
    }

    /// Test hook: moves the vehicles by hand and recomputes sensing and observations. The
    /// episode's history (step count, lock events, the previous step's lock state) stays,
    /// so the next [`World::step`] judges lock onsets against the state before the move.
    #[doc(hidden)]
    pub fn set_state(&mut self, uavs: &[Vehicle], ugvs: &[Vehicle]) {
        self.uavs.copy_from_slice(uavs);
        self.ugvs.copy_from_slice(ugvs);
        self.update_trig();
        let (prev, counters) = (self.all_locked_prev, self.counters);
        self.sense();
        (self.all_locked_prev, self.counters) = (prev, counters);
        self.init_tracks();
        self.observe();
    }
}
