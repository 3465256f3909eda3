//! `fastrlap soak` as a user runs it, in its short form: two minutes of real-time practice
//! with faults every few seconds (services killed and paused, the link cut, delayed and
//! throttled, the spool's disk filled where this machine lets it mount one). It must end
//! with every step stored once, the failsafe's brakes in time, every recording open and
//! the metrics agreeing with them.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fastrlap_e2e::{TestCar, bin, track};
use serde_json::Value;

#[test]
fn a_short_soak_loses_no_step_and_brakes_in_time() {
    let car = TestCar::new("soak");
    let out = car.path("soak");
    let mut soak = fastrlap_e2e::spawn(
        Command::new(bin("fastrlap"))
            // The seed's schedule pauses the controller, the encoder and the sensors, kills
            // the sensors, the encoder and the uplink, cuts the link and fills the spool.
            .args(["soak", "--minutes", "2", "--seed", "0"])
            .args(["--faults-per-minute", "12", "--json"])
            .args(["--track", &track("indoor-c")])
            .args(["--out", out.to_str().unwrap()])
            .args(car.args())
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped()),
    );
    let start = Instant::now();
    let status = loop {
        if let Some(s) = soak.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(900),
            "the soak did not end"
        );
        std::thread::sleep(Duration::from_millis(500));
    };
    let text = std::fs::read_to_string(out.join("soak.json")).expect("soak.json");
    let s: Value = serde_json::from_str(&text).expect("soak.json is JSON");
    assert!(status.success(), "the soak failed ({status}): {s:#}");
    assert_eq!(s["problems"], Value::Array(vec![]), "{s:#}");

    let steps = &s["steps"];
    assert!(steps["published"].as_u64().unwrap() > 600, "{steps}");
    // None lost, or only those a fault is meant to lose, declared by the car.
    assert!(
        steps["lost"] == 0 || steps["lost_because"].is_string(),
        "{steps}"
    );
    assert_eq!(steps["duplicated"], 0, "{steps}");
    assert!(s["faults_done"].as_u64().unwrap() >= 5, "{s:#}");
    let kinds = s["faults_by_kind"].as_object().unwrap();
    assert!(kinds.len() >= 3, "{kinds:?}");
    assert!(kinds.contains_key("pause"), "{kinds:?}");
    // Every recording opens, the killed recorder's up to its kill.
    let recordings = s["recordings"].as_array().unwrap();
    assert!(!recordings.is_empty());
    assert!(
        recordings.iter().all(|r| r["state"] != "unreadable"),
        "{recordings:?}"
    );
    assert_eq!(s["metrics"]["agree"], true, "{s:#}");
    // Memory was sampled for every service and the supervisor.
    let memory = s["memory"].as_object().unwrap();
    for service in [
        "fastrlap-sensors",
        "fastrlap-encoder",
        "fastrlap-controller",
        "fastrlap-uplink",
        "fastrlap-recorder",
        "fastrlap-trainer",
        "fastrlap-practice",
    ] {
        assert!(
            memory[service]["samples"].as_u64().unwrap() > 3,
            "{service}: {memory:?}"
        );
    }
    // Every sample is kept beside the summary, one JSON object a line.
    let log = std::fs::read_to_string(out.join("memory.jsonl")).expect("memory.jsonl");
    let uplink = log
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).expect("memory.jsonl is JSON lines"))
        .filter(|v| v["service"] == "fastrlap-uplink")
        .count() as u64;
    assert_eq!(uplink, memory["fastrlap-uplink"]["samples"], "{log}");
}
