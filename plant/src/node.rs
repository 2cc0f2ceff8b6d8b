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
    ActuatorCommand, ClockMode, ControlCommand, Mode, ProcessKind, RunControl, Status,
    VehicleTruth, truth_flags,
};
use se3_core::time::{TimeBase, monotonic_ns};
use se3_core::topics::PIPELINE_BUFFER;
use se3_core::{RigidBodyState, Wrench};
use se3_node::config::{self, FailsafeMode};
use se3_node::context::{NodeContext, NodeError};
use se3_node::latency::{self, TimingLog, WaitStrategy, WaitWindow};
use se3_node::ports::{self, PeerWatch, StatusReporter};
use se3_node::timer::{self, PeriodicTimer};
use se3_node::{channel, os, timing};

use crate::config::{ActuatorConfig, DisturbanceConfig, PlantConfig, PlantParams, VehicleConfig};
use crate::plant::{Plant, StepReport};

/// `[plant]` of the scenario file (the integrator's substeps).
#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantSection {
    pub substeps: u32,
}

impl Default for PlantSection {
    fn default() -> Self {
        Self {
            substeps: PlantConfig::default().substeps,
        }
    }
}

/// The plant configuration from the tables `[vehicle]`, `[actuator]`, `[disturbance]`, `[plant]`.
pub fn plant_params(cfg: &config::ResolvedConfig) -> Result<PlantParams, NodeError> {
    let vehicle: VehicleConfig = cfg.section("vehicle")?;
    let actuator: ActuatorConfig = cfg.section("actuator")?;
    let disturbance: DisturbanceConfig = cfg.section("disturbance")?;
    let plant: PlantSection = cfg.section("plant")?;
    PlantConfig {
        vehicle,
        actuator,
        disturbance,
        substeps: plant.substeps,
    }
    .validate()
    .map_err(|e| NodeError::Config(e.to_string()))
}

/// The plant's per-tick logic, no I/O.
pub struct PlantCore {
    plant: Plant,
    time: TimeBase,
    tick: u64,
    failsafe_wrench: Wrench,
    /// What the step that ended at the current tick did (`None` at tick 0).
    last_report: Option<StepReport>,
    last_flags: u32,
    applied: Option<(u64, u64)>,
    /// Steps whose command was not derived from the previous tick.
    pub stale_commands: u64,
}

impl PlantCore {
    pub fn new(
        params: PlantParams,
        initial: RigidBodyState,
        time: TimeBase,
        failsafe: FailsafeMode,
    ) -> Result<Self, NodeError> {
        let vehicle = *params.vehicle();
        let plant = Plant::try_new(params, initial)
            .map_err(|e| NodeError::Config(format!("initial state: {e}")))?;
        let failsafe_wrench = match failsafe {
            FailsafeMode::Hover => Wrench {
                f: vehicle.mass() * vehicle.gravity(),
                tau: nalgebra::Vector3::zeros(),
            },
            FailsafeMode::MotorsOff => Wrench::zero(),
        };
        Ok(Self {
            plant,
            time,
            tick: 0,
            failsafe_wrench,
            last_report: None,
            last_flags: 0,
            applied: None,
            stale_commands: 0,
        })
    }

    /// The current tick (the truth about to be, or just, published).
    pub fn tick(&self) -> u64 {
        self.tick
    }

    pub fn failsafe_wrench(&self) -> Wrench {
        self.failsafe_wrench
    }

    pub fn state(&self) -> &RigidBodyState {
        self.plant.state()
    }

    /// The truth message of the current tick (header stamped by the outlet).
    pub fn truth(&self) -> VehicleTruth {
        let mut m = VehicleTruth::default();
        m.set_state(self.plant.state());
        let (achieved, rotors, specific_force) = match &self.last_report {
            Some(r) => (r.achieved, r.rotor_thrusts, r.specific_force_body),
            None => {
                let rotors = self.plant.rotor_thrusts();
                let w = self.plant.mixer().wrench(&rotors);
                let sf = crate::dynamics::specific_force_body(
                    self.plant.params().vehicle(),
                    &w,
                    self.plant.disturbance(),
                    &self.plant.state().r,
                );
                (w, rotors, sf)
            }
        };
        m.achieved_thrust_n = achieved.f;
        m.achieved_torque_nm = achieved.tau.into();
        m.rotor_thrusts_n = rotors;
        m.specific_force_body_m_s2 = specific_force.into();
        m.flags = self.last_flags;
        (m.applied_command_seq, m.applied_command_tick) =
            self.applied.unwrap_or((u64::MAX, u64::MAX));
        m
    }

    /// Advances one tick under `command` (the failsafe wrench when `None`).
    pub fn step(&mut self, command: Option<&ActuatorCommand>) -> &StepReport {
        let mut flags = 0;
        let wrench = match command {
            Some(c) => {
                if c.header.tick != self.tick {
                    self.stale_commands += 1;
                    flags |= truth_flags::STALE_COMMAND;
                }
                self.applied = Some((c.header.seq, c.header.tick));
                c.wrench()
            }
            None => {
                flags |= truth_flags::FAILSAFE;
                self.failsafe_wrench
            }
        };
        let report = self.plant.step(&wrench, self.time.dt_s);
        if report.command_rejected {
            flags |= truth_flags::COMMAND_REJECTED;
        }
        if report.saturation.any() {
            flags |= truth_flags::SATURATED;
        }
        self.last_flags = flags;
        self.tick += 1;
        self.last_report.insert(report)
    }
}

/// Ports and bookkeeping of the running node.
struct Io<S: Service> {
    truth_out: ports::Outlet<S, VehicleTruth>,
    command_in: ports::Inlet<S, ActuatorCommand>,
    status: StatusReporter<S>,
    peers: PeerWatch,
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
            .publish(core.truth(), k, core.time.time_ns(k))?;
        self.last_truth_ns = sent.publish_time_ns;
        self.status.tick = k;
        self.status.sample_time_ns = core.time.time_ns(k);
        Ok(())
    }

    fn housekeeping(
        &mut self,
        node: &Node<S>,
        core: &PlantCore,
        stats: Option<timer::TickStats>,
    ) -> Result<(), NodeError> {
        if self.command_in.clear_events()? {
            tracing::warn!("the command publisher (se3-controller) died");
        }
        let c = self.command_in.counters();
        let s = &mut self.status.status;
        (s.received, s.rejected, s.lost) = (c.received, c.rejected + self.future_commands, c.lost);
        s.published = self.truth_out.published();
        s.stale_commands = core.stale_commands;
        if let Some(t) = stats {
            (s.late, s.skipped_deadlines) = (t.late, t.overruns);
            (s.max_latency_ns, s.sum_latency_ns) = (t.max_latency_ns, t.sum_latency_ns);
        }
        let now = monotonic_ns();
        self.status.maybe_publish(now)?;
        self.peers.poll(node, |e| tracing::warn!("peer lost: {e}"));
        Ok(())
    }

    fn enter_failsafe(&mut self, core: &PlantCore, why: &str) -> Result<(), NodeError> {
        if self.status.mode() != Mode::Failsafe {
            self.status.status.failsafe_entries += 1;
            let w = core.failsafe_wrench();
            tracing::warn!(
                tick = core.tick(),
                "{why}: entering the failsafe (thrust {:.3} N, zero torque)",
                w.f
            );
            self.status.set_mode(Mode::Failsafe)?;
        }
        Ok(())
    }

    fn leave_failsafe(&mut self, core: &PlantCore) -> Result<(), NodeError> {
        if self.status.mode() == Mode::Failsafe {
            tracing::info!(tick = core.tick(), "commands resumed: leaving the failsafe");
        }
        if self.status.mode() != Mode::Running {
            self.status.set_mode(Mode::Running)?;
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
    let instance = ctx.instance();
    let node = channel::create_node::<S>(&ctx.iceoryx, instance, ProcessKind::Plant)?;
    let truth = channel::open_channel::<S, VehicleTruth>(&node, instance)?;
    let commands = channel::open_channel::<S, ActuatorCommand>(&node, instance)?;
    let statuses = channel::open_channel::<S, Status>(&node, instance)?;
    let controls = channel::open_channel::<S, RunControl>(&node, instance)?;
    let mut io = Io {
        truth_out: truth.outlet()?.with_faults(&ctx.faults),
        command_in: commands.inlet(PIPELINE_BUFFER)?,
        status: StatusReporter::new(
            statuses.outlet()?.with_faults(&ctx.faults),
            ProcessKind::Plant,
            ctx.clock,
            ctx.stack.status_period,
        ),
        peers: PeerWatch::new(instance, Duration::from_millis(500)),
        last_truth_ns: 0,
        future_commands: 0,
    };
    let control_in = controls.inlet(8)?;
    let last_tick = ctx.last_tick();
    tracing::info!(
        instance,
        clock = %ctx.clock,
        ticks = last_tick,
        dt_s = ctx.time.dt_s,
        failsafe = ?ctx.stack.failsafe,
        "se3-plant ready: command -> truth"
    );
    io.status.publish_now()?;
    if ctx.wait_for_start && !wait_for_start(&control_in, &mut io, &node, &core, shutdown)? {
        return stop(&mut io);
    }
    io.status.set_mode(Mode::Running)?;
    match ctx.clock {
        ClockMode::Realtime => run_realtime(ctx, &node, &mut core, &mut io, last_tick, shutdown)?,
        ClockMode::Lockstep => {
            // Paced by the launcher's recording only when a launcher started us.
            let recorder = ctx.wait_for_start.then_some(&control_in);
            run_lockstep(
                ctx, &node, &mut core, &mut io, last_tick, recorder, shutdown,
            )?
        }
    }
    if core.tick() >= last_tick {
        io.status.set_mode(Mode::Finished)?;
        tracing::info!(
            ticks = core.tick(),
            "duration reached: finished, idling until stopped"
        );
        while !shutdown.load(Ordering::Relaxed) {
            io.command_in.wait(Duration::from_millis(50))?;
            while io.command_in.take()?.is_some() {}
            io.housekeeping(&node, &core, None)?;
        }
    }
    stop(&mut io)
}

fn stop<S: Service>(io: &mut Io<S>) -> Result<(), NodeError> {
    io.status.publish_stopped()?;
    let s = io.status.status;
    tracing::info!(
        ticks = s.published,
        received = s.received,
        rejected = s.rejected,
        lost = s.lost,
        late = s.late,
        stale = s.stale_commands,
        failsafe_entries = s.failsafe_entries,
        "se3-plant stopped"
    );
    Ok(())
}

/// Waits for `Start` on the control topic; false if stopped meanwhile.
fn wait_for_start<S: Service>(
    control_in: &ports::Inlet<S, RunControl>,
    io: &mut Io<S>,
    node: &Node<S>,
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
        io.housekeeping(node, core, None)?;
    }
    Ok(false)
}

fn run_realtime<S: Service>(
    ctx: &NodeContext,
    node: &Node<S>,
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
    let timeout_ns = ctx.stack.command_timeout.as_nanos() as u64;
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
        let fresh = command.is_some() && age_ns <= timeout_ns;
        if fresh {
            io.leave_failsafe(core)?;
        } else if age_ns > timeout_ns {
            io.enter_failsafe(
                core,
                &format!("no command for {:.1} ms", age_ns as f64 * 1e-6),
            )?;
        }
        let applied = if fresh { command.as_ref() } else { None };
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
        io.housekeeping(node, core, Some(timer.stats()))?;
    }
    io.housekeeping(node, core, Some(timer.stats()))?;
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

#[allow(clippy::too_many_arguments)]
fn run_lockstep<S: Service>(
    ctx: &NodeContext,
    node: &Node<S>,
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
            if ctx.busy_poll {
                std::thread::yield_now();
            } else {
                io.command_in.wait(Duration::from_millis(20))?;
            }
            if monotonic_ns().saturating_sub(published_ns) > 20_000_000 {
                io.housekeeping(node, core, None)?;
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
        io.status.status.late = late;
        if core.tick().is_multiple_of(64) {
            io.housekeeping(node, core, None)?;
        }
    }
    io.status.status.late = late;
    io.housekeeping(node, core, None)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use se3_core::msg::Header;

    fn core(failsafe: FailsafeMode) -> PlantCore {
        let params = PlantConfig::default().validate().expect("defaults");
        PlantCore::new(
            params,
            RigidBodyState::at_rest(),
            TimeBase::from_rate_hz(500.0),
            failsafe,
        )
        .expect("core")
    }

    #[test]
    fn tick_zero_reports_the_initial_hover_rotors() {
        let c = core(FailsafeMode::Hover);
        let t = c.truth();
        assert_eq!(t.validate(), Ok(()));
        let mg = 0.456 * 9.81;
        assert!(
            (t.achieved_thrust_n - mg).abs() < 1e-12,
            "{}",
            t.achieved_thrust_n
        );
        // Hover thrust at rest, level: the accelerometer reads -g along body z.
        assert!((t.specific_force_body_m_s2.z + 9.81).abs() < 1e-12);
        assert_eq!(t.applied_command_tick, u64::MAX);
    }

    #[test]
    fn the_failsafe_applies_hover_thrust_or_nothing() {
        let mut c = core(FailsafeMode::Hover);
        c.step(None);
        let t = c.truth();
        assert!(t.has_flag(truth_flags::FAILSAFE));
        assert!((t.achieved_thrust_n - 0.456 * 9.81).abs() < 1e-9);
        // Hover thrust keeps the vehicle at rest.
        assert!(c.state().rho.norm() < 1e-12);
        let mut c = core(FailsafeMode::MotorsOff);
        c.step(None);
        assert_eq!(c.truth().achieved_thrust_n, 0.0);
        assert!(c.state().nu.z > 0.0, "falls (NED z down)");
    }

    #[test]
    fn a_command_of_an_older_tick_counts_as_stale() {
        let mut c = core(FailsafeMode::Hover);
        let cmd = ActuatorCommand {
            header: Header {
                tick: 0,
                seq: 7,
                ..Default::default()
            },
            thrust_n: 0.456 * 9.81,
            ..Default::default()
        };
        c.step(Some(&cmd));
        assert_eq!(c.stale_commands, 0);
        assert_eq!(c.truth().applied_command_seq, 7);
        c.step(Some(&cmd));
        assert_eq!(c.stale_commands, 1);
        assert!(c.truth().has_flag(truth_flags::STALE_COMMAND));
        assert_eq!(c.tick(), 2);
    }
}
