//! The real car behind the vehicle interface: the VESC (motor, servo, wheel speed, IMU),
//! the camera, and the pose estimate, as `[cars.NAME]` describes them. The bring-up tools
//! (`fastrlap car probe`, `fastrlap car drive`) open the same drivers through this module.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::config::{CarConfig, GpsProtocol, ImuSource, PoseSource};
use fastrlap_core::messages::{SimTruth, Stamp, VehicleState};
use fastrlap_gps::{Anchor, Gps, GpsSettings, Protocol};
use fastrlap_imu::um7::{Um7, Um7Settings};
use fastrlap_pose::{EkfSettings, HeadingEkf, Odometry};
use fastrlap_vesc::{Setpoint, Vesc, VescSettings};

use crate::camera::{Camera, Watched};
use crate::vehicle::{Happened, Input, Vehicle};

/// Wheel speeds older than this are not trusted.
const WHEEL_SPEED_MAX_AGE: Duration = Duration::from_millis(250);
/// How often a failing camera is logged.
const CAMERA_REPORT_EVERY: Duration = Duration::from_secs(5);

/// The VESC driver settings of car `name`, from its `[cars.NAME.vesc]` and `[cars.NAME.imu]`.
pub fn vesc_settings(name: &str, car: &CarConfig) -> Result<VescSettings> {
    let Some(v) = &car.vesc else {
        bail!(
            "car {name:?} has no [cars.{name}.vesc] table: add one with at least port = \"/dev/ttyACM0\""
        );
    };
    let imu = car.imu.clone().unwrap_or_default();
    Ok(VescSettings {
        port: v.port.clone(),
        baud: v.baud,
        erpm_per_mps: v.erpm_per_mps,
        servo_center: v.servo_center,
        servo_per_rad: v.servo_per_rad,
        brake_current_a: v.brake_current,
        timeout: Duration::from_millis(v.timeout_ms),
        poll_hz: v.poll_hz,
        imu: imu.source == ImuSource::Vesc,
    })
}

/// The GPS driver settings of car `name`, from its `[cars.NAME.gps]`.
pub fn gps_settings(name: &str, car: &CarConfig) -> Result<GpsSettings> {
    let Some(g) = &car.gps else {
        bail!("car {name:?} has no [cars.{name}.gps] table");
    };
    Ok(GpsSettings {
        port: g.port.clone(),
        baud: g.baud,
        protocol: match g.protocol {
            GpsProtocol::Nmea => Protocol::Nmea,
            GpsProtocol::Ubx => Protocol::Ubx,
        },
    })
}

/// The UM7 driver settings of car `name`, if its IMU is a UM7.
pub fn um7_settings(name: &str, car: &CarConfig) -> Result<Option<Um7Settings>> {
    let imu = car.imu.clone().unwrap_or_default();
    if imu.source != ImuSource::Um7 {
        return Ok(None);
    }
    let port = imu
        .port
        .with_context(|| format!("[cars.{name}.imu] source = \"um7\" needs its port"))?;
    Ok(Some(Um7Settings {
        port,
        baud: imu.baud,
    }))
}

/// The pose estimate.
enum Pose {
    Odometry(Odometry),
    /// GPS positions in a local frame anchored at the first valid fix.
    GpsEkf {
        gps: Gps,
        ekf: Box<HeadingEkf>,
        anchor: Option<Anchor>,
    },
}

impl Pose {
    fn step(&mut self, speed: f64, yaw_rate: f64, dt: f64) {
        match self {
            Pose::Odometry(o) => o.step(speed, yaw_rate, dt),
            Pose::GpsEkf { gps, ekf, anchor } => {
                ekf.predict(speed, yaw_rate, dt);
                for fix in gps.take_fixes().into_iter().filter(|f| f.valid) {
                    let a = *anchor.get_or_insert_with(|| {
                        tracing::info!(
                            lat = fix.lat,
                            lon = fix.lon,
                            "GPS: local frame anchored here"
                        );
                        Anchor::new(fix.lat, fix.lon)
                    });
                    let [east, north] = a.to_local(fix.lat, fix.lon);
                    ekf.gps_position(east, north, fix.h_acc);
                    if let Some([vn, ve]) = fix.vel_ne {
                        ekf.gps_velocity(vn, ve);
                    }
                }
            }
        }
    }

    fn pose(&self) -> [f64; 3] {
        match self {
            Pose::Odometry(o) => o.pose(),
            Pose::GpsEkf { ekf, .. } => ekf.pose(),
        }
    }

    /// What keeps the estimate from being usable, if anything.
    fn fault(&self) -> Option<String> {
        match self {
            Pose::Odometry(_) => None,
            Pose::GpsEkf { gps, anchor, .. } => {
                let status = gps.status();
                if !status.link.connected {
                    Some(format!(
                        "GPS: {}",
                        status.link.last_fault.as_deref().unwrap_or("connecting")
                    ))
                } else if anchor.is_none() {
                    Some("GPS: no valid fix yet".into())
                } else {
                    None
                }
            }
        }
    }

    fn faults(&self) -> u64 {
        match self {
            Pose::Odometry(_) => 0,
            Pose::GpsEkf { gps, .. } => gps.status().link.faults,
        }
    }
}

/// How long `car probe` measures the camera's rate.
const MEASURE_CAMERA_FOR: Duration = Duration::from_secs(1);

/// Opens car `name`'s camera and watches what it delivers, for `car probe`: an error if
/// any frame failed.
pub fn check_camera(name: &str, car: &CarConfig) -> Result<Watched> {
    let Some(c) = &car.camera else {
        bail!("car {name:?} has no [cars.{name}.camera] table");
    };
    let mut rgb = vec![0u8; fastrlap_core::messages::FRAME_BYTES];
    let watched = Camera::open(name, c)?.watch(MEASURE_CAMERA_FOR, &mut rgb);
    match watched.last_error {
        Some(e) => bail!("{e}"),
        None => Ok(watched),
    }
}

/// What the car senses, as of the last step.
#[derive(Debug, Clone, Copy, Default)]
struct Sensed {
    accel: [f64; 3],
    accel_peak_horizontal: f64,
    gyro: [f64; 3],
    wheel_speed: f64,
}

/// The real car.
pub struct CarVehicle {
    vesc: Vesc,
    /// The UM7, where it is the IMU (else the VESC's).
    um7: Option<Um7>,
    camera: Camera,
    pose: Pose,
    sensed: Sensed,
    last_step: Instant,
    /// Since when, how many, and the last error, while frames fail.
    camera_failing: Option<(Instant, u64, String)>,
}

impl CarVehicle {
    /// Opens the devices of car `name`; refuses a car without a camera or a pose source.
    pub fn new(name: &str, car: &CarConfig) -> Result<CarVehicle> {
        let (Some(camera), Some(pose)) = (&car.camera, &car.pose) else {
            let missing: Vec<String> = [
                (car.camera.is_none(), "camera"),
                (car.pose.is_none(), "pose"),
            ]
            .into_iter()
            .filter(|(absent, _)| *absent)
            .map(|(_, table)| format!("[cars.{name}.{table}]"))
            .collect();
            bail!(
                "car {name:?} cannot drive without {}: see the car example in config/fastrlap.toml",
                missing.join(" and ")
            );
        };
        let pose = match pose.source {
            PoseSource::Odometry => Pose::Odometry(Odometry::new()),
            PoseSource::GpsEkf => Pose::GpsEkf {
                gps: Gps::start(gps_settings(name, car)?)?,
                ekf: Box::new(HeadingEkf::new(EkfSettings::default())),
                anchor: None,
            },
        };
        let settings = vesc_settings(name, car)?;
        let camera = Camera::open(name, camera)?;
        let um7 = match um7_settings(name, car)? {
            Some(s) => Some(Um7::start(s)?),
            None => None,
        };
        let vesc = Vesc::start(settings)?;
        Ok(CarVehicle {
            vesc,
            um7,
            camera,
            pose,
            sensed: Sensed::default(),
            last_step: Instant::now(),
            camera_failing: None,
        })
    }
}

impl Vehicle for CarVehicle {
    fn backend(&self) -> &'static str {
        "car"
    }

    fn time_s(&self) -> f64 {
        monotonic_ns() as f64 * 1e-9
    }

    fn state(&self, stamp: Stamp) -> VehicleState {
        let s = &self.sensed;
        let f = |v: [f64; 3]| v.map(|x| x as f32);
        let [x, y, yaw] = self.pose.pose();
        VehicleState {
            stamp,
            sensor_time_ns: monotonic_ns(),
            accel: f(s.accel),
            accel_peak_horizontal: s.accel_peak_horizontal as f32,
            gyro: f(s.gyro),
            velocity: [s.wheel_speed as f32, 0.0, 0.0],
            pose: [x as f32, y as f32, yaw as f32],
            wheel_speed: s.wheel_speed as f32,
            // The sensors service says whether the e-stop holds.
            estop: 0,
        }
    }

    fn truth(&self, _stamp: Stamp) -> Option<SimTruth> {
        None
    }

    fn capture(&mut self, rgb: &mut [u8]) -> u64 {
        match self.camera.frame(rgb) {
            Ok(captured_ns) => {
                if let Some((_, n, _)) = self.camera_failing.take() {
                    tracing::info!("camera frames readable again after {n} bad ones");
                }
                captured_ns
            }
            Err(e) => {
                rgb.fill(0);
                let (since, n, what) =
                    self.camera_failing
                        .get_or_insert((Instant::now(), 0, String::new()));
                *n += 1;
                *what = format!("{e:#}");
                if *n == 1 || since.elapsed() >= CAMERA_REPORT_EVERY {
                    tracing::warn!("camera: {e:#} ({n} bad frames so far, sent black)");
                    *since = Instant::now();
                }
                monotonic_ns()
            }
        }
    }

    fn scripted(&mut self) -> Option<(f64, f64)> {
        None
    }

    fn step(&mut self, input: Input) -> Happened {
        match input {
            Input::Drive {
                speed,
                steering,
                fresh_for,
            } => self.vesc.set_for(
                Setpoint::Drive { speed, steering },
                Duration::from_secs_f64(fresh_for),
            ),
            Input::Brake => self.vesc.set(Setpoint::Brake),
        }
        let dt = self.last_step.elapsed().as_secs_f64();
        self.last_step = Instant::now();
        let imu = match &self.um7 {
            Some(um7) => um7.take(),
            None => self.vesc.take_imu(),
        };
        let wheel_speed = self.vesc.wheel_speed(WHEEL_SPEED_MAX_AGE).unwrap_or(0.0);
        self.sensed = Sensed {
            accel: imu.accel,
            accel_peak_horizontal: imu.peak_horizontal,
            gyro: imu.gyro,
            wheel_speed,
        };
        self.pose.step(wheel_speed, imu.gyro[2], dt);
        Happened::default()
    }

    fn laps(&self) -> &[f64] {
        &[]
    }

    fn collisions(&self) -> u32 {
        0
    }

    fn fault(&self) -> Option<String> {
        let status = self.vesc.status();
        if !status.link.connected {
            return Some(format!(
                "VESC on {}: {}",
                self.vesc.settings().port.display(),
                status.link.last_fault.as_deref().unwrap_or("connecting")
            ));
        }
        if let Some((_, _, what)) = &self.camera_failing {
            return Some(format!("camera: {what}"));
        }
        if let Some(um7) = &self.um7 {
            let status = um7.status();
            if !status.link.connected {
                return Some(format!(
                    "UM7: {}",
                    status.link.last_fault.as_deref().unwrap_or("connecting")
                ));
            }
        }
        self.pose.fault()
    }

    fn faults(&self) -> u64 {
        let um7 = self.um7.as_ref().map_or(0, |u| u.status().link.faults);
        self.vesc.status().link.faults + um7 + self.pose.faults()
    }
}
