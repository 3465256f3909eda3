//! The one-line live view of a practice run.

use super::*;

/// The one-line live view.
pub(super) struct View {
    pub(super) tty: bool,
    pub(super) started: Instant,
    pub(super) last_draw: Option<Instant>,
    pub(super) last_updates: Option<(Instant, u64)>,
    pub(super) updates_per_s: f64,
    pub(super) minutes: f64,
}

impl View {
    pub(super) fn new(minutes: f64) -> View {
        let now = Instant::now();
        View {
            tty: std::io::stdout().is_terminal(),
            started: now,
            last_draw: None,
            last_updates: None,
            updates_per_s: 0.0,
            minutes,
        }
    }

    pub(super) fn line(&mut self, seen: &Seen) -> String {
        let updates = seen.progress.map_or(0, |p| p.updates);
        let now = Instant::now();
        match self.last_updates {
            Some((t, u)) if now.duration_since(t) >= Duration::from_secs(5) => {
                self.updates_per_s =
                    (updates - u.min(updates)) as f64 / now.duration_since(t).as_secs_f64();
                self.last_updates = Some((now, updates));
            }
            None => self.last_updates = Some((now, updates)),
            _ => {}
        }
        let since_lap = seen.elapsed_s() - seen.laps.laps().last().map_or(0.0, |l| l.t_s);
        let fmt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1} s"));
        let best = seen.laps.laps().iter().map(|l| l.lap_s).reduce(f64::min);
        let mode = match seen.mode {
            _ if seen.estop => "E-STOP",
            Some(DriveMode::Practice) => "PRACTICE",
            Some(DriveMode::Recover) => "RECOVER",
            Some(DriveMode::Scripted) => "SCRIPTED",
            Some(DriveMode::Teleop) => "TELEOP",
            Some(DriveMode::Stop) | None => "STOP",
        };
        format!(
            "{:5.1}/{:.0} min  {mode:<8}  lap {:5.1} s  last {}  best {}  laps {}  collisions {}  trainer {:.1} upd/s, actor v{} (car v{})  wall {:.0} s",
            seen.elapsed_s() / 60.0,
            self.minutes,
            since_lap,
            fmt(seen.laps.laps().last().map(|l| l.lap_s)),
            fmt(best),
            seen.laps.laps().len(),
            seen.collisions_total(),
            self.updates_per_s,
            seen.progress.map_or(0, |p| p.actor_version),
            seen.actor_on_car.map_or("-".into(), |v| v.to_string()),
            self.started.elapsed().as_secs_f64()
        )
    }

    pub(super) fn draw(&mut self, seen: &mut Seen) {
        let mut out = std::io::stdout().lock();
        for lap in seen.new_laps.drain(..) {
            let clear = if self.tty { "\r\x1b[2K" } else { "" };
            let _ = writeln!(
                out,
                "{clear}lap {:3}: {:6.2} s, {} collision(s), at {:.1} min",
                seen.laps.laps().len(),
                lap.lap_s,
                lap.collisions,
                lap.t_s / 60.0
            );
        }
        let every = if self.tty {
            Duration::from_millis(500)
        } else {
            Duration::from_secs(30)
        };
        if self.last_draw.is_none_or(|t| t.elapsed() >= every) {
            let line = self.line(seen);
            let _ = if self.tty {
                write!(out, "\r\x1b[2K{line}")
            } else {
                writeln!(out, "{line}")
            };
            let _ = out.flush();
            self.last_draw = Some(Instant::now());
        }
    }

    pub(super) fn finish(&self) {
        if self.tty {
            println!();
        }
    }
}
