//! The encoder's 3x3 stride-2 VALID convolution over flat NHWC slices: per image one
//! im2col and one gemm, the images split over the cores. Activations are NHWC so that each
//! layer's im2col rows feed the next without a transpose; the backward computes the
//! input's gradient only where something upstream needs it (never for the frames).

use std::ops::Range;

use fastrlap_onnx::nets::{CONV_FILTERS, Conv, ENCODER_CHANNELS};
use rayon::prelude::*;

use super::kernels::{self, Mat, gemm};
use super::params::encoder;
use crate::isa::Kernels;

const K: usize = Conv::KERNEL;
const S: usize = Conv::STRIDE;

/// Shapes of one conv: input [n, h, h, c], weights [9 c, f] (rows ordered (dr, dc,
/// channel)), bias [f] -> output [n, o, o, f].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geometry {
    pub n: usize,
    pub h: usize,
    pub c: usize,
    pub f: usize,
    pub o: usize,
}

impl Geometry {
    /// `None` where the image is smaller than the kernel.
    pub fn new(n: usize, h: usize, c: usize, f: usize) -> Option<Geometry> {
        (h >= K).then(|| Geometry {
            n,
            h,
            c,
            f,
            o: Conv::out_size(h),
        })
    }

    fn rows(&self) -> usize {
        self.o * self.o
    }

    /// Columns of an image's im2col rows, and rows of the weights.
    pub fn cols(&self) -> usize {
        K * K * self.c
    }

    /// Values of one input image.
    pub fn image(&self) -> usize {
        self.h * self.h * self.c
    }

    /// Values of one output image.
    pub fn out_image(&self) -> usize {
        self.rows() * self.f
    }

    /// Panics unless the images, weights and outputs have this geometry's sizes.
    fn check(&self, x: &[f32], w: &[f32], y: &[f32]) {
        let sizes = (x.len(), w.len(), y.len());
        let want = (
            self.n * self.image(),
            self.cols() * self.f,
            self.n * self.out_image(),
        );
        assert_eq!(
            sizes, want,
            "conv: (input, weights, output) sizes for {self:?}"
        );
    }

    /// Output rows im2col'd at a time: an image's whole im2col (1.3 MB on the first
    /// layer) outgrows the core's cache, and writing it out and reading it back took a
    /// third of a pre-training update; a block of about 128 kB stays in it.
    fn block(&self) -> usize {
        (BLOCK_VALUES / self.cols()).clamp(1, self.rows())
    }

    /// The output rows in blocks of [`Geometry::block`].
    fn blocks(&self) -> impl Iterator<Item = Range<usize>> {
        let (rows, block) = (self.rows(), self.block());
        (0..rows)
            .step_by(block)
            .map(move |start| start..(start + block).min(rows))
    }

    /// Images per parallel chunk.
    fn chunk(&self) -> usize {
        self.n.div_ceil(rayon::current_num_threads().max(1)).max(1)
    }
}

/// The length of an im2col row's segments (one kernel row over every channel) on the
/// encoder's two kinds of layer: frames in, filters in.
/// Values of an im2col block (128 kB).
const BLOCK_VALUES: usize = 32 * 1024;

const FRAME_SEGMENT: usize = K * ENCODER_CHANNELS;
const HIDDEN_SEGMENT: usize = K * CONV_FILTERS;

/// Rows `block` of one image [h, h, c]'s im2col -> [block.len(), 9 c], columns ordered
/// (dr, dc, channel).
fn im2col(g: &Geometry, x: &[f32], block: Range<usize>, out: &mut [f32]) {
    // Segments of 27 or 96 values, at a length known when compiled: a few moves each
    // rather than a call to memmove.
    match K * g.c {
        FRAME_SEGMENT => im2col_by::<FRAME_SEGMENT>(g, x, block, out),
        HIDDEN_SEGMENT => im2col_by::<HIDDEN_SEGMENT>(g, x, block, out),
        _ => im2col_by::<0>(g, x, block, out),
    }
}

/// [`im2col`] with segments of `W` values (0: of the geometry's length).
fn im2col_by<const W: usize>(g: &Geometry, x: &[f32], block: Range<usize>, out: &mut [f32]) {
    let (h, c, o) = (g.h, g.c, g.o);
    let w = if W == 0 { K * c } else { W };
    for (p, row) in block
        .clone()
        .zip(out[..block.len() * g.cols()].chunks_exact_mut(g.cols()))
    {
        let (r, q) = (p / o, p % o);
        for (dr, seg) in row.chunks_exact_mut(w).enumerate() {
            let src = ((r * S + dr) * h + q * S) * c;
            seg.copy_from_slice(&x[src..src + w]);
        }
    }
}

/// The adjoint of [`im2col`]: adds rows `block`'s gradients back onto the image's pixels.
fn col2im_add(g: &Geometry, cols: &[f32], block: Range<usize>, dx: &mut [f32]) {
    match K * g.c {
        FRAME_SEGMENT => col2im_add_by::<FRAME_SEGMENT>(g, cols, block, dx),
        HIDDEN_SEGMENT => col2im_add_by::<HIDDEN_SEGMENT>(g, cols, block, dx),
        _ => col2im_add_by::<0>(g, cols, block, dx),
    }
}

/// [`col2im_add`] with segments of `W` values (0: of the geometry's length).
fn col2im_add_by<const W: usize>(g: &Geometry, cols: &[f32], block: Range<usize>, dx: &mut [f32]) {
    let (h, c, o) = (g.h, g.c, g.o);
    let w = if W == 0 { K * c } else { W };
    for (p, row) in block
        .clone()
        .zip(cols[..block.len() * g.cols()].chunks_exact(g.cols()))
    {
        let (r, q) = (p / o, p % o);
        for (dr, seg) in row.chunks_exact(w).enumerate() {
            let dst = ((r * S + dr) * h + q * S) * c;
            for (d, v) in dx[dst..dst + w].iter_mut().zip(seg) {
                *d += v;
            }
        }
    }
}

/// Buffers the passes keep from call to call, one set per chunk of images: a fresh
/// megabyte-sized im2col buffer every call costs a round of page faults each time.
#[derive(Debug, Default)]
pub struct Scratch {
    cols: Vec<Vec<f32>>,
    dw: Vec<Vec<f32>>,
    db: Vec<Vec<f32>>,
}

impl Scratch {
    /// One set for each chunk of `g`'s images, of `g`'s sizes.
    fn fit(&mut self, g: &Geometry) {
        let chunks = g.n.div_ceil(g.chunk());
        let fit = |v: &mut Vec<Vec<f32>>, len: usize| {
            v.resize_with(chunks, Vec::new);
            for b in v.iter_mut() {
                b.resize(len, 0.0);
            }
        };
        fit(&mut self.cols, g.block() * g.cols());
        fit(&mut self.dw, g.cols() * g.f);
        fit(&mut self.db, g.f);
    }
}

/// `y = conv(x, w) + b`.
pub fn forward(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    y: &mut [f32],
    scratch: &mut Scratch,
) {
    g.check(x, w, y);
    assert_eq!(b.len(), g.f, "conv: {} biases for {} filters", b.len(), g.f);
    let out_image = g.out_image();
    scratch.fit(g);
    y.par_chunks_mut(g.chunk() * out_image)
        .zip(x.par_chunks(g.chunk() * g.image()))
        .zip(scratch.cols.par_iter_mut())
        .for_each(|((ys, xs), cols)| {
            for (yi, xi) in ys
                .chunks_exact_mut(out_image)
                .zip(xs.chunks_exact(g.image()))
            {
                for block in g.blocks() {
                    im2col(g, xi, block.clone(), cols);
                    let cols = Mat::new(cols, block.len(), g.cols());
                    let y = &mut yi[block.start * g.f..block.end * g.f];
                    gemm(y, g.f, false, cols, Mat::new(w, g.cols(), g.f));
                }
                for row in yi.chunks_exact_mut(g.f) {
                    for (v, bias) in row.iter_mut().zip(b) {
                        *v += bias;
                    }
                }
            }
        });
}

/// The gradients of [`forward`] from `dy` at its output: `dw` and `db` (overwritten), and
/// `dx` (overwritten) where given.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    dx: Option<&mut [f32]>,
    dw: &mut [f32],
    db: &mut [f32],
    scratch: &mut Scratch,
) {
    g.check(x, w, dy);
    assert!(
        dw.len() == w.len() && db.len() == g.f && dx.as_ref().is_none_or(|d| d.len() == x.len())
    );
    let (out_image, chunk) = (g.out_image(), g.chunk());
    scratch.fit(g);
    let Scratch {
        cols,
        dw: dw_parts,
        db: db_parts,
    } = scratch;
    let bufs = cols
        .par_iter_mut()
        .zip(dw_parts.par_iter_mut())
        .zip(db_parts.par_iter_mut());
    // Per chunk of images: its share of dw and db, summed afterwards.
    let work = |xs: &[f32], dys: &[f32], mut dxs: Option<&mut [f32]>, bufs| {
        let ((cols, dw), db): ((&mut Vec<f32>, &mut Vec<f32>), &mut Vec<f32>) = bufs;
        dw.fill(0.0);
        db.fill(0.0);
        for (i, (xi, dyi)) in xs
            .chunks_exact(g.image())
            .zip(dys.chunks_exact(out_image))
            .enumerate()
        {
            for row in dyi.chunks_exact(g.f) {
                for (d, v) in db.iter_mut().zip(row) {
                    *d += v;
                }
            }
            for block in g.blocks() {
                let dyb = Mat::new(&dyi[block.start * g.f..block.end * g.f], block.len(), g.f);
                im2col(g, xi, block.clone(), cols);
                // dw += cols^T dy
                let cols_t = Mat::new(cols, block.len(), g.cols()).t();
                gemm(dw, g.f, true, cols_t, dyb);
                if let Some(dxs) = dxs.as_deref_mut() {
                    // dcols = dy w^T, then back onto the pixels.
                    let w_t = Mat::new(w, g.cols(), g.f).t();
                    gemm(cols, g.cols(), false, dyb, w_t);
                    let dxi = &mut dxs[i * g.image()..(i + 1) * g.image()];
                    col2im_add(g, cols, block, dxi);
                }
            }
        }
    };
    match dx {
        Some(dx) => {
            dx.fill(0.0);
            x.par_chunks(chunk * g.image())
                .zip(dy.par_chunks(chunk * out_image))
                .zip(dx.par_chunks_mut(chunk * g.image()))
                .zip(bufs)
                .for_each(|(((xs, dys), dxs), bufs)| work(xs, dys, Some(dxs), bufs));
        }
        None => x
            .par_chunks(chunk * g.image())
            .zip(dy.par_chunks(chunk * out_image))
            .zip(bufs)
            .for_each(|((xs, dys), bufs)| work(xs, dys, None, bufs)),
    }
    dw.fill(0.0);
    db.fill(0.0);
    for (pw, pb) in dw_parts.iter().zip(db_parts.iter()) {
        for (a, p) in dw.iter_mut().zip(pw) {
            *a += p;
        }
        for (a, p) in db.iter_mut().zip(pb) {
            *a += p;
        }
    }
}

/// The encoder's layers (conv, then ReLU, each) over `n` NHWC images: what the backward
/// pass keeps of the forward one. The last layer's output is the features, flattened NHWC.
pub(crate) struct EncoderPass {
    k: Kernels,
    layers: Vec<Geometry>,
    /// Each layer's output after its ReLU.
    acts: Vec<Vec<f32>>,
    /// The gradient at the current layer's output, and at its input.
    dy: Vec<f32>,
    dx: Vec<f32>,
    scratch: Scratch,
}

impl EncoderPass {
    pub(crate) fn new(k: Kernels, n: usize) -> EncoderPass {
        let layers: Vec<Geometry> = fastrlap_onnx::arch::ENCODER
            .iter()
            .map(|l| {
                Geometry::new(n, l.side, l.inputs, l.outputs)
                    .expect("the encoder's images are larger than its kernel")
            })
            .collect();
        let acts = layers
            .iter()
            .map(|g| vec![0.0; g.n * g.out_image()])
            .collect();
        let largest = layers
            .iter()
            .map(|g| g.n * g.out_image())
            .max()
            .unwrap_or(0);
        EncoderPass {
            k,
            layers,
            acts,
            dy: vec![0.0; largest],
            dx: vec![0.0; largest],
            scratch: Scratch::default(),
        }
    }

    /// The features [n, 1568] of `frames` [n, 128, 128, 9].
    pub(crate) fn forward(&mut self, net: &[f32], frames: &[f32]) -> &[f32] {
        for l in 0..self.layers.len() {
            let (w, b) = encoder::layer(l);
            let (done, rest) = self.acts.split_at_mut(l);
            let x = done.last().map_or(frames, |a| a.as_slice());
            let y = &mut rest[0];
            let (g, scratch) = (&self.layers[l], &mut self.scratch);
            forward(g, x, &net[w.at(0)], &net[b.at(0)], y, scratch);
            kernels::relu(self.k, y);
        }
        self.features()
    }

    pub(crate) fn features(&self) -> &[f32] {
        self.acts.last().expect("the encoder has layers")
    }

    /// Every parameter's gradient into `grad` from `d_features` at the output of the last
    /// [`EncoderPass::forward`] on `frames`.
    pub(crate) fn backward(
        &mut self,
        net: &[f32],
        frames: &[f32],
        d_features: &[f32],
        grad: &mut [f32],
    ) {
        let top = self.layers.len() - 1;
        self.dy[..d_features.len()].copy_from_slice(d_features);
        for l in (0..=top).rev() {
            let g = self.layers[l];
            let size = g.n * g.out_image();
            let (dy, y) = (&mut self.dy[..size], &self.acts[l]);
            kernels::relu_backward(self.k, dy, y);
            let (w, b) = encoder::layer(l);
            let [dw, db] = super::passes::split_mut(grad, [w.at(0), b.at(0)]);
            let x = if l == 0 { frames } else { &self.acts[l - 1] };
            let dx = (l > 0).then(|| &mut self.dx[..g.n * g.image()]);
            backward(&g, x, &net[w.at(0)], dy, dx, dw, db, &mut self.scratch);
            std::mem::swap(&mut self.dy, &mut self.dx);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::params::encoder;
    use fastrlap_onnx::nets::{
        CONV_FILTERS, CONV_OUT, ENCODER_CHANNELS, EncoderWeights, IMAGE_SIZE,
    };
    use fastrlap_onnx::rounding::{Bound, ENCODER_SUMS};
    use rand::{RngExt, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn uniform(n: usize, lo: f32, hi: f32, seed: u64) -> Vec<f32> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(lo..hi)).collect()
    }

    /// The pre-training's encoder computes what the exported model's reference does.
    #[test]
    fn the_encoder_matches_the_reference_encoder() {
        let weights = EncoderWeights::random(5);
        let net = encoder::from_weights(&weights).unwrap();
        let (n, per) = (2, ENCODER_CHANNELS * IMAGE_SIZE * IMAGE_SIZE);
        let frames = uniform(n * per, 0.0, 1.0, 1);
        // The reference reads NCHW; training NHWC.
        let mut nhwc = vec![0.0f32; frames.len()];
        for i in 0..n {
            for ch in 0..ENCODER_CHANNELS {
                for p in 0..IMAGE_SIZE * IMAGE_SIZE {
                    nhwc[(i * IMAGE_SIZE * IMAGE_SIZE + p) * ENCODER_CHANNELS + ch] =
                        frames[(i * ENCODER_CHANNELS + ch) * IMAGE_SIZE * IMAGE_SIZE + p];
                }
            }
        }
        let mut pass = EncoderPass::new(Kernels::chosen(), n);
        let features = pass.forward(&net, &nhwc).to_vec();
        let (o, f) = (CONV_OUT, CONV_FILTERS);
        for (i, row) in features.chunks_exact(o * o * f).enumerate() {
            let want = weights.forward(&frames[i * per..(i + 1) * per]);
            // The reference flattens [F][7][7]; training flattens [7][7][F].
            let ours: Vec<f32> = (0..f)
                .flat_map(|k| (0..o * o).map(move |p| row[p * f + k]))
                .collect();
            let bound = Bound::for_outputs(ENCODER_SUMS, &want);
            if let Err(e) = bound.check(&ours, &want) {
                panic!("training's encoder vs the reference: {e}");
            }
        }
    }

    /// On the encoder's own layer sizes, whose im2col runs in several blocks, the passes
    /// compute what a direct convolution does, in f64.
    #[test]
    fn blocked_passes_match_a_direct_convolution() {
        for (h, c) in [(IMAGE_SIZE, ENCODER_CHANNELS), (31, CONV_FILTERS)] {
            let (n, f) = (2, CONV_FILTERS);
            let g = Geometry::new(n, h, c, f).unwrap();
            assert!(g.blocks().count() > 1, "{g:?} fits one block");
            let x = uniform(n * g.image(), -1.0, 1.0, 6);
            let w = uniform(g.cols() * f, -1.0, 1.0, 7);
            let b = uniform(f, -1.0, 1.0, 8);
            let dy = uniform(n * g.out_image(), -1.0, 1.0, 9);
            let mut y = vec![0.0f32; dy.len()];
            let scratch = &mut Scratch::default();
            forward(&g, &x, &w, &b, &mut y, scratch);
            let (mut dx, mut dw, mut db) = (vec![0.0; x.len()], vec![0.0; w.len()], vec![0.0; f]);
            backward(&g, &x, &w, &dy, Some(&mut dx), &mut dw, &mut db, scratch);

            let (o, cols) = (g.o, g.cols());
            let mut want_y: Vec<f64> = (0..dy.len()).map(|i| f64::from(b[i % f])).collect();
            let mut want_dx = vec![0.0f64; x.len()];
            let mut want_dw = vec![0.0f64; w.len()];
            for i in 0..n {
                for p in 0..o * o {
                    let out = (i * o * o + p) * f;
                    for k in 0..cols {
                        let (dr, dc, ch) = (k / (K * c), k / c % K, k % c);
                        let px = ((i * h + (p / o) * S + dr) * h + (p % o) * S + dc) * c + ch;
                        for j in 0..f {
                            want_y[out + j] += f64::from(x[px] * w[k * f + j]);
                            want_dx[px] += f64::from(w[k * f + j] * dy[out + j]);
                            want_dw[k * f + j] += f64::from(x[px] * dy[out + j]);
                        }
                    }
                }
            }
            let want_db: Vec<f64> = (0..f)
                .map(|j| dy.iter().skip(j).step_by(f).map(|&v| f64::from(v)).sum())
                .collect();
            let close = |what: &str, got: &[f32], want: &[f64], terms: usize| {
                // f32 sums of `terms` products of values within 1.
                let tol = 1e-5 * terms as f64;
                for (e, (g, w)) in got.iter().zip(want).enumerate() {
                    assert!(
                        (f64::from(*g) - w).abs() < tol,
                        "{h}x{h}x{c}: {what}[{e}] {g} vs {w}"
                    );
                }
            };
            close("y", &y, &want_y, cols);
            close("dx", &dx, &want_dx, K * K * f);
            close("dw", &dw, &want_dw, n * o * o);
            close("db", &db, &want_db, n * o * o);
        }
    }

    /// The backward pass against central differences of `sum(probe * conv(x, w, b))`, in
    /// f64 from f32 steps.
    #[test]
    fn gradients_match_finite_differences() {
        let (n, h, c, f) = (3, 9, 2, 3);
        let g = Geometry::new(n, h, c, f).unwrap();
        let x = uniform(n * g.image(), -1.0, 1.0, 2);
        let w = uniform(g.cols() * f, -1.0, 1.0, 3);
        let b = uniform(f, -1.0, 1.0, 4);
        let probe = uniform(n * g.out_image(), -1.0, 1.0, 5);
        let loss = |x: &[f32], w: &[f32], b: &[f32]| -> f64 {
            let mut y = vec![0.0f32; n * g.out_image()];
            forward(&g, x, w, b, &mut y, &mut Scratch::default());
            y.iter().zip(&probe).map(|(y, p)| f64::from(y * p)).sum()
        };
        let (mut dx, mut dw, mut db) = (vec![0.0; x.len()], vec![0.0; w.len()], vec![0.0; f]);
        let scratch = &mut Scratch::default();
        backward(&g, &x, &w, &probe, Some(&mut dx), &mut dw, &mut db, scratch);
        let inputs = [x, w, b];
        for (which, grad) in [dx, dw, db].iter().enumerate() {
            for k in (0..grad.len()).step_by(7) {
                let bumped = |d: f32| {
                    let mut v = inputs.clone();
                    v[which][k] += d;
                    loss(&v[0], &v[1], &v[2])
                };
                let numeric = (bumped(1e-2) - bumped(-1e-2)) / 2e-2;
                let analytic = f64::from(grad[k]);
                assert!(
                    (numeric - analytic).abs() < 1e-3 * (1.0 + numeric.abs()),
                    "input {which}, element {k}: {numeric} vs {analytic}"
                );
            }
        }
    }
}
