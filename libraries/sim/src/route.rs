//! The route as a closed curve with arc length, and ground-truth lap counting on it.

use crate::geometry::{Vec2, closest_param};

/// A closed polyline parameterised by arc length s in [0, length).
#[derive(Debug, Clone)]
pub struct Route {
    points: Vec<Vec2>,
    /// Arc length at each point; `cum[n]` is the total length.
    cum: Vec<f64>,
}

/// Where a point projects onto the route.
#[derive(Debug, Clone, Copy)]
pub struct Projection {
    pub segment: usize,
    pub s: f64,
    pub distance: f64,
}

impl Route {
    /// `points` must hold at least 3 points (track validation ensures it).
    pub fn new(points: &[Vec2]) -> Route {
        let mut pts: Vec<Vec2> = Vec::with_capacity(points.len());
        for &p in points {
            if pts.last() != Some(&p) {
                pts.push(p);
            }
        }
        if pts.len() > 1 && pts.first() == pts.last() {
            pts.pop();
        }
        let n = pts.len();
        let mut cum = Vec::with_capacity(n + 1);
        cum.push(0.0);
        for i in 0..n {
            let d = (pts[(i + 1) % n] - pts[i]).norm();
            cum.push(cum[i] + d);
        }
        Route { points: pts, cum }
    }

    pub fn length(&self) -> f64 {
        self.cum[self.points.len()]
    }

    pub fn segments(&self) -> usize {
        self.points.len()
    }

    fn segment(&self, i: usize) -> (Vec2, Vec2) {
        let n = self.points.len();
        (self.points[i % n], self.points[(i + 1) % n])
    }

    fn project_on(&self, p: Vec2, i: usize) -> Projection {
        let (a, b) = self.segment(i);
        let t = closest_param(p, a, b);
        let q = a + (b - a) * t;
        Projection {
            segment: i,
            s: self.cum[i] + t * (self.cum[i + 1] - self.cum[i]),
            distance: (q - p).norm(),
        }
    }

    /// Nearest projection over the whole route.
    pub fn project(&self, p: Vec2) -> Projection {
        (0..self.segments())
            .map(|i| self.project_on(p, i))
            .min_by(|a, b| a.distance.total_cmp(&b.distance))
            .expect("a route has segments")
    }

    /// Nearest projection among the segments within `window` metres of arc length around
    /// segment `near`: keeps tracking continuous where the route passes close to itself.
    pub fn project_near(&self, p: Vec2, near: usize, window: f64) -> Projection {
        let n = self.segments();
        let mut best = self.project_on(p, near);
        for dir in [1isize, -1] {
            let mut travelled = 0.0;
            let mut i = near as isize;
            for _ in 1..n {
                i += dir;
                let k = i.rem_euclid(n as isize) as usize;
                let cand = self.project_on(p, k);
                if cand.distance < best.distance {
                    best = cand;
                }
                travelled += self.cum[k + 1] - self.cum[k];
                if travelled > window {
                    break;
                }
            }
        }
        best
    }

    /// The point at arc length `s` (wrapped).
    pub fn point_at(&self, s: f64) -> Vec2 {
        let s = s.rem_euclid(self.length());
        let i = self.cum.partition_point(|&c| c <= s).saturating_sub(1);
        let i = i.min(self.segments() - 1);
        let (a, b) = self.segment(i);
        let len = self.cum[i + 1] - self.cum[i];
        let t = if len > 0.0 {
            (s - self.cum[i]) / len
        } else {
            0.0
        };
        a + (b - a) * t
    }

    /// Unsigned curvature at arc length `s`, from the circle through points `span` metres
    /// before and after it (smooths out the polyline's corners).
    pub fn curvature_at(&self, s: f64, span: f64) -> f64 {
        let a = self.point_at(s - span);
        let b = self.point_at(s);
        let c = self.point_at(s + span);
        let (ab, bc, ca) = ((b - a).norm(), (c - b).norm(), (a - c).norm());
        let area2 = crate::geometry::cross(b - a, c - a).abs();
        if ab * bc * ca < 1e-12 {
            0.0
        } else {
            2.0 * area2 / (ab * bc * ca)
        }
    }
}

/// Ground-truth progress along the route and completed laps (FORMAT.md, "Laps").
#[derive(Debug, Clone)]
pub struct LapCounter {
    segment: usize,
    s: f64,
    /// Unwrapped progress since the start, metres; driving backwards subtracts.
    pub progress: f64,
    last_lap_progress: f64,
    last_lap_time: f64,
    /// Times of completed laps, seconds.
    pub lap_times: Vec<f64>,
}

/// How far along the route the tracker searches each update, metres.
const TRACK_WINDOW_M: f64 = 6.0;

impl LapCounter {
    pub fn new(route: &Route, start: Vec2) -> LapCounter {
        let p = route.project(start);
        LapCounter {
            segment: p.segment,
            s: p.s,
            progress: 0.0,
            last_lap_progress: 0.0,
            last_lap_time: 0.0,
            lap_times: Vec::new(),
        }
    }

    /// Position along the route, wrapped to [0, length).
    pub fn s(&self) -> f64 {
        self.s
    }

    /// Updates progress with the car at `p` at time `t`; returns a lap time when a lap
    /// completes.
    pub fn update(&mut self, route: &Route, p: Vec2, t: f64) -> Option<f64> {
        let proj = route.project_near(p, self.segment, TRACK_WINDOW_M);
        let len = route.length();
        let mut delta = proj.s - self.s;
        if delta > len / 2.0 {
            delta -= len;
        } else if delta < -len / 2.0 {
            delta += len;
        }
        self.progress += delta;
        self.s = proj.s;
        self.segment = proj.segment;
        if self.progress >= self.last_lap_progress + len {
            self.last_lap_progress += len;
            let lap = t - self.last_lap_time;
            self.last_lap_time = t;
            self.lap_times.push(lap);
            Some(lap)
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> Route {
        Route::new(&[
            Vec2::new(0., 0.),
            Vec2::new(10., 0.),
            Vec2::new(10., 10.),
            Vec2::new(0., 10.),
        ])
    }

    #[test]
    fn arc_length_and_points() {
        let r = square();
        assert_eq!(r.length(), 40.0);
        assert!((r.point_at(15.0) - Vec2::new(10., 5.)).norm() < 1e-12);
        assert!((r.point_at(-5.0) - Vec2::new(0., 5.)).norm() < 1e-12);
        assert!((r.curvature_at(5.0, 2.0)).abs() < 1e-12);
    }

    #[test]
    fn laps_count_forward_not_backward() {
        let r = square();
        let mut forward = LapCounter::new(&r, Vec2::new(0., 0.));
        let mut backward = forward.clone();
        let mut t = 0.0;
        for k in 1..=2 * 400 {
            t += 0.1;
            let s = k as f64 * 0.1;
            forward.update(&r, r.point_at(s), t);
            backward.update(&r, r.point_at(-s), t);
        }
        assert_eq!(forward.lap_times.len(), 2);
        assert!((forward.lap_times[0] - 40.0).abs() < 0.2);
        assert!(backward.lap_times.is_empty());
        assert!((backward.progress + 80.0).abs() < 1e-6);
    }
}
