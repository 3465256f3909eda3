//! `--live`: the live view for Foxglove (`fastrlap-bridge`) beside whatever drives.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use fastrlap_bridge::BridgeArgs;

use crate::procs::{Service, wait_for_file};

/// `--live` with no address.
pub const DEFAULT_ADDR: &str = fastrlap_bridge::DEFAULT_LISTEN;

/// Starts the bridge for `car` on `addr` and waits until it listens.
pub fn launch(car: &str, addr: &str, checkpoints: Option<PathBuf>) -> Result<Service> {
    fastrlap_bridge::parse_listen(addr)?;
    let ready = std::env::temp_dir().join(format!(
        "fastrlap-bridge-{car}-{}.ready",
        std::process::id()
    ));
    let _ = std::fs::remove_file(&ready);
    let mut bridge = Service::launch(&BridgeArgs {
        car: car.to_string(),
        listen: addr.to_string(),
        checkpoints,
        client_queue: 64,
        ready_file: Some(ready.clone()),
    })?;
    wait_for_file(&mut bridge, &ready, Duration::from_secs(30))?;
    let _ = std::fs::remove_file(&ready);
    tracing::info!("live view on ws://{addr}: open Foxglove and load config/foxglove-layout.json");
    Ok(bridge)
}
