//! `usg bench …`: throughput against a reference measured in the same run.

use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;
use usg_sim::rng::Rng;
use usg_sim::{BatchEnv, Scenario, UAV_ACT_DIM, UGV_ACT_DIM, World};

const MPE2_SCRIPT: &str = include_str!("../../bench/mpe2_simple_tag.py");
const MPE2_VERSION: &str = "1.1.1";

#[derive(Serialize)]
struct SimBench {
    /// Ours on one core ÷ the reference (which runs on one core). Above 1 is faster.
    ratio: f64,
    /// Ours batched on all cores ÷ the reference.
    ratio_batch: f64,
    reference: String,
    reference_agent_steps_per_s: f64,
    single_core_agent_steps_per_s: f64,
    batch_agent_steps_per_s: f64,
    batch_envs: usize,
    threads: usize,
    agents_per_env: usize,
    scenario: String,
}

/// Random actions in [-1, 1): a pool of `POOL` pre-drawn batches of `n` values, cycled, so
/// that drawing them (a policy's job) is not what gets timed.
const POOL: usize = 64;
fn action_pool(n: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut rng = Rng::new(seed, 7);
    (0..POOL)
        .map(|_| (0..n).map(|_| rng.symmetric_f32()).collect())
        .collect()
}

/// Agent-steps per second of one world on the calling thread, random actions.
fn single_core(sc: &Scenario, seconds: f64) -> f64 {
    let mut w = World::new(sc, 1);
    let uas = action_pool(sc.uav.count * UAV_ACT_DIM, 99);
    let gas = action_pool(sc.ugv.count * UGV_ACT_DIM, 98);
    let agents = (sc.uav.count + sc.ugv.count) as f64;
    let mut steps = 0u64;
    let mut seed = 2;
    let t0 = Instant::now();
    loop {
        for k in 0..1000 {
            w.step(&uas[k % POOL], &gas[(k / POOL) % POOL]);
            if w.done() {
                w.reset(seed);
                seed += 1;
            }
        }
        steps += 1000;
        let el = t0.elapsed().as_secs_f64();
        if el >= seconds {
            return steps as f64 * agents / el;
        }
    }
}

/// Agent-steps per second of a batch of worlds stepped on all cores, random actions.
fn batch(sc: &Scenario, n_envs: usize, seconds: f64) -> f64 {
    let mut b = BatchEnv::new(sc, n_envs, 1);
    let uas = action_pool(n_envs * sc.uav.count * UAV_ACT_DIM, 97);
    let gas = action_pool(n_envs * sc.ugv.count * UGV_ACT_DIM, 96);
    let agents = (sc.uav.count + sc.ugv.count) as f64;
    let mut steps = 0u64;
    let mut k = 0usize;
    let t0 = Instant::now();
    loop {
        for _ in 0..20 {
            b.step(&uas[k % POOL], &gas[(k / POOL + k) % POOL]);
            k += 1;
            b.reset_done();
        }
        steps += 20 * n_envs as u64;
        let el = t0.elapsed().as_secs_f64();
        if el >= seconds {
            return steps as f64 * agents / el;
        }
    }
}

fn venv_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("USG_BENCH_VENV") {
        return PathBuf::from(d);
    }
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(std::env::temp_dir);
    base.join("usg").join("bench-venv")
}

/// A venv with mpe2 installed (created on first use), and its python.
fn mpe2_python() -> Result<PathBuf> {
    let dir = venv_dir();
    let py = dir.join("bin").join("python");
    let ok = py.exists()
        && Command::new(&py)
            .args(["-c", "import mpe2"])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false);
    if ok {
        return Ok(py);
    }
    eprintln!(
        "setting up the reference: mpe2 {MPE2_VERSION} into {}",
        dir.display()
    );
    let st = Command::new("python3")
        .args(["-m", "venv"])
        .arg(&dir)
        .status()
        .context("running python3 -m venv (is python3 installed?)")?;
    if !st.success() {
        bail!("python3 -m venv {} failed", dir.display());
    }
    let st = Command::new(&py)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            &format!("mpe2=={MPE2_VERSION}"),
        ])
        .status()
        .context("running pip in the bench venv")?;
    if !st.success() {
        bail!(
            "pip install mpe2=={MPE2_VERSION} failed in {}",
            dir.display()
        );
    }
    Ok(py)
}

#[derive(serde::Deserialize)]
struct RefOut {
    reference: String,
    agent_steps_per_s: f64,
}

fn mpe2_reference(seconds: f64) -> Result<RefOut> {
    let py = mpe2_python()?;
    let script = std::env::temp_dir().join(format!("usg-mpe2-bench-{}.py", std::process::id()));
    std::fs::write(&script, MPE2_SCRIPT).context("writing the reference script")?;
    let out = Command::new(&py)
        .arg(&script)
        .arg(format!("{seconds}"))
        .output()
        .context("running the mpe2 reference")?;
    let _ = std::fs::remove_file(&script);
    if !out.status.success() {
        bail!(
            "the mpe2 reference failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or("");
    serde_json::from_str(line).with_context(|| format!("reading the reference output `{line}`"))
}

pub fn sim(seconds: f64, reference_seconds: f64, json: bool) -> Result<()> {
    if !(seconds > 0.0 && reference_seconds > 0.0) {
        bail!("--seconds and --reference-seconds must be positive");
    }
    let sc = Scenario::resolve("1")?;
    let threads = rayon::current_num_threads();
    let n_envs = 64 * threads;
    eprintln!("timing the reference (mpe2, {reference_seconds} s) …");
    let r = mpe2_reference(reference_seconds)?;
    eprintln!("timing usg-sim on one core ({seconds} s) …");
    let one = single_core(&sc, seconds);
    eprintln!("timing usg-sim batched, {n_envs} worlds on {threads} threads ({seconds} s) …");
    let many = batch(&sc, n_envs, seconds);
    let b = SimBench {
        ratio: one / r.agent_steps_per_s,
        ratio_batch: many / r.agent_steps_per_s,
        reference: r.reference,
        reference_agent_steps_per_s: r.agent_steps_per_s,
        single_core_agent_steps_per_s: one,
        batch_agent_steps_per_s: many,
        batch_envs: n_envs,
        threads,
        agents_per_env: sc.uav.count + sc.ugv.count,
        scenario: sc.name.clone(),
    };
    if json {
        println!("{}", serde_json::to_string(&b)?);
    } else {
        println!(
            "simulator throughput, agent-steps per second ({} , {} agents per world)",
            b.scenario, b.agents_per_env
        );
        println!(
            "  reference  {:>14.0}  {}",
            b.reference_agent_steps_per_s, b.reference
        );
        println!(
            "  one core   {:>14.0}  {:.0}× the reference",
            b.single_core_agent_steps_per_s, b.ratio
        );
        println!(
            "  batch      {:>14.0}  {:.0}× the reference ({} worlds, {} threads)",
            b.batch_agent_steps_per_s, b.ratio_batch, b.batch_envs, b.threads
        );
    }
    Ok(())
}
