//! `se3_tools`: the `se3` command's subcommands as a library, so the
//! cross-crate tests can call them directly.
//!
//! - [`scenario`]: the whole-scenario TOML configuration (strict, documented defaults = the paper).
//! - [`sim`]: the in-process closed loop (`se3 sim`).
//! - [`montecarlo`]: random starts on the model-matched vehicle (`se3 montecarlo`).
//! - [`metrics`]: the error measure (8), CSV rows and the run summary.
//! - [`plots`]: the paper's figures as PNGs.
//! - [`run`]: the multi-process launcher (`se3 run`).
//! - [`driver_check`]: the driver-contract conformance check (`se3 driver-check`).
//! - [`record`]: MCAP recordings and the Foxglove live view (`se3 run --record/--foxglove`, `se3 record`, `se3 view`).
//! - [`topics`]: typed topic tools (`se3 topics`, `se3 echo`, `se3 hz`).
//! - [`cmd`]: one request to a running stack's commander (`se3 cmd`).
//! - [`replay`]: a recording's imu/pose through the estimator and controller (`se3 replay`).

pub mod cli;
pub mod cmd;
pub mod driver_check;
pub mod latency;
pub mod metrics;
pub mod montecarlo;
pub mod plots;
pub mod record;
pub mod replay;
pub mod run;
pub mod scenario;
pub mod sim;
pub mod topics;
