//! The paper's networks (section 4.1) and the policy a team's actors run.
//!
//! | network | hidden | activations | input |
//! |---|---|---|---|
//! | Actor | 150, 50 | ReLU, output tanh | one agent's observation |
//! | PB-Critic | 128, 64 | ReLU, output linear | all agents' observations and actions (centralised) |
//! | PD-Critic | 96, 64 | ReLU, output linear | the agent's own observation and action |
//!
//! The input widths follow from the simulator's observations (15 per UAV, 14 per UGV), not
//! from the paper's figures (27, 19, 15), which do not add up; see docs/scenario.md.

use crate::{Act, InferenceMlp, MlpConfig, WeightsError};
use usg_bus_schema as bus;

/// Name prefix of the actor networks in a weights message.
pub const ACTOR: &str = "actor";

/// Actor: `obs → 150 → 50 → act`, ReLU, tanh output (actions are in [-1, 1]).
pub fn actor_config(n: usize, obs_dim: usize, act_dim: usize) -> MlpConfig {
    MlpConfig {
        n,
        sizes: vec![obs_dim, 150, 50, act_dim],
        hidden: Act::Relu,
        output: Act::Tanh,
    }
}

/// PB-Critic (and the critics of MADDPG / IL-DDPG): `input → 128 → 64 → 1`, ReLU.
pub fn pb_critic_config(n: usize, input: usize) -> MlpConfig {
    MlpConfig {
        n,
        sizes: vec![input, 128, 64, 1],
        hidden: Act::Relu,
        output: Act::Linear,
    }
}

/// PD-Critic: `input → 96 → 64 → 1`, ReLU.
pub fn pd_critic_config(n: usize, input: usize) -> MlpConfig {
    MlpConfig {
        n,
        sizes: vec![input, 96, 64, 1],
        hidden: Act::Relu,
        output: Act::Linear,
    }
}

/// A team's deterministic policy as an actor process runs it: the actor stack of a
/// weights message, in plain Rust.
#[derive(Debug, Clone)]
pub struct TeamPolicy {
    pub version: u64,
    pub algo: String,
    pub n: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    net: InferenceMlp,
}

impl TeamPolicy {
    /// Reads the actor stack from a weights message; its shape (agents, observation and
    /// action widths) must be `want` = `(n, obs_dim, act_dim)`.
    pub fn from_weights(
        w: &bus::Weights,
        want: (usize, usize, usize),
    ) -> Result<TeamPolicy, WeightsError> {
        let (n, obs_dim, act_dim) = want;
        let cfg = actor_config(n, obs_dim, act_dim);
        let net = InferenceMlp::from_bus(&cfg, &w.tensors, ACTOR)?;
        Ok(TeamPolicy {
            version: w.version,
            algo: w.algo.clone(),
            n,
            obs_dim,
            act_dim,
            net,
        })
    }

    /// Actions of every agent for one world: `obs` is `n × obs_dim`, `out` is `n × act_dim`.
    pub fn act(&self, obs: &[f32], out: &mut [f32]) {
        for a in 0..self.n {
            self.net.forward(
                a,
                &obs[a * self.obs_dim..(a + 1) * self.obs_dim],
                &mut out[a * self.act_dim..(a + 1) * self.act_dim],
            );
        }
    }
}
