//! Many copies of the world stepped together, on all cores — what a rollout actor runs.

use crate::config::{Scenario, UAV_ACT_DIM, UGV_ACT_DIM};
use crate::world::{StepInfo, World};
use rayon::prelude::*;

/// `n` independent worlds of one scenario. Actions and observations are flat, env-major
/// buffers: env e's UAV actions are `uav_act[e * n_uav .. (e + 1) * n_uav]`, and so on.
pub struct BatchEnv {
    envs: Vec<World>,
    infos: Vec<StepInfo>,
    next_seed: u64,
    /// Below this many worlds a step runs on the calling thread only.
    pub parallel_threshold: usize,
}

impl BatchEnv {
    /// `n` worlds on seeds `seed0, seed0 + 1, …`; later resets continue the sequence.
    pub fn new(scenario: &Scenario, n: usize, seed0: u64) -> Self {
        let envs: Vec<World> = (0..n)
            .map(|k| World::new(scenario, seed0 + k as u64))
            .collect();
        BatchEnv {
            infos: vec![
                StepInfo {
                    team_reward: 0.0,
                    lock_event: false,
                    done: false,
                };
                n
            ],
            envs,
            next_seed: seed0 + n as u64,
            parallel_threshold: 8,
        }
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    pub fn worlds(&self) -> &[World] {
        &self.envs
    }
    /// The worlds, to fold a commander's answer into one ([`World::tell`]).
    pub fn worlds_mut(&mut self) -> &mut [World] {
        &mut self.envs
    }

    /// Steps every world with its slice of the action buffers; the result of each is in
    /// [`BatchEnv::infos`].
    pub fn step(&mut self, uav_act: &[f32], ugv_act: &[f32]) {
        let Some(first) = self.envs.first() else {
            return;
        };
        let ua = first.scenario().uav.count * UAV_ACT_DIM;
        let ga = first.scenario().ugv.count * UGV_ACT_DIM;
        assert_eq!(
            uav_act.len(),
            ua * self.envs.len(),
            "batch uav action length"
        );
        assert_eq!(
            ugv_act.len(),
            ga * self.envs.len(),
            "batch ugv action length"
        );
        if self.envs.len() < self.parallel_threshold {
            for (k, (w, info)) in self.envs.iter_mut().zip(&mut self.infos).enumerate() {
                *info = w.step(
                    &uav_act[k * ua..(k + 1) * ua],
                    &ugv_act[k * ga..(k + 1) * ga],
                );
            }
        } else {
            self.envs
                .par_iter_mut()
                .zip(self.infos.par_iter_mut())
                .zip(uav_act.par_chunks(ua).zip(ugv_act.par_chunks(ga)))
                .for_each(|((w, info), (u, g))| *info = w.step(u, g));
        }
    }

    pub fn infos(&self) -> &[StepInfo] {
        &self.infos
    }

    /// Resets every finished world on the next seed of the sequence; returns how many.
    pub fn reset_done(&mut self) -> usize {
        let mut n = 0;
        for w in self.envs.iter_mut() {
            if w.done() {
                w.reset(self.next_seed);
                self.next_seed += 1;
                n += 1;
            }
        }
        n
    }

    /// Copies every world's UAV observations into one env-major buffer.
    pub fn gather_uav_obs(&self, out: &mut Vec<f32>) {
        out.clear();
        for w in &self.envs {
            out.extend_from_slice(w.uav_obs());
        }
    }

    /// Copies every world's UGV observations into one env-major buffer.
    pub fn gather_ugv_obs(&self, out: &mut Vec<f32>) {
        out.clear();
        for w in &self.envs {
            out.extend_from_slice(w.ugv_obs());
        }
    }
}
