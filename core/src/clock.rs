//! Time base of the process stack.
//!
//! - Wall time is `CLOCK_MONOTONIC` in ns ([`monotonic_ns`]), shared by every
//!   process on one host: message headers carry it, so hop latencies can be
//!   computed across processes.
//! - Simulated time is `tick · dt` ([`TimeBase`]); delays and rates are defined
//!   in it, so they mean the same in realtime and lockstep.
//! - [`PeriodicTimer`] is the plant's realtime tick: absolute deadlines
//!   (`clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`), so it never drifts;
//!   [`set_timer_slack_ns`] removes the ~50 µs default timer slack.
//! - [`try_realtime`] optionally raises a thread to `SCHED_FIFO` and locks memory.
//! - Latency measurement (`se3 latency`): the `[latency]` table of the resolved
//!   file ([`LatencyConfig`]) selects the [`WaitStrategy`] of every node, the
//!   `--rt` scheduling and the controller's injected delay; [`TimingLog`] keeps
//!   one preallocated row of stamps per message and writes it as CSV at exit.

#![allow(unsafe_code)] // libc calls; each one is a thin wrapper with a SAFETY note.

use std::time::Duration;

/// `CLOCK_MONOTONIC` now, ns.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC is always available on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns` (absolute, restarts after signals
/// unless `stop` returns true). Returns immediately if the deadline has passed: without
/// entering the kernel, because `clock_nanosleep` on a past deadline is not free (27 µs p50
/// on the 2-vCPU VM of docs/latency.md, which spin and hybrid ticks used to pay after spinning).
pub fn sleep_until_ns(deadline_ns: u64, stop: impl Fn() -> bool) {
    if monotonic_ns() >= deadline_ns {
        return;
    }
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR || stop() {
            return;
        }
    }
}

/// Sets this thread's timer slack (`PR_SET_TIMERSLACK`); 1 ns makes sleeps wake on time.
/// Returns false if the kernel refused.
pub fn set_timer_slack_ns(slack_ns: u64) -> bool {
    // SAFETY: PR_SET_TIMERSLACK takes an unsigned long by value and touches no memory of ours.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, slack_ns as libc::c_ulong, 0, 0, 0) == 0 }
}

/// Moves the calling thread to `SCHED_IDLE`: it runs only when its CPU has
/// nothing else to do, and any other thread that wakes there preempts it at
/// once (for housekeeping that must never delay the pipeline). Any thread may
/// lower itself so; returns false if the kernel refused.
pub fn set_idle_priority() -> bool {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) == 0 }
}

/// What [`try_realtime`] managed to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RealtimeSetup {
    pub fifo: bool,
    pub memory_locked: bool,
}

/// Raises the calling thread to `SCHED_FIFO` at `priority` (1..=99; 0 leaves the
/// scheduling alone) and, if `lock_memory`, calls `mlockall(MCL_CURRENT | MCL_FUTURE)`.
/// Failures are reported, not fatal (unprivileged runs stay at normal priority).
pub fn try_realtime(priority: u32, lock_memory: bool) -> RealtimeSetup {
    let mut out = RealtimeSetup {
        fifo: false,
        memory_locked: false,
    };
    if priority > 0 {
        let param = libc::sched_param {
            sched_priority: priority.min(99) as libc::c_int,
        };
        // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
        out.fifo = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0;
    }
    if lock_memory {
        // SAFETY: mlockall takes flags by value.
        out.memory_locked = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0;
    }
    out
}

/// The CPUs this process may run on (`sched_getaffinity`), ascending.
pub fn allowed_cpus() -> Vec<usize> {
    // SAFETY: an all-zero cpu_set_t is a valid empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `set` is a valid, writable cpu_set_t of the size passed.
    let rc = unsafe { libc::sched_getaffinity(0, size_of::<libc::cpu_set_t>(), &mut set) };
    if rc != 0 {
        return Vec::new();
    }
    // SAFETY: CPU_ISSET only reads `set`; the index is below CPU_SETSIZE.
    (0..libc::CPU_SETSIZE as usize)
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect()
}

/// Restricts this process (its calling thread and the threads it creates
/// afterwards) to `cpu`. Returns false if the kernel refused.
pub fn pin_to_cpu(cpu: usize) -> bool {
    if cpu >= libc::CPU_SETSIZE as usize {
        return false;
    }
    // SAFETY: an all-zero cpu_set_t is a valid empty set; CPU_SET writes inside it.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    unsafe { libc::CPU_SET(cpu, &mut set) };
    // SAFETY: `set` is a valid cpu_set_t of the size passed; pid 0 is the calling thread.
    unsafe { libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) == 0 }
}

/// Restricts the calling thread to the `cpus` (e.g. back to what
/// [`allowed_cpus`] returned before a [`pin_to_cpu`]). Returns false if refused.
pub fn set_allowed_cpus(cpus: &[usize]) -> bool {
    // SAFETY: an all-zero cpu_set_t is a valid empty set; CPU_SET writes inside it.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in cpus.iter().filter(|&&c| c < libc::CPU_SETSIZE as usize) {
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    // SAFETY: `set` is a valid cpu_set_t of the size passed; pid 0 is the calling thread.
    !cpus.is_empty()
        && unsafe { libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) == 0 }
}

/// User + system time of `getrusage(who)`, s (NaN if it fails).
fn rusage_cpu_seconds(who: libc::c_int) -> f64 {
    // SAFETY: an all-zero rusage is valid; getrusage writes inside it.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `u` is a valid, writable rusage.
    if unsafe { libc::getrusage(who, &mut u) } != 0 {
        return f64::NAN;
    }
    let s = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    s(u.ru_utime) + s(u.ru_stime)
}

/// CPU time the whole process has used (all threads, user + system), s (`RUSAGE_SELF`).
pub fn process_cpu_seconds() -> f64 {
    rusage_cpu_seconds(libc::RUSAGE_SELF)
}

/// CPU time another (running) thread of this process has used so far, s
/// (`pthread_getcpuclockid`); NaN if the kernel refuses.
pub fn other_thread_cpu_seconds<T>(thread: &std::thread::JoinHandle<T>) -> f64 {
    use std::os::unix::thread::JoinHandleExt;
    let mut clock: libc::clockid_t = 0;
    // SAFETY: the pthread_t is that of a thread not yet joined; `clock` is writable.
    if unsafe { libc::pthread_getcpuclockid(thread.as_pthread_t(), &mut clock) } != 0 {
        return f64::NAN;
    }
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec.
    if unsafe { libc::clock_gettime(clock, &mut ts) } != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Asks the kernel to send `signal` to this process when its parent dies
/// (`PR_SET_PDEATHSIG`), so children of a killed launcher do not linger.
pub fn die_with_parent(signal: i32) -> bool {
    // SAFETY: PR_SET_PDEATHSIG takes the signal number by value.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, signal as libc::c_ulong, 0, 0, 0) == 0 }
}

/// How a node waits for its next input (`se3 latency --wait`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WaitStrategy {
    /// Sleep in the iceoryx2 listener (event service) until the publisher notifies.
    #[default]
    Event,
    /// Poll the subscriber, yielding the CPU between polls (one core's worth per process).
    Spin,
    /// Sleep until shortly before the next message is due (one period after the
    /// last), poll within a short window around that moment, then sleep in the listener.
    Hybrid,
}

impl WaitStrategy {
    pub fn as_str(self) -> &'static str {
        match self {
            WaitStrategy::Event => "event",
            WaitStrategy::Spin => "spin",
            WaitStrategy::Hybrid => "hybrid",
        }
    }
}

/// Where the processes of a latency run run (`latency.placement`).
///
/// On the 2-vCPU VM of docs/latency.md a wake-up that crosses vCPUs costs
/// ≈ 35 µs (the woken vCPU was halted: the host must run it again), one on the
/// same vCPU ≈ 1 µs, so where the stages sit matters more than how they wait.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Placement {
    /// The OS places every process (default; what `se3 run` does in realtime).
    #[default]
    Os,
    /// Every stage and the baselines on one CPU (the last allowed): no wake-up
    /// inside the pipeline crosses CPUs. The launcher, which polls its
    /// recorder and wakes nobody, runs on the first, off the chain's CPU.
    OneCpu,
    /// The plant alone on the first allowed CPU, sensors, estimator,
    /// controller and the launcher on the last: two hops cross CPUs (truth,
    /// command), the two in between stay on one.
    Split,
    /// Consecutive stages on different CPUs (plant and estimator on the first
    /// allowed CPU, sensors and controller on the second): every hop crosses CPUs.
    Alternate,
}

/// The process each pipeline stage waits for (its upstream).
pub fn upstream_of(process: &str) -> Option<&'static str> {
    match process {
        "sensors" => Some("plant"),
        "estimator" => Some("sensors"),
        "controller" => Some("estimator"),
        "plant" => Some("controller"),
        _ => None,
    }
}

impl Placement {
    pub fn as_str(self) -> &'static str {
        match self {
            Placement::Os => "os",
            Placement::OneCpu => "one-cpu",
            Placement::Split => "split",
            Placement::Alternate => "alternate",
        }
    }

    /// The CPU of `process` (`plant`, `sensors`, `estimator`, `controller`,
    /// `launcher`) among the `cpus` (ascending), or `None` to leave it to the OS.
    pub fn cpu_of(self, process: &str, cpus: &[usize]) -> Option<usize> {
        let (first, last) = (*cpus.first()?, *cpus.last()?);
        match self {
            Placement::Os => None,
            Placement::OneCpu => Some(if process == "launcher" { first } else { last }),
            Placement::Split => Some(if process == "plant" { first } else { last }),
            Placement::Alternate => Some(match process {
                "sensors" | "controller" => cpus.get(1).copied().unwrap_or(first),
                _ => first,
            }),
        }
    }

    /// Whether `process` and its upstream certainly share a CPU (then a hybrid
    /// wait blocks: a wake-up on the same CPU is cheap and polling would only
    /// take the CPU from the upstream that must run).
    pub fn shares_cpu_with_upstream(self, process: &str, cpus: &[usize]) -> bool {
        match (upstream_of(process), self.cpu_of(process, cpus)) {
            (Some(up), Some(mine)) => self.cpu_of(up, cpus) == Some(mine),
            _ => false,
        }
    }
}

/// `[latency]` of the resolved file: written by `se3 latency`, absent (all
/// defaults: event waits, no log, normal scheduling) in `se3 run`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LatencyConfig {
    /// Wait strategy of every node (default `event`).
    pub wait: WaitStrategy,
    /// Directory of the per-process timing logs; empty = no log (default).
    pub log_dir: String,
    /// `SCHED_FIFO` (priorities by process) and `mlockall` in every node (default false).
    pub realtime: bool,
    /// Controller: busy-wait this long per estimate before publishing, µs (default 0).
    pub controller_delay_us: f64,
    /// Hybrid: start polling this long before the next message is due, µs (default 150).
    pub hybrid_before_us: f64,
    /// Hybrid: stop polling this long after it was due, µs (default 250).
    pub hybrid_after_us: f64,
    /// Rows each log can hold (default 1 800 000 = 1 h at 500 Hz; preallocated only when logging).
    pub log_capacity: u64,
    /// CPU placement of the processes (default `os`: no pinning).
    pub placement: Placement,
    /// The CPUs the placement chooses from (default empty: the CPUs this
    /// process may run on; `se3 latency` writes its own set, which children
    /// forked from a pinned thread would otherwise not see).
    pub cpus: Vec<usize>,
}

impl Default for LatencyConfig {
    fn default() -> Self {
        Self {
            wait: WaitStrategy::Event,
            log_dir: String::new(),
            realtime: false,
            controller_delay_us: 0.0,
            hybrid_before_us: 150.0,
            hybrid_after_us: 250.0,
            log_capacity: 1_800_000,
            placement: Placement::Os,
            cpus: Vec::new(),
        }
    }
}

/// Why a [`LatencyConfig`] was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LatencyConfigError {
    #[error("latency.{field} must be in [0, {max}] µs, got {value}")]
    OutOfRange {
        field: &'static str,
        max: f64,
        value: f64,
    },
}

/// Validated [`LatencyConfig`], durations in ns.
#[derive(Clone, Debug, PartialEq)]
pub struct LatencyParams {
    pub wait: WaitStrategy,
    pub log_dir: Option<std::path::PathBuf>,
    pub realtime: bool,
    pub controller_delay_ns: u64,
    pub hybrid_before_ns: u64,
    pub hybrid_after_ns: u64,
    pub log_capacity: usize,
    pub placement: Placement,
    /// The CPUs the placement chooses from, ascending, never empty unless the kernel refused to tell.
    pub cpus: Vec<usize>,
}

impl LatencyParams {
    /// The CPU of `process` under the placement.
    pub fn cpu_of(&self, process: &str) -> Option<usize> {
        self.placement.cpu_of(process, &self.cpus)
    }

    /// How `process` waits for its input: `wait`, except that a hybrid wait
    /// blocks when the placement puts the process on its upstream's CPU.
    pub fn input_wait(&self, process: &str) -> WaitStrategy {
        if self.wait == WaitStrategy::Hybrid
            && self.placement.shares_cpu_with_upstream(process, &self.cpus)
        {
            WaitStrategy::Event
        } else {
            self.wait
        }
    }
}

impl Default for LatencyParams {
    fn default() -> Self {
        LatencyConfig::default()
            .validate()
            .unwrap_or_else(|_| unreachable!("the defaults are valid"))
    }
}

impl LatencyConfig {
    pub fn validate(&self) -> Result<LatencyParams, LatencyConfigError> {
        let us = |field: &'static str, value: f64, max: f64| {
            if value.is_finite() && (0.0..=max).contains(&value) {
                Ok((value * 1e3).round() as u64)
            } else {
                Err(LatencyConfigError::OutOfRange { field, max, value })
            }
        };
        Ok(LatencyParams {
            wait: self.wait,
            log_dir: (!self.log_dir.is_empty()).then(|| self.log_dir.clone().into()),
            realtime: self.realtime,
            controller_delay_ns: us("controller_delay_us", self.controller_delay_us, 1e5)?,
            hybrid_before_ns: us("hybrid_before_us", self.hybrid_before_us, 1e4)?,
            hybrid_after_ns: us("hybrid_after_us", self.hybrid_after_us, 1e4)?,
            log_capacity: self.log_capacity.min(10_000_000) as usize,
            placement: self.placement,
            cpus: if self.cpus.is_empty() {
                allowed_cpus()
            } else {
                let mut c = self.cpus.clone();
                c.sort_unstable();
                c.dedup();
                c
            },
        })
    }
}

/// `SCHED_FIFO` priority of each process under `--rt`: the plant's tick first,
/// then the pipeline back to front (a later stage finishes what an earlier began).
pub fn realtime_priority(process: &str) -> u32 {
    match process {
        "plant" => 80,
        "controller" => 70,
        "estimator" => 65,
        "sensors" => 60,
        _ => 50,
    }
}

/// The calling thread's scheduling policy, as text (`SCHED_OTHER`, `SCHED_FIFO 80`, ...).
pub fn scheduling_policy() -> String {
    // SAFETY: sched_getscheduler takes a pid by value (0: the calling thread).
    let policy = unsafe { libc::sched_getscheduler(0) };
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `param` is a valid, writable sched_param.
    let _ = unsafe { libc::sched_getparam(0, &mut param) };
    match policy {
        libc::SCHED_FIFO => format!("SCHED_FIFO {}", param.sched_priority),
        libc::SCHED_RR => format!("SCHED_RR {}", param.sched_priority),
        libc::SCHED_OTHER => "SCHED_OTHER".to_string(),
        libc::SCHED_BATCH => "SCHED_BATCH".to_string(),
        libc::SCHED_IDLE => "SCHED_IDLE".to_string(),
        p => format!("policy {p}"),
    }
}

/// Applies a node's latency settings: 1 ns timer slack, `latency.placement`, and `--rt`
/// (FIFO at [`realtime_priority`], `mlockall`); returns a line saying what was obtained
/// (logged by the node; refusals are not fatal).
pub fn apply_latency_scheduling(params: &LatencyParams, process: &str) -> String {
    set_timer_slack_ns(1);
    let pinned = apply_placement(params, process);
    if params.realtime {
        let rt = try_realtime(realtime_priority(process), true);
        if !rt.fifo || !rt.memory_locked {
            tracing::warn!(
                fifo = rt.fifo,
                mlockall = rt.memory_locked,
                "--rt refused by the system (needs CAP_SYS_NICE / CAP_IPC_LOCK or rlimits): continuing unprivileged"
            );
        }
        format!(
            "{}, mlockall {}{pinned}",
            scheduling_policy(),
            rt.memory_locked
        )
    } else {
        format!("{}, mlockall false{pinned}", scheduling_policy())
    }
}

/// Pins the calling thread where `latency.placement` puts `process`; returns
/// the suffix of the scheduling text (`", cpu 1"`, or empty when the OS places it).
pub fn apply_placement(params: &LatencyParams, process: &str) -> String {
    match params.cpu_of(process) {
        Some(c) if pin_to_cpu(c) => format!(", cpu {c}"),
        Some(c) => {
            tracing::warn!(
                cpu = c,
                "latency.placement: cannot pin to the CPU; running unpinned"
            );
            ", unpinned (refused)".to_string()
        }
        None => String::new(),
    }
}

/// Busy-waits `ns` (the controller's injected delay; never sleeps, so it costs exactly that CPU).
pub fn busy_wait_ns(ns: u64) {
    if ns == 0 {
        return;
    }
    let until = monotonic_ns() + ns;
    while monotonic_ns() < until {
        std::hint::spin_loop();
    }
}

/// Blocks until `fd` is readable or `timeout_ns` passed (`ppoll`, an hrtimer:
/// precise to the µs with 1 ns timer slack, unlike a socket's `SO_RCVTIMEO`,
/// which the kernel rounds up to whole jiffies, 4 ms at HZ=250). Returns true
/// if readable.
pub fn wait_readable(fd: &iceoryx2::prelude::FileDescriptor, timeout_ns: u64) -> bool {
    // SAFETY: the descriptor stays owned by its listener; we only poll it.
    wait_readable_raw(unsafe { fd.native_handle() }, timeout_ns)
}

/// [`wait_readable`] for any open descriptor (e.g. a Unix socket's `as_raw_fd()`).
pub fn wait_readable_raw(raw: i32, timeout_ns: u64) -> bool {
    let mut pfd = libc::pollfd {
        fd: raw,
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: (timeout_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (timeout_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask.
    let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
    rc > 0 && pfd.revents & libc::POLLIN != 0
}

/// Spins (yielding) until `deadline_ns`.
pub fn spin_until_ns(deadline_ns: u64, stop: impl Fn() -> bool) {
    while monotonic_ns() < deadline_ns && !stop() {
        std::thread::yield_now();
    }
}

/// The polling window of the hybrid wait (`Inlet::wait_with` of the services), ns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct WaitWindow {
    /// Expected interval between messages (the plant's tick period).
    pub period_ns: u64,
    /// Start polling this long before the next message is due.
    pub before_ns: u64,
    /// Stop polling this long after it was due.
    pub after_ns: u64,
}

impl WaitWindow {
    /// From the validated `[latency]` settings and the tick period.
    pub fn new(params: &LatencyParams, period_ns: u64) -> Self {
        Self {
            period_ns,
            before_ns: params.hybrid_before_ns,
            after_ns: params.hybrid_after_ns,
        }
    }
}

/// Columns of a pipeline node's timing log: the input's tick, sequence number
/// and publish stamp, the receive stamp, the output's publish stamp and sequence number.
pub const PIPELINE_COLUMNS: &str = "tick,in_seq,in_publish_ns,receive_ns,out_publish_ns,out_seq";
/// Columns of the plant's timing log: per tick `k`, the deadline it woke for,
/// the wake-up, the publish stamp of truth `k`, the receive stamp of command
/// `k` (0: never received) and that command's sequence number (`u64::MAX`: none).
pub const PLANT_COLUMNS: &str =
    "tick,deadline_ns,wake_ns,truth_publish_ns,command_receive_ns,command_seq";

/// The `[latency]` table of a node's resolved file, validated.
pub fn latency_params(
    cfg: &crate::services::ResolvedConfig,
) -> Result<LatencyParams, crate::services::NodeError> {
    let c: LatencyConfig = cfg.section("latency")?;
    c.validate()
        .map_err(|e| crate::services::NodeError::Config(e.to_string()))
}

/// How a pipeline node (sensors, estimator, controller) waits for its input
/// and logs its timing for `se3 latency`: the shared set-up of every node loop.
#[derive(Debug)]
pub struct PipelineTiming {
    pub params: LatencyParams,
    pub log: TimingLog,
    /// `--busy-poll` forces [`WaitStrategy::Spin`]; otherwise `latency.wait`.
    pub strategy: WaitStrategy,
    pub window: WaitWindow,
}

impl PipelineTiming {
    /// Reads `[latency]`, applies its scheduling to this process (`process`
    /// names it in logs) and prepares the timing log.
    pub fn new(
        ctx: &crate::services::NodeContext,
        process: &str,
    ) -> Result<Self, crate::services::NodeError> {
        let params = latency_params(&ctx.config)?;
        let mut log = TimingLog::new(&params, process, PIPELINE_COLUMNS);
        let sched = apply_latency_scheduling(&params, process);
        let strategy = if ctx.busy_poll {
            WaitStrategy::Spin
        } else {
            params.input_wait(process)
        };
        log.set_info(format!("{process}: {sched}, wait {}", strategy.as_str()));
        let window = WaitWindow::new(&params, ctx.time.dt_ns);
        Ok(Self {
            params,
            log,
            strategy,
            window,
        })
    }
}

/// Number of stamps per [`TimingLog`] row.
pub const TIMING_COLUMNS: usize = 6;

/// One process's stamps, one row per message, preallocated (recording never
/// allocates); written as CSV at exit. Disabled (capacity 0) without a log dir.
#[derive(Debug)]
pub struct TimingLog {
    path: Option<std::path::PathBuf>,
    columns: &'static str,
    info: String,
    rows: Vec<[u64; TIMING_COLUMNS]>,
    dropped: u64,
}

impl TimingLog {
    /// A log `<dir>/<process>.csv` with `columns` (comma-separated names of the 6 stamps).
    pub fn new(params: &LatencyParams, process: &str, columns: &'static str) -> Self {
        let path = params
            .log_dir
            .as_ref()
            .map(|d| d.join(format!("{process}.csv")));
        let capacity = if path.is_some() {
            params.log_capacity
        } else {
            0
        };
        Self {
            path,
            columns,
            info: String::new(),
            rows: Vec::with_capacity(capacity),
            dropped: 0,
        }
    }

    pub fn enabled(&self) -> bool {
        self.path.is_some()
    }

    /// Free text for the header line (the scheduling obtained, ...).
    pub fn set_info(&mut self, info: String) {
        self.info = info;
    }

    /// Appends a row (dropped and counted when the preallocated capacity is full).
    pub fn record(&mut self, row: [u64; TIMING_COLUMNS]) {
        if !self.enabled() {
            return;
        }
        if self.rows.len() < self.rows.capacity() {
            self.rows.push(row);
        } else {
            self.dropped += 1;
        }
    }

    pub fn rows(&self) -> &[[u64; TIMING_COLUMNS]] {
        &self.rows
    }

    /// Writes the CSV (`# info`, `# dropped N`, the header, the rows); a no-op when disabled.
    pub fn write(&self) -> std::io::Result<()> {
        use std::io::Write;
        let Some(path) = &self.path else {
            return Ok(());
        };
        let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(w, "# {}", self.info)?;
        writeln!(w, "# dropped {}", self.dropped)?;
        writeln!(w, "{}", self.columns)?;
        for r in &self.rows {
            writeln!(w, "{},{},{},{},{},{}", r[0], r[1], r[2], r[3], r[4], r[5])?;
        }
        w.flush()
    }
}

/// The run's simulated time base: tick `k` is at `t_k = k · dt`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TimeBase {
    /// Tick period, s.
    pub dt_s: f64,
    /// Tick period, ns (rounded).
    pub dt_ns: u64,
}

impl TimeBase {
    /// From a tick rate in Hz (must be positive and finite; checked by the config).
    pub fn from_rate_hz(rate_hz: f64) -> Self {
        let dt_s = 1.0 / rate_hz;
        Self {
            dt_s,
            dt_ns: (dt_s * 1e9).round() as u64,
        }
    }

    /// `t_k`, s, computed exactly as `se3 sim` does (`k as f64 · dt`).
    pub fn time_s(&self, tick: u64) -> f64 {
        tick as f64 * self.dt_s
    }

    /// `t_k`, ns, for message headers.
    pub fn time_ns(&self, tick: u64) -> u64 {
        tick.saturating_mul(self.dt_ns)
    }

    /// A time in ns as seconds: `tick · dt` exactly (as `se3 sim` computes it)
    /// when it falls on a tick, else `ns · 1e-9`.
    pub fn seconds_of_ns(&self, ns: u64) -> f64 {
        if self.dt_ns > 0 && ns.is_multiple_of(self.dt_ns) {
            self.time_s(ns / self.dt_ns)
        } else {
            ns as f64 * 1e-9
        }
    }

    /// A time in s as ns, on the tick grid when it is within 1 µs of a tick.
    pub fn ns_of_seconds(&self, t: f64) -> u64 {
        let k = (t / self.dt_s).round();
        if k >= 0.0 && (t - k * self.dt_s).abs() < 1e-6 {
            self.time_ns(k as u64)
        } else {
            (t.max(0.0) * 1e9).round() as u64
        }
    }

    /// The number of ticks in `duration_s` (rounded, as `se3 sim`).
    pub fn ticks_in(&self, duration_s: f64) -> u64 {
        (duration_s / self.dt_s).round() as u64
    }

    /// The number of whole ticks in a delay (rounded to the nearest tick).
    pub fn ticks_of(&self, delay: Duration) -> u64 {
        (delay.as_secs_f64() / self.dt_s).round() as u64
    }
}

/// Statistics of a periodic loop's wake-ups.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TickStats {
    /// Wake-ups.
    pub ticks: u64,
    /// Wake-ups later than the late threshold.
    pub late: u64,
    /// Deadlines skipped entirely because the loop fell behind by more than a period.
    pub overruns: u64,
    pub max_latency_ns: u64,
    pub sum_latency_ns: u64,
}

/// A drift-free periodic timer on absolute `CLOCK_MONOTONIC` deadlines.
#[derive(Clone, Debug)]
pub struct PeriodicTimer {
    period_ns: u64,
    next_ns: u64,
    late_threshold_ns: u64,
    stats: TickStats,
}

impl PeriodicTimer {
    /// The first deadline is one period after `start_ns`.
    pub fn new(start_ns: u64, period_ns: u64, late_threshold_ns: u64) -> Self {
        Self {
            period_ns,
            next_ns: start_ns + period_ns,
            late_threshold_ns,
            stats: TickStats::default(),
        }
    }

    /// The period, ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The next deadline, ns.
    pub fn next_deadline_ns(&self) -> u64 {
        self.next_ns
    }

    /// Sleeps until the next deadline and advances it by one period. Returns the
    /// wake-up latency, ns. If the loop fell more than `max_behind` periods behind
    /// (e.g. the VM was stalled), the schedule is re-anchored to now and the skipped
    /// deadlines are counted as overruns instead of being run back to back.
    pub fn wait(&mut self, max_behind: u64, stop: impl Fn() -> bool) -> u64 {
        sleep_until_ns(self.next_ns, stop);
        let now = monotonic_ns();
        let latency = now.saturating_sub(self.next_ns);
        self.stats.ticks += 1;
        self.stats.sum_latency_ns += latency;
        self.stats.max_latency_ns = self.stats.max_latency_ns.max(latency);
        if latency > self.late_threshold_ns {
            self.stats.late += 1;
        }
        let behind = latency / self.period_ns;
        if behind > max_behind {
            self.stats.overruns += behind;
            self.next_ns = now + self.period_ns;
        } else {
            self.next_ns += self.period_ns;
        }
        latency
    }

    pub fn stats(&self) -> TickStats {
        self.stats
    }

    /// As [`Self::wait`], with a wait strategy: `Event` sleeps to the deadline,
    /// `Spin` polls the clock (yielding) up to it, `Hybrid` sleeps until
    /// `spin_ns` before it and then polls. Returns (wake-up time, latency), ns.
    pub fn wait_with(
        &mut self,
        strategy: WaitStrategy,
        spin_ns: u64,
        max_behind: u64,
        stop: impl Fn() -> bool,
    ) -> (u64, u64) {
        let deadline = self.next_ns;
        match strategy {
            WaitStrategy::Event => sleep_until_ns(deadline, &stop),
            WaitStrategy::Spin => spin_until_ns(deadline, &stop),
            WaitStrategy::Hybrid => {
                sleep_until_ns(deadline.saturating_sub(spin_ns), &stop);
                while monotonic_ns() < deadline && !stop() {
                    std::hint::spin_loop();
                }
            }
        }
        let latency = self.wait(max_behind, stop);
        (deadline + latency, latency)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_time_advances() {
        let a = monotonic_ns();
        std::thread::sleep(Duration::from_millis(2));
        let b = monotonic_ns();
        assert!(b >= a + 2_000_000, "{a} {b}");
    }

    #[test]
    fn time_base_matches_the_simulators_arithmetic() {
        let tb = TimeBase::from_rate_hz(500.0);
        assert_eq!(tb.dt_ns, 2_000_000);
        assert_eq!(tb.time_s(1234), 1234.0 * (1.0 / 500.0));
        assert_eq!(tb.time_ns(1234), 2_468_000_000);
        assert_eq!(tb.ticks_in(30.0), 15_000);
        assert_eq!(tb.ticks_of(Duration::from_millis(100)), 50);
        assert_eq!(tb.seconds_of_ns(tb.time_ns(777)), tb.time_s(777));
        assert_eq!(tb.ns_of_seconds(tb.time_s(777)), 1_554_000_000);
        assert_eq!(tb.ns_of_seconds(0.0012345), 1_234_500);
    }

    #[test]
    fn this_process_may_run_on_some_cpu_and_can_be_pinned_to_it() {
        let cpus = allowed_cpus();
        assert!(!cpus.is_empty());
        // Pin a helper thread (not the test harness) and check its affinity.
        let last = *cpus.last().expect("one cpu");
        let pinned =
            std::thread::spawn(move || pin_to_cpu(last) && allowed_cpus() == vec![last]).join();
        assert_eq!(pinned.ok(), Some(true));
        assert!(!pin_to_cpu(1 << 20));
        let restored = std::thread::spawn(move || {
            pin_to_cpu(last) && set_allowed_cpus(&cpus) && allowed_cpus() == cpus
        })
        .join();
        assert_eq!(restored.ok(), Some(true));
        assert!(!set_allowed_cpus(&[]));
    }

    #[test]
    fn a_busy_thread_uses_cpu_time() {
        // The best of 5 tries: the host may take the vCPU away during one of them.
        let best = (0..5)
            .map(|_| {
                let t0 = process_cpu_seconds();
                busy_wait_ns(20_000_000);
                process_cpu_seconds() - t0
            })
            .fold(0.0, f64::max);
        assert!(best > 0.01, "{best} s of CPU for 20 ms of busy waiting");
    }

    #[test]
    fn another_threads_cpu_time_is_read_while_it_runs() {
        let (spun, spun_rx) = std::sync::mpsc::channel::<()>();
        let (done, done_rx) = std::sync::mpsc::channel::<()>();
        let worker = std::thread::spawn(move || {
            busy_wait_ns(100_000_000);
            let _ = spun.send(());
            let _ = done_rx.recv();
        });
        spun_rx.recv().expect("the worker spun");
        let cpu = other_thread_cpu_seconds(&worker);
        done.send(()).expect("the worker waits");
        worker.join().expect("worker");
        // 100 ms of spinning; the bound leaves room for a host stall of 80 ms.
        assert!(
            cpu > 0.02 && cpu < 1.0,
            "{cpu} s of CPU for 100 ms of busy waiting"
        );
    }

    #[test]
    fn placements_put_the_stages_on_one_cpu_or_alternate_them() {
        let two = [0, 1];
        for p in ["plant", "sensors", "estimator", "controller", "launcher"] {
            assert_eq!(Placement::Os.cpu_of(p, &two), None);
        }
        for p in ["plant", "sensors", "estimator", "controller"] {
            assert_eq!(Placement::OneCpu.cpu_of(p, &two), Some(1));
        }
        assert_eq!(Placement::OneCpu.cpu_of("launcher", &two), Some(0));
        let alt = |p| Placement::Alternate.cpu_of(p, &two);
        assert_eq!(
            [
                alt("plant"),
                alt("sensors"),
                alt("estimator"),
                alt("controller")
            ],
            [Some(0), Some(1), Some(0), Some(1)],
            "every hop crosses CPUs"
        );
        assert_eq!(Placement::Alternate.cpu_of("sensors", &[3]), Some(3));
        let split = |p| Placement::Split.cpu_of(p, &two);
        assert_eq!(
            [
                split("plant"),
                split("sensors"),
                split("estimator"),
                split("controller")
            ],
            [Some(0), Some(1), Some(1), Some(1)]
        );
        assert_eq!(split("launcher"), Some(1));
        assert_eq!(Placement::OneCpu.cpu_of("plant", &[]), None);
        let c: LatencyConfig = toml::from_str("placement = \"one-cpu\"").expect("toml");
        assert_eq!(c.placement, Placement::OneCpu);
        assert!(toml::from_str::<LatencyConfig>("placement = \"one\"").is_err());
    }

    #[test]
    fn a_hybrid_wait_polls_only_for_an_input_from_another_cpu() {
        let params = |placement| {
            LatencyConfig {
                wait: WaitStrategy::Hybrid,
                placement,
                cpus: vec![1, 0],
                ..Default::default()
            }
            .validate()
            .expect("valid")
        };
        let waits = |p: &LatencyParams| {
            ["plant", "sensors", "estimator", "controller"].map(|n| p.input_wait(n))
        };
        let (h, e) = (WaitStrategy::Hybrid, WaitStrategy::Event);
        let split = params(Placement::Split);
        assert_eq!(split.cpus, vec![0, 1]);
        assert_eq!(waits(&split), [h, h, e, e], "truth and command cross CPUs");
        assert_eq!(waits(&params(Placement::OneCpu)), [e; 4]);
        assert_eq!(waits(&params(Placement::Alternate)), [h; 4]);
        assert_eq!(waits(&params(Placement::Os)), [h; 4], "unknown: poll");
        let spin = LatencyConfig {
            wait: WaitStrategy::Spin,
            placement: Placement::OneCpu,
            ..Default::default()
        }
        .validate()
        .expect("valid");
        assert_eq!(spin.input_wait("sensors"), WaitStrategy::Spin);
    }

    #[test]
    fn sleeping_until_a_past_deadline_returns_at_once() {
        let past = monotonic_ns();
        // The fastest of 5 batches (a host stall hits one batch, not all): 1000
        // kernel sleeps on a past deadline take ≈ 27 ms on the VM of docs/latency.md,
        // 1000 clock reads a few µs.
        let fastest = (0..5)
            .map(|_| {
                let t0 = monotonic_ns();
                for _ in 0..1000 {
                    sleep_until_ns(past, || false);
                }
                monotonic_ns() - t0
            })
            .min()
            .unwrap_or(u64::MAX);
        assert!(fastest < 2_000_000, "{fastest} ns for 1000 calls");
    }

    #[test]
    fn latency_config_defaults_are_event_waits_without_a_log() {
        let p = LatencyConfig::default().validate().expect("defaults");
        assert_eq!(p.wait, WaitStrategy::Event);
        assert_eq!(p.log_dir, None);
        assert_eq!(p.controller_delay_ns, 0);
        let err = LatencyConfig {
            controller_delay_us: -1.0,
            ..Default::default()
        }
        .validate()
        .expect_err("negative");
        assert!(
            err.to_string().starts_with("latency.controller_delay_us"),
            "{err}"
        );
        let text = "wait = \"hybrid\"\ncontroller_delay_us = 500.0\n";
        let c: LatencyConfig = toml::from_str(text).expect("toml");
        assert_eq!(c.wait, WaitStrategy::Hybrid);
        assert_eq!(c.validate().expect("valid").controller_delay_ns, 500_000);
        assert!(toml::from_str::<LatencyConfig>("wiat = \"spin\"").is_err());
    }

    #[test]
    fn a_timing_log_keeps_rows_up_to_its_capacity_and_writes_them() {
        let dir = std::env::temp_dir().join(format!("se3-timing-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let params = LatencyConfig {
            log_dir: dir.display().to_string(),
            log_capacity: 2,
            ..Default::default()
        }
        .validate()
        .expect("valid");
        let mut log = TimingLog::new(&params, "unit", "a,b,c,d,e,f");
        for i in 0..3 {
            log.record([i, 1, 2, 3, 4, 5]);
        }
        assert_eq!(log.rows().len(), 2);
        log.write().expect("write");
        let text = std::fs::read_to_string(dir.join("unit.csv")).expect("read");
        assert!(text.contains("# dropped 1"), "{text}");
        assert!(text.contains("1,1,2,3,4,5"), "{text}");
        let _ = std::fs::remove_dir_all(&dir);
        let mut off = TimingLog::new(&LatencyParams::default(), "x", "a");
        off.record([0; 6]);
        assert!(!off.enabled() && off.rows().is_empty());
    }

    #[test]
    fn busy_wait_takes_at_least_the_delay() {
        let t0 = monotonic_ns();
        busy_wait_ns(300_000);
        assert!(monotonic_ns() - t0 >= 300_000);
    }

    #[test]
    fn periodic_timer_keeps_absolute_deadlines() {
        set_timer_slack_ns(1);
        let start = monotonic_ns();
        let mut timer = PeriodicTimer::new(start, 2_000_000, 1_000_000);
        for _ in 0..50 {
            timer.wait(10, || false);
        }
        let elapsed = monotonic_ns() - start;
        // 50 periods of 2 ms: never early, and no accumulated drift beyond one
        // late wake-up (the machine is shared, so the upper bound is loose).
        assert!(elapsed >= 100_000_000, "{elapsed}");
        assert!(elapsed < 100_000_000 + 50_000_000, "{elapsed}");
        if timer.stats().overruns == 0 {
            assert_eq!(timer.next_deadline_ns(), start + 51 * 2_000_000);
        }
        assert_eq!(timer.stats().ticks, 50);
    }

    #[test]
    fn a_stalled_timer_re_anchors_and_counts_the_deadlines_it_skipped() {
        let start = monotonic_ns();
        let mut timer = PeriodicTimer::new(start, 2_000_000, 1_000_000);
        timer.wait(10, || false);
        // A 60 ms stall is 30 periods: more than the 10 allowed behind.
        std::thread::sleep(Duration::from_millis(60));
        let latency = timer.wait(10, || false);
        let after = monotonic_ns();
        let st = timer.stats();
        assert_eq!(st.ticks, 2);
        assert!(st.overruns >= 29, "{st:?}");
        assert_eq!(st.overruns, latency / 2_000_000, "{st:?}");
        // Re-anchored: the next deadline is a period from now, not 30 periods ago.
        assert!(timer.next_deadline_ns() > after, "{st:?}");
        assert!(timer.next_deadline_ns() <= after + 2_000_000);
    }
}
