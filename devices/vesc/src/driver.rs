//! The VESC driver: one thread owns the serial port. Each poll it sends the newest setpoint
//! (speed as electrical RPM, steering as servo position, or the brakes) and asks for the
//! values (wheel speed) and, where the VESC is the IMU, the IMU data.
//!
//! Failsafe: a setpoint older than `timeout` becomes the brakes, and so does every setpoint
//! given before a reconnect. A link error or a VESC that stops answering is one fault: one
//! log line, the link closed, and reconnects with backoff until it answers again.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fastrlap_serial::{HasLink, LinkHealth, SerialError, SerialPort, Worker, lock};

use crate::packet::{DecodeStats, Decoder, frame};
use crate::protocol::{FwVersion, IMU_MASK, Reply, Request, VALUES_MASK, Values};
use fastrlap_imu::{G, ImuWindow, SharedImu};

/// No values for this long on an open link: the VESC is taken as gone.
const SILENT_AFTER: Duration = Duration::from_millis(500);
/// How long a new link has to answer COMM_FW_VERSION.
const HELLO_WITHIN: Duration = Duration::from_secs(1);
/// How often growing decode errors are logged.
const NOISE_REPORT_EVERY: Duration = Duration::from_secs(5);

/// How the driver talks to one VESC and maps commands onto it.
#[derive(Debug, Clone, PartialEq)]
pub struct VescSettings {
    pub port: PathBuf,
    pub baud: u32,
    /// Electrical RPM per m/s of wheel speed.
    pub erpm_per_mps: f64,
    /// Servo position straight ahead (0..1).
    pub servo_center: f64,
    /// Servo position per radian of steering (negative when the servo turns the other way).
    pub servo_per_rad: f64,
    /// Brake current, A.
    pub brake_current_a: f64,
    /// A setpoint older than this is replaced by the brakes.
    pub timeout: Duration,
    /// Polls per second (setpoint, values, IMU).
    pub poll_hz: f64,
    /// Also poll COMM_GET_IMU_DATA (the VESC's own IMU is the car's).
    pub imu: bool,
}

impl VescSettings {
    /// Electrical RPM for a wheel speed, m/s.
    pub fn erpm(&self, speed: f64) -> i32 {
        (speed * self.erpm_per_mps)
            .round()
            .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
    }

    /// Servo position for a steering angle, rad, clamped to 0..1.
    pub fn servo(&self, steering: f64) -> f64 {
        (self.servo_center + self.servo_per_rad * steering).clamp(0.0, 1.0)
    }

    /// Wheel speed, m/s, for an electrical RPM.
    pub fn speed(&self, erpm: f64) -> f64 {
        erpm / self.erpm_per_mps
    }

    /// The packets for one poll.
    fn poll_packets(&self, setpoint: Setpoint) -> Vec<u8> {
        let mut out = Vec::with_capacity(48);
        match setpoint {
            Setpoint::Drive { speed, steering } => {
                out.extend(frame(&Request::SetRpm(self.erpm(speed)).payload()));
                out.extend(frame(&Request::SetServoPos(self.servo(steering)).payload()));
            }
            Setpoint::Brake => {
                out.extend(frame(
                    &Request::SetCurrentBrake(self.brake_current_a).payload(),
                ));
                out.extend(frame(&Request::SetServoPos(self.servo(0.0)).payload()));
            }
        }
        out.extend(frame(&Request::GetValues(VALUES_MASK).payload()));
        if self.imu {
            out.extend(frame(&Request::GetImu(IMU_MASK).payload()));
        }
        out
    }
}

/// What the car is told.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// Hold this wheel speed (m/s) and steering angle (rad).
    Drive { speed: f64, steering: f64 },
    /// Brake current, wheels straight.
    Brake,
}

/// What the driver knows of the VESC now.
#[derive(Debug, Clone, Default)]
pub struct Status {
    pub link: LinkHealth,
    /// As reported on the last connect.
    pub fw: Option<FwVersion>,
    /// The newest values and when they arrived.
    pub values: Option<(Values, Instant)>,
    pub values_received: u64,
    pub imu_received: u64,
    /// Decoding over all connections.
    pub decode: DecodeStats,
    /// What the last poll sent.
    pub sent: Option<Setpoint>,
}

struct Shared {
    /// The setpoint, when it was set, and until when it holds.
    setpoint: Mutex<(Setpoint, Instant, Instant)>,
    status: Mutex<Status>,
    imu: SharedImu,
}

/// Why settings were refused.
#[derive(Debug, thiserror::Error)]
#[error("VESC settings: {0}")]
pub struct SettingsError(String);

/// A running VESC driver; dropping it brakes the car and closes the link.
pub struct Vesc {
    shared: Arc<Shared>,
    settings: VescSettings,
    /// Dropped last: the driver brakes the car on its way out.
    _worker: Worker,
}

impl Vesc {
    /// Starts the driver thread; it connects (and reconnects) on its own.
    pub fn start(settings: VescSettings) -> Result<Vesc, SettingsError> {
        if !(settings.poll_hz.is_finite() && settings.poll_hz > 0.0 && settings.poll_hz <= 1000.0) {
            return Err(SettingsError(format!(
                "poll_hz must be in (0, 1000], got {}",
                settings.poll_hz
            )));
        }
        if !(settings.erpm_per_mps.is_finite() && settings.erpm_per_mps != 0.0) {
            return Err(SettingsError(format!(
                "erpm_per_mps must be non-zero, got {}",
                settings.erpm_per_mps
            )));
        }
        if !fastrlap_serial::supported_baud(settings.baud) {
            return Err(SettingsError(format!(
                "baud {} is not a rate Linux supports",
                settings.baud
            )));
        }
        let shared = Arc::new(Shared {
            setpoint: Mutex::new((Setpoint::Brake, Instant::now(), Instant::now())),
            status: Mutex::new(Status::default()),
            imu: SharedImu::default(),
        });
        let worker = {
            let shared = shared.clone();
            let settings = settings.clone();
            Worker::spawn("vesc", move |stop| run(&settings, &shared, stop))
                .map_err(|e| SettingsError(format!("cannot start the driver thread: {e}")))?
        };
        Ok(Vesc {
            shared,
            settings,
            _worker: worker,
        })
    }

    pub fn settings(&self) -> &VescSettings {
        &self.settings
    }

    /// Sets what the next polls send (until `timeout` passes without a new one).
    pub fn set(&self, setpoint: Setpoint) {
        self.set_for(setpoint, self.settings.timeout);
    }

    /// Sets what the next polls send for at most `fresh_for` (and never longer than
    /// `timeout`): then the driver brakes by itself, at its poll rate.
    pub fn set_for(&self, setpoint: Setpoint, fresh_for: Duration) {
        let valid_until = Instant::now() + fresh_for.min(self.settings.timeout);
        *lock(&self.shared.setpoint) = (setpoint, Instant::now(), valid_until);
    }

    pub fn status(&self) -> Status {
        lock(&self.shared.status).clone()
    }

    /// The wheel speed from values younger than `max_age`, m/s.
    pub fn wheel_speed(&self, max_age: Duration) -> Option<f64> {
        let status = lock(&self.shared.status);
        let (values, at) = status.values?;
        (status.link.connected && at.elapsed() <= max_age).then(|| self.settings.speed(values.erpm))
    }

    /// The IMU samples since the last call.
    pub fn take_imu(&self) -> ImuWindow {
        self.shared.imu.take()
    }

    /// Waits up to `timeout` for the VESC to answer; whether it did.
    pub fn wait_connected(&self, timeout: Duration) -> bool {
        let until = Instant::now() + timeout;
        loop {
            if self.status().link.connected {
                return true;
            }
            if Instant::now() >= until {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// Why a link went down.
#[derive(Debug, thiserror::Error)]
enum Fault {
    #[error(transparent)]
    Serial(#[from] SerialError),
    #[error("no answer to COMM_FW_VERSION within {0:?} (is it a VESC, at this baud?)")]
    NoHello(Duration),
    #[error("the VESC stopped answering (no values for {0:?})")]
    Silent(Duration),
}

fn run(settings: &VescSettings, shared: &Shared, stop: &AtomicBool) {
    fastrlap_serial::keep_connected(
        "VESC (the car is braked when reachable)",
        &settings.port,
        stop,
        &shared.status,
        || session(settings, shared, stop),
    );
}

impl HasLink for Status {
    fn link(&mut self) -> &mut LinkHealth {
        &mut self.link
    }
}

/// One connection: hello, then polls until stopped (Ok) or a fault.
fn session(settings: &VescSettings, shared: &Shared, stop: &AtomicBool) -> Result<(), Fault> {
    let mut port = SerialPort::open(&settings.port, settings.baud)?;
    let mut decoder = Decoder::new();
    let mut buf = [0u8; 1024];
    let write_within = Duration::from_millis(100);

    let hello = frame(&Request::FwVersion.payload());
    let asked = Instant::now();
    let mut last_ask = Instant::now() - HELLO_WITHIN;
    let fw = loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        if asked.elapsed() > HELLO_WITHIN {
            return Err(Fault::NoHello(HELLO_WITHIN));
        }
        if last_ask.elapsed() >= Duration::from_millis(200) {
            port.write_all(&hello, write_within)?;
            last_ask = Instant::now();
        }
        let n = port.read(&mut buf, Duration::from_millis(20))?;
        decoder.push(&buf[..n]);
        if let Some(fw) = take_replies(&mut decoder, shared).1 {
            break fw;
        }
    };
    let connected_at = Instant::now();
    tracing::info!(
        port = %settings.port.display(),
        firmware = %fw,
        hardware = %fw.hw_name,
        "VESC connected"
    );
    {
        let mut status = lock(&shared.status);
        status.link.connected = true;
        status.fw = Some(fw);
        status.values = None;
    }

    let period = Duration::from_secs_f64(1.0 / settings.poll_hz);
    let mut next = Instant::now();
    let mut last_values = Instant::now();
    let mut noise = (Instant::now(), decoder.stats().rejected());
    loop {
        if stop.load(Ordering::Relaxed) {
            // Leave the car braked.
            let _ = port.write_all(&settings.poll_packets(Setpoint::Brake), write_within);
            return Ok(());
        }
        let (setpoint, at, valid_until) = *lock(&shared.setpoint);
        let setpoint = if at < connected_at || Instant::now() > valid_until {
            Setpoint::Brake
        } else {
            setpoint
        };
        port.write_all(&settings.poll_packets(setpoint), write_within)?;
        lock(&shared.status).sent = Some(setpoint);
        next += period;
        let now = Instant::now();
        if next < now {
            // Fell behind (a stalled machine): poll again now rather than in a burst.
            next = now;
        }
        loop {
            let left = next.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            let n = port.read(&mut buf, left)?;
            decoder.push(&buf[..n]);
            if take_replies(&mut decoder, shared).0 {
                last_values = Instant::now();
            }
        }
        lock(&shared.status).decode = decoder.stats();
        if last_values.elapsed() > SILENT_AFTER {
            return Err(Fault::Silent(SILENT_AFTER));
        }
        let rejected = decoder.stats().rejected();
        if rejected > noise.1 && noise.0.elapsed() >= NOISE_REPORT_EVERY {
            tracing::warn!(
                port = %settings.port.display(),
                stats = ?decoder.stats(),
                "VESC link is noisy: {} bytes or packets rejected in {:.0?}",
                rejected - noise.1,
                noise.0.elapsed()
            );
            noise = (Instant::now(), rejected);
        }
    }
}

/// Applies every complete reply: (values arrived, firmware version if one came).
fn take_replies(decoder: &mut Decoder, shared: &Shared) -> (bool, Option<FwVersion>) {
    let mut got_values = false;
    let mut fw = None;
    while let Some(payload) = decoder.next_payload() {
        match Reply::parse(&payload) {
            Ok(Reply::Values(v)) => {
                let mut status = lock(&shared.status);
                if v.fault != 0 && status.values.is_none_or(|(old, _)| old.fault != v.fault) {
                    tracing::warn!(fault_code = v.fault, "the VESC reports a fault");
                }
                status.values = Some((v, Instant::now()));
                status.values_received += 1;
                got_values = true;
            }
            Ok(Reply::Imu(d)) => {
                shared
                    .imu
                    .add(d.accel_g.map(|g| g * G), d.gyro_dps.map(f64::to_radians));
                lock(&shared.status).imu_received += 1;
            }
            Ok(Reply::FwVersion(v)) => fw = Some(v),
            Ok(Reply::Other(id)) => tracing::debug!(id, "VESC reply not used"),
            Err(e) => tracing::debug!("VESC reply refused: {e}"),
        }
    }
    (got_values, fw)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> VescSettings {
        VescSettings {
            port: PathBuf::from("/dev/ttyACM0"),
            baud: 115200,
            erpm_per_mps: 4200.0,
            servo_center: 0.42,
            servo_per_rad: -0.8,
            brake_current_a: 20.0,
            timeout: Duration::from_millis(250),
            poll_hz: 100.0,
            imu: true,
        }
    }

    #[test]
    fn commands_map_as_the_authors_car_did() {
        let s = settings();
        assert_eq!(s.erpm(1.0), 4200);
        assert_eq!(s.erpm(-0.5), -2100);
        assert!((s.servo(0.1) - 0.34).abs() < 1e-12);
        assert_eq!(s.servo(-5.0), 1.0);
        assert_eq!(s.servo(5.0), 0.0);
        assert!((s.speed(8400.0) - 2.0).abs() < 1e-12);
    }
}
