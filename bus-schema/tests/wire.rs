//! Encodings: round trips, version and kind checks, and no panic on any input.

use usg_bus_schema::*;

fn batch(steps: u32) -> TransitionBatch {
    let (n, o, a) = (6u16, 15u16, 1u16);
    let s = steps as usize;
    let len = |k: usize| {
        (0..k)
            .map(|i| (i as f32 * 0.37).sin())
            .collect::<Vec<f32>>()
    };
    TransitionBatch {
        team: Team::Uav,
        actor_id: 3,
        policy_version: 17,
        seq: 5,
        steps,
        n_agents: n,
        obs_dim: o,
        act_dim: a,
        obs: len(s * 6 * 15),
        act: len(s * 6),
        reward: len(s * 6),
        team_reward: len(s),
        next_obs: len(s * 6 * 15),
        terminal: vec![false; s],
        volition: vec![Volition::Autonomous; s],
    }
}

fn weights() -> Weights {
    Weights {
        team: Team::Ugv,
        version: 4,
        algo: "il-ddpg".into(),
        incarnation: 0,
        scenario: String::new(),
        tensors: vec![Tensor {
            name: "actor.0.weight".into(),
            shape: vec![2, 3],
            data: vec![0.1, 0.2, 0.3, -0.4, 0.5, 0.6],
        }],
    }
}

#[test]
fn bulk_messages_round_trip() {
    let b = batch(32);
    let bytes = encode_bulk(&Bulk::Transitions(b.clone()));
    assert_eq!(decode_transitions(&bytes).unwrap(), b);
    let w = weights();
    let bytes = encode_bulk(&Bulk::Weights(w.clone()));
    assert_eq!(decode_weights(&bytes).unwrap(), w);
}

#[test]
fn another_schema_version_is_named_not_decoded() {
    let mut bytes = encode_bulk(&Bulk::Weights(weights()));
    bytes[4..6].copy_from_slice(&(SCHEMA_VERSION + 1).to_le_bytes());
    let e = decode_bulk(&bytes).unwrap_err();
    assert_eq!(
        e,
        DecodeError::Version {
            got: SCHEMA_VERSION + 1,
            want: SCHEMA_VERSION
        }
    );
    let text = e.to_string();
    assert!(
        text.contains(&(SCHEMA_VERSION + 1).to_string())
            && text.contains(&SCHEMA_VERSION.to_string())
    );
}

#[test]
fn the_wrong_kind_on_a_key_is_refused() {
    let bytes = encode_bulk(&Bulk::Weights(weights()));
    assert!(matches!(
        decode_transitions(&bytes),
        Err(DecodeError::WrongKind { .. })
    ));
}

#[test]
fn non_finite_values_and_bad_shapes_never_pass() {
    let mut b = batch(4);
    b.reward[7] = f32::NAN;
    let e = decode_transitions(&encode_bulk(&Bulk::Transitions(b))).unwrap_err();
    assert!(e.to_string().contains("reward[7]"), "{e}");
    let mut b = batch(4);
    b.next_obs.pop();
    let e = decode_transitions(&encode_bulk(&Bulk::Transitions(b))).unwrap_err();
    assert!(e.to_string().contains("next_obs"), "{e}");
    let mut w = weights();
    w.tensors[0].shape = vec![3, 3];
    let e = decode_weights(&encode_bulk(&Bulk::Weights(w))).unwrap_err();
    assert!(e.to_string().contains("actor.0.weight"), "{e}");
}

#[test]
fn garbage_truncation_and_bit_flips_are_errors_not_panics() {
    let good = encode_bulk(&Bulk::Transitions(batch(8)));
    assert_eq!(decode_bulk(b"hello"), Err(DecodeError::BadMagic));
    assert_eq!(decode_bulk(&[]), Err(DecodeError::BadMagic));
    for cut in 0..good.len() {
        assert!(decode_bulk(&good[..cut]).is_err());
    }
    let mut x: u64 = 12345;
    for _ in 0..3000 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let mut bad = good.clone();
        let k = 6 + (x as usize) % (bad.len() - 6);
        bad[k] ^= 1 << (x % 8);
        let _ = decode_bulk(&bad); // must return, whatever it returns
    }
    assert!(
        decode_bulk(&[good.clone(), vec![0]].concat()).is_err(),
        "trailing bytes"
    );
}

#[test]
fn a_huge_claimed_length_is_refused_without_allocating_it() {
    // A real batch of 8 steps, with the length prefix of `obs` (720 floats = 2,880 bytes, a
    // varint 251 + u16 at byte 15: magic 4, version 2, then nine one-byte fields) replaced
    // by u64::MAX / 2.
    let good = encode_bulk(&Bulk::Transitions(batch(8)));
    assert_eq!(good[15], 251);
    assert_eq!(u16::from_le_bytes([good[16], good[17]]), 2880);
    let mut bytes = good[..15].to_vec();
    bytes.push(253);
    bytes.extend_from_slice(&(u64::MAX / 2).to_le_bytes());
    bytes.extend_from_slice(&good[18..]);
    // Reserving that much would abort the process; getting an error back shows the
    // decoder never tried (serde caps pre-allocation, bincode caps the message size).
    assert!(matches!(
        decode_bulk(&bytes),
        Err(DecodeError::Malformed(_))
    ));
}

#[test]
fn json_messages_round_trip_and_check_the_version_first() {
    let m = Metrics {
        schema_version: SCHEMA_VERSION,
        role: Role::Learner,
        id: 0,
        step: 100,
        values: [("loss/critic".to_string(), 0.25)].into_iter().collect(),
    };
    let bytes = encode_json(&m);
    let text = String::from_utf8(bytes.clone()).unwrap();
    assert!(text.contains("\"role\":\"learner\"") && text.contains("loss/critic"));
    assert_eq!(decode_json::<Metrics>(&bytes).unwrap(), m);
    // A foreign version with a different layout still reports the version.
    let foreign = br#"{"schema_version": 9, "whatever": true}"#;
    assert_eq!(
        decode_json::<Metrics>(foreign),
        Err(DecodeError::Version {
            got: 9,
            want: SCHEMA_VERSION
        })
    );
    assert!(matches!(
        decode_json::<Metrics>(b"{\"step\": 1}"),
        Err(DecodeError::Malformed(_))
    ));
    assert!(matches!(
        decode_json::<Status>(b"not json"),
        Err(DecodeError::Malformed(_))
    ));
}

#[test]
fn keys_live_under_the_run_namespace() {
    let k = Keys::new("exp-1").unwrap();
    assert_eq!(k.transitions(Team::Uav, 4), "usg/exp-1/transitions/uav/4");
    assert_eq!(k.all_transitions(Team::Ugv), "usg/exp-1/transitions/ugv/*");
    // Per-actor keys name their actor; others, other runs' and odd ids do not.
    assert_eq!(k.actor_of(&k.transitions(Team::Ugv, 12)), Some(12));
    assert_eq!(k.actor_of(&k.metrics(Role::Actor, 3)), Some(3));
    assert_eq!(k.actor_of(&k.ci_records(5)), Some(5));
    assert_eq!(k.actor_of(&k.report(2)), Some(2));
    assert_eq!(k.actor_of(&k.metrics(Role::Learner, 0)), None);
    assert_eq!(k.actor_of(&k.intention(2)), None);
    assert_eq!(k.actor_of("usg/exp-2/reports/2"), None);
    assert_eq!(k.actor_of("usg/exp-1/reports/02"), None);
    assert_eq!(k.actor_of("usg/exp-1/reports/-1"), None);
    assert_eq!(k.actor_of("usg/exp-1/reports/+1"), None);
    assert_eq!(k.actor_of("usg/exp-1/reports/99999999999"), None);
    assert_eq!(k.weights(Team::Ugv), "usg/exp-1/weights/ugv");
    assert_eq!(k.metrics(Role::Actor, 3), "usg/exp-1/metrics/actor/3");
    assert_eq!(k.all_metrics(), "usg/exp-1/metrics/**");
    assert_eq!(k.status(Role::Learner, 0), "usg/exp-1/status/learner/0");
    assert_eq!(k.report(2), "usg/exp-1/reports/2");
    assert_eq!(k.all_reports(), "usg/exp-1/reports/*");
    assert_eq!(k.intention(2), "usg/exp-1/intentions/2");
    assert_eq!(k.all_intentions(), "usg/exp-1/intentions/*");
    assert_eq!(k.truth(2), "usg/exp-1/truth/2");
    for bad in ["", "a/b", "x*", "$y", "a b", &"r".repeat(65)] {
        assert!(Keys::new(bad).is_err(), "{bad:?} accepted");
    }
}

fn report() -> SituationReport {
    SituationReport {
        schema_version: SCHEMA_VERSION,
        actor_id: 1,
        env: 2,
        episode: 1_000_000_007,
        request: 3,
        t: 42.5,
        requesters: vec![Requester {
            uav: 4,
            intensity: 0.8,
        }],
        ugvs: vec![
            UgvBelief {
                ugv: 0,
                detected: false,
                pos: Some([100.0, 50.0]),
                vel: Some([-3.0, 8.0]),
                age: Some(6.5),
                uncertainty: Some(59.8),
            },
            UgvBelief {
                ugv: 1,
                detected: false,
                pos: None,
                vel: None,
                age: None,
                uncertainty: None,
            },
        ],
        uavs: (0..6)
            .map(|i| UavPose {
                uav: i,
                pos: [10.0 * i as f64, 20.0],
                heading: 0.5,
                locking: (i == 2).then_some(0),
            })
            .collect(),
        lock_events: 1,
        arena: [150.0, 150.0],
    }
}

fn intention() -> Intention {
    Intention {
        schema_version: SCHEMA_VERSION,
        actor_id: 1,
        env: 2,
        episode: 1_000_000_007,
        request: 3,
        issued: 44.5,
        valid_until: 64.5,
        source: Source::Oracle,
        supplements: vec![Supplement {
            ugv: 0,
            pos: Some([120.0, 40.0]),
            pos_sigma: 5.0,
            vel: None,
            vel_sigma: 0.0,
            observed: 42.5,
        }],
        priority: Some(0),
        orders: vec![
            UavOrder {
                uav: 0,
                order: Order::Track { ugv: 0 },
            },
            UavOrder {
                uav: 1,
                order: Order::Search {
                    rect: [0.0, 0.0, 150.0, 150.0],
                },
            },
        ],
    }
}

#[test]
fn commander_messages_round_trip_as_readable_json() {
    let r = report();
    let bytes = encode_json(&r);
    let text = String::from_utf8(bytes.clone()).unwrap();
    assert!(text.contains("\"requesters\"") && text.contains("\"uncertainty\":null"));
    assert_eq!(decode_json::<SituationReport>(&bytes).unwrap(), r);
    let i = intention();
    let text = String::from_utf8(encode_json(&i)).unwrap();
    assert!(
        text.contains("\"source\":\"oracle\"") && text.contains("{\"track\":{\"ugv\":0}}"),
        "{text}"
    );
    assert_eq!(decode_json::<Intention>(text.as_bytes()).unwrap(), i);
    let g = GroundTruth {
        schema_version: SCHEMA_VERSION,
        actor_id: 1,
        env: 2,
        episode: 9,
        request: 3,
        t: 42.5,
        arena: [300.0, 300.0],
        ugv_max_speed: 9.2,
        ugvs: vec![TrueUgv {
            pos: [1.0, 2.0],
            vel: [0.0, 9.2],
        }],
    };
    assert_eq!(decode_json::<GroundTruth>(&encode_json(&g)).unwrap(), g);
}

/// Every way a peer's report or answer can be wrong is an `Invalid` error naming the field.
#[test]
fn bad_commander_messages_are_refused_with_the_field_named() {
    let refused =
        |r: SituationReport, field: &str| match decode_json::<SituationReport>(&encode_json(&r)) {
            Err(DecodeError::Invalid(m)) => assert!(m.contains(field), "{m} does not name {field}"),
            other => panic!("{field}: {other:?}"),
        };
    let mut r = report();
    r.t = -1.0;
    refused(r, "`t`");
    let mut r = report();
    r.requesters[0].uav = 6;
    refused(r, "requesters[].uav");
    let mut r = report();
    r.requesters[0].intensity = -0.1;
    refused(r, "intensity");
    let mut r = report();
    r.uavs[3].uav = 2;
    refused(r, "twice");
    let mut r = report();
    r.uavs[0].locking = Some(2);
    refused(r, "locking");
    let mut r = report();
    r.ugvs[0].age = Some(-3.0);
    refused(r, "ugvs[].age");

    let refused = |i: Intention, field: &str| match decode_json::<Intention>(&encode_json(&i)) {
        Err(DecodeError::Invalid(m)) => assert!(m.contains(field), "{m} does not name {field}"),
        other => panic!("{field}: {other:?}"),
    };
    let mut i = intention();
    i.valid_until = 10.0;
    refused(i, "valid_until");
    let mut i = intention();
    i.supplements[0].observed = 50.0;
    refused(i, "observed");
    let mut i = intention();
    i.supplements[0].pos_sigma = -1.0;
    refused(i, "pos_sigma");
    let mut i = intention();
    i.orders[1].order = Order::Search {
        rect: [10.0, 0.0, 5.0, 10.0],
    };
    refused(i, "rect");
    let mut i = intention();
    i.orders[1].uav = 0;
    refused(i, "twice");

    // What JSON cannot carry (a NaN is written as null) and foreign shapes are malformed.
    let mut i = intention();
    i.issued = f64::NAN;
    assert!(matches!(
        decode_json::<Intention>(&encode_json(&i)),
        Err(DecodeError::Malformed(_))
    ));
    for bad in [
        &br#"{"schema_version": 3, "actor_id": 1}"#[..],
        br#"{"schema_version": 3, "orders": [{"uav": 0, "order": {"fly": {}}}]}"#,
        b"\xff\xfe",
    ] {
        assert!(decode_json::<Intention>(bad).is_err());
    }
}

#[test]
fn flow_control_and_states_are_typed_on_the_wire() {
    let f = Flow {
        schema_version: SCHEMA_VERSION,
        incarnation: 1_700_000_000_000_000,
        queue_fill: 0.5,
        episodes: 12,
        window: 16,
        settled: [(0, 40), (3, 2)].into_iter().collect(),
    };
    let bytes = encode_json(&f);
    assert_eq!(decode_json::<Flow>(&bytes).unwrap(), f);
    let e = decode_json::<Flow>(
        String::from_utf8(bytes.clone())
            .unwrap()
            .replace("\"window\":16", "\"window\":0")
            .as_bytes(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("window"), "{e}");
    // A fill outside [0, 1] would pause every actor for good, or never: refused.
    for bad in ["1.5", "-0.1"] {
        let s = String::from_utf8(bytes.clone())
            .unwrap()
            .replace("0.5", bad);
        let e = decode_json::<Flow>(s.as_bytes()).unwrap_err();
        assert!(e.to_string().contains("queue_fill"), "{e}");
    }
    let st = Status {
        schema_version: SCHEMA_VERSION,
        role: Role::Learner,
        id: 0,
        state: RoleState::Finished,
        detail: String::new(),
    };
    let json = String::from_utf8(encode_json(&st)).unwrap();
    assert!(json.contains("\"state\":\"finished\""), "{json}");
    // A state outside the contract is a decode error, not a string that no one matches.
    let e = decode_json::<Status>(json.replace("finished", "stoped").as_bytes()).unwrap_err();
    assert!(matches!(e, DecodeError::Malformed(_)), "{e}");
}

#[test]
fn shapes_whose_products_overflow_are_refused_not_panicked_on() {
    let mut w = weights();
    w.tensors[0].shape = vec![u32::MAX, u32::MAX, u32::MAX];
    let e = decode_weights(&encode_bulk(&Bulk::Weights(w))).unwrap_err();
    assert!(e.to_string().contains("more than 2^64"), "{e}");
    let mut b = batch(1);
    (b.steps, b.n_agents, b.obs_dim) = (u32::MAX, u16::MAX, u16::MAX);
    let e = decode_transitions(&encode_bulk(&Bulk::Transitions(b))).unwrap_err();
    assert!(matches!(e, DecodeError::Invalid(_)), "{e}");
}

#[test]
fn a_scenario_fingerprint_tells_configurations_apart_and_is_stable() {
    #[derive(serde::Serialize)]
    struct Sc {
        steps: u32,
    }
    let a = scenario_fingerprint("short", &Sc { steps: 150 });
    assert_eq!(a, scenario_fingerprint("short", &Sc { steps: 150 }));
    assert_ne!(a, scenario_fingerprint("short", &Sc { steps: 120 }));
    assert!(
        a.starts_with("short#") && a.len() == "short#".len() + 16,
        "{a}"
    );
}

#[test]
fn liveliness_keys_name_their_process() {
    let k = Keys::new("r1").unwrap();
    assert_eq!(k.alive(Role::Actor, 7), "usg/r1/alive/actor/7");
    assert_eq!(k.alive_id(Role::Actor, "usg/r1/alive/actor/7"), Some(7));
    assert_eq!(k.alive_id(Role::Learner, "usg/r1/alive/actor/7"), None);
    assert_eq!(k.alive_id(Role::Actor, "usg/r2/alive/actor/7"), None);
    assert_eq!(k.alive_id(Role::Actor, "usg/r1/alive/actor/x"), None);
    assert_eq!(k.flow(), "usg/r1/flow");
}

#[test]
fn float_arrays_travel_as_their_little_endian_bytes() {
    // The wire form is fixed whatever the machine: each value's four little-endian bytes,
    // in order, inside the body.
    let mut b = batch(1);
    b.obs[0] = 1.5;
    b.obs[1] = -0.0;
    b.obs[2] = f32::MIN_POSITIVE / 8.0; // subnormal
    let bytes = encode_bulk(&Bulk::Transitions(b.clone()));
    let want: Vec<u8> = [1.5f32, -0.0, f32::MIN_POSITIVE / 8.0]
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    assert!(
        bytes.windows(want.len()).any(|w| w == want),
        "the first three observations' little-endian bytes are not in the encoding"
    );
    let back = decode_transitions(&bytes).unwrap();
    assert_eq!(back, b);
    assert_eq!(
        back.obs[1].to_bits(),
        (-0.0f32).to_bits(),
        "the sign of zero was lost"
    );
}

#[test]
fn every_non_finite_value_is_found_where_it_is_and_extremes_pass() {
    for bad in [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::from_bits(0x7fc0_0001),
    ] {
        for k in [0, 1, 63, 64, 65, 6 * 15 * 3 - 1] {
            let mut b = batch(3);
            b.obs[k] = bad;
            let e = decode_transitions(&encode_bulk(&Bulk::Transitions(b))).unwrap_err();
            assert!(
                e.to_string().contains(&format!("`obs[{k}]`")),
                "{bad} at obs[{k}]: {e}"
            );
        }
    }
    let mut b = batch(3);
    b.obs[5] = f32::MAX;
    b.next_obs[7] = f32::MIN;
    b.act[2] = f32::MIN_POSITIVE;
    decode_transitions(&encode_bulk(&Bulk::Transitions(b))).expect("finite extremes pass");
}
