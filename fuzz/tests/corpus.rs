//! The fuzz corpus in the repository: `fuzz/seeds/TARGET/` holds the project's own valid
//! inputs, made here by the project's own encoders and files, and each must be accepted
//! by its target; `fuzz/regressions/TARGET/` the inputs that once crashed it (each also a
//! unit test in the crate that was fixed) and `fuzz/corpus/TARGET/` what the fuzzers kept
//! on this machine (not in the repository), all replayed here without libFuzzer.

use std::path::{Path, PathBuf};

use fastrlap_core::messages::{FEATURE_DIM, PROPRIO_DIM, VehicleState};
use fastrlap_core::recording::{McapLog, StateRecord};
use fastrlap_fuzz::{TARGETS, TEST_SECRET};
use fastrlap_link::framed::FrameWriter;
use fastrlap_link::signing::{ActorSigner, hex};
use fastrlap_link::wire::{
    self, Ack, CarStatus, EstopOrder, Kind, StepBatch, TelemetryBatch, TrainerStatus, WireStep,
    WireTelemetry,
};

fn fuzz_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn root() -> PathBuf {
    fuzz_dir().join("..")
}

fn file(path: impl AsRef<Path>) -> Vec<u8> {
    let path = root().join(path);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn vesc() -> Vec<(&'static str, Vec<u8>)> {
    use fastrlap_vesc::packet::frame;
    use fastrlap_vesc::protocol::{FwVersion, ImuData, Request, VALUES_MASK, Values, firmware};
    let replies = [
        firmware::fw_version(&FwVersion {
            major: 5,
            minor: 3,
            hw_name: "60".into(),
        }),
        firmware::values(
            &Values {
                erpm: -1200.0,
                v_in: 11.6,
                tachometer: 4242,
                fault: 0,
            },
            VALUES_MASK,
        )
        .unwrap(),
        firmware::imu(
            &ImuData {
                rpy: [0.01, -0.02, 1.5],
                accel_g: [0.1, 0.0, 1.0],
                gyro_dps: [3.0, -2.0, 45.0],
            },
            fastrlap_vesc::protocol::IMU_MASK,
        ),
    ];
    let requests = [
        Request::FwVersion,
        Request::GetValues(VALUES_MASK),
        Request::SetRpm(-3000),
        Request::SetServoPos(0.62),
        Request::SetCurrentBrake(4.5),
        Request::Alive,
    ];
    let stream = |payloads: &[Vec<u8>]| payloads.iter().flat_map(|p| frame(p)).collect();
    let requests: Vec<Vec<u8>> = requests.iter().map(Request::payload).collect();
    vec![
        ("replies", stream(&replies)),
        ("requests", stream(&requests)),
    ]
}

fn um7() -> Vec<(&'static str, Vec<u8>)> {
    use fastrlap_imu::um7::{ACCEL_PROC_X, GYRO_PROC_X, encode, floats};
    let mut separate = encode(GYRO_PROC_X, &floats(&[1.0, -2.0, 30.0]));
    separate.extend(encode(ACCEL_PROC_X, &floats(&[0.01, 0.02, -1.0])));
    let batch = encode(
        GYRO_PROC_X,
        &floats(&[1.0, -2.0, 30.0, 12.5, 0.01, 0.02, -1.0]),
    );
    vec![("separate", separate), ("batch", batch)]
}

fn nmea() -> Vec<(&'static str, Vec<u8>)> {
    use fastrlap_gps::nmea::{gga, rmc};
    let lines = gga(37.8719, -122.2585, 52.3, 11, 45296.25)
        + &rmc(37.8719, -122.2585, 3.2, 271.5, 45296.25);
    vec![("gga-rmc", lines.into_bytes())]
}

fn ubx() -> Vec<(&'static str, Vec<u8>)> {
    use fastrlap_gps::Fix;
    use fastrlap_gps::ubx::{NAV, NAV_PVT, frame, nav_pvt_payload};
    let fix = Fix {
        lat: 37.8719,
        lon: -122.2585,
        alt: 52.3,
        valid: true,
        satellites: 14,
        h_acc: Some(0.015),
        vel_ne: Some([1.5, -0.25]),
    };
    vec![(
        "nav-pvt",
        frame(NAV, NAV_PVT, &nav_pvt_payload(&fix, 345_600_000)),
    )]
}

fn joystick() -> Vec<(&'static str, Vec<u8>)> {
    use fastrlap_joystick::JsEvent;
    let events = [
        JsEvent::axis(10, 0, -32767),
        JsEvent::axis(20, 4, 12000),
        JsEvent::button(30, 0, true),
        JsEvent::button(40, 0, false),
        JsEvent::button(50, 5, true),
    ];
    vec![("events", events.iter().flat_map(|e| e.to_bytes()).collect())]
}

fn steps(first: u64, count: u64) -> StepBatch {
    StepBatch {
        car: "car0".into(),
        lost_before: 0,
        steps: (first..first + count)
            .map(|step| WireStep {
                step,
                episode: 1,
                frame_seq: step + 3,
                capture_ns: 1_000_000 * step,
                sensor_time_ns: 1_000_000 * step + 500,
                actor_version: 2,
                features: (0..FEATURE_DIM).map(|i| (i % 17) as f32 * 0.125).collect(),
                proprio: (0..PROPRIO_DIM).map(|i| i as f32 * -0.5).collect(),
                action: [1.5, -0.25],
                reward: 0.75,
                flags: 0,
                checkpoint: 3,
            })
            .collect(),
    }
}

fn signer(dir: &Path) -> ActorSigner {
    let path = dir.join("test.key");
    std::fs::write(&path, hex(&TEST_SECRET)).unwrap();
    ActorSigner::load(&path).unwrap()
}

fn wire() -> Vec<(&'static str, Vec<u8>)> {
    let dir = tempfile::tempdir().unwrap();
    let telemetry = TelemetryBatch {
        car: "car0".into(),
        events: vec![WireTelemetry {
            capture_ns: 5,
            sensor_time_ns: 6,
            kind: 1,
            index: 2,
            value: 0.5,
            text: "collision".into(),
        }],
    };
    let status = TrainerStatus {
        updates: 120,
        actor_version: 3,
        refused: 1,
        cars: vec![CarStatus {
            car: "car0".into(),
            steps: 400,
            through: Some(399),
            caught_up: true,
            duplicates: 2,
            lost: 0,
            bytes: 1 << 20,
        }],
    };
    let estop = EstopOrder {
        car: "car0".into(),
        latch: true,
        issued_unix_ms: 1_800_000_000_000,
        why: "operator".into(),
        signature: vec![0; 64],
    };
    let actor = signer(dir.path()).release("car0", 4, &file("models/encoder.onnx")[..4096]);
    let ack = Ack {
        car: "car0".into(),
        through: 399,
    };
    vec![
        ("steps", wire::encode(Kind::Steps, &steps(10, 2), false)),
        ("steps-lz4", wire::encode(Kind::Steps, &steps(10, 2), true)),
        ("telemetry", wire::encode(Kind::Telemetry, &telemetry, true)),
        ("ack", wire::encode(Kind::Ack, &ack, false)),
        ("status", wire::encode(Kind::Status, &status, false)),
        ("actor", wire::encode(Kind::Actor, &actor, true)),
        ("estop", wire::encode(Kind::Estop, &estop, false)),
    ]
}

fn spool() -> Vec<(&'static str, Vec<u8>)> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("spool");
    let mut writer = FrameWriter::open(&path).unwrap();
    for (first, compress) in [(0, true), (3, false)] {
        let batch = steps(first, 3);
        let (a, b) = batch.range();
        writer
            .append(a, b, &wire::encode(Kind::Steps, &batch, compress))
            .unwrap();
    }
    drop(writer);
    vec![("two-batches", std::fs::read(&path).unwrap())]
}

fn tracks() -> Vec<(&'static str, Vec<u8>)> {
    ["indoor-b", "indoor-c", "outdoor-d", "sim-f"]
        .into_iter()
        .map(|name| (name, file(format!("tracks/{name}.toml"))))
        .collect()
}

fn recording() -> Vec<(&'static str, Vec<u8>)> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("demo.mcap");
    let log = McapLog::create(&path, "car0").unwrap();
    let rgb: Vec<u8> = (0..8 * 6 * 3).map(|i| (i * 5 % 256) as u8).collect();
    for seq in 0..3u64 {
        log.camera(seq * 100_000_000, 8, 6, &rgb);
        let state = VehicleState::default();
        let mut record = StateRecord::from(&state);
        record.seq = seq;
        record.capture_ns = seq * 100_000_000 + 1;
        log.state(record);
    }
    log.close().unwrap();
    vec![("three-steps", std::fs::read(&path).unwrap())]
}

fn camera() -> Vec<(&'static str, Vec<u8>)> {
    let (width, height) = (64u16, 48u16);
    let header = |format: u8| vec![format, (width / 2 - 1) as u8, (height - 1) as u8];
    let pixels = usize::from(width) * usize::from(height);
    let rgb: Vec<u8> = (0..pixels * 3).map(|i| (i * 7 % 251) as u8).collect();
    let mut jpeg = Vec::new();
    jpeg_encoder::Encoder::new(&mut jpeg, 90)
        .encode(&rgb, width, height, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    let yuyv: Vec<u8> = (0..pixels * 2).map(|i| (i * 3 % 256) as u8).collect();
    let bgrx: Vec<u8> = (0..pixels * 4).map(|i| (i * 11 % 256) as u8).collect();
    vec![
        ("mjpeg", [header(0), jpeg].concat()),
        ("yuyv", [header(1), yuyv].concat()),
        ("bgrx", [header(2), bgrx].concat()),
    ]
}

fn seeds(target: &str) -> Vec<(&'static str, Vec<u8>)> {
    match target {
        "vesc" => vesc(),
        "um7" => um7(),
        "nmea" => nmea(),
        "ubx" => ubx(),
        "joystick" => joystick(),
        "wire" => wire(),
        "spool" => spool(),
        "track" => tracks(),
        "config" => vec![("fastrlap", file("config/fastrlap.toml"))],
        "recording" => recording(),
        "models" => vec![("encoder", file("models/encoder.onnx"))],
        "camera" => camera(),
        other => panic!("no seeds for target {other}"),
    }
}

fn inputs(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = match std::fs::read_dir(dir) {
        Ok(entries) => entries.map(|e| e.unwrap().path()).collect(),
        Err(_) => Vec::new(),
    };
    files.sort();
    files
}

/// Writes the seeds anew; fails (once) where one changed, so that the corpus in the
/// repository is always what the project's encoders make today.
#[test]
fn the_seeds_are_the_projects_own_inputs_and_each_is_accepted() {
    let mut changed = Vec::new();
    for (target, run) in TARGETS {
        let dir = fuzz_dir().join("seeds").join(target);
        std::fs::create_dir_all(&dir).unwrap();
        let made = seeds(target);
        for (name, bytes) in &made {
            assert!(run(bytes) > 0, "target {target} refuses its seed {name}");
            let path = dir.join(name);
            if std::fs::read(&path).ok().as_ref() != Some(bytes) {
                std::fs::write(&path, bytes).unwrap();
                changed.push(path.display().to_string());
            }
        }
        for path in inputs(&dir) {
            let name = path.file_name().unwrap().to_string_lossy().to_string();
            if !made.iter().any(|(n, _)| *n == name) {
                std::fs::remove_file(&path).unwrap();
                changed.push(format!("{} (removed)", path.display()));
            }
        }
    }
    assert!(
        changed.is_empty(),
        "seeds rewritten (commit them): {}",
        changed.join(", ")
    );
}

#[test]
fn every_input_the_fuzzers_kept_is_replayed_without_a_panic() {
    let mut replayed = 0;
    for (target, run) in TARGETS {
        for sub in ["seeds", "regressions", "corpus"] {
            for path in inputs(&fuzz_dir().join(sub).join(target)) {
                let bytes = match std::fs::read(&path) {
                    Ok(bytes) => bytes,
                    // A fuzzer running here replaces its corpus's inputs with smaller ones.
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                    Err(e) => panic!("{}: {e}", path.display()),
                };
                run(&bytes);
                replayed += 1;
            }
        }
    }
    assert!(replayed >= TARGETS.len(), "{replayed} inputs replayed");
}

#[test]
fn every_target_has_its_cargo_fuzz_binary() {
    let manifest = std::fs::read_to_string(fuzz_dir().join("Cargo.toml")).unwrap();
    for (target, _) in TARGETS {
        let source = fuzz_dir().join(format!("fuzz_targets/{target}.rs"));
        let text = std::fs::read_to_string(&source)
            .unwrap_or_else(|e| panic!("{}: {e}", source.display()));
        assert!(text.contains(&format!("fastrlap_fuzz::{target}(data)")));
        assert!(manifest.contains(&format!("name = \"{target}\"")));
    }
}
