//! The whole-scenario configuration: one TOML file with a table per concern.
//!
//! | table           | type                                  | read by                 |
//! |-----------------|---------------------------------------|-------------------------|
//! | `[vehicle]`     | [`se3_plant::config::VehicleConfig`]  | plant (true vehicle)    |
//! | `[actuator]`    | [`se3_plant::config::ActuatorConfig`] | plant                   |
//! | `[disturbance]` | [`se3_plant::config::DisturbanceConfig`] | plant                |
//! | `[plant]`       | [`se3_plant::core::PlantSection`]     | plant (integrator, ground) |
//! | `[controller]`  | [`se3_controller::config::ControllerConfig`] | controller       |
//! | `[reference]`   | [`se3_controller::reference::ReferenceConfig`] | controller     |
//! | `[initial]`     | [`InitialConfig`]                     | plant (initial state)   |
//! | `[sim]`         | [`SimConfig`]                         | `se3 sim`, `se3 run`    |
//! | `[montecarlo]`  | [`MonteCarloConfig`]                  | `se3 montecarlo`        |
//! | `[sensors]`     | [`se3_estimator::config::SensorConfig`] | `se3-sensors` (stack) |
//! | `[estimator]`   | [`se3_estimator::config::EstimatorConfig`] | `se3-estimator` (stack) |
//! | `[stack]`       | [`se3_node::config::StackConfig`]   | every process (stack)   |
//! | `[failsafe]`    | [`se3_controller::ladder::FailsafeConfig`] | `se3-controller` (stack) |
//! | `[faults]`      | [`se3_node::faults::FaultsConfig`]    | every process (tests only) |
//! | `[commander]`   | [`se3_controller::commander::CommanderConfig`] | `se3-commander` (mission stack) |
//! | `[mission]`     | [`se3_controller::commander::mission::MissionFile`] | `se3-commander` (`se3 run --mission`) |
//!
//! Parsing is strict: an unknown or misspelled key anywhere is an error that
//! names it. Every key has a documented default; the defaults together are the
//! paper's simulation scenario (Section VII) with ideal actuators, so an empty
//! file is the paper scenario.

use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use se3_controller::reference::PAPER_PRINTED_ATTITUDE;
use se3_core::{RigidBodyState, so3};
use serde::Deserialize;

/// A problem with a scenario file, naming the file and the field.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("invalid config {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("invalid config {origin}: {field}: {message}")]
    Invalid {
        origin: String,
        field: String,
        message: String,
    },
    /// A section's own validation failed; its message names the field.
    #[error("invalid config {origin}: {message}")]
    Section { origin: String, message: String },
}

/// Largest scenario file read, bytes (a checked-in one is a few kB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Reads a scenario file: a regular file of at most [`MAX_CONFIG_BYTES`]. A
/// FIFO, a terminal or a device is refused before it is opened (reading one
/// could block forever or never end).
pub fn read_config_text(path: &Path) -> Result<String, ScenarioError> {
    use std::io::Read;
    let read_error = |source| ScenarioError::Read {
        path: path.display().to_string(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(read_error)?;
    if !meta.is_file() {
        return Err(read_error(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a regular file (a FIFO, device or directory is not read)",
        )));
    }
    let file = std::fs::File::open(path).map_err(read_error)?;
    let mut text = String::new();
    file.take(MAX_CONFIG_BYTES + 1)
        .read_to_string(&mut text)
        .map_err(read_error)?;
    if text.len() as u64 > MAX_CONFIG_BYTES {
        return Err(read_error(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("larger than {MAX_CONFIG_BYTES} bytes"),
        )));
    }
    Ok(text)
}

/// `[initial]`: the vehicle's initial state (default: the paper's).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InitialConfig {
    /// Position ρ(0), NED, m. Default `[-1, 0.7, 4]`.
    pub position_m: [f64; 3],
    /// Body velocity ν(0), FRD, m/s. Default `[0.1, -0.8, 0.7]`.
    pub velocity_body_m_s: [f64; 3],
    /// Body angular velocity ω(0), FRD, rad/s. Default `[-1, 0.3, -2]`.
    pub angular_velocity_rad_s: [f64; 3],
    /// Attitude R(0) (body to NED) by rows. It is projected onto the nearest
    /// rotation (polar decomposition); a matrix more than 0.1 (Frobenius) from
    /// any rotation is refused. Default: the paper's printed matrix, whose
    /// projection is given in the math doc.
    pub attitude_rows: [[f64; 3]; 3],
}

impl Default for InitialConfig {
    fn default() -> Self {
        Self {
            position_m: [-1.0, 0.7, 4.0],
            velocity_body_m_s: [0.1, -0.8, 0.7],
            angular_velocity_rad_s: [-1.0, 0.3, -2.0],
            attitude_rows: PAPER_PRINTED_ATTITUDE,
        }
    }
}

impl InitialConfig {
    /// The initial rigid-body state, or a message naming the bad field.
    pub fn state(&self) -> Result<RigidBodyState, (String, String)> {
        let finite = |field: &str, v: &[f64]| {
            if v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err((
                    format!("initial.{field}"),
                    format!("must be finite, got {v:?}"),
                ))
            }
        };
        finite("position_m", &self.position_m)?;
        finite("velocity_body_m_s", &self.velocity_body_m_s)?;
        finite("angular_velocity_rad_s", &self.angular_velocity_rad_s)?;
        let rows = self.attitude_rows;
        finite("attitude_rows", &rows.concat())?;
        let m = Matrix3::from_fn(|i, j| rows[i][j]);
        let field = || "initial.attitude_rows".to_string();
        let r =
            so3::nearest_rotation(&m).ok_or_else(|| (field(), format!("is singular: {rows:?}")))?;
        if m.determinant() <= 0.0 {
            return Err((
                field(),
                format!("has det {:.3} <= 0: not a rotation", m.determinant()),
            ));
        }
        let distance = (r - m).norm();
        if distance > 0.1 {
            return Err((
                field(),
                format!("is {distance:.3} (Frobenius) from the nearest rotation: not a rotation"),
            ));
        }
        Ok(RigidBodyState {
            rho: Vector3::from(self.position_m),
            r,
            nu: Vector3::from(self.velocity_body_m_s),
            omega: Vector3::from(self.angular_velocity_rad_s),
        })
    }
}

/// `[sim]`: the run itself.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Simulated duration, s (default 30; `--duration` overrides).
    pub duration_s: f64,
    /// Control (and plant tick) rate, Hz (default 500).
    pub control_rate_hz: f64,
    /// Refuse to run when the gains cannot guarantee Remark 11's bound
    /// `|u| < f_r_min / m̂` (default false: warn only).
    pub strict_remark11: bool,
    /// Seed of every random number generator of the run (sensor noise,
    /// dropouts); `se3 run --seed` overrides. Default 0.
    pub seed: u64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            duration_s: 30.0,
            control_rate_hz: 500.0,
            strict_remark11: false,
            seed: 0,
        }
    }
}

/// `[montecarlo]`: random initial conditions around the reference's start.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MonteCarloConfig {
    /// Duration of each run, s (default 80: starts near upside down take 30–45 s).
    pub duration_s: f64,
    /// Largest initial position offset from ρ_r(0), m (uniform in a ball; default 3).
    pub position_offset_m: f64,
    /// Largest initial speed, m/s (uniform in a ball; default 2).
    pub velocity_m_s: f64,
    /// Largest initial angular rate, rad/s (uniform in a ball; default 3).
    pub angular_velocity_rad_s: f64,
    /// A run has converged when ε at the end is below this (default 1e-3).
    pub converged_epsilon: f64,
    /// The same through the stack (`se3 montecarlo --stack`) with real sensing
    /// (default 0.1): the sensors' noise and delays keep the true ε of a recovered
    /// flight at 0.02–0.05 (config/stack.toml's sensors), so `converged_epsilon`
    /// would count none. With ideal sensing (`sensors.ideal` and a pass-through
    /// estimator) the stack is the in-process loop and `converged_epsilon` applies.
    pub stack_converged_epsilon: f64,
    /// Use the model-matched vehicle `m = m̂` (default true, so that ε → 0).
    pub model_matched: bool,
    /// Also fly the two upside-down starts `diag(1,−1,−1)`, `diag(−1,1,−1)` (default true).
    pub upside_down_starts: bool,
}

impl Default for MonteCarloConfig {
    fn default() -> Self {
        Self {
            duration_s: 80.0,
            position_offset_m: 3.0,
            velocity_m_s: 2.0,
            angular_velocity_rad_s: 3.0,
            converged_epsilon: 1e-3,
            stack_converged_epsilon: 0.1,
            model_matched: true,
            upside_down_starts: true,
        }
    }
}

/// The whole scenario. `Scenario::default()` is the paper's scenario.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    pub vehicle: se3_plant::config::VehicleConfig,
    pub actuator: se3_plant::config::ActuatorConfig,
    pub disturbance: se3_plant::config::DisturbanceConfig,
    pub plant: se3_plant::core::PlantSection,
    pub controller: se3_controller::config::ControllerConfig,
    pub reference: se3_controller::reference::ReferenceConfig,
    pub initial: InitialConfig,
    pub sim: SimConfig,
    pub montecarlo: MonteCarloConfig,
    pub sensors: se3_estimator::config::SensorConfig,
    pub estimator: se3_estimator::config::EstimatorConfig,
    pub stack: se3_node::config::StackConfig,
    pub failsafe: se3_controller::ladder::FailsafeConfig,
    pub faults: se3_node::faults::FaultsConfig,
    /// `[mavlink]`: the se3-mavlink driver's table, checked by the driver itself
    /// when it starts (`stack.plant = "mavlink"`).
    pub mavlink: toml::Table,
    /// `[supervisor]`: restart policies of `se3 run`.
    pub supervisor: crate::run::supervisor::SupervisorConfig,
    /// `[commander]`: the flight state machine of a mission stack (`reference.kind =
    /// "commander"`).
    pub commander: se3_controller::commander::CommanderConfig,
    /// `[mission]`: what the commander flies on its own (`se3 run --mission FILE` puts the
    /// file here); none: it waits for the operator's requests.
    pub mission: Option<se3_controller::commander::mission::MissionFile>,
    /// `[bridge]`: the Zenoh bridge's table (`se3 run --bridge FILE` puts the file here);
    /// present: `se3 run` starts `se3-bridge` too, which checks the table when it starts.
    pub bridge: Option<toml::Table>,
}

impl Scenario {
    /// Parses a scenario from TOML text; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let scenario: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        scenario.check(origin)?;
        Ok(scenario)
    }

    /// Reads and parses a scenario file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = read_config_text(path)?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Checks what can be checked without building the models.
    fn check(&self, origin: &str) -> Result<(), ScenarioError> {
        let invalid = |field: &str, message: String| ScenarioError::Invalid {
            origin: origin.to_string(),
            field: field.to_string(),
            message,
        };
        self.initial.state().map_err(|(f, m)| invalid(&f, m))?;
        if !(self.sim.duration_s.is_finite() && self.sim.duration_s > 0.0) {
            return Err(invalid(
                "sim.duration_s",
                format!("must be positive, got {}", self.sim.duration_s),
            ));
        }
        if !(self.sim.control_rate_hz.is_finite() && self.sim.control_rate_hz >= 1.0) {
            return Err(invalid(
                "sim.control_rate_hz",
                format!("must be at least 1, got {}", self.sim.control_rate_hz),
            ));
        }
        if self.plant.substeps == 0 || self.plant.substeps > 1000 {
            return Err(invalid(
                "plant.substeps",
                format!("must be in 1..=1000, got {}", self.plant.substeps),
            ));
        }
        let (a, v) = (&self.actuator, &self.vehicle);
        let weight = v.mass_kg * v.gravity_m_s2;
        if a.limits_enabled && 4.0 * a.rotor_thrust_max_n < weight {
            return Err(invalid(
                "actuator.rotor_thrust_max_n",
                format!(
                    "= {} N gives at most {:.4} N from the four rotors, below the vehicle's weight {weight:.4} N \
                     (vehicle.mass_kg × vehicle.gravity_m_s2): a thrust-to-weight ratio of {:.3} < 1 cannot hover",
                    a.rotor_thrust_max_n,
                    4.0 * a.rotor_thrust_max_n,
                    4.0 * a.rotor_thrust_max_n / weight
                ),
            ));
        }
        let section = |message: String| ScenarioError::Section {
            origin: origin.to_string(),
            message,
        };
        self.plant_params().map_err(|e| section(e.to_string()))?;
        self.controller
            .build()
            .map_err(|e| section(e.to_string()))?;
        self.reference.build().map_err(|e| section(e.to_string()))?;
        let sensors = self
            .sensors
            .validate()
            .map_err(|e| section(e.to_string()))?;
        let estimator = self
            .estimator
            .validate()
            .map_err(|e| section(e.to_string()))?;
        estimator
            .check_covers_delay(sensors.position_delay_s)
            .map_err(|e| section(e.to_string()))?;
        self.stack.validate().map_err(|e| section(e.to_string()))?;
        self.failsafe
            .validate()
            .map_err(|e| section(e.to_string()))?;
        self.commander
            .validate()
            .map_err(|e| section(e.to_string()))?;
        if let Some(m) = &self.mission {
            m.validate().map_err(|e| section(format!("mission: {e}")))?;
            if !self.reference.is_commanded() {
                return Err(section(
                    "a [mission] is flown by the commander: set reference.kind = \"commander\" (se3 run --mission FILE does)"
                        .to_string(),
                ));
            }
        }
        let dt_ns = (1e9 / self.sim.control_rate_hz).round() as u64;
        self.faults
            .validate(dt_ns)
            .map_err(|e| section(e.to_string()))?;
        let mc = &self.montecarlo;
        for (field, v) in [
            ("montecarlo.duration_s", mc.duration_s),
            ("montecarlo.converged_epsilon", mc.converged_epsilon),
            (
                "montecarlo.stack_converged_epsilon",
                mc.stack_converged_epsilon,
            ),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(field, format!("must be positive, got {v}")));
            }
        }
        for (field, v) in [
            ("montecarlo.position_offset_m", mc.position_offset_m),
            ("montecarlo.velocity_m_s", mc.velocity_m_s),
            (
                "montecarlo.angular_velocity_rad_s",
                mc.angular_velocity_rad_s,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, format!("must be non-negative, got {v}")));
            }
        }
        Ok(())
    }

    /// The control period, s.
    pub fn control_period_s(&self) -> f64 {
        1.0 / self.sim.control_rate_hz
    }

    /// The plant configuration assembled from its tables.
    /// The validated plant, its ground included.
    pub fn plant_params(
        &self,
    ) -> Result<se3_plant::config::PlantParams, se3_plant::config::ConfigError> {
        self.plant.params(
            self.vehicle.clone(),
            self.actuator.clone(),
            self.disturbance.clone(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_file_is_the_paper_scenario() {
        let s = Scenario::from_toml("", "test").expect("empty is valid");
        let x0 = s.initial.state().expect("valid");
        assert!(so3::is_rotation(&x0.r, 1e-12));
        assert!((x0.r[(2, 1)] - 0.373902825).abs() < 1e-8);
        assert_eq!(s.sim.duration_s, 30.0);
    }

    #[test]
    fn unknown_keys_are_refused_with_their_name() {
        let err = Scenario::from_toml("[sim]\nduraton_s = 3\n", "test").expect_err("typo");
        assert!(err.to_string().contains("duraton_s"), "{err}");
        let err = Scenario::from_toml("[nonsense]\n", "test").expect_err("unknown table");
        assert!(err.to_string().contains("nonsense"), "{err}");
    }

    #[test]
    fn a_non_rotation_initial_attitude_is_refused() {
        let err = Scenario::from_toml(
            "[initial]\nattitude_rows = [[1,0,0],[0,1,0],[0,0,-1]]\n",
            "test",
        )
        .expect_err("reflection");
        assert!(err.to_string().contains("initial.attitude_rows"), "{err}");
    }

    #[test]
    fn a_vehicle_whose_rotors_cannot_lift_it_is_refused_by_field() {
        let err = Scenario::from_toml(
            "[actuator]\nlimits_enabled = true\nrotor_thrust_max_n = 0.01\n",
            "test",
        )
        .expect_err("thrust-to-weight below 1");
        let e = err.to_string();
        assert!(
            e.contains("actuator.rotor_thrust_max_n") && e.contains("cannot hover"),
            "{e}"
        );
        // Without limits the rotor maximum is not applied, so it is not checked.
        Scenario::from_toml("[actuator]\nrotor_thrust_max_n = 0.01\n", "test").expect("no limits");
        Scenario::from_toml(
            "[actuator]\nlimits_enabled = true\nrotor_thrust_max_n = 2.3\n",
            "test",
        )
        .expect("the AR.Drone-like actuator hovers");
    }

    #[test]
    fn a_fifo_or_a_directory_is_refused_as_config_without_blocking() {
        let dir = std::env::temp_dir().join(format!("se3-fifo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let fifo = dir.join("config.toml");
        let _ = std::fs::remove_file(&fifo);
        let made = std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .expect("mkfifo runs");
        assert!(made.success());
        // No writer ever opens it: reading it would block forever.
        let err = Scenario::load(&fifo).expect_err("a FIFO");
        assert!(err.to_string().contains("not a regular file"), "{err}");
        let err = Scenario::load(&dir).expect_err("a directory");
        assert!(err.to_string().contains("not a regular file"), "{err}");
        let _ = std::fs::remove_file(&fifo);
        let _ = std::fs::remove_dir(&dir);
    }

    #[test]
    fn every_checked_in_config_parses() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).expect("config dir") {
            let path = entry.expect("entry").path();
            if path.extension().is_some_and(|e| e == "toml") && !path.ends_with("iceoryx2.toml") {
                Scenario::load(&path).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
            }
        }
        assert!(n > 0, "no configs found in {}", dir.display());
    }
}
