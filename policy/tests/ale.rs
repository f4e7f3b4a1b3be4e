//! The ALE policy (paper eqs. 21–34): the training copy and the inference copy agree, the
//! gates are gates, closed gates leave the channel alone, and the order of the turns
//! matters.

mod common;

use burn::tensor::Device;
use burn::tensor::{Tensor, TensorData};
use usg_bus_schema as bus;
use usg_policy::ale::{AleHeads, AleInference, AleNet, AleShape, write_channel};
use usg_policy::{TeamPolicy, tensor_vec};

fn shape() -> AleShape {
    AleShape {
        n: 6,
        obs: 19,
        act: 1,
        channel: 8,
        expect: 16,
        env_cols: vec![0, 1, 2, 3, 4, 13, 14],
        pol_cols: vec![5, 6, 7, 8, 9, 10, 11, 12, 15, 16, 17, 18],
        icc: true,
        heads: AleHeads::Evolution,
    }
}

/// The three modes: ACS-ACL's, FRE-CI's (the channel in name only) and FRE-ALE's (the
/// plain head after the turns).
fn modes() -> [AleShape; 3] {
    [
        shape(),
        AleShape {
            icc: false,
            ..shape()
        },
        AleShape {
            heads: AleHeads::Plain,
            ..shape()
        },
    ]
}

/// Deterministic values in [-1, 1).
fn values(seed: u64, len: usize) -> Vec<f32> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn weights(net: &AleNet) -> bus::Weights {
    bus::Weights {
        team: bus::Team::Uav,
        version: 3,
        algo: "acs-acl".into(),
        incarnation: 0,
        scenario: String::new(),
        tensors: net.to_bus("actor"),
    }
}

/// `x` for the burn copy, `[n, B, obs + G]`, from per-row observations and channels.
fn batch(sh: &AleShape, obs: &[Vec<f32>], g: &[Vec<f32>]) -> Vec<f32> {
    let (n, o, w) = (sh.n, sh.obs, sh.channel);
    let b = obs.len();
    let mut x = vec![0f32; n * b * (o + w)];
    for (r, (ob, gr)) in obs.iter().zip(g).enumerate() {
        for i in 0..n {
            let at = (i * b + r) * (o + w);
            x[at..at + o].copy_from_slice(&ob[i * o..(i + 1) * o]);
            x[at + o..at + o + w].copy_from_slice(gr);
        }
    }
    x
}

#[test]
fn the_inference_copy_acts_as_the_training_copy() {
    for sh in modes() {
        inference_acts_as_training(sh);
    }
}

fn inference_acts_as_training(sh: AleShape) {
    let dev = Device::flex();
    let net = AleNet::init(&sh, 7, &dev);
    let p = AleInference::from_bus(&net.to_bus("actor"), "actor", (sh.n, sh.obs, sh.act)).unwrap();
    let b = 5usize;
    let obs: Vec<Vec<f32>> = (0..b)
        .map(|r| values(100 + r as u64, sh.n * sh.obs))
        .collect();
    let g: Vec<Vec<f32>> = (0..b).map(|r| values(200 + r as u64, sh.channel)).collect();
    let x = tensor3(batch(&sh, &obs, &g), [sh.n, b, sh.obs + sh.channel], &dev);
    let (pre, g_out) = net.forward_pre(x);
    let act = tensor_vec(&net.activate_output(pre));
    let g_out = tensor_vec(&g_out);
    for r in 0..b {
        let mut gi = g[r].clone();
        let mut out = vec![0f32; sh.n * sh.act];
        p.act(&obs[r], &mut gi, &mut out);
        for i in 0..sh.n {
            let want = act[i * b + r];
            assert!(
                (out[i] - want).abs() < 1e-5,
                "{:?}, icc {}: row {r} agent {i}: {} vs {want}",
                sh.heads,
                sh.icc,
                out[i]
            );
        }
        for (k, (a, w)) in gi
            .iter()
            .zip(&g_out[r * sh.channel..(r + 1) * sh.channel])
            .enumerate()
        {
            assert!((a - w).abs() < 1e-5, "row {r} channel {k}: {a} vs {w}");
        }
    }
    // The team policy an actor builds from the weights message is the same policy.
    let team = TeamPolicy::from_weights(&weights(&net), (sh.n, sh.obs, sh.act)).unwrap();
    assert_eq!(team.channel(), sh.channel);
    assert_eq!(p.shape, sh, "the mode travels with the weights");
    let (mut g1, mut g2) = (g[0].clone(), g[0].clone());
    let (mut a1, mut a2) = (vec![0f32; sh.n], vec![0f32; sh.n]);
    team.act_channel(&obs[0], &mut g1, &mut a1);
    p.act(&obs[0], &mut g2, &mut a2);
    assert_eq!((a1, g1), (a2, g2));
}

#[test]
fn gates_stay_within_zero_and_one_and_the_channel_within_its_bounds() {
    let sh = shape();
    let dev = Device::flex();
    let mut net = AleNet::init(&sh, 11, &dev);
    // Large weights drive every gate towards its ends.
    let big: Vec<_> = net
        .params()
        .into_iter()
        .map(|t| t.mul_scalar(25.0))
        .collect();
    net.set_params(big);
    let p = AleInference::from_bus(&net.to_bus("actor"), "actor", (sh.n, sh.obs, sh.act)).unwrap();
    for seed in 0..20 {
        let obs = values(seed, sh.n * sh.obs);
        let mut g = values(seed + 50, sh.channel);
        let mut out = vec![0f32; sh.n];
        let t = p.trace(&obs, &mut g, &mut out);
        for (name, v) in [
            ("read", &t.read_gate),
            ("open", &t.open),
            ("prohibit", &t.prohibit),
        ] {
            assert_eq!(v.len(), sh.n * sh.channel);
            assert!(
                v.iter().all(|x| (0.0..=1.0).contains(x)),
                "{name} gate out of [0, 1]: {v:?}"
            );
        }
        assert!(t.write.iter().chain(&g).all(|x| (-1.0..=1.0).contains(x)));
        assert!(out.iter().all(|a| (-1.0..=1.0).contains(a)));
        // Re_i = ϑ_i ⊙ g: a read never exceeds what the channel holds.
        assert!(t.read.iter().all(|x| x.abs() <= 1.0));
    }
}

#[test]
fn an_open_gate_of_zero_and_a_prohibit_gate_of_one_leave_the_channel_unchanged() {
    // The write rule itself.
    let mut g = vec![0.3, -0.7, 0.9];
    write_channel(&[1.0, -1.0, 0.5], &[0.0; 3], &[1.0; 3], &mut g);
    assert_eq!(g, vec![0.3, -0.7, 0.9]);
    write_channel(&[1.0, -1.0, 0.5], &[1.0; 3], &[0.0; 3], &mut g);
    assert_eq!(g, vec![1.0, -1.0, 0.5]);
    // Through the networks: κ_o's output layer pinned shut, κ_p's wide open.
    let sh = shape();
    let dev = Device::flex();
    let net = AleNet::init(&sh, 5, &dev);
    let mut t = net.to_bus("actor");
    for x in t.iter_mut() {
        let (ko, kp) = (
            x.name.starts_with("actor.ko."),
            x.name.starts_with("actor.kp."),
        );
        if ko || kp {
            let bias = x.name.ends_with(".b");
            for v in x.data.iter_mut() {
                *v = match (bias, ko) {
                    (false, _) => 0.0,
                    (true, true) => -200.0,
                    (true, false) => 200.0,
                };
            }
        }
    }
    let p = AleInference::from_bus(&t, "actor", (sh.n, sh.obs, sh.act)).unwrap();
    let g0 = values(3, sh.channel);
    let mut g = g0.clone();
    let mut out = vec![0f32; sh.n];
    let trace = p.trace(&values(4, sh.n * sh.obs), &mut g, &mut out);
    assert_eq!(g, g0, "the channel moved");
    assert!(trace.open.iter().all(|&x| x == 0.0) && trace.prohibit.iter().all(|&x| x == 1.0));
    // Every agent then reads the same channel.
    let w = sh.channel;
    for i in 1..sh.n {
        assert_eq!(trace.write[i * w..(i + 1) * w], g0[..]);
    }
    // The burn copy agrees.
    let shut = AleNet::from_bus(&sh, &t, "actor", &dev).unwrap();
    let x = tensor3(
        batch(&sh, &[values(4, sh.n * sh.obs)], &[g0.clone()]),
        [sh.n, 1, sh.obs + w],
        &dev,
    );
    let (_, g_out) = shut.forward_pre(x);
    assert_eq!(tensor_vec(&g_out), g0);
}

#[test]
fn the_order_of_the_turns_matters_to_the_channel() {
    let sh = shape();
    let dev = Device::flex();
    let net = AleNet::init(&sh, 9, &dev);
    let t = net.to_bus("actor");
    // The same team with agents 0 and 1 swapped: their parameters and their observations.
    let mut swapped = t.clone();
    for x in swapped.iter_mut().filter(|x| x.shape.len() == 3) {
        let per = x.data.len() / sh.n;
        let (a, b) = x.data.split_at_mut(per);
        a.swap_with_slice(&mut b[..per]);
    }
    let (n, o) = (sh.n, sh.obs);
    let obs = values(21, n * o);
    let mut obs_sw = obs.clone();
    obs_sw[..o].copy_from_slice(&obs[o..2 * o]);
    obs_sw[o..2 * o].copy_from_slice(&obs[..o]);
    let p = AleInference::from_bus(&t, "actor", (n, o, sh.act)).unwrap();
    let q = AleInference::from_bus(&swapped, "actor", (n, o, sh.act)).unwrap();
    let g0 = values(22, sh.channel);
    let (mut g1, mut g2) = (g0.clone(), g0.clone());
    let (mut a1, mut a2) = (vec![0f32; n], vec![0f32; n]);
    p.act(&obs, &mut g1, &mut a1);
    q.act(&obs_sw, &mut g2, &mut a2);
    let diff: f32 = g1.iter().zip(&g2).map(|(a, b)| (a - b).abs()).sum();
    assert!(diff > 1e-3, "the same channel whoever writes first: {g1:?}");
    // Without a channel the swap would only permute the actions; with it the later
    // agents read something else.
    assert_ne!((a1[0], a1[1]), (a2[1], a2[0]));
}

/// Agent `i`'s action and the channel after one decision of `p`.
fn decide(p: &AleInference, obs: &[f32], g: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let mut g = g.to_vec();
    let mut out = vec![0f32; p.shape.n * p.shape.act];
    p.act(obs, &mut g, &mut out);
    (out, g)
}

/// FRE-CI: the channel exists in name only. No agent's action depends on what another
/// agent observes or on the channel it is handed, and nothing is left in the channel, in
/// the inference copy and in the burn copy.
#[test]
fn fre_ci_agents_neither_read_nor_write_the_channel() {
    let sh = modes()[1].clone();
    let dev = Device::flex();
    let net = AleNet::init(&sh, 13, &dev);
    let p = AleInference::from_bus(&net.to_bus("actor"), "actor", (sh.n, sh.obs, sh.act)).unwrap();
    let (n, o) = (sh.n, sh.obs);
    let obs = values(31, n * o);
    let (a, g_after) = decide(&p, &obs, &values(32, sh.channel));
    assert!(g_after.iter().all(|&v| v == 0.0), "written: {g_after:?}");
    // Another channel handed in: the same actions.
    let (a2, _) = decide(&p, &obs, &values(33, sh.channel));
    assert_eq!(a, a2, "an agent read the channel");
    // Agent 0 sees something else: only agent 0's action moves.
    let mut other = obs.clone();
    other[..o].copy_from_slice(&values(34, o));
    let (a3, _) = decide(&p, &other, &values(32, sh.channel));
    assert_ne!(a3[0], a[0]);
    assert_eq!(a3[1..], a[1..], "agent 0's observation reached the others");
    let x = tensor3(
        batch(&sh, &[obs], &[values(32, sh.channel)]),
        [n, 1, o + sh.channel],
        &dev,
    );
    let (_, g_out) = net.forward_pre(x);
    assert!(tensor_vec(&g_out).iter().all(|&v| v == 0.0));
}

/// FRE-ALE: the members take their turns on the channel as in ACS-ACL (what they write
/// moves it, and a later agent acts on what an earlier one saw), and the plain head acts.
#[test]
fn fre_ale_members_write_the_channel_and_later_agents_act_on_it() {
    let sh = modes()[2].clone();
    let dev = Device::flex();
    let net = AleNet::init(&sh, 17, &dev);
    let t = net.to_bus("actor");
    assert!(t.iter().any(|x| x.name == "actor.act.0.w"));
    assert!(!t.iter().any(|x| x.name.starts_with("actor.bal.")));
    let p = AleInference::from_bus(&t, "actor", (sh.n, sh.obs, sh.act)).unwrap();
    let (n, o) = (sh.n, sh.obs);
    let obs = values(41, n * o);
    let g0 = values(42, sh.channel);
    let (a, g_after) = decide(&p, &obs, &g0);
    let moved: f32 = g_after.iter().zip(&g0).map(|(x, y)| (x - y).abs()).sum();
    assert!(moved > 1e-3, "nothing written: {g_after:?}");
    // Agent 0 sees something else: the last agent, whose own observation is the same,
    // acts otherwise, through the channel alone.
    let mut other = obs.clone();
    other[..o].copy_from_slice(&values(43, o));
    let (a2, _) = decide(&p, &other, &g0);
    assert_ne!(
        a2[n - 1],
        a[n - 1],
        "agent 0's turn did not reach agent {}",
        n - 1
    );
}

#[test]
fn a_mode_tensor_that_does_not_fit_is_refused_by_name() {
    let sh = modes()[1].clone();
    let net = AleNet::init(&sh, 1, &Device::flex());
    let mut t = net.to_bus("actor");
    let m = t.iter_mut().find(|x| x.name == "actor.mode").unwrap();
    m.data[0] = 0.5;
    let e = AleInference::from_bus(&t, "actor", (sh.n, sh.obs, sh.act)).unwrap_err();
    assert!(e.to_string().contains("actor.mode"), "{e}");
    // ACS-ACL's weights carry no mode tensor, and read as the full policy.
    let full = AleNet::init(&shape(), 1, &Device::flex()).to_bus("actor");
    assert!(!full.iter().any(|x| x.name == "actor.mode"));
}

#[test]
fn weights_that_do_not_fit_are_refused_with_the_tensor_named() {
    let sh = shape();
    let net = AleNet::init(&sh, 1, &Device::flex());
    let mut t = net.to_bus("actor");
    t.retain(|x| x.name != "actor.cols");
    let w = bus::Weights {
        tensors: t,
        ..weights(&net)
    };
    // Without its split the stack reads as a plain actor, which it is not.
    let e = TeamPolicy::from_weights(&w, (sh.n, sh.obs, sh.act)).unwrap_err();
    assert!(e.to_string().contains("actor.0.w"), "{e}");
    let mut t = net.to_bus("actor");
    let cols = t.iter_mut().find(|x| x.name == "actor.cols").unwrap();
    cols.data[2] = 99.0;
    let e = AleInference::from_bus(&t, "actor", (sh.n, sh.obs, sh.act)).unwrap_err();
    assert!(e.to_string().contains("actor.cols"), "{e}");
    let mut t = net.to_bus("actor");
    t.retain(|x| x.name != "actor.pol.1.w");
    let e = AleInference::from_bus(&t, "actor", (sh.n, sh.obs, sh.act)).unwrap_err();
    assert!(e.to_string().contains("actor.pol.1.w"), "{e}");
    // Another observation width.
    let e = TeamPolicy::from_weights(&weights(&net), (sh.n, sh.obs + 1, sh.act)).unwrap_err();
    assert!(e.to_string().contains("actor.z.0.w"), "{e}");
}

fn tensor3(v: Vec<f32>, dims: [usize; 3], device: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v, dims), device)
}

/// The ALE policy's soft update moves every parameter of every one of its networks
/// (encoder, gates, M_env, M_pol, P_bal) by τ of the way, in each of the three modes.
#[test]
fn the_soft_update_moves_every_ale_parameter_by_tau() {
    let dev = Device::flex();
    for sh in modes() {
        let mut online = AleNet::init(&sh, 1, &dev);
        online.set_params(common::shifted(online.params()));
        let mut target = AleNet::init(&sh, 2, &dev);
        let before = common::values(&target.params());
        target.soft_update(&online, 0.25);
        let after = common::values(&target.params());
        assert!(
            after.len() >= 10,
            "several networks: {} tensors",
            after.len()
        );
        let what = format!("{sh:?}");
        common::moved_by_tau(
            &what,
            &before,
            &common::values(&online.params()),
            &after,
            0.25,
            1e-5,
        );
    }
}
