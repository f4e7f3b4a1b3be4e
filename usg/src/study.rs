//! `usg study`: one recipe (a `usg train` command line) over many training seeds, and what
//! it comes to on the test seeds.
//!
//! A study folder holds `recipe.json` (the train arguments, fixed for the folder), one run
//! folder per training seed (`seed-<S>/`, a plain `usg train --out`), each run's
//! evaluations cached beside it (`seed-<S>/study-<which>-<vs>-<episodes>-<seed0>.json`),
//! and the study's answer: `study.json` and `study.png`. A seed whose checkpoint already
//! holds the recipe's episodes is never trained again; one interrupted part-way resumes
//! from its checkpoint (`usg train`'s own resume). Running the same command again after an
//! interruption finishes the study; running it with more seeds extends it.
//!
//! Every run is in lockstep, so a seed's checkpoint is the same on any machine. Each is
//! scored by its win rate against the scripted evader on the test seeds; over seeds the
//! study reports the worst, the median and the interquartile mean with its stratified
//! bootstrap interval (`usg_sim::aggregate`), and counts the seeds in the one-lock trap.

use crate::roles;
use anyhow::{Context, Result, bail};
use clap::Parser;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::Instant;
use usg_sim::Scenario;
use usg_sim::aggregate::{self, BOOTSTRAP_REPS};
use usg_sim::eval::{EvalSummary, evaluate};

/// A seed is in the one-lock trap when its UAVs hold exactly one UGV locked on at least this
/// fraction of the test steps …
pub const TRAP_ONE_LOCK: f64 = 0.5;
/// … while winning less than this.
pub const TRAP_WIN: f64 = 0.2;

#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct Args {
    #[command(subcommand)]
    pub cmd: Option<Sub>,
    /// Training seeds, comma-separated (`41,42,43`).
    #[arg(long, value_delimiter = ',', required = true)]
    pub seeds: Vec<u64>,
    /// The study folder (created; an existing one is resumed or extended).
    #[arg(long, required = true)]
    pub out: Option<PathBuf>,
    /// Seeds trained side by side. Each `usg train` uses every core it is given, so more
    /// than one pays only where cores are idle.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// First test seed: each run plays the test episodes on seeds S0, S0+1, …
    #[arg(long, default_value_t = 0)]
    pub eval_seed: u64,
    /// Test episodes per run.
    #[arg(long, default_value_t = 1000)]
    pub eval_episodes: u64,
    /// Keep each finished run's replay pools (`replay-*.bin`, hundreds of MB a run); by
    /// default they are removed once the run holds its episodes.
    #[arg(long)]
    pub keep_replay: bool,
    /// Also train a UGV best response of this many episodes to each seed's final UAVs
    /// (`usg exploit` from fresh networks and, where the run's UGVs learned, from them; in
    /// `seed-S/exploit/`, with the recipe's actors and learner config) and report the UAVs'
    /// win rate against the strongest.
    #[arg(long, value_name = "EPISODES")]
    pub exploit: Option<u64>,
    /// Print the study as one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// The `usg train` arguments, without --seed and --out, after `--`.
    #[arg(last = true)]
    pub train: Vec<String>,
}

#[derive(clap::Subcommand)]
pub enum Sub {
    /// Two studies' IQM, worst and median side by side, and the IQM difference A − B with its
    /// bootstrap interval (both studies must use the same scenario and test seeds).
    Compare {
        a: PathBuf,
        b: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Several studies as one markdown table: each study's recipe (the arguments it does not
    /// share with the others), seeds, and final and `best.usgc` worst / median / IQM.
    Table {
        /// Study folders (their `study.json`) or study JSON files (`usg study --json`).
        #[arg(required = true)]
        studies: Vec<PathBuf>,
    },
}

/// The fixed part of a study folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Recipe {
    /// The `usg train` arguments every seed runs with (no --seed, no --out).
    train: Vec<String>,
}

/// What `usg train` makes of the recipe's arguments.
struct Parsed {
    scenario: String,
    episodes: u64,
    actors: u32,
    config: Option<PathBuf>,
}

/// Checks that `train` is a `usg train` command line without --seed and --out, in
/// lockstep, and returns what the study needs from it.
fn parse_recipe(train: &[String]) -> Result<Parsed> {
    for a in train {
        let name = a.split('=').next().unwrap_or("");
        if matches!(name, "--seed" | "--out") {
            bail!("the train arguments must not hold {name}: the study sets it for each seed");
        }
        if name == "--free" {
            bail!(
                "a study runs in lockstep (each seed's run the same on any machine): drop --free"
            );
        }
    }
    let line = ["usg", "train"]
        .into_iter()
        .map(String::from)
        .chain(train.iter().cloned())
        .chain(["--seed", "0", "--out", "study-check"].map(String::from));
    let cli = crate::Cli::try_parse_from(line).map_err(|e| {
        anyhow::anyhow!(
            "the arguments after `--` are not a `usg train` command line: {}",
            e.to_string().trim()
        )
    })?;
    match cli.cmd {
        crate::Cmd::Train { run, .. } => {
            Scenario::resolve(&run.t.scenario)?;
            Ok(Parsed {
                scenario: run.t.scenario,
                episodes: run.episodes,
                actors: run.actors,
                config: run.t.config,
            })
        }
        _ => unreachable!("parsed as `usg train`"),
    }
}

/// One evaluation of a run: the UAVs of one checkpoint against one opponent.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Scored {
    pub win_rate: f64,
    pub win_ci: [f64; 2],
    /// Mean start of the 1st, 2nd and 3rd simultaneous lock over the episodes that reach
    /// it (s), and how many do.
    pub lock_times: [Option<f64>; 3],
    pub lock_counts: [u64; 3],
    /// Mean fraction of steps with exactly one UGV locked.
    pub one_lock_fraction: f64,
    /// Mean fraction of the UAVs' action values with |a| > 0.99 (none where not measured).
    #[serde(default)]
    pub uav_saturation: Option<f64>,
}

impl From<&EvalSummary> for Scored {
    fn from(s: &EvalSummary) -> Self {
        Scored {
            win_rate: s.win_rate,
            win_ci: s.win_ci,
            lock_times: s.lock_times,
            lock_counts: s.lock_counts,
            one_lock_fraction: s.one_lock_fraction,
            uav_saturation: s.uav_saturation,
        }
    }
}

/// One training seed's row.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SeedResult {
    pub seed: u64,
    pub run: PathBuf,
    /// The final checkpoint against the scripted evader.
    pub win_rate: f64,
    pub win_ci: [f64; 2],
    pub lock_times: [Option<f64>; 3],
    pub lock_counts: [u64; 3],
    pub one_lock_fraction: f64,
    /// Mean fraction of the final UAVs' action values with |a| > 0.99 against the scripted
    /// evader: a saturated tanh actor (none where not measured).
    #[serde(default)]
    pub uav_saturation: Option<f64>,
    /// In the one-lock trap: one UGV locked on ≥ 50% of steps while winning < 20%.
    pub trap: bool,
    /// `best.usgc` (kept by validation on the validation seeds) against the scripted evader.
    pub best: Option<Scored>,
    /// The final UAVs against the run's own final UGVs, where the UGVs learned.
    pub own: Option<Scored>,
    /// The final UAVs against the strongest UGV best response (`--exploit`), and its
    /// checkpoint.
    #[serde(default)]
    pub exploit: Option<Exploited>,
    pub uav_updates: u64,
    pub ugv_updates: u64,
    /// Seconds the run trained in this study's last `usg train` of it (none where it was
    /// trained before).
    pub train_seconds: Option<f64>,
}

/// A seed's UAVs against the strongest of their exploiters (`usg exploit`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Exploited {
    /// The exploiters' training episodes.
    pub episodes: u64,
    pub win_rate: f64,
    pub win_ci: [f64; 2],
    pub exploiter: PathBuf,
}

/// Worst, median and IQM of one score over the seeds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Spread {
    pub worst: f64,
    pub median: f64,
    pub iqm: f64,
    pub iqm_ci: [f64; 2],
    pub mean: f64,
}

impl Spread {
    fn of(x: &[f64]) -> Spread {
        Spread {
            worst: aggregate::worst(x),
            median: aggregate::median(x),
            iqm: aggregate::iqm(x),
            iqm_ci: aggregate::bootstrap_ci(&[x], aggregate::iqm, BOOTSTRAP_REPS),
            mean: x.iter().sum::<f64>() / x.len().max(1) as f64,
        }
    }
}

/// What `usg study` writes to `study.json` and prints with `--json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyResult {
    pub train: Vec<String>,
    pub scenario: String,
    pub eval_seed: u64,
    pub eval_episodes: u64,
    pub per_seed: Vec<SeedResult>,
    /// Over the final checkpoints' win rates against the scripted evader.
    pub worst: f64,
    pub median: f64,
    pub iqm: f64,
    pub iqm_ci: [f64; 2],
    pub mean: f64,
    /// Seeds in the one-lock trap.
    pub traps: usize,
    /// The same over `best.usgc` (where every seed has one).
    pub best: Option<Spread>,
    /// The same against each run's own final UGVs (where every seed's UGVs learned).
    pub own: Option<Spread>,
    /// The same against each seed's strongest exploiter (with `--exploit`).
    #[serde(default)]
    pub exploit: Option<Spread>,
    /// The scripted searcher against the scripted evader on the same test seeds.
    pub scripted: Scored,
}

/// `usg study …`.
pub fn command(a: Args) -> Result<()> {
    match a.cmd {
        Some(Sub::Compare { a, b, json }) => return compare(&a, &b, json),
        Some(Sub::Table { studies }) => {
            print!("{}", table_of(&studies)?);
            return Ok(());
        }
        None => {}
    }
    let out = a.out.clone().expect("clap requires --out");
    if a.seeds.is_empty() {
        bail!("--seeds needs at least one seed");
    }
    if a.jobs == 0 {
        bail!("--jobs must be at least 1");
    }
    if a.eval_episodes == 0 {
        bail!("--eval-episodes must be at least 1");
    }
    let mut seeds = a.seeds.clone();
    seeds.sort_unstable();
    seeds.dedup();
    let parsed = parse_recipe(&a.train)?;
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let recipe = Recipe {
        train: a.train.clone(),
    };
    if let Some(held) = fix_file(&out.join("recipe.json"), &recipe)? {
        bail!(
            "{} holds a study of another recipe (train arguments {:?}, not {:?}): use another --out",
            out.display(),
            held.train,
            recipe.train
        );
    }
    let times = train_all(
        &out,
        &seeds,
        &a.train,
        parsed.episodes,
        a.jobs,
        a.keep_replay,
    )?;
    let sc = Scenario::resolve(&parsed.scenario)?;
    let mut per_seed = Vec::new();
    for &s in &seeds {
        let mut r = score_seed(&out, s, &sc, &parsed.scenario, a.eval_episodes, a.eval_seed)?;
        r.train_seconds = times.iter().find(|(k, _)| *k == s).map(|(_, t)| *t);
        if let Some(n) = a.exploit {
            let e = crate::exploit::run(&crate::exploit::Args {
                uav: r.run.clone(),
                episodes: n,
                out: r.run.join("exploit"),
                scenario: parsed.scenario.clone(),
                seed: s,
                actors: parsed.actors,
                config: parsed.config.clone(),
                from_ugv: Vec::new(),
                no_scratch: false,
                eval_seed: a.eval_seed,
                eval_episodes: a.eval_episodes,
                json: false,
            })
            .with_context(|| format!("exploiting seed {s}"))?;
            r.exploit = Some(Exploited {
                episodes: n,
                win_rate: e.win_rate,
                win_ci: e.win_ci,
                exploiter: e.exploiter,
            });
        }
        per_seed.push(r);
    }
    let scripted = scripted_baseline(&out, &sc, &parsed.scenario, a.eval_episodes, a.eval_seed)?;
    let result = summarise(
        &a.train,
        &parsed.scenario,
        a.eval_seed,
        a.eval_episodes,
        per_seed,
        scripted,
    );
    std::fs::write(out.join("study.json"), serde_json::to_vec_pretty(&result)?)
        .with_context(|| format!("writing {}", out.join("study.json").display()))?;
    draw(&result, &out.join("study.png"))?;
    if a.json {
        println!("{}", serde_json::to_string(&result)?);
    } else {
        print!("{}", table(&result));
        println!(
            "wrote {} and {}",
            out.join("study.json").display(),
            out.join("study.png").display()
        );
    }
    Ok(())
}

/// Fixes what a folder is of: writes `value` to `path` (JSON) where it is not there yet;
/// returns what the file holds where that differs (the caller refuses it).
pub(crate) fn fix_file<T>(path: &Path, value: &T) -> Result<Option<T>>
where
    T: Serialize + serde::de::DeserializeOwned + PartialEq,
{
    match std::fs::read_to_string(path) {
        Ok(text) => {
            let held: T = serde_json::from_str(&text)
                .with_context(|| format!("reading {}", path.display()))?;
            Ok((held != *value).then_some(held))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::write(path, serde_json::to_vec_pretty(value)?)
                .with_context(|| format!("writing {}", path.display()))?;
            Ok(None)
        }
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// The study's figures from its seeds' rows.
fn summarise(
    train: &[String],
    scenario: &str,
    eval_seed: u64,
    eval_episodes: u64,
    per_seed: Vec<SeedResult>,
    scripted: Scored,
) -> StudyResult {
    let wins: Vec<f64> = per_seed.iter().map(|r| r.win_rate).collect();
    let all = Spread::of(&wins);
    let best: Option<Vec<f64>> = per_seed
        .iter()
        .map(|r| r.best.as_ref().map(|b| b.win_rate))
        .collect();
    let own: Option<Vec<f64>> = per_seed
        .iter()
        .map(|r| r.own.as_ref().map(|b| b.win_rate))
        .collect();
    let exploit: Option<Vec<f64>> = per_seed
        .iter()
        .map(|r| r.exploit.as_ref().map(|b| b.win_rate))
        .collect();
    StudyResult {
        train: train.to_vec(),
        scenario: scenario.to_string(),
        eval_seed,
        eval_episodes,
        traps: per_seed.iter().filter(|r| r.trap).count(),
        per_seed,
        worst: all.worst,
        median: all.median,
        iqm: all.iqm,
        iqm_ci: all.iqm_ci,
        mean: all.mean,
        best: best.map(|b| Spread::of(&b)),
        own: own.map(|o| Spread::of(&o)),
        exploit: exploit.map(|x| Spread::of(&x)),
        scripted,
    }
}

fn run_dir(out: &Path, seed: u64) -> PathBuf {
    out.join(format!("seed-{seed}"))
}

/// The episodes a run's checkpoint holds, if it has one.
pub(crate) fn trained_episodes(run: &Path) -> Option<u64> {
    let f = run.join(usg_learner::checkpoint::FILE_NAME);
    if !f.exists() {
        return None;
    }
    usg_learner::checkpoint::Checkpoint::load(&f)
        .ok()
        .map(|c| c.counters.episodes)
}

/// Trains every seed whose run does not yet hold `episodes`, `jobs` at a time, each as a
/// `usg train` process of this executable with its log in the run folder. Returns the
/// seconds each trained seed took.
fn train_all(
    out: &Path,
    seeds: &[u64],
    train: &[String],
    episodes: u64,
    jobs: usize,
    keep_replay: bool,
) -> Result<Vec<(u64, f64)>> {
    let todo: Vec<u64> = seeds
        .iter()
        .copied()
        .filter(|&s| trained_episodes(&run_dir(out, s)).is_none_or(|e| e < episodes))
        .collect();
    let done = seeds.len() - todo.len();
    if done > 0 {
        eprintln!("study: {done} of {} seeds already trained", seeds.len());
    }
    let exe = this_executable()?;
    let queue = Mutex::new(todo.clone().into_iter());
    let results: Mutex<Vec<(u64, Result<f64>)>> = Mutex::new(Vec::new());
    let started = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..jobs.min(todo.len()) {
            s.spawn(|| {
                loop {
                    let Some(seed) = queue.lock().unwrap().next() else {
                        break;
                    };
                    let r = train_one(&exe, out, seed, train, episodes);
                    if let Ok(t) = &r {
                        eprintln!(
                            "study: seed {seed} trained in {:.0} s ({:.0} s into the study)",
                            t,
                            started.elapsed().as_secs_f64()
                        );
                    }
                    results.lock().unwrap().push((seed, r));
                }
            });
        }
    });
    let mut times = Vec::new();
    let mut failed = Vec::new();
    for (seed, r) in results.into_inner().unwrap() {
        match r {
            Ok(t) => times.push((seed, t)),
            Err(e) => failed.push(format!("seed {seed}: {e:#}")),
        }
    }
    if !keep_replay {
        for &s in seeds {
            let run = run_dir(out, s);
            if trained_episodes(&run).is_some_and(|e| e >= episodes) {
                remove_replays(&run);
            }
        }
    }
    if !failed.is_empty() {
        bail!(
            "{} of {} seeds did not finish training (run the same command again to resume them):\n  {}",
            failed.len(),
            todo.len(),
            failed.join("\n  ")
        );
    }
    Ok(times)
}

/// The executable a study's runs are started from: the one running now, even where a
/// rebuild has since replaced its file (Linux's `/proc/self/exe` names the running image),
/// so that every seed of a study trains with the same build.
pub(crate) fn this_executable() -> Result<PathBuf> {
    let own = Path::new("/proc/self/exe");
    if own.exists() {
        return Ok(own.to_path_buf());
    }
    std::env::current_exe().context("finding the usg executable")
}

pub(crate) fn remove_replays(run: &Path) {
    let Ok(entries) = std::fs::read_dir(run) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with("replay-")
            && name.ends_with(".bin")
            && let Err(err) = std::fs::remove_file(e.path())
        {
            tracing::warn!("removing {}: {err}", e.path().display());
        }
    }
}

/// One seed's `usg train`, its output appended to `seed-<S>/train.log`.
fn train_one(exe: &Path, out: &Path, seed: u64, train: &[String], episodes: u64) -> Result<f64> {
    let mut args = train.to_vec();
    args.extend(["--seed".to_string(), seed.to_string()]);
    train_in(
        exe,
        &run_dir(out, seed),
        &args,
        episodes,
        &format!("study: seed {seed}"),
    )
}

/// `usg train ARGS --out RUN` as a child process of this executable, its output appended
/// to `RUN/train.log`, to the end of `episodes` (resumed where RUN holds a checkpoint).
/// Returns the seconds it took.
pub(crate) fn train_in(
    exe: &Path,
    run: &Path,
    args: &[String],
    episodes: u64,
    what: &str,
) -> Result<f64> {
    std::fs::create_dir_all(run).with_context(|| format!("creating {}", run.display()))?;
    let log_path = run.join("train.log");
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let resumed = trained_episodes(run).is_some();
    eprintln!(
        "{what} {} (log {})",
        if resumed { "resumes" } else { "trains" },
        log_path.display()
    );
    let t0 = Instant::now();
    let mut cmd = Command::new(exe);
    cmd.arg("train")
        .args(args)
        .arg("--out")
        .arg(run)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    end_with_this_thread(&mut cmd);
    let status = cmd
        .status()
        .with_context(|| format!("starting {}", exe.display()))?;
    let secs = t0.elapsed().as_secs_f64();
    if !status.success() {
        bail!(
            "usg train exited with {status}; its log: {}",
            log_path.display()
        );
    }
    match trained_episodes(run) {
        Some(e) if e >= episodes => Ok(secs),
        e => bail!(
            "usg train stopped at {} of {episodes} episodes (interrupted?); its log: {}",
            e.unwrap_or(0),
            log_path.display()
        ),
    }
}

/// Has the child `cmd` starts receive SIGTERM when the thread that starts it ends, so that
/// a study (or population, or exploit) killed in any way takes its training runs with it:
/// each saves its checkpoint and replay pools as on Ctrl-C and stops, where it would
/// otherwise train on unseen, into a folder the next command resumes. The thread waits
/// for the child, so it lives exactly as long as the child is wanted (Linux ties the
/// signal to the thread, not the process). Elsewhere than Linux, nothing is set.
fn end_with_this_thread(cmd: &mut Command) {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        let parent = std::process::id() as libc::pid_t;
        // SAFETY: between fork and exec the closure calls only prctl and getppid, both
        // async-signal-safe, and allocates nothing.
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The parent may have died before the signal was asked for.
                if libc::getppid() != parent {
                    return Err(std::io::Error::other("the process that started it ended"));
                }
                Ok(())
            });
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = cmd;
}

/// An evaluation of `uav` against `ugv`, or its cached copy in `cache` (kept while both
/// policies' labels, which name the checkpoint's version, are the same).
pub(crate) fn scored(
    sc: &Scenario,
    uav: &str,
    ugv: &str,
    episodes: u64,
    seed0: u64,
    cache: &Path,
) -> Result<EvalSummary> {
    let u = roles::resolve_policy(uav, sc).with_context(|| format!("loading the UAVs of {uav}"))?;
    let g = roles::resolve_policy(ugv, sc).with_context(|| format!("loading the UGVs of {ugv}"))?;
    if let Ok(text) = std::fs::read_to_string(cache)
        && let Ok(s) = serde_json::from_str::<EvalSummary>(&text)
        && s.uav_policy == u.to_string()
        && s.ugv_policy == g.to_string()
        && s.episodes == episodes
        && s.seed0 == seed0
        && s.lock_survival.is_some()
    {
        return Ok(s);
    }
    let bar = roles::episode_bar(episodes, format!("{u} vs {g}"));
    let outcomes = evaluate(sc, &u, &g, episodes, seed0, &|n| bar.set_position(n));
    bar.finish_and_clear();
    let s = EvalSummary::from_outcomes(sc, &u, &g, seed0, &outcomes);
    if let Err(e) = std::fs::write(cache, serde_json::to_vec(&s)?) {
        tracing::warn!("not caching {}: {e}", cache.display());
    }
    Ok(s)
}

pub(crate) fn safe(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect()
}

/// One seed's evaluations: the final checkpoint and `best.usgc` against the scripted
/// evader, and the final UAVs against their own UGVs where these learned.
fn score_seed(
    out: &Path,
    seed: u64,
    sc: &Scenario,
    scenario: &str,
    episodes: u64,
    seed0: u64,
) -> Result<SeedResult> {
    let run = run_dir(out, seed);
    let ckpt = run.join(usg_learner::checkpoint::FILE_NAME);
    let c = usg_learner::checkpoint::Checkpoint::load(&ckpt).map_err(anyhow::Error::msg)?;
    let key = |which: &str, vs: &str| {
        run.join(format!(
            "study-{which}-{vs}-{}-{episodes}-{seed0}.json",
            safe(scenario)
        ))
    };
    let path = |p: &Path| p.to_string_lossy().to_string();
    let fin = scored(
        sc,
        &path(&ckpt),
        "scripted",
        episodes,
        seed0,
        &key("final", "scripted"),
    )?;
    let best_file = run.join("best.usgc");
    let best = if best_file.exists() {
        Some(Scored::from(&scored(
            sc,
            &path(&best_file),
            "scripted",
            episodes,
            seed0,
            &key("best", "scripted"),
        )?))
    } else {
        None
    };
    let own = if c.counters.ugv_updates > 0 {
        Some(Scored::from(&scored(
            sc,
            &path(&ckpt),
            &path(&ckpt),
            episodes,
            seed0,
            &key("final", "own"),
        )?))
    } else {
        None
    };
    Ok(SeedResult {
        seed,
        run,
        win_rate: fin.win_rate,
        win_ci: fin.win_ci,
        lock_times: fin.lock_times,
        lock_counts: fin.lock_counts,
        one_lock_fraction: fin.one_lock_fraction,
        uav_saturation: fin.uav_saturation,
        trap: fin.one_lock_fraction >= TRAP_ONE_LOCK && fin.win_rate < TRAP_WIN,
        best,
        own,
        exploit: None,
        uav_updates: c.counters.uav_updates,
        ugv_updates: c.counters.ugv_updates,
        train_seconds: None,
    })
}

fn scripted_baseline(
    out: &Path,
    sc: &Scenario,
    scenario: &str,
    episodes: u64,
    seed0: u64,
) -> Result<Scored> {
    let cache = out.join(format!(
        "scripted-{}-{episodes}-{seed0}.json",
        safe(scenario)
    ));
    Ok(Scored::from(&scored(
        sc, "scripted", "scripted", episodes, seed0, &cache,
    )?))
}

pub(crate) fn pct(x: f64) -> String {
    format!("{:.1}%", 100.0 * x)
}

pub(crate) fn pct_ci(c: [f64; 2]) -> String {
    format!("[{:.1}–{:.1}]", 100.0 * c[0], 100.0 * c[1])
}

/// The markdown tables of a study: one row per seed, then the summary over seeds.
pub fn table(r: &StudyResult) -> String {
    let mut s = format!(
        "{}: `usg train {}`, {} test episodes from seed {} per run, against the scripted evader\n\n",
        Scenario::resolve(&r.scenario).map_or(r.scenario.clone(), |s| s.name),
        r.train.join(" "),
        r.eval_episodes,
        r.eval_seed
    );
    s += "| seed | win rate [95% CI] | one UGV locked | UAV actions saturated | 1st / 2nd / 3rd lock (s) | best.usgc | vs own UGVs | vs exploiter | trap |\n|---|---|---|---|---|---|---|---|---|\n";
    for p in &r.per_seed {
        let locks: Vec<String> = p
            .lock_times
            .iter()
            .map(|t| t.map_or("–".into(), |t| format!("{t:.1}")))
            .collect();
        s += &format!(
            "| {} | {} {} | {} | {} | {} | {} | {} | {} | {} |\n",
            p.seed,
            pct(p.win_rate),
            pct_ci(p.win_ci),
            pct(p.one_lock_fraction),
            p.uav_saturation.map_or("–".into(), pct),
            locks.join(" / "),
            p.best.as_ref().map_or("–".into(), |b| pct(b.win_rate)),
            p.own.as_ref().map_or("–".into(), |b| pct(b.win_rate)),
            p.exploit.as_ref().map_or("–".into(), |b| pct(b.win_rate)),
            if p.trap { "yes" } else { "" }
        );
    }
    s += "\n| over seeds | worst | median | IQM [95% bootstrap CI] | mean |\n|---|---|---|---|---|\n";
    let row = |name: &str, x: &Spread| {
        format!(
            "| {name} | {} | {} | {} {} | {} |\n",
            pct(x.worst),
            pct(x.median),
            pct(x.iqm),
            pct_ci(x.iqm_ci),
            pct(x.mean)
        )
    };
    s += &row(
        "final checkpoint",
        &Spread {
            worst: r.worst,
            median: r.median,
            iqm: r.iqm,
            iqm_ci: r.iqm_ci,
            mean: r.mean,
        },
    );
    if let Some(b) = &r.best {
        s += &row("best.usgc", b);
    }
    if let Some(o) = &r.own {
        s += &row("final vs own UGVs", o);
    }
    if let (Some(x), Some(n)) = (
        &r.exploit,
        r.per_seed.first().and_then(|p| p.exploit.as_ref()),
    ) {
        s += &row(
            &format!("final vs its strongest exploiter ({} episodes)", n.episodes),
            x,
        );
    }
    s += &format!(
        "\n{} of {} seeds in the one-lock trap (one UGV locked ≥ {:.0}% of steps, winning < {:.0}%); the scripted searcher wins {} {} of the same test seeds\n",
        r.traps,
        r.per_seed.len(),
        100.0 * TRAP_ONE_LOCK,
        100.0 * TRAP_WIN,
        pct(r.scripted.win_rate),
        pct_ci(r.scripted.win_ci)
    );
    s
}

/// The study as a picture: each seed's win rate with its Wilson interval (●: final
/// checkpoint, ○: best.usgc), the IQM and its bootstrap band, the scripted searcher's line.
fn draw(r: &StudyResult, out: &Path) -> Result<()> {
    let _ =
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    let n = r.per_seed.len().max(1);
    let w = (160 + 90 * n as u32).max(640);
    let root = BitMapBackend::new(out, (w, 480)).into_drawing_area();
    let e = |e: DrawErr| anyhow::anyhow!("drawing {}: {e}", out.display());
    root.fill(&WHITE).map_err(e)?;
    let name = Scenario::resolve(&r.scenario).map_or(r.scenario.clone(), |s| s.name);
    let title = format!("{name}: win rate per training seed against the scripted evader");
    let labels: Vec<String> = r
        .per_seed
        .iter()
        .map(|p| format!("seed {}", p.seed))
        .collect();
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(20)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.5..n as f64 - 0.5, 0.0..135.0)
        .map_err(e)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n)
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_labels(14)
        .y_label_formatter(&|y| {
            if *y <= 100.0 + 1e-9 {
                format!("{y:.0}")
            } else {
                String::new()
            }
        })
        .y_desc("win rate on the test seeds (%)")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(e)?;
    let x0 = -0.5;
    let x1 = n as f64 - 0.5;
    let band = RGBColor(70, 120, 200);
    if r.iqm_ci.iter().all(|v| v.is_finite()) {
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x0, 100.0 * r.iqm_ci[0]), (x1, 100.0 * r.iqm_ci[1])],
                band.mix(0.18).filled(),
            )))
            .map_err(e)?;
    }
    chart
        .draw_series(LineSeries::new(
            [(x0, 100.0 * r.iqm), (x1, 100.0 * r.iqm)],
            band.stroke_width(2),
        ))
        .map_err(e)?
        .label(format!(
            "IQM {} {} (band: 95% bootstrap)",
            pct(r.iqm),
            pct_ci(r.iqm_ci)
        ))
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], band.stroke_width(2)));
    let grey = RGBColor(120, 120, 120);
    chart
        .draw_series(DashedLineSeries::new(
            [
                (x0, 100.0 * r.scripted.win_rate),
                (x1, 100.0 * r.scripted.win_rate),
            ],
            8,
            5,
            grey.stroke_width(2),
        ))
        .map_err(e)?
        .label(format!("scripted searcher {}", pct(r.scripted.win_rate)))
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], grey.stroke_width(2)));
    seed_points(&mut chart, r, e)?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

/// The study figure's chart: seeds across, win rate (%) up.
type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;
type DrawErr = DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>;

/// Each seed's win rate and Wilson interval (●: final checkpoint, black in the one-lock
/// trap; ○: best.usgc), with their legend entries.
fn seed_points(
    chart: &mut Chart,
    r: &StudyResult,
    e: impl Fn(DrawErr) -> anyhow::Error + Copy,
) -> Result<()> {
    let dot = RGBColor(200, 60, 40);
    for (i, p) in r.per_seed.iter().enumerate() {
        let x = i as f64 - 0.08;
        chart
            .draw_series(std::iter::once(PathElement::new(
                [(x, 100.0 * p.win_ci[0]), (x, 100.0 * p.win_ci[1])],
                dot.stroke_width(2),
            )))
            .map_err(e)?;
        let colour = if p.trap { RGBColor(0, 0, 0) } else { dot };
        chart
            .draw_series(std::iter::once(Circle::new(
                (x, 100.0 * p.win_rate),
                6,
                colour.filled(),
            )))
            .map_err(e)?;
        if let Some(b) = &p.best {
            let x = i as f64 + 0.08;
            chart
                .draw_series(std::iter::once(PathElement::new(
                    [(x, 100.0 * b.win_ci[0]), (x, 100.0 * b.win_ci[1])],
                    dot.mix(0.5).stroke_width(1),
                )))
                .map_err(e)?;
            chart
                .draw_series(std::iter::once(Circle::new(
                    (x, 100.0 * b.win_rate),
                    6,
                    dot.stroke_width(2),
                )))
                .map_err(e)?;
        }
    }
    chart
        .draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())
        .map_err(e)?
        .label("final checkpoint, 95% Wilson interval (black: in the one-lock trap)")
        .legend(move |(x, y)| Circle::new((x + 9, y), 5, dot.filled()));
    if r.per_seed.iter().any(|p| p.best.is_some()) {
        chart
            .draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())
            .map_err(e)?
            .label("best.usgc")
            .legend(move |(x, y)| Circle::new((x + 9, y), 5, dot.stroke_width(2)));
    }
    Ok(())
}

/// What `usg study compare A B --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    pub a: PathBuf,
    pub b: PathBuf,
    pub a_seeds: usize,
    pub b_seeds: usize,
    pub a_iqm: f64,
    pub b_iqm: f64,
    /// IQM(A) − IQM(B), and its 95% bootstrap interval (each study resampled on its own).
    pub iqm_diff: f64,
    pub iqm_diff_ci: [f64; 2],
    pub worst_diff: f64,
    pub median_diff: f64,
    /// The chance that a seed of A wins more than a seed of B.
    pub probability_of_improvement: f64,
    pub a_traps: usize,
    pub b_traps: usize,
}

fn load(dir: &Path) -> Result<StudyResult> {
    let f = dir.join("study.json");
    let text = std::fs::read_to_string(&f).with_context(|| {
        format!(
            "reading {} (run `usg study` on that folder first)",
            f.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("reading {}", f.display()))
}

/// `usg study compare A B`.
fn compare(a: &Path, b: &Path, json: bool) -> Result<()> {
    let (ra, rb) = (load(a)?, load(b)?);
    // The test conditions: the scenario but its reward, which a lever may change.
    let tested = |s: &str| -> Result<(String, String)> {
        let mut sc = Scenario::resolve(s)?;
        let name = sc.name.clone();
        sc.reward = Default::default();
        Ok((name, toml::to_string(&sc)?))
    };
    let ((sa, ta), (sb, tb)) = (tested(&ra.scenario)?, tested(&rb.scenario)?);
    if ta != tb || ra.eval_seed != rb.eval_seed || ra.eval_episodes != rb.eval_episodes {
        bail!(
            "the studies were tested differently ({}: {sa}, {} episodes from seed {}; {}: {sb}, {} episodes from seed {}): compare studies of one scenario (rewards aside) on the same test seeds",
            a.display(),
            ra.eval_episodes,
            ra.eval_seed,
            b.display(),
            rb.eval_episodes,
            rb.eval_seed
        );
    }
    let wa: Vec<f64> = ra.per_seed.iter().map(|p| p.win_rate).collect();
    let wb: Vec<f64> = rb.per_seed.iter().map(|p| p.win_rate).collect();
    let c = Comparison {
        a: a.to_path_buf(),
        b: b.to_path_buf(),
        a_seeds: wa.len(),
        b_seeds: wb.len(),
        a_iqm: ra.iqm,
        b_iqm: rb.iqm,
        iqm_diff: ra.iqm - rb.iqm,
        iqm_diff_ci: aggregate::bootstrap_diff_ci(&[&wa], &[&wb], aggregate::iqm, BOOTSTRAP_REPS),
        worst_diff: ra.worst - rb.worst,
        median_diff: ra.median - rb.median,
        probability_of_improvement: aggregate::probability_of_improvement(&wa, &wb),
        a_traps: ra.traps,
        b_traps: rb.traps,
    };
    if json {
        println!("{}", serde_json::to_string(&c)?);
        return Ok(());
    }
    println!(
        "{sa}, {} test episodes from seed {} per run, against the scripted evader\n",
        ra.eval_episodes, ra.eval_seed
    );
    println!(
        "| study | seeds | worst | median | IQM [95% CI] | traps |\n|---|---|---|---|---|---|"
    );
    for (d, r) in [(a, &ra), (b, &rb)] {
        println!(
            "| {} | {} | {} | {} | {} {} | {} |",
            d.display(),
            r.per_seed.len(),
            pct(r.worst),
            pct(r.median),
            pct(r.iqm),
            pct_ci(r.iqm_ci),
            r.traps
        );
    }
    println!(
        "\nIQM A − B: {:+.1} points [{:+.1}, {:+.1}] (95% bootstrap); worst {:+.1}, median {:+.1}; P(a seed of A beats a seed of B) = {:.2}",
        100.0 * c.iqm_diff,
        100.0 * c.iqm_diff_ci[0],
        100.0 * c.iqm_diff_ci[1],
        100.0 * c.worst_diff,
        100.0 * c.median_diff,
        c.probability_of_improvement
    );
    Ok(())
}

/// A study folder's `study.json`, or a study JSON file.
fn load_any(p: &Path) -> Result<StudyResult> {
    if p.is_dir() {
        return load(p);
    }
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("reading {} as a study (`usg study --json`)", p.display()))
}

/// A `usg train` command line as its options, each with the values that follow it
/// (`--x=y` counts as `--x y`).
fn options(train: &[String]) -> Vec<Vec<String>> {
    let mut out: Vec<Vec<String>> = Vec::new();
    for a in train {
        match a.strip_prefix("--") {
            Some(_) => out.push(a.splitn(2, '=').map(String::from).collect()),
            None => match out.last_mut() {
                Some(o) => o.push(a.clone()),
                None => out.push(vec![a.clone()]),
            },
        }
    }
    out
}

/// Seeds as runs of consecutive numbers: `10–14, 20`.
fn seed_runs(seeds: &[u64]) -> String {
    let mut s: Vec<u64> = seeds.to_vec();
    s.sort_unstable();
    s.dedup();
    let mut parts = Vec::new();
    let mut i = 0;
    while i < s.len() {
        let mut j = i;
        while j + 1 < s.len() && s[j + 1] == s[j] + 1 {
            j += 1;
        }
        parts.push(if j == i {
            s[i].to_string()
        } else {
            format!("{}–{}", s[i], s[j])
        });
        i = j + 1;
    }
    parts.join(", ")
}

/// Named studies as one markdown table: a line with the `usg train` arguments all of them
/// share, then a row per study with the rest of its recipe, its seeds and test episodes, the
/// final checkpoints' and `best.usgc`'s worst / median / IQM, its traps and the scripted
/// searcher on the same test seeds.
pub fn studies_table(studies: &[(String, StudyResult)]) -> String {
    let opts: Vec<Vec<Vec<String>>> = studies.iter().map(|(_, r)| options(&r.train)).collect();
    let shared: Vec<Vec<String>> = opts
        .first()
        .map(|first| {
            first
                .iter()
                .filter(|o| opts.iter().all(|os| os.contains(o)))
                .cloned()
                .collect()
        })
        .unwrap_or_default();
    let line = |os: &[Vec<String>]| os.iter().map(|o| o.join(" ")).collect::<Vec<_>>().join(" ");
    // One seed has no spread: its rate alone.
    let spread = |n: usize, worst: f64, median: f64, iqm: f64, ci: [f64; 2]| {
        if n == 1 {
            return pct(worst);
        }
        format!(
            "{} / {} / {} {}",
            pct(worst),
            pct(median),
            pct(iqm),
            pct_ci(ci)
        )
    };
    let mut s = format!(
        "Every study: `usg train {}` and the recipe below; worst / median / IQM [95% bootstrap CI] of the seeds' win rates against the scripted evader (a study of one seed: its rate)\n\n",
        line(&shared)
    );
    s += "| study | recipe | training seeds | test episodes | final | best.usgc | traps | scripted searcher |\n|---|---|---|---|---|---|---|---|\n";
    for ((name, r), os) in studies.iter().zip(&opts) {
        let own: Vec<Vec<String>> = os.iter().filter(|o| !shared.contains(o)).cloned().collect();
        let seeds: Vec<u64> = r.per_seed.iter().map(|p| p.seed).collect();
        let n = seeds.len();
        s += &format!(
            "| {name} | {} | {} | {} from {} | {} | {} | {} of {} | {} |\n",
            if own.is_empty() {
                "–".to_string()
            } else {
                format!("`{}`", line(&own))
            },
            seed_runs(&seeds),
            r.eval_episodes,
            r.eval_seed,
            spread(n, r.worst, r.median, r.iqm, r.iqm_ci),
            r.best.as_ref().map_or("–".into(), |b| spread(
                n, b.worst, b.median, b.iqm, b.iqm_ci
            )),
            r.traps,
            n,
            pct(r.scripted.win_rate)
        );
    }
    s
}

/// `usg study table PATH…`: each study named by its folder or its file's stem.
fn table_of(paths: &[PathBuf]) -> Result<String> {
    let mut studies = Vec::new();
    for p in paths {
        let name = if p.is_dir() {
            p.file_name()
        } else {
            p.file_stem()
        }
        .map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into());
        studies.push((name, load_any(p)?));
    }
    Ok(studies_table(&studies))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_read_as_runs_and_options_keep_their_values() {
        assert_eq!(
            seed_runs(&[14, 10, 11, 12, 13, 20, 22, 21, 3]),
            "3, 10–14, 20–22"
        );
        assert_eq!(seed_runs(&[7]), "7");
        let o = options(&["--episodes", "400", "--select-by=exam", "--free"].map(String::from));
        assert_eq!(
            o,
            [
                vec!["--episodes", "400"],
                vec!["--select-by", "exam"],
                vec!["--free"]
            ]
        );
    }
}
