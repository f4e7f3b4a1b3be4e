//! `usg train --population K`: population-based training (Jaderberg et al., 2017) over
//! lockstep runs.
//!
//! K members train the same recipe side by side, each with its own seed, in segments of
//! `--exchange-every` episodes. After every segment but the last, each member is scored
//! on the validation it ran during that segment (validation seeds, never test seeds), and
//! the worst quarter (at least one member) takes a copy of the best quarter: networks,
//! optimiser moments, replay pools and validation history, with the UAVs' learning rates
//! perturbed (each × 0.8 or × 1.25). After the last segment the best member is the run's
//! output: its checkpoint, `best.usgc`, replay pools, `episodes.csv` and `validation.csv`
//! are copied to OUT, so `usg eval --uav OUT` and `usg study` read it as any run.
//!
//! Layout of OUT:
//! * `members/<k>/` — member k's run folder (`usg train --out`), with `config.toml`, the
//!   learner settings it trains with (the recipe's `--config`, perturbed by its exchanges),
//!   and its `train.log`;
//! * `population.csv` — one row per member per segment: its score, and whether it was
//!   kept, replaced by a copy of another member, or chosen as the output.
//!
//! Member k trains with seed S + 1000·k (member 0 is the single run of seed S until its
//! first exchange). Every member runs in lockstep and every decision follows from the
//! members' validation and the seed, so the same command gives the same output byte for
//! byte. An interrupted population resumes: a member already at a segment's end is not
//! retrained, and an exchange already in `population.csv` is not made again.
//!
//! Members of a segment train `--member-jobs` at a time, each as its own `usg train`
//! process (lockstep makes a member's run independent of what shares the machine).
//!
//! Departures from the paper's PBT: members wait for each other at every segment's end
//! (the exchange is synchronous, not asynchronous as in the paper's workers); only the UAVs' actor and critic
//! learning rates are perturbed, not the reward weights; members start from the same
//! settings rather than sampled ones.

use crate::study::{this_executable, train_in, trained_episodes};
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use usg_learner::LearnerConfig;

/// The members' folders under OUT.
pub const MEMBERS: &str = "members";
/// The exchange history under OUT.
pub const LOG: &str = "population.csv";
/// Member k's seed is the run's seed plus k times this.
pub const SEED_STRIDE: u64 = 1000;
/// The exam of `--select-by exam` plays the episodes from this seed on: a range of its
/// own, apart from the test seeds (from 0), the learner's validation (from 500,000) and
/// the lever range (from 2,000,000).
pub const EXAM_SEED: u64 = 1_000_000;
/// The file under a member's run folder that caches each candidate's exam.
const EXAM_PREFIX: &str = "exam-";
/// A copied member's learning rates are each multiplied by one of these.
pub const PERTURB: [f32; 2] = [0.8, 1.25];
/// Files of a member's run folder that an exchange copies (with its replay pools).
const COPIED: [&str; 5] = [
    usg_learner::checkpoint::FILE_NAME,
    usg_learner::service::BEST_FILE,
    usg_learner::service::BEST_BOTH_FILE,
    "validation.csv",
    "episodes.csv",
];

/// `usg train --population K`: what sets the members and how they are judged.
#[derive(Clone, Copy, Debug, clap::Args)]
pub struct Population {
    /// Population-based training: K members of this recipe, member k with seed
    /// --seed + 1000·k, trained --exchange-every episodes at a time; after each segment
    /// the worst quarter takes a copy of the best (by validation) with perturbed UAV
    /// learning rates, and OUT ends with the best member's run (OUT/members/ holds
    /// theirs, OUT/population.csv the exchanges). Costs K runs' time. Default 1: one run.
    #[arg(long = "population", default_value_t = 1, value_name = "K")]
    pub members: u32,
    /// With --population: episodes between exchanges.
    #[arg(long, default_value_t = 100, value_name = "EPISODES")]
    pub exchange_every: u64,
    /// With --population: members trained side by side within a segment (each a
    /// `usg train` process of its own; a member's run is the same byte for byte
    /// however many share the machine). Default 1: one after another.
    #[arg(long = "member-jobs", default_value_t = 1, value_name = "N")]
    pub jobs: u32,
    /// With --population: which of a segment's validations score a member: their
    /// mean, the last, or the best (the one its `best.usgc` rests on); or `exam`: at
    /// the end each member's final checkpoint and `best.usgc` play --exam-episodes
    /// episodes against the scripted evader (seeds from 1,000,000), the best of them is
    /// OUT/best.usgc and its member the output.
    #[arg(long, value_enum, default_value_t = SelectBy::Mean)]
    pub select_by: SelectBy,
    /// With --select-by exam: the episodes of each checkpoint's exam.
    #[arg(long, default_value_t = 1000, value_name = "EPISODES")]
    pub exam_episodes: u64,
}

/// Which of a segment's validation lines score a member (`--select-by`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum SelectBy {
    /// Their mean: a member that learned early scores above one that learned late.
    #[default]
    Mean,
    /// The segment's last one: where the member ends, on one validation's episodes.
    Last,
    /// The best one: the validation the member's `best.usgc` rests on (the output of a
    /// study that reads `best.usgc`), the highest of several noisy draws.
    Best,
    /// An exam at the end: each member's final checkpoint and its `best.usgc` play
    /// `--exam-episodes` episodes against the scripted evader from [`EXAM_SEED`]; the
    /// member with the best candidate is the output and OUT/best.usgc is that candidate.
    /// Ten times the episodes of one validation, on seeds nothing else uses. Exchanges
    /// before the last segment go by the mean validation.
    Exam,
}

/// One row of `population.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct Row {
    /// Segment, from 1.
    pub segment: u32,
    /// Episodes every member had trained at the segment's end.
    pub episodes: u64,
    /// The member's UAV updates at the segment's end (the next segment's validation is
    /// the lines after it).
    pub uav_updates: u64,
    pub member: u32,
    pub seed: u64,
    /// The UAV learning rates the member trained this segment with.
    pub actor_lr: f32,
    pub critic_lr: f32,
    /// Mean validation win rate over the segment (the lower of the two where the UGVs
    /// learn), and the mean validation team reward against the scripted evader, which
    /// breaks ties.
    pub score: f64,
    pub reward: f64,
    /// `kept`, `copied from <j>` or `chosen`.
    pub action: String,
}

const HEADER: &str =
    "segment,episodes,uav_updates,member,seed,actor_lr,critic_lr,score,reward_scripted,action";

impl Row {
    fn line(&self) -> String {
        format!(
            "{},{},{},{},{},{},{},{},{},{}",
            self.segment,
            self.episodes,
            self.uav_updates,
            self.member,
            self.seed,
            self.actor_lr,
            self.critic_lr,
            self.score,
            self.reward,
            self.action
        )
    }

    fn parse(line: &str) -> Result<Row> {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 10 {
            bail!("{} fields where {LOG} has 10", f.len());
        }
        let num = |i: usize, what: &str| -> Result<f64> {
            f[i].parse::<f64>()
                .with_context(|| format!("{what} `{}` is not a number", f[i]))
        };
        Ok(Row {
            segment: f[0].parse().context("segment")?,
            episodes: f[1].parse().context("episodes")?,
            uav_updates: f[2].parse().context("uav_updates")?,
            member: f[3].parse().context("member")?,
            seed: f[4].parse().context("seed")?,
            actor_lr: num(5, "actor_lr")? as f32,
            critic_lr: num(6, "critic_lr")? as f32,
            score: num(7, "score")?,
            reward: num(8, "reward_scripted")?,
            action: f[9].to_string(),
        })
    }
}

/// Reads `population.csv` (none yet: no rows).
pub fn read_log(out: &Path) -> Result<Vec<Row>> {
    let p = out.join(LOG);
    let text = match std::fs::read_to_string(&p) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", p.display())),
    };
    text.lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| Row::parse(l).with_context(|| format!("{} line {}", p.display(), i + 2)))
        .collect()
}

fn append_log(out: &Path, rows: &[Row]) -> Result<()> {
    let p = out.join(LOG);
    let mut text = match std::fs::read_to_string(&p) {
        Ok(t) => t,
        Err(_) => format!("{HEADER}\n"),
    };
    for r in rows {
        text.push_str(&r.line());
        text.push('\n');
    }
    // Written whole and renamed, so an interruption leaves the old file or the new one.
    let tmp = out.join(format!("{LOG}.tmp"));
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &p).with_context(|| format!("writing {}", p.display()))
}

/// The end of every segment: `every`, 2·`every`, …, and `episodes` last.
pub fn segment_ends(episodes: u64, every: u64) -> Vec<u64> {
    let every = every.max(1);
    let mut ends: Vec<u64> = (1..)
        .map(|i| i * every)
        .take_while(|&e| e < episodes)
        .collect();
    ends.push(episodes);
    ends
}

/// Member `k`'s folder.
pub fn member_dir(out: &Path, k: u32) -> PathBuf {
    out.join(MEMBERS).join(k.to_string())
}

/// A member's score over its validation lines after `after` UAV updates, by `by`: (win
/// rate, team reward against the scripted evader) of the mean, the last or the best line. The win rate of a line is the one
/// against the scripted evader, or the lower of it and the one against the run's own UGVs
/// where the line has both. Where the segment ran no validation, its last line counts.
pub fn score(run: &Path, after: u64, by: SelectBy) -> Result<(f64, f64)> {
    let p = run.join("validation.csv");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{} has no `{name}` column", p.display()))
    };
    let (up, ws, wo, rs) = (
        col("uav_updates")?,
        col("win_scripted")?,
        col("win_self")?,
        col("team_reward_scripted")?,
    );
    let mut all = Vec::new();
    for (i, l) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let f: Vec<&str> = l.split(',').collect();
        let get = |c: usize| f.get(c).copied().unwrap_or("");
        let bad = |c: usize| {
            format!(
                "{} line {}: `{}` is not a number",
                p.display(),
                i + 2,
                get(c)
            )
        };
        let updates: u64 = get(up).parse().with_context(|| bad(up))?;
        let scripted: f64 = get(ws).parse().with_context(|| bad(ws))?;
        let win = match get(wo) {
            "" => scripted,
            s => scripted.min(s.parse::<f64>().with_context(|| bad(wo))?),
        };
        let reward: f64 = get(rs).parse().with_context(|| bad(rs))?;
        all.push((updates, win, reward));
    }
    let recent: Vec<_> = all.iter().filter(|(u, _, _)| *u > after).collect();
    let used: Vec<_> = if recent.is_empty() {
        all.last().into_iter().collect()
    } else {
        recent
    };
    if used.is_empty() {
        bail!(
            "{} holds no validation: a population needs the learner's `eval_every` > 0",
            p.display()
        );
    }
    let n = used.len() as f64;
    let pick = |(_, w, r): &(u64, f64, f64)| (*w, *r);
    Ok(match by {
        SelectBy::Mean | SelectBy::Exam => (
            used.iter().map(|(_, w, _)| w).sum::<f64>() / n,
            used.iter().map(|(_, _, r)| r).sum::<f64>() / n,
        ),
        SelectBy::Last => used.last().map(|l| pick(l)).unwrap_or_default(),
        // The first of equal bests, as the learner keeps `best.usgc` at the first.
        SelectBy::Best => used
            .iter()
            .map(|l| pick(l))
            .fold((f64::MIN, 0.0), |b, x| if x.0 > b.0 { x } else { b }),
    })
}

/// Members from best to worst: by score, then by reward, then by index.
pub fn ranking(scores: &[(f64, f64)]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| {
        scores[b]
            .0
            .total_cmp(&scores[a].0)
            .then(scores[b].1.total_cmp(&scores[a].1))
            .then(a.cmp(&b))
    });
    order
}

/// The exchanges after a segment, as (loser, winner): the worst quarter of the members
/// (at least one) each takes a copy of its counterpart in the best quarter, where that one
/// scored strictly better.
pub fn exchanges(scores: &[(f64, f64)]) -> Vec<(usize, usize)> {
    let order = ranking(scores);
    let k = order.len();
    let n = (k / 4).max(1).min(k / 2);
    (0..n)
        .map(|i| (order[k - 1 - i], order[i]))
        .filter(|&(l, w)| scores[w] > scores[l])
        .collect()
}

/// The factors a copy's (actor, critic) learning rates are multiplied by, fixed by the
/// seed, the segment and the member.
pub fn perturbation(seed: u64, segment: u32, member: u32) -> (f32, f32) {
    // splitmix64 of the three.
    let mut z =
        seed ^ (u64::from(segment) << 40) ^ (u64::from(member) << 20) ^ 0x9e37_79b9_7f4a_7c15;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    (PERTURB[(z & 1) as usize], PERTURB[((z >> 1) & 1) as usize])
}

/// Copies a member's run (its files of [`COPIED`] and its replay pools) over another's,
/// removing what the other had of them first.
fn copy_run(from: &Path, to: &Path) -> Result<()> {
    let ours = |d: &Path| -> Result<Vec<PathBuf>> {
        let mut v = Vec::new();
        for e in std::fs::read_dir(d).with_context(|| format!("reading {}", d.display()))? {
            let e = e?;
            let name = e.file_name().to_string_lossy().to_string();
            if COPIED.contains(&name.as_str())
                || (name.starts_with("replay-") && name.ends_with(".bin"))
            {
                v.push(e.path());
            }
        }
        Ok(v)
    };
    for p in ours(to)? {
        std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
    }
    for p in ours(from)? {
        let dest = to.join(p.file_name().expect("a file name"));
        std::fs::copy(&p, &dest)
            .with_context(|| format!("copying {} to {}", p.display(), dest.display()))?;
    }
    Ok(())
}

/// The `usg train` arguments of the population's command line (what follows `train`)
/// without those the population sets for each member: --population, --exchange-every,
/// --seed, --out, --config, --episodes, --member-jobs and --select-by, each with its value.
pub fn member_args(raw: &[String]) -> Vec<String> {
    const SET: [&str; 9] = [
        "--population",
        "--exchange-every",
        "--seed",
        "--out",
        "--config",
        "--episodes",
        "--member-jobs",
        "--select-by",
        "--exam-episodes",
    ];
    let mut v = Vec::new();
    let mut skip = false;
    for a in raw {
        if std::mem::take(&mut skip) {
            continue;
        }
        let name = a.split('=').next().unwrap_or("");
        if SET.contains(&name) {
            skip = !a.contains('=');
            continue;
        }
        v.push(a.clone());
    }
    v
}

/// A run's UAV updates, from its checkpoint.
fn uav_updates(run: &Path) -> Result<u64> {
    let p = run.join(usg_learner::checkpoint::FILE_NAME);
    let c = usg_learner::checkpoint::Checkpoint::load(&p).map_err(anyhow::Error::msg)?;
    Ok(c.counters.uav_updates)
}

fn write_config(path: &Path, cfg: &LearnerConfig) -> Result<()> {
    let text = toml::to_string(cfg).context("writing a member's learner config as TOML")?;
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

fn read_config(path: &Path) -> Result<LearnerConfig> {
    LearnerConfig::from_file(path).map_err(anyhow::Error::msg)
}

/// Scores every member on the segment just trained (its validation after `start[k]` UAV
/// updates) and, after a segment but the last, makes the exchanges; after the last, marks
/// the best member chosen. Returns the segment's rows of `population.csv`.
fn judge(
    out: &Path,
    (seed, p, scenario): (u64, Population, &str),
    seeds: &[u64],
    (segment, end, last): (u32, u64, bool),
    start: &[u64],
) -> Result<Vec<Row>> {
    let scores = (0..seeds.len() as u32)
        .map(|k| {
            let run = member_dir(out, k);
            if last && p.select_by == SelectBy::Exam {
                exam(&run, k, scenario, p.exam_episodes).map(|(w, r, _)| (w, r))
            } else {
                score(&run, start[k as usize], p.select_by)
            }
        })
        .collect::<Result<Vec<_>>>()?;
    let configs = (0..seeds.len() as u32)
        .map(|k| read_config(&member_dir(out, k).join("config.toml")))
        .collect::<Result<Vec<_>>>()?;
    let updates = (0..seeds.len() as u32)
        .map(|k| uav_updates(&member_dir(out, k)))
        .collect::<Result<Vec<_>>>()?;
    let mut action: Vec<String> = vec!["kept".into(); seeds.len()];
    if last {
        action[ranking(&scores)[0]] = "chosen".into();
    } else {
        for (l, w) in exchanges(&scores) {
            let (from, to) = (member_dir(out, w as u32), member_dir(out, l as u32));
            copy_run(&from, &to)?;
            let (fa, fc) = perturbation(seed, segment, l as u32);
            let mut c = configs[w].clone();
            c.uav.actor_lr *= fa;
            c.uav.critic_lr *= fc;
            write_config(&to.join("config.toml"), &c)?;
            action[l] = format!("copied from {w}");
            eprintln!(
                "population: after segment {segment}, member {l} ({:.1}%) takes a copy of member {w} ({:.1}%), its UAV learning rates × {fa} and × {fc}",
                100.0 * scores[l].0,
                100.0 * scores[w].0
            );
        }
    }
    let rows: Vec<Row> = (0..seeds.len())
        .map(|k| Row {
            segment,
            episodes: end,
            uav_updates: updates[k],
            member: k as u32,
            seed: seeds[k],
            actor_lr: configs[k].uav.actor_lr,
            critic_lr: configs[k].uav.critic_lr,
            score: scores[k].0,
            reward: scores[k].1,
            action: action[k].clone(),
        })
        .collect();
    Ok(rows)
}

/// Member `k`'s exam ([`SelectBy::Exam`]): its final checkpoint and its `best.usgc` (where
/// it has one) against the scripted evader on `episodes` episodes from [`EXAM_SEED`], each
/// cached in the member's folder; the better of the two by win rate, then team reward, as
/// (win rate, mean team reward, its file).
fn exam(run: &Path, k: u32, scenario: &str, episodes: u64) -> Result<(f64, f64, PathBuf)> {
    if episodes == 0 {
        bail!("--exam-episodes must be at least 1");
    }
    let sc = usg_sim::Scenario::resolve(scenario)?;
    let mut best: Option<(f64, f64, PathBuf)> = None;
    for name in [
        usg_learner::checkpoint::FILE_NAME,
        usg_learner::service::BEST_FILE,
    ] {
        let file = run.join(name);
        if !file.exists() {
            continue;
        }
        let cache = run.join(format!(
            "{EXAM_PREFIX}{}-{}-{episodes}-{EXAM_SEED}.json",
            crate::study::safe(name),
            crate::study::safe(scenario)
        ));
        let s = crate::study::scored(
            &sc,
            &file.to_string_lossy(),
            "scripted",
            episodes,
            EXAM_SEED,
            &cache,
        )?;
        eprintln!(
            "population: exam of member {k}, {name}: {:.1}% of {episodes} episodes against the scripted evader (team reward {:.1})",
            100.0 * s.win_rate,
            s.mean_team_reward
        );
        let better = best
            .as_ref()
            .is_none_or(|b| (s.win_rate, s.mean_team_reward) > (b.0, b.1));
        if better {
            best = Some((s.win_rate, s.mean_team_reward, file));
        }
    }
    best.with_context(|| format!("{} holds no checkpoint to examine", run.display()))
}

/// Trains every member not yet at `end` episodes through segment `segment` of
/// `segments`, `jobs` at a time, each as its own `usg train` process.
fn train_segment(
    exe: &Path,
    out: &Path,
    args: &[String],
    seeds: &[u64],
    (segment, segments, end): (u32, usize, u64),
    jobs: u32,
) -> Result<()> {
    let todo: Vec<u32> = (0..seeds.len() as u32)
        .filter(|&k| !trained_episodes(&member_dir(out, k)).is_some_and(|e| e >= end))
        .collect();
    for wave in todo.chunks(jobs as usize) {
        let trained: Vec<Result<f64>> = std::thread::scope(|s| {
            let handles: Vec<_> = wave
                .iter()
                .map(|&k| {
                    let d = member_dir(out, k);
                    let mut a = args.to_vec();
                    a.extend([
                        "--seed".into(),
                        seeds[k as usize].to_string(),
                        "--config".into(),
                        d.join("config.toml").to_string_lossy().to_string(),
                        "--episodes".into(),
                        end.to_string(),
                    ]);
                    let what = format!(
                        "population: member {k}, segment {segment} of {segments} (to {end} episodes),"
                    );
                    s.spawn(move || train_in(exe, &d, &a, end, &what))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(anyhow::anyhow!("a member's thread panicked")))
                })
                .collect()
        });
        for (r, &k) in trained.into_iter().zip(wave) {
            r.with_context(|| format!("population member {k}"))?;
        }
    }
    Ok(())
}

/// `usg train --population K`: `raw` is the command line after `train`, `scenario` its
/// `--scenario`.
#[allow(clippy::too_many_arguments)]
pub fn train(
    raw: &[String],
    p: Population,
    (seed, scenario): (u64, &str),
    out: &Path,
    config: Option<&Path>,
    episodes: u64,
    free: bool,
) -> Result<()> {
    if p.members < 2 {
        bail!(
            "--population {}: a population needs at least 2 members",
            p.members
        );
    }
    if p.exchange_every == 0 {
        bail!("--exchange-every must be at least 1 episode");
    }
    if p.jobs == 0 {
        bail!("--member-jobs must be at least 1");
    }
    if free {
        bail!("a population runs in lockstep (each member the same on any machine): drop --free");
    }
    let base = match config {
        Some(c) => read_config(c)?,
        None => LearnerConfig::default(),
    };
    if base.eval_every == 0 {
        bail!("a population is judged by validation: the learner's `eval_every` must be > 0");
    }
    let exe = this_executable()?;
    let args = member_args(raw);
    let seeds: Vec<u64> = (0..p.members)
        .map(|k| seed + SEED_STRIDE * u64::from(k))
        .collect();
    for k in 0..p.members {
        let d = member_dir(out, k);
        std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
        let c = d.join("config.toml");
        if !c.exists() {
            write_config(&c, &base)?;
        }
    }
    let mut log = read_log(out)?;
    let ends = segment_ends(episodes, p.exchange_every);
    // Each member's UAV updates where the segment began (its validation after them is the
    // segment's).
    let mut start = vec![0u64; p.members as usize];
    for (i, &end) in ends.iter().enumerate() {
        let segment = i as u32 + 1;
        train_segment(&exe, out, &args, &seeds, (segment, ends.len(), end), p.jobs)?;
        let last = i + 1 == ends.len();
        let done: Vec<&Row> = log.iter().filter(|r| r.segment == segment).collect();
        if !done.is_empty() && (!last || done.iter().any(|r| r.action == "chosen")) {
            for r in done {
                if let Some(s) = start.get_mut(r.member as usize) {
                    *s = r.uav_updates;
                }
            }
            continue;
        }
        let rows = judge(
            out,
            (seed, p, scenario),
            &seeds,
            (segment, end, last),
            &start,
        )?;
        append_log(out, &rows)?;
        start = rows.iter().map(|r| r.uav_updates).collect();
        log.extend(rows);
    }
    let r = log
        .iter()
        .rev()
        .find(|r| r.action == "chosen")
        .context("population.csv names no chosen member")?;
    let chosen = r.member;
    copy_run(&member_dir(out, chosen), out)?;
    if p.select_by == SelectBy::Exam {
        // The exam's results are cached: this reads them back.
        let (win, _, file) = exam(&member_dir(out, chosen), chosen, scenario, p.exam_episodes)?;
        let dest = out.join(usg_learner::service::BEST_FILE);
        std::fs::copy(&file, &dest)
            .with_context(|| format!("copying {} to {}", file.display(), dest.display()))?;
        eprintln!(
            "population: {} is member {chosen}'s {} ({:.1}% in the exam)",
            dest.display(),
            file.file_name().unwrap_or_default().to_string_lossy(),
            100.0 * win
        );
    }
    for k in 0..p.members {
        crate::study::remove_replays(&member_dir(out, k));
    }
    let judged = match p.select_by {
        SelectBy::Exam => "the exam",
        _ => "its last segment's validation",
    };
    eprintln!(
        "population: member {chosen} (seed {}) is the output, {:.1}% in {judged}; {} holds its checkpoint, {} the history",
        r.seed,
        100.0 * r.score,
        out.join(usg_learner::checkpoint::FILE_NAME).display(),
        out.join(LOG).display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(v: &[&str]) -> Vec<String> {
        v.iter().map(|x| x.to_string()).collect()
    }

    #[test]
    fn the_members_arguments_lose_what_the_population_sets() {
        let raw = s(&[
            "--algo",
            "pdrm-maddpg",
            "--population",
            "3",
            "--exchange-every=100",
            "--seed",
            "7",
            "--out",
            "runs/p",
            "--config=c.toml",
            "--episodes",
            "400",
            "--member-jobs",
            "2",
            "--select-by",
            "last",
            "--exam-episodes=500",
            "--scripted-ugvs",
            "1",
        ]);
        assert_eq!(
            member_args(&raw),
            s(&["--algo", "pdrm-maddpg", "--scripted-ugvs", "1"])
        );
    }

    #[test]
    fn segments_end_on_the_budget() {
        assert_eq!(segment_ends(400, 100), vec![100, 200, 300, 400]);
        assert_eq!(segment_ends(250, 100), vec![100, 200, 250]);
        assert_eq!(segment_ends(50, 100), vec![50]);
    }

    #[test]
    fn the_worst_quarter_copies_the_best_and_ties_go_by_reward() {
        // Two members: the worse copies the better; a tie on the win rate goes by reward.
        assert_eq!(exchanges(&[(0.2, 1.0), (0.5, 0.0)]), vec![(0, 1)]);
        assert_eq!(exchanges(&[(0.3, 5.0), (0.3, 2.0)]), vec![(1, 0)]);
        // Equal in both: nobody copies.
        assert_eq!(exchanges(&[(0.3, 2.0), (0.3, 2.0)]), vec![]);
        // Eight members: the two worst take the two best.
        let sc: Vec<(f64, f64)> = [0.5, 0.1, 0.7, 0.3, 0.2, 0.9, 0.4, 0.6]
            .iter()
            .map(|&w| (w, 0.0))
            .collect();
        assert_eq!(exchanges(&sc), vec![(1, 5), (4, 2)]);
    }

    #[test]
    fn perturbations_are_fixed_by_the_seed_and_take_both_factors() {
        let all: Vec<(f32, f32)> = (0..64).map(|m| perturbation(3, 1, m)).collect();
        assert_eq!(
            all,
            (0..64).map(|m| perturbation(3, 1, m)).collect::<Vec<_>>()
        );
        for f in [0.8f32, 1.25] {
            assert!(all.iter().any(|p| p.0 == f), "actor factor {f} never drawn");
            assert!(
                all.iter().any(|p| p.1 == f),
                "critic factor {f} never drawn"
            );
        }
    }

    #[test]
    fn a_segment_is_scored_on_its_own_validation() {
        let d = std::env::temp_dir().join(format!("usg-pop-score-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(
            d.join("validation.csv"),
            "uav_updates,episodes,win_scripted,win_self,team_reward_scripted,q_pred,q_mc,q_bias,best\n\
             10,100,0.9,,50,0,0,0,1\n\
             20,100,0.2,,10,0,0,0,0\n\
             30,100,0.4,0.1,30,0,0,0,0\n",
        )
        .unwrap();
        // After 10 updates: lines at 20 and 30; the second counts its lower rate.
        let (w, r) = score(&d, 10, SelectBy::Mean).unwrap();
        assert!(
            (w - 0.15).abs() < 1e-12 && (r - 20.0).abs() < 1e-12,
            "{w} {r}"
        );
        // By the last line, and by the best (0.2 at 20 against 0.1 at 30).
        assert_eq!(score(&d, 10, SelectBy::Last).unwrap(), (0.1, 30.0));
        assert_eq!(score(&d, 10, SelectBy::Best).unwrap(), (0.2, 10.0));
        // No line after 30: the last one.
        assert_eq!(score(&d, 30, SelectBy::Mean).unwrap(), (0.1, 30.0));
        std::fs::write(
            d.join("validation.csv"),
            "uav_updates,episodes,win_scripted,win_self,team_reward_scripted\n1,1,x,,0\n",
        )
        .unwrap();
        let e = score(&d, 0, SelectBy::Mean).unwrap_err();
        assert!(format!("{e:#}").contains("`x` is not a number"), "{e:#}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn the_log_reads_back_what_it_wrote() {
        let d = std::env::temp_dir().join(format!("usg-pop-log-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let rows = vec![Row {
            segment: 2,
            episodes: 200,
            uav_updates: 45000,
            member: 1,
            seed: 1010,
            actor_lr: 1.25e-4,
            critic_lr: 8e-4,
            score: 0.25,
            reward: 12.5,
            action: "copied from 0".into(),
        }];
        append_log(&d, &rows).unwrap();
        assert_eq!(read_log(&d).unwrap(), rows);
        std::fs::write(d.join(LOG), format!("{HEADER}\n1,2,3\n")).unwrap();
        let e = read_log(&d).unwrap_err();
        assert!(format!("{e:#}").contains("line 2"), "{e:#}");
        let _ = std::fs::remove_dir_all(&d);
    }
}
