//! `usg bench …`: throughput against a reference measured in the same run.

use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;
use usg_sim::rng::Rng;
use usg_sim::{BatchEnv, Scenario, UAV_ACT_DIM, UGV_ACT_DIM, World};

#[derive(clap::Subcommand)]
pub enum BenchCmd {
    /// Simulator agent-steps per second, one core and batched on all cores, against
    /// PettingZoo MPE2 simple_tag (6 adversaries, 2 good agents, random continuous actions).
    Sim {
        /// Seconds to time each of our measurements.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// Seconds to time the reference.
        #[arg(long, default_value_t = 10.0)]
        reference_seconds: f64,
        #[arg(long)]
        json: bool,
    },
    /// Gradient updates per second of the PDRM-MADDPG step (6 UAVs, batch 128) against
    /// PyTorch on the CPU at the same thread count.
    Learner {
        /// Seconds to time each measurement.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Also time the UAV learner restored from this checkpoint (a PDRM-MADDPG run of
        /// scenario 1, file or run folder): a long run's weights and optimiser state.
        #[arg(long)]
        from: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Transitions per second from a publisher into the learner's replay pool against raw
    /// Zenoh pub/sub of the same payloads.
    Bus {
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Steps per transition batch (an actor's default: 4 worlds × 50 steps).
        #[arg(long, default_value_t = 200)]
        steps: u32,
        #[arg(long)]
        json: bool,
    },
    /// Env steps per second of `usg train` end to end with 1, 2 and 4 actors.
    Train {
        #[arg(long, default_value_t = 30.0)]
        seconds: f64,
        #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
        actors: Vec<u32>,
        /// Learner settings to time (TOML, as `usg train --config`); default: the defaults.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Built-in scenario `1` or `2` (or the presets `1-paper-time`, `2-paper-time`), or a TOML file.
        #[arg(long, default_value = "1")]
        scenario: String,
        /// Also time each actor count on the lockstep schedule (`usg train --lockstep`),
        /// right after the free run.
        #[arg(long)]
        lockstep: bool,
        #[arg(long)]
        json: bool,
    },
}

/// `usg bench …`: each benchmark against its reference.
pub fn command(what: BenchCmd) -> Result<()> {
    match what {
        BenchCmd::Sim {
            seconds,
            reference_seconds,
            json,
        } => sim(seconds, reference_seconds, json),
        BenchCmd::Learner {
            seconds,
            threads,
            from,
            json,
        } => learner(seconds, threads, from.as_deref(), json),
        BenchCmd::Bus {
            seconds,
            steps,
            json,
        } => bus(seconds, steps, json),
        BenchCmd::Train {
            seconds,
            actors,
            config,
            scenario,
            lockstep,
            json,
        } => train(seconds, &actors, config, &scenario, lockstep, json),
    }
}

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

/// `~/.cache/usg/NAME` (or `$XDG_CACHE_HOME/usg/NAME`), or `$ENV` if set.
fn cache_dir(name: &str, env: &str) -> PathBuf {
    if let Some(d) = std::env::var_os(env) {
        return PathBuf::from(d);
    }
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(std::env::temp_dir);
    base.join("usg").join(name)
}

/// The python of a venv in `dir` that can `import module`, creating the venv and
/// installing `packages` into it on first use.
fn venv_python(dir: &std::path::Path, module: &str, packages: &[&str]) -> Result<PathBuf> {
    let py = dir.join("bin").join("python");
    let ok = py.exists()
        && Command::new(&py)
            .args(["-c", &format!("import {module}")])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false);
    if ok {
        return Ok(py);
    }
    eprintln!(
        "setting up the reference: {} into {}",
        packages.join(" "),
        dir.display()
    );
    let st = Command::new("python3")
        .args(["-m", "venv"])
        .arg(dir)
        .status()
        .context("running python3 -m venv (is python3 installed?)")?;
    if !st.success() {
        bail!("python3 -m venv {} failed", dir.display());
    }
    let st = Command::new(&py)
        .args(["-m", "pip", "install", "--quiet"])
        .args(packages)
        .status()
        .context("running pip in the bench venv")?;
    if !st.success() {
        bail!(
            "pip install {} failed in {}",
            packages.join(" "),
            dir.display()
        );
    }
    Ok(py)
}

/// A venv with mpe2 installed (created on first use), and its python.
fn mpe2_python() -> Result<PathBuf> {
    venv_python(
        &cache_dir("bench-venv", "USG_BENCH_VENV"),
        "mpe2",
        &[&format!("mpe2=={MPE2_VERSION}")],
    )
}

#[derive(serde::Deserialize)]
struct RefOut {
    reference: String,
    agent_steps_per_s: f64,
}

/// Runs a reference script (written to a temporary file) with `python`, and reads the JSON
/// object on the last line of its output.
fn run_reference<T: serde::de::DeserializeOwned>(
    python: &std::path::Path,
    name: &str,
    script: &str,
    args: &[String],
    env: &[(&str, String)],
) -> Result<T> {
    let path = std::env::temp_dir().join(format!("usg-{name}-bench-{}.py", std::process::id()));
    std::fs::write(&path, script).context("writing the reference script")?;
    let out = Command::new(python)
        .arg(&path)
        .args(args)
        .envs(env.iter().map(|(k, v)| (*k, v)))
        .output()
        .with_context(|| format!("running the {name} reference"));
    let _ = std::fs::remove_file(&path);
    let out = out?;
    if !out.status.success() {
        bail!(
            "the {name} reference failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or("");
    serde_json::from_str(line).with_context(|| format!("reading the reference output `{line}`"))
}

fn mpe2_reference(seconds: f64) -> Result<RefOut> {
    run_reference(
        &mpe2_python()?,
        "mpe2",
        MPE2_SCRIPT,
        &[format!("{seconds}")],
        &[],
    )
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

// ---------------------------------------------------------------------------------------
// usg bench learner

const TORCH_SCRIPT: &str = include_str!("../../bench/torch_pdrm_step.py");

/// A venv with torch (created on first use: PyPI's torch is the CUDA build, about 2.5 GB of
/// wheels; it runs on the CPU here).
fn torch_python() -> Result<PathBuf> {
    venv_python(
        &cache_dir("torch-venv", "USG_TORCH_VENV"),
        "torch",
        &["torch", "numpy"],
    )
}

#[derive(serde::Deserialize)]
struct TorchOut {
    torch: String,
    per_agent_updates_per_s: f64,
    stacked_updates_per_s: f64,
    acs_acl_updates_per_s: f64,
}

#[derive(Serialize)]
struct LearnerBench {
    /// burn-flex updates per second ÷ PyTorch's with the six agents stacked
    /// (torch.baddbmm, the same lever ours uses), same thread count: the headline. Above 1
    /// is faster.
    ratio: f64,
    /// The same against PyTorch with per-agent modules (the usual way MADDPG is written).
    ratio_per_agent: f64,
    reference: String,
    reference_updates_per_s: f64,
    reference_per_agent_updates_per_s: f64,
    flex_updates_per_s: f64,
    /// The ACS-ACL step (PDRM-MADDPG with the ALE policy as the actors, observations with
    /// the channel), ours and PyTorch's stacked, and ours ÷ PyTorch's.
    acs_acl_updates_per_s: f64,
    reference_acs_acl_updates_per_s: f64,
    ratio_acs_acl: f64,
    /// Multiply-adds of one update, counted from the network shapes, ×2, per second.
    flex_gflops: f64,
    /// One core's nominal single-precision peak, from /proc/cpuinfo (clock × FMA width ×
    /// 2 FMA units × 2), if it could be read.
    core_peak_gflops: Option<f64>,
    /// A learner step of both teams (PDRM-MADDPG UAVs and IL-DDPG UGVs, scenario 1), per
    /// second: one after the other, and the two teams on two threads as the learner runs them.
    both_teams_sequential_per_s: f64,
    both_teams_parallel_per_s: f64,
    /// Present when built with `--features usg-policy/ndarray`.
    ndarray_updates_per_s: Option<f64>,
    /// With `--from`: the checkpoint whose UAV learner (networks and Adam moments, as a
    /// long run left them) was timed on the same minibatch, and its updates per second.
    /// It should run level with the fresh learner (`flex_updates_per_s`).
    restored_from: Option<String>,
    restored_updates_per_s: Option<f64>,
    threads: usize,
    batch: usize,
    agents: usize,
}

fn random_minibatch(
    spec: &usg_learner::maddpg::TeamSpec,
    batch: usize,
) -> usg_learner::maddpg::Minibatch {
    usg_learner::maddpg::Minibatch::random(spec, batch, &mut Rng::new(5, 5))
}

/// The step the PyTorch reference times: no clipping, no TD3 levers.
fn bench_hyper() -> usg_learner::maddpg::Hyper {
    usg_learner::maddpg::Hyper {
        max_grad_norm: 0.0,
        ..Default::default()
    }
}

/// Multiply-adds of one PDRM-MADDPG update of six UAVs at batch 128, counted per network
/// pass: the target actor once, each critic's target once, each critic's regression three
/// times (forward, backward to the weights and through the layers), the actor step four
/// actor passes and two of each critic (forward, and back to the actions).
fn pdrm_update_macs() -> f64 {
    let macs = |sizes: &[usize]| sizes.windows(2).map(|w| w[0] * w[1]).sum::<usize>() as f64;
    let (n, b) = (6.0, 128.0);
    let actor = macs(&[15, 150, 50, 1]);
    let pb = macs(&[96, 128, 64, 1]);
    let pd = macs(&[16, 96, 64, 1]);
    n * b * (4.0 * actor + 6.0 * pb + 6.0 * pd)
}

/// One core's nominal single-precision peak: the clock of /proc/cpuinfo × the FMA width
/// (16 lanes with avx512f, 8 with avx2+fma) × 2 FMA units × 2 flops.
fn core_peak_gflops() -> Option<f64> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let mhz: f64 = info
        .lines()
        .find(|l| l.starts_with("cpu MHz"))?
        .split(':')
        .nth(1)?
        .trim()
        .parse()
        .ok()?;
    let flags = info.lines().find(|l| l.starts_with("flags"))?;
    let has = |f: &str| flags.split_whitespace().any(|x| x == f);
    let lanes = if has("avx512f") {
        16.0
    } else if has("avx2") && has("fma") {
        8.0
    } else {
        4.0
    };
    Some(mhz / 1000.0 * lanes * 2.0 * 2.0)
}

/// Steps of both teams' learners per second, sequential or on two threads.
fn both_teams_rate(device: &burn::tensor::Device, seconds: f64, parallel: bool) -> f64 {
    use usg_learner::{UavAlgo, maddpg::TeamLearner, uav_spec, ugv_spec};
    let sc = Scenario::resolve("1").expect("built-in scenario");
    let (us, gs) = (uav_spec(UavAlgo::PdrmMaddpg, &sc), ugv_spec(&sc));
    let (mu, mg) = (random_minibatch(&us, 128), random_minibatch(&gs, 128));
    let mut u = TeamLearner::new(us, bench_hyper(), 0, device);
    let mut g = TeamLearner::new(gs, bench_hyper(), 1, device);
    let mut step = || {
        if parallel {
            rayon::join(|| u.update(&mu), || g.update(&mg));
        } else {
            u.update(&mu);
            g.update(&mg);
        }
    };
    for _ in 0..10 {
        step();
    }
    let t0 = Instant::now();
    let mut n = 0u64;
    while t0.elapsed().as_secs_f64() < seconds {
        step();
        n += 1;
    }
    n as f64 / t0.elapsed().as_secs_f64()
}

/// Updates per second of the six UAVs' PDRM-MADDPG learner, fresh or restored from a
/// checkpoint's UAV team (its networks and Adam moments as a long run left them).
fn learner_rate(
    device: &burn::tensor::Device,
    seconds: f64,
    from: Option<&usg_learner::checkpoint::TeamState>,
) -> Result<f64> {
    learner_rate_of(usg_learner::UavAlgo::PdrmMaddpg, device, seconds, from)
}

/// Updates per second of the six UAVs' learner of `algo` (PDRM-MADDPG or ACS-ACL).
fn learner_rate_of(
    algo: usg_learner::UavAlgo,
    device: &burn::tensor::Device,
    seconds: f64,
    from: Option<&usg_learner::checkpoint::TeamState>,
) -> Result<f64> {
    use usg_learner::{maddpg::TeamLearner, uav_ale_shape, uav_spec};
    let sc = Scenario::resolve("1").expect("built-in scenario");
    let spec = uav_spec(algo, &sc);
    let mb = random_minibatch(&spec, 128);
    let mut l = TeamLearner::with_actors(
        spec.clone(),
        uav_ale_shape(algo, &sc).as_ref(),
        bench_hyper(),
        0,
        device,
    );
    if let Some(state) = from {
        if state.spec != spec {
            bail!(
                "--from must be a PDRM-MADDPG checkpoint of scenario 1 (its UAV networks differ)"
            );
        }
        l.load_state(&state.tensors, &state.opt_steps)
            .context("restoring the checkpoint's UAV learner")?;
    }
    for _ in 0..10 {
        l.update(&mb);
    }
    let t0 = Instant::now();
    let mut n = 0u64;
    while t0.elapsed().as_secs_f64() < seconds {
        l.update(&mb);
        n += 1;
    }
    Ok(n as f64 / t0.elapsed().as_secs_f64())
}

pub fn learner(seconds: f64, threads: usize, from: Option<&Path>, json: bool) -> Result<()> {
    if seconds.is_nan() || seconds <= 0.0 || threads == 0 {
        bail!("--seconds must be positive and --threads at least 1");
    }
    let restored = from
        .map(|p| {
            usg_learner::checkpoint::Checkpoint::load(p)
                .map_err(anyhow::Error::msg)
                .map(|c| (p.display().to_string(), c.counters.uav_updates, c.uav))
        })
        .transpose()?;
    let py = torch_python()?;
    // The reference runs the shapes ours does: scenario 1's observation width.
    let obs =
        usg_learner::uav_spec(usg_learner::UavAlgo::PdrmMaddpg, &Scenario::resolve("1")?).obs_dim;
    eprintln!(
        "timing the reference (PyTorch, {threads} thread(s), 2 × {seconds} s, {obs} inputs) …"
    );
    let r: TorchOut = run_reference(
        &py,
        "PyTorch",
        TORCH_SCRIPT,
        &[
            "--seconds".into(),
            seconds.to_string(),
            "--threads".into(),
            threads.to_string(),
            "--obs".into(),
            obs.to_string(),
            "--ale".into(),
        ],
        &[("OMP_NUM_THREADS", threads.to_string())],
    )?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("building the thread pool")?;
    eprintln!("timing burn-flex ({threads} thread(s), {seconds} s) …");
    let flex = pool.install(|| learner_rate(&burn::tensor::Device::flex(), seconds, None))?;
    eprintln!("timing burn-flex's ACS-ACL step ({threads} thread(s), {seconds} s) …");
    let acs = pool.install(|| {
        learner_rate_of(
            usg_learner::UavAlgo::AcsAcl,
            &burn::tensor::Device::flex(),
            seconds,
            None,
        )
    })?;
    let restored_rate = match &restored {
        Some((path, updates, state)) => {
            eprintln!("timing burn-flex restored from {path} ({updates} updates, {seconds} s) …");
            Some(
                pool.install(|| learner_rate(&burn::tensor::Device::flex(), seconds, Some(state)))?,
            )
        }
        None => None,
    };
    eprintln!(
        "timing both teams' learner step, sequential and parallel ({threads} thread(s), 2 × {seconds} s) …"
    );
    let seq = pool.install(|| both_teams_rate(&burn::tensor::Device::flex(), seconds, false));
    let par = pool.install(|| both_teams_rate(&burn::tensor::Device::flex(), seconds, true));
    #[cfg(feature = "ndarray")]
    #[allow(deprecated)]
    let nd = Some(pool.install(|| learner_rate(&burn::tensor::Device::ndarray(), seconds, None))?);
    #[cfg(not(feature = "ndarray"))]
    let nd = None;
    let b = LearnerBench {
        ratio: flex / r.stacked_updates_per_s,
        ratio_per_agent: flex / r.per_agent_updates_per_s,
        reference: format!(
            "PyTorch {} CPU, PDRM-MADDPG step, agents stacked (baddbmm)",
            r.torch
        ),
        reference_updates_per_s: r.stacked_updates_per_s,
        reference_per_agent_updates_per_s: r.per_agent_updates_per_s,
        flex_updates_per_s: flex,
        acs_acl_updates_per_s: acs,
        reference_acs_acl_updates_per_s: r.acs_acl_updates_per_s,
        ratio_acs_acl: acs / r.acs_acl_updates_per_s,
        flex_gflops: flex * 2.0 * pdrm_update_macs() / 1e9,
        core_peak_gflops: core_peak_gflops(),
        both_teams_sequential_per_s: seq,
        both_teams_parallel_per_s: par,
        ndarray_updates_per_s: nd,
        restored_from: restored.as_ref().map(|r| r.0.clone()),
        restored_updates_per_s: restored_rate,
        threads,
        batch: 128,
        agents: 6,
    };
    if json {
        println!("{}", serde_json::to_string(&b)?);
    } else {
        print_learner_bench(&b);
    }
    Ok(())
}

fn print_learner_bench(b: &LearnerBench) {
    let threads = b.threads;
    println!(
        "PDRM-MADDPG update (6 UAVs, batch 128, paper networks), updates per second, {threads} thread(s)"
    );
    println!(
        "  PyTorch stacked     {:>8.1}  {} (the reference)",
        b.reference_updates_per_s, b.reference
    );
    println!(
        "  PyTorch per-agent   {:>8.1}",
        b.reference_per_agent_updates_per_s
    );
    println!(
        "  burn-flex stacked   {:>8.1}  {:.2}× stacked PyTorch, {:.2}× per-agent PyTorch; {:.1} GFLOP/s{}",
        b.flex_updates_per_s,
        b.ratio,
        b.ratio_per_agent,
        b.flex_gflops,
        b.core_peak_gflops
            .map(|p| format!(" of a {p:.0} GFLOP/s core peak"))
            .unwrap_or_default()
    );
    println!(
        "ACS-ACL update (the same with the ALE policy as the actors, observations with the channel)"
    );
    println!(
        "  PyTorch stacked     {:>8.1}  (the reference)",
        b.reference_acs_acl_updates_per_s
    );
    println!(
        "  burn-flex stacked   {:>8.1}  {:.2}× stacked PyTorch; {:.2}× our PDRM-MADDPG step's rate",
        b.acs_acl_updates_per_s,
        b.ratio_acs_acl,
        b.acs_acl_updates_per_s / b.flex_updates_per_s
    );
    println!(
        "  both teams' step    {:>8.1} sequential, {:.1} on two threads ({:.2}×)",
        b.both_teams_sequential_per_s,
        b.both_teams_parallel_per_s,
        b.both_teams_parallel_per_s / b.both_teams_sequential_per_s
    );
    if let (Some(r), Some(path)) = (b.restored_updates_per_s, &b.restored_from) {
        println!(
            "  restored learner    {r:>8.1}  {:.2}× the fresh one ({path})",
            r / b.flex_updates_per_s
        );
    }
    if let Some(nd) = b.ndarray_updates_per_s {
        println!("  burn-ndarray        {nd:>8.1}");
    }
}

// ---------------------------------------------------------------------------------------
// usg bench bus

#[derive(Serialize)]
struct BusBench {
    /// Transitions per second into the learner's replay pool ÷ raw Zenoh pub/sub of the
    /// same payloads in the same run. 1 means the learner's path costs nothing.
    ratio: f64,
    reference: String,
    reference_transitions_per_s: f64,
    /// Raw Zenoh whose callback copies each payload out: what any consumer pays at least.
    raw_copy_transitions_per_s: f64,
    /// Raw Zenoh whose callback copies and decodes each payload (no queue, no pool).
    raw_decode_transitions_per_s: f64,
    learner_transitions_per_s: f64,
    /// Steps the learner dropped (queue full) during its measurement.
    learner_dropped_steps: u64,
    steps_per_batch: u32,
    batch_bytes: usize,
}

/// A UAV transition batch of `steps` steps of scenario `sc`'s shapes, finite values, as an
/// actor would send it.
fn sample_batch(sc: &Scenario, steps: u32, seq: u64) -> usg_bus_schema::TransitionBatch {
    let mut rng = Rng::new(seq, 3);
    let mut v = |len: usize| -> Vec<f32> { (0..len).map(|_| rng.symmetric_f32()).collect() };
    let s = steps as usize;
    let (n, obs, act) = (sc.uav.count, sc.uav_obs_dim(), UAV_ACT_DIM);
    usg_bus_schema::TransitionBatch {
        team: usg_bus_schema::Team::Uav,
        actor_id: 0,
        policy_version: 1,
        seq,
        steps,
        n_agents: n as u16,
        obs_dim: obs as u16,
        act_dim: act as u16,
        obs: v(s * n * obs),
        act: v(s * n * act),
        reward: v(s * n),
        team_reward: v(s),
        next_obs: v(s * n * obs),
        terminal: vec![false; s],
        volition: vec![usg_bus_schema::Volition::Autonomous; s],
    }
}

fn loopback_pair() -> Result<(zenoh::Session, zenoh::Session)> {
    use usg_bus_schema::session::BusOptions;
    let ep = format!("tcp/127.0.0.1:{}", crate::roles::free_port()?);
    let a = BusOptions {
        listen: vec![ep.clone()],
        ..Default::default()
    }
    .open()
    .map_err(anyhow::Error::msg)?;
    let b = BusOptions {
        connect: vec![ep],
        ..Default::default()
    }
    .open()
    .map_err(anyhow::Error::msg)?;
    Ok((a, b))
}

/// What a raw subscriber does with each message.
#[derive(Clone, Copy)]
enum RawWork {
    /// Counts it (the reference).
    Count,
    /// Copies the payload out of Zenoh's buffer.
    Copy,
    /// Copies and decodes it into a validated batch (no queue, no pool).
    Decode,
}

/// Raw Zenoh: a callback subscriber doing `work`, a publisher putting pre-encoded payloads
/// with congestion control Block.
fn raw_zenoh_rate(payloads: &[Vec<u8>], steps: u32, seconds: f64, work: RawWork) -> Result<f64> {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    use zenoh::Wait;
    let (rx, tx) = loopback_pair()?;
    let got = Arc::new(AtomicU64::new(0));
    let g = got.clone();
    let _sub = rx
        .declare_subscriber("usg/bench/raw")
        .callback(move |s| {
            match work {
                RawWork::Count => {
                    std::hint::black_box(s.payload().len());
                }
                RawWork::Copy => {
                    std::hint::black_box(s.payload().to_bytes().into_owned());
                }
                RawWork::Decode => {
                    let b = usg_bus_schema::decode_transitions(&s.payload().to_bytes());
                    std::hint::black_box(b.is_ok());
                }
            }
            g.fetch_add(1, Ordering::Relaxed);
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let publ = tx
        .declare_publisher("usg/bench/raw")
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    // Wait for the route.
    let t0 = Instant::now();
    while got.load(Ordering::Relaxed) == 0 {
        publ.put(payloads[0].clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        std::thread::sleep(std::time::Duration::from_millis(5));
        if t0.elapsed().as_secs() > 10 {
            bail!("raw Zenoh: no message arrived within 10 s");
        }
    }
    let start = got.load(Ordering::Relaxed);
    let t0 = Instant::now();
    let mut k = 0;
    while t0.elapsed().as_secs_f64() < seconds {
        publ.put(payloads[k % payloads.len()].clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        k += 1;
    }
    let el = t0.elapsed().as_secs_f64();
    let n = got.load(Ordering::Relaxed) - start;
    Ok(n as f64 * steps as f64 / el)
}

/// A learner of run `bench` writing to `out` that takes batches and never trains
/// (`updates_per_step` at its floor, warm-up the whole replay pool).
fn bus_learner_options(sc: &Scenario, out: &Path) -> usg_learner::service::LearnerOptions {
    let mut config = usg_learner::LearnerConfig::default();
    config.updates_per_step = 1e-6;
    config.warmup_steps = config.replay_capacity;
    usg_learner::service::LearnerOptions {
        run: "bench".into(),
        algo: usg_learner::UavAlgo::PdrmMaddpg,
        scenario: sc.clone(),
        seed: 0,
        out: out.to_path_buf(),
        episodes: None,
        config,
        init_from: None,
        init_ugvs: None,
        lockstep: None,
    }
}

/// The learner's real path: subscriber callback (decode, validate), bounded queue, replay
/// insert, with the learner's flow control honoured by the publisher (as actors do), and
/// no training (`updates_per_step` at its floor), so the bus path alone is timed.
fn learner_path_rate(
    sc: &Scenario,
    payloads: &[Vec<u8>],
    steps: u32,
    seconds: f64,
) -> Result<(f64, u64)> {
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::{Arc, Mutex};
    use usg_bus_schema::session::Shutdown;
    use usg_bus_schema::{Keys, Team};
    use zenoh::Wait;
    let (ls, ps) = loopback_pair()?;
    let out = std::env::temp_dir().join(format!("usg-bench-bus-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let opts = bus_learner_options(sc, &out);
    let shutdown = Shutdown::new();
    let counters: Arc<Mutex<(u64, u64)>> = Arc::default();
    let rejected = Arc::new(AtomicU64::new(0));
    let (c2, r2) = (counters.clone(), rejected.clone());
    let progress: usg_learner::service::Progress = Box::new(move |c| {
        *c2.lock().unwrap_or_else(|p| p.into_inner()) = (c.uav_steps, c.dropped_steps);
        r2.store(c.rejected, Ordering::Relaxed);
    });
    let sd = shutdown.clone();
    let learner =
        std::thread::spawn(move || usg_learner::service::run(&ls, opts, sd, Some(progress)));
    let keys = Keys::new("bench").map_err(anyhow::Error::msg)?;
    // The actor's flow control: the queue fill, this sender's credit (window) and its
    // batches the learner has settled.
    let fill = Arc::new(AtomicU64::new(0f64.to_bits()));
    let window = Arc::new(AtomicU64::new(1));
    let settled = Arc::new(AtomicU64::new(0));
    let (f2, w2, s2) = (fill.clone(), window.clone(), settled.clone());
    let _sub = ps
        .declare_subscriber(keys.flow())
        .callback(move |s| {
            if let Ok(f) =
                usg_bus_schema::decode_json::<usg_bus_schema::Flow>(&s.payload().to_bytes())
            {
                f2.store(f.queue_fill.to_bits(), Ordering::Relaxed);
                w2.store(f.window as u64, Ordering::Relaxed);
                s2.store(f.settled.get(&0).copied().unwrap_or(0), Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let publ = ps
        .declare_publisher(keys.transitions(Team::Uav, 0))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let inserted = || counters.lock().unwrap_or_else(|p| p.into_inner()).0;
    // A failure once the learner runs: it is stopped and its folder removed first.
    let abort = |learner: std::thread::JoinHandle<_>, why: String| {
        shutdown.trigger();
        let _ = learner.join();
        let _ = std::fs::remove_dir_all(&out);
        anyhow::anyhow!(why)
    };
    let mut sent = 0u64;
    let t0 = Instant::now();
    while inserted() == 0 {
        publ.put(payloads[0].clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        sent += 1;
        std::thread::sleep(std::time::Duration::from_millis(20));
        if t0.elapsed().as_secs() > 20 {
            let why = format!(
                "learner: no batch arrived within 20 s ({} rejected)",
                rejected.load(Ordering::Relaxed)
            );
            return Err(abort(learner, why));
        }
    }
    let (s0, d0) = *counters.lock().unwrap_or_else(|p| p.into_inner());
    let t0 = Instant::now();
    let mut k = 0;
    while t0.elapsed().as_secs_f64() < seconds {
        // As an actor does: hold back while its window is spent or the queue is half full.
        while sent.saturating_sub(settled.load(Ordering::Relaxed))
            >= window.load(Ordering::Relaxed).max(1)
            || f64::from_bits(fill.load(Ordering::Relaxed)) > 0.5
        {
            if t0.elapsed().as_secs_f64() > seconds + 10.0 {
                let why = "learner: the sender's credit did not come back within 10 s";
                return Err(abort(learner, why.into()));
            }
            std::thread::yield_now();
        }
        publ.put(payloads[k % payloads.len()].clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        k += 1;
        sent += 1;
    }
    // Let the learner drain what was sent, then read its counters (published every 200 ms).
    let sent_steps = k as u64 * steps as u64;
    let drain = Instant::now();
    loop {
        let (s, d) = *counters.lock().unwrap_or_else(|p| p.into_inner());
        if s - s0 + d - d0 >= sent_steps || drain.elapsed().as_secs() > 10 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let el = t0.elapsed().as_secs_f64();
    shutdown.trigger();
    learner
        .join()
        .map_err(|_| anyhow::anyhow!("learner panicked"))??;
    let (s, d) = *counters.lock().unwrap_or_else(|p| p.into_inner());
    let _ = std::fs::remove_dir_all(&out);
    Ok(((s - s0) as f64 / el, d - d0))
}

pub fn bus(seconds: f64, steps: u32, json: bool) -> Result<()> {
    if seconds.is_nan() || seconds <= 0.0 || steps == 0 {
        bail!("--seconds must be positive and --steps at least 1");
    }
    // Scenario 1's shapes: the learner refuses batches of any other.
    let sc = Scenario::resolve("1")?;
    let payloads: Vec<Vec<u8>> = (0..8)
        .map(|k| {
            let b = sample_batch(&sc, steps, k);
            usg_bus_schema::encode_bulk(&usg_bus_schema::Bulk::Transitions(b))
        })
        .collect();
    eprintln!("timing raw Zenoh pub/sub ({seconds} s) …");
    let raw = raw_zenoh_rate(&payloads, steps, seconds, RawWork::Count)?;
    eprintln!(
        "timing raw Zenoh with a copy, and with a decode, in the callback ({seconds} s each) …"
    );
    let copy = raw_zenoh_rate(&payloads, steps, seconds, RawWork::Copy)?;
    let decode = raw_zenoh_rate(&payloads, steps, seconds, RawWork::Decode)?;
    eprintln!("timing actors → learner replay pool ({seconds} s) …");
    let (ours, dropped) = learner_path_rate(&sc, &payloads, steps, seconds)?;
    let b = BusBench {
        ratio: ours / raw,
        reference: "raw Zenoh 1.10 pub/sub, peer to peer over loopback TCP, same payloads".into(),
        reference_transitions_per_s: raw,
        raw_copy_transitions_per_s: copy,
        raw_decode_transitions_per_s: decode,
        learner_transitions_per_s: ours,
        learner_dropped_steps: dropped,
        steps_per_batch: steps,
        batch_bytes: payloads[0].len(),
    };
    if json {
        println!("{}", serde_json::to_string(&b)?);
    } else {
        println!(
            "transitions per second, UAV batches of {} steps ({} bytes)",
            b.steps_per_batch, b.batch_bytes
        );
        println!(
            "  raw Zenoh        {:>12.0}  {}",
            b.reference_transitions_per_s, b.reference
        );
        println!(
            "  raw + copy       {:>12.0}  {:.2}× raw",
            b.raw_copy_transitions_per_s,
            b.raw_copy_transitions_per_s / b.reference_transitions_per_s
        );
        println!(
            "  raw + decode     {:>12.0}  {:.2}× raw",
            b.raw_decode_transitions_per_s,
            b.raw_decode_transitions_per_s / b.reference_transitions_per_s
        );
        println!(
            "  into the replay  {:>12.0}  {:.2}× raw ({} steps dropped)",
            b.learner_transitions_per_s, b.ratio, b.learner_dropped_steps
        );
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// usg bench train

#[derive(Serialize)]
struct TrainPoint {
    actors: u32,
    /// On the lockstep schedule (`usg train --lockstep`).
    lockstep: bool,
    env_steps_per_s: f64,
    updates_per_s: f64,
    /// env_steps_per_s ÷ the target.
    ratio: f64,
    /// 6,000 episodes of the scenario's length at this rate.
    hours_for_6000_episodes: f64,
    dropped_steps: u64,
}

#[derive(Serialize)]
struct TrainBench {
    reference: String,
    target_env_steps_per_s: f64,
    algo: String,
    seconds: f64,
    points: Vec<TrainPoint>,
}

/// End-to-end `usg train` throughput: learner and K actors in one process, PDRM-MADDPG with
/// the learner settings of `config` (default: the defaults) on `scenario`, for `seconds`
/// each (after the first weights are out); with `lockstep`, each actor count also on the
/// lockstep schedule, right after the free run it is compared with.
pub fn train(
    seconds: f64,
    actors: &[u32],
    config: Option<std::path::PathBuf>,
    scenario: &str,
    lockstep: bool,
    json: bool,
) -> Result<()> {
    if seconds.is_nan() || seconds <= 0.0 || actors.is_empty() || actors.contains(&0) {
        bail!("--seconds must be positive and every --actors count at least 1");
    }
    // The paper's 6,000 episodes × 1,800 steps inside two hours.
    let target = 6000.0 * 1800.0 / 7200.0;
    let episode_steps = Scenario::resolve(scenario)?.episode.steps as f64;
    let mut points = Vec::new();
    let modes: &[bool] = if lockstep { &[false, true] } else { &[false] };
    for (&k, &ls) in actors
        .iter()
        .flat_map(|k| modes.iter().map(move |m| (k, m)))
    {
        let (sps, ups, dropped) = time_train(k, seconds, scenario, ls, &config)?;
        points.push(TrainPoint {
            actors: k,
            lockstep: ls,
            env_steps_per_s: sps,
            updates_per_s: ups,
            ratio: sps / target,
            hours_for_6000_episodes: 6000.0 * episode_steps / sps.max(1e-9) / 3600.0,
            dropped_steps: dropped,
        });
    }
    let b = TrainBench {
        reference: "the paper's 6,000 episodes × 1,800 steps in two hours".into(),
        target_env_steps_per_s: target,
        algo: format!(
            "pdrm-maddpg, scenario {scenario}, learner config {}",
            config
                .as_ref()
                .map_or("default".into(), |p| p.display().to_string())
        ),
        seconds,
        points,
    };
    if json {
        println!("{}", serde_json::to_string(&b)?);
    } else {
        println!(
            "usg train end to end, env steps per second (target {target:.0}: {})",
            b.reference
        );
        for p in &b.points {
            println!(
                "  {} actor(s){}  {:>8.0} steps/s  {:>6.1} UAV updates/s  {:.2}× target  6,000 episodes in {:.1} h  ({} steps dropped)",
                p.actors,
                if p.lockstep { " lockstep" } else { "" },
                p.env_steps_per_s,
                p.updates_per_s,
                p.ratio,
                p.hours_for_6000_episodes,
                p.dropped_steps
            );
        }
    }
    Ok(())
}

/// `usg train` with `k` actors for `seconds` after the first steps arrive: env steps per
/// second into the UAVs' pool, UAV updates per second, and the steps dropped.
fn time_train(
    k: u32,
    seconds: f64,
    scenario: &str,
    lockstep: bool,
    config: &Option<std::path::PathBuf>,
) -> Result<(f64, f64, u64)> {
    use std::sync::{Arc, Mutex};
    use usg_bus_schema::session::Shutdown;
    let out = std::env::temp_dir().join(format!("usg-bench-train-{}-{k}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let t = crate::roles::TrainArgs {
        algo: usg_learner::UavAlgo::PdrmMaddpg,
        scenario: scenario.into(),
        seed: 0,
        out: out.clone(),
        config: config.clone(),
        init_from: None,
        init_ugvs: None,
        lockstep: lockstep.then_some(0),
    };
    let opts = t.learner_options("bench-train", None, Some(k))?;
    let shutdown = Shutdown::new();
    // (when, steps in, updates, steps dropped), at every progress report.
    type Seen = Vec<(Instant, u64, u64, u64)>;
    let seen: Arc<Mutex<Seen>> = Arc::default();
    let s2 = seen.clone();
    let progress: usg_learner::service::Progress = Box::new(move |c| {
        s2.lock().unwrap_or_else(|p| p.into_inner()).push((
            Instant::now(),
            c.uav_steps,
            c.uav_updates,
            c.dropped_steps,
        ));
    });
    let sd = shutdown.clone();
    let a = crate::roles::ActorArgs {
        envs: 4,
        noise: 0.3,
        noise_decay: 0.9987,
        uav_noise_scale: 1.0,
        scripted_ugvs: 0.0,
        past_ugvs: 0.0,
        past_uavs: 0.0,
        ask_every: None,
        ask_learned: false,
        oracle_truth: false,
        no_ask: false,
        answer_timeout: 10.0,
        pace: None,
    };
    eprintln!("timing usg train with {k} actor(s) for {seconds} s …");
    let h = std::thread::spawn(move || {
        crate::roles::run_local(opts, k, &a, None, sd, Some(progress), None)
    });
    // Measure from the first steps in to `seconds` later.
    let t0 = Instant::now();
    loop {
        std::thread::sleep(std::time::Duration::from_millis(100));
        let first = seen
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .find(|x| x.1 > 0)
            .copied();
        if let Some(f) = first
            && f.0.elapsed().as_secs_f64() >= seconds
        {
            break;
        }
        if t0.elapsed().as_secs_f64() > seconds + 120.0 {
            break;
        }
    }
    shutdown.trigger();
    h.join().map_err(|_| anyhow::anyhow!("train panicked"))??;
    let v = seen.lock().unwrap_or_else(|p| p.into_inner()).clone();
    let first = v
        .iter()
        .find(|x| x.1 > 0)
        .copied()
        .context("no steps arrived")?;
    let last = *v.last().expect("non-empty");
    let el = (last.0 - first.0).as_secs_f64().max(1e-9);
    let sps = (last.1 - first.1) as f64 / el;
    let _ = std::fs::remove_dir_all(&out);
    Ok((sps, (last.2 - first.2) as f64 / el, last.3))
}
