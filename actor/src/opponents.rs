//! Who the UAVs play in each simulator copy: the opponent mix of league training and
//! fictitious self-play. At the start of every episode each copy draws one of
//!
//! * the **scripted** evader (a fixed opponent that never changes),
//! * a **past** UGV policy: a frozen snapshot from the learner's opponent pool, fetched over
//!   the bus on first use and cached,
//! * the **current** learning UGVs (the paper's setting),
//! * or, the other way round, a **past UAV** policy from the learner's UAV pool playing the
//!   current UGVs, so that the UGVs too meet more than the UAVs of the moment.
//!
//! so that what each side learned against an earlier opponent keeps being asked of it. A
//! team's transitions are trained on only where it plays its current, learning policy:
//! the UGVs' in the current and past-UAV draws, the UAVs' in all but the past-UAV draw.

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
    /// Probability that the UAVs are a past snapshot from the UAV pool, against the current
    /// UGVs (uniform over its members; the current UAVs while it is empty). Default 0.
    #[serde(default)]
    pub past_uavs: f64,
}

impl Default for OpponentMix {
    fn default() -> Self {
        OpponentMix {
            scripted: 0.0,
            past: 0.0,
            past_uavs: 0.0,
        }
    }
}

impl OpponentMix {
    /// Checks the probabilities; the error names the one that is wrong.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("scripted", self.scripted),
            ("past", self.past),
            ("past_uavs", self.past_uavs),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(format!("opponent mix `{name}` = {v} is outside [0, 1]"));
            }
        }
        if self.scripted + self.past + self.past_uavs > 1.0 + 1e-9 {
            return Err(format!(
                "opponent mix: scripted {} + past {} + past UAVs {} is more than 1",
                self.scripted, self.past, self.past_uavs
            ));
        }
        Ok(())
    }
}

/// What one copy plays this episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Draw {
    Scripted,
    /// A UGV pool snapshot, by id.
    Past(u64),
    Current,
    /// A UAV pool snapshot, by id, against the current UGVs.
    PastUavs(u64),
}

impl Draw {
    /// 0 scripted, 1 past, 2 current, 3 past UAVs: the `opponent` value of episode metrics.
    pub fn code(self) -> f64 {
        match self {
            Draw::Scripted => 0.0,
            Draw::Past(_) => 1.0,
            Draw::Current => 2.0,
            Draw::PastUavs(_) => 3.0,
        }
    }
}

/// Draws an opponent: scripted with `mix.scripted`, a uniform member of `pool` (the UGV
/// pool) with `mix.past`, a uniform member of `uav_pool` with `mix.past_uavs`, else the
/// current teams; a draw from an empty pool gives the current teams.
pub fn draw(mix: &OpponentMix, pool: &[u64], uav_pool: &[u64], rng: &mut Rng) -> Draw {
    let u = rng.uniform();
    let pick = |p: &[u64], rng: &mut Rng| p[(rng.next_u64() % p.len() as u64) as usize];
    if u < mix.scripted {
        Draw::Scripted
    } else if u < mix.scripted + mix.past {
        if pool.is_empty() {
            Draw::Current
        } else {
            Draw::Past(pick(pool, rng))
        }
    } else if u < mix.scripted + mix.past + mix.past_uavs && !uav_pool.is_empty() {
        Draw::PastUavs(pick(uav_pool, rng))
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
                tracing::warn!("pool snapshot {id}: {e}; playing the current teams instead");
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
            past: 0.4,
            past_uavs: 0.1,
        };
        let mut rng = Rng::new(1, 1);
        let (pool, uav_pool) = ([10, 20], [7]);
        let mut counts = [0usize; 4];
        let mut ids = std::collections::BTreeSet::new();
        for _ in 0..20_000 {
            let d = draw(&mix, &pool, &uav_pool, &mut rng);
            counts[d.code() as usize] += 1;
            match d {
                Draw::Past(id) => {
                    ids.insert(id);
                }
                Draw::PastUavs(id) => assert_eq!(id, 7),
                _ => {}
            }
        }
        let f = |c: usize| c as f64 / 20_000.0;
        assert!((f(counts[0]) - 0.2).abs() < 0.02, "{counts:?}");
        assert!((f(counts[1]) - 0.4).abs() < 0.02, "{counts:?}");
        assert!((f(counts[3]) - 0.1).abs() < 0.02, "{counts:?}");
        assert_eq!(ids.into_iter().collect::<Vec<_>>(), vec![10, 20]);
        // An empty pool gives the current teams instead.
        for _ in 0..100 {
            let d = draw(&mix, &[], &[], &mut rng);
            assert!(!matches!(d, Draw::Past(_) | Draw::PastUavs(_)), "{d:?}");
        }
        let mix = |scripted, past, past_uavs| OpponentMix {
            scripted,
            past,
            past_uavs,
        };
        assert!(mix(0.6, 0.5, 0.0).validate().is_err());
        assert!(mix(0.5, 0.3, 0.3).validate().is_err());
        assert!(mix(0.5, 0.3, 0.2).validate().is_ok());
        assert!(mix(0.0, 0.0, -0.1).validate().is_err());
        assert!(mix(f64::NAN, 0.0, 0.0).validate().is_err());
    }

    #[test]
    fn cache_fetches_once_and_stays_bounded() {
        let w = usg_bus_schema::Weights {
            team: usg_bus_schema::Team::Ugv,
            version: 5,
            algo: "il-ddpg".into(),
            incarnation: 0,
            scenario: String::new(),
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
