//! The 10 Hz loop with real processes: sensors (simulator), encoder and controller.

use std::path::Path;
use std::time::{Duration, Instant};

use fastrlap_controller::ControllerArgs;
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::messages::{
    Command, DriveMode, MODEL_PATH, ModelUpdate, StepRecord, TelemetryEvent, TelemetryKind,
    step_flags,
};
use fastrlap_e2e::{
    OUTDOOR_D_CHECKPOINTS, TestCar, box_track, collect_until, root, stop, track, wait_for_consumers,
};
use fastrlap_encoder::EncoderArgs;
use fastrlap_sensors::SensorsArgs;

fn json(text: &str) -> serde_json::Value {
    serde_json::from_str(text.trim()).expect("one JSON object")
}

fn num(v: &serde_json::Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("{key} in {v}"))
}

#[test]
fn thirty_seconds_at_ten_hertz_every_frame_answered() {
    let car = TestCar::new("loop");
    let r = car.run_goal_seeking("0.5");
    let out = r.to_string();
    let frames = num(&r, "frames");
    assert!((frames - 301.0).abs() <= 2.0, "{frames} frames in 30 s");
    assert_eq!(num(&r, "frames_dropped"), 0.0, "no sequence gaps");
    let answered = num(&r, "commands") - num(&r, "stop_commands");
    assert!(
        answered >= frames - 1.0,
        "{answered} commands for {frames} frames"
    );
    assert!(num(&r, "distance_m") > 20.0, "the actor drove: {out}");
    assert!(num(&r, "frame_to_command_p50_us") > 0.0);
}

#[test]
fn the_goal_seeking_actor_completes_a_lap_on_outdoor_d() {
    let car = TestCar::new("lap");
    let actor = car.goal_seeking_actor(-0.35, 3.0, 1);
    let demo = car.path("demo");
    car.fastrlap(
        &["demo"],
        &[
            "--track",
            &track("outdoor-d"),
            "--out",
            demo.to_str().unwrap(),
        ],
    );
    let cp = car.path("cp.toml");
    let mcap = demo.join("demo.mcap");
    car.fastrlap(
        &["checkpoints"],
        &[
            "--demo",
            mcap.to_str().unwrap(),
            "--spacing",
            "10",
            "--out",
            cp.to_str().unwrap(),
        ],
    );
    let out = car.fastrlap(
        &["run"],
        &[
            "--track",
            &track("outdoor-d"),
            "--checkpoints",
            cp.to_str().unwrap(),
            "--actor",
            actor.to_str().unwrap(),
            "--minutes",
            "1.5",
            "--lockstep",
            "--json",
        ],
    );
    let r = json(&out);
    let laps = r["lap_times_s"].as_array().expect("lap_times_s");
    assert!(!laps.is_empty(), "no lap: {out}");
    assert!(
        num(&r, "checkpoint_laps") >= 1.0,
        "the controller counted no lap: {out}"
    );
}

/// Runs the stack in lockstep on `track_file` for `seconds` and returns telemetry and steps.
fn lockstep(
    car: &TestCar,
    track_file: &str,
    actor: &str,
    cp: &str,
    seconds: f64,
) -> (Vec<TelemetryEvent>, Vec<StepRecord>) {
    let bus = car.bus("test-watch");
    let telemetry = bus.subscriber_with_buffer::<TelemetryEvent>(256).unwrap();
    let steps = bus.subscriber_with_buffer::<StepRecord>(256).unwrap();
    let encoder = car.spawn(&EncoderArgs {
        lockstep: true,
        ..car.encoder()
    });
    let controller = car.spawn(&ControllerArgs {
        lockstep: true,
        ..car.controller(Path::new(actor), Path::new(cp))
    });
    let start = Instant::now();
    wait_for_consumers(&bus, Duration::from_secs(30));
    let mut sensors = car.spawn(&SensorsArgs {
        lockstep: true,
        duration: Some(seconds),
        ..car.sensors(track_file)
    });
    let (mut events, mut records) = (Vec::new(), Vec::new());
    let waitset = bus.waitset().unwrap();
    let _g = (
        waitset.attach_notification(telemetry.listener()).unwrap(),
        waitset.attach_notification(steps.listener()).unwrap(),
    );
    loop {
        fastrlap_core::bus::wait(&waitset, Duration::from_millis(50)).unwrap();
        telemetry.clear_events().unwrap();
        steps.clear_events().unwrap();
        while let Some(s) = telemetry.receive().unwrap() {
            events.push(*s.payload());
        }
        while let Some(s) = steps.receive().unwrap() {
            records.push(*s.payload());
        }
        if let Some(status) = sensors.try_wait().unwrap() {
            assert!(status.success());
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "lockstep run too slow"
        );
    }
    stop(controller, "controller");
    stop(encoder, "encoder");
    (events, records)
}

fn modes(events: &[TelemetryEvent]) -> Vec<(TelemetryKind, i64)> {
    events
        .iter()
        .filter(|e| e.text() != "ground truth")
        .filter_map(|e| e.telemetry_kind().map(|k| (k, e.index)))
        .filter(|(k, _)| matches!(k, TelemetryKind::ModeChange | TelemetryKind::Collision))
        .collect()
}

#[test]
fn driving_into_a_wall_collides_recovers_and_practises_again() {
    let car = TestCar::new("wall");
    // The goal is straight through the wall 4 m ahead: full throttle, no steering.
    let track = box_track(car.dir.path(), 4.0, 3.0, "");
    let actor = car.goal_seeking_actor(0.5, 0.0, 1);
    let cp = car.checkpoints(&[[0.0, 0.0], [20.0, 0.0]]);
    let (events, steps) = lockstep(
        &car,
        track.to_str().unwrap(),
        actor.to_str().unwrap(),
        cp.to_str().unwrap(),
        12.0,
    );
    let seq = modes(&events);
    let collision = seq
        .iter()
        .position(|(k, _)| *k == TelemetryKind::Collision)
        .expect("a collision was detected");
    let recover = seq[collision..]
        .iter()
        .position(|m| *m == (TelemetryKind::ModeChange, DriveMode::Recover as i64))
        .expect("recovery followed the collision");
    assert!(
        seq[collision + recover..]
            .contains(&(TelemetryKind::ModeChange, DriveMode::Practice as i64)),
        "practice resumed after recovering: {seq:?}"
    );
    let hit = steps
        .iter()
        .find(|r| r.flags & step_flags::COLLISION != 0)
        .expect("a collision step");
    assert!(
        hit.flags & step_flags::TERMINAL != 0 && hit.reward < -4.0,
        "penalised: {}",
        hit.reward
    );
    assert!(steps.iter().any(|r| r.flags & step_flags::RECOVERING != 0));
    let restart = steps
        .iter()
        .filter(|r| r.flags & step_flags::EPISODE_START != 0)
        .count();
    assert!(restart >= 2, "a new episode after the recovery");
}

#[test]
fn a_pinned_car_is_stuck_and_recovers() {
    let car = TestCar::new("stuck");
    // Glue under the start: the wheels spin, the car barely moves, nothing is hit.
    let glue = "[[surfaces]]\nname = \"glue\"\nfriction = 0.02\ndrag = 3.0\ncolor = [40, 40, 40]\npoints = [[-3.0, -2.0], [3.0, -2.0], [3.0, 2.0], [-3.0, 2.0]]\n";
    let track = box_track(car.dir.path(), 8.0, 5.0, glue);
    let actor = car.goal_seeking_actor(0.0, 0.0, 1);
    let cp = car.checkpoints(&[[0.0, 0.0], [6.0, 0.0]]);
    let (events, steps) = lockstep(
        &car,
        track.to_str().unwrap(),
        actor.to_str().unwrap(),
        cp.to_str().unwrap(),
        8.0,
    );
    let seq = modes(&events);
    assert!(
        !seq.iter().any(|(k, _)| *k == TelemetryKind::Collision),
        "no collision: {seq:?}"
    );
    assert!(
        seq.contains(&(TelemetryKind::ModeChange, DriveMode::Recover as i64)),
        "{seq:?}"
    );
    let stuck = steps
        .iter()
        .find(|r| r.flags & step_flags::STUCK != 0)
        .expect("a stuck step");
    assert!(stuck.flags & step_flags::TRUNCATED != 0);
    assert!(
        (stuck.sensor_time_ns as f64 * 1e-9) >= 3.0,
        "stuck only after 3 s"
    );
}

#[test]
fn killing_the_encoder_stops_the_car_and_a_restart_resumes() {
    let car = TestCar::new("kill");
    let actor = car.goal_seeking_actor(-0.5, 2.0, 1);
    let cp = car.checkpoints(&OUTDOOR_D_CHECKPOINTS[..5]);
    let bus = car.bus("test-watch");
    let commands = bus.subscriber_with_buffer::<Command>(256).unwrap();
    let mut encoder = car.spawn(&car.encoder());
    let controller = car.spawn(&car.controller(&actor, &cp));
    let sensors = car.spawn(&car.sensors(&track("outdoor-d")));
    let mut seen = Vec::new();
    collect_until(
        &bus,
        &commands,
        &mut seen,
        Duration::from_secs(60),
        "practice commands",
        |c| {
            c.iter()
                .filter(|c| c.drive_mode() == Some(DriveMode::Practice))
                .count()
                > 20
        },
    );
    encoder.kill().expect("kill -9 the encoder");
    let killed = monotonic_ns();
    let before = seen.len();
    collect_until(
        &bus,
        &commands,
        &mut seen,
        Duration::from_secs(10),
        "a stop",
        |c| {
            c[before..]
                .iter()
                .any(|c| c.drive_mode() == Some(DriveMode::Stop))
        },
    );
    let last_practice = seen[..]
        .iter()
        .rfind(|c| c.drive_mode() == Some(DriveMode::Practice))
        .unwrap();
    let first_stop = seen[before..]
        .iter()
        .find(|c| c.drive_mode() == Some(DriveMode::Stop))
        .unwrap();
    let after_features =
        (first_stop.stamp.capture_ns - last_practice.answers.capture_ns) as f64 / 1e6;
    let after_kill = (first_stop.stamp.capture_ns.saturating_sub(killed)) as f64 / 1e6;
    eprintln!(
        "stop {after_kill:.0} ms after the kill, {after_features:.0} ms after the last features"
    );
    // The watchdog fires 200 ms after the newest features; some slack for a busy machine.
    assert!(
        after_features <= 260.0,
        "stop came {after_features:.0} ms after the last features"
    );
    assert!(
        after_kill <= 260.0,
        "stop came {after_kill:.0} ms after the kill"
    );

    let encoder = car.spawn(&car.encoder());
    let resumed_from = seen.len();
    collect_until(
        &bus,
        &commands,
        &mut seen,
        Duration::from_secs(30),
        "practice after the restart",
        |c| {
            c[resumed_from..]
                .iter()
                .filter(|c| c.drive_mode() == Some(DriveMode::Practice))
                .count()
                > 5
        },
    );
    stop(sensors, "sensors");
    stop(controller, "controller");
    stop(encoder, "encoder");
}

#[test]
fn the_controller_refuses_a_bad_actor_and_keeps_driving() {
    let car = TestCar::new("swap");
    let actor = car.goal_seeking_actor(-0.5, 2.0, 1);
    let next = car.goal_seeking_actor(-0.4, 2.0, 2);
    let junk = car.path("junk.onnx");
    std::fs::write(&junk, b"not a model").unwrap();
    let cp = car.checkpoints(&OUTDOOR_D_CHECKPOINTS[..5]);
    let bus = car.bus("test-swap");
    let telemetry = bus.subscriber_with_buffer::<TelemetryEvent>(256).unwrap();
    let mut models = bus.publisher::<ModelUpdate>().unwrap();
    let encoder = car.spawn(&car.encoder());
    let controller = car.spawn(&car.controller(&actor, &cp));
    let sensors = car.spawn(&SensorsArgs {
        time_scale: 3.0,
        ..car.sensors(&track("outdoor-d"))
    });
    let mut announce = |path: &std::path::Path, sha: [u8; 32], version: u64| {
        models
            .publish(|m, stamp| {
                m.stamp = stamp;
                m.version = version;
                m.sha256 = sha;
                let p = path.to_str().unwrap().as_bytes();
                m.path[..p.len()].copy_from_slice(p);
                m.path_len = p.len().min(MODEL_PATH) as u32;
            })
            .unwrap();
    };
    let sha = |p: &std::path::Path| {
        let hex = fastrlap_onnx::sha256_hex(&std::fs::read(p).unwrap());
        let mut out = [0u8; 32];
        for (i, b) in out.iter_mut().enumerate() {
            *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).unwrap();
        }
        out
    };
    let mut seen = Vec::new();
    collect_until(
        &bus,
        &telemetry,
        &mut seen,
        Duration::from_secs(60),
        "driving",
        |t| {
            t.iter().any(|e| {
                e.telemetry_kind() == Some(TelemetryKind::ModeChange)
                    && e.index == DriveMode::Practice as i64
            })
        },
    );
    announce(&junk, sha(&junk), 9);
    // The right file with the wrong hash (as if altered after it was checked).
    announce(&next, sha(&actor), 2);
    collect_until(
        &bus,
        &telemetry,
        &mut seen,
        Duration::from_secs(20),
        "two refusals",
        |t| {
            t.iter()
                .filter(|e| e.telemetry_kind() == Some(TelemetryKind::ModelRefused))
                .count()
                >= 2
        },
    );
    announce(&next, sha(&next), 2);
    collect_until(
        &bus,
        &telemetry,
        &mut seen,
        Duration::from_secs(20),
        "the good actor",
        |t| {
            t.iter()
                .any(|e| e.telemetry_kind() == Some(TelemetryKind::ModelLoaded) && e.index == 2)
        },
    );
    let refusals: Vec<String> = seen
        .iter()
        .filter(|e| e.telemetry_kind() == Some(TelemetryKind::ModelRefused))
        .map(|e| e.text().to_string())
        .collect();
    assert!(refusals[0].contains("junk.onnx"), "{refusals:?}");
    assert!(refusals[1].contains("SHA-256"), "{refusals:?}");
    stop(sensors, "sensors");
    stop(controller, "controller");
    stop(encoder, "encoder");
}

#[test]
fn services_refuse_bad_models_at_start() {
    let car = TestCar::new("bad");
    let actor = car.goal_seeking_actor(0.0, 1.0, 1);
    let cp = car.checkpoints(&[[0.0, 0.0], [5.0, 0.0]]);
    let cut = car.path("cut.onnx");
    let bytes = std::fs::read(&actor).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let run = |name: &str, extra: &[&str]| {
        let out = std::process::Command::new(fastrlap_e2e::bin(name))
            .args(car.args())
            .args(extra)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1), "{name} accepted a bad model");
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(!err.contains("panicked"), "{err}");
        err
    };
    // An actor where the encoder belongs, and a truncated file.
    let e = run("fastrlap-encoder", &["--model", actor.to_str().unwrap()]);
    assert!(
        e.contains("inputs are [") && e.contains("expected [frames"),
        "{e}"
    );
    let e = run("fastrlap-encoder", &["--model", cut.to_str().unwrap()]);
    assert!(e.contains("cut.onnx"), "{e}");
    // The encoder where the actor belongs, and not ONNX at all.
    let encoder = root().join("models/encoder.onnx");
    let e = run(
        "fastrlap-controller",
        &[
            "--actor",
            encoder.to_str().unwrap(),
            "--checkpoints",
            cp.to_str().unwrap(),
        ],
    );
    assert!(e.contains("expected [features"), "{e}");
    let e = run(
        "fastrlap-controller",
        &[
            "--actor",
            cp.to_str().unwrap(),
            "--checkpoints",
            cp.to_str().unwrap(),
        ],
    );
    assert!(e.contains("checkpoints.toml"), "{e}");
}
