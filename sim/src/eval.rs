//! Running episodes and summarising them: win rate with its Wilson interval, simultaneous
//! lock times, rewards and separation violations.

use crate::config::{Scenario, UAV_ACT_DIM, UGV_ACT_DIM};
use crate::policy::{
    EvaderParams, RandomPolicy, ScriptedEvader, ScriptedSearcher, UavPolicy, UgvPolicy,
};
use crate::world::{STREAM_UAV_POLICY, STREAM_UGV_POLICY, World};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicU64, Ordering};

/// A policy named on the command line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PolicySpec {
    Random,
    Scripted,
    /// A policy from elsewhere (a trained checkpoint), by its label.
    Loaded(Loaded),
}

/// Builds the policies of a [`PolicySpec::Loaded`]: a fresh one per episode.
pub trait PolicyFactory: Send + Sync {
    /// What reports and recordings call it (e.g. `pdrm-maddpg@runs/x v412`).
    fn label(&self) -> String;
    /// The UAV side, if the source holds one.
    fn uav(&self) -> Option<Box<dyn UavPolicy>>;
    /// The UGV side, if the source holds one.
    fn ugv(&self) -> Option<Box<dyn UgvPolicy>>;
}

/// A shared [`PolicyFactory`], compared by label.
#[derive(Clone)]
pub struct Loaded(pub std::sync::Arc<dyn PolicyFactory>);

impl std::fmt::Debug for Loaded {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Loaded({})", self.0.label())
    }
}
impl PartialEq for Loaded {
    fn eq(&self, other: &Self) -> bool {
        self.0.label() == other.0.label()
    }
}
impl Eq for Loaded {}

impl std::str::FromStr for PolicySpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "random" => Ok(PolicySpec::Random),
            "scripted" => Ok(PolicySpec::Scripted),
            other => Err(format!(
                "unknown policy `{other}`: expected `random`, `scripted`, a checkpoint file or a `usg train` output folder"
            )),
        }
    }
}

impl std::fmt::Display for PolicySpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PolicySpec::Random => f.write_str("random"),
            PolicySpec::Scripted => f.write_str("scripted"),
            PolicySpec::Loaded(l) => f.write_str(&l.0.label()),
        }
    }
}

impl PolicySpec {
    pub fn uav_policy(&self, seed: u64) -> Box<dyn UavPolicy> {
        match self {
            PolicySpec::Random => Box::new(RandomPolicy::new(seed, STREAM_UAV_POLICY)),
            PolicySpec::Scripted => Box::new(ScriptedSearcher::default()),
            // The command line checks that a loaded source has the side it is used for.
            PolicySpec::Loaded(l) => l.0.uav().expect("a loaded UAV policy"),
        }
    }
    pub fn ugv_policy(&self, seed: u64) -> Box<dyn UgvPolicy> {
        match self {
            PolicySpec::Random => Box::new(RandomPolicy::new(seed, STREAM_UGV_POLICY)),
            PolicySpec::Scripted => Box::new(ScriptedEvader::new(
                seed,
                STREAM_UGV_POLICY,
                EvaderParams::default(),
            )),
            PolicySpec::Loaded(l) => l.0.ugv().expect("a loaded UGV policy"),
        }
    }
}

/// What one episode came to.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpisodeOutcome {
    pub seed: u64,
    pub win: bool,
    /// Start times of every simultaneous lock event, seconds.
    pub lock_times: Vec<f64>,
    pub team_reward: f64,
    /// The team and member rewards by term.
    pub terms: crate::world::RewardTerms,
    pub uav_separation_pair_steps: u64,
    pub ugv_separation_pair_steps: u64,
    /// Steps played, and those with some UGVs locked but not all (exactly one of two).
    pub steps: u64,
    pub partial_lock_steps: u64,
    /// UAV action values played, and those with |a| > [`crate::world::SATURATED`].
    pub uav_actions: u64,
    pub uav_saturated_actions: u64,
}

/// Plays one full episode of `scenario` on `seed`. `observe` sees the world before every
/// step with the actions about to be applied, and once more at the end with `None`.
pub fn run_episode_with(
    scenario: &Scenario,
    seed: u64,
    uav: &mut dyn UavPolicy,
    ugv: &mut dyn UgvPolicy,
    mut observe: impl FnMut(&World, Option<(&[f32], &[f32])>),
) -> EpisodeOutcome {
    let mut world = World::new(scenario, seed);
    uav.reset(&world);
    ugv.reset(&world);
    let mut ua = vec![0.0f32; scenario.uav.count * UAV_ACT_DIM];
    let mut ga = vec![0.0f32; scenario.ugv.count * UGV_ACT_DIM];
    while !world.done() {
        uav.act(&world, world.uav_obs(), &mut ua);
        ugv.act(&world, world.ugv_obs(), &mut ga);
        observe(&world, Some((&ua, &ga)));
        world.step(&ua, &ga);
    }
    observe(&world, None);
    EpisodeOutcome::of(&world)
}

impl EpisodeOutcome {
    /// The fraction of this episode's steps with some UGVs locked but not all.
    pub fn one_lock_fraction(&self) -> f64 {
        self.partial_lock_steps as f64 / self.steps.max(1) as f64
    }

    /// The fraction of this episode's UAV action values that were saturated.
    pub fn saturation(&self) -> f64 {
        self.uav_saturated_actions as f64 / self.uav_actions.max(1) as f64
    }

    /// What a finished episode of `world` came to.
    pub fn of(world: &World) -> EpisodeOutcome {
        let c = world.counters();
        EpisodeOutcome {
            seed: world.seed(),
            win: world.uav_win(),
            lock_times: world.lock_events().to_vec(),
            team_reward: c.team_reward,
            terms: c.terms,
            uav_separation_pair_steps: c.uav_separation_pair_steps,
            ugv_separation_pair_steps: c.ugv_separation_pair_steps,
            steps: c.steps,
            partial_lock_steps: c.partial_lock_steps,
            uav_actions: c.uav_actions,
            uav_saturated_actions: c.uav_saturated_actions,
        }
    }
}

pub fn run_episode(
    scenario: &Scenario,
    seed: u64,
    uav: &PolicySpec,
    ugv: &PolicySpec,
) -> EpisodeOutcome {
    let mut u = uav.uav_policy(seed);
    let mut g = ugv.ugv_policy(seed);
    run_episode_with(scenario, seed, u.as_mut(), g.as_mut(), |_, _| {})
}

/// Runs episodes on seeds `seed0, seed0 + 1, …` on all cores. `progress` is called with
/// the number of finished episodes after each one (from any thread).
pub fn evaluate(
    scenario: &Scenario,
    uav: &PolicySpec,
    ugv: &PolicySpec,
    episodes: u64,
    seed0: u64,
    progress: &(dyn Fn(u64) + Sync),
) -> Vec<EpisodeOutcome> {
    let done = AtomicU64::new(0);
    (0..episodes)
        .into_par_iter()
        .map(|k| {
            let out = run_episode(scenario, seed0.wrapping_add(k), uav, ugv);
            progress(done.fetch_add(1, Ordering::Relaxed) + 1);
            out
        })
        .collect()
}

/// The 95% Wilson score interval of `wins` successes in `n` trials.
pub fn wilson_interval(wins: u64, n: u64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let n_f = n as f64;
    let p = wins as f64 / n_f;
    let z2 = z * z;
    let denom = 1.0 + z2 / n_f;
    let centre = (p + z2 / (2.0 * n_f)) / denom;
    let half = z / denom * (p * (1.0 - p) / n_f + z2 / (4.0 * n_f * n_f)).sqrt();
    // The interval holds p (at 0 or n wins an end is p itself, where rounding would leave
    // it a few ulps off).
    ((centre - half).clamp(0.0, p), (centre + half).clamp(p, 1.0))
}

/// The time to an event (the k-th simultaneous lock) over every episode, with the
/// episodes that never reach it right-censored at their end (Kaplan–Meier).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LockSurvival {
    /// The fraction of episodes that reach it.
    pub reached: f64,
    /// The restricted mean time to it up to the episode's length, seconds: the area under
    /// the Kaplan–Meier survival curve from 0 to the horizon. With every episode played to
    /// the horizon, the mean of min(time, horizon), an episode that never reaches it
    /// counting the whole episode.
    pub restricted_mean: f64,
    /// The Kaplan–Meier median time to it, seconds; None where the curve never falls to
    /// one half (fewer than half the episodes reach it).
    pub median: Option<f64>,
}

impl LockSurvival {
    /// The 1st, 2nd and 3rd lock's, from each episode's lock start times and its length
    /// (seconds: where an episode that never reaches a lock is censored).
    pub fn per_lock<'a>(
        episodes: impl Iterator<Item = (&'a [f64], f64)> + Clone,
        horizon: f64,
    ) -> [LockSurvival; 3] {
        std::array::from_fn(|k| {
            let obs: Vec<(f64, bool)> = episodes
                .clone()
                .map(|(locks, end)| locks.get(k).map_or((end, false), |&t| (t, true)))
                .collect();
            LockSurvival::of(&obs, horizon)
        })
    }

    /// From `(time, reached)` per episode (`reached` false: censored at `time`) and the
    /// horizon of the restricted mean, seconds.
    pub fn of(obs: &[(f64, bool)], horizon: f64) -> LockSurvival {
        let n = obs.len();
        let reached = obs.iter().filter(|o| o.1).count();
        let mut sorted: Vec<(f64, bool)> = obs.to_vec();
        // Events before censorings at the same time (the usual convention).
        sorted.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)));
        let (mut s, mut at_risk) = (1.0f64, n as f64);
        let (mut area, mut last) = (0.0f64, 0.0f64);
        let mut median = None;
        let mut i = 0;
        while i < sorted.len() {
            let t = sorted[i].0;
            let (mut d, mut c) = (0.0, 0.0);
            while i < sorted.len() && sorted[i].0 == t {
                if sorted[i].1 {
                    d += 1.0
                } else {
                    c += 1.0
                }
                i += 1;
            }
            if d > 0.0 && at_risk > 0.0 {
                let tc = t.clamp(0.0, horizon);
                area += s * (tc - last);
                last = tc;
                s *= 1.0 - d / at_risk;
                if median.is_none() && s <= 0.5 {
                    median = Some(t);
                }
            }
            at_risk -= d + c;
        }
        area += s * (horizon - last).max(0.0);
        LockSurvival {
            reached: if n == 0 {
                0.0
            } else {
                reached as f64 / n as f64
            },
            restricted_mean: area,
            median,
        }
    }
}

/// The summary `usg eval` prints; `--json` prints exactly this object.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    pub scenario: String,
    pub uav_policy: String,
    pub ugv_policy: String,
    pub seed0: u64,
    pub episodes: u64,
    pub wins: u64,
    pub win_rate: f64,
    /// 95% Wilson interval of the win rate, [lo, hi].
    pub win_ci: [f64; 2],
    /// Mean start time of the 1st, 2nd and 3rd simultaneous lock over the episodes that
    /// reach it, seconds; null where no episode does.
    pub lock_times: [Option<f64>; 3],
    /// How many episodes reach the 1st, 2nd and 3rd simultaneous lock.
    pub lock_counts: [u64; 3],
    /// The time to the 1st, 2nd and 3rd simultaneous lock over *every* episode, an
    /// episode that never reaches it censored at its end: comparable between policies
    /// whose episodes reach the locks in different numbers, where `lock_times` is not.
    /// None in summaries written before it was measured.
    #[serde(default)]
    pub lock_survival: Option<[LockSurvival; 3]>,
    /// Mean over episodes of the summed team reward.
    pub mean_team_reward: f64,
    /// Mean over episodes of each reward term (team terms, which add up to the team
    /// reward, then member terms as the mean over UAVs).
    pub mean_reward_terms: std::collections::BTreeMap<String, f64>,
    /// Mean over episodes of the UAV pair-steps closer than the separation.
    pub mean_uav_separation_violations: f64,
    /// The same for the UGVs.
    pub mean_ugv_separation_violations: f64,
    /// Mean over episodes of the fraction of steps with exactly one UGV locked (some but
    /// not all, with more than two): the one-lock trap's signature, a group that holds one
    /// UGV for long stretches and never both.
    pub one_lock_fraction: f64,
    /// Mean over episodes of the fraction of UAV action values with |a| > 0.99: an actor
    /// whose tanh saturates (Bjorck et al., ICLR 2022, trace DDPG's bad seeds to it).
    /// None in summaries written before it was measured.
    #[serde(default)]
    pub uav_saturation: Option<f64>,
}

impl EvalSummary {
    pub fn from_outcomes(
        scenario: &Scenario,
        uav: &PolicySpec,
        ugv: &PolicySpec,
        seed0: u64,
        outcomes: &[EpisodeOutcome],
    ) -> Self {
        let n = outcomes.len() as u64;
        let wins = outcomes.iter().filter(|o| o.win).count() as u64;
        let nf = (n.max(1)) as f64;
        let mut lock_times = [None; 3];
        let mut lock_counts = [0u64; 3];
        for k in 0..3 {
            let reached: Vec<f64> = outcomes
                .iter()
                .filter_map(|o| o.lock_times.get(k).copied())
                .collect();
            lock_counts[k] = reached.len() as u64;
            if !reached.is_empty() {
                lock_times[k] = Some(reached.iter().sum::<f64>() / reached.len() as f64);
            }
        }
        let (lo, hi) = wilson_interval(wins, n);
        EvalSummary {
            scenario: scenario.name.clone(),
            uav_policy: uav.to_string(),
            ugv_policy: ugv.to_string(),
            seed0,
            episodes: n,
            wins,
            win_rate: if n == 0 { 0.0 } else { wins as f64 / n as f64 },
            win_ci: [lo, hi],
            lock_times,
            lock_counts,
            lock_survival: Some(LockSurvival::per_lock(
                outcomes
                    .iter()
                    .map(|o| (&o.lock_times[..], o.steps as f64 * scenario.episode.dt)),
                scenario.episode_seconds(),
            )),
            mean_team_reward: outcomes.iter().map(|o| o.team_reward).sum::<f64>() / nf,
            mean_reward_terms: {
                let mut m = std::collections::BTreeMap::new();
                for o in outcomes {
                    for (k, v) in o.terms.named() {
                        *m.entry(k.to_string()).or_insert(0.0) += v / nf;
                    }
                }
                m
            },
            mean_uav_separation_violations: outcomes
                .iter()
                .map(|o| o.uav_separation_pair_steps as f64)
                .sum::<f64>()
                / nf,
            mean_ugv_separation_violations: outcomes
                .iter()
                .map(|o| o.ugv_separation_pair_steps as f64)
                .sum::<f64>()
                / nf,
            one_lock_fraction: outcomes
                .iter()
                .map(EpisodeOutcome::one_lock_fraction)
                .sum::<f64>()
                / nf,
            uav_saturation: Some(outcomes.iter().map(EpisodeOutcome::saturation).sum::<f64>() / nf),
        }
    }
}
