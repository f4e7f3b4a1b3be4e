//! The commander in the loop (paper section 3.2): it reads the UAV group's situation
//! reports and answers each with a proofreading supplement and a combat intention.
//!
//! * [`situation`] — the simulator side of the protocol: a world written as a report or as
//!   ground truth, and an answer applied back to it (used by the actors);
//! * [`oracle`] — the scripted commander, answering from a noisy, delayed, sometimes blind
//!   view of the ground truth; deterministic for its seed;
//! * [`service`] — the commander on the bus (`usg commander`): reports and truth in,
//!   answers out, every exchange appended to a JSON-lines log;
//! * [`console`] — the console mode's web page, where a person answers one copy's requests.
//!
//! The messages themselves are defined in `usg_bus_schema::command`.

pub mod console;
pub mod oracle;
pub mod service;
pub mod situation;

pub use oracle::{NoAnswer, Oracle, OracleConfig};
pub use service::{CommanderOptions, CommanderSummary, ConsoleOptions};
pub use situation::{Applied, CopyId, NotApplied, apply, report, truth};
