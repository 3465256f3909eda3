//! The practising math of the state machine, shared by the controller (on the car) and the
//! trainer: the shifted-tanh action squashing, the observation, the mapping of actions to
//! the car, and the reward.

use fastrlap_core::config::{CarConfig, RewardConfig};
use fastrlap_core::messages::{ACTION_DIM, PROPRIO_DIM, VehicleState};

/// y = prev + d tanh((x - prev) / d), clipped to [-1, 1]: each action stays within `d` of
/// the previous one.
pub fn shifted_tanh(x: f32, prev: f32, d: f32) -> f32 {
    (prev + d * ((x - prev) / d).tanh()).clamp(-1.0, 1.0)
}

/// The pre-squash value whose shifted tanh around `prev` is `y` (the demo's actions as the
/// trainer's regression targets); a `y` the squash cannot reach from `prev` maps to that of
/// the nearest one it can, 99.9% of the way to its reach, where atanh is still finite.
pub fn inverse_shifted_tanh(y: f32, prev: f32, d: f32) -> f32 {
    let reach = 0.999;
    prev + d * ((y - prev) / d).clamp(-reach, reach).atanh()
}

/// log |dy/dx| of the shifted tanh at `x` (the scale `d` cancels): log(1 - tanh^2(u)),
/// computed as 2 (log 2 - u - softplus(-2u)) so that it stays finite for large |u|.
pub fn shifted_tanh_log_det(x: f32, prev: f32, d: f32) -> f32 {
    let u = (x - prev) / d;
    let softplus = |z: f32| z.max(0.0) + (-z.abs()).exp().ln_1p();
    2.0 * (std::f32::consts::LN_2 - u - softplus(-2.0 * u))
}

/// What an action asks of the car.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Actuation {
    /// Wheel speed target, m/s.
    pub speed: f32,
    /// Steering angle, rad.
    pub steering: f32,
}

/// Throttle -1..1 maps linearly onto min..max speed (forward only); steering -1..1 onto
/// -max..max steering.
pub fn actuation(action: [f32; ACTION_DIM], car: &CarConfig) -> Actuation {
    let throttle = action[0].clamp(-1.0, 1.0);
    let steering = action[1].clamp(-1.0, 1.0);
    Actuation {
        speed: car.min_speed + (throttle + 1.0) * 0.5 * (car.max_speed - car.min_speed),
        steering: steering * car.max_steering,
    }
}

/// The goal in the car's frame: unit vector (x forward, y left) and distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Goal {
    pub unit: [f32; 2],
    pub distance: f32,
}

/// Where `goal` (odometry frame) lies as seen from `pose` (x, y, yaw).
pub fn goal_in_car_frame(pose: [f32; 3], goal: [f32; 2]) -> Goal {
    let (dx, dy) = (goal[0] - pose[0], goal[1] - pose[1]);
    let (s, c) = pose[2].sin_cos();
    let local = [c * dx + s * dy, -s * dx + c * dy];
    let distance = local[0].hypot(local[1]);
    let unit = if distance > 1e-6 {
        [local[0] / distance, local[1] / distance]
    } else {
        [1.0, 0.0]
    };
    Goal { unit, distance }
}

/// Proprioception (14): acceleration 3, body velocity 3, angular velocity 3, goal unit
/// vector 2 and distance 1, previous action 2.
pub fn proprio(
    state: &VehicleState,
    goal: &Goal,
    prev_action: [f32; ACTION_DIM],
) -> [f32; PROPRIO_DIM] {
    let mut p = [0.0; PROPRIO_DIM];
    p[0..3].copy_from_slice(&state.accel);
    p[3..6].copy_from_slice(&state.velocity);
    p[6..9].copy_from_slice(&state.gyro);
    p[9..11].copy_from_slice(&goal.unit);
    p[11] = goal.distance;
    p[12..14].copy_from_slice(&prev_action);
    p
}

/// Paper Eq. 1: speed made good towards the goal, minus C_stuck while stuck or recovering,
/// minus C_collide times the horizontal acceleration when the collision test fires.
pub fn reward(
    velocity: [f32; 3],
    goal: &Goal,
    stuck_or_recovering: bool,
    collision_accel: Option<f32>,
    cfg: &RewardConfig,
) -> f32 {
    let made_good = velocity[0] * goal.unit[0] + velocity[1] * goal.unit[1];
    let stuck = if stuck_or_recovering {
        cfg.stuck_penalty
    } else {
        0.0
    };
    let collision = collision_accel.map_or(0.0, |a| cfg.collision_penalty * a);
    made_good - stuck - collision
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn squash_stays_near_the_previous_action_and_inverts() {
        let d = 0.2;
        for &prev in &[-0.9f32, -0.3, 0.0, 0.5] {
            for i in -50..=50 {
                let x = i as f32 * 0.1;
                let y = shifted_tanh(x, prev, d);
                assert!((y - prev).abs() <= d + 1e-6 && (-1.0..=1.0).contains(&y));
                if (y - prev).abs() < d * 0.99 && y.abs() < 1.0 {
                    let back = inverse_shifted_tanh(y, prev, d);
                    assert!(
                        (back - x).abs() < 1e-3 * (1.0 + x.abs()),
                        "{x} -> {y} -> {back}"
                    );
                }
            }
        }
        assert_eq!(shifted_tanh(0.3, 0.3, d), 0.3);
        // Out of reach: the value of the nearest reachable action, finite.
        let far = inverse_shifted_tanh(0.9, 0.0, d);
        assert!(far.is_finite() && far > inverse_shifted_tanh(0.19, 0.0, d));
    }

    #[test]
    fn log_det_matches_a_numeric_derivative() {
        let d = 0.2;
        for &(x, prev) in &[(0.1f32, 0.0f32), (-0.25, 0.1), (0.6, 0.4), (0.05, -0.5)] {
            let h = 1e-3;
            let numeric = (shifted_tanh(x + h, prev, d) - shifted_tanh(x - h, prev, d)) / (2.0 * h);
            let analytic = shifted_tanh_log_det(x, prev, d).exp();
            assert!(
                (numeric - analytic).abs() < 2e-3,
                "{x} {prev}: {numeric} vs {analytic}"
            );
        }
        assert!(shifted_tanh_log_det(100.0, 0.0, 0.2).is_finite());
    }

    #[test]
    fn goal_vector_is_in_the_car_frame() {
        // Car at (1, 1) facing +y; goal at (1, 4): straight ahead, 3 m.
        let g = goal_in_car_frame([1.0, 1.0, std::f32::consts::FRAC_PI_2], [1.0, 4.0]);
        assert!((g.unit[0] - 1.0).abs() < 1e-6 && g.unit[1].abs() < 1e-6);
        assert!((g.distance - 3.0).abs() < 1e-6);
        // Goal to the car's left.
        let g = goal_in_car_frame([0.0, 0.0, 0.0], [0.0, 2.0]);
        assert!(g.unit[0].abs() < 1e-6 && (g.unit[1] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn reward_is_speed_made_good_minus_penalties() {
        let cfg = RewardConfig::default();
        let goal = Goal {
            unit: [0.6, 0.8],
            distance: 5.0,
        };
        let v = [2.0, 1.0, 0.0];
        let made_good = 2.0 * 0.6 + 1.0 * 0.8;
        assert!((reward(v, &goal, false, None, &cfg) - made_good).abs() < 1e-6);
        assert!((reward(v, &goal, true, None, &cfg) - (made_good - 10.0)).abs() < 1e-6);
        let r = reward(v, &goal, false, Some(30.0), &cfg);
        assert!((r - (made_good - 0.2 * 30.0)).abs() < 1e-5);
    }

    #[test]
    fn actions_map_onto_the_car() {
        let car = fastrlap_core::config::Config::default().cars["sim"].clone();
        let a = actuation([-1.0, 1.0], &car);
        assert_eq!((a.speed, a.steering), (0.5, 0.5));
        let a = actuation([1.0, -1.0], &car);
        assert_eq!((a.speed, a.steering), (3.5, -0.5));
        assert_eq!(actuation([0.0, 0.0], &car).speed, 2.0);
    }
}
