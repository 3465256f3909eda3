//! Log setup shared by every binary: human-readable lines on stderr, or structured entries
//! in the journal when systemd connected stderr to it (`JOURNAL_STREAM`); `RUST_LOG` to
//! filter (default `info`); iceoryx2's own logs routed in through its `tracing` feature.

use std::collections::HashMap;
use std::os::unix::fs::MetadataExt;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use tracing_subscriber::Layer;
use tracing_subscriber::filter::Targets;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;

/// Installs the global subscriber; call once at the top of `main`.
pub fn init() {
    let filter = || {
        tracing_subscriber::EnvFilter::try_from_default_env()
            .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"))
    };
    if stderr_is_the_journal() {
        match tracing_journald::layer() {
            Ok(journal) => {
                tracing_subscriber::registry()
                    .with(journal.with_filter(filter()))
                    .with(access_refusals())
                    .init();
                return;
            }
            // systemd without journald (a container, say): the stream still takes lines.
            Err(e) => eprintln!("journald is not reachable ({e}): logging to stderr"),
        }
    }
    use std::io::IsTerminal;
    let lines = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    tracing_subscriber::registry()
        .with(lines.with_filter(filter()))
        .with(access_refusals())
        .init();
}

fn access_refusals<S>() -> impl Layer<S>
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
{
    AccessRefusals::default()
        .with_filter(Targets::new().with_target(ZENOH_ACCESS_CONTROL, tracing::Level::TRACE))
}

const ZENOH_ACCESS_CONTROL: &str = "zenoh::net::routing::interceptor::access_control";
/// One warning per key this often at most, however fast a peer keeps trying.
const REFUSALS_EVERY: Duration = Duration::from_secs(10);

/// zenoh's access control says what it refuses only at trace level, among a line for each
/// message it lets through. This passes on, as warnings, its refusals of puts on step and
/// telemetry keys: a car putting under another car's name, or a peer without a car's
/// certificate. (Refusals computed for keys a car only reads are not attempts, and stay
/// quiet.)
#[derive(Default)]
struct AccessRefusals {
    /// Per key: when it was last reported, and the refusals since.
    seen: Mutex<HashMap<String, (Instant, u64)>>,
}

#[derive(Default)]
struct Message(String);

impl tracing::field::Visit for Message {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
}

impl<S: tracing::Subscriber> Layer<S> for AccessRefusals {
    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        let mut message = Message::default();
        event.record(&mut message);
        let text = message.0;
        let Some((_, key)) = text.split_once("is unauthorized to Put (ingress) on ") else {
            return;
        };
        let key = key.trim();
        if !(key.ends_with("/steps") || key.ends_with("/telemetry")) {
            return;
        }
        let mut seen = self.seen.lock().unwrap_or_else(|e| e.into_inner());
        let now = Instant::now();
        let (last, count) = seen
            .entry(key.to_string())
            .or_insert((now - REFUSALS_EVERY, 0));
        *count += 1;
        if now.duration_since(*last) >= REFUSALS_EVERY {
            tracing::warn!(
                target: "fastrlap::access_control",
                key,
                refused = *count,
                "access control refused a put on {key} (zenoh: {text})"
            );
            *last = now;
            *count = 0;
        }
    }
}

/// True when `JOURNAL_STREAM` names the device and inode of this process's stderr, as
/// systemd sets it for `StandardError=journal` (a child that inherited the variable but
/// not the stream is not fooled).
fn stderr_is_the_journal() -> bool {
    let Some(stream) = std::env::var_os("JOURNAL_STREAM") else {
        return false;
    };
    let Some((dev, ino)) = stream.to_str().and_then(|s| s.split_once(':')) else {
        return false;
    };
    match std::fs::metadata("/proc/self/fd/2") {
        Ok(m) => dev.parse() == Ok(m.dev()) && ino.parse() == Ok(m.ino()),
        Err(_) => false,
    }
}

/// Ends a binary that failed: the error chain goes to the log and, in case the log is
/// filtered, as one plain line on stderr; the exit status is 1.
pub fn exit_on_error<E: std::fmt::Display>(program: &str, result: Result<(), E>) {
    if let Err(e) = result {
        tracing::error!("{e:#}");
        eprintln!("{program}: error: {e:#}");
        std::process::exit(1);
    }
}
