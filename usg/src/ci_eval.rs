//! `usg eval --commander oracle`: the held-out evaluation with the commander in the loop,
//! in-process and deterministic. Each episode runs one simulator copy with the actors'
//! interaction logic ([`usg_actor::interaction`]) and the oracle answering at once (its
//! answers still apply `delay` later in simulated time), so no bus timing enters the
//! result. A CI checkpoint asks as its μ_CI says, without exploration; `--ask-every`
//! asks on a fixed schedule instead.

use anyhow::{Result, bail};
use rayon::prelude::*;
use serde::Serialize;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use usg_actor::interaction::{
    AskRule, Interaction, InteractionCounts, InteractionOptions, Situation,
};
use usg_commander::{Oracle, OracleConfig};
use usg_learner::checkpoint::Checkpoint;
use usg_policy::CiPolicy;
use usg_sim::eval::{EpisodeOutcome, PolicySpec};
use usg_sim::{Scenario, UAV_ACT_DIM, UGV_ACT_DIM, World};

/// μ_CI of a checkpoint (a run folder or file), for evaluation: no exploration.
pub fn mu_ci_of(path: &Path, n_uav: usize) -> Result<Option<CiPolicy>> {
    if !path.exists() {
        return Ok(None);
    }
    let c = Checkpoint::load(path).map_err(anyhow::Error::msg)?;
    let Some((tensors, _)) = c.ci else {
        return Ok(None);
    };
    let w = usg_bus_schema::Weights {
        team: usg_bus_schema::Team::Uav,
        version: c.counters.version,
        algo: "mu-ci".into(),
        incarnation: 0,
        scenario: String::new(),
        tensors,
    };
    let mut p = CiPolicy::from_weights(&w, n_uav).map_err(|e| anyhow::anyhow!("{e}"))?;
    p.explore = 0.0;
    Ok(Some(p))
}

/// The exchanges of an evaluation, summed over its episodes.
#[derive(Debug, Clone, Default, Serialize)]
pub struct EvalInteraction {
    pub rule: &'static str,
    pub counts: InteractionCounts,
    /// Requests per episode.
    pub requests_per_episode: f64,
    /// The fraction of UAV decisions that asked, by situation (`none_seen`,
    /// `seen_before`, `detected`, `holding`; null where none was decided) and by third
    /// of the episode: a fixed schedule asks at every decision, a learned strategy where
    /// μ_CI values asking.
    pub ask_rate_by_situation: std::collections::BTreeMap<&'static str, Option<f64>>,
    pub ask_rate_by_third: [Option<f64>; 3],
}

/// Plays `episodes` episodes on seeds `seed0…` with the commander in the loop.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    sc: &Scenario,
    uav: &PolicySpec,
    ugv: &PolicySpec,
    episodes: u64,
    seed0: u64,
    oracle: &OracleConfig,
    ask: AskRule,
    mu_ci: Option<&CiPolicy>,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<(Vec<EpisodeOutcome>, EvalInteraction)> {
    if let AskRule::Learned { .. } = ask
        && mu_ci.is_none()
    {
        bail!(
            "this UAV policy has no interaction strategy μ_CI: give --ask-every to ask on a schedule"
        );
    }
    let oracle = Oracle::new(oracle.clone()).map_err(anyhow::Error::msg)?;
    let done = AtomicU64::new(0);
    let opts = InteractionOptions {
        ask,
        oracle_truth: true,
        ..InteractionOptions::default()
    };
    let results: Vec<(EpisodeOutcome, InteractionCounts)> = (0..episodes)
        .into_par_iter()
        .map(|k| {
            let seed = seed0.wrapping_add(k);
            let out = episode(sc, seed, uav, ugv, &oracle, opts, mu_ci);
            progress(done.fetch_add(1, Ordering::Relaxed) + 1);
            out
        })
        .collect();
    let mut counts = InteractionCounts::default();
    for (_, c) in &results {
        counts.add(c);
    }
    let n = episodes.max(1) as f64;
    let (by_situation, by_third) = counts.ask_rates();
    let summary = EvalInteraction {
        ask_rate_by_situation: Situation::ALL
            .iter()
            .map(|s| s.name())
            .zip(by_situation)
            .collect(),
        ask_rate_by_third: by_third,
        rule: match ask {
            AskRule::Never => "never",
            AskRule::Every { .. } => "schedule",
            AskRule::Learned { .. } => "mu_ci",
        },
        requests_per_episode: counts.requests as f64 / n,
        counts,
    };
    Ok((results.into_iter().map(|(o, _)| o).collect(), summary))
}

fn episode(
    sc: &Scenario,
    seed: u64,
    uav: &PolicySpec,
    ugv: &PolicySpec,
    oracle: &Oracle,
    opts: InteractionOptions,
    mu_ci: Option<&CiPolicy>,
) -> (EpisodeOutcome, InteractionCounts) {
    let mut world = World::new(sc, seed);
    let mut u = uav.uav_policy(seed);
    let mut g = ugv.ugv_policy(seed);
    u.reset(&world);
    g.reset(&world);
    let mut link = Interaction::new(opts, 0, 1);
    if let Some(p) = mu_ci {
        link.set_policy(p.clone());
    }
    let mut ua = vec![0.0f32; sc.uav.count * UAV_ACT_DIM];
    let mut ga = vec![0.0f32; sc.ugv.count * UGV_ACT_DIM];
    while !world.done() {
        link.before_step(std::slice::from_mut(&mut world));
        u.act(&world, world.uav_obs(), &mut ua);
        g.act(&world, world.ugv_obs(), &mut ga);
        let info = world.step(&ua, &ga);
        for o in link.after_step(std::slice::from_ref(&world), &[info.team_reward]) {
            if let Some(t) = &o.truth
                && let Ok(i) = oracle.answer(&o.report, t)
            {
                link.deliver(i);
            }
        }
    }
    let counts = link.finish_episode(0);
    (EpisodeOutcome::of(&world), counts)
}
