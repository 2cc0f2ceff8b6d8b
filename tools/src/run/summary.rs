//! What `se3 run` reports: the summary (the keys of `se3 sim`, then the stack's) and one
//! report per process.

use std::collections::BTreeMap;

use se3_core::msg::{ProcessKind, Status};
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
    /// Context switches of its main thread per recorded tick while the run went
    /// on (lockstep on one CPU: one per stage and tick when the stages take
    /// their turns in the pipeline's order).
    pub context_switches_per_tick: Option<f64>,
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
    /// Why the run ended early or counts as failed ([`super::verdict`]), if it did.
    pub failures: Vec<String>,
    /// Children restarted by `--restart` ("se3-controller pid 123: killed by signal 9 (SIGKILL)").
    pub restarts: Vec<String>,
    pub processes: BTreeMap<String, ProcessReport>,
    /// `--record`/`--foxglove`: what was written and dropped, per topic.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recording: Option<crate::record::RecordingReport>,
}

/// What one process left behind, gathered by the launcher after the stop.
#[derive(Clone, Debug)]
pub struct ProcessRecord {
    pub kind: ProcessKind,
    pub pid: u32,
    /// How it ended, described (`None`: unknown).
    pub exit: Option<String>,
    /// It exited without being asked to.
    pub unexpected: bool,
    /// CPU time and context switches it used while the run went on.
    pub used: super::live::Usage,
    /// Its last status (all zero if it sent none).
    pub status: Status,
    pub restarts: u32,
    pub heartbeat_misses: u64,
}

impl ProcessRecord {
    /// A process of `kind` that reported nothing (yet).
    pub fn new(kind: ProcessKind, pid: u32) -> Self {
        Self {
            kind,
            pid,
            exit: None,
            unexpected: false,
            used: super::live::Usage::default(),
            status: Status::default(),
            restarts: 0,
            heartbeat_misses: 0,
        }
    }
}

/// Everything the summary of `se3 run` is made of, as the launcher recorded it: a
/// plain value, so [`summarise`] is a pure function with unit tests on canned records.
#[derive(Clone, Debug)]
pub struct RunRecord {
    /// The keys `se3 sim` reports, from the recorded ticks.
    pub base: Summary,
    pub preflight: crate::sim::Preflight,
    pub warnings: Vec<String>,
    /// Wall time from the start to the stop, s.
    pub wall_s: f64,
    /// The tick period, s.
    pub dt_s: f64,
    pub processes: Vec<ProcessRecord>,
    /// The last status of the vehicle (the plant or the driver) and of the estimator.
    pub vehicle: Status,
    pub estimator: Status,
    /// The launcher's own inlets: (received, rejected, lost).
    pub own: (u64, u64, u64),
    /// First and last truth publish stamps, ns, and the ticks between them.
    pub tick_span: Option<(u64, u64, u64)>,
    /// Truth `k` → command `k` per tick, µs (any order).
    pub loop_latencies_us: Vec<f64>,
    pub hops: recorder::HopLatencies,
    /// From the last command before the failsafe to the failsafe's truth, ms.
    pub failsafe_latency_ms: Option<f64>,
    pub estimator_position_rms_m: f64,
    pub ticks_missing: u64,
    /// The vehicle publishes no truth: the estimate was recorded in its place.
    pub truth_from_estimate: bool,
    pub lockstep: bool,
    pub pinned_cpu: Option<usize>,
    pub instance: String,
    pub seed: u64,
    /// The stack connected and flew (false: it never started).
    pub connected: bool,
    pub failures: Vec<String>,
    pub restarts: Vec<String>,
    pub recording: Option<crate::record::RecordingReport>,
}

/// The value at quantile `p` of ascending `sorted` (nearest rank; NaN when empty).
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// The summary of a run from its record (the failure policy is applied afterwards,
/// [`super::verdict::flight_failures`]).
pub fn summarise(r: RunRecord) -> RunSummary {
    let mut processes = BTreeMap::new();
    let (mut lost, mut rejected, mut misses, mut received) = (0u64, 0u64, 0u64, 0u64);
    for p in &r.processes {
        let s = &p.status;
        lost += s.lost;
        rejected += s.rejected;
        misses += s.deadline_misses;
        received += s.received;
        processes.insert(
            p.kind.executable().to_string(),
            ProcessReport {
                pid: p.pid,
                exit: p.exit.clone().unwrap_or_else(|| "unknown".into()),
                unexpected: p.unexpected,
                cpu_percent: p.used.cpu_seconds.map(|c| 100.0 * c / r.wall_s.max(1e-9)),
                context_switches_per_tick: p
                    .used
                    .context_switches
                    .zip(r.tick_span.map(|(_, _, ticks)| ticks).filter(|&t| t > 0))
                    .map(|(n, ticks)| n as f64 / ticks as f64),
                received: s.received,
                rejected: s.rejected,
                lost: s.lost,
                late: s.late,
                deadline_misses: s.deadline_misses,
                restarts: p.restarts,
                heartbeat_misses: p.heartbeat_misses,
            },
        );
    }
    let (loop_rate_hz, realtime_factor) = match r.tick_span {
        Some((t0, t1, n)) if t1 > t0 && n > 0 => {
            let rate = n as f64 / ((t1 - t0) as f64 * 1e-9);
            (rate, rate * r.dt_s)
        }
        _ => (f64::NAN, f64::NAN),
    };
    let mut lat = r.loop_latencies_us;
    lat.sort_by(f64::total_cmp);
    let mut failures = r.failures;
    if !r.connected && failures.is_empty() {
        failures.push("the stack did not start".to_string());
    }
    let (v, e) = (&r.vehicle, &r.estimator);
    RunSummary {
        base: r.base,
        preflight: r.preflight,
        warnings: r.warnings,
        loop_rate_hz,
        realtime_factor,
        late_ticks: v.late,
        skipped_deadlines: v.skipped_deadlines,
        received_messages: received + r.own.0,
        rejected_messages: rejected + r.own.1,
        lost_messages: lost + r.own.2,
        estimator_position_rms_m: if r.truth_from_estimate {
            f64::NAN
        } else {
            r.estimator_position_rms_m
        },
        saturated_imu_samples: e.saturated_imu_samples,
        estimator_divergences: e.estimator_divergences,
        estimator_recoveries: e.estimator_recoveries,
        estimator_resets: e.estimator_resets,
        truth_source: if r.truth_from_estimate {
            "estimate"
        } else {
            "vehicle"
        },
        stale_commands: v.stale_commands,
        failsafe_entries: v.failsafe_entries,
        failsafe_latency_ms: r.failsafe_latency_ms,
        deadline_misses: misses,
        tick_latency_max_us: (!r.lockstep).then_some(v.max_latency_ns as f64 * 1e-3),
        tick_latency_mean_us: (!r.lockstep && v.published > 1)
            .then(|| v.sum_latency_ns as f64 * 1e-3 / (v.published - 1) as f64),
        loop_latency_p50_us: percentile(&lat, 0.5),
        loop_latency_p99_us: percentile(&lat, 0.99),
        loop_latency_max_us: lat.last().copied().unwrap_or(f64::NAN),
        hops: r.hops,
        ticks_missing: r.ticks_missing,
        clock: if r.lockstep { "lockstep" } else { "realtime" }.to_string(),
        pinned_cpu: r.pinned_cpu,
        instance: r.instance,
        seed: r.seed,
        failures,
        restarts: r.restarts,
        processes,
        recording: r.recording,
    }
}

/// A run record of two processes (a plant at 25 % CPU, a controller that died), for
/// the tests of the reports built from it.
#[cfg(test)]
pub(crate) fn canned_record() -> RunRecord {
    let status = |received, rejected, lost, late, misses| Status {
        received,
        rejected,
        lost,
        late,
        deadline_misses: misses,
        ..Default::default()
    };
    RunRecord {
        base: crate::metrics::SummaryBuilder::new(10.0).finish(2.0),
        preflight: crate::sim::Preflight {
            f_r_min_n: 4.0,
            f_r_max_n: 5.0,
            u_bound_m_s2: 5.5,
            u_limit_m_s2: 8.3,
            warning: None,
        },
        warnings: vec![],
        wall_s: 2.0,
        dt_s: 0.002,
        processes: vec![
            ProcessRecord {
                exit: Some("exit code 0".into()),
                used: super::live::Usage {
                    cpu_seconds: Some(0.5),
                    context_switches: Some(20_000),
                },
                status: status(5000, 1, 2, 0, 1),
                ..ProcessRecord::new(ProcessKind::Plant, 11)
            },
            ProcessRecord {
                unexpected: true,
                status: status(4990, 3, 4, 5, 2),
                restarts: 1,
                heartbeat_misses: 2,
                ..ProcessRecord::new(ProcessKind::Controller, 12)
            },
        ],
        vehicle: Status {
            late: 7,
            published: 5001,
            max_latency_ns: 90_000,
            sum_latency_ns: 5000 * 20_000,
            failsafe_entries: 1,
            ..Default::default()
        },
        estimator: Status {
            estimator_divergences: 2,
            ..Default::default()
        },
        own: (100, 10, 20),
        tick_span: Some((1_000_000_000, 2_000_000_000, 10_000)),
        loop_latencies_us: vec![30.0, 10.0, 20.0, 1000.0, 40.0],
        hops: recorder::HopLatencies::default(),
        failsafe_latency_ms: Some(20.5),
        estimator_position_rms_m: 0.01,
        ticks_missing: 3,
        truth_from_estimate: false,
        lockstep: false,
        pinned_cpu: None,
        instance: "bench".into(),
        seed: 7,
        connected: true,
        failures: vec![],
        restarts: vec![],
        recording: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_are_summed_over_the_processes_and_the_launchers_own_inlets() {
        let s = summarise(canned_record());
        assert_eq!(s.received_messages, 5000 + 4990 + 100);
        assert_eq!(s.rejected_messages, 1 + 3 + 10);
        assert_eq!(s.lost_messages, 2 + 4 + 20);
        assert_eq!(s.deadline_misses, 3);
        assert_eq!((s.late_ticks, s.failsafe_entries), (7, 1));
        assert_eq!(s.estimator_divergences, 2);
        let c = &s.processes["se3-controller"];
        assert!(c.unexpected && c.exit == "unknown" && c.cpu_percent.is_none());
        assert_eq!((c.late, c.restarts, c.heartbeat_misses), (5, 1, 2));
        assert_eq!(s.processes["se3-plant"].cpu_percent, Some(25.0));
        // 20 000 switches over the 10 000 ticks between the first and the last truth.
        assert_eq!(
            s.processes["se3-plant"].context_switches_per_tick,
            Some(2.0)
        );
        assert_eq!(c.context_switches_per_tick, None);
    }

    #[test]
    fn rate_latency_quantiles_and_tick_latency_come_from_the_records() {
        let s = summarise(canned_record());
        // 10 000 ticks in 1 s of wall time at dt = 2 ms: 20x real time.
        assert!((s.loop_rate_hz - 10_000.0).abs() < 1e-9);
        assert!((s.realtime_factor - 20.0).abs() < 1e-9);
        assert_eq!(s.loop_latency_p50_us, 30.0);
        assert_eq!(s.loop_latency_p99_us, 1000.0);
        assert_eq!(s.loop_latency_max_us, 1000.0);
        assert_eq!(s.tick_latency_max_us, Some(90.0));
        assert_eq!(s.tick_latency_mean_us, Some(20.0));
        assert_eq!(s.clock, "realtime");
        let mut lockstep = canned_record();
        lockstep.lockstep = true;
        lockstep.tick_span = None;
        lockstep.loop_latencies_us.clear();
        let s = summarise(lockstep);
        assert!(s.tick_latency_max_us.is_none() && s.tick_latency_mean_us.is_none());
        assert!(s.loop_rate_hz.is_nan() && s.realtime_factor.is_nan());
        assert!(s.loop_latency_p50_us.is_nan() && s.loop_latency_max_us.is_nan());
        assert_eq!(s.clock, "lockstep");
    }

    #[test]
    fn a_vehicle_without_truth_reports_no_estimator_error_and_says_so() {
        let mut r = canned_record();
        r.truth_from_estimate = true;
        let s = summarise(r);
        assert!(s.estimator_position_rms_m.is_nan());
        assert_eq!(s.truth_source, "estimate");
        assert_eq!(summarise(canned_record()).truth_source, "vehicle");
    }

    #[test]
    fn a_stack_that_never_connected_fails_with_a_reason() {
        let mut r = canned_record();
        r.connected = false;
        assert_eq!(summarise(r.clone()).failures, ["the stack did not start"]);
        r.failures = vec!["se3-plant exited during startup: exit code 2".into()];
        assert_eq!(summarise(r).failures.len(), 1, "its own reason is kept");
    }

    #[test]
    fn percentiles_take_the_nearest_rank() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert_eq!(percentile(&v, 0.5), 3.0);
        assert_eq!(percentile(&v, 1.0), 4.0);
        assert!(percentile(&[], 0.5).is_nan());
    }
}
