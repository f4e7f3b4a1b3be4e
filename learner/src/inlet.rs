//! The learner's inlet: what the bus callbacks do with transition batches and episode
//! reports before the training loop sees them. Decoding and validation happen here, on the
//! bus's threads; a bounded queue hands batches to the loop. A full queue drops the batch,
//! a message that fails to decode or validate is rejected, a gap in an actor's sequence
//! numbers is counted as lost: every one is a counter, none is silent, none stops training.

use crate::checkpoint::Counters;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use usg_bus_schema::{self as bus, Metrics, Team, TransitionBatch};

/// Episode reports held for the loop at most; more are counted as rejected.
pub const MAX_PENDING_EPISODES: usize = 65_536;

/// The callbacks' side of the inlet. Cheap to share between callbacks (`Arc`).
pub struct Inlet {
    tx: SyncSender<TransitionBatch>,
    capacity: usize,
    queued: AtomicU64,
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
    /// The actors' finished requests, for D_CI.
    ci_records: Mutex<Vec<bus::CiRecord>>,
}

impl Inlet {
    /// An inlet whose queue holds `capacity` batches, and the loop's end of that queue.
    pub fn new(capacity: usize) -> (Arc<Inlet>, Receiver<TransitionBatch>) {
        let (tx, rx) = std::sync::mpsc::sync_channel(capacity);
        let inlet = Inlet {
            tx,
            capacity: capacity.max(1),
            queued: AtomicU64::new(0),
            dropped_batches: AtomicU64::new(0),
            dropped_steps: AtomicU64::new(0),
            rejected: AtomicU64::new(0),
            rejected_metrics: AtomicU64::new(0),
            lost_batches: AtomicU64::new(0),
            uav_steps: AtomicU64::new(0),
            commanded_steps: AtomicU64::new(0),
            last_seq: Mutex::new(HashMap::new()),
            episodes: Mutex::new(Vec::new()),
            ci_records: Mutex::new(Vec::new()),
        };
        (Arc::new(inlet), rx)
    }

    /// A message on `team`'s transitions key.
    pub fn on_transitions(&self, team: Team, bytes: &[u8]) {
        match bus::decode_transitions(bytes) {
            Ok(b) if b.team == team => {
                let steps = b.steps as u64;
                {
                    let mut seen = self.last_seq.lock().unwrap_or_else(|p| p.into_inner());
                    let key = (b.actor_id, b.team);
                    if let Some(&prev) = seen.get(&key)
                        && b.seq > prev + 1
                    {
                        self.lost_batches
                            .fetch_add(b.seq - prev - 1, Ordering::Relaxed);
                    }
                    let last = seen.entry(key).or_insert(b.seq);
                    *last = (*last).max(b.seq);
                }
                self.queued.fetch_add(1, Ordering::Relaxed);
                let commanded = b.commanded_steps() as u64;
                match self.tx.try_send(b) {
                    Ok(()) if team == Team::Uav => {
                        self.uav_steps.fetch_add(steps, Ordering::Relaxed);
                        self.commanded_steps.fetch_add(commanded, Ordering::Relaxed);
                    }
                    Ok(()) => {}
                    Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                        self.queued.fetch_sub(1, Ordering::Relaxed);
                        self.dropped_batches.fetch_add(1, Ordering::Relaxed);
                        self.dropped_steps.fetch_add(steps, Ordering::Relaxed);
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

    /// A message on an actor's metrics key: episode reports are kept for the loop.
    pub fn on_actor_metrics(&self, bytes: &[u8]) {
        match bus::decode_json::<Metrics>(bytes) {
            Ok(m) if m.values.contains_key("episode_reward") => {
                let mut q = self.episodes.lock().unwrap_or_else(|p| p.into_inner());
                if q.len() < MAX_PENDING_EPISODES {
                    q.push(m);
                } else {
                    self.rejected_metrics.fetch_add(1, Ordering::Relaxed);
                }
            }
            Ok(_) => {}
            Err(e) => {
                self.rejected_metrics.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("dropped an actor metrics message: {e}");
            }
        }
    }

    /// A message on an actor's CI records key: the records are kept for the loop (at most
    /// [`MAX_PENDING_EPISODES`]; beyond, and a message that fails to decode, counted as
    /// rejected metrics).
    pub fn on_ci_records(&self, bytes: &[u8]) {
        match bus::decode_json::<bus::CiRecords>(bytes) {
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

    /// The loop took a batch from the queue.
    pub fn took(&self) {
        self.queued.fetch_sub(1, Ordering::Relaxed);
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
        let take = |a: &AtomicU64| a.swap(0, Ordering::Relaxed);
        c.dropped_batches += take(&self.dropped_batches);
        c.dropped_steps += take(&self.dropped_steps);
        c.rejected += take(&self.rejected);
        c.rejected_metrics += take(&self.rejected_metrics);
        c.lost_batches += take(&self.lost_batches);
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
        let (inlet, rx) = Inlet::new(2);
        let enc = |b: TransitionBatch| bus::encode_bulk(&bus::Bulk::Transitions(b));
        inlet.on_transitions(Team::Uav, &enc(batch(Team::Uav, 0, 5)));
        // A gap of two sequence numbers: two batches lost.
        inlet.on_transitions(Team::Uav, &enc(batch(Team::Uav, 3, 5)));
        // The queue (2) is full now: dropped, with its steps.
        inlet.on_transitions(Team::Uav, &enc(batch(Team::Uav, 4, 6)));
        // A UGV batch on the UAV key, and garbage: rejected.
        inlet.on_transitions(Team::Uav, &enc(batch(Team::Ugv, 0, 5)));
        inlet.on_transitions(Team::Uav, b"USGb garbage");
        let mut bad = batch(Team::Ugv, 0, 2);
        bad.obs[0] = f32::NAN;
        inlet.on_transitions(Team::Ugv, &enc(bad));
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
        assert_eq!(rx.try_recv().unwrap().seq, 0);
        inlet.took();
        assert_eq!(inlet.fill(), 0.5);
        // Synced counters start again from zero.
        inlet.sync(&mut c);
        assert_eq!(c.rejected, 3);
    }

    #[test]
    fn counts_the_uav_steps_taken_under_an_intention() {
        let (inlet, _rx) = Inlet::new(8);
        let enc = |b: TransitionBatch| bus::encode_bulk(&bus::Bulk::Transitions(b));
        let mut b = batch(Team::Uav, 0, 4);
        b.volition[1] = bus::Volition::Commanded {
            source: bus::Source::Oracle,
            request: 3,
        };
        b.volition[2] = b.volition[1];
        inlet.on_transitions(Team::Uav, &enc(b));
        inlet.on_transitions(Team::Ugv, &enc(batch(Team::Ugv, 0, 4)));
        assert_eq!(inlet.take_volition(), (4, 2));
        assert_eq!(inlet.take_volition(), (0, 0));
        // A tag per step, or the batch is refused.
        let mut bad = batch(Team::Uav, 1, 4);
        bad.volition.pop();
        inlet.on_transitions(Team::Uav, &enc(bad));
        let mut c = Counters::default();
        inlet.sync(&mut c);
        assert_eq!(c.rejected, 1);
    }

    #[test]
    fn keeps_episode_reports_and_rejects_bad_ones() {
        let (inlet, _rx) = Inlet::new(1);
        let mut m = Metrics {
            schema_version: bus::SCHEMA_VERSION,
            role: bus::Role::Actor,
            id: 1,
            step: 10,
            values: Default::default(),
        };
        inlet.on_actor_metrics(&bus::encode_json(&m));
        m.values.insert("episode_reward".into(), 3.0);
        inlet.on_actor_metrics(&bus::encode_json(&m));
        inlet.on_actor_metrics(b"{\"schema_version\": 99}");
        inlet.on_actor_metrics(b"not json");
        assert_eq!(inlet.take_episodes(), vec![m]);
        assert!(inlet.take_episodes().is_empty());
        let mut c = Counters::default();
        inlet.sync(&mut c);
        assert_eq!(c.rejected_metrics, 2);
    }
}
