//! The Continuous Interaction (CI) mechanism's learning side (paper section 3.2, eqs.
//! 11–20, Algorithm 1): the interaction history D_CI, the reward R_CI of each interaction,
//! and the interaction strategy μ_CI fitted to it.
//!
//! Read top to bottom, [`CiLearner::add`] and [`CiLearner::update`] are Algorithm 1:
//!
//! 1. an actor's finished request arrives as a [`CiRecord`] (lines 6–8: the group
//!    perceived, asked, and the exchange joined D_CI);
//! 2. R_in = ρ_in·E_v + B_k (eq. 17, line 9), with E_v the metres of UGV position error
//!    the answer removed and B_k the initial interactive learning reward B after k
//!    answered interactions of the run, attenuated by Table 1's weight-adjusting factor λ
//!    once every η·N interactions (η the attenuation step size, N the attenuation base):
//!    B_k = B·λ^(k / (η·N)) — with Table 1's values a factor 0.96 every 6 interactions,
//!    so that σ·B_k falls under the default request cost after about 980 (see
//!    [`CiConfig::b_k`]);
//! 3. R_st = ρ_st·E_e (eq. 18, line 13), with E_e the team reward the intention's window
//!    brought over what the group gets on its own: Σ_window (r_t − r̄), r̄ the running mean
//!    team reward per step of the episodes reported;
//! 4. R_CI = σ·R_in + (1 − σ)·R_st (eq. 16, line 14);
//! 5. μ_CI^{t+1} = E_t(D_CI^{t+1}) (eq. 15, line 12): μ_CI regresses R_CI on the
//!    requesting UAV's inputs, so its output is the expected value of asking in that
//!    situation; the actors ask where it exceeds the request cost (eq. 20's argmax over
//!    ask / do not ask, with a do-not-ask value of 0 and a cost per request). D_CI keeps
//!    each row's earned part (R_CI less σ·B_k) and a regression step adds σ·B at the
//!    step's k, so that μ_CI's value fades with B rather than with the rows' turnover.
//!
//! Departures and decisions (docs/acs-acl.md has them all, with reasons):
//! * E_t, E_v and E_e are left undefined by the paper; they are the measures above.
//! * μ_CI is one network per UAV (a [`StackedMlp`] of six), 9 → 64 → 32 → 1, LeakyReLU
//!   (slope 0.01), Softplus: its output is read as a value ≥ 0 in units of
//!   `value_scale` reward, so that R_CI of a few thousand early and a few units late are
//!   both in a range the net fits.
//! * B = 2600 against per-step rewards near 1 would swamp the UAVs' own learning, so R_CI
//!   trains μ_CI only, never the actors or critics.

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use usg_bus_schema::{self as bus, CI_FEATURES, CiRecord, Team};
use usg_policy::{Adam, MU_CI, MU_CI_RULE, StackedMlp, WeightsError, mu_ci_config, tensor_vec};
use usg_sim::rng::Rng;

/// The CI settings (`[ci]` in a learner config). Table 1's values are the defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CiConfig {
    /// Initial interactive learning reward B. Table 1: 2600.
    pub b: f64,
    /// Weight σ of R_in against R_st, in [0, 1]. Table 1: 0.3.
    pub sigma: f64,
    /// ρ_in, the weight of E_v in R_in. Table 1: 0.16.
    pub rho_in: f64,
    /// ρ_st, the weight of E_e in R_st. Table 1: 0.22.
    pub rho_st: f64,
    /// Table 1's attenuation step size η: with the attenuation base N, B is multiplied by
    /// the weight-adjusting factor once every η·N answered interactions. Table 1: 1e-4.
    pub attenuation_step: f64,
    /// Table 1's attenuation base N (answered interactions). Table 1: 60,000. The paper's
    /// 6,000 episodes at this project's ~9 requests an episode make about 54,000.
    pub attenuation_base: f64,
    /// Table 1's weight-adjusting factor λ, in (0, 1]: B's factor per attenuation step
    /// (1: B never fades). Table 1: 0.96.
    pub weight_adjust: f64,
    /// The linear schedule of earlier builds, B_k = B·max(0, 1 − attenuation·k), used
    /// instead of the one above where a config names it (run folders written before it).
    /// Default: none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub attenuation: Option<f64>,
    /// What a request costs, in R_CI units: a UAV asks where μ_CI's value exceeds it.
    /// Default 1 (about 20 m of position error removed, at Table 1's σ and ρ_in, with
    /// nothing gained in reward). The paper has no cost; without one, asking always pays.
    pub request_cost: f64,
    /// Probability of asking at a decision where μ_CI says no, so that D_CI keeps seeing
    /// what asking brings. Default 0.05.
    pub explore: f64,
    /// R_CI units per unit of μ_CI's output. Default 100.
    pub value_scale: f64,
    /// μ_CI's learning rate. Default 1e-3.
    pub lr: f32,
    /// Rows per UAV in a μ_CI update. Default 64.
    pub batch: usize,
    /// Rows D_CI keeps per UAV, the oldest leaving first. Default 20,000.
    pub capacity: usize,
    /// μ_CI updates per record received. Default 1.
    pub updates_per_record: f64,
}

impl Default for CiConfig {
    fn default() -> Self {
        CiConfig {
            b: 2600.0,
            sigma: 0.3,
            rho_in: 0.16,
            rho_st: 0.22,
            attenuation_step: 1e-4,
            attenuation_base: 60_000.0,
            weight_adjust: 0.96,
            attenuation: None,
            request_cost: 1.0,
            explore: 0.05,
            value_scale: 100.0,
            lr: 1e-3,
            batch: 64,
            capacity: 20_000,
            updates_per_record: 1.0,
        }
    }
}

impl CiConfig {
    pub fn validate(&self) -> Result<(), String> {
        let range = |name: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(format!("`ci.{name}` = {v} is outside [{lo}, {hi}]"))
            }
        };
        range("b", self.b, 0.0, 1e9)?;
        range("sigma", self.sigma, 0.0, 1.0)?;
        range("rho_in", self.rho_in, 0.0, 1e6)?;
        range("rho_st", self.rho_st, 0.0, 1e6)?;
        range("attenuation_step", self.attenuation_step, 1e-12, 1.0)?;
        range("attenuation_base", self.attenuation_base, 1e-6, 1e12)?;
        range("weight_adjust", self.weight_adjust, 1e-12, 1.0)?;
        if let Some(a) = self.attenuation {
            range("attenuation", a, 0.0, 1.0)?;
        }
        range("request_cost", self.request_cost, 0.0, 1e9)?;
        range("explore", self.explore, 0.0, 1.0)?;
        range("value_scale", self.value_scale, 1e-6, 1e9)?;
        range("lr", self.lr as f64, 0.0, 1.0)?;
        range("batch", self.batch as f64, 1.0, 4096.0)?;
        range("capacity", self.capacity as f64, 1.0, 1e8)?;
        range("updates_per_record", self.updates_per_record, 0.0, 1000.0)?;
        Ok(())
    }

    /// B after `k` answered interactions: B·λ^(k / (η·N)), or the linear schedule where
    /// `attenuation` is set.
    pub fn b_k(&self, k: u64) -> f64 {
        match self.attenuation {
            Some(a) => self.b * (1.0 - a * k as f64).max(0.0),
            None => {
                let steps = k as f64 / (self.attenuation_step * self.attenuation_base);
                self.b * self.weight_adjust.powf(steps)
            }
        }
    }
}

/// R_CI and its parts for one record.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CiReward {
    pub e_v: f64,
    pub e_e: f64,
    pub b_k: f64,
    pub r_in: f64,
    pub r_st: f64,
    pub r_ci: f64,
}

/// D_CI for one UAV: inputs and the earned part of R_CI (R_CI less σ·B_k), a ring.
#[derive(Debug, Clone, Default)]
struct Rows {
    x: Vec<[f32; CI_FEATURES]>,
    y: Vec<f32>,
    next: usize,
}

impl Rows {
    fn push(&mut self, cap: usize, x: [f32; CI_FEATURES], y: f32) {
        if self.x.len() < cap {
            self.x.push(x);
            self.y.push(y);
        } else {
            self.x[self.next] = x;
            self.y[self.next] = y;
            self.next = (self.next + 1) % cap;
        }
    }
}

/// What the CI learner reports.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CiStats {
    pub loss: f32,
    pub value_mean: f32,
}

/// μ_CI, its optimiser and D_CI.
#[derive(Debug, Clone)]
pub struct CiLearner {
    pub cfg: CiConfig,
    net: StackedMlp,
    opt: Adam,
    rows: Vec<Rows>,
    /// Interactions answered so far over the run (k of B_k).
    pub interactions: u64,
    /// Records received so far.
    pub records: u64,
    /// r̄: the running mean team reward per step of the episodes reported (E_e's baseline).
    pub baseline: f64,
    /// Episodes seen by the baseline.
    episodes: u64,
    /// μ_CI updates due but not yet made.
    owed: f64,
    pub updates: u64,
    rng: Rng,
    device: Device,
}

impl CiLearner {
    pub fn new(cfg: CiConfig, n_uav: usize, seed: u64, device: &Device) -> CiLearner {
        let net = mu_ci_config(n_uav).init(seed ^ 0xc1c1, device);
        CiLearner {
            opt: Adam::new(cfg.lr, &net.params()),
            net,
            rows: vec![Rows::default(); n_uav],
            interactions: 0,
            records: 0,
            baseline: 0.0,
            episodes: 0,
            owed: 0.0,
            updates: 0,
            rng: Rng::new(seed, 0xc1),
            device: device.clone(),
            cfg,
        }
    }

    /// An episode's mean team reward per step, into E_e's baseline r̄ (a running mean over
    /// the last ~100 episodes).
    pub fn observe_episode(&mut self, team_reward_per_step: f64) {
        if !team_reward_per_step.is_finite() {
            return;
        }
        self.episodes += 1;
        let rate = 0.01f64.max(1.0 / self.episodes as f64);
        self.baseline += rate * (team_reward_per_step - self.baseline);
    }

    /// R_CI of a record (eqs. 16–18), at the run's current interaction count.
    pub fn reward(&self, r: &CiRecord) -> CiReward {
        let c = &self.cfg;
        let e_v = if r.answered { r.info_gain_m } else { 0.0 };
        let e_e = if r.answered {
            r.window_reward - self.baseline * r.window_steps as f64
        } else {
            0.0
        };
        let b_k = c.b_k(self.interactions);
        let r_in = c.rho_in * e_v + b_k;
        let r_st = c.rho_st * e_e;
        CiReward {
            e_v,
            e_e,
            b_k,
            r_in,
            r_st,
            r_ci: c.sigma * r_in + (1.0 - c.sigma) * r_st,
        }
    }

    /// A finished request joins D_CI: one row per requesting UAV, its input and R_CI.
    /// Returns the reward, and makes the updates it is owed due.
    pub fn add(&mut self, r: &CiRecord) -> CiReward {
        let w = self.reward(r);
        let y = ((w.r_ci - self.cfg.sigma * w.b_k) / self.cfg.value_scale) as f32;
        for (u, f) in r.uavs.iter().zip(&r.features) {
            let Some(rows) = self.rows.get_mut(*u as usize) else {
                continue;
            };
            let mut x = [0f32; CI_FEATURES];
            x.copy_from_slice(&f[..CI_FEATURES.min(f.len())]);
            rows.push(self.cfg.capacity, x, y);
        }
        self.records += 1;
        if r.answered {
            self.interactions += 1;
        }
        self.owed += self.cfg.updates_per_record;
        w
    }

    /// The μ_CI updates owed, each one regression step of every UAV's net on a batch of
    /// its rows (a UAV with none yet sits out). Returns the last one's stats.
    pub fn update(&mut self) -> Option<CiStats> {
        self.update_at_most(usize::MAX)
    }

    /// [`update`](Self::update), taking at most `max` of the owed steps now; the rest stay
    /// owed.
    pub fn update_at_most(&mut self, max: usize) -> Option<CiStats> {
        let mut last = None;
        let mut taken = 0;
        while self.owed >= 1.0 && taken < max {
            self.owed -= 1.0;
            taken += 1;
            last = self.step().or(last);
        }
        last
    }

    /// One regression step: `Σ_i mean_b (μ_i(x) − y)²` over the UAVs that have rows, y a
    /// row's earned part plus σ·B at the run's interaction count now.
    fn step(&mut self) -> Option<CiStats> {
        let n = self.rows.len();
        let b = self.cfg.batch;
        let bonus =
            (self.cfg.sigma * self.cfg.b_k(self.interactions) / self.cfg.value_scale) as f32;
        if self.rows.iter().all(|r| r.x.is_empty()) {
            return None;
        }
        let mut x = Vec::with_capacity(n * b * CI_FEATURES);
        let mut y = Vec::with_capacity(n * b);
        let mut mask = Vec::with_capacity(n * b);
        for rows in &self.rows {
            for _ in 0..b {
                if rows.x.is_empty() {
                    x.extend([0.0; CI_FEATURES]);
                    y.push(0.0);
                    mask.push(0.0);
                } else {
                    let k = (self.rng.next_u64() % rows.x.len() as u64) as usize;
                    x.extend(rows.x[k]);
                    y.push(rows.y[k] + bonus);
                    mask.push(1.0);
                }
            }
        }
        let dev = &self.device;
        let t = |v: Vec<f32>, w: usize| Tensor::<3>::from_data(TensorData::new(v, [n, b, w]), dev);
        let (x, y, mask) = (t(x, CI_FEATURES), t(y, 1), t(mask, 1));
        let tracked = self.net.tracked();
        let q = tracked.forward(x.autodiff());
        let value_mean = scalar(q.clone().inner().mean());
        let err = (q - y.autodiff()) * mask.autodiff();
        // Per UAV a batch mean, summed over the UAVs: each net sees its own loss.
        let loss = (err.clone() * err).mean().mul_scalar(n as f32);
        let grads = loss.clone().backward();
        let g = StackedMlp::clip_grad_norm(tracked.grads(&grads), 20.0);
        let loss = scalar(loss.inner()) / n as f32;
        // The tracked copy shares the net's storage: gone, Adam writes it in place.
        drop((tracked, grads));
        self.opt.step(&mut self.net, g);
        self.updates += 1;
        Some(CiStats { loss, value_mean })
    }

    /// μ_CI and the decision rule as a weights message of `version` (team UAV, algorithm
    /// `mu-ci`).
    pub fn weights(&self, version: u64) -> bus::Weights {
        let mut tensors = self.net.to_bus(MU_CI);
        tensors.push(bus::Tensor {
            name: MU_CI_RULE.into(),
            shape: vec![3],
            data: vec![
                self.cfg.request_cost as f32,
                self.cfg.explore as f32,
                self.cfg.value_scale as f32,
            ],
        });
        bus::Weights {
            team: Team::Uav,
            version,
            algo: "mu-ci".into(),
            incarnation: 0,
            scenario: String::new(),
            tensors,
        }
    }

    /// What a checkpoint holds: μ_CI and its decision rule, its optimiser's moments, and
    /// the counters
    /// (`[interactions, records, updates, opt steps]`, the baseline as f64 bits).
    pub fn state(&self) -> (Vec<bus::Tensor>, Vec<u64>) {
        // The weights with their rule (what `usg eval` asks with), then the moments.
        let mut t = self.weights(0).tensors;
        t.extend(self.opt.to_bus("mu_ci_opt"));
        let counters = vec![
            self.interactions,
            self.records,
            self.updates,
            self.opt.t,
            self.baseline.to_bits(),
        ];
        (t, counters)
    }

    /// Restores what [`state`](Self::state) saved. D_CI itself is not kept: it refills.
    pub fn load_state(&mut self, t: &[bus::Tensor], c: &[u64]) -> Result<(), WeightsError> {
        self.net = StackedMlp::from_bus(&self.net.cfg.clone(), t, MU_CI, &self.device)?;
        self.opt.load_bus(t, "mu_ci_opt")?;
        let get = |k: usize| c.get(k).copied().unwrap_or(0);
        self.interactions = get(0);
        self.records = get(1);
        self.updates = get(2);
        self.opt.t = get(3);
        self.baseline = f64::from_bits(get(4));
        if !self.baseline.is_finite() {
            self.baseline = 0.0;
        }
        Ok(())
    }

    /// μ_CI's value (in R_CI units) for UAV `i`'s input `x`, as the actors compute it.
    pub fn value(&self, i: usize, x: &[f32; CI_FEATURES]) -> f64 {
        let n = self.rows.len();
        let mut v = vec![0.0f32; n * CI_FEATURES];
        v[i * CI_FEATURES..(i + 1) * CI_FEATURES].copy_from_slice(x);
        let out = self.net.forward(Tensor::from_data(
            TensorData::new(v, [n, 1, CI_FEATURES]),
            &self.device,
        ));
        tensor_vec(&out)[i] as f64 * self.cfg.value_scale
    }
}

fn scalar(t: Tensor<1>) -> f32 {
    tensor_vec(&t).first().copied().unwrap_or(f32::NAN)
}
