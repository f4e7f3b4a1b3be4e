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

use crate::{Act, InferenceMlp, MlpConfig, StackedMlp, WeightsError};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use usg_bus_schema as bus;

/// The networks of an ALE policy, in the order of [`AleNet::nets`].
pub const ALE_NETS: [&str; 9] = ["z", "ml", "re", "wr", "ko", "kp", "env", "pol", "bal"];
const Z: usize = 0;
const ML: usize = 1;
const RE: usize = 2;
const WR: usize = 3;
const KO: usize = 4;
const KP: usize = 5;
const ENV: usize = 6;
const POL: usize = 7;
const BAL: usize = 8;

/// The LeakyReLU slope of the ALE nets (PyTorch's default).
const LEAK: f32 = 0.01;

/// The name, after a policy's prefix, of the tensor that holds its observation split:
/// `[|env|, |pol|, env columns…, pol columns…]`.
pub const COLS: &str = "cols";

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

    /// The configuration of each net, in [`ALE_NETS`] order.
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
        vec![
            mlp(vec![self.obs, 64, e], leak, Act::Tanh),
            mlp(vec![e, e], Act::Linear, Act::Linear),
            mlp(vec![2 * e + g, g], Act::Linear, Act::Sigmoid),
            mlp(vec![e + g, g], Act::Linear, Act::Tanh),
            mlp(vec![e + g, g], Act::Linear, Act::Sigmoid),
            mlp(vec![e + g, g], Act::Linear, Act::Sigmoid),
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
        ]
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
        let shape = AleShape {
            n,
            obs,
            act,
            channel,
            expect,
            env_cols: list(2..2 + ne)?,
            pol_cols: list(2 + ne..2 + ne + np)?,
        };
        shape.validate().map_err(|_| bad())?;
        Ok(shape)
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

/// The ALE policy of a team in burn: nine stacks, [`ALE_NETS`] order.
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
        let read = Tensor::cat(read, 0);
        let write = Tensor::cat(write, 0);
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

    /// The output activation of P_bal (tanh).
    pub fn activate_output(&self, pre: Tensor<3>) -> Tensor<3> {
        self.nets[BAL].activate_output(pre)
    }

    /// A copy whose parameters are autodiff leaves.
    pub fn tracked(&self) -> AleNet {
        AleNet {
            shape: self.shape.clone(),
            nets: self.nets.iter().map(StackedMlp::tracked).collect(),
        }
    }

    /// Every net's parameters, nets in [`ALE_NETS`] order, each in its own order.
    pub fn params(&self) -> Vec<Tensor<3>> {
        self.nets.iter().flat_map(StackedMlp::params).collect()
    }

    /// Replaces the parameters (in [`params`](Self::params) order).
    pub fn set_params(&mut self, p: Vec<Tensor<3>>) {
        let mut it = p.into_iter();
        for net in &mut self.nets {
            let k = net.layers.len() * 2;
            net.set_params(it.by_ref().take(k).collect());
        }
    }

    /// Gradients of a [`tracked`](Self::tracked) copy, in [`params`](Self::params) order.
    pub fn grads(&self, grads: &burn::tensor::Gradients) -> Vec<Tensor<3>> {
        self.nets.iter().flat_map(|n| n.grads(grads)).collect()
    }

    /// `self ← (1 − τ)·self + τ·online`.
    pub fn soft_update(&mut self, online: &AleNet, tau: f32) {
        for (t, o) in self.nets.iter_mut().zip(&online.nets) {
            t.soft_update(o, tau);
        }
    }

    /// The parameters as bus tensors `{prefix}.{net}.{layer}.w|b`, and the split as
    /// `{prefix}.cols`.
    pub fn to_bus(&self, prefix: &str) -> Vec<bus::Tensor> {
        let mut out: Vec<bus::Tensor> = self
            .nets
            .iter()
            .zip(ALE_NETS)
            .flat_map(|(n, name)| n.to_bus(&format!("{prefix}.{name}")))
            .collect();
        out.push(self.shape.cols_tensor(prefix));
        out
    }

    /// Builds the `shape` policy from the tensors [`to_bus`](Self::to_bus) wrote.
    pub fn from_bus(
        shape: &AleShape,
        tensors: &[bus::Tensor],
        prefix: &str,
        device: &Device,
    ) -> Result<AleNet, WeightsError> {
        let nets = shape
            .configs()
            .iter()
            .zip(ALE_NETS)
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
            .zip(ALE_NETS)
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
        let (n, o, gw, e, a) = (sh.n, sh.obs, sh.channel, sh.expect, sh.act);
        let mut s = vec![0f32; n * e];
        let mut v = vec![0f32; n * e];
        for i in 0..n {
            self.nets[Z].forward(i, &obs[i * o..(i + 1) * o], &mut s[i * e..(i + 1) * e]);
            let si = s[i * e..(i + 1) * e].to_vec();
            self.nets[ML].forward(i, &si, &mut v[i * e..(i + 1) * e]);
        }
        let mut read = vec![0f32; n * gw];
        let mut write = vec![0f32; n * gw];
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
        if let Some(t) = trace {
            t.read = read;
            t.write = write;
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
