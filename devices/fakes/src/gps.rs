//! A fake GPS receiver: 10 solutions a second in NMEA (GGA and RMC) or UBX (NAV-PVT), for a
//! receiver driving east from an anchor at a set speed.

use std::path::Path;

use fastrlap_gps::{Anchor, Fix, Protocol, nmea, ubx};

use crate::Broadcaster;

/// A fake GPS on a pseudo-terminal behind `path`.
pub struct FakeGps(Broadcaster);

impl FakeGps {
    /// Starts it at (`lat`, `lon`), moving east at `speed` m/s, with 14 satellites.
    pub fn start(
        path: &Path,
        protocol: Protocol,
        lat: f64,
        lon: f64,
        speed: f64,
    ) -> std::io::Result<FakeGps> {
        let anchor = Anchor::new(lat, lon);
        Broadcaster::start("fake-gps", path, 10.0, move |n, t| {
            let (la, lo) = anchor.to_geodetic(speed * t, 0.0);
            match protocol {
                Protocol::Nmea => {
                    let mut s = nmea::rmc(la, lo, speed, 90.0, t);
                    s.push_str(&nmea::gga(la, lo, 12.0, 14, t));
                    s.into_bytes()
                }
                Protocol::Ubx => {
                    let fix = Fix {
                        lat: la,
                        lon: lo,
                        alt: 12.0,
                        valid: true,
                        satellites: 14,
                        h_acc: Some(0.02),
                        vel_ne: Some([0.0, speed]),
                    };
                    ubx::frame(ubx::NAV, ubx::NAV_PVT, &ubx::nav_pvt_payload(&fix, n * 100))
                }
            }
        })
        .map(FakeGps)
    }

    pub fn path(&self) -> &Path {
        self.0.path()
    }
}
