//! The per-message logic of `se3-sensors` ([`SensorsCore`]: truth → delayed fix and IMU
//! sample) and `se3-estimator` ([`EstimatorCore`]: imu + pose, or truth, → estimate), no
//! I/O; the nodes ([`crate::node`]) wire them to the stack, and other crates (the
//! simulator driver, `se3 replay`) use them directly.

use se3_core::msg::{
    ImuSample, Mode, PoseFix, Quaternion, StateEstimate, Vec3, VehicleTruth, estimate_flags,
    imu_flags,
};
use se3_core::time::TimeBase;
use se3_node::context::NodeError;
use se3_node::ports::RateLimit;
use se3_node::tick::{MAX_TICK_JUMP, TickGate};

use crate::config::{EstimatorConfig, EstimatorKind, SensorConfig};
use crate::deadline::PoseDeadline;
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

    /// The filter's rejections by reason, e.g. `"innovation gate 20"`; empty if none.
    pub fn filter_rejections_by_reason(&self) -> String {
        self.filter
            .as_ref()
            .map_or(String::new(), |f| f.rejections().describe())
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
            flags: match (filter.attitude_initialized(), filter.initialized()) {
                (_, true) => estimate_flags::INITIALIZED | estimate_flags::ATTITUDE_VALID,
                (true, false) => estimate_flags::ATTITUDE_VALID,
                (false, false) => 0,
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
            flags: estimate_flags::PASSTHROUGH
                | estimate_flags::INITIALIZED
                | estimate_flags::ATTITUDE_VALID,
            ..Default::default()
        })
    }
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
