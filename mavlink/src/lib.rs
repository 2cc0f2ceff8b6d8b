//! `se3-mavlink`: the stack's MAVLink HIL driver (PX4's side of the PX4
//! simulator interface) and `se3-hil-sim`, the project's plant behind that
//! interface as its CI peer. See `docs/mavlink.md`.
//!
//! - [`config`]: `[mavlink]` of the scenario file, validated into [`MavlinkParams`].
//! - [`convert`]: HIL messages → contract quantities (units, frames, local NED).
//! - [`motor`]: wrench → rotor thrust → rotor speed → normalised command, and back.
//! - [`link`]: the lockstep protocol per `HIL_SENSOR`, pure logic.
//! - [`sim`]: the simulator side's conversions, written and tested separately.
//! - [`transport`]: the byte link (TCP, UDP, serial) over the `mavlink` crate.
//! - [`node`] and [`hil_sim`]: the two processes' loops (the only I/O).
//!
//! Conventions (docs/controller-math.md): NED world, FRD body, the attitude
//! maps body to world, thrust along body −z, PX4 quad-X rotor numbering.

pub mod config;
pub mod convert;
pub mod hil_sim;
pub mod link;
pub mod motor;
pub mod node;
pub mod sim;
pub mod transport;

pub use config::{ConfigError, MavlinkConfig, MavlinkParams, PoseSource, Spin, Transport};
pub use link::{LinkCore, Step};
pub use motor::MotorModel;
