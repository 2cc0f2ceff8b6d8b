//! A status subscriber of a test's own: the mode changes of every process of a
//! stack, seen from outside it (as an operator's monitor would).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::ipc;
use se3_core::msg::{Mode, ProcessKind, Status};
use se3_core::services;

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
    thread: std::thread::JoinHandle<StatusLog>,
}

impl Monitor {
    pub fn start(tag: &str) -> Self {
        let name = stack::unique(tag);
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || {
            let cfg = services::iceoryx_config(Some(&stack::prefix_of(&name))).expect("prefix");
            let node = services::create_node::<ipc::Service>(&cfg, &name, ProcessKind::Other)
                .expect("monitor node");
            let inlet = services::open_channel::<ipc::Service, Status>(&node, &name)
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
        Self { stop, thread }
    }

    pub fn finish(self) -> StatusLog {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().expect("monitor thread")
    }
}
