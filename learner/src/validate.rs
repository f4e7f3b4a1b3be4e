//! Evaluation during training: the current actors, without exploration noise, on validation
//! seeds against the scripted evader and against the current UGVs; and the (PB-)critic's
//! value of the states those episodes visit against the discounted return that followed
//! (Monte-Carlo), the over-estimation diagnostic of TD3's Fig. 1.
//!
//! Runs on its own thread from [`crate::service`], with plain-Rust copies of the networks,
//! so the learner keeps training while it plays.

use crate::maddpg::{CriticInput, CriticReward, TeamSpec};
use rayon::prelude::*;
use std::sync::Arc;
use usg_policy::{InferenceMlp, TeamPolicy};
use usg_sim::config::{UAV_ACT_DIM, UGV_ACT_DIM};
use usg_sim::policy::{EvaderParams, ScriptedEvader, UgvPolicy};
use usg_sim::world::STREAM_UGV_POLICY;
use usg_sim::{Scenario, World};

/// What one evaluation plays with.
pub struct Candidate {
    /// UAV updates of the evaluated weights.
    pub updates: u64,
    pub uav: Arc<TeamPolicy>,
    pub ugv: Arc<TeamPolicy>,
    /// The UAVs' (PB-)critic and what it learns.
    pub critic: InferenceMlp,
    pub spec: TeamSpec,
    pub gamma: f32,
}

/// What one evaluation found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Validation {
    pub updates: u64,
    pub episodes: u64,
    /// Win rate against the scripted evader, and against the current UGVs.
    pub win_scripted: f64,
    pub win_self: f64,
    /// Mean team reward of the episodes against the scripted evader.
    pub team_reward_scripted: f64,
    /// Mean over sampled steps and agents of the critic's `Q(s, μ(s))`, of the discounted
    /// return that followed, and of their difference (positive: over-estimation). Measured
    /// on the episodes against the scripted evader, at every 10th step while the rest of the
    /// episode still holds 99% of the discount mass.
    pub q_pred: f64,
    pub q_mc: f64,
    pub q_bias: f64,
}

/// Plays `episodes` validation episodes from `seed0` against each opponent.
pub fn validate(sc: &Scenario, c: &Candidate, episodes: u64, seed0: u64) -> Validation {
    let scripted: Vec<Episode> = (0..episodes)
        .into_par_iter()
        .map(|k| play(sc, c, seed0 + k, true))
        .collect();
    let own: Vec<Episode> = (0..episodes)
        .into_par_iter()
        .map(|k| play(sc, c, seed0 + k, false))
        .collect();
    let n = episodes.max(1) as f64;
    let rate = |v: &[Episode]| v.iter().filter(|e| e.win).count() as f64 / n;
    let (mut qp, mut qm, mut count) = (0.0, 0.0, 0u64);
    for e in &scripted {
        qp += e.q_pred;
        qm += e.q_mc;
        count += e.q_count;
    }
    let cnt = count.max(1) as f64;
    Validation {
        updates: c.updates,
        episodes,
        win_scripted: rate(&scripted),
        win_self: rate(&own),
        team_reward_scripted: scripted.iter().map(|e| e.team_reward).sum::<f64>() / n,
        q_pred: qp / cnt,
        q_mc: qm / cnt,
        q_bias: (qp - qm) / cnt,
    }
}

struct Episode {
    win: bool,
    team_reward: f64,
    /// Sums over the sampled (step, agent) pairs, and their count.
    q_pred: f64,
    q_mc: f64,
    q_count: u64,
}

fn play(sc: &Scenario, c: &Candidate, seed: u64, scripted: bool) -> Episode {
    let mut world = World::new(sc, seed);
    let mut evader = scripted.then(|| {
        let mut e = ScriptedEvader::new(seed, STREAM_UGV_POLICY, EvaderParams::default());
        e.reset(&world);
        e
    });
    let (nu, ng) = (sc.uav.count, sc.ugv.count);
    let o = sc.uav_obs_dim();
    let mut ua = vec![0.0f32; nu * UAV_ACT_DIM];
    let mut ga = vec![0.0f32; ng * UGV_ACT_DIM];
    let steps = sc.episode.steps as usize;
    let gamma = c.gamma as f64;
    // Steps whose return is measured: every 10th, while γ^(T−t) ≤ 1%.
    let horizon = if gamma < 1.0 {
        ((0.01f64).ln() / gamma.ln()).ceil() as usize
    } else {
        steps
    };
    let last_sampled = steps.saturating_sub(horizon);
    let mut preds: Vec<(usize, Vec<f32>)> = Vec::new();
    let mut rewards: Vec<Vec<f32>> = Vec::with_capacity(steps);
    let mut input = Vec::new();
    let mut q = [0.0f32];
    let mut team_reward = 0.0;
    while !world.done() {
        let t = world.step_index() as usize;
        c.uav.act(world.uav_obs(), &mut ua);
        match &mut evader {
            Some(e) => e.act(&world, world.ugv_obs(), &mut ga),
            None => c.ugv.act(world.ugv_obs(), &mut ga),
        }
        if t % 10 == 0 && t < last_sampled && nu > 0 {
            let obs = world.uav_obs();
            let mut qs = Vec::with_capacity(nu);
            for i in 0..nu {
                input.clear();
                match c.spec.critic_input {
                    CriticInput::Joint => {
                        input.extend_from_slice(obs);
                        input.extend_from_slice(&ua);
                    }
                    CriticInput::Local => {
                        input.extend_from_slice(&obs[i * o..(i + 1) * o]);
                        input.extend_from_slice(&ua[i * UAV_ACT_DIM..(i + 1) * UAV_ACT_DIM]);
                    }
                }
                c.critic.forward(i, &input, &mut q);
                qs.push(q[0]);
            }
            preds.push((t, qs));
        }
        let info = world.step(&ua, &ga);
        team_reward += info.team_reward as f64;
        let member = world.member_reward();
        rewards.push(
            (0..nu)
                .map(|i| match c.spec.critic_reward {
                    CriticReward::Team => info.team_reward,
                    CriticReward::TeamPlusOwn => info.team_reward + member[i],
                    CriticReward::Own => member[i],
                })
                .collect(),
        );
    }
    // Discounted returns from every step, backwards.
    let mut ret = vec![vec![0.0f64; nu]; rewards.len() + 1];
    for t in (0..rewards.len()).rev() {
        for i in 0..nu {
            ret[t][i] = rewards[t][i] as f64 + gamma * ret[t + 1][i];
        }
    }
    let (mut qp, mut qm, mut cnt) = (0.0, 0.0, 0);
    for (t, qs) in &preds {
        for (i, &qv) in qs.iter().enumerate() {
            qp += qv as f64;
            qm += ret[*t][i];
            cnt += 1;
        }
    }
    Episode {
        win: world.uav_win(),
        team_reward,
        q_pred: qp,
        q_mc: qm,
        q_count: cnt,
    }
}
