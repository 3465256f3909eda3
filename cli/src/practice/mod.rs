//! `fastrlap practice`: the whole system as it runs on a car and a workstation. Every
//! service is a process of its own (sensors on the simulator, encoder, controller, uplink,
//! recorder, trainer), supervised like systemd would: restarted when one dies, stopped in
//! order at the end or on Ctrl-C. It records the slow demo lap, picks checkpoints from it,
//! hands the demo to the trainer and practises; the lap times, collisions and pictures it
//! leaves are the paper's measures.

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_controller::ControllerArgs;
use fastrlap_core::bus::{Bus, BusSubscriber, Topic, Wake, attach, wait};
use fastrlap_core::config::Config;
use fastrlap_core::launch::CarArgs;
use fastrlap_core::launch::{CommandLine, ServiceArgs};
use fastrlap_core::messages::{
    CameraFrame, DriveMode, Features, SimTruth, StepRecord, TelemetryEvent, TelemetryKind,
    TrainerProgress,
};
use fastrlap_encoder::EncoderArgs;
use fastrlap_recorder::RecorderArgs;
use fastrlap_sensors::SensorsArgs;
use fastrlap_sim::Scene;
use fastrlap_sim::geometry::Vec2;
use fastrlap_sim::world::World;
use fastrlap_trainer::guidance::DemoGuidance;
use fastrlap_trainer::serve::ServeArgs;
use fastrlap_uplink::UplinkArgs;
use serde::Serialize;

use crate::experiment::{Ablations, GuidanceArgs};
use crate::procs::{Service, wait_for_file};
use fastrlap_practice::laps::{LapCounter, TruthPoint};
use fastrlap_practice::metrics::{Lap, Metrics, Run};

mod live;
mod paths;
mod plan;
mod supervisor;
mod watch;
use live::*;
use paths::*;
use plan::*;
use supervisor::*;
use watch::*;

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
    /// [trainer] start_training, 64 as shipped; 1024 in the paper].
    #[arg(long)]
    pub start_training: Option<u64>,
    #[command(flatten)]
    pub guidance: GuidanceArgs,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub ablations: Ablations,
    #[command(flatten)]
    pub target: CarArgs,
    /// A demo lap recorded already (`fastrlap demo --teleop --out DIR` for this car, or
    /// this --name): DIR/demo.mcap and DIR/demo.json. Without it the scripted demo driver
    /// records one.
    #[arg(long)]
    pub demo: Option<PathBuf>,
    /// Serve the live view for Foxglove on ADDR:PORT while practising.
    #[arg(long, num_args = 0..=1, default_missing_value = crate::live::DEFAULT_ADDR)]
    pub live: Option<String>,
    /// This run's name on the bus (fastrlap/NAME/...) [default: the car's name]; runs side
    /// by side on one machine need different names.
    #[arg(long)]
    pub name: Option<String>,
    /// Run the link between the car and the trainer over mutual TLS on loopback, with a CA,
    /// the trainer's certificate and the car's made for this run (in OUT/keys) and the
    /// trainer's access control on, as between two machines.
    #[arg(long)]
    pub tls: bool,
    /// Connect the car's uplink to ENDPOINT (tcp/HOST:PORT, or tls/ with --tls) instead of
    /// the trainer's own port: a proxy there stands for the WiFi between them (`fastrlap
    /// soak` puts one). The trainer listens on its own port either way (DIR/fastrlap.toml).
    #[arg(long, value_name = "ENDPOINT")]
    pub link_via: Option<String>,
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
    if let Some(via) = &args.link_via {
        let proto = if args.tls { "tls/" } else { "tcp/" };
        if !via.starts_with(proto) {
            bail!("--link-via {via}: a {proto}HOST:PORT endpoint, as the trainer's");
        }
    }
    if args.out.join("practice.mcap").exists() || args.out.join("trainer").exists() {
        bail!(
            "{} holds an earlier practice run: give another --out",
            args.out.display()
        );
    }
    Ok(())
}

/// A demo lap from an earlier `fastrlap demo`: its recording (checked to be `car`'s) and
/// its summary.
/// The learning options of a practice run (`config`: the run's own, with the overrides),
/// as command-line words, for metrics.json.
fn practice_method(args: &PracticeArgs, config: &Config) -> Vec<String> {
    let mut words = vec![
        if args.realtime {
            "--realtime"
        } else {
            "--lockstep"
        }
        .to_string(),
    ];
    if !args.realtime {
        words.extend(["--utd".to_string(), args.utd.to_string()]);
    }
    let t = &config.trainer;
    let line = CommandLine::new().value("start-training", t.start_training);
    let line = GuidanceArgs::given(DemoGuidance::from_config(t)).render(line);
    words.extend(
        line.build()
            .iter()
            .map(|w| w.to_string_lossy().into_owned()),
    );
    words
}

fn recorded_demo(dir: &Path, car: &str) -> Result<(PathBuf, crate::demo::LapSummary)> {
    let mcap = dir.join("demo.mcap");
    let json = dir.join("demo.json");
    let text = std::fs::read_to_string(&json)
        .with_context(|| format!("--demo {}: cannot read {}", dir.display(), json.display()))?;
    let summary: crate::demo::LapSummary = serde_json::from_str(&text).with_context(|| {
        format!(
            "--demo {}: {} is not a demo summary",
            dir.display(),
            json.display()
        )
    })?;
    fastrlap_core::recording::Recording::read(&mcap, Some(car), false).with_context(|| {
        format!(
            "--demo {}: the demo must be recorded for car {car:?} (the practice run's --name)",
            dir.display()
        )
    })?;
    let mcap = mcap
        .canonicalize()
        .with_context(|| format!("{}", mcap.display()))?;
    Ok((mcap, summary))
}

/// A CA and the certificates of the trainer and of car `name` in `dir`, as
/// `fastrlap-trainer keygen` and `enroll` make them; the file names are [`tls_files`]'.
fn tls_keys(dir: &Path, name: &str) -> Result<()> {
    use fastrlap_link::pki::{self, Authority, Role};
    pki::check_car_name(name).context("--tls")?;
    let ca = Authority::in_dir(dir);
    ca.create()?;
    let hosts = pki::default_trainer_hosts();
    let trainer = tls_files(dir, "trainer");
    ca.issue(
        pki::TRAINER_NAME,
        Role::Trainer { hosts: &hosts },
        &trainer.cert,
        &trainer.key,
        false,
    )?;
    let car = tls_files(dir, name);
    ca.issue(name, Role::Car, &car.cert, &car.key, false)?;
    Ok(())
}

/// Where the run keeps the certificate and key of `who` (a car, or `trainer`), with the CA
/// beside them, as keygen and enroll name them.
fn tls_files(dir: &Path, who: &str) -> fastrlap_core::config::TlsConfig {
    fastrlap_core::config::TlsConfig {
        root_ca: dir.join("ca.crt"),
        cert: dir.join(format!("{who}.crt")),
        key: dir.join(format!("{who}.key")),
    }
}

/// Waits until the trainer has written the actor it starts from, which the controller
/// loads.
fn wait_for_first_actor(supervisor: &mut Supervisor, seen: &Seen) -> Result<()> {
    let start = Instant::now();
    while !supervisor.plan.actor.is_file() {
        if supervisor.check(seen)? {
            bail!("the run ended before it started");
        }
        if start.elapsed() > Duration::from_secs(300) {
            bail!(
                "the trainer wrote no first actor ({}) within 300 s: see {}",
                supervisor.plan.actor.display(),
                supervisor.logs.join("fastrlap-trainer.log").display()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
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
    let base = args.target.load()?;
    let car = base.car(&args.target.car)?.clone();
    let track = crate::load_track(&args.track)?;
    let name = args.name.clone().unwrap_or_else(|| args.target.car.clone());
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
    if args.tls {
        tls_keys(&out.join("keys"), &name)?;
    }

    // The references: the privileged expert (in-process) and the slow demo lap (through
    // the services, recorded as the car would record it).
    let params = fastrlap_practice::simulated::car_sim_params(&base, &car)?;
    let scene = Arc::new(Scene::new(track, &params.camera));
    let expert_s = crate::experiment::expert_lap(&scene, &params, f64::from(car.max_speed))?;
    println!("expert lap (privileged, for reference): {expert_s:.2} s");
    let (demo, summary) = match &args.demo {
        Some(dir) => recorded_demo(dir, &name)?,
        None => {
            let lap_args = crate::demo::LapArgs {
                track: Some(args.track.clone()),
                out: out.clone(),
                target: CarArgs::new(Some(config_path.clone()), &name),
                seed: args.seed,
                time_scale: None,
                timeout_s: 900,
            };
            crate::demo::record(&lap_args, fastrlap_sim::DriverKind::Demo, "demo")?
        }
    };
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
    // The car's first actor is the one the trainer starts from (cloned from the demo lap
    // where the config's [trainer] clone_demo says): the trainer writes it here.
    let actor = out.join("actor-initial.onnx");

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
        recent: BTreeMap::new(),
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
    let live = match &args.live {
        Some(addr) => Some(crate::live::launch(
            &name,
            addr,
            Some(supervisor.plan.checkpoints.clone()),
        )?),
        None => None,
    };
    let result = practise(&bus, &watch, &mut seen, &mut supervisor, args.minutes);
    if let Some(mut live) = live {
        let _ = live.stop(Duration::from_secs(10));
    }
    supervisor.stop_all(&seen);
    let completed = result?;

    let metrics = Metrics::new(
        Run {
            track: scene.world.track.name.clone(),
            seed: args.seed,
            minutes: if completed {
                args.minutes
            } else {
                seen.elapsed_s() / 60.0
            },
            demo_lap_s: summary.lap_time_s,
            expert_lap_s: expert_s,
            updates: seen.progress.map_or(0, |p| p.updates),
            wall_s: started.elapsed().as_secs_f64(),
            ablations: args.ablations.names(),
            encoder: config.resolve(&config.encoder.model).display().to_string(),
            method: practice_method(&args, &config),
        },
        &seen.laps,
    );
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
    for role in [Role::Recorder, Role::Trainer] {
        supervisor.start(role, seen)?;
    }
    wait_for_first_actor(supervisor, seen)?;
    for role in [Role::Uplink, Role::Encoder, Role::Controller] {
        supervisor.start(role, seen)?;
    }
    wait_for_consumers(bus, supervisor, seen)?;
    supervisor.start(Role::Sensors, seen)?;
    let waitset = bus.waitset()?;
    let _g = attach(
        &waitset,
        [
            watch.truth.listener(),
            watch.telemetry.listener(),
            watch.steps.listener(),
            watch.progress.listener(),
        ],
    )?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use fastrlap_core::messages::Stamp;

    fn truth(instance: u64, t_s: f64, laps: u32, last_lap_s: f64, collisions: u32) -> SimTruth {
        SimTruth {
            stamp: Stamp {
                instance,
                ..Stamp::default()
            },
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
        seen.truth(truth(1, 10.0, 0, 0.0, 1));
        seen.truth(truth(1, 30.0, 1, 30.0, 3));
        seen.truth(truth(1, 40.0, 1, 30.0, 4));
        // Restart: a new instance, whose time, laps and collisions start again.
        seen.truth(truth(2, 0.1, 0, 0.0, 0));
        seen.truth(truth(2, 25.0, 1, 25.0, 2));
        let near = |a: f64, b: f64| (a - b).abs() < 1e-9;
        let laps = seen.laps.laps();
        assert_eq!(laps.len(), 2);
        assert!(near(laps[0].t_s, 30.0) && laps[0].collisions == 3);
        assert!(near(laps[1].t_s, 65.0) && near(laps[1].lap_s, 25.0));
        assert_eq!(laps[1].collisions, 2);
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
            guidance: GuidanceArgs {
                clone_demo: Some(300),
                demo_prior: Some(0.5),
                prior_updates: None,
            },
            seed: 0,
            ablations: Ablations::default(),
            target: CarArgs::default(),
            demo: None,
            live: None,
            name: Some("run-a".into()),
            tls: false,
            link_via: None,
        };
        let path = write_run_config(&base, &args, "run-a", dir.path()).unwrap();
        let c = Config::load(Some(&path)).unwrap();
        assert!(c.car("run-a").is_ok() && c.car("sim").is_err());
        assert_eq!(c.resolve(&c.uplink.spool_dir), dir.path().join("spool"));
        assert_eq!(c.resolve(&c.trainer.data_dir), dir.path().join("trainer"));
        assert_eq!(c.trainer.start_training, 100);
        assert_eq!((c.trainer.clone_demo, c.trainer.demo_prior), (300, 0.5));
        assert_eq!(c.trainer.prior_updates, base.trainer.prior_updates);
        assert_eq!(c.uplink.zenoh.connect, c.trainer.zenoh.listen);
        assert_ne!(c.trainer.zenoh.listen, base.trainer.zenoh.listen);
        assert!(c.resolve(&c.encoder.model).is_file());
        assert!(c.trainer.zenoh.listen[0].starts_with("tcp/127.0.0.1:"));
        assert_eq!(c.trainer.zenoh.tls, None);

        // Through a proxy: the car connects there, the trainer listens on its own port.
        let via = PracticeArgs {
            link_via: Some("tcp/127.0.0.1:9".into()),
            ..args.clone()
        };
        let path = write_run_config(&base, &via, "run-a", dir.path()).unwrap();
        let c = Config::load(Some(&path)).unwrap();
        assert_eq!(c.uplink.zenoh.connect, ["tcp/127.0.0.1:9"]);
        assert!(c.trainer.zenoh.listen[0].starts_with("tcp/127.0.0.1:"));
        assert_ne!(c.trainer.zenoh.listen[0], "tcp/127.0.0.1:9");

        // With --tls, both ends on a tls/ port with their own certificates of the run's CA.
        let tls = PracticeArgs { tls: true, ..args };
        let path = write_run_config(&base, &tls, "run-a", dir.path()).unwrap();
        let c = Config::load(Some(&path)).unwrap();
        assert!(c.trainer.zenoh.listen[0].starts_with("tls/127.0.0.1:"));
        assert_eq!(c.uplink.zenoh.connect, c.trainer.zenoh.listen);
        let keys = dir.path().join("keys");
        let (car, trainer) = (c.uplink.zenoh.tls.unwrap(), c.trainer.zenoh.tls.unwrap());
        assert_eq!(car.root_ca, keys.join("ca.crt"));
        assert_eq!(trainer.root_ca, car.root_ca);
        assert_eq!(car.cert, keys.join("run-a.crt"));
        assert_eq!(trainer.key, keys.join("trainer.key"));
    }
}
