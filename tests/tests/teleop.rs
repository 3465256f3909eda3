//! A person in the loop, played through a FIFO that delivers the Linux joystick
//! interface's 8-byte `js_event` records, as /dev/input/js0 does: `fastrlap teleop` drives
//! the simulated car only while the deadman is held and the pad speaks, and `fastrlap demo
//! --teleop` records a person's lap that checkpoints and practice then use.

use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fastrlap_core::bus::{BusSubscriber, wait};
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::messages::{Command as CarCommand, DriveMode, SimTruth};
use fastrlap_e2e::{Guarded, TestCar, bin, box_track, track};
use fastrlap_joystick::JsEvent;
use fastrlap_sim::geometry::Vec2;
use fastrlap_sim::{Track, World};

const DEADMAN: u8 = 4;
const RECORD: u8 = 5;
const THROTTLE_AXIS: u8 = 1;
const STEERING_AXIS: u8 = 3;

fn fifo(dir: &Path) -> std::path::PathBuf {
    let path = dir.join("js0");
    nix::unistd::mkfifo(&path, nix::sys::stat::Mode::S_IRWXU).expect("mkfifo");
    path
}

/// The pad as a person holds it; sent again every 50 ms, as a pad's sticks keep reporting.
#[derive(Debug, Clone, Copy, Default)]
struct Hold {
    deadman: bool,
    record: bool,
    /// Throttle and steering, each -1..=1 (steering positive left).
    throttle: f64,
    steering: f64,
}

fn axis(v: f64) -> i16 {
    (v.clamp(-1.0, 1.0) * 32767.0) as i16
}

fn send(pad: &mut std::fs::File, h: Hold, t_ms: u32) {
    let events = [
        JsEvent::button(t_ms, DEADMAN, h.deadman),
        JsEvent::button(t_ms, RECORD, h.record),
        // The joystick interface reports up and right as the opposite signs.
        JsEvent::axis(t_ms, THROTTLE_AXIS, axis(-h.throttle)),
        JsEvent::axis(t_ms, STEERING_AXIS, axis(-h.steering)),
    ];
    let bytes: Vec<u8> = events.iter().flat_map(|e| e.to_bytes()).collect();
    pad.write_all(&bytes).expect("write to the pad's FIFO");
}

fn teleop(car: &TestCar, track: &Path, pad: &Path, extra: &[&str]) -> Guarded {
    fastrlap_e2e::spawn(
        Command::new(bin("fastrlap"))
            .arg("teleop")
            .args(car.args())
            .args(["--track", track.to_str().unwrap()])
            .args(["--joystick", pad.to_str().unwrap()])
            .args(extra)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null()),
    )
}

fn drain<T: fastrlap_core::bus::Topic + Copy>(sub: &BusSubscriber<T>, into: &mut Vec<(u64, T)>) {
    sub.clear_events().unwrap();
    while let Some(s) = sub.receive().unwrap() {
        into.push((monotonic_ns(), *s.payload()));
    }
}

fn speed(t: &SimTruth) -> f64 {
    t.velocity[0].hypot(t.velocity[1])
}

/// Holding the deadman with the stick forward drives; letting go stops; a pad that falls
/// silent stops the car after its 0.5 s of silence.
#[test]
fn teleop_drives_while_the_deadman_is_held_and_stops_without_it() {
    let car = TestCar::new("teleop");
    let dir = car.dir.path();
    let track = box_track(dir, 30.0, 10.0, "");
    let pad_path = fifo(dir);
    let bus = car.bus("test-teleop");
    let truth = bus.subscriber::<SimTruth>().unwrap();
    let commands = bus.subscriber::<CarCommand>().unwrap();
    let child = teleop(&car, &track, &pad_path, &[]);
    // Opening a FIFO for writing waits for its reader: the teleop's.
    let mut pad = std::fs::OpenOptions::new()
        .write(true)
        .open(&pad_path)
        .expect("open the pad's FIFO");
    let start = Instant::now();
    let t_ms = || start.elapsed().as_millis() as u32;
    let mut truths = Vec::new();
    let mut cmds = Vec::new();
    let waitset = bus.waitset().unwrap();
    let _g = waitset.attach_notification(truth.listener()).unwrap();
    let wait_for_truth = Instant::now();
    while truths.is_empty() {
        assert!(
            wait_for_truth.elapsed() < Duration::from_secs(60),
            "no ground truth from the simulated car"
        );
        drain(&truth, &mut truths);
        send(&mut pad, Hold::default(), t_ms());
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut phase = |hold: Hold, for_s: f64, truths: &mut Vec<_>, cmds: &mut Vec<_>| {
        let until = Instant::now() + Duration::from_secs_f64(for_s);
        let mut last_send = None::<Instant>;
        let mut last_send_ns = 0;
        while Instant::now() < until {
            if last_send.is_none_or(|t| t.elapsed() >= Duration::from_millis(50)) {
                send(&mut pad, hold, t_ms());
                last_send = Some(Instant::now());
                last_send_ns = monotonic_ns();
            }
            drain(&truth, truths);
            drain(&commands, cmds);
            wait(&waitset, Duration::from_millis(10)).unwrap();
        }
        last_send_ns
    };

    // The deadman held, the stick forward, for 5 s.
    let forward = Hold {
        deadman: true,
        throttle: 1.0,
        ..Hold::default()
    };
    let begin = truths.last().unwrap().1.distance_m;
    phase(forward, 5.0, &mut truths, &mut cmds);
    let held = truths.last().unwrap().1.distance_m - begin;
    assert!(held > 2.0, "moved {held:.2} m with the deadman held");
    assert!(
        cmds.iter()
            .any(|(_, c)| c.drive_mode() == Some(DriveMode::Teleop) && c.speed > 0.5),
        "no teleop command drove forward"
    );

    // Released: stop commands, and the car comes to rest.
    let released_at = monotonic_ns();
    let stick_only = Hold {
        throttle: 1.0,
        ..Hold::default()
    };
    phase(stick_only, 2.0, &mut truths, &mut cmds);
    let late: Vec<_> = cmds
        .iter()
        // When the teleop published it, not when this (busy) test got to it.
        .filter(|(_, c)| c.stamp.capture_ns > released_at + 150_000_000)
        .collect();
    assert!(
        !late.is_empty(),
        "no command after the deadman was released"
    );
    assert!(
        late.iter()
            .all(|(_, c)| c.drive_mode() == Some(DriveMode::Stop)),
        "a command drove with the deadman released"
    );
    let rest = speed(&truths.last().unwrap().1);
    assert!(rest < 0.05, "still at {rest:.2} m/s after the release");

    // Driving again, then the pad falls silent (the FIFO stays open).
    let silent_from = phase(forward, 2.0, &mut truths, &mut cmds);
    let until = Instant::now() + Duration::from_secs(3);
    while Instant::now() < until {
        drain(&truth, &mut truths);
        drain(&commands, &mut cmds);
        wait(&waitset, Duration::from_millis(10)).unwrap();
    }
    let first_stop = cmds
        .iter()
        .find(|(_, c)| c.stamp.capture_ns > silent_from && c.drive_mode() == Some(DriveMode::Stop))
        .map(|(_, c)| c.stamp.capture_ns)
        .expect("no stop after the pad fell silent");
    let after_s = (first_stop - silent_from) as f64 * 1e-9;
    // 0.5 s of silence, then the stop at once (the teleop looks every 20 ms).
    assert!(
        (0.49..=0.5 + 0.25).contains(&after_s),
        "the stop came {after_s:.3} s after the pad fell silent"
    );
    let stopped_by = first_stop + 1_000_000_000;
    let rest = truths
        .iter()
        .find(|(at, _)| *at >= stopped_by)
        .map(|(_, t)| speed(t))
        .expect("ground truth after the stop");
    assert!(
        rest < 0.3,
        "still at {rest:.2} m/s 1 s after the silent pad's stop"
    );

    drop(pad);
    fastrlap_e2e::stop(child, "fastrlap teleop");
}

/// A person's lap of indoor-c by pad: a pure-pursuit "person" reads the ground truth and
/// answers with stick positions, holding record from the start until `fastrlap demo
/// --teleop` ends the lap back at the start line. Checkpoints come from the recording, and
/// a short practice run uses it as its demo.
#[test]
fn a_demo_lap_by_teleop_feeds_checkpoints_and_practice() {
    let car = TestCar::new("demo-teleop");
    let dir = car.dir.path();
    let pad_path = fifo(dir);
    let out = car.path("demo");
    let indoor = track("indoor-c");
    let world = World::new(Track::load(Path::new(&indoor)).expect("indoor-c"));
    let route = world.route.length();

    let mut demo = fastrlap_e2e::spawn(
        Command::new(bin("fastrlap"))
            .args(["demo", "--teleop", "--track", &indoor])
            .args(car.args())
            .args(["--out", out.to_str().unwrap()])
            .args(["--joystick", pad_path.to_str().unwrap()])
            .args(["--time-scale", "2", "--timeout-s", "400"])
            .env("RUST_LOG", "info")
            .stdin(Stdio::null()),
    );

    // The person: steers toward the route 1 m ahead, at about 1 m/s.
    let done = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(Mutex::new(0u64));
    let person = {
        let (done, sent, pad_path, name) = (
            done.clone(),
            sent.clone(),
            pad_path.clone(),
            car.name.clone(),
        );
        std::thread::spawn(move || {
            let bus = fastrlap_core::bus::Bus::open(&name, "test-person").unwrap();
            let truth = bus.subscriber::<SimTruth>().unwrap();
            let mut pad = std::fs::OpenOptions::new()
                .write(true)
                .open(&pad_path)
                .expect("open the pad's FIFO");
            let start = Instant::now();
            let mut hold = Hold {
                deadman: true,
                record: true,
                ..Hold::default()
            };
            let mut near = 0;
            while !done.load(Ordering::Relaxed) {
                if let Some(t) = truth.latest().unwrap() {
                    let t = t.payload();
                    let p = Vec2::new(t.pose[0], t.pose[1]);
                    let at = world.route.project_near(p, near, 3.0);
                    near = at.segment;
                    let goal = world.route.point_at(at.s + 1.0);
                    let bearing = (goal.y - p.y).atan2(goal.x - p.x) - t.pose[2];
                    let alpha = bearing.sin().atan2(bearing.cos());
                    hold.throttle = 0.65;
                    hold.steering = (2.0 * alpha).clamp(-1.0, 1.0);
                }
                // A closed FIFO (the demo is over) ends the person too.
                let t_ms = start.elapsed().as_millis() as u32;
                let events = [
                    JsEvent::button(t_ms, DEADMAN, hold.deadman),
                    JsEvent::button(t_ms, RECORD, hold.record),
                    JsEvent::axis(t_ms, THROTTLE_AXIS, axis(-hold.throttle)),
                    JsEvent::axis(t_ms, STEERING_AXIS, axis(-hold.steering)),
                ];
                let bytes: Vec<u8> = events.iter().flat_map(|e| e.to_bytes()).collect();
                if pad.write_all(&bytes).is_err() {
                    return;
                }
                *sent.lock().unwrap() += 1;
                std::thread::sleep(Duration::from_millis(40));
            }
        })
    };
    let status = demo.wait().expect("wait for the demo");
    done.store(true, Ordering::Relaxed);
    // Unblock a person stuck opening the FIFO if the demo never opened it.
    let _ = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(nix::libc::O_NONBLOCK)
        .open(&pad_path);
    let _ = person.join();
    assert!(status.success(), "fastrlap demo --teleop failed ({status})");
    assert!(*sent.lock().unwrap() > 100, "the person hardly spoke");

    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("demo.json")).unwrap()).unwrap();
    for key in [
        "lap_time_s",
        "distance_m",
        "collisions",
        "frames",
        "dropped_frames",
    ] {
        assert!(
            summary.get(key).is_some(),
            "demo.json lacks {key}: {summary}"
        );
    }
    let distance = summary["distance_m"].as_f64().unwrap();
    assert!(
        distance > 0.8 * route,
        "the recorded lap drove {distance:.1} m of a {route:.1} m route: {summary}"
    );
    let rec =
        fastrlap_core::recording::Recording::read(&out.join("demo.mcap"), Some(&car.name), false)
            .expect("demo.mcap");
    assert!(
        rec.commands
            .iter()
            .any(|c| c.mode == DriveMode::Teleop.name()),
        "the recording holds no teleop command"
    );

    let checkpoints = car.path("checkpoints.toml");
    car.fastrlap(
        &["checkpoints"],
        &[
            "--demo",
            out.join("demo.mcap").to_str().unwrap(),
            "--out",
            checkpoints.to_str().unwrap(),
        ],
    );
    let c = fastrlap_practice::checkpoints::Checkpoints::load(&checkpoints).unwrap();
    assert!(c.points.len() >= 3, "{} checkpoints", c.points.len());

    // A short practice run on this demo.
    let run = car.path("run");
    let practice = Command::new(bin("fastrlap"))
        .args(["practice", "--track", &indoor, "--minutes", "0.5"])
        .args(["--utd", "1", "--start-training", "64"])
        .args(["--demo", out.to_str().unwrap()])
        .args(["--out", run.to_str().unwrap()])
        .args(car.args())
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .output()
        .expect("fastrlap practice");
    assert!(
        practice.status.success(),
        "fastrlap practice --demo failed: {}",
        String::from_utf8_lossy(&practice.stderr)
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(
        m["demo_lap_s"].as_f64(),
        summary["lap_time_s"].as_f64(),
        "the practice run's demo lap is not the teleop one: {m}"
    );
}
