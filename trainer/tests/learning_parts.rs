//! The pieces of an update, checked one by one.

use candle_core::{Device, Tensor, Var};
use fastrlap_core::messages::{FEATURE_DIM, PROPRIO_DIM};
use fastrlap_trainer::agent::{
    Agent, AgentConfig, Batch, BatchTensors, bootstrap, log_one_minus_tanh_sq, sample_policy,
};
use fastrlap_trainer::nets::ENSEMBLE;
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

fn batch(n: usize, seed: u64) -> Batch {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut v = |len: usize, lo: f32, hi: f32| {
        (0..len)
            .map(|_| lo + (hi - lo) * rng.random::<f32>())
            .collect::<Vec<_>>()
    };
    Batch {
        features: v(n * FEATURE_DIM, 0.0, 2.0),
        proprio: v(n * PROPRIO_DIM, -1.0, 1.0),
        actions: v(n * 2, -1.0, 1.0),
        rewards: v(n, -1.0, 2.0),
        next_features: v(n * FEATURE_DIM, 0.0, 2.0),
        next_proprio: v(n * PROPRIO_DIM, -1.0, 1.0),
        masks: (0..n).map(|k| if k % 7 == 0 { 0.0 } else { 1.0 }).collect(),
    }
}

/// The largest element-wise difference of two tensors.
fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn small_config() -> AgentConfig {
    AgentConfig {
        batch_size: 64,
        utd: 2,
        ..AgentConfig::default()
    }
}

#[test]
fn the_target_is_the_reward_plus_the_discounted_smaller_of_two_heads() {
    let dev = Device::Cpu;
    // Three heads, two transitions; heads 0 and 2 are picked.
    let q = Tensor::new(&[[1.0f32, 5.0], [9.0, 9.0], [3.0, 2.0]], &dev).unwrap();
    let r = Tensor::new(&[0.5f32, -1.0], &dev).unwrap();
    let mask = Tensor::new(&[1.0f32, 0.0], &dev).unwrap();
    let y: Vec<f32> = bootstrap(&q, (0, 2), &r, &mask, 0.99)
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!((y[0] - (0.5 + 0.99 * 1.0)).abs() < 1e-6);
    assert!(
        (y[1] - -1.0).abs() < 1e-6,
        "a terminal transition does not bootstrap"
    );
}

#[test]
fn the_log_det_matches_a_numeric_derivative() {
    let dev = Device::Cpu;
    let d = 0.2f32;
    for (x, prev) in [(0.1f32, 0.0f32), (-0.25, 0.1), (0.55, 0.4), (0.9, 0.5)] {
        let u = Tensor::new(&[(x - prev) / d], &dev).unwrap();
        let analytic = log_one_minus_tanh_sq(&u).unwrap().to_vec1::<f32>().unwrap()[0].exp();
        let y = |x: f32| prev + d * ((x - prev) / d).tanh();
        let h = 1e-3;
        let numeric = (y(x + h) - y(x - h)) / (2.0 * h);
        assert!((numeric - analytic).abs() < 2e-3, "{numeric} vs {analytic}");
    }
    // The sample's log-probability: Gaussian density minus the log-det.
    let mean = Tensor::new(&[[0.3f32, -0.2]], &dev).unwrap();
    let log_std = Tensor::new(&[[-1.0f32, -0.5]], &dev).unwrap();
    let prev = Tensor::new(&[[0.2f32, -0.1]], &dev).unwrap();
    let eps = Tensor::new(&[[0.5f32, -1.0]], &dev).unwrap();
    let s = sample_policy(&mean, &log_std, &prev, &eps, d).unwrap();
    let mut expected = 0.0f64;
    let (m, ls, p, e) = (
        [0.3f64, -0.2],
        [-1.0f64, -0.5],
        [0.2f64, -0.1],
        [0.5f64, -1.0],
    );
    for k in 0..2 {
        let x = m[k] + ls[k].exp() * e[k];
        let u = (x - p[k]) / f64::from(d);
        expected += -0.5 * e[k] * e[k]
            - ls[k]
            - 0.5 * (2.0 * std::f64::consts::PI).ln()
            - (1.0 - u.tanh().powi(2)).ln();
    }
    let got = s.log_prob.to_vec1::<f32>().unwrap()[0];
    assert!(
        (f64::from(got) - expected).abs() < 1e-4,
        "{got} vs {expected}"
    );
    let a: Vec<f32> = s.action.flatten_all().unwrap().to_vec1().unwrap();
    assert!(
        (a[0] - 0.2).abs() <= 0.2 && (a[1] + 0.1).abs() <= 0.2,
        "within 0.2 of the previous action"
    );
}

#[test]
fn shapes_of_the_ensemble_and_the_layer_norm() {
    let dev = Device::Cpu;
    let agent = Agent::new(small_config(), 1, &dev).unwrap();
    let b = BatchTensors::new(&batch(16, 1), &dev).unwrap();
    let f = Tensor::from_slice(&batch(16, 1).features, (16, FEATURE_DIM), &dev).unwrap();
    let p = Tensor::from_slice(&batch(16, 1).proprio, (16, PROPRIO_DIM), &dev).unwrap();
    let a = Tensor::zeros((16, 2), candle_core::DType::F32, &dev).unwrap();
    let q = agent.critic.forward(&f, &p, &a).unwrap();
    assert_eq!(q.dims(), &[ENSEMBLE, 16]);
    let heads: Vec<Vec<f32>> = q.to_vec2().unwrap();
    assert!(heads[0] != heads[1], "the heads differ");
    let (mean, log_std) = agent.actor.forward(&f, &p).unwrap();
    assert_eq!((mean.dims(), log_std.dims()), (&[16, 2][..], &[16, 2][..]));
    // A unit-gain layer norm makes rows of mean 0 and variance 1.
    let x = Tensor::randn(3f32, 2.0, (4, 50), &dev).unwrap();
    let g = Tensor::ones(50, candle_core::DType::F32, &dev).unwrap();
    let z = Tensor::zeros(50, candle_core::DType::F32, &dev).unwrap();
    let y = fastrlap_trainer::nets::layer_norm(&x, &g, &z).unwrap();
    for row in y.to_vec2::<f32>().unwrap() {
        let m = row.iter().sum::<f32>() / 50.0;
        let v = row.iter().map(|r| (r - m) * (r - m)).sum::<f32>() / 50.0;
        assert!(m.abs() < 1e-5 && (v - 1.0).abs() < 1e-3);
    }
    let _ = b;
}

/// Every trainable parameter moves after an update: gradients reach the layer norms and
/// the layers before them.
#[test]
fn gradients_reach_every_parameter() {
    let dev = Device::Cpu;
    let mut agent = Agent::new(small_config(), 2, &dev).unwrap();
    let before = |vars: &[(String, Var)]| {
        vars.iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().copy().unwrap()))
            .collect::<Vec<_>>()
    };
    let actor0 = before(&agent.actor.params.0);
    let critic0 = before(&agent.critic.params.0);
    let temp0 = agent.temperature().unwrap();
    agent.update(&batch(64, 3)).unwrap();
    for (params, old) in [
        (&agent.actor.params.0, &actor0),
        (&agent.critic.params.0, &critic0),
    ] {
        for ((name, v), (_, o)) in params.iter().zip(old) {
            let diff = max_abs_diff(v.as_tensor(), o);
            assert!(diff > 0.0, "{name} did not change");
        }
    }
    assert_ne!(agent.temperature().unwrap(), temp0);
}

#[test]
fn a_checkpoint_resumes_to_the_identical_next_update() {
    let dev = Device::Cpu;
    let mut a = Agent::new(small_config(), 7, &dev).unwrap();
    for k in 0..3 {
        a.update(&batch(64, 10 + k)).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    fastrlap_trainer::checkpoint::save(&a, dir.path()).unwrap();
    let mut b = fastrlap_trainer::checkpoint::load(dir.path(), &dev).unwrap();
    assert_eq!(b.updates, 3);
    let next = batch(64, 99);
    let ia = a.update(&next).unwrap();
    let ib = b.update(&next).unwrap();
    assert_eq!(ia, ib);
    for ((name, va), (_, vb)) in a
        .actor
        .params
        .0
        .iter()
        .chain(&a.critic.params.0)
        .zip(b.actor.params.0.iter().chain(&b.critic.params.0))
    {
        let d = max_abs_diff(va.as_tensor(), vb.as_tensor());
        assert_eq!(d, 0.0, "{name} differs after resuming");
    }
    for ((_, ta), (_, tb)) in a.target.params.0.iter().zip(&b.target.params.0) {
        let d = max_abs_diff(ta.as_tensor(), tb.as_tensor());
        assert_eq!(d, 0.0);
    }
}

#[test]
fn a_corrupt_checkpoint_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("checkpoint.json"), "{\"format\": 1}").unwrap();
    let e = fastrlap_trainer::checkpoint::load(dir.path(), &Device::Cpu)
        .err()
        .expect("refused");
    assert!(
        format!("{e:#}").contains("not a fastrlap checkpoint"),
        "{e:#}"
    );
}
