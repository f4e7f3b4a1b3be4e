//! The CI mechanism's learning side: R_CI as eqs. 16–18 and Table 1 give it, B's
//! attenuation, μ_CI fitted to the interaction history, and asking that μ_CI decides once
//! B has faded.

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
    // B fades by Table 1's weight-adjusting factor 0.96 once every η·N = 1e-4 · 60,000 =
    // 6 answered interactions; unanswered requests do not attenuate it.
    for _ in 0..6 {
        ci.add(&record(0, 0.0, true, 0.0, (0.0, 0)));
    }
    let b = |ci: &CiLearner| ci.reward(&record(0, 0.0, false, 0.0, (0.0, 0))).b_k;
    assert!((b(&ci) - 2600.0 * 0.96).abs() < 1e-9, "{}", b(&ci));
    for _ in 0..6000 {
        ci.add(&record(0, 0.0, false, 0.0, (0.0, 0)));
    }
    assert_eq!(ci.interactions, 6, "unanswered requests do not attenuate B");
    for _ in 0..594 {
        ci.add(&record(0, 0.0, true, 0.0, (0.0, 0)));
    }
    assert!(
        (b(&ci) - 2600.0 * 0.96f64.powi(100)).abs() < 1e-9,
        "{}",
        b(&ci)
    );
    // σ·B is under the default request cost of 1 from about the 980th interaction on.
    let cfg = CiConfig::default();
    assert!(cfg.sigma * cfg.b_k(975) > 1.0 && cfg.sigma * cfg.b_k(985) < 1.0);
    // The linear schedule of earlier run folders, where a config names it.
    let linear = CiConfig {
        attenuation: Some(1e-4),
        ..CiConfig::default()
    };
    assert!((linear.b_k(5000) - 1300.0).abs() < 1e-6);
    assert_eq!(linear.b_k(10_000), 0.0);
    let text = toml::to_string(&CiConfig::default()).unwrap();
    assert!(!text.contains("attenuation ="), "{text}");
    let old: CiConfig = toml::from_str("attenuation = 0.0001").unwrap();
    assert_eq!(old.attenuation, Some(1e-4));
    assert!(
        CiConfig {
            weight_adjust: 1.5,
            ..cfg
        }
        .validate()
        .is_err()
    );
}

/// While B is large every UAV asks everywhere, as a fixed schedule would; once B has faded
/// μ_CI decides: a UAV whose answers never brought anything stops asking, and one whose
/// answers paid in one situation asks there and not elsewhere. The decision is the actors'
/// (`CiPolicy::asks` on the weights they receive).
#[test]
fn once_b_fades_mu_ci_asks_only_where_asking_paid() {
    // Outputs in units of 10 R_CI (the default is 100): finer near the request cost, so
    // that the test's 2,000 updates fit "nothing" well under it.
    let cfg = CiConfig {
        value_scale: 10.0,
        ..CiConfig::default()
    };
    let mut ci = CiLearner::new(cfg, 6, 3, &Device::flex());
    let asks = |ci: &CiLearner, i: usize, x: f32| {
        let p = usg_policy::CiPolicy::from_weights(&ci.weights(1), 6).unwrap();
        p.asks(i, &[x; CI_FEATURES])
    };
    // UAV 1's answers in situation 0.9 removed 250 m of error (earned R_CI = 0.3 · 0.16 ·
    // 250 = 12), in situation 0.1 none; UAV 3's answers never removed any.
    let feed = |ci: &mut CiLearner, n: usize| {
        for k in 0..n {
            let (x, gain) = if k % 2 == 0 { (0.9, 250.0) } else { (0.1, 0.0) };
            ci.add(&record(1, x, true, gain, (0.0, 0)));
            ci.add(&record(3, x, true, 0.0, (0.0, 0)));
            ci.update();
        }
    };
    feed(&mut ci, 150);
    assert!(ci.interactions == 300 && ci.cfg.sigma * ci.cfg.b_k(300) > 100.0);
    for (i, x) in [(1, 0.9), (1, 0.1), (3, 0.9), (3, 0.1)] {
        assert!(asks(&ci, i, x), "B large: UAV {i} asks in situation {x}");
    }
    feed(&mut ci, 1850);
    assert!(ci.cfg.sigma * ci.cfg.b_k(ci.interactions) < 1e-3);
    for (i, x, want, what) in [
        (1, 0.9, true, "UAV 1 asks where it paid"),
        (1, 0.1, false, "UAV 1 stops where it did not"),
        (3, 0.9, false, "UAV 3 stops asking"),
        (3, 0.1, false, "UAV 3 stops asking"),
    ] {
        let v = ci.value(i, &[x; CI_FEATURES]);
        assert_eq!(asks(&ci, i, x), want, "{what} (situation {x}): value {v}");
    }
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
