//! Starting and stopping the services as child processes.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use fastrlap_core::launch::ServiceArgs;
use fastrlap_core::process::Guarded;
use nix::sys::signal::{SigSet, Signal};
use nix::sys::signalfd::{SfdFlags, SignalFd};

/// SIGINT and SIGTERM as a readable file, so that a command can end what it started
/// before it exits. Must be made before any thread starts (they inherit the mask); a child
/// inherits it too, so start children as [`Guarded`], which clears it.
pub fn termination_signals() -> Result<SignalFd> {
    let mut set = SigSet::empty();
    set.add(Signal::SIGINT);
    set.add(Signal::SIGTERM);
    set.thread_block().context("cannot block SIGINT/SIGTERM")?;
    Ok(SignalFd::with_flags(&set, SfdFlags::SFD_NONBLOCK)?)
}

/// A service binary installed next to this one (`cargo build --workspace` puts them there).
pub fn sibling(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot find this program's path")?;
    let dir = exe.parent().context("this program has no folder")?;
    let path = dir.join(name);
    if !path.is_file() {
        bail!(
            "{name} is not next to {} (build every binary: cargo build --release --workspace)",
            exe.display()
        );
    }
    Ok(path)
}

/// A running service: a [`Guarded`] child (its own process group, SIGTERM when this
/// process dies, stopped when dropped) started from the binary beside this one.
pub struct Service {
    pub name: String,
    child: Guarded,
}

impl Service {
    /// Starts the service that `args` are for.
    pub fn launch<A: ServiceArgs>(args: &A) -> Result<Service> {
        Service::start(A::BINARY, &args.to_args())
    }

    /// Starts binary `name` with `args`; its output goes to this process's stderr.
    pub fn start(name: &str, args: &[OsString]) -> Result<Service> {
        let path = sibling(name)?;
        tracing::debug!(%name, ?args, "starting");
        let mut command = Command::new(&path);
        command
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::inherit())
            .stderr(Stdio::inherit());
        Service::spawn(name, &path, &mut command)
    }

    #[cfg(feature = "trainer")]
    /// Starts binary `name` with `args` under supervision: its output appended to `log`
    /// (at info unless RUST_LOG says otherwise).
    pub fn start_supervised(name: &str, args: &[OsString], log: &Path) -> Result<Service> {
        let path = sibling(name)?;
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .with_context(|| format!("cannot open {}", log.display()))?;
        tracing::debug!(%name, ?args, "starting");
        let mut command = Command::new(&path);
        command
            .args(args)
            .stdin(Stdio::null())
            .stdout(file.try_clone()?)
            .stderr(file)
            .env("NO_COLOR", "1");
        if std::env::var_os("RUST_LOG").is_none() {
            command.env("RUST_LOG", "info");
        }
        Service::spawn(name, &path, &mut command)
    }

    fn spawn(name: &str, path: &Path, command: &mut Command) -> Result<Service> {
        let child = Guarded::spawn(name, command)
            .with_context(|| format!("cannot start {}", path.display()))?;
        Ok(Service {
            name: name.to_string(),
            child,
        })
    }

    #[cfg(feature = "trainer")]
    pub fn pid(&self) -> Option<u32> {
        self.child.pid()
    }

    /// Exit status if it has exited.
    pub fn try_wait(&mut self) -> Result<Option<ExitStatus>> {
        Ok(self.child.try_wait()?)
    }

    /// Waits up to `timeout` for it to exit by itself.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Result<Option<ExitStatus>> {
        Ok(self.child.wait_timeout(timeout)?)
    }

    /// Asks it to stop (SIGTERM) and waits; kills it after `grace`.
    pub fn stop(&mut self, grace: Duration) -> Result<ExitStatus> {
        Ok(self.child.stop(grace)?)
    }
}

/// Waits until `file` exists, failing early if `service` exits first.
pub fn wait_for_file(service: &mut Service, file: &Path, timeout: Duration) -> Result<()> {
    let end = Instant::now() + timeout;
    while !file.exists() {
        if let Some(s) = service.try_wait()? {
            bail!("{} exited ({s}) before it was ready", service.name);
        }
        if Instant::now() >= end {
            bail!("{} was not ready within {timeout:?}", service.name);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}
