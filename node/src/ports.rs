//! The node plumbing over the channels of [`super`]: a publisher that stamps
//! headers and wakes subscribers ([`Outlet`]), a subscriber that validates,
//! counts and detects gaps ([`Inlet`]), the heartbeat ([`StatusReporter`]) and
//! dead-peer detection by name ([`PeerWatch`]).
//!
//! Nothing here allocates per message: samples are copied out of shared
//! memory at once (`*sample.payload()`), so no sample is held across calls.

use std::cell::{Cell, RefCell};

use iceoryx2::node::{Node, NodeView};
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event;
use se3_core::msg::{
    ClockMode, ControlCommand, Header, Invalid, Message, Mode, ProcessKind, RECORDER_WINDOW_TICKS,
    RunControl, Status,
};
use se3_core::time::monotonic_ns;
use se3_core::topics::EVENT_PUBLISHER_DEAD;

use crate::error::ContractError;

/// Lockstep pacing by the launcher's recording: the vehicle process (plant or
/// driver) stays within [`RECORDER_WINDOW_TICKS`] of the newest `Progress`
/// tick on the control topic, so the recorder never loses a sample.
#[derive(Clone, Copy, Debug, Default)]
pub struct RecorderPace {
    recorded: u64,
}

impl RecorderPace {
    /// Before publishing tick `tick`: waits (in 10 ms listener waits) while the
    /// recorder is a whole window behind; returns early on `shutdown`.
    pub fn wait<S: Service>(
        &mut self,
        control_in: &Inlet<S, RunControl>,
        tick: u64,
        shutdown: &std::sync::atomic::AtomicBool,
    ) -> Result<(), ContractError> {
        let stopped = || shutdown.load(std::sync::atomic::Ordering::Relaxed);
        if tick.is_multiple_of(256) || tick >= self.recorded + RECORDER_WINDOW_TICKS {
            self.take(control_in)?;
        }
        while tick >= self.recorded + RECORDER_WINDOW_TICKS && !stopped() {
            control_in.wait(std::time::Duration::from_millis(10))?;
            self.take(control_in)?;
        }
        Ok(())
    }

    /// Takes the queued `Progress` ticks.
    fn take<S: Service>(&mut self, control_in: &Inlet<S, RunControl>) -> Result<(), ContractError> {
        while let Some(c) = control_in.take()? {
            if ControlCommand::try_from(c.command) == Ok(ControlCommand::Progress) {
                self.recorded = self.recorded.max(c.tick);
            }
        }
        Ok(())
    }
}

/// At most one log line per `period_ns`, counting what it suppressed.
#[derive(Clone, Copy, Debug)]
pub struct RateLimit {
    period_ns: u64,
    next_ns: u64,
    suppressed: u64,
}

impl RateLimit {
    pub fn new(period_ns: u64) -> Self {
        Self {
            period_ns,
            next_ns: 0,
            suppressed: 0,
        }
    }

    /// `Some(suppressed since the last line)` when a line may be logged now.
    pub fn allow(&mut self, now_ns: u64) -> Option<u64> {
        if now_ns >= self.next_ns {
            self.next_ns = now_ns + self.period_ns;
            let s = self.suppressed;
            self.suppressed = 0;
            Some(s)
        } else {
            self.suppressed += 1;
            None
        }
    }
}

/// A publisher of one topic: stamps the [`Header`] and notifies listeners.
pub struct Outlet<S: Service, M: Message> {
    service: String,
    publisher: Publisher<S, M, ()>,
    notifier: Notifier<S>,
    seq: u64,
    published: u64,
    /// Test-only fault injection (`[faults]`); `None` in every normal run.
    faults: Option<Box<crate::faults::Injector>>,
}

impl<S: Service, M: Message> Outlet<S, M> {
    pub(crate) fn new(
        service: String,
        publisher: Publisher<S, M, ()>,
        notifier: Notifier<S>,
    ) -> Self {
        Self {
            service,
            publisher,
            notifier,
            seq: 0,
            published: 0,
            faults: None,
        }
    }

    /// Publishes `msg` for truth tick `tick` at simulated time `sample_time_ns`
    /// (the header is overwritten) and wakes the listeners. Returns the header sent.
    pub fn publish(
        &mut self,
        mut msg: M,
        mut tick: u64,
        mut sample_time_ns: u64,
    ) -> Result<Header, ContractError> {
        if let Some(f) = self.faults.as_mut() {
            f.apply(&mut msg, &mut tick, &mut sample_time_ns);
        }
        let header = Header {
            seq: self.seq,
            tick,
            sample_time_ns,
            publish_time_ns: monotonic_ns(),
        };
        *msg.header_mut() = header;
        self.seq += 1;
        self.publisher
            .send_copy(msg)
            .map_err(|e| ContractError::port(&self.service, "sending", e))?;
        self.published += 1;
        // Pairs with the fence of a lockstep input that makes its listener
        // (`Inlet::wait_lockstep`): the sample or the listener is seen.
        std::sync::atomic::fence(std::sync::atomic::Ordering::SeqCst);
        self.notifier
            .notify()
            .map_err(|e| ContractError::port(&self.service, "notifying", e))?;
        Ok(header)
    }

    /// Test-only: corrupts the messages `plan` names for this topic (`[faults]`);
    /// an empty plan leaves the outlet as it is.
    pub fn with_faults(mut self, plan: &crate::faults::FaultPlan) -> Self {
        self.faults = plan.injector(M::TOPIC).map(Box::new);
        self
    }

    /// Advances the sequence number without sending (tests: simulates lost samples).
    pub fn skip_sequence_numbers(&mut self, n: u64) {
        self.seq += n;
    }

    /// Messages sent so far.
    pub fn published(&self) -> u64 {
        self.published
    }

    pub fn service(&self) -> &str {
        &self.service
    }
}

/// A listener made only while a lockstep pipeline input sleeps through a stall.
struct OnDemandListener<S: Service> {
    event: event::PortFactory<S>,
    /// The process may run on one CPU only (as `se3 run` pins a lockstep
    /// stack): a turn of the others without a sample means this process takes
    /// its turns out of the pipeline's order ([`Inlet::wait_lockstep`]).
    one_cpu: bool,
    listener: RefCell<Option<Listener<S>>>,
}

/// Counters of an [`Inlet`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct InletCounters {
    /// Valid messages handed out.
    pub received: u64,
    /// Messages that failed `validate()` (never handed out).
    pub rejected: u64,
    /// Sequence-number gaps (messages overwritten in a full queue or never sent).
    pub lost: u64,
    /// Times iceoryx2 reported a dead publisher on this topic.
    pub publisher_deaths: u64,
}

const SOURCES: usize = 4;

/// How long [`Inlet::wait_lockstep`] polls before it sleeps: far longer than a
/// lockstep tick (tens of µs), far shorter than a stall worth sleeping through.
pub const LOCKSTEP_POLL: std::time::Duration = std::time::Duration::from_millis(1);

/// A subscriber of one topic with its wake-up listener: validates every
/// message, counts rejections and sequence gaps, and logs (rate-limited).
/// A *polled* inlet (the launcher's recorder) has no listener: publishers
/// then send it no wake-up, and its waits are plain sleeps.
///
/// All methods take `&self` (the bookkeeping is in `Cell`s), so the listener
/// can stay attached to a WaitSet while messages are taken.
pub struct Inlet<S: Service, M: Message> {
    service: String,
    subscriber: Subscriber<S, M, ()>,
    listener: Option<Listener<S>>,
    /// Lockstep: the listener made only to sleep through a stall ([`Self::wait_lockstep`]).
    on_demand: Option<OnDemandListener<S>>,
    counters: Cell<InletCounters>,
    /// Last sequence number per publisher (a new publisher starts a new sequence).
    sources: Cell<[Option<(u128, u64)>; SOURCES]>,
    next_source: Cell<usize>,
    last_rejection: Cell<Option<Invalid>>,
    last_receive_ns: Cell<u64>,
    log: Cell<RateLimit>,
}

impl<S: Service, M: Message> Inlet<S, M> {
    pub(crate) fn new(
        service: String,
        subscriber: Subscriber<S, M, ()>,
        listener: Option<Listener<S>>,
    ) -> Self {
        Self {
            service,
            subscriber,
            listener,
            on_demand: None,
            counters: Cell::new(InletCounters::default()),
            sources: Cell::new([None; SOURCES]),
            next_source: Cell::new(0),
            last_rejection: Cell::new(None),
            last_receive_ns: Cell::new(0),
            log: Cell::new(RateLimit::new(1_000_000_000)),
        }
    }

    /// A polled inlet of a lockstep pipeline: without a listener while it polls
    /// (its publisher then wakes nobody: no system call per sample); `event`
    /// makes one for [`Self::wait_lockstep`] to sleep through a stall.
    pub(crate) fn with_listener_on_demand(mut self, event: event::PortFactory<S>) -> Self {
        self.on_demand = Some(OnDemandListener {
            event,
            one_cpu: crate::os::allowed_cpus().len() == 1,
            listener: RefCell::new(None),
        });
        self
    }

    /// The listener, to attach to a WaitSet (`None` for a polled inlet).
    pub fn listener(&self) -> Option<&Listener<S>> {
        self.listener.as_ref()
    }

    fn update(&self, f: impl FnOnce(&mut InletCounters)) {
        let mut c = self.counters.get();
        f(&mut c);
        self.counters.set(c);
    }

    /// Consumes pending wake-ups (must be called when the WaitSet reports this
    /// listener, or the WaitSet wakes again at once). Returns true if a dead
    /// publisher was reported.
    pub fn clear_events(&self) -> Result<bool, ContractError> {
        let Some(listener) = &self.listener else {
            return Ok(false);
        };
        self.consume_wakeups(listener)
    }

    /// Consumes the wake-ups queued on `listener` without blocking; true if a
    /// dead publisher was reported (counted).
    fn consume_wakeups(&self, listener: &Listener<S>) -> Result<bool, ContractError> {
        let mut dead = false;
        let result = listener.try_wait(|a| {
            if a.id.as_value() == EVENT_PUBLISHER_DEAD {
                dead = true;
            }
        });
        match result {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => {
                return Err(ContractError::port(&self.service, "waiting", e));
            }
        }
        if dead {
            self.update(|c| c.publisher_deaths += 1);
        }
        Ok(dead)
    }

    /// Blocks until a wake-up arrives or `timeout` passes (what the nodes sleep
    /// in); consumes the wake-ups. Returns true if a
    /// dead publisher was reported.
    pub fn wait(&self, timeout: std::time::Duration) -> Result<bool, ContractError> {
        let Some(listener) = &self.listener else {
            std::thread::sleep(timeout);
            return Ok(false);
        };
        self.wait_in(listener, timeout)
    }

    fn wait_in(
        &self,
        listener: &Listener<S>,
        timeout: std::time::Duration,
    ) -> Result<bool, ContractError> {
        let mut dead = false;
        let result = listener.timed_wait(
            |a| {
                if a.id.as_value() == EVENT_PUBLISHER_DEAD {
                    dead = true;
                }
            },
            timeout,
        );
        match result {
            // A signal (e.g. the SIGINT that stops the node) ends the wait early: not an error.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => {
                return Err(ContractError::port(&self.service, "waiting", e));
            }
        }
        if dead {
            self.update(|c| c.publisher_deaths += 1);
        }
        Ok(dead)
    }

    /// Lockstep: waits for the next sample of a strict pipeline, where the
    /// upstream publishes microseconds after its own input. Polls the queue for
    /// up to [`LOCKSTEP_POLL`], yielding the CPU between polls (the stages share
    /// a CPU and hand it over this way). A loop that stalls longer (the start,
    /// the recorder's pace, a dead peer, a loaded machine) is slept through in a
    /// listener: the inlet's own, or for a lockstep pipeline input one made now
    /// and kept until a sample comes within the polling time again (so that in
    /// a running loop its publisher wakes nobody); a plain polled inlet sleeps.
    /// At most `timeout`; returns once a sample is queued (not consumed; the
    /// wake-ups are). True if a dead publisher was reported (only a listener
    /// hears of one).
    ///
    /// On one CPU a pipeline input also sleeps when one yield brought no
    /// sample. `sched_yield` sends the yielding process to the back of the
    /// CPU's rotation, so the order in which polling processes take turns
    /// never changes by itself. In the pipeline's order (plant, sensors,
    /// estimator, controller) every stage finds its input after one yield: four
    /// context switches a tick. In any other order some turns find nothing (up
    /// to twelve switches a tick). A stage that sleeps until its upstream
    /// publishes re-enters the rotation right behind it; after a few such
    /// sleeps the pipeline's order holds, and nobody sleeps any more.
    pub fn wait_lockstep(&self, timeout: std::time::Duration) -> Result<bool, ContractError> {
        let start = monotonic_ns();
        let end = start.saturating_add(u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX));
        let poll_until = start
            .saturating_add(LOCKSTEP_POLL.as_nanos() as u64)
            .min(end);
        let sleeps_off_turn = self.on_demand.as_ref().is_some_and(|od| od.one_cpu);
        let mut yielded = false;
        loop {
            if self.has_data()? {
                if let Some(od) = &self.on_demand {
                    // Polling keeps up again: the publisher need not wake this process.
                    od.listener.borrow_mut().take();
                }
                return self.clear_events();
            }
            if monotonic_ns() >= poll_until {
                break;
            }
            if yielded && sleeps_off_turn {
                // The others had their turns and the upstream has not delivered:
                // out of the pipeline's order (see above).
                break;
            }
            std::thread::yield_now();
            yielded = true;
        }
        if let Some(od) = &self.on_demand
            && od.listener.borrow().is_none()
        {
            let listener = od
                .event
                .listener_builder()
                .create()
                .map_err(|e| ContractError::port(&self.service, "creating the listener", e))?;
            *od.listener.borrow_mut() = Some(listener);
            // Pairs with the fence in `Outlet::publish`: either this process sees the
            // sample below, or its publisher sees the listener and wakes it.
            std::sync::atomic::fence(std::sync::atomic::Ordering::SeqCst);
        }
        let mut dead = false;
        loop {
            if self.has_data()? {
                return Ok(dead | self.drain_on_demand()? | self.clear_events()?);
            }
            let now = monotonic_ns();
            if now >= end {
                return Ok(dead | self.drain_on_demand()?);
            }
            let left = std::time::Duration::from_nanos(end - now);
            if let Some(od) = &self.on_demand {
                let guard = od.listener.borrow();
                if let Some(listener) = guard.as_ref() {
                    dead |= self.wait_in(listener, left)?;
                }
            } else if let Some(listener) = &self.listener {
                dead |= self.wait_in(listener, left)?;
            } else {
                std::thread::sleep(left.min(std::time::Duration::from_micros(200)));
            }
        }
    }

    /// Consumes the wake-ups queued on the on-demand listener (it stays).
    fn drain_on_demand(&self) -> Result<bool, ContractError> {
        let Some(od) = &self.on_demand else {
            return Ok(false);
        };
        match od.listener.borrow().as_ref() {
            Some(listener) => self.consume_wakeups(listener),
            None => Ok(false),
        }
    }

    /// Whether a sample is waiting (does not consume it).
    pub fn has_data(&self) -> Result<bool, ContractError> {
        self.subscriber
            .has_samples()
            .map_err(|e| ContractError::port(&self.service, "polling", e))
    }

    /// Sleeps until a wake-up arrives or `timeout` passes, with a precise
    /// timeout (`ppoll` on the listener's descriptor; the listener's own
    /// `timed_wait` uses `SO_RCVTIMEO`, rounded up to whole jiffies, 4 ms at
    /// HZ=250), then consumes the wake-ups. Returns true if a dead publisher was reported.
    pub fn wait_precise(&self, timeout: std::time::Duration) -> Result<bool, ContractError>
    where
        Listener<S>: FileDescriptorBased,
    {
        let Some(listener) = &self.listener else {
            std::thread::sleep(timeout);
            return Ok(false);
        };
        crate::os::wait_readable(listener.file_descriptor(), timeout.as_nanos() as u64);
        self.clear_events()
    }

    /// Waits for the next message with a strategy (`se3 latency --wait`); at most
    /// `timeout`. `Event` sleeps in the listener ([`Self::wait_precise`]).
    /// `Spin` polls the queue, yielding between polls. `Hybrid` expects the
    /// next message one `period_ns` after the last one received: it sleeps in
    /// the listener until `before_ns` earlier (an earlier message wakes it),
    /// polls until `after_ns` after that moment, then sleeps in the listener.
    /// Consumes the wake-ups; returns true if a dead publisher was reported.
    pub fn wait_with(
        &self,
        strategy: crate::latency::WaitStrategy,
        window: &crate::latency::WaitWindow,
        timeout: std::time::Duration,
    ) -> Result<bool, ContractError>
    where
        Listener<S>: FileDescriptorBased,
    {
        use crate::latency::WaitStrategy;
        use std::time::Duration;
        match strategy {
            WaitStrategy::Event => self.wait_precise(timeout),
            WaitStrategy::Spin => {
                let end = monotonic_ns() + timeout.as_nanos() as u64;
                while !self.has_data()? && monotonic_ns() < end {
                    std::thread::yield_now();
                }
                self.clear_events()
            }
            WaitStrategy::Hybrid => {
                let last = self.last_receive_ns.get();
                let now = monotonic_ns();
                let end = now + timeout.as_nanos() as u64;
                if self.has_data()? {
                    return self.clear_events();
                }
                let due = if last > 0 {
                    last + window.period_ns
                } else {
                    now
                };
                let spin_from = due.saturating_sub(window.before_ns).min(end);
                let spin_until = (due.max(now) + window.after_ns).min(end);
                let mut dead = false;
                // Sleep until the window opens. A wake-up without data (the
                // notification of a sample already taken while polling) sleeps again:
                // it must not turn into polling for the rest of the period.
                let mut t = now;
                while t < spin_from {
                    dead |= self.wait_precise(Duration::from_nanos(spin_from - t))?;
                    if self.has_data()? {
                        return Ok(dead);
                    }
                    t = monotonic_ns();
                }
                while !self.has_data()? && monotonic_ns() < spin_until {
                    std::thread::yield_now();
                }
                if !self.has_data()? {
                    let rest = end.saturating_sub(monotonic_ns());
                    return Ok(dead | self.wait_precise(Duration::from_nanos(rest))?);
                }
                Ok(dead | self.clear_events()?)
            }
        }
    }

    /// The next valid message, or `None` when the queue is empty. Invalid
    /// messages are counted, logged (at most once a second) and skipped.
    pub fn take(&self) -> Result<Option<M>, ContractError> {
        loop {
            let sample = self
                .subscriber
                .receive()
                .map_err(|e| ContractError::port(&self.service, "receiving", e))?;
            let Some(sample) = sample else {
                return Ok(None);
            };
            let publisher = sample.header().publisher_id().value();
            let msg: M = *sample.payload();
            drop(sample);
            self.track_sequence(publisher, msg.header().seq);
            match msg.validate() {
                Ok(()) => {
                    self.update(|c| c.received += 1);
                    self.last_receive_ns.set(monotonic_ns());
                    return Ok(Some(msg));
                }
                Err(reason) => {
                    self.update(|c| c.rejected += 1);
                    self.last_rejection.set(Some(reason));
                    let mut log = self.log.get();
                    let allowed = log.allow(monotonic_ns());
                    self.log.set(log);
                    if let Some(suppressed) = allowed {
                        tracing::warn!(
                            service = %self.service,
                            seq = msg.header().seq,
                            tick = msg.header().tick,
                            suppressed,
                            "rejected a message: {reason} (not applied)"
                        );
                    }
                }
            }
        }
    }

    /// Drains the queue and returns the newest valid message.
    pub fn latest(&self) -> Result<Option<M>, ContractError> {
        let mut last = None;
        while let Some(m) = self.take()? {
            last = Some(m);
        }
        Ok(last)
    }

    fn track_sequence(&self, publisher: u128, seq: u64) {
        let mut sources = self.sources.get();
        if let Some(slot) = sources
            .iter_mut()
            .flatten()
            .find(|(id, _)| *id == publisher)
        {
            if seq > slot.1 + 1 {
                let gap = seq - slot.1 - 1;
                self.update(|c| c.lost += gap);
            }
            slot.1 = slot.1.max(seq);
        } else {
            // A publisher seen for the first time: what it sent before our first
            // sample was sent before we subscribed (not lost).
            let i = self.next_source.get();
            sources[i] = Some((publisher, seq));
            self.next_source.set((i + 1) % SOURCES);
        }
        self.sources.set(sources);
    }

    pub fn counters(&self) -> InletCounters {
        self.counters.get()
    }

    /// The reason of the last rejection.
    pub fn last_rejection(&self) -> Option<Invalid> {
        self.last_rejection.get()
    }

    /// `CLOCK_MONOTONIC` of the last valid message, ns (0: none yet).
    pub fn last_receive_ns(&self) -> u64 {
        self.last_receive_ns.get()
    }

    pub fn service(&self) -> &str {
        &self.service
    }
}

/// Silent-peer detection for one input: an input that has delivered before and
/// has been silent for longer than the deadline is a silent peer.
#[derive(Debug)]
pub struct SilenceWatch {
    log: RateLimit,
    deadline_ns: u64,
}

impl SilenceWatch {
    pub fn new(deadline: std::time::Duration) -> Self {
        Self {
            log: RateLimit::new(1_000_000_000),
            deadline_ns: u64::try_from(deadline.as_nanos()).unwrap_or(u64::MAX),
        }
    }

    /// After every wake-up: counts one deadline miss and enters `PeerLost` per
    /// silence episode (data coming back ends it), and warns at most once a second.
    pub fn check<S: Service>(
        &mut self,
        last_rx_ns: u64,
        peer: &str,
        status: &mut StatusReporter<S>,
    ) -> Result<(), ContractError> {
        let now = monotonic_ns();
        let silent_for = now.saturating_sub(last_rx_ns);
        if last_rx_ns > 0 && silent_for > self.deadline_ns {
            if status.mode() == Mode::Running {
                status.status.deadline_misses += 1;
                status.set_mode(Mode::PeerLost)?;
            }
            if let Some(suppressed) = self.log.allow(now) {
                tracing::warn!(
                    suppressed,
                    "no input from {peer} for {:.0} ms (silent peer)",
                    silent_for as f64 * 1e-6
                );
            }
        }
        Ok(())
    }
}

/// The heartbeat of a process: publishes its [`Status`] every `period` and at
/// once when the mode changes.
pub struct StatusReporter<S: Service> {
    outlet: Outlet<S, Status>,
    /// Counters to report; the owner updates them.
    pub status: Status,
    /// The tick the process handled last.
    pub tick: u64,
    /// Sample time of that tick, ns.
    pub sample_time_ns: u64,
    period_ns: u64,
    next_ns: u64,
}

impl<S: Service> StatusReporter<S> {
    pub fn new(
        outlet: Outlet<S, Status>,
        kind: ProcessKind,
        clock: ClockMode,
        period: std::time::Duration,
    ) -> Self {
        let status = Status {
            process: kind.into(),
            mode: Mode::Starting.into(),
            clock: clock.into(),
            pid: std::process::id(),
            ..Default::default()
        };
        Self {
            outlet,
            status,
            tick: 0,
            sample_time_ns: 0,
            period_ns: period.as_nanos() as u64,
            next_ns: 0,
        }
    }

    pub fn mode(&self) -> Mode {
        Mode::try_from(self.status.mode).unwrap_or(Mode::Starting)
    }

    /// Changes the mode; publishes at once if it changed.
    pub fn set_mode(&mut self, mode: Mode) -> Result<(), ContractError> {
        if self.status.mode != u32::from(mode) {
            self.status.mode = mode.into();
            self.publish_now()?;
        }
        Ok(())
    }

    /// The last status of a process: mode `stopped`, published once.
    pub fn publish_stopped(&mut self) -> Result<(), ContractError> {
        self.status.mode = Mode::Stopped.into();
        self.publish_now()
    }

    /// Publishes if the period has elapsed.
    pub fn maybe_publish(&mut self, now_ns: u64) -> Result<(), ContractError> {
        if now_ns >= self.next_ns {
            self.publish_now()
        } else {
            Ok(())
        }
    }

    pub fn publish_now(&mut self) -> Result<(), ContractError> {
        self.next_ns = monotonic_ns() + self.period_ns;
        self.outlet
            .publish(self.status, self.tick, self.sample_time_ns)
            .map(|_| ())
    }
}

/// A peer event seen by [`PeerWatch`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PeerEvent {
    /// A node of this instance died without cleaning up (e.g. `kill -9`).
    Died {
        kind: ProcessKind,
        node: String,
        pid: i32,
    },
}

impl core::fmt::Display for PeerEvent {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            PeerEvent::Died { kind, node, pid } => {
                write!(f, "{} (node {node}, pid {pid}) died", kind.executable())
            }
        }
    }
}

/// Dead-peer detection by name. Listing the iceoryx2 nodes is not cheap (it
/// opens every node's monitor and parses its details file, ≈ 0.1 ms a node
/// here), and done in the loop it delayed every stage of the pipeline once per
/// period: so after the first [`poll`](Self::poll) a background thread at
/// `SCHED_IDLE` lists the nodes every `period` (the kernel releases a dead
/// process's file lock at once, so a `kill -9` shows up on the next listing),
/// removes the stale resources of this instance's dead nodes (which also emits
/// `EVENT_PUBLISHER_DEAD` to listeners) and hands the result over; `poll` only
/// takes it. [`poll_now`](Self::poll_now) lists in the calling thread.
pub struct PeerWatch {
    instance: String,
    period: std::time::Duration,
    alive: [bool; 8],
    listing: Source,
}

/// Where [`PeerWatch::poll`] gets its listings.
enum Source {
    /// Before the first `poll`.
    NotStarted,
    Thread(Lister),
    /// The lister thread could not be started: `poll` lists in the loop, once
    /// per period (the next time, ns).
    InLoop {
        next_ns: u64,
    },
}

/// One listing: which kinds of this instance are alive, and the dead nodes
/// not reported before.
#[derive(Debug, Default)]
struct Listing {
    alive: [bool; 8],
    died: Vec<PeerEvent>,
}

/// The background lister: its results, and the channel whose closing stops it.
struct Lister {
    listings: std::sync::mpsc::Receiver<Listing>,
    stop: Option<std::sync::mpsc::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Lister {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl PeerWatch {
    pub fn new(instance: &str, period: std::time::Duration) -> Self {
        Self {
            instance: instance.to_string(),
            period,
            alive: [false; 8],
            listing: Source::NotStarted,
        }
    }

    /// Calls `on_event` for each dead peer the background lister found since
    /// the last call (starting the lister on the first call). Never lists in
    /// the calling thread (unless the lister could not be started).
    pub fn poll<S: Service>(&mut self, node: &Node<S>, mut on_event: impl FnMut(PeerEvent)) {
        if let Source::NotStarted = self.listing {
            self.listing = match self.spawn_lister::<S>(node.config().clone()) {
                Ok(l) => Source::Thread(l),
                Err(e) => {
                    tracing::warn!("cannot start the peer-watch thread ({e}); listing in the loop");
                    Source::InLoop { next_ns: 0 }
                }
            };
        }
        match &mut self.listing {
            Source::Thread(lister) => {
                while let Ok(listing) = lister.listings.try_recv() {
                    self.alive = listing.alive;
                    listing.died.into_iter().for_each(&mut on_event);
                }
            }
            Source::InLoop { next_ns } => {
                let now = monotonic_ns();
                if now >= *next_ns {
                    *next_ns = now + self.period.as_nanos() as u64;
                    self.poll_now(node, on_event);
                }
            }
            Source::NotStarted => {}
        }
    }

    fn spawn_lister<S: Service>(&self, config: Config) -> std::io::Result<Lister> {
        // A bounded channel: its one slot is allocated here, so handing a listing
        // over allocates nothing the loop would have to free (a `free` of memory
        // from the lister's malloc arena could wait on that arena's lock while the
        // idle-priority lister holds it).
        let (tx, listings) = std::sync::mpsc::sync_channel(1);
        let (stop, stopped) = std::sync::mpsc::channel::<()>();
        let instance = self.instance.clone();
        let period = self.period;
        // As a fn pointer the lister's closure does not name `S` (no `S: 'static`).
        let list: ListFn = list_instance::<S>;
        let thread = std::thread::Builder::new()
            .name("se3-peer-watch".into())
            .spawn(move || {
                crate::os::set_idle_priority();
                let mut reported: Vec<String> = Vec::new();
                // A listing the loop has not taken yet: its deaths go with the next one.
                let mut pending: Option<Listing> = None;
                loop {
                    let (listing, dead) = list(&config, &instance, &reported, true);
                    reported = dead;
                    if !hand_over(&tx, &mut pending, listing) {
                        return;
                    }
                    match stopped.recv_timeout(period) {
                        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                        _ => return,
                    }
                }
            })?;
        Ok(Lister {
            listings,
            stop: Some(stop),
            thread: Some(thread),
        })
    }

    /// Lists the nodes now, in the calling thread (reports every dead peer of the instance).
    pub fn poll_now<S: Service>(&mut self, node: &Node<S>, on_event: impl FnMut(PeerEvent)) {
        let (listing, dead) = list_instance::<S>(node.config(), &self.instance, &[], false);
        self.alive = listing.alive;
        listing.died.into_iter().for_each(on_event);
        if !dead.is_empty() {
            let _ = node.try_cleanup_dead_nodes();
        }
    }

    /// Whether a live node of `kind` was seen by the last listing taken.
    pub fn is_alive(&self, kind: ProcessKind) -> bool {
        self.alive[kind as usize % 8]
    }
}

/// Hands `listing` to the loop: if the loop has not taken the previous one, it
/// waits in `pending` and the next listing carries its deaths too. False once the
/// loop's end is gone.
fn hand_over(
    tx: &std::sync::mpsc::SyncSender<Listing>,
    pending: &mut Option<Listing>,
    mut listing: Listing,
) -> bool {
    if let Some(mut old) = pending.take() {
        old.died.append(&mut listing.died);
        listing.died = old.died;
    }
    match tx.try_send(listing) {
        Ok(()) => true,
        Err(std::sync::mpsc::TrySendError::Full(l)) => {
            *pending = Some(l);
            true
        }
        Err(std::sync::mpsc::TrySendError::Disconnected(_)) => false,
    }
}

type ListFn = fn(&Config, &str, &[String], bool) -> (Listing, Vec<String>);

/// Lists the nodes of `instance`: the listing (dead nodes named in `reported`
/// left out of `died`) and the names of all its dead nodes. With `remove`, the
/// dead nodes' stale resources are removed as they are found.
fn list_instance<S: Service>(
    config: &Config,
    instance: &str,
    reported: &[String],
    remove: bool,
) -> (Listing, Vec<String>) {
    let mut listing = Listing::default();
    let mut dead = Vec::new();
    let _ = Node::<S>::list(config, |state| {
        match state {
            NodeState::Alive(view) => {
                if let Some(d) = view.details()
                    && let Some(kind) = se3_core::names::kind_of_node(instance, d.name().as_str())
                {
                    listing.alive[kind as usize % 8] = true;
                }
            }
            NodeState::Dead(view) => {
                if let Some(d) = view.details()
                    && let Some(kind) = se3_core::names::kind_of_node(instance, d.name().as_str())
                {
                    let name = d.name().as_str().to_string();
                    if !reported.contains(&name) {
                        listing.died.push(PeerEvent::Died {
                            kind,
                            node: name.clone(),
                            pid: d.process_id().value(),
                        });
                    }
                    dead.push(name);
                    if remove {
                        let _ = view.blocking_remove_stale_resources(std::time::Duration::ZERO);
                    }
                }
            }
            _ => {}
        }
        CallbackProgression::Continue
    });
    (listing, dead)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn died(pid: i32) -> PeerEvent {
        PeerEvent::Died {
            kind: ProcessKind::Controller,
            node: format!("n{pid}"),
            pid,
        }
    }

    #[test]
    fn a_listing_the_loop_has_not_taken_keeps_its_deaths_for_the_next() {
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let mut pending = None;
        let listing = |pids: &[i32]| Listing {
            alive: [false; 8],
            died: pids.iter().copied().map(died).collect(),
        };
        assert!(hand_over(&tx, &mut pending, listing(&[1])));
        // The loop has not taken it: the next two wait, their deaths in order.
        assert!(hand_over(&tx, &mut pending, listing(&[2])));
        assert!(hand_over(&tx, &mut pending, listing(&[3])));
        assert_eq!(rx.try_recv().expect("the first").died, [died(1)]);
        assert!(hand_over(&tx, &mut pending, listing(&[])));
        assert_eq!(rx.try_recv().expect("the merged").died, [died(2), died(3)]);
        assert!(pending.is_none());
        drop(rx);
        assert!(!hand_over(&tx, &mut pending, listing(&[])));
    }

    #[test]
    fn rate_limit_lets_one_line_per_period_through() {
        let mut r = RateLimit::new(1000);
        assert_eq!(r.allow(0), Some(0));
        assert_eq!(r.allow(10), None);
        assert_eq!(r.allow(999), None);
        assert_eq!(r.allow(1000), Some(2));
    }
}
