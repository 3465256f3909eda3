//! The demo buffer is the same whether the demo lap is driven in process (`fastrlap
//! experiment`) or through the services and read back from its recording (`fastrlap demo`,
//! then `fastrlap-trainer serve --demo`): the same frames, states, actions and so the same
//! transitions.

use std::sync::Arc;

use fastrlap_core::config::Config;
use fastrlap_core::recording::Recording;
use fastrlap_e2e::{TestCar, track};
use fastrlap_inference::Runtime;
use fastrlap_practice::Options;
use fastrlap_practice::checkpoints::extract;
use fastrlap_practice::simulated::car_sim_params;
use fastrlap_sim::{Scene, Track};
use fastrlap_trainer::demo::{Eyes, demo_transitions, drive_demo_lap, ticks_from_recording};

#[test]
fn the_demo_buffer_is_the_same_in_process_and_through_the_services() {
    let car = TestCar::new("demo-buffer");
    let out = car.path("demo");
    car.fastrlap(
        &["demo"],
        &[
            "--track",
            &track("indoor-c"),
            "--out",
            out.to_str().unwrap(),
        ],
    );

    let config = Config::load(Some(&car.config)).unwrap();
    let car_config = config.car(&car.name).unwrap().clone();
    let runtime = Runtime::init(&config).unwrap();
    let model = config.resolve(&config.encoder.model);

    // Through the services: the recording, its frames through the encoder.
    let recording = Recording::read(&out.join("demo.mcap"), Some(&car.name), true).unwrap();
    let mut encoder = runtime.encoder(&model).unwrap();
    let recorded = ticks_from_recording(&recording, &mut encoder, false, &car_config).unwrap();

    // In process: the same simulator, seed and driver.
    let params = car_sim_params(&config, &car_config).unwrap();
    let scene = Arc::new(Scene::new(
        Track::load(std::path::Path::new(&track("indoor-c"))).unwrap(),
        &params.camera,
    ));
    let mut eyes = Eyes::new(runtime.encoder(&model).unwrap(), false);
    let lap = drive_demo_lap(&scene, &params, &mut eyes, &car_config, 0).unwrap();

    assert_eq!(lap.ticks.len(), recorded.len(), "ticks of the demo lap");
    let recorded_poses: Vec<[f32; 2]> = recorded
        .iter()
        .map(|t| [t.state.pose[0], t.state.pose[1]])
        .collect();
    assert_eq!(lap.poses, recorded_poses, "pose estimates");
    let checkpoints = extract(&lap.poses, None, config.controller.goal_radius_m).unwrap();
    let transitions = |ticks| {
        demo_transitions(
            ticks,
            &config.controller,
            &car_config,
            checkpoints.clone(),
            Options::default(),
            0,
        )
    };
    let in_process = transitions(&lap.ticks);
    let through_services = transitions(&recorded);
    assert!(in_process.len() > 200, "{} transitions", in_process.len());
    assert_eq!(in_process.len(), through_services.len());
    for (i, (a, b)) in in_process.iter().zip(&through_services).enumerate() {
        assert_eq!(a, b, "transition {i} differs");
    }
}
