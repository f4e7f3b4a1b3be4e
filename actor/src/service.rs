//! The actor's loop ([`run`]): the copies of the game stepped under the learner's credit,
//! their batches and metrics handed to the bus, the weights followed.

use crate::bus::*;
use crate::*;
use adder::Adder;
use anyhow::Context;
use opponents::{Draw, OpponentMix, SnapshotCache};
use rollout::Rollout;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use usg_bus_schema::session::Shutdown;
use usg_bus_schema::{self as schema, Flow, Keys, Role, RoleState, Team};
use usg_policy::TeamPolicy;
use usg_sim::{UAV_ACT_DIM, UGV_ACT_DIM};
use weights::WeightsClient;
use zenoh::Wait;

/// When the actor's loop last turned, to tell a suspension from a wait.
pub(crate) struct Turning(Instant);

impl Turning {
    pub(crate) fn turn(&mut self) -> Result<(), Suspended> {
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
pub(crate) struct Credit {
    pub(crate) incarnation: u64,
    pub(crate) base: u64,
    pub(crate) settled0: u64,
    pub(crate) settled: u64,
    pub(crate) moved: Instant,
}

impl Credit {
    pub(crate) fn new() -> Credit {
        Credit {
            incarnation: 0,
            base: 0,
            settled0: 0,
            settled: 0,
            moved: Instant::now(),
        }
    }

    /// Whether `sent` batches leave no credit.
    pub(crate) fn spent(&mut self, l: &LearnerState, sent: u64) -> bool {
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
pub(crate) struct LearnerState {
    /// When the learner's metrics were last heard, in ms since `t0`.
    pub(crate) heard_ms: AtomicU64,
    pub(crate) t0: Instant,
    /// Episodes of the whole run.
    pub(crate) episodes: AtomicU64,
    /// The newest learner incarnation heard ([`Flow::incarnation`]).
    pub(crate) incarnation: AtomicU64,
    /// Whether a learner's liveliness token is up (it vanishes when the learner dies).
    pub(crate) alive: AtomicBool,
    /// The learner's queue fill ([`Flow::queue_fill`]) as f64 bits.
    pub(crate) fill: AtomicU64,
    /// This actor's credit ([`Flow::window`]) and its batches the learner has settled
    /// ([`Flow::settled`]), both of the newest incarnation.
    pub(crate) window: AtomicU64,
    pub(crate) settled: AtomicU64,
    pub(crate) stopped: AtomicBool,
    /// The pools' snapshot ids, by [`Team::index`].
    pub(crate) pools: [Mutex<Vec<u64>>; 2],
}

impl LearnerState {
    pub(crate) fn new() -> LearnerState {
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
    pub(crate) fn on_flow(&self, f: &Flow, id: u32) {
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
    pub(crate) fn should_pause(&self, credit: &mut Credit, sent: u64) -> bool {
        !self.alive.load(Ordering::SeqCst)
            || self.silent()
            || self.fill() > 0.5
            || credit.spent(self, sent)
    }

    pub(crate) fn fill(&self) -> f64 {
        f64::from_bits(self.fill.load(Ordering::Relaxed))
    }

    pub(crate) fn silent(&self) -> bool {
        self.t0.elapsed().as_millis() as u64
            > self.heard_ms.load(Ordering::Relaxed) + LEARNER_SILENCE.as_millis() as u64
    }

    /// Whether the actor has lost its learner: no liveliness token, or a learner silent
    /// for [`LEARNER_LOST`] (hung, or cut off by a partition Zenoh has not noticed yet).
    pub(crate) fn lost(&self) -> bool {
        !self.alive.load(Ordering::SeqCst)
            || self.t0.elapsed().as_millis() as u64
                > self.heard_ms.load(Ordering::Relaxed) + LEARNER_LOST.as_millis() as u64
    }
}

/// The interaction the flags ask for, for a learner training `algo`: FRE-CI is ACS-ACL
/// with CI frozen, and its UAVs never ask, whatever the flags say; where the flags said
/// nothing (`from_run`), a learner with CI makes them ask as its μ_CI says.
pub(crate) fn interaction_for(
    mut asked: interaction::InteractionOptions,
    from_run: bool,
    algo: &str,
    id: u32,
) -> interaction::InteractionOptions {
    if from_run && asked.ask == interaction::AskRule::Never && schema::CI_ALGOS.contains(&algo) {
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
pub(crate) fn step_weights(
    lockstep: Option<schema::Lockstep>,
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
    pub(crate) fn tally(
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
pub(crate) fn rollout_for(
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
pub(crate) fn draw_opponents(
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
pub(crate) struct Link<'a> {
    pub(crate) session: &'a zenoh::Session,
    pub(crate) keys: Keys,
    pub(crate) id: u32,
    /// The session reached the bus through a router when the actor started (a client);
    /// losing every router then means the link was cut ([`RouterLost`]).
    pub(crate) routed: bool,
}

impl Link<'_> {
    /// Publishes the actor's status; a failure is logged.
    pub(crate) fn status(&self, state: RoleState, detail: String) {
        publish_status(self.session, &self.keys, self.id, state, detail)
    }
}

/// Keeps simulated time at `pace` × wall time when a pace is set (every copy steps
/// together), for a person following a copy at the console.
pub(crate) struct Pacer {
    pub(crate) start: Instant,
    pub(crate) steps: u64,
    pub(crate) dt: f64,
    pub(crate) pace: Option<f64>,
}

impl Pacer {
    /// Refuses a pace that is not a finite number above 0.
    pub(crate) fn new(pace: Option<f64>, dt: f64) -> anyhow::Result<Pacer> {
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
    pub(crate) fn step(&mut self) {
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
pub(crate) struct CommanderLink {
    pub(crate) inbox: Arc<Inbox>,
    pub(crate) mu_ci: Arc<MuCi>,
    /// Learned asking: the D_CI records go to the learner.
    pub(crate) learned: bool,
    pub(crate) _answers: Option<zenoh::pubsub::Subscriber<()>>,
    pub(crate) _mu_ci: Option<zenoh::pubsub::Subscriber<()>>,
}

impl CommanderLink {
    /// Subscribes to what the rollout's interaction needs: answers when it asks at all,
    /// μ_CI's weights when it asks as μ_CI says.
    pub(crate) fn open(
        link: &Link,
        rollout: &Rollout,
        n_uav: usize,
    ) -> anyhow::Result<CommanderLink> {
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
    pub(crate) fn deliver(&self, rollout: &mut Rollout) {
        for i in self.inbox.take() {
            rollout.deliver(i);
        }
        if let Some(p) = self.mu_ci.newer_than(rollout.interaction.policy_version()) {
            rollout.interaction.set_policy(p);
        }
    }
}

/// What flow control may change while it holds the loop.
pub(crate) struct Held<'a> {
    pub(crate) credit: &'a mut Credit,
    pub(crate) turning: &'a mut Turning,
    pub(crate) pols: (&'a mut Arc<TeamPolicy>, &'a mut Arc<TeamPolicy>),
    pub(crate) summary: &'a mut ActorSummary,
}

/// Flow control: holds the loop while the learner's queue is over half full, this actor's
/// credit is spent, or the learner is silent or gone. A learner that is gone is waited for,
/// and its successor (a new incarnation) followed: its first weights are asked for, as on
/// joining. Fails with [`Suspended`] when the loop itself stopped turning for too long,
/// and with [`RouterLost`] when the session lost its router meanwhile.
pub(crate) fn hold_back(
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
pub(crate) fn end_episode(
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
                schema::encode_json(&m),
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

/// Moves to the newest weights the client holds, counting new UAV versions.
pub(crate) fn follow(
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
pub(crate) fn noise_episodes(
    lockstep: Option<schema::Lockstep>,
    (resumed, own): (u64, u64),
    learner: u64,
) -> u64 {
    match lockstep {
        Some(ls) => resumed + own * ls.actors as u64,
        None => learner,
    }
}
