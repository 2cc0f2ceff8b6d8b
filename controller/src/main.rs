//! `se3-controller`: the tracking controller as a process of the stack.
//! Reads the resolved scenario (`[controller]`, `[reference]`, `[stack]`, `[run]`),
//! subscribes to `estimate`, publishes `command` (the only publisher allowed).

use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::Parser;
use iceoryx2::prelude::ipc;
use se3_core::msg::ProcessKind;
use se3_core::services::{NodeContext, NodeOptions, exit_code};

/// The se3 tracking controller process (normally started by `se3 run`).
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Resolved scenario file (TOML); default: every section at its default.
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Stack instance (services `se3/<instance>/...`); overrides `stack.instance`.
    #[arg(long)]
    instance: Option<String>,
    /// iceoryx2 file prefix; overrides `stack.iceoryx_prefix`.
    #[arg(long)]
    iceoryx_prefix: Option<String>,
    /// Lockstep clock (the plant waits for every command).
    #[arg(long, conflicts_with = "realtime")]
    lockstep: bool,
    /// Realtime clock (default).
    #[arg(long)]
    realtime: bool,
    /// Spin on the input instead of sleeping (lowest latency, one core busy).
    #[arg(long)]
    busy_poll: bool,
    /// Run on this CPU only (set by `se3 run` per `stack.cpu_pinning`).
    #[arg(long)]
    cpu: Option<usize>,
    /// Exit when the parent process dies (set by `se3 run`).
    #[arg(long)]
    die_with_parent: bool,
}

fn main() -> ExitCode {
    let args = Args::parse();
    se3_core::services::init_process_logging();
    if args.die_with_parent && !se3_core::clock::die_with_parent(libc::SIGTERM) {
        tracing::warn!("cannot arrange to die with the parent");
    }
    let opts = NodeOptions {
        config: args.config,
        instance: args.instance,
        iceoryx_prefix: args.iceoryx_prefix,
        lockstep: args.lockstep,
        busy_poll: args.busy_poll,
        cpu: args.cpu,
        wait_for_start: false,
    };
    let ctx = match NodeContext::new(ProcessKind::Controller, &opts) {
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
    match se3_controller::node::run::<ipc::Service>(&ctx, &shutdown) {
        Ok(()) => ExitCode::from(exit_code::OK),
        Err(e) => {
            tracing::error!("se3-controller: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
