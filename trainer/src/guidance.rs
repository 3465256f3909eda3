//! Guidance from the demo lap beyond RLPD's half-demo batches (the paper has neither): the
//! actor cloned from the demo before practice (on by default, as the first-lap sweeps
//! measured it better), so that the car's first laps follow the demonstrated line instead
//! of an untrained actor's noise; and a prior toward the demo's actions in the actor's loss
//! that fades as the critics learn (off by default).
//! `fastrlap experiment` and `fastrlap-trainer serve` share it, so both run one method.

use anyhow::Result;
use fastrlap_core::config::TrainerConfig;

use crate::agent::{Agent, UpdateInfo};
use crate::replay::{Replay, sample_mixed};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DemoGuidance {
    /// Behaviour-cloning steps before practice.
    pub clone_steps: u32,
    /// The prior's weight at the first update.
    pub prior: f32,
    /// Updates over which it fades to 0.
    pub prior_updates: u64,
}

impl DemoGuidance {
    pub fn from_config(t: &TrainerConfig) -> DemoGuidance {
        DemoGuidance {
            clone_steps: t.clone_demo,
            prior: t.demo_prior,
            prior_updates: t.prior_updates,
        }
    }

    /// The prior's weight at update `n`: linearly from `prior` to 0.
    pub fn prior_weight(&self, n: u64) -> f32 {
        if self.prior_updates == 0 {
            return 0.0;
        }
        self.prior * (1.0 - n as f32 / self.prior_updates as f32).max(0.0)
    }

    /// Minibatch rows of cloning and the prior: those of the actor's step.
    fn rows(agent: &Agent) -> usize {
        (agent.config.batch_size / agent.config.utd.max(1)).max(1)
    }

    /// Clones the demo's actions into a fresh agent's actor; Some(final loss) where it did.
    pub fn clone_actor(
        &self,
        agent: &mut Agent,
        demo: &Replay,
        rng: &mut impl rand::Rng,
    ) -> Result<Option<f32>> {
        if self.clone_steps == 0 || demo.is_empty() {
            return Ok(None);
        }
        let started = std::time::Instant::now();
        let rows = Self::rows(agent);
        let mut loss = f32::NAN;
        for _ in 0..self.clone_steps {
            loss = agent.clone_step(&sample_mixed(demo, None, rows, rng))?;
        }
        tracing::info!(
            steps = self.clone_steps,
            transitions = demo.len(),
            loss,
            wall_s = started.elapsed().as_secs_f64(),
            "actor cloned from the demo lap"
        );
        Ok(Some(loss))
    }

    /// One update on `online` and `demo` (RLPD's mixed batch), with the prior while it
    /// lasts.
    pub fn update(
        &self,
        agent: &mut Agent,
        online: &Replay,
        demo: Option<&Replay>,
        rng: &mut impl rand::Rng,
    ) -> Result<UpdateInfo> {
        let batch = sample_mixed(online, demo, agent.config.batch_size, rng);
        let weight = self.prior_weight(agent.updates);
        match demo {
            Some(d) if weight > 0.0 && !d.is_empty() => {
                let prior = sample_mixed(d, None, Self::rows(agent), rng);
                agent.update_with_prior(&batch, Some((&prior, weight)))
            }
            _ => agent.update(&batch),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_prior_fades_linearly_to_nothing_and_the_defaults_clone_without_a_prior() {
        let g = DemoGuidance {
            clone_steps: 0,
            prior: 2.0,
            prior_updates: 100,
        };
        assert_eq!(g.prior_weight(0), 2.0);
        assert_eq!(g.prior_weight(50), 1.0);
        assert_eq!(g.prior_weight(100), 0.0);
        assert_eq!(g.prior_weight(1000), 0.0);
        let none = DemoGuidance {
            prior_updates: 0,
            ..g
        };
        assert_eq!(none.prior_weight(0), 0.0);
        let shipped = DemoGuidance::from_config(&TrainerConfig::default());
        assert_eq!((shipped.clone_steps, shipped.prior), (500, 0.0));
    }
}
