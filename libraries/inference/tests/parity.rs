//! Every exported model gives the same outputs in ort, in Python's onnxruntime and in the
//! reference forward pass; bad models are refused with a clear message.

use std::path::{Path, PathBuf};
use std::process::Command;

use fastrlap_core::config::Config;
use fastrlap_inference::{InferenceError, Runtime};
use fastrlap_onnx::nets::{
    ActorWeights, ENCODER_CHANNELS, EncoderWeights, FEATURES, IMAGE_SIZE, ModelInfo, PROPRIO,
};
use fastrlap_onnx::rounding::{ACTOR_SUMS, Bound, ENCODER_SUMS};
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn runtime() -> Runtime {
    let mut config = Config::default();
    config.onnxruntime.library = Some(root().join(".ort/libonnxruntime.so.1.31.1"));
    Runtime::init(&config).expect("ONNX Runtime (run scripts/setup.sh)")
}

fn info(version: u64) -> ModelInfo {
    ModelInfo {
        version,
        description: "test model".into(),
    }
}

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    (0..n).map(|_| rng.random::<f32>()).collect()
}

fn write_f32(path: &Path, v: &[f32]) {
    std::fs::write(
        path,
        v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>(),
    )
    .unwrap();
}

fn read_f32(path: &Path) -> Vec<f32> {
    std::fs::read(path)
        .expect("python output")
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Outputs of `model` in Python's onnxruntime for `inputs` (name, shape, values).
fn python(model: &Path, inputs: &[(&str, &[usize], &[f32])], outputs: &[&str]) -> Vec<Vec<f32>> {
    let dir = tempfile::tempdir().unwrap();
    let mut args = vec![
        root()
            .join("tests/python/run_onnx.py")
            .to_str()
            .unwrap()
            .to_string(),
        model.to_str().unwrap().to_string(),
        dir.path().to_str().unwrap().to_string(),
    ];
    for (name, shape, data) in inputs {
        let file = dir.path().join(format!("{name}.in"));
        write_f32(&file, data);
        let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
        args.push(format!("{name}={}:{}", dims.join("x"), file.display()));
    }
    let out = Command::new(root().join(".venv/bin/python"))
        .args(&args)
        .output()
        .expect("Python in .venv (run scripts/setup.sh)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    outputs
        .iter()
        .map(|o| read_f32(&dir.path().join(format!("{o}.f32"))))
        .collect()
}

/// `ours` within float32's bound of `want` for outputs behind `sums` terms of sums: ONNX
/// Runtime's kernels sum in an order that follows the CPU, the reference in its own.
fn assert_close(what: &str, ours: &[f32], want: &[f32], sums: usize) {
    if let Err(e) = Bound::for_outputs(sums, want).check(ours, want) {
        panic!("{what}: {e}");
    }
}

/// Random frames of `seed` through `encoder` (ort) and through Python's onnxruntime:
/// (frames, ort's features, Python's), checked to be features and not all zero.
fn encoder_in_ort_and_python(
    encoder: &mut fastrlap_inference::Encoder,
    path: &Path,
    seed: u64,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let frames = random(ENCODER_CHANNELS * IMAGE_SIZE * IMAGE_SIZE, seed);
    encoder.input_mut().copy_from_slice(&frames);
    let ours = encoder.run().expect("runs").to_vec();
    let mut py = python(
        path,
        &[(
            "frames",
            &[1, ENCODER_CHANNELS, IMAGE_SIZE, IMAGE_SIZE],
            &frames,
        )],
        &["features"],
    );
    assert_eq!(ours.len(), FEATURES);
    assert!(ours.iter().any(|v| *v > 0.0), "features are not all zero");
    (frames, ours, py.remove(0))
}

#[test]
fn encoder_matches_in_ort_python_and_reference() {
    let rt = runtime();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("encoder.onnx");
    let weights = EncoderWeights::random(3);
    std::fs::write(&path, weights.to_onnx(&info(7))).unwrap();
    let mut encoder = rt.encoder(&path).expect("encoder loads");
    assert_eq!(encoder.info.version, 7);
    assert_eq!(weights.parameters(), 2592 + 32 + 3 * (9216 + 32));

    for seed in [1, 2] {
        let (frames, ours, py) = encoder_in_ort_and_python(&mut encoder, &path, seed);
        let reference = weights.forward(&frames);
        assert_close("ort vs Python onnxruntime", &ours, &py, ENCODER_SUMS);
        assert_close("ort vs the reference", &ours, &reference, ENCODER_SUMS);
    }
}

#[test]
fn actor_matches_in_ort_python_and_reference() {
    let rt = runtime();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("actor.onnx");
    let weights = ActorWeights::random(5);
    std::fs::write(&path, weights.to_onnx(&info(12))).unwrap();
    let mut actor = rt.actor(&path).expect("actor loads");
    assert_eq!(actor.info.version, 12);
    for seed in [10, 11, 12] {
        let features = random(FEATURES, seed)
            .iter()
            .map(|v| v * 3.0)
            .collect::<Vec<_>>();
        let proprio = random(PROPRIO, seed + 100)
            .iter()
            .map(|v| v * 4.0 - 2.0)
            .collect::<Vec<_>>();
        let ours = actor.run(&features, &proprio).expect("runs");
        let (mean, log_std) = weights.forward(&features, &proprio);
        let py = python(
            &path,
            &[
                ("features", &[1, FEATURES], &features),
                ("proprio", &[1, PROPRIO], &proprio),
            ],
            &["mean", "log_std"],
        );
        assert_close("mean, ort vs Python", &ours.mean, &py[0], ACTOR_SUMS);
        assert_close("log-std, ort vs Python", &ours.log_std, &py[1], ACTOR_SUMS);
        assert_close("mean, ort vs the reference", &ours.mean, &mean, ACTOR_SUMS);
        assert_close(
            "log-std, ort vs the reference",
            &ours.log_std,
            &log_std,
            ACTOR_SUMS,
        );
    }
}

fn refused(result: Result<impl Sized, InferenceError>) -> String {
    match result {
        Ok(_) => panic!("a bad model was accepted"),
        Err(e) => e.to_string(),
    }
}

/// The encoder the project ships (models/encoder.onnx, the default in config/fastrlap.toml)
/// keeps the contract and computes the same in ort and in Python's onnxruntime.
#[test]
fn the_shipped_encoder_loads_in_ort_and_python() {
    let rt = runtime();
    let path = root().join("models/encoder.onnx");
    let mut encoder = rt.encoder(&path).expect("the shipped encoder loads");
    assert!(
        encoder.info.description.contains("pre-training"),
        "the shipped encoder is the pre-trained one: {}",
        encoder.info.description
    );
    let card = std::fs::read_to_string(root().join("models/encoder.md")).unwrap();
    assert!(
        card.contains(&encoder.info.sha256),
        "models/encoder.md names the file's SHA-256 {}",
        encoder.info.sha256
    );
    let (_, ours, py) = encoder_in_ort_and_python(&mut encoder, &path, 4);
    assert_close("ort vs Python onnxruntime", &ours, &py, ENCODER_SUMS);
}

#[test]
fn bad_models_are_refused_clearly() {
    let rt = runtime();
    let dir = tempfile::tempdir().unwrap();
    let encoder = dir.path().join("encoder.onnx");
    let actor = dir.path().join("actor.onnx");
    std::fs::write(&encoder, EncoderWeights::random(1).to_onnx(&info(1))).unwrap();
    std::fs::write(&actor, ActorWeights::random(1).to_onnx(&info(1))).unwrap();

    // Wrong shapes: an actor where an encoder is expected, and the reverse.
    let e = refused(rt.encoder(&actor));
    assert!(
        e.contains("inputs are [") && e.contains("expected [frames"),
        "{e}"
    );
    let e = refused(rt.actor(&encoder));
    assert!(e.contains("expected [features"), "{e}");

    // Truncated.
    let bytes = std::fs::read(&actor).unwrap();
    let cut = dir.path().join("cut.onnx");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = refused(rt.actor(&cut));
    assert!(e.contains("cut.onnx"), "{e}");

    // Not ONNX at all.
    let junk = dir.path().join("junk.onnx");
    std::fs::write(&junk, b"this is not a model").unwrap();
    let e = refused(rt.actor(&junk));
    assert!(e.contains("junk.onnx"), "{e}");

    // Missing.
    let e = refused(rt.encoder(&dir.path().join("none.onnx")));
    assert!(e.contains("none.onnx: cannot read"), "{e}");
}

#[test]
fn a_missing_library_is_a_clear_error() {
    let mut config = Config::default();
    config.onnxruntime.library = Some(PathBuf::from("/nonexistent/libonnxruntime.so"));
    // Tests run in the crate's folder, which has no .ort of its own; the environment
    // variable, if set, may name a real library.
    if std::env::var_os("ORT_DYLIB_PATH").is_none() {
        let e = Runtime::init(&config).expect_err("no library").to_string();
        assert!(
            e.contains("/nonexistent/libonnxruntime.so") && e.contains("scripts/setup.sh"),
            "{e}"
        );
        eprintln!("{e}");
    }
}
