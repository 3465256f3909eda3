//! The GPS driver: one thread reads the receiver and keeps the newest fix, and the fixes
//! since they were last taken (for the pose filter). A link error or a receiver silent for
//! `SILENT_AFTER` is a fault: logged once, then reconnected with backoff.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fastrlap_serial::{HasLink, LinkHealth, SerialError, SerialPort, Worker, lock};

use crate::nmea::{self, Lines, Sentence};
use crate::{Fix, ubx};

/// No sentence for this long on an open link: the receiver is taken as gone.
const SILENT_AFTER: Duration = Duration::from_secs(2);
/// A velocity from RMC or VTG goes with a GGA position this recent.
const VELOCITY_WITHIN: Duration = Duration::from_millis(300);
/// Fixes kept for the pose filter between takes.
const PENDING_MAX: usize = 64;

/// What the receiver speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    Nmea,
    Ubx,
}

#[derive(Debug, Clone, PartialEq)]
pub struct GpsSettings {
    pub port: PathBuf,
    pub baud: u32,
    pub protocol: Protocol,
}

/// What the driver knows of the receiver now.
#[derive(Debug, Clone, Default)]
pub struct GpsStatus {
    pub link: LinkHealth,
    /// The newest solution and when it arrived.
    pub fix: Option<(Fix, Instant)>,
    pub fixes: u64,
    /// Sentences or frames refused (bad checksum, malformed, garbage).
    pub rejected: u64,
}

struct Shared {
    status: Mutex<GpsStatus>,
    pending: Mutex<Vec<Fix>>,
}

/// A running GPS driver.
pub struct Gps {
    shared: Arc<Shared>,
    _worker: Worker,
}

impl Gps {
    pub fn start(settings: GpsSettings) -> std::io::Result<Gps> {
        let shared = Arc::new(Shared {
            status: Mutex::new(GpsStatus::default()),
            pending: Mutex::new(Vec::new()),
        });
        let worker = {
            let shared = shared.clone();
            Worker::spawn("gps", move |stop| run(&settings, &shared, stop))?
        };
        Ok(Gps {
            shared,
            _worker: worker,
        })
    }

    pub fn status(&self) -> GpsStatus {
        lock(&self.shared.status).clone()
    }

    /// The fixes since the last call, oldest first.
    pub fn take_fixes(&self) -> Vec<Fix> {
        std::mem::take(&mut *lock(&self.shared.pending))
    }

    /// Waits up to `timeout` for a first solution (valid or not); whether one came.
    pub fn wait_for_fix(&self, timeout: Duration) -> bool {
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if self.status().fix.is_some() {
                return true;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        false
    }
}

#[derive(Debug, thiserror::Error)]
enum Fault {
    #[error(transparent)]
    Serial(#[from] SerialError),
    #[error("the receiver is silent (nothing readable for {0:?})")]
    Silent(Duration),
}

fn run(settings: &GpsSettings, shared: &Shared, stop: &AtomicBool) {
    fastrlap_serial::keep_connected("GPS", &settings.port, stop, &shared.status, || {
        session(settings, shared, stop)
    });
}

impl HasLink for GpsStatus {
    fn link(&mut self) -> &mut LinkHealth {
        &mut self.link
    }
}

/// Turns NMEA sentences into fixes: GGA gives the position, a recent RMC or VTG the velocity.
#[derive(Debug, Default)]
struct NmeaFixes {
    velocity: Option<([f64; 2], Instant)>,
}

impl NmeaFixes {
    fn sentence(&mut self, s: Sentence) -> Option<Fix> {
        let velocity = |speed: f64, course: Option<f64>| {
            let c = course.unwrap_or(0.0).to_radians();
            [speed * c.cos(), speed * c.sin()]
        };
        match s {
            Sentence::Gga {
                lat,
                lon,
                quality,
                satellites,
                alt,
            } => Some(Fix {
                lat,
                lon,
                alt,
                valid: quality > 0,
                satellites,
                h_acc: None,
                vel_ne: self
                    .velocity
                    .filter(|(_, at)| at.elapsed() <= VELOCITY_WITHIN)
                    .map(|(v, _)| v),
            }),
            Sentence::Rmc {
                valid: true,
                speed,
                course,
                ..
            }
            | Sentence::Vtg { speed, course } => {
                self.velocity = Some((velocity(speed, course), Instant::now()));
                None
            }
            _ => None,
        }
    }
}

fn session(settings: &GpsSettings, shared: &Shared, stop: &AtomicBool) -> Result<(), Fault> {
    let mut port = SerialPort::open(&settings.port, settings.baud)?;
    let mut lines = Lines::default();
    let mut frames = ubx::Decoder::default();
    let mut nmea_fixes = NmeaFixes::default();
    let mut buf = [0u8; 1024];
    let mut last_good = Instant::now();
    let mut announced = false;
    while !stop.load(Ordering::Relaxed) {
        let n = port.read(&mut buf, Duration::from_millis(50))?;
        let mut got = Vec::new();
        let mut rejected = 0u64;
        let mut readable = false;
        match settings.protocol {
            Protocol::Nmea => {
                let before = lines.dropped;
                lines.push(&buf[..n], |line| match nmea::parse(line) {
                    Ok(s) => {
                        readable = true;
                        got.extend(nmea_fixes.sentence(s));
                    }
                    Err(e) => {
                        tracing::debug!("GPS sentence refused ({e}): {line:?}");
                        rejected += 1;
                    }
                });
                rejected += lines.dropped - before;
            }
            Protocol::Ubx => {
                let before = frames.rejected;
                frames.push(&buf[..n]);
                while let Some((class, id, payload)) = frames.next_message() {
                    readable = true;
                    if (class, id) == (ubx::NAV, ubx::NAV_PVT) {
                        match ubx::nav_pvt(&payload) {
                            Ok(fix) => got.push(fix),
                            Err(e) => {
                                tracing::debug!("GPS frame refused: {e}");
                                rejected += 1;
                            }
                        }
                    }
                }
                rejected += frames.rejected - before;
            }
        }
        if readable {
            last_good = Instant::now();
            if !announced {
                tracing::info!(port = %settings.port.display(), protocol = ?settings.protocol, "GPS connected");
                announced = true;
            }
        }
        {
            let mut status = lock(&shared.status);
            status.link.connected = announced;
            status.rejected += rejected;
            for fix in &got {
                status.fix = Some((*fix, Instant::now()));
                status.fixes += 1;
            }
        }
        if !got.is_empty() {
            let mut pending = lock(&shared.pending);
            pending.extend(got);
            let over = pending.len().saturating_sub(PENDING_MAX);
            pending.drain(..over);
        }
        if last_good.elapsed() > SILENT_AFTER {
            return Err(Fault::Silent(SILENT_AFTER));
        }
    }
    Ok(())
}
