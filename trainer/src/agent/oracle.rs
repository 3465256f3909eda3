//! The update as candle's autograd computes it, from the networks in `nets`: the oracle
//! the explicit passes are checked against, step by step.

use candle_core::backprop::GradStore;
use candle_core::{Device, Result, Tensor, Var};
use fastrlap_onnx::nets::{ACTIONS, FEATURES, PROPRIO};
use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::{AgentConfig, Batch, PREV_ACTION, UpdateInfo, update_rng};
use crate::adam::{Adam, AdamConfig};
use crate::nets::{Actor, Critic, ENSEMBLE, Init};

/// Rows `from..to` of a batch, copied.
fn rows(b: &Batch, from: usize, to: usize) -> Batch {
    let take = |v: &[f32], w: usize| v[from * w..to * w].to_vec();
    Batch {
        features: take(&b.features, FEATURES),
        proprio: take(&b.proprio, PROPRIO),
        actions: take(&b.actions, ACTIONS),
        rewards: take(&b.rewards, 1),
        next_features: take(&b.next_features, FEATURES),
        next_proprio: take(&b.next_proprio, PROPRIO),
        masks: take(&b.masks, 1),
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
    pub fn new(b: &Batch) -> Result<BatchTensors> {
        let device = &Device::Cpu;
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

/// Actor, critic ensemble, target critics, temperature and their optimisers, in candle.
pub struct Oracle {
    pub config: AgentConfig,
    pub actor: Actor,
    pub critic: Critic,
    pub target: Critic,
    pub log_temperature: Var,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    pub temperature_opt: Adam,
    pub updates: u64,
    pub seed: u64,
    pub rng: Xoshiro256PlusPlus,
}

impl Oracle {
    pub fn new(config: AgentConfig, seed: u64) -> Result<Oracle> {
        let device = Device::Cpu;
        let mut init = Init::new(seed, &device);
        let actor = Actor::new(&mut init)?;
        let critic = Critic::new(&mut init)?;
        let target = critic.duplicate()?;
        let log_temperature = Var::from_tensor(&Tensor::new(
            &[config.initial_temperature.ln() as f32],
            &device,
        )?)?;
        let adam = AdamConfig {
            lr: config.lr,
            ..AdamConfig::default()
        };
        let temperature_params =
            crate::nets::Params(vec![("temperature".into(), log_temperature.clone())]);
        Ok(Oracle {
            actor_opt: Adam::new(&actor.params, adam)?,
            critic_opt: Adam::new(&critic.params, adam)?,
            temperature_opt: Adam::new(&temperature_params, adam)?,
            config,
            actor,
            critic,
            target,
            log_temperature,
            updates: 0,
            seed,
            rng: update_rng(seed, u64::MAX),
        })
    }

    /// Takes the networks, targets, temperature and optimiser state of `agent`, through
    /// the tensors a checkpoint holds.
    pub fn sync_from(&mut self, agent: &super::Agent) -> Result<()> {
        let all = crate::checkpoint::tensors(agent)?;
        let get = |name: &str| -> Result<Tensor> {
            let Some(t) = all.get(name) else {
                candle_core::bail!("the agent has no tensor {name}");
            };
            Ok(t.clone())
        };
        for (prefix, net) in [
            ("", &self.actor.params),
            ("", &self.critic.params),
            ("target.", &self.target.params),
        ] {
            for (name, var) in &net.0 {
                var.set(&get(&format!("{prefix}{name}"))?)?;
            }
        }
        self.log_temperature.set(&get("temperature")?)?;
        let (actor, critic, temperature) = agent.optimizer_steps();
        self.actor_opt
            .restore(&|n| get(&format!("actor_opt.{n}")), actor)?;
        self.critic_opt
            .restore(&|n| get(&format!("critic_opt.{n}")), critic)?;
        self.temperature_opt
            .restore(&|n| get(&format!("temperature_opt.{n}")), temperature)?;
        self.updates = agent.updates;
        Ok(())
    }

    fn noise(&mut self, rows: usize) -> Result<Tensor> {
        let v: Vec<f32> = (0..rows * ACTIONS)
            .map(|_| StandardNormal.sample(&mut self.rng))
            .collect();
        Tensor::from_vec(v, (rows, ACTIONS), &Device::Cpu)
    }

    pub fn temperature(&self) -> Result<f32> {
        Ok(self.log_temperature.as_tensor().exp()?.to_vec1::<f32>()?[0])
    }

    fn target_entropy(&self) -> f64 {
        let past = self.updates.saturating_sub(self.config.entropy_decay_after);
        self.config.target_entropy - self.config.target_entropy_decay * past as f64
    }

    fn target_q(&mut self, m: &BatchTensors) -> Result<Tensor> {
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

    /// -> (loss, mean Q, the gradients the step took).
    pub fn critic_step(&mut self, m: &BatchTensors) -> Result<(f32, f32, GradStore)> {
        let y = self.target_q(m)?;
        let q = self.critic.forward(&m.features, &m.proprio, &m.actions)?;
        let loss = q.broadcast_sub(&y.unsqueeze(0)?)?.sqr()?.mean_all()?;
        let grads = loss.backward()?;
        self.critic_opt.step(&grads)?;
        let tau = self.config.tau;
        for ((_, t), (_, c)) in self.target.params.0.iter().zip(&self.critic.params.0) {
            crate::fused::polyak(t.as_tensor(), c.as_tensor(), tau)?;
        }
        Ok((
            loss.to_scalar::<f32>()?,
            q.mean_all()?.to_scalar::<f32>()?,
            grads,
        ))
    }

    /// -> (loss, entropy, the gradients the step took).
    pub fn actor_step(&mut self, m: &BatchTensors) -> Result<(f32, f32, GradStore)> {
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
        Ok((loss.to_scalar::<f32>()?, entropy, grads))
    }

    pub fn temperature_step(&mut self, entropy: f32) -> Result<()> {
        let gap = f64::from(entropy) - self.target_entropy();
        let loss = (self.log_temperature.as_tensor().exp()? * gap)?.sum_all()?;
        let grads = loss.backward()?;
        self.temperature_opt.step(&grads)
    }

    pub fn update(&mut self, batch: &Batch) -> Result<UpdateInfo> {
        let utd = self.config.utd;
        let mini = batch.len() / utd;
        self.rng = update_rng(self.seed, self.updates);
        let mut info = UpdateInfo::default();
        for k in 0..utd {
            let mb = BatchTensors::new(&rows(batch, k * mini, (k + 1) * mini))?;
            let (loss, q, _) = self.critic_step(&mb)?;
            info.critic_loss += loss / utd as f32;
            info.q = q;
        }
        let mb = BatchTensors::new(&rows(batch, (utd - 1) * mini, utd * mini))?;
        let (loss, entropy, _) = self.actor_step(&mb)?;
        self.temperature_step(entropy)?;
        self.updates += 1;
        info.actor_loss = loss;
        info.entropy = entropy;
        info.temperature = self.temperature()?;
        Ok(info)
    }
}

/// The explicit passes against candle's autograd: the same weights, batch and noise give
/// the same losses, gradients and updated parameters.
mod parity {
    use super::*;
    use crate::agent::params::{self, Named};
    use crate::agent::{Agent, Workspace};
    use rand::SeedableRng;

    /// Agreement required: the largest difference relative to the largest magnitude of
    /// the oracle's tensor.
    const TOLERANCE: f32 = 1e-4;

    fn batch(n: usize, seed: u64) -> Batch {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut v = |len: usize, lo: f32, hi: f32| {
            (0..len)
                .map(|_| lo + (hi - lo) * rng.random::<f32>())
                .collect::<Vec<_>>()
        };
        Batch {
            features: v(n * FEATURES, 0.0, 2.0),
            proprio: v(n * PROPRIO, -1.0, 1.0),
            actions: v(n * ACTIONS, -1.0, 1.0),
            rewards: v(n, -1.0, 2.0),
            next_features: v(n * FEATURES, 0.0, 2.0),
            next_proprio: v(n * PROPRIO, -1.0, 1.0),
            masks: (0..n).map(|k| if k % 7 == 0 { 0.0 } else { 1.0 }).collect(),
        }
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    fn agree(what: &str, ours: &[f32], oracle: &[f32]) {
        agree_within(what, ours, oracle, 0.0);
    }

    /// [`agree`], with `step` added to the scale.
    fn agree_within(what: &str, ours: &[f32], oracle: &[f32], step: f32) {
        assert_eq!(ours.len(), oracle.len(), "{what}: lengths");
        let scale = step + oracle.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let diff = ours
            .iter()
            .zip(oracle)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            diff <= TOLERANCE * scale.max(1e-30),
            "{what}: differs by {diff:e} at a scale of {scale:e}"
        );
    }

    fn scalar(what: &str, ours: f32, oracle: f32) {
        agree(what, &[ours], &[oracle]);
    }

    /// Each named tensor of `buf` against the candle variable of the same name. Adam moves
    /// a parameter by up to lr whatever its gradient's size, and divides by sqrt(v) + eps:
    /// for a gradient element near eps (1e-8) it magnifies the last bits, so parameters
    /// agree to 1e-4 of their scale plus 1e-4 of one step (lr).
    fn same_params(prefix: &str, tensors: &[Named], buf: &[f32], vars: &[(String, Var)]) {
        assert_eq!(tensors.len(), vars.len());
        for (t, (name, var)) in tensors.iter().zip(vars) {
            assert_eq!(&t.name, name);
            assert_eq!(&t.shape[..], var.dims(), "{name}");
            agree_within(
                &format!("{prefix}{name}"),
                &t.gather(buf),
                &values(var.as_tensor()),
                AgentConfig::default().lr as f32,
            );
        }
    }

    /// The gradients an explicit step left in `buf` against the oracle's.
    fn same_grads(tensors: &[Named], buf: &[f32], vars: &[(String, Var)], grads: &GradStore) {
        for (t, (name, var)) in tensors.iter().zip(vars) {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("the oracle has no gradient for {name}"));
            agree(&format!("d {name}"), &t.gather(buf), &values(g));
        }
    }

    fn same_state(ours: &Agent, oracle: &Oracle) {
        same_params(
            "",
            &params::actor_tensors(),
            &ours.actor,
            &oracle.actor.params.0,
        );
        let critic = params::critic_tensors();
        same_params("", &critic, &ours.critic, &oracle.critic.params.0);
        same_params("target ", &critic, &ours.target, &oracle.target.params.0);
        scalar(
            "temperature",
            ours.temperature(),
            oracle.temperature().unwrap(),
        );
    }

    fn config() -> AgentConfig {
        AgentConfig {
            batch_size: 192,
            utd: 3,
            ..AgentConfig::default()
        }
    }

    #[test]
    fn initial_weights_are_the_same_draws() {
        same_state(&Agent::new(config(), 3), &Oracle::new(config(), 3).unwrap());
    }

    /// Critic, actor and temperature steps one at a time: losses, every gradient, and every
    /// parameter after each step.
    #[test]
    fn each_step_matches_autograd() {
        let mut ours = Agent::new(config(), 4);
        let mut oracle = Oracle::new(config(), 4).unwrap();
        let b = batch(192, 5);
        let mini = 64;
        ours.work = Some(Workspace::new(ours.kernels, mini));
        ours.rng = update_rng(4, 0);
        oracle.rng = update_rng(4, 0);
        let critic = params::critic_tensors();
        for k in 0..3 {
            let (loss, q) = ours.critic_step(b.rows(k * mini, (k + 1) * mini));
            let mb = BatchTensors::new(&rows(&b, k * mini, (k + 1) * mini)).unwrap();
            let (o_loss, o_q, o_grads) = oracle.critic_step(&mb).unwrap();
            scalar("critic loss", loss, o_loss);
            scalar("mean Q", q, o_q);
            same_grads(
                &critic,
                &ours.critic_grad,
                &oracle.critic.params.0,
                &o_grads,
            );
            same_state(&ours, &oracle);
        }
        let last = b.rows(2 * mini, 3 * mini);
        let (loss, entropy) = ours.actor_step(last);
        let mb = BatchTensors::new(&rows(&b, 2 * mini, 3 * mini)).unwrap();
        let (o_loss, o_entropy, o_grads) = oracle.actor_step(&mb).unwrap();
        scalar("actor loss", loss, o_loss);
        scalar("entropy", entropy, o_entropy);
        same_grads(
            &params::actor_tensors(),
            &ours.actor_grad,
            &oracle.actor.params.0,
            &o_grads,
        );
        ours.temperature_step(entropy);
        oracle.temperature_step(o_entropy).unwrap();
        same_state(&ours, &oracle);
    }

    /// Whole updates in a row, on new batches each time.
    #[test]
    fn updates_match_autograd() {
        let mut ours = Agent::new(config(), 6);
        let mut oracle = Oracle::new(config(), 6).unwrap();
        for k in 0..3 {
            let b = batch(192, 20 + k);
            let a = ours.update(&b).unwrap();
            let o = oracle.update(&b).unwrap();
            scalar("critic loss", a.critic_loss, o.critic_loss);
            scalar("actor loss", a.actor_loss, o.actor_loss);
            scalar("entropy", a.entropy, o.entropy);
            scalar("q", a.q, o.q);
            scalar("temperature", a.temperature, o.temperature);
        }
        same_state(&ours, &oracle);
    }

    /// An update from a state deep into training (moments grown, Adam's bias corrections
    /// near one, the temperature moved), which the updates from the first draws above do
    /// not reach: the oracle takes that state through the checkpoint's tensors.
    #[test]
    fn an_update_from_a_trained_state_matches_autograd() {
        let mut ours = Agent::new(config(), 7);
        for k in 0..200 {
            ours.update(&batch(192, 100 + k)).unwrap();
        }
        let mut oracle = Oracle::new(config(), 7).unwrap();
        oracle.sync_from(&ours).unwrap();
        same_state(&ours, &oracle);
        let b = batch(192, 99);
        let a = ours.update(&b).unwrap();
        let o = oracle.update(&b).unwrap();
        scalar("critic loss", a.critic_loss, o.critic_loss);
        scalar("actor loss", a.actor_loss, o.actor_loss);
        scalar("entropy", a.entropy, o.entropy);
        same_state(&ours, &oracle);
    }
}
