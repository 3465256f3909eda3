//! The layer passes of the networks' explicit forward and backward: buffers made once per
//! batch size, every parameter addressed in a network's flat buffer through its
//! [`params`](super::params) segments.

use fastrlap_onnx::nets::{ACTIONS, FEATURES, HIDDEN, PROJECTION, PROPRIO};

use rayon::prelude::*;

use super::adam::{AdamConfig, Moments};
use super::kernels::{self, Activation, Mat, NormCache};
use super::params::{CRITIC_IN, Mlp, NormedDense, critic, head, projection};
use crate::isa::Kernels;

/// `N` disjoint, increasing ranges of `buf`, mutably.
pub(crate) fn split_mut<const N: usize>(
    mut buf: &mut [f32],
    ranges: [std::ops::Range<usize>; N],
) -> [&mut [f32]; N] {
    let mut consumed = 0;
    ranges.map(|r| {
        assert!(r.start >= consumed, "split_mut: ranges overlap");
        let (_, rest) = std::mem::take(&mut buf).split_at_mut(r.start - consumed);
        let (part, rest) = rest.split_at_mut(r.len());
        buf = rest;
        consumed = r.end;
        part
    })
}

/// One Dense -> LayerNorm -> activation layer over `rows` rows: what its backward pass
/// keeps of the forward one, and the gradient at its pre-norm values.
pub(crate) struct NormedPass {
    pub(crate) k: Kernels,
    pub(crate) layer: NormedDense,
    pub(crate) act: Activation,
    pub(crate) z: Vec<f32>,
    pub(crate) xhat: Vec<f32>,
    pub(crate) inv: Vec<f32>,
    pub(crate) dz: Vec<f32>,
}

impl NormedPass {
    pub(crate) fn new(k: Kernels, layer: NormedDense, act: Activation, rows: usize) -> NormedPass {
        let h = rows * layer.b.len;
        NormedPass {
            k,
            layer,
            act,
            z: vec![0.0; h],
            xhat: vec![0.0; h],
            inv: vec![0.0; rows],
            dz: vec![0.0; h],
        }
    }

    /// `out = act(layer_norm(x w + b))`, `out` with row stride `out_rs`; `net` is the block
    /// the layer's segments index.
    pub(crate) fn forward(&mut self, net: &[f32], x: Mat, out: &mut [f32], out_rs: usize) {
        let l = self.layer;
        kernels::dense(x, &net[l.w.at(0)], &net[l.b.at(0)], &mut self.z, l.b.len);
        let cache = NormCache {
            xhat: &mut self.xhat,
            inv: &mut self.inv,
        };
        let (gain, bias) = (&net[l.gain.at(0)], &net[l.bias.at(0)]);
        kernels::norm_forward(self.k, &self.z, gain, bias, self.act, cache, out, out_rs);
    }

    /// From `dy` at the activation's output (row stride `dy_rs`) and the forward's output
    /// `y` (row stride `y_rs`) to `self.dz`, and the norm's gradients into `grad`.
    pub(crate) fn backward(
        &mut self,
        net: &[f32],
        dy: &[f32],
        dy_rs: usize,
        y: &[f32],
        y_rs: usize,
        grad: &mut [f32],
    ) {
        let l = self.layer;
        let [dgain, dbias] = split_mut(grad, [l.gain.at(0), l.bias.at(0)]);
        let (xhat, inv, gain) = (&self.xhat, &self.inv, &net[l.gain.at(0)]);
        kernels::norm_backward(
            self.k,
            dy,
            dy_rs,
            y,
            y_rs,
            xhat,
            inv,
            gain,
            self.act,
            &mut self.dz,
            dgain,
            dbias,
        );
    }

    /// The dense layer's gradients into `grad`, from its input `x` and `self.dz`.
    pub(crate) fn weight_grad(&self, x: Mat, grad: &mut [f32]) {
        let [dw, db] = split_mut(grad, [self.layer.w.at(0), self.layer.b.at(0)]);
        kernels::dense_weight_grad(self.k, x, &self.dz, dw, db);
    }
}

/// Buffers of one projection (features and proprioception, each Dense -> LayerNorm ->
/// tanh) over `rows` rows, and its output: a [rows, width] block whose first 100 columns
/// the projection writes (a critic's pass puts the action after them).
pub(crate) struct ProjectionPass {
    pub(crate) features: NormedPass,
    pub(crate) proprio: NormedPass,
    pub(crate) out: Vec<f32>,
    pub(crate) width: usize,
}

impl ProjectionPass {
    pub(crate) fn new(k: Kernels, rows: usize, width: usize) -> ProjectionPass {
        ProjectionPass {
            features: NormedPass::new(k, projection::FEATURES_LAYER, Activation::Tanh, rows),
            proprio: NormedPass::new(k, projection::PROPRIO_LAYER, Activation::Tanh, rows),
            out: vec![0.0; rows * width],
            width,
        }
    }

    pub(crate) fn rows(&self) -> usize {
        self.out.len() / self.width
    }

    /// `net` is the actor's or the critic's buffer (both start with their projection).
    pub(crate) fn forward(&mut self, net: &[f32], features: &[f32], proprio: &[f32]) {
        let (rows, width) = (self.rows(), self.width);
        let features = Mat::new(features, rows, FEATURES);
        self.features.forward(net, features, &mut self.out, width);
        let proprio = Mat::new(proprio, rows, PROPRIO);
        self.proprio
            .forward(net, proprio, &mut self.out[PROJECTION..], width);
    }

    /// Sets the columns after the projection (the action of a critic's input).
    pub(crate) fn set_action(&mut self, action: &[f32]) {
        for (row, a) in self
            .out
            .chunks_exact_mut(self.width)
            .zip(action.chunks_exact(ACTIONS))
        {
            row[2 * PROJECTION..].copy_from_slice(a);
        }
    }

    /// Gradients of the projection's parameters into `grad` (the network's gradient
    /// buffer) from `dy` [rows, 100] at its output, and the features' gradient into
    /// `d_features` [rows, 1568] where given (an encoder being trained).
    pub(crate) fn backward(
        &mut self,
        net: &[f32],
        features: &[f32],
        proprio: &[f32],
        dy: &[f32],
        grad: &mut [f32],
        d_features: Option<&mut [f32]>,
    ) {
        let (rows, width) = (self.rows(), self.width);
        let stride = 2 * PROJECTION;
        self.features
            .backward(net, dy, stride, &self.out, width, grad);
        self.features
            .weight_grad(Mat::new(features, rows, FEATURES), grad);
        if let Some(d_features) = d_features {
            let w = Mat::new(
                &net[projection::FEATURES_LAYER.w.at(0)],
                FEATURES,
                PROJECTION,
            );
            let dz = Mat::new(&self.features.dz, rows, PROJECTION);
            kernels::gemm(d_features, FEATURES, false, dz, w.t());
        }
        let (dy, y) = (&dy[PROJECTION..], &self.out[PROJECTION..]);
        self.proprio.backward(net, dy, stride, y, width, grad);
        self.proprio
            .weight_grad(Mat::new(proprio, rows, PROPRIO), grad);
    }
}

/// The buffers of an [`Mlp`] network (the actor, the value) over `rows` rows.
pub(crate) struct MlpPass {
    pub(crate) k: Kernels,
    pub(crate) mlp: Mlp,
    pub(crate) projection: ProjectionPass,
    pub(crate) h1: Vec<f32>,
    pub(crate) h2: Vec<f32>,
    /// [rows, out]; the actor's: mean, then the raw (unclamped) log-std.
    pub(crate) out: Vec<f32>,
    pub(crate) d_out: Vec<f32>,
    pub(crate) dh2: Vec<f32>,
    pub(crate) dh1: Vec<f32>,
    pub(crate) dx: Vec<f32>,
}

impl MlpPass {
    pub(crate) fn new(k: Kernels, mlp: Mlp, rows: usize) -> MlpPass {
        let h = rows * HIDDEN;
        MlpPass {
            k,
            mlp,
            projection: ProjectionPass::new(k, rows, 2 * PROJECTION),
            h1: vec![0.0; h],
            h2: vec![0.0; h],
            out: vec![0.0; rows * mlp.out],
            d_out: vec![0.0; rows * mlp.out],
            dh2: vec![0.0; h],
            dh1: vec![0.0; h],
            dx: vec![0.0; rows * 2 * PROJECTION],
        }
    }

    pub(crate) fn rows(&self) -> usize {
        self.out.len() / self.mlp.out
    }

    pub(crate) fn forward(&mut self, net: &[f32], features: &[f32], proprio: &[f32]) {
        let (rows, l) = (self.rows(), self.mlp);
        self.projection.forward(net, features, proprio);
        let x = Mat::new(&self.projection.out, rows, 2 * PROJECTION);
        kernels::dense(x, &net[l.w1.at(0)], &net[l.b1.at(0)], &mut self.h1, HIDDEN);
        kernels::relu(self.k, &mut self.h1);
        let h1 = Mat::new(&self.h1, rows, HIDDEN);
        kernels::dense(h1, &net[l.w2.at(0)], &net[l.b2.at(0)], &mut self.h2, HIDDEN);
        kernels::relu(self.k, &mut self.h2);
        let h2 = Mat::new(&self.h2, rows, HIDDEN);
        kernels::dense(h2, &net[l.w3.at(0)], &net[l.b3.at(0)], &mut self.out, l.out);
    }

    /// Gradients of every parameter into `grad` from `self.d_out`.
    pub(crate) fn backward(
        &mut self,
        net: &[f32],
        features: &[f32],
        proprio: &[f32],
        grad: &mut [f32],
    ) {
        let (rows, l) = (self.rows(), self.mlp);
        let [proj, dw1, db1, dw2, db2, dw3, db3] = split_mut(
            grad,
            [
                0..projection::LEN,
                l.w1.at(0),
                l.b1.at(0),
                l.w2.at(0),
                l.b2.at(0),
                l.w3.at(0),
                l.b3.at(0),
            ],
        );
        let h2 = Mat::new(&self.h2, rows, HIDDEN);
        kernels::dense_weight_grad(self.k, h2, &self.d_out, dw3, db3);
        let w3 = Mat::new(&net[l.w3.at(0)], HIDDEN, l.out);
        let d_out = Mat::new(&self.d_out, rows, l.out);
        kernels::gemm(&mut self.dh2, HIDDEN, false, d_out, w3.t());
        kernels::relu_backward(self.k, &mut self.dh2, &self.h2);
        let h1 = Mat::new(&self.h1, rows, HIDDEN);
        kernels::dense_weight_grad(self.k, h1, &self.dh2, dw2, db2);
        let w2 = Mat::new(&net[l.w2.at(0)], HIDDEN, HIDDEN);
        let dh2 = Mat::new(&self.dh2, rows, HIDDEN);
        kernels::gemm(&mut self.dh1, HIDDEN, false, dh2, w2.t());
        kernels::relu_backward(self.k, &mut self.dh1, &self.h1);
        let x = Mat::new(&self.projection.out, rows, 2 * PROJECTION);
        kernels::dense_weight_grad(self.k, x, &self.dh1, dw1, db1);
        let w1 = Mat::new(&net[l.w1.at(0)], 2 * PROJECTION, HIDDEN);
        let dh1 = Mat::new(&self.dh1, rows, HIDDEN);
        kernels::gemm(&mut self.dx, 2 * PROJECTION, false, dh1, w1.t());
        self.projection
            .backward(net, features, proprio, &self.dx, proj, None);
    }
}

/// One critic head's buffers over `rows` rows.
pub(crate) struct HeadPass {
    pub(crate) k: Kernels,
    pub(crate) layer1: NormedPass,
    pub(crate) a1: Vec<f32>,
    pub(crate) layer2: NormedPass,
    pub(crate) a2: Vec<f32>,
    pub(crate) q: Vec<f32>,
    pub(crate) dq: Vec<f32>,
    pub(crate) da2: Vec<f32>,
    pub(crate) da1: Vec<f32>,
    /// The gradient at the input: [rows, 100] at the projection (critic steps) or
    /// [rows, 2] at the action (actor steps).
    pub(crate) dx: Vec<f32>,
}

impl HeadPass {
    pub(crate) fn new(k: Kernels, rows: usize) -> HeadPass {
        let h = rows * HIDDEN;
        HeadPass {
            k,
            layer1: NormedPass::new(k, head::LAYER1, Activation::Relu, rows),
            a1: vec![0.0; h],
            layer2: NormedPass::new(k, head::LAYER2, Activation::Relu, rows),
            a2: vec![0.0; h],
            q: vec![0.0; rows],
            dq: vec![0.0; rows],
            da2: vec![0.0; h],
            da1: vec![0.0; h],
            dx: vec![0.0; rows * 2 * PROJECTION],
        }
    }

    /// Q of this head (`h`, its block of the critic) for the [rows, 102] inputs `x`.
    pub(crate) fn forward(&mut self, h: &[f32], x: &[f32]) {
        let rows = self.q.len();
        self.layer1
            .forward(h, Mat::new(x, rows, CRITIC_IN), &mut self.a1, HIDDEN);
        self.layer2
            .forward(h, Mat::new(&self.a1, rows, HIDDEN), &mut self.a2, HIDDEN);
        kernels::dense(
            Mat::new(&self.a2, rows, HIDDEN),
            &h[head::W3.at(0)],
            &h[head::B3.at(0)],
            &mut self.q,
            1,
        );
    }

    /// From `self.dq` back to the input columns `inputs` (into `self.dx`), and into the
    /// head's gradient block `grad`: every parameter's gradient with `weights`, else (the
    /// head held constant) only the layer norms' as a by-product.
    pub(crate) fn backward(
        &mut self,
        h: &[f32],
        x: &[f32],
        grad: &mut [f32],
        weights: bool,
        inputs: std::ops::Range<usize>,
    ) {
        let rows = self.q.len();
        kernels::outer(self.k, &mut self.da2, &self.dq, &h[head::W3.at(0)]);
        if weights {
            let [dw3, db3] = split_mut(grad, [head::W3.at(0), head::B3.at(0)]);
            let a2 = Mat::new(&self.a2, rows, HIDDEN);
            kernels::dense_weight_grad(self.k, a2, &self.dq, dw3, db3);
        }
        self.layer2
            .backward(h, &self.da2, HIDDEN, &self.a2, HIDDEN, grad);
        if weights {
            self.layer2
                .weight_grad(Mat::new(&self.a1, rows, HIDDEN), grad);
        }
        let w2 = Mat::new(&h[head::LAYER2.w.at(0)], HIDDEN, HIDDEN);
        let dz2 = Mat::new(&self.layer2.dz, rows, HIDDEN);
        kernels::gemm(&mut self.da1, HIDDEN, false, dz2, w2.t());
        self.layer1
            .backward(h, &self.da1, HIDDEN, &self.a1, HIDDEN, grad);
        if weights {
            self.layer1.weight_grad(Mat::new(x, rows, CRITIC_IN), grad);
        }
        // The input's gradient: dz1 times the rows `inputs` of w1, transposed.
        let w1 = &h[head::LAYER1.w.at(0)][inputs.start * HIDDEN..inputs.end * HIDDEN];
        let width = inputs.len();
        kernels::gemm(
            &mut self.dx[..rows * width],
            width,
            false,
            Mat::new(&self.layer1.dz, rows, HIDDEN),
            Mat::new(w1, width, HIDDEN).t(),
        );
    }
}

/// Q of the two target heads `i` and `j` of `target` for the inputs `x`, into `pair`'s
/// two passes, side by side.
pub(crate) fn target_pair(
    pair: &mut [HeadPass],
    target: &[f32],
    x: &[f32],
    (i, j): (usize, usize),
) {
    let block = |e: usize| critic::HEADS + e * head::LEN..critic::HEADS + (e + 1) * head::LEN;
    let (pi, pj) = pair.split_at_mut(1);
    rayon::join(
        || pi[0].forward(&target[block(i)], x),
        || pj[0].forward(&target[block(j)], x),
    );
}

/// A critic's buffers for one Adam step: its parameters, gradient and moments, and the
/// target it is blended into.
pub(crate) struct CriticStep<'a> {
    pub(crate) params: &'a mut [f32],
    pub(crate) grad: &'a mut [f32],
    pub(crate) opt: &'a mut Moments,
    pub(crate) target: &'a mut [f32],
}

/// The critic ensemble's regression onto `y`, from the inputs `input` holds (its
/// projection's forward pass done and the action set): each head's forward pass, squared
/// error, backward pass, Adam step and Polyak blend run as one task, the heads on all
/// cores; then the projection's backward pass (into `d_features` as well, where given) and
/// step. Returns the sums over heads and rows of the squared errors and of Q.
#[allow(clippy::too_many_arguments)]
pub(crate) fn regress_critic(
    k: Kernels,
    net: CriticStep,
    adam: &AdamConfig,
    tau: f32,
    input: &mut ProjectionPass,
    heads: &mut [HeadPass],
    d_input: &mut [f32],
    (features, proprio): (&[f32], &[f32]),
    y: &[f32],
    d_features: Option<&mut [f32]>,
) -> (f32, f32) {
    let rates = net.opt.next(adam);
    let scale = 2.0 / (heads.len() * y.len()) as f32;
    let (proj_p, heads_p) = net.params.split_at_mut(critic::HEADS);
    let (proj_g, heads_g) = net.grad.split_at_mut(critic::HEADS);
    let (proj_m, heads_m) = net.opt.m.split_at_mut(critic::HEADS);
    let (proj_v, heads_v) = net.opt.v.split_at_mut(critic::HEADS);
    let (proj_t, heads_t) = net.target.split_at_mut(critic::HEADS);
    let x = &input.out;
    let (squares, q_sum) = heads
        .par_iter_mut()
        .zip(heads_p.par_chunks_mut(head::LEN))
        .zip(heads_g.par_chunks_mut(head::LEN))
        .zip(heads_m.par_chunks_mut(head::LEN))
        .zip(heads_v.par_chunks_mut(head::LEN))
        .zip(heads_t.par_chunks_mut(head::LEN))
        .map(|(((((pass, p), g), m), v), t)| {
            pass.forward(p, x);
            let (mut squares, mut q_sum) = (0.0f32, 0.0f32);
            for ((dq, q), y) in pass.dq.iter_mut().zip(&pass.q).zip(y) {
                let diff = q - y;
                squares += diff * diff;
                q_sum += q;
                *dq = diff * scale;
            }
            pass.backward(p, x, g, true, 0..2 * PROJECTION);
            rates.step_and_blend(k, p, m, v, g, t, tau);
            (squares, q_sum)
        })
        .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
    d_input.fill(0.0);
    for pass in heads.iter() {
        kernels::add(k, d_input, &pass.dx);
    }
    input.backward(proj_p, features, proprio, d_input, proj_g, d_features);
    rates.step_and_blend(k, proj_p, proj_m, proj_v, proj_g, proj_t, tau);
    (squares, q_sum)
}
