//! `fastrlap bench bus`: frame latency between two processes, iceoryx2 against a socket.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use fastrlap_core::bus::{Bus, GapCounter, Topic, Wake, attach, wait};
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::messages::{CameraFrame, FRAME_BYTES, FRAME_SIZE};
use serde::Serialize;

use crate::procs::Service;

#[derive(Args)]
pub struct BusBenchArgs {
    /// Frames per transport.
    #[arg(long, default_value_t = 10_000)]
    frames: u64,
    /// Frames per second the publisher sends.
    #[arg(long, default_value_t = 1000.0)]
    rate: f64,
    /// Pin both processes to this CPU: no cross-core wake-up (on a VM that wake-up, not the
    /// transport, dominates the latency).
    #[arg(long)]
    pin_cpu: Option<usize>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum Transport {
    Iceoryx2,
    Uds,
}

#[derive(Args)]
pub struct BusPeerArgs {
    #[arg(long, value_enum)]
    transport: Transport,
    /// Bus name (iceoryx2) or socket path (uds).
    #[arg(long)]
    target: String,
    #[arg(long)]
    frames: u64,
    #[arg(long)]
    rate: f64,
}

#[derive(Serialize)]
struct BusBench {
    frames: u64,
    rate_hz: f64,
    frame_bytes: usize,
    pinned_cpu: Option<usize>,
    iceoryx2_p50_us: f64,
    iceoryx2_p99_us: f64,
    iceoryx2_max_us: f64,
    iceoryx2_received: u64,
    /// Frames the subscriber's queue could not hold while it was not scheduled.
    iceoryx2_lost: u64,
    uds_p50_us: f64,
    uds_p99_us: f64,
    uds_max_us: f64,
    uds_received: u64,
}

/// The `p` quantile of `sorted` nanoseconds, in microseconds (NaN where there are none).
fn percentile(sorted: &[u64], p: f64) -> f64 {
    crate::bench::quantile(sorted, p).map_or(f64::NAN, |ns| ns as f64 / 1000.0)
}

/// The publisher side: paced sends, each stamped just before it leaves.
pub fn peer(args: BusPeerArgs) -> Result<()> {
    let period = Duration::from_secs_f64(1.0 / args.rate);
    match args.transport {
        Transport::Iceoryx2 => {
            let bus = Bus::open(&args.target, "fastrlap-bench-publisher")?;
            let mut publisher = bus.publisher::<CameraFrame>()?;
            let start = Instant::now();
            while bus.subscriber_count::<CameraFrame>()? == 0 {
                if start.elapsed() > Duration::from_secs(30) || !bus.sleep(Duration::from_millis(5))
                {
                    bail!("no subscriber came");
                }
            }
            let start = Instant::now();
            for i in 0..args.frames {
                let due = start + period.mul_f64(i as f64);
                if let Some(d) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(d);
                }
                publisher.publish(|f, stamp| {
                    f.width = FRAME_SIZE as u32;
                    f.height = FRAME_SIZE as u32;
                    f.rgb[0] = stamp.seq as u8;
                    f.rgb[FRAME_BYTES - 1] = stamp.seq as u8;
                    f.stamp = stamp;
                })?;
            }
        }
        Transport::Uds => {
            let mut stream = UnixStream::connect(&args.target)
                .with_context(|| format!("cannot connect to {}", args.target))?;
            let mut msg = vec![0u8; 8 + FRAME_BYTES];
            let start = Instant::now();
            for i in 0..args.frames {
                let due = start + period.mul_f64(i as f64);
                if let Some(d) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(d);
                }
                msg[8] = i as u8;
                msg[0..8].copy_from_slice(&monotonic_ns().to_le_bytes());
                stream.write_all(&msg)?;
            }
        }
    }
    Ok(())
}

fn peer_process(transport: &str, target: &str, args: &BusBenchArgs) -> Result<Service> {
    let exe = std::env::current_exe()?;
    let name = exe
        .file_name()
        .and_then(|n| n.to_str())
        .context("this program has no name")?
        .to_string();
    Service::start(
        &name,
        &[
            "bench".into(),
            "bus-peer".into(),
            "--transport".into(),
            transport.into(),
            "--target".into(),
            target.into(),
            "--frames".into(),
            args.frames.to_string().into(),
            "--rate".into(),
            args.rate.to_string().into(),
        ],
    )
}

/// Waits for the publisher to exit after its last frame.
fn finished(publisher: &mut Service) -> Result<std::process::ExitStatus> {
    publisher
        .wait_timeout(Duration::from_secs(10))?
        .context("the publisher did not exit after its last frame")
}

/// Latencies (ns) of frames over iceoryx2, waking on the topic's events, and how many
/// frames were lost (a full queue while this process was not scheduled).
fn iceoryx2_latencies(args: &BusBenchArgs) -> Result<(Vec<u64>, u64)> {
    let car = format!("bench-{}", std::process::id());
    let bus = Bus::open(&car, "fastrlap-bench-subscriber")?;
    let frames = bus.subscriber_with_buffer::<CameraFrame>(CameraFrame::MAX_BUFFER)?;
    let waitset = bus.waitset()?;
    let _guard = attach(&waitset, [frames.listener()])?;
    let mut publisher = peer_process("iceoryx2", &car, args)?;
    let mut latencies = Vec::with_capacity(args.frames as usize);
    let mut gaps = GapCounter::default();
    let mut checksum = 0u64;
    let mut last_seq = None;
    let mut publisher_done = false;
    loop {
        if wait(&waitset, Duration::from_millis(100))? == Wake::Terminate {
            bail!("interrupted");
        }
        // Checked before draining: once it has exited, one more drain takes all it sent.
        let exited = publisher.try_wait()?.is_some();
        frames.clear_events()?;
        while let Some(s) = frames.receive()? {
            let now = monotonic_ns();
            let f = s.payload();
            checksum += u64::from(f.rgb[0]) + u64::from(f.rgb[FRAME_BYTES - 1]);
            latencies.push(now.saturating_sub(f.stamp.capture_ns));
            gaps.observe(&s);
            last_seq = Some(f.stamp.seq);
        }
        if last_seq == Some(args.frames - 1) || publisher_done {
            break;
        }
        publisher_done = exited;
    }
    std::hint::black_box(checksum);
    let status = finished(&mut publisher)?;
    if !status.success() {
        bail!("the publisher failed ({status})");
    }
    let lost = args.frames - latencies.len() as u64;
    Ok((latencies, lost.max(gaps.dropped)))
}

/// Latencies (ns) of the same frames copied through a Unix-domain socket.
fn uds_latencies(args: &BusBenchArgs) -> Result<Vec<u64>> {
    let dir = std::env::temp_dir().join(format!("fastrlap-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path: PathBuf = dir.join("frames.sock");
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path)?;
    let target = path
        .to_str()
        .context("socket path is not UTF-8")?
        .to_string();
    let mut publisher = peer_process("uds", &target, args)?;
    let (mut stream, _) = listener.accept()?;
    let mut msg = vec![0u8; 8 + FRAME_BYTES];
    let mut latencies = Vec::with_capacity(args.frames as usize);
    for _ in 0..args.frames {
        stream.read_exact(&mut msg)?;
        let now = monotonic_ns();
        let sent = u64::from_le_bytes(msg[0..8].try_into().expect("8 bytes"));
        latencies.push(now.saturating_sub(sent));
    }
    let status = finished(&mut publisher)?;
    let _ = std::fs::remove_dir_all(&dir);
    if !status.success() {
        bail!("the publisher failed ({status})");
    }
    Ok(latencies)
}

pub fn run(args: BusBenchArgs) -> Result<()> {
    if args.frames == 0 || !args.rate.is_finite() || args.rate <= 0.0 {
        bail!("--frames and --rate must be positive");
    }
    if let Some(cpu) = args.pin_cpu {
        // Children inherit the affinity.
        let mut set = nix::sched::CpuSet::new();
        set.set(cpu).context("--pin-cpu is out of range")?;
        nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set)
            .with_context(|| format!("cannot pin to CPU {cpu}"))?;
    }
    tracing::info!(frames = args.frames, rate_hz = args.rate, "iceoryx2");
    let (mut ice, ice_lost) = iceoryx2_latencies(&args)?;
    tracing::info!(
        frames = args.frames,
        rate_hz = args.rate,
        "unix-domain socket"
    );
    let mut uds = uds_latencies(&args)?;
    ice.sort_unstable();
    uds.sort_unstable();
    let report = BusBench {
        frames: args.frames,
        rate_hz: args.rate,
        frame_bytes: FRAME_BYTES,
        pinned_cpu: args.pin_cpu,
        iceoryx2_p50_us: percentile(&ice, 0.5),
        iceoryx2_p99_us: percentile(&ice, 0.99),
        iceoryx2_max_us: percentile(&ice, 1.0),
        iceoryx2_received: ice.len() as u64,
        iceoryx2_lost: ice_lost,
        uds_p50_us: percentile(&uds, 0.5),
        uds_p99_us: percentile(&uds, 0.99),
        uds_max_us: percentile(&uds, 1.0),
        uds_received: uds.len() as u64,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "camera frame ({} bytes) between two processes, {} frames at {} Hz{}:\n  \
             iceoryx2 (zero-copy, event wake-up): p50 {:.1} us, p99 {:.1} us, max {:.1} us\n  \
             unix socket (one copy):              p50 {:.1} us, p99 {:.1} us, max {:.1} us",
            FRAME_BYTES,
            args.frames,
            args.rate,
            args.pin_cpu
                .map_or(String::new(), |c| format!(", both on CPU {c}")),
            report.iceoryx2_p50_us,
            report.iceoryx2_p99_us,
            report.iceoryx2_max_us,
            report.uds_p50_us,
            report.uds_p99_us,
            report.uds_max_us
        );
    }
    Ok(())
}
