//! The lockstep protocol of the driver as pure logic: what to publish for
//! each `HIL_SENSOR`, and the messages it sends back. No I/O.
//!
//! Per `HIL_SENSOR` (the simulator's step): map `time_usec` to a tick with
//! [`DeviceClock`] (first sample = tick 0), build the IMU sample (with the
//! attitude of the newest `HIL_STATE_QUATERNION` as the AHRS output, at most
//! at `ahrs_rate_hz`), a position fix when one is due (at most at
//! `pose_rate_hz`, from the state message or from `HIL_GPS`), and the truth
//! of this tick (from a state message stamped with this tick). The node then
//! publishes them, waits for command `k` and answers with exactly one
//! `HIL_ACTUATOR_CONTROLS` ([`actuator_controls`]), also when the sensor
//! message was unusable, so a simulator that blocks on the answer never
//! stalls.
//!
//! A stream that resumes after a stall (its `time_usec` advanced by more than
//! `MAX_TICK_JUMP` ticks) is re-anchored by [`DeviceClock`] on a new epoch
//! once `REANCHOR_CONFIRM` consecutive messages go on from each other: the gap
//! is missing ticks ([`Step::reanchor`]). The streams the driver needs besides
//! `HIL_SENSOR` (`HIL_STATE_QUATERNION`, and `HIL_GPS` with `pose_source =
//! "gps"`) are watched: silent for [`STATE_DEADLINE_US`] / [`GPS_DEADLINE_US`]
//! of sensor time, they are reported missing (`Step::silence`).
//!
//! The tick grid survives the link and the process: after a reconnection
//! ([`LinkCore::restart`]) the grid is kept while the simulator's clock goes
//! on (a lockstep simulator resends the step it is waiting for:
//! [`SensorError::Resent`], answered without publishing it again) and starts
//! after the last tick only if the simulator's clock went back; a restarted
//! driver takes the dead one's grid ([`LinkCore::resume`]).

use mavlink::dialects::common::{
    HEARTBEAT_DATA, HIL_ACTUATOR_CONTROLS_DATA, HIL_GPS_DATA, HIL_SENSOR_DATA,
    HIL_STATE_QUATERNION_DATA, HilActuatorControlsFlags, MavAutopilot, MavModeFlag, MavState,
    MavType,
};
use nalgebra::Vector3;
use se3_core::msg::{ImuSample, PoseFix, VehicleTruth, imu_flags, limits};
use se3_core::time::TimeBase;
use se3_node::driver::{ClockFault, DeviceClock, EpochError, Reanchor, TickEpoch};
use se3_plant::Allocation;

use crate::config::{Geodetic, LocalOrigin, MavlinkParams, PoseSource};
use crate::convert::{self, ConvertError, GpsReading, StateReading};
use crate::motor::CHANNELS;

/// Why a `HIL_SENSOR` produced no IMU sample.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum SensorError {
    #[error("HIL_SENSOR: {0}")]
    Convert(#[from] ConvertError),
    #[error("HIL_SENSOR: {0}")]
    Clock(#[from] ClockFault),
    /// After a reconnection: the simulator resent the step of tick `tick`,
    /// already published (answer it, do not publish it again).
    #[error("HIL_SENSOR of tick {tick} resent after the reconnection (already published)")]
    Resent { tick: u64 },
}

/// What one `HIL_SENSOR` becomes on the stack side.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    pub tick: u64,
    pub sample_time_ns: u64,
    /// The sensor message's own stamp (echoed in the answer).
    pub time_usec: u64,
    pub imu: ImuSample,
    pub pose: Option<PoseFix>,
    pub truth: Option<VehicleTruth>,
    /// The gyro or accelerometer reading exceeded the contract's range and was clamped.
    pub saturated: bool,
    /// This message confirmed a new epoch of the device clock (after a stall).
    pub reanchor: Option<Reanchor>,
}

/// How long `HIL_STATE_QUATERNION` may be silent while `HIL_SENSOR` goes on
/// (µs of the sensor messages' time) before it is reported missing: it is
/// the only source of the AHRS attitude (and of the fixes with `pose_source
/// = "state"`, and of the truth).
pub const STATE_DEADLINE_US: u64 = 500_000;

/// How long `HIL_GPS` may be silent (with `pose_source = "gps"`), µs of sensor
/// time: GNSS fixes come at 5–10 Hz.
pub const GPS_DEADLINE_US: u64 = 1_000_000;

/// A change in a stream the driver needs besides `HIL_SENSOR`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Silence {
    /// `message` has not come (usable) for `for_us` of sensor time.
    Missing { message: &'static str, for_us: u64 },
    /// `message` came again after `sensors` sensor messages without it.
    Back { message: &'static str, sensors: u64 },
}

impl std::fmt::Display for Silence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Silence::Missing {
                message: "HIL_STATE_QUATERNION",
                for_us,
            } => write!(
                f,
                "no usable HIL_STATE_QUATERNION from the simulator for {:.2} s while HIL_SENSOR goes on: \
                 the IMU samples go out without the AHRS attitude (and without fixes with pose_source = \
                 \"state\", without truth), so the estimator cannot initialise and no command comes back; \
                 the simulator must stream HIL_STATE_QUATERNION",
                for_us as f64 * 1e-6
            ),
            Silence::Missing { message, for_us } => write!(
                f,
                "no usable {message} from the simulator for {:.2} s while HIL_SENSOR goes on: \
                 no position fixes (pose_source = \"gps\")",
                for_us as f64 * 1e-6
            ),
            Silence::Back { message, sensors } => {
                write!(
                    f,
                    "{message} is back after {sensors} HIL_SENSOR messages without it"
                )
            }
        }
    }
}

/// Watches one stream against the sensor messages' time.
#[derive(Clone, Copy, Debug)]
struct StreamWatch {
    message: &'static str,
    deadline_us: u64,
    /// Without any message of the stream (since the start or a
    /// reconnection): the first sensor message's time, the silence counts from it.
    since_usec: Option<u64>,
    missing: bool,
    /// Sensor messages in the current silence.
    sensors: u64,
}

impl StreamWatch {
    fn new(message: &'static str, deadline_us: u64) -> Self {
        Self {
            message,
            deadline_us,
            since_usec: None,
            missing: false,
            sensors: 0,
        }
    }

    /// A sensor message at `time_usec`; `newest_usec`: the stream's newest
    /// usable message. Reports a change.
    fn on_sensor(&mut self, time_usec: u64, newest_usec: Option<u64>) -> Option<Silence> {
        let since = match newest_usec {
            Some(n) => n,
            None => *self.since_usec.get_or_insert(time_usec),
        };
        let silent_us = time_usec.saturating_sub(since);
        if silent_us > self.deadline_us {
            self.sensors += 1;
            if !self.missing {
                self.missing = true;
                return Some(Silence::Missing {
                    message: self.message,
                    for_us: silent_us,
                });
            }
        } else if self.missing {
            self.missing = false;
            let sensors = std::mem::take(&mut self.sensors);
            return Some(Silence::Back {
                message: self.message,
                sensors,
            });
        }
        None
    }

    /// After a reconnection: count from the next sensor message.
    fn restart(&mut self) {
        self.since_usec = None;
    }
}

/// Counters of unusable link input.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LinkCounters {
    pub sensors: u64,
    pub bad_sensors: u64,
    pub clock_faults: u64,
    pub bad_states: u64,
    pub bad_gps: u64,
    /// IMU samples clamped to the contract's range.
    pub saturated: u64,
    /// Sensor messages resent by the simulator after a reconnection.
    pub resent: u64,
    /// New epochs of the device clock after a stall or a clock jump.
    pub reanchors: u64,
    /// Ticks the re-anchors skipped (the gaps).
    pub missing_ticks: u64,
    /// Times `HIL_STATE_QUATERNION` went missing ([`STATE_DEADLINE_US`]).
    pub state_silences: u64,
    /// Sensor messages answered while `HIL_STATE_QUATERNION` was missing.
    pub sensors_without_state: u64,
    /// Times `HIL_GPS` went missing with `pose_source = "gps"` ([`GPS_DEADLINE_US`]).
    pub gps_silences: u64,
}

/// The driver's per-message logic.
#[derive(Clone, Debug)]
pub struct LinkCore {
    time: TimeBase,
    clock: DeviceClock,
    pose_source: PoseSource,
    local_origin: LocalOrigin,
    origin: Option<Geodetic>,
    pose_period_ns: u64,
    ahrs_period_ns: u64,
    pose_noise_std_m: f64,
    publish_truth: bool,
    /// After a reconnection or a resume: the next sample may be a resent one,
    /// or come from a simulator whose clock restarted.
    reconnected: bool,
    last_tick: Option<u64>,
    state: Option<StateReading>,
    gps: Option<GpsReading>,
    /// Device stamps (µs) and run times (ns) of the last attitude and fix used.
    attitude_used: Option<(u64, u64)>,
    pose_used: Option<(u64, u64)>,
    /// What the last answer applied (for the truth's `achieved_*`).
    applied: Option<(Allocation, u64, u64)>,
    state_watch: StreamWatch,
    gps_watch: StreamWatch,
    /// What the last sensor message revealed about the other streams.
    silence: Option<Silence>,
    pub counters: LinkCounters,
}

/// Each component clamped to `±limit`.
fn clamp(v: Vector3<f64>, limit: f64) -> Vector3<f64> {
    v.map(|x| x.clamp(-limit, limit))
}

fn ns(period_s: f64) -> u64 {
    (period_s * 1e9).round() as u64
}

impl LinkCore {
    pub fn new(params: &MavlinkParams, time: TimeBase) -> Self {
        Self {
            time,
            clock: DeviceClock::new(time),
            pose_source: params.pose_source,
            local_origin: params.local_origin,
            origin: (params.local_origin == LocalOrigin::Fixed).then_some(params.origin),
            pose_period_ns: ns(params.pose_period_s),
            ahrs_period_ns: ns(params.ahrs_period_s),
            pose_noise_std_m: params.pose_noise_std_m,
            publish_truth: params.publish_truth,
            reconnected: false,
            last_tick: None,
            state: None,
            gps: None,
            attitude_used: None,
            pose_used: None,
            applied: None,
            state_watch: StreamWatch::new("HIL_STATE_QUATERNION", STATE_DEADLINE_US),
            gps_watch: StreamWatch::new("HIL_GPS", GPS_DEADLINE_US),
            silence: None,
            counters: LinkCounters::default(),
        }
    }

    /// The last tick produced.
    pub fn last_tick(&self) -> Option<u64> {
        self.last_tick
    }

    /// The local frame's origin (`None` until the first fix with `first_fix`).
    pub fn origin(&self) -> Option<Geodetic> {
        self.origin
    }

    /// The tick grid (the device time of one tick), to keep for a restarted
    /// driver; `None` before the first sensor message.
    pub fn epoch(&self) -> Option<TickEpoch> {
        self.clock.epoch()
    }

    /// A driver restarted mid-run: the dead one's grid, so that the step the
    /// simulator resends maps to its tick again. `recorded_tick` (the
    /// launcher's newest recorded tick) is where the ticks continue should
    /// the simulator's clock have restarted meanwhile.
    pub fn resume(
        &mut self,
        epoch: TickEpoch,
        recorded_tick: Option<u64>,
    ) -> Result<(), EpochError> {
        self.clock = DeviceClock::resume(self.time, epoch)?;
        self.last_tick = recorded_tick;
        self.reconnected = true;
        Ok(())
    }

    /// After the link was re-established: the grid is kept if the
    /// simulator's clock goes on; if it went back (the simulator restarted),
    /// the ticks continue after the last one (the stack never sees them go back).
    pub fn restart(&mut self) {
        self.reconnected = true;
        self.state = None;
        self.gps = None;
        self.attitude_used = None;
        self.pose_used = None;
        self.state_watch.restart();
        self.gps_watch.restart();
    }

    /// Watches the streams the driver needs besides `HIL_SENSOR` (at every
    /// sensor message, also one that is refused).
    fn watch_streams(&mut self, time_usec: u64) -> Option<Silence> {
        let state = self
            .state_watch
            .on_sensor(time_usec, self.state.map(|s| s.time_usec));
        if self.state_watch.missing {
            self.counters.sensors_without_state += 1;
        }
        if matches!(state, Some(Silence::Missing { .. })) {
            self.counters.state_silences += 1;
        }
        let gps = if self.pose_source == PoseSource::Gps {
            let g = self
                .gps_watch
                .on_sensor(time_usec, self.gps.map(|g| g.time_usec));
            if matches!(g, Some(Silence::Missing { .. })) {
                self.counters.gps_silences += 1;
            }
            g
        } else {
            None
        };
        state.or(gps)
    }

    /// A stream that went missing or came back at the last sensor message
    /// (accepted or refused), once.
    pub fn take_silence(&mut self) -> Option<Silence> {
        self.silence.take()
    }

    /// The tick of a sensor message's device time (see [`Self::restart`]).
    fn tick_of(&mut self, device_ns: u64) -> Result<u64, SensorError> {
        if self.reconnected {
            self.reconnected = false;
            if self
                .clock
                .last()
                .is_some_and(|(_, last_ns)| last_ns == device_ns)
            {
                self.counters.resent += 1;
                let tick = self.last_tick.unwrap_or(0);
                return Err(SensorError::Resent { tick });
            }
            match self.clock.map(device_ns) {
                Ok((k, _)) => return Ok(k),
                Err(ClockFault::Backwards { .. } | ClockFault::Leap { .. }) => {
                    let next = self.last_tick.map_or(0, |t| t + 1);
                    tracing::info!(
                        tick = next,
                        "the simulator's clock restarted: the ticks continue after the last one"
                    );
                    self.clock.restart_at(next);
                }
                Err(fault) => {
                    self.counters.clock_faults += 1;
                    return Err(fault.into());
                }
            }
        }
        let (k, _) = self
            .clock
            .map(device_ns)
            .inspect_err(|_| self.counters.clock_faults += 1)?;
        Ok(k)
    }

    fn ensure_origin(&mut self, lat: i32, lon: i32, alt: i32) -> Geodetic {
        *self
            .origin
            .get_or_insert_with(|| convert::geodetic(lat, lon, alt))
    }

    /// Stores the newest `HIL_STATE_QUATERNION`.
    pub fn on_state(&mut self, m: &HIL_STATE_QUATERNION_DATA) -> Result<(), ConvertError> {
        match convert::state_from_hil(m) {
            Ok(s) => {
                if self.local_origin == LocalOrigin::FirstFix
                    && (self.pose_source == PoseSource::State || self.publish_truth)
                {
                    self.ensure_origin(s.lat_e7, s.lon_e7, s.alt_mm);
                }
                self.state = Some(s);
                Ok(())
            }
            Err(e) => {
                self.counters.bad_states += 1;
                Err(e)
            }
        }
    }

    /// Stores the newest `HIL_GPS` with a 3D fix.
    pub fn on_gps(&mut self, m: &HIL_GPS_DATA) -> Result<(), ConvertError> {
        match convert::gps_from_hil(m) {
            Ok(g) => {
                if self.local_origin == LocalOrigin::FirstFix && self.pose_source == PoseSource::Gps
                {
                    self.ensure_origin(g.lat_e7, g.lon_e7, g.alt_mm);
                }
                self.gps = Some(g);
                Ok(())
            }
            Err(e) => {
                self.counters.bad_gps += 1;
                Err(e)
            }
        }
    }

    /// Records what the answer to the last step applied.
    pub fn set_applied(&mut self, allocation: Allocation, command_seq: u64, command_tick: u64) {
        self.applied = Some((allocation, command_seq, command_tick));
    }

    /// Run time of a device stamp, ns (`None` before the epoch).
    fn run_ns(&self, time_usec: u64) -> Option<u64> {
        let ns = convert::device_ns(time_usec).ok()?;
        self.clock.run_time_ns(ns)
    }

    fn due(
        last: Option<(u64, u64)>,
        time_usec: u64,
        t_ns: u64,
        period_ns: u64,
        dt_ns: u64,
    ) -> bool {
        match last {
            None => true,
            Some((used_usec, used_ns)) => {
                time_usec > used_usec && t_ns + dt_ns / 2 >= used_ns + period_ns
            }
        }
    }

    /// One `HIL_SENSOR`: the tick and what to publish for it. What it tells
    /// about the other streams is in [`Self::take_silence`] afterwards.
    pub fn on_sensor(&mut self, m: &HIL_SENSOR_DATA) -> Result<Step, SensorError> {
        self.counters.sensors += 1;
        let reading =
            convert::imu_from_hil_sensor(m).inspect_err(|_| self.counters.bad_sensors += 1)?;
        if let Some(change) = self.watch_streams(reading.time_usec) {
            self.silence = Some(change);
        }
        let device = convert::device_ns(reading.time_usec)?;
        let tick = self.tick_of(device)?;
        let reanchor = self.clock.take_reanchor();
        if let Some(r) = &reanchor {
            self.counters.reanchors += 1;
            self.counters.missing_ticks += r.missing_ticks;
        }
        let t_ns = self.time.time_ns(tick);
        self.last_tick = Some(tick);
        let dt_ns = self.time.dt_ns;
        // A real IMU saturates at its range: clamp to the contract's limits
        // rather than drop the sample (the stack would lose its only clock).
        let gyro = clamp(reading.gyro_rad_s, limits::ANGULAR_VELOCITY_RAD_S);
        let accel = clamp(reading.accel_m_s2, limits::SPECIFIC_FORCE_M_S2);
        let saturated = gyro != reading.gyro_rad_s || accel != reading.accel_m_s2;
        if saturated {
            self.counters.saturated += 1;
        }
        let mut imu = ImuSample {
            gyro_rad_s: gyro.into(),
            accel_m_s2: accel.into(),
            ..Default::default()
        };
        let mut truth = None;
        let mut pose = None;
        if let Some(s) = self.state
            && let Some(s_ns) = self.run_ns(s.time_usec)
            && s_ns <= t_ns
        {
            if Self::due(
                self.attitude_used,
                s.time_usec,
                s_ns,
                self.ahrs_period_ns,
                dt_ns,
            ) {
                imu.attitude = s.attitude.into();
                imu.attitude_time_ns = s_ns;
                imu.flags |= imu_flags::ATTITUDE_VALID;
                self.attitude_used = Some((s.time_usec, s_ns));
            }
            if let Some(origin) = self.origin {
                let position = convert::ned_from_geodetic(&origin, s.lat_e7, s.lon_e7, s.alt_mm);
                if self.pose_source == PoseSource::State
                    && Self::due(
                        self.pose_used,
                        s.time_usec,
                        s_ns,
                        self.pose_period_ns,
                        dt_ns,
                    )
                {
                    pose = Some(self.fix(s_ns, position));
                    self.pose_used = Some((s.time_usec, s_ns));
                }
                // The truth of this tick: a state stamped within half a tick of it.
                if self.publish_truth && t_ns - s_ns < dt_ns.div_ceil(2) {
                    truth = Some(self.truth(&s, position, reading.accel_m_s2));
                }
            }
        }
        if self.pose_source == PoseSource::Gps
            && let Some(g) = self.gps
            && let Some(origin) = self.origin
            && let Some(g_ns) = self.run_ns(g.time_usec)
            && g_ns <= t_ns
            && Self::due(
                self.pose_used,
                g.time_usec,
                g_ns,
                self.pose_period_ns,
                dt_ns,
            )
        {
            let position = convert::ned_from_geodetic(&origin, g.lat_e7, g.lon_e7, g.alt_mm);
            pose = Some(self.fix(g_ns, position));
            self.pose_used = Some((g.time_usec, g_ns));
        }
        Ok(Step {
            tick,
            sample_time_ns: t_ns,
            time_usec: reading.time_usec,
            imu,
            pose,
            truth,
            saturated,
            reanchor,
        })
    }

    fn fix(&self, measured_ns: u64, position: Vector3<f64>) -> PoseFix {
        PoseFix {
            measured_time_ns: measured_ns,
            position_m: position.into(),
            noise_std_m: self.pose_noise_std_m,
            ..Default::default()
        }
    }

    fn truth(&self, s: &StateReading, position: Vector3<f64>, accel: Vector3<f64>) -> VehicleTruth {
        let mut t = VehicleTruth {
            position_m: position.into(),
            attitude: s.attitude.into(),
            velocity_body_m_s: (s.attitude.inverse() * s.velocity_ned_m_s).into(),
            angular_velocity_body_rad_s: s.omega_body_rad_s.into(),
            specific_force_body_m_s2: accel.into(),
            applied_command_seq: u64::MAX,
            applied_command_tick: u64::MAX,
            ..Default::default()
        };
        if let Some((a, seq, tick)) = self.applied {
            t.achieved_thrust_n = a.achieved.f;
            t.achieved_torque_nm = a.achieved.tau.into();
            t.rotor_thrusts_n = a.rotor_thrusts;
            (t.applied_command_seq, t.applied_command_tick) = (seq, tick);
        }
        t
    }
}

/// `HIL_ACTUATOR_CONTROLS` as PX4's `SimulatorMavlink` sends it: `mode` =
/// `MAV_MODE_FLAG_CUSTOM_MODE_ENABLED` plus `MAV_MODE_FLAG_SAFETY_ARMED` when
/// armed, `flags` = `HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP` in lockstep; all
/// controls 0 when disarmed.
pub fn actuator_controls(
    time_usec: u64,
    controls: &[f32; CHANNELS],
    armed: bool,
    lockstep: bool,
) -> HIL_ACTUATOR_CONTROLS_DATA {
    let mut mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    HIL_ACTUATOR_CONTROLS_DATA {
        time_usec,
        flags: if lockstep {
            HilActuatorControlsFlags::HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
        } else {
            HilActuatorControlsFlags::empty()
        },
        controls: if armed { *controls } else { [0.0; CHANNELS] },
        mode,
    }
}

/// The driver's HEARTBEAT: a PX4 quadrotor (PX4 itself sends type 0, autopilot 12).
pub fn heartbeat(armed: bool) -> HEARTBEAT_DATA {
    let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode,
        system_status: if armed {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        },
        mavlink_version: 3,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::MavlinkConfig;
    use approx::assert_relative_eq;

    const T0_US: u64 = 5_000_000;
    const HOME_E7: (i32, i32, i32) = (473_977_420, 85_455_940, 488_000);

    fn core(cfg: MavlinkConfig) -> LinkCore {
        LinkCore::new(
            &cfg.validate().expect("valid"),
            TimeBase::from_rate_hz(500.0),
        )
    }

    fn sensor(k: u64) -> HIL_SENSOR_DATA {
        HIL_SENSOR_DATA {
            time_usec: T0_US + 2000 * k,
            zacc: -9.81,
            fields_updated: convert::imu_flags(),
            ..Default::default()
        }
    }

    fn state(k: u64, alt_mm: i32) -> HIL_STATE_QUATERNION_DATA {
        HIL_STATE_QUATERNION_DATA {
            time_usec: T0_US + 2000 * k,
            attitude_quaternion: [1.0, 0.0, 0.0, 0.0],
            lat: HOME_E7.0,
            lon: HOME_E7.1,
            alt: alt_mm,
            vz: -100,
            ..Default::default()
        }
    }

    #[test]
    fn sensor_messages_become_consecutive_ticks_with_attitude_and_fixes_at_their_rates() {
        let mut c = core(MavlinkConfig::default());
        let (mut attitudes, mut fixes, mut truths) = (0, 0, 0);
        for k in 0..50 {
            c.on_state(&state(k, 489_000)).expect("state");
            let s = c.on_sensor(&sensor(k)).expect("sensor");
            assert_eq!((s.tick, s.sample_time_ns), (k, 2_000_000 * k));
            let mut imu = s.imu;
            (imu.header.tick, imu.header.sample_time_ns) = (s.tick, s.sample_time_ns);
            assert_eq!(imu.validate(), Ok(()));
            if s.imu.attitude_valid() {
                attitudes += 1;
                assert_eq!(s.imu.attitude_time_ns, s.sample_time_ns);
            }
            if let Some(p) = s.pose {
                fixes += 1;
                // 1 m above the home: NED z = −1 m.
                assert_relative_eq!(p.position_m.z, -1.0, epsilon = 1e-9);
                assert!(p.measured_time_ns <= s.sample_time_ns);
            }
            let t = s.truth.expect("a state stamped with this tick");
            truths += 1;
            // Climbing at 1 m/s, level: body z velocity −1 m/s.
            assert_relative_eq!(t.velocity_body_m_s.z, -1.0, epsilon = 1e-9);
        }
        // 100 Hz of 500 Hz over 50 ticks: 10 of each.
        assert_eq!((attitudes, fixes, truths), (10, 10, 50));
    }

    #[test]
    fn bad_sensor_messages_are_counted_and_do_not_move_the_clock() {
        let mut c = core(MavlinkConfig::default());
        c.on_sensor(&sensor(0)).expect("first");
        let mut nan = sensor(1);
        nan.xgyro = f32::NAN;
        assert!(matches!(c.on_sensor(&nan), Err(SensorError::Convert(_))));
        // Time going backwards.
        let mut old = sensor(0);
        old.time_usec -= 1000;
        assert!(matches!(c.on_sensor(&old), Err(SensorError::Clock(_))));
        let s = c.on_sensor(&sensor(1)).expect("the next regular one");
        assert_eq!(s.tick, 1);
        assert_eq!((c.counters.bad_sensors, c.counters.clock_faults), (1, 1));
    }

    #[test]
    fn readings_beyond_the_contract_range_are_clamped_like_a_saturated_sensor() {
        let mut c = core(MavlinkConfig::default());
        let mut m = sensor(0);
        m.zgyro = -50.0;
        m.xacc = 200.0;
        let s = c.on_sensor(&m).expect("sensor");
        assert!(s.saturated);
        assert_eq!(s.imu.gyro_rad_s.z, -limits::ANGULAR_VELOCITY_RAD_S);
        assert_eq!(s.imu.accel_m_s2.x, limits::SPECIFIC_FORCE_M_S2);
        assert_eq!(s.imu.accel_m_s2.z, f64::from(-9.81f32));
        assert_eq!(c.counters.saturated, 1);
        assert!(!c.on_sensor(&sensor(1)).expect("sensor").saturated);
    }

    #[test]
    fn a_state_from_the_future_is_held_until_its_tick() {
        let mut c = core(MavlinkConfig::default());
        c.on_sensor(&sensor(0)).expect("epoch");
        c.on_state(&state(3, 488_000)).expect("state");
        let s = c.on_sensor(&sensor(1)).expect("sensor");
        assert!(s.pose.is_none() && s.truth.is_none() && !s.imu.attitude_valid());
        c.on_sensor(&sensor(2)).expect("sensor");
        let s = c.on_sensor(&sensor(3)).expect("sensor");
        assert!(s.pose.is_some() && s.truth.is_some() && s.imu.attitude_valid());
    }

    #[test]
    fn gps_fixes_are_local_ned_around_the_first_fix_when_asked() {
        let mut c = core(MavlinkConfig {
            pose_source: crate::config::PoseSource::Gps,
            local_origin: LocalOrigin::FirstFix,
            ..MavlinkConfig::default()
        });
        let gps = |k: u64, alt: i32| HIL_GPS_DATA {
            time_usec: T0_US + 2000 * k,
            fix_type: 3,
            lat: HOME_E7.0 + 100,
            lon: HOME_E7.1,
            alt,
            ..Default::default()
        };
        c.on_gps(&gps(0, 500_000)).expect("gps");
        let s = c.on_sensor(&sensor(0)).expect("sensor");
        assert_relative_eq!(s.pose.expect("fix").position_m.z, 0.0, epsilon = 1e-12);
        c.on_gps(&gps(5, 502_500)).expect("gps");
        for k in 1..5 {
            assert!(c.on_sensor(&sensor(k)).expect("sensor").pose.is_none());
        }
        let p = c.on_sensor(&sensor(5)).expect("sensor").pose.expect("fix");
        assert_relative_eq!(p.position_m.z, -2.5, epsilon = 1e-9);
        assert_eq!(p.measured_time_ns, 10_000_000);
        c.on_gps(&HIL_GPS_DATA {
            fix_type: 1,
            ..gps(6, 0)
        })
        .expect_err("no fix");
        assert_eq!(c.counters.bad_gps, 1);
    }

    #[test]
    fn after_a_restart_ticks_continue_after_the_last_one() {
        let mut c = core(MavlinkConfig::default());
        for k in 0..3 {
            c.on_sensor(&sensor(k)).expect("sensor");
        }
        c.restart();
        // The simulator restarted its clock from zero.
        let s = c
            .on_sensor(&HIL_SENSOR_DATA {
                time_usec: 0,
                ..sensor(0)
            })
            .expect("sensor");
        assert_eq!((s.tick, s.sample_time_ns), (3, 6_000_000));
    }

    #[test]
    fn after_a_reconnection_a_resent_step_is_answered_and_the_grid_is_kept() {
        let mut c = core(MavlinkConfig::default());
        for k in 0..5 {
            c.on_state(&state(k, 489_000)).expect("state");
            c.on_sensor(&sensor(k)).expect("sensor");
        }
        c.restart();
        // A lockstep simulator resends the step it waits for (tick 4) ...
        c.on_state(&state(4, 489_000)).expect("state");
        assert_eq!(
            c.on_sensor(&sensor(4)),
            Err(SensorError::Resent { tick: 4 })
        );
        // ... and goes on with its own clock: the same grid.
        c.on_state(&state(5, 489_000)).expect("state");
        let s = c.on_sensor(&sensor(5)).expect("sensor");
        assert_eq!((s.tick, s.sample_time_ns), (5, 10_000_000));
        assert!(s.imu.attitude_valid() && s.pose.is_some() && s.truth.is_some());
        assert_eq!((c.counters.resent, c.counters.clock_faults), (1, 0));
        assert_eq!(
            c.epoch().map(|e| (e.tick, e.device_ns)),
            Some((0, T0_US * 1000))
        );
    }

    #[test]
    fn a_resumed_core_maps_the_resent_step_to_the_dead_drivers_tick() {
        let mut dead = core(MavlinkConfig::default());
        for k in 0..40 {
            dead.on_state(&state(k, 489_000)).expect("state");
            dead.on_sensor(&sensor(k)).expect("sensor");
        }
        let epoch = dead.epoch().expect("epoch");
        let mut new = core(MavlinkConfig::default());
        new.resume(epoch, Some(39)).expect("resume");
        // The simulator resends step 39, which the dead driver may or may not
        // have published: it is published as tick 39 (receivers drop a repeat).
        new.on_state(&state(39, 489_000)).expect("state");
        let s = new.on_sensor(&sensor(39)).expect("resent step");
        assert_eq!((s.tick, s.sample_time_ns), (39, 78_000_000));
        assert!(s.imu.attitude_valid() && s.pose.is_some() && s.truth.is_some());
        assert_eq!(new.on_sensor(&sensor(40)).expect("next").tick, 40);
        // A simulator that restarted its clock instead: ticks after the recorded one.
        let mut other = core(MavlinkConfig::default());
        other.resume(epoch, Some(39)).expect("resume");
        let s = other
            .on_sensor(&HIL_SENSOR_DATA {
                time_usec: 0,
                ..sensor(0)
            })
            .expect("sensor");
        assert_eq!(s.tick, 40);
        // An epoch of another rate is refused.
        let mut slow = LinkCore::new(
            &MavlinkConfig::default().validate().expect("valid"),
            TimeBase::from_rate_hz(250.0),
        );
        assert!(slow.resume(epoch, None).is_err());
    }

    #[test]
    fn a_simulator_that_resumes_after_a_stall_gets_a_new_epoch_with_the_gap_missing() {
        let mut c = core(MavlinkConfig::default());
        for k in 0..=500 {
            c.on_state(&state(k, 489_000)).expect("state");
            assert_eq!(c.on_sensor(&sensor(k)).expect("sensor").tick, k);
        }
        // 250 ms stalled: the stream goes on at device tick 625.
        let confirm = u64::from(se3_node::driver::REANCHOR_CONFIRM);
        for k in 625..625 + confirm - 1 {
            c.on_state(&state(k, 489_000)).expect("state");
            assert!(matches!(
                c.on_sensor(&sensor(k)),
                Err(SensorError::Clock(_))
            ));
        }
        let k = 625 + confirm - 1;
        c.on_state(&state(k, 489_000)).expect("state");
        let s = c.on_sensor(&sensor(k)).expect("the new epoch");
        assert_eq!(s.tick, k);
        let r = s.reanchor.expect("reported with the step");
        assert_eq!((r.last_tick, r.missing_ticks), (500, k - 501));
        assert!(s.imu.attitude_valid() && s.pose.is_some() && s.truth.is_some());
        assert_eq!(c.epoch().map(|e| e.tick), Some(625), "the grid to save");
        assert_eq!(
            (c.counters.reanchors, c.counters.missing_ticks),
            (1, k - 501)
        );
        assert_eq!(c.counters.clock_faults, confirm - 1);
        assert!(c.on_sensor(&sensor(k + 1)).expect("on").reanchor.is_none());
        // The new epoch goes to the epoch file (it changed), and a driver
        // restarted from it maps the resent step to the same tick.
        let path = std::env::temp_dir().join(format!("se3-link-{}-reanchor", std::process::id()));
        let mut file = se3_node::driver::EpochFile::new(&path);
        let mut old = core(MavlinkConfig::default());
        old.on_sensor(&sensor(0)).expect("sensor");
        assert_eq!(file.keep(old.epoch()), Ok(true));
        assert_eq!(file.keep(c.epoch()), Ok(true), "re-anchored: written again");
        let saved = se3_node::driver::EpochFile::new(&path)
            .load()
            .expect("load")
            .expect("an epoch");
        let _ = std::fs::remove_file(&path);
        let mut new = core(MavlinkConfig::default());
        new.resume(saved, Some(k + 1)).expect("resume");
        new.on_state(&state(k + 1, 489_000)).expect("state");
        assert_eq!(new.on_sensor(&sensor(k + 1)).expect("resent").tick, k + 1);
        assert_eq!(new.on_sensor(&sensor(k + 2)).expect("next").tick, k + 2);
    }

    #[test]
    fn sensor_messages_without_state_messages_report_the_state_missing_once() {
        let mut c = core(MavlinkConfig::default());
        let mut changes = Vec::new();
        // 0.5 s of sensor time is 250 messages: the 252nd is past the deadline.
        for k in 0..400 {
            c.on_sensor(&sensor(k)).expect("sensor");
            if let Some(change) = c.take_silence() {
                changes.push((k, change));
            }
        }
        assert_eq!(changes.len(), 1, "{changes:?}");
        let (k, change) = changes[0];
        assert_eq!(k, 251);
        assert!(matches!(
            change,
            Silence::Missing {
                message: "HIL_STATE_QUATERNION",
                ..
            }
        ));
        assert!(change.to_string().contains("estimator cannot initialise"));
        assert_eq!(
            (c.counters.state_silences, c.counters.sensors_without_state),
            (1, 400 - 251)
        );
        // The state comes: back, once; and a later silence is a second episode.
        c.on_state(&state(400, 489_000)).expect("state");
        c.on_sensor(&sensor(400)).expect("sensor");
        assert_eq!(
            c.take_silence(),
            Some(Silence::Back {
                message: "HIL_STATE_QUATERNION",
                sensors: 400 - 251
            })
        );
        for k in 401..700 {
            c.on_sensor(&sensor(k)).expect("sensor");
        }
        assert_eq!(c.counters.state_silences, 2);
        // Healthy streams (state with every sensor message) never report one.
        let mut ok = core(MavlinkConfig::default());
        for k in 0..1000 {
            ok.on_state(&state(k, 489_000)).expect("state");
            ok.on_sensor(&sensor(k)).expect("sensor");
            assert_eq!(ok.take_silence(), None);
        }
    }

    #[test]
    fn the_answer_carries_px4s_mode_and_lockstep_flags() {
        let mut controls = [0.0f32; CHANNELS];
        controls[0] = 0.4;
        let m = actuator_controls(42, &controls, true, true);
        assert_eq!(m.time_usec, 42);
        assert_eq!(m.mode.bits(), 128 | 1);
        assert_eq!(m.flags.bits(), 1);
        assert_eq!(m.controls[0], 0.4);
        let m = actuator_controls(42, &controls, false, false);
        assert_eq!((m.mode.bits(), m.flags.bits(), m.controls[0]), (1, 0, 0.0));
        assert_eq!(heartbeat(true).autopilot, MavAutopilot::MAV_AUTOPILOT_PX4);
    }
}
