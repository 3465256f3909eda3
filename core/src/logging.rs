//! Log setup shared by every binary: human-readable lines on stderr, `RUST_LOG` to filter
//! (default `info`), iceoryx2's own logs routed in through its `tracing` feature.

/// Installs the global subscriber; call once at the top of `main`.
pub fn init() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_env_filter(filter)
        .init();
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
