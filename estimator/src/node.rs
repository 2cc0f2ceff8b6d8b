//! The `se3-sensors` and `se3-estimator` processes. The only module of the
//! crate that does I/O.
//!
//! - `se3-sensors` ([`run_sensors`], logic in [`SensorsCore`]): on every truth
//!   tick, samples the [`SensorModel`] at `t_k` and publishes the delayed
//!   position fix due at this tick (if any) on `pose`, then the IMU sample
//!   (with the AHRS attitude when one is due) on `imu`. A fix is always
//!   published before the IMU sample of the same tick, so an estimator that
//!   processes IMU tick `k` has every fix released up to `k`.
//! - `se3-estimator` ([`run_estimator`], logic in [`EstimatorCore`]): kind
//!   `filter` consumes `imu` and `pose`: per IMU sample `on_imu`, then
//!   `on_attitude` if the sample carries one, then every pending fix released
//!   at or before this tick (`on_position`, fused at its measurement time),
//!   then publishes the estimate of that tick. Kind `passthrough` forwards the
//!   truth (for the ideal-sensor equivalence with `se3 sim`).
//!
//! Both are deterministic functions of their input sequence (the order is
//! fixed by ticks, not by arrival), so lockstep runs are reproducible.
//!
//! The filter's [`Health`] is reported after every IMU sample
//! ([`EstimatorCore::report_health`]): status mode `degraded` while it is not
//! `converged`, the counters `saturated_imu_samples`, `estimator_divergences`,
//! `estimator_recoveries`, `estimator_resets` in the status, and a log line per
//! clipped-accelerometer episode, divergence, re-initialisation and recovery,
//! each kind at most once a second with the number it suppressed.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;
use se3_core::msg::{
    ClockMode, ImuSample, Mode, PoseFix, ProcessKind, Quaternion, StateEstimate, Status, Vec3,
    VehicleTruth, estimate_flags, imu_flags,
};
use se3_core::time::{TimeBase, monotonic_ns};
use se3_core::topics::{self, PIPELINE_BUFFER};
use se3_node::context::{NodeContext, NodeError};
use se3_node::ports::{PeerWatch, RateLimit, SilenceWatch, StatusReporter};
use se3_node::tick::{MAX_TICK_JUMP, TickGate};
use se3_node::{channel, timing};

use crate::config::{EstimatorConfig, EstimatorKind, SensorConfig};
use crate::deadline::{PoseDeadline, PoseEvent};
use crate::filter::{Estimator, Health};
use crate::sensors::{AttitudeReading, ImuReading, PositionReading, SensorModel};

/// The sensor process's per-tick logic.
pub struct SensorsCore {
    model: SensorModel,
    time: TimeBase,
    noise_std_m: f64,
    ticks: TickGate,
    /// Truth ticks not newer than one already handled (ignored).
    pub late: u64,
}

impl SensorsCore {
    /// Samples whose far-ahead tick the next sample did not confirm (rejected).
    pub fn rejected_jumps(&self) -> u64 {
        self.ticks.rejected_jumps
    }

    pub fn new(cfg: &SensorConfig, seed: u64, time: TimeBase) -> Result<Self, NodeError> {
        let params = cfg
            .validate()
            .map_err(|e| NodeError::Config(e.to_string()))?;
        let noise_std_m = if params.ideal {
            0.0
        } else {
            params.position_noise_std_m
        };
        Ok(Self {
            model: SensorModel::new(&params, seed),
            time,
            noise_std_m,
            ticks: TickGate::new(),
            late: 0,
        })
    }

    /// The fix released at this tick (if any) and the IMU sample, for a validated truth.
    pub fn on_truth(&mut self, truth: &VehicleTruth) -> Option<(Option<PoseFix>, ImuSample)> {
        let k = truth.header.tick;
        if !self.ticks.accept(k, &mut self.late) {
            return None;
        }
        let t = self.time.time_s(k);
        let out = self
            .model
            .sample(t, &truth.state(), &truth.specific_force_body_m_s2.into());
        let pose = out.position.map(|p| PoseFix {
            measured_time_ns: self.time.ns_of_seconds(p.t_measured),
            position_m: p.position.into(),
            noise_std_m: self.noise_std_m,
            ..Default::default()
        });
        let mut imu = ImuSample {
            gyro_rad_s: out.imu.gyro.into(),
            accel_m_s2: out.imu.accel.into(),
            ..Default::default()
        };
        if let Some(a) = out.attitude {
            imu.attitude = Quaternion::from_rotation_matrix(&a.r);
            imu.attitude_time_ns = self.time.ns_of_seconds(a.t);
            imu.flags |= imu_flags::ATTITUDE_VALID;
        }
        Some((pose, imu))
    }
}

const PENDING: usize = 32;

/// The estimator process's per-message logic.
pub struct EstimatorCore {
    filter: Option<Estimator>,
    time: TimeBase,
    pending: [Option<PoseFix>; PENDING],
    ticks: TickGate,
    /// Inputs for a tick not newer than one already handled (ignored).
    pub late: u64,
    /// Fixes dropped because too many were pending (no IMU for a long time).
    pub pending_overflow: u64,
    /// Fixes published more than `MAX_TICK_JUMP` ticks ahead of the IMU stream
    /// (a bad clock): dropped and counted as rejected instead of waiting forever.
    pub future_fixes: u64,
    /// The deadline on the `pose` input (`estimator.pose_deadline_s`).
    pub pose_deadline: PoseDeadline,
    /// What [`Self::report_health`] last reported, and its log limits.
    reported: HealthCounters,
    reported_health: Health,
    /// Sample time at which the filter left `converged`, ns.
    degraded_since_ns: u64,
    health_logs: [RateLimit; 4],
}

/// The filter's health counters (see [`se3_core::msg::Status`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HealthCounters {
    pub saturated_imu_samples: u64,
    pub divergences: u64,
    pub recoveries: u64,
    /// Re-initialisations from the fixes plus position resets after the timeout.
    pub resets: u64,
}

/// Wall time between two log lines of one kind about the filter's health, ns.
const HEALTH_LOG_PERIOD_NS: u64 = 1_000_000_000;

impl EstimatorCore {
    /// Samples whose far-ahead tick the next sample did not confirm (rejected).
    pub fn rejected_jumps(&self) -> u64 {
        self.ticks.rejected_jumps
    }

    pub fn new(cfg: &EstimatorConfig, time: TimeBase) -> Result<Self, NodeError> {
        let params = cfg
            .validate()
            .map_err(|e| NodeError::Config(e.to_string()))?;
        let filter = (params.kind == EstimatorKind::Filter).then(|| Estimator::new(&params));
        Ok(Self {
            filter,
            time,
            pending: [None; PENDING],
            ticks: TickGate::new(),
            late: 0,
            pending_overflow: 0,
            future_fixes: 0,
            pose_deadline: PoseDeadline::new(params.pose_deadline_s),
            reported: HealthCounters::default(),
            reported_health: Health::Converged,
            degraded_since_ns: 0,
            health_logs: [RateLimit::new(HEALTH_LOG_PERIOD_NS); 4],
        })
    }

    /// The filter's health counters now (zero in passthrough).
    pub fn health_counters(&self) -> HealthCounters {
        self.filter
            .as_ref()
            .map_or(HealthCounters::default(), |f| HealthCounters {
                saturated_imu_samples: f.saturated_sample_count(),
                divergences: f.divergence_count(),
                recoveries: f.recovery_count(),
                resets: f.reinit_count().saturating_add(f.position_reset_count()),
            })
    }

    /// The filter's health now (`Converged` in passthrough).
    pub fn health(&self) -> Health {
        self.filter
            .as_ref()
            .map_or(Health::Converged, Estimator::health)
    }

    /// The status mode the estimator should report while it runs.
    pub fn running_mode(&self) -> Mode {
        if self.health() == Health::Converged {
            Mode::Running
        } else {
            Mode::Degraded
        }
    }

    /// Logs what changed in the filter's health since the last call (after the IMU
    /// sample of tick `tick`, sample time `sample_time_ns`; `now_ns` is the wall time the
    /// log limits use) and returns the number of log lines written.
    pub fn report_health(&mut self, tick: u64, sample_time_ns: u64, now_ns: u64) -> usize {
        let now = self.health_counters();
        let before = std::mem::replace(&mut self.reported, now);
        let health = self.health();
        let was = std::mem::replace(&mut self.reported_health, health);
        if was == Health::Converged && health != Health::Converged {
            self.degraded_since_ns = sample_time_ns;
        }
        let gate_fixes = self
            .filter
            .as_ref()
            .map_or(0, |f| f.params().divergence_gated_fixes);
        let mut lines = 0;
        let [clip_log, diverge_log, reset_log, back_log] = &mut self.health_logs;
        if now.saturated_imu_samples > before.saturated_imu_samples
            && let Some(suppressed) = clip_log.allow(now_ns)
        {
            lines += 1;
            tracing::warn!(
                tick,
                total = now.saturated_imu_samples,
                suppressed,
                "the accelerometer reads full scale (clipped): integrated with raised process \
                 noise (estimator.saturated_accel_noise_std_m_s2); the estimate is degraded \
                 until the position fixes confirm it"
            );
        }
        if now.divergences > before.divergences
            && let Some(suppressed) = diverge_log.allow(now_ns)
        {
            lines += 1;
            tracing::warn!(
                tick,
                total = now.divergences,
                suppressed,
                "the estimate diverged: {gate_fixes} position fixes in a row failed the \
                 innovation gate (estimator.divergence_gated_fixes)"
            );
        }
        if now.resets > before.resets
            && let Some(suppressed) = reset_log.allow(now_ns)
        {
            lines += 1;
            tracing::warn!(
                tick,
                total = now.resets,
                suppressed,
                "position and velocity re-initialised from the position fixes"
            );
        }
        if was != Health::Converged
            && health == Health::Converged
            && let Some(suppressed) = back_log.allow(now_ns)
        {
            lines += 1;
            tracing::info!(
                tick,
                suppressed,
                divergences = now.divergences,
                recoveries = now.recoveries,
                "the estimate is confirmed by the position fixes again after {:.0} ms degraded",
                sample_time_ns.saturating_sub(self.degraded_since_ns) as f64 * 1e-6
            );
        }
        lines
    }

    pub fn is_passthrough(&self) -> bool {
        self.filter.is_none()
    }

    /// Inputs the filter rejected (non-finite, out of range, too old, gated ...).
    pub fn filter_rejections(&self) -> u64 {
        self.filter.as_ref().map_or(0, Estimator::rejected_count)
    }

    /// Queues a validated fix until the IMU sample of its tick.
    pub fn on_pose(&mut self, fix: PoseFix) {
        if let Some(slot) = self.pending.iter_mut().find(|p| p.is_none()) {
            *slot = Some(fix);
        } else {
            // Full: drop the oldest.
            self.pending_overflow += 1;
            if let Some(oldest) = self
                .pending
                .iter_mut()
                .min_by_key(|p| p.map_or(u64::MAX, |f| f.header.tick))
            {
                *oldest = Some(fix);
            }
        }
    }

    fn take_due_fix(&mut self, tick: u64) -> Option<PoseFix> {
        let slot = self
            .pending
            .iter_mut()
            .filter(|p| p.is_some_and(|f| f.header.tick <= tick))
            .min_by_key(|p| p.map_or((u64::MAX, u64::MAX), |f| (f.header.tick, f.header.seq)))?;
        slot.take()
    }

    /// The estimate after a validated IMU sample (filter kind); `None` in passthrough or for a late sample.
    pub fn on_imu(&mut self, imu: &ImuSample) -> Option<StateEstimate> {
        let k = imu.header.tick;
        if self.filter.is_none() {
            self.late += 1;
            return None;
        }
        if !self.ticks.accept(k, &mut self.late) {
            return None;
        }
        if self.ticks.take_reverted()
            && let Some(f) = self.filter.as_mut()
        {
            // The filter integrated samples of a bogus jump (its clock ran ahead): start over.
            tracing::warn!(
                tick = k,
                "the IMU stream went back from a bogus tick jump: the estimator restarts"
            );
            f.reset();
        }
        // A fix stamped far ahead of the IMU stream would never fall due and would
        // hold a pending slot until evicted: drop it now and count it.
        let horizon = k.saturating_add(MAX_TICK_JUMP);
        for slot in &mut self.pending {
            if slot.is_some_and(|f| f.header.tick > horizon) {
                *slot = None;
                self.future_fixes += 1;
            }
        }
        let time = self.time;
        let reading = ImuReading {
            t: time.time_s(k),
            gyro: imu.gyro_rad_s.into(),
            accel: imu.accel_m_s2.into(),
        };
        let mut fixes = [None; PENDING];
        let mut n = 0;
        while let Some(f) = self.take_due_fix(k) {
            fixes[n] = Some(f);
            n += 1;
        }
        let filter = self.filter.as_mut()?;
        // Rejections are counted by the filter itself (`rejected_count`).
        let _ = filter.on_imu(&reading);
        if imu.attitude_valid() {
            let a = AttitudeReading {
                t: time.seconds_of_ns(imu.attitude_time_ns),
                r: imu.attitude.to_rotation_matrix(),
            };
            let _ = filter.on_attitude(&a);
        }
        for f in fixes.iter().flatten() {
            let p = PositionReading {
                t_measured: time.seconds_of_ns(f.measured_time_ns),
                position: f.position_m.into(),
            };
            let _ = filter.on_position(&p);
        }
        let e = filter.estimate();
        let mut msg = StateEstimate {
            gyro_bias_rad_s: e.gyro_bias.into(),
            accel_bias_m_s2: e.accel_bias.into(),
            position_std_m: e.position_std.into(),
            flags: if filter.initialized() {
                estimate_flags::INITIALIZED
            } else {
                0
            },
            ..Default::default()
        };
        msg.set_state(&e.state);
        // Before initialisation the KF's covariance may exceed the contract's range.
        msg.position_std_m = Vec3::new(
            msg.position_std_m
                .x
                .min(se3_core::msg::limits::POSITION_STD_M),
            msg.position_std_m
                .y
                .min(se3_core::msg::limits::POSITION_STD_M),
            msg.position_std_m
                .z
                .min(se3_core::msg::limits::POSITION_STD_M),
        );
        Some(msg)
    }

    /// Passthrough: the truth as the estimate.
    pub fn on_truth(&mut self, truth: &VehicleTruth) -> Option<StateEstimate> {
        let k = truth.header.tick;
        if !self.ticks.accept(k, &mut self.late) {
            return None;
        }
        Some(StateEstimate {
            position_m: truth.position_m,
            attitude: truth.attitude,
            velocity_body_m_s: truth.velocity_body_m_s,
            angular_velocity_body_rad_s: truth.angular_velocity_body_rad_s,
            flags: estimate_flags::PASSTHROUGH | estimate_flags::INITIALIZED,
            ..Default::default()
        })
    }
}

/// Runs the sensor node until `shutdown` is set.
pub fn run_sensors<S: Service>(ctx: &NodeContext, shutdown: &AtomicBool) -> Result<(), NodeError>
where
    iceoryx2::port::listener::Listener<S>: FileDescriptorBased,
{
    let cfg: SensorConfig = ctx.config.section("sensors")?;
    let mut core = SensorsCore::new(&cfg, ctx.run.seed, ctx.time)?;
    let instance = ctx.instance();
    let node = channel::create_node::<S>(&ctx.iceoryx, instance, ProcessKind::Sensors)?;
    // In lockstep the sensors may be outside the loop (a `passthrough` estimator reads
    // the truth itself, and the plant waits only for the command): nothing then holds
    // the plant back for them, so they queue as much truth as the topic allows
    // (8192 ticks, ≈ 0.2 s of a lockstep run) instead of losing it after 64.
    let truth_buffer = match ctx.clock {
        ClockMode::Lockstep => topics::Topic::Truth.qos().max_buffer_size,
        _ => PIPELINE_BUFFER,
    };
    let truth_in =
        channel::open_channel::<S, VehicleTruth>(&node, instance)?.inlet(truth_buffer)?;
    let mut imu_out = channel::open_channel::<S, ImuSample>(&node, instance)?
        .outlet()?
        .with_faults(&ctx.faults);
    let mut pose_out = channel::open_channel::<S, PoseFix>(&node, instance)?
        .outlet()?
        .with_faults(&ctx.faults);
    let statuses = channel::open_channel::<S, Status>(&node, instance)?;
    let mut status = StatusReporter::new(
        statuses.outlet()?.with_faults(&ctx.faults),
        ProcessKind::Sensors,
        ctx.clock,
        ctx.stack.status_period,
    );
    let mut peers = PeerWatch::new(instance, Duration::from_millis(500));
    let mut silence = SilenceWatch::new(ctx.input_deadline());
    let timing::PipelineTiming {
        mut log,
        strategy,
        window,
        ..
    } = timing::PipelineTiming::new(ctx, "sensors")?;
    tracing::info!(instance, ideal = cfg.ideal, seed = ctx.run.seed, clock = %ctx.clock, wait = strategy.as_str(), "se3-sensors ready: truth -> imu, pose");
    status.publish_now()?;
    while !shutdown.load(Ordering::Relaxed) {
        // `wait_with` consumes the wake-ups; true if the publisher died.
        if truth_in.wait_with(strategy, &window, Duration::from_millis(50))? {
            tracing::warn!("the truth publisher (se3-plant) died");
        }
        while let Some(truth) = truth_in.take()? {
            let received_ns = truth_in.last_receive_ns();
            if status.mode() != Mode::Running {
                status.set_mode(Mode::Running)?;
            }
            if let Some((pose, imu)) = core.on_truth(&truth) {
                let (k, t_ns) = (truth.header.tick, truth.header.sample_time_ns);
                if let Some(p) = pose {
                    pose_out.publish(p, k, t_ns)?;
                }
                let sent = imu_out.publish(imu, k, t_ns)?;
                log.record([
                    k,
                    truth.header.seq,
                    truth.header.publish_time_ns,
                    received_ns,
                    sent.publish_time_ns,
                    sent.seq,
                ]);
                (status.tick, status.sample_time_ns) = (k, t_ns);
            }
        }
        silence.check(truth_in.last_receive_ns(), "se3-plant (truth)", &mut status)?;
        let c = truth_in.counters();
        let s = &mut status.status;
        (s.received, s.rejected, s.lost, s.late) = (
            c.received,
            c.rejected + core.rejected_jumps(),
            c.lost,
            core.late,
        );
        s.published = imu_out.published() + pose_out.published();
        let now = monotonic_ns();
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
        "se3-sensors stopped"
    );
    Ok(())
}

/// Runs the estimator node until `shutdown` is set.
pub fn run_estimator<S: Service>(ctx: &NodeContext, shutdown: &AtomicBool) -> Result<(), NodeError>
where
    iceoryx2::port::listener::Listener<S>: FileDescriptorBased,
{
    let cfg: EstimatorConfig = ctx.config.section("estimator")?;
    let mut core = EstimatorCore::new(&cfg, ctx.time)?;
    let instance = ctx.instance();
    let node = channel::create_node::<S>(&ctx.iceoryx, instance, ProcessKind::Estimator)?;
    let mut estimate_out = channel::open_channel::<S, StateEstimate>(&node, instance)?
        .outlet()?
        .with_faults(&ctx.faults);
    let statuses = channel::open_channel::<S, Status>(&node, instance)?;
    let mut status = StatusReporter::new(
        statuses.outlet()?.with_faults(&ctx.faults),
        ProcessKind::Estimator,
        ctx.clock,
        ctx.stack.status_period,
    );
    let mut peers = PeerWatch::new(instance, Duration::from_millis(500));
    let mut silence = SilenceWatch::new(ctx.input_deadline());
    let timing::PipelineTiming {
        mut log,
        strategy,
        window,
        ..
    } = timing::PipelineTiming::new(ctx, "estimator")?;
    tracing::info!(
        instance,
        wait = strategy.as_str(),
        kind = if core.is_passthrough() { "passthrough" } else { "filter" },
        clock = %ctx.clock,
        "se3-estimator ready: {}",
        if core.is_passthrough() { "truth -> estimate" } else { "imu, pose -> estimate" }
    );
    status.publish_now()?;
    if core.is_passthrough() {
        let truth_in =
            channel::open_channel::<S, VehicleTruth>(&node, instance)?.inlet(PIPELINE_BUFFER)?;
        while !shutdown.load(Ordering::Relaxed) {
            if truth_in.wait_with(strategy, &window, Duration::from_millis(50))? {
                tracing::warn!("the truth publisher (se3-plant) died");
            }
            while let Some(truth) = truth_in.take()? {
                let received_ns = truth_in.last_receive_ns();
                if status.mode() != Mode::Running {
                    status.set_mode(Mode::Running)?;
                }
                if let Some(e) = core.on_truth(&truth) {
                    let sent =
                        estimate_out.publish(e, truth.header.tick, truth.header.sample_time_ns)?;
                    log.record([
                        truth.header.tick,
                        truth.header.seq,
                        truth.header.publish_time_ns,
                        received_ns,
                        sent.publish_time_ns,
                        sent.seq,
                    ]);
                    (status.tick, status.sample_time_ns) =
                        (truth.header.tick, truth.header.sample_time_ns);
                }
            }
            silence.check(truth_in.last_receive_ns(), "se3-plant (truth)", &mut status)?;
            let c = truth_in.counters();
            let s = &mut status.status;
            (s.received, s.rejected, s.lost, s.late) = (
                c.received,
                c.rejected + core.rejected_jumps(),
                c.lost,
                core.late,
            );
            s.published = estimate_out.published();
            let now = monotonic_ns();
            status.maybe_publish(now)?;
            peers.poll(&node, |e| tracing::warn!("peer lost: {e}"));
        }
    } else {
        let imu_in =
            channel::open_channel::<S, ImuSample>(&node, instance)?.inlet(PIPELINE_BUFFER)?;
        let pose_in =
            channel::open_channel::<S, PoseFix>(&node, instance)?.inlet(PIPELINE_BUFFER)?;
        let pose_back = |event: Option<PoseEvent>| {
            if let Some(PoseEvent::Back { after_ns }) = event {
                tracing::info!("pose fixes are back after {:.0} ms", after_ns as f64 * 1e-6);
            }
        };
        while !shutdown.load(Ordering::Relaxed) {
            // `wait_with` consumes the IMU's wake-ups; the pose's are cleared here.
            if imu_in.wait_with(strategy, &window, Duration::from_millis(50))?
                | pose_in.clear_events()?
            {
                tracing::warn!("a sensor publisher (se3-sensors) died");
            }
            // Fixes first: the sensors publish a tick's fix before its IMU sample.
            while let Some(fix) = pose_in.take()? {
                pose_back(core.pose_deadline.on_fix(fix.header.sample_time_ns));
                core.on_pose(fix);
            }
            while let Some(imu) = imu_in.take()? {
                let received_ns = imu_in.last_receive_ns();
                if status.mode() != core.running_mode() {
                    status.set_mode(core.running_mode())?;
                }
                while let Some(fix) = pose_in.take()? {
                    pose_back(core.pose_deadline.on_fix(fix.header.sample_time_ns));
                    core.on_pose(fix);
                }
                if let Some(PoseEvent::Silent { for_ns }) =
                    core.pose_deadline.on_imu(imu.header.sample_time_ns)
                {
                    status.status.deadline_misses += 1;
                    tracing::warn!(
                        tick = imu.header.tick,
                        "no pose fix for {:.0} ms (estimator.pose_deadline_s): the position is \
                         dead-reckoned on the IMU and drifts",
                        for_ns as f64 * 1e-6
                    );
                }
                if let Some(e) = core.on_imu(&imu) {
                    core.report_health(imu.header.tick, imu.header.sample_time_ns, monotonic_ns());
                    if status.mode() != core.running_mode() {
                        status.set_mode(core.running_mode())?;
                    }
                    let sent =
                        estimate_out.publish(e, imu.header.tick, imu.header.sample_time_ns)?;
                    log.record([
                        imu.header.tick,
                        imu.header.seq,
                        imu.header.publish_time_ns,
                        received_ns,
                        sent.publish_time_ns,
                        sent.seq,
                    ]);
                    (status.tick, status.sample_time_ns) =
                        (imu.header.tick, imu.header.sample_time_ns);
                }
            }
            silence.check(imu_in.last_receive_ns(), "se3-sensors (imu)", &mut status)?;
            let (ci, cp) = (imu_in.counters(), pose_in.counters());
            let s = &mut status.status;
            s.received = ci.received + cp.received;
            s.rejected = ci.rejected
                + cp.rejected
                + core.filter_rejections()
                + core.rejected_jumps()
                + core.future_fixes;
            s.lost = ci.lost + cp.lost + core.pending_overflow;
            s.late = core.late;
            s.published = estimate_out.published();
            let h = core.health_counters();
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
            let now = monotonic_ns();
            status.maybe_publish(now)?;
            peers.poll(&node, |e| tracing::warn!("peer lost: {e}"));
        }
    }
    status.publish_stopped()?;
    if let Err(e) = log.write() {
        tracing::warn!("cannot write the timing log: {e}");
    }
    tracing::info!(
        received = status.status.received,
        rejected = status.status.rejected,
        "se3-estimator stopped"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use se3_core::RigidBodyState;
    use se3_core::msg::Header;

    fn truth(tick: u64) -> VehicleTruth {
        let mut t = VehicleTruth {
            header: Header {
                tick,
                seq: tick,
                sample_time_ns: tick * 2_000_000,
                ..Default::default()
            },
            specific_force_body_m_s2: Vec3::new(0.0, 0.0, -9.81),
            ..Default::default()
        };
        t.set_state(&RigidBodyState::at_rest());
        t
    }

    #[test]
    fn the_sensors_release_the_fix_measured_a_delay_earlier() {
        let tb = TimeBase::from_rate_hz(500.0);
        let mut s = SensorsCore::new(&SensorConfig::default(), 1, tb).expect("defaults");
        let mut first_fix = None;
        for k in 0..100 {
            let (pose, mut imu) = s.on_truth(&truth(k)).expect("new tick");
            imu.header.sample_time_ns = tb.time_ns(k);
            assert_eq!(imu.validate(), Ok(()));
            if let Some(p) = pose {
                let mut p = p;
                p.header.sample_time_ns = tb.time_ns(k);
                assert_eq!(p.validate(), Ok(()));
                first_fix.get_or_insert((k, p.measured_time_ns));
            }
        }
        // 0.1 s = 50 ticks: the fix measured at t = 0 comes out at tick 50.
        assert_eq!(first_fix, Some((50, 0)));
        assert!(s.on_truth(&truth(99)).is_none());
        assert_eq!(s.late, 1);
    }

    #[test]
    fn one_truth_from_the_far_future_does_not_stall_the_sensors() {
        let tb = TimeBase::from_rate_hz(500.0);
        let mut s = SensorsCore::new(&SensorConfig::default(), 1, tb).expect("defaults");
        for k in 0..10 {
            assert!(s.on_truth(&truth(k)).is_some());
        }
        assert!(
            s.on_truth(&truth(1_000_000_000)).is_none(),
            "held, not used"
        );
        for k in 10..20 {
            assert!(
                s.on_truth(&truth(k)).is_some(),
                "tick {k} must still be handled"
            );
        }
        assert_eq!(s.rejected_jumps(), 1);
        assert_eq!(s.late, 0);
    }

    #[test]
    fn fixes_stamped_far_ahead_of_the_imu_stream_are_dropped_and_counted() {
        let tb = TimeBase::from_rate_hz(500.0);
        let mut s = SensorsCore::new(&SensorConfig::default(), 3, tb).expect("defaults");
        let mut e = EstimatorCore::new(&EstimatorConfig::default(), tb).expect("defaults");
        for k in 0..400 {
            let (pose, mut imu) = s.on_truth(&truth(k)).expect("tick");
            if let Some(mut p) = pose {
                p.header.tick = k;
                if (200..250).contains(&k) {
                    // A driver clock that jumped: stamped 10⁶ ticks ahead, self-consistent.
                    let mut bad = p;
                    bad.header.tick += 1_000_000;
                    bad.measured_time_ns += 1_000_000 * tb.dt_ns;
                    e.on_pose(bad);
                }
                e.on_pose(p);
            }
            imu.header.tick = k;
            e.on_imu(&imu).expect("estimate");
        }
        assert_eq!(e.future_fixes, 10, "one per fix period of 5 ticks");
        assert!(
            e.pending.iter().all(Option::is_none),
            "nothing left waiting"
        );
        assert_eq!(e.pending_overflow, 0);
    }

    /// Runs the sensors and the estimator at rest for 4 s with the accelerometer reading
    /// `spike` on every axis for `samples` ticks from tick 1000; the estimator's modes (repeats
    /// collapsed) and the log lines of `report_health`, called at wall time `now(k)`.
    fn spiked(
        spike: f64,
        samples: u64,
        now: impl Fn(u64) -> u64,
    ) -> (EstimatorCore, Vec<Mode>, usize) {
        let tb = TimeBase::from_rate_hz(500.0);
        let mut s = SensorsCore::new(&SensorConfig::default(), 7, tb).expect("defaults");
        let mut e = EstimatorCore::new(&EstimatorConfig::default(), tb).expect("defaults");
        let mut modes = Vec::new();
        let mut lines = 0;
        for k in 0..2000 {
            let (pose, mut imu) = s.on_truth(&truth(k)).expect("tick");
            if let Some(mut p) = pose {
                p.header.tick = k;
                e.on_pose(p);
            }
            imu.header.tick = k;
            if (1000..1000 + samples).contains(&k) {
                imu.accel_m_s2 = Vec3::new(spike, spike, spike);
            }
            e.on_imu(&imu).expect("estimate");
            lines += e.report_health(k, tb.time_ns(k), now(k));
            if modes.last() != Some(&e.running_mode()) {
                modes.push(e.running_mode());
            }
        }
        (e, modes, lines)
    }

    #[test]
    fn a_divergence_its_re_initialisation_and_its_recovery_are_logged_and_shown_as_degraded() {
        // 150 m/s²: below full scale, so only the gated fixes reveal it.
        let (e, modes, lines) = spiked(150.0, 10, |k| k * 2_000_000);
        assert_eq!(modes, [Mode::Running, Mode::Degraded, Mode::Running]);
        let h = e.health_counters();
        assert_eq!(
            (
                h.saturated_imu_samples,
                h.divergences,
                h.recoveries,
                h.resets
            ),
            (0, 1, 1, 1)
        );
        assert_eq!(lines, 3, "diverged, re-initialised, confirmed again");
    }

    #[test]
    fn clipped_samples_are_counted_and_logged_at_most_once_a_second() {
        // 100 clipped samples within 0.2 s of wall time: one line for them, one for the recovery.
        let (e, modes, lines) = spiked(se3_core::msg::limits::SPECIFIC_FORCE_M_S2, 100, |k| {
            k * 2_000_000
        });
        assert_eq!(modes, [Mode::Running, Mode::Degraded, Mode::Running]);
        let h = e.health_counters();
        assert_eq!(h.saturated_imu_samples, 100);
        assert_eq!(h.divergences, h.recoveries);
        assert_eq!(lines, 2 + 2 * h.divergences as usize, "{h:?}");
    }

    #[test]
    fn passthrough_forwards_the_truth_exactly() {
        let mut e = EstimatorCore::new(
            &EstimatorConfig {
                kind: EstimatorKind::Passthrough,
                ..Default::default()
            },
            TimeBase::from_rate_hz(500.0),
        )
        .expect("valid");
        let t = truth(3);
        let est = e.on_truth(&t).expect("estimate");
        assert_eq!(est.position_m, t.position_m);
        assert_eq!(est.attitude, t.attitude);
        assert!(est.initialized());
        assert_eq!(est.validate(), Ok(()));
    }

    #[test]
    fn the_filter_initializes_from_sensor_output_and_fuses_delayed_fixes() {
        let tb = TimeBase::from_rate_hz(500.0);
        let mut s = SensorsCore::new(&SensorConfig::default(), 7, tb).expect("defaults");
        let mut e = EstimatorCore::new(&EstimatorConfig::default(), tb).expect("defaults");
        let mut initialized_at = None;
        let mut last = None;
        for k in 0..1000 {
            let (pose, mut imu) = s.on_truth(&truth(k)).expect("tick");
            if let Some(mut p) = pose {
                p.header.tick = k;
                e.on_pose(p);
            }
            imu.header.tick = k;
            let est = e.on_imu(&imu).expect("estimate");
            assert_eq!(est.validate(), Ok(()), "tick {k}");
            if est.initialized() {
                initialized_at.get_or_insert(k);
            }
            last = Some(est);
        }
        // The first fix arrives after the 0.1 s delay (50 ticks).
        assert!(
            initialized_at.is_some_and(|k| k >= 50),
            "{initialized_at:?}"
        );
        let est = last.expect("estimates");
        // At rest at the origin with 1 cm noise: a few cm after 2 s.
        assert!(
            nalgebra::Vector3::from(est.position_m).norm() < 0.05,
            "{:?}",
            est.position_m
        );
    }
}
