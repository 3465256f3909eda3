//! Goal relabelling: which transitions a batch holds and which state is their goal (half
//! from the drive's future, half at random from the same drive).

use super::*;

/// One sampled transition: drive `drive`, step `i` -> `i + 1`, goal the pose of step `goal`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    pub drive: usize,
    pub i: usize,
    pub goal: usize,
    pub source: GoalSource,
}

/// Draws transitions uniformly over all drives' steps and relabels each with a goal.
#[derive(Debug, Clone)]
pub struct Relabeller {
    /// Cumulative transitions before each drive.
    pub(super) starts: Vec<usize>,
    pub(super) lengths: Vec<usize>,
    pub(super) future_goals: f64,
    pub(super) future: Geometric,
}

impl Relabeller {
    pub fn new(lengths: &[usize], future_goals: f64, future_mean_steps: f64) -> Result<Self> {
        let mut starts = Vec::with_capacity(lengths.len());
        let mut total = 0;
        for &n in lengths {
            starts.push(total);
            total += n.saturating_sub(1);
        }
        if total == 0 {
            bail!("the dataset holds no transitions");
        }
        let future = Geometric::new(1.0 / future_mean_steps.max(1.0))
            .map_err(|e| anyhow::anyhow!("future_mean_steps: {e}"))?;
        Ok(Relabeller {
            starts,
            lengths: lengths.to_vec(),
            future_goals,
            future,
        })
    }

    pub fn transitions(&self) -> usize {
        self.starts.last().copied().unwrap_or(0)
            + self.lengths.last().copied().unwrap_or(0).saturating_sub(1)
    }

    pub fn sample(&self, rng: &mut impl Rng) -> Sample {
        let k = rng.random_range(0..self.transitions());
        let drive = self.starts.partition_point(|&s| s <= k) - 1;
        let i = k - self.starts[drive];
        let len = self.lengths[drive];
        if rng.random_bool(self.future_goals) {
            let ahead = 1 + self.future.sample(rng) as usize;
            Sample {
                drive,
                i,
                goal: (i + ahead).min(len - 1),
                source: GoalSource::Future,
            }
        } else {
            Sample {
                drive,
                i,
                goal: rng.random_range(0..len),
                source: GoalSource::Random,
            }
        }
    }
}
