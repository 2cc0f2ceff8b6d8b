//! Either law behind one type, without heap allocation: what the node, `se3 sim`
//! and `se3 montecarlo` hold ([`crate::config::ControllerConfig::build`] makes one).

use se3_core::RigidBodyState;

use crate::flatness::ReferenceSample;
use crate::law::{ControlOutput, TrackingController};
use crate::lee::LeeController;
use crate::lefeber::LefeberController;

/// Either law, without heap allocation.
#[derive(Clone, Copy, Debug, PartialEq)]
#[allow(clippy::large_enum_variant)] // by design: plain data, no box, built once
pub enum AnyController {
    Lefeber(LefeberController),
    Lee(LeeController),
}

impl AnyController {
    /// Remark 11 bound on `|u|` (m/s²); the Lee law has none (`f64::INFINITY`).
    pub fn u_bound(&self) -> f64 {
        match self {
            AnyController::Lefeber(c) => c.u_bound(),
            AnyController::Lee(_) => f64::INFINITY,
        }
    }
}

impl TrackingController for AnyController {
    fn step(
        &mut self,
        state: &RigidBodyState,
        reference: &ReferenceSample,
        dt: f64,
    ) -> ControlOutput {
        match self {
            AnyController::Lefeber(c) => c.step(state, reference, dt),
            AnyController::Lee(c) => c.step(state, reference, dt),
        }
    }

    fn reset(&mut self) {
        match self {
            AnyController::Lefeber(c) => c.reset(),
            AnyController::Lee(c) => c.reset(),
        }
    }

    fn name(&self) -> &'static str {
        match self {
            AnyController::Lefeber(c) => c.name(),
            AnyController::Lee(c) => c.name(),
        }
    }
}
