//! `usg train --population`, run as a user runs it: two members of a short recipe trained
//! in two segments, the worse taking a copy of the better after the first, the better of
//! the last segment copied out; the same command again retrains nothing, and another
//! folder, its members trained side by side, gets the same output byte for byte.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::SystemTime;

const SCENARIO: &str = "name = \"short\"\n[episode]\nsteps = 150\n";
const CONFIG: &str = "batch = 32\nreplay_capacity = 20000\nwarmup_steps = 200\nupdates_per_step = 0.0625\npublish_every = 4\ncheckpoint_every = 10\nmetrics_every = 5\neval_every = 10\neval_episodes = 3\n";
/// The UAVs' actor and critic learning rates of the default learner settings.
const LRS: (f64, f64) = (1e-4, 1e-3);

/// A fresh folder of this test's own (tests may share a process).
fn dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("usg-population-test-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("short.toml"), SCENARIO).unwrap();
    std::fs::write(d.join("learner.toml"), CONFIG).unwrap();
    d
}

/// `usg train --population 2 --exchange-every 4 --episodes 8 --member-jobs JOBS` into
/// `d/out`; its stderr.
fn population(d: &Path, out: &str, jobs: u32) -> String {
    population_with(d, out, jobs, &["--episodes", "8"])
}

/// The same with `extra` arguments (among them `--episodes`).
fn population_with(d: &Path, out: &str, jobs: u32, extra: &[&str]) -> String {
    let p = |f: &str| d.join(f).to_string_lossy().to_string();
    let o = Command::new(env!("CARGO_BIN_EXE_usg"))
        .args([
            "train",
            "--algo",
            "pdrm-maddpg",
            "--scenario",
            &p("short.toml"),
        ])
        .args(["--config", &p("learner.toml"), "--actors", "1"])
        .args(extra)
        .args(["--seed", "3", "--out", &p(out), "--scripted-ugvs", "1"])
        .args(["--population", "2", "--exchange-every", "4"])
        .args(["--member-jobs", &jobs.to_string()])
        .output()
        .expect("running usg train");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "usg train --population failed: {err}");
    err
}

/// population.csv's rows as fields.
fn rows(out: &Path) -> Vec<Vec<String>> {
    let t = std::fs::read_to_string(out.join("population.csv")).unwrap();
    let mut l = t.lines();
    assert_eq!(
        l.next().unwrap(),
        "segment,episodes,uav_updates,member,seed,actor_lr,critic_lr,score,reward_scripted,action"
    );
    l.map(|r| r.split(',').map(String::from).collect())
        .collect()
}

fn lr(cfg: &str, team: &str, key: &str) -> f64 {
    let v: toml::Table = toml::from_str(cfg).unwrap();
    v[team][key].as_float().unwrap()
}

fn modified(p: &Path) -> SystemTime {
    std::fs::metadata(p).unwrap().modified().unwrap()
}

#[test]
fn a_population_exchanges_its_worst_member_and_ends_with_its_best() {
    let d = dir("exchange");
    let err = population(&d, "a", 1);
    let a = d.join("a");
    let r = rows(&a);
    assert_eq!(r.len(), 4, "two members, two segments: {r:?}\n{err}");
    // Member k trains with seed 3 + 1000·k.
    assert_eq!((r[0][3].as_str(), r[0][4].as_str()), ("0", "3"));
    assert_eq!((r[1][3].as_str(), r[1][4].as_str()), ("1", "1003"));

    // After the first segment the member with the lower score took the other's copy.
    let score = |i: usize| -> (f64, f64) { (r[i][7].parse().unwrap(), r[i][8].parse().unwrap()) };
    let (loser, winner) = if score(0) < score(1) { (0, 1) } else { (1, 0) };
    assert_eq!(r[loser][9], format!("copied from {winner}"), "{r:?}");
    assert_eq!(r[winner][9], "kept");
    // Both trained the first segment with the recipe's rates; the copy goes on with the
    // winner's, each multiplied by 0.8 or 1.25.
    for row in &r[..2] {
        let (a, c): (f64, f64) = (row[5].parse().unwrap(), row[6].parse().unwrap());
        assert!(
            (a / LRS.0 - 1.0).abs() < 1e-5 && (c / LRS.1 - 1.0).abs() < 1e-5,
            "{row:?}"
        );
    }
    let cfg = std::fs::read_to_string(a.join(format!("members/{loser}/config.toml"))).unwrap();
    for (key, base) in [("actor_lr", LRS.0), ("critic_lr", LRS.1)] {
        let f = lr(&cfg, "uav", key) / base;
        assert!(
            (f - 0.8).abs() < 1e-5 || (f - 1.25).abs() < 1e-5,
            "{key} × {f}"
        );
        assert!(
            (lr(&cfg, "ugv", key)
                - lr(
                    &std::fs::read_to_string(a.join(format!("members/{winner}/config.toml")))
                        .unwrap(),
                    "ugv",
                    key
                ))
            .abs()
                < 1e-12
        );
    }
    // The copy's history is the winner's up to the exchange, then its own.
    let updates: u64 = r[winner][2].parse().unwrap();
    let history = |k: usize| -> Vec<String> {
        std::fs::read_to_string(a.join(format!("members/{k}/validation.csv")))
            .unwrap()
            .lines()
            .skip(1)
            .filter(|l| l.split(',').next().unwrap().parse::<u64>().unwrap() <= updates)
            .map(String::from)
            .collect()
    };
    assert!(!history(winner).is_empty());
    assert_eq!(history(loser), history(winner));

    // The last segment chose one member, whose run is the output.
    let chosen: Vec<&Vec<String>> = r[2..].iter().filter(|row| row[9] == "chosen").collect();
    assert_eq!(chosen.len(), 1, "{r:?}");
    let c = &chosen[0][3];
    let ck = std::fs::read(a.join("checkpoint.usgc")).unwrap();
    assert_eq!(
        ck,
        std::fs::read(a.join(format!("members/{c}/checkpoint.usgc"))).unwrap()
    );
    assert!(a.join("validation.csv").exists() && a.join("episodes.csv").exists());
    // The members' replay pools are gone; the output keeps the chosen one's.
    for k in 0..2 {
        let m = a.join(format!("members/{k}"));
        assert!(
            !std::fs::read_dir(&m)
                .unwrap()
                .flatten()
                .any(|e| e.file_name().to_string_lossy().starts_with("replay-")),
            "member {k} kept its replay pools"
        );
    }
    assert!(err.contains(&format!("member {c} (seed")), "{err}");

    // The same command again: nothing retrained, nothing exchanged twice.
    let t0 = modified(&a.join("members/0/checkpoint.usgc"));
    let again = population(&d, "a", 1);
    assert!(
        !again.contains("trains") && !again.contains("resumes"),
        "{again}"
    );
    assert_eq!(modified(&a.join("members/0/checkpoint.usgc")), t0);
    assert_eq!(rows(&a), r);

    // Another folder, the two members side by side: the same output byte for byte.
    population(&d, "b", 2);
    assert_eq!(std::fs::read(d.join("b/checkpoint.usgc")).unwrap(), ck);
    assert_eq!(rows(&d.join("b")), r);
    let _ = std::fs::remove_dir_all(&d);
}

/// `--select-by exam`: each member's final checkpoint and `best.usgc` play an exam; the
/// member with the best candidate is the output, that candidate its `best.usgc`, and the
/// scores in population.csv are the exam's.
#[test]
fn an_exam_chooses_the_member_and_its_checkpoint() {
    let d = dir("exam");
    let args = [
        "--episodes",
        "4",
        "--select-by",
        "exam",
        "--exam-episodes",
        "12",
    ];
    let err = population_with(&d, "e", 2, &args);
    let e = d.join("e");
    let r = rows(&e);
    assert_eq!(r.len(), 2, "one segment, two members: {r:?}\n{err}");
    let mut candidates = Vec::new();
    for k in 0..2 {
        let m = e.join(format!("members/{k}"));
        for name in ["checkpoint.usgc", "best.usgc"] {
            assert!(
                err.contains(&format!("exam of member {k}, {name}: ")),
                "{err}"
            );
            let cached = std::fs::read_dir(&m)
                .unwrap()
                .flatten()
                .map(|f| f.file_name().to_string_lossy().to_string())
                .find(|f| f.starts_with(&format!("exam-{}-", name.replace('.', "_"))))
                .unwrap_or_else(|| panic!("member {k} has no exam of {name}"));
            let s: serde_json::Value =
                serde_json::from_slice(&std::fs::read(m.join(&cached)).unwrap()).unwrap();
            assert_eq!(
                (s["episodes"].as_u64(), s["seed0"].as_u64()),
                (Some(12), Some(1_000_000))
            );
            let (w, rw) = (
                s["win_rate"].as_f64().unwrap(),
                s["mean_team_reward"].as_f64().unwrap(),
            );
            candidates.push((w, rw, k, m.join(name)));
        }
    }
    // Each member's score is its better candidate's, as population.csv says.
    for k in 0..2usize {
        let best = candidates[2 * k..2 * k + 2]
            .iter()
            .map(|c| (c.0, c.1))
            .fold((f64::MIN, f64::MIN), |a, b| if b > a { b } else { a });
        let got: (f64, f64) = (r[k][7].parse().unwrap(), r[k][8].parse().unwrap());
        assert!(
            (got.0 - best.0).abs() < 1e-9 && (got.1 - best.1).abs() < 1e-6,
            "member {k}: {got:?} against {best:?}"
        );
    }
    let winner =
        candidates.iter().fold(
            &candidates[0],
            |a, b| if (b.0, b.1) > (a.0, a.1) { b } else { a },
        );
    let chosen: Vec<&Vec<String>> = r.iter().filter(|row| row[9] == "chosen").collect();
    assert_eq!(chosen.len(), 1, "{r:?}");
    assert_eq!(chosen[0][3], winner.2.to_string(), "{r:?}");
    assert_eq!(
        std::fs::read(e.join("best.usgc")).unwrap(),
        std::fs::read(&winner.3).unwrap(),
        "best.usgc is the exam's winner"
    );
    assert_eq!(
        std::fs::read(e.join("checkpoint.usgc")).unwrap(),
        std::fs::read(e.join(format!("members/{}/checkpoint.usgc", winner.2))).unwrap()
    );
    // Again: nothing retrained, the exams read back, the same output.
    let again = population_with(&d, "e", 2, &args);
    assert!(!again.contains("trains"), "{again}");
    assert_eq!(rows(&e), r);
    assert_eq!(
        std::fs::read(e.join("best.usgc")).unwrap(),
        std::fs::read(&winner.3).unwrap()
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_population_refuses_what_it_cannot_run() {
    let d = dir("refuse");
    let p = |f: &str| d.join(f).to_string_lossy().to_string();
    std::fs::write(d.join("no-eval.toml"), "eval_every = 0\n").unwrap();
    for (extra, says) in [
        (vec!["--population", "2", "--free"], "drop --free"),
        (
            vec!["--population", "2", "--exchange-every", "0"],
            "--exchange-every",
        ),
        (vec!["--population", "0"], "at least 2 members"),
        (
            vec!["--population", "2", "--member-jobs", "0"],
            "--member-jobs",
        ),
        (
            vec!["--population", "2", "--config", &p("no-eval.toml")],
            "eval_every",
        ),
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_usg"))
            .args([
                "train",
                "--algo",
                "pdrm-maddpg",
                "--scenario",
                &p("short.toml"),
            ])
            .args(["--episodes", "2"])
            .args(["--out", &p("refused")])
            .args(&extra)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(says),
            "{extra:?}: {err}"
        );
    }
    assert!(!d.join("refused/members").exists());
    let _ = std::fs::remove_dir_all(&d);
}
