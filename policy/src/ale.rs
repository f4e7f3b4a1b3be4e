//! The Active Learning Evolution (ALE) policy of the paper's section 3.3 (eqs. 21–34,
//! Algorithm 2), stacked over a team's agents like [`StackedMlp`], in burn for training
//! ([`AleNet`]) and in plain Rust for the actors ([`AleInference`]); a test checks that the
//! two agree.
//!
//! One decision of the team, per simulator copy, with `g` the channel (the volition share
//! buffer pool read as the indirect communication channel, ICC) as it stands:
//!
//! 1. every agent encodes its observation, `s_i = Z_i(o_i)` (eq. 22), and forms its
//!    memory-learning vector `V_i = W_ML,i · s_i` (eq. 23);
//! 2. the agents take turns, 0 first. Agent i reads: `ϑ_i = σ(W_Re,i [s_i, V_i, g])`
//!    (eq. 24) and `Re_i = ϑ_i ⊙ g` (eq. 25); then writes: `f_i = tanh(W_Wr,i [s_i, g])`
//!    (eq. 26), the open and prohibit gates `κ_o = σ(W_κo,i [s_i, g])`,
//!    `κ_p = σ(W_κp,i [s_i, g])`, and `Wr_i = f_i^E = clamp(κ_o ⊙ f_i + κ_p ⊙ g, −1, 1)`
//!    (eqs. 27–28), which becomes the channel the next agent reads;
//! 3. every agent acts: `a_env = M_env,i [o_i^env, Re_i, Wr_i]` (eqs. 29–30),
//!    `a_pol = M_pol,i [o_i^pol, Re_i, Wr_i]` (eqs. 31–32), and the executed action
//!    `a_i* = P_bal,i [a_env, a_pol, Re_i, Wr_i]` (eqs. 33–34).
//!
//! The channel after the last write is the next decision's `g` (carried per simulator copy
//! by the actors, and stored with each transition so that training replays the turns from
//! what acting saw). The choices the paper leaves open, each against its equation, are in
//! docs/acs-acl.md ("ALE").
//!
//! | net | layers | activations |
//! |---|---|---|
//! | `z` (Z) | obs → 64 → E | LeakyReLU, tanh |
//! | `ml` (W_ML) | E → E | linear |
//! | `re` (W_Re) | 2E + G → G | sigmoid |
//! | `wr` (W_Wr) | E + G → G | tanh |
//! | `ko`, `kp` (W_κo, W_κp) | E + G → G | sigmoid |
//! | `env`, `pol` (M_env, M_pol) | cols + 2G → 64 → 32 → act | LeakyReLU, tanh (section 4.1) |
//! | `bal` (P_bal) | 2·act + 2G → 32 → act | LeakyReLU, tanh |
//!
//! The two ablations of the paper's section 4.3 are modes of the same policy
//! ([`AleShape::icc`], [`AleShape::heads`]):
//! * FRE-CI keeps the inter-member channel "in name only" (`icc = false`): no agent reads
//!   what another wrote and nothing is written; every agent's Re_i and Wr_i are zero, so
//!   the heads act on the agent's own observation, and the channel stays empty;
//! * FRE-ALE freezes the learning evolution (`heads = Plain`): the turns on the channel
//!   (eqs. 22–28, the ICC) run as above, and in place of M_env, M_pol and P_bal the paper's
//!   plain actor (`act`: obs + 2G → 150 → 50 → act, ReLU, tanh) acts on `[o_i, Re_i, Wr_i]`.

use crate::{Act, InferenceMlp, MlpConfig, StackedMlp, WeightsError};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use usg_bus_schema as bus;

/// The networks of an ALE policy, in the order of [`AleNet::nets`].
pub const ALE_NETS: [&str; 9] = ["z", "ml", "re", "wr", "ko", "kp", "env", "pol", "bal"];
/// The networks of an ALE policy with the plain head (FRE-ALE), in the order of
/// [`AleNet::nets`]: the channel's nets, then the paper's actor.
pub const PLAIN_NETS: [&str; 7] = ["z", "ml", "re", "wr", "ko", "kp", "act"];
const Z: usize = 0;
const ML: usize = 1;
const RE: usize = 2;
const WR: usize = 3;
const KO: usize = 4;
const KP: usize = 5;
const ENV: usize = 6;
const POL: usize = 7;
const BAL: usize = 8;
/// The plain head's place in a [`PLAIN_NETS`] policy.
const ACT: usize = 6;

/// The LeakyReLU slope of the ALE nets (PyTorch's default).
const LEAK: f32 = 0.01;

/// The name, after a policy's prefix, of the tensor that holds its observation split:
/// `[|env|, |pol|, env columns…, pol columns…]`.
pub const COLS: &str = "cols";
/// The name, after a policy's prefix, of the tensor that holds its mode:
/// `[icc, plain]`, each 1 or 0 ([`AleShape::icc`], [`AleHeads::Plain`]). Absent: the
/// full policy (ICC on, the learning-evolution heads).
pub const MODE: &str = "mode";

/// What acts after the turns on the channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum AleHeads {
    /// The learning-evolution heads M_env, M_pol and P_bal (eqs. 29–34).
    #[default]
    Evolution,
    /// The paper's plain actor on `[o_i, Re_i, Wr_i]` (FRE-ALE: ALE frozen).
    Plain,
}

fn yes() -> bool {
    true
}

/// The widths of an ALE policy.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AleShape {
    /// Agents (one stack entry each).
    pub n: usize,
    /// Width of one agent's observation (without the channel).
    pub obs: usize,
    /// Width of one agent's action.
    pub act: usize,
    /// Width G of the channel g.
    pub channel: usize,
    /// Width E of the expectation state s^e.
    pub expect: usize,
    /// The observation columns M_env reads (o^env: the agent itself and its surroundings).
    pub env_cols: Vec<usize>,
    /// The observation columns M_pol reads (o^pol: what the agent holds of the enemy).
    pub pol_cols: Vec<usize>,
    /// Whether the channel carries what the members write (the ICC). False (FRE-CI):
    /// every agent reads an empty channel and what it would write is kept by nobody.
    #[serde(default = "yes")]
    pub icc: bool,
    /// What acts after the turns.
    #[serde(default)]
    pub heads: AleHeads,
}

impl AleShape {
    /// Refuses widths that cannot make a policy, naming the one at fault.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("agents", self.n),
            ("observation width", self.obs),
            ("action width", self.act),
            ("channel width", self.channel),
            ("expectation width", self.expect),
        ] {
            if v == 0 {
                return Err(format!("ALE: the {name} is 0"));
            }
        }
        for (name, cols) in [("env", &self.env_cols), ("pol", &self.pol_cols)] {
            if cols.is_empty() {
                return Err(format!("ALE: M_{name} reads no observation column"));
            }
            if let Some(c) = cols.iter().find(|&&c| c >= self.obs) {
                return Err(format!(
                    "ALE: M_{name} reads column {c} of a {}-wide observation",
                    self.obs
                ));
            }
        }
        Ok(())
    }

    /// The configuration of each net, in [`net_names`](Self::net_names) order.
    pub fn configs(&self) -> Vec<MlpConfig> {
        let (n, e, g, a) = (self.n, self.expect, self.channel, self.act);
        let mlp = |sizes: Vec<usize>, hidden: Act, output: Act| MlpConfig {
            n,
            sizes,
            hidden,
            output,
            feature_norm: false,
        };
        let leak = Act::LeakyRelu(LEAK);
        let mut nets = vec![
            mlp(vec![self.obs, 64, e], leak, Act::Tanh),
            mlp(vec![e, e], Act::Linear, Act::Linear),
            mlp(vec![2 * e + g, g], Act::Linear, Act::Sigmoid),
            mlp(vec![e + g, g], Act::Linear, Act::Tanh),
            mlp(vec![e + g, g], Act::Linear, Act::Sigmoid),
            mlp(vec![e + g, g], Act::Linear, Act::Sigmoid),
        ];
        if self.heads == AleHeads::Plain {
            nets.push(crate::nets::actor_config(n, self.obs + 2 * g, a));
            return nets;
        }
        nets.extend([
            mlp(
                vec![self.env_cols.len() + 2 * g, 64, 32, a],
                leak,
                Act::Tanh,
            ),
            mlp(
                vec![self.pol_cols.len() + 2 * g, 64, 32, a],
                leak,
                Act::Tanh,
            ),
            mlp(vec![2 * a + 2 * g, 32, a], leak, Act::Tanh),
        ]);
        nets
    }

    /// The names of the nets, in [`configs`](Self::configs) order.
    pub fn net_names(&self) -> &'static [&'static str] {
        match self.heads {
            AleHeads::Evolution => &ALE_NETS,
            AleHeads::Plain => &PLAIN_NETS,
        }
    }

    /// The mode as a bus tensor named `{prefix}.mode` (see [`MODE`]).
    fn mode_tensor(&self, prefix: &str) -> bus::Tensor {
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        bus::Tensor {
            name: format!("{prefix}.{MODE}"),
            shape: vec![2],
            data: vec![flag(self.icc), flag(self.heads == AleHeads::Plain)],
        }
    }

    /// The observation split as a bus tensor named `{prefix}.cols`.
    fn cols_tensor(&self, prefix: &str) -> bus::Tensor {
        let mut data = vec![self.env_cols.len() as f32, self.pol_cols.len() as f32];
        data.extend(
            self.env_cols
                .iter()
                .chain(&self.pol_cols)
                .map(|&c| c as f32),
        );
        bus::Tensor {
            name: format!("{prefix}.{COLS}"),
            shape: vec![data.len() as u32],
            data,
        }
    }

    /// Reads the widths of the ALE policy named `prefix` in `tensors`, for agents of
    /// `(n, obs, act)`: the channel and expectation widths from the nets' shapes, the
    /// split from `{prefix}.cols`. Fails, naming the tensor, where they do not fit.
    pub fn from_bus(
        tensors: &[bus::Tensor],
        prefix: &str,
        (n, obs, act): (usize, usize, usize),
    ) -> Result<AleShape, WeightsError> {
        let width = |name: String| -> Result<usize, WeightsError> {
            let t = tensors
                .iter()
                .find(|t| t.name == name)
                .ok_or_else(|| WeightsError::Missing(name.clone()))?;
            match t.shape[..] {
                [k, 1, w] if k as usize == n && w > 0 => Ok(w as usize),
                _ => Err(WeightsError::Shape {
                    name,
                    got: t.shape.clone(),
                    want: vec![n as u32, 1, 0],
                }),
            }
        };
        let channel = width(format!("{prefix}.re.0.b"))?;
        let expect = width(format!("{prefix}.z.1.b"))?;
        let name = format!("{prefix}.{COLS}");
        let cols = tensors
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| WeightsError::Missing(name.clone()))?;
        let bad = || WeightsError::Shape {
            name: name.clone(),
            got: cols.shape.clone(),
            want: vec![cols.data.len() as u32],
        };
        let idx = |v: f32| -> Result<usize, WeightsError> {
            if v.is_finite() && (0.0..1e6).contains(&v) && v.fract() == 0.0 {
                Ok(v as usize)
            } else {
                Err(bad())
            }
        };
        if cols.data.len() < 2 || cols.shape != [cols.data.len() as u32] {
            return Err(bad());
        }
        let (ne, np) = (idx(cols.data[0])?, idx(cols.data[1])?);
        if cols.data.len() != 2 + ne + np {
            return Err(bad());
        }
        let list = |r: std::ops::Range<usize>| -> Result<Vec<usize>, WeightsError> {
            cols.data[r].iter().map(|&v| idx(v)).collect()
        };
        let (icc, heads) = read_mode(tensors, prefix)?;
        let shape = AleShape {
            n,
            obs,
            act,
            channel,
            expect,
            env_cols: list(2..2 + ne)?,
            pol_cols: list(2 + ne..2 + ne + np)?,
            icc,
            heads,
        };
        shape.validate().map_err(|_| bad())?;
        Ok(shape)
    }
}

/// The mode of the ALE policy named `prefix` in `tensors` ([`MODE`]): whether its channel
/// carries the members' writes, and its heads. Without the tensor, the full policy.
fn read_mode(tensors: &[bus::Tensor], prefix: &str) -> Result<(bool, AleHeads), WeightsError> {
    let name = format!("{prefix}.{MODE}");
    let Some(t) = tensors.iter().find(|t| t.name == name) else {
        return Ok((true, AleHeads::Evolution));
    };
    // Each flag 1 or 0.
    let bit = |v: f32| (v == 0.0 || v == 1.0).then_some(v == 1.0);
    match (t.shape.as_slice(), t.data.as_slice()) {
        ([2], &[i, p]) if bit(i).is_some() && bit(p).is_some() => Ok((
            i == 1.0,
            if p == 1.0 {
                AleHeads::Plain
            } else {
                AleHeads::Evolution
            },
        )),
        _ => Err(WeightsError::Shape {
            name,
            got: t.shape.clone(),
            want: vec![2],
        }),
    }
}

/// Whether `tensors` hold an ALE policy under `prefix` (rather than a plain actor stack).
pub fn is_ale(tensors: &[bus::Tensor], prefix: &str) -> bool {
    let name = format!("{prefix}.{COLS}");
    tensors.iter().any(|t| t.name == name)
}

/// The write of eq. 27: `clamp(κ_o ⊙ f + κ_p ⊙ g, −1, 1)`, in place on `g`. An open gate of
/// 0 and a prohibit gate of 1 leave `g` as it was.
pub fn write_channel(f: &[f32], open: &[f32], prohibit: &[f32], g: &mut [f32]) {
    for (((gi, &fi), &o), &p) in g.iter_mut().zip(f).zip(open).zip(prohibit) {
        *gi = (o * fi + p * *gi).clamp(-1.0, 1.0);
    }
}

/// The channel a commander's intention seeds: `codes` (one value per UAV, its order) in
/// the first slots, zeros after.
pub fn seed_channel(g: &mut [f32], codes: &[f32]) {
    g.fill(0.0);
    for (gi, &c) in g.iter_mut().zip(codes) {
        *gi = c.clamp(-1.0, 1.0);
    }
}

/// The contiguous runs `(start, len)` of a column list, in its order.
fn runs(cols: &[usize]) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    for &c in cols {
        match out.last_mut() {
            Some((s, l)) if *s + *l == c => *l += 1,
            _ => out.push((c, 1)),
        }
    }
    out
}

/// The ALE policy of a team in burn: one stack per net, in
/// [`AleShape::net_names`] order.
#[derive(Debug, Clone)]
pub struct AleNet {
    pub shape: AleShape,
    pub nets: Vec<StackedMlp>,
}

impl AleNet {
    /// Fresh parameters, each net drawn from its own stream of `seed`.
    pub fn init(shape: &AleShape, seed: u64, device: &Device) -> AleNet {
        let nets = shape
            .configs()
            .iter()
            .enumerate()
            .map(|(k, c)| c.init(seed ^ (0xa1e0 + k as u64).wrapping_mul(0x9E37_79B9), device))
            .collect();
        AleNet {
            shape: shape.clone(),
            nets,
        }
    }

    /// One decision of the team: the executed actions before their tanh, and the channel
    /// after the last agent's write.
    ///
    /// # Shapes
    /// * `x`: `[n, B, obs + G]`, each agent's observation followed by the channel at the
    ///   start of the decision (agent 0's copy of it is the one read)
    /// * → `([n, B, act], [1, B, G])`
    pub fn forward_pre(&self, x: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let sh = &self.shape;
        let (n, o, gw) = (sh.n, sh.obs, sh.channel);
        let obs = x.clone().narrow(2, 0, o);
        let mut g = x.narrow(2, o, gw).narrow(0, 0, 1);
        let (read, write) = if sh.icc {
            let s = self.nets[Z].forward(obs.clone());
            let v = self.nets[ML].forward(s.clone());
            let mut read = Vec::with_capacity(n);
            let mut write = Vec::with_capacity(n);
            for i in 0..n {
                let si = s.clone().narrow(0, i, 1);
                let vi = v.clone().narrow(0, i, 1);
                let theta =
                    self.nets[RE].forward_agent(i, Tensor::cat(vec![si.clone(), vi, g.clone()], 2));
                read.push(theta * g.clone());
                let sg = Tensor::cat(vec![si, g.clone()], 2);
                let f = self.nets[WR].forward_agent(i, sg.clone());
                let ko = self.nets[KO].forward_agent(i, sg.clone());
                let kp = self.nets[KP].forward_agent(i, sg);
                g = (ko * f + kp * g).clamp(-1.0, 1.0);
                write.push(g.clone());
            }
            (Tensor::cat(read, 0), Tensor::cat(write, 0))
        } else {
            // The channel in name only: nothing read, nothing written.
            g = g.zeros_like();
            let none = obs.clone().narrow(2, 0, 1).zeros_like().repeat_dim(2, gw);
            (none.clone(), none)
        };
        if sh.heads == AleHeads::Plain {
            let pre = self.nets[ACT].forward_pre(Tensor::cat(vec![obs, read, write], 2));
            return (pre, g);
        }
        let pick = |cols: &[usize]| -> Tensor<3> {
            Tensor::cat(
                runs(cols)
                    .into_iter()
                    .map(|(c, l)| obs.clone().narrow(2, c, l))
                    .collect(),
                2,
            )
        };
        let a_env = self.nets[ENV].forward(Tensor::cat(
            vec![pick(&sh.env_cols), read.clone(), write.clone()],
            2,
        ));
        let a_pol = self.nets[POL].forward(Tensor::cat(
            vec![pick(&sh.pol_cols), read.clone(), write.clone()],
            2,
        ));
        let pre = self.nets[BAL].forward_pre(Tensor::cat(vec![a_env, a_pol, read, write], 2));
        (pre, g)
    }

    /// The executed actions, `[n, B, obs + G]` → `[n, B, act]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.activate_output(self.forward_pre(x).0)
    }

    /// The output activation of the last net (P_bal's, or the plain head's: tanh).
    pub fn activate_output(&self, pre: Tensor<3>) -> Tensor<3> {
        self.nets[self.nets.len() - 1].activate_output(pre)
    }

    /// A copy whose parameters are autodiff leaves.
    pub fn tracked(&self) -> AleNet {
        AleNet {
            shape: self.shape.clone(),
            nets: self.nets.iter().map(StackedMlp::tracked).collect(),
        }
    }

    /// Every net's parameters, nets in [`AleShape::net_names`] order, each in its own
    /// order.
    pub fn params(&self) -> Vec<Tensor<3>> {
        self.nets.iter().flat_map(StackedMlp::params).collect()
    }

    /// The parameters moved out, in [`params`](Self::params) order, for an update that
    /// writes them in place; [`set_params`](Self::set_params) puts them back.
    pub fn take_params(&mut self) -> Vec<Tensor<3>> {
        self.nets
            .iter_mut()
            .flat_map(StackedMlp::take_params)
            .collect()
    }

    /// Replaces the parameters (in [`params`](Self::params) order).
    pub fn set_params(&mut self, p: Vec<Tensor<3>>) {
        let mut it = p.into_iter();
        for net in &mut self.nets {
            let k = net.param_count();
            net.set_params(it.by_ref().take(k).collect());
        }
    }

    /// Gradients of a [`tracked`](Self::tracked) copy, in [`params`](Self::params) order.
    pub fn grads(&self, grads: &burn::tensor::Gradients) -> Vec<Tensor<3>> {
        self.nets.iter().flat_map(|n| n.grads(grads)).collect()
    }

    /// `self ← (1 − τ)·self + τ·online`; returns the parameters copied rather than
    /// written in place ([`StackedMlp::soft_update`]).
    pub fn soft_update(&mut self, online: &AleNet, tau: f32) -> usize {
        self.nets
            .iter_mut()
            .zip(&online.nets)
            .map(|(t, o)| t.soft_update(o, tau))
            .sum()
    }

    /// The parameters as bus tensors `{prefix}.{net}.{layer}.w|b`, and the split as
    /// `{prefix}.cols`.
    pub fn to_bus(&self, prefix: &str) -> Vec<bus::Tensor> {
        let mut out: Vec<bus::Tensor> = self
            .nets
            .iter()
            .zip(self.shape.net_names())
            .flat_map(|(n, name)| n.to_bus(&format!("{prefix}.{name}")))
            .collect();
        out.push(self.shape.cols_tensor(prefix));
        if !self.shape.icc || self.shape.heads != AleHeads::Evolution {
            out.push(self.shape.mode_tensor(prefix));
        }
        out
    }

    /// Builds the `shape` policy from the tensors [`to_bus`](Self::to_bus) wrote.
    pub fn from_bus(
        shape: &AleShape,
        tensors: &[bus::Tensor],
        prefix: &str,
        device: &Device,
    ) -> Result<AleNet, WeightsError> {
        let (icc, heads) = read_mode(tensors, prefix)?;
        if (icc, heads) != (shape.icc, shape.heads) {
            return Err(WeightsError::Invalid {
                name: format!("{prefix}.{MODE}"),
                why: format!(
                    "a policy with the channel {} and {:?} heads, not {} and {:?} (another algorithm's weights?)",
                    if icc { "on" } else { "in name only" },
                    heads,
                    if shape.icc { "on" } else { "in name only" },
                    shape.heads
                ),
            });
        }
        let nets = shape
            .configs()
            .iter()
            .zip(shape.net_names())
            .map(|(c, name)| StackedMlp::from_bus(c, tensors, &format!("{prefix}.{name}"), device))
            .collect::<Result<_, _>>()?;
        Ok(AleNet {
            shape: shape.clone(),
            nets,
        })
    }
}

/// What one decision computed, per agent (each `n × G` unless said): for tests and for
/// looking inside a policy.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AleTrace {
    /// The read gates ϑ_i.
    pub read_gate: Vec<f32>,
    /// The open and prohibit gates κ_o, κ_p.
    pub open: Vec<f32>,
    pub prohibit: Vec<f32>,
    /// Re_i and Wr_i (the channel after agent i's write).
    pub read: Vec<f32>,
    pub write: Vec<f32>,
    /// a_env and a_pol, `n × act`.
    pub a_env: Vec<f32>,
    pub a_pol: Vec<f32>,
}

/// The ALE policy in plain Rust, as actors, validation and `usg eval` run it.
#[derive(Debug, Clone)]
pub struct AleInference {
    pub shape: AleShape,
    nets: Vec<InferenceMlp>,
}

impl AleInference {
    /// The policy named `prefix` in `tensors`, for agents of `(n, obs, act)`.
    pub fn from_bus(
        tensors: &[bus::Tensor],
        prefix: &str,
        dims: (usize, usize, usize),
    ) -> Result<AleInference, WeightsError> {
        let shape = AleShape::from_bus(tensors, prefix, dims)?;
        let nets = shape
            .configs()
            .iter()
            .zip(shape.net_names())
            .map(|(c, name)| InferenceMlp::from_bus(c, tensors, &format!("{prefix}.{name}")))
            .collect::<Result<_, _>>()?;
        Ok(AleInference { shape, nets })
    }

    /// One decision of the team for one copy: `obs` is `n × obs`, `g` the channel
    /// (updated in place to what the last agent wrote), `out` is `n × act`.
    pub fn act(&self, obs: &[f32], g: &mut [f32], out: &mut [f32]) {
        self.decide(obs, g, out, None);
    }

    /// [`act`](Self::act), also returning what each step of the decision computed.
    pub fn trace(&self, obs: &[f32], g: &mut [f32], out: &mut [f32]) -> AleTrace {
        let mut t = AleTrace::default();
        self.decide(obs, g, out, Some(&mut t));
        t
    }

    fn decide(
        &self,
        obs: &[f32],
        g: &mut [f32],
        out: &mut [f32],
        mut trace: Option<&mut AleTrace>,
    ) {
        let sh = &self.shape;
        let (n, o, gw, a) = (sh.n, sh.obs, sh.channel, sh.act);
        let mut read = vec![0f32; n * gw];
        let mut write = vec![0f32; n * gw];
        if sh.icc {
            self.turns(obs, g, (&mut read, &mut write), trace.as_deref_mut());
        } else {
            // The channel in name only: nothing read, nothing written.
            g.fill(0.0);
            if let Some(t) = trace.as_deref_mut() {
                for v in [&mut t.read_gate, &mut t.open, &mut t.prohibit] {
                    v.resize(n * gw, 0.0);
                }
            }
        }
        let mut x = Vec::with_capacity(o + 2 * gw);
        if sh.heads == AleHeads::Plain {
            for i in 0..n {
                x.clear();
                x.extend_from_slice(&obs[i * o..(i + 1) * o]);
                x.extend_from_slice(&read[i * gw..(i + 1) * gw]);
                x.extend_from_slice(&write[i * gw..(i + 1) * gw]);
                self.nets[ACT].forward(i, &x, &mut out[i * a..(i + 1) * a]);
            }
        } else {
            self.heads(obs, (&read, &write), out, trace.as_deref_mut());
        }
        if let Some(t) = trace {
            t.read = read;
            t.write = write;
        }
    }

    /// The agents' turns on the channel `g` (eqs. 22–28): each agent's read into `read`
    /// and the channel after its write into `write` (`n × G` each), `g` left as the last
    /// agent wrote it.
    fn turns(
        &self,
        obs: &[f32],
        g: &mut [f32],
        (read, write): (&mut [f32], &mut [f32]),
        mut trace: Option<&mut AleTrace>,
    ) {
        let sh = &self.shape;
        let (n, o, gw, e) = (sh.n, sh.obs, sh.channel, sh.expect);
        let mut s = vec![0f32; n * e];
        let mut v = vec![0f32; n * e];
        for i in 0..n {
            self.nets[Z].forward(i, &obs[i * o..(i + 1) * o], &mut s[i * e..(i + 1) * e]);
            let si = s[i * e..(i + 1) * e].to_vec();
            self.nets[ML].forward(i, &si, &mut v[i * e..(i + 1) * e]);
        }
        let (mut theta, mut f, mut ko, mut kp) = (
            vec![0f32; gw],
            vec![0f32; gw],
            vec![0f32; gw],
            vec![0f32; gw],
        );
        let mut x = Vec::with_capacity(2 * e + gw);
        for i in 0..n {
            let si = &s[i * e..(i + 1) * e];
            x.clear();
            x.extend_from_slice(si);
            x.extend_from_slice(&v[i * e..(i + 1) * e]);
            x.extend_from_slice(g);
            self.nets[RE].forward(i, &x, &mut theta);
            for ((r, &t), &gv) in read[i * gw..(i + 1) * gw]
                .iter_mut()
                .zip(&theta)
                .zip(g.iter())
            {
                *r = t * gv;
            }
            x.clear();
            x.extend_from_slice(si);
            x.extend_from_slice(g);
            self.nets[WR].forward(i, &x, &mut f);
            self.nets[KO].forward(i, &x, &mut ko);
            self.nets[KP].forward(i, &x, &mut kp);
            write_channel(&f, &ko, &kp, g);
            write[i * gw..(i + 1) * gw].copy_from_slice(g);
            if let Some(t) = trace.as_deref_mut() {
                t.read_gate.extend_from_slice(&theta);
                t.open.extend_from_slice(&ko);
                t.prohibit.extend_from_slice(&kp);
            }
        }
    }

    /// The learning-evolution heads (eqs. 29–34): each agent's executed action into `out`
    /// from its observation, its read and the channel after its write.
    fn heads(
        &self,
        obs: &[f32],
        (read, write): (&[f32], &[f32]),
        out: &mut [f32],
        mut trace: Option<&mut AleTrace>,
    ) {
        let sh = &self.shape;
        let (n, o, gw, a) = (sh.n, sh.obs, sh.channel, sh.act);
        let mut x = Vec::with_capacity(2 * a + 2 * gw);
        let (mut a_env, mut a_pol) = (vec![0f32; a], vec![0f32; a]);
        for i in 0..n {
            let (re, wr) = (&read[i * gw..(i + 1) * gw], &write[i * gw..(i + 1) * gw]);
            let oi = &obs[i * o..(i + 1) * o];
            for (net, cols, y) in [
                (ENV, &sh.env_cols, &mut a_env),
                (POL, &sh.pol_cols, &mut a_pol),
            ] {
                x.clear();
                x.extend(cols.iter().map(|&c| oi[c]));
                x.extend_from_slice(re);
                x.extend_from_slice(wr);
                self.nets[net].forward(i, &x, y);
            }
            x.clear();
            x.extend_from_slice(&a_env);
            x.extend_from_slice(&a_pol);
            x.extend_from_slice(re);
            x.extend_from_slice(wr);
            self.nets[BAL].forward(i, &x, &mut out[i * a..(i + 1) * a]);
            if let Some(t) = trace.as_deref_mut() {
                t.a_env.extend_from_slice(&a_env);
                t.a_pol.extend_from_slice(&a_pol);
            }
        }
    }
}

/// Each agent's observation followed by the channel, `n × (obs + G)`: the input
/// [`AleNet::forward_pre`] takes and the observation a transition stores.
pub fn with_channel(obs: &[f32], n: usize, g: &[f32], out: &mut Vec<f32>) {
    out.clear();
    let o = obs.len() / n.max(1);
    for i in 0..n {
        out.extend_from_slice(&obs[i * o..(i + 1) * o]);
        out.extend_from_slice(g);
    }
}
