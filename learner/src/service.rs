//! The learner process: bus in, training, bus out.
//!
//! * Transition batches arrive in a Zenoh subscriber callback, are decoded and validated
//!   there, and go into a bounded queue (`queue_batches`). A full queue drops the batch;
//!   a message that fails to decode is rejected; gaps in an actor's sequence numbers are
//!   counted as lost. All three are counters in the metrics, never silent.
//! * The training loop holds `updates_per_step`: it takes a batch from the queue only
//!   when the updates owed for what it already inserted are done. It publishes its queue
//!   fill on `metrics/learner/0`; actors pause while it is above a quarter (the flow control
//!   that Reverb's rate limiter gets by blocking inserts).
//! * Weights go out every `publish_every` UAV updates, and a queryable on `weights/*`
//!   answers a late joiner with the latest ones at once.
//! * Metrics go to TensorBoard (`OUT/tb`) and the bus; checkpoints to
//!   `OUT/checkpoint.usgc`, every `checkpoint_every` updates and on exit.

use crate::checkpoint::{Checkpoint, Counters, FILE_NAME, TeamState};
use crate::maddpg::{Minibatch, TeamLearner, UpdateStats};
use crate::replay::Replay;
use crate::tensorboard::EventWriter;
use crate::validate::{Candidate, Validation, validate};
use crate::{LearnerConfig, UavAlgo, uav_spec, ugv_spec};
use anyhow::{Context, bail};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use usg_bus_schema::session::Shutdown;
use usg_bus_schema::{
    self as bus, Keys, Metrics, Role, SCHEMA_VERSION, Status, Team, TransitionBatch,
};
use usg_sim::Scenario;
use zenoh::Wait;

/// The columns of `OUT/episodes.csv` after `episode` (an empty cell: not reached).
pub const EPISODE_COLUMNS: &[&str] = &[
    "actor",
    "weights_version",
    "episode_reward",
    "member_reward",
    "ugv_reward",
    "win",
    "lock_events",
    "first_lock_s",
    "scripted_ugvs",
    "noise_std",
    "r_team_detect",
    "r_team_lock",
    "r_team_all_locked",
    "r_team_lock_event",
    "r_team_separation",
    "r_member_approach",
    "r_member_lock",
    "r_member_separation",
    "r_member_wall",
];

/// What the learner process is told to do.
#[derive(Debug, Clone)]
pub struct LearnerOptions {
    pub run: String,
    pub algo: UavAlgo,
    pub scenario: Scenario,
    pub seed: u64,
    pub out: PathBuf,
    /// Stop after this many episodes reported by the actors (None: until shut down).
    pub episodes: Option<u64>,
    pub config: LearnerConfig,
}

/// The columns of `OUT/validation.csv`, one line per evaluation during training.
pub const VALIDATION_COLUMNS: &[&str] = &[
    "uav_updates",
    "episodes",
    "win_scripted",
    "win_self",
    "team_reward_scripted",
    "q_pred",
    "q_mc",
    "q_bias",
    "best",
];

/// The file of the checkpoint with the best validation win rate against the scripted
/// evader.
pub const BEST_FILE: &str = "best.usgc";

/// What a finished run comes to.
#[derive(Debug, Clone)]
pub struct LearnerSummary {
    pub counters: Counters,
    pub resumed: bool,
    pub checkpoint: PathBuf,
    /// The last value of every training diagnostic written to TensorBoard (`uav/…`,
    /// `ugv/…`), and the last validation (`eval/…`).
    pub diagnostics: BTreeMap<String, f64>,
    /// The best validation so far (win rate against the scripted evader, and its updates),
    /// kept as `OUT/best.usgc`.
    pub best: Option<(f64, u64)>,
}

/// Counters the subscriber callbacks update.
#[derive(Default)]
struct BusCounters {
    dropped_batches: AtomicU64,
    dropped_steps: AtomicU64,
    rejected: AtomicU64,
    rejected_metrics: AtomicU64,
    lost_batches: AtomicU64,
    /// The last sequence number seen from each actor and team.
    last_seq: Mutex<HashMap<(u32, Team), u64>>,
}

/// Progress as the learner sees it, for a progress bar.
pub type Progress = Box<dyn Fn(&Counters) + Send>;

/// Runs the learner on `session` until `shutdown` is set or the episode budget is met.
pub fn run(
    session: &zenoh::Session,
    opts: LearnerOptions,
    shutdown: Shutdown,
    progress: Option<Progress>,
) -> anyhow::Result<LearnerSummary> {
    let cfg = opts.config.clone();
    cfg.validate().map_err(anyhow::Error::msg)?;
    let keys = Keys::new(&opts.run).map_err(anyhow::Error::msg)?;
    let device = burn::tensor::Device::flex();
    let sc = &opts.scenario;
    let uav_spec = uav_spec(opts.algo, sc);
    let ugv_spec = ugv_spec(sc);
    let mut uav = TeamLearner::new(uav_spec.clone(), cfg.uav, opts.seed, &device);
    let mut ugv = TeamLearner::new(ugv_spec.clone(), cfg.ugv, opts.seed ^ 0x51ed, &device);
    let ckpt_path = opts.out.join(FILE_NAME);
    let mut counters = Counters::default();
    let mut resumed = false;
    if ckpt_path.exists() {
        let c = Checkpoint::load(&ckpt_path).map_err(anyhow::Error::msg)?;
        if c.algo != opts.algo.name() || c.uav.spec != uav_spec || c.ugv.spec != ugv_spec {
            bail!(
                "{} was written by a `{}` learner on scenario `{}`; this one is `{}` on `{}`: use another --out",
                ckpt_path.display(),
                c.algo,
                c.scenario,
                opts.algo,
                sc.name
            );
        }
        uav.load_state(&c.uav.tensors, &c.uav.opt_steps)
            .context("restoring the UAV learner")?;
        ugv.load_state(&c.ugv.tensors, &c.ugv.opt_steps)
            .context("restoring the UGV learner")?;
        counters = c.counters;
        uav.updates = counters.uav_updates;
        ugv.updates = counters.ugv_updates;
        resumed = true;
        tracing::info!(
            "resumed from {} at {} updates, weights version {}, {} episodes",
            ckpt_path.display(),
            counters.uav_updates,
            counters.version,
            counters.episodes
        );
    }
    let mut uav_pool = Replay::new(
        cfg.replay_capacity,
        uav_spec.n,
        uav_spec.obs_dim,
        uav_spec.act_dim,
        opts.seed ^ counters.uav_updates,
    );
    let mut ugv_pool = Replay::new(
        cfg.replay_capacity,
        ugv_spec.n,
        ugv_spec.obs_dim,
        ugv_spec.act_dim,
        opts.seed ^ 0xa5 ^ counters.ugv_updates,
    );
    let mut tb =
        EventWriter::create(&opts.out.join("tb")).context("creating the TensorBoard log")?;
    // One line per episode the actors report, for `usg curves` (appended on resume).
    let csv_path = opts.out.join("episodes.csv");
    let fresh_csv = !csv_path.exists();
    let mut csv = std::io::BufWriter::new(
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&csv_path)
            .with_context(|| format!("opening {}", csv_path.display()))?,
    );
    if fresh_csv {
        writeln!(csv, "episode,{}", EPISODE_COLUMNS.join(","))?;
    }

    // Bus in: transitions.
    let bus_counters = Arc::new(BusCounters::default());
    let (tx, rx) = std::sync::mpsc::sync_channel::<TransitionBatch>(cfg.queue_batches);
    let queued = Arc::new(AtomicU64::new(0));
    let mut subs = Vec::new();
    for team in [Team::Uav, Team::Ugv] {
        let (tx, bc, queued) = (tx.clone(), bus_counters.clone(), queued.clone());
        let sub = session
            .declare_subscriber(keys.transitions(team))
            .callback(move |sample| {
                on_transitions(team, &sample.payload().to_bytes(), &tx, &bc, &queued)
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to transitions: {e}"))?;
        subs.push(sub);
    }
    drop(tx);
    // Bus in: per-episode metrics of the actors.
    let episodes: Arc<Mutex<Vec<Metrics>>> = Arc::default();
    let metrics_sub = {
        let (episodes, bc) = (episodes.clone(), bus_counters.clone());
        session
            .declare_subscriber(keys.role_metrics(Role::Actor))
            .callback(move |sample| {
                match bus::decode_json::<Metrics>(&sample.payload().to_bytes()) {
                    Ok(m) if m.values.contains_key("episode_reward") => {
                        let mut q = episodes.lock().unwrap_or_else(|p| p.into_inner());
                        if q.len() < 65_536 {
                            q.push(m);
                        } else {
                            bc.rejected_metrics.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    Ok(_) => {}
                    Err(e) => {
                        bc.rejected_metrics.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!("dropped an actor metrics message: {e}");
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to actor metrics: {e}"))?
    };

    // Bus out: weights (published and answered to queries), metrics, status.
    let latest: Arc<Mutex<HashMap<String, Vec<u8>>>> = Arc::default();
    let queryable = {
        let latest = latest.clone();
        session
            .declare_queryable(keys.all_weights())
            .callback(move |query| {
                let held = latest.lock().unwrap_or_else(|p| p.into_inner()).clone();
                for (key, bytes) in held {
                    let Ok(ke) = zenoh::key_expr::KeyExpr::try_from(key.clone()) else {
                        continue;
                    };
                    if query.key_expr().intersects(&ke)
                        && let Err(e) = query.reply(ke, bytes).wait()
                    {
                        tracing::warn!("answering a weights query: {e}");
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("declaring the weights queryable: {e}"))?
    };
    let publish = |key: String, bytes: Vec<u8>| {
        if let Err(e) = session
            .put(&key, bytes)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
        {
            tracing::warn!("publishing on {key}: {e}");
        }
    };
    let publish_weights = |uav: &TeamLearner, ugv: &TeamLearner, version: u64| {
        for (team, l) in [(Team::Uav, uav), (Team::Ugv, ugv)] {
            let bytes = bus::encode_bulk(&bus::Bulk::Weights(l.weights(team, version)));
            let key = keys.weights(team);
            latest
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .insert(key.clone(), bytes.clone());
            publish(key, bytes);
        }
    };
    let status = |state: &str, detail: String| {
        let s = Status {
            schema_version: SCHEMA_VERSION,
            role: Role::Learner,
            id: 0,
            state: state.into(),
            detail,
        };
        publish(keys.status(Role::Learner, 0), bus::encode_json(&s));
    };

    if !resumed {
        counters.version = 1;
    }
    publish_weights(&uav, &ugv, counters.version);
    status(
        "running",
        format!(
            "{} vs {} on `{}`, weights v{}",
            opts.algo, ugv_spec.algo, sc.name, counters.version
        ),
    );

    let mut mb = Minibatch::default();
    let mut mb_ugv = Minibatch::default();
    let mut last_bus_metrics = Instant::now() - Duration::from_secs(1);
    let mut last_tb_bus = last_bus_metrics;
    let mut published_fill = 0.0f64;
    let mut stats_acc = [Acc::default(), Acc::default()];
    let mut diagnostics = BTreeMap::new();
    let mut evals = Evals::open(&opts.out)?;
    let started = Instant::now();
    let steps_at_start = counters.uav_steps;
    let owed = |steps: u64, updates: u64, pool: &Replay| -> bool {
        pool.len() >= cfg.warmup_steps && ((steps as f64 * cfg.updates_per_step) as u64) > updates
    };
    let goal = opts.episodes;
    loop {
        if shutdown.is_set() {
            break;
        }
        if let Some(n) = goal
            && counters.episodes >= n
        {
            break;
        }
        let uav_owed = owed(counters.uav_steps, counters.uav_updates, &uav_pool);
        let ugv_owed = owed(counters.ugv_steps, counters.ugv_updates, &ugv_pool);
        // The two teams' updates are independent: when both are owed they run on two
        // threads (each is deterministic, so the result is the sequential one).
        if uav_owed {
            uav_pool.sample(cfg.batch, &mut mb);
        }
        if ugv_owed {
            ugv_pool.sample(cfg.batch, &mut mb_ugv);
        }
        let (uav_stats, ugv_stats) = match (uav_owed, ugv_owed) {
            (true, true) => {
                let (a, b) = rayon::join(|| uav.update(&mb), || ugv.update(&mb_ugv));
                (Some(a), Some(b))
            }
            (true, false) => (Some(uav.update(&mb)), None),
            (false, true) => (None, Some(ugv.update(&mb_ugv))),
            (false, false) => (None, None),
        };
        if let Some(s) = ugv_stats {
            stats_acc[1].add(&s, ugv_pool.last_sample_age(), false);
            counters.ugv_updates += 1;
        }
        if let Some(s) = uav_stats {
            stats_acc[0].add(&s, uav_pool.last_sample_age(), uav_spec.pd_critic);
            counters.uav_updates += 1;
            let u = counters.uav_updates;
            if u % cfg.publish_every == 0 {
                counters.version += 1;
                publish_weights(&uav, &ugv, counters.version);
            }
            if u % cfg.metrics_every == 0 {
                for (k, name) in [(0, "uav"), (1, "ugv")] {
                    for (key, v) in stats_acc[k].take() {
                        let tag = format!("{name}/{key}");
                        tb.scalar(&tag, u, v as f32)?;
                        diagnostics.insert(tag, v);
                    }
                }
                let secs = started.elapsed().as_secs_f64().max(1e-9);
                tb.scalar(
                    "throughput/env_steps_per_s",
                    u,
                    ((counters.uav_steps - steps_at_start) as f64 / secs) as f32,
                )?;
                tb.flush()?;
            }
            if cfg.snapshot_every > 0 && u % cfg.snapshot_every == 0 {
                sync_bus_counters(&mut counters, &bus_counters);
                let snap = opts.out.join("snapshots").join(format!("ckpt-{u:08}.usgc"));
                save(&snap, &opts, &counters, &uav, &ugv)?;
            }
            if u % cfg.checkpoint_every == 0 {
                csv.flush()?;
                sync_bus_counters(&mut counters, &bus_counters);
                save(&ckpt_path, &opts, &counters, &uav, &ugv)?;
            }
            if cfg.eval_every > 0 && u % cfg.eval_every == 0 {
                sync_bus_counters(&mut counters, &bus_counters);
                let job = EvalJob::start(&opts, &counters, &uav, &ugv)?;
                if let Some(v) = evals.replace(job) {
                    evals.record(v, &mut tb, &mut diagnostics)?;
                }
            }
        }
        if let Some(v) = evals.poll() {
            evals.record(v, &mut tb, &mut diagnostics)?;
        }
        if !uav_owed && !ugv_owed {
            // Nothing owed: take the next batch (waiting a little if there is none).
            match rx.recv_timeout(Duration::from_millis(20)) {
                Ok(b) => {
                    queued.fetch_sub(1, Ordering::Relaxed);
                    insert(&b, &mut counters, &mut uav_pool, &mut ugv_pool);
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
            }
        }
        // Episodes the actors finished.
        let done: Vec<Metrics> =
            std::mem::take(&mut *episodes.lock().unwrap_or_else(|p| p.into_inner()));
        for m in done {
            counters.episodes += 1;
            for (k, v) in &m.values {
                tb.scalar(&format!("episode/{k}"), counters.episodes, *v as f32)?;
            }
            let mut line = counters.episodes.to_string();
            for c in EPISODE_COLUMNS {
                line.push(',');
                if *c == "actor" {
                    line.push_str(&m.id.to_string());
                } else if let Some(v) = m.values.get(*c) {
                    line.push_str(&v.to_string());
                }
            }
            writeln!(csv, "{line}")?;
        }
        // Metrics on the bus every 100 ms, every 5 ms while the queue is filling (the
        // actors' flow control reads `queue_fill` from them).
        let fill = queued.load(Ordering::Relaxed) as f64 / cfg.queue_batches as f64;
        // Fast while either the queue or the fill last published is high, so that actors
        // paused on an old high value hear promptly that it has drained.
        let every = if fill > 0.2 || published_fill > 0.2 {
            5
        } else {
            100
        };
        if last_bus_metrics.elapsed() >= Duration::from_millis(every) {
            last_bus_metrics = Instant::now();
            sync_bus_counters(&mut counters, &bus_counters);
            let m = learner_metrics(&counters, fill, started, steps_at_start);
            publish(keys.metrics(Role::Learner, 0), bus::encode_json(&m));
            published_fill = fill;
            // The bus counters go to TensorBoard once a second.
            if last_tb_bus.elapsed() >= Duration::from_secs(1) {
                last_tb_bus = Instant::now();
                for (k, v) in &m.values {
                    if let Some(name) = k.strip_prefix("bus_") {
                        tb.scalar(&format!("bus/{name}"), counters.uav_updates, *v as f32)?;
                    }
                }
            }
            if let Some(p) = &progress {
                p(&counters);
            }
        }
    }

    // Final checkpoint, a last validation, and a last word on the bus.
    csv.flush()?;
    sync_bus_counters(&mut counters, &bus_counters);
    save(&ckpt_path, &opts, &counters, &uav, &ugv)?;
    if let Some(v) = evals.finish() {
        evals.record(v, &mut tb, &mut diagnostics)?;
    }
    if cfg.eval_every > 0
        && counters.uav_updates > 0
        && evals.last_updates != Some(counters.uav_updates)
    {
        let job = EvalJob::start(&opts, &counters, &uav, &ugv)?;
        evals.replace(job);
        if let Some(v) = evals.finish() {
            evals.record(v, &mut tb, &mut diagnostics)?;
        }
    }
    tb.flush()?;
    let m = learner_metrics(&counters, 0.0, started, steps_at_start);
    publish(keys.metrics(Role::Learner, 0), bus::encode_json(&m));
    status(
        "stopped",
        format!(
            "{} updates, {} episodes, checkpoint {}",
            counters.uav_updates,
            counters.episodes,
            ckpt_path.display()
        ),
    );
    if let Some(p) = &progress {
        p(&counters);
    }
    drop((subs, metrics_sub, queryable));
    Ok(LearnerSummary {
        counters,
        resumed,
        checkpoint: ckpt_path,
        diagnostics,
        best: evals.best,
    })
}

fn on_transitions(
    team: Team,
    bytes: &[u8],
    tx: &SyncSender<TransitionBatch>,
    bc: &BusCounters,
    queued: &AtomicU64,
) {
    match bus::decode_transitions(bytes) {
        Ok(b) if b.team == team => {
            let steps = b.steps as u64;
            {
                let mut seen = bc.last_seq.lock().unwrap_or_else(|p| p.into_inner());
                let key = (b.actor_id, b.team);
                if let Some(&prev) = seen.get(&key)
                    && b.seq > prev + 1
                {
                    bc.lost_batches
                        .fetch_add(b.seq - prev - 1, Ordering::Relaxed);
                }
                let last = seen.entry(key).or_insert(b.seq);
                *last = (*last).max(b.seq);
            }
            queued.fetch_add(1, Ordering::Relaxed);
            match tx.try_send(b) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                    queued.fetch_sub(1, Ordering::Relaxed);
                    bc.dropped_batches.fetch_add(1, Ordering::Relaxed);
                    bc.dropped_steps.fetch_add(steps, Ordering::Relaxed);
                }
            }
        }
        Ok(b) => {
            bc.rejected.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(
                "rejected a {} batch on the {} transitions key",
                b.team.as_str(),
                team.as_str()
            );
        }
        Err(e) => {
            bc.rejected.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(
                "rejected a message on the {} transitions key: {e}",
                team.as_str()
            );
        }
    }
}

fn insert(b: &TransitionBatch, c: &mut Counters, uav_pool: &mut Replay, ugv_pool: &mut Replay) {
    let pool = match b.team {
        Team::Uav => uav_pool,
        Team::Ugv => ugv_pool,
    };
    match pool.insert_decoded(b) {
        Ok(n) => {
            c.batches += 1;
            match b.team {
                Team::Uav => c.uav_steps += n as u64,
                Team::Ugv => c.ugv_steps += n as u64,
            }
        }
        Err(e) => {
            c.rejected += 1;
            tracing::warn!("rejected a batch from actor {}: {e}", b.actor_id);
        }
    }
}

fn sync_bus_counters(c: &mut Counters, bc: &BusCounters) {
    // The bus counters count from this process's start; add what they gained since the
    // last sync.
    let take = |a: &AtomicU64| a.swap(0, Ordering::Relaxed);
    c.dropped_batches += take(&bc.dropped_batches);
    c.dropped_steps += take(&bc.dropped_steps);
    c.rejected += take(&bc.rejected);
    c.rejected_metrics += take(&bc.rejected_metrics);
    c.lost_batches += take(&bc.lost_batches);
}

fn learner_metrics(c: &Counters, fill: f64, started: Instant, steps0: u64) -> Metrics {
    let secs = started.elapsed().as_secs_f64().max(1e-9);
    let mut v = BTreeMap::new();
    for (k, x) in [
        ("uav_updates", c.uav_updates as f64),
        ("ugv_updates", c.ugv_updates as f64),
        ("weights_version", c.version as f64),
        ("uav_steps", c.uav_steps as f64),
        ("ugv_steps", c.ugv_steps as f64),
        ("episodes", c.episodes as f64),
        ("queue_fill", fill),
        ("env_steps_per_s", (c.uav_steps - steps0) as f64 / secs),
        ("bus_batches", c.batches as f64),
        ("bus_dropped_batches", c.dropped_batches as f64),
        ("bus_dropped_steps", c.dropped_steps as f64),
        ("bus_rejected", c.rejected as f64),
        ("bus_lost_batches", c.lost_batches as f64),
        ("bus_rejected_metrics", c.rejected_metrics as f64),
    ] {
        v.insert(k.to_string(), x);
    }
    Metrics {
        schema_version: SCHEMA_VERSION,
        role: Role::Learner,
        id: 0,
        step: c.uav_updates,
        values: v,
    }
}

fn save(
    path: &std::path::Path,
    opts: &LearnerOptions,
    counters: &Counters,
    uav: &TeamLearner,
    ugv: &TeamLearner,
) -> anyhow::Result<()> {
    checkpoint(opts, counters, uav, ugv)
        .save(path)
        .map_err(anyhow::Error::msg)
}

fn checkpoint(
    opts: &LearnerOptions,
    counters: &Counters,
    uav: &TeamLearner,
    ugv: &TeamLearner,
) -> Checkpoint {
    let team = |l: &TeamLearner| {
        let (tensors, opt_steps) = l.state();
        TeamState {
            spec: l.spec.clone(),
            tensors,
            opt_steps,
        }
    };
    Checkpoint {
        algo: opts.algo.name().into(),
        scenario: opts.scenario.name.clone(),
        seed: opts.seed,
        counters: counters.clone(),
        uav: team(uav),
        ugv: team(ugv),
    }
}

/// Running means of the update diagnostics between metric writes, by TensorBoard name.
#[derive(Default)]
struct Acc {
    sums: BTreeMap<&'static str, (f64, u32)>,
}

impl Acc {
    fn add(&mut self, s: &UpdateStats, sample_age: f64, pd: bool) {
        let mut put = |k: &'static str, v: f32| {
            let e = self.sums.entry(k).or_insert((0.0, 0));
            e.0 += v as f64;
            e.1 += 1;
        };
        put("critic_loss", s.critic_loss);
        put("q_mean", s.q_mean);
        put("critic_grad_norm", s.critic_grad_norm);
        put("sample_age_steps", sample_age as f32);
        if pd {
            put("pd_critic_loss", s.pd_loss);
            put("pd_grad_norm", s.pd_grad_norm);
        }
        if s.actor_stepped > 0.0 {
            put("actor_q", s.actor_q);
            put("actor_grad_norm", s.actor_grad_norm);
            put("saturated_fraction", s.saturated);
        }
    }

    /// The means since the last call, and a fresh start.
    fn take(&mut self) -> Vec<(&'static str, f64)> {
        std::mem::take(&mut self.sums)
            .into_iter()
            .map(|(k, (sum, n))| (k, sum / n.max(1) as f64))
            .collect()
    }
}

/// One evaluation on its own thread, and the checkpoint it would become as `best.usgc`.
struct EvalJob {
    handle: std::thread::JoinHandle<Validation>,
    checkpoint: Box<Checkpoint>,
}

impl EvalJob {
    fn start(
        opts: &LearnerOptions,
        counters: &Counters,
        uav: &TeamLearner,
        ugv: &TeamLearner,
    ) -> anyhow::Result<EvalJob> {
        let policy = |l: &TeamLearner, team: Team| {
            let s = &l.spec;
            usg_policy::TeamPolicy::from_weights(
                &l.weights(team, counters.version),
                (s.n, s.obs_dim, s.act_dim),
            )
            .map(Arc::new)
            .map_err(|e| anyhow::anyhow!("building the {} policy to validate: {e}", team.as_str()))
        };
        let critic =
            usg_policy::InferenceMlp::from_bus(&uav.critic_config(), &uav.critic_tensors(), "pb")
                .map_err(|e| anyhow::anyhow!("copying the critic to validate: {e}"))?;
        let cand = Candidate {
            updates: counters.uav_updates,
            uav: policy(uav, Team::Uav)?,
            ugv: policy(ugv, Team::Ugv)?,
            critic,
            spec: uav.spec.clone(),
            gamma: uav.hyper.gamma,
        };
        let (sc, n, seed) = (
            opts.scenario.clone(),
            opts.config.eval_episodes,
            opts.config.eval_seed,
        );
        let handle = std::thread::Builder::new()
            .name("usg-validate".into())
            .spawn(move || validate(&sc, &cand, n, seed))
            .context("starting the validation thread")?;
        Ok(EvalJob {
            handle,
            checkpoint: Box::new(checkpoint(opts, counters, uav, ugv)),
        })
    }
}

/// A finished evaluation and the checkpoint of the weights it played.
type Finished = (Validation, Box<Checkpoint>);

/// The evaluations of a run: the one in flight, `validation.csv`, and the best so far.
struct Evals {
    job: Option<EvalJob>,
    csv: std::io::BufWriter<std::fs::File>,
    best_path: PathBuf,
    best: Option<(f64, u64)>,
    last_updates: Option<u64>,
}

impl Evals {
    fn open(out: &std::path::Path) -> anyhow::Result<Evals> {
        let path = out.join("validation.csv");
        // On resume, the best so far is the best line of the existing file.
        let mut best: Option<(f64, u64)> = None;
        if let Ok(text) = std::fs::read_to_string(&path) {
            for line in text.lines().skip(1) {
                let cells: Vec<&str> = line.split(',').collect();
                if let (Some(Ok(u)), Some(Ok(w))) = (
                    cells.first().map(|c| c.parse::<u64>()),
                    cells.get(2).map(|c| c.parse::<f64>()),
                ) && best.is_none_or(|(b, _)| w > b)
                {
                    best = Some((w, u));
                }
            }
        }
        let fresh = !path.exists();
        let mut csv = std::io::BufWriter::new(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .with_context(|| format!("opening {}", path.display()))?,
        );
        if fresh {
            writeln!(csv, "{}", VALIDATION_COLUMNS.join(","))?;
            csv.flush()?;
        }
        Ok(Evals {
            job: None,
            csv,
            best_path: out.join(BEST_FILE),
            best,
            last_updates: None,
        })
    }

    /// Starts `job`, first waiting for the one in flight; returns that one's result.
    fn replace(&mut self, job: EvalJob) -> Option<Finished> {
        let prev = self.finish();
        self.job = Some(job);
        prev
    }

    /// The result of the job in flight if it has finished.
    fn poll(&mut self) -> Option<Finished> {
        if self.job.as_ref().is_some_and(|j| j.handle.is_finished()) {
            self.finish()
        } else {
            None
        }
    }

    /// Waits for the job in flight, if any.
    fn finish(&mut self) -> Option<Finished> {
        let job = self.job.take()?;
        match job.handle.join() {
            Ok(v) => Some((v, job.checkpoint)),
            Err(_) => {
                tracing::warn!("the validation thread panicked; skipping that evaluation");
                None
            }
        }
    }

    /// Writes a finished evaluation to TensorBoard and `validation.csv`, and its checkpoint
    /// to `best.usgc` if it is the best so far.
    fn record(
        &mut self,
        (v, ckpt): Finished,
        tb: &mut EventWriter,
        diag: &mut BTreeMap<String, f64>,
    ) -> anyhow::Result<()> {
        let is_best = self.best.is_none_or(|(b, _)| v.win_scripted > b);
        if is_best {
            ckpt.save(&self.best_path).map_err(anyhow::Error::msg)?;
            self.best = Some((v.win_scripted, v.updates));
        }
        self.last_updates = Some(v.updates);
        let u = v.updates;
        for (k, x) in [
            ("win_rate_scripted", v.win_scripted),
            ("win_rate_self", v.win_self),
            ("team_reward_scripted", v.team_reward_scripted),
            ("q_pred", v.q_pred),
            ("q_mc", v.q_mc),
            ("q_bias", v.q_bias),
        ] {
            let tag = format!("eval/{k}");
            tb.scalar(&tag, u, x as f32)?;
            diag.insert(tag, x);
        }
        writeln!(
            self.csv,
            "{},{},{},{},{},{},{},{},{}",
            u,
            v.episodes,
            v.win_scripted,
            v.win_self,
            v.team_reward_scripted,
            v.q_pred,
            v.q_mc,
            v.q_bias,
            u8::from(is_best)
        )?;
        self.csv.flush()?;
        tb.flush()?;
        tracing::info!(
            "validation at {u} updates: {:.1}% against the scripted evader, {:.1}% against the current UGVs, Q bias {:.2}",
            100.0 * v.win_scripted,
            100.0 * v.win_self,
            v.q_bias
        );
        Ok(())
    }
}
