//! `fastrlap demo` and `fastrlap expert`: one scripted lap through the real services,
//! recorded to MCAP.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_core::messages::TelemetryKind;
use fastrlap_core::recording::Recording;
use serde::Serialize;

use fastrlap_recorder::RecorderArgs;
use fastrlap_sensors::SensorsArgs;
use fastrlap_sim::DriverKind;

use crate::procs::{Service, wait_for_file};

#[derive(Args)]
pub struct LapArgs {
    /// Track file (format 1).
    #[arg(long)]
    pub track: PathBuf,
    /// Folder for the recording and its summary.
    #[arg(long)]
    pub out: PathBuf,
    /// Car name (a [cars.NAME] table of the config).
    #[arg(long, default_value = "sim")]
    pub car: String,
    /// Configuration file [default: $FASTRLAP_CONFIG or config/fastrlap.toml].
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the simulator's sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Drive on the clock (this many times real time) instead of in lockstep.
    #[arg(long)]
    pub time_scale: Option<f64>,
    /// Give up if the lap is not done after this many seconds of wall time.
    #[arg(long, default_value_t = 900)]
    pub timeout_s: u64,
}

/// `DIR/demo.json`: what the lap was.
#[derive(Debug, Serialize, PartialEq)]
pub struct LapSummary {
    pub lap_time_s: f64,
    pub distance_m: f64,
    pub collisions: u32,
    pub frames: usize,
    pub dropped_frames: u64,
}

/// Summarises a recording of one scripted lap.
pub fn summarise(recording: &Recording) -> Result<LapSummary> {
    let lap = recording
        .telemetry
        .iter()
        .find(|t| t.kind == TelemetryKind::LapCompleted.name())
        .context("the recording has no completed lap")?;
    let ended = recording
        .telemetry
        .iter()
        .rev()
        .find(|t| t.kind == TelemetryKind::RunEnded.name())
        .context("the recording does not hold the end of the run")?;
    let last = recording
        .truth
        .last()
        .context("the recording has no ground truth")?;
    let published = ended.index.max(-1) + 1;
    Ok(LapSummary {
        lap_time_s: lap.value,
        distance_m: last.distance_m,
        collisions: last.collisions,
        frames: recording.camera_frames,
        dropped_frames: (published as u64).saturating_sub(recording.camera_frames as u64),
    })
}

/// Drives one lap with `driver` ("demo" or "expert"), records it as `DIR/<name>.mcap` and
/// summarises it in `DIR/<name>.json`.
pub fn record(args: &LapArgs, driver: DriverKind, name: &str) -> Result<(PathBuf, LapSummary)> {
    // Refuse bad input here, before any process starts.
    crate::load_track(&args.track)?;
    let config = fastrlap_core::config::Config::load(args.config.as_deref())?;
    config.car(&args.car)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mcap = args.out.join(format!("{name}.mcap"));
    let summary_path = args.out.join(format!("{name}.json"));
    let ready = args.out.join(format!(".{name}.recorder-ready"));
    let _ = std::fs::remove_file(&ready);

    let mut recorder = Service::launch(&RecorderArgs {
        config: args.config.clone(),
        car: args.car.clone(),
        out: mcap.clone(),
        ready_file: Some(ready.clone()),
    })?;
    wait_for_file(&mut recorder, &ready, Duration::from_secs(30))?;
    let _ = std::fs::remove_file(&ready);

    let sensors_args = SensorsArgs {
        config: args.config.clone(),
        car: args.car.clone(),
        track: Some(args.track.clone()),
        seed: args.seed,
        lockstep: args.time_scale.is_none(),
        time_scale: args.time_scale.unwrap_or(1.0),
        driver: Some(driver),
        laps: Some(1),
        duration: None,
        wait_for_trainer: false,
    };
    tracing::info!(track = %args.track.display(), %driver, "driving one lap");
    let mut sensors = Service::launch(&sensors_args)?;
    let status = sensors
        .wait_timeout(Duration::from_secs(args.timeout_s))?
        .with_context(|| format!("the {driver} lap took longer than {} s", args.timeout_s))?;
    if !status.success() {
        bail!("fastrlap-sensors failed ({status})");
    }
    let status = recorder.stop(Duration::from_secs(30))?;
    if !status.success() {
        bail!("fastrlap-recorder failed ({status})");
    }

    let recording = Recording::read(&mcap, Some(&args.car), false)?;
    let summary = summarise(&recording)?;
    std::fs::write(
        &summary_path,
        serde_json::to_string_pretty(&summary)? + "\n",
    )
    .with_context(|| format!("cannot write {}", summary_path.display()))?;
    Ok((mcap, summary))
}

/// `fastrlap demo` / `fastrlap expert`.
pub fn run(args: LapArgs, driver: DriverKind, name: &str) -> Result<()> {
    let (mcap, summary) = record(&args, driver, name)?;
    println!(
        "{name} lap on {}: {:.2} s, {:.1} m, {} collision(s), {} frames ({} dropped) -> {}",
        args.track.display(),
        summary.lap_time_s,
        summary.distance_m,
        summary.collisions,
        summary.frames,
        summary.dropped_frames,
        mcap.display()
    );
    Ok(())
}
