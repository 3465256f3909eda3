//! `fastrlap practice`: the whole system as it runs on a car and a workstation. Every
//! service is a process of its own (sensors on the simulator, encoder, controller, uplink,
//! recorder, trainer), supervised like systemd would: restarted when one dies, stopped in
//! order at the end or on Ctrl-C. It records the slow demo lap, picks checkpoints from it,
//! hands the demo to the trainer and practises; the lap times, collisions and pictures it
//! leaves are the paper's measures.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_core::bus::{Bus, BusSubscriber, Topic, Wake, wait};
use fastrlap_core::config::Config;
use fastrlap_core::messages::{
    CameraFrame, DriveMode, Features, SimTruth, StepRecord, TelemetryEvent, TelemetryKind,
    TrainerProgress,
};
use fastrlap_sim::Scene;
use fastrlap_sim::geometry::Vec2;
use fastrlap_sim::world::World;
use fastrlap_trainer::agent::{Agent, AgentConfig};
use serde::Serialize;

use crate::experiment::{Ablations, Lap, Metrics};
use crate::procs::{Service, wait_for_file};
use crate::stack::path_arg;

#[derive(Args, Clone)]
pub struct PracticeArgs {
    /// Track file (format 1).
    #[arg(long)]
    pub track: PathBuf,
    /// Simulated minutes of practice (after the demo lap).
    #[arg(long, default_value_t = 20.0)]
    pub minutes: f64,
    /// Folder for the run: recordings, logs, metrics.json, laps.png, paths.png. Must not
    /// hold an earlier run.
    #[arg(long)]
    pub out: PathBuf,
    /// Drive on the clock as a car does; the trainer trains as fast as it can beside it, so
    /// results depend on the machine's speed.
    #[arg(long, conflicts_with = "lockstep")]
    pub realtime: bool,
    /// Step the simulation only when the trainer has done its updates for the steps so far
    /// (the default): results hold on a slow machine.
    #[arg(long)]
    pub lockstep: bool,
    /// In lockstep, critic updates per control step (RLPD's update-to-data ratio); each full
    /// update is 8 critic minibatches and one actor step.
    #[arg(long, default_value_t = 8)]
    pub utd: u32,
    /// Steps the trainer receives before its first update [default: the config's
    /// [trainer] start_training].
    #[arg(long)]
    pub start_training: Option<u64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub ablations: Ablations,
    /// Configuration file [default: $FASTRLAP_CONFIG or config/fastrlap.toml].
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The car of the config to practise with.
    #[arg(long, default_value = "sim")]
    pub car: String,
    /// This run's name on the bus (fastrlap/NAME/...) [default: the car's name]; runs side
    /// by side on one machine need different names.
    #[arg(long)]
    pub name: Option<String>,
}

/// The services, in the order they start (the reverse of the order they stop).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Role {
    Recorder,
    Trainer,
    Uplink,
    Encoder,
    Controller,
    Sensors,
}

impl Role {
    const ALL: [Role; 6] = [
        Role::Recorder,
        Role::Trainer,
        Role::Uplink,
        Role::Encoder,
        Role::Controller,
        Role::Sensors,
    ];

    fn binary(self) -> &'static str {
        match self {
            Role::Recorder => "fastrlap-recorder",
            Role::Trainer => "fastrlap-trainer",
            Role::Uplink => "fastrlap-uplink",
            Role::Encoder => "fastrlap-encoder",
            Role::Controller => "fastrlap-controller",
            Role::Sensors => "fastrlap-sensors",
        }
    }
}

/// A service gives up after this many restarts: something is wrong beyond a crash.
const MAX_RESTARTS: u32 = 10;
/// How long the last steps may take to reach the trainer after the drive.
const SETTLE_WITHIN: Duration = Duration::from_secs(60);
/// Wait before a restart, as systemd's RestartSec.
const RESTART_AFTER: Duration = Duration::from_millis(500);

/// What a practice run is made of: the files and arguments its services start with.
struct Plan {
    args: PracticeArgs,
    name: String,
    out: PathBuf,
    config: PathBuf,
    checkpoints: PathBuf,
    actor: PathBuf,
    demo: PathBuf,
    duration_s: f64,
}

impl Plan {
    fn common(&self) -> Result<Vec<String>> {
        Ok(vec![
            "--car".into(),
            self.name.clone(),
            "--config".into(),
            path_arg(&self.config)?,
        ])
    }

    /// The arguments of `role`'s next start, given what the run has done so far.
    fn args(&self, role: Role, seen: &Seen, recorder_starts: u32) -> Result<Vec<String>> {
        let lockstep = !self.args.realtime;
        let mut a = Vec::new();
        match role {
            Role::Trainer => {
                a.push("serve".to_string());
                a.extend(self.common()?);
            }
            // The recorder reads no configuration.
            Role::Recorder => a.extend(["--car".to_string(), self.name.clone()]),
            _ => a.extend(self.common()?),
        }
        let seed = self.args.seed.to_string();
        match role {
            Role::Recorder => {
                let file = match recorder_starts {
                    0 => "practice.mcap".to_string(),
                    n => format!("practice.{n}.mcap"),
                };
                a.extend([
                    "--out".into(),
                    path_arg(&self.out.join(file))?,
                    "--ready-file".into(),
                    path_arg(&self.out.join(".recorder-ready"))?,
                ]);
            }
            Role::Trainer => {
                a.extend(["--seed".into(), seed]);
                if !self.args.ablations.no_demo_data {
                    a.extend([
                        "--demo".into(),
                        path_arg(&self.demo)?,
                        "--checkpoints".into(),
                        path_arg(&self.checkpoints)?,
                    ]);
                }
                if lockstep {
                    let per_step = f64::from(self.args.utd) / AgentConfig::default().utd as f64;
                    a.extend(["--updates-per-step".into(), per_step.to_string()]);
                }
                if self.args.ablations.no_pseudo_resets {
                    a.push("--no-pseudo-resets".into());
                }
                if self.args.ablations.state_based {
                    a.push("--state-based".into());
                }
            }
            Role::Uplink => {}
            Role::Encoder => {
                if lockstep {
                    a.push("--lockstep".into());
                }
                if self.args.ablations.state_based {
                    a.push("--state-based".into());
                }
            }
            Role::Controller => {
                a.extend([
                    "--actor".into(),
                    path_arg(&self.actor)?,
                    "--checkpoints".into(),
                    path_arg(&self.checkpoints)?,
                    "--seed".into(),
                    seed,
                    // A restarted controller continues the step numbering.
                    "--first-step".into(),
                    seen.next_step.to_string(),
                ]);
                if lockstep {
                    a.push("--lockstep".into());
                }
                if self.args.ablations.no_pseudo_resets {
                    a.push("--no-pseudo-resets".into());
                }
            }
            Role::Sensors => {
                let left = (self.duration_s - seen.elapsed_s()).max(0.1);
                a.extend([
                    "--track".into(),
                    path_arg(&self.args.track)?,
                    "--seed".into(),
                    seed,
                    "--duration".into(),
                    format!("{left:.1}"),
                ]);
                if lockstep {
                    a.extend(["--lockstep".into(), "--wait-for-trainer".into()]);
                }
            }
        }
        Ok(a)
    }
}

/// A free TCP port on loopback for this run's link between car and trainer.
fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .context("cannot find a free port for the trainer")?
        .port())
}

/// Writes `DIR/fastrlap.toml`: the given configuration with this run's car name, its own
/// folders and keys under DIR, and a loopback port of its own, so runs never share state.
fn write_run_config(base: &Config, args: &PracticeArgs, name: &str, out: &Path) -> Result<PathBuf> {
    let car = args.car.as_str();
    let mut table: toml::Table = if base.path.is_file() {
        let text = std::fs::read_to_string(&base.path)
            .with_context(|| format!("cannot read {}", base.path.display()))?;
        toml::from_str(&text).with_context(|| format!("{}", base.path.display()))?
    } else {
        toml::Table::new()
    };
    let abs = |p: &Path| -> Result<toml::Value> {
        let p = base.resolve(p);
        let p = p
            .canonicalize()
            .or_else(|_| std::path::absolute(&p))
            .with_context(|| format!("{}", p.display()))?;
        Ok(toml::Value::String(path_arg(&p)?))
    };
    let section = |table: &mut toml::Table, key: &str| -> Result<toml::Table> {
        match table.remove(key) {
            None => Ok(toml::Table::new()),
            Some(toml::Value::Table(t)) => Ok(t),
            Some(_) => bail!("{}: [{key}] is not a table", base.path.display()),
        }
    };
    // The car, under this run's name, with its simulator file found from here.
    let mut cars = section(&mut table, "cars")?;
    let mut car_table = match cars.remove(car) {
        Some(toml::Value::Table(t)) => t,
        _ => toml::Table::from_iter([("backend".to_string(), "sim".into())]),
    };
    if let Some(sim) = &base.car(car)?.sim_config {
        car_table.insert("sim_config".into(), abs(sim)?);
    }
    table.insert(
        "cars".into(),
        toml::Value::Table(toml::Table::from_iter([(
            name.to_string(),
            toml::Value::Table(car_table),
        )])),
    );
    let mut ort = section(&mut table, "onnxruntime")?;
    if let Some(lib) = &base.onnxruntime.library {
        ort.insert("library".into(), abs(lib)?);
    }
    table.insert("onnxruntime".into(), toml::Value::Table(ort));
    let mut encoder = section(&mut table, "encoder")?;
    encoder.insert("model".into(), abs(&base.encoder.model)?);
    table.insert("encoder".into(), toml::Value::Table(encoder));

    let here = |p: &str| -> Result<toml::Value> { Ok(path_arg(&out.join(p))?.into()) };
    let endpoint = toml::Value::Array(vec![format!("tcp/127.0.0.1:{}", free_port()?).into()]);
    let mut uplink = section(&mut table, "uplink")?;
    let mut uplink_zenoh = section(&mut uplink, "zenoh")?;
    uplink.insert("spool_dir".into(), here("spool")?);
    uplink.insert("models_dir".into(), here("models")?);
    uplink.insert("public_key".into(), here("keys/actor.pub")?);
    uplink_zenoh.insert("connect".into(), endpoint.clone());
    uplink_zenoh.insert("listen".into(), toml::Value::Array(vec![]));
    uplink_zenoh.insert("multicast_scouting".into(), false.into());
    uplink.insert("zenoh".into(), toml::Value::Table(uplink_zenoh));
    table.insert("uplink".into(), toml::Value::Table(uplink));
    let mut trainer = section(&mut table, "trainer")?;
    let mut trainer_zenoh = section(&mut trainer, "zenoh")?;
    trainer.insert("signing_key".into(), here("keys/actor.key")?);
    trainer.insert("data_dir".into(), here("trainer")?);
    if let Some(n) = args.start_training {
        trainer.insert("start_training".into(), toml::Value::Integer(n as i64));
    }
    trainer_zenoh.insert("listen".into(), endpoint);
    trainer_zenoh.insert("connect".into(), toml::Value::Array(vec![]));
    trainer_zenoh.insert("multicast_scouting".into(), false.into());
    trainer.insert("zenoh".into(), toml::Value::Table(trainer_zenoh));
    table.insert("trainer".into(), toml::Value::Table(trainer));

    let path = out.join("fastrlap.toml");
    let text = format!(
        "# The configuration of this practice run (written by fastrlap practice from {}).\n\n{}",
        base.path.display(),
        toml::to_string(&table).context("cannot write the run's configuration")?
    );
    std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(path)
}

/// What the supervisor has seen on the bus.
#[derive(Default)]
struct Seen {
    /// Simulated time of earlier runs of the sensors (a restarted simulator starts at 0).
    earlier_s: f64,
    last: Option<SimTruth>,
    /// Collisions at the start of the lap in progress, in the current simulator's count.
    lap_collisions_from: u32,
    laps: Vec<Lap>,
    /// The lap in progress and every completed lap's path (ground truth, m).
    path: Vec<Vec2>,
    lap_paths: Vec<Vec<Vec2>>,
    collisions: u32,
    next_step: u64,
    mode: Option<DriveMode>,
    actor_on_car: Option<i64>,
    progress: Option<TrainerProgress>,
    new_laps: Vec<Lap>,
}

impl Seen {
    fn elapsed_s(&self) -> f64 {
        self.earlier_s + self.last.map_or(0.0, |t| t.sim_time_ns as f64 * 1e-9)
    }

    fn truth(&mut self, t: SimTruth) {
        if let Some(prev) = self.last
            && t.sim_time_ns < prev.sim_time_ns
        {
            // The sensors were restarted: a new simulator from the start line.
            self.earlier_s += prev.sim_time_ns as f64 * 1e-9;
            self.collisions += prev.collisions;
            self.lap_collisions_from = 0;
            self.path.clear();
            self.last = None;
        }
        if let Some(prev) = self.last
            && t.laps > prev.laps
        {
            let lap = Lap {
                t_s: self.earlier_s + t.sim_time_ns as f64 * 1e-9,
                lap_s: t.last_lap_s,
                collisions: t.collisions - self.lap_collisions_from,
            };
            self.lap_collisions_from = t.collisions;
            self.laps.push(lap.clone());
            self.new_laps.push(lap);
            self.lap_paths.push(std::mem::take(&mut self.path));
        }
        self.path.push(Vec2::new(t.pose[0], t.pose[1]));
        self.last = Some(t);
    }

    fn collisions_total(&self) -> u32 {
        self.collisions + self.last.map_or(0, |t| t.collisions)
    }
}

/// The topics the supervisor watches.
struct Watch {
    truth: BusSubscriber<SimTruth>,
    telemetry: BusSubscriber<TelemetryEvent>,
    steps: BusSubscriber<StepRecord>,
    progress: BusSubscriber<TrainerProgress>,
}

impl Watch {
    fn new(bus: &Bus) -> Result<Watch> {
        Ok(Watch {
            truth: bus.subscriber_with_buffer(SimTruth::MAX_BUFFER)?,
            telemetry: bus.subscriber_with_buffer(TelemetryEvent::MAX_BUFFER)?,
            steps: bus.subscriber_with_buffer(StepRecord::MAX_BUFFER)?,
            progress: bus.subscriber()?,
        })
    }

    fn drain(&self, seen: &mut Seen) -> Result<()> {
        for l in [
            self.truth.listener(),
            self.telemetry.listener(),
            self.steps.listener(),
            self.progress.listener(),
        ] {
            l.try_wait(|_| {})
                .map_err(|e| anyhow::anyhow!("reading events: {e:?}"))?;
        }
        // In turns, so that no topic starves the others.
        const BATCH: usize = 32;
        loop {
            let n = self.truth.take(BATCH, |s| seen.truth(*s.payload()))?
                + self.telemetry.take(BATCH, |s| {
                    let e = s.payload();
                    match e.telemetry_kind() {
                        Some(TelemetryKind::ModeChange) => {
                            seen.mode = DriveMode::from_u32(e.index as u32)
                        }
                        Some(TelemetryKind::ModelLoaded) => seen.actor_on_car = Some(e.index),
                        _ => {}
                    }
                })?
                + self.steps.take(BATCH, |s| {
                    seen.next_step = seen.next_step.max(s.payload().step + 1)
                })?;
            if n == 0 {
                break;
            }
        }
        if let Some(p) = self.progress.latest()? {
            seen.progress = Some(*p.payload());
        }
        Ok(())
    }
}

/// The running services and their restarts.
struct Supervisor {
    plan: Plan,
    logs: PathBuf,
    running: BTreeMap<Role, Service>,
    restarts: BTreeMap<Role, u32>,
}

#[derive(Serialize)]
struct RunState<'a> {
    services: BTreeMap<&'a str, ServiceState>,
    /// Step records the controller published (numbers 0 to this, exclusive).
    steps_published: u64,
    /// Steps the trainer has stored, every one below this number.
    steps_stored: u64,
}

#[derive(Serialize)]
struct ServiceState {
    pid: Option<u32>,
    restarts: u32,
    log: String,
}

impl Supervisor {
    fn start(&mut self, role: Role, seen: &Seen) -> Result<()> {
        let restarts = self.restarts.get(&role).copied().unwrap_or(0);
        let recorder_starts = self.restarts.get(&Role::Recorder).copied().unwrap_or(0);
        let args = self.plan.args(role, seen, recorder_starts)?;
        let log = self.logs.join(format!("{}.log", role.binary()));
        let mut service = Service::start_supervised(role.binary(), &args, &log)?;
        if role == Role::Recorder {
            let ready = self.plan.out.join(".recorder-ready");
            wait_for_file(&mut service, &ready, Duration::from_secs(30))?;
            let _ = std::fs::remove_file(&ready);
        }
        tracing::debug!(service = role.binary(), restarts, "started");
        self.running.insert(role, service);
        self.write_state(seen)
    }

    /// `DIR/services.json` (every second): each service's pid, restarts and log, and the
    /// steps the controller published and the trainer has stored, for operators and tests.
    fn write_state(&self, seen: &Seen) -> Result<()> {
        let services: BTreeMap<&str, ServiceState> = Role::ALL
            .iter()
            .map(|r| {
                (
                    r.binary(),
                    ServiceState {
                        pid: self.running.get(r).and_then(Service::pid),
                        restarts: self.restarts.get(r).copied().unwrap_or(0),
                        log: self
                            .logs
                            .join(format!("{}.log", r.binary()))
                            .display()
                            .to_string(),
                    },
                )
            })
            .collect();
        let state = RunState {
            services,
            steps_published: seen.next_step,
            steps_stored: seen.progress.map_or(0, |p| p.steps_through),
        };
        let path = self.plan.out.join("services.json");
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&state)? + "\n")?;
        std::fs::rename(&tmp, &path)?;
        Ok(())
    }

    /// Restarts whatever died; true when the sensors finished the run.
    fn check(&mut self, seen: &Seen) -> Result<bool> {
        for role in Role::ALL {
            let Some(service) = self.running.get_mut(&role) else {
                continue;
            };
            let Some(status) = service.try_wait()? else {
                continue;
            };
            self.running.remove(&role);
            if role == Role::Sensors && status.success() {
                return Ok(true);
            }
            let n = self.restarts.entry(role).or_insert(0);
            *n += 1;
            if *n > MAX_RESTARTS {
                bail!(
                    "{} keeps exiting ({status}, {MAX_RESTARTS} restarts): see {}",
                    role.binary(),
                    self.logs.join(format!("{}.log", role.binary())).display()
                );
            }
            tracing::warn!(
                "{} exited ({status}): restarting it (restart {n}; log {})",
                role.binary(),
                self.logs.join(format!("{}.log", role.binary())).display()
            );
            std::thread::sleep(RESTART_AFTER);
            self.start(role, seen)?;
        }
        Ok(false)
    }

    /// Stops the services, the car first and the recorder last.
    fn stop_all(&mut self, seen: &Seen) {
        for role in Role::ALL.iter().rev() {
            if let Some(mut s) = self.running.remove(role) {
                let grace = if *role == Role::Trainer {
                    Duration::from_secs(60)
                } else {
                    Duration::from_secs(20)
                };
                match s.stop(grace) {
                    Ok(status) if status.success() => {}
                    Ok(status) => tracing::warn!("{} stopped with {status}", role.binary()),
                    Err(e) => tracing::warn!("cannot stop {}: {e:#}", role.binary()),
                }
            }
        }
        let _ = self.write_state(seen);
    }
}

/// The one-line live view.
struct View {
    tty: bool,
    started: Instant,
    last_draw: Option<Instant>,
    last_updates: Option<(Instant, u64)>,
    updates_per_s: f64,
    minutes: f64,
}

impl View {
    fn new(minutes: f64) -> View {
        let now = Instant::now();
        View {
            tty: std::io::stdout().is_terminal(),
            started: now,
            last_draw: None,
            last_updates: None,
            updates_per_s: 0.0,
            minutes,
        }
    }

    fn line(&mut self, seen: &Seen) -> String {
        let updates = seen.progress.map_or(0, |p| p.updates);
        let now = Instant::now();
        match self.last_updates {
            Some((t, u)) if now.duration_since(t) >= Duration::from_secs(5) => {
                self.updates_per_s =
                    (updates - u.min(updates)) as f64 / now.duration_since(t).as_secs_f64();
                self.last_updates = Some((now, updates));
            }
            None => self.last_updates = Some((now, updates)),
            _ => {}
        }
        let since_lap = seen.elapsed_s() - seen.laps.last().map_or(0.0, |l| l.t_s);
        let fmt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1} s"));
        let best = seen.laps.iter().map(|l| l.lap_s).reduce(f64::min);
        let mode = match seen.mode {
            Some(DriveMode::Practice) => "PRACTICE",
            Some(DriveMode::Recover) => "RECOVER",
            Some(DriveMode::Scripted) => "SCRIPTED",
            Some(DriveMode::Stop) | None => "STOP",
        };
        format!(
            "{:5.1}/{:.0} min  {mode:<8}  lap {:5.1} s  last {}  best {}  laps {}  collisions {}  trainer {:.1} upd/s, actor v{} (car v{})  wall {:.0} s",
            seen.elapsed_s() / 60.0,
            self.minutes,
            since_lap,
            fmt(seen.laps.last().map(|l| l.lap_s)),
            fmt(best),
            seen.laps.len(),
            seen.collisions_total(),
            self.updates_per_s,
            seen.progress.map_or(0, |p| p.actor_version),
            seen.actor_on_car.map_or("-".into(), |v| v.to_string()),
            self.started.elapsed().as_secs_f64()
        )
    }

    fn draw(&mut self, seen: &mut Seen) {
        let mut out = std::io::stdout().lock();
        for lap in seen.new_laps.drain(..) {
            let clear = if self.tty { "\r\x1b[2K" } else { "" };
            let _ = writeln!(
                out,
                "{clear}lap {:3}: {:6.2} s, {} collision(s), at {:.1} min",
                seen.laps.len(),
                lap.lap_s,
                lap.collisions,
                lap.t_s / 60.0
            );
        }
        let every = if self.tty {
            Duration::from_millis(500)
        } else {
            Duration::from_secs(30)
        };
        if self.last_draw.is_none_or(|t| t.elapsed() >= every) {
            let line = self.line(seen);
            let _ = if self.tty {
                write!(out, "\r\x1b[2K{line}")
            } else {
                writeln!(out, "{line}")
            };
            let _ = out.flush();
            self.last_draw = Some(Instant::now());
        }
    }

    fn finish(&self) {
        if self.tty {
            println!();
        }
    }
}

/// Refuses bad arguments before anything starts.
fn check(args: &PracticeArgs) -> Result<()> {
    if !(args.minutes.is_finite() && args.minutes > 0.0) {
        bail!("--minutes must be a positive number, got {}", args.minutes);
    }
    if args.realtime && args.utd != 8 {
        bail!("--utd sets the pace of lockstep practice; --realtime trains as fast as it can");
    }
    if args.utd == 0 {
        bail!("--utd must be at least 1");
    }
    if args.out.join("practice.mcap").exists() || args.out.join("trainer").exists() {
        bail!(
            "{} holds an earlier practice run: give another --out",
            args.out.display()
        );
    }
    Ok(())
}

/// Waits until the encoder and the controller listen, so that the first frame is answered.
fn wait_for_consumers(bus: &Bus, supervisor: &mut Supervisor, seen: &Seen) -> Result<()> {
    let start = Instant::now();
    while bus.subscriber_count::<CameraFrame>()? == 0 || bus.subscriber_count::<Features>()? == 0 {
        if supervisor.check(seen)? {
            bail!("the run ended before it started");
        }
        if start.elapsed() > Duration::from_secs(120) {
            bail!("the encoder and the controller were not listening within 120 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

pub fn run(args: PracticeArgs) -> Result<()> {
    let started = Instant::now();
    check(&args)?;
    let base = Config::load(args.config.as_deref())?;
    let car = base.car(&args.car)?.clone();
    let track = crate::load_track(&args.track)?;
    let name = args.name.clone().unwrap_or_else(|| args.car.clone());
    std::fs::create_dir_all(args.out.join("logs"))
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let out = args
        .out
        .canonicalize()
        .with_context(|| format!("{}", args.out.display()))?;
    let probe = Bus::open(&name, "fastrlap-practice")?;
    if probe.subscriber_count::<CameraFrame>()? > 0 {
        bail!("a car named {name:?} is on this bus already: give this run another --name");
    }
    drop(probe);
    let config_path = write_run_config(&base, &args, &name, &out)?;
    let config = Config::load(Some(&config_path))?;
    // What the encoder and the trainer will load, checked here rather than in a restart loop.
    fastrlap_inference::Runtime::init(&config)?.encoder(&config.resolve(&config.encoder.model))?;
    fastrlap_link::signing::generate(&out.join("keys"), "actor")?;

    // The references: the privileged expert (in-process) and the slow demo lap (through
    // the services, recorded as the car would record it).
    let params = crate::load_sim_params(car.sim_config.map(|p| base.resolve(&p)).as_deref())?;
    let scene = Arc::new(Scene::new(track, &params.camera));
    let expert_s = crate::experiment::expert_lap(&scene, &params, f64::from(car.max_speed))?;
    println!("expert lap (privileged, for reference): {expert_s:.2} s");
    let lap_args = crate::demo::LapArgs {
        track: args.track.clone(),
        out: out.clone(),
        car: name.clone(),
        config: Some(config_path.clone()),
        seed: args.seed,
        time_scale: None,
        timeout_s: 900,
    };
    let (demo, summary) = crate::demo::record(&lap_args, "demo", "demo")?;
    println!(
        "demo lap: {:.2} s, {} collision(s) -> {}",
        summary.lap_time_s,
        summary.collisions,
        demo.display()
    );
    let checkpoints = out.join("checkpoints.toml");
    let c = crate::runs::checkpoints_from_demo(&demo, Some(&name), None, &config)?;
    c.save(&checkpoints)?;
    println!(
        "{} checkpoints from the demo lap -> {}",
        c.points.len(),
        checkpoints.display()
    );
    // The trainer's first actor, the same weights its agent starts from.
    let agent_config = AgentConfig {
        action_range: config.controller.action_range,
        ..AgentConfig::default()
    };
    let agent = Agent::new(agent_config, args.seed, &candle_core::Device::Cpu)?;
    let actor = out.join("actor-initial.onnx");
    std::fs::write(
        &actor,
        fastrlap_trainer::export_actor(&agent, 0, "untrained actor")?,
    )?;
    drop(agent);

    let plan = Plan {
        duration_s: args.minutes * 60.0,
        args: args.clone(),
        name: name.clone(),
        out: out.clone(),
        config: config_path,
        checkpoints,
        actor,
        demo,
    };
    let bus = Bus::open(&name, "fastrlap-practice")?;
    let watch = Watch::new(&bus)?;
    let mut seen = Seen::default();
    let mut supervisor = Supervisor {
        plan,
        logs: out.join("logs"),
        running: BTreeMap::new(),
        restarts: BTreeMap::new(),
    };
    println!(
        "practising {:.0} simulated minutes ({}); services' logs in {}",
        args.minutes,
        if args.realtime {
            "real time".to_string()
        } else {
            format!("lockstep, {} critic updates per step", args.utd)
        },
        out.join("logs").display()
    );
    let result = practise(&bus, &watch, &mut seen, &mut supervisor, args.minutes);
    supervisor.stop_all(&seen);
    let completed = result?;

    let mut metrics = Metrics {
        track: scene.world.track.name.clone(),
        seed: args.seed,
        minutes: if completed {
            args.minutes
        } else {
            seen.elapsed_s() / 60.0
        },
        demo_lap_s: summary.lap_time_s,
        expert_lap_s: expert_s,
        t2f_s: None,
        best_lap_s: None,
        median_last5_s: None,
        collisions_total: seen.collisions_total(),
        collisions_median_last5: None,
        laps: seen.laps.clone(),
        updates: seen.progress.map_or(0, |p| p.updates),
        wall_s: started.elapsed().as_secs_f64(),
        ablations: args.ablations.names(),
        encoder: config.resolve(&config.encoder.model).display().to_string(),
    };
    metrics.summarise();
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&metrics)? + "\n",
    )?;
    crate::charts::laps_chart(&metrics, &out.join("laps.png"))?;
    paths_picture(
        &scene.world,
        &metrics,
        &seen.lap_paths,
        &seen.path,
        &out.join("paths.png"),
    )?;
    crate::experiment::print(&metrics, &out);
    if !completed {
        bail!(
            "interrupted after {:.1} simulated minutes: the services were stopped; the metrics \
             are of what was driven (steps not yet with the trainer stay in the car's spool)",
            metrics.minutes
        );
    }
    Ok(())
}

/// Starts the services and follows the run until the sensors finish it (true) or Ctrl-C
/// (false).
fn practise(
    bus: &Bus,
    watch: &Watch,
    seen: &mut Seen,
    supervisor: &mut Supervisor,
    minutes: f64,
) -> Result<bool> {
    for role in [
        Role::Recorder,
        Role::Trainer,
        Role::Uplink,
        Role::Encoder,
        Role::Controller,
    ] {
        supervisor.start(role, seen)?;
    }
    wait_for_consumers(bus, supervisor, seen)?;
    supervisor.start(Role::Sensors, seen)?;
    let waitset = bus.waitset()?;
    let attach = |l| {
        waitset
            .attach_notification(l)
            .map_err(|e| anyhow::anyhow!("cannot wait on a topic: {e:?}"))
    };
    let _g = [
        attach(watch.truth.listener())?,
        attach(watch.telemetry.listener())?,
        attach(watch.steps.listener())?,
        attach(watch.progress.listener())?,
    ];
    let mut view = View::new(minutes);
    let mut state_written = Instant::now();
    loop {
        if wait(&waitset, Duration::from_millis(200))? == Wake::Terminate
            || bus.termination_requested()
        {
            view.finish();
            return Ok(false);
        }
        watch.drain(seen)?;
        view.draw(seen);
        if state_written.elapsed() >= Duration::from_secs(1) {
            supervisor.write_state(seen)?;
            state_written = Instant::now();
        }
        if supervisor.check(seen)? {
            view.finish();
            settle(&waitset, watch, seen, supervisor)?;
            return Ok(true);
        }
    }
}

/// After the drive: waits until the trainer has stored every step the controller published
/// (the last batches are still on their way), so that the run's data is complete.
fn settle(
    waitset: &fastrlap_core::bus::WaitSet<fastrlap_core::bus::Ipc>,
    watch: &Watch,
    seen: &mut Seen,
    supervisor: &mut Supervisor,
) -> Result<()> {
    let start = Instant::now();
    loop {
        watch.drain(seen)?;
        let stored = seen.progress.map_or(0, |p| p.steps_through);
        if stored >= seen.next_step {
            supervisor.write_state(seen)?;
            return Ok(());
        }
        if start.elapsed() > SETTLE_WITHIN {
            tracing::warn!(
                published = seen.next_step,
                stored,
                "the trainer has not stored every step within {SETTLE_WITHIN:?}: the rest stays in the car's spool"
            );
            return Ok(());
        }
        supervisor.check(seen)?;
        wait(waitset, Duration::from_millis(100))?;
    }
}

/// `paths.png`: the track from above with an early, a middle and the best lap's path (or,
/// with no lap, the path driven since the last start).
fn paths_picture(
    world: &World,
    m: &Metrics,
    paths: &[Vec<Vec2>],
    driven: &[Vec2],
    out: &Path,
) -> Result<()> {
    use crate::charts::{blue, green, red, text};
    let mut canvas = crate::picture::MapCanvas::new(world, 900)?;
    canvas.draw_track(world);
    let mut picks: Vec<(usize, &str, tiny_skia::Color)> = Vec::new();
    if !paths.is_empty() {
        let best = m
            .laps
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.lap_s.total_cmp(&b.1.lap_s))
            .map_or(0, |(i, _)| i);
        picks.push((0, "first lap", blue()));
        let middle = paths.len() / 2;
        if middle != 0 && middle != best {
            picks.push((middle, "middle lap", green()));
        }
        if best != 0 {
            picks.push((best, "best lap", red()));
        }
    }
    for (row, (i, label, color)) in picks.iter().enumerate() {
        canvas.stroke(&paths[*i], false, *color, 3.0);
        let line = format!("{label} ({}): {:.1} s", i + 1, m.laps[*i].lap_s);
        text(
            &mut canvas.pixmap,
            12.0,
            12.0 + row as f32 * 22.0,
            &line,
            2.0,
            *color,
        );
    }
    if picks.is_empty() {
        canvas.stroke(driven, false, blue(), 3.0);
        text(
            &mut canvas.pixmap,
            12.0,
            12.0,
            "no lap completed: the path driven",
            2.0,
            blue(),
        );
    }
    canvas.save(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth(t_s: f64, laps: u32, last_lap_s: f64, collisions: u32) -> SimTruth {
        SimTruth {
            sim_time_ns: (t_s * 1e9) as u64,
            laps,
            last_lap_s,
            collisions,
            ..SimTruth::default()
        }
    }

    /// A restarted simulator counts from zero again; the run's laps, times and collisions
    /// go on from where they were.
    #[test]
    fn laps_and_collisions_carry_over_a_simulator_restart() {
        let mut seen = Seen::default();
        seen.truth(truth(10.0, 0, 0.0, 1));
        seen.truth(truth(30.0, 1, 30.0, 3));
        seen.truth(truth(40.0, 1, 30.0, 4));
        // Restart: time, laps and collisions start again.
        seen.truth(truth(0.1, 0, 0.0, 0));
        seen.truth(truth(25.0, 1, 25.0, 2));
        let near = |a: f64, b: f64| (a - b).abs() < 1e-9;
        assert_eq!(seen.laps.len(), 2);
        assert!(near(seen.laps[0].t_s, 30.0) && seen.laps[0].collisions == 3);
        assert!(near(seen.laps[1].t_s, 65.0) && near(seen.laps[1].lap_s, 25.0));
        assert_eq!(seen.laps[1].collisions, 2);
        assert_eq!(seen.collisions_total(), 6);
        assert!(near(seen.elapsed_s(), 65.0));
        assert_eq!(seen.lap_paths.len(), 2);
    }

    /// The run's configuration keeps the run's state in its folder and links the car and
    /// the trainer on one port of their own.
    #[test]
    fn the_run_config_keeps_everything_in_the_run_folder() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let base = Config::load(Some(&root.join("config/fastrlap.toml"))).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let args = PracticeArgs {
            track: root.join("tracks/indoor-c.toml"),
            minutes: 1.0,
            out: dir.path().to_path_buf(),
            realtime: false,
            lockstep: false,
            utd: 8,
            start_training: Some(100),
            seed: 0,
            ablations: Ablations::default(),
            config: None,
            car: "sim".into(),
            name: Some("run-a".into()),
        };
        let path = write_run_config(&base, &args, "run-a", dir.path()).unwrap();
        let c = Config::load(Some(&path)).unwrap();
        assert!(c.car("run-a").is_ok() && c.car("sim").is_err());
        assert_eq!(c.resolve(&c.uplink.spool_dir), dir.path().join("spool"));
        assert_eq!(c.resolve(&c.trainer.data_dir), dir.path().join("trainer"));
        assert_eq!(c.trainer.start_training, 100);
        assert_eq!(c.uplink.zenoh.connect, c.trainer.zenoh.listen);
        assert_ne!(c.trainer.zenoh.listen, base.trainer.zenoh.listen);
        assert!(c.resolve(&c.encoder.model).is_file());
    }
}
