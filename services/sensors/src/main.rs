//! `fastrlap-sensors`: the sensors service (see the library for what it does).

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;
use fastrlap_core::bus::Bus;
use fastrlap_core::config::Config;
use fastrlap_sensors::{Options, Pacing, run};
use fastrlap_sim::DriverKind;

#[derive(Parser)]
#[command(
    name = "fastrlap-sensors",
    version,
    about = "Owns the vehicle: publishes camera frames and state, applies commands",
    long_about = "Owns the vehicle: publishes camera frames, vehicle state and (in the simulator) \
        ground truth on the car's iceoryx2 bus at the configured rate, and applies the newest \
        command each step. With no command for command_timeout_ms it brakes to a stop. \
        Stops on SIGINT/SIGTERM, or after --laps / --duration."
)]
struct Args {
    /// Configuration file [default: $FASTRLAP_CONFIG or config/fastrlap.toml].
    #[arg(long)]
    config: Option<PathBuf>,
    /// Car name: its [cars.NAME] table in the config, and its topics fastrlap/NAME/...
    #[arg(long, default_value = "sim")]
    car: String,
    /// Track file for the simulator backend.
    #[arg(long)]
    track: PathBuf,
    /// Seed of the simulator's sensor noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Advance one step only when the command answering the last frame has arrived
    /// (deterministic, as fast as the consumers allow) instead of on the clock.
    #[arg(long, conflicts_with = "time_scale")]
    lockstep: bool,
    /// On the clock, this many times faster than real time (simulator only).
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Drive with a scripted driver (demo or expert) through the command topic.
    #[arg(long, value_parser = parse_driver)]
    driver: Option<DriverKind>,
    /// Stop after this many ground-truth laps.
    #[arg(long)]
    laps: Option<usize>,
    /// Stop after this many simulated seconds.
    #[arg(long)]
    duration: Option<f64>,
    /// With --lockstep: step only as fast as the trainer keeps up with its fixed updates
    /// per step (`fastrlap-trainer serve --updates-per-step`), through the uplink.
    #[arg(long, requires = "lockstep")]
    wait_for_trainer: bool,
}

fn parse_driver(s: &str) -> Result<DriverKind, String> {
    s.parse()
}

fn main() {
    fastrlap_core::logging::init();
    fastrlap_core::logging::exit_on_error("fastrlap-sensors", real_main(Args::parse()));
}

fn real_main(args: Args) -> Result<()> {
    if !(args.time_scale > 0.0 && args.time_scale.is_finite()) {
        anyhow::bail!(
            "--time-scale must be a positive number, got {}",
            args.time_scale
        );
    }
    let config = Config::load(args.config.as_deref())?;
    config.car(&args.car)?;
    let bus = Bus::open(&args.car, "fastrlap-sensors")?;
    let summary = run(
        &bus,
        &config,
        Options {
            car: args.car,
            track: args.track,
            seed: args.seed,
            pacing: if args.lockstep {
                Pacing::Lockstep
            } else {
                Pacing::Realtime {
                    time_scale: args.time_scale,
                }
            },
            driver: args.driver,
            laps: args.laps,
            duration_s: args.duration,
            // A batch in the making and one in flight may still be on their way.
            wait_for_trainer: args
                .wait_for_trainer
                .then_some(2 * config.uplink.batch_steps as u64),
        },
    )?;
    tracing::info!(
        frames = summary.frames,
        commands = summary.commands,
        laps = ?summary.lap_times_s,
        collisions = summary.collisions,
        sim_time_s = summary.sim_time_s,
        "sensors stopped"
    );
    Ok(())
}
