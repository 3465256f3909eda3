//! `fastrlap drive`: scripted laps in-process.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_sim::drivers::DEFAULT_MAX_SPEED;
use fastrlap_sim::{DriverKind, Scene, ScriptedDriver, Sim};
use serde::Serialize;

#[derive(Args)]
pub struct DriveArgs {
    /// Track file (format 1).
    #[arg(long)]
    track: PathBuf,
    /// Scripted driver: demo (slow, careful, about 1 m/s) or expert (privileged, fast).
    #[arg(long, value_parser = crate::parse_driver, default_value = "demo")]
    driver: DriverKind,
    /// Laps to drive.
    #[arg(long, default_value_t = 1)]
    laps: usize,
    /// Seed of the sensor noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The expert's top speed, m/s.
    #[arg(long, default_value_t = DEFAULT_MAX_SPEED)]
    max_speed: f64,
    /// Give up after this many simulated seconds per lap.
    #[arg(long, default_value_t = 300.0)]
    timeout_per_lap: f64,
    /// Simulator parameters (TOML; car, sensors, camera, rates); defaults if absent.
    #[arg(long)]
    sim_config: Option<PathBuf>,
    /// Write the driven path as CSV (t,x,y,yaw,speed) for `fastrlap map --trajectory`.
    #[arg(long)]
    trajectory: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct DriveReport {
    track: String,
    driver: &'static str,
    lap_times_s: Vec<f64>,
    collisions: u32,
    distance_m: f64,
    sim_time_s: f64,
}

pub fn run(args: DriveArgs) -> Result<()> {
    let track = crate::load_track(&args.track)?;
    let params = crate::load_sim_params(args.sim_config.as_deref())?;
    let name = track.name.clone();
    let scene = Arc::new(Scene::new(track, &params.camera));
    let mut driver = ScriptedDriver::new(args.driver, &scene.world, &params.car, args.max_speed);
    let mut sim = Sim::new(scene.clone(), params, args.seed);
    let mut path = match &args.trajectory {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?,
        )),
        None => None,
    };
    if let Some(w) = path.as_mut() {
        writeln!(w, "t,x,y,yaw,speed")?;
    }
    let limit = args.timeout_per_lap * args.laps as f64;
    let driver_name = match args.driver {
        DriverKind::Demo => "demo",
        DriverKind::Expert => "expert",
    };
    tracing::info!(track = %name, driver = driver_name, laps = args.laps, "driving");
    while sim.lap_times().len() < args.laps {
        if sim.time() > limit {
            bail!(
                "{driver_name} driver completed {} of {} laps in {limit:.0} simulated seconds",
                sim.lap_times().len(),
                args.laps
            );
        }
        let input = driver.command(&scene.world, sim.car(), sim.car_params());
        let events = sim.step(input);
        if let Some(lap) = events.lap {
            tracing::info!("lap {} completed in {lap:.2} s", sim.lap_times().len());
        }
        if events.collision {
            tracing::warn!("collision at {:.2} s", sim.time());
        }
        if let Some(w) = path.as_mut() {
            let s = sim.car();
            writeln!(
                w,
                "{:.2},{:.4},{:.4},{:.4},{:.3}",
                sim.time(),
                s.position.x,
                s.position.y,
                s.yaw,
                s.speed()
            )?;
        }
    }
    if let Some(mut w) = path {
        w.flush()?;
    }
    let report = DriveReport {
        track: name,
        driver: driver_name,
        lap_times_s: sim.lap_times().to_vec(),
        collisions: sim.collisions(),
        distance_m: sim.distance(),
        sim_time_s: sim.time(),
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        let laps: Vec<String> = report
            .lap_times_s
            .iter()
            .map(|t| format!("{t:.2}"))
            .collect();
        println!(
            "{} on {}: lap times {} s, {} collision(s), {:.1} m driven",
            report.driver,
            report.track,
            laps.join(", "),
            report.collisions,
            report.distance_m
        );
    }
    Ok(())
}
