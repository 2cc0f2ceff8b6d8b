//! Plant configuration: serde sections, their documented defaults, and their
//! validation into typed SI parameters.
//!
//! A scenario file carries the plant in four top-level tables, each of which
//! deserialises and validates on its own:
//!
//! | table            | type                  | validated into     |
//! |------------------|-----------------------|--------------------|
//! | `[vehicle]`      | [`VehicleConfig`]     | [`VehicleParams`]  |
//! | `[actuator]`     | [`ActuatorConfig`]    | [`ActuatorParams`] |
//! | `[disturbance]`  | [`DisturbanceConfig`] | [`Disturbance`]    |
//! | `[plant]`        | `substeps`            | (in [`PlantParams`]) |
//! | `[plant.ground]` | [`GroundConfig`]      | [`GroundParams`] (in [`PlantParams`], [`PlantParams::with_ground`]) |
//!
//! `[plant.ground]` keys (all optional; the ground is off by default, so a
//! scenario without the table is the paper's mid-air start, unchanged):
//!
//! | key                     | default | meaning |
//! |-------------------------|---------|---------|
//! | `enabled`               | `false` | simulate the ground plane and its contact ([`crate::ground`]) |
//! | `height_m`              | `0.0`   | the plane's inertial down-coordinate `z_g`, m (NED: a vehicle 1 m above a ground at 0 is at `ρ_z = -1`) |
//! | `friction`              | `0.6`   | Coulomb friction coefficient `μ ≥ 0`, static and kinetic |
//! | `yaw_friction_radius_m` | `0.1`   | effective radius `r_f ≥ 0` of the legs' contact: the friction torque about the vertical is at most `μ N r_f` |
//!
//! [`PlantConfig`] gathers the first four; [`PlantConfig::validate`] returns the
//! [`PlantParams`] that [`crate::Plant::new`] takes, without a ground;
//! [`PlantParams::with_ground`] adds a validated `[plant.ground]`
//! ([`crate::core::plant_params`] does both from a scenario). Parsing is strict
//! (`deny_unknown_fields`), every key has a default, and the defaults are the
//! paper's true vehicle (Section VII) with an ideal actuator and no ground.
//! Errors name the offending key as `table.key`.

use nalgebra::{Matrix3, Vector3};
use se3_core::{RigidBodyState, STANDARD_GRAVITY, so3};
use serde::{Deserialize, Serialize};

/// A configuration value that cannot be used; the message names the key.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{field} must be finite, got {value}")]
    NotFinite { field: String, value: f64 },
    #[error("{field} must be positive, got {value}")]
    NotPositive { field: String, value: f64 },
    #[error("{field} must be non-negative, got {value}")]
    Negative { field: String, value: f64 },
    #[error(
        "vehicle.inertia_kg_m2 must satisfy the triangle inequality J_i <= J_j + J_k of a rigid body, \
         got {inertia:?} (component {axis} exceeds the sum of the other two)"
    )]
    InertiaTriangle { inertia: [f64; 3], axis: usize },
    #[error(
        "actuator.rotor_thrust_max_n must be greater than actuator.rotor_thrust_min_n, \
         got max {max} <= min {min}"
    )]
    LimitsNotOrdered { min: f64, max: f64 },
    #[error("plant.substeps must be in 1..={max}, got {value}")]
    Substeps { value: u32, max: u32 },
}

/// Largest accepted `plant.substeps`.
pub const MAX_SUBSTEPS: u32 = 1000;

fn finite(field: &str, value: f64) -> Result<f64, ConfigError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(ConfigError::NotFinite {
            field: field.to_string(),
            value,
        })
    }
}

fn positive(field: &str, value: f64) -> Result<f64, ConfigError> {
    if finite(field, value)? > 0.0 {
        Ok(value)
    } else {
        Err(ConfigError::NotPositive {
            field: field.to_string(),
            value,
        })
    }
}

fn non_negative(field: &str, value: f64) -> Result<f64, ConfigError> {
    if finite(field, value)? >= 0.0 {
        Ok(value)
    } else {
        Err(ConfigError::Negative {
            field: field.to_string(),
            value,
        })
    }
}

fn finite_vector(field: &str, v: [f64; 3]) -> Result<Vector3<f64>, ConfigError> {
    for (i, &x) in v.iter().enumerate() {
        finite(&format!("{field}[{i}]"), x)?;
    }
    Ok(Vector3::from(v))
}

// ---------------------------------------------------------------------------
// [vehicle]
// ---------------------------------------------------------------------------

/// `[vehicle]`: the true rigid body of (6). Defaults: the paper's vehicle.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleConfig {
    /// Mass `m`, kg (default 0.456, the paper's true vehicle).
    pub mass_kg: f64,
    /// Principal moments of inertia, the diagonal of `J` in the FRD body frame,
    /// kg m² (default [0.0022, 0.0025, 0.0045]).
    pub inertia_kg_m2: [f64; 3],
    /// Gravitational acceleration `g`, m/s² (default 9.81).
    pub gravity_m_s2: f64,
}

impl Default for VehicleConfig {
    fn default() -> Self {
        Self {
            mass_kg: 0.456,
            inertia_kg_m2: [0.0022, 0.0025, 0.0045],
            gravity_m_s2: STANDARD_GRAVITY,
        }
    }
}

/// Validated vehicle parameters (SI).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehicleParams {
    mass: f64,
    inertia: Matrix3<f64>,
    inertia_inv: Matrix3<f64>,
    gravity: f64,
}

impl VehicleParams {
    /// Mass `m`, kg.
    pub fn mass(&self) -> f64 {
        self.mass
    }

    /// Inertia matrix `J` (body frame), kg m².
    pub fn inertia(&self) -> &Matrix3<f64> {
        &self.inertia
    }

    /// `J⁻¹`, 1/(kg m²).
    pub fn inertia_inv(&self) -> &Matrix3<f64> {
        &self.inertia_inv
    }

    /// Gravitational acceleration `g`, m/s².
    pub fn gravity(&self) -> f64 {
        self.gravity
    }
}

impl VehicleConfig {
    /// Checks `m > 0`, `g ≥ 0`, and that `J` is a rigid body's inertia:
    /// positive definite and `J_i ≤ J_j + J_k`.
    pub fn validate(&self) -> Result<VehicleParams, ConfigError> {
        let mass = positive("vehicle.mass_kg", self.mass_kg)?;
        let gravity = non_negative("vehicle.gravity_m_s2", self.gravity_m_s2)?;
        let j = self.inertia_kg_m2;
        for (i, &ji) in j.iter().enumerate() {
            positive(&format!("vehicle.inertia_kg_m2[{i}]"), ji)?;
        }
        for axis in 0..3 {
            let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
            if j[axis] > j[a] + j[b] {
                return Err(ConfigError::InertiaTriangle { inertia: j, axis });
            }
        }
        let d = Vector3::from(j);
        Ok(VehicleParams {
            mass,
            inertia: Matrix3::from_diagonal(&d),
            inertia_inv: Matrix3::from_diagonal(&d.map(|x| 1.0 / x)),
            gravity,
        })
    }
}

// ---------------------------------------------------------------------------
// [actuator]
// ---------------------------------------------------------------------------

/// `[actuator]`: the four rotors of the X-configuration quadrotor (see
/// [`crate::actuator`] for the geometry, numbering and saturation policy).
///
/// The default is the IDEAL actuator of the paper's noise-free simulation:
/// `limits_enabled = false` (the mixer passes the commanded wrench through
/// exactly, whatever its size) and no motor lag. The default geometry and the
/// 0–10 N per-rotor range only take effect when `limits_enabled` is switched
/// on. With them on, the paper's run (Section VII, with or without integral
/// action) never saturates: its rotor demands stay within about 0.64–2.15 N.
/// But the almost-global starts do: near upside down the attitude loop asks
/// for a yaw torque of about 0.27 N m, i.e. about -2.9 N on the clockwise
/// rotors, which no real rotor gives; so the ideal default does not clip.
/// See [`ActuatorConfig::ar_drone_2`] for a realistic actuator.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActuatorConfig {
    /// Distance `l` from the centre of mass to each rotor hub, m (default 0.18).
    pub arm_length_m: f64,
    /// Yaw moment coefficient `c` of a rotor, m: rotor `i` adds `±c f_i` to
    /// `τ_z` (+ for counter-clockwise rotors seen from above); default 0.016.
    pub yaw_moment_coefficient_m: f64,
    /// Smallest thrust one rotor can produce, N (default 0).
    pub rotor_thrust_min_n: f64,
    /// Largest thrust one rotor can produce, N (default 10).
    pub rotor_thrust_max_n: f64,
    /// First-order motor (thrust) time constant `τ_m`, ms; 0 = no lag (default 0).
    pub motor_time_constant_ms: f64,
    /// Apply the per-rotor thrust limits and the saturation policy (default
    /// false: ideal actuator).
    pub limits_enabled: bool,
}

impl Default for ActuatorConfig {
    fn default() -> Self {
        Self {
            arm_length_m: 0.18,
            yaw_moment_coefficient_m: 0.016,
            rotor_thrust_min_n: 0.0,
            rotor_thrust_max_n: 10.0,
            motor_time_constant_ms: 0.0,
            limits_enabled: false,
        }
    }
}

impl ActuatorConfig {
    /// An AR.Drone 2.0-like actuator (the vehicle the paper imitates), limits on.
    ///
    /// These are engineering estimates, not measured data; sources and assumptions:
    /// - `arm_length_m = 0.18`: the AR.Drone 2.0 rotor hubs sit on a square
    ///   roughly 0.25 m on a side (about 0.36 m hub to hub across the
    ///   diagonal), i.e. about 0.18 m from the centre.
    /// - `yaw_moment_coefficient_m = 0.016`: ratio of rotor drag torque to
    ///   thrust typical of 7-8 inch low-pitch propellers (0.01–0.02 m).
    /// - `rotor_thrust_max_n = 2.3`: total 9.2 N, a thrust-to-weight ratio of
    ///   about 2 for the paper's 0.456 kg vehicle (4.47 N weight); published
    ///   AR.Drone figures give 2–2.5 N per rotor.
    /// - `rotor_thrust_min_n = 0`: the rotors do not reverse.
    /// - `motor_time_constant_ms = 30`: small brushless motors with light
    ///   propellers have thrust time constants of 20–50 ms.
    pub fn ar_drone_2() -> Self {
        Self {
            arm_length_m: 0.18,
            yaw_moment_coefficient_m: 0.016,
            rotor_thrust_min_n: 0.0,
            rotor_thrust_max_n: 2.3,
            motor_time_constant_ms: 30.0,
            limits_enabled: true,
        }
    }

    /// Checks positive geometry, `0 ≤ min < max` and a non-negative time constant.
    pub fn validate(&self) -> Result<ActuatorParams, ConfigError> {
        let arm_length = positive("actuator.arm_length_m", self.arm_length_m)?;
        let yaw_moment_coefficient = positive(
            "actuator.yaw_moment_coefficient_m",
            self.yaw_moment_coefficient_m,
        )?;
        let min = non_negative("actuator.rotor_thrust_min_n", self.rotor_thrust_min_n)?;
        let max = positive("actuator.rotor_thrust_max_n", self.rotor_thrust_max_n)?;
        if max <= min {
            return Err(ConfigError::LimitsNotOrdered { min, max });
        }
        let tau_ms = non_negative(
            "actuator.motor_time_constant_ms",
            self.motor_time_constant_ms,
        )?;
        Ok(ActuatorParams {
            arm_length,
            yaw_moment_coefficient,
            rotor_thrust_min: min,
            rotor_thrust_max: max,
            motor_time_constant: tau_ms * 1e-3,
            limits_enabled: self.limits_enabled,
        })
    }
}

/// Validated actuator parameters (SI: m, N, s).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActuatorParams {
    arm_length: f64,
    yaw_moment_coefficient: f64,
    rotor_thrust_min: f64,
    rotor_thrust_max: f64,
    motor_time_constant: f64,
    limits_enabled: bool,
}

impl ActuatorParams {
    /// Arm length `l`, m.
    pub fn arm_length(&self) -> f64 {
        self.arm_length
    }

    /// Yaw moment coefficient `c`, m.
    pub fn yaw_moment_coefficient(&self) -> f64 {
        self.yaw_moment_coefficient
    }

    /// Per-rotor thrust floor, N.
    pub fn rotor_thrust_min(&self) -> f64 {
        self.rotor_thrust_min
    }

    /// Per-rotor thrust ceiling, N.
    pub fn rotor_thrust_max(&self) -> f64 {
        self.rotor_thrust_max
    }

    /// Motor time constant `τ_m`, s (0 = no lag).
    pub fn motor_time_constant(&self) -> f64 {
        self.motor_time_constant
    }

    /// Whether the limits and the saturation policy apply.
    pub fn limits_enabled(&self) -> bool {
        self.limits_enabled
    }
}

// ---------------------------------------------------------------------------
// [disturbance]
// ---------------------------------------------------------------------------

/// `[disturbance]`: a constant external wrench (default zero).
#[derive(Clone, Debug, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct DisturbanceConfig {
    /// Force on the centre of mass in the inertial NED frame, N (default 0).
    pub force_n: [f64; 3],
    /// Torque in the FRD body frame, N m (default 0).
    pub torque_nm: [f64; 3],
}

impl DisturbanceConfig {
    /// Checks that every component is finite.
    pub fn validate(&self) -> Result<Disturbance, ConfigError> {
        Ok(Disturbance {
            force: finite_vector("disturbance.force_n", self.force_n)?,
            torque: finite_vector("disturbance.torque_nm", self.torque_nm)?,
        })
    }
}

/// A constant external wrench acting on the vehicle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Disturbance {
    /// Force on the centre of mass, inertial NED frame, N.
    pub force: Vector3<f64>,
    /// Torque, FRD body frame, N m.
    pub torque: Vector3<f64>,
}

impl Disturbance {
    /// No disturbance.
    pub fn zero() -> Self {
        Self {
            force: Vector3::zeros(),
            torque: Vector3::zeros(),
        }
    }

    /// Every component is finite.
    pub fn is_finite(&self) -> bool {
        self.force
            .iter()
            .chain(self.torque.iter())
            .all(|x| x.is_finite())
    }
}

impl Default for Disturbance {
    fn default() -> Self {
        Self::zero()
    }
}

// ---------------------------------------------------------------------------
// [plant.ground]
// ---------------------------------------------------------------------------

/// `[plant.ground]`: a horizontal ground plane the vehicle can rest on, take
/// off from and land on (the model: [`crate::ground`]). Off by default.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundConfig {
    /// Simulate the ground (default false: free flight everywhere, the
    /// paper's mid-air start).
    pub enabled: bool,
    /// The plane's inertial down-coordinate `z_g`, m (default 0). NED: the
    /// vehicle is on the ground at `ρ_z = z_g` and above it for `ρ_z < z_g`;
    /// 1 m above a ground at 0 is `ρ_z = -1`.
    pub height_m: f64,
    /// Coulomb friction coefficient `μ` between the legs and the ground, used
    /// for static and kinetic friction, ≥ 0 (default 0.6).
    pub friction: f64,
    /// Effective radius `r_f` of the legs' contact, m, ≥ 0 (default 0.1): the
    /// friction torque about the vertical is at most `μ N r_f`.
    pub yaw_friction_radius_m: f64,
}

impl Default for GroundConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            height_m: 0.0,
            friction: 0.6,
            yaw_friction_radius_m: 0.1,
        }
    }
}

impl GroundConfig {
    /// Checks a finite `height_m` and finite, non-negative `friction` and
    /// `yaw_friction_radius_m` (also when `enabled = false`, so a bad value
    /// is caught before someone switches the ground on).
    pub fn validate(&self) -> Result<GroundParams, ConfigError> {
        Ok(GroundParams {
            enabled: self.enabled,
            height: finite("plant.ground.height_m", self.height_m)?,
            friction: non_negative("plant.ground.friction", self.friction)?,
            yaw_friction_radius: non_negative(
                "plant.ground.yaw_friction_radius_m",
                self.yaw_friction_radius_m,
            )?,
        })
    }
}

/// Validated ground parameters (SI). The default is no ground.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundParams {
    enabled: bool,
    height: f64,
    friction: f64,
    yaw_friction_radius: f64,
}

impl Default for GroundParams {
    fn default() -> Self {
        Self::disabled()
    }
}

impl GroundParams {
    /// No ground (the defaults of [`GroundConfig`] with `enabled = false`).
    pub fn disabled() -> Self {
        Self {
            enabled: false,
            height: 0.0,
            friction: 0.6,
            yaw_friction_radius: 0.1,
        }
    }

    /// Whether the ground is simulated.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// The plane's inertial down-coordinate `z_g`, m.
    pub fn height(&self) -> f64 {
        self.height
    }

    /// Coulomb friction coefficient `μ` (static and kinetic).
    pub fn friction(&self) -> f64 {
        self.friction
    }

    /// Effective contact radius `r_f` of the yaw friction torque `μ N r_f`, m.
    pub fn yaw_friction_radius(&self) -> f64 {
        self.yaw_friction_radius
    }

    /// A vehicle resting on this ground: `ρ = (north, east, z_g)`, level with
    /// yaw `yaw_rad` (`R = R_z(ψ)`), at rest. The initial state of a mission
    /// that starts landed.
    pub fn resting_state(&self, north_m: f64, east_m: f64, yaw_rad: f64) -> RigidBodyState {
        RigidBodyState {
            rho: Vector3::new(north_m, east_m, self.height),
            r: so3::rot_z(yaw_rad),
            nu: Vector3::zeros(),
            omega: Vector3::zeros(),
        }
    }
}

// ---------------------------------------------------------------------------
// The whole plant
// ---------------------------------------------------------------------------

/// The plant: vehicle, actuator, disturbance and the integrator's substeps.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantConfig {
    pub vehicle: VehicleConfig,
    pub actuator: ActuatorConfig,
    pub disturbance: DisturbanceConfig,
    /// Integrator substeps per [`crate::Plant::step`] call (default 4: 0.5 ms at 500 Hz).
    pub substeps: u32,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            vehicle: VehicleConfig::default(),
            actuator: ActuatorConfig::default(),
            disturbance: DisturbanceConfig::default(),
            substeps: 4,
        }
    }
}

impl PlantConfig {
    /// Validates every section (see their `validate`) and `1 ≤ substeps ≤ 1000`.
    /// The parameters have no ground; see [`PlantParams::with_ground`].
    pub fn validate(&self) -> Result<PlantParams, ConfigError> {
        if self.substeps == 0 || self.substeps > MAX_SUBSTEPS {
            return Err(ConfigError::Substeps {
                value: self.substeps,
                max: MAX_SUBSTEPS,
            });
        }
        Ok(PlantParams {
            vehicle: self.vehicle.validate()?,
            actuator: self.actuator.validate()?,
            disturbance: self.disturbance.validate()?,
            substeps: self.substeps,
            ground: GroundParams::disabled(),
        })
    }
}

/// Validated plant parameters, the input of [`crate::Plant::new`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlantParams {
    vehicle: VehicleParams,
    actuator: ActuatorParams,
    disturbance: Disturbance,
    substeps: u32,
    ground: GroundParams,
}

impl PlantParams {
    /// The true rigid body.
    pub fn vehicle(&self) -> &VehicleParams {
        &self.vehicle
    }

    /// The rotors.
    pub fn actuator(&self) -> &ActuatorParams {
        &self.actuator
    }

    /// The configured constant disturbance.
    pub fn disturbance(&self) -> &Disturbance {
        &self.disturbance
    }

    /// Integrator substeps per [`crate::Plant::step`] call (≥ 1).
    pub fn substeps(&self) -> u32 {
        self.substeps
    }

    /// The ground plane (`[plant.ground]`; disabled unless set with
    /// [`PlantParams::with_ground`]).
    pub fn ground(&self) -> &GroundParams {
        &self.ground
    }

    /// The same parameters with the ground `ground`.
    #[must_use]
    pub fn with_ground(self, ground: GroundParams) -> Self {
        Self { ground, ..self }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err_of(cfg: &PlantConfig) -> String {
        cfg.validate().expect_err("must be refused").to_string()
    }

    #[test]
    fn defaults_are_the_papers_vehicle_with_an_ideal_actuator() {
        let p = PlantConfig::default()
            .validate()
            .expect("defaults are valid");
        assert_eq!(p.vehicle().mass(), 0.456);
        assert_eq!(
            *p.vehicle().inertia(),
            Matrix3::from_diagonal(&Vector3::new(0.0022, 0.0025, 0.0045))
        );
        assert_eq!(p.vehicle().gravity(), 9.81);
        assert_eq!(p.substeps(), 4);
        assert_eq!(p.actuator().motor_time_constant(), 0.0);
        assert!(!p.actuator().limits_enabled());
        assert_eq!(*p.disturbance(), Disturbance::zero());
        let j = p.vehicle().inertia() * p.vehicle().inertia_inv();
        assert!((j - Matrix3::identity()).amax() < 1e-15);
    }

    #[test]
    fn the_ar_drone_actuator_is_valid_and_limited() {
        let a = ActuatorConfig::ar_drone_2().validate().expect("valid");
        assert!(a.limits_enabled());
        assert_eq!(a.motor_time_constant(), 0.030);
        // Thrust-to-weight of about 2 for the paper's vehicle.
        let tw = 4.0 * a.rotor_thrust_max() / (0.456 * 9.81);
        assert!((1.8..2.5).contains(&tw), "{tw}");
    }

    #[test]
    fn negative_mass_is_refused_with_the_field_named() {
        let mut cfg = PlantConfig::default();
        cfg.vehicle.mass_kg = -1.0;
        assert_eq!(err_of(&cfg), "vehicle.mass_kg must be positive, got -1");
        cfg.vehicle.mass_kg = f64::NAN;
        assert_eq!(err_of(&cfg), "vehicle.mass_kg must be finite, got NaN");
    }

    #[test]
    fn inertia_that_is_not_positive_definite_is_refused() {
        let mut cfg = PlantConfig::default();
        cfg.vehicle.inertia_kg_m2 = [0.0022, 0.0, 0.0045];
        assert_eq!(
            err_of(&cfg),
            "vehicle.inertia_kg_m2[1] must be positive, got 0"
        );
        cfg.vehicle.inertia_kg_m2 = [-0.0022, 0.0025, 0.0045];
        assert!(err_of(&cfg).starts_with("vehicle.inertia_kg_m2[0] must be positive"));
    }

    #[test]
    fn inertia_violating_the_triangle_inequality_is_refused() {
        let mut cfg = PlantConfig::default();
        cfg.vehicle.inertia_kg_m2 = [0.001, 0.001, 0.0045];
        let e = err_of(&cfg);
        assert!(
            e.starts_with("vehicle.inertia_kg_m2 must satisfy the triangle inequality"),
            "{e}"
        );
        assert!(e.contains("component 2"), "{e}");
        // A flat plate (J_z = J_x + J_y) is still a rigid body.
        cfg.vehicle.inertia_kg_m2 = [0.002, 0.0025, 0.0045];
        assert!(cfg.validate().is_ok());
    }

    #[test]
    fn unordered_or_negative_rotor_limits_are_refused() {
        let mut cfg = PlantConfig::default();
        cfg.actuator.rotor_thrust_min_n = 3.0;
        cfg.actuator.rotor_thrust_max_n = 2.0;
        let e = err_of(&cfg);
        assert!(
            e.contains("actuator.rotor_thrust_max_n") && e.contains("got max 2 <= min 3"),
            "{e}"
        );
        cfg.actuator.rotor_thrust_min_n = -0.5;
        assert_eq!(
            err_of(&cfg),
            "actuator.rotor_thrust_min_n must be non-negative, got -0.5"
        );
    }

    /// A change to a valid config and the start of the error it must cause.
    type BadCase = (fn(&mut PlantConfig), &'static str);

    #[test]
    fn other_bad_values_are_refused_with_their_field() {
        let cases: [BadCase; 6] = [
            (
                |c| c.actuator.arm_length_m = 0.0,
                "actuator.arm_length_m must be positive, got 0",
            ),
            (
                |c| c.actuator.yaw_moment_coefficient_m = -0.01,
                "actuator.yaw_moment_coefficient_m must be positive",
            ),
            (
                |c| c.actuator.motor_time_constant_ms = -5.0,
                "actuator.motor_time_constant_ms must be non-negative",
            ),
            (
                |c| c.vehicle.gravity_m_s2 = f64::INFINITY,
                "vehicle.gravity_m_s2 must be finite",
            ),
            (
                |c| c.disturbance.torque_nm[2] = f64::NAN,
                "disturbance.torque_nm[2] must be finite",
            ),
            (
                |c| c.substeps = 0,
                "plant.substeps must be in 1..=1000, got 0",
            ),
        ];
        for (modify, expected) in cases {
            let mut cfg = PlantConfig::default();
            modify(&mut cfg);
            let e = err_of(&cfg);
            assert!(e.starts_with(expected), "{e} (expected {expected})");
        }
    }

    #[test]
    fn unknown_keys_are_refused_with_their_name() {
        let e = toml::from_str::<PlantConfig>("[vehicle]\nmass_kgs = 0.5\n").expect_err("typo");
        assert!(e.to_string().contains("mass_kgs"), "{e}");
        let e =
            toml::from_str::<ActuatorConfig>("rotor_thrust_max = 3.0\n").expect_err("missing unit");
        assert!(e.to_string().contains("rotor_thrust_max"), "{e}");
        let e =
            toml::from_str::<DisturbanceConfig>("force = [0.0, 0.0, 1.0]\n").expect_err("unknown");
        assert!(e.to_string().contains("force"), "{e}");
    }

    #[test]
    fn sections_parse_individually_and_missing_keys_take_defaults() {
        let v: VehicleConfig = toml::from_str("mass_kg = 0.48\n").expect("valid");
        assert_eq!(v.mass_kg, 0.48);
        assert_eq!(v.inertia_kg_m2, VehicleConfig::default().inertia_kg_m2);
        let a: ActuatorConfig =
            toml::from_str("limits_enabled = true\nmotor_time_constant_ms = 25\n").expect("valid");
        assert!(a.validate().expect("valid").limits_enabled());
        assert_eq!(a.validate().expect("valid").motor_time_constant(), 0.025);
        let d: DisturbanceConfig = toml::from_str("force_n = [0.1, 0.0, -0.2]\n").expect("valid");
        assert_eq!(
            d.validate().expect("valid").force,
            Vector3::new(0.1, 0.0, -0.2)
        );
        let p: PlantConfig =
            toml::from_str("substeps = 8\n[vehicle]\nmass_kg = 0.5\n").expect("valid");
        let p = p.validate().expect("valid");
        assert_eq!((p.substeps(), p.vehicle().mass()), (8, 0.5));
        let empty: PlantConfig = toml::from_str("").expect("empty is valid");
        assert_eq!(empty, PlantConfig::default());
    }

    #[test]
    fn the_ground_is_off_by_default_and_its_keys_have_documented_defaults() {
        let p = PlantConfig::default().validate().expect("defaults");
        assert_eq!(*p.ground(), GroundParams::disabled());
        let g = GroundConfig::default().validate().expect("defaults");
        assert_eq!(g, GroundParams::disabled());
        assert!(!g.enabled());
        assert_eq!(
            (g.height(), g.friction(), g.yaw_friction_radius()),
            (0.0, 0.6, 0.1)
        );
        let on: GroundConfig =
            toml::from_str("enabled = true\nheight_m = -1.5\nfriction = 0.9\n").expect("valid");
        let on = on.validate().expect("valid");
        assert!(on.enabled() && on.height() == -1.5 && on.friction() == 0.9);
        assert_eq!(on.yaw_friction_radius(), 0.1);
        let p = p.with_ground(on);
        assert_eq!(*p.ground(), on);
        assert_eq!(p.substeps(), 4);
        let rest = on.resting_state(1.0, 2.0, 0.5);
        assert_eq!(rest.rho, Vector3::new(1.0, 2.0, -1.5));
        assert_eq!(rest.r, so3::rot_z(0.5));
        assert_eq!((rest.nu, rest.omega), (Vector3::zeros(), Vector3::zeros()));
    }

    #[test]
    fn bad_ground_values_and_unknown_ground_keys_are_refused_with_their_name() {
        let cases: [(GroundConfig, &str); 4] = [
            (
                GroundConfig {
                    friction: -0.1,
                    ..GroundConfig::default()
                },
                "plant.ground.friction must be non-negative, got -0.1",
            ),
            (
                GroundConfig {
                    friction: f64::INFINITY,
                    ..GroundConfig::default()
                },
                "plant.ground.friction must be finite, got inf",
            ),
            (
                GroundConfig {
                    height_m: f64::NAN,
                    ..GroundConfig::default()
                },
                "plant.ground.height_m must be finite, got NaN",
            ),
            (
                GroundConfig {
                    enabled: true,
                    yaw_friction_radius_m: -1.0,
                    ..GroundConfig::default()
                },
                "plant.ground.yaw_friction_radius_m must be non-negative, got -1",
            ),
        ];
        for (cfg, expected) in cases {
            let e = cfg.validate().expect_err("must be refused").to_string();
            assert_eq!(e, expected);
        }
        let e = toml::from_str::<GroundConfig>("height = 1.0\n").expect_err("missing unit");
        assert!(e.to_string().contains("height"), "{e}");
        let e = toml::from_str::<GroundConfig>("mu = 0.5\n").expect_err("unknown");
        assert!(e.to_string().contains("mu"), "{e}");
    }
}
