//! The entry point every process binary of the stack shares: one command line,
//! logging, signal handling and exit codes, so each `main.rs` only names its
//! kind and its node loop.

use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::msg::ProcessKind;
use crate::services::{NodeContext, NodeError, NodeOptions, exit_code};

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
    /// Poll the inputs (yielding between polls) instead of sleeping: lowest latency, one core busy.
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
    crate::services::init_process_logging();
    if args.die_with_parent && !crate::clock::die_with_parent(libc::SIGTERM) {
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
