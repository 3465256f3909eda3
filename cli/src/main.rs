//! `fastrlap`: the command a person runs: the whole system practising in simulation, the
//! demo lap, teleop, a car's bring-up, units, status and e-stop, experiments, reports,
//! track tools and benchmarks.

mod bench;
mod bench_bus;
mod bench_camera;
mod bench_link;
mod bench_swap;
mod car;
#[cfg(feature = "trainer")]
mod charts;
mod demo;
mod deploy;
mod drive;
mod estop;
#[cfg(feature = "trainer")]
mod experiment;
mod live;
mod models;
mod picture;
#[cfg(feature = "trainer")]
mod practice;
mod procs;
mod report;
mod resident;
mod runs;
#[cfg(feature = "trainer")]
mod soak;
mod stack;
mod status;
#[cfg(feature = "trainer")]
mod sweep;
mod teleop;

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use fastrlap_sim::{DriverKind, Track};

#[derive(Parser)]
#[command(
    name = "fastrlap",
    version,
    about = "FastRLAP in Rust: a car that learns to race from its own camera",
    long_about = "FastRLAP in Rust: a car that learns to race from its own camera.\n\n\
        practice runs the whole system practising on the embedded simulator: every onboard \
        service a separate process on the iceoryx2 bus under a supervisor, the trainer beside \
        them. demo and expert record a lap through the same services; teleop drives by \
        gamepad or keyboard. On a car: car brings it up (probe its devices, drive its \
        wheels, see what its camera sees), deploy writes its systemd units, status reads its \
        services' health, estop latches its e-stop. experiment and report run and compare the method in-process; \
        drive, check-track, render and map work on tracks; model, checkpoints and run \
        handle models and recordings; bench measures. Logs go to stderr (RUST_LOG=debug for \
        more)."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Drive laps with a scripted driver and report lap times, collisions and distance
    /// (in-process, no bus).
    Drive(drive::DriveArgs),
    /// Record the slow demonstration lap through the real services: DIR/demo.mcap and
    /// DIR/demo.json; the scripted demo driver's, or a person's with --teleop.
    Demo(demo::DemoArgs),
    /// Record one lap of the privileged expert likewise: DIR/expert.mcap, DIR/expert.json.
    Expert(demo::LapArgs),
    /// Pick checkpoints from a demo recording's pose estimates.
    Checkpoints(runs::CheckpointArgs),
    /// Drive with an actor through the onboard services (sensors, encoder, controller as
    /// processes) and report laps, collisions and the loop's latency.
    Run(runs::RunArgs),
    #[cfg(feature = "trainer")]
    /// The whole method in one process in simulated time: demo lap, checkpoints, then
    /// practice with RLPD; writes DIR/metrics.json and DIR/laps.png.
    Experiment(experiment::ExperimentArgs),
    #[cfg(feature = "trainer")]
    /// The whole system practising: every service as a supervised process (sensors on the
    /// simulator, encoder, controller, uplink, recorder, trainer), the demo lap, checkpoints,
    /// then autonomous practice with a live view; writes DIR/metrics.json, DIR/laps.png,
    /// DIR/paths.png and DIR/practice.mcap.
    Practice(practice::PracticeArgs),
    #[cfg(feature = "trainer")]
    /// Practice in real time for hours with faults injected, several at a time (services
    /// and the trainer killed and paused, the link cut, delayed and throttled, the spool's
    /// disk filled); proves that no step was lost or stored twice, that the failsafe braked
    /// in time, that the recordings open and agree with the metrics, and measures memory
    /// and descriptors over time: DIR/soak.json. Ctrl-C ends it early, its faults undone.
    Soak(soak::SoakArgs),
    #[cfg(feature = "trainer")]
    /// One experiment per track and seed, as many at once as there are cores: a table of
    /// the figures over seeds per track (DIR/sweep.md) and their best lap so far in one
    /// chart (DIR/sweep.png).
    Sweep(sweep::SweepArgs),
    /// Several runs' metrics side by side as a markdown table, and their best lap so far in
    /// one chart; or a sweep's table, or two sweeps compared with a rank test.
    Report(report::ReportArgs),
    #[cfg(feature = "trainer")]
    /// Draw an experiment's lap chart (DIR/laps.png) again from its DIR/metrics.json.
    Chart {
        /// The experiment's --out folder.
        dir: std::path::PathBuf,
    },
    /// Write the project's ONNX models.
    #[command(subcommand)]
    Model(models::ModelCommand),
    /// Check a track file: exit 0 with a one-line summary, or exit 1 with the error.
    CheckTrack {
        /// Track file (format 1, see tracks/FORMAT.md).
        file: PathBuf,
    },
    /// Render the car camera's view from a pose to a PNG file.
    Render(picture::RenderArgs),
    /// Draw a top-down map of a track to a PNG file, optionally with a driven path.
    Map(picture::MapArgs),
    /// Benchmarks that print figures (and JSON with --json).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Bring up a real car: probe its devices, drive its wheels (off the ground).
    #[command(subcommand)]
    Car(car::CarCommand),
    /// Health of a car's onboard services, from their heartbeats on the bus: alive or dead,
    /// rates, what each is doing, last errors, the actor version. Exit status 3 when one is
    /// not alive.
    Status(status::StatusArgs),
    /// Latch a car's e-stop (it brakes within one control period and stays stopped), or
    /// release it with --release; from the trainer's machine with --remote (signed, over
    /// zenoh). Waits until the car confirms.
    Estop(estop::EstopArgs),
    /// Drive a car by hand: a gamepad (hold the deadman) or, in the simulator, the keyboard,
    /// through the command topic; with --track, on a simulated car started for it.
    Teleop(teleop::TeleopArgs),
    /// Install files for a car: systemd units for the onboard services.
    #[command(subcommand)]
    Deploy(deploy::DeployCommand),
}

/// Loads a track file with its error message as the whole story.
pub fn load_track(path: &std::path::Path) -> Result<Track> {
    Ok(Track::load(path)?)
}

/// Reads simulator parameters from a TOML file, or the defaults.
pub use fastrlap_practice::simulated::load_sim_params;

/// Parses "demo" or "expert" for clap.
pub fn parse_driver(s: &str) -> Result<DriverKind, String> {
    s.parse()
}

// Experiments train in this process; see fastrlap-trainer's allocator note.
#[cfg(feature = "trainer")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    fastrlap_core::logging::init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Drive(args) => drive::run(args),
        Command::Checkpoints(args) => runs::checkpoints(args),
        Command::Run(args) => runs::run(args),
        Command::Model(cmd) => models::run(cmd),
        #[cfg(feature = "trainer")]
        Command::Experiment(args) => {
            let out = args.out.clone();
            experiment::run(args).map(|m| experiment::print(&m, &out))
        }
        #[cfg(feature = "trainer")]
        Command::Practice(args) => practice::run(args),
        #[cfg(feature = "trainer")]
        Command::Soak(args) => soak::run(args),
        #[cfg(feature = "trainer")]
        Command::Sweep(args) => sweep::run(args),
        Command::Report(args) => report::run(args),
        #[cfg(feature = "trainer")]
        Command::Chart { dir } => experiment::chart(&dir),
        Command::Demo(args) => demo::run_demo(args),
        Command::Expert(args) => demo::run(args, DriverKind::Expert, "expert"),
        Command::CheckTrack { file } => check_track(&file),
        Command::Render(args) => picture::render(args),
        Command::Map(args) => picture::map(args),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Car(cmd) => car::run(cmd),
        Command::Status(args) => status::run(args),
        Command::Deploy(cmd) => deploy::run(cmd),
        Command::Estop(args) => estop::run(args),
        Command::Teleop(args) => teleop::run(args),
    };
    fastrlap_core::logging::exit_on_error("fastrlap", result);
}

fn check_track(file: &std::path::Path) -> Result<()> {
    let track = load_track(file)?;
    let world = fastrlap_sim::World::new(track);
    let t = &world.track;
    println!(
        "{}: ok: track {:?}, route {:.1} m, {} wall(s) with {} segment(s), {} obstacle(s), {} surface(s)",
        file.display(),
        t.name,
        world.route.length(),
        t.walls.len(),
        world.segments.len(),
        t.obstacles.len(),
        t.surfaces.len()
    );
    Ok(())
}

/// docs/commands.md is `fastrlap --help` of every command, generated: this test writes it
/// anew and fails where the committed file was stale, so that the change shows in review.
#[cfg(all(test, feature = "trainer"))]
mod command_reference {
    #[test]
    fn docs_commands_md_is_the_help_of_every_command() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/commands.md");
        let options = clap_markdown::MarkdownOptions::new()
            .title("The fastrlap command".to_string())
            .show_footer(false);
        let fresh = clap_markdown::help_markdown_custom::<super::Cli>(&options);
        let committed = std::fs::read_to_string(&path).unwrap_or_default();
        if committed != fresh {
            std::fs::write(&path, &fresh).expect("docs/commands.md is writable");
            panic!(
                "docs/commands.md was stale and is now written anew from the clap definitions: \
                 commit it"
            );
        }
    }
}
