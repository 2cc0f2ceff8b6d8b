//! `se3-estimator`: the sensor models and the state estimator of the se3 stack.
//!
//! Pure logic, no I/O, no clock: time is passed in (seconds of simulated time).
//!
//! - [`config`]: `[sensors]` ([`SensorConfig`]) and `[estimator]` ([`EstimatorConfig`]),
//!   AR.Drone 2.0-like defaults, validated into [`SensorParams`] / [`EstimatorParams`].
//! - [`sensors`]: [`SensorModel`] turns the plant's truth into an IMU sample per tick, an AHRS
//!   attitude at its rate and position fixes delayed by 0.1 s (the paper's simulation), with
//!   noise, random-walk biases and dropouts, deterministic from a seed.
//! - [`filter`]: [`Estimator`], IMU-driven prediction of attitude (exp map) and of a
//!   position/velocity/accel-bias KF, Mahony correction from the attitude, and delayed position
//!   fixes fused at their measurement time by buffer and replay (PX4 EKF2-style).
//! - [`attitude`], [`position`]: the math of the two parts as free functions.
//! - [`deadline`]: the deadline on the `pose` input (no fix for `estimator.pose_deadline_s`).
//! - [`core`]: the per-message logic of the two processes ([`core::SensorsCore`],
//!   [`core::EstimatorCore`]); [`node`]: their wiring on the node scaffold.
//! - [`ring`]: the fixed-capacity ring buffer behind the delay line and the replay history.
//!
//! A hardware driver replaces plant + [`SensorModel`] by publishing the same readings
//! ([`ImuReading`], [`AttitudeReading`], [`PositionReading`]); the estimator uses nothing else.

#[cfg(test)]
#[global_allocator]
static ALLOCATOR: se3_node::alloc_counter::CountingAllocator =
    se3_node::alloc_counter::CountingAllocator;
pub mod attitude;
pub mod config;
pub mod core;
pub mod deadline;
pub mod filter;
pub mod node;
pub mod position;
pub mod ring;
pub mod sensors;

pub use config::{
    AhrsConfig, ConfigError, EstimatorConfig, EstimatorKind, EstimatorParams, ImuNoiseConfig,
    PositionConfig, SensorConfig, SensorParams,
};
pub use filter::{Estimate, Estimator, Rejection, RejectionCounts};
pub use sensors::{AttitudeReading, ImuReading, PositionReading, SensorModel, SensorOutput};
