//! `fastrlap-sensors`: the sensors service (see the library for what it does).

use anyhow::Result;
use clap::Parser;
use fastrlap_core::bus::Bus;
use fastrlap_sensors::{Options, Pacing, SensorsArgs, run};

fn main() {
    fastrlap_core::logging::init();
    fastrlap_core::logging::exit_on_error("fastrlap-sensors", real_main(SensorsArgs::parse()));
}

fn real_main(args: SensorsArgs) -> Result<()> {
    if !(args.time_scale > 0.0 && args.time_scale.is_finite()) {
        anyhow::bail!(
            "--time-scale must be a positive number, got {}",
            args.time_scale
        );
    }
    let config = args.target.load()?;
    config.car(&args.target.car)?;
    fastrlap_core::realtime::apply("sensors", &config.realtime.sensors);
    let bus = Bus::open(&args.target.car, "fastrlap-sensors")?;
    let summary = run(
        &bus,
        &config,
        Options {
            car: args.target.car,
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
