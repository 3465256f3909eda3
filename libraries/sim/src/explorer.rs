//! The prior dataset's driver: picks a free spot, heads for it at a speed of its own with
//! noisy steering, backs off after bumping into things, and gives up on goals it cannot
//! reach, the way a person exploring with a joystick drives (and collides now and then).

use rand::{Rng, RngExt};
use rand_distr::{Distribution, StandardNormal};

use crate::geometry::{Vec2, wrap_angle};
use crate::rover::{Rover, RoverInput};
use crate::world::QueryScratch;
use crate::worlds::PriorWorld;

/// A goal closer than this is reached, m.
const REACHED_M: f64 = 0.8;
/// Seconds on one goal before trying another.
const GOAL_TIMEOUT_S: f64 = 30.0;
/// Seconds of backing off after a collision.
const BACKOFF_S: f64 = 1.2;
/// Steering gain, rad/s per rad of heading error.
const STEER_GAIN: f64 = 1.8;
/// Steering noise: a slowly wandering offset (Ornstein-Uhlenbeck), rad/s.
const STEER_NOISE: f64 = 0.5;
const NOISE_TIME_S: f64 = 1.5;
/// Chance per step of a sudden swerve, and how long it lasts.
const SWERVE_CHANCE: f64 = 0.01;
const SWERVE_S: f64 = 1.0;

/// What the explorer is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ExplorerMode {
    /// Heading for the goal.
    Seek,
    /// Backing off after a collision (the dataset's "recovering").
    Backoff,
}

impl ExplorerMode {
    pub fn name(self) -> &'static str {
        match self {
            ExplorerMode::Seek => "explore",
            ExplorerMode::Backoff => "recover",
        }
    }
}

/// The noisy goal-seeking driver of one rover.
#[derive(Debug, Clone)]
pub struct Explorer {
    goal: Vec2,
    goal_since: f64,
    speed_scale: f64,
    noise: f64,
    mode: ExplorerMode,
    mode_until: f64,
    swerve: f64,
    backoff_turn: f64,
    scratch: QueryScratch,
}

impl Explorer {
    pub fn new(place: &PriorWorld, rover: &Rover, rng: &mut impl Rng) -> Explorer {
        let mut e = Explorer {
            goal: rover.state().position,
            goal_since: 0.0,
            speed_scale: 1.0,
            noise: 0.0,
            mode: ExplorerMode::Seek,
            mode_until: 0.0,
            swerve: 0.0,
            backoff_turn: 0.0,
            scratch: QueryScratch::default(),
        };
        e.new_goal(place, rover, rng);
        e
    }

    pub fn mode(&self) -> ExplorerMode {
        self.mode
    }

    /// The goal, world frame.
    pub fn goal(&self) -> Vec2 {
        self.goal
    }

    fn new_goal(&mut self, place: &PriorWorld, rover: &Rover, rng: &mut impl Rng) {
        if let Some(g) = place.free_point(&rover.scene().world, 0.5, rng, &mut self.scratch) {
            self.goal = g;
        }
        self.goal_since = rover.time();
        self.speed_scale = rng.random_range(0.35..1.0);
    }

    /// The command for the next step; `collided` is what the last step reported.
    pub fn command(
        &mut self,
        place: &PriorWorld,
        rover: &Rover,
        collided: bool,
        rng: &mut impl Rng,
    ) -> RoverInput {
        let t = rover.time();
        let dt = 1.0 / rover.params().control_hz;
        let max_v = rover.params().max_speed;
        if collided {
            self.mode = ExplorerMode::Backoff;
            self.mode_until = t + BACKOFF_S;
            self.backoff_turn = rng.random_range(-1.0..1.0);
        }
        if self.mode == ExplorerMode::Backoff {
            if t < self.mode_until {
                return RoverInput {
                    speed: -0.4 * max_v,
                    yaw_rate: self.backoff_turn,
                };
            }
            self.mode = ExplorerMode::Seek;
            self.new_goal(place, rover, rng);
        }
        let s = rover.state();
        let to_goal = self.goal - s.position;
        if to_goal.norm() < REACHED_M || t - self.goal_since > GOAL_TIMEOUT_S {
            self.new_goal(place, rover, rng);
        }
        let to_goal = self.goal - s.position;
        let error = wrap_angle(to_goal.y.atan2(to_goal.x) - s.yaw);
        let decay = (-dt / NOISE_TIME_S).exp();
        let n: f64 = StandardNormal.sample(rng);
        self.noise = self.noise * decay + STEER_NOISE * (1.0 - decay * decay).sqrt() * n;
        if self.swerve == 0.0 && rng.random_bool(SWERVE_CHANCE) {
            self.swerve = rng.random_range(-1.0..1.0) * rover.params().max_yaw_rate;
            self.mode_until = t + SWERVE_S;
        }
        if self.swerve != 0.0 && t >= self.mode_until {
            self.swerve = 0.0;
        }
        let yaw_rate = if self.swerve != 0.0 {
            self.swerve
        } else {
            STEER_GAIN * error + self.noise
        };
        // Slow down to turn towards a goal behind; turn on the spot if it is well behind.
        let speed = max_v * self.speed_scale * error.cos().max(0.0);
        RoverInput { speed, yaw_rate }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    use super::*;
    use crate::rover::RoverParams;
    use crate::sim::Scene;
    use crate::worlds::generate;

    #[test]
    fn explores_widely_and_bumps_into_things_now_and_then() {
        let mut far = 0.0f64;
        let mut collisions = 0;
        for seed in 0..4 {
            let place = generate(seed);
            let params = RoverParams::default();
            let scene = Arc::new(Scene::new(place.track.clone(), &params.camera));
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
            let start = place
                .free_point(&scene.world, 0.6, &mut rng, &mut QueryScratch::default())
                .expect("room");
            let mut rover = Rover::new(scene, params, [start.x, start.y, 0.0], seed);
            let mut explorer = Explorer::new(&place, &rover, &mut rng);
            let mut collided = false;
            for _ in 0..3000 {
                let input = explorer.command(&place, &rover, collided, &mut rng);
                collided = rover.step(input);
                far = far.max((rover.state().position - start).norm());
            }
            collisions += rover.collisions();
        }
        assert!(far > 5.0, "{far}");
        assert!(collisions >= 1, "{collisions}");
    }
}
