//! Actor signatures (ed25519). The trainer holds the signing key; the car holds only the
//! public key and loads no actor whose signature does not verify.
//!
//! What is signed: a domain tag, the car, the actor's version and its SHA-256, so a
//! signature can be moved neither to another car nor to another file or version. E-stop
//! orders are signed with the same key under their own domain tag, with their time of
//! issue, so nobody else on the network can stop or release a car, nor replay an order.

use std::io::Read;
use std::path::{Path, PathBuf};

use ed25519_dalek::{Signature, Signer, SigningKey, VerifyingKey};
use sha2::{Digest, Sha256};

use crate::wire::{ActorRelease, EstopOrder};

const DOMAIN: &[u8] = b"fastrlap actor release 1\0";
const ESTOP_DOMAIN: &[u8] = b"fastrlap estop order 1\0";

/// Why a key could not be used or a signature was refused.
#[derive(Debug, thiserror::Error)]
pub enum SigningError {
    #[error("cannot read key {path}: {error}")]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("cannot write key {path}: {error}")]
    Write {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("key {path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path} exists: refusing to overwrite a key")]
    Exists { path: PathBuf },
    #[error("the signature does not verify with the trainer's public key")]
    BadSignature,
    #[error("the order is for car {0:?}")]
    OtherCar(String),
    #[error(
        "the order was issued at {issued_unix_ms} ms (Unix), the car's clock says {now_unix_ms}: \
         older than {window_s} s, from the future, or not newer than the last order accepted \
         ({last_unix_ms} ms); replayed, or the clocks disagree"
    )]
    Stale {
        issued_unix_ms: u64,
        now_unix_ms: u64,
        last_unix_ms: u64,
        window_s: u64,
    },
    #[error("the file's SHA-256 is {actual}, the release says {claimed}")]
    HashMismatch { actual: String, claimed: String },
}

/// Lowercase hex of `bytes`.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex<const N: usize>(text: &str) -> Option<[u8; N]> {
    let text = text.trim();
    if text.len() != 2 * N || !text.is_ascii() {
        return None;
    }
    let mut out = [0u8; N];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

pub fn sha256(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

fn message(car: &str, version: u64, sha256: &[u8; 32]) -> Vec<u8> {
    let mut m = DOMAIN.to_vec();
    m.extend_from_slice(car.as_bytes());
    m.push(0);
    m.extend_from_slice(&version.to_le_bytes());
    m.extend_from_slice(sha256);
    m
}

/// The trainer's side.
pub struct ActorSigner {
    key: SigningKey,
}

impl ActorSigner {
    /// Reads a key written by [`generate`].
    pub fn load(path: &Path) -> Result<ActorSigner, SigningError> {
        let text = std::fs::read_to_string(path).map_err(|error| SigningError::Read {
            path: path.to_path_buf(),
            error,
        })?;
        let bytes = unhex::<32>(&text).ok_or_else(|| SigningError::Invalid {
            path: path.to_path_buf(),
            message: "expected 64 hex digits (an ed25519 secret key)".into(),
        })?;
        Ok(ActorSigner {
            key: SigningKey::from_bytes(&bytes),
        })
    }

    pub fn public_key(&self) -> VerifyingKey {
        self.key.verifying_key()
    }

    /// The signature of `onnx` as version `version` for `car`, and its SHA-256.
    pub fn sign(&self, car: &str, version: u64, onnx: &[u8]) -> ([u8; 64], [u8; 32]) {
        let digest = sha256(onnx);
        let signature = self.key.sign(&message(car, version, &digest));
        (signature.to_bytes(), digest)
    }

    /// `onnx` signed as version `version` for `car`, ready to send.
    pub fn release(&self, car: &str, version: u64, onnx: &[u8]) -> ActorRelease {
        let (signature, sha256) = self.sign(car, version, onnx);
        ActorRelease {
            car: car.to_string(),
            version,
            sha256,
            signature: signature.to_vec(),
            onnx: onnx.to_vec(),
        }
    }
}

fn estop_message(order: &EstopOrder) -> Vec<u8> {
    let mut m = ESTOP_DOMAIN.to_vec();
    m.extend_from_slice(order.car.as_bytes());
    m.push(0);
    m.push(u8::from(order.latch));
    m.extend_from_slice(&order.issued_unix_ms.to_le_bytes());
    m.extend_from_slice(order.why.as_bytes());
    m
}

/// Now, ms since the Unix epoch.
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

impl ActorSigner {
    /// A signed e-stop latch (`latch`) or release for `car`, issued now.
    pub fn estop(&self, car: &str, latch: bool, why: &str) -> EstopOrder {
        let mut order = EstopOrder {
            car: car.to_string(),
            latch,
            issued_unix_ms: unix_ms(),
            why: why.to_string(),
            signature: Vec::new(),
        };
        order.signature = self.key.sign(&estop_message(&order)).to_bytes().to_vec();
        order
    }
}

/// How far an e-stop order's time of issue may be from the car's clock.
pub const ESTOP_WINDOW_S: u64 = 60;

/// The car's side of e-stop orders: the trainer's key, and the newest order accepted.
#[derive(Debug, Clone)]
pub struct EstopVerifier {
    key: VerifyingKey,
    last_unix_ms: u64,
}

impl EstopVerifier {
    pub fn new(verifier: &ActorVerifier) -> EstopVerifier {
        EstopVerifier {
            key: verifier.key,
            last_unix_ms: 0,
        }
    }

    /// Accepts `order` only if the trainer signed it for `car`, it was issued within
    /// [`ESTOP_WINDOW_S`] of `now_unix_ms`, and it is newer than every order accepted.
    pub fn verify(
        &mut self,
        car: &str,
        order: &EstopOrder,
        now_unix_ms: u64,
    ) -> Result<(), SigningError> {
        let signature: [u8; 64] = order
            .signature
            .as_slice()
            .try_into()
            .map_err(|_| SigningError::BadSignature)?;
        self.key
            .verify_strict(&estop_message(order), &Signature::from_bytes(&signature))
            .map_err(|_| SigningError::BadSignature)?;
        if order.car != car {
            return Err(SigningError::OtherCar(order.car.clone()));
        }
        let window = ESTOP_WINDOW_S * 1000;
        if order.issued_unix_ms <= self.last_unix_ms
            || order.issued_unix_ms.saturating_add(window) < now_unix_ms
            || order.issued_unix_ms > now_unix_ms.saturating_add(window)
        {
            return Err(SigningError::Stale {
                issued_unix_ms: order.issued_unix_ms,
                now_unix_ms,
                last_unix_ms: self.last_unix_ms,
                window_s: ESTOP_WINDOW_S,
            });
        }
        self.last_unix_ms = order.issued_unix_ms;
        Ok(())
    }
}

/// The car's side.
#[derive(Debug, Clone)]
pub struct ActorVerifier {
    key: VerifyingKey,
}

impl ActorVerifier {
    /// Reads a public key written by [`generate`].
    pub fn load(path: &Path) -> Result<ActorVerifier, SigningError> {
        let text = std::fs::read_to_string(path).map_err(|error| SigningError::Read {
            path: path.to_path_buf(),
            error,
        })?;
        let invalid = |message: String| SigningError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        let bytes = unhex::<32>(&text)
            .ok_or_else(|| invalid("expected 64 hex digits (an ed25519 public key)".into()))?;
        let key = VerifyingKey::from_bytes(&bytes).map_err(|e| invalid(e.to_string()))?;
        Ok(ActorVerifier { key })
    }

    pub fn new(key: VerifyingKey) -> ActorVerifier {
        ActorVerifier { key }
    }

    /// Accepts `onnx` only if it is the file the trainer signed as `version` for `car`.
    pub fn verify(
        &self,
        car: &str,
        version: u64,
        onnx: &[u8],
        claimed_sha256: &[u8; 32],
        signature: &[u8; 64],
    ) -> Result<(), SigningError> {
        let actual = sha256(onnx);
        if &actual != claimed_sha256 {
            return Err(SigningError::HashMismatch {
                actual: hex(&actual),
                claimed: hex(claimed_sha256),
            });
        }
        self.key
            .verify_strict(
                &message(car, version, &actual),
                &Signature::from_bytes(signature),
            )
            .map_err(|_| SigningError::BadSignature)
    }
}

/// Writes a new key pair: `<stem>.key` (secret, mode 0600) and `<stem>.pub`; refuses to
/// overwrite either. Returns the two paths.
pub fn generate(dir: &Path, stem: &str) -> Result<(PathBuf, PathBuf), SigningError> {
    let secret_path = dir.join(format!("{stem}.key"));
    let public_path = dir.join(format!("{stem}.pub"));
    for p in [&secret_path, &public_path] {
        if p.exists() {
            return Err(SigningError::Exists { path: p.clone() });
        }
    }
    std::fs::create_dir_all(dir).map_err(|error| SigningError::Write {
        path: dir.to_path_buf(),
        error,
    })?;
    let mut seed = [0u8; 32];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut seed))
        .map_err(|error| SigningError::Read {
            path: "/dev/urandom".into(),
            error,
        })?;
    let key = SigningKey::from_bytes(&seed);
    let write = |path: &Path, text: String, mode: u32| {
        crate::files::create(path, &text, mode).map_err(|error| SigningError::Write {
            path: path.to_path_buf(),
            error,
        })
    };
    write(&secret_path, hex(&key.to_bytes()) + "\n", 0o600)?;
    write(
        &public_path,
        hex(key.verifying_key().as_bytes()) + "\n",
        0o644,
    )?;
    Ok((secret_path, public_path))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair(dir: &Path, stem: &str) -> (ActorSigner, ActorVerifier) {
        let (secret, public) = generate(dir, stem).unwrap();
        (
            ActorSigner::load(&secret).unwrap(),
            ActorVerifier::load(&public).unwrap(),
        )
    }

    /// An order signed with a time of issue at the end of time (a trainer's broken clock)
    /// is refused as stale, not added past u64's end.
    #[test]
    fn an_order_from_the_end_of_time_is_stale() {
        let dir = tempfile::tempdir().unwrap();
        let (signer, verifier) = pair(dir.path(), "a");
        let mut order = signer.estop("sim", true, "test");
        order.issued_unix_ms = u64::MAX;
        order.signature = signer.key.sign(&estop_message(&order)).to_bytes().to_vec();
        let mut car = EstopVerifier::new(&verifier);
        for now in [0, unix_ms()] {
            assert!(matches!(
                car.verify("sim", &order, now),
                Err(SigningError::Stale { .. })
            ));
        }
    }

    /// A signed order verifies once; a replay, a stale one, another car's, another key's,
    /// a changed one and an unsigned one are refused.
    #[test]
    fn estop_orders_verify_once_and_only_from_the_trainer() {
        let dir = tempfile::tempdir().unwrap();
        let (signer, verifier) = pair(dir.path(), "a");
        let (other, _) = pair(dir.path(), "b");
        let mut car = EstopVerifier::new(&verifier);
        let order = signer.estop("sim", true, "test");
        let now = order.issued_unix_ms;
        car.verify("sim", &order, now).unwrap();
        assert!(matches!(
            car.verify("sim", &order, now),
            Err(SigningError::Stale { .. })
        ));

        let mut fresh = EstopVerifier::new(&verifier);
        let late = now + (ESTOP_WINDOW_S + 1) * 1000;
        assert!(matches!(
            fresh.verify("sim", &order, late),
            Err(SigningError::Stale { .. })
        ));
        assert!(matches!(
            fresh.verify("car-2", &order, now),
            Err(SigningError::OtherCar(_))
        ));
        let forged = other.estop("sim", false, "test");
        assert!(matches!(
            fresh.verify("sim", &forged, now),
            Err(SigningError::BadSignature)
        ));
        let mut changed = order.clone();
        changed.latch = false;
        assert!(matches!(
            fresh.verify("sim", &changed, now),
            Err(SigningError::BadSignature)
        ));
        let unsigned = EstopOrder {
            signature: Vec::new(),
            ..order.clone()
        };
        assert!(matches!(
            fresh.verify("sim", &unsigned, now),
            Err(SigningError::BadSignature)
        ));
        fresh.verify("sim", &order, now).unwrap();
    }

    #[test]
    fn a_signed_actor_verifies_and_any_change_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let (signer, verifier) = pair(dir.path(), "a");
        let (_, other) = pair(dir.path(), "b");
        let onnx = b"not really onnx, but bytes".to_vec();
        let (sig, digest) = signer.sign("sim", 7, &onnx);
        verifier.verify("sim", 7, &onnx, &digest, &sig).unwrap();

        let mut flipped = onnx.clone();
        flipped[3] ^= 1;
        assert!(matches!(
            verifier.verify("sim", 7, &flipped, &digest, &sig),
            Err(SigningError::HashMismatch { .. })
        ));
        let d2 = sha256(&flipped);
        assert!(matches!(
            verifier.verify("sim", 7, &flipped, &d2, &sig),
            Err(SigningError::BadSignature)
        ));
        assert!(verifier.verify("sim", 8, &onnx, &digest, &sig).is_err());
        assert!(verifier.verify("car2", 7, &onnx, &digest, &sig).is_err());
        assert!(other.verify("sim", 7, &onnx, &digest, &sig).is_err());
        assert!(verifier.verify("sim", 7, &onnx, &digest, &[0; 64]).is_err());
    }

    #[test]
    fn keys_are_not_overwritten_and_bad_key_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        generate(dir.path(), "k").unwrap();
        assert!(matches!(
            generate(dir.path(), "k"),
            Err(SigningError::Exists { .. })
        ));
        let bad = dir.path().join("bad.pub");
        std::fs::write(&bad, "zz\n").unwrap();
        let e = ActorVerifier::load(&bad).unwrap_err().to_string();
        assert!(e.contains("bad.pub") && e.contains("64 hex digits"), "{e}");
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(dir.path().join("k.key"))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o077, 0, "the secret key is private");
    }
}
