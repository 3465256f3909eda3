//! The GPS driver against the fake receiver on a pseudo-terminal, in NMEA and in UBX.

use std::time::{Duration, Instant};

use fastrlap_fakes::FakeGps;
use fastrlap_gps::{Anchor, Gps, GpsSettings, Protocol};

#[test]
fn fixes_arrive_in_both_protocols_and_move_east_at_the_fakes_speed() {
    for protocol in [Protocol::Nmea, Protocol::Ubx] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ttyGPS");
        let (lat, lon) = (47.3769, 8.5417);
        let _fake = FakeGps::start(&path, protocol, lat, lon, 2.0).unwrap();
        let gps = Gps::start(GpsSettings {
            port: path,
            baud: 38400,
            protocol,
        })
        .unwrap();
        let start = Instant::now();
        let mut fixes = Vec::new();
        while fixes.len() < 20 && start.elapsed() < Duration::from_secs(30) {
            fixes.extend(gps.take_fixes());
            std::thread::sleep(Duration::from_millis(50));
        }
        assert!(fixes.len() >= 20, "{protocol:?}: {} fixes", fixes.len());
        let status = gps.status();
        assert!(
            status.link.connected && status.link.faults == 0,
            "{status:?}"
        );
        assert_eq!(status.rejected, 0, "{protocol:?}");
        assert!(fixes.iter().all(|f| f.valid && f.satellites == 14));
        // 10 solutions a second at 2 m/s east: 0.2 m apart, north unchanged; velocity east.
        let anchor = Anchor::new(lat, lon);
        let p: Vec<[f64; 2]> = fixes
            .iter()
            .map(|f| anchor.to_local(f.lat, f.lon))
            .collect();
        for w in p.windows(2) {
            assert!(
                (w[1][0] - w[0][0] - 0.2).abs() < 0.03,
                "{protocol:?}: {w:?}"
            );
            assert!(w[1][1].abs() < 0.03);
        }
        let with_velocity: Vec<[f64; 2]> = fixes.iter().filter_map(|f| f.vel_ne).collect();
        assert!(!with_velocity.is_empty(), "{protocol:?}: no velocity");
        for [vn, ve] in with_velocity {
            assert!(
                vn.abs() < 0.01 && (ve - 2.0).abs() < 0.01,
                "{protocol:?}: {vn} {ve}"
            );
        }
    }
}

#[test]
fn a_missing_receiver_is_a_fault_named_by_its_path() {
    let dir = tempfile::tempdir().unwrap();
    let gps = Gps::start(GpsSettings {
        port: dir.path().join("ttyGPS9"),
        baud: 38400,
        protocol: Protocol::Nmea,
    })
    .unwrap();
    let start = Instant::now();
    while gps.status().link.last_fault.is_none() && start.elapsed() < Duration::from_secs(15) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let fault = gps.status().link.last_fault.unwrap_or_default();
    assert!(fault.contains("ttyGPS9"), "{fault}");
}
