//! Can the vehicle and the law fly a piecewise-polynomial reference? Samples it (every
//! segment from its start to its end, steps of at most [`MAX_SAMPLE_STEP_S`]) through the
//! flatness map (7) ([`crate::flatness::reference_sample`]) and checks, in this order of
//! precedence:
//!
//! 1. the flatness map itself (`f_r > 0`, not upside down, finite);
//! 2. the thrust floor `f_r ≥ fraction · m̂ g` (the stack's preflight uses 0.05);
//! 3. Remark 11, `u_bound < f_r_min / m̂` ([`crate::remark11::check_remark11`]), when the
//!    law has the bound;
//! 4. the tilt, the angle between the reference thrust direction `b = R_r e3` and the
//!    vertical, `acos b3`;
//! 5. the rotor thrusts, from a caller-supplied allocation of `(f_r, τ_r)`, against their
//!    minimum and maximum;
//! 6. the speed `|ρ_r'|`.
//!
//! It returns the extremes of all of them, or the first failed limit of that list with
//! where its worst sample is (time, segment) and by how much it fails there (for the flatness
//! map: the first sample where it fails, and why).

use nalgebra::{Matrix3, Vector3};

use super::polynomial::{PiecewisePolynomial, flat_output_of};
use crate::flatness::{FlatnessError, reference_sample};
use crate::remark11::{Remark11Violation, check_remark11};

/// Largest time step between two samples, s.
pub const MAX_SAMPLE_STEP_S: f64 = 0.005;

/// The thrust floor's default fraction of `m̂ g` (the stack's preflight value).
pub const DEFAULT_F_R_FLOOR_FRACTION: f64 = 0.05;

/// Rotor limits, with the vehicle's allocation (the inverse of its mixer).
#[derive(Clone, Copy)]
pub struct RotorLimits<'a> {
    /// Rotor thrusts (N) that give the thrust `f` (N) and body torque `τ` (N m).
    pub allocation: &'a dyn Fn(f64, Vector3<f64>) -> [f64; 4],
    /// Smallest and largest thrust of one rotor, N.
    pub min_n: f64,
    pub max_n: f64,
}

impl std::fmt::Debug for RotorLimits<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RotorLimits")
            .field("min_n", &self.min_n)
            .field("max_n", &self.max_n)
            .finish_non_exhaustive()
    }
}

/// What a reference must stay within.
#[derive(Clone, Copy, Debug)]
pub struct Limits<'a> {
    /// `f_r` floor as a fraction of `m̂ g` (default [`DEFAULT_F_R_FLOOR_FRACTION`]), in `[0, 1)`.
    pub f_r_floor_fraction: f64,
    /// Largest angle between the thrust direction and the vertical, rad, in `(0, π]`.
    pub max_tilt_rad: f64,
    /// Largest speed, m/s (`f64::INFINITY`: none).
    pub max_speed_m_s: f64,
    /// Rotor thrust limits, if checked.
    pub rotors: Option<RotorLimits<'a>>,
    /// The law's Remark 11 bound on `|u|` (m/s², `AnyController::u_bound`); `None` for a law
    /// without that guarantee.
    pub u_bound_m_s2: Option<f64>,
}

impl Limits<'_> {
    /// Tilt and speed limits with the default thrust floor, no rotor or Remark 11 check.
    pub fn new(max_tilt_rad: f64, max_speed_m_s: f64) -> Self {
        Self {
            f_r_floor_fraction: DEFAULT_F_R_FLOOR_FRACTION,
            max_tilt_rad,
            max_speed_m_s,
            rotors: None,
            u_bound_m_s2: None,
        }
    }
}

/// Where an extreme was sampled.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Extreme {
    pub value: f64,
    /// Time, s.
    pub t: f64,
    /// Segment index.
    pub segment: usize,
}

impl Extreme {
    fn new(value: f64) -> Self {
        Self {
            value,
            t: f64::NAN,
            segment: 0,
        }
    }

    /// Keeps `value` if it is below the current one; a NaN, once seen, is kept.
    fn keep_min(&mut self, value: f64, t: f64, segment: usize) {
        self.keep(value, t, segment, value < self.value);
    }

    /// Keeps `value` if it is above the current one; a NaN, once seen, is kept.
    fn keep_max(&mut self, value: f64, t: f64, segment: usize) {
        self.keep(value, t, segment, value > self.value);
    }

    fn keep(&mut self, value: f64, t: f64, segment: usize, better: bool) {
        let unset = self.t.is_nan();
        if unset || (!self.value.is_nan() && (value.is_nan() || better)) {
            *self = Self { value, t, segment };
        }
    }
}

/// What the samples found (all limits held).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FeasibilityReport {
    /// Smallest and largest reference thrust `f_r`, N.
    pub f_r_min: Extreme,
    pub f_r_max: Extreme,
    /// Largest tilt of the thrust direction from the vertical, rad.
    pub max_tilt: Extreme,
    /// Largest speed `|ρ_r'|`, m/s.
    pub max_speed: Extreme,
    /// Smallest rotor thrust and largest rotor thrust, N (with rotor limits).
    pub rotor_min: Option<Extreme>,
    pub rotor_max: Option<Extreme>,
    /// Worst rotor margin: the least distance of any rotor's thrust to its limits, N.
    pub rotor_margin_n: Option<f64>,
    /// Remark 11's margin `f_r_min / m̂ − u_bound`, m/s² (with a bound).
    pub remark11_margin_m_s2: Option<f64>,
    /// Number of samples taken.
    pub samples: usize,
}

/// The limit that failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Limit {
    /// `f_r` below the floor (N).
    ThrustFloor,
    /// Tilt above its limit (rad).
    Tilt,
    /// A rotor's thrust below its minimum (N).
    RotorMin,
    /// A rotor's thrust above its maximum (N).
    RotorMax,
    /// Speed above its limit (m/s).
    Speed,
}

impl std::fmt::Display for Limit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Limit::ThrustFloor => "reference thrust f_r below its floor (N)",
            Limit::Tilt => "tilt of the thrust from the vertical above its limit (rad)",
            Limit::RotorMin => "rotor thrust below the rotors' minimum (N)",
            Limit::RotorMax => "rotor thrust above the rotors' maximum (N)",
            Limit::Speed => "speed above its limit (m/s)",
        })
    }
}

/// Why a trajectory cannot be flown (or checked).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum FeasibilityError {
    #[error("{name} must be {expected}, got {value}")]
    BadInput {
        name: &'static str,
        expected: &'static str,
        value: f64,
    },
    #[error("segment {segment}, t = {t} s: {source}")]
    Flatness {
        t: f64,
        segment: usize,
        source: FlatnessError,
    },
    #[error(
        "{limit}: {value} against {bound} (by {excess}) at t = {t} s in segment {segment}, the \
         worst sample; slow the trajectory down (longer segments or lower limits)"
    )]
    Exceeded {
        limit: Limit,
        t: f64,
        segment: usize,
        value: f64,
        bound: f64,
        excess: f64,
    },
    #[error("{source} (f_r_min at t = {t} s in segment {segment})")]
    Remark11 {
        t: f64,
        segment: usize,
        source: Remark11Violation,
    },
}

fn check_input(
    name: &'static str,
    expected: &'static str,
    value: f64,
    ok: bool,
) -> Result<(), FeasibilityError> {
    if ok {
        Ok(())
    } else {
        Err(FeasibilityError::BadInput {
            name,
            expected,
            value,
        })
    }
}

fn validate(m_hat: f64, j: &Matrix3<f64>, g: f64, l: &Limits) -> Result<(), FeasibilityError> {
    let positive = "positive and finite";
    check_input("m_hat", positive, m_hat, m_hat.is_finite() && m_hat > 0.0)?;
    check_input("g", positive, g, g.is_finite() && g > 0.0)?;
    if let Some(x) = j.iter().find(|x| !x.is_finite()) {
        check_input("the inertia J", "finite", *x, false)?;
    }
    let f = l.f_r_floor_fraction;
    check_input(
        "f_r_floor_fraction",
        "in [0, 1)",
        f,
        (0.0..1.0).contains(&f),
    )?;
    let tilt = l.max_tilt_rad;
    check_input(
        "max_tilt_rad",
        "in (0, pi]",
        tilt,
        tilt > 0.0 && tilt <= std::f64::consts::PI,
    )?;
    let v = l.max_speed_m_s;
    check_input("max_speed_m_s", "positive", v, v > 0.0)?;
    if let Some(r) = &l.rotors {
        check_input("rotors.min_n", "finite", r.min_n, r.min_n.is_finite())?;
        check_input(
            "rotors.max_n",
            "finite and above rotors.min_n",
            r.max_n,
            r.max_n.is_finite() && r.max_n > r.min_n,
        )?;
    }
    if let Some(u) = l.u_bound_m_s2 {
        check_input("u_bound_m_s2", "not negative", u, u >= 0.0)?;
    }
    Ok(())
}

/// Samples `traj` through the flatness map for the nominal mass `m_hat` (kg), inertia `j`
/// (kg m²) and gravity `g` (m/s²), and checks it against `limits` (see the module doc).
pub fn check_trajectory(
    traj: &PiecewisePolynomial,
    m_hat: f64,
    j: &Matrix3<f64>,
    g: f64,
    limits: &Limits,
) -> Result<FeasibilityReport, FeasibilityError> {
    validate(m_hat, j, g, limits)?;
    let mut f_r_min = Extreme::new(f64::INFINITY);
    let mut f_r_max = Extreme::new(f64::NEG_INFINITY);
    let mut max_tilt = Extreme::new(f64::NEG_INFINITY);
    let mut max_speed = Extreme::new(f64::NEG_INFINITY);
    let mut rotor_min = Extreme::new(f64::INFINITY);
    let mut rotor_max = Extreme::new(f64::NEG_INFINITY);
    let mut samples = 0;
    for (k, (seg, t_k)) in traj.segments().iter().zip(traj.joint_times()).enumerate() {
        let n = (seg.duration_s / MAX_SAMPLE_STEP_S).ceil().max(1.0) as usize;
        for i in 0..=n {
            let s = i as f64 / n as f64;
            let t = t_k + s * seg.duration_s;
            let flat = flat_output_of(&seg.derivatives(s));
            let r = reference_sample(&flat, t, m_hat, j, g).map_err(|source| {
                FeasibilityError::Flatness {
                    t,
                    segment: k,
                    source,
                }
            })?;
            samples += 1;
            f_r_min.keep_min(r.f_r, t, k);
            f_r_max.keep_max(r.f_r, t, k);
            max_tilt.keep_max(r.r_r[(2, 2)].clamp(-1.0, 1.0).acos(), t, k);
            max_speed.keep_max(r.rho_r[1].norm(), t, k);
            if let Some(rotors) = &limits.rotors {
                let thrusts = (rotors.allocation)(r.f_r, r.tau_r);
                for f in thrusts {
                    rotor_min.keep_min(f, t, k);
                    rotor_max.keep_max(f, t, k);
                }
            }
        }
    }
    let exceeded = |limit, e: &Extreme, bound: f64, excess: f64| FeasibilityError::Exceeded {
        limit,
        t: e.t,
        segment: e.segment,
        value: e.value,
        bound,
        excess,
    };
    let floor = limits.f_r_floor_fraction * m_hat * g;
    if f_r_min.value < floor {
        return Err(exceeded(
            Limit::ThrustFloor,
            &f_r_min,
            floor,
            floor - f_r_min.value,
        ));
    }
    let remark11_margin_m_s2 = match limits.u_bound_m_s2 {
        Some(u) => {
            check_remark11(u, f_r_min.value, m_hat).map_err(|source| {
                FeasibilityError::Remark11 {
                    t: f_r_min.t,
                    segment: f_r_min.segment,
                    source,
                }
            })?;
            Some(f_r_min.value / m_hat - u)
        }
        None => None,
    };
    if max_tilt.value > limits.max_tilt_rad {
        let excess = max_tilt.value - limits.max_tilt_rad;
        return Err(exceeded(
            Limit::Tilt,
            &max_tilt,
            limits.max_tilt_rad,
            excess,
        ));
    }
    let (rotor_min, rotor_max, rotor_margin_n) = match &limits.rotors {
        Some(r) => {
            // NaN from the allocation fails both tests below.
            if rotor_min.value.is_nan() || rotor_min.value < r.min_n {
                let excess = r.min_n - rotor_min.value;
                return Err(exceeded(Limit::RotorMin, &rotor_min, r.min_n, excess));
            }
            if rotor_max.value.is_nan() || rotor_max.value > r.max_n {
                let excess = rotor_max.value - r.max_n;
                return Err(exceeded(Limit::RotorMax, &rotor_max, r.max_n, excess));
            }
            let margin = (rotor_min.value - r.min_n).min(r.max_n - rotor_max.value);
            (Some(rotor_min), Some(rotor_max), Some(margin))
        }
        None => (None, None, None),
    };
    if max_speed.value > limits.max_speed_m_s {
        let excess = max_speed.value - limits.max_speed_m_s;
        return Err(exceeded(
            Limit::Speed,
            &max_speed,
            limits.max_speed_m_s,
            excess,
        ));
    }
    Ok(FeasibilityReport {
        f_r_min,
        f_r_max,
        max_tilt,
        max_speed,
        rotor_min,
        rotor_max,
        rotor_margin_n,
        remark11_margin_m_s2,
        samples,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flatness::check_feasibility;
    use crate::reference::{FlatOutput, Hover, Trajectory};
    use crate::test_support::{G, M_HAT, j_paper};
    use crate::trajectory::min_snap::{
        REST_TO_REST_PEAK_ACCELERATION, REST_TO_REST_PEAK_SPEED, Timing, Waypoint, min_snap,
    };

    fn rest(p: [f64; 3]) -> FlatOutput {
        Hover { position: p.into() }.flat_output(0.0)
    }

    /// Rest to rest over `d` (NED, m) in `duration` s: one segment.
    fn move_by(d: [f64; 3], duration: f64) -> PiecewisePolynomial {
        let start = rest([0.0, 0.0, -2.0]);
        let wp = Waypoint::at(start.rho[0] + Vector3::from(d));
        min_snap(1.0, &start, &[wp], &Timing::Durations(&[duration])).expect("plannable")
    }

    fn check(
        p: &PiecewisePolynomial,
        limits: &Limits,
    ) -> Result<FeasibilityReport, FeasibilityError> {
        check_trajectory(p, M_HAT, &j_paper(), G, limits)
    }

    /// A crude X-quad allocation (arm 0.13 m, drag-to-thrust 0.016 m): rotor thrusts, N.
    fn x_quad(f: f64, tau: Vector3<f64>) -> [f64; 4] {
        let (l, c) = (0.13, 0.016);
        let signs = [
            (1.0, 1.0, 1.0),
            (-1.0, -1.0, 1.0),
            (1.0, -1.0, -1.0),
            (-1.0, 1.0, -1.0),
        ];
        signs.map(|(sx, sy, sz)| {
            f / 4.0 + sx * tau.x / (4.0 * l) + sy * tau.y / (4.0 * l) + sz * tau.z / (4.0 * c)
        })
    }

    #[test]
    fn a_gentle_move_is_reported_with_its_extremes_every_sample_included() {
        let p = move_by([4.0, 0.0, 0.0], 8.0);
        let report = check(&p, &Limits::new(0.5, 3.0)).expect("feasible");
        // Peak speed κ_v d / T at mid-segment, sampled exactly (1600 steps of 5 ms).
        assert_eq!(report.samples, 1601);
        assert!((report.max_speed.value - REST_TO_REST_PEAK_SPEED * 0.5).abs() < 1e-12);
        assert!((report.max_speed.t - 5.0).abs() < 1e-12 && report.max_speed.segment == 0);
        // Tilt atan(a_max / g), thrust from m̂ g to m̂ sqrt(g² + a_max²).
        let a_max = REST_TO_REST_PEAK_ACCELERATION * 4.0 / 64.0;
        assert!(
            (report.max_tilt.value - (a_max / G).atan()).abs() < 1e-5,
            "{report:?}"
        );
        assert!((report.f_r_min.value - M_HAT * G).abs() < 1e-9);
        assert!((report.f_r_max.value - M_HAT * G.hypot(a_max)).abs() < 1e-5);
        // The same f_r range as the stack's sampler.
        let f = check_feasibility(&p, 1.0, 9.0, 1e-3, M_HAT, &j_paper(), G, 0.1).expect("feasible");
        assert!((f.f_r_max - report.f_r_max.value).abs() < 1e-6);
        assert_eq!(
            (report.rotor_margin_n, report.remark11_margin_m_s2),
            (None, None)
        );
    }

    #[test]
    fn too_fast_is_refused_naming_the_speed_where_and_by_how_much() {
        // Two segments; the second is the fast one.
        let start = rest([0.0, 0.0, -2.0]);
        let wps = [
            Waypoint::at(Vector3::new(1.0, 0.0, -2.0)),
            Waypoint::at(Vector3::new(9.0, 0.0, -2.0)),
        ];
        let p = min_snap(0.0, &start, &wps, &Timing::Durations(&[2.0, 4.0])).expect("plannable");
        let err = check(&p, &Limits::new(1.0, 1.5)).expect_err("too fast");
        let FeasibilityError::Exceeded {
            limit,
            t,
            segment,
            value,
            bound,
            excess,
        } = err
        else {
            panic!("{err}");
        };
        assert_eq!((limit, segment, bound), (Limit::Speed, 1, 1.5));
        assert!(t > 2.0 && t < 6.0 && value > 2.0 && (excess - (value - 1.5)).abs() < 1e-15);
        assert!(err_text(&p, &Limits::new(1.0, 1.5)).starts_with("speed above its limit (m/s):"));
    }

    fn err_text(p: &PiecewisePolynomial, l: &Limits) -> String {
        check(p, l).expect_err("refused").to_string()
    }

    #[test]
    fn too_tight_is_refused_naming_the_tilt() {
        // 2 m in 1.5 s: peak acceleration 8.3 m/s², a tilt of about 40°.
        let p = move_by([0.0, 2.0, 0.0], 1.5);
        let err = check(&p, &Limits::new(30f64.to_radians(), 10.0)).expect_err("too tight");
        match err {
            FeasibilityError::Exceeded {
                limit: Limit::Tilt,
                value,
                segment: 0,
                ..
            } => {
                assert!(
                    value.to_degrees() > 35.0 && value.to_degrees() < 45.0,
                    "{value}"
                )
            }
            other => panic!("{other}"),
        }
        assert!(check(&p, &Limits::new(50f64.to_radians(), 10.0)).is_ok());
    }

    #[test]
    fn a_plunge_is_refused_at_the_thrust_floor_or_by_the_flatness_map() {
        // Down (NED +z) by d in T: peak downward acceleration κ_a d / T².
        let t = 2.0;
        let d = 0.97 * G * t * t / REST_TO_REST_PEAK_ACCELERATION;
        let p = move_by([0.0, 0.0, d], t);
        let err = check(&p, &Limits::new(1.0, 10.0)).expect_err("below the floor");
        match err {
            FeasibilityError::Exceeded {
                limit: Limit::ThrustFloor,
                value,
                bound,
                ..
            } => {
                assert!(
                    (bound - 0.05 * M_HAT * G).abs() < 1e-12 && value < bound,
                    "{value}"
                )
            }
            other => panic!("{other}"),
        }
        // Faster than free fall: the flatness map itself refuses, with the segment named.
        let p = move_by([0.0, 0.0, 1.2 * d], t);
        let err = err_text(&p, &Limits::new(1.0, 10.0));
        assert!(
            err.starts_with("segment 0, t = ") && err.contains("reference infeasible"),
            "{err}"
        );
    }

    #[test]
    fn rotor_limits_go_through_the_callers_allocation() {
        let p = move_by([2.0, 1.0, -0.5], 3.0);
        let alloc = x_quad;
        let mut limits = Limits::new(1.0, 10.0);
        limits.rotors = Some(RotorLimits {
            allocation: &alloc,
            min_n: 0.1,
            max_n: 3.0,
        });
        let report = check(&p, &limits).expect("feasible");
        let (lo, hi) = (
            report.rotor_min.expect("checked"),
            report.rotor_max.expect("checked"),
        );
        assert!(lo.value < M_HAT * G / 4.0 && hi.value > M_HAT * G / 4.0);
        let margin = report.rotor_margin_n.expect("checked");
        assert!((margin - (lo.value - 0.1).min(3.0 - hi.value)).abs() < 1e-15 && margin > 0.0);
        // A rotor maximum just below what the move needs.
        limits.rotors = Some(RotorLimits {
            allocation: &alloc,
            min_n: 0.1,
            max_n: hi.value - 0.01,
        });
        match check(&p, &limits).expect_err("rotor saturates") {
            FeasibilityError::Exceeded {
                limit: Limit::RotorMax,
                t,
                excess,
                ..
            } => {
                assert!((excess - 0.01).abs() < 1e-12 && (t - hi.t).abs() < 1e-15)
            }
            other => panic!("{other}"),
        }
        // An allocation that fails (NaN) is a refusal, not a pass.
        let broken = |_: f64, _: Vector3<f64>| [f64::NAN; 4];
        limits.rotors = Some(RotorLimits {
            allocation: &broken,
            min_n: 0.1,
            max_n: 3.0,
        });
        assert!(matches!(
            check(&p, &limits),
            Err(FeasibilityError::Exceeded {
                limit: Limit::RotorMin,
                ..
            })
        ));
    }

    #[test]
    fn remark11_is_checked_against_the_trajectorys_smallest_thrust() {
        // Upwards (NED −z) slowing down at the top lowers f_r below m̂ g.
        let p = move_by([0.0, 0.0, -3.0], 2.0);
        let mut limits = Limits::new(1.0, 10.0);
        limits.u_bound_m_s2 = Some(2.0);
        let report = check(&p, &limits).expect("Remark 11 holds");
        let margin = report.remark11_margin_m_s2.expect("checked");
        assert!((margin - (report.f_r_min.value / M_HAT - 2.0)).abs() < 1e-12);
        assert!(report.f_r_min.value < M_HAT * G - 1.0);
        limits.u_bound_m_s2 = Some(report.f_r_min.value / M_HAT + 0.01);
        let err = check(&p, &limits).expect_err("Remark 11 fails");
        assert!(
            matches!(err, FeasibilityError::Remark11 { segment: 0, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("Remark 11 not satisfied"), "{err}");
    }

    #[test]
    fn bad_inputs_are_refused_with_the_input_named() {
        let p = move_by([1.0, 0.0, 0.0], 2.0);
        for (limits, name) in [
            (Limits::new(0.0, 1.0), "max_tilt_rad"),
            (Limits::new(1.0, -1.0), "max_speed_m_s"),
            (
                Limits {
                    f_r_floor_fraction: 1.0,
                    ..Limits::new(1.0, 1.0)
                },
                "f_r_floor_fraction",
            ),
            (
                Limits {
                    u_bound_m_s2: Some(f64::NAN),
                    ..Limits::new(1.0, 1.0)
                },
                "u_bound_m_s2",
            ),
        ] {
            assert!(err_text(&p, &limits).starts_with(name), "{name}");
        }
        let alloc = x_quad;
        let mut limits = Limits::new(1.0, 1.0);
        limits.rotors = Some(RotorLimits {
            allocation: &alloc,
            min_n: 2.0,
            max_n: 1.0,
        });
        assert!(err_text(&p, &limits).starts_with("rotors.max_n"));
        let err =
            check_trajectory(&p, 0.0, &j_paper(), G, &Limits::new(1.0, 1.0)).expect_err("m_hat");
        assert!(
            err.to_string().starts_with("m_hat must be positive"),
            "{err}"
        );
    }
}
