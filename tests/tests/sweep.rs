//! `fastrlap sweep` as a user runs it: two seeds on one track, a simulated minute each, two
//! experiment processes at once; the table, the chart and the file that `fastrlap report`
//! reads; an interrupted sweep going on where it stopped; and a run made again from its
//! recorded command line coming out the same, with a trace of every step.

use std::path::Path;
use std::process::Command;

use fastrlap_e2e::{TestCar, bin, track};
use serde_json::Value;

/// `fastrlap ARGS`, with the car's --config and --car where given.
fn fastrlap(args: &[&str], car: Option<&TestCar>) -> String {
    let out = Command::new(bin("fastrlap"))
        .args(args)
        .args(car.map(TestCar::args).unwrap_or_default())
        .env("RUST_LOG", "warn")
        .output()
        .expect("run fastrlap");
    assert!(
        out.status.success(),
        "fastrlap {args:?} failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_sweep_runs_every_seed_writes_its_table_and_chart_and_resumes() {
    let car = TestCar::new("sweep");
    let out = car.path("sweep");
    let indoor_c = track("indoor-c");
    let sweep = [
        "sweep",
        "--tracks",
        &indoor_c,
        "--seeds",
        "0..2",
        "--minutes",
        "1",
        "--jobs",
        "2",
        "--start-training",
        "300",
        "--clone-demo",
        "50",
        "--out",
        out.to_str().unwrap(),
    ];
    let printed = fastrlap(&sweep, Some(&car));
    assert!(printed.contains("2 runs to do, 0 kept"), "{printed}");
    assert!(printed.contains("| indoor-c |"), "{printed}");

    let file = json(&out.join("sweep.json"));
    assert_eq!(file["seeds"], serde_json::json!([0, 1]));
    assert_eq!(file["runs"].as_array().unwrap().len(), 2);
    let method: Vec<&str> = file["method"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w.as_str().unwrap())
        .collect();
    assert!(
        method.windows(2).any(|w| w == ["--clone-demo", "50"]),
        "{method:?}"
    );
    for seed in 0..2 {
        let dir = out.join(format!("indoor-c/seed-{seed}"));
        let m = json(&dir.join("metrics.json"));
        assert_eq!(m["seed"], seed);
        assert_eq!(m["track"], "indoor-c");
        assert!(m["updates"].as_u64().unwrap() > 0, "{m}");
        assert!(dir.join("log.txt").is_file());
    }
    let table = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert!(table.contains("| indoor-c | 29."), "{table}");
    assert!(table.contains(", 2 runs at once, "), "{table}");
    let png = std::fs::read(out.join("sweep.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");

    // Again: nothing to do, the same table.
    let printed = fastrlap(&sweep, Some(&car));
    assert!(printed.contains("0 runs to do, 2 kept"), "{printed}");
    // The same rows; the first line says when the sweep last ran.
    let rows = |t: &str| t[t.find("| track").unwrap()..].to_string();
    let again = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert_eq!(rows(&again), rows(&table));

    // The report reads it, and a sweep against itself shows no difference; its chart goes
    // into the last folder, not wherever the command ran.
    let chart = out.join("report.png");
    let report = fastrlap(
        &["report", out.to_str().unwrap(), out.to_str().unwrap()],
        None,
    );
    let line = report
        .lines()
        .find(|l| l.starts_with("| time to first lap |"))
        .unwrap_or_else(|| panic!("no test of the first lap in:\n{report}"));
    let p: Vec<f64> = line
        .split('|')
        .filter_map(|c| c.trim().parse().ok())
        .collect();
    assert!(p.len() == 2 && p.iter().all(|&p| p > 0.5), "{line}");
    assert!(chart.is_file());

    // A run is reproducible from its recorded command line (its seed).
    let dir = out.join("indoor-c/seed-1");
    let command: Vec<String> = serde_json::from_value(json(&dir.join("command.json"))).unwrap();
    let again = car.path("again");
    let args: Vec<String> = command
        .iter()
        .map(|w| {
            if w == dir.to_str().unwrap() {
                again.to_str().unwrap().to_string()
            } else {
                w.clone()
            }
        })
        .collect();
    // With a trace, which must not change the run.
    let status = Command::new(bin("fastrlap"))
        .args(&args)
        .arg("--trace")
        .env("RAYON_NUM_THREADS", "1")
        .env("RUST_LOG", "warn")
        .status()
        .unwrap();
    assert!(status.success());
    let (a, b) = (
        json(&dir.join("metrics.json")),
        json(&again.join("metrics.json")),
    );
    for key in ["laps", "collisions_total", "updates", "demo_lap_s"] {
        assert_eq!(a[key], b[key], "{key}");
    }

    // One row a control step: a simulated minute at 10 Hz.
    let trace = std::fs::read_to_string(again.join("trace.csv")).unwrap();
    let mut lines = trace.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header[..2], ["step", "t_s"], "{header:?}");
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 600);
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (mode, policy) = (column("mode"), column("policy"));
    for (k, row) in rows.iter().enumerate() {
        assert_eq!(row.len(), header.len(), "row {k}: {row:?}");
        assert_eq!(row[0], k.to_string());
        if row[policy] == "1" {
            assert_eq!(row[mode], "Practice", "row {k}: {row:?}");
        }
    }
    assert!(
        rows.iter().any(|r| r[policy] == "1"),
        "the policy never drove"
    );
}

#[test]
fn a_sweep_refuses_an_unknown_track_and_bad_seeds() {
    let car = TestCar::new("sweep-bad");
    let out = car.path("sweep");
    for (args, says) in [
        (vec!["--tracks", "no-such-track"], "no-such-track"),
        (vec!["--tracks", "indoor-c", "--seeds", "3..3"], "no seed"),
    ] {
        let o = Command::new(bin("fastrlap"))
            .arg("sweep")
            .args(&args)
            .args(["--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{err}");
    }
}
