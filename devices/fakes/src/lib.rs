//! fastrlap-fakes: devices of the car played on pseudo-terminals, each decoding what the
//! driver sends and answering as the device does, so the drivers under test are the ones
//! that run on the car. A fake sits behind a stable path (a symlink, as udev's
//! `/dev/serial/by-id/...`), so it can vanish and come back like an unplugged device.

pub mod gps;
pub mod um7;
pub mod vesc;

pub use gps::FakeGps;
pub use um7::FakeUm7;
pub use vesc::{FakeVesc, FakeVescLog, Trouble};

/// A device that talks on its own: a fake on `path` sending `message(n, t)` at `rate_hz`
/// (t = n / rate_hz, s) until stopped, reading and ignoring what the driver sends.
pub(crate) struct Broadcaster {
    path: std::path::PathBuf,
    _worker: fastrlap_serial::Worker,
}

impl Broadcaster {
    pub(crate) fn start(
        name: &str,
        path: &std::path::Path,
        rate_hz: f64,
        mut message: impl FnMut(u32, f64) -> Vec<u8> + Send + 'static,
    ) -> std::io::Result<Broadcaster> {
        use std::time::{Duration, Instant};
        let mut pty = fastrlap_serial::Pty::open()?;
        vesc::link(pty.path(), path)?;
        let what = name.to_string();
        let worker = fastrlap_serial::Worker::spawn(name, move |stop| {
            let start = Instant::now();
            let mut n = 0u32;
            let mut buf = [0u8; 256];
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let t = f64::from(n) / rate_hz;
                let due = start + Duration::from_secs_f64(t);
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    let _ = pty.read(&mut buf, wait);
                    continue;
                }
                if pty.write_all(&message(n, t)).is_err() {
                    tracing::debug!("{what}: nobody reading");
                }
                n += 1;
            }
        })?;
        Ok(Broadcaster {
            path: path.to_path_buf(),
            _worker: worker,
        })
    }

    pub(crate) fn path(&self) -> &std::path::Path {
        &self.path
    }
}

impl Drop for Broadcaster {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}
