//! `fastrlap status`: what a person checks on the car. Listens to the services' heartbeats
//! on the car's bus for a moment and shows, for each onboard service, whether it is alive,
//! its rate, what it is doing, its last error, and the actor the controller runs.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::Result;
use clap::Args;
use fastrlap_core::bus::Bus;
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::health::{ALIVE_WITHIN, BEAT_EVERY, OnboardService};
use fastrlap_core::messages::Heartbeat;
use serde::Serialize;

#[derive(Args)]
pub struct StatusArgs {
    /// Car name: its topics fastrlap/NAME/...
    #[arg(long, default_value = "sim")]
    car: String,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct ServiceStatus {
    service: &'static str,
    /// A heartbeat within the last second.
    alive: bool,
    /// Age of its newest heartbeat, ms; absent if none was seen.
    last_beat_ms: Option<u64>,
    pid: Option<u32>,
    ready: bool,
    rate_hz: f64,
    /// How long ago it last did its work, ms.
    idle_ms: Option<u64>,
    status: String,
    errors: u32,
    last_error: Option<String>,
    last_error_age_s: Option<f64>,
    model_version: Option<u64>,
}

#[derive(Serialize)]
struct Status {
    car: String,
    all_alive: bool,
    /// The actor the controller runs.
    actor_version: Option<u64>,
    services: Vec<ServiceStatus>,
}

/// Listens this long: each live service beats several times meanwhile.
const LISTEN: Duration = Duration::from_millis(3 * BEAT_EVERY.as_millis() as u64);

pub fn run(args: StatusArgs) -> Result<()> {
    let bus = Bus::open(&args.car, "fastrlap-status")?;
    let beats = bus.subscriber::<Heartbeat>()?;
    let mut newest: BTreeMap<OnboardService, Heartbeat> = BTreeMap::new();
    let until = Instant::now() + LISTEN;
    loop {
        while let Some(sample) = beats.receive()? {
            let beat = *sample.payload();
            let Some(service) = OnboardService::from_u32(beat.service) else {
                continue;
            };
            let newer = newest
                .get(&service)
                .is_none_or(|b| b.stamp.capture_ns <= beat.stamp.capture_ns);
            if newer {
                newest.insert(service, beat);
            }
        }
        if Instant::now() >= until || !bus.sleep(Duration::from_millis(20)) {
            break;
        }
    }
    let now = monotonic_ns();
    let services: Vec<ServiceStatus> = OnboardService::ALL
        .into_iter()
        .map(|service| match newest.get(&service) {
            Some(b) => {
                let age = now.saturating_sub(b.stamp.capture_ns);
                ServiceStatus {
                    service: service.name(),
                    alive: age <= ALIVE_WITHIN.as_nanos() as u64,
                    last_beat_ms: Some(age / 1_000_000),
                    pid: Some(b.pid),
                    ready: b.ready == 1,
                    rate_hz: b.rate_hz,
                    idle_ms: Some(b.idle_ms),
                    status: b.status().to_string(),
                    errors: b.errors,
                    last_error: (b.error_len > 0).then(|| b.last_error().to_string()),
                    last_error_age_s: (b.last_error_ns > 0)
                        .then(|| now.saturating_sub(b.last_error_ns) as f64 * 1e-9),
                    model_version: (b.model_version > 0).then_some(b.model_version),
                }
            }
            None => ServiceStatus {
                service: service.name(),
                alive: false,
                last_beat_ms: None,
                pid: None,
                ready: false,
                rate_hz: 0.0,
                idle_ms: None,
                status: "no heartbeat".into(),
                errors: 0,
                last_error: None,
                last_error_age_s: None,
                model_version: None,
            },
        })
        .collect();
    let status = Status {
        car: args.car,
        all_alive: services.iter().all(|s| s.alive),
        actor_version: services
            .iter()
            .find(|s| s.service == OnboardService::Controller.name() && s.alive)
            .and_then(|s| s.model_version),
        services,
    };
    if args.json {
        println!("{}", serde_json::to_string(&status)?);
    } else {
        print_table(&status);
    }
    if !status.all_alive {
        // Scripts and health checks read the exit status; the report is already printed.
        std::process::exit(3);
    }
    Ok(())
}

fn print_table(status: &Status) {
    println!(
        "car {}: {}; actor version {}",
        status.car,
        if status.all_alive {
            "every onboard service alive"
        } else {
            "NOT every onboard service is alive"
        },
        status
            .actor_version
            .map_or("unknown".to_string(), |v| v.to_string())
    );
    for s in &status.services {
        let state = match (s.alive, s.last_beat_ms) {
            (true, _) if s.ready => "alive".to_string(),
            (true, _) => "starting".to_string(),
            (false, Some(ms)) => format!("DEAD (last beat {:.1} s ago)", ms as f64 / 1e3),
            (false, None) => "DEAD (no heartbeat)".to_string(),
        };
        let pid = s.pid.map_or(String::new(), |p| format!("pid {p}"));
        println!(
            "  {:<11} {:<28} {:>9} {:>7.1}/s  {}",
            s.service, state, pid, s.rate_hz, s.status
        );
        if let Some(e) = &s.last_error {
            println!(
                "  {:<11} last error {:.0} s ago ({} in all): {e}",
                "",
                s.last_error_age_s.unwrap_or(0.0),
                s.errors
            );
        }
    }
}
