//! The demo buffer: the slow demonstration lap as transitions, half of every batch.
//!
//! The demo's ticks go through the same practising state machine as the car's (same
//! checkpoints, reward and observation), with the scripted driver's commands as actions,
//! so demo and online transitions mean the same thing.

use std::collections::HashMap;

use anyhow::{Context, Result, bail};
use fastrlap_controller::practice::{Options, Practice};
use fastrlap_core::config::{CarConfig, ControllerConfig};
use fastrlap_core::messages::{FEATURE_DIM, Stamp, VehicleState, step_flags};
use fastrlap_core::recording::Recording;
use fastrlap_encoder::FrameStack;
use fastrlap_inference::Encoder;

use crate::replay::{Replay, Step, TransitionBuilder};

/// One tick of the demo lap: what the car sensed and saw, and the driver's action.
#[derive(Debug, Clone)]
pub struct DemoTick {
    pub state: VehicleState,
    pub features: Vec<f32>,
    pub action: [f32; 2],
}

/// The action (in [-1, 1]) that maps to this speed target and steering on `car`.
pub fn action_of(speed: f32, steering: f32, car: &CarConfig) -> [f32; 2] {
    [
        (2.0 * (speed - car.min_speed) / (car.max_speed - car.min_speed) - 1.0).clamp(-1.0, 1.0),
        (steering / car.max_steering).clamp(-1.0, 1.0),
    ]
}

/// The demo lap's transitions.
pub fn demo_replay(
    ticks: &[DemoTick],
    controller: &ControllerConfig,
    car: &CarConfig,
    checkpoints: Vec<[f32; 2]>,
    options: Options,
    seed: u64,
) -> Replay {
    let mut demo = Replay::new(ticks.len().max(1));
    let mut fsm = Practice::new(controller.clone(), car.clone(), checkpoints, options, seed);
    let mut builder = TransitionBuilder::default();
    for (n, t) in ticks.iter().enumerate() {
        let tick = fsm.observe(t.state.sensor_time_ns as f64 * 1e-9, &t.state);
        let policy = tick.policy;
        fsm.decide(&tick, policy.then_some(t.action));
        let step = Step {
            step: n as u64,
            features: t.features.clone(),
            proprio: tick.proprio,
            action: t.action,
            reward: tick.reward,
            flags: tick.flags | if policy { step_flags::POLICY_ACTION } else { 0 },
        };
        if let Some(tr) = builder.push(step) {
            demo.push(&tr);
        }
    }
    demo
}

/// The ticks of a recorded demo lap (`fastrlap demo`): each frame with its state, its
/// features from `encoder` (or, `state_based`, from the pose estimate as the car's encoder
/// service computes them then), and the command that answered it.
pub fn ticks_from_recording(
    recording: &Recording,
    encoder: &mut Encoder,
    state_based: bool,
    car: &CarConfig,
) -> Result<Vec<DemoTick>> {
    let states: HashMap<u64, &fastrlap_core::recording::StateRecord> =
        recording.states.iter().map(|s| (s.capture_ns, s)).collect();
    let commands: HashMap<u64, &fastrlap_core::recording::CommandRecord> = recording
        .commands
        .iter()
        .map(|c| (c.answers_capture_ns, c))
        .collect();
    let mut stack = FrameStack::default();
    let mut ticks = Vec::with_capacity(recording.frames.len());
    for frame in &recording.frames {
        let (Some(state), Some(command)) = (
            states.get(&frame.capture_ns),
            commands.get(&frame.capture_ns),
        ) else {
            continue;
        };
        if frame.rgb.len() != fastrlap_core::messages::FRAME_BYTES {
            bail!(
                "the demo's frames are {}x{}, the encoder needs 128x128",
                frame.width,
                frame.height
            );
        }
        let features = if state_based {
            let mut f = vec![0.0; FEATURE_DIM];
            fastrlap_core::messages::pose_features(state.pose, &mut f);
            f
        } else {
            stack.push(&frame.rgb, state.seq);
            stack.write_input(encoder.input_mut());
            encoder
                .run()
                .context("cannot encode a demo frame")?
                .to_vec()
        };
        debug_assert_eq!(features.len(), FEATURE_DIM);
        ticks.push(DemoTick {
            state: VehicleState {
                stamp: Stamp {
                    seq: state.seq,
                    capture_ns: state.capture_ns,
                },
                sensor_time_ns: (state.sensor_time_s * 1e9).round() as u64,
                accel: state.accel,
                accel_peak_horizontal: state.accel_peak_horizontal,
                gyro: state.gyro,
                velocity: state.velocity,
                pose: state.pose,
                wheel_speed: state.wheel_speed,
            },
            features,
            action: action_of(command.speed, command.steering, car),
        });
    }
    if ticks.len() < 10 {
        bail!(
            "the demo has {} frames with a state and a command: record it with `fastrlap demo`",
            ticks.len()
        );
    }
    Ok(ticks)
}
