//! `fastrlap-trainer bench`: each target runs and reports its figures as JSON.

use std::process::Command;

fn bench(args: &[&str]) -> serde_json::Value {
    let o = Command::new(env!("CARGO_BIN_EXE_fastrlap-trainer"))
        .arg("bench")
        .args(args)
        .args(["--seconds", "0.2", "--threads", "1", "--json"])
        .env("RUST_LOG", "warn")
        .output()
        .expect("run fastrlap-trainer");
    let (out, err) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(o.status.success(), "{err}");
    serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"))
}

#[test]
fn the_rlpd_and_the_pretraining_benches_report_their_rates() {
    let rlpd = bench(&[]);
    assert!(
        rlpd["actor_updates_per_s"]
            .as_f64()
            .is_some_and(|r| r > 0.0),
        "{rlpd}"
    );
    assert_eq!(rlpd["threads"], 1, "{rlpd}");
    let pretrain = bench(&["pretrain"]);
    assert!(
        pretrain["updates"].as_u64().is_some_and(|n| n >= 1),
        "{pretrain}"
    );
    assert!(
        pretrain["updates_per_s"].as_f64().is_some_and(|r| r > 0.0),
        "{pretrain}"
    );
    assert_eq!(pretrain["batch"], 64, "{pretrain}");
}
