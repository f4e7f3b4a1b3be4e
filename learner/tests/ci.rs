//! The CI mechanism's learning side: R_CI as eqs. 16–18 and Table 1 give it, B's
//! attenuation, and μ_CI fitted to the interaction history.

use burn::tensor::Device;
use usg_bus_schema::{CI_FEATURES, CiRecord};
use usg_learner::ci::{CiConfig, CiLearner};

fn record(uav: u16, x: f32, answered: bool, gain: f64, window: (f64, u32)) -> CiRecord {
    CiRecord {
        env: 0,
        episode: 1,
        request: 0,
        uavs: vec![uav],
        features: vec![vec![x; CI_FEATURES]],
        explored: false,
        answered,
        info_gain_m: gain,
        window_reward: window.0,
        window_steps: window.1,
    }
}

#[test]
fn r_ci_follows_eqs_16_to_18_with_table_1() {
    let mut ci = CiLearner::new(CiConfig::default(), 6, 0, &Device::flex());
    for _ in 0..200 {
        ci.observe_episode(0.5);
    }
    assert!((ci.baseline - 0.5).abs() < 1e-9);
    // 30 m of error removed; 200 steps at 0.8 a step against a baseline of 0.5.
    let w = ci.reward(&record(0, 0.0, true, 30.0, (160.0, 200)));
    assert!((w.e_v - 30.0).abs() < 1e-9);
    assert!((w.e_e - 60.0).abs() < 1e-9);
    assert_eq!(w.b_k, 2600.0);
    assert!((w.r_in - (0.16 * 30.0 + 2600.0)).abs() < 1e-9);
    assert!((w.r_st - 0.22 * 60.0).abs() < 1e-9);
    assert!((w.r_ci - (0.3 * w.r_in + 0.7 * w.r_st)).abs() < 1e-9);
    // Unanswered: nothing learned, nothing gained, only B.
    let u = ci.reward(&record(0, 0.0, false, 30.0, (160.0, 200)));
    assert_eq!((u.e_v, u.e_e), (0.0, 0.0));
    assert!((u.r_ci - 0.3 * 2600.0).abs() < 1e-9);
    // B attenuates by 1e-4 per answered interaction and is spent after 10,000.
    for _ in 0..5000 {
        ci.add(&record(0, 0.0, true, 0.0, (0.0, 0)));
    }
    assert!((ci.reward(&record(0, 0.0, false, 0.0, (0.0, 0))).b_k - 1300.0).abs() < 1e-6);
    for _ in 0..6000 {
        ci.add(&record(0, 0.0, false, 0.0, (0.0, 0)));
    }
    assert_eq!(
        ci.interactions, 5000,
        "unanswered requests do not attenuate B"
    );
    for _ in 0..5000 {
        ci.add(&record(0, 0.0, true, 0.0, (0.0, 0)));
    }
    assert_eq!(ci.reward(&record(0, 0.0, false, 0.0, (0.0, 0))).b_k, 0.0);
}

/// Where asking has paid (a situation whose answers removed much error) μ_CI learns a
/// higher value than where it has not, per UAV.
#[test]
fn mu_ci_learns_the_value_of_asking_from_the_history() {
    let cfg = CiConfig {
        b: 0.0,
        value_scale: 10.0,
        lr: 3e-3,
        ..CiConfig::default()
    };
    let mut ci = CiLearner::new(cfg, 6, 1, &Device::flex());
    // UAV 2 in situation 0.9 gained 250 m (R_CI = 0.3·0.16·250 = 12); in situation 0.1,
    // 0 m. UAV 4 the other way round.
    for k in 0..400 {
        let (a, b) = if k % 2 == 0 { (0.9, 250.0) } else { (0.1, 0.0) };
        ci.add(&record(2, a, true, b, (0.0, 0)));
        ci.add(&record(4, a, true, 250.0 - b, (0.0, 0)));
        ci.update();
    }
    let v = |i: usize, x: f32| ci.value(i, &[x; CI_FEATURES]);
    assert!((v(2, 0.9) - 12.0).abs() < 2.5, "{}", v(2, 0.9));
    assert!(v(2, 0.1) < 2.0, "{}", v(2, 0.1));
    assert!((v(4, 0.1) - 12.0).abs() < 2.5, "{}", v(4, 0.1));
    assert!(v(4, 0.9) < 2.0, "{}", v(4, 0.9));
    // What a checkpoint holds brings the same values back.
    let (t, c) = ci.state();
    let mut back = CiLearner::new(cfg, 6, 99, &Device::flex());
    back.load_state(&t, &c).unwrap();
    assert_eq!(back.value(2, &[0.9; CI_FEATURES]), v(2, 0.9));
    assert_eq!(
        (back.interactions, back.updates),
        (ci.interactions, ci.updates)
    );
    // And the weights the actors get compute them too.
    let p = usg_policy::CiPolicy::from_weights(&ci.weights(7), 6).unwrap();
    assert!((p.value(2, &[0.9; CI_FEATURES]) - v(2, 0.9)).abs() < 1e-3);
    assert_eq!(
        (p.version, p.request_cost, p.explore),
        (7, 1.0, 0.05f32 as f64)
    );
}
