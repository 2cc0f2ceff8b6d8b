//! `se3 driver-check`: runs a driver process against a stand-in for the stack
//! and reports, rule by rule, which part of the driver contract
//! (`docs/driver-contract.md`) it keeps and which it breaks.
//!
//! The checker plays the launcher (start, recorder progress) and the
//! controller: it answers every tick `k` it sees (its IMU sample, or its truth
//! if the driver publishes truth and that comes first) with one command for tick
//! `k` (collective thrust `0.9 m g`, zero torque, flag `HOLD`). Between 40 % and
//! 60 % of the run (lockstep: for 10 ticks, with `stack.lockstep_timeout_ms =
//! 100`) it withholds the commands: the driver must enter its own
//! failsafe (status mode `failsafe`, and, if it publishes truth, apply the
//! failsafe wrench instead of the last command) and leave it when commands
//! resume. At the end it sends SIGINT: the driver must stop within 2 s with
//! exit code 0 after a last status `stopped`.
//!
//! Bench use only: the vehicle sees thrust commands. On hardware, props off.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use iceoryx2::prelude::*;
use se3_core::msg::{
    ActuatorCommand, ControlCommand, ImuSample, Mode, PoseFix, ProcessKind, RunControl, Status,
    VehicleTruth, command_flags, imu_flags,
};
use se3_core::topics::{PIPELINE_BUFFER, Topic};
use se3_node::{channel, config, logging, ports, shm};
use serde::Serialize;

use crate::cli::ScenarioArgs;
use crate::run::children::{self, Children};
use crate::run::resolve::{self, Overrides};

/// `se3 driver-check [--config FILE] [--duration S] [--lockstep] [--json] -- DRIVER [ARGS...]`
/// (`--duration` defaults to 5 s here).
#[derive(Clone, Debug, clap::Args)]
pub struct DriverCheckArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Lockstep: the driver waits for every command (as `se3 run --lockstep` runs it).
    #[arg(long)]
    pub lockstep: bool,
    /// Print the report as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Stack instance and iceoryx2 prefix of the check (default: `dc<pid>`, isolated).
    #[arg(long, value_name = "NAME")]
    pub instance: Option<String>,
    /// The driver executable and its own extra arguments (after `--`). The checker adds
    /// the node arguments every driver takes (--config, --instance, --iceoryx-prefix,
    /// --lockstep/--realtime, --wait-for-start, --die-with-parent).
    #[arg(required = true, last = true, value_name = "DRIVER")]
    pub driver: Vec<String>,
}

/// One rule of the contract and what the driver did.
#[derive(Clone, Debug, Serialize)]
pub struct RuleResult {
    pub rule: &'static str,
    pub pass: bool,
    pub detail: String,
}

/// The checker's report.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub driver: String,
    pub clock: &'static str,
    pub duration_s: f64,
    pub rules: Vec<RuleResult>,
}

impl Report {
    pub fn passed(&self) -> bool {
        self.rules.iter().all(|r| r.pass)
    }

    pub fn failed(&self) -> Vec<&'static str> {
        self.rules
            .iter()
            .filter(|r| !r.pass)
            .map(|r| r.rule)
            .collect()
    }
}

/// What the checker saw, accumulated over the run.
#[derive(Default)]
struct Seen {
    imu: u64,
    last_imu_tick: Option<u64>,
    tick_gaps: u64,
    tick_repeats: u64,
    bad_sample_time: u64,
    attitudes: u64,
    last_attitude_ns: Option<u64>,
    attitude_not_increasing: u64,
    poses: u64,
    max_fix_age_ns: u64,
    last_fix_ns: Option<u64>,
    fix_not_increasing: u64,
    statuses: u64,
    /// Wall time of the last status and the longest silence between two (while running).
    last_status_at: Option<Instant>,
    max_status_gap: Duration,
    wrong_kind: u64,
    failsafe_entered_at: Option<Instant>,
    running_after_outage: bool,
    last_status: Option<Status>,
    truths: u64,
    thrust_in_outage: Vec<f64>,
    commands_sent: u64,
}

/// The iceoryx2 prefix of the check's own domain `se3dc<pid>_` (without `--instance`).
const OWN_DOMAIN: &str = "se3dc";

/// The pid in the name of a shared-memory file of a check's own domain
/// (`se3dc<pid>_...`), if it is one.
fn own_domain_pid(name: &str) -> Option<u32> {
    let rest = name.strip_prefix(OWN_DOMAIN)?;
    let (pid, _) = rest.split_once('_')?;
    pid.parse().ok()
}

/// Removes what checks killed by SIGKILL left of their own domains: the
/// shared memory of `se3dc<pid>_` whose pid is no longer a process.
fn remove_stale_domains() {
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    let mut dead: Vec<u32> = entries
        .flatten()
        .filter_map(|e| own_domain_pid(e.file_name().to_str()?))
        .filter(|pid| !resolve::pid_alive(*pid))
        .collect();
    dead.sort_unstable();
    dead.dedup();
    for pid in dead {
        let n = shm::remove_shm_files(&format!("{OWN_DOMAIN}{pid}_"), |_| true);
        tracing::info!(
            "removed {n} shared-memory file(s) left by driver-check pid {pid}, which is gone"
        );
    }
}

/// Runs the check; `shutdown` (Ctrl-C) ends it early. Leaves nothing behind:
/// the resolved config is removed and the check's iceoryx2 domain too, once
/// the driver is gone.
pub fn run(args: &DriverCheckArgs, shutdown: &AtomicBool) -> Result<Report> {
    logging::quiet_iceoryx_logs();
    se3_node::process::defer_stop();
    remove_stale_domains();
    resolve::remove_stale_run_files();
    let instance = args
        .instance
        .clone()
        .unwrap_or_else(|| format!("dc{}", std::process::id()));
    let prefix = format!("se3{}_", instance.replace('-', "_"));
    let report = check(args, shutdown, &instance, &prefix);
    shm::remove_domain_if_unused(&prefix);
    report
}

fn check(
    args: &DriverCheckArgs,
    shutdown: &AtomicBool,
    instance: &str,
    prefix: &str,
) -> Result<Report> {
    let (instance, prefix) = (instance.to_string(), prefix.to_string());
    let overrides = Overrides {
        instance: Some(instance.clone()),
        iceoryx_prefix: Some(prefix.clone()),
        ..Default::default()
    };
    let mut scenario_args = args.scenario.clone();
    scenario_args.duration.get_or_insert(5.0);
    let resolved = resolve::resolve(&scenario_args, &overrides)?;
    let duration_s = resolved.run.duration_s;
    let time = resolved.run.validate()?;
    let last_tick = time.ticks_in(duration_s);
    let stack = &resolved.stack;
    let mut table = resolved.table.clone();
    if args.lockstep {
        // A short lockstep timeout, so that the outage is seen within the run.
        let stack = table
            .entry("stack")
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        if let Some(s) = stack.as_table_mut() {
            s.insert("lockstep_timeout_ms".into(), toml::Value::Float(100.0));
        }
    }
    let failsafe_deadline = if args.lockstep {
        Duration::from_millis(100)
    } else {
        stack.command_timeout
    } + Duration::from_millis(250);
    let config_path = resolve::resolved_path(&instance);
    let _files = resolve::RunFiles::new(config_path.clone(), None);
    std::fs::write(&config_path, toml::to_string(&table)?)
        .with_context(|| format!("cannot write {}", config_path.display()))?;
    let mass = resolved.scenario.vehicle.mass_kg;
    let g = resolved.scenario.vehicle.gravity_m_s2;
    let buffer_s = resolved.estimator.buffer_length_s;

    let iox = channel::iceoryx_config(Some(&prefix))?;
    let node = channel::create_node::<ipc::Service>(&iox, &instance, ProcessKind::Launcher)?;
    let imu_ch = channel::open_channel::<ipc::Service, ImuSample>(&node, &instance)?;
    let pose_ch = channel::open_channel::<ipc::Service, PoseFix>(&node, &instance)?;
    let cmd_ch = channel::open_channel::<ipc::Service, ActuatorCommand>(&node, &instance)?;
    let imu_in = imu_ch.inlet(Topic::Imu.qos().max_buffer_size)?;
    let pose_in = pose_ch.inlet(PIPELINE_BUFFER)?;
    let truth_in = channel::open_channel::<ipc::Service, VehicleTruth>(&node, &instance)?
        .inlet(Topic::Truth.qos().max_buffer_size)?;
    let status_in = channel::open_channel::<ipc::Service, Status>(&node, &instance)?
        .inlet(Topic::Status.qos().max_buffer_size)?;
    let mut command_out = cmd_ch.outlet()?;
    let mut control_out =
        channel::open_channel::<ipc::Service, RunControl>(&node, &instance)?.outlet()?;

    let (exe, extra) = args
        .driver
        .split_first()
        .context("no driver executable given (after --)")?;
    // Started as the launcher starts a driver: the same command line (instance and
    // prefix come with the config), its own process group, dying with its parent.
    let launch = children::Launch {
        bin_dir: std::path::PathBuf::new(),
        config: config_path.clone(),
        lockstep: args.lockstep,
        busy_poll: false,
        cpu: None,
        plant: se3_node::config::PlantChoice::Driver(std::path::PathBuf::from(exe)),
        plant_args: extra.to_vec(),
        epoch_file: None,
        quiet: false,
        commander: false,
        bridge: false,
    };
    // Stopped with its whole process group on every way out of the check.
    let mut driver = Children::spawn_only(&launch, &[ProcessKind::Driver])?;
    let mut rules = Vec::new();
    let mut seen = Seen::default();
    let mut rule = |rule: &'static str, pass: bool, detail: String| {
        rules.push(RuleResult { rule, pass, detail });
    };

    // 1. Start-up: a status from a driver, its publishers and subscriber connected.
    let t0 = Instant::now();
    let connected = loop {
        drain_status(&status_in, &mut seen, None, false)?;
        let ports =
            imu_ch.publishers() == 1 && pose_ch.publishers() == 1 && cmd_ch.subscribers() >= 1;
        if seen.statuses > 0 && ports {
            break true;
        }
        if t0.elapsed() > Duration::from_secs(10) || shutdown.load(Ordering::Relaxed) {
            break false;
        }
        if let Some((_, st, _)) = driver.poll_exits().pop() {
            rule(
                "starts",
                false,
                format!("exited during start-up: {}", children::describe(&st)),
            );
            return Ok(finish(args, duration_s, rules));
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    rule(
        "starts",
        connected,
        format!(
            "status {} · imu publishers {} · pose publishers {} · command subscribed {} (within 10 s)",
            seen.statuses,
            imu_ch.publishers(),
            pose_ch.publishers(),
            cmd_ch.subscribers() >= 1
        ),
    );
    if !connected {
        driver.stop(Duration::ZERO);
        return Ok(finish(args, duration_s, rules));
    }
    control_out.publish(
        RunControl {
            command: ControlCommand::Start.into(),
            ..Default::default()
        },
        0,
        0,
    )?;
    let start = Instant::now();
    let statuses_at_start = seen.statuses;
    // Lockstep: every tick of the outage costs the driver its lockstep timeout, so keep it short.
    let outage = if args.lockstep {
        (last_tick * 2 / 5, last_tick * 2 / 5 + 10)
    } else {
        (last_tick * 2 / 5, last_tick * 3 / 5)
    };
    // Ticks after the outage's start by which the failsafe wrench must be applied.
    let settle = if args.lockstep {
        1
    } else {
        time.ticks_of(failsafe_deadline)
    };
    let run_limit = Duration::from_secs_f64(if args.lockstep {
        60.0 + duration_s
    } else {
        duration_s + 5.0
    });
    let hold = ActuatorCommand {
        thrust_n: 0.9 * mass * g,
        flags: command_flags::HOLD,
        ..Default::default()
    };
    let mut answers = Answers {
        outage,
        answered: None,
        started: None,
        ended: false,
    };
    loop {
        // A driver that publishes truth publishes it first in a tick: wake on it then.
        if seen.truths > 0 {
            truth_in.wait(Duration::from_millis(10))?;
        } else {
            imu_in.wait(Duration::from_millis(10))?;
        }
        while let Some(imu) = imu_in.take()? {
            let k = imu.header.tick;
            check_imu(&imu, &time, &mut seen);
            if answers.due(k) {
                command_out.publish(hold, k, imu.header.sample_time_ns)?;
                seen.commands_sent += 1;
            }
            if k.is_multiple_of(64) {
                let p = RunControl {
                    command: ControlCommand::Progress.into(),
                    tick: k,
                    ..Default::default()
                };
                control_out.publish(p, k, 0)?;
            }
        }
        while let Some(fix) = pose_in.take()? {
            seen.poses += 1;
            let age = fix
                .header
                .sample_time_ns
                .saturating_sub(fix.measured_time_ns);
            seen.max_fix_age_ns = seen.max_fix_age_ns.max(age);
            if seen.last_fix_ns.is_some_and(|t| fix.measured_time_ns <= t) {
                seen.fix_not_increasing += 1;
            }
            seen.last_fix_ns = Some(fix.measured_time_ns);
        }
        while let Some(t) = truth_in.take()? {
            seen.truths += 1;
            let k = t.header.tick;
            if answers.due(k) {
                command_out.publish(hold, k, t.header.sample_time_ns)?;
                seen.commands_sent += 1;
            }
            // Ticks inside the outage after the failsafe deadline.
            if k > outage.0 + settle && k <= outage.1 {
                seen.thrust_in_outage.push(t.achieved_thrust_n);
            }
        }
        drain_status(
            &status_in,
            &mut seen,
            answers.started.map(|s| (s, answers.ended)),
            true,
        )?;
        if seen.last_imu_tick.is_some_and(|k| k + 2 >= last_tick)
            || start.elapsed() > run_limit
            || shutdown.load(Ordering::Relaxed)
        {
            break;
        }
        if !driver.poll_exits().is_empty() {
            break;
        }
    }
    let wall = start.elapsed().as_secs_f64();
    // Stop: SIGINT to its group, up to 2 s, then SIGKILL.
    driver.stop(Duration::from_secs(2));
    let exit = driver
        .list
        .first()
        .filter(|c| !c.killed)
        .and_then(|c| c.exit);
    std::thread::sleep(Duration::from_millis(20));
    drain_status(&status_in, &mut seen, None, false)?;

    let expected_ticks = last_tick.saturating_sub(1);
    rule(
        "imu_valid",
        imu_in.counters().rejected == 0 && seen.imu > 0,
        format!(
            "{} samples, {} rejected by validate()",
            seen.imu,
            imu_in.counters().rejected
        ),
    );
    rule(
        "imu_every_tick",
        seen.tick_gaps == 0
            && seen.tick_repeats == 0
            && seen.bad_sample_time == 0
            && seen.imu >= expected_ticks,
        format!(
            "{} samples for {} ticks; gaps {}, repeated/older {}, sample_time != tick·dt {}",
            seen.imu, expected_ticks, seen.tick_gaps, seen.tick_repeats, seen.bad_sample_time
        ),
    );
    if !args.lockstep {
        let rate = seen.imu as f64 / wall.max(1e-9);
        let goal = 1.0 / time.dt_s;
        rule(
            "imu_rate",
            (rate - goal).abs() < 0.05 * goal,
            format!("{rate:.1} Hz over {wall:.2} s (control rate {goal:.0} Hz ± 5 %)"),
        );
    }
    let att_rate = seen.attitudes as f64 / (seen.imu as f64 * time.dt_s).max(1e-9);
    rule(
        "ahrs_attitude",
        att_rate >= 10.0 && seen.attitude_not_increasing == 0,
        format!(
            "{} attitudes ({att_rate:.1} Hz of sample time, ≥ 10 required), not increasing {}",
            seen.attitudes, seen.attitude_not_increasing
        ),
    );
    let pose_rate = seen.poses as f64 / (seen.imu as f64 * time.dt_s).max(1e-9);
    let max_age_s = seen.max_fix_age_ns as f64 * 1e-9;
    rule(
        "pose_fixes",
        pose_in.counters().rejected == 0
            && pose_rate >= 1.0
            && max_age_s < buffer_s
            && seen.fix_not_increasing == 0,
        format!(
            "{} fixes ({pose_rate:.1} Hz, ≥ 1 required), rejected {}, oldest {:.3} s at publication (estimator buffer {buffer_s} s), not increasing {}",
            seen.poses,
            pose_in.counters().rejected,
            max_age_s,
            seen.fix_not_increasing
        ),
    );
    let statuses = seen.statuses - statuses_at_start;
    // Three periods and 100 ms: a host stall (≈ 120 ms seen on a shared VM) is not a missing heartbeat.
    let max_gap = 3 * stack.status_period + Duration::from_millis(100);
    rule(
        "heartbeat",
        seen.max_status_gap <= max_gap && seen.wrong_kind == 0 && statuses > 0,
        format!(
            "{statuses} statuses in {wall:.2} s, longest silence {:.0} ms (≤ {:.0} ms: three stack.status_rate_hz periods + 100 ms), wrong process kind {}",
            seen.max_status_gap.as_secs_f64() * 1e3,
            max_gap.as_secs_f64() * 1e3,
            seen.wrong_kind
        ),
    );
    let last = seen.last_status.unwrap_or_default();
    rule(
        "commands_consumed",
        last.rejected == 0 && last.received as f64 >= 0.9 * seen.commands_sent as f64,
        format!(
            "sent {}, the driver reports received {} rejected {}",
            seen.commands_sent, last.received, last.rejected
        ),
    );
    let entered = seen
        .failsafe_entered_at
        .zip(answers.started)
        .map(|(e, s)| e.saturating_duration_since(s));
    let failsafe_wrench = match stack.failsafe {
        config::FailsafeMode::Hover => mass * g,
        config::FailsafeMode::MotorsOff => 0.0,
    };
    let applied = if seen.truths == 0 {
        "no truth published: the applied wrench is not observable".to_string()
    } else if seen.thrust_in_outage.is_empty() {
        "no truth inside the outage".to_string()
    } else {
        let wrong = seen
            .thrust_in_outage
            .iter()
            .filter(|f| (**f - failsafe_wrench).abs() > 0.05 * mass * g)
            .count();
        format!(
            "{wrong} of {} ticks inside the outage not at the failsafe thrust {failsafe_wrench:.3} N",
            seen.thrust_in_outage.len()
        )
    };
    let applied_ok = seen.truths == 0
        || (!seen.thrust_in_outage.is_empty()
            && seen
                .thrust_in_outage
                .iter()
                .all(|f| (*f - failsafe_wrench).abs() <= 0.05 * mass * g));
    rule(
        "own_failsafe",
        entered.is_some_and(|d| d <= failsafe_deadline) && seen.running_after_outage && applied_ok,
        format!(
            "mode failsafe {} after the commands stopped (≤ {:.0} ms), running again after: {}; {applied}",
            entered.map_or("never".to_string(), |d| format!(
                "{:.0} ms",
                d.as_secs_f64() * 1e3
            )),
            failsafe_deadline.as_secs_f64() * 1e3,
            seen.running_after_outage
        ),
    );
    let stopped_status = last.mode == u32::from(Mode::Stopped);
    rule(
        "clean_stop",
        exit.is_some_and(|e| e.success()) && stopped_status,
        format!(
            "SIGINT → {} ; last status {}",
            exit.map_or("not stopped within 2 s (killed)".to_string(), |e| {
                children::describe(&e)
            }),
            Mode::try_from(last.mode).map_or("?", |m| m.as_str())
        ),
    );
    Ok(finish(args, duration_s, rules))
}

fn finish(args: &DriverCheckArgs, duration_s: f64, rules: Vec<RuleResult>) -> Report {
    Report {
        driver: args.driver.join(" "),
        clock: if args.lockstep {
            "lockstep"
        } else {
            "realtime"
        },
        duration_s,
        rules,
    }
}

/// The checker's commands: one per tick, none inside the outage. A tick is answered
/// on its IMU sample or, from a driver that publishes truth, on its truth if that
/// comes first: a driver that skips IMU samples is then not held up by its own
/// lockstep timeout at every tick it skips.
struct Answers {
    /// Ticks `[start, end)` without commands.
    outage: (u64, u64),
    /// The newest tick answered (or withheld).
    answered: Option<u64>,
    /// When the first command was withheld.
    started: Option<Instant>,
    /// Whether a tick after the outage was seen.
    ended: bool,
}

impl Answers {
    /// Whether tick `k` gets its command now: seen for the first time and outside the
    /// outage. Notes the outage's start and end.
    fn due(&mut self, k: u64) -> bool {
        if self.answered.is_some_and(|a| k <= a) {
            return false;
        }
        self.answered = Some(k);
        if (self.outage.0..self.outage.1).contains(&k) {
            self.started.get_or_insert_with(Instant::now);
            return false;
        }
        if k >= self.outage.1 {
            self.ended = true;
        }
        true
    }
}

fn check_imu(imu: &ImuSample, time: &se3_core::time::TimeBase, seen: &mut Seen) {
    let k = imu.header.tick;
    seen.imu += 1;
    match seen.last_imu_tick {
        Some(last) if k <= last => seen.tick_repeats += 1,
        Some(last) if k > last + 1 => seen.tick_gaps += k - last - 1,
        _ => {}
    }
    seen.last_imu_tick = Some(seen.last_imu_tick.map_or(k, |l| l.max(k)));
    if imu.header.sample_time_ns != time.time_ns(k) {
        seen.bad_sample_time += 1;
    }
    if imu.flags & imu_flags::ATTITUDE_VALID != 0 {
        seen.attitudes += 1;
        if seen
            .last_attitude_ns
            .is_some_and(|t| imu.attitude_time_ns <= t)
        {
            seen.attitude_not_increasing += 1;
        }
        seen.last_attitude_ns = Some(imu.attitude_time_ns);
    }
}

/// Statuses of the driver: counts, kind, failsafe transitions during the outage.
fn drain_status(
    status_in: &ports::Inlet<ipc::Service, Status>,
    seen: &mut Seen,
    outage: Option<(Instant, bool)>,
    running: bool,
) -> Result<()> {
    while let Some(s) = status_in.take()? {
        if s.process_kind() == Ok(ProcessKind::Launcher) {
            continue;
        }
        seen.statuses += 1;
        let now = Instant::now();
        if running && let Some(t) = seen.last_status_at {
            seen.max_status_gap = seen.max_status_gap.max(now - t);
        }
        seen.last_status_at = Some(now);
        if s.process_kind() != Ok(ProcessKind::Driver) {
            seen.wrong_kind += 1;
        }
        if let Some((_, ended)) = outage {
            if s.mode == u32::from(Mode::Failsafe) {
                seen.failsafe_entered_at.get_or_insert_with(Instant::now);
            } else if ended
                && seen.failsafe_entered_at.is_some()
                && s.mode == u32::from(Mode::Running)
            {
                seen.running_after_outage = true;
            }
        }
        seen.last_status = Some(s);
    }
    Ok(())
}

/// Prints the report as a table.
pub fn print(report: &Report) -> std::io::Result<()> {
    crate::outln!(
        "se3 driver-check: {} ({} clock, {:.1} s)",
        report.driver,
        report.clock,
        report.duration_s
    )?;
    for r in &report.rules {
        crate::outln!(
            "  {:<5} {:<18} {}",
            if r.pass { "PASS" } else { "FAIL" },
            r.rule,
            r.detail
        )?;
    }
    if report.passed() {
        crate::outln!("all {} rules kept", report.rules.len())?;
    } else {
        crate::outln!("broken: {}", report.failed().join(", "))?;
    }
    Ok(())
}
