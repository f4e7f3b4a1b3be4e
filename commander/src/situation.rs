//! The simulator side of the commander protocol: a [`World`] written as a situation report
//! or as ground truth, and an answer applied back to it. The actors use these on one end,
//! the commander's tests on the other.

use usg_bus_schema::{
    self as bus, GroundTruth, Intention, Order, Requester, SCHEMA_VERSION, SituationReport,
    TrueUgv, UavPose, UgvBelief,
};
use usg_sim::World;
use usg_sim::world::{Order as SimOrder, V2};

/// Which simulator copy a message belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CopyId {
    pub actor_id: u32,
    pub env: u32,
}

/// The group's situation as it would upload it: its beliefs of the UGVs (with how far each
/// may have moved since), its own poses and locks.
pub fn report(
    world: &World,
    id: CopyId,
    request: u64,
    requesters: Vec<Requester>,
) -> SituationReport {
    let sc = world.scenario();
    let now = world.step_index();
    let dt = sc.episode.dt;
    let ugvs = world
        .intel()
        .iter()
        .enumerate()
        .map(|(j, it)| {
            let age = it.last_seen_step.map(|s| (now - s) as f64 * dt);
            UgvBelief {
                ugv: j as u16,
                detected: it.detected,
                pos: it.last_seen_step.map(|_| [it.last_pos.x, it.last_pos.y]),
                vel: it.last_seen_step.map(|_| [it.last_vel.x, it.last_vel.y]),
                age,
                uncertainty: age.map(|a| a * sc.ugv.max_speed),
            }
        })
        .collect();
    let ng = world.ugvs().len();
    let uavs = world
        .uavs()
        .iter()
        .enumerate()
        .map(|(i, u)| UavPose {
            uav: i as u16,
            pos: [u.pos.x, u.pos.y],
            heading: u.heading,
            locking: (0..ng)
                .filter(|&j| world.distance(i, j) <= sc.lock.radius)
                .min_by(|&a, &b| world.distance(i, a).total_cmp(&world.distance(i, b)))
                .map(|j| j as u16),
        })
        .collect();
    SituationReport {
        schema_version: SCHEMA_VERSION,
        actor_id: id.actor_id,
        env: id.env,
        episode: world.seed(),
        request,
        t: world.time(),
        requesters,
        ugvs,
        uavs,
        lock_events: world.lock_events().len() as u32,
        arena: [sc.arena.width, sc.arena.height],
    }
}

/// The copy's true state, for an oracle commander.
pub fn truth(world: &World, id: CopyId, request: u64) -> GroundTruth {
    let sc = world.scenario();
    GroundTruth {
        schema_version: SCHEMA_VERSION,
        actor_id: id.actor_id,
        env: id.env,
        episode: world.seed(),
        request,
        t: world.time(),
        arena: [sc.arena.width, sc.arena.height],
        ugv_max_speed: sc.ugv.max_speed,
        ugvs: world
            .ugvs()
            .iter()
            .map(|g| {
                let v = g.velocity();
                TrueUgv {
                    pos: [g.pos.x, g.pos.y],
                    vel: [v.x, v.y],
                }
            })
            .collect(),
    }
}

/// Why an answer was not applied.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NotApplied {
    #[error("the answer is for episode {got}, the copy plays episode {now}")]
    OtherEpisode { got: u64, now: u64 },
    #[error("the answer applies from t = {issued} s, the copy is at {now} s")]
    NotYet { issued: f64, now: f64 },
    #[error("the answer held until t = {valid_until} s, the copy is at {now} s")]
    Expired { valid_until: f64, now: f64 },
    #[error("{0}")]
    BadIndex(String),
}

/// What applying one answer did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Applied {
    /// The UGVs whose intel the supplement replaced.
    pub told: Vec<u16>,
    /// Per supplemented UGV: the distance of the group's belief from the UGV's true
    /// position before and after (metres; `None` where the group had no belief).
    pub error: Vec<(u16, Option<f64>, f64)>,
}

/// Checks an answer against the copy (its episode, its time window, its indices), folds its
/// supplements into the group's intel ([`World::tell`]) and sets its orders
/// ([`World::set_orders`]; a UAV it gives no order is autonomous). The caller lifts the
/// orders when the intention's time is up (`world.set_orders(&[])`). Nothing is changed
/// when it is refused.
pub fn apply(world: &mut World, i: &Intention) -> Result<Applied, NotApplied> {
    if i.episode != world.seed() {
        return Err(NotApplied::OtherEpisode {
            got: i.episode,
            now: world.seed(),
        });
    }
    let now = world.time();
    if now + 1e-9 < i.issued {
        return Err(NotApplied::NotYet {
            issued: i.issued,
            now,
        });
    }
    if now > i.valid_until + 1e-9 {
        return Err(NotApplied::Expired {
            valid_until: i.valid_until,
            now,
        });
    }
    check_indices(world, i)?;
    let dt = world.scenario().episode.dt;
    let mut out = Applied::default();
    for s in &i.supplements {
        let Some(p) = s.pos else { continue };
        let j = s.ugv as usize;
        let truth = world.ugvs()[j].pos;
        let it = world.intel()[j];
        let before = it.last_seen_step.map(|_| (it.last_pos - truth).norm());
        let pos = V2::new(p[0], p[1]);
        let observed = ((s.observed / dt).round().max(0.0) as u32).min(world.step_index());
        if world.tell(j, pos, s.vel.map(|v| V2::new(v[0], v[1])), observed) {
            out.told.push(s.ugv);
            out.error.push((s.ugv, before, (pos - truth).norm()));
        }
    }
    let mut orders = vec![None; world.uavs().len()];
    for o in &i.orders {
        orders[o.uav as usize] = Some(match o.order {
            Order::Track { ugv } => SimOrder::Track(ugv as usize),
            Order::Search { rect } => SimOrder::Search(rect),
        });
    }
    world.set_orders(&orders);
    Ok(out)
}

fn check_indices(world: &World, i: &Intention) -> Result<(), NotApplied> {
    let (nu, ng) = (world.uavs().len(), world.ugvs().len());
    let ugv = |what: &str, j: u16| {
        if (j as usize) < ng {
            Ok(())
        } else {
            Err(NotApplied::BadIndex(format!(
                "{what} names UGV {j}, the copy has {ng}"
            )))
        }
    };
    for s in &i.supplements {
        ugv("a supplement", s.ugv)?;
    }
    if let Some(p) = i.priority {
        ugv("the priority", p)?;
    }
    for o in &i.orders {
        if o.uav as usize >= nu {
            return Err(NotApplied::BadIndex(format!(
                "an order names UAV {}, the copy has {nu}",
                o.uav
            )));
        }
        if let Order::Track { ugv: j } = o.order {
            ugv("a track order", j)?;
        }
    }
    Ok(())
}

/// The `(actor, env)` an answer is addressed to.
pub fn addressee(i: &bus::Intention) -> CopyId {
    CopyId {
        actor_id: i.actor_id,
        env: i.env,
    }
}
