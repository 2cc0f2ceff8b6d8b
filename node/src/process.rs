//! The entry point every process binary of the stack shares: one command line,
//! logging, signal handling and exit codes, so each `main.rs` only names its
//! kind and its node loop.

use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use se3_core::msg::ProcessKind;

use crate::context::{NodeContext, NodeError, NodeOptions, exit_code};

/// The command line of every node process (normally filled in by `se3 run`).
#[derive(Clone, Debug, clap::Args)]
pub struct NodeArgs {
    /// Resolved scenario file (TOML); default: every section at its default.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// Stack instance (services `se3/<instance>/...`); overrides `stack.instance`.
    #[arg(long)]
    pub instance: Option<String>,
    /// iceoryx2 file prefix; overrides `stack.iceoryx_prefix`.
    #[arg(long)]
    pub iceoryx_prefix: Option<String>,
    /// Lockstep clock (the plant waits for every command).
    #[arg(long, conflicts_with = "realtime")]
    pub lockstep: bool,
    /// Realtime clock (default).
    #[arg(long)]
    pub realtime: bool,
    /// Realtime: poll the inputs (yielding between polls) instead of sleeping: lowest latency, one
    /// core busy. (Lockstep polls its pipeline inputs anyway.)
    #[arg(long)]
    pub busy_poll: bool,
    /// Run on this CPU only (set by `se3 run` per `stack.cpu_pinning`).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Exit when the parent process dies (set by `se3 run`).
    #[arg(long)]
    pub die_with_parent: bool,
}

/// Sets up logging and Ctrl-C/SIGTERM handling, builds the node context
/// (`wait_for_start`: the plant waits for the launcher's start message) and
/// runs `node` (the node's loop: until `shutdown` is set or the run ends), mapping every outcome to the stack's exit codes.
pub fn main(
    kind: ProcessKind,
    args: NodeArgs,
    wait_for_start: bool,
    node: impl FnOnce(&NodeContext, &AtomicBool) -> Result<(), NodeError>,
) -> ExitCode {
    crate::logging::init_process_logging();
    if args.die_with_parent && !crate::os::die_with_parent(libc::SIGTERM) {
        tracing::warn!("cannot arrange to die with the parent");
    }
    let opts = NodeOptions {
        config: args.config,
        instance: args.instance,
        iceoryx_prefix: args.iceoryx_prefix,
        lockstep: args.lockstep,
        busy_poll: args.busy_poll,
        cpu: args.cpu,
        wait_for_start,
    };
    let ctx = match NodeContext::new(kind, &opts) {
        Ok(ctx) => ctx,
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(exit_code::CONFIG);
        }
    };
    // A launcher that takes the stop signals with `sigwait` blocks them, and a
    // child inherits that mask: unblock them, or the handler never runs.
    {
        use nix::sys::signal::{SigSet, SigmaskHow, Signal, pthread_sigmask};
        let mut set = SigSet::empty();
        for s in [Signal::SIGINT, Signal::SIGTERM, Signal::SIGHUP] {
            set.add(s);
        }
        if let Err(e) = pthread_sigmask(SigmaskHow::SIG_UNBLOCK, Some(&set), None) {
            tracing::warn!("cannot unblock the stop signals: {e}");
        }
    }
    let shutdown = Arc::new(AtomicBool::new(false));
    let flag = shutdown.clone();
    if let Err(e) = ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed)) {
        tracing::error!("cannot install the signal handler: {e}");
        return ExitCode::from(exit_code::RUNTIME);
    }
    match node(&ctx, &shutdown) {
        Ok(()) => ExitCode::from(exit_code::OK),
        Err(e) => {
            tracing::error!("{}: {e}", kind.executable());
            ExitCode::from(e.exit_code())
        }
    }
}

/// A stop asked for by a signal (SIGINT, SIGTERM or SIGHUP), and which one.
///
/// [`stop_on_signals`] blocks the three signals in the calling thread (so
/// in every thread started after it) and takes them in a thread of its own
/// with `sigwait`, which knows the signal (a handler such as `ctrlc` does
/// not). Until [`Stop::defer`] is called a signal ends the process at once
/// with [`EXIT_INTERRUPTED`] (nothing to clean up yet: a long preflight
/// stays interruptible); after it, the signal only sets the flag and the
/// caller stops what it started. Child processes start with an empty
/// signal mask (`std::process::Command` resets it).
#[derive(Debug, Default)]
pub struct Stop {
    requested: AtomicBool,
    signal: std::sync::atomic::AtomicI32,
    deferred: AtomicBool,
}

/// Exit code of a process stopped by SIGINT, SIGTERM or SIGHUP.
pub const EXIT_INTERRUPTED: u8 = 130;

impl Stop {
    /// The flag a signal sets (what the loops poll).
    pub fn flag(&self) -> &AtomicBool {
        &self.requested
    }

    /// Whether a stop was asked for.
    pub fn requested(&self) -> bool {
        self.requested.load(Ordering::Relaxed)
    }

    /// The signal that asked for the stop ("SIGTERM"), if one did.
    pub fn signal_name(&self) -> Option<&'static str> {
        let n = self.signal.load(Ordering::Relaxed);
        (n != 0)
            .then(|| nix::sys::signal::Signal::try_from(n).ok())
            .flatten()
            .map(nix::sys::signal::Signal::as_str)
    }

    /// "stopped by SIGTERM" (or "stopped" when no signal is known).
    pub fn describe(&self) -> String {
        match self.signal_name() {
            Some(s) => format!("stopped by {s}"),
            None => "stopped".to_string(),
        }
    }

    /// From now on a signal only sets the flag: the caller has started
    /// something (children, files) it must stop and clean up itself.
    pub fn defer(&self) {
        self.deferred.store(true, Ordering::SeqCst);
    }

    /// A signal arrived (the signal thread's side).
    fn on_signal(&self, signal: nix::sys::signal::Signal) {
        self.signal.store(signal as i32, Ordering::Relaxed);
        self.requested.store(true, Ordering::SeqCst);
        if !self.deferred.load(Ordering::SeqCst) {
            eprintln!("stopped by {} (nothing was started yet)", signal.as_str());
            std::process::exit(i32::from(EXIT_INTERRUPTED));
        }
    }
}

static STOP: std::sync::OnceLock<Stop> = std::sync::OnceLock::new();

/// Why the process is stopping: "stopped by SIGTERM" after a signal taken by
/// [`stop_on_signals`], else "stopped" (a library caller set the flag itself).
pub fn stop_description() -> String {
    STOP.get()
        .map_or_else(|| "stopped".to_string(), Stop::describe)
}

/// Arms the deferred stop of [`stop_on_signals`], if it is in use: from now on
/// a signal only sets the flag (the caller has things to stop and clean up).
pub fn defer_stop() {
    if let Some(stop) = STOP.get() {
        stop.defer();
    }
}

/// Takes SIGINT, SIGTERM and SIGHUP for the whole process (see [`Stop`]).
/// Call it first in `main`, before any thread starts, and once.
pub fn stop_on_signals() -> std::io::Result<&'static Stop> {
    use nix::sys::signal::{SigSet, Signal};
    if let Some(stop) = STOP.get() {
        return Ok(stop);
    }
    let stop = STOP.get_or_init(Stop::default);
    let mut set = SigSet::empty();
    for s in [Signal::SIGINT, Signal::SIGTERM, Signal::SIGHUP] {
        set.add(s);
    }
    set.thread_block().map_err(std::io::Error::from)?;
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            while let Ok(signal) = set.wait() {
                stop.on_signal(signal);
            }
        })?;
    Ok(stop)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_deferred_stop_names_the_signal_that_asked_for_it() {
        let stop = Stop::default();
        assert_eq!(stop.describe(), "stopped");
        stop.defer();
        stop.on_signal(nix::sys::signal::Signal::SIGTERM);
        assert!(stop.requested());
        assert_eq!(stop.signal_name(), Some("SIGTERM"));
        assert_eq!(stop.describe(), "stopped by SIGTERM");
    }
}
