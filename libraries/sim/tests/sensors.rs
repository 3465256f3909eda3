//! Sensor readings: gravity on the accelerometer, small bias and noise, a pose estimate
//! that starts at the odometry origin and drifts only boundedly.

use std::sync::Arc;

use fastrlap_sim::car::GRAVITY;
use fastrlap_sim::drivers::DEFAULT_MAX_SPEED;
use fastrlap_sim::geometry::{Vec2, wrap_angle};
use fastrlap_sim::{CarInput, DriverKind, Scene, ScriptedDriver, Sim, SimParams, Track};

fn sim_on(name: &str, seed: u64) -> Sim {
    let path = format!("{}/../../tracks/{name}.toml", env!("CARGO_MANIFEST_DIR"));
    let track = Track::load(&path).expect("shipped track");
    let params = SimParams::default();
    let scene = Arc::new(Scene::new(track, &params.camera));
    Sim::new(scene, params, seed)
}

#[test]
fn at_rest_the_imu_reads_gravity_bias_and_noise() {
    let mut sim = sim_on("indoor-c", 5);
    let mut sum = [0.0; 3];
    let n = 300;
    for _ in 0..n {
        sim.step(CarInput::STOP);
        let r = sim.reading();
        for (s, a) in sum.iter_mut().zip(r.accel) {
            *s += a;
        }
        assert!(r.gyro[2].abs() < 0.05);
        assert!(r.accel_peak_horizontal < 2.0, "no spike at rest");
    }
    let mean = sum.map(|s| s / n as f64);
    assert!((mean[2] - GRAVITY).abs() < 0.3, "gravity on z: {mean:?}");
    assert!(
        mean[0].abs() < 0.3 && mean[1].abs() < 0.3,
        "bias only: {mean:?}"
    );
    let v = sim.reading().velocity;
    assert!(v[0].abs() < 0.15 && v[1].abs() < 0.15);
}

#[test]
fn the_pose_estimate_starts_at_the_origin_and_drifts_boundedly() {
    let mut sim = sim_on("outdoor-d", 11);
    let p = sim.reading().pose;
    assert!(
        p[0].hypot(p[1]) < 0.1 && p[2].abs() < 0.05,
        "starts at the odometry origin: {p:?}"
    );
    let scene = sim.scene().clone();
    let start = scene.world.track.start;
    let params = sim.params().clone();
    let mut driver = ScriptedDriver::new(
        DriverKind::Expert,
        &scene.world,
        &params.car,
        DEFAULT_MAX_SPEED,
    );
    let (s0, c0) = start[2].sin_cos();
    let mut worst: f64 = 0.0;
    let mut sum_sq = 0.0;
    let steps = 3000;
    for _ in 0..steps {
        let input = driver.command(&scene.world, sim.car(), sim.car_params());
        sim.step(input);
        let truth = sim.car();
        let d = truth.position - Vec2::new(start[0], start[1]);
        let local = Vec2::new(c0 * d.x + s0 * d.y, -s0 * d.x + c0 * d.y);
        let est = sim.reading().pose;
        let err = (Vec2::new(est[0], est[1]) - local).norm();
        assert!(wrap_angle(est[2] - (truth.yaw - start[2])).abs() < 0.1);
        worst = worst.max(err);
        sum_sq += err * err;
    }
    let rms = (sum_sq / steps as f64).sqrt();
    assert!(
        rms > 0.01,
        "the estimate is not ground truth: rms {rms:.3} m"
    );
    assert!(
        worst < 1.5,
        "drift stays bounded over five minutes: worst {worst:.2} m"
    );
}

#[test]
fn the_shipped_config_lists_the_defaults() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/sim.toml");
    let text = std::fs::read_to_string(path).expect("config/sim.toml");
    let params: SimParams = toml::from_str(&text).expect("valid config");
    assert_eq!(params, SimParams::default());
}
