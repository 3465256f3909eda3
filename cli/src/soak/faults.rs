//! The faults: drawn on a seeded schedule, injected into the running practice, undone when
//! their time is up.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use rand::RngExt;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Serialize;

use super::proxy::Proxy;

/// A fault of the schedule.
#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Fault {
    /// SIGKILL; the supervisor restarts it.
    Kill { service: String },
    /// SIGSTOP, then SIGCONT after `s`.
    Pause { service: String, s: f64 },
    /// The link refuses and drops every connection for `s`.
    LinkCut { s: f64 },
    /// Every byte on the link `ms` late, for `s`.
    LinkDelay { ms: u64, s: f64 },
    /// The link at `bytes_per_s` each way, for `s`.
    LinkThrottle { bytes_per_s: u64, s: f64 },
    /// The spool's disk full for `s`.
    SpoolFull { s: f64 },
}

impl Fault {
    pub fn kind(&self) -> &'static str {
        match self {
            Fault::Kill { .. } => "kill",
            Fault::Pause { .. } => "pause",
            Fault::LinkCut { .. } => "link_cut",
            Fault::LinkDelay { .. } => "link_delay",
            Fault::LinkThrottle { .. } => "link_throttle",
            Fault::SpoolFull { .. } => "spool_full",
        }
    }

    /// How long it lasts, s (a kill is over once done).
    pub fn duration_s(&self) -> f64 {
        match self {
            Fault::Kill { .. } => 0.0,
            Fault::Pause { s, .. }
            | Fault::LinkCut { s }
            | Fault::LinkDelay { s, .. }
            | Fault::LinkThrottle { s, .. }
            | Fault::SpoolFull { s } => *s,
        }
    }

    /// The same fault, lasting at most `most_s`.
    pub fn at_most(self, most_s: f64) -> Fault {
        let cap = |s: f64| s.min((most_s * 10.0).floor() / 10.0);
        match self {
            Fault::Pause { service, s } => Fault::Pause { service, s: cap(s) },
            Fault::LinkCut { s } => Fault::LinkCut { s: cap(s) },
            Fault::LinkDelay { ms, s } => Fault::LinkDelay { ms, s: cap(s) },
            Fault::LinkThrottle { bytes_per_s, s } => Fault::LinkThrottle {
                bytes_per_s,
                s: cap(s),
            },
            Fault::SpoolFull { s } => Fault::SpoolFull { s: cap(s) },
            kill => kill,
        }
    }

    /// The service it stops, if any.
    pub fn service(&self) -> Option<&str> {
        match self {
            Fault::Kill { service } | Fault::Pause { service, .. } => Some(service),
            _ => None,
        }
    }

    /// It silences the car's commands: the failsafe must brake.
    pub fn must_brake(&self) -> bool {
        self.service()
            .is_some_and(|s| s == "fastrlap-encoder" || s == "fastrlap-controller")
    }
}

/// The services the soak may kill or pause (as `services.json` names them).
pub const SERVICES: [&str; 6] = [
    "fastrlap-sensors",
    "fastrlap-encoder",
    "fastrlap-controller",
    "fastrlap-uplink",
    "fastrlap-recorder",
    "fastrlap-trainer",
];

/// Draws the next fault; `spool`: whether the spool's disk can be filled; `services`: those
/// it may kill or pause (at least one).
pub fn draw(rng: &mut Xoshiro256PlusPlus, spool: bool, services: &[&str]) -> Fault {
    let service = services[rng.random_range(0..services.len())].to_string();
    let mut s = |lo: f64, hi: f64| (rng.random_range(lo..hi) * 10.0).round() / 10.0;
    let pick = s(0.0, 1.0);
    match pick {
        p if p < 0.30 => Fault::Kill { service },
        p if p < 0.50 => Fault::Pause {
            service,
            s: s(1.0, 8.0),
        },
        p if p < 0.65 => Fault::LinkCut { s: s(3.0, 30.0) },
        p if p < 0.75 => Fault::LinkDelay {
            ms: (s(0.5, 5.0) * 100.0) as u64,
            s: s(10.0, 40.0),
        },
        p if p < 0.85 || !spool => Fault::LinkThrottle {
            bytes_per_s: (s(8.0, 64.0) * 1024.0) as u64,
            s: s(10.0, 40.0),
        },
        _ => Fault::SpoolFull { s: s(5.0, 30.0) },
    }
}

/// Whether `pid` is still `binary` (not gone, not a reused number).
pub fn is_running(pid: u32, binary: &str) -> bool {
    std::fs::read(format!("/proc/{pid}/cmdline")).is_ok_and(|cmd| {
        let argv0 = cmd.split(|b| *b == 0).next().unwrap_or_default();
        Path::new(std::ffi::OsStr::new(
            std::str::from_utf8(argv0).unwrap_or_default(),
        ))
        .file_name()
        .is_some_and(|n| n == binary)
    })
}

/// Sends `signal` to `binary` at `pid`, if that is still what runs there.
pub fn signal(pid: u32, binary: &str, signal: Signal) -> Result<bool> {
    if !is_running(pid, binary) {
        return Ok(false);
    }
    let pid = i32::try_from(pid).context("a pid out of range")?;
    match kill(Pid::from_raw(pid), signal) {
        Ok(()) => Ok(true),
        Err(nix::errno::Errno::ESRCH) => Ok(false),
        Err(e) => Err(e).with_context(|| format!("cannot send {signal} to {binary} ({pid})")),
    }
}

/// The spool's disk: a small tmpfs mounted over the run's spool folder, so that it can be
/// filled up without filling the machine's disk. Unmounted when dropped.
pub struct SpoolDisk {
    dir: PathBuf,
    filler: PathBuf,
}

impl SpoolDisk {
    /// Mounts `mib` MiB of tmpfs at `dir`; why not, where it cannot (it needs root).
    pub fn mount(dir: &Path, mib: u64) -> Result<SpoolDisk, String> {
        std::fs::create_dir_all(dir)
            .map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
        let out = std::process::Command::new("mount")
            .args([
                "-t",
                "tmpfs",
                "-o",
                &format!("size={mib}m"),
                "fastrlap-spool",
            ])
            .arg(dir)
            .output()
            .map_err(|e| format!("cannot run mount: {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "mount -t tmpfs failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        Ok(SpoolDisk {
            dir: dir.to_path_buf(),
            filler: dir.join(".soak-filler"),
        })
    }

    /// Writes to the disk until it is full.
    pub fn fill(&self) -> Result<u64> {
        use std::io::Write;
        let mut f = std::fs::File::create(&self.filler)
            .with_context(|| format!("cannot create {}", self.filler.display()))?;
        let block = vec![0u8; 1 << 20];
        let mut written = 0u64;
        loop {
            match f.write(&block) {
                Ok(0) => break,
                Ok(n) => written += n as u64,
                Err(e) if e.kind() == std::io::ErrorKind::StorageFull => break,
                Err(e) => return Err(e).context("filling the spool's disk"),
            }
        }
        Ok(written)
    }

    pub fn free(&self) {
        let _ = std::fs::remove_file(&self.filler);
    }
}

impl Drop for SpoolDisk {
    fn drop(&mut self) {
        self.free();
        let _ = std::process::Command::new("umount").arg(&self.dir).status();
    }
}

/// What undoes a fault when its time is up.
pub enum Undo {
    Nothing,
    Resume { pid: u32, service: String },
    Link,
    Spool,
}

/// Injects `fault` into the run whose services `pids` names; returns what undoes it, or
/// `None` when it could not be done (the service was between restarts).
pub fn inject(
    fault: &Fault,
    pid_of: impl Fn(&str) -> Option<u32>,
    proxy: &Proxy,
    spool: Option<&SpoolDisk>,
) -> Result<Option<Undo>> {
    Ok(match fault {
        Fault::Kill { service } => match pid_of(service) {
            Some(pid) if signal(pid, service, Signal::SIGKILL)? => Some(Undo::Nothing),
            _ => None,
        },
        Fault::Pause { service, .. } => match pid_of(service) {
            Some(pid) if signal(pid, service, Signal::SIGSTOP)? => Some(Undo::Resume {
                pid,
                service: service.clone(),
            }),
            _ => None,
        },
        Fault::LinkCut { .. } => {
            proxy.cut(true);
            Some(Undo::Link)
        }
        Fault::LinkDelay { ms, .. } => {
            proxy.delay(Duration::from_millis(*ms));
            Some(Undo::Link)
        }
        Fault::LinkThrottle { bytes_per_s, .. } => {
            proxy.throttle(Some(*bytes_per_s));
            Some(Undo::Link)
        }
        Fault::SpoolFull { .. } => match spool {
            Some(disk) => {
                disk.fill()?;
                Some(Undo::Spool)
            }
            None => None,
        },
    })
}

/// Undoes every fault still under way, whatever their times, as a soak ends.
pub fn undo_all(active: &mut Vec<(Instant, Undo)>, proxy: &Proxy, spool: Option<&SpoolDisk>) {
    for (_, u) in active.drain(..) {
        if let Err(e) = undo(&u, proxy, spool) {
            tracing::warn!("cannot undo a fault: {e:#}");
        }
    }
}

/// Undoes a fault. The link is restored whole: overlapping link faults end together.
pub fn undo(undo: &Undo, proxy: &Proxy, spool: Option<&SpoolDisk>) -> Result<()> {
    match undo {
        Undo::Nothing => {}
        Undo::Resume { pid, service } => {
            signal(*pid, service, Signal::SIGCONT)?;
        }
        Undo::Link => {
            proxy.cut(false);
            proxy.delay(Duration::ZERO);
            proxy.throttle(None);
        }
        Undo::Spool => {
            if let Some(disk) = spool {
                disk.free();
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// The schedule is the seed's: the same faults for the same seed, every kind drawn.
    #[test]
    fn the_schedule_is_the_seeds_and_draws_every_kind() {
        let faults = |seed| {
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
            (0..200)
                .map(|_| draw(&mut rng, true, &SERVICES))
                .collect::<Vec<_>>()
        };
        assert_eq!(faults(3), faults(3));
        assert_ne!(faults(3), faults(4));
        let kinds: std::collections::BTreeSet<_> = faults(3).iter().map(Fault::kind).collect();
        assert_eq!(kinds.len(), 6, "{kinds:?}");
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        assert!((0..200).all(|_| draw(&mut rng, false, &SERVICES).kind() != "spool_full"));
        let spared = ["fastrlap-sensors", "fastrlap-uplink"];
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let named: std::collections::BTreeSet<_> = (0..200)
            .filter_map(|_| draw(&mut rng, true, &spared).service().map(str::to_string))
            .collect();
        assert_eq!(
            named,
            spared.iter().map(|s| s.to_string()).collect(),
            "only the services given are stopped"
        );
    }

    /// A signal goes only to the binary named: not to a pid that is something else now.
    #[test]
    fn signals_go_only_to_the_binary_named() {
        let me = std::process::id();
        assert!(!is_running(me, "fastrlap-controller"));
        assert!(!signal(me, "fastrlap-controller", Signal::SIGKILL).unwrap());
    }
}
