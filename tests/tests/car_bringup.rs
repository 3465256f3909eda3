//! `fastrlap car probe` and `fastrlap car drive` as a user runs them, against the fake VESC
//! on a pseudo-terminal: the real CLI, the real driver, the device's real protocol.

use std::path::Path;
use std::process::Command;

use fastrlap_e2e::bin;
use fastrlap_fakes::{FakeGps, FakeUm7, FakeVesc};
use fastrlap_gps::Protocol;
use fastrlap_vesc::FwVersion;

fn car_config(dir: &Path, port: &Path) -> std::path::PathBuf {
    let config = dir.join("fastrlap.toml");
    std::fs::write(
        &config,
        format!(
            "[cars.rc]\nbackend = \"car\"\n[cars.rc.vesc]\nport = \"{}\"\nerpm_per_mps = 5000.0\n",
            port.display()
        ),
    )
    .unwrap();
    config
}

fn fake(dir: &Path) -> FakeVesc {
    let fw = FwVersion {
        major: 6,
        minor: 2,
        hw_name: "60".into(),
    };
    FakeVesc::start(&dir.join("ttyVESC"), fw, 5000.0).unwrap()
}

/// `fastrlap car probe --json` on car "rc" of `config`, which must succeed.
fn probe_json(config: &Path) -> serde_json::Value {
    let out = Command::new(bin("fastrlap"))
        .args(["car", "probe", "--car", "rc", "--json", "--config"])
        .arg(config)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&stdout).unwrap()
}

#[test]
fn probe_reports_the_vesc_and_its_imu_as_json() {
    let dir = tempfile::tempdir().unwrap();
    let fake = fake(dir.path());
    let config = car_config(dir.path(), fake.path());
    let report = probe_json(&config);
    assert_eq!(report["vesc"]["fw_version"], "6.02");
    assert_eq!(report["vesc"]["hw_name"], "60");
    assert!(
        report["vesc"]["values_hz"].as_f64().unwrap() > 0.0,
        "{report}"
    );
    assert!(report["imu"]["rate_hz"].as_f64().unwrap() > 0.0, "{report}");
    // Probing never moves the car.
    let log = fake.log();
    assert!(log.set_brake > 0 && log.set_rpm == 0, "{log:?}");
}

#[test]
fn probe_reports_the_gps_and_the_camera_too() {
    let dir = tempfile::tempdir().unwrap();
    let fake = fake(dir.path());
    let gps = FakeGps::start(
        &dir.path().join("ttyGPS"),
        Protocol::Nmea,
        37.87,
        -122.27,
        0.0,
    )
    .unwrap();
    let frames = dir.path().join("camera.mjpeg");
    let picture = vec![90u8; 64 * 48 * 3];
    let mut jpeg = Vec::new();
    jpeg_encoder::Encoder::new(&mut jpeg, 90)
        .encode(&picture, 64, 48, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    std::fs::write(&frames, &jpeg).unwrap();
    let config = car_config(dir.path(), fake.path());
    let mut text = std::fs::read_to_string(&config).unwrap();
    text.push_str(&format!(
        "[cars.rc.gps]\nport = {:?}\n[cars.rc.camera]\ndevice = {:?}\nwidth = 64\nheight = 48\n",
        gps.path(),
        frames
    ));
    std::fs::write(&config, text).unwrap();
    let report = probe_json(&config);
    assert_eq!(report["gps"]["fix"], true, "{report}");
    assert_eq!(report["gps"]["satellites"], 14);
    assert!(report["gps"]["rate_hz"].as_f64().unwrap() > 0.0, "{report}");
    assert_eq!(report["camera"]["ok"], true, "{report}");
    let caps = report["camera"]["caps"].as_str().unwrap();
    assert!(caps.contains("mjpeg") && caps.contains("64x48"), "{caps}");
    // Replayed at the configured 30 frames/s, measured (loosely: this machine may be busy).
    let fps = report["camera"]["fps"].as_f64().unwrap();
    assert!((10.0..=31.0).contains(&fps), "{report}");
    assert_eq!(report["vesc"]["fw_version"], "6.02");
}

#[test]
fn probe_and_camera_read_a_gstreamer_pipeline() {
    let dir = tempfile::tempdir().unwrap();
    let fake = fake(dir.path());
    let config = car_config(dir.path(), fake.path());
    let mut text = std::fs::read_to_string(&config).unwrap();
    text.push_str(
        "[cars.rc.camera]\nsource = \"gstreamer\"\npipeline = \"test\"\nwidth = 320\nheight = 240\nfps = 15.0\n",
    );
    std::fs::write(&config, text).unwrap();
    let report = probe_json(&config);
    assert_eq!(report["camera"]["source"], "gstreamer test", "{report}");
    let caps = report["camera"]["caps"].as_str().unwrap();
    assert!(
        caps.contains("BGRx")
            && caps.contains("width=(int)320")
            && caps.contains("height=(int)240"),
        "{caps}"
    );
    let fps = report["camera"]["fps"].as_f64().unwrap();
    assert!((5.0..=16.0).contains(&fps), "{report}");

    let png = dir.path().join("frame.png");
    let out = Command::new(bin("fastrlap"))
        .args(["car", "camera", "--car", "rc", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(&png)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png).unwrap()));
    let reader = decoder.read_info().unwrap();
    assert_eq!((reader.info().width, reader.info().height), (128, 128));

    // A pipeline that cannot be built is refused with the element's name.
    let broken = std::fs::read_to_string(&config).unwrap().replace(
        "pipeline = \"test\"",
        "pipeline = \"nosuchcamerasrc ! appsink\"",
    );
    std::fs::write(&config, broken).unwrap();
    let out = Command::new(bin("fastrlap"))
        .args(["car", "camera", "--car", "rc", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("nosuchcamerasrc"),
        "{stderr}"
    );
}

#[test]
fn probe_reports_a_um7_as_the_imu() {
    let dir = tempfile::tempdir().unwrap();
    let fake = fake(dir.path());
    let um7 = FakeUm7::start(&dir.path().join("ttyUM7"), 0.0).unwrap();
    let config = car_config(dir.path(), fake.path());
    let mut text = std::fs::read_to_string(&config).unwrap();
    text.push_str(&format!(
        "[cars.rc.imu]\nsource = \"um7\"\nport = {:?}\n",
        um7.path()
    ));
    std::fs::write(&config, text).unwrap();
    let report = probe_json(&config);
    assert_eq!(report["imu"]["source"], "um7", "{report}");
    assert!(report["imu"]["rate_hz"].as_f64().unwrap() > 0.0, "{report}");
    // The VESC is not asked for IMU data then.
    assert_eq!(fake.log().get_imu, 0);
}

#[test]
fn probe_without_a_device_names_the_port_and_fails() {
    let dir = tempfile::tempdir().unwrap();
    let config = car_config(dir.path(), &dir.path().join("ttyNONE"));
    let out = Command::new(bin("fastrlap"))
        .args(["car", "probe", "--car", "rc", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("ttyNONE") && text.contains("FAILED"),
        "{text}"
    );
}

#[test]
fn drive_spins_the_wheels_with_the_configured_mapping_then_brakes() {
    let dir = tempfile::tempdir().unwrap();
    let fake = fake(dir.path());
    let config = car_config(dir.path(), fake.path());
    let out = Command::new(bin("fastrlap"))
        .args([
            "car",
            "drive",
            "--car",
            "rc",
            "--speed",
            "0.8",
            "--steer",
            "-0.1",
            "--seconds",
            "2",
            "--config",
        ])
        .arg(&config)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let log = fake.log();
    // 0.8 m/s x 5000 ERPM per m/s; the servo at 0.42 - 0.8 x (-0.1).
    assert!(log.set_rpm > 0, "{log:?}");
    assert_eq!(log.last_rpm, Some(4000));
    assert!(log.braking, "left driving: {log:?}");
    assert!(
        log.last_servo.is_some_and(|s| (s - 0.42).abs() < 1e-3),
        "{log:?}"
    );
    assert!(
        stdout.contains("wheel") && stdout.contains("braked"),
        "{stdout}"
    );
    // It printed a wheel speed read back near the command at least once.
    assert!(
        stdout
            .lines()
            .any(|l| l.contains("+0.7") || l.contains("+0.8")),
        "{stdout}"
    );
}

#[test]
fn drive_refuses_more_than_the_car_may_do() {
    let dir = tempfile::tempdir().unwrap();
    let config = car_config(dir.path(), &dir.path().join("ttyNONE"));
    let out = Command::new(bin("fastrlap"))
        .args([
            "car",
            "drive",
            "--car",
            "rc",
            "--speed",
            "9",
            "--seconds",
            "1",
            "--config",
        ])
        .arg(&config)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("max_speed"), "{err}");
}
