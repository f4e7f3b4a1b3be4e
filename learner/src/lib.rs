//! The learner: subscribes to transition batches, keeps each team's replay pool (REBP),
//! trains the UAV group (MADDPG or PDRM-MADDPG) and the UGV pair (IL-DDPG or MADDPG, as
//! the scenario says), publishes versioned weights, writes TensorBoard event files and
//! metrics, and checkpoints.
//!
//! * [`maddpg`] — the algorithm, one team at a time (read it like the paper's box);
//! * [`replay`] — the replay pool;
//! * [`service`] — the process around them: bus, rate limiter, publication, checkpoints;
//! * [`checkpoint`] — the checkpoint file;
//! * [`tensorboard`] — event files.
//!
//! The volition share buffer pool (VSBP) of ACS-ACL arrives with that method.

pub mod checkpoint;
pub mod maddpg;
pub mod replay;
pub mod service;
pub mod tensorboard;

use maddpg::{CriticInput, CriticReward, Hyper, TeamSpec};
use serde::{Deserialize, Serialize};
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
}

impl UavAlgo {
    pub fn name(self) -> &'static str {
        match self {
            UavAlgo::Maddpg => "maddpg",
            UavAlgo::PdrmMaddpg => "pdrm-maddpg",
        }
    }
}

impl std::str::FromStr for UavAlgo {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "maddpg" => Ok(UavAlgo::Maddpg),
            "pdrm-maddpg" => Ok(UavAlgo::PdrmMaddpg),
            "acs-acl" => Err("`acs-acl` is not built yet; use `maddpg` or `pdrm-maddpg`".into()),
            other => Err(format!(
                "unknown algorithm `{other}`: expected `maddpg` or `pdrm-maddpg`"
            )),
        }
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
        obs_dim: sc.uav_obs_dim(),
        act_dim: UAV_ACT_DIM,
        critic_input: CriticInput::Joint,
        critic_reward: match algo {
            UavAlgo::Maddpg => CriticReward::TeamPlusOwn,
            UavAlgo::PdrmMaddpg => CriticReward::Team,
        },
        pd_critic: algo == UavAlgo::PdrmMaddpg,
    }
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// Minibatch size. Default 128 (Table 1).
    pub batch: usize,
    /// Replay pool capacity per team, steps. Default 36,000 (Table 1).
    pub replay_capacity: usize,
    /// Steps in a team's pool before its first update. Default 2,048. Lower starts sooner
    /// on fewer, more correlated samples.
    pub warmup_steps: usize,
    /// Gradient updates per inserted step, per team: the rate limiter's target. Default
    /// 1/32 (each step is sampled 4 times on average at batch 128). Held whatever the number
    /// of actors: when actors outpace the learner they are throttled, and what still
    /// overflows the queue is dropped and counted.
    pub updates_per_step: f64,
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
    /// Hyper-parameters of the UAV learner.
    pub uav: Hyper,
    /// Hyper-parameters of the UGV learner.
    pub ugv: Hyper,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            batch: 128,
            replay_capacity: 36_000,
            warmup_steps: 2_048,
            updates_per_step: 1.0 / 32.0,
            publish_every: 20,
            checkpoint_every: 2_000,
            snapshot_every: 0,
            metrics_every: 20,
            queue_batches: 64,
            uav: Hyper::default(),
            ugv: Hyper::default(),
        }
    }
}

impl LearnerConfig {
    /// Reads a TOML file; fields left out take their defaults.
    pub fn from_file(path: &std::path::Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("reading learner config {}: {e}", path.display()))?;
        let c: LearnerConfig =
            toml::from_str(&text).map_err(|e| format!("learner config {}: {e}", path.display()))?;
        c.validate()
            .map_err(|e| format!("learner config {}: {e}", path.display()))?;
        Ok(c)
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
        range("publish_every", self.publish_every as f64, 1.0, 1e9)?;
        range("checkpoint_every", self.checkpoint_every as f64, 1.0, 1e12)?;
        range("metrics_every", self.metrics_every as f64, 1.0, 1e9)?;
        range("queue_batches", self.queue_batches as f64, 1.0, 65_536.0)?;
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
        }
        Ok(())
    }
}
