//! The scripted drivers on every shipped track: the demo lap always completes without a
//! collision, and the expert is much faster.

use std::sync::Arc;

use fastrlap_sim::drivers::DEFAULT_MAX_SPEED;
use fastrlap_sim::{DriverKind, Scene, ScriptedDriver, Sim, SimParams, Track};

const TRACKS: [&str; 4] = ["indoor-c", "indoor-b", "outdoor-d", "sim-f"];

/// Lap times and collisions of `laps` laps.
fn drive(name: &str, kind: DriverKind, laps: usize, seed: u64) -> (Vec<f64>, u32) {
    let path = format!("{}/../../tracks/{name}.toml", env!("CARGO_MANIFEST_DIR"));
    let track = Track::load(&path).expect("shipped track");
    let params = SimParams::default();
    let scene = Arc::new(Scene::new(track, &params.camera));
    let mut driver = ScriptedDriver::new(kind, &scene.world, &params.car, DEFAULT_MAX_SPEED);
    let mut sim = Sim::new(scene.clone(), params, seed);
    while sim.lap_times().len() < laps {
        assert!(
            sim.time() < 200.0 * laps as f64,
            "{name}: {kind:?} did not finish"
        );
        let input = driver.command(&scene.world, sim.car(), sim.car_params());
        sim.step(input);
    }
    (sim.lap_times().to_vec(), sim.collisions())
}

#[test]
fn demo_completes_a_lap_without_collisions_on_every_track() {
    for name in TRACKS {
        let (laps, collisions) = drive(name, DriverKind::Demo, 1, 3);
        assert_eq!(collisions, 0, "{name}: demo collided");
        assert!(
            laps[0] > 10.0,
            "{name}: demo lap {:.1} s is not slow",
            laps[0]
        );
    }
}

#[test]
fn expert_is_at_least_forty_percent_faster_on_every_track() {
    for name in TRACKS {
        let (demo, _) = drive(name, DriverKind::Demo, 1, 3);
        let (expert, collisions) = drive(name, DriverKind::Expert, 3, 3);
        assert_eq!(collisions, 0, "{name}: expert collided");
        for lap in &expert {
            assert!(
                *lap <= 0.6 * demo[0],
                "{name}: expert lap {lap:.1} s vs demo {:.1} s",
                demo[0]
            );
        }
    }
}
