//! Who the UAVs play in each simulator copy: the opponent mix of league training and
//! fictitious self-play. At the start of every episode each copy draws one of
//!
//! * the **scripted** evader (a fixed opponent that never changes),
//! * a **past** UGV policy: a frozen snapshot from the learner's opponent pool, fetched over
//!   the bus on first use and cached,
//! * the **current** learning UGVs (the paper's setting; the only draw whose UGV
//!   transitions are trained on).
//!
//! so that what the UAVs learned against an earlier opponent keeps being asked of them.

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::sync::Arc;
use usg_policy::TeamPolicy;
use usg_sim::rng::Rng;

/// Draw probabilities per copy and episode; the current UGVs get the rest.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OpponentMix {
    /// Probability of the scripted evader. Default 0.
    pub scripted: f64,
    /// Probability of a past snapshot from the pool (uniform over its members; the current
    /// UGVs while the pool is empty). Default 0.
    pub past: f64,
}

impl Default for OpponentMix {
    fn default() -> Self {
        OpponentMix {
            scripted: 0.0,
            past: 0.0,
        }
    }
}

impl OpponentMix {
    /// Checks the probabilities; the error names the one that is wrong.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [("scripted", self.scripted), ("past", self.past)] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(format!("opponent mix `{name}` = {v} is outside [0, 1]"));
            }
        }
        if self.scripted + self.past > 1.0 + 1e-9 {
            return Err(format!(
                "opponent mix: scripted {} + past {} is more than 1",
                self.scripted, self.past
            ));
        }
        Ok(())
    }
}

/// What one copy plays this episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Draw {
    Scripted,
    /// A pool snapshot, by id.
    Past(u64),
    Current,
}

impl Draw {
    /// 0 scripted, 1 past, 2 current: the `opponent` value of episode metrics.
    pub fn code(self) -> f64 {
        match self {
            Draw::Scripted => 0.0,
            Draw::Past(_) => 1.0,
            Draw::Current => 2.0,
        }
    }
}

/// Draws an opponent: scripted with `mix.scripted`, a uniform member of `pool` with
/// `mix.past` (the current UGVs when the pool is empty), else the current UGVs.
pub fn draw(mix: &OpponentMix, pool: &[u64], rng: &mut Rng) -> Draw {
    let u = rng.uniform();
    if u < mix.scripted {
        Draw::Scripted
    } else if u < mix.scripted + mix.past && !pool.is_empty() {
        Draw::Past(pool[(rng.next_u64() % pool.len() as u64) as usize])
    } else {
        Draw::Current
    }
}

/// Snapshot policies fetched so far, the most recently used last; at most `capacity`.
pub struct SnapshotCache {
    capacity: usize,
    held: VecDeque<(u64, Arc<TeamPolicy>)>,
    /// Fetches that failed (the draw then fell back to the current UGVs).
    pub failed: u64,
    pub fetched: u64,
}

impl SnapshotCache {
    pub fn new(capacity: usize) -> SnapshotCache {
        SnapshotCache {
            capacity: capacity.max(1),
            held: VecDeque::new(),
            failed: 0,
            fetched: 0,
        }
    }

    /// Snapshot `id`, from the cache or else from `fetch` (which asks the learner). `None`
    /// if it cannot be had.
    pub fn get(
        &mut self,
        id: u64,
        fetch: impl FnOnce(u64) -> Result<TeamPolicy, String>,
    ) -> Option<Arc<TeamPolicy>> {
        if let Some(k) = self.held.iter().position(|(i, _)| *i == id) {
            let e = self.held.remove(k).expect("position is in range");
            let p = e.1.clone();
            self.held.push_back(e);
            return Some(p);
        }
        match fetch(id) {
            Ok(p) => {
                self.fetched += 1;
                let p = Arc::new(p);
                if self.held.len() >= self.capacity {
                    self.held.pop_front();
                }
                self.held.push_back((id, p.clone()));
                Some(p)
            }
            Err(e) => {
                self.failed += 1;
                tracing::warn!("opponent snapshot {id}: {e}; playing the current UGVs instead");
                None
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_follow_the_mix() {
        let mix = OpponentMix {
            scripted: 0.2,
            past: 0.5,
        };
        let mut rng = Rng::new(1, 1);
        let pool = [10, 20];
        let mut counts = [0usize; 3];
        let mut ids = std::collections::BTreeSet::new();
        for _ in 0..20_000 {
            match draw(&mix, &pool, &mut rng) {
                Draw::Scripted => counts[0] += 1,
                Draw::Past(id) => {
                    counts[1] += 1;
                    ids.insert(id);
                }
                Draw::Current => counts[2] += 1,
            }
        }
        let f = |c: usize| c as f64 / 20_000.0;
        assert!((f(counts[0]) - 0.2).abs() < 0.02, "{counts:?}");
        assert!((f(counts[1]) - 0.5).abs() < 0.02, "{counts:?}");
        assert_eq!(ids.into_iter().collect::<Vec<_>>(), vec![10, 20]);
        // An empty pool gives the current UGVs instead.
        for _ in 0..100 {
            assert_ne!(draw(&mix, &[], &mut rng), Draw::Past(0));
            assert!(!matches!(draw(&mix, &[], &mut rng), Draw::Past(_)));
        }
        assert!(
            OpponentMix {
                scripted: 0.6,
                past: 0.5
            }
            .validate()
            .is_err()
        );
        assert!(
            OpponentMix {
                scripted: f64::NAN,
                past: 0.0
            }
            .validate()
            .is_err()
        );
    }

    #[test]
    fn cache_fetches_once_and_stays_bounded() {
        let w = usg_bus_schema::Weights {
            team: usg_bus_schema::Team::Ugv,
            version: 5,
            algo: "il-ddpg".into(),
            tensors: usg_policy::actor_config(1, 2, 1)
                .init(3, &burn::tensor::Device::flex())
                .to_bus(usg_policy::ACTOR),
        };
        let make = |_id: u64| TeamPolicy::from_weights(&w, (1, 2, 1)).map_err(|e| e.to_string());
        let mut c = SnapshotCache::new(2);
        assert!(c.get(1, make).is_some());
        assert!(c.get(1, |_| Err("not asked".into())).is_some(), "cached");
        assert!(c.get(2, make).is_some());
        assert!(c.get(3, make).is_some());
        assert_eq!(c.fetched, 3);
        // 1 was evicted (least recently used), 3 is held.
        assert!(c.get(1, |_| Err("gone".into())).is_none());
        assert!(c.get(3, |_| Err("not asked".into())).is_some());
        assert_eq!(c.failed, 1);
    }
}
