//! `usg`: the one executable of the system. Thin: parse, dispatch, report errors.

mod alloc;
mod bench;
mod certs;
mod ci_eval;
mod compare;
mod curves;
mod eval;
mod exploit;
mod monitor;
mod plot;
mod population;
mod replica;
mod roles;
mod study;

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use usg_sim::Scenario;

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
        run: roles::TrainCommand,
        #[command(flatten)]
        pop: population::Population,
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
    Actor(roles::ActorCommand),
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
        m: eval::Matchup,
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
        m: eval::Matchup,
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
        what: bench::BenchCmd,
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
        Cmd::Train { run, pop } if pop.members == 1 => roles::train(run)?,
        Cmd::Train { run, pop } => {
            // The members' command line is this one's, less what the population sets.
            let raw: Vec<String> = std::env::args()
                .skip_while(|a| a != "train")
                .skip(1)
                .collect();
            population::train(
                &raw,
                pop,
                (run.t.seed, &run.t.scenario),
                &run.t.out,
                run.t.config.as_deref(),
                run.episodes,
                run.free,
            )?
        }
        Cmd::Learner { t, episodes, bus } => roles::learner(t, bus, episodes)?,
        Cmd::Actor(a) => roles::actor(a)?,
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
        } => eval::command(&m, episodes, seed, json, commander, ask_every, &c)?,
        Cmd::Record { m, seed, out } => eval::record(&m, seed, &out)?,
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
        Cmd::Bench { what } => bench::command(what)?,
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
