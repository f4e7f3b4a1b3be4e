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
        feature_norm: false,
    }
}

/// PB-Critic (and the critics of MADDPG / IL-DDPG): `input → 128 → 64 → 1`, ReLU.
pub fn pb_critic_config(n: usize, input: usize) -> MlpConfig {
    MlpConfig {
        n,
        sizes: vec![input, 128, 64, 1],
        hidden: Act::Relu,
        output: Act::Linear,
        feature_norm: false,
    }
}

/// PD-Critic: `input → 96 → 64 → 1`, ReLU.
pub fn pd_critic_config(n: usize, input: usize) -> MlpConfig {
    MlpConfig {
        n,
        sizes: vec![input, 96, 64, 1],
        hidden: Act::Relu,
        output: Act::Linear,
        feature_norm: false,
    }
}

/// The name of μ_CI's tensors in weights messages and checkpoints.
pub const MU_CI: &str = "mu_ci";
/// The name of the interaction decision rule's tensor in μ_CI's weights message:
/// `[request_cost, explore, value_scale]`.
pub const MU_CI_RULE: &str = "mu_ci_rule";

/// The interaction strategy μ_CI (section 4.1): `9 → 64 → 32 → 1`, LeakyReLU (slope
/// 0.01), Softplus output (a value ≥ 0).
pub fn mu_ci_config(n: usize) -> MlpConfig {
    MlpConfig {
        n,
        sizes: vec![bus::CI_FEATURES, 64, 32, 1],
        hidden: Act::LeakyRelu(0.01),
        output: Act::Softplus,
        feature_norm: false,
    }
}

/// μ_CI as an actor runs it: per UAV the value of asking, and the rule that turns it into
/// a request.
#[derive(Debug, Clone)]
pub struct CiPolicy {
    pub version: u64,
    pub n: usize,
    net: InferenceMlp,
    /// Ask where the value exceeds this (R_CI units).
    pub request_cost: f64,
    /// Probability of asking anyway at a decision where no UAV's value does.
    pub explore: f64,
    /// R_CI units per unit of the net's output.
    pub value_scale: f64,
}

impl CiPolicy {
    /// μ_CI from a `mu-ci` weights message, for `n` UAVs.
    pub fn from_weights(w: &bus::Weights, n: usize) -> Result<CiPolicy, WeightsError> {
        let net = InferenceMlp::from_bus(&mu_ci_config(n), &w.tensors, MU_CI)?;
        let rule = w
            .tensors
            .iter()
            .find(|t| t.name == MU_CI_RULE && t.data.len() == 3)
            .ok_or_else(|| WeightsError::Missing(MU_CI_RULE.into()))?;
        Ok(CiPolicy {
            version: w.version,
            n,
            net,
            request_cost: rule.data[0] as f64,
            explore: rule.data[1] as f64,
            value_scale: rule.data[2] as f64,
        })
    }

    /// UAV `i`'s value of asking, in R_CI units, for its input `x`.
    pub fn value(&self, i: usize, x: &[f32]) -> f64 {
        let mut out = [0f32; 1];
        self.net.forward(i, x, &mut out);
        out[0] as f64 * self.value_scale
    }

    /// Whether UAV `i` asks for its input `x` (eq. 20's argmax over ask and do not ask):
    /// its value of asking exceeds the request cost.
    pub fn asks(&self, i: usize, x: &[f32]) -> bool {
        self.value(i, x) > self.request_cost
    }
}

/// The name of the tensor by which a plain actor stack says it reads a channel of that
/// many values after the observation (the checkpoints of earlier `fre-ale` runs, whose
/// plain actor read the channel): one value, the width.
pub const CHANNEL_MARKER: &str = "actor.channel";

/// The marker tensor of a plain actor stack reading a `width`-wide channel.
pub fn channel_marker(width: usize) -> bus::Tensor {
    bus::Tensor {
        name: CHANNEL_MARKER.into(),
        shape: vec![1],
        data: vec![width as f32],
    }
}

/// The channel width a plain actor stack's marker gives (0 without one).
fn channel_marker_of(tensors: &[bus::Tensor]) -> Result<usize, WeightsError> {
    let Some(t) = tensors.iter().find(|t| t.name == CHANNEL_MARKER) else {
        return Ok(0);
    };
    match t.data[..] {
        [w] if t.shape == [1] && w.is_finite() && w >= 1.0 && w.fract() == 0.0 && w < 1e6 => {
            Ok(w as usize)
        }
        _ => Err(WeightsError::Shape {
            name: CHANNEL_MARKER.into(),
            got: t.shape.clone(),
            want: vec![1],
        }),
    }
}

/// A team's deterministic policy as an actor process runs it: the actor stack of a
/// weights message, in plain Rust. Three kinds, told apart by the tensors:
/// * a plain actor on the observation (MADDPG, PDRM-MADDPG, the UGVs);
/// * a plain actor on the observation and a channel it only reads (the checkpoints of
///   earlier `fre-ale` runs);
/// * the ALE policy ([`crate::ale`]) in one of its modes, which reads and writes the
///   channel in turn (`acs-acl`; `fre-ale` with the plain head) or keeps it empty
///   (`fre-ci`).
#[derive(Debug, Clone)]
pub struct TeamPolicy {
    pub version: u64,
    /// The learner start that published it ([`bus::Weights::incarnation`]).
    pub incarnation: u64,
    pub algo: String,
    pub n: usize,
    /// One agent's observation width, without the channel.
    pub obs_dim: usize,
    pub act_dim: usize,
    net: PolicyNet,
}

#[derive(Debug, Clone)]
enum PolicyNet {
    /// The actor stack; `channel` > 0 where its input ends with the channel.
    Mlp {
        net: InferenceMlp,
        channel: usize,
    },
    Ale(crate::ale::AleInference),
}

impl TeamPolicy {
    /// Reads the actor stack from a weights message; its shape (agents, observation and
    /// action widths) must be `want` = `(n, obs_dim, act_dim)`, the channel (if any) read
    /// from the tensors.
    pub fn from_weights(
        w: &bus::Weights,
        want: (usize, usize, usize),
    ) -> Result<TeamPolicy, WeightsError> {
        let (n, obs_dim, act_dim) = want;
        let net = if crate::ale::is_ale(&w.tensors, ACTOR) {
            PolicyNet::Ale(crate::ale::AleInference::from_bus(&w.tensors, ACTOR, want)?)
        } else {
            // A stack that reads a channel after the observation says how wide it is.
            let channel = channel_marker_of(&w.tensors)?;
            let cfg = actor_config(n, obs_dim + channel, act_dim);
            PolicyNet::Mlp {
                net: InferenceMlp::from_bus(&cfg, &w.tensors, ACTOR)?,
                channel,
            }
        };
        Ok(TeamPolicy {
            version: w.version,
            incarnation: w.incarnation,
            algo: w.algo.clone(),
            n,
            obs_dim,
            act_dim,
            net,
        })
    }

    /// The width of the channel the policy reads (0: none).
    pub fn channel(&self) -> usize {
        match &self.net {
            PolicyNet::Mlp { channel, .. } => *channel,
            PolicyNet::Ale(a) => a.shape.channel,
        }
    }

    /// Actions of every agent for one world: `obs` is `n × obs_dim`, `out` is `n × act_dim`.
    /// A policy with a channel acts on an empty one (see [`act_channel`](Self::act_channel)).
    pub fn act(&self, obs: &[f32], out: &mut [f32]) {
        let mut g = vec![0f32; self.channel()];
        self.act_channel(obs, &mut g, out);
    }

    /// Actions of every agent for one world with the channel `g` as it stands (`channel()`
    /// values); the ALE policy leaves in `g` what its last agent wrote.
    pub fn act_channel(&self, obs: &[f32], g: &mut [f32], out: &mut [f32]) {
        match &self.net {
            PolicyNet::Mlp { net, channel: 0 } => {
                for a in 0..self.n {
                    net.forward(
                        a,
                        &obs[a * self.obs_dim..(a + 1) * self.obs_dim],
                        &mut out[a * self.act_dim..(a + 1) * self.act_dim],
                    );
                }
            }
            PolicyNet::Mlp { net, .. } => {
                let mut x = Vec::with_capacity(self.obs_dim + g.len());
                for a in 0..self.n {
                    x.clear();
                    x.extend_from_slice(&obs[a * self.obs_dim..(a + 1) * self.obs_dim]);
                    x.extend_from_slice(g);
                    net.forward(a, &x, &mut out[a * self.act_dim..(a + 1) * self.act_dim]);
                }
            }
            PolicyNet::Ale(p) => p.act(obs, g, out),
        }
    }
}
