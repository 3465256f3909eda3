//! `fastrlap bench`: benchmark programs that print figures.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use clap::{Args, Subcommand};

pub use crate::bench_bus::{BusBenchArgs, BusPeerArgs};
use fastrlap_core::launch::CarArgs;
use fastrlap_sim::drivers::DEFAULT_MAX_SPEED;
use fastrlap_sim::geometry::Vec2;
use fastrlap_sim::world::QueryScratch;
use fastrlap_sim::{DriverKind, FRAME_BYTES, Scene, ScriptedDriver, Sim, SimParams};
use serde::Serialize;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Camera frames and physics steps per second on one thread.
    Sim(SimBenchArgs),
    /// One-way latency of a camera frame between two processes: iceoryx2 (zero-copy, event
    /// wake-up, as the services use it) and a Unix-domain socket with a copy (baseline).
    Bus(BusBenchArgs),
    /// Frame capture to command latency through the real processes (sensors, encoder,
    /// controller with a scripted goal-seeking actor) in real time, and the 10 Hz period's
    /// jitter.
    Loop(LoopBenchArgs),
    /// How old a car's camera frame is when it is on the bus: capture to subscriber at the
    /// control rate, as the sensors service publishes it (V4L2, GStreamer, replayed buffers).
    Camera(crate::bench_camera::CameraBenchArgs),
    /// Bytes per second one car puts on its zenoh steps key: real features, batched and
    /// encoded as the uplink sends them.
    Link(crate::bench_link::LinkBenchArgs),
    /// The controller's heap as new actors replace the old (a new ONNX Runtime session each,
    /// the old dropped), loaded in a loop: whether a session leaves memory behind.
    ActorSwap(crate::bench_swap::ActorSwapArgs),
    /// The publishing side of `bench bus` (started by it).
    #[command(hide = true)]
    BusPeer(BusPeerArgs),
}

/// The nearest-rank `p` quantile of `sorted` values, None where there are none.
pub(crate) fn quantile<T: Copy>(sorted: &[T], p: f64) -> Option<T> {
    let last = sorted.len().checked_sub(1)?;
    Some(sorted[(last as f64 * p).round() as usize])
}

#[derive(Args)]
pub struct SimBenchArgs {
    /// Track to benchmark on.
    #[arg(long, default_value = "tracks/indoor-b.toml")]
    track: PathBuf,
    /// Frames to render.
    #[arg(long, default_value_t = 20_000)]
    frames: usize,
    /// Control steps to simulate (each is physics_hz / control_hz physics steps).
    #[arg(long, default_value_t = 10_000)]
    control_steps: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct SimBench {
    track: String,
    frames: usize,
    render_fps: f64,
    render_us_per_frame: f64,
    physics_steps: u64,
    physics_steps_per_s: f64,
    threads: usize,
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Sim(args) => sim(args),
        BenchCommand::Bus(args) => crate::bench_bus::run(args),
        BenchCommand::BusPeer(args) => crate::bench_bus::peer(args),
        BenchCommand::Loop(args) => bench_loop(args),
        BenchCommand::Link(args) => crate::bench_link::run(args),
        BenchCommand::Camera(args) => crate::bench_camera::run(args),
        BenchCommand::ActorSwap(args) => crate::bench_swap::run(args),
    }
}

fn sim(args: SimBenchArgs) -> Result<()> {
    let track = crate::load_track(&args.track)?;
    let name = track.name.clone();
    let params = SimParams::default();
    let scene = Arc::new(Scene::new(track, &params.camera));
    let world = &scene.world;

    // Frames from poses spread along the route, facing along it, as the car would see.
    let route = &world.route;
    let poses: Vec<[f64; 3]> = (0..256)
        .map(|i| {
            let s = route.length() * i as f64 / 256.0;
            let a = route.point_at(s);
            let d: Vec2 = route.point_at(s + 0.5) - a;
            [a.x, a.y, d.y.atan2(d.x)]
        })
        .collect();
    let mut frame = vec![0u8; FRAME_BYTES];
    let mut scratch = QueryScratch::default();
    let mut checksum = 0u64;
    let start = Instant::now();
    for i in 0..args.frames {
        scene.camera.render(
            world,
            poses[i % poses.len()],
            i as u64,
            &mut scratch,
            &mut frame,
        );
        checksum = checksum.wrapping_add(frame[(i * 7919) % FRAME_BYTES] as u64);
    }
    let render_time = start.elapsed();
    std::hint::black_box(checksum);

    let mut sim = Sim::new(scene.clone(), params.clone(), 0);
    let mut driver = ScriptedDriver::new(DriverKind::Expert, world, &params.car, DEFAULT_MAX_SPEED);
    let inner = (params.physics_hz / params.control_hz).round() as u64;
    let mut physics_time = Duration::ZERO;
    for _ in 0..args.control_steps {
        let input = driver.command(world, sim.car(), sim.car_params());
        let t = Instant::now();
        sim.step(input);
        physics_time += t.elapsed();
    }
    let steps = args.control_steps as u64 * inner;

    let report = SimBench {
        track: name,
        frames: args.frames,
        render_fps: args.frames as f64 / render_time.as_secs_f64(),
        render_us_per_frame: render_time.as_secs_f64() * 1e6 / args.frames as f64,
        physics_steps: steps,
        physics_steps_per_s: steps as f64 / physics_time.as_secs_f64(),
        threads: 1,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "sim on {} (one thread): {:.0} frames/s rendered ({:.1} us/frame, {}x{} RGB), {:.0} physics steps/s",
            report.track,
            report.render_fps,
            report.render_us_per_frame,
            fastrlap_sim::FRAME_SIZE,
            fastrlap_sim::FRAME_SIZE,
            report.physics_steps_per_s
        );
    }
    Ok(())
}

#[derive(Args)]
pub struct LoopBenchArgs {
    /// Track to drive.
    #[arg(long, default_value = "tracks/outdoor-d.toml")]
    track: PathBuf,
    /// Seconds to measure (real time).
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    #[command(flatten)]
    target: CarArgs,
    /// Serve the live view (fastrlap-bridge) on ADDR:PORT during the run.
    #[arg(long)]
    live: Option<String>,
    /// With --live: a viewer that subscribes to every channel and never reads (a tiny
    /// receive buffer), to show that a slow client does not slow the loop.
    #[arg(long, requires = "live")]
    stalled_client: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct LoopBench<'a> {
    live: Option<&'a str>,
    stalled_client: bool,
    #[serde(flatten)]
    report: &'a crate::stack::RunReport,
}

/// A Foxglove client that subscribes to every channel and then never reads again.
fn stalled_client(addr: &str) -> Result<tungstenite::WebSocket<std::net::TcpStream>> {
    use tungstenite::client::IntoClientRequest;
    let stream = std::net::TcpStream::connect(addr)?;
    // The smallest receive buffer the kernel allows: the server's queue fills at once.
    nix::sys::socket::setsockopt(&stream, nix::sys::socket::sockopt::RcvBuf, &1024)?;
    let mut request = format!("ws://{addr}").into_client_request()?;
    request.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.websocket.v1, foxglove.sdk.v1".parse()?,
    );
    let (mut ws, _) = tungstenite::client(request, stream)
        .map_err(|e| anyhow::anyhow!("cannot connect the stalled client to {addr}: {e}"))?;
    let start = Instant::now();
    let mut channels = Vec::new();
    while channels.is_empty() {
        if start.elapsed() > Duration::from_secs(30) {
            anyhow::bail!("no channels advertised by {addr}");
        }
        if let tungstenite::Message::Text(t) = ws.read()? {
            let v: serde_json::Value = serde_json::from_str(&t)?;
            if v["op"] == "advertise" {
                channels.extend(v["channels"].as_array().into_iter().flatten().cloned());
            }
        }
    }
    let subscriptions: Vec<serde_json::Value> = channels
        .iter()
        .enumerate()
        .map(|(i, c)| serde_json::json!({"id": i, "channelId": c["id"]}))
        .collect();
    ws.send(tungstenite::Message::text(
        serde_json::json!({"op": "subscribe", "subscriptions": subscriptions}).to_string(),
    ))?;
    tracing::info!(
        channels = channels.len(),
        "stalled client subscribed; it reads no more"
    );
    Ok(ws)
}

fn bench_loop(args: LoopBenchArgs) -> Result<()> {
    let dir = tempfile::tempdir()?;
    let lap = crate::demo::LapArgs {
        track: Some(args.track.clone()),
        out: dir.path().to_path_buf(),
        target: args.target.clone(),
        seed: 0,
        time_scale: None,
        timeout_s: 600,
    };
    let (mcap, _) = crate::demo::record(&lap, fastrlap_sim::DriverKind::Demo, "demo")?;
    let config = args.target.load()?;
    let rec = fastrlap_core::recording::Recording::read(&mcap, Some(&args.target.car), false)?;
    let path: Vec<[f32; 2]> = rec.states.iter().map(|s| [s.pose[0], s.pose[1]]).collect();
    let checkpoints = fastrlap_practice::checkpoints::Checkpoints {
        format: 1,
        source: mcap.display().to_string(),
        points: fastrlap_practice::checkpoints::extract(
            &path,
            Some(10.0),
            config.controller.goal_radius_m,
        )?,
    };
    let cp = dir.path().join("checkpoints.toml");
    checkpoints.save(&cp)?;
    let actor = dir.path().join("goal-seeking.onnx");
    let info = fastrlap_onnx::nets::ModelInfo {
        version: 1,
        description: "goal-seeking actor for bench loop".into(),
    };
    std::fs::write(
        &actor,
        fastrlap_onnx::nets::ActorWeights::goal_seeking(-0.35, 3.0).to_onnx(&info),
    )?;
    let mut bridge = match &args.live {
        Some(addr) => Some(crate::live::launch(
            &args.target.car,
            addr,
            Some(cp.clone()),
        )?),
        None => None,
    };
    let _stalled = match (&args.live, args.stalled_client) {
        (Some(addr), true) => Some(stalled_client(addr)?),
        _ => None,
    };
    let options = crate::stack::StackOptions {
        target: args.target,
        track: args.track,
        actor,
        checkpoints: cp,
        seed: 0,
        lockstep: false,
        eval: true,
        duration_s: args.seconds,
    };
    let report = crate::stack::run(&options, 1.0 / config.sensors.rate_hz)?;
    if let Some(b) = bridge.as_mut() {
        b.stop(Duration::from_secs(10))?;
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string(&LoopBench {
                live: args.live.as_deref(),
                stalled_client: args.stalled_client,
                report: &report,
            })?
        );
    } else {
        let live = match (&args.live, args.stalled_client) {
            (Some(a), true) => format!(", live view on {a} with a stalled client"),
            (Some(a), false) => format!(", live view on {a}"),
            (None, _) => String::new(),
        };
        println!(
            "loop over {:.0} s in real time{live} ({} frames, {} dropped, {} commands): frame->command p50 {:.0} us, p99 {:.0} us, max {:.0} us; 10 Hz period jitter p99 {:.0} us",
            report.sim_time_s,
            report.frames,
            report.frames_dropped,
            report.commands,
            report.frame_to_command_p50_us,
            report.frame_to_command_p99_us,
            report.frame_to_command_max_us,
            report.period_jitter_p99_us
        );
    }
    Ok(())
}
