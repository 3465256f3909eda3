//! Zenoh key expressions. Several cars and trainers may share one network.

/// Step batches from `car` ([`crate::wire::StepBatch`]).
pub fn steps(car: &str) -> String {
    format!("fastrlap/{car}/steps")
}

/// Telemetry batches from `car` ([`crate::wire::TelemetryBatch`]).
pub fn telemetry(car: &str) -> String {
    format!("fastrlap/{car}/telemetry")
}

/// The trainer's acknowledgements to `car` ([`crate::wire::Ack`]).
pub fn ack(car: &str) -> String {
    format!("fastrlap/{car}/ack")
}

/// Signed actors for `car` ([`crate::wire::ActorRelease`]).
pub fn actor(car: &str) -> String {
    format!("fastrlap/{car}/actor")
}

/// Signed e-stop orders for `car` ([`crate::wire::EstopOrder`]).
pub fn estop(car: &str) -> String {
    format!("fastrlap/{car}/estop")
}

/// The trainer's status ([`crate::wire::TrainerStatus`]).
pub const TRAINER_STATUS: &str = "fastrlap/trainer/status";
