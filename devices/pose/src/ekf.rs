//! The heading EKF: state east, north (m), yaw (rad, from east, counter-clockwise) and the
//! gyro's bias (rad/s). Predicts with the wheel speed along the yaw rate; corrects with GPS
//! positions, and with the direction of the GPS velocity when both the wheels and the GPS
//! say the car moves (turned round when the wheels say it reverses). Standing still, the
//! GPS velocity's direction is noise and is not used.

use nalgebra::{Matrix2, Matrix4, RowVector4, Vector2, Vector4};

use crate::wrap;

/// Noise levels, the paper's car's by default.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfSettings {
    /// Wheel speed noise and slip, m/s.
    pub speed_sigma: f64,
    /// Gyro noise of one step's mean, rad/s.
    pub gyro_sigma: f64,
    /// Random walk of the gyro's bias, rad/s per sqrt(s).
    pub bias_walk: f64,
    /// GPS position noise when the receiver gives no accuracy, m.
    pub gps_sigma: f64,
    /// GPS velocity noise, m/s.
    pub gps_velocity_sigma: f64,
    /// Below this speed (wheels and GPS), the GPS velocity's direction is not used, m/s.
    pub min_speed: f64,
}

impl Default for EkfSettings {
    fn default() -> Self {
        EkfSettings {
            speed_sigma: 0.1,
            gyro_sigma: 0.02,
            bias_walk: 0.001,
            gps_sigma: 0.5,
            gps_velocity_sigma: 0.1,
            min_speed: 0.5,
        }
    }
}

/// The filter.
#[derive(Debug, Clone)]
pub struct HeadingEkf {
    settings: EkfSettings,
    x: Vector4<f64>,
    p: Matrix4<f64>,
    /// Until the first GPS position, the position is unknown.
    placed: bool,
    /// Until the first usable GPS velocity, the heading is unknown.
    heading_known: bool,
    /// The newest wheel speed, to gate and orient heading corrections.
    speed: f64,
}

/// Innovations beyond this many standard deviations are outliers (chi-square, 1 dof: 3.5
/// sigma; 2 dof likewise by the squared Mahalanobis distance).
const GATE: f64 = 12.0;

impl HeadingEkf {
    pub fn new(settings: EkfSettings) -> HeadingEkf {
        HeadingEkf {
            settings,
            x: Vector4::zeros(),
            p: Matrix4::from_diagonal(&Vector4::new(1e6, 1e6, 10.0, 0.01)),
            placed: false,
            heading_known: false,
            speed: 0.0,
        }
    }

    /// East, north (m) and yaw (rad).
    pub fn pose(&self) -> [f64; 3] {
        [self.x[0], self.x[1], self.x[2]]
    }

    /// The gyro's bias as estimated, rad/s.
    pub fn gyro_bias(&self) -> f64 {
        self.x[3]
    }

    /// Whether both position and heading have been seen.
    pub fn ready(&self) -> bool {
        self.placed && self.heading_known
    }

    /// Standard deviation of the yaw, rad.
    pub fn yaw_sigma(&self) -> f64 {
        self.p[(2, 2)].sqrt()
    }

    /// Advances by `dt` s at wheel speed `speed` (m/s) and measured yaw rate `yaw_rate`.
    pub fn predict(&mut self, speed: f64, yaw_rate: f64, dt: f64) {
        if !(dt > 0.0 && speed.is_finite() && yaw_rate.is_finite()) {
            return;
        }
        let s = &self.settings;
        self.speed = speed;
        let w = yaw_rate - self.x[3];
        let mid = self.x[2] + 0.5 * w * dt;
        let (sin, cos) = mid.sin_cos();
        self.x[0] += speed * cos * dt;
        self.x[1] += speed * sin * dt;
        self.x[2] = wrap(self.x[2] + w * dt);
        let mut f = Matrix4::identity();
        f[(0, 2)] = -speed * sin * dt;
        f[(1, 2)] = speed * cos * dt;
        f[(0, 3)] = 0.5 * speed * sin * dt * dt;
        f[(1, 3)] = -0.5 * speed * cos * dt * dt;
        f[(2, 3)] = -dt;
        let along = (s.speed_sigma * dt).powi(2);
        let q = Matrix4::from_diagonal(&Vector4::new(
            along * cos * cos + 1e-6 * dt,
            along * sin * sin + 1e-6 * dt,
            (s.gyro_sigma * dt).powi(2),
            s.bias_walk.powi(2) * dt,
        ));
        self.p = f * self.p * f.transpose() + q;
    }

    /// Corrects with a GPS position (east, north, m) of accuracy `sigma` (m), if known.
    pub fn gps_position(&mut self, east: f64, north: f64, sigma: Option<f64>) {
        let sigma = sigma
            .filter(|s| *s > 0.0)
            .unwrap_or(self.settings.gps_sigma);
        if !self.placed {
            self.x[0] = east;
            self.x[1] = north;
            self.p[(0, 0)] = sigma * sigma;
            self.p[(1, 1)] = sigma * sigma;
            self.placed = true;
            return;
        }
        let h = nalgebra::Matrix2x4::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0);
        let r = Matrix2::from_diagonal_element(sigma * sigma);
        let y = Vector2::new(east - self.x[0], north - self.x[1]);
        let s = h * self.p * h.transpose() + r;
        let Some(s_inv) = s.try_inverse() else {
            return;
        };
        if (y.transpose() * s_inv * y)[0] > GATE && self.ready() {
            return;
        }
        let k = self.p * h.transpose() * s_inv;
        self.x += k * y;
        self.x[2] = wrap(self.x[2]);
        self.p = (Matrix4::identity() - k * h) * self.p;
    }

    /// Corrects with the GPS velocity (north, east, m/s), when the car is moving.
    pub fn gps_velocity(&mut self, north: f64, east: f64) {
        let s = &self.settings;
        let gps_speed = north.hypot(east);
        if gps_speed < s.min_speed || self.speed.abs() < s.min_speed {
            return;
        }
        let mut yaw = north.atan2(east);
        if self.speed < 0.0 {
            yaw = wrap(yaw + std::f64::consts::PI);
        }
        let sigma = (s.gps_velocity_sigma / gps_speed).max(0.01);
        if !self.heading_known {
            self.x[2] = yaw;
            self.p[(2, 2)] = sigma * sigma;
            self.heading_known = true;
            return;
        }
        let h = RowVector4::new(0.0, 0.0, 1.0, 0.0);
        let innovation = wrap(yaw - self.x[2]);
        let var = (h * self.p * h.transpose())[0] + sigma * sigma;
        if innovation * innovation / var > GATE {
            return;
        }
        let k = self.p * h.transpose() / var;
        self.x += k * innovation;
        self.x[2] = wrap(self.x[2]);
        self.p = (Matrix4::identity() - k * h) * self.p;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic normal sampler (no test dependency on a random crate).
    struct Noise(u64);

    impl Noise {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }

        fn normal(&mut self) -> f64 {
            let (u, v) = (self.uniform().max(1e-12), self.uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }
    }

    /// The true speed and yaw rate at time t of a 150 s drive: accelerate, weave, a tight
    /// turn, stop for 6 s, reverse for 6 s, stop, then drive on.
    fn truth(t: f64) -> (f64, f64) {
        match t {
            t if t < 5.0 => (0.5 * t, 0.0),
            t if t < 40.0 => (2.5, 0.4 * (0.3 * t).sin()),
            t if t < 50.0 => (1.5, 0.8),
            t if t < 56.0 => (0.0, 0.0),
            t if t < 62.0 => (-1.0, -0.2),
            t if t < 66.0 => (0.0, 0.0),
            t if t < 150.0 => (3.0, 0.3 * (0.1 * t).cos()),
            _ => (0.0, 0.0),
        }
    }

    /// Runs the filter on a synthetic drive; returns the heading errors after 10 s, rad.
    fn drive(seed: u64, gyro_bias: f64, gps_sigma: f64) -> Vec<f64> {
        let mut noise = Noise(seed);
        let dt = 0.1;
        let mut ekf = HeadingEkf::new(EkfSettings::default());
        let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, 1.0f64);
        let mut errors = Vec::new();
        for i in 0..1500 {
            let t = i as f64 * dt;
            let (v, w) = truth(t);
            let mid = yaw + 0.5 * w * dt;
            x += v * mid.cos() * dt;
            y += v * mid.sin() * dt;
            yaw = wrap(yaw + w * dt);
            let speed = v * 1.05 + 0.02 * noise.normal();
            let rate = w + gyro_bias + 0.01 * noise.normal();
            ekf.predict(speed, rate, dt);
            // GPS at 5 Hz.
            if i % 2 == 0 {
                let (e, n) = (
                    x + gps_sigma * noise.normal(),
                    y + gps_sigma * noise.normal(),
                );
                ekf.gps_position(e, n, Some(gps_sigma));
                let (vn, ve) = (
                    v * yaw.sin() + 0.1 * noise.normal(),
                    v * yaw.cos() + 0.1 * noise.normal(),
                );
                ekf.gps_velocity(vn, ve);
            }
            if t >= 10.0 {
                errors.push(wrap(ekf.pose()[2] - yaw));
            }
        }
        errors
    }

    #[test]
    fn the_heading_stays_within_bounds_through_noise_bias_stops_and_reversing() {
        for (seed, bias, gps) in [(1, 0.02, 0.3), (2, -0.03, 0.05), (3, 0.05, 1.0)] {
            let errors = drive(seed, bias, gps);
            let max = errors.iter().fold(0.0f64, |m, e| m.max(e.abs()));
            let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
            eprintln!(
                "seed {seed}, gyro bias {bias} rad/s, GPS {gps} m: heading error max {:.1} deg, rms {:.2} deg",
                max.to_degrees(),
                rms.to_degrees()
            );
            // Without the bias estimate, 6 s standing still at 0.05 rad/s would be 17 deg.
            assert!(
                max < 5f64.to_radians(),
                "max heading error {:.1} deg",
                max.to_degrees()
            );
            assert!(
                rms < 1.5f64.to_radians(),
                "rms heading error {:.2} deg",
                rms.to_degrees()
            );
        }
    }

    #[test]
    fn the_gyro_bias_is_learned_while_driving() {
        let mut ekf = HeadingEkf::new(EkfSettings::default());
        let (mut x, mut y) = (0.0, 0.0);
        for _ in 0..600 {
            x += 2.0 * 0.1;
            ekf.predict(2.0, 0.03, 0.1);
            ekf.gps_position(x, y, Some(0.1));
            ekf.gps_velocity(0.0, 2.0);
            y += 0.0;
        }
        assert!(
            (ekf.gyro_bias() - 0.03).abs() < 0.005,
            "{}",
            ekf.gyro_bias()
        );
        assert!(ekf.pose()[2].abs() < 0.02);
    }

    #[test]
    fn no_heading_from_a_standing_car_and_none_before_it_moves() {
        let mut ekf = HeadingEkf::new(EkfSettings::default());
        ekf.predict(0.0, 0.0, 0.1);
        ekf.gps_position(5.0, 5.0, None);
        ekf.gps_velocity(0.3, 0.1);
        assert!(!ekf.ready());
        assert_eq!(&ekf.pose()[..2], &[5.0, 5.0]);
        ekf.predict(1.0, 0.0, 0.1);
        ekf.gps_velocity(1.0, 0.0);
        assert!(ekf.ready());
        assert!((ekf.pose()[2] - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        // Reversing north: the car faces south.
        let mut back = HeadingEkf::new(EkfSettings::default());
        back.predict(-1.0, 0.0, 0.1);
        back.gps_velocity(1.0, 0.0);
        assert!((back.pose()[2] + std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    }
}
