//! A fake GPS receiver: 10 solutions a second in NMEA (GGA and RMC) or UBX (NAV-PVT), for a
//! receiver driving east from an anchor at a set speed.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use fastrlap_gps::{Anchor, Fix, Protocol, nmea, ubx};
use fastrlap_serial::{Pty, Worker};

use crate::vesc::link;

const RATE_HZ: f64 = 10.0;

/// A fake GPS on a pseudo-terminal behind `path`.
pub struct FakeGps {
    path: PathBuf,
    _worker: Worker,
}

impl FakeGps {
    /// Starts it at (`lat`, `lon`), moving east at `speed` m/s, with 14 satellites.
    pub fn start(
        path: &Path,
        protocol: Protocol,
        lat: f64,
        lon: f64,
        speed: f64,
    ) -> std::io::Result<FakeGps> {
        let mut pty = Pty::open()?;
        link(pty.path(), path)?;
        let worker = Worker::spawn("fake-gps", move |stop| {
            let anchor = Anchor::new(lat, lon);
            let start = Instant::now();
            let mut n = 0u32;
            let mut buf = [0u8; 256];
            while !stop.load(Ordering::Relaxed) {
                let t = f64::from(n) / RATE_HZ;
                let due = start + Duration::from_secs_f64(t);
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    // Whatever the driver sends (configuration) is read and ignored.
                    let _ = pty.read(&mut buf, wait);
                    continue;
                }
                let (la, lo) = anchor.to_geodetic(speed * t, 0.0);
                let bytes = match protocol {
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
                };
                if pty.write_all(&bytes).is_err() {
                    tracing::debug!("fake GPS: nobody reading");
                }
                n += 1;
            }
        })?;
        Ok(FakeGps {
            path: path.to_path_buf(),
            _worker: worker,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for FakeGps {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}
