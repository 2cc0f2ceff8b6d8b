//! Remark 11's numerics: a bound on the virtual input `|u|` of (13) for bounded σ
//! ([`u_bound`]), the L1 gain of the integrator it needs ([`integrator_l1_gain`]),
//! and the check `u_bound < f_r_min / m̂` that keeps the thrust (16) away from zero
//! ([`check_remark11`]). Plain functions of the gains; the law caches the bound.

use nalgebra::{Matrix2, Matrix3, Matrix6, SMatrix, Vector2};

/// Remark 11 does not hold: `|u|` may reach `f_r_min / m̂`, so `f` could vanish.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
#[error(
    "Remark 11 not satisfied: |u| may reach {u_bound} m/s^2 but must stay below f_r_min / m_hat = \
     {limit} m/s^2 (f_r_min = {f_r_min} N, m_hat = {m_hat} kg); lower k_rho, k_nu or k_pp, use \
     sigma = \"saturating\", or fly a gentler reference"
)]
pub struct Remark11Violation {
    pub u_bound: f64,
    pub limit: f64,
    pub f_r_min: f64,
    pub m_hat: f64,
}

/// Checks Remark 11, `u_bound < f_r_min / m̂`; the caller decides whether to warn or refuse.
pub fn check_remark11(u_bound: f64, f_r_min: f64, m_hat: f64) -> Result<(), Remark11Violation> {
    let limit = f_r_min / m_hat;
    if u_bound < limit {
        Ok(())
    } else {
        Err(Remark11Violation {
            u_bound,
            limit,
            f_r_min,
            m_hat,
        })
    }
}

/// The bound on `|u|` of (13) with a bounded σ (`|σ(x)| < 1`):
/// `γ |K_P| + |K_P| + k_ρ + |K_ν|` with integral action, `k_ρ + |K_ν|` without
/// (spectral norms; `γ` = [`integrator_l1_gain`]). Derivation: math doc, Remark 11.
pub fn u_bound(
    k_pp: &Matrix3<f64>,
    k_pi: &Matrix3<f64>,
    k_rho: f64,
    k_nu: &Matrix3<f64>,
    integral: bool,
) -> f64 {
    let base = k_rho + sym_norm(k_nu);
    if !integral {
        return base;
    }
    let k_pp_norm = sym_norm(k_pp);
    integrator_l1_gain(k_pp, k_pi) * k_pp_norm + k_pp_norm + base
}

/// Spectral norm of a symmetric matrix (its largest |eigenvalue|).
fn sym_norm(m: &Matrix3<f64>) -> f64 {
    m.symmetric_eigenvalues().abs().max()
}

/// `∫_0^∞ |h(t)| dt` of an impulse response sampled by propagating `x' = A x`
/// exactly (`step_half` = `exp(A dt/2)`) and integrating `norm_h(x)` with Simpson's rule.
fn l1_of_impulse_response<S: Copy>(
    x0: S,
    step_half: impl Fn(&S) -> S,
    norm_h: impl Fn(&S) -> f64,
    dt: f64,
    n: usize,
) -> f64 {
    let (mut x, mut h0, mut sum) = (x0, norm_h(&x0), 0.0);
    for _ in 0..n {
        let xm = step_half(&x);
        let x1 = step_half(&xm);
        let (hm, h1) = (norm_h(&xm), norm_h(&x1));
        sum += dt / 6.0 * (h0 + 4.0 * hm + h1);
        x = x1;
        h0 = h1;
    }
    sum
}

/// Largest steps for the impulse-response integral.
const L1_MAX_STEPS: f64 = 2e6;
/// Relative safety margin added to the numerical L1 norm (its error is ~1e-6).
const L1_MARGIN: f64 = 1e-4;

/// Sampling for an impulse response whose poles have moduli up to `fast` and decay rates down to `slow`.
fn l1_sampling(fast: f64, slow: f64) -> Option<(f64, usize)> {
    if !(slow > 0.0 && fast.is_finite()) {
        return None;
    }
    let horizon = 45.0 / slow;
    let dt = (1e-3 / fast).max(horizon / L1_MAX_STEPS);
    Some((dt, (horizon / dt).ceil() as usize))
}

/// `γ = ∫_0^∞ ‖H(t)‖₂ dt`, the L1 norm of the 3×3 impulse response `H(t) = [K_P K_p] e^{At} B`
/// from `w` to `y = K_P P_e + K_p p_e` of `P_e' = p_e, p_e' = −K_P P_e − K_p p_e + w`
/// (the integrator of (13)), so that `|y(t)| ≤ γ sup |w|` from zero initial states.
///
/// With diagonal gains `H = diag(h_i)` and `‖H‖₂ = max_i |h_i|`, propagated per axis
/// (2×2); otherwise the 6×6 system with the spectral norm of `H`. Exact propagation
/// (`exp(A dt/2)`), Simpson's rule on a grid of `1e-3` of the fastest time constant
/// over 45 of the slowest; accurate to ~1e-6, returned with a 1e-4 relative margin.
/// `f64::INFINITY` if the integrator is not exponentially stable.
pub fn integrator_l1_gain(k_pp: &Matrix3<f64>, k_pi: &Matrix3<f64>) -> f64 {
    let diagonal = |m: &Matrix3<f64>| (0..3).all(|i| (0..3).all(|j| i == j || m[(i, j)] == 0.0));
    let rates = |eig: &[nalgebra::Complex<f64>]| {
        let fast = eig.iter().map(|z| z.norm()).fold(0.0, f64::max);
        let slow = eig.iter().map(|z| -z.re).fold(f64::INFINITY, f64::min);
        (fast, slow)
    };
    let gamma = if diagonal(k_pp) && diagonal(k_pi) {
        let axes: [Matrix2<f64>; 3] =
            std::array::from_fn(|i| Matrix2::new(0.0, 1.0, -k_pp[(i, i)], -k_pi[(i, i)]));
        let (mut fast, mut slow) = (0.0_f64, f64::INFINITY);
        for a in &axes {
            let (f, s) = rates(a.complex_eigenvalues().as_slice());
            fast = fast.max(f);
            slow = slow.min(s);
        }
        let Some((dt, n)) = l1_sampling(fast, slow) else {
            return f64::INFINITY;
        };
        let e_half = axes.map(|a| (a * (dt / 2.0)).exp());
        l1_of_impulse_response(
            [Vector2::new(0.0, 1.0); 3],
            |x| std::array::from_fn(|i| e_half[i] * x[i]),
            |x| {
                (0..3)
                    .map(|i| (k_pp[(i, i)] * x[i][0] + k_pi[(i, i)] * x[i][1]).abs())
                    .fold(0.0, f64::max)
            },
            dt,
            n,
        )
    } else {
        let mut a = Matrix6::zeros();
        a.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&Matrix3::identity());
        a.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-k_pp));
        a.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-k_pi));
        let (fast, slow) = rates(a.complex_eigenvalues().as_slice());
        let Some((dt, n)) = l1_sampling(fast, slow) else {
            return f64::INFINITY;
        };
        let e_half = (a * (dt / 2.0)).exp();
        let mut x0 = SMatrix::<f64, 6, 3>::zeros();
        x0.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&Matrix3::identity());
        let norm_h = |x: &SMatrix<f64, 6, 3>| {
            let h = k_pp * x.fixed_view::<3, 3>(0, 0) + k_pi * x.fixed_view::<3, 3>(3, 0);
            (h.transpose() * h)
                .symmetric_eigenvalues()
                .max()
                .max(0.0)
                .sqrt()
        };
        l1_of_impulse_response(x0, |x| e_half * x, norm_h, dt, n)
    };
    gamma * (1.0 + L1_MARGIN)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use se3_core::so3;

    /// Impulse response `h(t) = kP x + kp x'` of `x'' + kp x' + kP x = w` on a grid, by RK4.
    fn impulse_response(kp_big: f64, kp: f64, h: f64, n: usize) -> Vec<f64> {
        let f = |x: Vector2<f64>| Vector2::new(x[1], -kp_big * x[0] - kp * x[1]);
        let mut x = Vector2::new(0.0, 1.0);
        let mut out = Vec::with_capacity(n + 1);
        for _ in 0..=n {
            out.push(kp_big * x[0] + kp * x[1]);
            let k1 = f(x);
            let k2 = f(x + k1 * (h / 2.0));
            let k3 = f(x + k2 * (h / 2.0));
            let k4 = f(x + k3 * h);
            x += (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0);
        }
        out
    }

    #[test]
    fn integrator_l1_gain_is_attained_by_a_bang_bang_input() {
        for (kp_big, kp) in [(0.4, 1.0), (2.0, 0.5), (0.3, 3.0)] {
            let gamma =
                integrator_l1_gain(&(Matrix3::identity() * kp_big), &(Matrix3::identity() * kp));
            // The worst input for y(T) is w(s) = sign h(T − s): then y(T) = ∫ |h| (up to the tail beyond T).
            let (h, horizon) = (1e-3, 80.0);
            let n = (horizon / h) as usize;
            let resp = impulse_response(kp_big, kp, h, n);
            let f = |x: Vector2<f64>, w: f64| Vector2::new(x[1], -kp_big * x[0] - kp * x[1] + w);
            let mut x = Vector2::zeros();
            for i in 0..n {
                // w held over each step at the sign of h at the step's mirrored midpoint.
                let w = 0.5 * (resp[n - i] + resp[n - i - 1]);
                let w = w.signum();
                let k1 = f(x, w);
                let k2 = f(x + k1 * (h / 2.0), w);
                let k3 = f(x + k2 * (h / 2.0), w);
                let k4 = f(x + k3 * h, w);
                x += (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0);
            }
            let y = kp_big * x[0] + kp * x[1];
            eprintln!("K_P = {kp_big}, K_p = {kp}: gamma = {gamma:.6}, bang-bang y(T) = {y:.6}");
            assert!(
                gamma >= y && gamma - y < 1e-3 * gamma,
                "gamma {gamma} vs attained {y}"
            );
            assert!(gamma > 1.0, "the DC gain is 1 and h changes sign");
        }
        // Non-diagonal gains take the spectral-norm path; for rotated isotropic gains it agrees.
        let u = so3::exp(&Vector3::new(0.3, -0.5, 0.9));
        let iso = integrator_l1_gain(&(Matrix3::identity() * 0.4), &Matrix3::identity());
        let rotated = integrator_l1_gain(
            &(u * Matrix3::identity() * 0.4 * u.transpose()),
            &(u * u.transpose()),
        );
        assert!((iso - rotated).abs() < 1e-5 * iso, "{iso} vs {rotated}");
        // Anisotropic diagonal gains: γ = ∫ max_i |h_i|, at least every axis's own L1 norm,
        // and the same through the general path when the gains are expressed in a rotated basis.
        let (kp_big, kp) = (Vector3::new(0.4, 2.0, 0.3), Vector3::new(1.0, 0.5, 3.0));
        let diag = integrator_l1_gain(
            &Matrix3::from_diagonal(&kp_big),
            &Matrix3::from_diagonal(&kp),
        );
        let general = integrator_l1_gain(
            &(u * Matrix3::from_diagonal(&kp_big) * u.transpose()),
            &(u * Matrix3::from_diagonal(&kp) * u.transpose()),
        );
        let per_axis_max = (0..3)
            .map(|i| {
                integrator_l1_gain(
                    &(Matrix3::identity() * kp_big[i]),
                    &(Matrix3::identity() * kp[i]),
                )
            })
            .fold(0.0, f64::max);
        eprintln!(
            "anisotropic: gamma = {diag:.6} (general path {general:.6}), largest single axis {per_axis_max:.6}"
        );
        assert!(
            diag >= per_axis_max && (diag - general).abs() < 1e-5 * diag,
            "{diag} {general} {per_axis_max}"
        );
    }
}
