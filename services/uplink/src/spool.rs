//! The disk spool: every batch is written (and synced) here before it is sent, and stays
//! until the trainer acknowledges it, so neither a dropped link nor a crash of the uplink
//! loses a step. Segment files are named after their first step; a segment goes once the
//! trainer has acknowledged its last. Only the newest batches are also kept in memory: an
//! outage of hours fills the disk, not the car's memory.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use fastrlap_link::framed::{self, FrameAt, FrameWriter};

/// A new segment starts after this many bytes.
const SEGMENT_BYTES: u64 = 16 << 20;

/// Payloads of the newest unacknowledged batches held in memory as well as on disk: many
/// seconds of steps, so that a link that works resends nothing from disk.
const IN_MEMORY_BYTES: u64 = 4 << 20;

/// A batch waiting for its acknowledgement.
struct Pending {
    /// The segment it was written to, by its first step, and where in it.
    segment: u64,
    at: FrameAt,
    /// While it is among the newest [`IN_MEMORY_BYTES`]; older ones are read back from
    /// the segment when they go again.
    payload: Option<Vec<u8>>,
    /// When it was last put on the link. Batches from before a restart count as sent
    /// when the spool opened: the trainer's next acknowledgement (once a second) releases
    /// those it has, and only the rest go again.
    sent: Option<Instant>,
}

/// A batch to put on the link.
pub struct Outgoing {
    pub first: u64,
    pub last: u64,
    pub payload: Vec<u8>,
    /// It was sent before and not acknowledged in time.
    pub again: bool,
}

struct Segment {
    first: u64,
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
    /// `pending[i]` holds its payload exactly when `i >= memory_from`.
    memory_from: usize,
    /// Bytes of the payloads held.
    in_memory: u64,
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
            memory_from: 0,
            in_memory: 0,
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
            let (frames, dropped) = framed::index(&path)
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
                bytes += f.size();
                spool.next_step = spool.next_step.max(f.last + 1);
            }
            spool.segments.push_back(Segment {
                first,
                path,
                last: frames.last().map(|f| f.last),
                bytes,
            });
            let acked = spool.acked;
            spool.pending.extend(
                frames
                    .into_iter()
                    .filter(|f| acked.is_none_or(|a| f.last > a))
                    .map(|at| Pending {
                        segment: first,
                        at,
                        payload: None,
                        sent: Some(opened),
                    }),
            );
        }
        spool.memory_from = spool.pending.len();
        spool.used = spool.pending.iter().map(|p| p.at.size()).sum();
        if !spool.pending.is_empty() {
            tracing::info!(
                batches = spool.pending.len(),
                first_step = spool.pending[0].at.first,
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

    pub fn pending_len(&self) -> usize {
        self.pending.len()
    }

    /// Bytes of unacknowledged batches held in memory (the rest are only on disk).
    pub fn in_memory(&self) -> u64 {
        self.in_memory
    }

    /// Hands `send` up to `most` batches, oldest first: those never sent and those
    /// unacknowledged `resend_after` after they last went. A batch that cannot be read back
    /// from its segment is reported and tried again after `resend_after`.
    pub fn send_due(
        &mut self,
        resend_after: Duration,
        most: usize,
        mut send: impl FnMut(Outgoing),
    ) -> usize {
        let mut sent = 0;
        for p in self.pending.iter_mut() {
            if sent >= most {
                break;
            }
            if p.sent.is_some_and(|t| t.elapsed() < resend_after) {
                continue;
            }
            let again = p.sent.is_some();
            p.sent = Some(Instant::now());
            let payload = match &p.payload {
                Some(payload) => payload.clone(),
                None => {
                    // Its segment stays until it is acknowledged.
                    let segment = self.segments.iter().find(|s| s.first == p.segment);
                    let path = segment.map_or(Path::new(""), |s| &s.path);
                    match framed::read_at(path, &p.at) {
                        Ok(payload) => payload,
                        Err(e) => {
                            tracing::error!(
                                first = p.at.first,
                                last = p.at.last,
                                "cannot read a spooled batch back to send it: {e}"
                            );
                            continue;
                        }
                    }
                }
            };
            send(Outgoing {
                first: p.at.first,
                last: p.at.last,
                payload,
                again,
            });
            sent += 1;
        }
        sent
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
                first,
                path,
                last: None,
                bytes,
            });
        }
        let writer = self.writer.as_mut().expect("opened above");
        let at = writer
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
        self.in_memory += payload.len() as u64;
        self.pending.push_back(Pending {
            segment: seg.first,
            at,
            payload: Some(payload),
            sent: None,
        });
        while self.in_memory > IN_MEMORY_BYTES && self.memory_from < self.pending.len() {
            let held = self.pending[self.memory_from].payload.take();
            self.in_memory -= held.map_or(0, |p| p.len() as u64);
            self.memory_from += 1;
        }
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
        while self.pending.front().is_some_and(|p| p.at.last <= through) {
            let p = self.pending.pop_front().expect("checked");
            self.used = self.used.saturating_sub(p.at.size());
            self.in_memory -= p.payload.map_or(0, |p| p.len() as u64);
            self.memory_from = self.memory_from.saturating_sub(1);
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
                    first: self.next_step,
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
        let firsts: Vec<u64> = s.pending.iter().map(|p| p.at.first).collect();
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

    /// Every batch `send_due` hands out now, by first step.
    fn send_all(s: &mut Spool, resend_after: Duration) -> Vec<Outgoing> {
        let mut out = Vec::new();
        s.send_due(resend_after, usize::MAX, |b| out.push(b));
        out
    }

    #[test]
    fn an_outage_fills_the_disk_not_the_memory_and_every_batch_goes_again() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Spool::open(dir.path(), u64::MAX).unwrap();
        let batch = |b: u64| vec![b as u8; 300 << 10];
        let batches = 3 * IN_MEMORY_BYTES / (300 << 10);
        for b in 0..batches {
            s.append(b * 10, b * 10 + 9, batch(b)).unwrap();
            assert!(s.in_memory() <= IN_MEMORY_BYTES, "{} held", s.in_memory());
        }
        assert!(s.in_memory() > IN_MEMORY_BYTES - (300 << 10));
        // The first send of each, then (the link being down) every one again.
        for again in [false, true] {
            let out = send_all(&mut s, Duration::ZERO);
            assert_eq!(out.len() as u64, batches);
            for (b, o) in out.iter().enumerate() {
                assert_eq!(
                    (o.first, o.last, o.again),
                    (b as u64 * 10, b as u64 * 10 + 9, again)
                );
                assert!(o.payload == batch(b as u64), "batch {b}");
            }
        }
        // Not yet due: nothing goes.
        assert!(send_all(&mut s, Duration::from_secs(3600)).is_empty());
        // Acknowledging releases what it held, in memory and on disk.
        s.acknowledge(batches * 10 - 1);
        assert_eq!((s.in_memory(), s.used(), s.pending_len()), (0, 0, 0));
    }

    #[test]
    fn after_a_restart_the_batches_are_read_back_from_disk_when_they_go_again() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Spool::open(dir.path(), u64::MAX).unwrap();
        let big = (SEGMENT_BYTES / 3) as usize;
        for b in 0..8u64 {
            s.append(b * 10, b * 10 + 9, vec![b as u8; big]).unwrap();
        }
        s.acknowledge(29);
        drop(s);
        let mut s = Spool::open(dir.path(), u64::MAX).unwrap();
        assert_eq!(s.in_memory(), 0);
        assert_eq!(s.used(), 5 * framed::frame_size(&vec![0; big]));
        let out = send_all(&mut s, Duration::ZERO);
        let firsts: Vec<u64> = out.iter().map(|o| o.first).collect();
        assert_eq!(firsts, [30, 40, 50, 60, 70]);
        for o in &out {
            assert!(o.again);
            assert!(o.payload == vec![(o.first / 10) as u8; big]);
        }
        // New batches after the restart are held in memory and go first time.
        s.append(80, 89, vec![8; 100]).unwrap();
        assert_eq!(s.in_memory(), 100);
        let out = send_all(&mut s, Duration::from_secs(3600));
        assert_eq!((out.len(), out[0].first, out[0].again), (1, 80, false));
    }

    #[test]
    fn a_batch_that_cannot_be_read_back_is_reported_and_the_rest_still_go() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Spool::open(dir.path(), u64::MAX).unwrap();
        for b in 0..3u64 {
            s.append(b * 10, b * 10 + 9, vec![b as u8; 1000]).unwrap();
        }
        drop(s);
        let segment = dir.path().join(segment_name(0));
        let mut bytes = std::fs::read(&segment).unwrap();
        let second = bytes.len() / 2;
        bytes[second] ^= 0xff;
        let mut s = Spool::open(dir.path(), u64::MAX).unwrap();
        // Corrupted after it was indexed (a failing disk): the others still go.
        std::fs::write(&segment, &bytes).unwrap();
        let firsts: Vec<u64> = send_all(&mut s, Duration::ZERO)
            .iter()
            .map(|o| o.first)
            .collect();
        assert_eq!(firsts, [0, 20]);
        assert_eq!(s.pending_len(), 3);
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
