//! fastrlap-practice: how the car practises, as plain library code. The controller service,
//! the trainer (demo buffer, pre-training), `fastrlap experiment` and `fastrlap practice`
//! all use this one copy, so a transition means the same thing wherever it is made.

pub mod checkpoints;
pub mod control;
pub mod features;
pub mod frames;
pub mod laps;
pub mod machine;
pub mod metrics;
pub mod simulated;

pub use machine::{Decision, Event, Mode, Options, Practice, START_ACTION, Tick};
