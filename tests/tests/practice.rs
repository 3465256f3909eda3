//! `fastrlap practice` as a user runs it: every service a process of its own under the
//! supervisor, the trainer learning from the demo lap, laps driven and measured. Two
//! services are killed with SIGKILL on the way; they must come back and lose no step. A
//! second run practises beside it on the same machine, so both run under load, and each
//! one's recorded ground truth must hold every sample once, in order, and agree with its
//! metrics. The run beside serves the live view, where a Foxglove client watches its
//! camera, and is e-stopped and released on the way.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fastrlap_core::messages::{
    Command as CarCommand, DriveMode, SimTruth, StepRecord, TelemetryEvent, TelemetryKind,
};
use fastrlap_core::recording::Recording;
use fastrlap_e2e::{FoxgloveClient, Guarded, TestCar, bin, free_port, stored_steps, track};
use fastrlap_practice::laps::{LapCounter, TruthPoint};
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use serde_json::Value;

fn read_json(path: &Path) -> Option<Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// The pid of `service` as the supervisor last wrote it.
fn pid_of(out: &Path, service: &str) -> Option<i32> {
    read_json(&out.join("services.json"))?["services"][service]["pid"]
        .as_i64()
        .map(|p| p as i32)
}

/// Processes whose command line names this test's car.
fn processes_of(car: &str) -> Vec<String> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").expect("/proc").flatten() {
        if let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) {
            let cmdline = String::from_utf8_lossy(&cmdline).replace('\0', " ");
            if cmdline.contains(car) && cmdline.contains("fastrlap") {
                found.push(cmdline);
            }
        }
    }
    found
}

fn start_practice(car: &TestCar, out: &Path, minutes: &str, utd: &str, extra: &[&str]) -> Guarded {
    fastrlap_e2e::spawn(
        Command::new(bin("fastrlap"))
            .args([
                "practice",
                "--track",
                &track("indoor-c"),
                "--minutes",
                minutes,
            ])
            .args(["--utd", utd, "--start-training", "256"])
            .args(["--out", out.to_str().unwrap()])
            .args(car.args())
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null()),
    )
}

/// The recording's ground truth holds each sample once and in order, and the laps and
/// collisions counted from it are those of metrics.json.
fn check_truth_against_metrics(out: &Path, car: &str) -> Value {
    let rec = Recording::read(&out.join("practice.mcap"), Some(car), false).expect("practice.mcap");
    assert!(
        rec.truth.len() > 100,
        "{} ground-truth samples",
        rec.truth.len()
    );
    for w in rec.truth.windows(2) {
        if w[0].instance == w[1].instance {
            assert!(
                w[1].seq > w[0].seq && w[1].sim_time_s > w[0].sim_time_s,
                "{out:?}: ground truth repeats or goes back: {:?} then {:?}",
                (w[0].seq, w[0].sim_time_s),
                (w[1].seq, w[1].sim_time_s)
            );
        }
    }
    let mut counted = LapCounter::default();
    for t in &rec.truth {
        counted.observe(TruthPoint::from(t));
    }
    let m = read_json(&out.join("metrics.json")).expect("metrics.json");
    let laps = m["laps"].as_array().unwrap();
    let metric_laps: Vec<(f64, f64)> = laps
        .iter()
        .map(|l| (l["t_s"].as_f64().unwrap(), l["lap_s"].as_f64().unwrap()))
        .collect();
    let truth_laps: Vec<(f64, f64)> = counted.laps().iter().map(|l| (l.t_s, l.lap_s)).collect();
    assert_eq!(
        truth_laps, metric_laps,
        "{out:?}: metrics.json against practice.mcap"
    );
    assert_eq!(
        m["collisions_total"].as_u64().unwrap(),
        u64::from(counted.collisions_total()),
        "{out:?}: collisions"
    );
    m
}

/// What a person does beside a practising car: watches it in Foxglove, then hits the
/// e-stop and later releases it.
fn watch_and_estop(car: &str, config: &Path, out: &Path, live: &str) {
    let start = Instant::now();
    let driving = || {
        read_json(&out.join("services.json"))
            .is_some_and(|s| s["steps_published"].as_u64().unwrap_or(0) > 300)
    };
    while !driving() {
        assert!(
            start.elapsed() < Duration::from_secs(900),
            "the run beside did not start driving"
        );
        std::thread::sleep(Duration::from_millis(200));
    }

    // The live view: server info, the channels, and the camera as a 128x128 JPEG.
    let topic = |name: &str| format!("/fastrlap/{car}/{name}");
    let want: Vec<String> = [
        "camera/jpeg",
        "pose",
        "truth_pose",
        "state",
        "command",
        "mode",
        "telemetry",
        "laps",
        "trainer",
        "checkpoints",
    ]
    .iter()
    .map(|n| topic(n))
    .collect();
    let mut client = FoxgloveClient::connect(live, &want, Duration::from_secs(60));
    assert_eq!(client.server_info["op"], "serverInfo");
    assert_eq!(
        client.channel(&topic("camera/jpeg"))["schemaName"],
        "foxglove.CompressedImage"
    );
    client.subscribe(&topic("camera/jpeg"), 7);
    let payload = client.next_message(7, Duration::from_secs(30));
    let image = <foxglove::messages::CompressedImage as foxglove::Decode>::decode(&payload[..])
        .expect("a CompressedImage");
    assert_eq!(image.format, "jpeg");
    let jpeg = image.data.to_vec();
    let mut decoder = zune_jpeg::JpegDecoder::new(&jpeg);
    let pixels = decoder.decode().expect("a JPEG");
    let info = decoder.info().expect("JPEG header");
    assert_eq!((info.width, info.height), (128, 128));
    assert_eq!(pixels.len(), 128 * 128 * 3);
    drop(client);

    // The e-stop: within 100 ms every command is a stop, the car comes to rest, and no
    // practice step is recorded until the release.
    let bus = fastrlap_core::bus::Bus::open(car, "test-estop").expect("bus");
    let commands = bus
        .subscriber_with_buffer::<CarCommand>(256)
        .expect("commands");
    let steps = bus
        .subscriber_with_buffer::<StepRecord>(256)
        .expect("steps");
    let truth = bus.subscriber_with_buffer::<SimTruth>(256).expect("truth");
    let telemetry = bus
        .subscriber_with_buffer::<TelemetryEvent>(256)
        .expect("telemetry");
    // Latched from the trainer's side over the run's TLS link (the trainer's certificate
    // through its access control), released on the car's bus.
    let run_config = out.join("fastrlap.toml");
    let estop = |config: &Path, extra: &[&str]| {
        let out = Command::new(bin("fastrlap"))
            .args(["estop", "--car", car, "--config", config.to_str().unwrap()])
            .args(["--timeout-s", "30"])
            .args(extra)
            .output()
            .expect("fastrlap estop");
        assert!(
            out.status.success(),
            "fastrlap estop {extra:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    estop(&run_config, &["--remote"]);
    let mut seen_commands = Vec::new();
    let mut seen_steps = Vec::new();
    let mut seen_truth = Vec::new();
    let mut latched_ns = None;
    let until = Instant::now() + Duration::from_secs(3);
    while Instant::now() < until {
        while let Some(c) = commands.receive().unwrap() {
            seen_commands.push(*c.payload());
        }
        while let Some(s) = steps.receive().unwrap() {
            seen_steps.push(s.payload().stamp.capture_ns);
        }
        while let Some(t) = truth.receive().unwrap() {
            seen_truth.push(*t.payload());
        }
        while let Some(e) = telemetry.receive().unwrap() {
            if e.payload().telemetry_kind() == Some(TelemetryKind::EstopLatched) {
                latched_ns = Some(e.payload().stamp.capture_ns);
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let latched_ns = latched_ns.expect("no estop_latched telemetry");
    let after = latched_ns + 100_000_000;
    let late: Vec<_> = seen_commands
        .iter()
        .filter(|c| c.stamp.capture_ns > after)
        .collect();
    assert!(late.len() > 3, "{} commands while latched", late.len());
    assert!(
        late.iter().all(|c| c.drive_mode() == Some(DriveMode::Stop)),
        "a command drove while the e-stop was latched"
    );
    let last = seen_truth.last().expect("ground truth while latched");
    let speed = last.velocity[0].hypot(last.velocity[1]);
    assert!(speed < 0.05, "still at {speed:.2} m/s under the e-stop");
    assert!(
        seen_steps.iter().all(|&t| t <= after),
        "practice steps recorded while the e-stop was latched"
    );
    estop(config, &["--release"]);
}

/// The steps the run published, once each in the trainer's store (in arrival order: after
/// an uplink's restart, newer steps may land before the spooled ones it sends again; the
/// learner still gets them in order).
fn every_step_stored_once(out: &Path, car: &str) -> u64 {
    let state = read_json(&out.join("services.json")).expect("services.json");
    let published = state["steps_published"].as_u64().unwrap();
    let mut stored = stored_steps(&out.join("trainer"), car);
    assert_eq!(
        stored.len() as u64,
        published,
        "{car}: steps lost or duplicated"
    );
    stored.sort_unstable();
    assert!(
        stored.iter().enumerate().all(|(i, s)| *s == i as u64),
        "{car}: the trainer's steps are not 0..{published}, each once"
    );
    published
}

#[test]
fn practice_learns_to_lap_and_survives_killed_services() {
    let car = TestCar::new("practice");
    let out = car.path("run");
    let mut practice = start_practice(&car, &out, "6", "4", &[]);
    // A second run on the same machine, under its own name, over mutual TLS: load for both.
    let beside = TestCar::new("beside");
    let beside_out = beside.path("run");
    let live = format!("127.0.0.1:{}", free_port());
    let mut practice_beside =
        start_practice(&beside, &beside_out, "2", "1", &["--live", &live, "--tls"]);
    let person = {
        let (name, config, out, live) = (
            beside.name.clone(),
            beside.config.clone(),
            beside_out.clone(),
            live.clone(),
        );
        std::thread::spawn(move || watch_and_estop(&name, &config, &out, &live))
    };

    // Once the car drives, kill the encoder, then the uplink, each once.
    let start = Instant::now();
    let mut killed = Vec::new();
    for service in ["fastrlap-encoder", "fastrlap-uplink"] {
        loop {
            assert!(
                practice.try_wait().unwrap().is_none(),
                "practice ended before {service} was killed"
            );
            assert!(
                start.elapsed() < Duration::from_secs(600),
                "the car did not start driving"
            );
            let driving = read_json(&out.join("services.json")).is_some_and(|s| {
                s["steps_published"].as_u64().unwrap_or(0) > 300 * (killed.len() as u64 + 1)
            });
            if let (true, Some(pid)) = (driving, pid_of(&out, service)) {
                if killed.is_empty() {
                    // What a person checks on the car: every onboard service alive.
                    let status = Command::new(bin("fastrlap"))
                        .args(["status", "--car", &car.name, "--json"])
                        .output()
                        .expect("fastrlap status");
                    let json: Value = serde_json::from_slice(&status.stdout).expect("JSON");
                    assert!(status.status.success(), "{json}");
                    assert_eq!(json["all_alive"], true, "{json}");
                }
                kill(Pid::from_raw(pid), Signal::SIGKILL).expect("kill");
                killed.push(pid);
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    let status = loop {
        if let Some(s) = practice.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(1500),
            "practice did not end"
        );
        std::thread::sleep(Duration::from_millis(500));
    };
    assert!(status.success(), "fastrlap practice failed ({status})");
    let status_beside = practice_beside.wait().unwrap();
    assert!(
        status_beside.success(),
        "the run beside failed ({status_beside})"
    );
    if let Err(panic) = person.join() {
        std::panic::resume_unwind(panic);
    }
    let rec = Recording::read(&beside_out.join("practice.mcap"), Some(&beside.name), false)
        .expect("practice.mcap");
    for kind in ["estop_latched", "estop_released"] {
        assert!(
            rec.telemetry.iter().any(|t| t.kind == kind),
            "the recording holds no {kind}"
        );
    }

    // Every service ended with the runs.
    for c in [&car, &beside] {
        let leftover = processes_of(&c.name);
        assert!(leftover.is_empty(), "still running: {leftover:?}");
    }

    // The killed services came back, and the trainer has every step once.
    let state = read_json(&out.join("services.json")).expect("services.json");
    for service in ["fastrlap-encoder", "fastrlap-uplink"] {
        assert_eq!(state["services"][service]["restarts"], 1, "{state}");
    }
    let published = every_step_stored_once(&out, &car.name);
    assert!(published > 3000, "{published} steps in 6 minutes");
    // Over TLS as well.
    let beside_published = every_step_stored_once(&beside_out, &beside.name);
    assert!(
        beside_published > 500,
        "{beside_published} steps in 2 minutes"
    );

    // The metrics are complete and agree with the recordings' ground truth.
    check_truth_against_metrics(&beside_out, &beside.name);
    let m = check_truth_against_metrics(&out, &car.name);
    for key in [
        "demo_lap_s",
        "expert_lap_s",
        "t2f_s",
        "best_lap_s",
        "median_last5_s",
        "collisions_total",
        "collisions_median_last5",
        "laps",
    ] {
        assert!(m.get(key).is_some(), "metrics.json lacks {key}: {m}");
    }
    let laps = m["laps"].as_array().unwrap();
    assert!(!laps.is_empty(), "no lap in 6 minutes of practice: {m}");
    let metric_laps: Vec<f64> = laps.iter().map(|l| l["lap_s"].as_f64().unwrap()).collect();
    let best = metric_laps.iter().copied().fold(f64::INFINITY, f64::min);
    assert_eq!(m["best_lap_s"].as_f64().unwrap(), best);
    assert_eq!(
        m["t2f_s"].as_f64().unwrap(),
        laps[0]["t_s"].as_f64().unwrap()
    );
    for picture in ["laps.png", "paths.png"] {
        assert!(
            std::fs::metadata(out.join(picture)).is_ok_and(|f| f.len() > 1000),
            "{picture} missing"
        );
    }
}
