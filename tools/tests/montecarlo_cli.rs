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

#[test]
fn bad_stack_options_and_starts_are_refused_with_exit_2() {
    for (args, says) in [
        (
            &["--stack", "--parallel", "0"][..],
            "--threads/--parallel must be",
        ),
        (
            &["--stack", "--parallel", "65"][..],
            "--threads/--parallel must be in 1..=64",
        ),
        (
            &["--threads", "0"][..],
            "--threads/--parallel must be at least 1",
        ),
        (&["--start", "seed:x"][..], "a start is seed:N"),
        (&["--start", "sideways"][..], "a start is seed:N"),
        (
            &["--start", "seed:3", "--runs", "5"][..],
            "cannot be used with",
        ),
        (
            &[
                "--stack",
                "--start",
                "seed:1",
                "--config",
                "/nonexistent/se3.toml",
            ][..],
            "/nonexistent/se3.toml",
        ),
    ] {
        let out = montecarlo(args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(says), "{args:?}: {stderr}");
    }
}

#[test]
fn one_start_flies_alone_in_process() {
    let out = montecarlo(&["--start", "upside-down-y", "--duration", "2", "--json"]);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(report["runs"], 1);
    assert_eq!(report["outcomes"][0]["start"], "upside_down_about_y");
}

#[test]
fn the_help_gives_the_monte_carlo_run_duration_default() {
    let out = montecarlo(&["--help"]);
    let help = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success());
    assert!(
        help.contains("default: montecarlo.duration_s, 80"),
        "{help}"
    );
}
