//! `[realtime.<service>]`: CPU affinity, nice level, SCHED_FIFO and `mlockall`, applied
//! at a service's start. A car's kernel or unit may refuse any of them (SCHED_FIFO needs
//! CAP_SYS_NICE, which Jetson kernels often refuse); the service then says once what was
//! refused and goes on, since a car that drives with normal scheduling beats one that does
//! not start. And the heap's freed pages given back, for a service that swaps models.
#![allow(unsafe_code)]

use nix::sched::{CpuSet, sched_setaffinity};
use nix::sys::mman::{MlockAllFlags, mlockall};
use nix::unistd::Pid;

use crate::config::RealtimeSettings;

/// What was applied and what was refused, each as a short phrase.
#[derive(Debug, Default, PartialEq)]
pub struct Outcome {
    pub applied: Vec<String>,
    pub refused: Vec<String>,
}

/// Applies `settings` to the calling thread (and so to the threads it starts later) and
/// logs the outcome: one info line for what took effect, one warning for what did not.
pub fn apply(service: &str, settings: &RealtimeSettings) -> Outcome {
    let mut out = Outcome::default();
    let mut record = |what: String, result: Result<(), String>| match result {
        Ok(()) => out.applied.push(what),
        Err(why) => out.refused.push(format!("{what} ({why})")),
    };
    if !settings.cpu_affinity.is_empty() {
        record(
            format!("cpu_affinity {:?}", settings.cpu_affinity),
            affinity(&settings.cpu_affinity),
        );
    }
    if let Some(n) = settings.nice {
        record(format!("nice {n}"), nice(n));
    }
    if let Some(p) = settings.sched_fifo {
        record(format!("sched_fifo {p}"), fifo(p));
    }
    if settings.mlockall {
        record(
            "mlockall".into(),
            mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE)
                .map_err(|e| explain(e, "CAP_IPC_LOCK or LimitMEMLOCK=infinity")),
        );
    }
    if !out.applied.is_empty() {
        tracing::info!(service, applied = %out.applied.join(", "), "realtime settings");
    }
    if !out.refused.is_empty() {
        tracing::warn!(
            service,
            refused = %out.refused.join(", "),
            "realtime settings refused; running without them"
        );
    }
    out
}

/// Gives the heap's free pages back to the kernel (glibc's `malloc_trim`), for a service to
/// call after a large free, such as an old actor's ONNX Runtime session: glibc keeps freed
/// memory for the next allocation, so the resident memory of a service that swaps models
/// follows the high-water mark of its swaps (megabytes above what it holds, and higher
/// the more its heap fragments) rather than what it holds. A no-op off glibc.
pub fn release_freed_memory() {
    // SAFETY: malloc_trim only returns the allocator's own free pages; 0 keeps no pad.
    #[cfg(target_env = "gnu")]
    unsafe {
        libc::malloc_trim(0);
    }
}

fn explain(e: nix::errno::Errno, needs: &str) -> String {
    match e {
        nix::errno::Errno::EPERM | nix::errno::Errno::EACCES | nix::errno::Errno::ENOMEM => {
            format!("{e}: needs {needs}")
        }
        _ => e.to_string(),
    }
}

fn affinity(cpus: &[usize]) -> Result<(), String> {
    let mut set = CpuSet::new();
    for &c in cpus {
        set.set(c).map_err(|e| format!("CPU {c}: {e}"))?;
    }
    sched_setaffinity(Pid::from_raw(0), &set).map_err(|e| e.to_string())
}

fn nice(level: i32) -> Result<(), String> {
    // SAFETY: setpriority takes plain integers; `0` is the calling thread.
    let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, level) };
    if r == 0 {
        Ok(())
    } else {
        Err(explain(
            nix::errno::Errno::last(),
            "CAP_SYS_NICE or LimitNICE=",
        ))
    }
}

fn fifo(priority: i32) -> Result<(), String> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: `param` is a valid sched_param that outlives the call; `0` is this thread.
    let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if r == 0 {
        Ok(())
    } else {
        Err(explain(
            nix::errno::Errno::last(),
            "CAP_SYS_NICE or LimitRTPRIO=",
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nothing_asked_nothing_done() {
        assert_eq!(
            apply("test", &RealtimeSettings::default()),
            Outcome::default()
        );
    }

    #[test]
    fn an_impossible_cpu_is_refused_not_fatal() {
        let out = apply(
            "test",
            &RealtimeSettings {
                cpu_affinity: vec![1000],
                ..RealtimeSettings::default()
            },
        );
        assert!(out.applied.is_empty());
        assert_eq!(out.refused.len(), 1, "{out:?}");
    }
}
