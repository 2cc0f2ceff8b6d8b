//! `se3 topics`, `se3 echo` and `se3 hz` against a running realtime stack
//! (the `se3` binary, as a user runs it).

use std::process::Command;

use se3_tests::{monitor, stack};

fn se3(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(stack::ensure_binaries().join("se3"))
        .args(args)
        .stdin(std::process::Stdio::null())
        .output()
        .expect("run se3");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn topics_echo_and_hz_decode_and_time_a_running_stack() {
    let _one = stack::exclusive();
    let tag = "topictools";
    let name = stack::unique(tag);
    let prefix = stack::prefix_of(&name);
    let (launcher, _) = monitor::flying_se3_run(tag, &["--duration", "8", "--json"], 250);
    let target = [
        "--instance",
        name.as_str(),
        "--iceoryx-prefix",
        prefix.as_str(),
    ];

    let (code, out, err) = se3(&[&["echo", "imu", "--json", "-n", "3"][..], &target].concat());
    assert_eq!(code, 0, "{err}");
    let msgs: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect();
    assert_eq!(msgs.len(), 3);
    let ticks: Vec<u64> = msgs
        .iter()
        .map(|m| m["header"]["tick"].as_u64().expect("a tick"))
        .collect();
    assert!(ticks.windows(2).all(|w| w[1] > w[0]), "{ticks:?}");
    // At rest the accelerometer reads about −g along body z... the vehicle flies, so
    // just its magnitude: gravity plus the manoeuvre, finite and typed.
    let az = msgs[0]["accel_m_s2"]["z"].as_f64().expect("a double");
    assert!(az.is_finite() && az < 0.0, "{az}");

    let (code, out, err) = se3(&[&["echo", "status", "-n", "1"][..], &target].concat());
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("process_name: "), "{out}");
    assert!(out.contains("mode_name: "), "{out}");

    let (code, out, err) = se3(&[
        &["hz", "imu", "pose", "command", "--duration", "2", "--json"][..],
        &target,
    ]
    .concat());
    assert_eq!(code, 0, "{err}");
    let stats: Vec<serde_json::Value> = serde_json::from_str(out.trim()).expect("JSON");
    let rate = |i: usize| stats[i]["rate_hz"].as_f64().expect("a rate");
    // Simulated rates are exact (sample times); wall rates within a loaded machine's slack.
    assert!((stats[0]["sample_rate_hz"].as_f64().expect("a rate") - 500.0).abs() < 1.0);
    assert!((stats[1]["sample_rate_hz"].as_f64().expect("a rate") - 100.0).abs() < 5.0);
    assert!((400.0..600.0).contains(&rate(0)), "{stats:?}");
    assert!((70.0..130.0).contains(&rate(1)), "{stats:?}");
    assert!((400.0..600.0).contains(&rate(2)), "{stats:?}");
    assert!(stats[0]["messages"].as_u64().expect("a count") > 500);
    assert!(
        stats[0]["interval_max_ms"].as_f64().expect("max")
            >= stats[0]["interval_min_ms"].as_f64().expect("min")
    );

    let (code, out, err) = se3(&[&["topics", "--json"][..], &target].concat());
    assert_eq!(code, 0, "{err}");
    let report: serde_json::Value = serde_json::from_str(out.trim()).expect("JSON");
    let topics = report["topics"].as_array().expect("a list");
    let row = |t: &str| {
        topics
            .iter()
            .find(|r| r["topic"] == t)
            .unwrap_or_else(|| panic!("no {t} in {topics:?}"))
    };
    assert_eq!(row("command")["publishers"], 1);
    // The plant and the launcher read the commands.
    assert!(
        row("command")["subscribers"].as_u64().expect("a count") >= 2,
        "{}",
        row("command")
    );
    assert!(row("truth")["rate_hz"].as_f64().expect("a rate") > 300.0);
    let nodes = report["nodes"].as_object().expect("a map");
    for kind in ["plant", "sensors", "estimator", "controller", "launcher"] {
        let node = format!("se3/{name}/{kind}");
        assert!(nodes.contains_key(&node), "{node}: {nodes:?}");
    }

    let (status, summary) = stack::finish_se3_run(launcher);
    assert!(status.success(), "{summary:?}");
}

#[test]
fn the_topic_tools_say_so_when_no_stack_is_running() {
    let name = stack::unique("nostack");
    let prefix = stack::prefix_of(&name);
    let target = [
        "--instance",
        name.as_str(),
        "--iceoryx-prefix",
        prefix.as_str(),
    ];
    for cmd in [
        &["echo", "imu", "-n", "1"][..],
        &["hz", "imu", "--duration", "0.2"],
        &["topics"],
    ] {
        let (code, _, err) = se3(&[cmd, &target].concat());
        assert_eq!(code, 1, "{cmd:?}: {err}");
        assert!(err.contains("is a stack running"), "{cmd:?}: {err}");
    }
    let (code, _, err) = se3(&[&["echo", "nonsense"][..], &target].concat());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("unknown topic"), "{err}");
}
