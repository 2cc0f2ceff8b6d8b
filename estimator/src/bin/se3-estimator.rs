//! `se3-estimator`: the state estimator as a process of the stack.
//! Reads `[estimator]`, `[stack]`, `[run]`; subscribes to `imu` and `pose` (or to
//! `truth` with `kind = "passthrough"`), publishes `estimate` every IMU sample.

use std::process::ExitCode;

use clap::Parser;
use iceoryx2::prelude::ipc;
use se3_core::msg::ProcessKind;
use se3_node::process::{self, NodeArgs};

/// The se3-estimator process of the se3 stack (normally started by `se3 run`).
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    process::main(
        ProcessKind::Estimator,
        args.node,
        false,
        se3_estimator::node::run_estimator::<ipc::Service>,
    )
}
