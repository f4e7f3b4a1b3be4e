//! Commander: reads situation reports and publishes intention corrections.
//!
//! Status: not built yet (a later issue). The scripted commander will read the ground
//! truth of the simulator ([`usg_sim::World`]) through a noisy, delayed intel feed.
pub use usg_sim::World;
