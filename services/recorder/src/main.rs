//! `fastrlap-recorder`: records a car's bus to MCAP (see the library).

use anyhow::Result;
use clap::Parser;
use fastrlap_core::bus::Bus;
use fastrlap_recorder::RecorderArgs;

fn main() {
    fastrlap_core::logging::init();
    fastrlap_core::logging::exit_on_error("fastrlap-recorder", real_main(RecorderArgs::parse()));
}

fn real_main(args: RecorderArgs) -> Result<()> {
    let config = args.target.load()?;
    fastrlap_core::realtime::apply("recorder", &config.realtime.recorder);
    let bus = Bus::open(&args.target.car, "fastrlap-recorder")?;
    let stats = fastrlap_recorder::record(&bus, &args.out, || match &args.ready_file {
        Some(p) => std::fs::write(p, b"ready\n")
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", p.display())),
        None => Ok(()),
    })?;
    if stats.camera.dropped > 0 {
        tracing::warn!(dropped = stats.camera.dropped, "camera frames were dropped");
    }
    Ok(())
}
