//! What travels on the fastrlap zenoh keys: an 8-byte header (magic, format version, kind,
//! codec), then the message in postcard, optionally LZ4-compressed. Decoding checks
//! everything a sender controls, so garbage is refused with a reason and never panics.

use fastrlap_core::messages::{FEATURE_DIM, PROPRIO_DIM, StepRecord, TelemetryEvent};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

const MAGIC: &[u8; 4] = b"FRLP";
/// Steps whose updates a paced trainer may still owe when it reports itself caught up, so
/// that it keeps training while the car's next steps travel to it.
pub const PACED_LEAD_STEPS: u64 = 10;

/// Format version; a receiver refuses any other.
pub const VERSION: u8 = 1;
const HEADER: usize = 8;
/// Largest message accepted after decompression (an actor is about 1 MB).
pub const MAX_MESSAGE: usize = 64 << 20;
/// Most steps in one batch.
pub const MAX_BATCH_STEPS: usize = fastrlap_core::config::MAX_BATCH_STEPS;

/// Which message a payload holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    Steps = 1,
    Telemetry = 2,
    Ack = 3,
    Actor = 4,
    Status = 5,
    Estop = 6,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
enum Codec {
    Plain = 0,
    Lz4 = 1,
}

/// Why a payload was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    #[error("{0} bytes: too short for a fastrlap message")]
    Short(usize),
    #[error("not a fastrlap message (bad magic)")]
    Magic,
    #[error("format version {0}, this build reads version {VERSION}")]
    Version(u8),
    #[error("a {got:?} message where a {want:?} was expected")]
    Kind { got: u8, want: Kind },
    #[error("unknown codec {0}")]
    Codec(u8),
    #[error("decompressed size {0} is over the limit")]
    TooLarge(usize),
    #[error("cannot decompress: {0}")]
    Decompress(String),
    #[error("cannot decode the message: {0}")]
    Decode(String),
    #[error("invalid message: {0}")]
    Invalid(String),
}

/// Encodes `message` as a `kind` payload.
pub fn encode<T: Serialize>(kind: Kind, message: &T, compress: bool) -> Vec<u8> {
    // Serialising plain structs of numbers, strings and vectors cannot fail.
    let body = postcard::to_allocvec(message).expect("postcard serialises plain data");
    let mut out = Vec::with_capacity(HEADER + body.len());
    out.extend_from_slice(MAGIC);
    out.push(VERSION);
    out.push(kind as u8);
    if compress {
        out.push(Codec::Lz4 as u8);
        out.push(0);
        out.extend_from_slice(&lz4_flex::compress_prepend_size(&body));
    } else {
        out.push(Codec::Plain as u8);
        out.push(0);
        out.extend_from_slice(&body);
    }
    out
}

/// The kind of a payload, after checking its header.
pub fn kind_of(payload: &[u8]) -> Result<u8, WireError> {
    if payload.len() < HEADER {
        return Err(WireError::Short(payload.len()));
    }
    if &payload[..4] != MAGIC {
        return Err(WireError::Magic);
    }
    if payload[4] != VERSION {
        return Err(WireError::Version(payload[4]));
    }
    Ok(payload[5])
}

/// Decodes a `kind` payload.
pub fn decode<T: DeserializeOwned>(kind: Kind, payload: &[u8]) -> Result<T, WireError> {
    let got = kind_of(payload)?;
    if got != kind as u8 {
        return Err(WireError::Kind { got, want: kind });
    }
    let body = &payload[HEADER..];
    let plain;
    let body = match payload[6] {
        c if c == Codec::Plain as u8 => body,
        c if c == Codec::Lz4 as u8 => {
            let Some(size) = body.get(..4) else {
                return Err(WireError::Short(payload.len()));
            };
            let size = u32::from_le_bytes(size.try_into().expect("4 bytes")) as usize;
            if size > MAX_MESSAGE {
                return Err(WireError::TooLarge(size));
            }
            plain = lz4_flex::decompress_size_prepended(body)
                .map_err(|e| WireError::Decompress(e.to_string()))?;
            &plain
        }
        c => return Err(WireError::Codec(c)),
    };
    let (message, rest) =
        postcard::take_from_bytes(body).map_err(|e| WireError::Decode(e.to_string()))?;
    if !rest.is_empty() {
        return Err(WireError::Decode(format!(
            "{} bytes after the end of the message",
            rest.len()
        )));
    }
    Ok(message)
}

/// Logs refused payloads (one line each, then every power of two) without letting a
/// flood of garbage flood the log.
#[derive(Debug, Default)]
pub struct Refusals {
    count: u64,
}

impl Refusals {
    pub fn refuse(&mut self, key: &str, why: &dyn std::fmt::Display) {
        self.count += 1;
        if self.count <= 20 || self.count.is_power_of_two() {
            tracing::warn!(key, refused = self.count, "refused a message: {why}");
        }
    }

    /// Payloads refused so far.
    pub fn count(&self) -> u64 {
        self.count
    }
}

/// One [`StepRecord`] on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WireStep {
    pub step: u64,
    pub episode: u64,
    pub frame_seq: u64,
    pub capture_ns: u64,
    pub sensor_time_ns: u64,
    pub actor_version: u64,
    pub features: Vec<f32>,
    pub proprio: Vec<f32>,
    pub action: [f32; 2],
    pub reward: f32,
    pub flags: u32,
    pub checkpoint: u32,
}

impl WireStep {
    /// Step `step` with every value zero and its frame numbered alike: for tests and tools
    /// that count, store or replay steps rather than learn from them.
    pub fn zeroed(step: u64) -> WireStep {
        WireStep {
            step,
            episode: 0,
            frame_seq: step,
            capture_ns: 0,
            sensor_time_ns: 0,
            actor_version: 0,
            features: vec![0.0; FEATURE_DIM],
            proprio: vec![0.0; PROPRIO_DIM],
            action: [0.0; 2],
            reward: 0.0,
            flags: 0,
            checkpoint: 0,
        }
    }
}

impl From<&StepRecord> for WireStep {
    fn from(r: &StepRecord) -> Self {
        WireStep {
            step: r.step,
            episode: r.episode,
            frame_seq: r.stamp.seq,
            capture_ns: r.stamp.capture_ns,
            sensor_time_ns: r.sensor_time_ns,
            actor_version: r.actor_version,
            features: r.features.to_vec(),
            proprio: r.proprio.to_vec(),
            action: r.action,
            reward: r.reward,
            flags: r.flags,
            checkpoint: r.checkpoint,
        }
    }
}

/// Consecutive steps of one car.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepBatch {
    pub car: String,
    /// Steps just before the first that the car lost (before the uplink saw them) and will
    /// never send: the trainer counts them as lost, not as missing.
    pub lost_before: u64,
    pub steps: Vec<WireStep>,
}

impl StepBatch {
    /// First and last step.
    pub fn range(&self) -> (u64, u64) {
        let first = self.steps.first().map_or(0, |s| s.step);
        let last = self.steps.last().map_or(0, |s| s.step);
        (first, last)
    }

    /// Refuses what the trainer must not learn from: empty, gapped or oversized batches,
    /// wrong dimensions, values that are not finite.
    pub fn validate(&self) -> Result<(), WireError> {
        let invalid = |m: String| Err(WireError::Invalid(m));
        if self.steps.is_empty() || self.steps.len() > MAX_BATCH_STEPS {
            return invalid(format!("{} steps in a batch", self.steps.len()));
        }
        if self.lost_before > self.steps[0].step {
            return invalid(format!(
                "{} steps lost before step {}",
                self.lost_before, self.steps[0].step
            ));
        }
        for (i, s) in self.steps.iter().enumerate() {
            if self.steps[0].step.checked_add(i as u64) != Some(s.step) {
                return invalid(format!("step {} out of order in the batch", s.step));
            }
            if s.features.len() != FEATURE_DIM || s.proprio.len() != PROPRIO_DIM {
                return invalid(format!(
                    "step {}: {} features and {} proprio values, expected {FEATURE_DIM} and {PROPRIO_DIM}",
                    s.step,
                    s.features.len(),
                    s.proprio.len()
                ));
            }
            let finite = s
                .features
                .iter()
                .chain(&s.proprio)
                .chain(&s.action)
                .chain(std::iter::once(&s.reward))
                .all(|v| v.is_finite());
            if !finite {
                return invalid(format!("step {}: a value is not finite", s.step));
            }
        }
        Ok(())
    }
}

/// One [`TelemetryEvent`] on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WireTelemetry {
    pub capture_ns: u64,
    pub sensor_time_ns: u64,
    pub kind: u32,
    pub index: i64,
    pub value: f64,
    pub text: String,
}

impl From<&TelemetryEvent> for WireTelemetry {
    fn from(t: &TelemetryEvent) -> Self {
        WireTelemetry {
            capture_ns: t.stamp.capture_ns,
            sensor_time_ns: t.sensor_time_ns,
            kind: t.kind,
            index: t.index,
            value: t.value,
            text: t.text().to_string(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TelemetryBatch {
    pub car: String,
    pub events: Vec<WireTelemetry>,
}

/// The trainer has stored every step of `car` up to and including `through`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ack {
    pub car: String,
    pub through: u64,
}

/// A signed actor for one car (see [`crate::signing`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActorRelease {
    pub car: String,
    pub version: u64,
    pub sha256: [u8; 32],
    pub signature: Vec<u8>,
    pub onnx: Vec<u8>,
}

/// An e-stop latch or release for one car from the trainer's machine, signed with the
/// trainer's key (see [`crate::signing::EstopSigner`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EstopOrder {
    pub car: String,
    /// Latch (true) or release.
    pub latch: bool,
    /// When it was issued, ms since the Unix epoch: the car refuses stale and replayed
    /// orders.
    pub issued_unix_ms: u64,
    pub why: String,
    pub signature: Vec<u8>,
}

/// What the trainer knows of one car.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CarStatus {
    pub car: String,
    /// Distinct steps stored.
    pub steps: u64,
    /// Every step up to this one is stored (the acknowledgement).
    pub through: Option<u64>,
    /// The trainer has done every update it owes for the steps it has but the last
    /// [`PACED_LEAD_STEPS`] (always, unless it keeps a fixed number of updates per step).
    pub caught_up: bool,
    /// Steps that arrived again and were dropped.
    pub duplicates: u64,
    /// Steps the car declared lost (never reached its uplink).
    pub lost: u64,
    /// Bytes received on the steps key.
    pub bytes: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerStatus {
    pub updates: u64,
    pub actor_version: u64,
    /// Payloads refused on any key.
    pub refused: u64,
    pub cars: Vec<CarStatus>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(first: u64, n: usize) -> StepBatch {
        StepBatch {
            car: "sim".into(),
            lost_before: 0,
            steps: (0..n as u64)
                .map(|i| WireStep {
                    step: first + i,
                    episode: 0,
                    frame_seq: first + i,
                    capture_ns: 1,
                    sensor_time_ns: 2,
                    actor_version: 0,
                    features: vec![if i % 3 == 0 { 0.5 } else { 0.0 }; FEATURE_DIM],
                    proprio: vec![0.1; PROPRIO_DIM],
                    action: [0.0, 0.5],
                    reward: 1.0,
                    flags: 0,
                    checkpoint: 3,
                })
                .collect(),
        }
    }

    #[test]
    fn batches_round_trip_plain_and_compressed() {
        let b = batch(40, 10);
        for compress in [false, true] {
            let bytes = encode(Kind::Steps, &b, compress);
            let back: StepBatch = decode(Kind::Steps, &bytes).unwrap();
            back.validate().unwrap();
            assert_eq!(back, b);
            assert_eq!(back.range(), (40, 49));
        }
    }

    #[test]
    fn garbage_is_refused_with_a_reason() {
        let good = encode(Kind::Steps, &batch(0, 10), true);
        let err = |p: &[u8]| decode::<StepBatch>(Kind::Steps, p).unwrap_err();
        assert_eq!(err(&good[..5]), WireError::Short(5));
        assert_eq!(err(b"hello, world!"), WireError::Magic);
        let mut v = good.clone();
        v[4] = 9;
        assert_eq!(err(&v), WireError::Version(9));
        assert!(matches!(
            decode::<Ack>(Kind::Ack, &good),
            Err(WireError::Kind { got: 1, .. })
        ));
        let mut huge = good.clone();
        huge[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(err(&huge), WireError::TooLarge(_)));
        assert!(matches!(
            err(&good[..good.len() / 2]),
            WireError::Decompress(_)
        ));
        let plain = encode(Kind::Steps, &batch(0, 10), false);
        assert!(matches!(
            err(&plain[..plain.len() - 7]),
            WireError::Decode(_)
        ));
        // Random bytes behind a valid header.
        let mut state = 0x1234_5678_u64;
        for n in 0..200 {
            let mut p = plain[..HEADER].to_vec();
            p.extend((0..n * 13).map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                state as u8
            }));
            let _ = decode::<StepBatch>(Kind::Steps, &p);
            p[6] = 1;
            let _ = decode::<StepBatch>(Kind::Steps, &p);
        }
    }

    #[test]
    fn batches_that_would_mislead_the_trainer_are_invalid() {
        let mut b = batch(0, 3);
        b.steps[1].step = 5;
        assert!(b.validate().is_err());
        let mut b = batch(0, 3);
        b.steps[2].features.pop();
        assert!(b.validate().is_err());
        let mut b = batch(0, 3);
        b.steps[0].reward = f32::NAN;
        assert!(b.validate().is_err());
        assert!(batch(0, 0).validate().is_err());
        // Numbers past u64's end do not wrap around to look in order.
        let mut b = batch(0, 2);
        (b.steps[0].step, b.steps[1].step) = (u64::MAX, 0);
        assert!(b.validate().is_err());
    }
}
