//! fastrlap-sim: the simulated world that stands in for the car.
//!
//! Tracks (format 1), a dynamic bicycle model with friction-capped tyres and rigid contacts,
//! a first-person camera, noisy IMU/velocity/pose sensors, ground-truth laps and scripted
//! drivers, all deterministic for a given seed; and for the prior dataset, generated worlds,
//! a slow differential-drive rover and the noisy explorer that drives it.

pub mod camera;
pub mod car;
pub mod drivers;
pub mod explorer;
pub mod geometry;
pub mod route;
pub mod rover;
pub mod sensors;
pub mod sim;
pub mod track;
pub mod world;
pub mod worlds;

pub use camera::{Camera, CameraParams, FRAME_BYTES, FRAME_SIZE};
pub use car::{Car, CarInput, CarParams, CarState, Drive};
pub use drivers::{DriverKind, ScriptedDriver};
pub use sensors::{Reading, SensorParams};
pub use sim::{Scene, Sim, SimParams, StepEvents};
pub use track::{Track, TrackError};
pub use world::World;
