//! The replay pool (the paper's REBP) of one team: a ring of the last `capacity` steps,
//! sampled uniformly into agent-major minibatches.

use crate::maddpg::Minibatch;
use usg_bus_schema::TransitionBatch;
use usg_sim::rng::Rng;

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

    /// Draws `batch` steps uniformly (with replacement) into `mb`, agent-major.
    pub fn sample(&mut self, batch: usize, mb: &mut Minibatch) {
        assert!(self.len > 0, "sampling an empty pool");
        let (n, o, a) = (self.n, self.obs_dim, self.act_dim);
        let idx: Vec<usize> = (0..batch)
            .map(|_| (self.rng.next_u64() % self.len as u64) as usize)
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
        for (j, &k) in idx.iter().enumerate() {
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
        self.last_age = age as f64 / batch.max(1) as f64;
    }
}
