//! The driver path: a driver written with the kit
//! (`se3-sim-driver`: the plant and sensor models in one process) flies the
//! stack through `se3 run --plant PATH` exactly as the simulator pair does,
//! and `se3 driver-check` passes it and names each rule it is made to break.

use std::sync::atomic::AtomicBool;

use se3_tests::stack;
use se3_tools::cli::ScenarioArgs;
use se3_tools::driver_check::{self, DriverCheckArgs};

fn sim_driver() -> String {
    stack::ensure_binaries()
        .join("se3-sim-driver")
        .display()
        .to_string()
}

#[test]
fn a_driver_written_with_the_kit_flies_the_stack_as_the_simulator_pair_does() {
    let config = stack::config("stack.toml");
    let mut native = stack::run_args(&config, "drn");
    native.scenario.duration = Some(6.0);
    let mut driven = stack::run_args(&config, "drd");
    driven.scenario.duration = Some(6.0);
    driven.plant = Some(sim_driver());
    let a = stack::launch(&native);
    let b = stack::launch(&driven);
    assert_eq!(a.exit_code, 0, "{:?}", a.summary.failures);
    assert_eq!(b.exit_code, 0, "{:?}", b.summary.failures);
    assert_eq!(b.summary.ticks_missing, 0);
    assert!(
        b.summary.processes.contains_key("driver"),
        "{:?}",
        b.summary.processes.keys()
    );
    assert!(!b.summary.processes.contains_key("se3-plant"));
    assert_eq!(a.records.len(), b.records.len());
    // Same models, same seed, same tick order: the lockstep runs agree exactly.
    let mut max_d: f64 = 0.0;
    for (x, y) in a.records.iter().zip(&b.records) {
        max_d = max_d.max((x.state.rho - y.state.rho).amax());
        max_d = max_d.max((x.command.f - y.command.f).abs());
    }
    eprintln!(
        "native vs kit driver over {} ticks: max difference {max_d:e}; final error {:.4} / {:.4} m",
        a.records.len(),
        a.summary.base.final_position_error_m,
        b.summary.base.final_position_error_m
    );
    assert_eq!(max_d, 0.0);
    // From 3.4 m off at t = 0 to within 0.5 m at 6 s (0.26 m measured).
    assert!(b.summary.base.final_position_error_m < 0.5);
}

#[test]
fn a_driver_without_ground_truth_is_flown_and_scored_against_its_estimate() {
    // A relative path is relative to where `se3 run` runs (here: the package directory).
    let driver = std::path::absolute(sim_driver()).expect("absolute");
    let cwd = std::env::current_dir().expect("cwd");
    let relative = pathdiff(&driver, &cwd);
    let config = stack::write_config(
        "drt",
        &format!(
            "{}\n[stack]\nplant = {:?}\nplant_args = [\"--no-truth\"]\n",
            std::fs::read_to_string(stack::config("stack.toml")).expect("stack.toml"),
            relative.display().to_string()
        ),
    );
    let mut args = stack::run_args(&config, "drt");
    args.scenario.duration = Some(4.0);
    let run = stack::launch(&args);
    assert_eq!(run.exit_code, 0, "{:?}", run.summary.failures);
    assert_eq!(run.summary.truth_source, "estimate");
    assert_eq!(run.summary.ticks_missing, 0);
    assert!(run.summary.estimator_position_rms_m.is_nan());
    // The same flight as the native run: scored against the estimate instead of
    // the truth, the final error differs by the estimator's error (~1 cm).
    let mut native = stack::run_args(&stack::config("stack.toml"), "drtn");
    native.scenario.duration = Some(4.0);
    let native = stack::launch(&native);
    let (a, b) = (
        native.summary.base.final_position_error_m,
        run.summary.base.final_position_error_m,
    );
    eprintln!("final error at 4 s: native (truth) {a:.4} m, no-truth driver (estimate) {b:.4} m");
    assert!((a - b).abs() < 0.05, "{a} vs {b}");
}

/// `to` relative to `from` (both absolute).
fn pathdiff(to: &std::path::Path, from: &std::path::Path) -> std::path::PathBuf {
    let (t, f): (Vec<_>, Vec<_>) = (to.components().collect(), from.components().collect());
    let common = t.iter().zip(&f).take_while(|(a, b)| a == b).count();
    let mut out = std::path::PathBuf::new();
    for _ in common..f.len() {
        out.push("..");
    }
    for c in &t[common..] {
        out.push(c);
    }
    out
}

#[test]
fn a_missing_driver_or_a_passthrough_estimator_is_refused_before_anything_starts() {
    let mut args = stack::run_args(&stack::config("stack.toml"), "drx");
    args.plant = Some("/nonexistent/se3-driver".to_string());
    let err = se3_tools::run::launch(&args, &AtomicBool::new(false))
        .err()
        .expect("refused");
    assert!(
        err.to_string().contains("no such driver executable"),
        "{err:#}"
    );
    let mut args = stack::run_args(&stack::config("ideal-stack.toml"), "drp");
    args.plant = Some(sim_driver());
    let err = se3_tools::run::launch(&args, &AtomicBool::new(false))
        .err()
        .expect("refused");
    assert!(err.to_string().contains("passthrough"), "{err:#}");
}

fn check(tag: &str, extra: &[&str]) -> driver_check::Report {
    let mut driver = vec![sim_driver()];
    driver.extend(extra.iter().map(|s| s.to_string()));
    let args = DriverCheckArgs {
        scenario: ScenarioArgs {
            config: Some(stack::config("stack.toml")),
            duration: Some(3.0),
            no_integral: false,
            controller: None,
        },
        lockstep: true,
        json: false,
        instance: Some(stack::unique(tag)),
        driver,
    };
    let report = driver_check::run(&args, &AtomicBool::new(false)).expect("the check runs");
    driver_check::print(&report).expect("print the report");
    report
}

#[test]
fn driver_check_passes_the_reference_driver_and_names_each_rule_it_is_made_to_break() {
    let good = check("dcok", &[]);
    assert!(good.passed(), "{:?}", good.failed());
    for (broken, rule) in [
        ("tick-gap", "imu_every_tick"),
        ("no-attitude", "ahrs_attitude"),
        ("old-fix", "pose_fixes"),
        ("no-failsafe", "own_failsafe"),
        ("no-heartbeat", "heartbeat"),
    ] {
        let r = check(&format!("dc{}", &broken[..4]), &["--break", broken]);
        assert_eq!(r.failed(), vec![rule], "--break {broken}");
    }
}
