//! The VESC driver against the fake VESC on a pseudo-terminal: the mapping of commands onto
//! the wire, the failsafe, and recovery from garbage and from an unplugged device.

use std::path::PathBuf;
use std::time::Duration;

use fastrlap_fakes::{FakeVesc, Trouble};
use fastrlap_vesc::{FwVersion, Setpoint, Vesc, VescSettings};

/// Generous: these run on slow, busy machines.
const PATIENCE: Duration = Duration::from_secs(15);

fn fw() -> FwVersion {
    FwVersion {
        major: 6,
        minor: 2,
        hw_name: "60".into(),
    }
}

fn settings(port: PathBuf) -> VescSettings {
    VescSettings {
        port,
        baud: 115200,
        erpm_per_mps: 4200.0,
        servo_center: 0.42,
        servo_per_rad: -0.8,
        brake_current_a: 20.0,
        timeout: Duration::from_millis(300),
        poll_hz: 100.0,
        imu: true,
    }
}

fn setup() -> (tempfile::TempDir, FakeVesc, Vesc) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ttyVESC");
    let fake = FakeVesc::start(&path, fw(), 4200.0).unwrap();
    let vesc = Vesc::start(settings(path)).unwrap();
    assert!(vesc.wait_connected(PATIENCE), "{:?}", vesc.status());
    (dir, fake, vesc)
}

/// Sets `setpoint` every 20 ms until `what` holds of the fake's log (or patience runs out).
fn drive_until(
    vesc: &Vesc,
    fake: &FakeVesc,
    setpoint: Setpoint,
    what: impl Fn(&fastrlap_fakes::FakeVescLog) -> bool,
) -> bool {
    let until = std::time::Instant::now() + PATIENCE;
    while std::time::Instant::now() < until {
        vesc.set(setpoint);
        if what(&fake.log()) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

#[test]
fn connects_reads_the_firmware_and_maps_commands() {
    let (_dir, fake, vesc) = setup();
    let status = vesc.status();
    assert_eq!(status.fw, Some(fw()));
    assert!(fake.log().fw_version >= 1);

    let drive = Setpoint::Drive {
        speed: 1.5,
        steering: 0.1,
    };
    let servo = 0.42 - 0.8 * 0.1;
    assert!(
        drive_until(&vesc, &fake, drive, |l| l.last_rpm == Some(6300)
            && l.last_servo.is_some_and(|s| (s - servo).abs() < 1e-3)
            && !l.braking),
        "{:?}",
        fake.log()
    );
    // The wheel speed read back follows the motor model towards 1.5 m/s.
    assert!(
        drive_until(&vesc, &fake, drive, |_| vesc
            .wheel_speed(Duration::from_secs(1))
            .is_some_and(|v| (v - 1.5).abs() < 0.05)),
        "wheel speed {:?}",
        vesc.wheel_speed(Duration::from_secs(1))
    );
    let status = vesc.status();
    assert!(status.values_received > 0 && status.imu_received > 0);
    // The IMU window: the fake's accelerometer reads 1 g up.
    let imu = vesc.take_imu();
    assert!(imu.samples > 0);
    assert!((imu.accel[2] - 9.80665).abs() < 1e-3, "{imu:?}");
    assert_eq!(status.decode.rejected(), 0, "{:?}", status.decode);
}

#[test]
fn a_stale_setpoint_brakes_with_the_configured_current() {
    let (_dir, fake, vesc) = setup();
    let drive = Setpoint::Drive {
        speed: 1.0,
        steering: 0.0,
    };
    assert!(drive_until(&vesc, &fake, drive, |l| l.last_rpm == Some(4200)));
    // No new setpoint: after the 300 ms timeout the driver sends the brake.
    assert!(
        fake.wait_for(PATIENCE, |l| l.braking && l.last_brake_a == Some(20.0)),
        "{:?}",
        fake.log()
    );
    assert!(
        fake.wait_for(PATIENCE, |l| l.last_servo == Some(0.42)),
        "{:?}",
        fake.log()
    );
    // An explicit brake too.
    assert!(drive_until(&vesc, &fake, drive, |l| !l.braking));
    assert!(drive_until(&vesc, &fake, Setpoint::Brake, |l| l.braking));
}

#[test]
fn a_setpoint_given_for_a_while_brakes_by_itself_when_it_runs_out() {
    let (_dir, fake, vesc) = setup();
    let drive = Setpoint::Drive {
        speed: 1.0,
        steering: 0.0,
    };
    assert!(drive_until(&vesc, &fake, drive, driving));
    // Fresh for 50 ms only, far less than the driver's own 300 ms timeout.
    let given = std::time::Instant::now();
    vesc.set_for(drive, Duration::from_millis(50));
    assert!(fake.wait_for(PATIENCE, |l| l.braking), "{:?}", fake.log());
    let held = fake.log().braking_since.unwrap().duration_since(given);
    assert!(
        held < Duration::from_millis(300),
        "held {held:?}: the driver's timeout, not the setpoint's"
    );
}

fn driving(l: &fastrlap_fakes::FakeVescLog) -> bool {
    l.last_rpm == Some(4200) && !l.braking
}

#[test]
fn garbage_is_a_fault_and_the_driver_recovers() {
    let (_dir, fake, vesc) = setup();
    let drive = Setpoint::Drive {
        speed: 1.0,
        steering: 0.0,
    };
    assert!(drive_until(&vesc, &fake, drive, |l| !l.braking));
    fake.make(Trouble::Garbage(Duration::from_secs(2)));
    let until = std::time::Instant::now() + PATIENCE;
    while vesc.status().link.connected && std::time::Instant::now() < until {
        std::thread::sleep(Duration::from_millis(10));
    }
    let status = vesc.status();
    assert!(!status.link.connected, "garbage went unnoticed");
    assert!(
        status.link.faults >= 1 && status.link.last_fault.is_some(),
        "{status:?}"
    );
    assert!(status.decode.rejected() > 0, "{:?}", status.decode);
    // Back to normal: connected, and driving again once told to after the reconnect.
    assert!(vesc.wait_connected(PATIENCE), "{:?}", vesc.status());
    assert!(drive_until(&vesc, &fake, drive, |l| l.last_rpm
        == Some(4200)
        && !l.braking));
}

#[test]
fn an_unplugged_vesc_for_five_seconds_is_one_fault_then_back_to_normal() {
    let (_dir, fake, vesc) = setup();
    let drive = Setpoint::Drive {
        speed: 0.5,
        steering: 0.0,
    };
    assert!(drive_until(&vesc, &fake, drive, |l| !l.braking));
    fake.make(Trouble::Vanish(Duration::from_secs(5)));
    let until = std::time::Instant::now() + PATIENCE;
    while vesc.status().link.connected && std::time::Instant::now() < until {
        vesc.set(drive);
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(!vesc.status().link.connected, "the unplug went unnoticed");
    let fault = vesc.status().link.last_fault.unwrap_or_default();
    assert!(fault.contains("hung up"), "{fault}");
    // The loss, then the retries that cannot open the path: each kind counted once.
    std::thread::sleep(Duration::from_secs(2));
    let faults = vesc.status().link.faults;
    assert!((1..=2).contains(&faults), "{:?}", vesc.status());
    assert!(vesc.wait_connected(PATIENCE), "{:?}", vesc.status());
    assert_eq!(fake.log().connections, 2);
    // After a reconnect the car brakes until a new setpoint arrives.
    assert!(fake.wait_for(PATIENCE, |l| l.braking));
    assert!(drive_until(&vesc, &fake, drive, |l| l.last_rpm
        == Some(2100)
        && !l.braking));
}

#[test]
fn dropping_the_driver_leaves_the_car_braked() {
    let (_dir, fake, vesc) = setup();
    let drive = Setpoint::Drive {
        speed: 1.0,
        steering: 0.2,
    };
    assert!(drive_until(&vesc, &fake, drive, |l| !l.braking));
    drop(vesc);
    assert!(fake.wait_for(PATIENCE, |l| l.braking), "{:?}", fake.log());
}

#[test]
fn no_device_at_the_path_is_a_fault_named_by_its_path() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ttyACM7");
    let vesc = Vesc::start(settings(path)).unwrap();
    let until = std::time::Instant::now() + PATIENCE;
    while vesc.status().link.last_fault.is_none() && std::time::Instant::now() < until {
        std::thread::sleep(Duration::from_millis(10));
    }
    let fault = vesc.status().link.last_fault.unwrap_or_default();
    assert!(fault.contains("ttyACM7"), "{fault}");
    assert!(!vesc.status().link.connected);
}
