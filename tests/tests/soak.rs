//! `fastrlap soak` as a user runs it, in its short form: two minutes of real-time practice
//! with faults every few seconds (services killed and paused, the link cut, delayed and
//! throttled, the spool's disk filled where this machine lets it mount one). It must end
//! with every step stored once, the failsafe's brakes in time, every recording open and
//! the metrics agreeing with them. Stopped early, it leaves nothing behind.
//!
//! Both tests mostly wait on the clock, so `scripts/test.sh` runs them beside the rest of
//! the suite; `cargo test` alone skips them. By hand:
//! `cargo test --workspace --profile ci --test soak -- --include-ignored`.

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use fastrlap_e2e::{Guarded, TestCar, bin, track};
use nix::sys::signal::Signal;
use serde_json::Value;

/// One soak at a time: each is a whole practice in real time, and two at once on a small
/// machine would take each other's time from the braking deadlines.
static ONE_SOAK: Mutex<()> = Mutex::new(());

/// `fastrlap soak` of `minutes` on indoor-c, seed 0, 12 faults a minute, into `out`.
fn spawn_soak(car: &TestCar, minutes: u32, out: &Path) -> Guarded {
    fastrlap_e2e::spawn(
        Command::new(bin("fastrlap"))
            .args(["soak", "--minutes", &minutes.to_string(), "--seed", "0"])
            .args(["--faults-per-minute", "12", "--json"])
            .args(["--track", &track("indoor-c")])
            .args(["--out", out.to_str().unwrap()])
            .args(car.args())
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null()),
    )
}

#[test]
#[ignore = "real time, mostly waiting: scripts/test.sh runs it beside the other tests"]
fn a_short_soak_loses_no_step_and_brakes_in_time() {
    let _one = ONE_SOAK.lock().unwrap_or_else(|e| e.into_inner());
    let car = TestCar::new("soak");
    let out = car.path("soak");
    // The seed's schedule pauses the controller, the encoder and the sensors, kills the
    // sensors, the encoder and the uplink, cuts the link and fills the spool.
    let mut soak = spawn_soak(&car, 2, &out);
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

/// Whether `path` is a mount point of this process's mount namespace.
fn mounted(path: &Path) -> bool {
    let mounts = std::fs::read_to_string("/proc/self/mountinfo").unwrap();
    let path = path.to_str().unwrap();
    mounts.lines().any(|l| l.split(' ').nth(4) == Some(path))
}

/// SIGTERM in the middle of its faults: the soak undoes them, stops practice, unmounts the
/// spool's disk and still writes its summary, saying it was interrupted.
#[test]
#[ignore = "real time, mostly waiting: scripts/test.sh runs it beside the other tests"]
fn a_soak_stopped_early_undoes_its_faults_and_says_so() {
    let _one = ONE_SOAK.lock().unwrap_or_else(|e| e.into_inner());
    let car = TestCar::new("soak-stopped");
    let out = car.path("soak");
    let mut soak = spawn_soak(&car, 10, &out);
    // Its first fault (this seed's: the controller paused) is when the soak is in full swing.
    let start = Instant::now();
    let faults = out.join("faults.jsonl");
    while std::fs::read_to_string(&faults).map_or(true, |t| t.is_empty()) {
        assert!(soak.try_wait().unwrap().is_none(), "the soak ended early");
        assert!(
            start.elapsed() < Duration::from_secs(600),
            "no fault was injected"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let spool = out.join("run").join("spool").canonicalize().unwrap();
    let had_disk = mounted(&spool);
    let services: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("run").join("services.json")).unwrap(),
    )
    .unwrap();
    let pids: Vec<(String, u64)> = services["services"]
        .as_object()
        .unwrap()
        .iter()
        .filter_map(|(name, s)| Some((name.clone(), s["pid"].as_u64()?)))
        .collect();
    assert!(pids.len() >= 5, "{services:#}");
    soak.signal(Signal::SIGTERM).unwrap();
    let status = soak
        .wait_timeout(Duration::from_secs(300))
        .unwrap()
        .expect("the soak did not stop within 300 s of SIGTERM");
    assert!(
        !status.success(),
        "an interrupted soak must fail ({status})"
    );
    let text = std::fs::read_to_string(out.join("soak.json")).expect("soak.json");
    let s: Value = serde_json::from_str(&text).expect("soak.json is JSON");
    let problems = s["problems"].as_array().unwrap();
    assert!(
        problems
            .iter()
            .any(|p| p.as_str().unwrap().starts_with("interrupted by SIGTERM")),
        "{s:#}"
    );
    assert!(s["faults_done"].as_u64().unwrap() >= 1, "{s:#}");
    // The services it drove are gone, none left stopped, and the spool's disk is
    // unmounted.
    for (name, pid) in pids {
        // Gone, or a zombie left for init to reap.
        let state = std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .ok()
            .and_then(|t| t.rsplit_once(") ")?.1.chars().next());
        assert!(
            matches!(state, None | Some('Z' | 'X')),
            "{name} ({pid}) outlived the soak: state {state:?}"
        );
    }
    if had_disk {
        assert!(!mounted(&spool), "{} is still mounted", spool.display());
    }
}
