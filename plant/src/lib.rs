//! `se3-plant`: the simulated quadrotor of the se3 stack — rigid-body model,
//! Lie-group integrator and actuator model. Pure logic: no I/O, no clock, no
//! allocation or panics in the per-step code.
//!
//! - [`config`]: `[vehicle]`, `[actuator]`, `[disturbance]`, the plant's
//!   `substeps` and `[plant.ground]`, parsed strictly and validated into typed
//!   SI parameters.
//! - [`dynamics`]: the model (6) of the paper as plain functions
//!   ([`dynamics::derivatives`], [`dynamics::specific_force_body`]).
//! - [`integrator`]: one RKMK4 step on SO(3) × R⁹ that keeps `R` a rotation.
//! - [`actuator`]: the PX4 quad-X mixer, its saturation policy (roll/pitch
//!   first, then collective thrust, then yaw) and first-order motor lag.
//! - [`ground`]: the optional ground plane (`[plant.ground]`, off by default):
//!   resting, Coulomb friction, lift-off and inelastic touch-down.
//! - [`plant`]: [`Plant`], which steps all of it one control period at a time
//!   under a zero-order-held wrench command and reports what was achieved.
//!
//! Conventions (docs/controller-math.md): NED inertial frame, FRD body frame,
//! `R` maps body to inertial, `e3 = [0, 0, 1]` points down, the collective
//! thrust `f ≥ 0` acts along body `-e3`.

pub mod actuator;
pub mod config;
pub mod core;
pub mod dynamics;
pub mod ground;
pub mod integrator;
pub mod node;
pub mod plant;

pub use actuator::{Allocation, Mixer, SaturationReport};
pub use config::{
    ActuatorConfig, ActuatorParams, ConfigError, Disturbance, DisturbanceConfig, GroundConfig,
    GroundParams, PlantConfig, PlantParams, VehicleConfig, VehicleParams,
};
pub use dynamics::{StateDerivative, derivatives, specific_force_body};
pub use ground::Touchdown;
pub use integrator::rkmk4_step;
pub use plant::{Plant, StateError, StepReport};

// The tests check that stepping never allocates (see se3_node::alloc_counter).
#[cfg(test)]
#[global_allocator]
static ALLOCATOR: se3_node::alloc_counter::CountingAllocator =
    se3_node::alloc_counter::CountingAllocator;
