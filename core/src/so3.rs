//! SO(3) helpers shared by the controller, the plant and the estimator.
//!
//! Conventions (see `docs/controller-math.md` of the shared docs): `R` maps body
//! to inertial (NED world, FRD body), `S(a) b = a × b`, `vee(S(a)) = a`.
//! Everything here is generic over the scalar so the controller can evaluate
//! the same formulas on dual numbers to get exact time derivatives.

use nalgebra::{Matrix3, RealField, Vector3};

/// `e3 = [0, 0, 1]`: points down in NED.
pub fn e3<T: RealField + Copy>() -> Vector3<T> {
    Vector3::new(T::zero(), T::zero(), T::one())
}

/// Skew-symmetric matrix `S(a)` with `S(a) b = a × b`.
pub fn skew<T: RealField + Copy>(a: &Vector3<T>) -> Matrix3<T> {
    let z = T::zero();
    Matrix3::new(z, -a.z, a.y, a.z, z, -a.x, -a.y, a.x, z)
}

/// `vee(S(a)) = a`; for a general matrix it returns the vee of its skew part.
pub fn vee<T: RealField + Copy>(m: &Matrix3<T>) -> Vector3<T> {
    let half = T::from_subset(&0.5);
    Vector3::new(
        (m[(2, 1)] - m[(1, 2)]) * half,
        (m[(0, 2)] - m[(2, 0)]) * half,
        (m[(1, 0)] - m[(0, 1)]) * half,
    )
}

/// Rotation about the z axis by `psi` (body to inertial).
pub fn rot_z<T: RealField + Copy>(psi: T) -> Matrix3<T> {
    let (s, c) = psi.sin_cos();
    let (z, o) = (T::zero(), T::one());
    Matrix3::new(c, -s, z, s, c, z, z, z, o)
}

/// The minimal rotation taking `e3` to the unit vector `b` (`b3 > -1`), (17b).
pub fn rmin<T: RealField + Copy>(b: &Vector3<T>) -> Matrix3<T> {
    let (b1, b2, b3) = (b.x, b.y, b.z);
    let o = T::one();
    let d = o + b3;
    Matrix3::new(
        o - b1 * b1 / d,
        -b1 * b2 / d,
        b1,
        -b1 * b2 / d,
        o - b2 * b2 / d,
        b2,
        -b1,
        -b2,
        b3,
    )
}

/// Body angular velocity of `Rmin(b(t))`, i.e. `Rmin(b)' = Rmin(b) S(ω)`,
/// from `b` and `b'` (the ω formula below (17b)).
pub fn rmin_omega<T: RealField + Copy>(b: &Vector3<T>, b_dot: &Vector3<T>) -> Vector3<T> {
    let d = T::one() + b.z;
    Vector3::new(
        -b_dot.y + b.y * b_dot.z / d,
        b_dot.x - b.x * b_dot.z / d,
        (b.y * b_dot.x - b.x * b_dot.y) / d,
    )
}

/// Exponential map `exp(S(theta))` (Rodrigues), accurate near zero.
pub fn exp(theta: &Vector3<f64>) -> Matrix3<f64> {
    let angle2 = theta.norm_squared();
    let k = skew(theta);
    let (a, b) = if angle2 < 1e-4 {
        // sin(θ)/θ and (1 − cos θ)/θ² by their Taylor series: for |θ| < 0.01 the
        // first omitted terms (θ⁸/9!, θ⁸/10!) are below 1e-21, far under f64
        // round-off, and this avoids sin/cos in the integrator's many tiny steps.
        let x = angle2;
        (
            1.0 - x / 6.0 * (1.0 - x / 20.0 * (1.0 - x / 42.0)),
            0.5 - x / 24.0 * (1.0 - x / 30.0 * (1.0 - x / 56.0)),
        )
    } else {
        let angle = angle2.sqrt();
        (angle.sin() / angle, (1.0 - angle.cos()) / angle2)
    };
    Matrix3::identity() + k * a + k * k * b
}

/// Logarithm map: the rotation vector `theta` with `exp(S(theta)) = r`, `|theta| ≤ π`.
/// Robust at zero and at π (uses the quaternion of `r`).
pub fn log(r: &Matrix3<f64>) -> Vector3<f64> {
    let q = nalgebra::UnitQuaternion::from_matrix_eps(
        r,
        1e-15,
        100,
        nalgebra::UnitQuaternion::identity(),
    );
    q.scaled_axis()
}

/// Geodesic angle `|log r|` in radians, in `[0, π]`, robust near 0 and π.
pub fn angle(r: &Matrix3<f64>) -> f64 {
    // atan2(|vee(r - rᵀ)|, trace - 1) is accurate over the whole range.
    let s = 2.0 * vee(r).norm();
    let c = r.trace() - 1.0;
    s.atan2(c)
}

/// Attitude distance `d(R1, R2) = |log(R1 R2ᵀ)|`.
pub fn distance(r1: &Matrix3<f64>, r2: &Matrix3<f64>) -> f64 {
    angle(&(r1 * r2.transpose()))
}

/// The rotation nearest to `m` in the Frobenius norm (polar decomposition by SVD).
/// Returns `None` when `m` is singular or the SVD does not converge.
pub fn nearest_rotation(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let svd = nalgebra::linalg::SVD::try_new(*m, true, true, 1e-15, 1000)?;
    let (u, v_t) = (svd.u?, svd.v_t?);
    if svd.singular_values.min() <= 0.0 {
        return None;
    }
    let mut d = Matrix3::identity();
    d[(2, 2)] = (u * v_t).determinant().signum();
    Some(u * d * v_t)
}

/// Largest deviation of `rᵀr` from the identity (orthonormality check).
pub fn orthonormality_error(r: &Matrix3<f64>) -> f64 {
    (r.transpose() * r - Matrix3::identity()).amax()
}

/// Whether `r` is a rotation to within `tol` (orthonormal and `det = +1`).
pub fn is_rotation(r: &Matrix3<f64>, tol: f64) -> bool {
    r.iter().all(|x| x.is_finite())
        && orthonormality_error(r) <= tol
        && (r.determinant() - 1.0).abs() <= tol
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn vec3() -> impl Strategy<Value = Vector3<f64>> {
        (-3.0..3.0f64, -3.0..3.0f64, -3.0..3.0f64).prop_map(|(a, b, c)| Vector3::new(a, b, c))
    }

    proptest! {
        #[test]
        fn skew_is_the_cross_product(a in vec3(), b in vec3()) {
            assert_relative_eq!(skew(&a) * b, a.cross(&b), epsilon = 1e-12);
            assert_relative_eq!(vee(&skew(&a)), a, epsilon = 1e-15);
        }

        #[test]
        fn exp_of_log_is_identity(theta in vec3()) {
            prop_assume!(theta.norm() < 3.1);
            let r = exp(&theta);
            prop_assert!(is_rotation(&r, 1e-12));
            assert_relative_eq!(log(&r), theta, epsilon = 1e-9);
            assert_relative_eq!(angle(&r), theta.norm(), epsilon = 1e-9);
        }

        #[test]
        fn rmin_is_a_rotation_taking_e3_to_b(v in vec3()) {
            prop_assume!(v.norm() > 1e-3);
            let b = v.normalize();
            prop_assume!(b.z > -0.99);
            let r = rmin(&b);
            prop_assert!(is_rotation(&r, 1e-12));
            assert_relative_eq!(r * e3::<f64>(), b, epsilon = 1e-12);
        }

        #[test]
        fn rmin_omega_matches_finite_differences(v in vec3(), w in vec3()) {
            prop_assume!(v.norm() > 0.5);
            let b_of = |t: f64| (v + w * t).normalize();
            prop_assume!(b_of(0.0).z > -0.9);
            let h = 1e-5;
            let b = b_of(0.0);
            let b_dot = (b_of(h) - b_of(-h)) / (2.0 * h);
            let r_dot = (rmin(&b_of(h)) - rmin(&b_of(-h))) / (2.0 * h);
            let omega_fd = vee(&(rmin(&b).transpose() * r_dot));
            assert_relative_eq!(rmin_omega(&b, &b_dot), omega_fd, epsilon = 1e-6, max_relative = 1e-6);
        }
    }

    #[test]
    fn exp_series_and_closed_form_agree_at_the_switch() {
        for angle in [0.5e-2_f64, 0.99999e-2, 1.00001e-2, 2e-2] {
            let theta = Vector3::new(0.3, -0.5, 0.8).normalize() * angle;
            let k = skew(&theta);
            let closed = Matrix3::identity()
                + k * (angle.sin() / angle)
                + k * k * ((1.0 - angle.cos()) / (angle * angle));
            assert_relative_eq!(exp(&theta), closed, epsilon = 1e-15);
        }
    }

    #[test]
    fn angle_is_accurate_near_pi_and_zero() {
        let r = exp(&Vector3::new(0.0, 0.0, std::f64::consts::PI - 1e-9));
        assert_relative_eq!(angle(&r), std::f64::consts::PI - 1e-9, epsilon = 1e-8);
        let r = exp(&Vector3::new(1e-10, 0.0, 0.0));
        assert_relative_eq!(angle(&r), 1e-10, epsilon = 1e-15);
        let flip = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
        assert_relative_eq!(angle(&flip), std::f64::consts::PI, epsilon = 1e-12);
        assert_relative_eq!(log(&flip).norm(), std::f64::consts::PI, epsilon = 1e-9);
    }

    #[test]
    fn nearest_rotation_of_the_papers_initial_attitude() {
        // The paper prints a matrix with det 0.976; the math doc gives its polar projection.
        let printed = Matrix3::new(
            -0.25, -0.433, 0.866, 0.533, -0.808, -0.25, 0.808, 0.34, 0.433,
        );
        let r = nearest_rotation(&printed).expect("non-singular");
        let expected = Matrix3::new(
            -0.260629004,
            -0.438002551,
            0.860364044,
            0.513538781,
            -0.817527029,
            -0.260629004,
            0.817527029,
            0.373902825,
            0.438002551,
        );
        assert_relative_eq!(r, expected, epsilon = 1e-8);
        assert!(nearest_rotation(&Matrix3::zeros()).is_none());
    }
}
