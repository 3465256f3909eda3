//! The simulator as the practising logic sees it: its sensor reading as the bus's state
//! message and its ground truth as lap accounting, the same for the sensors service's
//! simulator backend and for in-process runs (`fastrlap experiment`, the demo buffer).

use std::path::Path;

use anyhow::{Context, Result};
use fastrlap_core::config::{CarConfig, Config};
use fastrlap_core::messages::{Stamp, VehicleState};
use fastrlap_sim::{Reading, Sim, SimParams};

use crate::laps::TruthPoint;

/// Simulator parameters from a file (`config/sim.toml` lists every key), or the defaults.
pub fn load_sim_params(path: Option<&Path>) -> Result<SimParams> {
    let Some(path) = path else {
        return Ok(SimParams::default());
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read simulator config {}", path.display()))?;
    toml::from_str(&text).map_err(|e| anyhow::anyhow!("simulator config {}: {e}", path.display()))
}

/// The simulator parameters of `car`: its `sim_config` (relative to the config file), or
/// the defaults. The sensors service, `experiment` and `practice` all read them here.
pub fn car_sim_params(config: &Config, car: &CarConfig) -> Result<SimParams> {
    load_sim_params(
        car.sim_config
            .as_ref()
            .map(|p| config.resolve(p))
            .as_deref(),
    )
}

/// The state message for a simulated sensor reading.
pub fn vehicle_state(r: &Reading, stamp: Stamp, sensor_time_ns: u64) -> VehicleState {
    let to32 = |v: [f64; 3]| v.map(|x| x as f32);
    VehicleState {
        stamp,
        sensor_time_ns,
        accel: to32(r.accel),
        accel_peak_horizontal: r.accel_peak_horizontal as f32,
        gyro: to32(r.gyro),
        velocity: to32(r.velocity),
        pose: to32(r.pose),
        wheel_speed: r.wheel_speed as f32,
        // The sensors service says whether the e-stop holds.
        estop: 0,
    }
}

/// The simulator's clock, ns.
pub fn sim_ns(sim: &Sim) -> u64 {
    (sim.time() * 1e9).round() as u64
}

/// The stamp of step `seq` in process: captured at simulated time, by instance 0.
pub fn in_process(seq: u64, sim: &Sim) -> Stamp {
    Stamp {
        seq,
        capture_ns: sim_ns(sim),
        instance: 0,
    }
}

/// The state of an in-process simulator at step `seq`.
pub fn state_of(sim: &Sim, seq: u64) -> VehicleState {
    vehicle_state(sim.reading(), in_process(seq, sim), sim_ns(sim))
}

/// The ground truth of an in-process simulator, as the supervisor counts it.
pub fn truth_of(sim: &Sim) -> TruthPoint {
    TruthPoint {
        instance: 0,
        sim_time_s: sim.time(),
        laps: sim.lap_times().len() as u32,
        last_lap_s: sim.lap_times().last().copied().unwrap_or(0.0),
        collisions: sim.collisions(),
    }
}
