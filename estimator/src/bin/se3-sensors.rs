//! `se3-sensors`: the sensor model as a process of the stack.
//! Reads `[sensors]`, `[stack]`, `[run]`; subscribes to `truth`, publishes `imu`
//! (with the AHRS attitude) and delayed `pose` fixes.

use std::process::ExitCode;

use clap::Parser;
use iceoryx2::prelude::ipc;
use se3_core::msg::ProcessKind;
use se3_node::process::{self, NodeArgs};

/// The se3-sensors process of the se3 stack (normally started by `se3 run`).
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    process::main(
        ProcessKind::Sensors,
        args.node,
        false,
        se3_estimator::node::run_sensors::<ipc::Service>,
    )
}
