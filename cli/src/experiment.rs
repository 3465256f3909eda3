//! `fastrlap experiment`: the whole method in one process, in simulated time. The same
//! library code as on the car (simulator, encoder through ONNX Runtime, the controller's
//! state machine and reward) with the trainer, and a fixed number of updates per control
//! step, so results do not depend on the machine's speed.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_core::config::TrainerConfig;
use fastrlap_core::launch::{CarArgs, CommandLine};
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
use fastrlap_trainer::guidance::DemoGuidance;
use fastrlap_trainer::replay::{Replay, Step, TransitionBuilder};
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
    /// Also write DIR/trace.csv: the true pose, speed, goal, mode, action and reward of
    /// every control step, to see where the car went and what it hit.
    #[arg(long)]
    pub trace: bool,
    #[command(flatten)]
    pub method: Method,
}

/// How an experiment learns: everything but its track, seed, length and folder, so that a
/// sweep runs one method over many of those.
#[derive(Args, Clone, Debug)]
pub struct Method {
    /// Critic updates per control step (RLPD's update-to-data ratio); each full update is
    /// 8 critic minibatches and one actor step.
    #[arg(long, default_value_t = UTD)]
    pub utd: u32,
    /// Online steps before training starts [default: the config's [trainer]
    /// start_training, 64 as shipped; 1024 in the paper].
    #[arg(long)]
    pub start_training: Option<u64>,
    #[command(flatten)]
    pub guidance: GuidanceArgs,
    #[command(flatten)]
    pub ablations: Ablations,
    #[command(flatten)]
    pub target: CarArgs,
    /// Encoder model instead of the config's [encoder] model (to compare encoders, e.g. a
    /// pre-trained one with `fastrlap model random-encoder`'s).
    #[arg(long)]
    pub encoder: Option<PathBuf>,
}

const UTD: u32 = 8;

impl Method {
    /// The options that parse back into this method; those not given (and a --utd at its
    /// default) are left out, so that an older build that lacks a newer option runs the
    /// same command line.
    pub fn to_args(&self) -> Vec<std::ffi::OsString> {
        self.guidance
            .render(
                CommandLine::new()
                    .value_opt("utd", (self.utd != UTD).then_some(self.utd))
                    .value_opt("start-training", self.start_training),
            )
            .flag("no-demo-data", self.ablations.no_demo_data)
            .flag("no-pseudo-resets", self.ablations.no_pseudo_resets)
            .flag("state-based", self.ablations.state_based)
            .path_opt("config", self.target.config.as_deref())
            .value_opt(
                "car",
                (self.target.car != "sim").then_some(&self.target.car),
            )
            .path_opt("encoder", self.encoder.as_deref())
            .build()
    }

    /// This method with every setting the config supplies filled in, for metrics.json.
    fn resolved(&self, t: &TrainerConfig) -> Method {
        Method {
            start_training: Some(self.start_training.unwrap_or(t.start_training as u64)),
            guidance: GuidanceArgs::given(self.guidance.over(t)),
            ..self.clone()
        }
    }
}

/// The demo lap's guidance for one run, over the config's [trainer] settings; shared by
/// `fastrlap experiment` and `fastrlap practice`.
#[derive(Args, Clone, Debug, Default, PartialEq)]
pub struct GuidanceArgs {
    /// Actor steps of behaviour cloning on the demo lap before practice [default: the
    /// config's [trainer] clone_demo, 500 as shipped; 0: practice starts from the untrained
    /// actor, as in the paper].
    #[arg(long)]
    pub clone_demo: Option<u32>,
    /// Weight of a prior toward the demo lap's actions in the actor's loss at the first
    /// update (their negative log-likelihood), fading to 0 over --prior-updates [default:
    /// the config's [trainer] demo_prior; 0: RLPD's loss, as in the paper].
    #[arg(long)]
    pub demo_prior: Option<f32>,
    /// Updates over which the demo prior fades to 0 [default: the config's [trainer]
    /// prior_updates].
    #[arg(long)]
    pub prior_updates: Option<u64>,
}

impl GuidanceArgs {
    /// Every setting given, as `guidance` has them.
    pub fn given(guidance: DemoGuidance) -> GuidanceArgs {
        GuidanceArgs {
            clone_demo: Some(guidance.clone_steps),
            demo_prior: Some(guidance.prior),
            prior_updates: Some(guidance.prior_updates),
        }
    }

    /// `line` with the options given.
    pub fn render(&self, line: CommandLine) -> CommandLine {
        line.value_opt("clone-demo", self.clone_demo)
            .value_opt("demo-prior", self.demo_prior)
            .value_opt("prior-updates", self.prior_updates)
    }

    /// These settings where given, the config's elsewhere.
    pub fn over(&self, t: &TrainerConfig) -> DemoGuidance {
        let config = DemoGuidance::from_config(t);
        DemoGuidance {
            clone_steps: self.clone_demo.unwrap_or(config.clone_steps),
            prior: self.demo_prior.unwrap_or(config.prior),
            prior_updates: self.prior_updates.unwrap_or(config.prior_updates),
        }
    }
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
    let config = args.method.target.load()?;
    if let Some(w) = args.method.guidance.demo_prior
        && !(w.is_finite() && w >= 0.0)
    {
        bail!("--demo-prior must be a weight >= 0, not {w}");
    }
    let method = &args.method.resolved(&config.trainer);
    let guidance = method.guidance.over(&config.trainer);
    let start_training = method.start_training.unwrap_or_default();
    let car = config.car(&method.target.car)?.clone();
    let track = crate::load_track(&args.track)?;
    let name = track.name.clone();
    let params = fastrlap_practice::simulated::car_sim_params(&config, &car)?;
    let scene = Arc::new(Scene::new(track, &params.camera));
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let runtime = Runtime::init(&config)?;
    let encoder_model = method
        .encoder
        .clone()
        .unwrap_or_else(|| config.resolve(&config.encoder.model));
    let mut eyes = Eyes::new(
        runtime.encoder(&encoder_model)?,
        method.ablations.state_based,
    );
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
        pseudo_resets: !method.ablations.no_pseudo_resets,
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
    guidance.clone_actor(&mut agent, &demo, &mut rng)?;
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
    let mut trace = args
        .trace
        .then(|| Trace::create(&args.out.join("trace.csv")))
        .transpose()?;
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
        if let Some(trace) = trace.as_mut() {
            trace.row(n, &sim, &tick, &decision)?;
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
        if n + 1 >= start_training && !online.is_empty() {
            credit += f64::from(method.utd) / per_update;
            while credit >= 1.0 {
                let demo_buf = (!method.ablations.no_demo_data).then_some(&demo);
                guidance.update(&mut agent, &online, demo_buf, &mut rng)?;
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
    if let Some(trace) = trace {
        trace.finish()?;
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
            ablations: method.ablations.names(),
            encoder: encoder_model.display().to_string(),
            method: method
                .to_args()
                .iter()
                .map(|w| w.to_string_lossy().into_owned())
                .collect(),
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

/// `--trace`'s file: one CSV row a control step, the car's true state before the step
/// (progress: metres along the route since the start, unwrapped) and what it was told to do.
struct Trace {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
}

impl Trace {
    fn create(path: &Path) -> Result<Trace> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        let mut t = Trace {
            path: path.to_path_buf(),
            out: std::io::BufWriter::new(file),
        };
        t.write(format_args!(
            "step,t_s,x_m,y_m,yaw_rad,speed_mps,progress_m,checkpoint,mode,policy,reward,flags,action_speed,action_steering\n"
        ))?;
        Ok(t)
    }

    fn row(
        &mut self,
        n: u64,
        sim: &Sim,
        tick: &practice::Tick,
        decision: &practice::Decision,
    ) -> Result<()> {
        let s = sim.car();
        self.write(format_args!(
            "{n},{:.2},{:.3},{:.3},{:.3},{:.3},{:.2},{},{:?},{},{:.4},{},{:.3},{:.3}\n",
            sim.time(),
            s.position.x,
            s.position.y,
            s.yaw,
            s.velocity.norm(),
            sim.progress(),
            tick.checkpoint,
            decision.mode,
            u8::from(tick.policy),
            tick.reward,
            tick.flags,
            decision.action[0],
            decision.action[1],
        ))
    }

    fn write(&mut self, row: std::fmt::Arguments) -> Result<()> {
        use std::io::Write;
        self.out
            .write_fmt(row)
            .with_context(|| format!("cannot write {}", self.path.display()))
    }

    fn finish(mut self) -> Result<()> {
        use std::io::Write;
        self.out
            .flush()
            .with_context(|| format!("cannot write {}", self.path.display()))
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Line {
        #[command(flatten)]
        method: Method,
    }

    fn parse(words: &[std::ffi::OsString]) -> Method {
        Line::try_parse_from(std::iter::once("x".into()).chain(words.iter().cloned()))
            .unwrap()
            .method
    }

    #[test]
    fn a_method_renders_to_the_command_line_it_came_from() {
        let all: Vec<std::ffi::OsString> = [
            "--utd",
            "4",
            "--start-training",
            "64",
            "--clone-demo",
            "500",
            "--demo-prior",
            "0.5",
            "--prior-updates",
            "300",
            "--no-demo-data",
            "--no-pseudo-resets",
            "--state-based",
            "--config",
            "c.toml",
            "--car",
            "other",
            "--encoder",
            "e.onnx",
        ]
        .iter()
        .map(Into::into)
        .collect();
        let method = parse(&all);
        assert_eq!(
            format!("{:?}", parse(&method.to_args())),
            format!("{method:?}")
        );
        // The defaults render to nothing, so an older build takes the same line.
        assert!(parse(&[]).to_args().is_empty());
    }
}
