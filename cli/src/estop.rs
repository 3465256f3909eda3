//! `fastrlap estop`: latch or release a car's e-stop, from the car's machine (the bus) or
//! from the trainer's (zenoh, signed with the trainer's key), and wait until the car says
//! it holds.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_core::bus::{Bus, BusPublisher};
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::launch::CarArgs;
use fastrlap_core::messages::{EstopRequest, EstopSource, TelemetryKind, VehicleState};
use fastrlap_link::signing::ActorSigner;
use fastrlap_link::wire::{self, Kind, TelemetryBatch};
use fastrlap_link::{keys, session};
use zenoh::Wait;

#[derive(Args)]
pub struct EstopArgs {
    #[command(flatten)]
    pub target: CarArgs,
    /// Release the latch instead: the car then drives again on fresh commands only.
    #[arg(long)]
    pub release: bool,
    /// Why, for the logs, the telemetry and the recording.
    #[arg(long, default_value = "")]
    pub why: String,
    /// From the trainer's machine: send a signed order over zenoh on fastrlap/CAR/estop
    /// (the car's uplink verifies it with the trainer's public key) instead of the bus.
    #[arg(long)]
    pub remote: bool,
    /// With --remote: zenoh endpoint to connect to (repeatable) [default: the endpoints the
    /// trainer listens on, [trainer.zenoh] listen].
    #[arg(long, requires = "remote")]
    pub connect: Vec<String>,
    /// With --remote: the trainer's signing key [default: the config's [trainer]
    /// signing_key].
    #[arg(long, requires = "remote")]
    pub signing_key: Option<PathBuf>,
    /// Fail if the car has not confirmed within this many seconds.
    #[arg(long, default_value_t = 2.0)]
    pub timeout_s: f64,
}

/// Requests go out again this often until the car confirms.
const RESEND_EVERY: Duration = Duration::from_millis(100);

pub fn run(args: EstopArgs) -> Result<()> {
    if !(args.timeout_s > 0.0 && args.timeout_s.is_finite()) {
        bail!("--timeout-s must be a positive number of seconds");
    }
    let timeout = Duration::from_secs_f64(args.timeout_s);
    let what = if args.release { "released" } else { "latched" };
    if args.remote {
        remote(&args, timeout)?;
        println!(
            "e-stop {what} on car {:?} (confirmed by its telemetry)",
            args.target.car
        );
    } else {
        let state = local(&args, timeout)?;
        println!(
            "e-stop {what} on car {:?}: frame {}, wheel speed {:.2} m/s",
            args.target.car, state.stamp.seq, state.wheel_speed
        );
    }
    Ok(())
}

/// On the car's bus: sends the request until a state from the sensors service shows it.
fn local(args: &EstopArgs, timeout: Duration) -> Result<VehicleState> {
    let latch = !args.release;
    let bus = Bus::open(&args.target.car, "fastrlap-estop")?;
    let mut requests: BusPublisher<EstopRequest> = bus.publisher()?;
    let states = bus.subscriber::<VehicleState>()?;
    let start = Instant::now();
    let start_ns = monotonic_ns();
    let mut sent: Option<Instant> = None;
    loop {
        if sent.is_none_or(|t| t.elapsed() >= RESEND_EVERY) {
            requests.publish(|r, stamp| {
                *r = EstopRequest::new(latch, EstopSource::Command, &args.why);
                r.stamp = stamp;
            })?;
            sent = Some(Instant::now());
        }
        // Only a state captured after the request counts as the car's answer.
        while let Some(s) = states.receive()? {
            let s = *s.payload();
            if (s.estop != 0) == latch && s.stamp.capture_ns >= start_ns {
                return Ok(s);
            }
        }
        if start.elapsed() >= timeout {
            bail!(
                "no state from car {:?} shows the e-stop {} within {:.1} s: is its \
                 fastrlap-sensors running (fastrlap status --car {})?",
                args.target.car,
                if latch { "latched" } else { "released" },
                timeout.as_secs_f64(),
                args.target.car
            );
        }
        if !bus.sleep(Duration::from_millis(10)) {
            bail!("interrupted before the car confirmed");
        }
    }
}

/// Over zenoh from the trainer's machine: a freshly signed order every `RESEND_EVERY` until
/// the car's telemetry reports the change.
fn remote(args: &EstopArgs, timeout: Duration) -> Result<()> {
    let latch = !args.release;
    let config = args.target.load()?;
    let key = args
        .signing_key
        .clone()
        .unwrap_or_else(|| config.resolve(&config.trainer.signing_key));
    let signer = ActorSigner::load(&key).with_context(|| {
        format!(
            "e-stop orders are signed with the trainer's key {}",
            key.display()
        )
    })?;
    let mut zenoh = config.resolve_zenoh(&config.trainer.zenoh);
    zenoh.connect = if args.connect.is_empty() {
        zenoh
            .listen
            .iter()
            .map(|e| e.replace("0.0.0.0", "127.0.0.1"))
            .collect()
    } else {
        args.connect.clone()
    };
    zenoh.listen = Vec::new();
    // A client of the trainer's session, which routes the order on to the car's uplink.
    zenoh.mode = fastrlap_core::config::ZenohMode::Client;
    let session = session::open(&zenoh, "trainer.zenoh", &session::Access::Open)?;
    let z = |what: &str, e: zenoh::Error| anyhow::anyhow!("zenoh: cannot {what}: {e}");
    let orders = session
        .declare_publisher(keys::estop(&args.target.car))
        .wait()
        .map_err(|e| z("declare the e-stop publisher", e))?;
    let telemetry = session
        .declare_subscriber(keys::telemetry(&args.target.car))
        .wait()
        .map_err(|e| z("subscribe the car's telemetry", e))?;
    let want = if latch {
        TelemetryKind::EstopLatched
    } else {
        TelemetryKind::EstopReleased
    } as u32;
    let start = Instant::now();
    let mut sent: Option<Instant> = None;
    loop {
        if sent.is_none_or(|t| t.elapsed() >= RESEND_EVERY) {
            let order = signer.estop(&args.target.car, latch, &args.why);
            orders
                .put(wire::encode(Kind::Estop, &order, false))
                .wait()
                .map_err(|e| z("send the e-stop order", e))?;
            sent = Some(Instant::now());
        }
        while let Ok(Some(sample)) = telemetry.try_recv() {
            let payload = sample.payload().to_bytes();
            let Ok(batch) = wire::decode::<TelemetryBatch>(Kind::Telemetry, &payload) else {
                continue;
            };
            if batch.events.iter().any(|e| e.kind == want) {
                return Ok(());
            }
        }
        if start.elapsed() >= timeout {
            bail!(
                "car {:?} did not confirm the e-stop order within {:.1} s over zenoh \
                 (connect {:?}): is its uplink connected, with the trainer's public key?",
                args.target.car,
                timeout.as_secs_f64(),
                zenoh.connect
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}
