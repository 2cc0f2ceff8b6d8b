//! The message contract of the process stack: one `#[repr(C)]`, fixed-size,
//! self-contained type per topic, shared by every publisher and subscriber
//! (iceoryx2 compares type name, size and alignment when a port connects).
//!
//! | type               | topic      | content                                                   |
//! |--------------------|------------|-----------------------------------------------------------|
//! | [`VehicleTruth`]   | `truth`    | plant state at a tick, achieved wrench, specific force    |
//! | [`ImuSample`]      | `imu`      | gyro, accelerometer, AHRS attitude (validity flag)        |
//! | [`PoseFix`]        | `pose`     | a position fix and the (past) time it was measured at     |
//! | [`StateEstimate`]  | `estimate` | the estimator's state, biases, position std               |
//! | [`ActuatorCommand`]| `command`  | collective thrust, body torque, optional rotor thrusts    |
//! | [`Status`]         | `status`   | heartbeat of every process: mode and counters             |
//! | [`RunControl`]     | `control`  | launcher to plant: start                                  |
//!
//! Conventions: SI units (the unit is the field name's suffix), NED world frame,
//! FRD body frame, attitude `R` maps body to world and travels as a unit
//! quaternion [`Quaternion`] `{w, x, y, z}` (never a bare array: nalgebra
//! takes `(w, i, j, k)` but stores `[i, j, k, w]`).
//!
//! Every message starts with a [`Header`]: a per-publisher sequence number
//! (gaps are lost messages), the truth tick the content derives from (and its
//! simulated time `tick · dt`, in ns), and the `CLOCK_MONOTONIC` time it was
//! published (ns, shared by all processes of one host), so every hop can be
//! measured. Flags and modes are `u32` (no implicit padding, no `bool` read
//! from foreign memory) with typed accessors on the Rust side.
//!
//! The type names carry the contract version (`se3::VehicleTruth/1`): a
//! process built against another layout fails at `open()` with
//! `IncompatibleTypes` instead of misreading memory; the services also carry a
//! `contract_version` attribute (see [`crate::topics`]).
//!
//! Every type has `validate()`: finite and within the physical ranges of
//! [`limits`], returning the offending field in an [`Invalid`]. Receivers
//! reject (count, log, never apply) a message that fails it.

use iceoryx2::prelude::ZeroCopySend;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::state::{RigidBodyState, Wrench};
use crate::topics::Topic;

/// Version of this contract; part of every type name and a service attribute.
pub const CONTRACT_VERSION: u32 = 6;

/// Physical ranges outside of which a message is rejected.
pub mod limits {
    /// Largest position component, m (NED).
    pub const POSITION_M: f64 = 1.0e5;
    /// Largest linear velocity component, m/s.
    pub const VELOCITY_M_S: f64 = 200.0;
    /// Largest angular rate component, rad/s (a 2000 °/s MEMS gyro's full scale).
    pub const ANGULAR_VELOCITY_RAD_S: f64 = 35.0;
    /// Largest specific-force component, m/s² (a 16 g accelerometer's full scale).
    pub const SPECIFIC_FORCE_M_S2: f64 = 160.0;
    /// Largest specific-force component of the plant's truth, m/s²: 10x, since a
    /// touch-down's impulse, averaged over one period, exceeds an accelerometer's range.
    pub const TRUTH_SPECIFIC_FORCE_M_S2: f64 = 10.0 * SPECIFIC_FORCE_M_S2;
    /// Largest collective thrust, N.
    pub const THRUST_N: f64 = 200.0;
    /// Largest torque component, N m.
    pub const TORQUE_NM: f64 = 20.0;
    /// Largest rotor thrust, N.
    pub const ROTOR_THRUST_N: f64 = 50.0;
    /// Largest bias component of the estimate (gyro rad/s, accelerometer m/s²).
    pub const BIAS: f64 = 10.0;
    /// Largest position standard deviation of an estimate or a fix, m.
    pub const POSITION_STD_M: f64 = 1.0e4;
    /// Tolerance on the norm of an attitude quaternion.
    pub const QUATERNION_NORM_TOLERANCE: f64 = 1.0e-6;
    /// Largest attitude error reported by a command, rad (π, with round-off).
    pub const ATTITUDE_ERROR_RAD: f64 = 3.2;
}

/// Why a message was rejected; names the field.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Invalid {
    NonFinite {
        field: &'static str,
    },
    OutOfRange {
        field: &'static str,
        value: f64,
        limit: f64,
    },
    NotUnitQuaternion {
        field: &'static str,
        norm: f64,
    },
    UnknownValue {
        field: &'static str,
        value: u32,
    },
    Inconsistent {
        field: &'static str,
        reason: &'static str,
    },
}

impl core::fmt::Display for Invalid {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Invalid::NonFinite { field } => write!(f, "{field} is not finite"),
            Invalid::OutOfRange {
                field,
                value,
                limit,
            } => write!(f, "{field} = {value} is out of range (limit {limit})"),
            Invalid::NotUnitQuaternion { field, norm } => {
                write!(f, "{field} is not a unit quaternion (norm {norm})")
            }
            Invalid::UnknownValue { field, value } => {
                write!(f, "{field} has the unknown value {value}")
            }
            Invalid::Inconsistent { field, reason } => {
                write!(f, "{field} is inconsistent: {reason}")
            }
        }
    }
}

impl std::error::Error for Invalid {}

fn check_scalar(field: &'static str, value: f64, limit: f64) -> Result<(), Invalid> {
    if !value.is_finite() {
        return Err(Invalid::NonFinite { field });
    }
    if value.abs() > limit {
        return Err(Invalid::OutOfRange {
            field,
            value,
            limit,
        });
    }
    Ok(())
}

fn check_range(field: &'static str, value: f64, min: f64, max: f64) -> Result<(), Invalid> {
    if !value.is_finite() {
        return Err(Invalid::NonFinite { field });
    }
    if value < min {
        return Err(Invalid::OutOfRange {
            field,
            value,
            limit: min,
        });
    }
    if value > max {
        return Err(Invalid::OutOfRange {
            field,
            value,
            limit: max,
        });
    }
    Ok(())
}

/// A 3-vector of `f64` (units and frame given by the field that holds it).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::Vec3/4")]
pub struct Vec3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Vec3 {
    pub const ZERO: Vec3 = Vec3 {
        x: 0.0,
        y: 0.0,
        z: 0.0,
    };

    pub fn new(x: f64, y: f64, z: f64) -> Self {
        Self { x, y, z }
    }

    /// Finite and every component within `±limit`.
    pub fn check(&self, field: &'static str, limit: f64) -> Result<(), Invalid> {
        for v in [self.x, self.y, self.z] {
            check_scalar(field, v, limit)?;
        }
        Ok(())
    }
}

impl From<Vector3<f64>> for Vec3 {
    fn from(v: Vector3<f64>) -> Self {
        Self {
            x: v.x,
            y: v.y,
            z: v.z,
        }
    }
}

impl From<Vec3> for Vector3<f64> {
    fn from(v: Vec3) -> Self {
        Vector3::new(v.x, v.y, v.z)
    }
}

/// A unit quaternion `w + x i + y j + z k` (Hamilton), rotating body (FRD) to world (NED).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("se3::Quaternion/6")]
pub struct Quaternion {
    pub w: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Quaternion {
    pub const IDENTITY: Quaternion = Quaternion {
        w: 1.0,
        x: 0.0,
        y: 0.0,
        z: 0.0,
    };

    /// The quaternion of a rotation matrix (re-normalised, so a matrix that is
    /// orthonormal to round-off gives a unit quaternion).
    pub fn from_rotation_matrix(r: &Matrix3<f64>) -> Self {
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
        Self::from(UnitQuaternion::new_normalize(q.into_inner()))
    }

    /// The rotation matrix (body to world).
    pub fn to_rotation_matrix(&self) -> Matrix3<f64> {
        self.to_unit_quaternion().to_rotation_matrix().into_inner()
    }

    /// As nalgebra's unit quaternion (normalised).
    pub fn to_unit_quaternion(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::new_normalize(nalgebra::Quaternion::new(self.w, self.x, self.y, self.z))
    }

    pub fn norm(&self) -> f64 {
        (self.w * self.w + self.x * self.x + self.y * self.y + self.z * self.z).sqrt()
    }

    /// Finite and of unit norm.
    pub fn check(&self, field: &'static str) -> Result<(), Invalid> {
        for v in [self.w, self.x, self.y, self.z] {
            if !v.is_finite() {
                return Err(Invalid::NonFinite { field });
            }
        }
        let norm = self.norm();
        if (norm - 1.0).abs() > limits::QUATERNION_NORM_TOLERANCE {
            return Err(Invalid::NotUnitQuaternion { field, norm });
        }
        Ok(())
    }
}

impl From<UnitQuaternion<f64>> for Quaternion {
    fn from(q: UnitQuaternion<f64>) -> Self {
        Self {
            w: q.w,
            x: q.i,
            y: q.j,
            z: q.k,
        }
    }
}

/// The first field of every message.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("se3::Header/6")]
pub struct Header {
    /// Per-publisher sequence number, +1 per message; a gap is a lost message.
    pub seq: u64,
    /// Index of the truth tick the content derives from (tick 0 = t 0).
    pub tick: u64,
    /// Simulated time of that tick, ns (`tick · dt`, the run's time base).
    pub sample_time_ns: u64,
    /// `CLOCK_MONOTONIC` when published, ns.
    pub publish_time_ns: u64,
}

impl Header {
    /// The sample time in seconds.
    pub fn sample_time_s(&self) -> f64 {
        self.sample_time_ns as f64 * 1e-9
    }
}

/// What every message type offers the generic plumbing of the node runtime (`se3-node`).
pub trait Message: ZeroCopySend + Copy + core::fmt::Debug + Send + 'static {
    /// The topic that carries this type.
    const TOPIC: Topic;
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
    /// Finite and in range; the first offending field otherwise.
    fn validate(&self) -> Result<(), Invalid>;
}

macro_rules! impl_message {
    ($t:ty, $topic:expr) => {
        impl Message for $t {
            const TOPIC: Topic = $topic;
            fn header(&self) -> &Header {
                &self.header
            }
            fn header_mut(&mut self) -> &mut Header {
                &mut self.header
            }
            fn validate(&self) -> Result<(), Invalid> {
                <$t>::validate(self)
            }
        }
    };
}

/// Bit flags of [`VehicleTruth::flags`].
pub mod truth_flags {
    /// The plant is in its command-timeout failsafe (the applied wrench is the failsafe's).
    pub const FAILSAFE: u32 = 1 << 0;
    /// The last command was non-finite and the plant applied zero thrust/torque instead.
    pub const COMMAND_REJECTED: u32 = 1 << 1;
    /// The mixer saturated in the step that led to this state.
    pub const SATURATED: u32 = 1 << 2;
    /// The command applied over the last step was not derived from the previous tick (held longer).
    pub const STALE_COMMAND: u32 = 1 << 3;
    /// The vehicle rests on the ground (`[plant.ground]`: the normal force holds it).
    pub const ON_GROUND: u32 = 1 << 4;
    /// Every defined bit.
    pub const ALL: u32 = FAILSAFE | COMMAND_REJECTED | SATURATED | STALE_COMMAND | ON_GROUND;
}

/// `truth`: the plant's true state at tick `header.tick`, 500 Hz.
///
/// `achieved_*`, `rotor_thrusts_n`, `specific_force_body_m_s2` and the flags
/// describe the step that *ended* at this tick (`[t_k-1, t_k]`); at tick 0 they
/// describe the rotors' initial state (hover thrust `m g / 4` each).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::VehicleTruth/6")]
pub struct VehicleTruth {
    pub header: Header,
    /// Position ρ, NED, m.
    pub position_m: Vec3,
    /// Attitude R, body FRD to NED.
    pub attitude: Quaternion,
    /// Body velocity ν, FRD, m/s.
    pub velocity_body_m_s: Vec3,
    /// Body angular velocity ω, FRD, rad/s.
    pub angular_velocity_body_rad_s: Vec3,
    /// What an ideal accelerometer measures, FRD, m/s²: `Rᵀ(a − g e3)`.
    pub specific_force_body_m_s2: Vec3,
    /// Collective thrust the rotors produced, N (along body −z).
    pub achieved_thrust_n: f64,
    /// Body torque the rotors produced, FRD, N m.
    pub achieved_torque_nm: Vec3,
    /// Rotor thrusts, N (PX4 quad-X order). With the ideal actuator (limits
    /// off) they are the mixer's exact inverse of the wrench and may be
    /// negative; with limits on they lie in `[min, max]`.
    pub rotor_thrusts_n: [f64; 4],
    /// `header.seq` of the command applied over the last step (`u64::MAX`: none yet).
    pub applied_command_seq: u64,
    /// `header.tick` of that command (`u64::MAX`: none yet).
    pub applied_command_tick: u64,
    /// [`truth_flags`].
    pub flags: u32,
    pub reserved: u32,
}

impl VehicleTruth {
    /// The rigid-body state.
    pub fn state(&self) -> RigidBodyState {
        RigidBodyState {
            rho: self.position_m.into(),
            r: self.attitude.to_rotation_matrix(),
            nu: self.velocity_body_m_s.into(),
            omega: self.angular_velocity_body_rad_s.into(),
        }
    }

    /// Writes the rigid-body state.
    pub fn set_state(&mut self, s: &RigidBodyState) {
        self.position_m = s.rho.into();
        self.attitude = Quaternion::from_rotation_matrix(&s.r);
        self.velocity_body_m_s = s.nu.into();
        self.angular_velocity_body_rad_s = s.omega.into();
    }

    /// The wrench the rotors produced over the last step.
    pub fn achieved(&self) -> Wrench {
        Wrench {
            f: self.achieved_thrust_n,
            tau: self.achieved_torque_nm.into(),
        }
    }

    pub fn has_flag(&self, flag: u32) -> bool {
        self.flags & flag != 0
    }

    pub fn validate(&self) -> Result<(), Invalid> {
        self.position_m
            .check("truth.position_m", limits::POSITION_M)?;
        self.attitude.check("truth.attitude")?;
        self.velocity_body_m_s
            .check("truth.velocity_body_m_s", limits::VELOCITY_M_S)?;
        // The plant's truth may tumble faster than a gyro measures; allow 10x.
        self.angular_velocity_body_rad_s.check(
            "truth.angular_velocity_body_rad_s",
            10.0 * limits::ANGULAR_VELOCITY_RAD_S,
        )?;
        self.specific_force_body_m_s2.check(
            "truth.specific_force_body_m_s2",
            limits::TRUTH_SPECIFIC_FORCE_M_S2,
        )?;
        check_range(
            "truth.achieved_thrust_n",
            self.achieved_thrust_n,
            0.0,
            limits::THRUST_N,
        )?;
        self.achieved_torque_nm
            .check("truth.achieved_torque_nm", limits::TORQUE_NM)?;
        for f in self.rotor_thrusts_n {
            // Signed: the ideal (unlimited) actuator's inverse mix can ask a rotor to push.
            check_range(
                "truth.rotor_thrusts_n",
                f,
                -limits::ROTOR_THRUST_N,
                limits::ROTOR_THRUST_N,
            )?;
        }
        if self.flags & !truth_flags::ALL != 0 {
            return Err(Invalid::UnknownValue {
                field: "truth.flags",
                value: self.flags,
            });
        }
        Ok(())
    }
}
impl_message!(VehicleTruth, Topic::Truth);

/// Bit flags of [`ImuSample::flags`].
pub mod imu_flags {
    /// `attitude` holds a fresh AHRS attitude measured at `attitude_time_ns`.
    pub const ATTITUDE_VALID: u32 = 1 << 0;
    pub const ALL: u32 = ATTITUDE_VALID;
}

/// `imu`: one inertial sample at tick `header.tick` (500 Hz), plus the
/// onboard AHRS attitude when one is due (its own, lower rate).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::ImuSample/6")]
pub struct ImuSample {
    pub header: Header,
    /// Measured body angular rate, FRD, rad/s.
    pub gyro_rad_s: Vec3,
    /// Measured specific force, FRD, m/s² (≈ −g e3 at rest, level).
    pub accel_m_s2: Vec3,
    /// AHRS attitude, body FRD to NED (meaningful only with `ATTITUDE_VALID`).
    pub attitude: Quaternion,
    /// When the AHRS attitude was measured (run time base), ns.
    pub attitude_time_ns: u64,
    /// [`imu_flags`].
    pub flags: u32,
    pub reserved: u32,
}

impl ImuSample {
    pub fn attitude_valid(&self) -> bool {
        self.flags & imu_flags::ATTITUDE_VALID != 0
    }

    pub fn validate(&self) -> Result<(), Invalid> {
        self.gyro_rad_s
            .check("imu.gyro_rad_s", limits::ANGULAR_VELOCITY_RAD_S)?;
        self.accel_m_s2
            .check("imu.accel_m_s2", limits::SPECIFIC_FORCE_M_S2)?;
        if self.flags & !imu_flags::ALL != 0 {
            return Err(Invalid::UnknownValue {
                field: "imu.flags",
                value: self.flags,
            });
        }
        if self.attitude_valid() {
            self.attitude.check("imu.attitude")?;
            if self.attitude_time_ns > self.header.sample_time_ns {
                return Err(Invalid::Inconsistent {
                    field: "imu.attitude_time_ns",
                    reason: "attitude measured after the sample time",
                });
            }
        }
        Ok(())
    }
}
impl_message!(ImuSample, Topic::Imu);

/// `pose`: a position fix published at tick `header.tick`, measured earlier
/// at `measured_time_ns` (0.1 s before in the paper's scenario), 100 Hz.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::PoseFix/6")]
pub struct PoseFix {
    pub header: Header,
    /// When the position was measured (run time base), ns; `≤ header.sample_time_ns`.
    pub measured_time_ns: u64,
    /// Measured position ρ, NED, m.
    pub position_m: Vec3,
    /// Standard deviation of the measurement noise per axis, m (0: exact).
    pub noise_std_m: f64,
}

impl PoseFix {
    pub fn measured_time_s(&self) -> f64 {
        self.measured_time_ns as f64 * 1e-9
    }

    pub fn validate(&self) -> Result<(), Invalid> {
        self.position_m
            .check("pose.position_m", limits::POSITION_M)?;
        check_range(
            "pose.noise_std_m",
            self.noise_std_m,
            0.0,
            limits::POSITION_STD_M,
        )?;
        if self.measured_time_ns > self.header.sample_time_ns {
            return Err(Invalid::Inconsistent {
                field: "pose.measured_time_ns",
                reason: "a fix cannot be measured after it is published",
            });
        }
        Ok(())
    }
}
impl_message!(PoseFix, Topic::Pose);

/// Bit flags of [`StateEstimate::flags`].
pub mod estimate_flags {
    /// The filter has had its first attitude and position fix: the whole state is valid.
    pub const INITIALIZED: u32 = 1 << 0;
    /// The estimate is the truth forwarded (estimator kind `passthrough`).
    pub const PASSTHROUGH: u32 = 1 << 1;
    /// The attitude and the angular velocity are valid (set from the first attitude on,
    /// also before the first position fix, when `INITIALIZED` is still clear).
    pub const ATTITUDE_VALID: u32 = 1 << 2;
    pub const ALL: u32 = INITIALIZED | PASSTHROUGH | ATTITUDE_VALID;
}

/// `estimate`: the full state the controller needs, at tick `header.tick`, 500 Hz.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::StateEstimate/6")]
pub struct StateEstimate {
    pub header: Header,
    /// Position ρ̂, NED, m.
    pub position_m: Vec3,
    /// Attitude R̂, body FRD to NED.
    pub attitude: Quaternion,
    /// Body velocity ν̂ = R̂ᵀ v̂, FRD, m/s.
    pub velocity_body_m_s: Vec3,
    /// Body angular velocity ω̂ = gyro − b̂_g, FRD, rad/s.
    pub angular_velocity_body_rad_s: Vec3,
    /// Gyro bias estimate, rad/s.
    pub gyro_bias_rad_s: Vec3,
    /// Accelerometer bias estimate, m/s².
    pub accel_bias_m_s2: Vec3,
    /// Position standard deviation per NED axis, m.
    pub position_std_m: Vec3,
    /// [`estimate_flags`].
    pub flags: u32,
    pub reserved: u32,
}

impl StateEstimate {
    pub fn state(&self) -> RigidBodyState {
        RigidBodyState {
            rho: self.position_m.into(),
            r: self.attitude.to_rotation_matrix(),
            nu: self.velocity_body_m_s.into(),
            omega: self.angular_velocity_body_rad_s.into(),
        }
    }

    pub fn set_state(&mut self, s: &RigidBodyState) {
        self.position_m = s.rho.into();
        self.attitude = Quaternion::from_rotation_matrix(&s.r);
        self.velocity_body_m_s = s.nu.into();
        self.angular_velocity_body_rad_s = s.omega.into();
    }

    pub fn initialized(&self) -> bool {
        self.flags & estimate_flags::INITIALIZED != 0
    }

    /// Fit to fly on: initialised, or the truth passed through.
    pub fn usable(&self) -> bool {
        self.flags & (estimate_flags::INITIALIZED | estimate_flags::PASSTHROUGH) != 0
    }

    /// The attitude and angular velocity can be flown on, the position perhaps not yet.
    pub fn attitude_usable(&self) -> bool {
        self.usable() || self.flags & estimate_flags::ATTITUDE_VALID != 0
    }

    pub fn validate(&self) -> Result<(), Invalid> {
        self.position_m
            .check("estimate.position_m", limits::POSITION_M)?;
        self.attitude.check("estimate.attitude")?;
        self.velocity_body_m_s
            .check("estimate.velocity_body_m_s", limits::VELOCITY_M_S)?;
        self.angular_velocity_body_rad_s.check(
            "estimate.angular_velocity_body_rad_s",
            10.0 * limits::ANGULAR_VELOCITY_RAD_S,
        )?;
        self.gyro_bias_rad_s
            .check("estimate.gyro_bias_rad_s", limits::BIAS)?;
        self.accel_bias_m_s2
            .check("estimate.accel_bias_m_s2", limits::BIAS)?;
        for v in [
            self.position_std_m.x,
            self.position_std_m.y,
            self.position_std_m.z,
        ] {
            check_range("estimate.position_std_m", v, 0.0, limits::POSITION_STD_M)?;
        }
        if self.flags & !estimate_flags::ALL != 0 {
            return Err(Invalid::UnknownValue {
                field: "estimate.flags",
                value: self.flags,
            });
        }
        Ok(())
    }
}
impl_message!(StateEstimate, Topic::Estimate);

/// Bit flags of [`ActuatorCommand::flags`].
pub mod command_flags {
    /// `rotor_thrusts_n` were computed by the publisher's mixer. `se3-controller`
    /// leaves it clear (the plant or the motor driver mixes the wrench).
    pub const ROTORS_VALID: u32 = 1 << 0;
    /// The controller's thrust hit its floor (f ≈ 0 guard).
    pub const THRUST_FLOOR_HIT: u32 = 1 << 1;
    /// Not computed by the tracking law: the controller holds `m̂ g` thrust and zero
    /// torque (estimate not initialized yet — with `[controller] attitude_before_fix`: no
    /// valid attitude yet — or the reference could not be evaluated).
    pub const HOLD: u32 = 1 << 2;
    /// The tracking law with its position loop open (only with `[controller]
    /// attitude_before_fix`): the estimate's attitude is valid but its position not yet
    /// (`estimate_flags::ATTITUDE_VALID` without `INITIALIZED`), so the law is evaluated
    /// as if position and velocity were on the reference: torque toward the reference's
    /// attitude, the law's thrust (which keeps its floor `f > 0`), the integrators held
    /// at zero.
    pub const ATTITUDE_ONLY: u32 = 1 << 5;
    /// Not a tracking command: published by the controller's failsafe ladder
    /// (no fresh estimate; `header.tick` extrapolated on the wall clock from the
    /// last estimate's). Thrust `m̂ g` (hold), `descend_thrust_ratio · m̂ g`
    /// (descend) or zero (motors off), always zero torque. See docs/failsafe.md.
    pub const FAILSAFE: u32 = 1 << 3;
    /// The commander's intent is disarmed: zero thrust and torque; a driver disarms its
    /// vehicle's motors (MAVLink: `SAFETY_ARMED` cleared).
    pub const DISARMED: u32 = 1 << 4;
    pub const ALL: u32 =
        ROTORS_VALID | THRUST_FLOOR_HIT | HOLD | FAILSAFE | DISARMED | ATTITUDE_ONLY;
}

/// `command`: the actuator command derived from estimate `header.tick`, one
/// per estimate (500 Hz). Exactly one publisher (the controller).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::ActuatorCommand/6")]
pub struct ActuatorCommand {
    pub header: Header,
    /// Collective thrust f ≥ 0, N, along body −z.
    pub thrust_n: f64,
    /// Body torque τ, FRD, N m.
    pub torque_nm: Vec3,
    /// Rotor thrusts, N, PX4 quad-X order (only with `ROTORS_VALID`).
    pub rotor_thrusts_n: [f64; 4],
    /// Diagnostic: the controller's attitude error `|log R_e|`, rad.
    pub attitude_error_rad: f64,
    /// `header.seq` of the estimate this command was computed from.
    pub estimate_seq: u64,
    /// [`command_flags`].
    pub flags: u32,
    pub reserved: u32,
}

impl ActuatorCommand {
    pub fn wrench(&self) -> Wrench {
        Wrench {
            f: self.thrust_n,
            tau: self.torque_nm.into(),
        }
    }

    pub fn set_wrench(&mut self, w: &Wrench) {
        self.thrust_n = w.f;
        self.torque_nm = w.tau.into();
    }

    pub fn has_flag(&self, flag: u32) -> bool {
        self.flags & flag != 0
    }

    pub fn validate(&self) -> Result<(), Invalid> {
        check_range("command.thrust_n", self.thrust_n, 0.0, limits::THRUST_N)?;
        self.torque_nm
            .check("command.torque_nm", limits::TORQUE_NM)?;
        if self.flags & !command_flags::ALL != 0 {
            return Err(Invalid::UnknownValue {
                field: "command.flags",
                value: self.flags,
            });
        }
        if self.has_flag(command_flags::ROTORS_VALID) {
            for f in self.rotor_thrusts_n {
                check_range("command.rotor_thrusts_n", f, 0.0, limits::ROTOR_THRUST_N)?;
            }
        }
        check_range(
            "command.attitude_error_rad",
            self.attitude_error_rad,
            0.0,
            limits::ATTITUDE_ERROR_RAD,
        )?;
        Ok(())
    }
}
impl_message!(ActuatorCommand, Topic::Command);

macro_rules! u32_enum {
    ($(#[$m:meta])* $name:ident, $field:literal { $($(#[$vm:meta])* $v:ident = $n:literal => $s:literal),+ $(,)? }) => {
        $(#[$m])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        #[repr(u32)]
        pub enum $name { $($(#[$vm])* $v = $n),+ }

        impl $name {
            pub const ALL: &'static [$name] = &[$($name::$v),+];
            /// Lower-case name (logs, CLI).
            pub fn as_str(self) -> &'static str {
                match self { $($name::$v => $s),+ }
            }
        }

        impl TryFrom<u32> for $name {
            type Error = Invalid;
            fn try_from(value: u32) -> Result<Self, Invalid> {
                match value {
                    $($n => Ok($name::$v),)+
                    _ => Err(Invalid::UnknownValue { field: $field, value }),
                }
            }
        }

        impl From<$name> for u32 {
            fn from(v: $name) -> u32 { v as u32 }
        }

        impl core::fmt::Display for $name {
            fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str(self.as_str())
            }
        }
    };
}

u32_enum!(
    /// Which process sent a [`Status`].
    ProcessKind, "status.process" {
        Plant = 1 => "plant",
        Sensors = 2 => "sensors",
        Estimator = 3 => "estimator",
        Controller = 4 => "controller",
        Launcher = 5 => "launcher",
        /// Anything else (a test probe, a baseline peer).
        Other = 6 => "other",
        /// A hardware or external-simulator driver in place of `se3-plant` +
        /// `se3-sensors` (publishes `imu` and `pose`, subscribes `command`).
        Driver = 7 => "driver",
        /// The flight state machine (`se3-commander`).
        Commander = 8 => "commander",
        /// The Zenoh bridge (`se3-bridge`): telemetry and operator requests off the host.
        Bridge = 9 => "bridge",
    }
);

impl ProcessKind {
    /// The executable that implements it (`se3-plant`, ...).
    pub fn executable(self) -> &'static str {
        match self {
            ProcessKind::Plant => "se3-plant",
            ProcessKind::Sensors => "se3-sensors",
            ProcessKind::Estimator => "se3-estimator",
            ProcessKind::Controller => "se3-controller",
            ProcessKind::Launcher => "se3",
            ProcessKind::Other => "other",
            ProcessKind::Driver => "driver",
            ProcessKind::Commander => "se3-commander",
            ProcessKind::Bridge => "se3-bridge",
        }
    }
}

u32_enum!(
    /// The life cycle of a process, as reported in its [`Status`].
    Mode, "status.mode" {
        /// Services open, waiting for peers or for the start.
        Starting = 1 => "starting",
        Running = 2 => "running",
        /// Plant: command timeout, the failsafe wrench is applied.
        Failsafe = 3 => "failsafe",
        /// Plant: the configured duration is reached; idling until stopped.
        Finished = 4 => "finished",
        /// Shutting down (last status of a process).
        Stopped = 5 => "stopped",
        /// An input peer is silent beyond its deadline.
        PeerLost = 6 => "peer_lost",
        /// Controller failsafe ladder, step 1: the estimate is stale; holding the
        /// last attitude with hover thrust.
        Hold = 7 => "hold",
        /// Controller failsafe ladder, step 2: descending (thrust below hover, level).
        Descend = 8 => "descend",
        /// Controller failsafe ladder, step 3 (and a driver's own failsafe end): motors off.
        MotorsOff = 9 => "motors_off",
        /// Estimator: the position/velocity estimate is not confirmed by the fixes (declared
        /// diverged, re-initialised from the fixes, or the accelerometer clipped); estimates
        /// are still published.
        Degraded = 10 => "degraded",
    }
);

u32_enum!(
    /// How the plant's clock advances.
    ClockMode, "status.clock" {
        /// The plant ticks on the wall clock every period (absolute deadlines).
        Realtime = 1 => "realtime",
        /// The plant advances tick k only when command k arrived.
        Lockstep = 2 => "lockstep",
    }
);

/// `status`: a heartbeat of every process (about 10 Hz wall time, plus one
/// when the mode changes and a last one on shutdown). Counters are totals
/// since start.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::Status/6")]
pub struct Status {
    /// `tick` = the last tick the process handled.
    pub header: Header,
    /// [`ProcessKind`].
    pub process: u32,
    /// [`Mode`].
    pub mode: u32,
    /// [`ClockMode`].
    pub clock: u32,
    /// Operating-system process id.
    pub pid: u32,
    /// Valid input messages received.
    pub received: u64,
    /// Input messages rejected by `validate()` (never applied). A driver: also
    /// the device messages it refused (`driver::DriverPorts::device_input_rejected`).
    pub rejected: u64,
    /// Input messages lost (gaps in the sequence numbers).
    pub lost: u64,
    /// Plant: ticks that woke later than the late threshold. Others: inputs
    /// that arrived for an older tick than one already handled.
    pub late: u64,
    /// Input deadlines missed (a peer silent beyond its deadline).
    pub deadline_misses: u64,
    /// Plant: times the command-timeout failsafe was entered.
    pub failsafe_entries: u64,
    /// Plant: ticks published. Others: outputs published.
    pub published: u64,
    /// Plant, realtime: largest wake-up latency after a tick deadline, ns.
    pub max_latency_ns: u64,
    /// Plant, realtime: sum of the wake-up latencies, ns (mean = sum / published).
    pub sum_latency_ns: u64,
    /// Plant: ticks at which the command applied was older than the previous tick.
    pub stale_commands: u64,
    /// Plant, realtime: tick deadlines skipped because the loop fell more than
    /// 50 periods (100 ms at 500 Hz) behind, e.g. while the host stalled the VM;
    /// the schedule is then re-anchored instead of running the missed ticks back to back.
    /// A driver: ticks skipped when its device clock re-anchored after a stall
    /// (`driver::DriverPorts::reanchored`).
    pub skipped_deadlines: u64,
    /// Estimator: accelerometer samples at full scale (clipped), taken with raised process noise.
    pub saturated_imu_samples: u64,
    /// Estimator: times the estimate was declared diverged (consecutive fixes failing the
    /// innovation gate).
    pub estimator_divergences: u64,
    /// Estimator: divergences that ended with the fixes confirming the estimate again;
    /// `estimator_divergences > estimator_recoveries` means it is diverged now.
    pub estimator_recoveries: u64,
    /// Estimator: re-initialisations of position and velocity from the fixes, plus position
    /// resets to a fix after `estimator.position_reset_timeout_s` of gated fixes.
    pub estimator_resets: u64,
}

impl Status {
    pub fn process_kind(&self) -> Result<ProcessKind, Invalid> {
        ProcessKind::try_from(self.process)
    }

    pub fn mode_kind(&self) -> Result<Mode, Invalid> {
        Mode::try_from(self.mode)
    }

    pub fn validate(&self) -> Result<(), Invalid> {
        self.process_kind()?;
        self.mode_kind()?;
        ClockMode::try_from(self.clock)?;
        Ok(())
    }
}
impl_message!(Status, Topic::Status);

u32_enum!(
    /// What a [`RunControl`] asks for.
    ControlCommand, "control.command" {
        /// Start ticking (the plant waits for it when launched with `--wait-for-start`).
        Start = 1 => "start",
        /// The launcher has recorded every tick up to `tick`: in lockstep the
        /// plant stays at most [`RECORDER_WINDOW_TICKS`] ahead of it, so the
        /// recording is complete however slow the recorder is scheduled.
        Progress = 2 => "progress",
    }
);

/// How far (ticks) a lockstep plant may run ahead of the launcher's recording.
pub const RECORDER_WINDOW_TICKS: u64 = 4096;

/// `control`: launcher to plant: `Start`, then `Progress`; shutdown is by signal.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::RunControl/6")]
pub struct RunControl {
    pub header: Header,
    /// [`ControlCommand`].
    pub command: u32,
    pub reserved: u32,
    /// `Progress`: the last tick recorded without a gap.
    pub tick: u64,
}

impl RunControl {
    pub fn validate(&self) -> Result<(), Invalid> {
        ControlCommand::try_from(self.command)?;
        Ok(())
    }
}
impl_message!(RunControl, Topic::Control);

// ---------------------------------------------------------------------------
// Missions: the commander's references and state, the operator's requests
// ---------------------------------------------------------------------------

/// Largest number of segments of a [`TrajectoryUpload`].
pub const TRAJECTORY_MAX_SEGMENTS: usize = 32;
/// Coefficients per axis of a [`TrajectorySegment`] (degree 9).
pub const TRAJECTORY_COEFFICIENTS: usize = 10;
/// Longest segment accepted, s (a hold at the end of a mission lasts up to an hour).
pub const TRAJECTORY_MAX_SEGMENT_S: f64 = 3600.0;

/// One segment of a piecewise-polynomial reference: per axis (`x, y, z` NED in m, then the
/// heading `ψ` in rad) the coefficients `c_0 … c_9` of `p(s) = Σ c_i sⁱ` in the normalised
/// time `s = (t − t_k) / duration_s ∈ [0, 1]` (docs/controller-math.md, "Piecewise-polynomial
/// references").
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::TrajectorySegment/6")]
pub struct TrajectorySegment {
    /// Duration, s (> 0).
    pub duration_s: f64,
    /// `[x, y, z, ψ]`, each `c_0 … c_9`.
    pub coefficients: [[f64; TRAJECTORY_COEFFICIENTS]; 4],
}

/// `trajectory`: commander to controller: what to fly from `t0_ns` on (on the stack's time
/// base, `tick · dt`): armed (fly the reference) or disarmed (zero thrust at the actuator),
/// and the reference as `n_segments` polynomial segments from `t0_ns`; before the first
/// segment's start and after the last one's end the reference holds its end points at rest.
/// Published when the intent changes; exactly one publisher (the commander). The controller
/// switches at the first tick at or after `t0_ns`; ids increase by one per intent.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::TrajectoryUpload/6")]
pub struct TrajectoryUpload {
    pub header: Header,
    /// The commander's id of this intent (1, 2, …).
    pub id: u64,
    /// When the controller switches to it, ns on the stack's time base.
    pub t0_ns: u64,
    /// 1: armed (fly the reference), 0: disarmed (zero thrust).
    pub armed: u32,
    /// Segments used, 1 ..= [`TRAJECTORY_MAX_SEGMENTS`].
    pub n_segments: u32,
    pub segments: [TrajectorySegment; TRAJECTORY_MAX_SEGMENTS],
}

impl TrajectoryUpload {
    /// The segments in use.
    pub fn used_segments(&self) -> &[TrajectorySegment] {
        &self.segments[..(self.n_segments as usize).min(TRAJECTORY_MAX_SEGMENTS)]
    }

    pub fn validate(&self) -> Result<(), Invalid> {
        if self.armed > 1 {
            return Err(Invalid::UnknownValue {
                field: "trajectory.armed",
                value: self.armed,
            });
        }
        if self.n_segments == 0 || self.n_segments as usize > TRAJECTORY_MAX_SEGMENTS {
            return Err(Invalid::OutOfRange {
                field: "trajectory.n_segments",
                value: f64::from(self.n_segments),
                limit: TRAJECTORY_MAX_SEGMENTS as f64,
            });
        }
        for s in self.used_segments() {
            check_range(
                "trajectory.segments.duration_s",
                s.duration_s,
                1e-6,
                TRAJECTORY_MAX_SEGMENT_S,
            )?;
            for c in s.coefficients.iter().flatten() {
                check_scalar("trajectory.segments.coefficients", *c, limits::POSITION_M)?;
            }
        }
        Ok(())
    }
}
impl_message!(TrajectoryUpload, Topic::Trajectory);

u32_enum!(
    /// The commander's flight state, as published in [`MissionStatus`].
    FlightMode, "mission.state" {
        /// On the ground, zero thrust.
        Disarmed = 1 => "disarmed",
        /// On the ground, armed: the controller holds the vehicle where it stands.
        Armed = 2 => "armed",
        TakingOff = 3 => "taking_off",
        /// At rest in the air.
        Holding = 4 => "holding",
        /// Flying a trajectory (goto, waypoints).
        Flying = 5 => "flying",
        Landing = 6 => "landing",
        /// On the ground after a landing (disarmed next).
        Landed = 7 => "landed",
        /// Emergency stop: zero thrust, latched until a disarm at rest.
        Emergency = 8 => "emergency",
    }
);

/// `mission`: the commander's state: after every estimate it handles in lockstep (the
/// controller waits for it, so a mission flies deterministically), in realtime at the
/// status rate and on every change.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::MissionStatus/6")]
pub struct MissionStatus {
    /// `tick`: the last estimate's tick the commander has handled.
    pub header: Header,
    /// [`FlightMode`].
    pub state: u32,
    /// 1: the current intent is armed.
    pub armed: u32,
    /// Id of the newest [`TrajectoryUpload`] published (0: none yet).
    pub trajectory_id: u64,
    /// Operator requests accepted and refused so far.
    pub accepted: u64,
    pub refused: u64,
}

impl MissionStatus {
    pub fn flight_mode(&self) -> Result<FlightMode, Invalid> {
        FlightMode::try_from(self.state)
    }

    pub fn validate(&self) -> Result<(), Invalid> {
        self.flight_mode()?;
        if self.armed > 1 {
            return Err(Invalid::UnknownValue {
                field: "mission.armed",
                value: self.armed,
            });
        }
        Ok(())
    }
}
impl_message!(MissionStatus, Topic::Mission);

u32_enum!(
    /// What an [`OperatorRequest`] asks the commander for.
    RequestKind, "request.kind" {
        Arm = 1 => "arm",
        /// Take off to `height_m` above the ground.
        Takeoff = 2 => "takeoff",
        /// Fly to `position_m` (and `yaw_rad` when `has_yaw`).
        Goto = 3 => "goto",
        /// Fly through `waypoints[..n_waypoints]`.
        Waypoints = 4 => "waypoints",
        Hold = 5 => "hold",
        Land = 6 => "land",
        Disarm = 7 => "disarm",
        /// Emergency stop: zero thrust at once, in any state.
        Estop = 8 => "estop",
    }
);

/// Largest number of waypoints of an [`OperatorRequest`].
pub const REQUEST_MAX_WAYPOINTS: usize = 32;

/// One waypoint of an [`OperatorRequest`].
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::RequestWaypoint/6")]
pub struct RequestWaypoint {
    /// NED, m.
    pub position_m: Vec3,
    /// Heading there, rad (only with `has_yaw`).
    pub yaw_rad: f64,
    /// Time to stand still there, s (≥ 0).
    pub hold_s: f64,
    /// 1: `yaw_rad` is given.
    pub has_yaw: u32,
    pub reserved: u32,
}

/// The operator's request to the commander (`se3 cmd`, a ground-station bridge), on the
/// request-response service `operator`; answered by one [`RequestReply`].
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("se3::OperatorRequest/6")]
pub struct OperatorRequest {
    pub header: Header,
    /// [`RequestKind`].
    pub kind: u32,
    /// `Goto`: 1 when `yaw_rad` is given.
    pub has_yaw: u32,
    /// `Takeoff`: height above the ground, m.
    pub height_m: f64,
    /// `Goto`: target, NED, m.
    pub position_m: Vec3,
    /// `Goto`: heading, rad.
    pub yaw_rad: f64,
    /// `Goto`/`Waypoints`: cruise speed and acceleration, m/s and m/s² (0: the commander's default).
    pub speed_m_s: f64,
    pub acceleration_m_s2: f64,
    /// `Waypoints`: count used.
    pub n_waypoints: u32,
    pub reserved: u32,
    pub waypoints: [RequestWaypoint; REQUEST_MAX_WAYPOINTS],
}

impl OperatorRequest {
    pub fn request_kind(&self) -> Result<RequestKind, Invalid> {
        RequestKind::try_from(self.kind)
    }

    /// The waypoints in use.
    pub fn used_waypoints(&self) -> &[RequestWaypoint] {
        &self.waypoints[..(self.n_waypoints as usize).min(REQUEST_MAX_WAYPOINTS)]
    }

    pub fn validate(&self) -> Result<(), Invalid> {
        let kind = self.request_kind()?;
        check_scalar("request.height_m", self.height_m, limits::POSITION_M)?;
        self.position_m
            .check("request.position_m", limits::POSITION_M)?;
        check_scalar("request.yaw_rad", self.yaw_rad, 100.0)?;
        check_range(
            "request.speed_m_s",
            self.speed_m_s,
            0.0,
            limits::VELOCITY_M_S,
        )?;
        check_range(
            "request.acceleration_m_s2",
            self.acceleration_m_s2,
            0.0,
            limits::SPECIFIC_FORCE_M_S2,
        )?;
        if self.n_waypoints as usize > REQUEST_MAX_WAYPOINTS {
            return Err(Invalid::OutOfRange {
                field: "request.n_waypoints",
                value: f64::from(self.n_waypoints),
                limit: REQUEST_MAX_WAYPOINTS as f64,
            });
        }
        if kind == RequestKind::Waypoints && self.n_waypoints == 0 {
            return Err(Invalid::Inconsistent {
                field: "request.n_waypoints",
                reason: "a waypoints request needs at least one waypoint",
            });
        }
        for w in self.used_waypoints() {
            w.position_m
                .check("request.waypoints.position_m", limits::POSITION_M)?;
            check_scalar("request.waypoints.yaw_rad", w.yaw_rad, 100.0)?;
            check_range("request.waypoints.hold_s", w.hold_s, 0.0, 3600.0)?;
        }
        Ok(())
    }
}
impl_message!(OperatorRequest, Topic::Operator);

/// Longest reason of a [`RequestReply`], bytes of UTF-8.
pub const REPLY_REASON_BYTES: usize = 240;

/// The commander's answer to an [`OperatorRequest`]: accepted, or refused with the reason
/// (the one precondition that failed), and the flight state after it.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("se3::RequestReply/6")]
pub struct RequestReply {
    /// 1: accepted.
    pub accepted: u32,
    /// [`FlightMode`] after the request.
    pub state: u32,
    /// Bytes of `reason` used.
    pub reason_len: u32,
    pub reserved: u32,
    /// UTF-8, `reason_len` bytes (cut at a character boundary).
    pub reason: [u8; REPLY_REASON_BYTES],
}

impl Default for RequestReply {
    fn default() -> Self {
        Self {
            accepted: 0,
            state: 0,
            reason_len: 0,
            reserved: 0,
            reason: [0; REPLY_REASON_BYTES],
        }
    }
}

impl RequestReply {
    /// A reply with `reason` (cut to [`REPLY_REASON_BYTES`] at a character boundary).
    pub fn new(accepted: bool, state: FlightMode, reason: &str) -> Self {
        let mut end = reason.len().min(REPLY_REASON_BYTES);
        while !reason.is_char_boundary(end) {
            end -= 1;
        }
        let mut out = Self {
            accepted: u32::from(accepted),
            state: state.into(),
            reason_len: end as u32,
            ..Default::default()
        };
        out.reason[..end].copy_from_slice(&reason.as_bytes()[..end]);
        out
    }

    /// The reason (empty if not valid UTF-8).
    pub fn reason(&self) -> &str {
        let n = (self.reason_len as usize).min(REPLY_REASON_BYTES);
        std::str::from_utf8(&self.reason[..n]).unwrap_or("")
    }

    pub fn validate(&self) -> Result<(), Invalid> {
        FlightMode::try_from(self.state)?;
        if self.accepted > 1 {
            return Err(Invalid::UnknownValue {
                field: "reply.accepted",
                value: self.accepted,
            });
        }
        if self.reason_len as usize > REPLY_REASON_BYTES
            || std::str::from_utf8(&self.reason[..self.reason_len as usize]).is_err()
        {
            return Err(Invalid::Inconsistent {
                field: "reply.reason",
                reason: "not UTF-8 of at most 240 bytes",
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::so3;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn paper_state() -> RigidBodyState {
        let printed = Matrix3::new(
            -0.25, -0.433, 0.866, 0.533, -0.808, -0.25, 0.808, 0.34, 0.433,
        );
        RigidBodyState {
            rho: Vector3::new(-1.0, 0.7, 4.0),
            r: so3::nearest_rotation(&printed).expect("rotation"),
            nu: Vector3::new(0.1, -0.8, 0.7),
            omega: Vector3::new(-1.0, 0.3, -2.0),
        }
    }

    proptest! {
        #[test]
        fn attitude_round_trips_through_the_quaternion(a in -3.0..3.0f64, b in -3.0..3.0f64, c in -3.0..3.0f64) {
            let r = so3::exp(&Vector3::new(a, b, c));
            let q = Quaternion::from_rotation_matrix(&r);
            prop_assert!((q.norm() - 1.0).abs() < 1e-15);
            assert_relative_eq!(q.to_rotation_matrix(), r, epsilon = 1e-14);
        }
    }

    #[test]
    fn truth_round_trips_the_rigid_body_state() {
        let s = paper_state();
        let mut m = VehicleTruth::default();
        m.set_state(&s);
        let back = m.state();
        assert_eq!(back.rho, s.rho);
        assert_eq!(back.nu, s.nu);
        assert_eq!(back.omega, s.omega);
        assert_relative_eq!(back.r, s.r, epsilon = 1e-15);
        assert_eq!(m.validate(), Ok(()));
        let mut e = StateEstimate::default();
        e.set_state(&s);
        assert_relative_eq!(e.state().r, s.r, epsilon = 1e-15);
        assert_eq!(e.validate(), Ok(()));
    }

    #[test]
    fn quaternion_components_follow_the_named_order() {
        // 90° about z: w = cos 45°, z = sin 45°.
        let q = Quaternion::from_rotation_matrix(&so3::rot_z(std::f64::consts::FRAC_PI_2));
        assert_relative_eq!(q.w, std::f64::consts::FRAC_1_SQRT_2, epsilon = 1e-15);
        assert_relative_eq!(q.z.abs(), std::f64::consts::FRAC_1_SQRT_2, epsilon = 1e-15);
        assert_relative_eq!(q.x, 0.0, epsilon = 1e-15);
        assert_eq!(q.z.signum(), q.w.signum());
    }

    #[test]
    fn a_nan_anywhere_is_rejected_and_named() {
        let mut m = VehicleTruth::default();
        m.set_state(&paper_state());
        m.velocity_body_m_s.y = f64::NAN;
        assert_eq!(
            m.validate(),
            Err(Invalid::NonFinite {
                field: "truth.velocity_body_m_s"
            })
        );

        let mut c = ActuatorCommand {
            thrust_n: 4.0,
            ..Default::default()
        };
        assert_eq!(c.validate(), Ok(()));
        c.torque_nm.z = f64::INFINITY;
        assert_eq!(
            c.validate(),
            Err(Invalid::NonFinite {
                field: "command.torque_nm"
            })
        );
        c.torque_nm.z = 0.0;
        c.thrust_n = f64::NAN;
        let err = c.validate().expect_err("NaN thrust");
        assert!(err.to_string().contains("command.thrust_n"), "{err}");

        let mut e = StateEstimate::default();
        e.attitude.w = f64::NAN;
        assert_eq!(
            e.validate(),
            Err(Invalid::NonFinite {
                field: "estimate.attitude"
            })
        );
    }

    #[test]
    fn out_of_range_values_are_rejected() {
        let c = ActuatorCommand {
            thrust_n: -0.1,
            ..Default::default()
        };
        assert!(matches!(
            c.validate(),
            Err(Invalid::OutOfRange {
                field: "command.thrust_n",
                ..
            })
        ));
        let i = ImuSample {
            gyro_rad_s: Vec3::new(0.0, 40.0, 0.0),
            ..Default::default()
        };
        assert!(matches!(
            i.validate(),
            Err(Invalid::OutOfRange {
                field: "imu.gyro_rad_s",
                ..
            })
        ));
        let i = ImuSample {
            attitude: Quaternion {
                w: 0.9,
                x: 0.0,
                y: 0.0,
                z: 0.0,
            },
            flags: imu_flags::ATTITUDE_VALID,
            ..Default::default()
        };
        assert!(matches!(
            i.validate(),
            Err(Invalid::NotUnitQuaternion {
                field: "imu.attitude",
                ..
            })
        ));
        // Without the validity flag the attitude is not looked at.
        let i = ImuSample {
            attitude: Quaternion {
                w: 0.0,
                x: 0.0,
                y: 0.0,
                z: 0.0,
            },
            ..Default::default()
        };
        assert_eq!(i.validate(), Ok(()));
        let t = VehicleTruth {
            flags: 1 << 20,
            ..Default::default()
        };
        assert!(matches!(
            t.validate(),
            Err(Invalid::UnknownValue {
                field: "truth.flags",
                ..
            })
        ));
    }

    #[test]
    fn a_pose_fix_from_the_future_is_inconsistent() {
        let mut p = PoseFix {
            header: Header {
                sample_time_ns: 200_000_000,
                ..Default::default()
            },
            measured_time_ns: 100_000_000,
            ..Default::default()
        };
        assert_eq!(p.validate(), Ok(()));
        assert_relative_eq!(p.measured_time_s(), 0.1);
        p.measured_time_ns = 300_000_000;
        assert!(matches!(
            p.validate(),
            Err(Invalid::Inconsistent {
                field: "pose.measured_time_ns",
                ..
            })
        ));
    }

    #[test]
    fn status_enums_are_checked() {
        let mut s = Status {
            process: ProcessKind::Plant.into(),
            mode: Mode::Running.into(),
            clock: ClockMode::Lockstep.into(),
            ..Default::default()
        };
        assert_eq!(s.validate(), Ok(()));
        assert_eq!(s.process_kind(), Ok(ProcessKind::Plant));
        s.mode = 99;
        assert_eq!(
            s.validate(),
            Err(Invalid::UnknownValue {
                field: "status.mode",
                value: 99
            })
        );
        assert_eq!(
            RunControl::default().validate(),
            Err(Invalid::UnknownValue {
                field: "control.command",
                value: 0
            })
        );
    }

    #[test]
    fn type_names_carry_the_contract_version() {
        let names = [
            type_name_of::<VehicleTruth>(),
            type_name_of::<ImuSample>(),
            type_name_of::<PoseFix>(),
            type_name_of::<StateEstimate>(),
            type_name_of::<ActuatorCommand>(),
            type_name_of::<Status>(),
            type_name_of::<RunControl>(),
        ];
        for n in names {
            assert!(n.starts_with("se3::"), "{n}");
            assert!(n.ends_with(&format!("/{CONTRACT_VERSION}")), "{n}");
        }
    }

    #[allow(unsafe_code)]
    fn type_name_of<T: iceoryx2::prelude::ZeroCopySend>() -> &'static str {
        // SAFETY: reading the type name has no preconditions; the trait marks it unsafe
        // because implementers must keep it unique.
        unsafe { <T as iceoryx2::prelude::ZeroCopySend>::type_name() }
    }

    #[test]
    fn messages_have_no_implicit_padding() {
        // Every field is 8-byte sized or paired to 8 bytes, so the size is the sum of the fields.
        assert_eq!(size_of::<Header>(), 32);
        assert_eq!(
            size_of::<VehicleTruth>(),
            32 + 24 + 32 + 24 * 3 + 8 + 24 + 32 + 16 + 8
        );
        assert_eq!(size_of::<ImuSample>(), 32 + 24 * 2 + 32 + 8 + 8);
        assert_eq!(size_of::<ActuatorCommand>(), 32 + 8 + 24 + 32 + 8 + 8 + 8);
        assert_eq!(size_of::<Status>() % 8, 0);
    }

    #[test]
    fn only_the_command_topic_is_exclusive_among_process_topics() {
        for t in Topic::ALL {
            let q = t.qos();
            assert!(q.max_buffer_size >= 8 && q.max_subscribers >= 4, "{t:?}");
            assert!(q.max_buffer_size > q.history_size);
        }
        assert_eq!(Topic::Command.qos().max_publishers, 1);
        // 4 s of 500 Hz data for the recorder.
        assert!(Topic::Truth.qos().max_buffer_size >= 2 * RECORDER_WINDOW_TICKS as usize);
    }
}
