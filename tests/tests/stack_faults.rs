//! Shutdown and faults, on the real binaries (`kill -9` needs
//! processes): SIGINT to the launcher ends every child and leaves no stale
//! iceoryx2 resources; `kill -9` of the controller makes the plant enter its
//! failsafe within the command timeout and the launcher report the dead
//! process by name, and a second run right after starts cleanly; a second
//! command publisher is refused; `kill -9` of the controller or the
//! estimator in the middle of a lockstep run with `--restart 1` recovers.

use std::time::{Duration, Instant};

use se3_core::msg::ProcessKind;
use se3_core::names;
use se3_node::channel;
use se3_tests::{monitor, stack};

#[test]
fn sigint_to_the_launcher_stops_every_child_and_leaves_no_shared_memory() {
    let _serial = stack::exclusive();
    let tag = "int";
    let (child, pids) = monitor::flying_se3_run(
        tag,
        &[
            "--config",
            "config/stack.toml",
            "--duration",
            "60",
            "--json",
        ],
        250,
    );
    let launcher = child.id() as i32;
    let name = stack::unique(tag);
    assert!(
        !stack::iceoryx_files(&stack::prefix_of(&name)).is_empty(),
        "a running stack has shared memory"
    );
    let t0 = Instant::now();
    stack::signal(launcher, libc::SIGINT);
    let (status, json) = stack::finish_se3_run(child);
    let stopped_in = t0.elapsed();
    eprintln!("SIGINT -> launcher exit in {stopped_in:?}, status {status}");
    assert_eq!(status.code(), Some(130), "interrupted runs exit with 130");
    assert!(stopped_in < Duration::from_secs(3), "took {stopped_in:?}");
    for (kind, pid) in &pids {
        assert!(
            !stack::alive(*pid),
            "{} (pid {pid}) still alive",
            kind.executable()
        );
    }
    let left = stack::iceoryx_files(&stack::prefix_of(&name));
    assert!(left.is_empty(), "stale iceoryx2 files: {left:?}");
    let json = json.expect("a summary even when interrupted");
    assert!(
        json["failures"].to_string().contains("stopped by SIGINT"),
        "the signal is named: {json}"
    );
    for p in [
        "se3-plant",
        "se3-sensors",
        "se3-estimator",
        "se3-controller",
    ] {
        assert_eq!(
            json["processes"][p]["exit"], "exit code 0",
            "{p} did not stop cleanly: {json}"
        );
    }
}

#[test]
fn killing_the_controller_triggers_the_plant_failsafe_and_is_reported_and_the_next_run_starts_cleanly()
 {
    let _serial = stack::exclusive();
    let tag = "k9";
    let (child, pids) = monitor::flying_se3_run(
        tag,
        &[
            "--config",
            "config/stack.toml",
            "--duration",
            "60",
            "--json",
        ],
        500,
    );
    let controller = pids.of(ProcessKind::Controller);
    stack::signal(controller, libc::SIGKILL);
    let (status, json) = stack::finish_se3_run(child);
    let json = json.expect("a summary");
    eprintln!(
        "after kill -9: status {status}, failures {}, failsafe entries {}, failsafe latency {} ms",
        json["failures"], json["failsafe_entries"], json["failsafe_latency_ms"]
    );
    assert_eq!(status.code(), Some(4), "a dead child is a failed run");
    assert!(
        json["failures"]
            .to_string()
            .contains("se3-controller died: killed by signal 9 (SIGKILL)"),
        "the launcher names the dead process: {json}"
    );
    assert!(json["processes"]["se3-controller"]["unexpected"].as_bool() == Some(true));
    assert!(
        json["failsafe_entries"].as_u64() >= Some(1),
        "the plant entered its failsafe: {json}"
    );
    // Command timeout 20 ms, checked every 2 ms tick; allow for scheduling on a shared VM.
    let latency = json["failsafe_latency_ms"]
        .as_f64()
        .expect("failsafe latency measured");
    assert!(
        (20.0..=40.0).contains(&latency),
        "failsafe after {latency} ms"
    );
    for (kind, pid) in &pids {
        assert!(
            !stack::alive(*pid),
            "{} (pid {pid}) still alive",
            kind.executable()
        );
    }
    // The same instance and prefix again: the dead controller's resources are cleaned up.
    let again = stack::spawn_se3_run(
        tag,
        &[
            "--config",
            "config/stack.toml",
            "--lockstep",
            "--duration",
            "1",
            "--json",
        ],
    );
    let (status, json) = stack::finish_se3_run(again);
    assert_eq!(status.code(), Some(0), "second run: {json:?}");
    let json = json.expect("summary");
    assert_eq!(json["ticks"], 501);
    let left = stack::iceoryx_files(&stack::prefix_of(&stack::unique(tag)));
    assert!(left.is_empty(), "stale iceoryx2 files: {left:?}");
}

#[test]
fn a_second_controller_is_refused_while_the_first_commands() {
    let _serial = stack::exclusive();
    let tag = "c2";
    let mut child = stack::spawn_se3_run(
        tag,
        &[
            "--config",
            "config/stack.toml",
            "--duration",
            "60",
            "--json",
        ],
    );
    let launcher = child.id() as i32;
    stack::wait_for_stack(&mut child, tag, Duration::from_secs(20));
    let name = stack::unique(tag);
    // The controller's node exists a moment before its command publisher: wait
    // for the publisher, or the second controller could take the topic first.
    let cfg = se3_node::channel::iceoryx_config(Some(&stack::prefix_of(&name))).expect("config");
    let node = se3_node::channel::create_node::<iceoryx2::prelude::ipc::Service>(
        &cfg,
        &name,
        se3_core::msg::ProcessKind::Other,
    )
    .expect("node");
    let commands = se3_node::channel::open_channel::<
        iceoryx2::prelude::ipc::Service,
        se3_core::msg::ActuatorCommand,
    >(&node, &name)
    .expect("command channel");
    stack::wait_for(Duration::from_secs(20), || {
        (commands.publishers() >= 1).then_some(())
    })
    .expect("the first controller publishes commands");
    let mut second = std::process::Command::new(stack::bin_dir().join("se3-controller"))
        .args([
            "--instance",
            &name,
            "--iceoryx-prefix",
            &stack::prefix_of(&name),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run a second controller");
    // A second controller that is not refused would wait for estimates forever.
    let refused = stack::wait_for(Duration::from_secs(20), || second.try_wait().ok().flatten());
    if refused.is_none() {
        let _ = second.kill();
    }
    let second = second
        .wait_with_output()
        .expect("the second controller's output");
    let stderr = String::from_utf8_lossy(&second.stderr);
    eprintln!("second controller: {} / {stderr}", second.status);
    assert_eq!(second.status.code(), Some(3), "contract refusal exit code");
    assert!(
        stderr.contains("another controller is already commanding this vehicle"),
        "{stderr}"
    );
    stack::signal(launcher, libc::SIGINT);
    let (status, json) = stack::finish_se3_run(child);
    assert_eq!(status.code(), Some(130));
    // The first controller kept commanding: no failsafe — unless the host stalled the
    // whole pipeline for > 20 ms, which brings failsafe episodes of its own.
    let json = json.expect("summary");
    let entries = json["failsafe_entries"].as_u64().expect("failsafe_entries");
    let allowed = if stalled_by_the_host(&json) { 3 } else { 0 };
    assert!(
        entries <= allowed,
        "{entries} failsafe episodes (late ticks {}, the latest {} µs late)",
        json["late_ticks"],
        json["tick_latency_max_us"]
    );
}

#[test]
fn a_run_after_kill_minus_9_of_the_whole_stack_starts_cleanly() {
    let _serial = stack::exclusive();
    let tag = "all9";
    let (mut child, pids) = monitor::flying_se3_run(
        tag,
        &[
            "--config",
            "config/stack.toml",
            "--duration",
            "60",
            "--json",
        ],
        250,
    );
    // Everything at once, launcher included: nobody gets to clean up.
    let mut all: Vec<String> = pids.iter().map(|(_, p)| p.to_string()).collect();
    all.push(child.id().to_string());
    let status = std::process::Command::new("kill")
        .arg("-9")
        .args(&all)
        .status()
        .expect("kill");
    assert!(status.success());
    let _ = child.wait();
    let name = stack::unique(tag);
    let prefix = stack::prefix_of(&name);
    let stale = stack::iceoryx_files(&prefix);
    eprintln!(
        "after kill -9 of everything: {} stale iceoryx2 files",
        stale.len()
    );
    assert!(
        !stale.is_empty(),
        "kill -9 leaves resources behind (or this test tests nothing)"
    );
    let again = stack::spawn_se3_run(
        tag,
        &[
            "--config",
            "config/stack.toml",
            "--lockstep",
            "--duration",
            "1",
            "--json",
        ],
    );
    let (status, json) = stack::finish_se3_run(again);
    assert_eq!(status.code(), Some(0), "run after kill -9: {json:?}");
    assert_eq!(json.expect("summary")["ticks"], 501);
    let left = stack::iceoryx_files(&prefix);
    assert!(
        left.is_empty(),
        "stale iceoryx2 files after the clean run: {left:?}"
    );
}

/// Whether a realtime run was stalled by the host: a plant tick ≥ 10 ms late, or
/// ≥ 30 ticks > 500 µs late (clean 3–6 s runs here: 2–16, at most a few ms).
fn stalled_by_the_host(json: &serde_json::Value) -> bool {
    json["late_ticks"].as_u64().is_some_and(|n| n >= 30)
        || json["tick_latency_max_us"]
            .as_f64()
            .is_some_and(|us| us >= 10_000.0)
}

#[test]
fn a_killed_controller_is_restarted_and_the_plant_leaves_its_failsafe() {
    let _serial = stack::exclusive();
    // The one failsafe episode is the kill's; a host stall of > 20 ms before it adds
    // episodes of its own (seen once in a full suite: 65 late ticks, 3 more
    // episodes in the first second). Such a run is repeated, at most twice; a run
    // with extra episodes and no stall fails at once.
    for attempt in 1..=3 {
        let json = killed_controller_restarted_in_realtime(&format!("rs{attempt}"));
        let entries = json["failsafe_entries"].as_u64().expect("failsafe_entries");
        if entries == 1 {
            return;
        }
        assert!(
            stalled_by_the_host(&json) && attempt < 3,
            "one failsafe episode, ended by the restarted controller: {entries} episodes \
             (attempt {attempt}): {json}"
        );
        eprintln!(
            "attempt {attempt}: {entries} failsafe episodes in a run stalled by the host \
             ({} late ticks, the latest {} µs late); again",
            json["late_ticks"], json["tick_latency_max_us"]
        );
    }
}

/// A 6 s realtime run whose controller is killed after 2 s and restarted; checks
/// everything but the failsafe count, and returns the summary.
fn killed_controller_restarted_in_realtime(tag: &str) -> serde_json::Value {
    let (child, pids) = monitor::flying_se3_run(
        tag,
        &[
            "--config",
            "config/stack.toml",
            "--duration",
            "6",
            "--restart",
            "1",
            "--json",
        ],
        1000,
    );
    let controller = pids.of(ProcessKind::Controller);
    stack::signal(controller, libc::SIGKILL);
    let (status, json) = stack::finish_se3_run(child);
    let json = json.expect("a summary");
    eprintln!(
        "restart: status {status}, restarts {}, failsafe entries {}, late ticks {}, final error {} m",
        json["restarts"],
        json["failsafe_entries"],
        json["late_ticks"],
        json["final_position_error_m"]
    );
    assert_eq!(status.code(), Some(0), "the run completes: {json}");
    assert_eq!(
        json["restarts"][0],
        format!("se3-controller pid {controller}: killed by signal 9 (SIGKILL)")
    );
    assert_eq!(json["processes"]["se3-controller"]["restarts"], 1);
    // No command exists for the ticks while the controller was down (about 20 ms + its start-up).
    let missing = json["ticks_missing"].as_u64().expect("ticks_missing");
    assert!(missing < 250, "{missing} ticks without a command");
    assert!(
        json["final_position_error_m"]
            .as_f64()
            .is_some_and(|e| e < 0.5),
        "tracks again: {json}"
    );
    json
}

/// `kill -9` of `victim` in the middle of a lockstep run with `--restart 1`:
/// the run completes and tracks again, with the recording nearly complete.
fn killed_in_lockstep_and_restarted(victim: ProcessKind, tag: &str) {
    let _serial = stack::exclusive();
    // Lockstep runs at tens of kHz: a long simulated run so that the kill lands mid-run.
    let (child, pids) = monitor::flying_se3_run(
        tag,
        &[
            "--config",
            "config/stack.toml",
            "--lockstep",
            "--duration",
            "120",
            "--restart",
            "1",
            "--json",
        ],
        5000,
    );
    let pid = pids.of(victim);
    let killed_at = Instant::now();
    stack::signal(pid, libc::SIGKILL);
    let (status, json) = stack::finish_se3_run(child);
    let json = json.expect("a summary");
    let exe = victim.executable();
    eprintln!(
        "kill -9 {exe} (lockstep, --restart 1): status {status}, run went on for {:?}, restarts {}, \
         failsafe entries {}, ticks missing {}, lost {}, final error {} m, estimator rms {} m",
        killed_at.elapsed(),
        json["restarts"],
        json["failsafe_entries"],
        json["ticks_missing"],
        json["lost_messages"],
        json["final_position_error_m"],
        json["estimator_position_rms_m"]
    );
    assert_eq!(status.code(), Some(0), "the run completes: {json}");
    assert_eq!(
        json["restarts"][0],
        format!("{exe} pid {pid}: killed by signal 9 (SIGKILL)"),
        "killed mid-run and restarted: {json}"
    );
    assert_eq!(json["processes"][exe]["restarts"], 1);
    let ticks = json["ticks"].as_u64().expect("ticks");
    let missing = json["ticks_missing"].as_u64().expect("ticks_missing");
    assert_eq!(ticks + missing, 60_001);
    // The plant waited out its lockstep timeout for the tick the dead process never
    // answered (and maybe one more while the new one subscribed), then flew on.
    let entries = json["failsafe_entries"].as_u64().expect("entries");
    assert!((1..=3).contains(&entries), "{entries} failsafe entries");
    assert!(missing <= 3, "{missing} ticks without a command");
    assert!(
        json["final_position_error_m"]
            .as_f64()
            .is_some_and(|e| e < 0.1),
        "tracks again: {json}"
    );
}

#[test]
fn a_killed_estimator_in_lockstep_is_restarted_and_the_run_recovers() {
    killed_in_lockstep_and_restarted(ProcessKind::Estimator, "ke9");
}

#[test]
fn a_killed_controller_in_lockstep_is_restarted_and_the_run_recovers() {
    killed_in_lockstep_and_restarted(ProcessKind::Controller, "kc9");
}

/// The policy of a thread of this process named `name` (field 41 of its
/// `/proc/self/task/<tid>/stat`), if such a thread exists.
fn policy_of_thread_named(name: &str) -> Option<i32> {
    std::fs::read_dir("/proc/self/task").ok()?.find_map(|t| {
        let dir = t.ok()?.path();
        let comm = std::fs::read_to_string(dir.join("comm")).ok()?;
        (comm.trim() == name).then_some(())?;
        let stat = std::fs::read_to_string(dir.join("stat")).ok()?;
        let after_comm = &stat[stat.rfind(')')? + 2..];
        // Fields from 3 on; the policy is field 41.
        after_comm.split_whitespace().nth(41 - 3)?.parse().ok()
    })
}

/// A controller of `name` with no estimator: it creates its node and waits.
fn lone_controller(name: &str, prefix: &str) -> std::process::Child {
    std::process::Command::new(stack::bin_dir().join("se3-controller"))
        .args(["--instance", name, "--iceoryx-prefix", prefix])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("run a controller")
}

/// The ids of the dead nodes of the iceoryx2 domain `cfg`.
fn dead_node_ids(
    cfg: &iceoryx2::config::Config,
) -> Result<Vec<u128>, iceoryx2::node::NodeListFailure> {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::*;
    let mut ids = Vec::new();
    Node::<ipc::Service>::list(cfg, |s| {
        if let NodeState::Dead(v) = s {
            ids.push(v.id().value());
        }
        CallbackProgression::Continue
    })?;
    Ok(ids)
}

#[test]
fn a_killed_peer_is_reported_and_cleaned_up_by_the_idle_peer_watch_thread() {
    use iceoryx2::prelude::*;
    use se3_node::ports::PeerEvent;
    use se3_node::ports::PeerWatch;
    let _serial = stack::exclusive();
    stack::ensure_binaries();
    let name = stack::unique("peerwatch");
    let prefix = stack::prefix_of(&name);
    let cfg = channel::iceoryx_config(Some(&prefix)).expect("config");
    let node = channel::create_node::<ipc::Service>(&cfg, &name, ProcessKind::Other).expect("node");
    let mut peer = lone_controller(&name, &prefix);
    let pid = peer.id() as i32;
    let mut peers = PeerWatch::new(&name, Duration::from_millis(100));
    let mut events = Vec::new();
    let seen = stack::wait_for(Duration::from_secs(20), || {
        peers.poll(&node, |e| events.push(e));
        peers.is_alive(ProcessKind::Controller).then_some(())
    });
    assert!(
        seen.is_some(),
        "the background listing never saw the live controller"
    );
    assert!(events.is_empty(), "{events:?}");
    assert_eq!(
        policy_of_thread_named("se3-peer-watch"),
        Some(libc::SCHED_IDLE),
        "the listing runs in a SCHED_IDLE thread of its own"
    );
    stack::signal(pid, libc::SIGKILL);
    let _ = peer.wait();
    let killed = Instant::now();
    let died = stack::wait_for(Duration::from_secs(5), || {
        peers.poll(&node, |e| events.push(e));
        (!events.is_empty()).then_some(killed.elapsed())
    })
    .expect("the dead controller is reported within 5 s");
    eprintln!("reported {died:?} after the kill: {events:?}");
    assert_eq!(
        events,
        [PeerEvent::Died {
            kind: ProcessKind::Controller,
            node: names::node_name_string(&name, ProcessKind::Controller),
            pid,
        }]
    );
    assert!(!peers.is_alive(ProcessKind::Controller));
    // Reported once, and its stale resources removed by the watcher.
    let cleaned = stack::wait_for(Duration::from_secs(5), || {
        dead_node_ids(&cfg).ok()?.is_empty().then_some(())
    });
    assert!(
        cleaned.is_some(),
        "the dead node's resources were not removed"
    );
    std::thread::sleep(Duration::from_millis(300));
    peers.poll(&node, |e| events.push(e));
    assert_eq!(events.len(), 1, "{events:?}");
    drop(peers);
    assert_eq!(
        policy_of_thread_named("se3-peer-watch"),
        None,
        "dropping the watch stops its thread"
    );
}

/// A process killed while it creates a port leaves the port's tag half written
/// (empty, still writable) in its node's directory: iceoryx2 0.10's clean-up
/// gives up half-way on such a node, and the launcher's stop finishes it.
#[test]
fn a_node_killed_while_creating_a_port_is_removed_completely_by_the_launcher_s_clean_up() {
    use iceoryx2::prelude::*;
    use std::os::unix::fs::PermissionsExt;
    let _serial = stack::exclusive();
    stack::ensure_binaries();
    let name = stack::unique("halfclean");
    let prefix = stack::prefix_of(&name);
    let cfg = channel::iceoryx_config(Some(&prefix)).expect("config");
    let mut peer = lone_controller(&name, &prefix);
    let pid = peer.id() as i32;
    let alive = stack::wait_for(Duration::from_secs(20), || {
        stack::pid_of(&prefix, &name, ProcessKind::Controller).filter(|p| *p == pid)
    });
    assert!(alive.is_some(), "the controller never came up");
    stack::signal(pid, libc::SIGKILL);
    let _ = peer.wait();
    let dead_nodes = || dead_node_ids(&cfg).expect("node list");
    let ids = dead_nodes();
    assert_eq!(ids.len(), 1, "{ids:?}");
    let node_dir = std::path::PathBuf::from(cfg.global.node_dir().to_string());
    let tag = node_dir
        .join(ids[0].to_string())
        .join(format!("{prefix}40327135130571198630114218750990.port_tag"));
    std::fs::write(&tag, b"").expect("a half-written port tag");
    std::fs::set_permissions(&tag, std::fs::Permissions::from_mode(0o600)).expect("chmod");

    // iceoryx2 alone: the node stays, dead, for every later attempt.
    let node = channel::create_node::<ipc::Service>(&cfg, &name, ProcessKind::Other).expect("node");
    for _ in 0..2 {
        let _ = node.try_cleanup_dead_nodes();
    }
    assert_eq!(
        dead_nodes(),
        ids,
        "iceoryx2 now removes such a node itself: the launcher's extra clean-up can go"
    );
    assert_eq!(se3_node::shm::remove_half_cleaned_dead_nodes(&cfg), 1);
    assert!(dead_nodes().is_empty());
    drop(node);
    let left: Vec<_> = stack::iceoryx_files(&prefix)
        .into_iter()
        .chain(
            ids.iter()
                .map(|id| node_dir.join(id.to_string()))
                .filter(|d| d.exists())
                .map(|d| d.display().to_string()),
        )
        .collect();
    assert!(left.is_empty(), "stale iceoryx2 files: {left:?}");
    se3_node::shm::remove_domain_if_unused(&prefix);
}
