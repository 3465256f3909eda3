//! What the soak proves once the run is over, from what the run left on disk: the
//! trainer's store, the recordings, metrics.json, and the samples taken while it ran.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use fastrlap_core::recording::Recording;
use fastrlap_link::framed;
use fastrlap_link::wire::{self, Kind, StepBatch};
use fastrlap_practice::laps::{LapCounter, TruthPoint};
use fastrlap_practice::metrics::Metrics;
use serde::Serialize;

use super::Injected;
use crate::resident::{Resident, theil_sen};

/// Every step the controller published against what the trainer stored.
#[derive(Debug, Serialize)]
pub struct Steps {
    pub published: u64,
    pub stored: u64,
    pub lost: u64,
    pub duplicated: u64,
    /// Steps the car declared lost before they reached its uplink.
    pub declared_lost: u64,
    /// The first missing steps, as ranges.
    pub missing: Vec<(u64, u64)>,
    /// Why steps were lost, where the faults explain it.
    pub lost_because: Option<String>,
}

/// Reads `data/<car>/steps.log`, the trainer's store, without changing it.
pub fn steps(data: &Path, car: &str, published: u64) -> Result<Steps> {
    let path = data.join(car).join("steps.log");
    let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let (frames, _) = framed::split(&bytes);
    let mut count = vec![0u32; published as usize];
    let (mut stored, mut duplicated, mut declared_lost, mut beyond) = (0u64, 0u64, 0u64, 0u64);
    for f in frames {
        let batch: StepBatch = wire::decode(Kind::Steps, &f.payload)
            .with_context(|| format!("{}: a stored batch does not decode", path.display()))?;
        declared_lost += batch.lost_before;
        for s in &batch.steps {
            match count.get_mut(s.step as usize) {
                Some(c) => {
                    *c += 1;
                    if *c == 1 {
                        stored += 1;
                    } else {
                        duplicated += 1;
                    }
                }
                None => beyond += 1,
            }
        }
    }
    let mut missing = Vec::new();
    let mut lost = 0;
    let mut i = 0;
    while i < count.len() {
        if count[i] == 0 {
            let start = i;
            while i < count.len() && count[i] == 0 {
                i += 1;
            }
            lost += (i - start) as u64;
            if missing.len() < 20 {
                missing.push((start as u64, i as u64 - 1));
            }
        } else {
            i += 1;
        }
    }
    Ok(Steps {
        published,
        // Steps numbered past what the supervisor saw published count as stored, not lost.
        stored: stored + beyond,
        lost,
        duplicated,
        declared_lost,
        missing,
        lost_because: None,
    })
}

/// The one way a fault is meant to lose steps: the uplink killed while the spool's disk is
/// full, when more steps wait in its memory than the controller's topic keeps for a
/// restarted uplink (its history). Those are declared lost by the car.
pub fn explain_loss(steps: &mut Steps, faults: &[Injected]) -> bool {
    if steps.lost == 0 {
        return true;
    }
    let uplink_killed_while_full = faults.iter().any(|k| {
        k.fault
            == super::faults::Fault::Kill {
                service: "fastrlap-uplink".into(),
            }
            && faults.iter().any(|f| {
                f.fault.kind() == "spool_full"
                    && f.at_ns <= k.at_ns
                    && k.at_ns <= f.at_ns + (f.fault.duration_s() * 1e9) as u64
            })
    });
    if uplink_killed_while_full && steps.lost <= steps.declared_lost {
        let history = <fastrlap_core::messages::StepRecord as fastrlap_core::bus::Topic>::HISTORY;
        steps.lost_because = Some(format!(
            "declared lost by the car: the uplink was killed while steps waited in its memory \
             for the spool's full disk, more than the {history} the controller's topic keeps \
             for a restarted uplink"
        ));
        return true;
    }
    false
}

/// The recordings of the run, in the order the recorder's starts wrote them.
pub fn recording_files(run: &Path) -> Vec<PathBuf> {
    let mut files: Vec<(u32, PathBuf)> = std::fs::read_dir(run)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let n = match name.strip_prefix("practice.")?.strip_suffix(".mcap")? {
                "" => return None,
                n => n.parse().ok()?,
            };
            Some((n, e.path()))
        })
        .collect();
    if run.join("practice.mcap").is_file() {
        files.push((0, run.join("practice.mcap")));
    }
    files.sort();
    files.into_iter().map(|(_, p)| p).collect()
}

/// One recording file, as read after the run.
#[derive(Debug, Serialize)]
pub struct RecordingCheck {
    pub file: String,
    /// "whole", "salvaged" (cut off by a kill, read up to there) or "unreadable".
    pub state: &'static str,
    pub error: Option<String>,
    pub messages: usize,
    /// Of a salvaged file: from its last message to the kill that cut it, s.
    pub lost_before_kill_s: Option<f64>,
}

/// Reads every recording; returns the checks and the recordings that could be read.
pub fn recordings(
    files: &[PathBuf],
    car: &str,
    faults: &[Injected],
) -> (Vec<RecordingCheck>, Vec<Recording>) {
    let mut checks = Vec::new();
    let mut read = Vec::new();
    for file in files {
        let name = file.display().to_string();
        match Recording::salvage(file, Some(car), false) {
            Ok(rec) => {
                let last_ns = rec
                    .truth
                    .iter()
                    .map(|t| t.capture_ns)
                    .chain(rec.telemetry.iter().map(|t| t.capture_ns))
                    .chain(rec.states.iter().map(|s| s.capture_ns))
                    .max()
                    .unwrap_or(0);
                let lost = rec.cut_at.and_then(|_| {
                    faults
                        .iter()
                        .filter(|f| f.fault.service() == Some("fastrlap-recorder"))
                        .filter(|f| f.fault.kind() == "kill" && f.at_ns >= last_ns)
                        .map(|f| (f.at_ns - last_ns) as f64 * 1e-9)
                        .reduce(f64::min)
                });
                checks.push(RecordingCheck {
                    file: name,
                    state: if rec.cut_at.is_some() {
                        "salvaged"
                    } else {
                        "whole"
                    },
                    error: None,
                    messages: rec.truth.len()
                        + rec.states.len()
                        + rec.commands.len()
                        + rec.telemetry.len()
                        + rec.camera_frames,
                    lost_before_kill_s: lost,
                });
                read.push(rec);
            }
            Err(e) => checks.push(RecordingCheck {
                file: name,
                state: "unreadable",
                error: Some(e.to_string()),
                messages: 0,
                lost_before_kill_s: None,
            }),
        }
    }
    (checks, read)
}

/// How the car answered one fault that silenced its commands or their features.
#[derive(Debug, Serialize)]
pub struct Braking {
    pub fault: usize,
    pub service: String,
    /// "within", "late", "already_braking", "missed", "unrecorded" (no recorder then) or
    /// "vehicle_down" (the simulator itself was down or paused then).
    pub outcome: &'static str,
    /// From the fault to the brakes, ms.
    pub latency_ms: Option<f64>,
}

/// The brakes after every fault that silenced the controller or the encoder, from the
/// recordings: the failsafe's (its telemetry, when the commands stop) or the controller's
/// stop command (its watchdog, when the features stop), whichever came first.
/// `deadline_ms`: the longer of the command timeout and the watchdog, and two control periods.
pub fn braking(faults: &[Injected], recs: &[Recording], deadline_ms: f64) -> Vec<Braking> {
    let failsafe = recs
        .iter()
        .flat_map(|r| &r.telemetry)
        .filter_map(|t| match t.kind.as_str() {
            "failsafe_brake" => Some((t.capture_ns, true)),
            "failsafe_released" => Some((t.capture_ns, false)),
            _ => None,
        });
    let commands = recs
        .iter()
        .flat_map(|r| &r.commands)
        .map(|c| (c.capture_ns, c.mode == "stop"));
    let mut events: Vec<(u64, bool)> = failsafe.chain(commands).collect();
    events.sort_unstable();
    let mut truth: Vec<u64> = recs
        .iter()
        .flat_map(|r| r.truth.iter().map(|t| t.capture_ns))
        .collect();
    truth.sort_unstable();
    let ms = |ns: u64| ns as f64 * 1e-6;
    let window_ns = ((deadline_ms + 1000.0) * 1e6) as u64;
    faults
        .iter()
        .enumerate()
        .filter(|(_, f)| f.fault.must_brake())
        .map(|(i, f)| {
            let t = f.at_ns;
            let vehicle_down = faults.iter().any(|g| {
                g.fault.service() == Some("fastrlap-sensors")
                    && g.at_ns <= t + window_ns
                    && g.at_ns + ((g.fault.duration_s() + 2.0) * 1e9) as u64 >= t
            });
            let recorded = truth
                .iter()
                .any(|&s| s >= t.saturating_sub(1_000_000_000) && s <= t)
                && truth.iter().any(|&s| s > t + window_ns);
            let before = events.iter().rev().find(|(at, _)| *at <= t);
            let after = events.iter().find(|(at, brake)| *at > t && *brake);
            let (outcome, latency_ms) = if vehicle_down {
                ("vehicle_down", None)
            } else if !recorded {
                ("unrecorded", None)
            } else if before.is_some_and(|(_, brake)| *brake) {
                ("already_braking", Some(0.0))
            } else {
                match after {
                    Some((at, _)) if ms(at - t) <= deadline_ms => ("within", Some(ms(at - t))),
                    Some((at, _)) => ("late", Some(ms(at - t))),
                    None => ("missed", None),
                }
            };
            Braking {
                fault: i,
                service: f.fault.service().unwrap_or_default().to_string(),
                outcome,
                latency_ms,
            }
        })
        .collect()
}

/// metrics.json against the ground truth in the recordings.
#[derive(Debug, Serialize)]
pub struct MetricsCheck {
    pub metric_laps: usize,
    pub recorded_laps: usize,
    /// Recorded laps found in metrics.json, in order, with the same lap time.
    pub matched: usize,
    pub metric_collisions: u32,
    pub recorded_collisions: u32,
    pub agree: bool,
}

/// Every lap the recordings saw must be one of metrics.json's, in order and with the same
/// time; laps and collisions in a recorder's gap are in metrics.json only.
pub fn metrics(run: &Path, recs: &[Recording]) -> Result<MetricsCheck> {
    let path = run.join("metrics.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let m: Metrics =
        serde_json::from_str(&text).with_context(|| format!("{} is malformed", path.display()))?;
    let mut counter = LapCounter::default();
    for t in recs.iter().flat_map(|r| &r.truth) {
        counter.observe(TruthPoint::from(t));
    }
    let recorded = counter.laps();
    let mut matched = 0;
    let mut laps = m.laps.iter();
    for lap in recorded {
        if laps.by_ref().any(|l| l.lap_s == lap.lap_s) {
            matched += 1;
        }
    }
    let recorded_collisions = counter.collisions_total();
    Ok(MetricsCheck {
        metric_laps: m.laps.len(),
        recorded_laps: recorded.len(),
        matched,
        metric_collisions: m.collisions_total,
        recorded_collisions,
        agree: matched == recorded.len() && recorded_collisions <= m.collisions_total,
    })
}

/// One sample of a service's process.
#[derive(Debug, Clone, Serialize)]
pub struct Sample {
    pub t_s: f64,
    pub pid: u32,
    pub memory: Resident,
    pub fds: u64,
}

/// A service's memory and descriptors over the run.
#[derive(Debug, Serialize)]
pub struct Growth {
    pub instances: usize,
    pub samples: usize,
    pub rss_mib_first: f64,
    pub rss_mib_last: f64,
    pub rss_mib_max: f64,
    /// Least-squares slope of resident memory after warm-up, each process on its own,
    /// weighted by how long it was sampled; null when none lived past warm-up for long.
    pub rss_mib_per_h: Option<f64>,
    /// The same for its anonymous pages, and for its shared ones (see [`Resident`]).
    pub anon_mib_per_h: Option<f64>,
    pub shmem_mib_per_h: Option<f64>,
    /// The trend of resident memory, and of the anonymous pages, after warm-up: the
    /// Theil-Sen slope (the median of the slopes between pairs of samples), weighted as
    /// above. A buffer held for seconds (a burst after the link comes back) moves a
    /// least-squares slope over a short life by megabytes an hour; it does not move the
    /// median, while memory that is never given back (a leak, a ratchet) does. The soak
    /// judges growth by this one.
    pub rss_trend_mib_per_h: Option<f64>,
    pub anon_trend_mib_per_h: Option<f64>,
    pub fds_min: u64,
    pub fds_max: u64,
    pub fds_per_h: Option<f64>,
    /// Minutes sampled after warm-up, over its processes.
    pub measured_min: f64,
}

/// Growth per hour of each service, from samples taken after `warm_up_s` of the run and
/// as long of each process's life: a restarted process warms up again (it touches its
/// code's pages and fills its allocator's pools for minutes).
pub fn growth(samples: &BTreeMap<String, Vec<Sample>>, warm_up_s: f64) -> BTreeMap<String, Growth> {
    samples
        .iter()
        .filter(|(_, v)| !v.is_empty())
        .map(|(service, v)| {
            let mut by_pid: BTreeMap<u32, Vec<&Sample>> = BTreeMap::new();
            for s in v {
                by_pid.entry(s.pid).or_default().push(s);
            }
            let (mut rss_w, mut anon_w, mut shmem_w) = (0.0, 0.0, 0.0);
            let (mut rss_trend_w, mut anon_trend_w) = (0.0, 0.0);
            let (mut fds_w, mut span_total) = (0.0, 0.0);
            for life in by_pid.values() {
                let born = life[0].t_s;
                let warm: Vec<&&Sample> = life
                    .iter()
                    .filter(|s| s.t_s >= warm_up_s && s.t_s - born >= warm_up_s)
                    .collect();
                if warm.len() < 3 {
                    continue;
                }
                let span = warm[warm.len() - 1].t_s - warm[0].t_s;
                if span < 60.0 {
                    continue;
                }
                let slope = |y: &dyn Fn(&Sample) -> f64| {
                    let n = warm.len() as f64;
                    let mx = warm.iter().map(|s| s.t_s).sum::<f64>() / n;
                    let my = warm.iter().map(|s| y(s)).sum::<f64>() / n;
                    let sxy: f64 = warm.iter().map(|s| (s.t_s - mx) * (y(s) - my)).sum();
                    let sxx: f64 = warm.iter().map(|s| (s.t_s - mx).powi(2)).sum();
                    sxy / sxx * 3600.0
                };
                rss_w += slope(&|s| s.memory.rss_kib as f64 / 1024.0) * span;
                anon_w += slope(&|s| s.memory.anon_kib as f64 / 1024.0) * span;
                rss_trend_w += trend_per_h(&warm, |s| s.memory.rss_kib) * span;
                anon_trend_w += trend_per_h(&warm, |s| s.memory.anon_kib) * span;
                shmem_w += slope(&|s| s.memory.shmem_kib as f64 / 1024.0) * span;
                fds_w += slope(&|s| s.fds as f64) * span;
                span_total += span;
            }
            let mib = |s: &Sample| s.memory.rss_kib as f64 / 1024.0;
            let after: Vec<&Sample> = v.iter().filter(|s| s.t_s >= warm_up_s).collect();
            let fds = if after.is_empty() {
                v.iter().collect()
            } else {
                after
            };
            (
                service.clone(),
                Growth {
                    instances: by_pid.len(),
                    samples: v.len(),
                    rss_mib_first: mib(&v[0]),
                    rss_mib_last: mib(&v[v.len() - 1]),
                    rss_mib_max: v.iter().map(mib).fold(0.0, f64::max),
                    rss_mib_per_h: (span_total > 0.0).then(|| rss_w / span_total),
                    anon_mib_per_h: (span_total > 0.0).then(|| anon_w / span_total),
                    shmem_mib_per_h: (span_total > 0.0).then(|| shmem_w / span_total),
                    rss_trend_mib_per_h: (span_total > 0.0).then(|| rss_trend_w / span_total),
                    anon_trend_mib_per_h: (span_total > 0.0).then(|| anon_trend_w / span_total),
                    fds_min: fds.iter().map(|s| s.fds).min().unwrap_or(0),
                    fds_max: fds.iter().map(|s| s.fds).max().unwrap_or(0),
                    fds_per_h: (span_total > 0.0).then(|| fds_w / span_total),
                    measured_min: span_total / 60.0,
                },
            )
        })
        .collect()
}

/// The Theil-Sen slope of `kib(sample)` over `samples`, MiB per hour: the median of the
/// slopes between every pair (of at most 400 samples evenly spread over them).
fn trend_per_h(samples: &[&&Sample], kib: impl Fn(&Sample) -> u64) -> f64 {
    let points: Vec<(f64, f64)> = samples
        .iter()
        .map(|s| (s.t_s, kib(s) as f64 / 1024.0))
        .collect();
    theil_sen(&points) * 3600.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples(pid: u32, from_s: f64, to_s: f64, memory: impl Fn(f64) -> Resident) -> Vec<Sample> {
        (0..)
            .map(|i| from_s + 5.0 * i as f64)
            .take_while(|t| *t <= to_s)
            .map(|t_s| Sample {
                t_s,
                pid,
                memory: memory(t_s),
                fds: 12,
            })
            .collect()
    }

    fn kib(mib: f64) -> u64 {
        (mib * 1024.0) as u64
    }

    /// Growth is each process's own slope after warm-up: a restart's fresh (smaller)
    /// process is not a fall, and a warm-up's climb is not growth.
    #[test]
    fn growth_is_measured_per_process_after_warm_up() {
        // 60 MiB, climbing 30 MiB in its first 8 minutes, then 2 MiB/h; killed at 40 min
        // and restarted, with the same shape.
        let shape = |born: f64| {
            move |t: f64| {
                let age = t - born;
                let mib =
                    60.0 + 30.0 * (age / 480.0).min(1.0) + 2.0 * (age - 480.0).max(0.0) / 3600.0;
                Resident {
                    rss_kib: kib(mib),
                    anon_kib: kib(mib - 20.0),
                    shmem_kib: kib(5.0),
                }
            }
        };
        let mut v = samples(1, 0.0, 2400.0, shape(0.0));
        v.extend(samples(2, 2405.0, 7200.0, shape(2405.0)));
        let g = growth(&BTreeMap::from([("svc".to_string(), v)]), 600.0);
        let g = &g["svc"];
        assert_eq!(g.instances, 2);
        let per_h = g.rss_mib_per_h.unwrap();
        assert!((per_h - 2.0).abs() < 0.6, "{per_h}");
        assert!((g.anon_mib_per_h.unwrap() - per_h).abs() < 0.01, "{g:?}");
        assert!(g.shmem_mib_per_h.unwrap().abs() < 0.01, "{g:?}");
        assert_eq!((g.fds_min, g.fds_max), (12, 12));
        assert!(g.fds_per_h.unwrap().abs() < 1e-9);
    }

    /// The bus's shared memory becoming resident as it is touched is told apart from a
    /// growing heap.
    #[test]
    fn shared_pages_touched_are_told_apart_from_the_heap() {
        // 4 MiB of the bus's segments touched over the first 40 minutes; the heap flat.
        let memory = |t: f64| {
            let shmem = 4.0 * (t / 2400.0).min(1.0);
            Resident {
                rss_kib: kib(30.0 + shmem),
                anon_kib: kib(10.0),
                shmem_kib: kib(shmem),
            }
        };
        let g = growth(
            &BTreeMap::from([("svc".to_string(), samples(1, 0.0, 7200.0, memory))]),
            600.0,
        );
        let g = &g["svc"];
        assert!(g.rss_mib_per_h.unwrap() > 1.0, "{g:?}");
        assert!(g.anon_mib_per_h.unwrap().abs() < 0.01, "{g:?}");
        assert!((g.shmem_mib_per_h.unwrap() - g.rss_mib_per_h.unwrap()).abs() < 0.01);
    }

    /// Buffers held for seconds and given back (bursts after the link comes back) are not
    /// growth, though a least-squares slope over a short life says they are; memory never
    /// given back is, and the trend sees it.
    #[test]
    fn bursts_given_back_are_not_growth_and_a_leak_is() {
        // 6 MiB of heap for 40 minutes with a burst of +7 MiB for 10 s every 4 minutes,
        // and one of a minute at its end.
        let bursts = |t: f64| {
            let burst = t % 240.0 >= 230.0 || t >= 2340.0;
            let anon = 6.0 + if burst { 7.0 } else { 0.0 };
            Resident {
                rss_kib: kib(anon + 20.0),
                anon_kib: kib(anon),
                shmem_kib: kib(1.0),
            }
        };
        let v = samples(1, 0.0, 2400.0, bursts);
        let g = &growth(&BTreeMap::from([("svc".to_string(), v)]), 600.0)["svc"];
        assert!(g.rss_mib_per_h.unwrap() > 1.0, "{g:?}");
        assert!(g.rss_trend_mib_per_h.unwrap().abs() < 0.01, "{g:?}");
        assert!(g.anon_trend_mib_per_h.unwrap().abs() < 0.01, "{g:?}");
        // The same with 2 MiB/h that stays.
        let leak = |t: f64| {
            let mut r = bursts(t);
            r.anon_kib += kib(2.0 * t / 3600.0);
            r.rss_kib += kib(2.0 * t / 3600.0);
            r
        };
        let v = samples(1, 0.0, 2400.0, leak);
        let g = &growth(&BTreeMap::from([("svc".to_string(), v)]), 600.0)["svc"];
        let trend = g.anon_trend_mib_per_h.unwrap();
        assert!((trend - 2.0).abs() < 0.1, "{g:?}");
    }

    /// A store holding each step once, one twice and a gap is counted as such.
    #[test]
    fn stored_steps_are_counted_against_the_published() {
        use fastrlap_link::wire::WireStep;
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("car")).unwrap();
        let mut w = framed::FrameWriter::open(&dir.path().join("car/steps.log")).unwrap();
        for (first, n) in [(0u64, 10u64), (5, 10), (20, 5)] {
            let batch = StepBatch {
                car: "car".into(),
                lost_before: 0,
                steps: (first..first + n).map(WireStep::zeroed).collect(),
            };
            w.append(
                first,
                first + n - 1,
                &wire::encode(Kind::Steps, &batch, true),
            )
            .unwrap();
        }
        let s = steps(dir.path(), "car", 26).unwrap();
        assert_eq!((s.stored, s.duplicated, s.lost), (20, 5, 6), "{s:?}");
        assert_eq!(s.missing, vec![(15, 19), (25, 25)]);
    }
}
