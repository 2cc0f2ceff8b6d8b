//! Minimum-snap trajectories through waypoints, from the reference's current state.
//!
//! **Problem.** Segments of degree 9 ([`super::polynomial`]) through the points `P_0` (the
//! start state, a [`FlatOutput`]) and the waypoints `P_1 … P_n`, minimising the snap
//!
//! ```text
//! J = Σ_k ∫_{t_k}^{t_{k+1}} |ρ_r''''(t)|² dt        (and ∫ ψ_r''''² for the heading)
//! ```
//!
//! subject to: the start equals the given state through the snap (`ψ` through `ψ''`, all a
//! flat output carries), the position at every waypoint, continuity of every derivative
//! through the snap at every joint, a given velocity at a waypoint where one is given, rest
//! (derivatives zero through the snap) at holds and at the end — unless the last waypoint
//! has a velocity, then the end moves at that velocity with zero acceleration, jerk, snap.
//!
//! **Solution.** This is an equality-constrained QP in the monomial coefficients, and every
//! constraint is "a derivative at a joint has this value" or "two segments share it". So
//! instead of factoring the KKT matrix of all `10 S` coefficients and their multipliers, the
//! constraints are eliminated exactly: each segment is written in its Hermite data (value and
//! first four derivatives at both ends, `c = M h` with the constant, exact matrix `M` below),
//! neighbours share the data of their joint, known data are numbers. What remains is an
//! unconstrained least-squares problem in the free joint derivatives (4 per free joint: 36
//! unknowns for 10 waypoints): a segment's snap integral is exactly a weighted sum of squares
//! at 6 Gauss–Legendre nodes, so `J = |A x − b|²`. Its normal equations `AᵀA x = Aᵀ b` are the
//! KKT system of the reduced QP; factoring them (Cholesky) would square the condition number,
//! which the `T_k⁻⁷` weights make large (a duration ratio `r` gives `r⁷`), so `A` is factored
//! once by Householder QR (nalgebra, columns normalised) and `x, y, z` are solved as three
//! right-hand sides. The heading has a system of its own (its start jerk and snap are free and
//! its value is free where no yaw is given). Consequences: the start state, the waypoint
//! positions and the continuity through the snap hold by construction (to the round-off of
//! the monomial conversion), not to a solver tolerance; an ill-conditioned solve can only
//! cost optimality, and a hopeless one is refused, naming the waypoint (measured: neighbouring
//! durations 300× apart solve; the positions still at 10⁵×, a free heading at both ends of a
//! segment 600× shorter than its neighbour not). The tests check the result against the full
//! KKT system solved by LU.
//!
//! **Heading.** The same machinery and cost (snap of `ψ`), so `ψ` is continuous through its
//! snap at every joint (the flatness map needs `ψ''`); a waypoint without a yaw leaves `ψ`
//! free there; each given yaw is unwrapped to within π of the previous one (so the heading
//! turns the short way; `R_r` only depends on `ψ` modulo 2π).
//!
//! **Holds.** A hold is a constant segment; the joints on both sides are at rest.
//!
//! **Time allocation** ([`Timing`]): either given durations, one per waypoint (the move into
//! it), or from a speed and an acceleration limit through [`rest_to_rest_duration`].

use nalgebra::{DMatrix, Vector3};

use super::polynomial::{
    COEFFICIENTS, MAX_SEGMENTS, ORDERS, PiecewisePolynomial, PolynomialError, Segment, YAW,
    falling_factorial,
};
use crate::flat_output::FlatOutput;

/// Peak speed of the degree-9 rest-to-rest segment over distance `d` in time `T`, in
/// units of `d / T`: its shape is `126 s⁵ − 420 s⁶ + 540 s⁷ − 315 s⁸ + 70 s⁹`, whose slope
/// `630 s⁴ (1 − s)⁴` peaks at `s = 1/2`: `630 / 256`.
pub const REST_TO_REST_PEAK_SPEED: f64 = 630.0 / 256.0;

/// Peak acceleration of the same segment, in units of `d / T²`: `2520 s³(1 − s)³(1 − 2s)`
/// peaks at `s = 1/2 ± 1/√28`: `5040 (3/14)³ / √28 ≈ 9.372`.
pub const REST_TO_REST_PEAK_ACCELERATION: f64 = 9.371_976_218_494_101;

/// A waypoint: where to pass, optionally with which heading and velocity, and how long to
/// stay there.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Waypoint {
    /// NED, m (passed exactly).
    pub position: Vector3<f64>,
    /// Heading `ψ` there, rad; `None`: free (only continuity).
    pub yaw: Option<f64>,
    /// Velocity there, NED, m/s; `None`: free. Not with a hold. On the last waypoint it is
    /// the final velocity (the end then moves on at it, without acceleration).
    pub velocity: Option<Vector3<f64>>,
    /// Time standing still at the waypoint, s (0: pass through).
    pub hold_s: f64,
}

impl Waypoint {
    /// Pass through `position` (free heading and velocity, no hold).
    pub fn at(position: Vector3<f64>) -> Self {
        Self {
            position,
            yaw: None,
            velocity: None,
            hold_s: 0.0,
        }
    }
}

/// How long each move takes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Timing<'a> {
    /// One duration per waypoint: the time of the move into it, s. 0 only for a waypoint at
    /// the position of the point before it that holds there (no move, only the hold).
    Durations(&'a [f64]),
    /// From limits, per move, with [`rest_to_rest_duration`]; a waypoint at the position of
    /// the point before it must have a hold (it then adds only the hold).
    Limits {
        speed_m_s: f64,
        acceleration_m_s2: f64,
    },
}

/// Why no minimum-snap trajectory was made. Waypoints are named by their index in the slice
/// given (`waypoints[i]`), a duration by the waypoint its move goes to.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum MinSnapError {
    #[error("no waypoints: give at least one")]
    NoWaypoints,
    #[error("{count} waypoints, at most {MAX_SEGMENTS} (split the flight into several plans)")]
    TooManyWaypoints { count: usize },
    #[error(
        "the waypoints need {count} segments (moves and holds), at most {MAX_SEGMENTS} fit: \
         drop holds or waypoints"
    )]
    TooManySegments { count: usize },
    #[error("{} is not finite", field_name(*.waypoint, .field))]
    NotFinite {
        /// The waypoint, if the field is one of a waypoint's.
        waypoint: Option<usize>,
        field: &'static str,
    },
    #[error("waypoints[{waypoint}].hold_s must be finite and not negative, got {value}")]
    BadHold { waypoint: usize, value: f64 },
    #[error("{got} durations for {expected} waypoints: give one per waypoint (the move into it)")]
    DurationCount { expected: usize, got: usize },
    #[error(
        "the duration of the move into waypoints[{waypoint}] must be positive and finite, got \
         {value} s (0 only for a waypoint at the position of the point before it, with a hold)"
    )]
    BadDuration { waypoint: usize, value: f64 },
    #[error("{name} must be positive and finite, got {value}")]
    BadLimit { name: &'static str, value: f64 },
    #[error(
        "waypoints[{waypoint}] is at the position of the point before it and has no hold: \
         remove it, give it a hold, or give segment durations"
    )]
    ZeroDistance { waypoint: usize },
    #[error(
        "waypoints[{waypoint}] has a velocity, but the vehicle stands still there (a hold of \
         its own or of a next waypoint at the same position): drop the velocity or the hold"
    )]
    VelocityAtHold { waypoint: usize },
    #[error(
        "waypoints[{waypoint}] holds at the start position but the start state is moving: a \
         hold there would be a jump; move the waypoint away from the start"
    )]
    HoldAtMovingStart { waypoint: usize },
    #[error(
        "waypoints[{waypoint}] is at the position of the point before it with another yaw: \
         turning needs time; give segment durations with a move into it"
    )]
    TurnInPlace { waypoint: usize },
    #[error(
        "the minimum-snap system of the {axes} is singular at {joint} (derivative {order}): \
         the segment durations around it are too unequal; make them more even (for the \
         headings, a yaw given there also helps)"
    )]
    Singular {
        axes: &'static str,
        joint: Joint,
        order: usize,
    },
    #[error("the minimum-snap solution is not a trajectory: {0}")]
    Polynomial(#[from] PolynomialError),
}

impl MinSnapError {
    /// The same error with every waypoint index shifted by `offset`: for a caller whose list
    /// has `offset` entries before the waypoints it passed (e.g. its start).
    pub fn renumbered(self, offset: usize) -> Self {
        use MinSnapError as E;
        let joint = |j: Joint| match j {
            Joint::Start => Joint::Start,
            Joint::Arrival(i) => Joint::Arrival(i + offset),
            Joint::HoldEnd(i) => Joint::HoldEnd(i + offset),
        };
        match self {
            E::NotFinite {
                waypoint: Some(w),
                field,
            } => E::NotFinite {
                waypoint: Some(w + offset),
                field,
            },
            E::BadHold { waypoint, value } => E::BadHold {
                waypoint: waypoint + offset,
                value,
            },
            E::BadDuration { waypoint, value } => E::BadDuration {
                waypoint: waypoint + offset,
                value,
            },
            E::ZeroDistance { waypoint } => E::ZeroDistance {
                waypoint: waypoint + offset,
            },
            E::VelocityAtHold { waypoint } => E::VelocityAtHold {
                waypoint: waypoint + offset,
            },
            E::HoldAtMovingStart { waypoint } => E::HoldAtMovingStart {
                waypoint: waypoint + offset,
            },
            E::TurnInPlace { waypoint } => E::TurnInPlace {
                waypoint: waypoint + offset,
            },
            E::Singular {
                axes,
                joint: j,
                order,
            } => E::Singular {
                axes,
                joint: joint(j),
                order,
            },
            other => other,
        }
    }
}

/// Duration of a move over `distance_m` (m) that keeps the degree-9 rest-to-rest segment
/// within `speed_m_s` and `acceleration_m_s2`:
///
/// ```text
/// T = max( κ_v d / v_max,  sqrt(κ_a d / a_max) ),   κ_v = 630/256 ≈ 2.461,  κ_a ≈ 9.372
/// ```
///
/// ([`REST_TO_REST_PEAK_SPEED`], [`REST_TO_REST_PEAK_ACCELERATION`]). A segment from rest to
/// rest reaches exactly the binding limit; through waypoints the vehicle does not stop, and
/// the peaks are usually lower (check with [`super::feasibility`]).
pub fn rest_to_rest_duration(distance_m: f64, speed_m_s: f64, acceleration_m_s2: f64) -> f64 {
    (REST_TO_REST_PEAK_SPEED * distance_m / speed_m_s)
        .max((REST_TO_REST_PEAK_ACCELERATION * distance_m / acceleration_m_s2).sqrt())
}

/// `24 M` for the rows `c_5 … c_9` of the map `c = M h` from a segment's Hermite data
/// `h = [p(0), p'(0), …, p''''(0), p(1), …, p''''(1)]` (derivatives in normalised time) to its
/// monomial coefficients; `c_j = h_j / j!` for `j < 5`. Exact integers (checked in the tests).
const HERMITE_TO_MONOMIAL_X24: [[i64; 10]; 5] = [
    [-3024, -1680, -420, -60, -5, 3024, -1344, 252, -24, 1],
    [10080, 5376, 1260, 160, 10, -10080, 4704, -924, 92, -4],
    [-12960, -6720, -1512, -180, -10, 12960, -6240, 1272, -132, 6],
    [7560, 3840, 840, 96, 5, -7560, 3720, -780, 84, -4],
    [-1680, -840, -180, -20, -1, 1680, -840, 180, -20, 1],
];

/// `24 M` in full (10 × 10).
const fn hermite_to_monomial_x24(i: usize, j: usize) -> i64 {
    if i < 5 {
        const DIAG: [i64; 5] = [24, 24, 12, 4, 1]; // 24 / j!
        if i == j { DIAG[i] } else { 0 }
    } else {
        HERMITE_TO_MONOMIAL_X24[i - 5][j]
    }
}

/// 6-point Gauss–Legendre rule on `[0, 1]`, `(node, weight)`: exact for polynomials up to
/// degree 11, so for the squared snap (degree 10) of a segment.
const GAUSS_LEGENDRE_6: [(f64, f64); 6] = {
    // Nodes ±ξ and weights on [−1, 1].
    const XI: [(f64, f64); 3] = [
        (0.238_619_186_083_196_9, 0.467_913_934_572_691_05),
        (0.661_209_386_466_264_5, 0.360_761_573_048_138_6),
        (0.932_469_514_203_152, 0.171_324_492_379_170_35),
    ];
    let mut out = [(0.0, 0.0); 6];
    let mut i = 0;
    while i < 3 {
        out[2 * i] = ((1.0 - XI[i].0) / 2.0, XI[i].1 / 2.0);
        out[2 * i + 1] = ((1.0 + XI[i].0) / 2.0, XI[i].1 / 2.0);
        i += 1;
    }
    out
};

/// `d⁴φ_l/ds⁴` at `s` of the Hermite basis polynomial `φ_l` (column `l` of `M`, the
/// polynomial whose Hermite data are the unit vector `l`).
fn hermite_basis_snap(l: usize, s: f64) -> f64 {
    let mut acc = 0.0;
    for i in (4..COEFFICIENTS).rev() {
        acc = acc * s + falling_factorial(i, 4) * hermite_to_monomial_x24(i, l) as f64 / 24.0;
    }
    acc
}

/// Monomial coefficients of the degree-9 segment with Hermite data `a` at `s = 0` and `b` at
/// `s = 1` (value and derivatives in normalised time): `c = M [a; b]`, with `b_0 − a_0`
/// formed first (the value columns of `M` are opposite), so a large offset costs no precision.
pub fn monomial_from_hermite(a: &[f64; ORDERS], b: &[f64; ORDERS]) -> [f64; COEFFICIENTS] {
    const INV_FACTORIAL: [f64; ORDERS] = [1.0, 1.0, 0.5, 1.0 / 6.0, 1.0 / 24.0];
    let h = [
        0.0,
        a[1],
        a[2],
        a[3],
        a[4],
        b[0] - a[0],
        b[1],
        b[2],
        b[3],
        b[4],
    ];
    let mut c = [0.0; COEFFICIENTS];
    for j in 0..ORDERS {
        c[j] = a[j] * INV_FACTORIAL[j];
    }
    for (row, cj) in HERMITE_TO_MONOMIAL_X24.iter().zip(c[ORDERS..].iter_mut()) {
        *cj = row.iter().zip(h).map(|(&m, x)| m as f64 * x).sum::<f64>() / 24.0;
    }
    c
}

/// A joint of the plan (where two segments meet), as messages name it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Joint {
    Start,
    /// Arrival at `waypoints[i]`.
    Arrival(usize),
    /// End of the hold at `waypoints[i]`.
    HoldEnd(usize),
}

impl std::fmt::Display for Joint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Joint::Start => write!(f, "the start"),
            Joint::Arrival(i) => write!(f, "waypoints[{i}]"),
            Joint::HoldEnd(i) => write!(f, "the end of the hold at waypoints[{i}]"),
        }
    }
}

/// A derivative at a joint, for `A` axes that share which ones are known.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Slot<const A: usize> {
    /// An unknown of the QP.
    Free,
    /// Known (SI units).
    Fixed([f64; A]),
    /// The same unknown or value as this derivative at an earlier joint (across a hold).
    SameAs(usize),
}

/// Which derivatives of every joint are known, for `A` axes.
struct Slots<const A: usize> {
    joints: Vec<[Slot<A>; ORDERS]>,
}

/// `a` and `b` agree to round-off.
fn agree(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * a.abs().max(b.abs()).max(1.0)
}

impl<const A: usize> Slots<A> {
    fn root(&self, joint: usize, order: usize) -> usize {
        let mut j = joint;
        while let Slot::SameAs(k) = self.joints[j][order] {
            j = k;
        }
        j
    }

    /// Fixes a derivative; `false` if it is already fixed to another value.
    fn fix(&mut self, joint: usize, order: usize, value: [f64; A]) -> bool {
        let j = self.root(joint, order);
        match self.joints[j][order] {
            Slot::Fixed(old) => old.iter().zip(value).all(|(&o, v)| agree(o, v)),
            _ => {
                self.joints[j][order] = Slot::Fixed(value);
                true
            }
        }
    }
}

/// A segment of the plan: duration and whether it is a hold.
#[derive(Clone, Copy, Debug)]
struct Piece {
    duration_s: f64,
    hold: bool,
}

/// Minimises the snap of `A` axes over the pieces, given which joint derivatives are known;
/// returns every joint's derivatives (SI units). Values (order 0) are solved for relative to
/// the start's, for conditioning.
fn solve_axes<const A: usize>(
    slots: &Slots<A>,
    pieces: &[Piece],
    tags: &[Joint],
    axes: &'static str,
) -> Result<Vec<[[f64; A]; ORDERS]>, MinSnapError> {
    let offset = match slots.joints[0][0] {
        Slot::Fixed(v) => v,
        _ => [0.0; A],
    };
    // Number the unknowns; `index[j][o]` is the unknown of a free derivative.
    let mut index = vec![[None; ORDERS]; slots.joints.len()];
    let mut owner = Vec::new();
    for (j, (joint, unknowns)) in slots.joints.iter().zip(index.iter_mut()).enumerate() {
        for (o, (slot, unknown)) in joint.iter().zip(unknowns.iter_mut()).enumerate() {
            if let Slot::Free = slot {
                *unknown = Some(owner.len());
                owner.push((j, o));
            }
        }
    }
    let known = |j: usize, o: usize| match slots.joints[slots.root(j, o)][o] {
        Slot::Fixed(v) if o == 0 => Some(std::array::from_fn(|a| v[a] - offset[a])),
        Slot::Fixed(v) => Some(v),
        _ => None,
    };
    let unknown = |j: usize, o: usize| index[slots.root(j, o)][o];
    let n = owner.len();
    // J = Σ_k T_k⁻⁷ Σ_i w_i q_k(s_i)² with q_k = d⁴p/ds⁴ = Σ_l φ_l''''(s) T_k^(o_l) d_l over the
    // ten Hermite slots l of each moving piece: per node one row √w_i T_k^(o_l − 7/2) φ_l''''(s_i),
    // the free slots into `a`, the known ones (times their values) into the right-hand side.
    let basis: [[f64; 2 * ORDERS]; 6] = GAUSS_LEGENDRE_6
        .map(|(node, weight)| std::array::from_fn(|l| weight.sqrt() * hermite_basis_snap(l, node)));
    let moving: Vec<(usize, &Piece)> = pieces.iter().enumerate().filter(|(_, p)| !p.hold).collect();
    let m = basis.len() * moving.len();
    let mut a = DMatrix::<f64>::zeros(m, n);
    let mut b = DMatrix::<f64>::zeros(m, A);
    for (block, (k, piece)) in moving.iter().enumerate() {
        let time_scale: [f64; ORDERS] =
            std::array::from_fn(|o| piece.duration_s.powf(o as f64 - 3.5));
        for (i, row) in basis.iter().enumerate() {
            let r = block * basis.len() + i;
            for (l, phi) in row.iter().enumerate() {
                let (j, o) = (k + l / ORDERS, l % ORDERS);
                let coefficient = phi * time_scale[o];
                match unknown(j, o) {
                    Some(c) => a[(r, c)] += coefficient,
                    None => {
                        let v = known(j, o).unwrap_or([0.0; A]);
                        for (axis, value) in v.iter().enumerate() {
                            b[(r, axis)] -= coefficient * value;
                        }
                    }
                }
            }
        }
    }
    let x = least_squares(a, b).map_err(|i| {
        let (joint, order) = owner[i];
        MinSnapError::Singular {
            axes,
            joint: tags[joint],
            order,
        }
    })?;
    Ok((0..slots.joints.len())
        .map(|j| {
            std::array::from_fn(
                |o| match (unknown(j, o), slots.joints[slots.root(j, o)][o]) {
                    (Some(i), _) if o == 0 => std::array::from_fn(|a| x[(i, a)] + offset[a]),
                    (Some(i), _) => std::array::from_fn(|a| x[(i, a)]),
                    // Known values as given (not shifted and back: waypoints stay exact).
                    (None, Slot::Fixed(v)) => v,
                    (None, _) => [0.0; A],
                },
            )
        })
        .collect())
}

/// Smallest admissible `|R_jj|` of the QR factor of the column-normalised system: below it
/// the unknown `j` is (numerically) determined by the ones before it.
const MIN_R_DIAGONAL: f64 = 1e-10;

/// `x` minimising `|a x − b|` for every column of `b` (one per axis): columns of `a`
/// normalised, Householder QR factored once, `Qᵀ b`, back substitution. Fails with the index
/// of the first unknown whose column is (nearly) dependent on the ones before it.
fn least_squares(a: DMatrix<f64>, b: DMatrix<f64>) -> Result<DMatrix<f64>, usize> {
    let (m, n) = a.shape();
    if n == 0 {
        return Ok(DMatrix::zeros(0, b.ncols()));
    }
    if m < n {
        return Err(m);
    }
    let norms: Vec<f64> = a.column_iter().map(|c| c.norm()).collect();
    if let Some(j) = norms.iter().position(|x| !(x.is_finite() && *x > 0.0)) {
        return Err(j);
    }
    let scaled = DMatrix::from_fn(m, n, |i, j| a[(i, j)] / norms[j]);
    let qr = scaled.qr();
    let mut qtb = b;
    qr.q_tr_mul(&mut qtb);
    let r = qr.r();
    if let Some(j) = (0..n).find(|&j| r[(j, j)].is_nan() || r[(j, j)].abs() < MIN_R_DIAGONAL) {
        return Err(j);
    }
    let y = r.solve_upper_triangular(&qtb.rows(0, n)).ok_or(0_usize)?;
    let x = DMatrix::from_fn(n, y.ncols(), |j, c| y[(j, c)] / norms[j]);
    match (0..n).find(|&j| x.row(j).iter().any(|v| !v.is_finite())) {
        Some(j) => Err(j),
        None => Ok(x),
    }
}

/// `waypoints[i].field`, or `field`.
fn field_name(waypoint: Option<usize>, field: &str) -> String {
    match waypoint {
        Some(i) => format!("waypoints[{i}].{field}"),
        None => field.to_string(),
    }
}

fn finite(
    waypoint: Option<usize>,
    field: &'static str,
    values: &[f64],
) -> Result<(), MinSnapError> {
    if values.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(MinSnapError::NotFinite { waypoint, field })
    }
}

/// Checks the inputs: counts, finiteness, holds, durations and limits.
fn validate(
    t0: f64,
    start: &FlatOutput,
    waypoints: &[Waypoint],
    timing: &Timing,
) -> Result<(), MinSnapError> {
    if waypoints.is_empty() {
        return Err(MinSnapError::NoWaypoints);
    }
    if waypoints.len() > MAX_SEGMENTS {
        return Err(MinSnapError::TooManyWaypoints {
            count: waypoints.len(),
        });
    }
    finite(None, "t0", &[t0])?;
    let state: Vec<f64> = start.rho.iter().flat_map(|v| v.iter().copied()).collect();
    finite(None, "the start state (position through snap)", &state)?;
    finite(None, "the start heading (yaw through yaw'')", &start.psi)?;
    for (i, w) in waypoints.iter().enumerate() {
        finite(Some(i), "position", w.position.as_slice())?;
        if let Some(y) = w.yaw {
            finite(Some(i), "yaw", &[y])?;
        }
        if let Some(v) = w.velocity {
            finite(Some(i), "velocity", v.as_slice())?;
            if w.hold_s > 0.0 {
                return Err(MinSnapError::VelocityAtHold { waypoint: i });
            }
        }
        if !(w.hold_s.is_finite() && w.hold_s >= 0.0) {
            return Err(MinSnapError::BadHold {
                waypoint: i,
                value: w.hold_s,
            });
        }
    }
    match *timing {
        Timing::Durations(d) if d.len() != waypoints.len() => Err(MinSnapError::DurationCount {
            expected: waypoints.len(),
            got: d.len(),
        }),
        Timing::Durations(_) => Ok(()),
        Timing::Limits {
            speed_m_s,
            acceleration_m_s2,
        } => {
            for (name, value) in [
                ("the speed limit", speed_m_s),
                ("the acceleration limit", acceleration_m_s2),
            ] {
                if !(value.is_finite() && value > 0.0) {
                    return Err(MinSnapError::BadLimit { name, value });
                }
            }
            Ok(())
        }
    }
}

/// The minimum-snap trajectory from `start` (the reference's state at `t0`, s) through
/// `waypoints`, timed by `timing`. Its value and derivatives at `t0` are `start`'s (position
/// through snap, heading through `ψ''`), so replacing a running reference by it at `t0`
/// makes no jump.
pub fn min_snap(
    t0: f64,
    start: &FlatOutput,
    waypoints: &[Waypoint],
    timing: &Timing,
) -> Result<PiecewisePolynomial, MinSnapError> {
    validate(t0, start, waypoints, timing)?;
    let zero3 = [0.0; 3];
    let mut pos = Slots::<3> {
        joints: vec![std::array::from_fn(|o| Slot::Fixed(start.rho[o].into()))],
    };
    let mut yaw = Slots::<1> {
        joints: vec![[
            Slot::Fixed([start.psi[0]]),
            Slot::Fixed([start.psi[1]]),
            Slot::Fixed([start.psi[2]]),
            Slot::Free,
            Slot::Free,
        ]],
    };
    let mut tags = vec![Joint::Start];
    let mut pieces: Vec<Piece> = Vec::with_capacity(2 * waypoints.len());
    let (mut previous, mut last_yaw) = (start.rho[0], start.psi[0]);
    for (i, w) in waypoints.iter().enumerate() {
        let distance = (w.position - previous).norm();
        let duration = match *timing {
            Timing::Durations(d) => d[i],
            Timing::Limits {
                speed_m_s,
                acceleration_m_s2,
            } if distance > 0.0 => rest_to_rest_duration(distance, speed_m_s, acceleration_m_s2),
            Timing::Limits { .. } if w.hold_s > 0.0 => 0.0,
            Timing::Limits { .. } => return Err(MinSnapError::ZeroDistance { waypoint: i }),
        };
        let merged = duration == 0.0 && distance == 0.0 && w.hold_s > 0.0;
        let timed = merged || (duration.is_finite() && duration > 0.0);
        if !timed {
            return Err(MinSnapError::BadDuration {
                waypoint: i,
                value: duration,
            });
        }
        // The joint where the vehicle reaches the waypoint: a new one after a move, or the
        // previous point's (same position) when only a hold follows.
        if !merged {
            pieces.push(Piece {
                duration_s: duration,
                hold: false,
            });
            let mut p = [Slot::Free; ORDERS];
            p[0] = Slot::Fixed(w.position.into());
            pos.joints.push(p);
            yaw.joints.push([Slot::Free; ORDERS]);
            tags.push(Joint::Arrival(i));
        }
        let arrival = tags.len() - 1;
        if let Some(y) = w.yaw {
            let y = y + std::f64::consts::TAU * ((last_yaw - y) / std::f64::consts::TAU).round();
            last_yaw = y;
            if !yaw.fix(arrival, 0, [y]) {
                return Err(MinSnapError::TurnInPlace { waypoint: i });
            }
        }
        // Cannot conflict (a new joint; a velocity with a hold is refused above), checked anyway.
        if let Some(v) = w.velocity
            && !pos.fix(arrival, 1, v.into())
        {
            return Err(MinSnapError::VelocityAtHold { waypoint: i });
        }
        if w.hold_s > 0.0 {
            for o in 1..ORDERS {
                if !(pos.fix(arrival, o, zero3) && yaw.fix(arrival, o, [0.0])) {
                    return Err(match tags[arrival] {
                        Joint::Arrival(k) => MinSnapError::VelocityAtHold { waypoint: k },
                        _ => MinSnapError::HoldAtMovingStart { waypoint: i },
                    });
                }
            }
            pieces.push(Piece {
                duration_s: w.hold_s,
                hold: true,
            });
            let mut p = [Slot::Fixed(zero3); ORDERS];
            p[0] = Slot::Fixed(w.position.into());
            let mut q = [Slot::Fixed([0.0]); ORDERS];
            q[0] = Slot::SameAs(yaw.root(arrival, 0));
            pos.joints.push(p);
            yaw.joints.push(q);
            tags.push(Joint::HoldEnd(i));
        }
        previous = w.position;
    }
    if pieces.len() > MAX_SEGMENTS {
        return Err(MinSnapError::TooManySegments {
            count: pieces.len(),
        });
    }
    // The end: at rest, or moving on at the last waypoint's velocity.
    let end = tags.len() - 1;
    let final_velocity = waypoints
        .last()
        .and_then(|w| w.velocity)
        .map_or(zero3, Into::into);
    for o in 1..ORDERS {
        let v = if o == 1 { final_velocity } else { zero3 };
        // Cannot conflict (the end is a new joint or a hold's end, and a hold has no
        // velocity), checked anyway.
        if !(pos.fix(end, o, v) && yaw.fix(end, o, [0.0])) {
            return Err(MinSnapError::VelocityAtHold {
                waypoint: waypoints.len() - 1,
            });
        }
    }
    let p = solve_axes(&pos, &pieces, &tags, "positions")?;
    let y = solve_axes(&yaw, &pieces, &tags, "headings")?;
    let segments: Vec<Segment> = pieces
        .iter()
        .enumerate()
        .map(|(k, piece)| {
            let scale: [f64; ORDERS] = std::array::from_fn(|o| piece.duration_s.powi(o as i32));
            let hermite = |j: usize, a: usize| -> [f64; ORDERS] {
                std::array::from_fn(|o| scale[o] * if a == YAW { y[j][o][0] } else { p[j][o][a] })
            };
            Segment {
                duration_s: piece.duration_s,
                coefficients: std::array::from_fn(|a| {
                    monomial_from_hermite(&hermite(k, a), &hermite(k + 1, a))
                }),
            }
        })
        .collect();
    Ok(PiecewisePolynomial::new(t0, &segments)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::{Hover, Trajectory};
    use crate::trajectory::polynomial::{AXES, falling_factorial, time_derivatives};
    use proptest::prelude::*;

    /// `|a − b| ≤ tol |a|` (relative; exact zeros must be met exactly).
    fn rel_close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * a.abs()
    }

    fn at_rest(position: [f64; 3], yaw: f64) -> FlatOutput {
        let mut f = Hover {
            position: position.into(),
        }
        .flat_output(0.0);
        f.psi[0] = yaw;
        f
    }

    /// The round-off scale of derivative k of every axis: the largest `Σ_i i!/(i−k)! |c_i| / T^k`
    /// over the segments (the size of the terms whose sum is the derivative at `s = 1`).
    fn round_off_scales(p: &PiecewisePolynomial) -> [[f64; ORDERS]; AXES] {
        let mut scale = [[f64::MIN_POSITIVE; ORDERS]; AXES];
        for seg in p.segments() {
            for (c, axis) in seg.coefficients.iter().zip(scale.iter_mut()) {
                for (k, sk) in axis.iter_mut().enumerate() {
                    let terms: f64 = (k..COEFFICIENTS)
                        .map(|i| falling_factorial(i, k) * c[i].abs())
                        .sum();
                    *sk = sk.max(terms / seg.duration_s.powi(k as i32));
                }
            }
        }
        scale
    }

    /// Left and right limits agree through the snap at every joint (ψ too), to 1e-9 of the
    /// round-off scale of that derivative; returns the largest relative mismatch.
    fn assert_continuous(p: &PiecewisePolynomial) -> f64 {
        let scale = round_off_scales(p);
        let mut worst = 0.0_f64;
        for (k, pair) in p.segments().windows(2).enumerate() {
            let (left, right) = (pair[0].derivatives(1.0), pair[1].derivatives(0.0));
            for a in 0..AXES {
                for o in 0..ORDERS {
                    let e = (left[a][o] - right[a][o]).abs() / scale[a][o];
                    worst = worst.max(e);
                    assert!(
                        e <= 1e-9,
                        "joint {} axis {a} order {o}: left {} right {}",
                        k + 1,
                        left[a][o],
                        right[a][o]
                    );
                }
            }
        }
        worst
    }

    /// The end: at rest (derivatives 1…4 zero to 1e-9 of their round-off scale), and exactly
    /// still after.
    fn assert_ends_at_rest(p: &PiecewisePolynomial, last: &Vector3<f64>) {
        let scale = round_off_scales(p);
        let end = p.derivatives(p.t_end());
        for a in 0..AXES {
            for o in 1..ORDERS {
                assert!(
                    end[a][o].abs() <= 1e-9 * scale[a][o],
                    "axis {a} order {o}: {}",
                    end[a][o]
                );
            }
        }
        let after = p.flat_output(p.t_end() + 1.0);
        assert_eq!(after.rho[0], p.flat_output(p.t_end()).rho[0]);
        assert!((after.rho[0] - last).norm() <= 1e-9 * (1.0 + last.norm()));
        assert!(after.rho[1..].iter().all(|v| *v == Vector3::zeros()));
    }

    fn arb_vec(r: f64) -> impl Strategy<Value = Vector3<f64>> {
        (-r..r, -r..r, -r..r).prop_map(|(x, y, z)| Vector3::new(x, y, z))
    }

    prop_compose! {
        fn arb_start()(
            p in arb_vec(20.0), v in arb_vec(3.0), a in arb_vec(3.0), j in arb_vec(5.0),
            s in arb_vec(10.0), psi in -3.0..3.0_f64, dpsi in -1.0..1.0_f64, ddpsi in -1.0..1.0_f64,
        ) -> FlatOutput {
            FlatOutput { rho: [p, v, a, j, s], psi: [psi, dpsi, ddpsi] }
        }
    }

    prop_compose! {
        fn arb_waypoint()(
            offset in arb_vec(5.0), yaw in proptest::option::of(-4.0..4.0_f64),
            hold in prop_oneof![3 => Just(0.0), 1 => 0.2..2.0_f64],
        ) -> Waypoint {
            Waypoint { position: offset, yaw, velocity: None, hold_s: hold }
        }
    }

    /// Waypoints as offsets from the start, made absolute, and one duration each.
    fn plan_inputs() -> impl Strategy<Value = (FlatOutput, Vec<Waypoint>, Vec<f64>, f64)> {
        (
            arb_start(),
            proptest::collection::vec(arb_waypoint(), 1..7),
            proptest::collection::vec(0.3..4.0_f64, 7),
            -100.0..100.0_f64,
        )
            .prop_map(|(start, mut wps, durations, t0)| {
                let mut at = start.rho[0];
                for w in wps.iter_mut() {
                    at += w.position;
                    w.position = at;
                }
                let n = wps.len();
                (start, wps, durations[..n].to_vec(), t0)
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn a_plan_starts_exactly_at_the_given_state_through_snap(
            (start, wps, durations, t0) in plan_inputs()
        ) {
            let p = min_snap(t0, &start, &wps, &Timing::Durations(&durations)).expect("plannable");
            let got = p.flat_output(t0);
            for k in 0..ORDERS {
                for a in 0..3 {
                    prop_assert!(
                        rel_close(start.rho[k][a], got.rho[k][a], 1e-9),
                        "rho[{k}][{a}]: {} vs {}", start.rho[k][a], got.rho[k][a]
                    );
                }
            }
            for k in 0..3 {
                prop_assert!(rel_close(start.psi[k], got.psi[k], 1e-9), "psi[{k}]");
            }
        }

        #[test]
        fn a_plan_passes_every_waypoint_is_continuous_through_snap_and_ends_at_rest(
            (start, wps, durations, t0) in plan_inputs()
        ) {
            let p = min_snap(t0, &start, &wps, &Timing::Durations(&durations)).expect("plannable");
            // Each waypoint is the start of the segment after its move (exact) and the end of
            // the move (round-off); a given yaw is met modulo 2π.
            let mut times = p.joint_times();
            times.next();
            for w in &wps {
                let t = times.next().expect("a joint per move");
                let (k, s) = p.segment_at(t).expect("inside");
                let right = p.flat_output(t);
                let exact = k + 1 < p.segments().len() || s == 0.0;
                if exact {
                    prop_assert_eq!(right.rho[0], w.position);
                }
                let left = p.segments()[p.segment_at(t - 1e-12).map_or(0, |x| x.0)].derivatives(1.0);
                let left = Vector3::new(left[0][0], left[1][0], left[2][0]);
                prop_assert!((left - w.position).norm() <= 1e-9 * (1.0 + w.position.norm()));
                if let Some(y) = w.yaw {
                    // The end of the last move is reached with round-off, as its position.
                    let d = (right.psi[0] - y) / std::f64::consts::TAU;
                    let tolerance = if exact { 1e-12 } else { 1e-9 * (1.0 + y.abs()) };
                    prop_assert!((d - d.round()).abs() < tolerance, "yaw {} vs {y}", right.psi[0]);
                }
                if w.hold_s > 0.0 {
                    times.next();
                }
            }
            assert_continuous(&p);
            let last = wps.last().expect("non-empty").position;
            assert_ends_at_rest(&p, &last);
        }

        #[test]
        fn a_replan_from_a_running_trajectory_continues_it_through_snap(
            (start, wps, durations, t0) in plan_inputs(),
            at in 0.0..1.0_f64,
            next in proptest::collection::vec(arb_waypoint(), 1..4),
        ) {
            let first = min_snap(t0, &start, &wps, &Timing::Durations(&durations)).expect("plannable");
            let t_r = t0 + at * (first.t_end() - t0);
            let state = first.flat_output(t_r);
            let mut next = next;
            let mut pos = state.rho[0];
            for w in next.iter_mut() {
                pos += w.position + Vector3::new(0.5, 0.0, 0.0);
                w.position = pos;
            }
            let limits = Timing::Limits { speed_m_s: 2.0, acceleration_m_s2: 3.0 };
            let second = min_snap(t_r, &state, &next, &limits).expect("plannable");
            let (a, b) = (first.flat_output(t_r), second.flat_output(t_r));
            for k in 0..ORDERS {
                for i in 0..3 {
                    prop_assert!(rel_close(a.rho[k][i], b.rho[k][i], 1e-9), "rho[{k}][{i}]");
                }
            }
            for k in 0..3 {
                prop_assert!(rel_close(a.psi[k], b.psi[k], 1e-9), "psi[{k}]");
            }
            assert_continuous(&second);
        }
    }

    #[test]
    fn the_hermite_map_inverts_the_end_values_exactly() {
        // End values of c = M h, in integers: H (24 M) = 24 I, H the map from coefficients
        // to [p(0) … p''''(0), p(1) … p''''(1)].
        for row in 0..10 {
            for col in 0..10 {
                let sum: i64 = (0..10)
                    .map(|i| {
                        let h = if row < 5 {
                            if i == row {
                                falling_factorial(i, i) as i64
                            } else {
                                0
                            }
                        } else {
                            falling_factorial(i, row - 5) as i64
                        };
                        h * hermite_to_monomial_x24(i, col)
                    })
                    .sum();
                assert_eq!(sum, if row == col { 24 } else { 0 }, "({row}, {col})");
            }
        }
    }

    /// `i! / (i − 4)!` as an integer.
    const fn snap_factor(i: usize) -> i128 {
        if i < 4 {
            0
        } else {
            (i * (i - 1) * (i - 2) * (i - 3)) as i128
        }
    }

    /// `Q_h = Mᵀ Q M`: the snap cost `∫₀¹ (d⁴p/ds⁴)² ds = hᵀ Q_h h` of a segment in its Hermite
    /// data, with `Q_kl = k!/(k−4)! l!/(l−4)! / (k + l − 7)` for the monomials. Computed exactly in
    /// integers (`27720 = lcm(1 … 11)`, `576 = 24²`), rounded once.
    const fn snap_cost_hermite() -> [[f64; 10]; 10] {
        let mut out = [[0.0; 10]; 10];
        let mut i = 0;
        while i < 10 {
            let mut j = 0;
            while j < 10 {
                let mut n: i128 = 0;
                let mut k = 4;
                while k < 10 {
                    let mut l = 4;
                    while l < 10 {
                        n += hermite_to_monomial_x24(k, i) as i128
                            * hermite_to_monomial_x24(l, j) as i128
                            * snap_factor(k)
                            * snap_factor(l)
                            * (27720 / (k + l - 7) as i128);
                        l += 1;
                    }
                    k += 1;
                }
                out[i][j] = n as f64 / (576.0 * 27720.0);
                j += 1;
            }
            i += 1;
        }
        out
    }

    const SNAP_COST_HERMITE: [[f64; 10]; 10] = snap_cost_hermite();

    #[test]
    fn the_quadrature_rows_give_the_exact_snap_cost_and_the_hermite_data_are_the_end_values() {
        let a = [0.3, -1.2, 0.7, 2.0, -3.0];
        let b = [1.1, 0.4, -0.9, 0.5, 1.5];
        let h = [a, b].concat();
        let exact: f64 = (0..10)
            .flat_map(|i| (0..10).map(move |j| (i, j)))
            .map(|(i, j)| h[i] * SNAP_COST_HERMITE[i][j] * h[j])
            .sum();
        let quadrature: f64 = GAUSS_LEGENDRE_6
            .iter()
            .map(|&(s, w)| {
                w * (0..10)
                    .map(|l| hermite_basis_snap(l, s) * h[l])
                    .sum::<f64>()
                    .powi(2)
            })
            .sum();
        assert!(
            (exact - quadrature).abs() < 1e-12 * exact,
            "{exact} vs {quadrature}"
        );
        // The monomials of the Hermite data have them as end values, and their snap is the basis'.
        let c = monomial_from_hermite(&a, &b);
        let ends = [
            time_derivatives(&c, 0.0, 1.0),
            time_derivatives(&c, 1.0, 1.0),
        ];
        for k in 0..ORDERS {
            assert!(
                (ends[0][k] - a[k]).abs() < 1e-14,
                "order {k} at 0: {}",
                ends[0][k] - a[k]
            );
            // At s = 1 the sum of terms of size ~1e5 (round-off).
            assert!(
                (ends[1][k] - b[k]).abs() < 1e-10,
                "order {k} at 1: {}",
                ends[1][k] - b[k]
            );
        }
        let terms: f64 = (4..COEFFICIENTS)
            .map(|i| falling_factorial(i, 4) * c[i].abs())
            .sum();
        for &s in &[0.0, 0.3, 0.77, 1.0] {
            let snap: f64 = (0..10).map(|l| hermite_basis_snap(l, s) * h[l]).sum();
            let e = (snap - time_derivatives(&c, s, 1.0)[4]).abs();
            assert!(e < 1e-14 * terms, "s = {s}: {e} of {terms}");
        }
    }

    /// The textbook formulation, for one axis without holds or velocities: the KKT system
    /// of all monomial coefficients with every constraint as a row, solved by LU.
    fn kkt_solution(start: [f64; 5], points: &[f64], durations: &[f64]) -> Vec<f64> {
        let s = durations.len();
        let n = COEFFICIENTS * s;
        let mut rows: Vec<(Vec<f64>, f64)> = Vec::new();
        let deriv_row = |k: usize, order: usize, at_end: bool| {
            let mut r = vec![0.0; n];
            for i in 0..COEFFICIENTS {
                let v = if at_end {
                    falling_factorial(i, order)
                } else if i == order {
                    falling_factorial(i, i)
                } else {
                    0.0
                };
                r[k * COEFFICIENTS + i] = v / durations[k].powi(order as i32);
            }
            r
        };
        for (o, &v) in start.iter().enumerate() {
            rows.push((deriv_row(0, o, false), v));
        }
        for (k, &point) in points.iter().enumerate() {
            rows.push((deriv_row(k, 0, true), point));
            if k + 1 < s {
                rows.push((deriv_row(k + 1, 0, false), point));
                for o in 1..ORDERS {
                    let l = deriv_row(k, o, true);
                    let r = deriv_row(k + 1, o, false);
                    rows.push((l.iter().zip(&r).map(|(a, b)| a - b).collect(), 0.0));
                }
            } else {
                for o in 1..ORDERS {
                    rows.push((deriv_row(k, o, true), 0.0));
                }
            }
        }
        let m = rows.len();
        let mut kkt = DMatrix::<f64>::zeros(n + m, n + m);
        let mut rhs = nalgebra::DVector::<f64>::zeros(n + m);
        for k in 0..s {
            let w = durations[k].powi(-7);
            for i in 4..COEFFICIENTS {
                for j in 4..COEFFICIENTS {
                    let q = falling_factorial(i, 4) * falling_factorial(j, 4) / (i + j - 7) as f64;
                    kkt[(k * COEFFICIENTS + i, k * COEFFICIENTS + j)] = 2.0 * w * q;
                }
            }
        }
        for (r, (row, b)) in rows.iter().enumerate() {
            for (c, &v) in row.iter().enumerate() {
                kkt[(n + r, c)] = v;
                kkt[(c, n + r)] = v;
            }
            rhs[n + r] = *b;
        }
        let x = kkt.lu().solve(&rhs).expect("the KKT matrix is invertible");
        x.as_slice()[..n].to_vec()
    }

    #[test]
    fn the_elimination_gives_the_solution_of_the_full_kkt_system() {
        let start = FlatOutput {
            rho: [
                Vector3::new(1.0, 0.0, 0.0),
                Vector3::new(0.5, 0.0, 0.0),
                Vector3::new(-0.3, 0.0, 0.0),
                Vector3::new(1.2, 0.0, 0.0),
                Vector3::new(-2.0, 0.0, 0.0),
            ],
            psi: [0.0; 3],
        };
        let points = [3.0, 2.0, 5.0, 4.5];
        let durations = [1.5, 0.7, 2.2, 1.0];
        let wps: Vec<Waypoint> = points
            .iter()
            .map(|&x| Waypoint {
                yaw: Some(0.0),
                ..Waypoint::at(Vector3::new(x, 0.0, 0.0))
            })
            .collect();
        let p = min_snap(0.0, &start, &wps, &Timing::Durations(&durations)).expect("plannable");
        let reference = kkt_solution([1.0, 0.5, -0.3, 1.2, -2.0], &points, &durations);
        let scale = reference.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
        let mut worst = 0.0_f64;
        for (k, seg) in p.segments().iter().enumerate() {
            for i in 0..COEFFICIENTS {
                worst = worst.max((seg.coefficients[0][i] - reference[k * COEFFICIENTS + i]).abs());
            }
        }
        eprintln!(
            "largest coefficient difference to the full KKT solution: {:.2e} of {scale:.1}",
            worst
        );
        assert!(worst <= 1e-9 * scale, "{worst} vs scale {scale}");
    }

    #[test]
    fn a_rest_to_rest_move_reaches_exactly_the_binding_limit() {
        let start = at_rest([0.0, 0.0, -1.0], 0.0);
        for (speed, acc, binding_speed) in [(1.0, 10.0, true), (10.0, 1.0, false)] {
            let wp = [Waypoint::at(Vector3::new(4.0, 0.0, -1.0))];
            let timing = Timing::Limits {
                speed_m_s: speed,
                acceleration_m_s2: acc,
            };
            let p = min_snap(0.0, &start, &wp, &timing).expect("plannable");
            let (mut v_max, mut a_max) = (0.0_f64, 0.0_f64);
            let n = 20_000;
            for i in 0..=n {
                let f = p.flat_output(p.t_end() * i as f64 / n as f64);
                v_max = v_max.max(f.rho[1].norm());
                a_max = a_max.max(f.rho[2].norm());
            }
            eprintln!(
                "limits v {speed}, a {acc}: peak speed {v_max:.6}, peak acceleration {a_max:.6}"
            );
            if binding_speed {
                assert!((v_max - speed).abs() < 1e-9 && a_max < acc);
            } else {
                assert!((a_max - acc).abs() < 1e-6 && v_max < speed);
            }
        }
        // The constants are the formulas they claim.
        let k_a = 5040.0 * (3.0_f64 / 14.0).powi(3) / 28.0_f64.sqrt();
        assert!((REST_TO_REST_PEAK_ACCELERATION - k_a).abs() < 1e-14);
    }

    #[test]
    fn holds_stand_still_for_their_time_and_the_heading_with_them() {
        let start = at_rest([0.0, 0.0, -1.5], 0.3);
        let wps = [
            Waypoint {
                hold_s: 2.0,
                ..Waypoint::at(Vector3::new(2.0, 0.0, -1.5))
            },
            Waypoint {
                yaw: Some(1.0),
                hold_s: 1.5,
                ..Waypoint::at(Vector3::new(2.0, 3.0, -2.0))
            },
            Waypoint::at(Vector3::new(0.0, 0.0, -1.5)),
        ];
        let timing = Timing::Limits {
            speed_m_s: 1.0,
            acceleration_m_s2: 1.0,
        };
        let p = min_snap(10.0, &start, &wps, &timing).expect("plannable");
        assert_eq!(p.segments().len(), 5);
        let times: Vec<f64> = p.joint_times().collect();
        for (hold, w) in [(1, &wps[0]), (3, &wps[1])] {
            assert!((p.segments()[hold].duration_s - w.hold_s).abs() < 1e-15);
            let first = p.flat_output(times[hold]);
            for i in 0..=50 {
                let t = times[hold] + w.hold_s * i as f64 / 50.0;
                let f = p.flat_output(t);
                assert_eq!(f.rho[0], w.position, "t = {t}");
                assert!(f.rho[1..].iter().all(|v| *v == Vector3::zeros()), "t = {t}");
                assert_eq!(f.psi, [first.psi[0], 0.0, 0.0]);
            }
        }
        // The heading at the first hold is free (not given) but constant; at the second it is the given one.
        assert_eq!(p.flat_output(times[3]).psi[0], 1.0);
        assert_continuous(&p);
        assert_ends_at_rest(&p, &wps[2].position);
    }

    #[test]
    fn a_free_heading_stays_put_and_a_given_one_turns_the_short_way() {
        let start = at_rest([0.0, 0.0, -1.0], 3.0);
        let p = min_snap(
            0.0,
            &start,
            &[Waypoint::at(Vector3::new(3.0, 0.0, -1.0))],
            &Timing::Durations(&[3.0]),
        )
        .expect("plannable");
        for i in 0..=30 {
            let f = p.flat_output(0.1 * i as f64);
            assert!((f.psi[0] - 3.0).abs() < 1e-12 && f.psi[1].abs() < 1e-12);
        }
        // From 3.0 to −3.0 rad: the short way is +0.283 rad, through π.
        let wps = [Waypoint {
            yaw: Some(-3.0),
            ..Waypoint::at(Vector3::new(3.0, 0.0, -1.0))
        }];
        let p = min_snap(0.0, &start, &wps, &Timing::Durations(&[3.0])).expect("plannable");
        let end = p.flat_output(3.0).psi[0];
        assert!(
            (end - (2.0 * std::f64::consts::PI - 3.0)).abs() < 1e-12,
            "{end}"
        );
    }

    #[test]
    fn a_waypoint_velocity_and_a_final_velocity_are_met() {
        let start = at_rest([0.0, 0.0, -1.0], 0.0);
        let v1 = Vector3::new(1.0, 0.5, 0.0);
        let v2 = Vector3::new(0.0, -0.8, 0.2);
        let wps = [
            Waypoint {
                velocity: Some(v1),
                ..Waypoint::at(Vector3::new(2.0, 0.0, -1.0))
            },
            Waypoint {
                velocity: Some(v2),
                ..Waypoint::at(Vector3::new(3.0, 2.0, -1.5))
            },
        ];
        let p = min_snap(0.0, &start, &wps, &Timing::Durations(&[2.0, 2.5])).expect("plannable");
        assert!((p.flat_output(2.0).rho[1] - v1).norm() < 1e-12);
        let end = p.derivatives(4.5);
        let v_end = Vector3::new(end[0][1], end[1][1], end[2][1]);
        assert!((v_end - v2).norm() < 1e-9, "{v_end:?}");
        for o in 2..ORDERS {
            assert!((0..3).all(|a| end[a][o].abs() < 1e-9), "order {o}: {end:?}");
        }
        assert_continuous(&p);
    }

    #[test]
    fn very_unequal_segments_solve_and_hopeless_ones_are_refused_with_the_waypoint_named() {
        let start = at_rest([0.0, 0.0, -1.0], 0.0);
        let wps = |short: f64| {
            [
                Waypoint::at(Vector3::new(20.0, 0.0, -1.0)),
                Waypoint::at(Vector3::new(20.0 + short, 0.0, -1.0)),
                Waypoint::at(Vector3::new(40.0, 5.0, -3.0)),
                Waypoint::at(Vector3::new(40.0, 5.0 + short, -3.0)),
            ]
        };
        for (short, ratio) in [(0.1, 10.0), (0.01, 100.0), (0.003, 300.0)] {
            let long = 30.0;
            let durations = [long, long / ratio, long, long / ratio];
            let plan = min_snap(0.0, &start, &wps(short), &Timing::Durations(&durations));
            let p = plan.unwrap_or_else(|e| panic!("ratio {ratio}: {e}"));
            let worst = assert_continuous(&p);
            eprintln!(
                "durations {durations:?} s: worst joint mismatch {worst:.1e} of the round-off scale"
            );
        }
        let durations = [30.0, 3e-4, 30.0, 3e-4];
        let err = min_snap(0.0, &start, &wps(1e-5), &Timing::Durations(&durations))
            .expect_err("ratio 1e5 refused");
        eprintln!("ratio 1e5: {err}");
        assert!(matches!(err, MinSnapError::Singular { .. }), "{err}");
        assert!(err.to_string().contains("waypoints["), "{err}");
    }

    #[test]
    fn bad_plans_are_refused_with_the_waypoint_named() {
        let start = at_rest([0.0, 0.0, -1.0], 0.0);
        let limits = Timing::Limits {
            speed_m_s: 1.0,
            acceleration_m_s2: 1.0,
        };
        let plan = |wps: &[Waypoint], timing: &Timing| {
            min_snap(0.0, &start, wps, timing).expect_err("refused")
        };
        let p = |x: f64| Waypoint::at(Vector3::new(x, 0.0, -1.0));
        assert_eq!(plan(&[], &limits), MinSnapError::NoWaypoints);
        let many: Vec<Waypoint> = (1..=33).map(|i| p(i as f64)).collect();
        assert_eq!(
            plan(&many, &limits),
            MinSnapError::TooManyWaypoints { count: 33 }
        );
        // 17 waypoints with a hold each need 34 segments.
        let held: Vec<Waypoint> = (1..=17)
            .map(|i| Waypoint {
                hold_s: 1.0,
                ..p(i as f64)
            })
            .collect();
        let err = plan(&held, &limits);
        assert_eq!(err, MinSnapError::TooManySegments { count: 34 });
        assert!(err.to_string().contains("at most 32"), "{err}");
        let err = plan(&[p(1.0), p(1.0)], &limits);
        assert_eq!(err, MinSnapError::ZeroDistance { waypoint: 1 });
        assert!(
            err.to_string()
                .starts_with("waypoints[1] is at the position"),
            "{err}"
        );
        let err = plan(
            &[
                p(1.0),
                Waypoint {
                    yaw: Some(f64::NAN),
                    ..p(2.0)
                },
            ],
            &limits,
        );
        assert_eq!(err.to_string(), "waypoints[1].yaw is not finite");
        let mut moving = start;
        moving.rho[1].x = 0.1;
        let err = min_snap(
            0.0,
            &moving,
            &[Waypoint {
                hold_s: 1.0,
                ..p(0.0)
            }],
            &limits,
        )
        .expect_err("refused");
        assert_eq!(err, MinSnapError::HoldAtMovingStart { waypoint: 0 });
        let err = plan(
            &[
                Waypoint {
                    yaw: Some(0.5),
                    ..p(2.0)
                },
                Waypoint {
                    yaw: Some(1.0),
                    hold_s: 1.0,
                    ..p(2.0)
                },
            ],
            &limits,
        );
        assert_eq!(err, MinSnapError::TurnInPlace { waypoint: 1 });
        let err = plan(
            &[
                Waypoint {
                    velocity: Some(Vector3::x()),
                    ..p(2.0)
                },
                Waypoint {
                    hold_s: 1.0,
                    ..p(2.0)
                },
            ],
            &limits,
        );
        assert_eq!(err, MinSnapError::VelocityAtHold { waypoint: 0 });
        let err = plan(&[p(1.0), p(2.0)], &Timing::Durations(&[1.0]));
        assert_eq!(
            err,
            MinSnapError::DurationCount {
                expected: 2,
                got: 1
            }
        );
        let err = plan(&[p(1.0), p(2.0)], &Timing::Durations(&[1.0, 0.0]));
        assert_eq!(
            err,
            MinSnapError::BadDuration {
                waypoint: 1,
                value: 0.0
            }
        );
        let err = plan(
            &[p(1.0)],
            &Timing::Limits {
                speed_m_s: 0.0,
                acceleration_m_s2: 1.0,
            },
        );
        assert!(
            err.to_string()
                .starts_with("the speed limit must be positive"),
            "{err}"
        );
        let err = plan(
            &[Waypoint {
                hold_s: -1.0,
                ..p(1.0)
            }],
            &limits,
        );
        assert!(
            matches!(err, MinSnapError::BadHold { waypoint: 0, .. }),
            "{err}"
        );
        let mut bad = start;
        bad.rho[4].z = f64::INFINITY;
        let err = min_snap(0.0, &bad, &[p(1.0)], &limits).expect_err("refused");
        assert!(err.to_string().contains("start state"), "{err}");
        // A hold at the position of the point before it: no move, only the hold (both timings).
        let ok = [
            p(2.0),
            Waypoint {
                hold_s: 1.0,
                ..p(2.0)
            },
        ];
        let a = min_snap(0.0, &start, &ok, &limits).expect("plannable");
        let b = min_snap(
            0.0,
            &start,
            &ok,
            &Timing::Durations(&[a.segments()[0].duration_s, 0.0]),
        )
        .expect("plannable");
        assert_eq!(a, b);
        assert_eq!(a.segments().len(), 2);
        let at_start = min_snap(
            0.0,
            &start,
            &[
                Waypoint {
                    hold_s: 1.0,
                    ..p(0.0)
                },
                p(1.0),
            ],
            &limits,
        )
        .expect("a hold at a start at rest");
        assert_eq!(at_start.flat_output(0.7), start);
    }
}
