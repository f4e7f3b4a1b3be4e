//! The actor's weights client (Acme's variable client): the newest policy of each team that
//! has arrived, from the learner's publications or from a query on joining.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use usg_bus_schema::{self as bus, Team};
use usg_policy::TeamPolicy;

/// `(agents, observation width, action width)` of one team's actor stack.
pub type Shape = (usize, usize, usize);

/// The newest weights of both teams. Shared between the bus callbacks and the rollout loop.
pub struct WeightsClient {
    uav_shape: Shape,
    ugv_shape: Shape,
    latest: Mutex<(Option<Arc<TeamPolicy>>, Option<Arc<TeamPolicy>>)>,
    rejected: AtomicU64,
}

impl WeightsClient {
    pub fn new(uav_shape: Shape, ugv_shape: Shape) -> WeightsClient {
        WeightsClient {
            uav_shape,
            ugv_shape,
            latest: Mutex::new((None, None)),
            rejected: AtomicU64::new(0),
        }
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

    /// Takes a published weights message: kept if it is newer than what is held. Returns
    /// the team and version, or why it was refused.
    pub fn accept(&self, bytes: &[u8]) -> Result<(Team, u64), String> {
        let (team, p) = self.decode(bytes, None)?;
        let version = p.version;
        let mut l = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        let slot = match team {
            Team::Uav => &mut l.0,
            Team::Ugv => &mut l.1,
        };
        if slot.as_ref().is_none_or(|old| old.version < version) {
            *slot = Some(Arc::new(p));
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
