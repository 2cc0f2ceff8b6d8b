//! Fault injection on the real processes (the `[faults]` table makes
//! the publishing process corrupt its own messages, see `se3_node::faults`),
//! and stalled processes (SIGSTOP/SIGCONT) in realtime:
//!
//! - NaN and garbage on every topic: every receiver rejects and counts them,
//!   nothing non-finite reaches the law or the plant, and the run completes
//!   with exactly one tick missing per corrupted pipeline message;
//! - timestamps from the future and the far past on `imu` and `pose` (a
//!   misbehaving driver): rejected or ignored, counted, the stack keeps flying;
//! - a stalled controller: the plant's command-timeout failsafe engages and
//!   ends on SIGCONT;
//! - a stalled estimator: the controller's failsafe ladder goes to `hold`
//!   (then `descend`), publishes `FAILSAFE` commands meanwhile, and returns to
//!   `running` on SIGCONT.
//!
//! Timings are printed (`eprintln!`) and asserted only against generous
//! bounds: this is a shared 2-vCPU VM where 100 ms host stalls happen.

use std::time::Duration;

use se3_core::msg::{Mode, ProcessKind, command_flags};
use se3_core::time::monotonic_ns;
use se3_tests::monitor::Monitor;
use se3_tests::stack;
use se3_tools::run::RunOutcome;

fn process<'a>(run: &'a RunOutcome, exe: &str) -> &'a se3_tools::run::ProcessReport {
    run.summary
        .processes
        .get(exe)
        .unwrap_or_else(|| panic!("no report of {exe}"))
}

/// Every recorded truth and command is finite and every command in range.
fn assert_recording_is_clean(run: &RunOutcome) {
    for r in &run.records {
        assert!(r.state.is_finite(), "non-finite truth at t = {}", r.t);
        let w = r.command;
        assert!(
            w.f.is_finite() && (0.0..=200.0).contains(&w.f) && w.tau.iter().all(|v| v.is_finite()),
            "bad command at t = {}: {w:?}",
            r.t
        );
    }
}

#[test]
fn nan_and_garbage_on_every_topic_are_rejected_counted_and_never_applied() {
    let _serial = stack::exclusive();
    let tag = "fgarb";
    // Lockstep: each corrupted pipeline message costs the plant one lockstep timeout.
    let pipeline = |topic: &str, from: u64| {
        format!(
            "[[faults.inject]]\ntopic = \"{topic}\"\nkind = \"nan\"\nfrom_tick = {from}\ncount = 2\nstride = 200\n\
             [[faults.inject]]\ntopic = \"{topic}\"\nkind = \"garbage\"\nfrom_tick = {}\ncount = 2\nstride = 200\n",
            from + 100
        )
    };
    let extra = format!(
        "[stack]\nlockstep_timeout_ms = 250\n[faults]\nseed = 11\n{}{}{}{}\
         [[faults.inject]]\ntopic = \"pose\"\nkind = \"nan\"\nfrom_tick = 2000\ncount = 2\nstride = 10\n\
         [[faults.inject]]\ntopic = \"pose\"\nkind = \"garbage\"\nfrom_tick = 2100\ncount = 2\nstride = 10\n\
         [[faults.inject]]\ntopic = \"status\"\nkind = \"garbage\"\nprocess = \"sensors\"\ncount = 3\n",
        pipeline("truth", 1000),
        pipeline("imu", 1400),
        pipeline("estimate", 2400),
        pipeline("command", 2800),
    );
    let mut args = stack::run_args(&stack::config_with(tag, &extra), tag);
    args.scenario.duration = Some(8.0);
    let monitor = Monitor::start(tag);
    let run = stack::launch(&args);
    let statuses = monitor.finish();
    let s = &run.summary;
    let rejected = |exe| process(&run, exe).rejected;
    let own = s.rejected_messages
        - [
            "se3-plant",
            "se3-sensors",
            "se3-estimator",
            "se3-controller",
        ]
        .iter()
        .map(|p| rejected(p))
        .sum::<u64>();
    eprintln!(
        "garbage/NaN: exit {}, ticks {}, missing {}, failsafe entries {}, rejected total {} (plant {}, sensors {}, \
         estimator {}, controller {}, recorder {own}), statuses rejected by the monitor {}, final error {:.4} m, wall {:.1} s",
        run.exit_code,
        s.base.ticks,
        s.ticks_missing,
        s.failsafe_entries,
        s.rejected_messages,
        rejected("se3-plant"),
        rejected("se3-sensors"),
        rejected("se3-estimator"),
        rejected("se3-controller"),
        statuses.rejected,
        s.base.final_position_error_m,
        s.base.wall_time_s
    );
    assert_eq!(run.exit_code, 0, "{:?}", s.failures);
    assert_eq!(s.base.ticks + s.ticks_missing, 4001);
    // One tick without a truth or a command per corrupted truth, imu, estimate, command.
    assert_eq!(s.ticks_missing, 16);
    assert!(
        s.failsafe_entries >= 16,
        "{} failsafe entries",
        s.failsafe_entries
    );
    // Each receiver rejected exactly what was corrupted on its inputs.
    assert_eq!(rejected("se3-sensors"), 4, "truth");
    assert_eq!(rejected("se3-controller"), 4, "estimate");
    assert_eq!(rejected("se3-plant"), 4, "command");
    assert!(rejected("se3-estimator") >= 8, "imu and pose");
    assert_eq!(own, 12, "the recorder: truth, estimate, command");
    assert_eq!(statuses.rejected, 3, "garbage statuses seen by a monitor");
    assert_recording_is_clean(&run);
    assert!(
        s.base.final_position_error_m < 0.1,
        "tracks after the faults: {} m",
        s.base.final_position_error_m
    );
}

#[test]
fn timestamps_from_the_future_or_the_far_past_on_imu_and_pose_are_rejected_and_the_stack_keeps_flying()
 {
    let _serial = stack::exclusive();
    let tag = "ftime";
    let fault = |topic: &str, kind: &str, from: u64, stride: u64| {
        format!(
            "[[faults.inject]]\ntopic = \"{topic}\"\nkind = \"{kind}\"\nfrom_tick = {from}\ncount = 3\nstride = {stride}\n"
        )
    };
    let extra = format!(
        "[stack]\nlockstep_timeout_ms = 250\n{}{}{}{}",
        fault("imu", "future_time", 1000, 100),
        fault("imu", "past_time", 1500, 100),
        fault("pose", "future_time", 2000, 10),
        fault("pose", "past_time", 2500, 10),
    );
    let mut args = stack::run_args(&stack::config_with(tag, &extra), tag);
    args.scenario.duration = Some(8.0);
    let run = stack::launch(&args);
    let s = &run.summary;
    let est = process(&run, "se3-estimator");
    eprintln!(
        "timestamps: exit {}, ticks missing {}, estimator rejected {} late {}, failsafe entries {}, \
         estimator position rms {:.4} m, final error {:.4} m",
        run.exit_code,
        s.ticks_missing,
        est.rejected,
        est.late,
        s.failsafe_entries,
        s.estimator_position_rms_m,
        s.base.final_position_error_m
    );
    assert_eq!(run.exit_code, 0, "{:?}", s.failures);
    // An IMU sample from the future is held and rejected, one from the past is late:
    // no estimate, so no command for those six ticks.
    assert_eq!(s.ticks_missing, 6);
    assert_eq!(est.late, 3, "imu from the past");
    // 3 imu jumps not confirmed + 3 fixes far ahead + 3 fixes older than the buffer.
    assert!(est.rejected >= 9, "estimator rejected {}", est.rejected);
    assert_recording_is_clean(&run);
    assert!(
        s.estimator_position_rms_m < 0.05,
        "the estimate stays good: {} m",
        s.estimator_position_rms_m
    );
    assert!(
        s.base.final_position_error_m < 0.1,
        "{}",
        s.base.final_position_error_m
    );
}

/// Starts a realtime run in a thread; waits until the plant runs; returns the
/// run's thread, the monitor and the pid of `victim`.
fn realtime_run(
    tag: &str,
    duration_s: f64,
    victim: ProcessKind,
) -> (std::thread::JoinHandle<RunOutcome>, Monitor, i32) {
    let mut args = stack::run_args(&stack::config("stack.toml"), tag);
    args.lockstep = false;
    args.scenario.duration = Some(duration_s);
    let monitor = Monitor::start(tag);
    let run = std::thread::spawn(move || stack::launch(&args));
    let name = stack::unique(tag);
    let pid = stack::wait_for(Duration::from_secs(20), || {
        stack::pid_of(&stack::prefix_of(&name), &name, victim)
    })
    .expect("the victim is up");
    (run, monitor, pid)
}

#[test]
fn a_stalled_controller_trips_the_plant_failsafe_which_ends_on_sigcont() {
    let _serial = stack::exclusive();
    let tag = "fstopc";
    // 10 s: the 0.5 s stall leaves about 190 ticks without a command, under the
    // verdict's 5 % of the run (at 7 s it would fail the flight, exit 6).
    let (run, monitor, pid) = realtime_run(tag, 10.0, ProcessKind::Controller);
    // 3 s of flight first (tick 1500 at 500 Hz).
    assert!(
        monitor.wait_for_tick(1500, Duration::from_secs(30)),
        "the plant reached tick 1500"
    );
    let stopped_ns = monotonic_ns();
    stack::signal(pid, libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(500));
    let resumed_ns = monotonic_ns();
    stack::signal(pid, libc::SIGCONT);
    let run = run.join().expect("run thread");
    let log = monitor.finish();
    let s = &run.summary;
    let entered = log.first(ProcessKind::Plant, Mode::Failsafe, stopped_ns);
    let left = log.first(ProcessKind::Plant, Mode::Running, resumed_ns);
    let ms = |a: u64, b: Option<u64>| b.map(|b| b.saturating_sub(a) as f64 * 1e-6);
    eprintln!(
        "SIGSTOP controller 500 ms: exit {}, plant failsafe latency {:?} ms (summary: {:?} ms after the last command), \
         left {:?} ms after SIGCONT, failsafe entries {}, ticks missing {}, final error {:.4} m",
        run.exit_code,
        ms(stopped_ns, entered),
        s.failsafe_latency_ms,
        ms(resumed_ns, left),
        s.failsafe_entries,
        s.ticks_missing,
        s.base.final_position_error_m
    );
    assert_eq!(run.exit_code, 0, "{:?}", s.failures);
    assert!(s.failsafe_entries >= 1);
    let latency = s.failsafe_latency_ms.expect("failsafe latency measured");
    // Never before the 20 ms timeout; the upper bound allows for host stalls
    // (122 ms seen in CI), the measured value is printed above.
    assert!(
        (20.0..=500.0).contains(&latency),
        "failsafe {latency} ms after the last command (timeout 20 ms)"
    );
    assert!(
        entered.is_some_and(|t| t < resumed_ns),
        "entered while stopped"
    );
    assert!(
        left.is_some_and(|t| t - resumed_ns < 1_000_000_000),
        "left the failsafe within 1 s of SIGCONT: {:?}",
        log.modes_of(ProcessKind::Plant)
    );
    // No command exists for the ticks while the controller was stopped (~250).
    assert!(s.ticks_missing < 400, "{} ticks missing", s.ticks_missing);
    assert!(
        s.base.final_position_error_m < 0.3,
        "tracks again: {} m",
        s.base.final_position_error_m
    );
}

#[test]
fn a_stalled_estimator_sends_the_controller_down_its_failsafe_ladder_and_back() {
    let _serial = stack::exclusive();
    let tag = "fstope";
    let (run, monitor, pid) = realtime_run(tag, 12.0, ProcessKind::Estimator);
    // 3 s of flight first (tick 1500 at 500 Hz).
    assert!(
        monitor.wait_for_tick(1500, Duration::from_secs(30)),
        "the plant reached tick 1500"
    );
    let stopped_ns = monotonic_ns();
    stack::signal(pid, libc::SIGSTOP);
    // Longer than hold_s (1 s): hold, then descend.
    std::thread::sleep(Duration::from_millis(1300));
    let resumed_ns = monotonic_ns();
    stack::signal(pid, libc::SIGCONT);
    let run = run.join().expect("run thread");
    let log = monitor.finish();
    let s = &run.summary;
    let c = ProcessKind::Controller;
    let hold = log.first(c, Mode::Hold, stopped_ns);
    let descend = log.first(c, Mode::Descend, stopped_ns);
    let back = log.first(c, Mode::Running, resumed_ns);
    let ms = |a: u64, b: Option<u64>| b.map(|b| b.saturating_sub(a) as f64 * 1e-6);
    let failsafe_ticks = run
        .extra
        .iter()
        .filter(|e| e.command_flags & command_flags::FAILSAFE != 0)
        .count();
    eprintln!(
        "SIGSTOP estimator 1.3 s: exit {}, controller hold after {:?} ms, descend after {:?} ms, running {:?} ms after SIGCONT; \
         modes {:?}; FAILSAFE commands recorded at {failsafe_ticks} ticks; plant failsafe entries {}; ticks missing {}; final error {:.4} m",
        run.exit_code,
        ms(stopped_ns, hold),
        ms(stopped_ns, descend),
        ms(resumed_ns, back),
        log.modes_of(c),
        s.failsafe_entries,
        s.ticks_missing,
        s.base.final_position_error_m
    );
    assert_eq!(run.exit_code, 0, "{:?}", s.failures);
    let hold = hold.expect("the controller reported hold");
    let descend = descend.expect("the controller reported descend");
    assert!(hold < resumed_ns && descend < resumed_ns && hold < descend);
    // estimate_timeout_ms = 15; allow for a loaded host.
    assert!(
        hold - stopped_ns < 200_000_000,
        "hold {} ms after SIGSTOP",
        (hold - stopped_ns) as f64 * 1e-6
    );
    // hold_s = 1 s after entering hold.
    let in_hold_ms = (descend - hold) as f64 * 1e-6;
    // (The upper bound leaves room for a host stall of a few hundred ms.)
    assert!(
        (900.0..1500.0).contains(&in_hold_ms),
        "{in_hold_ms} ms in hold"
    );
    // The launcher saw the stalled estimator's heartbeat stop (1.3 s > 0.5 s).
    let est = &s.processes["se3-estimator"];
    eprintln!(
        "launcher heartbeat misses: estimator {}",
        est.heartbeat_misses
    );
    assert!(est.heartbeat_misses >= 1, "{est:?}");
    assert!(
        back.is_some_and(|t| t - resumed_ns < 1_000_000_000),
        "back to running within 1 s of SIGCONT"
    );
    // The ladder kept the plant fed: FAILSAFE commands for (about) every tick of the stall.
    assert!(
        failsafe_ticks > 500,
        "{failsafe_ticks} ticks commanded by the ladder"
    );
    assert!(s.ticks_missing < 100, "{} ticks missing", s.ticks_missing);
    // The plant's own failsafe stayed (almost) out: the ladder's 15 ms timeout is 5 ms
    // inside the plant's 20 ms, so a host hiccup at the hand-over, or a stalled host
    // anywhere in the run, may let the plant in for a few ticks (seen: 2 brief entries on
    // a loaded run, 9 entries / 97 ticks with two builds beside it), never for the stall
    // itself (its 650 ticks, were the ladder not feeding the plant).
    let plant_failsafe_ticks = run
        .extra
        .iter()
        .filter(|e| e.step_flags & se3_core::msg::truth_flags::FAILSAFE != 0)
        .count();
    eprintln!(
        "plant failsafe: {} entries, {plant_failsafe_ticks} ticks",
        s.failsafe_entries
    );
    assert!(
        plant_failsafe_ticks < 200,
        "the plant's own failsafe covered {plant_failsafe_ticks} ticks ({} entries)",
        s.failsafe_entries
    );
    // Recovers: the error the stall caused decays again (the paper's start converges
    // slowly from 3.4 m, so the bound is loose).
    let resumed_t = (resumed_ns - stopped_ns) as f64 * 1e-9 + 3.0;
    let worst_after = run
        .records
        .iter()
        .filter(|r| r.t > resumed_t)
        .map(|r| (r.state.rho - r.rho_r).norm())
        .fold(0.0, f64::max);
    eprintln!("worst error after the stall {worst_after:.3} m");
    assert!(
        s.base.final_position_error_m < 0.3 && s.base.final_position_error_m < worst_after,
        "tracks again: {} m (worst after the stall {worst_after} m)",
        s.base.final_position_error_m
    );
}

/// The `pose` input's deadline (`estimator.pose_deadline_s`, on sample time): a
/// run whose fixes all drop out counts one estimator deadline miss (one silence,
/// never ending); the same run with its fixes counts none.
#[test]
fn a_silent_pose_input_is_an_estimator_deadline_miss() {
    let _serial = stack::exclusive();
    let run = |tag: &str, dropout: f64| {
        let base = std::fs::read_to_string(stack::config("stack.toml")).expect("stack.toml");
        let text = base.replace(
            "[sensors.position]        # external position fixes (motion capture / vision)\n",
            &format!("[sensors.position]\ndropout_probability = {dropout}\n"),
        );
        assert_ne!(
            text, base,
            "config/stack.toml has no [sensors.position] to edit"
        );
        let mut args = stack::run_args(&stack::write_config(tag, &text), tag);
        args.scenario.duration = Some(3.0);
        stack::launch(&args)
    };
    let with_fixes = run("posed0", 0.0);
    let without = run("posed1", 1.0);
    for (name, r) in [("with fixes", &with_fixes), ("without", &without)] {
        let est = process(r, "se3-estimator");
        eprintln!(
            "pose deadline, {name}: exit {}, estimator deadline misses {}, run deadline misses {}",
            r.exit_code, est.deadline_misses, r.summary.deadline_misses
        );
    }
    assert_eq!(with_fixes.exit_code, 0, "{:?}", with_fixes.summary.failures);
    assert_eq!(process(&with_fixes, "se3-estimator").deadline_misses, 0);
    assert_eq!(process(&without, "se3-estimator").deadline_misses, 1);
}

/// Two IMU samples from the future one after the other confirm a jump at the
/// estimator's tick gate; the genuine stream that goes on must undo it (the
/// gate's `abandoned` stream), or every genuine sample after it would be late
/// and the estimator would publish nothing for 10⁶ ticks.
#[test]
fn two_consecutive_imu_samples_from_the_future_do_not_stop_the_estimator() {
    let _serial = stack::exclusive();
    // A short lockstep timeout: were the estimator stopped, each tick would wait for it.
    let fault = "[[faults.inject]]\ntopic = \"imu\"\nkind = \"future_time\"\nfrom_tick = 1000\ncount = 2\nstride = 1\n";
    let fly = |tag: &str, extra: &str| {
        let text = format!("[stack]\nlockstep_timeout_ms = 50\n{extra}");
        let mut args = stack::run_args(&stack::config_with(tag, &text), tag);
        args.scenario.duration = Some(4.0);
        stack::launch(&args)
    };
    let clean = fly("ftwo0", "");
    let run = fly("ftwo", fault);
    let s = &run.summary;
    let est = process(&run, "se3-estimator");
    eprintln!(
        "two future imu samples: exit {}, ticks missing {}, estimator rejected {} late {}, \
         estimator position rms {:.4} m, final error {:.4} m (without the fault {:.4} m)",
        run.exit_code,
        s.ticks_missing,
        est.rejected,
        est.late,
        s.estimator_position_rms_m,
        s.base.final_position_error_m,
        clean.summary.base.final_position_error_m
    );
    assert_eq!(run.exit_code, 0, "{:?}", s.failures);
    assert!(s.ticks_missing <= 10, "ticks missing: {}", s.ticks_missing);
    assert_recording_is_clean(&run);
    // The estimator restarted once and flies on: the vehicle ends where it would have.
    let d = (s.base.final_position_error_m - clean.summary.base.final_position_error_m).abs();
    assert!(d < 0.1, "final error {d} m off the run without the fault");
    assert!(
        est.rejected < 100,
        "the estimator kept rejecting: {}",
        est.rejected
    );
}
