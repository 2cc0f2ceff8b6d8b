//! What the controller's benches share: the true vehicle of the paper scenario (mass
//! 0.456 kg against the law's 0.48 kg) as the rigid body (6) stepped by RK4, to fly the
//! law to the state a step is benched at.

use nalgebra::{Matrix3, Vector3};
use se3_core::so3::{e3, skew};
use se3_core::{RigidBodyState, Wrench};

pub const M_TRUE: f64 = 0.456;
pub const M_HAT: f64 = 0.48;
pub const G: f64 = 9.81;
pub const DT: f64 = 2e-3;

pub fn j() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(0.0022, 0.0025, 0.0045))
}

/// The rigid body (6) with the true mass: `(ρ', R', ν', ω')`.
pub fn rhs(x: &RigidBodyState, w: &Wrench, j_inv: &Matrix3<f64>) -> RigidBodyState {
    let e3 = e3::<f64>();
    RigidBodyState {
        rho: x.r * x.nu,
        r: x.r * skew(&x.omega),
        nu: -x.omega.cross(&x.nu) + x.r.transpose() * e3 * G - e3 * (w.f / M_TRUE),
        omega: j_inv * ((j() * x.omega).cross(&x.omega) + w.tau),
    }
}

/// `x + Σ c_i d_i`.
fn combine(x: &RigidBodyState, terms: &[(f64, &RigidBodyState)]) -> RigidBodyState {
    let mut out = *x;
    for (c, d) in terms {
        out.rho += d.rho * *c;
        out.r += d.r * *c;
        out.nu += d.nu * *c;
        out.omega += d.omega * *c;
    }
    out
}

/// One RK4 step of `h` under the held wrench `w`.
pub fn rk4(x: &RigidBodyState, w: &Wrench, h: f64, j_inv: &Matrix3<f64>) -> RigidBodyState {
    let k1 = rhs(x, w, j_inv);
    let k2 = rhs(&combine(x, &[(h / 2.0, &k1)]), w, j_inv);
    let k3 = rhs(&combine(x, &[(h / 2.0, &k2)]), w, j_inv);
    let k4 = rhs(&combine(x, &[(h, &k3)]), w, j_inv);
    let s = h / 6.0;
    combine(x, &[(s, &k1), (2.0 * s, &k2), (2.0 * s, &k3), (s, &k4)])
}
