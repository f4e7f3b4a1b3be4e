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
];

pub struct EpisodeLog {
    csv: std::io::BufWriter<std::fs::File>,
    /// Episodes per opponent kind (scripted, past UGVs, current, past UAVs against the
    /// current UGVs) since the start of this process.
    pub draws: [u64; 4],
}

impl EpisodeLog {
    /// Opens (or appends to) `path`, writing the header to a new file.
    pub fn open(path: &std::path::Path) -> anyhow::Result<EpisodeLog> {
        let fresh = !path.exists();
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
        Ok(EpisodeLog { csv, draws: [0; 4] })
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
        for c in EPISODE_COLUMNS {
            line.push(',');
            if *c == "actor" {
                line.push_str(&m.id.to_string());
            } else if let Some(v) = m.values.get(*c) {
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
