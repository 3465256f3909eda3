//! `fastrlap model`: writes the project's ONNX models.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use fastrlap_onnx::nets::{ActorWeights, EncoderWeights, ModelInfo};

#[derive(Subcommand)]
pub enum ModelCommand {
    /// The conv encoder with seeded random weights: where pre-training starts, and the
    /// baseline the pre-trained encoder is compared with.
    RandomEncoder(ModelArgs),
    /// An actor with seeded random weights (an untrained policy).
    RandomActor(ModelArgs),
    /// A hand-set actor that steers towards the goal at a moderate speed: no training,
    /// for checking the loop and for benchmarks.
    GoalSeekingActor {
        #[command(flatten)]
        common: ModelArgs,
        /// Throttle action (-1: slowest, 1: fastest).
        #[arg(long, default_value_t = -0.35, allow_hyphen_values = true)]
        throttle: f32,
        /// Steering action per unit of the goal's sideways component.
        #[arg(long, default_value_t = 3.0)]
        gain: f32,
    },
}

#[derive(Args)]
pub struct ModelArgs {
    /// Output file (.onnx).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Version written into the model.
    #[arg(long, default_value_t = 1)]
    version: u64,
}

fn write(args: &ModelArgs, bytes: Vec<u8>, what: &str) -> Result<()> {
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    std::fs::write(&args.out, &bytes)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    println!(
        "{}: {what}, version {}, {} bytes, sha256 {}",
        args.out.display(),
        args.version,
        bytes.len(),
        fastrlap_onnx::sha256_hex(&bytes)
    );
    Ok(())
}

pub fn run(cmd: ModelCommand) -> Result<()> {
    match cmd {
        ModelCommand::RandomEncoder(a) => {
            let info = ModelInfo {
                version: a.version,
                description: format!(
                    "fastrlap conv encoder, seeded random weights (seed {}), not trained",
                    a.seed
                ),
            };
            write(
                &a,
                EncoderWeights::random(a.seed).to_onnx(&info),
                "random encoder",
            )
        }
        ModelCommand::RandomActor(a) => {
            let info = ModelInfo {
                version: a.version,
                description: format!(
                    "fastrlap actor, seeded random weights (seed {}), not trained",
                    a.seed
                ),
            };
            write(
                &a,
                ActorWeights::random(a.seed).to_onnx(&info),
                "random actor",
            )
        }
        ModelCommand::GoalSeekingActor {
            common,
            throttle,
            gain,
        } => {
            let info = ModelInfo {
                version: common.version,
                description: format!(
                    "fastrlap scripted goal-seeking actor (throttle {throttle}, gain {gain})"
                ),
            };
            write(
                &common,
                ActorWeights::goal_seeking(throttle, gain).to_onnx(&info),
                "goal-seeking actor",
            )
        }
    }
}
