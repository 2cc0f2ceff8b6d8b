//! [`PeriodicTimer`]: the plant's realtime tick on absolute deadlines
//! (`clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`), so it never drifts;
//! [`crate::os::set_timer_slack_ns`] removes the ~50 µs default timer slack.

use se3_core::time::monotonic_ns;

use crate::latency::WaitStrategy;
use crate::os::{sleep_until_ns, spin_until_ns};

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
    use std::time::Duration;

    use super::*;
    use crate::os::set_timer_slack_ns;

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
