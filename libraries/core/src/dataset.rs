//! The layout of a prior dataset folder (what the encoder is pre-trained on): one MCAP file
//! per drive in the recording layout (`crate::recording`), and `dataset.json` listing them
//! with the robot that drove. The simulator's generator and the RECON importer both write
//! it; pre-training reads it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Why a dataset folder could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("cannot access {path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

/// The index file of a dataset folder.
pub const MANIFEST: &str = "dataset.json";
/// Version of the layout described here.
pub const FORMAT: u32 = 1;
/// Command modes: driving, and backing off after a collision (counts as recovering).
pub const MODE_EXPLORE: &str = "explore";
pub const MODE_RECOVER: &str = "recover";

/// `dataset.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub format: u32,
    /// Where the data came from: `simulator` or `recon`.
    pub source: String,
    /// Generator seed (simulator only).
    pub seed: Option<u64>,
    pub rate_hz: f64,
    pub vehicle: VehicleInfo,
    /// One entry per drive, in order.
    pub drives: Vec<DriveInfo>,
}

/// The robot that drove: its command limits scale the actions to [-1, 1].
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct VehicleInfo {
    pub name: String,
    /// m/s (a command's `speed`).
    pub max_speed: f64,
    /// rad/s (a command's `steering` is the yaw rate for these robots).
    pub max_yaw_rate: f64,
    /// m above the ground.
    pub camera_height: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DriveInfo {
    /// File name inside the folder.
    pub file: String,
    /// What place (the generated world's name, or the source file).
    pub place: String,
    pub steps: u64,
    pub collisions: u32,
}

impl Manifest {
    pub fn steps(&self) -> u64 {
        self.drives.iter().map(|d| d.steps).sum()
    }

    /// Writes `dir/dataset.json` (atomically).
    pub fn write(&self, dir: &Path) -> Result<(), DatasetError> {
        let path = dir.join(MANIFEST);
        let tmp = dir.join(format!("{MANIFEST}.partial"));
        let text = serde_json::to_string_pretty(self).map_err(|e| DatasetError::Invalid {
            path: path.clone(),
            message: e.to_string(),
        })? + "\n";
        std::fs::write(&tmp, text)
            .and_then(|()| std::fs::rename(&tmp, &path))
            .map_err(|error| DatasetError::Io { path, error })
    }

    pub fn read(dir: &Path) -> Result<Manifest, DatasetError> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|error| DatasetError::Io {
            path: path.clone(),
            error,
        })?;
        let invalid = |message: String| DatasetError::Invalid {
            path: path.clone(),
            message,
        };
        let m: Manifest = serde_json::from_str(&text)
            .map_err(|e| invalid(format!("not a dataset manifest: {e}")))?;
        if m.format != FORMAT {
            return Err(invalid(format!(
                "format {} (this build reads format {FORMAT})",
                m.format
            )));
        }
        Ok(m)
    }
}
