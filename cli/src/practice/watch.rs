//! What the supervisor sees on the bus: ground truth (laps, collisions, paths), modes,
//! actors, steps and the trainer's progress.

use super::*;

/// What the supervisor has seen on the bus.
#[derive(Default)]
pub(super) struct Seen {
    /// Laps and collisions from the ground truth, across simulator restarts.
    pub(super) laps: LapCounter,
    /// The lap in progress and every completed lap's path (ground truth, m).
    pub(super) path: Vec<Vec2>,
    pub(super) lap_paths: Vec<Vec<Vec2>>,
    pub(super) next_step: u64,
    pub(super) mode: Option<DriveMode>,
    /// The e-stop holds (the sensors' telemetry says so).
    pub(super) estop: bool,
    pub(super) actor_on_car: Option<i64>,
    pub(super) progress: Option<TrainerProgress>,
    pub(super) new_laps: Vec<Lap>,
}

impl Seen {
    pub(super) fn elapsed_s(&self) -> f64 {
        self.laps.elapsed_s()
    }

    pub(super) fn truth(&mut self, t: SimTruth) {
        let seen = self.laps.observe(TruthPoint::from(&t));
        if seen.restarted {
            // A new simulator, from the start line.
            self.path.clear();
        }
        if let Some(lap) = seen.lap {
            self.new_laps.push(lap);
            self.lap_paths.push(std::mem::take(&mut self.path));
        }
        self.path.push(Vec2::new(t.pose[0], t.pose[1]));
    }

    pub(super) fn collisions_total(&self) -> u32 {
        self.laps.collisions_total()
    }
}

/// The topics the supervisor watches.
pub(super) struct Watch {
    pub(super) truth: BusSubscriber<SimTruth>,
    pub(super) telemetry: BusSubscriber<TelemetryEvent>,
    pub(super) steps: BusSubscriber<StepRecord>,
    pub(super) progress: BusSubscriber<TrainerProgress>,
}

impl Watch {
    pub(super) fn new(bus: &Bus) -> Result<Watch> {
        Ok(Watch {
            truth: bus.subscriber_with_buffer(SimTruth::MAX_BUFFER)?,
            telemetry: bus.subscriber_with_buffer(TelemetryEvent::MAX_BUFFER)?,
            steps: bus.subscriber_with_buffer(StepRecord::MAX_BUFFER)?,
            progress: bus.subscriber()?,
        })
    }

    pub(super) fn drain(&self, seen: &mut Seen) -> Result<()> {
        for l in [
            self.truth.listener(),
            self.telemetry.listener(),
            self.steps.listener(),
            self.progress.listener(),
        ] {
            l.try_wait(|_| {})
                .map_err(|e| anyhow::anyhow!("reading events: {e:?}"))?;
        }
        // In turns, so that no topic starves the others.
        const BATCH: usize = 32;
        loop {
            let n = self.truth.take(BATCH, |s| seen.truth(*s.payload()))?
                + self.telemetry.take(BATCH, |s| {
                    let e = s.payload();
                    match e.telemetry_kind() {
                        Some(TelemetryKind::ModeChange) => {
                            seen.mode = DriveMode::from_u32(e.index as u32)
                        }
                        Some(TelemetryKind::ModelLoaded) => seen.actor_on_car = Some(e.index),
                        Some(TelemetryKind::EstopLatched) => seen.estop = true,
                        Some(TelemetryKind::EstopReleased) => seen.estop = false,
                        _ => {}
                    }
                })?
                + self.steps.take(BATCH, |s| {
                    seen.next_step = seen.next_step.max(s.payload().step + 1)
                })?;
            if n == 0 {
                break;
            }
        }
        if let Some(p) = self.progress.latest()? {
            seen.progress = Some(*p.payload());
        }
        Ok(())
    }
}
