//! The networks' shapes, written once: each layer's name, widths, layer norm and activation.
//! The ONNX writer and the reference forward passes build from these, and the trainer lays
//! out its parameter buffers, names its checkpoint tensors, counts its FLOPs and composes its
//! test oracles from them, so that a layer changed here changes everywhere.

use crate::nets::{
    ACTIONS, CONV_FILTERS, CONV_LAYERS, CONV_OUT, Conv, ENCODER_CHANNELS, FEATURES, HIDDEN,
    IMAGE_SIZE, PROJECTION, PROPRIO,
};

/// What follows a layer (after its layer norm, where it has one).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Identity,
    Relu,
    Tanh,
}

/// A dense layer `x @ w + b` ([inputs, outputs]), optionally followed by a layer norm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layer {
    /// Its tensors are `NAME.w` and `NAME.b`.
    pub name: &'static str,
    pub inputs: usize,
    pub outputs: usize,
    /// The layer norm's name (tensors `NORM.gain`, `NORM.bias`), if it has one.
    pub norm: Option<&'static str>,
    pub activation: Activation,
}

impl Layer {
    const fn dense(name: &'static str, inputs: usize, outputs: usize, act: Activation) -> Layer {
        Layer {
            name,
            inputs,
            outputs,
            norm: None,
            activation: act,
        }
    }

    const fn normed(self, norm: &'static str) -> Layer {
        Layer {
            norm: Some(norm),
            ..self
        }
    }

    pub const fn weights(&self) -> usize {
        self.inputs * self.outputs
    }
}

/// The two input projections of the actor, the critic and the value, each Dense ->
/// LayerNorm -> tanh, concatenated: image features first, then proprioception.
pub const PROJECTIONS: [Layer; 2] = [
    Layer::dense("features", FEATURES, PROJECTION, Activation::Tanh).normed("features_norm"),
    Layer::dense("proprio", PROPRIO, PROJECTION, Activation::Tanh).normed("proprio_norm"),
];
/// Width of the projections' concatenation.
pub const PROJECTED: usize = PROJECTIONS[0].outputs + PROJECTIONS[1].outputs;

/// After the projections: two hidden ReLU layers and a linear head of `out`.
const fn trunk(out: usize) -> [Layer; 3] {
    [
        Layer::dense("hidden1", PROJECTED, HIDDEN, Activation::Relu),
        Layer::dense("hidden2", HIDDEN, HIDDEN, Activation::Relu),
        Layer::dense("head", HIDDEN, out, Activation::Identity),
    ]
}

/// The actor after its projections: the mean and the (clipped) log-std of each action.
pub const ACTOR: [Layer; 3] = trunk(2 * ACTIONS);
/// The pre-training's state value V(s, g) after its projections.
pub const VALUE: [Layer; 3] = trunk(1);
/// One head of the critic ensemble: the projections and the action in, Q out; its hidden
/// layers are layer-normed (RLPD's critic).
pub const CRITIC_HEAD: [Layer; 3] = [
    Layer::dense("hidden1", PROJECTED + ACTIONS, HIDDEN, Activation::Relu).normed("norm1"),
    Layer::dense("hidden2", HIDDEN, HIDDEN, Activation::Relu).normed("norm2"),
    Layer::dense("head", HIDDEN, 1, Activation::Identity),
];

/// A conv layer of the encoder: 3x3, stride 2, VALID, then ReLU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvLayer {
    pub inputs: usize,
    pub outputs: usize,
    /// Side of its input and of its output.
    pub side: usize,
    pub out_side: usize,
}

/// The conv encoder: the stacked frames in, 32 filters a layer, flattened out.
pub const ENCODER: [ConvLayer; CONV_LAYERS] = {
    let mut layers = [ConvLayer {
        inputs: 0,
        outputs: 0,
        side: 0,
        out_side: 0,
    }; CONV_LAYERS];
    let (mut inputs, mut side) = (ENCODER_CHANNELS, IMAGE_SIZE);
    let mut l = 0;
    while l < CONV_LAYERS {
        let out_side = (side - Conv::KERNEL) / Conv::STRIDE + 1;
        layers[l] = ConvLayer {
            inputs,
            outputs: CONV_FILTERS,
            side,
            out_side,
        };
        (inputs, side) = (CONV_FILTERS, out_side);
        l += 1;
    }
    layers
};

const _: () = {
    let last = ENCODER[CONV_LAYERS - 1];
    assert!(last.out_side == CONV_OUT, "the encoder's last side");
    assert!(
        last.outputs * last.out_side * last.out_side == FEATURES,
        "the encoder's output is the projections' features"
    );
    assert!(PROJECTIONS[0].inputs == FEATURES && PROJECTIONS[1].inputs == PROPRIO);
    assert!(ACTOR[2].outputs == 2 * ACTIONS);
};
