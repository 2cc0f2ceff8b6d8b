//! The reference (7) from a flat output, with exact time derivatives.
//!
//! ```text
//! T_r = m̂ (g e3 − ρ_r'')     f_r = |T_r|     b = T_r / f_r     R_r = Rmin(b) Rz(ψ_r)
//! ν_r = R_rᵀ ρ_r'             ω_r = vee(R_rᵀ R_r')             τ_r = J ω_r' − S(J ω_r) ω_r
//! ```
//!
//! The map is written once, generic over the scalar, and evaluated on
//! second-order dual numbers in time ([`num_dual::Dual2_64`]): seeding
//! `ρ_r'' → (ρ_r'', ρ_r''', ρ_r'''')`, `ρ_r' → (ρ_r', ρ_r'', ρ_r''')` and
//! `ψ_r → (ψ_r, ψ_r', ψ_r'')` returns `R_r, R_r', R_r''`, `f_r, f_r', f_r''` and
//! `ν_r, ν_r', ν_r''` exactly (to round-off), so `ω_r = vee(R_rᵀ R_r')`,
//! `ω_r' = vee(R_rᵀ R_r'')` (the symmetric part `R_r'ᵀ R_r'` drops out). No
//! finite differences anywhere.

use nalgebra::{Matrix3, RealField, Vector3};
use num_dual::Dual2_64;
use se3_core::so3::{e3, rmin, rot_z, skew, vee};

use crate::flat_output::{FlatOutput, Trajectory};

/// Smallest admissible `1 + b3` of the reference thrust direction (`Rmin` is singular at `b = -e3`).
pub const B3_MARGIN: f64 = 1e-9;

/// Why a reference cannot be flown.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum FlatnessError {
    #[error(
        "reference infeasible at t = {t} s: thrust f_r = {f_r} N (the reference asks for an \
         acceleration of g or more downwards; slow it down)"
    )]
    NonPositiveThrust { t: f64, f_r: f64 },
    #[error(
        "reference infeasible at t = {t} s: thrust f_r = {f_r} N points down (b3 = {b3}); \
         Rmin is singular upside down"
    )]
    UpsideDown { t: f64, f_r: f64, b3: f64 },
    #[error("reference not finite at t = {t} s (check the trajectory parameters)")]
    NotFinite { t: f64 },
    #[error(
        "reference thrust f_r = {f_r} N at t = {t} s is below the floor of {floor} N \
         (slow the trajectory down or reduce its vertical accelerations)"
    )]
    BelowFloor { t: f64, f_r: f64, floor: f64 },
    #[error(
        "feasibility check needs finite t0 <= t1 and dt > 0, got t0 = {t0}, t1 = {t1}, dt = {dt}"
    )]
    BadSampling { t0: f64, t1: f64, dt: f64 },
}

/// The full reference at time `t`: the flat output it came from and
/// everything of (7) with the derivatives the controller needs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReferenceSample {
    /// Time, s.
    pub t: f64,
    /// `ρ_r` and its first four derivatives (NED, m/sᵏ).
    pub rho_r: [Vector3<f64>; 5],
    /// `ψ_r, ψ_r', ψ_r''`.
    pub psi_r: [f64; 3],
    /// `R_r = Rmin(b) Rz(ψ_r)`, reference body to inertial.
    pub r_r: Matrix3<f64>,
    /// `ν_r = R_rᵀ ρ_r'` and its first two derivatives (reference body frame).
    pub nu_r: Vector3<f64>,
    pub nu_r_dot: Vector3<f64>,
    pub nu_r_ddot: Vector3<f64>,
    /// `ω_r = vee(R_rᵀ R_r')` and `ω_r'`, rad/s, rad/s².
    pub omega_r: Vector3<f64>,
    pub omega_r_dot: Vector3<f64>,
    /// `f_r = m̂ |g e3 − ρ_r''|` and its first two derivatives, N, N/s, N/s².
    pub f_r: f64,
    pub f_r_dot: f64,
    pub f_r_ddot: f64,
    /// `τ_r = J ω_r' − S(J ω_r) ω_r`, N m.
    pub tau_r: Vector3<f64>,
}

impl ReferenceSample {
    /// The same reference seen from an inertial frame rotated by `q` about
    /// gravity (`q = Rz(α)`): `ρ_r⁽ᵏ⁾ → q ρ_r⁽ᵏ⁾`, `R_r → q R_r`, `ψ_r → ψ_r + α`
    /// with `α = atan2(q21, q11)`; every body-frame quantity (`ν_r`, `ω_r`, `f_r`,
    /// `τ_r` and derivatives) is unchanged.
    pub fn rotated(&self, q: &Matrix3<f64>) -> Self {
        let alpha = q[(1, 0)].atan2(q[(0, 0)]);
        let mut out = *self;
        for r in out.rho_r.iter_mut() {
            *r = q * *r;
        }
        out.r_r = q * self.r_r;
        out.psi_r[0] += alpha;
        out
    }

    /// `R_r' = R_r S(ω_r)`.
    pub fn r_r_dot(&self) -> Matrix3<f64> {
        self.r_r * skew(&self.omega_r)
    }

    /// `R_r'' = R_r (S(ω_r)² + S(ω_r'))`.
    pub fn r_r_ddot(&self) -> Matrix3<f64> {
        let s = skew(&self.omega_r);
        self.r_r * (s * s + skew(&self.omega_r_dot))
    }

    /// Every field is finite.
    pub fn is_finite(&self) -> bool {
        let vectors = self.rho_r.iter().chain([
            &self.nu_r,
            &self.nu_r_dot,
            &self.nu_r_ddot,
            &self.omega_r,
            &self.omega_r_dot,
            &self.tau_r,
        ]);
        self.t.is_finite()
            && vectors.flat_map(|v| v.iter()).all(|x| x.is_finite())
            && self.r_r.iter().all(|x| x.is_finite())
            && self.psi_r.iter().all(|x| x.is_finite())
            && [self.f_r, self.f_r_dot, self.f_r_ddot]
                .iter()
                .all(|x| x.is_finite())
    }
}

/// Reference thrust vector `T_r = m̂ (g e3 − ρ_r'')`, (7).
pub fn t_r<T: RealField + Copy>(rho_r_ddot: &Vector3<T>, m_hat: T, g: T) -> Vector3<T> {
    (e3::<T>() * g - rho_r_ddot) * m_hat
}

/// Reference attitude `R_r = Rmin(b) Rz(ψ_r)` with `b = T_r / |T_r|`, (7).
pub fn r_r<T: RealField + Copy>(b: &Vector3<T>, psi_r: T) -> Matrix3<T> {
    rmin(b) * rot_z(psi_r)
}

/// `Dual2` jet `(x, x', x'')` of a vector.
fn jet2(x: &Vector3<f64>, x1: &Vector3<f64>, x2: &Vector3<f64>) -> Vector3<Dual2_64> {
    Vector3::from_fn(|i, _| Dual2_64::new(x[i], x1[i], x2[i]))
}

/// The reference (7) at time `t` from the flat output, for the nominal mass
/// `m_hat` (kg), inertia `j` (kg m²) and gravity `g` (m/s²).
///
/// Fails when `f_r` is not positive or the thrust direction is (within
/// [`B3_MARGIN`]) straight down, where `Rmin` is singular.
pub fn reference_sample(
    flat: &FlatOutput,
    t: f64,
    m_hat: f64,
    j: &Matrix3<f64>,
    g: f64,
) -> Result<ReferenceSample, FlatnessError> {
    let rho = &flat.rho;
    let t_r0 = t_r(&rho[2], m_hat, g);
    let f_r0 = t_r0.norm();
    if !f_r0.is_finite() || !flat.psi.iter().all(|x| x.is_finite()) {
        return Err(FlatnessError::NotFinite { t });
    }
    if f_r0 <= 0.0 {
        return Err(FlatnessError::NonPositiveThrust { t, f_r: f_r0 });
    }
    let b3 = t_r0.z / f_r0;
    if b3 <= -1.0 + B3_MARGIN {
        return Err(FlatnessError::UpsideDown { t, f_r: f_r0, b3 });
    }
    // Second-order jets in time of the flat output, (7).
    let (m, gg) = (Dual2_64::from_re(m_hat), Dual2_64::from_re(g));
    let acc = jet2(&rho[2], &rho[3], &rho[4]);
    let vel = jet2(&rho[1], &rho[2], &rho[3]);
    let psi = Dual2_64::new(flat.psi[0], flat.psi[1], flat.psi[2]);
    let thrust = t_r(&acc, m, gg);
    let f_r = thrust.norm();
    let b = thrust / f_r;
    let rot = r_r(&b, psi);
    let nu = rot.transpose() * vel;
    let r0 = rot.map(|x| x.re);
    let (r1, r2) = (rot.map(|x| x.v1), rot.map(|x| x.v2));
    let omega_r = vee(&(r0.transpose() * r1));
    let omega_r_dot = vee(&(r0.transpose() * r2));
    let tau_r = j * omega_r_dot - skew(&(j * omega_r)) * omega_r;
    let sample = ReferenceSample {
        t,
        rho_r: flat.rho,
        psi_r: flat.psi,
        r_r: r0,
        nu_r: nu.map(|x| x.re),
        nu_r_dot: nu.map(|x| x.v1),
        nu_r_ddot: nu.map(|x| x.v2),
        omega_r,
        omega_r_dot,
        f_r: f_r.re,
        f_r_dot: f_r.v1,
        f_r_ddot: f_r.v2,
        tau_r,
    };
    if sample.is_finite() {
        Ok(sample)
    } else {
        Err(FlatnessError::NotFinite { t })
    }
}

/// Range of the reference thrust over a run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Feasibility {
    /// Smallest `f_r` sampled, N.
    pub f_r_min: f64,
    /// Largest `f_r` sampled, N.
    pub f_r_max: f64,
    /// When the minimum occurs, s.
    pub t_at_min: f64,
}

/// Samples `traj` on `t0, t0 + dt, …, t1` (t1 included) and refuses it when
/// the reference (7) fails anywhere or `f_r` drops below `f_r_floor` (N).
#[allow(clippy::too_many_arguments)] // the brief fixes this signature
pub fn check_feasibility(
    traj: &dyn Trajectory,
    t0: f64,
    t1: f64,
    dt: f64,
    m_hat: f64,
    j: &Matrix3<f64>,
    g: f64,
    f_r_floor: f64,
) -> Result<Feasibility, FlatnessError> {
    if !(t0.is_finite() && t1.is_finite() && t1 >= t0 && dt.is_finite() && dt > 0.0) {
        return Err(FlatnessError::BadSampling { t0, t1, dt });
    }
    let n = ((t1 - t0) / dt).ceil() as u64;
    let mut out = Feasibility {
        f_r_min: f64::INFINITY,
        f_r_max: f64::NEG_INFINITY,
        t_at_min: t0,
    };
    for k in 0..=n {
        let t = (t0 + k as f64 * dt).min(t1);
        let s = reference_sample(&traj.flat_output(t), t, m_hat, j, g)?;
        if s.f_r < f_r_floor {
            return Err(FlatnessError::BelowFloor {
                t,
                f_r: s.f_r,
                floor: f_r_floor,
            });
        }
        if s.f_r < out.f_r_min {
            out.f_r_min = s.f_r;
            out.t_at_min = t;
        }
        out.f_r_max = out.f_r_max.max(s.f_r);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::{Circle, Heading, Hover, PaperTrajectory};
    use se3_core::so3;

    const M_HAT: f64 = 0.48;
    const G: f64 = 9.81;

    fn j() -> Matrix3<f64> {
        Matrix3::from_diagonal(&Vector3::new(0.0022, 0.0025, 0.0045))
    }

    fn sample(traj: &dyn Trajectory, t: f64) -> ReferenceSample {
        reference_sample(&traj.flat_output(t), t, M_HAT, &j(), G).expect("feasible")
    }

    fn rel(err: f64, scale: f64) -> f64 {
        err / scale.max(1e-2)
    }

    /// Checks every derived quantity of (7) against central differences of the one it is the derivative of.
    fn check_against_finite_differences(traj: &dyn Trajectory) {
        let h = 1e-5;
        let tol = 1e-7;
        for &t in &[0.0, 0.4, 1.3, 2.9, 5.5] {
            let (p, m, c) = (sample(traj, t + h), sample(traj, t - h), sample(traj, t));
            let d = |a: f64, b: f64| (a - b) / (2.0 * h);
            // R_r is a rotation taking e3 to the thrust direction, with heading ψ_r.
            assert!(so3::is_rotation(&c.r_r, 1e-12));
            let t_r = t_r(&c.rho_r[2], M_HAT, G);
            assert!((c.r_r * e3::<f64>() - t_r / t_r.norm()).norm() < 1e-12);
            assert!((c.f_r - t_r.norm()).abs() < 1e-12);
            assert!((c.nu_r - c.r_r.transpose() * c.rho_r[1]).norm() < 1e-12);
            // ω_r from R_r.
            let r_dot = (p.r_r - m.r_r) / (2.0 * h);
            let omega_fd = so3::vee(&(c.r_r.transpose() * r_dot));
            let e = rel((omega_fd - c.omega_r).norm(), c.omega_r.norm());
            assert!(e < tol, "{traj:?} t={t}: omega_r rel err {e}");
            assert!((r_dot - c.r_r_dot()).norm() < 1e-8 * (1.0 + r_dot.norm()));
            let r_ddot = (p.r_r - 2.0 * c.r_r + m.r_r) / (h * h);
            assert!(
                (r_ddot - c.r_r_ddot()).norm() < 1e-4 * (1.0 + r_ddot.norm()),
                "R_r''"
            );
            // ω_r', ν_r', ν_r'', f_r', f_r''.
            let pairs = [
                (
                    "omega_r_dot",
                    (p.omega_r - m.omega_r) / (2.0 * h),
                    c.omega_r_dot,
                ),
                ("nu_r_dot", (p.nu_r - m.nu_r) / (2.0 * h), c.nu_r_dot),
                (
                    "nu_r_ddot",
                    (p.nu_r_dot - m.nu_r_dot) / (2.0 * h),
                    c.nu_r_ddot,
                ),
            ];
            for (name, fd, exact) in pairs {
                let e = rel((fd - exact).norm(), exact.norm());
                assert!(
                    e < tol,
                    "{traj:?} t={t}: {name} rel err {e} (fd {fd:?}, exact {exact:?})"
                );
            }
            let e = rel((d(p.f_r, m.f_r) - c.f_r_dot).abs(), c.f_r_dot.abs());
            assert!(e < tol, "{traj:?} t={t}: f_r_dot rel err {e}");
            let e = rel(
                (d(p.f_r_dot, m.f_r_dot) - c.f_r_ddot).abs(),
                c.f_r_ddot.abs(),
            );
            assert!(e < tol, "{traj:?} t={t}: f_r_ddot rel err {e}");
            // τ_r = J ω_r' − S(J ω_r) ω_r with ω_r' from differences.
            let omega_dot_fd = (p.omega_r - m.omega_r) / (2.0 * h);
            let tau_fd = j() * omega_dot_fd - skew(&(j() * c.omega_r)) * c.omega_r;
            let e = rel((tau_fd - c.tau_r).norm(), c.tau_r.norm());
            assert!(e < tol, "{traj:?} t={t}: tau_r rel err {e}");
        }
    }

    #[test]
    fn reference_derivatives_match_finite_differences_along_the_paper_trajectory() {
        check_against_finite_differences(&PaperTrajectory);
    }

    #[test]
    fn reference_derivatives_match_finite_differences_along_a_circle_with_tangent_heading() {
        let c = Circle {
            center: Vector3::new(0.0, 0.0, -2.0),
            radius_m: 1.5,
            period_s: 4.0,
            heading: Heading::Tangent,
        };
        check_against_finite_differences(&c);
        // With the tangent heading the reference body x axis points along the velocity.
        let s = sample(&c, 0.9);
        let x_body = s.r_r.column(0).into_owned();
        let v = s.rho_r[1];
        assert!(x_body.cross(&v).z.abs() < 1e-9 * v.norm() && x_body.dot(&v) > 0.0);
    }

    #[test]
    fn hover_reference_is_level_with_weight_thrust() {
        let s = sample(
            &Hover {
                position: Vector3::new(1.0, 2.0, -3.0),
            },
            3.0,
        );
        assert!((s.r_r - Matrix3::identity()).norm() < 1e-15);
        assert!((s.f_r - M_HAT * G).abs() < 1e-12);
        assert!(s.omega_r.norm() + s.omega_r_dot.norm() + s.tau_r.norm() + s.nu_r.norm() < 1e-15);
    }

    #[test]
    fn rotated_sample_is_the_reference_of_the_rotated_heading() {
        // With a heading, regenerating the reference from the rotated flat output and
        // ψ_r + α gives exactly Q R_r (the math doc's remark), and body quantities are unchanged.
        let alpha = 0.7;
        let q = so3::rot_z(alpha);
        let s = sample(&PaperTrajectory, 1.3);
        let rot = s.rotated(&q);
        let mut flat = PaperTrajectory.flat_output(1.3);
        for r in flat.rho.iter_mut() {
            *r = q * *r;
        }
        flat.psi[0] += alpha;
        let regen = reference_sample(&flat, 1.3, M_HAT, &j(), G).expect("feasible");
        assert!((regen.r_r - rot.r_r).norm() < 1e-12);
        assert!((regen.omega_r - rot.omega_r).norm() < 1e-12);
        assert!((regen.nu_r_ddot - rot.nu_r_ddot).norm() < 1e-12);
        assert!((regen.tau_r - rot.tau_r).norm() < 1e-12);
        assert!((rot.psi_r[0] - alpha).abs() < 1e-15);
    }

    #[test]
    fn infeasible_references_are_refused_with_time_and_thrust() {
        // Free fall: ρ_r'' = g e3 gives f_r = 0.
        let mut flat = Hover {
            position: Vector3::zeros(),
        }
        .flat_output(0.0);
        flat.rho[2] = Vector3::new(0.0, 0.0, G);
        let err = reference_sample(&flat, 2.5, M_HAT, &j(), G).expect_err("free fall refused");
        assert!(
            err.to_string()
                .starts_with("reference infeasible at t = 2.5 s: thrust f_r = 0 N"),
            "{err}"
        );
        // Accelerating down faster than g: thrust would point down.
        flat.rho[2] = Vector3::new(0.0, 0.0, 2.0 * G);
        let err = reference_sample(&flat, 1.0, M_HAT, &j(), G).expect_err("upside down refused");
        assert!(matches!(err, FlatnessError::UpsideDown { .. }), "{err}");
    }

    #[test]
    fn feasibility_of_the_paper_trajectory_gives_its_thrust_range() {
        let f = check_feasibility(&PaperTrajectory, 0.0, 30.0, 1e-3, M_HAT, &j(), G, 0.5)
            .expect("feasible");
        // f_r = m̂ sqrt(1 + (g + sin t)²): extremes at sin t = ∓1.
        assert!(
            (f.f_r_min - M_HAT * (1.0 + (G - 1.0).powi(2)).sqrt()).abs() < 1e-6,
            "{f:?}"
        );
        assert!(
            (f.f_r_max - M_HAT * (1.0 + (G + 1.0).powi(2)).sqrt()).abs() < 1e-6,
            "{f:?}"
        );
        assert!(
            ((f.t_at_min - 1.5 * std::f64::consts::PI) % (2.0 * std::f64::consts::PI)).abs() < 2e-3
        );
        let err = check_feasibility(&PaperTrajectory, 0.0, 30.0, 1e-2, M_HAT, &j(), G, 4.5)
            .expect_err("floor");
        assert!(
            err.to_string().contains("below the floor of 4.5 N"),
            "{err}"
        );
        assert!(check_feasibility(&PaperTrajectory, 0.0, 1.0, 0.0, M_HAT, &j(), G, 0.5).is_err());
    }
}
