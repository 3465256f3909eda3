//! The sensors service on backend "car", as a process: the fake VESC on a pseudo-terminal
//! speaks the VESC protocol, the camera replays MJPEG buffers made from the simulator's
//! renders. Frames and state go onto the bus at the control rate, commands reach the VESC
//! with the configured mapping, silence brakes, and a failing VESC stops the car until it
//! is back. A GStreamer camera, on GStreamer's test source, does the same for frames.

use std::path::Path;
use std::process::{Command as Process, Stdio};
use std::time::{Duration, Instant};

use fastrlap_camera::{Converter, Crop, Format, GstCamera};
use fastrlap_core::bus::{Bus, BusPublisher, BusSubscriber, wait};
use fastrlap_core::launch::ServiceArgs;
use fastrlap_core::messages::{
    CameraFrame, Command, DriveMode, Stamp, StepRecord, TelemetryEvent, TelemetryKind, VehicleState,
};
use fastrlap_e2e::{Guarded, TestCar, bin, root, stop, wait_for_consumers};
use fastrlap_fakes::{FakeGps, FakeUm7, FakeVesc, FakeVescLog, Trouble};
use fastrlap_gps::Protocol;
use fastrlap_sensors::SensorsArgs;
use fastrlap_sim::camera::Camera;
use fastrlap_sim::world::{QueryScratch, World};
use fastrlap_sim::{CameraParams, FRAME_BYTES, FRAME_SIZE, Track};
use fastrlap_vesc::FwVersion;

const PATIENCE: Duration = Duration::from_secs(30);
/// The recorded camera's size: the simulator's renders, doubled.
const CAMERA: usize = 2 * FRAME_SIZE;

/// Ten MJPEG buffers of the simulator's camera driving out of the start of outdoor-d.
fn record_camera(path: &Path) {
    let track = Track::load(root().join("tracks/outdoor-d.toml")).unwrap();
    let start = track.start;
    let world = World::new(track);
    let camera = Camera::new(&world, CameraParams::default());
    let mut bytes = Vec::new();
    let mut frame = vec![0u8; FRAME_BYTES];
    for k in 0..10 {
        let d = 0.2 * k as f64;
        let pose = [
            start[0] + d * start[2].cos(),
            start[1] + d * start[2].sin(),
            start[2],
        ];
        camera.render(&world, pose, k, &mut QueryScratch::default(), &mut frame);
        let mut big = vec![0u8; CAMERA * CAMERA * 3];
        for y in 0..CAMERA {
            for x in 0..CAMERA {
                let src = ((y / 2) * FRAME_SIZE + x / 2) * 3;
                big[(y * CAMERA + x) * 3..][..3].copy_from_slice(&frame[src..src + 3]);
            }
        }
        jpeg_encoder::Encoder::new(&mut bytes, 90)
            .encode(
                &big,
                CAMERA as u16,
                CAMERA as u16,
                jpeg_encoder::ColorType::Rgb,
            )
            .unwrap();
    }
    std::fs::write(path, bytes).unwrap();
}

/// A real car's config on the fakes, for a [`TestCar`] (which gives it a name of its own).
struct RealCar {
    car: TestCar,
    fake: FakeVesc,
}

impl RealCar {
    fn new(tag: &str) -> RealCar {
        let car = TestCar::new(tag);
        let name = &car.name;
        let fw = FwVersion {
            major: 6,
            minor: 2,
            hw_name: "60".into(),
        };
        let fake = FakeVesc::start(&car.path("ttyVESC"), fw, 4200.0).unwrap();
        let frames = car.path("camera.mjpeg");
        record_camera(&frames);
        let r = root();
        std::fs::write(
            &car.config,
            format!(
                "[cars.{name}]\nbackend = \"car\"\n\
                 [cars.{name}.vesc]\nport = {:?}\n\
                 [cars.{name}.imu]\nsource = \"vesc\"\n\
                 [cars.{name}.camera]\ndevice = {:?}\nwidth = {CAMERA}\nheight = {CAMERA}\nfps = 30.0\n\
                 [cars.{name}.pose]\nsource = \"odometry\"\n\
                 [sensors]\ncommand_timeout_ms = 300\n\
                 [onnxruntime]\nlibrary = {:?}\n\
                 [encoder]\nmodel = {:?}\n",
                fake.path(),
                frames,
                r.join(".ort/libonnxruntime.so.1.31.1"),
                r.join("models/encoder.onnx"),
            ),
        )
        .unwrap();
        RealCar { car, fake }
    }

    /// Reads the camera through GStreamer `pipeline` instead of replaying buffers.
    fn with_pipeline(&self, pipeline: &str) {
        let name = &self.car.name;
        let text = std::fs::read_to_string(&self.car.config).unwrap();
        let start = text.find(&format!("[cars.{name}.camera]")).unwrap();
        // The next table's opening bracket.
        let end = start + 1 + text[start + 1..].find("\n[").unwrap() + 1;
        let table = format!(
            "[cars.{name}.camera]\nsource = \"gstreamer\"\npipeline = {pipeline:?}\nwidth = 320\nheight = 240\nfps = 20.0\n"
        );
        std::fs::write(
            &self.car.config,
            format!("{}{table}{}", &text[..start], &text[end..]),
        )
        .unwrap();
    }

    /// Drives the pose from a fake GPS (NMEA) moving east at `speed` instead of odometry.
    fn with_gps(&self, speed: f64) -> FakeGps {
        let gps = FakeGps::start(
            &self.car.path("ttyGPS"),
            Protocol::Nmea,
            37.87,
            -122.27,
            speed,
        )
        .unwrap();
        let name = &self.car.name;
        let text = std::fs::read_to_string(&self.car.config)
            .unwrap()
            .replace("source = \"odometry\"", "source = \"gps-ekf\"");
        std::fs::write(
            &self.car.config,
            format!("{text}[cars.{name}.gps]\nport = {:?}\n", gps.path()),
        )
        .unwrap();
        gps
    }

    /// Takes the IMU from a fake UM7 turning at `yaw_rate` instead of the VESC.
    fn with_um7(&self, yaw_rate: f64) -> FakeUm7 {
        let um7 = FakeUm7::start(&self.car.path("ttyUM7"), yaw_rate).unwrap();
        let name = &self.car.name;
        let text = std::fs::read_to_string(&self.car.config).unwrap().replace(
            &format!("[cars.{name}.imu]\nsource = \"vesc\"\n"),
            &format!(
                "[cars.{name}.imu]\nsource = \"um7\"\nport = {:?}\n",
                um7.path()
            ),
        );
        std::fs::write(&self.car.config, text).unwrap();
        um7
    }

    fn sensors(&self) -> Guarded {
        let args = SensorsArgs {
            track: None,
            ..self.car.sensors("")
        };
        fastrlap_e2e::spawn(
            Process::new(bin(SensorsArgs::BINARY))
                .args(args.to_args())
                .env("RUST_LOG", "info")
                .stdin(Stdio::null()),
        )
    }
}

/// A frame as it arrived, against the pattern the camera shows.
struct FrameCheck {
    at: Instant,
    /// From its capture to the start of its publication (the frame's stamp).
    age_ms: f64,
    equal: bool,
    black: bool,
}

/// A driver on the bus: answers every new frame with a command, or stays silent.
struct Driver {
    bus: Bus,
    frames: BusSubscriber<CameraFrame>,
    states: BusSubscriber<VehicleState>,
    telemetry: BusSubscriber<TelemetryEvent>,
    commands: BusPublisher<Command>,
    seen_frames: Vec<(Stamp, u64)>,
    /// Each frame against `pattern`, where one is set.
    pattern: Option<Vec<u8>>,
    checks: Vec<FrameCheck>,
    seen_states: Vec<VehicleState>,
    events: Vec<TelemetryEvent>,
    last_command: Option<Instant>,
}

impl Driver {
    fn new(name: &str) -> Driver {
        let bus = Bus::open(name, "test-driver").unwrap();
        Driver {
            frames: bus.subscriber().unwrap(),
            states: bus.subscriber().unwrap(),
            telemetry: bus.subscriber_with_buffer(256).unwrap(),
            commands: bus.publisher().unwrap(),
            bus,
            seen_frames: Vec::new(),
            pattern: None,
            checks: Vec::new(),
            seen_states: Vec::new(),
            events: Vec::new(),
            last_command: None,
        }
    }

    /// For up to PATIENCE: takes what arrives, commands (speed, steering) for each new frame
    /// if `command` is given, until `done` holds. Whether it did.
    fn run(&mut self, command: Option<(f32, f32)>, mut done: impl FnMut(&Driver) -> bool) -> bool {
        let waitset = self.bus.waitset().unwrap();
        let _g = waitset.attach_notification(self.frames.listener()).unwrap();
        let start = Instant::now();
        while start.elapsed() < PATIENCE {
            self.frames.clear_events().unwrap();
            while let Some(sample) = self.frames.receive().unwrap() {
                let f = sample.payload();
                let lit = f.rgb.iter().filter(|&&b| b > 0).count() as u64;
                self.seen_frames.push((f.stamp, lit));
                if let Some(pattern) = &self.pattern {
                    self.checks.push(FrameCheck {
                        at: Instant::now(),
                        age_ms: f.stamp.capture_ns.saturating_sub(f.sensor_time_ns) as f64 * 1e-6,
                        equal: f.rgb[..] == pattern[..],
                        black: lit == 0,
                    });
                }
                if let Some((speed, steering)) = command {
                    self.commands
                        .publish(|c, stamp| {
                            *c = Command {
                                stamp,
                                answers: f.stamp,
                                speed,
                                steering,
                                mode: DriveMode::Practice as u32,
                            }
                        })
                        .unwrap();
                    self.last_command = Some(Instant::now());
                }
            }
            while let Some(s) = self.states.receive().unwrap() {
                self.seen_states.push(*s.payload());
            }
            while let Some(e) = self.telemetry.receive().unwrap() {
                self.events.push(*e.payload());
            }
            if done(self) {
                return true;
            }
            wait(&waitset, Duration::from_millis(50)).unwrap();
        }
        false
    }

    fn saw(&self, kind: TelemetryKind) -> usize {
        self.events
            .iter()
            .filter(|e| e.telemetry_kind() == Some(kind))
            .count()
    }
}

fn driving(l: &FakeVescLog, erpm: i32) -> bool {
    l.last_rpm == Some(erpm) && !l.braking
}

#[test]
fn frames_and_state_at_the_control_rate_and_commands_reach_the_vesc() {
    let car = RealCar::new("rate");
    let mut d = Driver::new(&car.car.name);
    let sensors = car.sensors();
    // 1 m/s and 0.1 rad: 4200 ERPM, servo 0.42 - 0.8 x 0.1.
    let fake = &car.fake;
    assert!(
        d.run(Some((1.0, 0.1)), |d| d.seen_frames.len() >= 30
            && driving(&fake.log(), 4200)
            && d.seen_states.iter().any(|s| s.wheel_speed > 0.5)),
        "frames {}, fake {:?}",
        d.seen_frames.len(),
        fake.log()
    );
    let log = fake.log();
    assert!(
        log.last_servo.is_some_and(|s| (s - 0.34).abs() < 1e-3),
        "{log:?}"
    );
    // Frames carry the replayed camera: not black.
    assert!(d.seen_frames.iter().all(|&(_, lit)| lit > 1000));
    // The control rate: states 0.1 s apart on the sensors' clock (on average: this
    // machine may be busy).
    let t: Vec<f64> = d
        .seen_states
        .iter()
        .map(|s| s.sensor_time_ns as f64 * 1e-9)
        .collect();
    assert!(t.windows(2).all(|w| w[1] > w[0]), "state times go forward");
    let mean = (t[t.len() - 1] - t[0]) / (t.len() - 1) as f64;
    assert!((0.07..0.2).contains(&mean), "mean state period {mean:.3} s");
    // The odometry moves forward with the wheels.
    assert!(d.seen_states.last().unwrap().pose[0] > 0.05);

    // Silence on the command topic: the car brakes once the last command is
    // command_timeout_ms old (the VESC driver does it by itself, at its 100 Hz polls).
    let last_command = d.last_command.expect("commands were sent");
    assert!(d.run(None, |_| fake.log().braking), "{:?}", fake.log());
    let braked = fake.log().braking_since.expect("braking");
    eprintln!(
        "braked {:.0} ms after the last command was published (command_timeout_ms 300)",
        braked.duration_since(last_command).as_secs_f64() * 1e3
    );
    stop(sensors, "fastrlap-sensors");
}

#[test]
fn a_failing_vesc_stops_the_car_until_it_is_back() {
    let car = RealCar::new("faults");
    let mut d = Driver::new(&car.car.name);
    let sensors = car.sensors();
    let fake = &car.fake;
    assert!(d.run(Some((0.5, 0.0)), |_| driving(&fake.log(), 2100)));
    for (trouble, round) in [
        (Trouble::Garbage(Duration::from_secs(2)), 1),
        (Trouble::Vanish(Duration::from_secs(5)), 2),
    ] {
        fake.make(trouble);
        assert!(
            d.run(Some((0.5, 0.0)), |d| d.saw(TelemetryKind::DeviceFault)
                >= round),
            "{trouble:?}: no fault reported"
        );
        // Back: the fault clears, the car was braked on the reconnect, and it drives on
        // fresh commands.
        assert!(
            d.run(Some((0.5, 0.0)), |d| d.saw(TelemetryKind::DeviceRecovered)
                >= round),
            "{trouble:?}: never recovered; fake {:?}",
            fake.log()
        );
        assert!(d.run(Some((0.5, 0.0)), |_| driving(&fake.log(), 2100)));
    }
    let fault = d
        .events
        .iter()
        .find(|e| e.telemetry_kind() == Some(TelemetryKind::DeviceFault))
        .unwrap();
    assert!(fault.text().contains("VESC"), "{}", fault.text());
    // The unplug is seen as one (the device hung up), not as a silence.
    assert!(
        d.events
            .iter()
            .any(|e| e.telemetry_kind() == Some(TelemetryKind::DeviceFault)
                && e.text().contains("hung up")),
        "{:?}",
        d.events
            .iter()
            .map(|e| e.text().to_string())
            .collect::<Vec<_>>()
    );
    assert!(fake.log().connections >= 2);
    stop(sensors, "fastrlap-sensors");
}

/// SMPTE colour bars (100%, without the snow of `smpte`), 320x240: a pattern that does not move.
const BARS: &str = "videotestsrc is-live=true pattern=smpte100 ! \
                    video/x-raw,width=320,height=240,framerate=20/1";

/// The bars as the project's own code crops and scales them, from a pipeline of the test's.
fn bars_frame() -> Vec<u8> {
    let description = format!("{BARS} ! videoconvert ! video/x-raw,format=BGRx ! appsink");
    let mut camera = GstCamera::open(&description, 320, 240).unwrap();
    let mut converter =
        Converter::new(Format::Bgrx, 320, 240, Crop::centered_square(320, 240)).unwrap();
    let mut frame = vec![0u8; FRAME_BYTES];
    let (converted, _) = camera
        .newest(Duration::from_secs(10), |rows| {
            converter.frame(rows, &mut frame)
        })
        .unwrap();
    converted.unwrap();
    frame
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

#[test]
fn a_gstreamer_camera_publishes_its_pattern_at_the_control_rate_and_an_error_brakes_until_rebuilt()
{
    let car = RealCar::new("gst");
    // identity fails the stream after 300 buffers: 15 s after each build, mid-run.
    car.with_pipeline(&format!(
        "{BARS} ! identity error-after=300 ! videoconvert ! video/x-raw,format=BGRx ! appsink"
    ));
    let mut d = Driver::new(&car.car.name);
    d.pattern = Some(bars_frame());
    let sensors = car.sensors();
    let fake = &car.fake;
    assert!(
        d.run(Some((0.5, 0.0)), |d| d.checks.iter().any(|c| c.equal)
            && driving(&fake.log(), 2100)),
        "frames {}, fake {:?}",
        d.seen_frames.len(),
        fake.log()
    );
    let start = Instant::now();
    assert!(
        d.run(Some((0.5, 0.0)), |d| d.saw(TelemetryKind::DeviceFault) >= 1),
        "no fault from the pipeline's error"
    );
    let faulted = Instant::now();
    assert!(
        d.run(Some((0.5, 0.0)), |_| fake.log().braking),
        "{:?}",
        fake.log()
    );
    eprintln!(
        "braked {:.0} ms after the fault was seen",
        fake.log()
            .braking_since
            .map_or(0.0, |b| b.saturating_duration_since(faulted).as_secs_f64()
                * 1e3)
    );
    assert!(
        d.run(Some((0.5, 0.0)), |d| d.saw(TelemetryKind::DeviceRecovered)
            >= 1),
        "the pipeline was not rebuilt"
    );
    assert!(d.run(Some((0.5, 0.0)), |_| driving(&fake.log(), 2100)));
    // Thirty seconds of frames in all.
    d.run(Some((0.5, 0.0)), |_| {
        start.elapsed() >= Duration::from_secs(30)
    });

    let fault = d
        .events
        .iter()
        .find(|e| e.telemetry_kind() == Some(TelemetryKind::DeviceFault))
        .unwrap();
    assert!(
        fault.text().contains("camera") && fault.text().contains("identity"),
        "{}",
        fault.text()
    );
    let run: Vec<&FrameCheck> = d.checks.iter().filter(|c| c.at >= start).collect();
    let seconds = start.elapsed().as_secs_f64();
    // Every frame is the bars exactly, or black while the camera is failing.
    assert!(
        run.iter().all(|c| c.equal || c.black),
        "a frame neither the bars nor black"
    );
    let bars: Vec<&&FrameCheck> = run.iter().filter(|c| c.equal).collect();
    // At the control rate (loosely: this machine may be busy).
    let rate = run.len() as f64 / seconds;
    assert!(
        (7.0..=11.0).contains(&rate),
        "{} frames in {seconds:.1} s",
        run.len()
    );
    assert!(
        bars.len() as f64 >= 0.8 * run.len() as f64,
        "{} of {} were the bars",
        bars.len(),
        run.len()
    );
    let mut ages: Vec<f64> = bars.iter().map(|c| c.age_ms).collect();
    let third = ages.len() / 3;
    let median = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        percentile(&v, 0.5)
    };
    let (early, late) = (median(&ages[..third]), median(&ages[ages.len() - third..]));
    ages.sort_by(f64::total_cmp);
    eprintln!(
        "{} frames in {seconds:.1} s ({rate:.1}/s), {} the bars, {} black; age at publication \
         p50 {:.1} ms, p99 {:.1} ms; median of the first third {early:.1} ms, of the last {late:.1} ms",
        run.len(),
        bars.len(),
        run.len() - bars.len(),
        percentile(&ages, 0.5),
        percentile(&ages, 0.99)
    );
    // The newest frame, not a queue: a frame is at most a frame period (50 ms) old when the
    // 10 Hz tick takes it, plus the latency, and that does not grow over the run. (The
    // tick's phase to the camera's frames, so the age within the period, changes when the
    // pipeline is built again.) A queue would age by 50 ms a second at this rate.
    assert!(late < early + 50.0, "ages grew: {early:.1} -> {late:.1} ms");
    assert!(
        percentile(&ages, 0.99) < 150.0,
        "p99 {:.1} ms",
        percentile(&ages, 0.99)
    );
    stop(sensors, "fastrlap-sensors");
}

#[test]
fn a_car_without_camera_or_pose_is_refused_by_name() {
    let real = RealCar::new("missing");
    let car = &real.car;
    let text = std::fs::read_to_string(&car.config).unwrap();
    let cut = text.find(&format!("[cars.{}.camera]", car.name)).unwrap();
    let end = text.find("[sensors]").unwrap();
    std::fs::write(&car.config, format!("{}{}", &text[..cut], &text[end..])).unwrap();
    let out = Process::new(bin(SensorsArgs::BINARY))
        .args(car.args())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("[cars.{}.camera]", car.name))
            && err.contains(&format!("[cars.{}.pose]", car.name)),
        "{err}"
    );
}

/// The onboard loop on the fakes: the encoder and the controller with an actor drive the
/// "car": commands reach the fake VESC, and step records go out to the uplink's topic.
#[test]
fn the_encoder_and_controller_drive_the_car_on_the_fakes() {
    let real = RealCar::new("loop");
    let car = &real.car;
    // Checkpoints ahead of the odometry's origin: the goal-seeking actor drives forward.
    let cp = car.checkpoints(&[[0.0, 0.0], [15.0, 0.0], [15.0, 15.0]]);
    let actor = car.goal_seeking_actor(0.0, 2.0, 1);
    let bus = car.bus("test-loop");
    let steps = bus.subscriber_with_buffer::<StepRecord>(256).unwrap();
    let encoder = car.spawn(&car.encoder());
    let controller = car.spawn(&car.controller(&actor, &cp));
    wait_for_consumers(&bus, PATIENCE);
    let sensors = real.sensors();
    let fake = &real.fake;
    let start = Instant::now();
    let mut records = Vec::new();
    while start.elapsed() < PATIENCE {
        while let Some(s) = steps.receive().unwrap() {
            records.push(*s.payload());
        }
        let log = fake.log();
        if records.len() >= 20 && log.last_rpm.is_some_and(|r| r > 0) && !log.braking {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let log = fake.log();
    assert!(
        log.last_rpm.is_some_and(|r| r > 0) && !log.braking,
        "the actor never drove the VESC: {log:?}"
    );
    assert!(records.len() >= 20, "{} step records", records.len());
    // The records carry the car's own state: its wheel speed, from the VESC.
    assert!(
        records.iter().any(|r| r.proprio.iter().any(|&p| p != 0.0)),
        "proprioception all zero"
    );
    stop(sensors, "fastrlap-sensors");
    stop(controller, "fastrlap-controller");
    stop(encoder, "fastrlap-encoder");
}

/// The paper's outdoor pose: the heading EKF on the GPS. The fake receiver drives east at
/// 1 m/s while the car is commanded 1 m/s: the pose moves east and the heading, learnt from
/// the GPS velocity, points east.
#[test]
fn the_gps_ekf_pose_follows_the_receiver() {
    let real = RealCar::new("gps");
    let _gps = real.with_gps(1.0);
    let mut d = Driver::new(&real.car.name);
    let sensors = real.sensors();
    assert!(
        d.run(Some((1.0, 0.0)), |d| d
            .seen_states
            .last()
            .is_some_and(|s| s.pose[0] > 3.0 && s.wheel_speed > 0.5)),
        "last state {:?}",
        d.seen_states.last().map(|s| (s.pose, s.wheel_speed))
    );
    let s = d.seen_states.last().unwrap();
    assert!(s.pose[1].abs() < 0.5, "north {}", s.pose[1]);
    assert!(s.pose[2].abs() < 0.2, "yaw {}", s.pose[2]);
    stop(sensors, "fastrlap-sensors");
}

/// A UM7 as the IMU: the state carries its gyro, and the odometry turns with it.
#[test]
fn a_um7_is_the_imu_when_configured() {
    let real = RealCar::new("um7");
    let _um7 = real.with_um7(0.3);
    let mut d = Driver::new(&real.car.name);
    let sensors = real.sensors();
    assert!(
        d.run(Some((1.0, 0.0)), |d| d
            .seen_states
            .last()
            .is_some_and(|s| s.pose[2] > 0.3 && s.wheel_speed > 0.5)),
        "last state {:?}",
        d.seen_states
            .last()
            .map(|s| (s.pose, s.gyro, s.wheel_speed))
    );
    let s = d.seen_states.last().unwrap();
    assert!((s.gyro[2] - 0.3).abs() < 1e-3, "gyro {:?}", s.gyro);
    assert!((s.accel[2] - 9.80665).abs() < 1e-3, "accel {:?}", s.accel);
    assert_eq!(
        real.fake.log().get_imu,
        0,
        "the VESC was asked for IMU data"
    );
    stop(sensors, "fastrlap-sensors");
}
