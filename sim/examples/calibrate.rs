//! Win rates of random and scripted UAVs against the scripted evader for a scenario:
//! `cargo run --release -p usg-sim --example calibrate -- SCENARIO [EPISODES]`.
//! Searcher tunables can be overridden with `RING=… TOL=… MEM=… LEAD=… CLOSE=… SEPG=…`.
use rayon::prelude::*;
use usg_sim::Scenario;
use usg_sim::eval::{EvalSummary, PolicySpec, run_episode_with};
use usg_sim::policy::{EvaderParams, ScriptedEvader, ScriptedSearcher, SearcherParams};

fn env(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let sc = Scenario::resolve(args.get(1).map(String::as_str).unwrap_or("1")).unwrap();
    let n: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(400);
    let d = SearcherParams::default();
    let params = SearcherParams {
        pursue_memory_s: env("MEM", d.pursue_memory_s),
        lead_max_s: env("LEAD", d.lead_max_s),
        close_in: env("CLOSE", d.close_in),
        ring_radius: env("RING", d.ring_radius),
        station_tolerance: env("TOL", d.station_tolerance),
        separation_gain: env("SEPG", d.separation_gain),
    };
    if std::env::var("DIAG").is_ok() {
        diag(&sc, n.min(200), &params);
    }
    for uav in [PolicySpec::Random, PolicySpec::Scripted] {
        let out: Vec<_> = (0..n)
            .into_par_iter()
            .map(|k| {
                let seed = 1_000_000 + k;
                let mut g = ScriptedEvader::new(seed, 2, EvaderParams::default());
                if uav == PolicySpec::Scripted {
                    let mut u = ScriptedSearcher::new(params.clone());
                    run_episode_with(&sc, seed, &mut u, &mut g, |_, _| {})
                } else {
                    let mut u = uav.uav_policy(seed);
                    run_episode_with(&sc, seed, u.as_mut(), &mut g, |_, _| {})
                }
            })
            .collect();
        let s = EvalSummary::from_outcomes(&sc, &uav, &PolicySpec::Scripted, 0, &out);
        println!(
            "{:8} win {:.3} [{:.3},{:.3}] locks {:?} t {:?} sep {:.0}",
            uav.to_string(),
            s.win_rate,
            s.win_ci[0],
            s.win_ci[1],
            s.lock_counts,
            s.lock_times.map(|t| t.map(|x| (x * 10.0).round() / 10.0)),
            s.mean_uav_separation_violations
        );
    }
}

#[allow(dead_code)]
pub fn diag(sc: &Scenario, n: u64, params: &SearcherParams) {
    let (mut det, mut both_det, mut lock, mut anyl) = (0u64, 0u64, 0u64, 0u64);
    let mut steps = 0u64;
    for k in 0..n {
        let seed = 1_000_000 + k;
        let mut g = ScriptedEvader::new(seed, 2, EvaderParams::default());
        let mut u = ScriptedSearcher::new(params.clone());
        run_episode_with(sc, seed, &mut u, &mut g, |w, _| {
            steps += 1;
            let d: Vec<bool> = w.intel().iter().map(|i| i.detected).collect();
            det += d.iter().filter(|&&x| x).count() as u64;
            both_det += d.iter().all(|&x| x) as u64;
            lock += w.locked().iter().filter(|&&x| x).count() as u64;
            anyl += w.locked().iter().any(|&x| x) as u64;
        });
    }
    let s = steps as f64;
    println!(
        "detected/ugv {:.3} both detected {:.3} locked/ugv {:.4} any locked {:.4}",
        det as f64 / s / 2.0,
        both_det as f64 / s,
        lock as f64 / s / 2.0,
        anyl as f64 / s
    );
}
