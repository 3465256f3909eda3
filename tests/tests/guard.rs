//! A test that fails with services started leaves none running: this test runs itself as
//! a child process that starts the sensors and the encoder and then panics (the guards'
//! drops stop them) or aborts (no drop runs: the parent-death signal stops them).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fastrlap_e2e::{TestCar, spawn, track};

const MODE: &str = "FASTRLAP_GUARD_TEST_MODE";
const PIDS: &str = "FASTRLAP_GUARD_TEST_PIDS";
const NAME: &str = "a_failing_test_leaves_no_service_running";

/// Whether `pid` is gone: no such process, or a zombie left for whoever reaps it.
fn gone(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat
            .rsplit_once(") ")
            .is_some_and(|(_, rest)| rest.starts_with('Z')),
    }
}

/// The child's part: start two services, write their pids, then fail as `mode` says.
fn fail_with_services(mode: &str, pids: &Path) {
    let car = TestCar::new("guard");
    let sensors = car.spawn(&car.sensors(&track("indoor-c")));
    let encoder = car.spawn(&car.encoder());
    let list = [&sensors, &encoder]
        .map(|s| s.pid().expect("running").to_string())
        .join(" ");
    std::fs::write(pids, list).expect("write the pids");
    // Both up and on the bus before the failure.
    std::thread::sleep(Duration::from_secs(2));
    match mode {
        "abort" => std::process::abort(),
        _ => panic!("failing on purpose with services running"),
    }
}

#[test]
fn a_failing_test_leaves_no_service_running() {
    if let Some(mode) = std::env::var_os(MODE) {
        let pids = std::env::var_os(PIDS).expect("the pid file");
        fail_with_services(&mode.to_string_lossy(), Path::new(&pids));
        return;
    }
    for mode in ["panic", "abort"] {
        let dir = tempfile::tempdir().unwrap();
        let pids = dir.path().join("pids");
        // Output to a file, not a pipe: a service left holding a pipe would make this wait.
        let log = std::fs::File::create(dir.path().join("child.log")).unwrap();
        let mut child = spawn(
            Command::new(std::env::current_exe().unwrap())
                .args(["--exact", NAME, "--nocapture", "--test-threads=1"])
                .env(MODE, mode)
                .env(PIDS, &pids)
                .stdin(Stdio::null())
                .stdout(log.try_clone().unwrap())
                .stderr(log),
        );
        let end = Instant::now() + Duration::from_secs(120);
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            if Instant::now() > end {
                let _ = child.kill();
                panic!("{mode}: the failing child did not end");
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        let text = std::fs::read_to_string(dir.path().join("child.log")).unwrap_or_default();
        assert!(!status.success(), "{mode}: the child passed: {text}");
        let pids: Vec<u32> = std::fs::read_to_string(&pids)
            .unwrap_or_else(|e| panic!("{mode}: no pids ({e}): {text}"))
            .split_whitespace()
            .map(|p| p.parse().unwrap())
            .collect();
        assert_eq!(pids.len(), 2, "{mode}");
        let end = Instant::now() + Duration::from_secs(20);
        while !pids.iter().all(|&p| gone(p)) {
            assert!(
                Instant::now() < end,
                "{mode}: services {:?} still run after their test failed",
                pids.iter().filter(|&&p| !gone(p)).collect::<Vec<_>>()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}
