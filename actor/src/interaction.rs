//! The actor's side of the commander in the loop, without a bus: when each simulator copy
//! asks (a situation report, with the copy's ground truth for an oracle commander), what
//! happens to an answer that comes back (held until it applies, folded into the group's
//! intel, or counted as late, expired or refused), and the counts a run reports.
//!
//! A copy has at most one open request; a request that no answer meets within
//! `answer_timeout_s` of simulated time is given up and counted as unanswered, so an absent
//! or slow commander costs nothing but the counts: the copies never wait for it.

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use usg_bus_schema::{CI_FEATURES, CiRecord, GroundTruth, Intention, Requester, SituationReport};
use usg_commander::{CopyId, NotApplied, apply, report, truth};
use usg_policy::CiPolicy;
use usg_sim::World;
use usg_sim::rng::Rng;
use usg_sim::world::{OBS_DISTANCE_SCALE, OBS_MEMORY_S};

/// When a copy's group asks its commander.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AskRule {
    /// Never: the group plays autonomously (the baselines).
    Never,
    /// On a fixed schedule: every this many simulated seconds, once the last request is
    /// closed, with every UAV as a requester of intensity 1.
    Every { seconds: f64 },
    /// As the interaction strategy μ_CI says (the learner's, over the bus): every this many
    /// simulated seconds, while no request is open and no intention holds, each UAV whose
    /// value of asking exceeds the request cost asks; where none does, all ask with the
    /// rule's exploration probability. Until μ_CI's first weights arrive
    /// ([`Interaction::set_policy`]) every decision asks, with every UAV.
    Learned { every_s: f64 },
}

/// How an actor talks to its commander.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InteractionOptions {
    /// When to ask. Default: never.
    pub ask: AskRule,
    /// Publish each report's ground truth for an oracle commander. Default false: a human
    /// commander never gets it.
    pub oracle_truth: bool,
    /// Simulated seconds after which an unanswered request is given up, > 0. Default 10 s.
    pub answer_timeout_s: f64,
}

impl Default for InteractionOptions {
    fn default() -> Self {
        InteractionOptions {
            ask: AskRule::Never,
            oracle_truth: false,
            answer_timeout_s: 10.0,
        }
    }
}

impl InteractionOptions {
    pub fn validate(&self) -> Result<(), String> {
        if let AskRule::Every { seconds } | AskRule::Learned { every_s: seconds } = self.ask
            && !(seconds.is_finite() && seconds > 0.0)
        {
            return Err(format!(
                "the ask interval is {seconds} s: it must be a finite number > 0"
            ));
        }
        if !(self.answer_timeout_s.is_finite() && self.answer_timeout_s > 0.0) {
            return Err(format!(
                "answer_timeout_s is {}: it must be a finite number > 0 (s)",
                self.answer_timeout_s
            ));
        }
        Ok(())
    }
}

/// What the interactions of an actor (or of one episode) came to.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct InteractionCounts {
    /// Reports sent.
    pub requests: u64,
    /// Answers received that belonged to an open request.
    pub answers: u64,
    /// Answers folded into a copy.
    pub applied: u64,
    /// Requests given up unanswered (`answer_timeout_s`), or still open when the episode
    /// ended.
    pub unanswered: u64,
    /// Answers that came for no open request (another episode, a request given up, a
    /// repeat), expired before they could apply, or named vehicles the copy lacks.
    pub dropped: u64,
    /// UGV beliefs an answer replaced.
    pub told: u64,
    /// Sums over the replaced beliefs of the distance to the UGV's true position before
    /// and after, metres (before: only where the group had a belief; `told_known` counts
    /// those, and `error_after_known` is the after sum over the same beliefs, so that
    /// before and after compare like with like).
    pub error_before: f64,
    pub error_after: f64,
    pub error_after_known: f64,
    pub told_known: u64,
    /// Sum of simulated seconds from report to the answer applying.
    pub latency_s: f64,
    /// UAV decisions whether to ask (one per UAV at each decision point of a copy) and
    /// how many of them asked, by [`Situation`] and by third of the episode: where a
    /// learned strategy asks differs from a fixed schedule, which asks at every one.
    pub decisions: [u64; Situation::COUNT],
    pub asked: [u64; Situation::COUNT],
    pub decisions_by_third: [u64; 3],
    pub asked_by_third: [u64; 3],
}

/// What a UAV knew when it decided whether to ask, from its μ_CI inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Situation {
    /// The group has never seen a UGV.
    NoneSeen,
    /// UGVs seen before, none detected now.
    SeenBefore,
    /// A UGV detected now, this UAV holding none.
    Detected,
    /// This UAV holds a UGV within the lock radius.
    Holding,
}

impl Situation {
    pub const COUNT: usize = 4;
    pub const ALL: [Situation; 4] = [
        Situation::NoneSeen,
        Situation::SeenBefore,
        Situation::Detected,
        Situation::Holding,
    ];

    /// The situation of μ_CI inputs `x` ([`ci_features`]).
    pub fn of(x: &[f32; CI_FEATURES]) -> Situation {
        if x[4] > 0.5 {
            Situation::Holding
        } else if x[3] > 0.0 {
            Situation::Detected
        } else if x[2] >= 1.0 {
            Situation::NoneSeen
        } else {
            Situation::SeenBefore
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Situation::NoneSeen => "none_seen",
            Situation::SeenBefore => "seen_before",
            Situation::Detected => "detected",
            Situation::Holding => "holding",
        }
    }
}

impl InteractionCounts {
    pub fn add(&mut self, o: &InteractionCounts) {
        self.requests += o.requests;
        self.answers += o.answers;
        self.applied += o.applied;
        self.unanswered += o.unanswered;
        self.dropped += o.dropped;
        self.told += o.told;
        self.error_before += o.error_before;
        self.error_after += o.error_after;
        self.error_after_known += o.error_after_known;
        self.told_known += o.told_known;
        self.latency_s += o.latency_s;
        for k in 0..Situation::COUNT {
            self.decisions[k] += o.decisions[k];
            self.asked[k] += o.asked[k];
        }
        for k in 0..3 {
            self.decisions_by_third[k] += o.decisions_by_third[k];
            self.asked_by_third[k] += o.asked_by_third[k];
        }
    }

    /// The fraction of UAV decisions that asked, by situation ([`Situation::ALL`]'s
    /// order) and by third of the episode; `None` where no decision was made.
    pub fn ask_rates(&self) -> ([Option<f64>; Situation::COUNT], [Option<f64>; 3]) {
        let rate = |a: u64, d: u64| (d > 0).then(|| a as f64 / d as f64);
        (
            std::array::from_fn(|k| rate(self.asked[k], self.decisions[k])),
            std::array::from_fn(|k| rate(self.asked_by_third[k], self.decisions_by_third[k])),
        )
    }

    /// The counts as episode metrics, `ci_*`.
    pub fn metrics(&self) -> Vec<(String, f64)> {
        let mut v = vec![
            ("ci_requests".into(), self.requests as f64),
            ("ci_answers".into(), self.answers as f64),
            ("ci_applied".into(), self.applied as f64),
            ("ci_unanswered".into(), self.unanswered as f64),
            ("ci_dropped".into(), self.dropped as f64),
            ("ci_told".into(), self.told as f64),
        ];
        if self.told_known > 0 {
            let n = self.told_known as f64;
            v.push(("ci_error_before_m".into(), self.error_before / n));
            v.push(("ci_error_after_known_m".into(), self.error_after_known / n));
        }
        if self.told > 0 {
            v.push((
                "ci_error_after_m".into(),
                self.error_after / self.told as f64,
            ));
        }
        if self.applied > 0 {
            v.push(("ci_latency_s".into(), self.latency_s / self.applied as f64));
        }
        v
    }
}

/// One copy's open request and the answers held for it.
#[derive(Debug, Default)]
struct CopyState {
    /// `(request, episode, t asked)`.
    open: Option<(u64, u64, f64)>,
    /// An answer to the open request, held until its `issued` time, with when it was
    /// asked for.
    held: Option<(Intention, f64)>,
    /// When the last request was closed (answered or given up), simulated seconds.
    closed_at: Option<f64>,
    /// The combat intention in force, until its `valid_until`.
    intention: Option<Intention>,
    /// When the last answer applied, simulated seconds.
    answered_at: Option<f64>,
    /// The record for D_CI of the open request (or of its answer waiting to apply).
    asking: Option<CiRecord>,
    /// The record of the intention in force, whose window it sums.
    record: Option<CiRecord>,
    episode: InteractionCounts,
}

/// Every copy's interactions.
pub struct Interaction {
    pub opts: InteractionOptions,
    actor_id: u32,
    next_request: u64,
    copies: Vec<CopyState>,
    /// Answers off the bus, not yet sorted to their copies.
    inbox: VecDeque<Intention>,
    /// Over the actor's life.
    pub total: InteractionCounts,
    /// μ_CI, for [`AskRule::Learned`].
    policy: Option<CiPolicy>,
    rng: Rng,
    /// Finished records, for the learner's D_CI.
    finished: Vec<CiRecord>,
}

/// What to publish for one request.
pub struct Outgoing {
    pub report: SituationReport,
    pub truth: Option<GroundTruth>,
}

impl Interaction {
    pub fn new(opts: InteractionOptions, actor_id: u32, copies: usize) -> Interaction {
        Interaction {
            opts,
            actor_id,
            next_request: 0,
            copies: (0..copies).map(|_| CopyState::default()).collect(),
            inbox: VecDeque::new(),
            total: InteractionCounts::default(),
            policy: None,
            rng: Rng::new(actor_id as u64, 0xa5c),
            finished: Vec::new(),
        }
    }

    /// The newest μ_CI from the learner, for [`AskRule::Learned`].
    pub fn set_policy(&mut self, p: CiPolicy) {
        self.policy = Some(p);
    }

    /// The version of μ_CI in use, if any.
    pub fn policy_version(&self) -> Option<u64> {
        self.policy.as_ref().map(|p| p.version)
    }

    /// The records finished since the last call, for the learner.
    pub fn take_records(&mut self) -> Vec<CiRecord> {
        std::mem::take(&mut self.finished)
    }

    /// Whether the copies ever ask.
    pub fn active(&self) -> bool {
        self.opts.ask != AskRule::Never
    }

    /// An answer that came over the bus.
    pub fn deliver(&mut self, i: Intention) {
        self.inbox.push_back(i);
    }

    /// Before the policies act: sorts the answers that came in to their copies, applies
    /// those now due, gives up requests open too long and drops intentions past their time.
    pub fn before_step(&mut self, worlds: &mut [World]) {
        while let Some(i) = self.inbox.pop_front() {
            let k = i.env as usize;
            let open = self.copies.get(k).and_then(|c| c.open);
            let c = match self.copies.get_mut(k) {
                Some(c)
                    if i.actor_id == self.actor_id
                        && open.is_some_and(|(r, e, _)| r == i.request && e == i.episode) =>
                {
                    c
                }
                _ => {
                    self.count(k, |n| n.dropped += 1);
                    continue;
                }
            };
            let asked = open.map_or(0.0, |(_, _, t)| t);
            c.open = None;
            c.held = Some((i, asked));
            c.episode.answers += 1;
            self.total.answers += 1;
        }
        let timeout = self.opts.answer_timeout_s;
        for (k, w) in worlds.iter_mut().enumerate() {
            let Some(c) = self.copies.get_mut(k) else {
                continue;
            };
            let now = w.time();
            if let Some((i, asked)) = c.held.take() {
                match apply(w, &i) {
                    Ok(a) => {
                        let mut n = InteractionCounts {
                            applied: 1,
                            told: a.told.len() as u64,
                            latency_s: now - asked,
                            ..Default::default()
                        };
                        let sc = w.scenario();
                        let half_diagonal =
                            0.5 * (sc.arena.width.powi(2) + sc.arena.height.powi(2)).sqrt();
                        let mut gain = 0.0;
                        for (_, before, after) in &a.error {
                            if let Some(b) = before {
                                n.error_before += b;
                                n.error_after_known += after;
                                n.told_known += 1;
                            }
                            n.error_after += after;
                            gain += before.unwrap_or(half_diagonal) - after;
                        }
                        c.episode.add(&n);
                        self.total.add(&n);
                        c.closed_at = Some(now);
                        c.answered_at = Some(now);
                        // A new intention ends the window of the one it replaces.
                        if let Some(r) = c.record.take() {
                            self.finished.push(r);
                        }
                        c.record = c.asking.take().map(|mut r| {
                            r.answered = true;
                            r.info_gain_m = gain;
                            r
                        });
                        c.intention = Some(i);
                    }
                    Err(NotApplied::NotYet { .. }) => c.held = Some((i, asked)),
                    Err(e) => {
                        tracing::debug!("actor {} env {k}: answer dropped: {e}", self.actor_id);
                        c.episode.dropped += 1;
                        self.total.dropped += 1;
                        c.closed_at = Some(now);
                        if let Some(r) = c.asking.take() {
                            self.finished.push(r);
                        }
                    }
                }
            }
            if let Some((_, _, t)) = c.open
                && now - t > timeout
            {
                c.open = None;
                c.closed_at = Some(now);
                c.episode.unanswered += 1;
                self.total.unanswered += 1;
                if let Some(r) = c.asking.take() {
                    self.finished.push(r);
                }
            }
            if c.intention
                .as_ref()
                .is_some_and(|i| now > i.valid_until + 1e-9)
            {
                c.intention = None;
                w.set_orders(&[]);
                if let Some(r) = c.record.take() {
                    self.finished.push(r);
                }
            }
        }
    }

    fn count(&mut self, k: usize, f: impl Fn(&mut InteractionCounts)) {
        f(&mut self.total);
        if let Some(c) = self.copies.get_mut(k) {
            f(&mut c.episode);
        }
    }

    /// After a step (`team_reward`: each copy's team reward of it): the window rewards of
    /// the intentions in force, and the requests the copies make now, with what to publish.
    pub fn after_step(&mut self, worlds: &[World], team_reward: &[f32]) -> Vec<Outgoing> {
        for (k, c) in self.copies.iter_mut().enumerate() {
            if c.intention.is_some()
                && let Some(r) = &mut c.record
            {
                r.window_reward += team_reward.get(k).copied().unwrap_or(0.0) as f64;
                r.window_steps += 1;
            }
        }
        let (every, learned) = match self.opts.ask {
            AskRule::Never => return Vec::new(),
            AskRule::Every { seconds } => (seconds, false),
            AskRule::Learned { every_s } => (every_s, true),
        };
        let mut out = Vec::new();
        for (k, w) in worlds.iter().enumerate() {
            let c = &self.copies[k];
            let now = w.time();
            let due = c.open.is_none()
                && c.held.is_none()
                && !(learned && c.intention.is_some())
                && c.closed_at.is_none_or(|t| now - t >= every - 1e-9)
                && !w.done();
            if !due {
                continue;
            }
            let features: Vec<[f32; CI_FEATURES]> = (0..w.uavs().len())
                .map(|i| ci_features(w, i, c.intention.is_some(), c.answered_at))
                .collect();
            let (asking, explored) = if learned {
                let chosen: Vec<usize> = match &self.policy {
                    Some(p) => (0..features.len())
                        .filter(|&i| p.asks(i, &features[i]))
                        .collect(),
                    None => Vec::new(),
                };
                let explore = self.policy.as_ref().map_or(1.0, |p| p.explore);
                if !chosen.is_empty() {
                    (chosen, false)
                } else if self.rng.uniform() < explore {
                    ((0..features.len()).collect(), true)
                } else {
                    (Vec::new(), false)
                }
            } else {
                ((0..features.len()).collect(), false)
            };
            let third = ((3.0 * features.first().map_or(0.0, |f| f[8])) as usize).min(2);
            for (i, f) in features.iter().enumerate() {
                let s = Situation::of(f) as usize;
                let a = asking.contains(&i) as u64;
                self.count(k, |n| {
                    n.decisions[s] += 1;
                    n.asked[s] += a;
                    n.decisions_by_third[third] += 1;
                    n.asked_by_third[third] += a;
                });
            }
            if asking.is_empty() {
                // Decided not to ask: the next decision comes `every` later.
                self.copies[k].closed_at = Some(now);
                continue;
            }
            let id = CopyId {
                actor_id: self.actor_id,
                env: k as u32,
            };
            let request = self.next_request;
            self.next_request += 1;
            let requesters = asking
                .iter()
                .map(|&i| Requester {
                    uav: i as u16,
                    intensity: self
                        .policy
                        .as_ref()
                        .filter(|_| learned)
                        .map_or(1.0, |p| p.value(i, &features[i]).max(0.0)),
                })
                .collect();
            let c = &mut self.copies[k];
            c.open = Some((request, w.seed(), now));
            c.episode.requests += 1;
            self.total.requests += 1;
            let record = CiRecord {
                env: k as u32,
                episode: w.seed(),
                request,
                uavs: asking.iter().map(|&i| i as u16).collect(),
                features: asking.iter().map(|&i| features[i].to_vec()).collect(),
                explored,
                answered: false,
                info_gain_m: 0.0,
                window_reward: 0.0,
                window_steps: 0,
            };
            // (A request made while an intention holds, on the fixed schedule, leaves the
            // intention's record summing its window until its answer replaces it.)
            c.asking = Some(record);
            out.push(Outgoing {
                report: report(w, id, request, requesters),
                truth: self.opts.oracle_truth.then(|| truth(w, id, request)),
            });
        }
        out
    }

    /// The combat intention in force in copy `k`, if any.
    pub fn intention(&self, k: usize) -> Option<&Intention> {
        self.copies.get(k).and_then(|c| c.intention.as_ref())
    }

    /// At an episode's end in copy `k`: its counts, and a clean slate for the next one (an
    /// open request is counted unanswered; a held answer dropped).
    pub fn finish_episode(&mut self, k: usize) -> InteractionCounts {
        let Some(c) = self.copies.get_mut(k) else {
            return InteractionCounts::default();
        };
        if c.open.take().is_some() {
            c.episode.unanswered += 1;
            self.total.unanswered += 1;
        }
        if c.held.take().is_some() {
            c.episode.dropped += 1;
            self.total.dropped += 1;
        }
        for r in [c.asking.take(), c.record.take()].into_iter().flatten() {
            self.finished.push(r);
        }
        c.intention = None;
        c.closed_at = None;
        c.answered_at = None;
        std::mem::take(&mut c.episode)
    }
}

/// μ_CI's input for UAV `i` of `w` (`CI_FEATURES` values, each in [0, 1]):
///
/// | # | input |
/// |---|---|
/// | 0 | age of the freshest belief of a UGV, ÷ 30 s, capped (1: none) |
/// | 1 | age of the stalest belief, ÷ 30 s, capped (1: a UGV never seen) |
/// | 2 | fraction of the UGVs never seen |
/// | 3 | fraction of the UGVs some footprint covers now |
/// | 4 | this UAV holds a UGV within the lock radius |
/// | 5 | its distance to the nearest believed UGV, `d / (d + 20 m)` (1: none) |
/// | 6 | a combat intention holds |
/// | 7 | time since the last answer applied, ÷ 30 s, capped (1: none this episode) |
/// | 8 | the episode's progress, t / T |
pub fn ci_features(
    w: &World,
    i: usize,
    intention: bool,
    answered_at: Option<f64>,
) -> [f32; CI_FEATURES] {
    let sc = w.scenario();
    let now = w.step_index();
    let dt = sc.episode.dt;
    let ng = w.ugvs().len().max(1) as f64;
    let ages: Vec<f64> = w
        .intel()
        .iter()
        .map(|it| {
            it.last_seen_step
                .map_or(1.0, |s| ((now - s) as f64 * dt / OBS_MEMORY_S).min(1.0))
        })
        .collect();
    let fresh = ages.iter().copied().fold(1.0, f64::min);
    let stale = ages.iter().copied().fold(0.0, f64::max);
    let never = w
        .intel()
        .iter()
        .filter(|it| it.last_seen_step.is_none())
        .count() as f64
        / ng;
    let detected = w.intel().iter().filter(|it| it.detected).count() as f64 / ng;
    let locking = (0..w.ugvs().len()).any(|j| w.distance(i, j) <= sc.lock.radius);
    let p = w.uavs()[i].pos;
    let nearest = w
        .intel()
        .iter()
        .filter(|it| it.last_seen_step.is_some())
        .map(|it| (it.last_pos - p).norm())
        .fold(f64::INFINITY, f64::min);
    let near = if nearest.is_finite() {
        nearest / (nearest + OBS_DISTANCE_SCALE)
    } else {
        1.0
    };
    let since = answered_at.map_or(1.0, |t| ((w.time() - t) / OBS_MEMORY_S).clamp(0.0, 1.0));
    let progress = now as f64 / sc.episode.steps.max(1) as f64;
    let b = |x: bool| if x { 1.0 } else { 0.0 };
    [
        fresh,
        stale,
        never,
        detected,
        b(locking),
        near,
        b(intention),
        since,
        progress,
    ]
    .map(|x| x as f32)
}
