//! `fastrlap-controller`: the controller service (see the library).

use anyhow::Result;
use clap::Parser;
use fastrlap_controller::ControllerArgs;
use fastrlap_controller::service::{Options, run};
use fastrlap_core::bus::Bus;
use fastrlap_practice::machine;

fn main() {
    fastrlap_core::logging::init();
    fastrlap_core::logging::exit_on_error(
        "fastrlap-controller",
        real_main(ControllerArgs::parse()),
    );
}

fn real_main(args: ControllerArgs) -> Result<()> {
    let config = args.target.load()?;
    let car = config.car(&args.target.car)?.clone();
    fastrlap_core::realtime::apply("controller", &config.realtime.controller);
    let bus = Bus::open(&args.target.car, "fastrlap-controller")?;
    run(
        &bus,
        &config,
        &car,
        &Options {
            car: args.target.car,
            actor: args.actor,
            checkpoints: args.checkpoints,
            eval: args.eval,
            seed: args.seed,
            lossless: args.lockstep,
            first_step: args.first_step,
            practice: machine::Options {
                pseudo_resets: !args.no_pseudo_resets,
            },
        },
    )
}
