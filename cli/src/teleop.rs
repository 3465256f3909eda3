//! `fastrlap teleop`: a person drives the car through the command topic like any other
//! driver, with a gamepad (the Linux joystick interface) or, in the simulator, the keyboard.
//! Nothing moves unless the deadman is held and the pad keeps speaking; its e-stop button
//! latches the car's e-stop.

use std::io::Read;
use std::os::fd::AsFd;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use fastrlap_core::bus::{Bus, BusPublisher, BusSubscriber, Ipc, WaitSet, Wake, attach, wait};
use fastrlap_core::config::{Backend, Config, TeleopConfig};
use fastrlap_core::launch::CarArgs;
use fastrlap_core::messages::{Command, DriveMode, EstopRequest, EstopSource, VehicleState};
use fastrlap_joystick::Joystick;
use fastrlap_sensors::SensorsArgs;

use crate::procs::Service;

#[derive(Args)]
pub struct TeleopArgs {
    #[command(flatten)]
    pub target: CarArgs,
    /// A simulated car: start its sensors on this track (on the clock). Without it the
    /// car's sensors service must be running already (a real car's systemd unit).
    #[arg(long)]
    pub track: Option<PathBuf>,
    /// The gamepad: a Linux joystick device, or anything delivering its 8-byte js_event
    /// records (a FIFO) [default: the config's [teleop] joystick, /dev/input/js0].
    #[arg(long, conflicts_with = "keyboard")]
    pub joystick: Option<PathBuf>,
    /// Drive from this terminal's keyboard instead (simulator only): w/s or up/down for
    /// speed, a/d or left/right to steer, space to stop, e for the e-stop, q to quit.
    #[arg(long)]
    pub keyboard: bool,
    /// Serve the live view for Foxglove on ADDR:PORT while driving.
    #[arg(long, num_args = 0..=1, default_missing_value = crate::live::DEFAULT_ADDR)]
    pub live: Option<String>,
    /// Seed of the simulator's sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The simulator this many times faster than real time.
    #[arg(long, default_value_t = 1.0)]
    pub time_scale: f64,
    /// Stop after this many seconds (wall time); default: until q, SIGINT or SIGTERM.
    #[arg(long)]
    pub duration_s: Option<f64>,
}

/// What a person asks for at one instant.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Controls {
    /// Throttle and steering in [-1, 1] (steering positive left).
    pub throttle: f32,
    pub steering: f32,
    /// Drive: the deadman is held and the input is alive.
    pub drive: bool,
    /// Why the car is not driven, when it is not.
    pub holding: Option<&'static str>,
    pub estop: bool,
    pub record: bool,
    pub quit: bool,
}

/// A gamepad or the keyboard.
pub enum Input {
    Pad {
        pad: Joystick,
        settings: TeleopConfig,
    },
    Keyboard(Keyboard),
}

fn deadzone(v: f32, zone: f32) -> f32 {
    if v.abs() <= zone {
        0.0
    } else {
        // Rescaled so that the edge of the dead zone is 0 and full travel still 1.
        v.signum() * (v.abs() - zone) / (1.0 - zone)
    }
}

impl Input {
    /// The configured input: the keyboard if asked for, else the gamepad at `joystick`.
    pub fn open(
        settings: &TeleopConfig,
        joystick: Option<PathBuf>,
        keyboard: bool,
    ) -> Result<Input> {
        if keyboard {
            return Ok(Input::Keyboard(Keyboard::start()?));
        }
        let path = joystick.unwrap_or_else(|| settings.joystick.clone());
        tracing::info!(
            pad = %path.display(),
            deadman = settings.deadman_button,
            record = settings.record_button,
            estop = settings.estop_button,
            throttle_axis = settings.throttle_axis,
            steering_axis = settings.steering_axis,
            "gamepad: hold the deadman to drive"
        );
        Ok(Input::Pad {
            pad: Joystick::open(&path),
            settings: settings.clone(),
        })
    }

    pub fn controls(&self, now: Instant) -> Controls {
        match self {
            Input::Pad { pad, settings } => {
                let s = pad.state();
                let fresh = s.fresh(now, Duration::from_millis(settings.silence_ms));
                let sign = |invert: bool| if invert { -1.0 } else { 1.0 };
                let holding = if !s.connected {
                    Some("no gamepad")
                } else if !fresh {
                    Some("the gamepad is silent")
                } else if !s.button(settings.deadman_button) {
                    Some("deadman released")
                } else {
                    None
                };
                Controls {
                    throttle: sign(settings.invert_throttle)
                        * deadzone(s.axis(settings.throttle_axis), settings.deadzone),
                    steering: sign(settings.invert_steering)
                        * deadzone(s.axis(settings.steering_axis), settings.deadzone),
                    drive: holding.is_none(),
                    holding,
                    estop: s.button(settings.estop_button),
                    record: fresh && s.button(settings.record_button),
                    quit: false,
                }
            }
            Input::Keyboard(k) => k.controls(),
        }
    }
}

/// Keys read from a terminal in raw mode by a thread; each press nudges the speed or the
/// steering, space stops.
pub struct Keyboard {
    state: Arc<Mutex<Controls>>,
    _raw: Option<RawTerminal>,
}

/// Restores the terminal's settings when dropped.
struct RawTerminal {
    saved: nix::sys::termios::Termios,
}

impl Drop for RawTerminal {
    fn drop(&mut self) {
        let _ = nix::sys::termios::tcsetattr(
            std::io::stdin().as_fd(),
            nix::sys::termios::SetArg::TCSANOW,
            &self.saved,
        );
    }
}

/// One press of a speed or steering key moves it this much.
const KEY_STEP: f32 = 0.2;

impl Keyboard {
    fn start() -> Result<Keyboard> {
        use nix::sys::termios;
        let stdin = std::io::stdin();
        // Raw mode where stdin is a terminal; piped keys (a script) work as they are.
        let raw = match termios::tcgetattr(stdin.as_fd()) {
            Ok(saved) => {
                let mut t = saved.clone();
                termios::cfmakeraw(&mut t);
                // Keep output processing so log lines still start at the left margin.
                t.output_flags |= termios::OutputFlags::OPOST;
                termios::tcsetattr(stdin.as_fd(), termios::SetArg::TCSANOW, &t)
                    .context("cannot put the terminal in raw mode")?;
                Some(RawTerminal { saved })
            }
            Err(_) => None,
        };
        let state = Arc::new(Mutex::new(Controls {
            drive: true,
            ..Controls::default()
        }));
        let shared = state.clone();
        std::thread::Builder::new()
            .name("keyboard".into())
            .spawn(move || {
                let mut keys = Vec::new();
                let mut buf = [0u8; 16];
                let mut stdin = std::io::stdin();
                loop {
                    let n = match stdin.read(&mut buf) {
                        Ok(0) | Err(_) => {
                            fastrlap_serial::lock(&shared).quit = true;
                            return;
                        }
                        Ok(n) => n,
                    };
                    keys.extend_from_slice(&buf[..n]);
                    let mut c = fastrlap_serial::lock(&shared);
                    keys = press(&mut c, &keys);
                }
            })
            .context("cannot start the keyboard thread")?;
        eprintln!(
            "keyboard: w/s or up/down speed, a/d or left/right steer, space stop, e e-stop, \
             r record, q quit\r"
        );
        Ok(Keyboard { state, _raw: raw })
    }

    /// The keys' state; an e-stop key press is reported once.
    fn controls(&self) -> Controls {
        let mut c = fastrlap_serial::lock(&self.state);
        let now = *c;
        c.estop = false;
        now
    }
}

/// Applies the key presses in `keys` to `c`; returns what is left of an escape sequence
/// cut in the middle.
pub fn press(c: &mut Controls, keys: &[u8]) -> Vec<u8> {
    let nudge = |v: &mut f32, by: f32| *v = (*v + by).clamp(-1.0, 1.0);
    let mut i = 0;
    while i < keys.len() {
        let (key, len) = match &keys[i..] {
            [0x1b, b'[', k, ..] => (*k | 0x80, 3),
            [0x1b] | [0x1b, b'['] => return keys[i..].to_vec(),
            [k, ..] => (*k, 1),
            [] => break,
        };
        match key {
            b'w' | b'W' | 0xc1 => nudge(&mut c.throttle, KEY_STEP),
            b's' | b'S' | 0xc2 => nudge(&mut c.throttle, -KEY_STEP),
            b'a' | b'A' | 0xc4 => nudge(&mut c.steering, KEY_STEP),
            b'd' | b'D' | 0xc3 => nudge(&mut c.steering, -KEY_STEP),
            b' ' => {
                c.throttle = 0.0;
                c.steering = 0.0;
            }
            b'e' | b'E' => c.estop = true,
            b'r' | b'R' => c.record = !c.record,
            b'q' | b'Q' | 0x03 => c.quit = true,
            _ => {}
        }
        i += len;
    }
    Vec::new()
}

/// Drives the car from an [`Input`]: one command per new state, a stop whenever the
/// input does not say drive, an e-stop request while the e-stop is asked for and the car
/// does not show it latched.
pub struct Teleop {
    input: Input,
    max_speed: f32,
    max_steering: f32,
    source: EstopSource,
    commands: BusPublisher<Command>,
    estops: BusPublisher<EstopRequest>,
    /// The newest state seen.
    pub state: Option<VehicleState>,
    holding: Option<&'static str>,
    estop_pending: bool,
    /// What the input asked for last.
    pub controls: Controls,
}

impl Teleop {
    pub fn new(bus: &Bus, config: &Config, car: &str, input: Input) -> Result<Teleop> {
        let car_config = config.car(car)?;
        if matches!(input, Input::Keyboard(_)) && car_config.backend != Backend::Sim {
            bail!(
                "car {car:?} is a real car: drive it with a gamepad (its deadman stops the car \
                 when released), not the keyboard"
            );
        }
        let source = match input {
            Input::Pad { .. } => EstopSource::Pad,
            Input::Keyboard(_) => EstopSource::Keyboard,
        };
        Ok(Teleop {
            input,
            max_speed: config.teleop.max_speed.min(car_config.max_speed),
            max_steering: car_config.max_steering,
            source,
            commands: bus.publisher()?,
            estops: bus.publisher()?,
            state: None,
            holding: Some("starting"),
            estop_pending: false,
            controls: Controls::default(),
        })
    }

    /// Takes new states and answers the newest; with none new, stops at once when the
    /// input has just stopped saying drive. Returns whether a new state arrived.
    pub fn tick(&mut self, states: &BusSubscriber<VehicleState>) -> Result<bool> {
        states.clear_events()?;
        let mut fresh_state = false;
        while let Some(s) = states.receive()? {
            self.state = Some(*s.payload());
            fresh_state = true;
        }
        let c = self.input.controls(Instant::now());
        self.controls = c;
        let Some(state) = self.state else {
            return Ok(false);
        };
        // Asked once, the e-stop is requested until a state shows it latched.
        let newly = c.estop && !self.estop_pending;
        if newly {
            tracing::warn!("e-stop asked from the {}", self.source.name());
        }
        self.estop_pending |= c.estop;
        if state.estop != 0 {
            self.estop_pending = false;
        }
        if self.estop_pending && (fresh_state || newly) {
            self.estops.publish(|r, stamp| {
                *r = EstopRequest::new(true, self.source, "teleop");
                r.stamp = stamp;
            })?;
        }
        let holding = if state.estop != 0 {
            Some("e-stop latched")
        } else {
            c.holding
        };
        if holding != self.holding {
            match holding {
                Some(why) => tracing::warn!("{why}: stop"),
                None => tracing::info!("driving"),
            }
        }
        let changed = holding != self.holding;
        self.holding = holding;
        if !(fresh_state || changed) {
            return Ok(false);
        }
        let (speed, steering, mode) = match holding {
            None => (
                c.throttle * self.max_speed,
                c.steering * self.max_steering,
                DriveMode::Teleop,
            ),
            Some(_) => (0.0, 0.0, DriveMode::Stop),
        };
        self.commands.publish(|cmd, stamp| {
            *cmd = Command {
                stamp,
                answers: state.stamp,
                speed,
                steering,
                mode: mode as u32,
            }
        })?;
        Ok(fresh_state)
    }
}

impl Teleop {
    /// The last word is a stop.
    pub fn stop(&mut self) -> Result<()> {
        if let Some(state) = self.state {
            self.commands.publish(|cmd, stamp| {
                *cmd = Command {
                    stamp,
                    answers: state.stamp,
                    speed: 0.0,
                    steering: 0.0,
                    mode: DriveMode::Stop as u32,
                }
            })?;
        }
        Ok(())
    }
}

/// Wakes on new states, or after `most` at the latest (the pad's silence counts between
/// states too). False when termination was requested.
pub fn wait_input(bus: &Bus, waitset: &WaitSet<Ipc>, most: Duration) -> Result<bool> {
    Ok(wait(waitset, most)? != Wake::Terminate && !bus.termination_requested())
}

/// How often the teleop loop looks at the input between states.
pub const INPUT_EVERY: Duration = Duration::from_millis(20);

/// Where a person drives from.
pub struct Setting<'a> {
    pub target: &'a CarArgs,
    /// A simulated car's course: its sensors (the simulator) are started for it on the
    /// clock. None drives the car's running sensors service.
    pub track: Option<&'a Path>,
    pub seed: u64,
    pub time_scale: f64,
    /// Serve the live view (fastrlap-bridge) on this address.
    pub live: Option<&'a str>,
}

/// Starts the services a person driving `setting.target.car` needs beside the car's own. A real
/// car drives where it is: a track for it is refused.
pub fn launch_beside(config: &Config, setting: &Setting) -> Result<Vec<Service>> {
    let mut services = Vec::new();
    match (setting.track, config.car(&setting.target.car)?.backend) {
        (Some(track), Backend::Sim) => {
            crate::load_track(track)?;
            services.push(Service::launch(&SensorsArgs {
                target: setting.target.clone(),
                track: Some(track.to_path_buf()),
                seed: setting.seed,
                lockstep: false,
                time_scale: setting.time_scale,
                driver: None,
                laps: None,
                duration: None,
                wait_for_trainer: false,
            })?);
        }
        (Some(_), Backend::Car) => bail!(
            "car {:?} is a real car: it drives where it is (leave out --track)",
            &setting.target.car
        ),
        (None, _) => {
            tracing::info!(car = %&setting.target.car, "driving the car's running sensors service")
        }
    }
    if let Some(addr) = setting.live {
        services.push(crate::live::launch(&setting.target.car, addr, None)?);
    }
    Ok(services)
}

pub fn run(args: TeleopArgs) -> Result<()> {
    let config = args.target.load()?;
    if !(args.time_scale > 0.0 && args.time_scale.is_finite()) {
        bail!("--time-scale must be > 0");
    }
    let mut services = launch_beside(
        &config,
        &Setting {
            target: &args.target,
            track: args.track.as_deref(),
            seed: args.seed,
            time_scale: args.time_scale,
            live: args.live.as_deref(),
        },
    )?;
    let bus = Bus::open(&args.target.car, "fastrlap-teleop")?;
    let input = Input::open(&config.teleop, args.joystick.clone(), args.keyboard)?;
    let mut teleop = Teleop::new(&bus, &config, &args.target.car, input)?;
    let states = bus.subscriber()?;
    let waitset = bus.waitset()?;
    let _guard = attach(&waitset, [states.listener()])?;
    let start = Instant::now();
    let mut last_note = Instant::now();
    loop {
        teleop.tick(&states)?;
        if teleop.controls.quit {
            tracing::info!("quit");
            break;
        }
        if args
            .duration_s
            .is_some_and(|d| start.elapsed().as_secs_f64() >= d)
        {
            break;
        }
        for s in &mut services {
            if let Some(status) = s.try_wait()? {
                bail!("a service this teleop started ended ({status})");
            }
        }
        if last_note.elapsed() >= Duration::from_secs(5) {
            match teleop.state {
                Some(s) => tracing::info!(
                    wheel_speed = s.wheel_speed,
                    estop = s.estop != 0,
                    "teleop: {}",
                    teleop.holding.unwrap_or("driving")
                ),
                None => tracing::info!("teleop: no state from the car's sensors yet"),
            }
            last_note = Instant::now();
        }
        if !wait_input(&bus, &waitset, INPUT_EVERY)? {
            tracing::info!("termination requested");
            break;
        }
    }
    teleop.stop()?;
    for mut s in services {
        s.stop(Duration::from_secs(10))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Letters and arrows nudge, space stops, an escape sequence cut in two is finished
    /// by the next read.
    #[test]
    fn keys_nudge_and_space_stops() {
        let mut c = Controls::default();
        assert!(press(&mut c, b"ww").is_empty());
        assert!((c.throttle - 0.4).abs() < 1e-6);
        let rest = press(&mut c, b"a\x1b[");
        assert!((c.steering - 0.2).abs() < 1e-6);
        assert_eq!(rest, b"\x1b[");
        let mut keys = rest;
        keys.push(b'C');
        assert!(press(&mut c, &keys).is_empty());
        assert!(c.steering.abs() < 1e-6);
        press(&mut c, b" ");
        assert_eq!((c.throttle, c.steering), (0.0, 0.0));
        press(&mut c, b"er");
        assert!(c.estop && c.record && !c.quit);
        press(&mut c, b"\x03");
        assert!(c.quit);
    }

    #[test]
    fn the_dead_zone_keeps_full_travel() {
        assert_eq!(deadzone(0.04, 0.05), 0.0);
        assert!((deadzone(1.0, 0.05) - 1.0).abs() < 1e-6);
        assert!((deadzone(-1.0, 0.05) + 1.0).abs() < 1e-6);
        assert!(deadzone(0.5, 0.05) < 0.5);
    }
}
