//! Sensor models: an IMU with noise and bias, a velocity estimate, wheel speed, and a pose
//! estimate in an odometry frame that drifts and jitters the way VIO or GPS does.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Deserialize;

use crate::car::{CarState, GRAVITY};
use crate::geometry::{Vec2, wrap_angle};

/// Noise levels of the simulated sensors (about those of a UM7 IMU and a T265 tracker).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SensorParams {
    /// m/s^2, white noise of each accelerometer sample
    pub accel_noise: f64,
    /// m/s^2, standard deviation of the constant accelerometer bias
    pub accel_bias: f64,
    /// rad/s, white noise of each gyro sample
    pub gyro_noise: f64,
    /// rad/s, standard deviation of the constant gyro bias
    pub gyro_bias: f64,
    /// m/s, white noise of the body-frame velocity estimate
    pub velocity_noise: f64,
    /// m/s, white noise of the wheel speed
    pub wheel_speed_noise: f64,
    /// m, white noise of the pose estimate's position
    pub position_noise: f64,
    /// rad, white noise of the pose estimate's heading
    pub yaw_noise: f64,
    /// m, steady-state standard deviation of the slowly wandering position drift
    pub position_drift: f64,
    /// rad, steady-state standard deviation of the slowly wandering heading drift
    pub yaw_drift: f64,
    /// s, correlation time of the drift
    pub drift_time: f64,
    /// m/s^2, range of each accelerometer axis (readings saturate there, as a real IMU's
    /// do in a crash)
    pub accel_range: f64,
}

impl Default for SensorParams {
    fn default() -> Self {
        SensorParams {
            accel_noise: 0.15,
            accel_bias: 0.05,
            gyro_noise: 0.01,
            gyro_bias: 0.003,
            velocity_noise: 0.03,
            wheel_speed_noise: 0.02,
            position_noise: 0.02,
            yaw_noise: 0.005,
            position_drift: 0.25,
            yaw_drift: 0.01,
            drift_time: 60.0,
            accel_range: 8.0 * GRAVITY,
        }
    }
}

/// What the vehicle's sensors report once per control step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Reading {
    /// Linear acceleration (specific force, gravity included on z), body frame, m/s^2,
    /// averaged over the control step.
    pub accel: [f64; 3],
    /// Largest horizontal acceleration magnitude of any IMU sample in the step, m/s^2.
    pub accel_peak_horizontal: f64,
    /// Angular velocity, body frame, rad/s.
    pub gyro: [f64; 3],
    /// Body-frame linear velocity estimate, m/s.
    pub velocity: [f64; 3],
    /// Pose estimate x, y, yaw in the odometry frame (origin at the start pose).
    pub pose: [f64; 3],
    /// Wheel speed, m/s.
    pub wheel_speed: f64,
}

fn normal(rng: &mut Xoshiro256PlusPlus) -> f64 {
    StandardNormal.sample(rng)
}

/// Accumulates IMU samples over a control step and turns true states into readings.
#[derive(Debug, Clone)]
pub struct Sensors {
    params: SensorParams,
    rng: Xoshiro256PlusPlus,
    accel_bias: [f64; 3],
    gyro_bias: [f64; 3],
    origin: [f64; 3],
    drift: [f64; 3],
    sum_accel: [f64; 3],
    peak: f64,
    samples: u32,
}

impl Sensors {
    /// `origin` is the start pose: the odometry frame's origin, as on a real tracker.
    pub fn new(params: SensorParams, origin: [f64; 3], seed: u64) -> Sensors {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let accel_bias = [0, 1, 2].map(|_| params.accel_bias * normal(&mut rng));
        let gyro_bias = [0, 1, 2].map(|_| params.gyro_bias * normal(&mut rng));
        Sensors {
            params,
            rng,
            accel_bias,
            gyro_bias,
            origin,
            drift: [0.0; 3],
            sum_accel: [0.0; 3],
            peak: 0.0,
            samples: 0,
        }
    }

    /// Records one IMU sample of the body's specific force (gravity excluded).
    pub fn imu_sample(&mut self, accel: Vec2) {
        let n = self.params.accel_noise;
        let range = self.params.accel_range;
        let a = [
            accel.x + self.accel_bias[0] + n * normal(&mut self.rng),
            accel.y + self.accel_bias[1] + n * normal(&mut self.rng),
            GRAVITY + self.accel_bias[2] + n * normal(&mut self.rng),
        ]
        .map(|v| v.clamp(-range, range));
        for (s, v) in self.sum_accel.iter_mut().zip(a) {
            *s += v;
        }
        self.peak = self.peak.max(a[0].hypot(a[1]));
        self.samples += 1;
    }

    /// Closes the control step of length `dt`: the reading for the car's state now.
    pub fn read(&mut self, car: &CarState, dt: f64) -> Reading {
        let p = self.params.clone();
        let samples = self.samples.max(1) as f64;
        let accel = self.sum_accel.map(|s| s / samples);
        let peak = self.peak;
        self.sum_accel = [0.0; 3];
        self.peak = 0.0;
        self.samples = 0;

        let rng = &mut self.rng;
        let v = car.body_velocity();
        let gyro = [
            self.gyro_bias[0] + p.gyro_noise * normal(rng),
            self.gyro_bias[1] + p.gyro_noise * normal(rng),
            car.yaw_rate + self.gyro_bias[2] + p.gyro_noise * normal(rng),
        ];
        let velocity = [
            v.x + p.velocity_noise * normal(rng),
            v.y + p.velocity_noise * normal(rng),
            p.velocity_noise * normal(rng),
        ];

        // Ornstein-Uhlenbeck drift: wanders, but stays bounded like a tracker that
        // re-localises (VIO with loop closure, or GPS).
        let decay = (-dt / p.drift_time).exp();
        let spread = (1.0 - decay * decay).sqrt();
        let stds = [p.position_drift, p.position_drift, p.yaw_drift];
        for (d, s) in self.drift.iter_mut().zip(stds) {
            *d = *d * decay + s * spread * normal(rng);
        }

        let [ox, oy, oyaw] = self.origin;
        let (s, c) = oyaw.sin_cos();
        let (dx, dy) = (car.position.x - ox, car.position.y - oy);
        let local = [c * dx + s * dy, -s * dx + c * dy];
        let (ds, dc) = self.drift[2].sin_cos();
        let pose = [
            dc * local[0] - ds * local[1] + self.drift[0] + p.position_noise * normal(rng),
            ds * local[0] + dc * local[1] + self.drift[1] + p.position_noise * normal(rng),
            wrap_angle(car.yaw - oyaw + self.drift[2] + p.yaw_noise * normal(rng)),
        ];
        Reading {
            accel,
            accel_peak_horizontal: peak,
            gyro,
            velocity,
            pose,
            wheel_speed: car.wheel_speed + p.wheel_speed_noise * normal(rng),
        }
    }
}
