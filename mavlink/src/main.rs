//! `se3-mavlink`: the MAVLink HIL driver of the se3 stack (PX4's side of the
//! PX4 simulator interface). Reads `[mavlink]`, `[vehicle]`, `[stack]` and
//! `[run]` of the resolved scenario; publishes `imu`, `pose` (and `truth`),
//! subscribes to `command`. Normally started by `se3 run --plant mavlink`.

use std::process::ExitCode;

use clap::Parser;
use iceoryx2::prelude::ipc;
use se3_core::msg::ProcessKind;
use se3_node::driver::DriverArgs;
use se3_node::process::{self, NodeArgs};

/// The se3-mavlink driver of the se3 stack.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    node: NodeArgs,
    /// --wait-for-start (before connecting), and the restart options of se3 run.
    #[command(flatten)]
    driver: DriverArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let driver = args.driver;
    process::main(
        ProcessKind::Driver,
        args.node,
        driver.launched(),
        |ctx, shutdown| se3_mavlink::node::run::<ipc::Service>(ctx, &driver, shutdown),
    )
}
