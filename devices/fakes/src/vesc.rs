//! A fake VESC: answers COMM_FW_VERSION, GET_VALUES_SELECTIVE and GET_IMU_DATA, takes
//! SET_RPM, SET_SERVO_POS, SET_CURRENT_BRAKE and ALIVE, and spins a motor model (a first-
//! order lag to the commanded electrical RPM; the firmware's 1 s timeout lets it coast).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fastrlap_serial::{Pty, Worker, lock};
use fastrlap_vesc::packet::{Decoder, frame};
use fastrlap_vesc::protocol::{FwVersion, ImuData, Request, Values, firmware};

/// The firmware's own command timeout: with no command for this long the motor coasts.
const FIRMWARE_TIMEOUT: Duration = Duration::from_secs(1);
const MOTOR_TAU_S: f64 = 0.1;
const BRAKE_TAU_S: f64 = 0.05;
const COAST_TAU_S: f64 = 1.0;

/// Trouble a fake can be told to make.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Trouble {
    /// Answer nothing but random bytes for this long.
    Garbage(Duration),
    /// Close the device and remove its path for this long, then come back.
    Vanish(Duration),
}

/// What the fake received, for tests and for its log.
#[derive(Debug, Clone, Default)]
pub struct FakeVescLog {
    pub set_rpm: u64,
    pub set_servo: u64,
    pub set_brake: u64,
    pub alive: u64,
    pub get_values: u64,
    pub get_imu: u64,
    pub fw_version: u64,
    /// Payloads it could not read as a request.
    pub refused: u64,
    pub last_rpm: Option<i32>,
    pub last_servo: Option<f64>,
    pub last_brake_a: Option<f64>,
    /// Whether the newest motor command was the brake.
    pub braking: bool,
    /// When the brake came after driving.
    pub braking_since: Option<Instant>,
    /// The motor's electrical RPM now.
    pub erpm: f64,
    /// Times the device appeared at its path.
    pub connections: u64,
}

#[derive(Debug, Clone, Copy)]
enum Motor {
    Rpm(i32),
    Brake,
}

struct Shared {
    log: Mutex<FakeVescLog>,
    trouble: Mutex<Option<(Trouble, Instant)>>,
}

/// A fake VESC on a pseudo-terminal behind `path`.
pub struct FakeVesc {
    shared: Arc<Shared>,
    path: PathBuf,
    worker: Option<Worker>,
}

impl FakeVesc {
    /// Starts the fake; `path` becomes a symlink to its pseudo-terminal.
    pub fn start(path: &Path, fw: FwVersion, erpm_per_mps: f64) -> std::io::Result<FakeVesc> {
        let shared = Arc::new(Shared {
            log: Mutex::new(FakeVescLog::default()),
            trouble: Mutex::new(None),
        });
        let pty = Pty::open()?;
        link(pty.path(), path)?;
        lock(&shared.log).connections = 1;
        let worker = {
            let shared = shared.clone();
            let path = path.to_path_buf();
            Worker::spawn("fake-vesc", move |stop| {
                serve(pty, &path, &fw, erpm_per_mps, &shared, stop)
            })?
        };
        Ok(FakeVesc {
            shared,
            path: path.to_path_buf(),
            worker: Some(worker),
        })
    }

    /// The path a driver opens.
    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn log(&self) -> FakeVescLog {
        lock(&self.shared.log).clone()
    }

    /// Starts `trouble` now.
    pub fn make(&self, trouble: Trouble) {
        *lock(&self.shared.trouble) = Some((trouble, Instant::now()));
    }

    /// Waits up to `timeout` for `what` to hold of the log; whether it did.
    pub fn wait_for(&self, timeout: Duration, what: impl Fn(&FakeVescLog) -> bool) -> bool {
        let until = Instant::now() + timeout;
        loop {
            if what(&self.log()) {
                return true;
            }
            if Instant::now() >= until {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for FakeVesc {
    fn drop(&mut self) {
        // The device first, then its path.
        drop(self.worker.take());
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Points `path` at `target`, replacing what was there in one step.
pub(crate) fn link(target: &Path, path: &Path) -> std::io::Result<()> {
    let tmp = path.with_extension("new-link");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp)?;
    std::fs::rename(&tmp, path)
}

fn current_trouble(shared: &Shared) -> Option<Trouble> {
    let mut t = lock(&shared.trouble);
    match *t {
        Some((Trouble::Garbage(d) | Trouble::Vanish(d), since)) if since.elapsed() >= d => {
            *t = None;
            None
        }
        Some((trouble, _)) => Some(trouble),
        None => None,
    }
}

fn serve(
    mut pty: Pty,
    path: &Path,
    fw: &FwVersion,
    erpm_per_mps: f64,
    shared: &Shared,
    stop: &AtomicBool,
) {
    let mut decoder = Decoder::new();
    let mut buf = [0u8; 1024];
    let mut motor = Motor::Brake;
    let mut last_command = Instant::now() - FIRMWARE_TIMEOUT;
    let mut erpm = 0.0f64;
    let mut tachometer = 0i32;
    let mut last_step = Instant::now();
    let mut noise: u32 = 0x9E37_79B9;
    while !stop.load(Ordering::Relaxed) {
        match current_trouble(shared) {
            Some(Trouble::Vanish(_)) => {
                drop(pty);
                let _ = std::fs::remove_file(path);
                while current_trouble(shared).is_some() && !stop.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(10));
                }
                pty = match Pty::open().and_then(|p| link(p.path(), path).map(|()| p)) {
                    Ok(p) => p,
                    Err(e) => {
                        tracing::error!("fake VESC cannot come back: {e}");
                        return;
                    }
                };
                decoder.clear();
                lock(&shared.log).connections += 1;
                continue;
            }
            Some(Trouble::Garbage(_)) => {
                let junk: Vec<u8> = (0..64)
                    .map(|_| {
                        noise ^= noise << 13;
                        noise ^= noise >> 17;
                        noise ^= noise << 5;
                        noise as u8
                    })
                    .collect();
                let _ = pty.write_all(&junk);
                let _ = pty.read(&mut buf, Duration::from_millis(5));
                decoder.clear();
                continue;
            }
            None => {}
        }
        let n = match pty.read(&mut buf, Duration::from_millis(5)) {
            Ok(n) => n,
            Err(e) => {
                tracing::error!("fake VESC: {e}");
                return;
            }
        };
        decoder.push(&buf[..n]);

        // The motor: a lag to the command; coasting after the firmware's timeout.
        let dt = last_step.elapsed().as_secs_f64();
        last_step = Instant::now();
        let before = erpm;
        let (target, tau) = if last_command.elapsed() > FIRMWARE_TIMEOUT {
            (0.0, COAST_TAU_S)
        } else {
            match motor {
                Motor::Rpm(r) => (f64::from(r), MOTOR_TAU_S),
                Motor::Brake => (0.0, BRAKE_TAU_S),
            }
        };
        erpm += (target - erpm) * (1.0 - (-dt / tau).exp());
        tachometer = tachometer.wrapping_add((erpm * dt / 60.0 * 6.0) as i32);
        let accel = if dt > 0.0 {
            (erpm - before) / erpm_per_mps / dt
        } else {
            0.0
        };

        let mut out = Vec::new();
        while let Some(payload) = decoder.next_payload() {
            let request = match Request::parse(&payload) {
                Ok(r) => r,
                Err(e) => {
                    tracing::warn!("fake VESC: refused a request: {e}");
                    lock(&shared.log).refused += 1;
                    continue;
                }
            };
            let mut log = lock(&shared.log);
            match request {
                Request::FwVersion => {
                    log.fw_version += 1;
                    out.extend(frame(&firmware::fw_version(fw)));
                }
                Request::GetValues(mask) => {
                    log.get_values += 1;
                    let values = Values {
                        erpm,
                        v_in: 12.1,
                        tachometer,
                        fault: 0,
                    };
                    match firmware::values(&values, mask) {
                        Ok(p) => out.extend(frame(&p)),
                        Err(e) => {
                            tracing::warn!("fake VESC: {e}");
                            log.refused += 1;
                        }
                    }
                }
                Request::GetImu(mask) => {
                    log.get_imu += 1;
                    let d = ImuData {
                        rpy: [0.0; 3],
                        accel_g: [accel / 9.80665, 0.0, 1.0],
                        gyro_dps: [0.0; 3],
                    };
                    out.extend(frame(&firmware::imu(&d, mask)));
                }
                Request::SetRpm(r) => {
                    log.set_rpm += 1;
                    log.last_rpm = Some(r);
                    log.braking = false;
                    log.braking_since = None;
                    motor = Motor::Rpm(r);
                    last_command = Instant::now();
                }
                Request::SetCurrentBrake(a) => {
                    log.set_brake += 1;
                    log.last_brake_a = Some(a);
                    if !log.braking {
                        log.braking_since = Some(Instant::now());
                    }
                    log.braking = true;
                    motor = Motor::Brake;
                    last_command = Instant::now();
                }
                Request::SetServoPos(p) => {
                    log.set_servo += 1;
                    log.last_servo = Some(p);
                }
                Request::Alive => {
                    log.alive += 1;
                    last_command = Instant::now();
                }
            }
            log.erpm = erpm;
        }
        if !out.is_empty()
            && let Err(e) = pty.write_all(&out)
        {
            tracing::debug!("fake VESC: reply not delivered: {e}");
        }
    }
}
