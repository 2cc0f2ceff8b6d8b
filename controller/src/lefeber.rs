//! The almost-global tracking law of Lefeber, van den Eijnden and Nijmeijer,
//! exactly as in the math doc: position controller (13), thrust (16), desired
//! attitude (17), attitude controller (18)–(20).
//!
//! ## σ
//! One σ is shared by σ1, σ2 and σ3 ([`Sigma`]): the paper's simulation uses the
//! same `x / sqrt(1 + xᵀx)` for all three, and a single switch keeps the
//! configuration honest (Remark 11 needs all of them bounded anyway).
//!
//! ## Exact ω_d and ω_d'
//! `u` is a function of `(t, ρ, v, P_e, p_e)` (with `ν_e = ν_r − R_rᵀ v`). The
//! position law is written once, generic over the scalar, and evaluated three
//! times along the closed-loop model the controller knows
//! (`ρ' = v`, `v' = a = g e3 − (f/m̂) R e3`, `v'' = −(f'/m̂) R e3 − (f/m̂) R S(ω) e3`,
//! `P_e' = p_e`, `p_e'` from (13c)):
//! 1. on `f64`: `u`, `p_e'`, then `T`, `f`, `f_d` (16), (17a) and `a`;
//! 2. on first-order jets in time ([`num_dual::Dual64`]): `u'` and `p_e''`, hence
//!    `T' = f_r' e3 + m̂ u'`, `f' = f_dᵀ T'` and `a'`;
//! 3. on second-order jets ([`num_dual::Dual2_64`]) seeded with `a'` and `p_e''`:
//!    `u''`, hence `T''` and `f_d, f_d', f_d''`; then `ω_d` is the ω formula of (17b)
//!    applied to `(f_d, f_d')` and `ω_d'` the same formula on first-order jets
//!    `(f_d + f_d' ε, f_d' + f_d'' ε)`.
//!
//! The chain is triangular (`u'` needs `f`, `u''` needs `f'` and the measured
//! `ω`, nothing needs `ω'`), so the result is exact to round-off: no finite
//! differences, no dropped terms. With `m̂ = m` these are the true derivatives of
//! `R_d(t)` along the closed loop; with `m̂ ≠ m` they are model-based estimates.
//!
//! ## Integrators
//! [`TrackingController::step`] advances `P_e, p_e` by one classical RK4 step of
//! (13b)–(13c) with the measured error `ρ_e` and `R_r` held over the step
//! (zero-order hold of the sample, as a sampled controller sees them). For a
//! continuous-time closed loop use [`LefeberController::evaluate`], which returns
//! `(P_e', p_e')` so the caller integrates them with the plant.
//!
//! ## Recovery: thrust shaping and integrator hold (both off by default)
//! The paper's `f = |T|` (16) is applied along the current body axis; upside down
//! that axis points down and the vehicle is pushed down the harder the position
//! loop asks for thrust. With `thrust_shaping_rad = Some(θ_s)` the applied thrust is
//! `f = f_lo + (|T| − f_lo) κ(e3ᵀ R_e e3)` ([`thrust_shaping_kappa`], C¹, 1 within
//! `θ_s` of `f_d`, 0 from 90° on) with `f_lo = min(floor, f_r − m̂ u_bound)`, and the
//! derivative chain follows it (`f'` through `κ'(c) c'`, `c' = e3ᵀ R_e S(ω_e) e3`), so
//! `ω_d, ω_d'` stay exact. With `integrator_hold_rad < π`, `P_e, p_e` are held while
//! `|log R_e|` exceeds it (anti-windup); this pauses the integrator's time, so the
//! Remark 11 bound [`LefeberController::u_bound`] still holds. Math doc, "Where the
//! paper's excursion comes from, and a bounded recovery".

use nalgebra::{Matrix3, RealField, Vector3};
use num_dual::{Dual2_64, Dual64};
use se3_core::so3::{e3, rmin, rmin_omega, skew};
use se3_core::{RigidBodyState, Wrench};
use serde::Deserialize;

use crate::flatness::ReferenceSample;
use crate::law::{ControlOutput, Diagnostics, TrackingController, invalid_input_output};
use crate::remark11;
use crate::validate::{
    ConfigError, fmt_vec, validate_distinct_positive, validate_positive, validate_spd,
};

/// `|T|` below this fraction of `m̂ g` counts as zero thrust (`f_d` undefined).
pub const THRUST_FLOOR_FRACTION: f64 = 1e-6;
/// Smallest admissible `1 + f_d3` (`Rmin(f_d)` is singular at `f_d = −e3`).
pub const FD3_MARGIN: f64 = 1e-6;

/// The σ function used for σ1, σ2 and σ3 of (13).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sigma {
    /// `σ(x) = x` (unbounded: no Remark 11 guarantee).
    Identity,
    /// `σ(x) = x / sqrt(1 + xᵀx)` (the paper's, `|σ| < 1`).
    #[default]
    Saturating,
}

impl Sigma {
    /// `σ(x)`, Section II.
    pub fn apply<T: RealField + Copy>(self, x: &Vector3<T>) -> Vector3<T> {
        match self {
            Sigma::Identity => *x,
            Sigma::Saturating => *x / (T::one() + x.norm_squared()).sqrt(),
        }
    }
}

/// Gains of the law. `k_pp` = `K_P`, `k_pi` = `K_p` (inertial frame, keep them
/// isotropic for frame invariance, cf. Remark 10), `k_rho` = `k_ρ`, `k_nu` = `K_ν`,
/// `k_omega` = `K_ω`, `k_r` = `K_R`, `k` = `(k1, k2, k3)` (distinct, positive).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LefeberGains {
    pub k_pp: Matrix3<f64>,
    pub k_pi: Matrix3<f64>,
    pub k_rho: f64,
    pub k_nu: Matrix3<f64>,
    pub k_omega: Matrix3<f64>,
    pub k_r: Matrix3<f64>,
    pub k: Vector3<f64>,
    pub sigma: Sigma,
    /// Integral action (`P_e, p_e`); without it `K_P = K_p = 0` and no integrator dynamics.
    pub integral: bool,
    /// Anti-windup: `P_e, p_e` are held (`P_e' = p_e' = 0`) while the attitude error
    /// `|log R_e|` exceeds this angle, rad (π: never, the paper's law). See the module doc.
    pub integrator_hold_rad: f64,
    /// Thrust shaping during a recovery: `Some(θ_s)` applies
    /// `f = f_lo + (|T| − f_lo) κ(e3ᵀ R_e e3)` with `κ = 1` while the thrust axis is within
    /// `θ_s` of `f_d`, falling smoothly to 0 at 90° (rad, in (0, π/2)); `None`: `f = |T|`,
    /// the paper's (16). See the module doc.
    pub thrust_shaping_rad: Option<f64>,
    /// The floor the shaped thrust falls to, N: `f_lo = min(this, f_r − m̂ u_bound)`
    /// (`f64::INFINITY`: Remark 11's floor `f_r − m̂ u_bound` itself). Positive.
    pub thrust_shaping_floor_n: f64,
}

impl LefeberGains {
    /// The paper's gains (Section VII) for the inertia `j`: `K_P = 0.4 I`, `K_p = I`,
    /// `k_ρ = 2.6`, `K_ν = 2 I`, `K_ω = 30 J`, `K_R = 70 J`, `k = (0.9, 1, 1.1)`, saturating σ.
    pub fn paper(j: &Matrix3<f64>) -> Self {
        Self {
            k_pp: Matrix3::identity() * 0.4,
            k_pi: Matrix3::identity(),
            k_rho: 2.6,
            k_nu: Matrix3::identity() * 2.0,
            k_omega: j * 30.0,
            k_r: j * 70.0,
            k: Vector3::new(0.9, 1.0, 1.1),
            sigma: Sigma::Saturating,
            integral: true,
            integrator_hold_rad: std::f64::consts::PI,
            thrust_shaping_rad: None,
            thrust_shaping_floor_n: f64::INFINITY,
        }
    }
}

/// `κ(c)` of the thrust shaping and `dκ/dc`: a C¹ smoothstep from 0 at `c ≤ 0`
/// (thrust axis 90° or more away from `f_d`) to 1 at `c ≥ cos θ_s`.
pub fn thrust_shaping_kappa(c: f64, theta_s: f64) -> (f64, f64) {
    let c1 = theta_s.cos();
    if c >= c1 {
        return (1.0, 0.0);
    }
    if c <= 0.0 {
        return (0.0, 0.0);
    }
    let s = c / c1;
    (s * s * (3.0 - 2.0 * s), 6.0 * s * (1.0 - s) / c1)
}

/// The controller states `P_e, p_e` (inertial frame), or their time derivatives.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct IntegratorState {
    pub p_big: Vector3<f64>,
    pub p: Vector3<f64>,
}

impl IntegratorState {
    pub fn zero() -> Self {
        Self {
            p_big: Vector3::zeros(),
            p: Vector3::zeros(),
        }
    }

    pub fn is_finite(&self) -> bool {
        self.p_big
            .iter()
            .chain(self.p.iter())
            .all(|x| x.is_finite())
    }

    fn axpy(&self, h: f64, d: &Self) -> Self {
        Self {
            p_big: self.p_big + d.p_big * h,
            p: self.p + d.p * h,
        }
    }
}

// ---------------------------------------------------------------------------
// The position law (13), generic over the scalar.
// ---------------------------------------------------------------------------

/// Position-loop gains in the scalar `T` (`K_P`, `K_p`, `k_ρ`, `K_ν`).
#[derive(Clone, Copy, Debug)]
pub struct PositionGains<T: RealField + Copy> {
    pub k_pp: Matrix3<T>,
    pub k_pi: Matrix3<T>,
    pub k_rho: T,
    pub k_nu: Matrix3<T>,
}

impl PositionGains<f64> {
    fn cast<T: RealField + Copy>(&self) -> PositionGains<T> {
        let c = |m: &Matrix3<f64>| m.map(|x| T::from_subset(&x));
        PositionGains {
            k_pp: c(&self.k_pp),
            k_pi: c(&self.k_pi),
            k_rho: T::from_subset(&self.k_rho),
            k_nu: c(&self.k_nu),
        }
    }
}

/// Position error `ρ_e = R_rᵀ (ρ_r − ρ)`, (10).
pub fn rho_e<T: RealField + Copy>(
    r_r: &Matrix3<T>,
    rho_r: &Vector3<T>,
    rho: &Vector3<T>,
) -> Vector3<T> {
    r_r.tr_mul(&(rho_r - rho))
}

/// Velocity error `ν_e = ν_r − R_rᵀ R ν = ν_r − R_rᵀ v`, (10) (`v` inertial velocity).
pub fn nu_e<T: RealField + Copy>(
    r_r: &Matrix3<T>,
    nu_r: &Vector3<T>,
    v: &Vector3<T>,
) -> Vector3<T> {
    nu_r - r_r.tr_mul(v)
}

/// `ρ̄ = ρ_e + R_rᵀ P_e`, (14).
pub fn rho_bar<T: RealField + Copy>(
    rho_e: &Vector3<T>,
    r_r: &Matrix3<T>,
    p_big_e: &Vector3<T>,
) -> Vector3<T> {
    rho_e + r_r.tr_mul(p_big_e)
}

/// `ν̄ = ν_e + R_rᵀ p_e`, (14).
pub fn nu_bar<T: RealField + Copy>(
    nu_e: &Vector3<T>,
    r_r: &Matrix3<T>,
    p_e: &Vector3<T>,
) -> Vector3<T> {
    nu_e + r_r.tr_mul(p_e)
}

/// `p_e' = −K_P P_e − K_p p_e + K_P R_r σ1(ρ̄)`, (13c).
pub fn p_e_dot<T: RealField + Copy>(
    g: &PositionGains<T>,
    r_r: &Matrix3<T>,
    p_big_e: &Vector3<T>,
    p_e: &Vector3<T>,
    sigma1: &Vector3<T>,
) -> Vector3<T> {
    g.k_pp * (r_r * sigma1 - p_big_e) - g.k_pi * p_e
}

/// `u = R_rᵀ (K_P P_e + K_p p_e) − R_rᵀ K_P R_r σ1(ρ̄) − k_ρ σ2(ρ̄) − K_ν σ3(ν̄)`, (13a),
/// with σ1 = σ2 (one σ, see the module doc).
pub fn u<T: RealField + Copy>(
    g: &PositionGains<T>,
    r_r: &Matrix3<T>,
    p_big_e: &Vector3<T>,
    p_e: &Vector3<T>,
    sigma_rho_bar: &Vector3<T>,
    sigma_nu_bar: &Vector3<T>,
) -> Vector3<T> {
    let integral = g.k_pp * (p_big_e - r_r * sigma_rho_bar) + g.k_pi * p_e;
    r_r.tr_mul(&integral) - sigma_rho_bar * g.k_rho - g.k_nu * sigma_nu_bar
}

/// Thrust vector `T = f_r e3 + m̂ u` in the reference body frame, (16); `f = |T|`, `f_d = T / f` (17a).
pub fn thrust_vector<T: RealField + Copy>(f_r: T, u: &Vector3<T>, m_hat: T) -> Vector3<T> {
    e3::<T>() * f_r + u * m_hat
}

/// The arguments of the position law: reference and state, as jets of `T`.
#[derive(Clone, Copy, Debug)]
struct PositionArgs<T: RealField + Copy> {
    rho_r: Vector3<T>,
    r_r: Matrix3<T>,
    nu_r: Vector3<T>,
    rho: Vector3<T>,
    v: Vector3<T>,
    p_big: Vector3<T>,
    p: Vector3<T>,
}

/// What the position law computes.
#[derive(Clone, Copy, Debug)]
struct PositionLaw<T: RealField + Copy> {
    rho_e: Vector3<T>,
    nu_e: Vector3<T>,
    u: Vector3<T>,
    p_e_dot: Vector3<T>,
}

/// (10), (14), (13a), (13c) on jets of `T`.
fn position_law<T: RealField + Copy>(
    gains: &PositionGains<f64>,
    sigma: Sigma,
    x: &PositionArgs<T>,
) -> PositionLaw<T> {
    let g = gains.cast::<T>();
    let rho_e = rho_e(&x.r_r, &x.rho_r, &x.rho);
    let nu_e = nu_e(&x.r_r, &x.nu_r, &x.v);
    let s_rho = sigma.apply(&rho_bar(&rho_e, &x.r_r, &x.p_big));
    let s_nu = sigma.apply(&nu_bar(&nu_e, &x.r_r, &x.p));
    PositionLaw {
        rho_e,
        nu_e,
        u: u(&g, &x.r_r, &x.p_big, &x.p, &s_rho, &s_nu),
        p_e_dot: p_e_dot(&g, &x.r_r, &x.p_big, &x.p, &s_rho),
    }
}

fn jet1(x: &Vector3<f64>, x1: &Vector3<f64>) -> Vector3<Dual64> {
    Vector3::from_fn(|i, _| Dual64::new(x[i], x1[i]))
}

fn jet1_m(x: &Matrix3<f64>, x1: &Matrix3<f64>) -> Matrix3<Dual64> {
    Matrix3::from_fn(|i, j| Dual64::new(x[(i, j)], x1[(i, j)]))
}

fn jet2(x: &Vector3<f64>, x1: &Vector3<f64>, x2: &Vector3<f64>) -> Vector3<Dual2_64> {
    Vector3::from_fn(|i, _| Dual2_64::new(x[i], x1[i], x2[i]))
}

fn jet2_m(x: &Matrix3<f64>, x1: &Matrix3<f64>, x2: &Matrix3<f64>) -> Matrix3<Dual2_64> {
    Matrix3::from_fn(|i, j| Dual2_64::new(x[(i, j)], x1[(i, j)], x2[(i, j)]))
}

// ---------------------------------------------------------------------------
// The attitude law (18)–(20).
// ---------------------------------------------------------------------------

/// `ω_d` and `ω_d'` from the thrust vector `T` on second-order jets in time
/// (`T, T', T''`): `f_d = T / |T|` (17a) on the jets, then the ω formula of (17b)
/// applied to `(f_d, f_d')` on first-order jets, whose derivative part is `ω_d'`.
pub fn desired_angular_velocity(thrust: &Vector3<Dual2_64>) -> (Vector3<f64>, Vector3<f64>) {
    let f_d2 = thrust / thrust.norm();
    let b = Vector3::from_fn(|i, _| Dual64::new(f_d2[i].re, f_d2[i].v1));
    let b_dot = Vector3::from_fn(|i, _| Dual64::new(f_d2[i].v1, f_d2[i].v2));
    let w = rmin_omega(&b, &b_dot);
    (w.map(|x| x.re), w.map(|x| x.eps))
}

/// Attitude error `R_e = R_dᵀ R_rᵀ R`, (18).
pub fn r_e(r_d: &Matrix3<f64>, r_r: &Matrix3<f64>, r: &Matrix3<f64>) -> Matrix3<f64> {
    r_d.tr_mul(&r_r.tr_mul(r))
}

/// Angular velocity error `ω_e = ω − Rᵀ R_r ω_r − R_eᵀ ω_d`, (19).
pub fn omega_e(
    omega: &Vector3<f64>,
    r: &Matrix3<f64>,
    r_r: &Matrix3<f64>,
    omega_r: &Vector3<f64>,
    r_e: &Matrix3<f64>,
    omega_d: &Vector3<f64>,
) -> Vector3<f64> {
    omega - r.tr_mul(&(r_r * omega_r)) - r_e.tr_mul(omega_d)
}

/// The attitude term `Σ_i k_i (e_i × R_eᵀ e_i)` of (20) (`R_eᵀ e_i` is the i-th row of `R_e`).
pub fn attitude_torque_term(k: &Vector3<f64>, r_e: &Matrix3<f64>) -> Vector3<f64> {
    let mut sum = Vector3::zeros();
    for i in 0..3 {
        let e_i = Vector3::ith(i, 1.0);
        sum += e_i.cross(&r_e.row(i).transpose()) * k[i];
    }
    sum
}

// ---------------------------------------------------------------------------
// The controller.
// ---------------------------------------------------------------------------

/// The law of the paper with validated, immutable gains and its integrator state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LefeberController {
    gains: LefeberGains,
    /// `K_P`, `K_p` as used: zero without integral action.
    position: PositionGains<f64>,
    m_hat: f64,
    j_hat: Matrix3<f64>,
    j_inv: Matrix3<f64>,
    g: f64,
    /// Remark 11's bound on `|u|` for these gains ([`Self::u_bound`]), m/s².
    u_bound: f64,
    integ: IntegratorState,
}

impl PartialEq for PositionGains<f64> {
    fn eq(&self, o: &Self) -> bool {
        self.k_pp == o.k_pp && self.k_pi == o.k_pi && self.k_rho == o.k_rho && self.k_nu == o.k_nu
    }
}

impl LefeberController {
    /// Validates the gains (symmetric positive definite matrices, `k_ρ > 0`,
    /// distinct `k_i > 0`), `m_hat > 0` (kg), `j_hat` positive definite (kg m²), `g > 0` (m/s²).
    pub fn new(
        gains: LefeberGains,
        m_hat: f64,
        j_hat: Matrix3<f64>,
        g: f64,
    ) -> Result<Self, ConfigError> {
        validate_positive("controller.mass_kg", m_hat)?;
        validate_positive("controller.gravity_m_s2", g)?;
        validate_spd("controller.inertia_kg_m2", &j_hat)?;
        validate_spd("controller.lefeber.k_pp", &gains.k_pp)?;
        validate_spd("controller.lefeber.k_pi", &gains.k_pi)?;
        validate_positive("controller.lefeber.k_rho", gains.k_rho)?;
        validate_spd("controller.lefeber.k_nu", &gains.k_nu)?;
        validate_spd("controller.lefeber.k_omega", &gains.k_omega)?;
        validate_spd("controller.lefeber.k_r", &gains.k_r)?;
        validate_distinct_positive("controller.lefeber.k", gains.k.as_slice())?;
        let pi = std::f64::consts::PI;
        if !(gains.integrator_hold_rad > 0.0 && gains.integrator_hold_rad <= pi) {
            return Err(ConfigError::Invalid {
                field: "controller.lefeber.integrator_hold_deg".into(),
                message: format!(
                    "must be in (0, 180] degrees, got {}",
                    gains.integrator_hold_rad.to_degrees()
                ),
            });
        }
        if gains.thrust_shaping_floor_n.is_nan() || gains.thrust_shaping_floor_n <= 0.0 {
            return Err(ConfigError::NotPositive {
                field: "controller.lefeber.thrust_shaping_floor_n".into(),
                value: gains.thrust_shaping_floor_n,
            });
        }
        if let Some(th) = gains.thrust_shaping_rad
            && !(th > 0.0 && th < pi / 2.0)
        {
            return Err(ConfigError::Invalid {
                field: "controller.lefeber.thrust_shaping_deg".into(),
                message: format!(
                    "must be in (0, 90) degrees (or 0: off), got {}",
                    th.to_degrees()
                ),
            });
        }
        let j_inv = j_hat
            .try_inverse()
            .ok_or_else(|| ConfigError::NotPositiveDefinite {
                field: "controller.inertia_kg_m2".into(),
                value: crate::validate::fmt_matrix(&j_hat),
            })?;
        let (k_pp, k_pi) = if gains.integral {
            (gains.k_pp, gains.k_pi)
        } else {
            (Matrix3::zeros(), Matrix3::zeros())
        };
        Ok(Self {
            gains,
            position: PositionGains {
                k_pp,
                k_pi,
                k_rho: gains.k_rho,
                k_nu: gains.k_nu,
            },
            m_hat,
            j_hat,
            j_inv,
            g,
            u_bound: Self::remark11_bound(&gains),
            integ: IntegratorState::zero(),
        })
    }

    pub fn gains(&self) -> &LefeberGains {
        &self.gains
    }

    /// Nominal mass `m̂`, kg.
    pub fn m_hat(&self) -> f64 {
        self.m_hat
    }

    /// Nominal inertia `J`, kg m².
    pub fn j_hat(&self) -> &Matrix3<f64> {
        &self.j_hat
    }

    /// Gravity, m/s².
    pub fn g(&self) -> f64 {
        self.g
    }

    /// The integrator states `P_e, p_e`.
    pub fn integrator(&self) -> IntegratorState {
        self.integ
    }

    /// Overwrites the integrator states (ignored without integral action).
    pub fn set_integrator(&mut self, integ: IntegratorState) {
        if self.gains.integral {
            self.integ = integ;
        }
    }

    /// Remark 11: an upper bound on `|u|` for zero initial integrator states and
    /// the saturating σ (`|σ| < 1`); `f64::INFINITY` with `Sigma::Identity`.
    ///
    /// From (13a), `|u| ≤ |K_P P_e + K_p p_e| + |K_P| |σ1| + k_ρ |σ2| + |K_ν| |σ3|`.
    /// `(P_e, p_e)` obey `x' = A x + B w` with `A = [[0, I], [−K_P, −K_p]]`,
    /// `B = [0; I]` and the input `w = K_P R_r σ1(ρ̄)`, `|w| < |K_P|`; from `x(0) = 0`,
    /// `y = K_P P_e + K_p p_e = ∫ H(t − s) w(s) ds` with `H(t) = [K_P K_p] e^{At} B`, so
    /// `|y| ≤ γ |K_P|` with `γ = ∫_0^∞ ‖H(t)‖ dt` (the L1 norm of the impulse
    /// response, attained by a bang-bang `w` for isotropic gains; [`remark11::integrator_l1_gain`]). Hence
    /// `|u| < γ |K_P| + |K_P| + k_ρ + |K_ν|` (spectral norms). Without integral
    /// action it is `k_ρ + |K_ν|`.
    ///
    /// The anti-windup hold keeps this bound: holding the integrator only pauses its
    /// time, so `y` is the same convolution with the input's pauses cut out.
    pub fn u_bound(&self) -> f64 {
        self.u_bound
    }

    fn remark11_bound(gains: &LefeberGains) -> f64 {
        if gains.sigma == Sigma::Identity {
            return f64::INFINITY;
        }
        remark11::u_bound(
            &gains.k_pp,
            &gains.k_pi,
            gains.k_rho,
            &gains.k_nu,
            gains.integral,
        )
    }

    /// Whether the anti-windup holds the integrator at attitude error `r_e` (18).
    pub fn integrator_held(&self, r_e: &Matrix3<f64>) -> bool {
        se3_core::so3::angle(r_e) > self.gains.integrator_hold_rad
    }

    /// The pure law: the output for `state`, `reference` and integrator states
    /// `integ`, and the integrator derivatives `(P_e', p_e')` (zero without
    /// integral action, or when the input is not finite).
    pub fn evaluate(
        &self,
        state: &RigidBodyState,
        reference: &ReferenceSample,
        integ: &IntegratorState,
    ) -> (ControlOutput, IntegratorState) {
        if !(state.is_finite() && reference.is_finite() && integ.is_finite()) {
            return (
                invalid_input_output(reference, self.m_hat, self.g),
                IntegratorState::zero(),
            );
        }
        let (m_hat, g) = (self.m_hat, self.g);
        let e3 = e3::<f64>();
        let (r, omega) = (state.r, state.omega);
        let v = r * state.nu;
        let z = IntegratorState::zero();
        let integ = if self.gains.integral { integ } else { &z };
        let (p_big, p) = (integ.p_big, integ.p);
        let ref_r = reference;

        // Stage 0: u, p_e' (13), T, f, f_d (16), (17a).
        let x0 = PositionArgs {
            rho_r: ref_r.rho_r[0],
            r_r: ref_r.r_r,
            nu_r: ref_r.nu_r,
            rho: state.rho,
            v,
            p_big,
            p,
        };
        let s0 = position_law(&self.position, self.gains.sigma, &x0);
        let mut integ_dot = IntegratorState {
            p_big: p,
            p: s0.p_e_dot,
        };
        let thrust = thrust_vector(ref_r.f_r, &s0.u, m_hat);
        let f = thrust.norm();
        let f_d = thrust / f;
        let mut diag = Diagnostics {
            u: s0.u,
            f_d,
            rho_e: s0.rho_e,
            nu_e: s0.nu_e,
            p_big_e: p_big,
            p_e: p,
            ..Diagnostics::default()
        };
        if !(f > THRUST_FLOOR_FRACTION * m_hat * g && 1.0 + f_d.z > FD3_MARGIN) {
            diag.thrust_floor_hit = true;
            return (self.rate_damping_output(state, f, diag), integ_dot);
        }

        // R_d (17b) and R_e (18) from stage 0: they decide the anti-windup hold and
        // the thrust shaping, which the derivative stages must then follow.
        let r_d = rmin(&f_d);
        let r_e = r_e(&r_d, &ref_r.r_r, &r);
        if self.gains.integral && self.integrator_held(&r_e) {
            diag.integrator_held = true;
            integ_dot = IntegratorState::zero();
        }
        // The applied thrust: |T| (16), or shaped while the thrust axis is far from f_d.
        let shaping = self.gains.thrust_shaping_rad.map(|theta_s| {
            // f_lo = min(floor, f_r − m̂ u_bound) ≥ 0, and f_lo' (f_r' on the Remark 11 branch).
            let remark11 = ref_r.f_r - m_hat * self.u_bound;
            let (f_lo, f_lo_dot) = if self.gains.thrust_shaping_floor_n < remark11 {
                (self.gains.thrust_shaping_floor_n, 0.0)
            } else if remark11 > 0.0 {
                (remark11, ref_r.f_r_dot)
            } else {
                (0.0, 0.0)
            };
            let (kappa, dkappa) = thrust_shaping_kappa(r_e[(2, 2)], theta_s);
            (f_lo, f_lo_dot, kappa, dkappa)
        });
        let f_cmd = match shaping {
            Some((f_lo, _, kappa, _)) => f_lo + (f - f_lo).max(0.0) * kappa,
            None => f,
        };

        // Stage 1: first-order jets → u', p_e'', f', a'.
        let r_e3 = r * e3;
        let a = e3 * g - r_e3 * (f_cmd / m_hat);
        let (r_r_dot, r_r_ddot) = (ref_r.r_r_dot(), ref_r.r_r_ddot());
        let x1 = PositionArgs {
            rho_r: jet1(&ref_r.rho_r[0], &ref_r.rho_r[1]),
            r_r: jet1_m(&ref_r.r_r, &r_r_dot),
            nu_r: jet1(&ref_r.nu_r, &ref_r.nu_r_dot),
            rho: jet1(&state.rho, &v),
            v: jet1(&v, &a),
            p_big: jet1(&p_big, &integ_dot.p_big),
            p: jet1(&p, &integ_dot.p),
        };
        let s1 = position_law(&self.position, self.gains.sigma, &x1);
        let u_dot = s1.u.map(|x| x.eps);
        let p_e_ddot = if diag.integrator_held {
            Vector3::zeros()
        } else {
            s1.p_e_dot.map(|x| x.eps)
        };
        let t_dot = thrust_vector(ref_r.f_r_dot, &u_dot, m_hat);
        let t_norm_dot = f_d.dot(&t_dot); // |T|' = f_dᵀ T'
        let f_dot = match shaping {
            None => t_norm_dot,
            Some((f_lo, f_lo_dot, kappa, dkappa)) => {
                // f' = f_lo' + (|T|' − f_lo') κ + (|T| − f_lo) κ'(c) c', c = e3ᵀ R_e e3,
                // c' = e3ᵀ R_e S(ω_e) e3 with ω_e (19) from ω_d = ω(f_d, f_d') (17b).
                let f_d_dot = (t_dot - f_d * t_norm_dot) / f;
                let omega_d1 = rmin_omega(&f_d, &f_d_dot);
                let omega_e1 = omega_e(&omega, &r, &ref_r.r_r, &ref_r.omega_r, &r_e, &omega_d1);
                let c_dot = r_e.row(2).transpose().dot(&omega_e1.cross(&e3));
                f_lo_dot + (t_norm_dot - f_lo_dot) * kappa + (f - f_lo).max(0.0) * dkappa * c_dot
            }
        };
        let a_dot = -r_e3 * (f_dot / m_hat) - r * omega.cross(&e3) * (f_cmd / m_hat);

        // Stage 2: second-order jets → u'', T'', f_d'', ω_d, ω_d'.
        let x2 = PositionArgs {
            rho_r: jet2(&ref_r.rho_r[0], &ref_r.rho_r[1], &ref_r.rho_r[2]),
            r_r: jet2_m(&ref_r.r_r, &r_r_dot, &r_r_ddot),
            nu_r: jet2(&ref_r.nu_r, &ref_r.nu_r_dot, &ref_r.nu_r_ddot),
            rho: jet2(&state.rho, &v, &a),
            v: jet2(&v, &a, &a_dot),
            p_big: jet2(&p_big, &integ_dot.p_big, &integ_dot.p),
            p: jet2(&p, &integ_dot.p, &p_e_ddot),
        };
        let s2 = position_law(&self.position, self.gains.sigma, &x2);
        let f_r2 = Dual2_64::new(ref_r.f_r, ref_r.f_r_dot, ref_r.f_r_ddot);
        let thrust2 = thrust_vector(f_r2, &s2.u, Dual2_64::from_re(m_hat));
        let (omega_d, omega_d_dot) = desired_angular_velocity(&thrust2);

        // Attitude (18)–(20).
        let omega_e = omega_e(&omega, &r, &ref_r.r_r, &ref_r.omega_r, &r_e, &omega_d);
        let tau = self.tau(state, ref_r, &r_d, &r_e, &omega_e, &omega_d, &omega_d_dot);
        diag.r_d = r_d;
        diag.omega_d = omega_d;
        diag.omega_d_dot = omega_d_dot;
        diag.r_e = r_e;
        diag.omega_e = omega_e;
        let wrench = Wrench { f: f_cmd, tau };
        if !wrench.is_finite() {
            return (
                invalid_input_output(reference, m_hat, g),
                IntegratorState::zero(),
            );
        }
        (ControlOutput { wrench, diag }, integ_dot)
    }

    /// The torque (20):
    /// `τ = −K_ω ω_e + K_R Σ k_i (e_i × R_eᵀ e_i) − S(Jω) ω − J R_eᵀ [S(ω_d) R_dᵀ ω_r − ω_d']
    ///      − J S(ω_e) [ω − ω_e] + J Rᵀ R_r J⁻¹ [S(J ω_r) ω_r + τ_r]`.
    #[allow(clippy::too_many_arguments)]
    fn tau(
        &self,
        state: &RigidBodyState,
        reference: &ReferenceSample,
        r_d: &Matrix3<f64>,
        r_e: &Matrix3<f64>,
        omega_e: &Vector3<f64>,
        omega_d: &Vector3<f64>,
        omega_d_dot: &Vector3<f64>,
    ) -> Vector3<f64> {
        let j = &self.j_hat;
        let (omega, omega_r) = (&state.omega, &reference.omega_r);
        let feedback = -self.gains.k_omega * omega_e
            + self.gains.k_r * attitude_torque_term(&self.gains.k, r_e);
        let gyro = skew(&(j * omega)) * omega;
        let desired = j * r_e.tr_mul(&(omega_d.cross(&r_d.tr_mul(omega_r)) - omega_d_dot));
        let coriolis = j * omega_e.cross(&(omega - omega_e));
        let reference_ff = j * state.r.tr_mul(
            &(reference.r_r * (self.j_inv * (skew(&(j * omega_r)) * omega_r + reference.tau_r))),
        );
        feedback - gyro - desired - coriolis + reference_ff
    }

    /// Safe output when `f_d` is undefined: thrust `f` (≥ 0) and a torque that
    /// damps the body rates (`J ω' = −K_ω ω`).
    fn rate_damping_output(
        &self,
        state: &RigidBodyState,
        f: f64,
        diag: Diagnostics,
    ) -> ControlOutput {
        let omega = &state.omega;
        let tau = -self.gains.k_omega * omega - skew(&(self.j_hat * omega)) * omega;
        let f = if f.is_finite() { f.max(0.0) } else { 0.0 };
        ControlOutput {
            wrench: Wrench { f, tau },
            diag,
        }
    }

    /// `(P_e', p_e')` of (13b)–(13c) with `ρ_e` and `R_r` held.
    fn integrator_rhs(
        &self,
        r_r: &Matrix3<f64>,
        rho_e: &Vector3<f64>,
        x: &IntegratorState,
    ) -> IntegratorState {
        let s = self.gains.sigma.apply(&rho_bar(rho_e, r_r, &x.p_big));
        IntegratorState {
            p_big: x.p,
            p: p_e_dot(&self.position, r_r, &x.p_big, &x.p, &s),
        }
    }
}

impl TrackingController for LefeberController {
    fn step(
        &mut self,
        state: &RigidBodyState,
        reference: &ReferenceSample,
        dt: f64,
    ) -> ControlOutput {
        let (out, _) = self.evaluate(state, reference, &self.integ);
        if self.gains.integral
            && !out.diag.input_invalid
            && !out.diag.integrator_held
            && dt.is_finite()
            && dt > 0.0
        {
            // RK4 of (13b)–(13c), ρ_e and R_r held over the step.
            let (r_r, rho_e, x) = (&reference.r_r, &out.diag.rho_e, self.integ);
            let k1 = self.integrator_rhs(r_r, rho_e, &x);
            let k2 = self.integrator_rhs(r_r, rho_e, &x.axpy(dt / 2.0, &k1));
            let k3 = self.integrator_rhs(r_r, rho_e, &x.axpy(dt / 2.0, &k2));
            let k4 = self.integrator_rhs(r_r, rho_e, &x.axpy(dt, &k3));
            let next = IntegratorState {
                p_big: x.p_big + (k1.p_big + (k2.p_big + k3.p_big) * 2.0 + k4.p_big) * (dt / 6.0),
                p: x.p + (k1.p + (k2.p + k3.p) * 2.0 + k4.p) * (dt / 6.0),
            };
            if next.is_finite() {
                self.integ = next;
            }
        }
        out
    }

    fn reset(&mut self) {
        self.integ = IntegratorState::zero();
    }

    fn name(&self) -> &'static str {
        "lefeber"
    }
}

/// Formats the gains for logs.
impl std::fmt::Display for LefeberGains {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let d = |m: &Matrix3<f64>| fmt_vec(m.diagonal().as_slice());
        write!(
            f,
            "K_P diag {}, K_p diag {}, k_rho {}, K_nu diag {}, K_omega diag {}, K_R diag {}, k {}, sigma {:?}, integral {}, integrator hold above {:.1} deg, thrust shaping {}",
            d(&self.k_pp),
            d(&self.k_pi),
            self.k_rho,
            d(&self.k_nu),
            d(&self.k_omega),
            d(&self.k_r),
            fmt_vec(self.k.as_slice()),
            self.sigma,
            self.integral,
            self.integrator_hold_rad.to_degrees(),
            match self.thrust_shaping_rad {
                Some(th) => format!(
                    "within {:.1} deg, floor {} N",
                    th.to_degrees(),
                    self.thrust_shaping_floor_n
                ),
                None => "off".to_string(),
            }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::{Circle, Heading, PaperTrajectory, Trajectory};
    use crate::remark11::check_remark11;
    use crate::test_support::{
        Body, ClosedLoop, G, LoopState, M_HAT, M_TRUE, j_paper, paper_controller, paper_reference,
        twin_run,
    };
    use se3_core::so3::{self, vee};

    fn start() -> LoopState {
        LoopState {
            t: 0.0,
            x: PaperTrajectory::vehicle_initial_state(),
            integ: IntegratorState::zero(),
        }
    }

    /// Per-step record of a closed-loop run.
    #[derive(Clone, Copy)]
    struct Rec {
        t: f64,
        r_d: Matrix3<f64>,
        omega_d: Vector3<f64>,
        omega_d_dot: Vector3<f64>,
        r_e: Matrix3<f64>,
        omega_e: Vector3<f64>,
    }

    /// A model-matched (m = m̂, J = Ĵ) continuous-time closed-loop run with RK4 step `h`.
    fn record(
        ctrl: LefeberController,
        traj: &dyn Trajectory,
        s0: LoopState,
        h: f64,
        duration: f64,
    ) -> Vec<Rec> {
        let cl = ClosedLoop {
            ctrl,
            traj,
            body: Body::new(ctrl.m_hat(), *ctrl.j_hat()),
        };
        let n = (duration / h).round() as usize;
        let mut rec = Vec::with_capacity(n + 1);
        cl.run(s0, h, n, |s, out| {
            assert!(
                !out.diag.thrust_floor_hit && !out.diag.input_invalid,
                "degenerate output at t = {}",
                s.t
            );
            let d = &out.diag;
            rec.push(Rec {
                t: s.t,
                r_d: d.r_d,
                omega_d: d.omega_d,
                omega_d_dot: d.omega_d_dot,
                r_e: d.r_e,
                omega_e: d.omega_e,
            });
        });
        rec
    }

    /// Largest relative errors for t > 0.1 s of ω_d against `vee(R_dᵀ Ṙ_d)` and of ω_d'
    /// against `vee(R_dᵀ R̈_d)` (central differences of R_d) and against the central
    /// difference of ω_d.
    fn derivative_errors(rec: &[Rec], h: f64) -> (f64, f64, f64) {
        derivative_errors_except(rec, h, |_| false)
    }

    /// As [`derivative_errors`], skipping the samples `i` for which `skip(i)`.
    fn derivative_errors_except(
        rec: &[Rec],
        h: f64,
        skip: impl Fn(usize) -> bool,
    ) -> (f64, f64, f64) {
        let (mut e1, mut e2, mut e3) = (0.0_f64, 0.0_f64, 0.0_f64);
        for i in 1..rec.len() - 1 {
            let (m, c, p) = (&rec[i - 1], &rec[i], &rec[i + 1]);
            if c.t <= 0.1 || skip(i) {
                continue;
            }
            let r_dot = (p.r_d - m.r_d) / (2.0 * h);
            let r_ddot = (p.r_d - 2.0 * c.r_d + m.r_d) / (h * h);
            let w_fd = vee(&(c.r_d.transpose() * r_dot));
            let w_dot_fd = vee(&(c.r_d.transpose() * r_ddot));
            e1 = e1.max((w_fd - c.omega_d).norm() / c.omega_d.norm());
            e2 = e2.max((w_dot_fd - c.omega_d_dot).norm() / c.omega_d_dot.norm());
            let w_dot_fd1 = (p.omega_d - m.omega_d) / (2.0 * h);
            e3 = e3.max((w_dot_fd1 - c.omega_d_dot).norm() / c.omega_d_dot.norm());
        }
        (e1, e2, e3)
    }

    #[test]
    fn exact_omega_d_and_its_derivative_match_finite_differences_along_the_paper_closed_loop() {
        let h = 1e-4;
        let rec = record(paper_controller(), &PaperTrajectory, start(), h, 4.0);
        let (e1, e2, e3) = derivative_errors(&rec, h);
        eprintln!(
            "paper loop: omega_d rel err {e1:.2e}, omega_d' rel err {e2:.2e} (R_d'') / {e3:.2e} (omega_d')"
        );
        assert!(
            e1 <= 1e-5 && e2 <= 1e-5 && e3 <= 1e-5,
            "{e1:e} {e2:e} {e3:e}"
        );
    }

    #[test]
    fn exact_omega_d_and_its_derivative_match_finite_differences_with_heading_and_anisotropic_gains()
     {
        // A circle with tangent heading (ψ_r' ≠ 0), anisotropic K_ν and K_R, and non-zero
        // initial integrator states so that every term of the chain is exercised.
        let h = 1e-4;
        let mut gains = LefeberGains::paper(&j_paper());
        gains.k_nu = Matrix3::from_diagonal(&Vector3::new(1.5, 2.5, 2.0));
        gains.k_r = j_paper() * Matrix3::from_diagonal(&Vector3::new(60.0, 70.0, 80.0));
        let ctrl = LefeberController::new(gains, M_HAT, j_paper(), G).expect("valid");
        let circle = Circle {
            center: Vector3::new(0.0, 0.0, 2.0),
            radius_m: 1.5,
            period_s: 5.0,
            heading: Heading::Tangent,
        };
        let s0 = LoopState {
            integ: IntegratorState {
                p_big: Vector3::new(0.3, -0.2, 0.1),
                p: Vector3::new(-0.1, 0.2, 0.05),
            },
            ..start()
        };
        let rec = record(ctrl, &circle, s0, h, 4.0);
        let (e1, e2, e3) = derivative_errors(&rec, h);
        eprintln!(
            "circle loop: omega_d rel err {e1:.2e}, omega_d' rel err {e2:.2e} (R_d'') / {e3:.2e} (omega_d')"
        );
        assert!(
            e1 <= 1e-5 && e2 <= 1e-5 && e3 <= 1e-5,
            "{e1:e} {e2:e} {e3:e}"
        );
    }

    /// The paper's initial state turned upside down, `R = diag(1, −1, −1)`.
    fn upside_down() -> LoopState {
        let mut s = start();
        s.x.r = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
        s
    }

    fn recovery_gains(hold_deg: f64, shaping_deg: Option<f64>) -> LefeberController {
        let mut gains = LefeberGains::paper(&j_paper());
        gains.integrator_hold_rad = hold_deg.to_radians();
        gains.thrust_shaping_rad = shaping_deg.map(f64::to_radians);
        LefeberController::new(gains, M_HAT, j_paper(), G).expect("valid")
    }

    #[test]
    fn exact_omega_d_and_its_derivative_match_finite_differences_with_thrust_shaping_in_a_recovery()
    {
        // From upside down the shaping is active (κ < 1) for the first ~1.5 s, and the
        // derivative chain must follow the shaped thrust (f' through κ'(c) c').
        let h = 1e-4;
        let ctrl = recovery_gains(180.0, Some(30.0));
        let rec = record(ctrl, &PaperTrajectory, upside_down(), h, 3.0);
        let c1 = 30f64.to_radians().cos();
        let shaped = rec.iter().filter(|r| r.r_e[(2, 2)] < c1).count();
        assert!(shaped > 5000, "shaping active in only {shaped} samples");
        // κ is C¹ only: ω_d'' jumps where e3ᵀ R_e e3 crosses 0 or cos θ_s, and the
        // central differences are first-order accurate there; those samples are skipped.
        let kink = |i: usize| {
            rec[i.saturating_sub(3)..(i + 4).min(rec.len())]
                .windows(2)
                .any(|w| {
                    let (a, b) = (w[0].r_e[(2, 2)], w[1].r_e[(2, 2)]);
                    (a - c1) * (b - c1) <= 0.0 || a * b <= 0.0
                })
        };
        let (e1, e2, e3) = derivative_errors_except(&rec, h, kink);
        eprintln!(
            "shaped recovery: omega_d rel err {e1:.2e}, omega_d' rel err {e2:.2e} (R_d'') / {e3:.2e} (omega_d')"
        );
        assert!(
            e1 <= 1e-5 && e2 <= 1e-5 && e3 <= 1e-5,
            "{e1:e} {e2:e} {e3:e}"
        );
    }

    #[test]
    fn thrust_shaping_gives_the_floor_upside_down_and_the_papers_thrust_when_aligned() {
        let r = paper_reference(0.0);
        let (paper, shaped) = (paper_controller(), recovery_gains(180.0, Some(30.0)));
        let f_lo = r.f_r - M_HAT * shaped.u_bound();
        assert!(f_lo > 0.3);
        let x = upside_down().x;
        let (p, _) = paper.evaluate(&x, &r, &IntegratorState::zero());
        let (s, _) = shaped.evaluate(&x, &r, &IntegratorState::zero());
        assert!(s.diag.r_e[(2, 2)] < 0.0, "thrust axis points away from f_d");
        assert!(
            (s.wrench.f - f_lo).abs() < 1e-12,
            "{} vs {f_lo}",
            s.wrench.f
        );
        assert!(
            p.wrench.f > 2.0 * f_lo,
            "the paper's law pushes hard: {}",
            p.wrench.f
        );
        // A lower floor than Remark 11's is taken as is.
        let mut gains = *shaped.gains();
        gains.thrust_shaping_floor_n = 0.3;
        let low = LefeberController::new(gains, M_HAT, j_paper(), G).expect("valid");
        assert_eq!(
            low.evaluate(&x, &r, &IntegratorState::zero()).0.wrench.f,
            0.3
        );
        // Aligned (R = R_r R_d, R_e = I): exactly the paper's thrust and torque.
        let mut aligned = x;
        aligned.r = r.r_r * p.diag.r_d;
        let (p, _) = paper.evaluate(&aligned, &r, &IntegratorState::zero());
        let (s, _) = shaped.evaluate(&aligned, &r, &IntegratorState::zero());
        assert_eq!(p.wrench, s.wrench);
    }

    #[test]
    fn the_thrust_shaping_factor_is_continuously_differentiable_from_zero_to_one() {
        let th = 30f64.to_radians();
        assert_eq!(thrust_shaping_kappa(-0.5, th), (0.0, 0.0));
        assert_eq!(thrust_shaping_kappa(0.0, th), (0.0, 0.0));
        assert_eq!(thrust_shaping_kappa(1.0, th), (1.0, 0.0));
        let c1 = th.cos();
        let (k, dk) = thrust_shaping_kappa(c1 - 1e-9, th);
        assert!((k - 1.0).abs() < 1e-8 && dk.abs() < 1e-6, "{k} {dk}");
        let (k, dk) = thrust_shaping_kappa(1e-9, th);
        assert!(k.abs() < 1e-8 && dk.abs() < 1e-6, "{k} {dk}");
        for i in 1..100 {
            let c = c1 * i as f64 / 100.0;
            let (k, dk) = thrust_shaping_kappa(c, th);
            let fd = (thrust_shaping_kappa(c + 1e-7, th).0 - thrust_shaping_kappa(c - 1e-7, th).0)
                / 2e-7;
            assert!((0.0..=1.0).contains(&k) && dk >= 0.0 && (dk - fd).abs() < 1e-6);
        }
    }

    #[test]
    fn the_integrator_is_held_while_the_attitude_error_is_large_and_runs_otherwise() {
        let r = paper_reference(0.0);
        let x = upside_down().x;
        let mut held = recovery_gains(45.0, None);
        let mut paper = paper_controller();
        let out = held.step(&x, &r, 0.01);
        assert!(so3::angle(&out.diag.r_e) > 45f64.to_radians());
        assert!(out.diag.integrator_held);
        assert_eq!(held.integrator(), IntegratorState::zero());
        let (_, d) = held.evaluate(&x, &r, &IntegratorState::zero());
        assert_eq!(d, IntegratorState::zero(), "held: no integrator dynamics");
        // The paper's law integrates from the same state.
        assert!(!paper.step(&x, &r, 0.01).diag.integrator_held);
        assert_ne!(paper.integrator(), IntegratorState::zero());
        // Aligned: the held law integrates exactly as the paper's.
        let mut aligned = x;
        aligned.r = r.r_r * out.diag.r_d;
        let (mut a, mut b) = (recovery_gains(45.0, None), paper_controller());
        let (oa, ob) = (a.step(&aligned, &r, 0.01), b.step(&aligned, &r, 0.01));
        assert!(!oa.diag.integrator_held);
        assert_eq!(oa.wrench, ob.wrench);
        assert_eq!(a.integrator(), b.integrator());
        assert_ne!(a.integrator(), IntegratorState::zero());
    }

    /// Remark 11 survives both: from upside down, with the hold and the shaping,
    /// `|u| < u_bound` and `f ≥ f_r − m̂ u_bound > 0` along the whole recovery, and it converges.
    #[test]
    fn a_held_and_shaped_recovery_keeps_u_bounded_and_the_thrust_above_its_floor() {
        let ctrl = recovery_gains(45.0, Some(30.0));
        let cl = ClosedLoop {
            ctrl,
            traj: &PaperTrajectory,
            body: Body::new(M_HAT, j_paper()),
        };
        let (mut u_max, mut f_margin, mut held) = (0.0_f64, f64::INFINITY, 0usize);
        let end = cl.run(upside_down(), 2e-3, 40_000, |s, out| {
            u_max = u_max.max(out.diag.u.norm());
            let f_lo = cl.reference(s.t).f_r - M_HAT * ctrl.u_bound();
            f_margin = f_margin.min(out.wrench.f - f_lo);
            held += usize::from(out.diag.integrator_held);
        });
        let eps = epsilon(&end.x, &cl.reference(end.t));
        eprintln!(
            "held+shaped recovery: max |u| {u_max:.3} < {:.3}, min f − f_lo {f_margin:.2e} N, {held} held steps, eps at 80 s {eps:.2e}",
            ctrl.u_bound()
        );
        assert!(u_max < ctrl.u_bound());
        assert!(f_margin > -1e-9);
        assert!(held > 100, "the hold engaged in {held} steps");
        assert!(eps < 1e-4, "{eps:e}");
    }

    #[test]
    fn closed_loop_attitude_error_follows_the_designed_dynamics() {
        // (20) must give R_e' = R_e S(ω_e) and J ω_e' = −K_ω ω_e + K_R Σ k_i (e_i × R_eᵀ e_i).
        let h = 1e-4;
        let ctrl = paper_controller();
        let rec = record(ctrl, &PaperTrajectory, start(), h, 3.0);
        let (j, g) = (ctrl.j_hat(), ctrl.gains());
        let (mut worst, mut worst_r) = (0.0_f64, 0.0_f64);
        for i in 1..rec.len() - 1 {
            let (m, c, p) = (&rec[i - 1], &rec[i], &rec[i + 1]);
            let omega_e_dot = (p.omega_e - m.omega_e) / (2.0 * h);
            let terms = [
                j * omega_e_dot,
                g.k_omega * c.omega_e,
                g.k_r * attitude_torque_term(&g.k, &c.r_e),
            ];
            let residual = terms[0] + terms[1] - terms[2];
            let scale = terms.iter().map(|x| x.norm()).sum::<f64>();
            worst = worst.max(residual.norm() / scale);
            let r_e_dot = (p.r_e - m.r_e) / (2.0 * h);
            let omega_fd = vee(&(c.r_e.transpose() * r_e_dot));
            worst_r = worst_r.max((omega_fd - c.omega_e).norm() / c.omega_e.norm().max(1e-3));
        }
        eprintln!(
            "attitude error dynamics: relative residual {worst:.2e}, R_e' residual {worst_r:.2e}"
        );
        assert!(worst < 1e-5 && worst_r < 1e-5, "{worst:e} {worst_r:e}");
        // And the attitude error actually decays (Theorem 4).
        let last = rec.last().expect("non-empty");
        assert!(so3::angle(&last.r_e) < 1e-3 && so3::angle(&rec[0].r_e) > 1.0);
    }

    #[test]
    fn thrust_and_torque_are_invariant_to_a_rotation_of_the_world_about_gravity() {
        let q = so3::rot_z(std::f64::consts::FRAC_PI_2);
        let mut gains = LefeberGains::paper(&j_paper());
        gains.k_nu = Matrix3::from_diagonal(&Vector3::new(1.5, 2.5, 2.0));
        let law = LefeberController::new(gains, M_HAT, j_paper(), G).expect("valid");
        let (df, dtau) = twin_run(law, law, &q);
        eprintln!("lefeber, anisotropic K_nu: max |df| = {df:.2e} N, max |dtau| = {dtau:.2e} N m");
        assert!(df <= 1e-9 && dtau <= 1e-9, "{df:e} {dtau:e}");
    }

    #[test]
    fn integrator_states_rotate_with_the_world_frame() {
        let q = so3::rot_z(1.1);
        let (mut law, mut twin) = (paper_controller(), paper_controller());
        let x = PaperTrajectory::vehicle_initial_state();
        for k in 0..200 {
            let r = paper_reference(k as f64 * 0.01);
            law.step(&x, &r, 0.01);
            twin.step(&x.rotated(&q), &r.rotated(&q), 0.01);
        }
        let (a, b) = (law.integrator(), twin.integrator());
        assert!(a.p_big.norm() > 0.1);
        assert!((q * a.p_big - b.p_big).norm() < 1e-12 && (q * a.p - b.p).norm() < 1e-12);
        law.reset();
        assert_eq!(law.integrator(), IntegratorState::zero());
    }

    #[test]
    fn u_bound_of_the_paper_gains_is_below_the_thrust_margin_of_the_paper_reference() {
        let law = paper_controller();
        let bound = law.u_bound();
        let two_pi = 2.0 * std::f64::consts::PI;
        let feas = crate::flatness::check_feasibility(
            &PaperTrajectory,
            0.0,
            two_pi,
            1e-3,
            M_HAT,
            &j_paper(),
            G,
            1.0,
        )
        .expect("feasible");
        let limit = feas.f_r_min / M_HAT;
        eprintln!(
            "u_bound = {bound:.4} m/s^2, f_r_min = {:.4} N, f_r_min / m_hat = {limit:.4} m/s^2",
            feas.f_r_min
        );
        assert!((feas.f_r_min - 4.26).abs() < 0.01);
        assert!(bound.is_finite() && bound < limit);
        // k_rho + |K_nu| + |K_P| = 5.0, plus γ |K_P| with γ > 1 (DC gain 1, and h changes sign).
        assert!(bound > 5.4);
        assert!(check_remark11(bound, feas.f_r_min, M_HAT).is_ok());
        let err = check_remark11(bound, 2.0, M_HAT).expect_err("too little thrust margin");
        assert!(err.to_string().contains("Remark 11"));
        let mut gains = *law.gains();
        gains.sigma = Sigma::Identity;
        let unbounded = LefeberController::new(gains, M_HAT, j_paper(), G).expect("valid");
        assert_eq!(unbounded.u_bound(), f64::INFINITY);
        assert!(check_remark11(unbounded.u_bound(), feas.f_r_min, M_HAT).is_err());
        gains.sigma = Sigma::Saturating;
        gains.integral = false;
        let no_integral = LefeberController::new(gains, M_HAT, j_paper(), G).expect("valid");
        assert!((no_integral.u_bound() - 4.6).abs() < 1e-12);
    }

    /// ε of (8).
    fn epsilon(x: &RigidBodyState, r: &ReferenceSample) -> f64 {
        crate::law::epsilon(x, &r.rho_r[0], &r.r_r, &r.nu_r, &r.omega_r)
    }

    #[test]
    fn paper_scenario_reproduces_the_reference_numbers() {
        // m = 0.456 kg, m̂ = 0.48 kg, ideal sensing and actuation, 30 s (math doc, Section VII).
        let ctrl = paper_controller();
        let cl = ClosedLoop {
            ctrl,
            traj: &PaperTrajectory,
            body: Body::new(M_TRUE, j_paper()),
        };
        let (mut f_min, mut f_max, mut fd3_min, mut u_max) =
            (f64::INFINITY, 0.0_f64, 1.0_f64, 0.0_f64);
        let (mut tau_max, mut t_tau_max) = (0.0_f64, 0.0);
        let mut att_err_late = 0.0_f64;
        let end = cl.run(start(), 1e-3, 30_000, |s, out| {
            if s.t > 20.0 {
                att_err_late = att_err_late.max(so3::angle(&out.diag.r_e));
            }
            f_min = f_min.min(out.wrench.f);
            f_max = f_max.max(out.wrench.f);
            fd3_min = fd3_min.min(out.diag.f_d.z);
            u_max = u_max.max(out.diag.u.norm());
            if out.wrench.tau.norm() > tau_max {
                tau_max = out.wrench.tau.norm();
                t_tau_max = s.t;
            }
        });
        let r_end = cl.reference(end.t);
        let err = (r_end.rho_r[0] - end.x.rho).norm();
        let eps = epsilon(&end.x, &r_end);
        eprintln!(
            "paper run: f in [{f_min:.3}, {f_max:.3}] N, max|tau| {tau_max:.4} N m at t = {t_tau_max}, \
             min f_d3 {fd3_min:.4}, max|u| {u_max:.3} (bound {:.3}), at 30 s |rho_r - rho| = {err:.4} m, eps = {eps:.4}",
            ctrl.u_bound()
        );
        assert!((f_min - 3.78).abs() < 0.02 && (f_max - 5.80).abs() < 0.02);
        assert!((tau_max - 0.069).abs() < 0.001 && t_tau_max == 0.0);
        assert!((fd3_min - 0.95).abs() < 0.01);
        assert!((err - 0.029).abs() < 0.002 && (eps - 0.063).abs() < 0.003);
        assert!(u_max < ctrl.u_bound());
        // With m̂ ≠ m, ω_d, ω_d' are model-based: a residual |log R_e| of about 0.004° remains.
        eprintln!(
            "max |log R_e| over t > 20 s: {:.5} deg",
            att_err_late.to_degrees()
        );
        assert!(att_err_late.to_degrees() > 0.001 && att_err_late.to_degrees() < 0.01);
    }

    #[test]
    fn errors_converge_to_zero_with_the_model_mass() {
        let ctrl = paper_controller();
        let cl = ClosedLoop {
            ctrl,
            traj: &PaperTrajectory,
            body: Body::new(M_HAT, j_paper()),
        };
        let end = cl.run(start(), 2e-3, 20_000, |_, _| {});
        let eps = epsilon(&end.x, &cl.reference(end.t));
        eprintln!("model-matched run: eps at 40 s = {eps:.2e}");
        assert!(eps < 1e-6, "{eps:e}");
    }

    /// Mean NED z of ρ_r − ρ over the last `periods` whole 2π periods of a `duration` s run.
    fn mean_altitude_offset(integral: bool, duration: f64, periods: f64) -> f64 {
        let mut gains = LefeberGains::paper(&j_paper());
        gains.integral = integral;
        let ctrl = LefeberController::new(gains, M_HAT, j_paper(), G).expect("valid");
        let cl = ClosedLoop {
            ctrl,
            traj: &PaperTrajectory,
            body: Body::new(M_TRUE, j_paper()),
        };
        let h = 2e-3;
        let t_from = duration - periods * 2.0 * std::f64::consts::PI;
        let (mut sum, mut count) = (0.0, 0usize);
        cl.run(start(), h, (duration / h).round() as usize, |s, out| {
            if s.t >= t_from {
                // ρ_r − ρ = R_r ρ_e.
                sum += (cl.reference(s.t).r_r * out.diag.rho_e).z;
                count += 1;
            }
        });
        sum / count as f64
    }

    #[test]
    fn integral_action_removes_altitude_offset() {
        let without = mean_altitude_offset(false, 60.0, 3.0);
        let with = mean_altitude_offset(true, 60.0, 3.0);
        // Without: k_ρ σ(x) = g (1 − m/m̂) gives x ≈ 0.192 m above the reference.
        let s = G * (1.0 - M_TRUE / M_HAT) / 2.6;
        let x = s / (1.0 - s * s).sqrt();
        eprintln!(
            "mean altitude offset: without integral {without:.4} m (predicted {x:.4}), with {with:.4} m"
        );
        assert!((without - x).abs() < 0.01 * x, "{without} vs {x}");
        assert!(with.abs() < 0.01 && with.abs() < 0.05 * without, "{with}");
    }

    #[test]
    fn non_finite_input_gives_a_flagged_safe_output_and_freezes_the_integrators() {
        let mut law = paper_controller();
        let r = paper_reference(0.0);
        let x = PaperTrajectory::vehicle_initial_state();
        law.step(&x, &r, 0.01);
        let before = law.integrator();
        let mut bad = x;
        bad.omega.y = f64::NAN;
        let out = law.step(&bad, &r, 0.01);
        assert!(out.diag.input_invalid && out.wrench.is_finite() && out.wrench.f > 0.0);
        assert_eq!(law.integrator(), before);
        let out = law.step(&x, &r, f64::NAN);
        assert!(!out.diag.input_invalid && out.wrench.is_finite());
        assert_eq!(law.integrator(), before);
    }

    #[test]
    fn thrust_pointing_straight_up_in_the_reference_frame_is_flagged() {
        // σ = identity and a vehicle 10 m above a hover reference: u = −(K_P + k_ρ) ρ_e
        // overwhelms f_r / m̂ and T points along −e3, where Rmin is singular.
        let mut gains = LefeberGains::paper(&j_paper());
        gains.sigma = Sigma::Identity;
        let law = LefeberController::new(gains, M_HAT, j_paper(), G).expect("valid");
        let hover = crate::reference::Hover {
            position: Vector3::zeros(),
        };
        let r =
            crate::flatness::reference_sample(&hover.flat_output(0.0), 0.0, M_HAT, &j_paper(), G)
                .expect("ok");
        let x = RigidBodyState {
            rho: Vector3::new(0.0, 0.0, -10.0),
            ..RigidBodyState::at_rest()
        };
        let (out, _) = law.evaluate(&x, &r, &IntegratorState::zero());
        assert!(out.diag.thrust_floor_hit && out.wrench.is_finite());
        // The same state with the saturating σ is fine (Remark 11).
        let (ok, _) = paper_controller().evaluate(&x, &r, &IntegratorState::zero());
        assert!(!ok.diag.thrust_floor_hit && ok.diag.f_d.z > 0.0);
    }
}
