//! Lap and collision accounting from the simulator's ground truth, as it streams in (the
//! practice supervisor), as it was recorded (checks of a recording) or straight from an
//! in-process simulator (`fastrlap experiment`): one count, wherever it is made.

use fastrlap_core::messages::SimTruth;
use fastrlap_core::recording::TruthRecord;

use crate::metrics::Lap;

/// One ground-truth sample, as far as laps and collisions go.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthPoint {
    /// The simulator's publisher instance: a new one is a restarted simulator, back at the
    /// start line with its counts from zero.
    pub instance: u64,
    pub sim_time_s: f64,
    pub laps: u32,
    pub last_lap_s: f64,
    pub collisions: u32,
}

impl From<&SimTruth> for TruthPoint {
    fn from(t: &SimTruth) -> Self {
        TruthPoint {
            instance: t.stamp.instance,
            sim_time_s: t.sim_time_ns as f64 * 1e-9,
            laps: t.laps,
            last_lap_s: t.last_lap_s,
            collisions: t.collisions,
        }
    }
}

impl From<&TruthRecord> for TruthPoint {
    fn from(t: &TruthRecord) -> Self {
        TruthPoint {
            instance: t.instance,
            sim_time_s: t.sim_time_s,
            laps: t.laps,
            last_lap_s: t.last_lap_s,
            collisions: t.collisions,
        }
    }
}

/// What one sample changed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Observed {
    /// It came from a new simulator (not the first).
    pub restarted: bool,
    /// The lap it completed.
    pub lap: Option<Lap>,
}

/// Laps and collisions over one practice run, across restarts of the simulator.
#[derive(Debug, Clone, Default)]
pub struct LapCounter {
    /// Simulated time and collisions of the simulators before the current one.
    earlier_s: f64,
    earlier_collisions: u32,
    last: Option<TruthPoint>,
    /// Collisions at the start of the lap in progress, in the current simulator's count.
    lap_collisions_from: u32,
    laps: Vec<Lap>,
}

impl LapCounter {
    /// Takes the next sample (each once, in order: see `fastrlap_core::bus::Taken`).
    pub fn observe(&mut self, p: TruthPoint) -> Observed {
        let mut seen = Observed::default();
        if let Some(prev) = self.last
            && p.instance != prev.instance
        {
            self.earlier_s += prev.sim_time_s;
            self.earlier_collisions += prev.collisions;
            self.lap_collisions_from = 0;
            self.last = None;
            seen.restarted = true;
        }
        if let Some(prev) = self.last
            && p.laps > prev.laps
        {
            let lap = Lap {
                t_s: self.earlier_s + p.sim_time_s,
                lap_s: p.last_lap_s,
                collisions: p.collisions - self.lap_collisions_from,
            };
            self.lap_collisions_from = p.collisions;
            self.laps.push(lap.clone());
            seen.lap = Some(lap);
        }
        self.last = Some(p);
        seen
    }

    /// Simulated time since the start of the first simulator, s.
    pub fn elapsed_s(&self) -> f64 {
        self.earlier_s + self.last.map_or(0.0, |t| t.sim_time_s)
    }

    pub fn collisions_total(&self) -> u32 {
        self.earlier_collisions + self.last.map_or(0, |t| t.collisions)
    }

    pub fn laps(&self) -> &[Lap] {
        &self.laps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(instance: u64, t: f64, laps: u32, last_lap_s: f64, collisions: u32) -> TruthPoint {
        TruthPoint {
            instance,
            sim_time_s: t,
            laps,
            last_lap_s,
            collisions,
        }
    }

    #[test]
    fn laps_and_collisions_carry_over_a_restart() {
        let mut c = LapCounter::default();
        assert_eq!(c.observe(at(1, 0.0, 0, 0.0, 0)), Observed::default());
        c.observe(at(1, 10.0, 0, 0.0, 2));
        let lap = c.observe(at(1, 20.0, 1, 19.5, 3)).lap.unwrap();
        assert_eq!((lap.t_s, lap.lap_s, lap.collisions), (20.0, 19.5, 3));
        c.observe(at(1, 30.0, 1, 19.5, 4));
        // The simulator restarts: back to zero, under a new instance.
        let seen = c.observe(at(2, 0.0, 0, 0.0, 0));
        assert!(seen.restarted && seen.lap.is_none());
        c.observe(at(2, 5.0, 0, 0.0, 1));
        let lap = c.observe(at(2, 18.0, 1, 17.0, 1)).lap.unwrap();
        assert_eq!((lap.t_s, lap.collisions), (48.0, 1));
        assert_eq!(c.laps().len(), 2);
        assert_eq!(c.collisions_total(), 5);
        assert_eq!(c.elapsed_s(), 48.0);
    }

    #[test]
    fn time_going_back_in_one_simulator_is_not_a_restart() {
        let mut c = LapCounter::default();
        c.observe(at(1, 10.0, 0, 0.0, 0));
        c.observe(at(1, 11.0, 1, 9.0, 0));
        let seen = c.observe(at(1, 10.5, 1, 9.0, 0));
        assert!(!seen.restarted);
        assert_eq!(c.laps().len(), 1);
    }
}
