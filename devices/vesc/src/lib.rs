//! fastrlap-vesc: the VESC motor controller over its serial protocol, as the car uses it:
//! speed by electrical RPM, steering by the servo output, brakes, wheel speed and IMU back.
//!
//! The `vesc` crate has no SET_SERVO_POS, so the few commands needed are written here.

pub mod driver;
pub mod packet;
pub mod protocol;

pub use driver::{Setpoint, Status, Vesc, VescSettings};
pub use fastrlap_imu::ImuWindow;
pub use protocol::{FwVersion, ImuData, Values};
