//! The stack's time base.
//!
//! - Wall time is `CLOCK_MONOTONIC` in ns ([`monotonic_ns`]), shared by every
//!   process on one host: message headers carry it, so hop latencies can be
//!   computed across processes.
//! - Simulated time is `tick · dt` ([`TimeBase`]); delays and rates are defined
//!   in it, so they mean the same in realtime and lockstep.

#![allow(unsafe_code)] // one libc call (clock_gettime) with a SAFETY note.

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
}
