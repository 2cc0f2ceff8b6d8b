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
        self.woke_at(monotonic_ns(), max_behind)
    }

    /// The bookkeeping of a wake-up at `now_ns` (the clock is the caller's: [`Self::wait`]
    /// passes `CLOCK_MONOTONIC`, tests any time they like): the latency behind the
    /// deadline (returned, ns), the statistics, and the next deadline — one period
    /// later, or one period from `now_ns` after more than `max_behind` periods behind.
    pub fn woke_at(&mut self, now_ns: u64, max_behind: u64) -> u64 {
        let latency = now_ns.saturating_sub(self.next_ns);
        self.stats.ticks += 1;
        self.stats.sum_latency_ns += latency;
        self.stats.max_latency_ns = self.stats.max_latency_ns.max(latency);
        if latency > self.late_threshold_ns {
            self.stats.late += 1;
        }
        let behind = latency / self.period_ns;
        if behind > max_behind {
            self.stats.overruns += behind;
            self.next_ns = now_ns + self.period_ns;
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
    use crate::os::set_timer_slack_ns;

    const MS: u64 = 1_000_000;

    #[test]
    fn late_wake_ups_never_shift_the_absolute_deadlines() {
        let start = 5 * MS;
        let mut timer = PeriodicTimer::new(start, 2 * MS, MS);
        // Wake-ups 0.3 ms late, every fifth 1.5 ms late (past the 1 ms threshold).
        for k in 1..=50u64 {
            let deadline = timer.next_deadline_ns();
            assert_eq!(deadline, start + k * 2 * MS, "tick {k}");
            let jitter = if k % 5 == 0 { 1_500_000 } else { 300_000 };
            assert_eq!(timer.woke_at(deadline + jitter, 10), jitter);
        }
        assert_eq!(timer.next_deadline_ns(), start + 51 * 2 * MS, "no drift");
        let st = timer.stats();
        assert_eq!((st.ticks, st.late, st.overruns), (50, 10, 0));
        assert_eq!(st.max_latency_ns, 1_500_000);
        assert_eq!(st.sum_latency_ns, 40 * 300_000 + 10 * 1_500_000);
    }

    #[test]
    fn a_stalled_timer_re_anchors_and_counts_the_deadlines_it_skipped() {
        let mut timer = PeriodicTimer::new(0, 2 * MS, MS);
        timer.woke_at(2 * MS, 10);
        // Woken 61 ms after its deadline of 4 ms: 30 periods behind, more than the 10 allowed.
        let now = 4 * MS + 61 * MS;
        assert_eq!(timer.woke_at(now, 10), 61 * MS);
        let st = timer.stats();
        assert_eq!((st.ticks, st.overruns, st.late), (2, 30, 1));
        assert_eq!(timer.next_deadline_ns(), now + 2 * MS, "re-anchored to now");
        // Up to the allowed lag, the schedule catches up instead.
        let mut timer = PeriodicTimer::new(0, 2 * MS, MS);
        timer.woke_at(2 * MS + 9 * 2 * MS, 10);
        assert_eq!(timer.next_deadline_ns(), 4 * MS);
        assert_eq!(timer.stats().overruns, 0);
    }

    #[test]
    fn the_timer_never_wakes_before_its_deadline() {
        set_timer_slack_ns(1);
        let mut timer = PeriodicTimer::new(monotonic_ns(), 2 * MS, MS);
        for _ in 0..20 {
            let deadline = timer.next_deadline_ns();
            timer.wait(10, || false);
            assert!(monotonic_ns() >= deadline);
        }
        assert_eq!(timer.stats().ticks, 20);
    }
}
