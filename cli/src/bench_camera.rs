//! `fastrlap bench camera`: how old a car's camera frame is when it is on the bus. At each
//! tick of the control rate the newest frame is cropped and scaled into a loaned sample,
//! published, and taken by a subscriber, as the sensors service and the encoder do; the
//! figure is the subscriber's clock minus the frame's capture time (both CLOCK_MONOTONIC).
//! Publisher and subscriber are in this process, so the encoder's wake-up is not in it
//! (`fastrlap bench bus` measures that).

use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use clap::Args;
use fastrlap_core::bus::Bus;
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::launch::CarArgs;
use fastrlap_core::messages::{CameraFrame, FRAME_SIZE};
use fastrlap_sensors::camera::Camera;

use crate::bench::quantile;
use serde::Serialize;

#[derive(Args)]
#[command(mut_arg("car", |a| a.default_value("car")))]
pub struct CameraBenchArgs {
    #[command(flatten)]
    target: CarArgs,
    /// Seconds to measure.
    #[arg(long, default_value_t = 30.0)]
    seconds: f64,
    /// Ticks a second [default: the config's [sensors] rate_hz].
    #[arg(long)]
    hz: Option<f64>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct CameraBench {
    source: String,
    caps: String,
    seconds: f64,
    tick_hz: f64,
    frames: u64,
    /// Ticks whose frame failed (published black, as the service does).
    failed: u64,
    /// Distinct captures among the frames, a second.
    camera_fps: f64,
    /// Capture to the subscriber holding the frame.
    capture_to_bus_p50_ms: f64,
    capture_to_bus_p99_ms: f64,
    capture_to_bus_max_ms: f64,
    /// The crop and scale into the loaned sample (and, for V4L2 and GStreamer, the wait for
    /// the newest buffer where none is ready).
    frame_p50_ms: f64,
}

pub fn run(args: CameraBenchArgs) -> Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        bail!("--seconds must be > 0");
    }
    let config = args.target.load()?;
    let name = &args.target.car;
    let car = config.car(name)?;
    let Some(c) = &car.camera else {
        bail!("car {name:?} has no [cars.{name}.camera] table");
    };
    let hz = args.hz.unwrap_or(config.sensors.rate_hz);
    if !(hz.is_finite() && hz > 0.0 && hz <= 1000.0) {
        bail!("--hz must be within (0, 1000], got {hz}");
    }
    let mut camera = Camera::open(name, c)?;
    // A bus of the benchmark's own: a running car's is left alone.
    let bus = Bus::open(
        &format!("bench-camera-{}", std::process::id()),
        "fastrlap-bench",
    )?;
    let mut frames = bus.publisher::<CameraFrame>()?;
    let subscriber = bus.subscriber::<CameraFrame>()?;

    let period = Duration::from_secs_f64(1.0 / hz);
    let (mut ages, mut converts, mut failed) = (Vec::new(), Vec::new(), 0u64);
    let (mut captures, mut last_capture) = (0u64, None);
    let start = Instant::now();
    let mut next = start;
    while start.elapsed().as_secs_f64() < args.seconds {
        next += period;
        let mut ok = true;
        frames.publish(|f, stamp| {
            f.width = FRAME_SIZE as u32;
            f.height = FRAME_SIZE as u32;
            let t = Instant::now();
            f.sensor_time_ns = match camera.frame(&mut f.rgb) {
                Ok(captured) => captured,
                Err(e) => {
                    tracing::warn!("camera: {e:#}");
                    ok = false;
                    f.rgb.fill(0);
                    monotonic_ns()
                }
            };
            converts.push(t.elapsed().as_secs_f64() * 1e3);
            f.stamp = stamp;
        })?;
        while let Some(sample) = subscriber.receive()? {
            let now = monotonic_ns();
            let f = sample.payload();
            if !ok {
                failed += 1;
                continue;
            }
            ages.push(now.saturating_sub(f.sensor_time_ns) as f64 * 1e-6);
            if last_capture != Some(f.sensor_time_ns) {
                captures += 1;
                last_capture = Some(f.sensor_time_ns);
            }
        }
        if let Some(wait) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    ages.sort_by(f64::total_cmp);
    converts.sort_by(f64::total_cmp);
    let report = CameraBench {
        source: crate::car::camera_source(c),
        caps: camera.caps(),
        seconds,
        tick_hz: hz,
        frames: ages.len() as u64 + failed,
        failed,
        camera_fps: captures as f64 / seconds,
        capture_to_bus_p50_ms: quantile(&ages, 0.5).unwrap_or(0.0),
        capture_to_bus_p99_ms: quantile(&ages, 0.99).unwrap_or(0.0),
        capture_to_bus_max_ms: ages.last().copied().unwrap_or(0.0),
        frame_p50_ms: quantile(&converts, 0.5).unwrap_or(0.0),
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} ({}): {} frames in {:.1} s at {} Hz ({} failed), {:.1} distinct captures/s; \
             capture to bus p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms; the frame itself p50 {:.2} ms",
            report.source,
            report.caps,
            report.frames,
            report.seconds,
            report.tick_hz,
            report.failed,
            report.camera_fps,
            report.capture_to_bus_p50_ms,
            report.capture_to_bus_p99_ms,
            report.capture_to_bus_max_ms,
            report.frame_p50_ms
        );
    }
    Ok(())
}
