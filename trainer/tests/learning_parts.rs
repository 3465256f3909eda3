//! The pieces of an update, checked one by one.

use fastrlap_core::messages::{FEATURE_DIM, PROPRIO_DIM};
use fastrlap_trainer::agent::policy::{bootstrap, squash};
use fastrlap_trainer::agent::{Agent, AgentConfig, Batch};
use fastrlap_trainer::checkpoint;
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

fn small_config() -> AgentConfig {
    AgentConfig {
        batch_size: 64,
        utd: 2,
        ..AgentConfig::default()
    }
}

#[test]
fn the_target_is_the_reward_plus_the_discounted_smaller_of_two_heads() {
    assert!((bootstrap(0.5, 1.0, 1.0, 3.0, 0.99) - (0.5 + 0.99 * 1.0)).abs() < 1e-6);
    assert!((bootstrap(0.5, 1.0, 5.0, 2.0, 0.99) - (0.5 + 0.99 * 2.0)).abs() < 1e-6);
    assert!(
        (bootstrap(-1.0, 0.0, 5.0, 2.0, 0.99) - -1.0).abs() < 1e-6,
        "a terminal transition does not bootstrap"
    );
}

/// The sample's log-probability: the Gaussian density minus the log-det of the squash
/// (itself checked against a numeric derivative in fastrlap-practice, which the car runs).
#[test]
fn a_samples_log_probability_is_the_gaussian_less_the_log_det() {
    let d = 0.2f32;
    let (m, ls, p, e) = (
        [0.3f32, -0.2],
        [-1.0f32, -0.5],
        [0.2f32, -0.1],
        [0.5f32, -1.0],
    );
    let mut expected = 0.0f64;
    let mut got = 0.0f64;
    for k in 0..2 {
        let s = squash(m[k], ls[k], p[k], e[k], d);
        got += f64::from(s.log_prob);
        assert!(
            (s.action - p[k]).abs() <= 0.2,
            "within 0.2 of the previous action"
        );
        let x = f64::from(m[k]) + f64::from(ls[k]).exp() * f64::from(e[k]);
        let u = (x - f64::from(p[k])) / f64::from(d);
        expected += -0.5 * f64::from(e[k]).powi(2)
            - f64::from(ls[k])
            - 0.5 * (2.0 * std::f64::consts::PI).ln()
            - (1.0 - u.tanh().powi(2)).ln();
    }
    assert!((got - expected).abs() < 1e-4, "{got} vs {expected}");
}

/// Every trainable parameter moves after an update: gradients reach the layer norms and
/// the layers before them, and the targets follow.
#[test]
fn gradients_reach_every_parameter() {
    let mut agent = Agent::new(small_config(), 2);
    let before = checkpoint::tensors(&agent);
    agent.update(&batch(64, 3)).unwrap();
    for ((name, _, old), (_, _, new)) in before.iter().zip(checkpoint::tensors(&agent)) {
        let diff = old
            .iter()
            .zip(&new)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(diff > 0.0, "{name} did not change");
    }
}

#[test]
fn a_checkpoint_resumes_to_the_identical_next_update() {
    let mut a = Agent::new(small_config(), 7);
    for k in 0..3 {
        a.update(&batch(64, 10 + k)).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    fastrlap_trainer::checkpoint::save(&a, dir.path()).unwrap();
    let mut b = fastrlap_trainer::checkpoint::load(dir.path()).unwrap();
    assert_eq!(b.updates, 3);
    assert_eq!(a.optimizer_steps(), b.optimizer_steps());
    let next = batch(64, 99);
    let ia = a.update(&next).unwrap();
    let ib = b.update(&next).unwrap();
    assert_eq!(ia, ib);
    for ((name, _, va), (_, _, vb)) in checkpoint::tensors(&a).iter().zip(checkpoint::tensors(&b)) {
        assert!(va == &vb, "{name} differs after resuming");
    }
}

#[test]
fn a_batch_of_the_wrong_width_is_refused() {
    let mut agent = Agent::new(small_config(), 1);
    let mut b = batch(64, 4);
    b.proprio.pop();
    let e = agent.update(&b).expect_err("refused");
    assert!(e.to_string().contains("proprio"), "{e}");
}

#[test]
fn a_corrupt_checkpoint_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("checkpoint.json"), "{\"format\": 1}").unwrap();
    let e = fastrlap_trainer::checkpoint::load(dir.path())
        .err()
        .expect("refused");
    assert!(
        format!("{e:#}").contains("not a fastrlap checkpoint"),
        "{e:#}"
    );
}

/// Every checkpoint before the trainer wrote its own was written by candle's safetensors
/// writer: those load, and candle (or any safetensors reader) reads ours.
#[test]
fn checkpoints_written_by_candle_load_and_candle_reads_ours() {
    use candle_core::{Device, Tensor};
    let mut a = Agent::new(small_config(), 5);
    a.update(&batch(64, 3)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    checkpoint::save(&a, dir.path()).unwrap();
    let st = dir.path().join("checkpoint.safetensors");
    let want = checkpoint::tensors(&a);
    let read = candle_core::safetensors::load(&st, &Device::Cpu).unwrap();
    assert_eq!(read.len(), want.len());
    for (name, shape, values) in &want {
        let t = &read[name];
        assert_eq!(t.dims(), shape, "{name}");
        assert!(
            &t.flatten_all().unwrap().to_vec1::<f32>().unwrap() == values,
            "{name}"
        );
    }
    let by_candle: std::collections::HashMap<String, Tensor> = want
        .iter()
        .map(|(name, shape, values)| {
            let t = Tensor::from_vec(values.clone(), shape.as_slice(), &Device::Cpu).unwrap();
            (name.clone(), t)
        })
        .collect();
    candle_core::safetensors::save(&by_candle, &st).unwrap();
    let b = checkpoint::load(dir.path()).unwrap();
    assert_eq!(
        (b.updates, b.optimizer_steps()),
        (a.updates, a.optimizer_steps())
    );
    for ((name, _, va), (_, _, vb)) in want.iter().zip(checkpoint::tensors(&b)) {
        let same = va.iter().zip(&vb).all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "{name} differs after loading candle's file");
    }
}

#[test]
fn a_checkpoint_of_another_format_says_what_to_do() {
    let a = Agent::new(small_config(), 2);
    let dir = tempfile::tempdir().unwrap();
    checkpoint::save(&a, dir.path()).unwrap();
    let js = dir.path().join("checkpoint.json");
    let text = std::fs::read_to_string(&js).unwrap();
    assert!(text.contains("\"format\": 1"), "{text}");
    std::fs::write(&js, text.replace("\"format\": 1", "\"format\": 2")).unwrap();
    let e = checkpoint::load(dir.path()).err().expect("refused");
    let e = format!("{e:#}");
    assert!(
        e.contains("format 2 is not 1") && e.contains("start afresh"),
        "{e}"
    );
}
