//! Plane geometry shared by track validation, physics, rendering and lap counting.

use nalgebra::Vector2;

/// A point or vector in the world plane, metres.
pub type Vec2 = Vector2<f64>;

/// z component of the 2-D cross product.
pub fn cross(a: Vec2, b: Vec2) -> f64 {
    a.x * b.y - a.y * b.x
}

/// Unit vector at angle `yaw` from +x.
pub fn heading(yaw: f64) -> Vec2 {
    Vec2::new(yaw.cos(), yaw.sin())
}

/// Wraps an angle into (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let r = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if r <= -std::f64::consts::PI {
        r + two_pi
    } else {
        r
    }
}

/// Closest point to `p` on segment `a`-`b`, as the parameter t in [0, 1].
pub fn closest_param(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    let ab = b - a;
    let len2 = ab.norm_squared();
    if len2 == 0.0 {
        0.0
    } else {
        ((p - a).dot(&ab) / len2).clamp(0.0, 1.0)
    }
}

/// Distance from `p` to segment `a`-`b`.
pub fn distance_to_segment(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    let t = closest_param(p, a, b);
    (a + (b - a) * t - p).norm()
}

/// Distance from `p` to the closed polyline through `points`.
pub fn distance_to_closed_polyline(p: Vec2, points: &[Vec2]) -> f64 {
    let n = points.len();
    (0..n)
        .map(|i| distance_to_segment(p, points[i], points[(i + 1) % n]))
        .fold(f64::INFINITY, f64::min)
}

fn orientation(a: Vec2, b: Vec2, c: Vec2) -> f64 {
    cross(b - a, c - a)
}

fn on_segment(p: Vec2, a: Vec2, b: Vec2) -> bool {
    p.x >= a.x.min(b.x) && p.x <= a.x.max(b.x) && p.y >= a.y.min(b.y) && p.y <= a.y.max(b.y)
}

/// Whether closed segments `p1`-`p2` and `q1`-`q2` share any point (touching counts).
pub fn segments_intersect(p1: Vec2, p2: Vec2, q1: Vec2, q2: Vec2) -> bool {
    let d1 = orientation(q1, q2, p1);
    let d2 = orientation(q1, q2, p2);
    let d3 = orientation(p1, p2, q1);
    let d4 = orientation(p1, p2, q2);
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    (d1 == 0.0 && on_segment(p1, q1, q2))
        || (d2 == 0.0 && on_segment(p2, q1, q2))
        || (d3 == 0.0 && on_segment(q1, p1, p2))
        || (d4 == 0.0 && on_segment(q2, p1, p2))
}

/// First pair of edges (by start index) of the closed polygon that cross, if any.
///
/// Neighbouring edges share a vertex and only count when they fold back over each other;
/// a repeated vertex (zero-length edge) also counts, since the polygon is then not simple.
pub fn polygon_self_intersection(polygon: &[Vec2]) -> Option<(usize, usize)> {
    let n = polygon.len();
    let edge = |i: usize| (polygon[i], polygon[(i + 1) % n]);
    for i in 0..n {
        let (a1, a2) = edge(i);
        if a1 == a2 {
            return Some((i, i));
        }
        for j in i + 1..n {
            let (b1, b2) = edge(j);
            let adjacent = j == i + 1 || (i == 0 && j == n - 1);
            if adjacent {
                // Shared vertex is expected; folding back onto the other edge is not.
                let (shared, a_other, b_other) = if j == i + 1 {
                    (a2, a1, b2)
                } else {
                    (a1, a2, b1)
                };
                let u = a_other - shared;
                let v = b_other - shared;
                if cross(u, v) == 0.0 && u.dot(&v) > 0.0 {
                    return Some((i, j));
                }
                continue;
            }
            if segments_intersect(a1, a2, b1, b2) {
                return Some((i, j));
            }
        }
    }
    None
}

/// Even-odd point-in-polygon test.
pub fn point_in_polygon(p: Vec2, polygon: &[Vec2]) -> bool {
    let n = polygon.len();
    let mut inside = false;
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (polygon[i], polygon[j]);
        if (a.y > p.y) != (b.y > p.y) && p.x < (b.x - a.x) * (p.y - a.y) / (b.y - a.y) + a.x {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// Distance along the ray `origin + t * dir` (|dir| = 1) to segment `a`-`b`, if it hits.
pub fn ray_segment(origin: Vec2, dir: Vec2, a: Vec2, b: Vec2) -> Option<f64> {
    let e = b - a;
    let denom = cross(dir, e);
    if denom.abs() < 1e-12 {
        return None;
    }
    let w = a - origin;
    let t = cross(w, e) / denom;
    let u = cross(w, dir) / denom;
    (t > 0.0 && (0.0..=1.0).contains(&u)).then_some(t)
}

/// Distance along the ray `origin + t * dir` (|dir| = 1) to the circle, if it hits from outside.
pub fn ray_circle(origin: Vec2, dir: Vec2, center: Vec2, radius: f64) -> Option<f64> {
    let oc = origin - center;
    let b = oc.dot(&dir);
    let c = oc.norm_squared() - radius * radius;
    let disc = b * b - c;
    if disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    (t > 0.0).then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: f64, y: f64) -> Vec2 {
        Vec2::new(x, y)
    }

    #[test]
    fn square_is_simple_and_bowtie_is_not() {
        let square = [v(0., 0.), v(1., 0.), v(1., 1.), v(0., 1.)];
        assert_eq!(polygon_self_intersection(&square), None);
        let bowtie = [v(0., 0.), v(1., 1.), v(1., 0.), v(0., 1.)];
        assert_eq!(polygon_self_intersection(&bowtie), Some((0, 2)));
        let folded = [v(0., 0.), v(2., 0.), v(1., 0.), v(1., 1.)];
        assert!(polygon_self_intersection(&folded).is_some());
    }

    #[test]
    fn rays_hit_what_is_in_front() {
        let t = ray_segment(v(0., 0.), v(1., 0.), v(2., -1.), v(2., 1.)).unwrap();
        assert!((t - 2.0).abs() < 1e-12);
        assert_eq!(
            ray_segment(v(0., 0.), v(-1., 0.), v(2., -1.), v(2., 1.)),
            None
        );
        let t = ray_circle(v(0., 0.), v(1., 0.), v(3., 0.), 0.5).unwrap();
        assert!((t - 2.5).abs() < 1e-12);
    }

    #[test]
    fn angles_wrap() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
    }

    #[test]
    fn point_in_polygon_even_odd() {
        let square = [v(0., 0.), v(1., 0.), v(1., 1.), v(0., 1.)];
        assert!(point_in_polygon(v(0.5, 0.5), &square));
        assert!(!point_in_polygon(v(1.5, 0.5), &square));
    }
}
