//! The controller service: each tick on new features it runs the state machine and the
//! actor, and publishes the command, a step record and telemetry. A watchdog stops the car
//! when features or state go stale, and while the e-stop holds (the state says so) it
//! commands a stop and records no step; new actors are swapped in between ticks after a check.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use fastrlap_core::bus::{Bus, BusPublisher, BusSubscriber, Delivery, Wake, attach, wait};
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::config::{CarConfig, Config};
use fastrlap_core::health::{BEAT_EVERY, Health, OnboardService};
use fastrlap_core::messages::{
    Command, DriveMode, EstopRequest, FEATURE_DIM, Features, MODEL_PATH, ModelUpdate, Stamp,
    StepRecord, TelemetryEvent, TelemetryKind, VehicleState, step_flags,
};
use fastrlap_inference::{Actor, Runtime};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use fastrlap_practice::machine::{Decision, Event, Options as PracticeOptions, Practice};

/// What this run of the controller does.
#[derive(Debug, Clone)]
pub struct Options {
    pub car: String,
    pub actor: PathBuf,
    pub checkpoints: PathBuf,
    /// Act with the policy's mean instead of sampling.
    pub eval: bool,
    pub seed: u64,
    /// Lockstep simulation: never drop commands, steps or telemetry, and no wall-clock
    /// watchdog (the car waits for each command, so nothing goes stale).
    pub lossless: bool,
    /// Number of the first step record (see `--first-step`).
    pub first_step: u64,
    pub practice: PracticeOptions,
}

/// This often the newest steps are offered to late subscribers.
const OFFER_HISTORY_EVERY: Duration = Duration::from_millis(500);
/// States kept to pair with features (which follow their frame by a few ms).
const STATES_KEPT: usize = 32;

struct Ports {
    commands: BusPublisher<Command>,
    steps: BusPublisher<StepRecord>,
    telemetry: BusPublisher<TelemetryEvent>,
}

impl Ports {
    fn command(
        &mut self,
        answers: Stamp,
        speed: f32,
        steering: f32,
        mode: DriveMode,
    ) -> Result<()> {
        self.commands.publish(|c, stamp| {
            *c = Command {
                stamp,
                answers,
                speed,
                steering,
                mode: mode as u32,
            }
        })?;
        Ok(())
    }

    fn telemetry(
        &mut self,
        sensor_time_ns: u64,
        kind: TelemetryKind,
        index: i64,
        value: f64,
        text: &str,
    ) -> Result<()> {
        self.telemetry
            .event(sensor_time_ns, kind, index, value, text)?;
        Ok(())
    }
}

/// Loads a proposed actor; on any problem the caller keeps the current one.
fn load_actor(runtime: &Runtime, update: &ModelUpdate) -> Result<Actor> {
    let len = (update.path_len as usize).min(MODEL_PATH);
    let path = std::str::from_utf8(&update.path[..len])
        .map_err(|_| anyhow::anyhow!("the model path is not UTF-8"))?;
    let actor = runtime.actor(std::path::Path::new(path))?;
    let want: String = update.sha256.iter().map(|b| format!("{b:02x}")).collect();
    if actor.info.sha256 != want {
        anyhow::bail!(
            "{path} has SHA-256 {}, but the update announced {want}",
            actor.info.sha256
        );
    }
    Ok(actor)
}

/// Runs until SIGINT/SIGTERM.
pub fn run(bus: &Bus, config: &Config, car: &CarConfig, options: &Options) -> Result<()> {
    let mut health = Health::start(bus, OnboardService::Controller)?;
    let runtime = Runtime::init(config)?;
    let mut actor = runtime.actor(&options.actor)?;
    let checkpoints = fastrlap_practice::checkpoints::Checkpoints::load(&options.checkpoints)?;
    let mut practice = Practice::new(
        config.controller.clone(),
        car.clone(),
        checkpoints.points.clone(),
        options.practice,
        options.seed,
    );
    let delivery = if options.lossless {
        Delivery::Lossless
    } else {
        Delivery::Lossy
    };
    let features: BusSubscriber<Features> = bus.subscriber()?;
    let states: BusSubscriber<VehicleState> = bus.subscriber()?;
    let models: BusSubscriber<ModelUpdate> = bus.subscriber()?;
    // The sensors hold the latch and say so in every state; a request seen here stops the
    // car's commands at once, before the first state that shows it.
    let estops: BusSubscriber<EstopRequest> = bus.subscriber()?;
    let mut estop_requested = false;
    let mut ports = Ports {
        commands: bus.publisher_with(delivery)?,
        steps: bus.publisher_with(delivery)?,
        telemetry: bus.publisher_with(delivery)?,
    };
    let waitset = bus.waitset()?;
    let _guards = attach(
        &waitset,
        [
            features.listener(),
            states.listener(),
            models.listener(),
            estops.listener(),
        ],
    )?;
    let watchdog_ns = config.controller.watchdog_ms * 1_000_000;
    tracing::info!(
        car = %options.car,
        actor = %actor.info.path.display(),
        actor_version = actor.info.version,
        checkpoints = checkpoints.points.len(),
        eval = options.eval,
        pseudo_resets = options.practice.pseudo_resets,
        watchdog_ms = config.controller.watchdog_ms,
        "controller ready"
    );
    health.set_model_version(actor.info.version);
    health.ready(&format!(
        "waiting for features (actor version {})",
        actor.info.version
    ));

    let mut rng = Xoshiro256PlusPlus::seed_from_u64(options.seed ^ 0x5eed_ac70);
    let mut recent: VecDeque<VehicleState> = VecDeque::with_capacity(STATES_KEPT);
    let mut pending = None;
    let mut step = options.first_step;
    let mut episode = 0u64;
    let mut last_features_ns: Option<u64> = None;
    let mut stopped_for: Option<u64> = None;
    let mut mode = DriveMode::Stop;
    let mut last_report = Instant::now();
    let mut last_offer = Instant::now();
    let mut ticks = 0u64;
    let poll = Duration::from_millis((config.controller.watchdog_ms / 4).max(5)).min(BEAT_EVERY);

    loop {
        health.tick();
        // Wake exactly when the newest features turn stale, so the stop is not late.
        let timeout = last_features_ns.map_or(poll, |t| {
            let due = (t + watchdog_ns).saturating_sub(monotonic_ns());
            Duration::from_nanos(due).clamp(Duration::from_micros(500), poll)
        });
        let wake = wait(&waitset, timeout)?;
        if wake == Wake::Terminate || bus.termination_requested() {
            tracing::info!("termination requested");
            health.stopping("termination requested");
            return Ok(());
        }
        if last_offer.elapsed() >= OFFER_HISTORY_EVERY {
            // An uplink restarted meanwhile gets the steps it missed (the topic's history).
            ports.steps.offer_history()?;
            last_offer = Instant::now();
        }
        models.clear_events()?;
        while let Some(sample) = models.receive()? {
            let update = *sample.payload();
            match load_actor(&runtime, &update) {
                Ok(new) => {
                    tracing::info!(version = new.info.version, path = %new.info.path.display(), "new actor");
                    ports.telemetry(
                        0,
                        TelemetryKind::ModelLoaded,
                        new.info.version as i64,
                        0.0,
                        "actor",
                    )?;
                    actor = new;
                    health.set_model_version(actor.info.version);
                }
                Err(e) => {
                    tracing::warn!(
                        "refused a new actor, keeping version {}: {e:#}",
                        actor.info.version
                    );
                    health.error(format!("refused actor version {}: {e:#}", update.version));
                    ports.telemetry(
                        0,
                        TelemetryKind::ModelRefused,
                        update.version as i64,
                        0.0,
                        &format!("{e:#}"),
                    )?;
                }
            }
        }
        estops.clear_events()?;
        while let Some(r) = estops.receive()? {
            estop_requested = r.payload().latch != 0;
        }
        states.clear_events()?;
        while let Some(s) = states.receive()? {
            if s.payload().estop != 0 {
                // From here the states carry the latch, and its release.
                estop_requested = false;
            }
            if recent.len() == STATES_KEPT {
                recent.pop_front();
            }
            recent.push_back(*s.payload());
        }
        features.clear_events()?;
        let mut skipped = 0;
        while let Some(f) = features.receive()? {
            if pending.is_some() {
                skipped += 1;
            }
            pending = Some(f);
        }
        if skipped > 0 {
            tracing::warn!(skipped, "fell behind: acting on the newest features only");
        }
        let now = monotonic_ns();

        // Features wait here for their state (published before the frame, so normally there).
        let matched = pending
            .as_ref()
            .is_some_and(|f| recent.iter().any(|s| s.stamp == f.payload().stamp));
        let newest = if matched { pending.take() } else { None };
        let Some(sample) = newest else {
            // No new features: stop the car if they have gone stale while frames go on.
            // In lockstep the car waits for its command: time stands still, nothing is stale.
            let stale = !options.lossless
                && last_features_ns.is_none_or(|t| now.saturating_sub(t) >= watchdog_ns);
            if let Some(s) = recent.back()
                && stale
                && last_features_ns.is_some()
                && stopped_for != Some(s.stamp.seq)
            {
                if mode != DriveMode::Stop {
                    tracing::warn!(
                        "watchdog: no features for {} ms: stop",
                        config.controller.watchdog_ms
                    );
                    ports.telemetry(
                        s.sensor_time_ns,
                        TelemetryKind::ModeChange,
                        DriveMode::Stop as i64,
                        0.0,
                        "watchdog: features stale",
                    )?;
                    health.set_status("stopped: no features");
                    mode = DriveMode::Stop;
                    practice.interrupt();
                }
                ports.command(s.stamp, 0.0, 0.0, DriveMode::Stop)?;
                stopped_for = Some(s.stamp.seq);
            }
            continue;
        };
        let f = sample.payload();
        last_features_ns = Some(f.stamp.capture_ns);
        let Some(state) = recent.iter().rev().find(|s| s.stamp == f.stamp).copied() else {
            continue;
        };
        let age = now.saturating_sub(f.stamp.capture_ns);
        if age > watchdog_ns && !options.lossless {
            if mode != DriveMode::Stop {
                tracing::warn!(age_ms = age / 1_000_000, "watchdog: features stale: stop");
                ports.telemetry(
                    state.sensor_time_ns,
                    TelemetryKind::ModeChange,
                    DriveMode::Stop as i64,
                    0.0,
                    "watchdog: data stale",
                )?;
                mode = DriveMode::Stop;
            }
            practice.interrupt();
            ports.command(f.stamp, 0.0, 0.0, DriveMode::Stop)?;
            continue;
        }

        if state.estop != 0 || estop_requested {
            // The e-stop holds: stop, record no step, and start a new episode after it.
            if mode != DriveMode::Stop {
                tracing::warn!("e-stop latched: stop; practice paused");
                ports.telemetry(
                    state.sensor_time_ns,
                    TelemetryKind::ModeChange,
                    DriveMode::Stop as i64,
                    0.0,
                    "e-stop",
                )?;
                health.set_status("stopped: e-stop latched");
                mode = DriveMode::Stop;
            }
            practice.interrupt();
            ports.command(f.stamp, 0.0, 0.0, DriveMode::Stop)?;
            health.progress(1);
            continue;
        }
        let t = state.sensor_time_ns as f64 * 1e-9;
        let tick = practice.observe(t, &state);
        let policy_action = if tick.policy {
            match actor.run(&f.values, &tick.proprio) {
                Ok(dist) => {
                    let raw = [0, 1].map(|k| {
                        if options.eval {
                            dist.mean[k]
                        } else {
                            let eps: f32 = StandardNormal.sample(&mut rng);
                            dist.mean[k] + dist.log_std[k].exp() * eps
                        }
                    });
                    Some(practice.squash(raw))
                }
                Err(e) => {
                    tracing::error!("actor failed: {e}");
                    health.error(format!("actor failed: {e}"));
                    None
                }
            }
        } else {
            None
        };
        let decision: Decision = practice.decide(&tick, policy_action);
        ports.command(
            f.stamp,
            decision.actuation.speed,
            decision.actuation.steering,
            decision.mode,
        )?;
        if tick.flags & step_flags::EPISODE_START != 0 {
            episode += 1;
        }
        let flags = tick.step_flags(policy_action.is_some());
        ports.steps.publish(|r, _| {
            r.stamp = f.stamp;
            r.step = step;
            r.episode = episode;
            r.sensor_time_ns = state.sensor_time_ns;
            r.actor_version = actor.info.version;
            r.features.copy_from_slice(&f.values[..FEATURE_DIM]);
            r.proprio = tick.proprio;
            r.action = decision.action;
            r.reward = tick.reward;
            r.flags = flags;
            r.checkpoint = tick.checkpoint;
        })?;
        step += 1;
        ticks += 1;
        health.progress(1);
        stopped_for = None;
        if decision.mode != mode {
            ports.telemetry(
                state.sensor_time_ns,
                TelemetryKind::ModeChange,
                decision.mode as i64,
                0.0,
                decision.mode.name(),
            )?;
            mode = decision.mode;
        }
        for event in &tick.events {
            let ns = state.sensor_time_ns;
            match *event {
                Event::CheckpointReached(i) => {
                    ports.telemetry(ns, TelemetryKind::CheckpointReached, i as i64, 0.0, "")?
                }
                Event::LapCompleted(n, lap) => {
                    tracing::info!("lap {n}: {lap:.2} s (checkpoints)");
                    ports.telemetry(
                        ns,
                        TelemetryKind::LapCompleted,
                        n as i64,
                        lap,
                        "checkpoints",
                    )?
                }
                Event::Collision(n, accel) => {
                    tracing::info!("collision {n} ({accel:.0} m/s^2): recovering");
                    ports.telemetry(
                        ns,
                        TelemetryKind::Collision,
                        n as i64,
                        f64::from(accel),
                        "detected",
                    )?
                }
                Event::Stuck => tracing::info!("stuck: recovering"),
                Event::ModeChanged(_) => {}
            }
        }
        if last_report.elapsed() >= Duration::from_secs(5) {
            let per_s = ticks as f64 / last_report.elapsed().as_secs_f64();
            health.set_status(format!(
                "{} at {per_s:.1} Hz, actor version {}, {} laps",
                mode.name(),
                actor.info.version,
                practice.laps()
            ));
            tracing::info!(
                ticks_per_s = per_s,
                mode = mode.name(),
                laps = practice.laps(),
                collisions = practice.collisions(),
                actor_version = actor.info.version,
                "controlling"
            );
            ticks = 0;
            last_report = Instant::now();
        }
    }
}
