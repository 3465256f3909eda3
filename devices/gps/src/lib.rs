//! fastrlap-gps: a GPS receiver (a u-blox ZED-F9P on the paper's car) over serial, in NMEA
//! or u-blox's binary UBX, as fixes in a local east-north-up frame anchored at the first
//! good fix.

pub mod driver;
pub mod enu;
pub mod nmea;
pub mod ubx;

pub use driver::{Gps, GpsSettings, GpsStatus, Protocol};
pub use enu::Anchor;

/// One position (and, where the receiver gives it, velocity) solution.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Fix {
    /// Degrees, WGS84.
    pub lat: f64,
    pub lon: f64,
    /// Height, m (above the ellipsoid or mean sea level, as the receiver reports).
    pub alt: f64,
    /// Whether the receiver calls it a valid 2D/3D fix.
    pub valid: bool,
    pub satellites: u8,
    /// Horizontal accuracy, m, where the receiver estimates it.
    pub h_acc: Option<f64>,
    /// Velocity north and east, m/s.
    pub vel_ne: Option<[f64; 2]>,
}

/// Why a sentence or frame was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseError {
    #[error("bad checksum")]
    Checksum,
    #[error("malformed: {0}")]
    Malformed(&'static str),
}
