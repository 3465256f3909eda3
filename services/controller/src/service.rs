//! The controller service: each tick on new features it runs the state machine and the
//! actor, and publishes the command, a step record and telemetry. A watchdog stops the car
//! when features or state go stale, and while the e-stop holds (the state says so) it
//! commands a stop and records no step; new actors are swapped in between ticks after a check.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use fastrlap_core::bus::{
    Bus, BusPublisher, BusSample, BusSubscriber, Delivery, Wake, attach, wait,
};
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

/// What the controller listens to.
struct Inputs {
    features: BusSubscriber<Features>,
    states: BusSubscriber<VehicleState>,
    models: BusSubscriber<ModelUpdate>,
    /// The sensors hold the latch and say so in every state; a request seen here stops the
    /// car's commands at once, before the first state that shows it.
    estops: BusSubscriber<EstopRequest>,
}

/// The controller between ticks: its actor, the state machine, and what it has seen.
struct Controller<'a> {
    config: &'a Config,
    options: &'a Options,
    health: Health,
    runtime: Runtime,
    actor: Actor,
    practice: Practice,
    ports: Ports,
    rng: Xoshiro256PlusPlus,
    /// The newest states, to pair with features.
    recent: VecDeque<VehicleState>,
    /// Features waiting for their state.
    pending: Option<BusSample<Features>>,
    step: u64,
    episode: u64,
    estop_requested: bool,
    watchdog_ns: u64,
    last_features_ns: Option<u64>,
    /// The state a watchdog stop last answered (one stop per state).
    stopped_for: Option<u64>,
    mode: DriveMode,
    last_report: Instant,
    last_offer: Instant,
    ticks: u64,
}

/// Runs until SIGINT/SIGTERM.
pub fn run(bus: &Bus, config: &Config, car: &CarConfig, options: &Options) -> Result<()> {
    let health = Health::start(bus, OnboardService::Controller)?;
    let runtime = Runtime::init(config)?;
    let actor = runtime.actor(&options.actor)?;
    let checkpoints = fastrlap_practice::checkpoints::Checkpoints::load(&options.checkpoints)?;
    let practice = Practice::new(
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
    let inputs = Inputs {
        features: bus.subscriber()?,
        states: bus.subscriber()?,
        models: bus.subscriber()?,
        estops: bus.subscriber()?,
    };
    let ports = Ports {
        commands: bus.publisher_with(delivery)?,
        steps: bus.publisher_with(delivery)?,
        telemetry: bus.publisher_with(delivery)?,
    };
    let waitset = bus.waitset()?;
    let _guards = attach(
        &waitset,
        [
            inputs.features.listener(),
            inputs.states.listener(),
            inputs.models.listener(),
            inputs.estops.listener(),
        ],
    )?;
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
    let mut c = Controller {
        config,
        options,
        health,
        runtime,
        actor,
        practice,
        ports,
        rng: Xoshiro256PlusPlus::seed_from_u64(options.seed ^ 0x5eed_ac70),
        recent: VecDeque::with_capacity(STATES_KEPT),
        pending: None,
        step: options.first_step,
        episode: 0,
        estop_requested: false,
        watchdog_ns: config.controller.watchdog_ms * 1_000_000,
        last_features_ns: None,
        stopped_for: None,
        mode: DriveMode::Stop,
        last_report: Instant::now(),
        last_offer: Instant::now(),
        ticks: 0,
    };
    c.health.set_model_version(c.actor.info.version);
    c.health.ready(&format!(
        "waiting for features (actor version {})",
        c.actor.info.version
    ));

    loop {
        c.health.tick();
        let wake = wait(&waitset, c.wait_timeout())?;
        if wake == Wake::Terminate || bus.termination_requested() {
            tracing::info!("termination requested");
            c.health.stopping("termination requested");
            return Ok(());
        }
        if c.last_offer.elapsed() >= OFFER_HISTORY_EVERY {
            // An uplink restarted meanwhile gets the steps it missed (the topic's history).
            c.ports.steps.offer_history()?;
            c.last_offer = Instant::now();
        }
        c.take_models(&inputs.models)?;
        c.take_states(&inputs.estops, &inputs.states)?;
        match c.take_features(&inputs.features)? {
            Some((sample, state)) => c.on_features(&sample, state)?,
            None => c.on_no_features()?,
        }
    }
}

impl Controller<'_> {
    /// How long to wait for input: until the newest features turn stale at the latest, so
    /// that the watchdog's stop is not late.
    fn wait_timeout(&self) -> Duration {
        let poll =
            Duration::from_millis((self.config.controller.watchdog_ms / 4).max(5)).min(BEAT_EVERY);
        self.last_features_ns.map_or(poll, |t| {
            let due = (t + self.watchdog_ns).saturating_sub(monotonic_ns());
            Duration::from_nanos(due).clamp(Duration::from_micros(500), poll)
        })
    }

    /// Swaps in each proposed actor that loads and matches its announced hash.
    fn take_models(&mut self, models: &BusSubscriber<ModelUpdate>) -> Result<()> {
        models.clear_events()?;
        while let Some(sample) = models.receive()? {
            let update = *sample.payload();
            match load_actor(&self.runtime, &update) {
                Ok(new) => {
                    tracing::info!(version = new.info.version, path = %new.info.path.display(), "new actor");
                    self.ports.telemetry(
                        0,
                        TelemetryKind::ModelLoaded,
                        new.info.version as i64,
                        0.0,
                        "actor",
                    )?;
                    self.actor = new;
                    // The old session's memory back to the kernel, or the controller's
                    // resident memory swings by megabytes with each actor and ratchets.
                    fastrlap_core::realtime::release_freed_memory();
                    self.health.set_model_version(self.actor.info.version);
                }
                Err(e) => {
                    tracing::warn!(
                        "refused a new actor, keeping version {}: {e:#}",
                        self.actor.info.version
                    );
                    self.health
                        .error(format!("refused actor version {}: {e:#}", update.version));
                    self.ports.telemetry(
                        0,
                        TelemetryKind::ModelRefused,
                        update.version as i64,
                        0.0,
                        &format!("{e:#}"),
                    )?;
                }
            }
        }
        Ok(())
    }

    /// E-stop requests, then the states (which carry the latch from the sensors on).
    fn take_states(
        &mut self,
        estops: &BusSubscriber<EstopRequest>,
        states: &BusSubscriber<VehicleState>,
    ) -> Result<()> {
        estops.clear_events()?;
        while let Some(r) = estops.receive()? {
            self.estop_requested = r.payload().latch != 0;
        }
        states.clear_events()?;
        while let Some(s) = states.receive()? {
            if s.payload().estop != 0 {
                // From here the states carry the latch, and its release.
                self.estop_requested = false;
            }
            if self.recent.len() == STATES_KEPT {
                self.recent.pop_front();
            }
            self.recent.push_back(*s.payload());
        }
        Ok(())
    }

    /// The newest features with their state, once that is here (published before the
    /// frame, so normally at once); older features are skipped.
    fn take_features(
        &mut self,
        features: &BusSubscriber<Features>,
    ) -> Result<Option<(BusSample<Features>, VehicleState)>> {
        features.clear_events()?;
        let mut skipped = 0;
        while let Some(f) = features.receive()? {
            if self.pending.is_some() {
                skipped += 1;
            }
            self.pending = Some(f);
        }
        if skipped > 0 {
            tracing::warn!(skipped, "fell behind: acting on the newest features only");
        }
        let state = self.pending.as_ref().and_then(|f| {
            self.recent
                .iter()
                .rev()
                .find(|s| s.stamp == f.payload().stamp)
                .copied()
        });
        Ok(state.and_then(|state| Some((self.pending.take()?, state))))
    }

    /// Commands a stop answering `answers`; the first one after driving also says why, in
    /// the telemetry and (with `status`) in the service's status. True if it was driving.
    fn stop(
        &mut self,
        answers: Stamp,
        sensor_time_ns: u64,
        why: &str,
        status: Option<&str>,
    ) -> Result<bool> {
        let was_driving = self.mode != DriveMode::Stop;
        if was_driving {
            self.ports.telemetry(
                sensor_time_ns,
                TelemetryKind::ModeChange,
                DriveMode::Stop as i64,
                0.0,
                why,
            )?;
            if let Some(s) = status {
                self.health.set_status(s);
            }
            self.mode = DriveMode::Stop;
        }
        self.ports.command(answers, 0.0, 0.0, DriveMode::Stop)?;
        Ok(was_driving)
    }

    /// No new features: stop the car, once per state, if they have gone stale while
    /// frames go on. In lockstep the car waits for its command: nothing is ever stale.
    fn on_no_features(&mut self) -> Result<()> {
        let now = monotonic_ns();
        let stale = !self.options.lossless
            && self
                .last_features_ns
                .is_some_and(|t| now.saturating_sub(t) >= self.watchdog_ns);
        let Some(s) = self.recent.back().copied() else {
            return Ok(());
        };
        if !stale || self.stopped_for == Some(s.stamp.seq) {
            return Ok(());
        }
        let status = Some("stopped: no features");
        if self.stop(
            s.stamp,
            s.sensor_time_ns,
            "watchdog: features stale",
            status,
        )? {
            tracing::warn!(
                "watchdog: no features for {} ms: stop",
                self.config.controller.watchdog_ms
            );
            self.practice.interrupt();
        }
        self.stopped_for = Some(s.stamp.seq);
        Ok(())
    }

    /// New features with their state: a stop if they are stale or the e-stop holds, else
    /// one tick of the state machine and the actor.
    fn on_features(&mut self, sample: &BusSample<Features>, state: VehicleState) -> Result<()> {
        let f = sample.payload();
        self.last_features_ns = Some(f.stamp.capture_ns);
        let age = monotonic_ns().saturating_sub(f.stamp.capture_ns);
        if age > self.watchdog_ns && !self.options.lossless {
            if self.stop(f.stamp, state.sensor_time_ns, "watchdog: data stale", None)? {
                tracing::warn!(age_ms = age / 1_000_000, "watchdog: features stale: stop");
            }
            self.practice.interrupt();
            return Ok(());
        }
        if state.estop != 0 || self.estop_requested {
            // The e-stop holds: stop, record no step, and start a new episode after it.
            let status = Some("stopped: e-stop latched");
            if self.stop(f.stamp, state.sensor_time_ns, "e-stop", status)? {
                tracing::warn!("e-stop latched: stop; practice paused");
            }
            self.practice.interrupt();
            self.health.progress(1);
            return Ok(());
        }
        self.act(f, &state)
    }

    /// One practice tick: the state machine, the actor's sampled (or mean) action, the
    /// command, the step record and the telemetry of what happened.
    fn act(&mut self, f: &Features, state: &VehicleState) -> Result<()> {
        let t = state.sensor_time_ns as f64 * 1e-9;
        let tick = self.practice.observe(t, state);
        let policy_action = if tick.policy {
            self.policy(f, &tick.proprio)
        } else {
            None
        };
        let decision: Decision = self.practice.decide(&tick, policy_action);
        self.ports.command(
            f.stamp,
            decision.actuation.speed,
            decision.actuation.steering,
            decision.mode,
        )?;
        if tick.flags & step_flags::EPISODE_START != 0 {
            self.episode += 1;
        }
        let flags = tick.step_flags(policy_action.is_some());
        let (step, episode, actor_version) = (self.step, self.episode, self.actor.info.version);
        self.ports.steps.publish(|r, _| {
            r.stamp = f.stamp;
            r.step = step;
            r.episode = episode;
            r.sensor_time_ns = state.sensor_time_ns;
            r.actor_version = actor_version;
            r.features.copy_from_slice(&f.values[..FEATURE_DIM]);
            r.proprio = tick.proprio;
            r.action = decision.action;
            r.reward = tick.reward;
            r.flags = flags;
            r.checkpoint = tick.checkpoint;
        })?;
        self.step += 1;
        self.ticks += 1;
        self.health.progress(1);
        self.stopped_for = None;
        if decision.mode != self.mode {
            self.ports.telemetry(
                state.sensor_time_ns,
                TelemetryKind::ModeChange,
                decision.mode as i64,
                0.0,
                decision.mode.name(),
            )?;
            self.mode = decision.mode;
        }
        for event in &tick.events {
            self.event(state.sensor_time_ns, event)?;
        }
        self.report();
        Ok(())
    }

    /// The actor's action for these features: sampled, or its mean with `--eval`; None if
    /// it failed (the state machine then brakes).
    fn policy(&mut self, f: &Features, proprio: &[f32]) -> Option<[f32; 2]> {
        match self.actor.run(&f.values, proprio) {
            Ok(dist) => {
                let raw = [0, 1].map(|k| {
                    if self.options.eval {
                        dist.mean[k]
                    } else {
                        let eps: f32 = StandardNormal.sample(&mut self.rng);
                        dist.mean[k] + dist.log_std[k].exp() * eps
                    }
                });
                Some(self.practice.squash(raw))
            }
            Err(e) => {
                tracing::error!("actor failed: {e}");
                self.health.error(format!("actor failed: {e}"));
                None
            }
        }
    }

    /// Telemetry (and a log line) for what the state machine saw happen.
    fn event(&mut self, ns: u64, event: &Event) -> Result<()> {
        match *event {
            Event::CheckpointReached(i) => {
                self.ports
                    .telemetry(ns, TelemetryKind::CheckpointReached, i as i64, 0.0, "")?
            }
            Event::LapCompleted(n, lap) => {
                tracing::info!("lap {n}: {lap:.2} s (checkpoints)");
                self.ports.telemetry(
                    ns,
                    TelemetryKind::LapCompleted,
                    n as i64,
                    lap,
                    "checkpoints",
                )?
            }
            Event::Collision(n, accel) => {
                tracing::info!("collision {n} ({accel:.0} m/s^2): recovering");
                self.ports.telemetry(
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
        Ok(())
    }

    /// Every five seconds of driving: the rate, mode, laps and actor in the status and the
    /// log (a stop's status stays until the car drives again).
    fn report(&mut self) {
        if self.last_report.elapsed() < Duration::from_secs(5) {
            return;
        }
        let per_s = self.ticks as f64 / self.last_report.elapsed().as_secs_f64();
        self.health.set_status(format!(
            "{} at {per_s:.1} Hz, actor version {}, {} laps",
            self.mode.name(),
            self.actor.info.version,
            self.practice.laps()
        ));
        tracing::info!(
            ticks_per_s = per_s,
            mode = self.mode.name(),
            laps = self.practice.laps(),
            collisions = self.practice.collisions(),
            actor_version = self.actor.info.version,
            "controlling"
        );
        self.ticks = 0;
        self.last_report = Instant::now();
    }
}
