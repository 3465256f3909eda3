//! What a practice run is made of: its services, their command lines, and the run's own
//! configuration (folders, keys and a loopback port of its own).

use super::*;
use fastrlap_core::launch::CarArgs;
use fastrlap_trainer::agent::AgentConfig;

/// The services, in the order they start (the reverse of the order they stop).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(super) enum Role {
    Recorder,
    Trainer,
    Uplink,
    Encoder,
    Controller,
    Sensors,
}

impl Role {
    pub(super) const ALL: [Role; 6] = [
        Role::Recorder,
        Role::Trainer,
        Role::Uplink,
        Role::Encoder,
        Role::Controller,
        Role::Sensors,
    ];

    pub(super) fn binary(self) -> &'static str {
        match self {
            Role::Recorder => RecorderArgs::BINARY,
            Role::Trainer => ServeArgs::BINARY,
            Role::Uplink => UplinkArgs::BINARY,
            Role::Encoder => EncoderArgs::BINARY,
            Role::Controller => ControllerArgs::BINARY,
            Role::Sensors => SensorsArgs::BINARY,
        }
    }
}

/// A service that needs this many restarts within [`RESTART_WINDOW`] is given up on:
/// something is wrong beyond a crash (systemd's StartLimitBurst). Crashes further apart
/// are restarted however many there are over hours of practice.
pub(super) const MAX_RESTARTS: usize = 5;
pub(super) const RESTART_WINDOW: Duration = Duration::from_secs(60);
/// How long the last steps may take to reach the trainer after the drive.
pub(super) const SETTLE_WITHIN: Duration = Duration::from_secs(60);
/// Wait before a restart, as systemd's RestartSec.
pub(super) const RESTART_AFTER: Duration = Duration::from_millis(500);

/// What a practice run is made of: the files and arguments its services start with.
pub(super) struct Plan {
    pub(super) args: PracticeArgs,
    pub(super) name: String,
    pub(super) out: PathBuf,
    pub(super) config: PathBuf,
    pub(super) checkpoints: PathBuf,
    pub(super) actor: PathBuf,
    pub(super) demo: PathBuf,
    pub(super) duration_s: f64,
}

impl Plan {
    /// The command line of `role`'s next start, given what the run has done so far.
    pub(super) fn args(&self, role: Role, seen: &Seen, recorder_starts: u32) -> Vec<OsString> {
        let lockstep = !self.args.realtime;
        let ablations = &self.args.ablations;
        let target = CarArgs::new(Some(self.config.clone()), &self.name);
        let seed = self.args.seed;
        match role {
            Role::Recorder => {
                let file = match recorder_starts {
                    0 => "practice.mcap".to_string(),
                    n => format!("practice.{n}.mcap"),
                };
                RecorderArgs {
                    target: target.clone(),
                    out: self.out.join(file),
                    ready_file: Some(self.out.join(".recorder-ready")),
                }
                .to_args()
            }
            Role::Trainer => {
                let demo = !ablations.no_demo_data;
                ServeArgs {
                    config: target.config.clone(),
                    cars: vec![target.car.clone()],
                    demo: demo.then(|| self.demo.clone()),
                    checkpoints: demo.then(|| self.checkpoints.clone()),
                    listen: Vec::new(),
                    data: None,
                    signing_key: None,
                    updates_per_step: lockstep
                        .then(|| f64::from(self.args.utd) / AgentConfig::default().utd as f64),
                    replay_capacity: None,
                    threads: None,
                    seed,
                    initial_actor: Some(self.actor.clone()),
                    no_pseudo_resets: ablations.no_pseudo_resets,
                    state_based: ablations.state_based,
                }
                .to_args()
            }
            Role::Uplink => UplinkArgs {
                target: target.clone(),
                connect: Vec::new(),
                spool: None,
                models: None,
                public_key: None,
            }
            .to_args(),
            Role::Encoder => EncoderArgs {
                target: target.clone(),
                model: None,
                lockstep,
                state_based: ablations.state_based,
            }
            .to_args(),
            Role::Controller => ControllerArgs {
                target: target.clone(),
                actor: self.actor.clone(),
                checkpoints: self.checkpoints.clone(),
                eval: false,
                seed,
                lockstep,
                no_pseudo_resets: ablations.no_pseudo_resets,
                // A restarted controller continues the step numbering.
                first_step: seen.next_step,
            }
            .to_args(),
            Role::Sensors => SensorsArgs {
                target: target.clone(),
                track: Some(self.args.track.clone()),
                seed,
                lockstep,
                time_scale: 1.0,
                driver: None,
                laps: None,
                duration: Some(round_up_tenth(
                    (self.duration_s - seen.elapsed_s()).max(0.1),
                )),
                wait_for_trainer: lockstep,
            }
            .to_args(),
        }
    }
}

/// Rounds up to a tenth of a second, so that a restarted simulator drives to the end.
pub(super) fn round_up_tenth(s: f64) -> f64 {
    (s * 10.0).ceil() / 10.0
}

/// A free TCP port on loopback for this run's link between car and trainer.
pub(super) fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .context("cannot find a free port for the trainer")?
        .port())
}

/// Writes `DIR/fastrlap.toml`: the given configuration with this run's car name, its own
/// folders and keys under DIR, and a loopback port of its own, so runs never share state.
pub(super) fn write_run_config(
    base: &Config,
    args: &PracticeArgs,
    name: &str,
    out: &Path,
) -> Result<PathBuf> {
    let car = args.target.car.as_str();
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
    let proto = if args.tls { "tls" } else { "tcp" };
    let endpoint = toml::Value::Array(vec![format!("{proto}/127.0.0.1:{}", free_port()?).into()]);
    let tls = |who: &str| -> Result<toml::Value> {
        let files = super::tls_files(&out.join("keys"), who);
        Ok(toml::Value::Table(toml::Table::from_iter([
            ("root_ca".to_string(), path_arg(&files.root_ca)?.into()),
            ("cert".to_string(), path_arg(&files.cert)?.into()),
            ("key".to_string(), path_arg(&files.key)?.into()),
        ])))
    };
    let mut uplink = section(&mut table, "uplink")?;
    let mut uplink_zenoh = section(&mut uplink, "zenoh")?;
    uplink.insert("spool_dir".into(), here("spool")?);
    uplink.insert("models_dir".into(), here("models")?);
    uplink.insert("public_key".into(), here("keys/actor.pub")?);
    let connect = match &args.link_via {
        Some(via) => toml::Value::Array(vec![via.clone().into()]),
        None => endpoint.clone(),
    };
    uplink_zenoh.insert("connect".into(), connect);
    uplink_zenoh.insert("listen".into(), toml::Value::Array(vec![]));
    uplink_zenoh.insert("multicast_scouting".into(), false.into());
    uplink_zenoh.remove("tls");
    if args.tls {
        uplink_zenoh.insert("tls".into(), tls(name)?);
    }
    uplink.insert("zenoh".into(), toml::Value::Table(uplink_zenoh));
    table.insert("uplink".into(), toml::Value::Table(uplink));
    let mut trainer = section(&mut table, "trainer")?;
    let mut trainer_zenoh = section(&mut trainer, "zenoh")?;
    trainer.insert("signing_key".into(), here("keys/actor.key")?);
    trainer.insert("data_dir".into(), here("trainer")?);
    if let Some(n) = args.start_training {
        trainer.insert("start_training".into(), toml::Value::Integer(n as i64));
    }
    if let Some(n) = args.guidance.clone_demo {
        trainer.insert("clone_demo".into(), toml::Value::Integer(i64::from(n)));
    }
    if let Some(w) = args.guidance.demo_prior {
        trainer.insert("demo_prior".into(), toml::Value::Float(f64::from(w)));
    }
    if let Some(n) = args.guidance.prior_updates {
        trainer.insert("prior_updates".into(), toml::Value::Integer(n as i64));
    }
    trainer_zenoh.insert("listen".into(), endpoint);
    trainer_zenoh.insert("connect".into(), toml::Value::Array(vec![]));
    trainer_zenoh.insert("multicast_scouting".into(), false.into());
    trainer_zenoh.remove("tls");
    if args.tls {
        trainer_zenoh.insert("tls".into(), tls("trainer")?);
    }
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

/// A path as a TOML string; a config file cannot hold other paths.
fn path_arg(p: &Path) -> Result<String> {
    p.to_str()
        .map(str::to_string)
        .with_context(|| format!("path {} is not UTF-8", p.display()))
}
