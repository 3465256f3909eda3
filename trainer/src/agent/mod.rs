//! RLPD (Ball et al. 2023) as FastRLAP uses it: SAC with a 10-critic ensemble whose target
//! is the minimum of two random heads, LayerNorm in the critics, a high update-to-data ratio,
//! and the shifted-tanh policy around the previous action.
//!
//! The update is written out as explicit forward and backward passes over buffers made
//! once: an update allocates nothing and builds no graph. Each critic head's forward pass,
//! backward pass, Adam step and Polyak blend run as one task, the heads on all cores.

#[cfg(test)]
pub(crate) mod oracle;
pub mod policy;

use anyhow::{Result, bail};
use fastrlap_onnx::nets::{ACTIONS, FEATURES, PROJECTION, PROPRIO};
use fastrlap_practice::control::inverse_shifted_tanh;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::engine::adam::{AdamConfig, Moments};
use crate::engine::params::{self, ACTOR_OUT, CRITIC_IN, ENSEMBLE, actor, critic, head};
use crate::engine::passes::{
    CriticStep, HeadPass, MlpPass, ProjectionPass, regress_critic, target_pair,
};
use crate::isa::Kernels;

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

    /// Refuses a batch whose columns do not hold `len()` rows of the networks' widths.
    fn check(&self) -> Result<()> {
        crate::engine::check_columns(
            self.len(),
            &[
                ("features", &self.features, FEATURES),
                ("proprio", &self.proprio, PROPRIO),
                ("actions", &self.actions, ACTIONS),
                ("next_features", &self.next_features, FEATURES),
                ("next_proprio", &self.next_proprio, PROPRIO),
                ("masks", &self.masks, 1),
            ],
        )
    }

    /// Rows `from..to`, borrowed.
    fn rows(&self, from: usize, to: usize) -> Rows<'_> {
        fn take(v: &[f32], w: usize, from: usize, to: usize) -> &[f32] {
            &v[from * w..to * w]
        }
        let take = |v, w| take(v, w, from, to);
        Rows {
            n: to - from,
            features: take(&self.features, FEATURES),
            proprio: take(&self.proprio, PROPRIO),
            actions: take(&self.actions, ACTIONS),
            rewards: take(&self.rewards, 1),
            next_features: take(&self.next_features, FEATURES),
            next_proprio: take(&self.next_proprio, PROPRIO),
            masks: take(&self.masks, 1),
        }
    }
}

/// A minibatch: rows of a [`Batch`].
#[derive(Clone, Copy)]
struct Rows<'a> {
    n: usize,
    features: &'a [f32],
    proprio: &'a [f32],
    actions: &'a [f32],
    rewards: &'a [f32],
    next_features: &'a [f32],
    next_proprio: &'a [f32],
    masks: &'a [f32],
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

/// Every buffer of an update over minibatches of `rows` rows.
struct Workspace {
    rows: usize,
    eps: Vec<f32>,
    action: Vec<f32>,
    log_prob: Vec<f32>,
    y: Vec<f32>,
    actor: MlpPass,
    critic: ProjectionPass,
    target: ProjectionPass,
    heads: Vec<HeadPass>,
    target_heads: Vec<HeadPass>,
    d_input: Vec<f32>,
    /// The heads' gradient blocks of an actor step, which changes no critic parameter.
    frozen_grad: Vec<f32>,
}

impl Workspace {
    fn new(k: Kernels, rows: usize) -> Workspace {
        Workspace {
            rows,
            eps: vec![0.0; rows * ACTIONS],
            action: vec![0.0; rows * ACTIONS],
            log_prob: vec![0.0; rows],
            y: vec![0.0; rows],
            actor: MlpPass::new(k, actor::MLP, rows),
            critic: ProjectionPass::new(k, rows, CRITIC_IN),
            target: ProjectionPass::new(k, rows, CRITIC_IN),
            heads: (0..ENSEMBLE).map(|_| HeadPass::new(k, rows)).collect(),
            target_heads: (0..2).map(|_| HeadPass::new(k, rows)).collect(),
            d_input: vec![0.0; rows * 2 * PROJECTION],
            frozen_grad: vec![0.0; ENSEMBLE * head::LEN],
        }
    }
}

/// Row `r`'s mean and clamped log-std of action coordinate `c`, from the actor's output.
fn gaussian(pass: &MlpPass, r: usize, c: usize) -> (f32, f32) {
    let o = &pass.out[r * ACTOR_OUT..(r + 1) * ACTOR_OUT];
    (o[c], policy::clamp_log_std(o[ACTIONS + c]))
}

/// Samples the policy for every row of `pass` with noise `eps`, around the previous
/// action in `proprio`: actions into `action`, log-probabilities into `log_prob`.
fn sample(
    pass: &MlpPass,
    proprio: &[f32],
    eps: &[f32],
    d: f32,
    action: &mut [f32],
    log_prob: &mut [f32],
) {
    for (r, lp) in log_prob.iter_mut().enumerate() {
        *lp = 0.0;
        for c in 0..ACTIONS {
            let (mean, log_std) = gaussian(pass, r, c);
            let prev = proprio[r * PROPRIO + PREV_ACTION + c];
            let s = policy::squash(mean, log_std, prev, eps[r * ACTIONS + c], d);
            action[r * ACTIONS + c] = s.action;
            *lp += s.log_prob;
        }
    }
}

/// The negative log-likelihood of `b`'s actions under the actor (per row and coordinate,
/// without constants) and its gradient into `grad`. The shifted tanh is inverted to the
/// Gaussian's space, where the likelihood has a closed form; an action outside the
/// squash's reach from the previous action (the demo driver is not bound by it) counts as
/// the nearest one inside.
fn demo_likelihood(
    k: Kernels,
    pass: &mut Option<MlpPass>,
    actor: &[f32],
    b: Rows,
    d: f32,
    grad: &mut [f32],
) -> f32 {
    if pass.as_ref().is_none_or(|p| p.rows() != b.n) {
        *pass = Some(MlpPass::new(k, actor::MLP, b.n));
    }
    let pass = pass.as_mut().expect("made above");
    pass.forward(actor, b.features, b.proprio);
    let mut loss = 0.0;
    let scale = 1.0 / (b.n * ACTIONS) as f32;
    for r in 0..b.n {
        for c in 0..ACTIONS {
            let (mean, log_std) = gaussian(pass, r, c);
            let raw = pass.out[r * ACTOR_OUT + ACTIONS + c];
            let prev = b.proprio[r * PROPRIO + PREV_ACTION + c];
            let target = inverse_shifted_tanh(b.actions[r * ACTIONS + c], prev, d);
            let (nll, dm, dl) = policy::gaussian_nll(target, mean, log_std);
            loss += nll * scale;
            pass.d_out[r * ACTOR_OUT + c] = dm * scale;
            pass.d_out[r * ACTOR_OUT + ACTIONS + c] = dl * scale * policy::clamp_log_std_pass(raw);
        }
    }
    pass.backward(actor, b.features, b.proprio, grad);
    loss
}

/// The noise generator of update `n`.
fn update_rng(seed: u64, n: u64) -> Xoshiro256PlusPlus {
    Xoshiro256PlusPlus::seed_from_u64(seed ^ n.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// Actor, critic ensemble, target critics, temperature and their optimisers, each network
/// one flat buffer (laid out in [`params`]).
pub struct Agent {
    pub config: AgentConfig,
    /// Full updates (utd critic steps + actor + temperature) done.
    pub updates: u64,
    pub seed: u64,
    /// The copy of the element-wise kernels the update runs.
    kernels: Kernels,
    pub(crate) actor: Vec<f32>,
    pub(crate) critic: Vec<f32>,
    pub(crate) target: Vec<f32>,
    pub(crate) log_temperature: f32,
    pub(crate) actor_opt: Moments,
    pub(crate) critic_opt: Moments,
    pub(crate) temperature_opt: Moments,
    actor_grad: Vec<f32>,
    critic_grad: Vec<f32>,
    /// The prior's gradient, where an update has one.
    prior_grad: Vec<f32>,
    /// Noise of the current update: reseeded from (seed, update count) at each update, so
    /// that a run resumed from a checkpoint draws the same noise.
    rng: Xoshiro256PlusPlus,
    work: Option<Workspace>,
    single: Option<MlpPass>,
    cloning: Option<MlpPass>,
}

impl Agent {
    pub fn new(config: AgentConfig, seed: u64) -> Agent {
        let (actor, critic) = params::initial(seed);
        Agent {
            log_temperature: config.initial_temperature.ln() as f32,
            config,
            updates: 0,
            seed,
            kernels: Kernels::chosen(),
            target: critic.clone(),
            actor_opt: Moments::new(actor::LEN),
            critic_opt: Moments::new(critic::LEN),
            temperature_opt: Moments::new(1),
            actor_grad: vec![0.0; actor::LEN],
            critic_grad: vec![0.0; critic::LEN],
            prior_grad: Vec::new(),
            actor,
            critic,
            rng: update_rng(seed, u64::MAX),
            work: None,
            single: None,
            cloning: None,
        }
    }

    /// Runs the update on `kernels` from now on (every copy computes the same bits; the
    /// choice is one of speed, and the tests run each).
    pub fn set_kernels(&mut self, kernels: Kernels) {
        self.kernels = kernels;
        self.work = None;
        self.single = None;
        self.cloning = None;
    }

    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    pub fn temperature(&self) -> f32 {
        self.log_temperature.exp()
    }

    pub fn target_entropy(&self) -> f64 {
        let past = self.updates.saturating_sub(self.config.entropy_decay_after);
        self.config.target_entropy - self.config.target_entropy_decay * past as f64
    }

    fn adam(&self) -> AdamConfig {
        AdamConfig {
            lr: self.config.lr,
            ..AdamConfig::default()
        }
    }

    fn draw_noise(rng: &mut Xoshiro256PlusPlus, eps: &mut [f32]) {
        for e in eps {
            *e = StandardNormal.sample(rng);
        }
    }

    /// One update on `batch` (of `batch_size` transitions).
    pub fn update(&mut self, batch: &Batch) -> Result<UpdateInfo> {
        self.update_with_prior(batch, None)
    }

    /// One update on `batch`, its actor step's loss plus `weight` times the negative
    /// log-likelihood of the demonstrated actions of `prior` (a prior toward the demo lap;
    /// `None`: RLPD's update).
    pub fn update_with_prior(
        &mut self,
        batch: &Batch,
        prior: Option<(&Batch, f32)>,
    ) -> Result<UpdateInfo> {
        batch.check()?;
        if let Some((p, _)) = prior {
            p.check()?;
            if p.is_empty() {
                bail!("a prior of no demonstrated actions");
            }
        }
        let utd = self.config.utd.max(1);
        let mini = batch.len() / utd;
        if mini == 0 {
            bail!(
                "a batch of {} transitions cannot make {utd} minibatches",
                batch.len()
            );
        }
        if self.work.as_ref().is_none_or(|w| w.rows != mini) {
            self.work = Some(Workspace::new(self.kernels, mini));
        }
        self.rng = update_rng(self.seed, self.updates);
        let mut info = UpdateInfo::default();
        for k in 0..utd {
            let (loss, q) = self.critic_step(batch.rows(k * mini, (k + 1) * mini));
            info.critic_loss += loss / utd as f32;
            info.q = q;
        }
        let last = batch.rows((utd - 1) * mini, utd * mini);
        let prior = prior.map(|(p, w)| (p.rows(0, p.len()), w));
        let (loss, entropy) = self.actor_step(last, prior);
        self.temperature_step(entropy);
        self.updates += 1;
        info.actor_loss = loss;
        info.entropy = entropy;
        info.temperature = self.temperature();
        Ok(info)
    }

    /// One critic step: the target from two random target heads at (s', a' ~ pi(s')),
    /// then the mean squared error of every head, Adam, and the Polyak blend. Returns the
    /// loss and the mean Q.
    fn critic_step(&mut self, b: Rows) -> (f32, f32) {
        let adam = self.adam();
        let (gamma, tau, d) = (
            self.config.gamma as f32,
            self.config.tau as f32,
            self.config.action_range,
        );
        let k = self.kernels;
        let Agent {
            actor,
            critic,
            target,
            critic_opt,
            critic_grad,
            rng,
            work,
            ..
        } = self;
        let w = work.as_mut().expect("made by update");
        Self::draw_noise(rng, &mut w.eps);
        let i = rng.random_range(0..ENSEMBLE);
        let mut j = rng.random_range(0..ENSEMBLE - 1);
        if j >= i {
            j += 1;
        }
        let Workspace {
            eps,
            action,
            log_prob,
            y,
            actor: actor_pass,
            critic: critic_in,
            target: target_in,
            heads,
            target_heads,
            d_input,
            ..
        } = w;
        rayon::join(
            || {
                actor_pass.forward(actor, b.next_features, b.next_proprio);
                sample(actor_pass, b.next_proprio, eps, d, action, log_prob);
            },
            || {
                rayon::join(
                    || target_in.forward(target, b.next_features, b.next_proprio),
                    || critic_in.forward(critic, b.features, b.proprio),
                )
            },
        );
        target_in.set_action(action);
        critic_in.set_action(b.actions);
        target_pair(target_heads, target, &target_in.out, (i, j));
        for (r, y) in y.iter_mut().enumerate() {
            let (qi, qj) = (target_heads[0].q[r], target_heads[1].q[r]);
            *y = policy::bootstrap(b.rewards[r], b.masks[r], qi, qj, gamma);
        }

        let net = CriticStep {
            params: critic,
            grad: critic_grad,
            opt: critic_opt,
            target,
        };
        let (squares, q_sum) = regress_critic(
            k,
            net,
            &adam,
            tau,
            critic_in,
            heads,
            d_input,
            (b.features, b.proprio),
            y,
            None,
        );
        let n = (ENSEMBLE * b.n) as f32;
        (squares / n, q_sum / n)
    }

    /// The actor's step on a minibatch: temperature x log pi - mean Q over the heads (held
    /// constant), and Adam. Returns the loss and the entropy estimate.
    fn actor_step(&mut self, b: Rows, prior: Option<(Rows, f32)>) -> (f32, f32) {
        let adam = self.adam();
        let d = self.config.action_range;
        let temperature = self.temperature();
        let k = self.kernels;
        let Agent {
            actor,
            critic,
            actor_opt,
            actor_grad,
            prior_grad,
            cloning,
            rng,
            work,
            ..
        } = self;
        let w = work.as_mut().expect("made by update");
        Self::draw_noise(rng, &mut w.eps);
        let Workspace {
            eps,
            action,
            log_prob,
            actor: actor_pass,
            critic: critic_in,
            heads,
            frozen_grad,
            ..
        } = w;
        rayon::join(
            || {
                actor_pass.forward(actor, b.features, b.proprio);
                sample(actor_pass, b.proprio, eps, d, action, log_prob);
            },
            || critic_in.forward(critic, b.features, b.proprio),
        );
        critic_in.set_action(action);
        let x = &critic_in.out;
        let dq = -1.0 / (ENSEMBLE * b.n) as f32;
        let q_sum: f32 = heads
            .par_iter_mut()
            .zip(critic[critic::HEADS..].par_chunks(head::LEN))
            .zip(frozen_grad.par_chunks_mut(head::LEN))
            .map(|((pass, p), g)| {
                pass.forward(p, x);
                pass.dq.fill(dq);
                pass.backward(p, x, g, false, 2 * PROJECTION..CRITIC_IN);
                pass.q.iter().sum::<f32>()
            })
            .sum();

        let n = b.n as f32;
        let d_log_prob = temperature / n;
        for r in 0..b.n {
            for c in 0..ACTIONS {
                let d_action: f32 = heads.iter().map(|h| h.dx[r * ACTIONS + c]).sum();
                let (mean, _) = gaussian(actor_pass, r, c);
                let raw = actor_pass.out[r * ACTOR_OUT + ACTIONS + c];
                let prev = b.proprio[r * PROPRIO + PREV_ACTION + c];
                let (dm, dl) = policy::squash_backward(
                    mean,
                    raw,
                    prev,
                    eps[r * ACTIONS + c],
                    d,
                    d_action,
                    d_log_prob,
                );
                actor_pass.d_out[r * ACTOR_OUT + c] = dm;
                actor_pass.d_out[r * ACTOR_OUT + ACTIONS + c] = dl;
            }
        }
        actor_pass.backward(actor, b.features, b.proprio, actor_grad);
        if let Some((p, weight)) = prior {
            prior_grad.resize(actor::LEN, 0.0);
            demo_likelihood(k, cloning, actor, p, d, prior_grad);
            for (g, pg) in actor_grad.iter_mut().zip(prior_grad.iter()) {
                *g += weight * pg;
            }
        }
        let rates = actor_opt.next(&adam);
        rates.step(k, actor, &mut actor_opt.m, &mut actor_opt.v, actor_grad);

        let log_prob_sum: f32 = log_prob.iter().sum();
        let loss = (temperature * log_prob_sum - q_sum / ENSEMBLE as f32) / n;
        (loss, -log_prob_sum / n)
    }

    /// One behaviour-cloning step of the actor on `batch` (the demo lap's transitions):
    /// the negative log-likelihood of each demonstrated action under the policy (see
    /// [`demo_likelihood`]), Adam on the actor alone. It gives the actor the demo's way of
    /// driving, and a confidence from how well it fits, before practice starts. Returns the
    /// loss.
    pub fn clone_step(&mut self, batch: &Batch) -> Result<f32> {
        batch.check()?;
        if batch.is_empty() {
            bail!("behaviour cloning on an empty batch");
        }
        let adam = self.adam();
        let (d, k) = (self.config.action_range, self.kernels);
        let Agent {
            actor,
            actor_opt,
            actor_grad,
            cloning,
            ..
        } = self;
        let loss = demo_likelihood(k, cloning, actor, batch.rows(0, batch.len()), d, actor_grad);
        let rates = actor_opt.next(&adam);
        rates.step(k, actor, &mut actor_opt.m, &mut actor_opt.v, actor_grad);
        Ok(loss)
    }

    /// temperature * (entropy - target): lowers the temperature when entropy is above
    /// target.
    fn temperature_step(&mut self, entropy: f32) {
        let gap = (f64::from(entropy) - self.target_entropy()) as f32;
        let grad = [gap * self.log_temperature.exp()];
        let rates = self.temperature_opt.next(&self.adam());
        let mut p = [self.log_temperature];
        rates.step(
            self.kernels,
            &mut p,
            &mut self.temperature_opt.m,
            &mut self.temperature_opt.v,
            &grad,
        );
        self.log_temperature = p[0];
    }

    /// The policy's mean and clamped log-std for one observation.
    pub fn policy(&mut self, features: &[f32], proprio: &[f32]) -> Result<([f32; 2], [f32; 2])> {
        if features.len() != FEATURES || proprio.len() != PROPRIO {
            bail!(
                "an observation is {FEATURES} features and {PROPRIO} proprioception values, \
                 not {} and {}",
                features.len(),
                proprio.len()
            );
        }
        let k = self.kernels;
        let pass = self
            .single
            .get_or_insert_with(|| MlpPass::new(k, actor::MLP, 1));
        pass.forward(&self.actor, features, proprio);
        let (m0, l0) = gaussian(pass, 0, 0);
        let (m1, l1) = gaussian(pass, 0, 1);
        Ok(([m0, m1], [l0, l1]))
    }

    /// The policy's action for one observation: its mean (`explore = false`) or a sample,
    /// squashed around the previous action in `proprio`.
    pub fn act(
        &mut self,
        features: &[f32],
        proprio: &[f32],
        explore: bool,
    ) -> Result<[f32; ACTIONS]> {
        let (mean, log_std) = self.policy(features, proprio)?;
        let mut eps = [0.0f32; ACTIONS];
        if explore {
            Self::draw_noise(&mut self.rng, &mut eps);
        }
        Ok(std::array::from_fn(|c| {
            policy::squash(
                mean[c],
                log_std[c],
                proprio[PREV_ACTION + c],
                eps[c],
                self.config.action_range,
            )
            .action
        }))
    }

    /// Steps each optimiser has taken: (actor, critic, temperature).
    pub fn optimizer_steps(&self) -> (u64, u64, u64) {
        (self.actor_opt.t, self.critic_opt.t, self.temperature_opt.t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The mean action's distance from the batch's, over its rows.
    fn imitation_error(agent: &mut Agent, b: &Batch) -> f32 {
        let mut sum = 0.0;
        for r in 0..b.len() {
            let features = &b.features[r * FEATURES..(r + 1) * FEATURES];
            let proprio = &b.proprio[r * PROPRIO..(r + 1) * PROPRIO];
            let a = agent.act(features, proprio, false).unwrap();
            for (c, v) in a.iter().enumerate() {
                sum += (v - b.actions[r * ACTIONS + c]).abs();
            }
        }
        sum / (b.len() * ACTIONS) as f32
    }

    #[test]
    fn behaviour_cloning_brings_the_actor_to_the_demonstrated_actions() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let mut batch = crate::bench::random_batch(64, &mut rng);
        // Demonstrated actions within the squash's reach, depending on the observation.
        for r in 0..batch.len() {
            for c in 0..ACTIONS {
                let prev = batch.proprio[r * PROPRIO + PREV_ACTION + c];
                let sign = if batch.features[r * FEATURES + c] > 1.0 {
                    1.0
                } else {
                    -1.0
                };
                batch.actions[r * ACTIONS + c] = (prev + 0.15 * sign).clamp(-1.0, 1.0);
            }
        }
        let mut agent = Agent::new(AgentConfig::default(), 0);
        let before = imitation_error(&mut agent, &batch);
        let first = agent.clone_step(&batch).unwrap();
        let mut last = first;
        for _ in 0..300 {
            last = agent.clone_step(&batch).unwrap();
        }
        let after = imitation_error(&mut agent, &batch);
        assert!(last < first - 1.0, "loss {first} -> {last}");
        assert!(after < 0.3 * before, "imitation error {before} -> {after}");
        // The critics are left alone.
        let fresh = Agent::new(AgentConfig::default(), 0);
        assert_eq!(agent.critic, fresh.critic);
        assert_eq!(agent.updates, 0);
    }

    #[test]
    fn a_prior_pulls_the_actor_toward_the_demonstrated_actions_and_none_is_rlpd() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
        let batch = crate::bench::random_batch(512, &mut rng);
        let mut demo = crate::bench::random_batch(64, &mut rng);
        for r in 0..demo.len() {
            for c in 0..ACTIONS {
                let prev = demo.proprio[r * PROPRIO + PREV_ACTION + c];
                demo.actions[r * ACTIONS + c] = (prev - 0.15).clamp(-1.0, 1.0);
            }
        }
        let mut plain = Agent::new(AgentConfig::default(), 0);
        let mut weightless = Agent::new(AgentConfig::default(), 0);
        let mut pulled = Agent::new(AgentConfig::default(), 0);
        for n in 0..20 {
            plain.update(&batch).unwrap();
            weightless
                .update_with_prior(&batch, Some((&demo, 0.0)))
                .unwrap();
            pulled
                .update_with_prior(&batch, Some((&demo, 5.0)))
                .unwrap();
            if n == 0 {
                // The critic steps come before the actor's: only the actor differs yet.
                assert!(plain.critic == pulled.critic && plain.actor != pulled.actor);
            }
        }
        assert!(
            plain.actor == weightless.actor,
            "a weight of 0 is RLPD's update"
        );
        let (e_plain, e_pulled) = (
            imitation_error(&mut plain, &demo),
            imitation_error(&mut pulled, &demo),
        );
        assert!(e_pulled < 0.7 * e_plain, "{e_plain} -> {e_pulled}");
        let mut empty = demo.clone();
        empty.actions.clear();
        assert!(
            pulled
                .update_with_prior(&batch, Some((&empty, 1.0)))
                .is_err()
        );
    }

    #[test]
    fn behaviour_cloning_refuses_a_malformed_batch() {
        let mut agent = Agent::new(AgentConfig::default(), 0);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let mut batch = crate::bench::random_batch(8, &mut rng);
        batch.actions.pop();
        let e = agent.clone_step(&batch).unwrap_err().to_string();
        assert!(e.contains("actions"), "{e}");
        assert!(agent.clone_step(&Batch::default()).is_err());
    }
}
