//! The docker compose cluster (`deploy/compose.yaml`) in real containers: the image built
//! by `deploy/build.sh` from this build's binary, the closed bus, four scaled actors, one
//! of them killed and brought back by its restart policy, a stranger refused, one actor
//! cut from the network for 20 s and joined again, the learner killed and resumed from
//! its checkpoint, the router up throughout, and `down -v` leaving nothing. Skipped,
//! saying why, where no Docker engine answers.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const SCENARIO: &str = "name = \"short\"\n[episode]\nsteps = 150\n";
/// The run's episode budget: long enough for every fault to fall within the run (600
/// ended before the partition once the learner ran faster).
const EPISODES: u64 = 1500;
const CONFIG: &str = "batch = 32\nreplay_capacity = 20000\nwarmup_steps = 200\nupdates_per_step = 0.0625\npublish_every = 4\ncheckpoint_every = 10\nmetrics_every = 5\neval_every = 400\neval_episodes = 3\n";

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn run(cmd: &mut Command) -> Output {
    cmd.output()
        .unwrap_or_else(|e| panic!("starting {cmd:?}: {e}"))
}

fn ok(cmd: &mut Command) -> String {
    let o = run(cmd);
    assert!(
        o.status.success(),
        "{cmd:?} failed: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// `docker-compose` (Compose v1) or `docker compose` (v2), whichever this machine has.
fn compose_program() -> Option<Vec<String>> {
    for p in [vec!["docker", "compose"], vec!["docker-compose"]] {
        let mut c = Command::new(p[0]);
        c.args(&p[1..]).arg("version");
        if c.output().is_ok_and(|o| o.status.success()) {
            return Some(p.iter().map(|s| s.to_string()).collect());
        }
    }
    None
}

/// One project of the cluster: its compose command with the test's settings.
struct Cluster {
    project: String,
    compose: Vec<String>,
    env: Vec<(String, String)>,
    /// The image built for this test, removed with the cluster (a failed run too).
    image: String,
    /// When the test started, in Unix seconds: where `deaths` reads the engine's events from.
    since: u64,
}

impl Cluster {
    fn cmd(&self, args: &[&str]) -> Command {
        let mut c = Command::new(&self.compose[0]);
        c.args(&self.compose[1..])
            .args(["-p", &self.project, "-f"])
            .arg(repo().join("deploy/compose.yaml"))
            .args(args)
            .envs(self.env.iter().map(|(k, v)| (k, v)));
        c
    }
    /// The container of replica `k` of `service` (Compose v1 names with `_`, v2 with `-`).
    fn container(&self, service: &str, k: u32) -> String {
        let out = ok(&mut self.cmd(&["ps", "-q", service]));
        let ids: Vec<&str> = out.split_whitespace().collect();
        for id in ids {
            let name = ok(Command::new("docker").args(["inspect", "-f", "{{.Name}}", id]));
            let name = name.trim().trim_start_matches('/');
            if name.ends_with(&format!("_{service}_{k}"))
                || name.ends_with(&format!("-{service}-{k}"))
            {
                return name.to_string();
            }
        }
        panic!(
            "no container of {service} replica {k} in project {}",
            self.project
        )
    }
    /// Every exit of container `c`'s processes since the test began, as the engine saw
    /// it (exit code and whether the kernel's OOM killer did it), and the last lines of
    /// its stderr over all its starts: what a failure message needs to say why a
    /// container restarted.
    fn deaths(&self, c: &str) -> String {
        let until = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs() + 1);
        let events = run(Command::new("docker").args([
            "events",
            "--since",
            &self.since.to_string(),
            "--until",
            &until.to_string(),
            "--filter",
            &format!("container={c}"),
            "--filter",
            "event=die",
            "--filter",
            "event=oom",
            "--format",
            "{{.Status}} exitCode={{index .Actor.Attributes \"exitCode\"}}",
        ]));
        let err = logs(c).1;
        let lines: Vec<&str> = err.lines().collect();
        let tail = lines[lines.len().saturating_sub(30)..].join("\n");
        format!(
            "{c}: exits seen by the engine: [{}], OOMKilled now: {}; its stderr's last lines:\n{tail}",
            String::from_utf8_lossy(&events.stdout)
                .trim()
                .replace('\n', "; "),
            inspect(c, "{{.State.OOMKilled}}"),
        )
    }
    fn down(&self) {
        let _ = run(&mut self.cmd(&["down", "-v", "--remove-orphans", "-t", "5"]));
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        self.down();
        let _ = run(Command::new("docker").args(["rmi", "-f", &self.image]));
    }
}

fn inspect(c: &str, format: &str) -> String {
    ok(Command::new("docker").args(["inspect", "-f", format, c]))
        .trim()
        .to_string()
}

fn logs(c: &str) -> (String, String) {
    let o = run(Command::new("docker").args(["logs", c]));
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// Polls `what` every half second until it holds, failing at `limit` with `why()`.
fn wait_for(limit: Duration, what: &str, mut f: impl FnMut() -> bool, why: impl Fn() -> String) {
    let t0 = Instant::now();
    while !f() {
        if t0.elapsed() > limit {
            panic!("{what} within {limit:?}: {}", why());
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

fn last_json(stdout: &str) -> Value {
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| panic!("no JSON line in {stdout}"));
    serde_json::from_str(line).unwrap()
}

/// The user and group this test runs as, `UID:GID`.
fn own_ids() -> (String, String) {
    let id = |flag: &str| ok(Command::new("id").arg(flag)).trim().to_string();
    (id("-u"), id("-g"))
}

/// The image built from this build's binary, a run folder with the short scenario and
/// small learner settings, and the cluster's settings: `None`, saying why, where no
/// Docker engine or Compose answers.
fn start() -> Option<(Cluster, PathBuf, String)> {
    let since = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    if !Command::new("docker")
        .args(["info", "--format", "{{.ServerVersion}}"])
        .output()
        .is_ok_and(|o| o.status.success())
    {
        println!("skipped: no Docker engine answers `docker info` on this machine");
        return None;
    }
    let Some(compose) = compose_program() else {
        println!("skipped: neither `docker compose` nor `docker-compose` is installed");
        return None;
    };
    let pid = std::process::id();
    let tag = format!("usg:test-{pid}");
    ok(Command::new(repo().join("deploy/build.sh")).args([
        "--binary",
        env!("CARGO_BIN_EXE_usg"),
        "--tag",
        &tag,
    ]));
    let d = std::env::temp_dir().join(format!("usg-compose-test-{pid}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(d.join("runs/ct")).unwrap();
    std::fs::write(d.join("runs/short.toml"), SCENARIO).unwrap();
    std::fs::write(d.join("runs/small.toml"), CONFIG).unwrap();
    let (uid, gid) = own_ids();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let env: Vec<(String, String)> = [
        ("USG_IMAGE", tag.clone()),
        ("USG_RUNS", d.join("runs").to_str().unwrap().to_string()),
        ("USG_RUN", "ct".into()),
        ("USG_SCENARIO", "/runs/short.toml".into()),
        ("USG_CONFIG", "/runs/small.toml".into()),
        ("USG_EPISODES", EPISODES.to_string()),
        ("USG_ALGO", "pdrm-maddpg".into()),
        ("USG_MAX_ACTORS", "6".into()),
        ("USG_UID", uid),
        ("USG_GID", gid),
        ("USG_PORT", port.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let cluster = Cluster {
        project: format!("usgtest{pid}"),
        compose,
        env,
        image: tag.clone(),
        since,
    };
    Some((cluster, d, tag))
}

/// Kills container `c`'s process with SIGKILL from the host, as a crash would (`docker
/// kill` counts as a manual stop, which no restart policy undoes); where this user cannot
/// signal it, `docker restart` stands in. Whether the process was killed.
fn crash(c: &str) -> bool {
    let pid = inspect(c, "{{.State.Pid}}");
    let killed = run(Command::new("kill").args(["-9", &pid]))
        .status
        .success();
    if !killed {
        println!("note: this user cannot signal the container's process; `docker restart` instead");
        ok(Command::new("docker").args(["restart", "-t", "0", c]));
    }
    killed
}

/// Replica 2 is actor 1; once it plays, its process is killed (SIGKILL from the host, as
/// a crash would: `docker kill` counts as a manual stop, which no restart policy undoes):
/// the policy brings it back as actor 1 again, and it joins the same learner.
fn crash_and_rejoin(cluster: &Cluster) {
    let victim = cluster.container("actor", 2);
    wait_for(
        Duration::from_secs(120),
        "actor replica 2 joined",
        || logs(&victim).1.contains("joined with weights"),
        || logs(&victim).1,
    );
    assert!(
        logs(&victim)
            .1
            .contains("actor id 1 from the container name")
    );
    let crashed = crash(&victim);
    wait_for(
        Duration::from_secs(60),
        "the killed actor restarted and joined again",
        || {
            (!crashed || inspect(&victim, "{{.RestartCount}}") != "0")
                && logs(&victim).1.matches("joined with weights").count() >= 2
        },
        || logs(&victim).1,
    );
    assert_eq!(
        logs(&victim)
            .1
            .matches("actor id 1 from the container name")
            .count(),
        2,
        "the restarted replica keeps its id"
    );
}

/// A stranger on the cluster's network: plain TCP to the TLS port, and a certificate of
/// another CA, get no session; the monitor's own certificates do (the control).
fn strangers_are_refused(cluster: &Cluster, d: &Path, tag: &str, net: &str) {
    let other = d.join("other-ca");
    ok(Command::new(env!("CARGO_BIN_EXE_usg")).args([
        "certs",
        other.to_str().unwrap(),
        "--actors",
        "1",
    ]));
    std::fs::set_permissions(
        other.join("actor-0.key"),
        std::os::unix::fs::PermissionsExt::from_mode(0o644),
    )
    .unwrap();
    let (uid, gid) = own_ids();
    let user = format!("{uid}:{gid}");
    let ask = |extra: &[&str], mount: &str| -> Output {
        let mut c = Command::new("docker");
        c.args([
            "run",
            "--rm",
            "--network",
            net,
            "--user",
            &user,
            "-v",
            mount,
            tag,
        ])
        .args([
            "alive",
            "--role",
            "router",
            // The cluster's certificates are bound to its run (`USG_RUN`).
            "--run",
            "ct",
            "--mode",
            "client",
            "--connect-timeout",
            "5",
        ])
        .args(extra);
        run(&mut c)
    };
    let other_mount = format!("{}:/other:ro", other.display());
    let plain = ask(&["--connect", "tcp/router:7447"], &other_mount);
    assert!(!plain.status.success(), "plain TCP got a session");
    let forged = ask(
        &[
            "--connect",
            "tls/router:7447",
            "--secure",
            "/other",
            "--as",
            "actor-0",
        ],
        &other_mount,
    );
    assert!(
        !forged.status.success(),
        "another CA's certificate got a session"
    );
    let own = ask(
        &["--connect", "tls/router:7447", "--secure", "/certs"],
        &format!("{}_certs-monitor:/certs:ro", cluster.project),
    );
    assert!(
        own.status.success(),
        "the monitor's certificate got no session: {}",
        String::from_utf8_lossy(&own.stderr)
    );
}

/// Fails, saying so, where the run ended before a fault could be made during it.
fn still_training(learner: &str, before: &str) {
    assert_eq!(
        inspect(learner, "{{.State.Status}}"),
        "running",
        "the run ended before {before}: raise USG_EPISODES so that the faults fall within it"
    );
}

/// Replica 3 (actor 2) is cut from the cluster's network for longer than Zenoh's lease
/// (10 s), then joined again: it notices that its session lost the router, waits for the
/// link on a fresh session, and plays again under its own id; the router stays up.
fn partition_and_rejoin(cluster: &Cluster, learner: &str, net: &str) {
    let victim = cluster.container("actor", 3);
    wait_for(
        Duration::from_secs(120),
        "actor replica 3 joined",
        || logs(&victim).1.contains("joined with weights"),
        || logs(&victim).1,
    );
    still_training(learner, "the partition");
    let cut = Instant::now();
    ok(Command::new("docker").args(["network", "disconnect", net, &victim]));
    wait_for(
        Duration::from_secs(60),
        "the cut actor saw that its session lost the router",
        || logs(&victim).1.contains("lost its router"),
        || logs(&victim).1,
    );
    // The fault lasts 20 s in all, whatever the lease took of it.
    if let Some(rest) = Duration::from_secs(20).checked_sub(cut.elapsed()) {
        std::thread::sleep(rest);
    }
    ok(Command::new("docker").args(["network", "connect", net, &victim]));
    wait_for(
        Duration::from_secs(90),
        "the cut actor joined again after the link came back",
        || logs(&victim).1.matches("joined with weights").count() >= 2,
        || logs(&victim).1,
    );
    assert!(
        logs(&victim)
            .1
            .contains("actor id 2 from the container name"),
        "the rejoined replica keeps its id"
    );
}

/// The learner's process is killed once it has saved a checkpoint: its restart policy
/// brings it back, it resumes from that checkpoint with its counters, and the actors
/// follow the new incarnation. Returns the UAV updates it resumed at.
fn learner_crash_and_resume(learner: &str, d: &Path) -> u64 {
    wait_for(
        Duration::from_secs(120),
        "the learner saved a checkpoint",
        || d.join("runs/ct/checkpoint.usgc").exists(),
        || logs(learner).1,
    );
    still_training(learner, "the learner's crash");
    crash(learner);
    wait_for(
        Duration::from_secs(90),
        "the killed learner restarted from its checkpoint",
        || logs(learner).1.contains("resumed from"),
        || logs(learner).1,
    );
    let err = logs(learner).1;
    let line = err.lines().find(|l| l.contains("resumed from")).unwrap();
    let updates: u64 = line
        .split(" at ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no update count in `{line}`"));
    assert!(updates > 0, "resumed at 0 updates: {line}");
    updates
}

/// The learner ends the run at its episode budget with nothing rejected; every actor then
/// stops, each having played under its own id; the run folder is on the host.
fn the_run_ends_with_every_actor(cluster: &Cluster, learner: &str, d: &Path, resumed_at: u64) {
    wait_for(
        Duration::from_secs(600),
        "the learner finished",
        || inspect(learner, "{{.State.Status}}") == "exited",
        || logs(learner).1,
    );
    assert_eq!(inspect(learner, "{{.State.ExitCode}}"), "0");
    let ls = last_json(&logs(learner).0);
    assert_eq!(ls["episodes"], EPISODES, "{ls}");
    assert_eq!(ls["rejected"], 0, "{ls}");
    assert!(
        ls["uav_updates"].as_u64().unwrap() > resumed_at,
        "the resumed learner's updates carry on from {resumed_at}: {ls}"
    );
    let mut ids = Vec::new();
    for k in 1..=4 {
        let c = cluster.container("actor", k);
        wait_for(
            Duration::from_secs(60),
            "every actor stopped after the learner",
            || inspect(&c, "{{.State.Status}}") == "exited",
            || logs(&c).1,
        );
        let s = last_json(&logs(&c).0);
        assert!(
            s["episodes"].as_u64().unwrap() > 0,
            "{c} played nothing: {s}\n{}",
            cluster.deaths(&c)
        );
        assert!(
            s["incarnations_seen"].as_u64().unwrap() >= 2,
            "{c} did not follow the restarted learner: {s}\n{}",
            cluster.deaths(&c)
        );
        ids.push(s["id"].as_u64().unwrap());
    }
    ids.sort_unstable();
    assert_eq!(ids, [0, 1, 2, 3], "one id per replica");
    assert!(d.join("runs/ct/checkpoint.usgc").exists());
    assert!(d.join("runs/ct/episodes.csv").exists());
}

/// `down -v` leaves no container, network or volume of the project.
fn down_leaves_nothing(cluster: &Cluster) {
    cluster.down();
    let filter = format!("label=com.docker.compose.project={}", cluster.project);
    let left = |args: &[&str]| {
        ok(Command::new("docker")
            .args(args)
            .args(["--filter", &filter]))
    };
    let containers = left(&["ps", "-aq"]);
    assert!(
        containers.trim().is_empty(),
        "containers left: {containers}"
    );
    assert!(
        left(&["network", "ls", "-q"]).trim().is_empty(),
        "networks left"
    );
    assert!(
        left(&["volume", "ls", "-q"]).trim().is_empty(),
        "volumes left"
    );
}

#[test]
fn the_closed_cluster_trains_with_scaled_actors_and_survives_a_killed_one() {
    let Some((cluster, d, tag)) = start() else {
        return;
    };
    ok(&mut cluster.cmd(&["up", "-d", "--scale", "actor=4"]));
    let learner = cluster.container("learner", 1);
    crash_and_rejoin(&cluster);
    let net = inspect(
        &learner,
        "{{range $k, $v := .NetworkSettings.Networks}}{{$k}}{{end}}",
    );
    strangers_are_refused(&cluster, &d, &tag, &net);
    partition_and_rejoin(&cluster, &learner, &net);
    let resumed_at = learner_crash_and_resume(&learner, &d);
    the_run_ends_with_every_actor(&cluster, &learner, &d, resumed_at);
    let router = cluster.container("router", 1);
    assert_eq!(
        inspect(&router, "{{.RestartCount}}"),
        "0",
        "the router went down: {}",
        logs(&router).1
    );
    down_leaves_nothing(&cluster);
    let _ = std::fs::remove_dir_all(&d);
}
