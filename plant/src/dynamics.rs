//! The rigid-body model (6) of the quadrotor as plain functions.
//!
//! NED inertial frame, FRD body frame, `R` maps body to inertial, `e3` points
//! down, the collective thrust `f` acts along body `-e3`. With an external
//! force `F_d` (inertial) and torque `τ_d` (body):
//!
//! ```text
//! ρ' = R ν                                              (6a)
//! ν' = -S(ω) ν + g Rᵀ e3 - (f/m) e3 + Rᵀ F_d / m        (6b)
//! R' = R S(ω)                                           (6c)
//! J ω' = S(J ω) ω + τ + τ_d                             (6d)
//! ```
//!
//! (6c) is left to the integrator ([`crate::integrator`]), which moves `R` on
//! SO(3) with the exponential map.

use nalgebra::{Matrix3, Vector3};
use se3_core::{RigidBodyState, Wrench, so3};

use crate::config::{Disturbance, VehicleParams};

/// Time derivatives of the vector parts of the state (the attitude's is `R S(ω)`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StateDerivative {
    /// `ρ'`, inertial velocity, m/s.
    pub rho_dot: Vector3<f64>,
    /// `ν'`, body-frame derivative of the body velocity, m/s².
    pub nu_dot: Vector3<f64>,
    /// `ω'`, body angular acceleration, rad/s².
    pub omega_dot: Vector3<f64>,
}

/// Right-hand side of (6a), (6b), (6d) for the wrench `wrench` (`f`, `τ`) and
/// the external `disturbance`.
pub fn derivatives(
    vehicle: &VehicleParams,
    state: &RigidBodyState,
    wrench: &Wrench,
    disturbance: &Disturbance,
) -> StateDerivative {
    let (m, g) = (vehicle.mass(), vehicle.gravity());
    let e3 = so3::e3::<f64>();
    let (r, nu, omega) = (&state.r, &state.nu, &state.omega);
    // (6a)
    let rho_dot = r * nu;
    // (6b), with the disturbance force brought into the body frame.
    let nu_dot =
        -omega.cross(nu) + r.tr_mul(&(e3 * g + disturbance.force / m)) - e3 * (wrench.f / m);
    // (6d): J ω' = Jω × ω + τ + τ_d.
    let j_omega = vehicle.inertia() * omega;
    let omega_dot =
        vehicle.inertia_inv() * (j_omega.cross(omega) + wrench.tau + disturbance.torque);
    StateDerivative {
        rho_dot,
        nu_dot,
        omega_dot,
    }
}

/// What an ideal accelerometer at the centre of mass measures, FRD body frame,
/// m/s²: `Rᵀ(ρ'' - g e3) = -(f/m) e3 + Rᵀ F_d / m` (from (6b)); `-g e3` in hover.
pub fn specific_force_body(
    vehicle: &VehicleParams,
    wrench: &Wrench,
    disturbance: &Disturbance,
    r: &Matrix3<f64>,
) -> Vector3<f64> {
    let m = vehicle.mass();
    r.tr_mul(&(disturbance.force / m)) - so3::e3::<f64>() * (wrench.f / m)
}

/// Inertial angular momentum `R J ω`, kg m²/s (constant when no torque acts).
pub fn angular_momentum_inertial(vehicle: &VehicleParams, state: &RigidBodyState) -> Vector3<f64> {
    state.r * (vehicle.inertia() * state.omega)
}

/// Rotational kinetic energy `½ ωᵀ J ω`, J (constant when no torque acts).
pub fn rotational_kinetic_energy(vehicle: &VehicleParams, omega: &Vector3<f64>) -> f64 {
    0.5 * omega.dot(&(vehicle.inertia() * omega))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::VehicleConfig;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn vehicle() -> VehicleParams {
        VehicleConfig::default()
            .validate()
            .expect("default vehicle")
    }

    fn vec3(scale: f64) -> impl Strategy<Value = Vector3<f64>> {
        (-scale..scale, -scale..scale, -scale..scale).prop_map(|(a, b, c)| Vector3::new(a, b, c))
    }

    fn state(rot: Vector3<f64>, nu: Vector3<f64>, omega: Vector3<f64>) -> RigidBodyState {
        RigidBodyState {
            rho: Vector3::new(1.0, -2.0, 3.0),
            r: so3::exp(&rot),
            nu,
            omega,
        }
    }

    proptest! {
        #[test]
        fn inertial_acceleration_is_gravity_minus_thrust_plus_disturbance(
            rot in vec3(3.0), nu in vec3(2.0), omega in vec3(3.0), f in 0.0..10.0f64, fd in vec3(1.0)
        ) {
            let v = vehicle();
            let x = state(rot, nu, omega);
            let d = Disturbance { force: fd, torque: Vector3::zeros() };
            let k = derivatives(&v, &x, &Wrench { f, tau: Vector3::zeros() }, &d);
            // v' = (Rν)' = R S(ω) ν + R ν' = g e3 - (f/m) R e3 + F_d/m.
            let a = x.r * omega.cross(&nu) + x.r * k.nu_dot;
            let e3 = so3::e3::<f64>();
            let expected = e3 * v.gravity() - x.r * e3 * (f / v.mass()) + fd / v.mass();
            assert_relative_eq!(a, expected, epsilon = 1e-12);
            prop_assert_eq!(k.rho_dot, x.r * nu);
            // The accelerometer measures the same acceleration minus gravity, in the body.
            let sf = specific_force_body(&v, &Wrench { f, tau: Vector3::zeros() }, &d, &x.r);
            assert_relative_eq!(x.r * sf, expected - e3 * v.gravity(), epsilon = 1e-12);
        }

        #[test]
        fn angular_momentum_changes_by_the_inertial_torque_and_energy_by_its_power(
            rot in vec3(3.0), omega in vec3(3.0), tau in vec3(0.1), tau_d in vec3(0.05)
        ) {
            let v = vehicle();
            let x = state(rot, Vector3::zeros(), omega);
            let d = Disturbance { force: Vector3::zeros(), torque: tau_d };
            let k = derivatives(&v, &x, &Wrench { f: 1.0, tau }, &d);
            // d/dt (R J ω) = R S(ω) J ω + R J ω' = R (τ + τ_d).
            let h_dot = x.r * omega.cross(&(v.inertia() * omega)) + x.r * (v.inertia() * k.omega_dot);
            assert_relative_eq!(h_dot, x.r * (tau + tau_d), epsilon = 1e-12);
            // d/dt (½ ωᵀ J ω) = ωᵀ (τ + τ_d).
            let e_dot = omega.dot(&(v.inertia() * k.omega_dot));
            assert_relative_eq!(e_dot, omega.dot(&(tau + tau_d)), epsilon = 1e-12);
        }
    }

    #[test]
    fn hover_has_zero_acceleration_and_reads_minus_g() {
        let v = vehicle();
        let hover = Wrench {
            f: v.mass() * v.gravity(),
            tau: Vector3::zeros(),
        };
        let k = derivatives(&v, &RigidBodyState::at_rest(), &hover, &Disturbance::zero());
        assert!(k.nu_dot.amax() < 1e-14 && k.omega_dot.amax() == 0.0 && k.rho_dot.amax() == 0.0);
        let sf = specific_force_body(&v, &hover, &Disturbance::zero(), &Matrix3::identity());
        assert_relative_eq!(sf, Vector3::new(0.0, 0.0, -9.81), epsilon = 1e-14);
    }

    #[test]
    fn rotation_about_a_principal_axis_is_steady() {
        let v = vehicle();
        let x = state(
            Vector3::new(0.3, -0.2, 0.1),
            Vector3::zeros(),
            Vector3::new(0.0, 0.0, 5.0),
        );
        let k = derivatives(&v, &x, &Wrench::zero(), &Disturbance::zero());
        assert_eq!(k.omega_dot, Vector3::zeros());
        // Off a principal axis the gyroscopic term is J⁻¹ (Jω × ω) ≠ 0.
        let x = state(
            Vector3::zeros(),
            Vector3::zeros(),
            Vector3::new(1.0, 0.0, 1.0),
        );
        let k = derivatives(&v, &x, &Wrench::zero(), &Disturbance::zero());
        // (Jω × ω)_y = J_z ω_z ω_x - J_x ω_x ω_z.
        assert_relative_eq!(k.omega_dot.y, (0.0045 - 0.0022) / 0.0025, epsilon = 1e-12);
    }
}
