//! The layout of recordings (MCAP): channel names and the JSON records of the bus messages
//! that have no Foxglove schema of their own. The recorder writes these; metrics, demo
//! extraction and tests read them back.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use bytes::BufMut;
use foxglove::messages::{PoseInFrame, Quaternion, RawImage, Timestamp, Vector3};
use foxglove::{Channel, Context, Encode, Schema};
use serde::{Deserialize, Serialize};

use crate::messages::{Command, SimTruth, TelemetryEvent, VehicleState};

/// MCAP channel (topic) of `name` for `car`, e.g. `/fastrlap/sim/camera`.
pub fn channel(car: &str, name: &str) -> String {
    format!("/fastrlap/{car}/{name}")
}

/// Channel names, after `/fastrlap/<car>/`.
pub mod channels {
    /// foxglove.RawImage, rgb8.
    pub const CAMERA: &str = "camera";
    /// foxglove.PoseInFrame in frame `odom`: the car's pose estimate.
    pub const POSE: &str = "pose";
    /// [`super::StateRecord`] as JSON.
    pub const STATE: &str = "state";
    /// [`super::CommandRecord`] as JSON.
    pub const COMMAND: &str = "command";
    /// [`super::TelemetryRecord`] as JSON.
    pub const TELEMETRY: &str = "telemetry";
    /// [`super::TruthRecord`] as JSON (simulator only).
    pub const TRUTH: &str = "truth";
    /// foxglove.PoseInFrame in frame `world`: the simulator's true pose.
    pub const TRUTH_POSE: &str = "truth_pose";
}

/// A record stored as JSON, with its JSON Schema for Foxglove.
pub trait JsonRecord: Serialize + for<'de> Deserialize<'de> {
    const SCHEMA_NAME: &'static str;
    const SCHEMA: &'static str;
}

const NS: f64 = 1e-9;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateRecord {
    pub seq: u64,
    pub capture_ns: u64,
    /// The sensors' publisher instance (see `Stamp::instance`): a new one is a restart.
    #[serde(default)]
    pub instance: u64,
    pub sensor_time_s: f64,
    pub accel: [f32; 3],
    pub accel_peak_horizontal: f32,
    pub gyro: [f32; 3],
    pub velocity: [f32; 3],
    pub pose: [f32; 3],
    pub wheel_speed: f32,
    /// The e-stop was latched (see `VehicleState::estop`).
    #[serde(default)]
    pub estop: bool,
}

impl From<&VehicleState> for StateRecord {
    fn from(s: &VehicleState) -> Self {
        StateRecord {
            seq: s.stamp.seq,
            capture_ns: s.stamp.capture_ns,
            instance: s.stamp.instance,
            sensor_time_s: s.sensor_time_ns as f64 * NS,
            accel: s.accel,
            accel_peak_horizontal: s.accel_peak_horizontal,
            gyro: s.gyro,
            velocity: s.velocity,
            pose: s.pose,
            wheel_speed: s.wheel_speed,
            estop: s.estop != 0,
        }
    }
}

impl JsonRecord for StateRecord {
    const SCHEMA_NAME: &'static str = "fastrlap.VehicleState";
    const SCHEMA: &'static str = concat!(
        r#"{"type":"object","title":"fastrlap.VehicleState","properties":{"#,
        r#""seq":{"type":"integer"},"capture_ns":{"type":"integer"},"instance":{"type":"integer"},"#,
        r#""sensor_time_s":{"type":"number"},"#,
        r#""accel":{"type":"array","items":{"type":"number"},"minItems":3,"maxItems":3},"#,
        r#""accel_peak_horizontal":{"type":"number"},"#,
        r#""gyro":{"type":"array","items":{"type":"number"},"minItems":3,"maxItems":3},"#,
        r#""velocity":{"type":"array","items":{"type":"number"},"minItems":3,"maxItems":3},"#,
        r#""pose":{"type":"array","items":{"type":"number"},"minItems":3,"maxItems":3},"#,
        r#""wheel_speed":{"type":"number"},"estop":{"type":"boolean"}}}"#
    );
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CommandRecord {
    pub seq: u64,
    pub capture_ns: u64,
    pub answers_seq: u64,
    pub answers_capture_ns: u64,
    pub speed: f32,
    pub steering: f32,
    pub mode: String,
}

impl From<&Command> for CommandRecord {
    fn from(c: &Command) -> Self {
        CommandRecord {
            seq: c.stamp.seq,
            capture_ns: c.stamp.capture_ns,
            answers_seq: c.answers.seq,
            answers_capture_ns: c.answers.capture_ns,
            speed: c.speed,
            steering: c.steering,
            mode: c
                .drive_mode()
                .map_or_else(|| format!("unknown({})", c.mode), |m| m.name().to_string()),
        }
    }
}

impl JsonRecord for CommandRecord {
    const SCHEMA_NAME: &'static str = "fastrlap.Command";
    const SCHEMA: &'static str = concat!(
        r#"{"type":"object","title":"fastrlap.Command","properties":{"#,
        r#""seq":{"type":"integer"},"capture_ns":{"type":"integer"},"#,
        r#""answers_seq":{"type":"integer"},"answers_capture_ns":{"type":"integer"},"#,
        r#""speed":{"type":"number"},"steering":{"type":"number"},"mode":{"type":"string"}}}"#
    );
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TelemetryRecord {
    pub seq: u64,
    pub capture_ns: u64,
    pub sensor_time_s: f64,
    pub kind: String,
    pub index: i64,
    pub value: f64,
    pub text: String,
}

impl From<&TelemetryEvent> for TelemetryRecord {
    fn from(t: &TelemetryEvent) -> Self {
        TelemetryRecord {
            seq: t.stamp.seq,
            capture_ns: t.stamp.capture_ns,
            sensor_time_s: t.sensor_time_ns as f64 * NS,
            kind: t
                .telemetry_kind()
                .map_or_else(|| format!("unknown({})", t.kind), |k| k.name().to_string()),
            index: t.index,
            value: t.value,
            text: t.text().to_string(),
        }
    }
}

impl JsonRecord for TelemetryRecord {
    const SCHEMA_NAME: &'static str = "fastrlap.TelemetryEvent";
    const SCHEMA: &'static str = concat!(
        r#"{"type":"object","title":"fastrlap.TelemetryEvent","properties":{"#,
        r#""seq":{"type":"integer"},"capture_ns":{"type":"integer"},"#,
        r#""sensor_time_s":{"type":"number"},"kind":{"type":"string"},"#,
        r#""index":{"type":"integer"},"value":{"type":"number"},"text":{"type":"string"}}}"#
    );
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthRecord {
    pub seq: u64,
    pub capture_ns: u64,
    /// The sensors' publisher instance (see `Stamp::instance`): a new one is a restart.
    #[serde(default)]
    pub instance: u64,
    pub sim_time_s: f64,
    pub pose: [f64; 3],
    pub velocity: [f64; 2],
    pub progress_m: f64,
    pub distance_m: f64,
    pub last_lap_s: f64,
    pub laps: u32,
    pub collisions: u32,
}

impl From<&SimTruth> for TruthRecord {
    fn from(t: &SimTruth) -> Self {
        TruthRecord {
            seq: t.stamp.seq,
            capture_ns: t.stamp.capture_ns,
            instance: t.stamp.instance,
            sim_time_s: t.sim_time_ns as f64 * NS,
            pose: t.pose,
            velocity: t.velocity,
            progress_m: t.progress_m,
            distance_m: t.distance_m,
            last_lap_s: t.last_lap_s,
            laps: t.laps,
            collisions: t.collisions,
        }
    }
}

impl JsonRecord for TruthRecord {
    const SCHEMA_NAME: &'static str = "fastrlap.SimTruth";
    const SCHEMA: &'static str = concat!(
        r#"{"type":"object","title":"fastrlap.SimTruth","properties":{"#,
        r#""seq":{"type":"integer"},"capture_ns":{"type":"integer"},"instance":{"type":"integer"},"#,
        r#""sim_time_s":{"type":"number"},"#,
        r#""pose":{"type":"array","items":{"type":"number"},"minItems":3,"maxItems":3},"#,
        r#""velocity":{"type":"array","items":{"type":"number"},"minItems":2,"maxItems":2},"#,
        r#""progress_m":{"type":"number"},"distance_m":{"type":"number"},"#,
        r#""last_lap_s":{"type":"number"},"laps":{"type":"integer"},"#,
        r#""collisions":{"type":"integer"}}}"#
    );
}

/// Why a recording could not be read.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("cannot read recording {path}: {error}")]
    Io {
        path: std::path::PathBuf,
        error: std::io::Error,
    },
    #[error("recording {path}: {message}")]
    Invalid {
        path: std::path::PathBuf,
        message: String,
    },
}

/// A camera frame as recorded.
#[derive(Debug, Clone)]
pub struct RecordedFrame {
    pub capture_ns: u64,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// Everything of one car in a recording, in log-time order per channel.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    pub car: String,
    /// Camera frames recorded (with their pixels only if asked for).
    pub camera_frames: usize,
    pub frames: Vec<RecordedFrame>,
    pub states: Vec<StateRecord>,
    pub commands: Vec<CommandRecord>,
    pub telemetry: Vec<TelemetryRecord>,
    pub truth: Vec<TruthRecord>,
    /// Where the file ends in the middle of a record (a recorder killed mid-write), in
    /// bytes: what is read is what was complete before it. Only [`Recording::salvage`]
    /// reads such a file.
    pub cut_at: Option<u64>,
}

impl Recording {
    /// Reads the recording of `car` (the only car in the file if `None`) from `path`;
    /// with `images`, the camera frames' pixels too.
    pub fn read(
        path: &std::path::Path,
        car: Option<&str>,
        images: bool,
    ) -> Result<Recording, RecordingError> {
        Recording::load(path, car, images, false)
    }

    /// Reads what a recorder killed mid-write left in `path`, as [`Recording::read`] does a
    /// whole file: every message complete before the file ends (those of a chunk cut off
    /// are lost with it); `cut_at` says where it ended.
    pub fn salvage(
        path: &std::path::Path,
        car: Option<&str>,
        images: bool,
    ) -> Result<Recording, RecordingError> {
        Recording::load(path, car, images, true)
    }

    fn load(
        path: &std::path::Path,
        car: Option<&str>,
        images: bool,
        salvage: bool,
    ) -> Result<Recording, RecordingError> {
        let bytes = std::fs::read(path).map_err(|error| RecordingError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        Recording::parse_from(&bytes, path, car, images, salvage)
    }

    /// Reads the recording of `car` from the bytes of an MCAP file; `path` only names it in
    /// errors.
    pub fn parse(
        bytes: &[u8],
        path: &std::path::Path,
        car: Option<&str>,
        images: bool,
    ) -> Result<Recording, RecordingError> {
        Recording::parse_from(bytes, path, car, images, false)
    }

    fn parse_from(
        bytes: &[u8],
        path: &std::path::Path,
        car: Option<&str>,
        images: bool,
        salvage: bool,
    ) -> Result<Recording, RecordingError> {
        let invalid = |message: String| RecordingError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        let car = match car {
            Some(c) => c.to_string(),
            None => {
                let mut cars = std::collections::BTreeSet::new();
                for_each_message(bytes, salvage, |topic, _, _| {
                    if let Some(rest) = topic.strip_prefix("/fastrlap/")
                        && let Some((car, _)) = rest.split_once('/')
                    {
                        cars.insert(car.to_string());
                    }
                    Ok(())
                })
                .map_err(invalid)?;
                match cars.len() {
                    1 => cars.into_iter().next().unwrap_or_default(),
                    0 => return Err(invalid("it holds no fastrlap channels".into())),
                    _ => {
                        return Err(invalid(format!(
                            "it holds several cars ({}); name one",
                            cars.into_iter().collect::<Vec<_>>().join(", ")
                        )));
                    }
                }
            }
        };
        let mut rec = Recording {
            car: car.clone(),
            ..Recording::default()
        };
        let topic = |name: &str| channel(&car, name);
        let (camera, state, command, telemetry, truth) = (
            topic(channels::CAMERA),
            topic(channels::STATE),
            topic(channels::COMMAND),
            topic(channels::TELEMETRY),
            topic(channels::TRUTH),
        );
        fn json<T: JsonRecord>(data: &[u8], what: &str) -> Result<T, String> {
            serde_json::from_slice(data).map_err(|e| format!("a {what} record is malformed: {e}"))
        }
        rec.cut_at = for_each_message(bytes, salvage, |t, log_time, data| {
            if t == camera {
                rec.camera_frames += 1;
                if images {
                    rec.frames.push(
                        decode_raw_image(data, log_time)
                            .map_err(|e| format!("a camera frame is malformed: {e}"))?,
                    );
                }
            } else if t == state {
                rec.states.push(json(data, "state")?);
            } else if t == command {
                rec.commands.push(json(data, "command")?);
            } else if t == telemetry {
                rec.telemetry.push(json(data, "telemetry")?);
            } else if t == truth {
                rec.truth.push(json(data, "truth")?);
            }
            Ok(())
        })
        .map_err(invalid)?;
        Ok(rec)
    }
}

fn decode_raw_image(data: &[u8], capture_ns: u64) -> Result<RecordedFrame, String> {
    use foxglove::Decode;
    let image = foxglove::messages::RawImage::decode(data).map_err(|e| e.to_string())?;
    if image.encoding != "rgb8"
        || image.data.len() != image.width as usize * image.height as usize * 3
    {
        return Err(format!(
            "{} bytes of {} pixels for {}x{} (expected rgb8)",
            image.data.len(),
            image.encoding,
            image.width,
            image.height
        ));
    }
    Ok(RecordedFrame {
        capture_ns,
        width: image.width,
        height: image.height,
        rgb: image.data.to_vec(),
    })
}

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
#[error("recording {}: {detail}", path.display())]
pub struct WriteError {
    pub path: PathBuf,
    pub detail: String,
}

/// A record encoded as JSON under its JSON Schema.
pub struct Json<T>(pub T);

impl<T: JsonRecord> Encode for Json<T> {
    type Error = serde_json::Error;

    fn get_schema() -> Option<Schema> {
        Some(Schema::new(
            T::SCHEMA_NAME,
            "jsonschema",
            T::SCHEMA.as_bytes(),
        ))
    }

    fn get_message_encoding() -> String {
        "json".to_string()
    }

    fn encode(&self, buf: &mut impl BufMut) -> Result<(), Self::Error> {
        serde_json::to_writer(buf.writer(), &self.0)
    }
}

/// The most a record of a recording, or a chunk of them once decompressed, may take. mcap
/// takes a length read from the file on trust and allocates it before reading, so a corrupt
/// one would abort the process; the recorder's chunks close near 1 MiB (mcap's default).
pub const MAX_RECORD_BYTES: usize = 64 << 20;

/// Calls `visit` with the topic, log time and data of each message of an MCAP file, in file
/// order. Only the records it needs (channels and messages, in chunks or not) are parsed:
/// mcap's parser of some others panics on a corrupt one (an attachment shorter than its
/// header, found by fuzzing). With `salvage`, a file that ends in the middle of a record is
/// read up to there, and the offset where it ends returned; without, it is refused.
fn for_each_message(
    bytes: &[u8],
    salvage: bool,
    mut visit: impl FnMut(&str, u64, &[u8]) -> Result<(), String>,
) -> Result<Option<u64>, String> {
    use mcap::records::{Record, op};
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let unreadable = |e: mcap::McapError| format!("not a readable MCAP file: {e}");
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default().with_record_length_limit(MAX_RECORD_BYTES),
    );
    let mut topics = std::collections::HashMap::new();
    let mut rest = bytes;
    while let Some(event) = reader.next_event() {
        let event = match event {
            // Every byte given, and the reader wanted a record's rest: the file was cut.
            Err(_) if salvage && rest.is_empty() => return Ok(Some(bytes.len() as u64)),
            event => event.map_err(unreadable)?,
        };
        match event {
            LinearReadEvent::ReadRequest(_) if salvage && rest.is_empty() => {
                return Ok(Some(bytes.len() as u64));
            }
            LinearReadEvent::ReadRequest(need) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            LinearReadEvent::Record { opcode, data }
                if opcode == op::CHANNEL || opcode == op::MESSAGE =>
            {
                match mcap::parse_record(opcode, data).map_err(unreadable)? {
                    Record::Channel(channel) => {
                        topics.insert(channel.id, channel.topic);
                    }
                    Record::Message { header, data } => {
                        let topic = topics.get(&header.channel_id).ok_or_else(|| {
                            format!(
                                "message {} is on channel {}, which no record before it declares",
                                header.sequence, header.channel_id
                            )
                        })?;
                        visit(topic, header.log_time, &data)?;
                    }
                    _ => {}
                }
            }
            LinearReadEvent::Record { .. } => {}
        }
    }
    Ok(None)
}

/// Foxglove's timestamp of a CLOCK_MONOTONIC (or any) time in ns.
pub fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

/// A planar pose (x, y, yaw) in `frame`.
pub fn pose(capture_ns: u64, frame: &str, x: f64, y: f64, yaw: f64) -> PoseInFrame {
    PoseInFrame {
        timestamp: Some(timestamp(capture_ns)),
        frame_id: frame.to_string(),
        pose: Some(foxglove::messages::Pose {
            position: Some(Vector3 { x, y, z: 0.0 }),
            orientation: Some(Quaternion {
                x: 0.0,
                y: 0.0,
                z: (yaw / 2.0).sin(),
                w: (yaw / 2.0).cos(),
            }),
        }),
    }
}

/// An MCAP file in the recording layout (this module's channels and records): one car's channels
/// with Foxglove schemas, each record logged at its capture time. The recorder writes the
/// bus through it; the prior dataset generator writes its drives the same way.
pub struct McapLog {
    /// Owns the channels: they close when it goes.
    _context: Arc<Context>,
    writer: foxglove::McapWriterHandle<BufWriter<File>>,
    camera: Channel<RawImage>,
    pose: Channel<PoseInFrame>,
    state: Channel<Json<StateRecord>>,
    command: Channel<Json<CommandRecord>>,
    telemetry: Channel<Json<TelemetryRecord>>,
    truth: Channel<Json<TruthRecord>>,
    truth_pose: Channel<PoseInFrame>,
    path: std::path::PathBuf,
}

impl McapLog {
    pub fn create(path: &Path, car: &str) -> Result<McapLog, WriteError> {
        let fail = |detail: String| WriteError {
            path: path.to_path_buf(),
            detail,
        };
        let file = File::create(path).map_err(|e| fail(format!("cannot create it: {e}")))?;
        let ctx: Arc<Context> = Context::new();
        let writer = ctx
            .mcap_writer()
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| fail(format!("cannot start an MCAP file: {e}")))?;
        let topic = |name: &str| channel(car, name);
        Ok(McapLog {
            _context: ctx.clone(),
            writer,
            camera: ctx.channel_builder(topic(channels::CAMERA)).build(),
            pose: ctx.channel_builder(topic(channels::POSE)).build(),
            state: ctx.channel_builder(topic(channels::STATE)).build(),
            command: ctx.channel_builder(topic(channels::COMMAND)).build(),
            telemetry: ctx.channel_builder(topic(channels::TELEMETRY)).build(),
            truth: ctx.channel_builder(topic(channels::TRUTH)).build(),
            truth_pose: ctx.channel_builder(topic(channels::TRUTH_POSE)).build(),
            path: path.to_path_buf(),
        })
    }

    /// An rgb8 frame.
    pub fn camera(&self, capture_ns: u64, width: u32, height: u32, rgb: &[u8]) {
        self.camera.log_with_time(
            &RawImage {
                timestamp: Some(timestamp(capture_ns)),
                frame_id: "camera".to_string(),
                width,
                height,
                encoding: "rgb8".to_string(),
                step: width * 3,
                data: bytes::Bytes::copy_from_slice(rgb),
            },
            capture_ns,
        );
    }

    /// The state, and its pose estimate as a pose in frame `odom`.
    pub fn state(&self, state: StateRecord) {
        let t = state.capture_ns;
        let [x, y, yaw] = state.pose.map(f64::from);
        self.state.log_with_time(&Json(state), t);
        self.pose.log_with_time(&pose(t, "odom", x, y, yaw), t);
    }

    pub fn command(&self, command: CommandRecord) {
        let t = command.capture_ns;
        self.command.log_with_time(&Json(command), t);
    }

    pub fn telemetry(&self, event: TelemetryRecord) {
        let t = event.capture_ns;
        self.telemetry.log_with_time(&Json(event), t);
    }

    /// The ground truth, and its pose in frame `world`.
    pub fn truth(&self, truth: TruthRecord) {
        let t = truth.capture_ns;
        let [x, y, yaw] = truth.pose;
        self.truth.log_with_time(&Json(truth), t);
        self.truth_pose
            .log_with_time(&pose(t, "world", x, y, yaw), t);
    }

    /// Writes the summary and footer: without them readers that need the index refuse
    /// the file.
    pub fn close(self) -> Result<(), WriteError> {
        self.writer.close().map_err(|e| WriteError {
            path: self.path.clone(),
            detail: format!("cannot finish it: {e}"),
        })?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The schema names exactly the fields the record serialises.
    fn check<T: JsonRecord>(value: &T) {
        let schema: serde_json::Value = serde_json::from_str(T::SCHEMA).expect("schema is JSON");
        let mut props: Vec<&String> = schema["properties"]
            .as_object()
            .expect("properties")
            .keys()
            .collect();
        let json = serde_json::to_value(value).expect("serialises");
        let mut fields: Vec<&String> = json.as_object().expect("object").keys().collect();
        props.sort();
        fields.sort();
        assert_eq!(props, fields, "{}", T::SCHEMA_NAME);
        let back: T = serde_json::from_value(json.clone()).expect("reads back");
        assert_eq!(serde_json::to_value(&back).expect("serialises"), json);
    }

    /// Records 8 bytes after `at`: opcode (1 byte), length (u64), content; the offset of
    /// the first of `opcode`.
    fn find_record(bytes: &[u8], mut at: usize, opcode: u8) -> usize {
        while bytes[at] != opcode {
            let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().expect("8 bytes"));
            at += 9 + len as usize;
        }
        at
    }

    /// Lengths read from a corrupt file are refused before they are allocated (the
    /// recording fuzz target found a chunk whose records claimed 1.3e18 bytes): a chunk
    /// that claims 2^60 bytes once decompressed, and a record in a chunk that claims 2^60.
    #[test]
    fn lengths_too_large_are_refused() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = dir.path().join("demo.mcap");
        let log = McapLog::create(&path, "car0").expect("recording created");
        log.camera(0, 8, 6, &[9; 8 * 6 * 3]);
        log.state(StateRecord::from(&VehicleState::default()));
        log.close().expect("recording closed");
        let mut bytes = std::fs::read(&path).expect("recording read");
        assert!(Recording::parse(&bytes, &path, None, true).is_ok());
        // A chunk (opcode 6) starts with two times, then its uncompressed size.
        let chunk = find_record(&bytes, 8, 6);
        bytes[chunk + 25..chunk + 33].copy_from_slice(&(1u64 << 60).to_le_bytes());
        let error = Recording::parse(&bytes, &path, None, true)
            .expect_err("a corrupt chunk size")
            .to_string();
        assert!(error.contains("not a readable MCAP file"), "{error}");

        let mut file = std::io::Cursor::new(Vec::new());
        let mut writer = mcap::WriteOptions::new()
            .compression(None)
            .create(&mut file)
            .expect("writer");
        let topic = channel("car0", channels::STATE);
        let id = writer
            .add_channel(0, &topic, "json", &Default::default())
            .expect("channel");
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: 0,
            log_time: 0,
            publish_time: 0,
        };
        writer
            .write_to_known_channel(&header, b"{}")
            .expect("message");
        writer.finish().expect("finished");
        drop(writer);
        let mut bytes = file.into_inner();
        // After the chunk's times, size, CRC, compression (empty) and records' length: its
        // first record.
        let first = find_record(&bytes, 8, 6) + 9 + 8 + 8 + 8 + 4 + 4 + 8;
        bytes[first + 1..first + 9].copy_from_slice(&(1u64 << 60).to_le_bytes());
        let error = Recording::parse(&bytes, &path, Some("car0"), true)
            .expect_err("a corrupt record length")
            .to_string();
        assert!(error.contains("1152921504606846976"), "{error}");
    }

    /// A corrupt record the reader has no use for is skipped, not parsed: mcap's parser
    /// panics on an attachment shorter than its header (found by the recording fuzz target).
    #[test]
    fn a_short_attachment_is_not_parsed() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = dir.path().join("demo.mcap");
        let log = McapLog::create(&path, "car0").expect("recording created");
        log.state(StateRecord::from(&VehicleState::default()));
        log.close().expect("recording closed");
        let bytes = std::fs::read(&path).expect("recording read");
        // Two times, an empty name and media type, a data length: 32 bytes, no room for the
        // CRC after them.
        let mut attachment = vec![0x09];
        attachment.extend_from_slice(&32u64.to_le_bytes());
        attachment.extend_from_slice(&[0; 32]);
        let header_len = u64::from_le_bytes(bytes[9..17].try_into().expect("8 bytes"));
        let after_header = 8 + 9 + header_len as usize;
        let corrupt = [&bytes[..after_header], &attachment, &bytes[after_header..]].concat();
        let recording = Recording::parse(&corrupt, &path, None, false).expect("read past it");
        assert_eq!(recording.states.len(), 1);
    }

    /// A recorder killed mid-write leaves a file without its end: the reader refuses it,
    /// the salvage reads every chunk complete before the cut.
    #[test]
    fn a_file_cut_off_is_salvaged_up_to_the_cut() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = dir.path().join("practice.mcap");
        let log = McapLog::create(&path, "car0").expect("recording created");
        log.state(StateRecord::from(&VehicleState::default()));
        log.close().expect("recording closed");
        let whole = std::fs::read(&path).expect("recording read");
        // The data section ends where the summary's first record (a schema, opcode 3) or
        // the data end record (opcode 15) starts.
        let data_end = find_record(&whole, 8, 15);
        // In the middle of the chunk, which goes with it; after it; in the footer.
        let chunk = find_record(&whole, 8, 6);
        for (cut, states) in [(chunk + 60, 0), (data_end, 1), (whole.len() - 1, 1)] {
            std::fs::write(&path, &whole[..cut]).expect("cut");
            let error = Recording::read(&path, None, false).expect_err("cut off");
            assert!(
                error.to_string().contains("not a readable MCAP file"),
                "{error}"
            );
            let salvaged = Recording::salvage(&path, Some("car0"), false).expect("salvaged");
            assert_eq!(salvaged.states.len(), states, "cut at {cut}");
            assert_eq!(salvaged.cut_at, Some(cut as u64));
        }
        std::fs::write(&path, &whole).expect("whole");
        let read = Recording::salvage(&path, None, false).expect("whole file");
        assert_eq!((read.states.len(), read.cut_at), (1, None));
    }

    #[test]
    fn schemas_match_records() {
        check(&StateRecord::from(&VehicleState::default()));
        check(&CommandRecord::from(&Command::default()));
        check(&TruthRecord::from(&SimTruth::default()));
        let mut t = TelemetryEvent {
            stamp: Default::default(),
            sensor_time_ns: 0,
            kind: 1,
            text_len: 0,
            index: 1,
            value: 2.0,
            text: [0; crate::messages::TELEMETRY_TEXT],
        };
        t.set_text("héllo");
        assert_eq!(t.text(), "héllo");
        check(&TelemetryRecord::from(&t));
    }
}
