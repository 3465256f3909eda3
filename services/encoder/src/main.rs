//! `fastrlap-encoder`: the encoder service (see the library).

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;
use fastrlap_core::bus::Bus;
use fastrlap_core::config::Config;
use fastrlap_encoder::{Options, load_encoder, run};

#[derive(Parser)]
#[command(
    name = "fastrlap-encoder",
    version,
    about = "Turns camera frames into features with the frozen conv encoder (ONNX)",
    long_about = "Subscribes the car's camera frames, keeps the last three, runs the frozen \
        conv encoder through ONNX Runtime and publishes 1568 features per frame with the \
        frame's stamp. Stops on SIGINT/SIGTERM."
)]
struct Args {
    /// Configuration file [default: $FASTRLAP_CONFIG or config/fastrlap.toml].
    #[arg(long)]
    config: Option<PathBuf>,
    /// Car name: its topics fastrlap/NAME/...
    #[arg(long, default_value = "sim")]
    car: String,
    /// Encoder model [default: the config's [encoder] model].
    #[arg(long)]
    model: Option<PathBuf>,
    /// Never drop features when a consumer falls behind (lockstep simulation).
    #[arg(long)]
    lockstep: bool,
    /// Ablation: publish the pose estimate as the features instead of encoding frames.
    #[arg(long)]
    state_based: bool,
}

fn main() {
    fastrlap_core::logging::init();
    fastrlap_core::logging::exit_on_error("fastrlap-encoder", real_main(Args::parse()));
}

fn real_main(args: Args) -> Result<()> {
    let config = Config::load(args.config.as_deref())?;
    config.car(&args.car)?;
    let options = Options {
        model: args.model,
        lossless: args.lockstep,
        state_based: args.state_based,
    };
    // The model is loaded and warmed up before joining the bus: no frame waits for it.
    let encoder = load_encoder(&config, &options)?;
    let bus = Bus::open(&args.car, "fastrlap-encoder")?;
    run(&bus, encoder, &options)
}
