//! `fastrlap report`: several runs' metrics side by side (the paper's Tab. 2) and their
//! running-minimum lap times in one chart (its Fig. 9).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use tiny_skia::Color;

use fastrlap_plot::Chart;
use fastrlap_practice::metrics::Metrics;

#[derive(Args)]
pub struct ReportArgs {
    /// Run folders, each with the metrics.json of `fastrlap practice` or `fastrlap
    /// experiment`; or one sweep's folder (`fastrlap sweep`), or two to compare (before,
    /// after).
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// Where to draw the chart: the runs' running-minimum lap times, or a sweep's best lap
    /// so far per track (of two sweeps, the second's with the first's medians as thin
    /// lines) [default: report.png in the last folder]
    #[arg(long)]
    pub chart: Option<PathBuf>,
}

impl ReportArgs {
    /// The chart's file: beside the runs it draws, not wherever the command was run.
    fn chart_path(&self) -> PathBuf {
        self.chart.clone().unwrap_or_else(|| {
            self.dirs
                .last()
                .map_or_else(PathBuf::new, |d| d.join("report.png"))
        })
    }
}

fn load(dir: &Path) -> Result<Metrics> {
    let path = dir.join("metrics.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{} is not a run's metrics", path.display()))
}

fn label(dir: &Path) -> String {
    dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// The markdown table, one row per run.
pub fn table(runs: &[(String, Metrics)]) -> String {
    let fmt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1}"));
    let mut t = String::from(
        "| run | track | ablations | seed | demo (s) | expert (s) | T2F (s) | to <= demo (s) | to <= 0.6 demo (s) | best (s) | best/demo | median last 5 (s) | collisions | collisions median last 5 | laps | sim min | wall (s) |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for (name, m) in runs {
        let ablations = if m.ablations.is_empty() {
            "none".to_string()
        } else {
            m.ablations.join(", ")
        };
        t += &format!(
            "| {name} | {} | {ablations} | {} | {:.1} | {:.1} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.0} | {:.0} |\n",
            m.track,
            m.seed,
            m.demo_lap_s,
            m.expert_lap_s,
            fmt(m.t2f_s),
            fmt(time_to(m, 1.0)),
            fmt(time_to(m, 0.6)),
            fmt(m.best_lap_s),
            m.best_lap_s
                .map_or("-".to_string(), |b| format!("{:.2}", b / m.demo_lap_s)),
            fmt(m.median_last5_s),
            m.collisions_total,
            fmt(m.collisions_median_last5),
            m.laps.len(),
            m.minutes,
            m.wall_s,
        );
    }
    t
}

/// Practice time at the end of the first lap at most `fraction` of the demo lap: how soon
/// a run reaches a given lap time.
pub fn time_to(m: &Metrics, fraction: f64) -> Option<f64> {
    m.laps
        .iter()
        .find(|l| l.lap_s <= fraction * m.demo_lap_s)
        .map(|l| l.t_s)
}

/// The best lap so far against practice time (minutes), in seconds or, `relative`, as a
/// fraction of the demo lap.
fn running_min(m: &Metrics, relative: bool) -> Vec<(f64, f64)> {
    let scale = if relative { 1.0 / m.demo_lap_s } else { 1.0 };
    let mut best = f64::INFINITY;
    let mut pts = Vec::new();
    for l in &m.laps {
        if l.lap_s < best {
            if best.is_finite() {
                pts.push((l.t_s / 60.0, best * scale));
            }
            best = l.lap_s;
            pts.push((l.t_s / 60.0, best * scale));
        }
    }
    if let Some(&(_, y)) = pts.last() {
        pts.push((m.minutes, y));
    }
    pts
}

/// Line colours of charts with one line per run or track.
pub const PALETTE: [(u8, u8, u8); 8] = [
    (40, 90, 200),
    (200, 40, 40),
    (30, 150, 60),
    (150, 60, 180),
    (230, 140, 20),
    (20, 160, 170),
    (120, 80, 40),
    (90, 90, 90),
];

/// One chart of every run's running-minimum lap time.
pub fn chart(runs: &[(String, Metrics)], path: &Path) -> Result<()> {
    let one_track = runs.windows(2).all(|w| w[0].1.track == w[1].1.track);
    let relative = !one_track;
    let series: Vec<Vec<(f64, f64)>> = runs.iter().map(|(_, m)| running_min(m, relative)).collect();
    let minutes = runs.iter().map(|(_, m)| m.minutes).fold(0.1, f64::max);
    let demo = if relative { 1.0 } else { runs[0].1.demo_lap_s };
    let all_y = series.iter().flatten().map(|p| p.1);
    let lowest = all_y.clone().fold(demo, f64::min);
    let (lo, hi) = ((lowest * 0.8).max(0.0), demo * 2.5);
    let (title, y_label) = if relative {
        (
            "best lap so far, runs on several tracks",
            "best lap / demo lap",
        )
    } else {
        ("best lap so far", "lap time (s)")
    };
    let title = if one_track {
        format!("{}: {title}", runs[0].1.track)
    } else {
        title.to_string()
    };
    let mut c = Chart::new(
        &title,
        "practice time (min)",
        y_label,
        (0.0, minutes),
        (lo, hi),
    )?;
    c.level(demo, "demo lap", Color::from_rgba8(120, 120, 120, 255));
    for (i, ((name, _), pts)) in runs.iter().zip(&series).enumerate() {
        let (r, g, b) = PALETTE[i % PALETTE.len()];
        let color = Color::from_rgba8(r, g, b, 255);
        let clipped: Vec<(f64, f64)> = pts.iter().map(|(x, y)| (*x, y.min(hi))).collect();
        c.line(&clipped, color, 2.5);
        c.legend(i, name, color);
    }
    c.save(path)
}

/// A sweep's table and chart, or two sweeps compared.
#[cfg(feature = "trainer")]
fn sweeps(args: &ReportArgs) -> Result<()> {
    use crate::sweep;
    let chart = args.chart_path();
    match args.dirs.as_slice() {
        [one] => {
            let s = sweep::load(one)?;
            print!("{}", sweep::summary::table(&s));
            sweep::summary::chart(&s, None, &chart)?;
        }
        [first, second] => {
            let (a, b) = (sweep::load(first)?, sweep::load(second)?);
            let (na, nb) = (label(first), label(second));
            println!("## {na}\n\n{}", sweep::summary::table(&a));
            println!("## {nb}\n\n{}", sweep::summary::table(&b));
            print!(
                "## {na} against {nb}\n\n{}",
                sweep::compare(&a, &b, (&na, &nb))?
            );
            sweep::summary::chart(&b, Some((&a, &na, &nb)), &chart)?;
        }
        _ => bail!("give one sweep's folder, or two to compare"),
    }
    println!("\nchart: {}", chart.display());
    Ok(())
}

pub fn run(args: ReportArgs) -> Result<()> {
    let is_sweep = |d: &PathBuf| d.join("sweep.json").is_file();
    if args.dirs.iter().any(is_sweep) {
        if !args.dirs.iter().all(is_sweep) {
            bail!("give sweeps' folders (with sweep.json) or runs' folders, not both");
        }
        #[cfg(feature = "trainer")]
        return sweeps(&args);
        #[cfg(not(feature = "trainer"))]
        bail!("this build of fastrlap has no trainer: it reads runs, not sweeps");
    }
    let mut runs = Vec::new();
    for dir in &args.dirs {
        runs.push((label(dir), load(dir)?));
    }
    if runs.is_empty() {
        bail!("no runs given");
    }
    print!("{}", table(&runs));
    let path = args.chart_path();
    chart(&runs, &path)?;
    println!("\nrunning-minimum chart: {}", path.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_to_a_lap_time_is_the_first_lap_at_or_under_it() {
        let m: Metrics = serde_json::from_value(serde_json::json!({
            "track": "t", "seed": 0, "minutes": 10.0, "demo_lap_s": 30.0, "expert_lap_s": 10.0,
            "t2f_s": 100.0, "best_lap_s": 15.0, "median_last5_s": 20.0, "collisions_total": 0,
            "collisions_median_last5": 0.0, "updates": 0, "wall_s": 0.0, "ablations": [],
            "laps": [
                {"t_s": 100.0, "lap_s": 100.0, "collisions": 0},
                {"t_s": 130.0, "lap_s": 30.0, "collisions": 0},
                {"t_s": 150.0, "lap_s": 20.0, "collisions": 0},
                {"t_s": 165.0, "lap_s": 15.0, "collisions": 0}
            ]
        }))
        .unwrap();
        assert_eq!(time_to(&m, 1.0), Some(130.0));
        assert_eq!(time_to(&m, 0.6), Some(165.0));
        assert_eq!(time_to(&m, 0.4), None);
        assert!(table(&[("run".into(), m)]).contains("| 100.0 | 130.0 | 165.0 |"));
    }
}
