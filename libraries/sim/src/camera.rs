//! The first-person camera: a wide-angle, level camera on the car, rendered by casting one
//! ray per image column.
//!
//! The projection is cylindrical horizontally (equal angle per column, like the fisheye on
//! the paper's car) and perspective vertically, so vertical walls stay vertical and each
//! column is a single 2-D ray through the world grid. The ground is a pre-built textured
//! raster with mip levels, so a ground pixel costs one lookup.

use std::ops::ControlFlow;

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Deserialize;

use crate::geometry::{Vec2, heading};
use crate::track::Rgb;
use crate::world::{QueryScratch, Shape, World};

/// Image width and height in pixels (the encoder's input size).
pub const FRAME_SIZE: usize = 128;
/// Bytes in one RGB frame.
pub const FRAME_BYTES: usize = FRAME_SIZE * FRAME_SIZE * 3;

/// Hits kept per column: enough for low walls in front of taller ones.
const MAX_HITS: usize = 8;
const MAX_MIPS: usize = 8;
/// Noise table: one value per pixel, repeated for its three channels, long enough that any
/// of `NOISE_PIXELS` starting pixels leaves a whole frame.
const NOISE_PIXELS: usize = 4 * FRAME_SIZE * FRAME_SIZE;
const SKY_HORIZON: [f32; 3] = [205.0, 212.0, 220.0];
const SKY_ZENITH: [f32; 3] = [120.0, 150.0, 200.0];
/// Horizontal direction the light comes from (unit), for wall shading.
const LIGHT: [f64; 2] = [0.6, 0.8];

/// Where the camera sits and how it sees.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CameraParams {
    /// Horizontal field of view, degrees.
    pub fov_deg: f64,
    /// m above the ground
    pub mount_height: f64,
    /// m ahead of the centre of mass
    pub mount_forward: f64,
    /// m, nothing is drawn beyond this
    pub max_range: f64,
    /// m, distance at which fog has taken 63% of a colour
    pub fog_distance: f64,
    /// standard deviation of the sensor's pixel noise, in 0-255 units
    pub noise: f64,
    /// Row of the horizon as a fraction of the image height from the top: below 0.5 the
    /// lens is shifted down (as a camera pitched towards the ground would see, but keeping
    /// vertical lines vertical).
    pub horizon: f64,
}

impl Default for CameraParams {
    fn default() -> Self {
        CameraParams {
            fov_deg: 140.0,
            mount_height: 0.15,
            mount_forward: 0.12,
            max_range: 40.0,
            fog_distance: 30.0,
            noise: 3.0,
            horizon: 0.4,
        }
    }
}

/// One mip level of the ground texture.
#[derive(Debug, Clone)]
struct Texture {
    origin: [f32; 2],
    inv_res: f32,
    width: usize,
    height: usize,
    rgb: Vec<[u8; 3]>,
}

impl Texture {
    fn downsample(&self) -> Texture {
        let (w, h) = (self.width.div_ceil(2), self.height.div_ceil(2));
        let mut rgb = vec![[0u8; 3]; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut sum = [0u32; 3];
                let mut n = 0;
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let (sx, sy) = (2 * x + dx, 2 * y + dy);
                    if sx < self.width && sy < self.height {
                        let c = self.rgb[sy * self.width + sx];
                        for k in 0..3 {
                            sum[k] += c[k] as u32;
                        }
                        n += 1;
                    }
                }
                rgb[y * w + x] = sum.map(|s| (s / n) as u8);
            }
        }
        Texture {
            origin: self.origin,
            inv_res: self.inv_res * 0.5,
            width: w,
            height: h,
            rgb,
        }
    }
}

fn hash(x: i64, y: i64, seed: u64) -> u64 {
    let mut h = seed ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    h ^= (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    h
}

fn lattice(x: i64, y: i64, seed: u64) -> f64 {
    (hash(x, y, seed) >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
}

/// Smooth value noise in [-1, 1] with features about `scale` metres across.
fn value_noise(p: Vec2, scale: f64, seed: u64) -> f64 {
    let (x, y) = (p.x / scale, p.y / scale);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (i, j) = (x0 as i64, y0 as i64);
    let a = lattice(i, j, seed) + (lattice(i + 1, j, seed) - lattice(i, j, seed)) * sx;
    let b = lattice(i, j + 1, seed) + (lattice(i + 1, j + 1, seed) - lattice(i, j + 1, seed)) * sx;
    a + (b - a) * sy
}

/// Brightness pattern of the ground at `p`: blotches at several scales plus fine grain.
fn ground_pattern(p: Vec2, seed: u64) -> f64 {
    1.0 + 0.10 * value_noise(p, 0.07, seed)
        + 0.12 * value_noise(p, 0.3, seed ^ 1)
        + 0.08 * value_noise(p, 1.3, seed ^ 2)
}

fn shade(c: Rgb, k: f64) -> [f32; 3] {
    c.map(|v| (v as f64 * k) as f32)
}

/// A prepared camera for one world: ground texture, per-row and per-column tables.
#[derive(Debug, Clone)]
pub struct Camera {
    params: CameraParams,
    /// Focal length, pixels per radian.
    focal: f64,
    /// Per column: direction in the body frame (cos, sin of the angle from forward).
    columns: Vec<(f64, f64)>,
    /// Per row: horizontal distance at which the ray meets the ground (infinite above the
    /// horizon), the texture level to use, and the fog weight (0-256).
    row_ground: Vec<(f32, u8, u16)>,
    sky: Vec<[u8; 3]>,
    mips: Vec<Texture>,
    ground_fallback: [u8; 3],
    noise: Vec<i8>,
    fog_color: [u8; 3],
    pattern_seed: u64,
}

fn fog_weight(d: f64, fog_distance: f64) -> u16 {
    ((-d / fog_distance).exp() * 256.0).round() as u16
}

impl Camera {
    /// Prepares the camera; the ground texture depends only on the track, so every camera
    /// of the same track sees the same world.
    pub fn new(world: &World, params: CameraParams) -> Camera {
        let n = FRAME_SIZE as f64;
        let fov = params.fov_deg.to_radians();
        let focal = n / fov;
        let columns = (0..FRAME_SIZE)
            .map(|u| {
                let a = fov * (0.5 - (u as f64 + 0.5) / n);
                (a.cos(), a.sin())
            })
            .collect();
        let base_res = world.ground.res;
        let cy = n * params.horizon;
        let mut row_ground: Vec<(f32, u8, u16)> = (0..FRAME_SIZE)
            .map(|v| {
                let below = v as f64 + 0.5 - cy;
                if below <= 0.0 {
                    return (f32::INFINITY, 0, 0);
                }
                let d = params.mount_height * focal / below;
                // Footprint: across (d / f) and along (d^2 / (f h)) the ray; mip by their mean.
                let across = d / focal;
                let along = d * d / (focal * params.mount_height);
                let level = ((across * along).sqrt() / base_res).log2().max(0.0).floor();
                let level = (level as usize).min(MAX_MIPS - 1) as u8;
                (d as f32, level, fog_weight(d, params.fog_distance))
            })
            .collect();
        let sky = (0..FRAME_SIZE)
            .map(|v| {
                let k = ((cy - v as f64 - 0.5) / cy.max(1.0)).clamp(0.0, 1.0) as f32;
                [0, 1, 2].map(|i| (SKY_HORIZON[i] + (SKY_ZENITH[i] - SKY_HORIZON[i]) * k) as u8)
            })
            .collect();
        let pattern_seed = world
            .track
            .name
            .bytes()
            .fold(0xCBF2_9CE4_8422_2325u64, |h, b| {
                (h ^ b as u64).wrapping_mul(0x100_0000_01B3)
            });

        let g = &world.ground;
        let colors: Vec<Rgb> = std::iter::once(world.track.ground.color)
            .chain(world.track.surfaces.iter().map(|s| s.color))
            .collect();
        let mut rgb = Vec::with_capacity(g.cells.len());
        for row in 0..g.height {
            for col in 0..g.width {
                let p = g.origin + Vec2::new(col as f64 + 0.5, row as f64 + 0.5) * g.res;
                let c = colors[g.cells[row * g.width + col] as usize];
                let k = ground_pattern(p, pattern_seed);
                rgb.push(c.map(|v| (v as f64 * k).clamp(0.0, 255.0) as u8));
            }
        }
        let mut mips = vec![Texture {
            origin: [g.origin.x as f32, g.origin.y as f32],
            inv_res: (1.0 / g.res) as f32,
            width: g.width,
            height: g.height,
            rgb,
        }];
        while mips.len() < MAX_MIPS && mips.last().is_some_and(|t| t.width > 1 && t.height > 1) {
            let next = mips.last().map(Texture::downsample).expect("non-empty");
            mips.push(next);
        }
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(pattern_seed);
        let normal = Normal::new(0.0, params.noise.max(0.0)).expect("finite noise level");
        let noise = (0..NOISE_PIXELS + FRAME_SIZE * FRAME_SIZE)
            .flat_map(|_| {
                let n = normal.sample(&mut rng).round().clamp(-64.0, 64.0) as i8;
                [n; 3]
            })
            .collect();
        for row in &mut row_ground {
            row.1 = row.1.min(mips.len() as u8 - 1);
        }
        Camera {
            params,
            focal,
            columns,
            row_ground,
            sky,
            mips,
            ground_fallback: world.track.ground.color,
            noise,
            fog_color: SKY_HORIZON.map(|c| c as u8),
            pattern_seed,
        }
    }

    pub fn params(&self) -> &CameraParams {
        &self.params
    }

    /// Renders what the camera sees with the car at `x, y, yaw` into `out` (RGB, row-major,
    /// top row first, `FRAME_BYTES` long). `noise_seed` picks the sensor noise of this
    /// frame: the same seed gives the same image.
    pub fn render(
        &self,
        world: &World,
        pose: [f64; 3],
        noise_seed: u64,
        scratch: &mut QueryScratch,
        out: &mut [u8],
    ) {
        assert_eq!(
            out.len(),
            FRAME_BYTES,
            "frame buffer must be {FRAME_BYTES} bytes"
        );
        let [x, y, yaw] = pose;
        let cam = Vec2::new(x, y) + heading(yaw) * self.params.mount_forward;
        let (sy, cyaw) = yaw.sin_cos();
        let cy = FRAME_SIZE as f64 * self.params.horizon;
        let h = self.params.mount_height;
        let stride = FRAME_SIZE * 3;
        let noise_base = (hash(noise_seed as i64, 0x5eed, 0x9e37) as usize) % NOISE_PIXELS;
        let mut hits: [(f64, Shape); MAX_HITS] = [(0.0, Shape::Obstacle(0)); MAX_HITS];
        // Per pixel: whether the pass over the walls left it for ground or sky.
        let mut open = [true; FRAME_SIZE * FRAME_SIZE];
        let mut dirs = [[0f32; 2]; FRAME_SIZE];

        // Walls and obstacles, one ray per column.
        for (u, &(c, s)) in self.columns.iter().enumerate() {
            let dir = Vec2::new(cyaw * c - sy * s, sy * c + cyaw * s);
            dirs[u] = [dir.x as f32, dir.y as f32];
            // Collect hits front to back until one reaches the top of the image.
            let mut count = 0;
            world.raycast(cam, dir, self.params.max_range, scratch, |hit| {
                let height = match hit.shape {
                    Shape::Segment(i) => world.track.walls[world.segments[i].wall].height,
                    Shape::Obstacle(i) => world.track.obstacles[i].height,
                };
                hits[count] = (hit.t, hit.shape);
                count += 1;
                let top = cy - self.focal * (height - h) / hit.t;
                if count == MAX_HITS || top <= 0.0 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            });

            // Rows >= `low` are decided; nearer things hide the lower part of farther ones.
            let mut low = FRAME_SIZE;
            for &(t, shape) in &hits[..count] {
                let row = |height: f64| {
                    (cy - self.focal * (height - h) / t - 0.5)
                        .ceil()
                        .clamp(0.0, FRAME_SIZE as f64) as usize
                };
                low = low.min(row(0.0));
                let (color, height) = self.surface_color(world, cam, dir, t, shape);
                let top_row = row(height);
                if top_row < low {
                    let fog = fog_weight(t, self.params.fog_distance) as f32 / 256.0;
                    for v in top_row..low {
                        let z = h + (cy - v as f64 - 0.5) * t / self.focal;
                        // Darker near the floor, as in the shadow at a wall's foot.
                        let k = (1.0 - 0.35 * (1.0 - z / 0.06).max(0.0)) as f32;
                        let i = v * stride + u * 3;
                        for ch in 0..3 {
                            let lit = color[ch] * k;
                            out[i + ch] = (lit * fog + SKY_HORIZON[ch] * (1.0 - fog)) as u8;
                        }
                        open[v * FRAME_SIZE + u] = false;
                    }
                    low = top_row;
                }
                if low == 0 {
                    break;
                }
            }
        }

        // Ground and sky, row by row: one distance, texture level and fog weight per row.
        let (cx, cyw) = (cam.x as f32, cam.y as f32);
        let max_range = self.params.max_range as f32;
        for v in 0..FRAME_SIZE {
            let (d, level, fog) = self.row_ground[v];
            let row_open = &open[v * FRAME_SIZE..(v + 1) * FRAME_SIZE];
            let row_out = &mut out[v * stride..(v + 1) * stride];
            if d > max_range {
                let c = if d.is_finite() {
                    self.fog_color
                } else {
                    self.sky[v]
                };
                for (px, _) in row_out
                    .chunks_exact_mut(3)
                    .zip(row_open)
                    .filter(|(_, o)| **o)
                {
                    px.copy_from_slice(&c);
                }
                continue;
            }
            let t = &self.mips[level as usize];
            let (bx, by) = (
                (cx - t.origin[0]) * t.inv_res,
                (cyw - t.origin[1]) * t.inv_res,
            );
            let k = d * t.inv_res;
            let f = fog as u32;
            let fogged = self.fog_color.map(|c| c as u32 * (256 - f));
            for ((px, &is_open), dir) in row_out.chunks_exact_mut(3).zip(row_open).zip(&dirs) {
                if !is_open {
                    continue;
                }
                let gx = bx + k * dir[0];
                let gy = by + k * dir[1];
                // Truncation is floor here: negative coordinates are rejected first.
                let inside =
                    gx >= 0.0 && gy >= 0.0 && (gx as usize) < t.width && (gy as usize) < t.height;
                let c = if inside {
                    t.rgb[gy as usize * t.width + gx as usize]
                } else {
                    self.ground_fallback
                };
                px[0] = ((c[0] as u32 * f + fogged[0]) >> 8) as u8;
                px[1] = ((c[1] as u32 * f + fogged[1]) >> 8) as u8;
                px[2] = ((c[2] as u32 * f + fogged[2]) >> 8) as u8;
            }
        }

        // Sensor noise, the same for all channels of a pixel (luminance noise).
        let noise = &self.noise[noise_base * 3..noise_base * 3 + FRAME_BYTES];
        for (ch, &n) in out.iter_mut().zip(noise) {
            *ch = (*ch as i16 + n as i16).clamp(0, 255) as u8;
        }
    }

    /// Lit colour and height of a wall or obstacle where a ray meets it.
    fn surface_color(
        &self,
        world: &World,
        cam: Vec2,
        dir: Vec2,
        t: f64,
        shape: Shape,
    ) -> ([f32; 3], f64) {
        let light = Vec2::new(LIGHT[0], LIGHT[1]);
        let hit = cam + dir * t;
        match shape {
            Shape::Segment(i) => {
                let seg = &world.segments[i];
                let wall = &world.track.walls[seg.wall];
                let along = seg.along + (hit - seg.a).norm();
                let e = (seg.b - seg.a).normalize();
                let mut n = Vec2::new(-e.y, e.x);
                if n.dot(&dir) > 0.0 {
                    n = -n;
                }
                let pattern =
                    1.0 + 0.08 * value_noise(Vec2::new(along, 0.5), 0.35, self.pattern_seed ^ 7);
                let k = (0.62 + 0.38 * n.dot(&light).max(0.0)) * pattern;
                (shade(wall.color, k), wall.height)
            }
            Shape::Obstacle(i) => {
                let o = &world.track.obstacles[i];
                let n = (hit - o.center) / o.radius;
                let angle = n.y.atan2(n.x) * o.radius;
                let pattern =
                    1.0 + 0.1 * value_noise(Vec2::new(angle, 0.5), 0.08, self.pattern_seed ^ 9);
                let k = (0.5 + 0.5 * n.dot(&light).max(0.0)) * pattern;
                (shade(o.color, k), o.height)
            }
        }
    }
}
