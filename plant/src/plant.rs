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
//! With `[plant.ground]` enabled each substep is one of [`ground::substep`]:
//! free flight, contact (resting or sliding), lift-off or touch-down (the
//! model and how it enters RKMK4: [`crate::ground`]); the report says whether
//! the vehicle is on the ground and carries the period's touch-down, and the
//! specific force includes the ground's force. Without a ground every substep
//! is the plain RKMK4 step, exactly as before the ground existed.
//!
//! A command that is not finite (or so large that the state, or the
//! accelerometer's reading on the ground, would overflow) is replaced by the
//! zero wrench and flagged; a non-positive or non-finite
//! `dt` leaves the plant untouched and is flagged. Stepping never allocates
//! and never panics.

use nalgebra::Vector3;
use se3_core::{RigidBodyState, Wrench, so3};

use crate::actuator::{Mixer, SaturationReport, lag_factors, lag_step};
use crate::config::{Disturbance, PlantParams};
use crate::dynamics::specific_force_body;
use crate::ground::{self, Touchdown};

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
    #[error(
        "state position rho[2] = {rho_z} m is below the ground plane at plant.ground.height_m = \
         {height} m (NED: down is positive); start on the plane (rho[2] = {height}) or above it \
         (rho[2] < {height})"
    )]
    BelowGround { rho_z: f64, height: f64 },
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
    /// The command was not finite (or overflowed the state or the
    /// accelerometer's reading) and the zero wrench was applied instead.
    pub command_rejected: bool,
    /// `dt` was not finite and positive: nothing was advanced.
    pub dt_rejected: bool,
    /// In contact with the ground (resting or sliding) at the end of the
    /// period; always false without a ground.
    pub on_ground: bool,
    /// The touch-down in this period, if any (the last one if the vehicle
    /// touched down, lifted off and touched down again within the period).
    pub touchdown: Option<Touchdown>,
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
    /// In contact with the ground ([`crate::ground`], state (C)).
    on_ground: bool,
    /// The most recent touch-down since the plant was built.
    last_touchdown: Option<Touchdown>,
}

impl Plant {
    /// A plant at time 0 in the state `initial` (its attitude projected onto
    /// SO(3), see [`Plant::try_set_state`]), rotors at hover thrust `m g / 4`
    /// (within the limits, if enabled). An `initial` state that
    /// [`Plant::try_set_state`] refuses is replaced by
    /// [`RigidBodyState::at_rest`] (moved up onto the ground if that is
    /// below it); use [`Plant::try_new`] to get the error. For a start
    /// resting on the ground see [`crate::GroundParams::resting_state`].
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
        let ground = *params.ground();
        let mut state = RigidBodyState::at_rest();
        if ground.enabled() {
            state.rho.z = state.rho.z.min(ground.height());
        }
        let (state, on_ground) = Self::contact_at_start(&params, state);
        Self {
            disturbance: *params.disturbance(),
            params,
            mixer,
            state,
            time: 0.0,
            rotor_thrusts: [hover; 4],
            on_ground,
            last_touchdown: None,
        }
    }

    /// Whether a state not below the ground starts in contact: with a ground,
    /// on the plane and not moving up; it is then set down
    /// ([`ground::set_down`]: levelled keeping its heading, vertical, roll and
    /// pitch rates removed).
    fn contact_at_start(params: &PlantParams, state: RigidBodyState) -> (RigidBodyState, bool) {
        let ground = params.ground();
        if ground.enabled() && state.rho.z == ground.height() && state.velocity().z >= 0.0 {
            (ground::set_down(ground, &state), true)
        } else {
            (state, false)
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
                specific_force_body: self.specific_force_body(&now),
                command_rejected,
                dt_rejected: true,
                on_ground: self.on_ground,
                touchdown: None,
            };
        }
        let start = (
            self.state,
            self.rotor_thrusts,
            self.on_ground,
            self.last_touchdown,
        );
        let (mut achieved, mut touchdown) =
            self.advance(&allocation.rotor_thrusts, &allocation.achieved, dt);
        let mut specific_force = self.specific_force_body(&self.end_wrench(&achieved));
        if !(self.state.is_finite() && specific_force.iter().all(|a| a.is_finite())) {
            // Only a finite but astronomically large command (limits disabled)
            // gets here: the state overflowed, or (pressed into the ground) the
            // accelerometer's reading did.
            (
                self.state,
                self.rotor_thrusts,
                self.on_ground,
                self.last_touchdown,
            ) = start;
            let zero = self.mixer.allocate(&Wrench::zero());
            (achieved, touchdown) = self.advance(&zero.rotor_thrusts, &zero.achieved, dt);
            specific_force = self.specific_force_body(&self.end_wrench(&achieved));
            command_rejected = true;
        }
        if let Some(td) = touchdown {
            specific_force += self.impact_specific_force(&td, dt);
        }
        self.time += dt;
        StepReport {
            achieved,
            rotor_thrusts: self.rotor_thrusts,
            saturation: allocation.saturation,
            specific_force_body: specific_force,
            command_rejected,
            dt_rejected: false,
            on_ground: self.on_ground,
            touchdown,
        }
    }

    /// What the touch-down's impulse adds to the period's accelerometer reading:
    /// the impact stops the descent `v` within the period, so a reading averaged
    /// over it (as the estimator integrates it) has `-(v / dt) e3` more, in the
    /// body frame (the impact levels the vehicle). Without it the velocity
    /// integrated from the accelerometer would still descend at `v` on the ground.
    fn impact_specific_force(&self, touchdown: &Touchdown, dt: f64) -> Vector3<f64> {
        self.state.r.transpose() * Vector3::new(0.0, 0.0, -touchdown.speed_m_s / dt)
    }

    /// The wrench acting at the end of the period whose mean was `achieved`:
    /// the lagged rotors' current wrench, or (no lag) the constant one.
    fn end_wrench(&self, achieved: &Wrench) -> Wrench {
        if self.params.actuator().motor_time_constant() > 0.0 {
            self.mixer.wrench(&self.rotor_thrusts)
        } else {
            *achieved
        }
    }

    /// Integrates `substeps` substeps with the rotor commands `commands`
    /// (whose wrench is `wrench`); returns the mean wrench over `dt` and the
    /// period's (last) touch-down.
    fn advance(
        &mut self,
        commands: &[f64; 4],
        wrench: &Wrench,
        dt: f64,
    ) -> (Wrench, Option<Touchdown>) {
        let n = self.params.substeps().max(1);
        let h = dt / f64::from(n);
        let tau_m = self.params.actuator().motor_time_constant();
        let mut touchdown = None;
        if tau_m > 0.0 {
            let start = self.rotor_thrusts;
            let factors = lag_factors(h, tau_m);
            for i in 1..=n {
                let mean = lag_step(&mut self.rotor_thrusts, commands, factors);
                let w = self.mixer.wrench(&mean);
                touchdown = self.substep(&w, h, i, n, dt).or(touchdown);
            }
            // The exact mean over the whole period, from its start.
            let (_, beta) = lag_factors(dt, tau_m);
            let mean: [f64; 4] =
                std::array::from_fn(|i| commands[i] + (start[i] - commands[i]) * beta);
            (self.mixer.wrench(&mean), touchdown)
        } else {
            for i in 1..=n {
                touchdown = self.substep(wrench, h, i, n, dt).or(touchdown);
            }
            self.rotor_thrusts = *commands;
            (*wrench, touchdown)
        }
    }

    /// Substep `i` of `n` (of `h` seconds) of the period `dt` under the
    /// wrench `w`: [`ground::substep`], which without a ground is the plain
    /// RKMK4 step. Returns its touch-down.
    fn substep(&mut self, w: &Wrench, h: f64, i: u32, n: u32, dt: f64) -> Option<Touchdown> {
        // Exactly t + dt at the last substep.
        let t_end = self.time + dt * f64::from(i) / f64::from(n);
        let out = ground::substep(
            self.params.vehicle(),
            self.params.ground(),
            &self.state,
            self.on_ground,
            w,
            &self.disturbance,
            h,
            t_end,
        );
        self.state = out.state;
        self.on_ground = out.on_ground;
        if out.touchdown.is_some() {
            self.last_touchdown = out.touchdown;
        }
        out.touchdown
    }

    /// The ideal accelerometer's reading (FRD, m/s²) in the current state
    /// under `wrench`: `-(f/m) e3 + Rᵀ F_d / m`, plus `Rᵀ F_c / m` of the
    /// ground's force while in contact ([`crate::ground`]; `-g e3` at rest on
    /// level ground).
    pub fn specific_force_body(&self, wrench: &Wrench) -> Vector3<f64> {
        let vehicle = self.params.vehicle();
        let contact = if self.on_ground {
            ground::contact_wrench(
                vehicle,
                self.params.ground(),
                &self.state,
                wrench,
                &self.disturbance,
            )
        } else {
            None
        };
        let disturbance = match contact {
            Some(c) => ground::with_contact(&self.disturbance, &c),
            None => self.disturbance,
        };
        specific_force_body(vehicle, wrench, &disturbance, &self.state.r)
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

    /// In contact with the ground (resting or sliding; always false without
    /// a ground).
    pub fn on_ground(&self) -> bool {
        self.on_ground
    }

    /// The most recent touch-down since the plant was built (`None` if it
    /// never touched down; a start on the ground is not a touch-down).
    pub fn last_touchdown(&self) -> Option<Touchdown> {
        self.last_touchdown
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
    ///
    /// With a ground, a state below the plane (`ρ_z > z_g`) is refused
    /// ([`StateError::BelowGround`]); one on the plane (`ρ_z = z_g`) that is
    /// not moving up (`(Rν)_z ≥ 0`) starts in contact and is set down as by a
    /// touch-down ([`ground::set_down`]: levelled keeping its heading, the
    /// vertical velocity and the roll and pitch rates removed; a level state
    /// at rest, such as [`crate::GroundParams::resting_state`], is taken bit
    /// for bit). Any other state is in the air.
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
        let ground = self.params.ground();
        if ground.enabled() && state.rho.z > ground.height() {
            return Err(StateError::BelowGround {
                rho_z: state.rho.z,
                height: ground.height(),
            });
        }
        (self.state, self.on_ground) = Self::contact_at_start(&self.params, state);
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

    // -----------------------------------------------------------------------
    // Ground contact
    // -----------------------------------------------------------------------

    use crate::config::GroundConfig;
    use crate::ground::level_keeping_yaw;
    use proptest::prelude::*;

    const G: f64 = 9.81;
    const M: f64 = 0.456;
    /// The substep of the default plant (4 per period).
    const SUBSTEP: f64 = DT / 4.0;

    fn grounded(modify: impl FnOnce(&mut PlantConfig, &mut GroundConfig)) -> PlantParams {
        let mut cfg = PlantConfig::default();
        let mut ground = GroundConfig {
            enabled: true,
            ..GroundConfig::default()
        };
        modify(&mut cfg, &mut ground);
        cfg.validate()
            .expect("valid test config")
            .with_ground(ground.validate().expect("valid ground"))
    }

    fn thrust(f: f64) -> Wrench {
        Wrench {
            f,
            tau: Vector3::zeros(),
        }
    }

    fn is_level(r: &Matrix3<f64>) -> bool {
        level_keeping_yaw(r) == *r
    }

    #[test]
    fn a_disabled_ground_changes_nothing() {
        // The free flight of a plant with the ground configured but disabled
        // is the plain RKMK4 integration, bit for bit, wherever the plane is.
        let params = default_params().with_ground(
            GroundConfig {
                enabled: false,
                height_m: -10.0,
                ..GroundConfig::default()
            }
            .validate()
            .expect("valid"),
        );
        let mut plant = Plant::new(params, tumbling_start());
        let v = *params.vehicle();
        let command = Wrench {
            f: 2.0,
            tau: Vector3::new(0.001, -0.002, 0.0005),
        };
        let mut x = tumbling_start();
        run(&mut plant, &command, 2000, |_, p, report| {
            for _ in 0..4 {
                x = crate::integrator::rkmk4_step(&v, &x, &command, &Disturbance::zero(), SUBSTEP);
            }
            assert_eq!(*p.state(), x);
            assert!(!report.on_ground && report.touchdown.is_none() && !p.on_ground());
        });
        assert!(plant.state().rho.z > 0.0 && plant.last_touchdown().is_none());
    }

    #[test]
    fn a_dropped_vehicle_lands_at_the_free_fall_time_and_rests_without_bouncing() {
        let params = grounded(|_, _| {});
        let height = 1.0;
        let mut plant = Plant::new(
            params,
            RigidBodyState {
                rho: Vector3::new(0.5, -0.5, -height),
                ..RigidBodyState::at_rest()
            },
        );
        assert!(!plant.on_ground());
        let mut touchdown = None;
        let mut after_contact = 0;
        run(&mut plant, &Wrench::zero(), 1500, |_, p, report| {
            let x = p.state();
            assert!(x.rho.z <= 0.0, "below the ground: {}", x.rho.z);
            if let Some(td) = report.touchdown {
                assert!(touchdown.is_none(), "a second touch-down: it bounced");
                touchdown = Some(td);
            }
            assert_eq!(report.on_ground, touchdown.is_some());
            if touchdown.is_some() {
                // Rests on the plane from the touch-down on: never rises again.
                assert_eq!(x.rho, Vector3::new(0.5, -0.5, 0.0));
                assert_eq!((x.nu, x.omega), (Vector3::zeros(), Vector3::zeros()));
                after_contact += 1;
            }
        });
        let td = touchdown.expect("it landed");
        assert_eq!(plant.last_touchdown(), Some(td));
        let t_fall = (2.0 * height / G).sqrt();
        assert!(
            (td.time_s - t_fall).abs() <= SUBSTEP,
            "landed at {} s, free fall takes {t_fall} s",
            td.time_s
        );
        let v_fall = (2.0 * G * height).sqrt();
        assert!(
            (td.speed_m_s / v_fall - 1.0).abs() < 0.01,
            "impact at {} m/s, free fall gives {v_fall} m/s",
            td.speed_m_s
        );
        assert_eq!(td.tilt_rad, 0.0);
        assert!(after_contact > 1000, "{after_contact}");
    }

    #[test]
    fn the_accelerometer_integrates_to_the_velocity_through_a_touch_down() {
        let params = grounded(|_, _| {});
        let mut plant = Plant::new(
            params,
            RigidBodyState {
                rho: Vector3::new(0.0, 0.0, -0.05),
                ..RigidBodyState::at_rest()
            },
        );
        // ∫ (R f_sp + g e3) dt: the velocity an IMU-driven estimate would have.
        let mut integrated = Vector3::zeros();
        let mut impact = None;
        run(&mut plant, &Wrench::zero(), 300, |_, p, report| {
            integrated +=
                (p.state().r * report.specific_force_body + Vector3::new(0.0, 0.0, G)) * DT;
            impact = impact.or(report.touchdown);
        });
        let td = impact.expect("it landed");
        assert!(td.speed_m_s > 0.9, "{td:?}");
        // At rest on the ground: within one period of gravity (the impact's period
        // reads the ground's support from its start).
        assert_eq!(plant.state().nu, Vector3::zeros());
        assert!(
            integrated.norm() <= G * DT + 1e-9,
            "integrated velocity {integrated:?} at rest (impact at {} m/s)",
            td.speed_m_s
        );
    }

    #[test]
    fn a_vehicle_resting_on_the_ground_stays_exactly_put_for_a_minute() {
        let params = grounded(|_, g| g.height_m = 0.3);
        let start = params.ground().resting_state(2.0, -1.0, 0.8);
        for f in [0.0, 0.5 * M * G] {
            let mut plant = Plant::new(params, start);
            assert!(plant.on_ground());
            assert_eq!(*plant.state(), start);
            run(&mut plant, &thrust(f), 30_000, |_, p, report| {
                assert!(report.on_ground);
                assert_eq!(*p.state(), start);
            });
            assert!((plant.time() - 60.0).abs() < 1e-9);
        }
    }

    #[test]
    fn static_friction_holds_a_small_push_and_a_larger_one_slides_at_the_net_force() {
        // μ N = 0.6 m g = 2.68 N at zero thrust.
        let mu_n = 0.6 * M * G;
        let start = GroundConfig::default()
            .validate()
            .expect("valid")
            .resting_state(0.0, 0.0, 0.4);
        for (push, held) in [(0.95 * mu_n, true), (1.2 * mu_n, false)] {
            let params = grounded(|c, _| c.disturbance.force_n = [0.0, push, 0.0]);
            let mut plant = Plant::new(params, start);
            // Roll, pitch and yaw torques the legs and the friction absorb.
            let command = Wrench {
                f: 0.0,
                tau: Vector3::new(0.02, -0.03, 0.001),
            };
            let mut v_prev = 0.0;
            run(&mut plant, &command, 500, |t, p, _| {
                assert!(p.on_ground() && is_level(&p.state().r));
                assert_eq!(p.state().omega, Vector3::zeros());
                let v = p.state().velocity();
                if held {
                    assert_eq!(*p.state(), start);
                } else {
                    // (F - μ N)/m along the push.
                    let a = (push - mu_n) / M;
                    assert!(
                        (v.y - a * t).abs() < 1e-12 && v.x.abs() < 1e-12,
                        "{v:?} at {t} s, expected {}",
                        a * t
                    );
                    assert!(v.y > v_prev);
                }
                v_prev = v.y;
            });
        }
    }

    #[test]
    fn a_sliding_vehicle_decelerates_at_mu_g_and_stops_at_the_expected_distance() {
        let mu = 0.6;
        let params = grounded(|_, g| g.friction = mu);
        let (speed, heading) = (2.0, 0.5f64);
        let dir = Vector3::new(heading.cos(), heading.sin(), 0.0);
        let expected = speed * speed / (2.0 * mu * G);
        // Touch-down 5 cm from above, moving at 2 m/s horizontally, yawed.
        let r = so3::rot_z(1.0);
        let mut plant = Plant::new(
            params,
            RigidBodyState {
                rho: Vector3::new(0.0, 0.0, -0.05),
                r,
                nu: r.tr_mul(&(dir * speed)),
                omega: Vector3::zeros(),
            },
        );
        let mut touchdown_at = None;
        let mut previous = plant.state().velocity();
        run(&mut plant, &Wrench::zero(), 500, |_, p, report| {
            let v = p.state().velocity();
            if let Some(td) = report.touchdown {
                // The impact keeps the horizontal velocity (no friction impulse).
                touchdown_at = Some(dir * (speed * td.time_s));
                assert!((td.speed_m_s / (2.0 * G * 0.05).sqrt() - 1.0).abs() < 0.01);
            } else if touchdown_at.is_some() && previous.norm() > mu * G * DT {
                // Sliding through the whole period: Δv = -μ g dt along the motion.
                assert!(((v - previous) + dir * (mu * G * DT)).amax() < 1e-12);
            }
            // Never reverses, never leaves its line.
            let v_t = Vector3::new(v.x, v.y, 0.0);
            assert!(v_t.dot(&dir) >= 0.0 && (v_t - dir * v_t.dot(&dir)).amax() < 1e-12);
            previous = v;
        });
        let start = touchdown_at.expect("touched down");
        assert_eq!(plant.state().velocity(), Vector3::zeros());
        let travelled = plant.state().rho - start;
        assert!(
            (travelled.norm() / expected - 1.0).abs() < 0.02,
            "slid {} m, v²/(2 μ g) = {expected} m",
            travelled.norm()
        );
        assert!((travelled.normalize() - dir).amax() < 1e-9);
        // A start on the ground moving at 2 m/s slides the same distance (to 1e-9).
        let start = RigidBodyState {
            rho: Vector3::zeros(),
            r,
            nu: r.tr_mul(&(dir * speed)),
            omega: Vector3::zeros(),
        };
        let mut plant = Plant::new(params, start);
        assert!(plant.on_ground());
        run(&mut plant, &Wrench::zero(), 500, |_, _, _| {});
        assert!((plant.state().rho.norm() - expected).abs() < 1e-9);
        assert_eq!(plant.state().nu, Vector3::zeros());
    }

    #[test]
    fn yaw_friction_stops_a_spin_and_holds_a_small_yaw_torque() {
        let params = grounded(|_, _| {});
        let j_z = params.vehicle().inertia()[(2, 2)];
        let r_f = params.ground().yaw_friction_radius();
        let bound = 0.6 * M * G * r_f;
        let omega_z = 3.0;
        let start = RigidBodyState {
            omega: Vector3::new(0.0, 0.0, omega_z),
            ..params.ground().resting_state(0.0, 0.0, 0.0)
        };
        let mut plant = Plant::new(params, start);
        run(&mut plant, &Wrench::zero(), 200, |_, p, _| {
            assert!(p.state().omega.z >= 0.0 && p.state().rho == start.rho);
        });
        // Turned ω²/(2 α) with α = μ m g r_f / J_z, then stopped.
        let alpha = bound / j_z;
        let psi = so3::log(&plant.state().r).z;
        assert!(
            (psi - omega_z * omega_z / (2.0 * alpha)).abs() < 1e-9,
            "{psi}"
        );
        assert_eq!(plant.state().omega, Vector3::zeros());
        // A yaw torque below the bound holds; above it, it spins up at (τ - bound)/J_z.
        let at_rest = *plant.state();
        run(
            &mut plant,
            &Wrench {
                f: 0.0,
                tau: Vector3::new(0.0, 0.0, 0.9 * bound),
            },
            100,
            |_, p, _| {
                assert_eq!(*p.state(), at_rest);
            },
        );
        run(
            &mut plant,
            &Wrench {
                f: 0.0,
                tau: Vector3::new(0.0, 0.0, 1.5 * bound),
            },
            100,
            |t, p, _| {
                assert!((p.state().omega.z - 0.5 * bound / j_z * t).abs() < 1e-9);
            },
        );
    }

    #[test]
    fn a_take_off_follows_the_free_flight_integrator_exactly() {
        for actuator in [ActuatorConfig::default(), ActuatorConfig::ar_drone_2()] {
            let lagged = actuator.motor_time_constant_ms > 0.0;
            let params = grounded(|c, g| {
                c.actuator = actuator.clone();
                g.height_m = -0.2;
            });
            let free = params.with_ground(crate::GroundParams::disabled());
            let start = params.ground().resting_state(1.0, 2.0, 0.3);
            let mut plant = Plant::new(params, start);
            plant.set_rotor_thrusts([0.0; 4]).expect("finite");
            // Half a second at half the weight: stays put.
            run(&mut plant, &thrust(0.5 * M * G), 250, |_, p, _| {
                assert_eq!(*p.state(), start);
            });
            let command = Wrench {
                f: 1.2 * M * G,
                tau: Vector3::new(1e-5, -5e-6, 2e-6),
            };
            // Lift-off in the first period (ideal actuator) or when the lagged
            // rotors pass the weight.
            let mut periods = 0;
            while plant.on_ground() {
                plant.step(&command, DT);
                periods += 1;
                assert!(periods < 100, "never lifted off");
            }
            if !lagged {
                // The lift-off period was already a free one: compare from its start.
                plant = Plant::new(params, start);
                plant.step(&command, DT);
                assert!(!plant.on_ground());
                plant = Plant::new(params, start);
            }
            let mut twin = Plant::new(free, *plant.state());
            twin.set_rotor_thrusts(plant.rotor_thrusts())
                .expect("finite");
            let z0 = plant.state().rho.z;
            let mut z_prev = z0;
            run(&mut plant, &command, 1000, |_, p, report| {
                let reference = twin.step(&command, DT);
                assert_eq!(*p.state(), *twin.state());
                assert_eq!(report.specific_force_body, reference.specific_force_body);
                assert!(!report.on_ground && report.touchdown.is_none());
                // It rises.
                assert!(p.state().rho.z < z_prev);
                z_prev = p.state().rho.z;
            });
            assert!(z_prev < z0 - 1.0, "rose only to {z_prev}");
        }
    }

    #[test]
    fn the_accelerometer_reads_minus_g_at_rest_on_the_ground_and_sees_friction() {
        let params = grounded(|_, _| {});
        let mut plant = Plant::new(params, params.ground().resting_state(0.0, 0.0, 2.0));
        for f in [0.0, 0.5 * M * G, M * G] {
            let report = plant.step(&thrust(f), DT);
            assert!(report.on_ground);
            assert!(
                (report.specific_force_body - Vector3::new(0.0, 0.0, -G)).amax() < 1e-12,
                "{:?} at f = {f}",
                report.specific_force_body
            );
        }
        // Sliding: friction -μ g along the motion, in the body frame.
        let r = so3::rot_z(2.0);
        let v = Vector3::new(1.0, 0.0, 0.0);
        plant.set_state(RigidBodyState {
            rho: Vector3::zeros(),
            r,
            nu: r.tr_mul(&v),
            omega: Vector3::zeros(),
        });
        assert!(plant.on_ground());
        let report = plant.step(&Wrench::zero(), DT);
        let expected = r.tr_mul(&Vector3::new(-0.6 * G, 0.0, -G));
        assert!((report.specific_force_body - expected).amax() < 1e-12);
        // In the air (just released above the ground): free fall reads zero.
        plant.set_state(RigidBodyState {
            rho: Vector3::new(0.0, 0.0, -1.0),
            ..RigidBodyState::at_rest()
        });
        assert_eq!(
            plant.step(&Wrench::zero(), DT).specific_force_body,
            Vector3::zeros()
        );
    }

    #[test]
    fn a_tilted_touch_down_is_levelled_keeping_the_heading_and_reports_the_tilt() {
        // One substep per period, so a free twin shows the state at the impact.
        let params = grounded(|c, _| c.substeps = 1);
        let free = params.with_ground(crate::GroundParams::disabled());
        let r = so3::rot_z(0.6) * so3::exp(&Vector3::new(0.25, -0.1, 0.0));
        let start = RigidBodyState {
            rho: Vector3::new(0.0, 0.0, -0.1),
            r,
            nu: r.tr_mul(&Vector3::new(0.3, 0.0, 0.0)),
            omega: Vector3::new(0.5, -0.4, 0.7),
        };
        let (mut plant, mut twin) = (Plant::new(params, start), Plant::new(free, start));
        loop {
            let report = plant.step(&Wrench::zero(), DT);
            twin.step(&Wrench::zero(), DT);
            if let Some(td) = report.touchdown {
                let x = twin.state();
                assert!(td.tilt_rad > 0.05, "{}", td.tilt_rad);
                assert_eq!(td.tilt_rad, crate::ground::tilt(&x.r));
                assert_eq!(td.speed_m_s, x.velocity().z);
                let landed = plant.state();
                assert_eq!(landed.r, level_keeping_yaw(&x.r));
                assert!(
                    (landed.r[(1, 0)].atan2(landed.r[(0, 0)]) - x.r[(1, 0)].atan2(x.r[(0, 0)]))
                        .abs()
                        < 1e-15
                );
                assert_eq!(landed.omega, Vector3::new(0.0, 0.0, x.omega.z));
                let (v, v_free) = (landed.velocity(), x.velocity());
                assert!((v.xy() - v_free.xy()).amax() < 1e-15 && v.z == 0.0);
                break;
            }
            assert!(plant.time() < 1.0, "never landed");
            assert_eq!(plant.state(), twin.state());
        }
        // Then it rests level (ω_z and the slide are braked by friction).
        run(&mut plant, &Wrench::zero(), 1000, |_, p, report| {
            assert!(report.on_ground && is_level(&p.state().r));
        });
        assert_eq!(plant.state().nu, Vector3::zeros());
        assert_eq!(plant.state().omega, Vector3::zeros());
    }

    #[test]
    fn a_state_below_the_ground_is_refused_and_one_on_it_is_set_down() {
        let params = grounded(|_, g| g.height_m = -2.0);
        let mut plant = Plant::new(params, params.ground().resting_state(0.0, 0.0, 0.0));
        // The paper's start (4 m down) is 6 m under this ground.
        let paper = tumbling_start();
        let e = plant.try_set_state(paper).expect_err("below the ground");
        assert_eq!(
            e,
            StateError::BelowGround {
                rho_z: 4.0,
                height: -2.0
            }
        );
        assert!(e.to_string().contains("plant.ground.height_m"), "{e}");
        assert!(Plant::try_new(params, paper).is_err());
        // Plant::new falls back to rest at the origin, lifted onto the ground.
        let fallback = Plant::new(params, paper);
        assert_eq!(
            *fallback.state(),
            params.ground().resting_state(0.0, 0.0, 0.0)
        );
        assert!(fallback.on_ground());
        // On the plane moving down, tilted and rolling: set down.
        plant
            .try_set_state(RigidBodyState {
                rho: Vector3::new(1.0, 1.0, -2.0),
                nu: paper.r.tr_mul(&Vector3::new(0.2, 0.1, 0.5)),
                ..paper
            })
            .expect("on the plane");
        assert!(plant.on_ground() && plant.last_touchdown().is_none());
        let x = *plant.state();
        assert!(is_level(&x.r) && x.nu.z == 0.0 && x.omega.x == 0.0 && x.omega.y == 0.0);
        assert_eq!(x.r, level_keeping_yaw(&paper.r));
        // On the plane moving up: in the air.
        let r = so3::rot_z(0.1);
        plant
            .try_set_state(RigidBodyState {
                rho: Vector3::new(0.0, 0.0, -2.0),
                r,
                nu: Vector3::new(0.0, 0.0, -1.0),
                omega: Vector3::zeros(),
            })
            .expect("leaving the plane");
        assert!(!plant.on_ground());
        // Above it: in the air; a resting state is taken bit for bit.
        plant.set_state(RigidBodyState {
            rho: Vector3::new(0.0, 0.0, -2.5),
            ..paper
        });
        assert!(!plant.on_ground() && plant.state().r == paper.r);
        let rest = params.ground().resting_state(3.0, 4.0, -1.3);
        plant.set_state(rest);
        assert!(plant.on_ground() && *plant.state() == rest);
        // Without a ground nothing is below anything.
        let mut free = Plant::new(default_params(), paper);
        assert!(free.try_set_state(paper).is_ok() && !free.on_ground());
    }

    #[test]
    fn a_non_finite_or_overflowing_command_on_the_ground_keeps_it_there() {
        let params = grounded(|_, _| {});
        let start = params.ground().resting_state(0.0, 0.0, 0.0);
        let mut plant = Plant::new(params, start);
        // -f64::MAX presses it into the ground: the state would stay finite,
        // the accelerometer would not.
        for bad in [thrust(f64::NAN), thrust(f64::MAX), thrust(-f64::MAX)] {
            let report = plant.step(&bad, DT);
            assert!(report.command_rejected && report.on_ground);
            assert_eq!(*plant.state(), start);
            assert_eq!(report.specific_force_body, Vector3::new(0.0, 0.0, -G));
        }
    }

    #[test]
    fn contact_steps_do_not_allocate() {
        use se3_node::alloc_counter::allocations_by_this_thread;
        let params = grounded(|c, _| c.actuator = ActuatorConfig::ar_drone_2());
        let mut plant = Plant::new(
            params,
            RigidBodyState {
                rho: Vector3::new(0.0, 0.0, -0.02),
                nu: Vector3::new(1.0, 0.0, 0.0),
                omega: Vector3::new(0.0, 0.0, 2.0),
                ..RigidBodyState::at_rest()
            },
        );
        plant.set_rotor_thrusts([0.0; 4]).expect("finite");
        let before = allocations_by_this_thread();
        let (mut touchdowns, mut landed_steps, mut lift_offs) = (0, 0, 0);
        // Touch-down, slide, rest, take off, land again.
        for k in 0..3000 {
            let f = if (1000..1200).contains(&k) {
                1.5 * M * G
            } else {
                0.0
            };
            let was_on_ground = plant.on_ground();
            let report = plant.step(&thrust(f), DT);
            touchdowns += usize::from(report.touchdown.is_some());
            landed_steps += usize::from(report.on_ground);
            lift_offs += usize::from(was_on_ground && !report.on_ground);
        }
        let allocations = allocations_by_this_thread() - before;
        assert_eq!(allocations, 0, "{allocations} allocations in 3000 steps");
        assert!(
            touchdowns == 2 && lift_offs == 1 && landed_steps > 2000,
            "{touchdowns} {lift_offs} {landed_steps}"
        );
        // The counter does count.
        let v: Vec<u8> = Vec::with_capacity(8);
        assert!(allocations_by_this_thread() > before, "{}", v.capacity());
    }

    fn vec3(scale: f64) -> impl Strategy<Value = Vector3<f64>> {
        (-scale..scale, -scale..scale, -scale..scale).prop_map(|(a, b, c)| Vector3::new(a, b, c))
    }

    fn any_command() -> impl Strategy<Value = Wrench> {
        prop_oneof![
            8 => (-5.0..15.0f64, vec3(0.1)).prop_map(|(f, tau)| Wrench { f, tau }),
            1 => Just(thrust(f64::NAN)),
            1 => Just(thrust(f64::MAX)),
            1 => Just(Wrench { f: 1.0, tau: Vector3::new(f64::INFINITY, 0.0, 0.0) }),
            2 => Just(thrust(0.0)),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn no_state_or_command_sequence_penetrates_the_ground_or_makes_a_nan(
            above in prop_oneof![Just(0.0), 0.0..2.0f64],
            rot in vec3(3.0), nu in vec3(4.0), omega in vec3(4.0),
            commands in proptest::collection::vec(any_command(), 1..400),
            substeps in 1u32..=4, friction in 0.0..1.5f64, lagged in any::<bool>(),
            force in vec3(2.0), torque in vec3(0.01), z_g in -1.0..1.0f64,
        ) {
            let params = grounded(|c, g| {
                c.substeps = substeps;
                c.disturbance.force_n = force.into();
                c.disturbance.torque_nm = torque.into();
                if lagged {
                    c.actuator = ActuatorConfig::ar_drone_2();
                }
                g.friction = friction;
                g.height_m = z_g;
            });
            let start = RigidBodyState {
                rho: Vector3::new(0.0, 0.0, z_g - above),
                r: so3::exp(&rot),
                nu,
                omega,
            };
            let mut plant = Plant::try_new(params, start).expect("not below the ground");
            for command in &commands {
                let report = plant.step(command, DT);
                let x = plant.state();
                prop_assert!(x.is_finite(), "{x:?}");
                prop_assert!(x.rho.z <= z_g, "{} below {z_g}", x.rho.z);
                prop_assert!(report.specific_force_body.iter().all(|a| a.is_finite()));
                prop_assert_eq!(report.on_ground, plant.on_ground());
                if plant.on_ground() {
                    prop_assert!(x.rho.z == z_g && is_level(&x.r) && x.nu.z == 0.0);
                    prop_assert!(x.omega.x == 0.0 && x.omega.y == 0.0);
                }
                prop_assert!(so3::is_rotation(&x.r, 1e-12));
            }
        }
    }
}
