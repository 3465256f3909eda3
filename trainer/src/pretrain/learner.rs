//! The IQL learner: encoder, critics, value and policy with their optimisers, and one
//! update (expectile value loss, critic loss through the encoder, advantage-weighted policy).

use super::*;

/// IQL's asymmetric squared loss: |tau - 1(u < 0)| u^2, averaged.
pub fn expectile_loss(u: &Tensor, tau: f64) -> candle_core::Result<Tensor> {
    let below = u.lt(0.0)?.to_dtype(DType::F32)?;
    // weight = tau + (1 - 2 tau) * below
    let weight = ((below * (1.0 - 2.0 * tau))? + tau)?;
    (weight * u.sqr()?)?.mean_all()
}

/// Where a relabelled goal came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GoalSource {
    Future,
    Random,
}

/// Losses of one step.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct Losses {
    pub step: u64,
    pub critic: f32,
    pub value: f32,
    pub actor: f32,
    pub mean_v: f32,
}

/// The networks and their optimisers.
pub struct Learner {
    pub config: PretrainConfig,
    pub encoder: TrainableEncoder,
    pub critic: Critic,
    pub target: Critic,
    pub value: Value,
    pub actor: Actor,
    pub(super) encoder_opt: Adam,
    pub(super) critic_opt: Adam,
    pub(super) value_opt: Adam,
    pub(super) actor_opt: Adam,
    pub step: u64,
}

pub(super) fn gaussian_log_prob(
    u: &Tensor,
    mean: &Tensor,
    log_std: &Tensor,
) -> candle_core::Result<Tensor> {
    let z = ((u - mean)? / log_std.exp()?)?;
    let per = ((z.sqr()? * -0.5)? - log_std)? - 0.5 * (2.0 * std::f64::consts::PI).ln();
    per?.sum(D::Minus1)
}

impl Learner {
    pub fn new(config: PretrainConfig, device: &Device) -> Result<Learner> {
        let encoder =
            TrainableEncoder::from_weights(&EncoderWeights::random(config.encoder_seed), device)?;
        let mut init = Init::new(config.seed, device);
        let critic = Critic::new(&mut init)?;
        let target = critic.duplicate()?;
        let value = Value::new(&mut init)?;
        let actor = Actor::new(&mut init)?;
        let adam = AdamConfig {
            lr: config.lr,
            ..AdamConfig::default()
        };
        Ok(Learner {
            encoder_opt: Adam::new(&encoder.params, adam)?,
            critic_opt: Adam::new(&critic.params, adam)?,
            value_opt: Adam::new(&value.params, adam)?,
            actor_opt: Adam::new(&actor.params, adam)?,
            config,
            encoder,
            critic,
            target,
            value,
            actor,
            step: 0,
        })
    }

    pub(super) fn update(&mut self, b: &Batch, rng: &mut impl Rng) -> Result<Losses> {
        let c = &self.config;
        let features = self.encoder.forward(&b.frames)?;
        let next_features = self.encoder.forward(&b.next_frames)?.detach();
        let frozen = features.detach();

        // Q(s, a, g) -> r + gamma V(s', g); the encoder learns from this loss alone.
        let next_v = self
            .value
            .forward(&next_features, &b.next_proprio)?
            .detach();
        let y = (&b.rewards + (next_v * c.gamma)?)?;
        let q = self.critic.forward(&features, &b.proprio, &b.actions)?;
        let critic_loss = q.broadcast_sub(&y.unsqueeze(0)?)?.sqr()?.mean_all()?;

        // V(s, g) -> expectile of the target critic (the lower of two random heads).
        let qt = self
            .target
            .forward(&frozen, &b.proprio, &b.actions)?
            .detach();
        let i = rng.random_range(0..ENSEMBLE);
        let j = (i + 1 + rng.random_range(0..ENSEMBLE - 1)) % ENSEMBLE;
        let qt = qt.get(i)?.minimum(&qt.get(j)?)?;
        let v = self.value.forward(&frozen, &b.proprio)?;
        let value_loss = expectile_loss(&(&qt - &v)?, c.expectile)?;

        // Advantage-weighted regression onto the dataset's actions (before the squashing).
        let weights = ((&qt - v.detach())? * c.temperature)?
            .exp()?
            .clamp(0.0, 100.0)?;
        let (mean, log_std) = self.actor.forward(&frozen, &b.proprio)?;
        let log_prob = gaussian_log_prob(&b.unsquashed, &mean, &log_std)?;
        let actor_loss = (weights * log_prob)?.mean_all()?.neg()?;

        // The three graphs share no parameters: one backward pass serves all optimisers.
        let total = ((&critic_loss + &value_loss)? + &actor_loss)?;
        let grads = total.backward()?;
        self.encoder_opt.step(&grads)?;
        self.critic_opt.step(&grads)?;
        self.value_opt.step(&grads)?;
        self.actor_opt.step(&grads)?;
        for ((_, t), (_, s)) in self.target.params.0.iter().zip(&self.critic.params.0) {
            crate::fused::polyak(t.as_tensor(), s.as_tensor(), self.config.tau)?;
        }
        self.step += 1;
        Ok(Losses {
            step: self.step,
            critic: critic_loss.to_scalar()?,
            value: value_loss.to_scalar()?,
            actor: actor_loss.to_scalar()?,
            mean_v: v.mean_all()?.to_scalar()?,
        })
    }

    pub(super) fn named_tensors(&self) -> std::collections::HashMap<String, Tensor> {
        let mut map = std::collections::HashMap::new();
        let nets = [
            &self.encoder.params,
            &self.critic.params,
            &self.value.params,
            &self.actor.params,
        ];
        for p in nets {
            for (name, v) in &p.0 {
                map.insert(name.clone(), v.as_tensor().clone());
            }
        }
        for (name, v) in &self.target.params.0 {
            map.insert(format!("target.{name}"), v.as_tensor().clone());
        }
        for (prefix, opt) in [
            ("encoder_opt", &self.encoder_opt),
            ("critic_opt", &self.critic_opt),
            ("value_opt", &self.value_opt),
            ("actor_opt", &self.actor_opt),
        ] {
            for (name, t) in opt.state() {
                map.insert(format!("{prefix}.{name}"), t);
            }
        }
        map
    }

    pub(super) fn restore(
        &mut self,
        saved: &std::collections::HashMap<String, Tensor>,
        step: u64,
    ) -> Result<()> {
        let get = |name: &str| -> candle_core::Result<Tensor> {
            saved
                .get(name)
                .cloned()
                .ok_or_else(|| candle_core::Error::Msg(format!("the checkpoint lacks {name}")))
        };
        let restore = |name: &str, v: &candle_core::Var| -> Result<()> {
            let t = get(name)?;
            if t.dims() != v.dims() {
                bail!(
                    "checkpoint: {name} has shape {:?}, expected {:?}",
                    t.dims(),
                    v.dims()
                );
            }
            v.set(&t)?;
            Ok(())
        };
        for p in [
            &self.encoder.params,
            &self.critic.params,
            &self.value.params,
            &self.actor.params,
        ] {
            for (name, v) in &p.0 {
                restore(name, v)?;
            }
        }
        for (name, v) in &self.target.params.0 {
            restore(&format!("target.{name}"), v)?;
        }
        for (prefix, opt) in [
            ("encoder_opt", &mut self.encoder_opt),
            ("critic_opt", &mut self.critic_opt),
            ("value_opt", &mut self.value_opt),
            ("actor_opt", &mut self.actor_opt),
        ] {
            opt.restore(&|n| get(&format!("{prefix}.{n}")), step)?;
        }
        self.step = step;
        Ok(())
    }
}
