//! The child processes of `se3 run`: found next to the launcher's own
//! executable (a driver: at its path), started with the resolved config,
//! watched, restarted ([`Children::respawn`]; a driver resumes the run with
//! `--resume`), and stopped.
//!
//! Each child leads a process group of its own, and is stopped as a group:
//! what a child started (a driver's wrapper script and its helpers) stops
//! with it. The groups are not the terminal's foreground group, so Ctrl-C
//! reaches the launcher only, which then stops every group itself.

#![allow(unsafe_code)] // `kill(2)` to send SIGINT; one call with a SAFETY note.

use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use se3_core::msg::ProcessKind;
use se3_node::config::PlantChoice;

/// The processes of the simulated stack, in start order (the plant last: it waits for the start anyway).
pub const STACK: [ProcessKind; 4] = [
    ProcessKind::Sensors,
    ProcessKind::Estimator,
    ProcessKind::Controller,
    ProcessKind::Plant,
];

/// The processes of a stack flying a driver (`stack.plant` not `sim`).
pub const DRIVER_STACK: [ProcessKind; 3] = [
    ProcessKind::Estimator,
    ProcessKind::Controller,
    ProcessKind::Driver,
];

/// The simulated stack flying missions (`reference.kind = "commander"`).
pub const MISSION_STACK: [ProcessKind; 5] = [
    ProcessKind::Sensors,
    ProcessKind::Estimator,
    ProcessKind::Commander,
    ProcessKind::Controller,
    ProcessKind::Plant,
];

/// A driver's stack flying missions.
pub const MISSION_DRIVER_STACK: [ProcessKind; 4] = [
    ProcessKind::Estimator,
    ProcessKind::Commander,
    ProcessKind::Controller,
    ProcessKind::Driver,
];

/// The MAVLink driver's executable (`stack.plant = "mavlink"`).
pub const MAVLINK_DRIVER: &str = "se3-mavlink";

/// The processes `se3 run` starts: the stack's, and the Zenoh bridge (`se3-bridge`)
/// last when the run has a `[bridge]` table.
pub fn stack_processes(plant: &PlantChoice, commander: bool, bridge: bool) -> Vec<ProcessKind> {
    let mut v = processes(plant, commander).to_vec();
    if bridge {
        v.push(ProcessKind::Bridge);
    }
    v
}

/// The directory of the running executable (where cargo puts every binary of the workspace).
pub fn own_bin_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot locate the running executable")?;
    exe.parent()
        .map(Path::to_path_buf)
        .context("the running executable has no directory")
}

/// Checks that every binary of the stack (with a commander) is in `dir`.
pub fn check_binaries(dir: &Path) -> Result<()> {
    check_binaries_for(dir, &PlantChoice::Sim, &MISSION_STACK)
}

/// Checks that the binary of every process of `kinds` (a stack flying `plant`) exists.
pub fn check_binaries_for(dir: &Path, plant: &PlantChoice, kinds: &[ProcessKind]) -> Result<()> {
    if let PlantChoice::Driver(path) = plant {
        if !path.is_file() {
            bail!(
                "stack.plant = {:?}: no such driver executable (give the path of a binary written with the driver kit, \
                 or \"sim\" / \"mavlink\")",
                path.display()
            );
        }
        let mode = std::fs::metadata(path)
            .with_context(|| format!("stack.plant = {:?}", path.display()))?
            .permissions()
            .mode();
        if mode & 0o111 == 0 {
            bail!(
                "stack.plant = {:?}: the driver is not executable (mode {:o}; chmod +x it)",
                path.display(),
                mode & 0o7777
            );
        }
    }
    let missing: Vec<_> = kinds
        .iter()
        .filter(|k| **k != ProcessKind::Driver || *plant == PlantChoice::Mavlink)
        .map(|k| executable(plant, *k))
        .filter(|exe| !dir.join(exe).is_file())
        .map(|p| p.display().to_string())
        .collect();
    if !missing.is_empty() {
        bail!(
            "cannot find {} in {}: build the whole workspace first (`cargo build --release`, which builds every \
             binary of the stack next to `se3`)",
            missing.join(", "),
            dir.display()
        );
    }
    Ok(())
}

/// When `se3` itself was started by `cargo run` (which builds only the `se3`
/// binary), builds the stack's binaries of the same profile first, so that
/// `cargo run --release -p se3-tools -- run` works on a fresh clone. Cargo has
/// released its lock by then; an up-to-date build takes well under a second.
/// Failures are left to [`check_binaries`] to report.
pub fn build_if_run_by_cargo(bin_dir: &Path) {
    let (Some(cargo), Some(manifest_dir)) = (
        std::env::var_os("CARGO"),
        std::env::var_os("CARGO_MANIFEST_DIR"),
    ) else {
        return;
    };
    // `cargo run -p se3-tools` sets this; a test of another package that starts `se3` does not.
    if std::env::var("CARGO_PKG_NAME").ok().as_deref() != Some(env!("CARGO_PKG_NAME")) {
        return;
    }
    let release = bin_dir.file_name().is_some_and(|n| n == "release");
    let mut cmd = Command::new(cargo);
    cmd.current_dir(manifest_dir)
        .args(["build", "--quiet", "--bins"]);
    if release {
        cmd.arg("--release");
    }
    for p in ["se3-plant", "se3-estimator", "se3-controller"] {
        cmd.args(["-p", p]);
    }
    tracing::info!("started by cargo: building the stack's binaries");
    if let Err(e) = cmd.status() {
        tracing::warn!("cannot run cargo to build the stack: {e}");
    }
}

/// "exit code 3" / "killed by signal 9 (SIGKILL)".
pub fn describe(status: &ExitStatus) -> String {
    if let Some(code) = status.code() {
        format!("exit code {code}")
    } else if let Some(sig) = status.signal() {
        let name = match sig {
            libc::SIGKILL => " (SIGKILL)",
            libc::SIGTERM => " (SIGTERM)",
            libc::SIGINT => " (SIGINT)",
            libc::SIGSEGV => " (SIGSEGV)",
            libc::SIGABRT => " (SIGABRT)",
            _ => "",
        };
        format!("killed by signal {sig}{name}")
    } else {
        "unknown status".to_string()
    }
}

/// Sends `signal` to `pid`; false if the process is gone.
pub fn send_signal(pid: u32, signal: i32) -> bool {
    // SAFETY: kill(2) takes plain integers and touches no memory of ours.
    unsafe { libc::kill(pid as libc::pid_t, signal) == 0 }
}

/// Sends `signal` to every process of the group `pgid` (a child started by
/// [`Launch`] leads its own, `pgid` = its pid); false if the group is empty.
pub fn signal_group(pgid: u32, signal: i32) -> bool {
    // A pgid of 0 or 1 would address our own group or every process: never.
    pgid > 1 && send_signal(0u32.wrapping_sub(pgid), signal)
}

/// The processes `se3 run` starts for `plant` (`commander`: a mission stack), in start order.
pub fn processes(plant: &PlantChoice, commander: bool) -> &'static [ProcessKind] {
    match (plant, commander) {
        (PlantChoice::Sim, false) => &STACK,
        (PlantChoice::Sim, true) => &MISSION_STACK,
        (PlantChoice::Mavlink | PlantChoice::Driver(_), false) => &DRIVER_STACK,
        (PlantChoice::Mavlink | PlantChoice::Driver(_), true) => &MISSION_DRIVER_STACK,
    }
}

/// The process that stands for the vehicle: `se3-plant`, or the driver.
pub fn vehicle(plant: &PlantChoice) -> ProcessKind {
    match plant {
        PlantChoice::Sim => ProcessKind::Plant,
        PlantChoice::Mavlink | PlantChoice::Driver(_) => ProcessKind::Driver,
    }
}

/// The executable of `kind` (relative to the launcher's directory unless a driver path).
fn executable(plant: &PlantChoice, kind: ProcessKind) -> PathBuf {
    match (kind, plant) {
        (ProcessKind::Driver, PlantChoice::Driver(path)) => path.clone(),
        (ProcessKind::Driver, _) => PathBuf::from(MAVLINK_DRIVER),
        _ => PathBuf::from(kind.executable()),
    }
}

/// One child.
pub struct ChildProcess {
    pub kind: ProcessKind,
    pub child: Child,
    pub exit: Option<ExitStatus>,
    /// The exit was asked for (the launcher stopped it).
    pub stopped_by_us: bool,
    /// It did not stop within the grace of [`Children::stop`] and was killed.
    pub killed: bool,
}

/// How to start the children.
#[derive(Clone, Debug)]
pub struct Launch {
    pub bin_dir: PathBuf,
    pub config: PathBuf,
    pub lockstep: bool,
    pub busy_poll: bool,
    /// Pin every child to this CPU.
    pub cpu: Option<usize>,
    /// What flies (`stack.plant`).
    pub plant: PlantChoice,
    /// A driver's own arguments (`stack.plant_args`).
    pub plant_args: Vec<String>,
    /// Where a driver that may be restarted keeps its tick epoch
    /// (`--epoch-file`; `None`: the driver is never restarted).
    pub epoch_file: Option<PathBuf>,
    /// The children log errors only, unless `SE3_LOG` is set.
    pub quiet: bool,
    /// A mission stack: `se3-commander` too.
    pub commander: bool,
    /// The Zenoh bridge too (`se3-bridge serve`).
    pub bridge: bool,
}

/// The epoch file of a run's driver: next to its resolved config.
pub fn epoch_file_for(config: &Path) -> PathBuf {
    config.with_extension("driver-epoch")
}

impl Launch {
    /// The command line of `kind` (also what `se3 driver-check` starts its driver
    /// with). `resume`: a driver restarted mid-run, with the newest tick recorded
    /// without a gap (`--resume --recorded-tick N` instead of `--wait-for-start`: the
    /// start was sent before it existed).
    pub fn command(&self, kind: ProcessKind, resume: Option<Option<u64>>) -> Command {
        // `join` keeps an absolute driver path as it is.
        let mut cmd = Command::new(self.bin_dir.join(executable(&self.plant, kind)));
        if kind == ProcessKind::Bridge {
            cmd.arg("serve");
        }
        cmd.arg("--config")
            .arg(&self.config)
            .arg("--die-with-parent");
        cmd.arg(if self.lockstep {
            "--lockstep"
        } else {
            "--realtime"
        });
        if self.busy_poll {
            cmd.arg("--busy-poll");
        }
        if let Some(cpu) = self.cpu {
            cmd.arg("--cpu").arg(cpu.to_string());
        }
        let driver = kind == ProcessKind::Driver;
        match resume {
            Some(recorded) if driver => {
                cmd.arg("--resume");
                if let Some(tick) = recorded {
                    cmd.arg("--recorded-tick").arg(tick.to_string());
                }
            }
            _ if kind == vehicle(&self.plant) => {
                cmd.arg("--wait-for-start");
            }
            _ => {}
        }
        if driver {
            if let Some(file) = &self.epoch_file {
                cmd.arg("--epoch-file").arg(file);
            }
            cmd.args(&self.plant_args);
        }
        if self.quiet && std::env::var_os("SE3_LOG").is_none() {
            cmd.env("SE3_LOG", "error");
        }
        cmd.stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            // Its own process group: stopped as a whole (see the module doc).
            .process_group(0);
        cmd
    }

    /// The path `kind` is started from (for error messages).
    fn program(&self, kind: ProcessKind) -> PathBuf {
        self.bin_dir.join(executable(&self.plant, kind))
    }
}

/// The running stack.
pub struct Children {
    pub list: Vec<ChildProcess>,
    launch: Launch,
    /// Restarts so far, per process: (old pid, how it ended).
    pub restarts: Vec<(ProcessKind, u32, String)>,
}

impl Children {
    /// Starts the processes of the stack flying `launch.plant`. Each dies with the
    /// launcher (`PR_SET_PDEATHSIG`).
    pub fn spawn(launch: &Launch) -> Result<Self> {
        let kinds = stack_processes(&launch.plant, launch.commander, launch.bridge);
        check_binaries_for(&launch.bin_dir, &launch.plant, &kinds)?;
        Self::spawn_only(launch, &kinds)
    }

    /// Starts only `kinds` (`se3 driver-check` starts the driver and plays the rest
    /// of the stack itself), with their command lines from `launch`.
    pub fn spawn_only(launch: &Launch, kinds: &[ProcessKind]) -> Result<Self> {
        let mut out = Self {
            list: Vec::new(),
            launch: launch.clone(),
            restarts: Vec::new(),
        };
        for &kind in kinds {
            let child = match launch.command(kind, None).spawn() {
                Ok(c) => c,
                Err(e) => {
                    out.stop(Duration::from_secs(1));
                    return Err(e).with_context(|| {
                        format!(
                            "cannot start {} ({})",
                            kind.executable(),
                            launch.program(kind).display()
                        )
                    });
                }
            };
            tracing::debug!(process = kind.executable(), pid = child.id(), "started");
            out.list.push(ChildProcess {
                kind,
                child,
                exit: None,
                stopped_by_us: false,
                killed: false,
            });
        }
        Ok(out)
    }

    /// Starts `kind` again after it exited (the restart policy); returns the
    /// new pid. A driver resumes the run: `recorded_tick` is the newest tick
    /// the launcher has recorded without a gap.
    pub fn respawn(&mut self, kind: ProcessKind, recorded_tick: Option<u64>) -> Result<u32> {
        if kind == ProcessKind::Driver && self.launch.epoch_file.is_none() {
            bail!("the driver cannot be restarted: it was started without --epoch-file");
        }
        let slot = self
            .list
            .iter_mut()
            .find(|c| c.kind == kind)
            .context("no such child")?;
        let old = (
            slot.child.id(),
            slot.exit
                .as_ref()
                .map_or_else(|| "running".to_string(), describe),
        );
        // What the dead child left in its group goes with it.
        signal_group(old.0, libc::SIGKILL);
        let resume = (kind == ProcessKind::Driver).then_some(recorded_tick);
        let child = self.launch.command(kind, resume).spawn().with_context(|| {
            format!(
                "cannot restart {} ({})",
                kind.executable(),
                self.launch.program(kind).display()
            )
        })?;
        let pid = child.id();
        *slot = ChildProcess {
            kind,
            child,
            exit: None,
            stopped_by_us: false,
            killed: false,
        };
        self.restarts.push((kind, old.0, old.1));
        Ok(pid)
    }

    /// How often `kind` was restarted.
    pub fn restart_count(&self, kind: ProcessKind) -> u32 {
        self.restarts.iter().filter(|(k, _, _)| *k == kind).count() as u32
    }

    /// Children that exited since the last call, with their status.
    pub fn poll_exits(&mut self) -> Vec<(ProcessKind, ExitStatus, bool)> {
        let mut out = Vec::new();
        for c in &mut self.list {
            if c.exit.is_none()
                && let Ok(Some(status)) = c.child.try_wait()
            {
                c.exit = Some(status);
                out.push((c.kind, status, c.stopped_by_us));
            }
        }
        out
    }

    pub fn all_exited(&self) -> bool {
        self.list.iter().all(|c| c.exit.is_some())
    }

    pub fn pids(&self) -> Vec<(ProcessKind, u32)> {
        self.list.iter().map(|c| (c.kind, c.child.id())).collect()
    }

    /// SIGINT to every running child's process group, up to `grace` for the
    /// children to exit, then SIGKILL; then SIGKILL to what is left of every
    /// group (what a child started and left behind).
    pub fn stop(&mut self, grace: Duration) -> Vec<(ProcessKind, ExitStatus, bool)> {
        for c in &mut self.list {
            if c.exit.is_none() {
                c.stopped_by_us = true;
                signal_group(c.child.id(), libc::SIGINT);
            }
        }
        let start = Instant::now();
        let mut exits = Vec::new();
        while !self.all_exited() && start.elapsed() < grace {
            exits.extend(self.poll_exits());
            std::thread::sleep(Duration::from_millis(5));
        }
        for c in &mut self.list {
            if c.exit.is_none() {
                tracing::warn!(
                    "{} did not stop within {grace:?}: killing it",
                    c.kind.executable()
                );
                signal_group(c.child.id(), libc::SIGKILL);
                let _ = c.child.kill();
                c.killed = true;
                if let Ok(status) = c.child.wait() {
                    c.exit = Some(status);
                    exits.push((c.kind, status, true));
                }
            }
        }
        self.kill_leftovers();
        exits
    }

    /// SIGKILL to the process group of every child (all exited by now):
    /// grandchildren they left behind. A group lives on while any member
    /// does, so its id cannot have been reused by an unrelated process.
    fn kill_leftovers(&self) {
        for c in &self.list {
            if signal_group(c.child.id(), libc::SIGKILL) {
                tracing::warn!(
                    "{} left processes behind in its group {}: killed them",
                    c.kind.executable(),
                    c.child.id()
                );
            }
        }
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        if !self.all_exited() {
            self.stop(Duration::from_secs(1));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exit_statuses_are_described_with_their_signal() {
        assert_eq!(describe(&ExitStatus::from_raw(3 << 8)), "exit code 3");
        assert_eq!(
            describe(&ExitStatus::from_raw(9)),
            "killed by signal 9 (SIGKILL)"
        );
    }

    fn args(cmd: &Command) -> Vec<String> {
        cmd.get_args()
            .map(|a| a.to_string_lossy().to_string())
            .collect()
    }

    #[test]
    fn the_bridge_is_started_last_with_its_serve_command() {
        let kinds = stack_processes(&PlantChoice::Sim, true, true);
        assert_eq!(kinds.last(), Some(&ProcessKind::Bridge));
        assert_eq!(&kinds[..kinds.len() - 1], &MISSION_STACK);
        assert!(!stack_processes(&PlantChoice::Sim, false, false).contains(&ProcessKind::Bridge));
        let launch = Launch {
            bin_dir: PathBuf::from("/bin"),
            config: PathBuf::from("/tmp/se3-run-x-1.toml"),
            lockstep: false,
            busy_poll: false,
            cpu: None,
            plant: PlantChoice::Sim,
            plant_args: vec![],
            epoch_file: None,
            quiet: false,
            commander: true,
            bridge: true,
        };
        let cmd = launch.command(ProcessKind::Bridge, None);
        assert_eq!(cmd.get_program(), "/bin/se3-bridge");
        let a = args(&cmd);
        assert_eq!(a[0], "serve", "{a:?}");
        assert!(
            a.contains(&"--config".to_string()) && !a.contains(&"--wait-for-start".to_string())
        );
    }

    #[test]
    fn a_restarted_driver_resumes_instead_of_waiting_for_the_start() {
        let launch = Launch {
            bin_dir: PathBuf::from("/bin"),
            config: PathBuf::from("/tmp/se3-run-x-1.toml"),
            lockstep: true,
            busy_poll: false,
            cpu: None,
            plant: PlantChoice::Mavlink,
            plant_args: vec!["--extra".into()],
            epoch_file: Some(epoch_file_for(Path::new("/tmp/se3-run-x-1.toml"))),
            quiet: false,
            commander: false,
            bridge: false,
        };
        let first = args(&launch.command(ProcessKind::Driver, None));
        assert!(first.contains(&"--wait-for-start".to_string()), "{first:?}");
        assert!(!first.contains(&"--resume".to_string()));
        let again = args(&launch.command(ProcessKind::Driver, Some(Some(1234))));
        assert!(
            !again.contains(&"--wait-for-start".to_string()),
            "{again:?}"
        );
        let tail: Vec<&str> = again
            .iter()
            .map(String::as_str)
            .skip_while(|a| *a != "--resume")
            .collect();
        assert_eq!(
            tail,
            [
                "--resume",
                "--recorded-tick",
                "1234",
                "--epoch-file",
                "/tmp/se3-run-x-1.driver-epoch",
                "--extra"
            ]
        );
        // The others never get the driver's options.
        let est = args(&launch.command(ProcessKind::Estimator, None));
        assert!(
            !est.iter()
                .any(|a| a.contains("epoch") || a == "--wait-for-start"),
            "{est:?}"
        );
    }

    #[test]
    fn missing_binaries_are_named() {
        let dir = std::env::temp_dir().join(format!("se3-empty-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let err = check_binaries(&dir).expect_err("empty dir");
        assert!(err.to_string().contains("se3-plant"), "{err}");
        assert!(err.to_string().contains("cargo build --release"), "{err}");
        let _ = std::fs::remove_dir(&dir);
    }
}
