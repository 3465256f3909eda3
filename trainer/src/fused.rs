//! Fused CPU ops for candle's graph in the pre-training: LayerNorm and its activation
//! forward and backward on the engine's kernels (composed from tensor ops it is a dozen
//! allocations and broadcast reductions, and most of the backward time), the dense layer,
//! and the Polyak blend of the target critics in place.

use candle_core::{CpuStorage, CustomOp3, InplaceOp2, Layout, Result, Shape, Tensor, bail};

pub use crate::engine::Activation;
use crate::engine::kernels::{self, Mat, NormCache, gemm};
use crate::isa::Kernels;
use crate::storage::{f32_values, f32_values_mut};

/// Rows of width `n` of `x`, and how many rows share one set of gains (the gains are
/// either one vector [n] or one per leading index, [G, 1, n] for x [G, R, n]).
fn geometry(x: &[f32], g: &[f32], n: usize) -> Result<(usize, usize)> {
    if n == 0 || !x.len().is_multiple_of(n) || !g.len().is_multiple_of(n) {
        bail!(
            "layer norm: {} values and {} gains for rows of {n}",
            x.len(),
            g.len()
        );
    }
    let rows = x.len() / n;
    let groups = g.len() / n;
    if !rows.is_multiple_of(groups) {
        bail!("layer norm: {rows} rows cannot be split into {groups} groups");
    }
    Ok((rows, rows / groups))
}

/// Runs `f(group, rows of that group)` for each group of `rows_per_group` rows of width
/// `n` in `out`, on all cores when there are several groups (the ensemble's heads).
fn per_group(
    out: &mut [f32],
    rows_per_group: usize,
    n: usize,
    f: impl Fn(usize, &mut [f32]) + Sync,
) {
    use rayon::prelude::*;
    let chunk = rows_per_group * n;
    if out.len() > chunk {
        out.par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(g, c)| f(g, c));
    } else {
        f(0, out);
    }
}

/// y = act((x - mean) / sqrt(var + eps) * gain + bias) over the last axis.
struct LayerNormOp(Activation);

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "fused-layer-norm-activation"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_values(s1, l1, "layer norm: x")?;
        let g = f32_values(s2, l2, "layer norm: gain")?;
        let b = f32_values(s3, l3, "layer norm: bias")?;
        let n = *l1.dims().last().unwrap_or(&0);
        let (_, rows_per_group) = geometry(x, g, n)?;
        let (k, act) = (Kernels::chosen(), self.0);
        let mut y = vec![0.0f32; x.len()];
        per_group(&mut y, rows_per_group, n, |group, out| {
            let rows = out.len() / n;
            let xs = &x[group * rows * n..(group + 1) * rows * n];
            let (gains, biases) = (
                &g[group * n..(group + 1) * n],
                &b[group * n..(group + 1) * n],
            );
            let (mut xhat, mut inv) = (vec![0.0f32; xs.len()], vec![0.0f32; rows]);
            let cache = NormCache {
                xhat: &mut xhat,
                inv: &mut inv,
            };
            kernels::norm_forward(k, xs, gains, biases, act, cache, out, n);
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gain: &Tensor,
        bias: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(
            gain,
            &Tensor::cat(&[&bias.flatten_all()?, &dy.flatten_all()?], 0)?,
            &LayerNormGrad(self.0),
        )?;
        let (nx, ng) = (x.elem_count(), gain.elem_count());
        let dx = packed.narrow(0, 0, nx)?.reshape(x.shape())?;
        let dg = packed.narrow(0, nx, ng)?.reshape(gain.shape())?;
        let db = packed.narrow(0, nx + ng, ng)?.reshape(gain.shape())?;
        Ok((Some(dx), Some(dg), Some(db)))
    }
}

/// Gradients of the layer norm and its activation, packed as [dx, dgain, dbias]
/// (flattened); its third input is [bias, dy] (flattened).
struct LayerNormGrad(Activation);

impl CustomOp3 for LayerNormGrad {
    fn name(&self) -> &'static str {
        "fused-layer-norm-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_values(s1, l1, "layer norm: x")?;
        let g = f32_values(s2, l2, "layer norm: gain")?;
        let (b, dy) = f32_values(s3, l3, "layer norm: bias and gradient")?.split_at(g.len());
        let n = *l1.dims().last().unwrap_or(&0);
        let (_, rows_per_group) = geometry(x, g, n)?;
        let (k, act) = (Kernels::chosen(), self.0);
        // [dx, dgain, dbias], each split by group so that groups run in parallel.
        use rayon::prelude::*;
        let mut out = vec![0.0f32; x.len() + 2 * g.len()];
        let (dx_all, rest) = out.split_at_mut(x.len());
        let (dg_all, db_all) = rest.split_at_mut(g.len());
        // The forward pass again, for what its backward needs (candle keeps only y).
        let work = |group: usize, dx: &mut [f32], dgk: &mut [f32], dbk: &mut [f32]| {
            let span = group * rows_per_group * n..(group + 1) * rows_per_group * n;
            let (xs, dys) = (&x[span.clone()], &dy[span]);
            let (gains, biases) = (
                &g[group * n..(group + 1) * n],
                &b[group * n..(group + 1) * n],
            );
            let (mut xhat, mut inv) = (vec![0.0f32; xs.len()], vec![0.0f32; rows_per_group]);
            let mut y = vec![0.0f32; xs.len()];
            let cache = NormCache {
                xhat: &mut xhat,
                inv: &mut inv,
            };
            kernels::norm_forward(k, xs, gains, biases, act, cache, &mut y, n);
            kernels::norm_backward(k, dys, n, &y, n, &xhat, &inv, gains, act, dx, dgk, dbk);
        };
        if g.len() > n {
            dx_all
                .par_chunks_mut(rows_per_group * n)
                .zip(dg_all.par_chunks_mut(n))
                .zip(db_all.par_chunks_mut(n))
                .enumerate()
                .for_each(|(group, ((dx, dg), db))| work(group, dx, dg, db));
        } else {
            work(0, dx_all, dg_all, db_all);
        }
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

/// Layer normalisation over the last axis followed by `act`: one fused op on the CPU,
/// composed elsewhere.
pub fn layer_norm_act(x: &Tensor, gain: &Tensor, bias: &Tensor, act: Activation) -> Result<Tensor> {
    if x.device().is_cpu() {
        x.contiguous()?
            .apply_op3(&gain.contiguous()?, &bias.contiguous()?, LayerNormOp(act))
    } else {
        crate::nets::Ops::Composed.norm_act(x, gain, bias, act)
    }
}

/// y = x @ w + b, for x [B, in] with w [in, out] and b [out], or per ensemble head for
/// x [E, B, in] with w [E, in, out] and b [E, 1, out].
struct DenseOp;

fn dense_dims(lx: &Layout, lw: &Layout) -> Result<(usize, usize, usize, usize)> {
    match (lx.dims(), lw.dims()) {
        ([b, i], [i2, o]) if i == i2 => Ok((1, *b, *i, *o)),
        ([e, b, i], [e2, i2, o]) if e == e2 && i == i2 => Ok((*e, *b, *i, *o)),
        (x, w) => bail!("dense: input {x:?} does not match weights {w:?}"),
    }
}

impl CustomOp3 for DenseOp {
    fn name(&self) -> &'static str {
        "fused-dense"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_values(s1, l1, "dense: input")?;
        let w = f32_values(s2, l2, "dense: weights")?;
        let b = f32_values(s3, l3, "dense: bias")?;
        let (heads, rows, inputs, outputs) = dense_dims(l1, l2)?;
        if b.len() != heads * outputs {
            bail!("dense: {} biases for {heads} x {outputs} outputs", b.len());
        }
        let mut y = vec![0.0f32; heads * rows * outputs];
        let work = |e: usize, ye: &mut [f32]| {
            let xe = Mat::new(&x[e * rows * inputs..(e + 1) * rows * inputs], rows, inputs);
            let we = &w[e * inputs * outputs..(e + 1) * inputs * outputs];
            kernels::dense(xe, we, &b[e * outputs..(e + 1) * outputs], ye, outputs);
        };
        if heads > 1 {
            use rayon::prelude::*;
            y.par_chunks_mut(rows * outputs)
                .enumerate()
                .for_each(|(e, c)| work(e, c));
        } else {
            work(0, &mut y);
        }
        let shape = if heads == 1 && l1.dims().len() == 2 {
            Shape::from((rows, outputs))
        } else {
            Shape::from((heads, rows, outputs))
        };
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(w, &dy.contiguous()?, &DenseGrad)?;
        let (nx, nw) = (x.elem_count(), w.elem_count());
        let dx = packed.narrow(0, 0, nx)?.reshape(x.shape())?;
        let dw = packed.narrow(0, nx, nw)?.reshape(w.shape())?;
        let db = packed
            .narrow(0, nx + nw, b.elem_count())?
            .reshape(b.shape())?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// Gradients of the dense layer, packed as [dx, dw, db] (flattened), head by head on all
/// cores.
struct DenseGrad;

impl CustomOp3 for DenseGrad {
    fn name(&self) -> &'static str {
        "fused-dense-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        use rayon::prelude::*;
        let x = f32_values(s1, l1, "dense: input")?;
        let w = f32_values(s2, l2, "dense: weights")?;
        let dy = f32_values(s3, l3, "dense: gradient")?;
        let (heads, rows, inputs, outputs) = dense_dims(l1, l2)?;
        let (sx, sw) = (rows * inputs, inputs * outputs);
        // [dx, dw, db], each split by head so that heads run in parallel.
        let mut out = vec![0.0f32; heads * (sx + sw + outputs)];
        let (dx_all, rest) = out.split_at_mut(heads * sx);
        let (dw_all, db_all) = rest.split_at_mut(heads * sw);
        let k = Kernels::chosen();
        let work = |e: usize, dx: &mut [f32], dw: &mut [f32], db: &mut [f32]| {
            let xe = Mat::new(&x[e * sx..(e + 1) * sx], rows, inputs);
            let we = Mat::new(&w[e * sw..(e + 1) * sw], inputs, outputs);
            let dye = &dy[e * rows * outputs..(e + 1) * rows * outputs];
            // dx = dy w^T; dw = x^T dy and db the column sums of dy.
            gemm(dx, inputs, false, Mat::new(dye, rows, outputs), we.t());
            kernels::dense_weight_grad(k, xe, dye, dw, db);
        };
        if heads > 1 {
            dx_all
                .par_chunks_mut(sx)
                .zip(dw_all.par_chunks_mut(sw))
                .zip(db_all.par_chunks_mut(outputs))
                .enumerate()
                .for_each(|(e, ((dx, dw), db))| work(e, dx, dw, db));
        } else {
            work(0, dx_all, dw_all, db_all);
        }
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

/// x @ w + b as one op (one node in the graph instead of a matmul and a broadcast add).
pub fn dense(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() {
        x.contiguous()?
            .apply_op3(&w.contiguous()?, &b.contiguous()?, DenseOp)
    } else {
        crate::nets::Ops::Composed.dense(x, w, b)
    }
}

/// target <- tau * source + (1 - tau) * target, in place.
struct Polyak {
    tau: f32,
}

impl InplaceOp2 for Polyak {
    fn name(&self) -> &'static str {
        "polyak"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let src = f32_values(s2, l2, "polyak: source")?;
        let dst = f32_values_mut(s1, l1, "polyak: target")?;
        for (t, s) in dst.iter_mut().zip(src) {
            *t += self.tau * (s - *t);
        }
        Ok(())
    }
}

/// Blends `source` into `target` by `tau`.
pub fn polyak(target: &Tensor, source: &Tensor, tau: f64) -> Result<()> {
    if target.device().is_cpu() {
        target.inplace_op2(source, &Polyak { tau: tau as f32 })
    } else {
        bail!("polyak: only the CPU has an in-place blend")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn close(a: &Tensor, b: &Tensor, tol: f32) {
        let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
        let d = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(d <= tol, "max diff {d}");
    }

    fn random_var(mean: f32, std: f32, shape: &[usize]) -> Var {
        Var::from_tensor(&Tensor::randn(mean, std, shape, &Device::Cpu).unwrap()).unwrap()
    }

    /// Both outputs agree, and so do their gradients with respect to `vars` under the same
    /// random weighting of the outputs.
    fn same_values_and_gradients(a: Tensor, b: Tensor, vars: &[&Var], tol: f32) {
        close(&a, &b, tol);
        let r = Tensor::randn(0f32, 1.0, a.shape(), &Device::Cpu).unwrap();
        let ga = (a * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (b * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for v in vars {
            close(
                ga.get(v.as_tensor()).unwrap(),
                gb.get(v.as_tensor()).unwrap(),
                tol * 10.0,
            );
        }
    }

    /// The fused op and the composed ops agree, forward and backward, for both gain layouts.
    #[test]
    fn fused_layer_norm_matches_the_composed_one() {
        for (xs, gs) in [(vec![6, 5], vec![5]), (vec![3, 4, 7], vec![3, 1, 7])] {
            let x = random_var(0.5, 2.0, &xs);
            let g = random_var(1.0, 0.3, &gs);
            let b = random_var(0.0, 0.3, &gs);
            for act in [Activation::Relu, Activation::Tanh] {
                let fused =
                    layer_norm_act(x.as_tensor(), g.as_tensor(), b.as_tensor(), act).unwrap();
                let composed =
                    crate::nets::layer_norm_composed(x.as_tensor(), g.as_tensor(), b.as_tensor())
                        .unwrap();
                let composed = match act {
                    Activation::Relu => composed.relu().unwrap(),
                    Activation::Tanh => composed.tanh().unwrap(),
                };
                same_values_and_gradients(fused, composed, &[&x, &g, &b], 1e-5);
            }
        }
    }

    /// The fused dense layer against matmul + broadcast add, both shapes, with gradients.
    #[test]
    fn fused_dense_matches_matmul_and_add() {
        for (xs, ws, bs) in [
            (vec![5, 7], vec![7, 3], vec![3]),
            (vec![4, 5, 7], vec![4, 7, 3], vec![4, 1, 3]),
        ] {
            let (x, w, b) = (
                random_var(0.0, 1.0, &xs),
                random_var(0.0, 1.0, &ws),
                random_var(0.0, 1.0, &bs),
            );
            let fused = dense(x.as_tensor(), w.as_tensor(), b.as_tensor()).unwrap();
            let plain = x
                .as_tensor()
                .matmul(w.as_tensor())
                .unwrap()
                .broadcast_add(b.as_tensor())
                .unwrap();
            same_values_and_gradients(fused, plain, &[&x, &w, &b], 1e-5);
        }
    }

    #[test]
    fn polyak_blends_in_place() {
        let dev = Device::Cpu;
        let t = Tensor::new(&[1.0f32, 2.0], &dev).unwrap();
        let s = Tensor::new(&[3.0f32, -2.0], &dev).unwrap();
        polyak(&t, &s, 0.25).unwrap();
        close(&t, &Tensor::new(&[1.5f32, 1.0], &dev).unwrap(), 1e-6);
    }
}
