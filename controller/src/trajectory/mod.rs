//! Piecewise-polynomial references and minimum-snap generation.
//!
//! - [`polynomial`]: [`PiecewisePolynomial`], segments of degree 9 in normalised time for
//!   `x, y, z` (NED, m) and `ψ` (rad), exact derivatives through the snap; a [`Trajectory`].
//! - [`min_snap`](mod@min_snap): [`min_snap()`](min_snap::min_snap) from the reference's
//!   current state (a [`FlatOutput`]) through [`Waypoint`]s, timed by given durations or
//!   speed/acceleration limits ([`Timing`]); the start state, the waypoints and continuity
//!   through the snap hold by construction.
//! - [`feasibility`]: [`check_trajectory`] samples a trajectory through the flatness map (7)
//!   and checks the thrust floor, Remark 11, tilt, rotor thrusts and speed ([`Limits`]).
//!
//! The math (basis, cost, constraints, time allocation, why a re-plan makes no jump) is in
//! `docs/controller-math.md`, section "Piecewise-polynomial references and minimum snap".
//!
//! ```
//! use nalgebra::Vector3;
//! use se3_controller::reference::{Hover, Trajectory};
//! use se3_controller::trajectory::{Timing, Waypoint, min_snap};
//! let hover = Hover { position: Vector3::new(0.0, 0.0, -1.5) };
//! let waypoints = [Waypoint::at(Vector3::new(2.0, 0.0, -1.5)), Waypoint::at(Vector3::new(2.0, 2.0, -2.0))];
//! let limits = Timing::Limits { speed_m_s: 1.0, acceleration_m_s2: 1.0 };
//! let traj = min_snap(3.0, &hover.flat_output(3.0), &waypoints, &limits).expect("plannable");
//! assert_eq!(traj.flat_output(3.0), hover.flat_output(3.0));
//! assert!((traj.flat_output(traj.t_end()).rho[0] - waypoints[1].position).norm() < 1e-12);
//! ```
//!
//! [`Trajectory`]: crate::reference::Trajectory
//! [`FlatOutput`]: crate::reference::FlatOutput

pub mod feasibility;
pub mod min_snap;
pub mod polynomial;

pub use feasibility::{FeasibilityError, FeasibilityReport, Limits, RotorLimits, check_trajectory};
pub use min_snap::{MinSnapError, Timing, Waypoint, min_snap};
pub use polynomial::{MAX_SEGMENTS, PiecewisePolynomial, PolynomialError, Segment};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TrackingController;
    use crate::flatness::reference_sample;
    use crate::reference::{Hover, Trajectory};
    use crate::test_support::{Body, G, M_HAT, M_TRUE, j_paper, paper_controller};
    use nalgebra::{Matrix3, Vector3};
    use se3_core::RigidBodyState;
    use se3_core::so3::vee;

    /// From rest at 1.5 m up at `t0`: four waypoints with a turn, a climb, a hold and a heading.
    fn four_waypoints(t0: f64) -> PiecewisePolynomial {
        let start = Hover {
            position: Vector3::new(0.0, 0.0, -1.5),
        }
        .flat_output(0.0);
        let wps = [
            Waypoint::at(Vector3::new(2.0, 0.0, -1.5)),
            Waypoint {
                yaw: Some(std::f64::consts::FRAC_PI_2),
                ..Waypoint::at(Vector3::new(2.0, 2.0, -2.5))
            },
            Waypoint {
                hold_s: 1.0,
                ..Waypoint::at(Vector3::new(0.0, 2.0, -2.0))
            },
            Waypoint {
                yaw: Some(0.0),
                ..Waypoint::at(Vector3::new(0.0, 0.0, -1.5))
            },
        ];
        let timing = Timing::Limits {
            speed_m_s: 1.5,
            acceleration_m_s2: 2.0,
        };
        min_snap(t0, &start, &wps, &timing).expect("plannable")
    }

    #[test]
    fn the_derivative_chain_along_a_min_snap_reference_matches_central_differences() {
        let p = four_waypoints(0.0);
        let h = 1e-5;
        let sample = |t: f64| {
            reference_sample(&p.flat_output(t), t, M_HAT, &j_paper(), G).expect("feasible")
        };
        let joints: Vec<f64> = p.joint_times().collect();
        let mut checked = 0;
        for i in 1..200 {
            let t = p.t_end() * i as f64 / 200.0;
            if joints.iter().any(|tj| (t - tj).abs() < 2.0 * h) {
                continue;
            }
            let (up, down) = (p.flat_output(t + h), p.flat_output(t - h));
            let c = p.flat_output(t);
            for k in 0..4 {
                let fd = (up.rho[k] - down.rho[k]) / (2.0 * h);
                assert!(
                    (fd - c.rho[k + 1]).norm() <= 1e-7 * (1.0 + c.rho[k + 1].norm()),
                    "t {t} rho[{}]",
                    k + 1
                );
            }
            for k in 0..2 {
                let fd = (up.psi[k] - down.psi[k]) / (2.0 * h);
                assert!(
                    (fd - c.psi[k + 1]).abs() <= 1e-7 * (1.0 + c.psi[k + 1].abs()),
                    "t {t} psi[{}]",
                    k + 1
                );
            }
            // Through the flatness map: ω_r = vee(R_rᵀ R_r'), ω_r' and f_r' from differences.
            let (sp, sm, sc) = (sample(t + h), sample(t - h), sample(t));
            let omega_fd = vee(&(sc.r_r.transpose() * (sp.r_r - sm.r_r) / (2.0 * h)));
            let omega_dot_fd = (sp.omega_r - sm.omega_r) / (2.0 * h);
            let f_dot_fd = (sp.f_r - sm.f_r) / (2.0 * h);
            assert!(
                (omega_fd - sc.omega_r).norm() <= 1e-7 * (1.0 + sc.omega_r.norm()),
                "t {t} omega_r"
            );
            assert!(
                (omega_dot_fd - sc.omega_r_dot).norm() <= 1e-7 * (1.0 + sc.omega_r_dot.norm()),
                "t {t} omega_r'"
            );
            assert!(
                (f_dot_fd - sc.f_r_dot).abs() <= 1e-7 * (1.0 + sc.f_r_dot.abs()),
                "t {t} f_r'"
            );
            checked += 1;
        }
        assert!(checked > 150);
    }

    /// Flies `traj` with the paper's controller at 500 Hz (wrench held, plant by RK4 with 4
    /// substeps) from the reference's first point, level and at rest, until `extra` s past its
    /// end; returns the largest position error from its start `t0` on and the final one, m.
    fn fly(traj: &PiecewisePolynomial, mass: f64, extra: f64) -> (f64, f64) {
        let body = Body::new(mass, j_paper());
        let mut law = paper_controller();
        let (dt, sub) = (2e-3, 4);
        let mut x = RigidBodyState {
            rho: traj.flat_output(traj.t0()).rho[0],
            r: Matrix3::identity(),
            nu: Vector3::zeros(),
            omega: Vector3::zeros(),
        };
        let n = ((traj.t_end() + extra) / dt).round() as usize;
        let (mut worst, mut last) = (0.0_f64, 0.0);
        for k in 0..=n {
            let t = k as f64 * dt;
            let reference =
                reference_sample(&traj.flat_output(t), t, M_HAT, &j_paper(), G).expect("feasible");
            last = (reference.rho_r[0] - x.rho).norm();
            if t >= traj.t0() {
                worst = worst.max(last);
            }
            let out = law.step(&x, &reference, dt);
            assert!(
                !out.diag.thrust_floor_hit && !out.diag.input_invalid,
                "t = {t}"
            );
            for _ in 0..sub {
                x = body.rk4(&x, &out.wrench, dt / sub as f64);
            }
        }
        (worst, last)
    }

    #[test]
    fn the_papers_controller_tracks_a_four_waypoint_min_snap_trajectory() {
        // Model-matched (m = m̂) from t = 0; with the paper's 5 % mass error after 20 s of
        // hover at the start (the reference holds its first point before t0), so that the
        // integrator has taken up the weight error before the flight.
        let matched = four_waypoints(0.0);
        let limits = Limits {
            u_bound_m_s2: Some(paper_controller().u_bound()),
            ..Limits::new(30f64.to_radians(), 2.0)
        };
        let report = check_trajectory(&matched, M_HAT, &j_paper(), G, &limits).expect("feasible");
        let (worst_matched, last_matched) = fly(&matched, M_HAT, 5.0);
        let (worst, last) = fly(&four_waypoints(20.0), M_TRUE, 5.0);
        eprintln!(
            "{:.2} s, {} segments, max speed {:.2} m/s, max tilt {:.1} deg; position error \
             model-matched: max {worst_matched:.2e} m, 5 s after the end {last_matched:.2e} m; \
             with the paper's 5 % mass error: max {worst:.4} m, 5 s after the end {last:.4} m",
            matched.t_end(),
            matched.segments().len(),
            report.max_speed.value,
            report.max_tilt.value.to_degrees()
        );
        // Measured (this loop is deterministic): 2.25e-4 m and 6.2e-6 m (the 500 Hz
        // sample-and-hold residual); 0.0239 m and 0.0034 m with the mass error.
        assert!(
            worst_matched < 5e-4 && last_matched < 2e-5,
            "{worst_matched} {last_matched}"
        );
        assert!(worst < 0.035 && last < 0.006, "{worst} {last}");
    }
}
