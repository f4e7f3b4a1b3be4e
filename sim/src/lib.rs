//! The confrontation simulator of the ACS-ACL paper: six UAV searchers, two evasive UGVs,
//! eq. (1)–(3) kinematics, Table 2's vehicles, and every decision the paper leaves open
//! documented in `docs/scenario.md`.
//!
//! * [`Scenario`] — a validated TOML scenario (built-ins `1` and `2`);
//! * [`World`] — one copy of the confrontation, deterministic for its seed;
//! * [`BatchEnv`] — many copies stepped on all cores;
//! * [`policy`] — the random and scripted policies for both sides;
//! * [`eval`] — episodes, win rate with Wilson interval, lock times;
//! * [`aggregate`] — worst, median and interquartile mean over training seeds, with a
//!   stratified bootstrap interval;
//! * [`record`] — one episode as the JSON that `usg plot` draws.

pub mod aggregate;
pub mod batch;
pub mod config;
pub mod eval;
pub mod policy;
pub mod record;
pub mod rng;
pub mod world;

/// Every observation value a world writes lies in [−OBS_BOUND, OBS_BOUND] (positions,
/// directions, distance and age ratios, velocities as fractions of the top speed); the
/// ALE channel that may follow an observation is clamped to the same range. A learner
/// takes a value outside it as a transition that did not come from this game.
pub const OBS_BOUND: f32 = 1.0;

pub use batch::BatchEnv;
pub use config::{ConfigError, Scenario, UAV_ACT_DIM, UGV_ACT_DIM};
pub use world::{StepInfo, Vehicle, World};
