//! The geometric tracking controller of Lee, Leok and McClamroch ("Geometric
//! tracking control of a quadrotor UAV on SE(3)", CDC 2010), the baseline.
//!
//! Lee et al. already use this workspace's convention: inertial `e3` points
//! down, `m v' = m g e3 − f R e3` (thrust along body `−b3`), so the law carries
//! over unchanged; only the gains become matrices (allowed anisotropic: that is
//! what the frame-invariance test contrasts with the paper's law).
//!
//! ```text
//! e_x = ρ − ρ_r          e_v = v − ρ_r'          (inertial frame)
//! A   = −k_x e_x − k_v e_v − m̂ g e3 + m̂ ρ_r''     (the commanded force, −f b3d)
//! b3d = −A / |A|          f = −Aᵀ R e3            (clamped at 0)
//! b1c = R_r e1 (the reference heading),  b2d = b3d × b1c / |b3d × b1c|,  R_d = [b2d × b3d, b2d, b3d]
//! e_R = ½ vee(R_dᵀ R − Rᵀ R_d)    e_Ω = Ω − Rᵀ R_d Ω_d
//! τ   = −k_R e_R − k_Ω e_Ω + Ω × J Ω − J (S(Ω) Rᵀ R_d Ω_d − Rᵀ R_d Ω_d')
//! ```
//!
//! `Ω_d, Ω_d'` are the reference's `ω_r, ω_r'` (from the flat trajectory), as Lee
//! et al. do for the commanded attitude along a flat trajectory: on the
//! trajectory `A = −T_r`, so `b3d = R_r e3`, `b2d = R_r e2` and `R_d = R_r`
//! exactly, and these are then the exact desired rates. Off the trajectory the
//! true derivatives of `R_d` differ (the paper's law computes them exactly;
//! this baseline deliberately does not).

use nalgebra::Matrix3;
use se3_core::so3::{e3, skew, vee};
use se3_core::{RigidBodyState, Wrench};

use crate::flatness::ReferenceSample;
use crate::law::{ControlOutput, Diagnostics, TrackingController, invalid_input_output};
use crate::lefeber::{nu_e, rho_e};
use crate::validate::{ConfigError, validate_positive, validate_spd};

/// Gains of the Lee law: `k_x` (N/m), `k_v` (N s/m), `k_r` (N m), `k_omega` (N m s),
/// symmetric positive definite.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LeeGains {
    pub k_x: Matrix3<f64>,
    pub k_v: Matrix3<f64>,
    pub k_r: Matrix3<f64>,
    pub k_omega: Matrix3<f64>,
}

impl LeeGains {
    /// Gains whose linearisation matches the paper's law: position stiffness
    /// `k_x = m̂ (K_P + k_ρ) = 3 m̂`, damping `k_v = m̂ K_ν = 2 m̂`, attitude
    /// `k_R = 140 J` (≈ `K_R (k_i + k_j)`, `K_R = 70 J`) and `k_Ω = 30 J` (= `K_ω`).
    pub fn matched(m_hat: f64, j: &Matrix3<f64>) -> Self {
        Self {
            k_x: Matrix3::identity() * (3.0 * m_hat),
            k_v: Matrix3::identity() * (2.0 * m_hat),
            k_r: j * 140.0,
            k_omega: j * 30.0,
        }
    }
}

/// `|A|` below this fraction of `m̂ g` leaves `b3d` undefined.
const FORCE_FLOOR_FRACTION: f64 = 1e-6;

/// The Lee et al. law (stateless).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LeeController {
    gains: LeeGains,
    m_hat: f64,
    j_hat: Matrix3<f64>,
    g: f64,
}

impl LeeController {
    /// Validates the gains (symmetric positive definite), `m_hat > 0` (kg), `j_hat` (kg m²), `g > 0`.
    pub fn new(
        gains: LeeGains,
        m_hat: f64,
        j_hat: Matrix3<f64>,
        g: f64,
    ) -> Result<Self, ConfigError> {
        validate_positive("controller.mass_kg", m_hat)?;
        validate_positive("controller.gravity_m_s2", g)?;
        validate_spd("controller.inertia_kg_m2", &j_hat)?;
        validate_spd("controller.lee.k_x", &gains.k_x)?;
        validate_spd("controller.lee.k_v", &gains.k_v)?;
        validate_spd("controller.lee.k_r", &gains.k_r)?;
        validate_spd("controller.lee.k_omega", &gains.k_omega)?;
        Ok(Self {
            gains,
            m_hat,
            j_hat,
            g,
        })
    }

    pub fn gains(&self) -> &LeeGains {
        &self.gains
    }

    /// The output for `state` and `reference` (the law has no state).
    pub fn evaluate(&self, state: &RigidBodyState, reference: &ReferenceSample) -> ControlOutput {
        if !(state.is_finite() && reference.is_finite()) {
            return invalid_input_output(reference, self.m_hat, self.g);
        }
        let (m, g, j) = (self.m_hat, self.g, &self.j_hat);
        let e3 = e3::<f64>();
        let (r, omega) = (&state.r, &state.omega);
        let v = r * state.nu;
        let r_r = &reference.r_r;
        let e_x = state.rho - reference.rho_r[0];
        let e_v = v - reference.rho_r[1];
        let force =
            -self.gains.k_x * e_x - self.gains.k_v * e_v - e3 * (m * g) + reference.rho_r[2] * m;
        let mut diag = Diagnostics {
            rho_e: rho_e(r_r, &reference.rho_r[0], &state.rho),
            nu_e: nu_e(r_r, &reference.nu_r, &v),
            u: (r_r.tr_mul(&(-force)) - e3 * reference.f_r) / m,
            ..Diagnostics::default()
        };
        let n = force.norm();
        if n.is_nan() || n <= FORCE_FLOOR_FRACTION * m * g {
            diag.thrust_floor_hit = true;
            let tau = -self.gains.k_omega * omega + omega.cross(&(j * omega));
            return ControlOutput {
                wrench: Wrench { f: 0.0, tau },
                diag,
            };
        }
        let b3d = -force / n;
        let mut f = -force.dot(&(r * e3));
        if f < 0.0 {
            f = 0.0;
            diag.thrust_floor_hit = true;
        }
        let b1c = r_r.column(0).into_owned();
        let b2 = b3d.cross(&b1c);
        let b2d = if b2.norm() > 1e-6 {
            b2.normalize()
        } else {
            // The heading axis is parallel to b3d: take the reference's second axis instead.
            let b1 = r_r.column(1).cross(&b3d);
            b3d.cross(&b1).normalize()
        };
        let r_d = Matrix3::from_columns(&[b2d.cross(&b3d), b2d, b3d]);
        let (omega_d, omega_d_dot) = (&reference.omega_r, &reference.omega_r_dot);
        let rt_rd = r.tr_mul(&r_d);
        // `vee` takes the skew part: vee(R_dᵀ R) = ½ vee(R_dᵀ R − Rᵀ R_d) = e_R.
        let e_r = vee(&r_d.tr_mul(r));
        let e_omega = omega - rt_rd * omega_d;
        let tau = -self.gains.k_r * e_r - self.gains.k_omega * e_omega + omega.cross(&(j * omega))
            - j * (skew(omega) * rt_rd * omega_d - rt_rd * omega_d_dot);
        diag.f_d = r_r.tr_mul(&b3d);
        diag.r_d = r_r.tr_mul(&r_d);
        diag.omega_d = *omega_d;
        diag.omega_d_dot = *omega_d_dot;
        diag.r_e = r_d.tr_mul(r);
        diag.omega_e = e_omega;
        let wrench = Wrench { f, tau };
        if !wrench.is_finite() {
            return invalid_input_output(reference, m, g);
        }
        ControlOutput { wrench, diag }
    }
}

impl TrackingController for LeeController {
    fn step(
        &mut self,
        state: &RigidBodyState,
        reference: &ReferenceSample,
        _dt: f64,
    ) -> ControlOutput {
        self.evaluate(state, reference)
    }

    fn reset(&mut self) {}

    fn name(&self) -> &'static str {
        "lee"
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::PaperTrajectory;
    use crate::test_support::{Body, G, M_HAT, j_paper, paper_reference, twin_run};
    use nalgebra::Vector3;
    use se3_core::so3;

    fn lee(k_x_per_mass: Vector3<f64>, k_v_per_mass: Vector3<f64>) -> LeeController {
        let mut gains = LeeGains::matched(M_HAT, &j_paper());
        gains.k_x = Matrix3::from_diagonal(&k_x_per_mass) * M_HAT;
        gains.k_v = Matrix3::from_diagonal(&k_v_per_mass) * M_HAT;
        LeeController::new(gains, M_HAT, j_paper(), G).expect("valid")
    }

    #[test]
    fn lee_on_the_reference_commands_the_reference_wrench() {
        // On the trajectory R_d = R_r, f = f_r and τ = τ_r (with Ω_d = ω_r, Ω_d' = ω_r').
        let law = LeeController::new(LeeGains::matched(M_HAT, &j_paper()), M_HAT, j_paper(), G)
            .expect("valid");
        for &t in &[0.0, 1.3, 4.0] {
            let r = paper_reference(t);
            let x = RigidBodyState {
                rho: r.rho_r[0],
                r: r.r_r,
                nu: r.nu_r,
                omega: r.omega_r,
            };
            let out = law.evaluate(&x, &r);
            assert!((out.wrench.f - r.f_r).abs() < 1e-12);
            assert!(
                (out.wrench.tau - r.tau_r).norm() < 1e-12,
                "{} vs {}",
                out.wrench.tau,
                r.tau_r
            );
            assert!(so3::angle(&out.diag.r_e) < 1e-7 && out.diag.u.norm() < 1e-12);
        }
    }

    #[test]
    fn lee_with_isotropic_gains_is_frame_invariant() {
        let law = lee(Vector3::repeat(3.0), Vector3::repeat(2.0));
        let (df, dtau) = twin_run(law, law, &so3::rot_z(std::f64::consts::FRAC_PI_2));
        eprintln!("lee, isotropic gains: max |df| = {df:.2e} N, max |dtau| = {dtau:.2e} N m");
        assert!(df <= 1e-9 && dtau <= 1e-9);
    }

    #[test]
    fn lee_with_anisotropic_gains_is_not_frame_invariant() {
        // The contrast of the frame-invariance test: inertial-frame errors with anisotropic gains.
        let q = so3::rot_z(std::f64::consts::FRAC_PI_2);
        for (name, law) in [
            (
                "k_v = m diag(1.5, 2.5, 2)",
                lee(Vector3::repeat(3.0), Vector3::new(1.5, 2.5, 2.0)),
            ),
            (
                "k_x = m diag(2, 4, 3)",
                lee(Vector3::new(2.0, 4.0, 3.0), Vector3::repeat(2.0)),
            ),
        ] {
            let (df, dtau) = twin_run(law, law, &q);
            eprintln!(
                "lee, anisotropic {name}: max |df| = {df:.3e} N, max |dtau| = {dtau:.3e} N m"
            );
            assert!(df > 1e-3 && dtau > 1e-4, "{df:e} {dtau:e}");
        }
    }

    #[test]
    fn lee_tracks_the_paper_reference_with_the_model_mass() {
        let body = Body::new(M_HAT, j_paper());
        let mut law = LeeController::new(LeeGains::matched(M_HAT, &j_paper()), M_HAT, j_paper(), G)
            .expect("valid");
        let mut x = PaperTrajectory::vehicle_initial_state();
        let dt = 2e-3;
        for k in 0..15_000 {
            let out = law.step(&x, &paper_reference(k as f64 * dt), dt);
            for _ in 0..4 {
                x = body.rk4(&x, &out.wrench, dt / 4.0);
            }
        }
        let r = paper_reference(30.0);
        let err = (x.rho - r.rho_r[0]).norm();
        eprintln!("lee, paper scenario with m = m_hat: |rho - rho_r| at 30 s = {err:.2e} m");
        assert!(err < 1e-3 && so3::distance(&x.r, &r.r_r) < 1e-3);
    }

    #[test]
    fn lee_flags_negative_thrust_and_non_finite_input() {
        let law = LeeController::new(LeeGains::matched(M_HAT, &j_paper()), M_HAT, j_paper(), G)
            .expect("valid");
        let r = paper_reference(0.0);
        // Upside down relative to the commanded thrust: −Aᵀ R e3 < 0 → clamped at 0 and flagged.
        let flip = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
        let x = RigidBodyState {
            rho: r.rho_r[0],
            r: r.r_r * flip,
            nu: r.nu_r,
            omega: r.omega_r,
        };
        let out = law.evaluate(&x, &r);
        assert!(out.diag.thrust_floor_hit && out.wrench.f == 0.0 && out.wrench.is_finite());
        let mut bad = x;
        bad.rho.x = f64::INFINITY;
        let out = law.evaluate(&bad, &r);
        assert!(out.diag.input_invalid && out.wrench.is_finite());
    }
}
