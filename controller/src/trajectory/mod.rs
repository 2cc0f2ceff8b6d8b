//! Piecewise-polynomial references and minimum-snap generation.
//!
//! - [`polynomial`]: [`PiecewisePolynomial`], segments of degree 9 in normalised time for
//!   `x, y, z` (NED, m) and `ψ` (rad), exact derivatives through the snap; a [`Trajectory`].
//! - [`min_snap`]: [`min_snap()`](min_snap::min_snap) from the reference's current state (a
//!   [`FlatOutput`]) through [`Waypoint`]s, timed by given durations or speed/acceleration
//!   limits ([`Timing`]); the start state, the waypoints and continuity through the snap hold
//!   by construction.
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

pub mod min_snap;
pub mod polynomial;

pub use min_snap::{MinSnapError, Timing, Waypoint, min_snap};
pub use polynomial::{MAX_SEGMENTS, PiecewisePolynomial, PolynomialError, Segment};
