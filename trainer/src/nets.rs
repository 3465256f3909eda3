//! The actor, the critic ensemble and the pre-training's value in candle's own ops and
//! autograd only (candle's LayerNorm has no backward: it is composed here), the ensemble's
//! heads as batched matmuls: the networks of the parity oracles, so that a bug in the
//! engine's hand-written passes cannot hide in the reference it is checked against.

use candle_core::{D, Device, Result, Tensor, Var};

use fastrlap_onnx::arch::{self, CRITIC_HEAD, Layer, PROJECTIONS};
use fastrlap_onnx::nets::{ACTIONS, LN_EPSILON, LOG_STD_MAX, LOG_STD_MIN};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;

pub use crate::engine::params::ENSEMBLE;

/// Named trainable variables of a network, in a fixed order.
#[derive(Debug, Clone, Default)]
pub struct Params(pub Vec<(String, Var)>);

impl Params {
    fn add(&mut self, name: String, v: Var) -> Var {
        self.0.push((name, v.clone()));
        v
    }

    pub(crate) fn push(&mut self, name: String, v: Var) {
        self.0.push((name, v));
    }
}

/// What follows a layer norm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Activation {
    Relu,
    Tanh,
}

/// Seeded LeCun-normal initialisation (std 1/sqrt(fan_in)), as flax does for Dense.
pub struct Init {
    rng: Xoshiro256PlusPlus,
    device: Device,
}

impl Init {
    pub fn new(seed: u64, device: &Device) -> Init {
        Init {
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
            device: device.clone(),
        }
    }

    fn normal(&mut self, shape: &[usize], fan_in: usize) -> Result<Var> {
        let n = Normal::new(0.0f32, 1.0 / (fan_in as f32).sqrt()).expect("finite std");
        let count: usize = shape.iter().product();
        let data: Vec<f32> = (0..count).map(|_| n.sample(&mut self.rng)).collect();
        Var::from_tensor(&Tensor::from_vec(data, shape, &self.device)?)
    }

    fn constant(&self, shape: &[usize], value: f32) -> Result<Var> {
        Var::from_tensor(&Tensor::full(value, shape, &self.device)?)
    }
}

/// A dense layer, `x @ w + b`, w [in, out].
#[derive(Debug, Clone)]
pub struct Linear {
    pub w: Var,
    pub b: Var,
}

impl Linear {
    /// Layer `l` of network `net`: `NET.LAYER.w` and `.b`.
    fn new(p: &mut Params, net: &str, init: &mut Init, l: &Layer) -> Result<Linear> {
        let (name, inputs, outputs) = (format!("{net}.{}", l.name), l.inputs, l.outputs);
        Ok(Linear {
            w: p.add(
                format!("{name}.w"),
                init.normal(&[inputs, outputs], inputs)?,
            ),
            b: p.add(format!("{name}.b"), init.constant(&[outputs], 0.0)?),
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        dense(x, self.w.as_tensor(), self.b.as_tensor())
    }
}

/// `x @ w + b` (per ensemble head for x [E, B, in]).
fn dense(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.matmul(w)?.broadcast_add(b)
}

/// LayerNorm over the last axis, then `act`.
fn norm_act(x: &Tensor, gain: &Tensor, bias: &Tensor, act: Activation) -> Result<Tensor> {
    let y = layer_norm(x, gain, bias)?;
    match act {
        Activation::Relu => y.relu(),
        Activation::Tanh => y.tanh(),
    }
}

/// Layer normalisation over the last axis, from differentiable ops.
fn layer_norm(x: &Tensor, gain: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    let normed = centred.broadcast_div(&(var + f64::from(LN_EPSILON))?.sqrt()?)?;
    normed.broadcast_mul(gain)?.broadcast_add(bias)
}

/// LayerNorm gain and bias.
#[derive(Debug, Clone)]
pub struct Norm {
    pub gain: Var,
    pub bias: Var,
}

impl Norm {
    /// The layer norm after layer `l` of network `net`: `NET.NORM.gain` and `.bias`.
    fn new(p: &mut Params, net: &str, l: &Layer, init: &Init, shape: &[usize]) -> Result<Norm> {
        let name = format!("{net}.{}", l.norm.expect("a layer with a norm"));
        Ok(Norm {
            gain: p.add(format!("{name}.gain"), init.constant(shape, 1.0)?),
            bias: p.add(format!("{name}.bias"), init.constant(shape, 0.0)?),
        })
    }

    /// LayerNorm then `act`.
    fn forward(&self, x: &Tensor, act: Activation) -> Result<Tensor> {
        norm_act(x, self.gain.as_tensor(), self.bias.as_tensor(), act)
    }
}

/// Image features and proprioception, each Dense(50) -> LayerNorm -> tanh, concatenated.
#[derive(Debug, Clone)]
pub struct Projection {
    pub features: Linear,
    pub features_norm: Norm,
    pub proprio: Linear,
    pub proprio_norm: Norm,
}

impl Projection {
    fn new(p: &mut Params, name: &str, init: &mut Init) -> Result<Projection> {
        let [f, pr] = &PROJECTIONS;
        Ok(Projection {
            features: Linear::new(p, name, init, f)?,
            features_norm: Norm::new(p, name, f, init, &[f.outputs])?,
            proprio: Linear::new(p, name, init, pr)?,
            proprio_norm: Norm::new(p, name, pr, init, &[pr.outputs])?,
        })
    }

    /// [B, 1568], [B, 14] -> [B, 100].
    pub fn forward(&self, features: &Tensor, proprio: &Tensor) -> Result<Tensor> {
        let f = self
            .features_norm
            .forward(&self.features.forward(features)?, Activation::Tanh)?;
        let p = self
            .proprio_norm
            .forward(&self.proprio.forward(proprio)?, Activation::Tanh)?;
        Tensor::cat(&[&f, &p], 1)
    }
}

/// The policy: mean and log-std of a Gaussian before the shifted-tanh squashing.
#[derive(Debug, Clone)]
pub struct Actor {
    pub projection: Projection,
    pub hidden1: Linear,
    pub hidden2: Linear,
    pub head: Linear,
    pub params: Params,
}

impl Actor {
    pub fn new(init: &mut Init) -> Result<Actor> {
        let mut p = Params::default();
        let [h1, h2, head] = &arch::ACTOR;
        Ok(Actor {
            projection: Projection::new(&mut p, "actor.projection", init)?,
            hidden1: Linear::new(&mut p, "actor", init, h1)?,
            hidden2: Linear::new(&mut p, "actor", init, h2)?,
            head: Linear::new(&mut p, "actor", init, head)?,
            params: p,
        })
    }

    /// -> (mean [B, 2], log_std [B, 2]).
    pub fn forward(&self, features: &Tensor, proprio: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = self.projection.forward(features, proprio)?;
        let x = self.hidden1.forward(&x)?.relu()?;
        let x = self.hidden2.forward(&x)?.relu()?;
        let out = self.head.forward(&x)?;
        let mean = out.narrow(1, 0, ACTIONS)?;
        let log_std = out
            .narrow(1, ACTIONS, ACTIONS)?
            .clamp(LOG_STD_MIN, LOG_STD_MAX)?;
        Ok((mean, log_std))
    }
}

/// The state value V(s, g) of IQL's pre-training: the actor's architecture with one output.
#[derive(Debug, Clone)]
pub struct Value {
    pub projection: Projection,
    pub hidden1: Linear,
    pub hidden2: Linear,
    pub head: Linear,
    pub params: Params,
}

impl Value {
    pub fn new(init: &mut Init) -> Result<Value> {
        let mut p = Params::default();
        let [h1, h2, head] = &arch::VALUE;
        Ok(Value {
            projection: Projection::new(&mut p, "value.projection", init)?,
            hidden1: Linear::new(&mut p, "value", init, h1)?,
            hidden2: Linear::new(&mut p, "value", init, h2)?,
            head: Linear::new(&mut p, "value", init, head)?,
            params: p,
        })
    }

    /// -> [B].
    pub fn forward(&self, features: &Tensor, proprio: &Tensor) -> Result<Tensor> {
        let x = self.projection.forward(features, proprio)?;
        let x = self.hidden1.forward(&x)?.relu()?;
        let x = self.hidden2.forward(&x)?.relu()?;
        self.head.forward(&x)?.squeeze(1)
    }
}

/// A dense layer per ensemble head: w [E, in, out], b [E, 1, out].
#[derive(Debug, Clone)]
pub struct EnsembleLinear {
    pub w: Var,
    pub b: Var,
}

impl EnsembleLinear {
    /// Layer `l` of every head of network `net`: `NET.LAYER.w` and `.b`.
    fn new(p: &mut Params, net: &str, init: &mut Init, l: &Layer) -> Result<EnsembleLinear> {
        let (name, inputs, outputs) = (format!("{net}.{}", l.name), l.inputs, l.outputs);
        Ok(EnsembleLinear {
            w: p.add(
                format!("{name}.w"),
                init.normal(&[ENSEMBLE, inputs, outputs], inputs)?,
            ),
            b: p.add(
                format!("{name}.b"),
                init.constant(&[ENSEMBLE, 1, outputs], 0.0)?,
            ),
        })
    }
}

/// Ten Q heads on one shared input projection.
#[derive(Debug, Clone)]
pub struct Critic {
    pub projection: Projection,
    pub hidden1: EnsembleLinear,
    pub norm1: Norm,
    pub hidden2: EnsembleLinear,
    pub norm2: Norm,
    pub head: EnsembleLinear,
    pub params: Params,
}

impl Critic {
    pub fn new(init: &mut Init) -> Result<Critic> {
        let mut p = Params::default();
        let [h1, h2, head] = &CRITIC_HEAD;
        Ok(Critic {
            projection: Projection::new(&mut p, "critic.projection", init)?,
            hidden1: EnsembleLinear::new(&mut p, "critic", init, h1)?,
            norm1: Norm::new(&mut p, "critic", h1, init, &[ENSEMBLE, 1, h1.outputs])?,
            hidden2: EnsembleLinear::new(&mut p, "critic", init, h2)?,
            norm2: Norm::new(&mut p, "critic", h2, init, &[ENSEMBLE, 1, h2.outputs])?,
            head: EnsembleLinear::new(&mut p, "critic", init, head)?,
            params: p,
        })
    }

    /// Q of every head: [E, B].
    pub fn forward(&self, features: &Tensor, proprio: &Tensor, action: &Tensor) -> Result<Tensor> {
        self.forward_impl(features, proprio, action, false)
    }

    /// Q of every head with the weights held constant: gradients flow to the inputs (the
    /// action, for the actor's loss) but none is computed for the critic's parameters.
    /// Only the parity test's candle update needs it.
    #[cfg(test)]
    pub fn forward_frozen(
        &self,
        features: &Tensor,
        proprio: &Tensor,
        action: &Tensor,
    ) -> Result<Tensor> {
        self.forward_impl(features, proprio, action, true)
    }

    fn forward_impl(
        &self,
        features: &Tensor,
        proprio: &Tensor,
        action: &Tensor,
        frozen: bool,
    ) -> Result<Tensor> {
        let w = |v: &Var| {
            if frozen {
                v.as_tensor().detach()
            } else {
                v.as_tensor().clone()
            }
        };
        let pr = &self.projection;
        let lin = |x: &Tensor, l: &Linear| dense(x, &w(&l.w), &w(&l.b));
        let ens = |x: &Tensor, l: &EnsembleLinear| dense(x, &w(&l.w), &w(&l.b));
        let norm = |x: &Tensor, n: &Norm, act| norm_act(x, &w(&n.gain), &w(&n.bias), act);
        let f = norm(
            &lin(features, &pr.features)?,
            &pr.features_norm,
            Activation::Tanh,
        )?;
        let p = norm(
            &lin(proprio, &pr.proprio)?,
            &pr.proprio_norm,
            Activation::Tanh,
        )?;
        let x = Tensor::cat(&[&f, &p, action], 1)?;
        let (b, width) = x.dims2()?;
        let x = x
            .unsqueeze(0)?
            .broadcast_as((ENSEMBLE, b, width))?
            .contiguous()?;
        let x = norm(&ens(&x, &self.hidden1)?, &self.norm1, Activation::Relu)?;
        let x = norm(&ens(&x, &self.hidden2)?, &self.norm2, Activation::Relu)?;
        ens(&x, &self.head)?.squeeze(2)
    }

    /// A copy with its own variables (the target network).
    pub fn duplicate(&self) -> Result<Critic> {
        let device = self.head.w.device().clone();
        let copy = Critic::new(&mut Init::new(0, &device))?;
        for ((_, dst), (_, src)) in copy.params.0.iter().zip(&self.params.0) {
            dst.set(src.as_tensor())?;
        }
        Ok(copy)
    }
}
