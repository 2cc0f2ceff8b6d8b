//! The `se3-controller` process: on every new state estimate, evaluate the
//! reference at the estimate's tick, run the configured law and publish the
//! actuator command for that tick. The only module of the crate that does I/O.
//!
//! - [`ControllerCore`]: the per-message logic, no I/O (unit-tested).
//! - [`run`]: the node loop over iceoryx2, generic over the service type so
//!   tests can run it in a thread with an isolated config. It sleeps in the
//!   estimate listener (event service) and checks the input deadline after
//!   every wake-up or timeout (50 ms; while the failsafe ladder is due or
//!   active, the next ladder event or command tick).
//!
//! Failsafe ladder (realtime only, `[failsafe]`, [`crate::ladder`]): no
//! accepted estimate for `estimate_timeout_ms` → `hold` (`m̂ g`, zero torque)
//! for `hold_s` → `descend` (`descend_thrust_ratio · m̂ g`) for `descend_s` →
//! `motors_off`. Meanwhile the controller publishes a command (flag
//! `FAILSAFE`) for every tick of its own clock, the tick extrapolated from the
//! last estimate's (`k_e + ⌊(now − t_e) / dt⌋`, never ahead of the plant).
//! Every transition is logged and reported as the status mode; entries count
//! in `failsafe_entries` (and as a deadline miss). The next accepted estimate
//! returns to `running`: the law is stepped by one period (not by the gap)
//! and, after `motors_off`, its integrators are reset. In lockstep the ladder
//! never runs: the plant waits for command `k` and its lockstep timeout rules.
//!
//! Inputs are validated by the contract ([`se3_core::msg::StateEstimate::validate`]);
//! a rejected estimate is counted and never reaches the law (no command is
//! published for it: in lockstep the plant then times out into its failsafe).
//! Until the estimator reports `INITIALIZED`, the controller holds `m̂ g` thrust
//! and zero torque (flag `HOLD`) and does not advance the law's integrators.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;
use nalgebra::{Matrix3, Vector3};
use se3_core::msg::{
    ActuatorCommand, ClockMode, Mode, ProcessKind, StateEstimate, Status, command_flags,
    estimate_flags,
};
use se3_core::time::{TimeBase, monotonic_ns};
use se3_core::topics::PIPELINE_BUFFER;
use se3_core::{Wrench, so3};
use se3_node::config::ResolvedConfig;
use se3_node::context::{NodeContext, NodeError};
use se3_node::ports::{PeerWatch, SilenceWatch, StatusReporter};
use se3_node::tick::{MAX_TICK_JUMP, TickGate};
use se3_node::{channel, os, timing};

use crate::any::AnyController;
use crate::config::ControllerConfig;
use crate::flatness;
use crate::ladder::{FailsafeConfig, Ladder, LadderParams, Rung, Transition};
use crate::law::TrackingController;
use crate::reference::{ReferenceConfig, Trajectory};

/// The controller's per-message logic.
pub struct ControllerCore {
    law: AnyController,
    trajectory: Box<dyn Trajectory>,
    m_hat: f64,
    j_hat: Matrix3<f64>,
    g: f64,
    time: TimeBase,
    last_tick: Option<u64>,
    ticks: TickGate,
    /// Estimates for a tick not newer than one already handled.
    pub late: u64,
    /// Commands published as `HOLD`.
    pub holds: u64,
    /// Reference evaluations that failed (a `HOLD` was published instead).
    pub reference_failures: u64,
}

impl ControllerCore {
    /// Builds the law and the reference from `[controller]` and `[reference]`.
    pub fn from_config(cfg: &ResolvedConfig, time: TimeBase) -> Result<Self, NodeError> {
        let cc: ControllerConfig = cfg.section("controller")?;
        let rc: ReferenceConfig = cfg.section("reference")?;
        let law = cc.build().map_err(|e| NodeError::Config(e.to_string()))?;
        let trajectory = rc.build().map_err(|e| NodeError::Config(e.to_string()))?;
        let m_hat = cc.m_hat().map_err(|e| NodeError::Config(e.to_string()))?;
        let j_hat = cc.j_hat().map_err(|e| NodeError::Config(e.to_string()))?;
        let g = cc.g().map_err(|e| NodeError::Config(e.to_string()))?;
        Ok(Self {
            law,
            trajectory,
            m_hat,
            j_hat,
            g,
            time,
            last_tick: None,
            ticks: TickGate::new(),
            late: 0,
            holds: 0,
            reference_failures: 0,
        })
    }

    pub fn law_name(&self) -> &'static str {
        self.law.name()
    }

    /// Hover thrust of the controller's model, `m̂ g`, N.
    pub fn hover_thrust_n(&self) -> f64 {
        self.m_hat * self.g
    }

    /// A command of the failsafe ladder (flag `FAILSAFE`), for the wrench `w`
    /// of the current rung; `estimate_seq` is that of the last estimate.
    pub fn failsafe_command(&self, w: &Wrench, estimate_seq: u64) -> ActuatorCommand {
        let mut cmd = ActuatorCommand {
            flags: command_flags::FAILSAFE,
            estimate_seq,
            ..Default::default()
        };
        cmd.set_wrench(w);
        cmd
    }

    /// Before the first estimate after a failsafe episode: the law steps by one
    /// period on it (not by the gap), and `reset_law` clears its integrators.
    pub fn resume(&mut self, reset_law: bool) {
        self.last_tick = None;
        if reset_law {
            self.law.reset();
        }
    }

    fn hold(&mut self) -> ActuatorCommand {
        self.holds += 1;
        ActuatorCommand {
            thrust_n: self.m_hat * self.g,
            torque_nm: Vector3::zeros().into(),
            flags: command_flags::HOLD,
            ..Default::default()
        }
    }

    /// The command for a (validated) estimate; `None` if the estimate is not
    /// newer than the last one handled. The law is stepped with
    /// `dt = (k − k_prev) · dt`, exactly `dt` in a lossless run, as `se3 sim`.
    pub fn on_estimate(&mut self, est: &StateEstimate) -> Option<ActuatorCommand> {
        let k = est.header.tick;
        if !self.ticks.accept(k, &mut self.late) {
            return None;
        }
        if self.ticks.take_reverted() {
            // The estimates of a bogus tick jump stepped the law with far-future
            // references: start it over from this estimate.
            tracing::warn!(
                tick = k,
                "the estimate stream went back from a bogus tick jump: the law restarts"
            );
            self.resume(true);
        }
        // Accepted ticks increase; after a (confirmed) jump, step the integrators
        // by at most MAX_TICK_JUMP periods rather than by the whole gap.
        let steps = self
            .last_tick
            .map_or(1, |last| k.saturating_sub(last).clamp(1, MAX_TICK_JUMP));
        self.last_tick = Some(k);
        let ready = est.flags & (estimate_flags::INITIALIZED | estimate_flags::PASSTHROUGH) != 0;
        let t = self.time.time_s(k);
        let reference = flatness::reference_sample(
            &self.trajectory.flat_output(t),
            t,
            self.m_hat,
            &self.j_hat,
            self.g,
        );
        let mut cmd = match (ready, reference) {
            (true, Ok(reference)) => {
                let dt = self.time.dt_s * steps as f64;
                let out = self.law.step(&est.state(), &reference, dt);
                let mut cmd = ActuatorCommand::default();
                cmd.set_wrench(&out.wrench);
                cmd.attitude_error_rad = so3::angle(&out.diag.r_e);
                if out.diag.thrust_floor_hit {
                    cmd.flags |= command_flags::THRUST_FLOOR_HIT;
                }
                cmd
            }
            (false, _) => self.hold(),
            (true, Err(_)) => {
                self.reference_failures += 1;
                self.hold()
            }
        };
        cmd.estimate_seq = est.header.seq;
        Some(cmd)
    }
}

/// Runs the controller node until `shutdown` is set.
pub fn run<S: Service>(ctx: &NodeContext, shutdown: &AtomicBool) -> Result<(), NodeError>
where
    iceoryx2::port::listener::Listener<S>: FileDescriptorBased,
{
    let mut core = ControllerCore::from_config(&ctx.config, ctx.time)?;
    let failsafe: FailsafeConfig = ctx.config.section("failsafe")?;
    let lp = failsafe
        .validate()
        .map_err(|e| NodeError::Config(e.to_string()))?;
    let realtime = ctx.clock == ClockMode::Realtime;
    let mut ladder = Ladder::new(LadderParams {
        enabled: lp.enabled && realtime,
        ..lp
    });
    let instance = ctx.instance();
    let node = channel::create_node::<S>(&ctx.iceoryx, instance, ProcessKind::Controller)?;
    let estimates = channel::open_channel::<S, StateEstimate>(&node, instance)?;
    let commands = channel::open_channel::<S, ActuatorCommand>(&node, instance)?;
    let statuses = channel::open_channel::<S, Status>(&node, instance)?;
    // The command topic admits one publisher: a second controller stops here with a clear error.
    let mut command_out = commands.outlet()?.with_faults(&ctx.faults);
    let estimate_in = estimates.inlet(PIPELINE_BUFFER)?;
    let mut status = StatusReporter::new(
        statuses.outlet()?.with_faults(&ctx.faults),
        ProcessKind::Controller,
        ctx.clock,
        ctx.stack.status_period,
    );
    let mut peers = PeerWatch::new(instance, Duration::from_millis(500));
    let mut silence = SilenceWatch::new(ctx.input_deadline());
    let timing::PipelineTiming {
        params: lat,
        mut log,
        strategy,
        window,
    } = timing::PipelineTiming::new(ctx, "controller")?;
    tracing::info!(
        instance,
        law = core.law_name(),
        wait = strategy.as_str(),
        delay_us = lat.controller_delay_ns as f64 * 1e-3,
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
    let dt_ns = ctx.time.dt_ns.max(1);
    // The last accepted estimate: (tick, seq, receive time); the newest command tick sent.
    let mut last_estimate: Option<(u64, u64, u64)> = None;
    let mut last_command_tick: Option<u64> = None;
    status.publish_now()?;
    while !shutdown.load(Ordering::Relaxed) {
        // Event: a plain listener wait, one blocking receive on the event socket
        // (about 25 µs less per wake-up than a WaitSet with a deadline here).
        // While the ladder is due or active, wake for its next event or command tick.
        let mut wake_ns = ladder.next_change_ns();
        if ladder.active()
            && let Some((k_e, _, t_e)) = last_estimate
        {
            let next_k = last_command_tick.map_or(k_e, |c| c.max(k_e)) + 1;
            let at = t_e.saturating_add((next_k - k_e).saturating_mul(dt_ns));
            wake_ns = Some(wake_ns.map_or(at, |w| w.min(at)));
        }
        let timeout = wake_ns.map_or(Duration::from_millis(50), |w| {
            Duration::from_nanos(w.saturating_sub(monotonic_ns()).clamp(1, 50_000_000))
        });
        // `wait_with` consumes the wake-ups; true if the publisher died.
        if estimate_in.wait_with(strategy, &window, timeout)? {
            tracing::warn!("the estimate publisher (se3-estimator) died");
            if let Some(t) = ladder.on_publisher_dead(monotonic_ns()) {
                ladder_step(&t, &mut status, last_estimate.map_or(0, |e| e.0))?;
            }
        }
        while let Some(est) = estimate_in.take()? {
            let received_ns = estimate_in.last_receive_ns();
            if ladder.active() {
                core.resume(ladder.rung() == Rung::MotorsOff);
            }
            if let Some(cmd) = core.on_estimate(&est) {
                if let Some(t) = ladder.on_fresh(received_ns) {
                    ladder_step(&t, &mut status, est.header.tick)?;
                }
                last_estimate = Some((est.header.tick, est.header.seq, received_ns));
                last_command_tick =
                    Some(last_command_tick.map_or(est.header.tick, |c| c.max(est.header.tick)));
                // The injected delay of `se3 latency`'s attribution test (0: none).
                os::busy_wait_ns(lat.controller_delay_ns);
                let sent = command_out.publish(cmd, est.header.tick, est.header.sample_time_ns)?;
                log.record([
                    est.header.tick,
                    est.header.seq,
                    est.header.publish_time_ns,
                    received_ns,
                    sent.publish_time_ns,
                    sent.seq,
                ]);
                status.tick = est.header.tick;
                status.sample_time_ns = est.header.sample_time_ns;
            }
            if !ladder.active() && status.mode() != Mode::Running {
                status.set_mode(Mode::Running)?;
            }
        }
        let now = monotonic_ns();
        while let Some(t) = ladder.poll(now) {
            ladder_step(&t, &mut status, last_estimate.map_or(0, |e| e.0))?;
        }
        // The ladder commands every tick of its own clock, extrapolated from the
        // last estimate (never ahead of the plant, which published that tick earlier).
        if let (Some(w), Some((k_e, seq_e, t_e))) =
            (ladder.wrench(core.hover_thrust_n()), last_estimate)
        {
            let k = k_e + now.saturating_sub(t_e) / dt_ns;
            if last_command_tick.is_none_or(|c| k > c) {
                let cmd = core.failsafe_command(&w, seq_e);
                command_out.publish(cmd, k, ctx.time.time_ns(k))?;
                last_command_tick = Some(k);
            }
        }
        silence.check(
            estimate_in.last_receive_ns(),
            "se3-estimator (estimate)",
            &mut status,
        )?;
        let c = estimate_in.counters();
        let s = &mut status.status;
        (s.received, s.rejected, s.lost, s.late) = (
            c.received,
            c.rejected + core.ticks.rejected_jumps,
            c.lost,
            core.late,
        );
        s.published = command_out.published();
        status.maybe_publish(now)?;
        peers.poll(&node, |e| tracing::warn!("peer lost: {e}"));
    }
    status.publish_stopped()?;
    if let Err(e) = log.write() {
        tracing::warn!("cannot write the timing log: {e}");
    }
    tracing::info!(
        received = status.status.received,
        rejected = status.status.rejected,
        lost = status.status.lost,
        holds = core.holds,
        failsafe_entries = ladder.entries,
        "se3-controller stopped"
    );
    Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;
    use se3_core::msg::Header;

    fn core() -> ControllerCore {
        let cfg = ResolvedConfig::default();
        ControllerCore::from_config(&cfg, TimeBase::from_rate_hz(500.0)).expect("defaults")
    }

    fn estimate(tick: u64, flags: u32) -> StateEstimate {
        let mut e = StateEstimate {
            header: Header {
                tick,
                seq: tick,
                ..Default::default()
            },
            flags,
            ..Default::default()
        };
        e.set_state(&crate::reference::PaperTrajectory::vehicle_initial_state());
        e
    }

    #[test]
    fn an_initialized_estimate_gives_the_laws_command() {
        let mut c = core();
        let cmd = c
            .on_estimate(&estimate(0, estimate_flags::INITIALIZED))
            .expect("command");
        assert_eq!(cmd.validate(), Ok(()));
        assert!(!cmd.has_flag(command_flags::HOLD));
        assert!(cmd.thrust_n > 0.0);
        assert!(cmd.attitude_error_rad > 0.0);
        assert_eq!(cmd.estimate_seq, 0);
    }

    #[test]
    fn the_controller_holds_until_the_estimator_is_initialized() {
        let mut c = core();
        let cmd = c.on_estimate(&estimate(0, 0)).expect("command");
        assert!(cmd.has_flag(command_flags::HOLD));
        assert!((cmd.thrust_n - 0.48 * 9.81).abs() < 1e-12);
        assert_eq!(Vector3::from(cmd.torque_nm), Vector3::zeros());
        assert_eq!(c.holds, 1);
    }

    #[test]
    fn failsafe_commands_are_flagged_valid_and_torque_free() {
        let c = core();
        let w = Wrench {
            f: 0.9 * c.hover_thrust_n(),
            tau: Vector3::zeros(),
        };
        let cmd = c.failsafe_command(&w, 41);
        assert_eq!(cmd.validate(), Ok(()));
        assert!(cmd.has_flag(command_flags::FAILSAFE));
        assert!(!cmd.has_flag(command_flags::HOLD));
        assert!((cmd.thrust_n - 0.9 * 0.48 * 9.81).abs() < 1e-12);
        assert_eq!(cmd.estimate_seq, 41);
        assert_eq!(Vector3::from(cmd.torque_nm), Vector3::zeros());
    }

    #[test]
    fn a_bogus_tick_jump_undone_by_the_estimate_stream_restarts_the_law() {
        let flags = estimate_flags::PASSTHROUGH;
        let mut c = core();
        for k in 0..200 {
            c.on_estimate(&estimate(k, flags)).expect("command");
        }
        // Two estimates from a bad clock confirm a jump and step the law ...
        assert!(c.on_estimate(&estimate(900_000, flags)).is_none(), "held");
        assert!(c.on_estimate(&estimate(900_001, flags)).is_some());
        // ... until the genuine stream goes on: the law starts over, like a fresh one.
        assert!(c.on_estimate(&estimate(202, flags)).is_none(), "late");
        let after = c.on_estimate(&estimate(203, flags)).expect("command");
        let fresh = core().on_estimate(&estimate(203, flags)).expect("command");
        assert_eq!(after.wrench(), fresh.wrench());
    }

    #[test]
    fn resuming_after_motors_off_restarts_the_law_from_scratch() {
        let flags = estimate_flags::PASSTHROUGH;
        let mut flown = core();
        for k in 0..200 {
            flown.on_estimate(&estimate(k, flags)).expect("command");
        }
        let mut kept = core();
        for k in 0..200 {
            kept.on_estimate(&estimate(k, flags)).expect("command");
        }
        let mut fresh = core();
        flown.resume(true);
        kept.resume(false);
        let after = estimate(250, flags);
        let a = flown.on_estimate(&after).expect("command");
        let b = fresh.on_estimate(&after).expect("command");
        let c = kept.on_estimate(&after).expect("command");
        assert_eq!(
            a.thrust_n, b.thrust_n,
            "reset: the same as a new controller"
        );
        assert_eq!(a.torque_nm, b.torque_nm);
        assert_ne!(
            c.thrust_n, b.thrust_n,
            "kept: the integrators remember the flight"
        );
    }

    #[test]
    fn old_or_repeated_estimates_are_ignored_as_late() {
        let mut c = core();
        assert!(
            c.on_estimate(&estimate(5, estimate_flags::PASSTHROUGH))
                .is_some()
        );
        assert!(
            c.on_estimate(&estimate(5, estimate_flags::PASSTHROUGH))
                .is_none()
        );
        assert!(
            c.on_estimate(&estimate(3, estimate_flags::PASSTHROUGH))
                .is_none()
        );
        assert_eq!(c.late, 2);
        assert!(
            c.on_estimate(&estimate(6, estimate_flags::PASSTHROUGH))
                .is_some()
        );
    }

    #[test]
    fn one_estimate_from_the_far_future_is_rejected_and_the_stream_goes_on() {
        let mut c = core();
        for k in 1..5 {
            assert!(
                c.on_estimate(&estimate(k, estimate_flags::PASSTHROUGH))
                    .is_some()
            );
        }
        assert!(
            c.on_estimate(&estimate(u64::MAX / 2, estimate_flags::PASSTHROUGH))
                .is_none()
        );
        for k in 5..10 {
            let cmd = c
                .on_estimate(&estimate(k, estimate_flags::PASSTHROUGH))
                .expect("handled");
            assert!(cmd.thrust_n.is_finite() && cmd.thrust_n > 0.0);
        }
        assert_eq!(c.ticks.rejected_jumps, 1);
        assert_eq!(c.late, 0);
    }
}
