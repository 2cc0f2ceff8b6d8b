//! Two lockstep runs of the noisy stack with the same seed
//! write byte-identical CSVs; another seed writes a different one.

use se3_tests::stack;

fn csv_of(tag: &str, seed: u64) -> Vec<u8> {
    let mut args = stack::run_args(&stack::config("stack.toml"), tag);
    args.seed = Some(seed);
    args.scenario.duration = Some(10.0);
    let run = stack::launch(&args);
    assert_eq!(run.exit_code, 0, "{:?}", run.summary.failures);
    assert_eq!(run.summary.ticks_missing, 0);
    let path = std::env::temp_dir().join(format!("{}.csv", stack::unique(tag)));
    run.write_csv(&path).expect("write csv");
    let bytes = std::fs::read(&path).expect("read csv");
    let _ = std::fs::remove_file(&path);
    bytes
}

#[test]
fn same_seed_gives_identical_recordings_and_another_seed_does_not() {
    let a = csv_of("d1", 1);
    let b = csv_of("d2", 1);
    let c = csv_of("d3", 2);
    assert!(
        a.len() > 1000 && a.iter().filter(|&&x| x == b'\n').count() == 5002,
        "one header and 5001 ticks"
    );
    assert!(a == b, "same seed, different recordings");
    assert!(a != c, "different seeds, identical recordings");
    // The noise is what differs: the truth columns of tick 0 are the same.
    let first_row = |v: &[u8]| {
        String::from_utf8_lossy(v)
            .lines()
            .nth(1)
            .map(str::to_string)
    };
    assert_eq!(
        first_row(&a).map(|l| l.split(',').take(4).collect::<Vec<_>>().join(",")),
        first_row(&c).map(|l| l.split(',').take(4).collect::<Vec<_>>().join(","))
    );
}
