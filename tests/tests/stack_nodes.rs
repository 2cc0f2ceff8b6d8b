//! Node-level tests: the real node loops (`se3_*::node::run`) in threads of
//! this test, each test on its own iceoryx2 prefix, with the test playing the
//! peers. A message with NaN is rejected, counted and never applied.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::ipc;
use se3_core::msg::{
    ActuatorCommand, ProcessKind, StateEstimate, Status, VehicleTruth, estimate_flags,
};
use se3_node::context::{NodeContext, NodeOptions};
use se3_node::{channel, logging, ports};
use se3_tests::stack;

fn context(tag: &str, kind: ProcessKind, extra: &str) -> (NodeContext, String) {
    logging::init_process_logging();
    let name = stack::unique(tag);
    let text = format!(
        "[stack]\ninstance = \"{name}\"\niceoryx_prefix = \"{}\"\n[run]\nduration_s = 2.0\n{extra}",
        stack::prefix_of(&name)
    );
    let path = stack::write_config(tag, &text);
    let ctx = NodeContext::new(
        kind,
        &NodeOptions {
            config: Some(path),
            ..Default::default()
        },
    )
    .expect("context");
    (ctx, name)
}

fn status_of(
    inlet: &ports::Inlet<ipc::Service, Status>,
    kind: ProcessKind,
    want: impl Fn(&Status) -> bool,
) -> Status {
    stack::wait_for(Duration::from_secs(10), || {
        inlet.wait(Duration::from_millis(20)).ok();
        let mut found = None;
        while let Ok(Some(s)) = inlet.take() {
            if s.process_kind() == Ok(kind) && want(&s) {
                found = Some(s);
            }
        }
        found
    })
    .expect("the status the test waits for")
}

#[test]
fn a_nan_estimate_is_rejected_counted_and_never_turned_into_a_command() {
    let (ctx, name) = context("nanest", ProcessKind::Controller, "");
    let stop = Arc::new(AtomicBool::new(false));
    let (c, s) = (ctx.clone(), stop.clone());
    let controller = std::thread::spawn(move || se3_controller::node::run::<ipc::Service>(&c, &s));

    let node = channel::create_node::<ipc::Service>(&ctx.iceoryx, &name, ProcessKind::Other)
        .expect("node");
    let est_ch =
        channel::open_channel::<ipc::Service, StateEstimate>(&node, &name).expect("estimate");
    let mut estimates = est_ch.outlet().expect("estimate publisher");
    let commands = channel::open_channel::<ipc::Service, ActuatorCommand>(&node, &name)
        .expect("command")
        .inlet(64)
        .expect("command subscriber");
    let statuses = channel::open_channel::<ipc::Service, Status>(&node, &name)
        .expect("status")
        .inlet(64)
        .expect("status sub");
    status_of(&statuses, ProcessKind::Controller, |_| true); // connected
    assert!(
        stack::wait_for(Duration::from_secs(5), || (est_ch.subscribers() >= 1)
            .then_some(()))
        .is_some()
    );

    let mut e = StateEstimate {
        flags: estimate_flags::PASSTHROUGH,
        ..Default::default()
    };
    e.set_state(&se3_controller::reference::PaperTrajectory::vehicle_initial_state());
    for k in 0..8u64 {
        let mut m = e;
        if k == 5 {
            m.position_m.y = f64::NAN;
        }
        estimates.publish(m, k, k * 2_000_000).expect("publish");
        std::thread::sleep(Duration::from_millis(2));
    }
    let status = status_of(&statuses, ProcessKind::Controller, |s| {
        s.received + s.rejected >= 8
    });
    let mut ticks = Vec::new();
    while let Ok(Some(c)) = commands.take() {
        assert!(c.thrust_n.is_finite() && c.thrust_n > 0.0);
        // The failsafe ladder's own commands once the estimates stop are not tracking commands.
        if !c.has_flag(se3_core::msg::command_flags::FAILSAFE) {
            ticks.push(c.header.tick);
        }
    }
    stop.store(true, Ordering::Relaxed);
    controller.join().expect("thread").expect("controller ran");
    assert_eq!((status.received, status.rejected), (7, 1), "{status:?}");
    assert_eq!(
        ticks,
        vec![0, 1, 2, 3, 4, 6, 7],
        "no command for the NaN estimate"
    );
}

#[test]
fn a_nan_command_is_rejected_by_the_plant_and_the_truth_stays_finite() {
    // A long command timeout: a scheduling hiccup of this test thread must not look like a dead controller.
    let (ctx, name) = context("nancmd", ProcessKind::Plant, "");
    let mut ctx = ctx;
    ctx.stack.command_timeout = Duration::from_secs(1);
    let stop = Arc::new(AtomicBool::new(false));
    let node = channel::create_node::<ipc::Service>(&ctx.iceoryx, &name, ProcessKind::Other)
        .expect("node");
    // Subscribe before the plant starts ticking.
    let truth = channel::open_channel::<ipc::Service, VehicleTruth>(&node, &name)
        .expect("truth")
        .inlet(8192)
        .expect("truth subscriber");
    let mut commands = channel::open_channel::<ipc::Service, ActuatorCommand>(&node, &name)
        .expect("command")
        .outlet()
        .expect("command publisher");
    let statuses = channel::open_channel::<ipc::Service, Status>(&node, &name)
        .expect("status")
        .inlet(256)
        .expect("status sub");
    let (c, s) = (ctx.clone(), stop.clone());
    let plant = std::thread::spawn(move || se3_plant::node::run::<ipc::Service>(&c, &s));
    // Play the controller: a hover command for every tick, NaN at tick 100.
    let mut sent = 0;
    let mut last_tick = 0;
    while last_tick < 1000 {
        truth.wait(Duration::from_millis(50)).expect("wait");
        while let Some(t) = truth.take().expect("receive") {
            last_tick = t.header.tick;
            let thrust = if last_tick == 100 {
                f64::NAN
            } else {
                0.456 * 9.81
            };
            let cmd = ActuatorCommand {
                thrust_n: thrust,
                ..Default::default()
            };
            commands
                .publish(cmd, last_tick, t.header.sample_time_ns)
                .expect("publish");
            sent += 1;
        }
    }
    let status = status_of(&statuses, ProcessKind::Plant, |s| {
        s.received + s.rejected >= sent
    });
    stop.store(true, Ordering::Relaxed);
    plant.join().expect("thread").expect("plant ran");
    assert_eq!(status.rejected, 1, "{status:?}");
    assert_eq!(status.received, sent - 1);
    assert_eq!(
        truth.counters().rejected,
        0,
        "every truth was finite and in range"
    );
    assert_eq!(
        status.failsafe_entries, 0,
        "one bad command is bridged by the last good one"
    );
}
