//! Track files, format 1 (`tracks/FORMAT.md`): loading and validation.
//!
//! Every refusal names the file, the key or table, and the line, because a track is written
//! by hand and the person fixing it needs to find the spot.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;
use toml::de::{DeTable, DeValue};

use crate::geometry::{Vec2, distance_to_closed_polyline, polygon_self_intersection};

/// The only format this loader reads.
pub const FORMAT_VERSION: i64 = 1;
/// How far the start pose may lie from the route, metres.
pub const MAX_START_OFFSET_M: f64 = 0.5;

/// An sRGB colour.
pub type Rgb = [u8; 3];

/// Ground that drives differently from the default ground.
#[derive(Debug, Clone, PartialEq)]
pub struct Surface {
    pub name: String,
    pub friction: f64,
    pub drag: f64,
    pub color: Rgb,
    pub polygon: Vec<Vec2>,
}

/// A wall polyline: vertical, solid.
#[derive(Debug, Clone, PartialEq)]
pub struct Wall {
    pub closed: bool,
    pub height: f64,
    pub color: Rgb,
    pub points: Vec<Vec2>,
}

/// A vertical solid cylinder.
#[derive(Debug, Clone, PartialEq)]
pub struct Obstacle {
    pub center: Vec2,
    pub radius: f64,
    pub height: f64,
    pub color: Rgb,
}

/// The ground everywhere no surface covers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ground {
    pub color: Rgb,
    pub friction: f64,
    pub drag: f64,
}

/// A validated track.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    pub name: String,
    pub description: Option<String>,
    pub ground: Ground,
    /// x, y, yaw of the start; the car starts here at rest.
    pub start: [f64; 3],
    pub route_width: f64,
    /// Closed loop in driving order; the first point is the start/finish.
    pub route: Vec<Vec2>,
    pub walls: Vec<Wall>,
    pub obstacles: Vec<Obstacle>,
    pub surfaces: Vec<Surface>,
}

/// Why a track file was refused, and where.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TrackError {
    pub file: PathBuf,
    /// 1-based line of the offending key or table; 0 when the file could not be read.
    pub line: usize,
    /// The key or table, e.g. `surfaces[1].points`; empty for syntax errors.
    pub location: String,
    pub message: String,
}

impl fmt::Display for TrackError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if self.line > 0 {
            write!(f, ":{}", self.line)?;
        }
        if !self.location.is_empty() {
            write!(f, ": {}", self.location)?;
        }
        write!(f, ": {}", self.message)
    }
}

impl std::error::Error for TrackError {}

impl Track {
    /// Reads and validates a track file.
    pub fn load(path: impl AsRef<Path>) -> Result<Track, TrackError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| TrackError {
            file: path.to_path_buf(),
            line: 0,
            location: String::new(),
            message: format!("cannot read track file: {e}"),
        })?;
        Track::parse(&text, path)
    }

    /// Parses and validates track text; `file` is only used in error messages.
    pub fn parse(text: &str, file: impl AsRef<Path>) -> Result<Track, TrackError> {
        let file = file.as_ref();
        let lines = LineIndex::new(text);
        let root = DeTable::parse(text).map_err(|e| TrackError {
            file: file.to_path_buf(),
            line: e.span().map_or(1, |s| lines.line(s.start)),
            location: String::new(),
            message: e.message().trim().to_string(),
        })?;
        let spans = Spans {
            root: root.clone(),
            lines,
        };
        let raw: RawTrack = serde_path_to_error::deserialize(toml::de::Deserializer::from(root))
            .map_err(|e| {
                let path = PathSegs::from_serde(e.path());
                let line = e
                    .inner()
                    .span()
                    .map(|s| spans.lines.line(s.start))
                    .unwrap_or_else(|| spans.line_of(&path.0));
                TrackError {
                    file: file.to_path_buf(),
                    line,
                    location: path.to_string(),
                    message: e.inner().message().trim().to_string(),
                }
            })?;
        raw.validate().map_err(|(path, message)| TrackError {
            file: file.to_path_buf(),
            line: spans.line_of(&path.0),
            location: path.to_string(),
            message,
        })
    }

    /// Axis-aligned bounds of everything in the track: (min, max).
    pub fn bounds(&self) -> (Vec2, Vec2) {
        let mut min = Vec2::new(f64::INFINITY, f64::INFINITY);
        let mut max = -min;
        let mut add = |p: Vec2, r: f64| {
            min = min.inf(&(p - Vec2::new(r, r)));
            max = max.sup(&(p + Vec2::new(r, r)));
        };
        for &p in &self.route {
            add(p, self.route_width / 2.0);
        }
        for p in self.walls.iter().flat_map(|w| w.points.iter()) {
            add(*p, 0.0);
        }
        for p in self.surfaces.iter().flat_map(|s| s.polygon.iter()) {
            add(*p, 0.0);
        }
        for o in &self.obstacles {
            add(o.center, o.radius);
        }
        (min, max)
    }
}

/// Reads an array of exactly `N` elements: serde's own arrays ignore extra elements.
fn exact<'de, D, T, const N: usize>(d: D) -> Result<[T; N], D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de>,
{
    let v = Vec::<T>::deserialize(d)?;
    let len = v.len();
    v.try_into().map_err(|_| {
        serde::de::Error::invalid_length(len, &format!("an array of {N} elements").as_str())
    })
}

/// An `[x, y]` pair.
#[derive(Deserialize)]
struct RawPoint(#[serde(deserialize_with = "exact")] [f64; 2]);

/// An sRGB colour, three integers 0-255.
#[derive(Deserialize)]
struct RawColor(#[serde(deserialize_with = "exact")] Rgb);

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTrack {
    format: i64,
    name: String,
    description: Option<String>,
    ground: RawGround,
    start: RawStart,
    route: RawRoute,
    #[serde(default)]
    walls: Vec<RawWall>,
    #[serde(default)]
    obstacles: Vec<RawObstacle>,
    #[serde(default)]
    surfaces: Vec<RawSurface>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGround {
    color: RawColor,
    friction: f64,
    drag: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStart {
    #[serde(deserialize_with = "exact")]
    pose: [f64; 3],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRoute {
    width: f64,
    points: Vec<RawPoint>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawWall {
    closed: bool,
    height: f64,
    color: RawColor,
    points: Vec<RawPoint>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawObstacle {
    center: RawPoint,
    radius: f64,
    height: f64,
    color: RawColor,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSurface {
    name: String,
    friction: f64,
    drag: f64,
    color: RawColor,
    points: Vec<RawPoint>,
}

type Invalid = (PathSegs, String);

fn points(raw: &[RawPoint]) -> Vec<Vec2> {
    raw.iter().map(|p| Vec2::new(p.0[0], p.0[1])).collect()
}

fn finite(path: &PathSegs, values: &[f64]) -> Result<(), Invalid> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err((path.clone(), "must be a finite number".into()))
    }
}

fn positive(path: PathSegs, value: f64) -> Result<f64, Invalid> {
    finite(&path, &[value])?;
    if value > 0.0 {
        Ok(value)
    } else {
        Err((path, format!("must be greater than 0, got {value}")))
    }
}

fn non_negative(path: PathSegs, value: f64) -> Result<f64, Invalid> {
    finite(&path, &[value])?;
    if value >= 0.0 {
        Ok(value)
    } else {
        Err((path, format!("must not be negative, got {value}")))
    }
}

fn finite_points(path: PathSegs, raw: &[RawPoint], min: usize) -> Result<Vec<Vec2>, Invalid> {
    if raw.len() < min {
        return Err((
            path,
            format!("needs at least {min} points, got {}", raw.len()),
        ));
    }
    for (i, p) in raw.iter().enumerate() {
        finite(&path.index(i), &p.0)?;
    }
    Ok(points(raw))
}

fn simple_polygon(path: PathSegs, polygon: &[Vec2]) -> Result<(), Invalid> {
    match polygon_self_intersection(polygon) {
        None => Ok(()),
        Some((a, b)) => {
            let n = polygon.len();
            Err((
                path,
                format!(
                    "polygon intersects itself: edge {a}-{} crosses edge {b}-{}",
                    (a + 1) % n,
                    (b + 1) % n
                ),
            ))
        }
    }
}

impl RawTrack {
    fn validate(self) -> Result<Track, Invalid> {
        let root = PathSegs::default();
        if self.format != FORMAT_VERSION {
            return Err((
                root.key("format"),
                format!(
                    "unsupported format {}, this loader reads format {FORMAT_VERSION}",
                    self.format
                ),
            ));
        }
        if self.name.is_empty()
            || !self
                .name
                .chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-')
        {
            return Err((
                root.key("name"),
                format!(
                    "must match [a-z0-9-]+ (lower-case letters, digits, '-'), got {:?}",
                    self.name
                ),
            ));
        }
        let g = root.key("ground");
        let ground = Ground {
            color: self.ground.color.0,
            friction: positive(g.key("friction"), self.ground.friction)?,
            drag: non_negative(g.key("drag"), self.ground.drag)?,
        };

        let r = root.key("route");
        let route_width = positive(r.key("width"), self.route.width)?;
        let route = finite_points(r.key("points"), &self.route.points, 3)?;

        let start_path = root.key("start").key("pose");
        finite(&start_path, &self.start.pose)?;
        let start = self.start.pose;
        let offset = distance_to_closed_polyline(Vec2::new(start[0], start[1]), &route);
        if offset > MAX_START_OFFSET_M {
            return Err((
                start_path,
                format!(
                    "start ({}, {}) is {offset:.2} m from the route; it must lie within {MAX_START_OFFSET_M} m",
                    start[0], start[1]
                ),
            ));
        }

        let mut walls = Vec::with_capacity(self.walls.len());
        for (i, w) in self.walls.into_iter().enumerate() {
            let p = root.key("walls").index(i);
            let height = positive(p.key("height"), w.height)?;
            let min_points = if w.closed { 3 } else { 2 };
            let pts = finite_points(p.key("points"), &w.points, min_points)?;
            if w.closed {
                simple_polygon(p.key("points"), &pts)?;
            }
            walls.push(Wall {
                closed: w.closed,
                height,
                color: w.color.0,
                points: pts,
            });
        }

        let mut obstacles = Vec::with_capacity(self.obstacles.len());
        for (i, o) in self.obstacles.into_iter().enumerate() {
            let p = root.key("obstacles").index(i);
            finite(&p.key("center"), &o.center.0)?;
            obstacles.push(Obstacle {
                center: Vec2::new(o.center.0[0], o.center.0[1]),
                radius: positive(p.key("radius"), o.radius)?,
                height: positive(p.key("height"), o.height)?,
                color: o.color.0,
            });
        }

        let mut surfaces = Vec::with_capacity(self.surfaces.len());
        for (i, s) in self.surfaces.into_iter().enumerate() {
            let p = root.key("surfaces").index(i);
            let polygon = finite_points(p.key("points"), &s.points, 3)?;
            simple_polygon(p.key("points"), &polygon)?;
            surfaces.push(Surface {
                name: s.name,
                friction: positive(p.key("friction"), s.friction)?,
                drag: non_negative(p.key("drag"), s.drag)?,
                color: s.color.0,
                polygon,
            });
        }

        Ok(Track {
            name: self.name,
            description: self.description,
            ground,
            start,
            route_width,
            route,
            walls,
            obstacles,
            surfaces,
        })
    }
}

/// One step of a path into the document.
#[derive(Debug, Clone, PartialEq)]
enum Seg {
    Key(String),
    Index(usize),
}

/// A path into the document such as `surfaces[1].points`.
#[derive(Debug, Clone, Default, PartialEq)]
struct PathSegs(Vec<Seg>);

impl PathSegs {
    fn key(&self, k: &str) -> PathSegs {
        let mut v = self.0.clone();
        v.push(Seg::Key(k.to_string()));
        PathSegs(v)
    }

    fn index(&self, i: usize) -> PathSegs {
        let mut v = self.0.clone();
        v.push(Seg::Index(i));
        PathSegs(v)
    }

    fn from_serde(path: &serde_path_to_error::Path) -> PathSegs {
        use serde_path_to_error::Segment;
        PathSegs(
            path.iter()
                .filter_map(|s| match s {
                    Segment::Map { key } | Segment::Enum { variant: key } => {
                        Some(Seg::Key(key.clone()))
                    }
                    Segment::Seq { index } => Some(Seg::Index(*index)),
                    Segment::Unknown => None,
                })
                .collect(),
        )
    }
}

impl fmt::Display for PathSegs {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0.is_empty() {
            return write!(f, "(top level)");
        }
        for (i, s) in self.0.iter().enumerate() {
            match s {
                Seg::Key(k) if i == 0 => write!(f, "{k}")?,
                Seg::Key(k) => write!(f, ".{k}")?,
                Seg::Index(n) => write!(f, "[{n}]")?,
            }
        }
        Ok(())
    }
}

/// Byte offsets to 1-based line numbers.
struct LineIndex(Vec<usize>);

impl LineIndex {
    fn new(text: &str) -> LineIndex {
        let mut starts = vec![0];
        starts.extend(text.match_indices('\n').map(|(i, _)| i + 1));
        LineIndex(starts)
    }

    fn line(&self, offset: usize) -> usize {
        self.0.partition_point(|&s| s <= offset)
    }
}

/// The spanned document, to find the line of any path after typed validation.
struct Spans<'a> {
    root: Spanned<DeTable<'a>>,
    lines: LineIndex,
}

impl Spans<'_> {
    /// Line of the deepest element of `path` that exists in the document: the key's line
    /// for a table entry, the element's own line for an array element.
    fn line_of(&self, path: &[Seg]) -> usize {
        let mut span = self.root.span();
        let mut value: &DeValue = &DeValue::Boolean(false);
        let mut table: Option<&DeTable> = Some(self.root.get_ref());
        for seg in path {
            let next = match seg {
                Seg::Key(k) => table
                    .and_then(|t| t.get_key_value(k.as_str()))
                    .map(|(key, v)| (key.span(), v)),
                Seg::Index(i) => value
                    .as_array()
                    .and_then(|a| a.get(*i))
                    .map(|v| (v.span(), v)),
            };
            let Some((s, v)) = next else { break };
            span = s;
            value = v.get_ref();
            table = value.as_table();
        }
        self.lines.line(span.start)
    }
}
