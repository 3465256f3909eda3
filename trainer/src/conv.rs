//! The conv encoder in training (pre-training only: online it is frozen and runs on the
//! car), on candle's variables: each conv one op whose forward and backward are the
//! engine's ([`crate::engine::conv`]).

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, Var, bail};
use fastrlap_onnx::nets::{
    CONV_FILTERS, CONV_LAYERS, Conv, ENCODER_CHANNELS, EncoderWeights, IMAGE_SIZE,
};

use crate::engine::conv::{self as engine, Geometry};
use crate::nets::Params;
use crate::storage::f32_values;

const K: usize = Conv::KERNEL;

/// The geometry of input `lx` (NHWC, square) and weights `lw` ([9 C, F]).
fn geometry(lx: &Layout, lw: &Layout) -> Result<Geometry> {
    let g = match (lx.dims(), lw.dims()) {
        ([n, h, w, c], [kc, f]) if h == w && *kc == K * K * c => Geometry::new(*n, *h, *c, *f),
        _ => None,
    };
    match g {
        Some(g) => Ok(g),
        None => bail!(
            "conv: input {:?} (NHWC, square, at least {K} wide) does not match weights {:?}",
            lx.dims(),
            lw.dims()
        ),
    }
}

/// y = conv(x, w) + b, x [N, H, H, C], w [9C, F], b [F] -> [N, O, O, F].
struct ConvOp;

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        "conv3x3s2"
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
        let x = f32_values(s1, l1, "conv: input")?;
        let w = f32_values(s2, l2, "conv: weights")?;
        let b = f32_values(s3, l3, "conv: bias")?;
        let g = geometry(l1, l2)?;
        if b.len() != g.f {
            bail!("conv: {} biases for {} filters", b.len(), g.f);
        }
        let mut y = vec![0.0f32; g.n * g.out_image()];
        engine::forward(&g, x, w, b, &mut y);
        Ok((CpuStorage::F32(y), Shape::from((g.n, g.o, g.o, g.f))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let want_dx = x.track_op();
        let packed = x.apply_op3_no_bwd(w, &dy.contiguous()?, &ConvGrad { want_dx })?;
        let (nx, nw) = (if want_dx { x.elem_count() } else { 0 }, w.elem_count());
        let dx = if want_dx {
            Some(packed.narrow(0, 0, nx)?.reshape(x.shape())?)
        } else {
            None
        };
        let dw = packed.narrow(0, nx, nw)?.reshape(w.shape())?;
        let db = packed
            .narrow(0, nx + nw, b.elem_count())?
            .reshape(b.shape())?;
        Ok((dx, Some(dw), Some(db)))
    }
}

/// Gradients of [`ConvOp`], packed as [dx (if wanted), dw, db] (flattened).
struct ConvGrad {
    want_dx: bool,
}

impl CustomOp3 for ConvGrad {
    fn name(&self) -> &'static str {
        "conv3x3s2-grad"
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
        let x = f32_values(s1, l1, "conv: input")?;
        let w = f32_values(s2, l2, "conv: weights")?;
        let dy = f32_values(s3, l3, "conv: gradient")?;
        let g = geometry(l1, l2)?;
        let mut out = vec![0.0f32; if self.want_dx { x.len() } else { 0 }];
        let (mut dw, mut db) = (vec![0.0f32; g.cols() * g.f], vec![0.0f32; g.f]);
        let dx = self.want_dx.then_some(out.as_mut_slice());
        engine::backward(&g, x, w, dy, dx, &mut dw, &mut db);
        out.extend_from_slice(&dw);
        out.extend_from_slice(&db);
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

/// One 3x3 stride-2 VALID conv on NHWC input (CPU).
pub fn conv3x3s2(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, ConvOp)
}

/// The encoder's weights as trainable variables: per layer w [9 Cin, F] (rows ordered
/// (dr, dc, channel)) and b [F].
#[derive(Debug, Clone)]
pub struct TrainableEncoder {
    pub layers: Vec<(Var, Var)>,
    pub params: Params,
}

impl TrainableEncoder {
    /// From the exported form (weights [out][in][3][3]).
    pub fn from_weights(weights: &EncoderWeights, device: &candle_core::Device) -> Result<Self> {
        let mut params = Params::default();
        let mut layers = Vec::new();
        for (l, conv) in weights.convs.iter().enumerate() {
            let (cin, f) = (conv.inputs, conv.outputs);
            let mut w = vec![0.0f32; K * K * cin * f];
            for o in 0..f {
                for i in 0..cin {
                    for dr in 0..K {
                        for dc in 0..K {
                            w[((dr * K + dc) * cin + i) * f + o] =
                                conv.w[((o * cin + i) * K + dr) * K + dc];
                        }
                    }
                }
            }
            let w = Var::from_tensor(&Tensor::from_vec(w, (K * K * cin, f), device)?)?;
            let b = Var::from_tensor(&Tensor::from_vec(conv.b.clone(), f, device)?)?;
            params.push(format!("encoder.conv{l}.w"), w.clone());
            params.push(format!("encoder.conv{l}.b"), b.clone());
            layers.push((w, b));
        }
        Ok(TrainableEncoder { layers, params })
    }

    /// Back to the exported form.
    pub fn to_weights(&self) -> Result<EncoderWeights> {
        let mut convs = Vec::new();
        for (w, b) in &self.layers {
            let (kc, f) = w.dims2()?;
            let cin = kc / (K * K);
            let wv: Vec<f32> = w.flatten_all()?.to_vec1()?;
            let mut out = vec![0.0f32; wv.len()];
            for o in 0..f {
                for i in 0..cin {
                    for dr in 0..K {
                        for dc in 0..K {
                            out[((o * cin + i) * K + dr) * K + dc] =
                                wv[((dr * K + dc) * cin + i) * f + o];
                        }
                    }
                }
            }
            convs.push(Conv {
                inputs: cin,
                outputs: f,
                w: out,
                b: b.to_vec1()?,
            });
        }
        Ok(EncoderWeights { convs })
    }

    /// Frames [N, 128, 128, 9] (/255) -> features [N, 1568] (NHWC order: these features
    /// feed only the pre-training heads; the exported model flattens NCHW).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (w, b) in &self.layers {
            h = conv3x3s2(&h, w.as_tensor(), b.as_tensor())?.relu()?;
        }
        let n = h.dim(0)?;
        h.reshape((n, ()))
    }
}

/// The layout `forward` takes: `frames` [N][9][128][128] as the car's encoder reads them
/// -> NHWC.
pub fn nchw_to_nhwc(frames: &[f32], n: usize) -> Vec<f32> {
    let (c, hw) = (ENCODER_CHANNELS, IMAGE_SIZE * IMAGE_SIZE);
    let mut out = vec![0.0f32; frames.len()];
    for i in 0..n {
        for ch in 0..c {
            for p in 0..hw {
                out[(i * hw + p) * c + ch] = frames[(i * c + ch) * hw + p];
            }
        }
    }
    out
}

/// The encoder's architecture, checked against the exported contract.
pub fn check_architecture(weights: &EncoderWeights) -> Result<()> {
    if weights.convs.len() != CONV_LAYERS
        || weights.convs.iter().any(|c| c.outputs != CONV_FILTERS)
        || weights.convs[0].inputs != ENCODER_CHANNELS
    {
        bail!("the encoder must be {CONV_LAYERS} conv layers of {CONV_FILTERS} filters");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use fastrlap_onnx::rounding::{Bound, ENCODER_SUMS};
    use rand::{RngExt, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    #[test]
    fn forward_matches_the_reference_encoder() {
        let weights = EncoderWeights::random(5);
        let enc = TrainableEncoder::from_weights(&weights, &Device::Cpu).unwrap();
        assert_eq!(enc.to_weights().unwrap(), weights);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let n = 2;
        let frames: Vec<f32> = (0..n * ENCODER_CHANNELS * IMAGE_SIZE * IMAGE_SIZE)
            .map(|_| rng.random_range(0.0..1.0))
            .collect();
        let x = Tensor::from_vec(
            nchw_to_nhwc(&frames, n),
            (n, IMAGE_SIZE, IMAGE_SIZE, ENCODER_CHANNELS),
            &Device::Cpu,
        )
        .unwrap();
        let got: Vec<Vec<f32>> = enc.forward(&x).unwrap().to_vec2().unwrap();
        let per = ENCODER_CHANNELS * IMAGE_SIZE * IMAGE_SIZE;
        for (i, row) in got.iter().enumerate() {
            let want = weights.forward(&frames[i * per..(i + 1) * per]);
            // The reference flattens [F][7][7]; training flattens [7][7][F].
            let (o, f) = (7, CONV_FILTERS);
            let mut ours = Vec::with_capacity(want.len());
            for k in 0..f {
                for r in 0..o {
                    for q in 0..o {
                        ours.push(row[(r * o + q) * f + k]);
                    }
                }
            }
            let bound = Bound::for_outputs(ENCODER_SUMS, &want);
            if let Err(e) = bound.check(&ours, &want) {
                panic!("training's encoder vs the reference: {e}");
            }
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(2);
        let mut rand =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
        let (n, h, c, f) = (3, 9, 2, 3);
        let x = Var::from_vec(rand(n * h * h * c), (n, h, h, c), &dev).unwrap();
        let w = Var::from_vec(rand(K * K * c * f), (K * K * c, f), &dev).unwrap();
        let b = Var::from_vec(rand(f), f, &dev).unwrap();
        let probe = Tensor::from_vec(rand(n * 4 * 4 * f), (n, 4, 4, f), &dev).unwrap();
        let loss = |x: &Tensor, w: &Tensor, b: &Tensor| -> f32 {
            (conv3x3s2(x, w, b).unwrap() * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar()
                .unwrap()
        };
        let l = (conv3x3s2(x.as_tensor(), w.as_tensor(), b.as_tensor()).unwrap() * &probe)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = l.backward().unwrap();
        for v in [&x, &w, &b] {
            let g: Vec<f32> = grads
                .get(v.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let base: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
            for k in (0..base.len()).step_by(7) {
                let bumped = |d: f32| {
                    let mut p = base.clone();
                    p[k] += d;
                    let t = Tensor::from_vec(p, v.shape(), &dev).unwrap();
                    let (xs, ws, bs) = if std::ptr::eq(v, &x) {
                        (t, w.as_tensor().clone(), b.as_tensor().clone())
                    } else if std::ptr::eq(v, &w) {
                        (x.as_tensor().clone(), t, b.as_tensor().clone())
                    } else {
                        (x.as_tensor().clone(), w.as_tensor().clone(), t)
                    };
                    loss(&xs, &ws, &bs)
                };
                let numeric = (bumped(1e-2) - bumped(-1e-2)) / 2e-2;
                assert!(
                    (numeric - g[k]).abs() < 1e-2 * (1.0 + numeric.abs()),
                    "{numeric} vs {}",
                    g[k]
                );
            }
        }
    }
}
