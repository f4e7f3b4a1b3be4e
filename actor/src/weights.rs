//! The actor's weights client (Acme's variable client): the newest policy of each team that
//! has arrived, from the learner's publications or from a query on joining.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use usg_bus_schema::{self as bus, Team};
use usg_policy::TeamPolicy;

/// `(agents, observation width, action width)` of one team's actor stack.
pub type Shape = (usize, usize, usize);

/// The newest weights of both teams. Shared between the bus callbacks and the rollout loop.
/// "Newest" orders by `(incarnation, version)`: a learner resumed from a checkpoint starts
/// a new incarnation whose versions may be lower than the last one's, and its weights
/// replace the old ones all the same.
pub struct WeightsClient {
    uav_shape: Shape,
    ugv_shape: Shape,
    /// The actor's scenario ([`bus::scenario_fingerprint`]): weights of another are refused.
    scenario: String,
    latest: Mutex<(Option<Arc<TeamPolicy>>, Option<Arc<TeamPolicy>>)>,
    /// The last `keep` versions accepted of each team (by [`Team::index`]), oldest first,
    /// for an actor in lockstep that must act with one given version
    /// ([`WeightsClient::exact`]). Empty when `keep` is 0.
    recent: Mutex<[VecDeque<Arc<TeamPolicy>>; 2]>,
    keep: usize,
    rejected: AtomicU64,
    /// The scenario of the last weights refused for being of another, if any.
    other_scenario: Mutex<Option<String>>,
}

impl WeightsClient {
    pub fn new(uav_shape: Shape, ugv_shape: Shape, scenario: String) -> WeightsClient {
        WeightsClient {
            uav_shape,
            ugv_shape,
            scenario,
            latest: Mutex::new((None, None)),
            recent: Mutex::new(Default::default()),
            keep: 0,
            rejected: AtomicU64::new(0),
            other_scenario: Mutex::new(None),
        }
    }

    /// Also keeps the last `n` versions of each team, for [`WeightsClient::exact`].
    pub fn keeping(mut self, n: usize) -> WeightsClient {
        self.keep = n;
        self
    }

    /// Version `version` of `team`'s weights of the newest incarnation held, if it is
    /// among the last versions kept.
    pub fn exact(&self, team: Team, version: u64) -> Option<Arc<TeamPolicy>> {
        let newest = {
            let l = self.latest.lock().unwrap_or_else(|p| p.into_inner());
            match team {
                Team::Uav => l.0.as_ref().map(|p| p.incarnation),
                Team::Ugv => l.1.as_ref().map(|p| p.incarnation),
            }
        }?;
        let r = self.recent.lock().unwrap_or_else(|p| p.into_inner());
        r[team.index()]
            .iter()
            .find(|p| p.incarnation == newest && p.version == version)
            .cloned()
    }

    /// The scenario of the last weights refused because the learner plays another one.
    pub fn other_scenario(&self) -> Option<String> {
        self.other_scenario
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    fn shape(&self, team: Team) -> Shape {
        match team {
            Team::Uav => self.uav_shape,
            Team::Ugv => self.ugv_shape,
        }
    }

    /// Decodes a weights message; it must be `team`'s (when given) and fit that team's
    /// networks. A message that does not is counted as rejected and named in the error.
    pub fn decode(&self, bytes: &[u8], team: Option<Team>) -> Result<(Team, TeamPolicy), String> {
        let r = bus::decode_weights(bytes)
            .map_err(|e| format!("a weights message did not decode: {e}"))
            .and_then(|w| {
                if let Some(t) = team
                    && t != w.team
                {
                    return Err(format!(
                        "{} weights where {} weights were expected",
                        w.team.as_str(),
                        t.as_str()
                    ));
                }
                if w.scenario != self.scenario {
                    *self
                        .other_scenario
                        .lock()
                        .unwrap_or_else(|p| p.into_inner()) = Some(w.scenario.clone());
                    return Err(format!(
                        "{} weights v{} are of scenario `{}`, this actor plays `{}`",
                        w.team.as_str(),
                        w.version,
                        w.scenario,
                        self.scenario
                    ));
                }
                TeamPolicy::from_weights(&w, self.shape(w.team))
                    .map(|p| (w.team, p))
                    .map_err(|e| {
                        format!(
                            "{} weights v{} do not fit this scenario: {e}",
                            w.team.as_str(),
                            w.version
                        )
                    })
            });
        if r.is_err() {
            self.rejected.fetch_add(1, Ordering::Relaxed);
        }
        r
    }

    /// Takes a published weights message: kept if it is newer than what is held (by
    /// incarnation, then version). Returns the team and version, or why it was refused.
    pub fn accept(&self, bytes: &[u8]) -> Result<(Team, u64), String> {
        let (team, p) = self.decode(bytes, None)?;
        let (incarnation, version) = (p.incarnation, p.version);
        let mut l = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        let slot = match team {
            Team::Uav => &mut l.0,
            Team::Ugv => &mut l.1,
        };
        let p = Arc::new(p);
        if slot
            .as_ref()
            .is_none_or(|old| (old.incarnation, old.version) < (incarnation, version))
        {
            *slot = Some(p.clone());
        }
        drop(l);
        if self.keep > 0 {
            let mut r = self.recent.lock().unwrap_or_else(|p| p.into_inner());
            let q = &mut r[team.index()];
            if !q
                .iter()
                .any(|o| (o.incarnation, o.version) == (incarnation, version))
            {
                q.push_back(p);
                while q.len() > self.keep {
                    q.pop_front();
                }
            }
        }
        Ok((team, version))
    }

    /// The newest policies held, if any.
    pub fn latest(&self) -> (Option<Arc<TeamPolicy>>, Option<Arc<TeamPolicy>>) {
        self.latest
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Messages refused so far.
    pub fn rejected(&self) -> u64 {
        self.rejected.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHAPE: Shape = (2, 3, 1);

    fn message(incarnation: u64, version: u64, scenario: &str) -> Vec<u8> {
        let (n, obs, act) = SHAPE;
        bus::encode_bulk(&bus::Bulk::Weights(bus::Weights {
            team: Team::Uav,
            version,
            algo: "test".into(),
            incarnation,
            scenario: scenario.into(),
            tensors: usg_policy::actor_config(n, obs, act)
                .init(version, &burn::tensor::Device::flex())
                .to_bus(usg_policy::ACTOR),
        }))
    }

    fn held(c: &WeightsClient) -> (u64, u64) {
        let p = c.latest().0.unwrap();
        (p.incarnation, p.version)
    }

    #[test]
    fn a_new_incarnation_replaces_higher_versions_of_the_old_one() {
        let c = WeightsClient::new(SHAPE, SHAPE, "s#1".into());
        c.accept(&message(10, 50, "s#1")).unwrap();
        c.accept(&message(10, 40, "s#1")).unwrap();
        assert_eq!(
            held(&c),
            (10, 50),
            "an older version of one learner is ignored"
        );
        // The learner restarted from a checkpoint taken at version 30.
        c.accept(&message(11, 30, "s#1")).unwrap();
        assert_eq!(held(&c), (11, 30));
        // A late message of the dead learner does not take the actor back.
        c.accept(&message(10, 51, "s#1")).unwrap();
        assert_eq!(held(&c), (11, 30));
        assert_eq!(c.rejected(), 0);
    }

    #[test]
    fn kept_versions_are_found_exactly_and_the_oldest_are_let_go() {
        let c = WeightsClient::new(SHAPE, SHAPE, "s#1".into()).keeping(3);
        for v in [1, 2, 4, 3, 5] {
            c.accept(&message(7, v, "s#1")).unwrap();
        }
        assert_eq!(held(&c), (7, 5));
        // Kept: 4, 3, 5 (the last three accepted); 3 arrived late and is still found.
        for v in [3, 4, 5] {
            let p = c.exact(Team::Uav, v).expect("a kept version");
            assert_eq!((p.incarnation, p.version), (7, v));
        }
        assert!(c.exact(Team::Uav, 2).is_none(), "version 2 was let go");
        assert!(c.exact(Team::Ugv, 5).is_none(), "no UGV weights arrived");
        // A new incarnation: the old one's versions are no longer what `exact` answers.
        c.accept(&message(8, 1, "s#1")).unwrap();
        assert!(c.exact(Team::Uav, 5).is_none());
        assert_eq!(c.exact(Team::Uav, 1).unwrap().incarnation, 8);
        // Without `keeping`, nothing is kept.
        let plain = WeightsClient::new(SHAPE, SHAPE, "s#1".into());
        plain.accept(&message(7, 1, "s#1")).unwrap();
        assert!(plain.exact(Team::Uav, 1).is_none());
    }

    #[test]
    fn weights_of_another_scenario_are_refused_and_named() {
        let c = WeightsClient::new(SHAPE, SHAPE, "mine#1".into());
        let e = c.accept(&message(1, 1, "theirs#2")).unwrap_err();
        assert!(e.contains("`theirs#2`") && e.contains("`mine#1`"), "{e}");
        assert!(c.latest().0.is_none());
        assert_eq!(c.other_scenario().as_deref(), Some("theirs#2"));
        assert_eq!(c.rejected(), 1);
    }
}
