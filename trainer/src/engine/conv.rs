//! The encoder's 3x3 stride-2 VALID convolution over flat NHWC images, one image at a
//! time: computed in place where [`Direct`] applies (the encoder's layers on a CPU with
//! AVX-512), otherwise im2col a block of output rows, one gemm. The encoder's pass takes
//! each image through every layer before the next, so that a layer's output is still in
//! the core's cache when the next layer reads it, and splits the images over the cores.
//! Activations are NHWC so that each layer's rows feed the next without a transpose; the
//! backward computes the input's gradient only where something upstream needs it (never
//! for the frames).

use std::ops::Range;

use fastrlap_onnx::nets::Conv;
use rayon::prelude::*;

use super::direct::Direct;
use super::kernels::{self, Mat, gemm};
use super::params::encoder;
use crate::isa::Kernels;

const K: usize = Conv::KERNEL;
const S: usize = Conv::STRIDE;

/// Values of an im2col block (128 kB).
const BLOCK_VALUES: usize = 32 * 1024;

/// Shapes of one conv on one image: input [h, h, c], weights [9 c, f] (rows ordered (dr,
/// dc, channel)), bias [f] -> output [o, o, f].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geometry {
    pub h: usize,
    pub c: usize,
    pub f: usize,
    pub o: usize,
}

impl Geometry {
    /// `None` where the image is smaller than the kernel.
    pub fn new(h: usize, c: usize, f: usize) -> Option<Geometry> {
        (h >= K).then(|| Geometry {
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

    /// Panics unless the image, weights and output have this geometry's sizes.
    pub(super) fn check(&self, x: &[f32], w: &[f32], y: &[f32]) {
        let sizes = (x.len(), w.len(), y.len());
        let want = (self.image(), self.cols() * self.f, self.out_image());
        assert_eq!(
            sizes, want,
            "conv: (input, weights, output) sizes for {self:?}"
        );
    }

    /// Output rows im2col'd at a time: an image's whole im2col (1.3 MB on the first
    /// layer) outgrows the core's cache; a block of about 128 kB stays in it.
    fn block(&self) -> usize {
        (BLOCK_VALUES / self.cols()).clamp(1, self.rows())
    }

    /// Values of the scratch [`forward`] and [`backward`] need: an im2col block, or the
    /// direct input gradient's transposed weights.
    pub fn cols_buffer(&self) -> usize {
        (self.block() * self.cols()).max(Direct::transposed(self))
    }

    /// The output rows in blocks of [`Geometry::block`].
    fn blocks(&self) -> impl Iterator<Item = Range<usize>> {
        let (rows, block) = (self.rows(), self.block());
        (0..rows)
            .step_by(block)
            .map(move |start| start..(start + block).min(rows))
    }
}

/// Rows `block` of one image [h, h, c]'s im2col -> [block.len(), 9 c], columns ordered
/// (dr, dc, channel).
fn im2col(g: &Geometry, x: &[f32], block: Range<usize>, out: &mut [f32]) {
    // The encoder's segments, of sizes known when compiled, are copied inline rather
    // than by a call to memmove for each 27 or 96 values.
    const FRAMES: usize = K * fastrlap_onnx::nets::ENCODER_CHANNELS;
    const FILTERS: usize = K * fastrlap_onnx::nets::CONV_FILTERS;
    match K * g.c {
        FRAMES => im2col_sized::<FRAMES>(g, x, block, out),
        FILTERS => im2col_sized::<FILTERS>(g, x, block, out),
        w => {
            for (at, pixel) in segments(g, block) {
                out[at..at + w].copy_from_slice(&x[pixel..pixel + w]);
            }
        }
    }
}

fn im2col_sized<const W: usize>(g: &Geometry, x: &[f32], block: Range<usize>, out: &mut [f32]) {
    for (at, pixel) in segments(g, block) {
        let from: &[f32; W] = x[pixel..pixel + W].try_into().expect("W values");
        let to: &mut [f32; W] = (&mut out[at..at + W]).try_into().expect("W values");
        *to = *from;
    }
}

/// The adjoint of [`im2col`]: adds rows `block`'s gradients back onto the image's pixels.
fn col2im_add(g: &Geometry, cols: &[f32], block: Range<usize>, dx: &mut [f32]) {
    let w = K * g.c;
    for (at, pixel) in segments(g, block) {
        for (d, v) in dx[pixel..pixel + w].iter_mut().zip(&cols[at..at + w]) {
            *d += v;
        }
    }
}

/// Where each segment of rows `block`'s im2col (one kernel row over every channel) starts,
/// in the block's rows and in the image.
fn segments(g: &Geometry, block: Range<usize>) -> impl Iterator<Item = (usize, usize)> {
    let (h, c, o, cols) = (g.h, g.c, g.o, g.cols());
    block.enumerate().flat_map(move |(i, p)| {
        let (r, q) = (p / o, p % o);
        (0..K).map(move |dr| (i * cols + dr * K * c, ((r * S + dr) * h + q * S) * c))
    })
}

/// `y = conv(x, w) + b` on one image, through a ReLU where `relu` (the encoder's layers);
/// `cols` holds [`Geometry::cols_buffer`] values.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    k: Kernels,
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    y: &mut [f32],
    cols: &mut [f32],
    relu: bool,
) {
    g.check(x, w, y);
    assert_eq!(b.len(), g.f, "conv: {} biases for {} filters", b.len(), g.f);
    if let Some(direct) = Direct::new(k, g) {
        return direct.forward(x, w, b, y, relu);
    }
    for block in g.blocks() {
        im2col(g, x, block.clone(), cols);
        let cols = Mat::new(cols, block.len(), g.cols());
        let y = &mut y[block.start * g.f..block.end * g.f];
        gemm(y, g.f, false, cols, Mat::new(w, g.cols(), g.f));
    }
    for row in y.chunks_exact_mut(g.f) {
        for (v, bias) in row.iter_mut().zip(b) {
            *v += bias;
        }
    }
    if relu {
        kernels::relu(k, y);
    }
}

/// The gradients of [`forward`] (before its ReLU) on one image from `dy` at its output:
/// added onto `dw` and `db`, and `dx` (overwritten) where given.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    k: Kernels,
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    dx: Option<&mut [f32]>,
    dw: &mut [f32],
    db: &mut [f32],
    cols: &mut [f32],
) {
    g.check(x, w, dy);
    assert!(
        dw.len() == w.len() && db.len() == g.f && dx.as_ref().is_none_or(|d| d.len() == x.len())
    );
    let direct = Direct::new(k, g);
    match direct {
        Some(direct) => direct.weight_grad(x, dy, dw, db),
        None => {
            for row in dy.chunks_exact(g.f) {
                for (d, v) in db.iter_mut().zip(row) {
                    *d += v;
                }
            }
            for block in g.blocks() {
                im2col(g, x, block.clone(), cols);
                // dw += cols^T dy
                let cols_t = Mat::new(cols, block.len(), g.cols()).t();
                let dyb = Mat::new(&dy[block.start * g.f..block.end * g.f], block.len(), g.f);
                gemm(dw, g.f, true, cols_t, dyb);
            }
        }
    }
    let Some(dx) = dx else { return };
    match direct.filter(Direct::has_input_grad) {
        Some(direct) => direct.input_grad(w, dy, dx, cols),
        None => {
            dx.fill(0.0);
            for block in g.blocks() {
                // dcols = dy w^T, then back onto the pixels.
                let dyb = Mat::new(&dy[block.start * g.f..block.end * g.f], block.len(), g.f);
                let w_t = Mat::new(w, g.cols(), g.f).t();
                gemm(cols, g.cols(), false, dyb, w_t);
                col2im_add(g, cols, block, dx);
            }
        }
    }
}

/// What one core's share of the images needs from pass to pass: buffers made once, as a
/// fresh megabyte-sized one every call costs a round of page faults each time.
#[derive(Debug, Default)]
struct Share {
    cols: Vec<f32>,
    /// The gradient at the current layer's output, and at its input, of one image.
    dy: Vec<f32>,
    dx: Vec<f32>,
    /// The share's part of the parameters' gradient.
    grad: Vec<f32>,
}

/// The encoder's layers (conv, then ReLU, each) over `n` NHWC images: what the backward
/// pass keeps of the forward one.
pub(crate) struct EncoderPass {
    k: Kernels,
    n: usize,
    /// Images per core's share (fixed when made: one share to each core then).
    chunk: usize,
    layers: Vec<Geometry>,
    /// Where each layer's output starts within an image's activations.
    offsets: Vec<usize>,
    /// Each image's layer outputs after their ReLUs, one after the other.
    acts: Vec<f32>,
    /// The last layer's outputs, flattened NHWC: [n, 1568].
    features: Vec<f32>,
    shares: Vec<Share>,
}

impl EncoderPass {
    pub(crate) fn new(k: Kernels, n: usize) -> EncoderPass {
        assert!(n > 0, "an encoder pass over no image");
        let chunk = n.div_ceil(rayon::current_num_threads().max(1));
        let layers: Vec<Geometry> = fastrlap_onnx::arch::ENCODER
            .iter()
            .map(|l| {
                Geometry::new(l.side, l.inputs, l.outputs)
                    .expect("the encoder's images are larger than its kernel")
            })
            .collect();
        let offsets: Vec<usize> = layers
            .iter()
            .scan(0, |at, g| {
                let start = *at;
                *at += g.out_image();
                Some(start)
            })
            .collect();
        let largest = layers.iter().map(Geometry::out_image).max().unwrap_or(0);
        let cols = layers.iter().map(Geometry::cols_buffer).max().unwrap_or(0);
        let top = layers.last().expect("the encoder has layers");
        let shares = (0..n.div_ceil(chunk))
            .map(|_| Share {
                cols: vec![0.0; cols],
                dy: vec![0.0; largest],
                dx: vec![0.0; largest],
                grad: Vec::new(),
            })
            .collect();
        EncoderPass {
            k,
            n,
            chunk,
            offsets,
            acts: vec![0.0; n * layers.iter().map(Geometry::out_image).sum::<usize>()],
            features: vec![0.0; n * top.out_image()],
            shares,
            layers,
        }
    }

    /// Values per image of the frames, the activations and the features; panics unless
    /// `frames` holds the pass's images.
    fn sizes(&self, frames: &[f32]) -> (usize, usize, usize) {
        let image = self.layers[0].image();
        assert_eq!(
            frames.len(),
            self.n * image,
            "encoder: frames for {} images",
            self.n
        );
        let top = self.layers.last().expect("the encoder has layers");
        (image, self.acts.len() / self.n, top.out_image())
    }

    /// The features [n, 1568] of `frames` [n, 128, 128, 9].
    pub(crate) fn forward(&mut self, net: &[f32], frames: &[f32]) -> &[f32] {
        let (image, per, feature_len) = self.sizes(frames);
        let chunk = self.chunk;
        let top = self.layers.len() - 1;
        let (k, layers, offsets) = (self.k, &self.layers, &self.offsets);
        self.acts
            .par_chunks_mut(chunk * per)
            .zip(frames.par_chunks(chunk * image))
            .zip(self.features.par_chunks_mut(chunk * feature_len))
            .zip(self.shares.par_iter_mut())
            .for_each(|(((acts, frames), features), share)| {
                for ((a, x0), feature) in acts
                    .chunks_exact_mut(per)
                    .zip(frames.chunks_exact(image))
                    .zip(features.chunks_exact_mut(feature_len))
                {
                    for (l, g) in layers.iter().enumerate() {
                        let (w, b) = encoder::layer(l);
                        let (done, rest) = a.split_at_mut(offsets[l]);
                        let x = if l == 0 { x0 } else { &done[offsets[l - 1]..] };
                        let y = &mut rest[..g.out_image()];
                        let (w, b) = (&net[w.at(0)], &net[b.at(0)]);
                        forward(k, g, x, w, b, y, &mut share.cols, true);
                    }
                    feature.copy_from_slice(&a[offsets[top]..]);
                }
            });
        &self.features
    }

    pub(crate) fn features(&self) -> &[f32] {
        &self.features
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
        let (image, per, feature_len) = self.sizes(frames);
        assert_eq!(
            d_features.len(),
            self.features.len(),
            "encoder: feature gradients"
        );
        let chunk = self.chunk;
        let (k, layers, offsets, grad_len) = (self.k, &self.layers, &self.offsets, grad.len());
        self.shares
            .par_iter_mut()
            .zip(self.acts.par_chunks(chunk * per))
            .zip(frames.par_chunks(chunk * image))
            .zip(d_features.par_chunks(chunk * feature_len))
            .for_each(|(((share, acts), frames), d_features)| {
                let Share {
                    cols,
                    dy,
                    dx,
                    grad: part,
                } = share;
                part.clear();
                part.resize(grad_len, 0.0);
                for ((a, x0), d_feature) in acts
                    .chunks_exact(per)
                    .zip(frames.chunks_exact(image))
                    .zip(d_features.chunks_exact(feature_len))
                {
                    dy[..feature_len].copy_from_slice(d_feature);
                    for (l, g) in layers.iter().enumerate().rev() {
                        let y = &a[offsets[l]..offsets[l] + g.out_image()];
                        let d_out = &mut dy[..g.out_image()];
                        kernels::relu_backward(k, d_out, y);
                        let (w, b) = encoder::layer(l);
                        let [dw, db] = super::passes::split_mut(part, [w.at(0), b.at(0)]);
                        let x = if l == 0 {
                            x0
                        } else {
                            &a[offsets[l - 1]..offsets[l]]
                        };
                        let d_in = (l > 0).then(|| &mut dx[..g.image()]);
                        backward(k, g, x, &net[w.at(0)], d_out, d_in, dw, db, cols);
                        std::mem::swap(dy, dx);
                    }
                }
            });
        grad.fill(0.0);
        for share in &self.shares {
            for (g, p) in grad.iter_mut().zip(&share.grad) {
                *g += p;
            }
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

    /// [`forward`] over `n` images, one after another.
    fn forward_all(
        k: Kernels,
        g: &Geometry,
        x: &[f32],
        w: &[f32],
        b: &[f32],
        relu: bool,
    ) -> Vec<f32> {
        let n = x.len() / g.image();
        let (mut y, mut cols) = (vec![0.0; n * g.out_image()], vec![0.0; g.cols_buffer()]);
        for (xi, yi) in x
            .chunks_exact(g.image())
            .zip(y.chunks_exact_mut(g.out_image()))
        {
            forward(k, g, xi, w, b, yi, &mut cols, relu);
        }
        y
    }

    /// [`backward`] over `n` images: (dx, dw, db).
    fn backward_all(k: Kernels, g: &Geometry, x: &[f32], w: &[f32], dy: &[f32]) -> [Vec<f32>; 3] {
        let (mut dx, mut dw, mut db) = (vec![0.0; x.len()], vec![0.0; w.len()], vec![0.0; g.f]);
        let mut cols = vec![0.0; g.cols_buffer()];
        for ((xi, dyi), dxi) in x
            .chunks_exact(g.image())
            .zip(dy.chunks_exact(g.out_image()))
            .zip(dx.chunks_exact_mut(g.image()))
        {
            backward(k, g, xi, w, dyi, Some(dxi), &mut dw, &mut db, &mut cols);
        }
        [dx, dw, db]
    }

    /// On the encoder's own layer sizes, the passes compute what a convolution written out
    /// in f64 does, on every copy of the kernels this CPU runs: im2col in several blocks
    /// (the baseline's and AVX2's), and AVX-512's direct passes in tiles of 11, 8 and 7
    /// pixels (the last tile of a row moved back over the one before where they do not
    /// divide it).
    #[test]
    fn the_passes_match_a_convolution_in_f64() {
        for (h, c) in [
            (IMAGE_SIZE, ENCODER_CHANNELS),
            (31, CONV_FILTERS),
            (15, CONV_FILTERS),
        ] {
            let (n, f) = (2, CONV_FILTERS);
            let g = Geometry::new(h, c, f).unwrap();
            let x = uniform(n * g.image(), -1.0, 1.0, 6);
            let w = uniform(g.cols() * f, -1.0, 1.0, 7);
            let b = uniform(f, -1.0, 1.0, 8);
            let dy = uniform(n * g.out_image(), -1.0, 1.0, 9);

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
            for kernels in Kernels::here() {
                let y = forward_all(kernels, &g, &x, &w, &b, false);
                let y_relu = forward_all(kernels, &g, &x, &w, &b, true);
                let [dx, dw, db] = backward_all(kernels, &g, &x, &w, &dy);
                let close = |what: &str, got: &[f32], want: &[f64], terms: usize| {
                    // f32 sums of `terms` products of values within 1.
                    let tol = 1e-5 * terms as f64;
                    for (e, (g, w)) in got.iter().zip(want).enumerate() {
                        assert!(
                            (f64::from(*g) - w).abs() < tol,
                            "{h}x{h}x{c}, {}: {what}[{e}] {g} vs {w}",
                            kernels.isa().name()
                        );
                    }
                };
                close("y", &y, &want_y, cols);
                let want_relu: Vec<f64> = want_y.iter().map(|v| v.max(0.0)).collect();
                close("relu(y)", &y_relu, &want_relu, cols);
                close("dx", &dx, &want_dx, K * K * f);
                close("dw", &dw, &want_dw, n * o * o);
                close("db", &db, &want_db, n * o * o);
            }
        }
    }

    /// The backward pass against central differences of `sum(probe * conv(x, w, b))`, in
    /// f64 from f32 steps, on every copy of the kernels: a small geometry that only im2col
    /// takes, and one of 32 channels and 32 filters that the direct passes take whole.
    #[test]
    fn gradients_match_finite_differences() {
        for kernels in Kernels::here() {
            for (n, h, c, f) in [(3, 9, 2, 3), (2, 7, CONV_FILTERS, CONV_FILTERS)] {
                finite_differences(kernels, n, Geometry::new(h, c, f).unwrap());
            }
        }
    }

    fn finite_differences(k: Kernels, n: usize, g: Geometry) {
        let f = g.f;
        let x = uniform(n * g.image(), -1.0, 1.0, 2);
        let w = uniform(g.cols() * f, -1.0, 1.0, 3);
        let b = uniform(f, -1.0, 1.0, 4);
        let probe = uniform(n * g.out_image(), -1.0, 1.0, 5);
        let loss = |x: &[f32], w: &[f32], b: &[f32]| -> f64 {
            let y = forward_all(k, &g, x, w, b, false);
            y.iter().zip(&probe).map(|(y, p)| f64::from(y * p)).sum()
        };
        let [dx, dw, db] = backward_all(k, &g, &x, &w, &probe);
        let inputs = [x, w, b];
        for (which, grad) in [dx, dw, db].iter().enumerate() {
            for e in (0..grad.len()).step_by(7) {
                let bumped = |d: f32| {
                    let mut v = inputs.clone();
                    v[which][e] += d;
                    loss(&v[0], &v[1], &v[2])
                };
                let numeric = (bumped(1e-2) - bumped(-1e-2)) / 2e-2;
                let analytic = f64::from(grad[e]);
                assert!(
                    (numeric - analytic).abs() < 1e-3 * (1.0 + numeric.abs()),
                    "{g:?}, {}: input {which}, element {e}: {numeric} vs {analytic}",
                    k.isa().name()
                );
            }
        }
    }
}
