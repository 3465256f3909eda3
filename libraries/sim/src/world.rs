//! The static world built from a track: solid shapes in a uniform grid (for collisions and
//! camera rays) and a raster of which ground lies where (for friction, drag and colour).

use std::ops::ControlFlow;

use crate::geometry::{Vec2, closest_param, cross, ray_circle, ray_segment};
use crate::route::Route;
use crate::track::{Rgb, Track};

/// Grid cell size, metres: a few segments per cell on hand-made tracks.
const CELL_M: f64 = 0.75;
/// Finest ground raster, metres per cell.
const SURFACE_RES_M: f64 = 0.02;
/// Upper bound on ground raster cells, so huge worlds stay within memory.
const MAX_SURFACE_CELLS: f64 = 16.0e6;
/// Margin around the track's bounds covered by the grid and the raster.
const MARGIN_M: f64 = 3.0;

/// One straight piece of a wall.
#[derive(Debug, Clone, Copy)]
pub struct Segment {
    pub a: Vec2,
    pub b: Vec2,
    /// Index into `Track::walls`.
    pub wall: usize,
    /// Distance along the wall where this segment starts (texture coordinate).
    pub along: f64,
    /// Whether `a` / `b` is a free end or a corner the car's body can catch on, rather
    /// than a joint in a nearly straight wall.
    pub corner_a: bool,
    pub corner_b: bool,
}

/// Turn angle at a wall joint above which it counts as a corner, rad.
const CORNER_ANGLE: f64 = 0.35;

/// A solid thing a ray or the car's body can meet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// Index into `World::segments`.
    Segment(usize),
    /// Index into `Track::obstacles`.
    Obstacle(usize),
}

/// A ray's meeting with a shape.
#[derive(Debug, Clone, Copy)]
pub struct RayHit {
    pub t: f64,
    pub shape: Shape,
}

/// Ground properties at a point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundAt {
    pub friction: f64,
    pub drag: f64,
    pub color: Rgb,
    /// Index into `Track::surfaces`, or `None` for the default ground.
    pub surface: Option<usize>,
}

/// Reusable per-caller scratch for grid queries, so that queries allocate nothing.
#[derive(Debug, Default, Clone)]
pub struct QueryScratch {
    stamps: Vec<u32>,
    epoch: u32,
    pending: Vec<RayHit>,
}

impl QueryScratch {
    fn begin(&mut self, shapes: usize) {
        if self.stamps.len() != shapes {
            self.stamps = vec![0; shapes];
            self.epoch = 0;
        }
        self.epoch = self.epoch.wrapping_add(1);
        if self.epoch == 0 {
            self.stamps.fill(0);
            self.epoch = 1;
        }
        self.pending.clear();
    }

    /// True the first time `id` is seen in this query.
    fn first_visit(&mut self, id: usize) -> bool {
        let seen = self.stamps[id] == self.epoch;
        self.stamps[id] = self.epoch;
        !seen
    }
}

/// Raster of ground indices: 0 is the default ground, k is surface k-1.
#[derive(Debug, Clone)]
pub struct GroundRaster {
    pub origin: Vec2,
    pub res: f64,
    pub width: usize,
    pub height: usize,
    pub cells: Vec<u16>,
}

impl GroundRaster {
    fn build(track: &Track, min: Vec2, max: Vec2) -> GroundRaster {
        let size = max - min;
        let res = SURFACE_RES_M.max((size.x * size.y / MAX_SURFACE_CELLS).sqrt());
        let width = (size.x / res).ceil() as usize + 1;
        let height = (size.y / res).ceil() as usize + 1;
        let mut cells = vec![0u16; width * height];
        let mut crossings = Vec::new();
        for (k, s) in track.surfaces.iter().enumerate() {
            let id = u16::try_from(k + 1).unwrap_or(u16::MAX);
            let n = s.polygon.len();
            for row in 0..height {
                let y = min.y + (row as f64 + 0.5) * res;
                crossings.clear();
                for i in 0..n {
                    let (a, b) = (s.polygon[i], s.polygon[(i + 1) % n]);
                    if (a.y > y) != (b.y > y) {
                        crossings.push(a.x + (y - a.y) / (b.y - a.y) * (b.x - a.x));
                    }
                }
                crossings.sort_by(f64::total_cmp);
                for pair in crossings.chunks_exact(2) {
                    let c0 = ((pair[0] - min.x) / res - 0.5).ceil().max(0.0) as usize;
                    let c1 = ((pair[1] - min.x) / res - 0.5).floor();
                    if c1 < 0.0 {
                        continue;
                    }
                    let c1 = (c1 as usize).min(width - 1);
                    if c0 <= c1 {
                        cells[row * width + c0..=row * width + c1].fill(id);
                    }
                }
            }
        }
        GroundRaster {
            origin: min,
            res,
            width,
            height,
            cells,
        }
    }

    /// Ground index at `p`; 0 (default ground) outside the raster.
    pub fn index_at(&self, p: Vec2) -> u16 {
        let c = ((p.x - self.origin.x) / self.res).floor();
        let r = ((p.y - self.origin.y) / self.res).floor();
        if c < 0.0 || r < 0.0 || c >= self.width as f64 || r >= self.height as f64 {
            return 0;
        }
        self.cells[r as usize * self.width + c as usize]
    }
}

/// Uniform grid over the world holding which shapes touch each cell (compressed rows).
#[derive(Debug, Clone)]
struct Grid {
    origin: Vec2,
    nx: usize,
    ny: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl Grid {
    fn cell_of(&self, p: Vec2) -> (isize, isize) {
        (
            ((p.x - self.origin.x) / CELL_M).floor() as isize,
            ((p.y - self.origin.y) / CELL_M).floor() as isize,
        )
    }

    fn cell(&self, cx: isize, cy: isize) -> &[u32] {
        if cx < 0 || cy < 0 || cx as usize >= self.nx || cy as usize >= self.ny {
            return &[];
        }
        let i = cy as usize * self.nx + cx as usize;
        &self.items[self.starts[i] as usize..self.starts[i + 1] as usize]
    }
}

/// Everything static about a track, prepared for fast queries.
#[derive(Debug, Clone)]
pub struct World {
    pub track: Track,
    pub route: Route,
    pub segments: Vec<Segment>,
    pub ground: GroundRaster,
    grid: Grid,
}

impl World {
    pub fn new(track: Track) -> World {
        let mut segments = Vec::new();
        for (w, wall) in track.walls.iter().enumerate() {
            // Drop repeated points so every segment has a direction.
            let mut pts: Vec<Vec2> = Vec::with_capacity(wall.points.len());
            for &p in &wall.points {
                if pts.last() != Some(&p) {
                    pts.push(p);
                }
            }
            if wall.closed && pts.len() > 1 && pts.first() == pts.last() {
                pts.pop();
            }
            let n = pts.len();
            let count = if wall.closed { n } else { n.saturating_sub(1) };
            let is_corner = |i: usize| {
                if !wall.closed && (i == 0 || i == n - 1) {
                    return true;
                }
                let prev = pts[(i + n - 1) % n];
                let next = pts[(i + 1) % n];
                let (u, v) = (pts[i] - prev, next - pts[i]);
                cross(u, v).atan2(u.dot(&v)).abs() > CORNER_ANGLE
            };
            let mut along = 0.0;
            for i in 0..count {
                let (a, b) = (pts[i], pts[(i + 1) % n]);
                segments.push(Segment {
                    a,
                    b,
                    wall: w,
                    along,
                    corner_a: is_corner(i),
                    corner_b: is_corner((i + 1) % n),
                });
                along += (b - a).norm();
            }
        }
        let (min, max) = track.bounds();
        let margin = Vec2::new(MARGIN_M, MARGIN_M);
        let (min, max) = (min - margin, max + margin);
        let ground = GroundRaster::build(&track, min, max);
        let grid = Self::build_grid(&track, &segments, min, max);
        World {
            route: Route::new(&track.route),
            track,
            segments,
            ground,
            grid,
        }
    }

    fn build_grid(track: &Track, segments: &[Segment], min: Vec2, max: Vec2) -> Grid {
        let nx = ((max.x - min.x) / CELL_M).ceil() as usize + 1;
        let ny = ((max.y - min.y) / CELL_M).ceil() as usize + 1;
        let mut cells: Vec<Vec<u32>> = vec![Vec::new(); nx * ny];
        let half_diag = CELL_M * std::f64::consts::FRAC_1_SQRT_2 + 1e-9;
        let mut add = |id: usize, lo: Vec2, hi: Vec2, dist: &dyn Fn(Vec2) -> f64| {
            let c0 = ((lo - min) / CELL_M).map(|v| v.floor().max(0.0) as usize);
            let c1 = ((hi - min) / CELL_M).map(|v| v.floor().max(0.0) as usize);
            for cy in c0.y..=c1.y.min(ny - 1) {
                for cx in c0.x..=c1.x.min(nx - 1) {
                    let center = min + Vec2::new(cx as f64 + 0.5, cy as f64 + 0.5) * CELL_M;
                    if dist(center) <= half_diag {
                        cells[cy * nx + cx].push(id as u32);
                    }
                }
            }
        };
        for (i, s) in segments.iter().enumerate() {
            let dist = |c: Vec2| (s.a + (s.b - s.a) * closest_param(c, s.a, s.b) - c).norm();
            add(i, s.a.inf(&s.b), s.a.sup(&s.b), &dist);
        }
        for (i, o) in track.obstacles.iter().enumerate() {
            let r = Vec2::new(o.radius, o.radius);
            let dist = |c: Vec2| ((c - o.center).norm() - o.radius).max(0.0);
            add(segments.len() + i, o.center - r, o.center + r, &dist);
        }
        let mut starts = Vec::with_capacity(cells.len() + 1);
        let mut items = Vec::new();
        starts.push(0);
        for c in &cells {
            items.extend_from_slice(c);
            starts.push(items.len() as u32);
        }
        Grid {
            origin: min,
            nx,
            ny,
            starts,
            items,
        }
    }

    fn shape_count(&self) -> usize {
        self.segments.len() + self.track.obstacles.len()
    }

    fn shape(&self, id: u32) -> Shape {
        let id = id as usize;
        if id < self.segments.len() {
            Shape::Segment(id)
        } else {
            Shape::Obstacle(id - self.segments.len())
        }
    }

    /// Ground under `p`.
    pub fn ground_at(&self, p: Vec2) -> GroundAt {
        match self.ground.index_at(p) {
            0 => GroundAt {
                friction: self.track.ground.friction,
                drag: self.track.ground.drag,
                color: self.track.ground.color,
                surface: None,
            },
            k => {
                let s = &self.track.surfaces[k as usize - 1];
                GroundAt {
                    friction: s.friction,
                    drag: s.drag,
                    color: s.color,
                    surface: Some(k as usize - 1),
                }
            }
        }
    }

    /// Calls `f` once for every shape whose grid cells overlap the box `lo`-`hi`.
    pub fn shapes_near(
        &self,
        lo: Vec2,
        hi: Vec2,
        scratch: &mut QueryScratch,
        mut f: impl FnMut(Shape),
    ) {
        scratch.begin(self.shape_count());
        let (x0, y0) = self.grid.cell_of(lo);
        let (x1, y1) = self.grid.cell_of(hi);
        for cy in y0..=y1 {
            for cx in x0..=x1 {
                for &id in self.grid.cell(cx, cy) {
                    if scratch.first_visit(id as usize) {
                        f(self.shape(id));
                    }
                }
            }
        }
    }

    fn ray_hit(&self, origin: Vec2, dir: Vec2, shape: Shape) -> Option<f64> {
        match shape {
            Shape::Segment(i) => {
                let s = &self.segments[i];
                ray_segment(origin, dir, s.a, s.b)
            }
            Shape::Obstacle(i) => {
                let o = &self.track.obstacles[i];
                ray_circle(origin, dir, o.center, o.radius)
            }
        }
    }

    /// Walks the ray `origin + t * dir` (|dir| = 1) through the grid and calls `f` with each
    /// hit in order of increasing `t`, up to `max_t`, until `f` breaks.
    pub fn raycast(
        &self,
        origin: Vec2,
        dir: Vec2,
        max_t: f64,
        scratch: &mut QueryScratch,
        mut f: impl FnMut(RayHit) -> ControlFlow<()>,
    ) {
        scratch.begin(self.shape_count());
        let (mut cx, mut cy) = self.grid.cell_of(origin);
        let step_x: isize = if dir.x >= 0.0 { 1 } else { -1 };
        let step_y: isize = if dir.y >= 0.0 { 1 } else { -1 };
        let next_boundary = |c: isize, step: isize, o: f64, origin: f64| {
            origin + (c + if step > 0 { 1 } else { 0 }) as f64 * CELL_M - o
        };
        let inv = |d: f64| {
            if d.abs() < 1e-12 {
                f64::INFINITY
            } else {
                1.0 / d
            }
        };
        let (ix, iy) = (inv(dir.x), inv(dir.y));
        let mut t_max_x = (next_boundary(cx, step_x, origin.x, self.grid.origin.x) * ix).abs();
        let mut t_max_y = (next_boundary(cy, step_y, origin.y, self.grid.origin.y) * iy).abs();
        let t_dx = (CELL_M * ix).abs();
        let t_dy = (CELL_M * iy).abs();
        let (nx, ny) = (self.grid.nx as isize, self.grid.ny as isize);
        loop {
            let t_exit = t_max_x.min(t_max_y).min(max_t);
            for &id in self.grid.cell(cx, cy) {
                if scratch.first_visit(id as usize) {
                    let shape = self.shape(id);
                    if let Some(t) = self.ray_hit(origin, dir, shape)
                        && t <= max_t
                    {
                        scratch.pending.push(RayHit { t, shape });
                    }
                }
            }
            // Hits inside this cell are final: nothing in a later cell can come before them.
            scratch.pending.sort_by(|a, b| b.t.total_cmp(&a.t));
            while let Some(&hit) = scratch.pending.last() {
                if hit.t > t_exit {
                    break;
                }
                scratch.pending.pop();
                if f(hit).is_break() {
                    return;
                }
            }
            if t_exit >= max_t {
                return;
            }
            if t_max_x < t_max_y {
                cx += step_x;
                t_max_x += t_dx;
            } else {
                cy += step_y;
                t_max_y += t_dy;
            }
            let outside = (cx < 0 && step_x < 0)
                || (cy < 0 && step_y < 0)
                || (cx >= nx && step_x > 0)
                || (cy >= ny && step_y > 0);
            if outside {
                while let Some(hit) = scratch.pending.pop() {
                    if f(hit).is_break() {
                        return;
                    }
                }
                return;
            }
        }
    }
}
