//! The practising state machine: drives checkpoint to checkpoint, counts laps at checkpoint
//! 0, detects collisions and getting stuck, and recovers with a scripted pseudo-reset, so
//! that practice needs no human. It also computes the reward and marks episode boundaries
//! for the learner. Pure logic: the controller service and in-process experiments share it.

use std::collections::VecDeque;

use crate::control::{self, Actuation, Goal};
use fastrlap_core::config::{CarConfig, ControllerConfig};
use fastrlap_core::messages::{ACTION_DIM, DriveMode, PROPRIO_DIM, VehicleState, step_flags};
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// Previous action at the start of an episode: slowest throttle, straight ahead.
pub const START_ACTION: [f32; ACTION_DIM] = [-1.0, 0.0];

/// What the state machine is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mode {
    /// The policy drives towards the goal checkpoint.
    Practice,
    /// Scripted pseudo-reset: reverse until `until` (sensor time, s) with this steering.
    Recover { until: f64, steering: f32 },
}

impl Mode {
    pub fn drive_mode(self) -> DriveMode {
        match self {
            Mode::Practice => DriveMode::Practice,
            Mode::Recover { .. } => DriveMode::Recover,
        }
    }
}

/// Something worth reporting that happened this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    CheckpointReached(u32),
    /// Lap number (from 1) and its time, s.
    LapCompleted(u32, f64),
    /// Collisions so far and the acceleration that fired the test.
    Collision(u32, f32),
    Stuck,
    ModeChanged(DriveMode),
}

/// The state machine's reading of one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    /// `step_flags` bits.
    pub flags: u32,
    /// Reward of the transition into this tick (0 at an episode start).
    pub reward: f32,
    /// The goal checkpoint after this tick.
    pub checkpoint: u32,
    /// The goal as the policy sees it.
    pub goal: Goal,
    /// The policy's observation (besides the image features).
    pub proprio: [f32; PROPRIO_DIM],
    /// Whether the policy chooses this tick's action.
    pub policy: bool,
    pub events: Vec<Event>,
}

impl Tick {
    /// The step record's flags: this tick's, and whether the policy chose its action
    /// (`policy_acted`; false where a scripted driver did, or the actor failed).
    pub fn step_flags(&self, policy_acted: bool) -> u32 {
        self.flags
            | if policy_acted {
                step_flags::POLICY_ACTION
            } else {
                0
            }
    }
}

/// What the car does this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// The action in [-1, 1] (recorded for the learner; a scripted recovery's is not).
    pub action: [f32; ACTION_DIM],
    pub actuation: Actuation,
    pub mode: DriveMode,
}

/// Ablation switches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Options {
    /// Recover with the scripted reverse after collisions and getting stuck (the paper's
    /// pseudo-resets); without, the policy has to get itself out.
    pub pseudo_resets: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            pseudo_resets: true,
        }
    }
}

/// The practising state machine.
#[derive(Debug, Clone)]
pub struct Practice {
    cfg: ControllerConfig,
    car: CarConfig,
    options: Options,
    checkpoints: Vec<[f32; 2]>,
    /// A checkpoint counts as reached within this distance, m ([`crate::checkpoints::goal_radius`]).
    goal_radius: f32,
    goal: usize,
    mode: Mode,
    /// (time, position) of recent practice ticks, for the stuck test.
    history: VecDeque<(f64, [f32; 2])>,
    prev_action: [f32; ACTION_DIM],
    /// The next practice tick starts an episode.
    episode_start: bool,
    /// The last tick chose a policy action (so a transition leads into this one).
    had_policy_action: bool,
    started_at: Option<f64>,
    last_lap_at: f64,
    laps: u32,
    collisions: u32,
    rng: Xoshiro256PlusPlus,
}

impl Practice {
    /// Starts at checkpoint 0 (the start): the first goal is checkpoint 1.
    pub fn new(
        cfg: ControllerConfig,
        car: CarConfig,
        checkpoints: Vec<[f32; 2]>,
        options: Options,
        seed: u64,
    ) -> Practice {
        assert!(checkpoints.len() >= 2, "at least two checkpoints");
        let reach = crate::checkpoints::goal_radius(&checkpoints, cfg.goal_radius_m);
        let goal_radius = reach.radius_m;
        if reach.crowded {
            tracing::warn!(
                goal_radius_m = goal_radius,
                "checkpoints so close together that discs of {goal_radius:.2} m around them \
                 leave less than the pose drift between them: one place may reach two at \
                 once; fewer, farther apart, serve better"
            );
        } else if goal_radius < cfg.goal_radius_m {
            tracing::info!(
                goal_radius_m = goal_radius,
                configured_m = cfg.goal_radius_m,
                "checkpoints close together: each reached within {goal_radius:.2} m, so that \
                 no place is within reach of two in a row"
            );
        }
        Practice {
            goal_radius,
            cfg,
            car,
            options,
            checkpoints,
            goal: 1,
            mode: Mode::Practice,
            history: VecDeque::new(),
            prev_action: START_ACTION,
            episode_start: true,
            had_policy_action: false,
            started_at: None,
            last_lap_at: 0.0,
            laps: 0,
            collisions: 0,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
        }
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    pub fn laps(&self) -> u32 {
        self.laps
    }

    pub fn collisions(&self) -> u32 {
        self.collisions
    }

    /// The distance within which a checkpoint counts as reached, m.
    pub fn goal_radius(&self) -> f32 {
        self.goal_radius
    }

    pub fn checkpoints(&self) -> &[[f32; 2]] {
        &self.checkpoints
    }

    /// The car stopped for a reason outside the state machine (stale data): no transition
    /// may cross the gap, so the next practice tick starts a new episode.
    pub fn interrupt(&mut self) {
        self.episode_start = true;
        self.had_policy_action = false;
        self.history.clear();
    }

    /// Reads one tick's state at sensor time `t` (s).
    pub fn observe(&mut self, t: f64, state: &VehicleState) -> Tick {
        if self.started_at.is_none() {
            // The first lap is timed from the start of practice.
            self.started_at = Some(t);
            self.last_lap_at = t;
        }
        let pose = state.pose;
        let position = [pose[0], pose[1]];
        let mut flags = 0;
        let mut events = Vec::new();

        // Reward is measured against the goal the car was driving to.
        let driven_goal = control::goal_in_car_frame(pose, self.checkpoints[self.goal]);
        if driven_goal.distance < self.goal_radius {
            flags |= step_flags::CHECKPOINT_REACHED;
            events.push(Event::CheckpointReached(self.goal as u32));
            if self.goal == 0 {
                self.laps += 1;
                let lap = t - self.last_lap_at;
                self.last_lap_at = t;
                flags |= step_flags::LAP;
                events.push(Event::LapCompleted(self.laps, lap));
            }
            self.goal = (self.goal + 1) % self.checkpoints.len();
        }
        let goal = control::goal_in_car_frame(pose, self.checkpoints[self.goal]);

        let practising = self.mode == Mode::Practice;
        let accel = state.accel_peak_horizontal;
        let collision = practising && self.cfg.collision(accel).is_some();
        if practising {
            self.history.push_back((t, position));
        }
        let window = f64::from(self.cfg.stuck_window_s);
        while self.history.len() > 1 && self.history[1].0 <= t - window {
            self.history.pop_front();
        }
        let covered = self
            .history
            .front()
            .is_some_and(|(t0, _)| t - t0 >= window - 1e-6);
        let stuck = practising
            && !collision
            && covered
            && self.history.iter().all(|(_, p)| {
                (p[0] - position[0]).hypot(p[1] - position[1]) < self.cfg.stuck_distance_m
            });

        let transition = self.had_policy_action && !self.episode_start;
        let reward = if transition {
            control::reward(
                state.velocity,
                &driven_goal,
                stuck,
                collision.then_some(accel),
                &self.cfg.reward,
            )
        } else {
            0.0
        };

        if collision {
            self.collisions += 1;
            flags |= step_flags::COLLISION;
            events.push(Event::Collision(self.collisions, accel));
        }
        if stuck {
            flags |= step_flags::STUCK;
            events.push(Event::Stuck);
        }
        if (collision || stuck) && self.options.pseudo_resets {
            // Crashing ends the episode; being stuck cuts it short.
            flags |= if collision {
                step_flags::TERMINAL
            } else {
                step_flags::TRUNCATED
            };
            let steering = self.rng.random_range(-1.0f32..=1.0) * self.car.max_steering;
            self.mode = Mode::Recover {
                until: t + f64::from(self.cfg.recovery_s),
                steering,
            };
            self.history.clear();
            self.episode_start = true;
            events.push(Event::ModeChanged(DriveMode::Recover));
        } else if stuck {
            // Without pseudo-resets the test starts over, so it fires once per window.
            self.history.clear();
        }
        if let Mode::Recover { until, .. } = self.mode
            && t >= until - 1e-6
            && !(collision || stuck)
        {
            self.mode = Mode::Practice;
            events.push(Event::ModeChanged(DriveMode::Practice));
            self.history.clear();
            self.history.push_back((t, position));
        }

        let policy = self.mode == Mode::Practice;
        if policy && self.episode_start {
            flags |= step_flags::EPISODE_START;
            self.episode_start = false;
            self.prev_action = START_ACTION;
        }
        if !policy {
            flags |= step_flags::RECOVERING;
        }
        Tick {
            flags,
            reward,
            checkpoint: self.goal as u32,
            goal,
            proprio: control::proprio(state, &goal, self.prev_action),
            policy,
            events,
        }
    }

    /// The action for this tick: the policy's (already squashed) when it drives.
    pub fn decide(&mut self, tick: &Tick, policy_action: Option<[f32; ACTION_DIM]>) -> Decision {
        match (self.mode, policy_action) {
            (Mode::Practice, Some(action)) if tick.policy => {
                self.prev_action = action;
                self.had_policy_action = true;
                Decision {
                    action,
                    actuation: control::actuation(action, &self.car),
                    mode: DriveMode::Practice,
                }
            }
            (Mode::Recover { steering, .. }, _) => {
                self.had_policy_action = false;
                Decision {
                    action: [-1.0, steering / self.car.max_steering],
                    actuation: Actuation {
                        speed: self.cfg.recovery_speed,
                        steering,
                    },
                    mode: DriveMode::Recover,
                }
            }
            (Mode::Practice, _) => {
                // The policy did not answer: hold still, and no transition leads on.
                self.had_policy_action = false;
                self.episode_start = true;
                Decision {
                    action: START_ACTION,
                    actuation: Actuation {
                        speed: 0.0,
                        steering: 0.0,
                    },
                    mode: DriveMode::Stop,
                }
            }
        }
    }

    /// The previous action (the centre of the shifted tanh).
    pub fn prev_action(&self) -> [f32; ACTION_DIM] {
        self.prev_action
    }

    /// Half-width of the shifted tanh.
    pub fn action_range(&self) -> f32 {
        self.cfg.action_range
    }

    /// Squashes a raw policy sample around the previous action.
    pub fn squash(&self, raw: [f32; ACTION_DIM]) -> [f32; ACTION_DIM] {
        let d = self.cfg.action_range;
        [0, 1].map(|k| control::shifted_tanh(raw[k], self.prev_action[k], d))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fastrlap_core::config::Config;

    fn practice() -> Practice {
        let c = Config::default();
        Practice::new(
            c.controller.clone(),
            c.cars["sim"].clone(),
            vec![[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]],
            Options::default(),
            1,
        )
    }

    fn state(x: f32, y: f32, vx: f32, accel: f32) -> VehicleState {
        VehicleState {
            pose: [x, y, 0.0],
            velocity: [vx, 0.0, 0.0],
            accel_peak_horizontal: accel,
            ..VehicleState::default()
        }
    }

    /// Drives ticks at 10 Hz through `positions`, the policy always going full ahead.
    fn drive(p: &mut Practice, t0: f64, states: &[VehicleState]) -> Vec<(Tick, Decision)> {
        states
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let tick = p.observe(t0 + i as f64 * 0.1, s);
                let action = tick.policy.then(|| p.squash([1.0, 0.0]));
                let d = p.decide(&tick, action);
                (tick, d)
            })
            .collect()
    }

    #[test]
    fn first_tick_starts_an_episode_and_rewards_follow() {
        let mut p = practice();
        let ticks = drive(
            &mut p,
            0.0,
            &[state(0.0, 0.0, 0.0, 0.0), state(0.2, 0.0, 2.0, 0.0)],
        );
        assert!(ticks[0].0.flags & step_flags::EPISODE_START != 0);
        assert_eq!(ticks[0].0.reward, 0.0);
        assert_eq!(ticks[0].0.checkpoint, 1);
        // Driving straight at checkpoint 1 at 2 m/s: speed made good is 2.
        assert!((ticks[1].0.reward - 2.0).abs() < 1e-6);
        assert!(ticks[1].0.flags & step_flags::EPISODE_START == 0);
        // The shifted tanh moves the throttle at most 0.2 per tick from -1.
        assert!((ticks[0].1.action[0] - (-0.8)).abs() < 0.01);
    }

    #[test]
    fn collision_recovers_then_practice_resumes() {
        let mut p = practice();
        let mut states = vec![state(1.0, 0.0, 1.0, 0.0); 3];
        states.push(state(1.0, 0.0, 0.0, 35.0));
        states.extend(vec![state(0.9, 0.0, -1.0, 0.0); 12]);
        let ticks = drive(&mut p, 0.0, &states);
        let hit = &ticks[3];
        assert!(
            hit.0.flags & step_flags::COLLISION != 0 && hit.0.flags & step_flags::TERMINAL != 0
        );
        assert!(
            (hit.0.reward - (0.0 - 0.2 * 35.0)).abs() < 1e-4,
            "{}",
            hit.0.reward
        );
        assert_eq!(hit.1.mode, DriveMode::Recover);
        assert_eq!(hit.1.actuation.speed, -1.0);
        assert!(hit.1.actuation.steering.abs() <= 0.5);
        // One second of reverse, then practice with a new episode.
        let resumed = 4 + ticks[4..]
            .iter()
            .position(|(t, _)| t.policy && t.flags & step_flags::EPISODE_START != 0)
            .unwrap();
        assert_eq!(ticks[resumed].0.reward, 0.0);
        let recovering = ticks[4..resumed]
            .iter()
            .all(|(t, d)| t.flags & step_flags::RECOVERING != 0 && d.mode == DriveMode::Recover);
        assert!(recovering);
        assert_eq!(resumed, 3 + 10, "recovery lasts 1.0 s at 10 Hz");
        assert_eq!(p.collisions(), 1);
    }

    #[test]
    fn stuck_after_three_seconds_without_progress() {
        let mut p = practice();
        let states = vec![state(2.0, 0.0, 0.0, 0.0); 35];
        let ticks = drive(&mut p, 0.0, &states);
        let first = ticks
            .iter()
            .position(|(t, _)| t.flags & step_flags::STUCK != 0)
            .unwrap();
        assert_eq!(first, 30, "stuck once 3 s have passed");
        let t = &ticks[first].0;
        assert!(t.flags & step_flags::TRUNCATED != 0 && t.flags & step_flags::TERMINAL == 0);
        assert!((t.reward + 10.0).abs() < 1e-6);
        assert_eq!(ticks[first].1.mode, DriveMode::Recover);
    }

    #[test]
    fn moving_slowly_is_not_stuck() {
        let mut p = practice();
        let states: Vec<_> = (0..60)
            .map(|i| state(i as f32 * 0.03, 0.0, 0.3, 0.0))
            .collect();
        let ticks = drive(&mut p, 0.0, &states);
        assert!(ticks.iter().all(|(t, _)| t.flags & step_flags::STUCK == 0));
    }

    #[test]
    fn laps_count_at_checkpoint_zero_in_order() {
        let mut p = practice();
        let route = [
            [0.5, 0.0],
            [9.0, 0.5],
            [9.5, 9.0],
            [1.0, 9.5],
            [0.5, 1.0],
            [9.0, 0.5],
        ];
        let states: Vec<_> = route.iter().map(|q| state(q[0], q[1], 1.0, 0.0)).collect();
        let ticks = drive(&mut p, 0.0, &states);
        let reached: Vec<u32> = ticks
            .iter()
            .flat_map(|(t, _)| t.events.iter())
            .filter_map(|e| match e {
                Event::CheckpointReached(i) => Some(*i),
                _ => None,
            })
            .collect();
        assert_eq!(reached, vec![1, 2, 3, 0, 1]);
        assert_eq!(p.laps(), 1);
        let lap = ticks[4].0.events.iter().find_map(|e| match e {
            Event::LapCompleted(n, t) => Some((*n, *t)),
            _ => None,
        });
        assert_eq!(lap.map(|(n, _)| n), Some(1));
        assert!((lap.unwrap().1 - 0.4).abs() < 1e-9);
    }

    #[test]
    fn close_checkpoints_are_reached_one_at_a_time() {
        let c = Config::default();
        let mut p = Practice::new(
            c.controller.clone(),
            c.cars["sim"].clone(),
            vec![[0.0, 0.0], [10.0, 0.0], [12.0, 2.5], [0.0, 10.0]],
            Options::default(),
            1,
        );
        // 3.2 m apart, so 3 m discs would overlap: both reached near (9.8, 0.7).
        assert_eq!(p.goal_radius(), crate::checkpoints::MIN_GOAL_RADIUS_M);
        let route = [[5.0, 0.0], [8.8, 0.3], [9.8, 0.7], [10.5, 1.2], [11.8, 2.4]];
        let states: Vec<_> = route.iter().map(|q| state(q[0], q[1], 1.0, 0.0)).collect();
        let reached: Vec<(usize, u32)> = drive(&mut p, 0.0, &states)
            .iter()
            .enumerate()
            .flat_map(|(k, (t, _))| {
                t.events.iter().filter_map(move |e| match e {
                    Event::CheckpointReached(i) => Some((k, *i)),
                    _ => None,
                })
            })
            .collect();
        assert_eq!(reached, vec![(1, 1), (4, 2)]);
    }

    #[test]
    fn interruption_starts_a_new_episode() {
        let mut p = practice();
        drive(
            &mut p,
            0.0,
            &[state(0.0, 0.0, 0.0, 0.0), state(0.1, 0.0, 1.0, 0.0)],
        );
        p.interrupt();
        let ticks = drive(&mut p, 5.0, &[state(0.2, 0.0, 1.0, 0.0)]);
        assert!(ticks[0].0.flags & step_flags::EPISODE_START != 0);
        assert_eq!(ticks[0].0.reward, 0.0);
    }
}
