//! `fastrlap render` and `fastrlap map`: pictures of what the car sees and of the track.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_sim::camera::Camera;
use fastrlap_sim::geometry::Vec2;
use fastrlap_sim::world::{QueryScratch, World};
use fastrlap_sim::{FRAME_BYTES, FRAME_SIZE};
use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Stroke, StrokeDash, Transform};

#[derive(Args)]
pub struct RenderArgs {
    /// Track file (format 1).
    #[arg(long)]
    track: PathBuf,
    /// Car pose x,y,yaw (metres, metres, radians); the track's start if absent.
    #[arg(long, value_parser = parse_pose, allow_hyphen_values = true)]
    pose: Option<[f64; 3]>,
    /// Output PNG file.
    #[arg(long)]
    out: PathBuf,
    /// Enlarge the 128x128 frame this many times (nearest neighbour) for viewing.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=16))]
    scale: u32,
    /// Seed of the sensor noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Simulator parameters (TOML); the camera section is used.
    #[arg(long)]
    sim_config: Option<PathBuf>,
}

#[derive(Args)]
pub struct MapArgs {
    /// Track file (format 1).
    #[arg(long)]
    track: PathBuf,
    /// Output PNG file.
    #[arg(long)]
    out: PathBuf,
    /// A driven path to draw: CSV with a header naming columns x and y (as written by
    /// `fastrlap drive --trajectory`).
    #[arg(long)]
    trajectory: Option<PathBuf>,
    /// Size of the longer side of the picture, pixels.
    #[arg(long, default_value_t = 1200)]
    size: u32,
}

fn parse_pose(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        return Err(format!("expected X,Y,YAW (three numbers), got {s:?}"));
    }
    let mut pose = [0.0; 3];
    for (p, text) in pose.iter_mut().zip(&parts) {
        *p = text
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("{text:?} is not a finite number"))?;
    }
    Ok(pose)
}

pub(crate) fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header()?;
    w.write_image_data(rgb)?;
    w.finish()?;
    Ok(())
}

pub fn render(args: RenderArgs) -> Result<()> {
    let track = crate::load_track(&args.track)?;
    let params = crate::load_sim_params(args.sim_config.as_deref())?;
    let pose = args.pose.unwrap_or(track.start);
    let world = World::new(track);
    let camera = Camera::new(&world, params.camera);
    let mut frame = vec![0u8; FRAME_BYTES];
    camera.render(
        &world,
        pose,
        args.seed,
        &mut QueryScratch::default(),
        &mut frame,
    );
    let k = args.scale as usize;
    let size = FRAME_SIZE * k;
    let mut big = vec![0u8; size * size * 3];
    for y in 0..size {
        for x in 0..size {
            let src = ((y / k) * FRAME_SIZE + x / k) * 3;
            big[(y * size + x) * 3..][..3].copy_from_slice(&frame[src..src + 3]);
        }
    }
    write_png(&args.out, size as u32, size as u32, &big)?;
    println!(
        "{}: camera view of {} from ({:.2}, {:.2}, yaw {:.2})",
        args.out.display(),
        world.track.name,
        pose[0],
        pose[1],
        pose[2]
    );
    Ok(())
}

/// Reads columns x and y from a CSV file with a header.
fn read_trajectory(path: &Path) -> Result<Vec<Vec2>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read trajectory {}", path.display()))?;
    let mut lines = text.lines().enumerate();
    let Some((_, header)) = lines.next() else {
        bail!("{}: empty file, expected a CSV header", path.display());
    };
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let find = |name: &str| {
        cols.iter()
            .position(|c| *c == name)
            .with_context(|| format!("{}:1: header has no column {name:?}", path.display()))
    };
    let (ix, iy) = (find("x")?, find("y")?);
    let mut points = Vec::new();
    for (n, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let get = |i: usize| -> Result<f64> {
            fields
                .get(i)
                .and_then(|f| f.parse::<f64>().ok())
                .filter(|v| v.is_finite())
                .with_context(|| {
                    format!(
                        "{}:{}: column {} is not a number",
                        path.display(),
                        n + 1,
                        cols[i]
                    )
                })
        };
        points.push(Vec2::new(get(ix)?, get(iy)?));
    }
    Ok(points)
}

fn color(c: [u8; 3]) -> Color {
    Color::from_rgba8(c[0], c[1], c[2], 255)
}

fn paint(c: Color) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(c);
    p.anti_alias = true;
    p
}

/// A top-down drawing surface in world coordinates.
pub struct MapCanvas {
    pub pixmap: Pixmap,
    min: Vec2,
    max_y: f64,
    /// Pixels per metre.
    pub scale: f64,
}

impl MapCanvas {
    /// A canvas showing the whole track, its longer side `size` pixels.
    pub fn new(world: &World, size: u32) -> Result<MapCanvas> {
        let (lo, hi) = world.track.bounds();
        let margin = Vec2::new(1.0, 1.0);
        let (min, max) = (lo - margin, hi + margin);
        let extent = max - min;
        let scale = size as f64 / extent.x.max(extent.y);
        let (w, h) = (
            (extent.x * scale).ceil() as u32,
            (extent.y * scale).ceil() as u32,
        );
        let pixmap = Pixmap::new(w.max(1), h.max(1)).context("map size out of range")?;
        Ok(MapCanvas {
            pixmap,
            min,
            max_y: max.y,
            scale,
        })
    }

    fn px(&self, p: Vec2) -> (f32, f32) {
        (
            ((p.x - self.min.x) * self.scale) as f32,
            ((self.max_y - p.y) * self.scale) as f32,
        )
    }

    fn polyline(&self, points: &[Vec2], closed: bool) -> Option<tiny_skia::Path> {
        let mut pb = PathBuilder::new();
        let (first, rest) = points.split_first()?;
        let (x, y) = self.px(*first);
        pb.move_to(x, y);
        for p in rest {
            let (x, y) = self.px(*p);
            pb.line_to(x, y);
        }
        if closed {
            pb.close();
        }
        pb.finish()
    }

    pub fn stroke(&mut self, points: &[Vec2], closed: bool, c: Color, width_px: f32) {
        self.stroke_dashed(points, closed, c, width_px, None);
    }

    fn stroke_dashed(
        &mut self,
        points: &[Vec2],
        closed: bool,
        c: Color,
        width_px: f32,
        dash: Option<f32>,
    ) {
        if let Some(path) = self.polyline(points, closed) {
            let mut stroke = Stroke {
                width: width_px,
                line_join: tiny_skia::LineJoin::Round,
                line_cap: tiny_skia::LineCap::Round,
                ..Stroke::default()
            };
            stroke.dash = dash.and_then(|d| StrokeDash::new(vec![d, d], 0.0));
            self.pixmap
                .stroke_path(&path, &paint(c), &stroke, Transform::identity(), None);
        }
    }

    fn fill(&mut self, points: &[Vec2], c: Color) {
        if let Some(path) = self.polyline(points, true) {
            self.pixmap.fill_path(
                &path,
                &paint(c),
                FillRule::EvenOdd,
                Transform::identity(),
                None,
            );
        }
    }

    fn circle(&mut self, center: Vec2, radius_m: f64, c: Color, outline: Option<Color>) {
        let (x, y) = self.px(center);
        let r = (radius_m * self.scale).max(2.0) as f32;
        if let Some(path) = PathBuilder::from_circle(x, y, r) {
            self.pixmap.fill_path(
                &path,
                &paint(c),
                FillRule::Winding,
                Transform::identity(),
                None,
            );
            if let Some(o) = outline {
                let stroke = Stroke {
                    width: 1.5,
                    ..Stroke::default()
                };
                self.pixmap
                    .stroke_path(&path, &paint(o), &stroke, Transform::identity(), None);
            }
        }
    }

    /// Everything static about the track: ground, surfaces, route, walls, obstacles, start.
    pub fn draw_track(&mut self, world: &World) {
        let t = &world.track;
        self.pixmap.fill(color(t.ground.color));
        for s in &t.surfaces {
            self.fill(&s.polygon, color(s.color));
        }
        let route_px = (self.scale * 0.04).max(1.5) as f32;
        self.stroke_dashed(
            &t.route,
            true,
            Color::from_rgba8(255, 255, 255, 170),
            route_px,
            Some(route_px * 4.0),
        );
        let wall_px = (self.scale * 0.06).max(2.5) as f32;
        for w in &t.walls {
            self.stroke(
                &w.points,
                w.closed,
                Color::from_rgba8(20, 20, 20, 255),
                wall_px + 2.0,
            );
            self.stroke(&w.points, w.closed, color(w.color), wall_px);
        }
        for o in &t.obstacles {
            self.circle(o.center, o.radius, color(o.color), Some(Color::BLACK));
        }
        // Start: an arrow along the start heading.
        let [x, y, yaw] = t.start;
        let p = Vec2::new(x, y);
        let f = Vec2::new(yaw.cos(), yaw.sin());
        let l = Vec2::new(-f.y, f.x);
        let size = 12.0 / self.scale;
        let tri = [
            p + f * size * 1.5,
            p - f * size + l * size,
            p - f * size - l * size,
        ];
        self.fill(&tri, Color::from_rgba8(250, 210, 20, 255));
        self.stroke(&tri, true, Color::BLACK, 1.5);
        self.scale_bar();
    }

    /// A bar of a round length in the bottom-left corner, with a tick per metre.
    fn scale_bar(&mut self) {
        let width_m = self.pixmap.width() as f64 / self.scale;
        let len = [1.0, 2.0, 5.0, 10.0, 20.0, 50.0]
            .into_iter()
            .rev()
            .find(|l| *l <= width_m / 4.0)
            .unwrap_or(1.0);
        let x0 = 20.0f32;
        let y0 = self.pixmap.height() as f32 - 20.0;
        let x1 = x0 + (len * self.scale) as f32;
        let mut pb = PathBuilder::new();
        pb.move_to(x0, y0);
        pb.line_to(x1, y0);
        let ticks = len as usize;
        for k in 0..=ticks {
            let x = x0 + (x1 - x0) * k as f32 / ticks as f32;
            let h = if k == 0 || k == ticks { 8.0 } else { 4.0 };
            pb.move_to(x, y0);
            pb.line_to(x, y0 - h);
        }
        if let Some(path) = pb.finish() {
            let stroke = Stroke {
                width: 2.0,
                ..Stroke::default()
            };
            self.pixmap.stroke_path(
                &path,
                &paint(Color::BLACK),
                &stroke,
                Transform::identity(),
                None,
            );
        }
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        self.pixmap
            .save_png(path)
            .with_context(|| format!("cannot write {}", path.display()))
    }
}

pub fn map(args: MapArgs) -> Result<()> {
    let track = crate::load_track(&args.track)?;
    let world = World::new(track);
    let mut canvas = MapCanvas::new(&world, args.size)?;
    canvas.draw_track(&world);
    if let Some(path) = &args.trajectory {
        let points = read_trajectory(path)?;
        canvas.stroke(&points, false, Color::from_rgba8(220, 30, 30, 230), 2.0);
    }
    canvas.save(&args.out)?;
    println!(
        "{}: map of {} ({:.0} px per metre; scale bar bottom left)",
        args.out.display(),
        world.track.name,
        canvas.scale
    );
    Ok(())
}
