//! fastrlap-encoder: turns camera frames into features. Keeps the last three frames,
//! runs the frozen conv encoder (ONNX through ONNX Runtime) on them, and publishes the
//! features with the newest frame's stamp. Images never leave this service.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use fastrlap_core::bus::{Bus, BusPublisher, Delivery, Ipc, WaitSet, Wake, wait};
use fastrlap_core::config::Config;
use fastrlap_core::messages::{
    CameraFrame, FEATURE_DIM, FRAME_BYTES, FRAME_SIZE, Features, VehicleState, pose_features,
};
use fastrlap_inference::{Encoder, Runtime};

/// This often the newest features are offered to late subscribers.
const OFFER_HISTORY_EVERY: Duration = Duration::from_millis(500);
/// Frames per observation.
pub const STACK: usize = 3;
const PLANE: usize = FRAME_SIZE * FRAME_SIZE;
const FRAME_FLOATS: usize = 3 * PLANE;

/// The last three frames as CHW floats in [0, 1], in a ring.
#[derive(Debug, Clone)]
pub struct FrameStack {
    slots: Vec<f32>,
    /// Frames held (at most `STACK`).
    held: usize,
    /// Slot the next frame goes into.
    next: usize,
    last_seq: Option<u64>,
}

impl Default for FrameStack {
    fn default() -> Self {
        FrameStack {
            slots: vec![0.0; STACK * FRAME_FLOATS],
            held: 0,
            next: 0,
            last_seq: None,
        }
    }
}

impl FrameStack {
    /// Adds a frame (RGB, row-major). A sequence number that does not follow the last one
    /// (a restarted camera, dropped frames) starts the stack afresh, so a stack never
    /// mixes frames from before and after a gap.
    pub fn push(&mut self, rgb: &[u8], seq: u64) {
        assert_eq!(rgb.len(), FRAME_BYTES);
        if self.last_seq.is_none_or(|last| seq != last + 1) {
            self.held = 0;
        }
        self.last_seq = Some(seq);
        let slot = &mut self.slots[self.next * FRAME_FLOATS..(self.next + 1) * FRAME_FLOATS];
        let (r, rest) = slot.split_at_mut(PLANE);
        let (g, b) = rest.split_at_mut(PLANE);
        for (i, px) in rgb.chunks_exact(3).enumerate() {
            r[i] = f32::from(px[0]) / 255.0;
            g[i] = f32::from(px[1]) / 255.0;
            b[i] = f32::from(px[2]) / 255.0;
        }
        self.next = (self.next + 1) % STACK;
        self.held = (self.held + 1).min(STACK);
    }

    /// Writes the encoder input [9, 128, 128], oldest frame first; until three frames
    /// have arrived the oldest one stands in for the missing ones.
    pub fn write_input(&self, out: &mut [f32]) {
        assert_eq!(out.len(), STACK * FRAME_FLOATS);
        assert!(self.held > 0, "no frame yet");
        let newest = (self.next + STACK - 1) % STACK;
        for (k, dest) in out.chunks_exact_mut(FRAME_FLOATS).enumerate() {
            // k = 0 is the oldest of the three.
            let back = (STACK - 1 - k).min(self.held - 1);
            let slot = (newest + STACK - back) % STACK;
            dest.copy_from_slice(&self.slots[slot * FRAME_FLOATS..(slot + 1) * FRAME_FLOATS]);
        }
    }
}

/// What this run of the service does.
#[derive(Debug, Clone)]
pub struct Options {
    /// The encoder model; the config's `[encoder] model` if absent.
    pub model: Option<PathBuf>,
    /// Publish without ever dropping (lockstep simulation).
    pub lossless: bool,
    /// The state-based ablation: publish the pose estimate as the features, no camera.
    pub state_based: bool,
}

/// Loads the encoder named by the options or the config.
pub fn load_encoder(config: &Config, options: &Options) -> Result<Encoder> {
    let runtime = Runtime::init(config)?;
    let path = options
        .model
        .clone()
        .unwrap_or_else(|| config.resolve(&config.encoder.model));
    Ok(runtime.encoder(&path)?)
}

/// Runs until SIGINT/SIGTERM.
pub fn run(bus: &Bus, mut encoder: Encoder, options: &Options) -> Result<()> {
    let delivery = if options.lossless {
        Delivery::Lossless
    } else {
        Delivery::Lossy
    };
    let mut features = bus.publisher_with::<Features>(delivery)?;
    if options.state_based {
        return run_state_based(bus, &mut features);
    }
    let frames = bus.subscriber::<CameraFrame>()?;
    let waitset = bus.waitset()?;
    let _guard = waitset
        .attach_notification(frames.listener())
        .map_err(|e| anyhow::anyhow!("cannot wait on frames: {e:?}"))?;
    let info = encoder.info.clone();
    tracing::info!(
        model = %info.path.display(),
        version = info.version,
        sha256 = %info.sha256,
        lossless = options.lossless,
        "encoder ready"
    );

    let mut stack = FrameStack::default();
    let mut last_report = Instant::now();
    let mut last_offer = Instant::now();
    let (mut count, mut busy) = (0u64, Duration::ZERO);
    while next_wake(bus, &waitset, &features, &mut last_offer)? {
        frames.clear_events()?;
        while let Some(sample) = frames.receive()? {
            let started = Instant::now();
            let frame = sample.payload();
            stack.push(&frame.rgb, frame.stamp.seq);
            stack.write_input(encoder.input_mut());
            let values = encoder.run().context("encoder inference")?;
            features.publish(|f, _| {
                f.stamp = frame.stamp;
                f.sensor_time_ns = frame.sensor_time_ns;
                f.encoder_version = info.version;
                f.values.copy_from_slice(&values[..FEATURE_DIM]);
            })?;
            busy += started.elapsed();
            count += 1;
        }
        if last_report.elapsed() >= Duration::from_secs(5) {
            let secs = last_report.elapsed().as_secs_f64();
            tracing::info!(
                frames_per_s = count as f64 / secs,
                mean_ms = if count > 0 {
                    busy.as_secs_f64() * 1e3 / count as f64
                } else {
                    0.0
                },
                "encoding"
            );
            (count, busy) = (0, Duration::ZERO);
            last_report = Instant::now();
        }
    }
    Ok(())
}

/// Waits for input; false when termination was requested. Offers the newest features by
/// the clock, so that a controller restarted meanwhile gets the features a lockstep car waits
/// on (the car's own offers of its frame wake this loop without a frame).
fn next_wake(
    bus: &Bus,
    waitset: &WaitSet<Ipc>,
    features: &BusPublisher<Features>,
    last_offer: &mut Instant,
) -> Result<bool> {
    let wake = wait(waitset, OFFER_HISTORY_EVERY)?;
    if wake == Wake::Terminate || bus.termination_requested() {
        tracing::info!("termination requested");
        return Ok(false);
    }
    if last_offer.elapsed() >= OFFER_HISTORY_EVERY {
        features.offer_history()?;
        *last_offer = Instant::now();
    }
    Ok(true)
}

/// The state-based ablation: each state's pose estimate becomes its step's features.
fn run_state_based(bus: &Bus, features: &mut BusPublisher<Features>) -> Result<()> {
    let states = bus.subscriber::<VehicleState>()?;
    let waitset = bus.waitset()?;
    let _guard = waitset
        .attach_notification(states.listener())
        .map_err(|e| anyhow::anyhow!("cannot wait on states: {e:?}"))?;
    tracing::info!("encoder ready: state-based (pose estimate as features, no camera)");
    let mut last_offer = Instant::now();
    while next_wake(bus, &waitset, features, &mut last_offer)? {
        states.clear_events()?;
        while let Some(sample) = states.receive()? {
            let state = sample.payload();
            features.publish(|f, _| {
                f.stamp = state.stamp;
                f.sensor_time_ns = state.sensor_time_ns;
                f.encoder_version = 0;
                pose_features(state.pose, &mut f.values);
            })?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(v: u8) -> Vec<u8> {
        vec![v; FRAME_BYTES]
    }

    fn first_of_each(stack: &FrameStack) -> [f32; 3] {
        let mut input = vec![0.0; STACK * FRAME_FLOATS];
        stack.write_input(&mut input);
        [0, 1, 2].map(|k| input[k * FRAME_FLOATS])
    }

    #[test]
    fn stack_is_oldest_first_and_pads_with_the_oldest() {
        let mut s = FrameStack::default();
        s.push(&frame(10), 0);
        assert_eq!(first_of_each(&s), [10.0 / 255.0; 3]);
        s.push(&frame(20), 1);
        assert_eq!(
            first_of_each(&s),
            [10.0 / 255.0, 10.0 / 255.0, 20.0 / 255.0]
        );
        s.push(&frame(30), 2);
        s.push(&frame(40), 3);
        assert_eq!(
            first_of_each(&s),
            [20.0 / 255.0, 30.0 / 255.0, 40.0 / 255.0]
        );
        // A gap starts afresh.
        s.push(&frame(90), 9);
        assert_eq!(first_of_each(&s), [90.0 / 255.0; 3]);
    }

    #[test]
    fn pixels_become_chw_planes() {
        let mut rgb = vec![0u8; FRAME_BYTES];
        rgb[0] = 255; // pixel 0 red
        rgb[3 * 5 + 1] = 51; // pixel 5 green
        let mut s = FrameStack::default();
        s.push(&rgb, 0);
        let mut input = vec![0.0; STACK * FRAME_FLOATS];
        s.write_input(&mut input);
        let newest = &input[2 * FRAME_FLOATS..];
        assert_eq!(newest[0], 1.0);
        assert_eq!(newest[PLANE + 5], 0.2);
        assert_eq!(newest[2 * PLANE], 0.0);
    }
}
