//! The simulator: one car in one world, stepped at the control rate with a fixed inner
//! physics step, producing sensor readings, camera frames and ground-truth laps.

use std::sync::Arc;

use serde::Deserialize;

use crate::camera::{Camera, CameraParams};
use crate::car::{Car, CarInput, CarParams, CarState};
use crate::geometry::Vec2;
use crate::route::LapCounter;
use crate::sensors::{Reading, SensorParams, Sensors};
use crate::track::Track;
use crate::world::{QueryScratch, World};

/// A contact that starts this long after the last one counts as a new collision, s.
const COLLISION_GAP_S: f64 = 0.5;

/// Counts collisions from contacts: touching again within `COLLISION_GAP_S` of the last
/// contact is the same collision (sliding along a wall is one).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct CollisionCounter {
    count: u32,
    last_contact: Option<f64>,
}

impl CollisionCounter {
    /// Records a contact at time `t`; true if it starts a new collision.
    pub(crate) fn contact(&mut self, t: f64) -> bool {
        let new = self
            .last_contact
            .is_none_or(|last| t - last > COLLISION_GAP_S);
        if new {
            self.count += 1;
        }
        self.last_contact = Some(t);
        new
    }

    pub(crate) fn count(&self) -> u32 {
        self.count
    }
}

/// Everything configurable about the simulator. Defaults: a 1/10 car, 10 Hz control,
/// 200 Hz physics.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SimParams {
    pub car: CarParams,
    pub sensors: SensorParams,
    pub camera: CameraParams,
    /// Inner integration rate, Hz.
    pub physics_hz: f64,
    /// Control (sensor and command) rate, Hz.
    pub control_hz: f64,
}

impl Default for SimParams {
    fn default() -> Self {
        SimParams {
            car: CarParams::default(),
            sensors: SensorParams::default(),
            camera: CameraParams::default(),
            physics_hz: 200.0,
            control_hz: 10.0,
        }
    }
}

/// A world and its camera, built once per track and shared by every simulator on it.
#[derive(Debug)]
pub struct Scene {
    pub world: World,
    pub camera: Camera,
}

impl Scene {
    pub fn new(track: Track, camera: &CameraParams) -> Scene {
        let world = World::new(track);
        let camera = Camera::new(&world, camera.clone());
        Scene { world, camera }
    }

    /// The frame of a vehicle at `state` after `steps` control steps; the sensor noise is
    /// fixed by the vehicle's `seed` and the step.
    pub fn render(
        &self,
        state: &CarState,
        seed: u64,
        steps: u64,
        scratch: &mut QueryScratch,
        out: &mut [u8],
    ) {
        let noise = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ steps;
        self.camera.render(
            &self.world,
            [state.position.x, state.position.y, state.yaw],
            noise,
            scratch,
            out,
        );
    }
}

/// What happened during one control step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepEvents {
    /// Lap time, if a lap completed.
    pub lap: Option<f64>,
    /// Whether a new collision started.
    pub collision: bool,
}

/// One simulated car in a scene.
#[derive(Debug, Clone)]
pub struct Sim {
    scene: Arc<Scene>,
    params: SimParams,
    car: Car,
    sensors: Sensors,
    laps: LapCounter,
    reading: Reading,
    /// Physics steps since the start: time is counted, not summed, so it never drifts.
    physics_steps: u64,
    time: f64,
    steps: u64,
    seed: u64,
    collisions: CollisionCounter,
    distance: f64,
    scratch: QueryScratch,
}

impl Sim {
    /// A car at rest at the track's start; `seed` fixes all sensor noise.
    pub fn new(scene: Arc<Scene>, params: SimParams, seed: u64) -> Sim {
        let [x, y, yaw] = scene.world.track.start;
        let car = Car::new(params.car.clone(), CarState::at_rest(x, y, yaw));
        let sensors = Sensors::new(params.sensors.clone(), [x, y, yaw], seed);
        let laps = LapCounter::new(&scene.world.route, Vec2::new(x, y));
        let mut sim = Sim {
            scene,
            params,
            car,
            sensors,
            laps,
            reading: Reading::default(),
            physics_steps: 0,
            time: 0.0,
            steps: 0,
            seed,
            collisions: CollisionCounter::default(),
            distance: 0.0,
            scratch: QueryScratch::default(),
        };
        sim.sensors.imu_sample(Vec2::zeros());
        sim.reading = sim.sensors.read(&sim.car.state, 0.0);
        sim
    }

    pub fn scene(&self) -> &Arc<Scene> {
        &self.scene
    }

    pub fn params(&self) -> &SimParams {
        &self.params
    }

    /// Seconds per control step.
    pub fn control_dt(&self) -> f64 {
        1.0 / self.params.control_hz
    }

    /// Advances one control step holding `input`.
    pub fn step(&mut self, input: CarInput) -> StepEvents {
        let inner = (self.params.physics_hz / self.params.control_hz)
            .round()
            .max(1.0) as usize;
        let dt = self.control_dt() / inner as f64;
        let mut events = StepEvents::default();
        let world = &self.scene.world;
        for _ in 0..inner {
            let before = self.car.state.position;
            let outcome = self.car.step(world, input, dt);
            self.physics_steps += 1;
            self.time = self.physics_steps as f64 * dt;
            self.distance += (self.car.state.position - before).norm();
            self.sensors.imu_sample(outcome.accel);
            if outcome.contact && self.collisions.contact(self.time) {
                events.collision = true;
            }
            if let Some(lap) = self
                .laps
                .update(&world.route, self.car.state.position, self.time)
            {
                events.lap = Some(lap);
            }
        }
        self.steps += 1;
        self.reading = self.sensors.read(&self.car.state, self.control_dt());
        events
    }

    /// Renders the current camera frame into `out` (`camera::FRAME_BYTES` bytes).
    pub fn render(&mut self, out: &mut [u8]) {
        self.scene.render(
            &self.car.state,
            self.seed,
            self.steps,
            &mut self.scratch,
            out,
        );
    }

    /// The sensors' reading at the end of the last step.
    pub fn reading(&self) -> &Reading {
        &self.reading
    }

    /// The car's true state (ground truth: for scripted drivers, metrics and tests).
    pub fn car(&self) -> &CarState {
        &self.car.state
    }

    pub fn car_params(&self) -> &CarParams {
        &self.car.params
    }

    /// Replaces the car's true state (tests and dataset generation place the car).
    pub fn set_car(&mut self, state: CarState) {
        self.car.state = state;
        self.laps = LapCounter::new(&self.scene.world.route, state.position);
    }

    /// Simulated seconds since the start.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Control steps since the start.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    pub fn lap_times(&self) -> &[f64] {
        &self.laps.lap_times
    }

    /// Unwrapped progress along the route since the start, metres.
    pub fn progress(&self) -> f64 {
        self.laps.progress
    }

    /// Position along the route, wrapped, metres.
    pub fn route_position(&self) -> f64 {
        self.laps.s()
    }

    /// Collisions so far (contacts separated by at least half a second).
    pub fn collisions(&self) -> u32 {
        self.collisions.count()
    }

    /// Distance driven, metres.
    pub fn distance(&self) -> f64 {
        self.distance
    }
}
