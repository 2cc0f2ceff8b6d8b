//! The paper's scenario (Section VII) with ideal sensing, in process: the
//! figures the math doc gives from an independent integration of the
//! continuous-time loop must come out of `se3 sim`'s loop.

use se3_tools::metrics::{TickRecord, mean_offset_over_periods};
use se3_tools::scenario::Scenario;
use se3_tools::sim::{SimRun, simulate};

const PERIOD: f64 = std::f64::consts::TAU; // the reference moves at 1 rad/s

fn paper() -> Scenario {
    Scenario::from_toml("", "paper").expect("the built-in scenario is valid")
}

fn fly(mut s: Scenario, duration_s: f64) -> SimRun {
    s.sim.duration_s = duration_s;
    simulate(&s, true, |_| {}).expect("runs")
}

/// Peak-to-peak of `ρ_r − ρ` on one axis over the last whole period.
fn ripple(records: &[TickRecord], axis: usize) -> f64 {
    let t_end = records.last().map_or(0.0, |r| r.t);
    let (lo, hi) = records
        .iter()
        .filter(|r| r.t > t_end - PERIOD)
        .map(|r| r.rho_r[axis] - r.state.rho[axis])
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), e| {
            (lo.min(e), hi.max(e))
        });
    hi - lo
}

#[test]
fn without_integral_action_the_vehicle_settles_0_19_m_above_the_reference() {
    let mut s = paper();
    s.controller.integral = false;
    let run = fly(s, 40.0);
    let mean = mean_offset_over_periods(&run.records, PERIOD, 3).expect("long enough");
    // k_ρ σ(x) = g (1 − m/m̂)  ⇒  x ≈ 0.192 m (math doc), positive z of ρ_r − ρ = above.
    assert!(
        (mean.z - 0.192).abs() < 0.01,
        "mean altitude offset {:.4} m, expected 0.19 ± 0.01",
        mean.z
    );
    assert!(
        mean.x.abs() < 0.01 && mean.y.abs() < 0.01,
        "horizontal mean offset {mean:?}"
    );
}

#[test]
fn integral_action_removes_the_altitude_offset_but_not_the_ripple() {
    let run = fly(paper(), 40.0);
    let mean = mean_offset_over_periods(&run.records, PERIOD, 3).expect("long enough");
    // The math doc: ≈ 3.5 mm with a saturating σ1 (the integrator settles at P_e = σ1(ρ̄)).
    assert!(
        mean.z.abs() < 0.008,
        "mean altitude offset with integral action {:.4} m",
        mean.z
    );
    assert!(mean.norm() < 0.01, "mean offset {mean:?}");
    for axis in 0..3 {
        let pp = ripple(&run.records, axis);
        // ±0.023 m per axis at 1 rad/s remains: the mass error is a disturbance
        // (m̂/m − 1)(g e3 − ρ_r'') that is constant only in part.
        assert!(
            (0.02..0.08).contains(&pp),
            "axis {axis}: ripple peak-to-peak {pp:.4} m, expected ≈ 0.046"
        );
    }
}

#[test]
fn at_30_s_the_paper_figures_are_reproduced() {
    let run = fly(paper(), 30.0);
    let s = &run.summary;
    assert!(
        (s.final_position_error_m - 0.029).abs() < 0.006,
        "|ρ_r − ρ| at 30 s = {}",
        s.final_position_error_m
    );
    assert!(
        (s.final_epsilon - 0.063).abs() < 0.01,
        "ε at 30 s = {}",
        s.final_epsilon
    );
    // f ∈ [3.78, 5.80] N, max |τ| ≈ 0.069 N m (at t = 0).
    assert!(
        (s.min_thrust_n - 3.78).abs() < 0.1,
        "min thrust {}",
        s.min_thrust_n
    );
    assert!(
        (s.max_thrust_n - 5.80).abs() < 0.1,
        "max thrust {}",
        s.max_thrust_n
    );
    assert!(
        (s.max_torque_nm - 0.069).abs() < 0.007,
        "max torque {}",
        s.max_torque_nm
    );
    let tau0 = run.records[0].command.tau.norm();
    assert!(
        (tau0 - s.max_torque_nm).abs() < 1e-3,
        "largest torque at t = 0: {tau0} vs {}",
        s.max_torque_nm
    );
    assert_eq!(
        s.saturated_ticks, 0,
        "the paper scenario must not reach the ideal actuator's limits"
    );
}

/// With `m = m̂` the continuous-time loop converges to zero (ε < 1e-6, see the
/// controller crate's continuous-time tests). The sampled loop holds each
/// command for a control period, which leaves a residual proportional to the
/// period: 5e-4 at 500 Hz. The test checks both that it is small and that it
/// is the sample-and-hold's (it halves when the rate doubles), not the law's.
#[test]
fn the_model_matched_vehicle_converges_up_to_the_sample_and_hold_residual() {
    let eps_at = |rate_hz: f64| {
        let mut s = paper();
        s.vehicle.mass_kg = s.controller.mass_kg;
        s.sim.control_rate_hz = rate_hz;
        let run = fly(s, 40.0);
        assert!(
            run.summary.settle_time_s.is_some_and(|t| t < 20.0),
            "settle {:?}",
            run.summary.settle_time_s
        );
        run.summary.final_epsilon
    };
    let (e500, e1000, e5000) = (eps_at(500.0), eps_at(1000.0), eps_at(5000.0));
    assert!(e500 < 1e-3, "ε at 40 s, 500 Hz: {e500:e}");
    let ratio = e1000 / e500;
    assert!(
        (0.4..0.6).contains(&ratio),
        "ε(1 kHz)/ε(500 Hz) = {ratio}: not O(dt)"
    );
    assert!(
        e5000 < e500 / 8.0,
        "ε at 5 kHz {e5000:e} vs 500 Hz {e500:e}"
    );
}

#[test]
fn the_thrust_stays_bounded_away_from_zero_in_the_paper_scenario() {
    for integral in [true, false] {
        let mut s = paper();
        s.controller.integral = integral;
        let run = fly(s, 30.0);
        assert!(
            run.summary.min_thrust_n > 3.0,
            "integral {integral}: min thrust {}",
            run.summary.min_thrust_n
        );
        assert!(
            run.preflight.warning.is_none(),
            "Remark 11 must hold for the paper's gains: {:?}",
            run.preflight.warning
        );
        assert!(run.preflight.u_bound_m_s2 < run.preflight.u_limit_m_s2);
        assert_eq!(run.summary.thrust_floor_ticks, 0);
    }
}

#[test]
fn the_lee_baseline_also_flies_the_paper_scenario() {
    let mut s = paper();
    s.controller.kind = se3_controller::config::ControllerKind::Lee;
    let run = fly(s, 30.0);
    assert!(
        run.summary.position_rms_last10s_m < 0.5,
        "Lee RMS {}",
        run.summary.position_rms_last10s_m
    );
}
