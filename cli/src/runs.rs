//! `fastrlap checkpoints` and `fastrlap run`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_core::config::Config;
use fastrlap_core::launch::CarArgs;
use fastrlap_core::recording::Recording;
use fastrlap_practice::checkpoints::{Checkpoints, extract};

use crate::stack::{RunReport, StackOptions};

#[derive(Args)]
pub struct CheckpointArgs {
    /// A demo recording (from `fastrlap demo`).
    #[arg(long)]
    demo: PathBuf,
    /// Distance between checkpoints along the lap, m [default: 18, at least 3 checkpoints].
    #[arg(long)]
    spacing: Option<f32>,
    /// Output checkpoints file (TOML).
    #[arg(long)]
    out: PathBuf,
    /// Configuration file (for the goal radius).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The car in the recording [default: the only one].
    #[arg(long)]
    car: Option<String>,
}

/// Checkpoints from a demo recording's pose estimates (as the car itself knows them: never
/// ground truth).
pub fn checkpoints_from_demo(
    demo: &Path,
    car: Option<&str>,
    spacing: Option<f32>,
    config: &Config,
) -> Result<Checkpoints> {
    let rec = Recording::read(demo, car, false)?;
    if rec.states.is_empty() {
        bail!("{} holds no vehicle states", demo.display());
    }
    let path: Vec<[f32; 2]> = rec.states.iter().map(|s| [s.pose[0], s.pose[1]]).collect();
    let points = extract(&path, spacing, config.controller.goal_radius_m)?;
    Ok(Checkpoints {
        format: 1,
        source: demo.display().to_string(),
        points,
    })
}

pub fn checkpoints(args: CheckpointArgs) -> Result<()> {
    let config = Config::load(args.config.as_deref())?;
    let c = checkpoints_from_demo(&args.demo, args.car.as_deref(), args.spacing, &config)?;
    c.save(&args.out)?;
    println!(
        "{}: {} checkpoints from {}",
        args.out.display(),
        c.points.len(),
        args.demo.display()
    );
    for (i, p) in c.points.iter().enumerate() {
        println!("  {i}: ({:.2}, {:.2})", p[0], p[1]);
    }
    let configured = config.controller.goal_radius_m;
    let reach = fastrlap_practice::checkpoints::goal_radius(&c.points, configured);
    if reach.radius_m < configured || reach.crowded {
        println!(
            "each reached within {:.2} m, not {configured} m: consecutive checkpoints are close \
             together{}",
            reach.radius_m,
            if reach.crowded {
                " (too close: one place may reach two; a larger --spacing serves better)"
            } else {
                ""
            }
        );
    }
    Ok(())
}

#[derive(Args)]
pub struct RunArgs {
    /// Track file (format 1).
    #[arg(long)]
    track: PathBuf,
    /// Checkpoints file (from `fastrlap checkpoints`).
    #[arg(long)]
    checkpoints: PathBuf,
    /// Actor model (ONNX).
    #[arg(long)]
    actor: PathBuf,
    /// Simulated minutes to drive.
    #[arg(long, default_value_t = 1.0)]
    minutes: f64,
    /// Advance in lockstep (deterministic, as fast as the processes allow) instead of in
    /// real time.
    #[arg(long)]
    lockstep: bool,
    /// Act with the policy's mean.
    #[arg(long)]
    eval: bool,
    #[command(flatten)]
    target: CarArgs,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

pub fn print_report(r: &RunReport, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(r)?);
        return Ok(());
    }
    let laps: Vec<String> = r.lap_times_s.iter().map(|t| format!("{t:.2}")).collect();
    println!(
        "{:.0} s simulated: {} lap(s) [{}] s, {} collision(s), {:.1} m driven",
        r.sim_time_s,
        r.lap_times_s.len(),
        laps.join(", "),
        r.collisions,
        r.distance_m
    );
    println!(
        "controller: {} lap(s) at checkpoints, {} collision(s) detected, {} commands ({} stop)",
        r.checkpoint_laps, r.detected_collisions, r.commands, r.stop_commands
    );
    println!(
        "loop: {} frames ({} dropped), frame->command p50 {:.0} us, p99 {:.0} us, max {:.0} us, period jitter p99 {:.0} us",
        r.frames,
        r.frames_dropped,
        r.frame_to_command_p50_us,
        r.frame_to_command_p99_us,
        r.frame_to_command_max_us,
        r.period_jitter_p99_us
    );
    Ok(())
}

pub fn run(args: RunArgs) -> Result<()> {
    crate::load_track(&args.track)?;
    Checkpoints::load(&args.checkpoints)?;
    let config = args.target.load()?;
    config.car(&args.target.car)?;
    if !(args.minutes.is_finite() && args.minutes > 0.0) {
        bail!("--minutes must be positive");
    }
    let options = StackOptions {
        target: args.target,
        track: args.track,
        actor: args
            .actor
            .canonicalize()
            .with_context(|| format!("no actor at {}", args.actor.display()))?,
        checkpoints: args.checkpoints,
        seed: args.seed,
        lockstep: args.lockstep,
        eval: args.eval,
        duration_s: args.minutes * 60.0,
    };
    let report = crate::stack::run(&options, 1.0 / config.sensors.rate_hz)?;
    print_report(&report, args.json)
}
