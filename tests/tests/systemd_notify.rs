//! The services speak systemd's notify protocol: each runs with `NOTIFY_SOCKET` pointing at
//! a datagram socket of this test and `WATCHDOG_USEC=1000000`, as a `Type=notify` unit with
//! `WatchdogSec=1` would start it. Each says `READY=1` once ready, then `WATCHDOG=1` at least
//! every 0.5 s while it does its work; with its frames gone, the encoder (and the controller
//! it feeds) go quiet, so systemd would restart them, while the others go on.

use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use std::time::{Duration, Instant};

use fastrlap_core::launch::ServiceArgs;
use fastrlap_e2e::{Guarded, LinkedCar, OUTDOOR_D_CHECKPOINTS, bin, stop, track};
use fastrlap_recorder::RecorderArgs;
use fastrlap_uplink::UplinkArgs;

/// One service under a notify socket of its own.
struct Notified {
    name: &'static str,
    socket: UnixDatagram,
    child: Option<Guarded>,
    /// Messages with the time they came.
    got: Vec<(Instant, String)>,
}

impl Notified {
    fn start<A: ServiceArgs>(car: &LinkedCar, args: &A) -> Notified {
        let path: PathBuf = car.car.path(&format!("{}.notify", A::BINARY));
        let socket = UnixDatagram::bind(&path).expect("bind the notify socket");
        socket.set_nonblocking(true).unwrap();
        let log = std::fs::File::create(car.log_path(A::BINARY)).expect("log file");
        let child = fastrlap_e2e::spawn(
            Command::new(bin(A::BINARY))
                .args(args.to_args())
                .env("NOTIFY_SOCKET", &path)
                .env("WATCHDOG_USEC", "1000000")
                .env("RUST_LOG", "info")
                .env("NO_COLOR", "1")
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(log),
        );
        Notified {
            name: A::BINARY,
            socket,
            child: Some(child),
            got: Vec::new(),
        }
    }

    /// SIGTERM, and the exit status must be success.
    fn stop(&mut self) {
        if let Some(child) = self.child.take() {
            stop(child, self.name);
        }
    }

    fn poll(&mut self) {
        let mut buf = [0u8; 4096];
        while let Ok(n) = self.socket.recv(&mut buf) {
            let text = String::from_utf8_lossy(&buf[..n]).into_owned();
            self.got.push((Instant::now(), text));
        }
    }

    fn ready(&self) -> bool {
        self.got
            .iter()
            .any(|(_, m)| m.lines().any(|l| l == "READY=1"))
    }

    /// Times of the watchdog pings received after `since`.
    fn pings_after(&self, since: Instant) -> Vec<Instant> {
        self.got
            .iter()
            .filter(|(t, m)| *t >= since && m.lines().any(|l| l == "WATCHDOG=1"))
            .map(|(t, _)| *t)
            .collect()
    }
}

/// `fastrlap status --car CAR --json` (exit status 3 when a service is not alive).
fn fastrlap_status(car: &str) -> serde_json::Value {
    let out = Command::new(bin("fastrlap"))
        .args(["status", "--car", car, "--json"])
        .env("RUST_LOG", "warn")
        .output()
        .expect("fastrlap status");
    let code = out.status.code();
    let json: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("status JSON: {e}: {}", String::from_utf8_lossy(&out.stderr)));
    let all_alive = json["all_alive"] == true;
    assert_eq!(code, Some(if all_alive { 0 } else { 3 }), "{json}");
    json
}

fn poll_for(services: &mut [Notified], how_long: Duration) {
    let until = Instant::now() + how_long;
    while Instant::now() < until {
        for s in services.iter_mut() {
            s.poll();
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The longest silence between `from` and `to` in `pings`.
fn longest_gap(pings: &[Instant], from: Instant, to: Instant) -> Duration {
    let mut edges = vec![from];
    edges.extend(pings.iter().copied().filter(|t| *t >= from && *t <= to));
    edges.push(to);
    edges.windows(2).map(|w| w[1] - w[0]).max().unwrap()
}

#[test]
fn every_service_is_ready_then_pings_the_watchdog_while_it_works() {
    let car = LinkedCar::new("notify");
    let t = &car.car;
    let actor = t.goal_seeking_actor(-0.35, 3.0, 1);
    let cp = t.checkpoints(&OUTDOOR_D_CHECKPOINTS);
    let recordings = t.path("recordings");
    std::fs::create_dir_all(&recordings).unwrap();
    let mut services = vec![
        Notified::start(&car, &t.sensors(&track("outdoor-d"))),
        Notified::start(&car, &t.encoder()),
        Notified::start(&car, &t.controller(&actor, &cp)),
        Notified::start(
            &car,
            &UplinkArgs {
                target: t.target(),
                connect: Vec::new(),
                spool: None,
                models: None,
                public_key: None,
            },
        ),
        Notified::start(
            &car,
            &RecorderArgs {
                target: t.target(),
                out: recordings.clone(),
                ready_file: None,
            },
        ),
    ];

    let start = Instant::now();
    while !services.iter().all(Notified::ready) {
        assert!(
            start.elapsed() < Duration::from_secs(90),
            "not ready: {:?}; logs: {}",
            services
                .iter()
                .filter(|s| !s.ready())
                .map(|s| s.name)
                .collect::<Vec<_>>(),
            services
                .iter()
                .map(|s| format!("\n{}:\n{}", s.name, car.log(s.name)))
                .collect::<String>()
        );
        poll_for(&mut services, Duration::from_millis(100));
    }
    for s in &services {
        let ready = s.got.iter().find(|(_, m)| m.contains("READY=1")).unwrap();
        assert!(ready.1.contains("STATUS="), "{}: {:?}", s.name, ready.1);
    }

    // Two seconds to settle (the controller's first features), then three of steady work.
    poll_for(&mut services, Duration::from_secs(2));
    let from = Instant::now();
    poll_for(&mut services, Duration::from_secs(3));
    let to = Instant::now();
    for s in &services {
        let gap = longest_gap(&s.pings_after(from), from, to);
        assert!(
            gap <= Duration::from_millis(500),
            "{}: {gap:?} without WATCHDOG=1 while working; log:\n{}",
            s.name,
            car.log(s.name)
        );
    }

    // `fastrlap status` sees all five alive, then the sensors dead within 2 s of a SIGKILL.
    let status = fastrlap_status(&t.name);
    assert_eq!(status["all_alive"], true, "{status}");
    assert_eq!(status["actor_version"], 1, "{status}");
    for s in status["services"].as_array().unwrap() {
        assert!(s["rate_hz"].as_f64().unwrap() >= 0.0, "{s}");
        assert_eq!(s["ready"], true, "{s}");
    }

    // The frame source goes: the encoder waits on frames that never come.
    let mut sensors = services.remove(0);
    let mut child = sensors.child.take().unwrap();
    child.kill().unwrap();
    let killed = Instant::now();
    loop {
        let status = fastrlap_status(&t.name);
        let sensors = &status["services"][0];
        assert_eq!(sensors["service"], "sensors");
        if sensors["alive"] == false {
            assert_eq!(status["all_alive"], false);
            break;
        }
        assert!(
            killed.elapsed() < Duration::from_secs(2),
            "sensors still alive 2 s after SIGKILL: {status}"
        );
    }
    poll_for(&mut services, Duration::from_millis(800));
    let quiet_from = Instant::now();
    poll_for(&mut services, Duration::from_millis(1500));
    for s in &services {
        let pings = s.pings_after(quiet_from).len();
        let waits_on_frames = s.name == "fastrlap-encoder" || s.name == "fastrlap-controller";
        if waits_on_frames {
            assert_eq!(pings, 0, "{} pinged with its input gone", s.name);
        } else {
            assert!(pings >= 2, "{}: {pings} pings while idle is normal", s.name);
        }
    }
    for s in &mut services {
        s.stop();
        s.poll();
        assert!(
            s.got.iter().any(|(_, m)| m.contains("STOPPING=1")),
            "{}: no STOPPING=1 on a requested stop",
            s.name
        );
    }
}

/// Under systemd, stderr is the journal's stream and `JOURNAL_STREAM` names it: the
/// services then log to journald. Where journald is not running (here), they say so once
/// and log plain lines to the stream, as systemd without journald expects.
#[test]
fn journal_logging_falls_back_to_the_stream_without_journald() {
    use std::os::unix::fs::MetadataExt;
    if Path::new("/run/systemd/journal/socket").exists() {
        eprintln!("journald runs here: the fallback cannot be seen");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("stderr");
    let file = std::fs::File::create(&path).unwrap();
    let meta = file.metadata().unwrap();
    let status = Command::new(bin("fastrlap-encoder"))
        .args(["--config", "/nonexistent/fastrlap.toml"])
        .env("JOURNAL_STREAM", format!("{}:{}", meta.dev(), meta.ino()))
        .stderr(file)
        .status()
        .unwrap();
    assert!(!status.success());
    let log = std::fs::read_to_string(&path).unwrap();
    assert!(log.contains("journald is not reachable"), "{log}");
    assert!(log.contains("/nonexistent/fastrlap.toml"), "{log}");
}
