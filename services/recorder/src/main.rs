//! `fastrlap-recorder`: records a car's bus to MCAP (see the library).

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;
use fastrlap_core::bus::Bus;

#[derive(Parser)]
#[command(
    name = "fastrlap-recorder",
    version,
    about = "Records every topic of a car's bus to an MCAP file (opens in Foxglove)",
    long_about = "Records camera frames, pose and state, commands, telemetry and simulator \
        ground truth of one car to an MCAP file with Foxglove schemas, each message at its \
        capture time. Runs until SIGINT/SIGTERM, then writes what is still queued and closes \
        the file."
)]
struct Args {
    /// Car whose topics fastrlap/NAME/... to record.
    #[arg(long, default_value = "sim")]
    car: String,
    /// MCAP file to write (replaced if it exists).
    #[arg(long)]
    out: PathBuf,
    /// Create this file once subscribed to every topic (lets a supervisor start the
    /// publishers only after the recorder is listening).
    #[arg(long)]
    ready_file: Option<PathBuf>,
}

fn main() {
    fastrlap_core::logging::init();
    fastrlap_core::logging::exit_on_error("fastrlap-recorder", real_main(Args::parse()));
}

fn real_main(args: Args) -> Result<()> {
    let bus = Bus::open(&args.car, "fastrlap-recorder")?;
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
