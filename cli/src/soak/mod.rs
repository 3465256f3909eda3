//! `fastrlap soak`: `fastrlap practice` in real time for a long while, with faults injected
//! on a seeded schedule, several at a time: services and the trainer killed and paused, the
//! link cut, delayed and throttled through a proxy, the spool's disk filled. At the end it
//! proves from what the run left that no step was lost or stored twice, that the failsafe
//! braked in time after every fault that silenced the car's commands, that every recording
//! opens, that the metrics agree with the recordings, and how each service's memory and
//! descriptors grew.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::config::Config;
use fastrlap_core::launch::{CarArgs, CommandLine};
use fastrlap_core::process::Guarded;
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Serialize;

mod checks;
mod faults;
mod proxy;

use faults::{Fault, SpoolDisk, Undo};

#[derive(Args)]
pub struct SoakArgs {
    /// Minutes of practice on the clock (real time, after the demo lap).
    #[arg(long, default_value_t = 120.0)]
    pub minutes: f64,
    /// Seed of the fault schedule and of the practice run.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Folder for the soak: the practice run (DIR/run), its log (DIR/practice.log), the
    /// faults as they happened (DIR/faults.jsonl), every memory sample (DIR/memory.jsonl)
    /// and the summary (DIR/soak.json). Must not exist yet.
    #[arg(long, default_value = "soak")]
    pub out: PathBuf,
    /// Track file.
    #[arg(long, default_value = "tracks/indoor-c.toml")]
    pub track: PathBuf,
    /// Faults started per minute, on average (they overlap where their times do).
    #[arg(long, default_value_t = 1.0)]
    pub faults_per_minute: f64,
    /// Minutes after which memory growth is measured, from the start and from each
    /// restart of a process [default: 10, or a quarter of a shorter soak].
    #[arg(long)]
    pub warm_up: Option<f64>,
    /// Services never killed or paused (comma-separated, as `services.json` names them:
    /// fastrlap-sensors, fastrlap-encoder, fastrlap-controller, fastrlap-uplink,
    /// fastrlap-recorder, fastrlap-trainer), so that one of them lives the whole soak and
    /// its memory is measured over one long life; the link and spool faults go on.
    #[arg(long, value_delimiter = ',')]
    pub spare: Vec<String>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub target: CarArgs,
}

/// Faults start this long after the car first drives, and none runs into the last
/// [`QUIET_END_S`] of the drive, so that the run ends with every service up.
const FIRST_FAULT_AFTER_S: f64 = 20.0;
const QUIET_END_S: f64 = 45.0;
/// Practice that drove for less than its minutes by more than this ended early.
const SHORT_BY_S: f64 = 5.0;
/// How often memory and descriptors are sampled.
const SAMPLE_EVERY: Duration = Duration::from_secs(5);
/// Size of the spool's own disk: room for what a link cut leaves unacknowledged.
const SPOOL_DISK_MIB: u64 = 64;
/// Long enough for practice to stop its services one after the other, each within its own
/// grace (the trainer's 60 s, 20 s each for the others), before it is killed.
const PRACTICE_STOP_GRACE: Duration = Duration::from_secs(180);
/// The trainer's replay buffer keeps every step: its memory grows by design.
const GROWS_BY_DESIGN: &str = "fastrlap-trainer";

/// A fault as it was injected.
#[derive(Debug, Clone, Serialize)]
pub struct Injected {
    /// Since the soak started, s.
    pub at_s: f64,
    /// CLOCK_MONOTONIC, as the recordings' capture times.
    pub at_ns: u64,
    #[serde(flatten)]
    pub fault: Fault,
    /// Done; false where it could not be (the service was between restarts).
    pub done: bool,
}

#[derive(Serialize)]
struct Summary {
    seed: u64,
    minutes: f64,
    wall_s: f64,
    /// Minutes from the car's first step to the end of practice, on the wall clock.
    drove_min: f64,
    practice_exit: String,
    faults_total: usize,
    faults_done: usize,
    faults_by_kind: BTreeMap<String, usize>,
    /// Services the schedule never killed or paused (`--spare`).
    spared: Vec<String>,
    spool_disk: String,
    steps: Option<checks::Steps>,
    braking_deadline_ms: f64,
    braking: BTreeMap<String, usize>,
    braking_max_ms: Option<f64>,
    braking_median_ms: Option<f64>,
    memory: BTreeMap<String, checks::Growth>,
    warm_up_min: f64,
    recordings: Vec<checks::RecordingCheck>,
    metrics: Option<checks::MetricsCheck>,
    /// What failed; empty when everything held.
    problems: Vec<String>,
    /// Onboard services' memory trended under 1 MiB/h (`rss_trend_mib_per_h`) and their
    /// descriptors stayed flat (null: no process lived long enough past warm-up to tell).
    memory_flat: Option<bool>,
}

fn check(args: &SoakArgs) -> Result<()> {
    if !(args.minutes.is_finite() && args.minutes >= 1.0) {
        bail!("--minutes must be at least 1, got {}", args.minutes);
    }
    if !(args.faults_per_minute.is_finite() && args.faults_per_minute > 0.0) {
        bail!(
            "--faults-per-minute must be positive, got {}",
            args.faults_per_minute
        );
    }
    if args.warm_up.is_some_and(|w| !(w.is_finite() && w >= 0.0)) {
        bail!("--warm-up must be a number of minutes");
    }
    if let Some(unknown) = args
        .spare
        .iter()
        .find(|s| !faults::SERVICES.contains(&s.as_str()))
    {
        bail!(
            "--spare: no service {unknown:?} to spare; the soak stops {}",
            faults::SERVICES.join(", ")
        );
    }
    if faults::SERVICES
        .iter()
        .all(|s| args.spare.iter().any(|x| x == s))
    {
        bail!("--spare names every service: the soak would have none left to kill or pause");
    }
    if args.out.exists() {
        bail!("{} exists: give the soak a new --out", args.out.display());
    }
    if !args.track.is_file() {
        bail!("--track {}: no such file", args.track.display());
    }
    Ok(())
}

/// The practice run's command line.
fn practice_line(args: &SoakArgs, run: &Path, proxy_port: u16) -> Vec<std::ffi::OsString> {
    CommandLine::new()
        .word("practice")
        .flag("realtime", true)
        .path("track", &args.track)
        .value("minutes", args.minutes)
        .value("seed", args.seed)
        .path("out", run)
        .value("link-via", format!("tcp/127.0.0.1:{proxy_port}"))
        .car(&args.target)
        .build()
}

/// The trainer's port, from the run's configuration once practice has written it.
fn trainer_addr(run: &Path, practice: &mut Guarded) -> Result<SocketAddr> {
    let path = run.join("fastrlap.toml");
    let start = Instant::now();
    while !path.is_file() {
        if let Some(s) = practice.try_wait()? {
            bail!("practice exited ({s}) before it wrote {}", path.display());
        }
        if start.elapsed() > Duration::from_secs(120) {
            bail!("practice wrote no {} within 120 s", path.display());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    // Written whole before practice goes on; read it once it parses.
    std::thread::sleep(Duration::from_millis(200));
    let config = Config::load(Some(&path))?;
    let listen = config
        .trainer
        .zenoh
        .listen
        .first()
        .context("the run's trainer listens nowhere")?;
    listen
        .strip_prefix("tcp/")
        .and_then(|a| a.parse().ok())
        .with_context(|| format!("the run's trainer listens on {listen}, not tcp/ADDR:PORT"))
}

/// What `services.json` says now: each service's pid, and the steps published.
fn services(run: &Path) -> Option<(BTreeMap<String, u32>, u64)> {
    let text = std::fs::read_to_string(run.join("services.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let pids = v["services"]
        .as_object()?
        .iter()
        .filter_map(|(k, s)| Some((k.clone(), u32::try_from(s["pid"].as_u64()?).ok()?)))
        .collect();
    Some((pids, v["steps_published"].as_u64().unwrap_or(0)))
}

pub fn run(args: SoakArgs) -> Result<()> {
    check(&args)?;
    // Ctrl-C or SIGTERM ends the soak early but cleanly: its faults undone (no service
    // left paused), practice stopped, the spool's tmpfs unmounted and the summary written.
    let signals = crate::procs::termination_signals()?;
    let started = Instant::now();
    let base = args.target.load()?;
    let rate_hz = base.sensors.rate_hz;
    // The failsafe's timeout (commands stopped) or the controller's watchdog (features
    // stopped), then a period for the brakes to be applied and one for them to be seen.
    let silence_ms = base
        .sensors
        .command_timeout_ms
        .max(base.controller.watchdog_ms);
    let deadline_ms = silence_ms as f64 + 2000.0 / rate_hz;
    let warm_up_s = args.warm_up.unwrap_or((args.minutes / 4.0).min(10.0)) * 60.0;
    let run = args.out.join("run");
    std::fs::create_dir_all(&run).with_context(|| format!("cannot create {}", run.display()))?;
    let (spool, spool_disk) = match SpoolDisk::mount(&run.join("spool"), SPOOL_DISK_MIB) {
        Ok(disk) => (Some(disk), format!("tmpfs of {SPOOL_DISK_MIB} MiB")),
        Err(why) => {
            tracing::warn!("the spool's disk will not be filled: {why}");
            (None, format!("not filled: {why}"))
        }
    };
    let proxy = proxy::Proxy::start()?;
    let log_path = args.out.join("practice.log");
    let log = std::fs::File::create(&log_path)
        .with_context(|| format!("cannot create {}", log_path.display()))?;
    let exe = std::env::current_exe().context("cannot find this program's path")?;
    let mut command = Command::new(exe);
    command
        .args(practice_line(&args, &run, proxy.port()))
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    let mut practice = Guarded::spawn("fastrlap practice", &mut command)
        .context("cannot start fastrlap practice")?;
    let practice_pid = practice.pid().unwrap_or(0);
    proxy.forward_to(trainer_addr(&run, &mut practice)?);
    eprintln!(
        "soak: practising {} minutes on the clock with faults ({} a minute, seed {}{}); log {}",
        args.minutes,
        args.faults_per_minute,
        args.seed,
        if args.spare.is_empty() {
            String::new()
        } else {
            format!(", sparing {}", args.spare.join(", "))
        },
        log_path.display()
    );

    let stoppable: Vec<&str> = faults::SERVICES
        .into_iter()
        .filter(|s| !args.spare.iter().any(|x| x == s))
        .collect();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(args.seed);
    // Exponential gaps: faults at random, `faults_per_minute` on average.
    let mean_gap_s = 60.0 / args.faults_per_minute;
    let gap = move |rng: &mut Xoshiro256PlusPlus| -mean_gap_s * (1.0 - rng.random::<f64>()).ln();
    let mut injected: Vec<Injected> = Vec::new();
    let mut active: Vec<(Instant, Undo)> = Vec::new();
    let mut samples: BTreeMap<String, Vec<checks::Sample>> = BTreeMap::new();
    let mut sampled = Instant::now() - SAMPLE_EVERY;
    let mut driving_since: Option<Instant> = None;
    let mut next_fault: Option<Instant> = None;
    let mut journal = std::fs::File::create(args.out.join("faults.jsonl"))?;
    let mut memory_log = std::fs::File::create(args.out.join("memory.jsonl"))?;
    let mut interrupted = None;
    let status = loop {
        if let Some(status) = practice.try_wait()? {
            break status;
        }
        if let Some(info) = signals.read_signal()? {
            let signal = nix::sys::signal::Signal::try_from(info.ssi_signo as i32)
                .map_or_else(|_| info.ssi_signo.to_string(), |s| s.to_string());
            eprintln!("soak: {signal}: undoing the faults, stopping practice");
            interrupted = Some((signal, started.elapsed().as_secs_f64() / 60.0));
            faults::undo_all(&mut active, &proxy, spool.as_ref());
            break practice.stop(PRACTICE_STOP_GRACE)?;
        }
        let (pids, published) = services(&run).unwrap_or_default();
        let now = Instant::now();
        if now - sampled >= SAMPLE_EVERY {
            sampled = now;
            let t_s = started.elapsed().as_secs_f64();
            let all = pids
                .iter()
                .map(|(k, p)| (k.clone(), *p))
                .chain([("fastrlap-practice".to_string(), practice_pid)]);
            for (service, pid) in all {
                if let Some((memory, fds)) = crate::resident::sample(pid) {
                    let sample = checks::Sample {
                        t_s,
                        pid,
                        memory,
                        fds,
                    };
                    // Every sample kept, so that a slope can be traced to the faults
                    // around it.
                    use std::io::Write;
                    let line = serde_json::json!({ "service": service, "sample": sample });
                    writeln!(memory_log, "{line}")?;
                    samples.entry(service).or_default().push(sample);
                }
            }
        }
        let left_s = args.minutes * 60.0 - published as f64 / rate_hz;
        if published > 0 && driving_since.is_none() {
            driving_since = Some(now);
            next_fault = Some(now + Duration::from_secs_f64(FIRST_FAULT_AFTER_S));
        }
        let ending = left_s < QUIET_END_S;
        active.retain(|(until, undo)| {
            let over = now >= *until || ending;
            if over && let Err(e) = faults::undo(undo, &proxy, spool.as_ref()) {
                tracing::warn!("cannot undo a fault: {e:#}");
            }
            !over
        });
        if let Some(at) = next_fault
            && now >= at
        {
            next_fault = Some(now + Duration::from_secs_f64(gap(&mut rng)));
            // Cut short where it would run into the quiet end.
            let room_s = left_s - QUIET_END_S - 15.0;
            let fault = faults::draw(&mut rng, spool.is_some(), &stoppable).at_most(room_s);
            if room_s >= 1.0 {
                let undo =
                    faults::inject(&fault, |s| pids.get(s).copied(), &proxy, spool.as_ref())?;
                let done = undo.is_some();
                if let Some(undo) = undo {
                    active.push((now + Duration::from_secs_f64(fault.duration_s()), undo));
                }
                let record = Injected {
                    at_s: started.elapsed().as_secs_f64(),
                    at_ns: monotonic_ns(),
                    fault,
                    done,
                };
                tracing::info!(
                    "fault at {:.0} s: {}{}",
                    record.at_s,
                    serde_json::to_string(&record.fault)?,
                    if done {
                        ""
                    } else {
                        " (not done: between restarts)"
                    }
                );
                use std::io::Write;
                writeln!(journal, "{}", serde_json::to_string(&record)?)?;
                injected.push(record);
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    faults::undo_all(&mut active, &proxy, spool.as_ref());
    drop(spool);

    let summary = summarise(
        &args,
        &run,
        &injected,
        &samples,
        status,
        warm_up_s,
        deadline_ms,
    );
    let drove_s = driving_since.map_or(0.0, |t| t.elapsed().as_secs_f64());
    let summary = summary.map(|mut s| {
        s.wall_s = started.elapsed().as_secs_f64();
        s.drove_min = drove_s / 60.0;
        s.spool_disk = spool_disk;
        if let Some((signal, minutes)) = &interrupted {
            s.problems.push(format!(
                "interrupted by {signal} after {minutes:.1} minutes"
            ));
        }
        // Faults stretch a run (a paused car), never shorten it.
        if drove_s + SHORT_BY_S < args.minutes * 60.0 {
            s.problems.push(format!(
                "practice ended after {:.1} of {} minutes",
                s.drove_min, args.minutes
            ));
        }
        s
    })?;
    std::fs::write(
        args.out.join("soak.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print(&summary, &args.out);
    }
    if !summary.problems.is_empty() {
        bail!(
            "the soak found {} problem(s): {}",
            summary.problems.len(),
            summary.problems.join("; ")
        );
    }
    Ok(())
}

fn summarise(
    args: &SoakArgs,
    run: &Path,
    injected: &[Injected],
    samples: &BTreeMap<String, Vec<checks::Sample>>,
    status: std::process::ExitStatus,
    warm_up_s: f64,
    deadline_ms: f64,
) -> Result<Summary> {
    let mut problems = Vec::new();
    if !status.success() {
        problems.push(format!("practice failed ({status}): see its log"));
    }
    let car = args.target.car.as_str();
    let published = services(run).map_or(0, |(_, p)| p);
    let steps = match checks::steps(&run.join("trainer"), car, published) {
        Ok(mut s) => {
            if !checks::explain_loss(&mut s, injected) || s.duplicated > 0 {
                problems.push(format!(
                    "{} step(s) lost, {} stored twice, of {}",
                    s.lost, s.duplicated, s.published
                ));
            }
            Some(s)
        }
        Err(e) => {
            problems.push(format!("the trainer's store: {e:#}"));
            None
        }
    };
    let files = checks::recording_files(run);
    let (recordings, recs) = checks::recordings(&files, car, injected);
    for r in recordings.iter().filter(|r| r.state == "unreadable") {
        problems.push(format!(
            "{} does not open: {}",
            r.file,
            r.error.as_deref().unwrap_or("")
        ));
    }
    let done: Vec<Injected> = injected.iter().filter(|f| f.done).cloned().collect();
    let brakes = checks::braking(&done, &recs, deadline_ms);
    let mut braking = BTreeMap::new();
    for b in &brakes {
        *braking.entry(b.outcome.to_string()).or_insert(0) += 1;
        if matches!(b.outcome, "late" | "missed") {
            problems.push(format!(
                "the failsafe braked {} after fault {} ({})",
                b.latency_ms
                    .map_or("never".into(), |ms| format!("{ms:.0} ms")),
                b.fault,
                b.service
            ));
        }
    }
    let mut latencies: Vec<f64> = brakes
        .iter()
        .filter(|b| matches!(b.outcome, "within" | "late"))
        .filter_map(|b| b.latency_ms)
        .collect();
    latencies.sort_by(f64::total_cmp);
    let metrics = match checks::metrics(run, &recs) {
        Ok(m) => {
            if !m.agree {
                problems.push(format!("metrics.json disagrees with the recordings: {m:?}"));
            }
            Some(m)
        }
        Err(e) => {
            problems.push(format!("{e:#}"));
            None
        }
    };
    let memory = checks::growth(samples, warm_up_s);
    let onboard: Vec<&checks::Growth> = memory
        .iter()
        .filter(|(k, _)| k.as_str() != GROWS_BY_DESIGN)
        .map(|(_, g)| g)
        .collect();
    let memory_flat = onboard
        .iter()
        .map(|g| Some(g.rss_trend_mib_per_h? < 1.0 && g.fds_per_h?.abs() < 1.0))
        .collect::<Option<Vec<bool>>>()
        .filter(|v| !v.is_empty())
        .map(|v| v.iter().all(|ok| *ok));
    let mut faults_by_kind = BTreeMap::new();
    for f in injected.iter().filter(|f| f.done) {
        *faults_by_kind
            .entry(f.fault.kind().to_string())
            .or_insert(0) += 1;
    }
    Ok(Summary {
        seed: args.seed,
        minutes: args.minutes,
        wall_s: 0.0,
        drove_min: 0.0,
        practice_exit: status.to_string(),
        faults_total: injected.len(),
        faults_done: done.len(),
        faults_by_kind,
        spared: args.spare.clone(),
        spool_disk: String::new(),
        steps,
        braking_deadline_ms: deadline_ms,
        braking,
        braking_max_ms: latencies.last().copied(),
        braking_median_ms: fastrlap_practice::metrics::median(latencies),
        memory,
        warm_up_min: warm_up_s / 60.0,
        recordings,
        metrics,
        problems,
        memory_flat,
    })
}

fn per_h(slope: Option<f64>) -> String {
    slope.map_or("-".into(), |r| format!("{r:+.2}"))
}

fn print(s: &Summary, out: &Path) {
    println!(
        "soak: {:.1} of {:.0} minutes driven, {} faults ({} done): {:?}",
        s.drove_min, s.minutes, s.faults_total, s.faults_done, s.faults_by_kind
    );
    if !s.spared.is_empty() {
        println!("spared (never killed or paused): {}", s.spared.join(", "));
    }
    if let Some(st) = &s.steps {
        println!(
            "steps: {} published, {} stored, {} lost, {} stored twice{}",
            st.published,
            st.stored,
            st.lost,
            st.duplicated,
            st.lost_because
                .as_ref()
                .map_or(String::new(), |why| format!(" ({why})"))
        );
    }
    println!(
        "braking (deadline {:.0} ms): {:?}, median {} ms, max {} ms",
        s.braking_deadline_ms,
        s.braking,
        s.braking_median_ms
            .map_or("-".into(), |m| format!("{m:.0}")),
        s.braking_max_ms.map_or("-".into(), |m| format!("{m:.0}"))
    );
    for (service, g) in &s.memory {
        println!(
            "{service:>20}: {} process(es), RSS {:.1} -> {:.1} MiB (max {:.1}), trend {} MiB/h (anonymous {}); least squares {} MiB/h (anonymous {}, shared {}); fds {}..{}",
            g.instances,
            g.rss_mib_first,
            g.rss_mib_last,
            g.rss_mib_max,
            per_h(g.rss_trend_mib_per_h),
            per_h(g.anon_trend_mib_per_h),
            per_h(g.rss_mib_per_h),
            per_h(g.anon_mib_per_h),
            per_h(g.shmem_mib_per_h),
            g.fds_min,
            g.fds_max
        );
    }
    let states: Vec<String> = s
        .recordings
        .iter()
        .map(|r| {
            format!(
                "{} {}",
                Path::new(&r.file)
                    .file_name()
                    .unwrap_or_default()
                    .to_string_lossy(),
                r.state
            )
        })
        .collect();
    println!("recordings: {}", states.join(", "));
    if let Some(m) = &s.metrics {
        println!(
            "metrics: {} laps, {} recorded, {} matched; agree: {}",
            m.metric_laps, m.recorded_laps, m.matched, m.agree
        );
    }
    println!("summary: {}", out.join("soak.json").display());
}
