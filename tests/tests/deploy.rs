//! The install for a car: `scripts/install-car.sh --destdir` stages binaries, library,
//! models, a config and units; `fastrlap deploy systemd` writes units for that layout that
//! `systemd-analyze verify` accepts (it refuses, for one, an ExecStart that does not exist).

use std::path::Path;
use std::process::Command;

use fastrlap_e2e::{bin, root};

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn verify(dir: &Path, units: &[String]) -> std::process::Output {
    Command::new("systemd-analyze")
        .arg("verify")
        .args(units)
        .current_dir(dir)
        .output()
        .expect("systemd-analyze (scripts/setup.sh installs it)")
}

const ONBOARD: [&str; 5] = ["sensors", "encoder", "controller", "uplink", "recorder"];

#[test]
fn the_units_for_a_staged_install_pass_systemd_analyze_verify() {
    let staging = tempfile::tempdir().unwrap();
    let d = staging.path();
    let bin_dir = bin("fastrlap");
    let bin_dir = bin_dir.parent().unwrap();
    run(Command::new(root().join("scripts/install-car.sh"))
        .args(["--destdir", d.to_str().unwrap(), "--car", "car-7"])
        .args(["--bin-dir", bin_dir.to_str().unwrap()])
        .current_dir(root()));
    let prefix = d.join("opt/fastrlap");
    for f in [
        "bin/fastrlap-sensors",
        "bin/fastrlap-controller",
        "bin/fastrlap",
        "lib/libonnxruntime.so.1.31.1",
        "share/fastrlap/models/encoder.onnx",
        "share/fastrlap/models/actor-initial.onnx",
    ] {
        assert!(prefix.join(f).is_file(), "{f} not installed");
    }
    let config = d.join("etc/fastrlap/fastrlap.toml");
    let installed = fastrlap_core::config::Config::load(Some(&config)).expect("installed config");
    installed
        .car("car-7")
        .expect("the car is in the installed config");
    // Relative paths in /etc/fastrlap resolve against that folder.
    assert_eq!(
        installed.resolve(&installed.uplink.public_key),
        d.join("etc/fastrlap/actor.pub")
    );
    for u in ONBOARD {
        let unit = d.join(format!("etc/systemd/system/fastrlap-{u}@.service"));
        let text = std::fs::read_to_string(&unit).expect("unit installed");
        assert!(
            text.contains("ExecStart=/opt/fastrlap/bin/fastrlap-"),
            "{text}"
        );
    }

    // Units whose paths point into the staging folder, so that verify finds the binaries.
    let units = d.join("units");
    run(Command::new(bin("fastrlap"))
        .args(["deploy", "systemd", "--car", "car-7"])
        .args(["--out", units.to_str().unwrap()])
        .args(["--prefix", prefix.to_str().unwrap()])
        .args(["--config", config.to_str().unwrap()]));
    let mut names: Vec<String> = ONBOARD
        .iter()
        .map(|u| format!("fastrlap-{u}@car-7.service"))
        .collect();
    names.push("fastrlap@car-7.target".into());
    let out = verify(&units, &names);
    assert!(
        out.status.success(),
        "systemd-analyze verify: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    for u in ONBOARD {
        let text = std::fs::read_to_string(units.join(format!("fastrlap-{u}@.service"))).unwrap();
        for line in [
            "Type=notify",
            "WatchdogSec=",
            "Restart=on-failure",
            "SupplementaryGroups=",
            "PartOf=fastrlap@%i.target",
            "--car %i",
        ] {
            assert!(
                text.contains(line),
                "fastrlap-{u}@.service lacks {line}:\n{text}"
            );
        }
    }

    // The trainer's unit needs the trainer's binary (installed on the workstation, not here):
    // verify refuses it until it is there.
    let trainer = "fastrlap-trainer@car-7.service".to_string();
    let out = verify(&units, std::slice::from_ref(&trainer));
    assert!(!out.status.success(), "verify accepted a missing ExecStart");
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("fastrlap-trainer"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::os::unix::fs::symlink(bin("fastrlap-trainer"), prefix.join("bin/fastrlap-trainer"))
        .unwrap();
    let out = verify(&units, &[trainer]);
    assert!(
        out.status.success(),
        "trainer unit: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}
