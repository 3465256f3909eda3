//! Plays a car's devices on pseudo-terminals, to rehearse `fastrlap car probe` and `fastrlap
//! car drive` (or the sensors service) without hardware.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use clap::{Parser, Subcommand};
use fastrlap_fakes::{FakeGps, FakeUm7, FakeVesc, Trouble};
use fastrlap_gps::Protocol;
use fastrlap_vesc::FwVersion;

#[derive(Parser)]
#[command(
    name = "fastrlap-fake-devices",
    version,
    about = "Fake car devices on pseudo-terminals, speaking each device's real protocol",
    long_about = "Fake car devices on pseudo-terminals, speaking each device's real protocol. \
        Each fake appears at a path (a symlink to its pseudo-terminal) that a config's port \
        names, logs what it receives once a second, and runs until Ctrl-C."
)]
struct Cli {
    #[command(subcommand)]
    device: Device,
}

#[derive(Subcommand)]
enum Device {
    /// A VESC (firmware 6.02, hardware "60"): SET_RPM, SET_SERVO_POS, SET_CURRENT_BRAKE,
    /// ALIVE, GET_VALUES_SELECTIVE, GET_IMU_DATA, FW_VERSION.
    Vesc {
        /// Where the device appears.
        #[arg(long, default_value = "/tmp/fastrlap-fake-vesc")]
        link: PathBuf,
        /// Electrical RPM per m/s of the modelled car (for its accelerometer).
        #[arg(long, default_value_t = 4200.0)]
        erpm_per_mps: f64,
        /// After this many seconds, answer only garbage ...
        #[arg(long, requires = "garbage_for")]
        garbage_at: Option<f64>,
        /// ... for this many seconds.
        #[arg(long, requires = "garbage_at")]
        garbage_for: Option<f64>,
        /// After this many seconds, vanish (as if unplugged) ...
        #[arg(long, requires = "vanish_for")]
        vanish_at: Option<f64>,
        /// ... for this many seconds.
        #[arg(long, requires = "vanish_at")]
        vanish_for: Option<f64>,
    },
    /// A GPS receiver with 14 satellites, 10 solutions a second, driving east.
    Gps {
        /// Where the device appears.
        #[arg(long, default_value = "/tmp/fastrlap-fake-gps")]
        link: PathBuf,
        /// What it speaks.
        #[arg(long, value_parser = ["nmea", "ubx"], default_value = "nmea")]
        protocol: String,
        /// Where it starts, degrees.
        #[arg(long, default_value_t = 37.8716, allow_negative_numbers = true)]
        lat: f64,
        #[arg(long, default_value_t = -122.2727, allow_negative_numbers = true)]
        lon: f64,
        /// Speed east, m/s.
        #[arg(long, default_value_t = 0.0)]
        speed: f64,
    },
    /// A UM7 IMU broadcasting processed gyro and acceleration at 100 Hz.
    Um7 {
        /// Where the device appears.
        #[arg(long, default_value = "/tmp/fastrlap-fake-um7")]
        link: PathBuf,
        /// Its yaw rate, rad/s.
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        yaw_rate: f64,
    },
}

/// Says where the fake is and keeps it running until the process is stopped.
fn serve_forever(what: &str, link: &std::path::Path) -> Result<()> {
    println!(
        "fake {what} on {} (-> {}); Ctrl-C to stop",
        link.display(),
        std::fs::read_link(link)?.display()
    );
    loop {
        std::thread::sleep(Duration::from_secs(3600));
    }
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    let (link, erpm_per_mps, garbage_at, garbage_for, vanish_at, vanish_for) =
        match Cli::parse().device {
            Device::Vesc {
                link,
                erpm_per_mps,
                garbage_at,
                garbage_for,
                vanish_at,
                vanish_for,
            } => (
                link,
                erpm_per_mps,
                garbage_at,
                garbage_for,
                vanish_at,
                vanish_for,
            ),
            Device::Gps {
                link,
                protocol,
                lat,
                lon,
                speed,
            } => {
                let protocol = if protocol == "ubx" {
                    Protocol::Ubx
                } else {
                    Protocol::Nmea
                };
                let _fake = FakeGps::start(&link, protocol, lat, lon, speed)?;
                return serve_forever("GPS", &link);
            }
            Device::Um7 { link, yaw_rate } => {
                let _fake = FakeUm7::start(&link, yaw_rate)?;
                return serve_forever("UM7", &link);
            }
        };
    let fw = FwVersion {
        major: 6,
        minor: 2,
        hw_name: "60".into(),
    };
    let fake = FakeVesc::start(&link, fw, erpm_per_mps)?;
    let target = std::fs::read_link(&link)?;
    println!(
        "fake VESC on {} (-> {}); Ctrl-C to stop",
        link.display(),
        target.display()
    );
    let mut troubles: Vec<(f64, Trouble)> = Vec::new();
    if let (Some(at), Some(d)) = (garbage_at, garbage_for) {
        troubles.push((at, Trouble::Garbage(Duration::from_secs_f64(d))));
    }
    if let (Some(at), Some(d)) = (vanish_at, vanish_for) {
        troubles.push((at, Trouble::Vanish(Duration::from_secs_f64(d))));
    }
    let start = Instant::now();
    let mut last = fake.log();
    let mut next_report = 1.0;
    loop {
        std::thread::sleep(Duration::from_millis(20));
        let t = start.elapsed().as_secs_f64();
        troubles.retain(|&(at, trouble)| {
            if t >= at {
                println!("{t:.1} s: {trouble:?}");
                fake.make(trouble);
                false
            } else {
                true
            }
        });
        if t < next_report {
            continue;
        }
        next_report += 1.0;
        let log = fake.log();
        println!(
            "{t:.0} s: {} SET_RPM (last {:?}), {} SET_SERVO_POS (last {:?}), {} brake, {} GET_VALUES, {} GET_IMU_DATA in the last second; erpm {:.0}",
            log.set_rpm - last.set_rpm,
            log.last_rpm,
            log.set_servo - last.set_servo,
            log.last_servo,
            log.set_brake - last.set_brake,
            log.get_values - last.get_values,
            log.get_imu - last.get_imu,
            log.erpm
        );
        last = log;
    }
}
