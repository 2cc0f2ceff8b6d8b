//! The `se3-plant` process: integrates the vehicle and publishes its truth
//! every tick. The only module of the crate that does I/O.
//!
//! Tick `k` is the state at `t_k = k · dt`. The command derived from truth `k`
//! is applied, zero-order held, over `[t_k, t_k+1]`, exactly as `se3 sim`:
//! - `--realtime` (default): ticks on absolute `CLOCK_MONOTONIC` deadlines
//!   every `dt` ([`se3_node::timer::PeriodicTimer`], timer slack 1 ns). At
//!   each deadline the newest command received so far is applied over the
//!   period that just ended and truth `k+1` is published; if that command is
//!   not the one of tick `k` (the chain was slower than a period) it counts as
//!   stale, a wake-up later than `stack.late_threshold_us` as a late tick.
//! - `--lockstep`: publishes truth `k`, waits for the command of tick `k`,
//!   steps, publishes `k+1`: as fast as the processes allow, deterministic.
//!   Started by the launcher (`--wait-for-start`), it also stays within
//!   `RECORDER_WINDOW_TICKS` of the launcher's `Progress`, so the recording is
//!   complete even when the launcher is descheduled.
//!
//! Command timeout and failsafe: in realtime, when no valid command arrived
//! for `stack.command_timeout_ms` (default 20 ms), the plant enters the
//! failsafe of `stack.failsafe`: `hover` = collective thrust `m g` of the
//! plant's vehicle and zero torque, or `motors_off` = zero wrench. It logs
//! it, sets mode `failsafe` in its status (and the truth flag `FAILSAFE`),
//! counts the entry, and leaves it when valid commands resume. In lockstep
//! the same happens when command `k` has not arrived after
//! `stack.lockstep_timeout_ms` of wall time (a dead or stuck controller).
//! Invalid commands are rejected by the contract and never applied.
//!
//! After `run.duration_s` the plant stops ticking (mode `finished`) and idles
//! until it is stopped.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;
use se3_core::msg::{
    ActuatorCommand, ClockMode, ControlCommand, Mode, ProcessKind, RunControl, VehicleTruth,
};
use se3_core::time::monotonic_ns;
use se3_core::topics::PIPELINE_BUFFER;
use se3_node::context::{NodeContext, NodeError};
use se3_node::driver::CommandWatchdog;
use se3_node::latency::{self, TimingLog, WaitStrategy, WaitWindow};
use se3_node::ports;
use se3_node::scaffold::Scaffold;
use se3_node::timer::{self, PeriodicTimer};
use se3_node::{os, timing};

use crate::core::{PlantCore, plant_params};

/// Ports and bookkeeping of the running node.
struct Io<S: Service> {
    sc: Scaffold<S>,
    truth_out: ports::Outlet<S, VehicleTruth>,
    command_in: ports::Inlet<S, ActuatorCommand>,
    /// Publish stamp of the last truth, ns.
    last_truth_ns: u64,
    /// Realtime: commands for a tick the plant has not reached (a bad clock
    /// upstream): never applied, counted as rejected.
    future_commands: u64,
}

impl<S: Service> Io<S> {
    fn publish_truth(&mut self, core: &PlantCore) -> Result<(), NodeError> {
        let k = core.tick();
        let sent = self
            .truth_out
            .publish(core.truth(), k, core.time().time_ns(k))?;
        self.last_truth_ns = sent.publish_time_ns;
        self.sc.status.tick = k;
        self.sc.status.sample_time_ns = core.time().time_ns(k);
        Ok(())
    }

    fn housekeeping(
        &mut self,
        core: &PlantCore,
        stats: Option<timer::TickStats>,
    ) -> Result<(), NodeError> {
        if self.command_in.clear_events()? {
            tracing::warn!("the command publisher (se3-controller) died");
        }
        let c = self.command_in.counters();
        let s = &mut self.sc.status.status;
        (s.received, s.rejected, s.lost) = (c.received, c.rejected + self.future_commands, c.lost);
        s.published = self.truth_out.published();
        s.stale_commands = core.stale_commands;
        if let Some(t) = stats {
            (s.late, s.skipped_deadlines) = (t.late, t.overruns);
            (s.max_latency_ns, s.sum_latency_ns) = (t.max_latency_ns, t.sum_latency_ns);
        }
        Ok(self.sc.keep_alive(monotonic_ns())?)
    }

    fn enter_failsafe(&mut self, core: &PlantCore, why: &str) -> Result<(), NodeError> {
        if self.sc.status.mode() != Mode::Failsafe {
            self.sc.status.status.failsafe_entries += 1;
            let w = core.failsafe_wrench();
            tracing::warn!(
                tick = core.tick(),
                "{why}: entering the failsafe (thrust {:.3} N, zero torque)",
                w.f
            );
            self.sc.status.set_mode(Mode::Failsafe)?;
        }
        Ok(())
    }

    fn leave_failsafe(&mut self, core: &PlantCore) -> Result<(), NodeError> {
        if self.sc.status.mode() == Mode::Failsafe {
            tracing::info!(tick = core.tick(), "commands resumed: leaving the failsafe");
        }
        if self.sc.status.mode() != Mode::Running {
            self.sc.status.set_mode(Mode::Running)?;
        }
        Ok(())
    }
}

/// Runs the plant node until `shutdown` is set.
pub fn run<S: Service>(ctx: &NodeContext, shutdown: &AtomicBool) -> Result<(), NodeError>
where
    iceoryx2::port::listener::Listener<S>: FileDescriptorBased,
{
    let params = plant_params(&ctx.config)?;
    let initial = ctx.run.initial_state()?;
    let mut core = PlantCore::new(params, initial, ctx.time, ctx.stack.failsafe)?;
    let sc = Scaffold::<S>::new(ctx, ProcessKind::Plant)?;
    let mut io = Io {
        truth_out: sc.outlet()?,
        command_in: sc.pipeline_inlet(PIPELINE_BUFFER)?,
        sc,
        last_truth_ns: 0,
        future_commands: 0,
    };
    let control_in = io.sc.inlet::<RunControl>(8)?;
    let last_tick = ctx.last_tick();
    tracing::info!(
        instance = ctx.instance(),
        clock = %ctx.clock,
        ticks = last_tick,
        dt_s = ctx.time.dt_s,
        failsafe = ?ctx.stack.failsafe,
        "se3-plant ready: command -> truth"
    );
    io.sc.status.publish_now()?;
    if ctx.wait_for_start && !wait_for_start(&control_in, &mut io, &core, shutdown)? {
        return stop(io);
    }
    io.sc.status.set_mode(Mode::Running)?;
    match ctx.clock {
        ClockMode::Realtime => run_realtime(ctx, &mut core, &mut io, last_tick, shutdown)?,
        ClockMode::Lockstep => {
            // Paced by the launcher's recording only when a launcher started us.
            let recorder = ctx.wait_for_start.then_some(&control_in);
            run_lockstep(ctx, &mut core, &mut io, last_tick, recorder, shutdown)?
        }
    }
    if core.tick() >= last_tick {
        io.sc.status.set_mode(Mode::Finished)?;
        tracing::info!(
            ticks = core.tick(),
            "duration reached: finished, idling until stopped"
        );
        while !shutdown.load(Ordering::Relaxed) {
            io.command_in.wait(Duration::from_millis(50))?;
            while io.command_in.take()?.is_some() {}
            io.housekeeping(&core, None)?;
        }
    }
    stop(io)
}

fn stop<S: Service>(mut io: Io<S>) -> Result<(), NodeError> {
    let s = io.sc.status.status;
    let details = format!(
        ", ticks {}, stale commands {}, failsafe entries {}",
        s.published, s.stale_commands, s.failsafe_entries
    );
    Ok(io.sc.finish(None, &details)?)
}

/// Waits for `Start` on the control topic; false if stopped meanwhile.
fn wait_for_start<S: Service>(
    control_in: &ports::Inlet<S, RunControl>,
    io: &mut Io<S>,
    core: &PlantCore,
    shutdown: &AtomicBool,
) -> Result<bool, NodeError> {
    tracing::info!("waiting for the launcher's start");
    while !shutdown.load(Ordering::Relaxed) {
        control_in.wait(Duration::from_millis(50))?;
        while let Some(c) = control_in.take()? {
            if ControlCommand::try_from(c.command) == Ok(ControlCommand::Start) {
                return Ok(true);
            }
        }
        io.housekeeping(core, None)?;
    }
    Ok(false)
}

fn run_realtime<S: Service>(
    ctx: &NodeContext,
    core: &mut PlantCore,
    io: &mut Io<S>,
    last_tick: u64,
    shutdown: &AtomicBool,
) -> Result<(), NodeError>
where
    iceoryx2::port::listener::Listener<S>: FileDescriptorBased,
{
    os::set_timer_slack_ns(1);
    let lat = timing::latency_params(&ctx.config)?;
    let mut log = TimingLog::new(&lat, "plant", latency::PLANT_COLUMNS);
    let sched = if lat.realtime {
        latency::apply_latency_scheduling(&lat, "plant")
    } else {
        let rt = os::try_realtime(ctx.stack.plant_realtime_priority, ctx.stack.lock_memory);
        if ctx.stack.plant_realtime_priority > 0 && !rt.fifo {
            tracing::warn!(
                "SCHED_FIFO {} refused; ticking at normal priority",
                ctx.stack.plant_realtime_priority
            );
        }
        format!(
            "{}, mlockall {}{}",
            se3_node::os::scheduling_policy(),
            rt.memory_locked,
            latency::apply_placement(&lat, "plant")
        )
    };
    // The tick's wait (`lat.wait`) and the command's (blocks under a hybrid
    // wait when the controller shares the plant's CPU).
    let (strategy, command_wait) = if ctx.busy_poll {
        (WaitStrategy::Spin, WaitStrategy::Spin)
    } else {
        (lat.wait, lat.input_wait("plant"))
    };
    log.set_info(format!(
        "plant: {sched}, wait {} (command {})",
        strategy.as_str(),
        command_wait.as_str()
    ));
    let window = WaitWindow::new(&lat, ctx.time.dt_ns);
    // Stop waiting for the command this long before the deadline, so that the
    // tick itself is never delayed by a command wake-up.
    let guard_ns = 30_000u64.min(ctx.time.dt_ns / 4);
    // The same watchdog a driver uses: a command older than the timeout is not applied.
    let mut watchdog = CommandWatchdog::new(
        ctx.stack.command_timeout,
        ctx.stack.failsafe,
        core.failsafe_wrench().f,
    );
    let start = monotonic_ns();
    let mut timer = PeriodicTimer::new(
        start,
        ctx.time.dt_ns,
        ctx.stack.late_threshold.as_nanos() as u64,
    );
    io.publish_truth(core)?;
    let mut row = [0, start, start, io.last_truth_ns, 0, u64::MAX];
    let mut command: Option<ActuatorCommand> = None;
    // The grace period for the first command starts now.
    let mut last_command_ns = start;
    let stop = || shutdown.load(Ordering::Relaxed);
    while core.tick() < last_tick && !stop() {
        // Between ticks: sleep in the command listener until command k arrives
        // (its receive stamp closes the loop), or until just before the deadline.
        loop {
            take_commands(
                io,
                core.tick(),
                &mut command,
                &mut last_command_ns,
                &mut row,
            )?;
            let now = monotonic_ns();
            let wait_until = timer.next_deadline_ns().saturating_sub(guard_ns);
            if row[4] != 0 || now >= wait_until || stop() {
                break;
            }
            io.command_in.wait_with(
                command_wait,
                &window,
                Duration::from_nanos(wait_until - now),
            )?;
        }
        let (wake_ns, lateness_ns) = timer.wait_with(strategy, window.before_ns, 50, stop);
        take_commands(
            io,
            core.tick(),
            &mut command,
            &mut last_command_ns,
            &mut row,
        )?;
        log.record(row);
        let age_ns = monotonic_ns().saturating_sub(last_command_ns);
        let decision = watchdog.check(command.as_ref(), age_ns);
        let applied = command.as_ref().filter(|_| !decision.failsafe);
        if decision.failsafe {
            io.enter_failsafe(
                core,
                &format!("no command for {:.1} ms", age_ns as f64 * 1e-6),
            )?;
        } else if applied.is_some() {
            io.leave_failsafe(core)?;
        }
        core.step(applied);
        io.publish_truth(core)?;
        row = [
            core.tick(),
            wake_ns - lateness_ns,
            wake_ns,
            io.last_truth_ns,
            0,
            u64::MAX,
        ];
        io.housekeeping(core, Some(timer.stats()))?;
    }
    io.housekeeping(core, Some(timer.stats()))?;
    if let Err(e) = log.write() {
        tracing::warn!("cannot write the timing log: {e}");
    }
    Ok(())
}

/// Drains the command queue: keeps the newest command not newer than tick `k`,
/// and stamps the arrival of command `k` into the timing row.
fn take_commands<S: Service>(
    io: &mut Io<S>,
    k: u64,
    command: &mut Option<ActuatorCommand>,
    last_command_ns: &mut u64,
    row: &mut [u64; latency::TIMING_COLUMNS],
) -> Result<(), NodeError> {
    while let Some(c) = io.command_in.take()? {
        if c.header.tick == k && row[4] == 0 {
            row[4] = io.command_in.last_receive_ns();
            row[5] = c.header.seq;
        }
        if c.header.tick > k {
            io.future_commands += 1;
            if io.future_commands == 1 {
                tracing::warn!(
                    tick = k,
                    command_tick = c.header.tick,
                    "a command for a tick not reached yet: rejected (further ones are counted)"
                );
            }
        } else if command.is_none_or(|old| c.header.tick > old.header.tick) {
            *command = Some(c);
            *last_command_ns = io.command_in.last_receive_ns();
        }
    }
    Ok(())
}

fn run_lockstep<S: Service>(
    ctx: &NodeContext,
    core: &mut PlantCore,
    io: &mut Io<S>,
    last_tick: u64,
    recorder: Option<&ports::Inlet<S, RunControl>>,
    shutdown: &AtomicBool,
) -> Result<(), NodeError> {
    let timeout_ns = ctx.stack.lockstep_timeout.as_nanos() as u64;
    let mut late = 0u64;
    let mut pace = ports::RecorderPace::default();
    io.publish_truth(core)?;
    while core.tick() < last_tick && !shutdown.load(Ordering::Relaxed) {
        let k = core.tick();
        // Stay within the recorder's window, so that it never loses a sample.
        if let Some(control_in) = recorder {
            pace.wait(control_in, k, shutdown)?;
        }
        let published_ns = monotonic_ns();
        let mut command = None;
        loop {
            while let Some(c) = io.command_in.take()? {
                if c.header.tick == k {
                    command = Some(c);
                } else {
                    late += 1;
                }
            }
            if command.is_some() || shutdown.load(Ordering::Relaxed) {
                break;
            }
            let waited = monotonic_ns().saturating_sub(published_ns);
            if waited > timeout_ns {
                io.enter_failsafe(
                    core,
                    &format!(
                        "no command for tick {k} after {:.0} ms",
                        waited as f64 * 1e-6
                    ),
                )?;
                break;
            }
            io.command_in.wait_lockstep(Duration::from_millis(20))?;
            if monotonic_ns().saturating_sub(published_ns) > 20_000_000 {
                io.housekeeping(core, None)?;
            }
        }
        if shutdown.load(Ordering::Relaxed) {
            break;
        }
        if command.is_some() {
            io.leave_failsafe(core)?;
        }
        core.step(command.as_ref());
        io.publish_truth(core)?;
        io.sc.status.status.late = late;
        if core.tick().is_multiple_of(64) {
            io.housekeeping(core, None)?;
        }
    }
    io.sc.status.status.late = late;
    io.housekeeping(core, None)?;
    Ok(())
}
