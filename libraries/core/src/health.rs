//! How an onboard service shows it is alive: to systemd (`READY=1`, `STATUS=`, `WATCHDOG=1`
//! through [`crate::systemd`]) and to `fastrlap status` (a [`Heartbeat`] on the bus a few
//! times a second). Both come from the service's own loop, never from a side thread, so a
//! loop that hangs or whose input has stopped goes quiet and systemd restarts it.

use std::fmt::Display;
use std::time::{Duration, Instant};

use crate::bus::{Bus, BusError, BusPublisher};
use crate::clock::monotonic_ns;
use crate::messages::Heartbeat;
use crate::systemd::{Notifier, status_line};

/// Heartbeats this often; loops wake at least this often to send them.
pub const BEAT_EVERY: Duration = Duration::from_millis(200);
/// A service whose newest heartbeat is older than this is dead to `fastrlap status`.
pub const ALIVE_WITHIN: Duration = Duration::from_millis(1000);

/// The onboard services, as heartbeats name them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum OnboardService {
    Sensors = 1,
    Encoder = 2,
    Controller = 3,
    Uplink = 4,
    Recorder = 5,
}

impl OnboardService {
    pub const ALL: [OnboardService; 5] = [
        OnboardService::Sensors,
        OnboardService::Encoder,
        OnboardService::Controller,
        OnboardService::Uplink,
        OnboardService::Recorder,
    ];

    pub fn from_u32(v: u32) -> Option<OnboardService> {
        OnboardService::ALL.into_iter().find(|s| *s as u32 == v)
    }

    /// `sensors`, `encoder`, ... (the unit is `fastrlap-<name>@<car>.service`).
    pub fn name(self) -> &'static str {
        match self {
            OnboardService::Sensors => "sensors",
            OnboardService::Encoder => "encoder",
            OnboardService::Controller => "controller",
            OnboardService::Uplink => "uplink",
            OnboardService::Recorder => "recorder",
        }
    }

    pub fn binary(self) -> &'static str {
        match self {
            OnboardService::Sensors => "fastrlap-sensors",
            OnboardService::Encoder => "fastrlap-encoder",
            OnboardService::Controller => "fastrlap-controller",
            OnboardService::Uplink => "fastrlap-uplink",
            OnboardService::Recorder => "fastrlap-recorder",
        }
    }
}

/// One service's liveness reporting.
pub struct Health {
    service: OnboardService,
    notifier: Notifier,
    beats: BusPublisher<Heartbeat>,
    ready: bool,
    status: String,
    errors: u32,
    last_error: Option<(String, u64)>,
    model_version: u64,
    /// Work since `window_start`, for the rate.
    window: (Instant, u64),
    rate_hz: f64,
    last_progress: Instant,
    last_beat: Option<Instant>,
    last_ping: Option<Instant>,
    /// A failed notification is logged once, not on every tick.
    notify_failed: bool,
}

impl Health {
    /// Starts reporting for `service` on `bus` (not ready yet).
    pub fn start(bus: &Bus, service: OnboardService) -> Result<Health, BusError> {
        let notifier = Notifier::from_env();
        if let Some(w) = notifier.watchdog() {
            tracing::info!(
                watchdog_ms = w.as_millis() as u64,
                "systemd watchdog armed: pinged while the loop does its work"
            );
        }
        let now = Instant::now();
        Ok(Health {
            service,
            notifier,
            beats: bus.publisher::<Heartbeat>()?,
            ready: false,
            status: "starting".into(),
            errors: 0,
            last_error: None,
            model_version: 0,
            window: (now, 0),
            rate_hz: 0.0,
            last_progress: now,
            last_beat: None,
            last_ping: None,
            notify_failed: false,
        })
    }

    /// The service is on the bus with its inputs open: tells systemd and the bus.
    pub fn ready(&mut self, status: &str) {
        self.ready = true;
        self.status = status.to_string();
        self.last_progress = Instant::now();
        self.send(&format!("READY=1\n{}", status_line(status)));
        self.beat();
    }

    /// What the service is doing, in a few words (sent when it changes).
    pub fn set_status(&mut self, status: impl Into<String>) {
        let status = status.into();
        if status != self.status {
            self.send(&status_line(&status));
            self.status = status;
        }
    }

    /// The loop did `items` of its work (0: it ran, with nothing to do, which for a service
    /// without a steady input is its work).
    pub fn progress(&mut self, items: u64) {
        self.window.1 += items;
        self.last_progress = Instant::now();
    }

    /// Something went wrong that the service survived; the newest is shown by `status`.
    pub fn error(&mut self, error: impl Display) {
        self.errors = self.errors.saturating_add(1);
        self.last_error = Some((error.to_string(), monotonic_ns()));
    }

    pub fn set_model_version(&mut self, version: u64) {
        self.model_version = version;
    }

    /// Called from every pass of the loop: a heartbeat when one is due, and the systemd
    /// watchdog's ping while the loop has done its work within half the watchdog period.
    pub fn tick(&mut self) {
        let now = Instant::now();
        if self.last_beat.is_none_or(|t| now - t >= BEAT_EVERY) {
            self.beat();
        }
        if let Some(period) = self.notifier.watchdog() {
            let working = self.ready && now - self.last_progress <= period / 2;
            let due = self.last_ping.is_none_or(|t| now - t >= period / 4);
            if working && due {
                self.send("WATCHDOG=1");
                self.last_ping = Some(now);
            }
        }
    }

    /// The service is stopping on purpose.
    pub fn stopping(&mut self, why: &str) {
        self.send(&format!("STOPPING=1\n{}", status_line(why)));
    }

    fn beat(&mut self) {
        let now = Instant::now();
        let (since, items) = self.window;
        let secs = (now - since).as_secs_f64();
        if secs >= 1.0 {
            self.rate_hz = items as f64 / secs;
            self.window = (now, 0);
        }
        let (service, ready, errors) = (self.service as u32, self.ready as u32, self.errors);
        let (rate_hz, model_version) = (self.rate_hz, self.model_version);
        let idle_ms = (now - self.last_progress).as_millis() as u64;
        let (status, last_error) = (&self.status, &self.last_error);
        let sent = self.beats.publish(|h, stamp| {
            h.stamp = stamp;
            h.service = service;
            h.pid = std::process::id();
            h.ready = ready;
            h.errors = errors;
            h.rate_hz = rate_hz;
            h.idle_ms = idle_ms;
            h.model_version = model_version;
            h.set_status(status);
            if let Some((text, at)) = last_error {
                h.set_last_error(text);
                h.last_error_ns = *at;
            }
        });
        if let Err(e) = sent {
            tracing::warn!("cannot publish a heartbeat: {e}");
        }
        self.last_beat = Some(now);
    }

    fn send(&mut self, state: &str) {
        if let Err(e) = self.notifier.notify(state)
            && !self.notify_failed
        {
            tracing::warn!("cannot notify systemd ({state:?}): {e}");
            self.notify_failed = true;
        }
    }
}
