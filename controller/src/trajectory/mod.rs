//! Piecewise-polynomial references.
//!
//! - [`polynomial`]: [`PiecewisePolynomial`], segments of degree 9 in normalised time for
//!   `x, y, z` (NED, m) and `ψ` (rad), exact derivatives through the snap; a [`Trajectory`].
//!
//! [`Trajectory`]: crate::reference::Trajectory

pub mod polynomial;

pub use polynomial::{MAX_SEGMENTS, PiecewisePolynomial, PolynomialError, Segment};
