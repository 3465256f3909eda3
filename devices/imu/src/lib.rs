//! fastrlap-imu: what an IMU delivers at 100 Hz or more, summed into what the state message
//! carries per control step, exactly as the simulator fills it: the mean acceleration
//! (gravity included) and angular rate, and the largest horizontal acceleration of any one
//! sample (collisions show there). The UM7's binary protocol and driver are in [`um7`].

use std::sync::Mutex;

pub mod um7;

/// Standard gravity, m/s^2 per g.
pub const G: f64 = 9.80665;

/// The IMU samples of one control period.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ImuWindow {
    pub samples: u32,
    /// Mean acceleration, body frame, gravity included, m/s^2.
    pub accel: [f64; 3],
    /// Mean angular rate, body frame, rad/s.
    pub gyro: [f64; 3],
    /// Largest horizontal acceleration of any sample, m/s^2.
    pub peak_horizontal: f64,
}

/// Samples summed since the last take.
#[derive(Debug, Default)]
pub struct ImuSum {
    n: u32,
    accel: [f64; 3],
    gyro: [f64; 3],
    peak: f64,
}

impl ImuSum {
    /// Adds one sample: acceleration in m/s^2, angular rate in rad/s.
    pub fn add(&mut self, accel: [f64; 3], gyro: [f64; 3]) {
        for i in 0..3 {
            self.accel[i] += accel[i];
            self.gyro[i] += gyro[i];
        }
        self.peak = self.peak.max(accel[0].hypot(accel[1]));
        self.n += 1;
    }

    /// The window so far; starts a new one.
    pub fn take(&mut self) -> ImuWindow {
        let s = std::mem::take(self);
        let n = f64::from(s.n.max(1));
        ImuWindow {
            samples: s.n,
            accel: s.accel.map(|a| a / n),
            gyro: s.gyro.map(|w| w / n),
            peak_horizontal: s.peak,
        }
    }
}

/// An [`ImuSum`] shared between a driver thread and the service.
#[derive(Debug, Default)]
pub struct SharedImu(Mutex<ImuSum>);

impl SharedImu {
    pub fn add(&self, accel: [f64; 3], gyro: [f64; 3]) {
        fastrlap_serial::lock(&self.0).add(accel, gyro);
    }

    pub fn take(&self) -> ImuWindow {
        fastrlap_serial::lock(&self.0).take()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_window_is_the_mean_and_the_peak() {
        let mut sum = ImuSum::default();
        sum.add([G, 0.0, G], [0.0, 0.0, std::f64::consts::PI]);
        sum.add([0.0, 0.0, G], [0.0, 0.0, 0.0]);
        let w = sum.take();
        assert_eq!(w.samples, 2);
        assert!((w.accel[0] - G / 2.0).abs() < 1e-12);
        assert!((w.accel[2] - G).abs() < 1e-12);
        assert!((w.gyro[2] - std::f64::consts::PI / 2.0).abs() < 1e-12);
        assert!((w.peak_horizontal - G).abs() < 1e-12);
        assert_eq!(sum.take().samples, 0);
    }
}
