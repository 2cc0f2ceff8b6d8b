//! With ideal sensors (no noise, no delay, estimator
//! pass-through), `se3 run --lockstep` reproduces `se3 sim` of the same
//! scenario: position and thrust time series agree to 1e-9.

use se3_tests::stack;
use se3_tools::scenario::Scenario;

#[test]
fn ideal_sensor_lockstep_run_reproduces_the_in_process_simulation() {
    let config = stack::config("ideal-stack.toml");
    let scenario = Scenario::load(&config).expect("ideal-stack.toml is valid");
    let sim = se3_tools::sim::simulate(&scenario, true, |_| {}).expect("se3 sim runs");

    let args = stack::run_args(&config, "eq");
    let run = stack::launch(&args);
    assert_eq!(
        run.exit_code, 0,
        "se3 run failed: {:?}",
        run.summary.failures
    );
    assert_eq!(run.summary.ticks_missing, 0);
    assert_eq!(run.records.len(), sim.records.len(), "same number of ticks");

    let mut max_pos: f64 = 0.0;
    let mut max_f: f64 = 0.0;
    for (a, b) in sim.records.iter().zip(&run.records) {
        assert_eq!(a.t, b.t);
        max_pos = max_pos.max((a.state.rho - b.state.rho).amax());
        max_f = max_f.max((a.command.f - b.command.f).abs());
    }
    eprintln!(
        "ideal stack vs sim over {} ticks: max |Δρ| = {max_pos:e} m, max |Δf| = {max_f:e} N; loop {:.0} Hz ({:.1}x real time)",
        sim.records.len(),
        run.summary.loop_rate_hz,
        run.summary.realtime_factor
    );
    assert!(max_pos <= 1e-9, "positions differ by {max_pos:e} m");
    assert!(max_f <= 1e-9, "thrusts differ by {max_f:e} N");
    // The summary has every key of `se3 sim --json`, plus the stack's.
    let sim_json = serde_json::to_value(&sim.summary).expect("json");
    let run_json = serde_json::to_value(&run.summary).expect("json");
    for key in sim_json
        .as_object()
        .expect("object")
        .keys()
        .map(String::as_str)
        .chain([
            "preflight",
            "loop_rate_hz",
            "late_ticks",
            "lost_messages",
            "rejected_messages",
            "estimator_position_rms_m",
        ])
    {
        assert!(run_json.get(key).is_some(), "se3 run's summary lacks {key}");
    }
    // Same values.
    assert!(
        (run.summary.base.final_position_error_m - sim.summary.final_position_error_m).abs() < 1e-9
    );
    assert_eq!(run.summary.lost_messages, 0);
    assert_eq!(run.summary.rejected_messages, 0);
}
