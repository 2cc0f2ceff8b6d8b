//! `se3-sim-driver`: the project's plant and sensor models in ONE process,
//! written with the driver kit (`se3_node::driver`) as a driver author would
//! write a hardware driver. It is the reference driver of the kit: `se3 run
//! --plant target/release/se3-sim-driver` flies the stack through it, and
//! `se3 driver-check` is tested against it.
//!
//! Per tick `k`: publish truth `k` (a simulator knows it), the fix due at `k`
//! and IMU sample `k`; then get the command of tick `k` (lockstep: wait for
//! it; realtime: the newest one by the next deadline), apply it or the
//! driver's failsafe (the kit's watchdog), and step the model.
//!
//! `--break RULE` makes it violate one rule of the driver contract on
//! purpose, so the conformance checker's findings can be tested:
//! `tick-gap` (publishes every other tick), `no-attitude` (never sends the
//! AHRS attitude), `old-fix` (fixes measured 1 s before they are published,
//! beyond the estimator's buffer), `no-failsafe` (keeps applying the last
//! command however old), `no-heartbeat` (never publishes a status after the start).
//! `--no-truth` publishes no truth, as a real vehicle.

use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::Parser;
use iceoryx2::prelude::*;
use se3_core::msg::{ClockMode, Mode, ProcessKind};
use se3_core::time::monotonic_ns;
use se3_estimator::config::SensorConfig;
use se3_estimator::core::SensorsCore;
use se3_node::context::{NodeContext, NodeError};
use se3_node::driver::{DriverError, DriverPorts};
use se3_node::process::{self, NodeArgs};
use se3_node::timer::PeriodicTimer;
use se3_plant::core::{PlantCore, plant_params};

/// A rule of the driver contract to break on purpose (tests of `se3 driver-check`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum Break {
    TickGap,
    NoAttitude,
    OldFix,
    NoFailsafe,
    NoHeartbeat,
}

/// The plant and sensor models as one driver process (the driver kit's reference driver).
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    node: NodeArgs,
    /// Wait for the launcher's start message before tick 0.
    #[arg(long)]
    wait_for_start: bool,
    /// Break one rule of the driver contract (for testing checkers).
    #[arg(long, value_enum)]
    r#break: Option<Break>,
    /// Publish no truth, as a real vehicle (`se3 run` then records the estimate in its place).
    #[arg(long)]
    no_truth: bool,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let (broken, truth) = (args.r#break, !args.no_truth);
    process::main(
        ProcessKind::Driver,
        args.node,
        args.wait_for_start,
        |ctx, shutdown| run::<ipc::Service>(ctx, shutdown, broken, truth),
    )
}

fn run<S: Service>(
    ctx: &NodeContext,
    shutdown: &AtomicBool,
    broken: Option<Break>,
    publish_truth: bool,
) -> Result<(), NodeError> {
    if let Some(b) = broken {
        tracing::warn!("breaking the driver contract on purpose: {b:?}");
    }
    let params = plant_params(&ctx.config)?;
    let hover = DriverPorts::<S>::hover_thrust_n(params.vehicle().mass());
    let mut plant = PlantCore::new(
        params,
        ctx.run.initial_state()?,
        ctx.time,
        ctx.stack.failsafe,
    )?;
    let sensor_cfg: SensorConfig = ctx.config.section("sensors")?;
    let mut sensors = SensorsCore::new(&sensor_cfg, ctx.run.seed, ctx.time)?;
    let mut ports = DriverPorts::<S>::open(ctx, publish_truth, hover)?;
    tracing::info!(instance = ctx.instance(), clock = %ctx.clock, "se3-sim-driver ready");
    if !ports.wait_for_start(shutdown)? {
        return Ok(ports.stop()?);
    }
    let last_tick = ctx.last_tick();
    let dt_ns = ctx.time.dt_ns;
    let mut timer = PeriodicTimer::new(
        monotonic_ns(),
        dt_ns,
        ctx.stack.late_threshold.as_nanos() as u64,
    );
    let stop = || shutdown.load(Ordering::Relaxed);
    while !stop() {
        let k = plant.tick();
        let mut truth = plant.truth();
        skip_invalid(ports.publish_truth(k, truth).map(|_| ()))?;
        truth.header.tick = k;
        let sampled = (broken != Some(Break::TickGap) || k.is_multiple_of(2))
            .then(|| sensors.on_truth(&truth))
            .flatten();
        if let Some((fix, mut imu)) = sampled {
            if let Some(mut fix) = fix {
                if broken == Some(Break::OldFix) {
                    fix.measured_time_ns = fix.measured_time_ns.saturating_sub(1_000_000_000);
                }
                skip_invalid(ports.publish_pose(k, fix))?;
            }
            if broken == Some(Break::NoAttitude) {
                imu.flags = 0;
            }
            skip_invalid(ports.publish_imu(k, imu))?;
        }
        if k >= last_tick {
            break;
        }
        let command = match ctx.clock {
            ClockMode::Lockstep => {
                ports.pace(k, shutdown)?;
                ports.wait_command(k, ctx.stack.lockstep_timeout, shutdown)?
            }
            ClockMode::Realtime => {
                timer.wait(50, stop);
                ports.poll_command(k)?
            }
        };
        let applied = ports.wrench_to_apply()?;
        let use_command = if broken == Some(Break::NoFailsafe) {
            command.as_ref()
        } else {
            command.as_ref().filter(|_| !applied.failsafe)
        };
        plant.step(use_command);
        if broken != Some(Break::NoHeartbeat) {
            ports.housekeeping()?;
        }
    }
    if plant.tick() >= last_tick {
        ports.set_mode(Mode::Finished)?;
        while !stop() {
            std::thread::sleep(Duration::from_millis(20));
            if broken != Some(Break::NoHeartbeat) {
                ports.housekeeping()?;
            }
        }
    }
    Ok(ports.stop()?)
}

/// An invalid outgoing message (say, an IMU reading beyond the contract's
/// range after a crash) is not sent; the kit has counted and logged it. The
/// driver goes on: the estimator sees a missing sample, not a dead driver.
fn skip_invalid<T>(sent: Result<T, DriverError>) -> Result<(), DriverError> {
    match sent {
        Ok(_) | Err(DriverError::Invalid { .. }) => Ok(()),
        Err(e) => Err(e),
    }
}
