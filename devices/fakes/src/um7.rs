//! A fake UM7: broadcasts the "all processed" batch (gyro, acceleration, magnetometer, with
//! their times) at 100 Hz, standing level and turning at a set yaw rate.

use std::path::Path;

use fastrlap_imu::um7::{GYRO_PROC_X, encode, floats};

use crate::Broadcaster;

/// A fake UM7 on a pseudo-terminal behind `path`.
pub struct FakeUm7(Broadcaster);

impl FakeUm7 {
    /// Starts it turning at `yaw_rate` rad/s, 1 g up.
    pub fn start(path: &Path, yaw_rate: f64) -> std::io::Result<FakeUm7> {
        let dps = yaw_rate.to_degrees() as f32;
        Broadcaster::start("fake-um7", path, 100.0, move |_, t| {
            let t = t as f32;
            let batch = floats(&[0.0, 0.0, dps, t, 0.0, 0.0, 1.0, t, 0.2, 0.0, 0.4, t]);
            encode(GYRO_PROC_X, &batch)
        })
        .map(FakeUm7)
    }

    pub fn path(&self) -> &Path {
        self.0.path()
    }
}
