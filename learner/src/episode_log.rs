//! The episode log: every episode the actors report, into TensorBoard (`episode/*`) and
//! `OUT/episodes.csv` (for `usg curves`; appended on resume).

use crate::tensorboard::EventWriter;
use anyhow::Context;
use std::io::Write;
use usg_bus_schema::Metrics;

/// The columns of `OUT/episodes.csv` after `episode` (an empty cell: not reached).
pub const EPISODE_COLUMNS: &[&str] = &[
    "actor",
    "weights_version",
    "episode_reward",
    "member_reward",
    "ugv_reward",
    "win",
    "lock_events",
    "first_lock_s",
    "scripted_ugvs",
    "noise_std",
    "opponent",
    "opponent_id",
    "r_team_detect",
    "r_team_lock",
    "r_team_all_locked",
    "r_team_lock_event",
    "r_team_separation",
    "r_member_approach",
    "r_member_lock",
    "r_member_separation",
    "r_member_wall",
    "ci_requests",
    "ci_applied",
    "ci_unanswered",
    "ci_told",
    "ci_error_before_m",
    "ci_error_after_m",
    "ci_error_after_known_m",
    "ci_latency_s",
];

pub struct EpisodeLog {
    csv: std::io::BufWriter<std::fs::File>,
    /// The file's columns after `episode`: [`EPISODE_COLUMNS`] for a new file, an existing
    /// file's own header when appending (so a run resumed by a newer build stays aligned).
    columns: Vec<String>,
    /// Episodes per opponent kind (scripted, past UGVs, current, past UAVs against the
    /// current UGVs) since the start of this process.
    pub draws: [u64; 4],
}

impl EpisodeLog {
    /// Opens (or appends to) `path`, writing the header to a new file.
    pub fn open(path: &std::path::Path) -> anyhow::Result<EpisodeLog> {
        let fresh = !path.exists();
        let columns: Vec<String> = if fresh {
            EPISODE_COLUMNS.iter().map(|c| c.to_string()).collect()
        } else {
            let mut head = String::new();
            std::io::BufRead::read_line(
                &mut std::io::BufReader::new(
                    std::fs::File::open(path)
                        .with_context(|| format!("reading {}", path.display()))?,
                ),
                &mut head,
            )
            .with_context(|| format!("reading {}", path.display()))?;
            let head = head.trim_end();
            let cols: Vec<String> = head.split(',').skip(1).map(str::to_string).collect();
            if !head.starts_with("episode,") || cols.is_empty() {
                anyhow::bail!(
                    "{} does not start with an `episode,…` header: not an episode log",
                    path.display()
                );
            }
            cols
        };
        let mut csv = std::io::BufWriter::new(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
                .with_context(|| format!("opening {}", path.display()))?,
        );
        if fresh {
            writeln!(csv, "episode,{}", EPISODE_COLUMNS.join(","))?;
        }
        Ok(EpisodeLog {
            csv,
            columns,
            draws: [0; 4],
        })
    }

    /// Records episode number `episode`.
    pub fn record(
        &mut self,
        tb: &mut EventWriter,
        episode: u64,
        m: &Metrics,
    ) -> anyhow::Result<()> {
        for (k, v) in &m.values {
            tb.scalar(&format!("episode/{k}"), episode, *v as f32)?;
        }
        if let Some(&o) = m.values.get("opponent")
            && (0.0..4.0).contains(&o)
        {
            self.draws[o as usize] += 1;
        }
        let mut line = episode.to_string();
        for c in &self.columns {
            line.push(',');
            if c == "actor" {
                line.push_str(&m.id.to_string());
            } else if let Some(v) = m.values.get(c) {
                line.push_str(&v.to_string());
            }
        }
        writeln!(self.csv, "{line}")?;
        Ok(())
    }

    pub fn flush(&mut self) -> anyhow::Result<()> {
        self.csv.flush()?;
        Ok(())
    }
}
