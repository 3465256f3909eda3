//! Starting and stopping the services as child processes.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use fastrlap_core::launch::ServiceArgs;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;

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

/// A running service; stopped with SIGTERM (then SIGKILL) when dropped.
pub struct Service {
    pub name: String,
    child: Option<Child>,
}

impl Service {
    /// Starts binary `name` with `args`; its output goes to this process's stderr.
    /// Starts the service that `args` are for.
    pub fn launch<A: ServiceArgs>(args: &A) -> Result<Service> {
        Service::start(A::BINARY, &args.to_args())
    }

    pub fn start(name: &str, args: &[OsString]) -> Result<Service> {
        let path = sibling(name)?;
        tracing::debug!(%name, ?args, "starting");
        let child = Command::new(&path)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::inherit())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("cannot start {}", path.display()))?;
        Ok(Service {
            name: name.to_string(),
            child: Some(child),
        })
    }

    #[cfg(feature = "trainer")]
    /// Starts binary `name` with `args` under supervision: its output appended to `log`, in
    /// a process group of its own (a Ctrl-C reaches the supervisor, which stops the services
    /// in order), and sent SIGTERM if the supervisor dies.
    pub fn start_supervised(name: &str, args: &[OsString], log: &Path) -> Result<Service> {
        use std::os::unix::process::CommandExt;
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
            .env("NO_COLOR", "1")
            .process_group(0);
        if std::env::var_os("RUST_LOG").is_none() {
            command.env("RUST_LOG", "info");
        }
        // SAFETY: between fork and exec only prctl(2), which is async-signal-safe, runs.
        #[allow(unsafe_code)]
        unsafe {
            command.pre_exec(|| {
                nix::sys::prctl::set_pdeathsig(Signal::SIGTERM).map_err(std::io::Error::from)
            });
        }
        let child = command
            .spawn()
            .with_context(|| format!("cannot start {}", path.display()))?;
        Ok(Service {
            name: name.to_string(),
            child: Some(child),
        })
    }

    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// Exit status if it has exited.
    pub fn try_wait(&mut self) -> Result<Option<ExitStatus>> {
        match self.child.as_mut() {
            Some(c) => Ok(c.try_wait()?),
            None => bail!("{} was already reaped", self.name),
        }
    }

    /// Waits up to `timeout` for it to exit by itself.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Result<Option<ExitStatus>> {
        let end = Instant::now() + timeout;
        loop {
            if let Some(s) = self.try_wait()? {
                self.child = None;
                return Ok(Some(s));
            }
            if Instant::now() >= end {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Sends `signal`.
    pub fn signal(&self, signal: Signal) -> Result<()> {
        if let Some(pid) = self.pid() {
            kill(Pid::from_raw(pid as i32), signal)
                .with_context(|| format!("cannot signal {}", self.name))?;
        }
        Ok(())
    }

    /// Asks it to stop (SIGTERM) and waits; kills it after `grace`.
    pub fn stop(&mut self, grace: Duration) -> Result<ExitStatus> {
        if self.child.is_none() {
            bail!("{} was already reaped", self.name);
        }
        if let Some(s) = self.try_wait()? {
            self.child = None;
            return Ok(s);
        }
        self.signal(Signal::SIGTERM)?;
        if let Some(s) = self.wait_timeout(grace)? {
            return Ok(s);
        }
        tracing::warn!("{} did not stop within {grace:?}: killing it", self.name);
        let mut child = self.child.take().context("child vanished")?;
        child.kill()?;
        Ok(child.wait()?)
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        if self.child.is_some() {
            let _ = self.stop(Duration::from_secs(5));
        }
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
