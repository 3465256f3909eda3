//! How far two correct float32 computations of the same network may be apart, whatever the
//! CPU: the bound every parity check of the project holds its comparisons to.
//!
//! A sum of n float32 terms, in any order, is within n U times the sum of the terms'
//! magnitudes of the exact sum (Higham, Accuracy and Stability of Numerical Algorithms,
//! 2nd ed., eq. 3.5), and a value that went through several sums carries the lengths of
//! them all. Only such a bound holds for every order, and the orders differ: ONNX Runtime's
//! kernels and the gemm crate pick theirs by CPU (vector width, blocks sized to the caches),
//! and each reference sums in an order of its own.

use crate::nets::{CONV_FILTERS, CONV_LAYERS, ENCODER_CHANNELS, FEATURES, HIDDEN, PROJECTION};

/// float32's unit roundoff: one rounding moves a value by at most this fraction of it.
pub const U: f64 = f32::EPSILON as f64 / 2.0;

/// The sums behind a feature of the encoder: a 3x3 window over every input channel in the
/// first layer, over every filter in the others.
pub const ENCODER_SUMS: usize = ENCODER_CHANNELS * 9 + (CONV_LAYERS - 1) * CONV_FILTERS * 9;

/// The sums behind an output of the actor: the features' projection and its norm (mean and
/// variance), the first hidden layer (both projections in), the second, the head.
pub const ACTOR_SUMS: usize = FEATURES + 2 * PROJECTION + 2 * PROJECTION + HIDDEN + HIDDEN;

/// `|a - b| <= atol + rtol |b|` for each element.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bound {
    pub atol: f64,
    pub rtol: f64,
}

impl Bound {
    /// For values that went through sums of `sums` terms in all, whose terms are at most
    /// `scale` in size: atol covers the terms (where they cancel, the value is small and
    /// its error is not), rtol the value itself.
    pub fn after_sums(sums: usize, scale: f64) -> Bound {
        let n = sums as f64 * U;
        Bound {
            atol: n * scale,
            rtol: n,
        }
    }

    /// [`Bound::after_sums`] with the largest of `want` standing for the terms' size: a
    /// network's largest output is a sum whose terms mostly agree in sign, and the margin
    /// between the bound's n and the sqrt(n) that roundings add up to in practice covers
    /// terms larger than that.
    pub fn for_outputs(sums: usize, want: &[f32]) -> Bound {
        let scale = want.iter().fold(0.0f64, |m, v| m.max(f64::from(v.abs())));
        Bound::after_sums(sums, scale)
    }

    pub fn allowed(&self, want: f32) -> f64 {
        self.atol + self.rtol * f64::from(want.abs())
    }

    /// Every element of `ours` within the bound of `want`'s: see [`within`].
    pub fn check(&self, ours: &[f32], want: &[f32]) -> Result<f64, String> {
        within(ours, want, |i| self.allowed(want[i]))
    }
}

/// Every element `i` of `ours` within `allowed(i)` of `want`'s: the largest fraction of its
/// bound an element used, or the first element beyond it (a NaN is beyond any bound).
pub fn within(ours: &[f32], want: &[f32], allowed: impl Fn(usize) -> f64) -> Result<f64, String> {
    if ours.len() != want.len() {
        return Err(format!("{} values against {}", ours.len(), want.len()));
    }
    let mut used = 0.0f64;
    for (i, (a, b)) in ours.iter().zip(want).enumerate() {
        let diff = (f64::from(*a) - f64::from(*b)).abs();
        let allowed = allowed(i);
        let within = diff <= allowed;
        if !within {
            return Err(format!(
                "[{i}]: {a:e} against {b:e}, {diff:e} apart, beyond the bound {allowed:e}"
            ));
        }
        if allowed > 0.0 {
            used = used.max(diff / allowed);
        }
    }
    Ok(used)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bound_takes_the_roundings_and_refuses_more() {
        let want = [1.0f32, -2.0, 0.0];
        let b = Bound::for_outputs(100, &want);
        // 100 U of the largest (2) beside 100 U of the value itself.
        assert!((b.atol - 200.0 * U).abs() < 1e-20 && (b.rtol - 100.0 * U).abs() < 1e-20);
        let near = [1.0 + 1e-6, -2.0 - 1e-6, 1e-6];
        assert!(b.check(&near, &want).unwrap() < 1.0);
        assert!(b.check(&[1.0, 2.0, 0.0], &want).is_err());
        assert!(b.check(&[f32::NAN, -2.0, 0.0], &want).is_err());
        assert!(b.check(&[1.0], &want).is_err());
    }
}
