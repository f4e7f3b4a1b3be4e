//! How far behind the learner the actors act.
//!
//! Each transition batch carries the weights version its actions were taken with
//! ([`TransitionBatch::policy_version`](usg_bus_schema::TransitionBatch)); when the
//! learner inserts it, the versions it has published since then, times `publish_every`,
//! are the batch's **policy lag** in UAV updates (in lockstep, where versions are published
//! per position rather than every `publish_every` updates, the updates at each version's
//! publication are kept and the lag is exact: [`Pace::published`]). The lag is the steps in flight (the
//! actors' window, the queue, the adder's batch) times `updates_per_step`, plus however
//! long the newest weights took to reach the actor; a weights message that never arrived
//! shows up here as a lag that grows. [`Pace`] keeps the run's mean and largest lag per
//! team and the queue fill at each insert, for TensorBoard (`pace/*`) and the end-of-run
//! summary, so that two machines' runs can be compared on the quantity that differs.

use usg_bus_schema::Team;

/// The policy lag of a batch taken with weights `batch_version` when the learner has
/// published `current_version`, in UAV updates (versions are published every
/// `publish_every` UAV updates). A batch of a newer version than the current one (from an
/// earlier incarnation of a resumed learner) has lag 0.
pub fn lag_updates(current_version: u64, batch_version: u64, publish_every: u64) -> u64 {
    current_version
        .saturating_sub(batch_version)
        .saturating_mul(publish_every)
}

/// One team's lags since the start of the run.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LagStats {
    pub batches: u64,
    pub sum: f64,
    pub max: u64,
}

impl LagStats {
    pub fn mean(&self) -> Option<f64> {
        (self.batches > 0).then(|| self.sum / self.batches as f64)
    }
}

/// The run's pace: lags by team ([`Team::index`]) and the queue fill at each insert.
#[derive(Debug, Clone, Default)]
pub struct Pace {
    pub lag: [LagStats; 2],
    fill_sum: f64,
    fills: u64,
    /// `(version, UAV updates)` of the last publications noted, oldest first.
    versions: std::collections::VecDeque<(u64, u64)>,
}

impl Pace {
    /// The publications remembered for [`Pace::lag_of`].
    const REMEMBERED: usize = 4096;

    /// Notes that weights `version` went out after `updates` UAV updates.
    pub fn published(&mut self, version: u64, updates: u64) {
        self.versions.push_back((version, updates));
        if self.versions.len() > Self::REMEMBERED {
            self.versions.pop_front();
        }
    }

    /// The lag of a batch of weights `batch_version`, `updates` UAV updates in: from the
    /// publications noted where it is among them, else [`lag_updates`].
    pub fn lag_of(&self, updates: u64, current: u64, batch_version: u64, every: u64) -> u64 {
        match self
            .versions
            .iter()
            .rev()
            .find(|(v, _)| *v == batch_version)
        {
            Some((_, at)) => updates.saturating_sub(*at),
            None => lag_updates(current, batch_version, every),
        }
    }

    /// Notes a batch of `team` inserted with lag `lag` (UAV updates) while the queue was
    /// `fill` full.
    pub fn batch(&mut self, team: Team, lag: u64, fill: f64) {
        let s = &mut self.lag[team.index()];
        s.batches += 1;
        s.sum += lag as f64;
        s.max = s.max.max(lag);
        self.fill_sum += fill;
        self.fills += 1;
    }

    /// The mean queue fill over the inserts so far.
    pub fn mean_fill(&self) -> Option<f64> {
        (self.fills > 0).then(|| self.fill_sum / self.fills as f64)
    }

    /// The run's figures by summary name: `pace/uav_lag_mean`, `pace/uav_lag_max` (and
    /// `ugv_…`), in UAV updates, and `pace/queue_fill_mean`; a team with no batch is left
    /// out.
    pub fn summary(&self) -> Vec<(String, f64)> {
        let mut out = Vec::new();
        for team in Team::ALL {
            let s = &self.lag[team.index()];
            if let Some(m) = s.mean() {
                let name = match team {
                    Team::Uav => "uav",
                    Team::Ugv => "ugv",
                };
                out.push((format!("pace/{name}_lag_mean"), m));
                out.push((format!("pace/{name}_lag_max"), s.max as f64));
            }
        }
        if let Some(f) = self.mean_fill() {
            out.push(("pace/queue_fill_mean".into(), f));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lag_counts_published_versions_in_updates() {
        assert_eq!(lag_updates(10, 7, 20), 60);
        assert_eq!(lag_updates(7, 7, 20), 0);
        // A batch from a resumed learner's earlier incarnation may carry a higher version.
        assert_eq!(lag_updates(3, 9, 20), 0);
    }

    #[test]
    fn noted_publications_give_the_exact_lag() {
        let mut p = Pace::default();
        p.published(1, 0);
        p.published(2, 25);
        p.published(3, 50);
        assert_eq!(p.lag_of(60, 3, 2, 20), 35, "v2 went out at 25 updates");
        assert_eq!(
            p.lag_of(60, 3, 9, 20),
            0,
            "a newer version than the current one"
        );
        assert_eq!(
            p.lag_of(60, 10, 7, 20),
            60,
            "not noted: published versions times publish_every"
        );
    }

    #[test]
    fn pace_keeps_means_maxima_and_fill_per_team() {
        let mut p = Pace::default();
        assert!(p.summary().is_empty(), "nothing inserted, nothing reported");
        p.batch(Team::Uav, 40, 0.5);
        p.batch(Team::Uav, 100, 0.25);
        p.batch(Team::Ugv, 20, 0.0);
        let s: std::collections::BTreeMap<_, _> = p.summary().into_iter().collect();
        assert_eq!(s["pace/uav_lag_mean"], 70.0);
        assert_eq!(s["pace/uav_lag_max"], 100.0);
        assert_eq!(s["pace/ugv_lag_mean"], 20.0);
        assert_eq!(s["pace/ugv_lag_max"], 20.0);
        assert_eq!(s["pace/queue_fill_mean"], 0.25);
    }
}
