//! End-to-end: the real `usg` binary, run as a user runs it.

use serde_json::Value;
use std::path::PathBuf;
use std::process::{Command, Output};

fn usg(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_usg"))
        .args(args)
        .output()
        .expect("running usg")
}

fn ok(args: &[&str]) -> String {
    let out = usg(args);
    assert!(
        out.status.success(),
        "usg {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn fails(args: &[&str]) -> String {
    let out = usg(args);
    assert!(!out.status.success(), "usg {args:?} should have failed");
    String::from_utf8(out.stderr).unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("usg-cli-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn eval_json_has_the_documented_keys_and_is_reproducible() {
    let args = [
        "eval",
        "--uav",
        "scripted",
        "--ugv",
        "scripted",
        "--scenario",
        "1",
        "--episodes",
        "60",
        "--seed",
        "7",
        "--json",
    ];
    let text = ok(&args);
    let v: Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(v["episodes"], 60);
    let rate = v["win_rate"].as_f64().unwrap();
    let ci = v["win_ci"].as_array().unwrap();
    let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
    assert!(lo <= rate && rate <= hi && hi - lo < 0.5);
    let times = v["lock_times"].as_array().unwrap();
    let counts = v["lock_counts"].as_array().unwrap();
    assert_eq!((times.len(), counts.len()), (3, 3));
    for (t, c) in times.iter().zip(counts) {
        assert_eq!(t.is_null(), c.as_u64().unwrap() == 0);
    }
    assert_eq!(counts[0].as_u64().unwrap(), v["wins"].as_u64().unwrap());
    assert!(v["mean_team_reward"].is_number());
    // The scripted searcher holds one UGV some of the time, both rarely.
    let one = v["one_lock_fraction"].as_f64().unwrap();
    assert!(one > 0.0 && one < 0.5, "{one}");
    // The scripted searcher turns at its full rate for part of its steps, not all.
    let sat = v["uav_saturation"].as_f64().unwrap();
    assert!(sat > 0.0 && sat < 1.0, "{sat}");
    assert_eq!(ok(&args), text, "same seeds, same numbers");
}

#[test]
fn eval_text_reports_rate_interval_locks_and_violations() {
    let text = ok(&[
        "eval",
        "--uav",
        "random",
        "--episodes",
        "20",
        "--scenario",
        "2",
    ]);
    assert!(text.contains("scenario-2"));
    assert!(text.contains("win rate") && text.contains("Wilson"));
    assert!(text.contains("1st simultaneous lock"));
    assert!(text.contains("separation violations"));
}

#[test]
fn bad_inputs_are_refused_with_what_was_wrong() {
    let bad = tmp("bad.toml");
    std::fs::write(&bad, "[uav]\nmax_turn_rate = 50.0\n").unwrap();
    let e = fails(&[
        "eval",
        "--scenario",
        bad.to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    assert!(
        e.contains("uav.max_turn_rate") && e.contains("50") && e.contains("20 rad/s"),
        "{e}"
    );
    let e = fails(&["eval", "--uav", "genius", "--episodes", "1"]);
    assert!(e.contains("genius") && e.contains("scripted"), "{e}");
    let e = fails(&["eval", "--scenario", "3", "--episodes", "1"]);
    assert!(e.contains("3"), "{e}");
    let junk = tmp("junk.json");
    std::fs::write(&junk, "{\"steps\": 5}").unwrap();
    let e = fails(&[
        "plot",
        junk.to_str().unwrap(),
        "--out",
        tmp("junk.png").to_str().unwrap(),
    ]);
    assert!(e.contains("not a usg recording"), "{e}");
}

#[test]
fn record_writes_the_documented_format_and_plot_draws_it() {
    let rec = tmp("episode.json");
    ok(&[
        "record",
        "--uav",
        "scripted",
        "--ugv",
        "scripted",
        "--scenario",
        "1",
        "--seed",
        "8",
        "--out",
        rec.to_str().unwrap(),
    ]);
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&rec).unwrap()).unwrap();
    assert_eq!(v["dt"], 0.1);
    assert_eq!(v["lock_radius"], 1.6);
    assert!(v["arena"]["width"].as_f64().unwrap() > 0.0);
    let steps = v["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 1801);
    for (k, s) in steps.iter().enumerate().step_by(97) {
        assert!((s["t"].as_f64().unwrap() - 0.1 * k as f64).abs() < 1e-6);
        let uavs = s["uavs"].as_array().unwrap();
        let ugvs = s["ugvs"].as_array().unwrap();
        assert_eq!((uavs.len(), ugvs.len()), (6, 2));
        assert_eq!(s["locked"].as_array().unwrap().len(), 2);
        for u in uavs {
            assert_eq!(u["speed"], 8.6);
            assert!(u["turn_rate"].as_f64().unwrap().abs() <= 3.0);
            for key in ["x", "y", "heading"] {
                assert!(u[key].is_number());
            }
        }
        for g in ugvs {
            assert!(g["turn_rate"].as_f64().unwrap().abs() <= 1.8);
            assert!(g["speed"].as_f64().unwrap() <= 9.2);
        }
    }
    // The recorded turn rate is the one applied to the next step.
    let h0 = steps[10]["uavs"][0]["heading"].as_f64().unwrap();
    let h1 = steps[11]["uavs"][0]["heading"].as_f64().unwrap();
    let w = steps[10]["uavs"][0]["turn_rate"].as_f64().unwrap();
    let x1 = steps[11]["uavs"][0]["x"].as_f64().unwrap();
    if x1 > 0.5 && x1 < 149.5 {
        let d = (h1 - h0 - w * 0.1).rem_euclid(std::f64::consts::TAU);
        assert!(d < 1e-6 || std::f64::consts::TAU - d < 1e-6);
    }
    let png = tmp("episode.png");
    ok(&[
        "plot",
        rec.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert!(bytes.len() > 20_000, "a drawn plot, not a blank image");
}

#[test]
fn scenario_prints_a_file_that_reads_back_the_same() {
    let text = ok(&["scenario", "2"]);
    let file = tmp("two.toml");
    std::fs::write(&file, &text).unwrap();
    let back = usg_sim::Scenario::resolve(file.to_str().unwrap()).unwrap();
    assert_eq!(back, usg_sim::Scenario::resolve("2").unwrap());
}

/// `usg eval --commander oracle`: the commander in the loop, deterministic for its seeds;
/// the answers bring the group's beliefs closer to the truth; bad oracle settings and a
/// policy without μ_CI are refused with the reason.
#[test]
fn eval_with_an_oracle_commander_reports_its_exchanges() {
    let args = [
        "eval",
        "--uav",
        "scripted",
        "--ugv",
        "scripted",
        "--episodes",
        "12",
        "--commander",
        "oracle",
        "--ask-every",
        "5",
        "--json",
    ];
    let a = ok(&args);
    assert_eq!(a, ok(&args), "not reproducible");
    let v: Value = serde_json::from_str(&a).unwrap();
    let n = &v["interaction"]["counts"];
    let requests = n["requests"].as_u64().unwrap();
    // 180 s episodes, one request every 5 s after the last closed (2 s to an answer).
    assert!(requests >= 12 * 20, "{v}");
    assert_eq!(n["applied"], n["requests"], "{v}");
    let before = n["error_before"].as_f64().unwrap() / n["told_known"].as_f64().unwrap();
    let after = n["error_after"].as_f64().unwrap() / n["told"].as_f64().unwrap();
    // Over the same beliefs: what the group held against what it was told.
    let known = n["error_after_known"].as_f64().unwrap() / n["told_known"].as_f64().unwrap();
    assert!(
        known < before && after < 15.0,
        "{before} m → {known} m ({after} m over all): {v}"
    );
    assert_eq!(v["interaction"]["rule"], "schedule");

    let e = fails(&[
        "eval",
        "--episodes",
        "2",
        "--commander",
        "oracle",
        "--ask-every",
        "5",
        "--miss",
        "2",
    ]);
    assert!(e.contains("oracle.miss"), "{e}");
    let e = fails(&["eval", "--episodes", "2", "--commander", "oracle"]);
    assert!(e.contains("μ_CI") && e.contains("--ask-every"), "{e}");
}

/// `usg bench bus` runs its whole path briefly: raw Zenoh, and batches of scenario 1's
/// shapes into a real learner's replay pool (none refused, some taken), with the ratio
/// between them. Its speed is BENCHMARKS.md's business, not this test's.
#[test]
fn bench_bus_times_the_learners_path_against_raw_zenoh() {
    let out = ok(&[
        "bench",
        "bus",
        "--seconds",
        "0.5",
        "--steps",
        "50",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let raw = v["reference_transitions_per_s"].as_f64().unwrap();
    let ours = v["learner_transitions_per_s"].as_f64().unwrap();
    assert!(raw > 0.0, "raw Zenoh moved nothing: {v}");
    assert!(ours > 0.0, "nothing reached the replay pool: {v}");
    let ratio = v["ratio"].as_f64().unwrap();
    assert!((ratio - ours / raw).abs() < 1e-9 * ratio.max(1.0), "{v}");
    assert_eq!(v["steps_per_batch"], 50, "{v}");
}
