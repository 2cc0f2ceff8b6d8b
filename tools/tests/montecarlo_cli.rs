//! `se3 montecarlo` refuses run counts it cannot hold, before any work.

use std::process::Command;

fn montecarlo(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_se3"))
        .arg("montecarlo")
        .args(args)
        .output()
        .expect("runs")
}

#[test]
fn a_run_count_too_large_to_hold_is_refused_with_exit_2() {
    // usize::MAX used to panic (capacity overflow, exit 101); 2^32 runs of
    // 0.01 s used to abort on a 68 GB allocation.
    for args in [
        &["--runs", "18446744073709551615"][..],
        &["--runs", "4294967296", "--duration", "0.01"][..],
        &["--runs", "0"][..],
    ] {
        let out = montecarlo(args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(
            stderr.contains("--runs must be in 1..=100000"),
            "{args:?}: {stderr}"
        );
    }
}
