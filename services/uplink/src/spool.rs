//! The disk spool: every batch is written (and synced) here before it is sent, and stays
//! until the trainer acknowledges it, so neither a dropped link nor a crash of the uplink
//! loses a step. Segment files are named after their first step; a segment goes once the
//! trainer has acknowledged its last.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use fastrlap_link::framed::{self, FrameWriter};

/// A new segment starts after this many bytes.
const SEGMENT_BYTES: u64 = 16 << 20;

/// A batch waiting for its acknowledgement.
pub struct Pending {
    pub first: u64,
    pub last: u64,
    pub payload: Vec<u8>,
    /// When it was last put on the link. Batches from before a restart count as sent
    /// when the spool opened: the trainer's next acknowledgement (once a second) releases
    /// those it has, and only the rest go again.
    pub sent: Option<Instant>,
}

struct Segment {
    path: PathBuf,
    last: Option<u64>,
    bytes: u64,
}

/// Why a batch was not spooled.
#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    #[error("the spool is full ({used} of {max} bytes unacknowledged): is the trainer running?")]
    Full { used: u64, max: u64 },
    #[error("cannot write the spool {path}: {error}")]
    Write {
        path: PathBuf,
        error: std::io::Error,
    },
}

pub struct Spool {
    dir: PathBuf,
    max_bytes: u64,
    segments: VecDeque<Segment>,
    writer: Option<FrameWriter>,
    pending: VecDeque<Pending>,
    used: u64,
    /// The step after the last one ever spooled here.
    next_step: u64,
    /// The trainer's acknowledgement, as last written to `ACKED_FILE`.
    acked: Option<u64>,
    /// A controller whose numbering started over, as last written to `RENUMBER_FILE`.
    renumbering: Option<(u64, u64)>,
}

/// The publisher instance of a controller whose step numbers started over, and the offset
/// that continues the spool's numbering: a restarted uplink must go on renumbering it, or
/// it would spool the history it replays again under new numbers.
const RENUMBER_FILE: &str = "renumber";

/// The newest acknowledgement, so a restarted uplink does not send again what the trainer
/// has (losing this file only costs a resend).
const ACKED_FILE: &str = "acked";

fn segment_name(first: u64) -> String {
    format!("{first:020}.spool")
}

impl Spool {
    /// Opens (or creates) the spool in `dir` and loads what the trainer has not
    /// acknowledged yet.
    pub fn open(dir: &Path, max_bytes: u64) -> Result<Spool> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the spool folder {}", dir.display()))?;
        let mut names: Vec<(u64, PathBuf)> = Vec::new();
        for entry in std::fs::read_dir(dir)
            .with_context(|| format!("cannot read the spool folder {}", dir.display()))?
        {
            let path = entry?.path();
            let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            if path.extension().is_some_and(|e| e == "spool")
                && let Ok(first) = stem.parse::<u64>()
            {
                names.push((first, path));
            }
        }
        names.sort();
        let mut spool = Spool {
            dir: dir.to_path_buf(),
            max_bytes,
            segments: VecDeque::new(),
            writer: None,
            pending: VecDeque::new(),
            used: 0,
            next_step: 0,
            acked: std::fs::read_to_string(dir.join(ACKED_FILE))
                .ok()
                .and_then(|t| t.trim().parse().ok()),
            renumbering: std::fs::read_to_string(dir.join(RENUMBER_FILE))
                .ok()
                .and_then(|t| {
                    let (i, o) = t.trim().split_once(' ')?;
                    Some((i.parse().ok()?, o.parse().ok()?))
                }),
        };
        let opened = Instant::now();
        for (first, path) in names {
            let (frames, dropped) = framed::read_all(&path)
                .with_context(|| format!("cannot read the spool segment {}", path.display()))?;
            if dropped > 0 {
                tracing::warn!(
                    segment = %path.display(),
                    bytes = dropped,
                    "cut a torn batch off the end of the spool (written during a crash)"
                );
            }
            spool.next_step = spool.next_step.max(first);
            let mut bytes = 0;
            for f in &frames {
                bytes += framed::frame_size(&f.payload);
                spool.next_step = spool.next_step.max(f.last + 1);
            }
            spool.segments.push_back(Segment {
                path,
                last: frames.last().map(|f| f.last),
                bytes,
            });
            let acked = spool.acked;
            spool.pending.extend(
                frames
                    .into_iter()
                    .filter(|f| acked.is_none_or(|a| f.last > a))
                    .map(|f| Pending {
                        first: f.first,
                        last: f.last,
                        payload: f.payload,
                        sent: Some(opened),
                    }),
            );
        }
        spool.used = spool
            .pending
            .iter()
            .map(|p| framed::frame_size(&p.payload))
            .sum();
        if !spool.pending.is_empty() {
            tracing::info!(
                batches = spool.pending.len(),
                first_step = spool.pending[0].first,
                bytes = spool.used,
                "spooled batches from before will be sent again"
            );
        }
        Ok(spool)
    }

    /// The step after the last one spooled, ever (steps before it are duplicates).
    pub fn next_step(&self) -> u64 {
        self.next_step
    }

    /// Steps before `step` will never come (they were lost before the uplink saw them).
    pub fn skip_to(&mut self, step: u64) {
        self.next_step = self.next_step.max(step);
    }

    /// The most bytes it holds unacknowledged.
    pub fn max_bytes(&self) -> u64 {
        self.max_bytes
    }

    /// Bytes not yet acknowledged.
    pub fn used(&self) -> u64 {
        self.used
    }

    pub fn pending_mut(&mut self) -> impl Iterator<Item = &mut Pending> {
        self.pending.iter_mut()
    }

    pub fn pending_len(&self) -> usize {
        self.pending.len()
    }

    /// Writes a batch of steps `first..=last` durably; refuses it when the spool is full.
    pub fn append(&mut self, first: u64, last: u64, payload: Vec<u8>) -> Result<(), SpoolError> {
        let size = framed::frame_size(&payload);
        if self.used + size > self.max_bytes {
            return Err(SpoolError::Full {
                used: self.used,
                max: self.max_bytes,
            });
        }
        let needs_new = match (&self.writer, self.segments.back()) {
            (Some(_), Some(seg)) => seg.bytes >= SEGMENT_BYTES,
            _ => true,
        };
        if needs_new {
            let path = self.dir.join(segment_name(first));
            let writer = FrameWriter::open(&path).map_err(|error| SpoolError::Write {
                path: path.clone(),
                error,
            })?;
            let bytes = writer.len();
            self.writer = Some(writer);
            self.segments.push_back(Segment {
                path,
                last: None,
                bytes,
            });
        }
        let writer = self.writer.as_mut().expect("opened above");
        writer
            .append(first, last, &payload)
            .map_err(|error| SpoolError::Write {
                path: writer.path().to_path_buf(),
                error,
            })?;
        let seg = self.segments.back_mut().expect("a segment is open");
        seg.bytes += size;
        seg.last = Some(last);
        self.used += size;
        self.next_step = self.next_step.max(last + 1);
        self.pending.push_back(Pending {
            first,
            last,
            payload,
            sent: None,
        });
        Ok(())
    }

    /// See [`RENUMBER_FILE`]: (publisher instance, offset), if a controller was renumbered.
    pub fn renumbering(&self) -> Option<(u64, u64)> {
        self.renumbering
    }

    /// Records that steps of publisher `instance` are spooled as their number plus `offset`.
    pub fn set_renumbering(&mut self, instance: u64, offset: u64) -> Result<(), SpoolError> {
        let path = self.dir.join(RENUMBER_FILE);
        let tmp = self.dir.join(format!("{RENUMBER_FILE}.partial"));
        std::fs::write(&tmp, format!("{instance} {offset}\n"))
            .and_then(|()| std::fs::rename(&tmp, &path))
            .map_err(|error| SpoolError::Write { path, error })?;
        self.renumbering = Some((instance, offset));
        Ok(())
    }

    /// The trainer has every step up to `through`: forget those batches, delete segments
    /// that hold nothing else. Returns the batches released.
    pub fn acknowledge(&mut self, through: u64) -> usize {
        if self.acked.is_none_or(|a| through > a) {
            self.acked = Some(through);
            let tmp = self.dir.join(format!("{ACKED_FILE}.partial"));
            let written = std::fs::write(&tmp, format!("{through}\n"))
                .and_then(|()| std::fs::rename(&tmp, self.dir.join(ACKED_FILE)));
            if let Err(e) = written {
                tracing::warn!(spool = %self.dir.display(), "cannot record the acknowledgement: {e}");
            }
        }
        let mut released = 0;
        while self.pending.front().is_some_and(|p| p.last <= through) {
            let p = self.pending.pop_front().expect("checked");
            self.used = self.used.saturating_sub(framed::frame_size(&p.payload));
            released += 1;
        }
        // Keep the newest segment: its name remembers where step numbering got to.
        while self.segments.len() > 1 && self.segments[0].last.is_none_or(|last| last <= through) {
            let seg = self.segments.pop_front().expect("checked");
            if let Err(e) = std::fs::remove_file(&seg.path) {
                tracing::warn!(segment = %seg.path.display(), "cannot delete an acknowledged spool segment: {e}");
            }
        }
        if self.pending.is_empty()
            && let Some(seg) = self.segments.back()
            && seg.bytes >= SEGMENT_BYTES
        {
            // Everything acknowledged and the segment is big: start afresh at next_step.
            let seg = self.segments.pop_back().expect("checked");
            let _ = std::fs::remove_file(&seg.path);
            self.writer = None;
            let path = self.dir.join(segment_name(self.next_step));
            if let Ok(w) = FrameWriter::open(&path) {
                self.writer = Some(w);
                self.segments.push_back(Segment {
                    path,
                    last: None,
                    bytes: 0,
                });
            }
        }
        released
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unacknowledged_batches_survive_a_restart() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Spool::open(dir.path(), 1 << 20).unwrap();
        for b in 0..5u64 {
            s.append(b * 10, b * 10 + 9, vec![b as u8; 100]).unwrap();
        }
        assert_eq!(s.acknowledge(19), 2);
        drop(s);
        let s = Spool::open(dir.path(), 1 << 20).unwrap();
        let firsts: Vec<u64> = s.pending.iter().map(|p| p.first).collect();
        assert_eq!(firsts, [20, 30, 40]);
        assert_eq!(s.next_step(), 50);
    }

    #[test]
    fn a_full_spool_refuses_new_batches_and_keeps_old_ones() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Spool::open(dir.path(), 1000).unwrap();
        s.append(0, 9, vec![0; 400]).unwrap();
        s.append(10, 19, vec![0; 400]).unwrap();
        let e = s.append(20, 29, vec![0; 400]).unwrap_err();
        assert!(e.to_string().contains("full"), "{e}");
        assert_eq!(s.pending_len(), 2);
        s.acknowledge(9);
        s.append(20, 29, vec![0; 400]).unwrap();
    }

    #[test]
    fn acknowledged_segments_are_deleted_but_the_step_count_is_kept() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Spool::open(dir.path(), u64::MAX).unwrap();
        let big = vec![1u8; (SEGMENT_BYTES / 2) as usize];
        for b in 0..5u64 {
            s.append(b * 10, b * 10 + 9, big.clone()).unwrap();
        }
        assert_eq!(s.segments.len(), 3);
        s.acknowledge(49);
        assert_eq!(s.used(), 0);
        drop(s);
        let segments = std::fs::read_dir(dir.path())
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .path()
                    .extension()
                    .is_some_and(|x| x == "spool")
            })
            .count();
        assert_eq!(segments, 1);
        let s = Spool::open(dir.path(), u64::MAX).unwrap();
        assert_eq!(s.pending_len(), 0);
        assert_eq!(s.next_step(), 50);
    }

    #[test]
    fn a_renumbering_survives_a_restart() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Spool::open(dir.path(), 1 << 20).unwrap();
        assert_eq!(s.renumbering(), None);
        s.set_renumbering(123_456_789, 300).unwrap();
        drop(s);
        let s = Spool::open(dir.path(), 1 << 20).unwrap();
        assert_eq!(s.renumbering(), Some((123_456_789, 300)));
    }
}
