//! Turns the per-process timing logs of one `se3 latency` run into
//! histograms: each hop of the loop split into wake-up (transport) and
//! compute, end to end, tick lateness, deadline misses, sequence gaps.
//!
//! Every latency is a difference of two `CLOCK_MONOTONIC` stamps taken on
//! the same host. A negative difference (a clock or bookkeeping fault) or an
//! absurd one (above [`ABSURD_NS`]) is counted in the histogram's summary and
//! left out of the percentiles; it is never dropped silently.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result};
use hdrhistogram::Histogram;
use serde::Serialize;

/// Latencies above this are counted as absurd (10 s).
pub const ABSURD_NS: i64 = 10_000_000_000;
/// Ticks at the start of the run left out (page faults, caches, connection set-up).
pub const WARMUP_TICKS: u64 = 25;
/// A tick lateness above this is counted as a host stall (the VM was descheduled).
pub const STALL_NS: u64 = 1_000_000;

/// One process's log as written by `se3_node::latency::TimingLog`.
#[derive(Clone, Debug, Default)]
pub struct TimingLog {
    pub info: String,
    pub dropped: u64,
    pub rows: Vec<[u64; 6]>,
}

impl TimingLog {
    pub fn parse(text: &str) -> Result<Self> {
        let mut log = TimingLog::default();
        let mut header_seen = false;
        for (i, line) in text.lines().enumerate() {
            if let Some(rest) = line.strip_prefix("# dropped ") {
                log.dropped = rest.trim().parse().context("bad dropped count")?;
            } else if let Some(rest) = line.strip_prefix("# ") {
                log.info = rest.to_string();
            } else if !header_seen {
                header_seen = true;
            } else if !line.is_empty() {
                let mut row = [0u64; 6];
                let mut n = 0;
                for (j, f) in line.split(',').enumerate() {
                    anyhow::ensure!(j < 6, "line {}: more than 6 fields", i + 1);
                    row[j] = f
                        .parse()
                        .with_context(|| format!("line {}: bad field {f:?}", i + 1))?;
                    n += 1;
                }
                anyhow::ensure!(n == 6, "line {}: {n} fields instead of 6", i + 1);
                log.rows.push(row);
            }
        }
        Ok(log)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read timing log {}", path.display()))?;
        Self::parse(&text).with_context(|| format!("in timing log {}", path.display()))
    }
}

/// A histogram of latencies in ns with the faults counted beside it.
#[derive(Clone, Debug)]
pub struct LatencyHist {
    pub hist: Histogram<u64>,
    pub negative: u64,
    pub absurd: u64,
}

impl Default for LatencyHist {
    fn default() -> Self {
        Self {
            // 1 ns .. 10 s, 3 significant digits.
            hist: Histogram::new_with_bounds(1, ABSURD_NS as u64, 3)
                .unwrap_or_else(|_| unreachable!("static bounds are valid")),
            negative: 0,
            absurd: 0,
        }
    }
}

impl LatencyHist {
    /// Records `to − from` (ns).
    pub fn add(&mut self, from_ns: u64, to_ns: u64) {
        self.add_ns(to_ns as i64 - from_ns as i64);
    }

    pub fn add_ns(&mut self, d: i64) {
        if d < 0 {
            self.negative += 1;
        } else if d > ABSURD_NS {
            self.absurd += 1;
        } else {
            // Zero is recorded as 1 ns (the lowest trackable value).
            let _ = self.hist.record(d.max(1) as u64);
        }
    }

    /// How many recorded values exceed `ns` (within the histogram's 3 digits).
    pub fn count_above_ns(&self, ns: u64) -> u64 {
        let h = &self.hist;
        if h.is_empty() || h.max() <= ns {
            return 0;
        }
        h.count_between(h.highest_equivalent(ns) + 1, h.max())
    }

    pub fn stats(&self) -> Stats {
        let h = &self.hist;
        let us = |v: u64| v as f64 * 1e-3;
        let n = h.len();
        let q = |p: f64| {
            if n == 0 {
                f64::NAN
            } else {
                us(h.value_at_quantile(p))
            }
        };
        Stats {
            count: n,
            min_us: if n == 0 { f64::NAN } else { us(h.min()) },
            p50_us: q(0.5),
            p90_us: q(0.9),
            p99_us: q(0.99),
            p999_us: q(0.999),
            max_us: if n == 0 { f64::NAN } else { us(h.max()) },
            mean_us: if n == 0 { f64::NAN } else { h.mean() * 1e-3 },
            negative: self.negative,
            absurd: self.absurd,
        }
    }
}

/// The summary of one histogram, µs.
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct Stats {
    pub count: u64,
    pub min_us: f64,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    pub mean_us: f64,
    /// Negative differences (never recorded in the percentiles).
    pub negative: u64,
    /// Differences above 10 s (never recorded in the percentiles).
    pub absurd: u64,
}

/// One hop of the loop: from the upstream publish to the downstream publish,
/// split into the downstream's wake-up and its compute.
#[derive(Clone, Debug)]
pub struct Hop {
    pub name: &'static str,
    pub total: LatencyHist,
    pub wake: LatencyHist,
    pub compute: Option<LatencyHist>,
}

/// Sequence bookkeeping of one input.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq, Eq)]
pub struct SeqCounts {
    pub received: u64,
    pub lost: u64,
    pub reordered: u64,
    /// Rows the process could not keep (its log was full).
    pub dropped_rows: u64,
}

fn seq_counts(log: &TimingLog) -> SeqCounts {
    let mut c = SeqCounts {
        dropped_rows: log.dropped,
        ..Default::default()
    };
    let mut last: Option<u64> = None;
    for r in &log.rows {
        c.received += 1;
        let seq = r[1];
        match last {
            Some(p) if seq <= p => c.reordered += 1,
            Some(p) => {
                c.lost += seq - p - 1;
                last = Some(seq);
            }
            None => last = Some(seq),
        }
    }
    c
}

/// The analysed stack run.
#[derive(Clone, Debug)]
pub struct StackTiming {
    pub hops: Vec<Hop>,
    pub end_to_end: LatencyHist,
    pub tick_lateness: LatencyHist,
    pub plant_compute: LatencyHist,
    /// Ticks analysed (after the warm-up).
    pub ticks: u64,
    /// Ticks whose command was not at the plant when the next tick needed it.
    pub deadline_misses: u64,
    /// Misses in a tick whose plant wake-up (that tick or the next) was more than
    /// [`STALL_NS`] late, or whose chain had a stage stalled that long (or one that
    /// never ran): a process off the CPU for a millisecond, i.e. the host.
    pub misses_in_stalls: u64,
    /// Ticks later than [`STALL_NS`] (host-side stalls).
    pub stalls: u64,
    /// Per input: sensors (truth), estimator (imu), controller (estimate), plant (command).
    pub seq: Vec<(&'static str, SeqCounts)>,
    /// (t s, tick lateness µs) per tick.
    pub lateness_series: Vec<(f64, f64)>,
    /// (t s, end-to-end µs) per tick with a command.
    pub e2e_series: Vec<(f64, f64)>,
    /// The scheduling each process reported.
    pub scheduling: Vec<(&'static str, String)>,
}

/// Hop names, in loop order.
pub const HOP_NAMES: [&str; 4] = [
    "plant → sensors (truth → imu)",
    "sensors → estimator (imu → estimate)",
    "estimator → controller (estimate → command)",
    "controller → plant (command)",
];

/// Joins the four logs by tick. `period_ns` is the tick period.
pub fn analyse(
    plant: &TimingLog,
    sensors: &TimingLog,
    estimator: &TimingLog,
    controller: &TimingLog,
    period_ns: u64,
) -> StackTiming {
    let by_tick = |log: &TimingLog| -> HashMap<u64, [u64; 6]> {
        log.rows.iter().map(|r| (r[0], *r)).collect()
    };
    let plant_rows = by_tick(plant);
    let ctrl = by_tick(controller);
    let stages = [by_tick(sensors), by_tick(estimator), by_tick(controller)];
    // Tick `k`'s chain was stalled: a stage took > STALL_NS from its input's
    // publication to its own (its compute is µs: it was off the CPU), or never ran.
    let chain_stalled = |k: u64| {
        stages.iter().any(|rows| {
            rows.get(&k)
                .is_none_or(|r| r[4].saturating_sub(r[2]) > STALL_NS)
        })
    };
    let late_ns = |k: u64| plant_rows.get(&k).map_or(0, |r| r[2].saturating_sub(r[1]));
    let stage = |log: &TimingLog, name: &'static str| {
        let mut hop = Hop {
            name,
            total: LatencyHist::default(),
            wake: LatencyHist::default(),
            compute: Some(LatencyHist::default()),
        };
        for r in log.rows.iter().filter(|r| r[0] >= WARMUP_TICKS) {
            hop.wake.add(r[2], r[3]);
            if let Some(c) = hop.compute.as_mut() {
                c.add(r[3], r[4]);
            }
            hop.total.add(r[2], r[4]);
        }
        hop
    };
    let mut hops = vec![
        stage(sensors, HOP_NAMES[0]),
        stage(estimator, HOP_NAMES[1]),
        stage(controller, HOP_NAMES[2]),
    ];
    let mut last_hop = Hop {
        name: HOP_NAMES[3],
        total: LatencyHist::default(),
        wake: LatencyHist::default(),
        compute: None,
    };
    let mut end_to_end = LatencyHist::default();
    let mut tick_lateness = LatencyHist::default();
    let mut plant_compute = LatencyHist::default();
    let (mut ticks, mut misses, mut stalls, mut misses_in_stalls) = (0, 0, 0, 0);
    let mut lateness_series = Vec::new();
    let mut e2e_series = Vec::new();
    let mut cmd_seq = TimingLog::default();
    let t0 = plant.rows.first().map_or(0, |r| r[1]);
    for r in &plant.rows {
        let k = r[0];
        let t = (r[1].saturating_sub(t0)) as f64 * 1e-9;
        if k >= 1 {
            tick_lateness.add(r[1], r[2]);
            plant_compute.add(r[2], r[3]);
            let late = r[2] as i64 - r[1] as i64;
            if late > STALL_NS as i64 {
                stalls += 1;
            }
            if k >= WARMUP_TICKS {
                lateness_series.push((t, late as f64 * 1e-3));
            }
        }
        if k < WARMUP_TICKS {
            continue;
        }
        // Only ticks whose successor was logged: the command of the last one had no deadline.
        if !plant_rows.contains_key(&(k + 1)) {
            continue;
        }
        ticks += 1;
        if r[4] == 0 {
            misses += 1;
            if late_ns(k) > STALL_NS || late_ns(k + 1) > STALL_NS || chain_stalled(k) {
                misses_in_stalls += 1;
            }
            continue;
        }
        cmd_seq.rows.push([k, r[5], 0, 0, 0, 0]);
        end_to_end.add(r[3], r[4]);
        e2e_series.push((t, (r[4] as i64 - r[3] as i64) as f64 * 1e-3));
        if let Some(c) = ctrl.get(&k) {
            last_hop.wake.add(c[4], r[4]);
            last_hop.total.add(c[4], r[4]);
        }
    }
    hops.push(last_hop);
    let _ = period_ns;
    let mut plant_seq = seq_counts(&cmd_seq);
    plant_seq.dropped_rows = plant.dropped;
    let info = |log: &TimingLog| log.info.clone();
    StackTiming {
        hops,
        end_to_end,
        tick_lateness,
        plant_compute,
        ticks,
        deadline_misses: misses,
        misses_in_stalls,
        stalls,
        seq: vec![
            ("se3-sensors (truth)", seq_counts(sensors)),
            ("se3-estimator (imu)", seq_counts(estimator)),
            ("se3-controller (estimate)", seq_counts(controller)),
            ("se3-plant (command)", plant_seq),
        ],
        lateness_series,
        e2e_series,
        scheduling: vec![
            ("se3-plant", info(plant)),
            ("se3-sensors", info(sensors)),
            ("se3-estimator", info(estimator)),
            ("se3-controller", info(controller)),
        ],
    }
}

/// The tick period of [`synthetic`] logs, ns.
#[cfg(test)]
pub(crate) const SYNTHETIC_DT: u64 = 2_000_000;

/// A synthetic loop (for tests): truth k published at k·dt + 10 µs, each stage wakes
/// `wake` ns after its input and computes `compute` ns; the plant gets the
/// command `back` ns after the controller published it.
#[cfg(test)]
pub(crate) fn synthetic(
    ticks: u64,
    wake: [u64; 3],
    compute: [u64; 3],
    back: u64,
) -> [TimingLog; 4] {
    let mut logs: [TimingLog; 4] = Default::default();
    for k in 0..ticks {
        let deadline = 1_000_000_000 + k * SYNTHETIC_DT;
        let truth = deadline + 10_000;
        let mut t = truth;
        for (i, log) in logs.iter_mut().skip(1).enumerate() {
            let rx = t + wake[i];
            let out = rx + compute[i];
            log.rows.push([k, k, t, rx, out, k]);
            t = out;
        }
        logs[0]
            .rows
            .push([k, deadline, deadline + 5_000, truth, t + back, k]);
    }
    logs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_above_a_bound_are_counted() {
        let mut h = LatencyHist::default();
        assert_eq!(h.count_above_ns(STALL_NS), 0);
        for d in [10_000, 999_000, 1_000_000, 1_003_000, 4_000_000] {
            h.add_ns(d);
        }
        assert_eq!(h.count_above_ns(STALL_NS), 2);
        assert_eq!(h.count_above_ns(0), 5);
        assert_eq!(h.count_above_ns(5_000_000), 0);
    }

    const DT: u64 = 2_000_000;

    fn run(logs: &[TimingLog; 4]) -> StackTiming {
        analyse(&logs[0], &logs[1], &logs[2], &logs[3], DT)
    }

    #[test]
    fn hops_add_up_to_the_end_to_end_latency() {
        let logs = synthetic(
            200,
            [20_000, 30_000, 40_000],
            [5_000, 50_000, 70_000],
            25_000,
        );
        let s = run(&logs);
        let p50 = |h: &LatencyHist| h.stats().p50_us;
        assert!((p50(&s.hops[0].total) - 25.0).abs() < 0.1);
        assert!((p50(&s.hops[1].wake) - 30.0).abs() < 0.1);
        assert!((p50(s.hops[2].compute.as_ref().expect("compute")) - 70.0).abs() < 0.1);
        assert!((p50(&s.hops[3].total) - 25.0).abs() < 0.1);
        let sum: f64 = s.hops.iter().map(|h| p50(&h.total)).sum();
        assert!((p50(&s.end_to_end) - sum).abs() < 0.5, "{sum}");
        assert!((p50(&s.tick_lateness) - 5.0).abs() < 0.01);
        // The warm-up and the last tick (no successor) are left out.
        assert_eq!(s.ticks, 200 - WARMUP_TICKS - 1);
        assert_eq!(s.deadline_misses, 0);
    }

    #[test]
    fn a_delay_in_one_stage_shows_in_that_hop_and_end_to_end_only() {
        let base = run(&synthetic(300, [20_000; 3], [10_000; 3], 20_000));
        let slow = run(&synthetic(
            300,
            [20_000; 3],
            [10_000, 10_000, 510_000],
            20_000,
        ));
        let d = |i: usize| slow.hops[i].total.stats().p50_us - base.hops[i].total.stats().p50_us;
        assert!((d(2) - 500.0).abs() < 1.0, "{}", d(2));
        for i in [0, 1, 3] {
            assert!(d(i).abs() < 0.1, "hop {i}: {}", d(i));
        }
        let e2e = slow.end_to_end.stats().p50_us - base.end_to_end.stats().p50_us;
        assert!((e2e - 500.0).abs() < 1.0, "{e2e}");
    }

    #[test]
    fn negative_and_absurd_latencies_are_counted_not_recorded() {
        let mut h = LatencyHist::default();
        h.add(100, 50);
        h.add(0, 20_000_000_000);
        h.add(100, 1_100);
        let s = h.stats();
        assert_eq!((s.count, s.negative, s.absurd), (1, 1, 1));
        assert!((s.p50_us - 1.0).abs() < 0.01);
    }

    #[test]
    fn gaps_and_reorders_in_sequence_numbers_are_counted() {
        let mut log = TimingLog::default();
        for seq in [0, 1, 2, 5, 4, 6] {
            log.rows.push([seq, seq, 0, 0, 0, 0]);
        }
        let c = seq_counts(&log);
        assert_eq!((c.received, c.lost, c.reordered), (6, 2, 1));
    }

    #[test]
    fn a_missing_command_is_a_deadline_miss() {
        let mut logs = synthetic(100, [1_000; 3], [1_000; 3], 1_000);
        logs[0].rows[60][4] = 0;
        let s = run(&logs);
        assert_eq!(s.deadline_misses, 1);
        assert_eq!(s.misses_in_stalls, 0, "nothing was stalled");
        assert_eq!(s.end_to_end.stats().count, s.ticks - 1);
    }

    #[test]
    fn a_miss_in_a_stalled_tick_is_told_apart() {
        let mut logs = synthetic(100, [1_000; 3], [1_000; 3], 1_000);
        // Tick 40: the estimator published 1.5 ms after its input (off the CPU).
        logs[0].rows[40][4] = 0;
        logs[2].rows[40][4] += 1_500_000;
        // Tick 50: the plant woke 1.2 ms late for tick 51.
        logs[0].rows[50][4] = 0;
        logs[0].rows[51][2] += 1_200_000;
        // Tick 60: the controller never ran.
        logs[0].rows[60][4] = 0;
        logs[3].rows.retain(|r| r[0] != 60);
        // Tick 70: a miss with nothing stalled.
        logs[0].rows[70][4] = 0;
        let s = run(&logs);
        assert_eq!((s.deadline_misses, s.misses_in_stalls), (4, 3));
        assert_eq!(s.stalls, 1);
    }

    #[test]
    fn logs_round_trip_through_their_csv_form() {
        let text = "# plant: SCHED_OTHER\n# dropped 3\na,b,c,d,e,f\n1,2,3,4,5,6\n7,8,9,10,11,12\n";
        let log = TimingLog::parse(text).expect("parse");
        assert_eq!(log.info, "plant: SCHED_OTHER");
        assert_eq!(log.dropped, 3);
        assert_eq!(log.rows, vec![[1, 2, 3, 4, 5, 6], [7, 8, 9, 10, 11, 12]]);
        assert!(TimingLog::parse("h\n1,2\n").is_err());
    }
}
