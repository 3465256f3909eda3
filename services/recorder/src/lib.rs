//! fastrlap-recorder: subscribes every topic of a car and writes an MCAP file with Foxglove
//! schemas (camera as RawImage, poses as PoseInFrame, the rest as JSON with a JSON Schema),
//! so that any run opens in Foxglove and can be read back by the metrics and the trainer.
//! Each record's log time is its capture timestamp.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use bytes::BufMut;
use fastrlap_core::bus::{Bus, BusSubscriber, GapCounter, Topic, Wake, wait};
use fastrlap_core::messages::{CameraFrame, Command, SimTruth, TelemetryEvent, VehicleState};
use fastrlap_core::recording::{
    CommandRecord, JsonRecord, StateRecord, TelemetryRecord, TruthRecord, channel, channels,
};
use foxglove::messages::{PoseInFrame, Quaternion, RawImage, Timestamp, Vector3};
use foxglove::{Channel, Context, Encode, Schema};

/// A record encoded as JSON under its JSON Schema.
struct Json<T>(T);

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

/// What a recording holds, per topic.
#[derive(Debug, Clone, Default)]
pub struct Stats {
    pub camera: GapCounter,
    pub state: GapCounter,
    pub command: GapCounter,
    pub telemetry: GapCounter,
    pub truth: GapCounter,
}

impl Stats {
    fn dropped(&self) -> u64 {
        [
            &self.camera,
            &self.state,
            &self.command,
            &self.telemetry,
            &self.truth,
        ]
        .iter()
        .map(|g| g.dropped)
        .sum()
    }
}

fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

fn pose(capture_ns: u64, frame: &str, x: f64, y: f64, yaw: f64) -> PoseInFrame {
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

/// An MCAP file in the recording layout (`fastrlap_core::recording`): one car's channels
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
    pub fn create(path: &Path, car: &str) -> Result<McapLog> {
        let file =
            File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        let ctx: Arc<Context> = Context::new();
        let writer = ctx
            .mcap_writer()
            .create(BufWriter::with_capacity(1 << 20, file))
            .with_context(|| format!("cannot start an MCAP file at {}", path.display()))?;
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
    pub fn close(self) -> Result<()> {
        self.writer
            .close()
            .with_context(|| format!("cannot finish {}", self.path.display()))?;
        Ok(())
    }
}

struct Subscribers {
    camera: BusSubscriber<CameraFrame>,
    state: BusSubscriber<VehicleState>,
    command: BusSubscriber<Command>,
    telemetry: BusSubscriber<TelemetryEvent>,
    truth: BusSubscriber<SimTruth>,
}

fn deepest<T: Topic>(bus: &Bus) -> Result<BusSubscriber<T>> {
    Ok(bus.subscriber_with_buffer::<T>(T::MAX_BUFFER)?)
}

/// Samples taken from one topic before the next topic gets its turn.
const BATCH: usize = 16;

impl Subscribers {
    /// Writes everything pending, topic by topic in turns of at most `BATCH` samples, so that
    /// a busy topic (the camera in lockstep) never starves the others (see
    /// `BusSubscriber::take`). Returns how many messages it wrote.
    fn drain(&self, log: &McapLog, stats: &mut Stats) -> Result<u64> {
        for s in [
            self.camera.listener(),
            self.state.listener(),
            self.command.listener(),
            self.telemetry.listener(),
            self.truth.listener(),
        ] {
            s.try_wait(|_| {})
                .map_err(|e| anyhow::anyhow!("reading events: {e:?}"))?;
        }
        let mut total = 0;
        loop {
            let n = self.camera.take(BATCH, |s| {
                let f = s.payload();
                stats.camera.observe(s, f.stamp.seq);
                log.camera(f.stamp.capture_ns, f.width, f.height, &f.rgb);
            })? + self.state.take(BATCH, |s| {
                let v = s.payload();
                stats.state.observe(s, v.stamp.seq);
                log.state(StateRecord::from(v));
            })? + self.command.take(BATCH, |s| {
                let c = s.payload();
                stats.command.observe(s, c.stamp.seq);
                log.command(CommandRecord::from(c));
            })? + self.telemetry.take(BATCH, |s| {
                let e = s.payload();
                stats.telemetry.observe(s, e.stamp.seq);
                log.telemetry(TelemetryRecord::from(e));
            })? + self.truth.take(BATCH, |s| {
                let g = s.payload();
                stats.truth.observe(s, g.stamp.seq);
                log.truth(TruthRecord::from(g));
            })?;
            if n == 0 {
                return Ok(total);
            }
            total += n as u64;
        }
    }
}

/// Records `bus` into `out` until SIGINT/SIGTERM; then writes what is still queued, closes
/// the file and returns what it recorded. `ready` is called once every subscriber is up.
pub fn record(bus: &Bus, out: &Path, ready: impl FnOnce() -> Result<()>) -> Result<Stats> {
    let car = bus.car().to_string();
    let log = McapLog::create(out, &car)?;
    let subs = Subscribers {
        camera: deepest(bus)?,
        state: deepest(bus)?,
        command: deepest(bus)?,
        telemetry: deepest(bus)?,
        truth: deepest(bus)?,
    };
    let waitset = bus.waitset()?;
    let attach = |l| {
        waitset
            .attach_notification(l)
            .map_err(|e| anyhow::anyhow!("cannot wait on a topic: {e:?}"))
    };
    let _guards = [
        attach(subs.camera.listener())?,
        attach(subs.state.listener())?,
        attach(subs.command.listener())?,
        attach(subs.telemetry.listener())?,
        attach(subs.truth.listener())?,
    ];
    tracing::info!(car = %car, out = %out.display(), "recording");
    ready()?;

    let mut stats = Stats::default();
    let mut last_report = (Instant::now(), 0u64);
    let mut written = 0u64;
    loop {
        let wake = wait(&waitset, Duration::from_secs(1))?;
        written += subs.drain(&log, &mut stats)?;
        if last_report.0.elapsed() >= Duration::from_secs(5) {
            tracing::info!(
                messages_per_s =
                    (written - last_report.1) as f64 / last_report.0.elapsed().as_secs_f64(),
                frames = stats.camera.received,
                dropped = stats.dropped(),
                "recording"
            );
            last_report = (Instant::now(), written);
        }
        if wake == Wake::Terminate || bus.termination_requested() {
            break;
        }
    }
    // Whatever the publishers sent before we were asked to stop is still queued.
    subs.drain(&log, &mut stats)?;
    log.close()?;
    tracing::info!(
        frames = stats.camera.received,
        states = stats.state.received,
        commands = stats.command.received,
        telemetry = stats.telemetry.received,
        dropped = stats.dropped(),
        out = %out.display(),
        "recording closed"
    );
    Ok(stats)
}
