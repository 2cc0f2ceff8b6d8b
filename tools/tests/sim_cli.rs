//! The `se3 sim` command line as a user sees it. (Also makes `cargo test`
//! build the `se3` binary, which the cross-process tests launch.)

use std::process::Command;

fn se3() -> Command {
    Command::new(env!("CARGO_BIN_EXE_se3"))
}

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("se3-cli-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir.join(name)
}

#[test]
fn sim_json_has_the_documented_keys_and_the_papers_figures() {
    let out = se3().args(["sim", "--json"]).output().expect("runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    for key in [
        "final_epsilon",
        "final_position_error_m",
        "altitude_offset_m",
        "position_rms_last10s_m",
        "min_thrust_n",
        "max_thrust_n",
        "max_torque_nm",
        "settle_time_s",
        "wall_time_s",
    ] {
        assert!(v.get(key).is_some(), "missing key {key} in {v}");
    }
    let err = v["final_position_error_m"].as_f64().expect("number");
    assert!((err - 0.029).abs() < 0.005, "{err}");
}

#[test]
fn sim_writes_the_documented_csv_columns() {
    let path = tmp("run.csv");
    let out = se3()
        .args(["sim", "--duration", "2", "--csv"])
        .arg(&path)
        .output()
        .expect("runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&path).expect("csv written");
    let mut lines = text.lines();
    let header = lines.next().expect("header");
    assert!(
        header.starts_with("t,x,y,z,xr,yr,zr,f,tau_x,tau_y,tau_z,eps,att_err_rad,att_ref_err_rad"),
        "{header}"
    );
    let rows: Vec<_> = lines.collect();
    assert_eq!(rows.len(), 1001, "2 s at 500 Hz, both ends");
    let first: Vec<f64> = rows[0]
        .split(',')
        .map(|x| x.parse().expect("number"))
        .collect();
    assert_eq!(first.len(), header.split(',').count());
    assert_eq!(
        &first[1..4],
        &[-1.0, 0.7, 4.0],
        "the paper's initial position"
    );
}

#[test]
fn no_integral_and_lee_switches_change_the_run() {
    let final_err = |args: &[&str]| {
        let out = se3()
            .args(["sim", "--json"])
            .args(args)
            .output()
            .expect("runs");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
        v["altitude_offset_m"].as_f64().expect("number")
    };
    let with = final_err(&[]);
    let without = final_err(&["--no-integral"]);
    let lee = final_err(&["--controller", "lee"]);
    assert!(
        with.abs() < 0.02 && (without - 0.19).abs() < 0.02,
        "{with} {without}"
    );
    assert!(
        (lee - with).abs() > 0.05,
        "Lee has no integral action: {lee}"
    );
}

#[test]
fn a_bad_config_is_refused_with_the_field_named_and_exit_code_2() {
    let path = tmp("bad.toml");
    for (text, needle) in [
        ("[vehicle]\nmass_kg = -1\n", "vehicle.mass_kg"),
        (
            "[vehicle]\ninertia_kg_m2 = [0.0022, -0.0025, 0.0045]\n",
            "vehicle.inertia_kg_m2",
        ),
        (
            "[controller.lefeber]\nk = [1.0, 1.0, 1.1]\n",
            "controller.lefeber.k",
        ),
        ("[controller]\nmas_kg = 0.5\n", "mas_kg"),
        ("[sim\n", "TOML"),
    ] {
        std::fs::write(&path, text).expect("write");
        let out = se3()
            .args(["sim", "--config"])
            .arg(&path)
            .output()
            .expect("runs");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{text:?}: {stderr}");
        assert!(
            stderr.contains(needle) || stderr.to_lowercase().contains(&needle.to_lowercase()),
            "{text:?}: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
    let out = se3()
        .args(["sim", "--config", "/nonexistent/x.toml"])
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/x.toml"));
}

#[test]
fn plots_are_written() {
    let dir = tmp("plots");
    let out = se3()
        .args(["sim", "--duration", "8", "--plots"])
        .arg(&dir)
        .output()
        .expect("runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in [
        "fig1_position_error.png",
        "fig1b_position_error_steady.png",
        "fig2_attitude_error.png",
        "path_3d.png",
    ] {
        let meta = std::fs::metadata(dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(meta.len() > 10_000, "{f} is only {} bytes", meta.len());
    }
}

#[test]
fn montecarlo_reports_json_with_replayable_starts() {
    let out = se3()
        .args([
            "montecarlo",
            "--runs",
            "2",
            "--seed",
            "5",
            "--duration",
            "4",
            "--json",
        ])
        .output()
        .expect("runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    for key in [
        "fraction_converged",
        "worst_convergence_time_s",
        "min_thrust_n",
        "max_position_excursion_m",
        "non_converged",
        "non_converged_seeds",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    assert_eq!(v["runs"], 4);
    assert_eq!(v["outcomes"][1]["start"]["random"]["seed"], 6);
}

#[test]
fn the_waypoints_scenario_tracks_its_minimum_snap_reference() {
    let config = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/waypoints.toml");
    let out = se3()
        .args(["sim", "--json", "--config"])
        .arg(&config)
        .output()
        .expect("runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    let num = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("{k} in {v}"));
    // Measured: 0.165 m worst (the 5 % mass error's transient from hover), 0.004 m at the
    // end, 0.012 m RMS over the last 10 s, the thrust well away from zero.
    assert!(num("max_position_error_m") < 0.25, "{v}");
    assert!(num("final_position_error_m") < 0.01, "{v}");
    assert!(num("position_rms_last10s_m") < 0.03, "{v}");
    assert!(num("min_thrust_n") > 3.0, "{v}");
    assert_eq!(v["thrust_floor_ticks"].as_u64(), Some(0), "{v}");
}
