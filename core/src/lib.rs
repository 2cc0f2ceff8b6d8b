//! `se3-core`: the message contract every process of the se3 quadrotor stack
//! shares, and nothing else (it depends on iceoryx2, nalgebra and serde only).
//!
//! - [`so3`]: SO(3) helpers (skew, vee, exp/log, the minimal rotation `Rmin`),
//!   generic over the scalar so the controller can run them on dual numbers.
//! - [`state`]: the rigid-body state and the wrench, in SI units, NED/FRD.
//! - [`topics`]: the topics, their QoS and event ids; [`names`]: service and
//!   node names under an instance.
//! - [`msg`]: the iceoryx2 payload types (they must be defined in exactly one
//!   crate shared by publishers and subscribers), their validation and the
//!   contract version.
//! - [`time`]: the time base (`CLOCK_MONOTONIC` wall time, `tick · dt` simulated time).
//!
//! Layers, each using only those above it: `so3`, `state`, `time`, `topics` →
//! `msg` → `names`. The node runtime (configuration, ports, the driver kit,
//! process entry) is the crate `se3-node`.

pub mod msg;
pub mod names;
pub mod so3;
pub mod state;
pub mod time;
pub mod topics;

pub use state::{RigidBodyState, STANDARD_GRAVITY, Wrench};
