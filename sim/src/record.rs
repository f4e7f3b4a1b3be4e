//! One episode, step by step, as the JSON file `usg record` writes and `usg plot` reads.

use crate::config::{Scenario, UGV_ACT_DIM};
use crate::eval::run_episode_with;
use crate::policy::{UavPolicy, UgvPolicy};
use crate::world::{Vehicle, World, uav_command, ugv_command};
use serde::{Deserialize, Serialize};

/// One vehicle at one step. `speed` and `turn_rate` are the ones applied from this step to
/// the next (zero turn rate at the final step, which has no next).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct VehicleState {
    /// Metres.
    pub x: f64,
    /// Metres.
    pub y: f64,
    /// Radians.
    pub heading: f64,
    /// m/s.
    pub speed: f64,
    /// rad/s.
    pub turn_rate: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RecordedStep {
    /// Seconds since the start.
    pub t: f64,
    pub uavs: Vec<VehicleState>,
    pub ugvs: Vec<VehicleState>,
    /// Lock state of each UGV at this step.
    pub locked: Vec<bool>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Arena {
    pub width: f64,
    pub height: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Recording {
    pub scenario: String,
    pub seed: u64,
    pub uav_policy: String,
    pub ugv_policy: String,
    /// Seconds.
    pub dt: f64,
    /// Metres.
    pub lock_radius: f64,
    pub arena: Arena,
    pub win: bool,
    /// Start times of the simultaneous lock events, seconds.
    pub lock_events: Vec<f64>,
    pub steps: Vec<RecordedStep>,
}

fn state(v: &Vehicle, speed: f64, turn_rate: f64) -> VehicleState {
    VehicleState {
        x: v.pos.x,
        y: v.pos.y,
        heading: v.heading,
        speed,
        turn_rate,
    }
}

fn snapshot(w: &World, acts: Option<(&[f32], &[f32])>) -> RecordedStep {
    let sc = w.scenario();
    let uav_act = acts.map(|(u, _)| u);
    let ugv_act = acts.map(|(_, g)| g);
    RecordedStep {
        t: w.time(),
        uavs: w
            .uavs()
            .iter()
            .enumerate()
            .map(|(i, v)| match uav_act {
                Some(a) => state(v, v.speed, uav_command(sc, a[i])),
                None => state(v, v.speed, 0.0),
            })
            .collect(),
        ugvs: w
            .ugvs()
            .iter()
            .enumerate()
            .map(|(j, v)| match ugv_act {
                Some(a) => {
                    let k = j * UGV_ACT_DIM;
                    let (turn, speed) = ugv_command(sc, a[k], a[k + 1]);
                    state(v, speed, turn)
                }
                None => state(v, v.speed, 0.0),
            })
            .collect(),
        locked: w.locked().to_vec(),
    }
}

/// Plays one episode and records every step, plus the final state.
pub fn record_episode(
    scenario: &Scenario,
    seed: u64,
    uav: &mut dyn UavPolicy,
    ugv: &mut dyn UgvPolicy,
    uav_name: &str,
    ugv_name: &str,
) -> Recording {
    let mut steps = Vec::with_capacity(scenario.episode.steps as usize + 1);
    let out = run_episode_with(scenario, seed, uav, ugv, |w, acts| {
        steps.push(snapshot(w, acts));
    });
    Recording {
        scenario: scenario.name.clone(),
        seed,
        uav_policy: uav_name.to_string(),
        ugv_policy: ugv_name.to_string(),
        dt: scenario.episode.dt,
        lock_radius: scenario.lock.radius,
        arena: Arena {
            width: scenario.arena.width,
            height: scenario.arena.height,
        },
        win: out.win,
        lock_events: out.lock_times.clone(),
        steps,
    }
}
