//! The car's aarch64 build, cross-built by `scripts/build-car.sh --target aarch64` (which
//! scripts/test.sh runs), on this x86-64 machine under qemu-user: the sensors (simulator),
//! encoder and controller, each started under `qemu-aarch64-static` (it does not follow
//! execve into other aarch64 binaries), drive in lockstep on the aarch64 ONNX Runtime 1.20.1
//! over one bus with this process. The encoder's features equal those of the x86-64 build for
//! the same frames. Emulation is slow; nothing here measures speed.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fastrlap_controller::ControllerArgs;
use fastrlap_core::bus::wait;
use fastrlap_core::config::Config;
use fastrlap_core::launch::{CarArgs, ServiceArgs};
use fastrlap_core::messages::{CameraFrame, Command as DriveCommand, FEATURE_DIM, Features, Stamp};
use fastrlap_e2e::{
    Guarded, OUTDOOR_D_CHECKPOINTS, TestCar, bin, root, stop, track, wait_for_consumers,
};
use fastrlap_encoder::EncoderArgs;
use fastrlap_practice::frames::FrameStack;
use fastrlap_sensors::SensorsArgs;

const TRIPLE: &str = "aarch64-unknown-linux-gnu";
/// At least this many frames go round the loop.
const FRAMES: usize = 100;

/// The aarch64 build of `name`, in the test profile's folder for that target.
fn aarch64_bin(name: &str) -> PathBuf {
    let profile_dir = bin("fastrlap").parent().unwrap().to_path_buf();
    let profile = profile_dir.file_name().unwrap();
    let path = profile_dir
        .parent()
        .unwrap()
        .join(TRIPLE)
        .join(profile)
        .join(name);
    assert!(
        path.is_file(),
        "{} missing: run scripts/build-car.sh --target aarch64 --profile {} (scripts/test.sh does)",
        path.display(),
        profile.to_string_lossy()
    );
    path
}

/// Starts an aarch64 service under qemu-user.
fn spawn_emulated<A: ServiceArgs>(args: &A) -> Guarded {
    fastrlap_e2e::spawn(
        Command::new("qemu-aarch64-static")
            .args(["-L", "/usr/aarch64-linux-gnu"])
            .arg(aarch64_bin(A::BINARY))
            .args(args.to_args())
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null()),
    )
}

/// The car's config with the library `library` in place of the x86-64 one.
fn config_with_library(car: &TestCar, library: &Path, file: &str) -> PathBuf {
    assert!(
        library.is_file(),
        "{} missing: run scripts/setup-packaging.sh --target aarch64 and scripts/setup.sh",
        library.display()
    );
    let text = std::fs::read_to_string(&car.config).unwrap();
    let text = text
        .lines()
        .map(|l| match l.starts_with("library = ") {
            true => format!("library = {library:?}"),
            false => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n");
    let path = car.path(file);
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn the_aarch64_services_drive_under_emulation_with_the_features_of_x86_64() {
    let car = TestCar::new("arm");
    let arm_config = config_with_library(
        &car,
        &root().join(".ort/aarch64/libonnxruntime.so.1.20.1"),
        "aarch64.toml",
    );
    let actor = car.goal_seeking_actor(-0.35, 3.0, 1);
    let cp = car.checkpoints(&OUTDOOR_D_CHECKPOINTS);

    let bus = car.bus("test-watch");
    let frames = bus.subscriber_with_buffer::<CameraFrame>(64).unwrap();
    let features = bus.subscriber_with_buffer::<Features>(64).unwrap();
    let commands = bus.subscriber_with_buffer::<DriveCommand>(64).unwrap();
    let arm = CarArgs::new(Some(arm_config), &car.name);
    let encoder = spawn_emulated(&EncoderArgs {
        target: arm.clone(),
        lockstep: true,
        ..car.encoder()
    });
    let controller = spawn_emulated(&ControllerArgs {
        target: arm.clone(),
        lockstep: true,
        ..car.controller(&actor, &cp)
    });
    wait_for_consumers(&bus, Duration::from_secs(300));
    let start = Instant::now();
    let sensors = spawn_emulated(&SensorsArgs {
        target: arm,
        lockstep: true,
        ..car.sensors(&track("outdoor-d"))
    });

    let (mut seen_frames, mut seen_features, mut answers) = (Vec::new(), Vec::new(), Vec::new());
    let waitset = bus.waitset().unwrap();
    let _g = (
        waitset.attach_notification(frames.listener()).unwrap(),
        waitset.attach_notification(features.listener()).unwrap(),
        waitset.attach_notification(commands.listener()).unwrap(),
    );
    let answered = |frames: &[(Stamp, Vec<u8>)], answers: &[Stamp]| {
        frames.iter().filter(|(s, _)| answers.contains(s)).count()
    };
    while seen_features.len() < FRAMES + 1 || answered(&seen_frames, &answers) < FRAMES {
        wait(&waitset, Duration::from_millis(100)).unwrap();
        frames.clear_events().unwrap();
        features.clear_events().unwrap();
        commands.clear_events().unwrap();
        while let Some(s) = frames.receive().unwrap() {
            let f = s.payload();
            seen_frames.push((f.stamp, f.rgb.to_vec()));
        }
        while let Some(s) = features.receive().unwrap() {
            let f = s.payload();
            seen_features.push((f.stamp, f.values.to_vec()));
        }
        while let Some(s) = commands.receive().unwrap() {
            answers.push(s.payload().answers);
        }
        assert!(
            start.elapsed() < Duration::from_secs(900),
            "under emulation, {} frames, {} features and {} frames answered in 15 minutes",
            seen_frames.len(),
            seen_features.len(),
            answered(&seen_frames, &answers)
        );
    }
    let elapsed = start.elapsed();
    stop(sensors, "sensors");
    stop(controller, "controller");
    stop(encoder, "encoder");
    eprintln!(
        "aarch64 under qemu: {} frames, {} features, {} frames answered by a command in {:.1} s",
        seen_frames.len(),
        seen_features.len(),
        answered(&seen_frames, &answers),
        elapsed.as_secs_f64()
    );

    // The x86-64 encoder on the same runtime release, over the same frames in order.
    let x86_config = config_with_library(
        &car,
        &root().join(".ort/libonnxruntime.so.1.20.1"),
        "x86_64.toml",
    );
    let config = Config::load(Some(&x86_config)).unwrap();
    let runtime = fastrlap_inference::Runtime::init(&config).unwrap();
    let mut encoder = runtime
        .encoder(&config.resolve(&config.encoder.model))
        .unwrap();
    let mut stack = FrameStack::default();
    let (mut compared, mut largest, mut worst) = (0, 0f32, 0f32);
    for (stamp, rgb) in &seen_frames {
        stack.push(rgb, *stamp);
        stack.write_input(encoder.input_mut());
        let ours = &encoder.run().unwrap()[..FEATURE_DIM];
        let Some((_, theirs)) = seen_features.iter().find(|(s, _)| s == stamp) else {
            continue;
        };
        compared += 1;
        for (a, b) in ours.iter().zip(theirs) {
            largest = largest.max(a.abs());
            worst = worst.max((a - b).abs());
        }
    }
    eprintln!(
        "features of {compared} frames: largest difference {worst:.3e}, largest feature {largest:.3}"
    );
    assert!(compared >= FRAMES, "only {compared} frames had features");
    assert!(largest > 0.0, "every feature was zero");
    assert!(
        worst < 1e-3 * largest,
        "aarch64 and x86-64 features differ by {worst} (largest feature {largest})"
    );
}
