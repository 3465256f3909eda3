//! Dataset steps as the networks' inputs, as the car's controller makes them: frame
//! stacks, proprioception with the goal, actions and the online reward.

use super::*;

/// Turns dataset steps into the networks' inputs, as the car's controller would.
pub(super) struct Inputs<'a> {
    pub(super) drives: &'a [Drive],
    pub(super) max_speed: f32,
    pub(super) max_yaw_rate: f32,
    /// The user's controller settings: the collision test and the reward.
    pub(super) controller: &'a ControllerConfig,
}

impl Inputs<'_> {
    pub(super) fn action(&self, d: &Drive, i: usize) -> [f32; ACTIONS] {
        let c = &d.commands[i];
        [
            (c.speed / self.max_speed).clamp(-1.0, 1.0),
            (c.steering / self.max_yaw_rate).clamp(-1.0, 1.0),
        ]
    }

    pub(super) fn proprio(&self, d: &Drive, i: usize, goal: [f32; 2]) -> [f32; PROPRIO] {
        let s = &d.states[i];
        let state = VehicleState {
            accel: s.accel,
            gyro: s.gyro,
            velocity: s.velocity,
            pose: s.pose,
            ..VehicleState::default()
        };
        let prev = if i > 0 {
            self.action(d, i - 1)
        } else {
            START_ACTION
        };
        proprio(&state, &goal_in_car_frame(s.pose, goal), prev)
    }

    /// The reward of step i -> i + 1 toward `goal`.
    pub(super) fn reward(&self, d: &Drive, i: usize, goal: [f32; 2]) -> f32 {
        let next = &d.states[i + 1];
        let recovering = d.commands[i].mode == MODE_RECOVER;
        let peak = next.accel_peak_horizontal;
        reward(
            next.velocity,
            &goal_in_car_frame(next.pose, goal),
            recovering,
            self.controller.collision(peak),
            &self.controller.reward,
        )
    }

    /// Frames i-2, i-1, i (the first repeated at a drive's start) as NHWC /255.
    pub(super) fn stack(&self, d: &Drive, i: usize, out: &mut [f32]) {
        let frames = [i.saturating_sub(2), i.saturating_sub(1), i].map(|k| d.frame(k));
        for (p, px) in out.chunks_exact_mut(ENCODER_CHANNELS).enumerate() {
            for (f, frame) in frames.iter().enumerate() {
                for k in 0..3 {
                    px[f * 3 + k] = f32::from(frame[p * 3 + k]) / 255.0;
                }
            }
        }
    }
}

/// A training batch, row-major.
pub(super) struct Batch {
    /// [n, 128, 128, 9] NHWC, /255.
    pub(super) frames: Vec<f32>,
    pub(super) next_frames: Vec<f32>,
    pub(super) proprio: Vec<f32>,
    pub(super) next_proprio: Vec<f32>,
    pub(super) actions: Vec<f32>,
    /// atanh of the actions (clipped inside (-1, 1)): the policy's Gaussian lives there.
    pub(super) unsquashed: Vec<f32>,
    pub(super) rewards: Vec<f32>,
}

/// Values of one stacked observation.
pub(super) const FRAME_VALUES: usize = IMAGE_SIZE * IMAGE_SIZE * ENCODER_CHANNELS;

impl Batch {
    pub(super) fn len(&self) -> usize {
        self.rewards.len()
    }

    /// Refuses a batch whose columns do not hold `len()` rows of the networks' widths.
    pub(super) fn check(&self) -> Result<()> {
        crate::engine::check_columns(
            self.len(),
            &[
                ("frames", &self.frames, FRAME_VALUES),
                ("next_frames", &self.next_frames, FRAME_VALUES),
                ("proprio", &self.proprio, PROPRIO),
                ("next_proprio", &self.next_proprio, PROPRIO),
                ("actions", &self.actions, ACTIONS),
                ("unsquashed", &self.unsquashed, ACTIONS),
            ],
        )
    }

    /// The Gaussian's value of each action: atanh, the actions clipped inside (-1, 1).
    pub(super) fn unsquash(actions: &[f32]) -> Vec<f32> {
        actions
            .iter()
            .map(|a| a.clamp(-0.999, 0.999).atanh())
            .collect()
    }
}

pub(super) fn build_batch(inputs: &Inputs, samples: &[Sample]) -> Batch {
    let n = samples.len();
    let mut frames = vec![0.0f32; n * FRAME_VALUES];
    let mut next_frames = vec![0.0f32; n * FRAME_VALUES];
    frames
        .par_chunks_mut(FRAME_VALUES)
        .zip(next_frames.par_chunks_mut(FRAME_VALUES))
        .zip(samples)
        .for_each(|((f, nf), s)| {
            let d = &inputs.drives[s.drive];
            inputs.stack(d, s.i, f);
            inputs.stack(d, s.i + 1, nf);
        });
    let mut proprio = Vec::with_capacity(n * PROPRIO);
    let mut next_proprio = Vec::with_capacity(n * PROPRIO);
    let mut actions = Vec::with_capacity(n * ACTIONS);
    let mut rewards = Vec::with_capacity(n);
    for s in samples {
        let d = &inputs.drives[s.drive];
        let g = d.states[s.goal].pose;
        let goal = [g[0], g[1]];
        proprio.extend_from_slice(&inputs.proprio(d, s.i, goal));
        next_proprio.extend_from_slice(&inputs.proprio(d, s.i + 1, goal));
        actions.extend_from_slice(&inputs.action(d, s.i));
        rewards.push(inputs.reward(d, s.i, goal));
    }
    Batch {
        frames,
        next_frames,
        proprio,
        next_proprio,
        unsquashed: Batch::unsquash(&actions),
        actions,
        rewards,
    }
}

pub(super) fn inputs_for<'a>(
    manifest: &Manifest,
    drives: &'a [Drive],
    controller: &'a ControllerConfig,
) -> Inputs<'a> {
    Inputs {
        drives,
        max_speed: manifest.vehicle.max_speed as f32,
        max_yaw_rate: manifest.vehicle.max_yaw_rate as f32,
        controller,
    }
}
