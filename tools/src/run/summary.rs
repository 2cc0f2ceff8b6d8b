//! What `se3 run` reports: the summary (the keys of `se3 sim`, then the stack's) and one
//! report per process.

use std::collections::BTreeMap;

use serde::Serialize;

use super::recorder;
use crate::metrics::Summary;

/// Per-process results.
#[derive(Clone, Debug, Serialize)]
pub struct ProcessReport {
    pub pid: u32,
    /// How it ended ("exit code 0", "killed by signal 9 (SIGKILL)").
    pub exit: String,
    /// It exited without being asked to.
    pub unexpected: bool,
    /// CPU time over the run's wall time, % of one core (from /proc, before it stopped).
    pub cpu_percent: Option<f64>,
    /// Its last status counters.
    pub received: u64,
    pub rejected: u64,
    pub lost: u64,
    pub late: u64,
    pub deadline_misses: u64,
    /// Times it was restarted (`--restart`).
    pub restarts: u32,
    /// Heartbeat silences: no status for over 5 status periods (at least 0.5 s)
    /// while the run went on (a stalled or hung process), one per episode.
    pub heartbeat_misses: u64,
}

/// The summary of `se3 run`: the keys of `se3 sim`, then the stack's.
#[derive(Clone, Debug, Serialize)]
pub struct RunSummary {
    #[serde(flatten)]
    pub base: Summary,
    /// The preflight of `se3 sim` (feasibility, Remark 11), as in `se3 sim --json`.
    pub preflight: crate::sim::Preflight,
    /// What the launcher's own preflight flagged (e.g. a realtime rate the
    /// loop cannot keep); the run went on.
    pub warnings: Vec<String>,
    /// Achieved plant tick rate per wall second (lockstep: simulated ticks per wall second).
    pub loop_rate_hz: f64,
    /// Simulated seconds per wall second.
    pub realtime_factor: f64,
    /// Plant ticks that woke later than `stack.late_threshold_us` (realtime).
    pub late_ticks: u64,
    /// Plant tick deadlines skipped after a stall of over 100 ms (realtime): the
    /// schedule is re-anchored, so `loop_rate_hz` drops by these ticks.
    pub skipped_deadlines: u64,
    /// Messages received over all processes and the recorder.
    pub received_messages: u64,
    /// Messages lost (sequence gaps) over all processes and the recorder.
    pub lost_messages: u64,
    /// Messages rejected (non-finite, out of range) over all processes and the recorder.
    pub rejected_messages: u64,
    /// RMS of `|ρ̂ − ρ|` over the ticks with an initialized estimate, m.
    pub estimator_position_rms_m: f64,
    /// The estimator's health (its last status): accelerometer samples at full scale, times
    /// its estimate was declared diverged and recovered, and its re-initialisations from
    /// the fixes (with position resets). More divergences than recoveries at the end is a
    /// line in `failures`.
    pub saturated_imu_samples: u64,
    pub estimator_divergences: u64,
    pub estimator_recoveries: u64,
    pub estimator_resets: u64,
    /// What the tracking figures are measured on: `vehicle` (the plant's or a
    /// simulator driver's truth) or `estimate` (a driver without ground truth).
    pub truth_source: &'static str,
    /// Plant steps whose command was not that of the previous tick.
    pub stale_commands: u64,
    /// Times the plant entered its command-timeout failsafe.
    pub failsafe_entries: u64,
    /// Wall time from the last command before the latest failsafe entry to that
    /// entry's tick, ms (after a dead controller: how long the plant took to react).
    pub failsafe_latency_ms: Option<f64>,
    /// Input deadlines missed (silent peers) over all processes.
    pub deadline_misses: u64,
    /// Plant wake-up latency after its deadline, µs (realtime; `null` in lockstep).
    pub tick_latency_max_us: Option<f64>,
    pub tick_latency_mean_us: Option<f64>,
    /// Wall time from truth `k` to command `k` (the whole pipeline), µs.
    pub loop_latency_p50_us: f64,
    pub loop_latency_p99_us: f64,
    pub loop_latency_max_us: f64,
    /// Median latency of each hop of the loop.
    pub hops: recorder::HopLatencies,
    /// Ticks without a recorded truth or command (left out of the CSV; e.g. while a
    /// controller restarts, or after a run was cut short).
    pub ticks_missing: u64,
    pub clock: String,
    /// The CPU the four processes were pinned to (`stack.cpu_pinning`).
    pub pinned_cpu: Option<usize>,
    pub instance: String,
    pub seed: u64,
    /// Why the run ended early or counts as failed ([`verdict`]), if it did.
    pub failures: Vec<String>,
    /// Children restarted by `--restart` ("se3-controller pid 123: killed by signal 9 (SIGKILL)").
    pub restarts: Vec<String>,
    pub processes: BTreeMap<String, ProcessReport>,
    /// `--record`/`--foxglove`: what was written and dropped, per topic.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recording: Option<crate::record::RecordingReport>,
}
