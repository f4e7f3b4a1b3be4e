//! The episode log: every episode the actors report, into TensorBoard (`episode/*`) and
//! `OUT/episodes.csv` (for `usg curves`; appended on resume).

use crate::tensorboard::EventWriter;
use anyhow::Context;
use std::io::Write;
use usg_bus_schema::{self as bus, Metrics};

/// The columns of `OUT/episodes.csv` after `episode` (an empty cell: not reached): the
/// reporting actor, then every value an episode report may carry ([`bus::EPISODE_VALUES`]).
pub fn episode_columns() -> Vec<&'static str> {
    std::iter::once("actor")
        .chain(bus::EPISODE_VALUES.iter().copied())
        .collect()
}
pub struct EpisodeLog {
    csv: std::io::BufWriter<std::fs::File>,
    /// The file's columns after `episode`: [`episode_columns`] for a new file, an existing
    /// file's own header when appending (so a run resumed by a newer build stays aligned).
    columns: Vec<String>,
    /// Episodes per opponent kind (scripted, past UGVs, current, past UAVs against the
    /// current UGVs) since the start of this process.
    pub draws: [u64; 4],
    failures: crate::failures::Failures,
}

impl EpisodeLog {
    /// Opens (or appends to) `path`, writing the header to a new file.
    pub fn open(path: &std::path::Path) -> anyhow::Result<EpisodeLog> {
        let fresh = !path.exists();
        let columns: Vec<String> = if fresh {
            episode_columns().iter().map(|c| c.to_string()).collect()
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
            writeln!(csv, "episode,{}", episode_columns().join(","))?;
        }
        Ok(EpisodeLog {
            csv,
            columns,
            draws: [0; 4],
            failures: Default::default(),
        })
    }

    /// Records episode number `episode`: its known values ([`bus::EPISODE_VALUES`]) to
    /// TensorBoard (`episode/*`) and the file's columns to the CSV. A value of any other
    /// name is left out, so a peer cannot make tags without bound. A failed write is
    /// counted ([`failures`](Self::failures)) and does not stop the caller.
    pub fn record(&mut self, tb: &mut EventWriter, episode: u64, m: &Metrics) {
        for (k, v) in &m.values {
            if bus::EPISODE_VALUES.contains(&k.as_str()) {
                tb.scalar(&format!("episode/{k}"), episode, *v as f32);
            }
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
        if let Err(e) = writeln!(self.csv, "{line}") {
            self.failed(e);
        }
    }

    pub fn flush(&mut self) {
        if let Err(e) = self.csv.flush() {
            self.failed(e);
        }
    }

    /// Writes to the CSV that failed so far.
    pub fn failures(&self) -> u64 {
        self.failures.get()
    }

    fn failed(&mut self, e: std::io::Error) {
        if let Some(n) = self.failures.count() {
            tracing::warn!("writing the episode log failed ({n} failures so far): {e}");
        }
    }
}
