//! The plant's per-tick logic, no I/O ([`PlantCore`]: the vehicle stepped under a command
//! or the failsafe wrench, its truth message), and the plant configuration from the
//! scenario's tables ([`plant_params`]). The node ([`crate::node`]), the simulator driver
//! and the MAVLink HIL simulator are built on it.

use se3_core::msg::{self, ActuatorCommand, VehicleTruth, truth_flags};
use se3_core::time::TimeBase;
use se3_core::{RigidBodyState, Wrench};
use se3_node::config::{self, FailsafeMode};
use se3_node::context::NodeError;

use crate::config::{
    ActuatorConfig, DisturbanceConfig, GroundConfig, PlantConfig, PlantParams, VehicleConfig,
};
use crate::ground::Touchdown;
use crate::plant::{Plant, StepReport};

/// `[plant]` of the scenario file: the integrator's substeps and the ground
/// (`[plant.ground]`, off by default).
#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantSection {
    pub substeps: u32,
    pub ground: GroundConfig,
}

impl Default for PlantSection {
    fn default() -> Self {
        Self {
            substeps: PlantConfig::default().substeps,
            ground: GroundConfig::default(),
        }
    }
}

/// The plant configuration from the tables `[vehicle]`, `[actuator]`, `[disturbance]`, `[plant]`
/// (with `[plant.ground]`).
pub fn plant_params(cfg: &config::ResolvedConfig) -> Result<PlantParams, NodeError> {
    let vehicle: VehicleConfig = cfg.section("vehicle")?;
    let actuator: ActuatorConfig = cfg.section("actuator")?;
    let disturbance: DisturbanceConfig = cfg.section("disturbance")?;
    let plant: PlantSection = cfg.section("plant")?;
    plant_params_of(vehicle, actuator, disturbance, &plant)
}

fn plant_params_of(
    vehicle: VehicleConfig,
    actuator: ActuatorConfig,
    disturbance: DisturbanceConfig,
    plant: &PlantSection,
) -> Result<PlantParams, NodeError> {
    plant
        .params(vehicle, actuator, disturbance)
        .map_err(|e| NodeError::Config(e.to_string()))
}

impl PlantSection {
    /// The validated plant of these tables, its ground included.
    pub fn params(
        &self,
        vehicle: VehicleConfig,
        actuator: ActuatorConfig,
        disturbance: DisturbanceConfig,
    ) -> Result<PlantParams, crate::config::ConfigError> {
        let params = PlantConfig {
            vehicle,
            actuator,
            disturbance,
            substeps: self.substeps,
        }
        .validate()?;
        Ok(params.with_ground(self.ground.validate()?))
    }
}

/// The plant's per-tick logic, no I/O.
pub struct PlantCore {
    plant: Plant,
    time: TimeBase,
    tick: u64,
    failsafe_wrench: Wrench,
    /// What the step that ended at the current tick did (`None` at tick 0).
    last_report: Option<StepReport>,
    last_flags: u32,
    applied: Option<(u64, u64)>,
    /// Steps whose command was not derived from the previous tick.
    pub stale_commands: u64,
}

impl PlantCore {
    pub fn new(
        params: PlantParams,
        initial: RigidBodyState,
        time: TimeBase,
        failsafe: FailsafeMode,
    ) -> Result<Self, NodeError> {
        let vehicle = *params.vehicle();
        let plant = Plant::try_new(params, initial)
            .map_err(|e| NodeError::Config(format!("initial state: {e}")))?;
        let failsafe_wrench = match failsafe {
            FailsafeMode::Hover => Wrench {
                f: vehicle.mass() * vehicle.gravity(),
                tau: nalgebra::Vector3::zeros(),
            },
            FailsafeMode::MotorsOff => Wrench::zero(),
        };
        Ok(Self {
            plant,
            time,
            tick: 0,
            failsafe_wrench,
            last_report: None,
            last_flags: 0,
            applied: None,
            stale_commands: 0,
        })
    }

    /// The run's time base.
    pub fn time(&self) -> TimeBase {
        self.time
    }

    /// The current tick (the truth about to be, or just, published).
    pub fn tick(&self) -> u64 {
        self.tick
    }

    pub fn failsafe_wrench(&self) -> Wrench {
        self.failsafe_wrench
    }

    pub fn state(&self) -> &RigidBodyState {
        self.plant.state()
    }

    /// The vehicle is in contact with the ground (always false without one).
    pub fn on_ground(&self) -> bool {
        self.plant.on_ground()
    }

    /// The most recent touch-down (its time, impact speed and tilt), if any.
    pub fn last_touchdown(&self) -> Option<Touchdown> {
        self.plant.last_touchdown()
    }

    /// The truth message of the current tick (header stamped by the outlet).
    pub fn truth(&self) -> VehicleTruth {
        let mut m = VehicleTruth::default();
        m.set_state(self.plant.state());
        let (achieved, rotors, specific_force) = match &self.last_report {
            Some(r) => (r.achieved, r.rotor_thrusts, r.specific_force_body),
            None => {
                let rotors = self.plant.rotor_thrusts();
                let w = self.plant.mixer().wrench(&rotors);
                (w, rotors, self.plant.specific_force_body(&w))
            }
        };
        m.achieved_thrust_n = achieved.f;
        m.achieved_torque_nm = achieved.tau.into();
        m.rotor_thrusts_n = rotors;
        // A crash's impulse may exceed the truth's range: reported at its edge.
        let range = msg::limits::TRUTH_SPECIFIC_FORCE_M_S2;
        m.specific_force_body_m_s2 = specific_force.map(|a| a.clamp(-range, range)).into();
        m.flags = self.last_flags;
        if self.plant.on_ground() {
            m.flags |= truth_flags::ON_GROUND;
        }
        (m.applied_command_seq, m.applied_command_tick) =
            self.applied.unwrap_or((u64::MAX, u64::MAX));
        m
    }

    /// Advances one tick under `command` (the failsafe wrench when `None`).
    pub fn step(&mut self, command: Option<&ActuatorCommand>) -> &StepReport {
        let mut flags = 0;
        let wrench = match command {
            Some(c) => {
                if c.header.tick != self.tick {
                    self.stale_commands += 1;
                    flags |= truth_flags::STALE_COMMAND;
                }
                self.applied = Some((c.header.seq, c.header.tick));
                c.wrench()
            }
            None => {
                flags |= truth_flags::FAILSAFE;
                self.failsafe_wrench
            }
        };
        let report = self.plant.step(&wrench, self.time.dt_s);
        if report.command_rejected {
            flags |= truth_flags::COMMAND_REJECTED;
        }
        if report.saturation.any() {
            flags |= truth_flags::SATURATED;
        }
        self.last_flags = flags;
        self.tick += 1;
        self.last_report.insert(report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use se3_core::msg::Header;

    fn core(failsafe: FailsafeMode) -> PlantCore {
        let params = PlantConfig::default().validate().expect("defaults");
        PlantCore::new(
            params,
            RigidBodyState::at_rest(),
            TimeBase::from_rate_hz(500.0),
            failsafe,
        )
        .expect("core")
    }

    #[test]
    fn tick_zero_reports_the_initial_hover_rotors() {
        let c = core(FailsafeMode::Hover);
        let t = c.truth();
        assert_eq!(t.validate(), Ok(()));
        let mg = 0.456 * 9.81;
        assert!(
            (t.achieved_thrust_n - mg).abs() < 1e-12,
            "{}",
            t.achieved_thrust_n
        );
        // Hover thrust at rest, level: the accelerometer reads -g along body z.
        assert!((t.specific_force_body_m_s2.z + 9.81).abs() < 1e-12);
        assert_eq!(t.applied_command_tick, u64::MAX);
    }

    #[test]
    fn the_failsafe_applies_hover_thrust_or_nothing() {
        let mut c = core(FailsafeMode::Hover);
        c.step(None);
        let t = c.truth();
        assert!(t.has_flag(truth_flags::FAILSAFE));
        assert!((t.achieved_thrust_n - 0.456 * 9.81).abs() < 1e-9);
        // Hover thrust keeps the vehicle at rest.
        assert!(c.state().rho.norm() < 1e-12);
        let mut c = core(FailsafeMode::MotorsOff);
        c.step(None);
        assert_eq!(c.truth().achieved_thrust_n, 0.0);
        assert!(c.state().nu.z > 0.0, "falls (NED z down)");
    }

    #[test]
    fn a_command_of_an_older_tick_counts_as_stale() {
        let mut c = core(FailsafeMode::Hover);
        let cmd = ActuatorCommand {
            header: Header {
                tick: 0,
                seq: 7,
                ..Default::default()
            },
            thrust_n: 0.456 * 9.81,
            ..Default::default()
        };
        c.step(Some(&cmd));
        assert_eq!(c.stale_commands, 0);
        assert_eq!(c.truth().applied_command_seq, 7);
        c.step(Some(&cmd));
        assert_eq!(c.stale_commands, 1);
        assert!(c.truth().has_flag(truth_flags::STALE_COMMAND));
        assert_eq!(c.tick(), 2);
    }

    fn grounded_core(section: &str, initial: RigidBodyState, failsafe: FailsafeMode) -> PlantCore {
        let plant: PlantSection = toml::from_str(section).expect("valid [plant]");
        let params = plant_params_of(
            VehicleConfig::default(),
            ActuatorConfig::default(),
            DisturbanceConfig::default(),
            &plant,
        )
        .expect("valid");
        PlantCore::new(params, initial, TimeBase::from_rate_hz(500.0), failsafe).expect("core")
    }

    #[test]
    fn the_plant_table_carries_the_ground_strictly() {
        let plant: PlantSection = toml::from_str("substeps = 2\n").expect("valid");
        assert!(!plant.ground.enabled && plant.substeps == 2);
        let plant: PlantSection =
            toml::from_str("substeps = 2\n[ground]\nenabled = true\nheight_m = 0.25\n")
                .expect("valid");
        let p = plant_params_of(
            VehicleConfig::default(),
            ActuatorConfig::default(),
            DisturbanceConfig::default(),
            &plant,
        )
        .expect("valid");
        assert!(p.ground().enabled() && p.ground().height() == 0.25 && p.substeps() == 2);
        let e = toml::from_str::<PlantSection>("[ground]\nfrictoin = 0.5\n").expect_err("typo");
        assert!(e.to_string().contains("frictoin"), "{e}");
        let plant: PlantSection = toml::from_str("[ground]\nfriction = -1\n").expect("parses");
        let e = plant_params_of(
            VehicleConfig::default(),
            ActuatorConfig::default(),
            DisturbanceConfig::default(),
            &plant,
        )
        .expect_err("negative friction");
        assert!(
            e.to_string()
                .contains("plant.ground.friction must be non-negative"),
            "{e}"
        );
    }

    #[test]
    fn a_core_on_the_ground_reports_contact_rests_and_reads_minus_g() {
        let section = "[ground]\nenabled = true\n";
        let rest = crate::GroundParams::disabled().resting_state(1.0, 2.0, 0.5);
        // Motors off on the ground: it stays put, and the accelerometer still reads -g.
        let mut c = grounded_core(section, rest, FailsafeMode::MotorsOff);
        assert!(c.on_ground() && c.last_touchdown().is_none());
        for _ in 0..100 {
            let report = c.step(None);
            assert!(report.on_ground && report.touchdown.is_none());
        }
        assert_eq!(*c.state(), rest);
        assert!((c.truth().specific_force_body_m_s2.z + 9.81).abs() < 1e-12);
        // Released 5 cm above it: lands, and the touch-down is kept.
        let above = RigidBodyState {
            rho: nalgebra::Vector3::new(0.0, 0.0, -0.05),
            ..RigidBodyState::at_rest()
        };
        let mut c = grounded_core(section, above, FailsafeMode::MotorsOff);
        // Tick 0 in the air with the hover rotors: -g as before.
        assert!((c.truth().specific_force_body_m_s2.z + 9.81).abs() < 1e-12);
        assert!(!c.on_ground());
        for _ in 0..100 {
            c.step(None);
        }
        let td = c.last_touchdown().expect("landed");
        assert!(c.on_ground());
        assert!((td.speed_m_s / (2.0 * 9.81 * 0.05f64).sqrt() - 1.0).abs() < 0.01);
        // An initial state below the ground is a configuration error.
        let below = RigidBodyState {
            rho: nalgebra::Vector3::new(0.0, 0.0, 0.1),
            ..RigidBodyState::at_rest()
        };
        let plant: PlantSection = toml::from_str(section).expect("valid");
        let params = plant_params_of(
            VehicleConfig::default(),
            ActuatorConfig::default(),
            DisturbanceConfig::default(),
            &plant,
        )
        .expect("valid");
        let e = PlantCore::new(
            params,
            below,
            TimeBase::from_rate_hz(500.0),
            FailsafeMode::Hover,
        )
        .err()
        .expect("refused");
        assert!(e.to_string().contains("below the ground"), "{e}");
    }
}
