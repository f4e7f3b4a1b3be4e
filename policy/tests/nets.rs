mod common;

use burn::tensor::{Device, Tensor, TensorData};
use usg_bus_schema as bus;
use usg_policy::{
    ACTOR, Act, Adam, InferenceMlp, MlpConfig, StackedMlp, TeamPolicy, actor_config, tensor_vec,
    update_values, with_values,
};

fn input(n: usize, b: usize, d: usize, seed: u32) -> Vec<f32> {
    (0..n * b * d)
        .map(|k| (((k as u32).wrapping_mul(2_654_435_761) ^ seed) % 2000) as f32 / 1000.0 - 1.0)
        .collect()
}

/// The actors' plain-Rust copy, built from the bus message, gives the learner's outputs.
#[test]
fn inference_copy_matches_the_learner() {
    let dev = Device::flex();
    for cfg in [
        actor_config(6, 15, 1),
        actor_config(2, 14, 2),
        MlpConfig {
            n: 3,
            sizes: vec![9, 64, 32, 1],
            hidden: Act::LeakyRelu(0.01),
            output: Act::Softplus,
            feature_norm: false,
        },
    ] {
        let net = cfg.init(7, &dev);
        let (n, i, o) = (cfg.n, cfg.sizes[0], *cfg.sizes.last().unwrap());
        let b = 5;
        let x = input(n, b, i, 3);
        let y = tensor_vec(&net.forward(Tensor::from_data(
            TensorData::new(x.clone(), [n, b, i]),
            &dev,
        )));
        let copy = InferenceMlp::from_bus(&cfg, &net.to_bus("p"), "p").unwrap();
        let mut out = vec![0.0; o];
        let mut worst = 0.0f32;
        for a in 0..n {
            for j in 0..b {
                copy.forward(a, &x[(a * b + j) * i..(a * b + j + 1) * i], &mut out);
                for k in 0..o {
                    worst = worst.max((out[k] - y[(a * b + j) * o + k]).abs());
                }
            }
        }
        assert!(worst < 1e-5, "{cfg:?}: largest difference {worst}");
        // Not all outputs equal: the comparison means something.
        assert!(y.iter().any(|&v| (v - y[0]).abs() > 1e-3));
    }
}

/// The actors' copy gives the same bits as the plain definition, `b + Σ_r h_r·W_r` summed
/// over the rows in order with one multiply and one add per term, whatever the widths (none
/// here is a multiple of the kernel's blocks but the PB-Critic's 128 and 64) and whichever
/// kernel the CPU runs: evaluations are reproducible across machines.
#[test]
fn inference_copy_is_the_plain_sum_bit_for_bit() {
    let dev = Device::flex();
    for cfg in [
        actor_config(6, 19, 1),
        MlpConfig {
            n: 2,
            sizes: vec![120, 128, 64, 1],
            hidden: Act::Relu,
            output: Act::Linear,
            feature_norm: false,
        },
        MlpConfig {
            n: 3,
            sizes: vec![7, 33, 17, 2],
            hidden: Act::LeakyRelu(0.01),
            output: Act::Tanh,
            feature_norm: false,
        },
    ] {
        let net = cfg.init(9, &dev);
        let tensors = net.to_bus("p");
        let copy = InferenceMlp::from_bus(&cfg, &tensors, "p").unwrap();
        let layer = |k: usize, part: &str| -> Vec<f32> {
            let name = format!("p.{k}.{part}");
            tensors
                .iter()
                .find(|t| t.name == name)
                .unwrap()
                .data
                .clone()
        };
        let (i0, last) = (cfg.sizes[0], cfg.sizes.len() - 2);
        let x = input(cfg.n, 4, i0, 17);
        let mut out = vec![0.0; *cfg.sizes.last().unwrap()];
        for a in 0..cfg.n {
            for j in 0..4 {
                let xs = &x[(a * 4 + j) * i0..(a * 4 + j + 1) * i0];
                let mut h = xs.to_vec();
                for k in 0..=last {
                    let (i, o) = (cfg.sizes[k], cfg.sizes[k + 1]);
                    let (w, b) = (layer(k, "w"), layer(k, "b"));
                    let mut y: Vec<f32> = b[a * o..(a + 1) * o].to_vec();
                    for (r, &hr) in h.iter().enumerate() {
                        for c in 0..o {
                            y[c] += hr * w[(a * i + r) * o + c];
                        }
                    }
                    let act = if k == last { cfg.output } else { cfg.hidden };
                    h = y.into_iter().map(|v| act.apply_f32(v)).collect();
                }
                copy.forward(a, xs, &mut out);
                let same = out.iter().zip(&h).all(|(p, q)| p.to_bits() == q.to_bits());
                assert!(same, "{cfg:?} agent {a} input {j}: {out:?} against {h:?}");
            }
        }
    }
}

/// A weights message round-trips through the bus encoding into an identical policy.
#[test]
fn weights_round_trip_over_the_wire() {
    let dev = Device::flex();
    let cfg = actor_config(6, 15, 1);
    let net = cfg.init(1, &dev);
    let w = bus::Weights {
        team: bus::Team::Uav,
        version: 9,
        algo: "maddpg".into(),
        incarnation: 0,
        scenario: String::new(),
        tensors: net.to_bus(ACTOR),
    };
    let bytes = bus::encode_bulk(&bus::Bulk::Weights(w.clone()));
    let back = bus::decode_weights(&bytes).unwrap();
    assert_eq!(back, w);
    let again = StackedMlp::from_bus(&cfg, &back.tensors, ACTOR, &dev).unwrap();
    for (a, b) in net.params().iter().zip(again.params()) {
        assert_eq!(tensor_vec(a), tensor_vec(&b));
    }
    let p = TeamPolicy::from_weights(&back, (6, 15, 1)).unwrap();
    assert_eq!(p.version, 9);
    // A message for another shape is refused, naming the tensor.
    let e = TeamPolicy::from_weights(&back, (6, 14, 1)).unwrap_err();
    assert!(e.to_string().contains("actor.0.w"), "{e}");
    let mut short = back.clone();
    short.tensors.pop();
    let e = TeamPolicy::from_weights(&short, (6, 15, 1)).unwrap_err();
    assert!(e.to_string().contains("lack tensor `actor.2.b`"), "{e}");
}

/// Adam on the stacked parameters fits a regression, each network its own target.
#[test]
fn adam_fits_each_stacked_network() {
    let dev = Device::flex();
    let cfg = MlpConfig {
        n: 2,
        sizes: vec![3, 16, 1],
        hidden: Act::Relu,
        output: Act::Linear,
        feature_norm: false,
    };
    let mut net = cfg.init(5, &dev);
    let mut opt = Adam::new(1e-2, &net.params());
    let b = 64;
    let x = input(2, b, 3, 11);
    // Network 0 learns the sum of its inputs, network 1 minus the first input.
    let mut y = vec![0.0; 2 * b];
    for j in 0..b {
        y[j] = x[j * 3] + x[j * 3 + 1] + x[j * 3 + 2];
        y[b + j] = -x[(b + j) * 3];
    }
    let xt = Tensor::<3>::from_data(TensorData::new(x, [2, b, 3]), &dev);
    let yt = Tensor::<3>::from_data(TensorData::new(y, [2, b, 1]), &dev);
    let loss_of = |net: &StackedMlp| {
        let e = net.forward(xt.clone()) - yt.clone();
        tensor_vec(&(e.clone() * e).mean())[0]
    };
    let first = loss_of(&net);
    for _ in 0..300 {
        let tr = net.tracked();
        let e = tr.forward(xt.clone().autodiff()) - yt.clone().autodiff();
        let grads = (e.clone() * e).mean().backward();
        opt.step(&mut net, tr.grads(&grads));
    }
    let last = loss_of(&net);
    assert_eq!(opt.t, 300);
    assert!(last < first * 0.05, "loss {first} -> {last}");
}

/// A weight whose gradient falls to zero (a dead unit) must not leave subnormal moments:
/// they would slow every later step by an order of magnitude (see `usg_policy::TINY_GRAD`).
/// The parameters still move as Adam moves them while the gradient is non-zero.
#[test]
fn adam_moments_never_go_subnormal() {
    let dev = Device::flex();
    let cfg = MlpConfig {
        n: 1,
        sizes: vec![2, 3],
        hidden: Act::Relu,
        output: Act::Linear,
        feature_norm: false,
    };
    let mut net = cfg.init(3, &dev);
    let mut opt = Adam::new(1e-3, &net.params());
    let grads = |g: f32| -> Vec<Tensor<3>> {
        vec![
            Tensor::from_data(TensorData::new(vec![g; 6], [1, 2, 3]), &dev),
            Tensor::from_data(TensorData::new(vec![g; 3], [1, 1, 3]), &dev),
        ]
    };
    let w0 = tensor_vec(&net.params()[0]);
    opt.step(&mut net, grads(0.5));
    let w1 = tensor_vec(&net.params()[0]);
    // The first Adam step moves every weight by lr against the gradient's sign.
    for (a, b) in w0.iter().zip(&w1) {
        assert!((a - b - 1e-3).abs() < 1e-6, "{a} -> {b}");
    }
    // 2,000 steps at zero gradient take 0.9^t·m far below f32's smallest normal, and
    // 2,000 more at a gradient whose square underflows.
    for k in 0..4000 {
        opt.step(&mut net, grads(if k < 2000 { 0.0 } else { 1e-22 }));
        let bad = opt
            .m
            .iter()
            .chain(&opt.v)
            .flatten()
            .filter(|x| x.is_subnormal())
            .count();
        assert_eq!(bad, 0, "{bad} subnormal moments after step {}", k + 2);
    }
    assert!(tensor_vec(&net.params()[0]).iter().all(|w| w.is_finite()));
}

/// The soft update moves every parameter of a target (each layer's weights and biases)
/// by τ of the way.
#[test]
fn soft_update_is_a_convex_step() {
    let dev = Device::flex();
    let cfg = actor_config(2, 4, 1);
    let mut online = cfg.init(1, &dev);
    online.set_params(common::shifted(online.params()));
    let mut target = cfg.init(2, &dev);
    let before = common::values(&target.params());
    target.soft_update(&online, 0.25);
    let after = common::values(&target.params());
    assert!(
        after.len() >= 6,
        "three layers' weights and biases: {}",
        after.len()
    );
    common::moved_by_tau(
        "actor",
        &before,
        &common::values(&online.params()),
        &after,
        0.25,
        1e-6,
    );
}

/// Gradient clipping scales each network of the stack by its own norm.
#[test]
fn clipping_is_per_network() {
    let dev = Device::flex();
    // Network 0: gradient (3, 4) → norm 5, clipped to 1. Network 1: (0.3, 0.4), left alone.
    let a = Tensor::<3>::from_data(TensorData::new(vec![3.0, 0.3], [2, 1, 1]), &dev);
    let b = Tensor::<3>::from_data(TensorData::new(vec![4.0, 0.4], [2, 1, 1]), &dev);
    let out = StackedMlp::clip_grad_norm(vec![a, b], 1.0);
    let (x, y) = (tensor_vec(&out[0]), tensor_vec(&out[1]));
    assert!(
        (x[0] - 0.6).abs() < 1e-4 && (y[0] - 0.8).abs() < 1e-4,
        "{x:?} {y:?}"
    );
    assert!(
        (x[1] - 0.3).abs() < 1e-5 && (y[1] - 0.4).abs() < 1e-5,
        "{x:?} {y:?}"
    );
}

/// Penultimate normalisation: the marker travels with the tensors, the actors' copy gives
/// the learner's outputs, and the output no longer depends on the scale of the last hidden
/// layer (ReLU is positively homogeneous: its features scale with that layer's weights).
#[test]
fn feature_norm_travels_with_the_weights_and_cancels_the_features_scale() {
    let dev = Device::flex();
    let cfg = MlpConfig {
        feature_norm: true,
        ..actor_config(3, 15, 1)
    };
    let net = cfg.init(4, &dev);
    let tensors = net.to_bus(ACTOR);
    assert!(usg_policy::has_feature_norm(&tensors, ACTOR));
    // Read with the plain configuration, the stacks take the setting from the tensors.
    let plain = actor_config(3, 15, 1);
    let back = StackedMlp::from_bus(&plain, &tensors, ACTOR, &dev).unwrap();
    assert!(back.cfg.feature_norm);
    let copy = InferenceMlp::from_bus(&plain, &tensors, ACTOR).unwrap();
    let (b, d) = (5, 15);
    let x = input(3, b, d, 3);
    let xt = Tensor::<3>::from_data(TensorData::new(x.clone(), [3, b, d]), &dev);
    let y = tensor_vec(&back.forward_pre(xt.clone()));
    let mut out = [0f32; 1];
    for a in 0..3 {
        for j in 0..b {
            copy.forward(a, &x[(a * b + j) * d..(a * b + j + 1) * d], &mut out);
            let want = y[a * b + j].tanh();
            assert!((out[0] - want).abs() < 1e-5, "{} against {want}", out[0]);
        }
    }
    // Scale the last hidden layer by 7: the normalised stack's output stays, the plain
    // stack's moves.
    let scaled = |mut t: Vec<bus::Tensor>| {
        for x in t.iter_mut().filter(|x| x.name.starts_with("actor.1.")) {
            x.data.iter_mut().for_each(|v| *v *= 7.0);
        }
        t
    };
    let big = StackedMlp::from_bus(&plain, &scaled(tensors.clone()), ACTOR, &dev).unwrap();
    let y7 = tensor_vec(&big.forward_pre(xt.clone()));
    for (p, q) in y.iter().zip(&y7) {
        assert!((p - q).abs() < 1e-4 * (1.0 + p.abs()), "{p} against {q}");
    }
    let off: Vec<bus::Tensor> = tensors
        .iter()
        .filter(|t| !t.name.ends_with("feature_norm"))
        .cloned()
        .collect();
    let raw = StackedMlp::from_bus(&plain, &off, ACTOR, &dev).unwrap();
    let raw7 = StackedMlp::from_bus(&plain, &scaled(off), ACTOR, &dev).unwrap();
    assert!(!raw.cfg.feature_norm);
    let (r1, r7) = (
        tensor_vec(&raw.forward_pre(xt.clone())),
        tensor_vec(&raw7.forward_pre(xt)),
    );
    assert!(
        r1.iter().zip(&r7).any(|(p, q)| (p - q).abs() > 1e-2),
        "without the normalisation the scale shows"
    );
}

/// A parameter is written in place where it holds its storage alone and through a copy
/// where it shares it, with the same values either way; the shared original is left as
/// it was; a view that is not contiguous is read in row-major order.
#[test]
fn in_place_and_copied_updates_agree() {
    let dev = Device::flex();
    let values = input(2, 3, 4, 11);
    let a = Tensor::<3>::from_data(TensorData::new(values.clone(), [2, 3, 4]), &dev);
    let b = a.clone();
    let double = |v: &mut [f32]| v.iter_mut().for_each(|x| *x = *x * 2.0 + 1.0);
    let (a2, a_in_place) = update_values(a, double);
    assert!(!a_in_place, "a shared buffer is copied");
    assert_eq!(tensor_vec(&b), values, "the other holder keeps its values");
    let (b2, b_in_place) = update_values(b, double);
    assert!(b_in_place, "a buffer held alone is written in place");
    let want: Vec<f32> = values.iter().map(|x| x * 2.0 + 1.0).collect();
    assert_eq!(tensor_vec(&a2), want);
    assert_eq!(tensor_vec(&b2), want);

    let t = Tensor::<3>::from_data(TensorData::new(values.clone(), [2, 3, 4]), &dev);
    let swapped = t.clone().swap_dims(1, 2);
    let row_major = swapped
        .clone()
        .into_data()
        .try_into_vec::<f32>()
        .expect("f32");
    assert_ne!(row_major, values, "the view is permuted");
    assert_eq!(with_values(&swapped, <[f32]>::to_vec), row_major);
    let (s2, in_place) = update_values(swapped, double);
    assert!(!in_place, "a permuted view is copied");
    let want: Vec<f32> = row_major.iter().map(|x| x * 2.0 + 1.0).collect();
    assert_eq!(tensor_vec(&s2), want);
}
