//! The oracle's answers under noise, misses, delay and availability, and what an answer
//! does to a simulator copy.

use usg_bus_schema::{Intention, Order, Requester, decode_json, encode_json};
use usg_commander::{CopyId, NoAnswer, NotApplied, Oracle, OracleConfig, apply, report, truth};
use usg_sim::world::V2;
use usg_sim::{Scenario, World};

const ID: CopyId = CopyId {
    actor_id: 3,
    env: 1,
};

fn world(seed: u64) -> World {
    World::new(&Scenario::resolve("1").unwrap(), seed)
}

fn exact() -> OracleConfig {
    OracleConfig {
        delay_s: 0.0,
        pos_noise: 0.0,
        vel_noise: 0.0,
        miss: 0.0,
        ..OracleConfig::default()
    }
}

fn ask(w: &World, oracle: &Oracle, request: u64) -> Result<Intention, NoAnswer> {
    let r = report(
        w,
        ID,
        request,
        vec![Requester {
            uav: 0,
            intensity: 1.0,
        }],
    );
    // What the commander gets has crossed the bus as JSON.
    let r = decode_json(&encode_json(&r)).unwrap();
    let g = decode_json(&encode_json(&truth(w, ID, request))).unwrap();
    oracle.answer(&r, &g)
}

/// A world some steps in, with neither UGV detected now.
fn undetected_world() -> World {
    for seed in 0..50 {
        let mut w = world(seed);
        for _ in 0..30 {
            w.step(&[0.0; 6], &[0.0; 4]);
        }
        if w.intel().iter().all(|it| !it.detected) {
            return w;
        }
    }
    panic!("no seed leaves both UGVs undetected");
}

#[test]
fn an_exact_answer_puts_the_truth_into_the_groups_intel_and_observations() {
    let mut w = undetected_world();
    let oracle = Oracle::new(exact()).unwrap();
    let i = ask(&w, &oracle, 0).unwrap();
    assert_eq!(i.supplements.len(), 2);
    for (s, g) in i.supplements.iter().zip(w.ugvs()) {
        assert_eq!(s.pos, Some([g.pos.x, g.pos.y]));
        assert_eq!(s.observed, w.time());
    }
    let obs_before = w.uav_obs().to_vec();
    let applied = apply(&mut w, &i).unwrap();
    assert_eq!(applied.told, vec![0, 1]);
    for (j, it) in w.intel().iter().enumerate() {
        assert!((it.last_pos - w.ugvs()[j].pos).norm() < 1e-9);
        assert!((it.last_vel - w.ugvs()[j].velocity()).norm() < 1e-9);
        assert_eq!(it.last_seen_step, Some(w.step_index()));
    }
    for (_, _, after) in &applied.error {
        assert!(*after < 1e-9);
    }
    assert_ne!(
        w.uav_obs(),
        &obs_before[..],
        "the observations did not change"
    );
    assert_eq!(w.uav_obs().len(), obs_before.len());
    // A UAV that now knows where a UGV is: its age input reads 0 (just observed).
    assert_eq!(w.uav_obs()[5 + 3], 0.0);
    // The correction pays nothing: the next step's approach term is one step's worth.
    let approach = w.counters().terms.member_approach;
    w.step(&[0.0; 6], &[0.0; 4]);
    let step_approach = w.counters().terms.member_approach - approach;
    let bound = w.scenario().reward.member_approach * 2.0;
    assert!(step_approach.abs() <= bound + 1e-9, "{step_approach}");
}

#[test]
fn the_oracle_splits_the_uavs_evenly_and_searches_for_a_ugv_nobody_knows() {
    let w = undetected_world();
    let i = ask(&w, &Oracle::new(exact()).unwrap(), 0).unwrap();
    let mut uavs: Vec<u16> = i.orders.iter().map(|o| o.uav).collect();
    uavs.sort();
    assert_eq!(uavs, (0..6).collect::<Vec<_>>());
    for j in 0..2u16 {
        let n = i
            .orders
            .iter()
            .filter(|o| o.order == Order::Track { ugv: j })
            .count();
        assert_eq!(n, 3, "UGV {j} has {n} trackers");
    }
    let p = i.priority.expect("a priority");
    assert!(p < 2);

    // Blind to everything and a group that has seen nothing: every UAV searches.
    let blind = Oracle::new(OracleConfig {
        miss: 1.0,
        ..exact()
    })
    .unwrap();
    let fresh = world(7);
    assert!(fresh.intel().iter().all(|it| it.last_seen_step.is_none()));
    let i = ask(&fresh, &blind, 0).unwrap();
    assert!(i.supplements.is_empty());
    assert_eq!(i.priority, None);
    assert_eq!(i.orders.len(), 6);
    let sc = fresh.scenario();
    for o in &i.orders {
        assert_eq!(
            o.order,
            Order::Search {
                rect: [0.0, 0.0, sc.arena.width, sc.arena.height]
            }
        );
    }
}

#[test]
fn noise_misses_and_availability_follow_their_settings() {
    let w = undetected_world();
    let cfg = OracleConfig {
        pos_noise: 5.0,
        vel_noise: 1.0,
        miss: 0.3,
        availability: 0.6,
        ..OracleConfig::default()
    };
    let oracle = Oracle::new(cfg).unwrap();
    let (mut answered, mut supplements, mut sq, mut n) = (0, 0, 0.0, 0);
    let requests = 2000;
    for k in 0..requests {
        match ask(&w, &oracle, k) {
            Ok(i) => {
                answered += 1;
                supplements += i.supplements.len();
                for s in &i.supplements {
                    let g = w.ugvs()[s.ugv as usize].pos;
                    let p = s.pos.unwrap();
                    // Positions are clamped to the arena: count only truths 4σ inside.
                    let (aw, ah) = (w.scenario().arena.width, w.scenario().arena.height);
                    let m = 20.0;
                    if g.x > m && g.y > m && g.x < aw - m && g.y < ah - m {
                        sq += (p[0] - g.x).powi(2) + (p[1] - g.y).powi(2);
                        n += 2;
                    }
                }
            }
            Err(NoAnswer::Unavailable) => {}
            Err(e) => panic!("{e}"),
        }
    }
    let avail = answered as f64 / requests as f64;
    assert!((avail - 0.6).abs() < 0.04, "answered {avail}");
    let seen = supplements as f64 / (2 * answered) as f64;
    assert!((seen - 0.7).abs() < 0.04, "supplemented {seen}");
    assert!(n > 1000);
    let sd = (sq / n as f64).sqrt();
    assert!((sd - 5.0).abs() < 0.4, "position error sd {sd}");
}

#[test]
fn answers_are_deterministic_and_apply_only_in_their_window() {
    let mut w = undetected_world();
    let oracle = Oracle::new(OracleConfig::default()).unwrap();
    let a = ask(&w, &oracle, 4).unwrap();
    assert_eq!(
        ask(&w, &oracle, 4).unwrap(),
        a,
        "the same report, another answer"
    );
    assert_ne!(ask(&w, &oracle, 5).unwrap().supplements, a.supplements);
    let t = w.time();
    assert!((a.issued - (t + 2.0)).abs() < 1e-9);
    assert!((a.valid_until - (a.issued + 20.0)).abs() < 1e-9);
    let intel = w.intel().to_vec();
    assert!(matches!(apply(&mut w, &a), Err(NotApplied::NotYet { .. })));
    let mut other = a.clone();
    other.episode += 1;
    assert!(matches!(
        apply(&mut w, &other),
        Err(NotApplied::OtherEpisode { .. })
    ));
    let mut bad = a.clone();
    bad.issued = t;
    bad.orders[0].order = Order::Track { ugv: 2 };
    assert!(matches!(apply(&mut w, &bad), Err(NotApplied::BadIndex(_))));
    assert_eq!(w.intel(), &intel[..], "a refused answer changed the intel");
    // 2 s later it applies, and its intel is 2 s old.
    for _ in 0..20 {
        w.step(&[0.0; 6], &[0.0; 4]);
    }
    let applied = apply(&mut w, &a).unwrap();
    for &j in &applied.told {
        let it = w.intel()[j as usize];
        assert_eq!(
            w.step_index() - it.last_seen_step.unwrap(),
            20,
            "UGV {j}: the supplement is not 2 s old"
        );
    }
    // Held 20 s from then: at 20.1 s it has expired.
    for _ in 0..201 {
        w.step(&[0.0; 6], &[0.0; 4]);
    }
    assert!(matches!(apply(&mut w, &a), Err(NotApplied::Expired { .. })));
}

#[test]
fn a_told_position_never_overwrites_a_fresher_sighting() {
    let mut w = undetected_world();
    let now = w.step_index();
    let pos = V2::new(10.0, 10.0);
    assert!(w.tell(0, pos, None, now - 5));
    assert_eq!(w.intel()[0].last_vel, V2::zeros());
    // Older than what the group now holds: refused.
    assert!(!w.tell(0, V2::new(50.0, 50.0), None, now - 6));
    assert_eq!(w.intel()[0].last_pos, pos);
    // In the future, out of range, or not finite: refused.
    assert!(!w.tell(0, pos, None, now + 1));
    assert!(!w.tell(2, pos, None, now));
    assert!(!w.tell(1, V2::new(f64::NAN, 0.0), None, now));
    assert!(!w.tell(1, pos, Some(V2::new(0.0, f64::INFINITY)), now));
}

#[test]
fn bad_oracle_settings_name_the_field() {
    for (cfg, field) in [
        (
            OracleConfig {
                miss: 1.5,
                ..OracleConfig::default()
            },
            "oracle.miss",
        ),
        (
            OracleConfig {
                delay_s: -1.0,
                ..OracleConfig::default()
            },
            "oracle.delay_s",
        ),
        (
            OracleConfig {
                hold_s: 0.0,
                ..OracleConfig::default()
            },
            "oracle.hold_s",
        ),
        (
            OracleConfig {
                pos_noise: f64::NAN,
                ..OracleConfig::default()
            },
            "oracle.pos_noise",
        ),
    ] {
        let e = Oracle::new(cfg).unwrap_err();
        assert!(e.contains(field), "{e}");
    }
}

#[test]
fn truth_of_another_report_is_not_answered_from() {
    let w = undetected_world();
    let oracle = Oracle::new(exact()).unwrap();
    let r = report(&w, ID, 1, vec![]);
    let g = truth(&w, ID, 2);
    assert!(matches!(oracle.answer(&r, &g), Err(NoAnswer::Mismatch(..))));
}

#[test]
fn the_interaction_log_closes_a_torn_last_line_before_appending() {
    use std::io::Write;
    let p = std::env::temp_dir().join(format!("usg-log-test-{}.jsonl", std::process::id()));
    std::fs::write(&p, "{\"a\":1}\n{\"torn").unwrap();
    let mut f = usg_commander::service::open_log(&p).unwrap();
    f.write_all(b"{\"b\":2}\n").unwrap();
    drop(f);
    let text = std::fs::read_to_string(&p).unwrap();
    assert_eq!(text, "{\"a\":1}\n{\"torn\n{\"b\":2}\n");
    // A whole file is appended to as it is.
    let mut f = usg_commander::service::open_log(&p).unwrap();
    f.write_all(b"{\"c\":3}\n").unwrap();
    drop(f);
    assert!(
        std::fs::read_to_string(&p)
            .unwrap()
            .ends_with("{\"b\":2}\n{\"c\":3}\n")
    );
    let _ = std::fs::remove_file(&p);
}

/// Under a search order a UAV's approach reward follows its distance to the area: flying
/// straight at it pays what flying straight away from it costs.
#[test]
fn a_search_order_pays_for_closing_on_its_area() {
    use usg_sim::world::Order;
    let w = undetected_world();
    let (aw, ah) = (w.scenario().arena.width, w.scenario().arena.height);
    let i = (0..6)
        .find(|&i| {
            let p = w.uavs()[i].pos;
            p.x > 20.0 && p.y > 20.0 && p.x < aw - 20.0 && p.y < ah - 20.0
        })
        .expect("a UAV away from the walls");
    let u = w.uavs()[i];
    let dir = V2::new(u.heading.cos(), u.heading.sin());
    let square = |c: V2| Order::Search([c.x - 0.5, c.y - 0.5, c.x + 0.5, c.y + 0.5]);
    let member = |o: Order| {
        let mut w = w.clone();
        let mut orders = vec![None; 6];
        orders[i] = Some(o);
        w.set_orders(&orders);
        assert_eq!(w.orders()[i], Some(o));
        w.step(&[0.0; 6], &[0.0; 4]);
        w.member_reward()[i] as f64
    };
    let ahead = member(square(u.pos + dir * 40.0));
    let behind = member(square(u.pos - dir * 40.0));
    let coef = w.scenario().reward.member_approach;
    assert!(
        ((ahead - behind) - 2.0 * coef).abs() < 0.05 * coef,
        "ahead {ahead}, behind {behind}, coefficient {coef}"
    );
    // A malformed order counts as none.
    let mut w2 = w.clone();
    w2.set_orders(&[
        Some(Order::Track(5)),
        Some(Order::Search([1.0, 0.0, 0.0, 1.0])),
    ]);
    assert_eq!(&w2.orders()[..2], &[None, None]);
}
