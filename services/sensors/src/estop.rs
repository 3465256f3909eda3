//! The e-stop latch, held by the service that owns the vehicle: whoever asks (a person's
//! pad or keyboard, `fastrlap estop`, the trainer through the uplink), the car brakes and
//! stays braked until a release. The latch is kept in a file too, so a restarted sensors
//! service (a crash, a unit restart) comes back stopped rather than driving again.

use std::path::{Path, PathBuf};

use fastrlap_core::messages::{EstopRequest, EstopSource};

/// Who latched it and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Latched {
    pub source: EstopSource,
    pub why: String,
}

/// What a request changed.
#[derive(Debug, Clone, PartialEq)]
pub enum Change {
    Latched(Latched),
    Released(EstopSource),
}

/// The latch and the file that outlives the process.
#[derive(Debug)]
pub struct Latch {
    file: PathBuf,
    latched: Option<Latched>,
}

/// Where car `car`'s latch survives a restart: the runtime folder (systemd's
/// `RuntimeDirectory=` or `$XDG_RUNTIME_DIR`), else the temporary one. Both are emptied at
/// boot: a latch does not outlive a power cycle.
pub fn latch_file(car: &str) -> PathBuf {
    let dir = ["RUNTIME_DIRECTORY", "XDG_RUNTIME_DIR"]
        .iter()
        .filter_map(std::env::var_os)
        .map(PathBuf::from)
        .find(|d| d.is_dir())
        .unwrap_or_else(std::env::temp_dir);
    dir.join(format!("fastrlap-{car}.estop"))
}

impl Latch {
    /// The latch as a previous run left it in `file`.
    pub fn open(file: &Path) -> Latch {
        let latched = std::fs::read_to_string(file).ok().map(|why| Latched {
            source: EstopSource::Sensors,
            why: format!("latched before this start ({})", why.trim()),
        });
        Latch {
            file: file.to_path_buf(),
            latched,
        }
    }

    pub fn latched(&self) -> Option<&Latched> {
        self.latched.as_ref()
    }

    pub fn file(&self) -> &Path {
        &self.file
    }

    /// Applies `request`; returns what changed (a second latch or a release of nothing
    /// changes nothing).
    pub fn apply(&mut self, request: &EstopRequest) -> Option<Change> {
        // An unknown source still latches: a stop is never refused.
        let source = request.estop_source().unwrap_or(EstopSource::Command);
        if request.latch != 0 {
            if self.latched.is_some() {
                return None;
            }
            let text = request.text();
            let why = if text.is_empty() {
                source.name().to_string()
            } else {
                format!("{}: {text}", source.name())
            };
            if let Err(e) = std::fs::write(&self.file, &why) {
                tracing::warn!(
                    file = %self.file.display(),
                    "e-stop latched, but cannot keep it across a restart: {e}"
                );
            }
            let latched = Latched { source, why };
            self.latched = Some(latched.clone());
            Some(Change::Latched(latched))
        } else {
            self.latched.take()?;
            if let Err(e) = std::fs::remove_file(&self.file)
                && e.kind() != std::io::ErrorKind::NotFound
            {
                tracing::warn!(file = %self.file.display(), "cannot remove the e-stop latch file: {e}");
            }
            Some(Change::Released(source))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(latch: bool, source: EstopSource) -> EstopRequest {
        EstopRequest::new(latch, source, "test")
    }

    /// A latch holds until a release, survives a restart through its file, and a release
    /// removes the file.
    #[test]
    fn a_latch_holds_until_released_and_survives_a_restart() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("car.estop");
        let mut latch = Latch::open(&file);
        assert!(latch.latched().is_none());
        assert_eq!(latch.apply(&request(false, EstopSource::Pad)), None);
        let change = latch.apply(&request(true, EstopSource::Pad));
        assert!(matches!(change, Some(Change::Latched(l)) if l.why == "gamepad: test"));
        assert_eq!(latch.apply(&request(true, EstopSource::Command)), None);

        let mut restarted = Latch::open(&file);
        let held = restarted.latched().expect("still latched after a restart");
        assert_eq!(held.source, EstopSource::Sensors);
        assert!(held.why.contains("gamepad: test"), "{}", held.why);
        assert_eq!(
            restarted.apply(&request(false, EstopSource::Command)),
            Some(Change::Released(EstopSource::Command))
        );
        assert!(!file.exists());
        assert!(Latch::open(&file).latched().is_none());
    }
}
