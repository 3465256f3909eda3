//! Where each parameter lives in a network's one flat buffer, laid out from the networks'
//! shapes (`fastrlap_onnx::arch`). The critic keeps each head's parameters together, so that
//! a head's forward pass, backward pass and Adam step run as one task on one core;
//! checkpoints and the ONNX export see the tensors by name and shape ([E, in, out] for the
//! ensemble).

use std::ops::Range;

use fastrlap_onnx::arch::{self, Activation, CRITIC_HEAD, Layer, PROJECTIONS};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;

/// Critic heads (RLPD's ensemble, and the pre-training critic's).
pub const ENSEMBLE: usize = 10;
/// Width of a critic head's input: both projections and the action.
pub const CRITIC_IN: usize = CRITIC_HEAD[0].inputs;
/// Width of the actor's output: mean and log-std of each action.
pub const ACTOR_OUT: usize = arch::ACTOR[2].outputs;

/// Whether layer `l` is `inputs` -> `outputs`, with a norm or not, then `activation`.
const fn is(l: Layer, inputs: usize, outputs: usize, norm: bool, activation: Activation) -> bool {
    l.inputs == inputs
        && l.outputs == outputs
        && l.norm.is_some() == norm
        && l.activation as u8 == activation as u8
}

// The passes are written for these layers: a network changed in `arch` that they do not
// follow fails to build here rather than giving wrong gradients.
const _: () = {
    use Activation::{Identity, Relu, Tanh};
    use fastrlap_onnx::nets::{ACTIONS, FEATURES, HIDDEN, PROJECTION, PROPRIO};
    assert!(is(PROJECTIONS[0], FEATURES, PROJECTION, true, Tanh));
    assert!(is(PROJECTIONS[1], PROPRIO, PROJECTION, true, Tanh));
    let mut i = 0;
    while i < 2 {
        let (net, out) = [(arch::ACTOR, 2 * ACTIONS), (arch::VALUE, 1)][i];
        assert!(is(net[0], 2 * PROJECTION, HIDDEN, false, Relu));
        assert!(is(net[1], HIDDEN, HIDDEN, false, Relu));
        assert!(is(net[2], HIDDEN, out, false, Identity));
        i += 1;
    }
    assert!(is(
        CRITIC_HEAD[0],
        2 * PROJECTION + ACTIONS,
        HIDDEN,
        true,
        Relu
    ));
    assert!(is(CRITIC_HEAD[1], HIDDEN, HIDDEN, true, Relu));
    assert!(is(CRITIC_HEAD[2], HIDDEN, 1, false, Identity));
};

/// A run of values in a flat buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Seg {
    pub at: usize,
    pub len: usize,
}

impl Seg {
    /// The segment of `len` right after this one.
    const fn then(self, len: usize) -> Seg {
        Seg {
            at: self.at + self.len,
            len,
        }
    }

    const fn end(self) -> usize {
        self.at + self.len
    }

    /// This segment inside a block that starts at `base`.
    pub const fn at(self, base: usize) -> Range<usize> {
        base + self.at..base + self.at + self.len
    }
}

/// A dense layer (and its layer norm, if it has one): where its weight, bias, gain and norm
/// bias lie; the norm's are empty without one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NormedDense {
    pub w: Seg,
    pub b: Seg,
    pub gain: Seg,
    pub bias: Seg,
}

impl NormedDense {
    /// Layer `l`'s tensors one after another from `at`.
    const fn after(at: usize, l: Layer) -> NormedDense {
        let norm = if l.norm.is_some() { l.outputs } else { 0 };
        let w = Seg {
            at,
            len: l.weights(),
        };
        let b = w.then(l.outputs);
        let gain = b.then(norm);
        let bias = gain.then(norm);
        NormedDense { w, b, gain, bias }
    }

    const fn end(&self) -> usize {
        self.bias.end()
    }

    /// `layers` one after another from `at`.
    const fn stack<const N: usize>(at: usize, layers: [Layer; N]) -> [NormedDense; N] {
        let empty = Seg { at: 0, len: 0 };
        let mut out = [NormedDense {
            w: empty,
            b: empty,
            gain: empty,
            bias: empty,
        }; N];
        let (mut at, mut i) = (at, 0);
        while i < N {
            out[i] = NormedDense::after(at, layers[i]);
            at = out[i].end();
            i += 1;
        }
        out
    }
}

/// The input projections (image features and proprioception, each Dense -> LayerNorm ->
/// tanh), at the start of the actor's, the value's and the critic's buffer.
pub mod projection {
    use super::*;
    pub const LAYERS: [NormedDense; 2] = NormedDense::stack(0, PROJECTIONS);
    pub const FEATURES_LAYER: NormedDense = LAYERS[0];
    pub const PROPRIO_LAYER: NormedDense = LAYERS[1];
    pub const LEN: usize = PROPRIO_LAYER.end();
}

/// A network of the projections, then two hidden ReLU layers and a head of `out`
/// (`arch::ACTOR`, `arch::VALUE`): where its layers lie after the projections.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Mlp {
    pub layers: [Layer; 3],
    pub segs: [NormedDense; 3],
    pub w1: Seg,
    pub b1: Seg,
    pub w2: Seg,
    pub b2: Seg,
    pub w3: Seg,
    pub b3: Seg,
    pub out: usize,
}

impl Mlp {
    const fn new(layers: [Layer; 3]) -> Mlp {
        let segs = NormedDense::stack(projection::LEN, layers);
        let [l1, l2, l3] = segs;
        Mlp {
            layers,
            segs,
            w1: l1.w,
            b1: l1.b,
            w2: l2.w,
            b2: l2.b,
            w3: l3.w,
            b3: l3.b,
            out: layers[2].outputs,
        }
    }

    /// Values of the whole network's buffer.
    pub const fn values(&self) -> usize {
        self.b3.end()
    }
}

/// The actor: mean and log-std of each action.
pub mod actor {
    use super::*;
    pub const MLP: Mlp = Mlp::new(arch::ACTOR);
    pub const LEN: usize = MLP.values();
}

/// The state value V(s, g) of the encoder's pre-training: the actor's shape, one output.
pub mod value {
    use super::*;
    pub const MLP: Mlp = Mlp::new(arch::VALUE);
    pub const LEN: usize = MLP.values();
}

/// The conv encoder being pre-trained (`arch::ENCODER`): per layer its weights [9 c, f]
/// (rows ordered (dr, dc, channel)) and its biases [f], layer after layer.
pub mod encoder {
    use super::*;
    use fastrlap_onnx::arch::ENCODER;
    use fastrlap_onnx::nets::{CONV_LAYERS, Conv, EncoderWeights};

    /// Layer `l`'s weights and biases.
    pub const fn layer(l: usize) -> (Seg, Seg) {
        let (mut at, mut i) = (0, 0);
        loop {
            let layer = ENCODER[i];
            let w = Seg {
                at,
                len: Conv::KERNEL * Conv::KERNEL * layer.inputs * layer.outputs,
            };
            let b = w.then(layer.outputs);
            if i == l {
                return (w, b);
            }
            (at, i) = (b.end(), i + 1);
        }
    }

    pub const LEN: usize = layer(CONV_LAYERS - 1).1.end();

    /// Index of weight (filter `o`, input `i`, row `dr`, column `dc`) in a layer of `c`
    /// inputs and `f` filters: in the exported form ([f][c][3][3]) and here.
    fn indices(c: usize, f: usize, o: usize, i: usize, dr: usize, dc: usize) -> (usize, usize) {
        const K: usize = Conv::KERNEL;
        (
            ((o * c + i) * K + dr) * K + dc,
            ((dr * K + dc) * c + i) * f + o,
        )
    }

    /// The buffer of the exported weights; `None` unless they have this architecture.
    pub fn from_weights(weights: &EncoderWeights) -> Option<Vec<f32>> {
        let fits = weights.convs.len() == CONV_LAYERS
            && weights.convs.iter().enumerate().all(|(l, c)| {
                c.inputs == ENCODER[l].inputs
                    && c.outputs == ENCODER[l].outputs
                    && c.b.len() == c.outputs
            });
        if !fits {
            return None;
        }
        let mut buf = vec![0.0f32; LEN];
        for (l, conv) in weights.convs.iter().enumerate() {
            let (w, b) = layer(l);
            let dst = &mut buf[w.at(0)];
            let (c, f) = (conv.inputs, conv.outputs);
            for o in 0..f {
                for i in 0..c {
                    for dr in 0..Conv::KERNEL {
                        for dc in 0..Conv::KERNEL {
                            let (from, to) = indices(c, f, o, i, dr, dc);
                            dst[to] = conv.w[from];
                        }
                    }
                }
            }
            buf[b.at(0)].copy_from_slice(&conv.b);
        }
        Some(buf)
    }

    /// The exported form of `buf`.
    pub fn to_weights(buf: &[f32]) -> EncoderWeights {
        let convs = (0..CONV_LAYERS)
            .map(|l| {
                let (w, b) = layer(l);
                let src = &buf[w.at(0)];
                let (c, f) = (ENCODER[l].inputs, ENCODER[l].outputs);
                let mut out = vec![0.0f32; w.len];
                for o in 0..f {
                    for i in 0..c {
                        for dr in 0..Conv::KERNEL {
                            for dc in 0..Conv::KERNEL {
                                let (to, from) = indices(c, f, o, i, dr, dc);
                                out[to] = src[from];
                            }
                        }
                    }
                }
                Conv {
                    inputs: c,
                    outputs: f,
                    w: out,
                    b: buf[b.at(0)].to_vec(),
                }
            })
            .collect();
        EncoderWeights { convs }
    }
}

/// One critic head (`arch::CRITIC_HEAD`), relative to the head's block.
pub mod head {
    use super::*;
    pub const LAYERS: [NormedDense; 3] = NormedDense::stack(0, CRITIC_HEAD);
    pub const LAYER1: NormedDense = LAYERS[0];
    pub const LAYER2: NormedDense = LAYERS[1];
    pub const W3: Seg = LAYERS[2].w;
    pub const B3: Seg = LAYERS[2].b;
    pub const LEN: usize = LAYERS[2].end();
}

/// The critic's buffer: its projection, then the heads one after another.
pub mod critic {
    use super::*;
    pub const HEADS: usize = projection::LEN;
    pub const LEN: usize = HEADS + ENSEMBLE * head::LEN;
}

/// How a tensor is initialised (as flax does: LeCun-normal kernels, zero biases, unit
/// gains).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Fill {
    /// Normal with std 1/sqrt(fan_in).
    Normal {
        fan_in: usize,
    },
    Zeros,
    Ones,
}

/// A named tensor of a network: its shape as candle keeps it, and where its values are.
#[derive(Debug, Clone)]
pub struct Named {
    pub name: String,
    pub shape: Vec<usize>,
    /// One piece per head (block `k` at `base + k * stride`), or a single piece.
    seg: Seg,
    base: usize,
    pieces: usize,
    stride: usize,
    fill: Fill,
}

impl Named {
    pub fn count(&self) -> usize {
        self.seg.len * self.pieces
    }

    /// The tensor's values, row-major, from `buf`.
    pub fn gather(&self, buf: &[f32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.count());
        for k in 0..self.pieces {
            out.extend_from_slice(&buf[self.seg.at(self.base + k * self.stride)]);
        }
        out
    }

    /// Writes the tensor's row-major `values` into `buf`.
    pub fn scatter(&self, buf: &mut [f32], values: &[f32]) {
        assert_eq!(values.len(), self.count(), "{}: wrong length", self.name);
        for (k, piece) in values.chunks_exact(self.seg.len).enumerate() {
            buf[self.seg.at(self.base + k * self.stride)].copy_from_slice(piece);
        }
    }
}

/// Where a layer's tensors are repeated: once, or once per critic head.
#[derive(Debug, Clone, Copy)]
enum Repeat {
    Once,
    PerHead,
}

/// The tensors of `layers` (laid out at `segs`) in the order they are created: per layer its
/// weight, bias and (if it has one) its norm's gain and bias, named `PREFIX.LAYER.w` and so
/// on.
fn layer_tensors(
    prefix: &str,
    layers: &[Layer],
    segs: &[NormedDense],
    repeat: Repeat,
    out: &mut Vec<Named>,
) {
    let (base, pieces, stride) = match repeat {
        Repeat::Once => (0, 1, 0),
        Repeat::PerHead => (critic::HEADS, ENSEMBLE, head::LEN),
    };
    // A vector is a row of its head's block in the ensemble: [E, 1, n].
    let shape = |dims: &[usize]| match (repeat, dims) {
        (Repeat::Once, _) => dims.to_vec(),
        (Repeat::PerHead, &[n]) => vec![ENSEMBLE, 1, n],
        (Repeat::PerHead, _) => [&[ENSEMBLE], dims].concat(),
    };
    let one = |name: String, dims: &[usize], seg: Seg, fill: Fill| Named {
        name: format!("{prefix}.{name}"),
        shape: shape(dims),
        seg,
        base,
        pieces,
        stride,
        fill,
    };
    for (l, at) in layers.iter().zip(segs) {
        let (name, n) = (l.name, l.outputs);
        out.push(one(
            format!("{name}.w"),
            &[l.inputs, n],
            at.w,
            Fill::Normal { fan_in: l.inputs },
        ));
        out.push(one(format!("{name}.b"), &[n], at.b, Fill::Zeros));
        if let Some(norm) = l.norm {
            out.push(one(format!("{norm}.gain"), &[n], at.gain, Fill::Ones));
            out.push(one(format!("{norm}.bias"), &[n], at.bias, Fill::Zeros));
        }
    }
}

/// The actor's tensors in the order they are created (and drawn at initialisation).
pub fn actor_tensors() -> Vec<Named> {
    mlp_tensors("actor", actor::MLP)
}

/// The pre-training value's tensors in the order they are created.
pub fn value_tensors() -> Vec<Named> {
    mlp_tensors("value", value::MLP)
}

/// The encoder's tensors, `encoder.conv<l>.w` and `.b`.
pub fn encoder_tensors() -> Vec<Named> {
    use fastrlap_onnx::arch::ENCODER;
    use fastrlap_onnx::nets::Conv;
    (0..ENCODER.len())
        .flat_map(|l| {
            let (w, b) = encoder::layer(l);
            let one = |name: String, shape: Vec<usize>, seg: Seg| Named {
                name,
                shape,
                seg,
                base: 0,
                pieces: 1,
                stride: 0,
                // Drawn by the exported encoder's own initialisation, not here.
                fill: Fill::Zeros,
            };
            let (rows, f) = (
                Conv::KERNEL * Conv::KERNEL * ENCODER[l].inputs,
                ENCODER[l].outputs,
            );
            [
                one(format!("encoder.conv{l}.w"), vec![rows, f], w),
                one(format!("encoder.conv{l}.b"), vec![f], b),
            ]
        })
        .collect()
}

fn mlp_tensors(net: &str, mlp: Mlp) -> Vec<Named> {
    let mut out = Vec::new();
    let projection = format!("{net}.projection");
    layer_tensors(
        &projection,
        &PROJECTIONS,
        &projection::LAYERS,
        Repeat::Once,
        &mut out,
    );
    layer_tensors(net, &mlp.layers, &mlp.segs, Repeat::Once, &mut out);
    out
}

/// The critic's tensors in the order they are created.
pub fn critic_tensors() -> Vec<Named> {
    let mut out = Vec::new();
    layer_tensors(
        "critic.projection",
        &PROJECTIONS,
        &projection::LAYERS,
        Repeat::Once,
        &mut out,
    );
    layer_tensors(
        "critic",
        &CRITIC_HEAD,
        &head::LAYERS,
        Repeat::PerHead,
        &mut out,
    );
    out
}

/// Seeded initial parameters of the actor and the critic, drawn tensor by tensor in
/// creation order from one generator.
pub fn initial(seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let actor = draw(&mut rng, &actor_tensors(), actor::LEN);
    let critic = draw(&mut rng, &critic_tensors(), critic::LEN);
    (actor, critic)
}

/// A buffer of `len` with `tensors` initialised in order from `rng`.
pub fn draw(rng: &mut Xoshiro256PlusPlus, tensors: &[Named], len: usize) -> Vec<f32> {
    let mut buf = vec![0.0f32; len];
    for t in tensors {
        let values: Vec<f32> = match t.fill {
            Fill::Normal { fan_in } => {
                let n = Normal::new(0.0f32, 1.0 / (fan_in as f32).sqrt()).expect("finite std");
                (0..t.count()).map(|_| n.sample(rng)).collect()
            }
            Fill::Zeros => vec![0.0; t.count()],
            Fill::Ones => vec![1.0; t.count()],
        };
        t.scatter(&mut buf, &values);
    }
    buf
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every value of a buffer belongs to exactly one named tensor.
    #[test]
    fn the_named_tensors_tile_each_buffer() {
        for (tensors, len) in [
            (actor_tensors(), actor::LEN),
            (critic_tensors(), critic::LEN),
            (value_tensors(), value::LEN),
            (encoder_tensors(), encoder::LEN),
        ] {
            let mut owner = vec![0u8; len];
            for t in &tensors {
                assert_eq!(t.shape.iter().product::<usize>(), t.count(), "{}", t.name);
                for k in 0..t.pieces {
                    for i in t.seg.at(t.base + k * t.stride) {
                        owner[i] += 1;
                    }
                }
            }
            assert!(owner.iter().all(|&o| o == 1));
        }
    }

    /// The exported encoder's weights come back as they went in.
    #[test]
    fn encoder_weights_round_trip() {
        let weights = fastrlap_onnx::nets::EncoderWeights::random(3);
        let buf = encoder::from_weights(&weights).unwrap();
        assert_eq!(encoder::to_weights(&buf), weights);
        let mut fewer = weights.clone();
        fewer.convs.pop();
        assert!(encoder::from_weights(&fewer).is_none());
    }

    #[test]
    fn gather_inverts_scatter() {
        let t = &critic_tensors()[8];
        assert_eq!(t.name, "critic.hidden1.w");
        let values: Vec<f32> = (0..t.count()).map(|i| i as f32).collect();
        let mut buf = vec![0.0; critic::LEN];
        t.scatter(&mut buf, &values);
        assert_eq!(t.gather(&buf), values);
        assert_eq!(buf[critic::HEADS + head::LEN], head::LAYER1.w.len as f32);
    }
}
