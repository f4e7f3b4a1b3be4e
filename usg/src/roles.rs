//! `usg learner`, `usg actor` and `usg train`: the roles as processes, or all in one.

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use usg_actor::interaction::{AskRule, InteractionOptions};
use usg_actor::{ActorOptions, ActorSummary};
use usg_bus_schema::secure;
use usg_bus_schema::session::{BusOptions, Shutdown};
use usg_commander::{CommanderOptions, OracleConfig};
use usg_learner::checkpoint::CheckpointPolicy;
use usg_learner::service::{InitUgvs, LearnerOptions, LearnerSummary};
use usg_learner::{LearnerConfig, UavAlgo};
use usg_sim::Scenario;
use usg_sim::eval::{Loaded, PolicySpec};
use zenoh::Wait;

/// Zenoh options every role takes.
#[derive(clap::Args, Clone, Debug)]
pub struct BusArgs {
    /// Run name: the key namespace `usg/<run>/…`, so that runs on one bus stay apart.
    #[arg(long, default_value = "default")]
    pub run: String,
    /// Zenoh mode: `peer` (default) or `client` (toward a zenohd router).
    #[arg(long, default_value = "peer")]
    pub mode: String,
    /// Endpoint to connect to (repeatable), e.g. `tcp/127.0.0.1:7447`.
    #[arg(long)]
    pub connect: Vec<String>,
    /// Endpoint to listen on (repeatable), e.g. `tcp/0.0.0.0:7447`.
    #[arg(long)]
    pub listen: Vec<String>,
    /// A Zenoh configuration file (JSON5) to start from: TLS, access control, anything else
    /// of Zenoh's; `--mode`, `--connect` and `--listen` apply over it, and the role's default
    /// endpoint (`tcp/127.0.0.1:7447`) gives way to the file's.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// A closed bus: TLS with mutual authentication and access control, with the
    /// certificates `usg certs DIR` made (this process's identity is its role: `learner`,
    /// `commander`, `actor-<id>`, `monitor`, `router`). Every endpoint is then `tls/…`, the
    /// default one `tls/127.0.0.1:7447`.
    #[arg(long, value_name = "DIR")]
    pub secure: Option<PathBuf>,
    /// In client mode, how long to wait at the start for the router, seconds: a cluster's
    /// roles may then start in any order. 0 fails at once when no router answers.
    #[arg(long, value_name = "SECS", default_value_t = 60.0)]
    pub connect_timeout: f64,
}

impl BusArgs {
    /// The options of the process whose identity is `name`, with a role's default
    /// endpoints where none were given: the learner (and a router) listens on
    /// `tcp/127.0.0.1:7447` (`tls/…` on a closed bus), the others connect there.
    pub(crate) fn options(&self, name: &str) -> BusOptions {
        let mut o = BusOptions {
            mode: Some(self.mode.clone()),
            connect: self.connect.clone(),
            listen: self.listen.clone(),
            multicast_scouting: false,
            config_file: self.zenoh_config.clone(),
            // A router serves the bus, not one run: the roles check the run they are in.
            secure: self.secure.as_ref().map(|d| match name {
                secure::ROUTER => secure::Secure::new(d, name),
                _ => secure::Secure::new(d, name).in_run(&self.run),
            }),
            connect_timeout_ms: Some((self.connect_timeout.max(0.0) * 1000.0).round() as u64),
        };
        if o.connect.is_empty() && o.listen.is_empty() && o.config_file.is_none() {
            let ep = format!("{}/127.0.0.1:7447", o.scheme());
            if name == secure::LEARNER || name == secure::ROUTER {
                o.listen.push(ep);
            } else {
                o.connect.push(ep);
            }
        }
        o
    }
}

/// Sets `shutdown` on Ctrl-C (SIGINT) or SIGTERM.
pub fn shutdown_on_signal(shutdown: Shutdown) {
    std::thread::spawn(move || {
        let rt = match tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        {
            Ok(rt) => rt,
            Err(e) => {
                tracing::warn!("no signal handling: {e}");
                return;
            }
        };
        rt.block_on(async {
            #[cfg(unix)]
            {
                let mut term =
                    match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                    {
                        Ok(t) => t,
                        Err(_) => {
                            let _ = tokio::signal::ctrl_c().await;
                            return;
                        }
                    };
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            #[cfg(not(unix))]
            let _ = tokio::signal::ctrl_c().await;
        });
        tracing::info!("stopping: finishing the current step and writing a checkpoint");
        shutdown.trigger();
    });
}

/// What `usg learner` and `usg train` share.
#[derive(clap::Args, Clone, Debug)]
pub struct TrainArgs {
    /// UAV algorithm: `maddpg`, `pdrm-maddpg`, `pdrm-maddpg-ci` (with CI), `acs-acl` (CI and
    /// ALE), or the ablations `fre-ci` and `fre-ale` (docs/acs-acl.md).
    #[arg(long, default_value = "pdrm-maddpg")]
    pub algo: UavAlgo,
    /// Built-in scenario `1` or `2` (or the presets `1-paper-time`, `2-paper-time`), or a TOML file.
    #[arg(long, default_value = "1")]
    pub scenario: String,
    /// Training seed (network initialisation, replay sampling, actors' episodes).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder: checkpoint.usgc, tb/ (TensorBoard). An existing checkpoint there is
    /// resumed.
    #[arg(long)]
    pub out: PathBuf,
    /// Learner settings (TOML; every field optional, see docs/training.md).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Start a fresh run from another run's trained networks (its folder or checkpoint):
    /// both teams' actors, critics and optimiser moments, μ_CI, its opponent pools and
    /// (`init_replay`, on by default) its replay pools; not its counters. How
    /// `pdrm-maddpg-ci` starts from a trained `pdrm-maddpg`, as the paper's Algorithm 1
    /// does; `acs-acl`, `fre-ale` and `fre-ci` start from a `pdrm-maddpg(-ci)` run with its
    /// critics widened by the channel (zero weights) and fresh UAV actors, as Algorithm 2
    /// follows Algorithm 1. Ignored when OUT already holds a checkpoint (that resumes).
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// With --init-from: where the UGVs start instead of that run's UGVs: `fresh` (new
    /// networks of this run's seed) or another run's folder or checkpoint (its UGVs). The
    /// UGVs' opponent pool starts empty. With `freeze_uavs` in the config this trains a
    /// best response to the --init-from run's UAVs (what `usg exploit` does).
    #[arg(long, requires = "init_from")]
    pub init_ugvs: Option<String>,
    /// Lockstep with N actors (ids 0 … N−1, every one taking part): batches taken in a fixed
    /// order and each actor acting with weights fixed by the schedule, so that the run is
    /// the same whatever the machine's load, bit for bit. `usg train` runs so by default (N from
    /// --actors; `--free` turns it off); `usg learner --lockstep N` needs its actors started
    /// with `usg actor --lockstep N`. `--episodes` then counts steps (episodes × episode
    /// steps). Costs a little speed: an actor waits for the weights of its round 4 rounds
    /// back.
    #[arg(long, num_args = 0..=1, default_missing_value = "0", value_name = "N")]
    pub lockstep: Option<u32>,
}

impl TrainArgs {
    /// The lockstep schedule the flag gives; `actors` is the run's actor count where this
    /// process knows it (`usg train`).
    fn schedule(&self, actors: Option<u32>) -> Result<Option<usg_bus_schema::Lockstep>> {
        let n = match (self.lockstep, actors) {
            (None, _) => return Ok(None),
            (Some(0), Some(a)) => a,
            (Some(0), None) => bail!("--lockstep needs the run's number of actors: --lockstep N"),
            (Some(n), Some(a)) if n != a => {
                bail!("--lockstep {n} with --actors {a}: lockstep takes every actor of the run")
            }
            (Some(n), _) => n,
        };
        Ok(Some(usg_bus_schema::Lockstep::new(n)))
    }

    pub fn learner_options(
        &self,
        run: &str,
        episodes: Option<u64>,
        actors: Option<u32>,
    ) -> Result<LearnerOptions> {
        let scenario = Scenario::resolve(&self.scenario)?;
        let config = match &self.config {
            Some(p) => LearnerConfig::from_file(p).map_err(anyhow::Error::msg)?,
            None => LearnerConfig::default(),
        };
        Ok(LearnerOptions {
            run: run.into(),
            algo: self.algo,
            scenario,
            seed: self.seed,
            out: self.out.clone(),
            episodes,
            config,
            init_from: self.init_from.clone(),
            init_ugvs: self.init_ugvs.as_deref().map(|u| match u {
                "fresh" => InitUgvs::Fresh,
                p => InitUgvs::From(usg_learner::checkpoint::resolve(Path::new(p))),
            }),
            lockstep: self.schedule(actors)?,
        })
    }
}

fn print_learner_summary(s: &LearnerSummary) -> Result<()> {
    let c = &s.counters;
    eprintln!(
        "learner: {} UAV / {} UGV updates, weights v{}, {} episodes, {} steps in; dropped {} batches ({} steps), rejected {}, lost {}; checkpoint {}",
        c.uav_updates,
        c.ugv_updates,
        c.version,
        c.episodes,
        c.uav_steps,
        c.dropped_batches,
        c.dropped_steps,
        c.rejected,
        c.lost_batches,
        s.checkpoint.display()
    );
    if !s.diagnostics.is_empty() {
        let line: Vec<String> = s
            .diagnostics
            .iter()
            .map(|(k, v)| format!("{k} {v:.4}"))
            .collect();
        eprintln!("diagnostics (last values): {}", line.join(", "));
    }
    for (best, label, of_what, file) in [
        (
            s.best,
            "best validation",
            "against the scripted evader",
            usg_learner::service::BEST_FILE,
        ),
        (
            s.best_both,
            "best against both",
            "(the lower of the two validation win rates)",
            usg_learner::service::BEST_BOTH_FILE,
        ),
    ] {
        if let Some((w, u)) = best {
            eprintln!(
                "{label}: {:.1}% {of_what} at {u} UAV updates ({})",
                100.0 * w,
                s.checkpoint.with_file_name(file).display()
            );
        }
    }
    println!("{}", serde_json::to_string(&c)?);
    Ok(())
}

/// `usg learner`.
pub fn learner(t: TrainArgs, bus: BusArgs, episodes: Option<u64>) -> Result<()> {
    let opts = t.learner_options(&bus.run, episodes, None)?;
    let session = bus
        .options(secure::LEARNER)
        .open()
        .map_err(anyhow::Error::msg)?;
    let shutdown = Shutdown::new();
    shutdown_on_signal(shutdown.clone());
    eprintln!(
        "learner: {} on `{}`, run `{}`, out {}",
        opts.algo,
        opts.scenario.name,
        opts.run,
        opts.out.display()
    );
    let s = usg_learner::service::run(&session, opts, shutdown, None)?;
    print_learner_summary(&s)?;
    session.close().wait_or_warn();
    Ok(())
}

/// Options of `usg actor` beyond the bus.
#[derive(clap::Args, Clone, Debug)]
pub struct ActorArgs {
    /// Simulator copies this actor steps together.
    #[arg(long, default_value_t = 4)]
    pub envs: usize,
    /// Exploration noise: initial standard deviation (action units).
    #[arg(long, default_value_t = 0.3)]
    pub noise: f64,
    /// Exploration noise: factor per episode of the whole run (the learner's episode count,
    /// over all actors).
    #[arg(long, default_value_t = 0.9987)]
    pub noise_decay: f64,
    /// The UAVs' exploration noise as a fraction of the UGVs' (0: the UAVs play without
    /// noise, as the fixed UAVs of `usg exploit`).
    #[arg(long, default_value_t = 1.0)]
    pub uav_noise_scale: f64,
    /// Opponent mix: probability that a simulator copy plays the scripted evader in an
    /// episode rather than the learning UGVs.
    #[arg(long, default_value_t = 0.0)]
    pub scripted_ugvs: f64,
    /// Opponent mix: probability that a copy plays a frozen past UGV snapshot from the
    /// learner's pool (the current UGVs while the pool is empty). The current UGVs get
    /// what `--scripted-ugvs` and this leave.
    #[arg(long, default_value_t = 0.0)]
    pub past_ugvs: f64,
    /// Opponent mix, the other way round: probability that a copy's UAVs are a frozen past
    /// UAV snapshot (the learner's `uav_pool_every`) playing the current UGVs; only the
    /// UGVs' transitions of such an episode are trained on.
    #[arg(long, default_value_t = 0.0)]
    pub past_uavs: f64,
    /// Commander in the loop: each simulator copy sends a situation report every this many
    /// simulated seconds (after its last request closed) and folds the answers in. Default:
    /// never.
    #[arg(long)]
    pub ask_every: Option<f64>,
    /// Ask as the learner's interaction strategy μ_CI says (decisions every --ask-every
    /// seconds, default 1), rather than on a fixed schedule: the `pdrm-maddpg-ci` actors.
    #[arg(long)]
    pub ask_learned: bool,
    /// Send each report's ground truth too, for an oracle commander (`usg commander`, or
    /// `usg train --commander oracle`, which sets it).
    #[arg(long)]
    pub oracle_truth: bool,
    /// Never ask a commander. Without this or an asking rule (--ask-every,
    /// --ask-learned), an actor joining a run whose learner trains with CI
    /// (`pdrm-maddpg-ci`, `acs-acl`, `fre-ale`) asks as its μ_CI says and sends the ground
    /// truth; any other run's actor never asks.
    #[arg(long, conflicts_with_all = ["ask_every", "ask_learned"])]
    pub no_ask: bool,
    /// Simulated seconds after which an unanswered request is given up (counted).
    #[arg(long, default_value_t = 10.0)]
    pub answer_timeout: f64,
    /// Run at this many simulated seconds per wall-clock second (1: real time), so that a
    /// person at the console can answer; default: as fast as possible.
    #[arg(long)]
    pub pace: Option<f64>,
}

impl ActorArgs {
    /// The opponent mix the flags give.
    fn mix(&self) -> usg_actor::opponents::OpponentMix {
        usg_actor::opponents::OpponentMix {
            scripted: self.scripted_ugvs,
            past: self.past_ugvs,
            past_uavs: self.past_uavs,
        }
    }

    /// The commander link the flags give.
    fn interaction(&self) -> InteractionOptions {
        InteractionOptions {
            ask: match (self.ask_learned, self.ask_every) {
                (true, every) => AskRule::Learned {
                    every_s: every.unwrap_or(1.0),
                },
                (false, Some(seconds)) => AskRule::Every { seconds },
                (false, None) => AskRule::Never,
            },
            oracle_truth: self.oracle_truth,
            answer_timeout_s: self.answer_timeout,
        }
    }

    /// Refuses an opponent mix that is not a distribution or a bad commander link, naming
    /// the flag.
    fn check(&self) -> Result<()> {
        self.mix()
            .validate()
            .map_err(|e| anyhow::anyhow!("--scripted-ugvs / --past-ugvs / --past-uavs: {e}"))?;
        self.interaction()
            .validate()
            .map_err(|e| anyhow::anyhow!("--ask-every / --answer-timeout: {e}"))
    }

    /// The options of actor `id` of `run`, with these settings.
    fn options(&self, run: &str, id: u32, sc: Scenario, seed: u64) -> ActorOptions {
        let mut o = ActorOptions::new(run, id, sc, seed);
        o.envs = self.envs;
        o.noise.std = self.noise;
        o.noise.decay = self.noise_decay;
        o.noise.uav_scale = self.uav_noise_scale;
        o.opponents = self.mix();
        o.interaction = self.interaction();
        o.interaction_from_run = !self.no_ask && !self.ask_learned && self.ask_every.is_none();
        o.pace = self.pace;
        o
    }
}

/// `usg actor`: one rollout actor as its own process.
#[derive(clap::Args)]
pub struct ActorCommand {
    /// This actor's id (distinct per actor of a run), or `auto`: from the name of the
    /// container it runs in (replica K of a docker compose service is id K − 1).
    #[arg(long)]
    pub id: crate::replica::ActorId,
    /// Built-in scenario `1` or `2` (or the presets `1-paper-time`, `2-paper-time`), or a TOML file (the learner's).
    #[arg(long, default_value = "1")]
    pub scenario: String,
    /// Seed of this actor's episodes (with --id).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stop after this many episodes (default: until the learner stops).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Lockstep with the learner's `--lockstep N` (the run's N actors): act each round
    /// with the weights the schedule names.
    #[arg(long, value_name = "N")]
    pub lockstep: Option<u32>,
    #[command(flatten)]
    pub a: ActorArgs,
    #[command(flatten)]
    pub bus: BusArgs,
}

/// `usg actor`.
pub fn actor(cmd: ActorCommand) -> Result<()> {
    let ActorCommand {
        id,
        scenario,
        seed,
        episodes,
        lockstep,
        a,
        bus,
    } = cmd;
    let id = id.resolve()?;
    let sc = Scenario::resolve(&scenario)?;
    let shutdown = Shutdown::new();
    shutdown_on_signal(shutdown.clone());
    a.check()?;
    let mut o = a.options(&bus.run, id, sc, seed);
    o.max_episodes = episodes;
    o.lockstep = lockstep.map(usg_bus_schema::Lockstep::new);
    // An actor that was suspended (SIGSTOP), or whose session lost its router (a cut link),
    // rejoins on a fresh session: the old one may be half closed by peers whose lease on it
    // expired.
    // The summary printed at the end covers every session; a free-running actor's episode
    // seeds go on from where the last session left them, not from the first again.
    let mut done = usg_actor::ActorSummary {
        id,
        ..Default::default()
    };
    loop {
        let session = bus
            .options(&secure::actor_name(id))
            .open()
            .map_err(anyhow::Error::msg)?;
        let r = usg_actor::run(&session, o.clone(), shutdown.clone());
        session.close().wait_or_warn();
        match r {
            Ok(s) => {
                done.then(&s);
                println!("{}", serde_json::to_string(&done)?);
                return Ok(());
            }
            Err(e) if done.rejoins < 1000 && usg_actor::asks_for_a_fresh_session(&e) => {
                if let Some(usg_actor::Interrupted(s)) = e.downcast_ref::<usg_actor::Interrupted>()
                {
                    done.then(s);
                    if o.lockstep.is_none() {
                        o.resumed_episodes += s.episodes;
                    }
                }
                done.rejoins += 1;
                tracing::warn!(
                    "actor {id}: {e:#}; rejoining on a fresh session ({})",
                    done.rejoins
                );
            }
            Err(e) => return Err(e),
        }
    }
}

/// Options of `usg commander` (and of the one `usg train --commander oracle` runs).
#[derive(clap::Args, Clone, Debug)]
pub struct CommanderArgs {
    /// Probability that the oracle answers a request at all.
    #[arg(long, default_value_t = 1.0)]
    pub availability: f64,
    /// Simulated seconds from a report to its answer applying.
    #[arg(long, default_value_t = 2.0)]
    pub delay: f64,
    /// Standard deviation of the oracle's position error per axis, metres.
    #[arg(long, default_value_t = 5.0)]
    pub pos_noise: f64,
    /// Standard deviation of its velocity error per axis, m/s.
    #[arg(long, default_value_t = 1.0)]
    pub vel_noise: f64,
    /// Probability, per UGV and answer, that the oracle has nothing on it.
    #[arg(long, default_value_t = 0.1)]
    pub miss: f64,
    /// How long a combat intention holds, simulated seconds.
    #[arg(long, default_value_t = 20.0)]
    pub hold: f64,
    /// Seed of the oracle's draws.
    #[arg(long, default_value_t = 0)]
    pub oracle_seed: u64,
    /// Append every exchange to this JSON-lines file (the interaction history D_CI).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Console mode: serve the commander's web page on this address (e.g.
    /// `127.0.0.1:8090`), where a person follows one simulator copy and answers its
    /// requests.
    #[arg(long)]
    pub console: Option<String>,
    /// Console mode: seconds (wall clock) a request waits for the person.
    #[arg(long, default_value_t = 30.0)]
    pub console_timeout: f64,
    /// Console mode: the token every request to the page must carry (16 to 128 characters
    /// of A-Z a-z 0-9 - _); default: a fresh random one, logged with the page's address.
    #[arg(long)]
    pub console_token: Option<String>,
    /// Console mode: let overdue requests, and other copies', expire rather than go to
    /// the oracle.
    #[arg(long)]
    pub no_fallback: bool,
}

impl CommanderArgs {
    /// The oracle these flags describe, checked.
    pub fn oracle(&self) -> Result<OracleConfig> {
        let oracle = OracleConfig {
            availability: self.availability,
            delay_s: self.delay,
            pos_noise: self.pos_noise,
            vel_noise: self.vel_noise,
            miss: self.miss,
            hold_s: self.hold,
            seed: self.oracle_seed,
        };
        oracle.validate().map_err(anyhow::Error::msg)?;
        Ok(oracle)
    }

    fn options(&self, run: &str) -> Result<CommanderOptions> {
        let console = match &self.console {
            Some(addr) => {
                let t = self.console_timeout;
                if !(t.is_finite() && t > 0.0 && t <= 86_400.0) {
                    bail!("--console-timeout is {t}: it must be in (0, 86400] s");
                }
                let access = match &self.console_token {
                    Some(t) => usg_commander::console::Access::with_token(t),
                    None => usg_commander::console::Access::random(),
                }
                .map_err(anyhow::Error::msg)?;
                Some(usg_commander::ConsoleOptions {
                    addr: addr.clone(),
                    timeout: std::time::Duration::from_secs_f64(t),
                    fallback: !self.no_fallback,
                    access,
                })
            }
            None => None,
        };
        Ok(CommanderOptions {
            run: run.into(),
            oracle: self.oracle()?,
            log: self.log.clone(),
            console,
        })
    }
}

/// `usg commander`.
pub fn commander(c: CommanderArgs, bus: BusArgs) -> Result<()> {
    let opts = c.options(&bus.run)?;
    let session = bus
        .options(secure::COMMANDER)
        .open()
        .map_err(anyhow::Error::msg)?;
    let shutdown = Shutdown::new();
    shutdown_on_signal(shutdown.clone());
    eprintln!(
        "commander: oracle on run `{}`{}",
        opts.run,
        opts.log
            .as_ref()
            .map(|p| format!(", log {}", p.display()))
            .unwrap_or_default()
    );
    let s = usg_commander::service::run(&session, opts, shutdown)?;
    println!("{}", serde_json::to_string(&s)?);
    session.close().wait_or_warn();
    Ok(())
}

/// `usg router`: a Zenoh router session (identity `router` on a closed bus) until Ctrl-C.
pub fn router(mut bus: BusArgs) -> Result<()> {
    if bus.mode != "peer" && bus.mode != "router" {
        bail!("usg router runs in mode `router`, not `{}`", bus.mode);
    }
    bus.mode = "router".into();
    let o = bus.options(secure::ROUTER);
    let session = o.open().map_err(anyhow::Error::msg)?;
    let shutdown = Shutdown::new();
    shutdown_on_signal(shutdown.clone());
    eprintln!(
        "router: {} on {}{}",
        session.zid(),
        o.listen.join(", "),
        if o.secure.is_some() {
            " (closed bus)"
        } else {
            ""
        }
    );
    while !shutdown.is_set() {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    session.close().wait_or_warn();
    Ok(())
}

/// `usg monitor`: a session toward the learner's endpoint (or a router, `--mode client`),
/// watching run `--run` until Ctrl-C or `duration` seconds.
pub fn monitor(bus: BusArgs, interval: f64, duration: Option<f64>, json: bool) -> Result<()> {
    if !(interval.is_finite() && interval > 0.0) {
        bail!("--interval is {interval}: it must be a number of seconds > 0");
    }
    if let Some(d) = duration
        && !(d.is_finite() && d >= 0.0)
    {
        bail!("--duration is {d}: it must be a number of seconds ≥ 0");
    }
    let keys = usg_bus_schema::Keys::new(&bus.run).map_err(anyhow::Error::msg)?;
    let session = bus
        .options(secure::MONITOR)
        .open()
        .map_err(anyhow::Error::msg)?;
    let shutdown = Shutdown::new();
    shutdown_on_signal(shutdown.clone());
    let opts = crate::monitor::MonitorOptions {
        interval: std::time::Duration::from_secs_f64(interval),
        duration: duration.map(std::time::Duration::from_secs_f64),
        json,
    };
    let r = crate::monitor::run(&session, &keys, &opts, shutdown);
    session.close().wait_or_warn();
    r
}

/// A role whose liveliness `usg alive` asks about.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum AliveRole {
    Learner,
    Actor,
    Commander,
    /// A router answers at `--connect` (a client session opens only through one).
    Router,
}

impl AliveRole {
    fn role(self) -> Option<usg_bus_schema::Role> {
        match self {
            AliveRole::Learner => Some(usg_bus_schema::Role::Learner),
            AliveRole::Actor => Some(usg_bus_schema::Role::Actor),
            AliveRole::Commander => Some(usg_bus_schema::Role::Commander),
            AliveRole::Router => None,
        }
    }

    /// The identity of process `id` of this role on a closed bus.
    fn identity(self, id: Option<u32>) -> Result<String> {
        Ok(match self {
            AliveRole::Learner => secure::LEARNER.into(),
            AliveRole::Commander => secure::COMMANDER.into(),
            AliveRole::Router => secure::ROUTER.into(),
            AliveRole::Actor => secure::actor_name(id.context(
                "--as self for an actor needs its --id (a number, or auto in a container)",
            )?),
        })
    }
}

/// Who `usg alive` asks as on a closed bus (`--as`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AskAs {
    /// The monitor's identity (the default: an operator's tool).
    Monitor,
    /// The identity of the process asked about: a container's healthcheck, which holds
    /// only its own role's keys.
    Own,
    /// Any identity of the bus (`learner`, `actor-3`, …).
    Name(String),
}

impl std::str::FromStr for AskAs {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "monitor" => AskAs::Monitor,
            "self" => AskAs::Own,
            "" => return Err("--as needs `monitor`, `self` or an identity's name".into()),
            name => AskAs::Name(name.into()),
        })
    }
}

/// `usg alive`: which processes of `role` hold their liveliness token in the run, asked of
/// the bus (as `who` on a closed bus). Succeeds once `id` (or at least `min` of them)
/// answers, trying again until `wait` seconds have passed; fails naming what it found
/// otherwise. Prints `{"role", "alive": [ids]}`. What a container healthcheck runs. The
/// router holds no token: it is alive when a client session opens through it.
pub fn alive(
    bus: BusArgs,
    role: AliveRole,
    id: Option<u32>,
    min: u32,
    wait: f64,
    who: AskAs,
) -> Result<()> {
    if !(wait.is_finite() && wait >= 0.0) {
        bail!("--wait is {wait}: it must be a number of seconds ≥ 0");
    }
    let keys = usg_bus_schema::Keys::new(&bus.run).map_err(anyhow::Error::msg)?;
    let name = match who {
        AskAs::Monitor => secure::MONITOR.to_string(),
        AskAs::Own => role.identity(id)?,
        AskAs::Name(n) => n,
    };
    if role == AliveRole::Router && bus.mode != "client" {
        bail!("--role router: ask with --mode client (a session opens only through a router)");
    }
    let session = bus.options(&name).open().map_err(anyhow::Error::msg)?;
    let Some(r) = role.role() else {
        // The session opened in client mode: a router answered.
        session.close().wait_or_warn();
        println!("{}", serde_json::json!({ "role": "router", "alive": [0] }));
        return Ok(());
    };
    let t0 = std::time::Instant::now();
    let found = loop {
        let replies = session
            .liveliness()
            .get(keys.role_alive(r))
            .timeout(std::time::Duration::from_secs(2))
            .wait()
            .map_err(|e| anyhow::anyhow!("asking the bus who is alive: {e}"))?;
        let mut ids: Vec<u32> = Vec::new();
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result()
                && let Some(k) = keys.alive_id(r, sample.key_expr().as_str())
            {
                ids.push(k);
            }
        }
        ids.sort_unstable();
        ids.dedup();
        let ok = match id {
            Some(k) => ids.contains(&k),
            None => ids.len() >= min.max(1) as usize,
        };
        if ok || t0.elapsed().as_secs_f64() >= wait {
            break (ok, ids);
        }
        std::thread::sleep(std::time::Duration::from_millis(250));
    };
    session.close().wait_or_warn();
    let (ok, ids) = found;
    println!(
        "{}",
        serde_json::json!({ "role": r.as_str(), "alive": ids })
    );
    if !ok {
        let want = match id {
            Some(k) => format!("{} {k}", r.as_str()),
            None => format!("{} {}(s)", min.max(1), r.as_str()),
        };
        bail!(
            "run `{}`: {want} not alive (alive: {ids:?}) after {:.1} s",
            bus.run,
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// Which commander `usg train` runs in its process.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum CommanderMode {
    /// The scripted commander, from the copies' noisy, delayed ground truth.
    Oracle,
}

/// `usg train`: the learner and K actors in this process, Zenoh peers on loopback, and a
/// commander where one is asked for.
#[allow(clippy::too_many_arguments)]
/// `usg train` without a population: the learner and K actors in one process.
#[derive(clap::Args)]
pub struct TrainCommand {
    #[command(flatten)]
    pub t: TrainArgs,
    /// Episodes to train (counted over all actors).
    #[arg(long)]
    pub episodes: u64,
    /// Rollout actors.
    #[arg(long, default_value_t = 2)]
    pub actors: u32,
    #[command(flatten)]
    pub a: ActorArgs,
    /// Run name (key namespace).
    #[arg(long, default_value = "train")]
    pub run: String,
    /// A commander in this process: `oracle` (answers from the copies' ground truth,
    /// with the `usg commander` flags below; its log goes to OUT/interactions.jsonl
    /// unless --log says otherwise). Default: none, or `oracle` for `pdrm-maddpg-ci`
    /// (whose actors then ask as μ_CI says).
    #[arg(long)]
    pub commander: Option<CommanderMode>,
    #[command(flatten)]
    pub c: CommanderArgs,
    /// The learner's endpoint, for `usg monitor` to connect to (default: a free
    /// loopback port, logged at the start).
    #[arg(long)]
    pub listen: Option<String>,
    /// Not in lockstep: batches taken as they come and the newest weights acted with,
    /// so the outcome follows the machine's pace (and `--episodes` counts the episode
    /// reports). By default `usg train` runs in lockstep with its actors: the same seed
    /// gives the same run, byte for byte, however loaded the machine.
    #[arg(long, conflicts_with = "lockstep")]
    pub free: bool,
}

pub fn train(cmd: TrainCommand) -> Result<()> {
    let TrainCommand {
        t,
        episodes,
        actors,
        mut a,
        run,
        commander,
        c,
        listen,
        free,
    } = cmd;
    if episodes == 0 || actors == 0 {
        bail!("--episodes and --actors must be at least 1");
    }
    let mut t = t;
    if !free && t.lockstep.is_none() {
        t.lockstep = Some(0);
    }
    // CI runs ask as μ_CI says, and answer with the oracle unless told otherwise.
    let commander = match commander {
        None if t.algo.ci() => Some(CommanderMode::Oracle),
        m => m,
    };
    if t.algo.ci() {
        a.ask_learned = true;
    }
    let commander = match commander {
        Some(CommanderMode::Oracle) => {
            a.oracle_truth = true;
            let mut o = c.options(&run)?;
            if o.log.is_none() {
                std::fs::create_dir_all(&t.out)
                    .with_context(|| format!("creating {}", t.out.display()))?;
                o.log = Some(t.out.join("interactions.jsonl"));
            }
            Some(o)
        }
        None => None,
    };
    a.check()?;
    let opts = t.learner_options(&run, Some(episodes), Some(actors))?;
    let shutdown = Shutdown::new();
    shutdown_on_signal(shutdown.clone());
    let bar = episode_bar(episodes, format!("{} on {}", opts.algo, opts.scenario.name));
    let progress = {
        let bar = bar.clone();
        Box::new(move |c: &usg_learner::checkpoint::Counters| {
            bar.set_position(c.episodes.min(episodes));
            bar.set_message(format!("v{} {} updates", c.version, c.uav_updates));
        })
    };
    let s = run_local(
        opts,
        actors,
        &a,
        commander,
        shutdown,
        Some(progress),
        listen,
    );
    bar.finish_and_clear();
    let s = s?;
    print_learner_summary(&s)?;
    eprintln!(
        "TensorBoard: tensorboard --logdir {}",
        t.out.join("tb").display()
    );
    Ok(())
}

/// The learner, `actors` actors and the commander (if any) as threads of this process, each
/// with its own Zenoh session (peers on a free loopback port, or on `listen`, no router).
/// Returns when the learner stops: at its episode budget or when `shutdown` is set.
pub fn run_local(
    opts: LearnerOptions,
    actors: u32,
    a: &ActorArgs,
    commander: Option<CommanderOptions>,
    shutdown: Shutdown,
    progress: Option<usg_learner::service::Progress>,
    listen: Option<String>,
) -> Result<LearnerSummary> {
    let ep = match listen {
        Some(ep) => ep,
        None => format!(
            "tcp/127.0.0.1:{}",
            free_port().context("finding a free loopback port")?
        ),
    };
    tracing::info!(
        "bus on {ep}: watch it with `usg monitor --run {} --connect {ep}`",
        opts.run
    );
    let learner_bus = BusOptions {
        mode: Some("peer".into()),
        listen: vec![ep.clone()],
        ..Default::default()
    };
    let session = learner_bus.open().map_err(anyhow::Error::msg)?;
    let (sc, run, seed) = (opts.scenario.clone(), opts.run.clone(), opts.seed);
    let lockstep = opts.lockstep;
    // A resumed run's actors go on from its episodes: new episode seeds, and in lockstep
    // the noise where the run left it.
    let resumed_episodes = crate::study::trained_episodes(&opts.out).unwrap_or(0);
    let learner_shutdown = shutdown.clone();
    let learner = std::thread::spawn(move || {
        let s = usg_learner::service::run(&session, opts, learner_shutdown, progress);
        session.close().wait_or_warn();
        s
    });
    let peer = || BusOptions {
        mode: Some("peer".into()),
        connect: vec![ep.clone()],
        ..Default::default()
    };
    let commander = match commander {
        Some(c) => {
            let bus = peer();
            let sd = shutdown.clone();
            Some(std::thread::spawn(move || -> Result<()> {
                let session = bus.open().map_err(anyhow::Error::msg)?;
                let s = usg_commander::service::run(&session, c, sd);
                session.close().wait_or_warn();
                let s = s?;
                tracing::info!("commander: {}", serde_json::to_string(&s)?);
                Ok(())
            }))
        }
        None => None,
    };
    let mut handles = Vec::new();
    for id in 0..actors {
        let bus = BusOptions {
            mode: Some("peer".into()),
            connect: vec![ep.clone()],
            ..Default::default()
        };
        let mut o = a.options(&run, id, sc.clone(), seed);
        o.lockstep = lockstep;
        o.resumed_episodes = resumed_episodes;
        let sd = shutdown.clone();
        handles.push(std::thread::spawn(move || -> Result<ActorSummary> {
            let session = bus.open().map_err(anyhow::Error::msg)?;
            let s = usg_actor::run(&session, o, sd);
            session.close().wait_or_warn();
            s
        }));
    }
    let summary = learner
        .join()
        .map_err(|_| anyhow::anyhow!("the learner thread panicked"))?;
    // The learner's `stopped` status stops the actors; make sure they do.
    shutdown.trigger();
    for h in handles {
        match h.join() {
            Ok(Ok(s)) if s.interaction.requests > 0 => {
                tracing::info!(
                    "actor {}: commander exchanges {}",
                    s.id,
                    serde_json::to_string(&s.interaction).unwrap_or_default()
                )
            }
            Ok(Ok(_)) => {}
            Ok(Err(e)) => tracing::warn!("actor: {e:#}"),
            Err(_) => tracing::warn!("an actor thread panicked"),
        }
    }
    if let Some(h) = commander {
        match h.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => tracing::warn!("commander: {e:#}"),
            Err(_) => tracing::warn!("the commander thread panicked"),
        }
    }
    summary
}

/// A progress bar counting `len` episodes.
pub fn episode_bar(len: u64, msg: String) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg} [{elapsed_precise}] {wide_bar} {pos}/{len} episodes (eta {eta})",
        )
        .expect("static template"),
    );
    bar.set_message(msg);
    bar
}

pub(crate) fn free_port() -> std::io::Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")?;
    Ok(l.local_addr()?.port())
}

/// A POLICY argument: `random`, `scripted`, a checkpoint file or a run folder.
pub fn resolve_policy(arg: &str, sc: &Scenario) -> Result<PolicySpec> {
    match arg.parse::<PolicySpec>() {
        Ok(p) => Ok(p),
        Err(e) if !Path::new(arg).exists() => bail!(e),
        Err(_) => {
            let p = CheckpointPolicy::load(Path::new(arg)).map_err(anyhow::Error::msg)?;
            p.fits(sc).map_err(anyhow::Error::msg)?;
            Ok(PolicySpec::Loaded(Loaded(Arc::new(p))))
        }
    }
}

trait WaitOrWarn {
    fn wait_or_warn(self);
}

impl<T: zenoh::Wait<To = zenoh::Result<()>>> WaitOrWarn for T {
    fn wait_or_warn(self) {
        if let Err(e) = self.wait() {
            tracing::warn!("closing the Zenoh session: {e}");
        }
    }
}
