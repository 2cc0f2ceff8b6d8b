//! Tracking metrics shared by `se3 sim`, `se3 run` and `se3 montecarlo`:
//! the paper's error measure (8), the per-tick record behind the CSV, and the
//! run summary with its fixed JSON keys.

use nalgebra::Vector3;
use se3_core::{RigidBodyState, Wrench};
use serde::Serialize;

/// The error measure (8), defined beside the laws ([`se3_controller::law::epsilon`]).
pub use se3_controller::law::epsilon;

/// One control tick: what the CSV holds and the summary is computed from.
#[derive(Clone, Copy, Debug)]
pub struct TickRecord {
    /// Simulated time, s.
    pub t: f64,
    /// True (plant) state at `t`.
    pub state: RigidBodyState,
    /// Reference position ρ_r(t), NED, m.
    pub rho_r: Vector3<f64>,
    /// Commanded wrench computed at `t`.
    pub command: Wrench,
    /// Wrench the actuators achieved over the following period.
    pub achieved: Wrench,
    /// Error measure (8).
    pub eps: f64,
    /// `|log R_e|`, rad.
    pub att_err_rad: f64,
    /// `|log(R_rᵀ R)|`, rad.
    pub att_ref_err_rad: f64,
}

/// The CSV header; the first 14 columns are the documented contract.
pub const CSV_HEADER: &str = "t,x,y,z,xr,yr,zr,f,tau_x,tau_y,tau_z,eps,att_err_rad,att_ref_err_rad,\
f_achieved,tau_x_achieved,tau_y_achieved,tau_z_achieved,vx_body,vy_body,vz_body,wx,wy,wz";

impl TickRecord {
    /// One CSV line (no newline), full precision so runs can be compared exactly.
    pub fn csv_line(&self) -> String {
        let s = &self.state;
        let v = [
            self.t,
            s.rho.x,
            s.rho.y,
            s.rho.z,
            self.rho_r.x,
            self.rho_r.y,
            self.rho_r.z,
            self.command.f,
            self.command.tau.x,
            self.command.tau.y,
            self.command.tau.z,
            self.eps,
            self.att_err_rad,
            self.att_ref_err_rad,
            self.achieved.f,
            self.achieved.tau.x,
            self.achieved.tau.y,
            self.achieved.tau.z,
            s.nu.x,
            s.nu.y,
            s.nu.z,
            s.omega.x,
            s.omega.y,
            s.omega.z,
        ];
        v.iter()
            .map(|x| format!("{x:e}"))
            .collect::<Vec<_>>()
            .join(",")
    }
}

/// The run summary (`--json`). Keys are part of the CLI contract.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub final_epsilon: f64,
    pub final_position_error_m: f64,
    /// Mean of `(ρ_r − ρ)_z` over the last 10 s: positive means above the reference (NED).
    pub altitude_offset_m: f64,
    pub position_rms_last10s_m: f64,
    pub min_thrust_n: f64,
    pub max_thrust_n: f64,
    pub max_torque_nm: f64,
    /// First time after which ε stays below 0.01 (the builder's threshold);
    /// `null` when it never settles.
    pub settle_time_s: Option<f64>,
    pub wall_time_s: f64,
    pub duration_s: f64,
    pub ticks: u64,
    /// Largest `|ρ − ρ_r|` over the run, m (`null` when no tick was measured).
    pub max_position_error_m: Option<f64>,
    /// Ticks at which the controller's thrust hit its floor.
    pub thrust_floor_ticks: u64,
    /// Ticks at which the actuator saturated.
    pub saturated_ticks: u64,
}

/// Threshold of `settle_time_s`.
pub const SETTLE_EPSILON: f64 = 0.01;
/// Window of the `*_last10s` statistics, s.
pub const LAST_WINDOW_S: f64 = 10.0;

/// Accumulates a [`Summary`] tick by tick without storing the run.
#[derive(Clone, Debug)]
pub struct SummaryBuilder {
    duration_s: f64,
    settle_epsilon: f64,
    ticks: u64,
    last: Option<TickRecord>,
    min_f: f64,
    max_f: f64,
    max_tau: f64,
    max_pos_err: f64,
    settle: Option<f64>,
    window_n: u64,
    window_dz: f64,
    window_sq: f64,
    thrust_floor_ticks: u64,
    saturated_ticks: u64,
}

impl SummaryBuilder {
    /// `duration_s` is the planned run length (it places the last-10-s window);
    /// `settle_time_s` uses [`SETTLE_EPSILON`].
    pub fn new(duration_s: f64) -> Self {
        Self::with_settle_epsilon(duration_s, SETTLE_EPSILON)
    }

    /// As [`SummaryBuilder::new`], with another threshold for `settle_time_s`.
    pub fn with_settle_epsilon(duration_s: f64, settle_epsilon: f64) -> Self {
        Self {
            duration_s,
            settle_epsilon,
            ticks: 0,
            last: None,
            min_f: f64::INFINITY,
            max_f: f64::NEG_INFINITY,
            max_tau: 0.0,
            max_pos_err: 0.0,
            settle: None,
            window_n: 0,
            window_dz: 0.0,
            window_sq: 0.0,
            thrust_floor_ticks: 0,
            saturated_ticks: 0,
        }
    }

    pub fn push(&mut self, r: &TickRecord, thrust_floor_hit: bool, saturated: bool) {
        self.ticks += 1;
        self.min_f = self.min_f.min(r.command.f);
        self.max_f = self.max_f.max(r.command.f);
        self.max_tau = self.max_tau.max(r.command.tau.norm());
        let e = r.rho_r - r.state.rho;
        self.max_pos_err = self.max_pos_err.max(e.norm());
        if r.eps < self.settle_epsilon {
            self.settle.get_or_insert(r.t);
        } else {
            self.settle = None;
        }
        if r.t >= self.duration_s - LAST_WINDOW_S - 1e-9 {
            self.window_n += 1;
            self.window_dz += e.z;
            self.window_sq += e.norm_squared();
        }
        self.thrust_floor_ticks += u64::from(thrust_floor_hit);
        self.saturated_ticks += u64::from(saturated);
        self.last = Some(*r);
    }

    pub fn finish(&self, wall_time_s: f64) -> Summary {
        let (final_eps, final_err, t_end) = match &self.last {
            Some(r) => (r.eps, (r.rho_r - r.state.rho).norm(), r.t),
            None => (f64::NAN, f64::NAN, 0.0),
        };
        let n = self.window_n.max(1) as f64;
        Summary {
            final_epsilon: final_eps,
            final_position_error_m: final_err,
            altitude_offset_m: self.window_dz / n,
            position_rms_last10s_m: (self.window_sq / n).sqrt(),
            min_thrust_n: self.min_f,
            max_thrust_n: self.max_f,
            max_torque_nm: self.max_tau,
            settle_time_s: self.settle,
            wall_time_s,
            duration_s: t_end,
            ticks: self.ticks,
            max_position_error_m: (self.ticks > 0).then_some(self.max_pos_err),
            thrust_floor_ticks: self.thrust_floor_ticks,
            saturated_ticks: self.saturated_ticks,
        }
    }
}

/// Mean of `(ρ_r − ρ)` over the last `periods` whole periods of length
/// `period_s` ending at the last record (the paper's offsets are means over
/// whole 2π periods, which cancel the 1 rad/s ripple).
pub fn mean_offset_over_periods(
    records: &[TickRecord],
    period_s: f64,
    periods: u32,
) -> Option<Vector3<f64>> {
    let t_end = records.last()?.t;
    let t_start = t_end - period_s * f64::from(periods);
    let window: Vec<_> = records.iter().filter(|r| r.t > t_start).collect();
    if window.is_empty() || t_start < 0.0 {
        return None;
    }
    let sum: Vector3<f64> = window.iter().map(|r| r.rho_r - r.state.rho).sum();
    Some(sum / window.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(t: f64, dz: f64, eps: f64) -> TickRecord {
        let mut state = RigidBodyState::at_rest();
        state.rho.z = -dz;
        TickRecord {
            t,
            state,
            rho_r: Vector3::zeros(),
            command: Wrench {
                f: 4.0 + t,
                tau: Vector3::new(0.0, 0.0, t),
            },
            achieved: Wrench::zero(),
            eps,
            att_err_rad: 0.0,
            att_ref_err_rad: 0.0,
        }
    }

    #[test]
    fn summary_uses_the_last_window_and_the_settling_rule() {
        let mut b = SummaryBuilder::new(20.0);
        for k in 0..=200 {
            let t = f64::from(k) * 0.1;
            // eps dips below 0.01 at t = 5, rises at t = 8, and settles for good at t = 12.
            let eps = if (5.0..8.0).contains(&t) || t >= 12.0 - 1e-9 {
                0.001
            } else {
                1.0
            };
            let dz = if t >= 10.0 - 1e-9 { 0.2 } else { 5.0 };
            b.push(&record(t, dz, eps), false, false);
        }
        let s = b.finish(0.0);
        assert!(
            (s.altitude_offset_m - 0.2).abs() < 1e-12,
            "{}",
            s.altitude_offset_m
        );
        assert_eq!(s.settle_time_s.map(|t| (t * 10.0).round()), Some(120.0));
        assert_eq!(s.min_thrust_n, 4.0);
        assert_eq!(s.max_thrust_n, 24.0);
        assert_eq!(s.ticks, 201);
        assert!(s.max_position_error_m.is_some_and(|e| e > 4.9));
    }

    #[test]
    fn a_summary_of_no_ticks_has_no_position_error_rather_than_zero() {
        let s = SummaryBuilder::new(1.0).finish(0.0);
        assert_eq!(s.max_position_error_m, None);
        let json = serde_json::to_value(&s).expect("json");
        assert!(json["max_position_error_m"].is_null(), "{json}");
    }
}
