//! The car's camera as `[cars.NAME.camera]` describes it: a V4L2 device, a GStreamer
//! pipeline, or recorded buffers replayed. A device or pipeline that fails (unplugged, an
//! element's error, the end of its stream, no frame within two frame periods) is closed
//! and opened again with backoff, so the camera comes back without a restart.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use fastrlap_camera::{Converter, Crop, Format, Replay, V4l2Camera, pipeline};
use fastrlap_core::clock::monotonic_ns;
use fastrlap_core::config::{CameraConfig, CameraFormat, CameraSource};

/// The first wait before opening a failed camera again; it doubles up to the next.
const REOPEN_FIRST: Duration = Duration::from_millis(250);
const REOPEN_AT_MOST: Duration = Duration::from_secs(4);

/// What delivers the buffers.
enum Source {
    Device(Box<V4l2Camera>),
    #[cfg(feature = "gstreamer")]
    Pipeline(Box<fastrlap_camera::GstCamera>),
    /// With a moment of CLOCK_MONOTONIC, to stamp each buffer at the moment it stands for.
    Replay(Replay, Instant, u64),
}

/// A camera that turns its newest buffer into the 128x128 frame.
pub struct Camera {
    /// `[cars.NAME.camera]`, for messages.
    table: String,
    config: CameraConfig,
    converter: Converter,
    /// None while closed after a fault.
    source: Option<Source>,
    /// What closed it, said again while it stays closed.
    cause: String,
    /// Two frame periods: a camera that delivers nothing for that long is failing.
    deadline: Duration,
    reopen_at: Instant,
    backoff: Duration,
}

/// What a camera delivered while it was watched (`car probe`, `car camera --seconds`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Watched {
    /// What reads the camera, in words: `v4l2 mjpeg 640x480 ...`, or GStreamer's caps.
    pub caps: String,
    pub seconds: f64,
    /// Distinct frames (by capture time).
    pub frames: u64,
    /// Distinct frames a second.
    pub fps: f64,
    /// How old a frame was when it was read: now minus its capture time.
    pub age_p50_ms: f64,
    pub age_max_ms: f64,
    /// Times the camera failed after delivering, and came back after failing.
    pub faults: u64,
    pub recoveries: u64,
    /// What made it fail last (the cause, not the waits to open it again that follow).
    pub last_error: Option<String>,
}

impl Camera {
    /// Opens the camera of car `name`; a camera that cannot be opened at the start is an
    /// error (the service does not start blind).
    pub fn open(name: &str, c: &CameraConfig) -> Result<Camera> {
        let table = format!("[cars.{name}.camera]");
        let (w, h) = (c.width as usize, c.height as usize);
        let crop = match c.crop {
            Some([x, y, cw, ch]) => Crop {
                x: x as usize,
                y: y as usize,
                width: cw as usize,
                height: ch as usize,
            },
            None => Crop::centered_square(w, h),
        };
        let converter = Converter::new(format(c), w, h, crop).with_context(|| table.clone())?;
        let source = open_source(c).with_context(|| table.clone())?;
        Ok(Camera {
            table,
            config: c.clone(),
            converter,
            source: Some(source),
            cause: String::new(),
            deadline: Duration::from_secs_f64(2.0 / c.fps),
            reopen_at: Instant::now(),
            backoff: REOPEN_FIRST,
        })
    }

    /// Writes the newest frame into `rgb`; returns its capture time on CLOCK_MONOTONIC.
    pub fn frame(&mut self, rgb: &mut [u8]) -> Result<u64> {
        if self.source.is_none() {
            self.reopen()?;
        }
        let (converter, deadline) = (&mut self.converter, self.deadline);
        let read = match self.source.as_mut() {
            None => bail!("closed"),
            Some(Source::Device(camera)) => camera
                .newest(deadline)
                .map(|(bytes, captured)| (converter.frame(bytes, rgb), captured)),
            #[cfg(feature = "gstreamer")]
            Some(Source::Pipeline(camera)) => {
                camera.newest(deadline, |rows| converter.frame(rows, rgb))
            }
            Some(Source::Replay(replay, anchor, anchor_ns)) => {
                let (buffer, at) = replay.newest();
                let since = at.saturating_duration_since(*anchor).as_nanos() as u64;
                Ok((converter.frame(buffer, rgb), Some(*anchor_ns + since)))
            }
        };
        match read {
            // A buffer that does not convert is the buffer's fault, not the device's.
            Ok((converted, captured)) => {
                converted?;
                Ok(captured.unwrap_or_else(monotonic_ns))
            }
            Err(e) => {
                self.source = None;
                self.reopen_at = Instant::now() + self.backoff;
                self.cause = e.to_string();
                bail!(
                    "{} (closed; opened again in {} ms)",
                    self.cause,
                    self.backoff.as_millis()
                )
            }
        }
    }

    fn reopen(&mut self) -> Result<()> {
        let now = Instant::now();
        if now < self.reopen_at {
            bail!(
                "{} (closed; opened again in {} ms)",
                self.cause,
                (self.reopen_at - now).as_millis()
            );
        }
        match open_source(&self.config) {
            Ok(source) => {
                tracing::info!(camera = %self.table, "camera opened again");
                self.backoff = REOPEN_FIRST;
                self.source = Some(source);
                Ok(())
            }
            Err(e) => {
                let wait = self.backoff;
                self.reopen_at = now + wait;
                self.backoff = (wait * 2).min(REOPEN_AT_MOST);
                bail!(
                    "{} (opening it again failed: {e:#}; next try in {} ms)",
                    self.cause,
                    wait.as_millis()
                )
            }
        }
    }

    /// Reads frames for `over` as the sensors service would, through its faults, and says
    /// what came; the newest distinct frame is left in `rgb`.
    pub fn watch(&mut self, over: Duration, rgb: &mut [u8]) -> Watched {
        let mut frame = vec![0u8; rgb.len()];
        let (mut ages, mut last, mut failing) = (Vec::new(), None, false);
        let (mut faults, mut recoveries, mut last_error) = (0, 0, None);
        let (mut first, mut newest) = (None, 0u64);
        let start = Instant::now();
        while start.elapsed() < over {
            match self.frame(&mut frame) {
                Ok(captured) => {
                    let now = monotonic_ns();
                    if failing {
                        recoveries += 1;
                        failing = false;
                    }
                    if last != Some(captured) {
                        ages.push(now.saturating_sub(captured) as f64 * 1e-6);
                        first.get_or_insert(captured);
                        newest = captured;
                        last = Some(captured);
                        rgb.copy_from_slice(&frame);
                    }
                }
                Err(e) => {
                    if !failing {
                        faults += 1;
                        failing = true;
                        tracing::warn!("camera: {e:#}");
                        last_error = Some(format!("{e:#}"));
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        }
        let frames = ages.len() as u64;
        let span = first.map_or(0.0, |f| newest.saturating_sub(f) as f64 * 1e-9);
        ages.sort_by(f64::total_cmp);
        Watched {
            caps: self.caps(),
            seconds: start.elapsed().as_secs_f64(),
            frames,
            fps: if span > 0.0 {
                (frames - 1) as f64 / span
            } else {
                0.0
            },
            age_p50_ms: ages.get(ages.len() / 2).copied().unwrap_or(0.0),
            age_max_ms: ages.last().copied().unwrap_or(0.0),
            faults,
            recoveries,
            last_error,
        }
    }

    /// What reads the camera and what it was asked or granted, in words.
    pub fn caps(&self) -> String {
        let c = &self.config;
        let size = format!("{}x{} at {} frames/s asked", c.width, c.height, c.fps);
        match &self.source {
            Some(Source::Device(d)) => match d.fps() {
                Some(fps) => format!(
                    "v4l2 {:?} {}x{} at {fps:.2} frames/s granted ({} asked)",
                    c.format, c.width, c.height, c.fps
                )
                .to_lowercase(),
                None => format!("v4l2 {:?} {size}", c.format).to_lowercase(),
            },
            #[cfg(feature = "gstreamer")]
            Some(Source::Pipeline(p)) => p.caps().unwrap_or_else(|| "not negotiated".into()),
            Some(Source::Replay(..)) => {
                format!("replay of {:?} buffers, {size}", c.format).to_lowercase()
            }
            None => "closed".into(),
        }
    }
}

fn format(c: &CameraConfig) -> Format {
    match (c.source, c.format) {
        (CameraSource::Gstreamer, _) | (CameraSource::V4l2, CameraFormat::Bgrx) => Format::Bgrx,
        (CameraSource::V4l2, CameraFormat::Mjpeg) => Format::Mjpeg,
        (CameraSource::V4l2, CameraFormat::Yuyv) => Format::Yuyv,
    }
}

fn open_source(c: &CameraConfig) -> Result<Source> {
    match c.source {
        CameraSource::V4l2 => {
            let kind = std::fs::metadata(&c.device)
                .with_context(|| format!("device {}", c.device.display()))?;
            if kind.is_file() {
                let (w, h) = (c.width as usize, c.height as usize);
                // Before the replay starts, so that every buffer's moment is after it.
                let (anchor, anchor_ns) = (Instant::now(), monotonic_ns());
                let replay = Replay::open(&c.device, format(c), w, h, c.fps)?;
                tracing::info!(device = %c.device.display(), buffers = replay.len(), "camera: replaying recorded buffers");
                return Ok(Source::Replay(replay, anchor, anchor_ns));
            }
            let camera = V4l2Camera::open(&c.device, format(c), c.width, c.height, c.fps)?;
            tracing::info!(device = %c.device.display(), width = c.width, height = c.height, fps = c.fps, format = ?c.format, "camera streaming");
            Ok(Source::Device(Box::new(camera)))
        }
        CameraSource::Gstreamer => {
            let spec = c.pipeline.as_deref().unwrap_or_default();
            let at = pipeline::Request {
                width: c.width,
                height: c.height,
                fps: c.fps,
            };
            let description = pipeline::describe(spec, &c.device, c.sensor_id, at)
                .map_err(|e| anyhow::anyhow!("pipeline {e}"))?;
            open_pipeline(&description, c)
        }
    }
}

#[cfg(feature = "gstreamer")]
fn open_pipeline(description: &str, c: &CameraConfig) -> Result<Source> {
    let camera = fastrlap_camera::GstCamera::open(description, c.width, c.height)?;
    tracing::info!(
        pipeline = description,
        caps = camera.caps().unwrap_or_default(),
        "camera streaming"
    );
    Ok(Source::Pipeline(Box::new(camera)))
}

#[cfg(not(feature = "gstreamer"))]
fn open_pipeline(_description: &str, _c: &CameraConfig) -> Result<Source> {
    Err(fastrlap_camera::CameraError::NoGstreamer.into())
}
