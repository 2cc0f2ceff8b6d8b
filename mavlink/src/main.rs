//! `se3-mavlink`: the MAVLink HIL driver of the se3 stack (PX4's side of the
//! PX4 simulator interface). Reads `[mavlink]`, `[vehicle]`, `[stack]` and
//! `[run]` of the resolved scenario; publishes `imu`, `pose` (and `truth`),
//! subscribes to `command`. Normally started by `se3 run --plant mavlink`.

use std::process::ExitCode;

use clap::Parser;
use iceoryx2::prelude::ipc;
use se3_core::msg::ProcessKind;
use se3_core::process::{self, NodeArgs};

/// The se3-mavlink driver of the se3 stack.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    node: NodeArgs,
    /// Wait for the launcher's start message before connecting.
    #[arg(long)]
    wait_for_start: bool,
}

fn main() -> ExitCode {
    let args = Args::parse();
    process::main(
        ProcessKind::Driver,
        args.node,
        args.wait_for_start,
        se3_mavlink::node::run::<ipc::Service>,
    )
}
