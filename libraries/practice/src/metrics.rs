//! `metrics.json`: the paper's measures of a practice run (time to the first lap, best
//! lap, the last five laps, collisions), made the same way in process and across processes.

use serde::{Deserialize, Serialize};

use crate::laps::LapCounter;

/// One lap of practice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lap {
    /// Practice time when it ended, s.
    pub t_s: f64,
    pub lap_s: f64,
    pub collisions: u32,
}

/// `metrics.json`: the paper's measures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Metrics {
    pub track: String,
    pub seed: u64,
    pub minutes: f64,
    pub demo_lap_s: f64,
    pub expert_lap_s: f64,
    /// Time to the first lap from the start of practice (null: no lap).
    pub t2f_s: Option<f64>,
    pub best_lap_s: Option<f64>,
    pub median_last5_s: Option<f64>,
    pub collisions_total: u32,
    pub collisions_median_last5: Option<f64>,
    pub laps: Vec<Lap>,
    pub updates: u64,
    pub wall_s: f64,
    pub ablations: Vec<String>,
    /// The encoder model the features came from (absent in older files).
    #[serde(default)]
    pub encoder: String,
    /// The learning options it ran with, as command-line words (absent in older files).
    #[serde(default)]
    pub method: Vec<String>,
}

/// The median of `v` (the mean of the middle two of an even count), None when empty.
pub fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

/// What a run was, besides its laps.
#[derive(Debug, Clone)]
pub struct Run {
    pub track: String,
    pub seed: u64,
    pub minutes: f64,
    pub demo_lap_s: f64,
    pub expert_lap_s: f64,
    pub updates: u64,
    pub wall_s: f64,
    pub ablations: Vec<String>,
    pub encoder: String,
    pub method: Vec<String>,
}

impl Metrics {
    /// The metrics of a run whose laps and collisions `laps` counted.
    pub fn new(run: Run, laps: &LapCounter) -> Metrics {
        let mut m = Metrics {
            track: run.track,
            seed: run.seed,
            minutes: run.minutes,
            demo_lap_s: run.demo_lap_s,
            expert_lap_s: run.expert_lap_s,
            t2f_s: None,
            best_lap_s: None,
            median_last5_s: None,
            collisions_total: laps.collisions_total(),
            collisions_median_last5: None,
            laps: laps.laps().to_vec(),
            updates: run.updates,
            wall_s: run.wall_s,
            ablations: run.ablations,
            encoder: run.encoder,
            method: run.method,
        };
        m.summarise();
        m
    }

    fn summarise(&mut self) {
        self.t2f_s = self.laps.first().map(|l| l.t_s);
        self.best_lap_s = self.laps.iter().map(|l| l.lap_s).reduce(f64::min);
        let last5: Vec<&Lap> = self.laps.iter().rev().take(5).collect();
        self.median_last5_s = median(last5.iter().map(|l| l.lap_s).collect());
        self.collisions_median_last5 =
            median(last5.iter().map(|l| f64::from(l.collisions)).collect());
    }
}
