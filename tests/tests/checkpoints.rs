//! Checkpoints picked from a recorded demo lap on each shipped track.

use fastrlap_core::recording::Recording;
use fastrlap_e2e::{TestCar, root};
use fastrlap_practice::checkpoints::Checkpoints;

#[test]
fn checkpoints_from_the_demo_lap_of_every_shipped_track() {
    for (name, spacing, expected) in [
        ("indoor-c", None, 3),
        ("indoor-b", None, 4),
        ("outdoor-d", Some("10"), 6),
        ("sim-f", None, 4),
    ] {
        let car = TestCar::new("cp");
        let track = root().join(format!("tracks/{name}.toml"));
        let demo = car.path("demo");
        car.fastrlap(
            &["demo"],
            &[
                "--track",
                track.to_str().unwrap(),
                "--out",
                demo.to_str().unwrap(),
            ],
        );
        let mcap = demo.join("demo.mcap");
        let out = car.path("cp.toml");
        let mut args = vec![
            "--demo",
            mcap.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--car",
            car.name.as_str(),
        ];
        if let Some(s) = spacing {
            args.extend(["--spacing", s]);
        }
        let config = car.config.to_str().unwrap().to_string();
        let mut cmd = std::process::Command::new(fastrlap_e2e::bin("fastrlap"));
        cmd.arg("checkpoints")
            .args(&args)
            .args(["--config", &config]);
        let o = cmd.output().unwrap();
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );

        let cp = Checkpoints::load(&out).unwrap();
        assert_eq!(cp.points.len(), expected, "{name}: {:?}", cp.points);
        // indoor-c's checkpoints before and after its first hairpin are about 5 m apart:
        // the command says they are reached within less than the configured 3 m.
        if name == "indoor-c" {
            let said = String::from_utf8_lossy(&o.stdout);
            assert!(said.contains("each reached within 2."), "{said}");
        }
        // From the pose estimates: in the odometry frame, the start is the origin.
        assert!(
            cp.points[0][0].hypot(cp.points[0][1]) < 0.3,
            "{name}: {:?}",
            cp.points[0]
        );
        let rec = Recording::read(&mcap, Some(&car.name), false).unwrap();
        let path: Vec<[f32; 2]> = rec.states.iter().map(|s| [s.pose[0], s.pose[1]]).collect();
        let length: f32 = path
            .windows(2)
            .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
            .sum();
        for p in &cp.points {
            let on_path = path
                .iter()
                .map(|q| (q[0] - p[0]).hypot(q[1] - p[1]))
                .fold(f32::MAX, f32::min);
            assert!(
                on_path < 0.05,
                "{name}: checkpoint {p:?} is not on the demo path"
            );
        }
        // Roughly evenly spread along the lap (each may move by a quarter of the spacing).
        let step = length / expected as f32;
        let mut around: Vec<f32> = cp
            .points
            .iter()
            .map(|p| {
                let i = path.iter().position(|q| q == p).unwrap();
                path[..=i]
                    .windows(2)
                    .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
                    .sum::<f32>()
            })
            .collect();
        around.push(length);
        for w in around.windows(2) {
            let gap = w[1] - w[0];
            assert!(
                gap > 0.45 * step && gap < 1.55 * step,
                "{name}: gap {gap:.1} m for spacing {step:.1} m"
            );
        }
    }
}
