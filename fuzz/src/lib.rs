//! The bodies of the fuzz targets: each hands bytes from outside to one parser the way the
//! project's own code does, and checks what must hold whatever the bytes are: no panic, no
//! memory held beyond the largest valid message, the same result however a stream arrives
//! in pieces, and an error that says what was wrong. Each returns how many messages the
//! parser accepted, so the tests can check that the seed corpus is valid input.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

use fastrlap_link::signing::{ActorVerifier, EstopVerifier};
use fastrlap_link::wire::{
    self, Ack, ActorRelease, EstopOrder, Kind, StepBatch, TelemetryBatch, TrainerStatus,
};

/// A target's body: the number of messages `data` held that its parser accepted.
pub type Target = fn(&[u8]) -> usize;

/// Every target, by the name `cargo fuzz` knows it by (`fuzz/fuzz_targets/NAME.rs`).
pub const TARGETS: &[(&str, Target)] = &[
    ("vesc", vesc),
    ("um7", um7),
    ("nmea", nmea),
    ("ubx", ubx),
    ("joystick", joystick),
    ("wire", wire),
    ("spool", spool),
    ("track", track),
    ("config", config),
    ("recording", recording),
    ("models", models),
    ("camera", camera),
];

/// The public key the wire target verifies signatures with (the seeds are signed by its
/// secret half, [`TEST_SECRET`]).
pub const TEST_SECRET: [u8; 32] = [7; 32];

/// Where the car and trainer receive a stream: in reads of any size. The pieces are 1 to 7
/// bytes long, cycling, so that every packet boundary falls inside a read somewhere.
fn pieces(data: &[u8]) -> impl Iterator<Item = &[u8]> {
    let mut at = 0;
    let mut size = 0;
    std::iter::from_fn(move || {
        if at >= data.len() {
            return None;
        }
        size = size % 7 + 1;
        let end = (at + size).min(data.len());
        let piece = &data[at..end];
        at = end;
        Some(piece)
    })
}

/// What `drain` takes from a fresh decoder `fresh()` once `push` has given it `data` at
/// once, checked to be the same as when `data` arrives in [`pieces`], drained after each.
fn same_in_pieces<D, T: PartialEq + std::fmt::Debug>(
    data: &[u8],
    fresh: impl Fn() -> D,
    push: impl Fn(&mut D, &[u8]),
    drain: impl Fn(&mut D, &mut Vec<T>),
    what: &str,
) -> Vec<T> {
    let (mut whole, mut streamed) = (Vec::new(), Vec::new());
    let mut decoder = fresh();
    push(&mut decoder, data);
    drain(&mut decoder, &mut whole);
    let mut decoder = fresh();
    for piece in pieces(data) {
        push(&mut decoder, piece);
        drain(&mut decoder, &mut streamed);
    }
    assert_eq!(
        whole, streamed,
        "the {what} depend on how the bytes arrived"
    );
    whole
}

fn named(error: &impl std::fmt::Display) {
    assert!(
        !error.to_string().trim().is_empty(),
        "an error without a message"
    );
}

/// VESC packets as the car's driver reads them (replies) and as the device fake reads
/// them (requests).
pub fn vesc(data: &[u8]) -> usize {
    use fastrlap_vesc::packet::{Decoder, MAX_PAYLOAD};
    use fastrlap_vesc::protocol::{Reply, Request};
    let drain = |decoder: &mut Decoder, out: &mut Vec<Vec<u8>>| {
        while let Some(p) = decoder.next_payload() {
            assert!(!p.is_empty() && p.len() <= MAX_PAYLOAD);
            out.push(p);
        }
        assert!(
            decoder.pending() < 3 + MAX_PAYLOAD + 3,
            "{} bytes held",
            decoder.pending()
        );
    };
    let whole = same_in_pieces(data, Decoder::new, Decoder::push, drain, "payloads");
    let mut accepted = 0;
    for p in &whole {
        for parsed in [Reply::parse(p).map(|_| ()), Request::parse(p).map(|_| ())] {
            match parsed {
                Ok(()) => accepted += 1,
                Err(e) => named(&e),
            }
        }
    }
    accepted
}

/// UM7 packets as the IMU driver reads them, and the samples it makes of them.
pub fn um7(data: &[u8]) -> usize {
    use fastrlap_imu::um7::{Decoder, MAX_BATCH, Samples};
    let most = 5 + 4 * MAX_BATCH + 2;
    let drain = |(decoder, samples): &mut (Decoder, Samples), out: &mut Vec<_>| {
        while let Some(p) = decoder.next_packet() {
            assert!(p.registers.len() <= MAX_BATCH);
            if let Some((accel, gyro)) = samples.packet(&p) {
                out.push((accel.map(f64::to_bits), gyro.map(f64::to_bits)));
            }
            out.push(([u64::from(p.address); 3], [p.registers.len() as u64; 3]));
        }
        assert!(decoder.pending() < most, "{} bytes held", decoder.pending());
    };
    let fresh = || (Decoder::default(), Samples::default());
    let push = |(decoder, _): &mut (Decoder, Samples), bytes: &[u8]| decoder.push(bytes);
    same_in_pieces(data, fresh, push, drain, "packets").len()
}

/// NMEA sentences as the GPS driver reads them: lines, then sentences.
pub fn nmea(data: &[u8]) -> usize {
    use fastrlap_gps::nmea::{Lines, parse};
    let mut accepted = 0;
    let mut lines = Lines::default();
    for piece in pieces(data) {
        lines.push(piece, |line| match parse(line) {
            Ok(_) => accepted += 1,
            Err(e) => named(&e),
        });
    }
    accepted
}

/// UBX frames as the GPS driver reads them, and the fixes of its NAV-PVT messages.
pub fn ubx(data: &[u8]) -> usize {
    use fastrlap_gps::ubx::{Decoder, MAX_PAYLOAD, NAV, NAV_PVT, nav_pvt};
    let drain = |decoder: &mut Decoder, out: &mut Vec<(u8, u8, Vec<u8>)>| {
        while let Some(m) = decoder.next_message() {
            assert!(m.2.len() <= MAX_PAYLOAD);
            out.push(m);
        }
        assert!(
            decoder.pending() < 8 + MAX_PAYLOAD,
            "{} bytes held",
            decoder.pending()
        );
    };
    let whole = same_in_pieces(data, Decoder::default, Decoder::push, drain, "frames");
    let mut accepted = 0;
    for (class, id, payload) in &whole {
        if (*class, *id) == (NAV, NAV_PVT) {
            match nav_pvt(payload) {
                Ok(fix) => {
                    assert!(!fix.valid || (fix.lat.is_finite() && fix.lon.is_finite()));
                    accepted += 1;
                }
                Err(e) => named(&e),
            }
        }
    }
    accepted
}

/// Linux joystick events (`struct js_event`, 8 bytes each) applied to the pad's state:
/// axes stay within [-1, 1] whatever the device sends.
pub fn joystick(data: &[u8]) -> usize {
    use fastrlap_joystick::{EVENT_BYTES, JsEvent, MAX_AXES, PadState};
    let mut pad = PadState::default();
    let at = Instant::now();
    let mut events = 0;
    for record in data.chunks_exact(EVENT_BYTES) {
        let record: [u8; EVENT_BYTES] = record.try_into().expect("a whole record");
        pad.apply(JsEvent::from_bytes(record), at);
        events += 1;
    }
    for n in 0..=u8::MAX {
        let axis = pad.axis(n);
        assert!((-1.0..=1.0).contains(&axis), "axis {n} at {axis}");
        assert!(usize::from(n) < MAX_AXES || axis == 0.0);
        let _ = pad.button(n);
    }
    events
}

fn verifier() -> ActorVerifier {
    let key = ed25519_dalek::SigningKey::from_bytes(&TEST_SECRET);
    ActorVerifier::new(key.verifying_key())
}

/// A payload on any of the zenoh keys, taken by the receiver of its kind as it does: the
/// trainer's steps and telemetry, the car's acks, status, actors and e-stop orders.
pub fn wire(data: &[u8]) -> usize {
    let Ok(kind) = wire::kind_of(data) else {
        return 0;
    };
    fn take<T: serde::de::DeserializeOwned>(kind: Kind, data: &[u8]) -> Option<T> {
        wire::decode::<T>(kind, data).map_err(|e| named(&e)).ok()
    }
    let car = "car0";
    let decoded = match kind {
        k if k == Kind::Steps as u8 => take::<StepBatch>(Kind::Steps, data).map(|b| {
            if let Err(e) = b.validate() {
                named(&e);
            }
        }),
        k if k == Kind::Telemetry as u8 => {
            take::<TelemetryBatch>(Kind::Telemetry, data).map(|_| ())
        }
        k if k == Kind::Ack as u8 => take::<Ack>(Kind::Ack, data).map(|_| ()),
        k if k == Kind::Status as u8 => take::<TrainerStatus>(Kind::Status, data).map(|_| ()),
        k if k == Kind::Actor as u8 => take::<ActorRelease>(Kind::Actor, data).map(|r| {
            if let Ok(signature) = <[u8; 64]>::try_from(r.signature.as_slice())
                && let Err(e) = verifier().verify(car, r.version, &r.onnx, &r.sha256, &signature)
            {
                named(&e);
            }
        }),
        k if k == Kind::Estop as u8 => take::<EstopOrder>(Kind::Estop, data).map(|o| {
            let now = o.issued_unix_ms;
            if let Err(e) = EstopVerifier::new(&verifier()).verify(car, &o, now) {
                named(&e);
            }
        }),
        other => {
            named(&wire::decode::<Ack>(Kind::Ack, data).expect_err(&format!("kind {other}")));
            None
        }
    };
    usize::from(decoded.is_some())
}

/// The car's spool and the trainer's step store as read back after a crash: whole frames,
/// then the step batches they hold.
pub fn spool(data: &[u8]) -> usize {
    let (frames, whole) = fastrlap_link::framed::split(data);
    assert!(whole <= data.len());
    frames
        .iter()
        .filter(
            |f| match wire::decode::<StepBatch>(Kind::Steps, &f.payload) {
                Ok(batch) => batch.validate().map_err(|e| named(&e)).is_ok(),
                Err(e) => {
                    named(&e);
                    false
                }
            },
        )
        .count()
}

/// A track file.
pub fn track(data: &[u8]) -> usize {
    let Ok(text) = std::str::from_utf8(data) else {
        return 0;
    };
    match fastrlap_sim::track::Track::parse(text, "fuzz.toml") {
        Ok(_) => 1,
        Err(e) => {
            named(&e);
            0
        }
    }
}

/// A configuration file.
pub fn config(data: &[u8]) -> usize {
    let Ok(text) = std::str::from_utf8(data) else {
        return 0;
    };
    match fastrlap_core::config::Config::parse(text, Path::new("fuzz/fastrlap.toml")) {
        Ok(_) => 1,
        Err(e) => {
            named(&e);
            0
        }
    }
}

/// An MCAP recording (a demo lap, a practice session), with its camera frames.
pub fn recording(data: &[u8]) -> usize {
    let path = Path::new("fuzz.mcap");
    match fastrlap_core::recording::Recording::parse(data, path, None, true) {
        Ok(r) => r.camera_frames + r.states.len() + r.commands.len(),
        Err(e) => {
            named(&e);
            0
        }
    }
}

fn runtime() -> &'static fastrlap_inference::Runtime {
    static RUNTIME: OnceLock<fastrlap_inference::Runtime> = OnceLock::new();
    RUNTIME.get_or_init(|| {
        let mut config = fastrlap_core::config::Config::default();
        if std::env::var_os(fastrlap_inference::ORT_ENV).is_none() {
            let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
            config.onnxruntime.library = Some(root.join(format!(
                ".ort/libonnxruntime.so.{}",
                fastrlap_inference::ORT_VERSION
            )));
        }
        fastrlap_inference::Runtime::init(&config)
            .unwrap_or_else(|e| panic!("the models target needs ONNX Runtime: {e}"))
    })
}

/// A model file, loaded as the encoder and as the actor the way the services load them.
pub fn models(data: &[u8]) -> usize {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let path = dir.path().join("model.onnx");
    std::fs::write(&path, data).expect("the model written");
    let runtime = runtime();
    let mut accepted = 0;
    match runtime.encoder(&path) {
        Ok(_) => accepted += 1,
        Err(e) => named(&e),
    }
    match runtime.actor(&path) {
        Ok(_) => accepted += 1,
        Err(e) => named(&e),
    }
    accepted
}

/// libFuzzer's panic hook aborts on every panic, but zune-jpeg's are caught by
/// `decode_jpeg` and made an error (zune-jpeg 0.4 asserts on some corrupt images): those
/// alone go on to unwind.
fn let_zune_jpeg_panics_unwind() {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let fuzzer = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !info
                .location()
                .is_some_and(|at| at.file().contains("/zune-jpeg-"))
            {
                fuzzer(info);
            }
        }));
    });
}

/// A camera buffer of the format and size the first three bytes choose (MJPEG, YUYV or
/// BGRx; width 2 to 512, height 1 to 256), made into the 128x128 frame.
pub fn camera(data: &[u8]) -> usize {
    use fastrlap_camera::{Converter, Crop, Format, SIZE};
    let_zune_jpeg_panics_unwind();
    let [format, width, height, buffer @ ..] = data else {
        return 0;
    };
    let format = match format % 3 {
        0 => Format::Mjpeg,
        1 => Format::Yuyv,
        _ => Format::Bgrx,
    };
    let (width, height) = (2 * (usize::from(*width) + 1), usize::from(*height) + 1);
    let crop = Crop::centered_square(width, height);
    let mut converter = Converter::new(format, width, height, crop).expect("a valid camera");
    let mut frame = vec![0; SIZE * SIZE * 3];
    match converter.frame(buffer, &mut frame) {
        Ok(()) => 1,
        Err(e) => {
            named(&e);
            0
        }
    }
}
