//! `fastrlap-uplink`: the car's end of the link to the trainer (see the library).

use anyhow::Result;
use clap::Parser;
use fastrlap_core::bus::Bus;
use fastrlap_uplink::{Options, UplinkArgs, resolve_paths, run};

fn main() {
    fastrlap_core::logging::init();
    fastrlap_core::logging::exit_on_error("fastrlap-uplink", real_main(UplinkArgs::parse()));
}

fn real_main(args: UplinkArgs) -> Result<()> {
    let config = args.target.load()?;
    config.car(&args.target.car)?;
    fastrlap_core::realtime::apply("uplink", &config.realtime.uplink);
    let (spool_dir, models_dir, public_key) = resolve_paths(&config);
    let mut zenoh = config.resolve_zenoh(&config.uplink.zenoh);
    if !args.connect.is_empty() {
        zenoh.connect = args.connect;
    }
    let options = Options {
        spool_dir: args
            .spool
            .unwrap_or_else(|| spool_dir.join(&args.target.car)),
        models_dir: args
            .models
            .unwrap_or_else(|| models_dir.join(&args.target.car)),
        public_key: args.public_key.unwrap_or(public_key),
        zenoh,
        uplink: config.uplink.clone(),
        car: args.target.car,
    };
    let bus = Bus::open(&options.car, "fastrlap-uplink")?;
    run(&bus, &options)
}
