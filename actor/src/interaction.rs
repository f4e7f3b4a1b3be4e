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
use usg_bus_schema::{GroundTruth, Intention, Requester, SituationReport};
use usg_commander::{CopyId, NotApplied, apply, report, truth};
use usg_sim::World;

/// When a copy's group asks its commander.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AskRule {
    /// Never: the group plays autonomously (the baselines).
    Never,
    /// On a fixed schedule: every this many simulated seconds, once the last request is
    /// closed, with every UAV as a requester of intensity 1.
    Every { seconds: f64 },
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
        if let AskRule::Every { seconds } = self.ask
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
    /// those).
    pub error_before: f64,
    pub error_after: f64,
    pub told_known: u64,
    /// Sum of simulated seconds from report to the answer applying.
    pub latency_s: f64,
}

impl InteractionCounts {
    fn add(&mut self, o: &InteractionCounts) {
        self.requests += o.requests;
        self.answers += o.answers;
        self.applied += o.applied;
        self.unanswered += o.unanswered;
        self.dropped += o.dropped;
        self.told += o.told;
        self.error_before += o.error_before;
        self.error_after += o.error_after;
        self.told_known += o.told_known;
        self.latency_s += o.latency_s;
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
        }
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
                        for (_, before, after) in &a.error {
                            if let Some(b) = before {
                                n.error_before += b;
                                n.told_known += 1;
                            }
                            n.error_after += after;
                        }
                        c.episode.add(&n);
                        self.total.add(&n);
                        c.closed_at = Some(now);
                        c.intention = Some(i);
                    }
                    Err(NotApplied::NotYet { .. }) => c.held = Some((i, asked)),
                    Err(e) => {
                        tracing::debug!("actor {} env {k}: answer dropped: {e}", self.actor_id);
                        c.episode.dropped += 1;
                        self.total.dropped += 1;
                        c.closed_at = Some(now);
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
            }
            if c.intention
                .as_ref()
                .is_some_and(|i| now > i.valid_until + 1e-9)
            {
                c.intention = None;
                w.set_orders(&[]);
            }
        }
    }

    fn count(&mut self, k: usize, f: impl Fn(&mut InteractionCounts)) {
        f(&mut self.total);
        if let Some(c) = self.copies.get_mut(k) {
            f(&mut c.episode);
        }
    }

    /// After a step: the requests the copies make now, with what to publish.
    pub fn after_step(&mut self, worlds: &[World]) -> Vec<Outgoing> {
        let AskRule::Every { seconds } = self.opts.ask else {
            return Vec::new();
        };
        let mut out = Vec::new();
        for (k, w) in worlds.iter().enumerate() {
            let c = &mut self.copies[k];
            let now = w.time();
            let due = c.open.is_none()
                && c.held.is_none()
                && c.closed_at.is_none_or(|t| now - t >= seconds - 1e-9)
                && !w.done();
            if !due {
                continue;
            }
            let id = CopyId {
                actor_id: self.actor_id,
                env: k as u32,
            };
            let request = self.next_request;
            self.next_request += 1;
            let requesters = (0..w.uavs().len())
                .map(|i| Requester {
                    uav: i as u16,
                    intensity: 1.0,
                })
                .collect();
            c.open = Some((request, w.seed(), now));
            c.episode.requests += 1;
            self.total.requests += 1;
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
        c.intention = None;
        c.closed_at = None;
        std::mem::take(&mut c.episode)
    }
}
