//! fastrlap-controller: the 10 Hz loop on the car. The practising state machine, the reward
//! and the checkpoints are library code (`fastrlap-practice`); this wires them to the bus
//! and the actor.

use std::ffi::OsString;
use std::path::PathBuf;

use clap::Parser;
use fastrlap_core::launch::{CarArgs, CommandLine, ServiceArgs};

/// The command line of `fastrlap-controller`.
#[derive(Parser, Debug, Clone, PartialEq)]
#[command(
    name = "fastrlap-controller",
    version,
    about = "The 10 Hz loop: practising state machine, reward and actor (ONNX)",
    long_about = "Each tick on new features: drives towards the current checkpoint with the \
        actor (sampled, or its mean with --eval), squashed around the previous action; detects \
        collisions and getting stuck and recovers with a scripted reverse; stops the car when \
        features or state go stale. Publishes commands, step records and telemetry; swaps in a \
        new actor when the model topic announces a checked file. Stops on SIGINT/SIGTERM."
)]
pub struct ControllerArgs {
    #[command(flatten)]
    pub target: CarArgs,
    /// The actor model (ONNX) to start with.
    #[arg(long)]
    pub actor: PathBuf,
    /// Checkpoints file (from `fastrlap checkpoints`).
    #[arg(long)]
    pub checkpoints: PathBuf,
    /// Act with the policy's mean (no exploration noise).
    #[arg(long)]
    pub eval: bool,
    /// Seed of the exploration noise and the recovery steering.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Lockstep simulation: never drop commands, steps or telemetry, and no wall-clock
    /// watchdog (the car waits for each command).
    #[arg(long)]
    pub lockstep: bool,
    /// Ablation: no scripted pseudo-resets after collisions or getting stuck.
    #[arg(long)]
    pub no_pseudo_resets: bool,
    /// Number of the first step record: a restarted controller continues where the last
    /// one stopped, since the uplink and trainer count each step number once.
    #[arg(long, default_value_t = 0)]
    pub first_step: u64,
}

impl ServiceArgs for ControllerArgs {
    const BINARY: &'static str = "fastrlap-controller";

    fn to_args(&self) -> Vec<OsString> {
        CommandLine::new()
            .car(&self.target)
            .path("actor", &self.actor)
            .path("checkpoints", &self.checkpoints)
            .flag("eval", self.eval)
            .value("seed", self.seed)
            .flag("lockstep", self.lockstep)
            .flag("no-pseudo-resets", self.no_pseudo_resets)
            .value("first-step", self.first_step)
            .build()
    }
}

pub mod service;

#[cfg(test)]
mod tests {
    use super::*;

    /// The command line a launcher renders parses back into the same arguments.
    #[test]
    fn the_rendered_command_line_parses_back() {
        let all = ControllerArgs {
            target: CarArgs::new(Some(PathBuf::from("a.toml")), "car-1"),
            actor: PathBuf::from("actor.onnx"),
            checkpoints: PathBuf::from("checkpoints.toml"),
            eval: true,
            seed: 3,
            lockstep: true,
            no_pseudo_resets: true,
            first_step: 1234,
        };
        let few = ControllerArgs {
            target: CarArgs::new(None, &all.target.car),
            eval: false,
            lockstep: false,
            no_pseudo_resets: false,
            ..all.clone()
        };
        for args in [all, few] {
            let line =
                std::iter::once(OsString::from(ControllerArgs::BINARY)).chain(args.to_args());
            assert_eq!(ControllerArgs::try_parse_from(line).unwrap(), args);
        }
    }
}
