//! The learner's inlet: what the bus callbacks do with transition batches and episode
//! reports before the training loop sees them. Decoding and validation happen here, on the
//! bus's threads; a bounded queue hands batches to the loop. A full queue drops the batch,
//! a message that fails to decode or validate is rejected, a gap in an actor's sequence
//! numbers is counted as lost: every one is a counter, none is silent, none stops training.
//!
//! An episode report counts only once its actor has delivered the steps of that episode
//! (episodes earned ≤ steps delivered ÷ the episode length, per actor): a report ahead of
//! its steps waits for them, and one that would wait beyond [`MAX_UNEARNED_PER_ACTOR`] is
//! refused as unearned, so reports alone cannot spend a run's episode budget.

use crate::checkpoint::Counters;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use usg_bus_schema::{self as bus, Metrics, Team, TransitionBatch};

/// Episode reports held for the loop at most; more are counted as rejected.
pub const MAX_PENDING_EPISODES: usize = 65_536;

/// Episode reports one actor may have waiting for their steps at most; beyond, a report is
/// refused as unearned. An actor's copies all end their episodes at once, so this is also
/// the most copies whose reports can wait together.
pub const MAX_UNEARNED_PER_ACTOR: usize = 1024;

/// `(agents, observation width, action width)` of one team's transitions.
pub type Shape = (usize, usize, usize);

/// The callbacks' side of the inlet. Cheap to share between callbacks (`Arc`).
pub struct Inlet {
    tx: SyncSender<TransitionBatch>,
    /// Each team's transition shape, by [`Team::index`]: a batch of another shape is
    /// rejected here, before it takes a slot of the queue.
    shapes: [Shape; 2],
    /// Each team's plausible ranges (None: any finite value), by [`Team::index`]: a batch
    /// outside them is refused before it takes a slot of the queue.
    plausible: [Option<bus::Plausible>; 2],
    /// Batches refused as implausible, by [`bus::Implausible::index`] (never reset: the
    /// run's totals).
    implausible: [AtomicU64; 4],
    /// Batches refused as implausible, by actor (at most [`MAX_ACTORS`] actors named).
    implausible_by_actor: Mutex<std::collections::BTreeMap<u32, u64>>,
    capacity: usize,
    queued: AtomicU64,
    /// [`batch_bytes`] of the batches in the queue, at most `max_bytes`.
    queued_bytes: AtomicU64,
    max_bytes: u64,
    dropped_batches: AtomicU64,
    dropped_steps: AtomicU64,
    rejected: AtomicU64,
    rejected_metrics: AtomicU64,
    lost_batches: AtomicU64,
    /// UAV steps queued since the last [`take_volition`](Inlet::take_volition): all, and
    /// those taken under a commander's intention.
    uav_steps: AtomicU64,
    commanded_steps: AtomicU64,
    /// The last sequence number seen from each actor and team.
    last_seq: Mutex<HashMap<(u32, Team), u64>>,
    episodes: Mutex<Vec<Metrics>>,
    /// Steps in one episode of one copy (None: reports count as they come, unearned).
    episode_steps: Option<u64>,
    /// What each actor has delivered and been credited for (at most [`MAX_ACTORS`]).
    earned: Mutex<Ledger>,
    /// Episode reports refused as unearned (never reset: the run's total).
    unearned: AtomicU64,
    /// Which process speaks for each actor id (at most [`MAX_ACTORS`]).
    speakers: Mutex<std::collections::BTreeMap<u32, Speaker>>,
    /// How long an actor id's process may be silent before another may take the id.
    speaker_silence: std::time::Duration,
    /// Batches refused because a second process spoke as an actor (the run's total).
    duplicates: AtomicU64,
    /// The actors' finished requests, for D_CI.
    ci_records: Mutex<Vec<bus::CiRecord>>,
    /// The actors whose liveliness tokens are up.
    alive: Mutex<std::collections::BTreeSet<u32>>,
    /// Batches settled per actor (taken, dropped, or rejected with the actor named): the
    /// actors' credit ([`bus::Flow::settled`]). At most [`MAX_ACTORS`] actors.
    settled: Mutex<std::collections::BTreeMap<u32, u64>>,
    /// Batches in the queue by actor (at most [`MAX_ACTORS`] actors): once the queue is
    /// half full, an actor holding its share of it has its next batch dropped, so that
    /// one actor, however fast or hostile, cannot crowd the others out.
    in_queue: Mutex<std::collections::BTreeMap<u32, u64>>,
    /// Batches dropped because their actor held its share of a half-full queue (the
    /// run's total; they count among the dropped batches too).
    over_share: AtomicU64,
}

/// The queue's bound in bytes of the batches it holds (their arrays as the learner holds
/// them): 256 MiB, some 270,000 steps of scenario 1, twenty times what 32 actors' credit
/// puts in flight. A batch that would take the queue past it is dropped and counted as
/// if the queue were full.
pub const MAX_QUEUE_BYTES: u64 = 256 << 20;

/// The bytes a batch's arrays take in memory.
pub fn batch_bytes(b: &TransitionBatch) -> u64 {
    let floats =
        b.obs.len() + b.act.len() + b.reward.len() + b.team_reward.len() + b.next_obs.len();
    (4 * floats + b.terminal.len() + std::mem::size_of::<bus::Volition>() * b.volition.len()) as u64
}

/// Actors whose credit the learner tracks at most; a batch of another is still taken,
/// and that actor falls back to its own resync (actor crate, `CREDIT_RESYNC`).
pub const MAX_ACTORS: usize = 4096;

/// How long the process that speaks for an actor id may be silent before another process
/// may take the id over (a restarted actor whose predecessor was killed: its liveliness
/// token can outlive it, twinned with the successor's). Longer than any gap between an
/// actor's batches, a real-time paced one's (50 steps of 0.1 s) included.
pub const SPEAKER_SILENCE: std::time::Duration = std::time::Duration::from_secs(30);

/// The process that speaks for an actor id: the nonce it attaches to its batches
/// ([`bus::speaker_of`]; None for a publisher that attaches none) and when it was heard.
struct Speaker {
    nonce: Option<u64>,
    heard: std::time::Instant,
}

/// Every actor's [`Earned`], and how many reports wait in all (at most
/// [`MAX_PENDING_EPISODES`]).
#[derive(Default)]
struct Ledger {
    actors: std::collections::BTreeMap<u32, Earned>,
    waiting: usize,
}

impl Ledger {
    /// `actor`'s entry, if it has one or there is room for one.
    fn actor(&mut self, actor: u32) -> Option<&mut Earned> {
        if !self.actors.contains_key(&actor) && self.actors.len() >= MAX_ACTORS {
            return None;
        }
        Some(self.actors.entry(actor).or_default())
    }
}

/// One actor's ledger of episodes: the steps it delivered (by [`Team::index`]), the
/// episodes credited for them, and the reports waiting for their steps. Both teams' steps
/// count: a team playing a frozen snapshot or the scripted evader sends none for that
/// copy, but in every episode at least one team learns and sends all of its steps.
#[derive(Default)]
struct Earned {
    steps: [u64; 2],
    credited: u64,
    waiting: std::collections::VecDeque<Metrics>,
}

impl Earned {
    /// The waiting reports that the delivered steps now pay for, oldest first.
    fn release(&mut self, episode_steps: u64) -> Vec<Metrics> {
        let paid = self.steps[0].saturating_add(self.steps[1]) / episode_steps.max(1);
        let mut out = Vec::new();
        while self.credited < paid
            && let Some(m) = self.waiting.pop_front()
        {
            self.credited += 1;
            out.push(m);
        }
        out
    }
}

/// Where the learner's inlet draws its lines: each team's plausible ranges (None: any
/// finite value, by [`Team::index`]) and the steps of one episode of one copy, which every
/// episode report must have been delivered (None: reports count as they come).
#[derive(Debug, Clone, Copy, Default)]
pub struct Bounds {
    pub plausible: [Option<bus::Plausible>; 2],
    pub episode_steps: Option<u32>,
    /// The queue's bound in bytes (None: [`MAX_QUEUE_BYTES`]).
    pub max_queue_bytes: Option<u64>,
}

impl Inlet {
    /// An inlet whose queue holds `capacity` batches of the teams' `shapes` (by
    /// [`Team::index`]), and the loop's end of that queue.
    pub fn new(capacity: usize, shapes: [Shape; 2]) -> (Arc<Inlet>, Receiver<TransitionBatch>) {
        Inlet::bounded(capacity, shapes, Bounds::default())
    }

    /// [`new`](Self::new), refusing batches outside each team's plausible ranges and
    /// counting episode reports only as their steps arrive ([`Bounds`]).
    pub fn bounded(
        capacity: usize,
        shapes: [Shape; 2],
        bounds: Bounds,
    ) -> (Arc<Inlet>, Receiver<TransitionBatch>) {
        let (tx, rx) = std::sync::mpsc::sync_channel(capacity);
        let inlet = Inlet {
            tx,
            shapes,
            plausible: bounds.plausible,
            implausible: Default::default(),
            implausible_by_actor: Mutex::new(Default::default()),
            capacity: capacity.max(1),
            queued: AtomicU64::new(0),
            queued_bytes: AtomicU64::new(0),
            max_bytes: bounds.max_queue_bytes.unwrap_or(MAX_QUEUE_BYTES),
            dropped_batches: AtomicU64::new(0),
            dropped_steps: AtomicU64::new(0),
            rejected: AtomicU64::new(0),
            rejected_metrics: AtomicU64::new(0),
            lost_batches: AtomicU64::new(0),
            uav_steps: AtomicU64::new(0),
            commanded_steps: AtomicU64::new(0),
            last_seq: Mutex::new(HashMap::new()),
            episodes: Mutex::new(Vec::new()),
            episode_steps: bounds.episode_steps.map(u64::from),
            earned: Mutex::new(Default::default()),
            unearned: AtomicU64::new(0),
            speakers: Mutex::new(Default::default()),
            speaker_silence: SPEAKER_SILENCE,
            duplicates: AtomicU64::new(0),
            ci_records: Mutex::new(Vec::new()),
            alive: Mutex::new(Default::default()),
            settled: Mutex::new(Default::default()),
            in_queue: Mutex::new(Default::default()),
            over_share: AtomicU64::new(0),
        };
        (Arc::new(inlet), rx)
    }

    /// A message on `team`'s transitions key of actor `from` (`None`: not an actor's key),
    /// from a publisher that attached no speaker nonce.
    pub fn on_transitions(&self, team: Team, from: Option<u32>, bytes: &[u8]) {
        self.on_transitions_from(team, from, None, bytes)
    }

    /// A message on `team`'s transitions key of actor `from`, whose publisher attached the
    /// nonce `speaker` (see [`bus::speaker_of`]): the first process heard for an actor id
    /// speaks for it until it is silent for [`SPEAKER_SILENCE`] or its liveliness token
    /// goes; a second process's batches meanwhile are refused, counted, and named.
    pub fn on_transitions_from(
        &self,
        team: Team,
        from: Option<u32>,
        speaker: Option<u64>,
        bytes: &[u8],
    ) {
        let want = self.shapes[team.index()];
        let batch = bus::decode_transitions(bytes)
            .and_then(|b| bus::speaks_for(from, b.actor_id).map(|()| b));
        match batch {
            Ok(b)
                if b.team == team
                    && (b.n_agents as usize, b.obs_dim as usize, b.act_dim as usize) != want =>
            {
                self.rejected.fetch_add(1, Ordering::Relaxed);
                self.settle(b.actor_id);
                tracing::warn!(
                    "rejected a {} batch from actor {} of (agents, obs, act) = {:?}: this \
                     learner's are {want:?} (another scenario?)",
                    team.as_str(),
                    b.actor_id,
                    (b.n_agents, b.obs_dim, b.act_dim)
                );
            }
            Ok(b) if b.team == team && self.refuse_implausible(&b) => {}
            Ok(b) if b.team == team && self.refuse_second_speaker(&b, speaker) => {}
            Ok(b) if b.team == team => {
                let steps = b.steps as u64;
                {
                    let mut seen = self.last_seq.lock().unwrap_or_else(|p| p.into_inner());
                    let key = (b.actor_id, b.team);
                    // A gap counts the batches between; any sequence number, u64::MAX
                    // included, is arithmetic that cannot overflow.
                    if let Some(&prev) = seen.get(&key)
                        && b.seq > prev.saturating_add(1)
                    {
                        self.lost_batches
                            .fetch_add(b.seq - prev - 1, Ordering::Relaxed);
                    }
                    // Bounded: beyond MAX_ACTORS actors' two teams, a new actor's gaps go
                    // uncounted.
                    if seen.contains_key(&key) || seen.len() < 2 * MAX_ACTORS {
                        let last = seen.entry(key).or_insert(b.seq);
                        *last = (*last).max(b.seq);
                    }
                }
                self.delivered(b.actor_id, team, steps);
                let commanded = b.commanded_steps() as u64;
                let actor = b.actor_id;
                let bytes = batch_bytes(&b);
                if !self.enter(actor, bytes) {
                    self.drop_batch(actor, steps);
                    return;
                }
                self.queued.fetch_add(1, Ordering::Relaxed);
                match self.tx.try_send(b) {
                    Ok(()) if team == Team::Uav => {
                        self.uav_steps.fetch_add(steps, Ordering::Relaxed);
                        self.commanded_steps.fetch_add(commanded, Ordering::Relaxed);
                    }
                    Ok(()) => {}
                    Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                        self.queued.fetch_sub(1, Ordering::Relaxed);
                        self.leave(actor, bytes);
                        self.drop_batch(actor, steps);
                    }
                }
            }
            Ok(b) => {
                self.rejected.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(
                    "rejected a {} batch on the {} transitions key",
                    b.team.as_str(),
                    team.as_str()
                );
            }
            Err(e) => {
                self.rejected.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(
                    "rejected a message on the {} transitions key: {e}",
                    team.as_str()
                );
            }
        }
    }

    /// Counts a batch of `actor` into the queue, unless the queue is half full or more and
    /// `actor` already holds its share of it: the capacity over the actors (those alive,
    /// or holding batches, whichever are more), at least one. A refusal is counted and
    /// the actor named (at the first and then at powers of two). A batch of `bytes` that
    /// would take the queue past its bound in bytes is refused too.
    fn enter(&self, actor: u32, bytes: u64) -> bool {
        let mut q = self.in_queue.lock().unwrap_or_else(|p| p.into_inner());
        if self
            .queued_bytes
            .load(Ordering::Relaxed)
            .saturating_add(bytes)
            > self.max_bytes
        {
            return false;
        }
        let held = q.get(&actor).copied().unwrap_or(0);
        if 2 * self.queued.load(Ordering::Relaxed) >= self.capacity as u64 {
            let holders = q.values().filter(|&&n| n > 0).count() + usize::from(held == 0);
            let share = (self.capacity / self.actors_alive().max(holders).max(1)).max(1);
            if held >= share as u64 {
                let n = self.over_share.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_power_of_two() {
                    tracing::warn!(
                        "dropped a batch of actor {actor}: it holds {held} of the queue's \
                         {} slots, its share while the queue is half full ({n} so dropped)",
                        self.capacity
                    );
                }
                return false;
            }
        }
        if q.contains_key(&actor) || q.len() < MAX_ACTORS {
            *q.entry(actor).or_insert(0) += 1;
        }
        self.queued_bytes.fetch_add(bytes, Ordering::Relaxed);
        true
    }

    /// A batch of `actor` with `steps` steps found no room: counted, its credit settled.
    fn drop_batch(&self, actor: u32, steps: u64) {
        self.dropped_batches.fetch_add(1, Ordering::Relaxed);
        self.dropped_steps.fetch_add(steps, Ordering::Relaxed);
        self.settle(actor);
    }

    /// A batch of `actor` and `bytes` left the queue (taken, or not queued after all).
    fn leave(&self, actor: u32, bytes: u64) {
        let mut q = self.in_queue.lock().unwrap_or_else(|p| p.into_inner());
        let _ = self
            .queued_bytes
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |n| {
                Some(n.saturating_sub(bytes))
            });
        if let Some(n) = q.get_mut(&actor) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                q.remove(&actor);
            }
        }
    }

    /// Batches dropped because their actor held its share of a half-full queue.
    pub fn over_share(&self) -> u64 {
        self.over_share.load(Ordering::Relaxed)
    }

    /// Whether `b` is outside its team's plausible ranges; if so it is counted (rejected,
    /// by reason and by actor), its actor's credit settled, and the actor named in a
    /// warning (the first refusal of each reason, then at powers of two).
    fn refuse_implausible(&self, b: &TransitionBatch) -> bool {
        let Some(p) = &self.plausible[b.team.index()] else {
            return false;
        };
        let Err((why, what)) = b.check_plausible(p) else {
            return false;
        };
        self.rejected.fetch_add(1, Ordering::Relaxed);
        let n = self.implausible[why.index()].fetch_add(1, Ordering::Relaxed) + 1;
        bump(&self.implausible_by_actor, b.actor_id);
        self.settle(b.actor_id);
        if n.is_power_of_two() {
            tracing::warn!(
                "refused an implausible {} batch from actor {} ({} refused for its {} so far): {what}",
                b.team.as_str(),
                b.actor_id,
                n,
                why.as_str()
            );
        }
        true
    }

    /// Whether `b` comes from a second process speaking as its actor; if so it is counted
    /// (rejected, and as a duplicate) and both processes named in a warning (the first
    /// refusal, then at powers of two). Its credit is not settled: it is not this actor's.
    fn refuse_second_speaker(&self, b: &TransitionBatch, speaker: Option<u64>) -> bool {
        let now = std::time::Instant::now();
        let owner = {
            let mut s = self.speakers.lock().unwrap_or_else(|p| p.into_inner());
            let full = s.len() >= MAX_ACTORS;
            let heard = Speaker {
                nonce: speaker,
                heard: now,
            };
            match s.get_mut(&b.actor_id) {
                // Another process, heard lately: the id is its.
                Some(o)
                    if o.nonce != speaker && now.duration_since(o.heard) < self.speaker_silence =>
                {
                    (o.nonce, now.duration_since(o.heard))
                }
                // The same process, or the id's silent one given up.
                Some(o) => {
                    *o = heard;
                    return false;
                }
                None if !full => {
                    s.insert(b.actor_id, heard);
                    return false;
                }
                None => return false,
            }
        };
        self.rejected.fetch_add(1, Ordering::Relaxed);
        let n = self.duplicates.fetch_add(1, Ordering::Relaxed) + 1;
        if n.is_power_of_two() {
            let name = |x: Option<u64>| x.map_or("none".to_string(), |x| format!("{x:016x}"));
            tracing::warn!(
                "refused a {} batch from a second process speaking as actor {} (speaker {}; \
                 actor {} is speaker {}, heard {:.1} s ago): two processes share this actor \
                 id ({n} batches refused so far)",
                b.team.as_str(),
                b.actor_id,
                name(speaker),
                b.actor_id,
                name(owner.0),
                owner.1.as_secs_f64()
            );
        }
        true
    }

    /// Batches refused because a second process spoke as an actor, so far.
    pub fn duplicates(&self) -> u64 {
        self.duplicates.load(Ordering::Relaxed)
    }

    /// Batches refused as implausible so far, by reason ([`bus::Implausible::ALL`] order).
    pub fn implausible(&self) -> [u64; 4] {
        std::array::from_fn(|k| self.implausible[k].load(Ordering::Relaxed))
    }

    /// Batches refused as implausible so far, by actor.
    pub fn implausible_by_actor(&self) -> std::collections::BTreeMap<u32, u64> {
        self.implausible_by_actor
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// An actor's liveliness token came up or went.
    pub fn on_actor_alive(&self, id: u32, up: bool) {
        let mut a = self.alive.lock().unwrap_or_else(|p| p.into_inner());
        if up {
            a.insert(id);
        } else {
            a.remove(&id);
            // Every process of this id has gone: the next to speak for it may.
            let mut s = self.speakers.lock().unwrap_or_else(|p| p.into_inner());
            s.remove(&id);
        }
    }

    /// How many actors are alive.
    pub fn actors_alive(&self) -> usize {
        self.alive.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// A message on actor `from`'s metrics key: episode reports are kept for the loop.
    pub fn on_actor_metrics(&self, from: Option<u32>, bytes: &[u8]) {
        let metrics = bus::decode_json::<Metrics>(bytes).and_then(|m| {
            if m.role != bus::Role::Actor {
                return Err(bus::DecodeError::Invalid(format!(
                    "a {}'s metrics on an actor's key",
                    m.role.as_str()
                )));
            }
            bus::speaks_for(from, m.id).map(|()| m)
        });
        match metrics {
            Ok(m) if m.episode_reward().is_some() => {
                if let Some(k) = m
                    .values
                    .keys()
                    .find(|k| !bus::EPISODE_VALUES.contains(&k.as_str()))
                {
                    self.rejected_metrics.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("dropped an episode report with an unknown value `{k}`");
                    return;
                }
                self.report(m);
            }
            Ok(_) => {}
            Err(e) => {
                self.rejected_metrics.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("dropped an actor metrics message: {e}");
            }
        }
    }

    /// `steps` of `team` from `actor` arrived (queued or dropped for a full queue: either
    /// way delivered); the reports they pay for go to the loop.
    fn delivered(&self, actor: u32, team: Team, steps: u64) {
        let Some(len) = self.episode_steps else {
            return;
        };
        let paid = {
            let mut l = self.earned.lock().unwrap_or_else(|p| p.into_inner());
            let Some(a) = l.actor(actor) else {
                return;
            };
            let s = &mut a.steps[team.index()];
            *s = s.saturating_add(steps);
            let paid = a.release(len);
            l.waiting -= paid.len();
            paid
        };
        self.to_loop(paid);
    }

    /// An episode report that decoded and validated: to the loop once its actor has
    /// delivered its steps, waiting for them until then.
    fn report(&self, m: Metrics) {
        let Some(len) = self.episode_steps else {
            return self.to_loop(vec![m]);
        };
        let actor = m.id;
        let paid = {
            let mut l = self.earned.lock().unwrap_or_else(|p| p.into_inner());
            if l.waiting >= MAX_PENDING_EPISODES {
                drop(l);
                return self.refuse_unearned(actor, "the learner holds as many reports as it may");
            }
            let Some(a) = l.actor(actor) else {
                drop(l);
                return self.refuse_unearned(actor, "too many actors to keep a ledger for");
            };
            if a.waiting.len() >= MAX_UNEARNED_PER_ACTOR {
                let why = format!(
                    "{} reports already wait for steps it has not delivered ({} UAV / {} \
                     UGV steps delivered, {} episodes credited, {len} steps each)",
                    a.waiting.len(),
                    a.steps[0],
                    a.steps[1],
                    a.credited
                );
                drop(l);
                return self.refuse_unearned(actor, &why);
            }
            a.waiting.push_back(m);
            let paid = a.release(len);
            l.waiting = l.waiting + 1 - paid.len();
            paid
        };
        self.to_loop(paid);
    }

    fn refuse_unearned(&self, actor: u32, why: &str) {
        self.rejected_metrics.fetch_add(1, Ordering::Relaxed);
        let n = self.unearned.fetch_add(1, Ordering::Relaxed) + 1;
        if n.is_power_of_two() {
            tracing::warn!(
                "refused an episode report from actor {actor} as unearned ({n} refused so \
                 far): {why}"
            );
        }
    }

    fn to_loop(&self, reports: Vec<Metrics>) {
        if reports.is_empty() {
            return;
        }
        let mut q = self.episodes.lock().unwrap_or_else(|p| p.into_inner());
        for m in reports {
            if q.len() < MAX_PENDING_EPISODES {
                q.push(m);
            } else {
                self.rejected_metrics.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Episode reports refused as unearned so far.
    pub fn unearned(&self) -> u64 {
        self.unearned.load(Ordering::Relaxed)
    }

    /// Episode reports waiting for their actors' steps now.
    #[cfg(test)]
    fn waiting(&self) -> usize {
        self.earned
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .waiting
    }

    /// A message on an actor's CI records key: the records are kept for the loop (at most
    /// [`MAX_PENDING_EPISODES`]; beyond, and a message that fails to decode, counted as
    /// rejected metrics).
    pub fn on_ci_records(&self, from: Option<u32>, bytes: &[u8]) {
        let records = bus::decode_json::<bus::CiRecords>(bytes)
            .and_then(|m| bus::speaks_for(from, m.actor_id).map(|()| m));
        match records {
            Ok(m) => {
                let mut q = self.ci_records.lock().unwrap_or_else(|p| p.into_inner());
                for r in m.records {
                    if q.len() < MAX_PENDING_EPISODES {
                        q.push(r);
                    } else {
                        self.rejected_metrics.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            Err(e) => {
                self.rejected_metrics.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("dropped a CI records message: {e}");
            }
        }
    }

    /// The CI records that arrived since the last call.
    pub fn take_ci_records(&self) -> Vec<bus::CiRecord> {
        std::mem::take(&mut *self.ci_records.lock().unwrap_or_else(|p| p.into_inner()))
    }

    /// The loop took batch `b` from the queue.
    pub fn took(&self, b: &TransitionBatch) {
        self.queued.fetch_sub(1, Ordering::Relaxed);
        self.leave(b.actor_id, batch_bytes(b));
        self.settle(b.actor_id);
    }

    fn settle(&self, actor: u32) {
        bump(&self.settled, actor);
    }

    /// Each actor's settled batches, for the flow control.
    pub fn settled(&self) -> std::collections::BTreeMap<u32, u64> {
        self.settled
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Each actor's credit, batches in flight: half the queue shared by the live actors,
    /// at least one.
    pub fn window(&self) -> u32 {
        let alive = self.actors_alive().max(1);
        ((self.capacity / 2) / alive).max(1) as u32
    }

    /// How full the queue is, 0 to 1 (the actors' flow control).
    pub fn fill(&self) -> f64 {
        self.queued.load(Ordering::Relaxed) as f64 / self.capacity as f64
    }

    /// The episode reports that arrived since the last call.
    pub fn take_episodes(&self) -> Vec<Metrics> {
        std::mem::take(&mut *self.episodes.lock().unwrap_or_else(|p| p.into_inner()))
    }

    /// UAV steps queued since the last call, and how many of them were taken under a
    /// commander's intention (the provenance TensorBoard shows as `volition/*`).
    pub fn take_volition(&self) -> (u64, u64) {
        (
            self.uav_steps.swap(0, Ordering::Relaxed),
            self.commanded_steps.swap(0, Ordering::Relaxed),
        )
    }

    /// Adds what the counters gained since the last call to `c`.
    pub fn sync(&self, c: &mut Counters) {
        // Saturating: a peer's sequence numbers can claim any number of lost batches.
        let take = |to: &mut u64, a: &AtomicU64| {
            *to = to.saturating_add(a.swap(0, Ordering::Relaxed));
        };
        take(&mut c.dropped_batches, &self.dropped_batches);
        take(&mut c.dropped_steps, &self.dropped_steps);
        take(&mut c.rejected, &self.rejected);
        take(&mut c.rejected_metrics, &self.rejected_metrics);
        take(&mut c.lost_batches, &self.lost_batches);
    }
}

/// Counts one for `actor` in a per-actor count of at most [`MAX_ACTORS`] actors (beyond,
/// a new actor is not counted).
fn bump(counts: &Mutex<std::collections::BTreeMap<u32, u64>>, actor: u32) {
    let mut c = counts.lock().unwrap_or_else(|p| p.into_inner());
    if c.contains_key(&actor) || c.len() < MAX_ACTORS {
        *c.entry(actor).or_insert(0) += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(team: Team, seq: u64, steps: u32) -> TransitionBatch {
        let (n, o, a) = (2usize, 3usize, 1usize);
        let s = steps as usize;
        TransitionBatch {
            team,
            actor_id: 7,
            policy_version: 1,
            seq,
            steps,
            n_agents: n as u16,
            obs_dim: o as u16,
            act_dim: a as u16,
            obs: vec![0.5; s * n * o],
            act: vec![0.1; s * n * a],
            reward: vec![1.0; s * n],
            team_reward: vec![2.0; s],
            next_obs: vec![0.5; s * n * o],
            terminal: vec![false; s],
            volition: vec![bus::Volition::Autonomous; s],
        }
    }

    #[test]
    fn counts_every_batch_it_does_not_queue() {
        let (inlet, rx) = Inlet::new(2, [(2, 3, 1); 2]);
        let enc = |b: TransitionBatch| bus::encode_bulk(&bus::Bulk::Transitions(b));
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Uav, 0, 5)));
        // A gap of two sequence numbers: two batches lost.
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Uav, 3, 5)));
        // The queue (2) is full now: dropped, with its steps.
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Uav, 4, 6)));
        // A UGV batch on the UAV key, and garbage: rejected.
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Ugv, 0, 5)));
        inlet.on_transitions(Team::Uav, Some(7), b"USGb garbage");
        let mut bad = batch(Team::Ugv, 0, 2);
        bad.obs[0] = f32::NAN;
        inlet.on_transitions(Team::Ugv, Some(7), &enc(bad));
        assert_eq!(inlet.fill(), 1.0);
        let mut c = Counters::default();
        inlet.sync(&mut c);
        assert_eq!(
            (
                c.lost_batches,
                c.dropped_batches,
                c.dropped_steps,
                c.rejected
            ),
            (2, 1, 6, 3)
        );
        let b = rx.try_recv().unwrap();
        assert_eq!(b.seq, 0);
        inlet.took(&b);
        assert_eq!(inlet.fill(), 0.5);
        // The actor's batches settled: the one taken and the one dropped.
        assert_eq!(inlet.settled()[&7], 2);
        // Synced counters start again from zero.
        inlet.sync(&mut c);
        assert_eq!(c.rejected, 3);
    }

    /// Once the queue is half full, an actor that holds its share of it (the capacity
    /// over the actors) has its next batch dropped and counted, while another actor's
    /// still gets in; a taken batch gives its actor room again.
    #[test]
    fn no_actor_crowds_the_others_out_of_a_half_full_queue() {
        let (inlet, rx) = Inlet::new(8, [(2, 3, 1); 2]);
        let enc = |actor: u32, seq: u64| {
            let mut b = batch(Team::Uav, seq, 5);
            b.actor_id = actor;
            bus::encode_bulk(&bus::Bulk::Transitions(b))
        };
        inlet.on_actor_alive(1, true);
        inlet.on_actor_alive(2, true);
        // Actor 1 alone: up to half the queue, then its share of two live actors (4).
        for seq in 0..6 {
            inlet.on_transitions(Team::Uav, Some(1), &enc(1, seq));
        }
        assert_eq!(inlet.fill(), 0.5, "actor 1 holds 4 of 8 slots, its share");
        assert_eq!(inlet.over_share(), 2);
        inlet.on_transitions(Team::Uav, Some(2), &enc(2, 0));
        assert_eq!(inlet.fill(), 5.0 / 8.0, "actor 2's batch got in");
        let mut c = Counters::default();
        inlet.sync(&mut c);
        assert_eq!((c.dropped_batches, c.dropped_steps), (2, 10));
        assert_eq!(
            inlet.settled()[&1],
            2,
            "the dropped batches settle actor 1's credit"
        );
        // Actor 1's batch taken: it has room for one more, not two.
        let b = rx.try_recv().unwrap();
        assert_eq!(b.actor_id, 1);
        inlet.took(&b);
        inlet.on_transitions(Team::Uav, Some(1), &enc(1, 6));
        inlet.on_transitions(Team::Uav, Some(1), &enc(1, 7));
        assert_eq!(inlet.fill(), 5.0 / 8.0);
        assert_eq!(inlet.over_share(), 3);
        // Bounded in bytes too: the five batches held, and none when they are all taken.
        let held = 5 * batch_bytes(&batch(Team::Uav, 0, 5));
        assert_eq!(inlet.queued_bytes.load(Ordering::Relaxed), held);
        while let Ok(b) = rx.try_recv() {
            inlet.took(&b);
        }
        assert_eq!(
            (inlet.fill(), inlet.queued_bytes.load(Ordering::Relaxed)),
            (0.0, 0)
        );
    }

    /// A batch that would take the queue past its bound in bytes is dropped and counted,
    /// whatever its count of batches.
    #[test]
    fn the_queue_is_bounded_in_bytes() {
        let steps = 100;
        let one = batch_bytes(&batch(Team::Uav, 0, steps));
        assert!(one > 100 * 4 * 17, "{one}: 17 floats a step at least");
        let bounds = Bounds {
            max_queue_bytes: Some(3 * one + one / 2),
            ..Bounds::default()
        };
        let (inlet, rx) = Inlet::bounded(64, [(2, 3, 1); 2], bounds);
        let enc = |seq| bus::encode_bulk(&bus::Bulk::Transitions(batch(Team::Uav, seq, steps)));
        for seq in 0..4 {
            inlet.on_transitions(Team::Uav, Some(7), &enc(seq));
        }
        assert_eq!(
            inlet.fill(),
            3.0 / 64.0,
            "three batches fit, the fourth does not"
        );
        let mut c = Counters::default();
        inlet.sync(&mut c);
        assert_eq!((c.dropped_batches, c.dropped_steps), (1, steps as u64));
        let b = rx.try_recv().unwrap();
        inlet.took(&b);
        inlet.on_transitions(Team::Uav, Some(7), &enc(4));
        assert_eq!(inlet.fill(), 3.0 / 64.0, "room again once one was taken");
    }

    #[test]
    fn a_batch_of_another_shape_is_rejected_before_it_takes_a_queue_slot() {
        let (inlet, rx) = Inlet::new(1, [(2, 3, 1), (2, 4, 1)]);
        let enc = |b: TransitionBatch| bus::encode_bulk(&bus::Bulk::Transitions(b));
        // The UGVs' observations are 4 wide here: a batch 3 wide is another scenario's.
        inlet.on_transitions(Team::Ugv, Some(7), &enc(batch(Team::Ugv, 0, 5)));
        assert_eq!(
            inlet.fill(),
            0.0,
            "the wrong-shape batch took the queue's one slot"
        );
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Uav, 0, 5)));
        assert_eq!(inlet.fill(), 1.0);
        let mut c = Counters::default();
        inlet.sync(&mut c);
        assert_eq!((c.rejected, c.dropped_batches), (1, 0));
        assert_eq!(rx.try_recv().unwrap().team, Team::Uav);
    }

    #[test]
    fn sequence_numbers_at_the_ends_of_u64_are_counted_not_panicked_on() {
        let (inlet, _rx) = Inlet::new(8, [(2, 3, 1); 2]);
        let enc = |b: TransitionBatch| bus::encode_bulk(&bus::Bulk::Transitions(b));
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Uav, u64::MAX, 1)));
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Uav, u64::MAX, 1)));
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Uav, 0, 1)));
        inlet.on_transitions(Team::Ugv, Some(7), &enc(batch(Team::Ugv, 0, 1)));
        inlet.on_transitions(Team::Ugv, Some(7), &enc(batch(Team::Ugv, u64::MAX, 1)));
        let mut c = Counters::default();
        inlet.sync(&mut c);
        // Only the UGVs' jump from 0 to u64::MAX is a gap: u64::MAX - 1 batches between.
        assert_eq!(c.lost_batches, u64::MAX - 1);
        assert_eq!(inlet.fill(), 5.0 / 8.0, "every batch is queued");
    }

    #[test]
    fn counts_the_uav_steps_taken_under_an_intention() {
        let (inlet, _rx) = Inlet::new(8, [(2, 3, 1); 2]);
        let enc = |b: TransitionBatch| bus::encode_bulk(&bus::Bulk::Transitions(b));
        let mut b = batch(Team::Uav, 0, 4);
        b.volition[1] = bus::Volition::Commanded {
            source: bus::Source::Oracle,
            request: 3,
        };
        b.volition[2] = b.volition[1];
        inlet.on_transitions(Team::Uav, Some(7), &enc(b));
        inlet.on_transitions(Team::Ugv, Some(7), &enc(batch(Team::Ugv, 0, 4)));
        assert_eq!(inlet.take_volition(), (4, 2));
        assert_eq!(inlet.take_volition(), (0, 0));
        // A tag per step, or the batch is refused.
        let mut bad = batch(Team::Uav, 1, 4);
        bad.volition.pop();
        inlet.on_transitions(Team::Uav, Some(7), &enc(bad));
        // Actor 7's batch on actor 3's key is refused before it is counted or queued.
        inlet.on_transitions(Team::Uav, Some(3), &enc(batch(Team::Uav, 2, 4)));
        inlet.on_transitions(Team::Uav, None, &enc(batch(Team::Uav, 3, 4)));
        assert_eq!(inlet.take_volition(), (0, 0));
        let mut c = Counters::default();
        inlet.sync(&mut c);
        assert_eq!(c.rejected, 3);
    }

    /// A well-formed batch outside the game's ranges (an action of 5, a reward of 1e9, an
    /// observation of 40, too many steps) is refused before the queue, counted by reason
    /// and by actor, and settles its actor's credit; one inside them is taken.
    #[test]
    fn an_implausible_batch_is_refused_by_reason_and_actor() {
        let p = bus::Plausible {
            max_steps: 64,
            obs: 1.0,
            act: 1.0,
            reward: 100.0,
        };
        let bounds = Bounds {
            plausible: [Some(p); 2],
            episode_steps: None,
            max_queue_bytes: None,
        };
        let (inlet, rx) = Inlet::bounded(8, [(2, 3, 1); 2], bounds);
        let enc = |b: &TransitionBatch| bus::encode_bulk(&bus::Bulk::Transitions(b.clone()));
        inlet.on_transitions(Team::Uav, Some(7), &enc(&batch(Team::Uav, 0, 4)));
        assert!(rx.try_recv().is_ok(), "a plausible batch was not taken");
        let mut bad = Vec::new();
        let mut b = batch(Team::Uav, 1, 4);
        b.act[3] = 5.0;
        bad.push(b);
        let mut b = batch(Team::Uav, 2, 4);
        b.team_reward[0] = 1e9;
        bad.push(b);
        let mut b = batch(Team::Uav, 3, 4);
        b.next_obs[7] = -40.0;
        bad.push(b);
        bad.push(batch(Team::Uav, 4, 65));
        for b in &bad {
            inlet.on_transitions(Team::Uav, Some(7), &enc(b));
        }
        assert!(
            rx.try_recv().is_err(),
            "an implausible batch reached the queue"
        );
        assert_eq!(inlet.implausible(), [1, 1, 1, 1]);
        assert_eq!(inlet.implausible_by_actor().get(&7), Some(&4));
        let mut c = Counters::default();
        inlet.sync(&mut c);
        assert_eq!(c.rejected, 4);
        // Every refused batch settles the actor's credit, as the one taken will.
        assert_eq!(inlet.settled().get(&7), Some(&4));
    }

    #[test]
    fn keeps_episode_reports_and_rejects_bad_ones() {
        let (inlet, _rx) = Inlet::new(1, [(2, 3, 1); 2]);
        let mut m = Metrics {
            schema_version: bus::SCHEMA_VERSION,
            role: bus::Role::Actor,
            id: 1,
            step: 10,
            values: Default::default(),
        };
        inlet.on_actor_metrics(Some(1), &bus::encode_json(&m));
        m.values.insert(bus::EPISODE_REWARD.into(), 3.0);
        inlet.on_actor_metrics(Some(1), &bus::encode_json(&m));
        inlet.on_actor_metrics(Some(1), b"{\"schema_version\": 99}");
        inlet.on_actor_metrics(Some(1), b"not json");
        // A report with a value of no known name would make a TensorBoard tag of it.
        let mut odd = m.clone();
        odd.values.insert("made_up_1".into(), 1.0);
        inlet.on_actor_metrics(Some(1), &bus::encode_json(&odd));
        // Actor 1's report on actor 2's key, or on a key of no actor, speaks for another.
        inlet.on_actor_metrics(Some(2), &bus::encode_json(&m));
        inlet.on_actor_metrics(None, &bus::encode_json(&m));
        assert_eq!(inlet.take_episodes(), vec![m]);
        assert!(inlet.take_episodes().is_empty());
        let mut c = Counters::default();
        inlet.sync(&mut c);
        assert_eq!(c.rejected_metrics, 5);
    }

    /// Episode reports count only as their actor's steps arrive: ahead of them they wait,
    /// beyond [`MAX_UNEARNED_PER_ACTOR`] waiting they are refused, and one actor's steps
    /// never pay for another's reports.
    #[test]
    fn an_episode_counts_only_once_its_steps_are_delivered() {
        let bounds = Bounds {
            plausible: [None; 2],
            episode_steps: Some(10),
            max_queue_bytes: None,
        };
        let (inlet, _rx) = Inlet::bounded(64, [(2, 3, 1); 2], bounds);
        let enc = |b: TransitionBatch| bus::encode_bulk(&bus::Bulk::Transitions(b));
        let report = |id: u32, step: u64| {
            let mut m = Metrics {
                schema_version: bus::SCHEMA_VERSION,
                role: bus::Role::Actor,
                id,
                step,
                values: Default::default(),
            };
            m.values.insert(bus::EPISODE_REWARD.into(), 1.0);
            bus::encode_json(&m)
        };
        for k in 0..3 {
            inlet.on_actor_metrics(Some(7), &report(7, k));
        }
        assert!(
            inlet.take_episodes().is_empty(),
            "reports counted before any step"
        );
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Uav, 0, 5)));
        assert!(
            inlet.take_episodes().is_empty(),
            "half an episode paid for a report"
        );
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Uav, 1, 5)));
        assert_eq!(inlet.take_episodes().len(), 1);
        // A batch refused (another shape's) pays nothing; the teams' steps add up.
        let mut wide = batch(Team::Ugv, 0, 40);
        wide.obs_dim = 4;
        inlet.on_transitions(Team::Ugv, Some(7), &enc(wide));
        assert!(inlet.take_episodes().is_empty());
        inlet.on_transitions(Team::Ugv, Some(7), &enc(batch(Team::Ugv, 1, 15)));
        assert_eq!(
            inlet.take_episodes().len(),
            1,
            "25 steps pay for two episodes"
        );
        assert_eq!(inlet.waiting(), 1);
        // Actor 3's report is not paid by actor 7's steps.
        inlet.on_actor_metrics(Some(3), &report(3, 0));
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Uav, 2, 5)));
        let paid = inlet.take_episodes();
        assert_eq!(paid.len(), 1);
        assert_eq!(
            (paid[0].id, paid[0].step),
            (7, 2),
            "not the oldest waiting report"
        );
        // A flood of reports: MAX_UNEARNED_PER_ACTOR wait, the rest are refused, counted.
        for k in 0..MAX_UNEARNED_PER_ACTOR as u64 + 5 {
            inlet.on_actor_metrics(Some(7), &report(7, 100 + k));
        }
        assert_eq!(inlet.waiting(), MAX_UNEARNED_PER_ACTOR + 1);
        assert_eq!(inlet.unearned(), 5);
        let mut c = Counters::default();
        inlet.sync(&mut c);
        assert_eq!(c.rejected, 1);
        assert_eq!(c.rejected_metrics, 5);
        assert!(inlet.take_episodes().is_empty());
        // Steps delivered later pay for what waits, one episode per 10 steps.
        inlet.on_transitions(Team::Uav, Some(7), &enc(batch(Team::Uav, 3, 30)));
        assert_eq!(inlet.take_episodes().len(), 3);
    }

    /// Two processes under one actor id: the first heard speaks for it, the second's
    /// batches are refused and counted (its credit untouched) until the first is silent
    /// for the speaker silence or its liveliness token goes; then the id is free again.
    #[test]
    fn a_second_process_under_one_actor_id_is_refused_until_the_first_is_gone() {
        let (inlet, rx) = Inlet::new(64, [(2, 3, 1); 2]);
        let enc = |b: TransitionBatch| bus::encode_bulk(&bus::Bulk::Transitions(b));
        let (first, second) = (Some(0xa1), Some(0xb2));
        inlet.on_actor_alive(7, true);
        inlet.on_transitions_from(Team::Uav, Some(7), first, &enc(batch(Team::Uav, 0, 5)));
        inlet.on_transitions_from(Team::Uav, Some(7), second, &enc(batch(Team::Uav, 0, 5)));
        inlet.on_transitions_from(Team::Ugv, Some(7), None, &enc(batch(Team::Ugv, 0, 5)));
        inlet.on_transitions_from(Team::Uav, Some(7), first, &enc(batch(Team::Uav, 1, 5)));
        // Another actor id is another speaker's to take.
        let eight = TransitionBatch {
            actor_id: 8,
            ..batch(Team::Uav, 0, 5)
        };
        inlet.on_transitions_from(Team::Uav, Some(8), second, &enc(eight));
        assert_eq!(inlet.duplicates(), 2);
        let mut c = Counters::default();
        inlet.sync(&mut c);
        assert_eq!(c.rejected, 2);
        let taken: Vec<(u32, u64)> = rx.try_iter().map(|b| (b.actor_id, b.seq)).collect();
        assert_eq!(taken, vec![(7, 0), (7, 1), (8, 0)]);
        // Nothing taken yet (the loop settles as it takes): the refused settled nothing.
        assert_eq!(
            inlet.settled().get(&7),
            None,
            "refused batches settled credit"
        );
        // Its token gone, the id is free: the next process to speak takes it.
        inlet.on_actor_alive(7, false);
        inlet.on_transitions_from(Team::Uav, Some(7), second, &enc(batch(Team::Uav, 0, 5)));
        inlet.on_transitions_from(Team::Uav, Some(7), first, &enc(batch(Team::Uav, 2, 5)));
        assert_eq!(inlet.duplicates(), 3, "the first, back, is now the second");
        assert_eq!(rx.try_iter().count(), 1);
    }

    /// A speaker silent for longer than the speaker silence gives its id up.
    #[test]
    fn a_silent_speaker_gives_its_actor_id_up() {
        let (inlet, rx) = Inlet::new(64, [(2, 3, 1); 2]);
        let silence = std::time::Duration::from_millis(200);
        let inlet = Inlet {
            speaker_silence: silence,
            ..Arc::into_inner(inlet).unwrap()
        };
        let enc = |b: TransitionBatch| bus::encode_bulk(&bus::Bulk::Transitions(b));
        inlet.on_transitions_from(Team::Uav, Some(7), Some(1), &enc(batch(Team::Uav, 0, 5)));
        std::thread::sleep(silence + std::time::Duration::from_millis(100));
        inlet.on_transitions_from(Team::Uav, Some(7), Some(2), &enc(batch(Team::Uav, 0, 5)));
        assert_eq!(inlet.duplicates(), 0, "the silent speaker kept its id");
        inlet.on_transitions_from(Team::Uav, Some(7), Some(1), &enc(batch(Team::Uav, 1, 5)));
        assert_eq!(
            inlet.duplicates(),
            1,
            "the id went back to the silent speaker"
        );
        assert_eq!(rx.try_iter().count(), 2);
    }
}
