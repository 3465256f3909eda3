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

/// A training batch as tensors.
pub(super) struct Batch {
    pub(super) frames: Tensor,
    pub(super) next_frames: Tensor,
    pub(super) proprio: Tensor,
    pub(super) next_proprio: Tensor,
    pub(super) actions: Tensor,
    /// atanh of the actions (clipped inside (-1, 1)): the policy's Gaussian lives there.
    pub(super) unsquashed: Tensor,
    pub(super) rewards: Tensor,
}

pub(super) fn build_batch(inputs: &Inputs, samples: &[Sample], device: &Device) -> Result<Batch> {
    let n = samples.len();
    let px = IMAGE_SIZE * IMAGE_SIZE * ENCODER_CHANNELS;
    let mut frames = vec![0.0f32; n * px];
    let mut next_frames = vec![0.0f32; n * px];
    frames
        .par_chunks_mut(px)
        .zip(next_frames.par_chunks_mut(px))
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
    let shape = (n, IMAGE_SIZE, IMAGE_SIZE, ENCODER_CHANNELS);
    Ok(Batch {
        frames: Tensor::from_vec(frames, shape, device)?,
        next_frames: Tensor::from_vec(next_frames, shape, device)?,
        proprio: Tensor::from_vec(proprio, (n, PROPRIO), device)?,
        next_proprio: Tensor::from_vec(next_proprio, (n, PROPRIO), device)?,
        unsquashed: Tensor::from_vec(
            actions
                .iter()
                .map(|a| a.clamp(-0.999, 0.999).atanh())
                .collect(),
            (n, ACTIONS),
            device,
        )?,
        actions: Tensor::from_vec(actions, (n, ACTIONS), device)?,
        rewards: Tensor::from_vec(rewards, n, device)?,
    })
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
