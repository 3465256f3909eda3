//! Actor signatures (ed25519). The trainer holds the signing key; the car holds only the
//! public key and loads no actor whose signature does not verify.
//!
//! What is signed: a domain tag, the car, the actor's version and its SHA-256, so a
//! signature can be moved neither to another car nor to another file or version.

use std::io::Read;
use std::path::{Path, PathBuf};

use ed25519_dalek::{Signature, Signer, SigningKey, VerifyingKey};
use sha2::{Digest, Sha256};

use crate::wire::ActorRelease;

const DOMAIN: &[u8] = b"fastrlap actor release 1\0";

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
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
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
        std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(mode)
            .open(path)
            .and_then(|mut f| f.write_all(text.as_bytes()).and_then(|_| f.sync_all()))
            .map_err(|error| SigningError::Write {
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
