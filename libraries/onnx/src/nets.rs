//! The two networks that run on the car, as plain weights: the conv encoder and the actor.
//! Each exports to ONNX and has a straightforward reference forward pass, so that an exported
//! model can be checked against what it is meant to compute.

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::arch::{self, Activation, Layer, PROJECTIONS};
use crate::graph::{Dim, GraphBuilder, Metadata};

/// Frames stacked per observation (oldest first).
pub const FRAME_STACK: usize = 3;
/// Image width and height.
pub const IMAGE_SIZE: usize = 128;
/// Encoder input channels: three RGB frames.
pub const ENCODER_CHANNELS: usize = 3 * FRAME_STACK;
/// Filters of every conv layer.
pub const CONV_FILTERS: usize = 32;
/// Conv layers of the encoder.
pub const CONV_LAYERS: usize = 4;
/// Side of the last conv layer's output: 128 -> 63 -> 31 -> 15 -> 7.
pub const CONV_OUT: usize = 7;
/// Encoder output.
pub const FEATURES: usize = CONV_OUT * CONV_OUT * CONV_FILTERS;
/// Proprioception: acceleration 3, velocity 3, angular velocity 3, goal 3, previous action 2.
pub const PROPRIO: usize = 14;
/// Actions: throttle, steering.
pub const ACTIONS: usize = 2;
/// Width of each input projection (features, proprio).
pub const PROJECTION: usize = 50;
/// Width of the hidden layers.
pub const HIDDEN: usize = 256;
/// Range of the actor's log standard deviation.
pub const LOG_STD_MIN: f32 = -20.0;
pub const LOG_STD_MAX: f32 = 2.0;
/// LayerNorm epsilon (as in the authors' release).
pub const LN_EPSILON: f32 = 1e-6;

/// Input and output names of the models (the contract with the services).
pub mod names {
    pub const FRAMES: &str = "frames";
    pub const FEATURES: &str = "features";
    pub const PROPRIO: &str = "proprio";
    pub const MEAN: &str = "mean";
    pub const LOG_STD: &str = "log_std";
}

/// Metadata keys written into every model.
pub mod meta {
    /// `encoder` or `actor`.
    pub const KIND: &str = "fastrlap.kind";
    /// A decimal version number.
    pub const VERSION: &str = "fastrlap.version";
}

/// `x @ w + b`, `w` row-major [inputs, outputs].
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    pub inputs: usize,
    pub outputs: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

impl Dense {
    /// LeCun-normal weights (std 1/sqrt(inputs)), zero bias.
    pub fn random(inputs: usize, outputs: usize, rng: &mut Xoshiro256PlusPlus) -> Dense {
        let normal = Normal::new(0.0, 1.0 / (inputs as f32).sqrt()).expect("finite std");
        Dense {
            inputs,
            outputs,
            w: (0..inputs * outputs).map(|_| normal.sample(rng)).collect(),
            b: vec![0.0; outputs],
        }
    }

    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        assert_eq!(x.len(), self.inputs);
        let mut y = self.b.clone();
        for (i, xi) in x.iter().enumerate() {
            let row = &self.w[i * self.outputs..(i + 1) * self.outputs];
            for (yj, wij) in y.iter_mut().zip(row) {
                *yj += xi * wij;
            }
        }
        y
    }
}

/// Layer normalisation with gain and bias.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerNorm {
    pub gain: Vec<f32>,
    pub bias: Vec<f32>,
}

impl LayerNorm {
    pub fn identity(n: usize) -> LayerNorm {
        LayerNorm {
            gain: vec![1.0; n],
            bias: vec![0.0; n],
        }
    }

    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let n = x.len() as f32;
        let mean = x.iter().sum::<f32>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        let inv = 1.0 / (var + LN_EPSILON).sqrt();
        x.iter()
            .zip(self.gain.iter().zip(&self.bias))
            .map(|(v, (g, b))| (v - mean) * inv * g + b)
            .collect()
    }
}

/// A 3x3, stride-2, VALID convolution; weights [out][in][3][3].
#[derive(Debug, Clone, PartialEq)]
pub struct Conv {
    pub inputs: usize,
    pub outputs: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

impl Conv {
    pub const KERNEL: usize = 3;
    pub const STRIDE: usize = 2;

    pub fn random(inputs: usize, outputs: usize, rng: &mut Xoshiro256PlusPlus) -> Conv {
        let fan_in = inputs * Self::KERNEL * Self::KERNEL;
        let normal = Normal::new(0.0, 1.0 / (fan_in as f32).sqrt()).expect("finite std");
        Conv {
            inputs,
            outputs,
            w: (0..outputs * fan_in).map(|_| normal.sample(rng)).collect(),
            b: vec![0.0; outputs],
        }
    }

    /// Output side for an input side.
    pub fn out_size(size: usize) -> usize {
        (size - Self::KERNEL) / Self::STRIDE + 1
    }

    /// CHW in, CHW out, with ReLU.
    pub fn forward_relu(&self, x: &[f32], size: usize) -> Vec<f32> {
        let out = Self::out_size(size);
        let k = Self::KERNEL;
        let mut y = vec![0.0; self.outputs * out * out];
        for o in 0..self.outputs {
            for r in 0..out {
                for c in 0..out {
                    let mut acc = self.b[o];
                    for i in 0..self.inputs {
                        for dr in 0..k {
                            for dc in 0..k {
                                let xv = x[(i * size + r * Self::STRIDE + dr) * size
                                    + c * Self::STRIDE
                                    + dc];
                                acc += xv * self.w[((o * self.inputs + i) * k + dr) * k + dc];
                            }
                        }
                    }
                    y[(o * out + r) * out + c] = acc.max(0.0);
                }
            }
        }
        y
    }
}

/// What a model file says about itself.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelInfo {
    pub version: u64,
    /// Human-readable provenance (written as the model's doc string).
    pub description: String,
}

fn metadata(kind: &str, info: &ModelInfo) -> Metadata {
    Metadata(vec![
        (meta::KIND.to_string(), kind.to_string()),
        (meta::VERSION.to_string(), info.version.to_string()),
    ])
}

/// The frozen conv encoder: frames [N, 9, 128, 128] (/255) -> features [N, 1568].
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderWeights {
    pub convs: Vec<Conv>,
}

impl EncoderWeights {
    pub fn random(seed: u64) -> EncoderWeights {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let convs = crate::arch::ENCODER
            .iter()
            .map(|l| Conv::random(l.inputs, l.outputs, &mut rng))
            .collect();
        EncoderWeights { convs }
    }

    pub fn parameters(&self) -> usize {
        self.convs.iter().map(|c| c.w.len() + c.b.len()).sum()
    }

    pub fn to_onnx(&self, info: &ModelInfo) -> Vec<u8> {
        let mut g = GraphBuilder::new("fastrlap_encoder");
        let side = IMAGE_SIZE as i64;
        let mut x = g.input(
            names::FRAMES,
            &[
                Dim::Batch,
                Dim::Fixed(ENCODER_CHANNELS as i64),
                Dim::Fixed(side),
                Dim::Fixed(side),
            ],
        );
        for c in &self.convs {
            let y = g.conv(
                &x,
                &c.w,
                &c.b,
                (c.inputs, c.outputs),
                Conv::KERNEL,
                Conv::STRIDE,
            );
            x = g.op("Relu", &[&y], vec![]);
        }
        let flat = g.op("Flatten", &[&x], vec![crate::graph::attr_int("axis", 1)]);
        g.output(
            &flat,
            names::FEATURES,
            &[Dim::Batch, Dim::Fixed(FEATURES as i64)],
        );
        g.finish(&info.description, &metadata("encoder", info))
    }

    /// One observation: frames CHW [9, 128, 128] in [0, 1] -> 1568 features.
    pub fn forward(&self, frames: &[f32]) -> Vec<f32> {
        assert_eq!(frames.len(), ENCODER_CHANNELS * IMAGE_SIZE * IMAGE_SIZE);
        let mut x = frames.to_vec();
        let mut size = IMAGE_SIZE;
        for c in &self.convs {
            x = c.forward_relu(&x, size);
            size = Conv::out_size(size);
        }
        x
    }
}

/// The actor: features [N, 1568] and proprio [N, 14] -> mean [N, 2], log_std [N, 2].
#[derive(Debug, Clone, PartialEq)]
pub struct ActorWeights {
    pub feature_proj: Dense,
    pub feature_norm: LayerNorm,
    pub proprio_proj: Dense,
    pub proprio_norm: LayerNorm,
    pub hidden1: Dense,
    pub hidden2: Dense,
    pub head: Dense,
}

fn activate(v: Vec<f32>, a: Activation) -> Vec<f32> {
    match a {
        Activation::Identity => v,
        Activation::Relu => v.into_iter().map(|x| x.max(0.0)).collect(),
        Activation::Tanh => v.into_iter().map(f32::tanh).collect(),
    }
}

impl ActorWeights {
    pub fn random(seed: u64) -> ActorWeights {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut dense = |l: &Layer| Dense::random(l.inputs, l.outputs, &mut rng);
        let [features, proprio] = &PROJECTIONS;
        let [hidden1, hidden2, head] = &arch::ACTOR;
        ActorWeights {
            feature_proj: dense(features),
            feature_norm: LayerNorm::identity(features.outputs),
            proprio_proj: dense(proprio),
            proprio_norm: LayerNorm::identity(proprio.outputs),
            hidden1: dense(hidden1),
            hidden2: dense(hidden2),
            head: dense(head),
        }
    }

    /// The trunk's layers with their shapes and activations (after the projections).
    fn trunk(&self) -> [(&Layer, &Dense); 3] {
        let [hidden1, hidden2, head] = &arch::ACTOR;
        [
            (hidden1, &self.hidden1),
            (hidden2, &self.hidden2),
            (head, &self.head),
        ]
    }

    pub fn to_onnx(&self, info: &ModelInfo) -> Vec<u8> {
        let mut g = GraphBuilder::new("fastrlap_actor");
        let f = g.input(names::FEATURES, &[Dim::Batch, Dim::Fixed(FEATURES as i64)]);
        let p = g.input(names::PROPRIO, &[Dim::Batch, Dim::Fixed(PROPRIO as i64)]);
        let activate = |g: &mut GraphBuilder, y: String, a: Activation| match a {
            Activation::Identity => y,
            Activation::Relu => g.op("Relu", &[&y], vec![]),
            Activation::Tanh => g.op("Tanh", &[&y], vec![]),
        };
        let project = |g: &mut GraphBuilder, x: &str, l: &Layer, d: &Dense, n: &LayerNorm| {
            let y = g.dense(x, &d.w, &d.b, d.inputs, d.outputs);
            let y = g.layer_norm(&y, &n.gain, &n.bias, crate::nets::LN_EPSILON);
            activate(g, y, l.activation)
        };
        let [features, proprio] = &PROJECTIONS;
        let fe = project(&mut g, &f, features, &self.feature_proj, &self.feature_norm);
        let pe = project(&mut g, &p, proprio, &self.proprio_proj, &self.proprio_norm);
        let mut x = g.op(
            "Concat",
            &[&fe, &pe],
            vec![crate::graph::attr_int("axis", 1)],
        );
        for (l, d) in self.trunk() {
            let y = g.dense(&x, &d.w, &d.b, d.inputs, d.outputs);
            x = activate(&mut g, y, l.activation);
        }
        let out = x;
        let mean = g.columns(&out, 0, ACTIONS as i64);
        let log_std = g.columns(&out, ACTIONS as i64, 2 * ACTIONS as i64);
        let log_std = g.clip(&log_std, LOG_STD_MIN, LOG_STD_MAX);
        let shape = [Dim::Batch, Dim::Fixed(ACTIONS as i64)];
        g.output(&mean, names::MEAN, &shape);
        g.output(&log_std, names::LOG_STD, &shape);
        g.finish(&info.description, &metadata("actor", info))
    }

    /// One observation -> (mean, log_std).
    pub fn forward(&self, features: &[f32], proprio: &[f32]) -> ([f32; ACTIONS], [f32; ACTIONS]) {
        let [fl, pl] = &PROJECTIONS;
        let fe = activate(
            self.feature_norm
                .forward(&self.feature_proj.forward(features)),
            fl.activation,
        );
        let pe = activate(
            self.proprio_norm
                .forward(&self.proprio_proj.forward(proprio)),
            pl.activation,
        );
        let mut out: Vec<f32> = fe.into_iter().chain(pe).collect();
        for (l, d) in self.trunk() {
            out = activate(d.forward(&out), l.activation);
        }
        let mut mean = [0.0; ACTIONS];
        let mut log_std = [0.0; ACTIONS];
        for k in 0..ACTIONS {
            mean[k] = out[k];
            log_std[k] = out[ACTIONS + k].clamp(LOG_STD_MIN, LOG_STD_MAX);
        }
        (mean, log_std)
    }
}

impl ActorWeights {
    /// A scripted, hand-set actor that needs no training: it ignores the image, steers
    /// towards the goal (steering action about `gain` x the goal's sideways unit component)
    /// and holds throttle action `throttle`. For checking the loop end to end and for
    /// benchmarks; its log-std is small, so sampling it is nearly deterministic.
    pub fn goal_seeking(throttle: f32, gain: f32) -> ActorWeights {
        let zero = |inputs, outputs| Dense {
            inputs,
            outputs,
            w: vec![0.0; inputs * outputs],
            b: vec![0.0; outputs],
        };
        // Proprio index of the goal's sideways component (left positive).
        const GOAL_Y: usize = 10;
        let mut proprio_proj = zero(PROPRIO, PROJECTION);
        proprio_proj.w[GOAL_Y * PROJECTION] = 1.0;
        // Constant units of alternating sign hold the layer norm's scale near 1, so the
        // goal unit passes through it about unchanged.
        for j in 1..PROJECTION {
            proprio_proj.b[j] = if j % 2 == 0 { 1.0 } else { -1.0 };
        }
        // After the concat, the goal unit sits at PROJECTION; split it into its positive
        // and negative parts so that ReLUs pass it.
        let mut hidden1 = zero(2 * PROJECTION, HIDDEN);
        hidden1.w[PROJECTION * HIDDEN] = 1.0;
        hidden1.w[PROJECTION * HIDDEN + 1] = -1.0;
        let mut hidden2 = zero(HIDDEN, HIDDEN);
        hidden2.w[0] = 1.0;
        hidden2.w[HIDDEN + 1] = 1.0;
        let mut head = zero(HIDDEN, 2 * ACTIONS);
        head.b[0] = throttle;
        head.w[1] = gain;
        head.w[2 * ACTIONS + 1] = -gain;
        head.b[ACTIONS] = -5.0;
        head.b[ACTIONS + 1] = -5.0;
        ActorWeights {
            feature_proj: zero(FEATURES, PROJECTION),
            feature_norm: LayerNorm::identity(PROJECTION),
            proprio_proj,
            proprio_norm: LayerNorm::identity(PROJECTION),
            hidden1,
            hidden2,
            head,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn goal_seeking_steers_towards_the_goal() {
        let a = ActorWeights::goal_seeking(-0.3, 3.0);
        let features = vec![0.5; FEATURES];
        let mut proprio = [0.0; PROPRIO];
        for (gy, sign) in [(0.5f32, 1.0f32), (-0.5, -1.0), (0.0, 0.0)] {
            proprio[9] = (1.0 - gy * gy).sqrt();
            proprio[10] = gy;
            let (mean, log_std) = a.forward(&features, &proprio);
            assert!((mean[0] + 0.3).abs() < 1e-6);
            assert!(
                mean[1] * sign >= 0.0 && (mean[1].abs() > 1.0) == (gy != 0.0),
                "{gy}: {mean:?}"
            );
            assert_eq!(log_std, [-5.0, -5.0]);
        }
    }
}
