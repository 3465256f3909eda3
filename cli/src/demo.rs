//! `fastrlap demo` and `fastrlap expert`: one lap through the real services, recorded to
//! MCAP: a scripted driver's, or a person's (`fastrlap demo --teleop`), recorded while the
//! pad's record button is held.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_core::launch::CarArgs;
use fastrlap_core::messages::TelemetryKind;
use fastrlap_core::recording::Recording;
use serde::Serialize;

use fastrlap_recorder::RecorderArgs;
use fastrlap_sensors::SensorsArgs;
use fastrlap_sim::DriverKind;

use crate::procs::{Service, wait_for_file};

#[derive(Args)]
pub struct LapArgs {
    /// Track file (format 1); a real car (--teleop) drives where it is.
    #[arg(long)]
    pub track: Option<PathBuf>,
    /// Folder for the recording and its summary.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub target: CarArgs,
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

/// `fastrlap demo`: a scripted lap, or a person's with --teleop.
#[derive(Args)]
pub struct DemoArgs {
    #[command(flatten)]
    pub lap: LapArgs,
    /// A person drives the lap with the gamepad (hold the deadman to drive, the record
    /// button while recording). The lap ends back at the start (the simulator's ground
    /// truth) or when the record button is released.
    #[arg(long)]
    pub teleop: bool,
    /// With --teleop: the gamepad [default: the config's [teleop] joystick].
    #[arg(long, requires = "teleop", conflicts_with = "keyboard")]
    pub joystick: Option<PathBuf>,
    /// With --teleop, simulator only: the keyboard instead (r starts and ends the
    /// recording).
    #[arg(long, requires = "teleop")]
    pub keyboard: bool,
    /// With --teleop: serve the live view for Foxglove on ADDR:PORT while driving.
    #[arg(long, requires = "teleop", num_args = 0..=1, default_missing_value = crate::live::DEFAULT_ADDR)]
    pub live: Option<String>,
}

/// `DIR/demo.json`: what the lap was.
#[derive(Debug, Serialize, serde::Deserialize, PartialEq)]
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
    let track = args
        .track
        .as_ref()
        .context("--track: the scripted drivers drive a simulated track")?;
    // Refuse bad input here, before any process starts.
    crate::load_track(track)?;
    let config = args.target.load()?;
    config.car(&args.target.car)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mcap = args.out.join(format!("{name}.mcap"));
    let summary_path = args.out.join(format!("{name}.json"));
    let ready = args.out.join(format!(".{name}.recorder-ready"));
    let _ = std::fs::remove_file(&ready);

    let mut recorder = Service::launch(&RecorderArgs {
        target: args.target.clone(),
        out: mcap.clone(),
        ready_file: Some(ready.clone()),
    })?;
    wait_for_file(&mut recorder, &ready, Duration::from_secs(30))?;
    let _ = std::fs::remove_file(&ready);

    let sensors_args = SensorsArgs {
        target: args.target.clone(),
        track: Some(track.clone()),
        seed: args.seed,
        lockstep: args.time_scale.is_none(),
        time_scale: args.time_scale.unwrap_or(1.0),
        driver: Some(driver),
        laps: Some(1),
        duration: None,
        wait_for_trainer: false,
    };
    tracing::info!(track = %track.display(), %driver, "driving one lap");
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

    let recording = Recording::read(&mcap, Some(&args.target.car), false)?;
    let summary = summarise(&recording)?;
    std::fs::write(
        &summary_path,
        serde_json::to_string_pretty(&summary)? + "\n",
    )
    .with_context(|| format!("cannot write {}", summary_path.display()))?;
    Ok((mcap, summary))
}

/// `fastrlap demo`.
pub fn run_demo(args: DemoArgs) -> Result<()> {
    if !args.teleop {
        return run(args.lap, DriverKind::Demo, "demo");
    }
    let (mcap, summary) = record_teleop(&args)?;
    print_summary("demo", &args.lap, &mcap, &summary);
    Ok(())
}

fn print_summary(name: &str, args: &LapArgs, mcap: &std::path::Path, summary: &LapSummary) {
    let place = args
        .track
        .as_ref()
        .map_or(format!("car {}", args.target.car), |t| {
            t.display().to_string()
        });
    println!(
        "{name} lap on {place}: {:.2} s, {:.1} m, {} collision(s), {} frames ({} dropped) -> {}",
        summary.lap_time_s,
        summary.distance_m,
        summary.collisions,
        summary.frames,
        summary.dropped_frames,
        mcap.display()
    );
}

/// `fastrlap expert` (and the scripted `fastrlap demo`).
pub fn run(args: LapArgs, driver: DriverKind, name: &str) -> Result<()> {
    let (mcap, summary) = record(&args, driver, name)?;
    print_summary(name, &args, &mcap, &summary);
    Ok(())
}

/// Summarises a person's lap: from the first recorded frame to the last, with distance and
/// collisions from the ground truth where there is one (the simulator), else from the pose
/// estimates and the telemetry.
pub fn summarise_teleop(recording: &Recording) -> Result<LapSummary> {
    let (first, last) = match (recording.states.first(), recording.states.last()) {
        (Some(f), Some(l)) if l.seq > f.seq => (f, l),
        _ => bail!("the recording holds less than two states: was the record button held?"),
    };
    let (distance_m, collisions) = match (recording.truth.first(), recording.truth.last()) {
        (Some(a), Some(b)) => (b.distance_m - a.distance_m, b.collisions - a.collisions),
        _ => {
            let d = recording
                .states
                .windows(2)
                .map(|w| {
                    let (a, b) = (w[0].pose, w[1].pose);
                    f64::from((b[0] - a[0]).hypot(b[1] - a[1]))
                })
                .sum();
            let c = recording
                .telemetry
                .iter()
                .filter(|t| t.kind == TelemetryKind::Collision.name())
                .count() as u32;
            (d, c)
        }
    };
    Ok(LapSummary {
        lap_time_s: last.sensor_time_s - first.sensor_time_s,
        distance_m,
        collisions,
        frames: recording.camera_frames,
        dropped_frames: (last.seq - first.seq + 1).saturating_sub(recording.camera_frames as u64),
    })
}

/// Why a person's demo lap ended.
#[derive(Debug, Clone, Copy, PartialEq)]
enum LapEnd {
    BackAtStart,
    RecordReleased,
}

/// `fastrlap demo --teleop`: a person drives; the recorder runs while the record button
/// is held, and the lap ends back at the start (the simulator) or when it is released.
pub fn record_teleop(args: &DemoArgs) -> Result<(PathBuf, LapSummary)> {
    let lap = &args.lap;
    let config = lap.target.load()?;
    let car = config.car(&lap.target.car)?;
    let simulated = car.backend == fastrlap_core::config::Backend::Sim;
    std::fs::create_dir_all(&lap.out)
        .with_context(|| format!("cannot create {}", lap.out.display()))?;
    let mcap = lap.out.join("demo.mcap");
    let summary_path = lap.out.join("demo.json");
    let ready = lap.out.join(".demo.recorder-ready");
    let _ = std::fs::remove_file(&ready);
    if simulated && lap.track.is_none() {
        bail!("car {:?} is simulated: give its --track", lap.target.car);
    }
    let mut services = crate::teleop::launch_beside(
        &config,
        &crate::teleop::Setting {
            target: &lap.target,
            track: lap.track.as_deref(),
            seed: lap.seed,
            time_scale: lap.time_scale.unwrap_or(1.0),
            live: args.live.as_deref(),
        },
    )?;
    let bus = fastrlap_core::bus::Bus::open(&lap.target.car, "fastrlap-demo")?;
    let input = crate::teleop::Input::open(&config.teleop, args.joystick.clone(), args.keyboard)?;
    let mut teleop = crate::teleop::Teleop::new(&bus, &config, &lap.target.car, input)?;
    let states = bus.subscriber()?;
    let telemetry = bus.subscriber::<fastrlap_core::messages::TelemetryEvent>()?;
    let waitset = bus.waitset()?;
    let _guard = fastrlap_core::bus::attach(&waitset, [states.listener()])?;
    println!(
        "demo lap by teleop: hold the deadman to drive, hold record while you drive the lap{}",
        if simulated {
            "; it ends back at the start"
        } else {
            "; release it at the end"
        }
    );
    let start = std::time::Instant::now();
    let mut recorder: Option<Service> = None;
    let mut recording = false;
    let end = loop {
        teleop.tick(&states)?;
        let wants = teleop.controls.record;
        if wants && recorder.is_none() {
            tracing::info!("record pressed: starting the recorder");
            recorder = Some(Service::launch(&RecorderArgs {
                target: lap.target.clone(),
                out: mcap.clone(),
                ready_file: Some(ready.clone()),
            })?);
        }
        if let Some(r) = recorder.as_mut() {
            if let Some(status) = r.try_wait()? {
                bail!("fastrlap-recorder ended ({status}) during the lap");
            }
            if !recording && ready.exists() {
                tracing::info!("recording the demo lap");
                recording = true;
                // Laps from before the recording do not end it.
                while telemetry.receive()?.is_some() {}
            }
        }
        if recording {
            let mut back = false;
            while let Some(e) = telemetry.receive()? {
                back |= e.payload().telemetry_kind() == Some(TelemetryKind::LapCompleted);
            }
            if back {
                break LapEnd::BackAtStart;
            }
            if !wants {
                break LapEnd::RecordReleased;
            }
        }
        if teleop.controls.quit {
            bail!("quit before the lap was recorded");
        }
        if start.elapsed() > Duration::from_secs(lap.timeout_s) {
            bail!("no demo lap recorded within {} s", lap.timeout_s);
        }
        for s in &mut services {
            if let Some(status) = s.try_wait()? {
                bail!("a service of the demo lap ended ({status})");
            }
        }
        if !crate::teleop::wait_input(&bus, &waitset, crate::teleop::INPUT_EVERY)? {
            bail!("interrupted before the lap was recorded");
        }
    };
    tracing::info!(?end, "demo lap done");
    teleop.stop()?;
    let mut recorder = recorder.context("the recorder never started")?;
    let status = recorder.stop(Duration::from_secs(30))?;
    if !status.success() {
        bail!("fastrlap-recorder failed ({status})");
    }
    let _ = std::fs::remove_file(&ready);
    for mut s in services {
        s.stop(Duration::from_secs(10))?;
    }
    let recording = Recording::read(&mcap, Some(&lap.target.car), false)?;
    let summary = summarise_teleop(&recording)?;
    std::fs::write(
        &summary_path,
        serde_json::to_string_pretty(&summary)? + "\n",
    )
    .with_context(|| format!("cannot write {}", summary_path.display()))?;
    Ok((mcap, summary))
}
