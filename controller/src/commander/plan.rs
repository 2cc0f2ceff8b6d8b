//! The rules that make each new reference of the commander, as plain functions of the
//! reference's current flat output `F` at the new start `t0` (so every plan starts at `F`
//! through the snap and `ψ''`: [`min_snap`] fixes its start to `F`) and of the
//! [`CommanderParams`]. Every plan ends at rest.
//!
//! - **Stop** ([`brake`], the hold rule): from `F` with velocity `v` to rest at
//!   `p_stop = p + v T_b / 2` in `T_b = max(κ_b |v| / a_b, brake_min_s)`, one minimum-snap
//!   segment, `κ_b = 35/16` ([`BRAKE_PEAK_DECELERATION`]). From `(p, v, 0, 0, 0)` that segment is
//!   `p + v T (s − 7s⁵ + 14s⁶ − 10s⁷ + 5s⁸/2)`: its speed falls monotonically to zero (no
//!   reversal) and its deceleration peaks at `s = 1/2` at exactly `κ_b |v| / T_b = a_b`
//!   (`brake_acceleration_m_s2`); the stop takes `(35/32) |v|² / a_b`, 2.19 times the distance
//!   at a constant `a_b` (the polynomial starts without acceleration and must build it up).
//!   A start acceleration, jerk or snap is absorbed by the same segment (the shortest stop,
//!   `brake_min_s`, bounds what that costs); the feasibility check has the last word.
//! - **Take-off** ([`takeoff`]): from `F` (at rest on the ground) straight up to `height`
//!   above the ground at `F`'s `x, y`, rest to rest, timed by (P3) with the take-off speed
//!   and acceleration (the peak speed is exactly the take-off speed).
//! - **Land** ([`land`]): if `F` moves (any derivative not exactly zero), the stop first;
//!   then from rest straight down to the ground (`z = ground_z_m`) at the stop's `x, y`, rest
//!   to rest, timed by (P3) with the landing speed and acceleration; the reference ends on
//!   the ground at rest.
//! - **Goto** ([`goto`]) and **waypoints** ([`waypoints`]): minimum snap from `F`, each move
//!   timed by the longest of (P3) for its distance at the speed and acceleration, (P3) for its
//!   turn (a given yaw, the short way) at the yaw rate and acceleration, and — for the first
//!   move from a moving `F` — the stop of `F`'s velocity at the move's acceleration, at least
//!   `brake_min_s`. A waypoint with a hold at the position (and heading) of the point before it
//!   adds only its hold.

use nalgebra::Vector3;

use crate::commander::config::CommanderParams;
use crate::flat_output::{FlatOutput, Trajectory};
use crate::trajectory::feasibility::MAX_SAMPLE_STEP_S;
use crate::trajectory::min_snap::{
    MinSnapError, Timing, Waypoint, min_snap, rest_to_rest_duration,
};
use crate::trajectory::polynomial::{PiecewisePolynomial, PolynomialError, Segment};

/// `κ_b = 35/16`: the peak deceleration, in units of `|v| / T`, of the degree-9 segment from
/// `(p, v, 0, 0, 0)` to rest at `p + v T / 2` (at `s = 1/2`).
pub const BRAKE_PEAK_DECELERATION: f64 = 35.0 / 16.0;

/// Duration of a constant reference (it holds its point after its end anyway), s.
pub const CONSTANT_SEGMENT_S: f64 = 1.0;

/// Every derivative of `f` exactly zero (position through snap, `ψ'`, `ψ''`): a reference
/// that has ended, a hold, or a constant.
pub fn at_rest(f: &FlatOutput) -> bool {
    f.rho[1..].iter().all(|v| *v == Vector3::zeros()) && f.psi[1] == 0.0 && f.psi[2] == 0.0
}

/// `f`'s position and heading, every derivative zero.
pub fn rest_at(f: &FlatOutput) -> FlatOutput {
    FlatOutput {
        rho: [
            f.rho[0],
            Vector3::zeros(),
            Vector3::zeros(),
            Vector3::zeros(),
            Vector3::zeros(),
        ],
        psi: [f.psi[0], 0.0, 0.0],
    }
}

/// Standing still at `position` (NED, m) with heading `yaw` (rad) from `t0` (s).
pub fn constant(
    t0: f64,
    position: &Vector3<f64>,
    yaw: f64,
) -> Result<PiecewisePolynomial, PolynomialError> {
    PiecewisePolynomial::new(t0, &[Segment::constant(position, yaw, CONSTANT_SEGMENT_S)])
}

/// `x` wrapped to `[−π, π]`.
pub fn wrap_pi(x: f64) -> f64 {
    x - std::f64::consts::TAU * (x / std::f64::consts::TAU).round()
}

/// Time to stop a speed `speed` (m/s) with a peak deceleration `deceleration` (m/s²) by the
/// hold rule, s (before the `brake_min_s` floor).
pub fn brake_duration(speed: f64, deceleration: f64) -> f64 {
    BRAKE_PEAK_DECELERATION * speed / deceleration
}

/// The stop (hold rule): from `start` at `t0` to rest, see the module doc.
pub fn brake(
    t0: f64,
    start: &FlatOutput,
    p: &CommanderParams,
) -> Result<PiecewisePolynomial, MinSnapError> {
    let v = start.rho[1];
    let t_b = brake_duration(v.norm(), p.brake_acceleration_m_s2).max(p.brake_min_s);
    let stop = start.rho[0] + v * (t_b / 2.0);
    min_snap(t0, start, &[Waypoint::at(stop)], &Timing::Durations(&[t_b]))
}

/// Take-off from `start` (at rest) at `t0` to `height_m` above the ground at its `x, y`.
pub fn takeoff(
    t0: f64,
    start: &FlatOutput,
    height_m: f64,
    p: &CommanderParams,
) -> Result<PiecewisePolynomial, MinSnapError> {
    let mut target = start.rho[0];
    target.z = p.ground_z_m - height_m;
    let timing = Timing::Limits {
        speed_m_s: p.takeoff_speed_m_s,
        acceleration_m_s2: p.takeoff_acceleration_m_s2,
    };
    min_snap(t0, start, &[Waypoint::at(target)], &timing)
}

/// Landing from `start` at `t0`: the stop if it moves, then straight down to the ground.
pub fn land(
    t0: f64,
    start: &FlatOutput,
    p: &CommanderParams,
) -> Result<PiecewisePolynomial, MinSnapError> {
    let mut segments: Vec<Segment> = Vec::new();
    let (mut t, mut from) = (t0, *start);
    if !at_rest(start) {
        let stop = brake(t0, start, p)?;
        segments.extend_from_slice(stop.segments());
        t = stop.t_end();
        from = rest_at(&stop.flat_output(t));
    }
    let mut ground = from.rho[0];
    ground.z = p.ground_z_m;
    // Below a nanometre the reference is on the ground already.
    let drop = (ground.z - from.rho[0].z).abs();
    if drop > 1e-9 {
        let duration =
            rest_to_rest_duration(drop, p.landing_speed_m_s, p.landing_acceleration_m_s2);
        let descent = min_snap(
            t,
            &from,
            &[Waypoint::at(ground)],
            &Timing::Durations(&[duration]),
        )?;
        segments.extend_from_slice(descent.segments());
    }
    if segments.is_empty() {
        segments.push(Segment::constant(
            &from.rho[0],
            from.psi[0],
            CONSTANT_SEGMENT_S,
        ));
    }
    Ok(PiecewisePolynomial::new(t0, &segments)?)
}

/// Duration of a move over `distance` (m) with a turn of `turn` (rad): the longer of (P3) for
/// each, s.
fn move_duration(
    distance: f64,
    turn: f64,
    speed: f64,
    acceleration: f64,
    p: &CommanderParams,
) -> f64 {
    rest_to_rest_duration(distance, speed, acceleration).max(rest_to_rest_duration(
        turn.abs(),
        p.yaw_rate_rad_s,
        p.yaw_acceleration_rad_s2,
    ))
}

/// The first move's floor from a moving start: the stop of its velocity (and heading rate) at
/// the move's acceleration (and the yaw acceleration), at least `brake_min_s`; 0 at rest.
fn first_move_floor(start: &FlatOutput, acceleration: f64, p: &CommanderParams) -> f64 {
    if at_rest(start) {
        return 0.0;
    }
    brake_duration(start.rho[1].norm(), acceleration)
        .max(brake_duration(
            start.psi[1].abs(),
            p.yaw_acceleration_rad_s2,
        ))
        .max(p.brake_min_s)
}

/// Minimum snap from `start` at `t0` through `list`, each move timed as in the module doc.
pub fn waypoints(
    t0: f64,
    start: &FlatOutput,
    list: &[Waypoint],
    speed_m_s: f64,
    acceleration_m_s2: f64,
    p: &CommanderParams,
) -> Result<PiecewisePolynomial, MinSnapError> {
    let mut durations = Vec::with_capacity(list.len());
    let (mut at, mut yaw) = (start.rho[0], start.psi[0]);
    for (i, w) in list.iter().enumerate() {
        let turn = w.yaw.map_or(0.0, |y| wrap_pi(y - yaw));
        let mut d = move_duration(
            (w.position - at).norm(),
            turn,
            speed_m_s,
            acceleration_m_s2,
            p,
        );
        if i == 0 {
            d = d.max(first_move_floor(start, acceleration_m_s2, p));
        }
        if !d.is_finite() {
            // Left to min_snap to name (a non-finite position or yaw).
            d = 1.0;
        }
        if d == 0.0 && w.hold_s == 0.0 {
            return Err(MinSnapError::ZeroDistance { waypoint: i });
        }
        durations.push(d);
        at = w.position;
        yaw += turn;
    }
    min_snap(t0, start, list, &Timing::Durations(&durations))
}

/// Minimum snap from `start` at `t0` to `position` (optionally turning to `yaw`), timed as in
/// the module doc; a goto to where the reference already rests gets the shortest stop.
pub fn goto(
    t0: f64,
    start: &FlatOutput,
    position: &Vector3<f64>,
    yaw: Option<f64>,
    speed_m_s: f64,
    acceleration_m_s2: f64,
    p: &CommanderParams,
) -> Result<PiecewisePolynomial, MinSnapError> {
    let turn = yaw.map_or(0.0, |y| wrap_pi(y - start.psi[0]));
    let d = move_duration(
        (position - start.rho[0]).norm(),
        turn,
        speed_m_s,
        acceleration_m_s2,
        p,
    )
    .max(first_move_floor(start, acceleration_m_s2, p));
    let d = if d > 0.0 && d.is_finite() {
        d
    } else {
        p.brake_min_s
    };
    let w = Waypoint {
        yaw,
        ..Waypoint::at(*position)
    };
    min_snap(t0, start, &[w], &Timing::Durations(&[d]))
}

/// The lowest point of `traj` as a height above the ground, m, and when, s (sampled like the
/// feasibility check: every segment from start to end, steps of at most 5 ms).
pub fn lowest_height(traj: &PiecewisePolynomial, ground_z_m: f64) -> (f64, f64) {
    let mut lowest = (f64::INFINITY, traj.t0());
    for (seg, t_k) in traj.segments().iter().zip(traj.joint_times()) {
        let n = (seg.duration_s / MAX_SAMPLE_STEP_S).ceil().max(1.0) as usize;
        for i in 0..=n {
            let s = i as f64 / n as f64;
            let h = ground_z_m - seg.derivatives(s)[2][0];
            if h < lowest.0 {
                lowest = (h, t_k + s * seg.duration_s);
            }
        }
    }
    lowest
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::Hover;

    fn params() -> CommanderParams {
        CommanderParams::default()
    }

    fn moving(p: [f64; 3], v: [f64; 3]) -> FlatOutput {
        let mut f = Hover { position: p.into() }.flat_output(0.0);
        f.rho[1] = v.into();
        f
    }

    /// Peak speed, peak acceleration and the smallest speed along `v̂` over `traj`.
    fn profile(traj: &PiecewisePolynomial, along: &Vector3<f64>) -> (f64, f64, f64) {
        let n = 20_000;
        let (mut v_max, mut a_max, mut v_along_min) = (0.0_f64, 0.0_f64, f64::INFINITY);
        for i in 0..=n {
            let t = traj.t0() + (traj.t_end() - traj.t0()) * i as f64 / n as f64;
            let f = traj.flat_output(t);
            v_max = v_max.max(f.rho[1].norm());
            a_max = a_max.max(f.rho[2].norm());
            v_along_min = v_along_min.min(f.rho[1].dot(along));
        }
        (v_max, a_max, v_along_min)
    }

    #[test]
    fn the_stop_decelerates_at_exactly_the_brake_acceleration_without_reversing() {
        let p = params();
        let v = Vector3::new(2.0, -1.0, 0.5);
        let start = moving([1.0, 2.0, -3.0], v.into());
        let stop = brake(5.0, &start, &p).expect("plannable");
        let t_b = BRAKE_PEAK_DECELERATION * v.norm() / p.brake_acceleration_m_s2;
        assert!((stop.t_end() - 5.0 - t_b).abs() < 1e-12);
        let (v_max, a_max, v_along_min) = profile(&stop, &v.normalize());
        assert!((v_max - v.norm()).abs() < 1e-12, "{v_max}");
        assert!((a_max - p.brake_acceleration_m_s2).abs() < 1e-6, "{a_max}");
        assert!(v_along_min > -1e-12, "reverses: {v_along_min}");
        let end = stop.flat_output(stop.t_end() + 1.0);
        let expected = start.rho[0] + v * (t_b / 2.0);
        assert!((end.rho[0] - expected).norm() < 1e-9);
        // Slowly moving: the shortest stop.
        let slow = brake(0.0, &moving([0.0; 3], [0.01, 0.0, 0.0]), &p).expect("plannable");
        assert_eq!(slow.t_end(), p.brake_min_s);
    }

    #[test]
    fn a_landing_brakes_first_then_descends_at_the_landing_speed_to_the_ground() {
        let p = params();
        let start = moving([1.0, 0.0, -2.0], [1.0, 0.0, 0.0]);
        let l = land(0.0, &start, &p).expect("plannable");
        assert_eq!(l.segments().len(), 2);
        let stop_end = l.joint_times().nth(1).expect("two segments");
        let end = l.flat_output(l.t_end());
        assert!((end.rho[0].z - p.ground_z_m).abs() < 1e-9);
        assert!((end.rho[0].x - (1.0 + stop_end / 2.0)).abs() < 1e-9);
        let mut v_down_max = 0.0_f64;
        for i in 0..=10_000 {
            let t = stop_end + (l.t_end() - stop_end) * i as f64 / 10_000.0;
            let f = l.flat_output(t);
            v_down_max = v_down_max.max(f.rho[1].z);
            assert!(
                f.rho[1].x.abs() < 1e-9,
                "no horizontal motion while descending"
            );
        }
        assert!(
            (v_down_max - p.landing_speed_m_s).abs() < 1e-9,
            "{v_down_max}"
        );
        // From rest: the descent alone; on the ground already: a constant.
        let rest = Hover {
            position: Vector3::new(0.0, 0.0, -1.0),
        }
        .flat_output(0.0);
        assert_eq!(land(0.0, &rest, &p).expect("plannable").segments().len(), 1);
        let ground = Hover {
            position: Vector3::zeros(),
        }
        .flat_output(0.0);
        let c = land(3.0, &ground, &p).expect("plannable");
        assert_eq!(c.flat_output(3.5), ground);
    }

    #[test]
    fn a_move_lasts_as_long_as_its_turn_needs() {
        let p = params();
        let start = Hover {
            position: Vector3::new(0.0, 0.0, -1.0),
        }
        .flat_output(0.0);
        // A turn in place (π/2 at 45 deg/s peak): (P3) on the angle.
        let turn = goto(
            0.0,
            &start,
            &start.rho[0],
            Some(std::f64::consts::FRAC_PI_2),
            1.0,
            1.0,
            &p,
        )
        .expect("plannable");
        let expected = rest_to_rest_duration(
            std::f64::consts::FRAC_PI_2,
            p.yaw_rate_rad_s,
            p.yaw_acceleration_rad_s2,
        );
        assert!((turn.t_end() - expected).abs() < 1e-12);
        let mut rate = 0.0_f64;
        for i in 0..=1000 {
            rate = rate.max(turn.flat_output(turn.t_end() * i as f64 / 1000.0).psi[1].abs());
        }
        // At most the yaw rate: the heading's start jerk and snap are free in the minimum-snap
        // problem, which makes the turn gentler than rest to rest (measured: 91 % of it).
        assert!(
            rate <= p.yaw_rate_rad_s && rate > 0.85 * p.yaw_rate_rad_s,
            "{rate}"
        );
        // The short way: from 3 rad to -3 rad is +0.28 rad.
        let mut s = start;
        s.psi[0] = 3.0;
        let w = [Waypoint {
            yaw: Some(-3.0),
            ..Waypoint::at(Vector3::new(0.1, 0.0, -1.0))
        }];
        let t = waypoints(0.0, &s, &w, 1.0, 1.0, &p).expect("plannable");
        let end = t.flat_output(t.t_end()).psi[0];
        assert!((end - (std::f64::consts::TAU - 3.0)).abs() < 1e-9, "{end}");
        // A waypoint where the reference already is, without hold or turn: named.
        let err = waypoints(0.0, &start, &[Waypoint::at(start.rho[0])], 1.0, 1.0, &p)
            .expect_err("no move");
        assert_eq!(err, MinSnapError::ZeroDistance { waypoint: 0 });
    }

    #[test]
    fn the_lowest_point_is_found_with_its_time() {
        let p = params();
        let start = Hover {
            position: Vector3::new(0.0, 0.0, -1.0),
        }
        .flat_output(0.0);
        let t = goto(
            2.0,
            &start,
            &Vector3::new(0.0, 0.0, -0.5),
            None,
            1.0,
            1.0,
            &p,
        )
        .expect("plannable");
        let (h, at) = lowest_height(&t, 0.0);
        assert!(
            (h - 0.5).abs() < 1e-12 && (at - t.t_end()).abs() < 1e-12,
            "{h} at {at}"
        );
    }
}
