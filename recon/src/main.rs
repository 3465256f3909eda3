//! `fastrlap-import-recon`: RECON's HDF5 trajectories into a prior dataset folder. A binary
//! of its own, so that only it links libhdf5.

use anyhow::Result;
use clap::Parser;
use fastrlap_recon::{ImportOptions, import};

/// Converts RECON (HDF5 files of a Clearpath Jackal: images/rgb_left JPEGs,
/// jackal/position, jackal/yaw, jackal/linear_velocity, jackal/angular_velocity,
/// commands/linear_velocity, commands/angular_velocity, optionally imu/linear_acceleration
/// and collision/any) into a dataset folder like `fastrlap-trainer dataset generate`'s,
/// for `fastrlap-trainer pretrain --data`.
#[derive(Parser)]
#[command(name = "fastrlap-import-recon", version)]
struct Args {
    #[command(flatten)]
    options: ImportOptions,
}

fn main() {
    fastrlap_core::logging::init();
    fastrlap_core::logging::exit_on_error("fastrlap-import-recon", run(Args::parse().options));
}

fn run(opts: ImportOptions) -> Result<()> {
    let m = import(&opts, |done, total| {
        tracing::info!("converted {done} of {total} files");
    })?;
    tracing::info!(
        out = %opts.out.display(),
        drives = m.drives.len(),
        steps = m.steps(),
        "RECON converted"
    );
    Ok(())
}
