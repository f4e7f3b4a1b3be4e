//! The opponent pool: frozen snapshots of the learning UGVs, taken every `pool_every` UGV
//! updates and kept up to `pool_size` (oldest out first), for actors to draw as opponents
//! (league training, fictitious self-play). The learner publishes which snapshots it holds
//! ([`usg_bus_schema::Pool`]) and answers a request for one snapshot's weights, so that an
//! actor fetches only the snapshots it draws. The pool is part of the checkpoint.

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use usg_bus_schema::{self as bus, SCHEMA_VERSION, Team, Weights};

/// One frozen snapshot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    /// The team's gradient updates when it was taken: also its id and weights version.
    pub updates: u64,
    pub weights: Weights,
}

/// A bounded pool of one team's snapshots.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OpponentPool {
    pub team: Team,
    /// Snapshot every this many of the team's updates (0: never).
    pub every: u64,
    /// Snapshots kept at most.
    pub capacity: usize,
    pub members: VecDeque<Snapshot>,
}

impl OpponentPool {
    /// Takes the members of a pool read from a checkpoint, keeping the newest this pool has
    /// room for (its settings stay this run's).
    pub fn adopt(&mut self, from: OpponentPool) {
        self.members = from.members;
        while self.members.len() > self.capacity {
            self.members.pop_front();
        }
    }

    pub fn new(team: Team, every: u64, capacity: usize) -> OpponentPool {
        OpponentPool {
            team,
            every,
            capacity: capacity.max(1),
            members: VecDeque::new(),
        }
    }

    /// Whether a snapshot is due at `updates`.
    pub fn due(&self, updates: u64) -> bool {
        self.every > 0 && updates > 0 && updates.is_multiple_of(self.every)
    }

    /// Adds the team's actors at `updates` (their weights message is renumbered to
    /// `updates`, the snapshot's id), dropping the oldest if the pool is full.
    pub fn add(&mut self, updates: u64, mut weights: Weights) {
        weights.version = updates;
        if self.members.len() >= self.capacity {
            self.members.pop_front();
        }
        self.members.push_back(Snapshot { updates, weights });
    }

    /// What the pool holds, as a bus message.
    pub fn message(&self) -> bus::Pool {
        bus::Pool {
            schema_version: SCHEMA_VERSION,
            team: self.team,
            ids: self.members.iter().map(|s| s.updates).collect(),
        }
    }

    /// The weights of snapshot `id`, if held.
    pub fn get(&self, id: u64) -> Option<&Weights> {
        self.members
            .iter()
            .find(|s| s.updates == id)
            .map(|s| &s.weights)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_newest_snapshots() {
        let mut p = OpponentPool::new(Team::Ugv, 100, 3);
        let w = |v| Weights {
            team: Team::Ugv,
            version: v,
            algo: "il-ddpg".into(),
            incarnation: 0,
            scenario: String::new(),
            tensors: vec![],
        };
        assert!(!p.due(0) && !p.due(50) && p.due(100) && p.due(300));
        for u in [100, 200, 300, 400] {
            p.add(u, w(7));
        }
        assert_eq!(p.message().ids, vec![200, 300, 400]);
        assert_eq!(p.get(300).unwrap().version, 300);
        assert!(p.get(100).is_none());
        let m: bus::Pool = bus::decode_json(&bus::encode_json(&p.message())).unwrap();
        assert_eq!(m, p.message());
        assert!(!OpponentPool::new(Team::Ugv, 0, 3).due(100));
    }
}
