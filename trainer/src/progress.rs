//! A progress bar for long offline jobs: one redrawn line on a terminal, a log line every
//! 30 s otherwise (a service log or CI), both with the rate and the time left.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

pub struct Progress {
    what: String,
    total: u64,
    done: u64,
    start_done: u64,
    started: Instant,
    last_draw: Option<Instant>,
    terminal: bool,
}

impl Progress {
    pub fn new(what: &str, total: u64) -> Progress {
        Progress {
            what: what.to_string(),
            total,
            done: 0,
            start_done: 0,
            started: Instant::now(),
            last_draw: None,
            terminal: std::io::stderr().is_terminal(),
        }
    }

    /// Counts the rate from `done` (where a resumed job started), so that it covers this
    /// run's work only.
    pub fn resume_at(&mut self, done: u64) {
        self.done = done;
        self.start_done = done;
    }

    pub fn set(&mut self, done: u64, detail: &str) {
        self.done = done.min(self.total);
        let every = if self.terminal {
            Duration::from_millis(200)
        } else {
            Duration::from_secs(30)
        };
        let due = self.last_draw.is_none_or(|t| t.elapsed() >= every);
        if due || self.done == self.total {
            self.draw(detail);
            self.last_draw = Some(Instant::now());
        }
    }

    fn draw(&self, detail: &str) {
        let elapsed = self.started.elapsed().as_secs_f64();
        let rate = (self.done - self.start_done) as f64 / elapsed.max(1e-9);
        let left = if rate > 0.0 {
            format_duration((self.total - self.done) as f64 / rate)
        } else {
            "?".into()
        };
        let frac = self.done as f64 / self.total.max(1) as f64;
        if self.terminal {
            let width = 30;
            let filled = (frac * width as f64) as usize;
            eprint!(
                "\r{} [{}{}] {:>5.1}% {}/{} {:.1}/s, {} left {}\x1b[K",
                self.what,
                "#".repeat(filled),
                ".".repeat(width - filled),
                100.0 * frac,
                self.done,
                self.total,
                rate,
                left,
                detail
            );
            if self.done == self.total {
                eprintln!();
            }
            let _ = std::io::stderr().flush();
        } else {
            tracing::info!(
                done = self.done,
                total = self.total,
                per_s = format!("{rate:.2}"),
                left = %left,
                "{} {:.1}% {detail}",
                self.what,
                100.0 * frac
            );
        }
    }
}

fn format_duration(s: f64) -> String {
    let s = s.round() as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, s % 3600 / 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}
