//! A status subscriber of a test's own: the mode changes of every process of a
//! stack, seen from outside it (as an operator's monitor would).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use iceoryx2::prelude::ipc;
use se3_core::msg::{Mode, ProcessKind, Status};
use se3_node::channel;

use crate::stack;

/// Every status a monitor saw: mode changes per process (publish time, kind, mode).
#[derive(Debug, Default)]
pub struct StatusLog {
    pub rejected: u64,
    pub changes: Vec<(u64, ProcessKind, Mode)>,
}

impl StatusLog {
    /// Publish time of the first change of `kind` to `mode` at or after `after_ns`.
    pub fn first(&self, kind: ProcessKind, mode: Mode, after_ns: u64) -> Option<u64> {
        self.changes
            .iter()
            .find(|(t, k, m)| *t >= after_ns && *k == kind && *m == mode)
            .map(|c| c.0)
    }

    /// The modes of `kind` in the order they were seen (repeats collapsed).
    pub fn modes_of(&self, kind: ProcessKind) -> Vec<Mode> {
        self.changes
            .iter()
            .filter(|c| c.1 == kind)
            .map(|c| c.2)
            .collect()
    }
}

/// A status subscriber of the test's own (a monitor), subscribed before the
/// stack starts.
pub struct Monitor {
    stop: Arc<AtomicBool>,
    /// The newest tick a vehicle (plant or driver) reported.
    vehicle_tick: Arc<AtomicU64>,
    thread: std::thread::JoinHandle<StatusLog>,
}

impl Monitor {
    pub fn start(tag: &str) -> Self {
        let name = stack::unique(tag);
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let vehicle_tick = Arc::new(AtomicU64::new(0));
        let newest = vehicle_tick.clone();
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || {
            let cfg = channel::iceoryx_config(Some(&stack::prefix_of(&name))).expect("prefix");
            let node = channel::create_node::<ipc::Service>(&cfg, &name, ProcessKind::Other)
                .expect("monitor node");
            let inlet = channel::open_channel::<ipc::Service, Status>(&node, &name)
                .expect("status")
                .inlet(256)
                .expect("status subscriber");
            ready_tx.send(()).expect("ready");
            let mut log = StatusLog::default();
            let mut last = [None; 8];
            loop {
                let stopping = flag.load(Ordering::Relaxed);
                inlet.wait(Duration::from_millis(10)).expect("wait");
                while let Some(s) = inlet.take().expect("take") {
                    let (Ok(kind), Ok(mode)) = (s.process_kind(), s.mode_kind()) else {
                        continue;
                    };
                    if matches!(kind, ProcessKind::Plant | ProcessKind::Driver) {
                        newest.fetch_max(s.header.tick, Ordering::Relaxed);
                    }
                    let slot = &mut last[kind as usize % 8];
                    if *slot != Some(mode) {
                        *slot = Some(mode);
                        log.changes.push((s.header.publish_time_ns, kind, mode));
                    }
                }
                if stopping {
                    break;
                }
            }
            log.rejected = inlet.counters().rejected;
            log
        });
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .expect("the monitor subscribed");
        Self {
            stop,
            vehicle_tick,
            thread,
        }
    }

    /// Waits until the vehicle reported tick `tick` (its status comes at 10 Hz) or
    /// `timeout` passed; returns whether it did.
    pub fn wait_for_tick(&self, tick: u64, timeout: Duration) -> bool {
        stack::wait_for(timeout, || {
            (self.vehicle_tick.load(Ordering::Relaxed) >= tick).then_some(())
        })
        .is_some()
    }

    pub fn finish(self) -> StatusLog {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().expect("monitor thread")
    }
}

/// Waits until the vehicle (plant or driver) of the stack `tag` names reported tick
/// `tick` on the status topic, or `timeout` passed; returns whether it did. What a
/// test waits on before it acts on a flying stack, instead of a fixed sleep.
pub fn wait_for_vehicle_tick(tag: &str, tick: u64, timeout: Duration) -> bool {
    let monitor = Monitor::start(tag);
    let reached = monitor.wait_for_tick(tick, timeout);
    monitor.finish();
    reached
}

/// `se3 run` as a child ([`stack::spawn_se3_run`]) once every process is up and the vehicle
/// reported tick `tick`: where a fault test starts before it breaks something.
pub fn flying_se3_run(
    tag: &str,
    extra: &[&str],
    tick: u64,
) -> (std::process::Child, stack::StackPids) {
    let mut child = stack::spawn_se3_run(tag, extra);
    let pids = stack::wait_for_stack(&mut child, tag, Duration::from_secs(20));
    assert!(
        wait_for_vehicle_tick(tag, tick, Duration::from_secs(30)),
        "the vehicle of {tag} never reached tick {tick}"
    );
    (child, stack::StackPids(pids))
}
