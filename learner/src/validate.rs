//! Evaluation during training: the current actors, without exploration noise, on validation
//! seeds against the scripted evader and against the current UGVs; and the (PB-)critic's
//! value of the states those episodes visit against the discounted return that followed
//! (Monte-Carlo), the over-estimation diagnostic of TD3's Fig. 1.
//!
//! [`EvalJob`] runs it on its own thread with plain-Rust copies of the networks, so the
//! learner keeps training while it plays; [`Evals`] records the results in TensorBoard and
//! `validation.csv` and keeps the best checkpoint as `best.usgc`.

use crate::checkpoint::{Checkpoint, Counters};
use crate::maddpg::{CriticInput, CriticReward, TeamLearner, TeamSpec};
use crate::tensorboard::EventWriter;
use anyhow::Context;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use usg_bus_schema::Team;
use usg_policy::{InferenceMlp, TeamPolicy};
use usg_sim::config::{UAV_ACT_DIM, UGV_ACT_DIM};
use usg_sim::policy::{EvaderParams, ScriptedEvader, UgvPolicy};
use usg_sim::world::STREAM_UGV_POLICY;
use usg_sim::{Scenario, World};

/// What one evaluation plays with.
pub struct Candidate {
    /// UAV updates of the evaluated weights.
    pub updates: u64,
    pub uav: Arc<TeamPolicy>,
    pub ugv: Arc<TeamPolicy>,
    /// Whether to play the current UGVs too: not while they have never been updated (a
    /// run against fixed opponents only), where the games would measure untrained UGVs.
    pub play_self: bool,
    /// The UAVs' (PB-)critic and what it learns.
    pub critic: InferenceMlp,
    pub spec: TeamSpec,
    pub gamma: f32,
}

/// What one evaluation found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Validation {
    pub updates: u64,
    pub episodes: u64,
    /// Win rate against the scripted evader, and against the current UGVs (`None`: not
    /// played, see [`Candidate::play_self`]).
    pub win_scripted: f64,
    pub win_self: Option<f64>,
    /// Mean team reward of the episodes against the scripted evader.
    pub team_reward_scripted: f64,
    /// Mean over sampled steps and agents of the critic's `Q(s, μ(s))`, of the discounted
    /// return that followed, and of their difference (positive: over-estimation). Measured
    /// on the episodes against the scripted evader, at every 10th step while the rest of the
    /// episode still holds 99% of the discount mass.
    pub q_pred: f64,
    pub q_mc: f64,
    pub q_bias: f64,
}

/// Plays `episodes` validation episodes from `seed0` against each opponent.
pub fn validate(sc: &Scenario, c: &Candidate, episodes: u64, seed0: u64) -> Validation {
    // Sequential, on the caller's thread: the learner's updates use the rayon pool, and
    // this should take the other core rather than queue in front of them.
    let scripted: Vec<Episode> = (0..episodes)
        .map(|k| play(sc, c, seed0 + k, true))
        .collect();
    let own: Vec<Episode> = if c.play_self {
        (0..episodes)
            .map(|k| play(sc, c, seed0 + k, false))
            .collect()
    } else {
        Vec::new()
    };
    let n = episodes.max(1) as f64;
    let rate = |v: &[Episode]| v.iter().filter(|e| e.win).count() as f64 / n;
    let (mut qp, mut qm, mut count) = (0.0, 0.0, 0u64);
    for e in &scripted {
        qp += e.q_pred;
        qm += e.q_mc;
        count += e.q_count;
    }
    let cnt = count.max(1) as f64;
    Validation {
        updates: c.updates,
        episodes,
        win_scripted: rate(&scripted),
        win_self: c.play_self.then(|| rate(&own)),
        team_reward_scripted: scripted.iter().map(|e| e.team_reward).sum::<f64>() / n,
        q_pred: qp / cnt,
        q_mc: qm / cnt,
        q_bias: (qp - qm) / cnt,
    }
}

struct Episode {
    win: bool,
    team_reward: f64,
    /// Sums over the sampled (step, agent) pairs, and their count.
    q_pred: f64,
    q_mc: f64,
    q_count: u64,
}

fn play(sc: &Scenario, c: &Candidate, seed: u64, scripted: bool) -> Episode {
    let mut world = World::new(sc, seed);
    let mut evader = scripted.then(|| {
        let mut e = ScriptedEvader::new(seed, STREAM_UGV_POLICY, EvaderParams::default());
        e.reset(&world);
        e
    });
    let (nu, ng) = (sc.uav.count, sc.ugv.count);
    let o = sc.uav_obs_dim();
    let mut ua = vec![0.0f32; nu * UAV_ACT_DIM];
    let mut ga = vec![0.0f32; ng * UGV_ACT_DIM];
    let steps = sc.episode.steps as usize;
    let gamma = c.gamma as f64;
    // Steps whose return is measured: every 10th, while γ^(T−t) ≤ 1%.
    let horizon = if gamma < 1.0 {
        ((0.01f64).ln() / gamma.ln()).ceil() as usize
    } else {
        steps
    };
    let last_sampled = steps.saturating_sub(horizon);
    let mut preds: Vec<(usize, Vec<f32>)> = Vec::new();
    let mut rewards: Vec<Vec<f32>> = Vec::with_capacity(steps);
    let mut input = Vec::new();
    let mut q = [0.0f32];
    let mut team_reward = 0.0;
    // The UAVs' channel (ALE and its ablations; empty otherwise), and the observation as
    // the critics were trained on it: each UAV's followed by the channel it acted with.
    let mut g = vec![0f32; c.uav.channel()];
    let mut with_g = Vec::new();
    while !world.done() {
        let t = world.step_index() as usize;
        usg_policy::ale::with_channel(world.uav_obs(), nu, &g, &mut with_g);
        c.uav.act_channel(world.uav_obs(), &mut g, &mut ua);
        match &mut evader {
            Some(e) => e.act(&world, world.ugv_obs(), &mut ga),
            None => c.ugv.act(world.ugv_obs(), &mut ga),
        }
        if t % 10 == 0 && t < last_sampled && nu > 0 {
            let obs = &with_g[..];
            let o = o + g.len();
            let mut qs = Vec::with_capacity(nu);
            for i in 0..nu {
                input.clear();
                match c.spec.critic_input {
                    CriticInput::Joint => {
                        input.extend_from_slice(obs);
                        input.extend_from_slice(&ua);
                    }
                    CriticInput::Local => {
                        input.extend_from_slice(&obs[i * o..(i + 1) * o]);
                        input.extend_from_slice(&ua[i * UAV_ACT_DIM..(i + 1) * UAV_ACT_DIM]);
                    }
                }
                c.critic.forward(i, &input, &mut q);
                qs.push(q[0]);
            }
            preds.push((t, qs));
        }
        let info = world.step(&ua, &ga);
        team_reward += info.team_reward as f64;
        let member = world.member_reward();
        rewards.push(
            (0..nu)
                .map(|i| match c.spec.critic_reward {
                    CriticReward::Team => info.team_reward,
                    CriticReward::TeamPlusOwn => info.team_reward + member[i],
                    CriticReward::Own => member[i],
                })
                .collect(),
        );
    }
    // Discounted returns from every step, backwards.
    let mut ret = vec![vec![0.0f64; nu]; rewards.len() + 1];
    for t in (0..rewards.len()).rev() {
        for i in 0..nu {
            ret[t][i] = rewards[t][i] as f64 + gamma * ret[t + 1][i];
        }
    }
    let (mut qp, mut qm, mut cnt) = (0.0, 0.0, 0);
    for (t, qs) in &preds {
        for (i, &qv) in qs.iter().enumerate() {
            qp += qv as f64;
            qm += ret[*t][i];
            cnt += 1;
        }
    }
    Episode {
        win: world.uav_win(),
        team_reward,
        q_pred: qp,
        q_mc: qm,
        q_count: cnt,
    }
}

// ---------------------------------------------------------------------------------------
// Validation during training: a job on its own thread, `validation.csv`, `best.usgc`.

/// The columns of `OUT/validation.csv`, one line per evaluation during training.
/// (`uav_updates` holds the UGVs' updates in a run whose UAVs are frozen, `freeze_uavs`.)
pub const VALIDATION_COLUMNS: &[&str] = &[
    "uav_updates",
    "episodes",
    "win_scripted",
    "win_self",
    "team_reward_scripted",
    "q_pred",
    "q_mc",
    "q_bias",
    "best",
];

/// The file of the checkpoint with the best validation win rate against the scripted
/// evader.
pub const BEST_FILE: &str = "best.usgc";

/// The file of the checkpoint whose validation has the highest lower of its two win rates
/// (against the scripted evader, against the current UGVs). Kept only once the UGVs learn:
/// where the UAVs' last checkpoints drift against their opponents, this one holds against
/// both, while `best.usgc` looks at the scripted evader alone.
pub const BEST_BOTH_FILE: &str = "best-both.usgc";

/// One evaluation on its own thread, and the checkpoint it would become as `best.usgc`.
pub struct EvalJob {
    handle: std::thread::JoinHandle<Validation>,
    checkpoint: Box<Checkpoint>,
}

impl EvalJob {
    /// Starts validating the current actors of `uav` and `ugv` on `episodes` episodes per
    /// opponent from `seed`, labelled with `updates` (the UAVs', or the UGVs' where the
    /// UAVs are frozen); `checkpoint` is the learner's state at this point, kept in case it
    /// becomes the best.
    pub fn start(
        sc: &Scenario,
        (episodes, seed): (u64, u64),
        updates: u64,
        counters: &Counters,
        uav: &TeamLearner,
        ugv: &TeamLearner,
        checkpoint: Checkpoint,
    ) -> anyhow::Result<EvalJob> {
        let policy = |l: &TeamLearner, team: Team| {
            let s = &l.spec;
            usg_policy::TeamPolicy::from_weights(
                &l.weights(team, counters.version),
                (s.n, crate::policy_obs_dim(s), s.act_dim),
            )
            .map(Arc::new)
            .map_err(|e| anyhow::anyhow!("building the {} policy to validate: {e}", team.as_str()))
        };
        let critic =
            usg_policy::InferenceMlp::from_bus(&uav.critic_config(), &uav.critic_tensors(), "pb")
                .map_err(|e| anyhow::anyhow!("copying the critic to validate: {e}"))?;
        let cand = Candidate {
            updates,
            uav: policy(uav, Team::Uav)?,
            ugv: policy(ugv, Team::Ugv)?,
            play_self: counters.ugv_updates > 0,
            critic,
            spec: uav.spec.clone(),
            gamma: uav.hyper.gamma,
        };
        let sc = sc.clone();
        let handle = std::thread::Builder::new()
            .name("usg-validate".into())
            .spawn(move || validate(&sc, &cand, episodes, seed))
            .context("starting the validation thread")?;
        Ok(EvalJob {
            handle,
            checkpoint: Box::new(checkpoint),
        })
    }
}

/// A finished evaluation and the checkpoint of the weights it played.
pub type Finished = (Validation, Box<Checkpoint>);

/// The scores a validation's checkpoint is kept by, in the order of [`Evals`]'s files: its
/// win rate against the scripted evader (`best.usgc`), and the lower of that and its win
/// rate against the current UGVs (`best-both.usgc`; none while the UGVs do not learn).
fn scores(win_scripted: f64, win_self: Option<f64>) -> [Option<f64>; 2] {
    [
        Some(win_scripted),
        win_self.map(|own| win_scripted.min(own)),
    ]
}

/// A checkpoint file kept by one score, and the best `(score, updates)` so far.
struct Kept {
    path: PathBuf,
    best: Option<(f64, u64)>,
}

impl Kept {
    /// `score` where it beats the best so far (ties keep the earlier one).
    fn beaten_by(&self, score: Option<f64>) -> Option<f64> {
        score.filter(|&x| self.best.is_none_or(|(b, _)| x > b))
    }
}

/// The evaluations of a run: the one in flight, `validation.csv`, and the best so far.
pub struct Evals {
    job: Option<EvalJob>,
    csv: std::io::BufWriter<std::fs::File>,
    /// `best.usgc` and `best-both.usgc`, kept by the two [`scores`].
    kept: [Kept; 2],
    /// The updates of the last validation recorded.
    pub last_updates: Option<u64>,
}

impl Evals {
    pub fn open(out: &std::path::Path) -> anyhow::Result<Evals> {
        let path = out.join("validation.csv");
        let mut kept = [BEST_FILE, BEST_BOTH_FILE].map(|f| Kept {
            path: out.join(f),
            best: None,
        });
        // On resume, the best so far is the best line of the existing file. A run of a
        // build before `best-both.usgc` has lines but no file: start that one afresh.
        let has_both = kept[1].path.exists();
        if let Ok(text) = std::fs::read_to_string(&path) {
            for line in text.lines().skip(1) {
                let cells: Vec<&str> = line.split(',').collect();
                let (Some(Ok(u)), Some(Ok(w))) = (
                    cells.first().map(|c| c.parse::<u64>()),
                    cells.get(2).map(|c| c.parse::<f64>()),
                ) else {
                    continue;
                };
                let own = cells
                    .get(3)
                    .filter(|_| has_both)
                    .and_then(|c| c.parse().ok());
                for (k, score) in kept.iter_mut().zip(scores(w, own)) {
                    if let Some(x) = k.beaten_by(score) {
                        k.best = Some((x, u));
                    }
                }
            }
        }
        let fresh = !path.exists();
        let mut csv = std::io::BufWriter::new(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .with_context(|| format!("opening {}", path.display()))?,
        );
        if fresh {
            writeln!(csv, "{}", VALIDATION_COLUMNS.join(","))?;
            csv.flush()?;
        }
        Ok(Evals {
            job: None,
            csv,
            kept,
            last_updates: None,
        })
    }

    /// The best win rate against the scripted evader so far, and its updates (`best.usgc`).
    pub fn best(&self) -> Option<(f64, u64)> {
        self.kept[0].best
    }

    /// The best lower of the two win rates so far (against the scripted evader, against the
    /// current UGVs), and its updates (`best-both.usgc`).
    pub fn best_both(&self) -> Option<(f64, u64)> {
        self.kept[1].best
    }

    /// Starts `job`, first waiting for the one in flight; returns that one's result.
    pub fn replace(&mut self, job: EvalJob) -> Option<Finished> {
        let prev = self.finish();
        self.job = Some(job);
        prev
    }

    /// The result of the job in flight if it has finished.
    pub fn poll(&mut self) -> Option<Finished> {
        if self.job.as_ref().is_some_and(|j| j.handle.is_finished()) {
            self.finish()
        } else {
            None
        }
    }

    /// Waits for the job in flight, if any.
    pub fn finish(&mut self) -> Option<Finished> {
        let job = self.job.take()?;
        match job.handle.join() {
            Ok(v) => Some((v, job.checkpoint)),
            Err(_) => {
                tracing::warn!("the validation thread panicked; skipping that evaluation");
                None
            }
        }
    }

    /// Writes a finished evaluation to TensorBoard and `validation.csv`, and its checkpoint
    /// to `best.usgc` and `best-both.usgc` where it is the best so far.
    pub fn record(
        &mut self,
        (v, ckpt): Finished,
        tb: &mut EventWriter,
        diag: &mut BTreeMap<String, f64>,
    ) -> anyhow::Result<()> {
        let is_best = self.kept[0].beaten_by(Some(v.win_scripted)).is_some();
        // A checkpoint best on both counts is saved twice: `save` writes atomically (a
        // temporary file, then a rename), which a copy of the first file would not.
        for (k, score) in self.kept.iter_mut().zip(scores(v.win_scripted, v.win_self)) {
            if let Some(x) = k.beaten_by(score) {
                ckpt.save(&k.path).map_err(anyhow::Error::msg)?;
                k.best = Some((x, v.updates));
            }
        }
        self.last_updates = Some(v.updates);
        let u = v.updates;
        for (k, x) in [
            ("win_rate_scripted", Some(v.win_scripted)),
            ("win_rate_self", v.win_self),
            ("team_reward_scripted", Some(v.team_reward_scripted)),
            ("q_pred", Some(v.q_pred)),
            ("q_mc", Some(v.q_mc)),
            ("q_bias", Some(v.q_bias)),
        ] {
            let Some(x) = x else { continue };
            let tag = format!("eval/{k}");
            tb.scalar(&tag, u, x as f32);
            diag.insert(tag, x);
        }
        writeln!(
            self.csv,
            "{},{},{},{},{},{},{},{},{}",
            u,
            v.episodes,
            v.win_scripted,
            v.win_self.map(|w| w.to_string()).unwrap_or_default(),
            v.team_reward_scripted,
            v.q_pred,
            v.q_mc,
            v.q_bias,
            u8::from(is_best)
        )?;
        self.csv.flush()?;
        tb.flush();
        let own = match v.win_self {
            Some(w) => format!("{:.1}% against the current UGVs", 100.0 * w),
            None => "the current UGVs not played (never updated)".into(),
        };
        tracing::info!(
            "validation at {u} updates: {:.1}% against the scripted evader, {own}, Q bias {:.2}",
            100.0 * v.win_scripted,
            v.q_bias
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On resume the best lines come back from `validation.csv`: the first highest win rate
    /// against the scripted evader, and the first highest lower of the two win rates, the
    /// latter only where `best-both.usgc` exists (a run of an older build has none).
    #[test]
    fn a_resumed_run_finds_its_best_validations_in_the_csv() {
        let out = std::env::temp_dir().join(format!("usg-evals-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        std::fs::create_dir_all(&out).unwrap();
        let lines = [
            VALIDATION_COLUMNS.join(","),
            "10,3,0.5,,1,0,0,0,1".into(),
            "20,3,0.4,0.9,1,0,0,0,0".into(),
            "30,3,0.7,0.5,1,0,0,0,1".into(),
            "40,3,0.7,0.6,1,0,0,0,0".into(),
            "50,3,0.2,1,1,0,0,0,0".into(),
        ];
        std::fs::write(out.join("validation.csv"), lines.join("\n") + "\n").unwrap();
        let e = Evals::open(&out).unwrap();
        assert_eq!(e.best(), Some((0.7, 30)));
        assert_eq!(e.best_both(), None, "no best-both.usgc yet");
        drop(e);
        std::fs::write(out.join(BEST_BOTH_FILE), b"").unwrap();
        let e = Evals::open(&out).unwrap();
        assert_eq!(e.best(), Some((0.7, 30)));
        assert_eq!(e.best_both(), Some((0.6, 40)));
        drop(e);
        std::fs::remove_dir_all(&out).unwrap();
    }
}
