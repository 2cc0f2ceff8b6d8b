//! The `se3-controller` process: on every new state estimate, evaluate the
//! reference at the estimate's tick, run the configured law and publish the
//! actuator command for that tick. The only module of the crate that does I/O.
//!
//! - [`ControllerCore`]: the per-message logic, no I/O (unit-tested).
//! - [`run`]: the node loop over iceoryx2, generic over the service type so
//!   tests can run it in a thread with an isolated config. It sleeps in the
//!   estimate listener (event service) and checks the input deadline after
//!   every wake-up or 50 ms timeout.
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
use se3_core::clock::{self, TimeBase, monotonic_ns};
use se3_core::msg::{
    ActuatorCommand, Mode, ProcessKind, StateEstimate, Status, command_flags, estimate_flags,
};
use se3_core::services::{
    self, NodeContext, NodeError, PIPELINE_BUFFER, PeerWatch, ResolvedConfig, SilenceWatch,
    StatusReporter,
};
use se3_core::so3;
use se3_core::tick::{MAX_TICK_JUMP, TickGate};

use crate::config::{AnyController, ControllerConfig};
use crate::flatness;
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
    let instance = ctx.instance();
    let node = services::create_node::<S>(&ctx.iceoryx, instance, ProcessKind::Controller)?;
    let estimates = services::open_channel::<S, StateEstimate>(&node, instance)?;
    let commands = services::open_channel::<S, ActuatorCommand>(&node, instance)?;
    let statuses = services::open_channel::<S, Status>(&node, instance)?;
    // The command topic admits one publisher: a second controller stops here with a clear error.
    let mut command_out = commands.outlet()?;
    let estimate_in = estimates.inlet(PIPELINE_BUFFER)?;
    let mut status = StatusReporter::new(
        statuses.outlet()?,
        ProcessKind::Controller,
        ctx.clock,
        ctx.stack.status_period,
    );
    let mut peers = PeerWatch::new(instance, Duration::from_millis(500));
    let mut silence = SilenceWatch::new(ctx.input_deadline());
    let clock::PipelineTiming {
        params: lat,
        mut log,
        strategy,
        window,
    } = clock::PipelineTiming::new(ctx, "controller")?;
    tracing::info!(
        instance,
        law = core.law_name(),
        wait = strategy.as_str(),
        delay_us = lat.controller_delay_ns as f64 * 1e-3,
        clock = %ctx.clock,
        busy_poll = ctx.busy_poll,
        "se3-controller ready: estimate -> command"
    );
    status.publish_now()?;
    while !shutdown.load(Ordering::Relaxed) {
        // Event: a plain listener wait, one blocking receive on the event socket
        // (about 25 µs less per wake-up than a WaitSet with a deadline here).
        estimate_in.wait_with(strategy, &window, Duration::from_millis(50))?;
        if estimate_in.clear_events()? {
            tracing::warn!("the estimate publisher (se3-estimator) died");
        }
        while let Some(est) = estimate_in.take()? {
            if status.mode() != Mode::Running {
                status.set_mode(Mode::Running)?;
            }
            let received_ns = estimate_in.last_receive_ns();
            if let Some(cmd) = core.on_estimate(&est) {
                // The injected delay of `se3 latency`'s attribution test (0: none).
                clock::busy_wait_ns(lat.controller_delay_ns);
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
        }
        let now = monotonic_ns();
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
        peers.poll(&node, now, |e| tracing::warn!("peer lost: {e}"));
    }
    status.set_mode(Mode::Stopped)?;
    status.publish_now()?;
    if let Err(e) = log.write() {
        tracing::warn!("cannot write the timing log: {e}");
    }
    tracing::info!(
        received = status.status.received,
        rejected = status.status.rejected,
        lost = status.status.lost,
        holds = core.holds,
        "se3-controller stopped"
    );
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
