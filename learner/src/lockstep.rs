//! The learner's half of [`Lockstep`]: batches arrive in whatever order the actors and the
//! bus deliver them, and are taken in the schedule's order of positions — round r of
//! actor 0, of actor 1, …, then round r + 1 — each position the UAV and the UGV batch of
//! one actor's round.

use std::collections::BTreeMap;
use usg_bus_schema::{Lockstep, TransitionBatch};

/// Batches held until their position comes.
pub struct Reorder {
    pub schedule: Lockstep,
    /// The next position to take.
    next: u64,
    /// By position: the UAV batch and the UGV batch.
    held: BTreeMap<u64, [Option<TransitionBatch>; 2]>,
}

impl Reorder {
    pub fn new(schedule: Lockstep) -> Reorder {
        Reorder {
            schedule,
            next: 0,
            held: BTreeMap::new(),
        }
    }

    /// Positions taken so far.
    pub fn taken(&self) -> u64 {
        self.next
    }

    /// Batches held, waiting for their position.
    pub fn held(&self) -> usize {
        self.held.values().map(|p| p.iter().flatten().count()).sum()
    }

    /// Holds `b` for its position. Refused, with the reason: an actor id outside the
    /// schedule, a position already taken or a batch already held (a duplicate), or a
    /// position further ahead than any actor of the schedule can be (a sender not
    /// following it).
    pub fn push(&mut self, b: TransitionBatch) -> Result<(), String> {
        let s = self.schedule;
        if b.actor_id >= s.actors {
            return Err(format!(
                "lockstep: a batch of actor {} where the run has actors 0 to {}",
                b.actor_id,
                s.actors - 1
            ));
        }
        let pos = s.position(b.actor_id, b.seq);
        if pos < self.next {
            return Err(format!(
                "lockstep: actor {}'s {} batch {} is of a position already taken",
                b.actor_id,
                b.team.as_str(),
                b.seq
            ));
        }
        // An actor acting with the weights of its round r − window has at most `window`
        // rounds in flight; the furthest any can be is the rounds up to the next one's
        // plus a window, over all actors.
        let reach = (s.window as u64 + 1) * s.actors as u64;
        if pos >= self.next + reach {
            return Err(format!(
                "lockstep: actor {}'s batch {} is {} positions ahead of the next one taken; \
                 an actor on the schedule is at most {reach} ahead",
                b.actor_id,
                b.seq,
                pos - self.next
            ));
        }
        let slot = &mut self.held.entry(pos).or_default()[b.team.index()];
        if slot.is_some() {
            return Err(format!(
                "lockstep: actor {}'s {} batch {} arrived twice",
                b.actor_id,
                b.team.as_str(),
                b.seq
            ));
        }
        *slot = Some(b);
        Ok(())
    }

    /// The round being taken, and the actors whose batches of it are not all here yet.
    pub fn waiting_for(&self) -> (u64, Vec<u32>) {
        let a = self.schedule.actors as u64;
        let round = self.next / a;
        let missing = (self.next..(round + 1) * a)
            .filter(|p| {
                !self
                    .held
                    .get(p)
                    .is_some_and(|e| e.iter().all(Option::is_some))
            })
            .map(|p| (p % a) as u32)
            .collect();
        (round, missing)
    }

    /// The next position's UAV and UGV batches, once every batch of its round that is
    /// still to be taken is held. Whole rounds: no weights after round r's first position
    /// go out before every actor has sent its round r, so an actor that joined late still
    /// finds the version its first rounds are acted with.
    pub fn pop(&mut self) -> Option<[TransitionBatch; 2]> {
        let a = self.schedule.actors as u64;
        let round_end = (self.next / a + 1) * a;
        let complete = (self.next..round_end).all(|p| {
            self.held
                .get(&p)
                .is_some_and(|e| e.iter().all(Option::is_some))
        });
        if !complete {
            return None;
        }
        let [u, g] = self.held.remove(&self.next)?;
        self.next += 1;
        Some([u?, g?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use usg_bus_schema::Team;

    fn batch(team: Team, actor: u32, seq: u64) -> TransitionBatch {
        TransitionBatch {
            seq,
            ..TransitionBatch::empty(team, actor, 1, 1, 1)
        }
    }

    #[test]
    fn versions_follow_the_schedule() {
        let s = Lockstep {
            actors: 2,
            window: 2,
        };
        // The first `window` rounds act with the initial weights.
        assert_eq!((s.version(0, 0), s.version(1, 1)), (1, 1));
        // Round 2 of actor 0: after position (round 0, actor 0) = 0 was taken: version 2.
        assert_eq!(s.version(0, 2), 2);
        assert_eq!(s.version(1, 2), 3);
        assert_eq!(s.version(0, 3), 4);
        assert!(
            Lockstep {
                actors: 0,
                window: 1
            }
            .validate()
            .is_err()
        );
        assert!(s.validate().is_ok());
    }

    #[test]
    fn batches_are_taken_in_position_order_whatever_their_arrival() {
        let mut r = Reorder::new(Lockstep {
            actors: 2,
            window: 2,
        });
        // Actor 1 runs ahead; actor 0's UGV batch of round 0 comes last.
        for (t, a, q) in [
            (Team::Uav, 1, 0),
            (Team::Ugv, 1, 0),
            (Team::Uav, 1, 1),
            (Team::Uav, 0, 0),
        ] {
            r.push(batch(t, a, q)).unwrap();
        }
        assert!(r.pop().is_none(), "position 0 lacks its UGV batch");
        assert_eq!(r.waiting_for(), (0, vec![0]));
        r.push(batch(Team::Ugv, 0, 0)).unwrap();
        r.push(batch(Team::Ugv, 0, 1)).unwrap();
        r.push(batch(Team::Uav, 0, 1)).unwrap();
        let [u, g] = r.pop().unwrap();
        assert_eq!(
            (u.team, g.team, u.actor_id, u.seq),
            (Team::Uav, Team::Ugv, 0, 0)
        );
        let [u, _] = r.pop().unwrap();
        assert_eq!((u.actor_id, u.seq), (1, 0));
        assert!(
            r.pop().is_none(),
            "round 1 of actor 0 is here, actor 1's lacks its UGV batch"
        );
        assert_eq!((r.taken(), r.held()), (2, 3));
        r.push(batch(Team::Ugv, 1, 1)).unwrap();
        assert_eq!(r.pop().unwrap()[0].seq, 1);
    }

    #[test]
    fn batches_off_the_schedule_are_refused_and_named() {
        let mut r = Reorder::new(Lockstep {
            actors: 2,
            window: 1,
        });
        let e = r.push(batch(Team::Uav, 2, 0)).unwrap_err();
        assert!(e.contains("actor 2") && e.contains("0 to 1"), "{e}");
        r.push(batch(Team::Uav, 0, 0)).unwrap();
        let e = r.push(batch(Team::Uav, 0, 0)).unwrap_err();
        assert!(e.contains("twice"), "{e}");
        r.push(batch(Team::Ugv, 0, 0)).unwrap();
        r.push(batch(Team::Uav, 1, 0)).unwrap();
        r.push(batch(Team::Ugv, 1, 0)).unwrap();
        r.pop().unwrap();
        let e = r.push(batch(Team::Uav, 0, 0)).unwrap_err();
        assert!(e.contains("already taken"), "{e}");
        // Window 1, two actors: from next position 1, positions up to 4 are reachable.
        let e = r.push(batch(Team::Uav, 1, 5)).unwrap_err();
        assert!(e.contains("ahead"), "{e}");
        // A sequence number no run reaches is too far ahead too, not an overflow.
        let e = r.push(batch(Team::Uav, 1, u64::MAX)).unwrap_err();
        assert!(e.contains("ahead"), "{e}");
        assert_eq!(
            r.held(),
            2,
            "nothing refused is held: only actor 1's round 0"
        );
    }
}
