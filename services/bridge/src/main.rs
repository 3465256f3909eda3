//! `fastrlap-bridge`: the live view for Foxglove (see the library).

use anyhow::Result;
use clap::Parser;
use fastrlap_bridge::BridgeArgs;
use fastrlap_core::bus::Bus;
use fastrlap_core::config::RealtimeSettings;
use fastrlap_core::systemd::Notifier;

/// The live view runs behind the control loop: on a car's few cores a viewer must never
/// make a command late.
const NICE: i32 = 10;

fn main() {
    fastrlap_core::logging::init();
    // Before the server's threads start: they inherit it.
    fastrlap_core::realtime::apply(
        "bridge",
        &RealtimeSettings {
            nice: Some(NICE),
            ..RealtimeSettings::default()
        },
    );
    fastrlap_core::logging::exit_on_error("fastrlap-bridge", real_main(BridgeArgs::parse()));
}

fn real_main(args: BridgeArgs) -> Result<()> {
    let bus = Bus::open(&args.car, "fastrlap-bridge")?;
    fastrlap_bridge::serve(&bus, &args, |port| {
        // Under systemd (Type=notify): started once it listens.
        if let Err(e) =
            Notifier::from_env().notify(&format!("READY=1\nSTATUS=serving on port {port}"))
        {
            tracing::warn!("cannot tell systemd the bridge is ready: {e}");
        }
        match &args.ready_file {
            // The port, for whoever asked for port 0.
            Some(p) => std::fs::write(p, format!("{port}\n"))
                .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", p.display())),
            None => Ok(()),
        }
    })
}
