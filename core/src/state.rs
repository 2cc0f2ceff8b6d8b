//! Plain physical quantities shared by the libraries (nalgebra, `f64`, SI units).

use nalgebra::{Matrix3, Vector3};

/// Standard gravity used by the paper, m/s².
pub const STANDARD_GRAVITY: f64 = 9.81;

/// The rigid-body state of (6): position `ρ` (NED, m), attitude `R` (body FRD to
/// NED), body linear velocity `ν` (m/s) and body angular velocity `ω` (rad/s).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidBodyState {
    pub rho: Vector3<f64>,
    pub r: Matrix3<f64>,
    pub nu: Vector3<f64>,
    pub omega: Vector3<f64>,
}

impl RigidBodyState {
    /// At rest at the origin, level.
    pub fn at_rest() -> Self {
        Self {
            rho: Vector3::zeros(),
            r: Matrix3::identity(),
            nu: Vector3::zeros(),
            omega: Vector3::zeros(),
        }
    }

    /// Inertial velocity `v = R ν`.
    pub fn velocity(&self) -> Vector3<f64> {
        self.r * self.nu
    }

    /// Every component is finite.
    pub fn is_finite(&self) -> bool {
        self.rho
            .iter()
            .chain(self.r.iter())
            .chain(self.nu.iter())
            .chain(self.omega.iter())
            .all(|x| x.is_finite())
    }

    /// The same physical state seen from an inertial frame rotated by `q`
    /// (`ρ → Qρ`, `R → QR`; body quantities unchanged).
    pub fn rotated(&self, q: &Matrix3<f64>) -> Self {
        Self {
            rho: q * self.rho,
            r: q * self.r,
            ..*self
        }
    }
}

/// Collective thrust `f ≥ 0` (N, along body `-e3`) and body torque `τ` (N m).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Wrench {
    pub f: f64,
    pub tau: Vector3<f64>,
}

impl Wrench {
    pub fn zero() -> Self {
        Self {
            f: 0.0,
            tau: Vector3::zeros(),
        }
    }

    pub fn is_finite(&self) -> bool {
        self.f.is_finite() && self.tau.iter().all(|x| x.is_finite())
    }
}
