//! `[realtime]` without the privilege it needs: the service warns once, naming what was
//! refused and why, and runs. The privilege is taken away as a car's unit without
//! LimitRTPRIO=/LimitMEMLOCK= would: no CAP_SYS_NICE or CAP_IPC_LOCK, memlock limit 0.

use std::process::Command;

use fastrlap_core::launch::ServiceArgs;
use fastrlap_e2e::{TestCar, bin, track};
use fastrlap_sensors::SensorsArgs;

#[test]
fn refused_realtime_settings_are_one_warning_and_the_service_runs() {
    let car = TestCar::new("rt");
    let mut config = std::fs::read_to_string(&car.config).unwrap();
    config +=
        "\n[realtime.sensors]\ncpu_affinity = [0]\nnice = -5\nsched_fifo = 50\nmlockall = true\n";
    std::fs::write(&car.config, config).unwrap();
    let mut args = car.sensors(&track("outdoor-d"));
    args.duration = Some(1.0);
    let out = Command::new("prlimit")
        .args(["--memlock=0:0", "--rtprio=0:0", "--nice=0:0", "--"])
        .args(["setpriv", "--bounding-set", "-sys_nice,-ipc_lock", "--"])
        .arg(bin(SensorsArgs::BINARY))
        .args(args.to_args())
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .output()
        .expect("prlimit and setpriv (util-linux)");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the service failed:\n{log}");
    let warnings: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("realtime settings refused"))
        .collect();
    assert_eq!(warnings.len(), 1, "{log}");
    for refused in ["nice -5", "sched_fifo 50", "mlockall"] {
        assert!(
            warnings[0].contains(refused),
            "{refused} not named: {}",
            warnings[0]
        );
    }
    assert!(!warnings[0].contains("cpu_affinity"), "{}", warnings[0]);
    assert!(
        log.lines()
            .any(|l| l.contains("realtime settings") && l.contains("cpu_affinity [0]")),
        "{log}"
    );
    assert!(log.contains("run complete"), "{log}");
}
