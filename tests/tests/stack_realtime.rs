//! A 10 s realtime run of the noisy stack sustains 500 Hz
//! (ticks counted, late ticks and wake-up latency reported) and the
//! event-waiting processes use little CPU.
//!
//! The machine is a shared 2-vCPU VM: latency maxima of a few ms happen (host
//! preemption), so late ticks are reported, not asserted. The plant ticks on
//! absolute deadlines, so the schedule's rate is exact; after a stall of over
//! 100 ms (seen in CI: 122 ms) it re-anchors and counts the deadlines it
//! skipped, and the achieved rate drops by exactly those.

use se3_tests::stack;

#[test]
fn realtime_run_sustains_500_hz_with_idle_waiting_processes() {
    let mut args = stack::run_args(&stack::config("stack.toml"), "rt");
    args.lockstep = false;
    args.scenario.duration = Some(10.0);
    let run = stack::launch(&args);
    let s = &run.summary;
    eprintln!(
        "realtime 10 s: {:.2} Hz, {} ticks, late {} (> 0.5 ms), skipped deadlines {}, stale commands {}, wake-up latency mean {:.1} µs max {:.1} µs, \
         loop truth->command p50 {:.1} µs p99 {:.1} µs max {:.1} µs",
        s.loop_rate_hz,
        s.base.ticks,
        s.late_ticks,
        s.skipped_deadlines,
        s.stale_commands,
        s.tick_latency_mean_us.unwrap_or(f64::NAN),
        s.tick_latency_max_us.unwrap_or(f64::NAN),
        s.loop_latency_p50_us,
        s.loop_latency_p99_us,
        s.loop_latency_max_us
    );
    for (name, p) in &s.processes {
        eprintln!("  {name:<16} cpu {:?} %", p.cpu_percent);
    }
    assert_eq!(run.exit_code, 0, "{:?}", s.failures);
    assert_eq!(s.base.ticks, 5001);
    assert_eq!(s.ticks_missing, 0);
    // The deadlines kept plus those skipped after a stall fill the run at
    // exactly 500 Hz; skipping is for rare stalls, not a way of keeping up.
    let span_s = s.base.ticks as f64 / s.loop_rate_hz;
    let schedule_hz = (s.base.ticks + s.skipped_deadlines) as f64 / span_s;
    assert!(
        (schedule_hz - 500.0).abs() < 2.5,
        "schedule rate {schedule_hz} Hz (achieved {} Hz, {} deadlines skipped)",
        s.loop_rate_hz,
        s.skipped_deadlines
    );
    assert!(
        s.skipped_deadlines < 250,
        "{} deadlines skipped (5 % of the run)",
        s.skipped_deadlines
    );
    // A command gap over the 20 ms timeout needs the whole pipeline to stall
    // for ten periods: on this shared VM that happens only under heavy load
    // from other jobs (seen once while another build ran). Count it, allow a
    // couple, and fail on anything systematic.
    assert!(
        s.failsafe_entries <= 2,
        "failsafe entered {} times",
        s.failsafe_entries
    );
    // From the paper's far-off start (3.4 m error) to tracking within 10 s, in realtime too.
    assert!(
        s.base.final_position_error_m < 0.1,
        "final position error {}",
        s.base.final_position_error_m
    );
    // Sleeping in listeners, not spinning: a busy-polling process would show ~100 %.
    for (name, p) in &s.processes {
        let cpu = p.cpu_percent.expect("cpu measured");
        assert!(cpu < 25.0, "{name} used {cpu:.1} % of a core");
    }
}
