//! The onboard stack as processes (sensors on the simulator, encoder, controller) and a
//! monitor on the bus that measures what they do.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use fastrlap_core::bus::{Bus, BusSubscriber, GapCounter, Topic, Wake, attach, wait};
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::launch::CarArgs;
use fastrlap_core::messages::{
    CameraFrame, Command, DriveMode, Features, SimTruth, TelemetryEvent, TelemetryKind,
};
use serde::Serialize;

use fastrlap_controller::ControllerArgs;
use fastrlap_encoder::EncoderArgs;
use fastrlap_sensors::SensorsArgs;

use crate::procs::Service;

/// How the stack is started.
#[derive(Debug, Clone)]
pub struct StackOptions {
    pub target: CarArgs,
    pub track: PathBuf,
    pub actor: PathBuf,
    pub checkpoints: PathBuf,
    pub seed: u64,
    pub lockstep: bool,
    pub eval: bool,
    /// Simulated seconds to drive.
    pub duration_s: f64,
}

/// Starts the encoder and the controller and waits until they listen.
pub fn start_consumers(o: &StackOptions, bus: &Bus) -> Result<(Service, Service)> {
    let mut encoder = Service::launch(&EncoderArgs {
        target: o.target.clone(),
        model: None,
        lockstep: o.lockstep,
        state_based: false,
    })?;
    let mut controller = Service::launch(&ControllerArgs {
        target: o.target.clone(),
        actor: o.actor.clone(),
        checkpoints: o.checkpoints.clone(),
        eval: o.eval,
        seed: o.seed,
        lockstep: o.lockstep,
        no_pseudo_resets: false,
        first_step: 0,
    })?;
    let start = Instant::now();
    while bus.subscriber_count::<CameraFrame>()? == 0 || bus.subscriber_count::<Features>()? == 0 {
        for s in [&mut encoder, &mut controller] {
            if let Some(status) = s.try_wait()? {
                bail!("{} exited ({status}) while starting", s.name);
            }
        }
        if start.elapsed() > Duration::from_secs(60) {
            bail!("the encoder and controller were not listening within 60 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok((encoder, controller))
}

/// Starts the sensors service driving for the configured duration.
pub fn start_sensors(o: &StackOptions) -> Result<Service> {
    Service::launch(&SensorsArgs {
        target: o.target.clone(),
        track: Some(o.track.clone()),
        seed: o.seed,
        lockstep: o.lockstep,
        time_scale: 1.0,
        driver: None,
        laps: None,
        duration: Some(o.duration_s),
        wait_for_trainer: false,
    })
}

/// What the monitor saw.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RunReport {
    /// Ground-truth lap times, s.
    pub lap_times_s: Vec<f64>,
    pub collisions: u32,
    pub distance_m: f64,
    pub sim_time_s: f64,
    /// Laps and collisions as the controller's state machine counted them.
    pub checkpoint_laps: u32,
    pub detected_collisions: u32,
    pub frames: u64,
    pub frames_dropped: u64,
    pub commands: u64,
    /// Commands in STOP mode (the controller's watchdog); not in the latency figures.
    pub stop_commands: u64,
    pub frame_to_command_p50_us: f64,
    pub frame_to_command_p99_us: f64,
    pub frame_to_command_max_us: f64,
    pub period_jitter_p99_us: f64,
}

/// The topics a run is judged by.
struct Subscribers {
    truth: BusSubscriber<SimTruth>,
    telemetry: BusSubscriber<TelemetryEvent>,
    commands: BusSubscriber<Command>,
}

/// What has been seen so far.
#[derive(Default)]
struct Seen {
    gaps: GapCounter,
    last_truth: Option<SimTruth>,
    truth_times: Vec<u64>,
    latencies: Vec<u64>,
    report: RunReport,
}

/// Subscribes the topics a run is judged by; drains them as the run goes.
pub struct Monitor {
    subs: Subscribers,
    seen: Seen,
}

/// The `p` quantile of `sorted` nanoseconds, in microseconds (0 where there are none).
fn percentile_us(sorted: &[u64], p: f64) -> f64 {
    crate::bench::quantile(sorted, p).map_or(0.0, |ns| ns as f64 / 1000.0)
}

impl Monitor {
    pub fn new(bus: &Bus) -> Result<Monitor> {
        Ok(Monitor {
            subs: Subscribers {
                truth: bus.subscriber_with_buffer(SimTruth::MAX_BUFFER)?,
                telemetry: bus.subscriber_with_buffer(TelemetryEvent::MAX_BUFFER)?,
                commands: bus.subscriber_with_buffer(Command::MAX_BUFFER)?,
            },
            seen: Seen::default(),
        })
    }

    /// Waits until `sensors` exits (draining as it goes), or `timeout`.
    pub fn follow(&mut self, bus: &Bus, sensors: &mut Service, timeout: Duration) -> Result<()> {
        let waitset = bus.waitset()?;
        let subs = &self.subs;
        let _g = attach(
            &waitset,
            [
                subs.truth.listener(),
                subs.telemetry.listener(),
                subs.commands.listener(),
            ],
        )?;
        let start = Instant::now();
        loop {
            if wait(&waitset, Duration::from_millis(200))? == Wake::Terminate {
                bail!("interrupted");
            }
            self.seen.drain(subs)?;
            if let Some(status) = sensors.try_wait()? {
                if !status.success() {
                    bail!("fastrlap-sensors failed ({status})");
                }
                self.seen.drain(subs)?;
                return Ok(());
            }
            if start.elapsed() > timeout {
                bail!("the run did not finish within {timeout:?}");
            }
        }
    }

    /// The figures, with the frame period the sensors ran at.
    pub fn finish(self, period_s: f64, lockstep: bool) -> RunReport {
        self.seen.finish(period_s, lockstep)
    }
}

impl Seen {
    fn drain(&mut self, subs: &Subscribers) -> Result<()> {
        for l in [
            subs.truth.listener(),
            subs.telemetry.listener(),
            subs.commands.listener(),
        ] {
            l.try_wait(|_| {})
                .map_err(|e| anyhow::anyhow!("reading events: {e:?}"))?;
        }
        // In turns, so that no topic starves the others (see `BusSubscriber::take`).
        const BATCH: usize = 32;
        loop {
            let n = subs.truth.take(BATCH, |s| {
                let t = *s.payload();
                self.gaps.observe(s);
                if let Some(prev) = self.last_truth
                    && t.laps > prev.laps
                {
                    self.report.lap_times_s.push(t.last_lap_s);
                }
                self.truth_times.push(t.stamp.capture_ns);
                self.last_truth = Some(t);
            })? + subs.telemetry.take(BATCH, |s| {
                let e = s.payload();
                let from_controller = e.text() != "ground truth";
                match e.telemetry_kind() {
                    Some(TelemetryKind::LapCompleted) if from_controller => {
                        self.report.checkpoint_laps += 1
                    }
                    Some(TelemetryKind::Collision) if from_controller => {
                        self.report.detected_collisions += 1
                    }
                    _ => {}
                }
            })? + subs.commands.take(BATCH, |s| {
                let c = s.payload();
                self.report.commands += 1;
                if c.drive_mode() == Some(DriveMode::Stop) {
                    // The watchdog's stops answer the last frame it saw, not a new one.
                    self.report.stop_commands += 1;
                } else {
                    self.latencies
                        .push(c.stamp.capture_ns.saturating_sub(c.answers.capture_ns));
                }
            })?;
            if n == 0 {
                break;
            }
        }
        Ok(())
    }

    fn finish(mut self, period_s: f64, lockstep: bool) -> RunReport {
        let r = &mut self.report;
        if let Some(t) = self.last_truth {
            r.collisions = t.collisions;
            r.distance_m = t.distance_m;
            r.sim_time_s = t.sim_time_ns as f64 * 1e-9;
        }
        r.frames = self.gaps.received;
        r.frames_dropped = self.gaps.dropped;
        let mut lat = std::mem::take(&mut self.latencies);
        lat.sort_unstable();
        r.frame_to_command_p50_us = percentile_us(&lat, 0.5);
        r.frame_to_command_p99_us = percentile_us(&lat, 0.99);
        r.frame_to_command_max_us = percentile_us(&lat, 1.0);
        if !lockstep {
            let period = (period_s * 1e9) as i64;
            let mut jitter: Vec<u64> = self
                .truth_times
                .windows(2)
                .map(|w| ((w[1] as i64 - w[0] as i64) - period).unsigned_abs())
                .collect();
            jitter.sort_unstable();
            r.period_jitter_p99_us = percentile_us(&jitter, 0.99);
        }
        self.report
    }
}

/// Runs the whole stack for `o.duration_s` simulated seconds and reports.
pub fn run(o: &StackOptions, period_s: f64) -> Result<RunReport> {
    let bus = Bus::open(&o.target.car, "fastrlap-cli")?;
    let mut monitor = Monitor::new(&bus)?;
    let (mut encoder, mut controller) = start_consumers(o, &bus)?;
    let mut sensors = start_sensors(o)?;
    let started = monotonic_ns();
    let budget = if o.lockstep {
        Duration::from_secs_f64(600.0 + o.duration_s * 2.0)
    } else {
        Duration::from_secs_f64(60.0 + o.duration_s * 1.5)
    };
    monitor.follow(&bus, &mut sensors, budget)?;
    for s in [&mut controller, &mut encoder] {
        let status = s.stop(Duration::from_secs(10))?;
        if !status.success() {
            bail!("{} failed ({status})", s.name);
        }
    }
    tracing::info!(
        wall_s = (monotonic_ns() - started) as f64 * 1e-9,
        "run finished"
    );
    Ok(monitor.finish(period_s, o.lockstep))
}
