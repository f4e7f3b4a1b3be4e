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
//! * It reads its credit and the episode count from `flow` ([`schema::Flow`]): it pauses
//!   while its batches in flight fill its window, while the learner has been silent for
//!   [`LEARNER_SILENCE`], or while no learner is alive (flow control, so that many actors
//!   do not flood one learner, nor a stalled or dead one), and sets its noise from the
//!   count. A learner that is gone is waited for; a new incarnation of it is followed.
//! * It stops when its shutdown is set, when it has run `max_episodes`, or when the
//!   learner's status says `stopped`.

pub mod adder;
mod bus;
pub mod interaction;
pub mod opponents;
pub mod rollout;
mod service;
pub mod weights;

use interaction::{InteractionCounts, InteractionOptions};
use opponents::{Draw, OpponentMix};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Duration;
use usg_bus_schema::{self as schema, Metrics, Role, SCHEMA_VERSION};
use usg_sim::{Scenario, World};

pub use service::{CREDIT_RESYNC, LEARNER_LOST, run};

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
    /// run joined. A learner training an algorithm with CI ([`schema::CI_ALGOS`]) makes the
    /// copies ask as its μ_CI says (every 1 s) and send the ground truth an oracle
    /// commander answers from. Default false (`usg actor` sets it unless told `--no-ask`
    /// or given an asking rule).
    pub interaction_from_run: bool,
    /// Simulated seconds per wall-clock second, for a person at the console to keep up
    /// (None: as fast as the machine and the learner allow).
    pub pace: Option<f64>,
    /// Lockstep ([`schema::Lockstep`]): act round r (batch r) with exactly the weights
    /// version the schedule names, send the UGV batch of every round (even empty), and
    /// set the noise from this actor's own episode count times the actors, so that what
    /// it sends does not depend on timing. None: act with the newest weights.
    pub lockstep: Option<schema::Lockstep>,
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
    v.insert(schema::EPISODE_REWARD.into(), team);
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

/// This process's speaker nonce ([`schema::speaker_attachment`]): drawn once, at random, the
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::*;
    use std::sync::atomic::Ordering;
    use usg_bus_schema::Flow;
    use usg_sim::{UAV_ACT_DIM, UGV_ACT_DIM};

    #[test]
    fn in_lockstep_the_noise_follows_the_actors_own_episodes() {
        let ls = schema::Lockstep {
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
            assert!(schema::EPISODE_VALUES.contains(&k.as_str()), "{k}");
        }
        let back: Metrics = schema::decode_json(&schema::encode_json(&m)).unwrap();
        assert_eq!(back, m);
    }
}
