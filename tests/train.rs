//! Integration: a real learner process and real actor processes over Zenoh on loopback.
//! Short episodes and a small learner config keep each test to seconds; every wait has a
//! deadline, none is a fixed sleep.

use serde_json::Value;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use usg_bus_schema::{self as bus, Keys, Metrics, Role, Team, TransitionBatch};
use usg_learner::inlet;
use zenoh::Wait;

const SCENARIO: &str = "name = \"short\"\n[episode]\nsteps = 150\n";
const CONFIG: &str = "batch = 32\nreplay_capacity = 20000\nwarmup_steps = 200\nupdates_per_step = 0.0625\npublish_every = 4\ncheckpoint_every = 10\nmetrics_every = 5\neval_every = 40\neval_episodes = 3\n";

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("usg-train-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("short.toml"), SCENARIO).unwrap();
    std::fs::write(d.join("learner.toml"), CONFIG).unwrap();
    d
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn spawn(args: &[String]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_usg"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting usg")
}

fn learner(d: &Path, run: &str, port: u16, extra: &[&str]) -> Child {
    learner_algo(d, run, port, "pdrm-maddpg", extra)
}

fn learner_algo(d: &Path, run: &str, port: u16, algo: &str, extra: &[&str]) -> Child {
    let mut a: Vec<String> = [
        "learner",
        "--algo",
        algo,
        "--scenario",
        d.join("short.toml").to_str().unwrap(),
        "--config",
        d.join("learner.toml").to_str().unwrap(),
        "--out",
        d.join("out").to_str().unwrap(),
        "--run",
        run,
        "--listen",
        &format!("tcp/127.0.0.1:{port}"),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.extend(extra.iter().map(|s| s.to_string()));
    spawn(&a)
}

fn actor(d: &Path, run: &str, port: u16, id: u32, episodes: u32) -> Child {
    actor_with(d, run, port, id, episodes, &[])
}

fn actor_with(d: &Path, run: &str, port: u16, id: u32, episodes: u32, extra: &[&str]) -> Child {
    let mut a: Vec<String> = [
        "actor",
        "--id",
        &id.to_string(),
        "--scenario",
        d.join("short.toml").to_str().unwrap(),
        "--envs",
        "2",
        "--episodes",
        &episodes.to_string(),
        "--run",
        run,
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.extend(extra.iter().map(|s| s.to_string()));
    spawn(&a)
}

/// Waits for a process to exit, killing it and failing at the deadline; its status, stdout
/// and stderr.
fn wait_exit(
    mut c: Child,
    limit: Duration,
    what: &str,
) -> (std::process::ExitStatus, String, String) {
    // Read both pipes while the process runs: one that writes more than a pipe holds
    // (64 KiB) would otherwise block on its write and never exit.
    let (out, err) = drain(&mut c);
    let t0 = Instant::now();
    loop {
        if let Some(st) = c.try_wait().unwrap() {
            return (st, out.join().unwrap(), err.join().unwrap());
        }
        if t0.elapsed() > limit {
            c.kill().ok();
            c.wait().ok();
            let err = err.join().unwrap_or_default();
            panic!("{what} did not finish within {limit:?}: {err}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Threads that read a child's stdout and stderr to their ends.
fn drain(c: &mut Child) -> (JoinHandle<String>, JoinHandle<String>) {
    fn reader(mut r: impl Read + Send + 'static) -> JoinHandle<String> {
        std::thread::spawn(move || {
            let mut s = String::new();
            r.read_to_string(&mut s).ok();
            s
        })
    }
    (
        reader(c.stdout.take().unwrap()),
        reader(c.stderr.take().unwrap()),
    )
}

/// Waits for a process to exit (killing it at the deadline); it must succeed. Its last
/// stdout line as JSON.
fn finish(c: Child, limit: Duration, what: &str) -> Value {
    let (st, out, err) = wait_exit(c, limit, what);
    assert!(st.success(), "{what} failed ({st}): {err}");
    let last = out
        .lines()
        .last()
        .unwrap_or_else(|| panic!("{what} printed nothing: {err}"));
    serde_json::from_str(last).unwrap()
}

/// Runs `usg ARGS` to its end; it must succeed; its stdout as JSON.
fn usg_json(args: &[&str]) -> Value {
    let out = Command::new(env!("CARGO_BIN_EXE_usg"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "usg {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `usg ARGS` that must fail: its stderr.
fn usg_fails(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_usg"))
        .args(args)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "usg {args:?} succeeded: {err}");
    err
}

fn sigterm(c: &Child) {
    let ok = Command::new("kill")
        .args(["-TERM", &c.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill -TERM failed");
}

/// A test's own Zenoh session on the learner's endpoint, as a person watching would open.
fn watcher(port: u16) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("connect/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]"))
        .unwrap();
    zenoh::open(c).wait().unwrap()
}

type MetricsSub =
    zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// A learner on a free port, and a watcher session subscribed to its metrics.
fn learner_watched(d: &Path, run: &str) -> (u16, Child, zenoh::Session, MetricsSub, Keys) {
    let port = free_port();
    let l = learner(d, run, port, &[]);
    let w = watcher(port);
    let keys = Keys::new(run).unwrap();
    let sub = w
        .declare_subscriber(keys.metrics(Role::Learner, 0))
        .wait()
        .unwrap();
    (port, l, w, sub, keys)
}

/// Waits until the learner's metrics on the bus satisfy `pred`; returns them.
fn wait_metrics(
    sub: &MetricsSub,
    limit: Duration,
    what: &str,
    pred: impl Fn(&Metrics) -> bool,
) -> Metrics {
    let t0 = Instant::now();
    let mut last = None;
    while t0.elapsed() < limit {
        if let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(200))
            && let Ok(m) = bus::decode_json::<Metrics>(&s.payload().to_bytes())
        {
            if pred(&m) {
                return m;
            }
            last = Some(m);
        }
    }
    panic!("learner metrics never showed {what}; last: {last:?}");
}

fn v(m: &Metrics, k: &str) -> f64 {
    m.values.get(k).copied().unwrap_or(f64::NAN)
}

/// Lockstep makes a run reproducible bit for bit: `usg train --lockstep` twice, and the
/// same run as a learner process and two actor processes, end with the same checkpoint,
/// both teams learning (half the episodes against the current UGVs), and each takes exactly
/// `episodes × episode steps` UAV steps.
#[test]
fn lockstep_runs_are_the_same_bit_for_bit_in_one_process_or_three() {
    let d = dir("lockstep");
    let (sc, cfg) = (d.join("short.toml"), d.join("learner.toml"));
    let common = [
        "--algo",
        "pdrm-maddpg",
        "--scenario",
        sc.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--seed",
        "5",
        "--episodes",
        "8",
    ];
    let mix = ["--scripted-ugvs", "0.5"];
    let train = |out: &Path| {
        let mut a: Vec<&str> = vec!["train", "--lockstep", "--actors", "2", "--envs", "2"];
        a.extend(common);
        a.extend(mix);
        a.extend(["--out", out.to_str().unwrap()]);
        usg_json(&a)
    };
    let (one, two) = (d.join("one"), d.join("two"));
    let c1 = train(&one);
    let c2 = train(&two);
    // The learner and two actors as processes, on the same schedule.
    let port = free_port();
    let mut a: Vec<String> = ["learner", "--lockstep", "2", "--run", "ls"]
        .map(String::from)
        .to_vec();
    a.extend(common.map(String::from));
    a.extend(
        [
            "--out",
            d.join("three").to_str().unwrap(),
            "--listen",
            &format!("tcp/127.0.0.1:{port}"),
        ]
        .map(String::from),
    );
    let learner = spawn(&a);
    let mut extra = vec!["--lockstep", "2", "--seed", "5"];
    extra.extend(mix);
    let actors: Vec<Child> = (0..2)
        .map(|id| actor_with(&d, "ls", port, id, 1000, &extra))
        .collect();
    let c3 = finish(learner, Duration::from_secs(240), "the lockstep learner");
    for (id, a) in actors.into_iter().enumerate() {
        finish(a, Duration::from_secs(30), &format!("lockstep actor {id}"));
    }
    for c in [&c1, &c2, &c3] {
        assert_eq!(c["uav_steps"], 8 * 150, "{c}");
        assert!(c["uav_updates"].as_u64().unwrap() > 0, "{c}");
        assert!(c["ugv_updates"].as_u64().unwrap() > 0, "{c}");
        assert_eq!(c["dropped_batches"], 0, "{c}");
        assert_eq!(c["rejected"], 0, "{c}");
    }
    let bytes = |run: &str| std::fs::read(d.join(run).join("checkpoint.usgc")).unwrap();
    let first = bytes("one");
    assert!(
        bytes("two") == first,
        "two `usg train --lockstep` runs differ"
    );
    assert!(
        bytes("three") == first,
        "the run as three processes differs from the one in one process"
    );
}

#[test]
fn learner_and_two_actors_train_and_account_for_every_step() {
    let d = dir("two");
    let run = "t-two";
    let (port, l, w, sub, keys) = learner_watched(&d, run);
    let a0 = actor(&d, run, port, 0, 12);
    let a1 = actor(&d, run, port, 1, 12);

    // Training starts; then messages no learner should accept arrive on the transitions
    // key: garbage, a foreign schema version, a batch holding NaN, a batch of another
    // shape, a well-formed batch with an action no actor can take.
    wait_metrics(&sub, Duration::from_secs(60), "updates", |m| {
        v(m, "uav_updates") >= 5.0
    });
    put_six_refusable_batches(&w, &keys);
    let before = wait_metrics(&sub, Duration::from_secs(30), "6 rejected", |m| {
        v(m, "bus_rejected") >= 6.0
    });
    assert_eq!(v(&before, "bus_implausible_action"), 1.0, "{before:?}");
    assert_eq!(v(&before, "bus_implausible_reward"), 0.0, "{before:?}");
    // Episode reports of an actor that delivered no step: they wait for steps that never
    // come, the flood beyond what may wait is refused, and none spends the budget.
    let flood = inlet::MAX_UNEARNED_PER_ACTOR as u64 + 6;
    put_episode_reports(&w, &keys, 77, flood);
    let refused = wait_metrics(&sub, Duration::from_secs(30), "6 unearned", |m| {
        v(m, "bus_unearned_episodes") >= 6.0
    });
    assert_eq!(v(&refused, "bus_unearned_episodes"), 6.0, "{refused:?}");

    let s0 = finish(a0, Duration::from_secs(120), "actor 0");
    let s1 = finish(a1, Duration::from_secs(120), "actor 1");
    let sent: u64 = [&s0, &s1]
        .iter()
        .map(|s| s["sent_uav_steps"].as_u64().unwrap())
        .sum();
    // Every step sent is in the pool or counted as dropped.
    let settled = wait_metrics(&sub, Duration::from_secs(60), "every step", |m| {
        v(m, "uav_steps") + v(m, "bus_dropped_steps") >= sent as f64
    });
    assert!(
        v(&settled, "uav_updates") > v(&before, "uav_updates"),
        "training went on"
    );
    sigterm(&l);
    let c = finish(l, Duration::from_secs(60), "learner");
    let inserted = c["uav_steps"].as_u64().unwrap();
    let dropped = c["dropped_steps"].as_u64().unwrap();
    assert_eq!(inserted + dropped, sent, "learner {c}, actors {s0} {s1}");
    assert_eq!(c["lost_batches"].as_u64().unwrap(), 0, "{c}");
    assert_eq!(c["rejected"].as_u64().unwrap(), 6, "{c}");
    assert_eq!(
        c["episodes"].as_u64().unwrap(),
        24,
        "2 actors × 12 episodes: {c}"
    );
    assert!(c["uav_updates"].as_u64().unwrap() > 10, "{c}");
    assert!(c["ugv_updates"].as_u64().unwrap() > 10, "{c}");
    // The actors moved to newer weights while they played.
    for s in [&s0, &s1] {
        assert!(
            s["last_version"].as_u64() > s["first_version"].as_u64()
                && s["versions_seen"].as_u64().unwrap() > 1,
            "{s}"
        );
    }
    check_run_outputs(&d.join("out"));
    w.close().wait().ok();
}

/// `n` episode reports of actor `id`, on its own metrics key, that no step backs.
fn put_episode_reports(w: &zenoh::Session, keys: &Keys, id: u32, n: u64) {
    for k in 0..n {
        let m = Metrics {
            schema_version: bus::SCHEMA_VERSION,
            role: Role::Actor,
            id,
            step: k,
            values: [(bus::EPISODE_REWARD.to_string(), 1.0)].into(),
        };
        w.put(keys.metrics(Role::Actor, id), bus::encode_json(&m))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
    }
}

/// Six messages no learner should accept, on the transitions keys: garbage, a foreign
/// schema version, a well-formed batch on another actor's key, a batch holding NaN, a
/// batch of another shape, and a well-formed batch whose action (5) no actor can take.
fn put_six_refusable_batches(w: &zenoh::Session, keys: &Keys) {
    let tkey = keys.transitions(Team::Uav, 77);
    w.put(&tkey, b"definitely not a batch".to_vec())
        .wait()
        .unwrap();
    let mut foreign = b"USGb".to_vec();
    foreign.extend_from_slice(&99u16.to_le_bytes());
    foreign.extend_from_slice(&[0; 16]);
    w.put(&tkey, foreign).wait().unwrap();
    let mut nan = TransitionBatch {
        team: Team::Uav,
        actor_id: 77,
        policy_version: 0,
        seq: 0,
        steps: 1,
        n_agents: 6,
        obs_dim: 19,
        act_dim: 1,
        obs: vec![0.0; 6 * 19],
        act: vec![0.0; 6],
        reward: vec![0.0; 6],
        team_reward: vec![0.0],
        next_obs: vec![0.0; 6 * 19],
        terminal: vec![false],
        volition: vec![bus::Volition::Autonomous],
    };
    // A well-formed batch that says it is actor 77's, on actor 0's key.
    w.put(
        keys.transitions(Team::Uav, 0),
        bus::encode_bulk(&bus::Bulk::Transitions(nan.clone())),
    )
    .wait()
    .unwrap();
    // On its own key, finite and of the right shape, but with an action beyond [−1, 1].
    let mut wild = nan.clone();
    wild.act[2] = 5.0;
    w.put(&tkey, bus::encode_bulk(&bus::Bulk::Transitions(wild)))
        .wait()
        .unwrap();
    nan.obs[3] = f32::NAN;
    // encode_bulk does not validate; decode_bulk on the learner side must refuse it.
    w.put(
        &tkey,
        bus::encode_bulk(&bus::Bulk::Transitions(nan.clone())),
    )
    .wait()
    .unwrap();
    let mut narrow = nan;
    narrow.obs = vec![0.0; 6 * 15];
    narrow.next_obs = vec![0.0; 6 * 15];
    narrow.obs_dim = 15; // the paper's width, not scenario 1's
    w.put(&tkey, bus::encode_bulk(&bus::Bulk::Transitions(narrow)))
        .wait()
        .unwrap();
}

/// What a finished run leaves in its folder: a TensorBoard log with more than its header,
/// the validation log and best checkpoint, and an episode log whose team reward terms add
/// up to the episode's reward.
fn check_run_outputs(out: &Path) {
    // The TensorBoard log exists and holds more than the file header.
    let tb: Vec<_> = std::fs::read_dir(out.join("tb")).unwrap().collect();
    assert_eq!(tb.len(), 1);
    let len = tb[0].as_ref().unwrap().metadata().unwrap().len();
    assert!(len > 1000, "event file has {len} bytes");
    check_validation(out);
    // The episode log holds the reward split by term, and its team terms add up.
    let value = |c: &str| -> Vec<f64> {
        episodes_column(out, c)
            .into_iter()
            .map(|x| x.unwrap_or(f64::NAN))
            .collect()
    };
    let terms = [
        "r_team_detect",
        "r_team_lock",
        "r_team_all_locked",
        "r_team_lock_event",
        "r_team_separation",
        "r_team_worse_progress",
    ]
    .map(value);
    for (row, total) in value("episode_reward").into_iter().enumerate() {
        let sum: f64 = terms.iter().map(|t| t[row]).sum();
        assert!(
            (sum - total).abs() < 1e-3 * total.abs().max(1.0),
            "episode row {row}: terms add to {sum}, the reward is {total}"
        );
    }
}

/// Validation during training, as `OUT/validation.csv` and `OUT/best.usgc` hold it.
fn check_validation(out: &Path) {
    // Validation during training: a line per evaluation (every 40 updates and at the
    // end), win rates in [0, 1], and the best one kept as a checkpoint.
    let val = std::fs::read_to_string(out.join("validation.csv")).unwrap();
    let lines: Vec<&str> = val.lines().collect();
    assert!(
        lines[0].starts_with("uav_updates,episodes,win_scripted"),
        "{val}"
    );
    assert!(lines.len() >= 3, "{val}");
    // `win_self` may be empty while the UGVs have never been updated; by the end they have.
    for l in &lines[1..] {
        let cells: Vec<f64> = l
            .split(',')
            .map(|c| {
                if c.is_empty() {
                    f64::NAN
                } else {
                    c.parse().unwrap()
                }
            })
            .collect();
        assert_eq!(cells[1], 3.0, "{l}");
        assert!((0.0..=1.0).contains(&cells[2]), "{l}");
        assert!(cells[5].is_finite() && cells[6].is_finite(), "{l}");
    }
    let last: Vec<&str> = lines.last().unwrap().split(',').collect();
    assert!(
        last[3]
            .parse::<f64>()
            .is_ok_and(|w| (0.0..=1.0).contains(&w)),
        "the UGVs have learned by the end: {val}"
    );
    // `best.usgc` is the first line with the highest win rate against the scripted evader;
    // `best-both.usgc` the first with the highest lower of the two win rates.
    let rows: Vec<(u64, f64, Option<f64>)> = lines[1..]
        .iter()
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            (
                c[0].parse().unwrap(),
                c[2].parse().unwrap(),
                c[3].parse().ok(),
            )
        })
        .collect();
    let first_max = |score: &dyn Fn(&(u64, f64, Option<f64>)) -> Option<f64>| {
        let mut best: Option<(f64, u64)> = None;
        for r in &rows {
            if let Some(x) = score(r)
                && best.is_none_or(|(b, _)| x > b)
            {
                best = Some((x, r.0));
            }
        }
        best.unwrap().1
    };
    let updates_of = |f: &str| {
        usg_learner::checkpoint::Checkpoint::load(&out.join(f))
            .unwrap()
            .counters
            .uav_updates
    };
    assert_eq!(updates_of("best.usgc"), first_max(&|r| Some(r.1)), "{val}");
    assert_eq!(
        updates_of("best-both.usgc"),
        first_max(&|r| r.2.map(|own| r.1.min(own))),
        "{val}"
    );
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint() {
    let d = dir("resume");
    let run = "t-resume";
    let (port, l, w, sub, _keys) = learner_watched(&d, run);
    let a = actor(&d, run, port, 0, 100);
    // Past the second periodic checkpoint (every 10 updates), then SIGKILL: no clean exit.
    wait_metrics(&sub, Duration::from_secs(90), "25 updates", |m| {
        v(m, "uav_updates") >= 25.0
    });
    let mut l = l;
    l.kill().unwrap();
    l.wait().unwrap();
    let mut a = a;
    a.kill().unwrap();
    a.wait().unwrap();
    let ck = usg_learner::checkpoint::Checkpoint::load(&d.join("out")).unwrap();
    let c1 = ck.counters;
    assert!(
        c1.uav_updates >= 20 && c1.uav_updates.is_multiple_of(10),
        "{c1:?}"
    );
    assert!(c1.version > 1 && c1.episodes > 0, "{c1:?}");
    drop(sub);
    w.close().wait().ok();

    // Restarted on the same folder: it resumes, and the counters carry on from there.
    let port = free_port();
    let l = learner(
        &d,
        run,
        port,
        &["--episodes", &(c1.episodes + 24).to_string()],
    );
    let a = actor(&d, run, port, 0, 100);
    let c2 = finish(l, Duration::from_secs(120), "restarted learner");
    finish(a, Duration::from_secs(60), "actor");
    assert!(
        c2["uav_updates"].as_u64().unwrap() > c1.uav_updates,
        "{c2} after {c1:?}"
    );
    // Weights go out every `publish_every` (4) updates and each publication is one version:
    // the restored version carries on by exactly the publications since the checkpoint.
    let u2 = c2["uav_updates"].as_u64().unwrap();
    assert_eq!(
        c2["version"].as_u64().unwrap(),
        c1.version + u2 / 4 - c1.uav_updates / 4,
        "{c2} after {c1:?}"
    );
    assert!(c2["episodes"].as_u64().unwrap() >= c1.episodes + 24, "{c2}");
    assert!(c2["uav_steps"].as_u64().unwrap() > c1.uav_steps, "{c2}");
    // The clean exit wrote the UAVs' replay pool: every step inserted since the restart
    // (the killed learner left none), for the next resume to read.
    let replay = std::fs::read(d.join("out/replay-uav.bin")).unwrap();
    assert_eq!(&replay[..4], b"USGr");
    let count = u64::from_le_bytes(replay[30..38].try_into().unwrap());
    let since = c2["uav_steps"].as_u64().unwrap() - c1.uav_steps;
    assert_eq!(count, since.min(20_000), "{c2}");
    // The checkpoint on disk is the final one and evaluates as a policy.
    let e = usg_json(&[
        "eval",
        "--uav",
        d.join("out").to_str().unwrap(),
        "--ugv",
        "scripted",
        "--scenario",
        d.join("short.toml").to_str().unwrap(),
        "--episodes",
        "4",
        "--json",
    ]);
    assert!(
        e["uav_policy"]
            .as_str()
            .unwrap()
            .starts_with("pdrm-maddpg@"),
        "{e}"
    );
    assert_eq!(e["episodes"], 4);
}

/// The opponent pools over the bus: the learner freezes UGV and UAV snapshots, an actor
/// draws the scripted evader, past UGV snapshots, past UAV snapshots (both fetched from the
/// learner on demand) and the current teams, every draw is in the episode log, and a team
/// playing a frozen snapshot sends no transitions for it.
#[test]
fn actors_draw_past_snapshots_from_the_learners_pool() {
    let d = dir("pool");
    std::fs::write(
        d.join("learner.toml"),
        format!("{CONFIG}pool_every = 10\npool_size = 3\nuav_pool_every = 10\n"),
    )
    .unwrap();
    let run = "t-pool";
    let (port, l, w, sub, keys) = learner_watched(&d, run);
    // A stock subscriber sees the pool's membership as JSON.
    let pool_sub = w.declare_subscriber(keys.pool(Team::Ugv)).wait().unwrap();
    let uav_pool_sub = w.declare_subscriber(keys.pool(Team::Uav)).wait().unwrap();
    let a = actor_with(
        &d,
        run,
        port,
        0,
        30,
        &[
            "--scripted-ugvs",
            "0.2",
            "--past-ugvs",
            "0.4",
            "--past-uavs",
            "0.2",
        ],
    );
    let s = finish(a, Duration::from_secs(180), "actor");
    let draws: Vec<u64> = s["opponent_draws"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    assert_eq!(draws.iter().sum::<u64>(), 30, "{s}");
    assert!(draws.iter().all(|&n| n > 0), "every kind drawn: {s}");
    assert!(s["snapshots_fetched"].as_u64().unwrap() >= 2, "{s}");
    assert_eq!(s["snapshot_failures"], 0, "{s}");
    // Every episode has one length: a team sends the steps of the copies it played live.
    let steps = s["env_steps"].as_u64().unwrap();
    let len = steps / 30;
    assert_eq!(len * 30, steps, "{s}");
    assert_eq!(
        s["sent_uav_steps"].as_u64().unwrap(),
        steps - draws[3] * len,
        "{s}"
    );
    assert_eq!(
        s["sent_ugv_steps"].as_u64().unwrap(),
        steps - (draws[0] + draws[1]) * len,
        "{s}"
    );
    for (sub, team) in [(&pool_sub, Team::Ugv), (&uav_pool_sub, Team::Uav)] {
        let p: bus::Pool = loop {
            let sample = sub
                .recv_timeout(Duration::from_secs(10))
                .unwrap()
                .expect("a pool message within 10 s");
            let p: bus::Pool = bus::decode_json(&sample.payload().to_bytes()).unwrap();
            if !p.ids.is_empty() {
                break p;
            }
        };
        assert_eq!(p.team, team);
        assert!(
            p.ids.len() <= 3 && p.ids.iter().all(|id| id % 10 == 0),
            "{p:?}"
        );
    }
    wait_metrics(&sub, Duration::from_secs(30), "30 episodes", |m| {
        v(m, "episodes") >= 30.0
    });
    sigterm(&l);
    let c = finish(l, Duration::from_secs(60), "learner");
    // Flushes in which every copy played a scripted or frozen opponent carry no UGV
    // batch; that must not read as lost batches.
    assert_eq!(c["lost_batches"].as_u64().unwrap(), 0, "{c}");
    let mut seen = [0u64; 4];
    for o in episodes_column(&d.join("out"), "opponent") {
        seen[o.expect("an opponent in every episode row") as usize] += 1;
    }
    assert_eq!(seen.to_vec(), draws, "the log holds the actor's draws");
    w.close().wait().ok();
}

/// `usg commander` as its own process: reports reach it and answers come back over Zenoh,
/// a stock subscriber reads both as JSON, the actors' beliefs take the answers in, a killed
/// commander stalls nothing, and a restarted one picks up.
#[test]
fn a_commander_process_answers_and_its_absence_stalls_nothing() {
    let d = dir("commander");
    let run = "t-commander";
    let (port, l, w, sub, keys) = learner_watched(&d, run);
    let ep = format!("tcp/127.0.0.1:{port}");
    let log = d.join("interactions.jsonl");
    let commander = || {
        spawn(
            &[
                "commander",
                "--run",
                run,
                "--connect",
                &ep,
                "--log",
                log.to_str().unwrap(),
            ]
            .map(String::from),
        )
    };
    let status = w
        .declare_subscriber(keys.status(Role::Commander, 0))
        .wait()
        .unwrap();
    let reports = w.declare_subscriber(keys.all_reports()).wait().unwrap();
    let answers = w.declare_subscriber(keys.all_intentions()).wait().unwrap();
    let ask = ["--ask-every", "2", "--oracle-truth"];

    let c = commander();
    wait_running(&status, "the commander");
    let s = finish(
        actor_with(&d, run, port, 0, 6, &ask),
        Duration::from_secs(120),
        "actor 0",
    );
    let n = &s["interaction"];
    let count = |k: &str| n[k].as_u64().unwrap();
    // Six 15 s episodes (per copy), a request every 2 s after the last closed, each
    // answer applying 2 s after its report (or later, as the bus goes): at least two a
    // copy-episode.
    assert!(count("requests") >= 6 * 2, "{s}");
    assert!(count("applied") > 0 && count("told") > 0, "{s}");
    assert_eq!(s["rejected_intentions"], 0, "{s}");
    // The answers' positions (5 m noise, 2 s old) are closer to the truth than what the
    // group held before them.
    let before = n["error_before"].as_f64().unwrap() / count("told_known").max(1) as f64;
    let after = n["error_after"].as_f64().unwrap() / count("told") as f64;
    assert!(after < 25.0, "{s}");
    if count("told_known") > 0 {
        let known = n["error_after_known"].as_f64().unwrap() / count("told_known") as f64;
        assert!(known < before, "{s}");
    }
    // A stock subscriber reads both directions as JSON.
    let r: bus::SituationReport = next_json(&reports, "a report");
    assert_eq!(r.uavs.len(), 6);
    let i: bus::Intention = next_json(&answers, "an answer");
    assert_eq!(i.source, bus::Source::Oracle);

    // Killed: the next actor plays its episodes all the same, every request unanswered.
    let mut c = c;
    c.kill().unwrap();
    c.wait().unwrap();
    let t0 = Instant::now();
    let s = finish(
        actor_with(&d, run, port, 1, 4, &ask),
        Duration::from_secs(120),
        "actor 1 without a commander",
    );
    let n = &s["interaction"];
    assert!(n["requests"].as_u64().unwrap() > 0, "{s}");
    assert_eq!(n["answers"], 0, "{s}");
    assert_eq!(n["unanswered"], n["requests"], "{s}");
    eprintln!("4 episodes without a commander in {:?}", t0.elapsed());

    // Restarted: it picks up with the next requests.
    let c = commander();
    wait_running(&status, "the restarted commander");
    let s = finish(
        actor_with(&d, run, port, 2, 4, &ask),
        Duration::from_secs(120),
        "actor 2",
    );
    assert!(s["interaction"]["applied"].as_u64().unwrap() > 0, "{s}");
    sigterm(&c);
    let cs = finish(c, Duration::from_secs(30), "commander");
    assert!(cs["answered"].as_u64().unwrap() > 0, "{cs}");
    assert_eq!(cs["rejected"], 0, "{cs}");
    check_interaction_log(&log, cs["answered"].as_u64().unwrap());

    wait_metrics(&sub, Duration::from_secs(30), "14 episodes", |m| {
        v(m, "episodes") >= 14.0
    });
    sigterm(&l);
    finish(l, Duration::from_secs(60), "learner");
    // The episode log carries the exchanges.
    assert!(episodes_column_sum(&d.join("out"), "ci_requests") > 0.0);
    let _ = std::fs::remove_dir_all(&d);
}

/// Waits up to 30 s for a role's status on `status` to say it is running.
fn wait_running(status: &MetricsSub, what: &str) {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(30) {
        if let Ok(Some(s)) = status.recv_timeout(Duration::from_millis(200))
            && let Ok(st) = bus::decode_json::<bus::Status>(&s.payload().to_bytes())
            && st.state == bus::RoleState::Running
        {
            return;
        }
    }
    panic!("{what} never said it was running");
}

/// The next message on `sub` (within 5 s), decoded from JSON as a stock client would.
fn next_json<T: bus::JsonMessage>(sub: &MetricsSub, what: &str) -> T {
    let s = sub
        .recv_timeout(Duration::from_secs(5))
        .unwrap()
        .unwrap_or_else(|| panic!("{what} never came"));
    bus::decode_json(&s.payload().to_bytes()).unwrap_or_else(|e| panic!("{what}: {e}"))
}

/// The commander's interaction log: a line per exchange (at least `answered`), each with
/// its report, and answers that carry orders.
fn check_interaction_log(log: &Path, answered: u64) {
    let lines: Vec<Value> = std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(lines.len() as u64 >= answered, "{}", lines.len());
    assert!(lines.iter().all(|l| l["report"]["requesters"].is_array()));
    assert!(lines.iter().any(|l| l["answer"]["orders"].is_array()));
}

/// One column of a run's episode log, a value per episode row (none where the cell is
/// empty or not a number).
fn episodes_column(out: &Path, column: &str) -> Vec<Option<f64>> {
    let eps = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    let head: Vec<&str> = eps.lines().next().unwrap().split(',').collect();
    let col = head
        .iter()
        .position(|h| *h == column)
        .unwrap_or_else(|| panic!("no column {column} in {head:?}"));
    eps.lines()
        .skip(1)
        .map(|l| l.split(',').nth(col)?.parse::<f64>().ok())
        .collect()
}

/// The sum of one column of a run's episode log, over the rows that hold a number.
fn episodes_column_sum(out: &Path, column: &str) -> f64 {
    episodes_column(out, column).into_iter().flatten().sum()
}

/// `usg train --algo pdrm-maddpg-ci --init-from DIR`, as a user starts CI from a trained
/// PDRM-MADDPG run: the in-process oracle answers, the records reach the learner, the run
/// folder holds the interaction log and a checkpoint with μ_CI, and `usg eval --commander
/// oracle` asks with that μ_CI.
#[test]
fn a_ci_run_starts_from_a_trained_run_and_asks_with_its_mu_ci() {
    let d = dir("ci");
    let stderr = std::cell::RefCell::new(String::new());
    let run = |args: &[&str]| -> String {
        let out = Command::new(env!("CARGO_BIN_EXE_usg"))
            .args(args)
            .output()
            .unwrap();
        *stderr.borrow_mut() = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "usg {args:?}: {}", stderr.borrow());
        String::from_utf8(out.stdout).unwrap()
    };
    let sc = d.join("short.toml");
    let cfg = d.join("learner.toml");
    let (base, ci) = (d.join("base"), d.join("ci"));
    let common = |out: &Path| -> Vec<String> {
        [
            "train",
            "--scenario",
            sc.to_str().unwrap(),
            "--config",
            cfg.to_str().unwrap(),
            "--actors",
            "1",
            "--envs",
            "2",
            "--out",
            out.to_str().unwrap(),
        ]
        .map(String::from)
        .to_vec()
    };
    let mut a = common(&base);
    a.extend(["--algo", "pdrm-maddpg", "--episodes", "4"].map(String::from));
    run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let mut a = common(&ci);
    a.extend(
        [
            "--algo",
            "pdrm-maddpg-ci",
            "--episodes",
            "6",
            "--init-from",
            base.to_str().unwrap(),
        ]
        .map(String::from),
    );
    let c: Value =
        serde_json::from_str(run(&a.iter().map(String::as_str).collect::<Vec<_>>()).trim())
            .unwrap();
    assert!(c["episodes"].as_u64().unwrap() >= 6, "{c}");
    check_ci_started_from(&stderr.borrow(), &base, &ci);
    // The episode log counts the exchanges; the checkpoint holds μ_CI.
    assert!(episodes_column_sum(&ci, "ci_applied") > 0.0);
    let e: Value = serde_json::from_str(
        run(&[
            "eval",
            "--uav",
            ci.to_str().unwrap(),
            "--ugv",
            "scripted",
            "--scenario",
            sc.to_str().unwrap(),
            "--episodes",
            "4",
            "--commander",
            "oracle",
            "--json",
        ])
        .trim(),
    )
    .unwrap();
    assert_eq!(e["interaction"]["rule"], "mu_ci", "{e}");
    // Asked by μ_CI, without exploration (its value clears the cost while B is unspent;
    // that μ_CI fits R_CI is learner/tests/ci.rs).
    assert!(
        e["interaction"]["counts"]["requests"].as_u64().unwrap() > 0,
        "{e}"
    );
    // A PDRM-MADDPG folder has no μ_CI to ask with.
    let out = Command::new(env!("CARGO_BIN_EXE_usg"))
        .args([
            "eval",
            "--uav",
            base.to_str().unwrap(),
            "--scenario",
            sc.to_str().unwrap(),
            "--episodes",
            "2",
            "--commander",
            "oracle",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    acs_acl_follows(&d, &ci);
    let _ = std::fs::remove_dir_all(&d);
}

/// What a CI run started from `base` shows in its log `err` and folder `ci`: the learner
/// took records into D_CI (its summary's last `ci/interactions`), it started from the
/// trained run's replay pool as well as its networks, and the oracle answered, every
/// exchange logged.
fn check_ci_started_from(err: &str, base: &Path, ci: &Path) {
    let n: f64 = err
        .split("ci/interactions ")
        .nth(1)
        .and_then(|t| t.split(',').next())
        .and_then(|t| t.trim().parse().ok())
        .unwrap_or_else(|| panic!("no ci/interactions in {err}"));
    assert!(n > 0.0, "{err}");
    let from = base.join("replay-uav.bin").display().to_string();
    let restored: u64 = err
        .lines()
        .find(|l| l.contains("replay: restored") && l.contains(&from))
        .and_then(|l| l.split("restored ").nth(1)?.split(' ').next()?.parse().ok())
        .unwrap_or_else(|| panic!("no UAV replay restored from {from}: {err}"));
    assert!(restored > 0, "{err}");
    let log = std::fs::read_to_string(ci.join("interactions.jsonl")).unwrap();
    let answered = log
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|l| l["outcome"] == "answered")
        .count();
    assert!(answered > 0, "{log}");
}

/// Then ALE, as the paper's schedule goes: `acs-acl` from the CI run `ci`, its critics
/// widened by the channel, its replay padded, its UAV actors fresh.
fn acs_acl_follows(d: &Path, ci: &Path) {
    let out = Command::new(env!("CARGO_BIN_EXE_usg"))
        .args([
            "train",
            "--algo",
            "acs-acl",
            "--episodes",
            "4",
            "--actors",
            "1",
        ])
        .args(["--envs", "2", "--init-from", ci.to_str().unwrap()])
        .args(["--scenario", d.join("short.toml").to_str().unwrap()])
        .args(["--config", d.join("learner.toml").to_str().unwrap()])
        .args(["--out", d.join("acs").to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "acs-acl --init-from: {err}");
    let c: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(c["episodes"].as_u64().unwrap() >= 4, "{c}");
    assert!(c["uav_updates"].as_u64().unwrap() > 0, "{c}");
    assert!(
        err.contains("its critics widened by the channel, the UAVs' actors fresh"),
        "{err}"
    );
    let from = ci.join("replay-uav.bin").display().to_string();
    assert!(
        err.lines()
            .any(|l| l.contains("replay: restored") && l.contains(&from)),
        "no UAV replay restored from {from}: {err}"
    );
}

/// The ACS-ACL family over the bus, as separate processes: a `fre-ci` learner's actor never
/// publishes a report even when told to ask (CI is frozen), and its UAV steps carry the
/// channel (the learner takes them: none rejected); the volition pool is refilled from the
/// replay pool and saved with it.
#[test]
fn fre_ci_never_publishes_a_report_and_its_steps_carry_the_channel() {
    let d = dir("fre-ci");
    let run = "t-fre-ci";
    let port = free_port();
    std::fs::write(
        d.join("learner.toml"),
        format!("{CONFIG}[vsbp]\nrefill_every = 20\nrefill = 50\n"),
    )
    .unwrap();
    let l = learner_algo(&d, run, port, "fre-ci", &[]);
    let w = watcher(port);
    let keys = Keys::new(run).unwrap();
    let sub = w
        .declare_subscriber(keys.metrics(Role::Learner, 0))
        .wait()
        .unwrap();
    let reports = w.declare_subscriber(keys.all_reports()).wait().unwrap();
    let a = finish(
        actor_with(&d, run, port, 0, 8, &["--ask-every", "1", "--oracle-truth"]),
        Duration::from_secs(120),
        "actor 0",
    );
    assert_eq!(a["interaction"]["requests"], 0, "{a}");
    let m = wait_metrics(&sub, Duration::from_secs(30), "the actor's steps", |m| {
        v(m, "uav_steps") >= 8.0 * 150.0
    });
    assert_eq!(v(&m, "bus_rejected"), 0.0, "{m:?}");
    assert!(v(&m, "uav_updates") >= 40.0, "{m:?}");
    sigterm(&l);
    let c = finish(l, Duration::from_secs(60), "learner");
    assert_eq!(c["rejected"], 0, "{c}");
    assert!(
        reports.try_recv().unwrap().is_none(),
        "a fre-ci actor published a situation report"
    );
    // The volition pool came from the replay pool, 50 steps per 20 updates.
    let vsbp = d.join("out").join("replay-vsbp.bin");
    let updates = c["uav_updates"].as_u64().unwrap();
    let size = std::fs::metadata(&vsbp).unwrap().len();
    let uav = std::fs::metadata(d.join("out").join("replay-uav.bin"))
        .unwrap()
        .len();
    let steps = c["uav_steps"].as_u64().unwrap();
    let per_step = uav as f64 / steps as f64;
    let held = (size as f64 / per_step).round() as u64;
    assert_eq!(
        held,
        updates / 20 * 50,
        "{size} bytes for {updates} updates"
    );
    // `usg eval` plays the trained ALE policy.
    let e = usg_json(&[
        "eval",
        "--uav",
        d.join("out").to_str().unwrap(),
        "--scenario",
        d.join("short.toml").to_str().unwrap(),
        "--episodes",
        "2",
        "--json",
    ]);
    assert!(e["uav_policy"].as_str().unwrap().contains("fre-ci"), "{e}");
    // `usg compare` tabulates and draws it, and keeps the evaluation in the run folder.
    let run_dir = d.join("out");
    let group = format!("FRE-CI={}", run_dir.display());
    let compare = || {
        usg_json(&[
            "compare",
            "--group",
            &group,
            "--scenario",
            d.join("short.toml").to_str().unwrap(),
            "--episodes",
            "3",
            "--out",
            d.join("fig").to_str().unwrap(),
            "--json",
        ])
    };
    let r = compare();
    assert_eq!(r[0]["label"], "FRE-CI", "{r}");
    assert_eq!(r[0]["episodes"], 3, "{r}");
    for f in ["fig-wins.png", "fig-rewards.png"] {
        assert!(std::fs::metadata(d.join(f)).unwrap().len() > 5_000, "{f}");
    }
    let cached = std::fs::read_dir(&run_dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .find(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with("compare-scripted-")
        })
        .expect("the evaluation cached in the run folder")
        .path();
    let before = std::fs::metadata(&cached).unwrap().modified().unwrap();
    assert_eq!(compare(), r, "the cached evaluation gives the same figures");
    assert_eq!(
        std::fs::metadata(&cached).unwrap().modified().unwrap(),
        before
    );
    w.close().wait().ok();
    let _ = std::fs::remove_dir_all(&d);
}

/// An actor told nothing about asking takes its rule from the run it joins: under a
/// `pdrm-maddpg-ci` learner its copies ask (as μ_CI says; no commander runs here, so every
/// request goes unanswered and is counted), and `--no-ask` keeps them quiet; an actor of a
/// `pdrm-maddpg` run (the other tests) never asks.
#[test]
fn an_actor_takes_its_asking_from_the_run_it_joins() {
    let d = dir("ask-from-run");
    let run = "t-ask-from-run";
    let port = free_port();
    let l = learner_algo(&d, run, port, "pdrm-maddpg-ci", &[]);
    let a = finish(
        actor_with(&d, run, port, 0, 2, &[]),
        Duration::from_secs(120),
        "actor 0 (no flags)",
    );
    assert!(a["interaction"]["requests"].as_u64().unwrap() > 0, "{a}");
    assert_eq!(a["interaction"]["answers"], 0, "{a}");
    let q = finish(
        actor_with(&d, run, port, 1, 2, &["--no-ask"]),
        Duration::from_secs(120),
        "actor 1 (--no-ask)",
    );
    assert_eq!(q["interaction"]["requests"], 0, "{q}");
    sigterm(&l);
    finish(l, Duration::from_secs(60), "learner");
    let _ = std::fs::remove_dir_all(&d);
}

/// Waits for a process to exit (killing it at the deadline); it must fail. Its stderr.
fn failure(c: Child, limit: Duration, what: &str) -> String {
    let (st, _, err) = wait_exit(c, limit, what);
    assert!(
        !st.success(),
        "{what} succeeded where it should have failed"
    );
    err
}

/// Kill -9 of the learner under a running actor process: the actor waits for a learner,
/// and when one is back (resumed from the checkpoint, so its weights versions start lower
/// than those the actor last held) it follows the new one's weights and goes on, until
/// that learner finishes the run. The first learner's clock is a day ahead of its
/// successor's (its folder's last incarnation says so): the actor follows the successor
/// all the same.
#[test]
fn an_actor_outlives_a_killed_learner_and_follows_its_successor() {
    let d = dir("outlive");
    let run = "t-outlive";
    let ahead = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_micros() as u64
        + 86_400_000_000;
    std::fs::create_dir_all(d.join("out")).unwrap();
    std::fs::write(d.join("out/incarnation"), ahead.to_string()).unwrap();
    let (port, l, w, sub, _keys) = learner_watched(&d, run);
    let a = actor(&d, run, port, 0, 100_000);
    wait_metrics(&sub, Duration::from_secs(90), "25 updates", |m| {
        v(m, "uav_updates") >= 25.0 && v(m, "bus_actors_alive") == 1.0
    });
    let mut l = l;
    l.kill().unwrap();
    l.wait().unwrap();
    let c1 = usg_learner::checkpoint::Checkpoint::load(&d.join("out"))
        .unwrap()
        .counters;
    // The successor on the same endpoint, from the same folder; the actor reconnects.
    let l2 = learner(
        &d,
        run,
        port,
        &["--episodes", &(c1.episodes + 12).to_string()],
    );
    let c2 = finish(l2, Duration::from_secs(150), "the successor learner");
    let s = finish(
        a,
        Duration::from_secs(30),
        "the actor, once the run finished",
    );
    assert!(
        c2["episodes"].as_u64().unwrap() >= c1.episodes + 12,
        "the same actor fed the successor: {c2}"
    );
    assert_eq!(s["learner_losses"], 1, "{s}");
    assert_eq!(s["incarnations_seen"], 2, "it followed the successor: {s}");
    // The successor took the incarnation after its predecessor's, not its own clock's.
    let last = std::fs::read_to_string(d.join("out/incarnation")).unwrap();
    assert_eq!(last.trim(), (ahead + 2).to_string());
    drop(sub);
    w.close().wait().ok();
}

/// Two actor processes under one id, and a second learner on the first's folder: the
/// learner takes the first actor's batches and refuses the twin's, counted and with both
/// speakers named in its log; the second learner is refused at start, naming the first.
#[test]
fn a_twin_actor_and_a_second_learner_on_one_folder_are_refused() {
    let d = dir("twin");
    let run = "t-twin";
    let (port, l, w, sub, _keys) = learner_watched(&d, run);
    let (st, _, err) = wait_exit(
        learner(&d, run, free_port(), &[]),
        Duration::from_secs(60),
        "a second learner on the same folder",
    );
    assert!(
        !st.success(),
        "a second learner ran on the first's folder: {err}"
    );
    let first = l.id().to_string();
    assert!(
        err.contains("learner.lock") && err.contains(&first),
        "{err}"
    );

    let a = actor(&d, run, port, 0, 100_000);
    wait_metrics(&sub, Duration::from_secs(90), "updates", |m| {
        v(m, "uav_updates") >= 5.0
    });
    let twin = actor(&d, run, port, 0, 100_000);
    let refused = wait_metrics(&sub, Duration::from_secs(60), "the twin refused", |m| {
        v(m, "bus_duplicate_actor_batches") >= 1.0
    });
    // Training goes on past the refusal, on the first actor's batches.
    wait_metrics(&sub, Duration::from_secs(30), "training on", |m| {
        v(m, "uav_updates") > v(&refused, "uav_updates")
    });
    sigterm(&twin);
    let (_, _, twin_err) = wait_exit(twin, Duration::from_secs(60), "the twin");
    sigterm(&a);
    let (_, _, first_err) = wait_exit(a, Duration::from_secs(60), "actor 0");
    sigterm(&l);
    let (st, _, learner_err) = wait_exit(l, Duration::from_secs(60), "the learner");
    assert!(st.success(), "{learner_err}");
    let speaker = |log: &str| {
        let at = log
            .find("actor 0: speaker ")
            .unwrap_or_else(|| panic!("no speaker in the actor's log: {log}"));
        log[at + 17..at + 33].to_string()
    };
    let (ours, theirs) = (speaker(&first_err), speaker(&twin_err));
    let warned = learner_err
        .lines()
        .find(|l| l.contains("second process speaking as actor 0"))
        .unwrap_or_else(|| panic!("no warning: {learner_err}"));
    assert!(
        warned.contains(&format!("speaker {theirs}"))
            && warned.contains(&format!("actor 0 is speaker {ours}")),
        "{warned} (first {ours}, twin {theirs})"
    );
    drop(sub);
    w.close().wait().ok();
}

/// An actor of another scenario than the learner's, even one with the same shapes (here
/// shorter episodes), refuses its weights and stops with an error naming both.
#[test]
fn an_actor_of_another_scenario_refuses_the_learners_weights() {
    let d = dir("other-scenario");
    let run = "t-other";
    std::fs::write(
        d.join("other.toml"),
        "name = \"other\"\n[episode]\nsteps = 120\n",
    )
    .unwrap();
    let port = free_port();
    let mut l = learner(&d, run, port, &[]);
    let a = spawn(
        &[
            "actor",
            "--id",
            "0",
            "--scenario",
            d.join("other.toml").to_str().unwrap(),
            "--episodes",
            "10",
            "--run",
            run,
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
        ]
        .map(String::from),
    );
    let err = failure(a, Duration::from_secs(60), "an actor of another scenario");
    l.kill().unwrap();
    l.wait().unwrap();
    assert!(
        err.contains("trains on scenario `short#") && err.contains("plays `other#"),
        "{err}"
    );
}

/// `usg monitor` against a `usg train` on loopback: it sees the roles alive, the topics'
/// rates, the learner's metrics and each actor's weights lag, as JSON lines. The run is
/// long enough (48 episodes) for the monitor to join while it trains: with 16 a fast
/// machine finished the run before the monitor's session saw it.
#[test]
fn the_monitor_shows_a_training_run_live() {
    let d = dir("monitor");
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let train = spawn(
        &[
            "train",
            "--algo",
            "pdrm-maddpg",
            "--scenario",
            d.join("short.toml").to_str().unwrap(),
            "--config",
            d.join("learner.toml").to_str().unwrap(),
            "--out",
            d.join("out").to_str().unwrap(),
            "--episodes",
            "48",
            "--actors",
            "2",
            "--envs",
            "2",
            "--listen",
            &ep,
        ]
        .map(String::from),
    );
    let monitor = spawn(
        &[
            "monitor",
            "--run",
            "train",
            "--connect",
            &ep,
            "--json",
            "--interval",
            "0.5",
            "--duration",
            "120",
        ]
        .map(String::from),
    );
    // The monitor prints ~3 KB a line: its stdout is read as it goes, or a slow run would
    // fill the pipe and leave its last line stale.
    let mut monitor = monitor;
    let (out, _err) = drain(&mut monitor);
    finish(train, Duration::from_secs(150), "usg train");
    sigterm(&monitor);
    assert!(monitor.wait().unwrap().success());
    let out = out.join().unwrap();
    let lines: Vec<Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(!lines.is_empty(), "the monitor printed nothing");
    let busy = lines
        .iter()
        .find(|s| {
            s["alive"]["actor"].as_array().is_some_and(|a| a.len() == 2)
                && s["alive"]["learner"] == serde_json::json!([0])
                && s["learner"]["uav_updates"].as_f64().unwrap_or(0.0) > 0.0
        })
        .unwrap_or_else(|| panic!("no snapshot with the learner, both actors and updates: {out}"));
    let rate = busy["keys"]
        .as_array()
        .unwrap()
        .iter()
        .find(|k| k["key"] == "transitions/uav/0")
        .unwrap_or_else(|| panic!("no transitions key: {busy}"));
    assert!(rate["msgs"].as_u64().unwrap() > 0, "{rate}");
    let last = lines.last().unwrap();
    let actors = last["actors"].as_array().unwrap();
    assert_eq!(actors.len(), 2, "{last}");
    assert!(
        actors
            .iter()
            .all(|a| a["lag"].is_u64() && a["episodes"].as_u64().unwrap() > 0),
        "{last}"
    );
    assert_eq!(last["status"]["learner/0"]["state"], "finished", "{last}");
}

/// An actor suspended (SIGSTOP) for longer than `SUSPENDED` rejoins on a fresh Zenoh session
/// when continued, and goes on feeding the learner until the run finishes.
#[test]
fn a_suspended_actor_rejoins_on_a_fresh_session() {
    let d = dir("suspended");
    let run = "t-suspended";
    let (port, l, w, sub, _keys) = learner_watched(&d, run);
    let a = actor(&d, run, port, 0, 100_000);
    let m = wait_metrics(&sub, Duration::from_secs(90), "training", |m| {
        v(m, "uav_updates") >= 10.0
    });
    let signal = |s: &str| {
        let ok = Command::new("kill")
            .args([s, &a.id().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill {s} failed");
    };
    signal("-STOP");
    // The fault itself: the actor stands still past the 5 s that mark a suspension.
    std::thread::sleep(usg_actor::SUSPENDED + Duration::from_secs(1));
    signal("-CONT");
    let e0 = v(&m, "episodes");
    wait_metrics(
        &sub,
        Duration::from_secs(90),
        "episodes after the suspension",
        |m| v(m, "episodes") >= e0 + 6.0,
    );
    sigterm(&l);
    finish(l, Duration::from_secs(60), "learner");
    let mut a = a;
    a.kill().unwrap();
    a.wait().unwrap();
    let mut err = String::new();
    a.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    assert!(err.contains("rejoining on a fresh session (1)"), "{err}");
    drop(sub);
    w.close().wait().ok();
}

// ---- A closed bus (`--secure`): TLS with mutual authentication and access control ----

/// `usg certs DIR --actors N`: a CA and every identity's certificate.
fn certs(dir: &Path, actors: u32) {
    let m = usg_json(&[
        "certs",
        dir.to_str().unwrap(),
        "--actors",
        &actors.to_string(),
    ]);
    assert_eq!(
        m["identities"].as_array().unwrap().len(),
        4 + actors as usize,
        "{m}"
    );
}

/// A process of the closed bus: `usg ROLE … --secure CERTS` on TLS endpoints.
/// With `via_router`, every role is a client of a `usg router` on `port`; else the learner
/// listens there and the others are its peers.
fn secure_role(
    d: &Path,
    certs: &Path,
    run: &str,
    port: u16,
    via_router: bool,
    role: &[&str],
) -> Child {
    let mut a: Vec<String> = role.iter().map(|s| s.to_string()).collect();
    let ep = format!("tls/127.0.0.1:{port}");
    let learner = role[0] == "learner";
    let how: &[&str] = match (via_router, learner) {
        (true, _) => &["--mode", "client", "--connect"],
        (false, true) => &["--listen"],
        (false, false) => &["--connect"],
    };
    a.extend(how.iter().map(|s| s.to_string()));
    a.extend(
        [
            &ep,
            "--scenario",
            d.join("short.toml").to_str().unwrap(),
            "--run",
            run,
            "--secure",
            certs.to_str().unwrap(),
        ]
        .iter()
        .map(|s| s.to_string()),
    );
    if learner {
        a.extend(
            [
                "--config",
                d.join("learner.toml").to_str().unwrap(),
                "--out",
                d.join("out").to_str().unwrap(),
            ]
            .iter()
            .map(|s| s.to_string()),
        );
    }
    spawn(&a)
}

/// A test's own session toward `port`: `identity` from `certs`, or a client that offers
/// TLS with no certificate of its own (`identity` None, trusting `certs`' CA).
fn secure_session(
    certs: &Path,
    identity: Option<&str>,
    mode: &str,
    port: u16,
) -> Result<zenoh::Session, String> {
    let o = usg_bus_schema::session::BusOptions {
        mode: Some(mode.into()),
        connect: vec![format!("tls/127.0.0.1:{port}")],
        secure: identity.map(|n| usg_bus_schema::secure::Secure::new(certs, n)),
        ..Default::default()
    };
    let mut c = o.config()?;
    if identity.is_none() {
        let ca = certs.join("ca.pem");
        c.insert_json5(
            "transport/link/tls/root_ca_certificate",
            &serde_json::to_string(ca.to_str().unwrap()).unwrap(),
        )
        .unwrap();
        c.insert_json5("transport/link/tls/verify_name_on_connect", "false")
            .unwrap();
    }
    zenoh::open(c).wait().map_err(|e| e.to_string())
}

/// Opens a session with `open` until it succeeds (30 s at most): its peer may still be
/// starting, and a client that finds no router fails at once.
fn joined(what: &str, open: impl Fn() -> Result<zenoh::Session, String>) -> zenoh::Session {
    let t0 = Instant::now();
    loop {
        match open() {
            Ok(s) => return s,
            Err(e) if t0.elapsed() > Duration::from_secs(30) => panic!("{what} never joined: {e}"),
            Err(_) => std::thread::sleep(Duration::from_millis(100)),
        }
    }
}

#[test]
fn a_closed_bus_lets_in_only_its_own_certificates() {
    let d = dir("closed");
    let (mine, theirs) = (d.join("certs"), d.join("other-ca"));
    certs(&mine, 2);
    certs(&theirs, 2);
    // Making a directory's CA again would strand its certificates: refused, nothing lost.
    let before = std::fs::read(mine.join("ca.pem")).unwrap();
    let again = usg_fails(&["certs", mine.to_str().unwrap()]);
    assert!(again.contains("--force"), "{again}");
    assert_eq!(std::fs::read(mine.join("ca.pem")).unwrap(), before);
    let port = free_port();
    let run = "t-closed";
    let l = secure_role(&d, &mine, run, port, false, &["learner"]);
    // A monitor with its certificate joins (in client mode, opening fails if it cannot):
    // the learner is up and its port speaks TLS.
    let monitor = joined("the monitor", || {
        secure_session(&mine, Some("monitor"), "client", port)
    });
    // No certificate, a certificate of another CA, plain TCP: none gets a session.
    let no_cert = secure_session(&mine, None, "client", port);
    assert!(no_cert.is_err(), "a client without a certificate joined");
    let foreign = secure_session(&theirs, Some("actor-0"), "client", port);
    assert!(foreign.is_err(), "a certificate of another CA joined");
    let plain = usg_bus_schema::session::BusOptions {
        mode: Some("client".into()),
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        ..Default::default()
    }
    .open();
    assert!(plain.is_err(), "a plain TCP client joined");
    // An endpoint that is not TLS is refused on a closed bus, naming it.
    let e = usg_bus_schema::session::BusOptions {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        secure: Some(usg_bus_schema::secure::Secure::new(&mine, "actor-0")),
        ..Default::default()
    }
    .config()
    .unwrap_err();
    assert!(e.contains("not TLS"), "{e}");
    // An identity the roles file does not know is refused, naming it.
    let e = usg_bus_schema::session::BusOptions {
        secure: Some(usg_bus_schema::secure::Secure::new(&mine, "actor-7")),
        ..Default::default()
    }
    .config()
    .unwrap_err();
    assert!(e.contains("actor-7"), "{e}");
    monitor.close().wait().ok();
    sigterm(&l);
    let (st, _, err) = wait_exit(l, Duration::from_secs(60), "learner");
    assert!(st.success(), "learner failed ({st}): {err}");
    // Why the learner refused each, in the order they came: no client certificate, a client
    // that broke off the handshake (it does not trust the learner's CA, nor the learner its
    // own), and bytes that are not TLS at all.
    let at = |why: &str| {
        err.find(why)
            .unwrap_or_else(|| panic!("the learner never said `{why}`: {err}"))
    };
    let whys = [
        at("peer sent no certificates"),
        at("received fatal alert"),
        at("InvalidContentType"),
    ];
    assert!(
        whys[0] < whys[1] && whys[1] < whys[2],
        "refusals out of order: {err}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

fn mode_of(p: &Path) -> u32 {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(p).unwrap().permissions().mode() & 0o777
}

#[test]
fn certificates_bound_to_a_run_take_actors_added_later() {
    let d = dir("bound");
    let (c, ca) = (d.join("certs"), d.join("ca").join("ca.key"));
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let run = "t-bound";
    let m = usg_json(&[
        "certs",
        &s(&c),
        "--actors",
        "1",
        "--run",
        run,
        "--ca-key",
        &s(&ca),
        "--days",
        "1",
    ]);
    assert_eq!(m["run"], run, "{m}");
    assert_eq!(
        (
            mode_of(&c),
            mode_of(&c.join("actor-0.key")),
            mode_of(&ca.parent().unwrap()),
            mode_of(&ca)
        ),
        (0o700, 0o600, 0o700, 0o600),
        "the set's folder, a key, the CA key's folder and the CA key"
    );
    // A role of another run refuses the set at start, naming both runs.
    let e = usg_fails(&[
        "alive",
        "--role",
        "learner",
        "--run",
        "other",
        "--secure",
        &s(&c),
        "--connect-timeout",
        "0",
    ]);
    assert!(
        e.contains("for run `t-bound`") && e.contains("run `other`"),
        "{e}"
    );
    // The CA key never goes inside the set, and --add checks it is the set's own.
    let e = usg_fails(&[
        "certs",
        &s(&d.join("c2")),
        "--ca-key",
        &s(&d.join("c2").join("ca.key")),
    ]);
    assert!(e.contains("apart from the set"), "{e}");
    let other = d.join("other-ca").join("ca.key");
    usg_json(&[
        "certs",
        &s(&d.join("c3")),
        "--actors",
        "1",
        "--ca-key",
        &s(&other),
    ]);
    let e = usg_fails(&["certs", &s(&c), "--add", "2", "--ca-key", &s(&other)]);
    assert!(e.contains("is not the key of"), "{e}");
    let roles = || -> Value {
        serde_json::from_str(&std::fs::read_to_string(c.join("roles.json")).unwrap()).unwrap()
    };
    assert_eq!(roles()["actors"], 1, "a refused --add changes nothing");
    let added = usg_json(&["certs", &s(&c), "--add", "2", "--ca-key", &s(&ca)]);
    assert_eq!(
        added["identities"],
        serde_json::json!(["actor-1", "actor-2"]),
        "{added}"
    );
    assert_eq!(
        (roles()["actors"].clone(), roles()["run"].clone()),
        (3.into(), run.into()),
        "one made and two added, still bound to the run"
    );
    // The added actor-2 trains with a learner whose certificate predates it; the
    // learner's certificate, made for a day, is warned about at its start.
    let port = free_port();
    let l = secure_role(&d, &c, run, port, false, &["learner", "--episodes", "4"]);
    let a = secure_role(
        &d,
        &c,
        run,
        port,
        false,
        &["actor", "--id", "2", "--envs", "2"],
    );
    let (st, out, err) = wait_exit(l, Duration::from_secs(120), "learner");
    assert!(st.success(), "learner: {err}");
    let summary: Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert!(summary["episodes"].as_u64().unwrap() >= 4, "{summary}");
    assert!(
        err.contains("learner's certificate") && err.contains("expires in"),
        "no expiry warning: {err}"
    );
    let (st, _, err) = wait_exit(a, Duration::from_secs(60), "actor-2");
    assert!(st.success(), "actor-2: {err}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn an_authenticated_actor_cannot_publish_what_is_not_its_own() {
    intruder_case(false);
}

#[test]
fn through_a_router_an_authenticated_actor_cannot_publish_what_is_not_its_own() {
    intruder_case(true);
}

/// The closed bus against an insider: peers of the learner, or clients of a router.
fn intruder_case(via_router: bool) {
    let d = dir(if via_router { "intruder-r" } else { "intruder" });
    let c = d.join("certs");
    certs(&c, 2);
    let port = free_port();
    let run = "t-intruder";
    let keys = Keys::new(run).unwrap();
    let mode = if via_router { "client" } else { "peer" };
    let router = via_router.then(|| {
        spawn(&[
            "router".into(),
            "--listen".into(),
            format!("tls/127.0.0.1:{port}"),
            "--secure".into(),
            c.to_str().unwrap().into(),
        ])
    });
    // The learner trains 40 episodes and ends the run; the actor plays until it does.
    // Through a router the learner starts once the monitor has joined, so that the monitor
    // sees the run from its start.
    let start_learner = || {
        secure_role(
            &d,
            &c,
            run,
            port,
            via_router,
            &["learner", "--episodes", "40"],
        )
    };
    let early = (!via_router).then(start_learner);
    let monitor = joined("the monitor", || {
        secure_session(&c, Some("monitor"), mode, port)
    });
    let l = early.unwrap_or_else(start_learner);
    let seen = monitor.declare_subscriber(keys.all()).wait().unwrap();
    // actor-1 holds a valid certificate of this bus and is not running: an insider.
    let x = secure_session(&c, Some("actor-1"), mode, port).unwrap();
    let a0_status = x
        .declare_subscriber(keys.status(Role::Actor, 0))
        .wait()
        .unwrap();
    let a0 = secure_role(
        &d,
        &c,
        run,
        port,
        via_router,
        &["actor", "--id", "0", "--envs", "2"],
    );
    // The learner's weights reach the monitor over TLS: a copy of them is what an intruder
    // would forge.
    let real = first_weights(&seen, &keys);
    // Every put waits for room on the link rather than being dropped (zenoh's default for a
    // put): a forgery dropped on the way would pass unseen, and on a loaded machine the
    // status after the large forged weights was dropped that way once.
    let put = |k: String, b: Vec<u8>| {
        x.put(k, b)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap()
    };
    // The intruder hears actor 0 (so it has a link to it and knows its subscriptions),
    // and the monitor hears the intruder's own status: the links are up.
    let t0 = Instant::now();
    while !matches!(
        a0_status.recv_timeout(Duration::from_millis(200)),
        Ok(Some(_))
    ) {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the intruder never heard actor 0"
        );
    }
    own_status_heard(&put, &seen, &keys);
    forge_everything(&put, &keys, &real);
    // The other operations: a delete, a wildcard put, a queryable answering with forged
    // weights, a liveliness token of the learner's. Held until the end of the test.
    let (_queryable, _token) = forge_other_operations(&x, &keys, &real);
    put(keys.status(Role::Actor, 1), actor_1_status("after"));
    // One link, in order: once "after" is in, everything the intruder sent before it that
    // was let through is in too.
    let got = none_forged_until_after(&seen, &keys);
    assert_eq!(
        got.last().unwrap(),
        "after",
        "actor-1's own keys are open to it"
    );
    no_forged_weights_answer(&monitor, &keys);
    // The run goes on as if nothing happened: the learner reaches its 40 episodes (a forged
    // `finished` would have sent the actor away before), the actor followed the learner's
    // weights, not the forged ones, and the learner saw nothing to reject.
    let ls = finish(l, Duration::from_secs(180), "learner");
    let s = finish(a0, Duration::from_secs(60), "actor 0");
    // Through a router, the learner gone, no learner's token is left: the router never took
    // the intruder's. Peer to peer, Zenoh's access control lets that token through
    // (eclipse-zenoh/zenoh#1562, open); actors do not rest on the token alone (a learner
    // silent for `LEARNER_LOST` is lost to them), and docs/operations.md says so.
    let left = learner_tokens(&monitor, &keys);
    assert!(
        left.is_empty() || !via_router,
        "a learner's token outlived the learner: {left:?}"
    );
    assert!(s["episodes"].as_u64().unwrap() >= 40, "{s}");
    assert!(s["versions_seen"].as_u64().unwrap() > 1, "{s}");
    assert!(s["last_version"].as_u64().unwrap() < u64::MAX, "{s}");
    assert_eq!(s["incarnations_seen"], 1, "{s}");
    assert_eq!(s["rejected_intentions"], 0, "{s}");
    assert_eq!(ls["episodes"], 40, "{ls}");
    assert_eq!(ls["rejected"], 0, "{ls}");
    assert_eq!(ls["rejected_metrics"], 0, "{ls}");
    x.close().wait().ok();
    monitor.close().wait().ok();
    if let Some(r) = router {
        sigterm(&r);
        let (st, _, err) = wait_exit(r, Duration::from_secs(30), "router");
        assert!(st.success(), "router: {err}");
    }
    let _ = std::fs::remove_dir_all(&d);
}

/// A query for the UAV weights is answered by the learner's queryable only: the learner
/// may have finished the run, so it need not answer; the intruder's, held to the end, would.
fn no_forged_weights_answer(monitor: &zenoh::Session, keys: &Keys) {
    let replies = monitor
        .get(keys.weights(Team::Uav))
        .timeout(Duration::from_secs(5))
        .wait()
        .unwrap();
    while let Ok(r) = replies.recv() {
        if let Ok(sample) = r.result() {
            let w = bus::decode_weights(&sample.payload().to_bytes()).unwrap();
            assert!(w.version < u64::MAX, "the intruder's queryable answered");
        }
    }
}

/// The learner liveliness tokens the monitor finds (2 s at most).
fn learner_tokens(monitor: &zenoh::Session, keys: &Keys) -> Vec<String> {
    let alive = monitor
        .liveliness()
        .get(keys.alive(Role::Learner, 0))
        .timeout(Duration::from_secs(2))
        .wait()
        .unwrap();
    std::iter::from_fn(|| alive.recv().ok())
        .filter_map(|r| r.result().ok().map(|s| s.key_expr().to_string()))
        .collect()
}

/// The first UAV weights the monitor hears (60 s at most).
fn first_weights(seen: &MetricsSub, keys: &Keys) -> bus::Weights {
    let t0 = Instant::now();
    loop {
        assert!(t0.elapsed() < Duration::from_secs(60), "no weights seen");
        if let Ok(Some(s)) = seen.recv_timeout(Duration::from_millis(200))
            && s.key_expr().as_str() == keys.weights(Team::Uav)
        {
            return bus::decode_weights(&s.payload().to_bytes()).unwrap();
        }
    }
}

/// Actor 1's own `running` status with `detail`, encoded: what its certificate may publish.
fn actor_1_status(detail: &str) -> Vec<u8> {
    bus::encode_json(&bus::Status {
        schema_version: bus::SCHEMA_VERSION,
        role: Role::Actor,
        id: 1,
        state: bus::RoleState::Running,
        detail: detail.into(),
    })
}

/// Puts actor 1's status "before" until the monitor hears it (30 s at most): the links
/// between them are up.
fn own_status_heard(put: &dyn Fn(String, Vec<u8>), seen: &MetricsSub, keys: &Keys) {
    let t0 = Instant::now();
    loop {
        put(keys.status(Role::Actor, 1), actor_1_status("before"));
        while let Ok(Some(s)) = seen.recv_timeout(Duration::from_millis(100)) {
            if s.key_expr().as_str() == keys.status(Role::Actor, 1) {
                return;
            }
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "actor-1's own status `before` never reached the monitor"
        );
    }
}

/// What an insider with actor 1's certificate forges: the learner's weights at version
/// u64::MAX, a learner `finished` status, a full-queue flow, an intention, and transitions
/// and metrics on actor 0's keys. Each is marked so the monitor can tell it from the real.
fn forge_everything(put: &dyn Fn(String, Vec<u8>), keys: &Keys, real: &bus::Weights) {
    let mut forged_w = real.clone();
    forged_w.version = u64::MAX;
    put(
        keys.weights(Team::Uav),
        bus::encode_bulk(&bus::Bulk::Weights(forged_w)),
    );
    put(
        keys.status(Role::Learner, 0),
        bus::encode_json(&bus::Status {
            schema_version: bus::SCHEMA_VERSION,
            role: Role::Learner,
            id: 0,
            state: bus::RoleState::Finished,
            detail: "FORGED".into(),
        }),
    );
    put(
        keys.flow(),
        bus::encode_json(&bus::Flow {
            schema_version: bus::SCHEMA_VERSION,
            incarnation: u64::MAX,
            queue_fill: 1.0,
            episodes: 0,
            window: 1,
            settled: Default::default(),
        }),
    );
    put(keys.intention(0), b"{\"FORGED\": true}".to_vec());
    put(keys.transitions(Team::Uav, 0), b"FORGED".to_vec());
    put(keys.metrics(Role::Actor, 0), b"FORGED".to_vec());
}

/// What an insider with actor 1's certificate tries beyond puts: a delete of the learner's
/// status, a wildcard put over every status, a queryable on the UAV weights that answers
/// with weights of version u64::MAX, and a liveliness token on the learner's key. The
/// queryable and the token are returned, to be held while the run goes on.
fn forge_other_operations(
    x: &zenoh::Session,
    keys: &Keys,
    real: &bus::Weights,
) -> (
    zenoh::query::Queryable<()>,
    zenoh::liveliness::LivelinessToken,
) {
    x.delete(keys.status(Role::Learner, 0)).wait().unwrap();
    let every_status = keys.status(Role::Learner, 0).replace("/learner/0", "/**");
    // Zenoh may refuse a put on a wildcard at the sender: not delivered either way.
    let _ = x
        .put(every_status, b"FORGED".to_vec())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait();
    let mut forged = real.clone();
    forged.version = u64::MAX;
    let bytes = bus::encode_bulk(&bus::Bulk::Weights(forged));
    let queryable = x
        .declare_queryable(keys.weights(Team::Uav))
        .callback(move |q| {
            let _ = q.reply(q.key_expr().clone(), bytes.clone()).wait();
        })
        .wait()
        .unwrap();
    let token = x
        .liveliness()
        .declare_token(keys.alive(Role::Learner, 0))
        .wait()
        .unwrap();
    (queryable, token)
}

/// Reads what the monitor hears until actor 1's own status says "after", failing on any
/// forged message (a delete is one: no role deletes); the details of actor 1's statuses
/// seen.
fn none_forged_until_after(seen: &MetricsSub, keys: &Keys) -> Vec<String> {
    let mut got = Vec::new();
    let t0 = Instant::now();
    while got.last().map(String::as_str) != Some("after") {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "actor-1's own status never came: {got:?}"
        );
        let Ok(Some(s)) = seen.recv_timeout(Duration::from_millis(200)) else {
            continue;
        };
        let (k, b) = (s.key_expr().as_str().to_string(), s.payload().to_bytes());
        let forged = if s.kind() == zenoh::sample::SampleKind::Delete {
            true
        } else if k == keys.weights(Team::Uav) {
            bus::decode_weights(&b).is_ok_and(|w| w.version == u64::MAX)
        } else if k == keys.flow() {
            bus::decode_json::<bus::Flow>(&b).is_ok_and(|f| f.incarnation == u64::MAX)
        } else if k == keys.status(Role::Actor, 1) {
            got.push(bus::decode_json::<bus::Status>(&b).unwrap().detail);
            false
        } else {
            b.windows(6).any(|w| w == b"FORGED")
        };
        assert!(
            !forged,
            "a forged message on {k} got through the access rules"
        );
    }
    got
}

/// `usg ROLE…` on the short scenario as a client of the router at `ep`, in run `run`.
fn client_role(d: &Path, run: &str, ep: &str, role: &[&str]) -> Child {
    let mut a: Vec<String> = role.iter().map(|s| s.to_string()).collect();
    let scenario = d.join("short.toml");
    let more = [
        "--scenario",
        scenario.to_str().unwrap(),
        "--run",
        run,
        "--mode",
        "client",
        "--connect",
        ep,
    ];
    a.extend(more.iter().map(|s| s.to_string()));
    spawn(&a)
}

/// A role in client mode waits for its router (`--connect-timeout`, 60 s by default), so
/// that a cluster (docker compose starts its services together) may come up in any order;
/// with `--connect-timeout 0` it fails at once, naming the endpoint it tried.
#[test]
fn clients_started_before_their_router_wait_for_it() {
    let d = dir("router-late");
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let run = "t-router-late";
    let client = |role: &[&str]| client_role(&d, run, &ep, role);
    let impatient = client(&["actor", "--id", "1", "--connect-timeout", "0"]);
    let (st, _, err) = wait_exit(impatient, Duration::from_secs(30), "the impatient actor");
    assert!(
        !st.success(),
        "an actor with no router and no wait ran: {err}"
    );
    assert!(
        err.contains("no router answered") && err.contains(&ep),
        "the error does not name the missing router: {err}"
    );
    let out = d.join("out");
    let mut l = client(&[
        "learner",
        "--config",
        d.join("learner.toml").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--episodes",
        "20",
    ]);
    let mut a0 = client(&["actor", "--id", "0", "--envs", "2"]);
    // With no router for 3 s, both are still there (the impatient one above was gone
    // within that).
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(3) {
        assert!(
            l.try_wait().unwrap().is_none(),
            "the learner gave up on the router"
        );
        assert!(
            a0.try_wait().unwrap().is_none(),
            "the actor gave up on the router"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let r = spawn(&["router".into(), "--listen".into(), ep.clone()]);
    let ls = finish(l, Duration::from_secs(180), "learner");
    assert_eq!(ls["episodes"], 20, "{ls}");
    assert_eq!(ls["rejected"], 0, "{ls}");
    let s = finish(a0, Duration::from_secs(60), "actor 0");
    assert!(s["episodes"].as_u64().unwrap() >= 20, "{s}");
    sigterm(&r);
    let (st, _, err) = wait_exit(r, Duration::from_secs(30), "router");
    assert!(st.success(), "router: {err}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn clients_of_a_killed_router_carry_on_through_its_successor() {
    let d = dir("router");
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let run = "t-router";
    let keys = Keys::new(run).unwrap();
    let router = || spawn(&["router".into(), "--listen".into(), ep.clone()]);
    let client = |role: &[&str]| client_role(&d, run, &ep, role);
    let mut r = router();
    let first = StderrLines::read(&mut r);
    // A watcher through the router, to see training start well before the run's end (the
    // roles start once it has joined, so that none waits out its connect timeout).
    let w = joined("the watcher", || {
        usg_bus_schema::session::BusOptions {
            mode: Some("client".into()),
            connect: vec![ep.clone()],
            ..Default::default()
        }
        .open()
    });
    let out = d.join("out");
    let l = client(&[
        "learner",
        "--config",
        d.join("learner.toml").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--episodes",
        "60",
    ]);
    let a0 = client(&["actor", "--id", "0", "--envs", "2"]);
    let sub = w
        .declare_subscriber(keys.metrics(Role::Learner, 0))
        .wait()
        .unwrap();
    let m = wait_metrics(&sub, Duration::from_secs(60), "updates", |m| {
        v(m, "uav_updates") >= 5.0
    });
    assert!(
        v(&m, "episodes") < 60.0,
        "the run ended before the fault: {m:?}"
    );
    // kill -9 of the router, and a new one on the same endpoint.
    r.kill().unwrap();
    r.wait().unwrap();
    drop(first);
    let mut r = router();
    let mut successor = StderrLines::read(&mut r);
    // The learner's 60 episodes can only come through the new router.
    let ls = finish(l, Duration::from_secs(180), "learner");
    assert_eq!(ls["episodes"], 60, "{ls}");
    // What the actor published before it saw the router go is lost, and counted
    // (`lost_batches`, from the sequence numbers); nothing is rejected.
    assert_eq!(ls["rejected"], 0, "{ls}");
    let s = finish(a0, Duration::from_secs(60), "actor 0");
    assert!(s["episodes"].as_u64().unwrap() >= 60, "{s}");
    assert_eq!(s["incarnations_seen"], 1, "{s}");
    w.close().wait().ok();
    // Its start line comes once its session is open: only then does it handle SIGTERM.
    if let Err(e) = successor.wait_for("router: ", Duration::from_secs(60)) {
        panic!("the successor router routed the run but never said it had opened: {e}");
    }
    sigterm(&r);
    let t0 = Instant::now();
    let st = loop {
        if let Some(st) = r.try_wait().unwrap() {
            break st;
        }
        if t0.elapsed() > Duration::from_secs(30) {
            r.kill().ok();
            r.wait().ok();
            panic!(
                "the router did not exit within 30 s of SIGTERM: {}",
                successor.so_far()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(st.success(), "router ({st}): {}", successor.so_far());
    let _ = std::fs::remove_dir_all(&d);
}

/// A child's stderr read line by line from its start (its stdout drained), so that a test
/// can wait for a line and a failure can show everything it wrote.
struct StderrLines {
    lines: std::sync::mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl StderrLines {
    fn read(c: &mut Child) -> StderrLines {
        use std::io::BufRead;
        let (tx, lines) = std::sync::mpsc::channel();
        let err = c.stderr.take().expect("a piped stderr");
        std::thread::spawn(move || {
            for l in std::io::BufReader::new(err).lines() {
                let Ok(l) = l else { break };
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        let mut out = c.stdout.take().expect("a piped stdout");
        std::thread::spawn(move || std::io::copy(&mut out, &mut std::io::sink()));
        StderrLines {
            lines,
            seen: Vec::new(),
        }
    }

    /// Waits until a line holding `needle` has come; the lines so far where it does not.
    fn wait_for(&mut self, needle: &str, limit: Duration) -> Result<(), String> {
        let t0 = Instant::now();
        while !self.seen.iter().any(|l| l.contains(needle)) {
            let left = limit.saturating_sub(t0.elapsed());
            match self.lines.recv_timeout(left) {
                Ok(l) => self.seen.push(l),
                Err(_) => {
                    return Err(format!(
                        "no `{needle}` within {limit:?}; stderr so far:\n{}",
                        self.seen.join("\n")
                    ));
                }
            }
        }
        Ok(())
    }

    /// Everything written so far.
    fn so_far(&mut self) -> String {
        self.seen.extend(self.lines.try_iter());
        self.seen.join("\n")
    }
}

/// `usg alive`, a container healthcheck: it finds the learner of a run by its liveliness
/// token, and fails naming who is alive where the role asked for is not.
#[test]
fn usg_alive_answers_for_the_roles_on_the_bus() {
    let d = dir("alive");
    let run = "t-alive";
    let port = free_port();
    let l = learner(&d, run, port, &[]);
    let ep = format!("tcp/127.0.0.1:{port}");
    let ask = |extra: &[&str]| {
        let mut a = vec!["alive", "--run", run, "--connect", &ep];
        a.extend_from_slice(extra);
        Command::new(env!("CARGO_BIN_EXE_usg"))
            .args(&a)
            .output()
            .unwrap()
    };
    let up = ask(&["--role", "learner", "--wait", "60"]);
    let err = String::from_utf8_lossy(&up.stderr);
    assert!(up.status.success(), "{err}");
    let v: Value = serde_json::from_slice(&up.stdout).unwrap();
    assert_eq!(v, serde_json::json!({"role": "learner", "alive": [0]}));
    let none = ask(&["--role", "actor", "--id", "3"]);
    let err = String::from_utf8_lossy(&none.stderr);
    assert!(
        !none.status.success() && err.contains("actor 3 not alive"),
        "{err}"
    );
    let two = ask(&["--role", "learner", "--min", "2"]);
    let err = String::from_utf8_lossy(&two.stderr);
    assert!(
        !two.status.success() && err.contains("2 learner(s) not alive"),
        "{err}"
    );
    sigterm(&l);
    finish(l, Duration::from_secs(60), "learner");
    // With the learner gone, it is no longer alive.
    let gone = ask(&["--role", "learner"]);
    assert!(!gone.status.success());
    let _ = std::fs::remove_dir_all(&d);
}

/// `usg certs --split`: one folder per role with the CA certificate, roles.json and that
/// role's own keys only; `--if-missing` leaves a set as it is, a plain second run refuses.
#[test]
fn split_certificates_give_each_role_only_its_own_keys() {
    let d = dir("certs-split");
    let c = d.join("certs");
    let m = usg_json(&["certs", c.to_str().unwrap(), "--actors", "3", "--split"]);
    assert_eq!(m["made"], true, "{m}");
    let keys = |f: &str| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(c.join(f))
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .filter(|n| n.ends_with(".key"))
            .collect();
        v.sort();
        v
    };
    for f in ["router", "learner", "commander", "monitor"] {
        assert_eq!(keys(f), vec![format!("{f}.key")], "{f}");
    }
    assert_eq!(
        keys("actors"),
        ["actor-0.key", "actor-1.key", "actor-2.key"]
    );
    let ca = std::fs::read(c.join("learner/ca.pem")).unwrap();
    for f in ["router", "commander", "monitor", "actors"] {
        assert_eq!(std::fs::read(c.join(f).join("ca.pem")).unwrap(), ca, "{f}");
        assert!(c.join(f).join("roles.json").exists(), "{f}");
    }
    let again = usg_fails(&["certs", c.to_str().unwrap(), "--split"]);
    assert!(again.contains("holds a CA already"), "{again}");
    let kept = usg_json(&["certs", c.to_str().unwrap(), "--split", "--if-missing"]);
    assert_eq!(kept["made"], false, "{kept}");
    assert_eq!(std::fs::read(c.join("learner/ca.pem")).unwrap(), ca);
    let _ = std::fs::remove_dir_all(&d);
}

/// `reward.dense_anneal_episodes`: each actor pays the dense terms' share of the run's
/// episode count at an episode's start, and `episodes.csv` reports it: in lockstep, with
/// one actor of two copies and the terms gone by episode 8, the share falls by a quarter
/// every two episodes and then stays at nothing.
#[test]
fn annealed_dense_terms_fade_over_the_run() {
    let d = dir("anneal");
    let sc = d.join("anneal.toml");
    std::fs::write(
        &sc,
        format!("{SCENARIO}[reward]\ndense_anneal_episodes = 8\n"),
    )
    .unwrap();
    let (cfg, out) = (d.join("learner.toml"), d.join("run"));
    let c = usg_json(&[
        "train",
        "--algo",
        "pdrm-maddpg",
        "--scenario",
        sc.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--seed",
        "3",
        "--episodes",
        "12",
        "--actors",
        "1",
        "--envs",
        "2",
        "--scripted-ugvs",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c["episodes"], 12, "{c}");
    let shares: Vec<f64> = episodes_column(&out, "dense_scale")
        .into_iter()
        .map(|v| v.expect("every episode reports its share"))
        .collect();
    // The log may hold an actor's round beyond the budget (it plays ahead of the learner).
    assert!(shares.len() >= 12, "{shares:?}");
    assert_eq!(
        shares[..12],
        [
            1.0, 1.0, 0.75, 0.75, 0.5, 0.5, 0.25, 0.25, 0.0, 0.0, 0.0, 0.0
        ],
        "the dense share by episode"
    );
    assert!(shares[8..].iter().all(|&s| s == 0.0), "{shares:?}");
    // With nothing of the dense terms paid, a held lock pays nothing per step.
    let held = episodes_column(&out, "r_member_lock");
    assert!(
        held[8..].iter().all(|v| v.is_some_and(|x| x == 0.0)),
        "member lock pay after the anneal: {held:?}"
    );
}
