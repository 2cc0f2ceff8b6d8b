//! Configuration of the sensor model (`[sensors]`) and of the estimator (`[estimator]`).
//!
//! Parsed strictly from TOML (`deny_unknown_fields`: a misspelled key is an error, not a
//! silent default), then validated into typed SI parameters ([`SensorParams`],
//! [`EstimatorParams`]) by `validate()`, whose error names the offending key
//! (`sensors.position.rate_hz must be positive, got 0`).
//!
//! The defaults describe an AR.Drone 2.0-like vehicle, the one of the paper's simulation:
//! - a MEMS IMU (3-axis gyro and accelerometer), read by the AR.Drone at 200 Hz (navdata);
//!   here it is sampled at the stack's 500 Hz tick, one sample per tick;
//! - an onboard AHRS attitude, published at 100 Hz;
//! - no onboard position sensor: as in the paper, position comes from an external system
//!   (motion capture or vision) at 100 Hz, delayed by 0.1 s, with 1 cm noise.
//!
//! Noise levels are per sample (standard deviation of one reading), as PX4's EKF2 parameters
//! are; bias random walks are continuous densities (growth of the standard deviation per √s).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// A configuration value that cannot be used; the message names the key in the TOML file.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{field} must be positive, got {value}")]
    NotPositive { field: &'static str, value: f64 },
    #[error("{field} must be zero or positive, got {value}")]
    Negative { field: &'static str, value: f64 },
    #[error("{field} must be a finite number, got {value}")]
    NotFinite { field: &'static str, value: f64 },
    #[error("{field}[{index}] must be a finite number, got {value}")]
    ElementNotFinite {
        field: &'static str,
        index: usize,
        value: f64,
    },
    #[error("{field} must be between {min} and {max}, got {value}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("{field} is too large: {reason}")]
    TooLarge {
        field: &'static str,
        reason: &'static str,
    },
    #[error("{field} must be 0 (off) or between {min} and {max}, got {value}")]
    CountOutOfRange {
        field: &'static str,
        value: u32,
        min: u32,
        max: u32,
    },
    #[error(
        "estimator.buffer_length_s covers {buffer_s} s of IMU history, which must exceed the \
         position delay (sensors.position.delay_ms = {delay_ms}) plus one IMU period: raise it"
    )]
    BufferTooShort { buffer_s: f64, delay_ms: f64 },
}

/// `value` is finite and > 0.
fn positive(field: &'static str, value: f64) -> Result<f64, ConfigError> {
    if !value.is_finite() {
        Err(ConfigError::NotFinite { field, value })
    } else if value <= 0.0 {
        Err(ConfigError::NotPositive { field, value })
    } else {
        Ok(value)
    }
}

/// `value` is finite and ≥ 0.
fn non_negative(field: &'static str, value: f64) -> Result<f64, ConfigError> {
    if !value.is_finite() {
        Err(ConfigError::NotFinite { field, value })
    } else if value < 0.0 {
        Err(ConfigError::Negative { field, value })
    } else {
        Ok(value)
    }
}

/// `value` is finite and in `[min, max]`.
fn in_range(field: &'static str, value: f64, min: f64, max: f64) -> Result<f64, ConfigError> {
    if !value.is_finite() {
        Err(ConfigError::NotFinite { field, value })
    } else if value < min || value > max {
        Err(ConfigError::OutOfRange {
            field,
            value,
            min,
            max,
        })
    } else {
        Ok(value)
    }
}

/// Every element is finite.
fn finite3(field: &'static str, v: [f64; 3]) -> Result<Vector3<f64>, ConfigError> {
    for (index, &value) in v.iter().enumerate() {
        if !value.is_finite() {
            return Err(ConfigError::ElementNotFinite {
                field,
                index,
                value,
            });
        }
    }
    Ok(Vector3::from(v))
}

// ---------------------------------------------------------------------------------------------
// [sensors]
// ---------------------------------------------------------------------------------------------

/// `[sensors]`: the sensor model that turns the plant's truth into what a driver would publish.
/// Default: realistic (not ideal) sensors with the defaults of each table.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// `true`: no noise, no bias, no delay, every output at every call (truth). Default `false`.
    pub ideal: bool,
    pub imu: ImuNoiseConfig,
    pub ahrs: AhrsConfig,
    pub position: PositionConfig,
}

/// `[sensors.imu]`: gyro and accelerometer errors, one sample per call of the sensor model.
///
/// Defaults: an MPU-6000-class MEMS IMU on a vibrating airframe after the AR.Drone's
/// start-up calibration (flat trim): white noise well above the datasheet density because of
/// rotor vibration, turn-on biases of a fraction of a degree per second and a few mg.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImuNoiseConfig {
    /// Gyro white noise, standard deviation of one sample, rad/s. Default 0.005 (≈ 0.3 °/s).
    pub gyro_noise_std_rad_s: f64,
    /// Gyro bias at start, body FRD, rad/s. Default [0.01, -0.008, 0.005] (≈ 0.3-0.6 °/s).
    pub gyro_bias_initial_rad_s: [f64; 3],
    /// Gyro bias random walk, rad/s per √s (rad/s²/√Hz). Default 1e-4.
    pub gyro_bias_random_walk_rad_s2: f64,
    /// Accelerometer white noise, standard deviation of one sample, m/s². Default 0.1.
    pub accel_noise_std_m_s2: f64,
    /// Accelerometer bias at start, body FRD, m/s². Default [0.05, -0.04, 0.08] (a few mg).
    pub accel_bias_initial_m_s2: [f64; 3],
    /// Accelerometer bias random walk, m/s² per √s (m/s³/√Hz). Default 1e-3.
    pub accel_bias_random_walk_m_s3: f64,
}

impl Default for ImuNoiseConfig {
    fn default() -> Self {
        Self {
            gyro_noise_std_rad_s: 0.005,
            gyro_bias_initial_rad_s: [0.01, -0.008, 0.005],
            gyro_bias_random_walk_rad_s2: 1e-4,
            accel_noise_std_m_s2: 0.1,
            accel_bias_initial_m_s2: [0.05, -0.04, 0.08],
            accel_bias_random_walk_m_s3: 1e-3,
        }
    }
}

/// `[sensors.ahrs]`: the onboard attitude estimate, modelled as truth times a small random
/// rotation `R exp(S(n))`, `n ~ N(0, σ² I)` in the body frame, at a fixed rate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AhrsConfig {
    /// Standard deviation of each body axis of the attitude error, degrees. Default 0.5.
    pub attitude_noise_std_deg: f64,
    /// Output rate, Hz (simulated time). Default 100.
    pub rate_hz: f64,
}

impl Default for AhrsConfig {
    fn default() -> Self {
        Self {
            attitude_noise_std_deg: 0.5,
            rate_hz: 100.0,
        }
    }
}

/// `[sensors.position]`: the external position system (motion capture / vision): sampled at
/// `rate_hz`, white noise, published `delay_ms` after it was measured, fixes dropped at random.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PositionConfig {
    /// Sampling rate, Hz (simulated time). Default 100.
    pub rate_hz: f64,
    /// Time from measurement to publication, ms. Default 100 (the paper's 0.1 s).
    pub delay_ms: f64,
    /// Standard deviation of each NED axis of a fix, m. Default 0.01.
    pub noise_std_m: f64,
    /// Probability that a fix is lost, in [0, 1]. Default 0.
    pub dropout_probability: f64,
}

impl Default for PositionConfig {
    fn default() -> Self {
        Self {
            rate_hz: 100.0,
            delay_ms: 100.0,
            noise_std_m: 0.01,
            dropout_probability: 0.0,
        }
    }
}

/// Validated sensor-model parameters, SI units (seconds, radians).
#[derive(Clone, Debug, PartialEq)]
pub struct SensorParams {
    pub ideal: bool,
    pub gyro_noise_std_rad_s: f64,
    pub gyro_bias_initial_rad_s: Vector3<f64>,
    pub gyro_bias_random_walk_rad_s2: f64,
    pub accel_noise_std_m_s2: f64,
    pub accel_bias_initial_m_s2: Vector3<f64>,
    pub accel_bias_random_walk_m_s3: f64,
    pub attitude_noise_std_rad: f64,
    /// `1 / ahrs.rate_hz`, s.
    pub attitude_period_s: f64,
    /// `1 / position.rate_hz`, s.
    pub position_period_s: f64,
    pub position_delay_s: f64,
    pub position_noise_std_m: f64,
    pub dropout_probability: f64,
    /// Capacity of the delay line: the most fixes that can be in flight at once, plus margin.
    pub delay_line_capacity: usize,
}

/// Largest ring buffer the configuration may ask for (entries); beyond this it is a typo.
const MAX_BUFFER_ENTRIES: f64 = 1.0e6;

impl SensorConfig {
    /// Checks every value and converts to SI parameters.
    pub fn validate(&self) -> Result<SensorParams, ConfigError> {
        let imu = &self.imu;
        let gyro_noise =
            non_negative("sensors.imu.gyro_noise_std_rad_s", imu.gyro_noise_std_rad_s)?;
        let gyro_bias = finite3(
            "sensors.imu.gyro_bias_initial_rad_s",
            imu.gyro_bias_initial_rad_s,
        )?;
        let gyro_rw = non_negative(
            "sensors.imu.gyro_bias_random_walk_rad_s2",
            imu.gyro_bias_random_walk_rad_s2,
        )?;
        let accel_noise =
            non_negative("sensors.imu.accel_noise_std_m_s2", imu.accel_noise_std_m_s2)?;
        let accel_bias = finite3(
            "sensors.imu.accel_bias_initial_m_s2",
            imu.accel_bias_initial_m_s2,
        )?;
        let accel_rw = non_negative(
            "sensors.imu.accel_bias_random_walk_m_s3",
            imu.accel_bias_random_walk_m_s3,
        )?;
        let att_noise = in_range(
            "sensors.ahrs.attitude_noise_std_deg",
            self.ahrs.attitude_noise_std_deg,
            0.0,
            90.0,
        )?;
        let ahrs_rate = positive("sensors.ahrs.rate_hz", self.ahrs.rate_hz)?;
        let pos = &self.position;
        let pos_rate = positive("sensors.position.rate_hz", pos.rate_hz)?;
        let delay_ms = non_negative("sensors.position.delay_ms", pos.delay_ms)?;
        let pos_noise = non_negative("sensors.position.noise_std_m", pos.noise_std_m)?;
        let dropout = in_range(
            "sensors.position.dropout_probability",
            pos.dropout_probability,
            0.0,
            1.0,
        )?;
        let delay_s = delay_ms * 1e-3;
        let in_flight = (delay_s * pos_rate).ceil() + 2.0;
        if in_flight > MAX_BUFFER_ENTRIES {
            return Err(ConfigError::TooLarge {
                field: "sensors.position.delay_ms",
                reason: "delay_ms * rate_hz / 1000 must stay below 1e6 fixes in flight",
            });
        }
        Ok(SensorParams {
            ideal: self.ideal,
            gyro_noise_std_rad_s: gyro_noise,
            gyro_bias_initial_rad_s: gyro_bias,
            gyro_bias_random_walk_rad_s2: gyro_rw,
            accel_noise_std_m_s2: accel_noise,
            accel_bias_initial_m_s2: accel_bias,
            accel_bias_random_walk_m_s3: accel_rw,
            attitude_noise_std_rad: att_noise.to_radians(),
            attitude_period_s: 1.0 / ahrs_rate,
            position_period_s: 1.0 / pos_rate,
            position_delay_s: delay_s,
            position_noise_std_m: pos_noise,
            dropout_probability: dropout,
            delay_line_capacity: in_flight as usize,
        })
    }
}

// ---------------------------------------------------------------------------------------------
// [estimator]
// ---------------------------------------------------------------------------------------------

/// Which estimator the node runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EstimatorKind {
    /// The filter of this crate ([`crate::Estimator`]).
    Filter,
    /// Forward the truth unchanged (the node handles it; the library is not used).
    Passthrough,
}

/// `[estimator]`: the attitude complementary filter and the position/velocity/accel-bias
/// Kalman filter with buffer-and-replay fusion of delayed position fixes.
///
/// The defaults match the default `[sensors]` (what a tuned AR.Drone-like setup would use):
/// the KF noise levels equal the sensor model's, the attitude gains give a critically damped
/// attitude/gyro-bias loop with a 2 s time constant, and the buffer covers the 0.1 s delay
/// with a 0.2 s margin.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    /// `"filter"` (default) or `"passthrough"`.
    pub kind: EstimatorKind,
    /// Nominal IMU rate, Hz: sizes the replay buffer and sets the time tolerance (one IMU
    /// period) within which a reading is matched to a buffered instant. Default 500.
    pub imu_rate_hz: f64,
    /// How far back a delayed reading can still be fused, s. Must exceed the position delay.
    /// Default 0.3.
    pub buffer_length_s: f64,
    /// Mahony proportional gain `k_p` on the attitude error, 1/s. Default 1.
    pub attitude_k_p_per_s: f64,
    /// Mahony integral gain `k_i` (gyro-bias estimation), 1/s². Default 0.25 (with `k_p = 1`:
    /// `s² + k_p s + k_i = (s + 0.5)²`).
    pub attitude_k_i_per_s2: f64,
    /// The gyro-bias estimate is clamped to ±this, per axis, rad/s. Default 0.15 (PX4 EKF2_GYR_B_LIM).
    pub gyro_bias_limit_rad_s: f64,
    /// Accelerometer white noise assumed by the KF, per sample at the IMU rate, m/s². Default 0.1.
    pub accel_noise_std_m_s2: f64,
    /// Accelerometer-bias random walk assumed by the KF, m/s² per √s. Default 1e-3.
    pub accel_bias_random_walk_m_s3: f64,
    /// Position-fix noise assumed by the KF, per NED axis, m. Default 0.01.
    pub position_noise_std_m: f64,
    /// Innovation gate: a fix whose innovation exceeds this many standard deviations on any
    /// axis is rejected (0 disables the gate). Default 5 (PX4 EKF2_EV_P_GATE).
    pub position_gate_sigma: f64,
    /// After this long without an accepted fix, a fix failing the gate resets the position
    /// to it instead of being rejected, s. Default 1.
    pub position_reset_timeout_s: f64,
    /// Initial standard deviations of the KF (before the first fix), per axis.
    /// Defaults 100 m, 3 m/s, 0.2 m/s².
    pub initial_position_std_m: f64,
    pub initial_velocity_std_m_s: f64,
    pub initial_accel_bias_std_m_s2: f64,
    /// An IMU gap longer than this restarts the estimator (dead reckoning across it is
    /// meaningless), s. Default 0.1.
    pub max_imu_gap_s: f64,
    /// The `pose` input's deadline: no position fix for this long (of IMU sample time) is
    /// logged and counted as a deadline miss, once per silence, s. Default 0.5 (25 periods
    /// of the default 50 Hz fixes, 5 of their 0.1 s delay).
    pub pose_deadline_s: f64,
    /// An accelerometer reading at or beyond this on any axis is taken as clipped (the
    /// sensor's full scale), m/s². In (0, 160]; default 160, the contract's full scale
    /// (`limits::SPECIFIC_FORCE_M_S2`, where `se3-mavlink` clamps). A clipped sample is
    /// integrated as read, but its step's process noise is raised to
    /// `saturated_accel_noise_std_m_s2`, and the estimator is `degraded` until the fixes
    /// confirm it again.
    pub accel_saturation_m_s2: f64,
    /// Accelerometer error assumed for a clipped sample, m/s² (the true specific force may
    /// be anywhere beyond full scale, or the reading a spike). It is taken as one unknown
    /// offset over a run of consecutive clipped steps, not as white noise: after `n` of them
    /// the velocity standard deviation has grown by `n · this · dt`. Default 160.
    pub saturated_accel_noise_std_m_s2: f64,
    /// Divergence detection: this many consecutive position fixes failing the innovation
    /// gate declare the estimate diverged (status mode `degraded`, counted, logged); the
    /// position and velocity are then re-initialised from those fixes (a line fit of their
    /// innovations against the dead-reckoned history, placed at the newest fix's
    /// measurement time and replayed to now), covariance reset to the fit's. 0 disables it
    /// (then only `position_reset_timeout_s` resets the position). 0 or 3 to 32; default
    /// 10 (0.1 s of 100 Hz fixes).
    pub divergence_gated_fixes: u32,
    /// The re-initialisation uses the gated fixes only if the RMS residual of their line
    /// fit is below this many `position_noise_std_m` (fixes that disagree with each other
    /// are outliers, not a diverged estimate). Positive; default 4.
    pub divergence_max_residual_sigma: f64,
}

/// Most consecutive gated fixes [`EstimatorConfig::divergence_gated_fixes`] may ask for.
pub const MAX_DIVERGENCE_FIXES: u32 = 32;
/// Fewest: a line fit needs three fixes to have a residual.
pub const MIN_DIVERGENCE_FIXES: u32 = 3;

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            kind: EstimatorKind::Filter,
            imu_rate_hz: 500.0,
            buffer_length_s: 0.3,
            attitude_k_p_per_s: 1.0,
            attitude_k_i_per_s2: 0.25,
            gyro_bias_limit_rad_s: 0.15,
            accel_noise_std_m_s2: 0.1,
            accel_bias_random_walk_m_s3: 1e-3,
            position_noise_std_m: 0.01,
            position_gate_sigma: 5.0,
            position_reset_timeout_s: 1.0,
            initial_position_std_m: 100.0,
            initial_velocity_std_m_s: 3.0,
            initial_accel_bias_std_m_s2: 0.2,
            max_imu_gap_s: 0.1,
            pose_deadline_s: 0.5,
            accel_saturation_m_s2: 160.0,
            saturated_accel_noise_std_m_s2: 160.0,
            divergence_gated_fixes: 10,
            divergence_max_residual_sigma: 4.0,
        }
    }
}

/// Validated estimator parameters, SI units.
#[derive(Clone, Debug, PartialEq)]
pub struct EstimatorParams {
    pub kind: EstimatorKind,
    /// `1 / imu_rate_hz`, s.
    pub imu_period_s: f64,
    /// Number of buffered IMU steps: `ceil(buffer_length_s · imu_rate_hz) + 1`.
    pub buffer_capacity: usize,
    pub attitude_k_p_per_s: f64,
    pub attitude_k_i_per_s2: f64,
    pub gyro_bias_limit_rad_s: f64,
    pub accel_noise_std_m_s2: f64,
    pub accel_bias_random_walk_m_s3: f64,
    pub position_noise_std_m: f64,
    pub position_gate_sigma: f64,
    pub position_reset_timeout_s: f64,
    pub initial_position_std_m: f64,
    pub initial_velocity_std_m_s: f64,
    pub initial_accel_bias_std_m_s2: f64,
    pub max_imu_gap_s: f64,
    pub pose_deadline_s: f64,
    pub accel_saturation_m_s2: f64,
    pub saturated_accel_noise_std_m_s2: f64,
    /// 0: divergence detection off.
    pub divergence_gated_fixes: u32,
    pub divergence_max_residual_sigma: f64,
}

impl EstimatorParams {
    /// Time span of IMU history the replay buffer holds when full, s.
    pub fn buffer_span_s(&self) -> f64 {
        self.buffer_capacity.saturating_sub(1) as f64 * self.imu_period_s
    }

    /// Checks that fixes delayed by `delay_s` can still be fused (the buffer spans the delay
    /// plus one IMU period of arrival jitter).
    pub fn check_covers_delay(&self, delay_s: f64) -> Result<(), ConfigError> {
        if self.buffer_span_s() >= delay_s + self.imu_period_s {
            Ok(())
        } else {
            Err(ConfigError::BufferTooShort {
                buffer_s: self.buffer_span_s(),
                delay_ms: delay_s * 1e3,
            })
        }
    }
}

impl EstimatorConfig {
    /// Checks every value and converts to typed parameters.
    pub fn validate(&self) -> Result<EstimatorParams, ConfigError> {
        let imu_rate = positive("estimator.imu_rate_hz", self.imu_rate_hz)?;
        let buffer = positive("estimator.buffer_length_s", self.buffer_length_s)?;
        let entries = (buffer * imu_rate).ceil() + 1.0;
        if entries > MAX_BUFFER_ENTRIES {
            return Err(ConfigError::TooLarge {
                field: "estimator.buffer_length_s",
                reason: "buffer_length_s * imu_rate_hz must stay below 1e6 IMU steps",
            });
        }
        let noise = positive("estimator.position_noise_std_m", self.position_noise_std_m)?;
        Ok(EstimatorParams {
            kind: self.kind,
            imu_period_s: 1.0 / imu_rate,
            buffer_capacity: entries.max(2.0) as usize,
            attitude_k_p_per_s: non_negative(
                "estimator.attitude_k_p_per_s",
                self.attitude_k_p_per_s,
            )?,
            attitude_k_i_per_s2: non_negative(
                "estimator.attitude_k_i_per_s2",
                self.attitude_k_i_per_s2,
            )?,
            gyro_bias_limit_rad_s: non_negative(
                "estimator.gyro_bias_limit_rad_s",
                self.gyro_bias_limit_rad_s,
            )?,
            accel_noise_std_m_s2: positive(
                "estimator.accel_noise_std_m_s2",
                self.accel_noise_std_m_s2,
            )?,
            accel_bias_random_walk_m_s3: non_negative(
                "estimator.accel_bias_random_walk_m_s3",
                self.accel_bias_random_walk_m_s3,
            )?,
            position_noise_std_m: noise,
            position_gate_sigma: non_negative(
                "estimator.position_gate_sigma",
                self.position_gate_sigma,
            )?,
            position_reset_timeout_s: non_negative(
                "estimator.position_reset_timeout_s",
                self.position_reset_timeout_s,
            )?,
            initial_position_std_m: positive(
                "estimator.initial_position_std_m",
                self.initial_position_std_m,
            )?,
            initial_velocity_std_m_s: positive(
                "estimator.initial_velocity_std_m_s",
                self.initial_velocity_std_m_s,
            )?,
            initial_accel_bias_std_m_s2: non_negative(
                "estimator.initial_accel_bias_std_m_s2",
                self.initial_accel_bias_std_m_s2,
            )?,
            max_imu_gap_s: positive("estimator.max_imu_gap_s", self.max_imu_gap_s)?,
            pose_deadline_s: positive("estimator.pose_deadline_s", self.pose_deadline_s)?,
            accel_saturation_m_s2: {
                let v = in_range(
                    "estimator.accel_saturation_m_s2",
                    self.accel_saturation_m_s2,
                    0.0,
                    se3_core::msg::limits::SPECIFIC_FORCE_M_S2,
                )?;
                if v == 0.0 {
                    return Err(ConfigError::NotPositive {
                        field: "estimator.accel_saturation_m_s2",
                        value: v,
                    });
                }
                v
            },
            saturated_accel_noise_std_m_s2: positive(
                "estimator.saturated_accel_noise_std_m_s2",
                self.saturated_accel_noise_std_m_s2,
            )?,
            divergence_gated_fixes: match self.divergence_gated_fixes {
                n @ (0 | MIN_DIVERGENCE_FIXES..=MAX_DIVERGENCE_FIXES) => n,
                n => {
                    return Err(ConfigError::CountOutOfRange {
                        field: "estimator.divergence_gated_fixes",
                        value: n,
                        min: MIN_DIVERGENCE_FIXES,
                        max: MAX_DIVERGENCE_FIXES,
                    });
                }
            },
            divergence_max_residual_sigma: positive(
                "estimator.divergence_max_residual_sigma",
                self.divergence_max_residual_sigma,
            )?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct File {
        #[serde(default)]
        sensors: SensorConfig,
        #[serde(default)]
        estimator: EstimatorConfig,
    }

    fn parse(text: &str) -> Result<File, toml::de::Error> {
        toml::from_str(text)
    }

    #[test]
    fn defaults_are_valid_and_match_the_documented_values() {
        let s = SensorConfig::default().validate().expect("default sensors");
        assert!(!s.ideal);
        assert_eq!(s.position_delay_s, 0.1);
        assert_eq!(s.position_period_s, 0.01);
        assert_eq!(s.attitude_period_s, 0.01);
        assert_eq!(s.position_noise_std_m, 0.01);
        assert!(s.delay_line_capacity >= 11);
        let e = EstimatorConfig::default()
            .validate()
            .expect("default estimator");
        assert_eq!(e.kind, EstimatorKind::Filter);
        assert_eq!(e.imu_period_s, 0.002);
        assert_eq!(e.buffer_capacity, 151);
    }

    #[test]
    fn an_empty_file_gives_the_defaults() {
        let f = parse("").expect("empty file");
        assert_eq!(f.sensors, SensorConfig::default());
        assert_eq!(f.estimator, EstimatorConfig::default());
    }

    #[test]
    fn a_partial_table_keeps_the_other_defaults() {
        let f = parse("[sensors.position]\ndelay_ms = 50\n[estimator]\nkind = \"passthrough\"\n")
            .expect("parses");
        assert_eq!(f.sensors.position.delay_ms, 50.0);
        assert_eq!(f.sensors.position.rate_hz, 100.0);
        assert_eq!(f.sensors.imu, ImuNoiseConfig::default());
        assert_eq!(f.estimator.kind, EstimatorKind::Passthrough);
        assert_eq!(f.estimator.buffer_length_s, 0.3);
    }

    #[test]
    fn the_defaults_round_trip_through_toml() {
        #[derive(Serialize)]
        struct Out<'a> {
            sensors: &'a SensorConfig,
            estimator: &'a EstimatorConfig,
        }
        let (s, e) = (SensorConfig::default(), EstimatorConfig::default());
        let text = toml::to_string(&Out {
            sensors: &s,
            estimator: &e,
        })
        .expect("serializes");
        let f = parse(&text).expect("parses back");
        assert_eq!(f.sensors, s);
        assert_eq!(f.estimator, e);
    }

    #[test]
    fn an_unknown_key_is_refused_with_its_name() {
        let err = parse("[sensors.position]\nrate_hzz = 100\n").expect_err("typo must fail");
        assert!(err.to_string().contains("rate_hzz"), "{err}");
        let err = parse("[estimator]\nattitude_kp = 1\n").expect_err("typo must fail");
        assert!(err.to_string().contains("attitude_kp"), "{err}");
        let err = parse("[estimator]\nkind = \"ekf3\"\n").expect_err("unknown kind must fail");
        assert!(err.to_string().contains("ekf3"), "{err}");
    }

    #[test]
    fn bad_sensor_values_are_refused_with_the_field_named() {
        let mut c = SensorConfig::default();
        c.position.rate_hz = 0.0;
        assert_eq!(
            c.validate().expect_err("zero rate").to_string(),
            "sensors.position.rate_hz must be positive, got 0"
        );

        let mut c = SensorConfig::default();
        c.position.delay_ms = -5.0;
        assert_eq!(
            c.validate().expect_err("negative delay").to_string(),
            "sensors.position.delay_ms must be zero or positive, got -5"
        );

        let mut c = SensorConfig::default();
        c.position.dropout_probability = 1.5;
        let msg = c.validate().expect_err("probability > 1").to_string();
        assert!(
            msg.starts_with("sensors.position.dropout_probability must be between 0 and 1"),
            "{msg}"
        );

        let mut c = SensorConfig::default();
        c.imu.gyro_bias_initial_rad_s[1] = f64::NAN;
        let msg = c.validate().expect_err("NaN bias").to_string();
        assert_eq!(
            msg,
            "sensors.imu.gyro_bias_initial_rad_s[1] must be a finite number, got NaN"
        );

        let mut c = SensorConfig::default();
        c.imu.accel_noise_std_m_s2 = f64::INFINITY;
        let msg = c.validate().expect_err("infinite noise").to_string();
        assert!(
            msg.starts_with("sensors.imu.accel_noise_std_m_s2 must be a finite number"),
            "{msg}"
        );

        let mut c = SensorConfig::default();
        c.ahrs.rate_hz = -100.0;
        assert_eq!(
            c.validate().expect_err("negative rate").to_string(),
            "sensors.ahrs.rate_hz must be positive, got -100"
        );

        let mut c = SensorConfig::default();
        c.position.delay_ms = 1e12;
        let msg = c.validate().expect_err("absurd delay").to_string();
        assert!(
            msg.starts_with("sensors.position.delay_ms is too large"),
            "{msg}"
        );
    }

    #[test]
    fn the_buffer_must_cover_the_position_delay() {
        let sensors = SensorConfig::default().validate().expect("valid");
        let est = EstimatorConfig::default().validate().expect("valid");
        assert!((est.buffer_span_s() - 0.3).abs() < 1e-12);
        assert_eq!(est.check_covers_delay(sensors.position_delay_s), Ok(()));
        let short = EstimatorConfig {
            buffer_length_s: 0.05,
            ..EstimatorConfig::default()
        };
        let msg = short
            .validate()
            .expect("valid alone")
            .check_covers_delay(sensors.position_delay_s)
            .expect_err("too short for 100 ms")
            .to_string();
        assert!(
            msg.starts_with("estimator.buffer_length_s covers 0.05 s"),
            "{msg}"
        );
        assert!(msg.contains("sensors.position.delay_ms = 100"), "{msg}");
    }

    #[test]
    fn bad_estimator_values_are_refused_with_the_field_named() {
        let d = EstimatorConfig::default;
        let error = |c: EstimatorConfig| c.validate().expect_err("must be refused").to_string();
        assert_eq!(
            error(EstimatorConfig {
                buffer_length_s: 0.0,
                ..d()
            }),
            "estimator.buffer_length_s must be positive, got 0"
        );
        assert_eq!(
            error(EstimatorConfig {
                attitude_k_p_per_s: -1.0,
                ..d()
            }),
            "estimator.attitude_k_p_per_s must be zero or positive, got -1"
        );
        assert_eq!(
            error(EstimatorConfig {
                position_noise_std_m: 0.0,
                ..d()
            }),
            "estimator.position_noise_std_m must be positive, got 0"
        );
        let msg = error(EstimatorConfig {
            imu_rate_hz: f64::NAN,
            ..d()
        });
        assert!(
            msg.starts_with("estimator.imu_rate_hz must be a finite number"),
            "{msg}"
        );
        let msg = error(EstimatorConfig {
            buffer_length_s: 1e9,
            ..d()
        });
        assert!(
            msg.starts_with("estimator.buffer_length_s is too large"),
            "{msg}"
        );
        let msg = error(EstimatorConfig {
            max_imu_gap_s: -0.1,
            ..d()
        });
        assert_eq!(msg, "estimator.max_imu_gap_s must be positive, got -0.1");
    }

    #[test]
    fn bad_divergence_and_saturation_values_are_refused_with_the_field_named() {
        let d = EstimatorConfig::default;
        let error = |c: EstimatorConfig| c.validate().expect_err("must be refused").to_string();
        assert_eq!(
            error(EstimatorConfig {
                accel_saturation_m_s2: 200.0,
                ..d()
            }),
            "estimator.accel_saturation_m_s2 must be between 0 and 160, got 200"
        );
        assert_eq!(
            error(EstimatorConfig {
                accel_saturation_m_s2: 0.0,
                ..d()
            }),
            "estimator.accel_saturation_m_s2 must be positive, got 0"
        );
        assert_eq!(
            error(EstimatorConfig {
                saturated_accel_noise_std_m_s2: f64::INFINITY,
                ..d()
            }),
            "estimator.saturated_accel_noise_std_m_s2 must be a finite number, got inf"
        );
        for n in [1, 2, 33, u32::MAX] {
            assert_eq!(
                error(EstimatorConfig {
                    divergence_gated_fixes: n,
                    ..d()
                }),
                format!(
                    "estimator.divergence_gated_fixes must be 0 (off) or between 3 and 32, got {n}"
                )
            );
        }
        for n in [0, 3, 32] {
            let p = EstimatorConfig {
                divergence_gated_fixes: n,
                ..d()
            }
            .validate()
            .expect("valid");
            assert_eq!(p.divergence_gated_fixes, n);
        }
        assert_eq!(
            error(EstimatorConfig {
                divergence_max_residual_sigma: 0.0,
                ..d()
            }),
            "estimator.divergence_max_residual_sigma must be positive, got 0"
        );
        let e = parse("[estimator]\ndivergence_gated_fixes = -1\n").expect_err("negative count");
        assert!(e.to_string().contains("divergence_gated_fixes"), "{e}");
    }
}
