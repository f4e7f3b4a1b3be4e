//! Rollout actor: steps several simulator copies with the latest policy weights of both
//! teams plus Gaussian exploration noise (decaying with the episodes the learner has
//! counted over every actor, so the schedule does not depend on how many actors and
//! copies there are), publishes transition
//! batches and per-episode metrics. A configured fraction of the copies pit the UAVs
//! against the scripted evader instead of the learning UGVs (the opponent mix).
//!
//! * On joining it asks the learner's queryable for the current weights, so a late joiner
//!   starts at once instead of waiting for the next publication; afterwards it follows
//!   every new version from the weights subscriber.
//! * It reads the learner's queue fill from `metrics/learner/0` and pauses while it is above
//!   one quarter (flow control, so that many actors do not flood one learner).
//! * It stops when its shutdown is set, when it has run `max_episodes`, or when the
//!   learner's status says `stopped`.

use anyhow::Context;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use usg_bus_schema::session::Shutdown;
use usg_bus_schema::{
    self as bus, Keys, Metrics, Role, SCHEMA_VERSION, Status, Team, TransitionBatch,
};
use usg_policy::TeamPolicy;
use usg_sim::policy::{EvaderParams, ScriptedEvader, UgvPolicy};
use usg_sim::rng::Rng;
use usg_sim::world::STREAM_UGV_POLICY;
use usg_sim::{BatchEnv, Scenario, UAV_ACT_DIM, UGV_ACT_DIM};
use zenoh::Wait;

/// Exploration noise: `σ_e = max(min_std, std · decay^e)` where e is the number of
/// episodes the learner has counted, over all actors, when an episode starts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Noise {
    /// Initial standard deviation, in action units ([-1, 1]). Default 0.3.
    pub std: f64,
    /// Factor per episode of the whole run. Default 0.9987 (σ halves in about 530
    /// episodes and reaches the floor after about 1,370).
    pub decay: f64,
    /// Floor. Default 0.05.
    pub min_std: f64,
}

impl Default for Noise {
    fn default() -> Self {
        Noise {
            std: 0.3,
            decay: 0.9987,
            min_std: 0.05,
        }
    }
}

impl Noise {
    pub fn at(&self, episode: u64) -> f64 {
        (self.std * self.decay.powf(episode as f64)).max(self.min_std)
    }
}

#[derive(Debug, Clone)]
pub struct ActorOptions {
    pub run: String,
    pub id: u32,
    pub scenario: Scenario,
    /// Seeds of this actor's episodes start at `seed_base(seed, id)`, far from the
    /// evaluation seeds (0, 1, 2, …).
    pub seed: u64,
    /// Simulator copies stepped together. Default 4.
    pub envs: usize,
    /// Steps per world in one published batch. Default 50 (a batch of `envs × 50`).
    pub flush_steps: usize,
    pub noise: Noise,
    /// Fraction of the simulator copies whose UGVs are the scripted evader instead of the
    /// learning UGVs (the opponent mix; see docs/training.md). Default 0. Their UAV
    /// transitions are published, their UGV transitions are not.
    pub scripted_ugvs: f64,
    /// Stop after this many episodes (None: until stopped).
    pub max_episodes: Option<u64>,
    /// How long to wait for the first weights before giving up.
    pub join_timeout: Duration,
}

impl ActorOptions {
    pub fn new(run: &str, id: u32, scenario: Scenario, seed: u64) -> ActorOptions {
        ActorOptions {
            run: run.into(),
            id,
            scenario,
            seed,
            envs: 4,
            flush_steps: 50,
            noise: Noise::default(),
            scripted_ugvs: 0.0,
            max_episodes: None,
            join_timeout: Duration::from_secs(120),
        }
    }
}

/// The first training seed of actor `id`.
pub fn seed_base(seed: u64, id: u32) -> u64 {
    1_000_000_000 + seed * 100_000_000 + id as u64 * 1_000_000
}

/// What an actor did, printed as JSON when it exits.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorSummary {
    pub id: u32,
    pub episodes: u64,
    pub env_steps: u64,
    pub sent_batches: u64,
    /// Steps sent per team (UAV, UGV).
    pub sent_uav_steps: u64,
    pub sent_ugv_steps: u64,
    /// Weights versions acted with: the first and the last.
    pub first_version: u64,
    pub last_version: u64,
    /// Distinct versions seen.
    pub versions_seen: u64,
    /// Weights messages that failed to decode or did not fit.
    pub rejected_weights: u64,
    /// Seconds spent paused by flow control.
    pub paused_s: f64,
}

#[derive(Default)]
struct Latest {
    uav: Option<Arc<TeamPolicy>>,
    ugv: Option<Arc<TeamPolicy>>,
}

/// Runs one actor on `session` until it is told to stop.
pub fn run(
    session: &zenoh::Session,
    opts: ActorOptions,
    shutdown: Shutdown,
) -> anyhow::Result<ActorSummary> {
    let keys = Keys::new(&opts.run).map_err(anyhow::Error::msg)?;
    let sc = opts.scenario.clone();
    sc.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    let (nu, ng) = (sc.uav.count, sc.ugv.count);
    let (ou, og) = (sc.uav_obs_dim(), sc.ugv_obs_dim());
    let uav_shape = (nu, ou, UAV_ACT_DIM);
    let ugv_shape = (ng, og, UGV_ACT_DIM);

    let latest: Arc<Mutex<Latest>> = Arc::default();
    let rejected = Arc::new(AtomicU64::new(0));
    let accept = {
        let (latest, rejected) = (latest.clone(), rejected.clone());
        move |bytes: &[u8]| {
            let w = match bus::decode_weights(bytes) {
                Ok(w) => w,
                Err(e) => {
                    rejected.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("dropped a weights message: {e}");
                    return;
                }
            };
            let shape = match w.team {
                Team::Uav => uav_shape,
                Team::Ugv => ugv_shape,
            };
            match TeamPolicy::from_weights(&w, shape) {
                Ok(p) => {
                    let mut l = latest.lock().unwrap_or_else(|p| p.into_inner());
                    let slot = match w.team {
                        Team::Uav => &mut l.uav,
                        Team::Ugv => &mut l.ugv,
                    };
                    if slot.as_ref().is_none_or(|old| old.version < p.version) {
                        *slot = Some(Arc::new(p));
                    }
                }
                Err(e) => {
                    rejected.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("weights v{} do not fit this scenario: {e}", w.version);
                }
            }
        }
    };
    let weights_sub = {
        let accept = accept.clone();
        session
            .declare_subscriber(keys.all_weights())
            .callback(move |s| accept(&s.payload().to_bytes()))
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to weights: {e}"))?
    };
    let fill_bits = Arc::new(AtomicU64::new(0f64.to_bits()));
    // Episodes of the whole run, as the learner last counted them (the noise schedule).
    let run_episodes = Arc::new(AtomicU64::new(0));
    let learner_stopped = Arc::new(AtomicBool::new(false));
    let learner_metrics_sub = {
        let (fill, run_episodes) = (fill_bits.clone(), run_episodes.clone());
        session
            .declare_subscriber(keys.metrics(Role::Learner, 0))
            .callback(move |s| {
                if let Ok(m) = bus::decode_json::<Metrics>(&s.payload().to_bytes()) {
                    if let Some(f) = m.values.get("queue_fill") {
                        fill.store(f.to_bits(), Ordering::Relaxed);
                    }
                    if let Some(&e) = m.values.get("episodes")
                        && e.is_finite()
                        && e >= 0.0
                    {
                        run_episodes.fetch_max(e as u64, Ordering::Relaxed);
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to learner metrics: {e}"))?
    };
    let learner_status_sub = {
        let stopped = learner_stopped.clone();
        session
            .declare_subscriber(keys.status(Role::Learner, 0))
            .callback(move |s| {
                if let Ok(st) = bus::decode_json::<Status>(&s.payload().to_bytes())
                    && st.state == "stopped"
                {
                    stopped.store(true, Ordering::SeqCst);
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to learner status: {e}"))?
    };
    let status = |state: &str, detail: String| {
        let s = Status {
            schema_version: SCHEMA_VERSION,
            role: Role::Actor,
            id: opts.id,
            state: state.into(),
            detail,
        };
        if let Err(e) = session
            .put(keys.status(Role::Actor, opts.id), bus::encode_json(&s))
            .wait()
        {
            tracing::warn!("publishing actor status: {e}");
        }
    };
    let stop_now = || shutdown.is_set() || learner_stopped.load(Ordering::SeqCst);

    // Join: ask for the current weights until both teams' have arrived.
    status("joining", "waiting for weights".into());
    let t0 = Instant::now();
    let mut summary = ActorSummary {
        id: opts.id,
        ..Default::default()
    };
    let (mut uav_pol, mut ugv_pol) = loop {
        {
            let l = latest.lock().unwrap_or_else(|p| p.into_inner());
            if let (Some(u), Some(g)) = (&l.uav, &l.ugv) {
                break (u.clone(), g.clone());
            }
        }
        if stop_now() {
            summary.rejected_weights = rejected.load(Ordering::Relaxed);
            return Ok(summary);
        }
        if t0.elapsed() > opts.join_timeout {
            anyhow::bail!(
                "actor {}: no weights from a learner of run `{}` within {:?}",
                opts.id,
                opts.run,
                opts.join_timeout
            );
        }
        let replies = session
            .get(keys.all_weights())
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(|e| anyhow::anyhow!("querying weights: {e}"))?;
        while let Ok(r) = replies.recv() {
            if let Ok(s) = r.result() {
                accept(&s.payload().to_bytes());
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    summary.first_version = uav_pol.version;
    summary.versions_seen = 1;
    status("running", format!("weights v{}", uav_pol.version));
    tracing::info!(
        "actor {} joined with weights v{} after {:.2} s",
        opts.id,
        uav_pol.version,
        t0.elapsed().as_secs_f64()
    );

    let n_env = opts.envs.max(1);
    let mut env = BatchEnv::new(&sc, n_env, seed_base(opts.seed, opts.id));
    // The opponent mix: the first `round(fraction × envs)` copies play the scripted evader.
    let n_scripted = (opts.scripted_ugvs.clamp(0.0, 1.0) * n_env as f64).round() as usize;
    let mut evaders: Vec<Option<ScriptedEvader>> = (0..n_env)
        .map(|k| {
            (k < n_scripted).then(|| {
                let w = &env.worlds()[k];
                let mut e =
                    ScriptedEvader::new(w.seed(), STREAM_UGV_POLICY, EvaderParams::default());
                e.reset(w);
                e
            })
        })
        .collect();
    let mut rng = Rng::new(seed_base(opts.seed, opts.id), 0xac70);
    let mut uav_obs = Vec::new();
    let mut ugv_obs = Vec::new();
    let mut uav_act = vec![0.0f32; n_env * nu * UAV_ACT_DIM];
    let mut ugv_act = vec![0.0f32; n_env * ng * UGV_ACT_DIM];
    let mut seq = 0u64;
    let mut uav_buf = Buffer::new(Team::Uav, opts.id, nu, ou, UAV_ACT_DIM);
    let mut ugv_buf = Buffer::new(Team::Ugv, opts.id, ng, og, UGV_ACT_DIM);
    let mut ep_stats = vec![EpStats::default(); n_env];
    let flush_at = opts.flush_steps.max(1) * n_env;
    // Publishes both teams' buffered steps as batch `seq`, counting what was sent.
    let flush = |uav: &mut Buffer,
                 ugv: &mut Buffer,
                 seq: u64,
                 (uav_version, ugv_version): (u64, u64),
                 summary: &mut ActorSummary|
     -> anyhow::Result<()> {
        for (team, buf, ver) in [(Team::Uav, uav, uav_version), (Team::Ugv, ugv, ugv_version)] {
            if buf.steps == 0 {
                continue;
            }
            let b = buf.take(seq, ver);
            match team {
                Team::Uav => summary.sent_uav_steps += b.steps as u64,
                Team::Ugv => summary.sent_ugv_steps += b.steps as u64,
            }
            session
                .put(
                    keys.transitions(team),
                    bus::encode_bulk(&bus::Bulk::Transitions(b)),
                )
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .wait()
                .map_err(|e| anyhow::anyhow!("publishing transitions: {e}"))?;
            summary.sent_batches += 1;
        }
        Ok(())
    };
    'episodes: loop {
        let sigma = opts.noise.at(run_episodes.load(Ordering::Relaxed)) as f32;
        loop {
            if stop_now() {
                break 'episodes;
            }
            // Flow control: wait while the learner's queue is more than a quarter full.
            let pause = Instant::now();
            while f64::from_bits(fill_bits.load(Ordering::Relaxed)) > 0.25 && !stop_now() {
                std::thread::sleep(Duration::from_millis(2));
            }
            summary.paused_s += pause.elapsed().as_secs_f64();
            // Follow new weights.
            {
                let l = latest.lock().unwrap_or_else(|p| p.into_inner());
                if let Some(u) = &l.uav
                    && u.version != uav_pol.version
                {
                    uav_pol = u.clone();
                    summary.versions_seen += 1;
                }
                if let Some(g) = &l.ugv
                    && g.version != ugv_pol.version
                {
                    ugv_pol = g.clone();
                }
            }
            env.gather_uav_obs(&mut uav_obs);
            env.gather_ugv_obs(&mut ugv_obs);
            for k in 0..n_env {
                let ua = &mut uav_act[k * nu * UAV_ACT_DIM..(k + 1) * nu * UAV_ACT_DIM];
                uav_pol.act(&uav_obs[k * nu * ou..(k + 1) * nu * ou], ua);
                let ga = &mut ugv_act[k * ng * UGV_ACT_DIM..(k + 1) * ng * UGV_ACT_DIM];
                let go = &ugv_obs[k * ng * og..(k + 1) * ng * og];
                match &mut evaders[k] {
                    Some(e) => e.act(&env.worlds()[k], go, ga),
                    None => {
                        ugv_pol.act(go, ga);
                        for a in ga.iter_mut() {
                            *a = (*a + sigma * rng.normal() as f32).clamp(-1.0, 1.0);
                        }
                    }
                }
            }
            for a in uav_act.iter_mut() {
                *a = (*a + sigma * rng.normal() as f32).clamp(-1.0, 1.0);
            }
            env.step(&uav_act, &ugv_act);
            summary.env_steps += n_env as u64;
            for (k, w) in env.worlds().iter().enumerate() {
                let info = env.infos()[k];
                let member = w.member_reward();
                let ugv_r = w.ugv_reward();
                uav_buf.push(
                    &uav_obs[k * nu * ou..(k + 1) * nu * ou],
                    &uav_act[k * nu * UAV_ACT_DIM..(k + 1) * nu * UAV_ACT_DIM],
                    member,
                    info.team_reward,
                    w.uav_obs(),
                );
                let ugv_mean = ugv_r.iter().sum::<f32>() / ng.max(1) as f32;
                if evaders[k].is_none() {
                    ugv_buf.push(
                        &ugv_obs[k * ng * og..(k + 1) * ng * og],
                        &ugv_act[k * ng * UGV_ACT_DIM..(k + 1) * ng * UGV_ACT_DIM],
                        ugv_r,
                        ugv_mean,
                        w.ugv_obs(),
                    );
                }
                let e = &mut ep_stats[k];
                e.team += info.team_reward as f64;
                e.member += member.iter().map(|&x| x as f64).sum::<f64>() / nu.max(1) as f64;
                e.ugv += ugv_mean as f64;
            }
            if uav_buf.steps >= flush_at {
                let versions = (uav_pol.version, ugv_pol.version);
                flush(&mut uav_buf, &mut ugv_buf, seq, versions, &mut summary)?;
                seq += 1;
            }
            if env.worlds().iter().any(|w| w.done()) {
                break;
            }
        }
        // Every world ends together (episodes have one length): report each.
        for (k, w) in env.worlds().iter().enumerate() {
            if !w.done() {
                continue;
            }
            let e = std::mem::take(&mut ep_stats[k]);
            let mut v = BTreeMap::new();
            v.insert("episode_reward".into(), e.team);
            v.insert("member_reward".into(), e.member);
            v.insert("ugv_reward".into(), e.ugv);
            v.insert("win".into(), if w.uav_win() { 1.0 } else { 0.0 });
            v.insert("lock_events".into(), w.lock_events().len() as f64);
            if let Some(t) = w.lock_events().first() {
                v.insert("first_lock_s".into(), *t);
            }
            v.insert("noise_std".into(), sigma as f64);
            let scripted = evaders[k].is_some();
            v.insert("scripted_ugvs".into(), if scripted { 1.0 } else { 0.0 });
            v.insert("weights_version".into(), uav_pol.version as f64);
            for (name, x) in w.counters().terms.named() {
                v.insert(format!("r_{name}"), x);
            }
            let m = Metrics {
                schema_version: SCHEMA_VERSION,
                role: Role::Actor,
                id: opts.id,
                step: summary.env_steps,
                values: v,
            };
            session
                .put(keys.metrics(Role::Actor, opts.id), bus::encode_json(&m))
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .wait()
                .map_err(|e| anyhow::anyhow!("publishing episode metrics: {e}"))?;
            summary.episodes += 1;
        }
        env.reset_done();
        for (e, w) in evaders.iter_mut().zip(env.worlds()) {
            if let Some(e) = e {
                *e = ScriptedEvader::new(w.seed(), STREAM_UGV_POLICY, EvaderParams::default());
                e.reset(w);
            }
        }
        if opts.max_episodes.is_some_and(|m| summary.episodes >= m) {
            break;
        }
    }
    // Whatever is buffered goes out before leaving.
    if uav_buf.steps > 0 && !learner_stopped.load(Ordering::SeqCst) {
        let versions = (uav_pol.version, ugv_pol.version);
        flush(&mut uav_buf, &mut ugv_buf, seq, versions, &mut summary)
            .context("flushing the last batch")?;
    }
    summary.last_version = uav_pol.version;
    summary.rejected_weights = rejected.load(Ordering::Relaxed);
    status(
        "stopped",
        serde_json::to_string(&summary).unwrap_or_default(),
    );
    drop((weights_sub, learner_metrics_sub, learner_status_sub));
    Ok(summary)
}

#[derive(Clone, Default)]
struct EpStats {
    team: f64,
    member: f64,
    ugv: f64,
}

/// Transitions of one team waiting to be published.
struct Buffer {
    batch: TransitionBatch,
    steps: usize,
}

impl Buffer {
    fn new(team: Team, actor_id: u32, n: usize, obs_dim: usize, act_dim: usize) -> Buffer {
        Buffer {
            batch: TransitionBatch {
                team,
                actor_id,
                policy_version: 0,
                seq: 0,
                steps: 0,
                n_agents: n as u16,
                obs_dim: obs_dim as u16,
                act_dim: act_dim as u16,
                obs: Vec::new(),
                act: Vec::new(),
                reward: Vec::new(),
                team_reward: Vec::new(),
                next_obs: Vec::new(),
                terminal: Vec::new(),
            },
            steps: 0,
        }
    }

    fn push(&mut self, obs: &[f32], act: &[f32], reward: &[f32], team: f32, next_obs: &[f32]) {
        let b = &mut self.batch;
        b.obs.extend_from_slice(obs);
        b.act.extend_from_slice(act);
        b.reward.extend_from_slice(reward);
        b.team_reward.push(team);
        b.next_obs.extend_from_slice(next_obs);
        // Episodes end only at the time limit: never terminal.
        b.terminal.push(false);
        self.steps += 1;
    }

    fn take(&mut self, seq: u64, version: u64) -> TransitionBatch {
        let empty = Buffer::new(
            self.batch.team,
            self.batch.actor_id,
            self.batch.n_agents as usize,
            self.batch.obs_dim as usize,
            self.batch.act_dim as usize,
        );
        let mut b = std::mem::replace(&mut self.batch, empty.batch);
        b.steps = self.steps as u32;
        b.seq = seq;
        b.policy_version = version;
        self.steps = 0;
        b
    }
}
