//! Logging of the node binaries: `tracing` to stderr, iceoryx2's own logging quieted.

use iceoryx2::prelude::*;

/// Silences iceoryx2's own logging below `Error` (it logs a multi-KB dump
/// when it cleans up a dead node, which the stack reports itself).
pub fn quiet_iceoryx_logs() {
    set_log_level(LogLevel::Error);
}

/// Logging of a node binary: `tracing` to stderr, level from `SE3_LOG`
/// (default `info`), iceoryx2's own logging at `Error`.
pub fn init_process_logging() {
    init_logging("info");
}

/// Logging to stderr at `default` (an `EnvFilter` directive such as `"warn"`) unless
/// `SE3_LOG` says otherwise; iceoryx2's own logging at `Error`.
pub fn init_logging(default: &str) {
    quiet_iceoryx_logs();
    let filter = tracing_subscriber::EnvFilter::try_from_env("SE3_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(stderr_colour())
        .with_writer(std::io::stderr)
        .try_init();
}

/// Whether log lines on stderr get ANSI colours: only on a terminal, and
/// never when `NO_COLOR` is set to anything but the empty string (no-color.org).
pub fn stderr_colour() -> bool {
    colour_for(
        std::io::IsTerminal::is_terminal(&std::io::stderr()),
        std::env::var_os("NO_COLOR").as_deref(),
    )
}

fn colour_for(terminal: bool, no_color: Option<&std::ffi::OsStr>) -> bool {
    terminal && no_color.is_none_or(|v| v.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_colours_only_on_a_terminal_and_never_with_no_color() {
        use std::ffi::OsStr;
        assert!(colour_for(true, None));
        assert!(
            !colour_for(false, None),
            "a pipe or file gets no ANSI codes"
        );
        assert!(!colour_for(true, Some(OsStr::new("1"))));
        assert!(
            colour_for(true, Some(OsStr::new(""))),
            "empty NO_COLOR is unset"
        );
    }
}
