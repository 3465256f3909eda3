//! Transitions: assembled from consecutive step records, kept in ring buffers, sampled half
//! from the online buffer and half from the demo lap.

use fastrlap_core::messages::{ACTION_DIM, FEATURE_DIM, PROPRIO_DIM, step_flags};
use rand::RngExt;

use crate::agent::Batch;

/// One control tick as the trainer needs it (a step record without its bus stamp).
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub step: u64,
    pub features: Vec<f32>,
    pub proprio: [f32; PROPRIO_DIM],
    pub action: [f32; ACTION_DIM],
    /// Reward of the transition into this step.
    pub reward: f32,
    pub flags: u32,
}

/// (s, a, r, s', mask).
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    pub features: Vec<f32>,
    pub proprio: [f32; PROPRIO_DIM],
    pub action: [f32; ACTION_DIM],
    pub reward: f32,
    pub next_features: Vec<f32>,
    pub next_proprio: [f32; PROPRIO_DIM],
    pub mask: f32,
}

/// Pairs consecutive steps into transitions.
///
/// A transition leads from a step whose action the policy chose to the very next step of
/// the same episode; none crosses an episode start, a gap in the step counter, or comes out
/// of a scripted recovery. Arriving in a terminal state (a crash) cuts the bootstrap
/// (mask 0); a truncation (stuck) keeps it, as the authors' release does.
#[derive(Debug, Default)]
pub struct TransitionBuilder {
    prev: Option<Step>,
}

impl TransitionBuilder {
    pub fn push(&mut self, step: Step) -> Option<Transition> {
        let out = match &self.prev {
            Some(p)
                if p.flags & step_flags::POLICY_ACTION != 0
                    && step.step == p.step + 1
                    && step.flags & step_flags::EPISODE_START == 0 =>
            {
                Some(Transition {
                    features: p.features.clone(),
                    proprio: p.proprio,
                    action: p.action,
                    reward: step.reward,
                    next_features: step.features.clone(),
                    next_proprio: step.proprio,
                    mask: if step.flags & step_flags::TERMINAL != 0 {
                        0.0
                    } else {
                        1.0
                    },
                })
            }
            _ => None,
        };
        self.prev = Some(step);
        out
    }
}

/// A fixed-capacity ring of transitions; the oldest is overwritten when full.
#[derive(Debug, Clone)]
pub struct Replay {
    capacity: usize,
    len: usize,
    next: usize,
    features: Vec<f32>,
    proprio: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_features: Vec<f32>,
    next_proprio: Vec<f32>,
    masks: Vec<f32>,
    /// Transitions ever added.
    pub added: u64,
}

impl Replay {
    pub fn new(capacity: usize) -> Replay {
        assert!(capacity > 0);
        Replay {
            capacity,
            len: 0,
            next: 0,
            features: vec![0.0; capacity * FEATURE_DIM],
            proprio: vec![0.0; capacity * PROPRIO_DIM],
            actions: vec![0.0; capacity * ACTION_DIM],
            rewards: vec![0.0; capacity],
            next_features: vec![0.0; capacity * FEATURE_DIM],
            next_proprio: vec![0.0; capacity * PROPRIO_DIM],
            masks: vec![0.0; capacity],
            added: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn push(&mut self, t: &Transition) {
        let i = self.next;
        let put = |dst: &mut Vec<f32>, w: usize, src: &[f32]| {
            dst[i * w..(i + 1) * w].copy_from_slice(src)
        };
        put(&mut self.features, FEATURE_DIM, &t.features);
        put(&mut self.proprio, PROPRIO_DIM, &t.proprio);
        put(&mut self.actions, ACTION_DIM, &t.action);
        self.rewards[i] = t.reward;
        put(&mut self.next_features, FEATURE_DIM, &t.next_features);
        put(&mut self.next_proprio, PROPRIO_DIM, &t.next_proprio);
        self.masks[i] = t.mask;
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.added += 1;
    }

    /// Appends row `i` to `batch`.
    fn copy_row(&self, i: usize, batch: &mut Batch) {
        fn get(src: &[f32], w: usize, i: usize) -> &[f32] {
            &src[i * w..(i + 1) * w]
        }
        let get = |src, w| get(src, w, i);
        batch
            .features
            .extend_from_slice(get(&self.features, FEATURE_DIM));
        batch
            .proprio
            .extend_from_slice(get(&self.proprio, PROPRIO_DIM));
        batch
            .actions
            .extend_from_slice(get(&self.actions, ACTION_DIM));
        batch.rewards.push(self.rewards[i]);
        batch
            .next_features
            .extend_from_slice(get(&self.next_features, FEATURE_DIM));
        batch
            .next_proprio
            .extend_from_slice(get(&self.next_proprio, PROPRIO_DIM));
        batch.masks.push(self.masks[i]);
    }
}

/// A batch drawn with replacement: rows alternate between `online` and `demo` (so every
/// contiguous minibatch is half demo), or all online when there is no demo.
pub fn sample_mixed(
    online: &Replay,
    demo: Option<&Replay>,
    size: usize,
    rng: &mut impl rand::Rng,
) -> Batch {
    assert!(!online.is_empty(), "sampling an empty buffer");
    let mut batch = Batch::default();
    for k in 0..size {
        let buffer = match demo {
            Some(d) if !d.is_empty() && k % 2 == 1 => d,
            _ => online,
        };
        let i = rng.random_range(0..buffer.len());
        buffer.copy_row(i, &mut batch);
    }
    batch
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn step(n: u64, flags: u32, reward: f32) -> Step {
        Step {
            step: n,
            features: vec![n as f32; FEATURE_DIM],
            proprio: [n as f32; PROPRIO_DIM],
            action: [0.1 * n as f32, 0.0],
            reward,
            flags,
        }
    }

    const P: u32 = step_flags::POLICY_ACTION;

    #[test]
    fn no_transition_crosses_a_boundary() {
        let mut b = TransitionBuilder::default();
        let mut out = Vec::new();
        let steps = [
            step(0, P | step_flags::EPISODE_START, 0.0),
            step(1, P, 1.0),
            step(2, step_flags::COLLISION | step_flags::TERMINAL, -7.0),
            step(3, step_flags::RECOVERING, 0.0),
            step(4, step_flags::RECOVERING, 0.0),
            step(5, P | step_flags::EPISODE_START, 0.0),
            step(6, P, 2.0),
            // a gap in the step counter (records lost)
            step(8, P, 3.0),
            step(9, step_flags::STUCK | step_flags::TRUNCATED, -10.0),
        ];
        for s in steps {
            out.extend(b.push(s));
        }
        let pairs: Vec<(f32, f32, f32, f32)> = out
            .iter()
            .map(|t| (t.features[0], t.next_features[0], t.reward, t.mask))
            .collect();
        assert_eq!(
            pairs,
            vec![
                (0.0, 1.0, 1.0, 1.0),
                (1.0, 2.0, -7.0, 0.0),
                (5.0, 6.0, 2.0, 1.0),
                (8.0, 9.0, -10.0, 1.0),
            ]
        );
        assert!((out[0].action[0] - 0.0).abs() < 1e-6 && (out[1].action[0] - 0.1).abs() < 1e-6);
    }

    fn filled(value: f32, n: usize) -> Replay {
        let mut r = Replay::new(100);
        for _ in 0..n {
            r.push(&Transition {
                features: vec![value; FEATURE_DIM],
                proprio: [value; PROPRIO_DIM],
                action: [value; ACTION_DIM],
                reward: value,
                next_features: vec![value; FEATURE_DIM],
                next_proprio: [value; PROPRIO_DIM],
                mask: 1.0,
            });
        }
        r
    }

    #[test]
    fn batches_are_half_demo() {
        let online = filled(1.0, 50);
        let demo = filled(2.0, 10);
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(0);
        let b = sample_mixed(&online, Some(&demo), 512, &mut rng);
        assert_eq!(b.len(), 512);
        for mini in 0..8 {
            let rows = &b.rewards[mini * 64..(mini + 1) * 64];
            assert_eq!(
                rows.iter().filter(|r| **r == 2.0).count(),
                32,
                "each minibatch is half demo"
            );
        }
        let b = sample_mixed(&online, None, 64, &mut rng);
        assert!(b.rewards.iter().all(|r| *r == 1.0));
    }

    #[test]
    fn the_ring_keeps_the_newest() {
        let mut r = filled(1.0, 100);
        assert_eq!(r.len(), 100);
        let t = Transition {
            features: vec![9.0; FEATURE_DIM],
            proprio: [9.0; PROPRIO_DIM],
            action: [9.0; ACTION_DIM],
            reward: 9.0,
            next_features: vec![9.0; FEATURE_DIM],
            next_proprio: [9.0; PROPRIO_DIM],
            mask: 0.0,
        };
        r.push(&t);
        assert_eq!(r.len(), 100);
        assert_eq!(r.rewards[0], 9.0);
        assert_eq!(r.added, 101);
    }
}
