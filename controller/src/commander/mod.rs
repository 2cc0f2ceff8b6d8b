//! The commander: the flight state machine of `se3-commander` and its mission script, pure
//! logic (no I/O, no clock).
//!
//! - [`config`]: `[commander]` ([`CommanderConfig`] → [`CommanderParams`]).

pub mod config;

pub use config::{CommanderConfig, CommanderParams};
