//! `fastrlap experiment`: the whole method in one process, in simulated time. The same
//! library code as on the car (simulator, encoder through ONNX Runtime, the controller's
//! state machine and reward) with the trainer, and a fixed number of updates per control
//! step, so results do not depend on the machine's speed.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_core::launch::CarArgs;
use fastrlap_core::messages::FEATURE_DIM;
use fastrlap_inference::Runtime;
use fastrlap_practice::checkpoints::extract;
use fastrlap_practice::laps::LapCounter;
use fastrlap_practice::machine::{self as practice, Practice};
use fastrlap_practice::metrics::{Metrics, Run};
use fastrlap_practice::simulated::{state_of, truth_of};
use fastrlap_sim::{CarInput, Drive, DriverKind, Scene, ScriptedDriver, Sim, SimParams};
use fastrlap_trainer::agent::{Agent, AgentConfig};
use fastrlap_trainer::demo::{self, DemoLap, Eyes};
use fastrlap_trainer::replay::{Replay, Step, TransitionBuilder, sample_mixed};
use rand::SeedableRng;

#[derive(Args, Clone)]
pub struct ExperimentArgs {
    /// Track file (format 1).
    #[arg(long)]
    pub track: PathBuf,
    /// Simulated minutes of practice.
    #[arg(long, default_value_t = 20.0)]
    pub minutes: f64,
    /// Folder for metrics.json, laps.png and checkpoints.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Critic updates per control step (RLPD's update-to-data ratio); each full update is
    /// 8 critic minibatches and one actor step.
    #[arg(long, default_value_t = 8)]
    pub utd: u32,
    /// Online steps before training starts.
    #[arg(long, default_value_t = 1024)]
    pub start_training: u64,
    #[command(flatten)]
    pub ablations: Ablations,
    #[command(flatten)]
    pub target: CarArgs,
    /// Encoder model instead of the config's [encoder] model (to compare encoders, e.g. a
    /// pre-trained one with `fastrlap model random-encoder`'s).
    #[arg(long)]
    pub encoder: Option<PathBuf>,
}

/// The paper's ablations, shared by `fastrlap experiment` and `fastrlap practice`.
#[derive(Args, Clone, Debug, Default)]
pub struct Ablations {
    /// Ablation: no demo lap in the trainer's batches.
    #[arg(long)]
    pub no_demo_data: bool,
    /// Ablation: no scripted pseudo-resets after collisions or getting stuck.
    #[arg(long)]
    pub no_pseudo_resets: bool,
    /// Ablation: the pose estimate instead of image features.
    #[arg(long)]
    pub state_based: bool,
}

impl Ablations {
    /// The names of those in use, for metrics.json.
    pub fn names(&self) -> Vec<String> {
        [
            (self.no_demo_data, "no-demo-data"),
            (self.no_pseudo_resets, "no-pseudo-resets"),
            (self.state_based, "state-based"),
        ]
        .iter()
        .filter(|(on, _)| *on)
        .map(|(_, n)| n.to_string())
        .collect()
    }
}

/// Best of three laps of the privileged expert.
pub fn expert_lap(scene: &Arc<Scene>, params: &SimParams, max_speed: f64) -> Result<f64> {
    let mut sim = Sim::new(scene.clone(), params.clone(), 0);
    let mut driver = ScriptedDriver::new(DriverKind::Expert, &scene.world, &params.car, max_speed);
    while sim.lap_times().len() < 3 {
        if sim.time() > 900.0 {
            bail!("the expert did not finish three laps");
        }
        let input = driver.command(&scene.world, sim.car(), sim.car_params());
        sim.step(input);
    }
    Ok(sim
        .lap_times()
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min))
}

fn step_record(
    n: u64,
    tick: &practice::Tick,
    features: &[f32],
    action: [f32; 2],
    policy: bool,
) -> Step {
    Step {
        step: n,
        features: features.to_vec(),
        proprio: tick.proprio,
        action,
        reward: tick.reward,
        flags: tick.step_flags(policy),
    }
}

pub fn run(args: ExperimentArgs) -> Result<Metrics> {
    let started = Instant::now();
    let config = args.target.load()?;
    let car = config.car(&args.target.car)?.clone();
    let track = crate::load_track(&args.track)?;
    let name = track.name.clone();
    let params = fastrlap_practice::simulated::car_sim_params(&config, &car)?;
    let scene = Arc::new(Scene::new(track, &params.camera));
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let runtime = Runtime::init(&config)?;
    let encoder_model = args
        .encoder
        .clone()
        .unwrap_or_else(|| config.resolve(&config.encoder.model));
    let mut eyes = Eyes::new(runtime.encoder(&encoder_model)?, args.ablations.state_based);
    let expert = expert_lap(&scene, &params, f64::from(car.max_speed))?;

    // The demo lap: checkpoints from its pose estimates, transitions for the demo buffer.
    let DemoLap {
        poses,
        ticks: demo_ticks,
        lap_s: demo_s,
    } = demo::drive_demo_lap(&scene, &params, &mut eyes, &car, args.seed)?;
    let checkpoints = extract(&poses, None, config.controller.goal_radius_m)?;
    tracing::info!(
        demo_lap_s = demo_s,
        expert_lap_s = expert,
        checkpoints = checkpoints.len(),
        "demo lap recorded"
    );
    let options = practice::Options {
        pseudo_resets: !args.ablations.no_pseudo_resets,
    };
    let demo = demo::demo_replay(
        &demo_ticks,
        &config.controller,
        &car,
        checkpoints.clone(),
        options,
        args.seed,
    );
    tracing::info!(transitions = demo.len(), "demo buffer");

    // Practice.
    let agent_config = AgentConfig {
        action_range: config.controller.action_range,
        ..AgentConfig::default()
    };
    let per_update = agent_config.utd as f64;
    let mut agent = Agent::new(agent_config.clone(), args.seed);
    let mut online = Replay::new(config.trainer.replay_capacity);
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(args.seed ^ 0xBA7C);
    let mut sim = Sim::new(scene.clone(), params.clone(), args.seed.wrapping_add(1));
    let mut fsm = Practice::new(
        config.controller.clone(),
        car.clone(),
        checkpoints,
        options,
        args.seed,
    );
    let mut builder = TransitionBuilder::default();
    let mut features = Vec::with_capacity(FEATURE_DIM);
    let steps = (args.minutes * 60.0 * params.control_hz).round() as u64;
    let mut credit = 0.0;
    let mut laps = LapCounter::default();
    laps.observe(truth_of(&sim));
    let mut last_report = Instant::now();
    for n in 0..steps {
        eyes.features(&mut sim, n, &mut features)?;
        let state = state_of(&sim, n);
        let tick = fsm.observe(sim.time(), &state);
        let action = if tick.policy {
            Some(agent.act(&features, &tick.proprio, true)?)
        } else {
            None
        };
        let decision = fsm.decide(&tick, action);
        if let Some(t) = builder.push(step_record(
            n,
            &tick,
            &features,
            decision.action,
            action.is_some(),
        )) {
            online.push(&t);
        }
        sim.step(CarInput {
            drive: Drive::Speed(f64::from(decision.actuation.speed)),
            steering: f64::from(decision.actuation.steering),
        });
        if let Some(lap) = laps.observe(truth_of(&sim)).lap {
            tracing::info!(
                "lap {} in {:.2} s ({} collisions) at {:.0} s",
                laps.laps().len(),
                lap.lap_s,
                lap.collisions,
                lap.t_s
            );
        }
        if n + 1 >= args.start_training && !online.is_empty() {
            credit += f64::from(args.utd) / per_update;
            while credit >= 1.0 {
                let demo_buf = (!args.ablations.no_demo_data).then_some(&demo);
                let batch = sample_mixed(&online, demo_buf, agent_config.batch_size, &mut rng);
                agent.update(&batch)?;
                credit -= 1.0;
            }
        }
        if last_report.elapsed().as_secs_f64() > 10.0 {
            let best = laps.laps().iter().map(|l| l.lap_s).reduce(f64::min);
            tracing::info!(
                sim_s = sim.time() as u64,
                of_s = (args.minutes * 60.0) as u64,
                laps = laps.laps().len(),
                best_lap_s = best.unwrap_or(f64::NAN),
                collisions = sim.collisions(),
                updates = agent.updates,
                temperature = agent.temperature(),
                "practising"
            );
            last_report = Instant::now();
        }
    }
    let metrics = Metrics::new(
        Run {
            track: name,
            seed: args.seed,
            minutes: args.minutes,
            demo_lap_s: demo_s,
            expert_lap_s: expert,
            updates: agent.updates,
            wall_s: started.elapsed().as_secs_f64(),
            ablations: args.ablations.names(),
            encoder: encoder_model.display().to_string(),
        },
        &laps,
    );
    std::fs::write(
        args.out.join("metrics.json"),
        serde_json::to_string_pretty(&metrics)? + "\n",
    )?;
    crate::charts::laps_chart(&metrics, &args.out.join("laps.png"))?;
    fastrlap_trainer::checkpoint::save(&agent, &args.out.join("checkpoint"))?;
    let onnx = fastrlap_trainer::export_actor(
        &agent,
        agent.updates,
        &format!("experiment on {}", metrics.track),
    );
    std::fs::write(args.out.join("actor.onnx"), onnx)?;
    Ok(metrics)
}

/// Draws `DIR/laps.png` again from `DIR/metrics.json` (after a change to the chart).
pub fn chart(dir: &Path) -> Result<()> {
    let path = dir.join("metrics.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let metrics: Metrics = serde_json::from_str(&text)
        .with_context(|| format!("{} is not an experiment's metrics", path.display()))?;
    let png = dir.join("laps.png");
    crate::charts::laps_chart(&metrics, &png)?;
    println!("{}", png.display());
    Ok(())
}

pub fn print(m: &Metrics, out: &Path) {
    let fmt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1}"));
    println!(
        "{}: demo {:.1} s, expert {:.1} s; T2F {} s, best {} s, median of last 5 {} s; {} laps, {} collisions ({} median in the last 5); {} updates in {:.0} s -> {}",
        m.track,
        m.demo_lap_s,
        m.expert_lap_s,
        fmt(m.t2f_s),
        fmt(m.best_lap_s),
        fmt(m.median_last5_s),
        m.laps.len(),
        m.collisions_total,
        fmt(m.collisions_median_last5),
        m.updates,
        m.wall_s,
        out.display()
    );
}
