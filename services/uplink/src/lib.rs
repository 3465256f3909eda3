//! The uplink service: the car's end of the zenoh link.
//!
//! Steps from the controller are batched, spooled to disk, then sent on
//! `fastrlap/<car>/steps` and sent again until the trainer acknowledges them; telemetry goes
//! on `fastrlap/<car>/telemetry` (best effort, not spooled). Actors arriving on
//! `fastrlap/<car>/actor` are verified against the trainer's public key, written atomically
//! into the models folder and announced to the controller over iceoryx2.

pub mod actors;
pub mod spool;

use std::ffi::OsString;

use clap::Parser;
use fastrlap_core::launch::{CarArgs, CommandLine, ServiceArgs};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use fastrlap_core::bus::{Bus, BusPublisher, BusSubscriber, Wake, attach, wait};
use fastrlap_core::config::{UplinkConfig, ZenohConfig};
use fastrlap_core::health::{Health, OnboardService};
use fastrlap_core::messages::{
    EstopRequest, EstopSource, ModelUpdate, StepRecord, TelemetryEvent, TrainerProgress,
};
use fastrlap_link::signing::{EstopVerifier, unix_ms};
use fastrlap_link::wire::{
    self, Ack, ActorRelease, EstopOrder, Kind, Refusals, StepBatch, TelemetryBatch, TrainerStatus,
    WireStep, WireTelemetry,
};
use fastrlap_link::{keys, session};
use zenoh::Wait;

use crate::actors::ActorInbox;
use crate::spool::{Spool, SpoolError};

/// The command line of `fastrlap-uplink`.
#[derive(Parser, Debug, Clone, PartialEq)]
#[command(
    name = "fastrlap-uplink",
    version,
    about = "Ships step records to the trainer over zenoh and brings back signed actors",
    long_about = "Subscribes the controller's step records and telemetry, batches them, \
        keeps every batch in a disk spool until the trainer acknowledges it (so a dropped \
        link or a crash loses nothing) and publishes them on fastrlap/CAR/steps and \
        fastrlap/CAR/telemetry. Actors on fastrlap/CAR/actor are loaded only if the \
        trainer's key signed them; so are e-stop orders on fastrlap/CAR/estop, which it hands \
        to the sensors service. Stops on SIGINT/SIGTERM; the spool stays."
)]
pub struct UplinkArgs {
    #[command(flatten)]
    pub target: CarArgs,
    /// Zenoh endpoint of the trainer, e.g. tcp/192.168.1.10:7447 (repeatable)
    /// [default: the config's [uplink.zenoh] connect].
    #[arg(long)]
    pub connect: Vec<String>,
    /// Spool folder [default: the config's [uplink] spool_dir, then CAR].
    #[arg(long)]
    pub spool: Option<PathBuf>,
    /// Folder for verified actors [default: the config's [uplink] models_dir, then CAR].
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// The trainer's public key [default: the config's [uplink] public_key].
    #[arg(long)]
    pub public_key: Option<PathBuf>,
}

impl ServiceArgs for UplinkArgs {
    const BINARY: &'static str = "fastrlap-uplink";

    fn to_args(&self) -> Vec<OsString> {
        CommandLine::new()
            .car(&self.target)
            .values("connect", &self.connect)
            .path_opt("spool", self.spool.as_deref())
            .path_opt("models", self.models.as_deref())
            .path_opt("public-key", self.public_key.as_deref())
            .build()
    }
}

/// What the binary resolved from config and command line.
#[derive(Debug, Clone)]
pub struct Options {
    pub car: String,
    pub uplink: UplinkConfig,
    pub zenoh: ZenohConfig,
    pub spool_dir: PathBuf,
    pub models_dir: PathBuf,
    pub public_key: PathBuf,
}

/// A partial batch is sent after this long even if it is not full (the car stopped).
const FLUSH_AFTER: Duration = Duration::from_millis(1500);
/// Most batches put on the link in one pass (after an outage the backlog goes in bursts).
const SENDS_PER_PASS: usize = 50;
const REPORT_EVERY: Duration = Duration::from_secs(10);

/// Bytes of batches held in memory (the spool's newest and those waiting for disk) that,
/// once released, are given back to the kernel: an outage fills up to the spool's
/// in-memory share, and glibc would otherwise keep that high-water mark resident.
const RELEASE_AFTER_BYTES: u64 = 1 << 20;

/// Counters for the log and for tests.
#[derive(Debug, Default, Clone)]
pub struct Counts {
    pub steps: u64,
    pub batches: u64,
    pub resent: u64,
    pub replayed_duplicates: u64,
    pub lost: u64,
    pub refused_full: u64,
    pub bytes_sent: u64,
    pub bytes_first_send: u64,
}

struct Batcher {
    car: String,
    compress: bool,
    size: usize,
    steps: Vec<WireStep>,
    lost_before: u64,
    started: Option<Instant>,
}

impl Batcher {
    fn take(&mut self) -> Option<(u64, u64, Vec<u8>)> {
        if self.steps.is_empty() {
            return None;
        }
        let batch = StepBatch {
            car: self.car.clone(),
            lost_before: std::mem::take(&mut self.lost_before),
            steps: std::mem::take(&mut self.steps),
        };
        self.started = None;
        let (first, last) = batch.range();
        Some((
            first,
            last,
            wire::encode(Kind::Steps, &batch, self.compress),
        ))
    }
}

/// Batches the spool's disk had no room for, oldest first: they wait in memory and are
/// written once there is room again (a full disk must not stop the car's uplink, nor drop
/// steps). Up to the spool's own limit; beyond it new batches are refused as by a full
/// spool.
#[derive(Default)]
struct Unwritten {
    batches: VecDeque<(u64, u64, Vec<u8>)>,
    bytes: u64,
    retry_at: Option<Instant>,
}

/// How often writing to a full disk is tried again.
const DISK_RETRY_EVERY: Duration = Duration::from_millis(500);

impl Unwritten {
    /// The step after the last one spooled or waiting to be.
    fn next_step(&self, spool: &Spool) -> u64 {
        let waiting = self.batches.back().map_or(0, |b| b.1 + 1);
        spool.next_step().max(waiting)
    }

    /// Spools `batch` after the batches waiting; retries those first.
    fn spool(
        &mut self,
        spool: &mut Spool,
        counts: &mut Counts,
        batch: Option<(u64, u64, Vec<u8>)>,
    ) -> Result<()> {
        if let Some(b) = batch {
            let size = b.2.len() as u64;
            if self.bytes + size > spool.max_bytes() {
                counts.refused_full += b.1 - b.0 + 1;
                tracing::error!(
                    first = b.0,
                    last = b.1,
                    "steps refused: the spool's disk has been full for {} bytes of steps",
                    self.bytes
                );
            } else {
                self.bytes += size;
                self.batches.push_back(b);
            }
        }
        if self.retry_at.is_some_and(|t| Instant::now() < t) {
            return Ok(());
        }
        while let Some((first, last, payload)) = self.batches.front() {
            let (first, last, size) = (*first, *last, payload.len() as u64);
            // A copy: the spool keeps what it wrote, and a batch the disk refused waits here.
            match spool.append(first, last, payload.clone()) {
                Ok(()) => counts.batches += 1,
                Err(e @ SpoolError::Full { .. }) => {
                    counts.refused_full += last - first + 1;
                    tracing::error!(first, last, "steps refused: {e}");
                }
                Err(SpoolError::Write { path, error }) if disk_full(&error) => {
                    if self.retry_at.is_none() {
                        tracing::error!(
                            "{}: the disk is full: steps wait in memory until there is room",
                            path.display()
                        );
                    }
                    self.retry_at = Some(Instant::now() + DISK_RETRY_EVERY);
                    return Ok(());
                }
                Err(e) => return Err(e.into()),
            }
            self.batches.pop_front();
            self.bytes -= size;
            if self.retry_at.take().is_some() {
                tracing::info!("the spool's disk has room again: writing the steps that waited");
            }
        }
        Ok(())
    }
}

fn disk_full(error: &std::io::Error) -> bool {
    error.kind() == std::io::ErrorKind::StorageFull
        || error.kind() == std::io::ErrorKind::QuotaExceeded
}

/// Runs until SIGINT/SIGTERM.
pub fn run(bus: &Bus, options: &Options) -> Result<()> {
    let car = &options.car;
    let mut health = Health::start(bus, OnboardService::Uplink)?;
    let mut spool = Spool::open(&options.spool_dir, options.uplink.spool_max_mib << 20)?;
    let mut inbox = ActorInbox::new(car, &options.models_dir, &options.public_key)?;
    let session = session::open(&options.zenoh, "uplink.zenoh", &session::Access::Open)?;
    let z = |what: &str, e: zenoh::Error| anyhow::anyhow!("zenoh: cannot {what}: {e}");
    let steps_pub = session
        .declare_publisher(keys::steps(car))
        .wait()
        .map_err(|e| z("declare the steps publisher", e))?;
    let telemetry_pub = session
        .declare_publisher(keys::telemetry(car))
        .wait()
        .map_err(|e| z("declare the telemetry publisher", e))?;
    let acks = session
        .declare_subscriber(keys::ack(car))
        .wait()
        .map_err(|e| z("subscribe acknowledgements", e))?;
    let actors = session
        .declare_subscriber(keys::actor(car))
        .wait()
        .map_err(|e| z("subscribe actors", e))?;
    let estop_orders = session
        .declare_subscriber(keys::estop(car))
        .wait()
        .map_err(|e| z("subscribe e-stop orders", e))?;
    let mut estop_verifier = EstopVerifier::new(inbox.verifier());
    let mut estops: BusPublisher<EstopRequest> = bus.publisher()?;
    let statuses = session
        .declare_subscriber(keys::TRAINER_STATUS)
        .wait()
        .map_err(|e| z("subscribe the trainer's status", e))?;

    let steps: BusSubscriber<StepRecord> = bus.subscriber()?;
    let telemetry: BusSubscriber<TelemetryEvent> = bus.subscriber()?;
    let mut models: BusPublisher<ModelUpdate> = bus.publisher()?;
    let mut progress: BusPublisher<TrainerProgress> = bus.publisher()?;
    let waitset = bus.waitset()?;
    let _guards = attach(&waitset, [steps.listener(), telemetry.listener()])?;
    let resend_after = Duration::from_millis(options.uplink.resend_after_ms);
    tracing::info!(
        car = %car,
        connect = ?options.zenoh.connect,
        listen = ?options.zenoh.listen,
        spool = %options.spool_dir.display(),
        spooled_batches = spool.pending_len(),
        next_step = spool.next_step(),
        models = %options.models_dir.display(),
        actor_version = inbox.version(),
        "uplink ready"
    );
    health.set_model_version(inbox.version());
    health.ready(&format!("connecting to {:?}", options.zenoh.connect));

    let mut batcher = Batcher {
        car: car.clone(),
        compress: options.uplink.compress,
        size: options.uplink.batch_steps,
        steps: Vec::with_capacity(options.uplink.batch_steps),
        lost_before: 0,
        started: None,
    };
    let mut events: Vec<WireTelemetry> = Vec::new();
    let mut counts = Counts::default();
    let mut last_report = Instant::now();
    let mut reported = Counts::default();
    let mut acked: Option<u64> = None;
    let mut refusals = Refusals::default();
    let mut unwritten = Unwritten::default();
    // The most bytes of batches held since freed memory was last given back.
    let mut held_peak = 0u64;

    loop {
        health.tick();
        let wake = wait(&waitset, Duration::from_millis(50))?;
        let stopping = wake == Wake::Terminate || bus.termination_requested();
        let steps_before = counts.steps;

        steps.clear_events()?;
        while let Some(sample) = steps.receive()? {
            let r = sample.payload();
            let publisher = sample.user_header().instance;
            let expected = unwritten.next_step(&spool) + batcher.steps.len() as u64;
            let mut step = match spool.renumbering() {
                Some((instance, offset)) if instance == publisher => r.step + offset,
                _ => r.step,
            };
            if step < expected {
                let history = <StepRecord as fastrlap_core::bus::Topic>::HISTORY as u64;
                let new_publisher = spool.renumbering().is_none_or(|(i, _)| i != publisher);
                if step + history < expected && new_publisher {
                    // A controller started afresh (a systemd restart, a new day) numbers
                    // from its --first-step; the history of a running one is never this
                    // far behind. Its steps continue the spool's numbering, so that none
                    // is dropped as a duplicate.
                    tracing::warn!(
                        from = r.step,
                        to = expected,
                        "a new controller numbers its steps from {}: renumbered to continue from {expected}",
                        r.step
                    );
                    spool.set_renumbering(publisher, expected - r.step)?;
                    step = expected;
                } else {
                    // Replayed from the topic's history after a restart: already spooled.
                    counts.replayed_duplicates += 1;
                    continue;
                }
            }
            if step > expected {
                let lost = step - expected;
                unwritten.spool(&mut spool, &mut counts, batcher.take())?;
                tracing::warn!(
                    lost,
                    from = expected,
                    "steps lost before reaching the uplink"
                );
                counts.lost += lost;
                batcher.lost_before = lost;
                // The spool's numbering moves on past the hole.
                spool.skip_to(step);
            }
            let mut wire = WireStep::from(r);
            wire.step = step;
            batcher.steps.push(wire);
            batcher.started.get_or_insert_with(Instant::now);
            counts.steps += 1;
            if batcher.steps.len() >= batcher.size {
                unwritten.spool(&mut spool, &mut counts, batcher.take())?;
            }
        }
        if batcher.started.is_some_and(|t| t.elapsed() >= FLUSH_AFTER) || stopping {
            unwritten.spool(&mut spool, &mut counts, batcher.take())?;
        } else if !unwritten.batches.is_empty() {
            unwritten.spool(&mut spool, &mut counts, None)?;
        }

        telemetry.clear_events()?;
        while let Some(sample) = telemetry.receive()? {
            events.push(WireTelemetry::from(sample.payload()));
        }
        if !events.is_empty() {
            let batch = TelemetryBatch {
                car: car.clone(),
                events: std::mem::take(&mut events),
            };
            let payload = wire::encode(Kind::Telemetry, &batch, false);
            if let Err(e) = telemetry_pub.put(payload).wait() {
                tracing::debug!("telemetry not sent: {e}");
            }
        }

        while let Ok(Some(sample)) = acks.try_recv() {
            match wire::decode::<Ack>(Kind::Ack, &sample.payload().to_bytes()) {
                Ok(ack) if ack.car == *car => {
                    spool.acknowledge(ack.through);
                    acked = Some(acked.map_or(ack.through, |a: u64| a.max(ack.through)));
                }
                Ok(ack) => {
                    tracing::warn!(car = %ack.car, "refused an acknowledgement for another car")
                }
                Err(e) => refusals.refuse(&keys::ack(car), &e),
            }
        }

        while let Ok(Some(sample)) = statuses.try_recv() {
            match wire::decode::<TrainerStatus>(Kind::Status, &sample.payload().to_bytes()) {
                Ok(status) => {
                    if let Some(c) = status.cars.iter().find(|c| c.car == *car) {
                        progress.publish(|p, stamp| {
                            p.stamp = stamp;
                            p.updates = status.updates;
                            p.actor_version = status.actor_version;
                            p.steps_through = c.through.map_or(0, |t| t + 1);
                            p.caught_up = u32::from(c.caught_up);
                        })?;
                    }
                }
                Err(e) => refusals.refuse(keys::TRAINER_STATUS, &e),
            }
        }

        spool.send_due(resend_after, SENDS_PER_PASS, |batch| {
            let bytes = batch.payload.len() as u64;
            if batch.again {
                counts.resent += 1;
            } else {
                counts.bytes_first_send += bytes;
            }
            counts.bytes_sent += bytes;
            if let Err(e) = steps_pub.put(batch.payload).wait() {
                tracing::debug!("batch {}..={} not sent: {e}", batch.first, batch.last);
            }
        });

        while let Ok(Some(sample)) = estop_orders.try_recv() {
            let payload = sample.payload().to_bytes();
            let order = wire::decode::<EstopOrder>(Kind::Estop, &payload)
                .map_err(anyhow::Error::from)
                .and_then(|o| {
                    estop_verifier.verify(car, &o, unix_ms())?;
                    Ok(o)
                });
            match order {
                Ok(order) => {
                    tracing::warn!(latch = order.latch, why = %order.why, "signed e-stop order from the trainer's machine");
                    estops.publish(|r, stamp| {
                        *r = EstopRequest::new(order.latch, EstopSource::Trainer, &order.why);
                        r.stamp = stamp;
                    })?;
                }
                Err(e) => {
                    tracing::warn!(key = %keys::estop(car), "refused an e-stop order: {e:#}");
                    health.error(format!("refused an e-stop order: {e:#}"));
                }
            }
        }

        // Actors that queued while the link was slow arrive together: each is checked,
        // and only the newest is written and handed to the controller, which would
        // otherwise load every one in turn.
        let mut newest: Option<ActorRelease> = None;
        let mut arrived = false;
        while let Ok(Some(sample)) = actors.try_recv() {
            arrived = true;
            match inbox.verify(&sample.payload().to_bytes()) {
                Ok(release) => {
                    let (keep, skipped) = newer_of(newest.take(), release);
                    if let Some(version) = skipped {
                        tracing::info!(
                            version,
                            newer = keep.version,
                            "actor skipped: a newer one came with it"
                        );
                    }
                    newest = Some(keep);
                }
                Err(e) => {
                    tracing::warn!(key = %keys::actor(car), "refused an actor, keeping version {}: {e:#}", inbox.version());
                    health.error(format!("refused an actor: {e:#}"));
                }
            }
        }
        if let Some(release) = newest {
            match inbox.install(release) {
                Ok(accepted) => {
                    let path = accepted.path.display().to_string();
                    models.publish(|m, stamp| {
                        m.stamp = stamp;
                        m.version = accepted.version;
                        m.sha256 = accepted.sha256;
                        m.set_path(&path);
                    })?;
                    tracing::info!(version = accepted.version, path = %path, "verified actor handed to the controller");
                    health.set_model_version(accepted.version);
                }
                Err(e) => {
                    tracing::warn!(
                        "cannot install an actor, keeping version {}: {e:#}",
                        inbox.version()
                    );
                    health.error(format!("cannot install an actor: {e:#}"));
                }
            }
        }
        let held = spool.in_memory() + unwritten.bytes;
        held_peak = held_peak.max(held);
        if arrived || held_peak - held >= RELEASE_AFTER_BYTES {
            // Megabytes freed at once, of actors (eleven of 0.7 MB after a throttled link)
            // or of batches acknowledged after an outage: back to the kernel, or the
            // uplink's resident memory keeps their high-water mark.
            fastrlap_core::realtime::release_freed_memory();
            held_peak = held;
        }

        // Its loop ran: for the uplink, idle is normal (no steps while the car is stopped).
        health.progress(counts.steps - steps_before);
        if last_report.elapsed() >= REPORT_EVERY || stopping {
            health.set_status(format!(
                "{} steps, acknowledged through {}, {} batches unacknowledged",
                counts.steps,
                acked.map_or("none".to_string(), |a| a.to_string()),
                spool.pending_len()
            ));
            let dt = last_report.elapsed().as_secs_f64();
            let new_steps = counts.steps - reported.steps;
            let new_bytes = counts.bytes_first_send - reported.bytes_first_send;
            tracing::info!(
                steps = counts.steps,
                acked_through = ?acked,
                unacknowledged_batches = spool.pending_len(),
                spool_bytes = spool.used(),
                spool_bytes_in_memory = spool.in_memory(),
                resent = counts.resent,
                lost = counts.lost,
                refused_full = counts.refused_full,
                refused_messages = refusals.count(),
                steps_key_bytes_per_s = (new_bytes as f64 / dt).round(),
                bytes_per_step = new_bytes.checked_div(new_steps).unwrap_or(0),
                "uplink"
            );
            reported = counts.clone();
            last_report = Instant::now();
        }
        if stopping {
            tracing::info!(
                steps = counts.steps,
                unacknowledged_batches = spool.pending_len(),
                "termination requested: unacknowledged batches stay in the spool"
            );
            health.stopping("termination requested");
            return Ok(());
        }
    }
}

/// Of an actor kept so far and one more, the newer, and the version of the other.
fn newer_of(kept: Option<ActorRelease>, release: ActorRelease) -> (ActorRelease, Option<u64>) {
    match kept {
        Some(k) if k.version >= release.version => (k, Some(release.version)),
        Some(k) => (release, Some(k.version)),
        None => (release, None),
    }
}

/// The models folder and public key of `options`, resolved against the config file.
pub fn resolve_paths(config: &fastrlap_core::config::Config) -> (PathBuf, PathBuf, PathBuf) {
    let u = &config.uplink;
    (
        config.resolve(&u.spool_dir),
        config.resolve(&u.models_dir),
        config.resolve(&u.public_key),
    )
}

/// Context for errors about the public key, which a new user most often lacks.
pub fn key_hint(path: &std::path::Path) -> String {
    format!(
        "the trainer's public key {} is needed to verify actors: run `fastrlap-trainer keygen` \
         on the trainer's machine and copy its .pub file here (or pass --public-key)",
        path.display()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Of actors that arrive together the newest is kept, whatever their order.
    #[test]
    fn of_actors_arriving_together_the_newest_is_kept() {
        let release = |version| ActorRelease {
            car: "sim".into(),
            version,
            onnx: Vec::new(),
            sha256: [0; 32],
            signature: Vec::new(),
        };
        let (kept, skipped) = newer_of(None, release(4));
        assert_eq!((kept.version, skipped), (4, None));
        let (kept, skipped) = newer_of(Some(kept), release(6));
        assert_eq!((kept.version, skipped), (6, Some(4)));
        let (kept, skipped) = newer_of(Some(kept), release(5));
        assert_eq!((kept.version, skipped), (6, Some(5)));
    }

    /// The command line a launcher renders parses back into the same arguments.
    #[test]
    fn the_rendered_command_line_parses_back() {
        let all = UplinkArgs {
            target: CarArgs::new(Some(PathBuf::from("a.toml")), "car-1"),
            connect: vec!["tcp/127.0.0.1:7447".into(), "tcp/[::1]:7447".into()],
            spool: Some(PathBuf::from("spool")),
            models: Some(PathBuf::from("models")),
            public_key: Some(PathBuf::from("actor.pub")),
        };
        let few = UplinkArgs {
            target: CarArgs::new(None, &all.target.car),
            connect: Vec::new(),
            spool: None,
            models: None,
            public_key: None,
        };
        for args in [all, few] {
            let line = std::iter::once(OsString::from(UplinkArgs::BINARY)).chain(args.to_args());
            assert_eq!(UplinkArgs::try_parse_from(line).unwrap(), args);
        }
    }
}
