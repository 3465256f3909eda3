//! The car's physics as a person would check it on a real car: at rest it stays put, it
//! holds a speed, grip caps cornering, drag slows it, walls stop it with a jolt, and laps
//! count only forwards.

use std::sync::Arc;

use fastrlap_sim::car::{CarInput, CarParams, CarState, Drive, GRAVITY};
use fastrlap_sim::geometry::Vec2;
use fastrlap_sim::route::LapCounter;
use fastrlap_sim::world::World;
use fastrlap_sim::{Car, Scene, ScriptedDriver, Sim, SimParams, Track};

const DT: f64 = 1.0 / 200.0;

/// A large open field with the given ground, an optional wall across x = `wall_x` and an
/// optional cylinder.
fn field(friction: f64, drag: f64, extra: &str) -> Track {
    let text = format!(
        r#"format = 1
name = "field"
[ground]
color = [120, 120, 120]
friction = {friction}
drag = {drag}
[start]
pose = [0.0, 0.0, 0.0]
[route]
width = 2.0
points = [[0.0, 0.0], [40.0, 0.0], [40.0, 40.0], [0.0, 40.0]]
{extra}
"#
    );
    Track::parse(&text, "field.toml").expect("valid test track")
}

fn wall_at(x: f64) -> String {
    format!(
        "[[walls]]\nclosed = false\nheight = 0.5\ncolor = [200, 30, 30]\npoints = [[{x}, -5.0], [{x}, 5.0]]\n"
    )
}

fn drive(speed: f64, steering: f64) -> CarInput {
    CarInput {
        drive: Drive::Speed(speed),
        steering,
    }
}

fn car_at_rest() -> Car {
    Car::new(CarParams::default(), CarState::at_rest(0.0, 0.0, 0.0))
}

#[test]
fn at_rest_the_car_stays_put() {
    let world = World::new(field(0.9, 0.15, ""));
    let mut car = car_at_rest();
    for _ in 0..2000 {
        let out = car.step(&world, CarInput::STOP, DT);
        assert_eq!(out.accel, Vec2::zeros());
    }
    assert_eq!(car.state.position, Vec2::zeros());
    assert_eq!(car.state.yaw, 0.0);
    assert_eq!(car.state.speed(), 0.0);
}

#[test]
fn a_constant_speed_target_is_reached_and_held() {
    let world = World::new(field(0.9, 0.15, ""));
    for target in [1.0, 2.0, 3.5] {
        let mut car = car_at_rest();
        for i in 0..1600 {
            car.step(&world, drive(target, 0.0), DT);
            let t = (i + 1) as f64 * DT;
            if t >= 2.0 {
                let v = car.state.body_velocity().x;
                assert!(
                    (v - target).abs() <= 0.05 * target,
                    "at {t:.2} s speed {v:.3} is not within 5% of {target}"
                );
            }
        }
        assert!(car.state.position.y.abs() < 1e-9, "drove straight");
    }
}

#[test]
fn reverse_drives_backwards() {
    let world = World::new(field(0.9, 0.15, ""));
    let mut car = car_at_rest();
    for _ in 0..400 {
        car.step(&world, drive(-1.0, 0.3), DT);
    }
    assert!(car.state.body_velocity().x < -0.9);
    assert!(car.state.position.x < -1.0);
}

/// Drives a steady circle at `speed` with `steering`; returns (max lateral acceleration,
/// path radius from speed and yaw rate at the end, front tyres' slip angle at the end).
fn circle(friction: f64, speed: f64, steering: f64) -> (f64, f64, f64) {
    let world = World::new(field(friction, 0.0, ""));
    let mut car = car_at_rest();
    // Reach speed on the straight first, then turn in.
    for _ in 0..600 {
        car.step(&world, drive(speed, 0.0), DT);
    }
    let mut max_lat: f64 = 0.0;
    for _ in 0..1200 {
        let out = car.step(&world, drive(speed, steering), DT);
        max_lat = max_lat.max(out.accel.y.abs());
    }
    let s = car.state;
    let v = s.body_velocity();
    let (sd, cd) = s.steering.sin_cos();
    let vy_front = v.y + car.params.cg_to_front * s.yaw_rate;
    let (along, across) = (cd * v.x + sd * vy_front, -sd * v.x + cd * vy_front);
    let radius = s.speed() / s.yaw_rate.abs();
    (max_lat, radius, across.abs().atan2(along.abs()))
}

#[test]
fn grip_caps_cornering_and_ice_slides() {
    let p = CarParams::default();
    let (speed, steering) = (2.5_f64, 0.3_f64);
    let kinematic_radius = p.wheelbase / steering.tan();
    // This corner needs about 0.6 g.
    assert!(speed * speed / kinematic_radius > 0.55 * GRAVITY);

    let (lat_grip, radius_grip, slip_grip) = circle(0.9, speed, steering);
    let (lat_ice, radius_ice, slip_ice) = circle(0.25, speed, steering);

    assert!(
        lat_ice <= 0.25 * GRAVITY * 1.05,
        "lateral acceleration {lat_ice:.2} m/s^2 exceeds the 0.25 g friction allows"
    );
    assert!(
        lat_grip > 0.5 * GRAVITY,
        "grip holds the corner: {lat_grip:.2}"
    );
    assert!(
        radius_grip < 1.3 * kinematic_radius,
        "on grip the car follows its steering: radius {radius_grip:.2} vs {kinematic_radius:.2}"
    );
    assert!(
        radius_ice > 2.0 * radius_grip,
        "on ice it slides wide: radius {radius_ice:.2} vs {radius_grip:.2}"
    );
    assert!(
        slip_ice > 0.15 && slip_ice > 2.0 * slip_grip,
        "on ice the front tyres slide (under-steer): slip angle {slip_ice:.2} vs {slip_grip:.2} rad"
    );
}

#[test]
fn drag_slows_the_car_as_specified() {
    for drag in [0.0, 0.5, 2.0] {
        let world = World::new(field(0.9, drag, ""));
        let mut car = car_at_rest();
        car.state.velocity = Vec2::new(3.0, 0.0);
        car.state.wheel_speed = 3.0;
        // Rolling freely: the only deceleration is drag * speed.
        let out = car.step(
            &world,
            CarInput {
                drive: Drive::Coast,
                steering: 0.0,
            },
            DT,
        );
        let expected = -drag * 3.0;
        assert!(
            (out.accel.x - expected).abs() <= 0.02 * drag * 3.0 + 1e-9,
            "drag {drag}: deceleration {:.3}, expected {expected:.3}",
            out.accel.x
        );
        for _ in 1..200 {
            car.step(
                &world,
                CarInput {
                    drive: Drive::Coast,
                    steering: 0.0,
                },
                DT,
            );
        }
        let v = car.state.speed();
        let expected = 3.0 * (-drag * 1.0_f64).exp();
        assert!(
            (v - expected).abs() <= 0.03 * expected,
            "drag {drag}: speed after 1 s {v:.3}, expected {expected:.3}"
        );
    }
}

#[test]
fn drag_of_a_surface_applies_on_it() {
    let mud = "[[surfaces]]\nname = \"mud\"\nfriction = 0.35\ndrag = 2.5\ncolor = [75, 55, 35]\npoints = [[5.0, -5.0], [30.0, -5.0], [30.0, 5.0], [5.0, 5.0]]\n";
    let world = World::new(field(0.9, 0.1, mud));
    let mut car = car_at_rest();
    let mut top_before: f64 = 0.0;
    let mut in_mud = Vec::new();
    for _ in 0..3000 {
        car.step(&world, drive(3.0, 0.0), DT);
        let x = car.state.position.x;
        if x < 4.5 {
            top_before = top_before.max(car.state.speed());
        } else if x > 10.0 && x < 30.0 {
            in_mud.push(car.state.speed());
        }
    }
    let mud_speed = in_mud.iter().sum::<f64>() / in_mud.len() as f64;
    // Friction caps the push at 0.35 g; drag 2.5/s balances it near 1.4 m/s.
    let limit = 0.35 * GRAVITY / 2.5;
    assert!(
        top_before > 2.8,
        "full speed before the mud: {top_before:.2}"
    );
    assert!(
        mud_speed < limit * 1.05,
        "the mud holds the car back: {mud_speed:.2} m/s"
    );
}

fn ram(extra: &str, speed: f64) -> (Car, f64, f64, World) {
    let world = World::new(field(0.9, 0.15, extra));
    let mut car = car_at_rest();
    let mut max_accel: f64 = 0.0;
    let mut max_front: f64 = f64::MIN;
    for _ in 0..1000 {
        let out = car.step(&world, drive(speed, 0.0), DT);
        max_accel = max_accel.max(out.accel.norm());
        let front = car.corners().iter().map(|c| c.x).fold(f64::MIN, f64::max);
        max_front = max_front.max(front);
    }
    (car, max_accel, max_front, world)
}

#[test]
fn a_car_driven_into_a_wall_stops_at_it() {
    let wall_x = 3.0;
    let (car, max_accel, max_front, _) = ram(&wall_at(wall_x), 3.0);
    assert!(
        max_front <= wall_x + 1e-6,
        "the body passed the wall: front at {max_front}"
    );
    let front = car.corners().iter().map(|c| c.x).fold(f64::MIN, f64::max);
    assert!(
        front > wall_x - 0.05,
        "pinned at the wall: front at {front:.3}"
    );
    assert!(
        car.state.speed() < 0.2,
        "stopped: {:.2} m/s",
        car.state.speed()
    );
    assert!(
        max_accel > 20.0,
        "the impact shows as a spike: {max_accel:.1} m/s^2"
    );
}

#[test]
fn a_car_driven_into_an_obstacle_stops_at_it() {
    let pillar =
        "[[obstacles]]\ncenter = [3.0, 0.05]\nradius = 0.3\nheight = 1.0\ncolor = [30, 30, 30]\n";
    let (car, max_accel, _, world) = ram(pillar, 3.0);
    let o = &world.track.obstacles[0];
    for c in car.corners() {
        assert!(
            (c - o.center).norm() > o.radius - 1e-3,
            "corner inside the pillar"
        );
    }
    assert!(
        car.state.position.x < 3.0 - 0.3,
        "stopped in front of the pillar"
    );
    assert!(max_accel > 20.0, "spike: {max_accel:.1}");
}

#[test]
fn the_sim_reports_the_collision_and_the_imu_spike() {
    let params = SimParams::default();
    let scene = Arc::new(Scene::new(field(0.9, 0.15, &wall_at(4.0)), &params.camera));
    let mut sim = Sim::new(scene, params, 1);
    let mut peak: f64 = 0.0;
    let mut collided = false;
    for _ in 0..50 {
        let ev = sim.step(drive(3.0, 0.0));
        collided |= ev.collision;
        peak = peak.max(sim.reading().accel_peak_horizontal);
    }
    assert!(collided);
    assert_eq!(
        sim.collisions(),
        1,
        "one collision, however long it stays pinned"
    );
    assert!(peak > 20.0, "IMU peak {peak:.1}");
}

#[test]
fn driving_a_lap_backwards_adds_no_laps() {
    let track = Track::load(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tracks/indoor-c.toml"
    ))
    .expect("shipped track");
    // The same course with the route reversed: the demo driver then goes round backwards.
    let mut reversed = track.clone();
    reversed.route.reverse();
    reversed.route.rotate_right(1);
    reversed.start[2] += std::f64::consts::PI;
    let params = SimParams::default();
    let scene = Arc::new(Scene::new(reversed, &params.camera));
    let forward = World::new(track);
    let mut counter = LapCounter::new(&forward.route, Vec2::new(0.0, 0.0));
    let mut driver = ScriptedDriver::demo(&scene.world, &params.car);
    let mut sim = Sim::new(scene.clone(), params, 0);
    while sim.lap_times().is_empty() {
        assert!(sim.time() < 120.0, "the reversed demo lap did not finish");
        let input = driver.command(&scene.world, sim.car(), sim.car_params());
        sim.step(input);
        counter.update(&forward.route, sim.car().position, sim.time());
    }
    assert!(
        counter.lap_times.is_empty(),
        "a backwards lap counted forwards"
    );
    let len = forward.route.length();
    assert!(
        (counter.progress + len).abs() < 1.0,
        "progress {:.1} after a backwards lap of {len:.1} m",
        counter.progress
    );
}
