//! `se3 run`: the multi-process launcher.
//!
//! 1. Resolves and validates the whole scenario ([`resolve`]) and runs the
//!    preflight of `se3 sim` (feasibility, Remark 11) before anything starts.
//! 2. Cleans up what dead processes of earlier runs left in shared memory
//!    (iceoryx2 dead-node cleanup) and refuses to start if the instance is live.
//! 3. Writes the resolved config to a temp file and starts `se3-sensors`,
//!    `se3-estimator`, `se3-controller` and `se3-plant` from the directory of
//!    its own executable ([`children`]).
//! 4. Waits until every process reported and every service is connected,
//!    then sends `Start` to the plant.
//! 5. Records truth, estimate and command ([`recorder`]), prints a status line
//!    once a second (sim time, tracking error, loop rate, late ticks), and
//!    stops when the last tick is recorded, on Ctrl-C (within a second), or
//!    when a child dies (reported by name with its exit status; the stack is
//!    stopped and the exit code is non-zero).
//! 6. Judges the flight ([`verdict`]), writes the CSV (the columns of `se3
//!    sim`, then the stack's; the file is opened before anything starts) and
//!    prints the summary: the keys of `se3 sim` plus the stack's ([`RunSummary`]).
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
pub mod recorder;
pub mod resolve;
pub mod summary;
pub mod supervisor;
pub mod verdict;

use std::collections::{BTreeMap, HashMap};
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
use se3_core::time::monotonic_ns;
use se3_node::config::PlantChoice;
use se3_node::ports::PeerWatch;
use se3_node::{channel, error, logging, shm};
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
    /// The processes poll their inputs (yielding between polls) instead of sleeping:
    /// lower latency, 100 % CPU per process (unpinned in realtime; in lockstep they
    /// share the stack's one CPU, which they hand over by yielding).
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

/// CPU time of a live process so far, s (utime + stime from `/proc/<pid>/stat`).
fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which is in parentheses and may contain spaces).
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0) // USER_HZ is 100 on Linux
}

struct LiveLine {
    quiet: bool,
    tty: bool,
    next: Instant,
    last_tick: u64,
    last_at: Instant,
}

impl LiveLine {
    fn show(
        &mut self,
        rec: &Recorder<ipc::Service>,
        lp: &Loop,
        stack: &[ProcessKind],
        failsafe: bool,
    ) {
        let now = Instant::now();
        if self.quiet || now < self.next {
            return;
        }
        self.next = now + Duration::from_secs(1);
        let Some(t) = rec.newest_truth() else { return };
        let k = t.header.tick;
        let rate = (k - self.last_tick.min(k)) as f64
            / now.duration_since(self.last_at).as_secs_f64().max(1e-9);
        (self.last_tick, self.last_at) = (k, now);
        let time = k as f64 * lp.dt;
        let err = lp
            .reference(time)
            .map_or(f64::NAN, |r| (r.rho_r[0] - t.state().rho).norm());
        let late = rec
            .status(ProcessKind::Plant)
            .or(rec.status(ProcessKind::Driver))
            .map_or(0, |s| s.late);
        let (lost, rejected) = stack
            .iter()
            .filter_map(|k| rec.status(*k))
            .fold((0, 0), |(l, r), s| (l + s.lost, r + s.rejected));
        let line = format!(
            "t = {time:7.2} s  |ρ−ρ_r| = {err:.4} m  loop {rate:7.1} Hz  late {late}  lost {lost}  rejected {rejected}{}",
            if failsafe { "  FAILSAFE" } else { "" }
        );
        if self.tty {
            eprint!("\r\x1b[2K{line}");
        } else {
            eprintln!("{line}");
        }
    }

    fn finish(&self) {
        if self.tty && !self.quiet {
            eprintln!();
        }
    }
}

/// Runs the stack once (the library entry point: tests call it directly).
pub fn launch(args: &RunArgs, shutdown: &AtomicBool) -> Result<RunOutcome> {
    launch_with(args, None, shutdown)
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
    stack: &'static [ProcessKind],
    vehicle: ProcessKind,
    supervisor: supervisor::Supervisor,
}

/// The first phase of a run: plan and preflight.
fn plan(args: &RunArgs, latency: Option<&se3_node::latency::LatencyConfig>) -> Result<Plan> {
    let overrides = Overrides {
        seed: args.seed,
        instance: args.instance.clone(),
        iceoryx_prefix: args.iceoryx_prefix.clone(),
        plant: args.plant.clone(),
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
            std::path::absolute(p).with_context(|| format!("stack.plant = {:?}", p.display()))?,
        ),
        other => other.clone(),
    };
    children::check_binaries_for(&bin_dir, &plant)?;
    let stack = children::processes(&plant);
    let vehicle = children::vehicle(&plant);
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
    Ok(Plan {
        resolved,
        lp,
        last_tick,
        duration_s,
        warnings,
        preflight_warning,
        instance,
        bin_dir,
        plant,
        stack,
        vehicle,
        supervisor,
    })
}

/// As [`launch`], with a `[latency]` table for the children (`se3 latency`:
/// wait strategy, scheduling, timing logs, injected delay).
pub fn launch_with(
    args: &RunArgs,
    latency: Option<&se3_node::latency::LatencyConfig>,
    shutdown: &AtomicBool,
) -> Result<RunOutcome> {
    logging::quiet_iceoryx_logs();
    let Plan {
        resolved,
        lp,
        last_tick,
        duration_s,
        warnings,
        preflight_warning,
        instance,
        bin_dir,
        plant,
        stack,
        vehicle,
        supervisor,
    } = plan(args, latency)?;

    // From here on there is something to stop and clean up: a stop signal
    // sets `shutdown` instead of ending the process.
    se3_node::process::defer_stop();
    resolve::remove_stale_run_files();
    // Dropped after every iceoryx2 object below: removes the domain's
    // `global_mgmt` file of a run's own prefix once no node is left.
    let _domain = DomainCleanup(resolved.stack.iceoryx_prefix.clone());
    let iox = channel::iceoryx_config(resolved.stack.iceoryx_prefix.as_deref())?;
    let node = channel::create_node::<ipc::Service>(&iox, &instance, ProcessKind::Launcher)?;
    // Clean up what killed processes of an earlier run left behind, and refuse a live instance.
    let mut peers = PeerWatch::new(&instance, Duration::from_millis(200));
    peers.poll_now(&node, |e| {
        tracing::info!("cleaned up after an earlier run: {e}")
    });
    if let Some(kind) = stack.iter().find(|k| peers.is_alive(**k)) {
        anyhow::bail!(
            "instance {instance:?} is already running ({} is alive); stop it or use --instance",
            kind.executable()
        );
    }
    let mut rec = Recorder::<ipc::Service>::new(&node, &instance, last_tick)?;
    let recording = start_recording(args, &resolved, &node, &mut rec)?;
    let channels = Connections::open(&node, &instance)?;
    let mut control_out =
        channel::open_channel::<ipc::Service, RunControl>(&node, &instance)?.outlet()?;

    let config_path = resolve::resolved_path(&instance);
    // A driver that may be restarted keeps its tick epoch next to the config.
    let epoch_file = supervisor
        .restarts_driver()
        .then(|| children::epoch_file_for(&config_path));
    // Both files go when this function returns, on every path.
    let _run_files = resolve::RunFiles::new(config_path.clone(), epoch_file.clone());
    if let Some(f) = &epoch_file {
        let _ = std::fs::remove_file(f);
    }
    resolved.write(&config_path)?;
    let lockstep = args.lockstep;
    let clock = if lockstep { "lockstep" } else { "realtime" };
    // Spinning processes must not share a CPU in realtime: no pinning with --busy-poll
    // there. In lockstep one process works at a time, and pollers that yield hand the
    // one CPU over without a wake-up.
    let cpu = if args.busy_poll && !lockstep {
        None
    } else {
        resolved.stack.cpu_for(lockstep)
    };
    let mut kids = Children::spawn(&Launch {
        bin_dir: bin_dir.clone(),
        config: config_path.clone(),
        lockstep,
        busy_poll: args.busy_poll,
        cpu,
        plant: plant.clone(),
        plant_args: resolved.stack.plant_args.clone(),
        epoch_file: epoch_file.clone(),
        quiet: args.quiet,
    })?;
    for (kind, pid) in kids.pids() {
        tracing::info!(process = kind.executable(), pid, "started");
    }
    let mut failures: Vec<String> = Vec::new();
    let mut exit_code = 0;
    let mut unexpected: HashMap<ProcessKind, String> = HashMap::new();

    // How the run ends, filled by the connect and fly phases.
    let mut ending = Ending {
        failures: &mut failures,
        unexpected: &mut unexpected,
        exit_code: &mut exit_code,
    };
    // Wait until every process reported and every service is connected.
    let start_wait = Instant::now();
    let (connected, truth_from_estimate) = connect(
        &mut rec,
        &mut kids,
        &channels,
        &ConnectSpec {
            stack,
            sim: plant == PlantChoice::Sim,
            passthrough: resolved.passthrough(),
            startup_timeout: resolved.stack.startup_timeout,
        },
        &mut ending,
        shutdown,
    )?;

    let mut heartbeat = HeartbeatWatch::default();
    let mut wall_start = Instant::now();
    let mut cpu_at_stop: HashMap<ProcessKind, f64> = HashMap::new();
    if connected {
        if truth_from_estimate {
            tracing::warn!(
                "the driver publishes no truth: recording the estimate in its place (the tracking figures are against the estimate)"
            );
            rec.set_truth_from_estimate(true);
        }
        tracing::info!(
            instance,
            clock,
            ticks = last_tick,
            cpu = ?cpu,
            "stack connected in {:.0} ms: starting",
            start_wait.elapsed().as_secs_f64() * 1e3
        );
        let cpu0: HashMap<ProcessKind, f64> = kids
            .pids()
            .into_iter()
            .filter_map(|(k, pid)| Some((k, cpu_seconds(pid)?)))
            .collect();
        control_out.publish(
            RunControl {
                command: ControlCommand::Start.into(),
                ..Default::default()
            },
            0,
            0,
        )?;
        wall_start = Instant::now();
        fly(
            &FlySpec {
                lockstep,
                quiet: args.quiet,
                stack,
                vehicle,
                duration_s,
                last_tick,
                start_wait,
                wall_start,
            },
            &resolved,
            &lp,
            &supervisor,
            &mut rec,
            &mut kids,
            &mut control_out,
            &mut peers,
            &node,
            &mut heartbeat,
            &mut ending,
            shutdown,
        )?;
        for (kind, pid) in kids.pids() {
            if let (Some(now), Some(before)) = (cpu_seconds(pid), cpu0.get(&kind)) {
                cpu_at_stop.insert(kind, now - before);
            }
        }
    }
    let wall = wall_start.elapsed().as_secs_f64();
    kids.stop(Duration::from_secs(1));
    // Statuses sent on the way out, then a cleanup of whatever a killed child left.
    std::thread::sleep(Duration::from_millis(20));
    rec.drain()?;
    let recording = recording.map(|r| {
        let report = r.finish(&rec.detach_tap());
        if let Some(e) = &report.error {
            tracing::error!("the recording failed: {e}");
        }
        report
    });
    let cleanup = node.try_cleanup_dead_nodes();
    if cleanup.cleanups > 0 || cleanup.failed_cleanups > 0 {
        tracing::info!(
            cleanups = cleanup.cleanups,
            failed = cleanup.failed_cleanups,
            "dead-node cleanup"
        );
    }

    // The outcome.
    let built = rec.records(&lp);
    let base = built
        .summary
        .as_ref()
        .map(|s| s.finish(wall))
        .context("no summary")?;
    let exits: BTreeMap<u32, String> = kids
        .list
        .iter()
        .filter_map(|c| Some((c.kind as u32, children::describe(&c.exit?))))
        .collect();
    let processes = kids
        .list
        .iter()
        .map(|c| ProcessRecord {
            exit: exits.get(&(c.kind as u32)).cloned(),
            unexpected: unexpected.contains_key(&c.kind),
            cpu_seconds: cpu_at_stop.get(&c.kind).copied(),
            status: rec.status(c.kind).copied().unwrap_or_default(),
            restarts: kids.restart_count(c.kind),
            heartbeat_misses: heartbeat.misses(c.kind),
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
        preflight: lp.preflight.clone(),
        warnings,
        wall_s: wall,
        dt_s: lp.dt,
        processes,
        vehicle: rec.status(vehicle).copied().unwrap_or_default(),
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
        truth_from_estimate,
        lockstep,
        pinned_cpu: cpu,
        instance,
        seed: resolved.run.seed,
        connected,
        failures,
        restarts: kids
            .restarts
            .iter()
            .map(|(k, pid, how)| format!("{} pid {pid}: {how}", k.executable()))
            .collect(),
        recording,
    });
    // A run that went to its end (or was ended by a wall-clock limit) is judged.
    if connected && matches!(exit_code, 0 | EXIT_FLIGHT_FAILED) {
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
        preflight_warning,
    })
}

/// What the connect phase waits for.
struct ConnectSpec {
    stack: &'static [ProcessKind],
    /// The simulated plant (else a driver).
    sim: bool,
    passthrough: bool,
    startup_timeout: Duration,
}

/// How a run is ending: its failures, the children that died on their own, the exit code.
struct Ending<'a> {
    failures: &'a mut Vec<String>,
    unexpected: &'a mut HashMap<ProcessKind, String>,
    exit_code: &'a mut i32,
}

/// The connect phase: until every process reported and every service has its
/// publishers and subscribers (true), or a child died, a stop signal came or
/// `stack.startup_timeout_ms` passed (false, with the reason in `ending`). Also says
/// whether the vehicle publishes no truth (a driver of a real vehicle: the estimate is
/// recorded in its place).
fn connect(
    rec: &mut Recorder<ipc::Service>,
    kids: &mut Children,
    channels: &Connections,
    spec: &ConnectSpec,
    ending: &mut Ending,
    shutdown: &AtomicBool,
) -> Result<(bool, bool)> {
    let start_wait = Instant::now();
    let stack = spec.stack;
    let mut truth_from_estimate = false;
    let connected = loop {
        rec.drain()?;
        for (kind, status, by_us) in kids.poll_exits() {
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
            *ending.exit_code = EXIT_CHILD_DIED;
            break false;
        }
        if shutdown.load(Ordering::Relaxed) {
            *ending.exit_code = EXIT_INTERRUPTED;
            break false;
        }
        if stack.iter().all(|k| rec.status(*k).is_some()) {
            // Every process has opened its ports by its first status: a driver
            // without truth publisher has no ground truth (a real vehicle).
            truth_from_estimate = !spec.sim && channels.truth.publishers() == 0;
        }
        if stack.iter().all(|k| rec.status(*k).is_some())
            && channels.ready(spec.passthrough, spec.sim, !truth_from_estimate)
        {
            break true;
        }
        if start_wait.elapsed() > spec.startup_timeout {
            let missing: Vec<_> = stack
                .iter()
                .filter(|k| rec.status(**k).is_none())
                .map(|k| k.executable())
                .collect();
            ending.failures.push(format!(
                "the stack did not connect within stack.startup_timeout_ms = {:.0} ms (no status from: {missing:?})",
                spec.startup_timeout.as_secs_f64() * 1e3
            ));
            *ending.exit_code = EXIT_NOT_CONNECTED;
            break false;
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    Ok((connected, truth_from_estimate))
}

/// What the fly phase needs to know of the run.
#[derive(Clone, Copy)]
struct FlySpec {
    lockstep: bool,
    quiet: bool,
    stack: &'static [ProcessKind],
    vehicle: ProcessKind,
    duration_s: f64,
    last_tick: u64,
    /// When the connect phase began (the vehicle's first tick is due within the start-up limit).
    start_wait: Instant,
    /// When the `Start` went out.
    wall_start: Instant,
}

/// The fly phase: from the `Start` until the recording is complete, a stop signal, a
/// wall-clock limit (no first tick, a silent vehicle, a realtime run far past its
/// duration) or a dead child (kept recording until the plant's failsafe is on record).
/// Records, paces the lockstep plant on the recorder (`Progress`), shows the live line,
/// restarts children by the supervisor's policy and watches heartbeats and peers.
#[allow(clippy::too_many_arguments)]
fn fly(
    spec: &FlySpec,
    resolved: &Resolved,
    lp: &Loop,
    supervisor: &supervisor::Supervisor,
    rec: &mut Recorder<ipc::Service>,
    kids: &mut Children,
    control_out: &mut se3_node::ports::Outlet<ipc::Service, RunControl>,
    peers: &mut PeerWatch,
    node: &iceoryx2::node::Node<ipc::Service>,
    heartbeat: &mut HeartbeatWatch,
    ending: &mut Ending,
    shutdown: &AtomicBool,
) -> Result<()> {
    let FlySpec {
        lockstep,
        quiet,
        stack,
        vehicle,
        duration_s,
        last_tick,
        start_wait,
        wall_start,
    } = *spec;
    let mut live = LiveLine {
        quiet,
        tty: std::io::stderr().is_terminal(),
        next: Instant::now() + Duration::from_secs(1),
        last_tick: 0,
        last_at: Instant::now(),
    };
    let mut stop_at: Option<Instant> = None;
    let mut pending_restarts: Vec<(ProcessKind, Instant)> = Vec::new();
    heartbeat.deadline_ns = (resolved.stack.status_period * 5)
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
            control_out.publish(msg, c, 0)?;
            progress_sent = Some(c);
        }
        let failsafe = rec
            .status(vehicle)
            .is_some_and(|s| s.mode == u32::from(Mode::Failsafe));
        live.show(rec, lp, stack, failsafe);
        if rec.complete() {
            break;
        }
        if shutdown.load(Ordering::Relaxed) {
            ending.failures.push(se3_node::process::stop_description());
            *ending.exit_code = EXIT_INTERRUPTED;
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
                None if start_wait.elapsed() > resolved.stack.startup_timeout => Some((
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
                    && wall_start.elapsed().as_secs_f64() > duration_s + silence.as_secs_f64() =>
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
                ending.failures.push(why);
                *ending.exit_code = code;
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
            {
                tracing::error!("{} died: {what}{why}", kind.executable());
                ending
                    .failures
                    .push(format!("{} died: {what}{why}", kind.executable()));
                ending.unexpected.insert(kind, what);
                *ending.exit_code = EXIT_CHILD_DIED;
                // Keep recording briefly so the plant's reaction (failsafe) is on record.
                stop_at.get_or_insert(Instant::now() + grace);
                died_at_tick = died_at_tick.min(rec.newest_truth().map_or(0, |t| t.header.tick));
            }
        }
        let now = Instant::now();
        for (kind, _) in pending_restarts.iter().filter(|(_, at)| *at <= now) {
            // A driver resumes after the newest tick recorded (drained above).
            match kids.respawn(*kind, rec.contiguous()) {
                Ok(pid) => tracing::warn!("restarted {} as pid {pid}", kind.executable()),
                Err(e) => {
                    tracing::error!("{e:#}");
                    ending.failures.push(format!("{e:#}"));
                    *ending.exit_code = EXIT_CHILD_DIED;
                    stop_at.get_or_insert(now);
                }
            }
        }
        pending_restarts.retain(|(_, at)| *at > now);
        let pending: Vec<ProcessKind> = pending_restarts.iter().map(|(k, _)| *k).collect();
        heartbeat.check(rec, stack, |k| {
            ending.unexpected.contains_key(&k) || pending.contains(&k)
        });
        peers.poll(node, |e| tracing::warn!("peer lost: {e}"));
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

/// Removes the `global_mgmt` file of the iceoryx2 domain `stack.iceoryx_prefix`
/// (`None`: iceoryx2's shared default, never touched) when dropped, if no node
/// of the domain is left ([`shm::remove_domain_if_unused`]).
struct DomainCleanup(Option<String>);

impl Drop for DomainCleanup {
    fn drop(&mut self) {
        if let Some(prefix) = &self.0
            && shm::remove_domain_if_unused(prefix)
        {
            tracing::debug!("removed the iceoryx2 domain {prefix}");
        }
    }
}

/// The launcher's heartbeat deadline on every child's `status` while the run goes on.
#[derive(Default)]
struct HeartbeatWatch {
    deadline_ns: u64,
    /// Per process slot: silent now, and silences so far.
    silent: [bool; 8],
    misses: [u64; 8],
}

impl HeartbeatWatch {
    fn check(
        &mut self,
        rec: &Recorder<ipc::Service>,
        stack: &[ProcessKind],
        excused: impl Fn(ProcessKind) -> bool,
    ) {
        let now = monotonic_ns();
        for &k in stack {
            let i = k as usize % 8;
            let rx = rec.status_rx_ns(k);
            let silent_for = now.saturating_sub(rx);
            let silent = rx > 0 && silent_for > self.deadline_ns && !excused(k);
            if silent && !self.silent[i] {
                self.misses[i] += 1;
                tracing::warn!(
                    "no heartbeat from {} for {:.0} ms (stalled or hung?)",
                    k.executable(),
                    silent_for as f64 * 1e-6
                );
            } else if !silent && self.silent[i] {
                tracing::info!("{}: heartbeat back", k.executable());
            }
            self.silent[i] = silent;
        }
    }

    fn misses(&self, k: ProcessKind) -> u64 {
        self.misses[k as usize % 8]
    }
}

/// Handles on every pub-sub service, to see who is connected.
struct Connections {
    truth: channel::Channel<ipc::Service, se3_core::msg::VehicleTruth>,
    imu: channel::Channel<ipc::Service, se3_core::msg::ImuSample>,
    pose: channel::Channel<ipc::Service, se3_core::msg::PoseFix>,
    estimate: channel::Channel<ipc::Service, se3_core::msg::StateEstimate>,
    command: channel::Channel<ipc::Service, se3_core::msg::ActuatorCommand>,
    control: channel::Channel<ipc::Service, RunControl>,
}

impl Connections {
    fn open(
        node: &iceoryx2::node::Node<ipc::Service>,
        instance: &str,
    ) -> Result<Self, error::ContractError> {
        Ok(Self {
            truth: channel::open_channel(node, instance)?,
            imu: channel::open_channel(node, instance)?,
            pose: channel::open_channel(node, instance)?,
            estimate: channel::open_channel(node, instance)?,
            command: channel::open_channel(node, instance)?,
            control: channel::open_channel(node, instance)?,
        })
    }

    /// Every stream has its publisher and its subscribers (the recorder's included;
    /// `sim`: se3-sensors subscribes to the truth too; `truth`: a truth is published).
    fn ready(&self, passthrough: bool, sim: bool, truth: bool) -> bool {
        let truth_subs = if passthrough {
            3
        } else if sim {
            2
        } else {
            1
        };
        let (imu_subs, pose_subs) = if passthrough { (0, 0) } else { (1, 1) };
        (!truth || (self.truth.publishers() == 1 && self.truth.subscribers() >= truth_subs))
            && self.imu.publishers() == 1
            && self.imu.subscribers() >= imu_subs
            && self.pose.publishers() == 1
            && self.pose.subscribers() >= pose_subs
            && self.estimate.publishers() == 1
            && self.estimate.subscribers() >= 2
            && self.command.publishers() == 1
            && self.command.subscribers() >= 2
            && self.control.subscribers() >= 1
    }
}
