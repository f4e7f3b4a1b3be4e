//! `usg eval` and `usg record`: a matchup played on held-out seeds, summarised or recorded
//! step by step.

use crate::{ci_eval, roles};
use anyhow::{Context, Result, bail};
use std::path::Path;
use usg_sim::Scenario;
use usg_sim::eval::{EvalSummary, PolicySpec, evaluate};
use usg_sim::record::record_episode;

/// Who plays whom, where.
#[derive(clap::Args)]
pub struct Matchup {
    /// UAV policy: `random`, `scripted`, a checkpoint file or a `usg train` output folder.
    #[arg(long, default_value = "scripted")]
    pub uav: String,
    /// UGV policy: `random`, `scripted`, a checkpoint file or a `usg train` output folder.
    #[arg(long, default_value = "scripted")]
    pub ugv: String,
    /// Built-in scenario `1` or `2` (or the presets `1-paper-time`, `2-paper-time`), or a TOML file.
    #[arg(long, default_value = "1")]
    pub scenario: String,
}

impl Matchup {
    /// The scenario and both sides' policies (loading checkpoints and checking they fit).
    fn resolve(&self) -> Result<(Scenario, PolicySpec, PolicySpec)> {
        let sc = Scenario::resolve(&self.scenario)?;
        let uav = roles::resolve_policy(&self.uav, &sc)?;
        let ugv = roles::resolve_policy(&self.ugv, &sc)?;
        Ok((sc, uav, ugv))
    }
}

/// `usg eval`: the held-out evaluation, with the commander in the loop where asked for.
pub fn command(
    m: &Matchup,
    episodes: u64,
    seed: u64,
    json: bool,
    commander: Option<roles::CommanderMode>,
    ask_every: Option<f64>,
    c: &roles::CommanderArgs,
) -> Result<()> {
    let (sc, uav, ugv) = m.resolve()?;
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let bar = roles::episode_bar(episodes, format!("{} {uav} vs {ugv}", sc.name));
    let tick = |n| bar.set_position(n);
    let (outcomes, link) = match commander {
        None => (evaluate(&sc, &uav, &ugv, episodes, seed, &tick), None),
        Some(roles::CommanderMode::Oracle) => {
            let mu = ci_eval::mu_ci_of(std::path::Path::new(&m.uav), sc.uav.count)?;
            let ask = match ask_every {
                Some(seconds) => usg_actor::interaction::AskRule::Every { seconds },
                None => usg_actor::interaction::AskRule::Learned { every_s: 1.0 },
            };
            let oracle = c.oracle()?;
            let (o, l) = ci_eval::evaluate(
                &sc,
                &uav,
                &ugv,
                episodes,
                seed,
                &oracle,
                ask,
                mu.as_ref(),
                &tick,
            )?;
            (o, Some(l))
        }
    };
    bar.finish_and_clear();
    let s = EvalSummary::from_outcomes(&sc, &uav, &ugv, seed, &outcomes);
    if json {
        let mut v = serde_json::to_value(&s)?;
        if let (Some(l), Some(obj)) = (&link, v.as_object_mut()) {
            obj.insert("interaction".into(), serde_json::to_value(l)?);
        }
        println!("{v}");
    } else {
        print_summary(&s, &sc);
        if let Some(l) = &link {
            let n = &l.counts;
            println!(
                "commander: {} requests ({:.1} an episode, asked by {}), {} applied, {} unanswered; {} beliefs corrected, their position error {:.1} m before and {:.1} m after where the group had one ({}), {:.1} m after over all",
                n.requests,
                l.requests_per_episode,
                l.rule,
                n.applied,
                n.unanswered,
                n.told,
                n.error_before / n.told_known.max(1) as f64,
                n.error_after_known / n.told_known.max(1) as f64,
                n.told_known,
                n.error_after / n.told.max(1) as f64
            );
            let pct =
                |r: &Option<f64>| r.map_or("–".to_string(), |r| format!("{:.0}%", 100.0 * r));
            let by: Vec<String> = l
                .ask_rate_by_situation
                .iter()
                .map(|(k, r)| format!("{k} {}", pct(r)))
                .collect();
            println!(
                "UAV decisions that asked: {}; by third of the episode {}",
                by.join(", "),
                l.ask_rate_by_third
                    .iter()
                    .map(pct)
                    .collect::<Vec<_>>()
                    .join(" / ")
            );
        }
    }
    Ok(())
}

fn print_summary(s: &EvalSummary, sc: &Scenario) {
    println!(
        "{}: UAV {} vs UGV {}, {} episodes from seed {} ({} s each)",
        s.scenario,
        s.uav_policy,
        s.ugv_policy,
        s.episodes,
        s.seed0,
        sc.episode_seconds()
    );
    println!(
        "  win rate            {:.1}%  (95% Wilson interval {:.1}% – {:.1}%; {} wins; a win is {} simultaneous lock{})",
        100.0 * s.win_rate,
        100.0 * s.win_ci[0],
        100.0 * s.win_ci[1],
        s.wins,
        sc.lock.win_locks,
        if sc.lock.win_locks == 1 { "" } else { "s" }
    );
    for k in 0..3 {
        let label = ["1st", "2nd", "3rd"][k];
        match s.lock_times[k] {
            Some(t) => println!(
                "  {label} simultaneous lock  mean {:.2} s over the {} episodes that reach it",
                t, s.lock_counts[k]
            ),
            None => println!("  {label} simultaneous lock  never reached"),
        }
        if let Some(l) = s.lock_survival.map(|l| l[k]) {
            println!(
                "      over every episode  {:.1}% reach it; restricted mean {:.1} s, median {} (censored at the episode's end)",
                100.0 * l.reached,
                l.restricted_mean,
                l.median
                    .map_or("not reached by half".into(), |m| format!("{m:.1} s"))
            );
        }
    }
    println!(
        "  one UGV locked      {:.1}% of steps (the one-lock trap's signature)",
        100.0 * s.one_lock_fraction
    );
    if let Some(x) = s.uav_saturation {
        println!(
            "  UAV actions saturated {:.1}% of values (|a| > 0.99)",
            100.0 * x
        );
    }
    println!("  mean team reward    {:.1}", s.mean_team_reward);
    let terms: Vec<String> = s
        .mean_reward_terms
        .iter()
        .filter(|(_, v)| v.abs() >= 0.05)
        .map(|(k, v)| format!("{k} {v:.1}"))
        .collect();
    println!("  reward by term      {}", terms.join(", "));
    println!(
        "  separation violations per episode (pair-steps)  UAV {:.0}  UGV {:.0}",
        s.mean_uav_separation_violations, s.mean_ugv_separation_violations
    );
}

/// `usg record`: one episode of the matchup, every step written as JSON to `out`.
pub fn record(m: &Matchup, seed: u64, out: &Path) -> Result<()> {
    let (sc, uav, ugv) = m.resolve()?;
    let mut u = uav.uav_policy(seed);
    let mut g = ugv.ugv_policy(seed);
    let rec = record_episode(
        &sc,
        seed,
        u.as_mut(),
        g.as_mut(),
        &uav.to_string(),
        &ugv.to_string(),
    );
    let text = serde_json::to_string(&rec)?;
    std::fs::write(out, text).with_context(|| format!("writing {}", out.display()))?;
    println!(
        "wrote {} ({} steps, {}; simultaneous locks at {:?} s)",
        out.display(),
        rec.steps.len(),
        if rec.win { "UAVs win" } else { "UGVs escape" },
        rec.lock_events
    );
    Ok(())
}
