//! `se3 run`: the multi-process launcher. One run is one [`Stack`], in phases:
//!
//! 1. [`Stack::start`]: resolves and validates the whole scenario ([`resolve`]) and
//!    runs the preflight of `se3 sim` (feasibility, Remark 11) before anything
//!    starts; cleans up what dead processes of earlier runs left in shared memory
//!    (iceoryx2 dead-node cleanup) and refuses to start if the instance is live;
//!    writes the resolved config to a temp file and starts `se3-sensors`,
//!    `se3-estimator`, `se3-controller` and `se3-plant` (or a driver) from the
//!    directory of its own executable ([`children`]).
//! 2. [`Stack::connect`]: waits until every process reported and every service is
//!    connected.
//! 3. [`Stack::fly`]: sends `Start` to the vehicle, records truth, estimate and
//!    command ([`recorder`]), prints a status line once a second (sim time, tracking
//!    error, loop rate, late ticks), until the last tick is recorded, Ctrl-C (within
//!    a second), or a child dies (reported by name with its exit status; the exit
//!    code is non-zero) and is not restarted ([`supervisor`]).
//! 4. [`Stack::stop`]: stops the children and finishes the recording.
//! 5. [`Stack::summarise`]: the summary from the records ([`summary::summarise`]),
//!    judged ([`verdict`]). [`main`] then writes the CSV (the columns of `se3 sim`,
//!    then the stack's; the file is opened before anything starts) and prints the
//!    summary: the keys of `se3 sim` plus the stack's ([`RunSummary`]).
//!
//! `se3 latency` flies the same [`Stack`] (through [`launch_with`]); `se3
//! driver-check` starts its driver with the same [`children::Children`] and plays
//! the rest of the stack itself.
//!
//! Wall-clock limits: no first tick within `stack.startup_timeout_ms` of
//! starting the processes, or no new tick for `stack.silence_timeout_ms`
//! (realtime: or the run that far past its duration) stops the run.
//!
//! Exit codes: 0 done; 4 a child died or refused to start; 5 the stack did
//! not connect or the vehicle never ticked; 6 the flight failed (a line in
//! `failures`: missing ticks, rejected messages, a runaway state, a silent
//! vehicle, ...); 7 the CSV could not be written (the summary is still
//! printed); 130 stopped by SIGINT, SIGTERM or SIGHUP. Configuration errors
//! are returned as errors (the `se3` binary exits with 2).

pub mod children;
pub(crate) mod live;
pub mod recorder;
pub mod resolve;
pub mod summary;
pub mod supervisor;
pub mod verdict;
mod watch;

use std::collections::HashMap;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use children::{Children, Launch};
use iceoryx2::prelude::ipc;
use recorder::{EXTRA_CSV_HEADER, Recorder};
use resolve::{Overrides, Resolved};
use se3_core::msg::{ControlCommand, Mode, ProcessKind, RunControl};
use se3_node::config::PlantChoice;
use se3_node::ports::PeerWatch;
use se3_node::{channel, logging, shm};
use summary::{ProcessRecord, RunRecord};
pub use summary::{ProcessReport, RunSummary};

use crate::cli::{self, ScenarioArgs};
use crate::metrics::CSV_HEADER;
use crate::sim::Loop;

/// Longest run the recorder keeps in memory, ticks.
pub const MAX_RECORDED_TICKS: u64 = 1_800_000;

/// Exit code: a child died (or refused to start) during the run.
pub const EXIT_CHILD_DIED: i32 = 4;
/// Exit code: the stack did not connect within the startup timeout.
pub const EXIT_NOT_CONNECTED: i32 = 5;
/// Exit code: the flight failed (see [`verdict`]; the reasons are in `failures`).
pub const EXIT_FLIGHT_FAILED: i32 = 6;
/// Exit code: the run's output (`--csv`) could not be written.
pub const EXIT_OUTPUT_FAILED: i32 = 7;
/// Exit code: stopped by SIGINT, SIGTERM or SIGHUP.
pub const EXIT_INTERRUPTED: i32 = 130;

/// Realtime control rates above this are flagged before the run: the loop's
/// end-to-end latency on a shared 2-vCPU VM is 60–300 µs (README, latency),
/// so at a shorter period most ticks are bound to miss their command, Hz.
pub const REALTIME_RATE_WARNING_HZ: f64 = 2000.0;

/// `se3 run [--config FILE] [--duration S] [--lockstep] [--seed N] [--csv FILE] [--json] [--instance NAME]`.
#[derive(Clone, Debug, clap::Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Lockstep clock: the plant advances only when the command of the last tick arrived
    /// (as fast as the processes allow, deterministic).
    #[arg(long, conflicts_with = "realtime")]
    pub lockstep: bool,
    /// Realtime clock (default): the plant ticks every period on the wall clock.
    #[arg(long)]
    pub realtime: bool,
    /// Seed of the sensor noise (default 0).
    #[arg(long, value_name = "N")]
    pub seed: Option<u64>,
    /// Write every tick as CSV (the columns of `se3 sim`, then the stack's).
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Stack instance: services `se3/<instance>/...` (default: stack.instance, `default`).
    #[arg(long, value_name = "NAME")]
    pub instance: Option<String>,
    /// iceoryx2 file prefix (isolates a stack completely; default: iceoryx2's).
    #[arg(long, value_name = "PREFIX")]
    pub iceoryx_prefix: Option<String>,
    /// Realtime: the processes poll their inputs (yielding between polls) instead of
    /// sleeping: lower latency, 100 % CPU per process, unpinned. (In lockstep they
    /// poll their pipeline inputs anyway and hand the stack's one CPU over by yielding.)
    #[arg(long)]
    pub busy_poll: bool,
    /// Restart a dead sensors, estimator or controller process up to N times, with
    /// back-off (short for `[supervisor] policy = "on_failure"`, `max_restarts = N`;
    /// default 0: the `[supervisor]` table decides, by default a dead child stops the run).
    /// The vehicle is not: se3-plant never, a resumable driver only when named
    /// (`[supervisor.per_process] driver = "on_failure"`).
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub restart: u32,
    /// What flies: `sim` (se3-plant + se3-sensors), `mavlink` (the se3-mavlink driver),
    /// or the path of a driver executable (default: stack.plant, `sim`).
    #[arg(long, value_name = "sim|mavlink|PATH")]
    pub plant: Option<String>,
    /// Fly a mission (TOML: take-off height, waypoints, speeds, holds, landing; see
    /// config/mission.toml) with se3-commander: from the ground, landed and disarmed, on a
    /// ground plane; requests from `se3 cmd` are answered while it flies.
    #[arg(long, value_name = "FILE")]
    pub mission: Option<PathBuf>,
    /// Bridge the stack onto Zenoh with se3-bridge (TOML: its `[bridge]` table — telemetry
    /// rates, requests, link loss, Zenoh's own config file; see docs/bridge.md).
    #[arg(long, value_name = "FILE")]
    pub bridge: Option<PathBuf>,
    /// Directory of the stack's binaries (default: next to this executable).
    #[arg(long, value_name = "DIR", hide = true)]
    pub bin_dir: Option<PathBuf>,
    /// `--record`, `--foxglove`.
    #[command(flatten)]
    pub record: crate::record::RunRecordArgs,
    /// No status line, and the children log errors only (unless `SE3_LOG` says
    /// otherwise): for callers that fly many runs (`se3 montecarlo --stack`).
    #[arg(skip)]
    pub quiet: bool,
}

/// A finished `se3 run`.
pub struct RunOutcome {
    pub summary: RunSummary,
    pub records: Vec<crate::metrics::TickRecord>,
    pub extra: Vec<recorder::ExtraRecord>,
    pub exit_code: i32,
    pub preflight_warning: Option<String>,
}

impl RunOutcome {
    /// Writes the CSV: the 24 columns of `se3 sim`, then [`EXTRA_CSV_HEADER`].
    pub fn write_csv(&self, path: &std::path::Path) -> Result<()> {
        CsvOut::create(path)?.write(self)
    }
}

/// The `--csv` file, created (and its header written) before the run, so a
/// path that cannot be written is refused before anything flies.
pub struct CsvOut {
    path: PathBuf,
    file: std::io::BufWriter<std::fs::File>,
}

impl CsvOut {
    /// Creates the file and writes the header through to it (`/dev/full`
    /// fails here, not after the flight).
    pub fn create(path: &std::path::Path) -> Result<Self> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("cannot create CSV file {}", path.display()))?;
        let mut out = Self {
            path: path.to_path_buf(),
            file: std::io::BufWriter::new(file),
        };
        writeln!(out.file, "{CSV_HEADER},{EXTRA_CSV_HEADER}")
            .and_then(|()| out.file.flush())
            .with_context(|| format!("cannot write CSV file {}", path.display()))?;
        Ok(out)
    }

    /// Writes the rows and checks that they reached the file at the path
    /// (not a file removed, with its directory, during the run).
    pub fn write(mut self, outcome: &RunOutcome) -> Result<()> {
        use std::os::unix::fs::MetadataExt;
        let path = self.path.display().to_string();
        for (r, e) in outcome.records.iter().zip(&outcome.extra) {
            writeln!(self.file, "{},{}", r.csv_line(), e.csv_fields())
                .with_context(|| format!("cannot write CSV file {path}"))?;
        }
        let file = self
            .file
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("cannot write CSV file {path}"))?;
        let written = file
            .metadata()
            .with_context(|| format!("cannot check CSV file {path}"))?;
        if written.is_file() {
            // Where the disk is full, delayed writes fail here.
            file.sync_data()
                .with_context(|| format!("cannot write CSV file {path}"))?;
        }
        match std::fs::metadata(&self.path) {
            Ok(m) if (m.dev(), m.ino()) == (written.dev(), written.ino()) => Ok(()),
            _ => anyhow::bail!(
                "CSV file {path} was removed or replaced during the run: its rows are lost"
            ),
        }
    }
}

/// `se3 run`: opens the output, runs (`shutdown`: set by a stop signal),
/// writes, prints; returns the exit code.
pub fn main(args: RunArgs, shutdown: &AtomicBool) -> Result<i32> {
    // A path that cannot be written is refused before anything flies.
    let csv = args.csv.as_deref().map(CsvOut::create).transpose()?;
    let mut outcome = launch(&args, shutdown)?;
    if let Some(csv) = csv
        && let Err(e) = csv.write(&outcome)
    {
        tracing::error!("{e:#}");
        outcome.summary.failures.push(format!("{e:#}"));
        if outcome.exit_code == 0 {
            outcome.exit_code = EXIT_OUTPUT_FAILED;
        }
    }
    for f in &outcome.summary.failures {
        eprintln!("se3 run: {f}");
    }
    // The run's own exit code stands even when no one reads the summary any more.
    if let Err(e) = print_summary(&outcome.summary, args.json) {
        if !cli::is_broken_pipe(&e) {
            return Err(e);
        }
        tracing::warn!("stdout was closed: the summary was not printed");
    }
    Ok(outcome.exit_code)
}

/// The summary on stdout: one JSON object, or `key value` lines and the processes.
fn print_summary(summary: &RunSummary, json: bool) -> Result<()> {
    if json {
        crate::outln!("{}", serde_json::to_string(summary)?)?;
        return Ok(());
    }
    let mut v = serde_json::to_value(summary)?;
    if let Some(m) = v.as_object_mut() {
        m.remove("processes");
    }
    cli::print_human(
        &format!(
            "se3 run: {} clock, instance {}",
            summary.clock, summary.instance
        ),
        &v,
    )?;
    crate::outln!("processes")?;
    for (name, report) in &summary.processes {
        crate::outln!("  {name:<16} {report}")?;
    }
    Ok(())
}

/// Runs the stack once (the library entry point: tests call it directly).
pub fn launch(args: &RunArgs, shutdown: &AtomicBool) -> Result<RunOutcome> {
    launch_with(args, None, shutdown)
}

/// As [`launch`], with a `[latency]` table for the children (`se3 latency`:
/// wait strategy, scheduling, timing logs, injected delay).
pub fn launch_with(
    args: &RunArgs,
    latency: Option<&se3_node::latency::LatencyConfig>,
    shutdown: &AtomicBool,
) -> Result<RunOutcome> {
    let mut stack = Stack::start(args, latency)?;
    if stack.connect(shutdown)? {
        stack.fly(shutdown)?;
    }
    stack.stop()?;
    stack.summarise()
}

/// What a run is, decided before anything is spawned: the resolved scenario, the
/// in-process loop's preflight (feasibility, Remark 11), the limits and warnings, the
/// binaries and the supervisor. Nothing to stop yet: a stop signal ends the process.
struct Plan {
    resolved: Resolved,
    lp: Loop,
    last_tick: u64,
    duration_s: f64,
    warnings: Vec<String>,
    preflight_warning: Option<String>,
    instance: String,
    bin_dir: PathBuf,
    plant: PlantChoice,
    processes: Vec<ProcessKind>,
    vehicle: ProcessKind,
    supervisor: supervisor::Supervisor,
    lockstep: bool,
    quiet: bool,
    /// The CPU every child is pinned to.
    cpu: Option<usize>,
    /// A mission stack (`reference.kind = "commander"`): `se3-commander` flies it.
    commander: bool,
    /// A `[bridge]` table: `se3-bridge` too.
    bridge: bool,
}

impl Plan {
    /// The first phase of a run: plan and preflight.
    fn new(args: &RunArgs, latency: Option<&se3_node::latency::LatencyConfig>) -> Result<Self> {
        let overrides = Overrides {
            seed: args.seed,
            instance: args.instance.clone(),
            iceoryx_prefix: args.iceoryx_prefix.clone(),
            plant: args.plant.clone(),
            mission: args.mission.clone(),
            bridge: args.bridge.clone(),
        };
        let mut resolved: Resolved = resolve::resolve(&args.scenario, &overrides)?;
        if let Some(l) = latency {
            resolved.table.insert(
                "latency".to_string(),
                toml::Value::try_from(l).context("cannot serialise [latency]")?,
            );
        }
        // Limits first: the preflight below samples the reference over the whole run.
        let rate_hz = resolved.scenario.sim.control_rate_hz;
        let duration_s = resolved.scenario.sim.duration_s;
        let last_tick = (duration_s / resolved.scenario.control_period_s()).round();
        // The recorder keeps every tick in memory (about 650 bytes each).
        if last_tick.is_nan() || last_tick > MAX_RECORDED_TICKS as f64 {
            anyhow::bail!(
                "sim.duration_s = {duration_s} s at sim.control_rate_hz = {rate_hz} is {last_tick} ticks; se3 run records \
                 at most {MAX_RECORDED_TICKS} ticks (1 h at 500 Hz)"
            );
        }
        let last_tick = last_tick as u64;
        let mut warnings = Vec::new();
        if !args.lockstep && rate_hz > REALTIME_RATE_WARNING_HZ {
            warnings.push(format!(
                "sim.control_rate_hz = {rate_hz} in realtime is a {:.0} µs period, shorter than the loop's end-to-end \
                 latency on a shared machine (60–300 µs): most ticks are bound to miss their command (fly it with \
                 --lockstep, or below {REALTIME_RATE_WARNING_HZ} Hz)",
                1e6 / rate_hz
            ));
        }
        let lp = Loop::new(&resolved.scenario)?;
        if let Some(w) = &lp.preflight.warning {
            tracing::warn!("{w}");
        }
        for w in &warnings {
            tracing::warn!("{w}");
        }
        let preflight_warning = lp.preflight.warning.clone();
        let instance = resolved.stack.instance.clone();
        let bin_dir = match &args.bin_dir {
            Some(d) => d.clone(),
            None => children::own_bin_dir()?,
        };
        children::build_if_run_by_cargo(&bin_dir);
        // A relative driver path is relative to where `se3 run` was started.
        let plant = match &resolved.stack.plant {
            PlantChoice::Driver(p) => PlantChoice::Driver(
                std::path::absolute(p)
                    .with_context(|| format!("stack.plant = {:?}", p.display()))?,
            ),
            other => other.clone(),
        };
        let commander = resolved.scenario.reference.is_commanded();
        let bridge = resolved.scenario.bridge.is_some();
        let processes = children::stack_processes(&plant, commander, bridge);
        children::check_binaries_for(&bin_dir, &plant, &processes)?;
        let supervisor = resolved
            .scenario
            .supervisor
            .validate(args.restart, &plant)
            .context("invalid [supervisor]")?;
        if plant != PlantChoice::Sim && resolved.passthrough() {
            anyhow::bail!(
                "estimator.kind = \"passthrough\" forwards the simulator's truth; with stack.plant = {:?} set estimator.kind = \"filter\"",
                resolved.stack.plant
            );
        }
        let lockstep = args.lockstep;
        // Spinning processes must not share a CPU in realtime: no pinning with --busy-poll
        // there. In lockstep one process works at a time, and pollers that yield hand the
        // one CPU over without a wake-up.
        let cpu = if args.busy_poll && !lockstep {
            None
        } else {
            resolved.stack.cpu_for(lockstep)
        };
        Ok(Self {
            lp,
            last_tick,
            duration_s,
            warnings,
            preflight_warning,
            instance,
            bin_dir,
            processes,
            commander,
            bridge,
            vehicle: children::vehicle(&plant),
            plant,
            supervisor,
            lockstep,
            quiet: args.quiet,
            cpu,
            resolved,
        })
    }

    fn clock(&self) -> &'static str {
        if self.lockstep {
            "lockstep"
        } else {
            "realtime"
        }
    }
}

/// How a run is ending: its failures, the children that died on their own, the exit code.
#[derive(Default)]
struct Ending {
    failures: Vec<String>,
    unexpected: HashMap<ProcessKind, String>,
    exit_code: i32,
}

impl Ending {
    fn fail(&mut self, why: String, exit_code: i32) {
        self.failures.push(why);
        self.exit_code = exit_code;
    }
}

/// One run of the stack, in phases: [`Stack::start`] (plan and preflight, then the
/// launcher's node, recorder and ports, and the children spawned), [`Stack::connect`],
/// [`Stack::fly`], [`Stack::stop`], [`Stack::summarise`]. Dropped on any way out, it
/// stops the children first and removes the run's iceoryx2 domain last.
pub struct Stack {
    // Fields drop in this order: the children before the launcher's ports and node,
    // the domain's management file after every iceoryx2 object.
    kids: Children,
    _run_files: resolve::RunFiles,
    control_out: se3_node::ports::Outlet<ipc::Service, RunControl>,
    channels: watch::Connections,
    recording: Option<crate::record::Recording>,
    recording_report: Option<crate::record::RecordingReport>,
    rec: Recorder<ipc::Service>,
    peers: PeerWatch,
    node: iceoryx2::node::Node<ipc::Service>,
    _domain: watch::DomainCleanup,
    plan: Plan,
    ending: Ending,
    heartbeat: watch::HeartbeatWatch,
    /// Every process reported and every stream is connected.
    connected: bool,
    /// The vehicle publishes no truth (a real vehicle): the estimate is recorded in its place.
    truth_from_estimate: bool,
    /// When the children were spawned (the connect phase began).
    spawned_at: Instant,
    /// When the `Start` went out (else when the connect phase ended), and the flight's wall time.
    wall_start: Instant,
    wall_s: f64,
    /// What each child used while flying (CPU time, context switches).
    used_flying: HashMap<ProcessKind, live::Usage>,
}

impl Stack {
    /// Plans and preflights the run, opens the launcher's node, recorder and ports
    /// (cleaning up after earlier runs, refusing a live instance), writes the resolved
    /// config and spawns the children. From here on a stop signal sets the shutdown
    /// flag the later phases watch instead of ending the process.
    pub fn start(
        args: &RunArgs,
        latency: Option<&se3_node::latency::LatencyConfig>,
    ) -> Result<Self> {
        logging::quiet_iceoryx_logs();
        let plan = Plan::new(args, latency)?;
        se3_node::process::defer_stop();
        resolve::remove_stale_run_files();
        let instance = &plan.instance;
        let domain = watch::DomainCleanup(plan.resolved.stack.iceoryx_prefix.clone());
        let iox = channel::iceoryx_config(plan.resolved.stack.iceoryx_prefix.as_deref())?;
        let node = channel::create_node::<ipc::Service>(&iox, instance, ProcessKind::Launcher)?;
        // Clean up what killed processes of an earlier run left behind, and refuse a live instance.
        let mut peers = PeerWatch::new(instance, Duration::from_millis(200));
        peers.poll_now(&node, |e| {
            tracing::info!("cleaned up after an earlier run: {e}")
        });
        if let Some(kind) = plan.processes.iter().find(|k| peers.is_alive(**k)) {
            anyhow::bail!(
                "instance {instance:?} is already running ({} is alive); stop it or use --instance",
                kind.executable()
            );
        }
        let mut rec = Recorder::<ipc::Service>::new(&node, instance, plan.last_tick)?;
        if plan.commander {
            rec.watch_mission(&node, instance)?;
        }
        let recording = start_recording(args, &plan.resolved, &node, &mut rec)?;
        let channels = watch::Connections::open(&node, instance, plan.commander)?;
        let control_out =
            channel::open_channel::<ipc::Service, RunControl>(&node, instance)?.outlet()?;

        let config_path = resolve::resolved_path(instance);
        // A driver that may be restarted keeps its tick epoch next to the config.
        let epoch_file = plan
            .supervisor
            .restarts_driver()
            .then(|| children::epoch_file_for(&config_path));
        // Both files go when the stack is dropped, on every path.
        let run_files = resolve::RunFiles::new(config_path.clone(), epoch_file.clone());
        if let Some(f) = &epoch_file {
            let _ = std::fs::remove_file(f);
        }
        plan.resolved.write(&config_path)?;
        let kids = Children::spawn(&Launch {
            bin_dir: plan.bin_dir.clone(),
            config: config_path,
            lockstep: plan.lockstep,
            busy_poll: args.busy_poll,
            cpu: plan.cpu,
            plant: plan.plant.clone(),
            plant_args: plan.resolved.stack.plant_args.clone(),
            epoch_file,
            quiet: args.quiet,
            commander: plan.commander,
            bridge: plan.bridge,
        })?;
        for (kind, pid) in kids.pids() {
            tracing::info!(process = kind.executable(), pid, "started");
        }
        let now = Instant::now();
        Ok(Self {
            kids,
            _run_files: run_files,
            control_out,
            channels,
            recording,
            recording_report: None,
            rec,
            peers,
            node,
            _domain: domain,
            plan,
            ending: Ending::default(),
            heartbeat: watch::HeartbeatWatch::default(),
            connected: false,
            truth_from_estimate: false,
            spawned_at: now,
            wall_start: now,
            wall_s: 0.0,
            used_flying: HashMap::new(),
        })
    }

    /// The connect phase: until every process reported and every service has its
    /// publishers and subscribers (true), or a child died, a stop signal came or
    /// `stack.startup_timeout_ms` passed (false, with the reason on record). Also finds
    /// whether the vehicle publishes no truth (a driver of a real vehicle: the estimate
    /// is recorded in its place).
    pub fn connect(&mut self, shutdown: &AtomicBool) -> Result<bool> {
        let processes = self.plan.processes.clone();
        let sim = self.plan.plant == PlantChoice::Sim;
        let passthrough = self.plan.resolved.passthrough();
        let startup_timeout = self.plan.resolved.stack.startup_timeout;
        let rec = &mut self.rec;
        let ending = &mut self.ending;
        let connected = loop {
            rec.drain()?;
            for (kind, status, by_us) in self.kids.poll_exits() {
                if !by_us {
                    let what = children::describe(&status);
                    ending.failures.push(format!(
                        "{} exited during startup: {what}",
                        kind.executable()
                    ));
                    ending.unexpected.insert(kind, what);
                }
            }
            if !ending.unexpected.is_empty() {
                ending.exit_code = EXIT_CHILD_DIED;
                break false;
            }
            if shutdown.load(Ordering::Relaxed) {
                ending.exit_code = EXIT_INTERRUPTED;
                break false;
            }
            let reported = processes.iter().all(|k| rec.status(*k).is_some());
            if reported {
                // Every process has opened its ports by its first status: a driver
                // without truth publisher has no ground truth (a real vehicle).
                self.truth_from_estimate = !sim && self.channels.truth.publishers() == 0;
            }
            if reported
                && self
                    .channels
                    .ready(passthrough, sim, !self.truth_from_estimate)
            {
                break true;
            }
            if self.spawned_at.elapsed() > startup_timeout {
                let missing: Vec<_> = processes
                    .iter()
                    .filter(|k| rec.status(**k).is_none())
                    .map(|k| k.executable())
                    .collect();
                ending.fail(
                    format!(
                        "the stack did not connect within stack.startup_timeout_ms = {:.0} ms (no status from: {missing:?})",
                        startup_timeout.as_secs_f64() * 1e3
                    ),
                    EXIT_NOT_CONNECTED,
                );
                break false;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        self.connected = connected;
        self.wall_start = Instant::now();
        Ok(connected)
    }

    /// The fly phase: sends `Start`, then records until the recording is complete, a
    /// stop signal, a wall-clock limit (no first tick, a silent vehicle, a realtime run
    /// far past its duration) or a dead child (kept recording until the plant's failsafe
    /// is on record). Paces the lockstep plant on the recorder (`Progress`), shows the
    /// live line, restarts children by the supervisor's policy and watches heartbeats
    /// and peers.
    pub fn fly(&mut self, shutdown: &AtomicBool) -> Result<()> {
        if self.truth_from_estimate {
            tracing::warn!(
                "the driver publishes no truth: recording the estimate in its place (the tracking figures are against the estimate)"
            );
            self.rec.set_truth_from_estimate(true);
        }
        tracing::info!(
            instance = self.plan.instance,
            clock = self.plan.clock(),
            ticks = self.plan.last_tick,
            cpu = ?self.plan.cpu,
            "stack connected in {:.0} ms: starting",
            self.spawned_at.elapsed().as_secs_f64() * 1e3
        );
        let used0: HashMap<ProcessKind, (u32, live::Usage)> = self
            .kids
            .pids()
            .into_iter()
            .map(|(k, pid)| (k, (pid, live::Usage::of(pid))))
            .collect();
        self.control_out.publish(
            RunControl {
                command: ControlCommand::Start.into(),
                ..Default::default()
            },
            0,
            0,
        )?;
        self.wall_start = Instant::now();
        let flown = self.record_flight(shutdown);
        for (kind, pid) in self.kids.pids() {
            let now = live::Usage::of(pid);
            // A restarted process (another pid) used what it used since its own start.
            let used = match used0.get(&kind) {
                Some(&(pid0, before)) if pid0 == pid => now.since(before),
                _ => now,
            };
            self.used_flying.insert(kind, used);
        }
        flown
    }

    /// The loop of [`Stack::fly`].
    fn record_flight(&mut self, shutdown: &AtomicBool) -> Result<()> {
        let plan = &self.plan;
        let (lockstep, processes, vehicle) = (plan.lockstep, &plan.processes, plan.vehicle);
        let (duration_s, last_tick) = (plan.duration_s, plan.last_tick);
        let (resolved, lp, supervisor) = (&plan.resolved, &plan.lp, &plan.supervisor);
        let (rec, kids, ending) = (&mut self.rec, &mut self.kids, &mut self.ending);
        let wall_start = self.wall_start;
        let mut live = live::LiveLine {
            quiet: plan.quiet,
            tty: std::io::stderr().is_terminal(),
            next: Instant::now() + Duration::from_secs(1),
            last_tick: 0,
            last_at: Instant::now(),
        };
        let mut stop_at: Option<Instant> = None;
        let mut pending_restarts: Vec<(ProcessKind, Instant)> = Vec::new();
        self.heartbeat.deadline_ns = (resolved.stack.status_period * 5)
            .max(Duration::from_millis(500))
            .as_nanos() as u64;
        let mut progress_sent: Option<u64> = None;
        // The newest tick recorded and when it was first seen.
        let mut last_seen: (Option<u64>, Instant) = (None, Instant::now());
        let mut finished_at: Option<Instant> = None;
        // After a child died: keep recording until the plant's failsafe is on record
        // (plus a little), or at most `grace` on a loaded machine.
        let grace = (resolved.stack.command_timeout * 50).max(Duration::from_secs(1));
        let after_failsafe = Duration::from_millis(100);
        let mut failsafe_seen_at: Option<Instant> = None;
        // The newest tick when a child was found dead: the failsafe it causes comes later.
        let mut died_at_tick = u64::MAX;
        // Lockstep paces the plant on the recorder's `Progress`: drain often. In
        // realtime nothing waits for the launcher, and its queues hold 16 s:
        // draining every 50 ms keeps its wake-ups (and CPU) low.
        let poll_period = Duration::from_millis(if lockstep { 10 } else { 50 });
        loop {
            rec.drain()?;
            if lockstep
                && let Some(c) = rec.contiguous()
                && progress_sent != Some(c)
            {
                let msg = RunControl {
                    command: ControlCommand::Progress.into(),
                    tick: c,
                    ..Default::default()
                };
                self.control_out.publish(msg, c, 0)?;
                progress_sent = Some(c);
            }
            let failsafe = rec
                .status(vehicle)
                .is_some_and(|s| s.mode == u32::from(Mode::Failsafe));
            live.show(rec, lp, processes, failsafe);
            if rec.complete() {
                break;
            }
            if shutdown.load(Ordering::Relaxed) {
                ending.fail(se3_node::process::stop_description(), EXIT_INTERRUPTED);
                break;
            }
            // Wall-clock limits: the vehicle must start ticking, keep ticking, and
            // (realtime) finish about on time.
            let newest = rec.newest_truth().map(|t| t.header.tick);
            if newest != last_seen.0 {
                last_seen = (newest, Instant::now());
            }
            if stop_at.is_none() {
                let limit_ms = |d: Duration| d.as_secs_f64() * 1e3;
                let silence = resolved.stack.silence_timeout;
                let why = match newest {
                    None if self.spawned_at.elapsed() > resolved.stack.startup_timeout => Some((
                        format!(
                            "no tick from {} within stack.startup_timeout_ms = {:.0} ms of starting the stack \
                             (is its simulator or device there?)",
                            vehicle.executable(),
                            limit_ms(resolved.stack.startup_timeout)
                        ),
                        EXIT_NOT_CONNECTED,
                    )),
                    Some(k) if last_seen.1.elapsed() > silence => Some((
                        format!(
                            "no new tick from {} for {:.0} ms after tick {k} (stack.silence_timeout_ms = {:.0}): \
                             the vehicle or its simulator went silent",
                            vehicle.executable(),
                            limit_ms(last_seen.1.elapsed()),
                            limit_ms(silence)
                        ),
                        EXIT_FLIGHT_FAILED,
                    )),
                    _ if !lockstep
                        && wall_start.elapsed().as_secs_f64()
                            > duration_s + silence.as_secs_f64() =>
                    {
                        Some((
                            format!(
                                "the realtime run of {duration_s} s is still not done after {:.1} s \
                                 (stack.silence_timeout_ms = {:.0} past its duration), at tick {} of {last_tick}",
                                wall_start.elapsed().as_secs_f64(),
                                limit_ms(silence),
                                newest.unwrap_or(0)
                            ),
                            EXIT_FLIGHT_FAILED,
                        ))
                    }
                    _ => None,
                };
                if let Some((why, code)) = why {
                    tracing::error!("{why}");
                    ending.fail(why, code);
                    break;
                }
            }
            for (kind, status, by_us) in kids.poll_exits() {
                if by_us {
                    continue;
                }
                let what = children::describe(&status);
                let n = kids.restart_count(kind);
                let why = match supervisor.decide(kind, n, Instant::now()) {
                    supervisor::Decision::RestartAt(at) => {
                        tracing::warn!(
                            "{} died: {what}; restarting it in {:.0} ms ({}/{})",
                            kind.executable(),
                            at.saturating_duration_since(Instant::now()).as_secs_f64() * 1e3,
                            n + 1,
                            supervisor.max_restarts
                        );
                        pending_restarts.push((kind, at));
                        continue;
                    }
                    supervisor::Decision::GiveUp => String::new(),
                    supervisor::Decision::Exhausted => {
                        format!(" (after {n} restarts, the limit)")
                    }
                };
                tracing::error!("{} died: {what}{why}", kind.executable());
                ending.fail(
                    format!("{} died: {what}{why}", kind.executable()),
                    EXIT_CHILD_DIED,
                );
                ending.unexpected.insert(kind, what);
                // Keep recording briefly so the plant's reaction (failsafe) is on record.
                stop_at.get_or_insert(Instant::now() + grace);
                died_at_tick = died_at_tick.min(rec.newest_truth().map_or(0, |t| t.header.tick));
            }
            let now = Instant::now();
            for (kind, _) in pending_restarts.iter().filter(|(_, at)| *at <= now) {
                // A driver resumes after the newest tick recorded (drained above).
                match kids.respawn(*kind, rec.contiguous()) {
                    Ok(pid) => tracing::warn!("restarted {} as pid {pid}", kind.executable()),
                    Err(e) => {
                        tracing::error!("{e:#}");
                        ending.fail(format!("{e:#}"), EXIT_CHILD_DIED);
                        stop_at.get_or_insert(now);
                    }
                }
            }
            pending_restarts.retain(|(_, at)| *at > now);
            let pending: Vec<ProcessKind> = pending_restarts.iter().map(|(k, _)| *k).collect();
            self.heartbeat.check(rec, processes, |k| {
                ending.unexpected.contains_key(&k) || pending.contains(&k)
            });
            self.peers
                .poll(&self.node, |e| tracing::warn!("peer lost: {e}"));
            if stop_at.is_some()
                && rec
                    .last_failsafe_entry
                    .is_some_and(|t| t.header.tick > died_at_tick)
            {
                failsafe_seen_at.get_or_insert(Instant::now());
            }
            if stop_at.is_some_and(|t| Instant::now() >= t)
                || failsafe_seen_at.is_some_and(|t| t.elapsed() >= after_failsafe)
            {
                break;
            }
            if rec
                .status(vehicle)
                .is_some_and(|s| s.mode == u32::from(Mode::Finished))
            {
                // The plant is done; the last command may still be on its way.
                if finished_at.get_or_insert(Instant::now()).elapsed() > Duration::from_secs(2) {
                    ending
                        .failures
                        .push("the last tick's command never arrived".to_string());
                    break;
                }
            }
            std::thread::sleep(poll_period);
        }
        live.finish();
        Ok(())
    }

    /// The stop phase: stops the children (SIGINT, then SIGKILL after a second),
    /// records what they sent on the way out, finishes the recording and cleans up
    /// what a killed child left in shared memory.
    pub fn stop(&mut self) -> Result<()> {
        self.wall_s = self.wall_start.elapsed().as_secs_f64();
        self.kids.stop(Duration::from_secs(1));
        // Statuses sent on the way out, then a cleanup of whatever a killed child left.
        std::thread::sleep(Duration::from_millis(20));
        self.rec.drain()?;
        if let Some(r) = self.recording.take() {
            let report = r.finish(&self.rec.detach_tap());
            if let Some(e) = &report.error {
                tracing::error!("the recording failed: {e}");
            }
            self.recording_report = Some(report);
        }
        let cleanup = self.node.try_cleanup_dead_nodes();
        // Every child has exited: nobody else of the instance is cleaning up.
        let half_cleaned = shm::remove_half_cleaned_dead_nodes(self.node.config());
        if cleanup.cleanups > 0 || cleanup.failed_cleanups > 0 || half_cleaned > 0 {
            tracing::info!(
                cleanups = cleanup.cleanups,
                failed = cleanup.failed_cleanups,
                half_cleaned,
                "dead-node cleanup"
            );
        }
        Ok(())
    }

    /// The last phase: the records, the summary ([`summary::summarise`]) and the
    /// verdict ([`verdict::flight_failures`]) of a stopped stack; the exit code.
    pub fn summarise(mut self) -> Result<RunOutcome> {
        let (rec, kids, plan) = (&self.rec, &self.kids, &self.plan);
        let built = rec.records(&plan.lp);
        let base = built
            .summary
            .as_ref()
            .map(|s| s.finish(self.wall_s))
            .context("no summary")?;
        let processes = kids
            .list
            .iter()
            .map(|c| ProcessRecord {
                exit: c.exit.as_ref().map(children::describe),
                unexpected: self.ending.unexpected.contains_key(&c.kind),
                used: self.used_flying.get(&c.kind).copied().unwrap_or_default(),
                status: rec.status(c.kind).copied().unwrap_or_default(),
                restarts: kids.restart_count(c.kind),
                heartbeat_misses: self.heartbeat.misses(c.kind),
                ..ProcessRecord::new(c.kind, c.child.id())
            })
            .collect();
        let own = rec.own_counters();
        let failsafe_latency_ms = rec.last_failsafe_entry.and_then(|t| {
            let c = rec.last_command_before(t.header.publish_time_ns)?;
            Some(
                t.header
                    .publish_time_ns
                    .saturating_sub(c.header.publish_time_ns) as f64
                    * 1e-6,
            )
        });
        let mut summary = summary::summarise(RunRecord {
            base,
            preflight: plan.lp.preflight.clone(),
            warnings: plan.warnings.clone(),
            wall_s: self.wall_s,
            dt_s: plan.lp.dt,
            processes,
            vehicle: rec.status(plan.vehicle).copied().unwrap_or_default(),
            estimator: rec
                .status(ProcessKind::Estimator)
                .copied()
                .unwrap_or_default(),
            own: (own.received, own.rejected, own.lost),
            tick_span: rec.tick_span(),
            loop_latencies_us: rec.loop_latencies_us(),
            hops: rec.hop_latencies_us(),
            failsafe_latency_ms,
            estimator_position_rms_m: built.estimator_position_rms_m,
            ticks_missing: built.ticks_missing,
            truth_from_estimate: self.truth_from_estimate,
            lockstep: plan.lockstep,
            pinned_cpu: plan.cpu,
            instance: plan.instance.clone(),
            seed: plan.resolved.run.seed,
            connected: self.connected,
            failures: std::mem::take(&mut self.ending.failures),
            restarts: kids
                .restarts
                .iter()
                .map(|(k, pid, how)| format!("{} pid {pid}: {how}", k.executable()))
                .collect(),
            recording: self.recording_report.take(),
        });
        let mut exit_code = self.ending.exit_code;
        // A run that went to its end (or was ended by a wall-clock limit) is judged.
        if self.connected && matches!(exit_code, 0 | EXIT_FLIGHT_FAILED) {
            let verdict = verdict::flight_failures(&summary);
            for f in &verdict {
                tracing::error!("the flight failed: {f}");
            }
            summary.failures.extend(verdict);
        }
        if exit_code == 0 && !summary.failures.is_empty() {
            exit_code = EXIT_FLIGHT_FAILED;
        }
        Ok(RunOutcome {
            summary,
            records: built.records,
            extra: built.extra,
            exit_code,
            preflight_warning: plan.preflight_warning.clone(),
        })
    }
}

/// `--record`/`--foxglove`: starts the writer and taps the recorder. Lockstep
/// waits for the writer when its queue is full (the plant is paced on the
/// recorder anyway); realtime drops and counts.
fn start_recording(
    args: &RunArgs,
    resolved: &Resolved,
    node: &iceoryx2::node::Node<ipc::Service>,
    rec: &mut Recorder<ipc::Service>,
) -> Result<Option<crate::record::Recording>> {
    use crate::record::{QueuePolicy, RecordOptions, Recording};
    let a = &args.record;
    if a.record.is_none() && a.foxglove.is_none() {
        return Ok(None);
    }
    let scenario = toml::to_string(&resolved.table).context("cannot serialise the scenario")?;
    let clock = if args.lockstep {
        "lockstep"
    } else {
        "realtime"
    };
    let recording = Recording::start(RecordOptions {
        file: a.record.clone(),
        foxglove: a.foxglove.clone(),
        queue: a.record_queue,
        policy: if args.lockstep {
            QueuePolicy::Wait
        } else {
            QueuePolicy::Drop
        },
        scenario: Some(resolved.scenario.clone()),
        metadata: crate::record::run_metadata(
            &scenario,
            &resolved.stack.instance,
            clock,
            "se3 run",
        ),
        topics: None,
    })?;
    rec.attach_tap(node, &resolved.stack.instance, recording.tap())?;
    Ok(Some(recording))
}

impl std::fmt::Display for ProcessReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "pid {:<7} {:<28} cpu {:>5}  received {} rejected {} lost {} late {}",
            self.pid,
            self.exit,
            self.cpu_percent
                .map_or("-".to_string(), |c| format!("{c:.1}%")),
            self.received,
            self.rejected,
            self.lost,
            self.late
        )
    }
}
