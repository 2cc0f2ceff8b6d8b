//! `se3-core`: what every process of the se3 quadrotor stack shares.
//!
//! - [`so3`]: SO(3) helpers (skew, vee, exp/log, the minimal rotation `Rmin`),
//!   generic over the scalar so the controller can run them on dual numbers.
//! - [`state`]: the rigid-body state and the wrench, in SI units, NED/FRD.
//! - [`msg`], [`services`]: the iceoryx2 message contract (payload types must be
//!   defined in exactly one crate shared by publishers and subscribers), service
//!   names, QoS and the node plumbing; [`clock`]: the time base and timers.
//! - [`driver`]: the kit a hardware or external-simulator driver is written with.
//! - [`process`]: the entry point every process binary shares; [`tick`]: tick order at a node's input.
//! - [`faults`]: test-only fault injection at the publishing outlet (`[faults]`).

pub mod clock;
pub mod driver;
pub mod faults;
pub mod msg;
pub mod process;
pub mod services;
pub mod so3;
pub mod state;
pub mod tick;

pub use state::{RigidBodyState, STANDARD_GRAVITY, Wrench};
