//! `se3 latency`: the closed-loop latency and jitter of the real stack, with
//! its own yardsticks measured in the same run.
//!
//! 1. Runs the stack in realtime for `--duration` (the launcher of `se3 run`,
//!    progress line included) with a `[latency]` table in the resolved file:
//!    every node then waits with `--wait`, takes `--rt` scheduling, and logs
//!    one row of `CLOCK_MONOTONIC` stamps per message (`se3_node::latency::TimingLog`).
//! 2. Joins the logs by tick ([`analysis`]): per hop (wake-up + compute), end
//!    to end (truth `k` published → command `k` received by the plant), tick
//!    lateness, deadline misses, sequence gaps, negative/absurd latencies.
//! 3. Runs the baselines ([`baseline`]) with the same wait strategy and scheduling.
//! 4. Prints one table with ratios, and optionally `--json FILE` and `--plots DIR`.
//!
//! `--load` runs one CPU hog per core (normal priority) during 1 and 3.

pub mod analysis;
pub mod baseline;
pub mod plots;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use analysis::{HOP_NAMES, LatencyHist, StackTiming, Stats, TimingLog};
use anyhow::{Context, Result};
use baseline::{BaselineSetup, Baselines};
use se3_node::latency::{LatencyConfig, Placement, WaitStrategy};
use se3_node::os;
use serde::Serialize;

use crate::cli::ScenarioArgs;
use crate::run::{self, RunArgs, RunOutcome};

/// `--wait`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum WaitArg {
    /// Sleep in the iceoryx2 listener (default; low CPU).
    Event,
    /// Busy-poll the inputs (yielding between polls).
    Spin,
    /// Sleep until shortly before the next message is due, poll in a short window, then sleep.
    Hybrid,
}

impl From<WaitArg> for WaitStrategy {
    fn from(w: WaitArg) -> Self {
        match w {
            WaitArg::Event => WaitStrategy::Event,
            WaitArg::Spin => WaitStrategy::Spin,
            WaitArg::Hybrid => WaitStrategy::Hybrid,
        }
    }
}

/// `--placement`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PlacementArg {
    /// `one-cpu` for `--wait event`, `split` for `hybrid`, `os` for `spin` (default).
    Auto,
    /// The OS places every process.
    Os,
    /// Every stage and the baselines on one CPU, the launcher on another: no wake-up in the pipeline crosses CPUs.
    OneCpu,
    /// The plant alone on one CPU, the rest on another: truth and command cross CPUs.
    Split,
    /// Consecutive stages on different CPUs: every hop crosses CPUs.
    Alternate,
}

impl PlacementArg {
    /// The placement this flag means for a wait strategy.
    pub fn resolve(self, wait: WaitArg) -> Placement {
        match self {
            PlacementArg::Auto => match wait {
                WaitArg::Event => Placement::OneCpu,
                WaitArg::Hybrid => Placement::Split,
                WaitArg::Spin => Placement::Os,
            },
            PlacementArg::Os => Placement::Os,
            PlacementArg::OneCpu => Placement::OneCpu,
            PlacementArg::Split => Placement::Split,
            PlacementArg::Alternate => Placement::Alternate,
        }
    }
}

/// Hidden roles: the baseline peers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Role {
    Pong,
    UdsPong,
}

/// `se3 latency [--duration S] [--wait event|spin|hybrid] [--rt] [--load] [--json FILE] [--plots DIR]`.
#[derive(Clone, Debug, clap::Args)]
pub struct LatencyArgs {
    /// Scenario file (TOML). Without it: the paper's scenario.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Length of the stack run, s.
    #[arg(long, value_name = "S", default_value_t = 30.0)]
    pub duration: f64,
    /// How every process waits for its input.
    #[arg(long, value_enum, default_value_t = WaitArg::Event)]
    pub wait: WaitArg,
    /// SCHED_FIFO priorities and mlockall in every process (continues unprivileged if refused).
    #[arg(long)]
    pub rt: bool,
    /// Which CPU each process runs on (the baselines follow the stack's placement).
    #[arg(long, value_enum, default_value_t = PlacementArg::Auto)]
    pub placement: PlacementArg,
    /// The CPUs the placement uses, e.g. `--cpus 2,3` (default: those this process may run on).
    #[arg(long, value_name = "LIST", value_delimiter = ',')]
    pub cpus: Vec<usize>,
    /// A CPU hog per core during the measurement.
    #[arg(long)]
    pub load: bool,
    /// Write the whole report as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Write latency histograms and a jitter-over-time PNG into this directory.
    #[arg(long, value_name = "DIR")]
    pub plots: Option<PathBuf>,
    /// Keep every process's raw stamps (one CSV row per message, `CLOCK_MONOTONIC` ns) in this directory.
    #[arg(long, value_name = "DIR")]
    pub timing_logs: Option<PathBuf>,
    /// Length of each 500 Hz baseline, s (the hot ping-pongs run a fifth of it; 0: no baselines).
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub baseline_duration: f64,
    /// The controller busy-waits this long per estimate (to check the attribution), µs.
    #[arg(long, value_name = "US", default_value_t = 0.0)]
    pub inject_delay_us: f64,
    /// Stack instance (default: a fresh one per run).
    #[arg(long, value_name = "NAME")]
    pub instance: Option<String>,
    /// Run the Zenoh bridge beside the stack (its `[bridge]` file, as `se3 run --bridge`):
    /// what the bridge costs the loop.
    #[arg(long, value_name = "FILE")]
    pub bridge: Option<PathBuf>,
    /// iceoryx2 file prefix (default: iceoryx2's).
    #[arg(long, value_name = "PREFIX")]
    pub iceoryx_prefix: Option<String>,
    #[arg(long, value_enum, hide = true)]
    pub role: Option<Role>,
    #[arg(long, value_name = "DIR", hide = true)]
    pub bin_dir: Option<PathBuf>,
}

impl Default for LatencyArgs {
    fn default() -> Self {
        Self {
            config: None,
            duration: 30.0,
            wait: WaitArg::Event,
            rt: false,
            placement: PlacementArg::Auto,
            cpus: Vec::new(),
            load: false,
            json: None,
            plots: None,
            timing_logs: None,
            baseline_duration: 10.0,
            inject_delay_us: 0.0,
            instance: None,
            bridge: None,
            iceoryx_prefix: None,
            role: None,
            bin_dir: None,
        }
    }
}

impl LatencyArgs {
    /// `--cpus`, or the CPUs this process may run on.
    fn cpus(&self) -> Vec<usize> {
        if self.cpus.is_empty() {
            os::allowed_cpus()
        } else {
            self.cpus.clone()
        }
    }

    /// The `[latency]` table of these arguments; the baseline peers keep no log (`None`).
    fn latency_config(&self, log_dir: Option<&std::path::Path>) -> LatencyConfig {
        LatencyConfig {
            wait: self.wait.into(),
            log_dir: log_dir.map(|d| d.display().to_string()).unwrap_or_default(),
            realtime: self.rt,
            controller_delay_us: self.inject_delay_us,
            log_capacity: ((self.duration * 500.0 * 1.2) as u64 + 1000).max(2000),
            placement: self.placement.resolve(self.wait),
            cpus: self.cpus(),
            ..Default::default()
        }
    }
}

/// The host line of the report.
#[derive(Clone, Debug, Serialize)]
pub struct Host {
    pub cpu_model: String,
    pub cores: usize,
    pub kernel: String,
    pub kernel_version: String,
    pub preempt_rt: bool,
    /// `/sys/kernel/debug/sched/preempt` when readable.
    pub preempt_mode: Option<String>,
}

impl Host {
    pub fn probe() -> Self {
        let read = |p: &str| {
            std::fs::read_to_string(p)
                .ok()
                .map(|s| s.trim().to_string())
        };
        let cpu_model = read("/proc/cpuinfo")
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("model name"))
                    .and_then(|l| l.split_once(':'))
                    .map(|(_, v)| v.trim().to_string())
            })
            .unwrap_or_else(|| "unknown".into());
        let kernel_version = read("/proc/sys/kernel/version").unwrap_or_default();
        Self {
            cpu_model,
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            kernel: read("/proc/sys/kernel/osrelease").unwrap_or_default(),
            preempt_rt: read("/sys/kernel/realtime").as_deref() == Some("1")
                || kernel_version.contains("PREEMPT_RT"),
            kernel_version,
            preempt_mode: read("/sys/kernel/debug/sched/preempt"),
        }
    }
}

/// One row of the table.
#[derive(Clone, Debug, Serialize)]
pub struct HopReport {
    pub name: String,
    /// Upstream publish → downstream publish (wake-up + compute).
    pub total: Stats,
    /// Upstream publish → downstream receive.
    pub wake: Stats,
    /// Downstream receive → its publish (the process's compute per message).
    pub compute: Option<Stats>,
    /// Wake-up p99 over the bare 500 Hz iceoryx2 hop p99.
    pub wake_p99_ratio: Option<f64>,
}

/// The baselines' summaries.
#[derive(Clone, Debug, Serialize)]
pub struct BaselineReport {
    pub iceoryx_hop_500hz: Stats,
    pub iceoryx_hop_hot: Stats,
    pub uds_hop_500hz: Stats,
    pub uds_hop_hot: Stats,
    pub timer_lateness_500hz: Stats,
    /// Ticks of the bare timer more than 1 ms late: the host's stall rate,
    /// measured without the stack (compare with `stalls` / `ticks`).
    pub timer_stalls: u64,
    pub iceoryx_peer_cpu_percent: Option<f64>,
    pub scheduling: String,
}

/// Everything `se3 latency` measured.
#[derive(Clone, Debug, Serialize)]
pub struct LatencyReport {
    pub command: String,
    pub host: Host,
    pub wait: String,
    /// `--placement`, resolved (`os`, `one-cpu`, `split`, `alternate`).
    pub placement: String,
    pub rt_requested: bool,
    pub load: bool,
    pub duration_s: f64,
    pub injected_controller_delay_us: f64,
    /// The scheduling each process reported it obtained.
    pub scheduling: BTreeMap<String, String>,
    pub hops: Vec<HopReport>,
    pub end_to_end: Stats,
    /// Σ of the four bare 500 Hz hop p99s, µs, and end-to-end p99 over it.
    pub bare_hop_p99_sum_us: Option<f64>,
    pub end_to_end_p99_ratio: Option<f64>,
    /// What no wait strategy can beat in this run: 4 × the hot bare hop p50 +
    /// Σ of the three stages' compute p50, µs (the end-to-end p50's floor).
    pub end_to_end_p50_floor_us: Option<f64>,
    pub tick_lateness: Stats,
    pub tick_lateness_p99_ratio: Option<f64>,
    pub plant_compute: Stats,
    pub ticks: u64,
    pub deadline_misses: u64,
    /// Misses in ticks where the plant or a stage was stalled > 1 ms (the host).
    pub misses_in_stalls: u64,
    /// Ticks more than 1 ms late (host stalls).
    pub stalls: u64,
    pub sequence: BTreeMap<String, analysis::SeqCounts>,
    /// CPU over the run, % of one core, per process and in total.
    pub cpu_percent: BTreeMap<String, f64>,
    pub baselines: Option<BaselineReport>,
    pub run_failures: Vec<String>,
    pub run_lost_messages: u64,
}

/// The measurement plus the raw series (for the plots).
pub struct Measurement {
    pub report: LatencyReport,
    pub timing: StackTiming,
    pub baselines: Option<Baselines>,
    pub run: RunOutcome,
}

fn ratio(a: f64, b: f64) -> Option<f64> {
    (a.is_finite() && b.is_finite() && b > 0.0).then(|| a / b)
}

/// CPU hogs: one busy thread per core until dropped.
struct Load {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Load {
    fn start(n: usize) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let threads = (0..n)
            .map(|_| {
                let s = stop.clone();
                std::thread::spawn(move || {
                    let mut x = 0u64;
                    while !s.load(Ordering::Relaxed) {
                        x = std::hint::black_box(
                            x.wrapping_mul(6364136223846793005).wrapping_add(1),
                        );
                    }
                })
            })
            .collect();
        Self { stop, threads }
    }

    /// CPU time the hogs have used so far, s.
    fn cpu_seconds(&self) -> f64 {
        self.threads.iter().map(os::other_thread_cpu_seconds).sum()
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Runs the stack, analyses it and runs the baselines (the library entry point).
pub fn measure(args: &LatencyArgs, shutdown: &AtomicBool) -> Result<Measurement> {
    anyhow::ensure!(
        args.duration.is_finite() && args.duration >= 1.0,
        "--duration must be at least 1 s, got {}",
        args.duration
    );
    anyhow::ensure!(
        args.baseline_duration.is_finite() && args.baseline_duration >= 0.0,
        "--baseline-duration must be >= 0 s, got {}",
        args.baseline_duration
    );
    if args.rt && args.wait == WaitArg::Spin {
        anyhow::bail!(
            "--rt with --wait spin is refused: four busy-polling SCHED_FIFO processes on {} cores would starve the machine \
             (only RT throttling keeps it alive); use --wait hybrid with --rt",
            std::thread::available_parallelism().map_or(1, |n| n.get())
        );
    }
    static RUN: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let n = RUN.fetch_add(1, Ordering::Relaxed);
    let tag = format!("lat{}x{n}", std::process::id());
    let instance = args.instance.clone().unwrap_or_else(|| tag.clone());
    let log_dir = match &args.timing_logs {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("se3-latency-{tag}")),
    };
    std::fs::create_dir_all(&log_dir)
        .with_context(|| format!("cannot create {}", log_dir.display()))?;
    let cfg = args.latency_config(Some(&log_dir));
    let params = cfg.validate()?;
    let bin_dir = match &args.bin_dir {
        Some(d) => d.clone(),
        None => run::children::own_bin_dir()?,
    };
    let run_args = RunArgs {
        scenario: ScenarioArgs {
            config: args.config.clone(),
            duration: Some(args.duration),
            no_integral: false,
            controller: None,
        },
        lockstep: false,
        realtime: true,
        seed: None,
        csv: None,
        json: false,
        instance: Some(instance.clone()),
        iceoryx_prefix: args.iceoryx_prefix.clone(),
        busy_poll: false,
        restart: 0,
        plant: None,
        mission: None,
        bridge: args.bridge.clone(),
        bin_dir: Some(bin_dir.clone()),
        record: Default::default(),
        quiet: false,
    };
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let load = args.load.then(|| Load::start(cores));
    eprintln!(
        "se3 latency: {} s of the stack, wait {}, rt {}, load {}{}",
        args.duration,
        params.wait.as_str(),
        args.rt,
        args.load,
        if params.controller_delay_ns > 0 {
            format!(", controller delay {} µs", args.inject_delay_us)
        } else {
            String::new()
        }
    );
    // The launcher (this thread: supervision, recording, progress) follows the placement too.
    let allowed = os::allowed_cpus();
    let launcher_cpu = params.cpu_of("launcher");
    if let Some(c) = launcher_cpu
        && !os::pin_to_cpu(c)
    {
        eprintln!("se3 latency: cannot pin the launcher to CPU {c}; it runs unpinned");
    }
    // The launcher's CPU: this process's (its loop and its peer-watch thread), less the hogs'.
    let launcher_cpu_s =
        || os::process_cpu_seconds() - load.as_ref().map_or(0.0, Load::cpu_seconds);
    let launcher_cpu0 = launcher_cpu_s();
    let launched_at = std::time::Instant::now();
    let outcome = run::launch_with(&run_args, Some(&cfg), shutdown);
    let launcher_cpu_percent =
        100.0 * (launcher_cpu_s() - launcher_cpu0) / launched_at.elapsed().as_secs_f64();
    if launcher_cpu.is_some() {
        os::set_allowed_cpus(&allowed);
    }
    let outcome = outcome?;
    anyhow::ensure!(
        outcome.exit_code == 0,
        "the stack run failed (exit code {}): {:?}",
        outcome.exit_code,
        outcome.summary.failures
    );
    let log = |p: &str| TimingLog::load(&log_dir.join(format!("{p}.csv")));
    let timing = analysis::analyse(
        &log("plant")?,
        &log("sensors")?,
        &log("estimator")?,
        &log("controller")?,
        2_000_000,
    );
    if args.timing_logs.is_none() {
        let _ = std::fs::remove_dir_all(&log_dir);
    }
    let baselines = if args.baseline_duration > 0.0 && !shutdown.load(Ordering::Relaxed) {
        let setup = BaselineSetup {
            exe: bin_dir.join("se3"),
            instance: format!("{instance}-bl"),
            iceoryx_prefix: args.iceoryx_prefix.clone().unwrap_or_default(),
            latency: params.clone(),
            period_ns: 2_000_000,
            duration_s: args.baseline_duration,
        };
        Some(baseline::run_all(&setup, &|l| {
            eprintln!("se3 latency: {l}")
        })?)
    } else {
        None
    };
    drop(load);
    let report = build_report(
        args,
        &timing,
        baselines.as_ref(),
        &outcome,
        launcher_cpu_percent,
        Host::probe(),
    );
    Ok(Measurement {
        report,
        timing,
        baselines,
        run: outcome,
    })
}

/// The report of a latency run, from its records: the stack's timing logs analysed,
/// the baselines (when measured), the run's outcome and the launcher's CPU share (NaN:
/// not measured). A pure function of its inputs.
fn build_report(
    args: &LatencyArgs,
    timing: &StackTiming,
    baselines: Option<&Baselines>,
    outcome: &RunOutcome,
    launcher_cpu_percent: f64,
    host: Host,
) -> LatencyReport {
    let bare = baselines.map(|b| b.iceoryx_cadence.stats());
    let hops = timing
        .hops
        .iter()
        .map(|h| {
            let wake = h.wake.stats();
            HopReport {
                name: h.name.to_string(),
                total: h.total.stats(),
                wake,
                compute: h.compute.as_ref().map(LatencyHist::stats),
                wake_p99_ratio: bare.and_then(|b| ratio(wake.p99_us, b.p99_us)),
            }
        })
        .collect();
    let e2e = timing.end_to_end.stats();
    let lateness = timing.tick_lateness.stats();
    let bare_sum = bare.map(|b| b.p99_us * HOP_NAMES.len() as f64);
    let mut cpu = BTreeMap::new();
    let mut total = 0.0;
    for (name, p) in &outcome.summary.processes {
        if let Some(c) = p.cpu_percent {
            cpu.insert(name.clone(), c);
            total += c;
        }
    }
    // The launcher's share is measured over the whole launch (start-up included): an upper bound.
    if launcher_cpu_percent.is_finite() {
        cpu.insert("se3 (launcher)".to_string(), launcher_cpu_percent);
        total += launcher_cpu_percent;
    }
    cpu.insert("total".to_string(), total);
    let mut command = "se3 latency".to_string();
    command += &format!(
        " --duration {} --wait {}",
        args.duration,
        WaitStrategy::from(args.wait).as_str()
    );
    let placement = args.placement.resolve(args.wait);
    command += &format!(" --placement {}", placement.as_str());
    if args.rt {
        command += " --rt";
    }
    if args.load {
        command += " --load";
    }
    if args.inject_delay_us > 0.0 {
        command += &format!(" --inject-delay-us {}", args.inject_delay_us);
    }
    LatencyReport {
        command,
        host,
        wait: WaitStrategy::from(args.wait).as_str().to_string(),
        placement: placement.as_str().to_string(),
        rt_requested: args.rt,
        load: args.load,
        duration_s: args.duration,
        injected_controller_delay_us: args.inject_delay_us,
        scheduling: timing
            .scheduling
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect(),
        hops,
        end_to_end: e2e,
        bare_hop_p99_sum_us: bare_sum,
        end_to_end_p99_ratio: bare_sum.and_then(|s| ratio(e2e.p99_us, s)),
        end_to_end_p50_floor_us: baselines.map(|b| {
            let compute: f64 = timing
                .hops
                .iter()
                .filter_map(|h| h.compute.as_ref())
                .map(|c| c.stats().p50_us)
                .sum();
            b.iceoryx_hot.stats().p50_us * HOP_NAMES.len() as f64 + compute
        }),
        tick_lateness: lateness,
        tick_lateness_p99_ratio: baselines
            .and_then(|b| ratio(lateness.p99_us, b.timer.stats().p99_us)),
        plant_compute: timing.plant_compute.stats(),
        ticks: timing.ticks,
        deadline_misses: timing.deadline_misses,
        misses_in_stalls: timing.misses_in_stalls,
        stalls: timing.stalls,
        sequence: timing
            .seq
            .iter()
            .map(|(k, v)| (k.to_string(), *v))
            .collect(),
        cpu_percent: cpu,
        baselines: baselines.map(|b| BaselineReport {
            iceoryx_hop_500hz: b.iceoryx_cadence.stats(),
            iceoryx_hop_hot: b.iceoryx_hot.stats(),
            uds_hop_500hz: b.uds_cadence.stats(),
            uds_hop_hot: b.uds_hot.stats(),
            timer_lateness_500hz: b.timer.stats(),
            timer_stalls: b.timer.count_above_ns(analysis::STALL_NS),
            iceoryx_peer_cpu_percent: b.iceoryx_peer_cpu_percent,
            scheduling: b.scheduling.clone(),
        }),
        run_failures: outcome.summary.failures.clone(),
        run_lost_messages: outcome.summary.lost_messages,
    }
}

fn fmt_row(name: &str, s: &Stats, extra: &str) -> String {
    format!(
        "{name:<46} {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>9.1} {:>7}  {extra}\n",
        s.min_us, s.p50_us, s.p90_us, s.p99_us, s.p999_us, s.max_us, s.count
    )
}

fn opt(v: Option<f64>, f: impl Fn(f64) -> String) -> String {
    v.map_or("-".to_string(), f)
}

/// The table of the report, as printed.
pub fn render_table(r: &LatencyReport) -> String {
    let mut out = String::new();
    let h = &r.host;
    out += &format!(
        "host: {} × {} cores, kernel {}{}, preempt {}\n",
        h.cpu_model,
        h.cores,
        h.kernel,
        if h.preempt_rt { " PREEMPT_RT" } else { "" },
        h.preempt_mode.as_deref().unwrap_or("(unknown)")
    );
    out += &format!("run:  {}\n", r.command);
    for (p, s) in &r.scheduling {
        out += &format!("      {p:<15} {s}\n");
    }
    out += &format!(
        "\n{:<46} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9} {:>7}  vs bare hop p99\n",
        "latency [µs]", "min", "p50", "p90", "p99", "p99.9", "max", "count"
    );
    for hop in &r.hops {
        out += &fmt_row(&hop.name, &hop.total, "");
        out += &fmt_row(
            "    wake-up (publish → receive)",
            &hop.wake,
            &opt(hop.wake_p99_ratio, |x| format!("×{x:.2}")),
        );
        if let Some(c) = &hop.compute {
            out += &fmt_row("    compute (receive → publish)", c, "");
        }
    }
    out += &fmt_row(
        "end to end (truth k → command k at plant)",
        &r.end_to_end,
        &format!(
            "×{} of Σ4 bare hop p99 = {} µs",
            opt(r.end_to_end_p99_ratio, |x| format!("{x:.2}")),
            opt(r.bare_hop_p99_sum_us, |x| format!("{x:.1}"))
        ),
    );
    if let Some(f) = r.end_to_end_p50_floor_us {
        out += &format!(
            "{:<46} {:>17.1}  = 4 × hot hop p50 + Σ compute p50 (no wait strategy beats it)\n",
            "    floor of the end-to-end p50", f
        );
    }
    out += &fmt_row(
        "tick lateness (plant vs absolute deadline)",
        &r.tick_lateness,
        &format!(
            "×{} of bare timer p99",
            opt(r.tick_lateness_p99_ratio, |x| format!("{x:.2}"))
        ),
    );
    out += &fmt_row(
        "plant compute per tick (wake → truth)",
        &r.plant_compute,
        "",
    );
    if let Some(b) = &r.baselines {
        out += "baselines (same wait strategy, scheduling and placement)\n";
        out += &fmt_row("    iceoryx2 hop, 500 Hz cadence", &b.iceoryx_hop_500hz, "");
        out += &fmt_row(
            "    iceoryx2 hop, hot (back to back)",
            &b.iceoryx_hop_hot,
            "",
        );
        out += &fmt_row("    Unix datagram socket hop, 500 Hz", &b.uds_hop_500hz, "");
        out += &fmt_row("    Unix datagram socket hop, hot", &b.uds_hop_hot, "");
        out += &fmt_row(
            "    bare 500 Hz timer lateness",
            &b.timer_lateness_500hz,
            "",
        );
    }
    out += &format!(
        "\nticks {}  deadline misses {} ({:.2e}; {} in a tick with a stall > 1 ms, {} without)  \
         host stalls > 1 ms {} ({:.2e} of the plant's ticks{})\n",
        r.ticks,
        r.deadline_misses,
        r.deadline_misses as f64 / r.ticks.max(1) as f64,
        r.misses_in_stalls,
        r.deadline_misses - r.misses_in_stalls,
        r.stalls,
        r.stalls as f64 / r.tick_lateness.count.max(1) as f64,
        r.baselines.as_ref().map_or(String::new(), |b| format!(
            "; bare timer {} of {}: {:.2e}",
            b.timer_stalls,
            b.timer_lateness_500hz.count,
            b.timer_stalls as f64 / b.timer_lateness_500hz.count.max(1) as f64
        ))
    );
    let faults: u64 = r
        .hops
        .iter()
        .flat_map(|h| [h.total, h.wake])
        .chain([r.end_to_end, r.tick_lateness])
        .map(|s| s.negative + s.absurd)
        .sum();
    out += &format!("negative or absurd latencies: {faults}\n");
    for (k, s) in &r.sequence {
        out += &format!(
            "sequence {k:<26} received {:>7}  lost {}  reordered {}  log rows dropped {}\n",
            s.received, s.lost, s.reordered, s.dropped_rows
        );
    }
    out += "cpu [% of one core]:";
    for (k, v) in &r.cpu_percent {
        out += &format!("  {k} {v:.1}");
    }
    if let Some(c) = r
        .baselines
        .as_ref()
        .and_then(|b| b.iceoryx_peer_cpu_percent)
    {
        out += &format!("  (bare 500 Hz pong peer {c:.1})");
    }
    out += "\n";
    out
}

/// `se3 latency`: returns the exit code.
pub fn main(args: LatencyArgs, shutdown: &AtomicBool) -> Result<i32> {
    se3_node::logging::quiet_iceoryx_logs();
    if let Some(role) = args.role {
        let params = args.latency_config(None).validate()?;
        let instance = args
            .instance
            .as_deref()
            .context("--role needs --instance")?;
        match role {
            Role::Pong => baseline::pong(
                instance,
                args.iceoryx_prefix.as_deref().unwrap_or(""),
                &params,
                2_000_000,
            )?,
            Role::UdsPong => baseline::uds_pong(instance, &params, 2_000_000)?,
        }
        return Ok(0);
    }
    let m = measure(&args, shutdown)?;
    crate::outln!("{}", render_table(&m.report))?;
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&m.report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
        eprintln!("se3 latency: report written to {}", path.display());
    }
    if let Some(dir) = &args.plots {
        plots::write_all(
            dir,
            &plots::PlotInput {
                timing: &m.timing,
                baselines: m.baselines.as_ref(),
                command: &m.report.command,
            },
        )?;
        eprintln!("se3 latency: plots written to {}", dir.display());
    }
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::summary;

    /// The stack's timing over a steady synthetic loop (wake-ups and compute per stage).
    fn timing(ticks: u64, wake: [u64; 3], compute: [u64; 3]) -> StackTiming {
        let logs = analysis::synthetic(ticks, wake, compute, 25_000);
        analysis::analyse(
            &logs[0],
            &logs[1],
            &logs[2],
            &logs[3],
            analysis::SYNTHETIC_DT,
        )
    }

    fn hist(values_ns: &[i64]) -> LatencyHist {
        let mut h = LatencyHist::default();
        for v in values_ns {
            h.add_ns(*v);
        }
        h
    }

    fn outcome() -> RunOutcome {
        let mut record = summary::canned_record();
        record.failures = vec!["a canned failure".into()];
        RunOutcome {
            summary: summary::summarise(record),
            records: Vec::new(),
            extra: Vec::new(),
            exit_code: 0,
            preflight_warning: None,
        }
    }

    fn host() -> Host {
        Host {
            cpu_model: "test CPU".into(),
            cores: 2,
            kernel: "test".into(),
            kernel_version: "test".into(),
            preempt_rt: false,
            preempt_mode: None,
        }
    }

    #[test]
    fn the_report_carries_the_measured_hops_cpu_and_the_runs_outcome() {
        let t = timing(300, [20_000, 30_000, 40_000], [5_000, 50_000, 70_000]);
        let args = LatencyArgs {
            duration: 10.0,
            rt: true,
            inject_delay_us: 50.0,
            ..LatencyArgs::default()
        };
        let r = build_report(&args, &t, None, &outcome(), 3.0, host());
        assert_eq!(r.hops.len(), HOP_NAMES.len());
        for (h, m) in r.hops.iter().zip(&t.hops) {
            assert_eq!(h.name, m.name);
            assert_eq!(h.total.p50_us, m.total.stats().p50_us);
            assert!(h.wake_p99_ratio.is_none(), "no baseline, no ratio");
        }
        assert_eq!(r.end_to_end.p99_us, t.end_to_end.stats().p99_us);
        assert_eq!((r.ticks, r.deadline_misses), (t.ticks, t.deadline_misses));
        assert!(r.bare_hop_p99_sum_us.is_none() && r.end_to_end_p99_ratio.is_none());
        assert!(r.end_to_end_p50_floor_us.is_none() && r.baselines.is_none());
        // The canned run's plant used 25 % of a core; the launcher 3 %.
        assert_eq!(r.cpu_percent["se3-plant"], 25.0);
        assert_eq!(r.cpu_percent["se3 (launcher)"], 3.0);
        assert_eq!(r.cpu_percent["total"], 28.0);
        assert_eq!(r.run_failures, ["a canned failure"]);
        assert_eq!(r.run_lost_messages, 2 + 4 + 20);
        assert!(
            r.command.starts_with("se3 latency --duration 10 --wait "),
            "{}",
            r.command
        );
        assert!(r.command.contains(" --rt") && r.command.ends_with(" --inject-delay-us 50"));
        assert_eq!(r.host.cpu_model, "test CPU");
    }

    #[test]
    fn with_baselines_the_report_states_the_ratios_and_the_floor() {
        let t = timing(300, [20_000, 30_000, 40_000], [5_000, 50_000, 70_000]);
        let b = Baselines {
            iceoryx_cadence: hist(&[10_000; 100]),
            iceoryx_hot: hist(&[2_000; 100]),
            uds_cadence: hist(&[12_000; 100]),
            uds_hot: hist(&[3_000; 100]),
            timer: hist(&[4_000; 100]),
            iceoryx_peer_cpu_percent: Some(1.0),
            scheduling: "SCHED_OTHER".into(),
        };
        let r = build_report(
            &LatencyArgs::default(),
            &t,
            Some(&b),
            &outcome(),
            f64::NAN,
            host(),
        );
        let bare_p99 = b.iceoryx_cadence.stats().p99_us;
        let sum = r.bare_hop_p99_sum_us.expect("a sum of the bare hops");
        assert!((sum - 4.0 * bare_p99).abs() < 1e-9);
        let ratio = r.end_to_end_p99_ratio.expect("a ratio");
        assert!((ratio - r.end_to_end.p99_us / sum).abs() < 1e-9);
        for h in &r.hops {
            let w = h.wake_p99_ratio.expect("a wake ratio");
            assert!((w - h.wake.p99_us / bare_p99).abs() < 1e-9);
        }
        // The floor: four hot hops plus the three stages' compute.
        let compute: f64 = r
            .hops
            .iter()
            .filter_map(|h| h.compute)
            .map(|c| c.p50_us)
            .sum();
        let floor = r.end_to_end_p50_floor_us.expect("a floor");
        assert!((floor - (4.0 * b.iceoryx_hot.stats().p50_us + compute)).abs() < 1e-9);
        assert!(
            !r.cpu_percent.contains_key("se3 (launcher)"),
            "not measured"
        );
        assert_eq!(
            r.baselines.as_ref().map(|b| b.scheduling.as_str()),
            Some("SCHED_OTHER")
        );
    }
}
