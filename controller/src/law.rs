//! The common interface of the tracking laws and what they report.
//!
//! A law is a plain struct: `step` takes the measured state, the reference
//! sample and the time step, returns the wrench and diagnostics, and advances
//! the law's own states (integrators). It never panics, never allocates, never
//! fails: on non-finite input or a degenerate command it returns a safe output
//! and flags it in [`Diagnostics`].

use nalgebra::{Matrix3, Vector3};
use se3_core::{RigidBodyState, Wrench, so3};

use crate::flatness::ReferenceSample;

/// The paper's error measure (8): `ε = |ρ̃| + |log R̃| + |ν̃| + |ω̃|` with
/// `ρ̃ = R_rᵀ(ρ − ρ_r)`, `R̃ = R_rᵀR`, `ν̃ = −R̃ᵀ S(ω_r) ρ̃ + ν − R̃ᵀ ν_r`, `ω̃ = ω − R̃ᵀ ω_r`
/// (zero exactly on the reference; what convergence is judged by).
pub fn epsilon(
    x: &RigidBodyState,
    rho_r: &Vector3<f64>,
    r_r: &Matrix3<f64>,
    nu_r: &Vector3<f64>,
    omega_r: &Vector3<f64>,
) -> f64 {
    let rho_t = r_r.transpose() * (x.rho - rho_r);
    let r_t = r_r.transpose() * x.r;
    let nu_t = -r_t.transpose() * so3::skew(omega_r) * rho_t + x.nu - r_t.transpose() * nu_r;
    let omega_t = x.omega - r_t.transpose() * omega_r;
    rho_t.norm() + so3::angle(&r_t) + nu_t.norm() + omega_t.norm()
}

/// What a law computed besides the wrench (frames as in the math doc).
/// A law fills what it has; the rest is zero (vectors) or the identity (rotations).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Diagnostics {
    /// Virtual input `u` of (13), m/s² (reference body frame).
    pub u: Vector3<f64>,
    /// Desired thrust direction `f_d` (17a), reference body frame.
    pub f_d: Vector3<f64>,
    /// Desired attitude `R_d = Rmin(f_d)` (17b), relative to `R_r`.
    pub r_d: Matrix3<f64>,
    /// `ω_d` and `ω_d'` (exact), rad/s, rad/s².
    pub omega_d: Vector3<f64>,
    pub omega_d_dot: Vector3<f64>,
    /// Attitude error `R_e` (18) and angular velocity error `ω_e` (19).
    pub r_e: Matrix3<f64>,
    pub omega_e: Vector3<f64>,
    /// Position and velocity errors `ρ_e`, `ν_e` (10), reference body frame.
    pub rho_e: Vector3<f64>,
    pub nu_e: Vector3<f64>,
    /// Integrator states `P_e`, `p_e` (13), inertial frame, at the time of the output.
    pub p_big_e: Vector3<f64>,
    pub p_e: Vector3<f64>,
    /// The thrust command was degenerate (|T| ≈ 0, or pointing straight up in the
    /// reference body frame, or negative for Lee); a safe fallback was output.
    pub thrust_floor_hit: bool,
    /// The state, reference or result was not finite; a safe fallback was output
    /// and the integrators were not advanced.
    pub input_invalid: bool,
    /// The anti-windup held the integrator states this step (attitude error too large).
    pub integrator_held: bool,
}

impl Default for Diagnostics {
    fn default() -> Self {
        Self {
            u: Vector3::zeros(),
            f_d: Vector3::zeros(),
            r_d: Matrix3::identity(),
            omega_d: Vector3::zeros(),
            omega_d_dot: Vector3::zeros(),
            r_e: Matrix3::identity(),
            omega_e: Vector3::zeros(),
            rho_e: Vector3::zeros(),
            nu_e: Vector3::zeros(),
            p_big_e: Vector3::zeros(),
            p_e: Vector3::zeros(),
            thrust_floor_hit: false,
            input_invalid: false,
            integrator_held: false,
        }
    }
}

/// A wrench command and how it was obtained.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControlOutput {
    pub wrench: Wrench,
    pub diag: Diagnostics,
}

/// A tracking law.
pub trait TrackingController: Send {
    /// Computes the command from the current state and reference, then advances
    /// the law's internal states by `dt` (s). Never panics, never allocates.
    fn step(
        &mut self,
        state: &RigidBodyState,
        reference: &ReferenceSample,
        dt: f64,
    ) -> ControlOutput;
    /// Clears the internal states (integrators).
    fn reset(&mut self);
    /// Short name for logs and reports (`"lefeber"`, `"lee"`).
    fn name(&self) -> &'static str;
}

/// The output used when the input is not finite: the reference thrust (or
/// `m̂ g` when that is not finite either) and zero torque.
pub(crate) fn invalid_input_output(
    reference: &ReferenceSample,
    m_hat: f64,
    g: f64,
) -> ControlOutput {
    let f = if reference.f_r.is_finite() && reference.f_r > 0.0 {
        reference.f_r
    } else {
        m_hat * g
    };
    ControlOutput {
        wrench: Wrench {
            f,
            tau: Vector3::zeros(),
        },
        diag: Diagnostics {
            input_invalid: true,
            ..Diagnostics::default()
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::config::ControllerConfig;
    use crate::flatness::reference_sample;
    use crate::reference::{PaperTrajectory, Trajectory};
    use se3_node::alloc_counter::allocations_by_this_thread;

    #[test]
    fn epsilon_is_zero_on_the_reference_and_positive_off_it() {
        let mut x = RigidBodyState::at_rest();
        let z = Vector3::zeros();
        assert_eq!(epsilon(&x, &z, &Matrix3::identity(), &z, &z), 0.0);
        x.rho.x = 0.3;
        x.omega.z = 0.1;
        assert!((epsilon(&x, &z, &Matrix3::identity(), &z, &z) - 0.4).abs() < 1e-12);
    }

    #[test]
    fn control_steps_and_reference_samples_do_not_allocate() {
        let cfg = ControllerConfig::default();
        let mut lefeber = crate::any::AnyController::Lefeber(cfg.build_lefeber().expect("valid"));
        let mut lee = crate::any::AnyController::Lee(cfg.build_lee().expect("valid"));
        let j = cfg.j_hat().expect("valid");
        let x = PaperTrajectory::vehicle_initial_state();
        let mut nan = x;
        nan.nu.x = f64::NAN;
        let before = allocations_by_this_thread();
        let mut sum = 0.0;
        for k in 0..100 {
            let t = k as f64 * 0.01;
            let flat = PaperTrajectory.flat_output(t);
            let r =
                reference_sample(&flat, t, cfg.mass_kg, &j, cfg.gravity_m_s2).expect("feasible");
            for law in [&mut lefeber, &mut lee] {
                sum += law.step(&x, &r, 0.01).wrench.f + law.step(&nan, &r, 0.01).wrench.f;
            }
        }
        let allocations = allocations_by_this_thread() - before;
        assert!(sum > 0.0);
        assert_eq!(
            allocations, 0,
            "the per-step code allocated {allocations} times"
        );
        // The counter does see allocations.
        let v: Vec<f64> = std::iter::repeat_n(sum, 3).collect();
        assert!(allocations_by_this_thread() > before && v.len() == 3);
    }
}
