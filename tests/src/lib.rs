//! Helpers for the end-to-end tests: the project's binaries, a car of one's own per test,
//! models and checkpoints, and a watcher on the bus.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use fastrlap_controller::ControllerArgs;
use fastrlap_core::bus::{Bus, BusSubscriber, Topic, wait};
use fastrlap_core::launch::{CarArgs, CommandLine, ServiceArgs};
pub use fastrlap_core::process::Guarded;
use fastrlap_encoder::EncoderArgs;
use fastrlap_onnx::nets::{ActorWeights, ModelInfo};
use fastrlap_sensors::SensorsArgs;
use fastrlap_trainer::serve::ServeArgs;
use fastrlap_uplink::UplinkArgs;

static NEXT: AtomicU32 = AtomicU32::new(0);

/// The repository root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The path of shipped track `name` (`tracks/NAME.toml`), as an argument.
pub fn track(name: &str) -> String {
    root()
        .join(format!("tracks/{name}.toml"))
        .to_str()
        .expect("utf-8")
        .to_string()
}

/// Checkpoints around outdoor-d, start first (from its demo lap).
pub const OUTDOOR_D_CHECKPOINTS: [[f32; 2]; 6] = [
    [0.0, 0.0],
    [9.7, 1.9],
    [16.4, 8.8],
    [10.4, 15.7],
    [0.8, 14.1],
    [-5.7, 7.0],
];

/// A binary of the workspace (`cargo test --workspace` builds them all).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    let dir = exe.parent().and_then(Path::parent).expect("target folder");
    let path = dir.join(name);
    assert!(
        path.is_file(),
        "{} missing: run cargo test --workspace",
        path.display()
    );
    path
}

/// A car of its own (tests run in parallel) with a config and a scratch folder.
pub struct TestCar {
    pub name: String,
    pub config: PathBuf,
    pub dir: tempfile::TempDir,
}

impl TestCar {
    pub fn new(tag: &str) -> TestCar {
        let name = format!(
            "e{}-{tag}-{}",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::Relaxed)
        );
        let dir = tempfile::tempdir().expect("temp dir");
        let config = dir.path().join("fastrlap.toml");
        let r = root();
        std::fs::write(
            &config,
            format!(
                "[cars.{name}]\nbackend = \"sim\"\nsim_config = {:?}\n\n[onnxruntime]\nlibrary = {:?}\n\n[encoder]\nmodel = {:?}\n",
                r.join("config/sim.toml"),
                r.join(".ort/libonnxruntime.so.1.31.1"),
                r.join("models/encoder.onnx"),
            ),
        )
        .expect("write config");
        TestCar { name, config, dir }
    }

    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.path().join(file)
    }

    /// This car of this config, as every service takes them.
    pub fn target(&self) -> CarArgs {
        CarArgs::new(Some(self.config.clone()), &self.name)
    }

    /// The command line of [`TestCar::target`].
    pub fn args(&self) -> Vec<OsString> {
        CommandLine::new().car(&self.target()).build()
    }

    pub fn bus(&self, node: &str) -> Bus {
        Bus::open(&self.name, node).expect("bus")
    }

    /// The sensors of this car on `track`, on the clock.
    pub fn sensors(&self, track: &str) -> SensorsArgs {
        SensorsArgs {
            target: self.target(),
            track: Some(PathBuf::from(track)),
            seed: 0,
            lockstep: false,
            time_scale: 1.0,
            driver: None,
            laps: None,
            duration: None,
            wait_for_trainer: false,
        }
    }

    pub fn encoder(&self) -> EncoderArgs {
        EncoderArgs {
            target: self.target(),
            model: None,
            lockstep: false,
            state_based: false,
        }
    }

    pub fn controller(&self, actor: &Path, checkpoints: &Path) -> ControllerArgs {
        ControllerArgs {
            target: self.target(),
            actor: actor.to_path_buf(),
            checkpoints: checkpoints.to_path_buf(),
            eval: false,
            seed: 0,
            lockstep: false,
            no_pseudo_resets: false,
            first_step: 0,
        }
    }

    /// Starts the service that `args` are for.
    pub fn spawn<A: ServiceArgs>(&self, args: &A) -> Guarded {
        spawn(
            Command::new(bin(A::BINARY))
                .args(args.to_args())
                .env("RUST_LOG", "warn")
                .stdin(Stdio::null()),
        )
    }

    /// Runs the `fastrlap` CLI with the car's arguments and `extra`; returns stdout.
    pub fn fastrlap(&self, sub: &[&str], extra: &[&str]) -> String {
        let out = Command::new(bin("fastrlap"))
            .args(sub)
            .args(self.args())
            .args(extra)
            .env("RUST_LOG", "warn")
            .output()
            .expect("run fastrlap");
        assert!(
            out.status.success(),
            "fastrlap {sub:?} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// `fastrlap run` on outdoor-d for `minutes` with the goal-seeking actor: its JSON report.
    pub fn run_goal_seeking(&self, minutes: &str) -> serde_json::Value {
        let actor = self.goal_seeking_actor(-0.35, 3.0, 1);
        let cp = self.checkpoints(&OUTDOOR_D_CHECKPOINTS);
        let out = self.fastrlap(
            &["run"],
            &[
                "--track",
                &track("outdoor-d"),
                "--checkpoints",
                cp.to_str().expect("utf-8"),
                "--actor",
                actor.to_str().expect("utf-8"),
                "--minutes",
                minutes,
                "--json",
            ],
        );
        serde_json::from_str(out.trim()).expect("one JSON object")
    }

    /// Writes the scripted goal-seeking actor.
    pub fn goal_seeking_actor(&self, throttle: f32, gain: f32, version: u64) -> PathBuf {
        let path = self.path(&format!("actor-{version}.onnx"));
        let info = ModelInfo {
            version,
            description: "test actor".into(),
        };
        std::fs::write(
            &path,
            ActorWeights::goal_seeking(throttle, gain).to_onnx(&info),
        )
        .expect("write actor");
        path
    }

    /// Writes a checkpoints file.
    pub fn checkpoints(&self, points: &[[f32; 2]]) -> PathBuf {
        let path = self.path("checkpoints.toml");
        fastrlap_practice::checkpoints::Checkpoints {
            format: 1,
            source: "test".into(),
            points: points.to_vec(),
        }
        .save(&path)
        .expect("write checkpoints");
        path
    }
}

/// Starts `command` as a [`Guarded`] child: every process a test starts goes through
/// here, so that a failing test leaves none running (it is stopped when dropped, and when
/// the test's thread ends).
pub fn spawn(command: &mut Command) -> Guarded {
    let program = Path::new(command.get_program());
    let name = program
        .file_name()
        .unwrap_or(program.as_os_str())
        .to_string_lossy()
        .into_owned();
    Guarded::spawn(&name, command).unwrap_or_else(|e| panic!("start {name}: {e}"))
}

/// Stops a child with SIGTERM and checks it exits cleanly.
pub fn stop(mut child: Guarded, name: &str) {
    let _ = child.signal(nix::sys::signal::Signal::SIGTERM);
    let status = child.wait().expect("wait");
    assert!(status.success(), "{name} exited with {status}");
}

/// Waits until `ok` holds, draining `sub` into `seen`, or panics after `timeout`.
pub fn collect_until<T: Topic + Copy>(
    bus: &Bus,
    sub: &BusSubscriber<T>,
    seen: &mut Vec<T>,
    timeout: Duration,
    what: &str,
    mut ok: impl FnMut(&[T]) -> bool,
) {
    let waitset = bus.waitset().expect("waitset");
    let _g = waitset.attach_notification(sub.listener()).expect("attach");
    let start = Instant::now();
    loop {
        sub.clear_events().expect("events");
        while let Some(s) = sub.receive().expect("receive") {
            seen.push(*s.payload());
        }
        if ok(seen) {
            return;
        }
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        wait(&waitset, Duration::from_millis(50)).expect("wait");
    }
}

/// A box-shaped track (walls at |x| <= half_x, |y| <= half_y) with extra TOML appended.
pub fn box_track(dir: &Path, half_x: f64, half_y: f64, extra: &str) -> PathBuf {
    let path = dir.join("box.toml");
    let (x, y) = (half_x, half_y);
    std::fs::write(
        &path,
        format!(
            "format = 1\nname = \"box\"\n[ground]\ncolor = [120, 120, 120]\nfriction = 0.9\ndrag = 0.15\n\
             [start]\npose = [0.0, 0.0, 0.0]\n[route]\nwidth = 1.0\n\
             points = [[0.0, 0.0], [{a}, 0.0], [{a}, {b}], [0.0, {b}]]\n\
             [[walls]]\nclosed = true\nheight = 0.5\ncolor = [200, 40, 40]\n\
             points = [[-{x}, -{y}], [{x}, -{y}], [{x}, {y}], [-{x}, {y}]]\n{extra}",
            a = x / 2.0,
            b = y / 2.0
        ),
    )
    .expect("write track");
    path
}

/// A TCP port nothing listens on now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// A car and a trainer on one loopback port, with a signing key of their own.
pub struct LinkedCar {
    pub car: TestCar,
    pub endpoint: String,
}

impl LinkedCar {
    pub fn new(tag: &str) -> LinkedCar {
        let car = TestCar::new(tag);
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let d = car.dir.path();
        let mut config = std::fs::read_to_string(&car.config).expect("config");
        config += &format!(
            "\n[uplink]\nspool_dir = {:?}\nmodels_dir = {:?}\npublic_key = {:?}\nresend_after_ms = 1000\n\
             [uplink.zenoh]\nconnect = [{endpoint:?}]\n\n\
             [trainer]\nsigning_key = {:?}\ndata_dir = {:?}\npublish_every_s = 1.0\nstart_training = 40\n\
             [trainer.zenoh]\nlisten = [{endpoint:?}]\n",
            d.join("spool"),
            d.join("models"),
            d.join("keys/actor.pub"),
            d.join("keys/actor.key"),
            d.join("trainer"),
        );
        std::fs::write(&car.config, config).expect("write config");
        let out = Command::new(bin("fastrlap-trainer"))
            .args(["keygen", "--config", car.config.to_str().expect("utf-8")])
            .output()
            .expect("run keygen");
        assert!(
            out.status.success(),
            "keygen: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        LinkedCar { car, endpoint }
    }

    /// Starts the service that `args` are for, with its log (at info) in `<binary>.log` of
    /// the car's folder.
    pub fn spawn_logged<A: ServiceArgs>(&self, args: &A) -> Guarded {
        let name = A::BINARY;
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.log_path(name))
            .expect("log file");
        spawn(
            Command::new(bin(name))
                .args(args.to_args())
                .env("RUST_LOG", "info")
                .env("NO_COLOR", "1")
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(log),
        )
    }

    pub fn log_path(&self, name: &str) -> PathBuf {
        self.car.path(&format!("{name}.log"))
    }

    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.log_path(name)).unwrap_or_default()
    }

    /// The trainer of this car, from the car's config.
    pub fn trainer_args(&self) -> ServeArgs {
        ServeArgs::for_car(Some(self.car.config.clone()), self.car.name.clone())
    }

    pub fn trainer(&self, args: &ServeArgs) -> Guarded {
        self.spawn_logged(args)
    }

    pub fn uplink(&self) -> Guarded {
        self.spawn_logged(&UplinkArgs {
            target: self.car.target(),
            connect: Vec::new(),
            spool: None,
            models: None,
            public_key: None,
        })
    }

    /// A zenoh session of the test's own, connected to the trainer's port.
    pub fn session(&self) -> zenoh::Session {
        use zenoh::Wait;
        let mut c = zenoh::Config::default();
        c.insert_json5("mode", "\"peer\"").unwrap();
        c.insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        c.insert_json5("connect/endpoints", &format!("[{:?}]", self.endpoint))
            .unwrap();
        zenoh::open(c).wait().expect("zenoh session")
    }

    /// The steps the trainer stored, in file order.
    pub fn stored_steps(&self) -> Vec<u64> {
        stored_steps(&self.car.path("trainer"), &self.car.name)
    }
}

/// A batch of `car`'s steps numbered `steps`, all zeros: what a test puts on a steps key.
pub fn zero_steps(car: &str, steps: std::ops::Range<u64>) -> fastrlap_link::wire::StepBatch {
    fastrlap_link::wire::StepBatch {
        car: car.to_string(),
        lost_before: 0,
        steps: steps.map(fastrlap_link::wire::WireStep::zeroed).collect(),
    }
}

/// The steps a trainer with data folder `data` stored for `car`, in file order.
pub fn stored_steps(data: &Path, car: &str) -> Vec<u64> {
    let path = data.join(car).join("steps.log");
    let (frames, _) = fastrlap_link::framed::read_all(&path).expect("trainer's steps.log");
    frames
        .iter()
        .flat_map(|f| {
            let b: fastrlap_link::wire::StepBatch =
                fastrlap_link::wire::decode(fastrlap_link::wire::Kind::Steps, &f.payload)
                    .expect("stored batch");
            b.steps.into_iter().map(|s| s.step).collect::<Vec<_>>()
        })
        .collect()
}

/// The trainer's status as it publishes it.
pub struct StatusWatch {
    sub: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    pub last: Option<fastrlap_link::wire::TrainerStatus>,
}

impl StatusWatch {
    pub fn new(session: &zenoh::Session) -> StatusWatch {
        use zenoh::Wait;
        StatusWatch {
            sub: session
                .declare_subscriber(fastrlap_link::keys::TRAINER_STATUS)
                .wait()
                .expect("subscribe status"),
            last: None,
        }
    }

    /// Waits until a status satisfies `ok`, or panics after `timeout` naming `what`.
    pub fn wait_for(
        &mut self,
        timeout: Duration,
        what: &str,
        mut ok: impl FnMut(&fastrlap_link::wire::TrainerStatus) -> bool,
    ) -> fastrlap_link::wire::TrainerStatus {
        let start = Instant::now();
        loop {
            if let Ok(Some(s)) = self.sub.recv_timeout(Duration::from_millis(200)) {
                // Tests put garbage on this key too: only the trainer's statuses count.
                let decoded = fastrlap_link::wire::decode::<fastrlap_link::wire::TrainerStatus>(
                    fastrlap_link::wire::Kind::Status,
                    &s.payload().to_bytes(),
                );
                if let Ok(status) = decoded {
                    let done = ok(&status);
                    self.last = Some(status.clone());
                    if done {
                        return status;
                    }
                }
            }
            assert!(
                start.elapsed() < timeout,
                "timed out waiting for {what}; last status {:?}",
                self.last
            );
        }
    }
}

/// Waits until the lockstep consumers have joined the bus (the encoder the camera, the
/// controller the features), so that the first frame is not missed.
pub fn wait_for_consumers(bus: &Bus, timeout: Duration) {
    use fastrlap_core::messages::{CameraFrame, Features};
    let start = Instant::now();
    while bus.subscriber_count::<Features>().expect("count") == 0
        || bus.subscriber_count::<CameraFrame>().expect("count") == 0
    {
        assert!(start.elapsed() < timeout, "services did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A Foxglove WebSocket client (the `foxglove.websocket.v1` protocol, which foxglove 0.30
/// names `foxglove.sdk.v1`), written from the protocol's description rather than the
/// server's code, to check what a viewer gets.
pub struct FoxgloveClient {
    ws: tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<std::net::TcpStream>>,
    pub server_info: serde_json::Value,
    /// Every channel advertised so far.
    pub channels: Vec<serde_json::Value>,
}

impl Drop for FoxgloveClient {
    /// A closing handshake, so that the server sees a client leave, not a reset.
    fn drop(&mut self) {
        if self.ws.close(None).is_ok() {
            let deadline = Instant::now() + Duration::from_secs(2);
            while Instant::now() < deadline && self.ws.read().is_ok() {}
        }
    }
}

impl FoxgloveClient {
    /// Connects to `addr` (host:port), retrying until `timeout`, and reads the server's
    /// greeting until its info and every channel in `want` (topics) have arrived.
    pub fn connect(addr: &str, want: &[String], timeout: Duration) -> FoxgloveClient {
        use tungstenite::client::IntoClientRequest;
        let start = Instant::now();
        let ws = loop {
            let mut request = format!("ws://{addr}")
                .into_client_request()
                .expect("request");
            // foxglove 0.30's server negotiates only its SDK names (`foxglove.sdk.v1`, the
            // same messages as `foxglove.websocket.v1`, schemas inline); a client offering
            // only the older name is refused with a 400.
            request.headers_mut().insert(
                "Sec-WebSocket-Protocol",
                "foxglove.websocket.v1, foxglove.sdk.v1"
                    .parse()
                    .expect("header"),
            );
            match tungstenite::connect(request) {
                Ok((ws, response)) => {
                    let protocol = response.headers().get("Sec-WebSocket-Protocol");
                    assert_eq!(
                        protocol.and_then(|p| p.to_str().ok()),
                        Some("foxglove.sdk.v1"),
                        "the subprotocol the server chose"
                    );
                    break ws;
                }
                Err(e) => {
                    assert!(start.elapsed() < timeout, "cannot connect to {addr}: {e}");
                    std::thread::sleep(Duration::from_millis(200));
                }
            }
        };
        let mut client = FoxgloveClient {
            ws,
            server_info: serde_json::Value::Null,
            channels: Vec::new(),
        };
        if let tungstenite::stream::MaybeTlsStream::Plain(s) = client.ws.get_mut() {
            s.set_read_timeout(Some(Duration::from_millis(500)))
                .expect("read timeout");
        }
        loop {
            let have = |topic: &String| client.channels.iter().any(|c| c["topic"] == **topic);
            if !client.server_info.is_null() && want.iter().all(have) {
                return client;
            }
            assert!(
                start.elapsed() < timeout,
                "server info {} and channels {:?}: not all of {want:?}",
                client.server_info,
                client
                    .channels
                    .iter()
                    .map(|c| c["topic"].clone())
                    .collect::<Vec<_>>()
            );
            client.read_one();
        }
    }

    /// Reads one frame; notes server info and advertisements; returns a binary frame.
    fn read_one(&mut self) -> Option<Vec<u8>> {
        match self.ws.read() {
            Ok(tungstenite::Message::Text(text)) => {
                let v: serde_json::Value =
                    serde_json::from_str(&text).expect("JSON from the server");
                match v["op"].as_str() {
                    Some("serverInfo") => self.server_info = v,
                    Some("advertise") => {
                        self.channels
                            .extend(v["channels"].as_array().expect("channels").iter().cloned());
                    }
                    _ => {}
                }
                None
            }
            Ok(tungstenite::Message::Binary(data)) => Some(data.to_vec()),
            Ok(_) => None,
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                None
            }
            Err(e) => panic!("the live view's connection failed: {e}"),
        }
    }

    /// The advertised channel of `topic`.
    pub fn channel(&self, topic: &str) -> &serde_json::Value {
        self.channels
            .iter()
            .find(|c| c["topic"] == topic)
            .unwrap_or_else(|| panic!("no channel {topic}"))
    }

    /// Subscribes to `topic` under subscription `id`.
    pub fn subscribe(&mut self, topic: &str, id: u32) {
        let channel = self.channel(topic)["id"].as_u64().expect("channel id");
        let msg = serde_json::json!({
            "op": "subscribe",
            "subscriptions": [{"id": id, "channelId": channel}],
        });
        self.ws
            .send(tungstenite::Message::text(msg.to_string()))
            .expect("send subscribe");
    }

    /// The payload of the next message for subscription `id`: opcode 1, the subscription
    /// id (u32, little-endian), the log time (u64), the message.
    pub fn next_message(&mut self, id: u32, timeout: Duration) -> Vec<u8> {
        let start = Instant::now();
        loop {
            assert!(
                start.elapsed() < timeout,
                "no message for subscription {id}"
            );
            let Some(data) = self.read_one() else {
                continue;
            };
            if data.len() >= 13
                && data[0] == 1
                && u32::from_le_bytes(data[1..5].try_into().expect("4 bytes")) == id
            {
                return data[13..].to_vec();
            }
        }
    }
}
