//! fastrlap-serial: the car's serial links (VESC, IMU, GPS) as raw ports read with a
//! deadline, and pseudo-terminal pairs on which tests and bring-up fakes play a device.
//!
//! A port is opened non-blocking and raw (no echo, no line editing, 8N1), so a driver never
//! stalls on a device that went quiet and sees an unplugged device as an error, not as
//! silence.

use std::fs::{File, OpenOptions};
use std::io::{self, Read, Write};
use std::os::fd::{AsFd, OwnedFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use nix::fcntl::OFlag;
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
use nix::sys::termios::{self, BaudRate, FlushArg, SetArg};

/// Why a serial port failed.
#[derive(Debug, thiserror::Error)]
pub enum SerialError {
    #[error("cannot open {path}: {source}")]
    Open { path: PathBuf, source: io::Error },
    #[error("{path} is not a serial port that can be configured: {source}")]
    Configure { path: PathBuf, source: nix::Error },
    #[error("baud rate {0} is not one Linux supports (9600 ... 4000000)")]
    Baud(u32),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error("{path} hung up (device unplugged or closed)")]
    HungUp { path: PathBuf },
}

/// A raw serial port.
pub struct SerialPort {
    file: File,
    path: PathBuf,
}

fn baud_rate(baud: u32) -> Result<BaudRate, SerialError> {
    Ok(match baud {
        9600 => BaudRate::B9600,
        19200 => BaudRate::B19200,
        38400 => BaudRate::B38400,
        57600 => BaudRate::B57600,
        115200 => BaudRate::B115200,
        230400 => BaudRate::B230400,
        460800 => BaudRate::B460800,
        921600 => BaudRate::B921600,
        1000000 => BaudRate::B1000000,
        2000000 => BaudRate::B2000000,
        3000000 => BaudRate::B3000000,
        4000000 => BaudRate::B4000000,
        other => return Err(SerialError::Baud(other)),
    })
}

/// Whether `baud` is a rate [`SerialPort::open`] accepts.
pub fn supported_baud(baud: u32) -> bool {
    baud_rate(baud).is_ok()
}

/// Makes `fd` raw 8N1 at `baud`, reads returning whatever is there.
fn make_raw(fd: impl AsFd, baud: Option<BaudRate>) -> nix::Result<()> {
    let mut t = termios::tcgetattr(&fd)?;
    termios::cfmakeraw(&mut t);
    if let Some(b) = baud {
        termios::cfsetspeed(&mut t, b)?;
    }
    t.control_chars[termios::SpecialCharacterIndices::VMIN as usize] = 0;
    t.control_chars[termios::SpecialCharacterIndices::VTIME as usize] = 0;
    termios::tcsetattr(&fd, SetArg::TCSANOW, &t)
}

impl SerialPort {
    /// Opens `path` raw at `baud` and drops whatever the device sent before.
    pub fn open(path: &Path, baud: u32) -> Result<SerialPort, SerialError> {
        let rate = baud_rate(baud)?;
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags((OFlag::O_NOCTTY | OFlag::O_NONBLOCK | OFlag::O_CLOEXEC).bits())
            .open(path)
            .map_err(|source| SerialError::Open {
                path: path.to_path_buf(),
                source,
            })?;
        let configure = |source| SerialError::Configure {
            path: path.to_path_buf(),
            source,
        };
        make_raw(&file, Some(rate)).map_err(configure)?;
        termios::tcflush(&file, FlushArg::TCIOFLUSH).map_err(configure)?;
        Ok(SerialPort {
            file,
            path: path.to_path_buf(),
        })
    }

    /// The path it was opened as.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn io(&self, source: io::Error) -> SerialError {
        SerialError::Io {
            path: self.path.clone(),
            source,
        }
    }

    /// Reads what arrives within `timeout` into `buf`: 0 bytes when nothing came.
    pub fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, SerialError> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            // Rounded up: a sub-millisecond rest must not spin.
            let ms = u16::try_from(left.as_micros().div_ceil(1000)).unwrap_or(u16::MAX);
            let mut fds = [PollFd::new(self.file.as_fd(), PollFlags::POLLIN)];
            match poll(&mut fds, PollTimeout::from(ms)) {
                Ok(0) => return Ok(0),
                Ok(_) => {}
                Err(nix::errno::Errno::EINTR) => continue,
                Err(e) => return Err(self.io(e.into())),
            }
            let events = fds[0].revents().unwrap_or(PollFlags::empty());
            match self.file.read(buf) {
                Ok(0) => {
                    return Err(SerialError::HungUp {
                        path: self.path.clone(),
                    });
                }
                Ok(n) => return Ok(n),
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                    if events.contains(PollFlags::POLLHUP) {
                        return Err(SerialError::HungUp {
                            path: self.path.clone(),
                        });
                    }
                    if Instant::now() >= deadline {
                        return Ok(0);
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                // A pseudo-terminal whose other end closed reads EIO, as does a USB
                // serial device that was unplugged.
                Err(e) if e.raw_os_error() == Some(nix::libc::EIO) => {
                    return Err(SerialError::HungUp {
                        path: self.path.clone(),
                    });
                }
                Err(e) => return Err(self.io(e)),
            }
        }
    }

    /// Writes all of `bytes`, waiting for room up to `timeout`.
    pub fn write_all(&mut self, bytes: &[u8], timeout: Duration) -> Result<(), SerialError> {
        write_all_within(&mut self.file, bytes, timeout).map_err(|e| match e.raw_os_error() {
            Some(nix::libc::EIO) => SerialError::HungUp {
                path: self.path.clone(),
            },
            _ => self.io(e),
        })
    }
}

/// Writes all of `bytes` to a non-blocking `file`, waiting for room up to `timeout`.
fn write_all_within(file: &mut File, mut bytes: &[u8], timeout: Duration) -> io::Result<()> {
    let deadline = Instant::now() + timeout;
    while !bytes.is_empty() {
        match file.write(bytes) {
            Ok(0) => return Err(io::Error::from(io::ErrorKind::WriteZero)),
            Ok(n) => bytes = &bytes[n..],
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    return Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        format!("{} bytes not written within {timeout:?}", bytes.len()),
                    ));
                }
                let ms = u16::try_from(left.as_millis()).unwrap_or(u16::MAX);
                let mut fds = [PollFd::new(file.as_fd(), PollFlags::POLLOUT)];
                match poll(&mut fds, PollTimeout::from(ms)) {
                    Ok(_) | Err(nix::errno::Errno::EINTR) => {}
                    Err(e) => return Err(e.into()),
                }
            }
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// A device's thread: it gets a stop flag, and dropping the worker sets it and joins.
pub struct Worker {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Worker {
    /// Runs `work` on a thread named `name` until it returns; it should return soon after
    /// its stop flag is set.
    pub fn spawn(
        name: &str,
        work: impl FnOnce(&AtomicBool) + Send + 'static,
    ) -> io::Result<Worker> {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || work(&flag))?;
        Ok(Worker {
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(2);

/// How a device link is doing, as every driver's status reports it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LinkHealth {
    /// The device answers now.
    pub connected: bool,
    /// Faults so far (each kind counted once while it keeps failing the same way).
    pub faults: u64,
    pub last_fault: Option<String>,
}

/// A driver's status, which holds its link's health.
pub trait HasLink {
    fn link(&mut self) -> &mut LinkHealth;
}

/// Locks a driver's shared state. It holds plain values that a panic elsewhere cannot
/// leave half-written, so a poisoned lock is taken as it is.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Keeps a device link up: runs `session` until it ends cleanly (`Ok`, asked to stop) or
/// `stop` is set. A session marks `connected` in `status` once the device answers. Each
/// error is a fault: counted and logged once per kind while it keeps failing the same way,
/// then retried after a backoff (100 ms doubling to 2 s; 100 ms again after a session that
/// came up).
pub fn keep_connected<S: HasLink, E: std::fmt::Display>(
    device: &str,
    port: &Path,
    stop: &AtomicBool,
    status: &Mutex<S>,
    mut session: impl FnMut() -> Result<(), E>,
) {
    let mut backoff = BACKOFF_MIN;
    let mut failing: Option<String> = None;
    while !stop.load(Ordering::Relaxed) {
        let result = session();
        let mut s = lock(status);
        let link = s.link();
        let came_up = std::mem::take(&mut link.connected);
        let fault = match result {
            Ok(()) => return,
            Err(e) => e.to_string(),
        };
        if came_up {
            backoff = BACKOFF_MIN;
            failing = None;
        }
        if failing.as_deref() != Some(fault.as_str()) {
            tracing::warn!(port = %port.display(), "{device}: {fault}; reconnecting");
            link.faults += 1;
            link.last_fault = Some(fault.clone());
            failing = Some(fault);
        }
        drop(s);
        let until = Instant::now() + backoff;
        while Instant::now() < until && !stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(10));
        }
        backoff = (backoff * 2).min(BACKOFF_MAX);
    }
}

/// A pseudo-terminal pair: a driver opens [`Pty::path`] as it would `/dev/ttyACM0`, and a
/// fake device reads and writes the other end.
pub struct Pty {
    device: File,
    path: PathBuf,
    /// Held so the device end does not read EIO before the driver has opened the path.
    _port: OwnedFd,
}

impl Pty {
    /// A new raw pair.
    pub fn open() -> io::Result<Pty> {
        let pair = nix::pty::openpty(None, None)?;
        make_raw(&pair.slave, None)?;
        make_raw(&pair.master, None)?;
        let path = nix::unistd::ttyname(&pair.slave)?;
        use nix::fcntl::{FcntlArg, FdFlag, fcntl};
        fcntl(&pair.master, FcntlArg::F_SETFL(OFlag::O_NONBLOCK))?;
        // Not inherited: a process started meanwhile (the driver under test) would keep the
        // device end open, and an unplugged fake would never hang up.
        for fd in [&pair.master, &pair.slave] {
            fcntl(fd, FcntlArg::F_SETFD(FdFlag::FD_CLOEXEC))?;
        }
        Ok(Pty {
            device: File::from(pair.master),
            path,
            _port: pair.slave,
        })
    }

    /// The path a driver opens.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Reads what the driver sent within `timeout` (0 bytes if nothing).
    pub fn read(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        let ms = u16::try_from(timeout.as_millis()).unwrap_or(u16::MAX);
        let mut fds = [PollFd::new(self.device.as_fd(), PollFlags::POLLIN)];
        match poll(&mut fds, PollTimeout::from(ms)) {
            Ok(0) | Err(nix::errno::Errno::EINTR) => return Ok(0),
            Ok(_) => {}
            Err(e) => return Err(e.into()),
        }
        match self.device.read(buf) {
            Ok(n) => Ok(n),
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => Ok(0),
            Err(e) => Err(e),
        }
    }

    /// Sends `bytes` to the driver.
    pub fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        write_all_within(&mut self.device, bytes, Duration::from_secs(1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_cross_a_pty_pair_both_ways_unchanged() {
        let mut pty = Pty::open().unwrap();
        let mut port = SerialPort::open(pty.path(), 115200).unwrap();
        // Every byte value, raw: no echo, no CR/LF translation, no flow control bytes eaten.
        let all: Vec<u8> = (0..=255u8).collect();
        pty.write_all(&all).unwrap();
        let mut got = Vec::new();
        let mut buf = [0u8; 512];
        while got.len() < all.len() {
            let n = port.read(&mut buf, Duration::from_secs(5)).unwrap();
            assert!(n > 0, "timed out after {} bytes", got.len());
            got.extend_from_slice(&buf[..n]);
        }
        assert_eq!(got, all);
        port.write_all(&all, Duration::from_secs(1)).unwrap();
        let mut back = Vec::new();
        while back.len() < all.len() {
            let n = pty.read(&mut buf, Duration::from_secs(5)).unwrap();
            assert!(n > 0, "timed out after {} bytes", back.len());
            back.extend_from_slice(&buf[..n]);
        }
        assert_eq!(back, all);
    }

    #[test]
    fn silence_is_zero_bytes_and_a_closed_device_is_a_hangup() {
        let pty = Pty::open().unwrap();
        let mut port = SerialPort::open(pty.path(), 115200).unwrap();
        let mut buf = [0u8; 16];
        assert_eq!(port.read(&mut buf, Duration::from_millis(20)).unwrap(), 0);
        drop(pty);
        let e = port.read(&mut buf, Duration::from_secs(1)).unwrap_err();
        assert!(matches!(e, SerialError::HungUp { .. }), "{e}");
    }

    #[test]
    fn a_missing_port_and_a_bad_baud_are_refused_by_name() {
        let e = SerialPort::open(Path::new("/nonexistent/ttyACM9"), 115200)
            .err()
            .unwrap();
        assert!(e.to_string().contains("/nonexistent/ttyACM9"), "{e}");
        let pty = Pty::open().unwrap();
        let e = SerialPort::open(pty.path(), 12345).err().unwrap();
        assert!(e.to_string().contains("12345"), "{e}");
        let e = SerialPort::open(Path::new("/dev/null"), 115200)
            .err()
            .unwrap();
        assert!(matches!(e, SerialError::Configure { .. }), "{e}");
    }
}
