//! Test support: a vehicle that tracks perfectly. Its estimate is the reference the
//! controller flies at each instant — the newest intent whose `t0` has come — and, while that
//! intent is unarmed (or before any), where it last was, at rest.

use nalgebra::Vector3;

use crate::commander::config::CommanderParams;
use crate::commander::machine::{Commander, CommanderModel, EstimateView, Intent, Observation};
use crate::config::ControllerConfig;
use crate::flat_output::Trajectory;

/// Observation period, s (the estimator's 500 Hz).
pub const DT: f64 = 0.002;

/// The default commander with the paper's controller model (Remark 11's bound included).
pub fn commander_with(params: CommanderParams) -> Commander {
    let model = CommanderModel::from_controller(&ControllerConfig::default()).expect("valid");
    assert!(model.u_bound.is_some());
    Commander::new(params, model).expect("valid model")
}

pub fn commander() -> Commander {
    commander_with(CommanderParams::default())
}

#[derive(Clone, Debug)]
pub struct PerfectFlight {
    pub intents: Vec<Intent>,
    /// Where the vehicle stands while unarmed: position, yaw.
    rest: (Vector3<f64>, f64),
    /// The estimate's position standard deviation, m.
    pub std_m: f64,
    pub failsafe: bool,
    /// No estimate (lost).
    pub lost: bool,
}

impl PerfectFlight {
    pub fn new(position: Vector3<f64>) -> Self {
        Self {
            intents: Vec::new(),
            rest: (position, 0.0),
            std_m: 0.05,
            failsafe: false,
            lost: false,
        }
    }

    pub fn push(&mut self, intent: Option<Intent>) {
        if let Some(i) = intent {
            self.intents.push(i);
        }
    }

    /// The intent the controller flies at `t`: the newest whose `t0` has come.
    pub fn active(&self, t: f64) -> Option<&Intent> {
        self.intents
            .iter()
            .filter(|i| i.t0_s <= t)
            .max_by_key(|i| i.id)
    }

    pub fn estimate(&mut self, t: f64) -> EstimateView {
        let (position, velocity, yaw) = match self.active(t) {
            Some(i) if i.armed => {
                let f = i.trajectory.flat_output(t);
                (f.rho[0], f.rho[1], f.psi[0])
            }
            _ => (self.rest.0, Vector3::zeros(), self.rest.1),
        };
        self.rest = (position, yaw);
        EstimateView {
            position,
            velocity,
            yaw,
            position_std_m: self.std_m,
            initialized: true,
        }
    }

    pub fn observe(&mut self, t: f64) -> Observation {
        let estimate = self.estimate(t);
        Observation {
            t_s: t,
            estimate: (!self.lost).then_some(estimate),
            failsafe_active: self.failsafe,
        }
    }
}

/// Steps `cmd` every [`DT`] from `*t` (observe, intents into `flight`) until `done` or
/// `max_s` more seconds; returns whether `done` held.
pub fn run_until(
    cmd: &mut Commander,
    flight: &mut PerfectFlight,
    t: &mut f64,
    max_s: f64,
    done: impl Fn(&Commander) -> bool,
) -> bool {
    let end = *t + max_s;
    while *t < end {
        *t += DT;
        let obs = flight.observe(*t);
        let intent = cmd.observe(&obs);
        flight.push(intent);
        if done(cmd) {
            return true;
        }
    }
    false
}
