//! `fastrlap-trainer`: the workstation side (see the library).

use std::time::Instant;

use anyhow::Result;
use candle_core::Device;
use clap::{Parser, Subcommand};
use fastrlap_core::messages::{FEATURE_DIM, PROPRIO_DIM};
use fastrlap_trainer::agent::{Agent, AgentConfig, Batch};
use rand::{RngExt, SeedableRng};
use serde::Serialize;

// Training allocates and frees large temporaries every step; the system allocator hands
// them back to the kernel each time, and the page faults cost a fifth of an update.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "fastrlap-trainer",
    version,
    about = "Trains the car's actor with RLPD (candle) and exports it as ONNX"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Updates per second at the release's configuration (batch 512, UTD 8, 10 critics) on
    /// random data, with where an update's time goes.
    Bench {
        /// Seconds to measure (after a warm-up).
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Serialize)]
struct BenchReport {
    critic_updates_per_s: f64,
    actor_updates_per_s: f64,
    updates: u64,
    seconds: f64,
    threads: usize,
    parameters_actor: usize,
    parameters_critic: usize,
}

fn random_batch(n: usize, rng: &mut impl rand::Rng) -> Batch {
    let mut v = |len: usize, scale: f32| {
        (0..len)
            .map(|_| rng.random::<f32>() * scale)
            .collect::<Vec<_>>()
    };
    Batch {
        features: v(n * FEATURE_DIM, 2.0),
        proprio: v(n * PROPRIO_DIM, 1.0),
        actions: v(n * 2, 1.0),
        rewards: v(n, 1.0),
        next_features: v(n * FEATURE_DIM, 2.0),
        next_proprio: v(n * PROPRIO_DIM, 1.0),
        masks: vec![1.0; n],
    }
}

fn bench(seconds: f64, json: bool) -> Result<()> {
    let device = Device::Cpu;
    let config = AgentConfig::default();
    let mut agent = Agent::new(config.clone(), 0, &device)?;
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1);
    let batches: Vec<Batch> = (0..4)
        .map(|_| random_batch(config.batch_size, &mut rng))
        .collect();
    for b in &batches {
        agent.update(b)?;
    }
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        agent.update(&batches[n as usize % batches.len()])?;
        n += 1;
    }
    let secs = start.elapsed().as_secs_f64();
    let report = BenchReport {
        critic_updates_per_s: (n * config.utd as u64) as f64 / secs,
        actor_updates_per_s: n as f64 / secs,
        updates: n,
        seconds: secs,
        threads: std::thread::available_parallelism().map_or(1, |p| p.get()),
        parameters_actor: agent.actor.params.count(),
        parameters_critic: agent.critic.params.count(),
    };
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "RLPD (batch {}, UTD {}, {} critics) on {} threads: {:.1} actor updates/s, {:.1} critic updates/s",
            config.batch_size,
            config.utd,
            fastrlap_trainer::nets::ENSEMBLE,
            report.threads,
            report.actor_updates_per_s,
            report.critic_updates_per_s
        );
    }
    Ok(())
}

fn main() {
    fastrlap_trainer::single_threaded_elementwise();
    fastrlap_core::logging::init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Bench { seconds, json } => bench(seconds, json),
    };
    fastrlap_core::logging::exit_on_error("fastrlap-trainer", result);
}
