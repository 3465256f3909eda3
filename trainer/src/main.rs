//! `fastrlap-trainer`: the workstation side (see the library).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use fastrlap_core::config::Config;
use fastrlap_core::recording::Recording;
use fastrlap_inference::Runtime;
use fastrlap_practice::checkpoints::Checkpoints;
use fastrlap_practice::machine::Options;
use fastrlap_trainer::agent::AgentConfig;
use fastrlap_trainer::guidance::DemoGuidance;
use fastrlap_trainer::serve::{self, ServeOptions};
use fastrlap_trainer::{dataset, demo};

// Pre-training builds each batch's frames anew (75 MB a step); the system allocator hands
// them back to the kernel each time, and the page faults would cost a share of every step.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "fastrlap-trainer",
    version,
    about = "Trains the car's actor with RLPD and exports it as ONNX; offline, makes \
             the prior dataset and pre-trains the encoder on it"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// The update `bench` measures.
#[derive(Clone, Copy, clap::ValueEnum)]
enum BenchTarget {
    /// The online RLPD update.
    Rlpd,
    /// The encoder's goal-conditioned IQL pre-training.
    Pretrain,
}

#[derive(Subcommand)]
enum Command {
    /// Updates per second on random data: of RLPD at the release's configuration (batch
    /// 512, UTD 8, 10 critics), with the matrix FLOPs of an update and the rate this machine
    /// multiplies matrices at; or of the encoder's IQL pre-training at its defaults (batch
    /// 64, 128x128 frames). FASTRLAP_KERNELS=baseline|avx2|avx512 runs another copy of the
    /// element-wise kernels than the CPU's best.
    Bench {
        /// What to measure.
        #[arg(value_enum, default_value_t = BenchTarget::Rlpd)]
        target: BenchTarget,
        /// Seconds to measure (after a warm-up).
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
        /// Training threads [default: one per core, at most 10 (one per critic head)].
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Trains on the step records that cars send over zenoh and sends them signed actors
    /// every few seconds, until SIGINT/SIGTERM. Every step is stored before it is
    /// acknowledged; a restarted trainer resumes from its data folder.
    Serve(fastrlap_trainer::serve::ServeArgs),
    /// Pre-trains the conv encoder with goal-conditioned IQL on a prior dataset and exports
    /// it as OUT/encoder.onnx with its model card OUT/encoder.md. Checkpoints every
    /// --checkpoint-every steps into --work (with state.json, holding the losses, and
    /// losses.png); --resume continues from there.
    Pretrain(PretrainArgs),
    /// The prior dataset the encoder is pre-trained on.
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// Writes the trainer's keys, whichever are missing: the actor signing key (.key stays
    /// here, .pub goes to each car), a certificate authority and the trainer's certificate
    /// for mutual TLS with the cars. Prints the config lines that use them.
    Keygen(fastrlap_trainer::keys::KeygenArgs),
    /// Writes one car's bundle for mutual TLS: its certificate and key (common name: the
    /// car's name), the CA certificate and the actor public key. Prints the car's config
    /// lines.
    Enroll(fastrlap_trainer::keys::EnrollArgs),
}

#[derive(Args)]
struct PretrainArgs {
    /// Configuration file: its [controller] reward and collision threshold are the ones
    /// the encoder learns under [default: $FASTRLAP_CONFIG or config/fastrlap.toml].
    #[arg(long)]
    config: Option<PathBuf>,
    /// Dataset folder (`fastrlap-trainer dataset generate` or `fastrlap-import-recon`).
    #[arg(long)]
    data: PathBuf,
    /// Gradient steps in all (a resumed run continues up to this many; the shipped encoder
    /// took 6,000: about 6 minutes on two cores of an AMD EPYC Zen 5 with AVX-512, about 11
    /// on a Zen 3 without it, where the convolutions go through im2col).
    #[arg(long, default_value_t = 6_000)]
    steps: u64,
    /// Folder for encoder.onnx and encoder.md.
    #[arg(long, default_value = "models")]
    out: PathBuf,
    /// Folder for checkpoints, state.json (with the losses) and losses.png.
    #[arg(long, default_value = "var/pretrain")]
    work: PathBuf,
    #[arg(long, default_value_t = 500)]
    checkpoint_every: u64,
    /// Continue the run in --work.
    #[arg(long)]
    resume: bool,
    /// Transitions per gradient step.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Seed of the heads' initialisation and of the sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Version written into the model's metadata.
    #[arg(long, default_value_t = 2)]
    version: u64,
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Drives a slow differential-drive robot (at most 1.5 m/s, camera at 0.45 m) with a
    /// noisy goal-seeking explorer through procedurally generated worlds (corridors, yards
    /// with trees and buildings, grounds of different friction and drag), and writes one
    /// MCAP file per world (camera, state, pose, command, ground truth; opens in Foxglove)
    /// and dataset.json. The same seed gives the same dataset.
    Generate {
        /// Worlds, one drive each.
        #[arg(long, default_value_t = 40)]
        worlds: usize,
        /// Hours of driving in all (10 steps a second), split evenly over the worlds.
        #[arg(long, default_value_t = 1.0)]
        hours: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Folder to create (it must not hold a dataset already).
        #[arg(long)]
        out: PathBuf,
    },
}

fn pretrain(args: PretrainArgs) -> Result<()> {
    use fastrlap_trainer::pretrain::{self, PretrainConfig, PretrainOptions};
    if args.steps == 0 || args.batch == 0 || args.checkpoint_every == 0 {
        anyhow::bail!("--steps, --batch and --checkpoint-every must be positive");
    }
    let config = Config::load(args.config.as_deref())?;
    let opts = PretrainOptions {
        controller: config.controller.clone(),
        data: args.data,
        steps: args.steps,
        out: args.out,
        work: args.work,
        checkpoint_every: args.checkpoint_every,
        resume: args.resume,
        version: args.version,
        config: PretrainConfig {
            batch: args.batch,
            seed: args.seed,
            ..PretrainConfig::default()
        },
    };
    let mut bar = fastrlap_trainer::progress::Progress::new("pre-training", args.steps);
    let mut first = true;
    let state = pretrain::run(&opts, |s| {
        if first && s.step > pretrain::LOG_EVERY {
            bar.resume_at(s.step - pretrain::LOG_EVERY);
        }
        first = false;
        let l = s.losses.last().copied().unwrap_or_default();
        bar.set(
            s.step,
            &format!(
                "critic {:.3} value {:.3} actor {:.3} V {:.2}",
                l.critic, l.value, l.actor, l.mean_v
            ),
        );
    })?;
    tracing::info!(
        steps = state.step,
        wall_s = format!("{:.0}", state.wall_s),
        out = %opts.out.join("encoder.onnx").display(),
        "pre-training done"
    );
    Ok(())
}

fn generate_dataset(worlds: usize, hours: f64, seed: u64, out: PathBuf) -> Result<()> {
    let started = Instant::now();
    let m = dataset::generate(&dataset::GenerateOptions {
        worlds,
        hours,
        seed,
        out: out.clone(),
    })?;
    let collisions: u32 = m.drives.iter().map(|d| d.collisions).sum();
    tracing::info!(
        out = %out.display(),
        drives = m.drives.len(),
        steps = m.steps(),
        collisions,
        wall_s = format!("{:.0}", started.elapsed().as_secs_f64()),
        "dataset written"
    );
    Ok(())
}

fn serve(args: fastrlap_trainer::serve::ServeArgs) -> Result<()> {
    let config = Config::load(args.config.as_deref())?;
    let threads = args
        .threads
        .unwrap_or_else(fastrlap_trainer::bench::default_threads);
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .context("cannot start the training threads")?;
    tracing::info!(threads, "training threads");
    let mut cars = Vec::new();
    for name in &args.cars {
        cars.push(config.car(name)?.clone());
    }
    let demo = match &args.demo {
        Some(path) => {
            let checkpoints_path = args.checkpoints.clone().unwrap_or_else(|| {
                path.parent()
                    .map(Path::to_path_buf)
                    .unwrap_or_default()
                    .join("checkpoints.toml")
            });
            let checkpoints = Checkpoints::load(&checkpoints_path).with_context(|| {
                format!(
                    "the demo's checkpoints: run `fastrlap checkpoints --demo {} --out {}`",
                    path.display(),
                    checkpoints_path.display()
                )
            })?;
            let recording = Recording::read(path, Some(&args.cars[0]), true)?;
            let runtime = Runtime::init(&config)?;
            let mut encoder = runtime.encoder(&config.resolve(&config.encoder.model))?;
            let ticks =
                demo::ticks_from_recording(&recording, &mut encoder, args.state_based, &cars[0])?;
            let replay = demo::demo_replay(
                &ticks,
                &config.controller,
                &cars[0],
                checkpoints.points,
                Options {
                    pseudo_resets: !args.no_pseudo_resets,
                },
                args.seed,
            );
            tracing::info!(ticks = ticks.len(), transitions = replay.len(), demo = %path.display(), "demo buffer");
            Some(replay)
        }
        None => None,
    };
    let t = &config.trainer;
    let mut zenoh = config.resolve_zenoh(&t.zenoh);
    if !args.listen.is_empty() {
        zenoh.listen = args.listen;
    }
    serve::serve(ServeOptions {
        cars: args.cars,
        zenoh,
        data_dir: args.data.unwrap_or_else(|| config.resolve(&t.data_dir)),
        signing_key: args
            .signing_key
            .unwrap_or_else(|| config.resolve(&t.signing_key)),
        publish_every: Duration::from_secs_f64(t.publish_every_s),
        start_training: t.start_training,
        updates_per_step: args.updates_per_step,
        replay_capacity: args.replay_capacity.unwrap_or(t.replay_capacity),
        demo,
        agent: AgentConfig {
            action_range: config.controller.action_range,
            ..AgentConfig::default()
        },
        guidance: DemoGuidance::from_config(t),
        initial_actor: args.initial_actor,
        seed: args.seed,
    })
}

fn bench(target: BenchTarget, seconds: f64, json: bool, threads: Option<usize>) -> Result<()> {
    let threads = threads.unwrap_or_else(fastrlap_trainer::bench::default_threads);
    let (text, json_text) = match target {
        BenchTarget::Rlpd => {
            let report = fastrlap_trainer::bench::run(seconds, threads)?;
            (report.text(), serde_json::to_string(&report)?)
        }
        BenchTarget::Pretrain => {
            let report = fastrlap_trainer::pretrain::bench(seconds, threads)?;
            (report.text(), serde_json::to_string(&report)?)
        }
    };
    println!("{}", if json { json_text } else { text });
    Ok(())
}

fn main() {
    fastrlap_core::logging::init();
    let cli = Cli::parse();
    // A bad FASTRLAP_KERNELS is refused here, before an agent would fall back silently.
    let result = fastrlap_trainer::isa::Kernels::from_env().and_then(|_| match cli.command {
        Command::Bench {
            target,
            seconds,
            json,
            threads,
        } => bench(target, seconds, json, threads),
        Command::Serve(args) => serve(args),
        Command::Keygen(args) => fastrlap_trainer::keys::keygen(args),
        Command::Enroll(args) => fastrlap_trainer::keys::enroll(args),
        Command::Pretrain(args) => pretrain(args),
        Command::Dataset(DatasetCommand::Generate {
            worlds,
            hours,
            seed,
            out,
        }) => generate_dataset(worlds, hours, seed, out),
    });
    fastrlap_core::logging::exit_on_error("fastrlap-trainer", result);
}
