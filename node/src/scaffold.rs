//! The node scaffold: what every process of the stack does around its own logic.
//!
//! - [`Scaffold`] owns the iceoryx2 node, the status heartbeat ([`StatusReporter`]) and
//!   the peer watch ([`PeerWatch`]), opens the process's ports (outlets with the
//!   test-only fault plan applied) and writes the stop summary. Every node loop (the
//!   plant, the pipeline stages, the driver kit) is built on one.
//! - [`Stage`] + [`run_stage`]: the whole loop of a pipeline stage, one input stream
//!   driving it (sensors: truth; estimator: imu or truth; controller: estimate). The
//!   loop waits for the input with the configured strategy, hands each sample to the
//!   stage, logs the timing row of what it published, watches the input's silence,
//!   reports the counters and keeps the heartbeat and the peer watch going. A stage
//!   supplies only its pure core's wiring: what to do with a sample, what to report.

use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use se3_core::msg::{Header, Message, ProcessKind, Status};
use se3_core::time::monotonic_ns;

use crate::channel::{self, Channel};
use crate::context::{NodeContext, NodeError};
use crate::error::ContractError;
use crate::faults::FaultPlan;
use crate::latency::TimingLog;
use crate::ports::{Inlet, InletCounters, Outlet, PeerWatch, SilenceWatch, StatusReporter};
use crate::timing::PipelineTiming;

/// How often the peer watch lists the instance's nodes.
pub const PEER_POLL_PERIOD: Duration = Duration::from_millis(500);

/// The longest a stage waits for its input before it checks for silence and reports.
pub const DEFAULT_WAIT: Duration = Duration::from_millis(50);

/// A process's node with its heartbeat and peer watch.
pub struct Scaffold<S: Service> {
    pub node: Node<S>,
    /// The heartbeat: the owner keeps its counters, mode, tick and sample time.
    pub status: StatusReporter<S>,
    peers: PeerWatch,
    instance: String,
    faults: FaultPlan,
    kind: ProcessKind,
    lockstep: bool,
}

impl<S: Service> Scaffold<S> {
    /// Creates node `se3/<instance>/<kind>` and its status outlet.
    pub fn new(ctx: &NodeContext, kind: ProcessKind) -> Result<Self, NodeError> {
        let instance = ctx.instance().to_string();
        let node = channel::create_node::<S>(&ctx.iceoryx, &instance, kind)?;
        let status_outlet = channel::open_channel::<S, Status>(&node, &instance)?
            .outlet()?
            .with_faults(&ctx.faults);
        let status = StatusReporter::new(status_outlet, kind, ctx.clock, ctx.stack.status_period);
        Ok(Self {
            node,
            status,
            peers: PeerWatch::new(&instance, PEER_POLL_PERIOD),
            instance,
            faults: ctx.faults.clone(),
            kind,
            lockstep: ctx.clock == se3_core::msg::ClockMode::Lockstep,
        })
    }

    /// Cleans up after dead nodes of the instance at once (a process that replaces a
    /// killed one: its predecessor's publishers stay registered until someone does, and
    /// the single-publisher topics would refuse this process). Call before opening outlets.
    pub fn clean_up_dead_peers(&mut self) {
        self.peers.poll_now(&self.node, |e| {
            tracing::info!("cleaned up after a dead peer: {e}")
        });
    }

    /// The channel of message type `M` on this instance.
    pub fn channel<M: Message>(&self) -> Result<Channel<S, M>, NodeError> {
        Ok(channel::open_channel::<S, M>(&self.node, &self.instance)?)
    }

    /// A publisher of `M` (with the test-only fault plan of `[faults]`).
    pub fn outlet<M: Message>(&self) -> Result<Outlet<S, M>, NodeError> {
        Ok(self.channel::<M>()?.outlet()?.with_faults(&self.faults))
    }

    /// A subscriber of `M` with a queue of `buffer` samples and its wake-up listener.
    pub fn inlet<M: Message>(&self, buffer: usize) -> Result<Inlet<S, M>, NodeError> {
        Ok(self.channel::<M>()?.inlet(buffer)?)
    }

    /// The input of a pipeline stage (the truth of the sensors, the IMU samples and
    /// fixes of the estimator, the estimates of the controller and the commander, the
    /// commander's mission status to the controller, the commands of the vehicle):
    /// with its wake-up listener in realtime; in lockstep polled, with a listener
    /// only while it sleeps through a stall or out of turn ([`Inlet::wait_lockstep`]),
    /// so that in a running loop its publisher wakes nobody (no system call on the
    /// loop's path). A publisher that dies while it polls is the launcher's to see.
    pub fn pipeline_inlet<M: Message>(&self, buffer: usize) -> Result<Inlet<S, M>, NodeError> {
        let channel = self.channel::<M>()?;
        Ok(if self.lockstep {
            channel.lockstep_inlet(buffer)?
        } else {
            channel.inlet(buffer)?
        })
    }

    /// The heartbeat when it is due and the peer watch: once per loop iteration.
    pub fn keep_alive(&mut self, now_ns: u64) -> Result<(), ContractError> {
        self.status.maybe_publish(now_ns)?;
        self.peers
            .poll(&self.node, |e| tracing::warn!("peer lost: {e}"));
        Ok(())
    }

    /// The end of a run: the `stopped` status, the timing log written (a warning if it
    /// cannot be), and one line with the counters (`details`: the process's own, e.g.
    /// `", holds 3"`).
    pub fn finish(&mut self, log: Option<&TimingLog>, details: &str) -> Result<(), ContractError> {
        self.status.publish_stopped()?;
        if let Some(log) = log
            && let Err(e) = log.write()
        {
            tracing::warn!("cannot write the timing log: {e}");
        }
        let s = &self.status.status;
        tracing::info!(
            received = s.received,
            rejected = s.rejected,
            lost = s.lost,
            late = s.late,
            "{} stopped{details}",
            self.kind.executable()
        );
        Ok(())
    }
}

/// A pipeline stage's wiring on the scaffold: its input stream, what it does with each
/// sample and what it reports. The pure logic stays in the stage's core.
pub trait Stage<S: Service> {
    /// The stream whose samples drive the stage.
    type Input: Message;

    /// Who publishes the input, for warnings: `"se3-estimator (estimate)"`.
    fn upstream(&self) -> &'static str;

    /// The longest wait for the next input ([`DEFAULT_WAIT`]; shorter while time-driven work is due).
    fn wait_timeout(&self) -> Duration {
        DEFAULT_WAIT
    }

    /// Clears the wake-ups of any further inputs the stage drains itself; true if one of
    /// their publishers died.
    fn clear_other_inputs(&mut self) -> Result<bool, NodeError> {
        Ok(false)
    }

    /// A publisher of the stage's inputs died (after the warning).
    fn on_upstream_dead(
        &mut self,
        _now_ns: u64,
        _scaffold: &mut Scaffold<S>,
    ) -> Result<(), NodeError> {
        Ok(())
    }

    /// Before the input samples are taken (e.g. drain a secondary input).
    fn before_inputs(&mut self, _scaffold: &mut Scaffold<S>) -> Result<(), NodeError> {
        Ok(())
    }

    /// One valid input sample, received at `received_ns`: returns the header of what the
    /// stage published for it (a row of the timing log), if anything.
    fn on_input(
        &mut self,
        input: &Self::Input,
        received_ns: u64,
        scaffold: &mut Scaffold<S>,
    ) -> Result<Option<Header>, NodeError>;

    /// After the inputs are drained: time-driven work (the controller's failsafe ladder).
    fn after_inputs(&mut self, _now_ns: u64, _scaffold: &mut Scaffold<S>) -> Result<(), NodeError> {
        Ok(())
    }

    /// Fills the status counters (received, rejected, lost, late, published, …) from the
    /// input's counters and the stage's own.
    fn report(&self, input: &InletCounters, status: &mut Status);

    /// The stage's own counters for the stop line, e.g. `", holds 3"`.
    fn summary(&self) -> String {
        String::new()
    }
}

/// The counters of a stage with one input: received, rejected (the inlet's and the
/// samples the stage's tick gate refused as bogus jumps), lost, late (the stage's count
/// of samples for a tick already handled) — what [`Stage::report`] usually starts with.
pub fn report_input(s: &mut Status, input: &InletCounters, rejected_jumps: u64, late: u64) {
    (s.received, s.rejected, s.lost, s.late) = (
        input.received,
        input.rejected + rejected_jumps,
        input.lost,
        late,
    );
}

/// Runs a pipeline stage until `shutdown` is set, then publishes the `stopped` status,
/// writes the timing log and logs the stop line.
pub fn run_stage<S, T>(
    ctx: &NodeContext,
    mut scaffold: Scaffold<S>,
    input: Inlet<S, T::Input>,
    mut stage: T,
    timing: PipelineTiming,
    shutdown: &std::sync::atomic::AtomicBool,
) -> Result<(), NodeError>
where
    S: Service,
    T: Stage<S>,
    Listener<S>: FileDescriptorBased,
{
    use std::sync::atomic::Ordering;
    let PipelineTiming {
        mut log,
        strategy,
        window,
        ..
    } = timing;
    let mut silence = SilenceWatch::new(ctx.input_deadline());
    scaffold.status.publish_now()?;
    while !shutdown.load(Ordering::Relaxed) {
        // `wait_with` consumes the input's wake-ups; true if its publisher died.
        let timeout = stage.wait_timeout();
        let dead = if scaffold.lockstep {
            input.wait_lockstep(timeout)?
        } else {
            input.wait_with(strategy, &window, timeout)?
        };
        if dead | stage.clear_other_inputs()? {
            tracing::warn!("a publisher of {} died", stage.upstream());
            stage.on_upstream_dead(monotonic_ns(), &mut scaffold)?;
        }
        stage.before_inputs(&mut scaffold)?;
        while let Some(sample) = input.take()? {
            let received_ns = input.last_receive_ns();
            if let Some(sent) = stage.on_input(&sample, received_ns, &mut scaffold)? {
                let h = sample.header();
                log.record([
                    h.tick,
                    h.seq,
                    h.publish_time_ns,
                    received_ns,
                    sent.publish_time_ns,
                    sent.seq,
                ]);
                (scaffold.status.tick, scaffold.status.sample_time_ns) = (h.tick, h.sample_time_ns);
            }
        }
        let now = monotonic_ns();
        stage.after_inputs(now, &mut scaffold)?;
        silence.check(
            input.last_receive_ns(),
            stage.upstream(),
            &mut scaffold.status,
        )?;
        stage.report(&input.counters(), &mut scaffold.status.status);
        scaffold.keep_alive(now)?;
    }
    let details = stage.summary();
    Ok(scaffold.finish(Some(&log), &details)?)
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::Instant;

    use se3_core::RigidBodyState;
    use se3_core::msg::{Mode, StateEstimate, VehicleTruth};

    use super::*;
    use crate::context::NodeOptions;

    /// The smallest process there is: every truth forwarded as an estimate.
    struct Forward<S: Service> {
        out: Outlet<S, StateEstimate>,
        handled: u64,
    }

    impl<S: Service> Stage<S> for Forward<S> {
        type Input = VehicleTruth;

        fn upstream(&self) -> &'static str {
            "the test (truth)"
        }

        fn on_input(
            &mut self,
            truth: &VehicleTruth,
            _received_ns: u64,
            sc: &mut Scaffold<S>,
        ) -> Result<Option<Header>, NodeError> {
            sc.status.set_mode(Mode::Running)?;
            self.handled += 1;
            let mut e = StateEstimate::default();
            e.set_state(&truth.state());
            Ok(Some(self.out.publish(
                e,
                truth.header.tick,
                truth.header.sample_time_ns,
            )?))
        }

        fn report(&self, input: &InletCounters, s: &mut Status) {
            report_input(s, input, 0, 0);
            s.published = self.out.published();
        }

        fn summary(&self) -> String {
            format!(", handled {}", self.handled)
        }
    }

    fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
        let start = Instant::now();
        while !done() {
            assert!(start.elapsed() < Duration::from_secs(20), "{what}");
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    #[test]
    fn a_stage_is_its_wiring_the_scaffold_runs_the_loop_heartbeat_and_stop() {
        let prefix = format!("se3t{}_scaffold_", std::process::id() % 100_000);
        let opts = NodeOptions {
            instance: Some("scaffold".into()),
            iceoryx_prefix: Some(prefix.clone()),
            ..NodeOptions::default()
        };
        let ctx = NodeContext::new(ProcessKind::Estimator, &opts).expect("context");
        let stop = Arc::new(AtomicBool::new(false));
        let node = {
            let (ctx, stop) = (ctx.clone(), stop.clone());
            std::thread::spawn(move || -> Result<(), NodeError> {
                let scaffold = Scaffold::<ipc::Service>::new(&ctx, ProcessKind::Estimator)?;
                let input = scaffold.inlet::<VehicleTruth>(64)?;
                let stage = Forward {
                    out: scaffold.outlet()?,
                    handled: 0,
                };
                let timing = PipelineTiming::new(&ctx, "scaffold-test")?;
                run_stage(&ctx, scaffold, input, stage, timing, &stop)
            })
        };
        // The test plays the plant and a monitor.
        let peer =
            channel::create_node::<ipc::Service>(&ctx.iceoryx, "scaffold", ProcessKind::Other)
                .expect("node");
        let truths =
            channel::open_channel::<ipc::Service, VehicleTruth>(&peer, "scaffold").expect("truth");
        let mut truth_out = truths.outlet().expect("truth outlet");
        let estimates = channel::open_channel::<ipc::Service, StateEstimate>(&peer, "scaffold")
            .expect("estimate")
            .inlet(64)
            .expect("estimate inlet");
        let statuses = channel::open_channel::<ipc::Service, Status>(&peer, "scaffold")
            .expect("status")
            .inlet(256)
            .expect("status inlet");
        wait_until("the stage subscribed to the truth", || {
            truths.subscribers() >= 1
        });
        let mut truth = VehicleTruth::default();
        truth.set_state(&RigidBodyState::at_rest());
        for k in 0..10u64 {
            truth_out.publish(truth, k, k * 2_000_000).expect("publish");
        }
        let mut bad = truth;
        bad.position_m.x = f64::NAN;
        truth_out.publish(bad, 10, 20_000_000).expect("publish");
        let mut ticks = Vec::new();
        wait_until("ten estimates", || {
            while let Some(e) = estimates.take().expect("take") {
                ticks.push(e.header.tick);
            }
            ticks.len() >= 10
        });
        assert_eq!(
            ticks,
            (0..10).collect::<Vec<_>>(),
            "one estimate per truth, in order"
        );
        // The heartbeat carries the counts; the input then falls silent, which the
        // scaffold's silence watch reports as `peer_lost` (and a deadline miss).
        let (mut last, mut modes) = (None, Vec::new());
        wait_until("a heartbeat with every count, then the silence", || {
            while let Some(s) = statuses.take().expect("take") {
                modes.push(s.mode);
                last = Some(s);
            }
            last.is_some_and(|s| {
                s.received == 10
                    && s.rejected == 1
                    && s.published == 10
                    && s.mode == u32::from(Mode::PeerLost)
            })
        });
        let s = last.expect("a status");
        assert!(modes.contains(&u32::from(Mode::Running)), "{modes:?}");
        assert_eq!(s.process, u32::from(ProcessKind::Estimator));
        assert_eq!(s.header.tick, 9, "the newest tick handled");
        assert_eq!(s.deadline_misses, 1, "one silence episode");
        stop.store(true, Ordering::Relaxed);
        node.join().expect("node thread").expect("a clean stop");
        let mut stopped = None;
        while let Some(s) = statuses.take().expect("take") {
            stopped = Some(s);
        }
        assert_eq!(
            stopped.map(|s| s.mode),
            Some(u32::from(Mode::Stopped)),
            "the last status says stopped"
        );
        drop((truth_out, truths, estimates, statuses, peer));
        crate::shm::remove_shm_files(&prefix, |_| true);
    }
}
