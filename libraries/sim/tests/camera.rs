//! The camera: deterministic for a seed, walls fill the view when near, and surfaces show
//! on the ground.

use std::sync::Arc;

use fastrlap_sim::world::{QueryScratch, World};
use fastrlap_sim::{Camera, CameraParams, FRAME_BYTES, FRAME_SIZE, Scene, Sim, SimParams, Track};

fn track(extra: &str) -> Track {
    let text = format!(
        r#"format = 1
name = "camera-test"
[ground]
color = [110, 110, 110]
friction = 0.9
drag = 0.1
[start]
pose = [0.0, 0.0, 0.0]
[route]
width = 2.0
points = [[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 20.0]]
{extra}
"#
    );
    Track::parse(&text, "camera-test.toml").expect("valid test track")
}

fn render(world: &World, pose: [f64; 3], seed: u64) -> Vec<u8> {
    let camera = Camera::new(world, CameraParams::default());
    let mut frame = vec![0u8; FRAME_BYTES];
    camera.render(world, pose, seed, &mut QueryScratch::default(), &mut frame);
    frame
}

fn mean_rgb(frame: &[u8], rows: std::ops::Range<usize>, cols: std::ops::Range<usize>) -> [f64; 3] {
    let mut sum = [0.0; 3];
    let mut n = 0.0;
    for v in rows {
        for u in cols.clone() {
            for (k, s) in sum.iter_mut().enumerate() {
                *s += frame[(v * FRAME_SIZE + u) * 3 + k] as f64;
            }
            n += 1.0;
        }
    }
    sum.map(|s| s / n)
}

/// Cosine between two colours as directions: 1 for the same hue and saturation.
fn hue_match(a: [f64; 3], b: [u8; 3]) -> f64 {
    let b = b.map(|v| v as f64);
    let dot: f64 = (0..3).map(|k| a[k] * b[k]).sum();
    let na = a.iter().map(|v| v * v).sum::<f64>().sqrt();
    let nb = b.iter().map(|v| v * v).sum::<f64>().sqrt();
    dot / (na * nb)
}

/// Image row of the horizon.
fn horizon_row() -> usize {
    (FRAME_SIZE as f64 * CameraParams::default().horizon) as usize
}

/// Image row where the ground `d` metres ahead appears.
fn ground_row(d: f64) -> usize {
    let p = CameraParams::default();
    let focal = FRAME_SIZE as f64 / p.fov_deg.to_radians();
    (FRAME_SIZE as f64 * p.horizon + focal * p.mount_height / d) as usize
}

#[test]
fn same_seed_same_image_other_seed_other_noise() {
    let world = World::new(track(""));
    let pose = [1.0, 0.5, 0.3];
    let a = render(&world, pose, 7);
    let b = render(&world, pose, 7);
    let c = render(&world, pose, 8);
    assert_eq!(a, b);
    assert_ne!(a, c, "sensor noise depends on the seed");
    let diff = a.iter().zip(&c).filter(|(x, y)| x != y).count();
    assert!(diff > FRAME_BYTES / 2, "noise touches most pixels");
    // Noise is noise, not a different picture.
    let mean_a = mean_rgb(&a, 0..FRAME_SIZE, 0..FRAME_SIZE);
    let mean_c = mean_rgb(&c, 0..FRAME_SIZE, 0..FRAME_SIZE);
    for k in 0..3 {
        assert!((mean_a[k] - mean_c[k]).abs() < 1.0);
    }
}

#[test]
fn simulators_with_the_same_seed_see_the_same_frames() {
    let params = SimParams::default();
    let scene = Arc::new(Scene::new(track(""), &params.camera));
    let mut frames = Vec::new();
    for _ in 0..2 {
        let mut sim = Sim::new(scene.clone(), params.clone(), 42);
        let mut frame = vec![0u8; FRAME_BYTES];
        for _ in 0..5 {
            sim.step(fastrlap_sim::CarInput {
                drive: fastrlap_sim::Drive::Speed(1.5),
                steering: 0.2,
            });
        }
        sim.render(&mut frame);
        frames.push((frame, *sim.reading()));
    }
    assert_eq!(frames[0].0, frames[1].0);
    assert_eq!(
        frames[0].1, frames[1].1,
        "sensor readings are deterministic too"
    );
}

#[test]
fn a_near_wall_fills_the_centre_with_its_colour() {
    let red = [200u8, 40, 40];
    let wall = format!(
        "[[walls]]\nclosed = false\nheight = 0.5\ncolor = [{}, {}, {}]\npoints = [[0.4, -3.0], [0.4, 3.0]]\n",
        red[0], red[1], red[2]
    );
    let world = World::new(track(&wall));
    let frame = render(&world, [0.0, 0.0, 0.0], 1);
    let (c, h) = (FRAME_SIZE / 2, horizon_row());
    let centre = mean_rgb(&frame, h - 20..h + 20, c - 20..c + 20);
    assert!(
        hue_match(centre, red) > 0.99,
        "centre {centre:?} is not the wall's colour {red:?}"
    );
    // The same view without the wall shows no red there.
    let open = render(&World::new(track("")), [0.0, 0.0, 0.0], 1);
    let centre_open = mean_rgb(&open, h - 20..h + 20, c - 20..c + 20);
    assert!(hue_match(centre_open, red) < 0.9, "{centre_open:?}");
}

#[test]
fn the_ground_colour_changes_where_a_surface_lies() {
    let green = [40u8, 160, 40];
    let grass = format!(
        "[[surfaces]]\nname = \"grass\"\nfriction = 0.6\ndrag = 1.8\ncolor = [{}, {}, {}]\npoints = [[1.5, -10.0], [3.0, -10.0], [3.0, 10.0], [1.5, 10.0]]\n",
        green[0], green[1], green[2]
    );
    let world = World::new(track(&grass));
    let frame = render(&world, [0.0, 0.0, 0.0], 1);
    let cols = 40..88;
    // The camera sits 0.12 m ahead of the car's centre.
    let on_grass = ground_row(2.2 - 0.12);
    let near = ground_row(0.6 - 0.12);
    let grass_px = mean_rgb(&frame, on_grass..on_grass + 1, cols.clone());
    let ground_px = mean_rgb(&frame, near..near + 3, cols);
    assert!(
        hue_match(grass_px, green) > 0.97,
        "grass row {on_grass}: {grass_px:?}"
    );
    assert!(
        hue_match(ground_px, [110, 110, 110]) > 0.99,
        "ground row {near}: {ground_px:?}"
    );
}

#[test]
fn obstacles_are_seen() {
    let pillar =
        "[[obstacles]]\ncenter = [2.0, 0.0]\nradius = 0.3\nheight = 1.0\ncolor = [30, 30, 200]\n";
    let world = World::new(track(pillar));
    let frame = render(&world, [0.0, 0.0, 0.0], 1);
    let (c, h) = (FRAME_SIZE / 2, horizon_row());
    let centre = mean_rgb(&frame, h - 20..h - 2, c - 3..c + 3);
    assert!(hue_match(centre, [30, 30, 200]) > 0.98, "{centre:?}");
}
