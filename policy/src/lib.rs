//! The networks of the paper (section 4.1) in burn, and a plain-Rust inference copy for the
//! actors.
//!
//! * [`StackedMlp`] holds `n` networks of one shape as stacked tensors, `[n, in, out]` per
//!   layer, so that the six UAVs' actors (or critics) run as one batched matmul instead of
//!   six small ones (the lever `usg bench learner` measures).
//! * Parameters are plain (non-autodiff) tensors. A training step asks for a
//!   [`StackedMlp::tracked`] copy, runs forward and backward on it, reads the gradients with
//!   [`StackedMlp::grads`], and [`Adam`] updates the plain tensors. Target networks and the
//!   soft update stay on plain tensors, so no autodiff graph grows across updates.
//! * [`StackedMlp::to_bus`] / [`StackedMlp::from_bus`] carry the parameters in a bus
//!   [`usg_bus_schema::Weights`] message; [`InferenceMlp`] runs the same networks from that
//!   message without burn (faster at batch 1, see STACK-NOTES) — a test checks both agree.

use burn::backend::{BackendTensor, DispatchTensorKind};
use burn::tensor::{DType, Device, Tensor, TensorData, activation};
use serde::{Deserialize, Serialize};
use usg_bus_schema as bus;

pub mod ale;
pub mod nets;
pub use nets::*;

/// An activation function.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Act {
    Relu,
    /// Leaky ReLU with the given negative slope (PyTorch's default 0.01).
    LeakyRelu(f32),
    Tanh,
    Softplus,
    /// The logistic function, into (0, 1): ALE's gates.
    Sigmoid,
    /// No activation (the critics' output layer).
    Linear,
}

impl Act {
    fn apply<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Act::Relu => activation::relu(x),
            Act::LeakyRelu(s) => activation::leaky_relu(x, s as f64),
            Act::Tanh => activation::tanh(x),
            Act::Softplus => activation::softplus(x, 1.0),
            Act::Sigmoid => activation::sigmoid(x),
            Act::Linear => x,
        }
    }
    /// The activation of one value, as the actors' plain-Rust networks apply it.
    pub fn apply_f32(self, x: f32) -> f32 {
        match self {
            Act::Relu => x.max(0.0),
            Act::LeakyRelu(s) => {
                if x >= 0.0 {
                    x
                } else {
                    s * x
                }
            }
            Act::Tanh => x.tanh(),
            Act::Softplus => {
                if x > 20.0 {
                    x
                } else {
                    x.exp().ln_1p()
                }
            }
            Act::Sigmoid => 1.0 / (1.0 + (-x).exp()),
            Act::Linear => x,
        }
    }
}

/// The shape of a stack of identical fully connected networks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpConfig {
    /// Number of networks in the stack (one per agent).
    pub n: usize,
    /// Layer widths, input first, output last: `[in, h1, h2, out]`.
    pub sizes: Vec<usize>,
    /// Activation after every hidden layer.
    pub hidden: Act,
    /// Activation of the output layer.
    pub output: Act,
    /// Divide the last hidden layer's output by its root mean square, `h·√d/‖h‖`, before
    /// the output layer (penultimate normalisation, Bjorck et al., ICLR 2022: it keeps an
    /// actor's pre-tanh output, and a critic's value, from growing with its features).
    /// Weights say it by a marker tensor (`PREFIX.feature_norm`), so a stack read from
    /// tensors takes it from them. Default false.
    #[serde(default)]
    pub feature_norm: bool,
}

/// Added under the square root of [`MlpConfig::feature_norm`]'s mean square: a layer of
/// dead ReLUs stays zero.
pub const FEATURE_NORM_EPS: f32 = 1e-6;

/// The marker tensor's name of a stack with [`MlpConfig::feature_norm`].
fn feature_norm_marker(prefix: &str) -> String {
    format!("{prefix}.feature_norm")
}

/// Whether `tensors` mark the stack `prefix` as feature-normalised.
pub fn has_feature_norm(tensors: &[bus::Tensor], prefix: &str) -> bool {
    let name = feature_norm_marker(prefix);
    tensors.iter().any(|t| t.name == name)
}

/// `h / √(mean(h²) + ε)` over the features (the last dimension).
///
/// # Shapes
/// * `h`: `[n, batch, d]` → `[n, batch, d]`
fn normalise_features(h: Tensor<3>) -> Tensor<3> {
    let rms = (h.clone() * h.clone())
        .mean_dim(2)
        .add_scalar(FEATURE_NORM_EPS)
        .sqrt();
    h / rms
}

impl MlpConfig {
    /// Initial parameters as PyTorch's `nn.Linear` draws them (uniform in ±1/√fan_in for
    /// weights and biases), from a seeded generator so that a run is reproducible.
    pub fn init(&self, seed: u64, device: &Device) -> StackedMlp {
        let mut rng = SplitMix(seed);
        let layers = self
            .sizes
            .windows(2)
            .map(|w| {
                let (i, o) = (w[0], w[1]);
                let bound = 1.0 / (i as f32).sqrt();
                let mut draw = |len: usize| -> Vec<f32> {
                    (0..len).map(|_| (rng.unit() * 2.0 - 1.0) * bound).collect()
                };
                let wv = draw(self.n * i * o);
                let bv = draw(self.n * o);
                (
                    Tensor::from_data(TensorData::new(wv, [self.n, i, o]), device),
                    Tensor::from_data(TensorData::new(bv, [self.n, 1, o]), device),
                )
            })
            .collect();
        StackedMlp {
            cfg: self.clone(),
            layers,
        }
    }
}

/// `n` networks of one shape, parameters stacked along the first dimension.
#[derive(Debug, Clone)]
pub struct StackedMlp {
    pub cfg: MlpConfig,
    /// Per layer: weight `[n, in, out]` and bias `[n, 1, out]`.
    pub layers: Vec<(Tensor<3>, Tensor<3>)>,
}

impl StackedMlp {
    /// # Shapes
    /// * `x`: `[n, batch, in]` → `[n, batch, out]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let pre = self.forward_pre(x);
        self.cfg.output.apply(pre)
    }

    /// The output layer before its activation (the pre-tanh action of an actor).
    ///
    /// # Shapes
    /// * `x`: `[n, batch, in]` → `[n, batch, out]`
    pub fn forward_pre(&self, x: Tensor<3>) -> Tensor<3> {
        let last = self.layers.len() - 1;
        let mut h = x;
        for (k, (w, b)) in self.layers.iter().enumerate() {
            h = h.matmul(w.clone()) + b.clone();
            if k != last {
                h = self.cfg.hidden.apply(h);
                if self.cfg.feature_norm && k + 1 == last {
                    h = normalise_features(h);
                }
            }
        }
        h
    }

    /// Network `agent` of the stack alone, on its own input.
    ///
    /// # Shapes
    /// * `x`: `[1, batch, in]` → `[1, batch, out]`
    pub fn forward_agent(&self, agent: usize, x: Tensor<3>) -> Tensor<3> {
        let last = self.layers.len() - 1;
        let mut h = x;
        for (k, (w, b)) in self.layers.iter().enumerate() {
            h = h.matmul(w.clone().narrow(0, agent, 1)) + b.clone().narrow(0, agent, 1);
            h = if k != last {
                let h = self.cfg.hidden.apply(h);
                if self.cfg.feature_norm && k + 1 == last {
                    normalise_features(h)
                } else {
                    h
                }
            } else {
                self.cfg.output.apply(h)
            };
        }
        h
    }

    /// The output activation of this stack, applied to [`forward_pre`](Self::forward_pre).
    pub fn activate_output(&self, pre: Tensor<3>) -> Tensor<3> {
        self.cfg.output.apply(pre)
    }

    /// A copy whose parameters are autodiff leaves that keep their gradients.
    pub fn tracked(&self) -> StackedMlp {
        StackedMlp {
            cfg: self.cfg.clone(),
            layers: self
                .layers
                .iter()
                .map(|(w, b)| {
                    (
                        w.clone().autodiff().require_grad(),
                        b.clone().autodiff().require_grad(),
                    )
                })
                .collect(),
        }
    }

    /// The parameters in a fixed order: w0, b0, w1, b1, …
    pub fn params(&self) -> Vec<Tensor<3>> {
        self.layers
            .iter()
            .flat_map(|(w, b)| [w.clone(), b.clone()])
            .collect()
    }

    /// How many parameter tensors the stack has: a weight and a bias per layer.
    pub fn param_count(&self) -> usize {
        2 * (self.cfg.sizes.len() - 1)
    }

    /// The parameters moved out, in [`params`](Self::params) order, for an update that
    /// writes them in place; [`set_params`](Self::set_params) puts them back.
    pub fn take_params(&mut self) -> Vec<Tensor<3>> {
        std::mem::take(&mut self.layers)
            .into_iter()
            .flat_map(|(w, b)| [w, b])
            .collect()
    }

    /// Replaces the parameters (in [`params`](Self::params) order).
    pub fn set_params(&mut self, p: Vec<Tensor<3>>) {
        assert_eq!(p.len(), self.param_count(), "parameter count");
        let mut it = p.into_iter();
        self.layers = std::iter::from_fn(|| Some((it.next()?, it.next()?))).collect();
    }

    /// Gradients of a [`tracked`](Self::tracked) copy, plain tensors, in `params` order.
    /// A parameter the loss did not reach gets a zero gradient.
    pub fn grads(&self, grads: &burn::tensor::Gradients) -> Vec<Tensor<3>> {
        self.params()
            .iter()
            .map(|p| {
                p.grad(grads)
                    .unwrap_or_else(|| p.clone().inner().zeros_like())
            })
            .collect()
    }

    /// Scales each network's gradients so that their joint L2 norm (over all its layers) is
    /// at most `max_norm`; networks of the stack are clipped separately. `max_norm` ≤ 0
    /// leaves them alone.
    pub fn clip_grad_norm(grads: Vec<Tensor<3>>, max_norm: f32) -> Vec<Tensor<3>> {
        Self::clip_grad_norm_measured(grads, max_norm).0
    }

    /// [`clip_grad_norm`](Self::clip_grad_norm), also returning the mean over the stack's
    /// networks of each one's gradient norm before clipping (a diagnostic).
    pub fn clip_grad_norm_measured(grads: Vec<Tensor<3>>, max_norm: f32) -> (Vec<Tensor<3>>, f32) {
        if grads.is_empty() {
            return (grads, 0.0);
        }
        // Per network: Σ g² over every parameter, `[n, 1, 1]`.
        let sq = grads
            .iter()
            .map(|g| (g.clone() * g.clone()).sum_dim(2).sum_dim(1))
            .reduce(|a, b| a + b)
            .expect("non-empty");
        let norm = sq.sqrt();
        let norms = tensor_vec(&norm);
        let mean = norms.iter().sum::<f32>() / norms.len().max(1) as f32;
        if max_norm <= 0.0 {
            return (grads, mean);
        }
        let scale = norm
            .add_scalar(1e-6)
            .recip()
            .mul_scalar(max_norm)
            .clamp_max(1.0);
        (grads.into_iter().map(|g| g * scale.clone()).collect(), mean)
    }

    /// `self ← (1 − τ)·self + τ·online`, on plain tensors, one fused loop per parameter,
    /// written into the target's own storage (see [`update_values`]). Returns how many
    /// parameters had to be copied instead (shared storage: the first update after a
    /// target was cloned from its network).
    pub fn soft_update(&mut self, online: &StackedMlp, tau: f32) -> usize {
        let mix = |t: Tensor<3>, o: &Tensor<3>| -> (Tensor<3>, bool) {
            update_values(t, |tv| {
                with_values(o, |ov| {
                    for (a, b) in tv.iter_mut().zip(ov) {
                        *a += tau * (b - *a);
                    }
                })
            })
        };
        let mut copies = 0;
        let layers = std::mem::take(&mut self.layers);
        self.layers = layers
            .into_iter()
            .zip(&online.layers)
            .map(|((w, b), (ow, ob))| {
                let (w, w_in_place) = mix(w, ow);
                let (b, b_in_place) = mix(b, ob);
                copies += usize::from(!w_in_place) + usize::from(!b_in_place);
                (w, b)
            })
            .collect();
        copies
    }

    /// The parameters as bus tensors named `{prefix}.{layer}.w` / `.b`.
    pub fn to_bus(&self, prefix: &str) -> Vec<bus::Tensor> {
        let mut out = Vec::new();
        for (k, (w, b)) in self.layers.iter().enumerate() {
            for (name, t) in [("w", w), ("b", b)] {
                let dims = t.dims();
                out.push(bus::Tensor {
                    name: format!("{prefix}.{k}.{name}"),
                    shape: dims.iter().map(|&d| d as u32).collect(),
                    data: tensor_vec(t),
                });
            }
        }
        if self.cfg.feature_norm {
            out.push(bus::Tensor {
                name: feature_norm_marker(prefix),
                shape: vec![1],
                data: vec![1.0],
            });
        }
        out
    }

    /// Builds a stack of the configured shape from bus tensors named as [`to_bus`] names
    /// them, feature-normalised where they carry the marker. Fails, naming the tensor, if
    /// one is missing or has another shape.
    pub fn from_bus(
        cfg: &MlpConfig,
        tensors: &[bus::Tensor],
        prefix: &str,
        device: &Device,
    ) -> Result<StackedMlp, WeightsError> {
        let layers = layer_tensors(cfg, tensors, prefix)?
            .into_iter()
            .zip(cfg.sizes.windows(2))
            .map(|((w, b), s)| {
                (
                    Tensor::from_data(TensorData::new(w.data.clone(), [cfg.n, s[0], s[1]]), device),
                    Tensor::from_data(TensorData::new(b.data.clone(), [cfg.n, 1, s[1]]), device),
                )
            })
            .collect();
        Ok(StackedMlp {
            cfg: MlpConfig {
                feature_norm: has_feature_norm(tensors, prefix),
                ..cfg.clone()
            },
            layers,
        })
    }
}

/// A weights message that does not fit the networks this build expects.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WeightsError {
    #[error("weights lack tensor `{0}`")]
    Missing(String),
    #[error("tensor `{name}` has shape {got:?}, expected {want:?}")]
    Shape {
        name: String,
        got: Vec<u32>,
        want: Vec<u32>,
    },
    #[error("tensor `{name}`: {why}")]
    Invalid { name: String, why: String },
}

/// The weight and bias tensors of every layer of a `cfg` stack named `{prefix}.{k}.w|b`,
/// each checked against the shape the configuration gives it.
fn layer_tensors<'a>(
    cfg: &MlpConfig,
    tensors: &'a [bus::Tensor],
    prefix: &str,
) -> Result<Vec<(&'a bus::Tensor, &'a bus::Tensor)>, WeightsError> {
    cfg.sizes
        .windows(2)
        .enumerate()
        .map(|(k, s)| {
            Ok((
                find(tensors, &format!("{prefix}.{k}.w"), &[cfg.n, s[0], s[1]])?,
                find(tensors, &format!("{prefix}.{k}.b"), &[cfg.n, 1, s[1]])?,
            ))
        })
        .collect()
}

fn find<'a>(
    tensors: &'a [bus::Tensor],
    name: &str,
    shape: &[usize],
) -> Result<&'a bus::Tensor, WeightsError> {
    let t = tensors
        .iter()
        .find(|t| t.name == name)
        .ok_or_else(|| WeightsError::Missing(name.to_string()))?;
    let want: Vec<u32> = shape.iter().map(|&d| d as u32).collect();
    if t.shape != want || t.data.len() != shape.iter().product::<usize>() {
        return Err(WeightsError::Shape {
            name: name.to_string(),
            got: t.shape.clone(),
            want,
        });
    }
    Ok(t)
}

/// The values of a tensor, row-major.
pub fn tensor_vec<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    with_values(t, <[f32]>::to_vec)
}

/// The values of a tensor, copied out through burn (an autodiff tensor, another backend,
/// a non-contiguous view).
fn copied_values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.clone()
        .inner()
        .into_data()
        .try_into_vec::<f32>()
        .expect("float tensors hold f32")
}

/// `f` on the values of `t`, row-major: a view of its storage where it is a contiguous
/// f32 tensor of the flex backend (no copy), a copy otherwise.
pub fn with_values<const D: usize, R>(t: &Tensor<D>, f: impl FnOnce(&[f32]) -> R) -> R {
    let d = t.clone().into_dispatch();
    if let DispatchTensorKind::Flex(BackendTensor::Float(ft)) = &d.kind
        && ft.dtype() == DType::F32
        && let Some(values) = ft.as_slice::<f32>()
    {
        return f(values);
    }
    f(&copied_values(t))
}

/// `f` on the values of `t`, row-major, written into `t`'s own storage where it holds it
/// alone (a contiguous f32 tensor of the flex backend whose buffer nothing else shares);
/// otherwise on a copy that becomes the returned tensor. The second value says which:
/// true in place. The values `f` sees and leaves are the same either way, so a result
/// never depends on which path was taken.
///
/// Adam and the soft updates go through here: each parameter read out of burn and written
/// back cost two copies of it an update (BENCHMARKS.md, "where the rest goes").
pub fn update_values<const D: usize>(
    t: Tensor<D>,
    f: impl FnOnce(&mut [f32]),
) -> (Tensor<D>, bool) {
    let mut d = t.into_dispatch();
    if let DispatchTensorKind::Flex(BackendTensor::Float(ft)) = &mut d.kind
        && ft.dtype() == DType::F32
        && let Some((start, end)) = ft.layout().contiguous_offsets()
        && let Some(storage) = ft.try_storage_mut::<f32>()
    {
        f(&mut storage[start..end]);
        return (Tensor::from_dispatch(d), true);
    }
    let t = Tensor::<D>::from_dispatch(d);
    let (dims, device) = (t.dims(), t.device());
    let mut values = copied_values(&t);
    f(&mut values);
    (
        Tensor::from_data(TensorData::new(values, dims), &device),
        false,
    )
}

/// Gradients smaller than this in magnitude count as zero in [`Adam::step`], and moments
/// smaller than [`TINY_MOMENT`] are set to zero. Without it, the moments of a weight whose
/// gradient is zero (a dead ReLU, a saturated tanh) decay geometrically into subnormal
/// floats, where x86 arithmetic takes a microcode assist per operation (about 20–40× the
/// loop's cost, measured). After some 100,000 updates a long run's learner spent a quarter
/// of its CPU time in this loop. The step these values would have made is below
/// `lr · 1e-7` (ε = 1e-8 bounds the denominator), so dropping them changes nothing that
/// matters.
pub const TINY_GRAD: f32 = 1e-15;
/// See [`TINY_GRAD`]; `TINY_GRAD²` is this, so `(1 − β2)·g²` stays normal.
pub const TINY_MOMENT: f32 = 1e-30;

/// Adam (Kingma & Ba), PyTorch's defaults (β1 0.9, β2 0.999, ε 1e-8). The moments live in
/// plain vectors and the update is one fused loop per parameter, on the parameter's own
/// storage and a view of its gradient ([`update_values`], [`with_values`]), rather than a
/// dozen elementwise tensor operations: at these sizes that is most of an update's cost
/// (see BENCHMARKS.md). Its state (moments, step count) is part of a checkpoint.
#[derive(Debug, Clone)]
pub struct Adam {
    /// Learning rate.
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// Updates taken so far.
    pub t: u64,
    /// First and second moments, in the order of the parameters, flat.
    pub m: Vec<Vec<f32>>,
    pub v: Vec<Vec<f32>>,
    /// The parameters' shapes.
    dims: Vec<[usize; 3]>,
    /// Parameters this optimiser had to update through a copy since it was made, their
    /// storage being shared (a diagnostic: after a network's first step every update
    /// should be in place; not part of a checkpoint).
    pub copies: u64,
}

impl Adam {
    pub fn new(lr: f32, params: &[Tensor<3>]) -> Adam {
        let dims: Vec<[usize; 3]> = params.iter().map(|p| p.dims()).collect();
        let zeros = || dims.iter().map(|d| vec![0.0; d.iter().product()]).collect();
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
            m: zeros(),
            v: zeros(),
            dims,
            copies: 0,
        }
    }

    /// One update of `net` with `grads` (plain tensors, `params` order), in place where
    /// nothing else holds the parameters (a [`tracked`](StackedMlp::tracked) copy, say).
    pub fn step(&mut self, net: &mut StackedMlp, grads: Vec<Tensor<3>>) {
        let p = self.step_params(net.take_params(), grads);
        net.set_params(p);
    }

    /// One update of `params` (the list [`Adam::new`] was made for) with `grads`; returns
    /// the new parameters (the same storage where `params` held theirs alone).
    pub fn step_params(&mut self, params: Vec<Tensor<3>>, grads: Vec<Tensor<3>>) -> Vec<Tensor<3>> {
        self.t += 1;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        let t = self.t.min(i32::MAX as u64) as i32;
        let c1 = 1.0 - b1.powi(t);
        let c2 = 1.0 - b2.powi(t);
        let step = self.lr / c1;
        let inv_c2 = 1.0 / c2;
        let mut out = Vec::with_capacity(params.len());
        for (k, (p, g)) in params.into_iter().zip(grads).enumerate() {
            let (m, v) = (&mut self.m[k], &mut self.v[k]);
            let (p, in_place) = update_values(p, |p| {
                with_values(&g, |g| {
                    // Zipped, so the loop has no bounds checks and vectorises. Nothing in it
                    // may become subnormal (see `TINY_GRAD`): the selects keep every value
                    // normal or zero.
                    for (((pi, &gi), mi), vi) in
                        p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut())
                    {
                        let gi = if gi.abs() < TINY_GRAD { 0.0 } else { gi };
                        let mn = b1 * *mi + (1.0 - b1) * gi;
                        let vn = b2 * *vi + (1.0 - b2) * gi * gi;
                        *mi = if mn.abs() < TINY_MOMENT { 0.0 } else { mn };
                        *vi = if vn < TINY_MOMENT { 0.0 } else { vn };
                        *pi -= *mi / ((*vi * inv_c2).sqrt() + eps) * step;
                    }
                })
            });
            self.copies += u64::from(!in_place);
            out.push(p);
        }
        out
    }

    /// The moments as bus tensors `{prefix}.m.{k}` / `{prefix}.v.{k}`, for a checkpoint.
    pub fn to_bus(&self, prefix: &str) -> Vec<bus::Tensor> {
        let mut out = Vec::new();
        for (kind, list) in [("m", &self.m), ("v", &self.v)] {
            for (k, t) in list.iter().enumerate() {
                out.push(bus::Tensor {
                    name: format!("{prefix}.{kind}.{k}"),
                    shape: self.dims[k].iter().map(|&d| d as u32).collect(),
                    data: t.clone(),
                });
            }
        }
        out
    }

    /// Restores the moments saved by [`to_bus`](Self::to_bus) for parameters of the same
    /// shapes; `t` is restored separately.
    pub fn load_bus(&mut self, tensors: &[bus::Tensor], prefix: &str) -> Result<(), WeightsError> {
        for kind in ["m", "v"] {
            for k in 0..self.m.len() {
                let t = find(tensors, &format!("{prefix}.{kind}.{k}"), &self.dims[k])?;
                let slot = if kind == "m" {
                    &mut self.m[k]
                } else {
                    &mut self.v[k]
                };
                slot.clone_from(&t.data);
            }
        }
        Ok(())
    }
}

/// A stack of networks evaluated in plain Rust, one agent and one input at a time: what an
/// actor runs at every simulator step, and validation and `usg eval` at every step of every
/// episode. Built from the same bus tensors as [`StackedMlp`].
///
/// Each layer is `y = b + Σ_r h_r·W_r` with the sum taken over the input rows in order, one
/// multiply and one add per term (no fused multiply-add), so every CPU gives the same bits,
/// and the same as the row-by-row loop this replaced. The kernel keeps blocks of 64, 32 or
/// 16 outputs in registers across the whole sum (the output dimension is padded with zero
/// columns to a multiple of 16 for it), and runs with AVX2 where the CPU has it.
#[derive(Debug, Clone)]
pub struct InferenceMlp {
    pub cfg: MlpConfig,
    /// Per layer: weights `[n][in][out_padded]` and biases `[n][out_padded]`, flat.
    layers: Vec<(Vec<f32>, Vec<f32>)>,
    /// Per layer: the output width rounded up to a multiple of [`BLOCK`].
    padded: Vec<usize>,
    /// The widest activation a pass holds (the input or a padded layer output): the
    /// length of each of its two scratch buffers.
    widest: usize,
}

/// The narrowest output block of [`InferenceMlp`]'s kernel.
const BLOCK: usize = 16;

impl InferenceMlp {
    pub fn from_bus(
        cfg: &MlpConfig,
        tensors: &[bus::Tensor],
        prefix: &str,
    ) -> Result<Self, WeightsError> {
        let pairs = layer_tensors(cfg, tensors, prefix)?;
        let mut layers = Vec::with_capacity(pairs.len());
        let mut padded = Vec::with_capacity(pairs.len());
        for (k, (w, b)) in pairs.into_iter().enumerate() {
            let (i, o) = (cfg.sizes[k], cfg.sizes[k + 1]);
            let op = o.div_ceil(BLOCK) * BLOCK;
            let mut wp = vec![0.0; cfg.n * i * op];
            let mut bp = vec![0.0; cfg.n * op];
            for a in 0..cfg.n {
                for r in 0..i {
                    let src = (a * i + r) * o;
                    let dst = (a * i + r) * op;
                    wp[dst..dst + o].copy_from_slice(&w.data[src..src + o]);
                }
                bp[a * op..a * op + o].copy_from_slice(&b.data[a * o..(a + 1) * o]);
            }
            layers.push((wp, bp));
            padded.push(op);
        }
        let widest = padded
            .iter()
            .copied()
            .chain([cfg.sizes[0]])
            .max()
            .unwrap_or(0);
        Ok(InferenceMlp {
            cfg: MlpConfig {
                feature_norm: has_feature_norm(tensors, prefix),
                ..cfg.clone()
            },
            layers,
            padded,
            widest,
        })
    }

    /// Network `agent` applied to one input `x` (`sizes[0]` values); writes `sizes.last()`
    /// values to `out`.
    pub fn forward(&self, agent: usize, x: &[f32], out: &mut [f32]) {
        let widest = self.widest;
        SCRATCH.with(|s| {
            let mut s = s.borrow_mut();
            if s.len() < 2 * widest {
                s.resize(2 * widest, 0.0);
            }
            let (a, b) = s.split_at_mut(widest);
            self.forward_in(agent, x, out, a, &mut b[..widest]);
        });
    }

    fn forward_in(&self, agent: usize, x: &[f32], out: &mut [f32], a: &mut [f32], b: &mut [f32]) {
        let sizes = &self.cfg.sizes;
        let last = self.layers.len() - 1;
        a[..sizes[0]].copy_from_slice(x);
        let (mut h, mut y) = (a, b);
        for (k, (w, bias)) in self.layers.iter().enumerate() {
            let (i, o, op) = (sizes[k], sizes[k + 1], self.padded[k]);
            dense(
                &h[..i],
                &w[agent * i * op..(agent + 1) * i * op],
                &bias[agent * op..(agent + 1) * op],
                &mut y[..op],
            );
            let act = if k == last {
                self.cfg.output
            } else {
                self.cfg.hidden
            };
            for v in &mut y[..o] {
                *v = act.apply_f32(*v);
            }
            if self.cfg.feature_norm && k + 1 == last {
                let ms = y[..o].iter().map(|v| v * v).sum::<f32>() / o as f32;
                let r = (ms + FEATURE_NORM_EPS).sqrt();
                for v in &mut y[..o] {
                    *v /= r;
                }
            }
            std::mem::swap(&mut h, &mut y);
        }
        out.copy_from_slice(&h[..sizes[sizes.len() - 1]]);
    }
}

thread_local! {
    /// [`InferenceMlp::forward`]'s two activation buffers, per thread, so that a forward
    /// pass allocates nothing.
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `y = bias + Σ_r h[r]·w[r]`, `w` row-major `[h.len()][y.len()]`, `y.len()` a multiple of
/// [`BLOCK`]. The AVX2 build of the same code where the CPU has it.
fn dense(h: &[f32], w: &[f32], bias: &[f32], y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked on the line above.
        return unsafe { dense_avx2(h, w, bias, y) };
    }
    dense_blocks(h, w, bias, y)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn dense_avx2(h: &[f32], w: &[f32], bias: &[f32], y: &mut [f32]) {
    dense_blocks(h, w, bias, y)
}

#[inline(always)]
fn dense_blocks(h: &[f32], w: &[f32], bias: &[f32], y: &mut [f32]) {
    let width = y.len();
    let mut j = 0;
    while width - j >= 64 {
        dense_block::<64>(h, w, width, j, bias, y);
        j += 64;
    }
    if width - j >= 32 {
        dense_block::<32>(h, w, width, j, bias, y);
        j += 32;
    }
    if width - j >= BLOCK {
        dense_block::<BLOCK>(h, w, width, j, bias, y);
    }
}

/// Outputs `j..j + B`: `B` accumulators, live in registers through the sum over the rows.
#[inline(always)]
fn dense_block<const B: usize>(
    h: &[f32],
    w: &[f32],
    width: usize,
    j: usize,
    bias: &[f32],
    y: &mut [f32],
) {
    let mut acc = [0.0f32; B];
    acc.copy_from_slice(&bias[j..j + B]);
    for (r, &hr) in h.iter().enumerate() {
        let row = &w[r * width + j..r * width + j + B];
        for (a, &wv) in acc.iter_mut().zip(row) {
            *a += hr * wv;
        }
    }
    y[j..j + B].copy_from_slice(&acc);
}

/// SplitMix64, for weight initialisation.
struct SplitMix(u64);
impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}
