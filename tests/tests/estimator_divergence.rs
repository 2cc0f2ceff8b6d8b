//! The estimator's divergence detection and recovery on the real processes
//! (lockstep, `config/stack.toml`): the accelerometer clips at full scale
//! (`[faults]` kind `saturated_accel` on `imu`, published by `se3-sensors`)
//! for 10 samples and for 0.5 s; the estimate recovers, the commanded torque
//! comes back to its level before the fault, and `se3 run`'s summary reports
//! the clipped samples and the estimator's divergences, recoveries and
//! resets. The normal paper scenario declares no divergence, and an estimate
//! still diverged at the end of the run is a line in `failures`.
//!
//! Figures are printed (`eprintln!`, run with `--nocapture`); bounds are
//! ratios to the same run's own pre-fault flight or generous absolute levels.

use se3_core::msg::{Mode, ProcessKind};
use se3_tests::monitor::Monitor;
use se3_tests::stack;
use se3_tools::run::RunOutcome;

/// The `[faults]` entry: the accelerometer clipped for `count` samples from `from_tick`.
fn clipped(from_tick: u64, count: u64) -> String {
    format!(
        "[[faults.inject]]\ntopic = \"imu\"\nkind = \"saturated_accel\"\nfrom_tick = {from_tick}\ncount = {count}\n"
    )
}

/// Largest estimator error `|ρ̂ − ρ|` and commanded torque `|τ|` over `t ∈ [from, to)`.
fn max_errors(run: &RunOutcome, from: f64, to: f64) -> (f64, f64) {
    run.records
        .iter()
        .zip(&run.extra)
        .filter(|(r, _)| (from..to).contains(&r.t))
        .fold((0.0f64, 0.0f64), |(e, tau), (r, x)| {
            (e.max(x.estimate_error_m), tau.max(r.command.tau.norm()))
        })
}

fn clipped_run(tag: &str, from_tick: u64, count: u64, duration: f64) -> (RunOutcome, Vec<Mode>) {
    let mut args = stack::run_args(&stack::config_with(tag, &clipped(from_tick, count)), tag);
    args.scenario.duration = Some(duration);
    let monitor = Monitor::start(tag);
    let run = stack::launch(&args);
    (run, monitor.finish().modes_of(ProcessKind::Estimator))
}

/// Checks a run whose accelerometer clipped from 5 s on for `count` samples.
fn assert_recovered(run: &RunOutcome, modes: &[Mode], count: u64, what: &str) {
    let s = &run.summary;
    let spike_end = 5.0 + count as f64 * 0.002;
    let before = max_errors(run, 3.0, 5.0);
    let during = max_errors(run, 5.0, spike_end + 1.0);
    let after = max_errors(run, spike_end + 1.0, f64::INFINITY);
    eprintln!(
        "{what}: exit {}, clipped {}, divergences {}, recoveries {}, resets {}, estimator modes {modes:?}; \
         max estimator error / |tau| before {:.4} m / {:.4} N m, up to 1 s after {:.4} m / {:.4} N m, \
         later {:.4} m / {:.4} N m; estimator RMS {:.4} m, final error {:.4} m, failures {:?}",
        run.exit_code,
        s.saturated_imu_samples,
        s.estimator_divergences,
        s.estimator_recoveries,
        s.estimator_resets,
        before.0,
        before.1,
        during.0,
        during.1,
        after.0,
        after.1,
        s.estimator_position_rms_m,
        s.base.final_position_error_m,
        s.failures
    );
    assert_eq!(run.exit_code, 0, "{:?}", s.failures);
    assert!(s.failures.is_empty(), "{:?}", s.failures);
    assert_eq!(
        s.saturated_imu_samples, count,
        "every clipped sample counted"
    );
    assert_eq!(
        s.estimator_divergences, s.estimator_recoveries,
        "no divergence left open"
    );
    assert!(
        modes.contains(&Mode::Degraded),
        "the status said so: {modes:?}"
    );
    let last_flying = modes.iter().rev().find(|m| **m != Mode::Stopped);
    assert_eq!(last_flying, Some(&Mode::Running), "{modes:?}");
    // Back to the level of the flight before the fault: a few centimetres, not metres.
    assert!(
        after.0 < 0.05_f64.max(3.0 * before.0),
        "estimator error {} m after the recovery (before {} m)",
        after.0,
        before.0
    );
    assert!(
        after.1 < 0.05_f64.max(3.0 * before.1),
        "commanded torque {} N m after the recovery (before {} N m)",
        after.1,
        before.1
    );
}

#[test]
fn ten_clipped_accelerometer_samples_in_the_stack_leave_no_lasting_estimate_error() {
    let _serial = stack::exclusive();
    let (run, modes) = clipped_run("eclip10", 2500, 10, 10.0);
    assert_recovered(&run, &modes, 10, "10 clipped samples");
}

#[test]
fn half_a_second_of_clipped_accelerometer_in_the_stack_is_recovered_from_and_reported() {
    let _serial = stack::exclusive();
    let (run, modes) = clipped_run("eclip250", 2500, 250, 12.0);
    assert_recovered(&run, &modes, 250, "0.5 s clipped");
}

#[test]
fn the_paper_scenario_declares_no_divergence_in_30_s() {
    let _serial = stack::exclusive();
    let tag = "enodiv";
    let mut args = stack::run_args(&stack::config("stack.toml"), tag);
    args.scenario.duration = Some(30.0);
    let monitor = Monitor::start(tag);
    let run = stack::launch(&args);
    let modes = monitor.finish().modes_of(ProcessKind::Estimator);
    let s = &run.summary;
    eprintln!(
        "paper scenario 30 s: clipped {}, divergences {}, recoveries {}, resets {}, modes {modes:?}, estimator RMS {:.4} m",
        s.saturated_imu_samples,
        s.estimator_divergences,
        s.estimator_recoveries,
        s.estimator_resets,
        s.estimator_position_rms_m
    );
    assert_eq!(run.exit_code, 0, "{:?}", s.failures);
    assert_eq!(
        (
            s.saturated_imu_samples,
            s.estimator_divergences,
            s.estimator_recoveries,
            s.estimator_resets
        ),
        (0, 0, 0, 0)
    );
    assert!(!modes.contains(&Mode::Degraded), "{modes:?}");
}

#[test]
fn an_estimate_still_diverged_at_the_end_is_a_failure_of_the_run() {
    let _serial = stack::exclusive();
    let tag = "eopen";
    // The clipped samples taken as truth (almost no extra process noise) from 4 s to the
    // end: the fixes are gated, the divergence is declared, and the gated fixes bend with
    // the wrong acceleration, so no line fits them and the estimate never re-initialises.
    let extra = format!(
        "[estimator]\nkind = \"filter\"\nsaturated_accel_noise_std_m_s2 = 0.001\n{}",
        clipped(2000, 1_000_000)
    );
    let base = std::fs::read_to_string(stack::config("stack.toml"))
        .expect("config/stack.toml")
        .replace("[estimator]\nkind = \"filter\"", "");
    let config = stack::write_config(tag, &format!("{base}\n{extra}"));
    let mut args = stack::run_args(&config, tag);
    args.scenario.duration = Some(4.5);
    let run = stack::launch(&args);
    let s = &run.summary;
    eprintln!(
        "clipped to the end: exit {}, clipped {}, divergences {}, recoveries {}, resets {}, failures {:?}",
        run.exit_code,
        s.saturated_imu_samples,
        s.estimator_divergences,
        s.estimator_recoveries,
        s.estimator_resets,
        s.failures
    );
    assert!(s.estimator_divergences > s.estimator_recoveries);
    assert!(
        s.failures
            .iter()
            .any(|f| f.starts_with("the state estimate diverged and had not recovered")),
        "{:?}",
        s.failures
    );
}
