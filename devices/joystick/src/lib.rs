//! fastrlap-joystick: a gamepad through the Linux joystick interface (`/dev/input/js0`):
//! its 8-byte `js_event` records, and a reader thread that keeps the newest axes and
//! buttons and when the pad last spoke. Anything that delivers those records (a FIFO in
//! the tests) reads the same way.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use fastrlap_serial::lock;

/// Bytes of one record.
pub const EVENT_BYTES: usize = 8;
/// `type` bit: a button changed (value 0 or 1).
pub const JS_EVENT_BUTTON: u8 = 0x01;
/// `type` bit: an axis moved (value -32767..=32767).
pub const JS_EVENT_AXIS: u8 = 0x02;
/// `type` bit: the driver's initial state after opening, not a change.
pub const JS_EVENT_INIT: u8 = 0x80;
/// Axes and buttons kept (the joystick interface numbers them from 0).
pub const MAX_AXES: usize = 32;
pub const MAX_BUTTONS: usize = 64;

/// One `struct js_event` (linux/joystick.h), in the machine's byte order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JsEvent {
    /// The driver's timestamp, ms.
    pub time_ms: u32,
    pub value: i16,
    pub kind: u8,
    pub number: u8,
}

impl JsEvent {
    pub fn axis(time_ms: u32, number: u8, value: i16) -> JsEvent {
        JsEvent {
            time_ms,
            value,
            kind: JS_EVENT_AXIS,
            number,
        }
    }

    pub fn button(time_ms: u32, number: u8, pressed: bool) -> JsEvent {
        JsEvent {
            time_ms,
            value: i16::from(pressed),
            kind: JS_EVENT_BUTTON,
            number,
        }
    }

    pub fn from_bytes(b: [u8; EVENT_BYTES]) -> JsEvent {
        JsEvent {
            time_ms: u32::from_ne_bytes([b[0], b[1], b[2], b[3]]),
            value: i16::from_ne_bytes([b[4], b[5]]),
            kind: b[6],
            number: b[7],
        }
    }

    pub fn to_bytes(self) -> [u8; EVENT_BYTES] {
        let t = self.time_ms.to_ne_bytes();
        let v = self.value.to_ne_bytes();
        [t[0], t[1], t[2], t[3], v[0], v[1], self.kind, self.number]
    }
}

/// What the pad looks like now.
#[derive(Debug, Clone, Copy)]
pub struct PadState {
    /// Axis values scaled to [-1, 1] (the joystick interface's sign: up and left negative).
    pub axes: [f32; MAX_AXES],
    /// Bit `n` set while button `n` is held.
    pub buttons: u64,
    /// When the last record arrived (`None` before the first).
    pub last_event: Option<Instant>,
    /// Whether the device is open.
    pub connected: bool,
    /// Records read so far.
    pub events: u64,
}

impl Default for PadState {
    fn default() -> Self {
        PadState {
            axes: [0.0; MAX_AXES],
            buttons: 0,
            last_event: None,
            connected: false,
            events: 0,
        }
    }
}

impl PadState {
    /// Folds one record in; records for axes or buttons beyond those kept are ignored.
    pub fn apply(&mut self, e: JsEvent, at: Instant) {
        let kind = e.kind & !JS_EVENT_INIT;
        let n = e.number as usize;
        if kind & JS_EVENT_AXIS != 0 && n < MAX_AXES {
            self.axes[n] = (f32::from(e.value) / 32767.0).clamp(-1.0, 1.0);
        } else if kind & JS_EVENT_BUTTON != 0 && n < MAX_BUTTONS {
            if e.value != 0 {
                self.buttons |= 1 << n;
            } else {
                self.buttons &= !(1 << n);
            }
        }
        self.last_event = Some(at);
        self.events += 1;
    }

    pub fn button(&self, n: u8) -> bool {
        (n as usize) < MAX_BUTTONS && self.buttons & (1 << n) != 0
    }

    pub fn axis(&self, n: u8) -> f32 {
        self.axes.get(n as usize).copied().unwrap_or(0.0)
    }

    /// Whether the pad spoke within `within` (and is open).
    pub fn fresh(&self, now: Instant, within: Duration) -> bool {
        self.connected
            && self
                .last_event
                .is_some_and(|t| now.saturating_duration_since(t) <= within)
    }
}

/// A pad read by a thread of its own; reopened after it goes away.
pub struct Joystick {
    path: PathBuf,
    state: Arc<Mutex<PadState>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// How long the reader waits before opening a pad again after it went away.
const REOPEN_AFTER: Duration = Duration::from_millis(200);

impl Joystick {
    /// Starts reading `path` (`/dev/input/js0`, or a FIFO). A FIFO's open waits for its
    /// writer, so it happens on the reader thread; until then the pad is not connected.
    pub fn open(path: &Path) -> Joystick {
        let state = Arc::new(Mutex::new(PadState::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (path, state, stop) = (path.to_path_buf(), state.clone(), stop.clone());
            std::thread::Builder::new()
                .name("joystick".into())
                .spawn(move || read_forever(&path, &state, &stop))
                .ok()
        };
        if thread.is_none() {
            tracing::error!("cannot start the joystick reader thread");
        }
        Joystick {
            path: path.to_path_buf(),
            state,
            stop,
            thread,
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The pad as it is now.
    pub fn state(&self) -> PadState {
        *lock(&self.state)
    }
}

impl Drop for Joystick {
    fn drop(&mut self) {
        // The thread may sit in a blocking read or open; it ends with the process.
        self.stop.store(true, Ordering::Relaxed);
        drop(self.thread.take());
    }
}

fn read_forever(path: &Path, state: &Mutex<PadState>, stop: &AtomicBool) {
    let mut warned = false;
    while !stop.load(Ordering::Relaxed) {
        let mut file = match std::fs::File::open(path) {
            Ok(f) => f,
            Err(e) => {
                if !warned {
                    tracing::warn!(pad = %path.display(), "cannot open the gamepad: {e}; retrying");
                    warned = true;
                }
                std::thread::sleep(REOPEN_AFTER);
                continue;
            }
        };
        warned = false;
        tracing::info!(pad = %path.display(), "gamepad open");
        lock(state).connected = true;
        let mut buf = [0u8; EVENT_BYTES];
        let why = loop {
            match file.read_exact(&mut buf) {
                Ok(()) => lock(state).apply(JsEvent::from_bytes(buf), Instant::now()),
                Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                    break "it closed".to_string();
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => break e.to_string(),
            }
            if stop.load(Ordering::Relaxed) {
                return;
            }
        };
        {
            let mut s = lock(state);
            // Whatever was held is let go: a pad that comes back starts from rest.
            *s = PadState {
                events: s.events,
                ..PadState::default()
            };
        }
        tracing::warn!(pad = %path.display(), "gamepad lost ({why}): stopping; reopening");
        std::thread::sleep(REOPEN_AFTER);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    /// Records keep the kernel's layout: time, value, type, number.
    #[test]
    fn a_record_is_the_kernels_eight_bytes() {
        let e = JsEvent::axis(0x0102_0304, 3, -32767);
        let b = e.to_bytes();
        assert_eq!(&b[..4], &0x0102_0304u32.to_ne_bytes());
        assert_eq!(&b[4..6], &(-32767i16).to_ne_bytes());
        assert_eq!((b[6], b[7]), (JS_EVENT_AXIS, 3));
        assert_eq!(JsEvent::from_bytes(b), e);
    }

    /// Initial-state records count like changes; buttons set and clear; axes scale.
    #[test]
    fn the_state_follows_the_records() {
        let mut s = PadState::default();
        let now = Instant::now();
        s.apply(
            JsEvent {
                kind: JS_EVENT_BUTTON | JS_EVENT_INIT,
                ..JsEvent::button(0, 4, true)
            },
            now,
        );
        s.apply(JsEvent::axis(1, 1, -32767), now);
        s.apply(JsEvent::axis(1, 200, 5), now);
        assert!(s.button(4) && !s.button(5));
        assert_eq!(s.axis(1), -1.0);
        s.apply(JsEvent::button(2, 4, false), now);
        assert!(!s.button(4));
        assert_eq!(s.events, 4);
    }

    /// Through a real FIFO: the reader connects when the writer opens, follows its records,
    /// and lets everything go when the writer closes.
    #[test]
    fn a_fifo_reads_like_a_pad() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("js0");
        nix::unistd::mkfifo(&path, nix::sys::stat::Mode::S_IRWXU).unwrap();
        let pad = Joystick::open(&path);
        let mut w = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        w.write_all(&JsEvent::button(0, 4, true).to_bytes())
            .unwrap();
        w.write_all(&JsEvent::axis(0, 1, -16384).to_bytes())
            .unwrap();
        let until = Instant::now() + Duration::from_secs(10);
        while pad.state().events < 2 && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(5));
        }
        let s = pad.state();
        assert!(s.connected && s.button(4), "{s:?}");
        assert!((s.axis(1) + 0.5).abs() < 1e-3);
        assert!(s.fresh(Instant::now(), Duration::from_secs(5)));
        drop(w);
        while pad.state().connected && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(5));
        }
        let s = pad.state();
        assert!(!s.connected && !s.button(4) && s.axis(1) == 0.0, "{s:?}");
        assert!(!s.fresh(Instant::now(), Duration::from_secs(5)));
    }
}
