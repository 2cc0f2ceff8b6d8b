//! The least excursion a recovery can have under the paper's structure
//! (docs/controller-math.md, "The least excursion of a recovery", (R1)–(R7)).
//!
//! The paper's law keeps its thrust at or above a floor `f_min > 0` (Remark 11) and
//! its virtual input bounded, `|u| ≤ u_bound`. From a start with the thrust axis at or
//! below the horizontal, the vehicle therefore falls while its attitude recovers
//! (phase 1, `0 ≤ t ≤ t_r`), and then brakes with a bounded vertical acceleration
//! relative to the reference (phase 2). [`least_excursion`] is the smallest
//! `max_t |ρ(t) − ρ_r(t)|` that any gain set with these two properties can reach
//! from the start, given how long the attitude takes to bring the thrust axis up;
//! [`AttitudeHistoryBound`] (R7) the same along a whole attitude history.
//!
//! Plain functions, no state: the callers (the Monte Carlo, the tuning run) fill
//! [`RecoveryStart`] from a run and [`RecoveryLimits`] from the gains or from
//! Remark 11's structural limit.

use nalgebra::Vector3;

/// What a start contributes to the bound. NED: `z` points down.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RecoveryStart {
    /// `e(0) = ρ(0) − ρ_r(0)`, m.
    pub e0: Vector3<f64>,
    /// `w(0) = v(0) − ρ_r'(0)` (inertial velocities), m/s.
    pub w0: Vector3<f64>,
    /// `t_r`: how long the thrust axis stays at or below the horizontal
    /// (`R₃₃ = e3ᵀ R e3 ≤ 0`) from `t = 0`, s (0 if it starts above).
    pub t_r: f64,
    /// `I_R = ∫₀^{t_r} |R₃₃(t)| dt`, s (0 is always a valid, weaker, value).
    pub tilt_integral_s: f64,
    /// `J_R = ∫₀^{t_r} (t_r − t) |R₃₃(t)| dt`, s² (0 is always valid, weaker).
    pub tilt_moment_s2: f64,
}

/// The limits the law's structure puts on the vertical motion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RecoveryLimits {
    /// `ḡ = g − max_t ρ_r''_z`: the least downward acceleration relative to the
    /// reference while the thrust has no upward component, m/s² (clamped at 0).
    pub g_bar_m_s2: f64,
    /// `f_min / m`: the thrust floor over the true mass, m/s² (0 is valid, weaker).
    pub f_min_per_mass_m_s2: f64,
    /// `a_b`: the largest upward acceleration relative to the reference the law can
    /// produce, m/s² (R5): `max_t [(f_r + m̂ u_bound)/m − f_r b₃ / m̂]`.
    pub brake_m_s2: f64,
}

/// The bound's parts, for the report.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Excursion {
    /// The bound (R6), m.
    pub bound_m: f64,
    /// Downward relative speed at `t_r` at least (R2), m/s.
    pub fall_speed_m_s: f64,
    /// Downward position error at `t_r` at least (R3), m.
    pub fall_depth_m: f64,
}

/// `ḡ t + (f_min/m) I_R`: the least downward speed gained in phase 1 (R2).
pub fn fall_speed(start: &RecoveryStart, limits: &RecoveryLimits) -> f64 {
    start.w0.z
        + limits.g_bar_m_s2.max(0.0) * start.t_r
        + limits.f_min_per_mass_m_s2.max(0.0) * start.tilt_integral_s
}

/// `z(t_r) ≥ e_z(0) + w_z(0) t_r + ½ ḡ t_r² + (f_min/m) J_R` (R3).
pub fn fall_depth(start: &RecoveryStart, limits: &RecoveryLimits) -> f64 {
    let t = start.t_r;
    start.e0.z
        + start.w0.z * t
        + 0.5 * limits.g_bar_m_s2.max(0.0) * t * t
        + limits.f_min_per_mass_m_s2.max(0.0) * start.tilt_moment_s2
}

/// The least excursion `max_t |ρ − ρ_r|` from `start` under `limits` (R6):
/// `max(|e(0)|, z₁ + s₁² / (2 a_b))` with `s₁` (R2) and `z₁` (R3) when `s₁ > 0`,
/// else `max(|e(0)|, z₁)`. Infinite if `a_b ≤ 0` while the vehicle still falls;
/// NaN inputs give NaN (the caller checks).
pub fn least_excursion(start: &RecoveryStart, limits: &RecoveryLimits) -> Excursion {
    let s1 = fall_speed(start, limits);
    let z1 = fall_depth(start, limits);
    let braking = if s1 > 0.0 {
        if limits.brake_m_s2 > 0.0 {
            z1 + s1 * s1 / (2.0 * limits.brake_m_s2) // (R4)
        } else {
            f64::INFINITY
        }
    } else {
        z1
    };
    Excursion {
        bound_m: start.e0.norm().max(braking),
        fall_speed_m_s: s1,
        fall_depth_m: z1,
    }
}

/// `a_b` of (R5) at one reference sample: `(f_r + m̂ u_bound)/m − f_r b₃/m̂`, the largest
/// upward acceleration relative to the reference (`f ≤ |f_r e3 + m̂ u| ≤ f_r + m̂ u_bound`,
/// `R₃₃ ≤ 1`, `ρ_r''_z = g − f_r b₃ / m̂`). With `m = m̂` it is `u_bound + f_r (1 − b₃)/m̂`.
pub fn brake_at(f_r: f64, b3: f64, u_bound: f64, m_hat: f64, m: f64) -> f64 {
    (f_r + m_hat * u_bound) / m - f_r * b3 / m_hat
}

/// Accumulates `t_r`, `I_R` and `J_R` of [`RecoveryStart`] from the samples
/// `(t, R₃₃(t))` of a run, by the trapezoidal rule up to the first sample with
/// `R₃₃ > 0`. Samples must come in increasing time from `t = 0`.
#[derive(Clone, Copy, Debug, Default)]
pub struct TiltIntegrals {
    last: Option<(f64, f64)>,
    done: bool,
    /// `t_r`, s.
    pub t_r: f64,
    /// `∫ |R₃₃| dt` over `[0, t_r]`, s.
    pub integral: f64,
    /// `∫ t |R₃₃| dt` over `[0, t_r]`, s² (`J_R = t_r I_R − this`).
    first_moment: f64,
}

impl TiltIntegrals {
    /// Adds the sample `(t, R₃₃(t))`.
    pub fn push(&mut self, t: f64, r33: f64) {
        if self.done {
            return;
        }
        if r33 > 0.0 {
            self.done = true;
            if let Some((t0, c0)) = self.last {
                // The axis crosses the horizontal between the samples: end phase 1
                // where R₃₃ = 0 on the linear interpolation.
                let tc = t0 + (t - t0) * c0 / (c0 - r33);
                let c = c0.abs();
                self.integral += 0.5 * c * (tc - t0);
                self.first_moment += 0.5 * c * t0 * (tc - t0);
                self.t_r = tc;
            }
            return;
        }
        let c = r33.abs();
        if let Some((t0, c0)) = self.last {
            let h = t - t0;
            self.integral += 0.5 * (c0.abs() + c) * h;
            self.first_moment += 0.5 * (c0.abs() * t0 + c * t) * h;
        }
        self.t_r = t;
        self.last = Some((t, r33));
    }

    /// `J_R = ∫₀^{t_r} (t_r − t)|R₃₃| dt`, s².
    pub fn moment(&self) -> f64 {
        (self.t_r * self.integral - self.first_moment).max(0.0)
    }
}

/// (R7): the least vertical excursion along a given attitude history. At every
/// instant the downward acceleration relative to the reference is at least
/// `α = g − ρ_r''_z + (f_min/m) max(−R₃₃, 0) − (f_max/m) max(R₃₃, 0)` with
/// `f_max = f_r + m̂ u_bound` (the thrust pushes down when `R₃₃ < 0`, and up by at
/// most `f_max R₃₃`). Integrating `α` from `e_z(0)`, `w_z(0)` gives `z_lb(t) ≤ e_z(t)`,
/// so `max(|e(0)|, max_t z_lb)` bounds the excursion from below for every thrust
/// magnitude the structure allows. Tighter than (R6), which takes `R₃₃ = 1` from `t_r` on.
#[derive(Clone, Copy, Debug)]
pub struct AttitudeHistoryBound {
    z: f64,
    w: f64,
    last: Option<(f64, f64)>,
    /// `max(|e(0)|, max_t z_lb(t))` so far, m.
    pub bound_m: f64,
}

impl AttitudeHistoryBound {
    /// Starts from `e(0)`, `w(0)` (NED, m and m/s).
    pub fn new(e0: &Vector3<f64>, w0: &Vector3<f64>) -> Self {
        Self {
            z: e0.z,
            w: w0.z,
            last: None,
            bound_m: e0.norm().max(e0.z),
        }
    }

    /// `α` above: `g_rel = g − ρ_r''_z`, `f_min_per_mass = f_min/m`, `f_max_per_mass = f_max/m`.
    pub fn alpha(r33: f64, g_rel: f64, f_min_per_mass: f64, f_max_per_mass: f64) -> f64 {
        g_rel + f_min_per_mass * (-r33).max(0.0) - f_max_per_mass * r33.max(0.0)
    }

    /// Adds the sample at `t` with the lower-bound acceleration `alpha` (increasing `t`,
    /// the first at `t = 0`); `α` is taken linear between samples.
    pub fn push(&mut self, t: f64, alpha: f64) {
        if let Some((t0, a0)) = self.last {
            let h = t - t0;
            self.z += self.w * h + h * h * (2.0 * a0 + alpha) / 6.0;
            self.w += 0.5 * (a0 + alpha) * h;
            self.bound_m = self.bound_m.max(self.z);
        }
        self.last = Some((t, alpha));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> RecoveryLimits {
        RecoveryLimits {
            g_bar_m_s2: 9.0,
            f_min_per_mass_m_s2: 2.0,
            brake_m_s2: 6.0,
        }
    }

    #[test]
    fn a_start_with_the_thrust_axis_up_and_no_downward_speed_is_bounded_by_its_offset() {
        let start = RecoveryStart {
            e0: Vector3::new(3.0, 0.0, -4.0),
            w0: Vector3::new(1.0, 0.0, -2.0),
            t_r: 0.0,
            tilt_integral_s: 0.0,
            tilt_moment_s2: 0.0,
        };
        let x = least_excursion(&start, &limits());
        assert_eq!(x.bound_m, 5.0);
        assert_eq!(x.fall_speed_m_s, -2.0);
    }

    #[test]
    fn a_fall_from_rest_brakes_over_its_speed_squared_over_twice_the_braking() {
        // One second upside down from rest at the reference: s1 = 9 + 2·1, z1 = 4.5 + 2·0.5.
        let start = RecoveryStart {
            e0: Vector3::zeros(),
            w0: Vector3::zeros(),
            t_r: 1.0,
            tilt_integral_s: 1.0,
            tilt_moment_s2: 0.5,
        };
        let x = least_excursion(&start, &limits());
        assert!((x.fall_speed_m_s - 11.0).abs() < 1e-12);
        assert!((x.fall_depth_m - 5.5).abs() < 1e-12);
        assert!((x.bound_m - (5.5 + 121.0 / 12.0)).abs() < 1e-12, "{x:?}");
        // More braking authority, a smaller bound; no braking, no bound.
        let mut l = limits();
        l.brake_m_s2 = 12.0;
        assert!(least_excursion(&start, &l).bound_m < x.bound_m);
        l.brake_m_s2 = 0.0;
        assert_eq!(least_excursion(&start, &l).bound_m, f64::INFINITY);
    }

    /// The bound is a lower bound: the 1-D vertical motion that realises its
    /// assumptions exactly (downward acceleration `ḡ + (f_min/m)|R₃₃|` in phase 1,
    /// full braking `a_b` after) reaches it, and any weaker braking goes further.
    #[test]
    fn the_extremal_fall_and_brake_reaches_the_bound_and_weaker_braking_exceeds_it() {
        let l = limits();
        let r33 = |t: f64| -(std::f64::consts::FRAC_PI_2 * (1.0 - t / 0.8)).sin(); // −1 → 0 at 0.8 s
        let fly = |brake: f64| -> (f64, TiltIntegrals) {
            let (mut z, mut w, mut t, h) = (0.5, 0.7, 0.0, 1e-5);
            let (mut zmax, mut tilt) = (z, TiltIntegrals::default());
            while t < 0.8 || w > 0.0 {
                let c = if t < 0.8 { r33(t) } else { 1.0 };
                tilt.push(t, c);
                let a = if c <= 0.0 {
                    l.g_bar_m_s2 + l.f_min_per_mass_m_s2 * c.abs()
                } else {
                    -brake
                };
                z += w * h + 0.5 * a * h * h;
                w += a * h;
                t += h;
                zmax = zmax.max(z);
            }
            (zmax, tilt)
        };
        let (zmax, tilt) = fly(l.brake_m_s2);
        let start = RecoveryStart {
            e0: Vector3::new(0.0, 0.0, 0.5),
            w0: Vector3::new(0.0, 0.0, 0.7),
            t_r: tilt.t_r,
            tilt_integral_s: tilt.integral,
            tilt_moment_s2: tilt.moment(),
        };
        assert!((tilt.t_r - 0.8).abs() < 1e-4, "{}", tilt.t_r);
        assert!((tilt.integral - 0.8 * 2.0 / std::f64::consts::PI).abs() < 1e-6);
        let bound = least_excursion(&start, &l).bound_m;
        assert!(
            (zmax - bound).abs() < 1e-3 * bound,
            "extremal {zmax}, bound {bound}"
        );
        let (weaker, _) = fly(0.8 * l.brake_m_s2);
        assert!(weaker > bound * 1.1, "{weaker} vs {bound}");
    }

    #[test]
    fn the_braking_limit_is_u_bound_plus_the_reference_tilt_when_the_mass_is_matched() {
        let a = brake_at(4.0, 0.99, 5.0, 0.5, 0.5);
        assert!((a - (5.0 + 4.0 * 0.01 / 0.5)).abs() < 1e-12);
        // A lighter true vehicle brakes harder with the same commands.
        assert!(brake_at(4.0, 0.99, 5.0, 0.5, 0.45) > a);
    }

    #[test]
    fn the_attitude_history_bound_is_the_extremal_motion_and_tighter_than_the_two_phase_bound() {
        // Upside down for 0.5 s, then the thrust axis swings up linearly over 0.5 s.
        let r33 = |t: f64| {
            if t < 0.5 {
                -1.0
            } else {
                (-1.0 + 4.0 * (t - 0.5)).min(1.0)
            }
        };
        let (g_rel, f_min, f_max) = (9.0, 1.0, 16.0);
        let (e0, w0) = (Vector3::new(0.0, 0.0, 1.0), Vector3::new(0.0, 0.0, 0.5));
        let mut b = AttitudeHistoryBound::new(&e0, &w0);
        let mut tilt = TiltIntegrals::default();
        let (mut z, mut w, mut zmax, h) = (1.0, 0.5, 1.0_f64, 1e-4);
        for k in 0..=40_000 {
            let t = k as f64 * h;
            let a = AttitudeHistoryBound::alpha(r33(t), g_rel, f_min, f_max);
            b.push(t, a);
            tilt.push(t, r33(t));
            // The extremal thrust: f_min while the axis points down, f_max once it is up.
            z += w * h + 0.5 * a * h * h;
            w += a * h;
            zmax = zmax.max(z);
        }
        assert!(
            (b.bound_m - zmax).abs() < 1e-3 * zmax,
            "{} vs {zmax}",
            b.bound_m
        );
        let two_phase = least_excursion(
            &RecoveryStart {
                e0,
                w0,
                t_r: tilt.t_r,
                tilt_integral_s: tilt.integral,
                tilt_moment_s2: tilt.moment(),
            },
            &RecoveryLimits {
                g_bar_m_s2: g_rel,
                f_min_per_mass_m_s2: f_min,
                brake_m_s2: f_max - g_rel,
            },
        );
        assert!(
            b.bound_m > two_phase.bound_m,
            "{} vs {:?}",
            b.bound_m,
            two_phase
        );
    }

    #[test]
    fn tilt_integrals_stop_where_the_thrust_axis_crosses_the_horizontal() {
        let mut ti = TiltIntegrals::default();
        for k in 0..=20 {
            let t = k as f64 * 0.1;
            ti.push(t, -1.0 + t); // crosses 0 at t = 1
        }
        assert!((ti.t_r - 1.0).abs() < 1e-12, "{}", ti.t_r);
        assert!((ti.integral - 0.5).abs() < 1e-12, "{}", ti.integral);
        // J_R = ∫₀¹ (1 − t)(1 − t) dt = 1/3 (trapezoid error O(h²)).
        assert!((ti.moment() - 1.0 / 3.0).abs() < 2e-3, "{}", ti.moment());
        let mut up = TiltIntegrals::default();
        up.push(0.0, 0.5);
        assert_eq!((up.t_r, up.integral, up.moment()), (0.0, 0.0, 0.0));
    }
}
