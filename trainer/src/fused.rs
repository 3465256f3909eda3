//! Fused CPU kernels for the hot spots of an update: LayerNorm forward and backward in one
//! pass each (composed from tensor ops it is a dozen allocations and broadcast reductions,
//! and most of the backward time), and the Polyak blend of the target critics in place.

use candle_core::{CpuStorage, CustomOp3, InplaceOp2, Layout, Result, Shape, Tensor, bail};

use fastrlap_onnx::nets::LN_EPSILON;

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => bail!("fused op: {what} must be contiguous f32"),
    }
}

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

/// Sum in eight lanes, so that the compiler vectorises it.
fn sum(values: impl ExactSizeIterator<Item = f32>) -> f32 {
    let mut lanes = [0.0f32; 8];
    for (i, v) in values.enumerate() {
        lanes[i % 8] += v;
    }
    lanes.iter().sum()
}

fn row_stats(row: &[f32]) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = sum(row.iter().copied()) / n;
    let var = sum(row.iter().map(|v| (v - mean) * (v - mean))) / n;
    (mean, 1.0 / (var + LN_EPSILON).sqrt())
}

/// y = (x - mean) / sqrt(var + eps) * gain + bias over the last axis.
struct LayerNormOp;

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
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
        let x = contiguous(s1, l1, "x")?;
        let g = contiguous(s2, l2, "gain")?;
        let b = contiguous(s3, l3, "bias")?;
        let n = *l1.dims().last().unwrap_or(&0);
        let (rows, per_group) = geometry(x, g, n)?;
        let mut y = Vec::with_capacity(x.len());
        for r in 0..rows {
            let row = &x[r * n..(r + 1) * n];
            let (mean, inv) = row_stats(row);
            let k = (r / per_group) * n;
            let (gr, br) = (&g[k..k + n], &b[k..k + n]);
            y.extend(
                row.iter()
                    .zip(gr)
                    .zip(br)
                    .map(|((v, gv), bv)| (v - mean) * inv * gv + bv),
            );
        }
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gain: &Tensor,
        _bias: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(gain, &dy.contiguous()?, &LayerNormGrad)?;
        let (nx, ng) = (x.elem_count(), gain.elem_count());
        let dx = packed.narrow(0, 0, nx)?.reshape(x.shape())?;
        let dg = packed.narrow(0, nx, ng)?.reshape(gain.shape())?;
        let db = packed.narrow(0, nx + ng, ng)?.reshape(gain.shape())?;
        Ok((Some(dx), Some(dg), Some(db)))
    }
}

/// Gradients of the layer norm, packed as [dx, dgain, dbias] (flattened).
struct LayerNormGrad;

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
        let x = contiguous(s1, l1, "x")?;
        let g = contiguous(s2, l2, "gain")?;
        let dy = contiguous(s3, l3, "gradient")?;
        let n = *l1.dims().last().unwrap_or(&0);
        let (rows, per_group) = geometry(x, g, n)?;
        let mut out = Vec::with_capacity(x.len() + 2 * g.len());
        let mut dg = vec![0.0f32; g.len()];
        let mut db = vec![0.0f32; g.len()];
        let mut xhat = vec![0.0f32; n];
        let mut dxhat = vec![0.0f32; n];
        for r in 0..rows {
            let row = &x[r * n..(r + 1) * n];
            let dyr = &dy[r * n..(r + 1) * n];
            let (mean, inv) = row_stats(row);
            let k = (r / per_group) * n;
            let (gk, dgk, dbk) = (&g[k..k + n], &mut dg[k..k + n], &mut db[k..k + n]);
            for i in 0..n {
                xhat[i] = (row[i] - mean) * inv;
                dxhat[i] = dyr[i] * gk[i];
                dgk[i] += dyr[i] * xhat[i];
                dbk[i] += dyr[i];
            }
            let m1 = sum(dxhat.iter().copied()) / n as f32;
            let m2 = sum(dxhat.iter().zip(&xhat).map(|(a, b)| a * b)) / n as f32;
            out.extend(
                dxhat
                    .iter()
                    .zip(&xhat)
                    .map(|(d, xh)| inv * (d - m1 - xh * m2)),
            );
        }
        out.extend_from_slice(&dg);
        out.extend_from_slice(&db);
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

/// Layer normalisation over the last axis: fused on the CPU, composed elsewhere.
pub fn layer_norm(x: &Tensor, gain: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() {
        x.contiguous()?
            .apply_op3(&gain.contiguous()?, &bias.contiguous()?, LayerNormOp)
    } else {
        crate::nets::layer_norm_composed(x, gain, bias)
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
        let src = contiguous(s2, l2, "source")?;
        let Some((a, b)) = l1.contiguous_offsets() else {
            bail!("polyak: target must be contiguous")
        };
        let CpuStorage::F32(dst) = s1 else {
            bail!("polyak: target must be f32")
        };
        for (t, s) in dst[a..b].iter_mut().zip(src) {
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

    /// The fused op and the composed ops agree, forward and backward, for both gain layouts.
    #[test]
    fn fused_layer_norm_matches_the_composed_one() {
        let dev = Device::Cpu;
        for (xs, gs) in [(vec![6, 5], vec![5]), (vec![3, 4, 7], vec![3, 1, 7])] {
            let x = Var::from_tensor(
                &(Tensor::randn(0f32, 2.0, xs.as_slice(), &dev).unwrap() + 0.5).unwrap(),
            )
            .unwrap();
            let g =
                Var::from_tensor(&Tensor::randn(1f32, 0.3, gs.as_slice(), &dev).unwrap()).unwrap();
            let b =
                Var::from_tensor(&Tensor::randn(0f32, 0.3, gs.as_slice(), &dev).unwrap()).unwrap();
            let w = Tensor::randn(0f32, 1.0, xs.as_slice(), &dev).unwrap();
            let fused = layer_norm(x.as_tensor(), g.as_tensor(), b.as_tensor()).unwrap();
            let composed =
                crate::nets::layer_norm_composed(x.as_tensor(), g.as_tensor(), b.as_tensor())
                    .unwrap();
            close(&fused, &composed, 1e-5);
            let gf = (fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let gc = (composed * &w)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for v in [&x, &g, &b] {
                close(
                    gf.get(v.as_tensor()).unwrap(),
                    gc.get(v.as_tensor()).unwrap(),
                    1e-4,
                );
            }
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
