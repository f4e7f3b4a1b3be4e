//! `usg compare`: the paper's comparison figures and table from run folders. Per group of
//! runs (an algorithm or an ablation, several training seeds): the held-out win rate of
//! each run's final checkpoint, drawn as bars with every run's dot and the min–max of the
//! group (Fig. 16), the team reward per held-out episode as box plots (Figs. 14 and 15),
//! and a markdown table with the pooled win rate and its 95% Wilson interval and the
//! 1st / 2nd / 3rd simultaneous-lock times (the paper's tables).
//!
//! Each run is evaluated once per (opponent, scenario, episodes, seed) and checkpoint: the
//! result is kept in the run folder as `compare-<opponent>-<scenario>-<episodes>-<seed>.json`
//! and reused while the checkpoint is the same.

use crate::curves::{Group, colour};
use crate::roles;
use anyhow::{Context, Result, bail};
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use usg_sim::Scenario;
use usg_sim::eval::{LockSurvival, evaluate, wilson_interval};

/// Whom each run's UAVs play.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Opponent {
    /// The scripted evader.
    Scripted,
    /// The run's own final UGVs.
    Own,
}

/// One run's held-out evaluation, as cached in its folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunResult {
    /// The UAV policy's label (algorithm, checkpoint, version): the cache key.
    pub uav_policy: String,
    pub ugv_policy: String,
    pub episodes: u64,
    pub wins: u64,
    /// Start times of the simultaneous lock events of each episode, seconds.
    pub lock_times: Vec<Vec<f64>>,
    /// Summed team reward of each episode.
    pub team_rewards: Vec<f64>,
}

impl RunResult {
    fn win_rate(&self) -> f64 {
        self.wins as f64 / self.episodes.max(1) as f64
    }
}

/// Evaluates (or reads back) one run.
fn run_result(
    dir: &Path,
    sc: &Scenario,
    scenario_arg: &str,
    vs: Opponent,
    episodes: u64,
    seed: u64,
) -> Result<RunResult> {
    let uav = roles::resolve_policy(&dir.to_string_lossy(), sc)
        .with_context(|| format!("loading the UAVs of {}", dir.display()))?;
    let ugv = match vs {
        Opponent::Scripted => roles::resolve_policy("scripted", sc)?,
        Opponent::Own => roles::resolve_policy(&dir.to_string_lossy(), sc)?,
    };
    let safe: String = scenario_arg
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    let vs_name = match vs {
        Opponent::Scripted => "scripted",
        Opponent::Own => "own",
    };
    let cache = dir.join(format!("compare-{vs_name}-{safe}-{episodes}-{seed}.json"));
    let (uav_label, ugv_label) = (uav.to_string(), ugv.to_string());
    if let Ok(text) = std::fs::read_to_string(&cache)
        && let Ok(r) = serde_json::from_str::<RunResult>(&text)
        && r.uav_policy == uav_label
        && r.ugv_policy == ugv_label
        && r.episodes == episodes
    {
        return Ok(r);
    }
    let bar = roles::episode_bar(episodes, format!("{} vs {vs_name}", dir.display()));
    let outcomes = evaluate(sc, &uav, &ugv, episodes, seed, &|n| bar.set_position(n));
    bar.finish_and_clear();
    let r = RunResult {
        uav_policy: uav_label,
        ugv_policy: ugv_label,
        episodes,
        wins: outcomes.iter().filter(|o| o.win).count() as u64,
        lock_times: outcomes.iter().map(|o| o.lock_times.clone()).collect(),
        team_rewards: outcomes.iter().map(|o| o.team_reward).collect(),
    };
    if let Err(e) = std::fs::write(&cache, serde_json::to_vec(&r)?) {
        tracing::warn!("not caching {}: {e}", cache.display());
    }
    Ok(r)
}

/// One group's figures.
#[derive(Debug, Clone, Serialize)]
pub struct GroupResult {
    pub label: String,
    pub runs: Vec<PathBuf>,
    /// Each run's win rate.
    pub win_rates: Vec<f64>,
    /// All runs' episodes pooled: wins, episodes, the 95% Wilson interval.
    pub wins: u64,
    pub episodes: u64,
    pub win_ci: [f64; 2],
    /// Mean start of the 1st, 2nd, 3rd simultaneous lock over the pooled episodes that
    /// reach it, and how many do.
    pub lock_times: [Option<f64>; 3],
    pub lock_counts: [u64; 3],
    /// The time to the 1st, 2nd, 3rd simultaneous lock over every pooled episode, those
    /// that never reach it censored at the episode's end (the same episodes in every
    /// group, where `lock_times` averages different subsets).
    pub lock_survival: [LockSurvival; 3],
    /// Team reward per episode, pooled: mean, standard deviation, and the five numbers of
    /// the box (5th, 25th, 50th, 75th, 95th percentile).
    pub reward_mean: f64,
    pub reward_sd: f64,
    pub reward_box: [f64; 5],
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let at = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (at - lo as f64)
}

/// `horizon`: the episodes' length, seconds (every evaluated episode is played to it).
fn summarise(g: &Group, runs: &[RunResult], horizon: f64) -> GroupResult {
    let wins: u64 = runs.iter().map(|r| r.wins).sum();
    let episodes: u64 = runs.iter().map(|r| r.episodes).sum();
    let (lo, hi) = wilson_interval(wins, episodes);
    let mut lock_times = [None; 3];
    let mut lock_counts = [0u64; 3];
    for k in 0..3 {
        let t: Vec<f64> = runs
            .iter()
            .flat_map(|r| r.lock_times.iter().filter_map(move |l| l.get(k).copied()))
            .collect();
        lock_counts[k] = t.len() as u64;
        if !t.is_empty() {
            lock_times[k] = Some(t.iter().sum::<f64>() / t.len() as f64);
        }
    }
    let lock_survival = LockSurvival::per_lock(
        runs.iter()
            .flat_map(|r| r.lock_times.iter())
            .map(|l| (&l[..], horizon)),
        horizon,
    );
    let mut rewards: Vec<f64> = runs.iter().flat_map(|r| r.team_rewards.clone()).collect();
    rewards.retain(|x| x.is_finite());
    rewards.sort_by(|a, b| a.total_cmp(b));
    let n = rewards.len().max(1) as f64;
    let mean = rewards.iter().sum::<f64>() / n;
    let sd = (rewards.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    GroupResult {
        label: g.label.clone(),
        runs: g.runs.clone(),
        win_rates: runs.iter().map(RunResult::win_rate).collect(),
        wins,
        episodes,
        win_ci: [lo, hi],
        lock_times,
        lock_counts,
        lock_survival,
        reward_mean: mean,
        reward_sd: sd,
        reward_box: [0.05, 0.25, 0.5, 0.75, 0.95].map(|q| percentile(&rewards, q)),
    }
}

/// Evaluates every run of every group and writes `{out}-wins.png` and `{out}-rewards.png`;
/// returns the groups' figures.
pub fn compare(
    groups: &[Group],
    scenario_arg: &str,
    vs: Opponent,
    episodes: u64,
    seed: u64,
    out: &Path,
) -> Result<Vec<GroupResult>> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let sc = Scenario::resolve(scenario_arg)?;
    let mut results = Vec::new();
    for g in groups {
        let runs = g
            .runs
            .iter()
            .map(|d| run_result(d, &sc, scenario_arg, vs, episodes, seed))
            .collect::<Result<Vec<_>>>()?;
        results.push(summarise(g, &runs, sc.episode_seconds()));
    }
    let vs_text = match vs {
        Opponent::Scripted => "the scripted evader",
        Opponent::Own => "each run's own UGVs",
    };
    let title = format!(
        "{}: held-out win rate against {vs_text} ({episodes} episodes per run from seed {seed})",
        sc.name
    );
    draw_wins(&results, &title, &suffixed(out, "wins"))?;
    let title = format!(
        "{}: team reward per held-out episode against {vs_text}",
        sc.name
    );
    draw_rewards(&results, &title, &suffixed(out, "rewards"))?;
    Ok(results)
}

/// `usg compare`: the figures, then the table (or the groups as JSON).
pub fn command(
    groups: &[Group],
    scenario: &str,
    vs: Opponent,
    episodes: u64,
    seed: u64,
    out: &Path,
    json: bool,
) -> Result<()> {
    let r = compare(groups, scenario, vs, episodes, seed, out)?;
    if json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        print!("{}", table(&r));
        println!(
            "wrote {} and {}",
            suffixed(out, "wins").display(),
            suffixed(out, "rewards").display()
        );
    }
    Ok(())
}

/// `runs/fig` → `runs/fig-wins.png`.
pub fn suffixed(out: &Path, what: &str) -> PathBuf {
    let stem = out.file_name().map_or("compare".into(), |s| {
        s.to_string_lossy().trim_end_matches(".png").to_string()
    });
    out.with_file_name(format!("{stem}-{what}.png"))
}

/// The markdown table of the groups.
pub fn table(results: &[GroupResult]) -> String {
    let mut s = String::from(
        "| group | runs | win rate per run | pooled win rate [95% CI] | 1st / 2nd / 3rd lock (s) | episodes reaching them | reaching them, every episode | restricted mean / median time to them (s), every episode | team reward mean ± sd |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for g in results {
        let per_run: Vec<String> = g
            .win_rates
            .iter()
            .map(|w| format!("{:.1}%", 100.0 * w))
            .collect();
        let locks: Vec<String> = g
            .lock_times
            .iter()
            .map(|t| t.map_or("–".into(), |t| format!("{t:.1}")))
            .collect();
        let reached: Vec<String> = g
            .lock_survival
            .iter()
            .map(|l| format!("{:.1}%", 100.0 * l.reached))
            .collect();
        let times: Vec<String> = g
            .lock_survival
            .iter()
            .map(|l| {
                let m = l.median.map_or("–".into(), |m| format!("{m:.1}"));
                format!("{:.1} / {m}", l.restricted_mean)
            })
            .collect();
        s += &format!(
            "| {} | {} | {} | {:.1}% [{:.1}–{:.1}] | {} | {} | {} | {} | {:.1} ± {:.1} |\n",
            g.label,
            g.runs.len(),
            per_run.join(", "),
            100.0 * g.wins as f64 / g.episodes.max(1) as f64,
            100.0 * g.win_ci[0],
            100.0 * g.win_ci[1],
            locks.join(" / "),
            g.lock_counts.map(|c| c.to_string()).join(" / "),
            reached.join(" / "),
            times.join(" · "),
            g.reward_mean,
            g.reward_sd
        );
    }
    s
}

fn register_font() {
    let _ =
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
}

type Chart<'a, DB> = ChartContext<
    'a,
    DB,
    plotters::coord::cartesian::Cartesian2d<
        plotters::coord::types::RangedCoordf64,
        plotters::coord::types::RangedCoordf64,
    >,
>;

/// A chart with one column per group (x = 0, 1, … labelled with the groups) over `y`.
fn group_axes<'a, DB: DrawingBackend>(
    body: &'a DrawingArea<DB, plotters::coord::Shift>,
    labels: &[String],
    y: std::ops::Range<f64>,
    y_desc: &str,
) -> Result<Chart<'a, DB>> {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("drawing the axes: {e}");
    let k = labels.len() as f64;
    let mut chart = ChartBuilder::on(body)
        .margin(20)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(-0.5..k - 0.5, y)
        .map_err(e)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(labels.len().max(1))
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_desc(y_desc)
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(e)?;
    Ok(chart)
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// A white image one column per group wide, its title drawn: the whole image, the area
/// below the title, and the groups' labels.
fn canvas<'a>(
    results: &[GroupResult],
    title: &str,
    out: &'a Path,
) -> Result<(Area<'a>, Area<'a>, Vec<String>)> {
    register_font();
    let width = 200 + 160 * results.len() as u32;
    let root = BitMapBackend::new(out, (width, 640)).into_drawing_area();
    root.fill(&WHITE)
        .map_err(|e| anyhow::anyhow!("drawing {}: {e}", out.display()))?;
    let body = crate::plot::titled(&root, title, width)?;
    let labels = results.iter().map(|g| g.label.clone()).collect();
    Ok((root, body, labels))
}

fn draw_wins(results: &[GroupResult], title: &str, out: &Path) -> Result<()> {
    let (root, body, labels) = canvas(results, title, out)?;
    let e = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("drawing {}: {e}", out.display());
    let mut chart = group_axes(&body, &labels, 0.0..100.0, "win rate (%)")?;
    for (i, g) in results.iter().enumerate() {
        let x = i as f64;
        let c = colour(i);
        let mean = 100.0 * g.win_rates.iter().sum::<f64>() / g.win_rates.len().max(1) as f64;
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x - 0.3, 0.0), (x + 0.3, mean)],
                c.mix(0.6).filled(),
            )))
            .map_err(e)?;
        let lo = g.win_rates.iter().copied().fold(f64::INFINITY, f64::min) * 100.0;
        let hi = g
            .win_rates
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
            * 100.0;
        if lo.is_finite() && hi.is_finite() {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(x, lo), (x, hi)],
                    BLACK.stroke_width(2),
                )))
                .map_err(e)?;
        }
        chart
            .draw_series(
                g.win_rates
                    .iter()
                    .map(|w| Circle::new((x, 100.0 * w), 5, BLACK.filled())),
            )
            .map_err(e)?;
        chart
            .draw_series(std::iter::once(Text::new(
                format!("{mean:.1}%"),
                // Right of the runs' min–max line, just above the bar.
                (x + 0.06, mean + 3.5),
                ("sans-serif", 16),
            )))
            .map_err(e)?;
    }
    root.present().map_err(e)?;
    Ok(())
}

fn draw_rewards(results: &[GroupResult], title: &str, out: &Path) -> Result<()> {
    let (root, body, labels) = canvas(results, title, out)?;
    let e = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("drawing {}: {e}", out.display());
    let finite = |v: &f64| v.is_finite();
    let lo = results
        .iter()
        .map(|g| g.reward_box[0].min(g.reward_mean - g.reward_sd))
        .filter(finite)
        .fold(f64::INFINITY, f64::min);
    let hi = results
        .iter()
        .map(|g| g.reward_box[4].max(g.reward_mean + g.reward_sd))
        .filter(finite)
        .fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() && hi > lo {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    } else {
        (-1.0, 1.0)
    };
    let mut chart = group_axes(
        &body,
        &labels,
        lo..hi,
        "team reward per episode (box: quartiles, whiskers: 5th–95th percentile)",
    )?;
    for (i, g) in results.iter().enumerate() {
        let x = i as f64;
        let c = colour(i);
        let [p5, q1, med, q3, p95] = g.reward_box;
        if ![p5, q1, med, q3, p95].iter().all(|v| v.is_finite()) {
            continue;
        }
        let line =
            |a: (f64, f64), b: (f64, f64)| PathElement::new(vec![a, b], BLACK.stroke_width(2));
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x - 0.25, q1), (x + 0.25, q3)],
                c.mix(0.5).filled(),
            )))
            .map_err(e)?;
        chart
            .draw_series([
                line((x - 0.25, med), (x + 0.25, med)),
                line((x, q3), (x, p95)),
                line((x, q1), (x, p5)),
                line((x - 0.1, p95), (x + 0.1, p95)),
                line((x - 0.1, p5), (x + 0.1, p5)),
            ])
            .map_err(e)?;
        // The mean with its standard deviation, beside the box (the paper's figures).
        let xm = x + 0.35;
        chart
            .draw_series([line(
                (xm, g.reward_mean - g.reward_sd),
                (xm, g.reward_mean + g.reward_sd),
            )])
            .map_err(e)?;
        chart
            .draw_series(std::iter::once(Circle::new(
                (xm, g.reward_mean),
                5,
                c.filled(),
            )))
            .map_err(e)?;
    }
    root.present().map_err(e)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cache must give back the very figures it was made from: every reward read back
    /// is the one written, to the bit (serde_json's default float parser may be one ulp
    /// off; the workspace turns on `float_roundtrip`).
    #[test]
    fn a_cached_result_reads_back_to_the_bit() {
        // Team rewards as episodes sum them: many small per-step terms.
        let mut x = 0.0f64;
        let rewards: Vec<f64> = (0..20_000)
            .map(|k| {
                x += 0.0013 * ((k % 7) as f64 - 3.0) + 1e-4 * (k % 13) as f64;
                x
            })
            .collect();
        let r = RunResult {
            uav_policy: "a".into(),
            ugv_policy: "b".into(),
            episodes: rewards.len() as u64,
            wins: 0,
            lock_times: vec![rewards[..100].to_vec()],
            team_rewards: rewards,
        };
        let back: RunResult = serde_json::from_slice(&serde_json::to_vec(&r).unwrap()).unwrap();
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back.team_rewards), bits(&r.team_rewards));
        assert_eq!(bits(&back.lock_times[0]), bits(&r.lock_times[0]));
    }

    #[test]
    fn a_group_pools_its_runs() {
        let r = |wins, rewards: Vec<f64>, locks: Vec<Vec<f64>>| RunResult {
            uav_policy: "a".into(),
            ugv_policy: "b".into(),
            episodes: rewards.len() as u64,
            wins,
            lock_times: locks,
            team_rewards: rewards,
        };
        let g = Group {
            label: "x".into(),
            runs: vec!["p".into(), "q".into()],
        };
        let s = summarise(
            &g,
            &[
                r(1, vec![1.0, 2.0], vec![vec![10.0, 20.0], vec![]]),
                r(2, vec![3.0, 4.0], vec![vec![30.0], vec![50.0]]),
            ],
            100.0,
        );
        assert_eq!((s.wins, s.episodes), (3, 4));
        assert_eq!(s.win_rates, vec![0.5, 1.0]);
        assert_eq!(s.lock_counts, [3, 1, 0]);
        assert_eq!(s.lock_times[0], Some(30.0));
        assert_eq!(s.lock_times[1], Some(20.0));
        assert_eq!(s.lock_times[2], None);
        // Over all four episodes: the 1st lock at 10, 30, 50 s and one never (100 s).
        assert_eq!(s.lock_survival[0].reached, 0.75);
        assert_eq!(s.lock_survival[0].median, Some(30.0));
        assert!((s.lock_survival[0].restricted_mean - 47.5).abs() < 1e-12);
        assert_eq!(s.lock_survival[1].median, None);
        assert!((s.lock_survival[1].restricted_mean - 80.0).abs() < 1e-12);
        assert!((s.reward_mean - 2.5).abs() < 1e-12);
        assert_eq!(s.reward_box[2], 2.5);
        assert!(s.win_ci[0] < 0.75 && s.win_ci[1] > 0.75);
        assert_eq!(
            suffixed(Path::new("runs/fig"), "wins"),
            PathBuf::from("runs/fig-wins.png")
        );
    }
}
