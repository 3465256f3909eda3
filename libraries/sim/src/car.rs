//! A 1/10-scale Ackermann car (like a Traxxas Slash 4x4): steering servo, speed-controlled
//! motor, dynamic bicycle model with friction-capped tyre forces, and rigid-body contact with
//! walls and obstacles.

use serde::Deserialize;

use crate::geometry::{Vec2, cross, heading};
use crate::world::{QueryScratch, Shape, World};

/// Standard gravity, m/s^2.
pub const GRAVITY: f64 = 9.81;
/// Below this speed the slip angle uses this as its denominator, so tyres stay well-posed
/// at rest.
const MIN_SLIP_SPEED: f64 = 0.5;
/// Fraction of one step's lateral slip a tyre may remove per step: keeps the stiff low-speed
/// tyre stable at the fixed inner step.
const SLIP_RELAXATION: f64 = 0.8;
/// Passes of contact resolution per inner step (corners between two walls need several).
const CONTACT_PASSES: usize = 4;

/// Physical parameters of the car. Defaults are a Traxxas Slash 4x4 (1/10).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CarParams {
    /// kg
    pub mass: f64,
    /// kg m^2, about the vertical axis through the centre of mass
    pub yaw_inertia: f64,
    /// m, front to rear axle
    pub wheelbase: f64,
    /// m, centre of mass to front axle
    pub cg_to_front: f64,
    /// m, body rectangle (collides with walls and obstacles), centred on the centre of mass
    pub body_length: f64,
    pub body_width: f64,
    /// rad, largest steering angle either way
    pub max_steering: f64,
    /// rad/s, steering servo slew rate
    pub steering_rate: f64,
    /// s, first-order lag of the motor controller's speed tracking
    pub motor_time_constant: f64,
    /// m/s, fastest speed the motor controller accepts forwards and backwards
    pub max_forward_speed: f64,
    pub max_reverse_speed: f64,
    /// cornering stiffness per newton of load, 1/rad
    pub cornering_stiffness: f64,
    /// s, how fast tyre grip closes a gap between wheel and ground speed
    pub longitudinal_slip_time: f64,
    /// coefficient of restitution against walls and obstacles
    pub contact_restitution: f64,
    /// friction coefficient of the body sliding along a wall
    pub contact_friction: f64,
}

impl Default for CarParams {
    fn default() -> Self {
        CarParams {
            mass: 2.7,
            yaw_inertia: 0.055,
            wheelbase: 0.33,
            cg_to_front: 0.17,
            body_length: 0.45,
            body_width: 0.25,
            max_steering: 0.5,
            steering_rate: 6.0,
            motor_time_constant: 0.3,
            max_forward_speed: 8.0,
            max_reverse_speed: 3.0,
            cornering_stiffness: 8.0,
            longitudinal_slip_time: 0.05,
            contact_restitution: 0.3,
            contact_friction: 0.4,
        }
    }
}

/// What the motor controller is asked to do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Drive {
    /// Track a wheel speed, m/s (negative drives backwards); zero brakes.
    Speed(f64),
    /// No motor torque: the car rolls freely.
    Coast,
}

/// Inputs to the car for one inner step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarInput {
    pub drive: Drive,
    /// Steering angle target, rad, positive to the left.
    pub steering: f64,
}

impl CarInput {
    pub const STOP: CarInput = CarInput {
        drive: Drive::Speed(0.0),
        steering: 0.0,
    };
}

/// The car's true state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarState {
    /// Centre of mass, world frame.
    pub position: Vec2,
    pub yaw: f64,
    /// Velocity of the centre of mass, world frame.
    pub velocity: Vec2,
    pub yaw_rate: f64,
    /// Actual steering angle.
    pub steering: f64,
    /// Wheel surface speed driven by the motor, m/s.
    pub wheel_speed: f64,
}

impl CarState {
    pub fn at_rest(x: f64, y: f64, yaw: f64) -> CarState {
        CarState {
            position: Vec2::new(x, y),
            yaw,
            velocity: Vec2::zeros(),
            yaw_rate: 0.0,
            steering: 0.0,
            wheel_speed: 0.0,
        }
    }

    /// Velocity in the body frame (x forward, y left).
    pub fn body_velocity(&self) -> Vec2 {
        let (s, c) = self.yaw.sin_cos();
        Vec2::new(
            c * self.velocity.x + s * self.velocity.y,
            -s * self.velocity.x + c * self.velocity.y,
        )
    }

    pub fn speed(&self) -> f64 {
        self.velocity.norm()
    }
}

/// What one inner step measured, for the IMU and collision bookkeeping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// Specific force on the body (gravity excluded), body frame, m/s^2: what an
    /// accelerometer reads, contact impulses included.
    pub accel: Vec2,
    /// Whether the body touched a wall or obstacle this step.
    pub contact: bool,
}

/// A contact found between the body and a shape.
#[derive(Debug, Clone, Copy)]
struct Contact {
    /// Unit normal pointing from the shape into the car.
    normal: Vec2,
    depth: f64,
    point: Vec2,
}

fn perp(v: Vec2) -> Vec2 {
    Vec2::new(-v.y, v.x)
}

fn rotate_to_world(yaw: f64, v: Vec2) -> Vec2 {
    let (s, c) = yaw.sin_cos();
    Vec2::new(c * v.x - s * v.y, s * v.x + c * v.y)
}

/// Tyre force of one axle in the wheel frame (longitudinal, lateral), friction-capped.
struct Axle {
    /// Share of the car's mass carried by this axle, kg.
    mass: f64,
    /// Effective mass for a lateral push at this axle (translation and rotation), kg.
    lateral_mass: f64,
    /// Normal load, N.
    load: f64,
}

impl Axle {
    fn force(
        &self,
        params: &CarParams,
        friction: f64,
        v_long: f64,
        v_lat: f64,
        wheel: Option<f64>,
        dt: f64,
    ) -> Vec2 {
        let stiffness = params.cornering_stiffness * self.load;
        let lat_cap = SLIP_RELAXATION * self.lateral_mass * v_lat.abs() / dt;
        let lateral =
            (-stiffness * v_lat / v_long.abs().max(MIN_SLIP_SPEED)).clamp(-lat_cap, lat_cap);
        let longitudinal = wheel.map_or(0.0, |w| {
            let gap = w - v_long;
            let cap = SLIP_RELAXATION * self.mass * gap.abs() / dt;
            (self.mass * gap / params.longitudinal_slip_time).clamp(-cap, cap)
        });
        let f = Vec2::new(longitudinal, lateral);
        let limit = friction * self.load;
        let n = f.norm();
        if n > limit { f * (limit / n) } else { f }
    }
}

/// The simulated car: parameters, state and contact bookkeeping.
#[derive(Debug, Clone)]
pub struct Car {
    pub params: CarParams,
    pub state: CarState,
    scratch: QueryScratch,
}

impl Car {
    pub fn new(params: CarParams, state: CarState) -> Car {
        Car {
            params,
            state,
            scratch: QueryScratch::default(),
        }
    }

    /// Advances the car by `dt` seconds.
    pub fn step(&mut self, world: &World, input: CarInput, dt: f64) -> StepOutcome {
        let p = &self.params;
        let s = &mut self.state;

        let target = input.steering.clamp(-p.max_steering, p.max_steering);
        s.steering += (target - s.steering).clamp(-p.steering_rate * dt, p.steering_rate * dt);

        let wheel = match input.drive {
            Drive::Speed(v) => {
                let v = v.clamp(-p.max_reverse_speed, p.max_forward_speed);
                s.wheel_speed += (v - s.wheel_speed) * (1.0 - (-dt / p.motor_time_constant).exp());
                Some(s.wheel_speed)
            }
            Drive::Coast => None,
        };

        let lf = p.cg_to_front;
        let lr = p.wheelbase - lf;
        let front_mass = p.mass * lr / p.wheelbase;
        let rear_mass = p.mass * lf / p.wheelbase;
        let front = Axle {
            mass: front_mass,
            lateral_mass: 1.0 / (1.0 / p.mass + lf * lf / p.yaw_inertia),
            load: front_mass * GRAVITY,
        };
        let rear = Axle {
            mass: rear_mass,
            lateral_mass: 1.0 / (1.0 / p.mass + lr * lr / p.yaw_inertia),
            load: rear_mass * GRAVITY,
        };

        let fwd = heading(s.yaw);
        let ground_front = world.ground_at(s.position + fwd * lf);
        let ground_rear = world.ground_at(s.position - fwd * lr);
        let drag = 0.5 * (ground_front.drag + ground_rear.drag);

        let v = s.body_velocity();
        let r = s.yaw_rate;
        let (sd, cd) = s.steering.sin_cos();
        let (vxf, vyf) = (v.x, v.y + lf * r);
        let f_front = front.force(
            p,
            ground_front.friction,
            cd * vxf + sd * vyf,
            -sd * vxf + cd * vyf,
            wheel,
            dt,
        );
        let f_rear = rear.force(p, ground_rear.friction, v.x, v.y - lr * r, wheel, dt);
        let front_body = Vec2::new(
            f_front.x * cd - f_front.y * sd,
            f_front.x * sd + f_front.y * cd,
        );
        let force = front_body + f_rear;
        let moment = lf * front_body.y - lr * f_rear.y;
        // Drag cannot reverse the motion within a step.
        let drag_accel = -v * drag.min(1.0 / dt);
        let accel_body = force / p.mass + drag_accel;

        s.velocity += rotate_to_world(s.yaw, accel_body) * dt;
        s.yaw_rate += moment / p.yaw_inertia * dt;
        s.yaw += s.yaw_rate * dt;
        s.position += s.velocity * dt;
        if wheel.is_none() {
            s.wheel_speed = s.body_velocity().x;
        }

        let velocity_before = s.velocity;
        let contact = self.resolve_contacts(world);
        let impulse_accel = self.world_to_body(self.state.velocity - velocity_before) / dt;
        StepOutcome {
            accel: accel_body + impulse_accel,
            contact,
        }
    }

    fn world_to_body(&self, v: Vec2) -> Vec2 {
        let (s, c) = self.state.yaw.sin_cos();
        Vec2::new(c * v.x + s * v.y, -s * v.x + c * v.y)
    }

    /// Body corners, world frame.
    pub fn corners(&self) -> [Vec2; 4] {
        let (hx, hy) = (self.params.body_length / 2.0, self.params.body_width / 2.0);
        let ex = heading(self.state.yaw);
        let ey = perp(ex);
        let c = self.state.position;
        [
            c + ex * hx + ey * hy,
            c + ex * hx - ey * hy,
            c - ex * hx - ey * hy,
            c - ex * hx + ey * hy,
        ]
    }

    fn resolve_contacts(&mut self, world: &World) -> bool {
        let mut touched = false;
        let mut contacts = Vec::<Contact>::new();
        for _ in 0..CONTACT_PASSES {
            let reach = Vec2::new(1.0, 1.0) * (self.params.body_length + self.params.body_width);
            let c = self.state.position;
            contacts.clear();
            let mut scratch = std::mem::take(&mut self.scratch);
            world.shapes_near(c - reach, c + reach, &mut scratch, |shape| {
                if let Some(k) = self.contact_with(world, shape) {
                    contacts.push(k);
                }
            });
            self.scratch = scratch;
            let Some(deepest) = contacts
                .iter()
                .copied()
                .max_by(|a, b| a.depth.total_cmp(&b.depth))
            else {
                break;
            };
            touched = true;
            self.apply_contact(deepest);
        }
        touched
    }

    fn contact_with(&self, world: &World, shape: Shape) -> Option<Contact> {
        let (hx, hy) = (self.params.body_length / 2.0, self.params.body_width / 2.0);
        let ex = heading(self.state.yaw);
        let ey = perp(ex);
        let c = self.state.position;
        match shape {
            Shape::Segment(i) => {
                let seg = &world.segments[i];
                let (a, b) = (seg.a, seg.b);
                let dir = (b - a).normalize();
                let mut n = perp(dir);
                if (c - a).dot(&n) < 0.0 {
                    n = -n;
                }
                let radius = |u: Vec2| hx * ex.dot(&u).abs() + hy * ey.dot(&u).abs();
                // Separating axis along the wall's normal: push the car to its own side.
                let depth_n = radius(n) - (c - a).dot(&n);
                if depth_n <= 0.0 {
                    return None;
                }
                let mut best = {
                    let corners = self.corners();
                    let depth_of = |k: &Vec2| (a - k).dot(&n);
                    let max = corners.iter().map(depth_of).fold(f64::MIN, f64::max);
                    let deep: Vec<Vec2> = corners
                        .iter()
                        .filter(|k| depth_of(k) > max - 1e-3)
                        .copied()
                        .collect();
                    let point = deep.iter().sum::<Vec2>() / deep.len() as f64;
                    Contact {
                        normal: n,
                        depth: depth_n,
                        point,
                    }
                };
                // Separating axes along the body's sides: a wall's end or corner pokes into
                // the car. Joints between nearly straight segments are not ends, so sliding
                // along a wall never snags on them.
                for u in [ex, ey] {
                    let half = radius(u);
                    let (pa, pb) = ((a - c).dot(&u), (b - c).dot(&u));
                    let push_pos = pa.max(pb) + half; // move the car by +u
                    let push_neg = half - pa.min(pb); // move the car by -u
                    if push_pos <= 0.0 || push_neg <= 0.0 {
                        return None;
                    }
                    let (depth, normal, end, is_corner) = if push_pos < push_neg {
                        let a_end = pa > pb;
                        (
                            push_pos,
                            u,
                            if a_end { a } else { b },
                            if a_end { seg.corner_a } else { seg.corner_b },
                        )
                    } else {
                        let a_end = pa < pb;
                        (
                            push_neg,
                            -u,
                            if a_end { a } else { b },
                            if a_end { seg.corner_a } else { seg.corner_b },
                        )
                    };
                    if is_corner && depth < best.depth {
                        best = Contact {
                            normal,
                            depth,
                            point: end,
                        };
                    }
                }
                Some(best)
            }
            Shape::Obstacle(i) => {
                let o = &world.track.obstacles[i];
                let q = o.center - c;
                let local = Vec2::new(q.dot(&ex), q.dot(&ey));
                let closest = Vec2::new(local.x.clamp(-hx, hx), local.y.clamp(-hy, hy));
                let d = local - closest;
                let dist = d.norm();
                if dist >= o.radius {
                    return None;
                }
                let to_world = |v: Vec2| ex * v.x + ey * v.y;
                if dist > 1e-9 {
                    Some(Contact {
                        normal: -to_world(d / dist),
                        depth: o.radius - dist,
                        point: c + to_world(closest),
                    })
                } else {
                    // Centre inside the body: leave through the nearest side.
                    let gaps = [
                        (hx - local.x, Vec2::new(-1.0, 0.0)),
                        (hx + local.x, Vec2::new(1.0, 0.0)),
                        (hy - local.y, Vec2::new(0.0, -1.0)),
                        (hy + local.y, Vec2::new(0.0, 1.0)),
                    ];
                    let (gap, dir) = gaps
                        .into_iter()
                        .min_by(|a, b| a.0.total_cmp(&b.0))
                        .expect("four sides");
                    Some(Contact {
                        normal: to_world(dir),
                        depth: gap + o.radius,
                        point: o.center,
                    })
                }
            }
        }
    }

    fn apply_contact(&mut self, k: Contact) {
        let p = &self.params;
        let s = &mut self.state;
        s.position += k.normal * (k.depth + 1e-6);
        let rp = k.point - s.position;
        let vp = s.velocity + perp(rp) * s.yaw_rate;
        let vn = vp.dot(&k.normal);
        if vn >= 0.0 {
            return;
        }
        let rn = cross(rp, k.normal);
        let jn = -(1.0 + p.contact_restitution) * vn / (1.0 / p.mass + rn * rn / p.yaw_inertia);
        let t = perp(k.normal);
        let rt = cross(rp, t);
        let vt = vp.dot(&t);
        let jt = (-vt / (1.0 / p.mass + rt * rt / p.yaw_inertia))
            .clamp(-p.contact_friction * jn, p.contact_friction * jn);
        let impulse = k.normal * jn + t * jt;
        s.velocity += impulse / p.mass;
        s.yaw_rate += cross(rp, impulse) / p.yaw_inertia;
    }
}
