//! `fastrlap-trainer bench`: updates per second at the release's configuration on random
//! data, beside the matrix arithmetic an update needs and the rate this machine multiplies
//! matrices at, so that the distance to the hardware's limit is in plain sight.

use std::time::Instant;

use anyhow::{Context, Result};
use rand::{Rng, RngExt, SeedableRng};
use serde::Serialize;

use crate::agent::{Agent, AgentConfig, Batch};
use crate::engine;
use crate::engine::params::{self, ENSEMBLE};
use fastrlap_onnx::arch::{ACTOR, CRITIC_HEAD, Layer, PROJECTED, PROJECTIONS};
use fastrlap_onnx::nets::{ACTIONS, FEATURES, HIDDEN, PROPRIO};

/// Training threads unless told otherwise: one per core, at most one per critic head (the
/// unit of parallel work).
pub fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map_or(1, |p| p.get())
        .min(ENSEMBLE)
}

/// What `bench` measured.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub critic_updates_per_s: f64,
    pub actor_updates_per_s: f64,
    pub updates: u64,
    pub seconds: f64,
    pub threads: usize,
    /// The copy of the element-wise kernels that ran (`FASTRLAP_KERNELS` picks one).
    pub kernels: &'static str,
    pub parameters_actor: usize,
    pub parameters_critic: usize,
    /// Matrix FLOPs of one full update (utd critic steps, actor and temperature).
    pub flops_per_update: f64,
    /// The update's matrix FLOPs per second, as achieved.
    pub achieved_gflops: f64,
    /// This machine's rate on 256 x 256 x 256 products, one per thread at once.
    pub gemm_peak_gflops: f64,
    /// Its rate on the update's typical product (a minibatch of 64 through a 256 x 256
    /// layer), one per thread at once.
    pub gemm_update_shape_gflops: f64,
    /// achieved / peak.
    pub fraction_of_peak: f64,
}

/// A batch of uniform random transitions.
pub fn random_batch(n: usize, rng: &mut impl Rng) -> Batch {
    let mut v = |len: usize, scale: f32| {
        (0..len)
            .map(|_| rng.random::<f32>() * scale)
            .collect::<Vec<_>>()
    };
    Batch {
        features: v(n * FEATURES, 2.0),
        proprio: v(n * PROPRIO, 1.0),
        actions: v(n * ACTIONS, 1.0),
        rewards: v(n, 1.0),
        next_features: v(n * FEATURES, 2.0),
        next_proprio: v(n * PROPRIO, 1.0),
        masks: vec![1.0; n],
    }
}

/// The thread pool a bench trains on.
pub(crate) fn pool(threads: usize) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("cannot start the training threads")
}

/// Calls `step` with 0, 1, 2, ... until `seconds` have passed (at least once): how many
/// calls, and the seconds they took.
pub(crate) fn repeat_for(
    seconds: f64,
    mut step: impl FnMut(usize) -> Result<()>,
) -> Result<(u64, f64)> {
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        step(n as usize)?;
        n += 1;
    }
    Ok((n, start.elapsed().as_secs_f64()))
}

/// Runs the bench on `threads` threads for `seconds` (after a warm-up).
pub fn run(seconds: f64, threads: usize) -> Result<BenchReport> {
    pool(threads)?.install(|| {
        let config = AgentConfig::default();
        let mut agent = Agent::new(config.clone(), 0);
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1);
        let batches: Vec<Batch> = (0..4)
            .map(|_| random_batch(config.batch_size, &mut rng))
            .collect();
        for b in &batches {
            agent.update(b)?;
        }
        let (n, secs) = repeat_for(seconds, |i| {
            agent.update(&batches[i % batches.len()]).map(drop)
        })?;
        let flops = update_flops(&config);
        let achieved = flops * n as f64 / secs / 1e9;
        let rate_seconds = (seconds / 10.0).clamp(0.5, 3.0);
        let peak = engine::gemm_rate(256, 256, 256, rate_seconds);
        let shaped = engine::gemm_rate(64, HIDDEN, HIDDEN, rate_seconds);
        Ok(BenchReport {
            critic_updates_per_s: (n * config.utd as u64) as f64 / secs,
            actor_updates_per_s: n as f64 / secs,
            updates: n,
            seconds: secs,
            threads,
            kernels: agent.kernels().isa().name(),
            parameters_actor: params::actor::LEN,
            parameters_critic: params::critic::LEN,
            flops_per_update: flops,
            achieved_gflops: achieved,
            gemm_peak_gflops: peak,
            gemm_update_shape_gflops: shaped,
            fraction_of_peak: achieved / peak,
        })
    })
}

impl BenchReport {
    /// The report as lines of text.
    pub fn text(&self) -> String {
        let c = AgentConfig::default();
        format!(
            "RLPD (batch {}, UTD {}, {ENSEMBLE} critics) on {} threads, {} kernels: {:.1} actor \
             updates/s, {:.1} critic updates/s\n\
             one update: {:.2} GFLOP of matrix products; achieved {:.1} GFLOP/s\n\
             this machine on {} threads: {:.1} GFLOP/s on 256x256x256 products, {:.1} on the \
             update's 64x256x256; the update runs at {:.0}% of the former",
            c.batch_size,
            c.utd,
            self.threads,
            self.kernels,
            self.actor_updates_per_s,
            self.critic_updates_per_s,
            self.flops_per_update / 1e9,
            self.achieved_gflops,
            self.threads,
            self.gemm_peak_gflops,
            self.gemm_update_shape_gflops,
            100.0 * self.fraction_of_peak,
        )
    }
}

/// Matrix multiply-adds (as FLOPs, 2 per multiply-add) of one full update: `utd` critic
/// steps of `rows` rows (the actor at s', the target's projection and the two drawn target
/// heads, every head forward and backward with the projection's weight gradients), then
/// the actor step (actor forward and backward, every head forward and backward to the
/// action).
pub fn update_flops(config: &AgentConfig) -> f64 {
    let rows = (config.batch_size / config.utd.max(1)) as f64;
    let mm = |k: usize, n: usize| 2.0 * rows * k as f64 * n as f64;
    let forward = |layers: &[Layer]| layers.iter().map(|l| mm(l.inputs, l.outputs)).sum::<f64>();
    let projection = forward(&PROJECTIONS);
    let actor_mlp = forward(&ACTOR);
    let head = forward(&CRITIC_HEAD);
    // Backward: the weight gradient of each layer (as many as its forward), and the input
    // gradient where needed: a head's to the projections (its critic step) or to the action
    // (the actor step), the actor's to its projections.
    let (first, rest) = (&CRITIC_HEAD[0], &CRITIC_HEAD[1..]);
    let head_backward = head + forward(rest) + mm(first.outputs, PROJECTED);
    let head_to_action = forward(rest) + mm(first.outputs, ACTIONS);
    let actor_backward = actor_mlp + forward(&ACTOR) + projection;
    let e = ENSEMBLE as f64;
    let critic_step = (projection + actor_mlp)
        + projection
        + 2.0 * head
        + projection
        + e * (head + head_backward)
        + projection;
    let actor_step =
        projection + actor_mlp + projection + e * (head + head_to_action) + actor_backward;
    config.utd.max(1) as f64 * critic_step + actor_step
}
