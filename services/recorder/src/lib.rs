//! fastrlap-recorder: subscribes every topic of a car and writes an MCAP file with Foxglove
//! schemas (camera as RawImage, poses as PoseInFrame, the rest as JSON with a JSON Schema),
//! so that any run opens in Foxglove and can be read back by the metrics and the trainer.
//! Each record's log time is its capture timestamp.

use std::ffi::OsString;

use clap::Parser;
use fastrlap_core::launch::{CarArgs, CommandLine, ServiceArgs};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Result;
use fastrlap_core::bus::{Bus, BusSubscriber, GapCounter, Topic, Wake, attach, wait};
use fastrlap_core::health::{BEAT_EVERY, Health, OnboardService};
use fastrlap_core::messages::{CameraFrame, Command, SimTruth, TelemetryEvent, VehicleState};
use fastrlap_core::recording::{CommandRecord, McapLog, StateRecord, TelemetryRecord, TruthRecord};

/// The command line of `fastrlap-recorder`.
#[derive(Parser, Debug, Clone, PartialEq)]
#[command(
    name = "fastrlap-recorder",
    version,
    about = "Records every topic of a car's bus to an MCAP file (opens in Foxglove)",
    long_about = "Records camera frames, pose and state, commands, telemetry and simulator \
        ground truth of one car to an MCAP file with Foxglove schemas, each message at its \
        capture time. Runs until SIGINT/SIGTERM, then writes what is still queued and closes \
        the file."
)]
pub struct RecorderArgs {
    #[command(flatten)]
    pub target: CarArgs,
    /// MCAP file to write (replaced if it exists), or an existing folder: then each start
    /// writes a new file CAR-UNIXTIME.mcap in it, so that a restarted recorder (a systemd
    /// unit's) never overwrites a recording.
    #[arg(long)]
    pub out: PathBuf,
    /// Create this file once subscribed to every topic (lets a supervisor start the
    /// publishers only after the recorder is listening).
    #[arg(long)]
    pub ready_file: Option<PathBuf>,
}

impl ServiceArgs for RecorderArgs {
    const BINARY: &'static str = "fastrlap-recorder";

    fn to_args(&self) -> Vec<OsString> {
        CommandLine::new()
            .car(&self.target)
            .path("out", &self.out)
            .path_opt("ready-file", self.ready_file.as_deref())
            .build()
    }
}

/// What a recording holds, per topic.
#[derive(Debug, Clone, Default)]
pub struct Stats {
    pub camera: GapCounter,
    pub state: GapCounter,
    pub command: GapCounter,
    pub telemetry: GapCounter,
    pub truth: GapCounter,
}

impl Stats {
    fn dropped(&self) -> u64 {
        [
            &self.camera,
            &self.state,
            &self.command,
            &self.telemetry,
            &self.truth,
        ]
        .iter()
        .map(|g| g.dropped)
        .sum()
    }
}

struct Subscribers {
    camera: BusSubscriber<CameraFrame>,
    state: BusSubscriber<VehicleState>,
    command: BusSubscriber<Command>,
    telemetry: BusSubscriber<TelemetryEvent>,
    truth: BusSubscriber<SimTruth>,
}

fn deepest<T: Topic>(bus: &Bus) -> Result<BusSubscriber<T>> {
    Ok(bus.subscriber_with_buffer::<T>(T::MAX_BUFFER)?)
}

/// Samples taken from one topic before the next topic gets its turn.
const BATCH: usize = 16;

impl Subscribers {
    /// Writes everything pending, topic by topic in turns of at most `BATCH` samples, so that
    /// a busy topic (the camera in lockstep) never starves the others (see
    /// `BusSubscriber::take`). Returns how many messages it wrote.
    fn drain(&self, log: &McapLog, stats: &mut Stats) -> Result<u64> {
        for s in [
            self.camera.listener(),
            self.state.listener(),
            self.command.listener(),
            self.telemetry.listener(),
            self.truth.listener(),
        ] {
            s.try_wait(|_| {})
                .map_err(|e| anyhow::anyhow!("reading events: {e:?}"))?;
        }
        let mut total = 0;
        loop {
            let n = self.camera.take(BATCH, |s| {
                let f = s.payload();
                stats.camera.observe(s);
                log.camera(f.stamp.capture_ns, f.width, f.height, &f.rgb);
            })? + self.state.take(BATCH, |s| {
                let v = s.payload();
                stats.state.observe(s);
                log.state(StateRecord::from(v));
            })? + self.command.take(BATCH, |s| {
                let c = s.payload();
                stats.command.observe(s);
                log.command(CommandRecord::from(c));
            })? + self.telemetry.take(BATCH, |s| {
                let e = s.payload();
                stats.telemetry.observe(s);
                log.telemetry(TelemetryRecord::from(e));
            })? + self.truth.take(BATCH, |s| {
                let g = s.payload();
                stats.truth.observe(s);
                log.truth(TruthRecord::from(g));
            })?;
            if n == 0 {
                return Ok(total);
            }
            total += n as u64;
        }
    }
}

/// The file `--out` names: itself, or a new one in the folder it names.
pub fn output_file(out: &Path, car: &str) -> PathBuf {
    if !out.is_dir() {
        return out.to_path_buf();
    }
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    (0u32..)
        .map(|n| match n {
            0 => out.join(format!("{car}-{secs}.mcap")),
            n => out.join(format!("{car}-{secs}-{n}.mcap")),
        })
        .find(|p| !p.exists())
        .expect("an unused name")
}

/// Records `bus` into `out` (see [`output_file`]) until SIGINT/SIGTERM; then writes what is
/// still queued, closes the file and returns what it recorded. `ready` is called once every
/// subscriber is up.
pub fn record(bus: &Bus, out: &Path, ready: impl FnOnce() -> Result<()>) -> Result<Stats> {
    let car = bus.car().to_string();
    let out = &output_file(out, &car);
    let mut health = Health::start(bus, OnboardService::Recorder)?;
    let log = McapLog::create(out, &car)?;
    let subs = Subscribers {
        camera: deepest(bus)?,
        state: deepest(bus)?,
        command: deepest(bus)?,
        telemetry: deepest(bus)?,
        truth: deepest(bus)?,
    };
    let waitset = bus.waitset()?;
    let _guards = attach(
        &waitset,
        [
            subs.camera.listener(),
            subs.state.listener(),
            subs.command.listener(),
            subs.telemetry.listener(),
            subs.truth.listener(),
        ],
    )?;
    tracing::info!(car = %car, out = %out.display(), "recording");
    ready()?;
    health.ready(&format!("recording to {}", out.display()));

    let mut stats = Stats::default();
    let mut last_report = (Instant::now(), 0u64);
    let mut written = 0u64;
    loop {
        health.tick();
        let wake = wait(&waitset, BEAT_EVERY)?;
        let n = subs.drain(&log, &mut stats)?;
        written += n;
        // Idle is normal for a recorder: nothing on the bus, nothing to write.
        health.progress(n);
        if last_report.0.elapsed() >= Duration::from_secs(5) {
            let per_s = (written - last_report.1) as f64 / last_report.0.elapsed().as_secs_f64();
            health.set_status(format!(
                "recording {per_s:.0} messages/s to {}, {} dropped",
                out.display(),
                stats.dropped()
            ));
            tracing::info!(
                messages_per_s = per_s,
                frames = stats.camera.received,
                dropped = stats.dropped(),
                "recording"
            );
            last_report = (Instant::now(), written);
        }
        if wake == Wake::Terminate || bus.termination_requested() {
            health.stopping("termination requested: closing the recording");
            break;
        }
    }
    // Whatever the publishers sent before we were asked to stop is still queued.
    subs.drain(&log, &mut stats)?;
    log.close()?;
    tracing::info!(
        frames = stats.camera.received,
        states = stats.state.received,
        commands = stats.command.received,
        telemetry = stats.telemetry.received,
        dropped = stats.dropped(),
        out = %out.display(),
        "recording closed"
    );
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The command line a launcher renders parses back into the same arguments.
    #[test]
    fn the_rendered_command_line_parses_back() {
        let all = RecorderArgs {
            target: CarArgs::new(Some(PathBuf::from("a.toml")), "car-1"),
            out: PathBuf::from("run/practice.mcap"),
            ready_file: Some(PathBuf::from("run/.ready")),
        };
        let few = RecorderArgs {
            target: CarArgs::new(None, &all.target.car),
            ready_file: None,
            ..all.clone()
        };
        for args in [all, few] {
            let line = std::iter::once(OsString::from(RecorderArgs::BINARY)).chain(args.to_args());
            assert_eq!(RecorderArgs::try_parse_from(line).unwrap(), args);
        }
    }
}
