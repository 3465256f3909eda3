//! fastrlap-sensors as a real process, watched and driven from this one over the bus.

use std::process::{Command as Process, Stdio};
use std::time::{Duration, Instant};

use fastrlap_core::bus::{BusSubscriber, Topic, nodes, wait};
use fastrlap_core::config::SensorsConfig;
use fastrlap_core::messages::{
    CameraFrame, Command, DriveMode, EstopRequest, EstopSource, SimTruth, Stamp, TelemetryEvent,
    TelemetryKind, VehicleState,
};
use fastrlap_e2e::{Guarded, TestCar, bin, root, spawn};

fn sensors(car: &TestCar, extra: &[&str]) -> Guarded {
    spawn(
        Process::new(bin("fastrlap-sensors"))
            .args(car.args())
            .args([
                "--track",
                root().join("tracks/indoor-c.toml").to_str().unwrap(),
            ])
            .args(extra)
            .env("RUST_LOG", "warn")
            // The e-stop latch file stays with the test.
            .env("RUNTIME_DIRECTORY", car.dir.path())
            .stdin(Stdio::null()),
    )
}

fn stop(child: Guarded) {
    fastrlap_e2e::stop(child, "sensors");
}

/// Every pending sample's payload.
fn drain<T: Topic + Copy>(sub: &BusSubscriber<T>) -> Vec<T> {
    sub.clear_events().expect("events");
    let mut out = Vec::new();
    while let Some(s) = sub.receive().expect("receive") {
        out.push(*s.payload());
    }
    out
}

/// Frame stamps only (frames are large and not `Copy`).
fn drain_frames(sub: &BusSubscriber<CameraFrame>) -> Vec<Stamp> {
    sub.clear_events().expect("events");
    let mut out = Vec::new();
    while let Some(s) = sub.receive().expect("receive") {
        out.push(s.payload().stamp);
    }
    out
}

fn speed(t: &SimTruth) -> f64 {
    t.velocity[0].hypot(t.velocity[1])
}

#[test]
fn frames_at_ten_hertz_commands_drive_and_silence_brakes() {
    let car = TestCar::new("rate");
    let bus = car.bus("test-observer");
    let frames = bus
        .subscriber_with_buffer::<CameraFrame>(64)
        .expect("frames");
    let states = bus
        .subscriber_with_buffer::<VehicleState>(256)
        .expect("states");
    let truth = bus.subscriber_with_buffer::<SimTruth>(256).expect("truth");
    let mut commands = bus.publisher::<Command>().expect("commands");
    let waitset = bus.waitset().expect("waitset");
    let _g = waitset
        .attach_notification(frames.listener())
        .expect("attach");
    let child = sensors(&car, &[]);

    let mut frame_stamps: Vec<Stamp> = Vec::new();
    let mut state_seqs = Vec::new();
    let mut truths: Vec<(f64, SimTruth)> = Vec::new();
    let mut last_command_at = None;
    let start = Instant::now();
    let (drive_from, drive_until, end) = (4.0, 11.0, 20.0);
    while start.elapsed().as_secs_f64() < end + 1.0 {
        wait(&waitset, Duration::from_millis(200)).expect("wait");
        let t = start.elapsed().as_secs_f64();
        let new = drain_frames(&frames);
        for s in drain(&states) {
            state_seqs.push(s.stamp.seq);
        }
        for g in drain(&truth) {
            truths.push((t, g));
        }
        if let Some(last) = new.last()
            && t >= drive_from
            && t < drive_until
        {
            commands
                .publish(|c, stamp| {
                    *c = Command {
                        stamp,
                        answers: *last,
                        speed: 1.2,
                        steering: 0.0,
                        mode: DriveMode::Practice as u32,
                    }
                })
                .expect("command");
            last_command_at = Some(t);
        }
        frame_stamps.extend(new);
    }
    stop(child);

    // 10 Hz +-5% over 20 s, no gaps, a state with every frame.
    let first = frame_stamps.first().expect("frames arrived");
    let in_window: Vec<&Stamp> = frame_stamps
        .iter()
        .filter(|s| s.capture_ns - first.capture_ns <= 20_000_000_000)
        .collect();
    let span = (in_window.last().unwrap().capture_ns - first.capture_ns) as f64 * 1e-9;
    let rate = (in_window.len() - 1) as f64 / span;
    assert!(span > 19.0, "frames over {span:.1} s");
    assert!((rate - 10.0).abs() <= 0.5, "frame rate {rate:.2} Hz");
    for w in frame_stamps.windows(2) {
        assert_eq!(w[1].seq, w[0].seq + 1, "sequence gap");
    }
    for s in &frame_stamps {
        assert!(state_seqs.contains(&s.seq), "no state for frame {}", s.seq);
    }

    // At rest without commands, moving with them, stopped soon after they stop.
    let at = |t: f64| {
        truths
            .iter()
            .find(|(tt, _)| *tt >= t)
            .map(|(_, g)| speed(g))
            .unwrap()
    };
    assert!(
        at(drive_from - 0.5) < 0.01,
        "the car moved without commands"
    );
    let driving = at(drive_until - 0.1);
    assert!(
        driving > 1.0,
        "commands did not drive the car: {driving:.2} m/s"
    );
    let last = last_command_at.expect("commands were sent");
    let braked = truths
        .iter()
        .find(|(t, g)| *t > last && speed(g) < 0.05)
        .map(|(t, _)| t - last)
        .expect("the car never stopped after commands stopped");
    assert!(braked < 2.5, "stopped {braked:.2} s after the last command");
    let after = truths.iter().filter(|(t, _)| *t > last + braked + 0.5);
    assert!(after.clone().count() > 20);
    for (_, g) in after {
        assert!(speed(g) < 0.05, "the car moved again without commands");
    }
}

/// In real time the failsafe brakes on the first tick at which the last command is older
/// than the timeout, by the wall clock: within the timeout and one period of it. Judged on
/// the simulator's clock, which stands still between ticks, it braked a tick later, and a
/// tick late on a busy machine then missed the soak's deadline.
#[test]
fn the_failsafe_brakes_on_the_first_tick_past_the_timeout() {
    let settings = SensorsConfig::default();
    let timeout_ns = settings.command_timeout_ms * 1_000_000;
    let period_ns = (1e9 / settings.rate_hz) as u64;
    // A frame's stamp is taken a step after the tick's decision, and a command reaches the
    // sensors some time after it is sent: far less than the period a late brake loses.
    let slack_ns = period_ns * 6 / 10;

    let car = TestCar::new("failsafe");
    let bus = car.bus("test-driver");
    let frames = bus
        .subscriber_with_buffer::<CameraFrame>(64)
        .expect("frames");
    let telemetry = bus
        .subscriber_with_buffer::<TelemetryEvent>(64)
        .expect("telemetry");
    let mut commands = bus.publisher::<Command>().expect("commands");
    let waitset = bus.waitset().expect("waitset");
    let _g = waitset
        .attach_notification(frames.listener())
        .expect("attach");
    let child = sensors(&car, &[]);

    // Three rounds of commands answering each frame as it comes, then silence.
    let (drive_s, silence_s, rounds) = (1.5, 1.0, 3);
    let mut frame_ns = Vec::new();
    let mut brakes_ns = Vec::new();
    // The stamp of each round's last command, taken as it was sent.
    let mut last_sent_ns: Vec<u64> = Vec::new();
    let mut round_started = None;
    let give_up = Instant::now() + Duration::from_secs(60);
    while last_sent_ns.len() < rounds || round_started.is_some() {
        assert!(Instant::now() < give_up, "the rounds never finished");
        wait(&waitset, Duration::from_millis(200)).expect("wait");
        for e in drain(&telemetry) {
            if e.telemetry_kind() == Some(TelemetryKind::FailsafeBrake) {
                brakes_ns.push(e.stamp.capture_ns);
            }
        }
        let new = drain_frames(&frames);
        frame_ns.extend(new.iter().map(|s| s.capture_ns));
        let Some(last) = new.last() else { continue };
        let started = *round_started.get_or_insert_with(|| {
            last_sent_ns.push(0);
            Instant::now()
        });
        let t = started.elapsed().as_secs_f64();
        if t < drive_s {
            let mut sent_ns = 0;
            commands
                .publish(|c, stamp| {
                    sent_ns = stamp.capture_ns;
                    *c = Command {
                        stamp,
                        answers: *last,
                        speed: 1.0,
                        steering: 0.0,
                        mode: DriveMode::Practice as u32,
                    }
                })
                .expect("command");
            *last_sent_ns.last_mut().unwrap() = sent_ns;
        } else if t >= drive_s + silence_s {
            round_started = None;
        }
    }
    stop(child);

    assert_eq!(brakes_ns.len(), rounds, "one failsafe brake a round");
    for (k, (&sent, &brake)) in last_sent_ns.iter().zip(&brakes_ns).enumerate() {
        let after_ms = (brake - sent) as f64 * 1e-6;
        assert!(
            brake - sent > timeout_ns,
            "round {k}: braked {after_ms:.0} ms after the last command, before its timeout"
        );
        let tick_before = frame_ns
            .iter()
            .rev()
            .find(|&&f| f < brake)
            .expect("a frame before the brake");
        let fresh_ms = (tick_before - sent) as f64 * 1e-6;
        eprintln!(
            "round {k}: still driving {fresh_ms:.0} ms after the last command, braked at {after_ms:.0} ms"
        );
        assert!(
            tick_before - sent <= timeout_ns + slack_ns,
            "round {k}: the tick {fresh_ms:.0} ms after the last command did not brake \
             (braked at {after_ms:.0} ms): the timeout is {} ms",
            settings.command_timeout_ms
        );
    }
}

#[test]
fn lockstep_waits_for_the_answer_to_each_frame() {
    let car = TestCar::new("lockstep");
    let bus = car.bus("test-driver");
    let frames = bus
        .subscriber_with_buffer::<CameraFrame>(64)
        .expect("frames");
    let truth = bus.subscriber_with_buffer::<SimTruth>(256).expect("truth");
    let mut commands = bus.publisher::<Command>().expect("commands");
    let waitset = bus.waitset().expect("waitset");
    let _g = waitset
        .attach_notification(frames.listener())
        .expect("attach");
    let child = sensors(&car, &["--lockstep", "--seed", "4"]);

    let mut seen = Vec::new();
    let start = Instant::now();
    while seen.is_empty() {
        assert!(start.elapsed() < Duration::from_secs(20), "no first frame");
        wait(&waitset, Duration::from_millis(100)).expect("wait");
        seen.extend(drain_frames(&frames));
    }
    // Unanswered, the simulation does not move on.
    std::thread::sleep(Duration::from_millis(500));
    seen.extend(drain_frames(&frames));
    assert_eq!(seen.len(), 1, "lockstep advanced without a command");

    for k in 0..30 {
        let last = *seen.last().unwrap();
        commands
            .publish(|c, stamp| {
                *c = Command {
                    stamp,
                    answers: last,
                    speed: 2.0,
                    steering: 0.1,
                    mode: DriveMode::Practice as u32,
                }
            })
            .expect("command");
        let before = seen.len();
        let t = Instant::now();
        while seen.len() == before {
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "no frame after answer {k}"
            );
            wait(&waitset, Duration::from_millis(100)).expect("wait");
            seen.extend(drain_frames(&frames));
        }
        assert_eq!(seen.len(), before + 1, "exactly one step per answer");
    }
    let t = drain(&truth);
    let last = t.last().expect("truth");
    assert!(
        (last.sim_time_ns as f64 * 1e-9 - 3.0).abs() < 1e-6,
        "30 steps of 0.1 s"
    );
    assert!(speed(last) > 1.0);
    stop(child);
}

/// In lockstep with the trainer the car waits for it between frames; an e-stop must not
/// wait with it.
#[test]
fn waiting_for_the_trainer_the_e_stop_latches_at_once() {
    let car = TestCar::new("estop-trainer");
    let bus = car.bus("test-driver");
    let frames = bus
        .subscriber_with_buffer::<CameraFrame>(64)
        .expect("frames");
    let states = bus
        .subscriber_with_buffer::<VehicleState>(64)
        .expect("states");
    let mut commands = bus.publisher::<Command>().expect("commands");
    let mut estop = bus.publisher::<EstopRequest>().expect("estop");
    let waitset = bus.waitset().expect("waitset");
    let _g = waitset
        .attach_notification(frames.listener())
        .expect("attach");
    let child = sensors(&car, &["--lockstep", "--wait-for-trainer"]);

    // Answer every frame until none comes for a second: no trainer has caught up.
    let start = Instant::now();
    let mut last_frame = Instant::now();
    let mut answered = 0;
    while answered == 0 || last_frame.elapsed() < Duration::from_secs(1) {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the car never waited for the trainer ({answered} frames answered)"
        );
        wait(&waitset, Duration::from_millis(100)).expect("wait");
        for frame in drain_frames(&frames) {
            commands
                .publish(|c, stamp| {
                    *c = Command {
                        stamp,
                        answers: frame,
                        speed: 1.0,
                        steering: 0.0,
                        mode: DriveMode::Practice as u32,
                    }
                })
                .expect("command");
            answered += 1;
            last_frame = Instant::now();
        }
    }
    drain(&states);

    estop
        .publish(|r, stamp| {
            *r = EstopRequest::new(true, EstopSource::Command, "test");
            r.stamp = stamp;
        })
        .expect("e-stop request");
    let t = Instant::now();
    loop {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "no state shows the e-stop while the car waits for the trainer"
        );
        if drain(&states).iter().any(|s| s.estop != 0) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    stop(child);
}

#[test]
fn after_kill_9_a_restart_reconnects_and_cleans_up() {
    let car = TestCar::new("restart");
    let bus = car.bus("test-observer");
    let frames = bus
        .subscriber_with_buffer::<CameraFrame>(64)
        .expect("frames");
    let waitset = bus.waitset().expect("waitset");
    let _g = waitset
        .attach_notification(frames.listener())
        .expect("attach");

    let receive_some = |what: &str| {
        let mut got = Vec::new();
        let start = Instant::now();
        while got.len() < 5 {
            assert!(
                start.elapsed() < Duration::from_secs(20),
                "no frames {what}"
            );
            wait(&waitset, Duration::from_millis(100)).expect("wait");
            got.extend(drain_frames(&frames));
        }
        got
    };

    let mut first = sensors(&car, &["--time-scale", "5"]);
    receive_some("from the first process");
    let pid = first.pid().expect("running") as i32;
    first.kill().expect("kill -9");
    std::thread::sleep(Duration::from_millis(300));
    drain_frames(&frames);
    let stale = nodes().expect("nodes");
    assert!(
        stale.iter().any(|n| n.pid == Some(pid) && !n.alive),
        "the killed process left a dead node: {stale:?}"
    );

    let second = sensors(&car, &["--time-scale", "5"]);
    let again = receive_some("after the restart");
    assert_eq!(again[0].seq, 0, "the new process starts its stream afresh");
    let after = nodes().expect("nodes");
    assert!(
        !after.iter().any(|n| n.pid == Some(pid)),
        "the dead node's resources were not cleaned: {after:?}"
    );
    stop(second);
}

fn run_expecting_failure(args: &[&str]) -> String {
    let out = Process::new(bin("fastrlap-sensors"))
        .args(args)
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!err.contains("panicked"), "{err}");
    err
}

#[test]
fn bad_input_is_refused_clearly() {
    let track = root().join("tracks/indoor-c.toml");
    let track = track.to_str().unwrap();
    let dir = tempfile::tempdir().expect("temp dir");

    let bad = dir.path().join("bad.toml");
    std::fs::write(
        &bad,
        "[cars.sim]\nbackend = \"sim\"\nmax_speed = \"fast\"\n",
    )
    .unwrap();
    let err = run_expecting_failure(&["--config", bad.to_str().unwrap(), "--track", track]);
    assert!(
        err.contains("bad.toml") && err.contains("max_speed"),
        "{err}"
    );

    let unknown = dir.path().join("unknown.toml");
    std::fs::write(&unknown, "[cars.sim]\nbackend = \"sim\"\nturbo = true\n").unwrap();
    let err = run_expecting_failure(&["--config", unknown.to_str().unwrap(), "--track", track]);
    assert!(err.contains("unknown field `turbo`"), "{err}");

    let config = root().join("config/fastrlap.toml");
    let err = run_expecting_failure(&[
        "--config",
        config.to_str().unwrap(),
        "--car",
        "nope",
        "--track",
        track,
    ]);
    assert!(
        err.contains("unknown car \"nope\"") && err.contains("\"sim\""),
        "{err}"
    );

    let err = run_expecting_failure(&[
        "--config",
        config.to_str().unwrap(),
        "--track",
        "/nonexistent.toml",
    ]);
    assert!(
        err.contains("/nonexistent.toml: cannot read track file"),
        "{err}"
    );

    let err = run_expecting_failure(&["--config", "/nonexistent/fastrlap.toml", "--track", track]);
    assert!(
        err.contains("cannot read config /nonexistent/fastrlap.toml"),
        "{err}"
    );
}
