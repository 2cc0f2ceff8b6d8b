//! The `se3-controller` process: on every new state estimate, evaluate the
//! reference at the estimate's tick, run the configured law and publish the
//! actuator command for that tick. The only module of the crate that does I/O.
//!
//! - [`crate::core::ControllerCore`]: the per-message logic, no I/O (unit-tested).
//! - [`run`]: the stage on the node scaffold ([`se3_node::scaffold::run_stage`]),
//!   generic over the service type so tests can run it in a thread with an
//!   isolated config. It sleeps in the estimate listener (event service) and
//!   checks the input deadline after every wake-up or timeout (50 ms; while the
//!   failsafe ladder is due or active, the next ladder event or command tick).
//!
//! Failsafe ladder (realtime only, `[failsafe]`, [`crate::ladder`]): no
//! accepted estimate for `estimate_timeout_ms` → `hold` (`m̂ g`, zero torque)
//! for `hold_s` → `descend` (`descend_thrust_ratio · m̂ g`) for `descend_s` →
//! `motors_off`. Meanwhile the controller publishes a command (flag
//! `FAILSAFE`) for every tick of its own clock, the tick extrapolated from the
//! last estimate's (`k_e + ⌊(now − t_e) / dt⌋`, never ahead of the plant;
//! [`crate::ladder::CommandClock`]).
//! Every transition is logged and reported as the status mode; entries count
//! in `failsafe_entries` (and as a deadline miss). The next accepted estimate
//! returns to `running`: the law is stepped by one period (not by the gap)
//! and, after `motors_off`, its integrators are reset. In lockstep the ladder
//! never runs: the plant waits for command `k` and its lockstep timeout rules.
//!
//! Inputs are validated by the contract ([`se3_core::msg::StateEstimate::validate`]);
//! a rejected estimate is counted and never reaches the law (no command is
//! published for it: in lockstep the plant then times out into its failsafe).
//! Until the estimator reports `INITIALIZED`, the controller holds `m̂ g` thrust and zero
//! torque (flag `HOLD`) and does not advance the law's integrators. With `[controller]
//! attitude_before_fix` it holds only until the estimate has an attitude (`ATTITUDE_VALID`)
//! and then steps the law as if position and velocity were on the reference (flag
//! `ATTITUDE_ONLY`: the law's torque and thrust, its integrators held at zero).
//!
//! With `reference.kind = "commander"` it also reads the commander's `trajectory` uploads
//! (queued until their start, [`crate::schedule`]) before every estimate, and in lockstep
//! it handles estimate `k` only once the commander's `mission` status says it has handled
//! estimate `k − L` (`L` = the commander's lead in ticks): every upload due by tick `k` was
//! decided by then and is in the queue, so a mission flies the same way on every run. A
//! commander silent for `stack.lockstep_timeout_ms` is reported once and no longer waited
//! for (the plant's lockstep timeout and the ladder keep their roles).

use std::sync::atomic::AtomicBool;
use std::time::Duration;

use iceoryx2::prelude::*;
use se3_core::msg::Message;
use se3_core::msg::{
    ActuatorCommand, ClockMode, Header, MissionStatus, Mode, ProcessKind, StateEstimate, Status,
    TrajectoryUpload,
};
use se3_core::time::monotonic_ns;
use se3_core::topics::PIPELINE_BUFFER;
use se3_node::context::{NodeContext, NodeError};
use se3_node::ports::{Inlet, InletCounters, Outlet, StatusReporter};
use se3_node::scaffold::{self, DEFAULT_WAIT, Scaffold, Stage};
use se3_node::{os, timing};

use crate::core::ControllerCore;
use crate::ladder::{CommandClock, FailsafeConfig, Ladder, LadderParams, Rung, Transition};

/// The commander's inputs of a controller that flies its intents.
struct CommanderInputs<S: Service> {
    trajectory_in: Inlet<S, TrajectoryUpload>,
    mission_in: Inlet<S, MissionStatus>,
    /// Lockstep: wait for the commander's status of estimate `k − lag_ticks`.
    gate: Option<Gate>,
    /// The newest estimate tick the commander has handled.
    acked: Option<u64>,
}

/// The lockstep wait for the commander (see the module doc).
struct Gate {
    lag_ticks: u64,
    timeout: Duration,
    /// The commander went silent: not waited for until it reports again.
    lost: bool,
    waits: u64,
}

impl<S: Service> CommanderInputs<S> {
    fn drain_mission(&mut self) -> Result<(), NodeError> {
        while let Some(m) = self.mission_in.take()? {
            self.acked = Some(self.acked.map_or(m.header.tick, |a| a.max(m.header.tick)));
            if let Some(g) = &mut self.gate
                && g.lost
            {
                tracing::info!(tick = m.header.tick, "the commander reports again");
                g.lost = false;
            }
        }
        Ok(())
    }

    /// Lockstep: until the commander has handled estimate `k − lag`, or its timeout.
    fn wait_for_commander(&mut self, k: u64) -> Result<(), NodeError> {
        self.drain_mission()?;
        let Some(gate) = &self.gate else {
            return Ok(());
        };
        let (lag, timeout) = (gate.lag_ticks, gate.timeout);
        let needed = |acked: Option<u64>| k <= lag || acked.is_some_and(|a| a + lag >= k);
        if gate.lost || needed(self.acked) {
            return Ok(());
        }
        let start = std::time::Instant::now();
        while !needed(self.acked) {
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                tracing::warn!(
                    tick = k,
                    acked = ?self.acked,
                    "no mission status from se3-commander for {:.0} ms: flying on without waiting for it",
                    timeout.as_secs_f64() * 1e3
                );
                if let Some(g) = &mut self.gate {
                    g.lost = true;
                }
                break;
            }
            self.mission_in
                .wait_lockstep(left.min(Duration::from_millis(10)))?;
            self.drain_mission()?;
        }
        if let Some(g) = &mut self.gate {
            g.waits += 1;
        }
        Ok(())
    }

    /// The uploads that arrived, into the core's schedule (refusals logged and counted there).
    fn drain_uploads(&mut self, core: &mut ControllerCore) -> Result<(), NodeError> {
        while let Some(up) = self.trajectory_in.take()? {
            match core.on_upload(&up) {
                Ok(()) => tracing::debug!(id = up.id, t0_ns = up.t0_ns, "trajectory queued"),
                Err(e) => tracing::warn!("trajectory upload refused: {e}"),
            }
        }
        Ok(())
    }
}

/// The controller's wiring: its core, the failsafe ladder and the command outlet.
struct ControllerStage<S: Service> {
    core: ControllerCore,
    ladder: Ladder,
    clock: CommandClock,
    command_out: Outlet<S, ActuatorCommand>,
    /// `se3 latency`'s injected delay before each command, ns (0: none).
    delay_ns: u64,
    /// With `reference.kind = "commander"`.
    commander: Option<CommanderInputs<S>>,
}

impl<S: Service> Stage<S> for ControllerStage<S> {
    type Input = StateEstimate;

    fn upstream(&self) -> &'static str {
        "se3-estimator (estimate)"
    }

    /// While the ladder is due or active: its next event or command tick.
    fn wait_timeout(&self) -> Duration {
        let mut wake_ns = self.ladder.next_change_ns();
        if self.ladder.active()
            && let Some(at) = self.clock.next_tick_ns()
        {
            wake_ns = Some(wake_ns.map_or(at, |w| w.min(at)));
        }
        wake_ns.map_or(DEFAULT_WAIT, |w| {
            Duration::from_nanos(w.saturating_sub(monotonic_ns()).clamp(1, 50_000_000))
        })
    }

    fn clear_other_inputs(&mut self) -> Result<bool, NodeError> {
        if let Some(c) = &self.commander {
            c.mission_in.clear_events()?;
        }
        Ok(false)
    }

    fn on_upstream_dead(&mut self, now_ns: u64, sc: &mut Scaffold<S>) -> Result<(), NodeError> {
        if let Some(t) = self.ladder.on_publisher_dead(now_ns) {
            ladder_step(&t, &mut sc.status, self.clock.last_estimate_tick())?;
        }
        Ok(())
    }

    fn on_input(
        &mut self,
        est: &StateEstimate,
        received_ns: u64,
        sc: &mut Scaffold<S>,
    ) -> Result<Option<Header>, NodeError> {
        if self.ladder.active() {
            self.core.resume(self.ladder.rung() == Rung::MotorsOff);
        }
        if let Some(c) = &mut self.commander {
            c.wait_for_commander(est.header.tick)?;
            c.drain_uploads(&mut self.core)?;
        }
        let mut sent = None;
        if let Some(cmd) = self.core.on_estimate(est) {
            if let Some(t) = self.ladder.on_fresh(received_ns) {
                ladder_step(&t, &mut sc.status, est.header.tick)?;
            }
            self.clock
                .on_estimate(est.header.tick, est.header.seq, received_ns);
            os::busy_wait_ns(self.delay_ns);
            sent = Some(self.command_out.publish(
                cmd,
                est.header.tick,
                est.header.sample_time_ns,
            )?);
        }
        if !self.ladder.active() {
            sc.status.set_mode(Mode::Running)?;
        }
        Ok(sent)
    }

    /// The ladder's rungs when due, and its command for every tick of its own clock.
    fn after_inputs(&mut self, now_ns: u64, sc: &mut Scaffold<S>) -> Result<(), NodeError> {
        while let Some(t) = self.ladder.poll(now_ns) {
            ladder_step(&t, &mut sc.status, self.clock.last_estimate_tick())?;
        }
        // A disarmed vehicle gets no failsafe thrust: the plant's watchdog keeps it at zero.
        if let Some(w) = self.ladder.wrench(self.core.hover_thrust_n())
            && !self.core.disarmed_now()
            && let Some((k, seq_e)) = self.clock.due(now_ns)
        {
            let cmd = self.core.failsafe_command(&w, seq_e);
            self.command_out
                .publish(cmd, k, self.core.time().time_ns(k))?;
        }
        Ok(())
    }

    fn report(&self, c: &InletCounters, s: &mut Status) {
        scaffold::report_input(s, c, self.core.rejected_jumps(), self.core.late);
        if let (Some(inputs), Some(schedule)) = (&self.commander, self.core.schedule()) {
            let t = inputs.trajectory_in.counters();
            s.received += t.received;
            s.rejected += t.rejected + schedule.refused;
            s.lost += t.lost;
        }
        s.published = self.command_out.published();
    }

    fn summary(&self) -> String {
        let commanded = match (&self.commander, self.core.schedule()) {
            (Some(inputs), Some(schedule)) => format!(
                ", intents flown {}, uploads refused {}, disarmed commands {}, waits for the commander {}",
                schedule.switches,
                schedule.refused,
                self.core.disarmed,
                inputs.gate.as_ref().map_or(0, |g| g.waits)
            ),
            _ => String::new(),
        };
        format!(
            ", holds {}, attitude only {}, failsafe entries {}{commanded}",
            self.core.holds, self.core.attitude_only, self.ladder.entries
        )
    }
}

/// Runs the controller node until `shutdown` is set.
pub fn run<S: Service>(ctx: &NodeContext, shutdown: &AtomicBool) -> Result<(), NodeError>
where
    iceoryx2::port::listener::Listener<S>: FileDescriptorBased,
{
    let core = ControllerCore::from_config(&ctx.config, ctx.time)?;
    let failsafe: FailsafeConfig = ctx.config.section("failsafe")?;
    let lp = failsafe
        .validate()
        .map_err(|e| NodeError::Config(e.to_string()))?;
    let realtime = ctx.clock == ClockMode::Realtime;
    let ladder = Ladder::new(LadderParams {
        enabled: lp.enabled && realtime,
        ..lp
    });
    let scaffold = Scaffold::<S>::new(ctx, ProcessKind::Controller)?;
    // The command topic admits one publisher: a second controller stops here with a clear error.
    let command_out = scaffold.outlet::<ActuatorCommand>()?;
    let estimate_in = scaffold.pipeline_inlet::<StateEstimate>(PIPELINE_BUFFER)?;
    let timing = timing::PipelineTiming::new(ctx, "controller")?;
    tracing::info!(
        instance = ctx.instance(),
        law = core.law_name(),
        wait = timing.strategy.as_str(),
        delay_us = timing.params.controller_delay_ns as f64 * 1e-3,
        clock = %ctx.clock,
        busy_poll = ctx.busy_poll,
        "se3-controller ready: estimate -> command"
    );
    let lp = *ladder.params();
    if lp.enabled {
        tracing::info!(
            estimate_timeout_ms = lp.estimate_timeout_ns as f64 * 1e-6,
            hold_s = lp.hold_ns as f64 * 1e-9,
            descend_s = lp.descend_ns as f64 * 1e-9,
            descend_thrust_ratio = lp.descend_thrust_ratio,
            "failsafe ladder armed: stale estimate -> hold -> descend -> motors_off"
        );
        if lp.estimate_timeout_ns as u128 >= ctx.stack.command_timeout.as_nanos() {
            tracing::warn!(
                "failsafe.estimate_timeout_ms is not below stack.command_timeout_ms: the plant's own failsafe engages before the ladder"
            );
        }
    } else {
        tracing::info!(
            clock = %ctx.clock,
            configured = failsafe.enabled,
            "failsafe ladder off (lockstep: the plant's lockstep timeout rules)"
        );
    }
    let commander = if core.commanded() {
        let lead_s = ctx
            .config
            .section::<crate::commander::CommanderConfig>("commander")?
            .validate()
            .map_err(|e| NodeError::Config(e.to_string()))?
            .lead_s;
        let lag_ticks = crate::schedule::lead_ticks(lead_s, ctx.time.dt_s);
        tracing::info!(
            lag_ticks,
            "flying the commander's intents: disarmed until the first armed one"
        );
        Some(CommanderInputs {
            trajectory_in: scaffold
                .channel::<TrajectoryUpload>()?
                .polled_inlet(TrajectoryUpload::TOPIC.qos().max_buffer_size)?,
            mission_in: scaffold.pipeline_inlet::<MissionStatus>(PIPELINE_BUFFER)?,
            gate: (!realtime).then_some(Gate {
                lag_ticks,
                timeout: ctx.stack.lockstep_timeout,
                lost: false,
                waits: 0,
            }),
            acked: None,
        })
    } else {
        None
    };
    let stage = ControllerStage {
        core,
        ladder,
        clock: CommandClock::new(ctx.time.dt_ns),
        command_out,
        delay_ns: timing.params.controller_delay_ns,
        commander,
    };
    scaffold::run_stage(ctx, scaffold, estimate_in, stage, timing, shutdown)
}

/// Logs a ladder transition, counts an entry (and a deadline miss, unless the
/// silence was already reported) and reports the rung as the status mode.
fn ladder_step<S: Service>(
    t: &Transition,
    status: &mut StatusReporter<S>,
    tick: u64,
) -> Result<(), NodeError> {
    if t.from == Rung::Running && t.to != Rung::Running {
        status.status.failsafe_entries += 1;
        if status.mode() == Mode::Running {
            status.status.deadline_misses += 1;
        }
    }
    let age_ms = t.age_ns as f64 * 1e-6;
    match t.to {
        Rung::Running => tracing::info!(
            tick,
            age_ms,
            from = %t.from.mode(),
            "a fresh estimate: leaving the failsafe ladder"
        ),
        to => tracing::warn!(
            tick,
            age_ms,
            from = %t.from.mode(),
            to = %to.mode(),
            "failsafe ladder: no fresh estimate for {age_ms:.1} ms: {}",
            match to {
                Rung::Hold => "holding hover thrust m̂g, zero torque",
                Rung::Descend => "descending (thrust below hover, zero torque)",
                _ => "motors off",
            }
        ),
    }
    status.set_mode(t.to.mode())?;
    Ok(())
}
