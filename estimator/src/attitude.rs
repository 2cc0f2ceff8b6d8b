//! Attitude: gyro integration on SO(3) and a Mahony-style complementary correction toward
//! the AHRS attitude, with gyro-bias estimation.
//!
//! Continuous-time filter (Mahony, Hamel, Pflimlin 2008, "Nonlinear complementary filters on
//! the special orthogonal group", passive filter (13)), with the body-frame error
//! `θ = log(R̂ᵀ R_m)`:
//!
//! ```text
//! R̂' = R̂ S(ω_y − b̂_g + k_p θ)        b̂_g' = −k_i θ
//! ```
//!
//! With `b̃ = b_g − b̂_g` the small-error dynamics are `θ'' + k_p θ' + k_i θ = 0`: the defaults
//! `k_p = 1/s`, `k_i = 0.25/s²` give a double pole at −0.5/s. The correction is applied as a
//! discrete step at each attitude reading (gain `1 − exp(−k_p Δt)` over the time `Δt` since the
//! previous reading), the gyro is integrated through the exponential map at every IMU sample.

use nalgebra::{Matrix3, Vector3};
use se3_core::so3;

/// `R̂ ← R̂ exp(S(ω̄ dt))`: exact integration of `R' = R S(ω)` (6) for a constant rate over `dt`.
pub fn propagate(r_hat: &Matrix3<f64>, omega_mean: &Vector3<f64>, dt: f64) -> Matrix3<f64> {
    reorthonormalize(&(r_hat * so3::exp(&(omega_mean * dt))))
}

/// Fraction of the attitude error removed by one reading: `1 − exp(−k_p Δt)` (exact for (13)
/// with the error held over `Δt`).
pub fn correction_fraction(k_p: f64, dt: f64) -> f64 {
    1.0 - (-k_p * dt).exp()
}

/// World-frame attitude error `φ = R̂ log(R̂ᵀ R_m)`: the rotation vector (NED) that takes the
/// estimate `R̂` (at the reading's time) onto the measurement `R_m`, `exp(S(φ)) R̂ = R_m`.
pub fn attitude_error_world(r_hat: &Matrix3<f64>, r_meas: &Matrix3<f64>) -> Vector3<f64> {
    r_hat * so3::log(&(r_hat.transpose() * r_meas))
}

/// Applies the correction `R̂ ← exp(S(α φ)) R̂` and returns the body-frame error `θ = R̂ᵀ φ`
/// (before the correction) that drives the bias estimate.
pub fn correct(
    r_hat: &Matrix3<f64>,
    phi: &Vector3<f64>,
    alpha: f64,
) -> (Matrix3<f64>, Vector3<f64>) {
    let theta = r_hat.transpose() * phi;
    (reorthonormalize(&(so3::exp(&(phi * alpha)) * r_hat)), theta)
}

/// `b̂_g ← b̂_g − k_i θ Δt` (13), clamped to `±limit` per axis.
pub fn update_gyro_bias(
    b_g: &Vector3<f64>,
    theta: &Vector3<f64>,
    k_i: f64,
    dt: f64,
    limit: f64,
) -> Vector3<f64> {
    (b_g - theta * (k_i * dt)).map(|b| b.clamp(-limit, limit))
}

/// One Newton step toward the nearest rotation, `R (3I − RᵀR) / 2`: removes the O(ε)
/// orthonormality drift of repeated products (quadratically convergent).
pub fn reorthonormalize(r: &Matrix3<f64>) -> Matrix3<f64> {
    r * (Matrix3::identity() * 3.0 - r.transpose() * r) * 0.5
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn propagation_follows_a_constant_rate_exactly() {
        let omega = Vector3::new(0.3, -0.2, 1.1);
        let mut r = Matrix3::identity();
        for _ in 0..1000 {
            r = propagate(&r, &omega, 0.002);
        }
        assert_relative_eq!(r, so3::exp(&(omega * 2.0)), epsilon = 1e-12);
        assert!(so3::is_rotation(&r, 1e-14));
    }

    #[test]
    fn reorthonormalization_removes_small_drift() {
        let r = so3::exp(&Vector3::new(0.4, 0.5, -0.6));
        let drifted = r + Matrix3::new(1e-6, 0.0, 2e-6, 0.0, -1e-6, 0.0, 3e-6, 0.0, 0.0);
        assert!(so3::orthonormality_error(&drifted) > 1e-6);
        let fixed = reorthonormalize(&drifted);
        assert!(
            so3::orthonormality_error(&fixed) < 1e-10,
            "{}",
            so3::orthonormality_error(&fixed)
        );
        assert!(so3::distance(&fixed, &r) < 1e-5);
    }

    #[test]
    fn a_full_correction_lands_on_the_measurement() {
        let r_hat = so3::exp(&Vector3::new(0.1, 0.2, 0.3));
        let r_meas = so3::exp(&Vector3::new(-0.5, 0.1, 2.0));
        let phi = attitude_error_world(&r_hat, &r_meas);
        let (r_new, theta) = correct(&r_hat, &phi, 1.0);
        assert_relative_eq!(r_new, r_meas, epsilon = 1e-12);
        assert_relative_eq!(
            theta,
            so3::log(&(r_hat.transpose() * r_meas)),
            epsilon = 1e-12
        );
        let (half, _) = correct(&r_hat, &phi, 0.5);
        assert_relative_eq!(
            so3::distance(&half, &r_hat),
            0.5 * phi.norm(),
            epsilon = 1e-12
        );
    }

    #[test]
    fn the_bias_update_moves_against_the_error_and_saturates() {
        let b = update_gyro_bias(
            &Vector3::zeros(),
            &Vector3::new(0.1, -0.2, 0.0),
            0.5,
            0.01,
            1.0,
        );
        assert_relative_eq!(b, Vector3::new(-0.0005, 0.001, 0.0), epsilon = 1e-15);
        let b = update_gyro_bias(
            &Vector3::zeros(),
            &Vector3::new(100.0, 0.0, 0.0),
            1.0,
            1.0,
            0.15,
        );
        assert_eq!(b.x, -0.15);
        assert_relative_eq!(
            correction_fraction(1.0, 0.01),
            0.00995016625,
            epsilon = 1e-10
        );
    }
}
