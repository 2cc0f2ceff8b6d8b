//! The commander: the flight state machine of `se3-commander` and its mission script, pure
//! logic (no I/O, no clock).
//!
//! - [`config`]: `[commander]` ([`CommanderConfig`] → [`CommanderParams`]).
//! - [`plan`]: the rules that make each new reference (stop, take-off, land, goto, waypoints).

pub mod config;
pub mod plan;

pub use config::{CommanderConfig, CommanderParams};
