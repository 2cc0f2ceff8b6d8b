//! `se3-controller`: the tracking controller as a process of the stack.
//! Reads the resolved scenario (`[controller]`, `[reference]`, `[stack]`, `[run]`),
//! subscribes to `estimate`, publishes `command` (the only publisher allowed).

use std::process::ExitCode;

use clap::Parser;
use iceoryx2::prelude::ipc;
use se3_core::msg::ProcessKind;
use se3_node::process::{self, NodeArgs};

/// The se3 tracking controller process (normally started by `se3 run`).
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    process::main(
        ProcessKind::Controller,
        args.node,
        false,
        se3_controller::node::run::<ipc::Service>,
    )
}
