//! A piecewise-polynomial flat output: `S` segments of degree 9 in normalised
//! time, for `ρ_r = [x, y, z]` (NED, m) and the heading `ψ_r` (rad).
//!
//! Segment `k` starts at `t_k = t0 + T_0 + … + T_{k−1}` and lasts `T_k > 0`; on it, with
//! `s = (t − t_k) / T_k ∈ [0, 1]`, each axis is `p(s) = Σ_{i=0}^{9} c_i sⁱ` and
//!
//! ```text
//! dᵏp/dtᵏ = T_k^{−k} Σ_{i=k}^{9} i!/(i−k)! c_i s^{i−k}
//! ```
//!
//! exactly (the derivative of a polynomial), evaluated by Horner's rule in `s` so the
//! coefficients stay of the size of the motion whatever `T_k` is.
//!
//! **Why degree 9 (10 coefficients).** A new trajectory must start at a given state
//! through the snap (5 values per axis: no jump in `f_r`, `ω_r`, `τ_r`) and end in a given
//! state through the snap (5 more), so one segment already needs 10 free coefficients:
//! degree 9 is the lowest degree with which any start state can be joined to any end state
//! (at rest, or the next segment's start) by a single segment, and it is what the
//! flatness map (7) needs — `τ_r` uses the snap, so the snap must be continuous.
//!
//! Plain fixed-size arrays ([`MAX_SEGMENTS`] segments of `[[f64; 10]; 4]`, a count and
//! `t0`), so a trajectory maps one-to-one onto a fixed-size zero-copy message.

use nalgebra::Vector3;

use crate::flat_output::{FlatOutput, Trajectory};

/// Polynomial degree of every segment.
pub const DEGREE: usize = 9;
/// Coefficients per axis and segment, `c_0 … c_9`.
pub const COEFFICIENTS: usize = DEGREE + 1;
/// Axes per segment: `x, y, z` (NED, m) and `ψ` (rad), in this order.
pub const AXES: usize = 4;
/// Index of the heading `ψ` among the [`AXES`].
pub const YAW: usize = 3;
/// Derivative orders returned per axis: the value through the snap.
pub const ORDERS: usize = 5;
/// Largest number of segments of a [`PiecewisePolynomial`].
pub const MAX_SEGMENTS: usize = 32;

/// Why a set of segments is not a trajectory.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PolynomialError {
    #[error("a piecewise polynomial needs at least one segment")]
    NoSegments,
    #[error(
        "{count} segments, at most {MAX_SEGMENTS} fit (fewer waypoints or holds, or split the flight)"
    )]
    TooManySegments { count: usize },
    #[error("segments[{segment}] duration must be positive and finite, got {value} s")]
    BadDuration { segment: usize, value: f64 },
    #[error("segments[{segment}] coefficient c{index} of axis {axis} is not finite ({value})")]
    NotFinite {
        segment: usize,
        axis: &'static str,
        index: usize,
        value: f64,
    },
    #[error("start time t0 must be finite, got {t0} s (and so must t0 plus the durations)")]
    BadStartTime { t0: f64 },
}

/// Name of axis `a` in messages.
pub(crate) fn axis_name(a: usize) -> &'static str {
    ["x", "y", "z", "yaw"][a.min(AXES - 1)]
}

/// One segment: its duration and, per axis, the coefficients of `p(s) = Σ c_i sⁱ` in
/// normalised time `s = (t − t_k) / T_k` (`x, y, z` in m, `ψ` in rad).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    /// `T_k`, s.
    pub duration_s: f64,
    /// `coefficients[axis][i] = c_i`, axes `x, y, z, ψ`.
    pub coefficients: [[f64; COEFFICIENTS]; AXES],
}

impl Segment {
    /// Standing still at `position` (NED, m) with heading `yaw` (rad) for `duration_s`.
    pub fn constant(position: &Vector3<f64>, yaw: f64, duration_s: f64) -> Self {
        let mut coefficients = [[0.0; COEFFICIENTS]; AXES];
        for (a, c) in coefficients.iter_mut().enumerate() {
            c[0] = if a == YAW { yaw } else { position[a] };
        }
        Self {
            duration_s,
            coefficients,
        }
    }

    /// `[p, dp/dt, …, d⁴p/dt⁴]` of every axis at normalised time `s`.
    pub fn derivatives(&self, s: f64) -> [[f64; ORDERS]; AXES] {
        self.coefficients
            .map(|c| time_derivatives(&c, s, self.duration_s))
    }
}

/// `i! / (i − k)!` (0 for `k > i`).
pub(crate) const fn falling_factorial(i: usize, k: usize) -> f64 {
    if k > i {
        return 0.0;
    }
    let mut out = 1.0;
    let mut x = i - k + 1;
    while x <= i {
        out *= x as f64;
        x += 1;
    }
    out
}

/// `FALLING_FACTORIAL[k][i] = i! / (i − k)!`, the factors of (P1), for `k < 5`.
const FALLING_FACTORIAL: [[f64; COEFFICIENTS]; ORDERS] = {
    let mut out = [[0.0; COEFFICIENTS]; ORDERS];
    let mut k = 0;
    while k < ORDERS {
        let mut i = 0;
        while i < COEFFICIENTS {
            out[k][i] = falling_factorial(i, k);
            i += 1;
        }
        k += 1;
    }
    out
};

/// `dᵏp/dtᵏ = T^{−k} Σ_{i≥k} i!/(i−k)! c_i s^{i−k}` for `k = 0 … 4`: the value and the
/// first four time derivatives of `p(s) = Σ c_i sⁱ`, `s = (t − t_k) / T`, by Horner's rule.
pub fn time_derivatives(c: &[f64; COEFFICIENTS], s: f64, duration_s: f64) -> [f64; ORDERS] {
    let mut out = [0.0; ORDERS];
    let mut t_pow = 1.0;
    for (k, d) in out.iter_mut().enumerate() {
        let mut acc = 0.0;
        for i in (k..COEFFICIENTS).rev() {
            acc = acc * s + FALLING_FACTORIAL[k][i] * c[i];
        }
        *d = acc / t_pow;
        t_pow *= duration_s;
    }
    out
}

/// The flat output of `derivatives` (axes `x, y, z, ψ`, orders 0…4): `ρ_r … ρ_r''''`, `ψ_r … ψ_r''`.
pub fn flat_output_of(d: &[[f64; ORDERS]; AXES]) -> FlatOutput {
    FlatOutput {
        rho: std::array::from_fn(|k| Vector3::new(d[0][k], d[1][k], d[2][k])),
        psi: [d[YAW][0], d[YAW][1], d[YAW][2]],
    }
}

/// A validated piecewise polynomial: 1 ..= [`MAX_SEGMENTS`] segments from `t0` (s, on the
/// stack's time base). Before `t0` it holds its first point, after its end its last point,
/// with every derivative zero.
#[derive(Clone, Debug, PartialEq)]
pub struct PiecewisePolynomial {
    t0: f64,
    count: usize,
    segments: [Segment; MAX_SEGMENTS],
}

impl PiecewisePolynomial {
    /// Checks the segments (1 ..= [`MAX_SEGMENTS`], durations positive and finite,
    /// coefficients finite) and places the first at `t0`.
    pub fn new(t0: f64, segments: &[Segment]) -> Result<Self, PolynomialError> {
        if segments.is_empty() {
            return Err(PolynomialError::NoSegments);
        }
        if segments.len() > MAX_SEGMENTS {
            return Err(PolynomialError::TooManySegments {
                count: segments.len(),
            });
        }
        for (k, seg) in segments.iter().enumerate() {
            if !(seg.duration_s.is_finite() && seg.duration_s > 0.0) {
                return Err(PolynomialError::BadDuration {
                    segment: k,
                    value: seg.duration_s,
                });
            }
            for (a, c) in seg.coefficients.iter().enumerate() {
                if let Some((i, &value)) = c.iter().enumerate().find(|(_, x)| !x.is_finite()) {
                    return Err(PolynomialError::NotFinite {
                        segment: k,
                        axis: axis_name(a),
                        index: i,
                        value,
                    });
                }
            }
        }
        let end = t0 + segments.iter().map(|s| s.duration_s).sum::<f64>();
        if !(t0.is_finite() && end.is_finite()) {
            return Err(PolynomialError::BadStartTime { t0 });
        }
        let mut all = [Segment::constant(&Vector3::zeros(), 0.0, 1.0); MAX_SEGMENTS];
        all[..segments.len()].copy_from_slice(segments);
        Ok(Self {
            t0,
            count: segments.len(),
            segments: all,
        })
    }

    /// Start time, s.
    pub fn t0(&self) -> f64 {
        self.t0
    }

    /// The segments, in order.
    pub fn segments(&self) -> &[Segment] {
        &self.segments[..self.count]
    }

    /// Start time of every segment followed by the end time, s (`count + 1` values).
    pub fn joint_times(&self) -> impl Iterator<Item = f64> + '_ {
        std::iter::once(self.t0).chain(self.segments().iter().scan(self.t0, |t, s| {
            *t += s.duration_s;
            Some(*t)
        }))
    }

    /// End time, s.
    pub fn t_end(&self) -> f64 {
        self.joint_times().last().unwrap_or(self.t0)
    }

    /// The segment that holds `t` and the normalised time there, `(k, s)`; `None` before
    /// `t0`, after the end, or for a NaN `t`. A joint belongs to the segment it starts; the
    /// end time to the last segment (`s = 1`).
    pub fn segment_at(&self, t: f64) -> Option<(usize, f64)> {
        if t.is_nan() || t < self.t0 {
            return None;
        }
        let mut start = self.t0;
        for (k, seg) in self.segments().iter().enumerate() {
            let end = start + seg.duration_s;
            if t < end {
                return Some((k, ((t - start) / seg.duration_s).clamp(0.0, 1.0)));
            }
            if k + 1 == self.count && t == end {
                return Some((k, 1.0));
            }
            start = end;
        }
        None
    }

    /// `[p, p', …, p'''']` of every axis (`x, y, z, ψ`) at `t`. Before `t0`: the first point,
    /// after the end: the last point, derivatives zero; NaN everywhere for a NaN `t` (which
    /// the flatness map then refuses as not finite).
    pub fn derivatives(&self, t: f64) -> [[f64; ORDERS]; AXES] {
        if t.is_nan() {
            return [[f64::NAN; ORDERS]; AXES];
        }
        if let Some((k, s)) = self.segment_at(t) {
            return self.segments[k].derivatives(s);
        }
        let (seg, s) = if t < self.t0 {
            (&self.segments[0], 0.0)
        } else {
            (&self.segments[self.count - 1], 1.0)
        };
        seg.derivatives(s).map(|d| [d[0], 0.0, 0.0, 0.0, 0.0])
    }
}

impl Trajectory for PiecewisePolynomial {
    fn flat_output(&self, t: f64) -> FlatOutput {
        flat_output_of(&self.derivatives(t))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A two-segment polynomial with arbitrary coefficients (not a continuous one).
    fn sample_polynomial() -> PiecewisePolynomial {
        let seg = |scale: f64, duration_s: f64| Segment {
            duration_s,
            coefficients: std::array::from_fn(|a| {
                std::array::from_fn(|i| scale * ((a * 7 + i * 3) as f64 * 0.37).sin())
            }),
        };
        PiecewisePolynomial::new(1.5, &[seg(1.0, 0.8), seg(-2.0, 2.5)]).expect("valid")
    }

    #[test]
    fn derivatives_match_central_differences_inside_every_segment() {
        let p = sample_polynomial();
        let h = 1e-6;
        for &t in &[1.5 + 1e-3, 1.9, 2.29, 2.31, 3.0, 4.79] {
            let (up, down, c) = (p.derivatives(t + h), p.derivatives(t - h), p.derivatives(t));
            for a in 0..AXES {
                for k in 0..ORDERS - 1 {
                    let fd = (up[a][k] - down[a][k]) / (2.0 * h);
                    let exact = c[a][k + 1];
                    assert!(
                        (fd - exact).abs() <= 1e-6 * (1.0 + exact.abs()),
                        "t = {t}, axis {a}, order {}: fd {fd}, exact {exact}",
                        k + 1
                    );
                }
            }
        }
    }

    #[test]
    fn a_monomial_has_the_exact_derivatives() {
        // p(s) = s⁹ on T = 2: p(t) = (t/2)⁹, p'''' = 9·8·7·6 t⁵ / 2⁹.
        let mut seg = Segment::constant(&Vector3::zeros(), 0.0, 2.0);
        seg.coefficients[1][9] = 1.0;
        let p = PiecewisePolynomial::new(0.0, &[seg]).expect("valid");
        let t = 1.3_f64;
        let d = p.derivatives(t);
        assert!((d[1][0] - (t / 2.0).powi(9)).abs() < 1e-15);
        assert!((d[1][4] - 3024.0 * t.powi(5) / 512.0).abs() < 1e-12);
        assert_eq!(d[0], [0.0; ORDERS]);
    }

    #[test]
    fn before_the_start_and_after_the_end_it_holds_still() {
        let p = sample_polynomial();
        let first = p.segments()[0].derivatives(0.0);
        let last = p.segments()[1].derivatives(1.0);
        for (t, point) in [
            (0.0, first),
            (-1e9, first),
            (p.t_end() + 1e-9, last),
            (1e9, last),
        ] {
            let d = p.derivatives(t);
            for a in 0..AXES {
                assert_eq!(d[a], [point[a][0], 0.0, 0.0, 0.0, 0.0], "t = {t}");
            }
        }
        // At the end time itself: the last segment at s = 1.
        assert_eq!(p.derivatives(p.t_end()), last);
        assert_eq!(p.segment_at(p.t_end()), Some((1, 1.0)));
        assert_eq!(p.segment_at(1.5 + 0.8), Some((1, 0.0)));
        assert!(p.derivatives(f64::NAN)[0][0].is_nan());
        assert!((p.t_end() - 4.8).abs() < 1e-15);
        let times: Vec<f64> = p.joint_times().collect();
        assert_eq!(times.len(), 3);
    }

    #[test]
    fn bad_segments_are_refused_with_the_segment_named() {
        let ok = Segment::constant(&Vector3::new(1.0, 2.0, -3.0), 0.5, 1.0);
        assert_eq!(
            PiecewisePolynomial::new(0.0, &[]),
            Err(PolynomialError::NoSegments)
        );
        let err = PiecewisePolynomial::new(0.0, &[ok; MAX_SEGMENTS + 1]).expect_err("too many");
        assert_eq!(err, PolynomialError::TooManySegments { count: 33 });
        assert!(err.to_string().contains("at most 32"), "{err}");
        assert!(PiecewisePolynomial::new(0.0, &[ok; MAX_SEGMENTS]).is_ok());
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let mut seg = ok;
            seg.duration_s = bad;
            let err = PiecewisePolynomial::new(0.0, &[ok, seg]).expect_err("bad duration");
            assert!(err.to_string().starts_with("segments[1] duration"), "{err}");
        }
        let mut seg = ok;
        seg.coefficients[YAW][4] = f64::NAN;
        let err = PiecewisePolynomial::new(0.0, &[seg]).expect_err("NaN coefficient");
        assert_eq!(
            err.to_string(),
            "segments[0] coefficient c4 of axis yaw is not finite (NaN)"
        );
        assert!(PiecewisePolynomial::new(f64::INFINITY, &[ok]).is_err());
    }
}
