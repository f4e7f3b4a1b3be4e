//! Policies that drive either side without learning: `random` and `scripted`.
//!
//! A policy sees the [`World`] and the observation vectors of its side. The scripted
//! policies read only what their side may know — the UAV group's shared [`Intel`] and a
//! UGV's sensed UAVs — never the other side's true state, so their win rates are a fair
//! bar for learned policies to clear.

use crate::config::{UAV_ACT_DIM, UGV_ACT_DIM};
use crate::rng::Rng;
use crate::world::{Intel, V2, World};
use std::f64::consts::PI;

/// Chooses the UAV group's actions: one value in [-1, 1] per UAV (turn-rate fraction).
pub trait UavPolicy: Send {
    /// Called once at the start of every episode.
    fn reset(&mut self, world: &World);
    fn act(&mut self, world: &World, uav_obs: &[f32], actions: &mut [f32]);
}

/// Chooses the UGVs' actions: per UGV, turn-rate fraction and speed, each in [-1, 1].
pub trait UgvPolicy: Send {
    fn reset(&mut self, world: &World);
    fn act(&mut self, world: &World, ugv_obs: &[f32], actions: &mut [f32]);
}

/// The action in [-1, 1] that turns from `heading` toward `desired` as fast as the bound
/// allows within one step.
#[inline]
pub fn steer(heading: f64, desired: f64, max_turn_rate: f64, dt: f64) -> f32 {
    let mut diff = (desired - heading) % (2.0 * PI);
    if diff > PI {
        diff -= 2.0 * PI;
    } else if diff < -PI {
        diff += 2.0 * PI;
    }
    (diff / (max_turn_rate * dt)).clamp(-1.0, 1.0) as f32
}

/// The earliest time τ ≥ 0 at which a pursuer at the origin moving at `speed` can meet a
/// target at `rel` moving with constant velocity `vel`: |rel + vel·τ| = speed·τ.
pub fn intercept_time(rel: V2, vel: V2, speed: f64) -> Option<f64> {
    let a = vel.norm_squared() - speed * speed;
    let b = 2.0 * rel.dot(&vel);
    let c = rel.norm_squared();
    if a.abs() < 1e-9 {
        return if b < 0.0 { Some(-c / b) } else { None };
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    let (t1, t2) = ((-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a));
    let (lo, hi) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
    if lo >= 0.0 {
        Some(lo)
    } else if hi >= 0.0 {
        Some(hi)
    } else {
        None
    }
}

/// Uniform random actions every step, for either side.
pub struct RandomPolicy {
    rng: Rng,
}

impl RandomPolicy {
    pub fn new(seed: u64, stream: u64) -> Self {
        RandomPolicy {
            rng: Rng::new(seed, stream),
        }
    }
    fn fill(&mut self, actions: &mut [f32]) {
        for a in actions {
            *a = self.rng.symmetric_f32();
        }
    }
}

impl UavPolicy for RandomPolicy {
    fn reset(&mut self, _world: &World) {}
    fn act(&mut self, _world: &World, _obs: &[f32], actions: &mut [f32]) {
        self.fill(actions);
    }
}

impl UgvPolicy for RandomPolicy {
    fn reset(&mut self, _world: &World) {}
    fn act(&mut self, _world: &World, _obs: &[f32], actions: &mut [f32]) {
        self.fill(actions);
    }
}

/// Tunables of the scripted searcher.
#[derive(Clone, Debug)]
pub struct SearcherParams {
    /// Intel older than this no longer drives pursuit, seconds.
    pub pursue_memory_s: f64,
    /// Longest look-ahead of the intercept point, seconds.
    pub lead_max_s: f64,
    /// Within this distance of its target a pursuer stops keeping the separation, metres.
    pub close_in: f64,
    /// Radius of the ring of stations around a target, metres.
    pub ring_radius: f64,
    /// A pursuer this close to its station counts as on station, metres.
    pub station_tolerance: f64,
    /// Weight of the separation push against the heading to the aim point.
    pub separation_gain: f64,
}

impl Default for SearcherParams {
    fn default() -> Self {
        SearcherParams {
            pursue_memory_s: 6.0,
            lead_max_s: 5.0,
            close_in: 15.0,
            ring_radius: 24.0,
            station_tolerance: 8.0,
            separation_gain: 1.5,
        }
    }
}

/// The scripted UAV searcher: each UAV sweeps its own sector of the arena in lanes one
/// footprint wide; when the group knows where a UGV is, the UAVs nearest to it (up to an
/// even share of the group per UGV) leave their sectors to intercept it, the flankers
/// aiming to either side of its course; everyone not closing in keeps the separation.
pub struct ScriptedSearcher {
    pub params: SearcherParams,
    sweeps: Vec<Vec<V2>>,
    next_wp: Vec<usize>,
    /// Per UGV: its pursuers have been told to converge.
    converge: Vec<bool>,
}

impl Default for ScriptedSearcher {
    fn default() -> Self {
        Self::new(SearcherParams::default())
    }
}

impl ScriptedSearcher {
    pub fn new(params: SearcherParams) -> Self {
        ScriptedSearcher {
            params,
            sweeps: Vec::new(),
            next_wp: Vec::new(),
            converge: Vec::new(),
        }
    }

    /// Splits the arena into one cell per UAV (a grid as square as the count allows) and
    /// lays a boustrophedon sweep in each; UAVs take the cells nearest to them.
    fn plan(&mut self, world: &World) {
        let sc = world.scenario();
        let n = sc.uav.count;
        let cols = (1..=n).filter(|c| n.is_multiple_of(*c)).min_by_key(|&c| {
            let rows = n / c;
            let cell_w = sc.arena.width / c as f64;
            let cell_h = sc.arena.height / rows as f64;
            ((cell_w / cell_h).ln().abs() * 1000.0) as i64
        });
        let cols = cols.unwrap_or(n);
        let rows = n / cols;
        let (cw, ch) = (sc.arena.width / cols as f64, sc.arena.height / rows as f64);
        let lane = (1.6 * sc.uav.footprint_radius).max(1.0);
        let mut cells: Vec<Vec<V2>> = Vec::new();
        for r in 0..rows {
            for c in 0..cols {
                let (x0, y0) = (c as f64 * cw, r as f64 * ch);
                let margin_x = (lane / 2.0).min(cw / 2.0);
                let margin_y = (lane / 2.0).min(ch / 2.0);
                let lanes = ((cw - 2.0 * margin_x) / lane).ceil().max(0.0) as usize + 1;
                let mut wps = Vec::new();
                for k in 0..lanes {
                    let x = (x0 + margin_x + k as f64 * lane).min(x0 + cw - margin_x);
                    let (ya, yb) = (y0 + margin_y, y0 + ch - margin_y);
                    if k % 2 == 0 {
                        wps.push(V2::new(x, ya));
                        wps.push(V2::new(x, yb));
                    } else {
                        wps.push(V2::new(x, yb));
                        wps.push(V2::new(x, ya));
                    }
                }
                cells.push(wps);
            }
        }
        // Greedy assignment of cells to UAVs by distance to the cell's first waypoint.
        let uavs = world.uavs();
        let mut taken = vec![false; cells.len()];
        let mut assign = vec![usize::MAX; n];
        let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
        for (i, u) in uavs.iter().enumerate() {
            for (k, wps) in cells.iter().enumerate() {
                pairs.push(((u.pos - wps[0]).norm(), i, k));
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, i, k) in pairs {
            if assign[i] == usize::MAX && !taken[k] {
                assign[i] = k;
                taken[k] = true;
            }
        }
        self.sweeps = assign.iter().map(|&k| cells[k].clone()).collect();
        self.next_wp = vec![0; n];
        self.converge = vec![false; sc.ugv.count];
    }

    fn predicted(it: &Intel, age: f64, world: &World) -> V2 {
        let sc = world.scenario();
        let p = it.last_pos + it.last_vel * age.min(2.0);
        V2::new(
            p.x.clamp(0.0, sc.arena.width),
            p.y.clamp(0.0, sc.arena.height),
        )
    }

    /// The targets the group knows well enough to chase, as (ugv, predicted position,
    /// velocity); each UAV's role, (target slot, rank), by greedy assignment (nearest
    /// (UAV, target) pairs first, at most n / ng UAVs per target); and how many UAVs pursue
    /// each target.
    #[allow(clippy::type_complexity)]
    fn assign(
        &self,
        world: &World,
    ) -> (
        Vec<(usize, V2, V2)>,
        Vec<Option<(usize, usize)>>,
        Vec<usize>,
    ) {
        let sc = world.scenario();
        let p = &self.params;
        let dt = sc.episode.dt;
        let uavs = world.uavs();
        let n = uavs.len();
        let ng = sc.ugv.count;
        let now = world.step_index();
        let mut targets: Vec<(usize, V2, V2)> = Vec::new();
        for (j, it) in world.intel().iter().enumerate() {
            if let Some(seen) = it.last_seen_step {
                let age = (now - seen) as f64 * dt;
                if age <= p.pursue_memory_s {
                    targets.push((j, Self::predicted(it, age, world), it.last_vel));
                }
            }
        }
        // Greedy assignment: nearest (UAV, target) pairs first, at most n / ng per target.
        let quota = (n / ng).max(1);
        let mut role: Vec<Option<(usize, usize)>> = vec![None; n]; // (target slot, rank)
        let mut filled = vec![0usize; targets.len()];
        let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
        for (i, u) in uavs.iter().enumerate() {
            for (t, &(_, tp, _)) in targets.iter().enumerate() {
                pairs.push(((u.pos - tp).norm(), i, t));
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, i, t) in pairs {
            if role[i].is_none() && filled[t] < quota {
                role[i] = Some((t, filled[t]));
                filled[t] += 1;
            }
        }
        (targets, role, filled)
    }
}

impl UavPolicy for ScriptedSearcher {
    fn reset(&mut self, world: &World) {
        self.plan(world);
    }

    fn act(&mut self, world: &World, _obs: &[f32], actions: &mut [f32]) {
        debug_assert_eq!(actions.len(), world.uavs().len() * UAV_ACT_DIM);
        if self.sweeps.len() != world.uavs().len() {
            self.plan(world);
        }
        let sc = world.scenario();
        let p = &self.params;
        let dt = sc.episode.dt;
        let uavs = world.uavs();
        let n = uavs.len();
        let (targets, role, filled) = self.assign(world);

        // Encirclement: each target's pursuers take stations evenly spaced on a ring
        // around its predicted position, the first one across its course; when all are
        // on station (or the target is already running at top speed) they converge.
        let mut ring_dir: Vec<f64> = Vec::with_capacity(targets.len());
        for &(_, _, tv) in &targets {
            ring_dir.push(if tv.norm() > 1e-6 {
                tv.y.atan2(tv.x)
            } else {
                0.0
            });
        }
        let station = |i: usize| -> Option<V2> {
            let (t, rank) = role[i]?;
            let k = filled[t].max(1) as f64;
            let a = ring_dir[t] + std::f64::consts::TAU * rank as f64 / k;
            Some(targets[t].1 + V2::new(a.cos(), a.sin()) * p.ring_radius)
        };
        for (t, &(j, _, tv)) in targets.iter().enumerate() {
            let members: Vec<usize> = (0..n)
                .filter(|&i| role[i].is_some_and(|r| r.0 == t))
                .collect();
            let ready = members.iter().all(|&i| {
                station(i).is_some_and(|s| (s - uavs[i].pos).norm() < p.station_tolerance)
            });
            let running = tv.norm() > 0.9 * sc.ugv.max_speed;
            if ready || running {
                self.converge[j] = true;
            }
        }
        for (j, it) in world.intel().iter().enumerate() {
            if !targets.iter().any(|t| t.0 == j) || it.last_seen_step.is_none() {
                self.converge[j] = false;
            }
        }

        let sep = sc.uav.separation;
        for i in 0..n {
            let u = &uavs[i];
            let (aim, closing) = match role[i] {
                Some((t, _)) => {
                    let (j, tp, tv) = targets[t];
                    let d = (tp - u.pos).norm();
                    if self.converge[j] {
                        let tau = intercept_time(tp - u.pos, tv, sc.uav.speed)
                            .unwrap_or(d / sc.uav.speed)
                            .min(p.lead_max_s);
                        (tp + tv * tau, true)
                    } else {
                        (station(i).unwrap_or(tp), d <= p.close_in)
                    }
                }
                None => {
                    let wps = &self.sweeps[i];
                    let mut k = self.next_wp[i] % wps.len();
                    if (wps[k] - u.pos).norm() < sc.uav.footprint_radius * 0.5 {
                        k = (k + 1) % wps.len();
                        self.next_wp[i] = k;
                    }
                    (wps[k], false)
                }
            };
            let to = aim - u.pos;
            let mut dir = if to.norm() > 1e-9 {
                to / to.norm()
            } else {
                V2::new(u.heading.cos(), u.heading.sin())
            };
            if !closing {
                let mut push = V2::zeros();
                for (k, o) in uavs.iter().enumerate() {
                    if k == i {
                        continue;
                    }
                    let rel = u.pos - o.pos;
                    let d = rel.norm();
                    if d < sep && d > 1e-9 {
                        push += rel / d * (sep - d) / sep;
                    }
                }
                dir += push * p.separation_gain;
            }
            let desired = dir.y.atan2(dir.x);
            actions[i] = steer(u.heading, desired, sc.uav.max_turn_rate, dt);
        }
    }
}

/// Tunables of the scripted evader.
#[derive(Clone, Debug)]
pub struct EvaderParams {
    /// Speed while no UAV is sensed, as a fraction of the top speed.
    pub cruise_fraction: f64,
    /// Distance from a wall at which it starts to steer away, metres.
    pub wall_margin: f64,
    /// Random drift of the wander course, rad/√s.
    pub wander_sigma: f64,
}

impl Default for EvaderParams {
    fn default() -> Self {
        EvaderParams {
            cruise_fraction: 0.6,
            wall_margin: 25.0,
            wander_sigma: 0.6,
        }
    }
}

/// The scripted UGV evader: at top speed away from every UAV it knows of (nearer ones
/// weigh more), otherwise wandering at cruise speed on a drifting course; always steering
/// off walls and away from the other UGV inside the separation distance.
pub struct ScriptedEvader {
    pub params: EvaderParams,
    rng: Rng,
    seed_stream: (u64, u64),
    wander: Vec<f64>,
}

impl ScriptedEvader {
    pub fn new(seed: u64, stream: u64, params: EvaderParams) -> Self {
        ScriptedEvader {
            params,
            rng: Rng::new(seed, stream),
            seed_stream: (seed, stream),
            wander: Vec::new(),
        }
    }
}

impl UgvPolicy for ScriptedEvader {
    fn reset(&mut self, world: &World) {
        self.rng = Rng::new(self.seed_stream.0, self.seed_stream.1);
        self.wander = world.ugvs().iter().map(|g| g.heading).collect();
    }

    fn act(&mut self, world: &World, _obs: &[f32], actions: &mut [f32]) {
        debug_assert_eq!(actions.len(), world.ugvs().len() * UGV_ACT_DIM);
        let sc = world.scenario();
        let p = &self.params;
        let dt = sc.episode.dt;
        if self.wander.len() != world.ugvs().len() {
            self.wander = world.ugvs().iter().map(|g| g.heading).collect();
        }
        let (w, h) = (sc.arena.width, sc.arena.height);
        let ugvs = world.ugvs();
        for (j, g) in ugvs.iter().enumerate() {
            let mask = world.ugv_sensed(j);
            let mut flee = V2::zeros();
            for (i, u) in world.uavs().iter().enumerate() {
                if mask & (1 << i) != 0 {
                    let rel = g.pos - u.pos;
                    let d = rel.norm().max(0.5);
                    flee += rel / (d * d);
                }
            }
            let threatened = mask != 0;
            self.wander[j] += self.rng.normal() * p.wander_sigma * dt.sqrt();
            let mut dir = if threatened && flee.norm() > 1e-12 {
                flee / flee.norm()
            } else {
                V2::new(self.wander[j].cos(), self.wander[j].sin())
            };
            let m = p.wall_margin;
            let mut wall = V2::zeros();
            if g.pos.x < m {
                wall.x += (m - g.pos.x) / m;
            }
            if g.pos.x > w - m {
                wall.x -= (g.pos.x - (w - m)) / m;
            }
            if g.pos.y < m {
                wall.y += (m - g.pos.y) / m;
            }
            if g.pos.y > h - m {
                wall.y -= (g.pos.y - (h - m)) / m;
            }
            dir += wall * 2.0;
            for (k, o) in ugvs.iter().enumerate() {
                if k != j {
                    let rel = g.pos - o.pos;
                    let d = rel.norm();
                    if d < sc.ugv.separation && d > 1e-9 {
                        dir += rel / d * 0.5;
                    }
                }
            }
            let desired = dir.y.atan2(dir.x);
            if !threatened && wall.norm() > 0.0 {
                self.wander[j] = desired;
            }
            actions[2 * j] = steer(g.heading, desired, sc.ugv.max_turn_rate, dt);
            let frac = if threatened { 1.0 } else { p.cruise_fraction };
            let lo = sc.ugv.min_speed;
            let speed = frac * sc.ugv.max_speed;
            let s = if sc.ugv.max_speed > lo {
                ((speed - lo) / (sc.ugv.max_speed - lo)).clamp(0.0, 1.0)
            } else {
                1.0
            };
            actions[2 * j + 1] = (2.0 * s - 1.0) as f32;
        }
    }
}
