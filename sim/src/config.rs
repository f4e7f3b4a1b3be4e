//! Scenario configuration: every value of the paper's Table 2 plus the decisions the paper
//! leaves open (see `docs/scenario.md` for each one and its reason).
//!
//! A scenario is a TOML file. Every field has a default equal to built-in scenario `1`, so a
//! file only needs the values it changes. Unknown fields are refused (a typo never passes
//! silently) and every value is range-checked by [`Scenario::validate`], with an error
//! naming the field, the value and the allowed range.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// The built-in scenario files, embedded in the binary.
pub const BUILTIN_SCENARIO_1: &str = include_str!("../scenarios/1.toml");
pub const BUILTIN_SCENARIO_2: &str = include_str!("../scenarios/2.toml");
/// The presets of the paper's time scale: scenarios 1 and 2 in a 90 m arena
/// (`1-paper-time`, `2-paper-time`; docs/scenario.md).
pub const BUILTIN_SCENARIO_1_PAPER_TIME: &str = include_str!("../scenarios/1-paper-time.toml");
pub const BUILTIN_SCENARIO_2_PAPER_TIME: &str = include_str!("../scenarios/2-paper-time.toml");

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("scenario field `{field}` = {value} is out of range: expected {expected}")]
    OutOfRange {
        field: &'static str,
        value: String,
        expected: String,
    },
    #[error("scenario {source_name}: {message}")]
    Parse {
        source_name: String,
        message: String,
    },
    #[error("cannot read scenario file {path}: {err}")]
    Io { path: String, err: std::io::Error },
}

/// Which algorithm trains the UGVs in this scenario (the paper: IL-DDPG in scenario 1,
/// MADDPG in scenario 2). Read by the learner; the simulator only records it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UgvLearner {
    IlDdpg,
    Maddpg,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Scenario {
    /// Free-form name shown in reports.
    pub name: String,
    pub episode: EpisodeConfig,
    pub arena: ArenaConfig,
    pub uav: UavConfig,
    pub ugv: UgvConfig,
    pub lock: LockConfig,
    pub reward: RewardConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpisodeConfig {
    /// Simulation time step ΔT, seconds. Paper (Table 1): 0.1.
    pub dt: f64,
    /// Steps per episode. Paper (Table 1): 1800, i.e. 180 s.
    pub steps: u32,
}

/// An axis-aligned rectangle `[x_min, y_min, x_max, y_max]` in metres.
pub type Rect = [f64; 4];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ArenaConfig {
    /// Arena width (x extent), metres. The paper gives none; see docs/scenario.md.
    pub width: f64,
    /// Arena height (y extent), metres.
    pub height: f64,
    /// Where UAVs start, uniformly at random, metres. The paper: "random, within a
    /// limited area".
    pub uav_spawn: Rect,
    /// Where UGVs start, uniformly at random, metres.
    pub ugv_spawn: Rect,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UavConfig {
    /// Number of UAV searchers. Paper: 6.
    pub count: usize,
    /// Constant flight speed v_S, m/s. Paper (Table 2): 8.6.
    pub speed: f64,
    /// Turn-rate bound Maxω_S, rad/s. Paper (Table 2): 3.
    pub max_turn_rate: f64,
    /// Mutual exclusivity distance between UAVs, metres. Paper (Table 2): 32. Closer pairs
    /// are violations: counted and penalised, not prevented.
    pub separation: f64,
    /// Reconnaissance altitude, metres. Paper (Table 2): 800. Held constant; it fixes the
    /// footprint below and takes no part in the planar kinematics.
    pub altitude: f64,
    /// Radius of the reconnaissance footprint on the ground, metres: a UGV within this
    /// horizontal distance of a UAV is detected.
    pub footprint_radius: f64,
    /// Also observe each UGV's velocity when last detected (2 more values per UGV, after
    /// the paper's 15), as the scripted searcher uses it to intercept. Ours; default true:
    /// without it the UAVs won 8% against the scripted evader where with it they won
    /// 55–57% (docs/results.md). `false` gives the paper's 15 inputs.
    pub observe_velocity: bool,
    /// Also observe, per UGV, whether some *other* UAV locks it now (1 more value per UGV,
    /// after the velocities), as the group shares its tracking state: what a UAV needs to
    /// tell a UGV already held from one nobody holds, which the paper's inputs do not say.
    /// Ours; default false: trained with it, the README recipe fell on four training seeds of
    /// four (median 14.3% against 59.6%, docs/results.md).
    pub observe_locks: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UgvConfig {
    /// Number of UGVs. Paper: 2.
    pub count: usize,
    /// Top speed, m/s. Paper (Table 2): 9.2. A UGV picks its speed in
    /// [min_speed, max_speed] every step.
    pub max_speed: f64,
    /// Lowest commandable speed, m/s.
    pub min_speed: f64,
    /// Turn-rate bound, rad/s. Paper (Table 2): 1.8.
    pub max_turn_rate: f64,
    /// Mutual exclusivity distance between UGVs, metres. Paper (Table 2): 12.
    pub separation: f64,
    /// Counter-reconnaissance range: a UGV knows the position of every UAV within this
    /// horizontal distance, metres.
    pub sensing_radius: f64,
    /// Whether the UGVs share what they sense (scenario 2, where they train with
    /// centralised MADDPG) or each knows only its own (scenario 1, IL-DDPG: "the
    /// information vision of every UGV is only limited to itself and searching UAV").
    pub share_sensing: bool,
    /// Which algorithm trains the UGVs.
    pub learner: UgvLearner,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LockConfig {
    /// A UGV is locked while some UAV is within this horizontal distance, metres.
    /// Paper (Table 2): 1.6.
    pub radius: f64,
    /// A simultaneous lock event starts when every UGV becomes locked at once. The UAVs win
    /// an episode when this many events have happened.
    pub win_locks: u32,
    /// After an event, all-locked must have been lost and regained, and at least this many
    /// seconds must have passed since the last event, before another event counts. Keeps a
    /// lock that flickers at the radius from counting as several, seconds.
    pub rearm_s: f64,
}

/// Reward coefficients. Each reward is a sum of indicator or shaping terms times one of
/// these; see docs/scenario.md for the terms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Team (whole) reward per step, times the fraction of UGVs detected.
    pub team_detect: f64,
    /// Team reward per step, times the fraction of UGVs locked.
    pub team_lock: f64,
    /// Team reward per step while every UGV is locked.
    pub team_all_locked: f64,
    /// Team reward at the step a simultaneous lock event starts.
    pub team_lock_event: f64,
    /// Team penalty per step for each UAV pair closer than the separation.
    pub team_separation: f64,
    /// Member reward per step for closing on the nearest known UGV, per UAV step length
    /// (v·ΔT) closed.
    pub member_approach: f64,
    /// Member reward per step while this UAV locks some UGV.
    pub member_lock: f64,
    /// Member penalty per step while this UAV is closer than the separation to another.
    pub member_separation: f64,
    /// Penalty per step while a vehicle (either side) touches the arena boundary.
    pub wall: f64,
    /// UGV penalty per step while locked.
    pub ugv_locked: f64,
    /// UGV penalty per step while detected by some UAV.
    pub ugv_detected: f64,
    /// UGV reward per step for opening distance from the nearest sensed UAV, per
    /// top-speed step length closed.
    pub ugv_flee: f64,
    /// UGV penalty per step while closer than the separation to another UGV.
    pub ugv_separation: f64,
    /// How `team_lock` and `member_lock` pay. 0 (the default): per step, while locked.
    /// Above 0: as a potential-based shaping term of height `lock_potential` steps (Ng,
    /// Harada & Russell 1999): with Φ = coefficient × `lock_potential` × (fraction of UGVs
    /// locked, for the team; 1 while this UAV locks some UGV, for a member), a step pays
    /// `shaping_gamma`·Φ(now) − Φ(before). Gaining a lock then pays what holding it for
    /// `lock_potential` steps did, losing it costs as much, and holding it pays nothing
    /// (a little less than nothing, (γ − 1)·Φ), so a policy can no longer collect the
    /// per-step lock terms by holding one UGV for the whole episode without ever locking
    /// both; what remains to be collected is the simultaneous lock (`team_all_locked`,
    /// `team_lock_event`). Steps.
    pub lock_potential: f64,
    /// The discount γ of the potential-based terms; the learner's γ (0.99 by default)
    /// keeps them exactly policy-invariant.
    pub shaping_gamma: f64,
    /// What `member_approach` measures to for a UAV without an order. false (the default):
    /// the nearest known UGV. true: the nearest known UGV that no other UAV locks (the
    /// nearest known where another UAV locks every one), so that while one UAV holds a
    /// UGV the rest are paid for closing on the other, not for crowding the one held.
    pub approach_free: bool,
    /// Who `member_lock` pays. false (the default): every UAV within the lock radius of
    /// some UGV. true: a UAV only while it is the *sole* UAV within the lock radius of
    /// some UGV: the difference reward of the lock (Wolpert & Tumer 2002: the team's lock
    /// count with this UAV, less the count without it), so a second UAV on a UGV already
    /// held earns nothing from the lock term, and a member's lock pay rises only by
    /// holding a UGV no other UAV holds. The team terms are unchanged.
    pub member_lock_sole: bool,
    /// Team shaping on the UGV held *least* (0, the default: off). A potential
    /// Φ = `team_worse_progress` × min over UGVs of p_j, where p_j is 1 while UGV j is
    /// locked and otherwise ½ · exp(−d_j / `team_worse_scale`), d_j the distance from UGV j
    /// to its nearest UAV; a step pays `shaping_gamma`·Φ(now) − Φ(before).
    /// Holding one UGV while the other is far pays nothing: only closing on, and locking,
    /// the UGV held least raises Φ, and Φ is at its height only while every UGV is locked.
    /// Meant with the per-step holding terms off (`team_lock = 0`, `member_lock = 0`).
    /// Reward units (the potential's height).
    pub team_worse_progress: f64,
    /// The distance scale of `team_worse_progress`, m. Default 50: closing at the UAVs'
    /// top speed (0.86 m a step) raises Φ by 1.7% a step against the 1% that γ = 0.99 takes
    /// off a held potential, so closing pays; larger reaches further but pays less per
    /// metre than the discount costs.
    pub team_worse_scale: f64,
    /// Anneals the UAVs' dense terms away over training (0, the default: off). From a run's
    /// episode e on, `team_detect`, `team_lock`, `team_worse_progress`, `member_approach`
    /// and `member_lock` pay max(0, 1 − e / `dense_anneal_episodes`) of what they would;
    /// the simultaneous-lock terms (`team_all_locked`, `team_lock_event`) and the penalties
    /// (separation, wall) are never scaled, so by the end only winning pays. As the
    /// hide-and-seek team reward pays only when every hider is hidden: the per-step lock
    /// terms that let a policy settle for holding one UGV fade. The episode count is the
    /// one the exploration noise follows ([`crate::World::set_dense_scale`]). Episodes.
    pub dense_anneal_episodes: u64,
}

impl RewardConfig {
    /// An upper bound on the magnitude of any one step's reward of a game with `uavs`
    /// UAVs: the team reward, a UAV's member reward, and a UGV's reward (and so the UGVs'
    /// mean), each the sum of its terms at their largest (a potential-based lock term at
    /// `lock_potential · max(γ, 1)` of its coefficient, the approach and flee terms at
    /// their clamp of 2 step lengths, the team separation penalty for every UAV pair).
    /// What a learner takes as the range of a plausible reward (a transition outside it
    /// did not come from this game).
    pub fn step_bound(&self, uavs: usize) -> f64 {
        let pot = if self.lock_potential > 0.0 {
            self.lock_potential * self.shaping_gamma.abs().max(1.0)
        } else {
            1.0
        };
        let pairs = (uavs * uavs.saturating_sub(1) / 2) as f64;
        let team = self.team_detect.abs()
            + self.team_lock.abs() * pot
            + self.team_all_locked.abs()
            + self.team_lock_event.abs()
            + self.team_separation.abs() * pairs
            + self.team_worse_progress.abs() * self.shaping_gamma.abs().max(1.0);
        let member = 2.0 * self.member_approach.abs()
            + self.member_lock.abs() * pot
            + self.member_separation.abs()
            + self.wall.abs();
        let ugv = 2.0 * self.ugv_flee.abs()
            + self.ugv_locked.abs()
            + self.ugv_detected.abs()
            + self.ugv_separation.abs()
            + self.wall.abs();
        team.max(member).max(ugv)
    }

    /// The share of the dense terms paid in an episode that starts after `episodes` of the
    /// run (`dense_anneal_episodes`): 1 while annealing is off.
    pub fn dense_scale(&self, episodes: u64) -> f64 {
        if self.dense_anneal_episodes == 0 {
            1.0
        } else {
            (1.0 - episodes as f64 / self.dense_anneal_episodes as f64).max(0.0)
        }
    }
}

impl Default for Scenario {
    fn default() -> Self {
        Scenario {
            name: "scenario-1".into(),
            episode: EpisodeConfig::default(),
            arena: ArenaConfig::default(),
            uav: UavConfig::default(),
            ugv: UgvConfig::default(),
            lock: LockConfig::default(),
            reward: RewardConfig::default(),
        }
    }
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        EpisodeConfig {
            dt: 0.1,
            steps: 1800,
        }
    }
}

impl Default for ArenaConfig {
    fn default() -> Self {
        ArenaConfig {
            width: 150.0,
            height: 150.0,
            uav_spawn: [0.0, 0.0, 150.0, 30.0],
            ugv_spawn: [20.0, 75.0, 130.0, 130.0],
        }
    }
}

impl Default for UavConfig {
    fn default() -> Self {
        UavConfig {
            count: 6,
            speed: 8.6,
            max_turn_rate: 3.0,
            separation: 32.0,
            altitude: 800.0,
            footprint_radius: 30.0,
            observe_velocity: true,
            observe_locks: false,
        }
    }
}

impl Default for UgvConfig {
    fn default() -> Self {
        UgvConfig {
            count: 2,
            max_speed: 9.2,
            min_speed: 0.0,
            max_turn_rate: 1.8,
            separation: 12.0,
            sensing_radius: 20.0,
            share_sensing: false,
            learner: UgvLearner::IlDdpg,
        }
    }
}

impl Default for LockConfig {
    fn default() -> Self {
        LockConfig {
            radius: 1.6,
            win_locks: 1,
            rearm_s: 1.0,
        }
    }
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            team_detect: 0.01,
            team_lock: 1.0,
            team_all_locked: 5.0,
            team_lock_event: 50.0,
            team_separation: 0.001,
            member_approach: 0.1,
            member_lock: 1.0,
            member_separation: 0.01,
            wall: 0.05,
            ugv_locked: 1.0,
            ugv_detected: 0.1,
            ugv_flee: 0.1,
            ugv_separation: 0.05,
            lock_potential: 0.0,
            shaping_gamma: 0.99,
            approach_free: false,
            member_lock_sole: false,
            team_worse_progress: 0.0,
            team_worse_scale: 50.0,
            dense_anneal_episodes: 0,
        }
    }
}

struct Checker {
    err: Option<ConfigError>,
}

impl Checker {
    fn range(&mut self, field: &'static str, v: f64, lo: f64, hi: f64, unit: &str) {
        if self.err.is_none() && !(v.is_finite() && v >= lo && v <= hi) {
            self.err = Some(ConfigError::OutOfRange {
                field,
                value: format!("{v}"),
                expected: format!("{lo} ≤ value ≤ {hi} {unit}").trim_end().to_string(),
            });
        }
    }
    fn positive(&mut self, field: &'static str, v: f64, hi: f64, unit: &str) {
        if self.err.is_none() && !(v.is_finite() && v > 0.0 && v <= hi) {
            self.err = Some(ConfigError::OutOfRange {
                field,
                value: format!("{v}"),
                expected: format!("0 < value ≤ {hi} {unit}").trim_end().to_string(),
            });
        }
    }
    fn count(&mut self, field: &'static str, v: u64, lo: u64, hi: u64) {
        if self.err.is_none() && !(lo..=hi).contains(&v) {
            self.err = Some(ConfigError::OutOfRange {
                field,
                value: v.to_string(),
                expected: format!("an integer {lo} ≤ value ≤ {hi}"),
            });
        }
    }
    fn rect(&mut self, field: &'static str, r: Rect, w: f64, h: f64) {
        let ok = r.iter().all(|v| v.is_finite())
            && r[0] >= 0.0
            && r[1] >= 0.0
            && r[2] <= w
            && r[3] <= h
            && r[0] < r[2]
            && r[1] < r[3];
        if self.err.is_none() && !ok {
            self.err = Some(ConfigError::OutOfRange {
                field,
                value: format!("{r:?}"),
                expected: format!(
                    "[x_min, y_min, x_max, y_max] metres inside the arena (0 ≤ x ≤ {w}, 0 ≤ y ≤ {h}) with x_min < x_max and y_min < y_max"
                ),
            });
        }
    }
}

impl Scenario {
    /// Parses a scenario from TOML text and validates it. `source_name` is used in errors.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Self, ConfigError> {
        let sc: Scenario = toml::from_str(text).map_err(|e| ConfigError::Parse {
            source_name: source_name.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        sc.validate()?;
        Ok(sc)
    }

    /// A built-in scenario (`"1"` or `"2"`), or else a path to a TOML file.
    pub fn resolve(arg: &str) -> Result<Self, ConfigError> {
        match arg {
            "1" => Self::from_toml_str(BUILTIN_SCENARIO_1, "built-in scenario 1"),
            "2" => Self::from_toml_str(BUILTIN_SCENARIO_2, "built-in scenario 2"),
            "1-paper-time" => Self::from_toml_str(
                BUILTIN_SCENARIO_1_PAPER_TIME,
                "built-in preset 1-paper-time",
            ),
            "2-paper-time" => Self::from_toml_str(
                BUILTIN_SCENARIO_2_PAPER_TIME,
                "built-in preset 2-paper-time",
            ),
            path => Self::from_file(Path::new(path)),
        }
    }

    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|err| ConfigError::Io {
            path: path.display().to_string(),
            err,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Checks every value against its allowed range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut c = Checker { err: None };
        let e = &self.episode;
        c.range("episode.dt", e.dt, 0.001, 1.0, "s");
        c.count("episode.steps", e.steps as u64, 1, 1_000_000);
        let a = &self.arena;
        c.range("arena.width", a.width, 10.0, 100_000.0, "m");
        c.range("arena.height", a.height, 10.0, 100_000.0, "m");
        c.rect("arena.uav_spawn", a.uav_spawn, a.width, a.height);
        c.rect("arena.ugv_spawn", a.ugv_spawn, a.width, a.height);
        let u = &self.uav;
        c.count("uav.count", u.count as u64, 1, 32);
        c.positive("uav.speed", u.speed, 100.0, "m/s");
        c.positive("uav.max_turn_rate", u.max_turn_rate, 20.0, "rad/s");
        c.range("uav.separation", u.separation, 0.0, 10_000.0, "m");
        c.range("uav.altitude", u.altitude, 0.0, 20_000.0, "m");
        c.positive("uav.footprint_radius", u.footprint_radius, 10_000.0, "m");
        let g = &self.ugv;
        c.count("ugv.count", g.count as u64, 1, 8);
        c.positive("ugv.max_speed", g.max_speed, 100.0, "m/s");
        c.range(
            "ugv.min_speed",
            g.min_speed,
            0.0,
            g.max_speed,
            "m/s (at most ugv.max_speed)",
        );
        c.positive("ugv.max_turn_rate", g.max_turn_rate, 20.0, "rad/s");
        c.range("ugv.separation", g.separation, 0.0, 10_000.0, "m");
        c.positive("ugv.sensing_radius", g.sensing_radius, 10_000.0, "m");
        let l = &self.lock;
        c.positive("lock.radius", l.radius, 1_000.0, "m");
        c.count("lock.win_locks", l.win_locks as u64, 1, 1_000);
        c.range("lock.rearm_s", l.rearm_s, 0.0, 10_000.0, "s");
        let r = &self.reward;
        for (field, v) in [
            ("reward.team_detect", r.team_detect),
            ("reward.team_lock", r.team_lock),
            ("reward.team_all_locked", r.team_all_locked),
            ("reward.team_lock_event", r.team_lock_event),
            ("reward.team_separation", r.team_separation),
            ("reward.member_approach", r.member_approach),
            ("reward.member_lock", r.member_lock),
            ("reward.member_separation", r.member_separation),
            ("reward.wall", r.wall),
            ("reward.ugv_locked", r.ugv_locked),
            ("reward.ugv_detected", r.ugv_detected),
            ("reward.ugv_flee", r.ugv_flee),
            ("reward.ugv_separation", r.ugv_separation),
            ("reward.lock_potential", r.lock_potential),
            ("reward.team_worse_progress", r.team_worse_progress),
        ] {
            c.range(field, v, 0.0, 10_000.0, "");
        }
        c.range("reward.shaping_gamma", r.shaping_gamma, 0.0, 1.0, "");
        c.range("reward.team_worse_scale", r.team_worse_scale, 1e-3, 1e6, "");
        match c.err {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Width of one UAV's observation vector: own state (5), per UGV (4), nearest other
    /// UAV (2). 15 for the paper's 6 vs 2, which is the paper's Actor input width; then
    /// 2 per UGV with `observe_velocity` and 1 per UGV with `observe_locks`.
    pub fn uav_obs_dim(&self) -> usize {
        self.uav_lock_obs_offset()
            + if self.uav.observe_locks {
                self.ugv.count
            } else {
                0
            }
    }

    /// Where the `observe_locks` values start in a UAV's observation.
    pub(crate) fn uav_lock_obs_offset(&self) -> usize {
        let velocity = if self.uav.observe_velocity {
            2 * self.ugv.count
        } else {
            0
        };
        5 + 4 * self.ugv.count + 2 + velocity
    }

    /// Width of one UGV's observation vector: own state (6), the two nearest sensed UAVs
    /// (3 each), every other UGV (2 each). 14 for 6 vs 2.
    pub fn ugv_obs_dim(&self) -> usize {
        6 + 3 * UGV_SENSED_SLOTS + 2 * (self.ugv.count - 1)
    }

    /// Duration of an episode, seconds.
    pub fn episode_seconds(&self) -> f64 {
        self.episode.steps as f64 * self.episode.dt
    }
}

/// How many sensed UAVs a UGV observation holds (the nearest ones).
pub const UGV_SENSED_SLOTS: usize = 2;
/// UAV action width: the commanded turn rate, as a fraction of the bound.
pub const UAV_ACT_DIM: usize = 1;
/// UGV action width: commanded turn rate and commanded speed, each in [-1, 1].
pub const UGV_ACT_DIM: usize = 2;
