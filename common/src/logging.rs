//! Logging of both binaries: tracing to stderr (progress and images own
//! stdout), filtered by `RUST_LOG` (default `info`), as JSON lines on request.

/// Installs the global subscriber; call once, first thing in `main`.
pub fn init(json: bool) {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let fmt = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(filter);
    if json {
        fmt.json().init();
    } else {
        fmt.init();
    }
}
