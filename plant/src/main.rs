//! `se3-plant`: the simulated vehicle as a process of the stack.
//! Reads the resolved scenario (`[vehicle]`, `[actuator]`, `[disturbance]`, `[plant]`,
//! `[stack]`, `[run]`), subscribes to `command`, publishes `truth` every tick.

use std::process::ExitCode;

use clap::Parser;
use iceoryx2::prelude::ipc;
use se3_core::msg::ProcessKind;
use se3_node::process::{self, NodeArgs};

/// The se3-plant process of the se3 stack (normally started by `se3 run`).
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    node: NodeArgs,
    /// Wait for the launcher's start message before tick 0.
    #[arg(long)]
    wait_for_start: bool,
}

fn main() -> ExitCode {
    let args = Args::parse();
    process::main(
        ProcessKind::Plant,
        args.node,
        args.wait_for_start,
        se3_plant::node::run::<ipc::Service>,
    )
}
