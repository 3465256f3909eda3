//! fastrlap-pose: where the car is, from its own sensors, in the odometry frame the state
//! message carries (origin and heading zero where the car started).
//!
//! [`Odometry`] integrates the wheel speed along the gyro's heading: what indoors without
//! VIO or GPS has. It drifts with the gyro's bias and wheel slip; the checkpoints of a
//! practice run come from the same estimate, so a slow drift moves them together.
//! [`HeadingEkf`] is the paper's outdoor estimate: the same prediction, corrected by GPS
//! positions and by the direction of the GPS velocity while the car moves.

mod ekf;

pub use ekf::{EkfSettings, HeadingEkf};

/// Dead reckoning from wheel speed and yaw rate.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Odometry {
    x: f64,
    y: f64,
    yaw: f64,
}

impl Odometry {
    pub fn new() -> Odometry {
        Odometry::default()
    }

    /// Advances by `dt` s at `speed` m/s (negative: reversing) turning at `yaw_rate` rad/s,
    /// along the heading at the middle of the interval.
    pub fn step(&mut self, speed: f64, yaw_rate: f64, dt: f64) {
        if !(dt > 0.0 && speed.is_finite() && yaw_rate.is_finite()) {
            return;
        }
        let mid = self.yaw + 0.5 * yaw_rate * dt;
        self.x += speed * mid.cos() * dt;
        self.y += speed * mid.sin() * dt;
        self.yaw = wrap(self.yaw + yaw_rate * dt);
    }

    /// x, y (m) and yaw (rad, within -pi..pi).
    pub fn pose(&self) -> [f64; 3] {
        [self.x, self.y, self.yaw]
    }
}

/// An angle within -pi..pi.
pub fn wrap(a: f64) -> f64 {
    let w = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    if w == -std::f64::consts::PI {
        std::f64::consts::PI
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn a_full_circle_comes_back_to_the_start() {
        // 2 m/s on a 1.5 m radius: yaw rate v/r, one lap in 2 pi r / v.
        let (v, r) = (2.0, 1.5);
        let mut o = Odometry::new();
        let steps = 1000;
        let dt = 2.0 * PI * r / v / steps as f64;
        for _ in 0..steps {
            o.step(v, v / r, dt);
        }
        let [x, y, yaw] = o.pose();
        assert!(
            x.abs() < 1e-3 && y.abs() < 1e-3 && yaw.abs() < 1e-9,
            "{x} {y} {yaw}"
        );
        // A quarter of it lands at (r, r), heading left.
        let mut o = Odometry::new();
        for _ in 0..steps / 4 {
            o.step(v, v / r, dt);
        }
        let [x, y, yaw] = o.pose();
        assert!((x - r).abs() < 1e-3 && (y - r).abs() < 1e-3 && (yaw - PI / 2.0).abs() < 1e-9);
    }

    #[test]
    fn reversing_goes_backwards_and_bad_input_is_ignored() {
        let mut o = Odometry::new();
        o.step(-1.0, 0.0, 2.0);
        assert_eq!(o.pose(), [-2.0, 0.0, 0.0]);
        o.step(f64::NAN, 0.0, 1.0);
        o.step(1.0, 0.0, -1.0);
        assert_eq!(o.pose(), [-2.0, 0.0, 0.0]);
        assert!((wrap(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap(-0.5) + 0.5).abs() < 1e-12);
    }
}
