//! fastrlap-sensors: owns the vehicle. Publishes camera frames, vehicle state (and, in the
//! simulator, ground truth) at the control rate and applies the newest command each step;
//! with no command for a while it brakes to a stop, as a real car's failsafe does. It holds
//! the e-stop latch: while latched it brakes, whatever the commands say.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use clap::Parser;
use fastrlap_core::bus::{
    Bus, BusPublisher, BusSubscriber, Delivery, Ipc, WaitSet, Wake, attach, wait,
};
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::config::{Backend, CarConfig, Config, SensorsConfig};
use fastrlap_core::health::{BEAT_EVERY, Health, OnboardService};
use fastrlap_core::launch::{CarArgs, CommandLine, ServiceArgs};
use fastrlap_core::messages::{
    CameraFrame, Command, DriveMode, EstopRequest, FRAME_SIZE, SimTruth, Stamp, TelemetryEvent,
    TelemetryKind, TrainerProgress, VehicleState,
};
use fastrlap_sim::DriverKind;
use std::ffi::OsString;

pub mod camera;
pub mod car;
pub mod estop;
pub mod sim_vehicle;
pub mod vehicle;

pub use car::CarVehicle;
pub use sim_vehicle::SimVehicle;
use vehicle::{Input, Vehicle};

/// The command line of `fastrlap-sensors`.
#[derive(Parser, Debug, Clone, PartialEq)]
#[command(
    name = "fastrlap-sensors",
    version,
    about = "Owns the vehicle: publishes camera frames and state, applies commands",
    long_about = "Owns the vehicle: publishes camera frames, vehicle state and (in the simulator) \
        ground truth on the car's iceoryx2 bus at the configured rate, and applies the newest \
        command each step. With no command for command_timeout_ms it brakes to a stop. \
        It holds the e-stop: latched (fastrlap estop, a gamepad, the trainer), it brakes and \
        refuses motion commands until a release; the latch survives a restart of this \
        service. Stops on SIGINT/SIGTERM, or after --laps / --duration."
)]
pub struct SensorsArgs {
    #[command(flatten)]
    pub target: CarArgs,
    /// Track file (the simulator backend; a real car drives where it is).
    #[arg(long)]
    pub track: Option<PathBuf>,
    /// Seed of the simulator's sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Advance one step only when the command answering the last frame has arrived
    /// (deterministic, as fast as the consumers allow) instead of on the clock.
    #[arg(long, conflicts_with = "time_scale")]
    pub lockstep: bool,
    /// On the clock, this many times faster than real time (simulator only).
    #[arg(long, default_value_t = 1.0)]
    pub time_scale: f64,
    /// Drive with a scripted driver (demo or expert) through the command topic.
    #[arg(long, value_parser = parse_driver)]
    pub driver: Option<DriverKind>,
    /// Stop after this many ground-truth laps.
    #[arg(long)]
    pub laps: Option<usize>,
    /// Stop after this many simulated seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// With --lockstep: step only as fast as the trainer keeps up with its fixed updates
    /// per step (`fastrlap-trainer serve --updates-per-step`), through the uplink.
    #[arg(long, requires = "lockstep")]
    pub wait_for_trainer: bool,
}

pub fn parse_driver(s: &str) -> Result<DriverKind, String> {
    s.parse()
}

impl ServiceArgs for SensorsArgs {
    const BINARY: &'static str = "fastrlap-sensors";

    fn to_args(&self) -> Vec<OsString> {
        CommandLine::new()
            .car(&self.target)
            .path_opt("track", self.track.as_deref())
            .value("seed", self.seed)
            .flag("lockstep", self.lockstep)
            .value_opt(
                "time-scale",
                (self.time_scale != 1.0).then_some(self.time_scale),
            )
            .value_opt("driver", self.driver)
            .value_opt("laps", self.laps)
            .value_opt("duration", self.duration)
            .flag("wait-for-trainer", self.wait_for_trainer)
            .build()
    }
}

/// How the service paces its steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pacing {
    /// On the clock, `time_scale` times faster than real time (1 on a car).
    Realtime { time_scale: f64 },
    /// One step only when the command answering the last frame has arrived: deterministic,
    /// as fast as the consumers allow.
    Lockstep,
}

/// What this run of the service does.
#[derive(Debug, Clone)]
pub struct Options {
    pub car: String,
    /// The simulator's track.
    pub track: Option<PathBuf>,
    pub seed: u64,
    pub pacing: Pacing,
    /// Drive with a scripted driver through the command topic.
    pub driver: Option<DriverKind>,
    /// Stop after this many ground-truth laps (simulator).
    pub laps: Option<usize>,
    /// Stop after this many simulated seconds.
    pub duration_s: Option<f64>,
    /// Lockstep only: before each step, wait until the trainer has the steps up to
    /// `wait_slack` ago and has done the updates it owes for them (`TrainerProgress`,
    /// relayed by the uplink), so a run keeps the trainer's updates per step.
    pub wait_for_trainer: Option<u64>,
}

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct Summary {
    pub frames: u64,
    pub commands: u64,
    pub lap_times_s: Vec<f64>,
    pub collisions: u32,
    pub sim_time_s: f64,
}

/// Frames whose stamps a command may answer: the most recent ones.
const ANSWERABLE_FRAMES: usize = 64;
/// How often a lockstep car waiting for its command offers the frame again (see
/// `BusPublisher::offer_history`).
const LOCKSTEP_OFFER_EVERY: Duration = Duration::from_millis(250);
/// How often the service reports its rates.
const REPORT_EVERY: Duration = Duration::from_secs(5);

fn ns(seconds: f64) -> u64 {
    (seconds * 1e9).round() as u64
}

/// The vehicle of `car`'s backend: the one place that knows which it is.
fn vehicle(config: &Config, car: &CarConfig, options: &Options) -> Result<Box<dyn Vehicle>> {
    Ok(match car.backend {
        Backend::Sim => {
            let track = match (&options.track, &car.track) {
                (Some(track), _) => track.clone(),
                (None, Some(track)) => config.resolve(track),
                (None, None) => bail!(
                    "car {:?} is simulated: give its --track, or track in [cars.{}]",
                    options.car,
                    options.car
                ),
            };
            Box::new(SimVehicle::new(
                config,
                car,
                &track,
                options.seed,
                options.driver,
            )?)
        }
        Backend::Car => {
            let realtime =
                matches!(options.pacing, Pacing::Realtime { time_scale } if time_scale == 1.0);
            if !realtime || options.driver.is_some() || options.laps.is_some() {
                bail!(
                    "car {:?} is a real car: it runs on the clock at real time, with no scripted \
                     driver and no --laps (those are the simulator's)",
                    options.car
                );
            }
            Box::new(CarVehicle::new(&options.car, car)?)
        }
    })
}

/// The publishers and subscriber of the service.
struct Ports {
    frames: BusPublisher<CameraFrame>,
    states: BusPublisher<VehicleState>,
    truth: BusPublisher<SimTruth>,
    telemetry: BusPublisher<TelemetryEvent>,
    /// The scripted driver's commands go out like anyone else's.
    driver_commands: Option<BusPublisher<Command>>,
}

/// What the service listens to.
struct Inputs {
    commands: BusSubscriber<Command>,
    estop: BusSubscriber<EstopRequest>,
}

/// The command being applied and when it arrived (s, on [`Service::command_clock_s`]).
#[derive(Debug, Clone, Copy)]
struct Applied {
    command: Command,
    received_s: f64,
}

struct Service<'a> {
    bus: &'a Bus,
    settings: SensorsConfig,
    options: Options,
    vehicle: Box<dyn Vehicle>,
    ports: Ports,
    recent: VecDeque<Stamp>,
    applied: Option<Applied>,
    braking: bool,
    /// The failsafe brakes: the last command went stale.
    failsafe: bool,
    unknown_mode_warned: bool,
    /// The device fault being reported, if any.
    fault: Option<String>,
    estop: estop::Latch,
    /// Frames published while the e-stop held: the controller records no step for them.
    estopped_frames: u64,
    summary: Summary,
    health: Health,
}

impl Service<'_> {
    fn sensor_time_ns(&self) -> u64 {
        ns(self.vehicle.time_s())
    }

    /// Publishes state, truth and frame for the vehicle as it is now; returns the stamp.
    /// The frame goes last, so that anything computed from it (features) can always find
    /// its state.
    fn publish_observation(&mut self) -> Result<Stamp> {
        let vehicle = &mut self.vehicle;
        let stamp = self.ports.frames.next_stamp();
        let mut state = vehicle.state(stamp);
        state.estop = u32::from(self.estop.latched().is_some());
        self.ports.states.publish(|s, _| *s = state)?;
        if let Some(truth) = vehicle.truth(stamp) {
            self.ports.truth.publish(|t, _| *t = truth)?;
        }
        self.ports.frames.publish(|f, own| {
            debug_assert_eq!(own.seq, stamp.seq);
            f.width = FRAME_SIZE as u32;
            f.height = FRAME_SIZE as u32;
            f.sensor_time_ns = vehicle.capture(&mut f.rgb);
            f.stamp = stamp;
        })?;
        if self.recent.len() == ANSWERABLE_FRAMES {
            self.recent.pop_front();
        }
        self.recent.push_back(stamp);
        self.summary.frames += 1;
        if state.estop != 0 {
            self.estopped_frames += 1;
        }

        if let (Some((speed, steering)), Some(publisher)) =
            (self.vehicle.scripted(), self.ports.driver_commands.as_mut())
        {
            publisher.publish(|c, own| {
                *c = Command {
                    stamp: own,
                    answers: stamp,
                    speed: speed as f32,
                    steering: steering as f32,
                    mode: DriveMode::Scripted as u32,
                }
            })?;
        }
        Ok(stamp)
    }

    fn telemetry(&mut self, kind: TelemetryKind, index: i64, value: f64, text: &str) -> Result<()> {
        let t_ns = self.sensor_time_ns();
        self.ports.telemetry.event(t_ns, kind, index, value, text)?;
        Ok(())
    }

    /// Now, on the clock a command's age is judged on: in real time the monotonic clock (in
    /// vehicle seconds), as on the car; in lockstep the vehicle's. The simulator's own clock
    /// stands at its last step while the sensors wait for the next tick, so on it a command
    /// in real time would look a period younger than it is and the failsafe would brake a
    /// period late.
    fn command_clock_s(&self) -> f64 {
        match self.options.pacing {
            Pacing::Realtime { time_scale } => monotonic_ns() as f64 * 1e-9 * time_scale,
            Pacing::Lockstep => self.vehicle.time_s(),
        }
    }

    /// Takes every pending command; keeps the newest that answers a frame of this run.
    /// Returns whether one answers frame `waiting_for`.
    fn take_commands(
        &mut self,
        commands: &BusSubscriber<Command>,
        waiting_for: u64,
    ) -> Result<bool> {
        commands.clear_events()?;
        let mut answered = false;
        while let Some(sample) = commands.receive()? {
            let c = *sample.payload();
            if !self.recent.contains(&c.answers) {
                tracing::debug!(?c, "ignoring a command that answers no recent frame");
                continue;
            }
            let newer = self
                .applied
                .is_none_or(|a| c.answers.seq >= a.command.answers.seq);
            if newer {
                self.applied = Some(Applied {
                    command: c,
                    received_s: self.command_clock_s(),
                });
                self.summary.commands += 1;
            }
            answered |= c.answers.seq == waiting_for;
        }
        Ok(answered)
    }

    /// Applies every pending e-stop request; a latch drops the command being applied, so
    /// that a release waits for a fresh one.
    fn take_estop(&mut self, requests: &BusSubscriber<EstopRequest>) -> Result<()> {
        requests.clear_events()?;
        while let Some(sample) = requests.receive()? {
            let request = *sample.payload();
            match self.estop.apply(&request) {
                Some(estop::Change::Latched(l)) => self.latched(&l)?,
                Some(estop::Change::Released(source)) => {
                    tracing::warn!("e-stop released by {}", source.name());
                    self.health
                        .set_status("e-stop released: waiting for commands");
                    self.telemetry(
                        TelemetryKind::EstopReleased,
                        source as i64,
                        0.0,
                        source.name(),
                    )?;
                    self.applied = None;
                }
                None => tracing::debug!(?request, "e-stop request changes nothing"),
            }
        }
        Ok(())
    }

    fn latched(&mut self, l: &estop::Latched) -> Result<()> {
        tracing::warn!(
            "E-STOP latched by {}: braking until `fastrlap estop --release`",
            l.why
        );
        self.health
            .set_status(format!("E-STOP latched ({})", l.why));
        self.telemetry(TelemetryKind::EstopLatched, l.source as i64, 0.0, &l.why)?;
        self.applied = None;
        Ok(())
    }

    /// Whether a device is failing now; reports each fault and each recovery once. A
    /// command from before a fault is not resumed after it.
    fn device_fault(&mut self) -> Result<bool> {
        let fault = self.vehicle.fault();
        if fault != self.fault {
            let n = self.vehicle.faults() as i64;
            match &fault {
                Some(what) => {
                    tracing::warn!("device fault: {what}: braking until it is back");
                    self.health.error(format!("device fault: {what}"));
                    self.health
                        .set_status(format!("braking: device fault: {what}"));
                    self.telemetry(TelemetryKind::DeviceFault, n, 0.0, what)?;
                    self.applied = None;
                }
                None => {
                    tracing::info!("devices back: driving on fresh commands");
                    self.telemetry(TelemetryKind::DeviceRecovered, n, 0.0, "devices back")?;
                }
            }
            self.fault = fault;
        }
        Ok(self.fault.is_some())
    }

    /// The input for the next step: the applied command, or the brakes if it is stale or
    /// the e-stop holds. The failsafe's brakes (a command gone stale) are announced on the
    /// telemetry, so that a recording shows when they came on after a fault.
    fn input(&mut self) -> Result<Input> {
        if self.estop.latched().is_some() {
            self.applied = None;
            return Ok(Input::Brake);
        }
        let timeout = self.settings.command_timeout_ms as f64 / 1000.0;
        let now = self.command_clock_s();
        let fresh = self
            .applied
            .filter(|a| now - a.received_s <= timeout + 1e-9);
        match (fresh, self.applied, self.failsafe) {
            (None, Some(stale), false) => {
                self.failsafe = true;
                let since = now - stale.received_s;
                self.telemetry(
                    TelemetryKind::FailsafeBrake,
                    0,
                    since,
                    "no fresh command: failsafe braking",
                )?;
            }
            (Some(_), _, true) => {
                self.failsafe = false;
                self.telemetry(TelemetryKind::FailsafeReleased, 0, 0.0, "fresh commands")?;
            }
            _ => {}
        }
        let brake = match fresh {
            None => true,
            Some(a) => match a.command.drive_mode() {
                Some(DriveMode::Stop) => true,
                Some(_) => false,
                None => {
                    if !self.unknown_mode_warned {
                        tracing::warn!(mode = a.command.mode, "command with unknown mode: braking");
                        self.unknown_mode_warned = true;
                    }
                    true
                }
            },
        };
        if brake != self.braking && self.applied.is_some() {
            if brake {
                tracing::warn!("no fresh command for {timeout:.1} s or a stop command: braking");
            } else {
                tracing::info!("commands resumed");
            }
        }
        self.braking = brake;
        Ok(match fresh {
            Some(a) if !brake => Input::Drive {
                speed: f64::from(a.command.speed),
                steering: f64::from(a.command.steering),
                fresh_for: (timeout - (now - a.received_s)).max(0.0),
            },
            _ => Input::Brake,
        })
    }

    /// Waits until `deadline` (realtime) or until frame `seq` is answered (lockstep),
    /// taking commands as they come. False when termination was requested.
    fn wait(
        &mut self,
        inputs: &Inputs,
        waitset: &WaitSet<Ipc>,
        seq: u64,
        deadline: Option<Instant>,
    ) -> Result<bool> {
        let mut last_note = Instant::now();
        loop {
            self.health.tick();
            self.take_estop(&inputs.estop)?;
            let answered = self.take_commands(&inputs.commands, seq)?;
            let timeout = match deadline {
                Some(d) => {
                    let now = Instant::now();
                    if now >= d {
                        return Ok(true);
                    }
                    (d - now).min(BEAT_EVERY)
                }
                None => {
                    if answered {
                        return Ok(true);
                    }
                    // A consumer restarted since the frame went out gets it now.
                    self.ports.frames.offer_history()?;
                    self.ports.states.offer_history()?;
                    if last_note.elapsed() > REPORT_EVERY {
                        tracing::info!(
                            frame = seq,
                            "lockstep: waiting for the command answering frame {seq}"
                        );
                        last_note = Instant::now();
                    }
                    LOCKSTEP_OFFER_EVERY.min(BEAT_EVERY)
                }
            };
            if wait(waitset, timeout)? == Wake::Terminate || self.bus.termination_requested() {
                return Ok(false);
            }
        }
    }

    /// Waits until the trainer has caught up with frame `seq` (see
    /// [`Options::wait_for_trainer`]), or until the e-stop latches: a latch is taken at
    /// once, whatever the trainer is doing. False when termination was requested.
    fn wait_for_trainer(
        &mut self,
        inputs: &Inputs,
        trainer: &TrainerWait,
        latest: &mut Option<TrainerProgress>,
        seq: u64,
    ) -> Result<bool> {
        let mut last_note = Instant::now();
        loop {
            self.health.tick();
            self.take_estop(&inputs.estop)?;
            if self.estop.latched().is_some() {
                return Ok(true);
            }
            trainer.progress.clear_events()?;
            if let Some(p) = trainer.progress.latest()? {
                *latest = Some(*p.payload());
            }
            let ready =
                latest.is_some_and(|p| p.caught_up == 1 && p.steps_through + trainer.slack >= seq);
            if ready {
                return Ok(true);
            }
            if last_note.elapsed() > REPORT_EVERY {
                tracing::info!(
                    frame = seq,
                    trainer = ?latest.map(|p| (p.steps_through, p.updates, p.caught_up == 1)),
                    "lockstep: waiting for the trainer (steps it has, updates, caught up)"
                );
                last_note = Instant::now();
            }
            if wait(&trainer.waitset, BEAT_EVERY)? == Wake::Terminate
                || self.bus.termination_requested()
            {
                return Ok(false);
            }
        }
    }
}

/// The trainer's progress, for [`Options::wait_for_trainer`]: it wakes a WaitSet of its
/// own (with the e-stop), so that commands are not taken while the car waits for it.
struct TrainerWait {
    progress: BusSubscriber<TrainerProgress>,
    waitset: WaitSet<Ipc>,
    slack: u64,
}

/// Runs the service until its laps or duration are done, or SIGINT/SIGTERM.
pub fn run(bus: &Bus, config: &Config, options: Options) -> Result<Summary> {
    let car = config.car(&options.car)?;
    let health = Health::start(bus, OnboardService::Sensors)?;
    let vehicle = vehicle(config, car, &options)?;
    // In lockstep a slow consumer (a recorder, say) slows the simulation instead of losing
    // data; on the clock nothing may stall the car.
    let delivery = match options.pacing {
        Pacing::Lockstep => Delivery::Lossless,
        Pacing::Realtime { .. } => Delivery::Lossy,
    };
    let ports = Ports {
        frames: bus.publisher_with(delivery)?,
        states: bus.publisher_with(delivery)?,
        truth: bus.publisher_with(delivery)?,
        telemetry: bus.publisher_with(delivery)?,
        driver_commands: match options.driver {
            Some(_) => Some(bus.publisher_with(delivery)?),
            None => None,
        },
    };
    let inputs = Inputs {
        commands: bus.subscriber()?,
        estop: bus.subscriber()?,
    };
    let trainer_wait = match options.wait_for_trainer {
        Some(slack) => Some(TrainerWait {
            progress: bus.subscriber()?,
            waitset: bus.waitset()?,
            slack,
        }),
        None => None,
    };
    let mut trainer = None;
    let _trainer_guards = match &trainer_wait {
        Some(t) => attach(&t.waitset, [t.progress.listener(), inputs.estop.listener()])?,
        None => Vec::new(),
    };
    let waitset = bus.waitset()?;
    let _guards = attach(
        &waitset,
        [inputs.commands.listener(), inputs.estop.listener()],
    )?;
    let latch = estop::Latch::open(&estop::latch_file(&options.car));
    tracing::info!(
        car = %options.car,
        track = ?options.track,
        rate_hz = config.sensors.rate_hz,
        command_timeout_ms = config.sensors.command_timeout_ms,
        pacing = ?options.pacing,
        driver = ?options.driver,
        seed = options.seed,
        backend = vehicle.backend(),
        "sensors started"
    );
    let mut service = Service {
        bus,
        settings: config.sensors.clone(),
        options,
        vehicle,
        ports,
        recent: VecDeque::with_capacity(ANSWERABLE_FRAMES),
        applied: None,
        braking: true,
        failsafe: false,
        unknown_mode_warned: false,
        fault: None,
        estop: latch,
        estopped_frames: 0,
        summary: Summary::default(),
        health,
    };
    if let Some(l) = service.estop.latched().cloned() {
        tracing::warn!(file = %service.estop.file().display(), "the e-stop was latched when this service last ran");
        service.latched(&l)?;
    }

    let period = Duration::from_secs_f64(1.0 / service.settings.rate_hz);
    let wall_period = match service.options.pacing {
        Pacing::Realtime { time_scale } => Some(period.div_f64(time_scale)),
        Pacing::Lockstep => None,
    };
    let start = Instant::now();
    // --duration counts from here: a car's clock does not start at zero.
    let started_s = service.vehicle.time_s();
    let mut last_report = (Instant::now(), 0u64);
    let mut stamp = service.publish_observation()?;
    let backend = service.vehicle.backend();
    service
        .health
        .ready(&format!("{backend} at {} Hz", service.settings.rate_hz));
    loop {
        // In lockstep a latched e-stop paces the frames in real time: the car stands as long
        // as a person holds it, and the pause does not use up the run's simulated minutes
        // (unpaced, the stopped loop runs hundreds of frames a second).
        let deadline = match (wall_period, service.estop.latched()) {
            (Some(p), _) => Some(start + p.mul_f64((stamp.seq + 1) as f64)),
            (None, Some(_)) => Some(Instant::now() + period),
            (None, None) => None,
        };
        let mut go = service.wait(&inputs, &waitset, stamp.seq, deadline)?;
        // While the e-stop holds the controller records no steps: nothing for the trainer
        // to catch up with, and those frames never will be steps.
        if let (true, Some(t), None) = (go, &trainer_wait, service.estop.latched()) {
            let seq = stamp.seq.saturating_sub(service.estopped_frames);
            go = service.wait_for_trainer(&inputs, t, &mut trainer, seq)?;
        }
        if !go {
            tracing::info!("termination requested");
            service.health.stopping("termination requested: braking");
            break;
        }
        let input = if service.device_fault()? {
            Input::Brake
        } else {
            service.input()?
        };
        let happened = service.vehicle.step(input);
        if let Some(lap) = happened.lap_s {
            let n = service.vehicle.laps().len();
            tracing::info!("lap {n} completed in {lap:.2} s (ground truth)");
            service.telemetry(TelemetryKind::LapCompleted, n as i64, lap, "ground truth")?;
        }
        if let Some(peak) = happened.collision {
            let n = service.vehicle.collisions();
            tracing::info!("collision {n} (ground truth), peak {peak:.0} m/s^2");
            service.telemetry(TelemetryKind::Collision, n as i64, peak, "ground truth")?;
        }
        stamp = service.publish_observation()?;
        service.health.progress(1);

        let vehicle = &service.vehicle;
        let laps_done = service
            .options
            .laps
            .is_some_and(|n| vehicle.laps().len() >= n);
        let time_done = service
            .options
            .duration_s
            .is_some_and(|d| vehicle.time_s() - started_s >= d - 1e-9);
        if last_report.0.elapsed() >= REPORT_EVERY {
            let frames = service.summary.frames - last_report.1;
            let per_s = frames as f64 / last_report.0.elapsed().as_secs_f64();
            if service.fault.is_none() && service.estop.latched().is_none() {
                service.health.set_status(format!(
                    "{backend}: {per_s:.1} frames/s, {}",
                    if service.braking {
                        "braking (no fresh command)"
                    } else {
                        "driving"
                    }
                ));
            }
            tracing::info!(
                frames_per_s = per_s,
                vehicle_time_s = vehicle.time_s(),
                commands = service.summary.commands,
                braking = service.braking,
                "sensors running"
            );
            last_report = (Instant::now(), service.summary.frames);
        }
        if laps_done || time_done {
            tracing::info!(vehicle_time_s = vehicle.time_s(), "run complete");
            break;
        }
    }
    let last = stamp.seq as i64;
    service.telemetry(
        TelemetryKind::RunEnded,
        last,
        service.vehicle.time_s(),
        "sensors stopped",
    )?;
    let vehicle = &service.vehicle;
    service.summary.lap_times_s = vehicle.laps().to_vec();
    service.summary.collisions = vehicle.collisions();
    service.summary.sim_time_s = vehicle.time_s();
    Ok(service.summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The command line a launcher renders parses back into the same arguments.
    #[test]
    fn the_rendered_command_line_parses_back() {
        let all = SensorsArgs {
            target: CarArgs::new(Some(PathBuf::from("/etc/fastrlap/fastrlap.toml")), "car-1"),
            track: Some(PathBuf::from("tracks/indoor c.toml")),
            seed: 7,
            lockstep: false,
            time_scale: 2.5,
            driver: Some(DriverKind::Expert),
            laps: Some(3),
            duration: Some(12.5),
            wait_for_trainer: false,
        };
        let few = SensorsArgs {
            target: CarArgs::new(None, &all.target.car),
            track: None,
            lockstep: true,
            time_scale: 1.0,
            driver: None,
            laps: None,
            duration: None,
            wait_for_trainer: true,
            ..all.clone()
        };
        for args in [all, few] {
            let line = std::iter::once(OsString::from(SensorsArgs::BINARY)).chain(args.to_args());
            assert_eq!(SensorsArgs::try_parse_from(line).unwrap(), args);
        }
    }
}
