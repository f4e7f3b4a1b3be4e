//! One team's multi-agent DDPG learner: MADDPG, PDRM-MADDPG and IL-DDPG are settings of it.
//!
//! Read top to bottom, [`TeamLearner::update`] is the algorithm box:
//!
//! 1. `a' = π'(o')` for every agent (target actors);
//! 2. `y = r + γ·Q'(s', a')` and the critic loss `(Q(s, a) − y)²` (eq. 7) for every agent's
//!    critic, then the same for the PD-Critic on `(o_i, a_i)` and the member reward (eq. 9)
//!    when PDRM is on;
//! 3. the actor gradient: agent i's action replaced by `π_i(o_i)` in its critic's input,
//!    loss `−(α1·Q_PB + α2·Q_PD)` (eq. 10; plain MADDPG is α1 = 1, no PD);
//! 4. soft update of every target network with τ.
//!
//! Optional levers from TD3 / MATD3, all off in the paper preset: clipped double Q-learning
//! (`twin_critics`), target-policy smoothing (`target_noise`), delayed actor and target
//! updates (`policy_delay`), and an L2 penalty on the actor's pre-tanh output (`action_l2`)
//! against tanh saturation. And one from weight averaging: `actor_average`, a Polyak average
//! of the actors' parameters that becomes the team's deployed policy, so that a run's final
//! policy is the mean of its last few thousand updates rather than wherever the last one
//! landed.
//!
//! | setting | critic input | critic reward | PD-Critic |
//! |---|---|---|---|
//! | MADDPG (UAVs) | all observations and actions | whole (team) + member reward | – |
//! | PDRM-MADDPG (UAVs) | all observations and actions | whole (team) reward | member reward, own `(o_i, a_i)` |
//! | IL-DDPG (UGVs, scenario 1) | own `(o_i, a_i)` | own reward | – |
//! | MADDPG (UGVs, scenario 2) | both UGVs' observations and actions | own reward | – |
//!
//! Departures from the paper, and why:
//! * The critics of all agents of a team are one [`StackedMlp`]: one batched matmul per
//!   layer instead of one per agent. Each agent's critic still has its own parameters and
//!   sees only its own loss: the stack's loss is the *sum* over agents of each agent's
//!   batch-mean loss, so each agent's gradient (and its clipping norm) is the one of its own
//!   loss, as if it were trained alone.
//! * MADDPG's critic reward is the agent's whole reward (team + member) so that MADDPG and
//!   PDRM-MADDPG learn from the same signal and differ only in how it is decomposed.
//! * Episodes end only at the time limit, so targets always bootstrap (`not_done` is kept
//!   for scenarios that end early).

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use usg_bus_schema as bus;
use usg_policy::ale::{AleNet, AleShape};
use usg_policy::{
    ACTOR, Adam, MlpConfig, StackedMlp, WeightsError, actor_config, pb_critic_config,
    pd_critic_config, tensor_vec,
};
use usg_sim::rng::Rng;

/// The checkpoint name of the averaged actors (`actor_average`): the deployed policy
/// where a checkpoint holds it.
pub const ACTOR_AVG: &str = "actor_avg";

/// The name the deployed policy has among a team's checkpoint tensors: [`ACTOR_AVG`]
/// where they hold averaged actors, else [`ACTOR`].
pub fn policy_prefix(tensors: &[bus::Tensor]) -> &'static str {
    let avg = format!("{ACTOR_AVG}.");
    if tensors.iter().any(|t| t.name.starts_with(&avg)) {
        ACTOR_AVG
    } else {
        ACTOR
    }
}

/// What the (PB-)critic of each agent sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum CriticInput {
    /// Every agent's observation and action (centralised training).
    Joint,
    /// The agent's own observation and action (independent learners).
    Local,
}

/// Which reward the (PB-)critic learns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum CriticReward {
    /// The team's whole reward (PDRM's PB-Critic).
    Team,
    /// Team plus the agent's own member reward (MADDPG for the UAVs).
    TeamPlusOwn,
    /// The agent's own reward (the UGVs).
    Own,
}

/// The hyper-parameters of one team's DDPG-style learner. The defaults are what learned
/// best here (docs/results.md); [`Hyper::paper`] is Table 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Hyper {
    /// Discount γ per 0.1 s step. Default 0.99 (a 10 s horizon); Table 1: 0.98 (5 s).
    pub gamma: f32,
    /// Soft-update rate τ. Default 0.01 (Table 1, "inertial update rate").
    pub tau: f32,
    /// Actor learning rate. Default 1e-4; Table 1: 1e-3.
    pub actor_lr: f32,
    /// Critic learning rate. Default 1e-3; Table 1: 1e-4. A critic slower than its actor
    /// lets the actor chase an inaccurate Q (docs/results.md).
    pub critic_lr: f32,
    /// PDRM's weight of the PB-Critic's gradient, α1. Default 1 (the paper's choice for the
    /// cooperative case, section 3.1).
    pub alpha1: f32,
    /// PDRM's weight of the PD-Critic's gradient, α2. Default 1 (as α1).
    pub alpha2: f32,
    /// Clip each agent's gradient of each network to this L2 norm before Adam (0: no
    /// clipping). Default 20; the paper says nothing (the paper preset: 0).
    pub max_grad_norm: f32,
    /// Target-policy smoothing (TD3): standard deviation of the Gaussian noise added to the
    /// target actions `a' = π'(o')`, in action units. Default 0 (off).
    pub target_noise: f32,
    /// Target-policy smoothing: the noise is clipped to ±this. Default 0.5.
    pub target_noise_clip: f32,
    /// Delayed policy updates (TD3): the actors and the targets are updated every this many
    /// critic updates. Default 1 (every update).
    pub policy_delay: u32,
    /// L2 penalty on the actors' pre-tanh output, per agent: keeps actions off the flat
    /// ends of tanh. Default 0 (off).
    pub action_l2: f32,
    /// Clipped double Q-learning (TD3 / MATD3): a second critic of each kind, trained on
    /// the same targets, and the target value the smaller of the two; the actor follows the
    /// first. Costs a second critic regression per update. Default false.
    pub twin_critics: bool,
    /// Polyak rate of an averaged copy of the actors, per actor step: `θ̄ ← θ̄ + rate·(θ − θ̄)`
    /// (0: off). When on, the averaged actors are the team's policy everywhere outside the
    /// gradient step: published to the rollout actors, validated, frozen into the opponent
    /// pool and loaded by `usg eval` from a checkpoint; the online actors (what the gradient
    /// moves, and what the target actors follow) stay in the checkpoint for resuming.
    /// 0.001 averages over about the last 1,000 updates (4 episodes at 1/8 updates per
    /// step); smaller is smoother and lags more. Default 0.
    pub actor_average: f32,
    /// Penultimate normalisation (Bjorck et al., ICLR 2022): the last hidden layer of every
    /// actor and critic of the team divided by its root mean square before the output
    /// layer ([`usg_policy::MlpConfig::feature_norm`]), so that neither the actors'
    /// pre-tanh outputs nor the values grow with the features. Not applied to the ALE
    /// policy's nets. Default false.
    pub feature_norm: bool,
}

impl Default for Hyper {
    fn default() -> Self {
        Hyper {
            gamma: 0.99,
            tau: 0.01,
            actor_lr: 1e-4,
            critic_lr: 1e-3,
            alpha1: 1.0,
            alpha2: 1.0,
            max_grad_norm: 20.0,
            target_noise: 0.0,
            target_noise_clip: 0.5,
            policy_delay: 1,
            action_l2: 0.0,
            twin_critics: false,
            actor_average: 0.0,
            feature_norm: false,
        }
    }
}

impl Hyper {
    /// Table 1 of the paper as it stands: γ 0.98, τ 0.01, actor lr 1e-3, critic lr 1e-4,
    /// α1 = α2 = 1, no clipping, no TD3 levers.
    pub fn paper() -> Hyper {
        Hyper {
            gamma: 0.98,
            actor_lr: 1e-3,
            critic_lr: 1e-4,
            max_grad_norm: 0.0,
            ..Hyper::default()
        }
    }
}

/// The shape and algorithm of one team's learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TeamSpec {
    /// Algorithm name, as it goes into weights messages.
    pub algo: String,
    pub n: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub critic_input: CriticInput,
    pub critic_reward: CriticReward,
    /// PDRM's PD-Critic on the member reward.
    pub pd_critic: bool,
}

/// One sampled minibatch, agent-major.
///
/// # Shapes
/// * `obs`, `next_obs`: `[n, B, obs_dim]`
/// * `act`: `[n, B, act_dim]`
/// * `reward`: `[n, B]` (member reward for UAVs, own reward for UGVs)
/// * `team_reward`: `[B]`
/// * `not_done`: `[B]` (0 where the episode ended without a time limit)
#[derive(Debug, Clone, Default)]
pub struct Minibatch {
    pub batch: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub reward: Vec<f32>,
    pub team_reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub not_done: Vec<f32>,
}

impl Minibatch {
    /// A minibatch of `batch` transitions of `spec`'s shapes with values uniform in
    /// [−1, 1) drawn from `rng`, none terminal: for benchmarks and tests.
    pub fn random(spec: &TeamSpec, batch: usize, rng: &mut Rng) -> Minibatch {
        let mut v = |len: usize| -> Vec<f32> { (0..len).map(|_| rng.symmetric_f32()).collect() };
        let (n, o, a) = (spec.n, spec.obs_dim, spec.act_dim);
        Minibatch {
            batch,
            obs: v(n * batch * o),
            act: v(n * batch * a),
            reward: v(n * batch),
            team_reward: v(batch),
            next_obs: v(n * batch * o),
            not_done: vec![1.0; batch],
        }
    }
}

/// Losses and diagnostics of one update, for metrics. Losses are per agent (the mean over
/// agents of each agent's batch-mean loss).
#[derive(Debug, Clone, Copy, Default)]
pub struct UpdateStats {
    pub critic_loss: f32,
    pub pd_loss: f32,
    /// Mean of the (weighted) critic value of the actors' actions.
    pub actor_q: f32,
    /// Mean (PB-)critic value `Q(s, a)` of the sampled transitions.
    pub q_mean: f32,
    /// Gradient L2 norms before clipping, mean over agents: (PB-)critic, PD-Critic, actor.
    /// The actor's is 0 on an update that skipped the actor (`policy_delay`).
    pub critic_grad_norm: f32,
    pub pd_grad_norm: f32,
    pub actor_grad_norm: f32,
    /// Fraction of the actors' actions on the batch with |μ| > 0.99 (tanh saturation).
    pub saturated: f32,
    /// 1 when this update stepped the actors, else 0.
    pub actor_stepped: f32,
    /// Optimiser steps of this update left out because their loss or gradient was not
    /// finite (critic, twin, PD-Critic, actor): the networks keep their last finite
    /// parameters, and nothing non-finite reaches the weights or a checkpoint.
    pub nonfinite_skipped: u32,
}

/// A critic stack, its target and its optimiser.
#[derive(Debug, Clone)]
struct Critic {
    q: StackedMlp,
    target: StackedMlp,
    opt: Adam,
    /// The second critic of clipped double Q-learning (TD3), if on.
    twin: Option<Box<Critic>>,
}

impl Critic {
    fn new(cfg: MlpConfig, seed: u64, lr: f32, device: &Device, twin: bool) -> Critic {
        let q = cfg.init(seed, device);
        Critic {
            target: q.clone(),
            opt: Adam::new(lr, &q.params()),
            twin: twin.then(|| Box::new(Critic::new(cfg, seed ^ 0x7717, lr, device, false))),
            q,
        }
    }

    /// The target value `Q'(x)`: with a twin, the smaller of the two targets.
    fn target_value(&self, x: Tensor<3>) -> Tensor<3> {
        let q = self.target.forward(x.clone());
        match &self.twin {
            Some(t) => q.min_pair(t.target.forward(x)),
            None => q,
        }
    }

    /// The targets' soft update; returns the parameters copied rather than written in place.
    fn soft_update(&mut self, tau: f32) -> usize {
        let twin = match &mut self.twin {
            Some(t) => t.target.soft_update(&t.q, tau),
            None => 0,
        };
        self.target.soft_update(&self.q, tau) + twin
    }

    /// Parameters its optimisers (and its twin's) updated through a copy ([`Adam::copies`]).
    fn copies(&self) -> u64 {
        self.opt.copies + self.twin.as_ref().map_or(0, |t| t.copies())
    }

    /// The critic and its twin with their checkpoint names: `name`, `{name}2`.
    fn heads(&self, name: &str) -> Vec<(String, &Critic)> {
        let mut v = vec![(name.to_string(), self)];
        if let Some(t) = &self.twin {
            v.push((format!("{name}2"), t.as_ref()));
        }
        v
    }
}

/// A team's actors: the paper's actor stack, or the ALE policy (`acs-acl`, `fre-ci`),
/// behind the handful of operations an update needs.
#[derive(Debug, Clone)]
pub enum ActorNet {
    Mlp(StackedMlp),
    Ale(AleNet),
}

impl ActorNet {
    /// # Shapes
    /// * `x`: `[n, B, obs_dim]` (the ALE policy's ends with the channel) → `[n, B, act]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.activate_output(self.forward_pre(x))
    }

    /// The actions before the output tanh.
    pub fn forward_pre(&self, x: Tensor<3>) -> Tensor<3> {
        match self {
            ActorNet::Mlp(m) => m.forward_pre(x),
            ActorNet::Ale(a) => a.forward_pre(x).0,
        }
    }

    pub fn activate_output(&self, pre: Tensor<3>) -> Tensor<3> {
        match self {
            ActorNet::Mlp(m) => m.activate_output(pre),
            ActorNet::Ale(a) => a.activate_output(pre),
        }
    }

    pub fn tracked(&self) -> ActorNet {
        match self {
            ActorNet::Mlp(m) => ActorNet::Mlp(m.tracked()),
            ActorNet::Ale(a) => ActorNet::Ale(a.tracked()),
        }
    }

    pub fn params(&self) -> Vec<Tensor<3>> {
        match self {
            ActorNet::Mlp(m) => m.params(),
            ActorNet::Ale(a) => a.params(),
        }
    }

    pub fn grads(&self, grads: &burn::tensor::Gradients) -> Vec<Tensor<3>> {
        match self {
            ActorNet::Mlp(m) => m.grads(grads),
            ActorNet::Ale(a) => a.grads(grads),
        }
    }

    /// One Adam step of these parameters, in place where nothing else holds them.
    fn step(&mut self, opt: &mut Adam, grads: Vec<Tensor<3>>) {
        let params = match self {
            ActorNet::Mlp(m) => m.take_params(),
            ActorNet::Ale(a) => a.take_params(),
        };
        let p = opt.step_params(params, grads);
        match self {
            ActorNet::Mlp(m) => m.set_params(p),
            ActorNet::Ale(a) => a.set_params(p),
        }
    }

    /// Returns the parameters copied rather than written in place.
    pub fn soft_update(&mut self, online: &ActorNet, tau: f32) -> usize {
        match (self, online) {
            (ActorNet::Mlp(t), ActorNet::Mlp(o)) => t.soft_update(o, tau),
            (ActorNet::Ale(t), ActorNet::Ale(o)) => t.soft_update(o, tau),
            _ => unreachable!("a target follows an actor of its own kind"),
        }
    }

    pub fn to_bus(&self, prefix: &str) -> Vec<bus::Tensor> {
        match self {
            ActorNet::Mlp(m) => m.to_bus(prefix),
            ActorNet::Ale(a) => a.to_bus(prefix),
        }
    }

    /// The same kind and shape of actors, from `tensors` named `prefix`.
    fn reload(
        &self,
        t: &[bus::Tensor],
        prefix: &str,
        dev: &Device,
    ) -> Result<ActorNet, WeightsError> {
        Ok(match self {
            ActorNet::Mlp(m) => ActorNet::Mlp(StackedMlp::from_bus(&m.cfg, t, prefix, dev)?),
            ActorNet::Ale(a) => ActorNet::Ale(AleNet::from_bus(&a.shape, t, prefix, dev)?),
        })
    }
}

/// One team's actors, critics, targets and optimisers.
#[derive(Debug, Clone)]
pub struct TeamLearner {
    pub spec: TeamSpec,
    pub hyper: Hyper,
    device: Device,
    actor: ActorNet,
    actor_target: ActorNet,
    actor_opt: Adam,
    /// The Polyak-averaged actors (`actor_average` > 0): the deployed policy.
    actor_avg: Option<ActorNet>,
    pb: Critic,
    pd: Option<Critic>,
    /// `[n, 1, n·act_dim]`: 1 where column j belongs to agent i (joint critics only).
    own_slot: Option<Tensor<3>>,
    /// Gradient updates taken.
    pub updates: u64,
    /// Soft-update parameters written through a copy, their storage being shared (see
    /// [`copies`](Self::copies)).
    soft_copies: u64,
    /// Seed of the target-smoothing noise (drawn from `(seed, updates)`, so a restored
    /// learner draws what the original would have).
    seed: u64,
}

impl TeamLearner {
    pub fn new(spec: TeamSpec, hyper: Hyper, seed: u64, device: &Device) -> TeamLearner {
        Self::with_actors(spec, None, hyper, seed, device)
    }

    /// A learner whose actors are the ALE policy of `ale` where given (its observation
    /// plus channel must be `spec.obs_dim` wide), else the paper's actor stack.
    pub fn with_actors(
        spec: TeamSpec,
        ale: Option<&AleShape>,
        hyper: Hyper,
        seed: u64,
        device: &Device,
    ) -> TeamLearner {
        let (n, o, a) = (spec.n, spec.obs_dim, spec.act_dim);
        let actor = match ale {
            Some(sh) => {
                assert_eq!(
                    sh.obs + sh.channel,
                    o,
                    "the ALE policy's input is the spec's"
                );
                ActorNet::Ale(AleNet::init(sh, seed, device))
            }
            None => ActorNet::Mlp(
                MlpConfig {
                    feature_norm: hyper.feature_norm,
                    ..actor_config(n, o, a)
                }
                .init(seed, device),
            ),
        };
        let normed = |cfg: MlpConfig| MlpConfig {
            feature_norm: hyper.feature_norm,
            ..cfg
        };
        let pb_in = match spec.critic_input {
            CriticInput::Joint => n * (o + a),
            CriticInput::Local => o + a,
        };
        let twin = hyper.twin_critics;
        let pb = Critic::new(
            normed(pb_critic_config(n, pb_in)),
            seed ^ 0x9b,
            hyper.critic_lr,
            device,
            twin,
        );
        let pd = spec.pd_critic.then(|| {
            Critic::new(
                normed(pd_critic_config(n, o + a)),
                seed ^ 0xd7,
                hyper.critic_lr,
                device,
                twin,
            )
        });
        let own_slot = (spec.critic_input == CriticInput::Joint).then(|| {
            let mut m = vec![0.0f32; n * n * a];
            for i in 0..n {
                for k in 0..a {
                    m[i * n * a + i * a + k] = 1.0;
                }
            }
            Tensor::from_data(TensorData::new(m, [n, 1, n * a]), device)
        });
        TeamLearner {
            actor_target: actor.clone(),
            actor_opt: Adam::new(hyper.actor_lr, &actor.params()),
            actor_avg: (hyper.actor_average > 0.0).then(|| actor.clone()),
            actor,
            pb,
            pd,
            own_slot,
            updates: 0,
            soft_copies: 0,
            seed,
            spec,
            hyper,
            device: device.clone(),
        }
    }

    /// The critic input of every agent.
    ///
    /// # Shapes
    /// * `obs` `[n, B, o]`, `act` `[n, B, a]` → `[n, B, n·(o+a)]` (joint) or `[n, B, o+a]`
    fn critic_input(&self, obs: Tensor<3>, act: Tensor<3>) -> Tensor<3> {
        match self.spec.critic_input {
            CriticInput::Local => Tensor::cat(vec![obs, act], 2),
            CriticInput::Joint => {
                let [n, b, _] = obs.dims();
                let joint = |t: Tensor<3>| -> Tensor<3> {
                    let w = t.dims()[2];
                    t.swap_dims(0, 1)
                        .reshape([1, b, n * w])
                        .expand([n, b, n * w])
                };
                Tensor::cat(vec![joint(obs), joint(act)], 2)
            }
        }
    }

    /// One gradient update of every critic and actor of the team, then the soft update.
    pub fn update(&mut self, mb: &Minibatch) -> UpdateStats {
        let (n, o, a, b) = (self.spec.n, self.spec.obs_dim, self.spec.act_dim, mb.batch);
        let dev = &self.device;
        let h = self.hyper;
        let t3 = |v: &[f32], w: usize| {
            Tensor::<3>::from_data(TensorData::new(v.to_vec(), [n, b, w]), dev)
        };
        let obs = t3(&mb.obs, o);
        let act = t3(&mb.act, a);
        let next_obs = t3(&mb.next_obs, o);
        let own_r = t3(&mb.reward, 1);
        let team_r =
            Tensor::<3>::from_data(TensorData::new(mb.team_reward.clone(), [1, b, 1]), dev);
        let not_done = Tensor::<3>::from_data(TensorData::new(mb.not_done.clone(), [1, b, 1]), dev);
        let gamma = h.gamma;

        // 1. Target actions a' = π'(o') (+ clipped noise with target-policy smoothing).
        let mut next_act = self.actor_target.forward(next_obs.clone());
        if h.target_noise > 0.0 {
            let mut rng = Rng::new(self.seed, 0x7a59 ^ self.updates);
            let c = h.target_noise_clip;
            let eps: Vec<f32> = (0..n * b * a)
                .map(|_| (h.target_noise * rng.normal() as f32).clamp(-c, c))
                .collect();
            next_act = (next_act + t3(&eps, a)).clamp(-1.0, 1.0);
        }

        // 2. Critic (PB) regression onto y = r + γ·Q'(s', a').
        let r = match self.spec.critic_reward {
            CriticReward::Team => team_r.clone().expand([n, b, 1]),
            CriticReward::TeamPlusOwn => own_r.clone() + team_r.clone(),
            CriticReward::Own => own_r.clone(),
        };
        let next_in = self.critic_input(next_obs.clone(), next_act.clone());
        let target_q = r + self.pb.target_value(next_in).mul_scalar(gamma) * not_done.clone();
        let x = self.critic_input(obs.clone(), act.clone());
        let clip = h.max_grad_norm;
        // 2b. PD-Critic on (o_i, a_i) and the member reward. The two regressions are
        // independent, so they run on two threads.
        let pd_job = self.pd.as_mut().map(|pd| {
            let next_in = Tensor::cat(vec![next_obs, next_act], 2);
            let x = Tensor::cat(vec![obs.clone(), act.clone()], 2);
            (pd, x, next_in, own_r, not_done)
        });
        let pb = &mut self.pb;
        let (pb_fit, pd_fit) = rayon::join(
            || fit(pb, x.clone(), target_q, clip),
            || match pd_job {
                Some((pd, x, next_in, own_r, not_done)) => {
                    let target_q = own_r + pd.target_value(next_in).mul_scalar(gamma) * not_done;
                    fit(pd, x, target_q, clip)
                }
                None => Fit::default(),
            },
        );
        self.updates += 1;
        let mut stats = UpdateStats {
            critic_loss: pb_fit.loss,
            pd_loss: pd_fit.loss,
            q_mean: pb_fit.q_mean,
            critic_grad_norm: pb_fit.grad_norm,
            pd_grad_norm: pd_fit.grad_norm,
            nonfinite_skipped: pb_fit.skipped + pd_fit.skipped,
            ..Default::default()
        };
        if self.updates % h.policy_delay.max(1) as u64 != 0 {
            return stats;
        }

        // 3. Actor: maximise α1·Q_PB(…, π_i(o_i), …) + α2·Q_PD(o_i, π_i(o_i)).
        if self.step_actor(obs, x, &mut stats) {
            // 4. Soft updates.
            self.soft_updates();
        }
        stats
    }

    /// Step 3 of [`update`](Self::update): one actor step against the (PB-)critic at the
    /// joint input `x` (and the PD-Critic), with `stats` filled in; false where the step
    /// was left out for a non-finite objective or gradient.
    fn step_actor(&mut self, obs: Tensor<3>, x: Tensor<3>, stats: &mut UpdateStats) -> bool {
        let (n, o, a) = (self.spec.n, self.spec.obs_dim, self.spec.act_dim);
        let h = self.hyper;
        let tracked = self.actor.tracked();
        let obs_ad = obs.clone().autodiff();
        let pre = tracked.forward_pre(obs_ad.clone());
        let mu = tracked.activate_output(pre.clone());
        let pb_in = match (&self.own_slot, self.spec.critic_input) {
            (Some(slot), CriticInput::Joint) => {
                // Agent i's critic sees the buffer's actions of the others and its own π_i(o_i).
                let x = x.autodiff();
                let own = mu.clone().repeat_dim(2, n).mul(slot.clone().autodiff());
                let others = x.clone().narrow(2, n * o, n * a)
                    * slot.clone().neg().add_scalar(1.0).autodiff();
                Tensor::cat(vec![x.narrow(2, 0, n * o), others + own], 2)
            }
            _ => Tensor::cat(vec![obs_ad.clone(), mu.clone()], 2),
        };
        let (alpha1, alpha2) = if self.pd.is_some() {
            (h.alpha1, h.alpha2)
        } else {
            (1.0, 0.0)
        };
        let mut q = self.pb.q.forward(pb_in).mul_scalar(alpha1);
        if let Some(pd) = &self.pd {
            q = q + pd
                .q
                .forward(Tensor::cat(vec![obs_ad, mu.clone()], 2))
                .mul_scalar(alpha2);
        }
        let actor_q = q.mean();
        // Per agent: −mean_batch(q_i) (+ λ·mean(pre²)); summed over agents.
        let mut loss = actor_q.clone().neg();
        if h.action_l2 > 0.0 {
            loss = loss + (pre.clone() * pre).mean().mul_scalar(h.action_l2);
        }
        let grads = loss.mul_scalar(n as f32).backward();
        let (g, actor_norm) =
            StackedMlp::clip_grad_norm_measured(tracked.grads(&grads), h.max_grad_norm);
        stats.actor_grad_norm = actor_norm;
        stats.actor_q = scalar(actor_q.inner());
        if !(actor_norm.is_finite() && stats.actor_q.is_finite()) {
            stats.nonfinite_skipped += 1;
            return false;
        }
        let mu = tensor_vec(&mu.inner());
        stats.saturated =
            mu.iter().filter(|v| v.abs() > 0.99).count() as f32 / mu.len().max(1) as f32;
        // The tracked copy shares the actors' storage: gone, Adam writes it in place.
        drop((tracked, grads));
        self.actor.step(&mut self.actor_opt, g);
        stats.actor_stepped = 1.0;
        true
    }

    /// The Polyak averages that follow an actor step: every target network with τ, and
    /// the averaged actors (`actor_average`) with their own rate.
    fn soft_updates(&mut self) {
        let tau = self.hyper.tau;
        let mut copies = self.actor_target.soft_update(&self.actor, tau);
        copies += self.pb.soft_update(tau);
        if let Some(pd) = &mut self.pd {
            copies += pd.soft_update(tau);
        }
        if let Some(avg) = &mut self.actor_avg {
            copies += avg.soft_update(&self.actor, self.hyper.actor_average);
        }
        self.soft_copies += copies as u64;
    }

    /// How many parameter updates (Adam steps and soft updates, over every network) were
    /// written through a copy since this learner was made, rather than into the
    /// parameter's own storage. Targets and averages start as clones of their networks,
    /// so their first updates copy; after that a copy means something still holds a
    /// parameter (an autodiff graph kept past its step), which costs time, not results.
    pub fn copies(&self) -> u64 {
        self.soft_copies
            + self.actor_opt.copies
            + self.pb.copies()
            + self.pd.as_ref().map_or(0, Critic::copies)
    }

    /// The (PB-)critics as bus tensors named `pb.*`, for an evaluator that compares their
    /// values with Monte-Carlo returns.
    pub fn critic_tensors(&self) -> Vec<bus::Tensor> {
        self.pb.q.to_bus("pb")
    }

    /// The shape of the (PB-)critic stack.
    pub fn critic_config(&self) -> MlpConfig {
        self.pb.q.cfg.clone()
    }

    /// The team's policy as a weights message of `version`: the averaged actors when
    /// `actor_average` is on, else the actors.
    pub fn weights(&self, team: bus::Team, version: u64) -> bus::Weights {
        bus::Weights {
            team,
            version,
            algo: self.spec.algo.clone(),
            incarnation: 0,
            scenario: String::new(),
            tensors: with_channel_marker(
                &self.spec,
                self.actor_avg.as_ref().unwrap_or(&self.actor).to_bus(ACTOR),
            ),
        }
    }

    /// Everything a checkpoint holds for this team: every network, target and optimiser
    /// moment, and the optimisers' step counts.
    pub fn state(&self) -> (Vec<bus::Tensor>, Vec<u64>) {
        let mut t = self.actor.to_bus(ACTOR);
        t.extend(self.actor_target.to_bus("actor_target"));
        t.extend(self.actor_opt.to_bus("actor_opt"));
        if let Some(avg) = &self.actor_avg {
            t.extend(avg.to_bus(ACTOR_AVG));
        }
        let mut steps = vec![self.actor_opt.t];
        for (kind, c) in [("pb", Some(&self.pb)), ("pd", self.pd.as_ref())] {
            for (name, c) in c.map(|c| c.heads(kind)).unwrap_or_default() {
                t.extend(c.q.to_bus(&name));
                t.extend(c.target.to_bus(&format!("{name}_target")));
                t.extend(c.opt.to_bus(&format!("{name}_opt")));
                steps.push(c.opt.t);
            }
        }
        (t, steps)
    }

    /// Restores what [`state`](Self::state) saved, into a learner of the same spec.
    pub fn load_state(&mut self, t: &[bus::Tensor], steps: &[u64]) -> Result<(), WeightsError> {
        let dev = self.device.clone();
        self.actor = self.actor.reload(t, ACTOR, &dev)?;
        self.actor_target = self.actor_target.reload(t, "actor_target", &dev)?;
        self.actor_opt.load_bus(t, "actor_opt")?;
        if let Some(avg) = &mut self.actor_avg {
            // A checkpoint written without averaging starts the average at its actors.
            *avg = if policy_prefix(t) == ACTOR_AVG {
                avg.reload(t, ACTOR_AVG, &dev)?
            } else {
                self.actor.clone()
            };
        }
        self.actor_opt.t = steps.first().copied().unwrap_or(0);
        self.load_critics(t, steps)
    }

    /// Starts this learner from what a learner of the same spec but for observations
    /// `channel` columns narrower (no channel after each agent's observation) saved in `t`
    /// ([`state`] order of `steps`): its critics, with their targets, optimiser moments and
    /// step counts, and its actors too where this learner's are the same plain stack
    /// reading the channel after the observation. The channel's first-layer weights, and
    /// their moments, start at zero, so each widened network computes what the narrow one
    /// did, whatever the channel holds. ALE actors (`acs-acl`, `fre-ci`, `fre-ale`) are
    /// another network and are left as they are. Returns whether the actors came too. How
    /// the channel algorithms start from a trained `pdrm-maddpg` (the paper's schedule:
    /// PDRM-MADDPG, then CI, then ALE).
    ///
    /// [`state`]: Self::state
    pub fn load_widened(
        &mut self,
        t: &[bus::Tensor],
        steps: &[u64],
        channel: usize,
    ) -> Result<bool, WeightsError> {
        let (n, o, a) = (self.spec.n, self.spec.obs_dim, self.spec.act_dim);
        let rows = |input| widened_rows(input, n, o, a, channel);
        let (pb_rows, pd_rows) = (rows(self.spec.critic_input), rows(CriticInput::Local));
        let plain = matches!(self.actor, ActorNet::Mlp(_));
        // The actor reads the observation alone: the local layout without the action.
        let actor_rows = &pd_rows[..o];
        let mut wide = Vec::new();
        for x in t {
            let rows = if x.name.starts_with("pb") {
                &pb_rows[..]
            } else if x.name.starts_with("pd") {
                &pd_rows[..]
            } else if plain && x.name.starts_with(ACTOR) {
                actor_rows
            } else {
                continue;
            };
            // The first layer's weights (parameter 0 of the stack, and so moment 0).
            let first = [".0.w", ".m.0", ".v.0"].iter().any(|e| x.name.ends_with(e));
            wide.push(if first {
                widen_rows(x, n, rows)?
            } else {
                x.clone()
            });
        }
        if plain {
            self.load_state(&wide, steps)?;
        } else {
            self.load_critics(&wide, steps)?;
        }
        Ok(plain)
    }

    /// The critics' part of [`load_state`](Self::load_state).
    fn load_critics(&mut self, t: &[bus::Tensor], steps: &[u64]) -> Result<(), WeightsError> {
        let dev = self.device.clone();
        let load = |net: &mut StackedMlp, prefix: &str| -> Result<(), WeightsError> {
            *net = StackedMlp::from_bus(&net.cfg.clone(), t, prefix, &dev)?;
            Ok(())
        };
        let mut k = 0;
        for (kind, c) in [("pb", Some(&mut self.pb)), ("pd", self.pd.as_mut())] {
            let Some(c) = c else { continue };
            let mut head = Some(c);
            let mut name = kind.to_string();
            while let Some(c) = head {
                k += 1;
                load(&mut c.q, &name)?;
                load(&mut c.target, &format!("{name}_target"))?;
                c.opt.load_bus(t, &format!("{name}_opt"))?;
                c.opt.t = steps.get(k).copied().unwrap_or(0);
                head = c.twin.as_deref_mut();
                name = format!("{kind}2");
            }
        }
        Ok(())
    }
}

/// For a critic whose agents' observations are `o` wide, of which the last `channel`
/// columns of each are a channel that a narrower learner did not have: the row of the
/// narrow critic's input that each row of the wide one takes, or `None` for a channel
/// column.
///
/// # Shapes
/// Joint input: `[obs_0 … obs_{n-1}, act_0 … act_{n-1}]` (`n·(o + a)`); local: `[obs, act]`.
fn widened_rows(
    input: CriticInput,
    n: usize,
    o: usize,
    a: usize,
    channel: usize,
) -> Vec<Option<usize>> {
    let narrow = o - channel;
    let agents = match input {
        CriticInput::Joint => n,
        CriticInput::Local => 1,
    };
    let mut rows = Vec::with_capacity(agents * (o + a));
    for j in 0..agents {
        rows.extend((0..o).map(|c| (c < narrow).then_some(j * narrow + c)));
    }
    rows.extend((0..agents * a).map(|k| Some(agents * narrow + k)));
    rows
}

/// A first-layer tensor `[n, narrow rows, out]` as `[n, rows.len(), out]`: each row taken
/// from the narrow row `rows` names, zero where it names none.
fn widen_rows(
    x: &bus::Tensor,
    n: usize,
    rows: &[Option<usize>],
) -> Result<bus::Tensor, WeightsError> {
    let narrow = rows.iter().flatten().count();
    let [tn, tr, out] = x.shape[..] else {
        return Err(WeightsError::Shape {
            name: x.name.clone(),
            got: x.shape.clone(),
            want: vec![n as u32, narrow as u32, 0],
        });
    };
    if tn as usize != n || tr as usize != narrow || x.data.len() != n * narrow * out as usize {
        return Err(WeightsError::Shape {
            name: x.name.clone(),
            got: x.shape.clone(),
            want: vec![n as u32, narrow as u32, out],
        });
    }
    let out = out as usize;
    let mut data = vec![0.0f32; n * rows.len() * out];
    for i in 0..n {
        for (r, from) in rows.iter().enumerate() {
            if let Some(f) = from {
                let src = (i * narrow + f) * out;
                let dst = (i * rows.len() + r) * out;
                data[dst..dst + out].copy_from_slice(&x.data[src..src + out]);
            }
        }
    }
    Ok(bus::Tensor {
        name: x.name.clone(),
        shape: vec![n as u32, rows.len() as u32, out as u32],
        data,
    })
}

/// A plain actor stack that reads a channel after the observation says so in its
/// weights ([`usg_policy::CHANNEL_MARKER`]); an ALE policy says it by its split.
pub fn with_channel_marker(spec: &TeamSpec, mut t: Vec<bus::Tensor>) -> Vec<bus::Tensor> {
    let channel = spec.obs_dim - crate::policy_obs_dim(spec);
    if channel > 0 && !usg_policy::ale::is_ale(&t, ACTOR) {
        t.push(usg_policy::channel_marker(channel));
    }
    t
}

/// What one critic regression step reports.
#[derive(Debug, Clone, Copy, Default)]
struct Fit {
    /// Per-agent mean squared error, averaged over agents.
    loss: f32,
    /// Mean prediction `Q(s, a)` over agents and batch.
    q_mean: f32,
    /// Gradient norm before clipping, mean over agents.
    grad_norm: f32,
    /// Steps left out (this critic's, and its twin's) for a non-finite loss or gradient.
    skipped: u32,
}

/// One regression step of a critic stack (and of its twin) onto `target` (a constant).
/// The loss is the sum over agents of each agent's batch-mean squared error; what is
/// reported is the first critic's. A step whose loss or gradient is not finite is left
/// out and counted in [`Fit::skipped`].
fn fit(c: &mut Critic, x: Tensor<3>, target: Tensor<3>, clip: f32) -> Fit {
    let twin_skipped = match &mut c.twin {
        Some(t) => fit(t, x.clone(), target.clone(), clip).skipped,
        None => 0,
    };
    let n = c.q.cfg.n as f32;
    let tracked = c.q.tracked();
    let q = tracked.forward(x.autodiff());
    let q_mean = scalar(q.clone().inner().mean());
    let err = q - target.autodiff();
    let mse = (err.clone() * err).mean();
    let grads = mse.clone().mul_scalar(n).backward();
    let (g, grad_norm) = StackedMlp::clip_grad_norm_measured(tracked.grads(&grads), clip);
    let loss = scalar(mse.inner());
    let finite = loss.is_finite() && grad_norm.is_finite();
    // The tracked copy shares the critic's storage: gone, Adam writes it in place.
    drop((tracked, grads));
    if finite {
        c.opt.step(&mut c.q, g);
    }
    Fit {
        loss,
        q_mean,
        grad_norm,
        skipped: twin_skipped + u32::from(!finite),
    }
}

fn scalar(t: Tensor<1>) -> f32 {
    tensor_vec(&t).first().copied().unwrap_or(f32::NAN)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(obs_dim: usize) -> TeamSpec {
        TeamSpec {
            algo: "pdrm-maddpg".into(),
            n: 3,
            obs_dim,
            act_dim: 2,
            critic_input: CriticInput::Joint,
            critic_reward: CriticReward::Team,
            pd_critic: true,
        }
    }

    fn tensor(rng: &mut Rng, dims: [usize; 3], dev: &Device) -> Tensor<3> {
        let v: Vec<f32> = (0..dims.iter().product())
            .map(|_| rng.symmetric_f32())
            .collect();
        Tensor::from_data(TensorData::new(v, dims), dev)
    }

    fn values(t: Tensor<3>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    fn pd(l: &TeamLearner) -> &Critic {
        l.pd.as_ref().unwrap()
    }

    /// A learner started from a narrower one (`acs-acl` from `pdrm-maddpg`)
    /// values every state and action as the narrow critics did, whatever the channel holds,
    /// for the PB- and PD-Critics, their twins and targets; plain actors act as the narrow
    /// ones did, ALE actors are untouched.
    #[test]
    fn widened_critics_value_as_the_narrow_ones_whatever_the_channel() {
        let dev = Device::flex();
        let (n, o, g, a, b) = (3, 5, 4, 2, 7);
        let hyper = Hyper {
            twin_critics: true,
            ..Hyper::default()
        };
        let narrow = TeamLearner::new(spec(o), hyper, 1, &dev);
        let (t, steps) = narrow.state();
        // ALE actors (acs-acl) are left as they were.
        let ale = AleShape {
            n,
            obs: o,
            act: a,
            channel: g,
            expect: 4,
            env_cols: vec![0, 1],
            pol_cols: vec![2, 3, 4],
            icc: true,
            heads: usg_policy::ale::AleHeads::Evolution,
        };
        let mut with_ale = TeamLearner::with_actors(spec(o + g), Some(&ale), hyper, 2, &dev);
        let before = values(with_ale.actor.params()[0].clone());
        assert!(!with_ale.load_widened(&t, &steps, g).unwrap());
        assert_eq!(values(with_ale.actor.params()[0].clone()), before);
        // Plain actors reading the channel come along, widened.
        let mut wide = TeamLearner::new(spec(o + g), hyper, 2, &dev);
        assert!(wide.load_widened(&t, &steps, g).unwrap());
        let mut rng = Rng::new(3, 0);
        let obs = tensor(&mut rng, [n, b, o], &dev);
        let act = tensor(&mut rng, [n, b, a], &dev);
        for trial in 0..3 {
            let channel = tensor(&mut rng, [n, b, g], &dev).mul_scalar(trial as f32);
            let wide_obs = Tensor::cat(vec![obs.clone(), channel], 2);
            let x_narrow = narrow.critic_input(obs.clone(), act.clone());
            let x_wide = wide.critic_input(wide_obs.clone(), act.clone());
            let l_narrow = Tensor::cat(vec![obs.clone(), act.clone()], 2);
            let l_wide = Tensor::cat(vec![wide_obs.clone(), act.clone()], 2);
            let twin = |c: &Critic| c.twin.as_ref().unwrap().q.clone();
            let pairs = [
                (
                    narrow.actor.forward(obs.clone()),
                    wide.actor.forward(wide_obs.clone()),
                ),
                (
                    narrow.actor_target.forward(obs.clone()),
                    wide.actor_target.forward(wide_obs.clone()),
                ),
                (
                    with_ale.pb.q.forward(x_wide.clone()),
                    wide.pb.q.forward(x_wide.clone()),
                ),
                (
                    narrow.pb.q.forward(x_narrow.clone()),
                    wide.pb.q.forward(x_wide.clone()),
                ),
                (
                    narrow.pb.target.forward(x_narrow.clone()),
                    wide.pb.target.forward(x_wide.clone()),
                ),
                (
                    twin(&narrow.pb).forward(x_narrow),
                    twin(&wide.pb).forward(x_wide),
                ),
                (
                    pd(&narrow).q.forward(l_narrow.clone()),
                    pd(&wide).q.forward(l_wide.clone()),
                ),
                (
                    pd(&narrow).target.forward(l_narrow),
                    pd(&wide).target.forward(l_wide),
                ),
            ];
            for (k, (x, y)) in pairs.into_iter().enumerate() {
                let (x, y) = (values(x), values(y));
                let worst = x
                    .iter()
                    .zip(&y)
                    .map(|(p, q)| (p - q).abs())
                    .fold(0.0, f32::max);
                assert!(worst < 1e-5, "critic {k}, channel ×{trial}: off by {worst}");
            }
        }
        // The step counts and first-layer moments came along too.
        let (wt, wsteps) = wide.state();
        assert_eq!(wsteps, steps);
        assert_eq!(&with_ale.state().1[1..], &steps[1..]);
        let m0 = wt.iter().find(|x| x.name == "pb_opt.m.0").unwrap();
        assert_eq!(m0.shape, vec![n as u32, (n * (o + g + a)) as u32, 128]);
        // A critic of another width is refused, naming the tensor.
        let mut other = TeamLearner::new(spec(o + g + 1), hyper, 2, &dev);
        let e = other.load_widened(&t, &steps, g).unwrap_err();
        assert!(e.to_string().contains("`actor.0.w` has shape"), "{e}");
    }

    /// A minibatch with non-finite rewards (an overflow upstream, a poisoned pool): the
    /// update leaves the critics as they were and says how many steps it left out (the
    /// actor's objective, from the unchanged critics, is finite, so the actor steps); the
    /// next finite minibatch trains the critics as usual.
    #[test]
    fn a_non_finite_loss_leaves_the_networks_as_they_were() {
        let dev = Device::flex();
        let hyper = Hyper {
            twin_critics: true,
            policy_delay: 1,
            ..Hyper::default()
        };
        let mut l = TeamLearner::new(spec(5), hyper, 4, &dev);
        let mut mb = Minibatch::random(&spec(5), 8, &mut Rng::new(9, 1));
        let params = |l: &TeamLearner| {
            let mut all: Vec<Vec<f32>> = Vec::new();
            for t in l.pb.q.params() {
                all.push(values(t));
            }
            for t in pd(l).q.params() {
                all.push(values(t));
            }
            all
        };
        let before = params(&l);
        mb.team_reward[3] = f32::NAN;
        mb.reward[5] = f32::INFINITY;
        let s = l.update(&mb);
        // The PB-Critic, the PD-Critic and their twins: four steps left out.
        assert_eq!(s.nonfinite_skipped, 4, "{s:?}");
        assert_eq!(s.actor_stepped, 1.0);
        assert_eq!(
            params(&l),
            before,
            "a non-finite update changed the critics"
        );
        let twin = |l: &TeamLearner| values(l.pb.twin.as_ref().unwrap().q.params()[0].clone());
        let twin_before = twin(&l);
        assert!(twin_before.iter().all(|x| x.is_finite()));
        mb.team_reward[3] = 0.5;
        mb.reward[5] = -0.5;
        let s = l.update(&mb);
        assert_eq!(s.nonfinite_skipped, 0, "{s:?}");
        assert_eq!(s.actor_stepped, 1.0);
        let after = params(&l);
        assert_ne!(
            after, before,
            "a finite update left the critics as they were"
        );
        assert_ne!(twin(&l), twin_before);
        assert!(after.iter().flatten().all(|x| x.is_finite()));
    }
}
