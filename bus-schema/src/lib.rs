//! The one place where every message on the USG bus is defined.
//!
//! Status: the simulator milestone (issue 2) does not put anything on the bus yet. The
//! message types, the `usg/<run>/…` key expressions and the bincode / JSON encodings land
//! with the distributed actor–learner (issue 3). Only the schema version lives here now, so
//! that every later message carries it from the first commit that sends one.

/// Version of the wire schema. Bumped whenever any message layout changes; a peer that
/// sees another version rejects the message with an error naming both.
pub const SCHEMA_VERSION: u32 = 1;
