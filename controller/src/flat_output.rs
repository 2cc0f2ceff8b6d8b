//! What every reference gives the controller: the flat output `ρ_r, …, ρ_r''''` and
//! `ψ_r, ψ_r', ψ_r''` at a time ([`FlatOutput`]), and the trait of a reference
//! trajectory ([`Trajectory`]): the analytic kinds of [`crate::reference`] and the
//! piecewise polynomials of [`crate::trajectory`] implement it, the flatness map
//! ([`crate::flatness`]) consumes it.

use nalgebra::Vector3;

/// The flat output of the quadrotor at one instant: `rho[k]` is the k-th time
/// derivative of `ρ_r` (NED, m/sᵏ), k = 0..4; `psi = [ψ_r, ψ_r', ψ_r'']` (rad, rad/s, rad/s²).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlatOutput {
    pub rho: [Vector3<f64>; 5],
    pub psi: [f64; 3],
}

/// A reference trajectory with analytic derivatives.
pub trait Trajectory: Send + Sync + std::fmt::Debug {
    /// The flat output `ρ_r, …, ρ_r''''` and `ψ_r, ψ_r', ψ_r''` at time `t` (s).
    fn flat_output(&self, t: f64) -> FlatOutput;
}
