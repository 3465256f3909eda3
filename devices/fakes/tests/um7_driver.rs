//! The UM7 driver against the fake UM7 on a pseudo-terminal.

use std::time::{Duration, Instant};

use fastrlap_fakes::FakeUm7;
use fastrlap_imu::G;
use fastrlap_imu::um7::{Um7, Um7Settings};

#[test]
fn broadcasts_become_imu_windows() {
    let dir = tempfile::tempdir().unwrap();
    let fake = FakeUm7::start(&dir.path().join("ttyUM7"), 0.5).unwrap();
    let um7 = Um7::start(Um7Settings {
        port: fake.path().to_path_buf(),
        baud: 115200,
    })
    .unwrap();
    let start = Instant::now();
    while um7.status().samples < 50 && start.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let status = um7.status();
    assert!(status.link.connected && status.samples >= 50, "{status:?}");
    assert_eq!(status.rejected, 0);
    let w = um7.take();
    assert!(w.samples > 0);
    assert!((w.accel[2] - G).abs() < 1e-4, "{w:?}");
    assert!((w.gyro[2] - 0.5).abs() < 1e-4, "{w:?}");
    assert!(w.peak_horizontal < 1e-6);
    // Unplugged: a fault.
    drop(fake);
    let start = Instant::now();
    while um7.status().link.connected && start.elapsed() < Duration::from_secs(15) {
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(!um7.status().link.connected);
    assert!(um7.status().link.last_fault.is_some());
}
