//! One fixed step of a Lie-group integrator for the plant (6): RKMK4, the
//! Runge–Kutta–Munthe-Kaas method built on the classical 4th-order tableau.
//!
//! The state lives on SO(3) × R⁹. Over one step the attitude is written
//! `R(t) = R0 exp(S(θ(t)))` with `θ(0) = 0`; for `R' = R S(ω)` the local
//! coordinate obeys
//!
//! ```text
//! θ' = dexp⁻¹_θ(ω) = ω + ½ θ × ω + (1/12) θ × (θ × ω) + O(|θ|⁴ |ω|)
//! ```
//!
//! (the inverse of the right Jacobian of SO(3)). Classical RK4 is applied to
//! `(θ, ρ, ν, ω)` in these coordinates and the step ends with
//! `R1 = R0 exp(S(θ1))`. Truncating `dexp⁻¹` after the `θ × (θ × ω)` term
//! keeps the method of order 4 (the dropped terms are `O(h⁴)` inside the
//! stages, `O(h⁵)` in the step). The wrench is held constant over the step.
//!
//! Orthonormality: `R0 exp(S(θ))` is a rotation up to round-off, but the
//! round-off of a product of millions of rotations drifts. Each step ends with
//! one Newton–Schulz iteration towards the polar factor,
//! `R ← ½ R (3I - RᵀR)`, which squares the orthonormality error; `R` stays
//! orthonormal to a few ulp indefinitely (tested over a simulated hour).

use nalgebra::{Matrix3, Vector3};
use se3_core::{RigidBodyState, Wrench, so3};

use crate::config::{Disturbance, VehicleParams};
use crate::dynamics::{StateDerivative, derivatives};

/// `dexp⁻¹_θ(ω)` for the right-trivialised exponential, truncated after the
/// second-order term: `ω + ½ θ×ω + (1/12) θ×(θ×ω)` (enough for order 4).
pub fn dexp_inv(theta: &Vector3<f64>, omega: &Vector3<f64>) -> Vector3<f64> {
    let t_x_w = theta.cross(omega);
    omega + t_x_w * 0.5 + theta.cross(&t_x_w) * (1.0 / 12.0)
}

/// One Newton–Schulz iteration towards the nearest rotation:
/// `½ R (3I - RᵀR)`; for `R` within `ε` of SO(3) the result is within `O(ε²)`.
pub fn reorthonormalize(r: &Matrix3<f64>) -> Matrix3<f64> {
    let rtr = r.tr_mul(r);
    r * (Matrix3::identity() * 3.0 - rtr) * 0.5
}

/// The RKMK stage state `(R0 exp(S(θ)), x0 + a k)`.
fn stage(x0: &RigidBodyState, theta: &Vector3<f64>, k: &StateDerivative, a: f64) -> RigidBodyState {
    RigidBodyState {
        rho: x0.rho + k.rho_dot * a,
        r: x0.r * so3::exp(theta),
        nu: x0.nu + k.nu_dot * a,
        omega: x0.omega + k.omega_dot * a,
    }
}

/// Advances `state` by `h` seconds under the constant `wrench` and
/// `disturbance` with one RKMK4 step (see the module doc). No allocation.
pub fn rkmk4_step(
    vehicle: &VehicleParams,
    state: &RigidBodyState,
    wrench: &Wrench,
    disturbance: &Disturbance,
    h: f64,
) -> RigidBodyState {
    let x0 = state;
    let half = 0.5 * h;
    // Stage 1 at θ = 0, where dexp⁻¹ is the identity.
    let k1 = derivatives(vehicle, x0, wrench, disturbance);
    let q1 = x0.omega;
    // Stage 2.
    let th2 = q1 * half;
    let x2 = stage(x0, &th2, &k1, half);
    let k2 = derivatives(vehicle, &x2, wrench, disturbance);
    let q2 = dexp_inv(&th2, &x2.omega);
    // Stage 3.
    let th3 = q2 * half;
    let x3 = stage(x0, &th3, &k2, half);
    let k3 = derivatives(vehicle, &x3, wrench, disturbance);
    let q3 = dexp_inv(&th3, &x3.omega);
    // Stage 4.
    let th4 = q3 * h;
    let x4 = stage(x0, &th4, &k3, h);
    let k4 = derivatives(vehicle, &x4, wrench, disturbance);
    let q4 = dexp_inv(&th4, &x4.omega);
    // Combination with the weights (1, 2, 2, 1)/6.
    let w = h / 6.0;
    let theta = (q1 + (q2 + q3) * 2.0 + q4) * w;
    RigidBodyState {
        rho: x0.rho + (k1.rho_dot + (k2.rho_dot + k3.rho_dot) * 2.0 + k4.rho_dot) * w,
        r: reorthonormalize(&(x0.r * so3::exp(&theta))),
        nu: x0.nu + (k1.nu_dot + (k2.nu_dot + k3.nu_dot) * 2.0 + k4.nu_dot) * w,
        omega: x0.omega + (k1.omega_dot + (k2.omega_dot + k3.omega_dot) * 2.0 + k4.omega_dot) * w,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::VehicleConfig;
    use crate::dynamics::{angular_momentum_inertial, rotational_kinetic_energy};
    use approx::assert_relative_eq;

    fn vehicle() -> VehicleParams {
        VehicleConfig::default()
            .validate()
            .expect("default vehicle")
    }

    fn tumbling() -> RigidBodyState {
        RigidBodyState {
            rho: Vector3::new(0.5, -0.2, -1.0),
            r: so3::exp(&Vector3::new(0.4, -1.1, 0.7)),
            nu: Vector3::new(0.3, -0.4, 0.2),
            omega: Vector3::new(1.0, 0.3, -2.0),
        }
    }

    fn integrate(x0: &RigidBodyState, wrench: &Wrench, t_end: f64, n: usize) -> RigidBodyState {
        let v = vehicle();
        let h = t_end / n as f64;
        let mut x = *x0;
        for _ in 0..n {
            x = rkmk4_step(&v, &x, wrench, &Disturbance::zero(), h);
        }
        x
    }

    fn error(a: &RigidBodyState, b: &RigidBodyState) -> f64 {
        so3::distance(&a.r, &b.r)
            + (a.rho - b.rho).norm()
            + (a.nu - b.nu).norm()
            + (a.omega - b.omega).norm()
    }

    #[test]
    fn dexp_inv_inverts_the_derivative_of_the_exponential() {
        // d/ds exp(S(θ + s δ)) = exp(S(θ)) S(ω) defines ω; dexp⁻¹_θ(ω) must give δ back.
        let theta = Vector3::new(0.02, -0.03, 0.01);
        let delta = Vector3::new(0.7, 0.2, -0.5);
        let eps = 1e-6;
        let d = (so3::exp(&(theta + delta * eps)) - so3::exp(&(theta - delta * eps))) / (2.0 * eps);
        let omega = so3::vee(&(so3::exp(&theta).transpose() * d));
        // Truncation error |θ|⁴|ω|/720 ~ 1e-9, central differences ~1e-10.
        assert_relative_eq!(dexp_inv(&theta, &omega), delta, epsilon = 1e-8);
        let naive_error = (omega - delta).norm();
        assert!(
            naive_error > 1e-3,
            "the correction must matter here: {naive_error}"
        );
    }

    #[test]
    fn rkmk4_converges_at_fourth_order() {
        // A tumbling body under thrust and torque; the reference is the same
        // scheme with a 16 times smaller step.
        let x0 = tumbling();
        let w = Wrench {
            f: 3.0,
            tau: Vector3::new(0.01, -0.02, 0.005),
        };
        let t = 1.0;
        let fine = integrate(&x0, &w, t, 3200);
        let e1 = error(&integrate(&x0, &w, t, 50), &fine);
        let e2 = error(&integrate(&x0, &w, t, 100), &fine);
        let e3 = error(&integrate(&x0, &w, t, 200), &fine);
        let (p1, p2) = ((e1 / e2).log2(), (e2 / e3).log2());
        assert!(
            (3.7..4.4).contains(&p1) && (3.7..4.4).contains(&p2),
            "orders {p1}, {p2} (errors {e1}, {e2}, {e3})"
        );
    }

    #[test]
    fn the_attitude_update_is_fourth_order_too() {
        // Torque-free tumbling, attitude only: exp of the RK-averaged rate
        // without the dexp⁻¹ correction is only second order; RKMK4 is fourth.
        let x0 = tumbling();
        let t = 2.0;
        let fine = integrate(&x0, &Wrench::zero(), t, 6400);
        let e = |n| so3::distance(&integrate(&x0, &Wrench::zero(), t, n).r, &fine.r);
        let p = (e(100) / e(200)).log2();
        assert!((3.7..4.4).contains(&p), "order {p}");
    }

    #[test]
    fn a_torque_free_body_keeps_momentum_and_energy_over_one_step() {
        let v = vehicle();
        let x0 = tumbling();
        let x1 = rkmk4_step(&v, &x0, &Wrench::zero(), &Disturbance::zero(), 5e-4);
        let (h0, h1) = (
            angular_momentum_inertial(&v, &x0),
            angular_momentum_inertial(&v, &x1),
        );
        assert_relative_eq!(h1, h0, max_relative = 1e-14);
        let (e0, e1) = (
            rotational_kinetic_energy(&v, &x0.omega),
            rotational_kinetic_energy(&v, &x1.omega),
        );
        assert_relative_eq!(e1, e0, max_relative = 1e-14);
    }

    #[test]
    fn reorthonormalize_squares_the_orthonormality_error() {
        let r = so3::exp(&Vector3::new(0.3, 1.2, -0.4));
        let perturbed = r + Matrix3::new(1.0, -2.0, 0.5, 0.3, 0.7, -1.0, 2.0, 0.1, -0.4) * 1e-6;
        let before = so3::orthonormality_error(&perturbed);
        let after = so3::orthonormality_error(&reorthonormalize(&perturbed));
        // E = RᵀR - I becomes (3/4)E² + (1/4)E³, so amax(E) shrinks to at most 3 amax(E)².
        assert!(
            before > 1e-6 && after <= 3.0 * before * before,
            "{before} -> {after}"
        );
        // On an exact rotation it changes (almost) nothing.
        assert!((reorthonormalize(&r) - r).amax() < 1e-15);
    }
}
