//! RLPD (Ball et al. 2023) as FastRLAP uses it: SAC with a 10-critic ensemble whose target
//! is the minimum of two random heads, LayerNorm in the critics, a high update-to-data ratio,
//! and the shifted-tanh policy around the previous action.

use candle_core::{DType, Device, Result, Tensor, Var};
use fastrlap_onnx::nets::ACTIONS;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use crate::adam::{Adam, AdamConfig};
use crate::nets::{Actor, Critic, ENSEMBLE, Init};

/// Index of the previous action inside the proprioception (the squash centre).
pub const PREV_ACTION: usize = 12;

/// The update rule's settings; defaults are the authors' release.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AgentConfig {
    pub gamma: f64,
    /// Polyak rate of the target critics.
    pub tau: f64,
    pub lr: f64,
    pub initial_temperature: f64,
    /// Target entropy at the start...
    pub target_entropy: f64,
    /// ...lowered by this much per update after `entropy_decay_after` updates.
    pub target_entropy_decay: f64,
    pub entropy_decay_after: u64,
    /// Samples per update: `utd` critic minibatches of batch/utd, then one actor and one
    /// temperature step on the last minibatch.
    pub batch_size: usize,
    pub utd: usize,
    /// Half-width of the shifted tanh.
    pub action_range: f32,
}

impl Default for AgentConfig {
    fn default() -> Self {
        AgentConfig {
            gamma: 0.99,
            tau: 0.005,
            lr: 3e-4,
            initial_temperature: 0.1,
            target_entropy: -3.0,
            target_entropy_decay: 1e-5,
            entropy_decay_after: 1024,
            batch_size: 512,
            utd: 8,
            action_range: 0.2,
        }
    }
}

/// A batch of transitions, row-major.
#[derive(Debug, Clone, Default)]
pub struct Batch {
    pub features: Vec<f32>,
    pub proprio: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_features: Vec<f32>,
    pub next_proprio: Vec<f32>,
    /// 0 where the transition ends in a terminal state, else 1.
    pub masks: Vec<f32>,
}

impl Batch {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Rows `from..to`.
    pub fn rows(&self, from: usize, to: usize) -> Batch {
        let take = |v: &[f32], w: usize| v[from * w..to * w].to_vec();
        let fw = self.features.len() / self.len();
        let pw = self.proprio.len() / self.len();
        Batch {
            features: take(&self.features, fw),
            proprio: take(&self.proprio, pw),
            actions: take(&self.actions, ACTIONS),
            rewards: take(&self.rewards, 1),
            next_features: take(&self.next_features, fw),
            next_proprio: take(&self.next_proprio, pw),
            masks: take(&self.masks, 1),
        }
    }
}

/// A minibatch on the device.
pub struct BatchTensors {
    features: Tensor,
    proprio: Tensor,
    actions: Tensor,
    rewards: Tensor,
    next_features: Tensor,
    next_proprio: Tensor,
    masks: Tensor,
}

impl BatchTensors {
    pub fn new(b: &Batch, device: &Device) -> Result<BatchTensors> {
        let n = b.len();
        let t = |v: &[f32], w: usize| Tensor::from_slice(v, (n, w), device);
        Ok(BatchTensors {
            features: t(&b.features, b.features.len() / n)?,
            proprio: t(&b.proprio, b.proprio.len() / n)?,
            actions: t(&b.actions, ACTIONS)?,
            rewards: Tensor::from_slice(&b.rewards, n, device)?,
            next_features: t(&b.next_features, b.next_features.len() / n)?,
            next_proprio: t(&b.next_proprio, b.next_proprio.len() / n)?,
            masks: Tensor::from_slice(&b.masks, n, device)?,
        })
    }
}

/// log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), finite for large |u|.
pub fn log_one_minus_tanh_sq(u: &Tensor) -> Result<Tensor> {
    let z = (u * -2.0)?;
    let softplus = (z.relu()? + (z.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    ((u.neg()? - softplus)? + std::f64::consts::LN_2)? * 2.0
}

/// r + gamma * mask * min(Q_i, Q_j) from target heads `q` [E, B].
pub fn bootstrap(
    q: &Tensor,
    heads: (usize, usize),
    rewards: &Tensor,
    masks: &Tensor,
    gamma: f64,
) -> Result<Tensor> {
    let q_min = q.get(heads.0)?.minimum(&q.get(heads.1)?)?;
    rewards + ((q_min * masks)? * gamma)?
}

/// A reparameterised sample of the shifted-tanh policy and its log-probability.
pub struct Sample {
    /// [B, 2], in [-1, 1].
    pub action: Tensor,
    /// [B].
    pub log_prob: Tensor,
}

/// y = clip(prev + d tanh((x - prev)/d)), x = mean + std * eps; log pi(y) includes the
/// squashing's log-det.
pub fn sample_policy(
    mean: &Tensor,
    log_std: &Tensor,
    prev: &Tensor,
    eps: &Tensor,
    d: f32,
) -> Result<Sample> {
    let x = (mean + (log_std.exp()? * eps)?)?;
    let u = ((&x - prev)? / f64::from(d))?;
    let action = (prev + (u.tanh()? * f64::from(d))?)?.clamp(-1.0f32, 1.0f32)?;
    let gaussian = (((eps.sqr()? * -0.5)? - log_std)? - 0.5 * (2.0 * std::f64::consts::PI).ln())?;
    let log_prob = (gaussian - log_one_minus_tanh_sq(&u)?)?.sum(1)?;
    Ok(Sample { action, log_prob })
}

/// What one update did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateInfo {
    pub critic_loss: f32,
    pub actor_loss: f32,
    pub temperature: f32,
    pub entropy: f32,
    pub q: f32,
}

/// Actor, critic ensemble, target critics, temperature and their optimisers.
pub struct Agent {
    pub config: AgentConfig,
    pub device: Device,
    pub actor: Actor,
    pub critic: Critic,
    pub target: Critic,
    pub log_temperature: Var,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    pub temperature_opt: Adam,
    /// Full updates (utd critic steps + actor + temperature) done.
    pub updates: u64,
    pub seed: u64,
    /// Noise of the current update: reseeded from (seed, update count) at each update, so
    /// that a run resumed from a checkpoint draws the same noise.
    rng: Xoshiro256PlusPlus,
}

/// The noise generator of update `n`.
fn update_rng(seed: u64, n: u64) -> Xoshiro256PlusPlus {
    Xoshiro256PlusPlus::seed_from_u64(seed ^ n.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

impl Agent {
    pub fn new(config: AgentConfig, seed: u64, device: &Device) -> Result<Agent> {
        let mut init = Init::new(seed, device);
        let actor = Actor::new(&mut init)?;
        let critic = Critic::new(&mut init)?;
        let target = critic.duplicate()?;
        let log_temperature = Var::from_tensor(&Tensor::new(
            &[config.initial_temperature.ln() as f32],
            device,
        )?)?;
        let adam = AdamConfig {
            lr: config.lr,
            ..AdamConfig::default()
        };
        let temperature_params =
            crate::nets::Params(vec![("temperature".into(), log_temperature.clone())]);
        Ok(Agent {
            actor_opt: Adam::new(&actor.params, adam)?,
            critic_opt: Adam::new(&critic.params, adam)?,
            temperature_opt: Adam::new(&temperature_params, adam)?,
            config,
            device: device.clone(),
            actor,
            critic,
            target,
            log_temperature,
            updates: 0,
            seed,
            rng: update_rng(seed, u64::MAX),
        })
    }

    fn noise(&mut self, rows: usize) -> Result<Tensor> {
        let v: Vec<f32> = (0..rows * ACTIONS)
            .map(|_| StandardNormal.sample(&mut self.rng))
            .collect();
        Tensor::from_vec(v, (rows, ACTIONS), &self.device)
    }

    pub fn temperature(&self) -> Result<f32> {
        Ok(self.log_temperature.as_tensor().exp()?.to_vec1::<f32>()?[0])
    }

    pub fn target_entropy(&self) -> f64 {
        let past = self.updates.saturating_sub(self.config.entropy_decay_after);
        self.config.target_entropy - self.config.target_entropy_decay * past as f64
    }

    /// The regression target for Q(s, a): r + gamma * mask * min of two random target heads
    /// at (s', a' ~ pi(s')), without an entropy bonus.
    pub fn target_q(&mut self, mb: &BatchTensors) -> Result<Tensor> {
        let m = mb;
        let n = m.rewards.dims1()?;
        let (mean, log_std) = self.actor.forward(&m.next_features, &m.next_proprio)?;
        let prev = m.next_proprio.narrow(1, PREV_ACTION, ACTIONS)?;
        let eps = self.noise(n)?;
        let next = sample_policy(
            &mean.detach(),
            &log_std.detach(),
            &prev,
            &eps,
            self.config.action_range,
        )?;
        let q = self
            .target
            .forward(&m.next_features, &m.next_proprio, &next.action)?
            .detach();
        let i = self.rng.random_range(0..ENSEMBLE);
        let mut j = self.rng.random_range(0..ENSEMBLE - 1);
        if j >= i {
            j += 1;
        }
        bootstrap(&q, (i, j), &m.rewards, &m.masks, self.config.gamma)
    }

    fn critic_step(&mut self, mb: &BatchTensors) -> Result<(f32, f32)> {
        let y = self.target_q(mb)?;
        let m = mb;
        let q = self.critic.forward(&m.features, &m.proprio, &m.actions)?;
        let loss = q.broadcast_sub(&y.unsqueeze(0)?)?.sqr()?.mean_all()?;
        let grads = loss.backward()?;
        self.critic_opt.step(&grads)?;
        self.polyak()?;
        Ok((loss.to_scalar::<f32>()?, q.mean_all()?.to_scalar::<f32>()?))
    }

    /// target <- tau * critic + (1 - tau) * target.
    fn polyak(&self) -> Result<()> {
        let tau = self.config.tau;
        for ((_, t), (_, c)) in self.target.params.0.iter().zip(&self.critic.params.0) {
            if t.device().is_cpu() {
                crate::fused::polyak(t.as_tensor(), c.as_tensor(), tau)?;
            } else {
                t.set(&((c.as_tensor() * tau)? + (t.as_tensor() * (1.0 - tau))?)?)?;
            }
        }
        Ok(())
    }

    /// The actor's loss (temperature x log pi - mean Q) on a minibatch, and its entropy.
    fn actor_step(&mut self, mb: &BatchTensors) -> Result<(f32, f32)> {
        let m = mb;
        let n = m.rewards.dims1()?;
        let (mean, log_std) = self.actor.forward(&m.features, &m.proprio)?;
        let prev = m.proprio.narrow(1, PREV_ACTION, ACTIONS)?;
        let eps = self.noise(n)?;
        let s = sample_policy(&mean, &log_std, &prev, &eps, self.config.action_range)?;
        let q = self
            .critic
            .forward_frozen(&m.features, &m.proprio, &s.action)?
            .mean(0)?;
        let temperature = self.log_temperature.as_tensor().exp()?.detach();
        let loss = (s.log_prob.broadcast_mul(&temperature)? - q)?.mean_all()?;
        let grads = loss.backward()?;
        self.actor_opt.step(&grads)?;
        let entropy = s.log_prob.neg()?.mean_all()?.to_scalar::<f32>()?;
        Ok((loss.to_scalar::<f32>()?, entropy))
    }

    /// temperature * (entropy - target): lowers the temperature when entropy is above target.
    fn temperature_step(&mut self, entropy: f32) -> Result<()> {
        let gap = f64::from(entropy) - self.target_entropy();
        let loss = (self.log_temperature.as_tensor().exp()? * gap)?.sum_all()?;
        let grads = loss.backward()?;
        self.temperature_opt.step(&grads)
    }

    /// One update on `batch` (of `batch_size` transitions).
    pub fn update(&mut self, batch: &Batch) -> Result<UpdateInfo> {
        let utd = self.config.utd.max(1);
        let mini = batch.len() / utd;
        if mini == 0 {
            candle_core::bail!(
                "a batch of {} transitions cannot make {utd} minibatches",
                batch.len()
            );
        }
        self.rng = update_rng(self.seed, self.updates);
        let mut info = UpdateInfo::default();
        let mut last = None;
        for k in 0..utd {
            let mb = BatchTensors::new(&batch.rows(k * mini, (k + 1) * mini), &self.device)?;
            let (loss, q) = self.critic_step(&mb)?;
            info.critic_loss += loss / utd as f32;
            info.q = q;
            last = Some(mb);
        }
        let mb = last.expect("utd >= 1");
        let (loss, entropy) = self.actor_step(&mb)?;
        self.temperature_step(entropy)?;
        self.updates += 1;
        info.actor_loss = loss;
        info.entropy = entropy;
        info.temperature = self.temperature()?;
        Ok(info)
    }

    /// The policy's action for one observation: its mean (`explore = false`) or a sample,
    /// squashed around the previous action in `proprio`.
    pub fn act(
        &mut self,
        features: &[f32],
        proprio: &[f32],
        explore: bool,
    ) -> Result<[f32; ACTIONS]> {
        let f = Tensor::from_slice(features, (1, features.len()), &self.device)?;
        let p = Tensor::from_slice(proprio, (1, proprio.len()), &self.device)?;
        let (mean, log_std) = self.actor.forward(&f, &p)?;
        let eps = if explore {
            self.noise(1)?
        } else {
            Tensor::zeros((1, ACTIONS), DType::F32, &self.device)?
        };
        let prev = p.narrow(1, PREV_ACTION, ACTIONS)?;
        let s = sample_policy(&mean, &log_std, &prev, &eps, self.config.action_range)?;
        let v: Vec<f32> = s.action.flatten_all()?.to_vec1()?;
        Ok([v[0], v[1]])
    }
}
