//! In lockstep the four processes share one CPU and hand it on by yielding
//! while they poll their inputs. Taking their turns in the pipeline's order
//! (plant, sensors, estimator, controller) costs one context switch per stage
//! and tick; any other order costs at least twice that. The stages find the
//! pipeline's order by themselves (`Inlet::wait_lockstep`).

use se3_tests::stack;

#[test]
fn a_lockstep_stack_takes_its_turns_in_the_pipelines_order() {
    let mut args = stack::run_args(&stack::config("stack.toml"), "turns");
    args.scenario.duration = Some(10.0);
    let run = stack::launch(&args);
    assert_eq!(run.exit_code, 0, "{:?}", run.summary.failures);
    assert!(
        run.summary.pinned_cpu.is_some(),
        "a lockstep stack runs on one CPU"
    );
    let per_tick: Vec<(String, f64)> = run
        .summary
        .processes
        .iter()
        .map(|(name, p)| {
            let n = p
                .context_switches_per_tick
                .unwrap_or_else(|| panic!("{name}: no context switches read"));
            (name.clone(), n)
        })
        .collect();
    let total: f64 = per_tick.iter().map(|(_, n)| n).sum();
    // In order: 4 a tick (a few more while the order settles, and for other
    // processes of a busy machine). Out of order: 8 or 12.
    assert!(
        total < 6.0,
        "{total:.2} context switches a tick: {per_tick:?}"
    );
    for (name, n) in &per_tick {
        assert!(
            *n > 0.5,
            "{name}: {n:.2} switches a tick; it yields once a tick"
        );
    }
}
