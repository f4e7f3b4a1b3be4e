//! The replay pool (the paper's REBP) of one team: a ring of the last `capacity` steps,
//! sampled uniformly into agent-major minibatches. The pool can be written to a file on
//! exit and read back on resume ([`Replay::save`], [`Replay::restore`]), so that a resumed
//! run goes on learning from what it had, not from one fresh episode.
//!
//! File format (little-endian): the magic `USGr`, a u16 version, then u64 agents, obs
//! width, act width, the number of records and the pool's lifetime insert count; then the
//! records, oldest first, each `obs (n·o) | next_obs (n·o) | act (n·a) | reward (n) |
//! team_reward | not_done` as f32 and its insertion stamp as u64.

use std::io::{BufReader, BufWriter, Read, Write};
use std::path::Path;

use crate::maddpg::Minibatch;
use usg_bus_schema::TransitionBatch;
use usg_sim::rng::Rng;

const MAGIC: &[u8; 4] = b"USGr";
const VERSION: u16 = 1;

#[derive(Debug, Clone)]
pub struct Replay {
    pub n: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    capacity: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    act: Vec<f32>,
    reward: Vec<f32>,
    team_reward: Vec<f32>,
    next_obs: Vec<f32>,
    not_done: Vec<f32>,
    /// Per slot: the number of steps inserted before it (its insertion stamp).
    stamp: Vec<u64>,
    /// Steps inserted over the pool's life.
    inserted: u64,
    /// Mean age of the last sample's transitions, in steps inserted since.
    last_age: f64,
    rng: Rng,
}

impl Replay {
    pub fn new(capacity: usize, n: usize, obs_dim: usize, act_dim: usize, seed: u64) -> Replay {
        let c = capacity.max(1);
        Replay {
            n,
            obs_dim,
            act_dim,
            capacity: c,
            len: 0,
            next: 0,
            obs: vec![0.0; c * n * obs_dim],
            act: vec![0.0; c * n * act_dim],
            reward: vec![0.0; c * n],
            team_reward: vec![0.0; c],
            next_obs: vec![0.0; c * n * obs_dim],
            not_done: vec![0.0; c],
            stamp: vec![0; c],
            inserted: 0,
            last_age: 0.0,
            rng: Rng::new(seed, 0x5e91a7),
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    /// Mean age of the transitions of the last [`sample`](Self::sample), in steps inserted
    /// after them (a diagnostic: how off-policy the learner's data is).
    pub fn last_sample_age(&self) -> f64 {
        self.last_age
    }

    /// Appends every step of a batch, validating it first. Refuses, naming the mismatch, a
    /// batch whose shape is not this pool's (a peer with another scenario) or that holds a
    /// non-finite value, and inserts nothing then.
    pub fn insert(&mut self, b: &TransitionBatch) -> Result<usize, String> {
        b.validate().map_err(|e| e.to_string())?;
        self.insert_decoded(b)
    }

    /// [`insert`](Self::insert) for a batch that [`usg_bus_schema::decode_transitions`]
    /// returned, which has been validated already: checks only the shape.
    pub fn insert_decoded(&mut self, b: &TransitionBatch) -> Result<usize, String> {
        let want = (self.n, self.obs_dim, self.act_dim);
        let got = (b.n_agents as usize, b.obs_dim as usize, b.act_dim as usize);
        if got != want {
            return Err(format!(
                "batch has (agents, obs, act) = {got:?}, this learner's pool holds {want:?}"
            ));
        }
        let (n, o, a) = want;
        let mut s = 0;
        let steps = b.steps as usize;
        // In runs that do not wrap around the ring: one copy per array and run.
        while s < steps {
            let k = self.next;
            let run = (steps - s).min(self.capacity - k);
            let block = |dst: &mut [f32], src: &[f32], w: usize| {
                dst[k * w..(k + run) * w].copy_from_slice(&src[s * w..(s + run) * w]);
            };
            block(&mut self.obs, &b.obs, n * o);
            block(&mut self.next_obs, &b.next_obs, n * o);
            block(&mut self.act, &b.act, n * a);
            block(&mut self.reward, &b.reward, n);
            block(&mut self.team_reward, &b.team_reward, 1);
            for j in 0..run {
                self.not_done[k + j] = if b.terminal[s + j] { 0.0 } else { 1.0 };
                self.stamp[k + j] = self.inserted + j as u64;
            }
            self.inserted += run as u64;
            s += run;
            self.next = (k + run) % self.capacity;
            self.len = (self.len + run).min(self.capacity);
        }
        Ok(steps)
    }

    /// The slots in insertion order, oldest first.
    fn slots_in_order(&self) -> impl Iterator<Item = usize> + '_ {
        let start = if self.len < self.capacity {
            0
        } else {
            self.next
        };
        (0..self.len).map(move |j| (start + j) % self.capacity)
    }

    fn floats_per_record(&self) -> usize {
        let (n, o, a) = (self.n, self.obs_dim, self.act_dim);
        2 * n * o + n * a + n + 2
    }

    /// Writes every step held to `path` (through a temporary file renamed over it, so a
    /// crash mid-write leaves the previous file). Returns the steps written.
    pub fn save(&self, path: &Path) -> Result<usize, String> {
        let tmp = path.with_extension("tmp");
        let err = |e: std::io::Error| format!("writing {}: {e}", tmp.display());
        let f = std::fs::File::create(&tmp).map_err(err)?;
        let mut w = BufWriter::with_capacity(1 << 20, f);
        w.write_all(MAGIC).map_err(err)?;
        w.write_all(&VERSION.to_le_bytes()).map_err(err)?;
        for x in [self.n, self.obs_dim, self.act_dim, self.len] {
            w.write_all(&(x as u64).to_le_bytes()).map_err(err)?;
        }
        w.write_all(&self.inserted.to_le_bytes()).map_err(err)?;
        let (n, o, a) = (self.n, self.obs_dim, self.act_dim);
        let mut rec = Vec::with_capacity(self.floats_per_record() * 4 + 8);
        for k in self.slots_in_order() {
            rec.clear();
            let parts: [&[f32]; 6] = [
                &self.obs[k * n * o..(k + 1) * n * o],
                &self.next_obs[k * n * o..(k + 1) * n * o],
                &self.act[k * n * a..(k + 1) * n * a],
                &self.reward[k * n..(k + 1) * n],
                std::slice::from_ref(&self.team_reward[k]),
                std::slice::from_ref(&self.not_done[k]),
            ];
            for x in parts.iter().flat_map(|p| p.iter()) {
                rec.extend_from_slice(&x.to_le_bytes());
            }
            rec.extend_from_slice(&self.stamp[k].to_le_bytes());
            w.write_all(&rec).map_err(err)?;
        }
        let f = w.into_inner().map_err(|e| err(e.into_error()))?;
        f.sync_all().map_err(err)?;
        std::fs::rename(&tmp, path)
            .map_err(|e| format!("renaming {} to {}: {e}", tmp.display(), path.display()))?;
        Ok(self.len)
    }

    /// Appends the steps of a file written by [`save`](Self::save) to this pool, oldest
    /// first (only the newest `capacity` stay if the file holds more). Refuses, naming what
    /// is wrong and inserting nothing, a file of another shape, a truncated or padded one,
    /// or one holding a non-finite value. Returns the steps restored.
    pub fn restore(&mut self, path: &Path) -> Result<usize, String> {
        self.restore_padded(path, 0)
    }

    /// [`restore`](Self::restore) from a pool whose observations were `pad` columns
    /// narrower than this one's: each agent's observation (and next observation) is
    /// followed by `pad` zeros. How a channel algorithm starts from the replay of a run
    /// without a channel (the channel it would have read is empty).
    pub fn restore_padded(&mut self, path: &Path, pad: usize) -> Result<usize, String> {
        let name = path.display();
        let f = std::fs::File::open(path).map_err(|e| format!("opening {name}: {e}"))?;
        let size = f.metadata().map_err(|e| format!("{name}: {e}"))?.len();
        let mut r = BufReader::with_capacity(1 << 20, f);
        let mut head = [0u8; 4 + 2 + 5 * 8];
        r.read_exact(&mut head)
            .map_err(|e| format!("{name}: no replay header ({e})"))?;
        if &head[..4] != MAGIC {
            return Err(format!("{name} is not a replay file (no USGr magic)"));
        }
        let version = u16::from_le_bytes([head[4], head[5]]);
        if version != VERSION {
            return Err(format!(
                "{name} has replay format {version}, this build reads {VERSION}"
            ));
        }
        let u = |i: usize| u64::from_le_bytes(head[6 + 8 * i..14 + 8 * i].try_into().unwrap());
        let shape = (u(0), u(1), u(2));
        let Some(fo) = self.obs_dim.checked_sub(pad).filter(|&o| o > 0) else {
            return Err(format!(
                "{name}: a pad of {pad} leaves none of this pool's {} observation columns",
                self.obs_dim
            ));
        };
        let want = (self.n as u64, fo as u64, self.act_dim as u64);
        if shape != want {
            return Err(format!(
                "{name} holds (agents, obs, act) = {shape:?}, this learner's pool holds {want:?}{}",
                if pad > 0 {
                    format!(" before its {pad}-wide channel")
                } else {
                    String::new()
                }
            ));
        }
        let (count, inserted) = (u(3), u(4));
        let fl = self.floats_per_record() - 2 * self.n * pad;
        let rec_bytes = fl as u64 * 4 + 8;
        let expect = count
            .checked_mul(rec_bytes)
            .and_then(|b| b.checked_add(head.len() as u64));
        if expect != Some(size) {
            return Err(format!(
                "{name} is {size} bytes; {count} records of {rec_bytes} bytes need {}",
                expect.map_or("more than u64".to_string(), |b| b.to_string())
            ));
        }
        // Read everything first, so that a bad value leaves the pool untouched.
        let keep = count.min(self.capacity as u64) as usize;
        let skip = count as usize - keep;
        let mut floats = Vec::with_capacity(keep * fl);
        let mut stamps = Vec::with_capacity(keep);
        let mut rec = vec![0u8; rec_bytes as usize];
        for j in 0..count as usize {
            r.read_exact(&mut rec)
                .map_err(|e| format!("{name}: record {j}: {e}"))?;
            if j < skip {
                continue;
            }
            for c in rec[..fl * 4].chunks_exact(4) {
                let x = f32::from_le_bytes(c.try_into().unwrap());
                if !x.is_finite() {
                    return Err(format!("{name}: record {j} holds a non-finite value"));
                }
                floats.push(x);
            }
            let stamp = u64::from_le_bytes(rec[fl * 4..].try_into().unwrap());
            if stamp >= inserted {
                return Err(format!(
                    "{name}: record {j} is stamped {stamp}, past the {inserted} steps inserted"
                ));
            }
            stamps.push(stamp);
        }
        let (n, o, a) = (self.n, self.obs_dim, self.act_dim);
        for (rec, &stamp) in floats.chunks_exact(fl).zip(&stamps) {
            let k = self.next;
            let (obs, rest) = rec.split_at(n * fo);
            let (next_obs, rest) = rest.split_at(n * fo);
            let (act, rest) = rest.split_at(n * a);
            let (reward, rest) = rest.split_at(n);
            for (to, from) in [(&mut self.obs, obs), (&mut self.next_obs, next_obs)] {
                let slot = &mut to[k * n * o..(k + 1) * n * o];
                for (i, agent) in from.chunks_exact(fo).enumerate() {
                    slot[i * o..i * o + fo].copy_from_slice(agent);
                    slot[i * o + fo..(i + 1) * o].fill(0.0);
                }
            }
            self.act[k * n * a..(k + 1) * n * a].copy_from_slice(act);
            self.reward[k * n..(k + 1) * n].copy_from_slice(reward);
            self.team_reward[k] = rest[0];
            self.not_done[k] = rest[1];
            self.stamp[k] = stamp;
            self.next = (k + 1) % self.capacity;
            self.len = (self.len + 1).min(self.capacity);
        }
        self.inserted = self.inserted.max(inserted);
        Ok(keep)
    }

    /// Draws `batch` steps uniformly (with replacement) into `mb`, agent-major.
    pub fn sample(&mut self, batch: usize, mb: &mut Minibatch) {
        self.sample_part(batch, 0..batch, mb);
    }

    /// Fills columns `cols` of a minibatch of `batch` (sized here) with uniform draws from
    /// this pool, leaving the other columns as they are: how a batch is drawn partly from
    /// the replay pool and partly from the volition share buffer pool.
    pub fn sample_part(&mut self, batch: usize, cols: std::ops::Range<usize>, mb: &mut Minibatch) {
        assert!(self.len > 0, "sampling an empty pool");
        let (n, o, a) = (self.n, self.obs_dim, self.act_dim);
        let idx: Vec<(usize, usize)> = cols
            .map(|j| (j, (self.rng.next_u64() % self.len as u64) as usize))
            .collect();
        mb.batch = batch;
        for v in [&mut mb.obs, &mut mb.next_obs] {
            v.resize(n * batch * o, 0.0);
        }
        mb.act.resize(n * batch * a, 0.0);
        mb.reward.resize(n * batch, 0.0);
        mb.team_reward.resize(batch, 0.0);
        mb.not_done.resize(batch, 0.0);
        let mut age = 0u64;
        let drawn = idx.len();
        for &(j, k) in &idx {
            age += self.inserted - 1 - self.stamp[k];
            for i in 0..n {
                let src = (k * n + i) * o;
                let dst = (i * batch + j) * o;
                mb.obs[dst..dst + o].copy_from_slice(&self.obs[src..src + o]);
                mb.next_obs[dst..dst + o].copy_from_slice(&self.next_obs[src..src + o]);
                let (sa, da) = ((k * n + i) * a, (i * batch + j) * a);
                mb.act[da..da + a].copy_from_slice(&self.act[sa..sa + a]);
                mb.reward[i * batch + j] = self.reward[k * n + i];
            }
            mb.team_reward[j] = self.team_reward[k];
            mb.not_done[j] = self.not_done[k];
        }
        self.last_age = age as f64 / drawn.max(1) as f64;
    }

    /// Appends the steps of `b` for which `keep` holds (the batch is one this pool's
    /// shape takes, already validated); returns how many.
    pub fn insert_where(
        &mut self,
        b: &TransitionBatch,
        keep: impl Fn(usize) -> bool,
    ) -> Result<usize, String> {
        let steps: Vec<usize> = (0..b.steps as usize).filter(|&s| keep(s)).collect();
        if steps.is_empty() {
            return Ok(0);
        }
        if steps.len() == b.steps as usize {
            return self.insert_decoded(b);
        }
        let (n, o, a) = (b.n_agents as usize, b.obs_dim as usize, b.act_dim as usize);
        let pick = |v: &[f32], w: usize| -> Vec<f32> {
            steps
                .iter()
                .flat_map(|&s| v.get(s * w..(s + 1) * w).unwrap_or(&[]).iter().copied())
                .collect()
        };
        let part = TransitionBatch {
            steps: steps.len() as u32,
            obs: pick(&b.obs, n * o),
            act: pick(&b.act, n * a),
            reward: pick(&b.reward, n),
            team_reward: pick(&b.team_reward, 1),
            next_obs: pick(&b.next_obs, n * o),
            terminal: steps
                .iter()
                .map(|&s| b.terminal.get(s) == Some(&true))
                .collect(),
            volition: steps
                .iter()
                .filter_map(|&s| b.volition.get(s).copied())
                .collect(),
            ..b.clone()
        };
        self.insert_decoded(&part)
    }

    /// Copies `count` uniform draws of `from` into this pool (FRE-CI's refill of the
    /// volition pool from the replay pool).
    pub fn refill_from(&mut self, from: &mut Replay, count: usize) {
        if from.is_empty() || count == 0 {
            return;
        }
        let mut mb = Minibatch::default();
        from.sample(count, &mut mb);
        let (n, o, a) = (self.n, self.obs_dim, self.act_dim);
        // The minibatch is agent-major; the pool holds step-major records.
        for j in 0..count {
            let k = self.next;
            for i in 0..n {
                let (src, dst) = ((i * count + j) * o, (k * n + i) * o);
                self.obs[dst..dst + o].copy_from_slice(&mb.obs[src..src + o]);
                self.next_obs[dst..dst + o].copy_from_slice(&mb.next_obs[src..src + o]);
                let (sa, da) = ((i * count + j) * a, (k * n + i) * a);
                self.act[da..da + a].copy_from_slice(&mb.act[sa..sa + a]);
                self.reward[k * n + i] = mb.reward[i * count + j];
            }
            self.team_reward[k] = mb.team_reward[j];
            self.not_done[k] = mb.not_done[j];
            self.stamp[k] = self.inserted;
            self.inserted += 1;
            self.next = (k + 1) % self.capacity;
            self.len = (self.len + 1).min(self.capacity);
        }
    }
}
