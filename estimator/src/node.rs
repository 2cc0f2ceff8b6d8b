//! The `se3-sensors` and `se3-estimator` processes. The only module of the
//! crate that does I/O: each is a stage on the node scaffold
//! ([`se3_node::scaffold::run_stage`]).
//!
//! - `se3-sensors` ([`run_sensors`], logic in [`crate::core::SensorsCore`]): on every truth
//!   tick, samples the [`SensorModel`](crate::SensorModel) at `t_k` and publishes the delayed
//!   position fix due at this tick (if any) on `pose`, then the IMU sample
//!   (with the AHRS attitude when one is due) on `imu`. A fix is always
//!   published before the IMU sample of the same tick, so an estimator that
//!   processes IMU tick `k` has every fix released up to `k`.
//! - `se3-estimator` ([`run_estimator`], logic in [`crate::core::EstimatorCore`]): kind
//!   `filter` consumes `imu` and `pose`: per IMU sample `on_imu`, then
//!   `on_attitude` if the sample carries one, then every pending fix released
//!   at or before this tick (`on_position`, fused at its measurement time),
//!   then publishes the estimate of that tick. Kind `passthrough` forwards the
//!   truth (for the ideal-sensor equivalence with `se3 sim`).
//!
//! Both are deterministic functions of their input sequence (the order is
//! fixed by ticks, not by arrival), so lockstep runs are reproducible.
//!
//! The filter's [`Health`](crate::filter::Health) is reported after every IMU sample
//! ([`EstimatorCore::report_health`](crate::core::EstimatorCore::report_health)): status mode `degraded` while it is not
//! `converged`, the counters `saturated_imu_samples`, `estimator_divergences`,
//! `estimator_recoveries`, `estimator_resets` in the status, and a log line per
//! clipped-accelerometer episode, divergence, re-initialisation and recovery,
//! each kind at most once a second with the number it suppressed.

use std::sync::atomic::AtomicBool;

use iceoryx2::prelude::*;
use se3_core::msg::{
    ClockMode, Header, ImuSample, Mode, PoseFix, ProcessKind, StateEstimate, Status, VehicleTruth,
};
use se3_core::time::monotonic_ns;
use se3_core::topics::{PIPELINE_BUFFER, Topic};
use se3_node::context::{NodeContext, NodeError};
use se3_node::ports::{Inlet, InletCounters, Outlet};
use se3_node::scaffold::{self, Scaffold, Stage};
use se3_node::timing;

use crate::config::{EstimatorConfig, SensorConfig};
use crate::core::{EstimatorCore, SensorsCore};
use crate::deadline::PoseEvent;

/// `se3-sensors`: truth in, the tick's fix (if one is due) and IMU sample out.
struct SensorsStage<S: Service> {
    core: SensorsCore,
    imu_out: Outlet<S, ImuSample>,
    pose_out: Outlet<S, PoseFix>,
}

impl<S: Service> Stage<S> for SensorsStage<S> {
    type Input = VehicleTruth;

    fn upstream(&self) -> &'static str {
        "se3-plant (truth)"
    }

    fn on_input(
        &mut self,
        truth: &VehicleTruth,
        _received_ns: u64,
        sc: &mut Scaffold<S>,
    ) -> Result<Option<Header>, NodeError> {
        sc.status.set_mode(Mode::Running)?;
        let Some((pose, imu)) = self.core.on_truth(truth) else {
            return Ok(None);
        };
        let (k, t_ns) = (truth.header.tick, truth.header.sample_time_ns);
        if let Some(p) = pose {
            self.pose_out.publish(p, k, t_ns)?;
        }
        Ok(Some(self.imu_out.publish(imu, k, t_ns)?))
    }

    fn report(&self, c: &InletCounters, s: &mut Status) {
        scaffold::report_input(s, c, self.core.rejected_jumps(), self.core.late);
        s.published = self.imu_out.published() + self.pose_out.published();
    }
}

/// Runs the sensor node until `shutdown` is set.
pub fn run_sensors<S: Service>(ctx: &NodeContext, shutdown: &AtomicBool) -> Result<(), NodeError>
where
    iceoryx2::port::listener::Listener<S>: FileDescriptorBased,
{
    let cfg: SensorConfig = ctx.config.section("sensors")?;
    let core = SensorsCore::new(&cfg, ctx.run.seed, ctx.time)?;
    let scaffold = Scaffold::<S>::new(ctx, ProcessKind::Sensors)?;
    // In lockstep the sensors may be outside the loop (a `passthrough` estimator reads
    // the truth itself, and the plant waits only for the command): nothing then holds
    // the plant back for them, so they queue as much truth as the topic allows
    // (8192 ticks, ≈ 0.2 s of a lockstep run) instead of losing it after 64.
    let truth_buffer = match ctx.clock {
        ClockMode::Lockstep => Topic::Truth.qos().max_buffer_size,
        _ => PIPELINE_BUFFER,
    };
    let truth_in = scaffold.pipeline_inlet::<VehicleTruth>(truth_buffer)?;
    let stage = SensorsStage {
        core,
        imu_out: scaffold.outlet()?,
        pose_out: scaffold.outlet()?,
    };
    let timing = timing::PipelineTiming::new(ctx, "sensors")?;
    tracing::info!(instance = ctx.instance(), ideal = cfg.ideal, seed = ctx.run.seed, clock = %ctx.clock, wait = timing.strategy.as_str(), "se3-sensors ready: truth -> imu, pose");
    scaffold::run_stage(ctx, scaffold, truth_in, stage, timing, shutdown)
}

/// `se3-estimator` of kind `passthrough`: the truth forwarded as the estimate.
struct PassthroughStage<S: Service> {
    core: EstimatorCore,
    estimate_out: Outlet<S, StateEstimate>,
}

impl<S: Service> Stage<S> for PassthroughStage<S> {
    type Input = VehicleTruth;

    fn upstream(&self) -> &'static str {
        "se3-plant (truth)"
    }

    fn on_input(
        &mut self,
        truth: &VehicleTruth,
        _received_ns: u64,
        sc: &mut Scaffold<S>,
    ) -> Result<Option<Header>, NodeError> {
        sc.status.set_mode(Mode::Running)?;
        let Some(e) = self.core.on_truth(truth) else {
            return Ok(None);
        };
        Ok(Some(self.estimate_out.publish(
            e,
            truth.header.tick,
            truth.header.sample_time_ns,
        )?))
    }

    fn report(&self, c: &InletCounters, s: &mut Status) {
        scaffold::report_input(s, c, self.core.rejected_jumps(), self.core.late);
        s.published = self.estimate_out.published();
    }
}

/// `se3-estimator` of kind `filter`: the IMU drives it; the fixes are drained before
/// each IMU sample (the sensors publish a tick's fix before its IMU sample).
struct FilterStage<S: Service> {
    core: EstimatorCore,
    pose_in: Inlet<S, PoseFix>,
    estimate_out: Outlet<S, StateEstimate>,
}

impl<S: Service> FilterStage<S> {
    fn drain_fixes(&mut self) -> Result<(), NodeError> {
        while let Some(fix) = self.pose_in.take()? {
            if let Some(PoseEvent::Back { after_ns }) =
                self.core.pose_deadline.on_fix(fix.header.sample_time_ns)
            {
                tracing::info!("pose fixes are back after {:.0} ms", after_ns as f64 * 1e-6);
            }
            self.core.on_pose(fix);
        }
        Ok(())
    }
}

impl<S: Service> Stage<S> for FilterStage<S> {
    type Input = ImuSample;

    fn upstream(&self) -> &'static str {
        "se3-sensors (imu)"
    }

    /// The IMU's wake-ups are consumed by the wait; the pose's are cleared here.
    fn clear_other_inputs(&mut self) -> Result<bool, NodeError> {
        Ok(self.pose_in.clear_events()?)
    }

    fn before_inputs(&mut self, _sc: &mut Scaffold<S>) -> Result<(), NodeError> {
        self.drain_fixes()
    }

    fn on_input(
        &mut self,
        imu: &ImuSample,
        _received_ns: u64,
        sc: &mut Scaffold<S>,
    ) -> Result<Option<Header>, NodeError> {
        sc.status.set_mode(self.core.running_mode())?;
        self.drain_fixes()?;
        if let Some(PoseEvent::Silent { for_ns }) =
            self.core.pose_deadline.on_imu(imu.header.sample_time_ns)
        {
            sc.status.status.deadline_misses += 1;
            tracing::warn!(
                tick = imu.header.tick,
                "no pose fix for {:.0} ms (estimator.pose_deadline_s): the position is \
                 dead-reckoned on the IMU and drifts",
                for_ns as f64 * 1e-6
            );
        }
        let Some(e) = self.core.on_imu(imu) else {
            return Ok(None);
        };
        self.core
            .report_health(imu.header.tick, imu.header.sample_time_ns, monotonic_ns());
        sc.status.set_mode(self.core.running_mode())?;
        Ok(Some(self.estimate_out.publish(
            e,
            imu.header.tick,
            imu.header.sample_time_ns,
        )?))
    }

    fn report(&self, ci: &InletCounters, s: &mut Status) {
        let cp = self.pose_in.counters();
        s.received = ci.received + cp.received;
        s.rejected = ci.rejected
            + cp.rejected
            + self.core.filter_rejections()
            + self.core.rejected_jumps()
            + self.core.future_fixes;
        s.lost = ci.lost + cp.lost + self.core.pending_overflow;
        s.late = self.core.late;
        s.published = self.estimate_out.published();
        let h = self.core.health_counters();
        (
            s.saturated_imu_samples,
            s.estimator_divergences,
            s.estimator_recoveries,
            s.estimator_resets,
        ) = (
            h.saturated_imu_samples,
            h.divergences,
            h.recoveries,
            h.resets,
        );
    }

    fn summary(&self) -> String {
        let why = self.core.filter_rejections_by_reason();
        if why.is_empty() {
            String::new()
        } else {
            format!(", filter rejected: {why}")
        }
    }
}

/// Runs the estimator node until `shutdown` is set.
pub fn run_estimator<S: Service>(ctx: &NodeContext, shutdown: &AtomicBool) -> Result<(), NodeError>
where
    iceoryx2::port::listener::Listener<S>: FileDescriptorBased,
{
    let cfg: EstimatorConfig = ctx.config.section("estimator")?;
    let core = EstimatorCore::new(&cfg, ctx.time)?;
    let scaffold = Scaffold::<S>::new(ctx, ProcessKind::Estimator)?;
    let estimate_out = scaffold.outlet::<StateEstimate>()?;
    let timing = timing::PipelineTiming::new(ctx, "estimator")?;
    let passthrough = core.is_passthrough();
    tracing::info!(
        instance = ctx.instance(),
        wait = timing.strategy.as_str(),
        kind = if passthrough { "passthrough" } else { "filter" },
        clock = %ctx.clock,
        "se3-estimator ready: {}",
        if passthrough { "truth -> estimate" } else { "imu, pose -> estimate" }
    );
    if passthrough {
        let truth_in = scaffold.pipeline_inlet::<VehicleTruth>(PIPELINE_BUFFER)?;
        let stage = PassthroughStage { core, estimate_out };
        scaffold::run_stage(ctx, scaffold, truth_in, stage, timing, shutdown)
    } else {
        let imu_in = scaffold.pipeline_inlet::<ImuSample>(PIPELINE_BUFFER)?;
        let pose_in = scaffold.pipeline_inlet::<PoseFix>(PIPELINE_BUFFER)?;
        let stage = FilterStage {
            core,
            pose_in,
            estimate_out,
        };
        scaffold::run_stage(ctx, scaffold, imu_in, stage, timing, shutdown)
    }
}
