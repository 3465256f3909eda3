//! Where each parameter lives in a network's one flat buffer. The critic keeps each head's
//! parameters together, so that a head's forward pass, backward pass and Adam step run as
//! one task on one core; checkpoints and the ONNX export see the tensors by name and
//! shape ([E, in, out] for the ensemble).

use std::ops::Range;

use fastrlap_onnx::nets::{ACTIONS, FEATURES, HIDDEN, PROJECTION, PROPRIO};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;

/// Critic heads (RLPD's ensemble, and the pre-training critic's).
pub const ENSEMBLE: usize = 10;
/// Width of a critic head's input: both projections and the action.
pub const CRITIC_IN: usize = 2 * PROJECTION + ACTIONS;
/// Width of the actor's output: mean and log-std of each action.
pub const ACTOR_OUT: usize = 2 * ACTIONS;

/// A run of values in a flat buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Seg {
    pub at: usize,
    pub len: usize,
}

impl Seg {
    const fn first(len: usize) -> Seg {
        Seg { at: 0, len }
    }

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

/// A dense layer followed by a layer norm: where its weight, bias, gain and norm bias lie.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NormedDense {
    pub w: Seg,
    pub b: Seg,
    pub gain: Seg,
    pub bias: Seg,
}

/// One input projection (image features and proprioception, each Dense -> LayerNorm ->
/// tanh), at the start of the actor's and of the critic's buffer.
pub mod projection {
    use super::*;
    pub const FEATURES_W: Seg = Seg::first(FEATURES * PROJECTION);
    pub const FEATURES_B: Seg = FEATURES_W.then(PROJECTION);
    pub const FEATURES_GAIN: Seg = FEATURES_B.then(PROJECTION);
    pub const FEATURES_BIAS: Seg = FEATURES_GAIN.then(PROJECTION);
    pub const PROPRIO_W: Seg = FEATURES_BIAS.then(PROPRIO * PROJECTION);
    pub const PROPRIO_B: Seg = PROPRIO_W.then(PROJECTION);
    pub const PROPRIO_GAIN: Seg = PROPRIO_B.then(PROJECTION);
    pub const PROPRIO_BIAS: Seg = PROPRIO_GAIN.then(PROJECTION);
    pub const LEN: usize = PROPRIO_BIAS.end();
    pub const FEATURES_LAYER: NormedDense = NormedDense {
        w: FEATURES_W,
        b: FEATURES_B,
        gain: FEATURES_GAIN,
        bias: FEATURES_BIAS,
    };
    pub const PROPRIO_LAYER: NormedDense = NormedDense {
        w: PROPRIO_W,
        b: PROPRIO_B,
        gain: PROPRIO_GAIN,
        bias: PROPRIO_BIAS,
    };
}

/// A network of a projection then 100 -> 256 (ReLU) -> 256 (ReLU) -> `out`: where its
/// layers lie after the projection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Mlp {
    pub w1: Seg,
    pub b1: Seg,
    pub w2: Seg,
    pub b2: Seg,
    pub w3: Seg,
    pub b3: Seg,
    pub out: usize,
}

impl Mlp {
    const fn new(out: usize) -> Mlp {
        let w1 = Seg {
            at: projection::LEN,
            len: 2 * PROJECTION * HIDDEN,
        };
        let b1 = w1.then(HIDDEN);
        let w2 = b1.then(HIDDEN * HIDDEN);
        let b2 = w2.then(HIDDEN);
        let w3 = b2.then(HIDDEN * out);
        let b3 = w3.then(out);
        Mlp {
            w1,
            b1,
            w2,
            b2,
            w3,
            b3,
            out,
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
    pub const MLP: Mlp = Mlp::new(ACTOR_OUT);
    pub const LEN: usize = MLP.values();
}

/// The state value V(s, g) of the encoder's pre-training: the actor's shape, one output.
pub mod value {
    use super::*;
    pub const MLP: Mlp = Mlp::new(1);
    pub const LEN: usize = MLP.values();
}

/// The conv encoder being pre-trained: per layer its weights [9 c, f] (rows ordered (dr,
/// dc, channel)) and its biases [f], layer after layer.
pub mod encoder {
    use super::*;
    use fastrlap_onnx::nets::{CONV_FILTERS, CONV_LAYERS, Conv, ENCODER_CHANNELS, EncoderWeights};

    /// Input channels of layer `l`.
    pub const fn channels(l: usize) -> usize {
        if l == 0 {
            ENCODER_CHANNELS
        } else {
            CONV_FILTERS
        }
    }

    /// Layer `l`'s weights and biases.
    pub const fn layer(l: usize) -> (Seg, Seg) {
        let mut w = Seg::first(Conv::KERNEL * Conv::KERNEL * channels(0) * CONV_FILTERS);
        let mut b = w.then(CONV_FILTERS);
        let mut i = 0;
        while i < l {
            w = b.then(Conv::KERNEL * Conv::KERNEL * channels(i + 1) * CONV_FILTERS);
            b = w.then(CONV_FILTERS);
            i += 1;
        }
        (w, b)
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
                c.inputs == channels(l) && c.outputs == CONV_FILTERS && c.b.len() == CONV_FILTERS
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
                let (c, f) = (channels(l), CONV_FILTERS);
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

/// One critic head, relative to the head's block: 102 -> 256 (LN, ReLU) -> 256 (LN, ReLU)
/// -> 1.
pub mod head {
    use super::*;
    pub const W1: Seg = Seg::first(CRITIC_IN * HIDDEN);
    pub const B1: Seg = W1.then(HIDDEN);
    pub const GAIN1: Seg = B1.then(HIDDEN);
    pub const BIAS1: Seg = GAIN1.then(HIDDEN);
    pub const W2: Seg = BIAS1.then(HIDDEN * HIDDEN);
    pub const B2: Seg = W2.then(HIDDEN);
    pub const GAIN2: Seg = B2.then(HIDDEN);
    pub const BIAS2: Seg = GAIN2.then(HIDDEN);
    pub const W3: Seg = BIAS2.then(HIDDEN);
    pub const B3: Seg = W3.then(1);
    pub const LEN: usize = B3.end();
    pub const LAYER1: NormedDense = NormedDense {
        w: W1,
        b: B1,
        gain: GAIN1,
        bias: BIAS1,
    };
    pub const LAYER2: NormedDense = NormedDense {
        w: W2,
        b: B2,
        gain: GAIN2,
        bias: BIAS2,
    };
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

fn projection_tensors(net: &str, out: &mut Vec<Named>) {
    use projection::*;
    let one = |name: &str, shape: Vec<usize>, seg: Seg, fill: Fill| Named {
        name: format!("{net}.projection.{name}"),
        shape,
        seg,
        base: 0,
        pieces: 1,
        stride: 0,
        fill,
    };
    out.extend([
        one(
            "features.w",
            vec![FEATURES, PROJECTION],
            FEATURES_W,
            Fill::Normal { fan_in: FEATURES },
        ),
        one("features.b", vec![PROJECTION], FEATURES_B, Fill::Zeros),
        one(
            "features_norm.gain",
            vec![PROJECTION],
            FEATURES_GAIN,
            Fill::Ones,
        ),
        one(
            "features_norm.bias",
            vec![PROJECTION],
            FEATURES_BIAS,
            Fill::Zeros,
        ),
        one(
            "proprio.w",
            vec![PROPRIO, PROJECTION],
            PROPRIO_W,
            Fill::Normal { fan_in: PROPRIO },
        ),
        one("proprio.b", vec![PROJECTION], PROPRIO_B, Fill::Zeros),
        one(
            "proprio_norm.gain",
            vec![PROJECTION],
            PROPRIO_GAIN,
            Fill::Ones,
        ),
        one(
            "proprio_norm.bias",
            vec![PROJECTION],
            PROPRIO_BIAS,
            Fill::Zeros,
        ),
    ]);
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
    use fastrlap_onnx::nets::{CONV_FILTERS, CONV_LAYERS, Conv};
    (0..CONV_LAYERS)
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
            let rows = Conv::KERNEL * Conv::KERNEL * encoder::channels(l);
            [
                one(format!("encoder.conv{l}.w"), vec![rows, CONV_FILTERS], w),
                one(format!("encoder.conv{l}.b"), vec![CONV_FILTERS], b),
            ]
        })
        .collect()
}

fn mlp_tensors(net: &str, mlp: Mlp) -> Vec<Named> {
    let mut out = Vec::new();
    projection_tensors(net, &mut out);
    let one = |name: &str, shape: Vec<usize>, seg: Seg, fill: Fill| Named {
        name: format!("{net}.{name}"),
        shape,
        seg,
        base: 0,
        pieces: 1,
        stride: 0,
        fill,
    };
    let input = 2 * PROJECTION;
    out.extend([
        one(
            "hidden1.w",
            vec![input, HIDDEN],
            mlp.w1,
            Fill::Normal { fan_in: input },
        ),
        one("hidden1.b", vec![HIDDEN], mlp.b1, Fill::Zeros),
        one(
            "hidden2.w",
            vec![HIDDEN, HIDDEN],
            mlp.w2,
            Fill::Normal { fan_in: HIDDEN },
        ),
        one("hidden2.b", vec![HIDDEN], mlp.b2, Fill::Zeros),
        one(
            "head.w",
            vec![HIDDEN, mlp.out],
            mlp.w3,
            Fill::Normal { fan_in: HIDDEN },
        ),
        one("head.b", vec![mlp.out], mlp.b3, Fill::Zeros),
    ]);
    out
}

/// The critic's tensors in the order they are created.
pub fn critic_tensors() -> Vec<Named> {
    let mut out = Vec::new();
    projection_tensors("critic", &mut out);
    let heads = |name: &str, inner: [usize; 2], seg: Seg, fill: Fill| Named {
        name: format!("critic.{name}"),
        shape: vec![ENSEMBLE, inner[0], inner[1]],
        seg,
        base: critic::HEADS,
        pieces: ENSEMBLE,
        stride: head::LEN,
        fill,
    };
    use head::*;
    out.extend([
        heads(
            "hidden1.w",
            [CRITIC_IN, HIDDEN],
            W1,
            Fill::Normal { fan_in: CRITIC_IN },
        ),
        heads("hidden1.b", [1, HIDDEN], B1, Fill::Zeros),
        heads("norm1.gain", [1, HIDDEN], GAIN1, Fill::Ones),
        heads("norm1.bias", [1, HIDDEN], BIAS1, Fill::Zeros),
        heads(
            "hidden2.w",
            [HIDDEN, HIDDEN],
            W2,
            Fill::Normal { fan_in: HIDDEN },
        ),
        heads("hidden2.b", [1, HIDDEN], B2, Fill::Zeros),
        heads("norm2.gain", [1, HIDDEN], GAIN2, Fill::Ones),
        heads("norm2.bias", [1, HIDDEN], BIAS2, Fill::Zeros),
        heads("head.w", [HIDDEN, 1], W3, Fill::Normal { fan_in: HIDDEN }),
        heads("head.b", [1, 1], B3, Fill::Zeros),
    ]);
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
        assert_eq!(buf[critic::HEADS + head::LEN], (CRITIC_IN * HIDDEN) as f32);
    }
}
