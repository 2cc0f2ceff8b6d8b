//! The paper's scenario (config/mavlink.toml, 10 s) flown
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
//! - Restart (fault injection): `kill -9` of `se3-mavlink` a third
//!   into a 30 s lockstep run with `[supervisor.per_process] driver =
//!   "on_failure"`. The launcher restarts it with `--resume`, it takes the
//!   dead one's tick grid from the epoch file, `se3-hil-sim` accepts it and
//!   sends the pending step again, and the run completes. Compared with the
//!   same run uninterrupted: identical up to the killed tick (lockstep is
//!   deterministic), within 3 cm after it (at most one step flown on the
//!   driver's hover failsafe, when the pending tick's command went out
//!   before the new driver subscribed: measured 0 or 1.1 cm, one quantum of
//!   the link's latitude), the same final error to 1 mm; no
//!   tick missing or repeated in the recording (the attitude turns by
//!   `|ω| dt` between every two recorded ticks). `se3-plant` and
//!   `se3-sim-driver` are still refused a restart before anything starts.

use std::io::Read;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use iceoryx2::prelude::ipc;
use se3_core::msg::{ProcessKind, Status};
use se3_node::channel;
use se3_node::ports::Inlet;
use se3_tests::stack;
use se3_tools::run::RunOutcome;

const DURATION_S: f64 = 10.0;

/// `target/<profile>` with `se3-mavlink` and `se3-hil-sim` (built with the rest
/// of the workspace's binaries by the shared helper).
fn mavlink_binaries() -> PathBuf {
    stack::ensure_binaries()
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// config/mavlink.toml for `DURATION_S`, pointed at `port`, edited by `edit` (on `[mavlink]`).
fn scenario(tag: &str, port: u16, edit: impl FnOnce(&mut toml::Table)) -> PathBuf {
    stack::mavlink_scenario(tag, port, DURATION_S, edit, |_| {})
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
    native_for(tag, DURATION_S)
}

fn native_for(tag: &str, duration_s: f64) -> RunOutcome {
    let cfg = stack::mavlink_scenario(tag, 1, duration_s, |_| {}, |_| {});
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
        s.max_position_error_m.unwrap_or(f64::NAN),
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

const RESTART_DURATION_S: f64 = 30.0;

/// `[supervisor.per_process] driver = "on_failure"`.
fn restart_the_driver(file: &mut toml::Table) {
    let mut per_process = toml::Table::new();
    per_process.insert("driver".into(), toml::Value::String("on_failure".into()));
    let mut supervisor = toml::Table::new();
    supervisor.insert("per_process".into(), toml::Value::Table(per_process));
    file.insert("supervisor".into(), toml::Value::Table(supervisor));
}

/// The driver's heartbeat, read from outside the stack: its status carries
/// the tick of its last IMU sample.
struct DriverWatch {
    _node: iceoryx2::node::Node<ipc::Service>,
    status: Inlet<ipc::Service, Status>,
    tick: u64,
}

impl DriverWatch {
    fn open(prefix: &str, instance: &str) -> Self {
        let cfg = channel::iceoryx_config(Some(prefix)).expect("iceoryx config");
        let node =
            channel::create_node::<ipc::Service>(&cfg, instance, ProcessKind::Other).expect("node");
        let status = channel::open_channel::<ipc::Service, Status>(&node, instance)
            .expect("status")
            .inlet(256)
            .expect("inlet");
        Self {
            _node: node,
            status,
            tick: 0,
        }
    }

    /// The newest tick the driver reported.
    fn tick(&mut self) -> u64 {
        while let Ok(Some(s)) = self.status.take() {
            if s.process_kind() == Ok(ProcessKind::Driver) {
                self.tick = self.tick.max(s.header.tick);
            }
        }
        self.tick
    }
}

/// The step of the simulator's one reconnection and how long its link was down.
fn reconnection(sim_line: &str) -> (u64, f64) {
    let inside = sim_line
        .split("1 reconnections (step ")
        .nth(1)
        .and_then(|s| s.split(" s)").next())
        .unwrap_or_else(|| panic!("not one reconnection: {sim_line}"));
    let (step, after) = inside.split_once(" after ").expect("step N after S");
    (step.parse().expect("step"), after.parse().expect("seconds"))
}

#[test]
fn a_killed_mavlink_driver_is_restarted_and_the_flight_goes_on() {
    let dir = mavlink_binaries();
    let last = (RESTART_DURATION_S * 500.0).round() as u64;
    let reference = native_for("mrn", RESTART_DURATION_S);
    // The same run uninterrupted, for a tick-by-tick comparison.
    let (whole, whole_line, _) = {
        let port = free_port();
        let simulator = stack::mavlink_scenario("mrus", port, RESTART_DURATION_S, |_| {}, |_| {});
        let sim = start_sim(&dir, &simulator, port);
        let mut args = stack::run_args(&simulator, "mru");
        args.plant = Some("mavlink".into());
        let run = stack::launch(&args);
        let (line, p) = finish_sim(sim);
        (run, line, p)
    };
    assert_eq!(whole.exit_code, 0, "{:?}", whole.summary.failures);
    assert!(whole_line.contains("0 reconnections"), "{whole_line}");

    let port = free_port();
    let simulator = stack::mavlink_scenario("mrs", port, RESTART_DURATION_S, |_| {}, |_| {});
    let driver =
        stack::mavlink_scenario("mrd", port, RESTART_DURATION_S, |_| {}, restart_the_driver);
    let sim = start_sim(&dir, &simulator, port);
    let tag = "mrd";
    let (name, prefix) = (stack::unique(tag), stack::prefix_of(&stack::unique(tag)));
    let mut args = stack::run_args(&driver, tag);
    args.plant = Some("mavlink".into());
    let launcher = std::thread::spawn(move || stack::launch(&args));
    let pid = stack::wait_for(Duration::from_secs(30), || {
        stack::pid_of(&prefix, &name, ProcessKind::Driver)
    })
    .expect("the driver came up");
    // A third into the run (the driver's heartbeat says where it is).
    let mut watch = DriverWatch::open(&prefix, &name);
    let kill_after = last / 3;
    stack::wait_for(Duration::from_secs(60), || {
        (watch.tick() >= kill_after).then_some(())
    })
    .unwrap_or_else(|| panic!("the driver never reached tick {kill_after}"));
    let reported = watch.tick();
    let killed_at = Instant::now();
    stack::signal(pid, libc::SIGKILL);
    let new_pid = stack::wait_for(Duration::from_secs(10), || {
        stack::pid_of(&prefix, &name, ProcessKind::Driver).filter(|p| *p != pid)
    })
    .expect("the launcher restarted the driver");
    let respawned_in = killed_at.elapsed();
    drop(watch);
    let run = launcher.join().expect("the launcher thread");
    let (sim_line, sim_final) = finish_sim(sim);
    let (pending, down_s) = reconnection(&sim_line);
    report("native", &reference);
    report("mavlink", &whole);
    report("mavlink, driver killed", &run);
    let r = &run.summary;
    eprintln!("{sim_line}");
    eprintln!(
        "kill -9 se3-mavlink (pid {pid}) at driver tick >= {reported} (t >= {:.2} s); the simulator's pending step \
         {pending}; new driver pid {new_pid} {:.0} ms after the kill; link down {:.0} ms; failsafe entries {}, \
         rejected {}, estimator late {}, lost {}",
        reported as f64 / 500.0,
        respawned_in.as_secs_f64() * 1e3,
        down_s * 1e3,
        r.failsafe_entries,
        r.rejected_messages,
        r.processes["se3-estimator"].late,
        r.lost_messages
    );

    // The run completes; the death is reported by name and signal, once.
    assert_eq!(run.exit_code, 0, "{:?}", r.failures);
    assert!(r.failures.is_empty(), "{:?}", r.failures);
    assert_eq!(
        r.restarts,
        [format!("driver pid {pid}: killed by signal 9 (SIGKILL)")]
    );
    let d = &r.processes["driver"];
    assert_eq!(
        (d.restarts, d.pid, d.exit.as_str()),
        (1, new_pid as u32, "exit code 0")
    );
    assert!(!d.unexpected);
    // Mid-run, and answered once per step across the two drivers.
    assert!(
        (kill_after..last).contains(&pending),
        "pending step {pending} (killed after tick {kill_after})"
    );
    assert!(
        sim_line.contains(&format!("{} answers (0 stray), 0 frames lost", last + 1)),
        "{sim_line}"
    );
    // The recording: every tick once (no gap, nothing repeated).
    assert_eq!(r.base.ticks, last + 1);
    assert_eq!(r.ticks_missing, 0);
    assert_eq!(run.records.len() as u64, last + 1);
    for (k, rec) in run.records.iter().enumerate() {
        assert!(
            (rec.t - k as f64 * 0.002).abs() < 1e-9,
            "record {k} at t = {}",
            rec.t
        );
    }
    // A repeated tick would not turn the attitude, a skipped one twice as far:
    // between two recorded ticks it turns by |ω| dt (f32 quaternions: ±1e-6 rad).
    let mut worst: f64 = 0.0;
    for (k, w) in run.records.windows(2).enumerate() {
        let (a, b) = (&w[0].state, &w[1].state);
        let turned = se3_core::so3::angle(&(a.r.transpose() * b.r));
        let expected = 0.5 * (a.omega.norm() + b.omega.norm()) * 0.002;
        let off = (turned - expected).abs();
        worst = worst.max(off);
        assert!(
            off < 0.1 * expected + 2e-5,
            "ticks {k}, {}: turned {turned:.3e} rad, |ω| dt = {expected:.3e}",
            k + 1
        );
    }
    eprintln!("largest difference between the attitude step and |ω| dt: {worst:.2e} rad");
    // Ticks continue where they stopped: identical to the uninterrupted run up
    // to the pending step, then within 1 cm (one step of hover failsafe at most).
    let (before, after) = run.records.iter().zip(&whole.records).enumerate().fold(
        (0.0f64, 0.0f64),
        |(b, a), (k, (x, y))| {
            let gap = (x.state.rho - y.state.rho).norm();
            if (k as u64) < pending {
                (b.max(gap), a)
            } else {
                (b, a.max(gap))
            }
        },
    );
    eprintln!(
        "gap to the uninterrupted MAVLink run: {before:.2e} m before the pending step, {after:.2e} m after"
    );
    assert_eq!(before, 0.0, "lockstep is deterministic up to the kill");
    // The link quantises positions to 1e-7 deg (1.1 cm north): the one
    // failsafe step moves the recorded truth by a quantum or two at most.
    assert!(after < 0.03, "{after} m from the uninterrupted run");
    let (m, w, n) = (&r.base, &whole.summary.base, &reference.summary.base);
    assert!(
        (m.final_position_error_m - w.final_position_error_m).abs() < 1e-3,
        "final error {} vs {} uninterrupted",
        m.final_position_error_m,
        w.final_position_error_m
    );
    assert!(
        (m.final_position_error_m - n.final_position_error_m).abs() < 0.05,
        "final error {} vs {} native",
        m.final_position_error_m,
        n.final_position_error_m
    );
    let last_rho = run.records.last().expect("records").state.rho;
    assert!((last_rho - nalgebra::Vector3::from(sim_final)).norm() < 0.015);
    // What the new driver repeated was dropped downstream and counted: at most
    // the pending tick's IMU sample (late) and fix (a duplicate); at most one
    // step on the failsafe (its command was missed); nothing lost.
    assert_eq!(r.lost_messages, 0);
    assert!(r.rejected_messages <= 1, "{}", r.rejected_messages);
    assert!(r.processes["se3-estimator"].late <= 1);
    assert!(r.failsafe_entries <= 1, "{}", r.failsafe_entries);
    // Nothing left behind: shared memory, the epoch file.
    let left = stack::iceoryx_files(&stack::prefix_of(&stack::unique(tag)));
    assert!(left.is_empty(), "stale iceoryx2 files: {left:?}");
    let epoch_files: Vec<_> = std::fs::read_dir(std::env::temp_dir())
        .expect("temp dir")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|f| {
            f.starts_with(&format!("se3-run-{}-", stack::unique(tag)))
                && f.ends_with(".driver-epoch")
        })
        .collect();
    assert!(epoch_files.is_empty(), "{epoch_files:?}");
}

#[test]
fn a_vehicle_whose_state_dies_with_it_is_refused_a_restart() {
    let stop = AtomicBool::new(false);
    let refused = |tag: &str, plant: String, edit: fn(&mut toml::Table)| {
        let cfg = stack::mavlink_scenario(tag, 1, 1.0, |_| {}, edit);
        let mut args = stack::run_args(&cfg, tag);
        args.plant = Some(plant);
        match se3_tools::run::launch(&args, &stop) {
            Ok(o) => panic!("{tag}: started (exit {}) instead of refusing", o.exit_code),
            Err(e) => format!("{e:#}"),
        }
    };
    let e = refused("rfp", "sim".into(), |t| {
        restart_the_driver(t);
        let sup = t["supervisor"].as_table_mut().expect("[supervisor]");
        sup["per_process"] = toml::Value::Table(toml::Table::from_iter([(
            "plant".to_string(),
            toml::Value::String("on_failure".into()),
        )]));
    });
    eprintln!("{e}");
    assert!(
        e.contains("supervisor.per_process.plant: se3-plant is never restarted"),
        "{e}"
    );
    let sim_driver = stack::ensure_binaries().join("se3-sim-driver");
    let e = refused("rfs", sim_driver.display().to_string(), |t| {
        restart_the_driver(t);
        t["supervisor"]
            .as_table_mut()
            .expect("[supervisor]")
            .insert("driver_resumable".into(), toml::Value::Boolean(true));
    });
    eprintln!("{e}");
    assert!(e.contains("se3-sim-driver is never restarted"), "{e}");
    // Nothing was started: no shared memory.
    for tag in ["rfp", "rfs"] {
        let left = stack::iceoryx_files(&stack::prefix_of(&stack::unique(tag)));
        assert!(left.is_empty(), "{tag}: {left:?}");
    }
}
