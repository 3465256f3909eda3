//! `fastrlap bench actor-swap`: the controller's memory as new actors replace the old. The
//! controller gives each actor the trainer sends (one every few seconds while practising)
//! an ONNX Runtime session of its own, drops the one before and gives the freed memory back
//! to the kernel; this does the same in a loop, far faster than practice would, and samples
//! the process's anonymous pages (its heap) as it goes, so that memory a session leaves
//! behind shows in a minute, not in hours of soak.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_core::launch::CarArgs;
use fastrlap_inference::Runtime;
use fastrlap_onnx::nets::{ActorWeights, ModelInfo};
use serde::Serialize;

use crate::resident;

/// Swaps sampled apart; the first tenth of the swaps is the warm-up.
const SAMPLE_EVERY: usize = 10;

#[derive(Args)]
pub struct ActorSwapArgs {
    #[command(flatten)]
    target: CarArgs,
    /// The actor to load again and again [default: a seeded random actor, written to a
    /// temporary file].
    #[arg(long)]
    actor: Option<PathBuf>,
    /// Actors loaded in turn, each replacing the one before (1,800: an hour of practice at
    /// one actor every 2 s).
    #[arg(long, default_value_t = 1800)]
    swaps: usize,
    /// Keep the freed memory in the allocator after each swap, as the controller did before
    /// it gave it back: to see what the allocator alone holds on to.
    #[arg(long)]
    keep_freed: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct ActorSwapBench {
    actor: String,
    library: String,
    /// Freed memory given back to the kernel after each swap, as the controller does.
    released: bool,
    providers: String,
    swaps: usize,
    /// Anonymous resident memory once the first actor is loaded, after the warm-up (the first
    /// tenth of the swaps), at its highest and at the end, MiB.
    anon_mib_first: f64,
    anon_mib_warm: f64,
    anon_mib_max: f64,
    anon_mib_last: f64,
    /// Trend of the anonymous memory after the warm-up (Theil-Sen, as the soak judges
    /// growth), KiB per 1,000 swaps.
    anon_trend_kib_per_1000: f64,
    load_ms_median: f64,
}

pub fn run(args: ActorSwapArgs) -> Result<()> {
    if args.swaps < 100 {
        bail!("--swaps must be at least 100, got {}", args.swaps);
    }
    let config = args.target.load()?;
    let runtime = Runtime::init(&config)?;
    let random;
    let path = match &args.actor {
        Some(p) => p.clone(),
        None => {
            random = tempfile::Builder::new().suffix(".onnx").tempfile()?;
            let info = ModelInfo {
                version: 1,
                description: "fastrlap actor, seeded random weights (seed 0), not trained".into(),
            };
            std::fs::write(random.path(), ActorWeights::random(0).to_onnx(&info))
                .with_context(|| format!("cannot write {}", random.path().display()))?;
            random.path().to_path_buf()
        }
    };
    let anon_mib = || -> Result<f64> {
        let (memory, _) = resident::sample(std::process::id())
            .context("cannot read this process's memory from /proc/self/status")?;
        Ok(memory.anon_kib as f64 / 1024.0)
    };
    let mut actor = runtime.actor(&path)?;
    let first = anon_mib()?;
    let mut samples: Vec<(f64, f64)> = Vec::new();
    let mut load_ms = Vec::with_capacity(args.swaps);
    for swap in 1..=args.swaps {
        let t = Instant::now();
        // The new session is made before the old one is dropped, as in the controller.
        actor = runtime.actor(&path)?;
        if !args.keep_freed {
            fastrlap_core::realtime::release_freed_memory();
        }
        load_ms.push(t.elapsed().as_secs_f64() * 1e3);
        if swap % SAMPLE_EVERY == 0 {
            samples.push((swap as f64, anon_mib()?));
        }
    }
    drop(actor);
    let warm = samples.len() / 10;
    let after = &samples[warm..];
    load_ms.sort_by(f64::total_cmp);
    let report = ActorSwapBench {
        actor: path.display().to_string(),
        library: fastrlap_inference::library_path(&config.onnxruntime, &config)?
            .display()
            .to_string(),
        providers: format!("{:?}", config.onnxruntime.execution_providers),
        released: !args.keep_freed,
        swaps: args.swaps,
        anon_mib_first: first,
        anon_mib_warm: after[0].1,
        anon_mib_max: samples.iter().map(|s| s.1).fold(first, f64::max),
        anon_mib_last: samples[samples.len() - 1].1,
        anon_trend_kib_per_1000: resident::theil_sen(after) * 1024.0 * 1000.0,
        load_ms_median: crate::bench::quantile(&load_ms, 0.5).unwrap_or(f64::NAN),
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "actor swapped {} times ({}, providers {}, freed memory {}): heap {:.1} MiB after the first, {:.1} after the warm-up, max {:.1}, last {:.1}; trend {:+.0} KiB per 1,000 swaps; {:.1} ms a load (median)",
            report.swaps,
            report.library,
            report.providers,
            if report.released {
                "given back"
            } else {
                "kept"
            },
            report.anon_mib_first,
            report.anon_mib_warm,
            report.anon_mib_max,
            report.anon_mib_last,
            report.anon_trend_kib_per_1000,
            report.load_ms_median
        );
    }
    Ok(())
}
