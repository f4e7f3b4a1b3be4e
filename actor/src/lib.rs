//! Rollout actor: steps several simulator copies with the latest policy weights of both
//! teams plus Gaussian exploration noise (decaying with the episodes the learner has
//! counted over every actor, so the schedule does not depend on how many actors and copies
//! there are), publishes transition batches and per-episode metrics. Each copy draws its
//! UGVs per episode from the opponent mix ([`opponents`]): the scripted evader, a frozen
//! snapshot from the learner's pool, or the current learning UGVs.
//!
//! The parts, each testable without a bus: [`weights::WeightsClient`] (the newest
//! policies), [`adder::Adder`] (transitions into numbered batches), [`opponents`] (the draw
//! and the snapshot cache), [`rollout::Rollout`] (the simulator copies: the draw of whom
//! each plays, acting with noise on the teams that learn, the hand-over to the adder),
//! [`episode_metrics`] (what an episode reports). [`run`] wires them to Zenoh:
//!
//! * On joining it asks the learner's queryable for the current weights, so a late joiner
//!   starts at once instead of waiting for the next publication; afterwards it follows
//!   every new version from the weights subscriber.
//! * It reads its credit and the episode count from `flow` ([`bus::Flow`]): it pauses
//!   while its batches in flight fill its window, while the learner has been silent for
//!   [`LEARNER_SILENCE`], or while no learner is alive (flow control, so that many actors
//!   do not flood one learner, nor a stalled or dead one), and sets its noise from the
//!   count. A learner that is gone is waited for; a new incarnation of it is followed.
//! * It stops when its shutdown is set, when it has run `max_episodes`, or when the
//!   learner's status says `stopped`.

pub mod adder;
pub mod interaction;
pub mod opponents;
pub mod rollout;
pub mod weights;

use adder::Adder;
use anyhow::Context;
use interaction::{InteractionCounts, InteractionOptions, Outgoing};
use opponents::{Draw, OpponentMix, SnapshotCache};
use rollout::Rollout;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use usg_bus_schema::session::Shutdown;
use usg_bus_schema::{
    self as bus, Flow, Keys, Metrics, Role, RoleState, SCHEMA_VERSION, Status, Team,
};
use usg_policy::TeamPolicy;
use usg_sim::{Scenario, UAV_ACT_DIM, UGV_ACT_DIM, World};
use weights::WeightsClient;
use zenoh::Wait;

/// Exploration noise: `σ_e = max(min_std, std · decay^e)` where e is the number of
/// episodes the learner has counted, over all actors, when an episode starts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Noise {
    /// Initial standard deviation, in action units ([-1, 1]). Default 0.3.
    pub std: f64,
    /// Factor per episode of the whole run. Default 0.9987 (σ halves in about 530
    /// episodes and reaches the floor after about 1,370).
    pub decay: f64,
    /// Floor. Default 0.05.
    pub min_std: f64,
    /// The UAVs' noise as a fraction of the UGVs' σ_e. Default 1; 0 plays the UAVs without
    /// noise, as fixed UAVs that the UGVs learn to exploit (`usg exploit`).
    pub uav_scale: f64,
}

impl Default for Noise {
    fn default() -> Self {
        Noise {
            std: 0.3,
            decay: 0.9987,
            min_std: 0.05,
            uav_scale: 1.0,
        }
    }
}

impl Noise {
    pub fn at(&self, episode: u64) -> f64 {
        (self.std * self.decay.powf(episode as f64)).max(self.min_std)
    }
}

#[derive(Debug, Clone)]
pub struct ActorOptions {
    pub run: String,
    pub id: u32,
    pub scenario: Scenario,
    /// Seeds of this actor's episodes start at `seed_base(seed, id)`, far from the
    /// evaluation seeds (0, 1, 2, …).
    pub seed: u64,
    /// Simulator copies stepped together. Default 4.
    pub envs: usize,
    /// Steps per world in one published batch. Default 50 (a batch of `envs × 50`).
    pub flush_steps: usize,
    pub noise: Noise,
    /// Who the UAVs play in each copy and episode (see [`opponents`]). Default: the
    /// current UGVs always. Only the current UGVs' transitions are published for the
    /// UGVs; the UAVs' are published whoever they played.
    pub opponents: OpponentMix,
    /// Pool snapshots held in memory at once. Default 8.
    pub snapshot_cache: usize,
    /// Stop after this many episodes (None: until stopped).
    pub max_episodes: Option<u64>,
    /// How long to wait for the first weights before giving up.
    pub join_timeout: Duration,
    /// When the copies ask a commander, and whether they send it ground truth. Default:
    /// never (no commander).
    pub interaction: InteractionOptions,
    /// Where `interaction` asks never because nothing was said: take the rule from the
    /// run joined. A learner training an algorithm with CI ([`bus::CI_ALGOS`]) makes the
    /// copies ask as its μ_CI says (every 1 s) and send the ground truth an oracle
    /// commander answers from. Default false (`usg actor` sets it unless told `--no-ask`
    /// or given an asking rule).
    pub interaction_from_run: bool,
    /// Simulated seconds per wall-clock second, for a person at the console to keep up
    /// (None: as fast as the machine and the learner allow).
    pub pace: Option<f64>,
    /// Lockstep ([`bus::Lockstep`]): act round r (batch r) with exactly the weights
    /// version the schedule names, send the UGV batch of every round (even empty), and
    /// set the noise from this actor's own episode count times the actors, so that what
    /// it sends does not depend on timing. None: act with the newest weights.
    pub lockstep: Option<bus::Lockstep>,
    /// Episodes the run had played before this start (a resumed run's checkpoint): this
    /// actor's episode seeds go on from `seed_base + resumed_episodes` and, in lockstep,
    /// its noise schedule from `resumed_episodes`, instead of replaying the first
    /// episodes' seeds at the first episodes' noise. Default 0.
    pub resumed_episodes: u64,
}

impl ActorOptions {
    pub fn new(run: &str, id: u32, scenario: Scenario, seed: u64) -> ActorOptions {
        ActorOptions {
            run: run.into(),
            id,
            scenario,
            seed,
            envs: 4,
            flush_steps: 50,
            noise: Noise::default(),
            opponents: OpponentMix::default(),
            snapshot_cache: 8,
            max_episodes: None,
            join_timeout: Duration::from_secs(120),
            interaction: InteractionOptions::default(),
            interaction_from_run: false,
            pace: None,
            lockstep: None,
            resumed_episodes: 0,
        }
    }
}

/// The first training seed of actor `id`.
pub fn seed_base(seed: u64, id: u32) -> u64 {
    1_000_000_000 + seed * 100_000_000 + id as u64 * 1_000_000
}

/// What an actor did, printed as JSON when it exits.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorSummary {
    pub id: u32,
    pub episodes: u64,
    pub env_steps: u64,
    pub sent_batches: u64,
    /// Steps sent per team (UAV, UGV).
    pub sent_uav_steps: u64,
    pub sent_ugv_steps: u64,
    /// Weights versions acted with: the first and the last.
    pub first_version: u64,
    pub last_version: u64,
    /// Distinct versions seen.
    pub versions_seen: u64,
    /// Weights messages that failed to decode or did not fit.
    pub rejected_weights: u64,
    /// Seconds spent paused by flow control.
    pub paused_s: f64,
    /// Episodes per opponent drawn: scripted, past UGVs, current, past UAVs.
    pub opponent_draws: [u64; 4],
    /// Pool snapshots fetched from the learner, and fetches that failed.
    pub snapshots_fetched: u64,
    pub snapshot_failures: u64,
    /// The exchanges with the commander.
    pub interaction: InteractionCounts,
    /// Answers off the bus that failed to decode.
    pub rejected_intentions: u64,
    /// Times the actor lost its learner and waited for one ([`LEARNER_LOST`]).
    pub learner_losses: u64,
    /// Learner incarnations whose weights it acted with (1 unless a learner was replaced).
    pub incarnations_seen: u64,
    /// The incarnations of the first and the last weights it acted with (0 before any):
    /// what joins the summaries of two sessions.
    #[serde(skip)]
    pub first_incarnation: u64,
    #[serde(skip)]
    pub last_incarnation: u64,
    /// Times it left its bus session for a fresh one ([`Suspended`], [`RouterLost`]); the
    /// figures above cover every session.
    #[serde(default)]
    pub rejoins: u64,
}

impl ActorSummary {
    /// `self` followed by `later`, a later session of the same actor: counts add up, the
    /// first version is the earlier one's and the last the later one's, and a learner
    /// incarnation that both sessions acted with counts once.
    pub fn then(&mut self, later: &ActorSummary) {
        let same_learner =
            self.last_incarnation != 0 && self.last_incarnation == later.first_incarnation;
        self.episodes += later.episodes;
        self.env_steps += later.env_steps;
        self.sent_batches += later.sent_batches;
        self.sent_uav_steps += later.sent_uav_steps;
        self.sent_ugv_steps += later.sent_ugv_steps;
        if self.versions_seen == 0 {
            self.first_version = later.first_version;
            self.first_incarnation = later.first_incarnation;
        }
        if later.versions_seen > 0 {
            self.last_version = later.last_version;
            self.last_incarnation = later.last_incarnation;
        }
        self.versions_seen += later.versions_seen;
        self.rejected_weights += later.rejected_weights;
        self.paused_s += later.paused_s;
        for (a, b) in self.opponent_draws.iter_mut().zip(later.opponent_draws) {
            *a += b;
        }
        self.snapshots_fetched += later.snapshots_fetched;
        self.snapshot_failures += later.snapshot_failures;
        self.interaction.add(&later.interaction);
        self.rejected_intentions += later.rejected_intentions;
        self.learner_losses += later.learner_losses;
        self.incarnations_seen += later.incarnations_seen.saturating_sub(same_learner as u64);
        self.rejoins += later.rejoins;
    }
}

/// An actor's session ended to be replaced by a fresh one ([`Suspended`], [`RouterLost`]),
/// with what the actor did on it: the context of the error [`run`] returns.
#[derive(Debug, Clone)]
pub struct Interrupted(pub ActorSummary);

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "after {} episodes on this session", self.0.episodes)
    }
}

/// Whether `e`, an error of [`run`], asks for a fresh session ([`Suspended`],
/// [`RouterLost`]) rather than ending the actor.
pub fn asks_for_a_fresh_session(e: &anyhow::Error) -> bool {
    e.downcast_ref::<Suspended>().is_some() || e.downcast_ref::<RouterLost>().is_some()
}

/// `e` with the summary so far where it asks for a fresh session; other errors as they are.
fn interrupted(e: anyhow::Error, summary: &ActorSummary) -> anyhow::Error {
    if asks_for_a_fresh_session(&e) {
        e.context(Interrupted(summary.clone()))
    } else {
        e
    }
}

/// An actor pauses when it has not heard the learner's flow control for this long: a learner
/// that stalls (a long checkpoint, a busy machine) then stalls its actors instead of
/// overflowing its queue. The learner publishes it every 100 ms at the slowest.
pub const LEARNER_SILENCE: Duration = Duration::from_millis(400);

/// A gap this long between two turns of the actor's loop means the process was suspended
/// (SIGSTOP, a frozen machine) for about as long as Zenoh's lease (10 s): its peers may
/// have closed their sessions with it while it kept its own, and such a half-closed session
/// was seen to deliver messages on the wrong keys afterwards. [`run`] then returns
/// [`Suspended`], and `usg actor` rejoins on a fresh session.
pub const SUSPENDED: Duration = Duration::from_secs(5);

/// The actor's loop stood still for this long: see [`SUSPENDED`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Suspended(pub Duration);

impl std::fmt::Display for Suspended {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "the actor stood still for {:.1} s (suspended?): its bus session may be half closed",
            self.0.as_secs_f64()
        )
    }
}

impl std::error::Error for Suspended {}

/// The actor's session lost every router it had while the learner was gone: the link was
/// cut (a network partition, a router that died). Zenoh's client would reconnect the same
/// session when the link returns, and a router that still held the old session with it was
/// seen to misroute messages and then abort on the closed bus. [`run`] returns this at
/// once, before the link can return, and `usg actor` rejoins on a fresh session, which
/// waits for a router as a start does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RouterLost(pub Duration);

impl std::fmt::Display for RouterLost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "the bus session lost its router {:.1} s after the learner went silent",
            self.0.as_secs_f64()
        )
    }
}

impl std::error::Error for RouterLost {}

/// How often an actor that waits for a lost learner asks its session whether it still has
/// a router.
const ROUTER_POLL: Duration = Duration::from_millis(50);

/// Whether `session` is connected to at least one router now.
fn has_router(session: &zenoh::Session) -> bool {
    session.info().routers_zid().wait().next().is_some()
}

/// When the actor's loop last turned, to tell a suspension from a wait.
struct Turning(Instant);

impl Turning {
    fn turn(&mut self) -> Result<(), Suspended> {
        let gap = self.0.elapsed();
        self.0 = Instant::now();
        if gap >= SUSPENDED {
            Err(Suspended(gap))
        } else {
            Ok(())
        }
    }
}

/// An actor whose credit has not moved for this long, with the learner alive, heard and
/// its queue under a quarter full, takes its batches in flight as lost (dropped on the way,
/// or settled by a learner that could not name it) and sends again.
pub const CREDIT_RESYNC: Duration = Duration::from_secs(2);

/// The actor's side of its credit: batches sent before this incarnation of the learner
/// (`base`), what the learner had settled under this actor's id when the actor first heard
/// it (`settled0`: batches of an earlier life of this id, before a restart or a rejoin,
/// which are not this life's), and when the learner last settled one.
struct Credit {
    incarnation: u64,
    base: u64,
    settled0: u64,
    settled: u64,
    moved: Instant,
}

impl Credit {
    fn new() -> Credit {
        Credit {
            incarnation: 0,
            base: 0,
            settled0: 0,
            settled: 0,
            moved: Instant::now(),
        }
    }

    /// Whether `sent` batches leave no credit.
    fn spent(&mut self, l: &LearnerState, sent: u64) -> bool {
        let inc = l.incarnation.load(Ordering::SeqCst);
        let settled = l.settled.load(Ordering::Relaxed);
        if inc != self.incarnation {
            // A learner first heard (on joining, or its successor): what went to another
            // is not in flight to it, and what it settled before is not ours.
            (self.incarnation, self.base) = (inc, sent);
            (self.settled0, self.settled) = (settled, settled);
            self.moved = Instant::now();
        }
        if settled != self.settled {
            self.settled = settled;
            self.moved = Instant::now();
        }
        let in_flight = sent
            .saturating_sub(self.base)
            .saturating_sub(settled.saturating_sub(self.settled0));
        let window = l.window.load(Ordering::Relaxed).max(1);
        // Unsettled for long while the learner's queue has room: lost, not waiting.
        if in_flight >= window && self.moved.elapsed() > CREDIT_RESYNC && l.fill() < 0.25 {
            tracing::warn!("{in_flight} batches unsettled for {CREDIT_RESYNC:?}: taken as lost");
            self.base += in_flight;
            self.moved = Instant::now();
            return false;
        }
        in_flight >= window
    }
}

/// An actor paused this long by a silent learner says so in its status (`joining`,
/// "waiting for a learner") until one is back; it waits as long as it takes.
pub const LEARNER_LOST: Duration = Duration::from_secs(3);

/// What the actor hears from the learner besides weights.
struct LearnerState {
    /// When the learner's metrics were last heard, in ms since `t0`.
    heard_ms: AtomicU64,
    t0: Instant,
    /// Episodes of the whole run.
    episodes: AtomicU64,
    /// The newest learner incarnation heard ([`Flow::incarnation`]).
    incarnation: AtomicU64,
    /// Whether a learner's liveliness token is up (it vanishes when the learner dies).
    alive: AtomicBool,
    /// The learner's queue fill ([`Flow::queue_fill`]) as f64 bits.
    fill: AtomicU64,
    /// This actor's credit ([`Flow::window`]) and its batches the learner has settled
    /// ([`Flow::settled`]), both of the newest incarnation.
    window: AtomicU64,
    settled: AtomicU64,
    stopped: AtomicBool,
    /// The pools' snapshot ids, by [`Team::index`].
    pools: [Mutex<Vec<u64>>; 2],
}

impl LearnerState {
    fn new() -> LearnerState {
        LearnerState {
            heard_ms: AtomicU64::new(0),
            t0: Instant::now(),
            episodes: AtomicU64::new(0),
            incarnation: AtomicU64::new(0),
            alive: AtomicBool::new(false),
            fill: AtomicU64::new(0f64.to_bits()),
            window: AtomicU64::new(1),
            settled: AtomicU64::new(0),
            stopped: AtomicBool::new(false),
            pools: Default::default(),
        }
    }

    /// The learner's flow control for actor `id`. Of an older incarnation than one already
    /// heard, it is a learner that has been replaced, and ignored; the episode count of a
    /// newer one replaces the old (a learner resumed from an older checkpoint counts from
    /// there).
    fn on_flow(&self, f: &Flow, id: u32) {
        let held = self.incarnation.fetch_max(f.incarnation, Ordering::SeqCst);
        if f.incarnation < held {
            return;
        }
        let ms = self.t0.elapsed().as_millis() as u64;
        self.heard_ms.fetch_max(ms, Ordering::Relaxed);
        self.fill.store(f.queue_fill.to_bits(), Ordering::Relaxed);
        self.window.store(f.window as u64, Ordering::Relaxed);
        self.settled
            .store(f.settled.get(&id).copied().unwrap_or(0), Ordering::Relaxed);
        if f.incarnation > held {
            self.episodes.store(f.episodes, Ordering::Relaxed);
        } else {
            self.episodes.fetch_max(f.episodes, Ordering::Relaxed);
        }
    }

    /// Whether to hold back transitions: no learner is alive, the learner has been silent
    /// for [`LEARNER_SILENCE`], this actor has used its credit (`credit`'s batches in
    /// flight to the learner are as many as its window), or the learner's queue is over
    /// half full (the credits keep it below that; the backstop for when they are off: a
    /// learner that has not yet counted a new actor, or one starved of CPU).
    fn should_pause(&self, credit: &mut Credit, sent: u64) -> bool {
        !self.alive.load(Ordering::SeqCst)
            || self.silent()
            || self.fill() > 0.5
            || credit.spent(self, sent)
    }

    fn fill(&self) -> f64 {
        f64::from_bits(self.fill.load(Ordering::Relaxed))
    }

    fn silent(&self) -> bool {
        self.t0.elapsed().as_millis() as u64
            > self.heard_ms.load(Ordering::Relaxed) + LEARNER_SILENCE.as_millis() as u64
    }

    /// Whether the actor has lost its learner: no liveliness token, or a learner silent
    /// for [`LEARNER_LOST`] (hung, or cut off by a partition Zenoh has not noticed yet).
    fn lost(&self) -> bool {
        !self.alive.load(Ordering::SeqCst)
            || self.t0.elapsed().as_millis() as u64
                > self.heard_ms.load(Ordering::Relaxed) + LEARNER_LOST.as_millis() as u64
    }
}

/// The metrics one finished episode of one copy reports.
pub fn episode_metrics(
    actor: u32,
    step: u64,
    w: &World,
    (team, member, ugv): (f64, f64, f64),
    noise_std: f64,
    opponent: Draw,
    uav_version: u64,
) -> Metrics {
    let mut v = BTreeMap::new();
    v.insert(bus::EPISODE_REWARD.into(), team);
    v.insert("member_reward".into(), member);
    v.insert("ugv_reward".into(), ugv);
    v.insert("win".into(), if w.uav_win() { 1.0 } else { 0.0 });
    v.insert("lock_events".into(), w.lock_events().len() as f64);
    if let Some(t) = w.lock_events().first() {
        v.insert("first_lock_s".into(), *t);
    }
    v.insert("noise_std".into(), noise_std);
    let scripted = opponent == Draw::Scripted;
    v.insert("scripted_ugvs".into(), if scripted { 1.0 } else { 0.0 });
    v.insert("opponent".into(), opponent.code());
    if let Draw::Past(id) | Draw::PastUavs(id) = opponent {
        v.insert("opponent_id".into(), id as f64);
    }
    v.insert("weights_version".into(), uav_version as f64);
    if w.scenario().reward.dense_anneal_episodes > 0 {
        v.insert("dense_scale".into(), w.dense_scale());
    }
    for (name, x) in w.counters().terms.named() {
        v.insert(format!("r_{name}"), x);
    }
    Metrics {
        schema_version: SCHEMA_VERSION,
        role: Role::Actor,
        id: actor,
        step,
        values: v,
    }
}

/// The algorithm name of ACS-ACL with CI frozen, as weights messages carry it.
pub const FRE_CI: &str = "fre-ci";

/// The interaction the flags ask for, for a learner training `algo`: FRE-CI is ACS-ACL
/// with CI frozen, and its UAVs never ask, whatever the flags say; where the flags said
/// nothing (`from_run`), a learner with CI makes them ask as its μ_CI says.
fn interaction_for(
    mut asked: interaction::InteractionOptions,
    from_run: bool,
    algo: &str,
    id: u32,
) -> interaction::InteractionOptions {
    if from_run && asked.ask == interaction::AskRule::Never && bus::CI_ALGOS.contains(&algo) {
        tracing::info!(
            "actor {id}: the learner trains `{algo}`: the copies ask as its μ_CI says and send the ground truth (--no-ask to play alone)"
        );
        asked.ask = interaction::AskRule::Learned { every_s: 1.0 };
        asked.oracle_truth = true;
    }
    if algo == FRE_CI && asked.ask != interaction::AskRule::Never {
        tracing::warn!(
            "actor {id}: the learner trains `{FRE_CI}` (CI frozen): this actor will not ask a commander"
        );
        asked.ask = interaction::AskRule::Never;
    }
    asked
}

/// Runs one actor on `session` until it is told to stop.
pub fn run(
    session: &zenoh::Session,
    opts: ActorOptions,
    shutdown: Shutdown,
) -> anyhow::Result<ActorSummary> {
    let link = Link {
        session,
        keys: Keys::new(&opts.run).map_err(anyhow::Error::msg)?,
        id: opts.id,
        routed: has_router(session),
    };
    let sc = opts.scenario.clone();
    sc.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    opts.opponents.validate().map_err(anyhow::Error::msg)?;
    opts.interaction.validate().map_err(anyhow::Error::msg)?;
    let mut pacer = Pacer::new(opts.pace, sc.episode.dt)?;
    let uav_shape = (sc.uav.count, sc.uav_obs_dim(), UAV_ACT_DIM);
    let ugv_shape = (sc.ugv.count, sc.ugv_obs_dim(), UGV_ACT_DIM);

    // Bus in: weights, the learner's metrics, status and pool.
    let client = Arc::new(weights_client(&opts, uav_shape, ugv_shape)?);
    let learner = Arc::new(LearnerState::new());
    let subs = subscribe(session, &link.keys, opts.id, &client, &learner)?;
    let _token = session
        .liveliness()
        .declare_token(link.keys.alive(Role::Actor, opts.id))
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the actor's liveliness token: {e}"))?;
    // The name a learner gives this process if another speaks under the same id.
    tracing::info!("actor {}: speaker {:016x}", opts.id, speaker());
    let stop_now = || shutdown.is_set() || learner.stopped.load(Ordering::SeqCst);
    let mut summary = ActorSummary {
        id: opts.id,
        ..Default::default()
    };

    let Some((mut uav_pol, mut ugv_pol)) = join(&link, &client, &opts, &stop_now, &mut summary)?
    else {
        return Ok(summary);
    };

    let (mut rollout, mut adder) = rollout_for(&opts, &uav_pol, uav_shape, ugv_shape);
    let commander = CommanderLink::open(&link, &rollout, sc.uav.count)?;
    let mut caches = Team::ALL.map(|_| SnapshotCache::new(opts.snapshot_cache));
    let mut credit = Credit::new();
    let mut turning = Turning(Instant::now());
    'episodes: loop {
        let episodes = noise_episodes(
            opts.lockstep,
            (opts.resumed_episodes, summary.episodes),
            learner.episodes.load(Ordering::Relaxed),
        );
        let sigma = opts.noise.at(episodes) as f32;
        rollout.anneal(episodes);
        draw_opponents(
            &link,
            &learner,
            &client,
            &opts.opponents,
            &mut rollout,
            &mut caches,
        )
        .into_iter()
        .for_each(|d| summary.opponent_draws[d.code() as usize] += 1);
        while !rollout.done() {
            if stop_now() {
                break 'episodes;
            }
            let mut loop_state = Held {
                credit: &mut credit,
                turning: &mut turning,
                pols: (&mut uav_pol, &mut ugv_pol),
                summary: &mut summary,
            };
            hold_back(&link, &learner, &client, &mut loop_state, &stop_now)
                .map_err(|e| interrupted(e, &summary))?;
            let pols = (&mut uav_pol, &mut ugv_pol);
            let w = (&*client, &mut turning, &mut summary);
            if !step_weights(opts.lockstep, (opts.id, &adder), pols, w, &stop_now)? {
                break 'episodes;
            }
            commander.deliver(&mut rollout);
            let asks = rollout.step(&uav_pol, &ugv_pol, sigma, &mut adder);
            ask(session, &link.keys, opts.id, asks);
            pacer.step();
            summary.env_steps += rollout.copies() as u64;
            if adder.due() {
                let versions = (uav_pol.version, ugv_pol.version);
                publish(&link, &mut adder, versions, &mut summary)?;
            }
        }
        end_episode(
            &link,
            &mut rollout,
            &commander,
            sigma,
            uav_pol.version,
            &mut summary,
        )?;
        if opts.max_episodes.is_some_and(|m| summary.episodes >= m) {
            break;
        }
    }
    // Whatever is buffered goes out before leaving.
    if !adder.is_empty() && !learner.stopped.load(Ordering::SeqCst) {
        let versions = (uav_pol.version, ugv_pol.version);
        publish(&link, &mut adder, versions, &mut summary).context("flushing the last batch")?;
    }
    summary.last_version = uav_pol.version;
    summary.tally(&client, &caches, &rollout, &commander);
    link.status(
        RoleState::Stopped,
        serde_json::to_string(&summary).unwrap_or_default(),
    );
    drop(subs);
    Ok(summary)
}

/// The weights a step acts with: in lockstep, at a round's start, the version the round
/// is owed (a round acts with one version throughout); without it, the newest heard. False
/// where the run stopped while it waited.
fn step_weights(
    lockstep: Option<bus::Lockstep>,
    (id, adder): (u32, &Adder),
    pols: (&mut Arc<TeamPolicy>, &mut Arc<TeamPolicy>),
    (client, turning, summary): (&WeightsClient, &mut Turning, &mut ActorSummary),
    stop_now: &dyn Fn() -> bool,
) -> anyhow::Result<bool> {
    match lockstep {
        Some(ls) if adder.is_empty() => {
            let at = (id, adder.round());
            lockstep_weights(
                ls,
                at,
                pols,
                (client, &mut *turning, &mut *summary),
                stop_now,
            )
            .map_err(|e| interrupted(e, summary))
        }
        Some(_) => Ok(true),
        None => {
            follow(client, pols, summary);
            Ok(true)
        }
    }
}

impl ActorSummary {
    /// What the run's parts counted, at its end.
    fn tally(
        &mut self,
        client: &WeightsClient,
        caches: &[SnapshotCache; 2],
        rollout: &Rollout,
        commander: &CommanderLink,
    ) {
        self.rejected_weights = client.rejected();
        self.snapshots_fetched = caches.iter().map(|c| c.fetched).sum();
        self.snapshot_failures = caches.iter().map(|c| c.failed).sum();
        self.interaction = rollout.interaction.total;
        self.rejected_intentions = commander.inbox.rejected.load(Ordering::Relaxed);
    }
}

/// The actor's copies of the game with the interaction the run asks for, and the adder
/// that batches their steps (the UAVs' carrying the channel their policy reads: ALE and
/// its ablations).
fn rollout_for(
    opts: &ActorOptions,
    uav_pol: &TeamPolicy,
    uav_shape: weights::Shape,
    ugv_shape: weights::Shape,
) -> (Rollout, Adder) {
    let interaction = interaction_for(
        opts.interaction,
        opts.interaction_from_run,
        &uav_pol.algo,
        opts.id,
    );
    let first_seed = seed_base(opts.seed, opts.id) + opts.resumed_episodes;
    let mut rollout =
        Rollout::new(&opts.scenario, opts.envs, first_seed).with_interaction(interaction, opts.id);
    rollout.uav_noise_scale = opts.noise.uav_scale as f32;
    let (n, o, a) = uav_shape;
    let adder = Adder::new(
        opts.id,
        (n, o + uav_pol.channel(), a),
        ugv_shape,
        opts.flush_steps.max(1) * rollout.copies(),
    )
    .sending_empty(opts.lockstep.is_some());
    (rollout, adder)
}

/// Each copy draws whom it plays this episode from the pools the learner announced,
/// fetching the snapshots it draws into `caches`.
fn draw_opponents(
    link: &Link,
    learner: &LearnerState,
    client: &WeightsClient,
    mix: &OpponentMix,
    rollout: &mut Rollout,
    caches: &mut [SnapshotCache; 2],
) -> Vec<Draw> {
    let pools = Team::ALL.map(|t| {
        learner.pools[t.index()]
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    });
    rollout.draw(mix, [&pools[0], &pools[1]], |team, id| {
        caches[team.index()].get(id, |id| {
            fetch_snapshot(link.session, &link.keys, client, team, id)
        })
    })
}

/// This actor's link to the bus: its session, the run's keys and its id.
struct Link<'a> {
    session: &'a zenoh::Session,
    keys: Keys,
    id: u32,
    /// The session reached the bus through a router when the actor started (a client);
    /// losing every router then means the link was cut ([`RouterLost`]).
    routed: bool,
}

impl Link<'_> {
    /// Publishes the actor's status; a failure is logged.
    fn status(&self, state: RoleState, detail: String) {
        publish_status(self.session, &self.keys, self.id, state, detail)
    }
}

/// Keeps simulated time at `pace` × wall time when a pace is set (every copy steps
/// together), for a person following a copy at the console.
struct Pacer {
    start: Instant,
    steps: u64,
    dt: f64,
    pace: Option<f64>,
}

impl Pacer {
    /// Refuses a pace that is not a finite number above 0.
    fn new(pace: Option<f64>, dt: f64) -> anyhow::Result<Pacer> {
        if let Some(p) = pace
            && !(p.is_finite() && p > 0.0)
        {
            anyhow::bail!("the pace is {p}: it must be a finite number > 0 (simulated s per s)");
        }
        Ok(Pacer {
            start: Instant::now(),
            steps: 0,
            dt,
            pace,
        })
    }

    /// Counts one step of the copies, and sleeps until it is due.
    fn step(&mut self) {
        self.steps += 1;
        if let Some(pace) = self.pace {
            let due = Duration::from_secs_f64(self.steps as f64 * self.dt / pace);
            if let Some(wait) = due.checked_sub(self.start.elapsed()) {
                std::thread::sleep(wait);
            }
        }
    }
}

/// The commander's side of the loop: its answers to this actor, and μ_CI's weights from
/// the learner when the copies ask as μ_CI says.
struct CommanderLink {
    inbox: Arc<Inbox>,
    mu_ci: Arc<MuCi>,
    /// Learned asking: the D_CI records go to the learner.
    learned: bool,
    _answers: Option<zenoh::pubsub::Subscriber<()>>,
    _mu_ci: Option<zenoh::pubsub::Subscriber<()>>,
}

impl CommanderLink {
    /// Subscribes to what the rollout's interaction needs: answers when it asks at all,
    /// μ_CI's weights when it asks as μ_CI says.
    fn open(link: &Link, rollout: &Rollout, n_uav: usize) -> anyhow::Result<CommanderLink> {
        let inbox = Arc::new(Inbox::default());
        let mu_ci = Arc::new(MuCi::default());
        let learned = matches!(
            rollout.interaction.opts.ask,
            interaction::AskRule::Learned { .. }
        );
        let _answers = if rollout.interaction.active() {
            Some(subscribe_answers(
                link.session,
                &link.keys,
                link.id,
                &inbox,
            )?)
        } else {
            None
        };
        let _mu_ci = if learned {
            Some(subscribe_mu_ci(link.session, &link.keys, n_uav, &mu_ci)?)
        } else {
            None
        };
        Ok(CommanderLink {
            inbox,
            mu_ci,
            learned,
            _answers,
            _mu_ci,
        })
    }

    /// Hands the copies the answers that came in, and a newer μ_CI if one did.
    fn deliver(&self, rollout: &mut Rollout) {
        for i in self.inbox.take() {
            rollout.deliver(i);
        }
        if let Some(p) = self.mu_ci.newer_than(rollout.interaction.policy_version()) {
            rollout.interaction.set_policy(p);
        }
    }
}

/// What flow control may change while it holds the loop.
struct Held<'a> {
    credit: &'a mut Credit,
    turning: &'a mut Turning,
    pols: (&'a mut Arc<TeamPolicy>, &'a mut Arc<TeamPolicy>),
    summary: &'a mut ActorSummary,
}

/// Flow control: holds the loop while the learner's queue is over half full, this actor's
/// credit is spent, or the learner is silent or gone. A learner that is gone is waited for,
/// and its successor (a new incarnation) followed: its first weights are asked for, as on
/// joining. Fails with [`Suspended`] when the loop itself stopped turning for too long,
/// and with [`RouterLost`] when the session lost its router meanwhile.
fn hold_back(
    link: &Link,
    learner: &LearnerState,
    client: &WeightsClient,
    h: &mut Held,
    stop_now: &dyn Fn() -> bool,
) -> anyhow::Result<()> {
    h.turning.turn()?;
    let pause = Instant::now();
    let mut waiting = false;
    let mut asked_router = Instant::now();
    while learner.should_pause(h.credit, h.summary.sent_batches) && !stop_now() {
        h.turning.turn()?;
        if !waiting && learner.lost() {
            waiting = true;
            h.summary.learner_losses += 1;
            tracing::warn!("actor {}: lost the learner; waiting for one", link.id);
            link.status(RoleState::Joining, "waiting for a learner".into());
        }
        if waiting && link.routed && asked_router.elapsed() >= ROUTER_POLL {
            asked_router = Instant::now();
            if !has_router(link.session) {
                return Err(RouterLost(pause.elapsed()).into());
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    if waiting && !stop_now() {
        // The learner that is back may have published its first weights before this
        // actor heard it: ask for them, as on joining.
        let t = Instant::now();
        while client
            .latest()
            .0
            .is_some_and(|p| p.incarnation < learner.incarnation.load(Ordering::SeqCst))
            && t.elapsed() < Duration::from_secs(5)
            && !stop_now()
        {
            query_weights(link.session, &link.keys, client)?;
        }
        *h.turning = Turning(Instant::now());
        follow(client, (&mut *h.pols.0, &mut *h.pols.1), h.summary);
        tracing::info!(
            "actor {}: a learner is back after {:.1} s, weights v{} of incarnation {}",
            link.id,
            pause.elapsed().as_secs_f64(),
            h.pols.0.version,
            h.pols.0.incarnation
        );
        link.status(RoleState::Running, format!("weights v{}", h.pols.0.version));
    }
    h.summary.paused_s += pause.elapsed().as_secs_f64();
    Ok(())
}

/// The end of an episode of every copy: each copy's metrics to the learner, and the
/// interaction records of the episode to D_CI when μ_CI chose the requests.
fn end_episode(
    link: &Link,
    rollout: &mut Rollout,
    commander: &CommanderLink,
    sigma: f32,
    uav_version: u64,
    summary: &mut ActorSummary,
) -> anyhow::Result<()> {
    for m in rollout.finish(link.id, summary.env_steps, sigma as f64, uav_version) {
        link.session
            .put(
                link.keys.metrics(Role::Actor, link.id),
                bus::encode_json(&m),
            )
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow::anyhow!("publishing episode metrics: {e}"))?;
        summary.episodes += 1;
    }
    // D_CI is for a learner that fits μ_CI: only learned asking sends it.
    let records = rollout.interaction.take_records();
    if commander.learned {
        send_records(link.session, &link.keys, link.id, records);
    }
    Ok(())
}

/// The commander's answers to this actor, as they arrive.
#[derive(Default)]
struct Inbox {
    answers: Mutex<Vec<bus::Intention>>,
    rejected: AtomicU64,
}

impl Inbox {
    fn take(&self) -> Vec<bus::Intention> {
        std::mem::take(&mut *self.answers.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

/// Subscribes to the commander's answers to actor `id`; one that does not decode is
/// counted and dropped.
fn subscribe_answers(
    session: &zenoh::Session,
    keys: &Keys,
    id: u32,
    inbox: &Arc<Inbox>,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let inbox = inbox.clone();
    session
        .declare_subscriber(keys.intention(id))
        .callback(
            move |s| match bus::decode_json::<bus::Intention>(&s.payload().to_bytes()) {
                Ok(i) => inbox
                    .answers
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .push(i),
                Err(e) => {
                    inbox.rejected.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("dropped an answer from the commander: {e}");
                }
            },
        )
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to the commander's answers: {e}"))
}

/// The newest μ_CI off the bus.
#[derive(Default)]
struct MuCi {
    latest: Mutex<Option<usg_policy::CiPolicy>>,
    rejected: AtomicU64,
}

impl MuCi {
    /// The held μ_CI if it is newer than `version`.
    fn newer_than(&self, version: Option<u64>) -> Option<usg_policy::CiPolicy> {
        let held = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        held.as_ref()
            .filter(|p| version.is_none_or(|v| p.version > v))
            .cloned()
    }
}

/// Follows μ_CI's weights from the learner (and asks for the current ones once), for the
/// learned interaction strategy; a message that does not decode or fit is counted.
fn subscribe_mu_ci(
    session: &zenoh::Session,
    keys: &Keys,
    n_uav: usize,
    mu: &Arc<MuCi>,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let accept = {
        let mu = mu.clone();
        move |bytes: &[u8]| {
            let p = bus::decode_weights(bytes)
                .map_err(|e| e.to_string())
                .and_then(|w| {
                    usg_policy::CiPolicy::from_weights(&w, n_uav).map_err(|e| e.to_string())
                });
            match p {
                Ok(p) => {
                    let mut held = mu.latest.lock().unwrap_or_else(|p| p.into_inner());
                    if held.as_ref().is_none_or(|h| p.version > h.version) {
                        *held = Some(p);
                    }
                }
                Err(e) => {
                    mu.rejected.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("dropped a μ_CI weights message: {e}");
                }
            }
        }
    };
    let on_sample = accept.clone();
    let sub = session
        .declare_subscriber(keys.ci_weights())
        .callback(move |s| on_sample(&s.payload().to_bytes()))
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to μ_CI weights: {e}"))?;
    match session
        .get(keys.ci_weights())
        .timeout(Duration::from_secs(2))
        .wait()
    {
        Ok(replies) => {
            while let Ok(r) = replies.recv_timeout(Duration::from_secs(2)) {
                let Some(r) = r else { break };
                if let Ok(s) = r.result() {
                    accept(&s.payload().to_bytes());
                }
            }
        }
        Err(e) => tracing::warn!("asking for μ_CI's weights: {e}"),
    }
    Ok(sub)
}

/// Sends the interaction records finished this episode to the learner's D_CI; a failure is
/// logged, and those records are lost to μ_CI's training only.
fn send_records(session: &zenoh::Session, keys: &Keys, id: u32, records: Vec<bus::CiRecord>) {
    if records.is_empty() {
        return;
    }
    let m = bus::CiRecords {
        schema_version: SCHEMA_VERSION,
        actor_id: id,
        records,
    };
    if let Err(e) = session
        .put(keys.ci_records(id), bus::encode_json(&m))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
    {
        tracing::warn!("publishing CI records: {e}");
    }
}

/// Publishes the copies' requests: each report, and before it its ground truth when an
/// oracle commander is to answer. A failure is logged; the request then goes unanswered.
fn ask(session: &zenoh::Session, keys: &Keys, id: u32, asks: Vec<Outgoing>) {
    for a in asks {
        if let Some(t) = &a.truth
            && let Err(e) = session.put(keys.truth(id), bus::encode_json(t)).wait()
        {
            tracing::warn!("publishing ground truth: {e}");
        }
        if let Err(e) = session
            .put(keys.report(id), bus::encode_json(&a.report))
            .wait()
        {
            tracing::warn!("publishing a situation report: {e}");
        }
    }
}

/// Publishes the actor's status; a failure is logged.
fn publish_status(
    session: &zenoh::Session,
    keys: &Keys,
    id: u32,
    state: RoleState,
    detail: String,
) {
    let s = Status {
        schema_version: SCHEMA_VERSION,
        role: Role::Actor,
        id,
        state,
        detail,
    };
    if let Err(e) = session
        .put(keys.status(Role::Actor, id), bus::encode_json(&s))
        .wait()
    {
        tracing::warn!("publishing actor status: {e}");
    }
}

/// Moves to the newest weights the client holds, counting new UAV versions.
fn follow(
    client: &WeightsClient,
    (uav, ugv): (&mut Arc<TeamPolicy>, &mut Arc<TeamPolicy>),
    summary: &mut ActorSummary,
) {
    let (u, g) = client.latest();
    if let Some(u) = u
        && (u.incarnation, u.version) != (uav.incarnation, uav.version)
    {
        if u.incarnation != uav.incarnation {
            summary.incarnations_seen += 1;
            summary.last_incarnation = u.incarnation;
        }
        *uav = u;
        summary.versions_seen += 1;
    }
    if let Some(g) = g {
        *ugv = g;
    }
}

/// The episode count the noise of an episode starting now follows: without lockstep the
/// learner's count over every actor (`learner`, as last heard); in lockstep the episodes
/// the run had before this start (`resumed`) and this actor's own since (`own`) times the
/// actors, which is what the run has played if they keep pace, with no timing in it.
fn noise_episodes(
    lockstep: Option<bus::Lockstep>,
    (resumed, own): (u64, u64),
    learner: u64,
) -> u64 {
    match lockstep {
        Some(ls) => resumed + own * ls.actors as u64,
        None => learner,
    }
}

/// The actor's weights client; in lockstep (whose schedule must hold this actor's id) it
/// keeps the versions the schedule may still ask for.
fn weights_client(
    opts: &ActorOptions,
    uav_shape: weights::Shape,
    ugv_shape: weights::Shape,
) -> anyhow::Result<WeightsClient> {
    let sc = &opts.scenario;
    let client = WeightsClient::new(
        uav_shape,
        ugv_shape,
        bus::scenario_fingerprint(&sc.name, sc),
    );
    let Some(ls) = opts.lockstep else {
        return Ok(client);
    };
    ls.validate().map_err(anyhow::Error::msg)?;
    anyhow::ensure!(
        opts.id < ls.actors,
        "actor {}: lockstep with {} actors takes ids 0 to {}",
        opts.id,
        ls.actors,
        ls.actors - 1
    );
    Ok(client.keeping(ls.kept_versions() as usize))
}

/// Lockstep: waits until the weights version that actor `id`'s round `round` is acted
/// with has arrived for both teams, and takes it (counting it in `summary` where it is a
/// new one). False if told to stop meanwhile; an error if the version can no longer come
/// (the learner's newest is past every version kept, or of another incarnation: lockstep
/// does not follow a replaced learner).
fn lockstep_weights(
    ls: bus::Lockstep,
    (id, round): (u32, u64),
    (uav, ugv): (&mut Arc<TeamPolicy>, &mut Arc<TeamPolicy>),
    (client, turning, summary): (&WeightsClient, &mut Turning, &mut ActorSummary),
    stop_now: &dyn Fn() -> bool,
) -> anyhow::Result<bool> {
    let v = ls.version(id, round);
    let incarnation = uav.incarnation;
    loop {
        if let (Some(u), Some(g)) = (client.exact(Team::Uav, v), client.exact(Team::Ugv, v))
            && u.incarnation == incarnation
        {
            summary.versions_seen += (u.version != uav.version) as u64;
            *uav = u;
            *ugv = g;
            return Ok(true);
        }
        if stop_now() {
            return Ok(false);
        }
        if let (Some(newest), _) = client.latest() {
            anyhow::ensure!(
                newest.incarnation == incarnation,
                "actor {id}: lockstep: the learner was replaced (incarnation {} after {incarnation}); \
                 a run in lockstep is not resumed under running actors",
                newest.incarnation
            );
            anyhow::ensure!(
                newest.version < v + ls.kept_versions(),
                "actor {id}: lockstep: round {round} needs weights v{v}, the learner is at v{} \
                 and v{v} is no longer held (is every actor of the run on the same schedule?)",
                newest.version
            );
        }
        turning.turn()?;
        std::thread::sleep(Duration::from_micros(200));
    }
}

/// Sends the adder's batches (both teams', acted with weights `versions`) and counts them.
fn publish(
    link: &Link,
    adder: &mut Adder,
    versions: (u64, u64),
    summary: &mut ActorSummary,
) -> anyhow::Result<()> {
    for b in adder.take(versions) {
        match b.team {
            Team::Uav => summary.sent_uav_steps += b.steps as u64,
            Team::Ugv => summary.sent_ugv_steps += b.steps as u64,
        }
        link.session
            .put(
                link.keys.transitions(b.team, b.actor_id),
                bus::encode_bulk(&bus::Bulk::Transitions(b)),
            )
            .attachment(bus::speaker_attachment(speaker()).to_vec())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow::anyhow!("publishing transitions: {e}"))?;
        summary.sent_batches += 1;
    }
    Ok(())
}

/// This process's speaker nonce ([`bus::speaker_attachment`]): drawn once, at random, the
/// same for every session the process opens (an actor that rejoins on a fresh session is
/// still the one process speaking for its id).
pub fn speaker() -> u64 {
    static NONCE: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *NONCE.get_or_init(|| {
        use std::hash::BuildHasher;
        std::collections::hash_map::RandomState::new()
            .hash_one((std::process::id(), std::time::SystemTime::now()))
    })
}

/// Asks the learner's pool queryable for `team`'s snapshot `id`.
fn fetch_snapshot(
    session: &zenoh::Session,
    keys: &Keys,
    client: &WeightsClient,
    team: Team,
    id: u64,
) -> Result<TeamPolicy, String> {
    let replies = session
        .get(keys.pool_weights(team, id))
        .timeout(Duration::from_secs(2))
        .wait()
        .map_err(|e| format!("querying the pool: {e}"))?;
    match replies.recv() {
        Ok(r) => match r.result() {
            Ok(s) => client
                .decode(&s.payload().to_bytes(), Some(team))
                .map(|x| x.1),
            Err(e) => Err(format!("the learner answered an error: {e:?}")),
        },
        Err(_) => Err("no answer within 2 s".into()),
    }
}

/// The subscriptions an actor holds while it runs.
type Subscribers = Vec<zenoh::pubsub::Subscriber<()>>;

fn subscribe(
    session: &zenoh::Session,
    keys: &Keys,
    id: u32,
    client: &Arc<WeightsClient>,
    learner: &Arc<LearnerState>,
) -> anyhow::Result<Subscribers> {
    let mut subs = Vec::new();
    let c = client.clone();
    subs.push(
        session
            .declare_subscriber(keys.all_weights())
            .callback(move |s| {
                if let Err(e) = c.accept(&s.payload().to_bytes()) {
                    tracing::warn!("dropped a weights message: {e}");
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to weights: {e}"))?,
    );
    let l = learner.clone();
    subs.push(
        session
            .declare_subscriber(keys.flow())
            .callback(
                move |s| match bus::decode_json::<Flow>(&s.payload().to_bytes()) {
                    Ok(f) => l.on_flow(&f, id),
                    Err(e) => tracing::warn!("dropped a flow-control message: {e}"),
                },
            )
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to the learner's flow control: {e}"))?,
    );
    let l = learner.clone();
    subs.push(
        session
            .declare_subscriber(keys.status(Role::Learner, 0))
            .callback(move |s| {
                match bus::decode_json::<Status>(&s.payload().to_bytes()).map(|s| s.state) {
                    // The run is over: the actors leave.
                    Ok(RoleState::Finished) => l.stopped.store(true, Ordering::SeqCst),
                    // This learner is gone, another may come: wait for it.
                    Ok(RoleState::Stopped) => l.alive.store(false, Ordering::SeqCst),
                    Ok(_) => {}
                    Err(e) => tracing::warn!("dropped a learner status message: {e}"),
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to learner status: {e}"))?,
    );
    let l = learner.clone();
    let alive = session
        .liveliness()
        .declare_subscriber(keys.alive(Role::Learner, 0))
        .history(true)
        .callback(move |s| {
            let up = s.kind() == zenoh::sample::SampleKind::Put;
            l.alive.store(up, Ordering::SeqCst);
            if up {
                // A fresh learner gets the silence allowance from now.
                l.heard_ms
                    .fetch_max(l.t0.elapsed().as_millis() as u64, Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to the learner's liveliness: {e}"))?;
    subs.push(alive);
    for team in Team::ALL {
        let l = learner.clone();
        subs.push(
            session
                .declare_subscriber(keys.pool(team))
                .callback(
                    move |s| match bus::decode_json::<bus::Pool>(&s.payload().to_bytes()) {
                        Ok(p) if p.team == team => {
                            *l.pools[team.index()]
                                .lock()
                                .unwrap_or_else(|p| p.into_inner()) = p.ids;
                        }
                        Ok(_) => tracing::warn!("dropped a pool message of the other team"),
                        Err(e) => tracing::warn!("dropped a pool message: {e}"),
                    },
                )
                .wait()
                .map_err(|e| anyhow::anyhow!("subscribing to the {team:?} pool: {e}"))?,
        );
    }
    Ok(subs)
}

/// Asks the learner's queryable for the current weights (waiting up to 500 ms for the
/// answers), and takes what comes.
fn query_weights(
    session: &zenoh::Session,
    keys: &Keys,
    client: &WeightsClient,
) -> anyhow::Result<()> {
    let replies = session
        .get(keys.all_weights())
        .timeout(Duration::from_millis(500))
        .wait()
        .map_err(|e| anyhow::anyhow!("querying weights: {e}"))?;
    while let Ok(r) = replies.recv() {
        if let Ok(s) = r.result()
            && let Err(e) = client.accept(&s.payload().to_bytes())
        {
            tracing::warn!("dropped a weights reply: {e}");
        }
    }
    Ok(())
}

/// Joins the run: asks for the current weights until both teams' have arrived, and says
/// so in the actor's status, its log and `summary`; `None` if told to stop first.
fn join(
    link: &Link,
    client: &WeightsClient,
    opts: &ActorOptions,
    stop_now: &dyn Fn() -> bool,
    summary: &mut ActorSummary,
) -> anyhow::Result<Option<(Arc<TeamPolicy>, Arc<TeamPolicy>)>> {
    link.status(RoleState::Joining, "waiting for weights".into());
    let t0 = Instant::now();
    loop {
        if let (Some(u), Some(g)) = client.latest() {
            summary.first_version = u.version;
            summary.versions_seen = 1;
            summary.incarnations_seen = 1;
            (summary.first_incarnation, summary.last_incarnation) = (u.incarnation, u.incarnation);
            link.status(RoleState::Running, format!("weights v{}", u.version));
            tracing::info!(
                "actor {} joined with weights v{} after {:.2} s",
                opts.id,
                u.version,
                t0.elapsed().as_secs_f64()
            );
            return Ok(Some((u, g)));
        }
        if stop_now() {
            summary.rejected_weights = client.rejected();
            return Ok(None);
        }
        if let Some(other) = client.other_scenario() {
            anyhow::bail!(
                "actor {}: the learner of run `{}` trains on scenario `{other}`, this actor \
                 plays `{}`: give the actor the learner's --scenario (and --config)",
                opts.id,
                opts.run,
                bus::scenario_fingerprint(&opts.scenario.name, &opts.scenario)
            );
        }
        if t0.elapsed() > opts.join_timeout {
            anyhow::bail!(
                "actor {}: no weights from a learner of run `{}` within {:?}",
                opts.id,
                opts.run,
                opts.join_timeout
            );
        }
        query_weights(link.session, &link.keys, client)?;
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_lockstep_the_noise_follows_the_actors_own_episodes() {
        let ls = bus::Lockstep {
            actors: 3,
            window: 4,
        };
        assert_eq!(
            noise_episodes(None, (0, 10), 17),
            17,
            "free: the learner's count"
        );
        assert_eq!(
            noise_episodes(Some(ls), (0, 10), 17),
            30,
            "lockstep: whatever the learner has counted"
        );
        assert_eq!(
            noise_episodes(Some(ls), (400, 10), 17),
            430,
            "lockstep, resumed after 400 episodes: from there"
        );
    }

    #[test]
    fn noise_follows_the_run_not_the_actor() {
        let n = Noise::default();
        assert_eq!(n.at(0), 0.3);
        assert!((n.at(533) - 0.15).abs() < 0.01, "{}", n.at(533));
        assert_eq!(n.at(100_000), 0.05);
    }

    #[test]
    fn the_summaries_of_two_sessions_add_up_and_count_a_shared_learner_once() {
        let session = |eps: u64, versions: (u64, u64), inc: (u64, u64), seen: u64| ActorSummary {
            id: 3,
            episodes: eps,
            sent_batches: 2 * eps,
            first_version: versions.0,
            last_version: versions.1,
            versions_seen: versions.1.saturating_sub(versions.0) + 1,
            first_incarnation: inc.0,
            last_incarnation: inc.1,
            incarnations_seen: seen,
            opponent_draws: [eps, 0, 0, 0],
            ..Default::default()
        };
        let mut all = ActorSummary {
            id: 3,
            ..Default::default()
        };
        all.then(&session(5, (1, 40), (7, 7), 1));
        // The same learner on the next session: still one incarnation.
        all.then(&session(4, (52, 60), (7, 7), 1));
        assert_eq!((all.episodes, all.sent_batches), (9, 18));
        assert_eq!((all.first_version, all.last_version), (1, 60));
        assert_eq!(all.incarnations_seen, 1);
        assert_eq!(all.opponent_draws, [9, 0, 0, 0]);
        // A session that saw the old learner replaced by a new one adds one.
        all.then(&session(3, (61, 8), (7, 9), 2));
        assert_eq!(all.incarnations_seen, 2);
        assert_eq!((all.last_version, all.last_incarnation), (8, 9));
        // A session that joined the new learner only: nothing new.
        all.then(&session(1, (9, 12), (9, 9), 1));
        assert_eq!((all.episodes, all.incarnations_seen), (13, 2));
    }

    #[test]
    fn credit_bounds_the_batches_in_flight_and_follows_a_new_learner() {
        let l = LearnerState::new();
        let flow = |incarnation, settled| Flow {
            schema_version: SCHEMA_VERSION,
            incarnation,
            queue_fill: 0.0,
            episodes: 0,
            window: 2,
            settled: [(4, settled), (5, 99)].into_iter().collect(),
        };
        l.on_flow(&flow(10, 0), 4);
        let mut c = Credit::new();
        assert!(!c.spent(&l, 0) && !c.spent(&l, 1));
        assert!(c.spent(&l, 2), "two in flight fill a window of two");
        l.on_flow(&flow(10, 1), 4);
        assert!(!c.spent(&l, 2) && c.spent(&l, 3));
        // A new incarnation: what was in flight to the old learner is not waited for.
        l.on_flow(&flow(11, 0), 4);
        assert!(!c.spent(&l, 3) && !c.spent(&l, 4) && c.spent(&l, 5));
        // A late message of the old incarnation changes nothing.
        l.on_flow(&flow(10, 50), 4);
        assert!(c.spent(&l, 5));
        // An actor restarted (or rejoined) under the same learner: what the learner settled
        // of its id's earlier life is not this life's credit.
        let mut again = Credit::new();
        l.on_flow(&flow(11, 40), 4);
        assert!(!again.spent(&l, 0) && !again.spent(&l, 1));
        assert!(
            again.spent(&l, 2),
            "the earlier life's 40 settled batches are no credit"
        );
        l.on_flow(&flow(11, 41), 4);
        assert!(!again.spent(&l, 2) && again.spent(&l, 3));
        assert_eq!(l.episodes.load(Ordering::Relaxed), 0);
        // With credit left, a queue over half full still pauses (the backstop).
        l.alive.store(true, Ordering::SeqCst);
        let mut c = Credit::new();
        l.on_flow(&flow(11, 41), 4);
        assert!(!l.should_pause(&mut c, 0));
        l.on_flow(
            &Flow {
                queue_fill: 0.6,
                ..flow(11, 41)
            },
            4,
        );
        assert!(l.should_pause(&mut c, 0));
    }

    #[test]
    fn an_episode_reports_its_opponent_and_reward_terms() {
        let sc = Scenario::default();
        let mut w = World::new(&sc, 3);
        let ua = vec![0.0f32; sc.uav.count * UAV_ACT_DIM];
        let ga = vec![0.0f32; sc.ugv.count * UGV_ACT_DIM];
        let mut team = 0.0;
        while !w.done() {
            team += w.step(&ua, &ga).team_reward as f64;
        }
        let m = episode_metrics(2, 1800, &w, (team, 0.0, 0.0), 0.2, Draw::Past(40), 9);
        assert_eq!(m.values["opponent"], 1.0);
        assert_eq!(m.values["opponent_id"], 40.0);
        assert_eq!(m.values["scripted_ugvs"], 0.0);
        let terms: f64 = m
            .values
            .iter()
            .filter(|(k, _)| k.starts_with("r_team_"))
            .map(|(_, v)| v)
            .sum();
        assert!((terms - team).abs() < 1e-3, "{terms} vs {team}");
        // Every value has a name the learner knows, or it would refuse the report.
        for k in m.values.keys() {
            assert!(bus::EPISODE_VALUES.contains(&k.as_str()), "{k}");
        }
        let back: Metrics = bus::decode_json(&bus::encode_json(&m)).unwrap();
        assert_eq!(back, m);
    }
}
