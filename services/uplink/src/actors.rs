//! Actors from the trainer: verified, then written where the controller can load them.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use fastrlap_link::signing::{ActorVerifier, hex};
use fastrlap_link::wire::{self, ActorRelease, Kind};

/// An actor that passed every check and is on disk.
#[derive(Debug)]
pub struct Accepted {
    pub version: u64,
    pub sha256: [u8; 32],
    pub path: PathBuf,
}

pub struct ActorInbox {
    car: String,
    dir: PathBuf,
    verifier: ActorVerifier,
    /// Newest version accepted; older or equal ones are refused (no replay of old actors).
    version: u64,
}

/// Actors kept in the models folder; older ones are deleted (one arrives every 2 s).
const KEEP: u64 = 4;

fn file_name(version: u64) -> String {
    format!("actor-v{version:08}.onnx")
}

fn parse_version(name: &str) -> Option<u64> {
    name.strip_prefix("actor-v")?
        .strip_suffix(".onnx")?
        .parse()
        .ok()
}

impl ActorInbox {
    pub fn new(car: &str, dir: &Path, public_key: &Path) -> Result<ActorInbox> {
        let verifier =
            ActorVerifier::load(public_key).with_context(|| crate::key_hint(public_key))?;
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the models folder {}", dir.display()))?;
        // The controller may run elsewhere: it gets absolute paths.
        let dir = &dir
            .canonicalize()
            .with_context(|| format!("cannot resolve {}", dir.display()))?;
        // Versions already accepted before a restart stay refused.
        let mut version = 0;
        for entry in std::fs::read_dir(dir)? {
            if let Some(v) = parse_version(&entry?.file_name().to_string_lossy()) {
                version = version.max(v);
            }
        }
        Ok(ActorInbox {
            car: car.to_string(),
            dir: dir.to_path_buf(),
            verifier,
            version,
        })
    }

    pub fn version(&self) -> u64 {
        self.version
    }

    /// The trainer's public key, which signs e-stop orders too.
    pub fn verifier(&self) -> &ActorVerifier {
        &self.verifier
    }

    /// Deletes actors older than the `KEEP` newest (the controller has loaded or refused
    /// them long ago).
    fn prune(&self, newest: u64) {
        let Ok(entries) = std::fs::read_dir(&self.dir) else {
            return;
        };
        for entry in entries.flatten() {
            let name = entry.file_name();
            let old = parse_version(&name.to_string_lossy()).is_some_and(|v| v + KEEP <= newest);
            if old && let Err(e) = std::fs::remove_file(entry.path()) {
                tracing::warn!(file = %entry.path().display(), "cannot delete an old actor: {e}");
            }
        }
    }

    /// Checks a payload from the actor key: a newer actor than the last one written,
    /// signed by the trainer for this car.
    pub fn verify(&self, payload: &[u8]) -> Result<ActorRelease> {
        let release: ActorRelease = wire::decode(Kind::Actor, payload)?;
        if release.car != self.car {
            bail!(
                "the actor is for car {:?}, this is {:?}",
                release.car,
                self.car
            );
        }
        if release.version <= self.version {
            bail!(
                "version {} is not newer than version {}",
                release.version,
                self.version
            );
        }
        let signature: [u8; 64] = release.signature.as_slice().try_into().map_err(|_| {
            anyhow::anyhow!("unsigned ({} signature bytes)", release.signature.len())
        })?;
        self.verifier.verify(
            &self.car,
            release.version,
            &release.onnx,
            &release.sha256,
            &signature,
        )?;
        Ok(release)
    }

    /// Writes a verified actor (temporary file, sync, rename), unless a newer one has been
    /// written since, and returns it.
    pub fn install(&mut self, release: ActorRelease) -> Result<Accepted> {
        if release.version <= self.version {
            bail!(
                "version {} is not newer than version {}",
                release.version,
                self.version
            );
        }
        let path = self.dir.join(file_name(release.version));
        let tmp = self
            .dir
            .join(format!(".{}.tmp", file_name(release.version)));
        let write = || -> std::io::Result<()> {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(&release.onnx)?;
            f.sync_all()?;
            std::fs::rename(&tmp, &path)?;
            std::fs::File::open(&self.dir)?.sync_all()
        };
        write().with_context(|| format!("cannot write {}", path.display()))?;
        self.prune(release.version);
        self.version = release.version;
        tracing::debug!(sha256 = %hex(&release.sha256), "actor written");
        Ok(Accepted {
            version: release.version,
            sha256: release.sha256,
            path,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fastrlap_link::signing::{ActorSigner, generate};

    #[test]
    fn only_newer_actors_signed_for_this_car_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let (key, public) = generate(dir.path(), "trainer").unwrap();
        let (other_key, _) = generate(dir.path(), "other").unwrap();
        let signer = ActorSigner::load(&key).unwrap();
        let other = ActorSigner::load(&other_key).unwrap();
        let models = dir.path().join("models");
        let mut inbox = ActorInbox::new("sim", &models, &public).unwrap();
        let enc = |r: &ActorRelease| wire::encode(Kind::Actor, r, false);

        let accept = |inbox: &mut ActorInbox, payload: &[u8]| {
            let release = inbox.verify(payload)?;
            inbox.install(release)
        };
        let ok = accept(&mut inbox, &enc(&signer.release("sim", 3, b"model three"))).unwrap();
        assert_eq!(std::fs::read(&ok.path).unwrap(), b"model three");

        let mut flipped = signer.release("sim", 4, b"model four");
        flipped.onnx[0] ^= 1;
        let mut unsigned = signer.release("sim", 4, b"model four");
        unsigned.signature.clear();
        let refused = [
            (enc(&flipped), "SHA-256"),
            (enc(&unsigned), "unsigned"),
            (enc(&other.release("sim", 4, b"model four")), "signature"),
            (enc(&signer.release("sim", 3, b"again")), "not newer"),
            (enc(&signer.release("car2", 4, b"model four")), "car"),
            (b"garbage, not a release".to_vec(), "bad magic"),
        ];
        for (payload, why) in refused {
            let e = format!("{:#}", accept(&mut inbox, &payload).unwrap_err());
            assert!(e.contains(why), "{why}: {e}");
        }
        assert_eq!(inbox.version(), 3);
        let files: Vec<_> = std::fs::read_dir(&models).unwrap().collect();
        assert_eq!(files.len(), 1, "nothing else was written");
        // Verifying writes nothing; an actor verified before a newer one was written is
        // not written after it.
        let five = inbox
            .verify(&enc(&signer.release("sim", 5, b"model")))
            .unwrap();
        assert_eq!(std::fs::read_dir(&models).unwrap().count(), 1);
        for v in 6..=9 {
            accept(&mut inbox, &enc(&signer.release("sim", v, b"model"))).unwrap();
        }
        let e = format!("{:#}", inbox.install(five).unwrap_err());
        assert!(e.contains("not newer"), "{e}");
        let mut kept: Vec<u64> = std::fs::read_dir(&models)
            .unwrap()
            .filter_map(|e| parse_version(&e.unwrap().file_name().to_string_lossy()))
            .collect();
        kept.sort_unstable();
        assert_eq!(kept, [6, 7, 8, 9], "old actors are deleted");
        // After a restart the accepted version is remembered.
        let inbox = ActorInbox::new("sim", &models, &public).unwrap();
        assert_eq!(inbox.version(), 9);
    }
}
