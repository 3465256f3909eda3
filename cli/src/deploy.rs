//! `fastrlap deploy systemd`: the systemd units of the onboard services for one install
//! layout. Template units (`%i` = the car's name) under `fastrlap@.target`; each command
//! line is rendered from the service's own argument type, as every other launcher does.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use fastrlap_bridge::BridgeArgs;
use fastrlap_controller::ControllerArgs;
use fastrlap_core::bus::validate_car_name;
use fastrlap_core::config::Config;
use fastrlap_core::health::OnboardService;
use fastrlap_core::launch::CarArgs;
use fastrlap_core::launch::ServiceArgs;
use fastrlap_encoder::EncoderArgs;
use fastrlap_recorder::RecorderArgs;
use fastrlap_sensors::SensorsArgs;
use fastrlap_uplink::UplinkArgs;

#[derive(Subcommand)]
pub enum DeployCommand {
    /// Write the systemd units of the onboard services (and the trainer's) for an install
    /// of the fastrlap-car package (scripts/build-car.sh writes its units so).
    Systemd(SystemdArgs),
}

#[derive(Args)]
pub struct SystemdArgs {
    /// A car the units will run (`systemctl enable fastrlap@NAME.target`): its [cars.NAME]
    /// table is checked when the config file is at hand. The units are templates for any.
    #[arg(long)]
    car: Option<String>,
    /// Folder to write the unit files to (e.g. /etc/systemd/system).
    #[arg(long)]
    out: PathBuf,
    /// Where the install put bin/ and share/fastrlap/ (the fastrlap-car package: /usr).
    #[arg(long, default_value = "/usr")]
    prefix: PathBuf,
    /// The configuration the services read.
    #[arg(long, default_value = "/etc/fastrlap/fastrlap.toml")]
    config: PathBuf,
    /// An ONNX Runtime library for the units' ORT_DYLIB_PATH, used where the config names
    /// none in [onnxruntime] library (without it, the config must).
    #[arg(long)]
    ort_library: Option<PathBuf>,
    /// Folder of the services' state: checkpoints, spool, actors, recordings.
    #[arg(long, default_value = "/var/lib/fastrlap")]
    state: PathBuf,
    /// The configuration the trainer's unit reads (the fastrlap-trainer package's).
    #[cfg(feature = "trainer")]
    #[arg(long, default_value = "/etc/fastrlap/trainer.toml")]
    trainer_config: PathBuf,
}

pub fn run(cmd: DeployCommand) -> Result<()> {
    match cmd {
        DeployCommand::Systemd(args) => systemd(args),
    }
}

/// Stands for the car in rendered command lines, replaced by `%i` after escaping.
const CAR: &str = "\u{1}car\u{1}";

/// One argument in systemd's ExecStart syntax: `%` and `$` escaped (systemd expands them),
/// quoted when it holds spaces, quotes or backslashes.
fn exec_word(word: &str) -> String {
    let escaped = word
        .replace('%', "%%")
        .replace('$', "$$")
        .replace(CAR, "%i");
    if escaped.is_empty() || escaped.contains([' ', '\t', '"', '\'', '\\', ';']) {
        format!("\"{}\"", escaped.replace('\\', "\\\\").replace('"', "\\\""))
    } else {
        escaped
    }
}

fn exec_line(binary: &Path, args: &[OsString]) -> Result<String> {
    let mut words = vec![exec_word(utf8(binary.as_os_str())?)];
    for a in args {
        words.push(exec_word(utf8(a)?));
    }
    Ok(words.join(" "))
}

fn utf8(s: &std::ffi::OsStr) -> Result<&str> {
    s.to_str()
        .with_context(|| format!("{s:?} is not UTF-8, which a unit file cannot hold"))
}

/// What differs between the services' units.
struct Unit {
    name: &'static str,
    description: &'static str,
    exec: String,
    after: Vec<String>,
    /// Files that must exist before it starts (systemd says which is missing).
    asserts: Vec<PathBuf>,
    needs: Needs,
    /// Sends WATCHDOG=1 from its loop; None: READY=1 only.
    watchdog_s: Option<u32>,
    /// Started by the target; otherwise `systemctl enable` attaches it.
    in_target: bool,
}

/// What a service's job needs, which its sandbox must leave open.
#[derive(Clone, Copy)]
struct Needs {
    /// The onboard bus (iceoryx2): every onboard service, not the trainer.
    bus: bool,
    /// The control path: allowed realtime scheduling and locked memory (see [realtime]).
    realtime: bool,
    /// The ONNX Runtime library.
    onnx: bool,
    /// IP (zenoh, the Foxglove server); the others only reach the bus and systemd.
    network: bool,
    /// The car's devices: serial ports, the camera, the gamepad.
    devices: bool,
}

/// An onboard service that needs nothing but the bus.
const ON_THE_BUS: Needs = Needs {
    bus: true,
    realtime: false,
    onnx: false,
    network: false,
    devices: false,
};

/// The encoder and the controller: ONNX Runtime on the control path.
const INFERENCE: Needs = Needs {
    realtime: true,
    onnx: true,
    ..ON_THE_BUS
};

/// The sandbox of a service: the file system read-only but for its state, cache and the
/// bus; no privileges, capabilities, namespaces or kernel knobs; only the system calls and
/// address families its job needs. `systemd-analyze security` rates what is left.
fn sandbox(needs: Needs) -> String {
    let mut u = String::from(
        "NoNewPrivileges=yes\nCapabilityBoundingSet=\nAmbientCapabilities=\n\
         ProtectSystem=strict\nProtectHome=yes\n\
         ProtectKernelTunables=yes\nProtectKernelModules=yes\nProtectKernelLogs=yes\n\
         ProtectControlGroups=yes\nProtectClock=yes\nProtectHostname=yes\n\
         ProtectProc=invisible\nRestrictNamespaces=yes\nRestrictSUIDSGID=yes\n\
         LockPersonality=yes\nSystemCallArchitectures=native\n\
         SystemCallFilter=@system-service\nSystemCallErrorNumber=EPERM\nUMask=0027\n",
    );
    if needs.bus {
        // Not PrivateTmp=: iceoryx2 keeps the bus's sockets and records in /tmp/iceoryx2,
        // which every service must share (systemd-tmpfiles makes it for the fastrlap user);
        // its shared memory is in /dev/shm, which PrivateDevices= keeps.
        u += "ReadWritePaths=/tmp/iceoryx2\n";
    } else {
        u += "PrivateTmp=yes\n";
    }
    // RemoveIPC= would delete the shared memory of every service of the fastrlap user when
    // one unit stops.
    u += "RemoveIPC=no\n";
    if needs.devices {
        u += "DevicePolicy=closed\nDeviceAllow=char-ttyACM rw\nDeviceAllow=char-ttyUSB rw\n\
              DeviceAllow=char-ttyTHS rw\nDeviceAllow=char-video4linux rw\nDeviceAllow=char-input r\n\
              SupplementaryGroups=dialout video input\n";
    } else {
        u += "PrivateDevices=yes\n";
    }
    if needs.network {
        // AF_NETLINK: zenoh lists the interfaces.
        u += "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK\n";
    } else {
        // The bus and systemd's sockets are files: a private network namespace keeps them.
        u += "RestrictAddressFamilies=AF_UNIX\nPrivateNetwork=yes\nIPAddressDeny=any\n";
    }
    // CUDA and TensorRT compile kernels into executable memory, and ONNX Runtime reads
    // /proc/cpuinfo for the CPU's features: neither MemoryDenyWriteExecute= nor
    // ProcSubset=pid where it runs.
    if !needs.onnx {
        u += "MemoryDenyWriteExecute=yes\nProcSubset=pid\n";
    }
    if needs.realtime {
        // What [realtime] may ask for without root: SCHED_FIFO up to 99, nice down to -20,
        // mlockall. CPU affinity needs nothing.
        u += "LimitRTPRIO=99\nLimitNICE=-20\nLimitMEMLOCK=infinity\n";
    } else {
        u += "RestrictRealtime=yes\n";
    }
    u
}

fn render(unit: &Unit, layout: &Layout) -> Result<String> {
    let name = unit.name;
    let mut u = String::new();
    u += &format!(
        "# Written by `fastrlap deploy systemd`; %i is the car's name.\n[Unit]\nDescription=fastrlap {name} of car %i: {}\nPartOf=fastrlap@%i.target\n",
        unit.description
    );
    for a in &unit.after {
        u += &format!("After={a}\n");
    }
    if unit.needs.network {
        u += "After=network-online.target\nWants=network-online.target\n";
    }
    for p in &unit.asserts {
        u += &format!(
            "AssertPathExists={}\n",
            utf8(p.as_os_str())?.replace(CAR, "%i")
        );
    }
    // Ten failed starts a minute, then systemd gives up and says so.
    u += "StartLimitIntervalSec=60\nStartLimitBurst=10\n\n[Service]\n";
    // READY=1 once on the bus with its inputs open; WATCHDOG=1 from its loop while it works.
    u += "Type=notify\nNotifyAccess=main\n";
    if let Some(s) = unit.watchdog_s {
        // SIGKILL, not the default SIGABRT: a stopped or wedged process cannot dump core,
        // and the car would wait TimeoutAbortSec= more before the restart.
        u += &format!("WatchdogSec={s}s\nWatchdogSignal=SIGKILL\n");
    }
    u += &format!("ExecStart={}\n", unit.exec);
    u += "Restart=on-failure\nRestartSec=1s\nTimeoutStopSec=10s\n";
    u += "User=fastrlap\nGroup=fastrlap\n";
    // /var/lib/fastrlap/<car>: checkpoints, spool, actors, recordings.
    u += &format!(
        "StateDirectory={state} {state}/%i {state}/%i/recordings\n",
        state = layout.state_name
    );
    u += "Environment=RUST_LOG=info\n";
    if unit.needs.onnx {
        u += &ort_environment(layout)?;
    }
    if unit.needs.onnx {
        // TensorRT's engines ([onnxruntime.tensorrt] engine_cache), kept across restarts.
        u += "CacheDirectory=fastrlap fastrlap/tensorrt\n";
    }
    u += &sandbox(unit.needs);
    u += "\n[Install]\nWantedBy=fastrlap@%i.target\n";
    Ok(u)
}

/// `ORT_DYLIB_PATH` from `--ort-library`, used when the config names no [onnxruntime]
/// library.
fn ort_environment(layout: &Layout) -> Result<String> {
    let Some(lib) = &layout.ort_library else {
        return Ok(String::new());
    };
    let lib = utf8(lib.as_os_str())?;
    Ok(format!(
        "Environment=\"ORT_DYLIB_PATH={}\"\n",
        lib.replace('%', "%%")
            .replace('\\', "\\\\")
            .replace('"', "\\\"")
    ))
}

struct Layout {
    bin: PathBuf,
    ort_library: Option<PathBuf>,
    /// StateDirectory= takes a name below /var/lib.
    state_name: String,
}

fn systemd(args: SystemdArgs) -> Result<()> {
    if let Some(car) = &args.car {
        validate_car_name(car)?;
        if args.config.is_file() {
            Config::load(Some(&args.config))?.car(car)?;
        } else {
            tracing::warn!(
                config = %args.config.display(),
                "the config is not here to check [cars.{car}] against (it is checked when the services start)",
            );
        }
    }
    let state_name = args
        .state
        .strip_prefix("/var/lib")
        .ok()
        .and_then(|p| p.to_str())
        .filter(|p| !p.is_empty())
        .with_context(|| {
            format!(
                "--state {} must be a folder below /var/lib (systemd's StateDirectory=)",
                args.state.display()
            )
        })?
        .to_string();
    let layout = Layout {
        bin: args.prefix.join("bin"),
        ort_library: args.ort_library.clone(),
        state_name,
    };
    let target = CarArgs::new(Some(args.config.clone()), CAR);
    let car_state = args.state.join(CAR);
    let exec = |binary: &str, a: Vec<OsString>| exec_line(&layout.bin.join(binary), &a);
    let sensors = SensorsArgs {
        target: target.clone(),
        track: None,
        seed: 0,
        lockstep: false,
        time_scale: 1.0,
        driver: None,
        laps: None,
        duration: None,
        wait_for_trainer: false,
    };
    let encoder = EncoderArgs {
        target: target.clone(),
        model: None,
        lockstep: false,
        state_based: false,
    };
    let actor = args.prefix.join("share/fastrlap/models/actor-initial.onnx");
    let checkpoints = car_state.join("checkpoints.toml");
    let controller = ControllerArgs {
        target: target.clone(),
        actor: actor.clone(),
        checkpoints: checkpoints.clone(),
        eval: false,
        seed: 0,
        lockstep: false,
        no_pseudo_resets: false,
        first_step: 0,
    };
    let uplink = UplinkArgs {
        target: target.clone(),
        connect: Vec::new(),
        spool: None,
        models: None,
        public_key: None,
    };
    let recorder = RecorderArgs {
        target: target.clone(),
        out: car_state.join("recordings"),
        ready_file: None,
    };
    let bridge = BridgeArgs {
        car: CAR.into(),
        listen: fastrlap_bridge::DEFAULT_LISTEN.into(),
        checkpoints: None,
        client_queue: 64,
        ready_file: None,
    };
    let unit_name = |s: OnboardService| format!("fastrlap-{}@%i.service", s.name());
    let onboard = |service: OnboardService, description, exec, after: Vec<String>| Unit {
        name: service.name(),
        description,
        exec,
        after,
        asserts: Vec::new(),
        needs: ON_THE_BUS,
        watchdog_s: Some(5),
        in_target: true,
    };
    let units = [
        Unit {
            needs: Needs {
                realtime: true,
                devices: true,
                ..ON_THE_BUS
            },
            watchdog_s: Some(2),
            ..onboard(
                OnboardService::Sensors,
                "camera, VESC, IMU and GPS on the bus at the control rate",
                exec(SensorsArgs::BINARY, sensors.to_args())?,
                Vec::new(),
            )
        },
        Unit {
            needs: INFERENCE,
            watchdog_s: Some(3),
            ..onboard(
                OnboardService::Encoder,
                "camera frames to features (ONNX)",
                exec(EncoderArgs::BINARY, encoder.to_args())?,
                vec![unit_name(OnboardService::Sensors)],
            )
        },
        Unit {
            asserts: vec![actor, checkpoints],
            needs: INFERENCE,
            watchdog_s: Some(3),
            ..onboard(
                OnboardService::Controller,
                "the practising state machine and the actor (ONNX)",
                exec(ControllerArgs::BINARY, controller.to_args())?,
                vec![
                    unit_name(OnboardService::Sensors),
                    unit_name(OnboardService::Encoder),
                ],
            )
        },
        Unit {
            needs: Needs {
                network: true,
                ..ON_THE_BUS
            },
            ..onboard(
                OnboardService::Uplink,
                "steps to the trainer, actors back (zenoh)",
                exec(UplinkArgs::BINARY, uplink.to_args())?,
                vec![unit_name(OnboardService::Controller)],
            )
        },
        onboard(
            OnboardService::Recorder,
            "the bus to MCAP",
            exec(RecorderArgs::BINARY, recorder.to_args())?,
            vec![unit_name(OnboardService::Sensors)],
        ),
        // The live view serves the network without authentication: only where enabled.
        Unit {
            name: "bridge",
            description: "the live view for Foxglove (WebSocket)",
            exec: exec(BridgeArgs::BINARY, bridge.to_args())?,
            after: vec![unit_name(OnboardService::Sensors)],
            asserts: Vec::new(),
            needs: Needs {
                network: true,
                ..ON_THE_BUS
            },
            watchdog_s: None,
            in_target: false,
        },
    ];
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut written = Vec::new();
    for unit in &units {
        let file = format!("fastrlap-{}@.service", unit.name);
        write(&args.out.join(&file), &render(unit, &layout)?)?;
        written.push(file);
    }
    let wants: Vec<String> = units
        .iter()
        .filter(|u| u.in_target)
        .map(|u| format!("fastrlap-{}@%i.service", u.name))
        .collect();
    write(
        &args.out.join("fastrlap@.target"),
        &format!(
            "# Written by `fastrlap deploy systemd`; %i is the car's name.\n[Unit]\n\
             Description=fastrlap onboard services of car %i\nWants={}\n\n[Install]\n\
             WantedBy=multi-user.target\n",
            wants.join(" ")
        ),
    )?;
    written.push("fastrlap@.target".into());
    #[cfg(feature = "trainer")]
    {
        write(
            &args.out.join("fastrlap-trainer@.service"),
            &trainer_unit(&args, &layout)?,
        )?;
        written.push("fastrlap-trainer@.service".into());
    }
    println!(
        "{}: {}\nenable with: systemctl daemon-reload && systemctl enable --now fastrlap@{car}.target\n\
         (the live view: systemctl enable --now fastrlap-bridge@{car}.service)",
        args.out.display(),
        written.join(", "),
        car = args.car.as_deref().unwrap_or("CAR"),
    );
    Ok(())
}

/// The trainer on the workstation: one per car (`fastrlap-trainer@NAME`), its data and the
/// demo lap in its own folder, `/var/lib/fastrlap-trainer/NAME` (the fastrlap-trainer
/// package's layout; `--prefix` says where its binary is).
#[cfg(feature = "trainer")]
fn trainer_unit(args: &SystemdArgs, layout: &Layout) -> Result<String> {
    use fastrlap_trainer::serve::ServeArgs;
    let state = PathBuf::from("/var/lib/fastrlap-trainer").join(CAR);
    let demo = state.join("demo.mcap");
    let serve = ServeArgs {
        demo: Some(demo.clone()),
        data: Some(state),
        ..ServeArgs::for_car(Some(args.trainer_config.clone()), CAR.into())
    };
    let exec = exec_line(&layout.bin.join(ServeArgs::BINARY), &serve.to_args())?;
    // ONNX Runtime encodes the demo lap's frames when it starts; the keys are beside the
    // cars' folders (fastrlap-trainer keygen), so none but the user reads that folder.
    let sandbox = sandbox(Needs {
        bus: false,
        realtime: false,
        onnx: true,
        network: true,
        devices: false,
    });
    Ok(format!(
        "# Written by `fastrlap deploy systemd`; %i is the car it trains.\n[Unit]\n\
         Description=fastrlap trainer for car %i (RLPD, on the workstation)\n\
         After=network-online.target\nWants=network-online.target\n\
         AssertPathExists={}\n\n[Service]\nType=exec\nExecStart={exec}\n\
         Restart=on-failure\nRestartSec=5s\nUser=fastrlap\nGroup=fastrlap\n\
         StateDirectory=fastrlap-trainer fastrlap-trainer/%i\nStateDirectoryMode=0750\n\
         Environment=RUST_LOG=info\n{}{sandbox}\n[Install]\nWantedBy=multi-user.target\n",
        utf8(demo.as_os_str())?.replace(CAR, "%i"),
        ort_environment(layout)?,
    ))
}

fn write(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exec_words_escape_what_systemd_expands() {
        assert_eq!(exec_word("/opt/fastrlap/bin/x"), "/opt/fastrlap/bin/x");
        assert_eq!(exec_word(CAR), "%i");
        assert_eq!(exec_word("50%"), "50%%");
        assert_eq!(exec_word("$HOME"), "$$HOME");
        assert_eq!(exec_word("/a b/c"), "\"/a b/c\"");
        assert_eq!(exec_word(&format!("/var/{CAR}/x")), "/var/%i/x");
    }
}
