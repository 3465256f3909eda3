//! The simulator backend: the embedded simulator (`fastrlap-sim`) as a vehicle, with ground
//! truth and an optional scripted driver.

use std::sync::Arc;

use anyhow::{Result, bail};
use fastrlap_core::config::{CarConfig, Config};
use fastrlap_core::messages::{SimTruth, Stamp, VehicleState};
use fastrlap_sim::{CarInput, Drive, DriverKind, Scene, ScriptedDriver, Sim, Track};

use fastrlap_practice::simulated::{car_sim_params, vehicle_state};

use crate::vehicle::{Happened, Input, Vehicle};

/// The simulated vehicle behind the bus.
pub struct SimVehicle {
    sim: Sim,
    driver: Option<ScriptedDriver>,
}

impl SimVehicle {
    /// The simulator of `car` on `track`; `driver` drives it if given.
    pub fn new(
        config: &Config,
        car: &CarConfig,
        track: &std::path::Path,
        seed: u64,
        driver: Option<DriverKind>,
    ) -> Result<SimVehicle> {
        let params = car_sim_params(config, car)?;
        if (params.control_hz - config.sensors.rate_hz).abs() > 1e-9 {
            bail!(
                "the simulator's control_hz ({}) differs from [sensors] rate_hz ({}): set them equal",
                params.control_hz,
                config.sensors.rate_hz
            );
        }
        let track = Track::load(track)?;
        let scene = Arc::new(Scene::new(track, &params.camera));
        let driver = driver.map(|kind| {
            ScriptedDriver::new(kind, &scene.world, &params.car, f64::from(car.max_speed))
        });
        Ok(SimVehicle {
            sim: Sim::new(scene, params, seed),
            driver,
        })
    }
}

fn ns(seconds: f64) -> u64 {
    (seconds * 1e9).round() as u64
}

impl Vehicle for SimVehicle {
    fn backend(&self) -> &'static str {
        "simulator"
    }

    fn time_s(&self) -> f64 {
        self.sim.time()
    }

    fn state(&self, stamp: Stamp) -> VehicleState {
        vehicle_state(self.sim.reading(), stamp, ns(self.sim.time()))
    }

    fn truth(&self, stamp: Stamp) -> Option<SimTruth> {
        let sim = &self.sim;
        let car = sim.car();
        Some(SimTruth {
            stamp,
            sim_time_ns: ns(sim.time()),
            pose: [car.position.x, car.position.y, car.yaw],
            velocity: [car.velocity.x, car.velocity.y],
            progress_m: sim.progress(),
            distance_m: sim.distance(),
            last_lap_s: sim.lap_times().last().copied().unwrap_or(0.0),
            laps: sim.lap_times().len() as u32,
            collisions: sim.collisions(),
        })
    }

    fn capture(&mut self, rgb: &mut [u8]) -> u64 {
        self.sim.render(rgb);
        ns(self.sim.time())
    }

    fn scripted(&mut self) -> Option<(f64, f64)> {
        let sim = &self.sim;
        let input = self
            .driver
            .as_mut()?
            .command(&sim.scene().world, sim.car(), sim.car_params());
        let speed = match input.drive {
            Drive::Speed(v) => v,
            Drive::Coast => 0.0,
        };
        Some((speed, input.steering))
    }

    fn step(&mut self, input: Input) -> Happened {
        let input = match input {
            // A simulated step is atomic: staleness is decided at the next step.
            Input::Drive {
                speed, steering, ..
            } => CarInput {
                drive: Drive::Speed(speed),
                steering,
            },
            Input::Brake => CarInput::STOP,
        };
        let events = self.sim.step(input);
        Happened {
            lap_s: events.lap,
            collision: events
                .collision
                .then(|| self.sim.reading().accel_peak_horizontal),
        }
    }

    fn laps(&self) -> &[f64] {
        self.sim.lap_times()
    }

    fn collisions(&self) -> u32 {
        self.sim.collisions()
    }
}
