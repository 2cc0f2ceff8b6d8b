//! The simulated vehicle: actuator plus rigid body, advanced one control
//! period at a time.
//!
//! [`Plant::step`] takes the controller's wrench command, held constant over
//! the period (zero-order hold), and
//! 1. allocates it once through the [`Mixer`] (saturation policy, if enabled);
//! 2. splits the period into `substeps` equal substeps; in each, the rotor
//!    thrusts follow their commands through the exact first-order lag (if
//!    `τ_m > 0`) and the wrench of their exact mean over the substep drives
//!    one RKMK4 step of (6) (see [`crate::integrator`]);
//! 3. reports the wrench achieved on average over the period, the rotor
//!    thrusts and the accelerometer's specific force at the period's end.
//!
//! A command that is not finite (or so large that the state would overflow)
//! is replaced by the zero wrench and flagged; a non-positive or non-finite
//! `dt` leaves the plant untouched and is flagged. Stepping never allocates
//! and never panics.

use nalgebra::Vector3;
use se3_core::{RigidBodyState, Wrench, so3};

use crate::actuator::{Mixer, SaturationReport, lag_factors, lag_step};
use crate::config::{Disturbance, PlantParams};
use crate::dynamics::specific_force_body;
use crate::integrator::rkmk4_step;

/// How far (largest entry of `RᵀR - I`) a given attitude may be from SO(3)
/// and still be accepted (and projected onto it) by [`Plant::try_set_state`].
/// The paper's printed initial attitude is about 0.03 away.
pub const ATTITUDE_PROJECTION_TOLERANCE: f64 = 0.1;

/// A value the plant refused to take.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum StateError {
    #[error("state must be finite (rho, r, nu, omega), got {0:?}")]
    NotFinite(Box<RigidBodyState>),
    #[error(
        "state attitude r must be a rotation matrix: det {det} (must be positive), \
         max |RᵀR - I| {orthonormality_error} (must be at most {ATTITUDE_PROJECTION_TOLERANCE})"
    )]
    NotARotation { det: f64, orthonormality_error: f64 },
    #[error("disturbance must be finite, got {0:?}")]
    DisturbanceNotFinite(Box<Disturbance>),
    #[error("rotor thrusts must be finite, got {0:?}")]
    RotorThrustsNotFinite([f64; 4]),
}

/// What one [`Plant::step`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepReport {
    /// The wrench the rotors produced, averaged over the period (with no motor
    /// lag: the allocation's achieved wrench, constant over the period).
    pub achieved: Wrench,
    /// Rotor thrusts at the end of the period, N, rotors 1–4.
    pub rotor_thrusts: [f64; 4],
    /// What the mixer's saturation policy did to the command.
    pub saturation: SaturationReport,
    /// Ideal accelerometer reading at the end of the period (FRD, m/s²): the
    /// specific force of the rotor thrusts acting just before `t + dt`.
    pub specific_force_body: Vector3<f64>,
    /// The command was not finite (or overflowed the state) and the zero
    /// wrench was applied instead.
    pub command_rejected: bool,
    /// `dt` was not finite and positive: nothing was advanced.
    pub dt_rejected: bool,
}

/// The simulated quadrotor (see the module doc).
#[derive(Clone, Debug)]
pub struct Plant {
    params: PlantParams,
    mixer: Mixer,
    disturbance: Disturbance,
    state: RigidBodyState,
    time: f64,
    /// Actual (lagged) rotor thrusts, N.
    rotor_thrusts: [f64; 4],
}

impl Plant {
    /// A plant at time 0 in the state `initial` (its attitude projected onto
    /// SO(3), see [`Plant::try_set_state`]), rotors at hover thrust `m g / 4`
    /// (within the limits, if enabled). An `initial` state that
    /// [`Plant::try_set_state`] refuses is replaced by
    /// [`RigidBodyState::at_rest`]; use [`Plant::try_new`] to get the error.
    pub fn new(params: PlantParams, initial: RigidBodyState) -> Self {
        let mut plant = Self::at_rest(params);
        // Refused: the plant stays at rest (documented).
        let _ = plant.try_set_state(initial);
        plant
    }

    /// Like [`Plant::new`], but refuses an unusable initial state.
    pub fn try_new(params: PlantParams, initial: RigidBodyState) -> Result<Self, StateError> {
        let mut plant = Self::at_rest(params);
        plant.try_set_state(initial)?;
        Ok(plant)
    }

    fn at_rest(params: PlantParams) -> Self {
        let mixer = Mixer::new(params.actuator());
        let hover = params.vehicle().mass() * params.vehicle().gravity() / 4.0;
        let (min, max) = mixer.limits();
        let hover = if mixer.limits_enabled() {
            hover.max(min).min(max)
        } else {
            hover
        };
        Self {
            disturbance: *params.disturbance(),
            params,
            mixer,
            state: RigidBodyState::at_rest(),
            time: 0.0,
            rotor_thrusts: [hover; 4],
        }
    }

    /// Advances the plant by `dt` seconds under `command` (held over the
    /// period); see the module doc. No allocation.
    pub fn step(&mut self, command: &Wrench, dt: f64) -> StepReport {
        let mut command_rejected = !command.is_finite();
        let command = if command_rejected {
            Wrench::zero()
        } else {
            *command
        };
        let allocation = self.mixer.allocate(&command);
        if !(dt.is_finite() && dt > 0.0) {
            let now = self.mixer.wrench(&self.rotor_thrusts);
            return StepReport {
                achieved: now,
                rotor_thrusts: self.rotor_thrusts,
                saturation: allocation.saturation,
                specific_force_body: self.specific_force(&now),
                command_rejected,
                dt_rejected: true,
            };
        }
        let (state0, thrusts0) = (self.state, self.rotor_thrusts);
        let mut achieved = self.advance(&allocation.rotor_thrusts, &allocation.achieved, dt);
        if !self.state.is_finite() {
            // Only a finite but astronomically large command (limits disabled) gets here.
            (self.state, self.rotor_thrusts) = (state0, thrusts0);
            let zero = self.mixer.allocate(&Wrench::zero());
            achieved = self.advance(&zero.rotor_thrusts, &zero.achieved, dt);
            command_rejected = true;
        }
        self.time += dt;
        let now = self.mixer.wrench(&self.rotor_thrusts);
        let end_wrench = if self.params.actuator().motor_time_constant() > 0.0 {
            now
        } else {
            achieved
        };
        StepReport {
            achieved,
            rotor_thrusts: self.rotor_thrusts,
            saturation: allocation.saturation,
            specific_force_body: self.specific_force(&end_wrench),
            command_rejected,
            dt_rejected: false,
        }
    }

    /// Integrates `substeps` substeps with the rotor commands `commands`
    /// (whose wrench is `wrench`); returns the mean wrench over `dt`.
    fn advance(&mut self, commands: &[f64; 4], wrench: &Wrench, dt: f64) -> Wrench {
        let n = self.params.substeps().max(1);
        let h = dt / f64::from(n);
        let tau_m = self.params.actuator().motor_time_constant();
        let vehicle = *self.params.vehicle();
        if tau_m > 0.0 {
            let start = self.rotor_thrusts;
            let factors = lag_factors(h, tau_m);
            for _ in 0..n {
                let mean = lag_step(&mut self.rotor_thrusts, commands, factors);
                let w = self.mixer.wrench(&mean);
                self.state = rkmk4_step(&vehicle, &self.state, &w, &self.disturbance, h);
            }
            // The exact mean over the whole period, from its start.
            let (_, beta) = lag_factors(dt, tau_m);
            let mean: [f64; 4] =
                std::array::from_fn(|i| commands[i] + (start[i] - commands[i]) * beta);
            self.mixer.wrench(&mean)
        } else {
            for _ in 0..n {
                self.state = rkmk4_step(&vehicle, &self.state, wrench, &self.disturbance, h);
            }
            self.rotor_thrusts = *commands;
            *wrench
        }
    }

    fn specific_force(&self, wrench: &Wrench) -> Vector3<f64> {
        specific_force_body(
            self.params.vehicle(),
            wrench,
            &self.disturbance,
            &self.state.r,
        )
    }

    /// The current state.
    pub fn state(&self) -> &RigidBodyState {
        &self.state
    }

    /// Simulated time, s (the sum of the accepted `dt`s).
    pub fn time(&self) -> f64 {
        self.time
    }

    /// The parameters the plant was built with.
    pub fn params(&self) -> &PlantParams {
        &self.params
    }

    /// The mixer.
    pub fn mixer(&self) -> &Mixer {
        &self.mixer
    }

    /// Actual (lagged) rotor thrusts, N.
    pub fn rotor_thrusts(&self) -> [f64; 4] {
        self.rotor_thrusts
    }

    /// The disturbance currently acting.
    pub fn disturbance(&self) -> &Disturbance {
        &self.disturbance
    }

    /// Replaces the state (time and rotor thrusts unchanged); see
    /// [`Plant::try_set_state`]. A refused state leaves the plant unchanged.
    pub fn set_state(&mut self, state: RigidBodyState) {
        // Refused: unchanged (documented); callers who care use try_set_state.
        let _ = self.try_set_state(state);
    }

    /// Replaces the state. The attitude is projected onto SO(3) (nearest
    /// rotation) unless it already is a rotation to 1e-12; a state that is not
    /// finite, or whose attitude is not within
    /// [`ATTITUDE_PROJECTION_TOLERANCE`] of a proper rotation, is refused.
    pub fn try_set_state(&mut self, state: RigidBodyState) -> Result<(), StateError> {
        if !state.is_finite() {
            return Err(StateError::NotFinite(Box::new(state)));
        }
        let mut state = state;
        if !so3::is_rotation(&state.r, 1e-12) {
            let det = state.r.determinant();
            let orthonormality_error = so3::orthonormality_error(&state.r);
            let projected = (det > 0.0 && orthonormality_error <= ATTITUDE_PROJECTION_TOLERANCE)
                .then(|| so3::nearest_rotation(&state.r))
                .flatten();
            match projected {
                Some(r) => state.r = r,
                None => {
                    return Err(StateError::NotARotation {
                        det,
                        orthonormality_error,
                    });
                }
            }
        }
        self.state = state;
        Ok(())
    }

    /// Replaces the constant disturbance.
    pub fn set_disturbance(&mut self, disturbance: Disturbance) -> Result<(), StateError> {
        if !disturbance.is_finite() {
            return Err(StateError::DisturbanceNotFinite(Box::new(disturbance)));
        }
        self.disturbance = disturbance;
        Ok(())
    }

    /// Sets the actual rotor thrusts (the motor-lag state), clamped to the
    /// limits when they are enabled.
    pub fn set_rotor_thrusts(&mut self, thrusts: [f64; 4]) -> Result<(), StateError> {
        if !thrusts.iter().all(|t| t.is_finite()) {
            return Err(StateError::RotorThrustsNotFinite(thrusts));
        }
        let (min, max) = self.mixer.limits();
        let limited = self.mixer.limits_enabled();
        self.rotor_thrusts = thrusts.map(|t| if limited { t.max(min).min(max) } else { t });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ActuatorConfig, PlantConfig};
    use crate::dynamics::{angular_momentum_inertial, rotational_kinetic_energy};
    use nalgebra::Matrix3;

    const DT: f64 = 0.002;

    fn params_with(modify: impl FnOnce(&mut PlantConfig)) -> PlantParams {
        let mut cfg = PlantConfig::default();
        modify(&mut cfg);
        cfg.validate().expect("valid test config")
    }

    fn default_params() -> PlantParams {
        params_with(|_| {})
    }

    fn tilted() -> Matrix3<f64> {
        so3::exp(&Vector3::new(0.3, -0.5, 1.2))
    }

    /// Runs `plant` for `steps` periods under a constant command, checking
    /// `check(t, plant)` after each.
    fn run(
        plant: &mut Plant,
        command: &Wrench,
        steps: usize,
        mut check: impl FnMut(f64, &Plant, &StepReport),
    ) {
        for k in 1..=steps {
            let report = plant.step(command, DT);
            check(k as f64 * DT, plant, &report);
        }
    }

    fn tumbling_start() -> RigidBodyState {
        RigidBodyState {
            rho: Vector3::new(-1.0, 0.7, 4.0),
            r: tilted(),
            nu: Vector3::new(0.1, -0.8, 0.7),
            omega: Vector3::new(1.0, 0.3, -2.0),
        }
    }

    /// Largest relative drift of `R J ω`, `½ωᵀJω` and of orthonormality over `steps` torque-free periods.
    fn torque_free_drift(steps: usize) -> (f64, f64, f64, Plant) {
        let mut plant = Plant::new(default_params(), tumbling_start());
        let v = *plant.params().vehicle();
        let h0 = angular_momentum_inertial(&v, plant.state());
        let e0 = rotational_kinetic_energy(&v, &plant.state().omega);
        let (mut dh, mut de, mut ortho) = (0.0f64, 0.0f64, 0.0f64);
        run(&mut plant, &Wrench::zero(), steps, |_, p, _| {
            dh = dh.max((angular_momentum_inertial(&v, p.state()) - h0).norm() / h0.norm());
            de = de.max((rotational_kinetic_energy(&v, &p.state().omega) - e0).abs() / e0);
            ortho = ortho.max(so3::orthonormality_error(&p.state().r));
        });
        (dh, de, ortho, plant)
    }

    #[test]
    fn a_torque_free_tumbling_body_conserves_momentum_and_energy_for_100_s() {
        let (dh, de, ortho, plant) = torque_free_drift(50_000);
        assert!((plant.time() - 100.0).abs() < 1e-9);
        assert!(dh < 1e-8, "angular momentum drift {dh:e}");
        assert!(de < 1e-8, "kinetic energy drift {de:e}");
        assert!(ortho < 1e-12, "orthonormality error {ortho:e}");
        assert!(so3::is_rotation(&plant.state().r, 1e-12));
    }

    #[test]
    fn attitude_stays_orthonormal_over_a_simulated_hour() {
        // 1.8 M periods, 7.2 M RKMK4 substeps: a couple of seconds in release.
        let (dh, de, ortho, plant) = torque_free_drift(1_800_000);
        assert!((plant.time() - 3600.0).abs() < 1e-6, "{}", plant.time());
        // Required: 1e-12. The per-step re-projection holds it at round-off
        // (~7e-16); without it the error random-walks to ~6e-13 in the hour,
        // so the tighter bound checks that the re-projection works.
        assert!(ortho < 1e-14, "orthonormality error {ortho:e}");
        assert!((plant.state().r.determinant() - 1.0).abs() < 1e-12);
        // Energy and momentum still hold to well below the 100 s requirement scaled by 36.
        assert!(
            dh < 36e-8 && de < 36e-8,
            "drift over an hour: momentum {dh:e}, energy {de:e}"
        );
    }

    #[test]
    fn free_fall_follows_the_parabola_whatever_the_attitude_does() {
        // With f = 0 the centre of mass falls freely even while the body tumbles.
        for omega in [Vector3::zeros(), Vector3::new(1.0, 0.3, -2.0)] {
            let x0 = RigidBodyState {
                omega,
                ..tumbling_start()
            };
            let mut plant = Plant::new(default_params(), x0);
            let v0 = x0.velocity();
            let g = plant.params().vehicle().gravity();
            let mut worst = 0.0f64;
            run(&mut plant, &Wrench::zero(), 1500, |t, p, report| {
                let rho = x0.rho + v0 * t + so3::e3::<f64>() * (0.5 * g * t * t);
                worst = worst.max((p.state().rho - rho).amax());
                assert!(report.specific_force_body.amax() == 0.0);
            });
            assert!(
                worst < 1e-9,
                "free-fall error {worst:e} with omega {omega:?}"
            );
        }
    }

    #[test]
    fn hover_thrust_keeps_a_level_vehicle_at_rest() {
        for actuator in [
            ActuatorConfig::default(),
            ActuatorConfig {
                motor_time_constant_ms: 0.0,
                ..ActuatorConfig::ar_drone_2()
            },
        ] {
            let params = params_with(|c| c.actuator = actuator.clone());
            let x0 = RigidBodyState {
                rho: Vector3::new(1.0, 2.0, -3.0),
                ..RigidBodyState::at_rest()
            };
            let mut plant = Plant::new(params, x0);
            let v = *params.vehicle();
            let hover = Wrench {
                f: v.mass() * v.gravity(),
                tau: Vector3::zeros(),
            };
            run(&mut plant, &hover, 5000, |_, p, report| {
                assert!(!report.saturation.any());
                assert!(
                    (report.specific_force_body - Vector3::new(0.0, 0.0, -v.gravity())).amax()
                        < 1e-12
                );
                let x = p.state();
                let err = (x.rho - x0.rho)
                    .amax()
                    .max(x.nu.amax())
                    .max(x.omega.amax())
                    .max((x.r - x0.r).amax());
                assert!(err < 1e-12, "hover drift {err:e}");
            });
        }
    }

    #[test]
    fn constant_thrust_gives_constant_acceleration_along_the_thrust_axis() {
        for r in [Matrix3::identity(), tilted()] {
            let x0 = RigidBodyState {
                r,
                nu: Vector3::new(0.4, -0.3, 0.2),
                ..RigidBodyState::at_rest()
            };
            let mut plant = Plant::new(default_params(), x0);
            let v = *plant.params().vehicle();
            let f = 3.0;
            // ρ'' = g e3 - (f/m) R e3, constant while ω = 0.
            let e3 = so3::e3::<f64>();
            let a = e3 * v.gravity() - r * e3 * (f / v.mass());
            let v0 = x0.velocity();
            let mut worst = 0.0f64;
            run(
                &mut plant,
                &Wrench {
                    f,
                    tau: Vector3::zeros(),
                },
                1500,
                |t, p, _| {
                    let rho = x0.rho + v0 * t + a * (0.5 * t * t);
                    worst = worst
                        .max((p.state().rho - rho).amax())
                        .max((p.state().velocity() - v0 - a * t).amax());
                },
            );
            assert!(worst < 1e-9, "constant-thrust error {worst:e}");
        }
    }

    #[test]
    fn a_constant_disturbance_force_produces_the_closed_form_drift() {
        let force = Vector3::new(0.12, -0.05, 0.03);
        let params = params_with(|c| c.disturbance.force_n = force.into());
        let mut plant = Plant::new(params, RigidBodyState::at_rest());
        let v = *params.vehicle();
        let hover = Wrench {
            f: v.mass() * v.gravity(),
            tau: Vector3::zeros(),
        };
        let mut worst = 0.0f64;
        run(&mut plant, &hover, 2500, |t, p, report| {
            // ρ = ½ (F_d/m) t² on top of hover; the accelerometer sees F_d too.
            worst = worst.max((p.state().rho - force / v.mass() * (0.5 * t * t)).amax());
            let sf =
                Vector3::new(0.0, 0.0, -v.gravity()) + p.state().r.transpose() * force / v.mass();
            assert!((report.specific_force_body - sf).amax() < 1e-12);
        });
        assert!(worst < 1e-9, "drift error {worst:e}");
        assert!(
            plant.state().rho.x > 0.3,
            "the force must actually move the vehicle"
        );
    }

    #[test]
    fn a_constant_disturbance_torque_spins_up_about_its_principal_axis() {
        let tau_z = 2e-4;
        let params = params_with(|c| c.disturbance.torque_nm = [0.0, 0.0, tau_z]);
        let mut plant = Plant::new(params, RigidBodyState::at_rest());
        let v = *params.vehicle();
        let hover = Wrench {
            f: v.mass() * v.gravity(),
            tau: Vector3::zeros(),
        };
        let j_z = v.inertia()[(2, 2)];
        let mut worst = 0.0f64;
        run(&mut plant, &hover, 2500, |t, p, _| {
            let psi = 0.5 * tau_z / j_z * t * t;
            worst = worst
                .max((p.state().r - so3::rot_z(psi)).amax())
                .max((p.state().omega.z - tau_z / j_z * t).abs());
            assert!(p.state().rho.amax() < 1e-12);
        });
        assert!(worst < 1e-9, "spin-up error {worst:e}");
    }

    #[test]
    fn motor_lag_gives_a_first_order_step_response() {
        let tau_m = 0.04;
        let params = params_with(|c| {
            c.actuator = ActuatorConfig {
                motor_time_constant_ms: tau_m * 1e3,
                limits_enabled: true,
                rotor_thrust_max_n: 10.0,
                ..ActuatorConfig::default()
            }
        });
        let mut plant = Plant::new(params, RigidBodyState::at_rest());
        plant.set_rotor_thrusts([0.0; 4]).expect("finite");
        let v = *params.vehicle();
        let f_cmd = 8.0;
        let (mut worst_thrust, mut worst_speed) = (0.0f64, 0.0f64);
        run(
            &mut plant,
            &Wrench {
                f: f_cmd,
                tau: Vector3::zeros(),
            },
            200,
            |t, p, report| {
                let decay = (-t / tau_m).exp();
                for &thrust in &report.rotor_thrusts {
                    worst_thrust = worst_thrust.max((thrust - f_cmd / 4.0 * (1.0 - decay)).abs());
                }
                // The achieved thrust is the mean over the period.
                let mean = f_cmd * (1.0 - tau_m / DT * ((-(t - DT) / tau_m).exp() - decay));
                assert!(
                    (report.achieved.f - mean).abs() < 1e-12,
                    "{} vs {mean}",
                    report.achieved.f
                );
                // And the accelerometer sees the thrust at the end of the period.
                assert!(
                    (report.specific_force_body.z + f_cmd * (1.0 - decay) / v.mass()).abs() < 1e-11
                );
                // Level, ω = 0: w_z = g t - (F/m)(t - τ(1 - e^{-t/τ})), exact at every period.
                let w = v.gravity() * t - f_cmd / v.mass() * (t - tau_m * (1.0 - decay));
                worst_speed = worst_speed.max((p.state().nu.z - w).abs());
            },
        );
        assert!(worst_thrust < 1e-12, "rotor thrust error {worst_thrust:e}");
        assert!(worst_speed < 1e-12, "vertical speed error {worst_speed:e}");
        // After 10 time constants the rotors have reached the command.
        assert!((plant.rotor_thrusts()[0] - 2.0).abs() < 1e-4);
    }

    #[test]
    fn the_ideal_actuator_applies_the_command_exactly() {
        let mut plant = Plant::new(default_params(), tumbling_start());
        let command = Wrench {
            f: 5.1,
            tau: Vector3::new(0.069, -0.02, 0.3),
        };
        let report = plant.step(&command, DT);
        assert_eq!(report.achieved, command);
        assert!(!report.saturation.any() && !report.command_rejected);
    }

    #[test]
    fn saturation_is_reported_and_limits_the_achieved_wrench() {
        let params = params_with(|c| c.actuator = ActuatorConfig::ar_drone_2());
        let mut plant = Plant::new(params, RigidBodyState::at_rest());
        let command = Wrench {
            f: 20.0,
            tau: Vector3::new(1.0, 0.0, 0.0),
        };
        let report = plant.step(&command, DT);
        assert!(report.saturation.any() && report.saturation.roll_pitch_scaled);
        let alloc = plant.mixer().allocate(&command);
        // With lag, the achieved mean lies between the hover start and the allocation.
        assert!(
            report.achieved.f < alloc.achieved.f
                && report.achieved.f > params.vehicle().mass() * 9.81
        );
        for t in report.rotor_thrusts {
            assert!((0.0..=2.3).contains(&t));
        }
    }

    #[test]
    fn a_non_finite_command_is_applied_as_zero_and_flagged() {
        let mut plant = Plant::new(default_params(), tumbling_start());
        let mut twin = plant.clone();
        for bad in [
            Wrench {
                f: f64::NAN,
                tau: Vector3::zeros(),
            },
            Wrench {
                f: 1.0,
                tau: Vector3::new(0.0, f64::INFINITY, 0.0),
            },
            Wrench {
                f: f64::MAX,
                tau: Vector3::zeros(),
            },
        ] {
            let report = plant.step(&bad, DT);
            let reference = twin.step(&Wrench::zero(), DT);
            assert!(report.command_rejected && !reference.command_rejected);
            assert!(plant.state().is_finite());
            assert_eq!(plant.state(), twin.state());
            assert_eq!(report.achieved, Wrench::zero());
        }
        // A finite command after a bad one works normally.
        let report = plant.step(
            &Wrench {
                f: 4.0,
                tau: Vector3::zeros(),
            },
            DT,
        );
        assert!(!report.command_rejected && report.achieved.f == 4.0);
    }

    #[test]
    fn a_bad_dt_leaves_the_plant_untouched() {
        let mut plant = Plant::new(default_params(), tumbling_start());
        let before = *plant.state();
        for dt in [0.0, -DT, f64::NAN, f64::INFINITY] {
            let report = plant.step(
                &Wrench {
                    f: 4.0,
                    tau: Vector3::zeros(),
                },
                dt,
            );
            assert!(report.dt_rejected);
            assert_eq!(*plant.state(), before);
            assert_eq!(plant.time(), 0.0);
        }
        assert!(!plant.step(&Wrench::zero(), DT).dt_rejected);
        assert_eq!(plant.time(), DT);
    }

    #[test]
    fn set_state_projects_near_rotations_and_refuses_unusable_states() {
        let mut plant = Plant::new(default_params(), RigidBodyState::at_rest());
        let printed = Matrix3::new(
            -0.25, -0.433, 0.866, 0.533, -0.808, -0.25, 0.808, 0.34, 0.433,
        );
        plant
            .try_set_state(RigidBodyState {
                r: printed,
                ..RigidBodyState::at_rest()
            })
            .expect("near rotation");
        assert!(so3::is_rotation(&plant.state().r, 1e-12));
        assert!((plant.state().r[(2, 1)] - 0.373902825).abs() < 1e-8);
        let accepted = *plant.state();
        let reflection = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let e = plant
            .try_set_state(RigidBodyState {
                r: reflection,
                ..accepted
            })
            .expect_err("reflection");
        assert!(e.to_string().contains("det -1"), "{e}");
        let e = plant
            .try_set_state(RigidBodyState {
                r: Matrix3::zeros(),
                ..accepted
            })
            .expect_err("singular");
        assert!(
            e.to_string().contains("attitude r must be a rotation"),
            "{e}"
        );
        let nan = RigidBodyState {
            nu: Vector3::new(f64::NAN, 0.0, 0.0),
            ..accepted
        };
        assert!(plant.try_set_state(nan).is_err());
        plant.set_state(nan);
        assert_eq!(*plant.state(), accepted);
        assert!(Plant::try_new(default_params(), nan).is_err());
        assert_eq!(
            *Plant::new(default_params(), nan).state(),
            RigidBodyState::at_rest()
        );
        // An exact rotation is taken bit for bit.
        let x = tumbling_start();
        plant.set_state(x);
        assert_eq!(*plant.state(), x);
    }

    #[test]
    fn setters_refuse_non_finite_values() {
        let mut plant = Plant::new(default_params(), RigidBodyState::at_rest());
        let d = Disturbance {
            force: Vector3::new(f64::NAN, 0.0, 0.0),
            torque: Vector3::zeros(),
        };
        assert!(plant.set_disturbance(d).is_err());
        assert_eq!(*plant.disturbance(), Disturbance::zero());
        assert!(plant.set_rotor_thrusts([1.0, f64::NAN, 1.0, 1.0]).is_err());
        let hover = 0.456 * 9.81 / 4.0;
        assert_eq!(plant.rotor_thrusts(), [hover; 4]);
    }
}
