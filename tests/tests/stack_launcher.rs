//! The launcher as a hostile user meets it, on the real binaries: runs that
//! must end (a missing simulator, a vehicle gone silent), limits checked
//! before any work, failed flights that exit non-zero, output that cannot be
//! written, and nothing left behind (files, shared memory, grandchildren).
//! Each run here flies a few seconds at most.

use std::io::Read;
use std::path::PathBuf;
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use se3_tests::monitor;
use se3_tests::stack;

/// What a finished `se3` child printed.
struct Finished {
    status: ExitStatus,
    stdout: String,
    stderr: String,
    json: Option<serde_json::Value>,
}

impl Finished {
    fn code(&self) -> Option<i32> {
        self.status.code()
    }

    fn failures(&self) -> String {
        self.json
            .as_ref()
            .map_or_else(String::new, |j| j["failures"].to_string())
    }
}

/// `se3 <args>` with stdout and stderr captured; killed (and the test failed)
/// if it has not ended after `guard` — the runs under test used to never end.
fn se3(args: &[&str], guard: Duration) -> Finished {
    se3_with(args, guard, |_| {})
}

/// As [`se3`]; `meanwhile` gets the child's pid once it runs.
fn se3_with(args: &[&str], guard: Duration, meanwhile: impl FnOnce(u32)) -> Finished {
    let dir = stack::ensure_binaries();
    let mut child = Command::new(dir.join("se3"))
        .current_dir(stack::workspace_dir())
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start se3");
    let mut out = child.stdout.take().expect("stdout");
    let mut err = child.stderr.take().expect("stderr");
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = out.read_to_string(&mut s);
        s
    });
    let err_reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    meanwhile(child.id());
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        if start.elapsed() > guard {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "se3 {args:?} did not end within {guard:?}; stderr:\n{}",
                err_reader.join().unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let stdout = reader.join().unwrap_or_default();
    let stderr = err_reader.join().unwrap_or_default();
    let json = stdout
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok());
    eprintln!("se3 {args:?}: {status}\n{stderr}");
    Finished {
        status,
        stdout,
        stderr,
        json,
    }
}

/// `run` with an isolated instance and prefix, then `extra`.
fn run_args(tag: &str, extra: &[&str]) -> Vec<String> {
    let name = stack::unique(tag);
    [
        "run",
        "--instance",
        &name,
        "--iceoryx-prefix",
        &stack::prefix_of(&name),
    ]
    .iter()
    .chain(extra)
    .map(|s| s.to_string())
    .collect()
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// A file in a directory of this test process.
fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("se3-launcher-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir.join(name)
}

/// An executable shell script.
fn script(name: &str, body: &str) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let path = tmp(name);
    std::fs::write(&path, format!("#!/bin/sh\n{body}\n")).expect("write script");
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    path
}

/// The launcher's resolved config files of `instance` (any pid).
fn run_files(instance: &str) -> Vec<String> {
    std::fs::read_dir(std::env::temp_dir())
        .expect("temp dir")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with(&format!("se3-run-{instance}-")))
        .collect()
}

/// Shared-memory files whose name starts with `prefix`, `global_mgmt` included.
fn shm_files(prefix: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .expect("/dev/shm")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with(prefix))
        .collect()
}

fn free_tcp_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    l.local_addr().expect("addr").port()
}

#[test]
fn a_mavlink_driver_with_no_simulator_listening_ends_the_run_with_exit_5() {
    let _serial = stack::exclusive();
    let port = free_tcp_port();
    let cfg = stack::write_config(
        "nosim",
        &format!(
            "[stack]\nstartup_timeout_ms = 3000\n[mavlink]\ntransport = \"tcpout:127.0.0.1:{port}\"\n"
        ),
    );
    let args = run_args(
        "nosim",
        &[
            "--plant",
            "mavlink",
            "--config",
            cfg.to_str().expect("utf-8"),
            "--duration",
            "2",
            "--json",
        ],
    );
    let t0 = Instant::now();
    let f = se3(&strs(&args), Duration::from_secs(40));
    eprintln!("ended after {:?}", t0.elapsed());
    assert_eq!(f.code(), Some(5), "{}", f.failures());
    assert!(
        f.failures().contains("stack.startup_timeout_ms"),
        "the limit is named: {}",
        f.failures()
    );
}

#[test]
fn a_driver_that_goes_silent_fails_the_run_instead_of_hanging_it() {
    let _serial = stack::exclusive();
    let bin = stack::ensure_binaries();
    let pid_file = tmp("silent.pid");
    let _ = std::fs::remove_file(&pid_file);
    // The wrapper records its pid and becomes the driver (exec keeps the pid).
    let driver = script(
        "silent-driver",
        &format!(
            "echo $$ > {}\nexec {} \"$@\"",
            pid_file.display(),
            bin.join("se3-sim-driver").display()
        ),
    );
    let cfg = stack::write_config(
        "silent",
        "[stack]\nlockstep_timeout_ms = 500\nsilence_timeout_ms = 1000\n",
    );
    let args = run_args(
        "silent",
        &[
            "--plant",
            driver.to_str().expect("utf-8"),
            "--config",
            cfg.to_str().expect("utf-8"),
            "--duration",
            "20",
            "--json",
        ],
    );
    let f = se3_with(&strs(&args), Duration::from_secs(40), |_| {
        let pid = stack::wait_for(Duration::from_secs(20), || {
            std::fs::read_to_string(&pid_file)
                .ok()?
                .trim()
                .parse::<i32>()
                .ok()
        })
        .expect("the driver started");
        // Let it fly a little (1 s of ticks reported), then freeze it (a hung driver).
        assert!(
            monitor::wait_for_vehicle_tick("silent", 500, Duration::from_secs(20)),
            "the driver never reached tick 500"
        );
        stack::signal(pid, libc::SIGSTOP);
    });
    assert_eq!(f.code(), Some(6), "{}", f.failures());
    assert!(
        f.failures().contains("no new tick") && f.failures().contains("silence_timeout_ms"),
        "{}",
        f.failures()
    );
}

#[test]
fn a_duration_above_the_recording_cap_is_refused_before_any_work() {
    // The reference used to be sampled over the whole 10^6 s first (minutes of CPU).
    let t0 = Instant::now();
    let f = se3(
        &["run", "--duration", "1e6", "--json"],
        Duration::from_secs(60),
    );
    eprintln!("refused after {:?}", t0.elapsed());
    assert_eq!(f.code(), Some(2));
    assert!(f.stderr.contains("records at most"), "{}", f.stderr);
    assert!(f.stdout.is_empty());
}

#[test]
fn sigterm_is_reported_by_name_and_exits_130() {
    let _serial = stack::exclusive();
    let args = run_args("term", &["--duration", "30", "--json"]);
    let f = se3_with(&strs(&args), Duration::from_secs(60), |pid| {
        let tag_name = stack::unique("term");
        stack::wait_for(Duration::from_secs(20), || {
            stack::pid_of(
                &stack::prefix_of(&tag_name),
                &tag_name,
                se3_core::msg::ProcessKind::Plant,
            )
        })
        .expect("the stack came up");
        assert!(
            monitor::wait_for_vehicle_tick("term", 500, Duration::from_secs(30)),
            "the plant reached tick 500"
        );
        stack::signal(pid as i32, libc::SIGTERM);
    });
    assert_eq!(f.code(), Some(130));
    assert!(
        f.failures().contains("stopped by SIGTERM"),
        "{}",
        f.failures()
    );
    assert!(!f.failures().contains("Ctrl-C"), "{}", f.failures());
}

#[test]
fn sigterm_during_the_preflight_ends_the_launcher_at_once() {
    // 3000 s: the longest preflight there is (the reference sampled over 1.5 M ticks).
    let f = se3_with(
        &["run", "--lockstep", "--duration", "3000", "--json"],
        Duration::from_secs(60),
        |pid| {
            std::thread::sleep(Duration::from_millis(150));
            stack::signal(pid as i32, libc::SIGTERM);
        },
    );
    assert_eq!(f.code(), Some(130));
    assert!(f.stderr.contains("SIGTERM"), "{}", f.stderr);
    // Nothing was started: no stack connected, no summary.
    assert!(!f.stderr.contains("stack connected"), "{}", f.stderr);
}

fn flight(tag: &str, toml: &str) -> Finished {
    let cfg = stack::write_config(tag, toml);
    let args = run_args(
        tag,
        &[
            "--config",
            cfg.to_str().expect("utf-8"),
            "--duration",
            "1",
            "--json",
        ],
    );
    se3(&strs(&args), Duration::from_secs(60))
}

#[test]
fn flights_that_never_measured_anything_exit_6_with_their_reasons() {
    let _serial = stack::exclusive();
    for (tag, toml) in [
        ("fmass", "[controller]\nmass_kg = 1e9\n"),
        ("fpos", "[initial]\nposition_m = [1e200, 0.0, 0.0]\n"),
    ] {
        let f = flight(tag, toml);
        assert_eq!(f.code(), Some(6), "{tag}: {}", f.failures());
        let json = f.json.as_ref().expect("a summary");
        assert!(
            f.failures().contains("ticks") || f.failures().contains("ran away"),
            "{tag}: {}",
            f.failures()
        );
        eprintln!(
            "{tag}: ticks {} missing {} rejected {} max error {}",
            json["ticks"],
            json["ticks_missing"],
            json["rejected_messages"],
            json["max_position_error_m"]
        );
        if json["ticks"] == 0 {
            assert!(json["max_position_error_m"].is_null(), "{tag}: {json}");
        }
    }
}

#[test]
fn flights_with_absurd_gains_or_vehicle_exit_non_zero() {
    let _serial = stack::exclusive();
    for (tag, toml) in [
        ("fkr", "[controller.lefeber]\nk_r_per_inertia = 1e12\n"),
        ("fvm", "[vehicle]\nmass_kg = 1e-300\n"),
    ] {
        let f = flight(tag, toml);
        let code = f.code();
        eprintln!("{tag}: exit {code:?}, failures {}", f.failures());
        assert!(
            matches!(code, Some(2 | 6)),
            "{tag}: refused (2) or failed (6), never 0: {code:?} {}",
            f.failures()
        );
    }
}

#[test]
fn a_realtime_rate_the_loop_cannot_keep_is_flagged_and_fails_the_run() {
    let _serial = stack::exclusive();
    let f = flight(
        "f100k",
        "[sim]\ncontrol_rate_hz = 100000.0\n[estimator]\nimu_rate_hz = 100000.0\n",
    );
    let json = f.json.as_ref().expect("a summary");
    eprintln!(
        "100 kHz: ticks {} missing {} warnings {}",
        json["ticks"], json["ticks_missing"], json["warnings"]
    );
    assert!(
        json["warnings"].to_string().contains("bound to miss"),
        "{json}"
    );
    assert_eq!(f.code(), Some(6), "{}", f.failures());
}

#[test]
fn a_csv_that_cannot_be_opened_is_refused_before_the_flight() {
    let f = se3(
        &["run", "--lockstep", "--duration", "1", "--csv", "/dev/full"],
        Duration::from_secs(30),
    );
    assert_eq!(f.code(), Some(2));
    assert!(f.stderr.contains("/dev/full"), "{}", f.stderr);
    assert!(
        !f.stderr.contains("stack connected"),
        "refused before flying: {}",
        f.stderr
    );
    let dir = tmp("a-directory");
    std::fs::create_dir_all(&dir).expect("dir");
    let f = se3(
        &[
            "run",
            "--lockstep",
            "--duration",
            "1",
            "--csv",
            dir.to_str().expect("utf-8"),
        ],
        Duration::from_secs(30),
    );
    assert_eq!(f.code(), Some(2));
    assert!(!f.stderr.contains("stack connected"), "{}", f.stderr);
}

#[test]
fn a_csv_whose_directory_is_removed_mid_run_keeps_the_summary_and_exits_7() {
    let _serial = stack::exclusive();
    let dir = tmp("csv-dir");
    std::fs::create_dir_all(&dir).expect("dir");
    let csv = dir.join("run.csv");
    let args = run_args(
        "csvgone",
        &[
            "--duration",
            "3",
            "--json",
            "--csv",
            csv.to_str().expect("utf-8"),
        ],
    );
    let f = se3_with(&strs(&args), Duration::from_secs(60), |_| {
        stack::wait_for(Duration::from_secs(20), || csv.exists().then_some(()))
            .expect("the CSV is created before the flight");
        assert!(
            monitor::wait_for_vehicle_tick("csvgone", 250, Duration::from_secs(20)),
            "the stack never flew"
        );
        std::fs::remove_dir_all(&dir).expect("remove the directory");
    });
    assert_eq!(f.code(), Some(7), "{}", f.failures());
    let json = f.json.as_ref().expect("the summary is still printed");
    assert!(json["ticks"].as_u64().is_some_and(|t| t > 1000), "{json}");
    assert!(
        f.failures().contains(csv.to_str().expect("utf-8")),
        "the path is named: {}",
        f.failures()
    );
}

#[test]
fn a_non_executable_driver_is_refused_with_its_path_and_leaves_no_file() {
    let path = tmp("not-executable");
    std::fs::write(&path, "#!/bin/sh\n").expect("write");
    let name = stack::unique("noexec");
    let args = run_args("noexec", &["--plant", path.to_str().expect("utf-8")]);
    let f = se3(&strs(&args), Duration::from_secs(30));
    assert_eq!(f.code(), Some(2));
    assert!(
        f.stderr.contains(path.to_str().expect("utf-8")) && f.stderr.contains("not executable"),
        "{}",
        f.stderr
    );
    assert!(run_files(&name).is_empty(), "{:?}", run_files(&name));
}

#[test]
fn driver_check_leaves_no_file_and_no_shared_memory() {
    let bin = stack::ensure_binaries();
    let driver = bin.join("se3-sim-driver");
    let mut pid = 0;
    let f = se3_with(
        &[
            "driver-check",
            "--lockstep",
            "--duration",
            "1",
            "--",
            driver.to_str().expect("utf-8"),
        ],
        Duration::from_secs(60),
        |p| pid = p,
    );
    // Passed or not (its verdict is not under test here), it ended.
    assert!(matches!(f.code(), Some(0 | 1)), "{}", f.stdout);
    let prefix = format!("se3dc{pid}_");
    assert!(shm_files(&prefix).is_empty(), "{:?}", shm_files(&prefix));
    let instance = format!("dc{pid}");
    assert!(
        run_files(&instance).is_empty(),
        "{:?}",
        run_files(&instance)
    );
    // A failing check (the driver exits at once) leaves nothing either.
    let quitter = script("quitter", "exit 3");
    let f = se3_with(
        &["driver-check", "--", quitter.to_str().expect("utf-8")],
        Duration::from_secs(60),
        |p| pid = p,
    );
    assert_eq!(f.code(), Some(1), "{}", f.stdout);
    assert!(shm_files(&format!("se3dc{pid}_")).is_empty());
    assert!(run_files(&format!("dc{pid}")).is_empty());
}

fn alive(pid: i32) -> bool {
    stack::alive(pid)
}

#[test]
fn what_a_wrapper_driver_started_is_stopped_with_it_and_its_domain_is_removed() {
    let _serial = stack::exclusive();
    let bin = stack::ensure_binaries();
    let sleep_pid = tmp("grandchild.pid");
    let _ = std::fs::remove_file(&sleep_pid);
    let driver = script(
        "wrapper-driver",
        &format!(
            "sleep 999 &\necho $! > {}\n{} \"$@\" &\nwait $!",
            sleep_pid.display(),
            bin.join("se3-sim-driver").display()
        ),
    );
    let name = stack::unique("wrap");
    let args = run_args(
        "wrap",
        &[
            "--lockstep",
            "--plant",
            driver.to_str().expect("utf-8"),
            "--duration",
            "1",
            "--json",
        ],
    );
    let f = se3(&strs(&args), Duration::from_secs(60));
    let grandchild: i32 = std::fs::read_to_string(&sleep_pid)
        .expect("the wrapper ran")
        .trim()
        .parse()
        .expect("a pid");
    let gone = stack::wait_for(Duration::from_secs(2), || {
        (!alive(grandchild)).then_some(())
    });
    if gone.is_none() {
        stack::signal(grandchild, libc::SIGKILL);
    }
    assert!(gone.is_some(), "the wrapper's sleep 999 outlived the run");
    assert_eq!(f.code(), Some(0), "{}", f.failures());
    let prefix = stack::prefix_of(&name);
    assert!(shm_files(&prefix).is_empty(), "{:?}", shm_files(&prefix));
    // Logs on a pipe carry no colour codes.
    assert!(
        !f.stderr.contains('\u{1b}'),
        "ANSI codes on a pipe:\n{}",
        f.stderr
    );
}

#[test]
fn the_stack_s_binaries_are_built_as_cargo_test_built_them_and_a_second_build_compiles_nothing() {
    let dir = stack::ensure_binaries();
    let mut build = stack::binaries_build(&dir);
    // The variables describing this test's package never reach the build: some build
    // scripts rerun on them, and everything above them with it.
    let removed: Vec<String> = build
        .get_envs()
        .filter(|(_, v)| v.is_none())
        .map(|(k, _)| k.to_string_lossy().into_owned())
        .collect();
    for name in ["CARGO_MANIFEST_DIR", "CARGO_PKG_NAME"] {
        assert!(
            std::env::var_os(name).is_none() || removed.iter().any(|r| r == name),
            "{name} reaches the nested build"
        );
    }
    let out = build
        .arg("--message-format=json")
        .stderr(Stdio::null())
        .output()
        .expect("cargo runs");
    assert!(out.status.success(), "the second build failed");
    let compiled: Vec<String> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|m| m["reason"] == "compiler-artifact" && m["fresh"] == false)
        .map(|m| m["target"]["name"].to_string())
        .collect();
    assert!(
        compiled.is_empty(),
        "a second build of the stack's binaries compiled {compiled:?}"
    );
}
