//! What makes a finished `se3 run` a failed flight.
//!
//! A run whose processes all kept running can still have flown badly: the
//! vehicle's ticks went unanswered, the messages were refused, the state ran
//! away. [`flight_failures`] looks at the run's summary only (a pure function,
//! no I/O) and returns one line per broken rule; `se3 run` adds them to
//! `failures` and exits with [`super::EXIT_FLIGHT_FAILED`] (6) when nothing
//! worse (a dead child, no connection, a signal) already set the exit code.
//!
//! | rule | limit |
//! |---|---|
//! | ticks without a recorded truth or command | more than [`MAX_MISSING_TICK_FRACTION`] of the run's ticks |
//! | messages rejected (non-finite, out of range) | more than [`MAX_REJECTED_FRACTION`] of those received |
//! | nothing measured | no tick with both its truth and its command |
//! | a runaway or non-finite state | the largest `|ρ − ρ_r|` above [`MAX_POSITION_ERROR_M`], or the final one not finite |
//! | a diverged state estimate | more divergences than recoveries in the estimator's last status |
//!
//! The lines the launcher writes while flying ("the last tick's command
//! never arrived", a silent vehicle, ...) are failures too: any line in
//! `failures` makes the run failed.

use super::summary::RunSummary;

/// Largest share of the run's ticks that may lack a recorded truth or command
/// (a restarted controller costs a few ticks, a 100 kHz rate the machine
/// cannot keep costs most of them).
pub const MAX_MISSING_TICK_FRACTION: f64 = 0.05;

/// Largest share of the received messages that may be rejected (a few
/// corrupted messages are absorbed; a process that publishes garbage or NaN
/// on every tick is a failed flight).
pub const MAX_REJECTED_FRACTION: f64 = 0.01;

/// A tracking error above this is a runaway vehicle, whatever the scenario
/// (the paper's start is 1.6 m off its reference), m.
pub const MAX_POSITION_ERROR_M: f64 = 100.0;

/// The broken rules of the module doc, one line each (empty: the flight is good).
pub fn flight_failures(s: &RunSummary) -> Vec<String> {
    let mut out = Vec::new();
    let ticks = s.base.ticks + s.ticks_missing;
    if ticks > 0 {
        let fraction = s.ticks_missing as f64 / ticks as f64;
        if fraction > MAX_MISSING_TICK_FRACTION {
            out.push(format!(
                "{} of {ticks} ticks ({:.1} %) have no recorded truth or command (more than {:.0} %)",
                s.ticks_missing,
                100.0 * fraction,
                100.0 * MAX_MISSING_TICK_FRACTION
            ));
        }
    }
    if s.received_messages > 0 {
        let fraction = s.rejected_messages as f64 / s.received_messages as f64;
        if fraction > MAX_REJECTED_FRACTION {
            out.push(format!(
                "{} of {} received messages ({:.1} %) were rejected (more than {:.0} %)",
                s.rejected_messages,
                s.received_messages,
                100.0 * fraction,
                100.0 * MAX_REJECTED_FRACTION
            ));
        }
    }
    match s.base.max_position_error_m {
        None => out.push("nothing was measured: no tick has both its truth and its command".into()),
        Some(e) if e.is_nan() || e > MAX_POSITION_ERROR_M => out.push(format!(
            "the vehicle ran away: position error up to {e:.3e} m (more than {MAX_POSITION_ERROR_M} m)"
        )),
        Some(_) if !s.base.final_position_error_m.is_finite() => out.push(format!(
            "the final position error is {} (a non-finite state)",
            s.base.final_position_error_m
        )),
        Some(_) => {}
    }
    if s.estimator_divergences > s.estimator_recoveries {
        out.push(format!(
            "the state estimate diverged and had not recovered by the end of the run \
             (se3-estimator: {} divergence(s), {} recovered, {} re-initialisation(s) from the fixes)",
            s.estimator_divergences, s.estimator_recoveries, s.estimator_resets
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::SummaryBuilder;
    use crate::run::recorder::HopLatencies;

    /// The summary of a good 4 s lockstep run (the figures of `se3 run --lockstep --duration 4`).
    fn good() -> RunSummary {
        let mut base = SummaryBuilder::new(4.0).finish(0.1);
        base.ticks = 2001;
        base.max_position_error_m = Some(1.63);
        base.final_position_error_m = 0.09;
        RunSummary {
            base,
            preflight: crate::sim::Preflight {
                f_r_min_n: 4.2,
                f_r_max_n: 5.2,
                u_bound_m_s2: 6.0,
                u_limit_m_s2: 8.7,
                warning: None,
            },
            warnings: Vec::new(),
            loop_rate_hz: 25_000.0,
            realtime_factor: 50.0,
            late_ticks: 0,
            skipped_deadlines: 0,
            received_messages: 14_000,
            lost_messages: 0,
            rejected_messages: 0,
            estimator_position_rms_m: 0.01,
            saturated_imu_samples: 0,
            estimator_divergences: 0,
            estimator_recoveries: 0,
            estimator_resets: 0,
            truth_source: "vehicle",
            stale_commands: 0,
            failsafe_entries: 0,
            failsafe_latency_ms: None,
            deadline_misses: 0,
            tick_latency_max_us: None,
            tick_latency_mean_us: None,
            loop_latency_p50_us: 40.0,
            loop_latency_p99_us: 90.0,
            loop_latency_max_us: 200.0,
            hops: HopLatencies::default(),
            ticks_missing: 0,
            clock: "lockstep".into(),
            pinned_cpu: None,
            instance: "t".into(),
            seed: 0,
            failures: Vec::new(),
            restarts: Vec::new(),
            processes: Default::default(),
            recording: None,
        }
    }

    #[test]
    fn a_good_flight_and_a_few_lost_ticks_are_no_failure() {
        assert!(flight_failures(&good()).is_empty());
        let mut s = good();
        // A controller restart: a handful of ticks without a command.
        s.base.ticks = 1990;
        s.ticks_missing = 11;
        s.rejected_messages = 30;
        assert!(flight_failures(&s).is_empty(), "{:?}", flight_failures(&s));
    }

    #[test]
    fn most_ticks_missing_is_a_failed_flight() {
        // A 100 kHz rate on this machine: 68 % of the ticks never got their command.
        let mut s = good();
        s.base.ticks = 32_000;
        s.ticks_missing = 68_001;
        let f = flight_failures(&s);
        assert_eq!(f.len(), 1, "{f:?}");
        assert!(f[0].starts_with("68001 of 100001 ticks (68.0 %)"), "{f:?}");
    }

    #[test]
    fn rejected_messages_above_the_limit_fail_the_flight() {
        let mut s = good();
        s.rejected_messages = 3000;
        let f = flight_failures(&s);
        assert!(
            f.len() == 1 && f[0].contains("3000 of 14000 received messages"),
            "{f:?}"
        );
    }

    #[test]
    fn nothing_measured_and_a_runaway_state_fail_the_flight() {
        let mut s = good();
        s.base.ticks = 0;
        s.ticks_missing = 2001;
        s.base.max_position_error_m = None;
        let f = flight_failures(&s);
        assert!(
            f.iter().any(|l| l.starts_with("nothing was measured")),
            "{f:?}"
        );
        assert!(f.iter().any(|l| l.contains("2001 of 2001 ticks")), "{f:?}");
        let mut s = good();
        s.base.max_position_error_m = Some(1e200);
        let f = flight_failures(&s);
        assert!(f.len() == 1 && f[0].contains("ran away"), "{f:?}");
        let mut s = good();
        s.base.max_position_error_m = Some(f64::NAN);
        assert!(flight_failures(&s)[0].contains("ran away"));
        let mut s = good();
        s.base.final_position_error_m = f64::INFINITY;
        assert!(flight_failures(&s)[0].contains("non-finite"));
    }

    #[test]
    fn an_estimate_diverged_at_the_end_fails_the_flight_and_a_recovered_one_does_not() {
        let mut s = good();
        (
            s.estimator_divergences,
            s.estimator_recoveries,
            s.estimator_resets,
        ) = (2, 2, 2);
        assert!(flight_failures(&s).is_empty(), "{:?}", flight_failures(&s));
        s.estimator_recoveries = 1;
        let f = flight_failures(&s);
        assert_eq!(f.len(), 1, "{f:?}");
        assert!(
            f[0].starts_with("the state estimate diverged and had not recovered"),
            "{f:?}"
        );
        assert!(f[0].contains("2 divergence(s), 1 recovered"), "{f:?}");
    }
}
