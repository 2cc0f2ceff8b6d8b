//! Recordings read back by third-party clients: the Python `mcap` reader with
//! its protobuf decoder, and a Foxglove WebSocket client (the `websockets`
//! package, subprotocol `foxglove.sdk.v1`) on the live view. Both come from
//! the virtual environment `.ci/run` installs (`target/py-venv`, pinned in
//! `tests/python/requirements.txt`). Also: a lockstep recording replays bit for
//! bit, and a recording whose queue overflows counts its drops while the
//! stack flies on.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Duration;

use se3_tests::python::{python, run_python, script};
use se3_tests::{monitor, stack};
use se3_tools::replay::{self, ReplayArgs};
use se3_tools::run::RunOutcome;

struct Recorded {
    mcap: PathBuf,
    csv: PathBuf,
    outcome: RunOutcome,
}

/// One lockstep run of 2 s of `config/stack.toml`, recorded, shared by the tests.
fn lockstep_recording() -> &'static Recorded {
    static REC: OnceLock<Recorded> = OnceLock::new();
    REC.get_or_init(|| {
        let mut args = stack::run_args(&stack::config("stack.toml"), "rec");
        args.scenario.duration = Some(2.0);
        let dir = std::env::temp_dir();
        let mcap = dir.join(format!("{}.mcap", stack::unique("rec")));
        let csv = dir.join(format!("{}.csv", stack::unique("rec")));
        args.record.record = Some(mcap.clone());
        args.csv = Some(csv.clone());
        let outcome = stack::launch(&args);
        outcome.write_csv(&csv).expect("write the CSV");
        assert_eq!(outcome.exit_code, 0, "{:?}", outcome.summary.failures);
        Recorded { mcap, csv, outcome }
    })
}

/// CSV rows by tick: column name → value.
fn csv_by_tick(path: &PathBuf, dt: f64) -> BTreeMap<u64, BTreeMap<String, f64>> {
    let text = std::fs::read_to_string(path).expect("read the CSV");
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .expect("a header")
        .split(',')
        .map(str::to_string)
        .collect();
    lines
        .map(|l| {
            let row: BTreeMap<String, f64> = header
                .iter()
                .cloned()
                .zip(l.split(',').map(|v| v.parse::<f64>().expect("a number")))
                .collect();
            ((row["t"] / dt).round() as u64, row)
        })
        .collect()
}

#[test]
fn a_recording_reads_back_in_a_third_party_reader_with_one_message_per_tick_and_the_csv_s_values() {
    let Some(py) = python() else { return };
    let rec = lockstep_recording();
    let out = run_python(
        &py,
        &[
            script("read_mcap.py").to_str().expect("utf-8 path"),
            rec.mcap.to_str().expect("utf-8 path"),
        ],
    );
    let ticks = 1001; // 2 s at 500 Hz, ticks 0..=1000
    let count = |topic: &str| out["channels"][topic]["count"].as_u64().unwrap_or(0);
    for topic in ["/se3/truth", "/se3/imu", "/se3/estimate", "/se3/command"] {
        assert_eq!(count(topic), ticks, "{topic}: {}", out["channels"]);
        assert_eq!(out["channels"][topic]["encoding"], "protobuf");
    }
    // Position fixes at 100 Hz, the first one released 0.1 s in.
    let poses = count("/se3/pose");
    assert!((185..=201).contains(&poses), "pose: {poses}");
    assert!(count("/se3/status") > 0);
    assert!(count("/se3/tracking") >= ticks - 1, "{}", out["channels"]);
    assert_eq!(out["channels"]["/tf"]["schema"], "foxglove.FrameTransforms");
    assert_eq!(
        out["channels"]["/se3/viz/scene"]["schema"],
        "foxglove.SceneUpdate"
    );
    assert_eq!(
        out["channels"]["/se3/viz/pose_truth"]["schema"],
        "foxglove.PoseInFrame"
    );
    assert!(out["log_times_ok"].as_bool().expect("a bool"));
    for frame in ["world->ned", "ned->body", "ned->body_estimate"] {
        assert!(
            out["tf_children"]
                .as_array()
                .expect("a list")
                .iter()
                .any(|f| f == frame),
            "{frame}: {}",
            out["tf_children"]
        );
    }
    for entity in ["reference_path", "vehicle", "vehicle_estimate"] {
        assert!(
            out["scene_entities"]
                .as_array()
                .expect("a list")
                .iter()
                .any(|e| e == entity),
            "{entity}: {}",
            out["scene_entities"]
        );
    }
    let meta = &out["metadata"]["se3.run"];
    assert_eq!(
        meta["contract_version"],
        se3_core::msg::CONTRACT_VERSION.to_string()
    );
    assert!(
        meta["program_version"]
            .as_str()
            .expect("a string")
            .starts_with("se3 ")
    );
    assert!(!meta["machine"].as_str().expect("a string").is_empty());
    assert_eq!(meta["clock"], "lockstep");
    let scenario: toml::Table =
        toml::from_str(meta["scenario"].as_str().expect("a string")).expect("TOML");
    // The resolved scenario: the file's own tables plus the launcher's [run].
    assert!(scenario.contains_key("run"), "{scenario:?}");
    assert_eq!(out["metadata"]["se3.recorder"]["truth.dropped"], "0");

    // The decoded fields are the CSV's, exactly (both round-trip every f64).
    let csv = csv_by_tick(&rec.csv, 0.002);
    assert_eq!(csv.len() as u64, ticks);
    let truth = out["truth"].as_array().expect("a list");
    let command = out["command"].as_array().expect("a list");
    assert_eq!(truth.len() as u64, ticks);
    let f = |v: &serde_json::Value, i: usize| v[i].as_f64().expect("a number");
    for (t, c) in truth.iter().zip(command) {
        let k = t[0].as_u64().expect("a tick");
        assert_eq!(c[0].as_u64(), Some(k));
        let row = &csv[&k];
        assert_eq!(
            (f(t, 1), f(t, 2), f(t, 3)),
            (row["x"], row["y"], row["z"]),
            "tick {k}"
        );
        assert_eq!(
            (f(c, 1), f(c, 2), f(c, 3), f(c, 4)),
            (row["f"], row["tau_x"], row["tau_y"], row["tau_z"]),
            "tick {k}"
        );
    }
    let estimate = out["estimate"].as_array().expect("a list");
    for e in estimate {
        let k = e[0].as_u64().expect("a tick");
        let row = &csv[&k];
        assert_eq!(
            (f(e, 1), f(e, 2), f(e, 3)),
            (row["est_x"], row["est_y"], row["est_z"])
        );
    }
}

#[test]
fn a_lockstep_recording_replays_bit_for_bit_through_the_estimator_and_controller() {
    let rec = lockstep_recording();
    let decoded = replay::read_recording(&rec.mcap).expect("read the recording");
    assert_eq!(decoded.imu.len(), 1001);
    let args = ReplayArgs {
        file: rec.mcap.clone(),
        config: None,
        controller: None,
        no_integral: false,
        json: true,
    };
    let report = replay::replay(&args, &decoded).expect("replay");
    assert_eq!(report.commands.compared, 1001, "{report:?}");
    assert!(report.commands_bit_exact, "{report:?}");
    assert_eq!(report.estimates.identical, 1001, "{report:?}");
    assert_eq!(report.max_thrust_diff_n, 0.0);
    // The same recording through another law: the comparison sees it.
    let lee = replay::replay(
        &ReplayArgs {
            controller: Some(se3_tools::cli::ControllerChoice::Lee),
            ..args
        },
        &decoded,
    )
    .expect("replay with lee");
    assert_eq!(lee.controller, "lee");
    assert!(!lee.commands_bit_exact);
    assert!(lee.max_thrust_diff_n > 1e-3, "{lee:?}");
    // The estimates do not depend on the law (the controller is downstream).
    assert_eq!(lee.estimates.identical, 1001);
    assert_eq!(rec.outcome.summary.ticks_missing, 0);
}

#[test]
fn a_recording_that_hits_its_queue_limit_counts_its_drops_instead_of_stalling_the_stack() {
    let _one = stack::exclusive();
    let mut args = stack::run_args(&stack::config("stack.toml"), "recdrop");
    args.lockstep = false;
    args.scenario.duration = Some(2.0);
    let mcap = std::env::temp_dir().join(format!("{}.mcap", stack::unique("recdrop")));
    args.record.record = Some(mcap.clone());
    // A queue of one message: the launcher hands over a burst every 50 ms.
    args.record.record_queue = 1;
    let outcome = stack::launch(&args);
    assert_eq!(outcome.exit_code, 0, "{:?}", outcome.summary.failures);
    let s = &outcome.summary;
    assert_eq!(s.ticks_missing, 0, "the stack lost ticks");
    assert_eq!(s.failsafe_entries, 0, "the plant went into its failsafe");
    let r = s.recording.as_ref().expect("a recording report");
    assert!(r.dropped > 0, "{r:?}");
    for (topic, t) in &r.topics {
        assert_eq!(t.offered, t.written + t.dropped, "{topic}: {t:?}");
    }
    assert_eq!(r.topics["truth"].offered, 1001);
    // What was written is in the file, and nothing more.
    let decoded = replay::read_recording(&mcap).expect("read the recording");
    assert_eq!(decoded.truth.len() as u64, r.topics["truth"].written);
    assert_eq!(decoded.imu.len() as u64, r.topics["imu"].written);
    assert_eq!(
        decoded.metadata["se3.recorder"]["truth.dropped"],
        r.topics["truth"].dropped.to_string()
    );
}

#[test]
fn the_live_view_serves_the_stack_s_channels_to_a_foxglove_websocket_client() {
    let Some(py) = python() else { return };
    let _one = stack::exclusive();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let mut args = stack::run_args(&stack::config("stack.toml"), "recws");
    args.lockstep = false;
    args.scenario.duration = Some(5.0);
    args.record.foxglove = Some(format!("127.0.0.1:{port}"));
    let runner = std::thread::spawn(move || stack::launch(&args));
    // Wait for the server, then listen for 2 s while the stack flies.
    let up = stack::wait_for(Duration::from_secs(20), || {
        std::net::TcpStream::connect(("127.0.0.1", port)).ok()
    });
    assert!(up.is_some(), "the live view never listened on port {port}");
    assert!(
        monitor::wait_for_vehicle_tick("recws", 250, Duration::from_secs(20)),
        "the stack never flew"
    );
    let out = run_python(
        &py,
        &[
            script("ws_client.py").to_str().expect("utf-8 path"),
            &format!("ws://127.0.0.1:{port}"),
            "2.0",
        ],
    );
    let outcome = runner.join().expect("the stack thread");
    assert_eq!(outcome.exit_code, 0, "{:?}", outcome.summary.failures);
    assert_eq!(out["subprotocol"], "foxglove.sdk.v1");
    assert_eq!(out["server"], "se3");
    for (topic, schema) in [
        ("/se3/truth", "vehicletruth.VehicleTruth"),
        ("/se3/command", "actuatorcommand.ActuatorCommand"),
        ("/se3/tracking", "tracking.Tracking"),
        ("/tf", "foxglove.FrameTransforms"),
        ("/se3/viz/scene", "foxglove.SceneUpdate"),
    ] {
        assert_eq!(out["advertised"][topic], schema, "{}", out["advertised"]);
    }
    // 2 s of a 500 Hz topic; generous for a loaded machine.
    let truth = out["received"]["/se3/truth"].as_u64().unwrap_or(0);
    assert!(truth > 200, "{}", out["received"]);
    assert!(
        out["received"]["/tf"].as_u64().unwrap_or(0) > 20,
        "{}",
        out["received"]
    );
    let r = outcome.summary.recording.expect("a report");
    assert_eq!(r.foxglove_port, Some(port));
}
