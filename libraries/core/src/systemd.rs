//! The service manager's notify protocol (sd_notify(3)) spoken directly: one datagram per
//! message to `$NOTIFY_SOCKET`. Outside systemd the variable is absent and every call does
//! nothing, so the same binary runs under a unit, under `fastrlap practice` and by hand.

use std::io;
use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::time::Duration;

/// A connection to the service manager, if one started this process.
#[derive(Debug)]
pub struct Notifier {
    socket: Option<(UnixDatagram, SocketAddr)>,
    watchdog: Option<Duration>,
}

impl Notifier {
    /// Reads `NOTIFY_SOCKET` (a path, or `@name` in the abstract namespace), `WATCHDOG_USEC`
    /// and `WATCHDOG_PID` (the watchdog is ours only when it names this process or is unset).
    pub fn from_env() -> Notifier {
        let socket = std::env::var_os("NOTIFY_SOCKET").and_then(|s| {
            let s = s.to_string_lossy().into_owned();
            let addr = match s.strip_prefix('@') {
                Some(name) => SocketAddr::from_abstract_name(name.as_bytes()),
                None => SocketAddr::from_pathname(&s),
            };
            match addr.and_then(|a| Ok((UnixDatagram::unbound()?, a))) {
                Ok(pair) => Some(pair),
                Err(e) => {
                    tracing::warn!(socket = %s, "cannot use NOTIFY_SOCKET: {e}");
                    None
                }
            }
        });
        let ours = std::env::var("WATCHDOG_PID")
            .ok()
            .and_then(|p| p.parse::<u32>().ok())
            .is_none_or(|pid| pid == std::process::id());
        let watchdog = std::env::var("WATCHDOG_USEC")
            .ok()
            .and_then(|u| u.parse::<u64>().ok())
            .filter(|&u| u > 0 && ours && socket.is_some())
            .map(Duration::from_micros);
        Notifier { socket, watchdog }
    }

    /// Whether a service manager listens.
    pub fn active(&self) -> bool {
        self.socket.is_some()
    }

    /// The unit's `WatchdogSec=`, when it set one for this process.
    pub fn watchdog(&self) -> Option<Duration> {
        self.watchdog
    }

    /// Sends newline-separated assignments (`READY=1`, `STATUS=...`).
    pub fn notify(&self, state: &str) -> io::Result<()> {
        match &self.socket {
            Some((socket, addr)) => socket.send_to_addr(state.as_bytes(), addr).map(|_| ()),
            None => Ok(()),
        }
    }
}

/// `STATUS=` carries one line: newlines would start new assignments.
pub fn status_line(text: &str) -> String {
    format!("STATUS={}", text.replace('\n', " "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_status_stays_one_assignment() {
        assert_eq!(status_line("a\nb"), "STATUS=a b");
    }
}
