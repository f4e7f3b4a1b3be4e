//! Rollout actor: steps several simulator copies with the latest policy weights plus
//! exploration noise and publishes transition batches on the bus.
//!
//! Status: not built yet (issue 3). Today the batch stepping it will drive is
//! [`usg_sim::BatchEnv`], and the scripted policies it can already roll out are in
//! [`usg_sim::policy`].
pub use usg_sim::{BatchEnv, Scenario};
