//! fastrlap-bridge: the live view. Subscribes a car's bus and serves it to Foxglove over
//! its WebSocket protocol: the camera as JPEG (at most 10 Hz, encoded only while someone
//! watches), poses, state, commands, the mode, telemetry, laps and the trainer's progress.
//!
//! A process of its own rather than part of the recorder: a viewer comes and goes (on a
//! laptop at the track), needs no recording, and its network side (a tokio runtime, client
//! queues) stays out of the process that must never lose a recorded message. Each client's
//! queue is bounded and drops its oldest messages first, and nothing here ever waits for a
//! client, so a slow viewer cannot slow the car.

use std::ffi::OsString;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result, bail};
use clap::Parser;
use fastrlap_core::bus::{Bus, BusSubscriber, Wake, attach, wait};
use fastrlap_core::launch::{CommandLine, ServiceArgs};
use fastrlap_core::messages::{
    CameraFrame, Command, DriveMode, SimTruth, TelemetryEvent, TelemetryKind, TrainerProgress,
    VehicleState,
};
use fastrlap_core::recording::{
    CommandRecord, Json, JsonRecord, StateRecord, TelemetryRecord, TruthRecord, channel, channels,
    pose, timestamp,
};
use foxglove::messages::{
    Color, CompressedImage, PoseInFrame, SceneEntity, SceneUpdate, SpherePrimitive, Vector3,
};
use foxglove::{Channel, Context, WebSocketServer};
use serde::{Deserialize, Serialize};

/// Where the live view listens unless told otherwise: this machine only.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:8765";

/// The command line of `fastrlap-bridge`.
#[derive(Parser, Debug, Clone, PartialEq)]
#[command(
    name = "fastrlap-bridge",
    version,
    about = "The live view: serves a car's bus to Foxglove (WebSocket, foxglove.websocket.v1)",
    long_about = "Serves one car's camera (JPEG, at most 10 Hz), poses (odom; world in the \
        simulator), state, commands, mode, telemetry, lap times and the trainer's progress to \
        Foxglove over its WebSocket protocol. Open Foxglove, connect to ws://ADDR:PORT and \
        load config/foxglove-layout.json. Slow clients lose their oldest messages; nothing \
        waits for them. Stops on SIGINT/SIGTERM."
)]
pub struct BridgeArgs {
    /// Car whose topics fastrlap/NAME/... to serve.
    #[arg(long, default_value = "sim")]
    pub car: String,
    /// Address and port to listen on (0.0.0.0:8765 serves the network; there is no
    /// authentication: prefer an SSH tunnel).
    #[arg(long, default_value = DEFAULT_LISTEN)]
    pub listen: String,
    /// Checkpoints to show on the map (`fastrlap checkpoints`).
    #[arg(long)]
    pub checkpoints: Option<PathBuf>,
    /// Messages each client may have queued; beyond it the oldest are dropped.
    #[arg(long, default_value_t = 64)]
    pub client_queue: usize,
    /// Create this file once the server listens and every topic is subscribed.
    #[arg(long)]
    pub ready_file: Option<PathBuf>,
}

impl ServiceArgs for BridgeArgs {
    const BINARY: &'static str = "fastrlap-bridge";

    fn to_args(&self) -> Vec<OsString> {
        CommandLine::new()
            .value("car", &self.car)
            .value("listen", &self.listen)
            .path_opt("checkpoints", self.checkpoints.as_deref())
            .value("client-queue", self.client_queue)
            .path_opt("ready-file", self.ready_file.as_deref())
            .build()
    }
}

/// Channel names of the live view beyond the recording's, after `/fastrlap/<car>/`.
pub mod live_channels {
    /// foxglove.CompressedImage, JPEG.
    pub const CAMERA_JPEG: &str = "camera/jpeg";
    /// [`super::ModeRecord`] as JSON.
    pub const MODE: &str = "mode";
    /// [`super::LapRecord`] as JSON, one per completed lap: the lap-time plot.
    pub const LAPS: &str = "laps";
    /// [`super::TrainerRecord`] as JSON.
    pub const TRAINER: &str = "trainer";
    /// foxglove.SceneUpdate: the checkpoints, in frame `odom`.
    pub const CHECKPOINTS: &str = "checkpoints";
}

/// Every channel the live view serves, after `/fastrlap/<car>/`.
pub const SERVED: [&str; 11] = [
    live_channels::CAMERA_JPEG,
    channels::POSE,
    channels::TRUTH_POSE,
    channels::STATE,
    channels::COMMAND,
    channels::TELEMETRY,
    channels::TRUTH,
    live_channels::MODE,
    live_channels::LAPS,
    live_channels::TRAINER,
    live_channels::CHECKPOINTS,
];

/// How the car is being driven.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModeRecord {
    pub mode: String,
    pub estop: bool,
}

impl JsonRecord for ModeRecord {
    const SCHEMA_NAME: &'static str = "fastrlap.Mode";
    const SCHEMA: &'static str = r#"{"type":"object","title":"fastrlap.Mode","properties":{"mode":{"type":"string"},"estop":{"type":"boolean"}}}"#;
}

/// One completed lap.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LapRecord {
    pub lap: i64,
    pub lap_time_s: f64,
    /// "ground truth" (the simulator) or "checkpoints" (the controller).
    pub source: String,
}

impl JsonRecord for LapRecord {
    const SCHEMA_NAME: &'static str = "fastrlap.Lap";
    const SCHEMA: &'static str = r#"{"type":"object","title":"fastrlap.Lap","properties":{"lap":{"type":"integer"},"lap_time_s":{"type":"number"},"source":{"type":"string"}}}"#;
}

/// The trainer's progress with this car.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerRecord {
    pub updates: u64,
    pub updates_per_s: f64,
    pub actor_version: u64,
    pub steps_stored: u64,
}

impl JsonRecord for TrainerRecord {
    const SCHEMA_NAME: &'static str = "fastrlap.Trainer";
    const SCHEMA: &'static str = r#"{"type":"object","title":"fastrlap.Trainer","properties":{"updates":{"type":"integer"},"updates_per_s":{"type":"number"},"actor_version":{"type":"integer"},"steps_stored":{"type":"integer"}}}"#;
}

/// Splits `ADDR:PORT`.
pub fn parse_listen(listen: &str) -> Result<(String, u16)> {
    let (host, port) = listen
        .rsplit_once(':')
        .with_context(|| format!("--listen {listen:?}: expected ADDR:PORT"))?;
    let port: u16 = port
        .parse()
        .with_context(|| format!("--listen {listen:?}: {port:?} is not a port"))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() {
        bail!("--listen {listen:?}: no address");
    }
    Ok((host.to_string(), port))
}

/// The camera goes out at most this often.
const JPEG_EVERY: Duration = Duration::from_millis(95);
/// JPEG quality: a 128x128 frame is a few KB.
const JPEG_QUALITY: u8 = 85;
/// The checkpoints are sent again this often, for clients that join later.
const CHECKPOINTS_EVERY: Duration = Duration::from_secs(2);

struct Channels {
    camera: Channel<CompressedImage>,
    pose: Channel<PoseInFrame>,
    truth_pose: Channel<PoseInFrame>,
    state: Channel<Json<StateRecord>>,
    command: Channel<Json<CommandRecord>>,
    telemetry: Channel<Json<TelemetryRecord>>,
    truth: Channel<Json<TruthRecord>>,
    mode: Channel<Json<ModeRecord>>,
    laps: Channel<Json<LapRecord>>,
    trainer: Channel<Json<TrainerRecord>>,
    checkpoints: Channel<SceneUpdate>,
}

impl Channels {
    fn new(ctx: &Arc<Context>, car: &str) -> Channels {
        let topic = |name: &str| channel(car, name);
        Channels {
            camera: ctx
                .channel_builder(topic(live_channels::CAMERA_JPEG))
                .build(),
            pose: ctx.channel_builder(topic(channels::POSE)).build(),
            truth_pose: ctx.channel_builder(topic(channels::TRUTH_POSE)).build(),
            state: ctx.channel_builder(topic(channels::STATE)).build(),
            command: ctx.channel_builder(topic(channels::COMMAND)).build(),
            telemetry: ctx.channel_builder(topic(channels::TELEMETRY)).build(),
            truth: ctx.channel_builder(topic(channels::TRUTH)).build(),
            mode: ctx.channel_builder(topic(live_channels::MODE)).build(),
            laps: ctx.channel_builder(topic(live_channels::LAPS)).build(),
            trainer: ctx.channel_builder(topic(live_channels::TRAINER)).build(),
            checkpoints: ctx
                .channel_builder(topic(live_channels::CHECKPOINTS))
                .build(),
        }
    }
}

struct Subscribers {
    camera: BusSubscriber<CameraFrame>,
    state: BusSubscriber<VehicleState>,
    command: BusSubscriber<Command>,
    telemetry: BusSubscriber<TelemetryEvent>,
    truth: BusSubscriber<SimTruth>,
    trainer: BusSubscriber<TrainerProgress>,
}

/// What the bridge remembers between wakes.
#[derive(Default)]
struct Memory {
    last_jpeg: Option<Instant>,
    /// The last command's mode, for the log line.
    mode: Option<DriveMode>,
    estop: bool,
    updates: Option<(Instant, u64)>,
    updates_per_s: f64,
    jpegs: u64,
}

fn checkpoint_scene(points: &[[f32; 2]]) -> SceneUpdate {
    let spheres = points
        .iter()
        .enumerate()
        .map(|(i, p)| SpherePrimitive {
            pose: pose(0, "odom", f64::from(p[0]), f64::from(p[1]), 0.0).pose,
            size: Some(Vector3 {
                x: 0.3,
                y: 0.3,
                z: 0.3,
            }),
            color: Some(if i == 0 {
                Color {
                    r: 1.0,
                    g: 0.8,
                    b: 0.0,
                    a: 0.9,
                }
            } else {
                Color {
                    r: 0.1,
                    g: 0.6,
                    b: 1.0,
                    a: 0.8,
                }
            }),
        })
        .collect();
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![SceneEntity {
            frame_id: "odom".into(),
            id: "checkpoints".into(),
            spheres,
            ..SceneEntity::default()
        }],
    }
}

/// Encodes an RGB frame as JPEG.
pub fn jpeg(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>> {
    let (w, h) = (
        u16::try_from(width).context("frame too wide")?,
        u16::try_from(height).context("frame too tall")?,
    );
    let mut out = Vec::with_capacity(8 << 10);
    jpeg_encoder::Encoder::new(&mut out, JPEG_QUALITY)
        .encode(rgb, w, h, jpeg_encoder::ColorType::Rgb)
        .context("cannot encode the frame as JPEG")?;
    Ok(out)
}

impl Subscribers {
    fn drain(&self, ch: &Channels, memory: &mut Memory) -> Result<()> {
        for l in [
            self.camera.listener(),
            self.state.listener(),
            self.command.listener(),
            self.telemetry.listener(),
            self.truth.listener(),
            self.trainer.listener(),
        ] {
            l.try_wait(|_| {})
                .map_err(|e| anyhow::anyhow!("reading events: {e:?}"))?;
        }
        // Only the newest frame matters, and only if someone watches and it is time.
        if let Some(f) = self.camera.latest()? {
            let f = f.payload();
            let due = memory.last_jpeg.is_none_or(|t| t.elapsed() >= JPEG_EVERY);
            if ch.camera.has_sinks() && due {
                let data = jpeg(&f.rgb, f.width, f.height)?;
                let t = f.stamp.capture_ns;
                ch.camera.log_with_time(
                    &CompressedImage {
                        timestamp: Some(timestamp(t)),
                        frame_id: "camera".into(),
                        data: data.into(),
                        format: "jpeg".into(),
                    },
                    t,
                );
                memory.last_jpeg = Some(Instant::now());
                memory.jpegs += 1;
            }
        }
        while let Some(s) = self.state.receive()? {
            let s = s.payload();
            let t = s.stamp.capture_ns;
            memory.estop = s.estop != 0;
            ch.pose.log_with_time(
                &pose(
                    t,
                    "odom",
                    f64::from(s.pose[0]),
                    f64::from(s.pose[1]),
                    f64::from(s.pose[2]),
                ),
                t,
            );
            ch.state.log_with_time(&Json(StateRecord::from(s)), t);
        }
        while let Some(c) = self.command.receive()? {
            let c = c.payload();
            let t = c.stamp.capture_ns;
            ch.command.log_with_time(&Json(CommandRecord::from(c)), t);
            let mode = c.drive_mode().unwrap_or(DriveMode::Stop);
            memory.mode = Some(mode);
            let record = ModeRecord {
                mode: mode.name().to_string(),
                estop: memory.estop,
            };
            ch.mode.log_with_time(&Json(record), t);
        }
        while let Some(e) = self.telemetry.receive()? {
            let e = e.payload();
            let t = e.stamp.capture_ns;
            if e.telemetry_kind() == Some(TelemetryKind::LapCompleted) {
                ch.laps.log_with_time(
                    &Json(LapRecord {
                        lap: e.index,
                        lap_time_s: e.value,
                        source: e.text().to_string(),
                    }),
                    t,
                );
            }
            ch.telemetry
                .log_with_time(&Json(TelemetryRecord::from(e)), t);
        }
        while let Some(g) = self.truth.receive()? {
            let g = g.payload();
            let t = g.stamp.capture_ns;
            ch.truth_pose
                .log_with_time(&pose(t, "world", g.pose[0], g.pose[1], g.pose[2]), t);
            ch.truth.log_with_time(&Json(TruthRecord::from(g)), t);
        }
        if let Some(p) = self.trainer.latest()? {
            let p = *p.payload();
            let now = Instant::now();
            match memory.updates {
                Some((t, u)) if now.duration_since(t) >= Duration::from_secs(2) => {
                    memory.updates_per_s =
                        p.updates.saturating_sub(u) as f64 / now.duration_since(t).as_secs_f64();
                    memory.updates = Some((now, p.updates));
                }
                None => memory.updates = Some((now, p.updates)),
                _ => {}
            }
            ch.trainer.log_with_time(
                &Json(TrainerRecord {
                    updates: p.updates,
                    updates_per_s: memory.updates_per_s,
                    actor_version: p.actor_version,
                    steps_stored: p.steps_through,
                }),
                p.stamp.capture_ns,
            );
        }
        Ok(())
    }
}

/// Serves `bus` until SIGINT/SIGTERM. `ready` is called once the server listens (with its
/// port) and every topic is subscribed.
pub fn serve(bus: &Bus, args: &BridgeArgs, ready: impl FnOnce(u16) -> Result<()>) -> Result<()> {
    let (host, port) = parse_listen(&args.listen)?;
    let checkpoints = match &args.checkpoints {
        Some(p) => Some(fastrlap_practice::checkpoints::Checkpoints::load(p)?),
        None => None,
    };
    let car = bus.car().to_string();
    // One worker thread is plenty for a few viewers, and leaves the car's cores alone.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("bridge-ws")
        .enable_all()
        .build()
        .context("cannot start the WebSocket server's runtime")?;
    let ctx = Context::new();
    let ch = Channels::new(&ctx, &car);
    let server = WebSocketServer::new()
        .name(format!("fastrlap {car}"))
        .bind(host.clone(), port)
        .context(&ctx)
        .message_backlog_size(args.client_queue.max(1))
        .tokio_runtime(runtime.handle())
        .start_blocking()
        .map_err(|e| anyhow::anyhow!("cannot serve the live view on {}: {e}", args.listen))?;
    let subs = Subscribers {
        camera: bus.subscriber()?,
        state: bus.subscriber()?,
        command: bus.subscriber()?,
        telemetry: bus.subscriber()?,
        truth: bus.subscriber()?,
        trainer: bus.subscriber()?,
    };
    let waitset = bus.waitset()?;
    let _guards = attach(
        &waitset,
        [
            subs.camera.listener(),
            subs.state.listener(),
            subs.command.listener(),
            subs.telemetry.listener(),
            subs.truth.listener(),
            subs.trainer.listener(),
        ],
    )?;
    let port = server.port();
    tracing::info!(
        car = %car,
        url = %format!("ws://{host}:{port}"),
        checkpoints = checkpoints.as_ref().map_or(0, |c| c.points.len()),
        client_queue = args.client_queue,
        "live view for Foxglove: open it, connect to the url, load config/foxglove-layout.json"
    );
    ready(port)?;

    let mut memory = Memory::default();
    let scene = checkpoints.map(|c| checkpoint_scene(&c.points));
    let mut last_scene: Option<Instant> = None;
    let mut last_report = (Instant::now(), 0u64);
    loop {
        let wake = wait(&waitset, Duration::from_millis(200))?;
        if wake == Wake::Terminate || bus.termination_requested() {
            tracing::info!("termination requested");
            break;
        }
        subs.drain(&ch, &mut memory)?;
        if let Some(scene) = &scene
            && last_scene.is_none_or(|t| t.elapsed() >= CHECKPOINTS_EVERY)
        {
            ch.checkpoints.log(scene);
            last_scene = Some(Instant::now());
        }
        if last_report.0.elapsed() >= Duration::from_secs(5) {
            let per_s =
                (memory.jpegs - last_report.1) as f64 / last_report.0.elapsed().as_secs_f64();
            tracing::info!(
                clients = server.client_count(),
                camera_fps = per_s,
                mode = ?memory.mode.map(DriveMode::name),
                "live view"
            );
            last_report = (Instant::now(), memory.jpegs);
        }
    }
    runtime.block_on(server.stop().wait());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rendered_command_line_parses_back() {
        let all = BridgeArgs {
            car: "car-1".into(),
            listen: "0.0.0.0:9000".into(),
            checkpoints: Some(PathBuf::from("run/checkpoints.toml")),
            client_queue: 8,
            ready_file: Some(PathBuf::from("run/.ready")),
        };
        let few = BridgeArgs {
            checkpoints: None,
            ready_file: None,
            ..all.clone()
        };
        for args in [all, few] {
            let line = std::iter::once(OsString::from(BridgeArgs::BINARY)).chain(args.to_args());
            assert_eq!(BridgeArgs::try_parse_from(line).unwrap(), args);
        }
    }

    /// Every topic the shipped layout shows is one the bridge serves (for car `sim`).
    #[test]
    fn the_layout_shows_served_channels() {
        let layout = include_str!("../../../config/foxglove-layout.json");
        let served: Vec<String> = SERVED.iter().map(|n| channel("sim", n)).collect();
        let named: Vec<&str> = layout
            .split('"')
            .filter(|s| s.starts_with("/fastrlap/"))
            .collect();
        assert!(named.len() >= 6, "{named:?}");
        for n in named {
            // A message path: the topic, then `.field`.
            let topic = n.split('.').next().unwrap();
            assert!(served.iter().any(|s| s == topic), "{topic} is not served");
        }
    }

    #[test]
    fn listen_addresses_are_checked() {
        assert_eq!(
            parse_listen("127.0.0.1:8765").unwrap(),
            ("127.0.0.1".into(), 8765)
        );
        assert_eq!(parse_listen("[::1]:9000").unwrap(), ("::1".into(), 9000));
        assert!(parse_listen("8765").is_err());
        assert!(parse_listen("host:http").is_err());
        assert!(parse_listen(":80").is_err());
    }

    #[test]
    fn the_live_schemas_name_the_fields() {
        for (schema, value) in [
            (
                ModeRecord::SCHEMA,
                serde_json::to_value(ModeRecord {
                    mode: "stop".into(),
                    estop: true,
                }),
            ),
            (
                LapRecord::SCHEMA,
                serde_json::to_value(LapRecord {
                    lap: 1,
                    lap_time_s: 2.0,
                    source: "x".into(),
                }),
            ),
            (
                TrainerRecord::SCHEMA,
                serde_json::to_value(TrainerRecord {
                    updates: 1,
                    updates_per_s: 2.0,
                    actor_version: 3,
                    steps_stored: 4,
                }),
            ),
        ] {
            let schema: serde_json::Value = serde_json::from_str(schema).unwrap();
            let mut want: Vec<_> = schema["properties"].as_object().unwrap().keys().collect();
            let value = value.unwrap();
            let mut got: Vec<_> = value.as_object().unwrap().keys().collect();
            want.sort();
            got.sort();
            assert_eq!(want, got);
        }
    }
}
