//! The shifted-tanh policy of one action coordinate, forward and backward, and the
//! regression target: plain functions of floats, so that each can be checked by hand. The
//! squash itself is the controller's (`fastrlap_practice::control`), so that the trainer
//! learns the policy the car runs.

use fastrlap_onnx::nets::{LOG_STD_MAX, LOG_STD_MIN};
use fastrlap_practice::control::{shifted_tanh, shifted_tanh_log_det};

/// log N(eps; 0, 1) of one coordinate, minus the log-std (the density of x = mean + std eps).
fn gaussian(eps: f32, log_std: f32) -> f32 {
    (eps * eps * -0.5 - log_std) - 0.5 * (2.0 * std::f32::consts::PI).ln()
}

/// The log-std the network's raw output stands for.
pub fn clamp_log_std(raw: f32) -> f32 {
    raw.clamp(LOG_STD_MIN, LOG_STD_MAX)
}

/// How much of a gradient passes `x.clamp(lo, hi)`: all inside, none outside, half on the
/// bound itself (where max and min tie).
fn clamp_pass(x: f32, lo: f32, hi: f32) -> f32 {
    if x > lo && x < hi {
        1.0
    } else if x == lo || x == hi {
        0.5
    } else {
        0.0
    }
}

/// One coordinate of a sample: y = clip(prev + d tanh((x - prev)/d), -1, 1) with
/// x = mean + exp(log_std) eps; and its term of log pi(y), the squashing's log-det included.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Squashed {
    pub action: f32,
    pub log_prob: f32,
}

pub fn squash(mean: f32, log_std: f32, prev: f32, eps: f32, d: f32) -> Squashed {
    let x = mean + log_std.exp() * eps;
    Squashed {
        action: shifted_tanh(x, prev, d),
        log_prob: gaussian(eps, log_std) - shifted_tanh_log_det(x, prev, d),
    }
}

/// The gradients at the network's outputs (mean, raw log-std) of a loss whose gradients
/// at the sampled action and at its log-probability are `d_action` and `d_log_prob`.
pub fn squash_backward(
    mean: f32,
    raw_log_std: f32,
    prev: f32,
    eps: f32,
    d: f32,
    d_action: f32,
    d_log_prob: f32,
) -> (f32, f32) {
    let log_std = clamp_log_std(raw_log_std);
    let std = log_std.exp();
    let u = (mean + std * eps - prev) / d;
    let t = u.tanh();
    let through_clip = clamp_pass(prev + t * d, -1.0, 1.0);
    // d log pi / du = -d log(1 - tanh^2) / du = 2 tanh(u).
    let du = d_action * through_clip * d * (1.0 - t * t) + d_log_prob * 2.0 * t;
    let d_mean = du / d;
    let d_log_std = d_mean * std * eps - d_log_prob;
    (d_mean, d_log_std * clamp_log_std_pass(raw_log_std))
}

/// -log N(x; mean, exp(log_std)) without its constant, and its gradients at the mean and
/// the log-std.
pub fn gaussian_nll(x: f32, mean: f32, log_std: f32) -> (f32, f32, f32) {
    let z = (x - mean) * (-log_std).exp();
    (0.5 * z * z + log_std, -z * (-log_std).exp(), 1.0 - z * z)
}

/// How much of a gradient at the clamped log-std reaches the network's raw output.
pub fn clamp_log_std_pass(raw: f32) -> f32 {
    clamp_pass(raw, LOG_STD_MIN, LOG_STD_MAX)
}

/// r + gamma * mask * min(q_i, q_j): the regression target, without an entropy bonus.
pub fn bootstrap(reward: f32, mask: f32, q_i: f32, q_j: f32, gamma: f32) -> f32 {
    reward + q_i.min(q_j) * mask * gamma
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The backward pass against central differences of the forward one.
    #[test]
    fn squash_backward_matches_numeric_derivatives() {
        let d = 0.2f32;
        for (mean, ls, prev, eps) in [
            (0.3f32, -1.0f32, 0.2f32, 0.5f32),
            (-0.1, -0.3, 0.1, -1.2),
            (0.8, -2.0, 0.7, 0.9),
        ] {
            let (ga, gl) = (0.7f32, -0.4f32);
            let loss = |m: f32, l: f32| {
                let s = squash(m, clamp_log_std(l), prev, eps, d);
                f64::from(ga * s.action + gl * s.log_prob)
            };
            let (dm, dl) = squash_backward(mean, ls, prev, eps, d, ga, gl);
            let h = 1e-3f32;
            let nm = (loss(mean + h, ls) - loss(mean - h, ls)) / (2.0 * f64::from(h));
            let nl = (loss(mean, ls + h) - loss(mean, ls - h)) / (2.0 * f64::from(h));
            assert!(
                (f64::from(dm) - nm).abs() < 2e-2 * nm.abs().max(1.0),
                "{dm} vs {nm}"
            );
            assert!(
                (f64::from(dl) - nl).abs() < 2e-2 * nl.abs().max(1.0),
                "{dl} vs {nl}"
            );
        }
    }

    #[test]
    fn gaussian_nll_gradients_match_numeric_derivatives() {
        for (x, mean, ls) in [
            (0.3f32, 0.1f32, -1.0f32),
            (-0.5, 0.2, 0.3),
            (0.0, 0.0, -2.0),
        ] {
            let (_, dm, dl) = gaussian_nll(x, mean, ls);
            let h = 1e-3f32;
            let f = |m: f32, l: f32| f64::from(gaussian_nll(x, m, l).0);
            let nm = (f(mean + h, ls) - f(mean - h, ls)) / (2.0 * f64::from(h));
            let nl = (f(mean, ls + h) - f(mean, ls - h)) / (2.0 * f64::from(h));
            assert!(
                (f64::from(dm) - nm).abs() < 1e-2 * nm.abs().max(1.0),
                "{dm} vs {nm}"
            );
            assert!(
                (f64::from(dl) - nl).abs() < 1e-2 * nl.abs().max(1.0),
                "{dl} vs {nl}"
            );
        }
    }

    #[test]
    fn a_clipped_log_std_passes_no_gradient() {
        let (_, dl) = squash_backward(0.0, 5.0, 0.0, 0.3, 0.2, 1.0, 1.0);
        assert_eq!(dl, 0.0);
    }
}
