//! The services' configuration: one TOML file (`config/fastrlap.toml`) with the cars this
//! machine knows and each service's settings. Unknown keys are errors; every value has the
//! paper's default.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::bus::validate_car_name;

/// Where the services look for their configuration unless told otherwise.
pub const DEFAULT_PATH: &str = "config/fastrlap.toml";
/// Environment variable naming the configuration file.
pub const ENV_VAR: &str = "FASTRLAP_CONFIG";

/// Most step records in one uplink message.
pub const MAX_BATCH_STEPS: usize = 1000;

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {error}")]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("config {path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("unknown car {car:?}: {path} defines {known}")]
    UnknownCar {
        car: String,
        path: PathBuf,
        known: String,
    },
}

/// What drives a car.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The embedded simulator.
    Sim,
    /// A real car: its devices in `[cars.NAME.vesc]`, `[cars.NAME.imu]`, ...
    Car,
}

/// One car: how actions map to its motor and steering, and what drives it.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CarConfig {
    pub backend: Backend,
    /// Simulator parameters (car, sensors, camera), relative to the config file; the
    /// simulator's defaults if absent.
    #[serde(default)]
    pub sim_config: Option<PathBuf>,
    /// The simulator's track when the sensors get no `--track` (a unit's), relative to the
    /// config file.
    #[serde(default)]
    pub track: Option<PathBuf>,
    /// Speed target at throttle action -1 and +1, m/s (paper, indoors: 0.5 and 3.5).
    #[serde(default = "default_min_speed")]
    pub min_speed: f32,
    #[serde(default = "default_max_speed")]
    pub max_speed: f32,
    /// Steering angle at steering action +-1, rad.
    #[serde(default = "default_max_steering", deserialize_with = "positive_f32")]
    pub max_steering: f32,
    /// The motor controller (backend "car").
    #[serde(default)]
    pub vesc: Option<VescConfig>,
    /// The IMU (backend "car"); the VESC's own if absent.
    #[serde(default)]
    pub imu: Option<ImuConfig>,
    /// The camera (backend "car").
    #[serde(default)]
    pub camera: Option<CameraConfig>,
    /// Where the pose estimate comes from (backend "car").
    #[serde(default)]
    pub pose: Option<PoseConfig>,
    /// The GPS receiver (backend "car", pose source "gps-ekf").
    #[serde(default)]
    pub gps: Option<GpsConfig>,
}

impl CarConfig {
    /// What its fields' own checks cannot see: how the tables fit together.
    fn check(&self, name: &str) -> Result<(), String> {
        if !(self.min_speed.is_finite()
            && self.max_speed.is_finite()
            && self.min_speed < self.max_speed)
        {
            return Err(format!(
                "[cars.{name}]: min_speed ({}) must be below max_speed ({})",
                self.min_speed, self.max_speed
            ));
        }
        if let Some(c) = &self.camera {
            c.check().map_err(|e| format!("[cars.{name}.camera] {e}"))?;
        }
        if let Some(imu) = &self.imu
            && imu.source == ImuSource::Um7
            && imu.port.is_none()
        {
            return Err(format!(
                "[cars.{name}.imu] source = \"um7\" needs its port (e.g. port = \"/dev/ttyUSB0\")"
            ));
        }
        let gps_pose = self
            .pose
            .as_ref()
            .is_some_and(|p| p.source == PoseSource::GpsEkf);
        if gps_pose && self.gps.is_none() {
            return Err(format!(
                "[cars.{name}.pose] source = \"gps-ekf\" needs a [cars.{name}.gps] table (at least port = \"/dev/ttyACM1\")"
            ));
        }
        if self.backend == Backend::Car && self.vesc.is_none() {
            return Err(format!(
                "[cars.{name}]: backend \"car\" needs a [cars.{name}.vesc] table (at least port = \"/dev/ttyACM0\")"
            ));
        }
        Ok(())
    }
}

/// What a GPS receiver speaks.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum GpsProtocol {
    /// NMEA 0183: GGA for the position, RMC or VTG for the velocity.
    #[default]
    Nmea,
    /// u-blox UBX NAV-PVT.
    Ubx,
}

/// A GPS receiver on a serial port (a u-blox ZED-F9P on the paper's car).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GpsConfig {
    pub port: PathBuf,
    /// Line rate (u-blox's UART default is 38400; USB ignores it).
    #[serde(default = "default_gps_baud", deserialize_with = "baud")]
    pub baud: u32,
    #[serde(default)]
    pub protocol: GpsProtocol,
}

fn default_gps_baud() -> u32 {
    38_400
}

/// How the camera encodes its buffers.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum CameraFormat {
    #[default]
    Mjpeg,
    Yuyv,
    /// Blue, green, red, unused (V4L2's XR24).
    Bgrx,
}

/// What reads the camera.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum CameraSource {
    /// V4L2 memory-mapped capture from `device` (or a file of recorded buffers).
    #[default]
    V4l2,
    /// A GStreamer pipeline: `pipeline`, a preset or a whole pipeline.
    Gstreamer,
}

/// The car's camera: captured at its own size, cropped and scaled to the 128x128 frame.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    #[serde(default)]
    pub source: CameraSource,
    /// A V4L2 device (/dev/video0), or a file of recorded buffers in `format` to replay as
    /// the camera (JPEGs back to back, or raw buffers back to back); also the device of
    /// the GStreamer preset "usb".
    #[serde(default = "default_camera_device")]
    pub device: PathBuf,
    /// GStreamer (`source = "gstreamer"`): "csi" (nvarguscamerasrc, a Jetson's CSI
    /// sensor), "usb" (v4l2src on `device`, MJPEG decoded), "test" (a moving test
    /// pattern), or a pipeline of one's own ending in an appsink.
    #[serde(default)]
    pub pipeline: Option<String>,
    /// The CSI sensor of the preset "csi" (nvarguscamerasrc's sensor-id).
    #[serde(default)]
    pub sensor_id: u32,
    #[serde(default = "default_camera_width", deserialize_with = "pixels")]
    pub width: u32,
    #[serde(default = "default_camera_height", deserialize_with = "pixels")]
    pub height: u32,
    #[serde(default = "default_camera_fps", deserialize_with = "fps")]
    pub fps: f64,
    /// What V4L2 delivers (a GStreamer pipeline always hands over BGRx).
    #[serde(default)]
    pub format: CameraFormat,
    /// The part of the image that becomes the frame: [x, y, width, height] in camera
    /// pixels; the largest centred square if absent.
    #[serde(default)]
    pub crop: Option<[u32; 4]>,
}

impl CameraConfig {
    /// The crop within the image, YUYV's two pixels a sample, and a pipeline exactly
    /// where GStreamer reads the camera.
    fn check(&self) -> Result<(), String> {
        let crop = self.crop.unwrap_or([0, 0, self.width.min(self.height), 1]);
        let fits = crop[2] > 0
            && crop[3] > 0
            && crop[0] + crop[2] <= self.width
            && crop[1] + crop[3] <= self.height;
        if !fits {
            return Err(format!(
                "crop {crop:?} does not fit the {}x{} image",
                self.width, self.height
            ));
        }
        if self.source == CameraSource::V4l2
            && self.format == CameraFormat::Yuyv
            && !self.width.is_multiple_of(2)
        {
            return Err(format!(
                "format \"yuyv\" needs an even width, got {}",
                self.width
            ));
        }
        match (self.source, &self.pipeline) {
            (CameraSource::Gstreamer, None) => Err(
                "source = \"gstreamer\" needs a pipeline: \"csi\", \"usb\", \"test\", or one ending in an appsink"
                    .into(),
            ),
            (CameraSource::V4l2, Some(_)) => {
                Err("a pipeline is read by source = \"gstreamer\" only".into())
            }
            _ => Ok(()),
        }
    }
}

fn default_camera_device() -> PathBuf {
    PathBuf::from("/dev/video0")
}
fn default_camera_width() -> u32 {
    640
}
fn default_camera_height() -> u32 {
    480
}
fn default_camera_fps() -> f64 {
    30.0
}
fn pixels<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    checked(
        d,
        |v: &u32| (2..=8192).contains(v),
        "must be within 2..8192 pixels",
    )
}
fn fps<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    checked(
        d,
        |v: &f64| *v > 0.0 && *v <= 240.0,
        "must be within (0, 240] frames per second",
    )
}

/// Where the car's pose estimate comes from.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum PoseSource {
    /// Wheel speed along the gyro's heading (indoors without VIO or GPS).
    #[default]
    Odometry,
    /// The paper's heading EKF: odometry corrected by GPS positions and the direction of
    /// the GPS velocity (needs [cars.NAME.gps]).
    GpsEkf,
}

/// The car's pose estimate.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PoseConfig {
    #[serde(default)]
    pub source: PoseSource,
}

/// A VESC on a serial port: speed by electrical RPM, steering by its servo output.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct VescConfig {
    /// Its serial device, e.g. /dev/ttyACM0 (a /dev/serial/by-id/... path survives
    /// replugging).
    pub port: PathBuf,
    /// Line rate (a USB VESC ignores it).
    #[serde(default = "default_baud", deserialize_with = "baud")]
    pub baud: u32,
    /// Electrical RPM per m/s of wheel speed (motor poles x gearing / wheel circumference).
    #[serde(default = "default_erpm_per_mps", deserialize_with = "nonzero")]
    pub erpm_per_mps: f64,
    /// Servo position straight ahead, 0..1.
    #[serde(default = "default_servo_center", deserialize_with = "unit_interval")]
    pub servo_center: f64,
    /// Servo position per radian of steering (negative if the servo turns the other way):
    /// position = servo_center + servo_per_rad x angle, clamped to 0..1.
    #[serde(default = "default_servo_per_rad", deserialize_with = "nonzero")]
    pub servo_per_rad: f64,
    /// Brake current, A.
    #[serde(default = "default_brake_current", deserialize_with = "brake_current")]
    pub brake_current: f64,
    /// The driver brakes when it has had no new command for this long, ms.
    #[serde(default = "default_vesc_timeout_ms", deserialize_with = "timeout_ms")]
    pub timeout_ms: u64,
    /// Polls per second: setpoint, values (wheel speed) and, from the VESC's IMU, IMU data.
    #[serde(default = "default_poll_hz", deserialize_with = "poll_hz")]
    pub poll_hz: f64,
}

fn default_baud() -> u32 {
    115_200
}
/// The authors' car: ERPM = 4200 x speed.
fn default_erpm_per_mps() -> f64 {
    4200.0
}
/// The authors' car: servo = 0.42 - 0.8 x steering.
fn default_servo_center() -> f64 {
    0.42
}
fn default_servo_per_rad() -> f64 {
    -0.8
}
fn default_brake_current() -> f64 {
    20.0
}
fn default_vesc_timeout_ms() -> u64 {
    250
}
fn default_poll_hz() -> f64 {
    100.0
}

/// A value the deserializer refuses with its key and line when `ok` is false.
fn checked<'de, D, T>(d: D, ok: impl Fn(&T) -> bool, what: &str) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de> + std::fmt::Display,
{
    let v = T::deserialize(d)?;
    if ok(&v) {
        Ok(v)
    } else {
        Err(serde::de::Error::custom(format!("{v}: {what}")))
    }
}

fn baud<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    checked(
        d,
        |b| fastrlap_serial::supported_baud(*b),
        "not a baud rate Linux supports (9600, 19200, ..., 115200, ..., 4000000)",
    )
}
fn nonzero<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    checked(d, |v: &f64| v.is_finite() && *v != 0.0, "must be non-zero")
}
fn unit_interval<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    checked(d, |v: &f64| (0.0..=1.0).contains(v), "must be within 0..1")
}
fn brake_current<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    checked(
        d,
        |v: &f64| (0.0..=200.0).contains(v),
        "must be within 0..200 A",
    )
}
fn timeout_ms<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
    checked(
        d,
        |v: &u64| (1..=10_000).contains(v),
        "must be within 1..10000 ms",
    )
}
fn poll_hz<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    checked(
        d,
        |v: &f64| *v > 0.0 && *v <= 1000.0,
        "must be within (0, 1000] Hz",
    )
}
fn positive_f64<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    checked(d, |v: &f64| v.is_finite() && *v > 0.0, "must be > 0")
}
fn non_negative_f32<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
    checked(d, |v: &f32| v.is_finite() && *v >= 0.0, "must be >= 0")
}
fn positive_f32<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
    checked(d, |v: &f32| v.is_finite() && *v > 0.0, "must be > 0")
}
fn at_least_one<'de, D, T>(d: D) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de> + std::fmt::Display + PartialOrd + From<u8>,
{
    checked(d, |v: &T| *v >= T::from(1), "must be at least 1")
}
fn batch_steps<'de, D: serde::Deserializer<'de>>(d: D) -> Result<usize, D::Error> {
    checked(
        d,
        |v: &usize| (1..=MAX_BATCH_STEPS).contains(v),
        &format!("must be within 1..={MAX_BATCH_STEPS}"),
    )
}
fn deadzone<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
    checked(
        d,
        |v: &f32| (0.0..0.5).contains(v),
        "must be within [0, 0.5)",
    )
}
fn nice<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<i32>, D::Error> {
    checked(
        d,
        |v: &i32| (-20..=19).contains(v),
        "must be within -20..=19",
    )
    .map(Some)
}
fn sched_fifo<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<i32>, D::Error> {
    checked(d, |v: &i32| (1..=99).contains(v), "must be within 1..=99").map(Some)
}
fn cpus<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<usize>, D::Error> {
    let cpus = Vec::<usize>::deserialize(d)?;
    match cpus.iter().find(|&&c| c >= 1024) {
        Some(c) => Err(serde::de::Error::custom(format!("no CPU {c}"))),
        None => Ok(cpus),
    }
}

/// Where the car's accelerometer and gyro come from.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ImuSource {
    /// The VESC's own IMU (COMM_GET_IMU_DATA), polled with its values.
    #[default]
    Vesc,
    /// A UM7 on its own serial port, broadcasting processed gyro and acceleration.
    Um7,
}

/// The car's IMU.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ImuConfig {
    #[serde(default)]
    pub source: ImuSource,
    /// The UM7's serial device (source "um7").
    #[serde(default)]
    pub port: Option<PathBuf>,
    /// The UM7's line rate (its default is 115200).
    #[serde(default = "default_baud", deserialize_with = "baud")]
    pub baud: u32,
}

impl Default for ImuConfig {
    fn default() -> Self {
        ImuConfig {
            source: ImuSource::Vesc,
            port: None,
            baud: default_baud(),
        }
    }
}

fn default_min_speed() -> f32 {
    0.5
}
fn default_max_speed() -> f32 {
    3.5
}
fn default_max_steering() -> f32 {
    0.5
}

/// Settings of the sensors service.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SensorsConfig {
    /// Frames and states per second.
    #[serde(deserialize_with = "positive_f64")]
    pub rate_hz: f64,
    /// With no command for this long the car brakes to a stop, ms.
    #[serde(deserialize_with = "at_least_one")]
    pub command_timeout_ms: u64,
}

impl Default for SensorsConfig {
    fn default() -> Self {
        SensorsConfig {
            rate_hz: 10.0,
            command_timeout_ms: 200,
        }
    }
}

/// An ONNX Runtime execution provider.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ExecutionProvider {
    Cpu,
    /// NVIDIA GPUs (workstation or Jetson).
    Cuda,
    /// TensorRT (Jetson).
    Tensorrt,
}

/// Where ONNX Runtime comes from and how it runs.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OnnxRuntimeConfig {
    /// The runtime library (`libonnxruntime.so`), relative to this file. Absent:
    /// `$ORT_DYLIB_PATH`, then `.ort/libonnxruntime.so.1.31.1` (what scripts/setup.sh
    /// installs).
    pub library: Option<PathBuf>,
    /// Registered in order. One that the library cannot load is an error at start, never a
    /// silent fall back; nodes a provider does not support still run on the CPU.
    pub execution_providers: Vec<ExecutionProvider>,
    /// Threads per inference (one keeps the control loop's other core free).
    #[serde(deserialize_with = "at_least_one")]
    pub intra_threads: usize,
    /// Settings of the TensorRT provider (used when it is listed).
    pub tensorrt: TensorRtConfig,
}

/// TensorRT builds an engine per model on first use (minutes on a Jetson); the cache keeps
/// it across restarts.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TensorRtConfig {
    /// Half-precision engines (Jetson GPUs run them about twice as fast).
    pub fp16: bool,
    /// Folder for built engines, relative to this file; absent: no cache.
    pub engine_cache: Option<PathBuf>,
}

impl Default for OnnxRuntimeConfig {
    fn default() -> Self {
        OnnxRuntimeConfig {
            library: None,
            execution_providers: vec![ExecutionProvider::Cpu],
            intra_threads: 1,
            tensorrt: TensorRtConfig::default(),
        }
    }
}

/// Settings of the encoder service.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    /// The frozen encoder, relative to this file.
    pub model: PathBuf,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig {
            model: PathBuf::from("models/encoder.onnx"),
        }
    }
}

/// The reward (paper Eq. 1): speed made good minus penalties.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Subtracted while stuck or recovering (paper: C_stuck = 10).
    pub stuck_penalty: f32,
    /// Per m/s^2 of horizontal acceleration when the collision test fires (paper:
    /// C_collide = 0.2 s^2/m).
    pub collision_penalty: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            stuck_penalty: 10.0,
            collision_penalty: 0.2,
        }
    }
}

/// Settings of the controller service: the practising state machine and the policy.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// A checkpoint counts as reached within this distance, m (less where consecutive
    /// checkpoints are closer than twice it: `fastrlap_practice::checkpoints::goal_radius`).
    #[serde(deserialize_with = "positive_f32")]
    pub goal_radius_m: f32,
    /// Horizontal acceleration above which a collision is declared, m/s^2.
    #[serde(deserialize_with = "positive_f32")]
    pub collision_accel: f32,
    /// Stuck: moved less than this in the last `stuck_window_s` while commanding throttle, m.
    #[serde(deserialize_with = "positive_f32")]
    pub stuck_distance_m: f32,
    #[serde(deserialize_with = "positive_f32")]
    pub stuck_window_s: f32,
    /// Scripted pseudo-reset: this long, at this wheel speed (m/s), with a random steering.
    #[serde(deserialize_with = "positive_f32")]
    pub recovery_s: f32,
    pub recovery_speed: f32,
    /// Features or state older than this stop the car, ms.
    #[serde(deserialize_with = "at_least_one")]
    pub watchdog_ms: u64,
    /// Half-width of the shifted tanh around the previous action.
    #[serde(deserialize_with = "positive_f32")]
    pub action_range: f32,
    pub reward: RewardConfig,
}

impl ControllerConfig {
    /// The collision test: a horizontal acceleration peak above the threshold is a
    /// collision, with that peak (online, in the demo buffer and in pre-training alike).
    pub fn collision(&self, accel_peak_horizontal: f32) -> Option<f32> {
        (accel_peak_horizontal > self.collision_accel).then_some(accel_peak_horizontal)
    }
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            goal_radius_m: 3.0,
            collision_accel: 20.0,
            stuck_distance_m: 0.5,
            stuck_window_s: 3.0,
            recovery_s: 1.0,
            recovery_speed: -1.0,
            watchdog_ms: 200,
            action_range: 0.2,
            reward: RewardConfig::default(),
        }
    }
}

/// Whether a zenoh session joins the network as a peer or through a router.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    Peer,
    Client,
}

/// Mutual TLS for `tls/...` endpoints: each side proves who it is with a certificate of the
/// trainer's CA (`fastrlap-trainer keygen`, `fastrlap-trainer enroll`). Paths are relative
/// to the config file.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TlsConfig {
    /// The CA certificate that signed both sides' certificates (PEM).
    pub root_ca: PathBuf,
    /// This side's certificate (PEM); its common name is the car's name, or the trainer's.
    pub cert: PathBuf,
    /// Its private key (PEM).
    pub key: PathBuf,
}

/// One side's zenoh session: how it finds the other side.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ZenohConfig {
    #[serde(default = "default_zenoh_mode")]
    pub mode: ZenohMode,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    #[serde(default)]
    pub listen: Vec<String>,
    /// Endpoints to connect to, e.g. `tcp/192.168.1.10:7447`.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Find peers by UDP multicast; off, only the endpoints above are used.
    #[serde(default)]
    pub multicast_scouting: bool,
    #[serde(default)]
    pub tls: Option<TlsConfig>,
    /// Plain `tcp/` beyond loopback (anyone on the network may read and write the link) is
    /// refused unless this is true.
    #[serde(default)]
    pub allow_insecure: bool,
}

fn default_zenoh_mode() -> ZenohMode {
    ZenohMode::Peer
}

/// The trainer's default endpoint: one machine, loopback, nothing to set up.
pub const DEFAULT_TRAINER_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// Settings of the uplink service (on the car).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct UplinkConfig {
    pub zenoh: ZenohConfig,
    /// Step records per zenoh message.
    #[serde(deserialize_with = "batch_steps")]
    pub batch_steps: usize,
    /// LZ4-compress batches (features are mostly zeros after the ReLU).
    pub compress: bool,
    /// Batches not yet acknowledged by the trainer live here (relative to this file).
    pub spool_dir: PathBuf,
    /// Largest spool, MiB: when full, new steps are refused (and logged), old ones kept.
    #[serde(deserialize_with = "at_least_one")]
    pub spool_max_mib: u64,
    /// Resend batches the trainer has not acknowledged after this long, ms.
    #[serde(deserialize_with = "at_least_one")]
    pub resend_after_ms: u64,
    /// Verified actors are written here (relative to this file).
    pub models_dir: PathBuf,
    /// The trainer's public key (`fastrlap-trainer keygen`): actors it did not sign are refused.
    pub public_key: PathBuf,
}

impl Default for UplinkConfig {
    fn default() -> Self {
        UplinkConfig {
            zenoh: ZenohConfig {
                mode: ZenohMode::Peer,
                listen: Vec::new(),
                connect: vec![DEFAULT_TRAINER_ENDPOINT.to_string()],
                multicast_scouting: false,
                tls: None,
                allow_insecure: false,
            },
            batch_steps: 10,
            compress: true,
            spool_dir: PathBuf::from("../var/spool"),
            spool_max_mib: 1024,
            resend_after_ms: 2000,
            models_dir: PathBuf::from("../var/models"),
            public_key: PathBuf::from("../var/keys/actor.pub"),
        }
    }
}

/// Realtime settings of one onboard service, all optional; applied at its start, before it
/// starts threads (which inherit them). What the kernel or the unit refuses is one warning,
/// never a failure.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeSettings {
    /// CPUs it may run on, e.g. `[2, 3]` (empty: any).
    #[serde(deserialize_with = "cpus")]
    pub cpu_affinity: Vec<usize>,
    /// Nice level, -20 (first) to 19 (last); below 0 needs CAP_SYS_NICE.
    #[serde(deserialize_with = "nice")]
    pub nice: Option<i32>,
    /// SCHED_FIFO at this priority, 1 to 99; needs CAP_SYS_NICE or `LimitRTPRIO=`.
    #[serde(deserialize_with = "sched_fifo")]
    pub sched_fifo: Option<i32>,
    /// Lock all its memory in RAM (no page faults in the control path); needs
    /// CAP_IPC_LOCK or `LimitMEMLOCK=infinity`.
    pub mlockall: bool,
}

/// `[teleop]`: a person driving with a gamepad (the Linux joystick interface). The
/// defaults fit an XInput pad (a Logitech F710 in X mode).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TeleopConfig {
    /// The joystick device (or a FIFO delivering its `js_event` records).
    pub joystick: PathBuf,
    /// Axis of the throttle: the left stick's vertical.
    pub throttle_axis: u8,
    /// The joystick interface reports up as negative: forward is up when true.
    pub invert_throttle: bool,
    /// Axis of the steering: the right stick's horizontal.
    pub steering_axis: u8,
    /// The joystick interface reports right as positive; steering is positive left.
    pub invert_steering: bool,
    /// Hold to drive (LB); released, the car stops.
    pub deadman_button: u8,
    /// Hold while recording the demo lap (RB).
    pub record_button: u8,
    /// Latches the e-stop (B).
    pub estop_button: u8,
    /// Wheel speed at full throttle, m/s (the demo lap is slow).
    #[serde(deserialize_with = "positive_f32")]
    pub max_speed: f32,
    /// Stick travel ignored around the centre, as a fraction of full travel.
    #[serde(deserialize_with = "deadzone")]
    pub deadzone: f32,
    /// The pad silent for longer than this stops the car, ms.
    #[serde(deserialize_with = "at_least_one")]
    pub silence_ms: u64,
}

impl TeleopConfig {
    /// One control, one job: no button or axis serves two.
    fn check(&self) -> Result<(), String> {
        let distinct = self.deadman_button != self.record_button
            && self.deadman_button != self.estop_button
            && self.record_button != self.estop_button
            && self.throttle_axis != self.steering_axis;
        if distinct {
            Ok(())
        } else {
            Err(
                "[teleop] deadman, record and e-stop buttons, and the throttle and steering \
                 axes, must all differ"
                    .into(),
            )
        }
    }
}

impl Default for TeleopConfig {
    fn default() -> Self {
        TeleopConfig {
            joystick: PathBuf::from("/dev/input/js0"),
            throttle_axis: 1,
            invert_throttle: true,
            steering_axis: 3,
            invert_steering: true,
            deadman_button: 4,
            record_button: 5,
            estop_button: 1,
            max_speed: 1.5,
            deadzone: 0.05,
            silence_ms: 500,
        }
    }
}

/// `[realtime.<service>]`, one table per onboard service.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeConfig {
    pub sensors: RealtimeSettings,
    pub encoder: RealtimeSettings,
    pub controller: RealtimeSettings,
    pub uplink: RealtimeSettings,
    pub recorder: RealtimeSettings,
}

impl RealtimeConfig {
    /// The settings of the service called `name` (`sensors`, `encoder`, ...).
    pub fn of(&self, name: &str) -> Option<&RealtimeSettings> {
        match name {
            "sensors" => Some(&self.sensors),
            "encoder" => Some(&self.encoder),
            "controller" => Some(&self.controller),
            "uplink" => Some(&self.uplink),
            "recorder" => Some(&self.recorder),
            _ => None,
        }
    }
}

/// Settings of `fastrlap-trainer serve` (on the workstation).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrainerConfig {
    pub zenoh: ZenohConfig,
    /// The key actors are signed with (`fastrlap-trainer keygen`; keep it off the car).
    pub signing_key: PathBuf,
    /// Every step received is stored here before it is acknowledged (relative to this file).
    pub data_dir: PathBuf,
    /// A new actor goes to the cars this often, s (the paper: 2 s).
    #[serde(deserialize_with = "positive_f64")]
    pub publish_every_s: f64,
    /// Steps received before training starts (the authors' release: 1,024; 64 with the
    /// cloned start measured better, `docs/experiments/first-lap/`).
    pub start_training: usize,
    /// Online transitions kept (the oldest go first); `fastrlap experiment` keeps as many.
    pub replay_capacity: usize,
    /// Actor steps of behaviour cloning on the demo lap before practice, by a trainer that
    /// starts without a checkpoint (0: practice starts from the untrained actor, as in the
    /// paper; the default 500 lapped first sooner on every track and seed swept,
    /// `docs/experiments/first-lap/`).
    pub clone_demo: u32,
    /// Weight of a prior toward the demo lap's actions in the actor's loss at the first
    /// update (their negative log-likelihood), fading to 0 over `prior_updates` (0: RLPD's
    /// loss, as in the paper).
    #[serde(deserialize_with = "non_negative_f32")]
    pub demo_prior: f32,
    pub prior_updates: u64,
}

impl Default for TrainerConfig {
    fn default() -> Self {
        TrainerConfig {
            zenoh: ZenohConfig {
                mode: ZenohMode::Peer,
                listen: vec![DEFAULT_TRAINER_ENDPOINT.to_string()],
                connect: Vec::new(),
                multicast_scouting: false,
                tls: None,
                allow_insecure: false,
            },
            signing_key: PathBuf::from("../var/keys/actor.key"),
            data_dir: PathBuf::from("../var/trainer"),
            publish_every_s: 2.0,
            start_training: 64,
            replay_capacity: 100_000,
            clone_demo: 500,
            demo_prior: 0.0,
            prior_updates: 2000,
        }
    }
}

/// The whole configuration file.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub cars: BTreeMap<String, CarConfig>,
    #[serde(default)]
    pub sensors: SensorsConfig,
    #[serde(default)]
    pub onnxruntime: OnnxRuntimeConfig,
    #[serde(default)]
    pub encoder: EncoderConfig,
    #[serde(default)]
    pub controller: ControllerConfig,
    #[serde(default)]
    pub uplink: UplinkConfig,
    #[serde(default)]
    pub trainer: TrainerConfig,
    #[serde(default)]
    pub realtime: RealtimeConfig,
    #[serde(default)]
    pub teleop: TeleopConfig,
    /// Folder of the file, for resolving relative paths in it.
    #[serde(skip)]
    pub base_dir: PathBuf,
    /// The file it came from, for messages.
    #[serde(skip)]
    pub path: PathBuf,
}

impl Default for Config {
    /// One simulated car called `sim`, every value at its default.
    fn default() -> Self {
        let sim = CarConfig {
            backend: Backend::Sim,
            sim_config: None,
            track: None,
            min_speed: default_min_speed(),
            max_speed: default_max_speed(),
            max_steering: default_max_steering(),
            vesc: None,
            imu: None,
            camera: None,
            pose: None,
            gps: None,
        };
        Config {
            cars: BTreeMap::from([("sim".to_string(), sim)]),
            sensors: SensorsConfig::default(),
            onnxruntime: OnnxRuntimeConfig::default(),
            encoder: EncoderConfig::default(),
            controller: ControllerConfig::default(),
            uplink: UplinkConfig::default(),
            trainer: TrainerConfig::default(),
            realtime: RealtimeConfig::default(),
            teleop: TeleopConfig::default(),
            base_dir: PathBuf::new(),
            path: PathBuf::from("(built-in configuration)"),
        }
    }
}

impl Config {
    /// Reads `path`, or the file named by `FASTRLAP_CONFIG`, or `config/fastrlap.toml`;
    /// with none of them there, the built-in defaults (which `config/fastrlap.toml` spells
    /// out).
    pub fn load(path: Option<&Path>) -> Result<Config, ConfigError> {
        let path = match path {
            Some(p) => p.to_path_buf(),
            None => match std::env::var_os(ENV_VAR) {
                Some(p) => PathBuf::from(p),
                None => {
                    let p = PathBuf::from(DEFAULT_PATH);
                    if !p.exists() {
                        tracing::info!("no {DEFAULT_PATH} here: using the built-in configuration");
                        return Ok(Config::default());
                    }
                    p
                }
            },
        };
        let text = std::fs::read_to_string(&path).map_err(|error| ConfigError::Read {
            path: path.clone(),
            error,
        })?;
        Config::parse(&text, &path)
    }

    /// Parses configuration text; `path` names it in errors and anchors relative paths.
    pub fn parse(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let invalid = |message: String| ConfigError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        let mut config: Config = toml::from_str(text).map_err(|e| invalid(e.to_string()))?;
        config.base_dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        config.path = path.to_path_buf();
        for (name, car) in &config.cars {
            validate_car_name(name).map_err(|e| invalid(format!("[cars.{name}]: {e}")))?;
            car.check(name).map_err(invalid)?;
        }
        config.teleop.check().map_err(invalid)?;
        Ok(config)
    }

    /// The car called `name`, or an error listing the cars the file defines.
    pub fn car(&self, name: &str) -> Result<&CarConfig, ConfigError> {
        self.cars.get(name).ok_or_else(|| ConfigError::UnknownCar {
            car: name.to_string(),
            path: self.path.clone(),
            known: if self.cars.is_empty() {
                "no cars".to_string()
            } else {
                let names: Vec<String> = self.cars.keys().map(|k| format!("{k:?}")).collect();
                format!("cars {}", names.join(", "))
            },
        })
    }

    /// A path from the file, relative to the file's folder.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base_dir.join(p)
        }
    }

    /// `zenoh` (one of this file's `[*.zenoh]` tables) with its TLS paths resolved.
    pub fn resolve_zenoh(&self, zenoh: &ZenohConfig) -> ZenohConfig {
        let mut z = zenoh.clone();
        if let Some(tls) = &mut z.tls {
            tls.root_ca = self.resolve(&tls.root_ca);
            tls.cert = self.resolve(&tls.cert);
            tls.key = self.resolve(&tls.key);
        }
        z
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_file_spells_out_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/fastrlap.toml");
        let mut shipped = Config::load(Some(&path)).expect("shipped config");
        let sim = shipped.cars.get_mut("sim").expect("car sim");
        // The file names the simulator's own defaults explicitly.
        assert_eq!(sim.sim_config.as_deref(), Some(Path::new("sim.toml")));
        sim.sim_config = None;
        let builtin = Config::default();
        assert_eq!(shipped.cars, builtin.cars);
        assert_eq!(shipped.sensors, builtin.sensors);
        assert_eq!(shipped.controller, builtin.controller);
        // Paths in the file are relative to config/; the built-in ones to the project root.
        assert_eq!(
            shipped.resolve(&shipped.encoder.model),
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/../models/encoder.onnx")
        );
        assert_eq!(builtin.encoder.model, Path::new("models/encoder.onnx"));
        assert_eq!(
            shipped.onnxruntime.execution_providers,
            builtin.onnxruntime.execution_providers
        );
        assert_eq!(
            shipped.onnxruntime.intra_threads,
            builtin.onnxruntime.intra_threads
        );
        assert_eq!(shipped.onnxruntime.tensorrt, builtin.onnxruntime.tensorrt);
        assert_eq!(shipped.realtime, builtin.realtime);
        assert_eq!(
            shipped.onnxruntime.library.as_deref(),
            Some(Path::new("../.ort/libonnxruntime.so.1.31.1"))
        );
    }

    #[test]
    fn values_out_of_range_are_refused_by_line_and_key() {
        for (table, line, want) in [
            (
                "realtime.encoder",
                "nice = -21",
                "-21: must be within -20..=19",
            ),
            (
                "realtime.encoder",
                "sched_fifo = 0",
                "0: must be within 1..=99",
            ),
            ("realtime.encoder", "cpu_affinity = [4096]", "no CPU 4096"),
            ("sensors", "rate_hz = 0.0", "0: must be > 0"),
            ("controller", "watchdog_ms = 0", "0: must be at least 1"),
            ("uplink", "batch_steps = 0", "0: must be within 1..="),
            ("teleop", "deadzone = 0.7", "0.7: must be within [0, 0.5)"),
            ("trainer", "publish_every_s = -1.0", "-1: must be > 0"),
        ] {
            let text = format!("[cars.sim]\nbackend = \"sim\"\n[{table}]\n{line}\n");
            let e = Config::parse(&text, Path::new("t.toml"))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("t.toml")
                    && e.contains("line 4")
                    && e.contains(line)
                    && e.contains(want),
                "{line}: {e}"
            );
        }
        let text = "[cars.sim]\nbackend = \"sim\"\n[realtime.encodr]\nnice = 1\n";
        let e = Config::parse(text, Path::new("t.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("encodr"), "{e}");
    }

    /// The commented car example in the shipped file, uncommented, is what the defaults say.
    #[test]
    fn the_shipped_car_example_spells_out_the_car_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/fastrlap.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        let example: String = text
            .lines()
            .skip_while(|l| *l != "# [cars.car]")
            .take_while(|l| !l.starts_with("# (end of the car example)"))
            .map(|l| format!("{}\n", l.trim_start_matches("# ")))
            .collect();
        assert!(example.contains("[cars.car.vesc]"), "{example}");
        let c = Config::parse(&example, &path).expect("the car example parses");
        let car = c.car("car").unwrap();
        let defaults = Config::parse(
            "[cars.car]\nbackend = \"car\"\n[cars.car.vesc]\nport = \"/dev/ttyACM0\"\n[cars.car.imu]\n\
             [cars.car.camera]\ndevice = \"/dev/video0\"\ncrop = [80, 0, 480, 480]\n[cars.car.pose]\n\
             [cars.car.gps]\nport = \"/dev/ttyACM1\"\n",
            &path,
        )
        .unwrap();
        assert_eq!(car, defaults.car("car").unwrap());
    }

    #[test]
    fn a_gstreamer_camera_needs_a_pipeline_and_only_it_has_one() {
        let car = |camera: &str| {
            format!(
                "[cars.rc]\nbackend = \"car\"\n[cars.rc.vesc]\nport = \"/dev/ttyACM0\"\n\
                 [cars.rc.camera]\n{camera}\n"
            )
        };
        let c = Config::parse(
            &car("source = \"gstreamer\"\npipeline = \"csi\"\nsensor_id = 1"),
            Path::new("car.toml"),
        )
        .unwrap();
        let camera = c.car("rc").unwrap().camera.clone().unwrap();
        assert_eq!(camera.source, CameraSource::Gstreamer);
        assert_eq!(
            (camera.pipeline.as_deref(), camera.sensor_id),
            (Some("csi"), 1)
        );
        for (camera, what) in [
            ("source = \"gstreamer\"", "needs a pipeline"),
            ("pipeline = \"test\"", "source = \"gstreamer\" only"),
            ("source = \"argus\"", "line 6"),
        ] {
            let e = Config::parse(&car(camera), Path::new("car.toml"))
                .expect_err(camera)
                .to_string();
            assert!(e.contains("car.toml") && e.contains(what), "{camera}: {e}");
        }
    }

    #[test]
    fn unknown_cars_and_bad_values_are_named() {
        let c = Config::default();
        let e = c.car("truck").expect_err("unknown").to_string();
        assert!(
            e.contains("unknown car \"truck\"") && e.contains("\"sim\""),
            "{e}"
        );
        let e = Config::parse(
            "[cars.a]\nbackend = \"sim\"\nmin_speed = 4.0\n",
            Path::new("x.toml"),
        )
        .expect_err("min above max")
        .to_string();
        assert!(e.contains("x.toml") && e.contains("min_speed"), "{e}");
        let e = Config::parse("[cars.A]\nbackend = \"sim\"\n", Path::new("x.toml"))
            .expect_err("bad name")
            .to_string();
        assert!(e.contains("invalid car name"), "{e}");
        let e = Config::parse("[cars.a]\nbackend = \"boat\"\n", Path::new("x.toml"))
            .expect_err("bad backend")
            .to_string();
        assert!(e.contains("line 2") && e.contains("boat"), "{e}");
    }

    #[test]
    fn a_car_table_takes_the_authors_defaults_and_refuses_bad_values_by_line() {
        let c = Config::parse(
            "[cars.rc]\nbackend = \"car\"\n[cars.rc.vesc]\nport = \"/dev/ttyACM0\"\n",
            Path::new("car.toml"),
        )
        .unwrap();
        let car = c.car("rc").unwrap();
        assert_eq!(car.backend, Backend::Car);
        let v = car.vesc.as_ref().unwrap();
        assert_eq!(v.port, Path::new("/dev/ttyACM0"));
        assert_eq!(
            (v.baud, v.erpm_per_mps, v.timeout_ms),
            (115_200, 4200.0, 250)
        );
        assert_eq!((v.servo_center, v.servo_per_rad), (0.42, -0.8));
        for (line, what) in [
            ("erpm_per_mps = 0.0", "non-zero"),
            ("servo_center = 1.5", "0..1"),
            ("baud = 12345", "baud"),
            ("brake_current = -3.0", "0..200"),
            ("timeout_ms = 0", "1..10000"),
            ("poll_hz = 0.0", "1000"),
            ("volts = 3", "unknown field"),
        ] {
            let text = format!(
                "[cars.rc]\nbackend = \"car\"\n[cars.rc.vesc]\nport = \"/dev/ttyACM0\"\n{line}\n"
            );
            let e = Config::parse(&text, Path::new("car.toml"))
                .expect_err(line)
                .to_string();
            assert!(
                e.contains("car.toml") && e.contains("line 5") && e.contains(what),
                "{line}: {e}"
            );
        }
        let e = Config::parse(
            "[cars.rc]\nbackend = \"car\"\n[cars.rc.vesc]\nbaud = 9600\n",
            Path::new("car.toml"),
        )
        .expect_err("no port")
        .to_string();
        assert!(e.contains("port"), "{e}");
        let e = Config::parse("[cars.rc]\nbackend = \"car\"\n", Path::new("car.toml"))
            .expect_err("no vesc")
            .to_string();
        assert!(e.contains("[cars.rc.vesc]"), "{e}");
        let e = Config::parse(
            "[cars.rc]\nbackend = \"car\"\n[cars.rc.vesc]\nport = \"/dev/ttyACM0\"\n[cars.rc.pose]\nsource = \"gps-ekf\"\n",
            Path::new("car.toml"),
        )
        .expect_err("no gps")
        .to_string();
        assert!(e.contains("[cars.rc.gps]"), "{e}");
        let e = Config::parse(
            "[cars.rc]\nbackend = \"car\"\n[cars.rc.vesc]\nport = \"/dev/ttyACM0\"\n[cars.rc.imu]\nsource = \"um7\"\n",
            Path::new("car.toml"),
        )
        .expect_err("no um7 port")
        .to_string();
        assert!(e.contains("port"), "{e}");
    }
}
