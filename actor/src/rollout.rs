//! The simulator side of one actor, without a bus: its copies of the world, whom each copy
//! plays this episode, the acting (policies plus exploration noise on the teams that learn)
//! and the hand-over of every step to the [`Adder`]. [`crate::run`] feeds it policies and
//! publishes what it produces.

use crate::adder::Adder;
use crate::episode_metrics;
use crate::interaction::{Interaction, InteractionOptions, Outgoing};
use crate::opponents::{self, Draw, OpponentMix};
use std::sync::Arc;
use usg_bus_schema::{Intention, Volition};
use usg_bus_schema::{Metrics, Team};
use usg_policy::TeamPolicy;
use usg_sim::policy::{EvaderParams, ScriptedEvader, UgvPolicy};
use usg_sim::rng::Rng;
use usg_sim::world::STREAM_UGV_POLICY;
use usg_sim::{BatchEnv, Scenario, UAV_ACT_DIM, UGV_ACT_DIM};

/// Who plays in one copy this episode, besides the current policies.
pub enum Opponent {
    /// The scripted evader as the UGVs.
    Scripted(Box<ScriptedEvader>),
    /// A UGV pool snapshot as the UGVs.
    Past(Arc<TeamPolicy>, u64),
    Current,
    /// A UAV pool snapshot as the UAVs (against the current UGVs).
    PastUavs(Arc<TeamPolicy>, u64),
}

impl Opponent {
    pub fn draw(&self) -> Draw {
        match self {
            Opponent::Scripted(_) => Draw::Scripted,
            Opponent::Past(_, id) => Draw::Past(*id),
            Opponent::Current => Draw::Current,
            Opponent::PastUavs(_, id) => Draw::PastUavs(*id),
        }
    }

    /// Whether `team` plays its current, learning policy in this copy: it then explores
    /// and its transitions are trained on.
    pub fn live(&self, team: Team) -> bool {
        match team {
            Team::Uav => !matches!(self, Opponent::PastUavs(..)),
            Team::Ugv => matches!(self, Opponent::Current | Opponent::PastUavs(..)),
        }
    }
}

/// Per-episode sums of one copy.
#[derive(Clone, Default)]
struct EpStats {
    team: f64,
    member: f64,
    ugv: f64,
}

/// `n_env` copies of the scenario, stepped together.
pub struct Rollout {
    env: BatchEnv,
    /// UAVs, UAV observation width, UGVs, UGV observation width.
    dims: (usize, usize, usize, usize),
    noise_rng: Rng,
    draw_rng: Rng,
    opponents: Vec<Opponent>,
    uav_obs: Vec<f32>,
    ugv_obs: Vec<f32>,
    uav_act: Vec<f32>,
    ugv_act: Vec<f32>,
    stats: Vec<EpStats>,
    /// The copies' exchanges with the commander (inactive unless asked for).
    pub interaction: Interaction,
    /// Per copy: the UAVs' channel as the last decision left it (empty where their policy
    /// reads none), and the world's order count when it was last seeded.
    channel: Vec<Vec<f32>>,
    seeded: Vec<u64>,
    /// Scratch: the channel each copy's UAVs read this step, and observations with it.
    g_in: Vec<f32>,
    with_g: (Vec<f32>, Vec<f32>),
    /// The learning UAVs' noise as a fraction of `sigma` (1; 0: they play without noise,
    /// as the fixed UAVs of `usg exploit` do).
    pub uav_noise_scale: f32,
}

impl Rollout {
    /// Copies seeded from `seed_base` (see [`crate::seed_base`]); every copy plays the
    /// current teams until the first [`draw`](Self::draw).
    pub fn new(sc: &Scenario, n_env: usize, seed_base: u64) -> Rollout {
        let n_env = n_env.max(1);
        let (nu, ng) = (sc.uav.count, sc.ugv.count);
        Rollout {
            env: BatchEnv::new(sc, n_env, seed_base),
            dims: (nu, sc.uav_obs_dim(), ng, sc.ugv_obs_dim()),
            noise_rng: Rng::new(seed_base, 0xac70),
            draw_rng: Rng::new(seed_base, 0x0bb0),
            opponents: (0..n_env).map(|_| Opponent::Current).collect(),
            uav_obs: Vec::new(),
            ugv_obs: Vec::new(),
            uav_act: vec![0.0; n_env * nu * UAV_ACT_DIM],
            ugv_act: vec![0.0; n_env * ng * UGV_ACT_DIM],
            stats: vec![EpStats::default(); n_env],
            interaction: Interaction::new(InteractionOptions::default(), 0, n_env),
            channel: vec![Vec::new(); n_env],
            seeded: vec![0; n_env],
            g_in: Vec::new(),
            with_g: (Vec::new(), Vec::new()),
            uav_noise_scale: 1.0,
        }
    }

    /// Copy `k`'s UAV channel as it stands (empty without one).
    pub fn channel(&self, k: usize) -> &[f32] {
        self.channel.get(k).map_or(&[], |c| &c[..])
    }

    /// The copies talk to a commander as `opts` say, as actor `actor_id`.
    pub fn with_interaction(mut self, opts: InteractionOptions, actor_id: u32) -> Rollout {
        self.interaction = Interaction::new(opts, actor_id, self.copies());
        self
    }

    /// A commander's answer off the bus; it applies at the next step where it is due.
    pub fn deliver(&mut self, i: Intention) {
        self.interaction.deliver(i);
    }

    pub fn copies(&self) -> usize {
        self.opponents.len()
    }

    /// Pays the scenario's share of the UAVs' dense reward terms for an episode that starts
    /// after `episodes` of the run (`reward.dense_anneal_episodes`; 1 where it is off).
    pub fn anneal(&mut self, episodes: u64) {
        let Some(scale) = self
            .env
            .worlds()
            .first()
            .map(|w| w.scenario().reward.dense_scale(episodes))
        else {
            return;
        };
        for w in self.env.worlds_mut() {
            w.set_dense_scale(scale);
        }
    }

    /// Each copy draws whom it plays this episode from `mix`, given the pools' snapshot
    /// ids `[uav_pool, ugv_pool]`; `snapshot(team, id)` supplies a pool member's policy
    /// (a copy whose snapshot cannot be had plays the current teams). Returns the draws.
    pub fn draw(
        &mut self,
        mix: &OpponentMix,
        [uav_pool, ugv_pool]: [&[u64]; 2],
        mut snapshot: impl FnMut(Team, u64) -> Option<Arc<TeamPolicy>>,
    ) -> Vec<Draw> {
        let worlds = self.env.worlds();
        for (k, w) in worlds.iter().enumerate() {
            self.opponents[k] = match opponents::draw(mix, ugv_pool, uav_pool, &mut self.draw_rng) {
                Draw::Scripted => {
                    let mut e =
                        ScriptedEvader::new(w.seed(), STREAM_UGV_POLICY, EvaderParams::default());
                    e.reset(w);
                    Opponent::Scripted(Box::new(e))
                }
                Draw::Past(id) => match snapshot(Team::Ugv, id) {
                    Some(p) => Opponent::Past(p, id),
                    None => Opponent::Current,
                },
                Draw::PastUavs(id) => match snapshot(Team::Uav, id) {
                    Some(p) => Opponent::PastUavs(p, id),
                    None => Opponent::Current,
                },
                Draw::Current => Opponent::Current,
            };
        }
        self.opponents.iter().map(Opponent::draw).collect()
    }

    /// One step of every copy: the commander's answers now due are folded in, the current
    /// policies (or each copy's opponent) act on the observations, the teams that play live
    /// add Gaussian noise of `sigma` (clamped to [−1, 1]), the copies step, and the live
    /// teams' transitions go to `adder`. Returns the requests the copies make to their
    /// commander (none unless the interaction is on).
    pub fn step(
        &mut self,
        uav: &TeamPolicy,
        ugv: &TeamPolicy,
        sigma: f32,
        adder: &mut Adder,
    ) -> Vec<Outgoing> {
        if self.interaction.active() {
            self.interaction.before_step(self.env.worlds_mut());
        }
        let (nu, ou, ng, og) = self.dims;
        let ua_n = nu * UAV_ACT_DIM;
        let ga_n = ng * UGV_ACT_DIM;
        self.env.gather_uav_obs(&mut self.uav_obs);
        self.env.gather_ugv_obs(&mut self.ugv_obs);
        // The channel: sized for the policy, seeded by an intention that has just arrived
        // (ALE: "the commander's intention seeds the channel"), kept as it was read.
        let gw = uav.channel();
        for (k, w) in self.env.worlds().iter().enumerate() {
            if self.channel[k].len() != gw {
                self.channel[k] = vec![0.0; gw];
            }
            if gw > 0 && self.seeded[k] != w.orders_given() {
                usg_policy::ale::seed_channel(&mut self.channel[k], &w.order_codes());
            }
            self.seeded[k] = w.orders_given();
        }
        self.g_in.clear();
        for c in &self.channel {
            self.g_in.extend_from_slice(c);
        }
        for (k, opp) in self.opponents.iter_mut().enumerate() {
            let ua = &mut self.uav_act[k * ua_n..(k + 1) * ua_n];
            let uo = &self.uav_obs[k * nu * ou..(k + 1) * nu * ou];
            let g = &mut self.channel[k];
            match opp {
                Opponent::PastUavs(p, _) if p.channel() == g.len() => p.act_channel(uo, g, ua),
                Opponent::PastUavs(p, _) => p.act(uo, ua),
                _ => uav.act_channel(uo, g, ua),
            }
            let ga = &mut self.ugv_act[k * ga_n..(k + 1) * ga_n];
            let go = &self.ugv_obs[k * ng * og..(k + 1) * ng * og];
            match opp {
                Opponent::Scripted(e) => e.act(&self.env.worlds()[k], go, ga),
                Opponent::Past(p, _) => p.act(go, ga),
                Opponent::Current | Opponent::PastUavs(..) => {
                    ugv.act(go, ga);
                    for a in ga.iter_mut() {
                        *a = (*a + sigma * self.noise_rng.normal() as f32).clamp(-1.0, 1.0);
                    }
                }
            }
        }
        // Exploration noise on the learning UAVs (a frozen snapshot plays as it is).
        let uav_sigma = sigma * self.uav_noise_scale;
        for (k, opp) in self.opponents.iter().enumerate() {
            if !opp.live(Team::Uav) || self.uav_noise_scale == 0.0 {
                continue;
            }
            for a in self.uav_act[k * ua_n..(k + 1) * ua_n].iter_mut() {
                *a = (*a + uav_sigma * self.noise_rng.normal() as f32).clamp(-1.0, 1.0);
            }
        }
        self.env.step(&self.uav_act, &self.ugv_act);
        for (k, w) in self.env.worlds().iter().enumerate() {
            let info = self.env.infos()[k];
            let member = w.member_reward();
            let ugv_r = w.ugv_reward();
            if self.opponents[k].live(Team::Uav) {
                // The intention in force when the step was taken (the one applied before it).
                let volition = self
                    .interaction
                    .intention(k)
                    .map_or(Volition::Autonomous, |i| Volition::Commanded {
                        source: i.source,
                        request: i.request,
                    });
                let uo = &self.uav_obs[k * nu * ou..(k + 1) * nu * ou];
                // With a channel, each UAV's observation carries the channel it read, and
                // the next one the channel the team left.
                let (obs, next_obs) = if gw > 0 {
                    let (a, b) = &mut self.with_g;
                    usg_policy::ale::with_channel(uo, nu, &self.g_in[k * gw..(k + 1) * gw], a);
                    usg_policy::ale::with_channel(w.uav_obs(), nu, &self.channel[k], b);
                    (&a[..], &b[..])
                } else {
                    (uo, w.uav_obs())
                };
                adder.uav.push(
                    obs,
                    &self.uav_act[k * ua_n..(k + 1) * ua_n],
                    member,
                    info.team_reward,
                    next_obs,
                    volition,
                );
            }
            let ugv_mean = ugv_r.iter().sum::<f32>() / ng.max(1) as f32;
            if self.opponents[k].live(Team::Ugv) {
                adder.ugv.push(
                    &self.ugv_obs[k * ng * og..(k + 1) * ng * og],
                    &self.ugv_act[k * ga_n..(k + 1) * ga_n],
                    ugv_r,
                    ugv_mean,
                    w.ugv_obs(),
                    Volition::Autonomous,
                );
            }
            let e = &mut self.stats[k];
            e.team += info.team_reward as f64;
            e.member += member.iter().map(|&x| x as f64).sum::<f64>() / nu.max(1) as f64;
            e.ugv += ugv_mean as f64;
        }
        if self.interaction.active() {
            let team: Vec<f32> = self.env.infos().iter().map(|i| i.team_reward).collect();
            self.interaction.after_step(self.env.worlds(), &team)
        } else {
            Vec::new()
        }
    }

    /// Whether an episode has ended (every copy's episode has one length, so all end
    /// together).
    pub fn done(&self) -> bool {
        self.env.worlds().iter().any(|w| w.done())
    }

    /// The metrics of every finished copy's episode (see [`episode_metrics`]), after which
    /// those copies start fresh episodes on new seeds.
    pub fn finish(&mut self, actor: u32, step: u64, sigma: f64, uav_version: u64) -> Vec<Metrics> {
        let mut out = Vec::new();
        for (k, w) in self.env.worlds().iter().enumerate() {
            if !w.done() {
                continue;
            }
            let e = std::mem::take(&mut self.stats[k]);
            let mut m = episode_metrics(
                actor,
                step,
                w,
                (e.team, e.member, e.ugv),
                sigma,
                self.opponents[k].draw(),
                uav_version,
            );
            if self.interaction.active() {
                m.values
                    .extend(self.interaction.finish_episode(k).metrics());
            }
            out.push(m);
            // A new episode starts with an empty channel.
            self.channel[k].fill(0.0);
        }
        self.env.reset_done();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use usg_bus_schema as bus;

    fn policy(team: Team, (n, obs, act): (usize, usize, usize), seed: u64) -> TeamPolicy {
        let w = bus::Weights {
            team,
            version: 1,
            algo: "test".into(),
            incarnation: 0,
            scenario: String::new(),
            tensors: usg_policy::actor_config(n, obs, act)
                .init(seed, &burn::tensor::Device::flex())
                .to_bus(usg_policy::ACTOR),
        };
        TeamPolicy::from_weights(&w, (n, obs, act)).unwrap()
    }

    /// What the asking tests play: the default scenario cut to `steps` steps, each team's
    /// shape and a fresh policy for it, and options that ask by `ask` and send the oracle
    /// its ground truth.
    struct Asking {
        sc: Scenario,
        us: (usize, usize, usize),
        gs: (usize, usize, usize),
        uav: TeamPolicy,
        ugv: TeamPolicy,
        opts: InteractionOptions,
    }

    fn asking(steps: u32, ask: crate::interaction::AskRule, answer_timeout_s: f64) -> Asking {
        let mut sc = Scenario::default();
        sc.episode.steps = steps;
        let us = (sc.uav.count, sc.uav_obs_dim(), UAV_ACT_DIM);
        let gs = (sc.ugv.count, sc.ugv_obs_dim(), UGV_ACT_DIM);
        let (uav, ugv) = (policy(Team::Uav, us, 1), policy(Team::Ugv, gs, 2));
        let opts = InteractionOptions {
            ask,
            oracle_truth: true,
            answer_timeout_s,
        };
        Asking {
            sc,
            us,
            gs,
            uav,
            ugv,
            opts,
        }
    }

    /// The largest gap between the recorded actions and what `p` does on the recorded
    /// observations.
    fn off_policy(b: &bus::TransitionBatch, p: &TeamPolicy) -> f32 {
        let (o, a) = (p.n * p.obs_dim, p.n * p.act_dim);
        let mut out = vec![0.0; a];
        (0..b.steps as usize)
            .map(|t| {
                p.act(&b.obs[t * o..(t + 1) * o], &mut out);
                let rec = &b.act[t * a..(t + 1) * a];
                rec.iter()
                    .zip(&out)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f32::max)
            })
            .fold(0.0, f32::max)
    }

    #[test]
    fn only_the_live_teams_explore_and_are_recorded() {
        let mut sc = Scenario::default();
        sc.episode.steps = 20;
        let us = (sc.uav.count, sc.uav_obs_dim(), UAV_ACT_DIM);
        let gs = (sc.ugv.count, sc.ugv_obs_dim(), UGV_ACT_DIM);
        let (uav, ugv) = (policy(Team::Uav, us, 1), policy(Team::Ugv, gs, 2));
        let snap = Arc::new(policy(Team::Uav, us, 3));
        let mut r = Rollout::new(&sc, 4, 7);
        let mut adder = Adder::new(0, us, gs, 1 << 20);

        // Against the scripted evader: every copy records the UAVs, none the UGVs; the
        // UAVs' recorded actions are the policy's plus the noise.
        let scripted = OpponentMix {
            scripted: 1.0,
            ..Default::default()
        };
        assert_eq!(
            r.draw(&scripted, [&[], &[]], |_, _| None),
            vec![Draw::Scripted; 4]
        );
        r.step(&uav, &ugv, 0.3, &mut adder);
        assert_eq!((adder.uav.steps, adder.ugv.steps), (4, 0));
        assert!(off_policy(&adder.take((1, 1))[0], &uav) > 0.05);
        r.step(&uav, &ugv, 0.0, &mut adder);
        assert_eq!(off_policy(&adder.take((1, 1))[0], &uav), 0.0);

        // Past UAVs against the current UGVs: the UGVs learn (with noise), the frozen UAVs
        // are neither recorded nor asked for more than their draw.
        let past_uavs = OpponentMix {
            past_uavs: 1.0,
            ..Default::default()
        };
        let mut asked = Vec::new();
        let d = r.draw(&past_uavs, [&[5], &[9]], |t, id| {
            asked.push((t, id));
            Some(snap.clone())
        });
        assert_eq!(d, vec![Draw::PastUavs(5); 4]);
        assert_eq!(asked, vec![(Team::Uav, 5); 4]);
        r.step(&uav, &ugv, 0.3, &mut adder);
        assert_eq!((adder.uav.steps, adder.ugv.steps), (0, 4));
        let b = adder.take((1, 1));
        assert_eq!(b[0].team, Team::Ugv);
        assert!(off_policy(&b[0], &ugv) > 0.05);

        // A snapshot that cannot be had: the current teams, both live, to the episode's end.
        assert_eq!(
            r.draw(&past_uavs, [&[5], &[9]], |_, _| None),
            vec![Draw::Current; 4]
        );
        let mut steps = 3;
        while !r.done() {
            r.step(&uav, &ugv, 0.0, &mut adder);
            steps += 1;
        }
        assert_eq!(steps, 20);
        assert_eq!((adder.uav.steps, adder.ugv.steps), (4 * 17, 4 * 17));
        let m = r.finish(3, 80, 0.0, 2);
        assert_eq!(m.len(), 4);
        assert!(m.iter().all(|m| m.id == 3 && m.values["opponent"] == 2.0));
        assert!(!r.done(), "finished copies start again");
    }

    /// An ALE team carries its channel per copy from decision to decision, every UAV step
    /// stores the channel it read (and the next one the channel the team left), and a
    /// commander's orders seed the channel of their copy only.
    #[test]
    fn an_ale_team_carries_its_channel_and_stores_it_with_each_step() {
        use usg_policy::ale::{AleNet, AleShape};
        let mut sc = Scenario::default();
        sc.episode.steps = 20;
        let (n, o, g) = (sc.uav.count, sc.uav_obs_dim(), 8);
        let ng = sc.ugv.count;
        let shape = AleShape {
            n,
            obs: o,
            act: UAV_ACT_DIM,
            channel: g,
            expect: 16,
            env_cols: (0..5).chain(5 + 4 * ng..7 + 4 * ng).collect(),
            pol_cols: (5..5 + 4 * ng).chain(7 + 4 * ng..o).collect(),
            icc: true,
            heads: usg_policy::ale::AleHeads::Evolution,
        };
        let w = bus::Weights {
            team: Team::Uav,
            version: 1,
            algo: "acs-acl".into(),
            incarnation: 0,
            scenario: String::new(),
            tensors: AleNet::init(&shape, 4, &burn::tensor::Device::flex()).to_bus("actor"),
        };
        let uav = TeamPolicy::from_weights(&w, (n, o, UAV_ACT_DIM)).unwrap();
        let gs = (ng, sc.ugv_obs_dim(), UGV_ACT_DIM);
        let ugv = policy(Team::Ugv, gs, 2);
        let mut r = Rollout::new(&sc, 2, 7);
        let scripted = OpponentMix {
            scripted: 1.0,
            ..Default::default()
        };
        r.draw(&scripted, [&[], &[]], |_, _| None);
        let mut adder = Adder::new(0, (n, o + g, UAV_ACT_DIM), gs, 1 << 20);
        let tail = |v: &[f32], step: usize, agent: usize| -> Vec<f32> {
            let at = (step * n + agent) * (o + g) + o;
            v[at..at + g].to_vec()
        };
        // Two decisions: the first reads an empty channel, the second what the first left.
        r.step(&uav, &ugv, 0.0, &mut adder);
        let after_first: Vec<Vec<f32>> = (0..2).map(|k| r.channel(k).to_vec()).collect();
        r.step(&uav, &ugv, 0.0, &mut adder);
        let b = adder.take((1, 1)).remove(0);
        assert_eq!(b.obs_dim as usize, o + g);
        // Steps are copy-major within a decision: step 2·t + k is copy k's.
        for k in 0..2 {
            for i in 0..n {
                assert_eq!(tail(&b.obs, k, i), vec![0.0; g]);
                assert_eq!(tail(&b.next_obs, k, i), after_first[k]);
                assert_eq!(tail(&b.obs, 2 + k, i), after_first[k]);
                assert_eq!(tail(&b.next_obs, 2 + k, i), r.channel(k));
            }
        }
        assert!(after_first[0].iter().any(|&x| x != 0.0), "the UAVs wrote");
        // Orders in copy 0: its next decision reads them (UGV 0 → 0.5, UGV 1 → 1, search −1).
        let orders: Vec<Option<usg_sim::world::Order>> = (0..n)
            .map(|i| match i % 3 {
                0 => Some(usg_sim::world::Order::Track(0)),
                1 => Some(usg_sim::world::Order::Track(1)),
                _ => Some(usg_sim::world::Order::Search([0.0, 0.0, 50.0, 50.0])),
            })
            .collect();
        r.env.worlds_mut()[0].set_orders(&orders);
        let before: Vec<Vec<f32>> = (0..2).map(|k| r.channel(k).to_vec()).collect();
        r.step(&uav, &ugv, 0.0, &mut adder);
        let b = adder.take((1, 1)).remove(0);
        assert_eq!(
            tail(&b.obs, 0, 0),
            vec![0.5, 1.0, -1.0, 0.5, 1.0, -1.0, 0.0, 0.0]
        );
        assert_eq!(
            tail(&b.obs, 1, 0),
            before[1],
            "the other copy is not seeded"
        );
        // Seeded once: the next decision reads what the team wrote, not the orders again.
        let left = r.channel(0).to_vec();
        r.step(&uav, &ugv, 0.0, &mut adder);
        let b = adder.take((1, 1)).remove(0);
        assert_eq!(tail(&b.obs, 0, 0), left);
        // A new episode starts with an empty channel.
        while !r.done() {
            r.step(&uav, &ugv, 0.0, &mut adder);
        }
        r.finish(0, 0, 0.0, 1);
        assert_eq!(r.channel(0), vec![0.0; g]);
    }

    /// Asking, and sending the oracle its ground truth, change nothing a policy sees: with
    /// no answer coming back, the recorded observations are those of a copy that never
    /// asked. The truth goes only into the messages for the commander.
    #[test]
    fn ground_truth_reaches_no_policy() {
        use crate::interaction::AskRule;
        let Asking {
            sc,
            us,
            gs,
            uav,
            ugv,
            opts: asks_every_second,
        } = asking(60, AskRule::Every { seconds: 1.0 }, 2.0);
        let mut plain = Rollout::new(&sc, 2, 11);
        let mut asks = Rollout::new(&sc, 2, 11).with_interaction(asks_every_second, 0);
        let (mut a1, mut a2) = (
            Adder::new(0, us, gs, 1 << 20),
            Adder::new(0, us, gs, 1 << 20),
        );
        let mut sent = 0;
        while !plain.done() {
            assert!(plain.step(&uav, &ugv, 0.2, &mut a1).is_empty());
            for o in asks.step(&uav, &ugv, 0.2, &mut a2) {
                let t = o.truth.expect("oracle truth with each report");
                assert_eq!(t.request, o.report.request);
                sent += 1;
            }
        }
        assert!(sent >= 2 * 2, "{sent} requests");
        let (b1, b2) = (a1.take((1, 1)), a2.take((1, 1)));
        assert_eq!(b1, b2, "asking changed what the teams observed or did");
        let m = asks.finish(0, 0, 0.2, 1);
        assert!(
            m.iter()
                .all(|m| m.values["ci_requests"] >= 2.0 && m.values["ci_answers"] == 0.0)
        );
        assert!(
            m.iter()
                .all(|m| m.values["ci_unanswered"] == m.values["ci_requests"])
        );
    }

    /// Answers from an oracle fold into the copies and tag the steps taken under them.
    #[test]
    fn steps_under_an_intention_carry_its_tag() {
        use crate::interaction::AskRule;
        use usg_commander::{Oracle, OracleConfig};
        let Asking {
            sc,
            us,
            gs,
            uav,
            ugv,
            opts,
        } = asking(300, AskRule::Every { seconds: 3.0 }, 5.0);
        let oracle = Oracle::new(OracleConfig {
            hold_s: 5.0,
            ..OracleConfig::default()
        })
        .unwrap();
        let mut r = Rollout::new(&sc, 2, 5).with_interaction(opts, 4);
        let mut adder = Adder::new(4, us, gs, 1 << 20);
        let (mut ordered_steps, mut asked) = (0, 0);
        while !r.done() {
            for o in r.step(&uav, &ugv, 0.1, &mut adder) {
                asked += 1;
                r.deliver(oracle.answer(&o.report, &o.truth.unwrap()).unwrap());
            }
            ordered_steps += r
                .env
                .worlds()
                .iter()
                .filter(|w| w.orders()[0].is_some())
                .count();
        }
        let b = adder.take((1, 1)).remove(0);
        assert_eq!(b.team, Team::Uav);
        // Nothing is under an intention before the first answer applies (2 s in).
        assert!(
            b.volition[..2 * 20]
                .iter()
                .all(|v| *v == Volition::Autonomous)
        );
        let commanded = b.commanded_steps();
        assert!(
            commanded > 0 && commanded < b.steps as usize,
            "{commanded} of {}",
            b.steps
        );
        assert!(b.volition.iter().all(|v| match v {
            Volition::Autonomous => true,
            Volition::Commanded { source, .. } => *source == usg_bus_schema::Source::Oracle,
        }));
        // The orders are in force exactly while the steps are tagged.
        assert_eq!(ordered_steps, commanded);
        let m = r.finish(4, 0, 0.1, 1);
        assert!(
            m.iter()
                .all(|m| m.values["ci_applied"] >= 1.0 && m.values["ci_told"] >= 1.0)
        );
        // On the fixed schedule too, one record per request.
        let records = r.interaction.take_records();
        assert_eq!(records.len(), asked);
        let applied: f64 = m.iter().map(|m| m.values["ci_applied"]).sum();
        assert_eq!(
            records.iter().filter(|r| r.answered).count() as f64,
            applied
        );
    }

    /// With the learned rule and no μ_CI yet every decision asks; each request becomes one
    /// record for D_CI, answered ones with the information the answer brought and the
    /// reward of the window the intention held.
    #[test]
    fn learned_asking_leaves_one_record_per_request() {
        use crate::interaction::AskRule;
        use usg_commander::{Oracle, OracleConfig};
        let Asking {
            sc,
            us,
            gs,
            uav,
            ugv,
            opts,
        } = asking(400, AskRule::Learned { every_s: 1.0 }, 5.0);
        let oracle = Oracle::new(OracleConfig {
            hold_s: 4.0,
            availability: 0.7,
            ..OracleConfig::default()
        })
        .unwrap();
        let mut r = Rollout::new(&sc, 2, 9).with_interaction(opts, 1);
        let mut adder = Adder::new(1, us, gs, 1 << 20);
        let mut asked = 0;
        while !r.done() {
            for o in r.step(&uav, &ugv, 0.1, &mut adder) {
                asked += 1;
                if let Ok(i) = oracle.answer(&o.report, &o.truth.unwrap()) {
                    r.deliver(i);
                }
            }
        }
        let m = r.finish(1, 0, 0.1, 1);
        let records = r.interaction.take_records();
        assert_eq!(records.len(), asked, "one record per request");
        let answered: Vec<_> = records.iter().filter(|r| r.answered).collect();
        let applied: f64 = m.iter().map(|m| m.values["ci_applied"]).sum();
        assert_eq!(answered.len() as f64, applied);
        assert!(
            answered.len() > 3 && answered.len() < records.len(),
            "{} of {}",
            answered.len(),
            records.len()
        );
        for rec in &records {
            assert_eq!(rec.uavs.len(), 6);
            assert!(
                rec.features
                    .iter()
                    .all(|f| f.len() == usg_bus_schema::CI_FEATURES
                        && f.iter().all(|x| (0.0..=1.0).contains(x)))
            );
            assert!(
                rec.explored,
                "no μ_CI yet: every request is an exploration draw"
            );
            if rec.answered {
                // The window lasts while the intention holds: 4 s, or to the episode's end.
                assert!(rec.window_steps > 0 && rec.window_steps <= 41, "{rec:?}");
            } else {
                assert_eq!((rec.window_steps, rec.info_gain_m), (0, 0.0));
            }
        }
        assert!(answered.iter().any(|r| r.info_gain_m > 0.0));
        // With no μ_CI every UAV asks at every decision, whatever the situation.
        let t = r.interaction.total;
        assert_eq!(t.decisions.iter().sum::<u64>(), 6 * asked as u64);
        assert_eq!(t.asked, t.decisions);
        assert_eq!(t.asked_by_third, t.decisions_by_third);
    }

    /// A μ_CI under which no request is worth its cost, without exploration, decides at
    /// every decision point and never asks; the tallies say in which situations it
    /// decided.
    #[test]
    fn a_strategy_that_values_nothing_decides_and_never_asks() {
        use crate::interaction::{AskRule, Situation};
        use usg_policy::{CiPolicy, MU_CI, MU_CI_RULE, mu_ci_config};
        let Asking {
            sc,
            us,
            gs,
            uav,
            ugv,
            opts,
        } = asking(300, AskRule::Learned { every_s: 1.0 }, 5.0);
        let mut tensors = mu_ci_config(6)
            .init(4, &burn::tensor::Device::flex())
            .to_bus(MU_CI);
        tensors.push(usg_bus_schema::Tensor {
            name: MU_CI_RULE.into(),
            shape: vec![3],
            data: vec![1e9, 0.0, 1.0],
        });
        let w = usg_bus_schema::Weights {
            team: Team::Uav,
            version: 1,
            algo: "mu-ci".into(),
            incarnation: 0,
            scenario: String::new(),
            tensors,
        };
        let mut r = Rollout::new(&sc, 1, 9).with_interaction(opts, 1);
        r.interaction
            .set_policy(CiPolicy::from_weights(&w, 6).unwrap());
        let mut adder = Adder::new(1, us, gs, 1 << 20);
        while !r.done() {
            assert!(r.step(&uav, &ugv, 0.1, &mut adder).is_empty(), "asked");
        }
        let t = r.interaction.total;
        // A decision a simulated second: 30 in 300 steps of 0.1 s, six UAVs each.
        assert_eq!(t.decisions.iter().sum::<u64>(), 6 * 30, "{t:?}");
        assert_eq!(t.decisions_by_third, [60, 60, 60], "{t:?}");
        assert_eq!((t.asked, t.asked_by_third, t.requests), ([0; 4], [0; 3], 0));
        let (by_situation, by_third) = t.ask_rates();
        assert_eq!(by_third, [Some(0.0); 3]);
        let decided = Situation::ALL
            .iter()
            .zip(by_situation)
            .filter(|(_, r)| r.is_some())
            .count();
        assert!(
            decided >= 1 && t.decisions[Situation::NoneSeen as usize] > 0,
            "{t:?}"
        );
    }
}
