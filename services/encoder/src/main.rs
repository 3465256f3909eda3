//! `fastrlap-encoder`: the encoder service (see the library).

use anyhow::Result;
use clap::Parser;
use fastrlap_core::bus::Bus;
use fastrlap_encoder::{EncoderArgs, Options, load_encoder, run};

fn main() {
    fastrlap_core::logging::init();
    fastrlap_core::logging::exit_on_error("fastrlap-encoder", real_main(EncoderArgs::parse()));
}

fn real_main(args: EncoderArgs) -> Result<()> {
    let config = args.target.load()?;
    config.car(&args.target.car)?;
    fastrlap_core::realtime::apply("encoder", &config.realtime.encoder);
    let options = Options {
        model: args.model,
        lossless: args.lockstep,
        state_based: args.state_based,
    };
    // The model is loaded and warmed up before joining the bus: no frame waits for it.
    let encoder = load_encoder(&config, &options)?;
    let bus = Bus::open(&args.target.car, "fastrlap-encoder")?;
    run(&bus, encoder, &options)
}
