//! Behaviour of the simulator: kinematics, bounds, determinism, sensing, locks, rewards.

use std::f64::consts::PI;
use usg_sim::eval::{PolicySpec, run_episode, run_episode_with};
use usg_sim::policy::{
    EvaderParams, ScriptedEvader, ScriptedSearcher, UavPolicy, UgvPolicy, intercept_time,
};
use usg_sim::world::{V2, integrate_unicycle};
use usg_sim::{BatchEnv, Scenario, Vehicle, World};

fn veh(x: f64, y: f64, heading: f64, speed: f64) -> Vehicle {
    Vehicle {
        pos: V2::new(x, y),
        heading,
        speed,
        turn_rate: 0.0,
    }
}

/// Eq. (1) integrated with many small RK4 steps.
fn rk4(v: Vehicle, dt: f64) -> Vehicle {
    let n = 1000;
    let h = dt / n as f64;
    let (mut x, mut y, mut p) = (v.pos.x, v.pos.y, v.heading);
    let f = |p: f64| (v.speed * p.cos(), v.speed * p.sin(), v.turn_rate);
    for _ in 0..n {
        let k1 = f(p);
        let k2 = f(p + 0.5 * h * k1.2);
        let k3 = f(p + 0.5 * h * k2.2);
        let k4 = f(p + h * k3.2);
        x += h / 6.0 * (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0);
        y += h / 6.0 * (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1);
        p += h / 6.0 * (k1.2 + 2.0 * k2.2 + 2.0 * k3.2 + k4.2);
    }
    Vehicle {
        pos: V2::new(x, y),
        heading: p,
        ..v
    }
}

#[test]
fn one_step_matches_eq_1() {
    for &(heading, w) in &[(0.3, 3.0), (-2.0, -1.7), (1.0, 0.0), (3.1, 0.5)] {
        let mut v = Vehicle {
            turn_rate: w,
            ..veh(10.0, 20.0, heading, 8.6)
        };
        let expect = rk4(v, 0.1);
        integrate_unicycle(&mut v, 0.1);
        assert!(
            (v.pos - expect.pos).norm() < 1e-9,
            "{:?} vs {:?}",
            v.pos,
            expect.pos
        );
        let dh = (v.heading - expect.heading).rem_euclid(2.0 * PI);
        assert!(dh < 1e-9 || 2.0 * PI - dh < 1e-9);
    }
}

#[test]
fn a_full_turn_at_the_bound_closes_the_circle() {
    // At 3 rad/s a full circle takes 2π/3 s; with dt chosen to divide it evenly the
    // vehicle comes back to its start, having stayed on a circle of radius v/ω.
    let n = 100;
    let dt = 2.0 * PI / 3.0 / n as f64;
    let mut v = Vehicle {
        turn_rate: 3.0,
        ..veh(50.0, 50.0, 0.0, 8.6)
    };
    let centre = V2::new(50.0, 50.0 + 8.6 / 3.0);
    for _ in 0..n {
        integrate_unicycle(&mut v, dt);
        assert!(((v.pos - centre).norm() - 8.6 / 3.0).abs() < 1e-9);
    }
    assert!((v.pos - V2::new(50.0, 50.0)).norm() < 1e-9);
}

#[test]
fn actions_are_bounded_and_non_finite_values_count_as_zero() {
    let sc = Scenario::resolve("1").unwrap();
    let mut w = World::new(&sc, 3);
    let before: Vec<Vehicle> = w.uavs().to_vec();
    let mut ua = vec![5.0f32; 6];
    ua[1] = f32::NAN;
    ua[2] = -f32::INFINITY;
    let ga = [f32::NAN, 9.0, -9.0, -9.0];
    w.step(&ua, &ga);
    let u = w.uavs();
    assert_eq!(u[0].turn_rate, 3.0);
    assert_eq!(u[1].turn_rate, 0.0);
    assert_eq!(u[2].turn_rate, 0.0);
    for (a, b) in before.iter().zip(u) {
        assert_eq!(b.speed, 8.6, "UAV speed is constant");
        assert!(a.pos.x.is_finite() && b.pos.x.is_finite());
    }
    let g = w.ugvs();
    assert_eq!(g[0].turn_rate, 0.0);
    assert!((g[0].speed - 9.2).abs() < 1e-12);
    assert_eq!(g[1].turn_rate, -1.8);
    assert_eq!(g[1].speed, 0.0);
    assert!(w.uav_obs().iter().chain(w.ugv_obs()).all(|x| x.is_finite()));
}

#[test]
fn turn_and_speed_bounds_hold_over_a_random_episode() {
    let sc = Scenario::resolve("1").unwrap();
    let mut w = World::new(&sc, 11);
    let mut rng = usg_sim::rng::Rng::new(5, 5);
    let dt = sc.episode.dt;
    while !w.done() {
        let prev: Vec<Vehicle> = w.uavs().iter().chain(w.ugvs()).copied().collect();
        let ua: Vec<f32> = (0..6).map(|_| 3.0 * rng.symmetric_f32()).collect();
        let ga: Vec<f32> = (0..4).map(|_| 3.0 * rng.symmetric_f32()).collect();
        w.step(&ua, &ga);
        let walls: Vec<bool> = w.uav_wall().to_vec();
        for (k, (a, b)) in prev.iter().zip(w.uavs().iter().chain(w.ugvs())).enumerate() {
            let bound = if k < 6 { 3.0 } else { 1.8 };
            assert!(b.turn_rate.abs() <= bound + 1e-12);
            assert!(b.pos.x >= 0.0 && b.pos.x <= sc.arena.width);
            assert!(b.pos.y >= 0.0 && b.pos.y <= sc.arena.height);
            if k < 6 && !walls[k] {
                let mut dh = (b.heading - a.heading).rem_euclid(2.0 * PI);
                if dh > PI {
                    dh = 2.0 * PI - dh;
                }
                assert!(dh <= bound * dt + 1e-9, "heading jumped {dh}");
                let step = (b.pos - a.pos).norm();
                assert!(step <= 8.6 * dt + 1e-9);
            }
            if k >= 6 {
                assert!(b.speed >= 0.0 && b.speed <= 9.2 + 1e-12);
            }
        }
        assert!(
            w.uav_obs()
                .iter()
                .chain(w.ugv_obs())
                .all(|x| x.is_finite() && x.abs() <= usg_sim::OBS_BOUND + 1e-6)
        );
        assert!(
            w.member_reward()
                .iter()
                .chain(w.ugv_reward())
                .all(|x| x.is_finite())
        );
    }
}

/// `RewardConfig::step_bound` bounds every step's team, member and UGV reward, with the
/// built-in rewards and with the potential-based terms on, over scripted and random play.
#[test]
fn every_step_reward_is_within_the_reward_configs_bound() {
    let mut shaped = Scenario::resolve("1").unwrap();
    shaped.reward.lock_potential = 50.0;
    shaped.reward.team_worse_progress = 50.0;
    for sc in [
        Scenario::resolve("1").unwrap(),
        Scenario::resolve("2").unwrap(),
        shaped,
    ] {
        let bound = sc.reward.step_bound(sc.uav.count);
        assert!(bound.is_finite() && bound > 0.0);
        let mut worst = 0f64;
        for seed in 0..3u64 {
            let mut w = World::new(&sc, seed);
            let mut u = ScriptedSearcher::default();
            let mut g = ScriptedEvader::new(seed, 2, EvaderParams::default());
            let mut rng = usg_sim::rng::Rng::new(seed, 9);
            let mut ua = vec![0f32; sc.uav.count * usg_sim::UAV_ACT_DIM];
            let mut ga = vec![0f32; sc.ugv.count * usg_sim::UGV_ACT_DIM];
            u.reset(&w);
            g.reset(&w);
            while !w.done() {
                if seed == 2 {
                    ua.iter_mut().for_each(|a| *a = rng.symmetric_f32());
                } else {
                    u.act(&w, w.uav_obs(), &mut ua);
                }
                g.act(&w, w.ugv_obs(), &mut ga);
                let info = w.step(&ua, &ga);
                for &r in std::iter::once(&info.team_reward)
                    .chain(w.member_reward())
                    .chain(w.ugv_reward())
                {
                    worst = worst.max(f64::from(r).abs());
                }
            }
        }
        assert!(
            worst <= bound * (1.0 + 1e-6),
            "{}: a step paid {worst}, the bound is {bound}",
            sc.name
        );
        assert!(worst > 0.0, "{}: no reward at all", sc.name);
    }
}

#[test]
fn an_episode_is_deterministic_for_its_seed() {
    let sc = Scenario::resolve("2").unwrap();
    let trace = |seed: u64| {
        let mut u = ScriptedSearcher::default();
        let mut g = ScriptedEvader::new(seed, 2, EvaderParams::default());
        let mut xs = Vec::new();
        let out = run_episode_with(&sc, seed, &mut u, &mut g, |w, _| {
            xs.push(w.uavs()[0].pos.x);
            xs.push(w.ugvs()[1].pos.y);
        });
        (out, xs)
    };
    let (a, xa) = trace(42);
    let (b, xb) = trace(42);
    let (c, xc) = trace(43);
    assert_eq!(a, b);
    assert_eq!(xa, xb);
    assert_ne!(xa, xc);
    assert_ne!(a.team_reward, c.team_reward);
    for spec in [PolicySpec::Random, PolicySpec::Scripted] {
        assert_eq!(
            run_episode(&sc, 9, &spec, &spec),
            run_episode(&sc, 9, &spec, &spec)
        );
    }
}

#[test]
fn a_batch_steps_exactly_like_separate_worlds() {
    let sc = Scenario::resolve("1").unwrap();
    for threshold in [1, 1000] {
        let mut b = BatchEnv::new(&sc, 3, 100);
        b.parallel_threshold = threshold;
        let mut ws: Vec<World> = (0..3).map(|k| World::new(&sc, 100 + k)).collect();
        let mut rng = usg_sim::rng::Rng::new(1, 1);
        for _ in 0..200 {
            let ua: Vec<f32> = (0..18).map(|_| rng.symmetric_f32()).collect();
            let ga: Vec<f32> = (0..12).map(|_| rng.symmetric_f32()).collect();
            b.step(&ua, &ga);
            for (k, w) in ws.iter_mut().enumerate() {
                let info = w.step(&ua[k * 6..k * 6 + 6], &ga[k * 4..k * 4 + 4]);
                assert_eq!(info, b.infos()[k]);
                assert_eq!(w.uav_obs(), b.worlds()[k].uav_obs());
                assert_eq!(w.ugv_obs(), b.worlds()[k].ugv_obs());
            }
        }
        let mut obs = Vec::new();
        b.gather_uav_obs(&mut obs);
        assert_eq!(obs.len(), 3 * 6 * sc.uav_obs_dim());
    }
}

#[test]
fn finished_worlds_reset_on_fresh_seeds() {
    let mut sc = Scenario::resolve("1").unwrap();
    sc.episode.steps = 5;
    let mut b = BatchEnv::new(&sc, 2, 10);
    for _ in 0..5 {
        b.step(&[0.0; 12], &[0.0; 8]);
    }
    assert!(b.infos().iter().all(|i| i.done));
    assert_eq!(b.reset_done(), 2);
    let seeds: Vec<u64> = b.worlds().iter().map(|w| w.seed()).collect();
    assert_eq!(seeds, vec![12, 13]);
    assert!(b.worlds().iter().all(|w| w.step_index() == 0));
}

/// A scenario in which every vehicle moves at the same speed, so hand-placed formations
/// keep their shape while stepping straight.
fn formation_scenario() -> Scenario {
    let mut sc = Scenario::resolve("1").unwrap();
    sc.ugv.max_speed = 8.6;
    sc.ugv.min_speed = 8.6;
    sc.lock.win_locks = 2;
    sc.lock.rearm_s = 1.0;
    sc.validate().unwrap();
    sc
}

/// UAV 0 sits on UGV 0; UAV 1 is 1 m (locked) or 3 m (not) from UGV 1; the rest far away.
fn formation(x: f64, lock_second: bool) -> (Vec<Vehicle>, Vec<Vehicle>) {
    let off = if lock_second { 1.0 } else { 3.0 };
    let uavs = vec![
        veh(x, 40.0 + 0.5, 0.0, 8.6),
        veh(x, 100.0 + off, 0.0, 8.6),
        veh(x, 140.0, 0.0, 8.6),
        veh(x - 40.0, 10.0, 0.0, 8.6),
        veh(x - 40.0, 70.0, 0.0, 8.6),
        veh(x - 40.0, 130.0, 0.0, 8.6),
    ];
    let ugvs = vec![veh(x, 40.0, 0.0, 8.6), veh(x, 100.0, 0.0, 8.6)];
    (uavs, ugvs)
}

#[test]
fn simultaneous_lock_events_rearm_and_win() {
    let sc = formation_scenario();
    let mut w = World::new(&sc, 0);
    let zero_u = [0.0f32; 6];
    let go = [0.0f32, 1.0, 0.0, 1.0];
    let step = |w: &mut World, lock_second: bool| {
        let x = w.uavs()[0].pos.x.max(40.0);
        let (u, g) = formation(x, lock_second);
        w.set_state(&u, &g);
        w.step(&zero_u, &go)
    };
    let info = step(&mut w, false);
    assert_eq!(w.locked(), &[true, false]);
    assert!(!info.lock_event);
    let info = step(&mut w, true);
    assert_eq!(w.locked(), &[true, true]);
    assert!(info.lock_event, "all UGVs locked at once starts an event");
    assert_eq!(w.lock_events().len(), 1);
    assert!(!w.uav_win(), "two events needed");
    let info = step(&mut w, true);
    assert!(!info.lock_event, "a held lock is one event");
    step(&mut w, false);
    let info = step(&mut w, true);
    assert!(
        !info.lock_event,
        "regained within the re-arm time: no new event"
    );
    for _ in 0..10 {
        step(&mut w, false);
    }
    let info = step(&mut w, true);
    assert!(
        info.lock_event,
        "regained after the re-arm time: a new event"
    );
    assert_eq!(w.lock_events().len(), 2);
    assert!(w.uav_win());
    assert!((w.lock_events()[0] - 0.2).abs() < 1e-9);
    // 16 steps, 12 of them with UGV 0 locked and UGV 1 not.
    assert_eq!(w.counters().steps, 16);
    assert_eq!(w.counters().partial_lock_steps, 12);
}

#[test]
fn locks_pay_the_team_and_the_locking_member_and_cost_the_ugv() {
    let sc = formation_scenario();
    let mut w = World::new(&sc, 0);
    let (u, g) = formation(60.0, false);
    w.set_state(&u, &g);
    let unlocked = w.step(&[0.0; 6], &[0.0, 1.0, 0.0, 1.0]);
    let (u, g) = formation(w.uavs()[0].pos.x, true);
    w.set_state(&u, &g);
    let locked = w.step(&[0.0; 6], &[0.0, 1.0, 0.0, 1.0]);
    let r = &sc.reward;
    assert!(locked.team_reward > unlocked.team_reward);
    let gain = (locked.team_reward - unlocked.team_reward) as f64;
    let expect = r.team_lock * 0.5 + r.team_all_locked + r.team_lock_event;
    assert!(
        (gain - expect).abs() < 1e-3,
        "gain {gain} expected {expect}"
    );
    assert!(w.member_reward()[1] > w.member_reward()[2]);
    assert!(w.ugv_reward()[1] <= -(r.ugv_locked as f32));
}

/// With `lock_potential`, holding one UGV locked pays once, on gaining the lock, and a
/// little less than nothing per step after; per step (the default), it pays every step.
/// Losing the lock costs what gaining it paid.
#[test]
fn a_lock_potential_pays_for_gaining_a_lock_not_for_holding_it() {
    let hold = |potential: f64, steps: usize| -> (f64, f64, World) {
        let mut sc = formation_scenario();
        sc.reward.lock_potential = potential;
        sc.validate().unwrap();
        let mut w = World::new(&sc, 0);
        for _ in 0..steps {
            let (u, g) = formation(60.0, false);
            w.set_state(&u, &g);
            w.step(&[0.0; 6], &[0.0, 1.0, 0.0, 1.0]);
            assert_eq!(w.locked(), &[true, false]);
        }
        let t = &w.counters().terms;
        (t.team_lock, t.member_lock, w)
    };
    let sc = formation_scenario();
    let (r, g) = (&sc.reward, sc.reward.shaping_gamma);
    // Per step: 0.5 of team_lock each step, member_lock for UAV 0 (1/6 of the mean).
    let (team, member, _) = hold(0.0, 200);
    assert!((team - 200.0 * 0.5 * r.team_lock).abs() < 1e-6, "{team}");
    assert!(
        (member - 200.0 * r.member_lock / 6.0).abs() < 1e-6,
        "{member}"
    );
    // Potential of height 50 steps: +γ·Φ once, then (γ − 1)·Φ per held step.
    let h = 50.0;
    let (team1, member1, _) = hold(h, 1);
    assert!((team1 - g * 0.5 * h * r.team_lock).abs() < 1e-6, "{team1}");
    assert!(
        (member1 - g * h * r.member_lock / 6.0).abs() < 1e-6,
        "{member1}"
    );
    let (team, member, mut w) = hold(h, 200);
    let phi = 0.5 * h * r.team_lock;
    let want = g * phi + 199.0 * (g - 1.0) * phi;
    assert!((team - want).abs() < 1e-6, "{team} against {want}");
    assert!(
        team < team1 && member < member1,
        "holding pays less than nothing"
    );
    // Losing the lock: −Φ.
    let (mut u, gv) = formation(60.0, false);
    u[0] = veh(60.0, 60.0, 0.0, 8.6);
    w.set_state(&u, &gv);
    w.step(&[0.0; 6], &[0.0, 1.0, 0.0, 1.0]);
    assert_eq!(w.locked(), &[false, false]);
    let lost = w.counters().terms.team_lock - team;
    assert!((lost + phi).abs() < 1e-6, "{lost}");
}

#[test]
fn close_uavs_are_separation_violations() {
    let sc = formation_scenario();
    let mut w = World::new(&sc, 0);
    let mut u = formation(60.0, false).0;
    u[3] = veh(20.0, 10.0, 0.0, 8.6);
    u[4] = veh(20.0, 30.0, 0.0, 8.6); // 20 m from UAV 3: closer than 32 m
    let g = formation(60.0, false).1;
    w.set_state(&u, &g);
    w.step(&[0.0; 6], &[0.0, 1.0, 0.0, 1.0]);
    let v = w.uav_separation_violation();
    assert!(v[3] && v[4]);
    assert!(w.member_reward()[3] < 0.0);
    assert!(w.counters().uav_separation_pair_steps >= 1);
}

#[test]
fn detection_feeds_the_group_and_scenario_2_ugvs_share_sensing() {
    for (name, share) in [("1", false), ("2", true)] {
        let sc = Scenario::resolve(name).unwrap();
        assert_eq!(sc.ugv.share_sensing, share);
        let mut w = World::new(&sc, 0);
        let uavs = vec![
            veh(30.0, 30.0, 0.0, 8.6),
            veh(140.0, 140.0, 0.0, 8.6),
            veh(140.0, 10.0, 0.0, 8.6),
            veh(10.0, 140.0, 0.0, 8.6),
            veh(75.0, 140.0, 0.0, 8.6),
            veh(140.0, 75.0, 0.0, 8.6),
        ];
        // UGV 0 is 10 m from UAV 0 (detected, and it senses UAV 0); UGV 1 is far from all.
        let ugvs = vec![veh(40.0, 30.0, 1.0, 5.0), veh(80.0, 80.0, 0.0, 5.0)];
        w.set_state(&uavs, &ugvs);
        assert!(w.intel()[0].detected && !w.intel()[1].detected);
        assert_eq!(w.intel()[0].last_pos, V2::new(40.0, 30.0));
        assert_eq!(w.ugv_sensed(0), 1);
        assert_eq!(w.ugv_sensed(1), if share { 1 } else { 0 });
        let d = sc.uav_obs_dim();
        // Every UAV's slot for UGV 0 says "seen now" (age 0); UGV 1 was never seen.
        for i in 0..6 {
            assert_eq!(w.uav_obs()[i * d + 5 + 3], 0.0);
            assert_eq!(w.uav_obs()[i * d + 9 + 3], 1.0);
        }
        // UAV 0 heads east and UGV 0 is 10 m straight ahead of it.
        let o = &w.uav_obs()[0..d];
        assert!((o[5] - 1.0).abs() < 1e-6 && o[6].abs() < 1e-6);
        assert!((o[7] - (10.0 / 30.0) as f32).abs() < 1e-6);
    }
}

#[test]
fn observation_widths_follow_the_counts() {
    let sc = Scenario::resolve("1").unwrap();
    // Scenario 1 observes the UGVs' velocities: two inputs per UGV after the paper's 15.
    assert_eq!(sc.uav_obs_dim(), 19);
    assert_eq!(sc.ugv_obs_dim(), 14);
    let w = World::new(&sc, 1);
    assert_eq!(w.uav_obs().len(), 6 * 19);
    assert_eq!(w.ugv_obs().len(), 2 * 14);
    // Without them, the paper's Actor input width.
    let mut paper = sc.clone();
    paper.uav.observe_velocity = false;
    assert_eq!(paper.uav_obs_dim(), 15, "the paper's Actor input width");
    assert_eq!(World::new(&paper, 1).uav_obs().len(), 6 * 15);
    // The velocity inputs are zero until a UGV is seen, then its last-known velocity in
    // the UAV's frame.
    let mut w = World::new(&sc, 1);
    assert!(w.uav_obs()[15..19].iter().all(|&x| x == 0.0));
    let ua = vec![0.0f32; 6];
    let ga = vec![1.0f32; 4];
    let mut seen = false;
    for _ in 0..1800 {
        w.step(&ua, &ga);
        let o = w.uav_obs();
        assert!(o.iter().all(|x| (-1.0..=1.0).contains(x)));
        for i in 0..6 {
            let v = &o[i * 19 + 15..i * 19 + 17];
            let norm = (v[0] * v[0] + v[1] * v[1]).sqrt();
            // A detected UGV at top speed reads a unit vector.
            if o[i * 19 + 8] == 0.0 {
                assert!((norm - 1.0).abs() < 1e-4, "{v:?}");
                seen = true;
            }
        }
    }
    assert!(seen, "some UAV saw UGV 0 in 180 s");
}

#[test]
fn intercept_time_solves_the_meeting_triangle() {
    // A still target 10 m away at 5 m/s: 2 s.
    let t = intercept_time(V2::new(10.0, 0.0), V2::zeros(), 5.0).unwrap();
    assert!((t - 2.0).abs() < 1e-12);
    // A target crossing ahead: the meeting point is reachable in exactly that time.
    let rel = V2::new(30.0, -20.0);
    let vel = V2::new(0.0, 6.0);
    let t = intercept_time(rel, vel, 8.6).unwrap();
    assert!(((rel + vel * t).norm() - 8.6 * t).abs() < 1e-9);
    // A faster target running straight away cannot be met.
    assert!(intercept_time(V2::new(10.0, 0.0), V2::new(9.2, 0.0), 8.6).is_none());
}

/// The scripted searcher wins about a quarter of scenario 1's episodes against the
/// scripted evader (25.2% of the 1,000 test episodes; 29 of these 120), random UAVs none:
/// the thresholds sit two standard deviations of 120 draws at 25% under and over.
#[test]
fn the_scripted_searcher_beats_random_uavs() {
    let sc = Scenario::resolve("1").unwrap();
    let wins = |uav: PolicySpec| {
        (0..120u64)
            .filter(|&s| run_episode(&sc, 5000 + s, &uav, &PolicySpec::Scripted).win)
            .count()
    };
    let scripted = wins(PolicySpec::Scripted);
    let random = wins(PolicySpec::Random);
    assert!(
        random <= 2,
        "random UAVs won {random} of 120, expected about none"
    );
    assert!(
        (21..=40).contains(&scripted),
        "scripted UAVs won {scripted} of 120, expected about 30 (25%)"
    );
}

/// With `reward.approach_free`, a UAV whose nearest UGV another UAV already holds is paid
/// for closing on the UGV nobody holds; by default, for closing on the one held.
#[test]
fn approach_free_pays_the_spare_uavs_for_the_ugv_nobody_holds() {
    let uav3_reward = |free: bool| {
        let mut sc = formation_scenario();
        sc.reward.approach_free = free;
        sc.validate().unwrap();
        let mut w = World::new(&sc, 0);
        let (mut u, g) = formation(60.0, false);
        // 50 m from UGV 0 (held by UAV 0) and 98 m from UGV 1, heading north: away from
        // UGV 0 and towards UGV 1 as the UGVs drive east.
        u[3] = veh(20.0, 10.0, std::f64::consts::FRAC_PI_2, 8.6);
        w.set_state(&u, &g);
        w.step(&[0.0; 6], &[0.0, 1.0, 0.0, 1.0]);
        assert_eq!(w.locked(), &[true, false]);
        w.member_reward()[3]
    };
    let (crowd, free) = (uav3_reward(false), uav3_reward(true));
    assert!(
        crowd < 0.0 && free > 0.0,
        "default {crowd}, approach_free {free}"
    );
}

/// With `reward.member_lock_sole`, `member_lock` pays a UAV only for a UGV no other UAV
/// is within the lock radius of: two UAVs on one UGV earn nothing from it, the UAV alone on
/// the other UGV its full pay; by default all three are paid. The team reward is the same.
#[test]
fn a_sole_member_lock_pays_nothing_for_crowding_a_held_ugv() {
    let rewards = |sole: bool| {
        let mut sc = formation_scenario();
        sc.reward.member_lock_sole = sole;
        sc.validate().unwrap();
        let mut w = World::new(&sc, 0);
        let (mut u, g) = formation(60.0, true);
        // UAV 2 beside UAV 0 on UGV 0, 0.5 m south of it.
        u[2] = veh(60.0, 40.0 - 0.5, 0.0, 8.6);
        w.set_state(&u, &g);
        let info = w.step(&[0.0; 6], &[0.0, 1.0, 0.0, 1.0]);
        assert_eq!(w.locked(), &[true, true]);
        (w.member_reward().to_vec(), info.team_reward)
    };
    let (every, team_every) = rewards(false);
    let (sole, team_sole) = rewards(true);
    let lock = formation_scenario().reward.member_lock as f32;
    for i in [0, 1, 2] {
        assert!(
            every[i] > 0.9 * lock,
            "default: UAV {i} earned {}",
            every[i]
        );
    }
    assert!(sole[1] > 0.9 * lock, "the sole locker earned {}", sole[1]);
    for i in [0, 2] {
        assert!(sole[i] < 0.1 * lock, "crowding: UAV {i} earned {}", sole[i]);
    }
    assert_eq!(team_every, team_sole);
}

/// `uav.observe_locks`: each UAV reads, per UGV, whether some *other* UAV locks it; its
/// own lock does not count, and the values follow the UAVs as they move.
#[test]
fn a_uav_observes_which_ugvs_another_uav_holds() {
    let mut sc = formation_scenario();
    sc.uav.observe_locks = true;
    sc.validate().unwrap();
    let d = sc.uav_obs_dim();
    assert_eq!(
        d, 21,
        "two values after the paper's 15 and the 4 velocities"
    );
    let mut w = World::new(&sc, 0);
    let reads = |w: &World, i: usize| w.uav_obs()[i * d + 19..i * d + 21].to_vec();
    // UAV 0 on UGV 0, UAV 1 3 m from UGV 1 (not locked).
    let (mut u, g) = formation(60.0, false);
    w.set_state(&u, &g);
    assert_eq!(w.locked(), &[true, false]);
    assert_eq!(
        reads(&w, 0),
        [0.0, 0.0],
        "UAV 0's own lock is not another's"
    );
    for i in 1..6 {
        assert_eq!(reads(&w, i), [1.0, 0.0], "UAV {i} sees UGV 0 held");
    }
    // UAV 2 joins UAV 0 on UGV 0 and UAV 1 closes to 1 m of UGV 1.
    let (mut u2, g2) = formation(60.0, true);
    u2[2] = veh(60.0, 40.0 - 0.5, 0.0, 8.6);
    w.set_state(&u2, &g2);
    assert_eq!(
        reads(&w, 0),
        [1.0, 1.0],
        "UAV 0 sees UAV 2 beside it and UAV 1's lock"
    );
    assert_eq!(reads(&w, 1), [1.0, 0.0], "UAV 1 holds UGV 1 alone");
    assert_eq!(reads(&w, 3), [1.0, 1.0]);
    // Everyone leaves UGV 0: nobody reads it held.
    u[0] = veh(60.0, 60.0, 0.0, 8.6);
    w.set_state(&u, &g);
    for i in 0..6 {
        assert_eq!(reads(&w, i)[0], 0.0, "UAV {i}");
    }
    // Off, the width is the default's and nothing is appended.
    assert_eq!(formation_scenario().uav_obs_dim(), 19);
}

/// `reward.team_worse_progress`: a potential on the UGV held least pays for closing on it
/// and for the second lock, nothing for holding the first; off, the term is zero.
#[test]
fn the_worse_held_ugvs_potential_pays_for_closing_on_it_not_for_holding_the_other() {
    let c = 40.0;
    let mut sc = formation_scenario();
    sc.reward.team_worse_progress = c;
    sc.validate().unwrap();
    let g = sc.reward.shaping_gamma;
    let scale = sc.reward.team_worse_scale;
    let phi = |d: f64| c * 0.5 * (-d / scale).exp();
    // UGV 0 held by UAV 0; UAV 1 at `off` m from UGV 1 (locked at 1 m).
    let at = |w: &mut World, off: f64| {
        let (mut u, gv) = formation(60.0, false);
        u[1] = veh(60.0, 100.0 + off, 0.0, 8.6);
        w.set_state(&u, &gv);
        w.step(&[0.0; 6], &[0.0, 1.0, 0.0, 1.0]);
        w.counters().terms.team_worse_progress
    };
    let mut w = World::new(&sc, 0);
    let t0 = at(&mut w, 3.0);
    assert_eq!(w.locked(), &[true, false]);
    // Holding UGV 0 while UAV 1 stays 3 m from UGV 1: (γ − 1)·Φ, a little below nothing.
    let t1 = at(&mut w, 3.0);
    let held = t1 - t0;
    assert!(
        (held - (g - 1.0) * phi(3.0)).abs() < 1e-6 * c,
        "{held} against {}",
        (g - 1.0) * phi(3.0)
    );
    // Closing on UGV 1 (3 m → 2 m) pays γ·Φ(2) − Φ(3) > 0.
    let t2 = at(&mut w, 2.0);
    let closed = t2 - t1;
    assert!(closed > 0.0);
    assert!(
        (closed - (g * phi(2.0) - phi(3.0))).abs() < 1e-6 * c,
        "{closed}"
    );
    // Locking it too: Φ at its height, c.
    let t3 = at(&mut w, 1.0);
    assert_eq!(w.locked(), &[true, true]);
    assert!(
        ((t3 - t2) - (g * c - phi(2.0))).abs() < 1e-6 * c,
        "{}",
        t3 - t2
    );
    // Releasing UGV 0 (UAV 0 1.9 m off it) while UGV 1 is 2 m off: the worse-held UGV is
    // still UGV 1, so what UAV 0 does with UGV 0 changes nothing until UGV 1 is closed.
    let mut v = World::new(&sc, 0);
    at(&mut v, 2.0);
    let before = v.counters().terms.team_worse_progress;
    let (mut u, gv) = formation(60.0, false);
    u[0] = veh(60.0, 40.0 + 1.9, 0.0, 8.6);
    u[1] = veh(60.0, 100.0 + 2.0, 0.0, 8.6);
    v.set_state(&u, &gv);
    v.step(&[0.0; 6], &[0.0, 1.0, 0.0, 1.0]);
    assert_eq!(v.locked(), &[false, false]);
    let released = v.counters().terms.team_worse_progress - before;
    assert!(
        (released - (g - 1.0) * phi(2.0)).abs() < 1e-6 * c,
        "{released}"
    );
    // The team reward holds the term; off, it is zero.
    let t = w.counters().terms;
    let sum = t.team_detect
        + t.team_lock
        + t.team_all_locked
        + t.team_lock_event
        + t.team_separation
        + t.team_worse_progress;
    assert!((sum - w.counters().team_reward).abs() < 1e-6 * c);
    let mut off = World::new(&formation_scenario(), 0);
    at(&mut off, 2.0);
    assert_eq!(off.counters().terms.team_worse_progress, 0.0);
}

#[test]
fn saturated_uav_actions_are_counted_per_value() {
    let sc = Scenario::resolve("1").unwrap();
    let mut w = World::new(&sc, 3);
    let ugv = vec![0.0f32; sc.ugv.count * 2];
    // Six UAVs, one turn command each: three beyond ±0.99.
    w.step(&[1.0, 0.995, 0.5, -0.999, 0.0, -0.99], &ugv);
    w.step(&[0.0; 6], &ugv);
    assert_eq!(w.counters().uav_actions, 12);
    assert_eq!(w.counters().uav_saturated_actions, 3);
}

/// `reward.dense_anneal_episodes`: the dense share falls linearly to 0 over the run's
/// episodes, and a world told a share pays that share of the holding and approach terms,
/// while the simultaneous-lock terms and the penalties pay in full.
#[test]
fn annealed_dense_terms_fade_and_leave_the_joint_lock_paying() {
    let mut sc = formation_scenario();
    assert_eq!(sc.reward.dense_scale(10_000), 1.0, "off by default");
    sc.reward.dense_anneal_episodes = 200;
    for (e, want) in [(0, 1.0), (50, 0.75), (100, 0.5), (200, 0.0), (5_000, 0.0)] {
        assert_eq!(sc.reward.dense_scale(e), want, "episode {e}");
    }
    // One world per share, the same two steps: one UGV held, then both (a lock event).
    let run = |share: f64| {
        let mut w = World::new(&sc, 0);
        w.set_dense_scale(share);
        let (u, g) = formation(60.0, false);
        w.set_state(&u, &g);
        let one = w.step(&[0.0; 6], &[0.0, 1.0, 0.0, 1.0]);
        let member_one = w.member_reward()[0];
        let (u, g) = formation(w.uavs()[0].pos.x, true);
        w.set_state(&u, &g);
        let both = w.step(&[0.0; 6], &[0.0, 1.0, 0.0, 1.0]);
        (
            one.team_reward as f64,
            member_one as f64,
            both.team_reward as f64,
            w.counters().terms,
        )
    };
    let (one_full, member_full, both_full, terms_full) = run(1.0);
    let (one_half, member_half, both_half, _) = run(0.5);
    let (one_none, member_none, both_none, terms_none) = run(0.0);
    let r = &sc.reward;
    // The formation breaks no separation and touches no wall, so holding one UGV pays
    // dense terms only.
    assert_eq!(terms_full.team_separation, 0.0);
    assert_eq!(terms_full.member_separation + terms_full.member_wall, 0.0);
    assert!(one_full > 0.0 && member_full > 0.0);
    assert!(
        (one_half - 0.5 * one_full).abs() < 1e-4,
        "half the share, half the team's pay for one held UGV: {one_half} against {one_full}"
    );
    assert!(
        (member_half - 0.5 * member_full).abs() < 1e-4,
        "half the share, half the holder's pay: {member_half} against {member_full}"
    );
    assert!(
        one_none.abs() < 1e-6 && member_none.abs() < 1e-6,
        "no share, no pay for holding one UGV: team {one_none}, member {member_none}"
    );
    // Both held: the joint terms pay whatever the share.
    assert_eq!(terms_none.team_all_locked, r.team_all_locked);
    assert_eq!(terms_none.team_lock_event, r.team_lock_event);
    assert!(
        (both_none - (r.team_all_locked + r.team_lock_event)).abs() < 1e-3,
        "both held with no share pays the joint terms only: {both_none}"
    );
    assert!(both_full > both_half && both_half > both_none);
    assert_eq!((terms_none.team_lock, terms_none.team_detect), (0.0, 0.0));
}
