//! The `fastrlap` commands as a user runs them: real process, real files.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn fastrlap(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fastrlap"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run fastrlap")
}

fn track(name: &str) -> String {
    format!("{}/../tracks/{name}.toml", env!("CARGO_MANIFEST_DIR"))
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn png_size(path: &Path) -> (u32, u32) {
    let decoder = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(path).expect("png"),
    ));
    let reader = decoder.read_info().expect("valid png");
    let info = reader.info();
    (info.width, info.height)
}

#[test]
fn check_track_accepts_shipped_tracks() {
    for name in ["indoor-c", "indoor-b", "outdoor-d", "sim-f"] {
        let o = fastrlap(&["check-track", &track(name)]);
        assert!(o.status.success(), "{}", stderr(&o));
        let out = stdout(&o);
        assert_eq!(out.lines().count(), 1, "one-line summary: {out}");
        assert!(out.contains(&format!("track \"{name}\"")), "{out}");
    }
}

#[test]
fn check_track_refuses_a_bad_file_with_its_line() {
    let dir = tempfile::tempdir().expect("temp dir");
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(track("indoor-c"))
        .expect("track")
        .replace("friction = 0.9", "friction = 0");
    std::fs::write(&bad, text).expect("write");
    let o = fastrlap(&["check-track", bad.to_str().expect("utf-8")]);
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains("bad.toml:8: ground.friction: must be greater than 0"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn drive_reports_json() {
    let o = fastrlap(&[
        "drive",
        "--track",
        &track("indoor-c"),
        "--driver",
        "expert",
        "--laps",
        "2",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).expect("one JSON object");
    let laps = v["lap_times_s"].as_array().expect("lap_times_s");
    assert_eq!(laps.len(), 2);
    assert!(
        laps.iter()
            .all(|l| l.as_f64().is_some_and(|t| t > 3.0 && t < 20.0)),
        "{v}"
    );
    assert_eq!(v["collisions"], 0);
    assert!(v["distance_m"].as_f64().is_some_and(|d| d > 50.0), "{v}");
}

#[test]
fn drive_is_deterministic_for_a_seed() {
    let run = || {
        stdout(&fastrlap(&[
            "drive",
            "--track",
            &track("indoor-c"),
            "--seed",
            "9",
            "--json",
        ]))
    };
    assert_eq!(run(), run());
}

#[test]
fn render_and_map_write_pictures() {
    let dir = tempfile::tempdir().expect("temp dir");
    let frame = dir.path().join("frame.png");
    let o = fastrlap(&[
        "render",
        "--track",
        &track("outdoor-d"),
        "--pose",
        "1.0,-0.5,0.3",
        "--out",
        frame.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(png_size(&frame), (128, 128));

    let csv: PathBuf = dir.path().join("path.csv");
    let o = fastrlap(&[
        "drive",
        "--track",
        &track("outdoor-d"),
        "--trajectory",
        csv.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let map = dir.path().join("map.png");
    let o = fastrlap(&[
        "map",
        "--track",
        &track("outdoor-d"),
        "--out",
        map.to_str().unwrap(),
        "--trajectory",
        csv.to_str().unwrap(),
        "--size",
        "600",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (w, h) = png_size(&map);
    assert_eq!(w.max(h), 600);
}

#[test]
fn bad_arguments_are_refused_clearly() {
    let o = fastrlap(&[
        "render",
        "--track",
        &track("indoor-c"),
        "--pose",
        "1,2",
        "--out",
        "/tmp/x.png",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("expected X,Y,YAW"), "{}", stderr(&o));

    let o = fastrlap(&["drive", "--track", "/nonexistent.toml"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("/nonexistent.toml: cannot read track file"),
        "{}",
        stderr(&o)
    );

    let o = fastrlap(&["drive", "--track", &track("indoor-c"), "--driver", "robot"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("expected demo or expert"),
        "{}",
        stderr(&o)
    );

    let dir = tempfile::tempdir().expect("temp dir");
    let cfg = dir.path().join("sim.toml");
    std::fs::write(&cfg, "[car]\nmass = 2.7\nwings = 2\n").expect("write");
    let o = fastrlap(&[
        "drive",
        "--track",
        &track("indoor-c"),
        "--sim-config",
        cfg.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("unknown field `wings`"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn bench_sim_prints_json() {
    let o = fastrlap(&[
        "bench",
        "sim",
        "--track",
        &track("indoor-c"),
        "--frames",
        "200",
        "--control-steps",
        "100",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).expect("JSON");
    assert!(v["render_fps"].as_f64().is_some_and(|f| f > 0.0), "{v}");
    assert!(
        v["physics_steps_per_s"].as_f64().is_some_and(|f| f > 0.0),
        "{v}"
    );
}

/// Messages per channel topic of an MCAP file, read with the `mcap` crate.
fn mcap_counts(path: &Path) -> std::collections::BTreeMap<String, usize> {
    let bytes = std::fs::read(path).expect("mcap file");
    let mut counts = std::collections::BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).expect("mcap") {
        let m = m.expect("message");
        *counts.entry(m.channel.topic.clone()).or_insert(0) += 1;
    }
    counts
}

#[test]
fn demo_records_one_lap_on_every_shipped_track() {
    for name in ["indoor-c", "indoor-b", "outdoor-d", "sim-f"] {
        let dir = tempfile::tempdir().expect("temp dir");
        // A car of its own: the default one's topics may be another run's on this machine.
        let car = format!("cli-demo-{}", std::process::id());
        let config = dir.path().join("fastrlap.toml");
        std::fs::write(
            &config,
            format!(
                "[cars.{car}]\nbackend = \"sim\"\nsim_config = {:?}\n",
                Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/sim.toml")
            ),
        )
        .expect("write config");
        let o = fastrlap(&[
            "demo",
            "--track",
            &track(name),
            "--out",
            dir.path().to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
            "--car",
            &car,
        ]);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        let summary: serde_json::Value = serde_json::from_slice(
            &std::fs::read(dir.path().join("demo.json")).expect("demo.json"),
        )
        .expect("JSON");
        let lap = summary["lap_time_s"].as_f64().expect("lap_time_s");
        let frames = summary["frames"].as_u64().expect("frames");
        assert_eq!(summary["dropped_frames"], 0, "{name}: {summary}");
        assert_eq!(summary["collisions"], 0, "{name}: {summary}");
        assert!(
            summary["distance_m"].as_f64().is_some_and(|d| d > 20.0),
            "{summary}"
        );

        let counts = mcap_counts(&dir.path().join("demo.mcap"));
        for channel in [
            "camera",
            "pose",
            "state",
            "command",
            "telemetry",
            "truth",
            "truth_pose",
        ] {
            let topic = format!("/fastrlap/{car}/{channel}");
            assert!(
                counts.get(&topic).is_some_and(|n| *n > 0),
                "{name}: no {topic} in {counts:?}"
            );
        }
        let camera = counts[&format!("/fastrlap/{car}/camera")] as f64;
        assert_eq!(camera as u64, frames);
        assert!(
            (camera - lap * 10.0).abs() <= 2.0,
            "{name}: {camera} frames for a {lap:.1} s lap"
        );
        assert_eq!(
            counts[&format!("/fastrlap/{car}/state")] as f64,
            camera,
            "a state with every frame"
        );
    }
}

#[test]
fn bench_bus_prints_json() {
    let o = fastrlap(&["bench", "bus", "--frames", "300", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).expect("JSON");
    for key in [
        "iceoryx2_p50_us",
        "iceoryx2_p99_us",
        "iceoryx2_max_us",
        "uds_p50_us",
        "uds_p99_us",
    ] {
        assert!(v[key].as_f64().is_some_and(|x| x > 0.0), "{key}: {v}");
    }
    let (got, lost) = (v["iceoryx2_received"].as_u64(), v["iceoryx2_lost"].as_u64());
    assert_eq!(got.zip(lost).map(|(g, l)| g + l), Some(300), "{v}");
    assert_eq!(v["uds_received"], 300);
}
