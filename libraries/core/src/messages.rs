//! Messages on the onboard bus: fixed-size `#[repr(C)]` types placed directly in shared
//! memory. Every message carries a [`Stamp`] so any consumer can measure age and detect
//! drops; the type names carry a layout version, so two builds with different layouts refuse
//! to talk instead of misreading each other.

use std::fmt;

use iceoryx2::prelude::{PlacementDefault, ZeroCopySend};

/// Camera image width and height, pixels.
pub const FRAME_SIZE: usize = 128;
/// Bytes in one RGB frame.
pub const FRAME_BYTES: usize = FRAME_SIZE * FRAME_SIZE * 3;
/// Encoder output per step: 7 x 7 x 32 (fastrlap-inference asserts that the networks'
/// sizes agree with this and the other sizes here).
pub const FEATURE_DIM: usize = 1568;

/// Proprioception: acceleration 3, body velocity 3, angular velocity 3, goal 3, previous
/// action 2.
pub const PROPRIO_DIM: usize = 14;
/// Actions: throttle and steering, each in [-1, 1].
pub const ACTION_DIM: usize = 2;

/// When a message's data was captured and where it falls in its stream.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::Stamp/2")]
pub struct Stamp {
    /// Position in the publisher's stream, from 0, no gaps unless data was dropped.
    pub seq: u64,
    /// CLOCK_MONOTONIC when the data was captured, ns (comparable across processes).
    pub capture_ns: u64,
    /// The publisher instance that captured it (CLOCK_MONOTONIC at its start, ns; 0 in
    /// process): a restarted publisher starts its sequence again under a new instance.
    pub instance: u64,
}

/// One RGB camera frame, row-major, top row first.
#[repr(C)]
#[derive(ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::CameraFrame/2")]
pub struct CameraFrame {
    pub stamp: Stamp,
    /// The sensors' clock at capture (simulated time in the simulator), ns.
    pub sensor_time_ns: u64,
    pub width: u32,
    pub height: u32,
    pub rgb: [u8; FRAME_BYTES],
}

impl fmt::Debug for CameraFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("CameraFrame")
            .field("stamp", &self.stamp)
            .field("width", &self.width)
            .field("height", &self.height)
            .finish_non_exhaustive()
    }
}

/// What the vehicle's own sensors say, once per frame (same `seq` as the frame).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::VehicleState/3")]
pub struct VehicleState {
    pub stamp: Stamp,
    /// The sensors' clock at capture (simulated time in the simulator), ns.
    pub sensor_time_ns: u64,
    /// Linear acceleration, body frame (x forward, y left, z up), gravity included, m/s^2.
    pub accel: [f32; 3],
    /// Largest horizontal acceleration magnitude among the IMU samples since the last
    /// state, m/s^2 (collisions show here).
    pub accel_peak_horizontal: f32,
    /// Angular velocity, body frame, rad/s.
    pub gyro: [f32; 3],
    /// Linear velocity, body frame, m/s.
    pub velocity: [f32; 3],
    /// Pose estimate x, y (m), yaw (rad) in the odometry frame.
    pub pose: [f32; 3],
    /// Wheel surface speed, m/s.
    pub wheel_speed: f32,
    /// 1 while the e-stop is latched: the sensors brake and refuse motion commands, so
    /// whoever drives knows from the state it answers.
    pub estop: u32,
}

/// Who produced a command, and so how the car is being driven.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveMode {
    /// Brake to a stop and hold.
    Stop = 0,
    /// The learned policy drives towards the current checkpoint.
    Practice = 1,
    /// Scripted pseudo-reset after a collision or getting stuck.
    Recover = 2,
    /// A scripted driver (demo or expert lap).
    Scripted = 3,
    /// A person with a gamepad or a keyboard (`fastrlap teleop`, a teleoperated demo lap).
    Teleop = 4,
}

impl DriveMode {
    /// Unknown values read as `None`; the car treats them as `Stop`.
    pub fn from_u32(v: u32) -> Option<DriveMode> {
        match v {
            0 => Some(DriveMode::Stop),
            1 => Some(DriveMode::Practice),
            2 => Some(DriveMode::Recover),
            3 => Some(DriveMode::Scripted),
            4 => Some(DriveMode::Teleop),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DriveMode::Stop => "stop",
            DriveMode::Practice => "practice",
            DriveMode::Recover => "recover",
            DriveMode::Scripted => "scripted",
            DriveMode::Teleop => "teleop",
        }
    }
}

/// What the car should do until the next command.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::Command/2")]
pub struct Command {
    pub stamp: Stamp,
    /// The frame this command answers: frame-to-command latency is measurable anywhere.
    pub answers: Stamp,
    /// Wheel speed target, m/s (negative drives backwards).
    pub speed: f32,
    /// Steering angle, rad, positive left.
    pub steering: f32,
    /// A [`DriveMode`] value.
    pub mode: u32,
}

impl Command {
    pub fn drive_mode(&self) -> Option<DriveMode> {
        DriveMode::from_u32(self.mode)
    }
}

/// Encoder output for one frame stack (same `stamp` as the newest frame).
#[repr(C)]
#[derive(ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::Features/2")]
pub struct Features {
    pub stamp: Stamp,
    pub sensor_time_ns: u64,
    /// Version of the encoder model that produced these features.
    pub encoder_version: u64,
    pub values: [f32; FEATURE_DIM],
}

impl fmt::Debug for Features {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Features")
            .field("stamp", &self.stamp)
            .field("encoder_version", &self.encoder_version)
            .finish_non_exhaustive()
    }
}

/// Flags of a [`StepRecord`].
pub mod step_flags {
    /// The collision test fired this tick.
    pub const COLLISION: u32 = 1 << 0;
    /// The stuck test fired this tick.
    pub const STUCK: u32 = 1 << 1;
    /// The car is in a scripted recovery; the action is not the policy's.
    pub const RECOVERING: u32 = 1 << 2;
    /// The goal checkpoint was reached this tick and the next one became the goal.
    pub const CHECKPOINT_REACHED: u32 = 1 << 3;
    /// A lap was completed this tick.
    pub const LAP: u32 = 1 << 4;
    /// First step of an episode: no transition leads into it.
    pub const EPISODE_START: u32 = 1 << 5;
    /// The transition into this step ended the episode in a terminal state.
    pub const TERMINAL: u32 = 1 << 6;
    /// The transition into this step ended the episode without a terminal state.
    pub const TRUNCATED: u32 = 1 << 7;
    /// The action came from the learned policy (not a scripted driver or recovery).
    pub const POLICY_ACTION: u32 = 1 << 8;
}

/// One control tick as the learner sees it; consecutive records form transitions.
#[repr(C)]
#[derive(Clone, Copy, ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::StepRecord/2")]
pub struct StepRecord {
    /// The frame this step observed.
    pub stamp: Stamp,
    /// The controller's step counter: contiguous per car, the unit of acknowledgement.
    pub step: u64,
    pub episode: u64,
    pub sensor_time_ns: u64,
    pub actor_version: u64,
    pub features: [f32; FEATURE_DIM],
    pub proprio: [f32; PROPRIO_DIM],
    /// Action taken at this step, in [-1, 1].
    pub action: [f32; ACTION_DIM],
    /// Reward of the transition that led into this step.
    pub reward: f32,
    /// [`step_flags`] bits.
    pub flags: u32,
    /// Index of the goal checkpoint at this step.
    pub checkpoint: u32,
}

impl fmt::Debug for StepRecord {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StepRecord")
            .field("stamp", &self.stamp)
            .field("step", &self.step)
            .field("episode", &self.episode)
            .field("action", &self.action)
            .field("reward", &self.reward)
            .field("flags", &self.flags)
            .finish_non_exhaustive()
    }
}

/// What a [`TelemetryEvent`] reports.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TelemetryKind {
    /// `index`: lap number from 1; `value`: lap time, s.
    LapCompleted = 1,
    /// `index`: collisions so far; `value`: peak horizontal acceleration, m/s^2.
    Collision = 2,
    /// `index`: the new [`DriveMode`] value.
    ModeChange = 3,
    /// `index`: the goal checkpoint reached.
    CheckpointReached = 4,
    /// The publisher ends its run; `index`: its last frame `seq`.
    RunEnded = 5,
    /// A new model was loaded; `index`: its version.
    ModelLoaded = 6,
    /// A model was refused; `text` says why.
    ModelRefused = 7,
    /// A device of the car failed: the car is braked until it is back. `index`: faults so
    /// far; `text`: which device and why.
    DeviceFault = 8,
    /// The car's devices are all back after a fault; `index`: faults so far.
    DeviceRecovered = 9,
    /// The e-stop latched: the car brakes and stays stopped. `index`: an [`EstopSource`]
    /// value; `text`: who and why.
    EstopLatched = 10,
    /// The e-stop was released on purpose. `index`: an [`EstopSource`] value.
    EstopReleased = 11,
    /// No fresh command for the command timeout: the failsafe brakes the car. `value`: s
    /// since the last command (vehicle time).
    FailsafeBrake = 12,
    /// Fresh commands again after a failsafe brake.
    FailsafeReleased = 13,
}

impl TelemetryKind {
    pub fn from_u32(v: u32) -> Option<TelemetryKind> {
        use TelemetryKind::*;
        [
            LapCompleted,
            Collision,
            ModeChange,
            CheckpointReached,
            RunEnded,
            ModelLoaded,
            ModelRefused,
            DeviceFault,
            DeviceRecovered,
            EstopLatched,
            EstopReleased,
            FailsafeBrake,
            FailsafeReleased,
        ]
        .into_iter()
        .find(|k| *k as u32 == v)
    }

    pub fn name(self) -> &'static str {
        match self {
            TelemetryKind::LapCompleted => "lap_completed",
            TelemetryKind::Collision => "collision",
            TelemetryKind::ModeChange => "mode_change",
            TelemetryKind::CheckpointReached => "checkpoint_reached",
            TelemetryKind::RunEnded => "run_ended",
            TelemetryKind::ModelLoaded => "model_loaded",
            TelemetryKind::ModelRefused => "model_refused",
            TelemetryKind::DeviceFault => "device_fault",
            TelemetryKind::DeviceRecovered => "device_recovered",
            TelemetryKind::EstopLatched => "estop_latched",
            TelemetryKind::EstopReleased => "estop_released",
            TelemetryKind::FailsafeBrake => "failsafe_brake",
            TelemetryKind::FailsafeReleased => "failsafe_released",
        }
    }
}

/// The UTF-8 text in the first `len` bytes of `buf` (what is valid of it).
fn read_text(buf: &[u8], len: u32) -> &str {
    let len = (len as usize).min(buf.len());
    match std::str::from_utf8(&buf[..len]) {
        Ok(s) => s,
        Err(e) => std::str::from_utf8(&buf[..e.valid_up_to()]).unwrap_or_default(),
    }
}

/// Stores `text` in `buf`, cut to fit at a character boundary; returns the length.
fn write_text(buf: &mut [u8], text: &str) -> u32 {
    let mut end = text.len().min(buf.len());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    buf[..end].copy_from_slice(&text.as_bytes()[..end]);
    end as u32
}

/// Bytes of free text a telemetry event can carry.
pub const TELEMETRY_TEXT: usize = 96;

/// Something worth knowing happened: laps, collisions, mode changes.
#[repr(C)]
#[derive(Clone, Copy, ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::TelemetryEvent/2")]
pub struct TelemetryEvent {
    pub stamp: Stamp,
    pub sensor_time_ns: u64,
    /// A [`TelemetryKind`] value.
    pub kind: u32,
    pub text_len: u32,
    pub index: i64,
    pub value: f64,
    pub text: [u8; TELEMETRY_TEXT],
}

impl TelemetryEvent {
    pub fn telemetry_kind(&self) -> Option<TelemetryKind> {
        TelemetryKind::from_u32(self.kind)
    }

    /// The text, cut at a character boundary if it was too long.
    pub fn text(&self) -> &str {
        read_text(&self.text, self.text_len)
    }

    /// Stores `text`, cut to fit at a character boundary.
    pub fn set_text(&mut self, text: &str) {
        self.text_len = write_text(&mut self.text, text);
    }
}

impl fmt::Debug for TelemetryEvent {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TelemetryEvent")
            .field("stamp", &self.stamp)
            .field("kind", &self.telemetry_kind())
            .field("index", &self.index)
            .field("value", &self.value)
            .field("text", &self.text())
            .finish()
    }
}

/// Who asked for an e-stop or its release.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstopSource {
    /// `fastrlap estop` on the car's machine.
    Command = 1,
    /// The gamepad's e-stop button.
    Pad = 2,
    /// The keyboard in `fastrlap teleop --keyboard`.
    Keyboard = 3,
    /// The trainer's machine, over zenoh, signed (relayed by the uplink).
    Trainer = 4,
    /// The sensors service itself: a latch it found from before its start.
    Sensors = 5,
}

impl EstopSource {
    pub fn from_u32(v: u32) -> Option<EstopSource> {
        use EstopSource::*;
        [Command, Pad, Keyboard, Trainer, Sensors]
            .into_iter()
            .find(|s| *s as u32 == v)
    }

    pub fn name(self) -> &'static str {
        match self {
            EstopSource::Command => "fastrlap estop",
            EstopSource::Pad => "gamepad",
            EstopSource::Keyboard => "keyboard",
            EstopSource::Trainer => "trainer",
            EstopSource::Sensors => "sensors",
        }
    }
}

/// Bytes of free text an e-stop request can carry.
pub const ESTOP_TEXT: usize = 64;

/// Latch or release the e-stop. The sensors service holds the latch: it brakes, refuses
/// motion commands and says so in every state until a release arrives.
#[repr(C)]
#[derive(Clone, Copy, ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::EstopRequest/1")]
pub struct EstopRequest {
    pub stamp: Stamp,
    /// 1 latches, 0 releases.
    pub latch: u32,
    /// An [`EstopSource`] value.
    pub source: u32,
    pub text_len: u32,
    pub text: [u8; ESTOP_TEXT],
}

impl EstopRequest {
    /// A request to latch (`latch`) or release, from `source`, saying `why`.
    pub fn new(latch: bool, source: EstopSource, why: &str) -> EstopRequest {
        let mut r = EstopRequest {
            stamp: Stamp::default(),
            latch: u32::from(latch),
            source: source as u32,
            text_len: 0,
            text: [0; ESTOP_TEXT],
        };
        r.set_text(why);
        r
    }

    pub fn estop_source(&self) -> Option<EstopSource> {
        EstopSource::from_u32(self.source)
    }

    /// Why, in a few words, cut at a character boundary if it was too long.
    pub fn text(&self) -> &str {
        read_text(&self.text, self.text_len)
    }

    pub fn set_text(&mut self, text: &str) {
        self.text_len = write_text(&mut self.text, text);
    }
}

impl fmt::Debug for EstopRequest {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("EstopRequest")
            .field("stamp", &self.stamp)
            .field("latch", &self.latch)
            .field("source", &self.estop_source())
            .field("text", &self.text())
            .finish()
    }
}

/// Ground truth from the simulator, once per frame (same `seq`): for metrics and pictures,
/// never for the learner.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::SimTruth/2")]
pub struct SimTruth {
    pub stamp: Stamp,
    pub sim_time_ns: u64,
    /// True pose x, y (m), yaw (rad) in the world frame.
    pub pose: [f64; 3],
    /// True velocity, world frame, m/s.
    pub velocity: [f64; 2],
    /// Progress along the route since the start, m (backwards subtracts).
    pub progress_m: f64,
    pub distance_m: f64,
    /// Time of the last completed lap, s (0 before the first).
    pub last_lap_s: f64,
    pub laps: u32,
    pub collisions: u32,
}

/// The trainer's progress with this car, relayed from zenoh by the uplink: what a
/// lockstep simulation waits on to keep a fixed number of updates per control step.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::TrainerProgress/2")]
pub struct TrainerProgress {
    pub stamp: Stamp,
    pub updates: u64,
    pub actor_version: u64,
    /// Steps of this car the trainer has stored (every step below this count).
    pub steps_through: u64,
    /// 1 when the trainer has done every update it owes for the steps it has but the last
    /// few (`fastrlap_link::wire::PACED_LEAD_STEPS`).
    pub caught_up: u32,
    pub _pad: u32,
}

/// Bytes of a model path in a [`ModelUpdate`].
pub const MODEL_PATH: usize = 256;

/// A verified model file is ready to load.
#[repr(C)]
#[derive(Clone, Copy, ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::ModelUpdate/2")]
pub struct ModelUpdate {
    pub stamp: Stamp,
    pub version: u64,
    pub sha256: [u8; 32],
    pub path_len: u32,
    pub path: [u8; MODEL_PATH],
}

impl ModelUpdate {
    /// The model file's path.
    pub fn path(&self) -> String {
        let len = (self.path_len as usize).min(MODEL_PATH);
        String::from_utf8_lossy(&self.path[..len]).into_owned()
    }

    /// Stores `path`; `false` (and nothing stored) if it does not fit.
    pub fn set_path(&mut self, path: &str) -> bool {
        if path.len() > MODEL_PATH {
            return false;
        }
        self.path[..path.len()].copy_from_slice(path.as_bytes());
        self.path_len = path.len() as u32;
        true
    }
}

impl fmt::Debug for ModelUpdate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ModelUpdate")
            .field("stamp", &self.stamp)
            .field("version", &self.version)
            .field("path", &self.path())
            .finish()
    }
}

/// Bytes of a status line or an error in a [`Heartbeat`].
pub const HEALTH_TEXT: usize = 120;

/// An onboard service is alive: published a few times a second from its own loop, so that
/// `fastrlap status` tells a working service from a stuck or a dead one.
#[repr(C)]
#[derive(Clone, Copy, ZeroCopySend, PlacementDefault)]
#[type_name("fastrlap::Heartbeat/1")]
pub struct Heartbeat {
    pub stamp: Stamp,
    /// An `OnboardService` value (`fastrlap_core::health`).
    pub service: u32,
    pub pid: u32,
    /// 1 once the service is ready (inputs open, models loaded).
    pub ready: u32,
    /// Errors since the service started.
    pub errors: u32,
    /// Work done per second (frames, features, commands, steps or messages).
    pub rate_hz: f64,
    /// How long ago the service last did its work, ms (a stuck input shows here).
    pub idle_ms: u64,
    /// The model it runs (the encoder's, the controller's actor), 0 if none.
    pub model_version: u64,
    /// CLOCK_MONOTONIC of the last error, ns; 0 if none.
    pub last_error_ns: u64,
    pub status_len: u32,
    pub error_len: u32,
    pub status: [u8; HEALTH_TEXT],
    pub last_error: [u8; HEALTH_TEXT],
}

impl Heartbeat {
    pub fn status(&self) -> &str {
        read_text(&self.status, self.status_len)
    }

    pub fn set_status(&mut self, text: &str) {
        self.status_len = write_text(&mut self.status, text);
    }

    pub fn last_error(&self) -> &str {
        read_text(&self.last_error, self.error_len)
    }

    pub fn set_last_error(&mut self, text: &str) {
        self.error_len = write_text(&mut self.last_error, text);
    }
}

impl fmt::Debug for Heartbeat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Heartbeat")
            .field("stamp", &self.stamp)
            .field("service", &self.service)
            .field("pid", &self.pid)
            .field("ready", &self.ready)
            .field("rate_hz", &self.rate_hz)
            .field("status", &self.status())
            .field("last_error", &self.last_error())
            .finish()
    }
}
