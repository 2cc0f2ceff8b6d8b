//! `se3-commander`: the flight state machine as a process of the stack (a mission stack:
//! `reference.kind = "commander"`). Reads `[commander]`, `[mission]` (optional),
//! `[controller]`, `[stack]`, `[run]`; subscribes to `estimate` and `status`, serves the
//! `operator` requests, publishes `trajectory` (the only publisher allowed) and `mission`.

use std::process::ExitCode;

use clap::Parser;
use iceoryx2::prelude::ipc;
use se3_core::msg::ProcessKind;
use se3_node::process::{self, NodeArgs};

/// The se3 flight commander process (normally started by `se3 run --mission FILE`).
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    process::main(
        ProcessKind::Commander,
        args.node,
        false,
        se3_controller::commander::node::run::<ipc::Service>,
    )
}
