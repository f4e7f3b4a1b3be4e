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

    /// Appends every step of a validated batch. Refuses, naming the mismatch, a batch whose
    /// shape is not this pool's (a peer with another scenario), and inserts nothing then.
    pub fn insert(&mut self, b: &TransitionBatch) -> Result<usize, String> {
        let want = (self.n, self.obs_dim, self.act_dim);
        let got = (b.n_agents as usize, b.obs_dim as usize, b.act_dim as usize);
        if got != want {
            return Err(format!(
                "batch has (agents, obs, act) = {got:?}, this learner's pool holds {want:?}"
            ));
        }
        b.validate().map_err(|e| e.to_string())?;
        let (n, o, a) = want;
        for s in 0..b.steps as usize {
            let k = self.next;
            self.obs[k * n * o..(k + 1) * n * o]
                .copy_from_slice(&b.obs[s * n * o..(s + 1) * n * o]);
            self.next_obs[k * n * o..(k + 1) * n * o]
                .copy_from_slice(&b.next_obs[s * n * o..(s + 1) * n * o]);
            self.act[k * n * a..(k + 1) * n * a]
                .copy_from_slice(&b.act[s * n * a..(s + 1) * n * a]);
            self.reward[k * n..(k + 1) * n].copy_from_slice(&b.reward[s * n..(s + 1) * n]);
            self.team_reward[k] = b.team_reward[s];
            self.not_done[k] = if b.terminal[s] { 0.0 } else { 1.0 };
            self.next = (k + 1) % self.capacity;
            self.len = (self.len + 1).min(self.capacity);
        }
        Ok(b.steps as usize)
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
        for (j, &k) in idx.iter().enumerate() {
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
    }
}
