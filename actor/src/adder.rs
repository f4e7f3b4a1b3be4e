//! The adder (Acme's name): collects each team's transitions step by step and hands them
//! out as numbered batches. Each team numbers its own batches, so that a team with nothing
//! to send (every copy playing a scripted or frozen opponent) leaves no gap that the
//! learner would count as lost.

use usg_bus_schema::{Team, TransitionBatch, Volition};

/// Transitions of one team waiting to be published.
pub struct Buffer {
    batch: TransitionBatch,
    /// Steps held.
    pub steps: usize,
}

impl Buffer {
    pub fn new(team: Team, actor_id: u32, n: usize, obs_dim: usize, act_dim: usize) -> Buffer {
        Buffer {
            batch: TransitionBatch::empty(team, actor_id, n, obs_dim, act_dim),
            steps: 0,
        }
    }

    /// One step of every agent of the team: `obs`, `next_obs` are `n × obs_dim`, `act` is
    /// `n × act_dim`, `reward` one per agent, `team` the team's reward, `volition` whether
    /// it acted under a commander's intention.
    pub fn push(
        &mut self,
        obs: &[f32],
        act: &[f32],
        reward: &[f32],
        team: f32,
        next_obs: &[f32],
        volition: Volition,
    ) {
        let b = &mut self.batch;
        b.obs.extend_from_slice(obs);
        b.act.extend_from_slice(act);
        b.reward.extend_from_slice(reward);
        b.team_reward.push(team);
        b.next_obs.extend_from_slice(next_obs);
        // Episodes end only at the time limit: never terminal.
        b.terminal.push(false);
        b.volition.push(volition);
        self.steps += 1;
    }

    /// The steps held as batch `seq` of weights `version`, leaving the buffer empty.
    pub fn take(&mut self, seq: u64, version: u64) -> TransitionBatch {
        let b = &self.batch;
        let empty = Buffer::new(
            b.team,
            b.actor_id,
            b.n_agents as usize,
            b.obs_dim as usize,
            b.act_dim as usize,
        );
        let mut b = std::mem::replace(&mut self.batch, empty.batch);
        b.steps = self.steps as u32;
        b.seq = seq;
        b.policy_version = version;
        self.steps = 0;
        b
    }
}

/// Both teams' buffers. The UAVs' decides when a batch is due: every `flush_at` steps.
pub struct Adder {
    pub uav: Buffer,
    pub ugv: Buffer,
    flush_at: usize,
    /// The next sequence number of each team's batches: UAVs, UGVs.
    seq: [u64; 2],
    /// Send the UGV batch of every flush, even with no steps (lockstep: the learner takes
    /// each round's pair of batches), so that both teams' numbers stay equal.
    send_empty: bool,
}

impl Adder {
    /// `shapes` are `(agents, obs, act)` of the UAVs and the UGVs.
    pub fn new(
        actor_id: u32,
        uav: (usize, usize, usize),
        ugv: (usize, usize, usize),
        flush_at: usize,
    ) -> Adder {
        Adder {
            uav: Buffer::new(Team::Uav, actor_id, uav.0, uav.1, uav.2),
            ugv: Buffer::new(Team::Ugv, actor_id, ugv.0, ugv.1, ugv.2),
            flush_at: flush_at.max(1),
            seq: [0, 0],
            send_empty: false,
        }
    }

    /// Sends the UGV batch of every flush, with no steps where it has none.
    pub fn sending_empty(mut self, on: bool) -> Adder {
        self.send_empty = on;
        self
    }

    /// The round being filled: the UAV batches taken so far.
    pub fn round(&self) -> u64 {
        self.seq[0]
    }

    /// Whether a batch is due.
    pub fn due(&self) -> bool {
        self.uav.steps >= self.flush_at
    }

    /// Whether anything is held.
    pub fn is_empty(&self) -> bool {
        self.uav.steps == 0 && self.ugv.steps == 0
    }

    /// Both teams' non-empty batches, each under its team's next sequence number, with the
    /// weights versions `(uav, ugv)` they were acted with.
    pub fn take(&mut self, versions: (u64, u64)) -> Vec<TransitionBatch> {
        let mut out = Vec::with_capacity(2);
        let bufs = [(&mut self.uav, versions.0), (&mut self.ugv, versions.1)];
        for ((buf, v), seq) in bufs.into_iter().zip(self.seq.iter_mut()) {
            if buf.steps > 0 || self.send_empty {
                out.push(buf.take(*seq, v));
                *seq += 1;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_are_numbered_shaped_and_valid() {
        let mut a = Adder::new(3, (2, 2, 1), (1, 3, 2), 4);
        for t in 0..6 {
            let x = t as f32;
            a.uav.push(
                &[x; 4],
                &[0.5; 2],
                &[1.0, 2.0],
                3.0,
                &[x + 1.0; 4],
                Volition::Autonomous,
            );
            if t % 2 == 0 {
                a.ugv.push(
                    &[x; 3],
                    &[0.1; 2],
                    &[-1.0],
                    -1.0,
                    &[x; 3],
                    Volition::Autonomous,
                );
            }
            if a.due() {
                let b = a.take((7, 8));
                assert_eq!(b.len(), 2);
                assert_eq!(
                    (b[0].team, b[0].steps, b[0].seq, b[0].policy_version),
                    (Team::Uav, 4, 0, 7)
                );
                assert_eq!(
                    (b[1].team, b[1].steps, b[1].seq, b[1].policy_version),
                    (Team::Ugv, 2, 0, 8)
                );
                for x in &b {
                    x.validate().unwrap();
                }
                assert_eq!(
                    b[0].obs[4], 1.0,
                    "step-major: step 1 starts at 2 agents × 2"
                );
            }
        }
        assert!(!a.due() && !a.is_empty());
        let b = a.take((9, 9));
        assert_eq!((b[0].steps, b[0].seq), (2, 1));
        assert_eq!((b[1].steps, b[1].seq), (1, 1));
        assert!(a.is_empty());
        // A flush with no UGV steps (their copies played a scripted or frozen opponent)
        // sends no UGV batch and leaves the UGVs' numbering without a gap.
        a.uav.push(
            &[0.0; 4],
            &[0.5; 2],
            &[1.0, 2.0],
            3.0,
            &[0.0; 4],
            Volition::Autonomous,
        );
        let b = a.take((10, 10));
        assert_eq!(b.len(), 1);
        assert_eq!((b[0].team, b[0].seq), (Team::Uav, 2));
        a.uav.push(
            &[0.0; 4],
            &[0.5; 2],
            &[1.0, 2.0],
            3.0,
            &[0.0; 4],
            Volition::Autonomous,
        );
        a.ugv.push(
            &[0.0; 3],
            &[0.1; 2],
            &[-1.0],
            -1.0,
            &[0.0; 3],
            Volition::Autonomous,
        );
        let b = a.take((11, 11));
        assert_eq!((b[0].seq, b[1].team, b[1].seq), (3, Team::Ugv, 2));
    }

    #[test]
    fn in_lockstep_every_round_sends_both_teams_under_one_number() {
        let mut a = Adder::new(0, (1, 1, 1), (1, 1, 1), 1).sending_empty(true);
        for round in 0..3u64 {
            assert_eq!(a.round(), round);
            a.uav
                .push(&[0.0], &[0.0], &[1.0], 1.0, &[0.0], Volition::Autonomous);
            if round == 1 {
                a.ugv
                    .push(&[0.0], &[0.0], &[1.0], 1.0, &[0.0], Volition::Autonomous);
            }
            let b = a.take((1, 1));
            assert_eq!(b.len(), 2, "the UGV batch goes out with or without steps");
            assert_eq!((b[0].seq, b[1].seq), (round, round));
            assert_eq!(b[1].steps, (round == 1) as u32);
            b[1].validate().unwrap();
        }
    }
}
