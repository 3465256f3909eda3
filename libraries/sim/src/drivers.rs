//! Scripted drivers that know the track: the slow demo lap a careful person would drive,
//! and a privileged expert whose lap time is the reference for learned driving.

use crate::car::{CarInput, CarParams, CarState, Drive, GRAVITY};
use crate::geometry::{Vec2, heading, wrap_angle};
use crate::world::World;

/// Top speed of the expert unless told otherwise: the policy's top speed indoors in the
/// paper, so the two are compared on equal terms, m/s.
pub const DEFAULT_MAX_SPEED: f64 = 3.5;
/// Demo driving speed, m/s.
pub const DEMO_SPEED: f64 = 1.0;
/// Route sampling step of the expert's speed profile, m.
const PROFILE_STEP: f64 = 0.05;
/// Fractions of the ground's grip the expert plans to use.
const EXPERT_LATERAL_GRIP: f64 = 0.65;
const EXPERT_BRAKE_GRIP: f64 = 0.5;
const EXPERT_ACCEL_GRIP: f64 = 0.5;
/// Fraction of the drag-limited top speed the expert asks for, so wheelspin leaves grip.
const EXPERT_DRAG_MARGIN: f64 = 0.8;

/// Which scripted driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriverKind {
    Demo,
    Expert,
}

impl std::fmt::Display for DriverKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            DriverKind::Demo => "demo",
            DriverKind::Expert => "expert",
        })
    }
}

impl std::str::FromStr for DriverKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "demo" => Ok(DriverKind::Demo),
            "expert" => Ok(DriverKind::Expert),
            other => Err(format!("unknown driver {other:?}; expected demo or expert")),
        }
    }
}

/// Pure pursuit along the route with a speed profile over arc length.
#[derive(Debug, Clone)]
pub struct ScriptedDriver {
    kind: DriverKind,
    /// Speed target per `PROFILE_STEP` of route, m/s.
    profile: Vec<f64>,
    lookahead_base: f64,
    lookahead_per_speed: f64,
    /// How far ahead (seconds at current speed) the speed target looks, for braking early.
    speed_preview: f64,
    wheelbase: f64,
    max_steering: f64,
    segment: usize,
}

impl ScriptedDriver {
    pub fn new(kind: DriverKind, world: &World, car: &CarParams, max_speed: f64) -> Self {
        match kind {
            DriverKind::Demo => Self::demo(world, car),
            DriverKind::Expert => Self::expert(world, car, max_speed),
        }
    }

    /// About 1 m/s all the way round, a little slower in tight corners.
    pub fn demo(world: &World, car: &CarParams) -> Self {
        let route = &world.route;
        let n = (route.length() / PROFILE_STEP).ceil() as usize;
        let profile = (0..n)
            .map(|i| {
                let k = route.curvature_at(i as f64 * PROFILE_STEP, 0.4);
                DEMO_SPEED * if k > 1.0 { 0.8 } else { 1.0 }
            })
            .collect();
        ScriptedDriver {
            kind: DriverKind::Demo,
            profile,
            lookahead_base: 0.55,
            lookahead_per_speed: 0.0,
            speed_preview: 0.0,
            wheelbase: car.wheelbase,
            max_steering: car.max_steering,
            segment: 0,
        }
    }

    /// Fast: the speed each corner's curvature and grip allow, braking before corners,
    /// no faster than `max_speed`.
    pub fn expert(world: &World, car: &CarParams, max_speed: f64) -> Self {
        let route = &world.route;
        let n = (route.length() / PROFILE_STEP).ceil() as usize;
        let grip: Vec<(f64, f64)> = (0..n)
            .map(|i| {
                let g = world.ground_at(route.point_at(i as f64 * PROFILE_STEP));
                (g.friction, g.drag)
            })
            .collect();
        let mut v: Vec<f64> = (0..n)
            .map(|i| {
                let k = route.curvature_at(i as f64 * PROFILE_STEP, 0.5).max(1e-6);
                let (mu, drag) = grip[i];
                let corner = (EXPERT_LATERAL_GRIP * mu * GRAVITY / k).sqrt();
                let drag_limit = if drag > 0.0 {
                    EXPERT_DRAG_MARGIN * mu * GRAVITY / drag
                } else {
                    f64::INFINITY
                };
                corner.min(drag_limit).min(max_speed)
            })
            .collect();
        // Twice round each way so the limits carry across the start/finish line.
        for _ in 0..2 {
            for i in (0..n).rev() {
                let next = v[(i + 1) % n];
                let a = EXPERT_BRAKE_GRIP * grip[i].0 * GRAVITY;
                v[i] = v[i].min((next * next + 2.0 * a * PROFILE_STEP).sqrt());
            }
            for i in 0..n {
                let prev = v[(i + n - 1) % n];
                let a = EXPERT_ACCEL_GRIP * grip[i].0 * GRAVITY;
                v[i] = v[i].min((prev * prev + 2.0 * a * PROFILE_STEP).sqrt());
            }
        }
        ScriptedDriver {
            kind: DriverKind::Expert,
            profile: v,
            lookahead_base: 0.4,
            lookahead_per_speed: 0.22,
            speed_preview: 0.35,
            wheelbase: car.wheelbase,
            max_steering: car.max_steering,
            segment: 0,
        }
    }

    pub fn kind(&self) -> DriverKind {
        self.kind
    }

    fn profile_at(&self, s: f64) -> f64 {
        let n = self.profile.len();
        let i = (s / PROFILE_STEP).floor().rem_euclid(n as f64) as usize;
        self.profile[i.min(n - 1)]
    }

    /// The command for the car's true state.
    pub fn command(&mut self, world: &World, car: &CarState, params: &CarParams) -> CarInput {
        let route = &world.route;
        let rear = car.position - heading(car.yaw) * (params.wheelbase - params.cg_to_front);
        let proj = route.project_near(rear, self.segment, 3.0);
        self.segment = proj.segment;
        let speed = car.body_velocity().x.max(0.0);
        let lookahead = self.lookahead_base + self.lookahead_per_speed * speed;
        let target = route.point_at(proj.s + lookahead);
        let to_target: Vec2 = target - rear;
        let alpha = wrap_angle(to_target.y.atan2(to_target.x) - car.yaw);
        let steering = (2.0 * self.wheelbase * alpha.sin())
            .atan2(to_target.norm().max(1e-3))
            .clamp(-self.max_steering, self.max_steering);
        let preview = (speed.max(0.5) * self.speed_preview / PROFILE_STEP).ceil() as usize;
        let v = (0..=preview)
            .map(|k| self.profile_at(proj.s + k as f64 * PROFILE_STEP))
            .fold(f64::INFINITY, f64::min);
        CarInput {
            drive: Drive::Speed(v),
            steering,
        }
    }
}
