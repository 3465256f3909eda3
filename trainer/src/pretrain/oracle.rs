//! The IQL update in candle's own ops and autograd (its conv2d, the networks composed from
//! matmuls and element-wise ops, Adam as the textbook writes it, the Polyak blend as
//! tensor arithmetic), and the engine's update checked against it step by step: the same
//! state, batch and heads give the same losses, gradients and parameters, within bounds
//! that follow from float32 arithmetic whatever the order of summation.

use candle_core::backprop::GradStore;
use candle_core::{D, DType, Device, Tensor, Var};
use fastrlap_onnx::arch::ENCODER;
use fastrlap_onnx::nets::{CONV_FILTERS, CONV_LAYERS, Conv};

use super::learner::Learner;
use super::*;
use crate::agent::oracle::TextbookAdam;
use crate::engine::adam::AdamConfig;
use crate::engine::params;
use crate::nets::{Actor, Critic, Init, Params, Value};

/// The encoder's layers as candle variables, in the engine's layout (w [9 c, f], rows
/// ordered (dr, dc, channel)) so that names, shapes and gradients compare one to one.
struct Encoder {
    layers: Vec<(Var, Var)>,
    params: Params,
}

impl Encoder {
    fn new(device: &Device) -> candle_core::Result<Encoder> {
        let mut params = Params::default();
        let mut layers = Vec::new();
        for (l, layer) in ENCODER.iter().enumerate() {
            let rows = Conv::KERNEL * Conv::KERNEL * layer.inputs;
            let w = Var::zeros((rows, layer.outputs), DType::F32, device)?;
            let b = Var::zeros(layer.outputs, DType::F32, device)?;
            params.push(format!("encoder.conv{l}.w"), w.clone());
            params.push(format!("encoder.conv{l}.b"), b.clone());
            layers.push((w, b));
        }
        Ok(Encoder { layers, params })
    }

    /// Frames [n, 128, 128, 9] -> features [n, 1568], flattened NHWC as the engine's.
    fn forward(&self, frames: &Tensor) -> candle_core::Result<Tensor> {
        const K: usize = Conv::KERNEL;
        let mut h = frames.permute((0, 3, 1, 2))?.contiguous()?;
        for (w, b) in &self.layers {
            let (rows, f) = w.dims2()?;
            let c = rows / (K * K);
            let kernel = w
                .as_tensor()
                .reshape((K, K, c, f))?
                .permute((3, 2, 0, 1))?
                .contiguous()?;
            let bias = b.as_tensor().reshape((1, f, 1, 1))?;
            h = h
                .conv2d(&kernel, 0, Conv::STRIDE, 1, 1)?
                .broadcast_add(&bias)?
                .relu()?;
        }
        let n = h.dim(0)?;
        h.permute((0, 2, 3, 1))?.reshape((n, ()))
    }
}

/// The batch as tensors.
struct Tensors {
    frames: Tensor,
    next_frames: Tensor,
    proprio: Tensor,
    next_proprio: Tensor,
    actions: Tensor,
    unsquashed: Tensor,
    rewards: Tensor,
}

impl Tensors {
    fn new(b: &Batch) -> candle_core::Result<Tensors> {
        let (n, d) = (b.len(), &Device::Cpu);
        let image = (n, IMAGE_SIZE, IMAGE_SIZE, ENCODER_CHANNELS);
        Ok(Tensors {
            frames: Tensor::from_slice(&b.frames, image, d)?,
            next_frames: Tensor::from_slice(&b.next_frames, image, d)?,
            proprio: Tensor::from_slice(&b.proprio, (n, PROPRIO), d)?,
            next_proprio: Tensor::from_slice(&b.next_proprio, (n, PROPRIO), d)?,
            actions: Tensor::from_slice(&b.actions, (n, ACTIONS), d)?,
            unsquashed: Tensor::from_slice(&b.unsquashed, (n, ACTIONS), d)?,
            rewards: Tensor::from_slice(&b.rewards, n, d)?,
        })
    }
}

/// IQL's asymmetric squared loss, averaged.
fn expectile_loss(u: &Tensor, tau: f64) -> candle_core::Result<Tensor> {
    let below = u.lt(0.0)?.to_dtype(DType::F32)?;
    let weight = ((below * (1.0 - 2.0 * tau))? + tau)?;
    (weight * u.sqr()?)?.mean_all()
}

fn gaussian_log_prob(u: &Tensor, mean: &Tensor, log_std: &Tensor) -> candle_core::Result<Tensor> {
    let z = ((u - mean)? / log_std.exp()?)?;
    let per = ((z.sqr()? * -0.5)? - log_std)? - 0.5 * (2.0 * std::f64::consts::PI).ln();
    per?.sum(D::Minus1)
}

/// The networks and their optimisers, in candle.
struct Oracle {
    config: PretrainConfig,
    encoder: Encoder,
    critic: Critic,
    target: Critic,
    value: Value,
    actor: Actor,
    opts: [TextbookAdam; 4],
}

impl Oracle {
    fn new(config: PretrainConfig) -> candle_core::Result<Oracle> {
        let device = Device::Cpu;
        let mut init = Init::new(config.seed, &device);
        let encoder = Encoder::new(&device)?;
        let critic = Critic::new(&mut init)?;
        let target = critic.duplicate()?;
        let value = Value::new(&mut init)?;
        let actor = Actor::new(&mut init)?;
        let adam = AdamConfig {
            lr: config.lr,
            ..AdamConfig::default()
        };
        let opts = [
            TextbookAdam::new(&encoder.params, adam)?,
            TextbookAdam::new(&critic.params, adam)?,
            TextbookAdam::new(&value.params, adam)?,
            TextbookAdam::new(&actor.params, adam)?,
        ];
        Ok(Oracle {
            config,
            encoder,
            critic,
            target,
            value,
            actor,
            opts,
        })
    }

    /// Every network's variables, in the engine's order (encoder, critic, value, actor).
    fn nets(&self) -> [&Params; 4] {
        [
            &self.encoder.params,
            &self.critic.params,
            &self.value.params,
            &self.actor.params,
        ]
    }

    /// Takes `learner`'s whole state: parameters, target, moments and step counts.
    fn sync_from(&mut self, learner: &Learner) -> candle_core::Result<()> {
        let tensors = learner.tensors();
        let get = |name: &str| -> candle_core::Result<Tensor> {
            let (_, shape, values) = tensors
                .iter()
                .find(|(n, _, _)| n == name)
                .unwrap_or_else(|| panic!("the learner has no {name}"));
            Tensor::from_slice(values, shape.as_slice(), &Device::Cpu)
        };
        for p in self.nets() {
            for (name, var) in &p.0 {
                var.set(&get(name)?)?;
            }
        }
        for (name, var) in &self.target.params.0 {
            var.set(&get(&format!("target.{name}"))?)?;
        }
        let prefixes = ["encoder_opt", "critic_opt", "value_opt", "actor_opt"];
        for (opt, prefix) in self.opts.iter_mut().zip(prefixes) {
            opt.restore(&|n| get(&format!("{prefix}.{n}")), learner.step)?;
        }
        Ok(())
    }

    /// One update with target heads `i` and `j`: the losses and every gradient.
    fn update(
        &mut self,
        b: &Tensors,
        i: usize,
        j: usize,
    ) -> candle_core::Result<(Losses, GradStore)> {
        let c = &self.config;
        let features = self.encoder.forward(&b.frames)?;
        let next_features = self.encoder.forward(&b.next_frames)?.detach();
        let frozen = features.detach();

        let next_v = self
            .value
            .forward(&next_features, &b.next_proprio)?
            .detach();
        let y = (&b.rewards + (next_v * c.gamma)?)?;
        let q = self.critic.forward(&features, &b.proprio, &b.actions)?;
        let critic_loss = q.broadcast_sub(&y.unsqueeze(0)?)?.sqr()?.mean_all()?;

        let qt = self
            .target
            .forward(&frozen, &b.proprio, &b.actions)?
            .detach();
        let qt = qt.get(i)?.minimum(&qt.get(j)?)?;
        let v = self.value.forward(&frozen, &b.proprio)?;
        let value_loss = expectile_loss(&(&qt - &v)?, c.expectile)?;

        let weights = ((&qt - v.detach())? * c.temperature)?
            .exp()?
            .clamp(0.0, 100.0)?;
        let (mean, log_std) = self.actor.forward(&frozen, &b.proprio)?;
        let log_prob = gaussian_log_prob(&b.unsquashed, &mean, &log_std)?;
        let actor_loss = (weights * log_prob)?.mean_all()?.neg()?;

        let total = ((&critic_loss + &value_loss)? + &actor_loss)?;
        let grads = total.backward()?;
        for opt in &mut self.opts {
            opt.step(&grads)?;
        }
        let tau = self.config.tau;
        for ((_, t), (_, s)) in self.target.params.0.iter().zip(&self.critic.params.0) {
            let blended = (t.as_tensor() + ((s.as_tensor() - t.as_tensor())? * tau)?)?;
            t.set(&blended)?;
        }
        let losses = Losses {
            step: 0,
            critic: critic_loss.to_scalar()?,
            value: value_loss.to_scalar()?,
            actor: actor_loss.to_scalar()?,
            mean_v: v.mean_all()?.to_scalar()?,
        };
        Ok((losses, grads))
    }
}

mod parity {
    use super::*;
    use crate::agent::oracle::parity::{Checks, Targets, check_network, max_abs, values};
    use crate::isa::Kernels;
    use fastrlap_onnx::nets::{FEATURES, HIDDEN, PROJECTION};
    use fastrlap_onnx::rounding::{ACTOR_SUMS, ENCODER_SUMS, U};

    const ROWS: usize = 3;
    const H: usize = HIDDEN;
    const P: usize = PROJECTION;
    /// Into a critic head's Q from its features (as RLPD's parity counts it).
    const Q_FORWARD: usize = FEATURES + 2 * P + params::CRITIC_IN + 6 * H;
    /// Into any loss: the encoder, then the deeper of the critic's and the value's
    /// networks twice (the bootstrap's V of the next frames, then Q or the advantage).
    const LOSS_FORWARD: usize = ENCODER_SUMS + 2 * Q_FORWARD + ACTOR_SUMS;
    /// From a loss back to the features: a head's layers and norms, the heads' sum, the
    /// projection's norm and its transpose.
    const TO_FEATURES: usize = 6 * H + ENSEMBLE + 3 * P;
    /// Through one conv layer's backward to its input: each input pixel is under at most
    /// 2 x 2 windows of stride 2, each a sum over the filters.
    const CONV_BACK: usize = 4 * CONV_FILTERS;

    /// The sums behind `name`'s gradient in an update over `rows` rows: the forward to
    /// the losses, the way back, and the weight gradient's own sum over the rows (over
    /// every output pixel of the rows for a conv layer). A bound for the deepest tensor of
    /// each network stands for all of it: larger than some need, never smaller.
    fn gradient_sums(name: &str, rows: usize) -> usize {
        let back = match name.split_once('.').map(|(net, _)| net) {
            Some("encoder") => TO_FEATURES + CONV_LAYERS * CONV_BACK,
            Some("critic" | "value" | "actor") => TO_FEATURES,
            _ => panic!("parity: {name} is in no network"),
        };
        let over = match name.strip_prefix("encoder.conv") {
            Some(l) => {
                let l: usize = l[..1].parse().expect("a layer number");
                let side = ENCODER[l].out_side;
                rows * side * side
            }
            None => rows,
        };
        LOSS_FORWARD + back + over
    }

    fn batch(n: usize, seed: u64) -> Batch {
        super::super::bench::random_batch(n, &mut Xoshiro256PlusPlus::seed_from_u64(seed))
    }

    /// Deliberate bugs an update can be given, to show that the bounds catch them.
    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Mutation {
        None,
        /// Every Adam counts one step too many.
        AdamStep,
        /// The gradient of tensor `n` of network `net` (0 encoder .. 3 actor) negated.
        Sign(usize, usize),
    }

    fn tensor_lists() -> [Vec<params::Named>; 4] {
        [
            params::encoder_tensors(),
            params::critic_tensors(),
            params::value_tensors(),
            params::actor_tensors(),
        ]
    }

    /// One update of `ours` and of the oracle from ours's state on the batch of `seed`,
    /// every loss, gradient, parameter and target compared.
    fn check_update(ours: &mut Learner, oracle: &mut Oracle, seed: u64, bug: Mutation) -> Checks {
        oracle.sync_from(ours).unwrap();
        let moments = [
            ours.encoder.opt.clone(),
            ours.critic.opt.clone(),
            ours.value.opt.clone(),
            ours.actor.opt.clone(),
        ];
        let target_before = ours.target.clone();
        if bug == Mutation::AdamStep {
            for net in ours.nets_mut() {
                net.opt.t += 1;
            }
        }
        let b = batch(ROWS, seed);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let losses = ours.update(&b, &mut rng).unwrap();
        // The heads the update drew, drawn again.
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let i = rng.random_range(0..ENSEMBLE);
        let j = (i + 1 + rng.random_range(0..ENSEMBLE - 1)) % ENSEMBLE;
        let (o, grads) = oracle.update(&Tensors::new(&b).unwrap(), i, j).unwrap();
        let tensors = tensor_lists();
        if let Mutation::Sign(net, n) = bug {
            let g = &mut ours.nets_mut()[net].grad;
            let negated: Vec<f32> = tensors[net][n].gather(g).iter().map(|v| -v).collect();
            tensors[net][n].scatter(g, &negated);
        }
        let mut checks = Checks::default();
        // Each loss is a mean of terms LOSS_FORWARD deep, squared (or weighted) once:
        // relative to its terms, within that many roundings and the mean's own sum.
        let n = (LOSS_FORWARD + ENSEMBLE * ROWS) as f64;
        let critic_terms = f64::from(o.critic) + 1.0;
        checks.scalar(
            "critic loss",
            losses.critic,
            o.critic,
            2.0 * n * U * critic_terms,
        );
        checks.scalar(
            "value loss",
            losses.value,
            o.value,
            2.0 * n * U * (f64::from(o.value) + 1.0),
        );
        // The actor's terms are log-probabilities times weights of up to 100 (the clamp),
        // each weight exp(temperature x advantage): an advantage's error comes out
        // temperature times larger in the weight.
        let amplified = 100.0 * (1.0 + ours.config.temperature);
        let actor_terms = max_abs([o.actor]) + 1.0;
        checks.scalar(
            "actor loss",
            losses.actor,
            o.actor,
            amplified * n * U * actor_terms,
        );
        checks.scalar(
            "mean V",
            losses.mean_v,
            o.mean_v,
            n * U * (max_abs([o.mean_v]) + 1.0),
        );
        let afters = [
            &ours.encoder.params,
            &ours.critic.params,
            &ours.value.params,
            &ours.actor.params,
        ];
        let grads_ours = [
            &ours.encoder.grad,
            &ours.critic.grad,
            &ours.value.grad,
            &ours.actor.grad,
        ];
        for (k, p) in oracle.nets().into_iter().enumerate() {
            let polyak = (k == 1).then(|| Targets {
                before: &target_before,
                ours: &ours.target,
                oracle: &oracle.target.params.0,
            });
            check_network(
                &mut checks,
                &tensors[k],
                &|name| gradient_sums(name, ROWS),
                grads_ours[k],
                &grads,
                &moments[k],
                moments[k].t + 1,
                afters[k],
                &p.0,
                polyak,
            );
        }
        checks
    }

    fn learner(seed: u64) -> Learner {
        // The defaults check_network's Adam and Polyak bounds assume.
        let config = PretrainConfig {
            seed,
            encoder_seed: seed + 1,
            ..PretrainConfig::default()
        };
        let rlpd = crate::agent::AgentConfig::default();
        assert_eq!((config.lr, config.tau), (rlpd.lr, rlpd.tau));
        Learner::new(config)
    }

    fn oracle(l: &Learner) -> Oracle {
        Oracle::new(l.config.clone()).unwrap()
    }

    #[test]
    fn initial_weights_are_the_same_draws() {
        let ours = learner(3);
        let o = oracle(&ours);
        let bufs = [&ours.critic.params, &ours.value.params, &ours.actor.params];
        let lists = [
            params::critic_tensors(),
            params::value_tensors(),
            params::actor_tensors(),
        ];
        let vars = [&o.critic.params, &o.value.params, &o.actor.params];
        for ((tensors, buf), vars) in lists.iter().zip(bufs).zip(vars) {
            for (t, (name, var)) in tensors.iter().zip(&vars.0) {
                assert_eq!(&t.name, name);
                assert_eq!(t.gather(buf), values(var.as_tensor()), "{name}");
            }
        }
        let exported = EncoderWeights::random(4);
        assert_eq!(ours.encoder_weights(), exported);
    }

    /// Updates from the first draws and from a state 30 updates in (moments grown, the
    /// networks moved), on every copy of the kernels this CPU runs.
    #[test]
    fn updates_match_autograd_from_initial_and_trained_states() {
        for kernels in Kernels::here() {
            let mut ours = learner(5);
            ours.set_kernels(kernels);
            let mut o = oracle(&ours);
            let checks = check_update(&mut ours, &mut o, 10, Mutation::None);
            checks.print(&format!(
                "{} kernels, the first update",
                kernels.isa().name()
            ));
            checks.assert_ok();
            for k in 0..30 {
                let mut rng = Xoshiro256PlusPlus::seed_from_u64(100 + k);
                ours.update(&batch(ROWS, 100 + k), &mut rng).unwrap();
            }
            let checks = check_update(&mut ours, &mut o, 11, Mutation::None);
            checks.print(&format!(
                "{} kernels, a trained state",
                kernels.isa().name()
            ));
            checks.assert_ok();
        }
    }

    /// An update from the state of a real pre-training run (its checkpoint's folder in
    /// FASTRLAP_PARITY_CHECKPOINT): `cargo test -p fastrlap-trainer --lib
    /// from_a_checkpoint -- --ignored --nocapture`.
    #[test]
    #[ignore = "needs a pre-training checkpoint: FASTRLAP_PARITY_CHECKPOINT=DIR"]
    fn an_update_from_a_checkpoint_matches_autograd() {
        let dir = std::path::PathBuf::from(
            std::env::var_os("FASTRLAP_PARITY_CHECKPOINT").expect("FASTRLAP_PARITY_CHECKPOINT"),
        );
        let state: RunState =
            serde_json::from_str(&std::fs::read_to_string(dir.join(STATE)).unwrap()).unwrap();
        let mut ours = Learner::new(state.config.clone());
        let path = dir.join(CHECKPOINT);
        crate::checkpoint::read_safetensors(&path, |get| ours.restore(get, state.step)).unwrap();
        let mut o = oracle(&ours);
        let checks = check_update(&mut ours, &mut o, 13, Mutation::None);
        checks.print(&format!("from {} at step {}", dir.display(), state.step));
        checks.assert_ok();
    }

    /// A checkpoint written by candle's safetensors writer, as every pre-training
    /// checkpoint before the engine was (the same names and shapes, which the checks above
    /// hold the oracle's networks to), resumes tensor for tensor.
    #[test]
    fn a_checkpoint_candle_wrote_resumes() {
        let mut ours = learner(8);
        for k in 0..2 {
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(k);
            ours.update(&batch(ROWS, k), &mut rng).unwrap();
        }
        let by_candle: std::collections::HashMap<String, Tensor> = ours
            .tensors()
            .into_iter()
            .map(|(name, shape, values)| {
                let t = Tensor::from_slice(&values, shape.as_slice(), &Device::Cpu).unwrap();
                (name, t)
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("checkpoint.safetensors");
        candle_core::safetensors::save(&by_candle, &path).unwrap();
        let mut back = learner(9);
        crate::checkpoint::read_safetensors(&path, |get| back.restore(get, ours.step)).unwrap();
        assert_eq!(back.step, 2);
        for ((name, _, a), (_, _, b)) in back.tensors().iter().zip(ours.tensors()) {
            assert!(
                a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "{name}"
            );
        }
        // And both go on alike.
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
        let a = ours.update(&batch(ROWS, 5), &mut rng.clone()).unwrap();
        let b = back.update(&batch(ROWS, 5), &mut rng).unwrap();
        assert_eq!(a, b);
    }

    /// Adam one step ahead fails the checks, and so does each network's deepest and
    /// shallowest gradient negated.
    #[test]
    fn deliberate_bugs_fail_the_checks() {
        let fresh = || {
            let ours = learner(6);
            let o = oracle(&ours);
            (ours, o)
        };
        let (mut ours, mut o) = fresh();
        let checks = check_update(&mut ours, &mut o, 12, Mutation::AdamStep);
        assert!(checks.result().is_err(), "Adam one step ahead passed");
        for (net, tensors) in tensor_lists().iter().enumerate() {
            for n in [0, tensors.len() - 1] {
                let (mut ours, mut o) = fresh();
                let checks = check_update(&mut ours, &mut o, 12, Mutation::Sign(net, n));
                assert!(
                    checks.result().is_err(),
                    "{} negated passed",
                    tensors[n].name
                );
            }
        }
    }
}
