//! The `[controller]` table: which law, the nominal model it uses and its
//! gains, parsed strictly and validated into typed parameters.
//!
//! ```toml
//! [controller]
//! kind = "lefeber"              # or "lee"
//! mass_kg = 0.48                # m̂ (the paper's m_r: 5 % above the true 0.456 kg)
//! inertia_kg_m2 = [0.0022, 0.0025, 0.0045]
//! gravity_m_s2 = 9.81
//! integral = true               # P_e, p_e of (13)
//! sigma = "saturating"          # or "identity"
//!
//! [controller.lefeber]          # diagonals; K_ω = diag(k_omega_per_inertia) J, K_R = diag(k_r_per_inertia) J
//! k_pp = [0.4, 0.4, 0.4]
//! k_pi = [1.0, 1.0, 1.0]
//! k_rho = 2.6
//! k_nu = [2.0, 2.0, 2.0]
//! k_omega_per_inertia = [30.0, 30.0, 30.0]
//! k_r_per_inertia = [70.0, 70.0, 70.0]
//! k = [0.9, 1.0, 1.1]
//! integrator_hold_deg = 180     # anti-windup: hold P_e, p_e while |log R_e| > this (180: never)
//! thrust_shaping_deg = 0        # recovery thrust shaping: full |T| within this angle (0: off)
//! thrust_shaping_floor_n = 0    # the shaped thrust's floor, N (0: Remark 11's f_r − m̂ u_bound)
//!
//! [controller.lee]              # k_x = diag(k_x_per_mass) m̂, …, k_R = diag(k_r_per_inertia) J
//! k_x_per_mass = [3.0, 3.0, 3.0]
//! k_v_per_mass = [2.0, 2.0, 2.0]
//! k_r_per_inertia = [140.0, 140.0, 140.0]
//! k_omega_per_inertia = [30.0, 30.0, 30.0]
//! ```
//!
//! The defaults are the paper's (Section VII). The Lee defaults match the
//! linearisation of the paper's law (see [`LeeGains::matched`]), so the two
//! baselines fly the paper scenario with the same small-error dynamics.
//! `integral` and `sigma` apply to the paper's law only.

use nalgebra::{Matrix3, Vector3};
use se3_core::STANDARD_GRAVITY;
use serde::Deserialize;

use crate::any::AnyController;
use crate::lee::{LeeController, LeeGains};
use crate::lefeber::{LefeberController, LefeberGains, Sigma};
use crate::validate::{ConfigError, diagonal_gain, validate_distinct_positive, validate_positive};

/// Which law flies.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerKind {
    /// The paper's almost-global law.
    #[default]
    Lefeber,
    /// Lee, Leok, McClamroch (2010), the baseline.
    Lee,
}

/// `[controller.lefeber]`: gain diagonals (defaults: the paper's).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LefeberConfig {
    /// `K_P` diagonal, 1/s² (default [0.4; 3]).
    pub k_pp: [f64; 3],
    /// `K_p` diagonal, 1/s (default [1; 3]).
    pub k_pi: [f64; 3],
    /// `k_ρ`, m/s² (default 2.6).
    pub k_rho: f64,
    /// `K_ν` diagonal, m/s² (default [2; 3]).
    pub k_nu: [f64; 3],
    /// `K_ω = diag(v) J`, 1/s (default [30; 3]).
    pub k_omega_per_inertia: [f64; 3],
    /// `K_R = diag(v) J`, 1/s² (default [70; 3]).
    pub k_r_per_inertia: [f64; 3],
    /// `(k1, k2, k3)`, distinct and positive (default [0.9, 1, 1.1]).
    pub k: [f64; 3],
    /// Anti-windup: the integrator states `P_e, p_e` are held while the attitude error
    /// `|log R_e|` exceeds this angle, degrees in (0, 180] (default 180: never, the paper's law).
    pub integrator_hold_deg: f64,
    /// Thrust shaping during a recovery, degrees in [0, 90): while the thrust axis is
    /// more than this angle away from `f_d`, the thrust falls smoothly from `|T|` towards
    /// the floor `f_r − m̂ u_bound`, reached at 90° (default 0: off, `f = |T|` as in (16)).
    pub thrust_shaping_deg: f64,
    /// The floor the shaped thrust falls to, N (> 0): `min(this, f_r − m̂ u_bound)`
    /// (default 0: Remark 11's floor `f_r − m̂ u_bound`).
    pub thrust_shaping_floor_n: f64,
}

impl Default for LefeberConfig {
    fn default() -> Self {
        Self {
            k_pp: [0.4; 3],
            k_pi: [1.0; 3],
            k_rho: 2.6,
            k_nu: [2.0; 3],
            k_omega_per_inertia: [30.0; 3],
            k_r_per_inertia: [70.0; 3],
            k: [0.9, 1.0, 1.1],
            integrator_hold_deg: 180.0,
            thrust_shaping_deg: 0.0,
            thrust_shaping_floor_n: 0.0,
        }
    }
}

/// `[controller.lee]`: gain diagonals (defaults: matched to the paper's law, see [`LeeGains::matched`]).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LeeConfig {
    /// `k_x = diag(v) m̂`, 1/s² (default [3; 3]).
    pub k_x_per_mass: [f64; 3],
    /// `k_v = diag(v) m̂`, 1/s (default [2; 3]).
    pub k_v_per_mass: [f64; 3],
    /// `k_R = diag(v) J`, 1/s² (default [140; 3]).
    pub k_r_per_inertia: [f64; 3],
    /// `k_Ω = diag(v) J`, 1/s (default [30; 3]).
    pub k_omega_per_inertia: [f64; 3],
}

impl Default for LeeConfig {
    fn default() -> Self {
        Self {
            k_x_per_mass: [3.0; 3],
            k_v_per_mass: [2.0; 3],
            k_r_per_inertia: [140.0; 3],
            k_omega_per_inertia: [30.0; 3],
        }
    }
}

/// The paper's nominal mass `m̂ = m_r`, kg.
pub const PAPER_MASS_KG: f64 = 0.48;
/// The paper's inertia diagonal, kg m².
pub const PAPER_INERTIA_KG_M2: [f64; 3] = [0.0022, 0.0025, 0.0045];

/// `[controller]` (defaults: the paper's controller, Section VII).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// `"lefeber"` (default) or `"lee"`.
    pub kind: ControllerKind,
    /// Nominal mass `m̂` used by the controller and the reference, kg (default 0.48).
    pub mass_kg: f64,
    /// Diagonal of the nominal inertia `J`, kg m² (default [0.0022, 0.0025, 0.0045]).
    pub inertia_kg_m2: [f64; 3],
    /// m/s² (default 9.81).
    pub gravity_m_s2: f64,
    /// Integral action `P_e, p_e` (default true; paper's law only).
    pub integral: bool,
    /// σ1 = σ2 = σ3: `"saturating"` (default) or `"identity"` (paper's law only).
    pub sigma: Sigma,
    /// Between the estimate's first attitude and its first position fix, step the law as
    /// if position and velocity were on the reference (command flag `ATTITUDE_ONLY`)
    /// instead of holding `m̂ g` and zero torque (`HOLD`). Default false: it shortens the
    /// typical recovery through the stack but makes some starts within a few degrees of
    /// upside down worse (README, "Flying the attitude before the first fix").
    pub attitude_before_fix: bool,
    pub lefeber: LefeberConfig,
    pub lee: LeeConfig,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            kind: ControllerKind::Lefeber,
            mass_kg: PAPER_MASS_KG,
            inertia_kg_m2: PAPER_INERTIA_KG_M2,
            gravity_m_s2: STANDARD_GRAVITY,
            integral: true,
            sigma: Sigma::Saturating,
            attitude_before_fix: false,
            lefeber: LefeberConfig::default(),
            lee: LeeConfig::default(),
        }
    }
}

impl ControllerConfig {
    /// `"lefeber"` or `"lee"`.
    pub fn kind_name(&self) -> &'static str {
        match self.kind {
            ControllerKind::Lefeber => "lefeber",
            ControllerKind::Lee => "lee",
        }
    }

    /// The validated nominal mass `m̂`, kg.
    pub fn m_hat(&self) -> Result<f64, ConfigError> {
        validate_positive("controller.mass_kg", self.mass_kg)
    }

    /// The validated gravity, m/s².
    pub fn g(&self) -> Result<f64, ConfigError> {
        validate_positive("controller.gravity_m_s2", self.gravity_m_s2)
    }

    /// The validated nominal inertia `J = diag(inertia_kg_m2)`, kg m².
    pub fn j_hat(&self) -> Result<Matrix3<f64>, ConfigError> {
        diagonal_gain("controller.inertia_kg_m2", self.inertia_kg_m2)
    }

    /// The paper's law's gains.
    pub fn lefeber_gains(&self) -> Result<LefeberGains, ConfigError> {
        let c = &self.lefeber;
        let j = self.j_hat()?;
        let k_rho = validate_positive("controller.lefeber.k_rho", c.k_rho)?;
        validate_distinct_positive("controller.lefeber.k", &c.k)?;
        if !(c.integrator_hold_deg > 0.0 && c.integrator_hold_deg <= 180.0) {
            return Err(ConfigError::Invalid {
                field: "controller.lefeber.integrator_hold_deg".into(),
                message: format!("must be in (0, 180] degrees, got {}", c.integrator_hold_deg),
            });
        }
        if !(c.thrust_shaping_deg >= 0.0 && c.thrust_shaping_deg < 90.0) {
            return Err(ConfigError::Invalid {
                field: "controller.lefeber.thrust_shaping_deg".into(),
                message: format!(
                    "must be in [0, 90) degrees (0: off), got {}",
                    c.thrust_shaping_deg
                ),
            });
        }
        if !(c.thrust_shaping_floor_n >= 0.0 && c.thrust_shaping_floor_n.is_finite()) {
            return Err(ConfigError::Invalid {
                field: "controller.lefeber.thrust_shaping_floor_n".into(),
                message: format!(
                    "must be a positive force in N (0: Remark 11's floor), got {}",
                    c.thrust_shaping_floor_n
                ),
            });
        }
        Ok(LefeberGains {
            k_pp: diagonal_gain("controller.lefeber.k_pp", c.k_pp)?,
            k_pi: diagonal_gain("controller.lefeber.k_pi", c.k_pi)?,
            k_rho,
            k_nu: diagonal_gain("controller.lefeber.k_nu", c.k_nu)?,
            k_omega: diagonal_gain(
                "controller.lefeber.k_omega_per_inertia",
                c.k_omega_per_inertia,
            )? * j,
            k_r: diagonal_gain("controller.lefeber.k_r_per_inertia", c.k_r_per_inertia)? * j,
            k: Vector3::from(c.k),
            sigma: self.sigma,
            integral: self.integral,
            integrator_hold_rad: if c.integrator_hold_deg >= 180.0 {
                std::f64::consts::PI
            } else {
                c.integrator_hold_deg.to_radians()
            },
            thrust_shaping_rad: (c.thrust_shaping_deg > 0.0)
                .then(|| c.thrust_shaping_deg.to_radians()),
            thrust_shaping_floor_n: if c.thrust_shaping_floor_n > 0.0 {
                c.thrust_shaping_floor_n
            } else {
                f64::INFINITY
            },
        })
    }

    /// The Lee law's gains.
    pub fn lee_gains(&self) -> Result<LeeGains, ConfigError> {
        let c = &self.lee;
        let (m, j) = (self.m_hat()?, self.j_hat()?);
        Ok(LeeGains {
            k_x: diagonal_gain("controller.lee.k_x_per_mass", c.k_x_per_mass)? * m,
            k_v: diagonal_gain("controller.lee.k_v_per_mass", c.k_v_per_mass)? * m,
            k_r: diagonal_gain("controller.lee.k_r_per_inertia", c.k_r_per_inertia)? * j,
            k_omega: diagonal_gain("controller.lee.k_omega_per_inertia", c.k_omega_per_inertia)?
                * j,
        })
    }

    /// The paper's law, whatever `kind` says.
    pub fn build_lefeber(&self) -> Result<LefeberController, ConfigError> {
        LefeberController::new(
            self.lefeber_gains()?,
            self.m_hat()?,
            self.j_hat()?,
            self.g()?,
        )
    }

    /// The Lee law, whatever `kind` says.
    pub fn build_lee(&self) -> Result<LeeController, ConfigError> {
        LeeController::new(self.lee_gains()?, self.m_hat()?, self.j_hat()?, self.g()?)
    }

    /// Validates everything and builds the law selected by `kind`.
    pub fn build(&self) -> Result<AnyController, ConfigError> {
        // Validate both tables so a typo in the unused one is not silently kept.
        let lefeber = self.build_lefeber()?;
        let lee = self.build_lee()?;
        Ok(match self.kind {
            ControllerKind::Lefeber => AnyController::Lefeber(lefeber),
            ControllerKind::Lee => AnyController::Lee(lee),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::law::TrackingController;

    fn parse(text: &str) -> Result<ControllerConfig, String> {
        toml::from_str::<ControllerConfig>(text).map_err(|e| e.to_string())
    }

    fn build_error(text: &str) -> String {
        match parse(text).expect("parses").build() {
            Ok(_) => panic!("{text:?} was accepted"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn empty_table_is_the_papers_controller() {
        let c = parse("").expect("parses");
        assert_eq!(c, ControllerConfig::default());
        let AnyController::Lefeber(law) = c.build().expect("valid") else {
            panic!("default is lefeber")
        };
        let j = Matrix3::from_diagonal(&Vector3::from(PAPER_INERTIA_KG_M2));
        assert_eq!(*law.gains(), LefeberGains::paper(&j));
        assert_eq!(law.m_hat(), 0.48);
        let lee = parse("kind = \"lee\"")
            .expect("parses")
            .build()
            .expect("valid");
        assert_eq!(lee.name(), "lee");
    }

    #[test]
    fn unknown_keys_are_refused_with_their_name() {
        let err = parse("mass = 0.5").expect_err("unknown key");
        assert!(err.contains("mass"), "{err}");
        let err = parse("[lefeber]\nk_p = [1.0, 1.0, 1.0]").expect_err("unknown nested key");
        assert!(err.contains("k_p"), "{err}");
        let err = parse("sigma = \"tanh\"").expect_err("unknown sigma");
        assert!(err.contains("tanh"), "{err}");
    }

    #[test]
    fn equal_k_entries_are_refused() {
        let err = build_error("[lefeber]\nk = [1.0, 1.0, 1.1]");
        assert_eq!(
            err,
            "controller.lefeber.k must have distinct entries, got [1, 1, 1.1]"
        );
    }

    #[test]
    fn negative_mass_is_refused() {
        assert_eq!(
            build_error("mass_kg = -1.0"),
            "controller.mass_kg must be positive, got -1"
        );
    }

    #[test]
    fn non_positive_definite_inertia_is_refused() {
        let err = build_error("inertia_kg_m2 = [0.0022, 0.0, 0.0045]");
        assert!(
            err.starts_with("controller.inertia_kg_m2 must be symmetric positive definite"),
            "{err}"
        );
        // Through the typed constructor too.
        let j = Matrix3::new(0.002, 0.003, 0.0, 0.003, 0.002, 0.0, 0.0, 0.0, 0.004); // eigenvalue -0.001
        let err = LefeberController::new(LefeberGains::paper(&j), 0.48, j, 9.81)
            .expect_err("indefinite J");
        assert!(
            err.to_string()
                .starts_with("controller.inertia_kg_m2 must be symmetric positive definite")
        );
    }

    #[test]
    fn bad_gains_are_refused_with_their_field() {
        for (text, field) in [
            (
                "[lefeber]\nk_nu = [2.0, -2.0, 2.0]",
                "controller.lefeber.k_nu",
            ),
            ("[lefeber]\nk_rho = 0.0", "controller.lefeber.k_rho"),
            (
                "[lefeber]\nintegrator_hold_deg = 0.0",
                "controller.lefeber.integrator_hold_deg",
            ),
            (
                "[lefeber]\nthrust_shaping_deg = 90.0",
                "controller.lefeber.thrust_shaping_deg",
            ),
            (
                "[lefeber]\nthrust_shaping_deg = nan",
                "controller.lefeber.thrust_shaping_deg",
            ),
            (
                "[lefeber]\nthrust_shaping_floor_n = -1.0",
                "controller.lefeber.thrust_shaping_floor_n",
            ),
            ("[lefeber]\nk = [0.9, 1.0, -1.1]", "controller.lefeber.k"),
            (
                "[lee]\nk_x_per_mass = [3.0, 0.0, 3.0]",
                "controller.lee.k_x_per_mass",
            ),
            ("gravity_m_s2 = nan", "controller.gravity_m_s2"),
        ] {
            let err = build_error(text);
            assert!(err.starts_with(field), "{text:?}: {err}");
        }
        let j = Matrix3::from_diagonal(&Vector3::from(PAPER_INERTIA_KG_M2));
        let mut gains = LefeberGains::paper(&j);
        gains.k_nu[(0, 1)] = 0.5; // not symmetric
        let err = LefeberController::new(gains, 0.48, j, 9.81).expect_err("asymmetric K_nu");
        assert!(
            err.to_string()
                .starts_with("controller.lefeber.k_nu must be symmetric positive definite"),
            "{err}"
        );
    }
}
