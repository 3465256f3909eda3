//! The link between cars and the trainer over mutual TLS, as set up with the CLI (keygen,
//! enroll): without a certificate of the trainer's CA no client gets through (this crate's
//! zenoh, and Python's eclipse-zenoh as an independent one), and an enrolled car can use
//! its own keys only. A setup that would send the link in the clear beyond this machine
//! is refused at start.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fastrlap_e2e::{Guarded, bin, free_port, root, stop, stored_steps, zero_steps};
use fastrlap_link::keys;
use fastrlap_link::wire::{self, Ack, Kind};
use zenoh::Wait;

struct Site {
    dir: tempfile::TempDir,
    config: PathBuf,
    endpoint: String,
}

impl Site {
    /// A trainer's config for cars `a` and `b` on a TLS port of loopback, and its keys.
    fn new() -> Site {
        let dir = tempfile::tempdir().unwrap();
        let endpoint = format!("tls/127.0.0.1:{}", free_port());
        let config = dir.path().join("fastrlap.toml");
        let d = dir.path();
        std::fs::write(
            &config,
            format!(
                "[cars.a]\nbackend = \"sim\"\n[cars.b]\nbackend = \"sim\"\n\n\
                 [trainer]\nsigning_key = \"keys/actor.key\"\ndata_dir = {:?}\n\
                 start_training = 1000000\n\n[trainer.zenoh]\nlisten = [{endpoint:?}]\n\
                 tls = {{ root_ca = \"keys/ca.crt\", cert = \"keys/trainer.crt\", key = \"keys/trainer.key\" }}\n",
                d.join("trainer"),
            ),
        )
        .unwrap();
        let site = Site {
            dir,
            config,
            endpoint,
        };
        site.trainer_cli(&["keygen"]);
        site
    }

    fn path(&self, p: &str) -> PathBuf {
        self.dir.path().join(p)
    }

    fn trainer_cli(&self, args: &[&str]) -> String {
        let out = Command::new(bin("fastrlap-trainer"))
            .args(args)
            .arg("--config")
            .arg(&self.config)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "fastrlap-trainer {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// `enroll --car NAME --out DIR`; the car's (certificate, key) and its CA.
    fn enroll(&self, car: &str) -> Identity {
        let out = self.path(car);
        self.trainer_cli(&["enroll", "--car", car, "--out", out.to_str().unwrap()]);
        Identity {
            root_ca: out.join("ca.crt"),
            cert: Some((
                out.join(format!("{car}.crt")),
                out.join(format!("{car}.key")),
            )),
        }
    }

    fn serve(&self) -> Trainer {
        let log = std::fs::File::create(self.path("trainer.log")).unwrap();
        let child = fastrlap_e2e::spawn(
            Command::new(bin("fastrlap-trainer"))
                .args(["serve", "--car", "a", "--car", "b", "--config"])
                .arg(&self.config)
                .env("RUST_LOG", "info")
                .env("NO_COLOR", "1")
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(log),
        );
        Trainer(child)
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.path("trainer.log")).unwrap_or_default()
    }
}

/// The trainer's process (stopped when dropped, should the test fail first).
struct Trainer(Guarded);

impl Trainer {
    fn stop(self) {
        stop(self.0, "trainer");
    }
}

/// What a client shows: the CA it trusts, and its certificate and key if it has one.
#[derive(Clone)]
struct Identity {
    root_ca: PathBuf,
    cert: Option<(PathBuf, PathBuf)>,
}

fn client(endpoint: &str, id: &Identity) -> zenoh::Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: &str| c.insert_json5(k, v).unwrap();
    let s = |p: &Path| format!("{:?}", p.to_str().unwrap());
    set(&mut c, "mode", "\"client\"");
    set(&mut c, "scouting/multicast/enabled", "false");
    set(&mut c, "connect/endpoints", &format!("[{endpoint:?}]"));
    set(
        &mut c,
        "transport/link/tls/root_ca_certificate",
        &s(&id.root_ca),
    );
    if let Some((cert, key)) = &id.cert {
        set(&mut c, "transport/link/tls/connect_certificate", &s(cert));
        set(&mut c, "transport/link/tls/connect_private_key", &s(key));
        set(&mut c, "transport/link/tls/enable_mtls", "true");
    }
    zenoh::open(c).wait()
}

/// Python's eclipse-zenoh tries the same: Ok(()) when it got a session.
fn python_client(endpoint: &str, id: &Identity) -> Result<(), String> {
    let mut cmd = Command::new(root().join(".venv/bin/python"));
    cmd.arg(root().join("tests/python/zenoh_client.py"))
        .arg(endpoint)
        .arg(&id.root_ca);
    if let Some((cert, key)) = &id.cert {
        cmd.arg(cert).arg(key);
    }
    let out = cmd
        .output()
        .expect("Python in .venv with eclipse-zenoh (scripts/setup.sh)");
    let said =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    match out.status.code() {
        Some(0) => Ok(()),
        Some(3) => Err(said),
        _ => panic!("zenoh_client.py failed: {said}"),
    }
}

fn wait_until(timeout: Duration, what: &str, mut ok: impl FnMut() -> bool) {
    let start = Instant::now();
    while !ok() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn batch(car: &str, steps: std::ops::Range<u64>) -> Vec<u8> {
    wire::encode(Kind::Steps, &zero_steps(car, steps), false)
}

fn acks(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
) -> Vec<Ack> {
    std::iter::from_fn(|| sub.try_recv().ok().flatten())
        .filter_map(|s| wire::decode::<Ack>(Kind::Ack, &s.payload().to_bytes()).ok())
        .collect()
}

#[test]
fn only_enrolled_cars_get_through_and_each_only_to_its_own_keys() {
    let site = Site::new();
    let a = site.enroll("a");
    let b = site.enroll("b");
    // A car enrolled by another trainer: the same name, a certificate of another CA.
    let elsewhere = Site::new();
    let foreign = elsewhere.enroll("a");
    let trainer = site.serve();
    let endpoint = site.endpoint.clone();
    let address = endpoint.trim_start_matches("tls/").to_string();
    wait_until(Duration::from_secs(60), "the trainer's port", || {
        std::net::TcpStream::connect(&address).is_ok()
    });

    // Who gets a session: an enrolled car does (with either implementation); a client
    // without a certificate, or with one of another CA, does not.
    let no_cert = Identity {
        root_ca: a.root_ca.clone(),
        cert: None,
    };
    let foreign_trusting_us = Identity {
        root_ca: a.root_ca.clone(),
        ..foreign.clone()
    };
    python_client(&endpoint, &a).expect("eclipse-zenoh with car a's bundle");
    for (who, id) in [
        ("no certificate", &no_cert),
        ("another CA's certificate", &foreign_trusting_us),
        ("another CA's certificate and CA", &foreign),
    ] {
        assert!(
            client(&endpoint, id).is_err(),
            "a zenoh client with {who} got a session"
        );
        let refused = python_client(&endpoint, id);
        assert!(refused.is_err(), "eclipse-zenoh with {who} got a session");
    }

    let session_a = client(&endpoint, &a).expect("car a's session");
    let session_b = client(&endpoint, &b).expect("car b's session");
    let acks_a = session_a.declare_subscriber(keys::ack("a")).wait().unwrap();
    // Car b listens to a's acks and telemetry, and its own acks.
    let b_spies = [keys::ack("a"), keys::telemetry("a")]
        .map(|k| session_b.declare_subscriber(k).wait().unwrap());
    let acks_b = session_b.declare_subscriber(keys::ack("b")).wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));

    // Car b poses as a: refused at the trainer's door, and the refusal logged.
    let forged = session_b
        .declare_publisher(keys::steps("a"))
        .wait()
        .unwrap();
    wait_until(
        Duration::from_secs(30),
        "the trainer to log the refusal",
        || {
            forged.put(batch("a", 500..510)).wait().unwrap();
            site.log()
                .contains("access control refused a put on fastrlap/a/steps")
        },
    );
    // What the cars put under their own names arrives, and is acknowledged to them alone.
    let steps_a = session_a
        .declare_publisher(keys::steps("a"))
        .wait()
        .unwrap();
    let steps_b = session_b
        .declare_publisher(keys::steps("b"))
        .wait()
        .unwrap();
    let telemetry_a = session_a
        .declare_publisher(keys::telemetry("a"))
        .wait()
        .unwrap();
    let (mut got_a, mut got_b) = (Vec::new(), Vec::new());
    wait_until(Duration::from_secs(30), "the trainer's acks", || {
        steps_a.put(batch("a", 0..10)).wait().unwrap();
        steps_b.put(batch("b", 0..5)).wait().unwrap();
        telemetry_a.put(b"not telemetry".to_vec()).wait().unwrap();
        std::thread::sleep(Duration::from_millis(300));
        got_a.extend(acks(&acks_a));
        got_b.extend(acks(&acks_b));
        got_a.iter().any(|a| a.through == 9) && got_b.iter().any(|a| a.through == 4)
    });
    for spy in &b_spies {
        assert!(
            spy.try_recv().unwrap().is_none(),
            "car b heard {} of car a",
            spy.key_expr()
        );
    }
    trainer.stop();
    let data = site.path("trainer");
    assert_eq!(stored_steps(&data, "a"), (0..10).collect::<Vec<_>>());
    assert_eq!(stored_steps(&data, "b"), (0..5).collect::<Vec<_>>());
}

/// The trainer listening on every interface over plain TCP does not start, and says how
/// to set up TLS.
#[test]
fn plain_tcp_beyond_loopback_is_refused_at_start() {
    let site = Site::new();
    let listen = format!("tcp/0.0.0.0:{}", free_port());
    let out = Command::new(bin("fastrlap-trainer"))
        .args(["serve", "--car", "a", "--listen", &listen, "--config"])
        .arg(&site.config)
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the trainer started: {said}");
    for part in [
        listen.as_str(),
        "[trainer.zenoh]",
        "fastrlap-trainer enroll",
        "allow_insecure = true",
    ] {
        assert!(said.contains(part), "no {part:?} in: {said}");
    }
}
