//! `fastrlap bench link`: bytes per second one car puts on its steps key, from real
//! features (the simulator's camera through the encoder), batched and encoded exactly as
//! the uplink sends them.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Result;
use clap::Args;
use fastrlap_core::launch::CarArgs;
use fastrlap_core::messages::PROPRIO_DIM;
use fastrlap_inference::Runtime;
use fastrlap_link::wire::{self, Kind, StepBatch, WireStep};
use fastrlap_practice::frames::FrameStack;
use fastrlap_sim::{DriverKind, FRAME_BYTES, Scene, ScriptedDriver, Sim};
use serde::Serialize;

#[derive(Args)]
pub struct LinkBenchArgs {
    /// Track the demo driver drives on while the camera records.
    #[arg(long, default_value = "tracks/indoor-c.toml")]
    track: PathBuf,
    /// Control steps to encode.
    #[arg(long, default_value_t = 600)]
    steps: u64,
    #[command(flatten)]
    target: CarArgs,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct LinkBench {
    track: String,
    steps: u64,
    batch_steps: usize,
    rate_hz: f64,
    bytes_per_step_plain: f64,
    bytes_per_step_lz4: f64,
    bytes_per_s_plain: f64,
    bytes_per_s_lz4: f64,
    /// What the config sends (`[uplink] compress`).
    bytes_per_s: f64,
    zero_features: f64,
}

pub fn run(args: LinkBenchArgs) -> Result<()> {
    let config = args.target.load()?;
    let car = config.car(&args.target.car)?.clone();
    let track = crate::load_track(&args.track)?;
    let name = track.name.clone();
    let params = crate::load_sim_params(None)?;
    let scene = Arc::new(Scene::new(track, &params.camera));
    let runtime = Runtime::init(&config)?;
    let mut encoder = runtime.encoder(&config.resolve(&config.encoder.model))?;
    let mut sim = Sim::new(scene.clone(), params.clone(), 0);
    let mut driver = ScriptedDriver::new(
        DriverKind::Demo,
        &scene.world,
        &params.car,
        f64::from(car.max_speed),
    );
    let mut stack = FrameStack::default();
    let mut frame = vec![0u8; FRAME_BYTES];
    let batch_steps = config.uplink.batch_steps;
    let (mut plain, mut lz4, mut zeros, mut values) = (0usize, 0usize, 0usize, 0usize);
    let mut batch = Vec::with_capacity(batch_steps);
    for n in 0..args.steps {
        sim.render(&mut frame);
        stack.push(
            &frame,
            fastrlap_core::messages::Stamp {
                seq: n,
                capture_ns: 0,
                instance: 0,
            },
        );
        stack.write_input(encoder.input_mut());
        let features = encoder.run()?.to_vec();
        zeros += features.iter().filter(|&&v| v == 0.0).count();
        values += features.len();
        let t_ns = (sim.time() * 1e9) as u64;
        batch.push(WireStep {
            step: n,
            episode: 0,
            frame_seq: n,
            capture_ns: t_ns,
            sensor_time_ns: t_ns,
            actor_version: 1,
            features,
            proprio: vec![0.25; PROPRIO_DIM],
            action: [0.1, -0.2],
            reward: 0.5,
            flags: 0,
            checkpoint: 1,
        });
        if batch.len() == batch_steps || n + 1 == args.steps {
            let b = StepBatch {
                car: args.target.car.clone(),
                lost_before: 0,
                steps: std::mem::take(&mut batch),
            };
            plain += wire::encode(Kind::Steps, &b, false).len();
            lz4 += wire::encode(Kind::Steps, &b, true).len();
        }
        let input = driver.command(&scene.world, sim.car(), sim.car_params());
        sim.step(input);
    }
    let rate = config.sensors.rate_hz;
    let per_step = |bytes: usize| bytes as f64 / args.steps as f64;
    let report = LinkBench {
        track: name,
        steps: args.steps,
        batch_steps,
        rate_hz: rate,
        bytes_per_step_plain: per_step(plain),
        bytes_per_step_lz4: per_step(lz4),
        bytes_per_s_plain: per_step(plain) * rate,
        bytes_per_s_lz4: per_step(lz4) * rate,
        bytes_per_s: per_step(if config.uplink.compress { lz4 } else { plain }) * rate,
        zero_features: zeros as f64 / values.max(1) as f64,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "steps key at {:.0} Hz, {} steps a batch ({} steps on {}): {:.1} kB/s as sent ({:.1} kB/s LZ4, {:.1} kB/s plain; {:.0} / {:.0} bytes a step); {:.0}% of features are 0",
            report.rate_hz,
            report.batch_steps,
            report.steps,
            report.track,
            report.bytes_per_s / 1e3,
            report.bytes_per_s_lz4 / 1e3,
            report.bytes_per_s_plain / 1e3,
            report.bytes_per_step_lz4,
            report.bytes_per_step_plain,
            100.0 * report.zero_features
        );
    }
    Ok(())
}
