//! The linear Kalman filter for position, velocity (NED) and accelerometer bias (body FRD).
//!
//! State `x = [ρ, v, b_a]` (9). Between IMU samples `k−1` and `k` (interval `dt`) the
//! inertial acceleration of the plant (6), `v' = g e3 + R f_sp`, is taken from the
//! bias-corrected accelerometer with the trapezoidal rule:
//!
//! ```text
//! a = ½ (R̂_{k−1} (y_{k−1} − b_a) + R̂_k (y_k − b_a)) + g e3 = a_nav − M b_a
//! a_nav = ½ (R̂_{k−1} y_{k−1} + R̂_k y_k) + g e3        M = ½ (R̂_{k−1} + R̂_k)
//! ρ ← ρ + v dt + ½ a dt²        v ← v + a dt        b_a ← b_a (+ random walk)
//! ```
//!
//! which is linear in `x`, so the filter is an exact KF given the attitude (what makes the
//! buffer-and-replay of delayed fixes exact). A position fix measured at `t_m`, matched to the
//! buffered instant `t_i` with `δ = t_m − t_i` (|δ| ≤ one IMU period), is `z = ρ + δ v + n`.
//!
//! Process noise follows PX4's EKF2: the accelerometer noise is a per-sample standard deviation
//! `σ_a` that enters the velocity as `(σ_a dt)²` per step; the bias walks with `σ_b² dt`.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};
use se3_core::STANDARD_GRAVITY;
use se3_core::so3::e3;

/// `[ρ (NED, m), v (NED, m/s), b_a (FRD, m/s²)]`.
pub type StateVector = SVector<f64, 9>;
/// Covariance of [`StateVector`].
pub type Covariance = SMatrix<f64, 9, 9>;
type MeasurementMatrix = SMatrix<f64, 3, 9>;

/// Position of `ρ`, `v`, `b_a` in the state vector.
pub const POS: usize = 0;
pub const VEL: usize = 3;
pub const BIAS: usize = 6;

/// The known input of one prediction step (everything but the state).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInput {
    /// Length of the step, s.
    pub dt: f64,
    /// `a_nav = ½ (R̂_{k−1} y_{k−1} + R̂_k y_k) + g e3`, m/s² (NED).
    pub a_nav: Vector3<f64>,
    /// `M = ½ (R̂_{k−1} + R̂_k)`, maps the body accel bias into NED.
    pub m: Matrix3<f64>,
}

impl StepInput {
    /// The input of the trapezoidal step from `(R̂_{k−1}, y_{k−1})` to `(R̂_k, y_k)`.
    pub fn trapezoid(
        dt: f64,
        r_prev: &Matrix3<f64>,
        accel_prev: &Vector3<f64>,
        r_now: &Matrix3<f64>,
        accel_now: &Vector3<f64>,
    ) -> Self {
        Self {
            dt,
            a_nav: (r_prev * accel_prev + r_now * accel_now) * 0.5 + e3::<f64>() * STANDARD_GRAVITY,
            m: (r_prev + r_now) * 0.5,
        }
    }
}

/// Process-noise levels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProcessNoise {
    /// Per-sample accelerometer noise, m/s².
    pub accel_std_m_s2: f64,
    /// Accelerometer-bias random walk, m/s² per √s.
    pub accel_bias_walk_m_s3: f64,
}

/// `F`: the state transition of one step (see the module doc).
pub fn transition(input: &StepInput) -> Covariance {
    let dt = input.dt;
    let mut f = Covariance::identity();
    f.fixed_view_mut::<3, 3>(POS, VEL)
        .copy_from(&(Matrix3::identity() * dt));
    f.fixed_view_mut::<3, 3>(POS, BIAS)
        .copy_from(&(input.m * (-0.5 * dt * dt)));
    f.fixed_view_mut::<3, 3>(VEL, BIAS)
        .copy_from(&(input.m * (-dt)));
    f
}

/// `Q`: accel noise through `G = [½ dt² I; dt I; 0]`, plus the bias walk.
pub fn process_noise(dt: f64, noise: &ProcessNoise) -> Covariance {
    let qa = noise.accel_std_m_s2 * noise.accel_std_m_s2;
    let qb = noise.accel_bias_walk_m_s3 * noise.accel_bias_walk_m_s3 * dt;
    let (dt2, dt3, dt4) = (dt * dt, dt * dt * dt, dt * dt * dt * dt);
    let i = Matrix3::identity();
    let mut q = Covariance::zeros();
    q.fixed_view_mut::<3, 3>(POS, POS)
        .copy_from(&(i * (qa * dt4 / 4.0)));
    q.fixed_view_mut::<3, 3>(POS, VEL)
        .copy_from(&(i * (qa * dt3 / 2.0)));
    q.fixed_view_mut::<3, 3>(VEL, POS)
        .copy_from(&(i * (qa * dt3 / 2.0)));
    q.fixed_view_mut::<3, 3>(VEL, VEL)
        .copy_from(&(i * (qa * dt2)));
    q.fixed_view_mut::<3, 3>(BIAS, BIAS).copy_from(&(i * qb));
    q
}

/// One prediction: `x ← F x + [½ dt² a_nav; dt a_nav; 0]`, `P ← F P Fᵀ + Q`.
pub fn predict(
    x: &StateVector,
    p: &Covariance,
    input: &StepInput,
    noise: &ProcessNoise,
) -> (StateVector, Covariance) {
    let dt = input.dt;
    let rho = x.fixed_rows::<3>(POS).into_owned();
    let v = x.fixed_rows::<3>(VEL).into_owned();
    let b_a = x.fixed_rows::<3>(BIAS).into_owned();
    let a = input.a_nav - input.m * b_a;
    let mut x_new = *x;
    x_new
        .fixed_rows_mut::<3>(POS)
        .copy_from(&(rho + v * dt + a * (0.5 * dt * dt)));
    x_new.fixed_rows_mut::<3>(VEL).copy_from(&(v + a * dt));
    let mut p_new = propagate_covariance(p, input);
    p_new += process_noise(dt, noise);
    symmetrize(&mut p_new);
    (x_new, p_new)
}

/// `F P Fᵀ` by 3×3 blocks `P_ij` (`F` is the identity but for the three blocks of
/// [`transition`]): with `N_j = M P_2j`, `A = F P` is
/// `A_0j = P_0j + dt P_1j − ½ dt² N_j`, `A_1j = P_1j − dt N_j`, `A_2j = P_2j`; with
/// `K_i = A_i2 Mᵀ`, `A Fᵀ` is `B_i0 = A_i0 + dt A_i1 − ½ dt² K_i`, `B_i1 = A_i1 − dt K_i`,
/// `B_i2 = A_i2`. A sixth of the dense product's multiplications: the replay of delayed
/// fixes runs this about ten times per IMU sample.
pub fn propagate_covariance(p: &Covariance, input: &StepInput) -> Covariance {
    let dt = input.dt;
    let half_dt2 = 0.5 * dt * dt;
    let block =
        |m: &Covariance, i: usize, j: usize| m.fixed_view::<3, 3>(3 * i, 3 * j).into_owned();
    let mut a = *p;
    for j in 0..3 {
        let n = input.m * block(p, BIAS / 3, j);
        let (p0, p1) = (block(p, POS / 3, j), block(p, VEL / 3, j));
        a.fixed_view_mut::<3, 3>(POS, 3 * j)
            .copy_from(&(p0 + p1 * dt - n * half_dt2));
        a.fixed_view_mut::<3, 3>(VEL, 3 * j)
            .copy_from(&(p1 - n * dt));
    }
    let mut b = a;
    let m_t = input.m.transpose();
    for i in 0..3 {
        let k = block(&a, i, BIAS / 3) * m_t;
        let (a0, a1) = (block(&a, i, POS / 3), block(&a, i, VEL / 3));
        b.fixed_view_mut::<3, 3>(3 * i, POS)
            .copy_from(&(a0 + a1 * dt - k * half_dt2));
        b.fixed_view_mut::<3, 3>(3 * i, VEL)
            .copy_from(&(a1 - k * dt));
    }
    b
}

/// `H = [I, δ I, 0]`: a fix `δ` seconds after the state's time sees `ρ + δ v`.
fn measurement_matrix(delta: f64) -> MeasurementMatrix {
    let mut h = MeasurementMatrix::zeros();
    h.fixed_view_mut::<3, 3>(0, POS)
        .copy_from(&Matrix3::identity());
    h.fixed_view_mut::<3, 3>(0, VEL)
        .copy_from(&(Matrix3::identity() * delta));
    h
}

/// Innovation `z − H x` and its covariance `S = H P Hᵀ + σ² I` of a fix.
pub fn innovation(
    x: &StateVector,
    p: &Covariance,
    z: &Vector3<f64>,
    delta: f64,
    noise_std_m: f64,
) -> (Vector3<f64>, Matrix3<f64>) {
    let h = measurement_matrix(delta);
    let nu = z - h * x;
    let s = h * p * h.transpose() + Matrix3::identity() * (noise_std_m * noise_std_m);
    (nu, s)
}

/// Whether any axis of the innovation exceeds `gate` standard deviations (`gate = 0`: never).
pub fn fails_gate(nu: &Vector3<f64>, s: &Matrix3<f64>, gate: f64) -> bool {
    gate > 0.0 && (0..3).any(|k| nu[k].abs() > gate * s[(k, k)].max(0.0).sqrt())
}

/// The KF update with a fix (Joseph form); `None` if `S` is not positive definite.
pub fn update(
    x: &StateVector,
    p: &Covariance,
    z: &Vector3<f64>,
    delta: f64,
    noise_std_m: f64,
) -> Option<(StateVector, Covariance)> {
    let h = measurement_matrix(delta);
    let (nu, s) = innovation(x, p, z, delta, noise_std_m);
    let s_inv = s.cholesky()?.inverse();
    let k = p * h.transpose() * s_inv;
    let x_new = x + k * nu;
    let i_kh = Covariance::identity() - k * h;
    let r = Matrix3::identity() * (noise_std_m * noise_std_m);
    let mut p_new = i_kh * p * i_kh.transpose() + k * r * k.transpose();
    symmetrize(&mut p_new);
    Some((x_new, p_new))
}

/// Resets the position to a fix: `ρ = z − δ v`, position covariance `σ² I`, uncorrelated.
pub fn reset_position(
    x: &StateVector,
    p: &Covariance,
    z: &Vector3<f64>,
    delta: f64,
    noise_std_m: f64,
) -> (StateVector, Covariance) {
    let mut x_new = *x;
    let v = x.fixed_rows::<3>(VEL).into_owned();
    x_new.fixed_rows_mut::<3>(POS).copy_from(&(z - v * delta));
    let mut p_new = *p;
    p_new.fixed_view_mut::<3, 9>(POS, 0).fill(0.0);
    p_new.fixed_view_mut::<9, 3>(0, POS).fill(0.0);
    p_new
        .fixed_view_mut::<3, 3>(POS, POS)
        .copy_from(&(Matrix3::identity() * (noise_std_m * noise_std_m)));
    (x_new, p_new)
}

/// A straight line fitted to innovations `ν_j` at times `t_j` (per NED axis, the same
/// weights): `ν(t) ≈ a + b (t − t_ref)`, with the covariance of `(a, b)` for fixes of
/// standard deviation `σ_eff = max(σ, rms)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineFit {
    /// Offset at `t_ref`, m.
    pub a: Vector3<f64>,
    /// Slope, m/s.
    pub b: Vector3<f64>,
    /// Variance of each axis of `a`, m².
    pub var_a: f64,
    /// Variance of each axis of `b`, (m/s)².
    pub var_b: f64,
    /// Covariance of `a` and `b` on an axis, m²/s.
    pub cov_ab: f64,
    /// RMS residual over the axes and fixes, m (with `m − 2` degrees of freedom per axis).
    pub rms: f64,
}

/// Least-squares line through `(t_j, ν_j)` (the normal equations of `[1, t − t_ref]`);
/// `None` with fewer than three points or when the times do not span an interval.
pub fn fit_line(points: &[(f64, Vector3<f64>)], t_ref: f64, sigma: f64) -> Option<LineFit> {
    let m = points.len();
    if m < 3 {
        return None;
    }
    let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
    let (mut sy, mut suy) = (Vector3::zeros(), Vector3::zeros());
    for (t, nu) in points {
        let u = t - t_ref;
        s0 += 1.0;
        s1 += u;
        s2 += u * u;
        sy += nu;
        suy += nu * u;
    }
    let det = s0 * s2 - s1 * s1;
    if det.is_nan() || det <= 1e-12 * s0 * s2.max(f64::MIN_POSITIVE) {
        return None;
    }
    let a = (sy * s2 - suy * s1) / det;
    let b = (suy * s0 - sy * s1) / det;
    let sse: f64 = points
        .iter()
        .map(|(t, nu)| (nu - a - b * (t - t_ref)).norm_squared())
        .sum();
    let rms = (sse / (3.0 * (m as f64 - 2.0))).sqrt();
    let var = sigma.max(rms).powi(2);
    Some(LineFit {
        a,
        b,
        var_a: var * s2 / det,
        var_b: var * s0 / det,
        cov_ab: -var * s1 / det,
        rms,
    })
}

/// Re-initialises position and velocity: `ρ = rho`, `v = v`, each axis with variances
/// `var_p`, `var_v` and covariance `cov_pv`, uncorrelated with the bias, whose estimate and
/// covariance are kept.
pub fn reinitialize(
    x: &StateVector,
    p: &Covariance,
    rho: &Vector3<f64>,
    v: &Vector3<f64>,
    var_p: f64,
    var_v: f64,
    cov_pv: f64,
) -> (StateVector, Covariance) {
    let mut x_new = *x;
    x_new.fixed_rows_mut::<3>(POS).copy_from(rho);
    x_new.fixed_rows_mut::<3>(VEL).copy_from(v);
    let mut p_new = Covariance::zeros();
    p_new
        .fixed_view_mut::<3, 3>(BIAS, BIAS)
        .copy_from(&p.fixed_view::<3, 3>(BIAS, BIAS));
    let i = Matrix3::identity();
    p_new
        .fixed_view_mut::<3, 3>(POS, POS)
        .copy_from(&(i * var_p));
    p_new
        .fixed_view_mut::<3, 3>(VEL, VEL)
        .copy_from(&(i * var_v));
    p_new
        .fixed_view_mut::<3, 3>(POS, VEL)
        .copy_from(&(i * cov_pv));
    p_new
        .fixed_view_mut::<3, 3>(VEL, POS)
        .copy_from(&(i * cov_pv));
    (x_new, p_new)
}

/// `P ← (P + Pᵀ) / 2`, in place.
fn symmetrize(p: &mut Covariance) {
    for i in 0..9 {
        for j in i + 1..9 {
            let v = (p[(i, j)] + p[(j, i)]) * 0.5;
            (p[(i, j)], p[(j, i)]) = (v, v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use se3_core::so3;

    const NOISE: ProcessNoise = ProcessNoise {
        accel_std_m_s2: 0.1,
        accel_bias_walk_m_s3: 1e-3,
    };

    #[test]
    fn prediction_integrates_constant_acceleration_exactly() {
        let r = so3::exp(&Vector3::new(0.3, -0.1, 0.7));
        let a_true = Vector3::new(0.4, -0.3, 0.2);
        let b_a = Vector3::new(0.05, 0.02, -0.03);
        // Accelerometer reads y = Rᵀ (a − g e3) + b_a.
        let y = r.transpose() * (a_true - e3::<f64>() * STANDARD_GRAVITY) + b_a;
        let input = StepInput::trapezoid(0.01, &r, &y, &r, &y);
        let mut x = StateVector::zeros();
        x.fixed_rows_mut::<3>(VEL)
            .copy_from(&Vector3::new(1.0, 0.0, -0.5));
        x.fixed_rows_mut::<3>(BIAS).copy_from(&b_a);
        let mut p = Covariance::identity();
        for _ in 0..100 {
            (x, p) = predict(&x, &p, &input, &NOISE);
        }
        let t = 1.0;
        let rho = Vector3::new(1.0, 0.0, -0.5) * t + a_true * (0.5 * t * t);
        assert_relative_eq!(x.fixed_rows::<3>(POS).into_owned(), rho, epsilon = 1e-12);
        assert_relative_eq!(
            x.fixed_rows::<3>(VEL).into_owned(),
            Vector3::new(1.0, 0.0, -0.5) + a_true * t,
            epsilon = 1e-12
        );
        assert!(p[(0, 0)] > 1.0, "uncertainty grows");
    }

    /// A step of length `dt` whose attitude turns (every block of `F` non-zero).
    fn turning_step(dt: f64) -> StepInput {
        let r = so3::exp(&Vector3::new(0.3, -0.1, 0.7));
        StepInput::trapezoid(
            dt,
            &r,
            &Vector3::new(0.1, 0.2, -9.0),
            &r.transpose(),
            &Vector3::new(0.0, 0.3, -9.5),
        )
    }

    #[test]
    fn the_transition_matrix_is_the_jacobian_of_the_prediction() {
        let input = turning_step(0.02);
        let x0 = StateVector::from_fn(|i, _| 0.1 * i as f64 - 0.3);
        let p0 = Covariance::identity();
        let f = transition(&input);
        let (fx0, _) = predict(&x0, &p0, &input, &NOISE);
        for j in 0..9 {
            let mut dx = StateVector::zeros();
            dx[j] = 1.0;
            let (fx, _) = predict(&(x0 + dx), &p0, &input, &NOISE);
            assert_relative_eq!(fx - fx0, f.column(j).into_owned(), epsilon = 1e-12);
        }
    }

    #[test]
    fn the_block_propagation_equals_the_dense_product() {
        let input = turning_step(0.002);
        // A full, symmetric, positive definite P with every block non-zero.
        let l = Covariance::from_fn(|i, j| ((i * 7 + j * 3) % 5) as f64 * 0.3 - 0.5);
        let p = l * l.transpose() + Covariance::identity();
        let f = transition(&input);
        let dense = f * p * f.transpose();
        let blocks = propagate_covariance(&p, &input);
        assert_relative_eq!(blocks, dense, epsilon = 1e-12, max_relative = 1e-12);
    }

    #[test]
    fn an_update_pulls_the_position_to_the_fix_by_the_kalman_gain() {
        let x = StateVector::zeros();
        let p = Covariance::identity() * 0.01; // 10 cm std
        let z = Vector3::new(0.1, -0.2, 0.3);
        let (x1, p1) = update(&x, &p, &z, 0.0, 0.1).expect("positive definite");
        // Equal prior and measurement variance: halfway.
        assert_relative_eq!(
            x1.fixed_rows::<3>(POS).into_owned(),
            z * 0.5,
            epsilon = 1e-12
        );
        assert_relative_eq!(p1[(0, 0)], 0.005, epsilon = 1e-12);
        assert_relative_eq!(
            x1.fixed_rows::<3>(VEL).into_owned(),
            Vector3::zeros(),
            epsilon = 1e-15
        );
        let (nu, s) = innovation(&x, &p, &z, 0.0, 0.1);
        assert!(!fails_gate(&nu, &s, 5.0));
        assert!(fails_gate(&(nu * 20.0), &s, 5.0));
        assert!(!fails_gate(&(nu * 20.0), &s, 0.0));
    }

    #[test]
    fn the_line_fit_recovers_offset_and_slope_with_the_textbook_variances() {
        let (a, b) = (Vector3::new(0.3, -1.0, 2.0), Vector3::new(3.0, 0.5, -80.0));
        let t_ref = 1.0;
        let points: Vec<(f64, Vector3<f64>)> = (0..10)
            .map(|j| {
                let t = t_ref - 0.01 * j as f64;
                (t, a + b * (t - t_ref))
            })
            .collect();
        let fit = fit_line(&points, t_ref, 0.01).expect("ten points");
        assert_relative_eq!(fit.a, a, epsilon = 1e-9);
        assert_relative_eq!(fit.b, b, epsilon = 1e-7);
        assert!(fit.rms < 1e-9);
        // Ten equally spaced points T = 0.01 s apart: var(b) = σ² / (T² Σ (j − j̄)²) = σ² / (T² · 82.5).
        assert_relative_eq!(fit.var_b, 1e-4 / (1e-4 * 82.5), epsilon = 1e-9);
        // At the newest point, var(a) = σ² (1/m + j̄² / Σ (j − j̄)²) = σ² (0.1 + 20.25 / 82.5).
        assert_relative_eq!(fit.var_a, 1e-4 * (0.1 + 20.25 / 82.5), epsilon = 1e-12);
        assert!(fit.cov_ab > 0.0, "the older points lie before t_ref");
        // Residuals raise the variance: σ_eff = max(σ, rms).
        let noisy: Vec<(f64, Vector3<f64>)> = points
            .iter()
            .enumerate()
            .map(|(j, (t, nu))| {
                (
                    *t,
                    nu + Vector3::repeat(if j % 2 == 0 { 0.1 } else { -0.1 }),
                )
            })
            .collect();
        let clean = fit_line(&points, t_ref, 0.01).expect("ten points");
        let fit = fit_line(&noisy, t_ref, 0.01).expect("ten points");
        assert!(fit.rms > 0.09, "{fit:?}");
        assert_relative_eq!(
            fit.var_b / clean.var_b,
            (fit.rms / 0.01).powi(2),
            epsilon = 1e-9
        );
        assert!(fit_line(&points[..2], t_ref, 0.01).is_none());
        let same_time = vec![(t_ref, a); 4];
        assert!(fit_line(&same_time, t_ref, 0.01).is_none());
    }

    #[test]
    fn reinitialize_sets_position_velocity_and_keeps_the_bias() {
        let mut x = StateVector::from_fn(|i, _| i as f64);
        x[BIAS] = 0.05;
        let p = Covariance::identity() * 7.0;
        let (xr, pr) = reinitialize(
            &x,
            &p,
            &Vector3::new(1.0, 2.0, 3.0),
            &Vector3::new(-1.0, 0.0, 1.0),
            1e-4,
            0.01,
            1e-5,
        );
        assert_eq!(
            xr.fixed_rows::<3>(POS).into_owned(),
            Vector3::new(1.0, 2.0, 3.0)
        );
        assert_eq!(
            xr.fixed_rows::<3>(VEL).into_owned(),
            Vector3::new(-1.0, 0.0, 1.0)
        );
        assert_eq!(xr.fixed_rows::<3>(BIAS), x.fixed_rows::<3>(BIAS));
        assert_eq!(
            (pr[(0, 0)], pr[(4, 4)], pr[(2, 5)], pr[(5, 2)]),
            (1e-4, 0.01, 1e-5, 1e-5)
        );
        assert_eq!(
            (pr[(0, 4)], pr[(6, 6)], pr[(0, 6)], pr[(3, 7)]),
            (0.0, 7.0, 0.0, 0.0)
        );
    }

    #[test]
    fn a_fix_later_than_the_state_also_informs_the_velocity() {
        let x = StateVector::zeros();
        let p = Covariance::identity();
        let (x1, _) =
            update(&x, &p, &Vector3::new(0.0, 0.0, 0.002), 0.002, 0.01).expect("positive definite");
        assert!(x1[VEL + 2] > 0.0 && x1[POS + 2] > 0.0);
        let (xr, pr) = reset_position(&x1, &p, &Vector3::new(1.0, 2.0, 3.0), 0.0, 0.01);
        assert_eq!(
            xr.fixed_rows::<3>(POS).into_owned(),
            Vector3::new(1.0, 2.0, 3.0)
        );
        assert_eq!(pr[(0, 0)], 1e-4);
        assert_eq!(pr[(0, 3)], 0.0);
    }
}
