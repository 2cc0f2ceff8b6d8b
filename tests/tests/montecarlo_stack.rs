//! `se3 montecarlo --stack`: the in-process experiment's starts flown through the
//! real processes, two isolated stacks at once (release build; the stack's
//! binaries are built by `ensure_binaries`).

use std::sync::atomic::AtomicBool;

use se3_tests::stack;
use se3_tools::cli::ScenarioArgs;
use se3_tools::montecarlo::{self, Start, stack as mc_stack};
use se3_tools::scenario::Scenario;

#[test]
fn a_stack_monte_carlo_flies_every_start_in_stacks_that_never_see_each_other() {
    let bin_dir = stack::ensure_binaries();
    let config = stack::config("tuned.toml");
    let (text, origin) = mc_stack::scenario_text(Some(&config)).expect("tuned.toml is readable");
    let args = ScenarioArgs {
        config: Some(config.clone()),
        duration: Some(60.0),
        no_integral: false,
        controller: None,
    };
    let mut scenario = Scenario::from_toml(&text, &origin).expect("tuned.toml is valid");
    args.apply(&mut scenario).expect("overrides");
    scenario.montecarlo.duration_s = 60.0;
    let base: toml::Table = toml::from_str(&text).expect("toml");
    let starts = montecarlo::starts(&scenario, 2, 7);
    assert_eq!(
        starts.len(),
        4,
        "2 random starts and the 2 upside-down ones"
    );
    let experiment = mc_stack::Experiment {
        scenario: &scenario,
        base: &base,
        origin: &origin,
        args: &args,
        bin_dir: Some(bin_dir),
        parallel: 2,
    };
    let stop = AtomicBool::new(false);
    let report = mc_stack::run(&experiment, &starts, 7, &stop, |_, _| {})
        .expect("the stack Monte Carlo runs");
    let in_process =
        montecarlo::run_starts(&scenario, &starts, 7, 2, |_, _| {}).expect("in-process runs");
    eprintln!(
        "{}",
        serde_json::to_string_pretty(
            &serde_json::json!({"in_process": &in_process, "stack": &report})
        )
        .expect("json")
    );

    // Every start is in the report, in order, and flew.
    assert_eq!(report.starts, 4);
    assert_eq!(report.flown, 4, "{:#?}", report.stack_runs);
    assert_eq!(report.report.runs, 4);
    let listed: Vec<Start> = report.stack_runs.iter().map(|r| r.start).collect();
    assert_eq!(listed, starts);
    let outcomes: Vec<Start> = report.report.outcomes.iter().map(|o| o.start).collect();
    assert_eq!(outcomes, starts);

    // Isolation: each run's recording is exactly its own flight: every tick of its
    // duration, no more, and its first truth state is its own start.
    let mut instances: Vec<&str> = report
        .stack_runs
        .iter()
        .map(|r| r.instance.as_str())
        .collect();
    instances.sort_unstable();
    instances.dedup();
    assert_eq!(instances.len(), 4, "one instance per run");
    for r in &report.stack_runs {
        assert_eq!(r.exit_code, Some(0), "{:?}: {:?}", r.start, r.failures);
        assert_eq!(r.ticks_recorded as u64, r.expected_ticks, "{:?}", r.start);
        assert_eq!(r.expected_ticks, 30_001, "60 s at 500 Hz, tick 0 included");
        let e = r.start_state_error.expect("a first tick");
        assert!(
            e < 1e-9,
            "{:?}: first truth is {e:e} from its start",
            r.start
        );
        assert_eq!(r.lost_messages, 0, "{:?}", r.start);
        assert_eq!(r.rejected_messages, 0, "{:?}", r.start);
        assert!(
            r.replay.contains(&format!("--start {}", r.start)),
            "{}",
            r.replay
        );
        assert!(
            r.replay.starts_with("se3 montecarlo --stack --config "),
            "{}",
            r.replay
        );
    }

    // The tuned gains bring both upside-down starts back through the stack too.
    for start in [Start::UpsideDownAboutX, Start::UpsideDownAboutY] {
        let o = report
            .report
            .outcomes
            .iter()
            .find(|o| o.start == start)
            .expect("flown");
        let inp = in_process
            .outcomes
            .iter()
            .find(|o| o.start == start)
            .expect("flown");
        assert!(o.converged, "{start:?} through the stack: {o:?}");
        assert!(inp.converged, "{start:?} in-process: {inp:?}");
        // Same start, same law: the stack's excursion is the in-process one up to
        // what the sensors and the estimator change.
        let ratio = o.max_position_excursion_m / inp.max_position_excursion_m;
        assert!(
            (0.5..2.0).contains(&ratio),
            "{start:?}: stack {} m vs in-process {} m",
            o.max_position_excursion_m,
            inp.max_position_excursion_m
        );
    }
}
