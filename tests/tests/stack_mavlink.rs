//! Issue 5, part 2: the paper's scenario (config/mavlink.toml, 10 s) flown
//! through the MAVLink HIL link — `se3 run --plant mavlink --lockstep`
//! (estimator, controller, `se3-mavlink`) against `se3-hil-sim` (the plant
//! behind the PX4 simulator interface on a free TCP port) — compared with the
//! native `se3 run --plant sim --lockstep` of the same file.
//!
//! What can differ and why the bounds:
//! - The link quantises: positions to 1e-7 deg (≈ 1.1 cm north, 0.75 cm
//!   east) and 1 mm, velocities to 1 cm/s, everything to f32. The filter
//!   fuses the quantised fixes (its position error RMS ≈ 4 mm here against
//!   ≈ 0.1 mm with the native ideal sensors), and the recorded truth is the
//!   quantised state message. Measured: final position error 0.0178 m
//!   (MAVLink) vs 0.0188 m (native), RMS over the run 1.562 vs 1.558 m, the
//!   two trajectories at most 0.020 m apart. Bounds: final error within
//!   2 cm + 150 % of the native one, RMS within 5 %, trajectories within 5 cm;
//!   the recorded final truth within 1.5 cm of the simulator's own state.
//! - A wrong motor order (rotors 1 and 2 swapped: roll and pitch reversed)
//!   or mirrored spin directions in the DRIVER's table only must not track:
//!   measured final errors of 100–800 m; bound: > 1 m (native: 2 cm).

use std::io::Read;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;

use se3_tests::stack;
use se3_tools::run::RunOutcome;

const DURATION_S: f64 = 10.0;

/// Builds `se3-mavlink` and `se3-hil-sim` once (the shared helper builds the other binaries).
fn mavlink_binaries() -> PathBuf {
    static BUILT: OnceLock<Result<(), String>> = OnceLock::new();
    let dir = stack::ensure_binaries();
    let result = BUILT.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
        let mut cmd = Command::new(cargo);
        cmd.current_dir(stack::workspace_dir()).args([
            "build",
            "--quiet",
            "--bins",
            "-p",
            "se3-mavlink",
        ]);
        if dir.file_name().is_some_and(|n| n == "release") {
            cmd.arg("--release");
        }
        match cmd.status() {
            Ok(s) if s.success() => Ok(()),
            Ok(s) => Err(format!("cargo build -p se3-mavlink failed: {s}")),
            Err(e) => Err(format!("cannot run cargo: {e}")),
        }
    });
    for bin in ["se3-mavlink", "se3-hil-sim"] {
        assert!(
            dir.join(bin).is_file(),
            "{bin} missing in {} ({result:?})",
            dir.display()
        );
    }
    dir
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// config/mavlink.toml for `DURATION_S`, pointed at `port`, edited by `edit` (on `[mavlink]`).
fn scenario(tag: &str, port: u16, edit: impl FnOnce(&mut toml::Table)) -> PathBuf {
    let text = std::fs::read_to_string(stack::config("mavlink.toml")).expect("config/mavlink.toml");
    let mut table: toml::Table = toml::from_str(&text).expect("toml");
    let sim = table
        .get_mut("sim")
        .and_then(toml::Value::as_table_mut)
        .expect("[sim]");
    sim.insert("duration_s".into(), toml::Value::Float(DURATION_S));
    let mav = table
        .get_mut("mavlink")
        .and_then(toml::Value::as_table_mut)
        .expect("[mavlink]");
    mav.insert(
        "transport".into(),
        toml::Value::String(format!("tcpout:127.0.0.1:{port}")),
    );
    edit(mav);
    stack::write_config(tag, &toml::to_string(&table).expect("serialise"))
}

fn start_sim(dir: &Path, config: &Path, port: u16) -> Child {
    Command::new(dir.join("se3-hil-sim"))
        .arg("--config")
        .arg(config)
        .arg("--listen")
        .arg(format!("127.0.0.1:{port}"))
        .args(["--connect-timeout-s", "60", "--step-timeout-s", "20"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start se3-hil-sim")
}

/// The simulator's summary line and its final position (the plant's own state).
fn finish_sim(mut sim: Child) -> (String, [f64; 3]) {
    let status = sim.wait().expect("se3-hil-sim exits");
    let mut out = String::new();
    if let Some(mut s) = sim.stdout.take() {
        s.read_to_string(&mut out).expect("read the summary");
    }
    assert!(status.success(), "se3-hil-sim failed ({status}): {out}");
    let line = out.lines().last().unwrap_or_default().to_string();
    let inside = line
        .split("final position [")
        .nth(1)
        .and_then(|s| s.split(']').next())
        .unwrap_or_else(|| panic!("no final position in {line:?}"));
    let p: Vec<f64> = inside
        .split(',')
        .map(|x| x.trim().parse().expect("number"))
        .collect();
    (line, [p[0], p[1], p[2]])
}

/// `se3 run --plant mavlink --lockstep` with `driver` against `se3-hil-sim` with `simulator`.
fn fly_mavlink(
    tag: &str,
    edit_driver: impl FnOnce(&mut toml::Table),
) -> (RunOutcome, String, [f64; 3]) {
    let dir = mavlink_binaries();
    let port = free_port();
    let simulator = scenario(&format!("{tag}s"), port, |_| {});
    let driver = scenario(&format!("{tag}d"), port, edit_driver);
    let sim = start_sim(&dir, &simulator, port);
    let mut args = stack::run_args(&driver, tag);
    args.plant = Some("mavlink".into());
    let run = stack::launch(&args);
    let (line, p) = finish_sim(sim);
    (run, line, p)
}

fn native(tag: &str) -> RunOutcome {
    let cfg = scenario(tag, 1, |_| {});
    let mut args = stack::run_args(&cfg, tag);
    args.plant = Some("sim".into());
    stack::launch(&args)
}

fn report(name: &str, r: &RunOutcome) {
    let s = &r.summary.base;
    eprintln!(
        "{name}: final position error {:.4} m, RMS {:.4} m, max {:.4} m, estimator RMS {:.4} m, {:.1}x real time",
        s.final_position_error_m,
        s.position_rms_last10s_m,
        s.max_position_error_m,
        r.summary.estimator_position_rms_m,
        r.summary.realtime_factor
    );
}

#[test]
fn the_paper_scenario_through_the_mavlink_link_tracks_like_the_native_run() {
    let reference = native("mvn");
    let (mav, sim_line, sim_final) = fly_mavlink("mvm", |_| {});
    report("native", &reference);
    report("mavlink", &mav);
    eprintln!("{sim_line}");
    for (name, r) in [("native", &reference), ("mavlink", &mav)] {
        assert_eq!(r.exit_code, 0, "{name}: {:?}", r.summary.failures);
        assert_eq!(r.summary.base.ticks, 5001, "{name}");
        assert_eq!(r.summary.ticks_missing, 0, "{name}");
        assert_eq!(
            (r.summary.lost_messages, r.summary.rejected_messages),
            (0, 0),
            "{name}"
        );
        assert_eq!(r.summary.failsafe_entries, 0, "{name}");
    }
    assert!(
        sim_line.contains("5001 answers (0 stray), 0 frames lost"),
        "one answer per sensor message: {sim_line}"
    );
    let (n, m) = (&reference.summary.base, &mav.summary.base);
    assert!(
        m.final_position_error_m <= 0.02 + 1.5 * n.final_position_error_m,
        "final error {} vs native {}",
        m.final_position_error_m,
        n.final_position_error_m
    );
    let ratio = m.position_rms_last10s_m / n.position_rms_last10s_m;
    assert!((0.95..1.05).contains(&ratio), "RMS ratio {ratio}");
    // The trajectories, tick by tick (a frame, unit or order slip shows here first).
    let gap = reference
        .records
        .iter()
        .zip(&mav.records)
        .map(|(a, b)| (a.state.rho - b.state.rho).norm())
        .fold(0.0, f64::max);
    eprintln!("largest gap between the native and the MAVLink trajectory: {gap:.4} m");
    assert!(gap < 0.05, "trajectories {gap} m apart");
    // The recorded truth (through HIL_STATE_QUATERNION and the driver) is the plant's state.
    let last = mav.records.last().expect("records").state.rho;
    let d = (last - nalgebra::Vector3::from(sim_final)).norm();
    assert!(
        d < 0.015,
        "recorded {last:?} vs the simulator's {sim_final:?}"
    );
}

#[test]
fn a_wrong_motor_order_or_spin_in_the_driver_does_not_track() {
    let (order, _, _) = fly_mavlink("mvo", |m| {
        m.insert(
            "motor_order".into(),
            toml::Value::try_from([2, 1, 3, 4]).expect("array"),
        );
    });
    let (spin, _, _) = fly_mavlink("mvs", |m| {
        m.insert(
            "spin".into(),
            toml::Value::try_from(["cw", "cw", "ccw", "ccw"]).expect("array"),
        );
    });
    for (name, r) in [
        ("motor_order [2, 1, 3, 4]", &order),
        ("mirrored spin", &spin),
    ] {
        report(name, r);
        let e = r.summary.base.final_position_error_m;
        // The native run ends within 2 cm.
        assert!(e > 1.0, "{name}: final position error only {e} m");
    }
}
