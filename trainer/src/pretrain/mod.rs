//! Pre-training the conv encoder with goal-conditioned IQL (Kostrikov et al.) on a prior
//! dataset, as the paper does on RECON: goals are a 1:1 mix of random states of the same
//! drive and states from the drive's future, the reward is the online one (speed made good
//! toward the goal, minus the penalties), and the encoder learns through the critic's loss
//! only. Value and policy see its features with the gradient stopped.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use fastrlap_core::config::ControllerConfig;
use fastrlap_core::messages::VehicleState;
use fastrlap_onnx::nets::{
    ACTIONS, ENCODER_CHANNELS, EncoderWeights, IMAGE_SIZE, ModelInfo, PROPRIO,
};
use fastrlap_practice::control::{goal_in_car_frame, proprio, reward};
use rand::{Rng, RngExt, SeedableRng};
use rand_distr::{Distribution, Geometric};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use fastrlap_practice::START_ACTION;

use crate::dataset::{Drive, MODE_RECOVER, Manifest};
use crate::engine::params::{ACTOR_OUT, ENSEMBLE};

mod bench;
mod inputs;
mod learner;
#[cfg(test)]
mod oracle;
mod relabel;
pub use bench::{PretrainBenchReport, bench};
use inputs::*;
use learner::*;
use relabel::*;

/// Hyper-parameters of a pre-training run.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PretrainConfig {
    pub batch: usize,
    pub lr: f64,
    /// IQL's expectile for V (paper: 0.7).
    pub expectile: f64,
    /// IQL's inverse temperature of the advantage-weighted policy (paper: 3.0).
    pub temperature: f64,
    pub gamma: f64,
    /// Polyak rate of the target critic.
    pub tau: f64,
    /// Share of goals from the same drive's future (the rest: random states of the drive).
    pub future_goals: f64,
    /// Mean steps ahead of a future goal (geometric).
    pub future_mean_steps: f64,
    /// Seed of the random encoder training starts from.
    pub encoder_seed: u64,
    pub seed: u64,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig {
            batch: 64,
            lr: 3e-4,
            expectile: 0.7,
            temperature: 3.0,
            gamma: 0.99,
            tau: 0.005,
            future_goals: 0.5,
            future_mean_steps: 50.0,
            encoder_seed: 0,
            seed: 0,
        }
    }
}

/// What a run writes beside its checkpoint: enough to resume and to describe the model.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunState {
    pub format: u32,
    pub config: PretrainConfig,
    pub data: PathBuf,
    pub data_steps: u64,
    pub step: u64,
    pub wall_s: f64,
    /// Losses every `LOG_EVERY` steps (averaged over them).
    pub losses: Vec<Losses>,
}

/// Steps averaged into one logged loss point.
pub const LOG_EVERY: u64 = 50;

/// A pre-training run.
pub struct PretrainOptions {
    pub data: PathBuf,
    pub steps: u64,
    /// The encoder goes here as encoder.onnx, with encoder.md.
    pub out: PathBuf,
    /// Checkpoints, state.json (with the losses) and losses.png.
    pub work: PathBuf,
    pub checkpoint_every: u64,
    pub resume: bool,
    pub version: u64,
    pub config: PretrainConfig,
    /// The controller settings of the user's config (reward, collision threshold), as
    /// the car will practise with them.
    pub controller: ControllerConfig,
}

const CHECKPOINT: &str = "checkpoint.safetensors";
const STATE: &str = "state.json";

fn save(work: &Path, learner: &Learner, state: &RunState) -> Result<()> {
    std::fs::create_dir_all(work).with_context(|| format!("cannot create {}", work.display()))?;
    let tmp = work.join(format!("{CHECKPOINT}.partial"));
    crate::checkpoint::write_safetensors(&learner.tensors(), &tmp)?;
    let tmp_state = work.join(format!("{STATE}.partial"));
    std::fs::write(&tmp_state, serde_json::to_string_pretty(state)?)?;
    std::fs::rename(&tmp, work.join(CHECKPOINT))?;
    std::fs::rename(&tmp_state, work.join(STATE))?;
    loss_chart(state, &work.join("losses.png"))
}

/// The critic's and the value's losses against steps, on a log scale (they span decades;
/// the actor's AWR loss can be negative and is in state.json only).
pub fn loss_chart(state: &RunState, path: &Path) -> Result<()> {
    use fastrlap_plot::{Chart, Color, blue, green};
    type Series = (&'static str, fn(&Losses) -> f32, Color);
    let series: [Series; 2] = [
        ("critic (TD)", |l| l.critic, blue()),
        ("value (expectile)", |l| l.value, green()),
    ];
    let last = state.losses.last().map_or(1, |l| l.step).max(1) as f64;
    let log = |v: f32| f64::from(v.max(1e-4)).log10();
    let values: Vec<f64> = state
        .losses
        .iter()
        .flat_map(|l| series.iter().map(move |(_, f, _)| log(f(l))))
        .collect();
    let lo = values
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min)
        .min(-1.0)
        .floor();
    let hi = values
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max)
        .max(0.0)
        .ceil();
    let mut chart = Chart::new(
        "pre-training losses (log10)",
        "gradient steps",
        "log10 loss",
        (0.0, last),
        (lo, hi),
    )?;
    for (row, (name, f, color)) in series.iter().enumerate() {
        let pts: Vec<(f64, f64)> = state
            .losses
            .iter()
            .map(|l| (l.step as f64, log(f(l))))
            .collect();
        chart.line(&pts, *color, 2.0);
        chart.legend(row, name, *color);
    }
    chart.save(path)
}

/// Runs (or resumes) pre-training, writing checkpoints as it goes, then exports the encoder.
/// `on_step` sees each logged loss point (the progress bar).
pub fn run(opts: &PretrainOptions, mut on_step: impl FnMut(&RunState)) -> Result<RunState> {
    let manifest = crate::dataset::manifest(&opts.data)?;
    let mut state = if opts.resume {
        let path = opts.work.join(STATE);
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "--resume: cannot read {} (no run to resume there)",
                path.display()
            )
        })?;
        let s: RunState = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a pre-training state", path.display()))?;
        if s.data_steps != manifest.steps() {
            bail!(
                "--resume: the checkpoint was trained on {} steps of data, {} holds {}",
                s.data_steps,
                opts.data.display(),
                manifest.steps()
            );
        }
        s
    } else {
        if opts.work.join(STATE).exists() {
            bail!(
                "{} already holds a run; pass --resume to continue it or choose another --work",
                opts.work.display()
            );
        }
        RunState {
            format: 1,
            config: opts.config.clone(),
            data: opts.data.clone(),
            data_steps: manifest.steps(),
            step: 0,
            wall_s: 0.0,
            losses: Vec::new(),
        }
    };
    // Checked what it can before reading gigabytes of frames.
    let (manifest, drives) = crate::dataset::load(&opts.data)?;
    let mut learner = Learner::new(state.config.clone());
    if opts.resume {
        let path = opts.work.join(CHECKPOINT);
        crate::checkpoint::read_safetensors(&path, |get| learner.restore(get, state.step))?;
        tracing::info!(step = state.step, "resumed");
    }
    let inputs = inputs_for(&manifest, &drives, &opts.controller);
    let lengths: Vec<usize> = drives.iter().map(Drive::len).collect();
    let relabeller = Relabeller::new(
        &lengths,
        state.config.future_goals,
        state.config.future_mean_steps,
    )?;
    tracing::info!(
        drives = drives.len(),
        transitions = relabeller.transitions(),
        frames_mib = drives.iter().map(|d| d.frames.len()).sum::<usize>() >> 20,
        from = state.step,
        to = opts.steps,
        "pre-training"
    );
    let started = std::time::Instant::now();
    let wall_before = state.wall_s;
    let mut sum = Losses::default();
    let mut count = 0u64;
    while learner.step < opts.steps {
        // Per-step randomness, so a resumed run draws what the uninterrupted one would.
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(
            state.config.seed ^ learner.step.wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        let samples: Vec<Sample> = (0..state.config.batch)
            .map(|_| relabeller.sample(&mut rng))
            .collect();
        let batch = build_batch(&inputs, &samples);
        let l = learner.update(&batch, &mut rng)?;
        if !(l.critic.is_finite() && l.value.is_finite()) {
            bail!("step {}: the losses diverged ({l:?})", learner.step);
        }
        sum.critic += l.critic;
        sum.value += l.value;
        sum.actor += l.actor;
        sum.mean_v += l.mean_v;
        count += 1;
        if learner.step.is_multiple_of(LOG_EVERY) || learner.step == opts.steps {
            let k = count as f32;
            state.losses.push(Losses {
                step: learner.step,
                critic: sum.critic / k,
                value: sum.value / k,
                actor: sum.actor / k,
                mean_v: sum.mean_v / k,
            });
            sum = Losses::default();
            count = 0;
            state.step = learner.step;
            state.wall_s = wall_before + started.elapsed().as_secs_f64();
            on_step(&state);
        }
        if learner.step.is_multiple_of(opts.checkpoint_every) || learner.step == opts.steps {
            state.step = learner.step;
            state.wall_s = wall_before + started.elapsed().as_secs_f64();
            save(&opts.work, &learner, &state)?;
        }
    }
    state.step = learner.step;
    loss_chart(&state, &opts.work.join("losses.png"))?;
    export(opts, &learner, &state, &manifest)?;
    Ok(state)
}

/// Writes OUT/encoder.onnx and OUT/encoder.md (the model card).
fn export(
    opts: &PretrainOptions,
    learner: &Learner,
    state: &RunState,
    manifest: &Manifest,
) -> Result<()> {
    let weights = learner.encoder_weights();
    let description = format!(
        "fastrlap encoder, goal-conditioned IQL pre-training: {} steps of batch {} on {} \
         ({} drives, {} steps, source {}), seed {}",
        state.step,
        state.config.batch,
        opts.data.display(),
        manifest.drives.len(),
        manifest.steps(),
        manifest.source,
        state.config.seed
    );
    let bytes = weights.to_onnx(&ModelInfo {
        version: opts.version,
        description,
    });
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let path = opts.out.join("encoder.onnx");
    let tmp = opts.out.join("encoder.onnx.partial");
    std::fs::write(&tmp, &bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {}", path.display()))?;
    std::fs::write(
        opts.out.join("encoder.md"),
        model_card(&bytes, weights.parameters(), state, manifest, opts),
    )?;
    tracing::info!(model = %path.display(), "encoder exported");
    Ok(())
}

/// `n` with a comma between each group of three digits, as the model cards write counts.
fn thousands(n: usize) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

fn model_card(
    bytes: &[u8],
    weights: usize,
    state: &RunState,
    manifest: &Manifest,
    opts: &PretrainOptions,
) -> String {
    use sha2::Digest;
    let sha = sha2::Sha256::digest(bytes);
    let hex: String = sha.iter().map(|b| format!("{b:02x}")).collect();
    let c = &state.config;
    let first = state.losses.first().copied().unwrap_or_default();
    let last = state.losses.last().copied().unwrap_or_default();
    let collisions: u32 = manifest.drives.iter().map(|d| d.collisions).sum();
    format!(
        "# models/encoder.onnx\n\n\
    The frozen conv encoder the car runs (`fastrlap-encoder`).\n\n\
    - **What it is**: 4 x (Conv 3x3, stride 2, 32 filters, VALID padding, ReLU), flattened:\n  \
    frames `[N, 9, 128, 128]` float32 (the last three RGB frames, oldest first, divided by 255)\n  \
    -> features `[N, 1568]`. {weights} weights. ONNX IR 8, opset 17; metadata\n  \
    `fastrlap.kind = encoder`, `fastrlap.version = {version}`.\n\
    - **How it was made**: `fastrlap-trainer pretrain --data {data} --steps {steps}` \
    (goal-conditioned IQL: expectile {expectile}, inverse temperature {temperature}, gamma {gamma}, \
    batch {batch}, Adam lr {lr}, 10 critic heads, target critic tau {tau}; goals {future:.0}% from \
    the drive's future (geometric, mean {mean} steps), the rest random states of the same drive; \
    the online reward; the encoder trained through the critic's loss, starting from the random \
    encoder of seed {encoder_seed}; seed {seed}).\n\
    - **Data**: {drives} drives, {data_steps} steps at {rate} Hz ({hours:.1} h), source \
    `{source}`{gen}; vehicle `{vehicle}` (at most {max_speed} m/s, camera at {cam} m); \
    {collisions} collisions.\n\
    - **Training**: {steps} steps in {wall:.0} s of wall time. Losses (mean over {log_every} \
    steps) first -> last: critic {c0:.3} -> {c1:.3}, value {v0:.3} -> {v1:.3}, actor {a0:.3} -> \
    {a1:.3}; mean V {m0:.2} -> {m1:.2}.\n\
    - **SHA-256**: {hex}\n",
        version = opts.version,
        weights = thousands(weights),
        data = opts.data.display(),
        steps = state.step,
        expectile = c.expectile,
        temperature = c.temperature,
        gamma = c.gamma,
        batch = c.batch,
        lr = c.lr,
        tau = c.tau,
        future = 100.0 * c.future_goals,
        mean = c.future_mean_steps,
        encoder_seed = c.encoder_seed,
        seed = c.seed,
        drives = manifest.drives.len(),
        data_steps = manifest.steps(),
        rate = manifest.rate_hz,
        hours = manifest.steps() as f64 / manifest.rate_hz / 3600.0,
        source = manifest.source,
        gen = manifest
            .seed
            .map(|s| format!(
                " (`fastrlap-trainer dataset generate --worlds {} --hours {} --seed {s}`)",
                manifest.drives.len(),
                manifest.steps() as f64 / manifest.rate_hz / 3600.0
            ))
            .unwrap_or_default(),
        vehicle = manifest.vehicle.name,
        max_speed = manifest.vehicle.max_speed,
        cam = manifest.vehicle.camera_height,
        wall = state.wall_s,
        log_every = LOG_EVERY,
        c0 = first.critic,
        c1 = last.critic,
        v0 = first.value,
        v1 = last.value,
        a0 = first.actor,
        a1 = last.actor,
        m0 = first.mean_v,
        m1 = last.mean_v,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_are_grouped_in_threes() {
        assert_eq!(thousands(7), "7");
        assert_eq!(thousands(999), "999");
        assert_eq!(thousands(30_368), "30,368");
        assert_eq!(thousands(1_013_810), "1,013,810");
    }

    #[test]
    fn expectile_matches_a_hand_computation() {
        let u = [2.0f32, -1.0, 0.5, -3.0];
        let mean = |tau: f32| u.iter().map(|u| expectile(*u, tau).0).sum::<f32>() / 4.0;
        // tau 0.7: positives weigh 0.7, negatives 0.3.
        let want = (0.7 * 4.0 + 0.3 * 1.0 + 0.7 * 0.25 + 0.3 * 9.0) / 4.0;
        assert!((mean(0.7) - want).abs() < 1e-6, "{} vs {want}", mean(0.7));
        // tau 0.5 is half the mean squared error, its gradient the residual.
        assert!((mean(0.5) - 0.5 * (4.0 + 1.0 + 0.25 + 9.0) / 4.0).abs() < 1e-6);
        assert_eq!(expectile(-3.0, 0.5).1, -3.0);
        assert!((expectile(2.0, 0.7).1 - 2.8).abs() < 1e-6);
    }

    /// A run stopped after its checkpoint and resumed ends with the weights of a run that
    /// never stopped; the exported model loads as an encoder.
    #[test]
    fn a_resumed_run_ends_where_an_uninterrupted_one_does() {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        crate::dataset::generate(&crate::dataset::GenerateOptions {
            worlds: 2,
            hours: 20.0 / 3600.0,
            seed: 1,
            out: data.clone(),
        })
        .unwrap();
        let opts = |name: &str, steps: u64, resume: bool| PretrainOptions {
            data: data.clone(),
            steps,
            out: dir.path().join(name).join("models"),
            work: dir.path().join(name).join("work"),
            checkpoint_every: 2,
            resume,
            version: 2,
            config: PretrainConfig {
                batch: 4,
                ..PretrainConfig::default()
            },
            controller: fastrlap_core::config::ControllerConfig::default(),
        };
        let straight = run(&opts("straight", 4, false), |_| {}).unwrap();
        run(&opts("resumed", 2, false), |_| {}).unwrap();
        let again = run(&opts("resumed", 2, false), |_| {}).unwrap_err();
        assert!(format!("{again:#}").contains("--resume"), "{again:#}");
        let resumed = run(&opts("resumed", 4, true), |_| {}).unwrap();
        assert_eq!(resumed.step, 4);
        let model =
            |name: &str| std::fs::read(dir.path().join(name).join("models/encoder.onnx")).unwrap();
        assert_eq!(model("straight"), model("resumed"));
        // The resumed run keeps the first part's loss history.
        let steps: Vec<u64> = resumed.losses.iter().map(|l| l.step).collect();
        assert_eq!(steps, [2, 4]);
        assert_eq!(straight.losses.len(), 1);
        let card = std::fs::read_to_string(dir.path().join("straight/models/encoder.md")).unwrap();
        assert!(
            card.contains("4 steps") && card.contains("SHA-256"),
            "{card}"
        );
        assert!(dir.path().join("straight/work/losses.png").exists());
    }

    #[test]
    fn goals_are_half_future_half_random_and_stay_in_their_drive() {
        let lengths = [300, 50, 1000];
        let r = Relabeller::new(&lengths, 0.5, 20.0).unwrap();
        assert_eq!(r.transitions(), 299 + 49 + 999);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
        let n = 20_000;
        let (mut future, mut ahead, mut per_drive) = (0, 0usize, [0usize; 3]);
        for _ in 0..n {
            let s = r.sample(&mut rng);
            let len = lengths[s.drive];
            assert!(s.i + 1 < len && s.goal < len, "{s:?}");
            per_drive[s.drive] += 1;
            if s.source == GoalSource::Future {
                future += 1;
                assert!(s.goal > s.i, "a future goal lies ahead: {s:?}");
                ahead += s.goal - s.i;
            }
        }
        let share = future as f64 / n as f64;
        assert!((share - 0.5).abs() < 0.02, "{share}");
        // Mean 20 steps ahead (a little less where the drive ends first).
        let mean = ahead as f64 / future as f64;
        assert!((15.0..=21.5).contains(&mean), "{mean}");
        // Transitions drawn in proportion to each drive's length.
        let long = per_drive[2] as f64 / n as f64;
        assert!((long - 999.0 / 1347.0).abs() < 0.02, "{long}");
        assert!(Relabeller::new(&[1, 1], 0.5, 20.0).is_err());
    }
}
