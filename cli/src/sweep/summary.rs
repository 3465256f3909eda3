//! A sweep's figures over seeds, per track: the table and the chart.

use std::path::Path;

use anyhow::{Context, Result};
use fastrlap_plot::Chart;
use fastrlap_practice::metrics::{Metrics, median};
use tiny_skia::Color;

use super::SweepFile;
use crate::report::PALETTE;

/// A sweep as read back: its file and each run's metrics, in the file's order.
pub struct Sweep {
    pub file: SweepFile,
    pub runs: Vec<Metrics>,
}

/// A run's metrics.json.
pub fn load_run(dir: &Path) -> Result<Metrics> {
    let path = dir.join("metrics.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{} is not a run's metrics", path.display()))
}

/// Reads DIR/sweep.json and every run's metrics.
pub fn load(dir: &Path) -> Result<Sweep> {
    let path = dir.join("sweep.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let file: SweepFile = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a sweep's file", path.display()))?;
    let runs = file
        .runs
        .iter()
        .map(|r| load_run(&dir.join(&r.dir)))
        .collect::<Result<_>>()?;
    Ok(Sweep { file, runs })
}

/// What one run came to, in a line.
pub fn one_line(m: &Metrics) -> String {
    let s = |v: Option<f64>| v.map_or("none".to_string(), |x| format!("{x:.1} s"));
    format!(
        "first lap {}, best {} (expert {:.1} s)",
        s(m.t2f_s),
        s(m.best_lap_s),
        m.expert_lap_s
    )
}

/// A track's figures over its seeds. A seed with no lap counts as slower than any that
/// lapped (infinite), so a median or worst that is infinite says "no lap".
pub struct TrackFigures {
    pub track: String,
    pub seeds: usize,
    pub lapped: usize,
    pub demo_s: f64,
    pub expert_s: f64,
    /// Sorted, infinite where no lap.
    pub t2f: Vec<f64>,
    pub best: Vec<f64>,
    pub last5: Vec<f64>,
    pub collisions_last5: Vec<f64>,
    /// Collisions before the first lap ended (all of them where none did).
    pub collisions_first: Vec<f64>,
}

fn sorted(v: impl Iterator<Item = f64>) -> Vec<f64> {
    let mut v: Vec<f64> = v.collect();
    v.sort_by(f64::total_cmp);
    v
}

impl TrackFigures {
    pub fn of(track: &str, runs: &[&Metrics]) -> TrackFigures {
        let or_inf = |v: Option<f64>| v.unwrap_or(f64::INFINITY);
        TrackFigures {
            track: track.to_string(),
            seeds: runs.len(),
            lapped: runs.iter().filter(|m| m.t2f_s.is_some()).count(),
            demo_s: runs.first().map_or(f64::NAN, |m| m.demo_lap_s),
            expert_s: runs.first().map_or(f64::NAN, |m| m.expert_lap_s),
            t2f: sorted(runs.iter().map(|m| or_inf(m.t2f_s))),
            best: sorted(runs.iter().map(|m| or_inf(m.best_lap_s))),
            last5: sorted(runs.iter().map(|m| or_inf(m.median_last5_s))),
            collisions_last5: sorted(runs.iter().map(|m| or_inf(m.collisions_median_last5))),
            collisions_first: sorted(
                runs.iter().map(|m| {
                    f64::from(m.laps.first().map_or(m.collisions_total, |l| l.collisions))
                }),
            ),
        }
    }

    pub fn median(v: &[f64]) -> f64 {
        median(v.to_vec()).unwrap_or(f64::NAN)
    }
}

/// The metrics of `track`'s runs, in seed order.
fn runs_of<'a>(sweep: &'a Sweep, track: &str) -> Vec<&'a Metrics> {
    sweep
        .file
        .runs
        .iter()
        .zip(&sweep.runs)
        .filter(|(r, _)| r.track == track)
        .map(|(_, m)| m)
        .collect()
}

/// The figures of each track of `sweep`, in its order.
pub fn by_track(sweep: &Sweep) -> Vec<TrackFigures> {
    sweep
        .file
        .tracks
        .iter()
        .map(|t| TrackFigures::of(t, &runs_of(sweep, t)))
        .collect()
}

/// Seconds and a ratio: "123.4 (4.2)", "-" for no lap.
fn with_ratio(v: f64, of: f64) -> String {
    if v.is_finite() {
        format!("{v:.1} ({:.2})", v / of)
    } else {
        "none".to_string()
    }
}

/// The options a sweep gave its runs; with none, the defaults of the commit its file names
/// (the checkout's when the file was written), since the defaults change between commits.
pub(super) fn method_words(f: &SweepFile) -> String {
    if f.method.is_empty() {
        format!("the defaults of {}", f.commit)
    } else {
        f.method.join(" ")
    }
}

/// Seconds to a tenth, "none" for no lap (infinite).
pub(super) fn secs(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.1}")
    } else {
        "none".to_string()
    }
}

/// The markdown table: a row per track.
pub fn table(sweep: &Sweep) -> String {
    let f = &sweep.file;
    let mut t = format!(
        "{} seeds ({}) x {} simulated minutes; method: {}; commit {}, {}, {} cores, {} {} at \
         once, {}.\n\n",
        f.seeds.len(),
        f.seeds
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(","),
        f.minutes,
        method_words(f),
        f.commit,
        f.cpu,
        f.cores,
        f.jobs,
        if f.jobs == 1 { "run" } else { "runs" },
        f.started,
    );
    t += "| track | demo (s) | expert (s) | lapped | T2F median (s, x demo) | T2F worst (s, x demo) | \
          T2F spread (s) | collisions before the first lap, median | best median (s, x expert) | \
          best worst (s, x expert) | median of last 5 (s) | collisions in last 5, median |\n\
          | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n";
    for g in by_track(sweep) {
        let spread = match (g.t2f.first(), g.t2f.last()) {
            (Some(a), Some(b)) => format!("{}-{}", secs(*a), secs(*b)),
            _ => "-".into(),
        };
        t += &format!(
            "| {} | {:.1} | {:.1} | {}/{} | {} | {} | {spread} | {} | {} | {} | {} | {} |\n",
            g.track,
            g.demo_s,
            g.expert_s,
            g.lapped,
            g.seeds,
            with_ratio(TrackFigures::median(&g.t2f), g.demo_s),
            with_ratio(g.t2f.last().copied().unwrap_or(f64::NAN), g.demo_s),
            secs(TrackFigures::median(&g.collisions_first)),
            with_ratio(TrackFigures::median(&g.best), g.expert_s),
            with_ratio(g.best.last().copied().unwrap_or(f64::NAN), g.expert_s),
            secs(TrackFigures::median(&g.last5)),
            secs(TrackFigures::median(&g.collisions_last5)),
        );
    }
    t
}

/// Best lap so far at `t_min` minutes of practice, as a fraction of the expert's lap;
/// infinite before the first lap.
fn best_by(m: &Metrics, t_min: f64) -> f64 {
    m.laps
        .iter()
        .take_while(|l| l.t_s <= t_min * 60.0)
        .map(|l| l.lap_s / m.expert_lap_s)
        .fold(f64::INFINITY, f64::min)
}

/// A band (time, low, high) and a line (time, value).
type Curves = (Vec<(f64, f64, f64)>, Vec<(f64, f64)>);

/// The best lap so far over `sweep`'s runs of `track` at each time of `grid`, clamped to
/// `lo..hi`: the band from the best to the worst seed (the worst at the top edge until it
/// laps) and the median.
fn best_so_far(sweep: &Sweep, track: &str, grid: &[f64], (lo, hi): (f64, f64)) -> Curves {
    let runs = runs_of(sweep, track);
    let mut band = Vec::new();
    let mut line = Vec::new();
    for &t in grid {
        let at = sorted(runs.iter().map(|m| best_by(m, t)));
        let (Some(&best), Some(&worst)) = (at.first(), at.last()) else {
            continue;
        };
        if best.is_finite() {
            band.push((t, best.clamp(lo, hi), worst.clamp(lo, hi)));
        }
        let mid = TrackFigures::median(&at);
        if mid.is_finite() {
            line.push((t, mid.clamp(lo, hi)));
        }
    }
    (band, line)
}

/// Best lap so far against practice time, per track: the median over seeds as a line and
/// the band from the best to the worst seed. With `before` (a sweep and its name, and this
/// one's name), that sweep's medians are drawn as thin lines of the same colours, so that
/// a comparison shows both.
pub fn chart(sweep: &Sweep, before: Option<(&Sweep, &str, &str)>, path: &Path) -> Result<()> {
    let minutes = match before {
        Some((b, ..)) => sweep.file.minutes.max(b.file.minutes),
        None => sweep.file.minutes,
    };
    let range = (0.5, 4.0);
    let mut c = Chart::new(
        &format!(
            "best lap so far, {} seeds per track",
            sweep.file.seeds.len()
        ),
        "practice time (min)",
        "best lap / expert lap",
        (0.0, minutes),
        range,
    )?;
    c.level(1.0, "expert", Color::from_rgba8(120, 120, 120, 255));
    let grid: Vec<f64> = (0..=400).map(|i| minutes * f64::from(i) / 400.0).collect();
    for (i, track) in sweep.file.tracks.iter().enumerate() {
        let (r, g, b) = PALETTE[i % PALETTE.len()];
        let (band, line) = best_so_far(sweep, track, &grid, range);
        c.band(&band, Color::from_rgba8(r, g, b, 60));
        if let Some((earlier, ..)) = before {
            let (_, median) = best_so_far(earlier, track, &grid, range);
            c.line(&median, Color::from_rgba8(r, g, b, 170), 1.0);
        }
        c.line(&line, Color::from_rgba8(r, g, b, 255), 2.5);
        let demo = runs_of(sweep, track)
            .first()
            .map_or(f64::NAN, |m| m.demo_lap_s / m.expert_lap_s);
        c.legend(
            i,
            &format!("{track} (demo {demo:.1})"),
            Color::from_rgba8(r, g, b, 255),
        );
    }
    if let Some((_, earlier, this)) = before {
        let grey = Color::from_rgba8(120, 120, 120, 255);
        let rows = sweep.file.tracks.len();
        c.legend(rows, &format!("thin: {earlier}"), grey);
        c.legend(rows + 1, &format!("thick: {this}"), grey);
    }
    c.save(path)
}
