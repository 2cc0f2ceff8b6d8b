//! `se3 sim`: the closed loop in one process, deterministic, no IPC.
//!
//! Ideal state feedback: the controller sees the plant's true state. The
//! controller runs at `sim.control_rate_hz` (500 Hz) and its command is held
//! (zero-order hold) over the period while the plant integrates
//! `plant.substeps` substeps. The command computed from the state at `t_k` is
//! applied over `[t_k, t_k+1]`.

use std::time::Instant;

use se3_controller::TrackingController;
use se3_controller::flatness::{self, ReferenceSample};
use se3_core::so3;
use se3_plant::Plant;

use crate::metrics::{self, Summary, SummaryBuilder, TickRecord};
use crate::scenario::Scenario;

/// Why a run could not start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("plant configuration: {0}")]
    Plant(String),
    #[error("controller configuration: {0}")]
    Controller(String),
    #[error("reference: {0}")]
    Reference(String),
    #[error("{0}")]
    Remark11(String),
    #[error("initial state: {field}: {message}")]
    Initial { field: String, message: String },
}

/// What the feasibility and Remark 11 checks found before the run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Preflight {
    /// Smallest reference thrust `f_r` over the run, N.
    pub f_r_min_n: f64,
    /// Largest reference thrust over the run, N.
    pub f_r_max_n: f64,
    /// Upper bound on `|u|` guaranteed by the gains (Remark 11), m/s² (`inf` if none).
    pub u_bound_m_s2: f64,
    /// `f_r_min / m̂`, m/s²: `|u|` must stay below it for `f > 0`.
    pub u_limit_m_s2: f64,
    /// A warning when the bound does not hold (the run still goes on unless
    /// `sim.strict_remark11` is set).
    pub warning: Option<String>,
}

/// Reference thrust floor below which a reference is refused, as a fraction of `m̂ g`.
pub const F_R_FLOOR_FRACTION: f64 = 0.05;

/// A finished run.
#[derive(Clone, Debug)]
pub struct SimRun {
    pub preflight: Preflight,
    pub summary: Summary,
    /// Every tick, when recording was asked for.
    pub records: Vec<TickRecord>,
}

/// Everything the loop needs, built and validated from a scenario.
pub struct Loop {
    pub plant: Plant,
    pub controller: se3_controller::AnyController,
    pub trajectory: Box<dyn se3_controller::reference::Trajectory>,
    pub m_hat: f64,
    pub j_hat: nalgebra::Matrix3<f64>,
    pub g: f64,
    pub dt: f64,
    pub ticks: u64,
    pub preflight: Preflight,
}

impl Loop {
    /// Builds the plant, controller and reference and runs the preflight checks.
    pub fn new(scenario: &Scenario) -> Result<Self, SimError> {
        let plant_params = scenario
            .plant_params()
            .map_err(|e| SimError::Plant(e.to_string()))?;
        let initial = scenario
            .initial
            .state()
            .map_err(|(field, message)| SimError::Initial { field, message })?;
        let controller = scenario
            .controller
            .build()
            .map_err(|e| SimError::Controller(e.to_string()))?;
        let trajectory = scenario
            .reference
            .build()
            .map_err(|e| SimError::Reference(e.to_string()))?;
        let cc = &scenario.controller;
        let (m_hat, g) = (cc.mass_kg, cc.gravity_m_s2);
        let j_hat = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::from(cc.inertia_kg_m2));
        let dt = scenario.control_period_s();
        let duration = scenario.sim.duration_s;
        let ticks = (duration / dt).round() as u64;
        let feasibility = flatness::check_feasibility(
            trajectory.as_ref(),
            0.0,
            duration,
            dt,
            m_hat,
            &j_hat,
            g,
            F_R_FLOOR_FRACTION * m_hat * g,
        )
        .map_err(|e| SimError::Reference(e.to_string()))?;
        let u_bound = controller.u_bound();
        let u_limit = feasibility.f_r_min / m_hat;
        // Remark 11 is the paper's law's guarantee; the Lee baseline makes no such claim.
        let warning = match controller {
            se3_controller::AnyController::Lee(_) => None,
            se3_controller::AnyController::Lefeber(_) => {
                se3_controller::remark11::check_remark11(u_bound, feasibility.f_r_min, m_hat)
                    .err()
                    .map(|v| v.to_string())
            }
        };
        if let (Some(w), true) = (&warning, scenario.sim.strict_remark11) {
            return Err(SimError::Remark11(format!(
                "{w} (sim.strict_remark11 = true)"
            )));
        }
        let preflight = Preflight {
            f_r_min_n: feasibility.f_r_min,
            f_r_max_n: feasibility.f_r_max,
            u_bound_m_s2: u_bound,
            u_limit_m_s2: u_limit,
            warning,
        };
        Ok(Self {
            plant: Plant::new(plant_params, initial),
            controller,
            trajectory,
            m_hat,
            j_hat,
            g,
            dt,
            ticks,
            preflight,
        })
    }

    /// The reference sample at `t`.
    pub fn reference(&self, t: f64) -> Result<ReferenceSample, SimError> {
        self.reference_of(&self.trajectory.flat_output(t), t)
    }

    /// The reference (7) of the flat output `flat` at `t` for the loop's model.
    pub fn reference_of(
        &self,
        flat: &se3_controller::FlatOutput,
        t: f64,
    ) -> Result<ReferenceSample, SimError> {
        flatness::reference_sample(flat, t, self.m_hat, &self.j_hat, self.g)
            .map_err(|e| SimError::Reference(e.to_string()))
    }

    /// Runs to the end. `record` keeps every tick; `progress` is called with
    /// the fraction done about every 1 % of the run.
    pub fn run(
        mut self,
        record: bool,
        settle_epsilon: f64,
        mut progress: impl FnMut(f64),
    ) -> Result<SimRun, SimError> {
        let start = Instant::now();
        let mut summary =
            SummaryBuilder::with_settle_epsilon(self.ticks as f64 * self.dt, settle_epsilon);
        let mut records = Vec::with_capacity(if record { self.ticks as usize + 1 } else { 0 });
        let every = (self.ticks / 100).max(1);
        for k in 0..=self.ticks {
            let t = k as f64 * self.dt;
            let x = *self.plant.state();
            let reference = self.reference(t)?;
            let out = self.controller.step(&x, &reference, self.dt);
            let report = (k < self.ticks).then(|| self.plant.step(&out.wrench, self.dt));
            let saturated = report.as_ref().is_some_and(|r| r.saturation.any());
            let achieved = report.map_or(out.wrench, |r| r.achieved);
            let tick = TickRecord {
                t,
                state: x,
                rho_r: reference.rho_r[0],
                command: out.wrench,
                achieved,
                eps: metrics::epsilon(
                    &x,
                    &reference.rho_r[0],
                    &reference.r_r,
                    &reference.nu_r,
                    &reference.omega_r,
                ),
                att_err_rad: so3::angle(&out.diag.r_e),
                att_ref_err_rad: so3::angle(&(reference.r_r.transpose() * x.r)),
            };
            summary.push(&tick, out.diag.thrust_floor_hit, saturated);
            if record {
                records.push(tick);
            }
            if k % every == 0 {
                progress(k as f64 / self.ticks.max(1) as f64);
            }
        }
        Ok(SimRun {
            preflight: self.preflight,
            summary: summary.finish(start.elapsed().as_secs_f64()),
            records,
        })
    }
}

/// Builds and runs a scenario.
pub fn simulate(
    scenario: &Scenario,
    record: bool,
    progress: impl FnMut(f64),
) -> Result<SimRun, SimError> {
    if scenario.reference.is_commanded() {
        return Err(SimError::Reference(
            "reference.kind = \"commander\" flies the commander's intents, which only a mission stack has: \
             fly it with se3 run (se3 run --mission FILE)"
                .to_string(),
        ));
    }
    Loop::new(scenario)?.run(record, metrics::SETTLE_EPSILON, progress)
}
