//! Latency measurement (`se3 latency`): the `[latency]` table of the resolved
//! file ([`LatencyConfig`]) selects the [`WaitStrategy`] of every node, the
//! `--rt` scheduling and the controller's injected delay; [`TimingLog`] keeps
//! one preallocated row of stamps per message and writes it as CSV at exit.

use crate::os::{allowed_cpus, pin_to_cpu, scheduling_policy, set_timer_slack_ns, try_realtime};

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

#[cfg(test)]
mod tests {
    use super::*;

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
}
