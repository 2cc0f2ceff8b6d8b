//! Reference trajectories: flat outputs `ρ_r(t)` (NED, m) with their time
//! derivatives up to the snap, and an optional heading `ψ_r(t)`, all analytic.
//!
//! The flatness map (7) in [`crate::flatness`] turns a [`FlatOutput`] into the
//! full reference (`R_r`, `ν_r`, `ω_r`, `f_r`, `τ_r`); `ω_r` needs the jerk and
//! `ω_r'` (hence `τ_r`) the snap, so every trajectory here returns `ρ_r` and its
//! first four derivatives in closed form (no numerical differentiation).
//!
//! | kind        | type               | `ρ_r(t)`                                         | `ψ_r(t)`            |
//! |-------------|--------------------|--------------------------------------------------|---------------------|
//! | `paper`     | [`PaperTrajectory`]| `[cos t, sin t, 1.5 + sin t]` (Section VII)      | 0                   |
//! | `hover`     | [`Hover`]          | constant                                         | 0                   |
//! | `circle`    | [`Circle`]         | `c + r [cos ωt, sin ωt, 0]`, `ω = 2π / period`   | fixed or tangent    |
//! | `lissajous` | [`Lissajous`]      | `c_i + a_i sin(w_i t + φ_i)` per axis            | 0                   |
//! | `waypoints` | [`PiecewisePolynomial`] | minimum snap through the waypoints, from rest | given per waypoint |
//! | `commander` | [`crate::schedule::IntentSchedule`] | the commander's uploads at run time (missions) | per upload |
//!
//! [`ReferenceConfig`] is the `[reference]` table of a scenario file
//! (`kind = "paper"` by default); [`ReferenceConfig::build`] validates it.

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{Matrix3, Vector3};
use se3_core::{RigidBodyState, so3};
use serde::Deserialize;

pub use crate::flat_output::{FlatOutput, Trajectory};
use crate::trajectory::{PiecewisePolynomial, Segment, Timing, Waypoint, min_snap};
use crate::validate::{ConfigError, fmt_vec, validate_positive};

/// The k-th derivative of `sin(w t + φ)`: `w^k sin(w t + φ + k π/2)`.
fn sin_derivative(w: f64, t: f64, phase: f64, k: i32) -> f64 {
    w.powi(k) * (w * t + phase + f64::from(k) * FRAC_PI_2).sin()
}

/// The paper's printed initial attitude (Section VII), by rows. It is not a rotation
/// (det 0.976): [`PaperTrajectory::vehicle_initial_state`] and the scenario's
/// `[initial] attitude_rows` project it onto SO(3).
pub const PAPER_PRINTED_ATTITUDE: [[f64; 3]; 3] = [
    [-0.25, -0.433, 0.866],
    [0.533, -0.808, -0.25],
    [0.808, 0.34, 0.433],
];

/// The paper's reference `ρ_r(t) = [cos t, sin t, 1.5 + sin t]` m (Section VII), `ψ_r = 0`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PaperTrajectory;

impl PaperTrajectory {
    /// The paper's initial vehicle state (Section VII): `ρ = [-1, 0.7, 4]`,
    /// `ν = [0.1, -0.8, 0.7]`, `ω = [-1, 0.3, -2]`, and the nearest rotation
    /// (polar projection, orthonormal to round-off) of the printed initial
    /// attitude, which is not a rotation (see the math doc).
    pub fn vehicle_initial_state() -> RigidBodyState {
        let printed = Matrix3::from_fn(|i, j| PAPER_PRINTED_ATTITUDE[i][j]);
        // The math doc's 9-digit projection, used only if the SVD were to fail.
        let projected = Matrix3::new(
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
        RigidBodyState {
            rho: Vector3::new(-1.0, 0.7, 4.0),
            r: so3::nearest_rotation(&printed).unwrap_or(projected),
            nu: Vector3::new(0.1, -0.8, 0.7),
            omega: Vector3::new(-1.0, 0.3, -2.0),
        }
    }
}

impl Trajectory for PaperTrajectory {
    fn flat_output(&self, t: f64) -> FlatOutput {
        let mut rho = [Vector3::zeros(); 5];
        for (k, r) in rho.iter_mut().enumerate() {
            let k = k as i32;
            // cos t = sin(t + π/2).
            let c = sin_derivative(1.0, t, FRAC_PI_2, k);
            let s = sin_derivative(1.0, t, 0.0, k);
            *r = Vector3::new(c, s, s);
        }
        rho[0].z += 1.5;
        FlatOutput { rho, psi: [0.0; 3] }
    }
}

/// Hold a fixed position (NED, m) with `ψ_r = 0`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hover {
    pub position: Vector3<f64>,
}

impl Trajectory for Hover {
    fn flat_output(&self, _t: f64) -> FlatOutput {
        let mut rho = [Vector3::zeros(); 5];
        rho[0] = self.position;
        FlatOutput { rho, psi: [0.0; 3] }
    }
}

/// Heading `ψ_r` of a [`Circle`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Heading {
    /// A constant heading, rad.
    Fixed(f64),
    /// The body x axis follows the horizontal velocity: `ψ_r = ωt + π/2`.
    Tangent,
}

/// A horizontal circle `ρ_r = center + radius [cos ωt, sin ωt, 0]`, `ω = 2π / period_s`
/// (counter-clockwise from North towards East, i.e. clockwise seen from above).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Circle {
    /// Centre, NED, m (the z component is the altitude: negative is up).
    pub center: Vector3<f64>,
    pub radius_m: f64,
    pub period_s: f64,
    pub heading: Heading,
}

impl Trajectory for Circle {
    fn flat_output(&self, t: f64) -> FlatOutput {
        let w = 2.0 * PI / self.period_s;
        let mut rho = [Vector3::zeros(); 5];
        for (k, r) in rho.iter_mut().enumerate() {
            let k = k as i32;
            let c = self.radius_m * sin_derivative(w, t, FRAC_PI_2, k);
            let s = self.radius_m * sin_derivative(w, t, 0.0, k);
            *r = Vector3::new(c, s, 0.0);
        }
        rho[0] += self.center;
        let psi = match self.heading {
            Heading::Fixed(psi) => [psi, 0.0, 0.0],
            // atan2(ρ_y', ρ_x') = atan2(cos ωt, -sin ωt) = ωt + π/2.
            Heading::Tangent => [w * t + FRAC_PI_2, w, 0.0],
        };
        FlatOutput { rho, psi }
    }
}

/// A Lissajous curve (a figure eight for `frequency_rad_s = [w, 2w, ·]`):
/// `ρ_r,i = center_i + amplitude_i sin(frequency_i t + phase_i)`, `ψ_r = 0`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lissajous {
    /// NED, m.
    pub center: Vector3<f64>,
    /// m.
    pub amplitude: Vector3<f64>,
    pub frequency_rad_s: Vector3<f64>,
    /// rad.
    pub phase: Vector3<f64>,
}

impl Trajectory for Lissajous {
    fn flat_output(&self, t: f64) -> FlatOutput {
        let mut rho = [Vector3::zeros(); 5];
        for (k, r) in rho.iter_mut().enumerate() {
            *r = Vector3::from_fn(|i, _| {
                self.amplitude[i]
                    * sin_derivative(self.frequency_rad_s[i], t, self.phase[i], k as i32)
            });
        }
        rho[0] += self.center;
        FlatOutput { rho, psi: [0.0; 3] }
    }
}

/// How a circle's heading is chosen in the configuration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadingKind {
    /// `ψ_r = heading_rad` (default 0).
    #[default]
    Fixed,
    /// `ψ_r` follows the velocity direction.
    Tangent,
}

fn default_circle_center() -> [f64; 3] {
    [0.0, 0.0, -1.5]
}
fn default_radius() -> f64 {
    1.0
}
fn default_period() -> f64 {
    2.0 * PI
}
fn default_amplitude() -> [f64; 3] {
    [1.0, 1.0, 0.0]
}
fn default_frequency() -> [f64; 3] {
    [0.5, 1.0, 0.0]
}

/// `[reference]`: which trajectory to track; `kind = "paper"` by default.
///
/// ```toml
/// [reference]
/// kind = "circle"
/// center_m = [0.0, 0.0, -1.5]   # NED: 1.5 m up
/// radius_m = 1.0
/// period_s = 6.283185307179586
/// heading = "tangent"           # or "fixed" (default) with heading_rad = 0.0
/// ```
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ReferenceConfig {
    /// The paper's `[cos t, sin t, 1.5 + sin t]` (a struct variant so that
    /// `deny_unknown_fields` also applies to it).
    Paper {},
    /// Hold `position_m` (NED, m; default the origin).
    Hover {
        #[serde(default)]
        position_m: [f64; 3],
    },
    /// A horizontal circle (defaults: centre [0, 0, -1.5] m, radius 1 m, period 2π s, fixed heading 0).
    Circle {
        #[serde(default = "default_circle_center")]
        center_m: [f64; 3],
        #[serde(default = "default_radius")]
        radius_m: f64,
        #[serde(default = "default_period")]
        period_s: f64,
        #[serde(default)]
        heading: HeadingKind,
        /// Only with `heading = "fixed"`; default 0.
        #[serde(default)]
        heading_rad: Option<f64>,
    },
    /// Per-axis sines (defaults: centre [0, 0, -1.5] m, amplitude [1, 1, 0] m,
    /// frequency [0.5, 1, 0] rad/s: a figure eight; phase 0).
    Lissajous {
        #[serde(default = "default_circle_center")]
        center_m: [f64; 3],
        #[serde(default = "default_amplitude")]
        amplitude_m: [f64; 3],
        #[serde(default = "default_frequency")]
        frequency_rad_s: [f64; 3],
        #[serde(default)]
        phase_rad: [f64; 3],
    },
    /// Minimum snap through `waypoints` from rest at `start_m` (default: the first waypoint,
    /// which is then the start, heading its `yaw_rad` or 0; otherwise heading 0), timed by
    /// `speed_m_s` and `acceleration_m_s2` or by `segment_durations_s` (one per move).
    ///
    /// ```toml
    /// [reference]
    /// kind = "waypoints"
    /// speed_m_s = 1.0            # or segment_durations_s = [3.0, 2.5]
    /// acceleration_m_s2 = 1.0
    /// [[reference.waypoints]]
    /// position_m = [0.0, 0.0, -1.5]
    /// hold_s = 1.0
    /// [[reference.waypoints]]
    /// position_m = [2.0, 0.0, -1.5]
    /// yaw_rad = 1.57
    /// [[reference.waypoints]]
    /// position_m = [2.0, 2.0, -2.0]
    /// ```
    Waypoints {
        waypoints: Vec<WaypointConfig>,
        #[serde(default)]
        start_m: Option<[f64; 3]>,
        #[serde(default)]
        speed_m_s: Option<f64>,
        #[serde(default)]
        acceleration_m_s2: Option<f64>,
        #[serde(default)]
        segment_durations_s: Option<Vec<f64>>,
    },
    /// The commander's uploads (`se3-commander` flies missions, `se3 cmd` sends requests):
    /// the controller starts disarmed (zero thrust) and flies each intent from its start
    /// time ([`crate::schedule`]). Only a stack with a commander flies it.
    Commander {},
}

/// One `[[reference.waypoints]]` entry.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaypointConfig {
    /// NED, m.
    pub position_m: [f64; 3],
    /// Heading there, rad (default: free).
    #[serde(default)]
    pub yaw_rad: Option<f64>,
    /// Velocity there, NED, m/s (default: free; on the last waypoint the final velocity).
    #[serde(default)]
    pub velocity_m_s: Option<[f64; 3]>,
    /// Time standing still there, s (default 0).
    #[serde(default)]
    pub hold_s: f64,
}

impl Default for ReferenceConfig {
    /// The paper's reference.
    fn default() -> Self {
        ReferenceConfig::Paper {}
    }
}

fn finite_vec(field: &str, v: [f64; 3]) -> Result<Vector3<f64>, ConfigError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(Vector3::from(v))
    } else {
        Err(ConfigError::NotFinite {
            field: field.to_string(),
            value: fmt_vec(&v),
        })
    }
}

/// `kind = "waypoints"`: validates the table and plans the minimum-snap trajectory from rest
/// at `t0 = 0`. Errors name the key (`reference.waypoints[i]…`).
fn waypoints_trajectory(
    entries: &[WaypointConfig],
    start_m: Option<[f64; 3]>,
    speed_m_s: Option<f64>,
    acceleration_m_s2: Option<f64>,
    durations: Option<&[f64]>,
) -> Result<PiecewisePolynomial, ConfigError> {
    let invalid = |field: &str, message: String| ConfigError::Invalid {
        field: field.to_string(),
        message,
    };
    let mut waypoints = Vec::with_capacity(entries.len());
    for (i, e) in entries.iter().enumerate() {
        let field = |key: &str| format!("reference.waypoints[{i}].{key}");
        let yaw = match e.yaw_rad {
            Some(y) if !y.is_finite() => {
                return Err(ConfigError::NotFinite {
                    field: field("yaw_rad"),
                    value: y.to_string(),
                });
            }
            y => y,
        };
        if !(e.hold_s.is_finite() && e.hold_s >= 0.0) {
            return Err(invalid(
                &field("hold_s"),
                format!("must be finite and not negative, got {}", e.hold_s),
            ));
        }
        waypoints.push(Waypoint {
            position: finite_vec(&field("position_m"), e.position_m)?,
            yaw,
            velocity: e
                .velocity_m_s
                .map(|v| finite_vec(&field("velocity_m_s"), v))
                .transpose()?,
            hold_s: e.hold_s,
        });
    }
    // Without start_m the first waypoint is the start: at rest, its hold first.
    let (start, start_yaw, start_hold, offset) = match start_m {
        Some(p) => (finite_vec("reference.start_m", p)?, 0.0, 0.0, 0),
        None => {
            let Some(first) = waypoints.first() else {
                return Err(invalid(
                    "reference.waypoints",
                    "is empty: give at least two waypoints (the first is the start), or start_m \
                     and one"
                        .into(),
                ));
            };
            if first.velocity.is_some() {
                return Err(invalid(
                    "reference.waypoints[0].velocity_m_s",
                    "is not allowed: without start_m the first waypoint is the start, at rest; \
                     remove it or give start_m"
                        .into(),
                ));
            }
            (first.position, first.yaw.unwrap_or(0.0), first.hold_s, 1)
        }
    };
    let moves = &waypoints[offset.min(waypoints.len())..];
    if moves.is_empty() {
        return Err(invalid(
            "reference.waypoints",
            "has only the start: give at least one more waypoint (or start_m)".into(),
        ));
    }
    let timing = match (speed_m_s, acceleration_m_s2, durations) {
        (Some(v), Some(a), None) => Timing::Limits {
            speed_m_s: validate_positive("reference.speed_m_s", v)?,
            acceleration_m_s2: validate_positive("reference.acceleration_m_s2", a)?,
        },
        (None, None, Some(d)) if d.len() == moves.len() => Timing::Durations(d),
        (None, None, Some(d)) => {
            return Err(invalid(
                "reference.segment_durations_s",
                format!(
                    "needs one duration per move, {} ({}), got {}",
                    moves.len(),
                    if offset == 1 {
                        "the first waypoint is the start"
                    } else {
                        "from start_m to each waypoint"
                    },
                    d.len()
                ),
            ));
        }
        _ => {
            return Err(invalid(
                "reference",
                "kind = \"waypoints\" needs either speed_m_s and acceleration_m_s2, or \
                 segment_durations_s"
                    .into(),
            ));
        }
    };
    let mut rest = Hover { position: start }.flat_output(0.0);
    rest.psi[0] = start_yaw;
    let planned = min_snap(start_hold, &rest, moves, &timing).map_err(|e| {
        invalid(
            "reference.waypoints",
            format!("cannot be flown: {}", e.renumbered(offset)),
        )
    })?;
    if start_hold == 0.0 {
        return Ok(planned);
    }
    let mut segments = vec![Segment::constant(&start, start_yaw, start_hold)];
    segments.extend_from_slice(planned.segments());
    PiecewisePolynomial::new(0.0, &segments).map_err(|e| {
        invalid(
            "reference.waypoints",
            format!("cannot be flown: {e} (the start's hold is a segment too)"),
        )
    })
}

impl ReferenceConfig {
    /// Validates the table and builds the trajectory.
    /// The reference comes from the commander at run time (`kind = "commander"`).
    pub fn is_commanded(&self) -> bool {
        matches!(self, ReferenceConfig::Commander {})
    }

    pub fn build(&self) -> Result<Box<dyn Trajectory>, ConfigError> {
        Ok(match *self {
            ReferenceConfig::Waypoints {
                ref waypoints,
                start_m,
                speed_m_s,
                acceleration_m_s2,
                ref segment_durations_s,
            } => Box::new(waypoints_trajectory(
                waypoints,
                start_m,
                speed_m_s,
                acceleration_m_s2,
                segment_durations_s.as_deref(),
            )?),
            ReferenceConfig::Paper {} => Box::new(PaperTrajectory),
            // Never flown as such: the controller flies the commander's intents, disarmed
            // until the first one (the origin is what a preflight samples).
            ReferenceConfig::Commander {} => Box::new(Hover {
                position: Vector3::zeros(),
            }),
            ReferenceConfig::Hover { position_m } => Box::new(Hover {
                position: finite_vec("reference.position_m", position_m)?,
            }),
            ReferenceConfig::Circle {
                center_m,
                radius_m,
                period_s,
                heading,
                heading_rad,
            } => {
                let center = finite_vec("reference.center_m", center_m)?;
                let radius_m = validate_positive("reference.radius_m", radius_m)?;
                let period_s = validate_positive("reference.period_s", period_s)?;
                let heading = match (heading, heading_rad) {
                    (HeadingKind::Fixed, psi) => {
                        let psi = psi.unwrap_or(0.0);
                        if !psi.is_finite() {
                            return Err(ConfigError::NotFinite {
                                field: "reference.heading_rad".into(),
                                value: psi.to_string(),
                            });
                        }
                        Heading::Fixed(psi)
                    }
                    (HeadingKind::Tangent, None) => Heading::Tangent,
                    (HeadingKind::Tangent, Some(_)) => {
                        return Err(ConfigError::Invalid {
                            field: "reference.heading_rad".into(),
                            message: "is only used with heading = \"fixed\"; remove it or set heading = \"fixed\""
                                .into(),
                        });
                    }
                };
                Box::new(Circle {
                    center,
                    radius_m,
                    period_s,
                    heading,
                })
            }
            ReferenceConfig::Lissajous {
                center_m,
                amplitude_m,
                frequency_rad_s,
                phase_rad,
            } => {
                let frequency = finite_vec("reference.frequency_rad_s", frequency_rad_s)?;
                if frequency.iter().any(|w| *w < 0.0) {
                    return Err(ConfigError::Invalid {
                        field: "reference.frequency_rad_s".into(),
                        message: format!(
                            "must be non-negative, got {} (use phase_rad to reverse an axis)",
                            fmt_vec(&frequency_rad_s)
                        ),
                    });
                }
                Box::new(Lissajous {
                    center: finite_vec("reference.center_m", center_m)?,
                    amplitude: finite_vec("reference.amplitude_m", amplitude_m)?,
                    frequency_rad_s: frequency,
                    phase: finite_vec("reference.phase_rad", phase_rad)?,
                })
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> Vec<Box<dyn Trajectory>> {
        vec![
            Box::new(PaperTrajectory),
            Box::new(Hover {
                position: Vector3::new(1.0, -2.0, -3.0),
            }),
            Box::new(Circle {
                center: Vector3::new(0.5, 0.2, -2.0),
                radius_m: 1.5,
                period_s: 4.0,
                heading: Heading::Tangent,
            }),
            Box::new(Circle {
                center: Vector3::zeros(),
                radius_m: 0.7,
                period_s: 3.0,
                heading: Heading::Fixed(0.4),
            }),
            Box::new(Lissajous {
                center: Vector3::new(0.0, 0.0, -1.5),
                amplitude: Vector3::new(1.0, 0.5, 0.3),
                frequency_rad_s: Vector3::new(0.8, 1.6, 1.1),
                phase: Vector3::new(0.1, 0.0, -0.7),
            }),
        ]
    }

    #[test]
    fn every_derivative_matches_central_differences_of_the_one_below() {
        let h = 1e-5;
        for traj in shipped() {
            for &t in &[0.0, 0.37, 1.3, 4.2, 11.9] {
                let (p, m, c) = (
                    traj.flat_output(t + h),
                    traj.flat_output(t - h),
                    traj.flat_output(t),
                );
                for k in 0..4 {
                    let fd = (p.rho[k] - m.rho[k]) / (2.0 * h);
                    let err = (fd - c.rho[k + 1]).norm();
                    assert!(
                        err <= 1e-8 * (1.0 + c.rho[k + 1].norm()),
                        "{traj:?} t={t} rho[{}]: err {err}",
                        k + 1
                    );
                }
                for k in 0..2 {
                    let fd = (p.psi[k] - m.psi[k]) / (2.0 * h);
                    let err = (fd - c.psi[k + 1]).abs();
                    assert!(
                        err <= 1e-8 * (1.0 + c.psi[k + 1].abs()),
                        "{traj:?} t={t} psi[{}]: err {err}",
                        k + 1
                    );
                }
            }
        }
    }

    #[test]
    fn paper_trajectory_is_the_papers_curve() {
        let t = 0.8_f64;
        let out = PaperTrajectory.flat_output(t);
        assert!((out.rho[0] - Vector3::new(t.cos(), t.sin(), 1.5 + t.sin())).norm() < 1e-15);
        assert!((out.rho[2] + Vector3::new(t.cos(), t.sin(), t.sin())).norm() < 1e-15);
    }

    #[test]
    fn paper_initial_attitude_is_the_docs_projection_and_a_rotation() {
        let r = PaperTrajectory::vehicle_initial_state().r;
        assert!(so3::orthonormality_error(&r) < 1e-15 && (r.determinant() - 1.0).abs() < 1e-15);
        assert!((r[(2, 1)] - 0.373902825).abs() < 1e-9 && (r[(0, 0)] + 0.260629004).abs() < 1e-9);
    }

    #[test]
    fn tangent_heading_follows_the_velocity() {
        let c = Circle {
            center: Vector3::zeros(),
            radius_m: 2.0,
            period_s: 5.0,
            heading: Heading::Tangent,
        };
        for &t in &[0.0, 1.0, 2.6, 4.9] {
            let out = c.flat_output(t);
            let v = out.rho[1];
            let (s, co) = out.psi[0].sin_cos();
            assert!((v.normalize() - Vector3::new(co, s, 0.0)).norm() < 1e-12);
        }
    }

    #[test]
    fn reference_config_parses_each_kind_and_refuses_bad_values() {
        let parse = |s: &str| toml::from_str::<ReferenceConfig>(s);
        assert!(
            parse("").is_err(),
            "kind is required in a [reference] table"
        );
        let err = parse("kind = \"paper\"\nradius_m = 1.0")
            .expect_err("paper takes no keys")
            .to_string();
        assert!(err.contains("radius_m"), "{err}");
        assert_eq!(
            parse("kind = \"paper\"").ok(),
            Some(ReferenceConfig::Paper {})
        );
        assert!(parse("kind = \"hover\"\nposition_m = [1.0, 2.0, -3.0]").is_ok());
        let circle = parse("kind = \"circle\"\nperiod_s = 4.0\nheading = \"tangent\"")
            .expect("circle parses");
        assert!(circle.build().is_ok());
        assert!(
            parse("kind = \"lissajous\"\nphase_rad = [0.0, 1.0, 0.0]")
                .expect("parses")
                .build()
                .is_ok()
        );
        let err = parse("kind = \"circle\"\nradius = 2.0")
            .expect_err("unknown key refused")
            .to_string();
        assert!(err.contains("radius"), "{err}");
        let err = parse("kind = \"spiral\"")
            .expect_err("unknown kind refused")
            .to_string();
        assert!(err.contains("spiral"), "{err}");
        let err = parse("kind = \"circle\"\nperiod_s = 0.0")
            .expect("parses")
            .build()
            .err()
            .map(|e| e.to_string());
        assert_eq!(
            err.as_deref(),
            Some("reference.period_s must be positive, got 0")
        );
        let err = parse("kind = \"circle\"\nheading = \"tangent\"\nheading_rad = 1.0")
            .expect("parses")
            .build()
            .err()
            .map(|e| e.to_string());
        assert!(err.is_some_and(|e| e.contains("reference.heading_rad")));
    }

    const WAYPOINTS: &str = r#"
kind = "waypoints"
speed_m_s = 1.0
acceleration_m_s2 = 1.0
[[waypoints]]
position_m = [0.0, 0.0, -1.5]
yaw_rad = 0.5
hold_s = 2.0
[[waypoints]]
position_m = [2.0, 0.0, -1.5]
yaw_rad = 1.5
[[waypoints]]
position_m = [2.0, 2.0, -2.0]
hold_s = 1.0
[[waypoints]]
position_m = [0.0, 2.0, -1.5]
"#;

    #[test]
    fn waypoints_reference_starts_at_rest_holds_and_passes_every_waypoint() {
        let cfg: ReferenceConfig = toml::from_str(WAYPOINTS).expect("parses");
        let traj = cfg.build().expect("builds");
        // The first waypoint is the start: at rest, heading 0.5 rad, for its hold.
        for t in [-1.0, 0.0, 1.0, 2.0] {
            let f = traj.flat_output(t);
            assert_eq!(f.rho[0], Vector3::new(0.0, 0.0, -1.5), "t = {t}");
            assert!(f.rho[1..].iter().all(|v| *v == Vector3::zeros()));
            assert_eq!(f.psi, [0.5, 0.0, 0.0]);
        }
        assert!(
            traj.flat_output(2.1).rho[1].x > 0.0,
            "moving after the hold"
        );
        // The same plan from the library: the trajectory after the start's hold.
        let start = {
            let mut f = Hover {
                position: Vector3::new(0.0, 0.0, -1.5),
            }
            .flat_output(0.0);
            f.psi[0] = 0.5;
            f
        };
        let wp = |p: [f64; 3], yaw: Option<f64>, hold_s: f64| Waypoint {
            position: p.into(),
            yaw,
            velocity: None,
            hold_s,
        };
        let plan = min_snap(
            2.0,
            &start,
            &[
                wp([2.0, 0.0, -1.5], Some(1.5), 0.0),
                wp([2.0, 2.0, -2.0], None, 1.0),
                wp([0.0, 2.0, -1.5], None, 0.0),
            ],
            &Timing::Limits {
                speed_m_s: 1.0,
                acceleration_m_s2: 1.0,
            },
        )
        .expect("plannable");
        for i in 0..=200 {
            let t = 2.0 + (plan.t_end() - 2.0) * i as f64 / 200.0;
            assert_eq!(traj.flat_output(t), plan.flat_output(t), "t = {t}");
        }
        let end = traj.flat_output(plan.t_end() + 5.0);
        assert!((end.rho[0] - Vector3::new(0.0, 2.0, -1.5)).norm() < 1e-9);
        // With start_m and durations (one per waypoint), the first waypoint is a target.
        let cfg: ReferenceConfig = toml::from_str(
            "kind = \"waypoints\"\nstart_m = [1.0, 1.0, -1.0]\nsegment_durations_s = [2.0, 3.0]\n\
             [[waypoints]]\nposition_m = [0.0, 0.0, -1.5]\nvelocity_m_s = [0.5, 0.0, 0.0]\n\
             [[waypoints]]\nposition_m = [2.0, 0.0, -1.5]\n",
        )
        .expect("parses");
        let traj = cfg.build().expect("builds");
        assert_eq!(traj.flat_output(0.0).rho[0], Vector3::new(1.0, 1.0, -1.0));
        assert_eq!(traj.flat_output(2.0).rho[0], Vector3::new(0.0, 0.0, -1.5));
        assert!((traj.flat_output(2.0).rho[1] - Vector3::new(0.5, 0.0, 0.0)).norm() < 1e-12);
        assert!((traj.flat_output(5.0).rho[0] - Vector3::new(2.0, 0.0, -1.5)).norm() < 1e-9);
    }

    #[test]
    fn waypoints_reference_refuses_bad_tables_with_the_key_named() {
        let build = |s: &str| {
            toml::from_str::<ReferenceConfig>(s)
                .map_err(|e| e.to_string())
                .and_then(|c| c.build().map(|_| ()).map_err(|e| e.to_string()))
                .expect_err("refused")
        };
        let timing = "kind = \"waypoints\"\nspeed_m_s = 1.0\nacceleration_m_s2 = 1.0\n";
        let wps = |body: &str| format!("{timing}{body}");
        let two = "[[waypoints]]\nposition_m = [0.0, 0.0, -1.0]\n[[waypoints]]\nposition_m = [1.0, 0.0, -1.0]\n";
        assert!(build(&wps("[[waypoints]]\npos_m = [0.0, 0.0, 0.0]\n")).contains("pos_m"));
        assert!(build(&format!("{timing}speed = 2.0\n{two}")).contains("speed"));
        assert!(
            build(timing).contains("waypoints"),
            "waypoints are required"
        );
        let err = build(&format!("kind = \"waypoints\"\n{two}"));
        assert!(
            err.contains("needs either speed_m_s and acceleration_m_s2"),
            "{err}"
        );
        let err = build(&format!("{timing}segment_durations_s = [1.0]\n{two}"));
        assert!(err.contains("needs either"), "both timings refused: {err}");
        let err = build(&format!(
            "kind = \"waypoints\"\nsegment_durations_s = [1.0, 2.0]\n{two}"
        ));
        assert!(
            err.starts_with("reference.segment_durations_s needs one duration per move, 1"),
            "{err}"
        );
        let err = build(&wps("[[waypoints]]\nposition_m = [0.0, 0.0, -1.0]\n"));
        assert!(err.contains("has only the start"), "{err}");
        let err = build(&wps(
            "[[waypoints]]\nposition_m = [0.0, 0.0, -1.0]\nvelocity_m_s = [1.0, 0.0, 0.0]\n\
             [[waypoints]]\nposition_m = [1.0, 0.0, -1.0]\n",
        ));
        assert!(
            err.starts_with("reference.waypoints[0].velocity_m_s"),
            "{err}"
        );
        let err = build(&wps(&format!(
            "{two}[[waypoints]]\nposition_m = [nan, 0.0, -1.0]\n"
        )));
        assert_eq!(
            err,
            "reference.waypoints[2].position_m must be finite, got [NaN, 0, -1]"
        );
        let err = build(&wps(&format!(
            "{two}[[waypoints]]\nposition_m = [2.0, 0.0, -1.0]\nhold_s = -1.0\n"
        )));
        assert!(
            err.starts_with("reference.waypoints[2].hold_s must be finite"),
            "{err}"
        );
        // Library errors name the waypoint as the table counts it (the start is waypoints[0]).
        let err = build(&wps(&format!(
            "{two}[[waypoints]]\nposition_m = [1.0, 0.0, -1.0]\n"
        )));
        assert_eq!(
            err,
            "reference.waypoints cannot be flown: waypoints[2] is at the position of the point \
             before it and has no hold: remove it, give it a hold, or give segment durations"
        );
        let err = build(&format!(
            "kind = \"waypoints\"\nspeed_m_s = -1.0\nacceleration_m_s2 = 1.0\n{two}"
        ));
        assert_eq!(err, "reference.speed_m_s must be positive, got -1");
    }
}
