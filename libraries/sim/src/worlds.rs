//! Procedurally generated worlds for the prior dataset: indoor corridors and outdoor yards
//! with trees, bushes and buildings, on patches of ground with their own friction and drag.
//! None resembles a shipped track (no course, other colours, other sizes); the same seed
//! always gives the same world.

use rand::{Rng, RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::geometry::{Vec2, point_in_polygon};
use crate::track::{Ground, Obstacle, Rgb, Surface, Track, Wall};
use crate::world::{QueryScratch, World};

/// What kind of place.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WorldKind {
    /// A walled floor split by straight walls into rooms and corridors.
    Corridors,
    /// An open yard inside a fence, with trees, bushes and small buildings.
    Yard,
}

impl WorldKind {
    pub fn name(self) -> &'static str {
        match self {
            WorldKind::Corridors => "corridors",
            WorldKind::Yard => "yard",
        }
    }
}

/// A generated world and where in it a robot may be placed.
#[derive(Debug, Clone)]
pub struct PriorWorld {
    pub kind: WorldKind,
    pub track: Track,
    /// Polygon inside the outer wall or fence (free points are drawn from it).
    pub inside: Vec<Vec2>,
}

/// Ground kinds: name, friction, drag, colour.
const GROUNDS: [(&str, f64, f64, Rgb); 7] = [
    ("asphalt", 1.0, 0.05, [70, 72, 76]),
    ("concrete", 0.95, 0.05, [165, 162, 155]),
    ("grass", 0.7, 0.6, [80, 135, 60]),
    ("gravel", 0.6, 0.35, [150, 140, 120]),
    ("sand", 0.5, 1.0, [205, 185, 140]),
    ("mud", 0.4, 0.8, [105, 80, 55]),
    ("tiles", 0.8, 0.05, [200, 200, 205]),
];

fn color(rng: &mut impl Rng, base: Rgb, spread: i32) -> Rgb {
    base.map(|c| (i32::from(c) + rng.random_range(-spread..=spread)).clamp(0, 255) as u8)
}

fn ground(rng: &mut impl Rng, index: usize) -> (String, f64, f64, Rgb) {
    let (name, friction, drag, base) = GROUNDS[index];
    (name.to_string(), friction, drag, color(rng, base, 20))
}

/// A rough convex blob around `c`.
fn blob(rng: &mut impl Rng, c: Vec2, radius: f64) -> Vec<Vec2> {
    let n = rng.random_range(5..9);
    (0..n)
        .map(|k| {
            let a = std::f64::consts::TAU * (k as f64 + rng.random_range(-0.2..0.2)) / n as f64;
            let r = radius * rng.random_range(0.7..1.0);
            c + Vec2::new(a.cos(), a.sin()) * r
        })
        .collect()
}

fn surfaces(rng: &mut impl Rng, lo: Vec2, hi: Vec2, count: usize) -> Vec<Surface> {
    (0..count)
        .map(|_| {
            let kind = rng.random_range(0..GROUNDS.len());
            let (name, friction, drag, color) = ground(rng, kind);
            let c = Vec2::new(rng.random_range(lo.x..hi.x), rng.random_range(lo.y..hi.y));
            Surface {
                name,
                friction,
                drag,
                color,
                polygon: {
                    let r = rng.random_range(1.5..4.0);
                    blob(rng, c, r)
                },
            }
        })
        .collect()
}

fn rectangle(lo: Vec2, hi: Vec2) -> Vec<Vec2> {
    vec![lo, Vec2::new(hi.x, lo.y), hi, Vec2::new(lo.x, hi.y)]
}

fn corridors(rng: &mut impl Rng) -> (Track, Vec<Vec2>) {
    let cell = rng.random_range(3.0..4.5);
    let (nx, ny) = (rng.random_range(3..7), rng.random_range(3..6));
    let hi = Vec2::new(nx as f64 * cell, ny as f64 * cell);
    let wall_color = color(rng, [190, 180, 160], 50);
    let height = rng.random_range(0.8..2.5);
    let mut walls = vec![Wall {
        closed: true,
        height,
        color: wall_color,
        points: rectangle(Vec2::zeros(), hi),
    }];
    // Inner walls on the grid lines, each a gap-free piece of one cell side.
    for i in 0..=nx {
        for j in 0..=ny {
            let p = Vec2::new(i as f64 * cell, j as f64 * cell);
            for (di, dj) in [(1, 0), (0, 1)] {
                let (ei, ej) = (i + di, j + dj);
                let border = (dj == 0 && (j == 0 || j == ny)) || (di == 0 && (i == 0 || i == nx));
                if ei > nx || ej > ny || border || !rng.random_bool(0.35) {
                    continue;
                }
                let q = Vec2::new(ei as f64 * cell, ej as f64 * cell);
                walls.push(Wall {
                    closed: false,
                    height,
                    color: color(rng, wall_color, 30),
                    points: vec![p, q],
                });
            }
        }
    }
    let mut obstacles = Vec::new();
    for _ in 0..rng.random_range(2..8) {
        // Bins, pillars and boxes.
        obstacles.push(Obstacle {
            center: Vec2::new(
                rng.random_range(0.5..hi.x - 0.5),
                rng.random_range(0.5..hi.y - 0.5),
            ),
            radius: rng.random_range(0.15..0.4),
            height: rng.random_range(0.4..1.5),
            color: color(rng, [90, 110, 150], 60),
        });
    }
    let floor_kind = [1, 6, 0][rng.random_range(0..3)];
    let floor = ground(rng, floor_kind);
    let track = Track {
        name: String::new(),
        description: None,
        ground: Ground {
            color: floor.3,
            friction: floor.1,
            drag: floor.2,
        },
        start: [cell / 2.0, cell / 2.0, 0.0],
        route_width: 1.0,
        route: Vec::new(),
        walls,
        obstacles,
        surfaces: {
            let count = rng.random_range(1..4);
            surfaces(rng, Vec2::zeros(), hi, count)
        },
    };
    (track, rectangle(Vec2::zeros(), hi))
}

fn yard(rng: &mut impl Rng) -> (Track, Vec<Vec2>) {
    let radius = rng.random_range(10.0..16.0);
    let fence = blob(rng, Vec2::zeros(), radius);
    let mut walls = vec![Wall {
        closed: true,
        height: rng.random_range(1.0..2.0),
        color: color(rng, [120, 100, 80], 40),
        points: fence.clone(),
    }];
    let inner = 0.6 * radius;
    let spot = |rng: &mut Xoshiro256PlusPlus| {
        let a = rng.random_range(0.0..std::f64::consts::TAU);
        let r = inner * rng.random_range(0.0f64..1.0).sqrt();
        Vec2::new(a.cos(), a.sin()) * r
    };
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(rng.random());
    for _ in 0..rng.random_range(1..4) {
        let c = spot(&mut rng);
        let (w, h) = (rng.random_range(2.0..5.0), rng.random_range(2.0..4.0));
        let a = rng.random_range(0.0..std::f64::consts::PI);
        let (s, co) = a.sin_cos();
        let corner = |x: f64, y: f64| c + Vec2::new(co * x - s * y, s * x + co * y);
        walls.push(Wall {
            closed: true,
            height: rng.random_range(2.5..5.0),
            color: color(&mut rng, [170, 90, 70], 50),
            points: vec![
                corner(-w / 2.0, -h / 2.0),
                corner(w / 2.0, -h / 2.0),
                corner(w / 2.0, h / 2.0),
                corner(-w / 2.0, h / 2.0),
            ],
        });
    }
    let mut obstacles = Vec::new();
    let trees = (radius * radius * rng.random_range(0.02..0.06)) as usize;
    for _ in 0..trees {
        obstacles.push(Obstacle {
            center: spot(&mut rng) / 0.6 * 0.9,
            radius: rng.random_range(0.1..0.35),
            height: rng.random_range(2.0..5.0),
            color: color(&mut rng, [90, 65, 40], 25),
        });
    }
    for _ in 0..rng.random_range(2..8) {
        obstacles.push(Obstacle {
            center: spot(&mut rng) / 0.6 * 0.9,
            radius: rng.random_range(0.4..0.9),
            height: rng.random_range(0.4..1.0),
            color: color(&mut rng, [50, 110, 45], 25),
        });
    }
    let base_kind = [0, 2, 3, 4][rng.random_range(0..4)];
    let base = ground(&mut rng, base_kind);
    let lo = Vec2::new(-radius, -radius);
    let count = rng.random_range(2..6);
    let surfaces = surfaces(&mut rng, lo, -lo, count);
    let track = Track {
        name: String::new(),
        description: None,
        ground: Ground {
            color: base.3,
            friction: base.1,
            drag: base.2,
        },
        start: [0.0, 0.0, 0.0],
        route_width: 1.0,
        route: Vec::new(),
        walls,
        obstacles,
        surfaces,
    };
    let inside = fence.iter().map(|p| p * 0.97).collect();
    (track, inside)
}

/// The world of `seed`: corridors or a yard, half of each.
pub fn generate(seed: u64) -> PriorWorld {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x7072_696f_7200);
    let kind = if rng.random_bool(0.5) {
        WorldKind::Corridors
    } else {
        WorldKind::Yard
    };
    let (mut track, inside) = match kind {
        WorldKind::Corridors => corridors(&mut rng),
        WorldKind::Yard => yard(&mut rng),
    };
    track.name = format!("prior-{}-{seed}", kind.name());
    track.description = Some(format!("generated {} world, seed {seed}", kind.name()));
    // No course here; the route only has to be a valid loop for the world's lap counter.
    let [x, y, _] = track.start;
    track.route = rectangle(Vec2::new(x - 0.5, y - 0.5), Vec2::new(x + 0.5, y + 0.5));
    PriorWorld {
        kind,
        track,
        inside,
    }
}

impl PriorWorld {
    /// A point inside the world at least `margin` from every wall and obstacle, or `None`
    /// if 1,000 tries found none.
    pub fn free_point(
        &self,
        world: &World,
        margin: f64,
        rng: &mut impl Rng,
        scratch: &mut QueryScratch,
    ) -> Option<Vec2> {
        let (lo, hi) = self.inside.iter().fold(
            (
                Vec2::new(f64::INFINITY, f64::INFINITY),
                Vec2::new(f64::NEG_INFINITY, f64::NEG_INFINITY),
            ),
            |(lo, hi), p| (lo.inf(p), hi.sup(p)),
        );
        (0..1000).find_map(|_| {
            let p = Vec2::new(rng.random_range(lo.x..hi.x), rng.random_range(lo.y..hi.y));
            (point_in_polygon(p, &self.inside)
                && crate::rover::clearance(world, p, margin, scratch) >= margin)
                .then_some(p)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_world_and_both_kinds_occur() {
        let a = generate(7);
        let b = generate(7);
        assert_eq!(a.track, b.track);
        assert_ne!(generate(8).track, a.track);
        let kinds: std::collections::BTreeSet<&str> =
            (0..20).map(|s| generate(s).kind.name()).collect();
        assert_eq!(kinds.len(), 2);
    }

    #[test]
    fn every_world_has_room_to_drive() {
        for seed in 0..20 {
            let w = generate(seed);
            let world = World::new(w.track.clone());
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
            let mut scratch = QueryScratch::default();
            for _ in 0..20 {
                assert!(
                    w.free_point(&world, 0.6, &mut rng, &mut scratch).is_some(),
                    "seed {seed}"
                );
            }
        }
    }
}
