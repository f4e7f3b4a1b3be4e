//! The actor's Zenoh calls: joining, subscribing, publishing and querying.

use crate::service::*;
use crate::*;
use adder::Adder;
use interaction::Outgoing;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use usg_bus_schema::{self as schema, Flow, Keys, Role, RoleState, SCHEMA_VERSION, Status, Team};
use usg_policy::TeamPolicy;
use weights::WeightsClient;
use zenoh::Wait;

/// How often an actor that waits for a lost learner asks its session whether it still has
/// a router.
pub(crate) const ROUTER_POLL: Duration = Duration::from_millis(50);

/// Whether `session` is connected to at least one router now.
pub(crate) fn has_router(session: &zenoh::Session) -> bool {
    session.info().routers_zid().wait().next().is_some()
}

/// The commander's answers to this actor, as they arrive.
#[derive(Default)]
pub(crate) struct Inbox {
    pub(crate) answers: Mutex<Vec<schema::Intention>>,
    pub(crate) rejected: AtomicU64,
}

impl Inbox {
    pub(crate) fn take(&self) -> Vec<schema::Intention> {
        std::mem::take(&mut *self.answers.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

/// Subscribes to the commander's answers to actor `id`; one that does not decode is
/// counted and dropped.
pub(crate) fn subscribe_answers(
    session: &zenoh::Session,
    keys: &Keys,
    id: u32,
    inbox: &Arc<Inbox>,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let inbox = inbox.clone();
    session
        .declare_subscriber(keys.intention(id))
        .callback(move |s| {
            match schema::decode_json::<schema::Intention>(&s.payload().to_bytes()) {
                Ok(i) => inbox
                    .answers
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .push(i),
                Err(e) => {
                    inbox.rejected.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("dropped an answer from the commander: {e}");
                }
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to the commander's answers: {e}"))
}

/// The newest μ_CI off the bus.
#[derive(Default)]
pub(crate) struct MuCi {
    pub(crate) latest: Mutex<Option<usg_policy::CiPolicy>>,
    pub(crate) rejected: AtomicU64,
}

impl MuCi {
    /// The held μ_CI if it is newer than `version`.
    pub(crate) fn newer_than(&self, version: Option<u64>) -> Option<usg_policy::CiPolicy> {
        let held = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        held.as_ref()
            .filter(|p| version.is_none_or(|v| p.version > v))
            .cloned()
    }
}

/// Follows μ_CI's weights from the learner (and asks for the current ones once), for the
/// learned interaction strategy; a message that does not decode or fit is counted.
pub(crate) fn subscribe_mu_ci(
    session: &zenoh::Session,
    keys: &Keys,
    n_uav: usize,
    mu: &Arc<MuCi>,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let accept = {
        let mu = mu.clone();
        move |bytes: &[u8]| {
            let p = schema::decode_weights(bytes)
                .map_err(|e| e.to_string())
                .and_then(|w| {
                    usg_policy::CiPolicy::from_weights(&w, n_uav).map_err(|e| e.to_string())
                });
            match p {
                Ok(p) => {
                    let mut held = mu.latest.lock().unwrap_or_else(|p| p.into_inner());
                    if held.as_ref().is_none_or(|h| p.version > h.version) {
                        *held = Some(p);
                    }
                }
                Err(e) => {
                    mu.rejected.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("dropped a μ_CI weights message: {e}");
                }
            }
        }
    };
    let on_sample = accept.clone();
    let sub = session
        .declare_subscriber(keys.ci_weights())
        .callback(move |s| on_sample(&s.payload().to_bytes()))
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to μ_CI weights: {e}"))?;
    match session
        .get(keys.ci_weights())
        .timeout(Duration::from_secs(2))
        .wait()
    {
        Ok(replies) => {
            while let Ok(r) = replies.recv_timeout(Duration::from_secs(2)) {
                let Some(r) = r else { break };
                if let Ok(s) = r.result() {
                    accept(&s.payload().to_bytes());
                }
            }
        }
        Err(e) => tracing::warn!("asking for μ_CI's weights: {e}"),
    }
    Ok(sub)
}

/// Sends the interaction records finished this episode to the learner's D_CI; a failure is
/// logged, and those records are lost to μ_CI's training only.
pub(crate) fn send_records(
    session: &zenoh::Session,
    keys: &Keys,
    id: u32,
    records: Vec<schema::CiRecord>,
) {
    if records.is_empty() {
        return;
    }
    let m = schema::CiRecords {
        schema_version: SCHEMA_VERSION,
        actor_id: id,
        records,
    };
    if let Err(e) = session
        .put(keys.ci_records(id), schema::encode_json(&m))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
    {
        tracing::warn!("publishing CI records: {e}");
    }
}

/// Publishes the copies' requests: each report, and before it its ground truth when an
/// oracle commander is to answer. A failure is logged; the request then goes unanswered.
pub(crate) fn ask(session: &zenoh::Session, keys: &Keys, id: u32, asks: Vec<Outgoing>) {
    for a in asks {
        if let Some(t) = &a.truth
            && let Err(e) = session.put(keys.truth(id), schema::encode_json(t)).wait()
        {
            tracing::warn!("publishing ground truth: {e}");
        }
        if let Err(e) = session
            .put(keys.report(id), schema::encode_json(&a.report))
            .wait()
        {
            tracing::warn!("publishing a situation report: {e}");
        }
    }
}

/// Publishes the actor's status; a failure is logged.
pub(crate) fn publish_status(
    session: &zenoh::Session,
    keys: &Keys,
    id: u32,
    state: RoleState,
    detail: String,
) {
    let s = Status {
        schema_version: SCHEMA_VERSION,
        role: Role::Actor,
        id,
        state,
        detail,
    };
    if let Err(e) = session
        .put(keys.status(Role::Actor, id), schema::encode_json(&s))
        .wait()
    {
        tracing::warn!("publishing actor status: {e}");
    }
}

/// The actor's weights client; in lockstep (whose schedule must hold this actor's id) it
/// keeps the versions the schedule may still ask for.
pub(crate) fn weights_client(
    opts: &ActorOptions,
    uav_shape: weights::Shape,
    ugv_shape: weights::Shape,
) -> anyhow::Result<WeightsClient> {
    let sc = &opts.scenario;
    let client = WeightsClient::new(
        uav_shape,
        ugv_shape,
        schema::scenario_fingerprint(&sc.name, sc),
    );
    let Some(ls) = opts.lockstep else {
        return Ok(client);
    };
    ls.validate().map_err(anyhow::Error::msg)?;
    anyhow::ensure!(
        opts.id < ls.actors,
        "actor {}: lockstep with {} actors takes ids 0 to {}",
        opts.id,
        ls.actors,
        ls.actors - 1
    );
    Ok(client.keeping(ls.kept_versions() as usize))
}

/// Lockstep: waits until the weights version that actor `id`'s round `round` is acted
/// with has arrived for both teams, and takes it (counting it in `summary` where it is a
/// new one). False if told to stop meanwhile; an error if the version can no longer come
/// (the learner's newest is past every version kept, or of another incarnation: lockstep
/// does not follow a replaced learner).
pub(crate) fn lockstep_weights(
    ls: schema::Lockstep,
    (id, round): (u32, u64),
    (uav, ugv): (&mut Arc<TeamPolicy>, &mut Arc<TeamPolicy>),
    (client, turning, summary): (&WeightsClient, &mut Turning, &mut ActorSummary),
    stop_now: &dyn Fn() -> bool,
) -> anyhow::Result<bool> {
    let v = ls.version(id, round);
    let incarnation = uav.incarnation;
    loop {
        if let (Some(u), Some(g)) = (client.exact(Team::Uav, v), client.exact(Team::Ugv, v))
            && u.incarnation == incarnation
        {
            summary.versions_seen += (u.version != uav.version) as u64;
            *uav = u;
            *ugv = g;
            return Ok(true);
        }
        if stop_now() {
            return Ok(false);
        }
        if let (Some(newest), _) = client.latest() {
            anyhow::ensure!(
                newest.incarnation == incarnation,
                "actor {id}: lockstep: the learner was replaced (incarnation {} after {incarnation}); \
                 a run in lockstep is not resumed under running actors",
                newest.incarnation
            );
            anyhow::ensure!(
                newest.version < v + ls.kept_versions(),
                "actor {id}: lockstep: round {round} needs weights v{v}, the learner is at v{} \
                 and v{v} is no longer held (is every actor of the run on the same schedule?)",
                newest.version
            );
        }
        turning.turn()?;
        std::thread::sleep(Duration::from_micros(200));
    }
}

/// Sends the adder's batches (both teams', acted with weights `versions`) and counts them.
pub(crate) fn publish(
    link: &Link,
    adder: &mut Adder,
    versions: (u64, u64),
    summary: &mut ActorSummary,
) -> anyhow::Result<()> {
    for b in adder.take(versions) {
        match b.team {
            Team::Uav => summary.sent_uav_steps += b.steps as u64,
            Team::Ugv => summary.sent_ugv_steps += b.steps as u64,
        }
        link.session
            .put(
                link.keys.transitions(b.team, b.actor_id),
                schema::encode_bulk(&schema::Bulk::Transitions(b)),
            )
            .attachment(schema::speaker_attachment(speaker()).to_vec())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow::anyhow!("publishing transitions: {e}"))?;
        summary.sent_batches += 1;
    }
    Ok(())
}

/// Asks the learner's pool queryable for `team`'s snapshot `id`.
pub(crate) fn fetch_snapshot(
    session: &zenoh::Session,
    keys: &Keys,
    client: &WeightsClient,
    team: Team,
    id: u64,
) -> Result<TeamPolicy, String> {
    let replies = session
        .get(keys.pool_weights(team, id))
        .timeout(Duration::from_secs(2))
        .wait()
        .map_err(|e| format!("querying the pool: {e}"))?;
    match replies.recv() {
        Ok(r) => match r.result() {
            Ok(s) => client
                .decode(&s.payload().to_bytes(), Some(team))
                .map(|x| x.1),
            Err(e) => Err(format!("the learner answered an error: {e:?}")),
        },
        Err(_) => Err("no answer within 2 s".into()),
    }
}

/// The subscriptions an actor holds while it runs.
pub(crate) type Subscribers = Vec<zenoh::pubsub::Subscriber<()>>;

pub(crate) fn subscribe(
    session: &zenoh::Session,
    keys: &Keys,
    id: u32,
    client: &Arc<WeightsClient>,
    learner: &Arc<LearnerState>,
) -> anyhow::Result<Subscribers> {
    let mut subs = Vec::new();
    let c = client.clone();
    subs.push(
        session
            .declare_subscriber(keys.all_weights())
            .callback(move |s| {
                if let Err(e) = c.accept(&s.payload().to_bytes()) {
                    tracing::warn!("dropped a weights message: {e}");
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to weights: {e}"))?,
    );
    let l = learner.clone();
    subs.push(
        session
            .declare_subscriber(keys.flow())
            .callback(
                move |s| match schema::decode_json::<Flow>(&s.payload().to_bytes()) {
                    Ok(f) => l.on_flow(&f, id),
                    Err(e) => tracing::warn!("dropped a flow-control message: {e}"),
                },
            )
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to the learner's flow control: {e}"))?,
    );
    let l = learner.clone();
    subs.push(
        session
            .declare_subscriber(keys.status(Role::Learner, 0))
            .callback(move |s| {
                match schema::decode_json::<Status>(&s.payload().to_bytes()).map(|s| s.state) {
                    // The run is over: the actors leave.
                    Ok(RoleState::Finished) => l.stopped.store(true, Ordering::SeqCst),
                    // This learner is gone, another may come: wait for it.
                    Ok(RoleState::Stopped) => l.alive.store(false, Ordering::SeqCst),
                    Ok(_) => {}
                    Err(e) => tracing::warn!("dropped a learner status message: {e}"),
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to learner status: {e}"))?,
    );
    let l = learner.clone();
    let alive = session
        .liveliness()
        .declare_subscriber(keys.alive(Role::Learner, 0))
        .history(true)
        .callback(move |s| {
            let up = s.kind() == zenoh::sample::SampleKind::Put;
            l.alive.store(up, Ordering::SeqCst);
            if up {
                // A fresh learner gets the silence allowance from now.
                l.heard_ms
                    .fetch_max(l.t0.elapsed().as_millis() as u64, Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to the learner's liveliness: {e}"))?;
    subs.push(alive);
    for team in Team::ALL {
        let l = learner.clone();
        subs.push(
            session
                .declare_subscriber(keys.pool(team))
                .callback(move |s| {
                    match schema::decode_json::<schema::Pool>(&s.payload().to_bytes()) {
                        Ok(p) if p.team == team => {
                            *l.pools[team.index()]
                                .lock()
                                .unwrap_or_else(|p| p.into_inner()) = p.ids;
                        }
                        Ok(_) => tracing::warn!("dropped a pool message of the other team"),
                        Err(e) => tracing::warn!("dropped a pool message: {e}"),
                    }
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("subscribing to the {team:?} pool: {e}"))?,
        );
    }
    Ok(subs)
}

/// Asks the learner's queryable for the current weights (waiting up to 500 ms for the
/// answers), and takes what comes.
pub(crate) fn query_weights(
    session: &zenoh::Session,
    keys: &Keys,
    client: &WeightsClient,
) -> anyhow::Result<()> {
    let replies = session
        .get(keys.all_weights())
        .timeout(Duration::from_millis(500))
        .wait()
        .map_err(|e| anyhow::anyhow!("querying weights: {e}"))?;
    while let Ok(r) = replies.recv() {
        if let Ok(s) = r.result()
            && let Err(e) = client.accept(&s.payload().to_bytes())
        {
            tracing::warn!("dropped a weights reply: {e}");
        }
    }
    Ok(())
}

/// Joins the run: asks for the current weights until both teams' have arrived, and says
/// so in the actor's status, its log and `summary`; `None` if told to stop first.
pub(crate) fn join(
    link: &Link,
    client: &WeightsClient,
    opts: &ActorOptions,
    stop_now: &dyn Fn() -> bool,
    summary: &mut ActorSummary,
) -> anyhow::Result<Option<(Arc<TeamPolicy>, Arc<TeamPolicy>)>> {
    link.status(RoleState::Joining, "waiting for weights".into());
    let t0 = Instant::now();
    loop {
        if let (Some(u), Some(g)) = client.latest() {
            summary.first_version = u.version;
            summary.versions_seen = 1;
            summary.incarnations_seen = 1;
            (summary.first_incarnation, summary.last_incarnation) = (u.incarnation, u.incarnation);
            link.status(RoleState::Running, format!("weights v{}", u.version));
            tracing::info!(
                "actor {} joined with weights v{} after {:.2} s",
                opts.id,
                u.version,
                t0.elapsed().as_secs_f64()
            );
            return Ok(Some((u, g)));
        }
        if stop_now() {
            summary.rejected_weights = client.rejected();
            return Ok(None);
        }
        if let Some(other) = client.other_scenario() {
            anyhow::bail!(
                "actor {}: the learner of run `{}` trains on scenario `{other}`, this actor \
                 plays `{}`: give the actor the learner's --scenario (and --config)",
                opts.id,
                opts.run,
                schema::scenario_fingerprint(&opts.scenario.name, &opts.scenario)
            );
        }
        if t0.elapsed() > opts.join_timeout {
            anyhow::bail!(
                "actor {}: no weights from a learner of run `{}` within {:?}",
                opts.id,
                opts.run,
                opts.join_timeout
            );
        }
        query_weights(link.session, &link.keys, client)?;
        std::thread::sleep(Duration::from_millis(50));
    }
}
