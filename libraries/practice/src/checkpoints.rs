//! Checkpoints: sparse goals along the course, picked automatically from the pose estimates
//! of the demo lap (the paper's authors picked them by hand).

use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

/// Default spacing between checkpoints, m (the paper: 15-20 m on large courses).
pub const DEFAULT_SPACING_M: f32 = 18.0;
/// Fewest checkpoints a course gets.
pub const MIN_CHECKPOINTS: usize = 3;

/// A checkpoints file (TOML).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Checkpoints {
    pub format: u32,
    /// Where the points came from (a demo recording).
    #[serde(default)]
    pub source: String,
    /// Checkpoints in driving order, odometry frame (x, y); the first is the start/finish.
    pub points: Vec<[f32; 2]>,
}

impl Checkpoints {
    pub fn load(path: &Path) -> Result<Checkpoints> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read checkpoints {}", path.display()))?;
        let c: Checkpoints = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("checkpoints {}: {e}", path.display()))?;
        if c.format != 1 {
            bail!(
                "checkpoints {}: format {} is not 1",
                path.display(),
                c.format
            );
        }
        if c.points.len() < 2 {
            bail!(
                "checkpoints {}: needs at least 2 points, has {}",
                path.display(),
                c.points.len()
            );
        }
        if c.points.iter().flatten().any(|v| !v.is_finite()) {
            bail!(
                "checkpoints {}: points must be finite numbers",
                path.display()
            );
        }
        Ok(c)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let body = toml::to_string(self).context("checkpoints serialise")?;
        let text = format!(
            "# fastrlap checkpoints: goals in driving order, odometry frame (m); the first is\n\
             # the start/finish, where laps are counted.\n{body}"
        );
        std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
    }
}

/// How far the pose estimate wanders between two passes of a place, m: the simulator's
/// drift is 0.25 m at one standard deviation, and VIO and GPS are of that order.
pub const POSE_WANDER_M: f32 = 0.5;

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The smallest goal radius, m: a car passing a checkpoint anywhere across a passage of
/// a metre and a half, with its pose estimate off by half a metre, still reaches it.
pub const MIN_GOAL_RADIUS_M: f32 = 1.25;

/// The distance within which a checkpoint counts as reached.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GoalRadius {
    pub radius_m: f32,
    /// Consecutive checkpoints so close that even [`MIN_GOAL_RADIUS_M`] (or the configured
    /// radius, if smaller) leaves less than the pose estimate's wander between their discs.
    pub crowded: bool,
}

/// The goal radius to use with `points`: `configured`, or less where two consecutive
/// checkpoints are closer than twice it and the pose estimate's wander. Within reach of two
/// in a row, reaching the first would at once reach the second and hand the policy the goal
/// after it, which can lie behind the car through a wall: on indoor-c, 3 m discs around the
/// checkpoints before and after its first hairpin overlap, and a car on the inside of the
/// straight was sent back down it.
pub fn goal_radius(points: &[[f32; 2]], configured: f32) -> GoalRadius {
    let closest = points
        .iter()
        .zip(points.iter().cycle().skip(1))
        .map(|(a, b)| dist(*a, *b))
        .fold(f32::INFINITY, f32::min);
    let fit = configured.min(closest / 2.0 - POSE_WANDER_M);
    let floor = MIN_GOAL_RADIUS_M.min(configured);
    GoalRadius {
        radius_m: fit.max(floor),
        crowded: fit < floor,
    }
}

/// Picks checkpoints along a driven lap (`path`: positions in order, one lap).
///
/// The first is where the lap starts. The others fall near equal spacing along the path,
/// each moved (by up to a quarter of the spacing) to where the rest of the path stays
/// farthest away, so that a goal disc of `goal_radius` only covers the passage it is on
/// and is not reached from a neighbouring part of the course.
pub fn extract(path: &[[f32; 2]], spacing: Option<f32>, goal_radius: f32) -> Result<Vec<[f32; 2]>> {
    if path.len() < 10 {
        bail!("the demo path has only {} poses", path.len());
    }
    let mut s = Vec::with_capacity(path.len());
    let mut total = 0.0;
    s.push(0.0);
    for w in path.windows(2) {
        total += dist(w[0], w[1]);
        s.push(total);
    }
    let spacing = spacing.unwrap_or(DEFAULT_SPACING_M);
    if !(spacing.is_finite() && spacing > 0.0) {
        bail!("spacing must be a positive number of metres, got {spacing}");
    }
    if total < MIN_CHECKPOINTS as f32 * goal_radius {
        bail!(
            "the demo path is {total:.1} m long: too short for {MIN_CHECKPOINTS} checkpoints {goal_radius} m in radius"
        );
    }
    let n = ((total / spacing).round() as usize).max(MIN_CHECKPOINTS);
    let step = total / n as f32;
    // Along-path distance on the closed lap.
    let along = |a: f32, b: f32| {
        let d = (a - b).abs();
        d.min(total - d)
    };
    let clearance = |i: usize| {
        path.iter()
            .zip(&s)
            .filter(|(_, sj)| along(s[i], **sj) > 2.0 * goal_radius)
            .map(|(p, _)| dist(path[i], *p))
            .fold(f32::INFINITY, f32::min)
    };
    let mut points = vec![path[0]];
    for k in 1..n {
        let target = k as f32 * step;
        let window = step / 4.0;
        let best = (0..path.len())
            .filter(|&i| (s[i] - target).abs() <= window)
            .map(|i| (i, clearance(i)))
            .max_by(|a, b| {
                // Prefer clear points; among clear enough ones, the one nearest the target.
                let score =
                    |(i, c): (usize, f32)| c.min(goal_radius * 1.5) - 0.01 * (s[i] - target).abs();
                score(*a).total_cmp(&score(*b))
            })
            .map(|(i, _)| i)
            .context("no pose near a checkpoint's place on the path")?;
        if clearance(best) <= goal_radius {
            tracing::warn!(
                checkpoint = k,
                clearance_m = clearance(best),
                "another part of the course passes within the goal radius of this checkpoint"
            );
        }
        points.push(path[best]);
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn oval(n: usize) -> Vec<[f32; 2]> {
        (0..n)
            .map(|i| {
                let a = i as f32 / n as f32 * std::f32::consts::TAU;
                [20.0 * a.cos(), 8.0 * a.sin()]
            })
            .collect()
    }

    #[test]
    fn spacing_sets_the_count_and_the_start_comes_first() {
        let path = oval(2000);
        let pts = extract(&path, Some(10.0), 3.0).unwrap();
        // Perimeter about 92 m.
        assert_eq!(pts.len(), 9);
        assert_eq!(pts[0], path[0]);
        let few = extract(&path, None, 3.0).unwrap();
        assert_eq!(few.len(), 5);
        let tiny = extract(&path, Some(1000.0), 3.0).unwrap();
        assert_eq!(tiny.len(), MIN_CHECKPOINTS);
    }

    #[test]
    fn checkpoints_avoid_neighbouring_passages() {
        // A hairpin: out along y = 0, back along y = 2.5.
        let mut path = Vec::new();
        for i in 0..=200 {
            path.push([i as f32 * 0.1, 0.0]);
        }
        for i in 0..=30 {
            let a = -std::f32::consts::FRAC_PI_2 + i as f32 / 30.0 * std::f32::consts::PI;
            path.push([20.0 + 1.25 * a.cos(), 1.25 + 1.25 * a.sin()]);
        }
        for i in 0..=200 {
            path.push([20.0 - i as f32 * 0.1, 2.5]);
        }
        // About 44 m: four checkpoints 11 m apart, the third due just before the hairpin.
        let pts = extract(&path, Some(11.0), 3.0).unwrap();
        assert_eq!(pts.len(), 4);
        // Points on the straights are within 3 m of the other straight; the hairpin is the
        // clear place, and the checkpoint moves onto it.
        assert!(pts[2][0] > 20.5, "{pts:?}");
    }

    #[test]
    fn the_goal_radius_keeps_consecutive_checkpoints_apart() {
        let far = [[0.0, 0.0], [20.0, 0.0], [20.0, 20.0]];
        assert_eq!(
            goal_radius(&far, 3.0),
            GoalRadius {
                radius_m: 3.0,
                crowded: false
            }
        );
        // indoor-c's: the checkpoints before and after the first hairpin 5.28 m apart.
        let tight = [[0.0, 0.0], [10.72, 0.21], [6.59, 3.51]];
        let r = goal_radius(&tight, 3.0);
        assert!(
            (r.radius_m - (5.28 / 2.0 - POSE_WANDER_M)).abs() < 0.01,
            "{r:?}"
        );
        assert!(!r.crowded);
        // The last and the first are consecutive too; 3 m apart is crowded, and the
        // radius stops at its floor.
        let closing = [[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 3.0]];
        let r = goal_radius(&closing, 3.0);
        assert_eq!(r.radius_m, MIN_GOAL_RADIUS_M);
        assert!(r.crowded);
        // Never more than configured.
        assert_eq!(goal_radius(&closing, 1.0).radius_m, 1.0);
    }

    #[test]
    fn files_round_trip_and_bad_files_are_refused() {
        let dir = std::env::temp_dir().join(format!("fastrlap-cp-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.toml");
        let c = Checkpoints {
            format: 1,
            source: "demo.mcap".into(),
            points: vec![[0.0, 0.0], [5.0, 1.5], [2.0, 7.25]],
        };
        c.save(&path).unwrap();
        assert_eq!(Checkpoints::load(&path).unwrap(), c);
        std::fs::write(&path, "format = 1\npoints = [[0, 0]]\n").unwrap();
        assert!(
            Checkpoints::load(&path)
                .unwrap_err()
                .to_string()
                .contains("at least 2")
        );
        std::fs::write(&path, "format = 1\npoints = [[0, 0], [1, 1]]\nextra = 1\n").unwrap();
        assert!(
            Checkpoints::load(&path)
                .unwrap_err()
                .to_string()
                .contains("unknown field")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
