//! Child processes that never outlive whoever started them: the supervisor's services, and
//! every process an end-to-end test starts. Each runs in a process group of its own (a
//! Ctrl-C at the terminal reaches the parent, which stops its children in order), gets
//! SIGTERM from the kernel when the thread that started it ends (a panicking test, a killed
//! supervisor), and is stopped, SIGTERM and then SIGKILL, when its [`Guarded`] is dropped.
//!
//! The parent-death signal follows the *thread* that spawned the child (prctl(2)): start a
//! child from the thread that owns it, not from a helper thread that ends first.

#![allow(unsafe_code)]

use std::io;
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

use nix::sys::signal::{SigSet, Signal, kill, killpg};
use nix::unistd::Pid;

/// How long a dropped child has to stop after SIGTERM before SIGKILL.
const DROP_GRACE: Duration = Duration::from_secs(5);

/// A child process, stopped when dropped while it runs.
#[derive(Debug)]
pub struct Guarded {
    name: String,
    child: Child,
    /// Its exit status once reaped (then kept, as `Child` keeps it).
    exited: Option<ExitStatus>,
}

impl Guarded {
    /// Starts `command` as `name` (for messages) in a process group of its own, with
    /// SIGTERM as its parent-death signal and no signal blocked: a parent that reads SIGINT
    /// and SIGTERM from a signalfd blocks them, and a child would otherwise inherit that mask
    /// and never see the SIGTERM that stops it.
    pub fn spawn(name: impl Into<String>, command: &mut Command) -> io::Result<Guarded> {
        command.process_group(0);
        // SAFETY: between fork and exec only prctl(2) and sigprocmask(2), which are
        // async-signal-safe, run.
        unsafe {
            command.pre_exec(|| {
                nix::sys::prctl::set_pdeathsig(Signal::SIGTERM).map_err(io::Error::from)?;
                SigSet::empty().thread_set_mask().map_err(io::Error::from)
            });
        }
        let child = command.spawn()?;
        Ok(Guarded {
            name: name.into(),
            child,
            exited: None,
        })
    }

    /// Its process id while it has not been reaped.
    pub fn pid(&self) -> Option<u32> {
        self.exited.is_none().then(|| self.child.id())
    }

    /// Its exit status if it has exited, else None.
    pub fn try_wait(&mut self) -> io::Result<Option<ExitStatus>> {
        if self.exited.is_none() {
            self.exited = self.child.try_wait()?;
        }
        Ok(self.exited)
    }

    /// Waits until it exits by itself.
    pub fn wait(&mut self) -> io::Result<ExitStatus> {
        if let Some(s) = self.exited {
            return Ok(s);
        }
        let s = self.child.wait()?;
        self.exited = Some(s);
        Ok(s)
    }

    /// Waits up to `timeout` for it to exit by itself.
    pub fn wait_timeout(&mut self, timeout: Duration) -> io::Result<Option<ExitStatus>> {
        let end = Instant::now() + timeout;
        loop {
            if let Some(s) = self.try_wait()? {
                return Ok(Some(s));
            }
            if Instant::now() >= end {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Sends `signal` to it (not to its group).
    pub fn signal(&self, signal: Signal) -> io::Result<()> {
        match self.pid() {
            Some(pid) => kill(Pid::from_raw(pid as i32), signal).map_err(io::Error::from),
            None => Err(io::Error::other(format!(
                "{} has already exited",
                self.name
            ))),
        }
    }

    /// Asks it to stop (SIGTERM) and waits; after `grace`, kills its whole process group.
    pub fn stop(&mut self, grace: Duration) -> io::Result<ExitStatus> {
        if let Some(s) = self.try_wait()? {
            return Ok(s);
        }
        self.signal(Signal::SIGTERM)?;
        if let Some(s) = self.wait_timeout(grace)? {
            return Ok(s);
        }
        tracing::warn!("{} did not stop within {grace:?}: killing it", self.name);
        self.kill()
    }

    /// Kills its process group (SIGKILL) and reaps it.
    pub fn kill(&mut self) -> io::Result<ExitStatus> {
        if let Some(s) = self.try_wait()? {
            return Ok(s);
        }
        let _ = killpg(Pid::from_raw(self.child.id() as i32), Signal::SIGKILL);
        self.wait()
    }
}

impl Drop for Guarded {
    fn drop(&mut self) {
        if self.exited.is_none() {
            let _ = self.stop(DROP_GRACE);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn alive(pid: u32) -> bool {
        kill(Pid::from_raw(pid as i32), None).is_ok()
    }

    /// The processes of group `pgid` that are not zombies (whoever reaps them).
    fn live_members(pgid: i32) -> Vec<i32> {
        let mut live = Vec::new();
        for entry in std::fs::read_dir("/proc").unwrap().flatten() {
            let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
                continue;
            };
            let stat = std::fs::read_to_string(entry.path().join("stat")).unwrap_or_default();
            // pid (comm) state ppid pgrp ...
            let Some((_, rest)) = stat.rsplit_once(") ") else {
                continue;
            };
            let fields: Vec<&str> = rest.split_whitespace().collect();
            if fields.len() > 2 && fields[0] != "Z" && fields[2] == pgid.to_string() {
                live.push(pid);
            }
        }
        live
    }

    #[test]
    fn a_dropped_child_is_stopped_and_reaped() {
        let child = Guarded::spawn("sleep", Command::new("sleep").arg("60")).unwrap();
        let pid = child.pid().unwrap();
        assert!(alive(pid));
        drop(child);
        // Reaped too: not even a zombie is left.
        assert!(!alive(pid));
    }

    #[test]
    fn one_that_ignores_sigterm_is_killed_with_its_group() {
        // A shell that ignores SIGTERM, with a grandchild in its group.
        let mut child = Guarded::spawn(
            "stubborn",
            Command::new("sh").args(["-c", "trap '' TERM; sleep 60 & wait"]),
        )
        .unwrap();
        let pgid = child.pid().unwrap() as i32;
        std::thread::sleep(Duration::from_millis(200));
        let status = child.stop(Duration::from_millis(300)).unwrap();
        assert!(!status.success());
        // Nothing of the group lives: the grandchild went with it.
        let end = Instant::now() + Duration::from_secs(5);
        while !live_members(pgid).is_empty() {
            assert!(
                Instant::now() < end,
                "{:?} outlived the kill",
                live_members(pgid)
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    #[test]
    fn the_child_dies_with_the_thread_that_started_it() {
        let pid = std::thread::spawn(|| {
            let child = Guarded::spawn("sleep", Command::new("sleep").arg("60")).unwrap();
            let pid = child.pid().unwrap();
            // As a crash would: no drop, no stop.
            std::mem::forget(child);
            pid
        })
        .join()
        .unwrap();
        let end = Instant::now() + Duration::from_secs(5);
        loop {
            // A zombie until reaped: its state in /proc says it is dead.
            let state = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
            let dead = state
                .rsplit_once(") ")
                .is_none_or(|(_, rest)| rest.starts_with('Z'));
            if dead {
                break;
            }
            assert!(Instant::now() < end, "pid {pid} outlived its thread");
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = nix::sys::wait::waitpid(Pid::from_raw(pid as i32), None);
    }
}
