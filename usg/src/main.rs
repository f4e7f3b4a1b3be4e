//! `usg`: the one executable of the system. Thin: parse, dispatch, report errors.

mod alloc;
mod bench;
mod certs;
mod ci_eval;
mod compare;
mod curves;
mod exploit;
mod monitor;
mod plot;
mod population;
mod replica;
mod roles;
mod study;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};
use usg_sim::Scenario;
use usg_sim::eval::{EvalSummary, PolicySpec, evaluate};
use usg_sim::record::record_episode;

#[derive(Parser)]
#[command(
    name = "usg",
    version,
    about = "UAV searchers against evasive UGVs: the ACS-ACL system"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train: the learner and K actors in this one process, Zenoh peers on loopback.
    Train {
        #[command(flatten)]
        t: roles::TrainArgs,
        /// Episodes to train (counted over all actors).
        #[arg(long)]
        episodes: u64,
        /// Rollout actors.
        #[arg(long, default_value_t = 2)]
        actors: u32,
        #[command(flatten)]
        a: roles::ActorArgs,
        /// Run name (key namespace).
        #[arg(long, default_value = "train")]
        run: String,
        /// A commander in this process: `oracle` (answers from the copies' ground truth,
        /// with the `usg commander` flags below; its log goes to OUT/interactions.jsonl
        /// unless --log says otherwise). Default: none, or `oracle` for `pdrm-maddpg-ci`
        /// (whose actors then ask as μ_CI says).
        #[arg(long)]
        commander: Option<roles::CommanderMode>,
        #[command(flatten)]
        c: roles::CommanderArgs,
        /// The learner's endpoint, for `usg monitor` to connect to (default: a free
        /// loopback port, logged at the start).
        #[arg(long)]
        listen: Option<String>,
        /// Not in lockstep: batches taken as they come and the newest weights acted with,
        /// so the outcome follows the machine's pace (and `--episodes` counts the episode
        /// reports). By default `usg train` runs in lockstep with its actors: the same seed
        /// gives the same run, byte for byte, however loaded the machine.
        #[arg(long, conflicts_with = "lockstep")]
        free: bool,
        /// Population-based training: K members of this recipe, member k with seed
        /// --seed + 1000·k, trained --exchange-every episodes at a time; after each segment
        /// the worst quarter takes a copy of the best (by validation) with perturbed UAV
        /// learning rates, and OUT ends with the best member's run (OUT/members/ holds
        /// theirs, OUT/population.csv the exchanges). Costs K runs' time. Default 1: one run.
        #[arg(long, default_value_t = 1, value_name = "K")]
        population: u32,
        /// With --population: episodes between exchanges.
        #[arg(long, default_value_t = 100, value_name = "EPISODES")]
        exchange_every: u64,
        /// With --population: members trained side by side within a segment (each a
        /// `usg train` process of its own; a member's run is the same byte for byte
        /// however many share the machine). Default 1: one after another.
        #[arg(long, default_value_t = 1, value_name = "N")]
        member_jobs: u32,
        /// With --population: which of a segment's validations score a member: their
        /// mean, the last, or the best (the one its `best.usgc` rests on); or `exam`: at
        /// the end each member's final checkpoint and `best.usgc` play --exam-episodes
        /// episodes against the scripted evader (seeds from 1,000,000), the best of them is
        /// OUT/best.usgc and its member the output.
        #[arg(long, value_enum, default_value_t = population::SelectBy::Mean)]
        select_by: population::SelectBy,
        /// With --select-by exam: the episodes of each checkpoint's exam.
        #[arg(long, default_value_t = 1000, value_name = "EPISODES")]
        exam_episodes: u64,
    },
    /// The learner as its own process: trains on what actors publish until stopped (Ctrl-C)
    /// or until --episodes; resumes from OUT/checkpoint.usgc if there is one.
    Learner {
        #[command(flatten)]
        t: roles::TrainArgs,
        /// Stop after this many episodes (default: train until stopped).
        #[arg(long)]
        episodes: Option<u64>,
        #[command(flatten)]
        bus: roles::BusArgs,
    },
    /// One rollout actor as its own process: joins a learner's run and plays.
    Actor {
        /// This actor's id (distinct per actor of a run), or `auto`: from the name of the
        /// container it runs in (replica K of a docker compose service is id K − 1).
        #[arg(long)]
        id: replica::ActorId,
        /// Built-in scenario `1` or `2` (or the presets `1-paper-time`, `2-paper-time`), or a TOML file (the learner's).
        #[arg(long, default_value = "1")]
        scenario: String,
        /// Seed of this actor's episodes (with --id).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Stop after this many episodes (default: until the learner stops).
        #[arg(long)]
        episodes: Option<u64>,
        /// Lockstep with the learner's `--lockstep N` (the run's N actors): act each round
        /// with the weights the schedule names.
        #[arg(long, value_name = "N")]
        lockstep: Option<u32>,
        #[command(flatten)]
        a: roles::ActorArgs,
        #[command(flatten)]
        bus: roles::BusArgs,
    },
    /// The commander as its own process: answers the actors' situation reports from their
    /// ground truth (oracle mode) and logs every exchange.
    Commander {
        #[command(flatten)]
        c: roles::CommanderArgs,
        #[command(flatten)]
        bus: roles::BusArgs,
    },
    /// Make the certificates of a closed bus (`--secure DIR`): a CA of its own and one
    /// certificate and key per identity (learner, commander, monitor, router, actor-0 …).
    /// Copy `ca.pem`, `roles.json` and a process's own `<name>.pem` and `<name>.key` to the
    /// machine that runs it.
    /// With --run NAME the set serves that run alone; with --ca-key FILE the CA key is kept
    /// there, and `--add N --ca-key FILE` adds actors later without a new CA.
    Certs(certs::CertsArgs),
    /// A Zenoh router for the roles to reach in client mode (`--mode client --connect …`):
    /// listens on `tcp/127.0.0.1:7447` (`tls/…` with --secure) until Ctrl-C, and with
    /// --secure enforces the closed bus's access rules on what it forwards.
    Router {
        #[command(flatten)]
        bus: roles::BusArgs,
    },
    /// Watch every topic of a run live: message rates and bytes per key, which roles are
    /// alive, each actor's weights lag, drops and rejections, the learner's metrics, the
    /// commander's traffic. Refreshes in place, or one JSON line per interval.
    Monitor {
        #[command(flatten)]
        bus: roles::BusArgs,
        /// Seconds between refreshes.
        #[arg(long, default_value_t = 1.0)]
        interval: f64,
        /// Stop after this many seconds (default: until Ctrl-C).
        #[arg(long)]
        duration: Option<f64>,
        /// One JSON line per interval instead of the terminal view.
        #[arg(long)]
        json: bool,
    },
    /// Whether a role of a run is alive on the bus (its liveliness token answers): exits 0
    /// once the --id (or at least --min of the role) answers, else 1 naming who is alive.
    /// Prints `{"role", "alive": [ids]}`. A container healthcheck.
    Alive {
        #[command(flatten)]
        bus: roles::BusArgs,
        /// The role asked about.
        #[arg(long, value_enum)]
        role: roles::AliveRole,
        /// This process of the role (default: any); `auto` for an actor: the one of the
        /// container this runs in (its healthcheck).
        #[arg(long)]
        id: Option<replica::ActorId>,
        /// At least this many of the role (without --id).
        #[arg(long, default_value_t = 1)]
        min: u32,
        /// Keep asking for up to this many seconds before failing.
        #[arg(long, default_value_t = 0.0)]
        wait: f64,
        /// On a closed bus, ask as `monitor`, as `self` (the identity of the process asked
        /// about: a container's healthcheck holds only its own role's keys) or as a named
        /// identity.
        #[arg(long = "as", default_value = "monitor")]
        who: roles::AskAs,
    },
    /// Play N episodes on seeds S0, S0+1, … on all cores and report win rate and lock times.
    Eval {
        #[command(flatten)]
        m: Matchup,
        #[arg(long, default_value_t = 1000)]
        episodes: u64,
        /// First seed; episode k plays seed S0 + k.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print the summary as one JSON object.
        #[arg(long)]
        json: bool,
        /// Play with a commander in the loop: `oracle` (answers from the ground truth with
        /// the flags below, in-process and deterministic). A `pdrm-maddpg-ci` UAV policy
        /// asks as its μ_CI says (no exploration); --ask-every asks on a schedule instead.
        #[arg(long)]
        commander: Option<roles::CommanderMode>,
        /// With --commander: ask every this many simulated seconds, on a fixed schedule.
        #[arg(long)]
        ask_every: Option<f64>,
        #[command(flatten)]
        c: roles::CommanderArgs,
    },
    /// Play one episode and write every step to a JSON file (`usg plot` draws it).
    Record {
        #[command(flatten)]
        m: Matchup,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Draw a recorded episode as a PNG: every track, starts and lock events marked.
    Plot {
        /// A file written by `usg record`.
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// The comparison of section 4 from run folders: per group of runs, the held-out win
    /// rate of each final checkpoint (bars, Fig. 16), the team reward per episode (box
    /// plots, Figs. 14 and 15) and a markdown table with the pooled win rate, its 95%
    /// interval and the 1st / 2nd / 3rd simultaneous-lock times. Evaluations are cached in
    /// the run folders.
    Compare {
        /// `LABEL=DIR[,DIR…]`: one group (an algorithm), its runs (training seeds).
        #[arg(long = "group", required = true)]
        groups: Vec<curves::Group>,
        /// Built-in scenario `1` or `2` (or the presets `1-paper-time`, `2-paper-time`), or a TOML file.
        #[arg(long, default_value = "1")]
        scenario: String,
        /// Whom the UAVs play: the scripted evader or each run's own final UGVs.
        #[arg(long, value_enum, default_value = "scripted")]
        vs: compare::Opponent,
        /// Held-out episodes per run.
        #[arg(long, default_value_t = 1000)]
        episodes: u64,
        /// First held-out seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Figures go to OUT-wins.png and OUT-rewards.png.
        #[arg(long)]
        out: PathBuf,
        /// Print the groups' figures as JSON instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// One recipe over many training seeds: trains each seed in lockstep (`usg train`, one
    /// run folder per seed; seeds already trained are never trained again), tests every
    /// final checkpoint and best.usgc on the test seeds, and reports each seed's win rate,
    /// lock times and one-lock fraction, then the worst, median and interquartile mean
    /// with its bootstrap interval and the seeds in the one-lock trap (OUT/study.json,
    /// OUT/study.png). `usg study compare A B`: two studies' IQM difference.
    Study(study::Args),
    /// Exploitability: the UAVs of a run fixed (never updated, no noise), UGVs trained
    /// against them alone in lockstep from fresh networks, from the run's own UGVs and from
    /// any --from-ugv start; the UAVs' win rate on the test seeds against the strongest of
    /// these exploiters, beside their rate against the scripted evader and their own UGVs
    /// (OUT/exploit.json; each exploiter's checkpoint and validation curve kept).
    Exploit(exploit::Args),
    /// Draw training curves (Figs. 10 and 13): per group, the mean over its runs of a
    /// smoothed column of episodes.csv, with the min–max band.
    Curves(curves::Args),
    /// Print a scenario as TOML (a starting point for your own file).
    Scenario {
        #[arg(default_value = "1")]
        scenario: String,
    },
    /// Benchmarks, each against a reference measured in the same run.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
}

/// Who plays whom, where.
#[derive(clap::Args)]
struct Matchup {
    /// UAV policy: `random`, `scripted`, a checkpoint file or a `usg train` output folder.
    #[arg(long, default_value = "scripted")]
    uav: String,
    /// UGV policy: `random`, `scripted`, a checkpoint file or a `usg train` output folder.
    #[arg(long, default_value = "scripted")]
    ugv: String,
    /// Built-in scenario `1` or `2` (or the presets `1-paper-time`, `2-paper-time`), or a TOML file.
    #[arg(long, default_value = "1")]
    scenario: String,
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

#[derive(Subcommand)]
enum BenchCmd {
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

impl Cmd {
    /// The commands whose learner or evaluation allocates per update, which take the
    /// allocator settings (`alloc`). The roles that mostly talk (router, actors as their
    /// own processes, commander, monitor) keep glibc's defaults: under the settings, in the
    /// compose test, the router aborted on a bogus allocation twice and actors died
    /// silently twice (not understood; actors inside `usg train` are unaffected in every
    /// test).
    fn allocates_per_update(&self) -> bool {
        matches!(
            self,
            Cmd::Train { .. } | Cmd::Learner { .. } | Cmd::Eval { .. } | Cmd::Bench { .. }
        )
    }
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    if cli.cmd.allocates_per_update() {
        alloc::keep_freed_memory();
    }
    init_logging();
    match cli.cmd {
        Cmd::Train {
            t,
            episodes,
            actors,
            a,
            run,
            commander,
            c,
            listen,
            free,
            population: 1,
            ..
        } => roles::train(t, episodes, actors, a, run, commander, c, listen, free)?,
        Cmd::Train {
            t,
            episodes,
            free,
            population,
            exchange_every,
            member_jobs,
            select_by,
            exam_episodes,
            ..
        } => {
            // The members' command line is this one's, less what the population sets.
            let raw: Vec<String> = std::env::args()
                .skip_while(|a| a != "train")
                .skip(1)
                .collect();
            population::train(
                &raw,
                population::Population {
                    members: population,
                    exchange_every,
                    jobs: member_jobs,
                    select_by,
                    exam_episodes,
                },
                (t.seed, &t.scenario),
                &t.out,
                t.config.as_deref(),
                episodes,
                free,
            )?
        }
        Cmd::Learner { t, episodes, bus } => roles::learner(t, bus, episodes)?,
        Cmd::Actor {
            id,
            scenario,
            seed,
            episodes,
            lockstep,
            a,
            bus,
        } => roles::actor(id.resolve()?, &scenario, seed, episodes, lockstep, a, bus)?,
        Cmd::Commander { c, bus } => roles::commander(c, bus)?,
        Cmd::Certs(a) => certs::run(&a)?,
        Cmd::Router { bus } => roles::router(bus)?,
        Cmd::Monitor {
            bus,
            interval,
            duration,
            json,
        } => roles::monitor(bus, interval, duration, json)?,
        Cmd::Alive {
            bus,
            role,
            id,
            min,
            wait,
            who,
        } => {
            let id = id.map(replica::ActorId::resolve).transpose()?;
            roles::alive(bus, role, id, min, wait, who)?
        }
        Cmd::Eval {
            m,
            episodes,
            seed,
            json,
            commander,
            ask_every,
            c,
        } => run_eval(&m, episodes, seed, json, commander, ask_every, &c)?,
        Cmd::Record { m, seed, out } => run_record(&m, seed, &out)?,
        Cmd::Plot { input, out } => {
            let rec = plot::load_recording(&input)?;
            plot::draw(&rec, &out)?;
            println!("wrote {}", out.display());
        }
        Cmd::Compare {
            groups,
            scenario,
            vs,
            episodes,
            seed,
            out,
            json,
        } => compare::command(&groups, &scenario, vs, episodes, seed, &out, json)?,
        Cmd::Curves(a) => curves::command(&a)?,
        Cmd::Study(a) => study::command(a)?,
        Cmd::Exploit(a) => exploit::command(a)?,
        Cmd::Scenario { scenario } => {
            let sc = Scenario::resolve(&scenario)?;
            print!("{}", toml::to_string(&sc)?);
        }
        Cmd::Bench { what } => run_bench(what)?,
    }
    Ok(())
}

/// The log on stderr: `RUST_LOG` where set, otherwise info from this project's crates and
/// warnings from the rest (zenoh's noisiest start-up lines muted).
fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "warn,zenoh::net::runtime::orchestrator=error,zenoh_link_tls::utils=error,usg=info,usg_learner=info,usg_actor=info,usg_commander=info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

/// `usg record`: one episode of the matchup, every step written as JSON to `out`.
fn run_record(m: &Matchup, seed: u64, out: &Path) -> Result<()> {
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

/// `usg bench …`: each benchmark against its reference.
fn run_bench(what: BenchCmd) -> Result<()> {
    match what {
        BenchCmd::Sim {
            seconds,
            reference_seconds,
            json,
        } => bench::sim(seconds, reference_seconds, json),
        BenchCmd::Learner {
            seconds,
            threads,
            from,
            json,
        } => bench::learner(seconds, threads, from.as_deref(), json),
        BenchCmd::Bus {
            seconds,
            steps,
            json,
        } => bench::bus(seconds, steps, json),
        BenchCmd::Train {
            seconds,
            actors,
            config,
            scenario,
            lockstep,
            json,
        } => bench::train(seconds, &actors, config, &scenario, lockstep, json),
    }
}

/// `usg eval`: the held-out evaluation, with the commander in the loop where asked for.
fn run_eval(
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
