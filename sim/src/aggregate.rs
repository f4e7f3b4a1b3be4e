//! Statistics over training seeds, after Agarwal et al., "Deep reinforcement learning at the
//! edge of the statistical precipice" (NeurIPS 2021): one score per run (a training seed's
//! win rate on the test seeds), summarised by the worst run, the median and the
//! interquartile mean (IQM: the mean of the middle half of the runs), with a stratified
//! bootstrap interval over runs.
//!
//! The bootstrap is stratified by task: every resample draws, for each task (a scenario, an
//! opponent), as many runs with replacement as that task has, so that a task with more
//! seeds does not weigh more. A study of one recipe in one scenario is one stratum.

use crate::rng::Rng;

/// Resamples of every bootstrap interval. 10,000 puts the percentile's own Monte Carlo
/// error under a tenth of a point for the spreads seen here.
pub const BOOTSTRAP_REPS: usize = 10_000;

/// The stream of the bootstrap's generator: its intervals are the same every time for the
/// same scores.
const STREAM_BOOTSTRAP: u64 = 0xB007_57A9;

/// The lowest score (NaN for none).
pub fn worst(x: &[f64]) -> f64 {
    x.iter().copied().fold(f64::NAN, f64::min)
}

fn sorted(x: &[f64]) -> Vec<f64> {
    let mut v = x.to_vec();
    v.sort_by(f64::total_cmp);
    v
}

/// The median: the middle score, or the mean of the middle two (NaN for none).
pub fn median(x: &[f64]) -> f64 {
    let v = sorted(x);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// The interquartile mean: sorted, ⌊n/4⌋ scores cut from each end, the mean of the rest
/// (as `scipy.stats.trim_mean(x, 0.25)`, which rliable uses). Five seeds: the mean of the
/// middle three; fewer than four: the plain mean. NaN for none.
pub fn iqm(x: &[f64]) -> f64 {
    let v = sorted(x);
    let cut = v.len() / 4;
    let mid = &v[cut..v.len() - cut];
    if mid.is_empty() {
        return f64::NAN;
    }
    mid.iter().sum::<f64>() / mid.len() as f64
}

/// One stratified resample of `strata`, all strata's draws in one list.
fn resample(strata: &[&[f64]], rng: &mut Rng, into: &mut Vec<f64>) {
    into.clear();
    for s in strata {
        for _ in 0..s.len() {
            let k = ((rng.uniform() * s.len() as f64) as usize).min(s.len() - 1);
            into.push(s[k]);
        }
    }
}

/// The `q`-quantile of sorted values, linear between order statistics.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let at = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (at - lo as f64)
}

fn percentile_interval(mut stats: Vec<f64>) -> [f64; 2] {
    stats.sort_by(f64::total_cmp);
    [quantile(&stats, 0.025), quantile(&stats, 0.975)]
}

/// The 95% percentile interval of `stat` over `reps` stratified bootstrap resamples of
/// the runs in `strata`. `[NaN, NaN]` where a stratum is empty or there is none.
pub fn bootstrap_ci(strata: &[&[f64]], stat: impl Fn(&[f64]) -> f64, reps: usize) -> [f64; 2] {
    if strata.is_empty() || strata.iter().any(|s| s.is_empty()) || reps == 0 {
        return [f64::NAN; 2];
    }
    let mut rng = Rng::new(0, STREAM_BOOTSTRAP);
    let mut draw = Vec::new();
    let stats = (0..reps)
        .map(|_| {
            resample(strata, &mut rng, &mut draw);
            stat(&draw)
        })
        .collect();
    percentile_interval(stats)
}

/// The 95% interval of `stat(a) − stat(b)` for two independent sets of runs (two recipes),
/// each resampled with its own strata.
pub fn bootstrap_diff_ci(
    a: &[&[f64]],
    b: &[&[f64]],
    stat: impl Fn(&[f64]) -> f64,
    reps: usize,
) -> [f64; 2] {
    let empty = |s: &[&[f64]]| s.is_empty() || s.iter().any(|x| x.is_empty());
    if empty(a) || empty(b) || reps == 0 {
        return [f64::NAN; 2];
    }
    let mut rng = Rng::new(1, STREAM_BOOTSTRAP);
    let (mut da, mut db) = (Vec::new(), Vec::new());
    let stats = (0..reps)
        .map(|_| {
            resample(a, &mut rng, &mut da);
            resample(b, &mut rng, &mut db);
            stat(&da) - stat(&db)
        })
        .collect();
    percentile_interval(stats)
}

/// The probability that a run of `a` scores above a run of `b` (ties count half): the
/// "probability of improvement" of Agarwal et al.
pub fn probability_of_improvement(a: &[f64], b: &[f64]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return f64::NAN;
    }
    let mut s = 0.0;
    for x in a {
        for y in b {
            s += if x > y {
                1.0
            } else if x == y {
                0.5
            } else {
                0.0
            };
        }
    }
    s / (a.len() * b.len()) as f64
}
