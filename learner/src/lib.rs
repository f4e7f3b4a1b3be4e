//! The learner: subscribes to transition batches, keeps each team's replay pool (REBP),
//! trains the UAV group (MADDPG or PDRM-MADDPG) and the UGV pair (IL-DDPG or MADDPG, as
//! the scenario says), publishes versioned weights, writes TensorBoard event files and
//! metrics, and checkpoints.
//!
//! * [`maddpg`] — the algorithm, one team at a time (read it like the paper's box);
//! * [`replay`] — the replay pool;
//! * [`service`] — the process around them: the loop, the rate limiter, publication,
//!   checkpoints; its parts [`inlet`] (the bus callbacks and queue), [`episode_log`],
//!   [`pool`] (the UGVs' opponent pool) and [`validate`];
//! * [`checkpoint`] — the checkpoint file;
//! * [`tensorboard`] — event files;
//! * [`validate`] — evaluation during training on validation seeds, and the critic's Q
//!   against Monte-Carlo returns.
//!
//! The volition share buffer pool (VSBP) of ACS-ACL arrives with that method.

pub mod checkpoint;
pub mod ci;
pub mod episode_log;
pub mod failures;
pub mod inlet;
pub mod lockstep;
pub mod maddpg;
pub mod pace;
pub mod pool;
pub mod replay;
pub mod service;
pub mod tensorboard;
pub mod validate;

use maddpg::{CriticInput, CriticReward, Hyper, TeamSpec};
use serde::{Deserialize, Serialize};
use usg_bus_schema::Team;
use usg_sim::config::UgvLearner;
use usg_sim::{Scenario, UAV_ACT_DIM, UGV_ACT_DIM};

/// The UAV group's algorithm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum UavAlgo {
    /// MADDPG: a centralised critic per UAV on its whole reward.
    Maddpg,
    /// PDRM-MADDPG: a PB-Critic per UAV on the team reward and a PD-Critic per UAV on its
    /// member reward; actor gradient α1·∇PB + α2·∇PD.
    PdrmMaddpg,
    /// PDRM-MADDPG with the Continuous Interaction mechanism ([`ci`]): the actors ask a
    /// commander as the interaction strategy μ_CI says, and the learner fits μ_CI to R_CI.
    PdrmMaddpgCi,
    /// ACS-ACL: PDRM-MADDPG with CI and the ALE policy, whose agents take turns on a
    /// channel the commander's intentions seed ([`usg_policy::ale`]), and the volition
    /// share buffer pool.
    AcsAcl,
    /// ACS-ACL with CI frozen (the paper's FRE-CI): no commander, the ALE policy with the
    /// inter-member channel in name only (no member reads or writes it), the volition pool
    /// refilled from the replay pool.
    FreCi,
    /// ACS-ACL with ALE frozen (the paper's FRE-ALE): CI and the volition pool, the
    /// members' turns on the channel the intentions seed (read and written as in
    /// ACS-ACL), and the paper's plain actor in place of the learning-evolution heads.
    FreAle,
}

/// The width G of the ALE channel, values in [−1, 1]: one slot per UAV for the order a
/// commander's intention seeds (six in both scenarios), and two more the UAVs have to
/// themselves. See docs/acs-acl.md ("ALE").
pub const ALE_CHANNEL: usize = 8;
/// The width E of the ALE expectation state s^e.
pub const ALE_EXPECT: usize = 32;

impl UavAlgo {
    pub const ALL: [UavAlgo; 6] = [
        UavAlgo::Maddpg,
        UavAlgo::PdrmMaddpg,
        UavAlgo::PdrmMaddpgCi,
        UavAlgo::AcsAcl,
        UavAlgo::FreCi,
        UavAlgo::FreAle,
    ];

    pub fn name(self) -> &'static str {
        match self {
            UavAlgo::Maddpg => "maddpg",
            UavAlgo::PdrmMaddpg => "pdrm-maddpg",
            UavAlgo::PdrmMaddpgCi => "pdrm-maddpg-ci",
            UavAlgo::AcsAcl => "acs-acl",
            UavAlgo::FreCi => "fre-ci",
            UavAlgo::FreAle => "fre-ale",
        }
    }

    /// Whether the algorithm runs the Continuous Interaction mechanism (a commander, μ_CI).
    pub fn ci(self) -> bool {
        matches!(
            self,
            UavAlgo::PdrmMaddpgCi | UavAlgo::AcsAcl | UavAlgo::FreAle
        )
    }

    /// Whether the UAVs act with the ALE policy (in one of its modes: the ablations'
    /// are [`uav_ale_shape`]'s).
    pub fn ale(self) -> bool {
        matches!(self, UavAlgo::AcsAcl | UavAlgo::FreCi | UavAlgo::FreAle)
    }

    /// The width of the channel the UAVs' policy reads (0: none).
    pub fn channel(self) -> usize {
        match self {
            UavAlgo::AcsAcl | UavAlgo::FreCi | UavAlgo::FreAle => ALE_CHANNEL,
            _ => 0,
        }
    }

    /// Whether the learner keeps a volition share buffer pool.
    pub fn vsbp(self) -> bool {
        self.channel() > 0
    }
}

/// The UAVs' ALE policy for `algo` on `sc`, if it has one. M_env reads the UAV itself (its
/// position, heading, lock flag) and its nearest neighbour; M_pol what the group holds of
/// each UGV (bearing, distance, age, velocity). FRE-CI's channel is in name only
/// (`icc = false`); FRE-ALE's members take their turns on it and the paper's plain actor
/// acts after them (`heads = Plain`).
pub fn uav_ale_shape(algo: UavAlgo, sc: &Scenario) -> Option<usg_policy::ale::AleShape> {
    if !algo.ale() {
        return None;
    }
    let ng = sc.ugv.count;
    let obs = sc.uav_obs_dim();
    let ugv_end = 5 + 4 * ng;
    let env_cols: Vec<usize> = (0..5).chain(ugv_end..ugv_end + 2).collect();
    let pol_cols: Vec<usize> = (5..ugv_end).chain(ugv_end + 2..obs).collect();
    Some(usg_policy::ale::AleShape {
        n: sc.uav.count,
        obs,
        act: UAV_ACT_DIM,
        channel: algo.channel(),
        expect: ALE_EXPECT,
        env_cols,
        pol_cols,
        icc: algo != UavAlgo::FreCi,
        heads: if algo == UavAlgo::FreAle {
            usg_policy::ale::AleHeads::Plain
        } else {
            usg_policy::ale::AleHeads::Evolution
        },
    })
}

impl std::str::FromStr for UavAlgo {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        UavAlgo::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| {
                format!(
                    "unknown algorithm `{s}`: expected one of {}",
                    UavAlgo::ALL.map(|a| format!("`{}`", a.name())).join(", ")
                )
            })
    }
}

impl std::fmt::Display for UavAlgo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The UAV team's learner spec for an algorithm and scenario.
pub fn uav_spec(algo: UavAlgo, sc: &Scenario) -> TeamSpec {
    TeamSpec {
        algo: algo.name().into(),
        n: sc.uav.count,
        // A channel travels with the observation it was read with.
        obs_dim: sc.uav_obs_dim() + algo.channel(),
        act_dim: UAV_ACT_DIM,
        critic_input: CriticInput::Joint,
        critic_reward: match algo {
            UavAlgo::Maddpg => CriticReward::TeamPlusOwn,
            _ => CriticReward::Team,
        },
        pd_critic: algo != UavAlgo::Maddpg,
    }
}

/// One agent's observation width in the team's policy, without the channel that the
/// replay stores after it (ALE and its ablations).
pub fn policy_obs_dim(spec: &TeamSpec) -> usize {
    let channel = spec.algo.parse::<UavAlgo>().map_or(0, |a| a.channel());
    spec.obs_dim.saturating_sub(channel)
}

/// The UGV team's learner spec: IL-DDPG or MADDPG as the scenario's `ugv.learner` says.
pub fn ugv_spec(sc: &Scenario) -> TeamSpec {
    let (algo, input) = match sc.ugv.learner {
        UgvLearner::IlDdpg => ("il-ddpg", CriticInput::Local),
        UgvLearner::Maddpg => ("maddpg", CriticInput::Joint),
    };
    TeamSpec {
        algo: algo.into(),
        n: sc.ugv.count,
        obs_dim: sc.ugv_obs_dim(),
        act_dim: UGV_ACT_DIM,
        critic_input: input,
        critic_reward: CriticReward::Own,
        pd_critic: false,
    }
}

/// The learner's settings (`usg learner --config FILE`, TOML; every field optional).
///
/// A file may name a `preset` first: `"default"` (what learned best here, see
/// docs/results.md) or `"paper"` (Table 1 as it stands); the fields it sets override the
/// preset's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// The preset the other fields started from: `default` or `paper`.
    pub preset: String,
    /// Minibatch size. Default 128 (Table 1).
    pub batch: usize,
    /// Replay pool capacity per team, steps. Default 1,000,000 (every step of a 500-episode
    /// run; about 0.8 GB for the UAVs); Table 1: 36,000, which holds 20 episodes and let
    /// every run here forget what worked.
    pub replay_capacity: usize,
    /// Write each team's replay pool to `OUT/replay-uav.bin` / `replay-ugv.bin` on exit,
    /// and read them back on resume, so that a stopped and resumed run goes on from the
    /// data it had (without them a resumed run refills from one episode: resumed for
    /// 32,000 updates, one run held a mean validation win rate of 41% with its pools, 9%
    /// without). Default true; about 1 KB per UAV step held (0.7 GB after 400 episodes).
    /// A process killed without its final checkpoint resumes from the file of its last
    /// clean exit, if any.
    pub save_replay: bool,
    /// With `--init-from DIR`, start from the replay pools DIR's run left on its last clean
    /// exit (`DIR/replay-*.bin`, where there are any) as well as its networks. Default true:
    /// trained networks meeting an empty pool fit their critics to a few thousand fresh steps
    /// of one policy, and two 200-episode continuations of a 56.5% run fell to 10.1% and
    /// 28.7% that way (docs/results.md). False starts the pools empty.
    pub init_replay: bool,
    /// Steps in a team's pool before its first update. Default 2,048. Lower starts sooner
    /// on fewer, more correlated samples.
    pub warmup_steps: usize,
    /// Gradient updates per inserted step, per team: the rate limiter's target. Default
    /// 1/8 (each step is sampled 16 times on average at batch 128); the paper preset keeps
    /// 1/32 (the paper does not say). Held whatever the number of actors: when actors
    /// outpace the learner they are throttled, and what still overflows the queue is
    /// dropped and counted. More updates per step learn more per episode and cost wall
    /// time: at 1/8 the learner, not the actors, sets the pace.
    pub updates_per_step: f64,
    /// The UGV learner's own rate, gradient updates per inserted UGV step, where it should
    /// differ from `updates_per_step` (left out: the same). A UGV team slower than its
    /// searchers keeps the target they chase from moving as fast as they learn, and frees
    /// the core the UGV update takes. `pool_every` still counts UGV updates, so a slower
    /// rate also spaces the snapshots out. Default: left out.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ugv_updates_per_step: Option<f64>,
    /// Publish weights every this many UAV updates. Default 20.
    pub publish_every: u64,
    /// Checkpoint every this many UAV updates (and always on exit). Default 2,000.
    pub checkpoint_every: u64,
    /// Also keep a copy of the checkpoint as `OUT/snapshots/ckpt-UPDATES.usgc` every this
    /// many UAV updates, for evaluating a run's progress afterwards (0: none). Default 0.
    pub snapshot_every: u64,
    /// Write training metrics every this many UAV updates. Default 20.
    pub metrics_every: u64,
    /// Transition batches the subscriber queue holds before it drops. Default 64.
    pub queue_batches: usize,
    /// Evaluate the current actors every this many UAV updates on validation seeds, against
    /// the scripted evader and against the current UGVs (0: never). Results go to
    /// TensorBoard (`eval/*`) and `OUT/validation.csv`; the checkpoint with the best win rate
    /// against the scripted evader is kept as `OUT/best.usgc`. Default 10,000: a
    /// validation plays 2 × `eval_episodes` episodes, at 1/8 updates per step about 9× the
    /// env steps training collects in 5,000 updates, and at 5,000 it took 20% of a long
    /// run's CPU (perf, two cores); smaller picks `best.usgc` more finely and costs
    /// training throughput.
    pub eval_every: u64,
    /// Episodes per opponent in each evaluation. Default 100 (a 95% interval of about ±9
    /// points at a 50% win rate). Runs on its own thread.
    pub eval_episodes: u64,
    /// First validation seed. Default 500,000 (training seeds start at 10⁹, the test seeds
    /// of docs/results.md are 0–999).
    pub eval_seed: u64,
    /// Freeze a snapshot of the UGVs into the opponent pool every this many UGV updates
    /// (0: no pool). Actors draw from it with `--past-ugvs`. Default 5,000.
    pub pool_every: u64,
    /// Snapshots the pool keeps, the oldest leaving first (each pool). Default 20.
    pub pool_size: usize,
    /// Freeze a snapshot of the UAVs into the UGVs' opponent pool every this many UAV
    /// updates (0: no pool). Actors draw from it with `--past-uavs`: the frozen UAVs play
    /// the current UGVs, and only the UGVs' transitions of such an episode are trained on.
    /// Without it the UGVs only ever meet the current UAVs and may learn to counter exactly
    /// them. Default 0.
    pub uav_pool_every: u64,
    /// Freeze the UAVs: they are never updated, their transitions are counted and not
    /// trained on, and the schedule that follows UAV updates (validation, checkpoints,
    /// snapshots, diagnostics, weights in a free run) follows the UGVs' updates instead.
    /// With `--init-from RUN` and fixed, noiseless UAVs (`usg train --uav-noise 0`) the
    /// UGVs learn a best response to RUN's UAVs: what `usg exploit` runs. Default false.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub freeze_uavs: bool,
    /// Hyper-parameters of the UAV learner.
    pub uav: Hyper,
    /// Hyper-parameters of the UGV learner.
    pub ugv: Hyper,
    /// The Continuous Interaction mechanism (`pdrm-maddpg-ci` only): R_CI's coefficients
    /// (Table 1) and μ_CI's training.
    pub ci: ci::CiConfig,
    /// The volition share buffer pool (`acs-acl`, `fre-ci`, `fre-ale`).
    pub vsbp: VsbpConfig,
}

/// The volition share buffer pool (VSBP, `[vsbp]` in a learner config): the UAV steps
/// taken under a commander's intention, kept beside the replay pool, from which a share of
/// every UAV minibatch is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VsbpConfig {
    /// Capacity, steps. Default 60,000 (the paper, section 4.4); each step is also in the
    /// replay pool.
    pub capacity: usize,
    /// The share of each UAV minibatch drawn from the VSBP once it holds a minibatch's
    /// worth, in [0, 1]; the rest comes from the replay pool. Default 0.25: the commanded
    /// steps are a few percent of a run's, and drawn at their share of the replay pool
    /// they would barely count; drawn at a half, a quarter of the data (the newest) would
    /// set half the gradient. 0 keeps the pool but learns as PDRM-MADDPG does.
    pub share: f64,
    /// FRE-CI (no commander): every this many UAV updates, `refill` uniform draws of the
    /// replay pool are copied into the VSBP, the paper's "periodic sampling". Default 500.
    pub refill_every: u64,
    /// Steps copied per refill. Default 500 (at 1/8 updates per step, a 1:8 subsample of
    /// what came in meanwhile).
    pub refill: usize,
}

impl Default for VsbpConfig {
    fn default() -> Self {
        VsbpConfig {
            capacity: 60_000,
            share: 0.25,
            refill_every: 500,
            refill: 500,
        }
    }
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            preset: "default".into(),
            batch: 128,
            replay_capacity: 1_000_000,
            save_replay: true,
            init_replay: true,
            warmup_steps: 2_048,
            updates_per_step: 1.0 / 8.0,
            ugv_updates_per_step: None,
            publish_every: 20,
            checkpoint_every: 2_000,
            snapshot_every: 0,
            metrics_every: 20,
            queue_batches: 64,
            eval_every: 10_000,
            eval_episodes: 100,
            eval_seed: 500_000,
            pool_every: 5_000,
            pool_size: 20,
            uav_pool_every: 0,
            freeze_uavs: false,
            uav: Hyper::default(),
            ugv: Hyper::default(),
            ci: ci::CiConfig::default(),
            vsbp: VsbpConfig::default(),
        }
    }
}

/// The presets a config file can start from.
pub const PRESETS: &[&str] = &["default", "paper"];

impl LearnerConfig {
    /// Table 1 of the paper: batch 128, replay 36,000, γ 0.98, τ 0.01, actor lr 1e-3, critic
    /// lr 1e-4, α1 = α2 = 1, no clipping; one update per 32 steps (the paper gives no rate).
    pub fn paper() -> LearnerConfig {
        LearnerConfig {
            preset: "paper".into(),
            replay_capacity: 36_000,
            updates_per_step: 1.0 / 32.0,
            uav: Hyper::paper(),
            ugv: Hyper::paper(),
            ..LearnerConfig::default()
        }
    }

    /// A preset by name.
    pub fn preset(name: &str) -> Result<LearnerConfig, String> {
        match name {
            "default" => Ok(LearnerConfig::default()),
            "paper" => Ok(LearnerConfig::paper()),
            other => Err(format!(
                "`preset` = \"{other}\" is not a preset: expected one of {}",
                PRESETS.join(", ")
            )),
        }
    }

    /// Reads a TOML file; fields left out take their preset's values.
    pub fn from_file(path: &std::path::Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("reading learner config {}: {e}", path.display()))?;
        Self::from_toml(&text).map_err(|e| format!("learner config {}: {e}", path.display()))
    }

    /// Parses TOML text: the `preset` (default `"default"`), then the fields given over it.
    pub fn from_toml(text: &str) -> Result<Self, String> {
        let given: toml::Table = toml::from_str(text).map_err(|e| e.to_string())?;
        let name = match given.get("preset") {
            None => "default",
            Some(toml::Value::String(s)) => s.as_str(),
            Some(v) => return Err(format!("`preset` = {v} is not a string")),
        };
        let base = Self::preset(name)?;
        let mut merged = match toml::Value::try_from(&base).map_err(|e| e.to_string())? {
            toml::Value::Table(t) => t,
            other => return Err(format!("the preset serialised to {other}, not a table")),
        };
        merge(&mut merged, given);
        let c: LearnerConfig = toml::Value::Table(merged)
            .try_into()
            .map_err(|e: toml::de::Error| e.to_string())?;
        c.validate()?;
        Ok(c)
    }

    /// Gradient updates per inserted step for `team`'s learner.
    pub fn updates_per_step_of(&self, team: Team) -> f64 {
        match team {
            Team::Uav => self.updates_per_step,
            Team::Ugv => self.ugv_updates_per_step.unwrap_or(self.updates_per_step),
        }
    }

    /// Checks every field against its range; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        let range = |name: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(format!("`{name}` = {v} is outside [{lo}, {hi}]"))
            }
        };
        range("batch", self.batch as f64, 1.0, 4096.0)?;
        range(
            "replay_capacity",
            self.replay_capacity as f64,
            self.batch as f64,
            1e8,
        )?;
        range(
            "warmup_steps",
            self.warmup_steps as f64,
            1.0,
            self.replay_capacity as f64,
        )?;
        range("updates_per_step", self.updates_per_step, 1e-6, 64.0)?;
        if let Some(r) = self.ugv_updates_per_step {
            range("ugv_updates_per_step", r, 1e-6, 64.0)?;
        }
        range("publish_every", self.publish_every as f64, 1.0, 1e9)?;
        range("checkpoint_every", self.checkpoint_every as f64, 1.0, 1e12)?;
        range("metrics_every", self.metrics_every as f64, 1.0, 1e9)?;
        range("queue_batches", self.queue_batches as f64, 1.0, 65_536.0)?;
        range("eval_every", self.eval_every as f64, 0.0, 1e12)?;
        range("eval_episodes", self.eval_episodes as f64, 1.0, 1e6)?;
        range("pool_every", self.pool_every as f64, 0.0, 1e12)?;
        range("pool_size", self.pool_size as f64, 1.0, 10_000.0)?;
        range("uav_pool_every", self.uav_pool_every as f64, 0.0, 1e12)?;
        Self::preset(&self.preset)?;
        self.ci.validate()?;
        range("vsbp.capacity", self.vsbp.capacity as f64, 1.0, 1e8)?;
        range("vsbp.share", self.vsbp.share, 0.0, 1.0)?;
        range(
            "vsbp.refill_every",
            self.vsbp.refill_every as f64,
            1.0,
            1e12,
        )?;
        range(
            "vsbp.refill",
            self.vsbp.refill as f64,
            0.0,
            self.vsbp.capacity as f64,
        )?;
        for (team, h) in [("uav", &self.uav), ("ugv", &self.ugv)] {
            range(&format!("{team}.gamma"), h.gamma as f64, 0.0, 1.0)?;
            range(&format!("{team}.tau"), h.tau as f64, 0.0, 1.0)?;
            range(&format!("{team}.actor_lr"), h.actor_lr as f64, 0.0, 1.0)?;
            range(&format!("{team}.critic_lr"), h.critic_lr as f64, 0.0, 1.0)?;
            range(&format!("{team}.alpha1"), h.alpha1 as f64, 0.0, 10.0)?;
            range(&format!("{team}.alpha2"), h.alpha2 as f64, 0.0, 10.0)?;
            range(
                &format!("{team}.max_grad_norm"),
                h.max_grad_norm as f64,
                0.0,
                1e6,
            )?;
            range(
                &format!("{team}.target_noise"),
                h.target_noise as f64,
                0.0,
                2.0,
            )?;
            range(
                &format!("{team}.target_noise_clip"),
                h.target_noise_clip as f64,
                0.0,
                2.0,
            )?;
            range(
                &format!("{team}.policy_delay"),
                h.policy_delay as f64,
                1.0,
                1000.0,
            )?;
            range(&format!("{team}.action_l2"), h.action_l2 as f64, 0.0, 100.0)?;
            range(
                &format!("{team}.actor_average"),
                h.actor_average as f64,
                0.0,
                1.0,
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod algo_tests {
    use super::UavAlgo;

    /// The actors take their asking rule from the bus schema's list: it must name exactly
    /// the algorithms that run CI.
    #[test]
    fn the_bus_names_the_ci_algorithms_the_learner_runs() {
        let ci: Vec<&str> = UavAlgo::ALL
            .iter()
            .filter(|a| a.ci())
            .map(|a| a.name())
            .collect();
        assert_eq!(ci, usg_bus_schema::CI_ALGOS.to_vec());
    }
}

/// `dst` with every key of `src` written over it, tables merged key by key.
fn merge(dst: &mut toml::Table, src: toml::Table) {
    for (k, v) in src {
        match (dst.get_mut(&k), v) {
            (Some(toml::Value::Table(d)), toml::Value::Table(s)) => merge(d, s),
            (_, v) => {
                dst.insert(k, v);
            }
        }
    }
}
