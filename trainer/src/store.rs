//! What the trainer has received from each car: every new step is written (and synced) to
//! `DATA/<car>/steps.log` before it is acknowledged, so a restarted trainer acknowledges
//! nothing it does not have, and learns again from everything it had.
//!
//! Steps are counted once per (car, step number): a batch sent again after a dropped link
//! or a restarted uplink adds nothing. Batches that arrive ahead of a gap wait until the
//! gap is filled (or declared lost by the car), so the learner sees steps in order.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use fastrlap_link::framed::{self, FrameWriter};
use fastrlap_link::wire::{self, CarStatus, Kind, StepBatch, WireStep};

pub struct CarStore {
    car: String,
    writer: FrameWriter,
    /// Every step up to this one has been received (or declared lost).
    through: Option<u64>,
    /// Received steps beyond a gap, by first step.
    ahead: BTreeMap<u64, StepBatch>,
    steps: u64,
    duplicates: u64,
    lost: u64,
    bytes: u64,
}

/// What one batch added.
#[derive(Debug, Default)]
pub struct Ingested {
    /// Steps now contiguous, in order, for the learner.
    pub ready: Vec<WireStep>,
    pub new: usize,
    pub duplicates: usize,
}

impl CarStore {
    /// Opens `dir/<car>/steps.log`, replaying what it holds; returns the store and the
    /// stored steps in order.
    pub fn open(dir: &Path, car: &str) -> Result<(CarStore, Vec<WireStep>)> {
        let folder = dir.join(car);
        std::fs::create_dir_all(&folder).with_context(|| {
            format!(
                "cannot create the trainer's data folder {}",
                folder.display()
            )
        })?;
        let path: PathBuf = folder.join("steps.log");
        let (frames, dropped) = if path.exists() {
            framed::read_all(&path).with_context(|| format!("cannot read {}", path.display()))?
        } else {
            (Vec::new(), 0)
        };
        if dropped > 0 {
            tracing::warn!(file = %path.display(), bytes = dropped, "cut a torn batch off the end (written during a crash)");
        }
        let writer =
            FrameWriter::open(&path).with_context(|| format!("cannot open {}", path.display()))?;
        let mut store = CarStore {
            car: car.to_string(),
            writer,
            through: None,
            ahead: BTreeMap::new(),
            steps: 0,
            duplicates: 0,
            lost: 0,
            bytes: 0,
        };
        let mut ready = Vec::new();
        for f in frames {
            let batch: StepBatch = wire::decode(Kind::Steps, &f.payload)
                .with_context(|| format!("{}: a stored batch does not decode", path.display()))?;
            ready.extend(store.insert(batch, false)?.ready);
        }
        store.duplicates = 0;
        Ok((store, ready))
    }

    fn next_expected(&self) -> u64 {
        self.through.map_or(0, |t| t + 1)
    }

    fn have(&self, step: u64) -> bool {
        if self.through.is_some_and(|t| step <= t) {
            return true;
        }
        self.ahead
            .range(..=step)
            .next_back()
            .is_some_and(|(_, b)| b.range().1 >= step)
    }

    /// Takes a validated batch from the car: stores its new steps, then returns the steps
    /// that became contiguous.
    pub fn ingest(&mut self, batch: StepBatch, payload_len: usize) -> Result<Ingested> {
        self.bytes += payload_len as u64;
        self.insert(batch, true)
    }

    fn insert(&mut self, batch: StepBatch, write: bool) -> Result<Ingested> {
        let mut out = Ingested::default();
        let first = batch.range().0;
        let mut runs: Vec<StepBatch> = Vec::new();
        for s in batch.steps {
            if self.have(s.step) {
                out.duplicates += 1;
                continue;
            }
            match runs.last_mut() {
                Some(r) if r.range().1 + 1 == s.step => r.steps.push(s),
                _ => runs.push(StepBatch {
                    car: batch.car.clone(),
                    lost_before: if s.step == first {
                        batch.lost_before
                    } else {
                        0
                    },
                    steps: vec![s],
                }),
            }
        }
        self.duplicates += out.duplicates as u64;
        for run in runs {
            let (a, b) = run.range();
            if write {
                let payload = wire::encode(Kind::Steps, &run, true);
                self.writer.append(a, b, &payload).with_context(|| {
                    format!("cannot store steps in {}", self.writer.path().display())
                })?;
            }
            out.new += run.steps.len();
            self.steps += run.steps.len() as u64;
            self.ahead.insert(a, run);
        }
        // Move on over everything now contiguous.
        loop {
            let next = self.next_expected();
            let Some((&a, b)) = self.ahead.iter().next() else {
                break;
            };
            if a.saturating_sub(b.lost_before) > next {
                break;
            }
            let run = self.ahead.remove(&a).expect("present");
            if a > next {
                self.lost += a - next;
            }
            self.through = Some(run.range().1);
            out.ready.extend(run.steps);
        }
        Ok(out)
    }

    pub fn through(&self) -> Option<u64> {
        self.through
    }

    /// Distinct steps stored.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    pub fn status(&self) -> CarStatus {
        CarStatus {
            car: self.car.clone(),
            steps: self.steps,
            through: self.through,
            caught_up: true,
            duplicates: self.duplicates,
            lost: self.lost,
            bytes: self.bytes,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(first: u64, n: u64, lost_before: u64) -> StepBatch {
        StepBatch {
            car: "sim".into(),
            lost_before,
            steps: (first..first + n).map(WireStep::zeroed).collect(),
        }
    }

    fn steps(v: &[WireStep]) -> Vec<u64> {
        v.iter().map(|s| s.step).collect()
    }

    #[test]
    fn each_step_counts_once_and_comes_out_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let (mut s, old) = CarStore::open(dir.path(), "sim").unwrap();
        assert!(old.is_empty());
        assert_eq!(
            steps(&s.ingest(batch(0, 10, 0), 0).unwrap().ready),
            (0..10).collect::<Vec<_>>()
        );
        // Ahead of a gap: held back.
        let r = s.ingest(batch(20, 10, 0), 0).unwrap();
        assert!(r.ready.is_empty());
        assert_eq!(s.through(), Some(9));
        // A resend overlapping what is there fills the gap.
        let r = s.ingest(batch(5, 20, 0), 0).unwrap();
        assert_eq!((r.new, r.duplicates), (10, 10));
        assert_eq!(steps(&r.ready), (10..30).collect::<Vec<_>>());
        assert_eq!(s.ingest(batch(0, 30, 0), 0).unwrap().new, 0);
        let st = s.status();
        assert_eq!(
            (st.steps, st.through, st.duplicates, st.lost),
            (30, Some(29), 40, 0)
        );
        // Steps the car lost do not hold the acknowledgement back.
        let r = s.ingest(batch(35, 5, 5), 0).unwrap();
        assert_eq!(steps(&r.ready), (35..40).collect::<Vec<_>>());
        assert_eq!(s.status().lost, 5);
        drop(s);
        // A restarted trainer has the same steps, in order, once each.
        let (s, old) = CarStore::open(dir.path(), "sim").unwrap();
        let want: Vec<u64> = (0..30).chain(35..40).collect();
        assert_eq!(steps(&old), want);
        assert_eq!(s.through(), Some(39));
        assert_eq!(s.status().steps, 35);
    }
}
