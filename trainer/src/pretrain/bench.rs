//! `fastrlap-trainer bench pretrain`: IQL updates per second of the encoder's pre-training
//! at its defaults, on random frames of the car's size (the update's cost does not depend
//! on what the frames show).

use super::*;

/// What the pre-training bench measured.
#[derive(Debug, Clone, Serialize)]
pub struct PretrainBenchReport {
    pub updates_per_s: f64,
    pub updates: u64,
    pub seconds: f64,
    pub threads: usize,
    /// Transitions per update.
    pub batch: usize,
}

impl PretrainBenchReport {
    pub fn text(&self) -> String {
        format!(
            "IQL pre-training (batch {}, {ENSEMBLE} critics, the {}x{} encoder) on {} threads: \
             {:.2} updates/s ({} updates in {:.1} s)",
            self.batch,
            IMAGE_SIZE,
            IMAGE_SIZE,
            self.threads,
            self.updates_per_s,
            self.updates,
            self.seconds
        )
    }
}

/// `n` transitions of uniform noise in the inputs' ranges.
pub(super) fn random_batch(n: usize, rng: &mut impl Rng) -> Batch {
    let mut uniform = |len: usize, lo: f32, hi: f32| -> Vec<f32> {
        (0..len).map(|_| rng.random_range(lo..hi)).collect()
    };
    let actions = uniform(n * ACTIONS, -0.9, 0.9);
    Batch {
        frames: uniform(n * FRAME_VALUES, 0.0, 1.0),
        next_frames: uniform(n * FRAME_VALUES, 0.0, 1.0),
        proprio: uniform(n * PROPRIO, -1.0, 1.0),
        next_proprio: uniform(n * PROPRIO, -1.0, 1.0),
        unsquashed: Batch::unsquash(&actions),
        actions,
        rewards: uniform(n, -1.0, 1.0),
    }
}

/// Runs the bench on `threads` threads for `seconds` (after two warm-up updates).
pub fn bench(seconds: f64, threads: usize) -> Result<PretrainBenchReport> {
    crate::bench::pool(threads)?.install(|| {
        let config = PretrainConfig::default();
        let mut learner = Learner::new(config.clone());
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let batches: Vec<Batch> = (0..2)
            .map(|_| random_batch(config.batch, &mut rng))
            .collect();
        for b in &batches {
            learner.update(b, &mut rng)?;
        }
        let (n, secs) = crate::bench::repeat_for(seconds, |i| {
            learner
                .update(&batches[i % batches.len()], &mut rng)
                .map(drop)
        })?;
        Ok(PretrainBenchReport {
            updates_per_s: n as f64 / secs,
            updates: n,
            seconds: secs,
            threads,
            batch: config.batch,
        })
    })
}
