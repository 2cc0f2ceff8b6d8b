//! `se3-controller`: the almost-global SE(3) tracking controller of Lefeber,
//! van den Eijnden and Nijmeijer, its references, and the Lee et al. baseline.
//!
//! Pure logic: no I/O, no clock, no allocation in the per-step code. Equations
//! and conventions (NED world, FRD body, `R` body to inertial, `e3` down,
//! thrust `f ≥ 0` along body `−e3`) follow `docs/controller-math.md`.
//!
//! - [`reference`](mod@reference): flat outputs `ρ_r(t)`, `ψ_r(t)` with analytic derivatives
//!   (paper, hover, circle, Lissajous) and the `[reference]` configuration.
//! - [`flat_output`]: the flat output a reference gives at a time and the [`flat_output::Trajectory`] trait.
//! - [`flatness`]: the reference (7) — `R_r, ν_r, ω_r, f_r, τ_r` and the
//!   derivatives the controller needs, exact (dual numbers in time).
//! - [`law`]: the [`TrackingController`] trait, [`ControlOutput`], [`Diagnostics`].
//! - [`lefeber`]: the paper's law (13), (16)–(20) with exact `ω_d, ω_d'`, and
//!   the Remark 11 bound on `|u|`.
//! - [`remark11`]: the bound on `|u|` and the thrust-margin check of Remark 11.
//! - [`lee`]: the geometric controller of Lee, Leok and McClamroch (2010).
//! - [`config`]: the `[controller]` configuration, built into an [`AnyController`]
//!   ([`any`]: either law behind one type).
//! - [`validate`]: [`ConfigError`] and the checks every table uses.
//! - [`recovery`]: the least excursion a recovery from a start can have under the
//!   law's structure (thrust floor, bounded `u`).
//! - [`schedule`]: the commander's intents (`reference.kind = "commander"`): queued until
//!   their start time, then flown; disarmed until the first armed one.
//! - [`ladder`]: the failsafe ladder for a stale estimate (`[failsafe]`):
//!   hold → descend → motors off.
//! - [`commander`]: the flight state machine and the mission script of `se3-commander`.
//!
//! ```
//! use se3_controller::{TrackingController, config::ControllerConfig, flatness, reference::{PaperTrajectory, Trajectory}};
//! let cfg = ControllerConfig::default();
//! let mut law = cfg.build().expect("the defaults are valid");
//! let j = cfg.j_hat().expect("valid");
//! let reference = flatness::reference_sample(&PaperTrajectory.flat_output(0.0), 0.0, cfg.mass_kg, &j, cfg.gravity_m_s2)
//!     .expect("feasible");
//! let out = law.step(&PaperTrajectory::vehicle_initial_state(), &reference, 0.002);
//! assert!(out.wrench.f > 0.0 && !out.diag.thrust_floor_hit);
//! ```

pub mod any;
pub mod commander;
pub mod config;
pub mod core;
pub mod flat_output;
pub mod flatness;
pub mod ladder;
pub mod law;
pub mod lee;
pub mod lefeber;
pub mod node;
pub mod recovery;
pub mod reference;
pub mod remark11;
pub mod schedule;
pub mod trajectory;
pub mod validate;

#[cfg(test)]
#[global_allocator]
static ALLOCATOR: se3_node::alloc_counter::CountingAllocator =
    se3_node::alloc_counter::CountingAllocator;
#[cfg(test)]
mod test_support;

pub use any::AnyController;
pub use config::{ControllerConfig, ControllerKind};
pub use flatness::{FlatnessError, ReferenceSample, reference_sample};
pub use law::{ControlOutput, Diagnostics, TrackingController};
pub use lee::{LeeController, LeeGains};
pub use lefeber::{IntegratorState, LefeberController, LefeberGains, Sigma};
pub use reference::{FlatOutput, ReferenceConfig, Trajectory};
pub use validate::ConfigError;
