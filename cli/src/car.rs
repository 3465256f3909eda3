//! Bringing up a real car: `fastrlap car probe` opens each configured device and says what
//! answered; `fastrlap car drive` spins the wheels (off the ground) through the same driver
//! the car backend uses, to check and calibrate the speed and steering mapping;
//! `fastrlap car camera` writes the frame the encoder would see, to aim and crop the camera.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use fastrlap_core::config::{CameraConfig, CameraSource, Config, ImuSource};
use fastrlap_core::launch::CarArgs;
use fastrlap_gps::Gps;
use fastrlap_imu::um7::Um7;
use fastrlap_sensors::camera::{Camera, Watched};
use fastrlap_sensors::car::{check_camera, gps_settings, um7_settings, vesc_settings};
use fastrlap_vesc::{Setpoint, Vesc};
use serde::Serialize;

/// How long a device has to answer before it counts as missing.
const ANSWER_WITHIN: Duration = Duration::from_secs(3);
/// How long rates are measured over.
const MEASURE_FOR: Duration = Duration::from_secs(1);

#[derive(Subcommand)]
pub enum CarCommand {
    /// Open each configured device and report what it found: firmware, rates, errors per
    /// device. The VESC is held braked meanwhile. Exit 1 if a device did not answer.
    Probe(ProbeArgs),
    /// The wheels-off-the-ground test: command a speed and steering angle through the VESC
    /// driver at the control rate, print the wheel speed read back each second, then brake.
    Drive(DriveArgs),
    /// Write what the encoder would see: the camera's newest frame, cropped and scaled to
    /// 128x128 as the sensors service does, as a PNG, to aim the camera and set its crop.
    /// Stop the car's sensors service first: a V4L2 device has one reader.
    Camera(CameraArgs),
}

#[derive(Args)]
#[command(mut_arg("car", |a| a.default_value("car")))]
pub struct CameraArgs {
    #[command(flatten)]
    car: CarArgs,
    /// The PNG to write (the last frame read).
    #[arg(long, default_value = "frame.png")]
    out: PathBuf,
    /// Keep reading for this long and report the frames: their rate, their age when read,
    /// and the camera's faults and recoveries (a camera that fails is opened again, as the
    /// sensors service does).
    #[arg(long)]
    seconds: Option<f64>,
    /// With --seconds: print one JSON object (source, caps, seconds, frames, fps,
    /// age_p50_ms, age_max_ms, faults, recoveries, last_error).
    #[arg(long, requires = "seconds")]
    json: bool,
}

/// What `car camera --seconds` saw.
#[derive(Serialize)]
struct CameraWatch {
    source: String,
    #[serde(flatten)]
    watched: Watched,
}

#[derive(Args)]
#[command(mut_arg("car", |a| a.default_value("car")))]
pub struct ProbeArgs {
    #[command(flatten)]
    car: CarArgs,
    /// Print JSON (keys vesc.fw_version, vesc.hw_name, vesc.values_hz, imu.rate_hz,
    /// camera.caps, camera.fps, ...).
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
#[command(mut_arg("car", |a| a.default_value("car")))]
pub struct DriveArgs {
    #[command(flatten)]
    car: CarArgs,
    /// Wheel speed, m/s (negative reverses); at most the car's max_speed.
    #[arg(long, allow_negative_numbers = true)]
    speed: f64,
    /// Steering angle, rad (positive left); at most the car's max_steering.
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.0)]
    steer: f64,
    /// How long to drive, s (at most 60).
    #[arg(long)]
    seconds: f64,
}

pub fn run(command: CarCommand) -> Result<()> {
    match command {
        CarCommand::Probe(args) => probe(args),
        CarCommand::Drive(args) => drive(args),
        CarCommand::Camera(args) => camera(args),
    }
}

fn camera(args: CameraArgs) -> Result<()> {
    let (_, car) = load(&args.car)?;
    let name = &args.car.car;
    let Some(c) = &car.camera else {
        bail!("car {name:?} has no [cars.{name}.camera] table");
    };
    let mut camera = Camera::open(name, c)?;
    let mut rgb = vec![0u8; fastrlap_core::messages::FRAME_BYTES];
    camera.frame(&mut rgb)?;
    let side = fastrlap_core::messages::FRAME_SIZE as u32;
    let watch = match args.seconds {
        Some(s) if !(s.is_finite() && s > 0.0 && s <= 3600.0) => {
            bail!("--seconds must be within (0, 3600], got {s}")
        }
        Some(s) => Some(CameraWatch {
            source: camera_source(c),
            watched: camera.watch(Duration::from_secs_f64(s), &mut rgb),
        }),
        None => None,
    };
    crate::picture::write_png(&args.out, side, side, &rgb)?;
    match watch {
        Some(w) if args.json => println!("{}", serde_json::to_string(&w)?),
        Some(w) => println!(
            "{}: {} frames in {:.1} s ({:.1} frames/s), {:.1} ms old when read (median; {:.1} at most), \
             {} faults, {} recoveries{}; the last frame in {}",
            w.source,
            w.watched.frames,
            w.watched.seconds,
            w.watched.fps,
            w.watched.age_p50_ms,
            w.watched.age_max_ms,
            w.watched.faults,
            w.watched.recoveries,
            w.watched
                .last_error
                .map(|e| format!(" (last: {e})"))
                .unwrap_or_default(),
            args.out.display()
        ),
        None => println!(
            "wrote {} ({side}x{side}, what the encoder sees of {})",
            args.out.display(),
            camera_source(c)
        ),
    }
    Ok(())
}

#[derive(Serialize)]
struct VescReport {
    port: PathBuf,
    ok: bool,
    fw_version: Option<String>,
    hw_name: Option<String>,
    values_hz: Option<f64>,
    battery_v: Option<f64>,
    error: Option<String>,
}

#[derive(Serialize)]
struct ImuReport {
    source: &'static str,
    ok: bool,
    rate_hz: Option<f64>,
    error: Option<String>,
}

#[derive(Serialize)]
struct GpsReport {
    port: PathBuf,
    ok: bool,
    /// A valid position solution was seen.
    fix: bool,
    satellites: Option<u8>,
    rate_hz: Option<f64>,
    error: Option<String>,
}

#[derive(Serialize)]
struct CameraReport {
    /// `v4l2 /dev/video0` or `gstreamer csi` (or the pipeline).
    source: String,
    ok: bool,
    /// What was negotiated (GStreamer's caps; V4L2's format and size).
    caps: Option<String>,
    /// Distinct frames a second, measured.
    fps: Option<f64>,
    error: Option<String>,
}

/// What reads the camera, in words: `v4l2 /dev/video0`, `gstreamer csi`.
pub(crate) fn camera_source(c: &CameraConfig) -> String {
    match c.source {
        CameraSource::V4l2 => format!("v4l2 {}", c.device.display()),
        CameraSource::Gstreamer => format!("gstreamer {}", c.pipeline.as_deref().unwrap_or("")),
    }
}

#[derive(Serialize)]
struct ProbeReport {
    car: String,
    vesc: VescReport,
    #[serde(skip_serializing_if = "Option::is_none")]
    imu: Option<ImuReport>,
    #[serde(skip_serializing_if = "Option::is_none")]
    gps: Option<GpsReport>,
    #[serde(skip_serializing_if = "Option::is_none")]
    camera: Option<CameraReport>,
}

fn load(args: &CarArgs) -> Result<(Config, fastrlap_core::config::CarConfig)> {
    let config = args.load()?;
    let car = config.car(&args.car)?.clone();
    Ok((config, car))
}

fn probe(args: ProbeArgs) -> Result<()> {
    let (_, car) = load(&args.car)?;
    let settings = vesc_settings(&args.car.car, &car)?;
    let imu_source = car.imu.clone().unwrap_or_default().source;
    let vesc = Vesc::start(settings.clone())?;
    let gps = match &car.gps {
        Some(_) => Some((
            gps_settings(&args.car.car, &car)?,
            Gps::start(gps_settings(&args.car.car, &car)?)?,
        )),
        None => None,
    };
    let um7 = match um7_settings(&args.car.car, &car)? {
        Some(s) => Some(Um7::start(s)?),
        None => None,
    };
    let gps_before = gps.as_ref().map(|(_, g)| {
        g.wait_for_fix(ANSWER_WITHIN);
        (g.status().fixes, Instant::now())
    });
    let mut report = ProbeReport {
        car: args.car.car.clone(),
        vesc: VescReport {
            port: settings.port.clone(),
            ok: false,
            fw_version: None,
            hw_name: None,
            values_hz: None,
            battery_v: None,
            error: None,
        },
        imu: None,
        gps: None,
        camera: car
            .camera
            .as_ref()
            .map(|c| match check_camera(&args.car.car, &car) {
                Ok(delivered) => CameraReport {
                    source: camera_source(c),
                    ok: true,
                    caps: Some(delivered.caps),
                    fps: Some(delivered.fps),
                    error: None,
                },
                Err(e) => CameraReport {
                    source: camera_source(c),
                    ok: false,
                    caps: None,
                    fps: None,
                    error: Some(format!("{e:#}")),
                },
            }),
    };
    if vesc.wait_connected(ANSWER_WITHIN) {
        let before = vesc.status();
        let started = Instant::now();
        std::thread::sleep(MEASURE_FOR);
        let after = vesc.status();
        let seconds = started.elapsed().as_secs_f64();
        let rate = |a: u64, b: u64| (b - a) as f64 / seconds;
        let fw = after.fw.clone();
        report.vesc.ok = after.link.connected;
        report.vesc.fw_version = fw.as_ref().map(|f| f.to_string());
        report.vesc.hw_name = fw.map(|f| f.hw_name);
        report.vesc.values_hz = Some(rate(before.values_received, after.values_received));
        report.vesc.battery_v = after.values.map(|(v, _)| v.v_in);
        if !after.link.connected {
            report.vesc.error = after.link.last_fault.clone();
        }
        if imu_source == ImuSource::Vesc {
            let hz = rate(before.imu_received, after.imu_received);
            let error = if !after.link.connected {
                Some("the VESC went away while measuring".to_string())
            } else if hz == 0.0 {
                Some("the VESC answered no COMM_GET_IMU_DATA (no IMU fitted?)".to_string())
            } else {
                None
            };
            report.imu = Some(ImuReport {
                source: "vesc",
                ok: error.is_none(),
                rate_hz: Some(hz),
                error,
            });
        }
    } else {
        let status = vesc.status();
        report.vesc.error = Some(
            status
                .link
                .last_fault
                .unwrap_or_else(|| format!("no answer within {ANSWER_WITHIN:?}")),
        );
        if imu_source == ImuSource::Vesc {
            report.imu = Some(ImuReport {
                source: "vesc",
                ok: false,
                rate_hz: None,
                error: Some("the VESC did not answer".into()),
            });
        }
    }
    drop(vesc);
    if let Some(um7) = &um7 {
        let before = um7.status().samples;
        let started = Instant::now();
        std::thread::sleep(MEASURE_FOR);
        let status = um7.status();
        let hz = (status.samples - before) as f64 / started.elapsed().as_secs_f64();
        let error = if !status.link.connected {
            Some(
                status
                    .link
                    .last_fault
                    .unwrap_or_else(|| "no gyro and acceleration broadcasts".into()),
            )
        } else {
            None
        };
        report.imu = Some(ImuReport {
            source: "um7",
            ok: error.is_none(),
            rate_hz: Some(hz),
            error,
        });
    }
    drop(um7);
    if let (Some((settings, g)), Some((before, since))) = (&gps, gps_before) {
        let elapsed = since.elapsed();
        if elapsed < MEASURE_FOR {
            std::thread::sleep(MEASURE_FOR - elapsed);
        }
        let status = g.status();
        let hz = (status.fixes - before) as f64 / since.elapsed().as_secs_f64();
        let fix = status.fix.map(|(f, _)| f);
        let error = if !status.link.connected {
            Some(
                status
                    .link
                    .last_fault
                    .unwrap_or_else(|| format!("nothing readable within {ANSWER_WITHIN:?}")),
            )
        } else if hz == 0.0 {
            Some("no position solutions (GGA or NAV-PVT) arrive".into())
        } else {
            None
        };
        report.gps = Some(GpsReport {
            port: settings.port.clone(),
            ok: error.is_none(),
            fix: fix.is_some_and(|f| f.valid),
            satellites: fix.map(|f| f.satellites),
            rate_hz: Some(hz),
            error,
        });
    }
    drop(gps);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_probe(&report);
    }
    let all_ok = report.vesc.ok
        && report.imu.as_ref().is_none_or(|i| i.ok)
        && report.gps.as_ref().is_none_or(|g| g.ok)
        && report.camera.as_ref().is_none_or(|c| c.ok);
    if !all_ok {
        bail!("car {:?}: a device did not answer (see above)", report.car);
    }
    Ok(())
}

fn print_probe(r: &ProbeReport) {
    println!("car {:?}", r.car);
    let v = &r.vesc;
    match &v.error {
        None => println!(
            "  vesc  {}: firmware {}, hardware {:?}, values at {:.1} Hz, battery {:.1} V",
            v.port.display(),
            v.fw_version.as_deref().unwrap_or("?"),
            v.hw_name.as_deref().unwrap_or("?"),
            v.values_hz.unwrap_or(0.0),
            v.battery_v.unwrap_or(0.0)
        ),
        Some(e) => println!("  vesc  {}: FAILED: {e}", v.port.display()),
    }
    if let Some(i) = &r.imu {
        match &i.error {
            None => println!("  imu   {}: {:.1} Hz", i.source, i.rate_hz.unwrap_or(0.0)),
            Some(e) => println!("  imu   {}: FAILED: {e}", i.source),
        }
    }
    if let Some(g) = &r.gps {
        match &g.error {
            None => println!(
                "  gps   {}: {} ({} satellites), solutions at {:.1} Hz",
                g.port.display(),
                if g.fix { "fix" } else { "NO FIX" },
                g.satellites.unwrap_or(0),
                g.rate_hz.unwrap_or(0.0)
            ),
            Some(e) => println!("  gps   {}: FAILED: {e}", g.port.display()),
        }
    }
    if let Some(c) = &r.camera {
        match &c.error {
            None => println!(
                "  camera {}: {}, {:.1} frames/s measured",
                c.source,
                c.caps.as_deref().unwrap_or("?"),
                c.fps.unwrap_or(0.0)
            ),
            Some(e) => println!("  camera {}: FAILED: {e}", c.source),
        }
    }
}

fn drive(args: DriveArgs) -> Result<()> {
    let (config, car) = load(&args.car)?;
    let name = &args.car.car;
    if !(args.seconds > 0.0 && args.seconds <= 60.0) {
        bail!("--seconds must be in (0, 60], got {}", args.seconds);
    }
    let max_speed = f64::from(car.max_speed);
    if !args.speed.is_finite() || args.speed.abs() > max_speed {
        bail!(
            "--speed {} is beyond the car's max_speed ({max_speed} m/s in [cars.{name}])",
            args.speed
        );
    }
    let max_steering = f64::from(car.max_steering);
    if !args.steer.is_finite() || args.steer.abs() > max_steering {
        bail!(
            "--steer {} is beyond the car's max_steering ({max_steering} rad in [cars.{name}])",
            args.steer
        );
    }
    // Ctrl-C brakes the car instead of killing the process mid-command.
    let signals = crate::procs::termination_signals()?;
    let settings = vesc_settings(name, &car)?;
    let vesc = Vesc::start(settings.clone())?;
    if !vesc.wait_connected(ANSWER_WITHIN) {
        let fault = vesc.status().link.last_fault;
        bail!(
            "the VESC on {} did not answer within {ANSWER_WITHIN:?}{}",
            settings.port.display(),
            fault.map(|f| format!(": {f}")).unwrap_or_default()
        );
    }
    let fw = vesc.status().fw.map(|f| f.to_string()).unwrap_or_default();
    println!(
        "VESC on {} (firmware {fw}): {:.2} m/s = {} ERPM, steering {:.3} rad = servo {:.3}, for {:.1} s; Ctrl-C brakes",
        settings.port.display(),
        args.speed,
        settings.erpm(args.speed),
        args.steer,
        settings.servo(args.steer),
        args.seconds
    );
    let period = Duration::from_secs_f64(1.0 / config.sensors.rate_hz);
    let setpoint = Setpoint::Drive {
        speed: args.speed,
        steering: args.steer,
    };
    let start = Instant::now();
    let mut next_print = 1.0;
    let mut stopped_by_signal = false;
    let mut lost = false;
    while start.elapsed().as_secs_f64() < args.seconds {
        if signals.read_signal()?.is_some() {
            stopped_by_signal = true;
            break;
        }
        vesc.set(setpoint);
        std::thread::sleep(period);
        let t = start.elapsed().as_secs_f64();
        let status = vesc.status();
        if !status.link.connected && !lost {
            println!(
                "{t:.1} s: VESC lost ({}); the driver reconnects and brakes until commanded again",
                status.link.last_fault.as_deref().unwrap_or("no answer")
            );
        }
        lost = !status.link.connected;
        if t >= next_print {
            print_wheel(t, &vesc, &settings);
            next_print += 1.0;
        }
    }
    vesc.set(Setpoint::Brake);
    let braking = Instant::now();
    while braking.elapsed() < Duration::from_millis(500) {
        vesc.set(Setpoint::Brake);
        std::thread::sleep(period);
    }
    print_wheel(start.elapsed().as_secs_f64(), &vesc, &settings);
    drop(vesc);
    if stopped_by_signal {
        println!("stopped by a signal: braked");
    } else {
        println!("done: braked");
    }
    Ok(())
}

fn print_wheel(t: f64, vesc: &Vesc, settings: &fastrlap_vesc::VescSettings) {
    match vesc.status().values {
        Some((v, at)) if at.elapsed() < Duration::from_millis(500) => println!(
            "{t:.1} s: wheel {:+.2} m/s ({:+.0} ERPM), battery {:.1} V",
            settings.speed(v.erpm),
            v.erpm,
            v.v_in
        ),
        _ => println!("{t:.1} s: no wheel speed from the VESC"),
    }
}
