//! `paths.png`: laps driven, seen from above.

use super::*;

/// `paths.png`: the track from above with an early, a middle and the best lap's path (or,
/// with no lap, the path driven since the last start).
pub(super) fn paths_picture(
    world: &World,
    m: &Metrics,
    paths: &[Vec<Vec2>],
    driven: &[Vec2],
    out: &Path,
) -> Result<()> {
    use crate::charts::{blue, green, legend_box, red};
    let mut canvas = crate::picture::MapCanvas::new(world, 900)?;
    canvas.draw_track(world);
    let mut picks: Vec<(usize, &str, tiny_skia::Color)> = Vec::new();
    if !paths.is_empty() {
        let best = m
            .laps
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.lap_s.total_cmp(&b.1.lap_s))
            .map_or(0, |(i, _)| i);
        picks.push((0, "first lap", blue()));
        let middle = paths.len() / 2;
        if middle != 0 && middle != best {
            picks.push((middle, "middle lap", green()));
        }
        if best != 0 {
            picks.push((best, "best lap", red()));
        }
    }
    let mut legend = Vec::new();
    for (i, label, color) in &picks {
        canvas.stroke(&paths[*i], false, *color, 3.0);
        let line = format!("{label} ({}): {:.1} s", i + 1, m.laps[*i].lap_s);
        legend.push((line, *color));
    }
    if picks.is_empty() {
        canvas.stroke(driven, false, blue(), 3.0);
        legend.push(("no lap completed: the path driven".to_string(), blue()));
    }
    legend_box(&mut canvas.pixmap, 4.0, 4.0, &legend);
    canvas.save(out)
}
