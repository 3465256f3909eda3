//! The packages and their units: `scripts/build-car.sh` (run by scripts/test.sh for
//! arm64, cross-built; amd64 where built) makes `fastrlap-car`, `scripts/build-trainer.sh`
//! makes `fastrlap-trainer`; their files, configs and units are checked here; `systemd-analyze verify` accepts the units in the unpacked package (it
//! refuses, for one, an ExecStart that does not exist) and `systemd-analyze security`
//! rates each. Whether they run under systemd is the VM test's (tests/tests/vm.rs).

use std::path::{Path, PathBuf};
use std::process::Command;

use fastrlap_e2e::bin;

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

/// `systemd-analyze verify` of `units` in the file system below `root` (their binaries
/// too), with this machine's own units (sysinit.target, ...) beside them.
fn verify(root: &Path, units: &[String]) -> std::process::Output {
    let unit_dir = root.join("usr/lib/systemd/system");
    std::fs::create_dir_all(&unit_dir).unwrap();
    run(Command::new("cp")
        .arg("-rn")
        .arg("/lib/systemd/system/.")
        .arg(&unit_dir));
    Command::new("systemd-analyze")
        .arg("verify")
        .arg(format!("--root={}", root.display()))
        .args(units)
        .output()
        .expect("systemd-analyze (scripts/setup.sh installs it)")
}

/// The build's folder (target/), above the test profile's.
fn target_dir() -> PathBuf {
    bin("fastrlap")
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .to_path_buf()
}

/// The car package for Debian architecture `arch`, as scripts/build-car.sh writes it.
fn car_package(arch: &str) -> PathBuf {
    let path = target_dir().join(format!(
        "debian/fastrlap-car_{}-1_{arch}.deb",
        env!("CARGO_PKG_VERSION")
    ));
    assert!(
        path.is_file(),
        "{} missing: run scripts/build-car.sh{} --profile ci (scripts/test.sh does)",
        path.display(),
        if arch == "arm64" {
            " --target aarch64"
        } else {
            ""
        }
    );
    path
}

/// Package `deb` unpacked (its control files in DEBIAN/) after checking its name,
/// architecture, dependencies and maintainer scripts; and its conffiles.
fn unpack(deb: &Path, package: &str, arch: &str) -> (tempfile::TempDir, String) {
    let field = |name: &str| {
        run(Command::new("dpkg-deb").arg("--field").arg(deb).arg(name))
            .trim()
            .to_string()
    };
    assert_eq!(field("Package"), package);
    assert_eq!(field("Architecture"), arch);
    let depends = field("Depends");
    assert!(
        depends.contains("libc6 (>= 2.") && depends.contains("systemd"),
        "{package} {arch}: Depends: {depends}"
    );
    let unpacked = tempfile::tempdir().unwrap();
    run(Command::new("dpkg-deb")
        .arg("-x")
        .arg(deb)
        .arg(unpacked.path()));
    let control = unpacked.path().join("DEBIAN");
    run(Command::new("dpkg-deb").arg("-e").arg(deb).arg(&control));
    for script in ["postinst", "prerm", "postrm"] {
        assert!(
            control.join(script).is_file(),
            "{package} {arch}: no {script}"
        );
    }
    let conffiles = std::fs::read_to_string(control.join("conffiles")).expect("conffiles");
    (unpacked, conffiles)
}

/// The highest `GLIBC_x.y` an ELF file asks for, as (x, y).
fn highest_glibc(elf: &Path) -> (u32, u32) {
    run(Command::new("readelf").arg("-V").arg(elf))
        .split_whitespace()
        .filter_map(|w| w.strip_prefix("GLIBC_"))
        .filter_map(|v| {
            let (x, y) = v.split_once('.')?;
            Some((x.parse().ok()?, y.split('.').next()?.parse().ok()?))
        })
        .max()
        .unwrap_or_else(|| panic!("{} asks for no GLIBC_ version", elf.display()))
}

const ONBOARD: [&str; 6] = [
    "sensors",
    "encoder",
    "controller",
    "uplink",
    "recorder",
    "bridge",
];

#[test]
fn the_car_packages_hold_the_onboard_set_its_units_and_config() {
    // scripts/test.sh builds the arm64 package; the amd64 one when it is there
    // (scripts/build-car.sh, scripts/test-vm.sh).
    let amd64 = target_dir().join(format!(
        "debian/fastrlap-car_{}-1_amd64.deb",
        env!("CARGO_PKG_VERSION")
    ));
    let arches: &[&str] = if amd64.is_file() {
        &["arm64", "amd64"]
    } else {
        &["arm64"]
    };
    for &arch in arches {
        let (unpacked, conffiles) = unpack(&car_package(arch), "fastrlap-car", arch);
        let root = unpacked.path();
        assert!(
            conffiles
                .lines()
                .any(|l| l == "/etc/fastrlap/fastrlap.toml"),
            "{arch}: conffiles: {conffiles}"
        );
        let mut files = vec![
            "usr/lib/systemd/system/fastrlap@.target".to_string(),
            "usr/lib/sysusers.d/fastrlap.conf".into(),
            "usr/lib/tmpfiles.d/fastrlap.conf".into(),
            "etc/fastrlap/sim.toml".into(),
            "usr/share/fastrlap/models/encoder.onnx".into(),
            "usr/share/fastrlap/models/actor-initial.onnx".into(),
        ];
        files.extend(ONBOARD.map(|u| format!("usr/lib/systemd/system/fastrlap-{u}@.service")));
        files.extend(ONBOARD.map(|u| format!("usr/bin/fastrlap-{u}")));
        files.push("usr/bin/fastrlap".into());
        for f in &files {
            assert!(root.join(f).is_file(), "{arch}: the package lacks /{f}");
        }
        // The car's set only: no trainer, no candle.
        assert!(!root.join("usr/bin/fastrlap-trainer").exists());
        assert!(
            !root
                .join("usr/lib/systemd/system/fastrlap-trainer@.service")
                .exists()
        );

        // The shipped config loads and points into the install.
        let config =
            fastrlap_core::config::Config::load(Some(&root.join("etc/fastrlap/fastrlap.toml")))
                .expect("the packaged config");
        let sim = config
            .car("sim")
            .expect("the simulated car is in the packaged config");
        // The units give the sensors no --track: the simulated car's comes from the config.
        let track = sim.track.as_ref().expect("the simulated car's track");
        assert!(
            root.join(track.strip_prefix("/").unwrap()).is_file(),
            "{track:?}"
        );
        assert_eq!(
            config.encoder.model,
            PathBuf::from("/usr/share/fastrlap/models/encoder.onnx")
        );
        assert_eq!(
            config.resolve(&config.uplink.public_key),
            root.join("etc/fastrlap/actor.pub")
        );

        if arch == "arm64" {
            // JetPack 5 (Ubuntu 20.04) has glibc 2.31.
            for b in std::iter::once("fastrlap".to_string())
                .chain(ONBOARD.map(|u| format!("fastrlap-{u}")))
            {
                let elf = root.join("usr/bin").join(&b);
                let header = std::fs::read(&elf).unwrap();
                // e_machine 183: EM_AARCH64.
                assert_eq!(u16::from_le_bytes([header[18], header[19]]), 183, "{b}");
                let glibc = highest_glibc(&elf);
                eprintln!("arm64 {b}: GLIBC_{}.{}", glibc.0, glibc.1);
                assert!(glibc <= (2, 31), "{b} needs GLIBC_{}.{}", glibc.0, glibc.1);
            }
        }
        // The units as the package installs them, with the binaries they start.
        {
            let mut names: Vec<String> = ONBOARD
                .iter()
                .map(|u| format!("fastrlap-{u}@car-7.service"))
                .collect();
            names.push("fastrlap@car-7.target".into());
            let out = verify(root, &names);
            assert!(
                out.status.success(),
                "systemd-analyze verify: {}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        for u in ONBOARD {
            let text = std::fs::read_to_string(
                root.join(format!("usr/lib/systemd/system/fastrlap-{u}@.service")),
            )
            .unwrap();
            for line in [
                "Type=notify",
                "Restart=on-failure",
                "PartOf=fastrlap@%i.target",
                "--car %i",
                "ExecStart=/usr/bin/fastrlap-",
                "ProtectSystem=strict",
                "ReadWritePaths=/tmp/iceoryx2",
            ] {
                assert!(
                    text.contains(line),
                    "fastrlap-{u}@.service lacks {line}:\n{text}"
                );
            }
            // The bridge has no loop that could stall the car; the others ping systemd from theirs.
            assert_eq!(text.contains("WatchdogSec="), u != "bridge", "{u}:\n{text}");
        }
    }
}

/// The files a package installs (not its folders), as paths below /.
fn package_files(deb: &Path) -> Vec<String> {
    run(Command::new("dpkg-deb").arg("--contents").arg(deb))
        .lines()
        .filter(|l| !l.starts_with('d'))
        .filter_map(|l| l.split_whitespace().last())
        .map(|p| p.trim_start_matches('.').to_string())
        .collect()
}

#[test]
fn the_trainer_package_holds_the_trainer_its_unit_and_config() {
    let deb = target_dir().join(format!(
        "debian/fastrlap-trainer_{}-1_amd64.deb",
        env!("CARGO_PKG_VERSION")
    ));
    assert!(
        deb.is_file(),
        "{} missing: run scripts/build-trainer.sh --profile ci (scripts/test.sh does)",
        deb.display()
    );
    let (unpacked, conffiles) = unpack(&deb, "fastrlap-trainer", "amd64");
    let root = unpacked.path();
    assert_eq!(conffiles.trim(), "/etc/fastrlap/trainer.toml");
    for f in [
        "usr/bin/fastrlap-trainer",
        "usr/lib/systemd/system/fastrlap-trainer@.service",
        "usr/lib/sysusers.d/fastrlap-trainer.conf",
        "usr/lib/tmpfiles.d/fastrlap-trainer.conf",
        "usr/share/fastrlap-trainer/models/encoder.onnx",
    ] {
        assert!(root.join(f).is_file(), "the package lacks /{f}");
    }
    // The trainer alone: the car's set is fastrlap-car's.
    assert!(!root.join("usr/bin/fastrlap").exists());
    assert!(
        !root
            .join("usr/lib/systemd/system/fastrlap@.target")
            .exists()
    );
    // Beside the car's package on one machine (the simulator, a test bench): no file of
    // both, and the same service user whichever comes first.
    let car = car_package("arm64");
    let car_files = package_files(&car);
    let shared: Vec<String> = package_files(&deb)
        .into_iter()
        .filter(|f| car_files.contains(f))
        .collect();
    assert!(shared.is_empty(), "in both packages: {shared:?}");
    let car_root = tempfile::tempdir().unwrap();
    run(Command::new("dpkg-deb")
        .arg("-x")
        .arg(&car)
        .arg(car_root.path()));
    assert_eq!(
        std::fs::read_to_string(root.join("usr/lib/sysusers.d/fastrlap-trainer.conf")).unwrap(),
        std::fs::read_to_string(car_root.path().join("usr/lib/sysusers.d/fastrlap.conf")).unwrap(),
        "the two packages make the fastrlap user differently"
    );

    // The shipped config loads and points into the install and its state folder.
    let config = fastrlap_core::config::Config::load(Some(&root.join("etc/fastrlap/trainer.toml")))
        .expect("the packaged config");
    assert_eq!(
        config.trainer.signing_key,
        PathBuf::from("/var/lib/fastrlap-trainer/keys/actor.key")
    );
    assert_eq!(
        config.encoder.model,
        PathBuf::from("/usr/share/fastrlap-trainer/models/encoder.onnx")
    );
    assert_eq!(
        config.onnxruntime.library,
        Some(PathBuf::from("/usr/local/lib/libonnxruntime.so"))
    );
    let unit =
        std::fs::read_to_string(root.join("usr/lib/systemd/system/fastrlap-trainer@.service"))
            .unwrap();
    for line in [
        "ExecStart=/usr/bin/fastrlap-trainer serve --config /etc/fastrlap/trainer.toml --car %i",
        "--data /var/lib/fastrlap-trainer/%i",
        "StateDirectory=fastrlap-trainer fastrlap-trainer/%i",
        "ProtectSystem=strict",
    ] {
        assert!(
            unit.contains(line),
            "the trainer's unit lacks {line}:\n{unit}"
        );
    }
    let out = verify(root, &["fastrlap-trainer@car-7.service".to_string()]);
    assert!(
        out.status.success(),
        "systemd-analyze verify: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The trainer's unit needs the trainer's binary, which the car's package leaves out:
/// verify refuses it until it is there.
#[test]
fn the_trainer_unit_needs_the_trainer() {
    let dir = tempfile::tempdir().unwrap();
    let units = dir.path().join("usr/lib/systemd/system");
    run(Command::new(bin("fastrlap"))
        .args(["deploy", "systemd", "--out"])
        .arg(&units));
    let trainer = "fastrlap-trainer@car-7.service".to_string();
    let out = verify(dir.path(), std::slice::from_ref(&trainer));
    assert!(!out.status.success(), "verify accepted a missing ExecStart");
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("fastrlap-trainer"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::create_dir_all(dir.path().join("usr/bin")).unwrap();
    std::fs::copy(
        bin("fastrlap-trainer"),
        dir.path().join("usr/bin/fastrlap-trainer"),
    )
    .unwrap();
    let out = verify(dir.path(), &[trainer]);
    assert!(
        out.status.success(),
        "trainer unit: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The most `systemd-analyze security` may rate a unit's exposure (0 safe, 10 unsafe).
const MOST_EXPOSURE: f64 = 2.0;

/// Every unit is sandboxed: its exposure, as systemd rates it, stays at most
/// [`MOST_EXPOSURE`]. Whether the services still work in that sandbox is the VM test's.
#[test]
fn every_unit_is_sandboxed() {
    let dir = tempfile::tempdir().unwrap();
    run(Command::new(bin("fastrlap"))
        .args(["deploy", "systemd", "--out"])
        .arg(dir.path()));
    let mut units: Vec<String> = ONBOARD
        .iter()
        .map(|u| format!("fastrlap-{u}@.service"))
        .collect();
    units.push("fastrlap-trainer@.service".into());
    for unit in units {
        let out = Command::new("systemd-analyze")
            .args(["security", "--offline=yes", "--no-pager"])
            .arg(dir.path().join(&unit))
            .output()
            .expect("systemd-analyze (scripts/setup.sh installs it)");
        let text = String::from_utf8_lossy(&out.stdout);
        let exposure: f64 = text
            .lines()
            .find_map(|l| {
                l.split_once("Overall exposure level for ")?
                    .1
                    .split(": ")
                    .nth(1)
            })
            .and_then(|rest| rest.split_whitespace().next()?.parse().ok())
            .unwrap_or_else(|| {
                panic!(
                    "no exposure for {unit}: {text}{}",
                    String::from_utf8_lossy(&out.stderr)
                )
            });
        eprintln!("{unit}: exposure {exposure}");
        assert!(
            exposure <= MOST_EXPOSURE,
            "{unit} rates {exposure} > {MOST_EXPOSURE}:\n{text}"
        );
    }
}
