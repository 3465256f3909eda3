//! The exported actor computes what the trainer computes: the trainer's forward pass vs
//! ONNX Runtime (ort) vs Python's onnxruntime, within float32's bound for the actor's sums.

use std::path::{Path, PathBuf};
use std::process::Command;

use fastrlap_core::config::Config;
use fastrlap_core::messages::{FEATURE_DIM, PROPRIO_DIM};
use fastrlap_inference::Runtime;
use fastrlap_onnx::rounding::{ACTOR_SUMS, Bound};
use fastrlap_trainer::agent::{Agent, AgentConfig, Batch};
use rand::{RngExt, SeedableRng};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn f32_file(path: &Path, v: &[f32]) {
    std::fs::write(
        path,
        v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>(),
    )
    .unwrap();
}

fn read_f32(path: &Path) -> Vec<f32> {
    std::fs::read(path)
        .unwrap()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

#[test]
fn the_trainer_ort_and_python_agree_on_the_exported_actor() {
    let mut agent = Agent::new(
        AgentConfig {
            batch_size: 64,
            utd: 2,
            ..AgentConfig::default()
        },
        5,
    );
    // Train a little so that no layer is at its initial value.
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1);
    let mut v = |n: usize| {
        (0..n)
            .map(|_| rng.random::<f32>() * 2.0 - 0.5)
            .collect::<Vec<f32>>()
    };
    let b = Batch {
        features: v(64 * FEATURE_DIM),
        proprio: v(64 * PROPRIO_DIM),
        actions: v(128).iter().map(|a| a.clamp(-1.0, 1.0)).collect(),
        rewards: v(64),
        next_features: v(64 * FEATURE_DIM),
        next_proprio: v(64 * PROPRIO_DIM),
        masks: vec![1.0; 64],
    };
    for _ in 0..3 {
        agent.update(&b).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("actor.onnx");
    std::fs::write(&model, fastrlap_trainer::export_actor(&agent, 3, "test")).unwrap();

    let mut config = Config::default();
    config.onnxruntime.library = Some(root().join(".ort/libonnxruntime.so.1.31.1"));
    let mut actor = Runtime::init(&config)
        .expect("ONNX Runtime (scripts/setup.sh)")
        .actor(&model)
        .expect("loads");
    assert_eq!(actor.info.version, 3);

    let features = &b.features[..FEATURE_DIM];
    let proprio = &b.proprio[..PROPRIO_DIM];
    let (mean, log_std) = agent.policy(features, proprio).unwrap();
    let ort = actor.run(features, proprio).unwrap();

    f32_file(&dir.path().join("f.in"), features);
    f32_file(&dir.path().join("p.in"), proprio);
    let out = Command::new(root().join(".venv/bin/python"))
        .arg(root().join("tests/python/run_onnx.py"))
        .arg(&model)
        .arg(dir.path())
        .arg(format!(
            "features=1x{FEATURE_DIM}:{}",
            dir.path().join("f.in").display()
        ))
        .arg(format!(
            "proprio=1x{PROPRIO_DIM}:{}",
            dir.path().join("p.in").display()
        ))
        .output()
        .expect("Python in .venv (scripts/setup.sh)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py_mean = read_f32(&dir.path().join("mean.f32"));
    let py_log_std = read_f32(&dir.path().join("log_std.f32"));
    for (name, a, b) in [
        ("trainer/ort mean", &mean[..], &ort.mean[..]),
        ("trainer/ort log_std", &log_std[..], &ort.log_std[..]),
        ("ort/python mean", &ort.mean[..], &py_mean[..]),
        ("ort/python log_std", &ort.log_std[..], &py_log_std[..]),
    ] {
        if let Err(e) = Bound::for_outputs(ACTOR_SUMS, b).check(a, b) {
            panic!("{name}: {e}");
        }
    }
}
