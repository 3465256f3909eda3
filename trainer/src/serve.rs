//! `fastrlap-trainer serve`: the long-running trainer. Receives step batches from one or
//! more cars over zenoh, stores and acknowledges them, trains continuously (the paper's
//! asynchronous set-up: the cars never wait for it), and every few seconds signs the
//! current actor and sends it to each car.

use fastrlap_core::launch::{CommandLine, ServiceArgs};
use std::ffi::OsString;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use fastrlap_core::config::ZenohConfig;
use fastrlap_core::messages::TelemetryKind;
use fastrlap_link::signing::ActorSigner;
use fastrlap_link::wire::Refusals;
use fastrlap_link::wire::{
    self, Ack, CarStatus, Kind, StepBatch, TelemetryBatch, TrainerStatus, WireStep,
};
use fastrlap_link::{keys, session};
use rand::SeedableRng;
use zenoh::Wait;

use crate::agent::{Agent, AgentConfig};
use crate::guidance::DemoGuidance;
use crate::replay::{Replay, Step, TransitionBuilder};
use crate::store::CarStore;

pub struct ServeOptions {
    pub cars: Vec<String>,
    pub zenoh: ZenohConfig,
    pub data_dir: PathBuf,
    pub signing_key: PathBuf,
    pub publish_every: Duration,
    /// Steps received (from all cars) before the first update.
    pub start_training: usize,
    /// At most this many updates per step received after `start_training` (`None`: as
    /// fast as it can). With a lockstep simulator waiting on the status
    /// (`fastrlap-sensors --wait-for-trainer`) the run keeps this ratio on any machine.
    pub updates_per_step: Option<f64>,
    pub replay_capacity: usize,
    pub demo: Option<Replay>,
    pub agent: AgentConfig,
    /// Cloning and the prior from the demo lap (both off: the paper's method).
    pub guidance: DemoGuidance,
    /// Where to write the actor it starts from (after cloning), before it serves.
    pub initial_actor: Option<PathBuf>,
    pub seed: u64,
}

const STATUS_EVERY: Duration = Duration::from_secs(1);
/// The command line of `fastrlap-trainer serve`.
#[derive(clap::Args, Debug, Clone, PartialEq)]
pub struct ServeArgs {
    /// Configuration file [default: $FASTRLAP_CONFIG or config/fastrlap.toml].
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// A car to train for (repeatable): its keys fastrlap/NAME/...
    #[arg(long = "car", required = true)]
    pub cars: Vec<String>,
    /// The demo lap (`fastrlap demo`): half of every batch comes from it. Its
    /// checkpoints are read from checkpoints.toml beside it unless --checkpoints says.
    #[arg(long)]
    pub demo: Option<PathBuf>,
    /// Checkpoints of the demo lap (`fastrlap checkpoints`).
    #[arg(long)]
    pub checkpoints: Option<PathBuf>,
    /// Zenoh endpoint to listen on (repeatable) [default: the config's [trainer.zenoh]].
    #[arg(long)]
    pub listen: Vec<String>,
    /// Data folder: received steps, checkpoint, actor version [default: the config's
    /// [trainer] data_dir].
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Signing key [default: the config's [trainer] signing_key].
    #[arg(long)]
    pub signing_key: Option<PathBuf>,
    /// At most this many updates per transition received; default: as fast as it can
    /// (the paper's asynchronous trainer).
    #[arg(long)]
    pub updates_per_step: Option<f64>,
    /// Online transitions kept [default: the config's [trainer] replay_capacity].
    #[arg(long)]
    pub replay_capacity: Option<usize>,
    /// Training threads [default: one per core, at most 10 (one per critic head)].
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the actor it starts from (the checkpoint's, or a fresh one cloned from the
    /// demo lap as the config's [trainer] clone_demo says) to this ONNX file before
    /// serving: the car's first actor.
    #[arg(long)]
    pub initial_actor: Option<PathBuf>,
    /// Ablation: the demo's transitions without pseudo-resets (as the car practises with
    /// `fastrlap-controller --no-pseudo-resets`).
    #[arg(long)]
    pub no_pseudo_resets: bool,
    /// Ablation: the demo's features are its pose estimates (as the car's with
    /// `fastrlap-encoder --state-based`).
    #[arg(long)]
    pub state_based: bool,
}

impl ServeArgs {
    /// Serving `car` with every other setting from the config or its default.
    pub fn for_car(config: Option<PathBuf>, car: String) -> ServeArgs {
        ServeArgs {
            config,
            cars: vec![car],
            demo: None,
            checkpoints: None,
            listen: Vec::new(),
            data: None,
            signing_key: None,
            updates_per_step: None,
            replay_capacity: None,
            threads: None,
            seed: 0,
            initial_actor: None,
            no_pseudo_resets: false,
            state_based: false,
        }
    }
}

impl ServiceArgs for ServeArgs {
    const BINARY: &'static str = "fastrlap-trainer";

    fn to_args(&self) -> Vec<OsString> {
        CommandLine::new()
            .word("serve")
            .path_opt("config", self.config.as_deref())
            .values("car", &self.cars)
            .path_opt("demo", self.demo.as_deref())
            .path_opt("checkpoints", self.checkpoints.as_deref())
            .values("listen", &self.listen)
            .path_opt("data", self.data.as_deref())
            .path_opt("signing-key", self.signing_key.as_deref())
            .value_opt("updates-per-step", self.updates_per_step)
            .value_opt("replay-capacity", self.replay_capacity)
            .value_opt("threads", self.threads)
            .value("seed", self.seed)
            .path_opt("initial-actor", self.initial_actor.as_deref())
            .flag("no-pseudo-resets", self.no_pseudo_resets)
            .flag("state-based", self.state_based)
            .build()
    }
}

/// With a fixed ratio a lockstep simulator waits on the status: send it promptly.
const PACED_STATUS_EVERY: Duration = Duration::from_millis(20);
const CHECKPOINT_EVERY: Duration = Duration::from_secs(60);
const REPORT_EVERY: Duration = Duration::from_secs(10);

fn to_step(s: WireStep) -> Step {
    let mut proprio = [0.0; fastrlap_core::messages::PROPRIO_DIM];
    proprio.copy_from_slice(&s.proprio);
    Step {
        step: s.step,
        features: s.features,
        proprio,
        action: s.action,
        reward: s.reward,
        flags: s.flags,
    }
}

/// One car's end at the trainer.
struct CarLink {
    name: String,
    store: CarStore,
    builder: TransitionBuilder,
    steps: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    telemetry:
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    ack: zenoh::pubsub::Publisher<'static>,
    actor: zenoh::pubsub::Publisher<'static>,
    laps: u32,
}

fn version_file(options: &ServeOptions) -> PathBuf {
    options.data_dir.join("actor_version")
}

/// Runs until SIGINT/SIGTERM, then saves a checkpoint.
pub fn serve(options: ServeOptions) -> Result<()> {
    let signer = ActorSigner::load(&options.signing_key).with_context(|| {
        format!(
            "actors are signed with {}: create it with `fastrlap-trainer keygen`",
            options.signing_key.display()
        )
    })?;
    std::fs::create_dir_all(&options.data_dir).with_context(|| {
        format!(
            "cannot create the data folder {}",
            options.data_dir.display()
        )
    })?;
    let checkpoint_dir = options.data_dir.join("checkpoint");
    let resumed = checkpoint_dir.join("checkpoint.json").exists();
    let mut agent = if resumed {
        let a = crate::checkpoint::load(&checkpoint_dir)?;
        tracing::info!(updates = a.updates, dir = %checkpoint_dir.display(), "resumed from the checkpoint");
        a
    } else {
        Agent::new(options.agent.clone(), options.seed)
    };
    // A fresh agent's actor learns the demo lap first (a resumed one has, or trained
    // without); the cars get it at once.
    let mut cloned = false;
    if !resumed && let Some(demo) = &options.demo {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(options.seed ^ 0xC10E);
        cloned = options
            .guidance
            .clone_actor(&mut agent, demo, &mut rng)?
            .is_some();
    }
    let mut version: u64 = std::fs::read_to_string(version_file(&options))
        .ok()
        .and_then(|t| t.trim().parse().ok())
        .unwrap_or(0);
    if let Some(path) = &options.initial_actor {
        let onnx = crate::export_actor(&agent, version, "the trainer's first actor");
        // Whole or not at all: the practice supervisor starts the car when it appears.
        let tmp = path.with_extension("onnx.part");
        std::fs::write(&tmp, &onnx)
            .and_then(|()| std::fs::rename(&tmp, path))
            .with_context(|| format!("cannot write the first actor to {}", path.display()))?;
        tracing::info!(path = %path.display(), cloned, "first actor written");
    }

    // Terminates cleanly on SIGINT/SIGTERM (installs the handlers).
    let stop = iceoryx2_bb_posix::signal::SignalHandler::termination_requested;
    let _ = stop();

    let session = session::open(
        &options.zenoh,
        "trainer.zenoh",
        &session::Access::Cars(&options.cars),
    )?;
    let z = |what: String, e: zenoh::Error| anyhow::anyhow!("zenoh: cannot {what}: {e}");
    let mut online = Replay::new(options.replay_capacity);
    let mut cars = Vec::new();
    for name in &options.cars {
        let (store, stored) = CarStore::open(&options.data_dir, name)?;
        let mut builder = TransitionBuilder::default();
        let n = stored.len();
        for s in stored {
            if let Some(t) = builder.push(to_step(s)) {
                online.push(&t);
            }
        }
        if n > 0 {
            tracing::info!(car = %name, steps = n, through = ?store.through(), "steps from before loaded");
        }
        cars.push(CarLink {
            steps: session
                .declare_subscriber(keys::steps(name))
                .wait()
                .map_err(|e| z(format!("subscribe {}", keys::steps(name)), e))?,
            telemetry: session
                .declare_subscriber(keys::telemetry(name))
                .wait()
                .map_err(|e| z(format!("subscribe {}", keys::telemetry(name)), e))?,
            ack: session
                .declare_publisher(keys::ack(name))
                .wait()
                .map_err(|e| z(format!("publish {}", keys::ack(name)), e))?,
            actor: session
                .declare_publisher(keys::actor(name))
                .wait()
                .map_err(|e| z(format!("publish {}", keys::actor(name)), e))?,
            name: name.clone(),
            store,
            builder,
            laps: 0,
        });
    }
    let status_pub = session
        .declare_publisher(keys::TRAINER_STATUS)
        .wait()
        .map_err(|e| z("publish the status".into(), e))?;
    tracing::info!(
        cars = ?options.cars,
        listen = ?options.zenoh.listen,
        connect = ?options.zenoh.connect,
        demo_transitions = options.demo.as_ref().map_or(0, Replay::len),
        online_transitions = online.len(),
        updates = agent.updates,
        actor_version = version,
        data = %options.data_dir.display(),
        "trainer serving"
    );
    if options.demo.is_none() {
        tracing::warn!("no demo lap: every batch is online data (the paper's no-demo ablation)");
    }

    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(options.seed ^ 0x5e4e);
    let mut refusals = Refusals::default();
    let mut received_transitions = 0u64;
    let mut last_status = Instant::now();
    let mut last_publish = Instant::now();
    let mut last_checkpoint = Instant::now();
    let mut last_report = Instant::now();
    let mut published_updates = agent.updates;
    let mut updates_at_start = agent.updates;
    let started = Instant::now();
    let mut status_sent = None;

    loop {
        if stop() {
            tracing::info!("termination requested: saving a checkpoint");
            crate::checkpoint::save(&agent, &checkpoint_dir)?;
            return Ok(());
        }
        let mut got_any = false;
        for car in &mut cars {
            while let Ok(Some(sample)) = car.steps.try_recv() {
                got_any = true;
                let payload = sample.payload().to_bytes();
                let key = keys::steps(&car.name);
                let batch = match wire::decode::<StepBatch>(Kind::Steps, &payload)
                    .and_then(|b| b.validate().map(|()| b))
                {
                    Ok(b) if b.car == car.name => b,
                    Ok(b) => {
                        refusals.refuse(&key, &format!("a batch of car {:?}", b.car));
                        continue;
                    }
                    Err(e) => {
                        refusals.refuse(&key, &e);
                        continue;
                    }
                };
                let ingested = car.store.ingest(batch, payload.len())?;
                for s in ingested.ready {
                    if let Some(t) = car.builder.push(to_step(s)) {
                        online.push(&t);
                        received_transitions += 1;
                    }
                }
                if let Some(through) = car.store.through() {
                    let ack = Ack {
                        car: car.name.clone(),
                        through,
                    };
                    let _ = car.ack.put(wire::encode(Kind::Ack, &ack, false)).wait();
                }
            }
            while let Ok(Some(sample)) = car.telemetry.try_recv() {
                let key = keys::telemetry(&car.name);
                match wire::decode::<TelemetryBatch>(Kind::Telemetry, &sample.payload().to_bytes())
                {
                    Ok(b) => {
                        for e in b.events {
                            if e.kind == TelemetryKind::LapCompleted as u32 {
                                car.laps += 1;
                                tracing::info!(car = %car.name, lap = e.index, lap_s = e.value, "lap completed");
                            }
                        }
                    }
                    Err(e) => refusals.refuse(&key, &e),
                }
            }
        }

        let received: u64 = cars.iter().map(|c| c.store.steps()).sum();
        let training = received >= options.start_training as u64 && !online.is_empty();
        // Updates owed for the steps so far, with a fixed ratio (the run's total: a resumed
        // trainer owes nothing for the updates its checkpoint already holds).
        let owed = options.updates_per_step.map(|r| {
            let steps = received.saturating_sub(options.start_training as u64);
            (steps as f64 * r).floor() as u64
        });
        let owes = |updates: u64| owed.is_some_and(|o| updates < o);
        if training && (owed.is_none() || owes(agent.updates)) {
            options
                .guidance
                .update(&mut agent, &online, options.demo.as_ref(), &mut rng)?;
        } else if !got_any {
            std::thread::sleep(Duration::from_millis(10));
        }
        if !training {
            // Updates per second count from the first update.
            updates_at_start = agent.updates;
        }

        if last_publish.elapsed() >= options.publish_every
            && (agent.updates > published_updates || cloned)
        {
            cloned = false;
            version += 1;
            let onnx = crate::export_actor(&agent, version, "online RLPD");
            for car in &cars {
                let release = signer.release(&car.name, version, &onnx);
                if let Err(e) = car
                    .actor
                    .put(wire::encode(Kind::Actor, &release, true))
                    .wait()
                {
                    tracing::warn!(car = %car.name, "actor not sent: {e}");
                }
            }
            std::fs::write(version_file(&options), format!("{version}\n"))?;
            tracing::debug!(version, updates = agent.updates, "signed actor sent");
            published_updates = agent.updates;
            last_publish = Instant::now();
        }

        // The car may go on once the updates owed for all but its last `PACED_LEAD_STEPS`
        // steps are done: the trainer keeps training while the next steps travel.
        let owed_but_lead = options.updates_per_step.map(|r| {
            let steps =
                received.saturating_sub(options.start_training as u64 + wire::PACED_LEAD_STEPS);
            (steps as f64 * r).floor() as u64
        });
        let caught_up = !(training && owed_but_lead.is_some_and(|o| agent.updates < o));
        let through_sum: u64 = cars.iter().filter_map(|c| c.store.through()).sum();
        let state = (agent.updates, through_sum, caught_up);
        let paced_due = options.updates_per_step.is_some()
            && last_status.elapsed() >= PACED_STATUS_EVERY
            && status_sent != Some(state);
        if last_status.elapsed() >= STATUS_EVERY || paced_due {
            status_sent = Some(state);
            let status = TrainerStatus {
                updates: agent.updates,
                actor_version: version,
                refused: refusals.count(),
                cars: cars
                    .iter()
                    .map(|c| CarStatus {
                        caught_up,
                        ..c.store.status()
                    })
                    .collect(),
            };
            let _ = status_pub
                .put(wire::encode(Kind::Status, &status, false))
                .wait();
            for car in &cars {
                if let Some(through) = car.store.through() {
                    let ack = Ack {
                        car: car.name.clone(),
                        through,
                    };
                    let _ = car.ack.put(wire::encode(Kind::Ack, &ack, false)).wait();
                }
            }
            last_status = Instant::now();
        }
        if last_report.elapsed() >= REPORT_EVERY {
            for car in &cars {
                let s = car.store.status();
                tracing::info!(
                    car = %car.name,
                    steps = s.steps,
                    through = ?s.through,
                    duplicates = s.duplicates,
                    lost = s.lost,
                    laps = car.laps,
                    "received"
                );
            }
            tracing::info!(
                updates = agent.updates,
                updates_per_s = ((agent.updates - updates_at_start) as f64
                    / started.elapsed().as_secs_f64().max(1e-9))
                .round(),
                online_transitions = online.len(),
                new_transitions = received_transitions,
                actor_version = version,
                temperature = agent.temperature(),
                refused = refusals.count(),
                "training"
            );
            last_report = Instant::now();
        }
        if last_checkpoint.elapsed() >= CHECKPOINT_EVERY && agent.updates > 0 {
            crate::checkpoint::save(&agent, &checkpoint_dir)?;
            last_checkpoint = Instant::now();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The command line a launcher renders parses back into the same arguments.
    #[test]
    fn the_rendered_command_line_parses_back() {
        use clap::Parser;
        #[derive(Parser, Debug)]
        enum Trainer {
            Serve(ServeArgs),
        }
        let all = ServeArgs {
            config: Some(PathBuf::from("a.toml")),
            cars: vec!["car-1".into(), "car-2".into()],
            demo: Some(PathBuf::from("demo/demo.mcap")),
            checkpoints: Some(PathBuf::from("demo/checkpoints.toml")),
            listen: vec!["tcp/0.0.0.0:7447".into()],
            data: Some(PathBuf::from("var/trainer")),
            signing_key: Some(PathBuf::from("actor.key")),
            updates_per_step: Some(0.5),
            replay_capacity: Some(5000),
            threads: Some(4),
            seed: 9,
            initial_actor: Some(PathBuf::from("run/actor-initial.onnx")),
            no_pseudo_resets: true,
            state_based: true,
        };
        let few = ServeArgs {
            seed: all.seed,
            ..ServeArgs::for_car(None, "car-1".into())
        };
        for args in [all, few] {
            let line = std::iter::once(OsString::from(ServeArgs::BINARY)).chain(args.to_args());
            let Trainer::Serve(parsed) = Trainer::try_parse_from(line).unwrap();
            assert_eq!(parsed, args);
        }
    }
}
