//! The learner process: bus in, training, bus out. The parts:
//!
//! * [`Inlet`](crate::inlet::Inlet) — the subscriber callbacks: transition batches are
//!   decoded and validated there and go into a bounded queue (`queue_batches`); drops,
//!   rejections and gaps are counted, never silent.
//! * [`Learners`] — both teams' learners and replay pools, and the rate limiter: the loop
//!   takes a batch from the queue only when the updates owed for what it already inserted
//!   (`updates_per_step`) are done. It publishes its queue fill on `flow` ([`bus::Flow`]);
//!   actors pause while it is above a quarter (the flow control that Reverb's rate limiter
//!   gets by blocking inserts).
//! * [`Outlet`] — weights every `publish_every` UAV updates, and queryables that answer a
//!   late joiner with the latest weights and an actor with a pool snapshot it drew.
//! * [`OpponentPool`] — frozen UGV snapshots every `pool_every` UGV updates.
//! * [`EpisodeLog`] and [`Evals`] — `episodes.csv`, validation, `best.usgc`; metrics go to
//!   TensorBoard (`OUT/tb`) and the bus; checkpoints to `OUT/checkpoint.usgc`, every
//!   `checkpoint_every` updates and on exit.
//!
//! [`run`] is the loop (stop, update, take a batch, log episodes, talk on the bus); a
//! private `Service` holds the run between turns, one method per chore.

use crate::checkpoint::{Checkpoint, Counters, FILE_NAME, TeamState};
use crate::ci::CiLearner;
use crate::episode_log::EpisodeLog;
use crate::inlet::{self, Inlet};
use crate::lockstep::Reorder;
use crate::maddpg::{Minibatch, TeamLearner, UpdateStats};
use crate::pace::Pace;
use crate::pool::OpponentPool;
use crate::replay::Replay;
use crate::tensorboard::EventWriter;
use crate::validate::{EvalJob, Evals, Finished};
use crate::{LearnerConfig, UavAlgo, uav_spec, ugv_spec};
use anyhow::{Context, bail};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::Receiver;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use usg_bus_schema::session::Shutdown;
use usg_bus_schema::{
    self as bus, Keys, Metrics, Role, RoleState, SCHEMA_VERSION, Status, Team, TransitionBatch,
};
use usg_sim::Scenario;
use zenoh::Wait;

pub use crate::episode_log::episode_columns;
pub use crate::validate::{BEST_BOTH_FILE, BEST_FILE, VALIDATION_COLUMNS};

/// How long a learner in lockstep waits for a round before it says whom it waits for (and
/// again after as long).
const LOCKSTEP_PATIENCE: Duration = Duration::from_secs(10);

/// What the learner process is told to do.
#[derive(Debug, Clone)]
pub struct LearnerOptions {
    pub run: String,
    pub algo: UavAlgo,
    pub scenario: Scenario,
    pub seed: u64,
    pub out: PathBuf,
    /// Stop after this many episodes reported by the actors (None: until shut down).
    pub episodes: Option<u64>,
    pub config: LearnerConfig,
    /// A fresh run starts from this run's trained networks (a folder or checkpoint file):
    /// both teams' networks and optimiser moments and the opponent pools, not the counters
    /// or the replay. Ignored when `out` holds a checkpoint to resume.
    pub init_from: Option<PathBuf>,
    /// With `init_from`: where the UGVs start instead of that run's UGVs: fresh networks
    /// of this run's seed, or another run's UGVs (its networks and optimiser moments). The
    /// UGVs' opponent pool then starts empty. How `usg exploit` trains a best response to
    /// a run's UAVs from scratch or from a chosen start.
    pub init_ugvs: Option<InitUgvs>,
    /// Take the batches in the schedule's order and publish weights after each position,
    /// so that the run is reproducible ([`bus::Lockstep`]; the actors must follow the same
    /// schedule). With it, `episodes` is counted in steps: the run stops once it has taken
    /// `episodes × episode.steps` UAV steps and done their updates. None: batches are taken
    /// as they come, weights published every `publish_every` updates.
    pub lockstep: Option<bus::Lockstep>,
}

impl LearnerOptions {
    /// The episode budget that ends a free-running run (None: in lockstep, which counts
    /// its budget in steps, or without a budget).
    fn free_budget(&self) -> Option<u64> {
        self.episodes.filter(|_| self.lockstep.is_none())
    }
}

/// Where the UGVs of a run started `--init-from` another run begin (`--init-ugvs`).
#[derive(Debug, Clone, PartialEq)]
pub enum InitUgvs {
    /// Fresh networks, as a new run's.
    Fresh,
    /// The UGVs of this run folder or checkpoint.
    From(PathBuf),
}

/// What a finished run comes to.
#[derive(Debug, Clone)]
pub struct LearnerSummary {
    pub counters: Counters,
    pub resumed: bool,
    pub checkpoint: PathBuf,
    /// The last value of every training diagnostic written to TensorBoard (`uav/…`,
    /// `ugv/…`), and the last validation (`eval/…`).
    pub diagnostics: BTreeMap<String, f64>,
    /// The best validation so far (win rate against the scripted evader, and its updates),
    /// kept as `OUT/best.usgc`.
    pub best: Option<(f64, u64)>,
    /// The best lower of the two validation win rates (against the scripted evader, against
    /// the current UGVs), and its updates, kept as `OUT/best-both.usgc`.
    pub best_both: Option<(f64, u64)>,
    /// Writes and chores of the loop that failed and were survived (TensorBoard, the
    /// episode log, checkpoints along the way).
    pub failures: u64,
}

/// Progress as the learner sees it, for a progress bar.
pub type Progress = Box<dyn Fn(&Counters) + Send>;

/// Both teams' learners, their replay pools, the opponent pools and the counters.
pub struct Learners {
    pub uav: TeamLearner,
    pub ugv: TeamLearner,
    pub uav_replay: Replay,
    pub ugv_replay: Replay,
    /// Frozen UGVs, for the UAVs to meet.
    pub pool: OpponentPool,
    /// Frozen UAVs, for the UGVs to meet (empty unless `uav_pool_every` is set).
    pub uav_pool: OpponentPool,
    pub counters: Counters,
    /// The interaction strategy μ_CI and D_CI (`pdrm-maddpg-ci` only).
    pub ci: Option<CiLearner>,
    /// The volition share buffer pool (`acs-acl`, `fre-ci`, `fre-ale`), and whether it is
    /// refilled from the replay pool (`fre-ci`) rather than by the commanded steps.
    pub vsbp: Option<Replay>,
    vsbp_refilled: bool,
    mb_uav: Minibatch,
    mb_ugv: Minibatch,
}

/// What one step of the loop's learning did.
#[derive(Default)]
pub struct Stepped {
    pub uav: Option<UpdateStats>,
    pub ugv: Option<UpdateStats>,
}

/// The learners' networks, pools and counters, before their replay pools: what a
/// checkpoint restores and `--init-from` starts from.
struct Nets {
    uav: TeamLearner,
    ugv: TeamLearner,
    pool: OpponentPool,
    uav_pool: OpponentPool,
    counters: Counters,
    ci: Option<CiLearner>,
}

impl Nets {
    /// Fresh networks and empty pools for `opts`.
    fn new(opts: &LearnerOptions) -> Nets {
        let cfg = &opts.config;
        let device = burn::tensor::Device::flex();
        let sc = &opts.scenario;
        Nets {
            uav: TeamLearner::with_actors(
                uav_spec(opts.algo, sc),
                crate::uav_ale_shape(opts.algo, sc).as_ref(),
                cfg.uav,
                opts.seed,
                &device,
            ),
            ugv: TeamLearner::new(ugv_spec(sc), cfg.ugv, opts.seed ^ 0x51ed, &device),
            pool: OpponentPool::new(Team::Ugv, cfg.pool_every, cfg.pool_size),
            uav_pool: OpponentPool::new(Team::Uav, cfg.uav_pool_every, cfg.pool_size),
            counters: Counters::default(),
            ci: opts
                .algo
                .ci()
                .then(|| CiLearner::new(cfg.ci, sc.uav.count, opts.seed, &device)),
        }
    }

    /// Everything of this run's own checkpoint at `path`, which must be of the same
    /// algorithm and shapes.
    fn resume(&mut self, path: &std::path::Path, opts: &LearnerOptions) -> anyhow::Result<()> {
        let (c, fell_back) = Checkpoint::load_or_previous(&opts.out).map_err(anyhow::Error::msg)?;
        if let Some(why) = fell_back {
            tracing::warn!(
                "{why}: resuming from the checkpoint before it, {} ({} UAV updates)",
                opts.out
                    .join(crate::checkpoint::PREVIOUS_FILE_NAME)
                    .display(),
                c.counters.uav_updates
            );
        }
        if c.algo != opts.algo.name() || c.uav.spec != self.uav.spec || c.ugv.spec != self.ugv.spec
        {
            bail!(
                "{} was written by a `{}` learner on scenario `{}`; this one is `{}` on `{}`: use another --out",
                path.display(),
                c.algo,
                c.scenario,
                opts.algo,
                opts.scenario.name
            );
        }
        self.uav
            .load_state(&c.uav.tensors, &c.uav.opt_steps)
            .context("restoring the UAV learner")?;
        self.ugv
            .load_state(&c.ugv.tensors, &c.ugv.opt_steps)
            .context("restoring the UGV learner")?;
        if let (Some(l), Some((t, k))) = (&mut self.ci, &c.ci) {
            l.load_state(t, k)
                .context("restoring the interaction strategy μ_CI")?;
        }
        self.counters = c.counters;
        self.uav.updates = self.counters.uav_updates;
        self.ugv.updates = self.counters.ugv_updates;
        self.pool.adopt(c.ugv_pool);
        self.uav_pool.adopt(c.uav_pool);
        tracing::info!(
            "resumed from {} at {} updates, weights version {}, {} episodes, {} UGV and {} UAV pool snapshots",
            path.display(),
            self.counters.uav_updates,
            self.counters.version,
            self.counters.episodes,
            self.pool.members.len(),
            self.uav_pool.members.len()
        );
        Ok(())
    }

    /// A fresh run's start from another run's checkpoint (`--init-from`): its networks,
    /// μ_CI and opponent pools, not its counters. A channel algorithm starts from a run of
    /// the same critics without the channel (the paper's schedule: PDRM-MADDPG, then CI,
    /// then ALE), its networks widened ([`TeamLearner::load_widened`]). Returns the source
    /// run's folder (its replay pools lie there) and the channel its UAV steps lack.
    fn initialise_from(
        &mut self,
        from: &std::path::Path,
        opts: &LearnerOptions,
    ) -> anyhow::Result<(Option<std::path::PathBuf>, usize)> {
        let c = Checkpoint::load(from).map_err(anyhow::Error::msg)?;
        // The same networks, whatever the algorithm's name (pdrm-maddpg → -ci).
        let same = |a: &crate::maddpg::TeamSpec, b: &crate::maddpg::TeamSpec| {
            crate::maddpg::TeamSpec {
                algo: String::new(),
                ..a.clone()
            } == crate::maddpg::TeamSpec {
                algo: String::new(),
                ..b.clone()
            }
        };
        let channel = opts.algo.channel();
        let narrow_uav = crate::maddpg::TeamSpec {
            obs_dim: self.uav.spec.obs_dim - channel,
            ..self.uav.spec.clone()
        };
        let source_channel = c.algo.parse::<UavAlgo>().map_or(0, |a| a.channel());
        let widen = channel > 0 && source_channel == 0 && same(&c.uav.spec, &narrow_uav);
        if !(same(&c.uav.spec, &self.uav.spec) || widen) || !same(&c.ugv.spec, &self.ugv.spec) {
            bail!(
                "--init-from {}: its networks (`{}` on `{}`) do not fit a `{}` learner on `{}`",
                from.display(),
                c.algo,
                c.scenario,
                opts.algo,
                opts.scenario.name
            );
        }
        let mut actors_came = true;
        if widen {
            actors_came = self
                .uav
                .load_widened(&c.uav.tensors, &c.uav.opt_steps, channel)
                .context("--init-from: the UAV networks, widened by the channel")?;
        } else {
            self.uav
                .load_state(&c.uav.tensors, &c.uav.opt_steps)
                .context("--init-from: the UAV networks")?;
        }
        match &opts.init_ugvs {
            None => {
                self.ugv
                    .load_state(&c.ugv.tensors, &c.ugv.opt_steps)
                    .context("--init-from: the UGV networks")?;
                self.pool.adopt(c.ugv_pool.clone());
            }
            Some(InitUgvs::Fresh) => tracing::info!("the UGVs start fresh (--init-ugvs fresh)"),
            Some(InitUgvs::From(p)) => {
                let g = Checkpoint::load(p).map_err(anyhow::Error::msg)?;
                if !same(&g.ugv.spec, &self.ugv.spec) {
                    bail!(
                        "--init-ugvs {}: its UGV networks (`{}` on `{}`) do not fit this run's on `{}`",
                        p.display(),
                        g.algo,
                        g.scenario,
                        opts.scenario.name
                    );
                }
                self.ugv
                    .load_state(&g.ugv.tensors, &g.ugv.opt_steps)
                    .with_context(|| format!("--init-ugvs {}: the UGV networks", p.display()))?;
                tracing::info!(
                    "the UGVs start from {} ({} UGV updates)",
                    p.display(),
                    g.counters.ugv_updates
                );
            }
        }
        // μ_CI too, from a run with CI (Algorithm 2 starts from Algorithm 1's).
        if let (Some(l), Some((t, k))) = (&mut self.ci, &c.ci) {
            l.load_state(t, k)
                .context("--init-from: the interaction strategy μ_CI")?;
        }
        self.uav_pool.adopt(c.uav_pool);
        tracing::info!(
            "initialised from {} (`{}`, {} UAV updates, {} episodes){}",
            from.display(),
            c.algo,
            c.counters.uav_updates,
            c.counters.episodes,
            match (widen, actors_came) {
                (true, false) => ": its critics widened by the channel, the UAVs' actors fresh",
                (true, true) => ": its critics and actors widened by the channel",
                _ => "",
            }
        );
        let dir = crate::checkpoint::resolve(from)
            .parent()
            .map(|d| d.to_path_buf());
        Ok((dir, if widen { channel } else { 0 }))
    }
}

impl Learners {
    /// Fresh learners for `opts`, or the ones of `OUT/checkpoint.usgc` if it exists (which
    /// must be of the same algorithm and scenario shapes), or, fresh, started from the run
    /// `--init-from` names. Returns whether it resumed.
    pub fn restore_or_new(opts: &LearnerOptions) -> anyhow::Result<(Learners, bool)> {
        let cfg = &opts.config;
        let mut nets = Nets::new(opts);
        let ckpt_path = opts.out.join(FILE_NAME);
        // A crash between a save's two renames leaves only the previous checkpoint.
        let resumed = ckpt_path.exists()
            || opts
                .out
                .join(crate::checkpoint::PREVIOUS_FILE_NAME)
                .exists();
        // The run folder `--init-from` names (its replay pools lie beside its checkpoint),
        // and the channel its UAV steps lack.
        let mut init = None;
        if resumed {
            nets.resume(&ckpt_path, opts)?;
        } else {
            nets.counters.version = 1;
            if let Some(from) = &opts.init_from {
                init = Some(nets.initialise_from(from, opts)?);
            }
        }
        let Nets {
            uav,
            ugv,
            pool,
            uav_pool,
            counters,
            ci,
        } = nets;
        let replay = |spec: &crate::maddpg::TeamSpec, capacity: usize, seed: u64| {
            Replay::new(capacity, spec.n, spec.obs_dim, spec.act_dim, seed)
        };
        let uav_replay = replay(
            &uav.spec,
            cfg.replay_capacity,
            opts.seed ^ counters.uav_updates,
        );
        let vsbp = opts.algo.vsbp().then(|| {
            replay(
                &uav.spec,
                cfg.vsbp.capacity,
                opts.seed ^ 0x5b5b ^ counters.uav_updates,
            )
        });
        let ugv_replay = replay(
            &ugv.spec,
            cfg.replay_capacity,
            opts.seed ^ 0xa5 ^ counters.ugv_updates,
        );
        let mut l = Learners {
            uav,
            ugv,
            uav_replay,
            ugv_replay,
            pool,
            uav_pool,
            counters,
            ci,
            vsbp,
            vsbp_refilled: opts.algo == crate::UavAlgo::FreCi,
            mb_uav: Minibatch::default(),
            mb_ugv: Minibatch::default(),
        };
        if resumed && cfg.save_replay {
            if l.replays_match_checkpoint(&opts.out) {
                l.restore_replays(&opts.out, 0);
            }
        } else if let (Some((Some(dir), uav_pad)), true) = (&init, cfg.init_replay) {
            l.restore_replays(dir, *uav_pad);
        }
        Ok((l, resumed))
    }

    /// Reads the replay pools a clean exit left in `out`, where there are some; the UAV
    /// steps of a run without this one's channel padded by `uav_pad` zeros. The networks
    /// are restored either way; a bad file only costs data, and says why.
    fn restore_replays(&mut self, out: &std::path::Path, uav_pad: usize) {
        let pools = [
            (
                "UAV",
                replay_path(out, Team::Uav),
                Some(&mut self.uav_replay),
                uav_pad,
            ),
            (
                "UGV",
                replay_path(out, Team::Ugv),
                Some(&mut self.ugv_replay),
                0,
            ),
            ("volition-pool", vsbp_path(out), self.vsbp.as_mut(), uav_pad),
        ];
        for (team, path, pool, pad) in pools {
            let Some(pool) = pool else { continue };
            if !path.exists() {
                continue;
            }
            match pool.restore_padded(&path, pad) {
                Ok(n) => {
                    tracing::info!("replay: restored {n} {team} steps from {}", path.display())
                }
                Err(e) => tracing::warn!("replay: the {team} pool starts empty: {e}"),
            }
        }
    }

    /// Whether the replay pools in this run's folder `out` were written with the checkpoint
    /// resumed from (`OUT/replay.stamp` holds its counters). Pools a clean exit left before
    /// a later learner was killed after more checkpoints, or newer than the previous
    /// checkpoint fallen back to, are left out, saying so; pools of a build that wrote no
    /// stamp are taken, saying that.
    fn replays_match_checkpoint(&self, out: &std::path::Path) -> bool {
        let path = out.join(REPLAY_STAMP);
        let want = replay_stamp(&self.counters);
        match std::fs::read_to_string(&path) {
            Ok(got) if got.trim() == want => true,
            Ok(got) => {
                tracing::warn!(
                    "replay: the pools in {} were written with the checkpoint of {} \
                     (updates, UGV updates, UAV steps, UGV steps), not this one's {}: they \
                     are left out and the pools start empty",
                    out.display(),
                    got.trim(),
                    want
                );
                false
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let any = [replay_path(out, Team::Uav), replay_path(out, Team::Ugv)]
                    .iter()
                    .any(|p| p.exists());
                if any {
                    tracing::warn!(
                        "replay: {} is missing (pools of an older build): taking the pools \
                         without knowing which checkpoint they were written with",
                        path.display()
                    );
                }
                true
            }
            Err(e) => {
                tracing::warn!(
                    "replay: reading {}: {e}: the pools start empty",
                    path.display()
                );
                false
            }
        }
    }

    /// Writes both replay pools to `out` for the next resume; a failure is logged, not fatal.
    fn save_replays(&self, out: &std::path::Path) {
        // First the stamp goes: pools half written are never taken for this checkpoint's.
        let stamp = out.join(REPLAY_STAMP);
        if let Err(e) = std::fs::remove_file(&stamp)
            && e.kind() != std::io::ErrorKind::NotFound
        {
            tracing::warn!("replay: not saved: removing {}: {e}", stamp.display());
            return;
        }
        let mut all = true;
        let pools = [
            ("UAV", replay_path(out, Team::Uav), Some(&self.uav_replay)),
            ("UGV", replay_path(out, Team::Ugv), Some(&self.ugv_replay)),
            ("volition-pool", vsbp_path(out), self.vsbp.as_ref()),
        ];
        for (team, path, pool) in pools {
            let Some(pool) = pool else { continue };
            let t0 = Instant::now();
            match pool.save(&path) {
                Ok(n) => tracing::info!(
                    "replay: wrote {n} {team} steps to {} in {:.1} s",
                    path.display(),
                    t0.elapsed().as_secs_f64()
                ),
                Err(e) => {
                    all = false;
                    tracing::warn!("replay: not saved: {e}")
                }
            }
        }
        if all && let Err(e) = std::fs::write(&stamp, replay_stamp(&self.counters) + "\n") {
            tracing::warn!("replay: writing {}: {e}", stamp.display());
        }
    }

    /// Whether `team` is owed an update by the rate limiter.
    fn owed(&self, cfg: &LearnerConfig, team: Team) -> bool {
        if team == Team::Uav && cfg.freeze_uavs {
            return false;
        }
        let c = &self.counters;
        let (steps, updates, replay) = match team {
            Team::Uav => (c.uav_steps, c.uav_updates, &self.uav_replay),
            Team::Ugv => (c.ugv_steps, c.ugv_updates, &self.ugv_replay),
        };
        replay.len() >= cfg.warmup_steps
            && ((steps as f64 * cfg.updates_per_step_of(team)) as u64) > updates
    }

    /// One update of each team that is owed one. The two teams' updates are independent:
    /// when both are owed they run on two threads (each is deterministic, so the result is
    /// the sequential one).
    pub fn step(&mut self, cfg: &LearnerConfig) -> Stepped {
        let (u, g) = (self.owed(cfg, Team::Uav), self.owed(cfg, Team::Ugv));
        if u {
            // A share from the volition pool once it holds a minibatch.
            let b = cfg.batch;
            let from_vsbp = match &self.vsbp {
                Some(v) if v.len() >= b => ((b as f64 * cfg.vsbp.share).round() as usize).min(b),
                _ => 0,
            };
            if from_vsbp < b {
                self.uav_replay
                    .sample_part(b, 0..b - from_vsbp, &mut self.mb_uav);
            }
            if let Some(v) = &mut self.vsbp
                && from_vsbp > 0
            {
                v.sample_part(b, b - from_vsbp..b, &mut self.mb_uav);
            }
        }
        if g {
            self.ugv_replay.sample(cfg.batch, &mut self.mb_ugv);
        }
        let (uav, ugv) = (&mut self.uav, &mut self.ugv);
        let (mb_u, mb_g) = (&self.mb_uav, &self.mb_ugv);
        let s = match (u, g) {
            (true, true) => {
                let (a, b) = rayon::join(|| uav.update(mb_u), || ugv.update(mb_g));
                Stepped {
                    uav: Some(a),
                    ugv: Some(b),
                }
            }
            (true, false) => Stepped {
                uav: Some(uav.update(mb_u)),
                ugv: None,
            },
            (false, true) => Stepped {
                uav: None,
                ugv: Some(ugv.update(mb_g)),
            },
            (false, false) => Stepped::default(),
        };
        if s.uav.is_some() {
            self.counters.uav_updates += 1;
            // FRE-CI: the volition pool refilled by periodic sampling of the replay pool.
            if let Some(v) = &mut self.vsbp
                && self.vsbp_refilled
                && self.counters.uav_updates % cfg.vsbp.refill_every == 0
            {
                v.refill_from(&mut self.uav_replay, cfg.vsbp.refill);
            }
        }
        if s.ugv.is_some() {
            self.counters.ugv_updates += 1;
        }
        s
    }

    /// Inserts a batch into its team's replay pool.
    pub fn insert(&mut self, b: &TransitionBatch) {
        let pool = match b.team {
            Team::Uav => &mut self.uav_replay,
            Team::Ugv => &mut self.ugv_replay,
        };
        let c = &mut self.counters;
        match pool.insert_decoded(b) {
            Ok(n) => {
                // The steps taken under a commander's intention also go to the volition pool.
                if let (Team::Uav, Some(v), false) = (b.team, &mut self.vsbp, self.vsbp_refilled)
                    && let Err(e) = v.insert_where(b, |s| {
                        matches!(
                            b.volition.get(s),
                            Some(usg_bus_schema::Volition::Commanded { .. })
                        )
                    })
                {
                    tracing::warn!("volition pool: {e}");
                }
                c.batches += 1;
                match b.team {
                    Team::Uav => c.uav_steps += n as u64,
                    Team::Ugv => c.ugv_steps += n as u64,
                }
            }
            Err(e) => {
                c.rejected += 1;
                tracing::warn!("rejected a batch from actor {}: {e}", b.actor_id);
            }
        }
    }

    /// Everything a checkpoint holds.
    pub fn checkpoint(&self, opts: &LearnerOptions) -> Checkpoint {
        let team = |l: &TeamLearner| {
            let (tensors, opt_steps) = l.state();
            TeamState {
                spec: l.spec.clone(),
                tensors,
                opt_steps,
            }
        };
        Checkpoint {
            algo: opts.algo.name().into(),
            scenario: opts.scenario.name.clone(),
            seed: opts.seed,
            counters: self.counters.clone(),
            uav: team(&self.uav),
            ugv: team(&self.ugv),
            ugv_pool: self.pool.clone(),
            uav_pool: self.uav_pool.clone(),
            ci: self.ci.as_ref().map(|c| c.state()),
        }
    }
}

/// A key → message map served by a queryable: a query gets every held message whose key
/// it matches.
type Served = Arc<Mutex<BTreeMap<String, Vec<u8>>>>;

/// What the learner sends: publications, and the queryables that answer joiners.
pub struct Outlet<'a> {
    session: &'a zenoh::Session,
    keys: Keys,
    /// This start of the learner ([`bus::Flow::incarnation`]) and its scenario's
    /// fingerprint, stamped on every weights message it sends.
    pub incarnation: u64,
    pub scenario: String,
    /// Weights go out with congestion control Block rather than Drop: in lockstep an
    /// actor waits for one exact version, so none may be lost.
    pub reliable_weights: bool,
    weights: Served,
    /// Each team's pool snapshots, by [`Team::index`].
    snapshots: [Served; 2],
    _queryables: Vec<zenoh::query::Queryable<()>>,
}

impl<'a> Outlet<'a> {
    pub fn declare(
        session: &'a zenoh::Session,
        keys: &Keys,
        incarnation: u64,
        scenario: String,
    ) -> anyhow::Result<Outlet<'a>> {
        let weights: Served = Arc::default();
        let snapshots: [Served; 2] = Default::default();
        let mut q = Vec::new();
        for (key, served, what) in [
            (keys.all_weights(), &weights, "weights"),
            (keys.ci_weights(), &weights, "μ_CI weights"),
            (
                keys.all_pool_weights(Team::Uav),
                &snapshots[0],
                "UAV pool snapshots",
            ),
            (
                keys.all_pool_weights(Team::Ugv),
                &snapshots[1],
                "UGV pool snapshots",
            ),
        ] {
            let served = served.clone();
            q.push(
                session
                    .declare_queryable(key)
                    .callback(move |query| {
                        let held = served.lock().unwrap_or_else(|p| p.into_inner()).clone();
                        for (key, bytes) in held {
                            let Ok(ke) = zenoh::key_expr::KeyExpr::try_from(key) else {
                                continue;
                            };
                            if query.key_expr().intersects(&ke)
                                && let Err(e) = query.reply(ke, bytes).wait()
                            {
                                tracing::warn!("answering a query: {e}");
                            }
                        }
                    })
                    .wait()
                    .map_err(|e| anyhow::anyhow!("declaring the {what} queryable: {e}"))?,
            );
        }
        Ok(Outlet {
            session,
            keys: keys.clone(),
            incarnation,
            scenario,
            reliable_weights: false,
            weights,
            snapshots,
            _queryables: q,
        })
    }

    /// Publishes without waiting on a congested subscriber: everything the learner sends
    /// along the way is superseded by its next publication (weights by the next version,
    /// which a joiner can also query), so one stuck peer (a stopped actor, a slow link)
    /// costs that peer messages, not the learner its loop.
    fn put(&self, key: String, bytes: Vec<u8>) {
        self.put_with(key, bytes, zenoh::qos::CongestionControl::Drop);
    }

    fn put_with(&self, key: String, bytes: Vec<u8>, cc: zenoh::qos::CongestionControl) {
        if let Err(e) = self.session.put(&key, bytes).congestion_control(cc).wait() {
            tracing::warn!("publishing on {key}: {e}");
        }
    }

    /// Publishes both teams' actors as weights `version` (and μ_CI, where the algorithm
    /// has it), and serves them to joiners.
    pub fn weights(&self, l: &Learners, version: u64) {
        let mut all = vec![
            (
                self.keys.weights(Team::Uav),
                l.uav.weights(Team::Uav, version),
            ),
            (
                self.keys.weights(Team::Ugv),
                l.ugv.weights(Team::Ugv, version),
            ),
        ];
        if let Some(ci) = &l.ci {
            all.push((self.keys.ci_weights(), ci.weights(version)));
        }
        let cc = if self.reliable_weights {
            zenoh::qos::CongestionControl::Block
        } else {
            zenoh::qos::CongestionControl::Drop
        };
        for (key, w) in all {
            let bytes = bus::encode_bulk(&bus::Bulk::Weights(self.stamp(w)));
            self.weights
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .insert(key.clone(), bytes.clone());
            self.put_with(key, bytes, cc);
        }
    }

    /// Serves exactly the pool's snapshots, and publishes its membership.
    pub fn pool(&self, pool: &OpponentPool) {
        {
            let mut s = self.snapshots[pool.team.index()]
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            s.retain(|k, _| {
                k.rsplit('/')
                    .next()
                    .and_then(|id| id.parse().ok())
                    .is_some_and(|id| pool.get(id).is_some())
            });
            for m in &pool.members {
                s.entry(self.keys.pool_weights(pool.team, m.updates))
                    .or_insert_with(|| {
                        bus::encode_bulk(&bus::Bulk::Weights(self.stamp(m.weights.clone())))
                    });
            }
        }
        self.put(self.keys.pool(pool.team), bus::encode_json(&pool.message()));
    }

    /// [`pool`](Self::pool) for both teams' pools.
    pub fn pools(&self, l: &Learners) {
        self.pool(&l.pool);
        self.pool(&l.uav_pool);
    }

    /// Weights as this learner sends them: with its incarnation and scenario.
    fn stamp(&self, w: bus::Weights) -> bus::Weights {
        bus::Weights {
            incarnation: self.incarnation,
            scenario: self.scenario.clone(),
            ..w
        }
    }

    pub fn metrics(&self, m: &Metrics) {
        self.put(self.keys.metrics(Role::Learner, 0), bus::encode_json(m));
    }

    /// The flow control: each actor's credit, the queue fill and the episodes.
    pub fn flow(&self, inlet: &Inlet, episodes: u64) {
        let f = bus::Flow {
            schema_version: SCHEMA_VERSION,
            incarnation: self.incarnation,
            queue_fill: inlet.fill().clamp(0.0, 1.0),
            episodes,
            window: inlet.window(),
            settled: inlet.settled(),
        };
        self.put(self.keys.flow(), bus::encode_json(&f));
    }

    /// The learner's status. The last one (`stopped`, `finished`) waits out congestion:
    /// actors act on it, and nothing supersedes it.
    pub fn status(&self, state: RoleState, detail: String) {
        let s = Status {
            schema_version: SCHEMA_VERSION,
            role: Role::Learner,
            id: 0,
            state,
            detail,
        };
        let cc = match state {
            RoleState::Stopped | RoleState::Finished => zenoh::qos::CongestionControl::Block,
            _ => zenoh::qos::CongestionControl::Drop,
        };
        self.put_with(self.keys.status(Role::Learner, 0), bus::encode_json(&s), cc);
    }
}

/// The inlet's subscriptions: both teams' transitions and the actors' episode reports.
fn subscribe(
    session: &zenoh::Session,
    keys: &Keys,
    inlet: &Arc<Inlet>,
) -> anyhow::Result<Vec<zenoh::pubsub::Subscriber<()>>> {
    let mut subs = Vec::new();
    for team in [Team::Uav, Team::Ugv] {
        let (inlet, k) = (inlet.clone(), keys.clone());
        subs.push(
            session
                .declare_subscriber(keys.all_transitions(team))
                .callback(move |s| {
                    let from = k.actor_of(s.key_expr().as_str());
                    let speaker = s.attachment().map(|a| a.to_bytes());
                    let speaker = bus::speaker_of(speaker.as_deref());
                    inlet.on_transitions_from(team, from, speaker, &s.payload().to_bytes())
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("subscribing to transitions: {e}"))?,
        );
    }
    let (i, k) = (inlet.clone(), keys.clone());
    subs.push(
        session
            .declare_subscriber(keys.role_metrics(Role::Actor))
            .callback(move |s| {
                i.on_actor_metrics(k.actor_of(s.key_expr().as_str()), &s.payload().to_bytes())
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to actor metrics: {e}"))?,
    );
    let (i, k) = (inlet.clone(), keys.clone());
    subs.push(
        session
            .declare_subscriber(keys.all_ci_records())
            .callback(move |s| {
                i.on_ci_records(k.actor_of(s.key_expr().as_str()), &s.payload().to_bytes())
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to CI records: {e}"))?,
    );
    let (i, k) = (inlet.clone(), keys.clone());
    subs.push(
        session
            .liveliness()
            .declare_subscriber(keys.role_alive(Role::Actor))
            .history(true)
            .callback(move |s| {
                if let Some(id) = k.alive_id(Role::Actor, s.key_expr().as_str()) {
                    i.on_actor_alive(id, s.kind() == zenoh::sample::SampleKind::Put);
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to the actors' liveliness: {e}"))?,
    );
    Ok(subs)
}

/// Runs the learner on `session` until `shutdown` is set or the episode budget is met.
pub fn run(
    session: &zenoh::Session,
    opts: LearnerOptions,
    shutdown: Shutdown,
    progress: Option<Progress>,
) -> anyhow::Result<LearnerSummary> {
    opts.config.validate().map_err(anyhow::Error::msg)?;
    let keys = Keys::new(&opts.run).map_err(anyhow::Error::msg)?;
    let _held = hold_run_folder(&opts.out)?;
    let (l, resumed) = Learners::restore_or_new(&opts)?;
    let shape = |r: &Replay| (r.n, r.obs_dim, r.act_dim);
    let p = Some(plausible(&opts.scenario));
    let bounds = inlet::Bounds {
        plausible: [p, p],
        episode_steps: Some(opts.scenario.episode.steps),
        max_queue_bytes: None,
    };
    let (inlet, rx) = Inlet::bounded(
        opts.config.queue_batches,
        [shape(&l.uav_replay), shape(&l.ugv_replay)],
        bounds,
    );
    let subs = subscribe(session, &keys, &inlet)?;
    let _token = session
        .liveliness()
        .declare_token(keys.alive(Role::Learner, 0))
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the learner's liveliness token: {e}"))?;
    let mut svc = Service::start(session, &keys, &opts, l, inlet)?;
    let mut finished = false;
    let mut in_order = opts.lockstep.map(|ls| InOrder::new(ls, &opts));
    loop {
        if shutdown.is_set() {
            break;
        }
        if opts
            .free_budget()
            .is_some_and(|n| svc.l.counters.episodes >= n)
        {
            finished = true;
            break;
        }
        let turn = Instant::now();
        let s = svc.l.step(&opts.config);
        let r = svc.after_step(&s);
        svc.survive("the update's chores", r);
        svc.turns.note(Chore::Update, turn);
        let t = Instant::now();
        if let Some(v) = svc.evals.poll() {
            let r = svc.record_eval(v);
            svc.survive("recording a validation", r);
        }
        svc.turns.note(Chore::Eval, t);
        if s.uav.is_none() && s.ugv.is_none() {
            // Nothing owed: take what comes next.
            let took = match &mut in_order {
                Some(o) => svc.take_in_order(o, &rx),
                None => svc.take_next(&rx),
            };
            match took {
                Took::Went => {}
                Took::Finished => {
                    finished = true;
                    break;
                }
                Took::Disconnected => break,
            }
        }
        let t = Instant::now();
        let r = svc.log_episodes();
        svc.survive("logging episodes", r);
        svc.turns.note(Chore::Episodes, t);
        let t = Instant::now();
        let r = svc.ci_tick();
        svc.survive("the interaction strategy's chores", r);
        svc.turns.note(Chore::Ci, t);
        let r = svc.bus_tick(progress.as_ref());
        svc.survive("the bus chores", r);
        svc.turns.note(Chore::Turn, turn);
    }
    let summary = svc.finish(resumed, progress.as_ref(), finished)?;
    drop(subs);
    Ok(summary)
}

/// What a turn's taking of batches came to.
enum Took {
    Went,
    /// Lockstep: the run's steps are all taken and trained on.
    Finished,
    /// Every sender of the queue is gone.
    Disconnected,
}

/// The learner's side of lockstep between turns: the batches held for their position,
/// whether the position taken last still has its weights to publish (once its updates
/// are done), when a position was last taken, and the UAV steps the run ends at.
struct InOrder {
    order: Reorder,
    publish_due: bool,
    last_taken: Instant,
    target_steps: Option<u64>,
}

impl InOrder {
    fn new(ls: bus::Lockstep, opts: &LearnerOptions) -> InOrder {
        InOrder {
            order: Reorder::new(ls),
            publish_due: false,
            last_taken: Instant::now(),
            target_steps: opts
                .episodes
                .map(|n| n.saturating_mul(opts.scenario.episode.steps as u64)),
        }
    }
}

/// One learner run between its loop's turns: the learners, what it sends and records, and
/// the clocks of its periodic work. [`run`] is the loop; each method is one of its chores.
struct Service<'a> {
    opts: &'a LearnerOptions,
    l: Learners,
    inlet: Arc<Inlet>,
    out: Outlet<'a>,
    tb: EventWriter,
    log: EpisodeLog,
    evals: Evals,
    /// Update diagnostics since the last write, by [`Team::index`].
    acc: [Acc; 2],
    /// The policy lag of the batches taken and the queue fill, over the run.
    pace: Pace,
    /// The last value of every diagnostic written.
    diagnostics: BTreeMap<String, f64>,
    ckpt_path: PathBuf,
    started: Instant,
    steps_at_start: u64,
    last_bus_metrics: Instant,
    /// When the metrics (for people watching) last went out: at most every 100 ms.
    last_metrics: Instant,
    last_tb_bus: Instant,
    published_fill: f64,
    /// Batches taken from the queue since the last flow message.
    taken_since_flow: u64,
    /// UAV steps taken under a commander's intention, since this process started.
    commanded_steps: u64,
    /// The longest turn of the loop, and of each of its chores, since the last second's
    /// TensorBoard write (`learner/longest_*_ms`): a loop that stalls leaves the actors'
    /// flow control blind, and the queue overflows.
    turns: Turns,
    /// Chores of the loop that failed (a write to a full disk, a checkpoint that could
    /// not be saved): counted and logged, and the loop goes on.
    chore_failures: crate::failures::Failures,
    /// Optimiser steps left out for a non-finite loss or gradient
    /// ([`UpdateStats::nonfinite_skipped`]).
    nonfinite: crate::failures::Failures,
}

/// The loop's chores, timed for [`Turns`].
#[derive(Clone, Copy)]
enum Chore {
    Turn,
    Update,
    Eval,
    Episodes,
    Ci,
}

#[derive(Default)]
struct Turns {
    longest_ms: [f64; 5],
}

impl Turns {
    const NAMES: [&'static str; 5] = ["turn", "update", "eval", "episodes", "ci"];

    fn note(&mut self, c: Chore, since: Instant) {
        let ms = since.elapsed().as_secs_f64() * 1e3;
        let slot = &mut self.longest_ms[c as usize];
        *slot = slot.max(ms);
    }

    /// The longest of each since the last call, and a fresh start.
    fn take(&mut self) -> [f64; 5] {
        std::mem::take(&mut self.longest_ms)
    }
}

impl<'a> Service<'a> {
    /// Counts and logs a chore that failed; training goes on (the first failure and then
    /// every power of two are logged, so a full disk does not flood the log).
    fn survive(&mut self, what: &str, r: anyhow::Result<()>) {
        if let Err(e) = r
            && let Some(n) = self.chore_failures.count()
        {
            tracing::error!("{what} failed ({n} failures so far), training goes on: {e:#}");
        }
    }

    /// Every failed write and chore so far: the loop's, TensorBoard's and the episode log's.
    fn failures(&self) -> u64 {
        self.chore_failures.get() + self.tb.failures() + self.log.failures()
    }

    /// Opens the run's records and outlet, and announces the current weights and pools.
    fn start(
        session: &'a zenoh::Session,
        keys: &Keys,
        opts: &'a LearnerOptions,
        mut l: Learners,
        inlet: Arc<Inlet>,
    ) -> anyhow::Result<Service<'a>> {
        let tb =
            EventWriter::create(&opts.out.join("tb")).context("creating the TensorBoard log")?;
        let log = EpisodeLog::open(&opts.out.join("episodes.csv"))?;
        let evals = Evals::open(&opts.out)?;
        let mut out = Outlet::declare(
            session,
            keys,
            next_incarnation(&opts.out)?,
            bus::scenario_fingerprint(&opts.scenario.name, &opts.scenario),
        )?;
        if let Some(ls) = opts.lockstep {
            ls.validate().map_err(anyhow::Error::msg)?;
            // The schedule's versions count positions of this incarnation from 1.
            l.counters.version = 1;
            out.reliable_weights = true;
        }
        out.weights(&l, l.counters.version);
        out.pools(&l);
        out.flow(&inlet, l.counters.episodes);
        out.status(
            RoleState::Running,
            format!(
                "{} vs {} on `{}`, weights v{}",
                opts.algo, l.ugv.spec.algo, opts.scenario.name, l.counters.version
            ),
        );
        let long_ago = Instant::now() - Duration::from_secs(1);
        let mut pace = Pace::default();
        pace.published(l.counters.version, l.counters.uav_updates);
        Ok(Service {
            opts,
            steps_at_start: l.counters.uav_steps,
            l,
            inlet,
            out,
            tb,
            log,
            evals,
            acc: Default::default(),
            pace,
            diagnostics: BTreeMap::new(),
            ckpt_path: opts.out.join(FILE_NAME),
            started: Instant::now(),
            last_bus_metrics: long_ago,
            last_metrics: long_ago,
            chore_failures: Default::default(),
            nonfinite: Default::default(),
            last_tb_bus: long_ago,
            published_fill: 0.0,
            taken_since_flow: 0,
            commanded_steps: 0,
            turns: Turns::default(),
        })
    }

    /// Writes a checkpoint to `path`, with the inlet's counters brought up to date.
    fn save(&mut self, path: &std::path::Path) -> anyhow::Result<()> {
        self.inlet.sync(&mut self.l.counters);
        self.l
            .checkpoint(self.opts)
            .save(path)
            .map_err(anyhow::Error::msg)
    }

    /// The updates the run's schedule (validation, checkpoints, diagnostics) counts: the
    /// UAVs', or the UGVs' where the UAVs are frozen (`freeze_uavs`).
    fn lead_updates(&self) -> u64 {
        if self.opts.config.freeze_uavs {
            self.l.counters.ugv_updates
        } else {
            self.l.counters.uav_updates
        }
    }

    /// Starts a validation of the current policies in the background; records the one it
    /// replaces if that had not been recorded yet.
    fn start_eval(&mut self) -> anyhow::Result<()> {
        self.inlet.sync(&mut self.l.counters);
        let job = EvalJob::start(
            &self.opts.scenario,
            (self.opts.config.eval_episodes, self.opts.config.eval_seed),
            self.lead_updates(),
            &self.l.counters,
            &self.l.uav,
            &self.l.ugv,
            self.l.checkpoint(self.opts),
        )?;
        if let Some(v) = self.evals.replace(job) {
            self.record_eval(v)?;
        }
        Ok(())
    }

    fn record_eval(&mut self, v: Finished) -> anyhow::Result<()> {
        self.evals.record(v, &mut self.tb, &mut self.diagnostics)
    }

    /// The next batch off the queue, waiting up to 20 ms; Err where every sender is gone.
    fn receive(&mut self, rx: &Receiver<TransitionBatch>) -> Result<Option<TransitionBatch>, ()> {
        match rx.recv_timeout(Duration::from_millis(20)) {
            Ok(b) => {
                self.took(&b);
                Ok(Some(b))
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => Ok(None),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => Err(()),
        }
    }

    /// Batch `b` is off the queue: its actor's credit is settled.
    fn took(&mut self, b: &TransitionBatch) {
        self.inlet.took(b);
        self.taken_since_flow += 1;
    }

    /// Takes the next batch as it comes, and then what else is queued until an update is
    /// owed (at most a queue's worth): a turn's chores are paid once for all of them.
    fn take_next(&mut self, rx: &Receiver<TransitionBatch>) -> Took {
        let b = match self.receive(rx) {
            Ok(Some(b)) => b,
            Ok(None) => return Took::Went,
            Err(()) => return Took::Disconnected,
        };
        self.insert(&b);
        let cfg = &self.opts.config;
        for _ in 1..cfg.queue_batches {
            if self.l.owed(cfg, Team::Uav) || self.l.owed(cfg, Team::Ugv) {
                break;
            }
            let Ok(b) = rx.try_recv() else { break };
            self.took(&b);
            self.insert(&b);
        }
        Took::Went
    }

    /// Inserts batch `b`, taken now, into its replay pool, its policy lag noted.
    fn insert(&mut self, b: &TransitionBatch) {
        self.note_pace(b);
        self.l.insert(b);
    }

    /// Lockstep, with nothing owed: the position taken last is trained on, so its weights
    /// go out; then the next position is taken once all of its round is here, or what
    /// arrived is held for its position.
    fn take_in_order(&mut self, o: &mut InOrder, rx: &Receiver<TransitionBatch>) -> Took {
        if std::mem::take(&mut o.publish_due) {
            let c = &mut self.l.counters;
            c.version += 1;
            self.pace.published(c.version, c.uav_updates);
            self.out.weights(&self.l, self.l.counters.version);
        }
        if o.target_steps
            .is_some_and(|t| self.l.counters.uav_steps >= t)
        {
            return Took::Finished;
        }
        if let Some(pair) = o.order.pop() {
            for b in &pair {
                self.insert(b);
            }
            o.publish_due = true;
            o.last_taken = Instant::now();
            return Took::Went;
        }
        if o.last_taken.elapsed() > LOCKSTEP_PATIENCE {
            // Every actor of the schedule takes part: one that is gone holds the run.
            let (round, missing) = o.order.waiting_for();
            tracing::warn!(
                "lockstep: waiting {:.0} s for round {round} of actor(s) {missing:?} \
                 (every actor of the schedule must take part)",
                o.last_taken.elapsed().as_secs_f64()
            );
            o.last_taken = Instant::now();
            return Took::Went;
        }
        match self.receive(rx) {
            Ok(Some(b)) => {
                let (actor, seq) = (b.actor_id, b.seq);
                if let Err(e) = o.order.push(b) {
                    self.l.counters.rejected += 1;
                    tracing::warn!("rejected a batch from actor {actor} (seq {seq}): {e}");
                }
                Took::Went
            }
            Ok(None) => Took::Went,
            Err(()) => Took::Disconnected,
        }
    }

    /// Counts the optimiser steps an update left out for a non-finite loss or gradient,
    /// and says so (log and status) at the 1st, 2nd, 4th, … of them.
    fn note_nonfinite(&mut self, s: &Stepped) {
        for (team, st) in [("UAV", &s.uav), ("UGV", &s.ugv)] {
            let Some(st) = st else { continue };
            for _ in 0..st.nonfinite_skipped {
                if let Some(n) = self.nonfinite.count() {
                    let why = format!(
                        "{n} optimiser steps left out so far: a non-finite loss or gradient \
                         ({team} team, the last at {} UAV updates); the networks keep their \
                         last finite parameters",
                        self.l.counters.uav_updates
                    );
                    tracing::error!("{why}");
                    self.out.status(RoleState::Running, why);
                }
            }
        }
    }

    /// Notes the policy lag of batch `b`, taken now from the queue ([`crate::pace`]).
    fn note_pace(&mut self, b: &TransitionBatch) {
        let c = &self.l.counters;
        let every = self.opts.config.publish_every;
        let lag = self
            .pace
            .lag_of(c.uav_updates, c.version, b.policy_version, every);
        self.acc[b.team.index()].put("policy_lag_updates", lag as f32);
        self.pace.batch(b.team, lag, self.inlet.fill());
    }

    /// The periodic work that follows an update: pool snapshots of either team, and after
    /// a UAV update the weights (`publish_every`), diagnostics (`metrics_every`),
    /// snapshots, the checkpoint and validation.
    fn after_step(&mut self, s: &Stepped) -> anyhow::Result<()> {
        self.note_nonfinite(s);
        let cfg = &self.opts.config;
        let l = &mut self.l;
        if let Some(s) = &s.ugv {
            self.acc[1].add(s, l.ugv_replay.last_sample_age(), false);
            if l.pool.due(l.counters.ugv_updates) {
                let w = l.ugv.weights(Team::Ugv, 0);
                l.pool.add(l.counters.ugv_updates, w);
                self.out.pool(&l.pool);
            }
        }
        if let Some(s) = &s.uav {
            self.acc[0].add(s, l.uav_replay.last_sample_age(), l.uav.spec.pd_critic);
            let u = l.counters.uav_updates;
            if l.uav_pool.due(u) {
                let w = l.uav.weights(Team::Uav, 0);
                l.uav_pool.add(u, w);
                self.out.pool(&l.uav_pool);
            }
        }
        // The rest follows the team that trains: the UAVs, or the UGVs where they are frozen.
        let (stepped, u) = if cfg.freeze_uavs {
            (s.ugv.is_some(), l.counters.ugv_updates)
        } else {
            (s.uav.is_some(), l.counters.uav_updates)
        };
        if !stepped {
            return Ok(());
        }
        if self.opts.lockstep.is_none() && u % cfg.publish_every == 0 {
            l.counters.version += 1;
            self.pace.published(l.counters.version, u);
            self.out.weights(l, l.counters.version);
        }
        if u % cfg.metrics_every == 0 {
            self.write_diagnostics(u)?;
        }
        if cfg.snapshot_every > 0 && u % cfg.snapshot_every == 0 {
            let snap = self
                .opts
                .out
                .join("snapshots")
                .join(format!("ckpt-{u:08}.usgc"));
            self.save(&snap)?;
        }
        if u % cfg.checkpoint_every == 0 {
            self.log.flush();
            let path = self.ckpt_path.clone();
            self.save(&path)?;
        }
        if cfg.eval_every > 0 && u % cfg.eval_every == 0 {
            self.start_eval()?;
        }
        Ok(())
    }

    /// The update diagnostics' means since the last write, the throughput and the pools'
    /// sizes, to TensorBoard at UAV update `u`.
    fn write_diagnostics(&mut self, u: u64) -> anyhow::Result<()> {
        for (k, name) in [(0, "uav"), (1, "ugv")] {
            for (key, v) in self.acc[k].take() {
                let tag = format!("{name}/{key}");
                self.tb.scalar(&tag, u, v as f32);
                self.diagnostics.insert(tag, v);
            }
        }
        let secs = self.started.elapsed().as_secs_f64().max(1e-9);
        let rate = (self.l.counters.uav_steps - self.steps_at_start) as f64 / secs;
        self.tb.scalar("throughput/env_steps_per_s", u, rate as f32);
        self.tb
            .scalar("pace/queue_fill", u, self.inlet.fill() as f32);
        let pools = [
            ("pool/ugv_snapshots", &self.l.pool),
            ("pool/uav_snapshots", &self.l.uav_pool),
        ];
        for (tag, p) in pools {
            self.tb.scalar(tag, u, p.members.len() as f32);
        }
        self.tb.flush();
        Ok(())
    }

    /// Counts and logs the episodes the actors reported since the last call. A free-running
    /// run ends at its episode budget: reports that arrive in the same turn beyond it (from
    /// the other actors, still playing when the budget was met) are not counted, so that the
    /// log and the checkpoint hold the budget's episodes, not however many were in flight.
    fn log_episodes(&mut self) -> anyhow::Result<()> {
        let steps = self.opts.scenario.episode.steps.max(1) as f64;
        let budget = self.opts.free_budget().unwrap_or(u64::MAX);
        for m in self.inlet.take_episodes() {
            if self.l.counters.episodes >= budget {
                break;
            }
            self.l.counters.episodes += 1;
            self.log.record(&mut self.tb, self.l.counters.episodes, &m);
            if let (Some(ci), Some(r)) = (&mut self.l.ci, m.episode_reward()) {
                ci.observe_episode(r / steps);
            }
        }
        Ok(())
    }

    /// The CI records that arrived join D_CI, with their R_CI to TensorBoard (`ci/*`), and
    /// μ_CI takes one of the updates they made due. One a turn: the records of a whole
    /// episode arrive at once, and taking all their updates in one turn stalled the loop
    /// for 110–120 ms at a time, long enough for the actors, blind to the queue meanwhile,
    /// to overflow it (10–23% of a CI run's steps were dropped).
    fn ci_tick(&mut self) -> anyhow::Result<()> {
        // Taken either way: a learner without CI drops what fixed-schedule actors send.
        let records = self.inlet.take_ci_records();
        let Some(ci) = &mut self.l.ci else {
            return Ok(());
        };
        let u = self.l.counters.uav_updates;
        if let Some(s) = ci.update_at_most(1) {
            self.tb.scalar("ci/mu_loss", u, s.loss);
            self.tb.scalar("ci/mu_value", u, s.value_mean);
            self.diagnostics.insert("ci/mu_loss".into(), s.loss as f64);
        }
        if records.is_empty() {
            return Ok(());
        }
        let n = records.len() as f64;
        let (mut sums, mut answered, mut explored) = ([0.0f64; 6], 0.0, 0.0);
        for r in &records {
            let w = ci.add(r);
            for (s, v) in sums
                .iter_mut()
                .zip([w.r_ci, w.r_in, w.r_st, w.b_k, w.e_v, w.e_e])
            {
                *s += v;
            }
            answered += r.answered as u8 as f64;
            explored += r.explored as u8 as f64;
        }
        for (name, s) in ["r_ci", "r_in", "r_st", "b_k", "e_v_m", "e_e"]
            .iter()
            .zip(sums)
        {
            self.tb.scalar(&format!("ci/{name}"), u, (s / n) as f32);
        }
        self.tb
            .scalar("ci/answered_fraction", u, (answered / n) as f32);
        self.tb
            .scalar("ci/explored_fraction", u, (explored / n) as f32);
        self.tb.scalar("ci/interactions", u, ci.interactions as f32);
        self.tb.scalar("ci/records", u, ci.records as f32);
        self.diagnostics
            .insert("ci/interactions".into(), ci.interactions as f64);
        Ok(())
    }

    /// The flow control ([`bus::Flow`]) on the bus every 100 ms, every 5 ms while either the
    /// queue or the fill last published is high, so that paused actors hear promptly that
    /// it has drained; the metrics every 100 ms.
    /// Once a second, the bus counters, the pools and the draws go to TensorBoard.
    fn bus_tick(&mut self, progress: Option<&Progress>) -> anyhow::Result<()> {
        let fill = self.inlet.fill();
        let every = if fill > 0.2 || self.published_fill > 0.2 {
            5
        } else {
            100
        };
        // Credit goes back as soon as a quarter of an actor's window is settled, not on the
        // clock alone: a fast actor would otherwise wait out the period with its window spent.
        let credit_due = self.taken_since_flow >= (self.inlet.window() as u64 / 4).max(1);
        if !credit_due && self.last_bus_metrics.elapsed() < Duration::from_millis(every) {
            return Ok(());
        }
        self.last_bus_metrics = Instant::now();
        self.taken_since_flow = 0;
        self.inlet.sync(&mut self.l.counters);
        self.out.flow(&self.inlet, self.l.counters.episodes);
        self.published_fill = fill;
        let publish = self.last_metrics.elapsed() >= Duration::from_millis(100);
        let write = self.last_tb_bus.elapsed() >= Duration::from_secs(1);
        // Built only when it goes somewhere: this runs every 5 ms while the queue is high.
        let m = (publish || write).then(|| self.metrics(fill));
        if let (true, Some(m)) = (publish, &m) {
            self.last_metrics = Instant::now();
            self.out.metrics(m);
        }
        if let (true, Some(m)) = (write, &m) {
            self.last_tb_bus = Instant::now();
            let u = self.l.counters.uav_updates;
            for (k, v) in &m.values {
                if let Some(name) = k.strip_prefix("bus_") {
                    self.tb.scalar(&format!("bus/{name}"), u, *v as f32);
                }
            }
            for (k, n) in ["scripted", "past", "current", "past_uavs"]
                .iter()
                .zip(self.log.draws)
            {
                self.tb.scalar(&format!("pool/draws_{k}"), u, n as f32);
            }
            let (steps, commanded) = self.inlet.take_volition();
            self.commanded_steps += commanded;
            self.tb
                .scalar("volition/commanded_steps", u, self.commanded_steps as f32);
            if steps > 0 {
                let f = commanded as f32 / steps as f32;
                self.tb.scalar("volition/commanded_fraction", u, f);
            }
            if let Some(v) = &self.l.vsbp {
                self.tb.scalar("volition/vsbp_steps", u, v.len() as f32);
            }
            for (name, ms) in Turns::NAMES.iter().zip(self.turns.take()) {
                self.tb
                    .scalar(&format!("learner/longest_{name}_ms"), u, ms as f32);
            }
            self.out.pools(&self.l);
        }
        if let Some(p) = progress {
            p(&self.l.counters);
        }
        Ok(())
    }

    /// The learner's metrics now, with the queue at `fill`.
    fn metrics(&self, fill: f64) -> Metrics {
        learner_metrics(
            &self.l.counters,
            fill,
            self.started,
            self.steps_at_start,
            (
                self.inlet.actors_alive(),
                self.failures(),
                self.nonfinite.get(),
                self.inlet.implausible(),
                self.inlet.unearned(),
                self.inlet.duplicates(),
                self.inlet.over_share(),
            ),
        )
    }

    /// The final checkpoint (and the replay pools), a last validation, and a last word on
    /// the bus: `finished` where the run met its budget (the actors leave), `stopped`
    /// otherwise (they wait for a successor). Every step is tried whatever failed before
    /// it; a checkpoint that could not be saved is the error returned, after the status
    /// has said so.
    fn finish(
        mut self,
        resumed: bool,
        progress: Option<&Progress>,
        finished: bool,
    ) -> anyhow::Result<LearnerSummary> {
        self.log.flush();
        if self.opts.lockstep.is_some() {
            // In lockstep the run is counted in steps, and the reports of its last episodes
            // may still be on the way: the checkpoint counts the episodes its steps make,
            // so that it is the same whichever reports had arrived.
            let steps = self.opts.scenario.episode.steps.max(1) as u64;
            self.l.counters.episodes = self.l.counters.uav_steps / steps;
        }
        let path = self.ckpt_path.clone();
        let saved = self.save(&path);
        if self.opts.config.save_replay {
            self.l.save_replays(&self.opts.out);
        }
        if let Some(v) = self.evals.finish() {
            let r = self.record_eval(v);
            self.survive("recording the last validation", r);
        }
        let u = self.lead_updates();
        if self.opts.config.eval_every > 0 && u > 0 && self.evals.last_updates != Some(u) {
            let r = self.start_eval();
            self.survive("starting the last validation", r);
            if let Some(v) = self.evals.finish() {
                let r = self.record_eval(v);
                self.survive("recording the last validation", r);
            }
        }
        self.tb.flush();
        self.out.metrics(&self.metrics(0.0));
        self.out.flow(&self.inlet, self.l.counters.episodes);
        self.out.status(
            if finished {
                RoleState::Finished
            } else {
                RoleState::Stopped
            },
            match &saved {
                Ok(()) => format!(
                    "{} updates, {} episodes, checkpoint {}",
                    u,
                    self.l.counters.episodes,
                    self.ckpt_path.display()
                ),
                Err(e) => format!(
                    "{} updates, {} episodes, the last checkpoint FAILED: {e:#}",
                    u, self.l.counters.episodes
                ),
            },
        );
        if let Some(p) = progress {
            p(&self.l.counters);
        }
        saved.with_context(|| {
            format!(
                "the learner stopped after {u} updates without its last checkpoint ({})",
                self.ckpt_path.display()
            )
        })?;
        if self.failures() > 0 {
            tracing::warn!(
                "the learner survived {} failed writes or chores (learner_failures)",
                self.failures()
            );
        }
        let failures = self.failures();
        self.diagnostics.extend(self.pace.summary());
        Ok(LearnerSummary {
            counters: self.l.counters,
            resumed,
            failures,
            checkpoint: self.ckpt_path,
            diagnostics: self.diagnostics,
            best: self.evals.best(),
            best_both: self.evals.best_both(),
        })
    }
}

/// Where the volition share buffer pool is kept between runs: `OUT/replay-vsbp.bin`.
pub fn vsbp_path(out: &std::path::Path) -> PathBuf {
    out.join("replay-vsbp.bin")
}

/// Where a team's replay pool is kept between runs: `OUT/replay-uav.bin`, `replay-ugv.bin`.
pub fn replay_path(out: &std::path::Path, team: Team) -> PathBuf {
    out.join(match team {
        Team::Uav => "replay-uav.bin",
        Team::Ugv => "replay-ugv.bin",
    })
}

/// The file that names the checkpoint a run folder's replay pools were written with.
pub const REPLAY_STAMP: &str = "replay.stamp";

/// What [`REPLAY_STAMP`] holds for a checkpoint with counters `c`.
fn replay_stamp(c: &Counters) -> String {
    format!(
        "{} {} {} {}",
        c.uav_updates, c.ugv_updates, c.uav_steps, c.ugv_steps
    )
}

/// The file whose lock says a learner is at work in a run folder.
pub const LOCK_FILE: &str = "learner.lock";

/// Takes run folder `out` for this learner: an exclusive lock on `OUT/learner.lock`
/// (which then holds this process's id), held while the returned file is open and let go
/// by the system however the process ends, kill -9 included. A folder another learner
/// holds is refused, naming that learner's process: two learners on one folder would
/// write over each other's checkpoints.
pub fn hold_run_folder(out: &Path) -> anyhow::Result<std::fs::File> {
    use std::io::{Read, Seek, Write};
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let path = out.join(LOCK_FILE);
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    match f.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut pid = String::new();
            let _ = f.read_to_string(&mut pid);
            bail!(
                "another learner (process {}) is at work in {} (it holds {}): two learners \
                 on one folder would write over each other's checkpoints; stop that one, or \
                 give this one another --out",
                pid.trim(),
                out.display(),
                path.display()
            );
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("locking {}", path.display()));
        }
    }
    f.set_len(0)
        .and_then(|()| f.rewind())
        .and_then(|()| writeln!(f, "{}", std::process::id()))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(f)
}

/// Where a run folder keeps the last incarnation a learner of it took.
pub const INCARNATION_FILE: &str = "incarnation";

/// A fresh incarnation for a learner of run folder `out`: microseconds since the UNIX
/// epoch, but always above the last one a learner of this folder took (kept in
/// `OUT/incarnation`, written before anything is published), so that a successor whose
/// clock is behind its predecessor's still outranks it with the actors, who follow the
/// highest incarnation they hear. A file that does not read as a number is an error
/// naming it: guessing low would leave the actors deaf to this learner.
fn next_incarnation(out: &Path) -> anyhow::Result<u64> {
    let path = out.join(INCARNATION_FILE);
    let last = match std::fs::read_to_string(&path) {
        Ok(s) => s.trim().parse::<u64>().with_context(|| {
            format!(
                "{} does not hold an incarnation (a number): remove it if no actor heard \
                 this run's learners",
                path.display()
            )
        })?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64);
    let next = now.max(last.saturating_add(1)).max(1);
    let tmp = out.join(format!("{INCARNATION_FILE}.tmp"));
    std::fs::write(&tmp, format!("{next}\n"))
        .and_then(|()| std::fs::rename(&tmp, &path))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(next)
}

/// Steps in one transition batch at most: an actor's batch is `envs × flush_steps`
/// (default 4 × 50 = 200), and a batch of more is refused as implausible.
pub const MAX_BATCH_STEPS: u32 = 65_536;

/// The ranges of a plausible transition of `sc`'s game, for both teams: observations
/// (and the ALE channel after them) within [`usg_sim::OBS_BOUND`], actions within
/// [−1, 1], rewards within the reward terms' per-step bound
/// ([`usg_sim::config::RewardConfig::step_bound`]), each with a margin for rounding.
pub fn plausible(sc: &usg_sim::Scenario) -> bus::Plausible {
    let reward = sc.reward.step_bound(sc.uav.count);
    bus::Plausible {
        max_steps: MAX_BATCH_STEPS,
        obs: usg_sim::OBS_BOUND * (1.0 + 1e-4),
        act: 1.0 + 1e-6,
        reward: (reward * (1.0 + 1e-3) + 1e-3) as f32,
    }
}

/// The learner's metrics; `(actors_alive, failures, nonfinite, implausible, unearned,
/// duplicates)` from the inlet and the loop (`implausible` by [`bus::Implausible::index`]).
fn learner_metrics(
    c: &Counters,
    fill: f64,
    started: Instant,
    steps0: u64,
    (actors_alive, failures, nonfinite, implausible, unearned, duplicates, over_share): (
        usize,
        u64,
        u64,
        [u64; 4],
        u64,
        u64,
        u64,
    ),
) -> Metrics {
    let secs = started.elapsed().as_secs_f64().max(1e-9);
    let mut v = BTreeMap::new();
    for (k, x) in [
        ("uav_updates", c.uav_updates as f64),
        ("ugv_updates", c.ugv_updates as f64),
        ("weights_version", c.version as f64),
        ("uav_steps", c.uav_steps as f64),
        ("ugv_steps", c.ugv_steps as f64),
        ("episodes", c.episodes as f64),
        ("queue_fill", fill),
        ("env_steps_per_s", (c.uav_steps - steps0) as f64 / secs),
        ("bus_batches", c.batches as f64),
        ("bus_dropped_batches", c.dropped_batches as f64),
        ("bus_dropped_steps", c.dropped_steps as f64),
        ("bus_rejected", c.rejected as f64),
        ("bus_lost_batches", c.lost_batches as f64),
        ("bus_rejected_metrics", c.rejected_metrics as f64),
        ("bus_unearned_episodes", unearned as f64),
        ("bus_duplicate_actor_batches", duplicates as f64),
        ("bus_over_share_batches", over_share as f64),
        ("bus_actors_alive", actors_alive as f64),
        ("learner_failures", failures as f64),
        ("learner_nonfinite_skips", nonfinite as f64),
    ] {
        v.insert(k.to_string(), x);
    }
    for why in bus::Implausible::ALL {
        v.insert(
            format!("bus_implausible_{}", why.as_str()),
            implausible[why.index()] as f64,
        );
    }
    Metrics {
        schema_version: SCHEMA_VERSION,
        role: Role::Learner,
        id: 0,
        step: c.uav_updates,
        values: v,
    }
}

/// Running means of the update diagnostics between metric writes, by TensorBoard name.
#[derive(Default)]
struct Acc {
    sums: BTreeMap<&'static str, (f64, u32)>,
}

impl Acc {
    fn put(&mut self, k: &'static str, v: f32) {
        let e = self.sums.entry(k).or_insert((0.0, 0));
        e.0 += v as f64;
        e.1 += 1;
    }

    fn add(&mut self, s: &UpdateStats, sample_age: f64, pd: bool) {
        let mut put = |k: &'static str, v: f32| self.put(k, v);
        put("critic_loss", s.critic_loss);
        put("q_mean", s.q_mean);
        put("critic_grad_norm", s.critic_grad_norm);
        put("sample_age_steps", sample_age as f32);
        if pd {
            put("pd_critic_loss", s.pd_loss);
            put("pd_grad_norm", s.pd_grad_norm);
        }
        if s.actor_stepped > 0.0 {
            put("actor_q", s.actor_q);
            put("actor_grad_norm", s.actor_grad_norm);
            put("saturated_fraction", s.saturated);
        }
    }

    /// The means since the last call, and a fresh start.
    fn take(&mut self) -> Vec<(&'static str, f64)> {
        std::mem::take(&mut self.sums)
            .into_iter()
            .map(|(k, (sum, n))| (k, sum / n.max(1) as f64))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A learner's incarnation outranks the last of its folder whatever its clock says,
    /// and a file that is not a number stops it with the file named.
    #[test]
    fn an_incarnation_outranks_the_folders_last_whatever_the_clock() {
        let out = std::env::temp_dir().join(format!("usg-incarnation-{}", std::process::id()));
        std::fs::create_dir_all(&out).unwrap();
        let _ = std::fs::remove_file(out.join(INCARNATION_FILE));
        let first = next_incarnation(&out).unwrap();
        let second = next_incarnation(&out).unwrap();
        assert!(second > first, "{second} after {first}");
        // A predecessor whose clock was a day ahead of this one's.
        let ahead = first + 86_400_000_000;
        std::fs::write(out.join(INCARNATION_FILE), format!("{ahead}\n")).unwrap();
        assert_eq!(next_incarnation(&out).unwrap(), ahead + 1);
        assert_eq!(
            std::fs::read_to_string(out.join(INCARNATION_FILE)).unwrap(),
            format!("{}\n", ahead + 1),
            "the new incarnation is kept for the next"
        );
        std::fs::write(out.join(INCARNATION_FILE), "yesterday").unwrap();
        let e = format!("{:#}", next_incarnation(&out).unwrap_err());
        assert!(e.contains(INCARNATION_FILE) && e.contains("number"), "{e}");
        std::fs::remove_dir_all(&out).unwrap();
    }

    /// A run folder is one learner's at a time: a second is refused with the first's
    /// process named, and the folder is free again once the first lets go.
    #[test]
    fn a_run_folder_is_one_learners_at_a_time() {
        let out = std::env::temp_dir().join(format!("usg-held-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let first = hold_run_folder(&out).unwrap();
        let e = format!("{:#}", hold_run_folder(&out).unwrap_err());
        let me = std::process::id().to_string();
        assert!(e.contains(LOCK_FILE) && e.contains(&me), "{e}");
        drop(first);
        let again = hold_run_folder(&out).unwrap();
        assert_eq!(
            std::fs::read_to_string(out.join(LOCK_FILE)).unwrap(),
            format!("{me}\n")
        );
        drop(again);
        std::fs::remove_dir_all(&out).unwrap();
    }
}
