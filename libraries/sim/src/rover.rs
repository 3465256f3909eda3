//! A slow differential-drive robot, the vehicle of the prior dataset (it stands in for the
//! Clearpath Jackal of RECON): a round body that turns on the spot, at most 1.5 m/s, with its
//! camera higher than the car's. It shares the car's worlds, camera model and sensor model,
//! so that only the vehicle, the places and the driving differ from what the car sees.

use std::sync::Arc;

use crate::camera::CameraParams;
use crate::car::CarState;
use crate::geometry::{Vec2, closest_param, heading};
use crate::sensors::{Reading, SensorParams, Sensors};
use crate::sim::{CollisionCounter, Scene};
use crate::world::{QueryScratch, Shape, World};

/// Gravity, m/s^2: the wheels' grip is friction times this.
const GRAVITY: f64 = 9.81;

/// The rover's build.
#[derive(Debug, Clone, PartialEq)]
pub struct RoverParams {
    /// m/s, forward and reverse.
    pub max_speed: f64,
    /// rad/s.
    pub max_yaw_rate: f64,
    /// s, first-order lag of the wheel speeds behind the command.
    pub time_constant: f64,
    /// m, radius of the round body.
    pub radius: f64,
    pub camera: CameraParams,
    pub sensors: SensorParams,
    pub physics_hz: f64,
    pub control_hz: f64,
}

impl Default for RoverParams {
    fn default() -> Self {
        RoverParams {
            max_speed: 1.5,
            max_yaw_rate: 1.5,
            time_constant: 0.3,
            radius: 0.3,
            camera: CameraParams {
                fov_deg: 120.0,
                mount_height: 0.45,
                mount_forward: 0.2,
                horizon: 0.45,
                ..CameraParams::default()
            },
            sensors: SensorParams::default(),
            physics_hz: 100.0,
            control_hz: 10.0,
        }
    }
}

/// Wheel command: forward speed (m/s) and yaw rate (rad/s).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RoverInput {
    pub speed: f64,
    pub yaw_rate: f64,
}

/// One rover in a scene built with `RoverParams::camera`.
#[derive(Debug, Clone)]
pub struct Rover {
    scene: Arc<Scene>,
    params: RoverParams,
    /// The true state, in the car's terms (steering unused, wheel speed = forward speed).
    state: CarState,
    sensors: Sensors,
    reading: Reading,
    physics_steps: u64,
    time: f64,
    steps: u64,
    seed: u64,
    collisions: CollisionCounter,
    scratch: QueryScratch,
}

impl Rover {
    /// A rover at rest at `pose`; `seed` fixes all sensor noise.
    pub fn new(scene: Arc<Scene>, params: RoverParams, pose: [f64; 3], seed: u64) -> Rover {
        let [x, y, yaw] = pose;
        let mut sensors = Sensors::new(params.sensors.clone(), pose, seed);
        let state = CarState::at_rest(x, y, yaw);
        sensors.imu_sample(Vec2::zeros());
        let reading = sensors.read(&state, 0.0);
        Rover {
            scene,
            params,
            state,
            sensors,
            reading,
            physics_steps: 0,
            time: 0.0,
            steps: 0,
            seed,
            collisions: CollisionCounter::default(),
            scratch: QueryScratch::default(),
        }
    }

    pub fn scene(&self) -> &Arc<Scene> {
        &self.scene
    }

    pub fn params(&self) -> &RoverParams {
        &self.params
    }

    /// Advances one control step holding `input`; true if a new collision started.
    pub fn step(&mut self, input: RoverInput) -> bool {
        let p = &self.params;
        let inner = (p.physics_hz / p.control_hz).round().max(1.0) as usize;
        let dt = 1.0 / p.control_hz / inner as f64;
        let target_v = input.speed.clamp(-p.max_speed, p.max_speed);
        let target_w = input.yaw_rate.clamp(-p.max_yaw_rate, p.max_yaw_rate);
        let lag = 1.0 - (-dt / p.time_constant).exp();
        let mut collided = false;
        for _ in 0..inner {
            let world = &self.scene.world;
            let ground = world.ground_at(self.state.position);
            let v = self.state.wheel_speed;
            // Grip caps the acceleration; drag pulls the speed down, as on grass or sand.
            let grip = ground.friction * GRAVITY;
            let dv = ((target_v - v) * lag).clamp(-grip * dt, grip * dt)
                - v * ground.drag.min(1.0 / dt) * dt;
            let v = v + dv;
            // Skid steering on a slippery floor turns less than asked.
            let w = self.state.yaw_rate
                + (target_w * ground.friction.min(1.0) - self.state.yaw_rate) * lag;
            let before = self.state.velocity;
            self.state.wheel_speed = v;
            self.state.yaw_rate = w;
            self.state.yaw += w * dt;
            self.state.velocity = heading(self.state.yaw) * v;
            self.state.position += self.state.velocity * dt;
            let contact = self.resolve_contacts();
            self.physics_steps += 1;
            self.time = self.physics_steps as f64 * dt;
            let accel_world = (self.state.velocity - before) / dt;
            let (s, c) = self.state.yaw.sin_cos();
            self.sensors.imu_sample(Vec2::new(
                c * accel_world.x + s * accel_world.y,
                -s * accel_world.x + c * accel_world.y,
            ));
            if contact && self.collisions.contact(self.time) {
                collided = true;
            }
        }
        self.steps += 1;
        self.reading = self.sensors.read(&self.state, 1.0 / self.params.control_hz);
        collided
    }

    /// Pushes the body out of whatever it overlaps and stops its motion into it.
    fn resolve_contacts(&mut self) -> bool {
        let world = &self.scene.world;
        let r = self.params.radius;
        let mut touched = false;
        for _ in 0..3 {
            let Some((normal, depth)) =
                deepest_contact(world, self.state.position, r, &mut self.scratch)
            else {
                break;
            };
            touched = true;
            self.state.position += normal * depth;
            let into = self.state.velocity.dot(&normal);
            if into < 0.0 {
                self.state.velocity -= normal * into;
            }
            // The wheels keep only the part of the motion along the heading.
            let along = self.state.velocity.dot(&heading(self.state.yaw));
            self.state.wheel_speed = along;
            self.state.velocity = heading(self.state.yaw) * along;
        }
        touched
    }

    /// Renders the current camera frame into `out` (`camera::FRAME_BYTES` bytes).
    pub fn render(&mut self, out: &mut [u8]) {
        self.scene
            .render(&self.state, self.seed, self.steps, &mut self.scratch, out);
    }

    /// The sensors' reading at the end of the last step (pose in the frame of the start).
    pub fn reading(&self) -> &Reading {
        &self.reading
    }

    /// The true state.
    pub fn state(&self) -> &CarState {
        &self.state
    }

    /// Simulated seconds since the start.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Collisions so far (contacts separated by at least half a second).
    pub fn collisions(&self) -> u32 {
        self.collisions.count()
    }
}

/// The deepest overlap of a disc at `c` of radius `r` with the world: the direction that
/// pushes it out, and how far.
fn deepest_contact(
    world: &World,
    c: Vec2,
    r: f64,
    scratch: &mut QueryScratch,
) -> Option<(Vec2, f64)> {
    let mut best: Option<(Vec2, f64)> = None;
    let reach = Vec2::new(r, r);
    world.shapes_near(c - reach, c + reach, scratch, |shape| {
        let (nearest, extra) = match shape {
            Shape::Segment(i) => {
                let s = &world.segments[i];
                (s.a + (s.b - s.a) * closest_param(c, s.a, s.b), 0.0)
            }
            Shape::Obstacle(i) => {
                let o = &world.track.obstacles[i];
                (o.center, o.radius)
            }
        };
        let away = c - nearest;
        let d = away.norm();
        let depth = r + extra - d;
        if depth > 0.0 && best.is_none_or(|(_, b)| depth > b) {
            let normal = if d > 1e-9 {
                away / d
            } else {
                Vec2::new(1.0, 0.0)
            };
            best = Some((normal, depth));
        }
    });
    best
}

/// Distance from `p` to the nearest wall or obstacle, up to `limit`.
pub fn clearance(world: &World, p: Vec2, limit: f64, scratch: &mut QueryScratch) -> f64 {
    deepest_contact(world, p, limit, scratch).map_or(limit, |(_, depth)| limit - depth)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::Track;

    fn scene() -> Arc<Scene> {
        let square = |h: f64| {
            vec![
                Vec2::new(-h, -h),
                Vec2::new(h, -h),
                Vec2::new(h, h),
                Vec2::new(-h, h),
            ]
        };
        let track = Track {
            name: "box".into(),
            description: None,
            ground: crate::track::Ground {
                color: [100, 100, 100],
                friction: 1.0,
                drag: 0.0,
            },
            start: [0.0, 0.0, 0.0],
            route_width: 1.0,
            route: square(3.0),
            walls: vec![crate::track::Wall {
                closed: true,
                height: 1.0,
                color: [200, 200, 200],
                points: square(5.0),
            }],
            obstacles: Vec::new(),
            surfaces: Vec::new(),
        };
        Arc::new(Scene::new(track, &RoverParams::default().camera))
    }

    #[test]
    fn drives_at_most_its_top_speed_and_turns_on_the_spot() {
        let mut r = Rover::new(scene(), RoverParams::default(), [-4.0, 0.0, 0.0], 1);
        for _ in 0..30 {
            r.step(RoverInput {
                speed: 5.0,
                yaw_rate: 0.0,
            });
        }
        assert!(
            (r.state().speed() - 1.5).abs() < 0.05,
            "{}",
            r.state().speed()
        );
        let mut r = Rover::new(scene(), RoverParams::default(), [0.0, 0.0, 0.0], 1);
        for _ in 0..10 {
            r.step(RoverInput {
                speed: 0.0,
                yaw_rate: 1.0,
            });
        }
        assert!(r.state().position.norm() < 1e-9);
        assert!(r.state().yaw > 0.6, "{}", r.state().yaw);
    }

    #[test]
    fn a_wall_stops_it_and_counts_as_one_collision() {
        let mut r = Rover::new(scene(), RoverParams::default(), [3.0, 0.0, 0.0], 1);
        let mut peak = 0.0f64;
        for _ in 0..40 {
            r.step(RoverInput {
                speed: 1.5,
                yaw_rate: 0.0,
            });
            peak = peak.max(r.reading().accel_peak_horizontal);
        }
        let p = r.state().position;
        assert!(p.x <= 5.0 - 0.3 + 1e-6 && p.x > 4.5, "{p:?}");
        assert_eq!(r.collisions(), 1);
        assert!(peak > 20.0, "the impact shows on the IMU: {peak}");
        let mut scratch = QueryScratch::default();
        assert!(clearance(&r.scene().world, Vec2::new(0.0, 0.0), 10.0, &mut scratch) > 4.9);
    }
}
