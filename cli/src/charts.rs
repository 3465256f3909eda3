//! Charts as PNG: lap times over practice (like the paper's Fig. 8) and running minima of
//! several runs (Fig. 9).

use std::path::Path;

use anyhow::Result;
pub use fastrlap_plot::{Chart, blue, green, legend_box, red};

use tiny_skia::Color;

use fastrlap_practice::metrics::Metrics;

/// Lap time against practice time, with the best so far and the demo and expert laps.
pub fn laps_chart(m: &Metrics, path: &Path) -> Result<()> {
    let minutes = |t: f64| t / 60.0;
    // The first laps of a run can be ten times the demo lap; a scale that fits them hides
    // the progress that matters, so they are drawn at the top edge and counted in a note.
    let cap = 2.5 * m.demo_lap_s;
    let slowest = m.laps.iter().map(|l| l.lap_s).fold(m.demo_lap_s, f64::max);
    let top = slowest.min(cap) * 1.1;
    let laps: Vec<(f64, f64)> = m
        .laps
        .iter()
        .map(|l| (minutes(l.t_s), l.lap_s.min(top)))
        .collect();
    let bottom = (laps.iter().map(|p| p.1).fold(m.expert_lap_s, f64::min) * 0.8).max(0.0);
    let title = format!("{}: lap times while practising", m.track);
    let mut c = Chart::new(
        &title,
        "practice time (min)",
        "lap time (s)",
        (0.0, m.minutes.max(0.1)),
        (bottom, top),
    )?;
    c.level(m.demo_lap_s, "demo lap", green());
    c.level(m.expert_lap_s, "expert", red());
    c.line(&laps, Color::from_rgba8(150, 170, 220, 255), 1.5);
    c.dots(&laps, blue());
    let mut best = f64::INFINITY;
    let running: Vec<(f64, f64)> = laps
        .iter()
        .map(|(t, l)| {
            best = best.min(*l);
            (*t, best)
        })
        .collect();
    c.line(&running, Color::BLACK, 2.5);
    c.legend(0, "lap", blue());
    c.legend(1, "best so far", Color::BLACK);
    let off_scale = m.laps.iter().filter(|l| l.lap_s > top).count();
    if off_scale > 0 {
        let laps = if off_scale == 1 { "lap" } else { "laps" };
        c.note(&format!(
            "{off_scale} {laps} slower than {top:.0} s drawn at the top"
        ));
    }
    c.save(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use fastrlap_practice::metrics::{Lap, Metrics};

    fn lap(t_s: f64, lap_s: f64) -> Lap {
        Lap {
            t_s,
            lap_s,
            collisions: 0,
        }
    }

    /// A first lap ten times the demo lap is drawn at the top edge and the scale fits the
    /// rest, so the later laps stay readable.
    #[test]
    fn a_very_slow_first_lap_does_not_set_the_scale() {
        let m = Metrics {
            track: "test".into(),
            seed: 0,
            minutes: 10.0,
            demo_lap_s: 30.0,
            expert_lap_s: 10.0,
            t2f_s: Some(200.0),
            best_lap_s: Some(22.0),
            median_last5_s: Some(24.0),
            collisions_total: 0,
            collisions_median_last5: Some(0.0),
            laps: vec![lap(200.0, 300.0), lap(230.0, 26.0), lap(560.0, 22.0)],
            updates: 0,
            wall_s: 0.0,
            ablations: vec![],
            encoder: String::new(),
            method: vec![],
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("laps.png");
        laps_chart(&m, &path).unwrap();
        let png = tiny_skia::Pixmap::load_png(&path).unwrap();
        let blue = blue().to_color_u8();
        let rows_with_blue: Vec<u32> = (0..png.height())
            .filter(|y| {
                (0..png.width()).any(|x| {
                    let p = png.pixel(x, *y).unwrap();
                    (p.red(), p.green(), p.blue()) == (blue.red(), blue.green(), blue.blue())
                })
            })
            .collect();
        // Plot from y = 75 to 490: the off-scale lap sits at the top, the 22 s lap near the
        // bottom of a 0..82.5 s scale, well apart.
        let (first, last) = (rows_with_blue[0], *rows_with_blue.last().unwrap());
        assert!((70..=82).contains(&first), "top dot at row {first}");
        assert!(last > 350, "fastest lap at row {last}");
    }
}
