//! Learner: holds the critics, the replay pool (REBP) and the volition share buffer pool
//! (VSBP), trains, publishes weights, checkpoints.
//!
//! Status: not built yet (issue 3). The observation and reward layouts it will train on
//! are defined by the simulator: [`usg_sim::Scenario::uav_obs_dim`],
//! [`usg_sim::Scenario::ugv_obs_dim`] and the rewards of [`usg_sim::World`].
pub use usg_sim::Scenario;
