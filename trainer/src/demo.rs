//! The demo buffer: the slow demonstration lap as transitions, half of every batch.
//!
//! The demo's ticks go through the same practising state machine as the car's (same
//! checkpoints, reward and observation), with the scripted driver's commands as actions,
//! so demo and online transitions mean the same thing.

use std::collections::HashMap;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use fastrlap_core::config::{CarConfig, ControllerConfig};
use fastrlap_core::messages::{FEATURE_DIM, FRAME_BYTES, Stamp, VehicleState};
use fastrlap_core::recording::Recording;
use fastrlap_inference::Encoder;
use fastrlap_practice::features::pose_features;
use fastrlap_practice::frames::FrameStack;
use fastrlap_practice::machine::{Options, Practice};
use fastrlap_practice::simulated::{in_process, state_of};
use fastrlap_sim::{CarInput, Drive, DriverKind, Scene, ScriptedDriver, Sim, SimParams};

use crate::replay::{Replay, Step, Transition, TransitionBuilder};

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

/// The demo lap's transitions, in a buffer of their own.
pub fn demo_replay(
    ticks: &[DemoTick],
    controller: &ControllerConfig,
    car: &CarConfig,
    checkpoints: Vec<[f32; 2]>,
    options: Options,
    seed: u64,
) -> Replay {
    let transitions = demo_transitions(ticks, controller, car, checkpoints, options, seed);
    let mut demo = Replay::new(transitions.len().max(1));
    for t in &transitions {
        demo.push(t);
    }
    demo
}

/// The demo lap's transitions: its ticks through the practising state machine.
pub fn demo_transitions(
    ticks: &[DemoTick],
    controller: &ControllerConfig,
    car: &CarConfig,
    checkpoints: Vec<[f32; 2]>,
    options: Options,
    seed: u64,
) -> Vec<Transition> {
    let mut out = Vec::with_capacity(ticks.len());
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
            flags: tick.step_flags(policy),
        };
        out.extend(builder.push(step));
    }
    out
}

/// What an in-process car sees each tick: its features from the encoder on its frames (or,
/// `state_based`, from its pose estimate), as the encoder service computes them.
pub struct Eyes {
    encoder: Encoder,
    stack: FrameStack,
    frame: Vec<u8>,
    state_based: bool,
}

impl Eyes {
    pub fn new(encoder: Encoder, state_based: bool) -> Eyes {
        Eyes {
            encoder,
            stack: FrameStack::default(),
            frame: vec![0u8; FRAME_BYTES],
            state_based,
        }
    }

    /// The features of step `seq` of `sim`, into `out`.
    pub fn features(&mut self, sim: &mut Sim, seq: u64, out: &mut Vec<f32>) -> Result<()> {
        out.clear();
        if self.state_based {
            out.resize(FEATURE_DIM, 0.0);
            pose_features(sim.reading().pose.map(|x| x as f32), out);
            return Ok(());
        }
        sim.render(&mut self.frame);
        self.stack.push(&self.frame, in_process(seq, sim));
        self.stack.write_input(self.encoder.input_mut());
        out.extend_from_slice(self.encoder.run()?);
        Ok(())
    }
}

/// Inverse of the action mapping, for a scripted driver's input.
pub fn action_of_input(input: &CarInput, car: &CarConfig) -> [f32; 2] {
    let speed = match input.drive {
        Drive::Speed(v) => v as f32,
        Drive::Coast => 0.0,
    };
    action_of(speed, input.steering as f32, car)
}

/// A scripted driver's input as the car gets it through the command topic: speed and
/// steering as f32, coasting as a speed of 0.
fn as_commanded(input: &CarInput) -> CarInput {
    let speed = match input.drive {
        Drive::Speed(v) => v as f32,
        Drive::Coast => 0.0,
    };
    CarInput {
        drive: Drive::Speed(f64::from(speed)),
        steering: f64::from(input.steering as f32),
    }
}

/// The demo lap driven in process.
pub struct DemoLap {
    /// The pose estimates (for checkpoints).
    pub poses: Vec<[f32; 2]>,
    pub ticks: Vec<DemoTick>,
    pub lap_s: f64,
}

/// Drives the demo lap in process, as `fastrlap demo` drives it through the services:
/// the simulator with noise seed `seed`, the scripted demo driver, `eyes` on its frames.
pub fn drive_demo_lap(
    scene: &Arc<Scene>,
    params: &SimParams,
    eyes: &mut Eyes,
    car: &CarConfig,
    seed: u64,
) -> Result<DemoLap> {
    let mut sim = Sim::new(scene.clone(), params.clone(), seed);
    let mut driver = ScriptedDriver::new(
        DriverKind::Demo,
        &scene.world,
        &params.car,
        f64::from(car.max_speed),
    );
    let mut poses = Vec::new();
    let mut ticks = Vec::new();
    let mut features = Vec::with_capacity(FEATURE_DIM);
    let mut seq = 0;
    // Each frame and its command, up to and with the first frame after the lap (as the
    // sensors service publishes it before it stops).
    loop {
        eyes.features(&mut sim, seq, &mut features)?;
        let state = state_of(&sim, seq);
        poses.push([state.pose[0], state.pose[1]]);
        let input = driver.command(&scene.world, sim.car(), sim.car_params());
        ticks.push(DemoTick {
            state,
            features: features.clone(),
            action: action_of_input(&input, car),
        });
        if !sim.lap_times().is_empty() {
            break;
        }
        if sim.time() > 900.0 {
            bail!("the demo driver did not finish a lap");
        }
        sim.step(as_commanded(&input));
        seq += 1;
    }
    Ok(DemoLap {
        poses,
        ticks,
        lap_s: sim.lap_times()[0],
    })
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
            fastrlap_practice::features::pose_features(state.pose, &mut f);
            f
        } else {
            stack.push(
                &frame.rgb,
                Stamp {
                    seq: state.seq,
                    capture_ns: state.capture_ns,
                    instance: state.instance,
                },
            );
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
                    instance: state.instance,
                },
                sensor_time_ns: (state.sensor_time_s * 1e9).round() as u64,
                accel: state.accel,
                accel_peak_horizontal: state.accel_peak_horizontal,
                gyro: state.gyro,
                velocity: state.velocity,
                pose: state.pose,
                wheel_speed: state.wheel_speed,
                estop: u32::from(state.estop),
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
