//! The IQL learner on the engine: encoder, critic ensemble, target, value and policy, each
//! one flat buffer with its Adam moments, and one update written out as explicit passes
//! (expectile value loss, critic loss through the encoder, advantage-weighted policy).

use super::*;
use crate::checkpoint::{self, Lookup, NamedTensor};
use crate::engine::adam::{AdamConfig, Moments};
use crate::engine::conv::EncoderPass;
use crate::engine::params::{self, CRITIC_IN, ENSEMBLE, Named, actor, critic, encoder, value};
use crate::engine::passes::{
    CriticStep, HeadPass, MlpPass, ProjectionPass, regress_critic, target_pair,
};
use crate::isa::Kernels;
use fastrlap_onnx::nets::{FEATURES, PROJECTION};

/// IQL's asymmetric squared loss |tau - 1(u < 0)| u^2 of one residual, and its gradient.
pub(super) fn expectile(u: f32, tau: f32) -> (f32, f32) {
    let w = if u < 0.0 { 1.0 - tau } else { tau };
    (w * u * u, 2.0 * w * u)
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

/// One network's parameters, Adam moments and gradient.
pub(super) struct Net {
    pub(super) params: Vec<f32>,
    pub(super) opt: Moments,
    pub(super) grad: Vec<f32>,
}

impl Net {
    fn new(params: Vec<f32>) -> Net {
        let len = params.len();
        Net {
            params,
            opt: Moments::new(len),
            grad: vec![0.0; len],
        }
    }

    fn step(&mut self, k: Kernels, adam: &AdamConfig) {
        let rates = self.opt.next(adam);
        rates.step(
            k,
            &mut self.params,
            &mut self.opt.m,
            &mut self.opt.v,
            &self.grad,
        );
    }
}

/// A network's named tensors.
type Tensors = fn() -> Vec<Named>;

/// Each network's optimiser's name in a checkpoint and its tensors: the encoder, the
/// critic, the value, the actor.
const NETS: [(&str, Tensors); 4] = [
    ("encoder_opt", params::encoder_tensors),
    ("critic_opt", params::critic_tensors),
    ("value_opt", params::value_tensors),
    ("actor_opt", params::actor_tensors),
];

/// Every buffer of an update over batches of `rows`.
struct Workspace {
    rows: usize,
    encoder: EncoderPass,
    next_encoder: EncoderPass,
    next_value: MlpPass,
    value: MlpPass,
    actor: MlpPass,
    critic: ProjectionPass,
    target: ProjectionPass,
    heads: Vec<HeadPass>,
    target_heads: Vec<HeadPass>,
    y: Vec<f32>,
    qt: Vec<f32>,
    d_input: Vec<f32>,
    d_features: Vec<f32>,
}

impl Workspace {
    fn new(k: Kernels, rows: usize) -> Workspace {
        Workspace {
            rows,
            encoder: EncoderPass::new(k, rows),
            next_encoder: EncoderPass::new(k, rows),
            next_value: MlpPass::new(k, value::MLP, rows),
            value: MlpPass::new(k, value::MLP, rows),
            actor: MlpPass::new(k, actor::MLP, rows),
            critic: ProjectionPass::new(k, rows, CRITIC_IN),
            target: ProjectionPass::new(k, rows, CRITIC_IN),
            heads: (0..ENSEMBLE).map(|_| HeadPass::new(k, rows)).collect(),
            target_heads: (0..2).map(|_| HeadPass::new(k, rows)).collect(),
            y: vec![0.0; rows],
            qt: vec![0.0; rows],
            d_input: vec![0.0; rows * 2 * PROJECTION],
            d_features: vec![0.0; rows * FEATURES],
        }
    }
}

/// The networks and their optimisers.
pub struct Learner {
    pub config: PretrainConfig,
    kernels: Kernels,
    pub(super) encoder: Net,
    pub(super) critic: Net,
    pub(super) target: Vec<f32>,
    pub(super) value: Net,
    pub(super) actor: Net,
    pub step: u64,
    work: Option<Workspace>,
}

impl Learner {
    /// The encoder from the exported form's random initialisation of `encoder_seed`; the
    /// critic, value and actor drawn in that order from `seed`.
    pub fn new(config: PretrainConfig) -> Learner {
        let weights = EncoderWeights::random(config.encoder_seed);
        let encoder = encoder::from_weights(&weights).expect("the exported encoder's shape");
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(config.seed);
        let critic = params::draw(&mut rng, &params::critic_tensors(), critic::LEN);
        let value = params::draw(&mut rng, &params::value_tensors(), value::LEN);
        let actor = params::draw(&mut rng, &params::actor_tensors(), actor::LEN);
        Learner {
            config,
            kernels: Kernels::chosen(),
            encoder: Net::new(encoder),
            target: critic.clone(),
            critic: Net::new(critic),
            value: Net::new(value),
            actor: Net::new(actor),
            step: 0,
            work: None,
        }
    }

    /// Runs the update on `kernels` from now on (the same bits on every copy but AVX-512's,
    /// whose convolutions sum in another order).
    #[cfg(test)]
    pub(super) fn set_kernels(&mut self, kernels: Kernels) {
        self.kernels = kernels;
        self.work = None;
    }

    /// The networks in [`NETS`]'s order.
    pub(super) fn nets_mut(&mut self) -> [&mut Net; 4] {
        [
            &mut self.encoder,
            &mut self.critic,
            &mut self.value,
            &mut self.actor,
        ]
    }

    /// The encoder in its exported form.
    pub fn encoder_weights(&self) -> EncoderWeights {
        encoder::to_weights(&self.encoder.params)
    }

    pub(super) fn update(&mut self, b: &Batch, rng: &mut impl Rng) -> Result<Losses> {
        b.check()?;
        let (n, k) = (b.len(), self.kernels);
        if self.work.as_ref().is_none_or(|w| w.rows != n) {
            self.work = Some(Workspace::new(k, n));
        }
        let c = &self.config;
        let adam = AdamConfig {
            lr: c.lr,
            ..AdamConfig::default()
        };
        let (gamma, tau, expectile_tau, temperature) = (
            c.gamma as f32,
            c.tau as f32,
            c.expectile as f32,
            c.temperature as f32,
        );
        let i = rng.random_range(0..ENSEMBLE);
        let j = (i + 1 + rng.random_range(0..ENSEMBLE - 1)) % ENSEMBLE;
        let Learner {
            encoder: enc,
            critic: cri,
            target,
            value: val,
            actor: act,
            work,
            ..
        } = self;
        let w = work.as_mut().expect("made above");

        // Features of both frames; the next ones only feed the bootstrap.
        rayon::join(
            || w.encoder.forward(&enc.params, &b.frames),
            || w.next_encoder.forward(&enc.params, &b.next_frames),
        );
        let features = w.encoder.features();
        let next_features = w.next_encoder.features();

        // Forwards, all from the parameters before this update's steps.
        rayon::join(
            || {
                w.next_value
                    .forward(&val.params, next_features, &b.next_proprio)
            },
            || {
                rayon::join(
                    || w.value.forward(&val.params, features, &b.proprio),
                    || w.actor.forward(&act.params, features, &b.proprio),
                )
            },
        );
        for ((y, r), v) in w.y.iter_mut().zip(&b.rewards).zip(&w.next_value.out) {
            *y = r + v * gamma;
        }
        w.target.forward(target, features, &b.proprio);
        w.target.set_action(&b.actions);
        target_pair(&mut w.target_heads, target, &w.target.out, (i, j));
        for (r, qt) in w.qt.iter_mut().enumerate() {
            *qt = w.target_heads[0].q[r].min(w.target_heads[1].q[r]);
        }

        // V(s, g) -> the expectile of the target's Q.
        let inv_n = 1.0 / n as f32;
        let (mut value_loss, mut v_sum) = (0.0f32, 0.0f32);
        for ((d, v), qt) in w.value.d_out.iter_mut().zip(&w.value.out).zip(&w.qt) {
            let (loss, grad) = expectile(qt - v, expectile_tau);
            value_loss += loss * inv_n;
            v_sum += v;
            *d = -grad * inv_n;
        }

        // Advantage-weighted regression onto the dataset's actions (before the squashing).
        let mut actor_loss = 0.0f32;
        let half_log_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
        for r in 0..n {
            let weight = ((w.qt[r] - w.value.out[r]) * temperature)
                .exp()
                .clamp(0.0, 100.0);
            let out = &w.actor.out[r * ACTOR_OUT..(r + 1) * ACTOR_OUT];
            let d_out = &mut w.actor.d_out[r * ACTOR_OUT..(r + 1) * ACTOR_OUT];
            for a in 0..ACTIONS {
                let (mean, raw) = (out[a], out[ACTIONS + a]);
                let log_std = crate::agent::policy::clamp_log_std(raw);
                let (nll, dm, dl) = crate::agent::policy::gaussian_nll(
                    b.unsquashed[r * ACTIONS + a],
                    mean,
                    log_std,
                );
                actor_loss += weight * (nll + half_log_2pi) * inv_n;
                d_out[a] = weight * dm * inv_n;
                d_out[ACTIONS + a] =
                    weight * dl * inv_n * crate::agent::policy::clamp_log_std_pass(raw);
            }
        }
        rayon::join(
            || {
                w.value
                    .backward(&val.params, features, &b.proprio, &mut val.grad);
                val.step(k, &adam);
            },
            || {
                w.actor
                    .backward(&act.params, features, &b.proprio, &mut act.grad);
                act.step(k, &adam);
            },
        );

        // Q(s, a, g) -> r + gamma V(s', g), each head on its own core; the encoder learns
        // from this loss alone.
        w.critic.forward(&cri.params, features, &b.proprio);
        w.critic.set_action(&b.actions);
        let net = CriticStep {
            params: &mut cri.params,
            grad: &mut cri.grad,
            opt: &mut cri.opt,
            target,
        };
        let (squares, _) = regress_critic(
            k,
            net,
            &adam,
            tau,
            &mut w.critic,
            &mut w.heads,
            &mut w.d_input,
            (features, &b.proprio),
            &w.y,
            Some(&mut w.d_features),
        );
        w.encoder
            .backward(&enc.params, &b.frames, &w.d_features, &mut enc.grad);
        enc.step(k, &adam);
        self.step += 1;
        Ok(Losses {
            step: self.step,
            critic: squares / (ENSEMBLE * n) as f32,
            value: value_loss,
            actor: actor_loss,
            mean_v: v_sum * inv_n,
        })
    }

    /// The networks, the optimiser moments (`<net>_opt.adam.<name>`, [m; v]) and the
    /// target (`target.`), by name: the checkpoint's tensors.
    pub(super) fn tensors(&self) -> Vec<NamedTensor> {
        let mut out = Vec::new();
        let nets = [&self.encoder, &self.critic, &self.value, &self.actor];
        for ((opt, tensors), net) in NETS.iter().zip(nets) {
            checkpoint::push_net(&mut out, opt, &tensors(), &net.params, &net.opt);
        }
        checkpoint::push_target(&mut out, &self.target);
        out
    }

    /// Puts back what [`Learner::tensors`] took, `step` updates in.
    pub(super) fn restore(&mut self, get: &Lookup, step: u64) -> Result<()> {
        for ((opt, tensors), net) in NETS.iter().zip(self.nets_mut()) {
            checkpoint::restore_net(get, opt, &tensors(), &mut net.params, &mut net.opt)?;
            net.opt.t = step;
        }
        checkpoint::restore_target(get, &mut self.target)?;
        self.step = step;
        Ok(())
    }
}
