//! Adam over flat buffers: the moments and the step in one pass over each parameter, with
//! the target's Polyak blend in the same pass where there is one.

use crate::isa::{Kernels, dispatched};

/// Adam's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam's constants for step `t` (from 1), the bias corrections folded in.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Rates {
    beta1: f32,
    beta2: f32,
    /// 1 - beta1 and 1 - beta2, from the f64 betas: in f32 arithmetic 1 - 0.999f32 is
    /// 0.000999987, which would shrink v by 1.3e-5 of itself and grow every step by half that.
    one_minus_beta1: f32,
    one_minus_beta2: f32,
    /// lr * sqrt(1 - beta2^t) / (1 - beta1^t)
    lr_t: f32,
    /// eps * sqrt(1 - beta2^t), so that the correction is exact.
    eps_t: f32,
}

impl Rates {
    pub(crate) fn new(c: &AdamConfig, t: u64) -> Rates {
        let t = t as i32;
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2 = (1.0 - c.beta2.powi(t)).sqrt();
        Rates {
            beta1: c.beta1 as f32,
            beta2: c.beta2 as f32,
            one_minus_beta1: (1.0 - c.beta1) as f32,
            one_minus_beta2: (1.0 - c.beta2) as f32,
            lr_t: (c.lr * bc2 / bc1) as f32,
            eps_t: (c.eps * bc2) as f32,
        }
    }

    /// The moments' update from a gradient.
    #[inline(always)]
    pub(crate) fn moments(&self, m: &mut f32, v: &mut f32, g: f32) {
        *m = self.beta1 * *m + self.one_minus_beta1 * g;
        *v = self.beta2 * *v + self.one_minus_beta2 * g * g;
    }

    /// The parameter's move from the updated moments.
    #[inline(always)]
    pub(crate) fn delta(&self, m: f32, v: f32) -> f32 {
        self.lr_t * m / (v.sqrt() + self.eps_t)
    }

    /// One step of `p` with gradient `g`, moments `m` and `v` in place.
    pub(crate) fn step(&self, k: Kernels, p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) {
        step(k, self, p, m, v, g);
    }

    /// [`Rates::step`], then `target <- target + tau (p - target)` in the same pass.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn step_and_blend(
        &self,
        k: Kernels,
        p: &mut [f32],
        m: &mut [f32],
        v: &mut [f32],
        g: &[f32],
        target: &mut [f32],
        tau: f32,
    ) {
        step_and_blend(k, self, p, m, v, g, target, tau);
    }
}

// Compiled for each instruction set of `crate::isa`; the caller's `Kernels` picks the copy.
dispatched! {
    fn step(r: &Rates, p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) {
        for (((p, m), v), g) in p.iter_mut().zip(m).zip(v).zip(g) {
            r.moments(m, v, *g);
            *p -= r.delta(*m, *v);
        }
    }
}

dispatched! {
    fn step_and_blend(
        r: &Rates,
        p: &mut [f32],
        m: &mut [f32],
        v: &mut [f32],
        g: &[f32],
        target: &mut [f32],
        tau: f32,
    ) {
        for ((((p, m), v), g), t) in p.iter_mut().zip(m).zip(v).zip(g).zip(target) {
            r.moments(m, v, *g);
            *p -= r.delta(*m, *v);
            *t += tau * (*p - *t);
        }
    }
}

/// Adam's moments for one flat buffer, and the steps taken.
#[derive(Debug, Clone)]
pub(crate) struct Moments {
    pub(crate) m: Vec<f32>,
    pub(crate) v: Vec<f32>,
    pub(crate) t: u64,
}

impl Moments {
    pub(crate) fn new(len: usize) -> Moments {
        Moments {
            m: vec![0.0; len],
            v: vec![0.0; len],
            t: 0,
        }
    }

    /// The constants of the next step (and counts it).
    pub(crate) fn next(&mut self, config: &AdamConfig) -> Rates {
        self.t += 1;
        Rates::new(config, self.t)
    }
}
