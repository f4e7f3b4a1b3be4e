//! `usg study`, run as a user runs it: a short recipe over two training seeds, the same
//! command again (nothing retrained), one more seed, and a comparison.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant, SystemTime};

const SCENARIO: &str = "name = \"short\"\n[episode]\nsteps = 150\n";
const CONFIG: &str = "batch = 32\nreplay_capacity = 20000\nwarmup_steps = 200\nupdates_per_step = 0.0625\npublish_every = 4\ncheckpoint_every = 10\nmetrics_every = 5\neval_every = 20\neval_episodes = 3\n";

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("usg-study-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("short.toml"), SCENARIO).unwrap();
    std::fs::write(d.join("learner.toml"), CONFIG).unwrap();
    d
}

fn usg(args: &[String]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_usg"))
        .args(args)
        .output()
        .expect("running usg")
}

fn ok(args: &[String]) -> (Value, String) {
    let out = usg(args);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "usg {args:?} failed: {err}");
    let v = serde_json::from_slice(&out.stdout).expect("one JSON object on stdout");
    (v, err)
}

fn study(d: &Path, out: &str, seeds: &str, episodes: &str) -> Vec<String> {
    let p = |f: &str| d.join(f).to_string_lossy().to_string();
    [
        "study",
        "--seeds",
        seeds,
        "--out",
        &p(out),
        "--eval-episodes",
        "12",
        "--eval-seed",
        "3",
        "--json",
        "--",
        "--scenario",
        &p("short.toml"),
        "--config",
        &p("learner.toml"),
        "--episodes",
        episodes,
        "--actors",
        "1",
    ]
    .map(String::from)
    .to_vec()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("a number: {v}"))
}

/// The seeds' rows without `train_seconds`, which only the invocation that trained a seed
/// knows.
fn untimed(per_seed: &Value) -> Value {
    let mut p = per_seed.clone();
    for s in p.as_array_mut().unwrap() {
        s["train_seconds"] = Value::Null;
    }
    p
}

fn modified(p: &Path) -> SystemTime {
    std::fs::metadata(p).unwrap().modified().unwrap()
}

/// A study with `--exploit`: each seed's exploit figures are its `usg exploit` output's
/// (from fresh networks and from the run's own UGVs), and the study's worst is theirs.
fn exploit_figures_are_exploits(exploited: &Value) {
    for p in exploited["per_seed"].as_array().unwrap() {
        let run = PathBuf::from(p["run"].as_str().unwrap());
        let e: Value =
            serde_json::from_slice(&std::fs::read(run.join("exploit/exploit.json")).unwrap())
                .unwrap();
        assert_eq!(p["exploit"]["win_rate"], e["win_rate"], "{p}");
        assert_eq!(p["exploit"]["episodes"], 2);
        let starts: Vec<&str> = e["exploiters"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x["start"].as_str().unwrap())
            .collect();
        assert_eq!(starts, ["scratch", "own"]);
        assert_eq!(e["win_rate_scripted"], p["win_rate"]);
        assert_eq!(e["win_rate_own"], p["own"]["win_rate"]);
    }
    let xs: Vec<f64> = exploited["per_seed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| f(&p["exploit"]["win_rate"]))
        .collect();
    assert_eq!(
        f(&exploited["exploit"]["worst"]),
        xs.iter().copied().fold(f64::INFINITY, f64::min)
    );
}

#[test]
fn a_study_trains_each_seed_once_and_reports_the_spread() {
    let d = dir("spread");
    let (v, err) = ok(&study(&d, "a", "5,4", "3"));
    let per = v["per_seed"].as_array().unwrap();
    let seeds: Vec<u64> = per.iter().map(|p| p["seed"].as_u64().unwrap()).collect();
    assert_eq!(seeds, [4, 5], "{err}");
    let wins: Vec<f64> = per.iter().map(|p| f(&p["win_rate"])).collect();
    for p in per {
        let (w, ci) = (f(&p["win_rate"]), p["win_ci"].as_array().unwrap());
        assert!(f(&ci[0]) <= w && w <= f(&ci[1]), "{p}");
        let one = f(&p["one_lock_fraction"]);
        assert!((0.0..=1.0).contains(&one));
        assert_eq!(p["trap"].as_bool().unwrap(), one >= 0.5 && w < 0.2);
    }
    // Two seeds: nothing is trimmed, the IQM is their mean and the median too.
    let mean = (wins[0] + wins[1]) / 2.0;
    assert!((f(&v["iqm"]) - mean).abs() < 1e-12 && (f(&v["median"]) - mean).abs() < 1e-12);
    assert_eq!(f(&v["worst"]), wins[0].min(wins[1]));
    let ci = v["iqm_ci"].as_array().unwrap();
    assert!(
        f(&ci[0]) <= f(&v["iqm"]) && f(&v["iqm"]) <= f(&ci[1]),
        "{v}"
    );
    assert!(f(&ci[0]) >= wins[0].min(wins[1]) - 1e-12 && f(&ci[1]) <= wins[0].max(wins[1]) + 1e-12);
    assert!(f(&v["scripted"]["win_rate"]) >= 0.0);
    let a = d.join("a");
    for s in [4, 5] {
        let run = a.join(format!("seed-{s}"));
        assert!(run.join("checkpoint.usgc").exists() && run.join("train.log").exists());
        assert!(
            !std::fs::read_dir(&run)
                .unwrap()
                .flatten()
                .any(|e| e.file_name().to_string_lossy().starts_with("replay-"))
        );
    }
    assert!(a.join("study.json").exists() && a.join("study.png").exists());
    // The two seeds trained differently.
    assert_ne!(
        std::fs::read(a.join("seed-4/checkpoint.usgc")).unwrap(),
        std::fs::read(a.join("seed-5/checkpoint.usgc")).unwrap()
    );

    // The same command again: nothing retrained, the same figures from the cached tests.
    let t4 = modified(&a.join("seed-4/checkpoint.usgc"));
    let (again, err) = ok(&study(&d, "a", "4,5", "3"));
    assert!(err.contains("2 of 2 seeds already trained"), "{err}");
    assert_eq!(modified(&a.join("seed-4/checkpoint.usgc")), t4);
    assert_eq!(untimed(&again["per_seed"]), untimed(&v["per_seed"]));
    assert!(again["per_seed"][0]["train_seconds"].is_null());
    assert_eq!(again["iqm_ci"], v["iqm_ci"]);

    // Another recipe in the same folder is refused; --seed in the recipe too.
    let out = usg(&study(&d, "a", "4,5", "4"));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("another recipe"),
        "{err}"
    );
    let mut bad = study(&d, "b", "1", "3");
    bad.extend(["--seed", "9"].map(String::from));
    let out = usg(&bad);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--seed"), "{err}");

    // One more seed extends the study; a study compared with itself differs by nothing.
    let (three, err) = ok(&study(&d, "a", "4,5,6", "3"));
    assert!(err.contains("2 of 3 seeds already trained"), "{err}");
    assert_eq!(three["per_seed"].as_array().unwrap().len(), 3);
    // With --exploit each seed's UAVs also meet a UGV best response of their own, from
    // fresh networks and from the run's own UGVs, its figures those of `usg exploit`.
    let mut ex = study(&d, "a", "4,5,6", "3");
    ex.splice(1..1, ["--exploit", "2"].map(String::from));
    let (exploited, _) = ok(&ex);
    exploit_figures_are_exploits(&exploited);
    assert_eq!(
        untimed(&three["per_seed"])[0]["win_rate"],
        exploited["per_seed"][0]["win_rate"]
    );
    let a_s = a.to_string_lossy().to_string();
    let (c, _) = ok(&["study", "compare", &a_s, &a_s, "--json"].map(String::from));
    assert_eq!(f(&c["iqm_diff"]), 0.0);
    assert_eq!(f(&c["probability_of_improvement"]), 0.5);
    // The table of several studies names what each does not share and its spread.
    let out = usg(&["study", "table", &a_s].map(String::from));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let pct = |x: &Value| format!("{:.1}%", 100.0 * f(x));
    let cell = format!("{} / {}", pct(&three["worst"]), pct(&three["median"]));
    assert!(text.contains(&cell) && text.contains("4–6"), "{text}");
    let out = usg(&["study", "table", "no-such-study.json"].map(String::from));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no-such-study.json"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// The processes whose parent is `pid`, from /proc.
fn children(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(child) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else {
            continue;
        };
        // pid (comm) state ppid …: the name may hold spaces, so read after its last ')'.
        let after = &stat[stat.rfind(')').unwrap() + 1..];
        if after.split_whitespace().nth(1) == Some(&pid.to_string()) {
            out.push(child);
        }
    }
    out
}

/// Whether `pid` still runs (a zombie nobody reaped has ended).
fn running(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        let after = &s[s.rfind(')').unwrap() + 1..];
        after.split_whitespace().next() != Some("Z")
    })
}

fn lines(p: &Path) -> usize {
    std::fs::read_to_string(p).map_or(0, |s| s.lines().count())
}

/// A study killed outright (SIGKILL: it can pass nothing on) takes its training run with
/// it: the `usg train` it started is told to stop, saves its checkpoint and ends, rather
/// than training on unseen into a folder that the next study would resume.
#[cfg(target_os = "linux")]
#[test]
fn a_killed_study_ends_the_run_it_started() {
    let d = dir("killed");
    let mut args = study(&d, "k", "7", "100000");
    args.retain(|a| a != "--json");
    let mut s = Command::new(env!("CARGO_BIN_EXE_usg"))
        .args(&args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("starting usg study");
    let episodes = d.join("k/seed-7/episodes.csv");
    let t0 = Instant::now();
    let train = loop {
        let c = children(s.id());
        // Training under way: a header and two episodes in its log.
        if let [pid] = c[..]
            && lines(&episodes) >= 3
        {
            break pid;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the study started no training run that played episodes within 120 s (children {c:?}, {} lines in {})",
            lines(&episodes),
            episodes.display()
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    s.kill().unwrap();
    s.wait().unwrap();
    let t1 = Instant::now();
    while running(train) {
        if t1.elapsed() > Duration::from_secs(60) {
            let _ = Command::new("kill")
                .args(["-9", &train.to_string()])
                .status();
            panic!(
                "the study's training run {train} went on for 60 s after the study was killed ({} lines in {})",
                lines(&episodes),
                episodes.display()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        d.join("k/seed-7/checkpoint.usgc").exists(),
        "the stopped run left no checkpoint to resume from"
    );
    let _ = std::fs::remove_dir_all(&d);
}
