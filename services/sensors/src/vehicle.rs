//! The one interface between the sensors service and what it drives. The service publishes
//! what a vehicle senses and applies the commands it gets; only the backend (the simulator
//! now, the car's devices next) knows where readings come from and where commands go.

use fastrlap_core::messages::{SimTruth, Stamp, VehicleState};

/// What the vehicle is told to do for one control period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Input {
    /// Hold this wheel speed (m/s, negative reverses) and steering angle (rad), for at
    /// most `fresh_for` s: then the command is stale. A vehicle that acts between steps (a
    /// car's motor driver) brakes by itself then, so silence brakes within the timeout,
    /// not a control period later.
    Drive {
        speed: f64,
        steering: f64,
        fresh_for: f64,
    },
    /// Brake to a stop, straight ahead: no command, a stale one, or a stop.
    Brake,
}

/// What happened during one control period.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Happened {
    /// A lap completed, with its time, s (where the vehicle knows its laps: the simulator).
    pub lap_s: Option<f64>,
    /// A collision, with its peak horizontal acceleration, m/s^2 (ground truth).
    pub collision: Option<f64>,
}

/// A vehicle behind the bus.
pub trait Vehicle {
    /// What it is, for the logs ("simulator", "car").
    fn backend(&self) -> &'static str;
    /// The vehicle's clock, s (simulated time in the simulator).
    fn time_s(&self) -> f64;
    /// The state as sensed now, under `stamp`.
    fn state(&self, stamp: Stamp) -> VehicleState;
    /// Ground truth now, under `stamp`, where there is any (the simulator).
    fn truth(&self, stamp: Stamp) -> Option<SimTruth>;
    /// Writes the newest camera frame (128x128 RGB, row-major); returns when it was
    /// captured on the vehicle's clock, ns.
    fn capture(&mut self, rgb: &mut [u8]) -> u64;
    /// What a scripted driver on board would do now (speed m/s, steering rad), if one
    /// drives: its commands go out on the command topic like anyone else's.
    fn scripted(&mut self) -> Option<(f64, f64)>;
    /// Applies `input` for one control period.
    fn step(&mut self, input: Input) -> Happened;
    /// Laps completed (ground truth; 0 where unknown).
    fn laps(&self) -> &[f64];
    /// Collisions so far (ground truth; 0 where unknown).
    fn collisions(&self) -> u32;
    /// What is failing now, if anything: the service brakes while it lasts.
    fn fault(&self) -> Option<String> {
        None
    }
    /// Device faults so far.
    fn faults(&self) -> u64 {
        0
    }
}
