//! fastrlap-encoder: turns camera frames into features. Keeps the last three frames,
//! runs the frozen conv encoder (ONNX through ONNX Runtime) on them, and publishes the
//! features with the newest frame's stamp. Images never leave this service.

use std::ffi::OsString;

use clap::Parser;
use fastrlap_core::launch::{CarArgs, CommandLine, ServiceArgs};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use fastrlap_core::bus::{Bus, BusPublisher, Delivery, Ipc, WaitSet, Wake, attach, wait};
use fastrlap_core::config::Config;
use fastrlap_core::health::{BEAT_EVERY, Health, OnboardService};
use fastrlap_core::messages::{CameraFrame, FEATURE_DIM, Features, VehicleState};
use fastrlap_inference::{Encoder, Runtime};
use fastrlap_practice::features::pose_features;
use fastrlap_practice::frames::FrameStack;

/// This often the newest features are offered to late subscribers.
const OFFER_HISTORY_EVERY: Duration = Duration::from_millis(500);

/// The command line of `fastrlap-encoder`.
#[derive(Parser, Debug, Clone, PartialEq)]
#[command(
    name = "fastrlap-encoder",
    version,
    about = "Turns camera frames into features with the frozen conv encoder (ONNX)",
    long_about = "Subscribes the car's camera frames, keeps the last three, runs the frozen \
        conv encoder through ONNX Runtime and publishes 1568 features per frame with the \
        frame's stamp. Stops on SIGINT/SIGTERM."
)]
pub struct EncoderArgs {
    #[command(flatten)]
    pub target: CarArgs,
    /// Encoder model [default: the config's [encoder] model].
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Never drop features when a consumer falls behind (lockstep simulation).
    #[arg(long)]
    pub lockstep: bool,
    /// Ablation: publish the pose estimate as the features instead of encoding frames.
    #[arg(long)]
    pub state_based: bool,
}

impl ServiceArgs for EncoderArgs {
    const BINARY: &'static str = "fastrlap-encoder";

    fn to_args(&self) -> Vec<OsString> {
        CommandLine::new()
            .car(&self.target)
            .path_opt("model", self.model.as_deref())
            .flag("lockstep", self.lockstep)
            .flag("state-based", self.state_based)
            .build()
    }
}

/// What this run of the service does.
#[derive(Debug, Clone)]
pub struct Options {
    /// The encoder model; the config's `[encoder] model` if absent.
    pub model: Option<PathBuf>,
    /// Publish without ever dropping (lockstep simulation).
    pub lossless: bool,
    /// The state-based ablation: publish the pose estimate as the features, no camera.
    pub state_based: bool,
}

/// Loads the encoder named by the options or the config.
pub fn load_encoder(config: &Config, options: &Options) -> Result<Encoder> {
    let runtime = Runtime::init(config)?;
    let path = options
        .model
        .clone()
        .unwrap_or_else(|| config.resolve(&config.encoder.model));
    Ok(runtime.encoder(&path)?)
}

/// Runs until SIGINT/SIGTERM.
pub fn run(bus: &Bus, mut encoder: Encoder, options: &Options) -> Result<()> {
    let mut health = Health::start(bus, OnboardService::Encoder)?;
    let delivery = if options.lossless {
        Delivery::Lossless
    } else {
        Delivery::Lossy
    };
    let mut features = bus.publisher_with::<Features>(delivery)?;
    if options.state_based {
        return run_state_based(bus, &mut features, &mut health);
    }
    let frames = bus.subscriber::<CameraFrame>()?;
    let waitset = bus.waitset()?;
    let _guard = attach(&waitset, [frames.listener()])?;
    let info = encoder.info.clone();
    tracing::info!(
        model = %info.path.display(),
        version = info.version,
        sha256 = %info.sha256,
        lossless = options.lossless,
        "encoder ready"
    );
    health.set_model_version(info.version);
    health.ready(&format!(
        "waiting for frames (encoder version {})",
        info.version
    ));

    let mut stack = FrameStack::default();
    let mut last_report = Instant::now();
    let mut last_offer = Instant::now();
    let (mut count, mut busy) = (0u64, Duration::ZERO);
    while next_wake(bus, &waitset, &features, &mut last_offer, &mut health)? {
        frames.clear_events()?;
        // Every frame joins the stack, but only the newest is encoded: an encoder slower
        // than the camera (a throttled Jetson) skips frames instead of falling behind, and
        // comes back to its heartbeat and watchdog after each inference.
        let mut newest = None;
        while let Some(sample) = frames.receive()? {
            let frame = sample.payload();
            stack.push(&frame.rgb, frame.stamp);
            newest = Some((frame.stamp, frame.sensor_time_ns));
        }
        if let Some((stamp, sensor_time_ns)) = newest {
            let started = Instant::now();
            stack.write_input(encoder.input_mut());
            let values = encoder.run().context("encoder inference")?;
            features.publish(|f, _| {
                f.stamp = stamp;
                f.sensor_time_ns = sensor_time_ns;
                f.encoder_version = info.version;
                f.values.copy_from_slice(&values[..FEATURE_DIM]);
            })?;
            busy += started.elapsed();
            count += 1;
            health.progress(1);
        }
        if last_report.elapsed() >= Duration::from_secs(5) {
            let secs = last_report.elapsed().as_secs_f64();
            let (per_s, mean_ms) = (
                count as f64 / secs,
                if count > 0 {
                    busy.as_secs_f64() * 1e3 / count as f64
                } else {
                    0.0
                },
            );
            tracing::info!(frames_per_s = per_s, mean_ms, "encoding");
            health.set_status(if count > 0 {
                format!("encoding {per_s:.1} frames/s, {mean_ms:.1} ms each")
            } else {
                "waiting for frames".to_string()
            });
            (count, busy) = (0, Duration::ZERO);
            last_report = Instant::now();
        }
    }
    Ok(())
}

/// Waits for input; false when termination was requested. Offers the newest features by
/// the clock, so that a controller restarted meanwhile gets the features a lockstep car waits
/// on (the car's own offers of its frame wake this loop without a frame).
fn next_wake(
    bus: &Bus,
    waitset: &WaitSet<Ipc>,
    features: &BusPublisher<Features>,
    last_offer: &mut Instant,
    health: &mut Health,
) -> Result<bool> {
    health.tick();
    let wake = wait(waitset, BEAT_EVERY)?;
    if wake == Wake::Terminate || bus.termination_requested() {
        tracing::info!("termination requested");
        health.stopping("termination requested");
        return Ok(false);
    }
    if last_offer.elapsed() >= OFFER_HISTORY_EVERY {
        features.offer_history()?;
        *last_offer = Instant::now();
    }
    Ok(true)
}

/// The state-based ablation: each state's pose estimate becomes its step's features.
fn run_state_based(
    bus: &Bus,
    features: &mut BusPublisher<Features>,
    health: &mut Health,
) -> Result<()> {
    let states = bus.subscriber::<VehicleState>()?;
    let waitset = bus.waitset()?;
    let _guard = attach(&waitset, [states.listener()])?;
    tracing::info!("encoder ready: state-based (pose estimate as features, no camera)");
    health.ready("state-based: pose estimates as features");
    let mut last_offer = Instant::now();
    while next_wake(bus, &waitset, features, &mut last_offer, health)? {
        states.clear_events()?;
        while let Some(sample) = states.receive()? {
            health.progress(1);
            let state = sample.payload();
            features.publish(|f, _| {
                f.stamp = state.stamp;
                f.sensor_time_ns = state.sensor_time_ns;
                f.encoder_version = 0;
                pose_features(state.pose, &mut f.values);
            })?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The command line a launcher renders parses back into the same arguments.
    #[test]
    fn the_rendered_command_line_parses_back() {
        let all = EncoderArgs {
            target: CarArgs::new(Some(PathBuf::from("a.toml")), "car-1"),
            model: Some(PathBuf::from("models/encoder.onnx")),
            lockstep: true,
            state_based: true,
        };
        let few = EncoderArgs {
            target: CarArgs::new(None, &all.target.car),
            model: None,
            lockstep: false,
            state_based: false,
        };
        for args in [all, few] {
            let line = std::iter::once(OsString::from(EncoderArgs::BINARY)).chain(args.to_args());
            assert_eq!(EncoderArgs::try_parse_from(line).unwrap(), args);
        }
    }
}
