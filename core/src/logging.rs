//! Log setup shared by every binary: human-readable lines on stderr, or structured entries
//! in the journal when systemd connected stderr to it (`JOURNAL_STREAM`); `RUST_LOG` to
//! filter (default `info`); iceoryx2's own logs routed in through its `tracing` feature.

use std::os::unix::fs::MetadataExt;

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
                    .with(filter())
                    .with(journal)
                    .init();
                return;
            }
            // systemd without journald (a container, say): the stream still takes lines.
            Err(e) => eprintln!("journald is not reachable ({e}): logging to stderr"),
        }
    }
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_env_filter(filter())
        .init();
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
