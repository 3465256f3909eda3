//! The layers of the update as explicit forward and backward passes over caller-owned
//! buffers: no graph, no allocation, each product one call into the gemm crate.
// Unsafe: the gemm crate takes raw pointers and strides; `gemm` checks every reach first.
#![allow(unsafe_code)]

use fastrlap_onnx::nets::LN_EPSILON;

// The element-wise kernels are compiled for each instruction set of `crate::isa`, and the
// caller's `Kernels` says which copy runs.
use crate::isa::{Kernels, dispatched};

/// A matrix operand: `rows x cols` values of `data`, element (i, j) at `i * rs + j * cs`.
#[derive(Debug, Clone, Copy)]
pub struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> Mat<'a> {
    /// `rows x cols`, row-major.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Mat<'a> {
        Mat::with_strides(data, rows, cols, cols, 1)
    }

    /// `rows x cols` with element (i, j) at `i * rs + j * cs`.
    pub fn with_strides(
        data: &'a [f32],
        rows: usize,
        cols: usize,
        rs: usize,
        cs: usize,
    ) -> Mat<'a> {
        Mat {
            data,
            rows,
            cols,
            rs,
            cs,
        }
    }

    /// The transpose, without copying.
    pub fn t(self) -> Mat<'a> {
        Mat {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }

    /// One past the largest index the matrix reaches.
    fn reach(&self) -> usize {
        if self.rows == 0 || self.cols == 0 {
            0
        } else {
            (self.rows - 1) * self.rs + (self.cols - 1) * self.cs + 1
        }
    }
}

/// `dst = a b` (or `dst += a b` with `accumulate`), `dst` row-major with row stride `dst_rs`.
pub fn gemm(dst: &mut [f32], dst_rs: usize, accumulate: bool, a: Mat, b: Mat) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(b.rows, k, "gemm: {m} x {k} times {} x {n}", b.rows);
    assert!(
        a.data.len() >= a.reach() && b.data.len() >= b.reach(),
        "gemm: an operand is shorter than its shape and strides"
    );
    assert!(
        m == 0 || n == 0 || dst.len() >= (m - 1) * dst_rs + n,
        "gemm: {} values for a {m} x {n} product with row stride {dst_rs}",
        dst.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the checks above: every element either operand's strides reach lies inside
    // its slice, and the product's rows lie inside `dst`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `out = x w + b` for `w` [in, out] row-major; `out` has row stride `out_rs`.
pub fn dense(x: Mat, w: &[f32], b: &[f32], out: &mut [f32], out_rs: usize) {
    let n = b.len();
    for r in 0..x.rows {
        out[r * out_rs..r * out_rs + n].copy_from_slice(b);
    }
    gemm(out, out_rs, true, x, Mat::new(w, x.cols, n));
}

/// Gradients of `x w + b` from `dz` [rows, out]: `dw = x^T dz` and `db` = column sums.
pub fn dense_weight_grad(k: Kernels, x: Mat, dz: &[f32], dw: &mut [f32], db: &mut [f32]) {
    let n = db.len();
    gemm(dw, n, false, x.t(), Mat::new(dz, x.rows, n));
    column_sums(k, dz, n, db);
}

dispatched! {
    /// `sums[j] = sum over rows of m[r, j]` for `m` row-major with `sums.len()` columns.
    pub fn column_sums(m: &[f32], cols: usize, sums: &mut [f32]) {
        sums.fill(0.0);
        for row in m.chunks_exact(cols) {
            for (s, v) in sums.iter_mut().zip(row) {
                *s += v;
            }
        }
    }
}

dispatched! {
    /// `acc += x`, element-wise.
    pub fn add(acc: &mut [f32], x: &[f32]) {
        for (a, x) in acc.iter_mut().zip(x) {
            *a += x;
        }
    }
}

dispatched! {
    /// `out[r, :] = d[r] * w` (the gradient through a layer with one output).
    pub fn outer(out: &mut [f32], d: &[f32], w: &[f32]) {
        for (row, d) in out.chunks_exact_mut(w.len()).zip(d) {
            for (o, w) in row.iter_mut().zip(w) {
                *o = d * w;
            }
        }
    }
}

/// What follows a layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Relu,
    Tanh,
}

dispatched! {
    /// ReLU in place.
    pub fn relu(x: &mut [f32]) {
        for v in x {
            *v = v.max(0.0);
        }
    }
}

dispatched! {
    /// `d *= relu'(y)` for `y` a ReLU's output (a select, not a branch, so that it
    /// vectorises).
    pub fn relu_backward(d: &mut [f32], y: &[f32]) {
        for (d, y) in d.iter_mut().zip(y) {
            *d = if *y > 0.0 { *d } else { 0.0 };
        }
    }
}

/// Sum of `a[i] * b[i]` in sixteen lanes, so that the compiler vectorises it.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..16 {
            lanes[k] += x[k] * y[k];
        }
    }
    let mut total: f32 = lanes.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        total += x * y;
    }
    total
}

/// Sum of `a[i]` in sixteen lanes.
#[inline(always)]
fn sum(a: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 16];
    let chunks = a.chunks_exact(16);
    let rest = chunks.remainder();
    for x in chunks {
        for k in 0..16 {
            lanes[k] += x[k];
        }
    }
    lanes.iter().sum::<f32>() + rest.iter().sum::<f32>()
}

/// What a layer norm keeps for its backward pass: the normalised rows and 1/std per row.
pub struct NormCache<'a> {
    pub xhat: &'a mut [f32],
    pub inv: &'a mut [f32],
}

dispatched! {
    /// `y = act((z - mean) / std * gain + bias)` over rows of `gain.len()`; `y` has row stride
    /// `y_rs` (a column block of a concatenation).
    pub fn norm_forward(
        z: &[f32],
        gain: &[f32],
        bias: &[f32],
        act: Activation,
        cache: NormCache,
        y: &mut [f32],
        y_rs: usize,
    ) {
        match act {
            Activation::Relu => norm_forward_with(z, gain, bias, cache, y, y_rs, |v| v.max(0.0)),
            Activation::Tanh => norm_forward_with(z, gain, bias, cache, y, y_rs, f32::tanh),
        }
    }
}

#[inline(always)]
fn norm_forward_with(
    z: &[f32],
    gain: &[f32],
    bias: &[f32],
    cache: NormCache,
    y: &mut [f32],
    y_rs: usize,
    act: impl Fn(f32) -> f32,
) {
    let n = gain.len();
    let rows = z.chunks_exact(n).zip(cache.xhat.chunks_exact_mut(n));
    for (r, ((row, xhat), inv_out)) in rows.zip(cache.inv.iter_mut()).enumerate() {
        let mean = sum(row) / n as f32;
        for (x, v) in xhat.iter_mut().zip(row) {
            *x = v - mean;
        }
        let var = dot(xhat, xhat) / n as f32;
        let inv = 1.0 / (var + LN_EPSILON).sqrt();
        *inv_out = inv;
        let yr = &mut y[r * y_rs..r * y_rs + n];
        for (((x, out), g), b) in xhat.iter_mut().zip(yr).zip(gain).zip(bias) {
            *x *= inv;
            *out = act(*x * g + b);
        }
    }
}

dispatched! {
    /// The layer norm's backward pass: from `dy` (at the activation's output, row stride
    /// `dy_rs`) and the forward's `y` (row stride `y_rs`) to `dz`, `dgain` and `dbias`.
    #[allow(clippy::too_many_arguments)]
    pub fn norm_backward(
        dy: &[f32],
        dy_rs: usize,
        y: &[f32],
        y_rs: usize,
        xhat: &[f32],
        inv: &[f32],
        gain: &[f32],
        act: Activation,
        dz: &mut [f32],
        dgain: &mut [f32],
        dbias: &mut [f32],
    ) {
        let n = gain.len();
        dgain.fill(0.0);
        dbias.fill(0.0);
        let rows = dz.chunks_exact_mut(n).zip(xhat.chunks_exact(n));
        for (r, ((dzr, xr), inv)) in rows.zip(inv).enumerate() {
            let dyr = &dy[r * dy_rs..r * dy_rs + n];
            let yr = &y[r * y_rs..r * y_rs + n];
            // dzr holds d xhat until the last pass.
            let terms = dzr.iter_mut().zip(dyr).zip(yr).zip(xr);
            for ((((dx, dy), y), x), (g, (dg, db))) in
                terms.zip(gain.iter().zip(dgain.iter_mut().zip(dbias.iter_mut())))
            {
                let slope = match act {
                    Activation::Relu => {
                        if *y > 0.0 {
                            1.0
                        } else {
                            0.0
                        }
                    }
                    Activation::Tanh => 1.0 - y * y,
                };
                let d = dy * slope;
                *dg += d * x;
                *db += d;
                *dx = d * g;
            }
            let m1 = sum(dzr) / n as f32;
            let m2 = dot(dzr, xr) / n as f32;
            for (d, x) in dzr.iter_mut().zip(xr) {
                *d = inv * (*d - m1 - x * m2);
            }
        }
    }
}

/// GFLOP/s of `m x k` by `k x n` products as [`gemm`] runs them, one on each thread of the
/// current pool at once, for about `seconds`.
pub fn gemm_rate(m: usize, k: usize, n: usize, seconds: f64) -> f64 {
    let start = std::time::Instant::now();
    let products: usize = rayon::broadcast(|_| {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut c = vec![0.0f32; m * n];
        let mut done = 0;
        while start.elapsed().as_secs_f64() < seconds {
            gemm(&mut c, n, done > 0, Mat::new(&a, m, k), Mat::new(&b, k, n));
            done += 1;
        }
        std::hint::black_box(&c);
        done
    })
    .iter()
    .sum();
    2.0 * (m * k * n) as f64 * products as f64 / start.elapsed().as_secs_f64() / 1e9
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The transposed and strided views multiply as the plain loops do.
    #[test]
    fn gemm_views_match_the_loops() {
        let (m, k, n) = (3, 4, 5);
        let a: Vec<f32> = (0..m * k).map(|i| i as f32 * 0.5 - 2.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32).sin()).collect();
        let mut c = vec![1.0f32; m * n];
        gemm(&mut c, n, true, Mat::new(&a, m, k), Mat::new(&b, k, n));
        // a^T stored as [k, m]: the same product through a transposed view.
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        let mut c2 = vec![0.0f32; m * (n + 2)];
        gemm(
            &mut c2,
            n + 2,
            false,
            Mat::new(&at, k, m).t(),
            Mat::new(&b, k, n),
        );
        for i in 0..m {
            for j in 0..n {
                let want: f32 = (0..k).map(|l| a[i * k + l] * b[l * n + j]).sum();
                assert!((c[i * n + j] - 1.0 - want).abs() < 1e-5);
                assert!((c2[i * (n + 2) + j] - want).abs() < 1e-5);
            }
        }
    }

    #[test]
    #[should_panic(expected = "shorter than its shape")]
    fn gemm_refuses_an_operand_too_short() {
        let mut c = vec![0.0f32; 4];
        gemm(
            &mut c,
            2,
            false,
            Mat::new(&[1.0; 3], 2, 2),
            Mat::new(&[1.0; 4], 2, 2),
        );
    }
}
