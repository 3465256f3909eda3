//! `fastrlap-uplink`: the car's end of the link to the trainer (see the library).

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;
use fastrlap_core::bus::Bus;
use fastrlap_core::config::Config;
use fastrlap_uplink::{Options, resolve_paths, run};

#[derive(Parser)]
#[command(
    name = "fastrlap-uplink",
    version,
    about = "Ships step records to the trainer over zenoh and brings back signed actors",
    long_about = "Subscribes the controller's step records and telemetry, batches them, \
        keeps every batch in a disk spool until the trainer acknowledges it (so a dropped \
        link or a crash loses nothing) and publishes them on fastrlap/CAR/steps and \
        fastrlap/CAR/telemetry. Actors on fastrlap/CAR/actor are loaded only if the \
        trainer's key signed them. Stops on SIGINT/SIGTERM; the spool stays."
)]
struct Args {
    /// Configuration file [default: $FASTRLAP_CONFIG or config/fastrlap.toml].
    #[arg(long)]
    config: Option<PathBuf>,
    /// Car name: its topics fastrlap/NAME/...
    #[arg(long, default_value = "sim")]
    car: String,
    /// Zenoh endpoint of the trainer, e.g. tcp/192.168.1.10:7447 (repeatable)
    /// [default: the config's [uplink.zenoh] connect].
    #[arg(long)]
    connect: Vec<String>,
    /// Spool folder [default: the config's [uplink] spool_dir, then CAR].
    #[arg(long)]
    spool: Option<PathBuf>,
    /// Folder for verified actors [default: the config's [uplink] models_dir, then CAR].
    #[arg(long)]
    models: Option<PathBuf>,
    /// The trainer's public key [default: the config's [uplink] public_key].
    #[arg(long)]
    public_key: Option<PathBuf>,
}

fn main() {
    fastrlap_core::logging::init();
    fastrlap_core::logging::exit_on_error("fastrlap-uplink", real_main(Args::parse()));
}

fn real_main(args: Args) -> Result<()> {
    let config = Config::load(args.config.as_deref())?;
    config.car(&args.car)?;
    let (spool_dir, models_dir, public_key) = resolve_paths(&config);
    let mut zenoh = config.uplink.zenoh.clone();
    if !args.connect.is_empty() {
        zenoh.connect = args.connect;
    }
    let options = Options {
        spool_dir: args.spool.unwrap_or_else(|| spool_dir.join(&args.car)),
        models_dir: args.models.unwrap_or_else(|| models_dir.join(&args.car)),
        public_key: args.public_key.unwrap_or(public_key),
        zenoh,
        uplink: config.uplink.clone(),
        car: args.car,
    };
    let bus = Bus::open(&options.car, "fastrlap-uplink")?;
    run(&bus, &options)
}
