//! The stack's messages as protobuf messages (`#[derive(foxglove::Encode)]`
//! generates each schema, so any MCAP reader with a protobuf decoder sees
//! named, typed fields). One type per topic, fields named and ordered as in
//! [`se3_core::msg`] (same units and frames: SI, NED world, FRD body), plus
//! [`Tracking`], the errors of the paper's Fig. 1 and Fig. 2 per tick.
//!
//! The wire form is lossless: every `f64` travels as its 64-bit pattern
//! (`fixed64`), so a recording replays bit for bit.

use foxglove::Encode;
use se3_core::msg;

#[derive(Clone, Copy, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct Header {
    pub seq: u64,
    pub tick: u64,
    pub sample_time_ns: u64,
    pub publish_time_ns: u64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct Vec3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct Quaternion {
    pub w: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `truth`: [`msg::VehicleTruth`].
#[derive(Clone, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct VehicleTruth {
    pub header: Header,
    pub position_m: Vec3,
    pub attitude: Quaternion,
    pub velocity_body_m_s: Vec3,
    pub angular_velocity_body_rad_s: Vec3,
    pub specific_force_body_m_s2: Vec3,
    pub achieved_thrust_n: f64,
    pub achieved_torque_nm: Vec3,
    pub rotor_thrusts_n: Vec<f64>,
    pub applied_command_seq: u64,
    pub applied_command_tick: u64,
    pub flags: u32,
}

/// `imu`: [`msg::ImuSample`].
#[derive(Clone, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct ImuSample {
    pub header: Header,
    pub gyro_rad_s: Vec3,
    pub accel_m_s2: Vec3,
    pub attitude: Quaternion,
    pub attitude_time_ns: u64,
    pub flags: u32,
}

/// `pose`: [`msg::PoseFix`].
#[derive(Clone, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct PoseFix {
    pub header: Header,
    pub measured_time_ns: u64,
    pub position_m: Vec3,
    pub noise_std_m: f64,
}

/// `estimate`: [`msg::StateEstimate`].
#[derive(Clone, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct StateEstimate {
    pub header: Header,
    pub position_m: Vec3,
    pub attitude: Quaternion,
    pub velocity_body_m_s: Vec3,
    pub angular_velocity_body_rad_s: Vec3,
    pub gyro_bias_rad_s: Vec3,
    pub accel_bias_m_s2: Vec3,
    pub position_std_m: Vec3,
    pub flags: u32,
}

/// `command`: [`msg::ActuatorCommand`].
#[derive(Clone, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct ActuatorCommand {
    pub header: Header,
    pub thrust_n: f64,
    pub torque_nm: Vec3,
    pub rotor_thrusts_n: Vec<f64>,
    pub attitude_error_rad: f64,
    pub estimate_seq: u64,
    pub flags: u32,
}

/// `status`: [`msg::Status`] (process, mode and clock also by name).
#[derive(Clone, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct Status {
    pub header: Header,
    pub process: u32,
    pub mode: u32,
    pub clock: u32,
    pub pid: u32,
    pub received: u64,
    pub rejected: u64,
    pub lost: u64,
    pub late: u64,
    pub deadline_misses: u64,
    pub failsafe_entries: u64,
    pub published: u64,
    pub max_latency_ns: u64,
    pub sum_latency_ns: u64,
    pub stale_commands: u64,
    pub skipped_deadlines: u64,
    pub process_name: String,
    pub mode_name: String,
}

/// The tracking errors of one tick (the launcher derives them from truth,
/// command and the reference): Fig. 1 is `position_error_m`, Fig. 2 is
/// `att_err_rad` and `att_ref_err_rad`.
#[derive(Clone, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct Tracking {
    pub tick: u64,
    pub t_s: f64,
    /// `ρ_r − ρ`, NED, m.
    pub position_error_m: Vec3,
    /// `|ρ_r − ρ|`, m.
    pub position_error_norm_m: f64,
    /// The reference position `ρ_r`, NED, m.
    pub reference_m: Vec3,
    /// `|log R_e|` (from the command), rad.
    pub att_err_rad: f64,
    /// `|log(R_rᵀ R)|`, rad.
    pub att_ref_err_rad: f64,
    /// The error measure (8).
    pub eps: f64,
    /// `|ρ̂ − ρ|` of the estimate of this tick, m (NaN without one).
    pub estimate_error_m: f64,
}

impl From<msg::Header> for Header {
    fn from(h: msg::Header) -> Self {
        Self {
            seq: h.seq,
            tick: h.tick,
            sample_time_ns: h.sample_time_ns,
            publish_time_ns: h.publish_time_ns,
        }
    }
}

impl From<Header> for msg::Header {
    fn from(h: Header) -> Self {
        Self {
            seq: h.seq,
            tick: h.tick,
            sample_time_ns: h.sample_time_ns,
            publish_time_ns: h.publish_time_ns,
        }
    }
}

impl From<msg::Vec3> for Vec3 {
    fn from(v: msg::Vec3) -> Self {
        Self {
            x: v.x,
            y: v.y,
            z: v.z,
        }
    }
}

impl From<Vec3> for msg::Vec3 {
    fn from(v: Vec3) -> Self {
        Self {
            x: v.x,
            y: v.y,
            z: v.z,
        }
    }
}

impl From<nalgebra::Vector3<f64>> for Vec3 {
    fn from(v: nalgebra::Vector3<f64>) -> Self {
        Self {
            x: v.x,
            y: v.y,
            z: v.z,
        }
    }
}

impl From<msg::Quaternion> for Quaternion {
    fn from(q: msg::Quaternion) -> Self {
        Self {
            w: q.w,
            x: q.x,
            y: q.y,
            z: q.z,
        }
    }
}

impl From<Quaternion> for msg::Quaternion {
    fn from(q: Quaternion) -> Self {
        Self {
            w: q.w,
            x: q.x,
            y: q.y,
            z: q.z,
        }
    }
}

impl From<&msg::VehicleTruth> for VehicleTruth {
    fn from(m: &msg::VehicleTruth) -> Self {
        Self {
            header: m.header.into(),
            position_m: m.position_m.into(),
            attitude: m.attitude.into(),
            velocity_body_m_s: m.velocity_body_m_s.into(),
            angular_velocity_body_rad_s: m.angular_velocity_body_rad_s.into(),
            specific_force_body_m_s2: m.specific_force_body_m_s2.into(),
            achieved_thrust_n: m.achieved_thrust_n,
            achieved_torque_nm: m.achieved_torque_nm.into(),
            rotor_thrusts_n: m.rotor_thrusts_n.to_vec(),
            applied_command_seq: m.applied_command_seq,
            applied_command_tick: m.applied_command_tick,
            flags: m.flags,
        }
    }
}

impl From<&msg::ImuSample> for ImuSample {
    fn from(m: &msg::ImuSample) -> Self {
        Self {
            header: m.header.into(),
            gyro_rad_s: m.gyro_rad_s.into(),
            accel_m_s2: m.accel_m_s2.into(),
            attitude: m.attitude.into(),
            attitude_time_ns: m.attitude_time_ns,
            flags: m.flags,
        }
    }
}

impl From<&ImuSample> for msg::ImuSample {
    fn from(m: &ImuSample) -> Self {
        Self {
            header: m.header.into(),
            gyro_rad_s: m.gyro_rad_s.into(),
            accel_m_s2: m.accel_m_s2.into(),
            attitude: m.attitude.into(),
            attitude_time_ns: m.attitude_time_ns,
            flags: m.flags,
            reserved: 0,
        }
    }
}

impl From<&msg::PoseFix> for PoseFix {
    fn from(m: &msg::PoseFix) -> Self {
        Self {
            header: m.header.into(),
            measured_time_ns: m.measured_time_ns,
            position_m: m.position_m.into(),
            noise_std_m: m.noise_std_m,
        }
    }
}

impl From<&PoseFix> for msg::PoseFix {
    fn from(m: &PoseFix) -> Self {
        Self {
            header: m.header.into(),
            measured_time_ns: m.measured_time_ns,
            position_m: m.position_m.into(),
            noise_std_m: m.noise_std_m,
        }
    }
}

impl From<&msg::StateEstimate> for StateEstimate {
    fn from(m: &msg::StateEstimate) -> Self {
        Self {
            header: m.header.into(),
            position_m: m.position_m.into(),
            attitude: m.attitude.into(),
            velocity_body_m_s: m.velocity_body_m_s.into(),
            angular_velocity_body_rad_s: m.angular_velocity_body_rad_s.into(),
            gyro_bias_rad_s: m.gyro_bias_rad_s.into(),
            accel_bias_m_s2: m.accel_bias_m_s2.into(),
            position_std_m: m.position_std_m.into(),
            flags: m.flags,
        }
    }
}

impl From<&StateEstimate> for msg::StateEstimate {
    fn from(m: &StateEstimate) -> Self {
        Self {
            header: m.header.into(),
            position_m: m.position_m.into(),
            attitude: m.attitude.into(),
            velocity_body_m_s: m.velocity_body_m_s.into(),
            angular_velocity_body_rad_s: m.angular_velocity_body_rad_s.into(),
            gyro_bias_rad_s: m.gyro_bias_rad_s.into(),
            accel_bias_m_s2: m.accel_bias_m_s2.into(),
            position_std_m: m.position_std_m.into(),
            flags: m.flags,
            reserved: 0,
        }
    }
}

impl From<&msg::ActuatorCommand> for ActuatorCommand {
    fn from(m: &msg::ActuatorCommand) -> Self {
        Self {
            header: m.header.into(),
            thrust_n: m.thrust_n,
            torque_nm: m.torque_nm.into(),
            rotor_thrusts_n: m.rotor_thrusts_n.to_vec(),
            attitude_error_rad: m.attitude_error_rad,
            estimate_seq: m.estimate_seq,
            flags: m.flags,
        }
    }
}

impl From<&ActuatorCommand> for msg::ActuatorCommand {
    fn from(m: &ActuatorCommand) -> Self {
        let mut rotors = [0.0; 4];
        for (r, v) in rotors.iter_mut().zip(&m.rotor_thrusts_n) {
            *r = *v;
        }
        Self {
            header: m.header.into(),
            thrust_n: m.thrust_n,
            torque_nm: m.torque_nm.into(),
            rotor_thrusts_n: rotors,
            attitude_error_rad: m.attitude_error_rad,
            estimate_seq: m.estimate_seq,
            flags: m.flags,
            reserved: 0,
        }
    }
}

impl From<&msg::Status> for Status {
    fn from(m: &msg::Status) -> Self {
        Self {
            header: m.header.into(),
            process: m.process,
            mode: m.mode,
            clock: m.clock,
            pid: m.pid,
            received: m.received,
            rejected: m.rejected,
            lost: m.lost,
            late: m.late,
            deadline_misses: m.deadline_misses,
            failsafe_entries: m.failsafe_entries,
            published: m.published,
            max_latency_ns: m.max_latency_ns,
            sum_latency_ns: m.sum_latency_ns,
            stale_commands: m.stale_commands,
            skipped_deadlines: m.skipped_deadlines,
            process_name: m
                .process_kind()
                .map_or_else(|_| format!("unknown {}", m.process), |k| k.to_string()),
            mode_name: m
                .mode_kind()
                .map_or_else(|_| format!("unknown {}", m.mode), |k| k.to_string()),
        }
    }
}

/// One segment of a [`TrajectoryUpload`]: its duration and the coefficients `c_0 … c_9`
/// of each axis.
#[derive(Clone, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct TrajectorySegment {
    pub duration_s: f64,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub z: Vec<f64>,
    pub yaw: Vec<f64>,
}

/// `trajectory`: [`msg::TrajectoryUpload`] (only the segments in use).
#[derive(Clone, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct TrajectoryUpload {
    pub header: Header,
    pub id: u64,
    pub t0_ns: u64,
    pub armed: u32,
    pub n_segments: u32,
    pub segments: Vec<TrajectorySegment>,
}

impl From<&msg::TrajectoryUpload> for TrajectoryUpload {
    fn from(m: &msg::TrajectoryUpload) -> Self {
        Self {
            header: m.header.into(),
            id: m.id,
            t0_ns: m.t0_ns,
            armed: m.armed,
            n_segments: m.n_segments,
            segments: m
                .used_segments()
                .iter()
                .map(|s| TrajectorySegment {
                    duration_s: s.duration_s,
                    x: s.coefficients[0].to_vec(),
                    y: s.coefficients[1].to_vec(),
                    z: s.coefficients[2].to_vec(),
                    yaw: s.coefficients[3].to_vec(),
                })
                .collect(),
        }
    }
}

/// `mission`: [`msg::MissionStatus`] (the flight state also by name).
#[derive(Clone, Debug, Default, PartialEq, Encode, serde::Serialize)]
pub struct MissionStatus {
    pub header: Header,
    pub state: u32,
    pub armed: u32,
    pub trajectory_id: u64,
    pub accepted: u64,
    pub refused: u64,
    pub state_name: String,
}

impl From<&msg::MissionStatus> for MissionStatus {
    fn from(m: &msg::MissionStatus) -> Self {
        Self {
            header: m.header.into(),
            state: m.state,
            armed: m.armed,
            trajectory_id: m.trajectory_id,
            accepted: m.accepted,
            refused: m.refused,
            state_name: m
                .flight_mode()
                .map_or_else(|_| format!("unknown {}", m.state), |k| k.to_string()),
        }
    }
}
