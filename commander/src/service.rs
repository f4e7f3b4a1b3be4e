//! `usg commander` on the bus: it reads every actor's situation reports (and, as an oracle,
//! their ground truth), answers each on the asking actor's intention key, and appends every
//! exchange to a JSON-lines log, the paper's interaction history D_CI.
//!
//! It holds no state the actors depend on: a commander started late, restarted or killed
//! only leaves requests unanswered, which the actors count and give up on.

use crate::console::{self, ConsoleState};
use crate::oracle::{NoAnswer, Oracle, OracleConfig};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};
use usg_bus_schema::session::Shutdown;
use usg_bus_schema::{
    self as bus, GroundTruth, Intention, Keys, Role, SCHEMA_VERSION, SituationReport, Status,
};
use zenoh::Wait;

/// A report whose ground truth has not come within this long is given up (counted).
pub const MATCH_WINDOW: Duration = Duration::from_secs(10);
/// At most this many reports wait for their truth at once; the oldest go first.
pub const MAX_WAITING: usize = 10_000;

/// How the commander runs.
#[derive(Debug, Clone)]
pub struct CommanderOptions {
    pub run: String,
    /// The oracle's intel feed.
    pub oracle: OracleConfig,
    /// The interaction log (JSON lines), appended to; none: no log.
    pub log: Option<PathBuf>,
    /// A person at the console answers the followed copy's requests; none: the oracle
    /// answers everything.
    pub console: Option<ConsoleOptions>,
}

/// The console mode's settings.
#[derive(Debug, Clone)]
pub struct ConsoleOptions {
    /// Where the page is served, e.g. `127.0.0.1:8090`.
    pub addr: String,
    /// How long a request waits for a person (wall-clock time).
    pub timeout: Duration,
    /// An overdue request (and every other copy's) goes to the oracle where it has the
    /// ground truth; otherwise it expires.
    pub fallback: bool,
    /// Who may use the page: the holder of its token.
    pub access: console::Access,
}

/// What the commander did, printed as JSON when it exits.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct CommanderSummary {
    pub reports: u64,
    pub truths: u64,
    /// Answers published.
    pub answered: u64,
    /// Requests the feed left unanswered (`availability`).
    pub unavailable: u64,
    /// Reports given up because their truth never came, or truth without its report.
    pub unmatched: u64,
    /// Messages that failed to decode or validate.
    pub rejected: u64,
    /// Console mode: answers a person gave, requests that fell back to the oracle, and
    /// requests that expired unanswered.
    pub human: u64,
    pub fell_back: u64,
    pub expired: u64,
}

/// One line of the interaction log.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LogLine {
    /// Wall-clock time of the answer, seconds since the Unix epoch.
    pub wall: f64,
    pub report: SituationReport,
    /// The answer, or null where none was given.
    pub answer: Option<Intention>,
    /// `answered` (the oracle), `human`, `unavailable` or `expired`.
    pub outcome: String,
    /// Wall-clock milliseconds from the report's arrival to the answer's publication.
    pub latency_ms: f64,
}

enum Incoming {
    Report(SituationReport),
    Truth(GroundTruth),
    Rejected,
}

type Key = (u32, u32, u64, u64);

#[derive(Default)]
struct Waiting {
    report: Option<(SituationReport, Instant)>,
    truth: Option<GroundTruth>,
    since: Option<Instant>,
}

/// Appends one exchange to the log, as one whole line per write: a commander killed
/// mid-run leaves no torn line.
fn write_line(
    f: &mut std::fs::File,
    report: SituationReport,
    answer: Option<Intention>,
    outcome: &str,
    latency_ms: f64,
) -> anyhow::Result<()> {
    let line = LogLine {
        wall: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64()),
        report,
        answer,
        outcome: outcome.into(),
        latency_ms,
    };
    let mut bytes = serde_json::to_vec(&line)?;
    bytes.push(b'\n');
    f.write_all(&bytes)?;
    Ok(())
}

/// Opens the interaction log for appending. A last line left without its end (a writer
/// killed mid-line by an older build, a full disk) is closed first, so that the lines
/// appended now stay whole.
pub fn open_log(p: &std::path::Path) -> anyhow::Result<std::fs::File> {
    use std::io::{Read, Seek, SeekFrom};
    let what = || format!("opening the interaction log {}", p.display());
    // Its folder may not be there yet (the run folder a learner has still to create).
    if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("{}: {e}", what()))?;
    }
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .read(true)
        .append(true)
        .open(p)
        .map_err(|e| anyhow::anyhow!("{}: {e}", what()))?;
    let len = f
        .metadata()
        .map_err(|e| anyhow::anyhow!("{}: {e}", what()))?
        .len();
    if len > 0 {
        let mut last = [0u8; 1];
        f.seek(SeekFrom::Start(len - 1))?;
        f.read_exact(&mut last)?;
        if last[0] != b'\n' {
            f.write_all(b"\n")?;
        }
    }
    Ok(f)
}

/// Runs the commander on `session` until `shutdown` is set: subscribe, serve the console
/// where there is one, then one [`Commander::turn`] after another.
pub fn run(
    session: &zenoh::Session,
    opts: CommanderOptions,
    shutdown: Shutdown,
) -> anyhow::Result<CommanderSummary> {
    let keys = Keys::new(&opts.run).map_err(anyhow::Error::msg)?;
    let oracle = Oracle::new(opts.oracle.clone()).map_err(anyhow::Error::msg)?;
    let log = match &opts.log {
        Some(p) => Some(open_log(p)?),
        None => None,
    };
    let (tx, rx) = mpsc::channel::<Incoming>();
    let sub = |key: String, truth: bool| {
        let (tx, k) = (tx.clone(), keys.clone());
        session
            .declare_subscriber(key)
            .callback(move |s| {
                let b = s.payload().to_bytes();
                let from = k.actor_of(s.key_expr().as_str());
                let m = if truth {
                    bus::decode_json::<GroundTruth>(&b).and_then(|t| {
                        bus::speaks_for(from, t.actor_id)?;
                        Ok(Incoming::Truth(t))
                    })
                } else {
                    bus::decode_json::<SituationReport>(&b).and_then(|r| {
                        bus::speaks_for(from, r.actor_id)?;
                        Ok(Incoming::Report(r))
                    })
                };
                let _ = tx.send(m.unwrap_or_else(|e| {
                    tracing::warn!("commander: dropped a message on {}: {e}", s.key_expr());
                    Incoming::Rejected
                }));
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing: {e}"))
    };
    let _subs = [
        sub(keys.all_reports(), false)?,
        sub(keys.all_truth(), true)?,
    ];
    // The console: its page on its own thread, what it shows here.
    let view = Arc::new(Mutex::new(ConsoleState::default()));
    let (human_tx, human_rx) = mpsc::channel::<console::Answered>();
    let _page = match &opts.console {
        Some(c) => {
            let l = std::net::TcpListener::bind(&c.addr)
                .map_err(|e| anyhow::anyhow!("serving the console on {}: {e}", c.addr))?;
            let at = l.local_addr()?;
            let host = if at.ip().is_unspecified() {
                format!("127.0.0.1:{}", at.port())
            } else {
                at.to_string()
            };
            tracing::info!(
                "commander console on http://{host}/?token={} (the token is this run's: keep the address to yourself)",
                c.access.token()
            );
            let (v, sd, access) = (view.clone(), shutdown.clone(), c.access.clone());
            Some(std::thread::spawn(move || {
                console::serve(l, v, human_tx, access, sd)
            }))
        }
        None => None,
    };
    let window = match &opts.console {
        Some(c) => MATCH_WINDOW.max(c.timeout + Duration::from_secs(5)),
        None => MATCH_WINDOW,
    };
    let mut c = Commander {
        session,
        keys,
        oracle,
        log,
        console: opts.console,
        view,
        held: Default::default(),
        waiting: HashMap::new(),
        window,
        s: CommanderSummary::default(),
    };
    let _token = session
        .liveliness()
        .declare_token(c.keys.alive(Role::Commander, 0))
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the commander's liveliness token: {e}"))?;
    let mut last_status = Instant::now() - Duration::from_secs(1);
    c.status(bus::RoleState::Running);
    while !shutdown.is_set() {
        match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(m) => c.take(m),
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
        c.turn(&human_rx)?;
        if last_status.elapsed() >= Duration::from_secs(1) {
            last_status = Instant::now();
            c.status(bus::RoleState::Running);
        }
    }
    c.status(bus::RoleState::Stopped);
    Ok(c.s)
}

/// The commander's state between messages: what waits for its truth or for a person.
struct Commander<'a> {
    session: &'a zenoh::Session,
    keys: Keys,
    oracle: Oracle,
    log: Option<std::fs::File>,
    console: Option<ConsoleOptions>,
    /// What the console page shows (shared with its thread).
    view: Arc<Mutex<ConsoleState>>,
    /// Requests held for the person, by key.
    held: std::collections::HashSet<Key>,
    /// Reports and truths by request, until both are in.
    waiting: HashMap<Key, Waiting>,
    /// How long a report waits for its truth (longer with a person to wait for).
    window: Duration,
    s: CommanderSummary,
}

impl Commander<'_> {
    /// Files one incoming message.
    fn take(&mut self, m: Incoming) {
        match m {
            Incoming::Rejected => self.s.rejected += 1,
            Incoming::Report(r) => {
                self.s.reports += 1;
                let key = (r.actor_id, r.env, r.episode, r.request);
                if let Some(c) = &self.console {
                    let mut v = self.view.lock().unwrap_or_else(|p| p.into_inner());
                    if v.offer(&r) {
                        self.held.insert(key);
                    } else if !c.fallback {
                        // Another copy's request, and no oracle to fall back to.
                        self.s.expired += 1;
                        v.expired += 1;
                        return;
                    }
                }
                let w = self.waiting.entry(key).or_default();
                w.since.get_or_insert_with(Instant::now);
                w.report = Some((r, Instant::now()));
            }
            Incoming::Truth(t) => {
                self.s.truths += 1;
                let key = (t.actor_id, t.env, t.episode, t.request);
                let w = self.waiting.entry(key).or_default();
                w.since.get_or_insert_with(Instant::now);
                w.truth = Some(t);
            }
        }
    }

    /// The chores after each message (or quiet spell): the person's answers, the requests
    /// overdue at the console, the oracle's answers, and giving up on what waited too long.
    fn turn(&mut self, human: &mpsc::Receiver<console::Answered>) -> anyhow::Result<()> {
        while let Ok((r, i)) = human.try_recv() {
            self.human_answer(r, i)?;
        }
        self.overdue()?;
        self.answer_ready()?;
        self.give_up_stale();
        Ok(())
    }

    /// Sends an answer to the actor that asked.
    fn publish(&self, actor: u32, i: &Intention) {
        if let Err(e) = self
            .session
            .put(self.keys.intention(actor), bus::encode_json(i))
            .wait()
        {
            tracing::warn!("publishing an answer: {e}");
        }
    }

    fn log(
        &mut self,
        r: SituationReport,
        i: Option<Intention>,
        outcome: &str,
        ms: f64,
    ) -> anyhow::Result<()> {
        match &mut self.log {
            Some(f) => write_line(f, r, i, outcome, ms),
            None => Ok(()),
        }
    }

    /// An answer a person gave at the console.
    fn human_answer(&mut self, r: SituationReport, i: Intention) -> anyhow::Result<()> {
        let key = (r.actor_id, r.env, r.episode, r.request);
        self.held.remove(&key);
        self.waiting.remove(&key);
        self.publish(r.actor_id, &i);
        self.s.human += 1;
        self.log(r, Some(i), "human", 0.0)
    }

    /// Requests that waited too long for the person: to the oracle, or expired.
    fn overdue(&mut self) -> anyhow::Result<()> {
        let Some(c) = self.console.clone() else {
            return Ok(());
        };
        let overdue = self
            .view
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .overdue(c.timeout);
        for r in overdue {
            let key = (r.actor_id, r.env, r.episode, r.request);
            self.held.remove(&key);
            let truth = self.waiting.get(&key).is_some_and(|w| w.truth.is_some());
            if c.fallback && truth {
                self.s.fell_back += 1;
                self.view
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .fell_back += 1;
            } else {
                self.waiting.remove(&key);
                self.s.expired += 1;
                self.view.lock().unwrap_or_else(|p| p.into_inner()).expired += 1;
                self.log(r, None, "expired", c.timeout.as_secs_f64() * 1e3)?;
            }
        }
        Ok(())
    }

    /// The oracle answers every report whose truth is in (and that no person is looking at).
    fn answer_ready(&mut self) -> anyhow::Result<()> {
        let ready: Vec<Key> = self
            .waiting
            .iter()
            .filter(|(k, w)| w.report.is_some() && w.truth.is_some() && !self.held.contains(k))
            .map(|(k, _)| *k)
            .collect();
        for key in ready {
            let Some(Waiting {
                report: Some((r, arrived)),
                truth: Some(t),
                ..
            }) = self.waiting.remove(&key)
            else {
                continue;
            };
            let (answer, outcome) = match self.oracle.answer(&r, &t) {
                Ok(i) => {
                    self.publish(r.actor_id, &i);
                    self.s.answered += 1;
                    (Some(i), "answered")
                }
                Err(NoAnswer::Unavailable) => {
                    self.s.unavailable += 1;
                    (None, "unavailable")
                }
                Err(e) => {
                    tracing::warn!("commander: no answer to a report: {e}");
                    self.s.rejected += 1;
                    continue;
                }
            };
            self.log(r, answer, outcome, arrived.elapsed().as_secs_f64() * 1e3)?;
        }
        Ok(())
    }

    /// Gives up what waited too long for its other half, and the oldest beyond the bound.
    fn give_up_stale(&mut self) {
        let before = self.waiting.len();
        let window = self.window;
        self.waiting
            .retain(|_, w| w.since.is_none_or(|t| t.elapsed() < window));
        if self.waiting.len() > MAX_WAITING {
            let mut by_age: Vec<(Key, Instant)> = self
                .waiting
                .iter()
                .map(|(k, w)| (*k, w.since.unwrap_or_else(Instant::now)))
                .collect();
            by_age.sort_by_key(|(_, t)| *t);
            for (k, _) in by_age.iter().take(self.waiting.len() - MAX_WAITING) {
                self.waiting.remove(k);
            }
        }
        self.s.unmatched += (before - self.waiting.len()) as u64;
    }

    /// The commander's status, with its counts, on `status/commander/0`.
    fn status(&self, state: bus::RoleState) {
        let st = Status {
            schema_version: SCHEMA_VERSION,
            role: Role::Commander,
            id: 0,
            state,
            detail: serde_json::to_string(&self.s).unwrap_or_default(),
        };
        if let Err(e) = self
            .session
            .put(self.keys.status(Role::Commander, 0), bus::encode_json(&st))
            .wait()
        {
            tracing::warn!("publishing the commander's status: {e}");
        }
    }
}
