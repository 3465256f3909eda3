//! The services on the ONNX Runtime releases they support: the oldest (1.20.1, the age of
//! JetPack's GPU builds) and the one the project is tested against (1.31.1), each from its
//! PyPI wheel; and a requested execution provider the library lacks stops the service.

use std::process::Command;

use fastrlap_e2e::{TestCar, bin, root};

/// Points the car's config at another runtime library and execution providers.
fn use_onnxruntime(car: &TestCar, version: &str, providers: &str) {
    let text = std::fs::read_to_string(&car.config).expect("config");
    let library = root().join(format!(".ort/libonnxruntime.so.{version}"));
    assert!(
        library.is_file(),
        "{} missing: run scripts/setup.sh",
        library.display()
    );
    let text = text.replace(
        "[onnxruntime]\n",
        &format!("[onnxruntime]\nexecution_providers = {providers}\n# {version}\n"),
    );
    let text = text
        .lines()
        .map(|l| {
            if l.starts_with("library = ") {
                format!("library = {library:?}")
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    std::fs::write(&car.config, text).expect("write config");
}

#[test]
fn the_loop_runs_on_onnxruntime_1_20_and_1_31() {
    for version in ["1.20.1", "1.31.1"] {
        let car = TestCar::new("ort");
        use_onnxruntime(&car, version, "[\"cpu\"]");
        let r = car.run_goal_seeking("0.1");
        let out = r.to_string();
        let frames = r["frames"].as_f64().expect("frames");
        let answered = r["commands"].as_f64().unwrap() - r["stop_commands"].as_f64().unwrap();
        assert!(frames >= 50.0, "ONNX Runtime {version}: {out}");
        assert!(
            answered >= frames - 1.0,
            "ONNX Runtime {version}: {answered} commands for {frames} frames"
        );
        assert!(
            r["distance_m"].as_f64().unwrap() > 5.0,
            "ONNX Runtime {version}: the actor drove: {out}"
        );
    }
}

/// A new actor replaces the old one every few seconds of practice, each with a session of
/// its own: a session given up must leave nothing behind, on either release. A session holds
/// the actor's 0.7 MB of weights; the heap swings by megabytes between sessions, which the
/// trend (Theil-Sen over the swaps) does not follow.
#[test]
fn an_actor_replaced_leaves_no_memory_behind_on_onnxruntime_1_20_and_1_31() {
    for version in ["1.20.1", "1.31.1"] {
        let car = TestCar::new("swap");
        use_onnxruntime(&car, version, "[\"cpu\"]");
        let out = car.fastrlap(&["bench", "actor-swap"], &["--swaps", "600", "--json"]);
        let r: serde_json::Value = serde_json::from_str(&out).expect("JSON");
        let trend = r["anon_trend_kib_per_1000"].as_f64().expect("trend");
        let (warm, last) = (r["anon_mib_warm"].as_f64(), r["anon_mib_last"].as_f64());
        assert!(
            trend < 2000.0,
            "ONNX Runtime {version}: the heap trends up {trend:.0} KiB per 1,000 actors: {out}"
        );
        assert!(
            last.unwrap() < warm.unwrap() + 16.0,
            "ONNX Runtime {version}: {out}"
        );
        assert!(r["library"].as_str().unwrap().ends_with(version), "{out}");
    }
}

#[test]
fn a_requested_provider_the_library_lacks_stops_the_service_naming_it() {
    for provider in ["cuda", "tensorrt"] {
        let car = TestCar::new("ep");
        use_onnxruntime(&car, "1.31.1", &format!("[{provider:?}, \"cpu\"]"));
        let out = Command::new(bin("fastrlap-encoder"))
            .args(car.args())
            .env("RUST_LOG", "off")
            .output()
            .expect("run fastrlap-encoder");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success(),
            "{provider}: started anyway: {stderr}"
        );
        assert!(
            stderr.contains(&format!("execution provider {provider} was requested")),
            "{provider}: {stderr}"
        );
    }
}
