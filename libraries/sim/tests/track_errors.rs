//! Every refusal listed in tracks/FORMAT.md, each with a malformed track file, and the
//! shipped tracks load.

use std::path::Path;

use fastrlap_sim::{Track, TrackError};

const GOOD: &str = r#"format = 1
name = "test-track"
description = "a square loop"

[ground]
color = [150, 70, 60]
friction = 0.9
drag = 0.15

[start]
pose = [0.0, 0.0, 0.0]

[route]
width = 1.5
points = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]]

[[walls]]
closed = true
height = 0.5
color = [225, 225, 215]
points = [[-2.0, -2.0], [12.0, -2.0], [12.0, 12.0], [-2.0, 12.0]]

[[obstacles]]
center = [5.0, 5.0]
radius = 0.35
height = 3.0
color = [80, 55, 30]

[[surfaces]]
name = "mud"
friction = 0.35
drag = 2.5
color = [75, 55, 35]
points = [[3.0, -1.0], [6.0, -1.0], [6.0, 1.0], [3.0, 1.0]]
"#;

/// The good track with the line containing `find` replaced by `with`.
fn edit(find: &str, with: &str) -> String {
    let mut hits = 0;
    let out: Vec<String> = GOOD
        .lines()
        .map(|l| {
            if l.contains(find) && hits == 0 {
                hits += 1;
                with.to_string()
            } else {
                l.to_string()
            }
        })
        .collect();
    assert_eq!(hits, 1, "test edit did not find {find:?}");
    out.join("\n")
}

fn refuse(text: &str) -> TrackError {
    match Track::parse(text, "bad.toml") {
        Ok(_) => panic!("track was accepted:\n{text}"),
        Err(e) => e,
    }
}

/// Line number (1-based) of the first line containing `needle` in `text`.
fn line_of(text: &str, needle: &str) -> usize {
    text.lines()
        .position(|l| l.contains(needle))
        .expect("needle in text")
        + 1
}

fn assert_error(e: &TrackError, line: usize, location: &str, message_part: &str) {
    assert_eq!(e.file, Path::new("bad.toml"), "{e}");
    assert_eq!(e.line, line, "{e}");
    assert_eq!(e.location, location, "{e}");
    assert!(
        e.message.contains(message_part),
        "{e} lacks {message_part:?}"
    );
    let shown = e.to_string();
    assert!(
        shown.starts_with(&format!("bad.toml:{line}: {location}: ")),
        "{shown}"
    );
}

#[test]
fn the_good_track_loads() {
    let t = Track::parse(GOOD, "good.toml").expect("valid");
    assert_eq!(t.name, "test-track");
    assert_eq!(t.route.len(), 4);
    assert_eq!(t.surfaces[0].name, "mud");
    assert_eq!(t.obstacles[0].radius, 0.35);
}

#[test]
fn shipped_tracks_load() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tracks");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).expect("tracks folder") {
        let path = entry.expect("entry").path();
        if path.extension().is_some_and(|e| e == "toml") {
            Track::load(&path).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
    }
    assert_eq!(n, 4);
}

#[test]
fn unknown_key_top_level() {
    let text = edit("format = 1", "format = 1\nlaps = 3");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "laps = 3"),
        "laps",
        "unknown field `laps`",
    );
}

#[test]
fn unknown_key_in_table() {
    let text = edit("drag = 0.15", "dragg = 0.15");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "dragg"),
        "ground.dragg",
        "unknown field `dragg`",
    );
}

#[test]
fn unknown_key_in_array_of_tables() {
    let text = edit("radius = 0.35", "radius = 0.35\nshape = \"round\"");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "shape ="),
        "obstacles[0].shape",
        "unknown field `shape`",
    );
}

#[test]
fn missing_key() {
    let text = edit("name = \"test-track\"", "");
    let e = refuse(&text);
    assert_error(&e, 1, "(top level)", "missing field `name`");
}

#[test]
fn missing_key_in_table() {
    let text = edit("width = 1.5", "");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "[route]"),
        "route",
        "missing field `width`",
    );
}

#[test]
fn missing_key_in_surface() {
    let text = edit("friction = 0.35", "");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "[[surfaces]]"),
        "surfaces[0]",
        "missing field `friction`",
    );
}

#[test]
fn wrong_type() {
    let text = edit("friction = 0.9", "friction = \"high\"");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "\"high\""),
        "ground.friction",
        "invalid type",
    );
}

#[test]
fn wrong_type_in_points() {
    let text = edit(
        "points = [[0.0, 0.0], [10.0, 0.0]",
        "points = [[0.0, 0.0], [10.0, 0.0, 1.0], [10.0, 10.0], [0.0, 10.0]]",
    );
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "[10.0, 0.0, 1.0]"),
        "route.points[1]",
        "invalid length 3",
    );
}

#[test]
fn wrong_length_pose() {
    let text = edit("pose = [0.0, 0.0, 0.0]", "pose = [0.0, 0.0]");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "pose = "),
        "start.pose",
        "invalid length 2",
    );
}

#[test]
fn wrong_length_color() {
    let text = edit("color = [80, 55, 30]", "color = [80, 55, 30, 255]");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "255]"),
        "obstacles[0].color",
        "invalid length 4",
    );
}

#[test]
fn wrong_color() {
    let text = edit("color = [150, 70, 60]", "color = [150, 70, 600]");
    let e = refuse(&text);
    assert_error(&e, line_of(&text, "600"), "ground.color[2]", "600");
}

#[test]
fn unsupported_format() {
    let text = edit("format = 1", "format = 2");
    let e = refuse(&text);
    assert_error(&e, 1, "format", "unsupported format 2");
}

#[test]
fn bad_name() {
    let text = edit("name = \"test-track\"", "name = \"Test Track\"");
    let e = refuse(&text);
    assert_error(&e, 2, "name", "[a-z0-9-]+");
}

#[test]
fn route_with_too_few_points() {
    let text = edit(
        "points = [[0.0, 0.0], [10.0, 0.0]",
        "points = [[0.0, 0.0], [10.0, 0.0]]",
    );
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "points = [[0.0, 0.0], [10.0, 0.0]]"),
        "route.points",
        "at least 3 points, got 2",
    );
}

#[test]
fn self_intersecting_surface() {
    let text = edit(
        "points = [[3.0, -1.0]",
        "points = [[3.0, -1.0], [6.0, 1.0], [6.0, -1.0], [3.0, 1.0]]",
    );
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "[6.0, 1.0], [6.0, -1.0]"),
        "surfaces[0].points",
        "intersects itself",
    );
}

#[test]
fn self_intersecting_closed_wall() {
    let text = edit(
        "points = [[-2.0, -2.0]",
        "points = [[-2.0, -2.0], [12.0, 12.0], [12.0, -2.0], [-2.0, 12.0]]",
    );
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "[12.0, 12.0], [12.0, -2.0]"),
        "walls[0].points",
        "intersects itself",
    );
}

#[test]
fn open_wall_may_cross_itself() {
    let text = edit("closed = true", "closed = false");
    let text = text.replace(
        "[[-2.0, -2.0], [12.0, -2.0], [12.0, 12.0], [-2.0, 12.0]]",
        "[[-2.0, -2.0], [12.0, 12.0], [12.0, -2.0], [-2.0, 12.0]]",
    );
    Track::parse(&text, "ok.toml").expect("open walls are polylines, not polygons");
}

#[test]
fn non_positive_friction() {
    for value in ["0.0", "-0.5"] {
        let text = edit("friction = 0.9", &format!("friction = {value}"));
        let e = refuse(&text);
        assert_error(
            &e,
            line_of(&text, "friction = "),
            "ground.friction",
            "greater than 0",
        );
    }
}

#[test]
fn non_positive_surface_friction() {
    let text = edit("friction = 0.35", "friction = -0.0");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "friction = -0.0"),
        "surfaces[0].friction",
        "greater than 0",
    );
}

#[test]
fn non_positive_radius() {
    let text = edit("radius = 0.35", "radius = 0.0");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "radius = 0.0"),
        "obstacles[0].radius",
        "greater than 0",
    );
}

#[test]
fn non_positive_width() {
    let text = edit("width = 1.5", "width = -1.5");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "width = -1.5"),
        "route.width",
        "greater than 0",
    );
}

#[test]
fn start_off_the_route() {
    let text = edit("pose = [0.0, 0.0, 0.0]", "pose = [5.0, 0.6, 0.0]");
    let e = refuse(&text);
    assert_error(
        &e,
        line_of(&text, "pose = [5.0"),
        "start.pose",
        "0.60 m from the route",
    );
    let near = edit("pose = [0.0, 0.0, 0.0]", "pose = [5.0, 0.45, 0.0]");
    Track::parse(&near, "ok.toml").expect("0.45 m is within 0.5 m");
}

#[test]
fn syntax_error_names_the_line() {
    let text = edit("drag = 0.15", "drag = = 0.15");
    let e = refuse(&text);
    assert_eq!(e.line, line_of(&text, "drag = = 0.15"), "{e}");
    assert!(
        e.to_string().starts_with(&format!("bad.toml:{}: ", e.line)),
        "{e}"
    );
}

#[test]
fn unreadable_file_names_the_file() {
    let e = Track::load("/nonexistent/track.toml").expect_err("no such file");
    assert_eq!(e.file, Path::new("/nonexistent/track.toml"));
    assert!(e.to_string().contains("cannot read track file"), "{e}");
}
