//! Helpers of the process-level tests (`tests/tests/stack_*.rs`): find (and
//! build) the stack's binaries, isolate every test in its own iceoryx2
//! prefix and instance, and run `se3 run` in-process or as a child.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use se3_tools::cli::ScenarioArgs;
use se3_tools::run::{RunArgs, RunOutcome};

/// The binaries a process test spawns.
pub const BINARIES: [&str; 8] = [
    "se3",
    "se3-plant",
    "se3-sensors",
    "se3-estimator",
    "se3-controller",
    "se3-sim-driver",
    "se3-mavlink",
    "se3-hil-sim",
];

/// `target/release` (the test executable lives in `target/release/deps`).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the test executable has a path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>")
        .to_path_buf()
}

/// The workspace root (for `config/`).
pub fn workspace_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ is in the workspace")
        .to_path_buf()
}

/// A checked-in config file.
pub fn config(name: &str) -> PathBuf {
    workspace_dir().join("config").join(name)
}

/// Builds the stack's binaries once per test process (`cargo test` builds only
/// the binaries of the package under test; these belong to other packages), and
/// fails with a clear message if that is impossible and they are missing.
///
/// It asks for what `cargo test --workspace` builds (every binary, with the
/// dev-dependencies' features): a `-p` subset or `--bins` alone would resolve
/// the dependencies' features differently, compile them once more and relink
/// every binary, in every test binary that calls this. Nor does it pass on the
/// variables cargo sets for this test process (see [`describes_this_package`]).
pub fn ensure_binaries() -> PathBuf {
    static BUILT: OnceLock<Result<(), String>> = OnceLock::new();
    let dir = bin_dir();
    let result = BUILT.get_or_init(|| {
        let mut cmd = binaries_build(&dir);
        cmd.arg("--quiet");
        match cmd.status() {
            Ok(s) if s.success() => Ok(()),
            Ok(s) => Err(format!("`cargo build --bins` failed: {s}")),
            Err(e) => Err(format!("cannot run cargo: {e}")),
        }
    });
    let missing: Vec<_> = BINARIES.iter().filter(|b| !dir.join(b).is_file()).collect();
    assert!(
        missing.is_empty(),
        "the process tests need the stack's binaries {missing:?} in {} ({}); build them with \
         `cargo build --release` and run the tests with `cargo test --release`",
        dir.display(),
        result
            .as_ref()
            .err()
            .map_or("they were not built", String::as_str)
    );
    dir
}

/// The `cargo build` of [`ensure_binaries`] for the profile of `bin_dir`.
pub fn binaries_build(bin_dir: &Path) -> Command {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
    let mut cmd = Command::new(cargo);
    cmd.current_dir(workspace_dir())
        .args(["build", "--workspace", "--bins", "--tests"]);
    if bin_dir.file_name().is_some_and(|n| n == "release") {
        cmd.arg("--release");
    }
    for (name, _) in std::env::vars_os() {
        if describes_this_package(&name.to_string_lossy()) {
            cmd.env_remove(name);
        }
    }
    cmd
}

/// Whether `name` is one of the variables cargo sets for a test process to describe
/// its package (`CARGO_MANIFEST_DIR`, `CARGO_PKG_NAME`, ...). A build inherits them
/// into its build scripts, and some scripts rerun when they change (ring's on
/// `CARGO_MANIFEST_DIR`): a nested `cargo build` that kept them recompiled ring and
/// everything on top of it (TLS, Zenoh, the bridge; ≈ 2 minutes on 2 cores), and
/// the next plain `cargo build` or `cargo test` compiled them back.
pub fn describes_this_package(name: &str) -> bool {
    matches!(name, "CARGO_MANIFEST_DIR" | "CARGO_MANIFEST_PATH") || name.starts_with("CARGO_PKG_")
}

/// A name unique to this test process and tag, usable as instance and iceoryx2 prefix.
/// Serialises the real-time process tests of one test binary: several
/// realtime stacks at once on a 2-core machine starve each other into command
/// timeouts, which is a property of the test harness, not of the stack.
pub fn exclusive() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

pub fn unique(tag: &str) -> String {
    format!("t{}{}", std::process::id() % 1_000_000, tag)
}

/// The iceoryx2 prefix of a unique name (with iceoryx2's trailing underscore).
pub fn prefix_of(name: &str) -> String {
    format!("{name}_")
}

/// `se3 run` arguments: `config` (a file), unique instance and prefix from `tag`.
pub fn run_args(config: &Path, tag: &str) -> RunArgs {
    let name = unique(tag);
    RunArgs {
        scenario: ScenarioArgs {
            config: Some(config.to_path_buf()),
            duration: None,
            no_integral: false,
            controller: None,
        },
        lockstep: true,
        realtime: false,
        seed: None,
        csv: None,
        json: false,
        instance: Some(name.clone()),
        iceoryx_prefix: Some(prefix_of(&name)),
        busy_poll: false,
        restart: 0,
        plant: None,
        mission: None,
        bridge: None,
        bin_dir: Some(ensure_binaries()),
        record: Default::default(),
        quiet: false,
    }
}

/// `config/stack.toml` plus `extra` tables, written as the test's own file.
pub fn config_with(tag: &str, extra: &str) -> PathBuf {
    let base = std::fs::read_to_string(config("stack.toml")).expect("config/stack.toml");
    write_config(tag, &format!("{base}\n{extra}"))
}

/// Writes a config file for a test into the temp dir.
pub fn write_config(tag: &str, text: &str) -> PathBuf {
    let path = std::env::temp_dir().join(format!("{}.toml", unique(tag)));
    std::fs::write(&path, text).expect("write the test config");
    path
}

/// Runs the stack in-process (the launcher is this test; the four nodes are processes).
pub fn launch(args: &RunArgs) -> RunOutcome {
    let stop = AtomicBool::new(false);
    se3_tools::run::launch(args, &stop).unwrap_or_else(|e| panic!("se3 run failed to start: {e:#}"))
}

/// Files iceoryx2 keeps for `prefix`: shared memory and its node/service
/// directory entries (the 16-byte `global_mgmt` file, which iceoryx2 never
/// removes, excluded).
pub fn iceoryx_files(prefix: &str) -> Vec<String> {
    let mut out = Vec::new();
    for dir in [
        "/dev/shm",
        "/tmp/iceoryx2",
        "/tmp/iceoryx2/nodes",
        "/tmp/iceoryx2/services",
    ] {
        if let Ok(entries) = std::fs::read_dir(dir) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().to_string();
                if name.starts_with(prefix) && !name.ends_with("global_mgmt") {
                    out.push(format!("{dir}/{name}"));
                }
            }
        }
    }
    out.sort();
    out
}

/// Pid of a live process of the stack, from iceoryx2's node list.
pub fn pid_of(prefix: &str, instance: &str, kind: se3_core::msg::ProcessKind) -> Option<i32> {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::*;
    let cfg = se3_node::channel::iceoryx_config(Some(prefix)).ok()?;
    let want = se3_core::names::node_name_string(instance, kind);
    let mut pid = None;
    Node::<ipc::Service>::list(&cfg, |state| {
        if let NodeState::Alive(view) = &state
            && let Some(d) = view.details()
            && d.name().as_str() == want
        {
            pid = Some(d.process_id().value());
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    })
    .ok()?;
    pid
}

/// Polls `f` every 10 ms until it returns `Some` or `timeout` passes.
pub fn wait_for<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let start = Instant::now();
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if start.elapsed() > timeout {
            return None;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Whether a process is still there (not even a zombie of ours).
pub fn alive(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| {
            s.rsplit_once(')')
                .map(|(_, rest)| rest.trim_start().starts_with('Z'))
        })
        .is_some_and(|zombie| !zombie)
}

/// `se3 run` as a child process with a unique instance and prefix from `tag`;
/// stdout piped (the `--json` summary), stderr inherited.
pub fn spawn_se3_run(tag: &str, extra: &[&str]) -> std::process::Child {
    let dir = ensure_binaries();
    let name = unique(tag);
    Command::new(dir.join("se3"))
        .current_dir(workspace_dir())
        .arg("run")
        .args(["--instance", &name, "--iceoryx-prefix", &prefix_of(&name)])
        .args(extra)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("start se3 run")
}

/// Waits for the child and parses its `--json` summary (None if it printed none).
pub fn finish_se3_run(
    child: std::process::Child,
) -> (std::process::ExitStatus, Option<serde_json::Value>) {
    let out = child.wait_with_output().expect("wait for se3 run");
    let text = String::from_utf8_lossy(&out.stdout);
    let json = text
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok());
    (out.status, json)
}

/// Waits until every process of the stack is alive; their pids. Fails at once
/// if the launcher exits meanwhile.
pub fn wait_for_stack(
    launcher: &mut std::process::Child,
    tag: &str,
    timeout: Duration,
) -> Vec<(se3_core::msg::ProcessKind, i32)> {
    use se3_core::msg::ProcessKind as K;
    let name = unique(tag);
    let kinds = [K::Plant, K::Sensors, K::Estimator, K::Controller];
    wait_for(timeout, || {
        if let Ok(Some(status)) = launcher.try_wait() {
            panic!("se3 run exited before its stack came up: {status}");
        }
        kinds
            .iter()
            .map(|k| pid_of(&prefix_of(&name), &name, *k).map(|p| (*k, p)))
            .collect::<Option<Vec<_>>>()
    })
    .unwrap_or_else(|| panic!("the stack of {name} did not come up within {timeout:?}"))
}

/// The pids of a stack's processes, as [`wait_for_stack`] found them.
pub struct StackPids(pub Vec<(se3_core::msg::ProcessKind, i32)>);

impl StackPids {
    /// The pid of the process of `kind` (every stack process is there).
    pub fn of(&self, kind: se3_core::msg::ProcessKind) -> i32 {
        self.0
            .iter()
            .find(|(k, _)| *k == kind)
            .map(|(_, p)| *p)
            .unwrap_or_else(|| panic!("no {kind} in the stack"))
    }

    pub fn iter(&self) -> std::slice::Iter<'_, (se3_core::msg::ProcessKind, i32)> {
        self.0.iter()
    }
}

impl<'a> IntoIterator for &'a StackPids {
    type Item = &'a (se3_core::msg::ProcessKind, i32);
    type IntoIter = std::slice::Iter<'a, (se3_core::msg::ProcessKind, i32)>;

    fn into_iter(self) -> Self::IntoIter {
        self.0.iter()
    }
}

/// Sends a signal.
pub fn signal(pid: i32, sig: i32) {
    let status = Command::new("kill")
        .arg(format!("-{sig}"))
        .arg(pid.to_string())
        .status()
        .expect("run kill");
    assert!(status.success(), "kill -{sig} {pid} failed");
}

/// config/mavlink.toml for `duration_s`, the driver pointed at `tcpout:127.0.0.1:<port>`; `edit` edits
/// `[mavlink]`, `edit_file` the whole file.
pub fn mavlink_scenario(
    tag: &str,
    port: u16,
    duration_s: f64,
    edit: impl FnOnce(&mut toml::Table),
    edit_file: impl FnOnce(&mut toml::Table),
) -> PathBuf {
    let text = std::fs::read_to_string(config("mavlink.toml")).expect("config/mavlink.toml");
    let mut table: toml::Table = toml::from_str(&text).expect("toml");
    edit_file(&mut table);
    let sim = table
        .get_mut("sim")
        .and_then(toml::Value::as_table_mut)
        .expect("[sim]");
    sim.insert("duration_s".into(), toml::Value::Float(duration_s));
    let mav = table
        .get_mut("mavlink")
        .and_then(toml::Value::as_table_mut)
        .expect("[mavlink]");
    mav.insert(
        "transport".into(),
        toml::Value::String(format!("tcpout:127.0.0.1:{port}")),
    );
    edit(mav);
    write_config(tag, &toml::to_string(&table).expect("serialise"))
}
