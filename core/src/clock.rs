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
/// unless `stop` returns true). Returns immediately if the deadline has passed.
pub fn sleep_until_ns(deadline_ns: u64, stop: impl Fn() -> bool) {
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

/// Asks the kernel to send `signal` to this process when its parent dies
/// (`PR_SET_PDEATHSIG`), so children of a killed launcher do not linger.
pub fn die_with_parent(signal: i32) -> bool {
    // SAFETY: PR_SET_PDEATHSIG takes the signal number by value.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, signal as libc::c_ulong, 0, 0, 0) == 0 }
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
}
