//! `fastrlap-controller`: the controller service (see the library).

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;
use fastrlap_controller::practice;
use fastrlap_controller::service::{Options, run};
use fastrlap_core::bus::Bus;
use fastrlap_core::config::Config;

#[derive(Parser)]
#[command(
    name = "fastrlap-controller",
    version,
    about = "The 10 Hz loop: practising state machine, reward and actor (ONNX)",
    long_about = "Each tick on new features: drives towards the current checkpoint with the \
        actor (sampled, or its mean with --eval), squashed around the previous action; detects \
        collisions and getting stuck and recovers with a scripted reverse; stops the car when \
        features or state go stale. Publishes commands, step records and telemetry; swaps in a \
        new actor when the model topic announces a checked file. Stops on SIGINT/SIGTERM."
)]
struct Args {
    /// Configuration file [default: $FASTRLAP_CONFIG or config/fastrlap.toml].
    #[arg(long)]
    config: Option<PathBuf>,
    /// Car name: its [cars.NAME] table, and its topics fastrlap/NAME/...
    #[arg(long, default_value = "sim")]
    car: String,
    /// The actor model (ONNX) to start with.
    #[arg(long)]
    actor: PathBuf,
    /// Checkpoints file (from `fastrlap checkpoints`).
    #[arg(long)]
    checkpoints: PathBuf,
    /// Act with the policy's mean (no exploration noise).
    #[arg(long)]
    eval: bool,
    /// Seed of the exploration noise and the recovery steering.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Lockstep simulation: never drop commands, steps or telemetry, and no wall-clock
    /// watchdog (the car waits for each command).
    #[arg(long)]
    lockstep: bool,
    /// Ablation: no scripted pseudo-resets after collisions or getting stuck.
    #[arg(long)]
    no_pseudo_resets: bool,
    /// Number of the first step record: a restarted controller continues where the last
    /// one stopped, since the uplink and trainer count each step number once.
    #[arg(long, default_value_t = 0)]
    first_step: u64,
}

fn main() {
    fastrlap_core::logging::init();
    fastrlap_core::logging::exit_on_error("fastrlap-controller", real_main(Args::parse()));
}

fn real_main(args: Args) -> Result<()> {
    let config = Config::load(args.config.as_deref())?;
    let car = config.car(&args.car)?.clone();
    let bus = Bus::open(&args.car, "fastrlap-controller")?;
    run(
        &bus,
        &config,
        &car,
        &Options {
            car: args.car,
            actor: args.actor,
            checkpoints: args.checkpoints,
            eval: args.eval,
            seed: args.seed,
            lossless: args.lockstep,
            first_step: args.first_step,
            practice: practice::Options {
                pseudo_resets: !args.no_pseudo_resets,
            },
        },
    )
}
