//! The update as candle's autograd computes it, from candle's own ops only: the networks of
//! `nets` composed from matmuls and element-wise ops (no fused op and no hand-written
//! backward), Adam as the textbook writes it, the Polyak blend as tensor arithmetic. The
//! oracle the explicit passes are checked against, step by step.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Result, Tensor, Var};
use fastrlap_onnx::nets::{ACTIONS, FEATURES, PROPRIO};
use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::{AgentConfig, Batch, PREV_ACTION, update_rng};
use crate::engine::adam::AdamConfig;
use crate::nets::{Actor, Critic, ENSEMBLE, Init, Params};

/// Adam in candle's tensor ops with the bias-corrected moments of the textbook, sharing
/// neither the engine's fused step nor its folded constants.
pub struct TextbookAdam {
    config: AdamConfig,
    params: Vec<(String, Var)>,
    /// Per parameter, [m; v] flattened (a checkpoint's layout).
    moments: Vec<Tensor>,
    t: u64,
}

impl TextbookAdam {
    pub fn new(params: &Params, config: AdamConfig) -> Result<TextbookAdam> {
        let moments = params
            .0
            .iter()
            .map(|(_, v)| Tensor::zeros(2 * v.elem_count(), DType::F32, v.device()))
            .collect::<Result<_>>()?;
        Ok(TextbookAdam {
            config,
            params: params.0.clone(),
            moments,
            t: 0,
        })
    }

    /// One step with the gradients in `grads`; parameters without a gradient stay put.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.t += 1;
        let c = self.config;
        let t = self.t as i32;
        let (bc1, bc2) = (1.0 - c.beta1.powi(t), 1.0 - c.beta2.powi(t));
        for ((_, var), mv) in self.params.iter().zip(&mut self.moments) {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = g.flatten_all()?;
            let n = g.dims1()?;
            let m = ((mv.narrow(0, 0, n)? * c.beta1)? + (&g * (1.0 - c.beta1))?)?;
            let v = ((mv.narrow(0, n, n)? * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let m_hat = (&m / bc1)?;
            let v_hat = (&v / bc2)?;
            let step = ((m_hat / (v_hat.sqrt()? + c.eps)?)? * c.lr)?;
            var.set(&(var.as_tensor() - step.reshape(var.shape())?)?)?;
            *mv = Tensor::cat(&[&m, &v], 0)?;
        }
        Ok(())
    }

    /// Takes the moments (`adam.NAME`, [m; v]) and the step count.
    pub fn restore(&mut self, get: &dyn Fn(&str) -> Result<Tensor>, t: u64) -> Result<()> {
        for ((name, _), mv) in self.params.iter().zip(&mut self.moments) {
            let saved = get(&format!("adam.{name}"))?;
            if saved.dims() != mv.dims() {
                candle_core::bail!(
                    "adam.{name} has shape {:?}, expected {:?}",
                    saved.dims(),
                    mv.dims()
                );
            }
            *mv = saved.copy()?;
        }
        self.t = t;
        Ok(())
    }
}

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
    pub actor_opt: TextbookAdam,
    pub critic_opt: TextbookAdam,
    pub temperature_opt: TextbookAdam,
    pub updates: u64,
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
        let temperature_params = Params(vec![("temperature".into(), log_temperature.clone())]);
        Ok(Oracle {
            actor_opt: TextbookAdam::new(&actor.params, adam)?,
            critic_opt: TextbookAdam::new(&critic.params, adam)?,
            temperature_opt: TextbookAdam::new(&temperature_params, adam)?,
            config,
            actor,
            critic,
            target,
            log_temperature,
            updates: 0,
            rng: update_rng(seed, u64::MAX),
        })
    }

    /// Takes the networks, targets, temperature and optimiser state of `agent`, through
    /// the tensors a checkpoint holds.
    pub fn sync_from(&mut self, agent: &super::Agent) -> Result<()> {
        let all = crate::checkpoint::tensors(agent)
            .into_iter()
            .map(|(name, shape, values)| Ok((name, Tensor::from_vec(values, shape, &Device::Cpu)?)))
            .collect::<Result<std::collections::HashMap<_, _>>>()?;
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
            t.set(&((t.as_tensor() * (1.0 - tau))? + (c.as_tensor() * tau)?)?)?;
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
}

/// The explicit passes against candle's autograd, one step at a time from the same state:
/// the same weights, moments, batch and noise give the same losses, gradients and steps,
/// within bounds that follow from float32 arithmetic and hold for any order of summation;
/// and every compiled copy of the kernels gives the same bits.
pub(crate) mod parity {
    use super::*;
    use crate::agent::{Agent, Workspace};
    use crate::engine::adam::Moments;
    use crate::engine::params::{self, Named};
    use crate::isa::{Isa, Kernels};
    use fastrlap_onnx::nets::{HIDDEN, PROJECTION};
    use fastrlap_onnx::rounding::{ACTOR_SUMS, Bound, U, within};
    use params::{ACTOR_OUT, CRITIC_IN};
    use rand::SeedableRng;

    // The lengths of the sums behind each value bound how far two computations of it may
    // be apart, whatever their order of summation (see fastrlap_onnx::rounding): the gemm
    // crate's order follows the CPU, and candle sums in orders of its own.
    const H: usize = HIDDEN;
    const P: usize = PROJECTION;
    /// Into the actor's outputs.
    const ACTOR_FORWARD: usize = ACTOR_SUMS;
    /// Into a critic head's Q: the features layer and its norm, the first layer and its
    /// norm, the second and its norm, the head.
    const Q_FORWARD: usize = FEATURES + 2 * P + CRITIC_IN + 2 * H + H + 2 * H + H;
    /// Into a loss: a Q at an action the actor sampled (the critic step's target, the actor
    /// step's value).
    const LOSS_FORWARD: usize = ACTOR_FORWARD + Q_FORWARD;
    /// From a Q back to the action it was given: the norms' backward passes (two sums of
    /// the width each), the second layer's transpose, the first layer's, the heads' sum.
    const Q_TO_ACTION: usize = 2 * H + H + 2 * H + H + ENSEMBLE;

    /// The lengths of the sums from a critic step's Q back to `layer`'s gradient, less the
    /// minibatch's (added by the caller).
    fn critic_backward(layer: &str) -> usize {
        match layer {
            "head.w" | "head.b" | "norm2.gain" | "norm2.bias" => 0,
            "hidden2.w" | "hidden2.b" => 2 * H,
            "norm1.gain" | "norm1.bias" => 3 * H,
            "hidden1.w" | "hidden1.b" => 5 * H,
            _ => projection_backward(layer, Q_TO_ACTION),
        }
    }

    /// The same from an actor step's Q (through the action) back to `layer`.
    fn actor_backward(layer: &str) -> usize {
        let at_output = Q_TO_ACTION;
        match layer {
            "head.w" | "head.b" => at_output,
            "hidden2.w" | "hidden2.b" => at_output + ACTOR_OUT,
            "hidden1.w" | "hidden1.b" => at_output + ACTOR_OUT + H,
            _ => projection_backward(layer, at_output + ACTOR_OUT + 2 * H),
        }
    }

    /// A projection's layer, `at_output` sums behind the gradient at the projection's
    /// output: its norm adds two of the width.
    fn projection_backward(layer: &str, at_output: usize) -> usize {
        match layer {
            "projection.features_norm.gain"
            | "projection.features_norm.bias"
            | "projection.proprio_norm.gain"
            | "projection.proprio_norm.bias" => at_output,
            "projection.features.w"
            | "projection.features.b"
            | "projection.proprio.w"
            | "projection.proprio.b" => at_output + 2 * P,
            _ => panic!("parity: no sum lengths for the layer {layer}"),
        }
    }

    /// What the actor's sampled action does to errors: u = (x - prev) / d, and the
    /// log-probability's and the loss's gradients go through tanh(u), so an error in the
    /// actor's output comes out of the squash up to 2/d times larger (counted as that
    /// many more passes through the actor's sums).
    fn squash_gain() -> usize {
        1 + (2.0 / AgentConfig::default().action_range).ceil() as usize
    }

    /// The sums behind one network's gradient of `name` in a step over `rows` rows.
    fn gradient_sums(name: &str, rows: usize) -> usize {
        let (net, layer) = name.split_once('.').expect("a tensor name is net.layer");
        match net {
            "critic" => LOSS_FORWARD + critic_backward(layer) + rows,
            "actor" => {
                let forward = ACTOR_FORWARD * squash_gain() + Q_FORWARD;
                forward + actor_backward(layer) + rows
            }
            _ => panic!("parity: {name} is in neither network"),
        }
    }

    /// How far one compared tensor came from the oracle's: the largest difference relative
    /// to the oracle's largest magnitude, and the largest fraction of its bound it used.
    pub(crate) struct Gap {
        what: String,
        relative: f64,
        used: f64,
    }

    /// Every comparison of a step: the gaps, and what broke its bound.
    #[derive(Default)]
    pub(crate) struct Checks {
        gaps: Vec<Gap>,
        pub(crate) failures: Vec<String>,
    }

    impl Checks {
        /// `ours` against `oracle`, element `i` within `bound(i)`.
        pub(crate) fn compare(
            &mut self,
            what: &str,
            ours: &[f32],
            oracle: &[f32],
            bound: impl Fn(usize) -> f64,
        ) {
            assert_eq!(ours.len(), oracle.len(), "{what}: lengths");
            let used = match within(ours, oracle, bound) {
                Ok(used) => used,
                Err(e) => {
                    self.failures
                        .push(format!("{what}{e} (ours, the oracle's)"));
                    return;
                }
            };
            let scale = max_abs(oracle.iter().copied());
            let worst = max_abs(ours.iter().zip(oracle).map(|(a, b)| a - b));
            self.gaps.push(Gap {
                what: what.to_string(),
                relative: if scale > 0.0 { worst / scale } else { worst },
                used,
            });
        }

        /// `other`'s gaps and failures, its gaps' names after `prefix`.
        pub(crate) fn absorb(&mut self, prefix: &str, other: Checks) {
            let renamed = other.gaps.into_iter().map(|g| Gap {
                what: format!("{prefix}: {}", g.what),
                ..g
            });
            self.gaps.extend(renamed);
            self.failures.extend(other.failures);
        }

        pub(crate) fn scalar(&mut self, what: &str, ours: f32, oracle: f32, bound: f64) {
            self.compare(what, &[ours], &[oracle], |_| bound);
        }

        pub(crate) fn result(&self) -> std::result::Result<(), String> {
            if self.failures.is_empty() {
                Ok(())
            } else {
                Err(self.failures.join("\n"))
            }
        }

        pub(crate) fn assert_ok(&self) {
            if let Err(e) = self.result() {
                panic!("{e}");
            }
        }

        /// The gaps as a table (shown by `cargo test -- --nocapture`).
        pub(crate) fn print(&self, title: &str) {
            eprintln!(
                "{title}\n  {:<40} {:>12} {:>12}",
                "tensor", "max rel.", "of bound"
            );
            for g in &self.gaps {
                eprintln!("  {:<40} {:>12.3e} {:>12.3e}", g.what, g.relative, g.used);
            }
        }
    }

    /// Each element's bound of a gradient behind `sums` sums, its terms' size the
    /// tensor's largest.
    fn gradient_bound(sums: usize, oracle: &[f32]) -> Vec<f64> {
        let bound = Bound::for_outputs(sums, oracle);
        oracle.iter().map(|g| bound.allowed(*g)).collect()
    }

    /// The largest difference between two float32 Adam steps of one parameter from the
    /// same moments `m0`, `v0` (step `t`), with gradients within `dg` of `g`: the step's
    /// spread over that interval (it divides by sqrt(v) + eps, so a gradient near eps moves
    /// it most; computed in f64 on a grid, the step being smooth in g), and each side's
    /// roundings (the moments' sums, relative to their terms; the quotient and its square
    /// root; the parameter's subtraction).
    fn adam_bound(t: u64, m0: f32, v0: f32, g: f32, dg: f64, after: f32) -> f64 {
        let c = AdamConfig {
            lr: AgentConfig::default().lr,
            ..AdamConfig::default()
        };
        let t = t as i32;
        let bc2 = (1.0 - c.beta2.powi(t)).sqrt();
        let (lr_t, eps_t) = (c.lr * bc2 / (1.0 - c.beta1.powi(t)), c.eps * bc2);
        let (m0, v0, g) = (f64::from(m0), f64::from(v0), f64::from(g));
        let v_of = |g: f64| c.beta2 * v0 + (1.0 - c.beta2) * g * g;
        let step = |g: f64| lr_t * (c.beta1 * m0 + (1.0 - c.beta1) * g) / (v_of(g).sqrt() + eps_t);
        let s = step(g);
        let spread = (-16..=16)
            .map(|k| (step(g + dg * f64::from(k) / 16.0) - s).abs())
            .fold(0.0, f64::max);
        let m_terms = c.beta1 * m0.abs() + (1.0 - c.beta1) * g.abs();
        let rounding = 3.0 * U * lr_t * m_terms / (v_of(g).sqrt() + eps_t)
            + 8.0 * U * s.abs()
            + U * f64::from(after.abs());
        spread + 2.0 * rounding
    }

    /// [`adam_bound`] of each parameter of a tensor: moments `m`, `v` before step `t`.
    fn step_bounds(t: u64, m: &[f32], v: &[f32], g: &[f32], dg: &[f64], after: &[f32]) -> Vec<f64> {
        (0..g.len())
            .map(|i| adam_bound(t, m[i], v[i], g[i], dg[i], after[i]))
            .collect()
    }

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

    pub(crate) fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    pub(crate) fn max_abs(v: impl IntoIterator<Item = f32>) -> f64 {
        v.into_iter().fold(0.0f64, |m, x| m.max(f64::from(x.abs())))
    }

    /// The target critics: before a step, and ours and the oracle's after it.
    pub(crate) struct Targets<'a> {
        pub(crate) before: &'a [f32],
        pub(crate) ours: &'a [f32],
        pub(crate) oracle: &'a [(String, Var)],
    }

    /// A network's gradients and parameters after one step from the same state, whose
    /// moments before the step were `moments`: each gradient (behind `sums(name)` sums)
    /// against the oracle's, then each parameter (and target critic, given `polyak`)
    /// against the oracle's. The step's learning rate and Polyak rate are RLPD's defaults,
    /// which the pre-training's share.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn check_network(
        checks: &mut Checks,
        tensors: &[Named],
        sums: &dyn Fn(&str) -> usize,
        grad: &[f32],
        o_grads: &GradStore,
        moments: &Moments,
        t: u64,
        after: &[f32],
        o_vars: &[(String, Var)],
        polyak: Option<Targets>,
    ) {
        let tau = AgentConfig::default().tau;
        assert_eq!(tensors.len(), o_vars.len());
        for (k, (t_named, (name, var))) in tensors.iter().zip(o_vars).enumerate() {
            assert_eq!(&t_named.name, name);
            let o_grad = values(
                o_grads
                    .get(var.as_tensor())
                    .unwrap_or_else(|| panic!("the oracle has no gradient for {name}")),
            );
            let dg = gradient_bound(sums(name), &o_grad);
            checks.compare(&format!("d {name}"), &t_named.gather(grad), &o_grad, |i| {
                dg[i]
            });
            let (m, v) = (t_named.gather(&moments.m), t_named.gather(&moments.v));
            let ours = t_named.gather(after);
            let oracle = values(var.as_tensor());
            let dp = step_bounds(t, &m, &v, &o_grad, &dg, &oracle);
            checks.compare(name, &ours, &oracle, |i| dp[i]);
            if let Some(targets) = &polyak {
                let (t0, ours_t) = (t_named.gather(targets.before), t_named.gather(targets.ours));
                let o_t = values(targets.oracle[k].1.as_tensor());
                // t' = t + tau (p' - t): tau times the parameter's bound, and each side's
                // three roundings.
                let bound = |i: usize| {
                    let moved = tau * (f64::from(oracle[i]) - f64::from(t0[i])).abs();
                    tau * dp[i] + 6.0 * U * (f64::from(o_t[i].abs()) + moved)
                };
                checks.compare(&format!("target {name}"), &ours_t, &o_t, bound);
            }
        }
    }

    fn config() -> AgentConfig {
        AgentConfig {
            batch_size: 192,
            utd: 3,
            ..AgentConfig::default()
        }
    }

    const MINI: usize = 64;

    /// Deliberate bugs a step can be given, to show that the bounds catch them.
    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Mutation {
        None,
        /// Adam counts one step too many.
        AdamStep,
        /// One tensor's gradient comes out negated.
        Sign(usize),
    }

    /// [`Mutation::Sign`]: `tensor`'s gradient in `grad` negated.
    fn negate(tensor: &Named, grad: &mut [f32]) {
        let negated: Vec<f32> = tensor.gather(grad).iter().map(|g| -g).collect();
        tensor.scatter(grad, &negated);
    }

    /// One critic step of `ours` and of the oracle from the same state (the oracle takes
    /// ours first), on rows `k` of `b`.
    fn critic_step(
        ours: &mut Agent,
        oracle: &mut Oracle,
        b: &Batch,
        k: usize,
        bug: Mutation,
    ) -> Checks {
        oracle.sync_from(ours).unwrap();
        let target_before = ours.target.clone();
        let moments = ours.critic_opt.clone();
        if bug == Mutation::AdamStep {
            ours.critic_opt.t += 1;
        }
        let (loss, q) = ours.critic_step(b.rows(k * MINI, (k + 1) * MINI));
        let mb = BatchTensors::new(&rows(b, k * MINI, (k + 1) * MINI)).unwrap();
        let (o_loss, o_q, o_grads) = oracle.critic_step(&mb).unwrap();
        let tensors = params::critic_tensors();
        if let Mutation::Sign(n) = bug {
            negate(&tensors[n], &mut ours.critic_grad);
        }
        let mut checks = Checks::default();
        let w = ours.work.as_ref().unwrap();
        // q is Q_FORWARD deep, its target y LOSS_FORWARD (through the actor's action).
        let n = (Q_FORWARD + LOSS_FORWARD) as f64;
        let qs = || w.heads.iter().flat_map(|h| h.q.iter().copied());
        let size = max_abs(qs()) + max_abs(w.y.iter().copied());
        let apart = w
            .heads
            .iter()
            .flat_map(|h| h.q.iter().zip(&w.y).map(|(q, y)| q - y));
        let apart = max_abs(apart);
        let terms = (ENSEMBLE * MINI) as f64;
        // loss = mean (q - y)^2: each difference within n U of its terms' size, squared
        // (twice the difference times that), then the mean's own sum.
        let loss_bound = 2.0 * apart * n * U * size + terms * U * f64::from(loss);
        checks.scalar("critic loss", loss, o_loss, loss_bound);
        let q_bound = (Q_FORWARD as f64 + terms) * U * max_abs(qs());
        checks.scalar("mean Q", q, o_q, q_bound);
        let t = moments.t + 1;
        let targets = Targets {
            before: &target_before,
            ours: &ours.target,
            oracle: &oracle.target.params.0,
        };
        check_network(
            &mut checks,
            &tensors,
            &|name| gradient_sums(name, MINI),
            &ours.critic_grad,
            &o_grads,
            &moments,
            t,
            &ours.critic,
            &oracle.critic.params.0,
            Some(targets),
        );
        checks
    }

    /// The actor step, then the temperature's, likewise.
    fn actor_step(
        ours: &mut Agent,
        oracle: &mut Oracle,
        b: &Batch,
        k: usize,
        bug: Mutation,
    ) -> Checks {
        oracle.sync_from(ours).unwrap();
        let moments = ours.actor_opt.clone();
        if bug == Mutation::AdamStep {
            ours.actor_opt.t += 1;
        }
        let (loss, entropy) = ours.actor_step(b.rows(k * MINI, (k + 1) * MINI), None);
        let mb = BatchTensors::new(&rows(b, k * MINI, (k + 1) * MINI)).unwrap();
        let (o_loss, o_entropy, o_grads) = oracle.actor_step(&mb).unwrap();
        let tensors = params::actor_tensors();
        if let Mutation::Sign(n) = bug {
            negate(&tensors[n], &mut ours.actor_grad);
        }
        let mut checks = Checks::default();
        let w = ours.work.as_ref().unwrap();
        let temperature = f64::from(ours.temperature());
        let log_probs = max_abs(w.log_prob.iter().copied());
        let qs = max_abs(w.heads.iter().flat_map(|h| h.q.iter().copied()));
        let rows = MINI as f64;
        // A log-probability: the actor's outputs through the squash, then its few terms.
        let log_prob =
            (ACTOR_FORWARD * squash_gain()) as f64 * U * (log_probs + 1.0) + rows * U * log_probs;
        checks.scalar("entropy", entropy, o_entropy, log_prob);
        let q = (LOSS_FORWARD as f64 + (ENSEMBLE * MINI) as f64) * U * qs;
        checks.scalar("actor loss", loss, o_loss, temperature * log_prob + q);
        let t = moments.t + 1;
        check_network(
            &mut checks,
            &tensors,
            &|name| gradient_sums(name, MINI),
            &ours.actor_grad,
            &o_grads,
            &moments,
            t,
            &ours.actor,
            &oracle.actor.params.0,
            None,
        );
        // The temperature's gradient is exp(log T) (entropy - target): the entropy's bound
        // times T, through one Adam step of one parameter.
        let (m0, v0) = (ours.temperature_opt.m[0], ours.temperature_opt.v[0]);
        let t = ours.temperature_opt.t + 1;
        let gap = (f64::from(o_entropy) - oracle.target_entropy()) as f32;
        let g = gap * oracle.temperature().unwrap();
        ours.temperature_step(entropy);
        oracle.temperature_step(o_entropy).unwrap();
        let after = values(oracle.log_temperature.as_tensor())[0];
        let d_log = adam_bound(t, m0, v0, g, temperature * log_prob, after);
        let o_temperature = oracle.temperature().unwrap();
        let bound = f64::from(o_temperature) * (d_log + 2.0 * U);
        checks.scalar("temperature", ours.temperature(), o_temperature, bound);
        checks
    }

    /// Every step of one update (utd critic steps, the actor's and the temperature's) of
    /// `ours`, each from the state ours reached, against the oracle.
    fn check_update(ours: &mut Agent, oracle: &mut Oracle, b: &Batch, bug: Mutation) -> Checks {
        let utd = config().utd;
        ours.work = Some(Workspace::new(ours.kernels, MINI));
        ours.rng = update_rng(ours.seed, ours.updates);
        oracle.rng = update_rng(ours.seed, ours.updates);
        let mut all = Checks::default();
        for k in 0..utd {
            all.absorb(
                &format!("critic step {k}"),
                critic_step(ours, oracle, b, k, bug),
            );
        }
        all.absorb("actor step", actor_step(ours, oracle, b, utd - 1, bug));
        ours.updates += 1;
        all
    }

    /// [`check_update`] on the batch of `seed`; where that fails, the same update from the
    /// same state on two other batches, both of which must pass. No bound covers a ReLU
    /// whose input lies so close to zero that the two roundings put it on either side: the
    /// unit's gradient is then whole in one computation and zero in the other. About 1 step
    /// in 100 meets one (2 of 240 on an AMD EPYC), at random; a bug fails every batch.
    fn check_update_retrying(
        ours: &mut Agent,
        oracle: &mut Oracle,
        seed: u64,
        bug: Mutation,
    ) -> Checks {
        let saved = Snapshot::of(ours);
        let first = check_update(ours, oracle, &batch(192, seed), bug);
        if first.result().is_ok() {
            return first;
        }
        let mut last = first;
        for retry in 1..=2 {
            saved.restore(ours);
            let checks = check_update(ours, oracle, &batch(192, seed + 1000 * retry), bug);
            if checks.result().is_err() {
                let mut failed = checks;
                failed.failures.extend(last.failures);
                return failed;
            }
            last = checks;
        }
        last
    }

    /// An agent's state, through its checkpoint's tensors.
    struct Snapshot {
        tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
        steps: (u64, u64, u64),
        updates: u64,
    }

    impl Snapshot {
        fn of(a: &Agent) -> Snapshot {
            Snapshot {
                tensors: crate::checkpoint::tensors(a),
                steps: a.optimizer_steps(),
                updates: a.updates,
            }
        }

        fn restore(&self, a: &mut Agent) {
            let get = |name: &str, _: &[usize]| -> anyhow::Result<Vec<f32>> {
                let (_, _, v) = self.tensors.iter().find(|(n, _, _)| n == name).unwrap();
                Ok(v.clone())
            };
            crate::checkpoint::restore(a, &get, self.steps).unwrap();
            a.updates = self.updates;
        }
    }

    /// Two agents' checkpoint tensors, bit for bit.
    fn assert_same_bits(
        ours: &[(String, Vec<usize>, Vec<f32>)],
        want: &[(String, Vec<usize>, Vec<f32>)],
        what: &str,
    ) {
        assert_eq!(ours.len(), want.len());
        for ((name, _, a), (_, _, b)) in ours.iter().zip(want) {
            let same = a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "{name} differs on {what}");
        }
    }

    fn agent(seed: u64, kernels: Kernels) -> Agent {
        let mut a = Agent::new(config(), seed);
        a.set_kernels(kernels);
        a
    }

    #[test]
    fn initial_weights_are_the_same_draws() {
        let ours = Agent::new(config(), 3);
        let oracle = Oracle::new(config(), 3).unwrap();
        let nets = [
            (params::actor_tensors(), &ours.actor, &oracle.actor.params.0),
            (
                params::critic_tensors(),
                &ours.critic,
                &oracle.critic.params.0,
            ),
            (
                params::critic_tensors(),
                &ours.target,
                &oracle.target.params.0,
            ),
        ];
        for (tensors, buf, vars) in nets {
            for (t, (name, var)) in tensors.iter().zip(vars) {
                assert_eq!(t.gather(buf), values(var.as_tensor()), "{name}");
            }
        }
    }

    /// Two updates from the first draws, every step checked, on every copy of the kernels
    /// this CPU runs.
    #[test]
    fn each_step_matches_autograd_on_every_kernel_copy() {
        for kernels in Kernels::here() {
            let mut ours = agent(4, kernels);
            let mut oracle = Oracle::new(config(), 4).unwrap();
            for u in 0..2 {
                let checks = check_update_retrying(&mut ours, &mut oracle, 5 + u, Mutation::None);
                checks.print(&format!("{} kernels, update {u}", kernels.isa().name()));
                checks.assert_ok();
            }
        }
    }

    /// Whole updates on every copy of the kernels compute the same bits as the baseline's:
    /// the copies differ in instructions only, never in the order of a sum.
    #[test]
    fn every_kernel_copy_computes_the_same_bits() {
        let run = |kernels: Kernels| {
            let mut a = agent(6, kernels);
            for k in 0..3 {
                a.update(&batch(192, 20 + k)).unwrap();
            }
            crate::checkpoint::tensors(&a)
        };
        let baseline = run(Kernels::of(Isa::Baseline).unwrap());
        for kernels in Kernels::here() {
            let copy = format!("the {} kernels", kernels.isa().name());
            assert_same_bits(&run(kernels), &baseline, &copy);
        }
    }

    /// From a state deep into training (moments grown, Adam's bias corrections near one,
    /// the temperature moved), which the first updates do not reach; and there, Adam one
    /// step ahead fails the checks (its bias corrections differ by some 0.05% there).
    #[test]
    fn an_update_from_a_trained_state_matches_autograd_and_a_wrong_step_count_does_not() {
        let mut ours = agent(7, Kernels::chosen());
        for k in 0..200 {
            ours.update(&batch(192, 100 + k)).unwrap();
        }
        let mut oracle = Oracle::new(config(), 7).unwrap();
        let trained = Snapshot::of(&ours);
        let checks = check_update_retrying(&mut ours, &mut oracle, 99, Mutation::None);
        checks.print("a trained state");
        checks.assert_ok();

        trained.restore(&mut ours);
        let checks = check_update_retrying(&mut ours, &mut oracle, 99, Mutation::AdamStep);
        assert!(
            checks.result().is_err(),
            "Adam one step ahead passed the checks from a trained state"
        );
    }

    /// An update is what the checks above step through: utd critic steps on consecutive
    /// minibatches, then the actor's and the temperature's on the last, with the noise of
    /// `update_rng(seed, updates)`.
    #[test]
    fn an_update_is_its_steps() {
        let b = batch(192, 30);
        let mut whole = agent(8, Kernels::chosen());
        let mut stepped = agent(8, Kernels::chosen());
        for _ in 0..2 {
            whole.update(&b).unwrap();
            stepped.work = Some(Workspace::new(stepped.kernels, MINI));
            stepped.rng = update_rng(stepped.seed, stepped.updates);
            for k in 0..config().utd {
                stepped.critic_step(b.rows(k * MINI, (k + 1) * MINI));
            }
            let (_, entropy) = stepped.actor_step(b.rows(2 * MINI, 3 * MINI), None);
            stepped.temperature_step(entropy);
            stepped.updates += 1;
        }
        assert_same_bits(
            &crate::checkpoint::tensors(&whole),
            &crate::checkpoint::tensors(&stepped),
            "the stepped agent",
        );
    }

    /// From the first draws: Adam one step ahead fails, and so does each gradient negated
    /// alone, in either network.
    #[test]
    fn deliberate_bugs_fail_the_checks() {
        let b = batch(192, 5);
        let fresh = || {
            (
                agent(4, Kernels::chosen()),
                Oracle::new(config(), 4).unwrap(),
            )
        };
        let (mut ours, mut oracle) = fresh();
        ours.work = Some(Workspace::new(ours.kernels, MINI));
        assert!(
            critic_step(&mut ours, &mut oracle, &b, 0, Mutation::AdamStep)
                .result()
                .is_err()
        );
        for n in 0..params::critic_tensors().len() {
            let (mut ours, mut oracle) = fresh();
            ours.work = Some(Workspace::new(ours.kernels, MINI));
            let checks = critic_step(&mut ours, &mut oracle, &b, 0, Mutation::Sign(n));
            assert!(
                checks.result().is_err(),
                "{} negated passed",
                params::critic_tensors()[n].name
            );
        }
        for n in 0..params::actor_tensors().len() {
            let (mut ours, mut oracle) = fresh();
            ours.work = Some(Workspace::new(ours.kernels, MINI));
            let checks = actor_step(&mut ours, &mut oracle, &b, 0, Mutation::Sign(n));
            assert!(
                checks.result().is_err(),
                "{} negated passed",
                params::actor_tensors()[n].name
            );
        }
    }
}
