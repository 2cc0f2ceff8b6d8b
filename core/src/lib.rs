//! `se3-core`: what every process of the se3 quadrotor stack shares.
//!
//! - [`so3`]: SO(3) helpers (skew, vee, exp/log, the minimal rotation `Rmin`),
//!   generic over the scalar so the controller can run them on dual numbers.
//! - [`state`]: the rigid-body state and the wrench, in SI units, NED/FRD.
//!
//! The iceoryx2 message contract lives here too (iceoryx2 needs payload types
//! to be defined in exactly one crate shared by publishers and subscribers).

pub mod clock;
pub mod msg;
pub mod services;
pub mod so3;
pub mod state;

pub use state::{RigidBodyState, STANDARD_GRAVITY, Wrench};
