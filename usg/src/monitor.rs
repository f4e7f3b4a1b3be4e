//! `usg monitor`: every topic of one run, live, from any machine that reaches the bus.
//!
//! One subscriber on `usg/<run>/**` counts messages and bytes per key; one liveliness
//! subscriber on `usg/<run>/alive/**` says which roles are alive. The messages a person
//! watches for are decoded as they pass: the learner's metrics and flow control, every
//! status, the weights versions the learner publishes and the ones each actor's batches
//! were acted with (its lag), each actor's episodes, and the commander's reports and
//! answers. Every `--interval` a [`Snapshot`] is drawn in place on the terminal, or printed
//! as one JSON line (`--json`). [`Monitor`] is the state, testable without a bus.

use anyhow::Result;
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use usg_bus_schema::session::Shutdown;
use usg_bus_schema::{self as bus, Keys, Metrics, Role, Status, Team};
use zenoh::Wait;

/// Keys counted one by one at most; the rest are summed under `(other)`, so a peer that
/// invents keys cannot grow the monitor without bound.
pub const MAX_KEYS: usize = 256;

/// What the monitor has seen of one run.
pub struct Monitor {
    root: String,
    started: Instant,
    last: Instant,
    keys: BTreeMap<String, KeyCount>,
    alive: BTreeMap<String, bool>,
    status: BTreeMap<String, StatusView>,
    learner: BTreeMap<String, f64>,
    flow: Option<bus::Flow>,
    weights: BTreeMap<String, WeightsView>,
    actors: BTreeMap<u32, ActorView>,
    /// Messages on a known key that did not decode.
    undecoded: u64,
}

#[derive(Default, Clone)]
struct KeyCount {
    msgs: u64,
    bytes: u64,
    window_msgs: u64,
    window_bytes: u64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StatusView {
    pub state: bus::RoleState,
    pub detail: String,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct WeightsView {
    pub version: u64,
    pub incarnation: u64,
    pub algo: String,
}

#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ActorView {
    pub id: u32,
    /// The weights version its last UAV batch was acted with.
    pub policy_version: Option<u64>,
    /// The learner's UAV weights version minus that: how far behind it acts.
    pub lag: Option<u64>,
    pub batches: u64,
    pub steps: u64,
    pub episodes: u64,
    pub last_episode_reward: Option<f64>,
    pub wins: u64,
}

/// One key's traffic over the last interval and in all.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct KeyRate {
    /// The key under `usg/<run>/`.
    pub key: String,
    pub msgs_per_s: f64,
    pub bytes_per_s: f64,
    pub msgs: u64,
    pub bytes: u64,
}

/// What `usg monitor` shows once an interval.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Snapshot {
    /// Seconds since the monitor started.
    pub t_s: f64,
    pub run: String,
    /// Ids of the processes whose liveliness tokens are up, by role.
    pub alive: BTreeMap<String, Vec<u32>>,
    /// Every status heard, by `role/id`.
    pub status: BTreeMap<String, StatusView>,
    /// The learner's latest metrics (updates, episodes, `bus_*` drops and rejections…).
    pub learner: BTreeMap<String, f64>,
    pub queue_fill: Option<f64>,
    pub incarnation: Option<u64>,
    /// The latest weights the learner published, by team.
    pub weights: BTreeMap<String, WeightsView>,
    pub actors: Vec<ActorView>,
    pub keys: Vec<KeyRate>,
    /// Messages on a known key that failed to decode.
    pub undecoded: u64,
}

impl Monitor {
    pub fn new(keys: &Keys) -> Monitor {
        let now = Instant::now();
        Monitor {
            root: keys.root(),
            started: now,
            last: now,
            keys: BTreeMap::new(),
            alive: BTreeMap::new(),
            status: BTreeMap::new(),
            learner: BTreeMap::new(),
            flow: None,
            weights: BTreeMap::new(),
            actors: BTreeMap::new(),
            undecoded: 0,
        }
    }

    /// One message on `key` (a full key expression under the run's root).
    pub fn observe(&mut self, key: &str, bytes: &[u8]) {
        let Some(rel) = key.strip_prefix(&self.root) else {
            return;
        };
        let slot = if self.keys.contains_key(rel) || self.keys.len() < MAX_KEYS {
            rel.to_string()
        } else {
            "(other)".to_string()
        };
        let c = self.keys.entry(slot).or_default();
        c.msgs += 1;
        c.bytes += bytes.len() as u64;
        c.window_msgs += 1;
        c.window_bytes += bytes.len() as u64;
        let parts: Vec<&str> = rel.split('/').collect();
        let ok = match parts.as_slice() {
            ["transitions", _, _] => bus::decode_transitions(bytes)
                .map(|b| self.batch(&b))
                .is_ok(),
            ["weights", team] => bus::decode_weights(bytes)
                .map(|w| {
                    self.weights.insert(
                        team.to_string(),
                        WeightsView {
                            version: w.version,
                            incarnation: w.incarnation,
                            algo: w.algo,
                        },
                    );
                })
                .is_ok(),
            ["flow"] => bus::decode_json::<bus::Flow>(bytes)
                .map(|f| self.flow = Some(f))
                .is_ok(),
            ["metrics", "learner", _] => bus::decode_json::<Metrics>(bytes)
                .map(|m| self.learner = m.values)
                .is_ok(),
            ["metrics", "actor", id] => {
                match (bus::decode_json::<Metrics>(bytes), id.parse::<u32>()) {
                    (Ok(m), Ok(id)) => {
                        let a = self.actor(id);
                        if let Some(r) = m.episode_reward() {
                            a.episodes += 1;
                            a.last_episode_reward = Some(r);
                            if m.values.get("win").is_some_and(|&w| w > 0.5) {
                                a.wins += 1;
                            }
                        }
                        true
                    }
                    _ => false,
                }
            }
            ["status", role, id] => bus::decode_json::<Status>(bytes)
                .map(|s| {
                    self.status.insert(
                        format!("{role}/{id}"),
                        StatusView {
                            state: s.state,
                            detail: s.detail,
                        },
                    );
                })
                .is_ok(),
            _ => true,
        };
        if !ok {
            self.undecoded += 1;
        }
    }

    fn actor(&mut self, id: u32) -> &mut ActorView {
        self.actors.entry(id).or_insert_with(|| ActorView {
            id,
            ..Default::default()
        })
    }

    fn batch(&mut self, b: &bus::TransitionBatch) {
        let a = self.actor(b.actor_id);
        a.batches += 1;
        a.steps += b.steps as u64;
        if b.team == Team::Uav {
            a.policy_version = Some(b.policy_version);
        }
    }

    /// A liveliness token under the run's root came up or went.
    pub fn liveliness(&mut self, key: &str, up: bool) {
        if let Some(rel) = key.strip_prefix(&self.root)
            && let Some(who) = rel.strip_prefix("alive/")
            && (self.alive.contains_key(who) || self.alive.len() < MAX_KEYS)
        {
            self.alive.insert(who.to_string(), up);
        }
    }

    /// The tokens a liveliness query found just now: these are alive, no other is. (The
    /// subscription alone misses a token declared before a peer's link to this monitor
    /// came up, since Zenoh peers pass on only their own tokens.)
    pub fn alive_now(&mut self, found: &[String]) {
        for up in self.alive.values_mut() {
            *up = false;
        }
        for k in found {
            self.liveliness(k, true);
        }
    }

    /// What has been seen, with rates over the time since the last snapshot.
    pub fn snapshot(&mut self) -> Snapshot {
        let secs = self.last.elapsed().as_secs_f64().max(1e-3);
        self.last = Instant::now();
        let keys = self
            .keys
            .iter_mut()
            .map(|(k, c)| {
                let r = KeyRate {
                    key: k.clone(),
                    msgs_per_s: c.window_msgs as f64 / secs,
                    bytes_per_s: c.window_bytes as f64 / secs,
                    msgs: c.msgs,
                    bytes: c.bytes,
                };
                c.window_msgs = 0;
                c.window_bytes = 0;
                r
            })
            .collect();
        let mut alive: BTreeMap<String, Vec<u32>> = BTreeMap::new();
        for (who, up) in &self.alive {
            if let (true, Some((role, id))) = (up, who.split_once('/'))
                && let Ok(id) = id.parse()
            {
                alive.entry(role.to_string()).or_default().push(id);
            }
        }
        let uav_version = self.weights.get(Team::Uav.as_str()).map(|w| w.version);
        let actors = self
            .actors
            .values()
            .map(|a| ActorView {
                lag: match (uav_version, a.policy_version) {
                    (Some(l), Some(p)) => Some(l.saturating_sub(p)),
                    _ => None,
                },
                ..a.clone()
            })
            .collect();
        Snapshot {
            t_s: self.started.elapsed().as_secs_f64(),
            run: self
                .root
                .trim_start_matches("usg/")
                .trim_end_matches('/')
                .into(),
            alive,
            status: self.status.clone(),
            learner: self.learner.clone(),
            queue_fill: self.flow.as_ref().map(|f| f.queue_fill),
            incarnation: self.flow.as_ref().map(|f| f.incarnation),
            weights: self.weights.clone(),
            actors,
            keys,
            undecoded: self.undecoded,
        }
    }
}

/// The snapshot as a person reads it on a terminal.
pub fn render(s: &Snapshot) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let ids = |r: &str| {
        s.alive
            .get(r)
            .map(|v| {
                v.iter()
                    .map(|i| i.to_string())
                    .collect::<Vec<_>>()
                    .join(",")
            })
            .unwrap_or_else(|| "-".into())
    };
    let _ = writeln!(
        o,
        "usg monitor · run `{}` · {:.0} s · alive: learner [{}] actors [{}] commander [{}]",
        s.run,
        s.t_s,
        ids(Role::Learner.as_str()),
        ids(Role::Actor.as_str()),
        ids(Role::Commander.as_str())
    );
    // A figure not heard yet reads `-`, not NaN.
    let l = |k: &str| s.learner.get(k).map_or("-".into(), |v| format!("{v:.0}"));
    // The batches refused as implausible, by reason, where there are some.
    let implausible: Vec<String> = s
        .learner
        .iter()
        .filter_map(|(k, v)| {
            let why = k.strip_prefix("bus_implausible_")?;
            (*v > 0.0).then(|| format!("{v:.0} {why}"))
        })
        .collect();
    let implausible = if implausible.is_empty() {
        String::new()
    } else {
        format!(" (implausible: {})", implausible.join(", "))
    };
    // A learner count, worded by `say`, where it is above zero.
    let nonzero = |key: &str, say: &dyn Fn(f64) -> String| match s.learner.get(key) {
        Some(&n) if n > 0.0 => say(n),
        _ => String::new(),
    };
    // Episode reports refused because their actor had not delivered their steps.
    let unearned = nonzero("bus_unearned_episodes", &|n| {
        format!(" · {n:.0} episode reports unearned")
    });
    // Batches dropped because their actor held its share of a half-full queue.
    let over_share = nonzero("bus_over_share_batches", &|n| {
        format!(" ({n:.0} batches over their actor's share)")
    });
    let _ = writeln!(
        o,
        "learner: {} UAV updates · {} episodes · weights v{} · queue {}% · {} env steps/s · \
         dropped {} steps{over_share} · rejected {}{implausible}{unearned} · lost {} batches · failures {}",
        l("uav_updates"),
        l("episodes"),
        s.weights
            .get("uav")
            .map_or("-".into(), |w| w.version.to_string()),
        s.queue_fill
            .map_or("-".into(), |q| format!("{:.0}", 100.0 * q)),
        l("env_steps_per_s"),
        l("bus_dropped_steps"),
        l("bus_rejected"),
        l("bus_lost_batches"),
        l("learner_failures")
    );
    let _ = writeln!(o, "\nstatus");
    for (who, st) in &s.status {
        let _ = writeln!(
            o,
            "  {who:<14} {:<9} {}",
            format!("{:?}", st.state).to_lowercase(),
            st.detail.chars().take(90).collect::<String>()
        );
    }
    let _ = writeln!(
        o,
        "\n{:<8} {:>9} {:>5} {:>9} {:>10} {:>9} {:>12}",
        "actor", "acts on", "lag", "batches", "steps", "episodes", "last reward"
    );
    for a in &s.actors {
        let opt = |x: Option<u64>| x.map_or("-".into(), |v| v.to_string());
        let _ = writeln!(
            o,
            "{:<8} {:>9} {:>5} {:>9} {:>10} {:>9} {:>12}",
            a.id,
            opt(a.policy_version),
            opt(a.lag),
            a.batches,
            a.steps,
            a.episodes,
            a.last_episode_reward
                .map_or("-".into(), |r| format!("{r:.1}"))
        );
    }
    let _ = writeln!(
        o,
        "\n{:<34} {:>9} {:>11} {:>10} {:>12}",
        "key", "msg/s", "KB/s", "msgs", "MB"
    );
    for k in &s.keys {
        let _ = writeln!(
            o,
            "{:<34} {:>9.1} {:>11.1} {:>10} {:>12.2}",
            k.key,
            k.msgs_per_s,
            k.bytes_per_s / 1e3,
            k.msgs,
            k.bytes as f64 / 1e6
        );
    }
    if s.undecoded > 0 {
        let _ = writeln!(o, "\n{} messages on known keys did not decode", s.undecoded);
    }
    o
}

/// How `usg monitor` runs.
pub struct MonitorOptions {
    pub interval: Duration,
    /// Stop after this long (None: until Ctrl-C).
    pub duration: Option<Duration>,
    pub json: bool,
}

/// Watches the run of `keys` on `session` until `shutdown` or the duration.
pub fn run(
    session: &zenoh::Session,
    keys: &Keys,
    opts: &MonitorOptions,
    shutdown: Shutdown,
) -> Result<()> {
    let m = std::sync::Arc::new(std::sync::Mutex::new(Monitor::new(keys)));
    let all = keys.all();
    let m1 = m.clone();
    let _sub = session
        .declare_subscriber(&all)
        .callback(move |s| {
            m1.lock()
                .unwrap_or_else(|p| p.into_inner())
                .observe(s.key_expr().as_str(), &s.payload().to_bytes());
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {all}: {e}"))?;
    let alive = keys.all_alive();
    let m2 = m.clone();
    let _alive = session
        .liveliness()
        .declare_subscriber(&alive)
        .history(true)
        .callback(move |s| {
            m2.lock().unwrap_or_else(|p| p.into_inner()).liveliness(
                s.key_expr().as_str(),
                s.kind() == zenoh::sample::SampleKind::Put,
            );
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to the liveliness of {alive}: {e}"))?;
    let t0 = Instant::now();
    let tty = std::io::IsTerminal::is_terminal(&std::io::stdout());
    loop {
        let wake = Instant::now() + opts.interval;
        let query = session
            .liveliness()
            .get(&alive)
            .timeout(opts.interval.mul_f64(0.8))
            .wait()
            .ok();
        while Instant::now() < wake && !shutdown.is_set() {
            std::thread::sleep(Duration::from_millis(20));
        }
        // Who answered the liveliness query of this interval: with the query over, that is
        // who is alive, tokens the subscription missed included.
        if let Some(q) = &query {
            let mut found = Vec::new();
            let over = loop {
                match q.try_recv() {
                    Ok(Some(r)) => found.extend(r.result().ok().map(|s| s.key_expr().to_string())),
                    Ok(None) => break false,
                    Err(_) => break true,
                }
            };
            if over {
                m.lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .alive_now(&found);
            }
        }
        let s = m.lock().unwrap_or_else(|p| p.into_inner()).snapshot();
        if opts.json {
            println!("{}", serde_json::to_string(&s)?);
        } else if tty {
            // Home, clear, draw: the view refreshes in place.
            print!("\x1b[H\x1b[2J{}", render(&s));
        } else {
            println!("{}", render(&s));
        }
        if shutdown.is_set() || opts.duration.is_some_and(|d| t0.elapsed() >= d) {
            return Ok(());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(actor: u32, version: u64) -> Vec<u8> {
        let (s, n, o, a) = (2usize, 1usize, 2usize, 1usize);
        bus::encode_bulk(&bus::Bulk::Transitions(bus::TransitionBatch {
            team: Team::Uav,
            actor_id: actor,
            policy_version: version,
            seq: 0,
            steps: s as u32,
            n_agents: n as u16,
            obs_dim: o as u16,
            act_dim: a as u16,
            obs: vec![0.0; s * n * o],
            act: vec![0.0; s * n * a],
            reward: vec![0.0; s * n],
            team_reward: vec![0.0; s],
            next_obs: vec![0.0; s * n * o],
            terminal: vec![false; s],
            volition: vec![bus::Volition::Autonomous; s],
        }))
    }

    #[test]
    fn counts_keys_lags_and_the_living() {
        let k = Keys::new("r").unwrap();
        let mut m = Monitor::new(&k);
        let w = bus::Weights {
            team: Team::Uav,
            version: 9,
            algo: "pdrm-maddpg".into(),
            incarnation: 5,
            scenario: "s#0".into(),
            tensors: vec![],
        };
        m.observe(
            &k.weights(Team::Uav),
            &bus::encode_bulk(&bus::Bulk::Weights(w)),
        );
        m.observe(&k.transitions(Team::Uav, 0), &batch(0, 7));
        m.observe(&k.transitions(Team::Uav, 1), &batch(1, 9));
        m.observe(&k.transitions(Team::Uav, 0), b"garbage");
        m.observe("usg/other-run/flow", b"{}");
        m.liveliness(&k.alive(Role::Actor, 1), true);
        m.liveliness(&k.alive(Role::Actor, 0), true);
        m.liveliness(&k.alive(Role::Actor, 0), false);
        m.liveliness(&k.alive(Role::Learner, 0), true);
        let s = m.snapshot();
        // A liveliness query's answer is the truth of the moment.
        m.alive_now(&[k.alive(Role::Actor, 0), k.alive(Role::Commander, 0)]);
        let now = m.snapshot();
        assert_eq!(now.alive["actor"], vec![0]);
        assert_eq!(now.alive["commander"], vec![0]);
        assert!(!now.alive.contains_key("learner"), "{:?}", now.alive);
        assert_eq!(s.run, "r");
        assert_eq!(s.alive["actor"], vec![1]);
        assert_eq!(s.alive["learner"], vec![0]);
        let lags: Vec<_> = s.actors.iter().map(|a| (a.id, a.lag)).collect();
        assert_eq!(lags, vec![(0, Some(2)), (1, Some(0))]);
        let t = s
            .keys
            .iter()
            .find(|r| r.key == "transitions/uav/0")
            .unwrap();
        assert_eq!(t.msgs, 2);
        assert!(t.msgs_per_s > 0.0);
        assert_eq!(s.undecoded, 1);
        assert!(s.keys.iter().all(|r| !r.key.contains("other-run")));
        // The window starts again: no new messages, no rate; the totals stay.
        let s2 = m.snapshot();
        let t = s2
            .keys
            .iter()
            .find(|r| r.key == "transitions/uav/0")
            .unwrap();
        assert_eq!((t.msgs, t.msgs_per_s), (2, 0.0));
        assert!(render(&s2).contains("transitions/uav/1"));
    }

    #[test]
    fn figures_not_heard_yet_read_as_dashes() {
        let k = Keys::new("r").unwrap();
        let text = render(&Monitor::new(&k).snapshot());
        assert!(
            text.contains("learner: - UAV updates · - episodes · weights v- · queue -%"),
            "{text}"
        );
        assert!(!text.contains("NaN"), "{text}");
    }

    #[test]
    fn invented_keys_are_bounded() {
        let k = Keys::new("r").unwrap();
        let mut m = Monitor::new(&k);
        for i in 0..(MAX_KEYS + 50) {
            m.observe(&format!("usg/r/junk/{i}"), b"x");
        }
        let s = m.snapshot();
        assert_eq!(s.keys.len(), MAX_KEYS + 1);
        assert_eq!(s.keys.iter().find(|r| r.key == "(other)").unwrap().msgs, 50);
    }
}
