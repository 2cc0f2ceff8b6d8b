//! The driver kit: what a process needs to stand in for `se3-plant` +
//! `se3-sensors` (a flight controller link, an external simulator), so that
//! its author writes only the device I/O. See `docs/driver-contract.md`.
//!
//! - [`DriverPorts`]: the stack side of a driver. Opens node `driver` of the
//!   instance with publishers on `imu` and `pose` (and `truth` for a simulator
//!   that knows it), the `command` subscriber, the status heartbeat and the
//!   launcher's control topic. Every outgoing message is validated before it
//!   is sent: an invalid value is counted and returned as an error, never
//!   published.
//! - [`DeviceClock`]: maps the device's own time stamps to the run's time base
//!   (first sample = tick 0), refusing time that runs backwards or leaps ahead.
//! - [`CommandWatchdog`]: the driver's own failsafe when commands stop
//!   (`stack.command_timeout_ms`, then the wrench of `stack.failsafe`).
//!
//! A driver binary calls `se3_core::process::main(ProcessKind::Driver, args,
//! true, node_loop)`, so it takes the command line every node takes and
//! `se3 run --plant <path>` can start it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;

use crate::clock::{TimeBase, monotonic_ns};
use crate::msg::{
    ActuatorCommand, ControlCommand, Header, ImuSample, Invalid, Message, Mode, PoseFix,
    ProcessKind, RunControl, Status, VehicleTruth,
};
use crate::services::{
    self, ContractError, FailsafeMode, Inlet, NodeContext, NodeError, Outlet, PIPELINE_BUFFER,
    PeerWatch, RateLimit, RecorderPace, StatusReporter, Topic,
};
use crate::tick::MAX_TICK_JUMP;
use crate::{STANDARD_GRAVITY, Wrench};

/// What a driver did wrong, or what failed underneath it.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    /// An outgoing message failed the contract's checks; it was not sent.
    #[error("{topic}: refusing to publish an invalid message: {reason}")]
    Invalid {
        topic: &'static str,
        reason: Invalid,
    },
    #[error("device clock: {0}")]
    Clock(#[from] ClockFault),
    #[error(transparent)]
    Contract(#[from] ContractError),
}

impl From<DriverError> for NodeError {
    fn from(e: DriverError) -> Self {
        match e {
            DriverError::Contract(c) => NodeError::Contract(c),
            other => NodeError::Runtime(other.to_string()),
        }
    }
}

/// A device time stamp that cannot be mapped to a tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ClockFault {
    #[error("device time went backwards by {by_ns} ns")]
    Backwards { by_ns: u64 },
    #[error("two samples in tick {tick} (the device runs faster than the control rate)")]
    SameTick { tick: u64 },
    #[error(
        "device time leapt {ticks} ticks ahead of tick {last} (more than {MAX_TICK_JUMP}); call reset() after a device restart"
    )]
    Leap { last: u64, ticks: u64 },
}

/// The device's clock in the run's time base: the first sample mapped is tick 0.
#[derive(Clone, Copy, Debug)]
pub struct DeviceClock {
    time: TimeBase,
    first_ns: Option<u64>,
    last: Option<(u64, u64)>,
}

impl DeviceClock {
    pub fn new(time: TimeBase) -> Self {
        Self {
            time,
            first_ns: None,
            last: None,
        }
    }

    /// Forgets the epoch (the next sample is tick 0 again), e.g. after the device rebooted.
    pub fn reset(&mut self) {
        self.first_ns = None;
        self.last = None;
    }

    /// The tick of a sample the device stamped `device_ns`, and the sample time
    /// of that tick in the run's time base: `k = round((t − t₀) / dt)`. Ticks
    /// must increase by at least one and at most [`MAX_TICK_JUMP`] per sample.
    pub fn map(&mut self, device_ns: u64) -> Result<(u64, u64), ClockFault> {
        let first = *self.first_ns.get_or_insert(device_ns);
        let Some(since) = device_ns.checked_sub(first) else {
            return Err(ClockFault::Backwards {
                by_ns: first - device_ns,
            });
        };
        let dt = self.time.dt_ns;
        let tick = (since + dt / 2) / dt;
        if let Some((last_tick, last_ns)) = self.last {
            if device_ns < last_ns {
                return Err(ClockFault::Backwards {
                    by_ns: last_ns - device_ns,
                });
            }
            if tick <= last_tick {
                return Err(ClockFault::SameTick { tick });
            }
            if tick - last_tick > MAX_TICK_JUMP {
                return Err(ClockFault::Leap {
                    last: last_tick,
                    ticks: tick - last_tick,
                });
            }
        }
        self.last = Some((tick, device_ns));
        Ok((tick, self.time.time_ns(tick)))
    }

    /// A device time (e.g. when a position was measured) in the run's time
    /// base, ns; `None` before the first sample or before the epoch.
    pub fn run_time_ns(&self, device_ns: u64) -> Option<u64> {
        device_ns.checked_sub(self.first_ns?)
    }
}

/// The driver's own failsafe: a command older than the timeout is not applied;
/// the failsafe wrench is, until commands resume.
#[derive(Clone, Copy, Debug)]
pub struct CommandWatchdog {
    timeout_ns: u64,
    failsafe: Wrench,
    engaged: bool,
    /// Times the failsafe was entered.
    pub entries: u64,
}

/// What [`CommandWatchdog::check`] decided.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Applied {
    pub wrench: Wrench,
    /// The failsafe wrench is applied.
    pub failsafe: bool,
    /// The failsafe was entered (`Some(true)`) or left (`Some(false)`) just now.
    pub transition: Option<bool>,
}

impl CommandWatchdog {
    /// `hover_thrust_n`: the vehicle's `m g`, applied by `FailsafeMode::Hover`.
    pub fn new(timeout: Duration, mode: FailsafeMode, hover_thrust_n: f64) -> Self {
        let failsafe = match mode {
            FailsafeMode::Hover => Wrench {
                f: hover_thrust_n,
                tau: nalgebra::Vector3::zeros(),
            },
            FailsafeMode::MotorsOff => Wrench::zero(),
        };
        Self {
            timeout_ns: u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX),
            failsafe,
            engaged: false,
            entries: 0,
        }
    }

    pub fn failsafe_wrench(&self) -> Wrench {
        self.failsafe
    }

    /// The wrench to apply: the command's if it was received at most the
    /// timeout ago (`age_ns`), the failsafe's otherwise.
    /// Before any command, `age_ns` is the time since the start: the stack
    /// gets the timeout's grace for its first command.
    pub fn check(&mut self, command: Option<&ActuatorCommand>, age_ns: u64) -> Applied {
        let within = age_ns <= self.timeout_ns;
        if command.is_none() && within && !self.engaged {
            return Applied {
                wrench: self.failsafe,
                failsafe: false,
                transition: None,
            };
        }
        let fresh = command.filter(|_| within);
        let was = self.engaged;
        self.engaged = fresh.is_none();
        if self.engaged && !was {
            self.entries += 1;
        }
        Applied {
            wrench: fresh.map_or(self.failsafe, ActuatorCommand::wrench),
            failsafe: self.engaged,
            transition: (self.engaged != was).then_some(self.engaged),
        }
    }
}

/// The stack side of a driver process.
pub struct DriverPorts<S: Service> {
    node: Node<S>,
    time: TimeBase,
    lockstep: bool,
    wait_for_start: bool,
    imu_out: Outlet<S, ImuSample>,
    pose_out: Outlet<S, PoseFix>,
    truth_out: Option<Outlet<S, VehicleTruth>>,
    command_in: Inlet<S, ActuatorCommand>,
    control_in: Inlet<S, RunControl>,
    status: StatusReporter<S>,
    peers: PeerWatch,
    watchdog: CommandWatchdog,
    /// The newest command not newer than the current tick, and when it arrived.
    command: Option<(ActuatorCommand, u64)>,
    /// Commands for a tick after the one asked for (kept for later).
    early: Option<(ActuatorCommand, u64)>,
    pace: RecorderPace,
    outgoing_rejected: u64,
    log: RateLimit,
    /// Before the first command, its grace period runs from here.
    started_ns: u64,
}

impl<S: Service> DriverPorts<S> {
    /// Opens node `driver` of the instance and its ports. `publish_truth`: the
    /// driver also publishes `truth` (a simulator's ground truth, recorded by
    /// the launcher); a vehicle has none. `hover_thrust_n` (`m g`) is what the
    /// hover failsafe applies.
    pub fn open(
        ctx: &NodeContext,
        publish_truth: bool,
        hover_thrust_n: f64,
    ) -> Result<Self, NodeError> {
        let instance = ctx.instance();
        let node = services::create_node::<S>(&ctx.iceoryx, instance, ProcessKind::Driver)?;
        let imu_out = services::open_channel::<S, ImuSample>(&node, instance)?
            .outlet()?
            .with_faults(&ctx.faults);
        let pose_out = services::open_channel::<S, PoseFix>(&node, instance)?
            .outlet()?
            .with_faults(&ctx.faults);
        let truth_out = if publish_truth {
            Some(
                services::open_channel::<S, VehicleTruth>(&node, instance)?
                    .outlet()?
                    .with_faults(&ctx.faults),
            )
        } else {
            None
        };
        let command_in = services::open_channel::<S, ActuatorCommand>(&node, instance)?
            .inlet(PIPELINE_BUFFER)?;
        let control_in = services::open_channel::<S, RunControl>(&node, instance)?.inlet(8)?;
        let status = StatusReporter::new(
            services::open_channel::<S, Status>(&node, instance)?
                .outlet()?
                .with_faults(&ctx.faults),
            ProcessKind::Driver,
            ctx.clock,
            ctx.stack.status_period,
        );
        let lockstep = ctx.clock == crate::msg::ClockMode::Lockstep;
        let timeout = if lockstep {
            ctx.stack.lockstep_timeout
        } else {
            ctx.stack.command_timeout
        };
        let mut ports = Self {
            node,
            time: ctx.time,
            lockstep,
            wait_for_start: ctx.wait_for_start,
            imu_out,
            pose_out,
            truth_out,
            command_in,
            control_in,
            status,
            peers: PeerWatch::new(instance, Duration::from_millis(500)),
            watchdog: CommandWatchdog::new(timeout, ctx.stack.failsafe, hover_thrust_n),
            command: None,
            early: None,
            pace: RecorderPace::default(),
            outgoing_rejected: 0,
            log: RateLimit::new(1_000_000_000),
            started_ns: monotonic_ns(),
        };
        ports.status.publish_now()?;
        Ok(ports)
    }

    /// `m g` of a vehicle of `mass_kg` under standard gravity.
    pub fn hover_thrust_n(mass_kg: f64) -> f64 {
        mass_kg * STANDARD_GRAVITY
    }

    pub fn time(&self) -> TimeBase {
        self.time
    }

    pub fn node(&self) -> &Node<S> {
        &self.node
    }

    /// Outgoing messages refused by validation so far.
    pub fn outgoing_rejected(&self) -> u64 {
        self.outgoing_rejected
    }

    /// Waits for the launcher's `Start` when `se3 run` started the driver
    /// (false: stopped first), then sets mode `running`.
    pub fn wait_for_start(&mut self, shutdown: &AtomicBool) -> Result<bool, DriverError> {
        if self.wait_for_start {
            tracing::info!("waiting for the launcher's start");
            'wait: loop {
                if shutdown.load(Ordering::Relaxed) {
                    return Ok(false);
                }
                self.control_in.wait(Duration::from_millis(50))?;
                while let Some(c) = self.control_in.take()? {
                    if ControlCommand::try_from(c.command) == Ok(ControlCommand::Start) {
                        break 'wait;
                    }
                }
                self.housekeeping()?;
            }
        }
        self.started_ns = monotonic_ns();
        self.set_mode(Mode::Running)?;
        Ok(true)
    }

    /// Stamps `tick` and its sample time into the header (the outlet sets the
    /// rest) and validates the message as its receivers will.
    fn checked<M: Message>(&mut self, msg: &mut M, tick: u64) -> Result<u64, DriverError> {
        let sample_time_ns = self.time.time_ns(tick);
        let h = msg.header_mut();
        (h.tick, h.sample_time_ns) = (tick, sample_time_ns);
        msg.validate().map(|()| sample_time_ns).map_err(|reason| {
            self.outgoing_rejected += 1;
            if let Some(suppressed) = self.log.allow(monotonic_ns()) {
                tracing::warn!(
                    suppressed,
                    "{}: not publishing an invalid message: {reason}",
                    M::TOPIC.name()
                );
            }
            DriverError::Invalid {
                topic: M::TOPIC.name(),
                reason,
            }
        })
    }

    /// Validates and publishes the IMU sample of tick `tick` (sample time `tick · dt`).
    pub fn publish_imu(&mut self, tick: u64, mut imu: ImuSample) -> Result<Header, DriverError> {
        let t = self.checked(&mut imu, tick)?;
        (self.status.tick, self.status.sample_time_ns) = (tick, t);
        Ok(self.imu_out.publish(imu, tick, t)?)
    }

    /// Validates and publishes a position fix at tick `tick`
    /// (`measured_time_ns` is the fix's own, at or before this tick).
    pub fn publish_pose(&mut self, tick: u64, mut fix: PoseFix) -> Result<Header, DriverError> {
        let t = self.checked(&mut fix, tick)?;
        Ok(self.pose_out.publish(fix, tick, t)?)
    }

    /// Validates and publishes ground truth (only if opened with `publish_truth`).
    pub fn publish_truth(
        &mut self,
        tick: u64,
        mut truth: VehicleTruth,
    ) -> Result<Option<Header>, DriverError> {
        let t = self.checked(&mut truth, tick)?;
        match &mut self.truth_out {
            Some(out) => Ok(Some(out.publish(truth, tick, t)?)),
            None => Ok(None),
        }
    }

    /// Drains the command queue: keeps the newest command with `header.tick ≤ tick`.
    fn drain(&mut self, tick: u64) -> Result<(), DriverError> {
        let consider = |c: ActuatorCommand, rx: u64, slot: &mut Option<(ActuatorCommand, u64)>| {
            if slot.is_none_or(|(old, _)| c.header.tick >= old.header.tick) {
                *slot = Some((c, rx));
            }
        };
        if let Some((c, rx)) = self.early
            && c.header.tick <= tick
        {
            self.early = None;
            consider(c, rx, &mut self.command);
        }
        while let Some(c) = self.command_in.take()? {
            let rx = self.command_in.last_receive_ns();
            if c.header.tick <= tick {
                consider(c, rx, &mut self.command);
            } else {
                consider(c, rx, &mut self.early);
            }
        }
        Ok(())
    }

    /// Non-blocking: the newest valid command for a tick `≤ tick` received so far.
    pub fn poll_command(&mut self, tick: u64) -> Result<Option<ActuatorCommand>, DriverError> {
        self.drain(tick)?;
        Ok(self.command.map(|(c, _)| c))
    }

    /// Lockstep: waits up to `timeout` for the command of exactly `tick`;
    /// returns the newest command `≤ tick` (which is older if it timed out).
    pub fn wait_command(
        &mut self,
        tick: u64,
        timeout: Duration,
        shutdown: &AtomicBool,
    ) -> Result<Option<ActuatorCommand>, DriverError> {
        let start = monotonic_ns();
        let timeout_ns = u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX);
        loop {
            self.drain(tick)?;
            if self.command.is_some_and(|(c, _)| c.header.tick == tick)
                || shutdown.load(Ordering::Relaxed)
            {
                break;
            }
            let waited = monotonic_ns().saturating_sub(start);
            if waited >= timeout_ns {
                break;
            }
            let left = Duration::from_nanos((timeout_ns - waited).min(20_000_000));
            self.command_in.wait(left)?;
        }
        Ok(self.command.map(|(c, _)| c))
    }

    /// The wrench to apply now: the newest command's, or the failsafe's once
    /// commands are older than `stack.command_timeout_ms` (realtime) or
    /// `stack.lockstep_timeout_ms` (lockstep). Logs and reports the transitions
    /// (status mode `failsafe`, `failsafe_entries`).
    pub fn wrench_to_apply(&mut self) -> Result<Applied, DriverError> {
        let now = monotonic_ns();
        let (cmd, age) = match &self.command {
            Some((c, rx)) => (Some(c), now.saturating_sub(*rx)),
            // The first command has the timeout's grace from the start.
            None => (None, now.saturating_sub(self.started_ns)),
        };
        let applied = self.watchdog.check(cmd, age);
        match applied.transition {
            Some(true) => {
                tracing::warn!(
                    tick = self.status.tick,
                    "no fresh command: entering the driver failsafe (thrust {:.3} N, zero torque)",
                    applied.wrench.f
                );
                self.status.status.failsafe_entries = self.watchdog.entries;
                self.set_mode(Mode::Failsafe)?;
            }
            Some(false) => {
                tracing::info!(
                    tick = self.status.tick,
                    "commands resumed: leaving the failsafe"
                );
                self.set_mode(Mode::Running)?;
            }
            None => {}
        }
        Ok(applied)
    }

    /// Lockstep under a launcher: waits until the recorder is within
    /// [`crate::msg::RECORDER_WINDOW_TICKS`] of `tick`, so the recording loses nothing.
    pub fn pace(&mut self, tick: u64, shutdown: &AtomicBool) -> Result<(), DriverError> {
        if self.lockstep && self.wait_for_start {
            self.pace.wait(&self.control_in, tick, shutdown)?;
        }
        Ok(())
    }

    /// The status heartbeat (rate-limited: call it every tick) and the peer watch.
    pub fn housekeeping(&mut self) -> Result<(), DriverError> {
        if self.command_in.clear_events()? {
            tracing::warn!("the command publisher (se3-controller) died");
        }
        let c = self.command_in.counters();
        let s = &mut self.status.status;
        (s.received, s.rejected, s.lost) = (c.received, c.rejected, c.lost);
        s.published = self.imu_out.published();
        let now = monotonic_ns();
        self.status.maybe_publish(now)?;
        self.peers
            .poll(&self.node, now, |e| tracing::warn!("peer lost: {e}"));
        Ok(())
    }

    pub fn mode(&self) -> Mode {
        self.status.mode()
    }

    /// Sets and publishes the status mode (`finished` after the run's duration,
    /// `failsafe` for a failsafe of the driver's own, ...).
    pub fn set_mode(&mut self, mode: Mode) -> Result<(), DriverError> {
        Ok(self.status.set_mode(mode)?)
    }

    /// Counters of the status heartbeat the driver owns (e.g. `late`, `deadline_misses`).
    pub fn status_mut(&mut self) -> &mut Status {
        &mut self.status.status
    }

    /// The last status (`stopped`), then the summary line.
    pub fn stop(&mut self) -> Result<(), DriverError> {
        self.housekeeping()?;
        self.status.publish_stopped()?;
        let s = self.status.status;
        tracing::info!(
            imu = s.published,
            received = s.received,
            rejected = s.rejected,
            lost = s.lost,
            outgoing_rejected = self.outgoing_rejected,
            failsafe_entries = s.failsafe_entries,
            "driver stopped"
        );
        Ok(())
    }
}

/// The topics a driver publishes (for checkers and docs).
pub const DRIVER_TOPICS: [Topic; 2] = [Topic::Imu, Topic::Pose];

#[cfg(test)]
mod tests {
    use super::*;

    fn clock() -> DeviceClock {
        DeviceClock::new(TimeBase::from_rate_hz(500.0))
    }

    #[test]
    fn the_first_device_sample_is_tick_zero_and_later_ones_round_to_the_nearest_tick() {
        let mut c = clock();
        let t0 = 1_700_000_000_123_000_000u64;
        assert_eq!(c.map(t0), Ok((0, 0)));
        // 2.3 ms later: tick 1 (rounded), sample time of tick 1 exactly.
        assert_eq!(c.map(t0 + 2_300_000), Ok((1, 2_000_000)));
        assert_eq!(c.map(t0 + 5_100_000), Ok((3, 6_000_000)));
        assert_eq!(c.run_time_ns(t0 + 1_000_000), Some(1_000_000));
        assert_eq!(c.run_time_ns(t0 - 1), None);
    }

    #[test]
    fn device_time_that_runs_backwards_repeats_a_tick_or_leaps_is_refused() {
        let mut c = clock();
        let t0 = 10_000_000_000u64;
        c.map(t0).expect("first");
        c.map(t0 + 2_000_000).expect("second");
        assert_eq!(
            c.map(t0 + 1_000_000),
            Err(ClockFault::Backwards { by_ns: 1_000_000 })
        );
        assert_eq!(c.map(t0 + 2_500_000), Err(ClockFault::SameTick { tick: 1 }));
        assert!(matches!(
            c.map(t0 + 2_000_000 * 500),
            Err(ClockFault::Leap { last: 1, .. })
        ));
        // A refused sample does not move the clock: the next regular one maps.
        assert_eq!(c.map(t0 + 4_000_000), Ok((2, 4_000_000)));
        c.reset();
        assert_eq!(c.map(5), Ok((0, 0)));
    }

    fn command(thrust: f64) -> ActuatorCommand {
        ActuatorCommand {
            thrust_n: thrust,
            ..Default::default()
        }
    }

    #[test]
    fn the_watchdog_applies_fresh_commands_and_the_failsafe_after_the_timeout() {
        let mut w = CommandWatchdog::new(Duration::from_millis(20), FailsafeMode::Hover, 4.5);
        // No command yet: the failsafe wrench, not yet counted as a failsafe
        // within the grace period; counted after it.
        let a = w.check(None, 5_000_000);
        assert!(!a.failsafe && a.wrench.f == 4.5 && a.transition.is_none());
        let a = w.check(None, 25_000_000);
        assert!(a.failsafe && a.wrench.f == 4.5 && a.transition == Some(true));
        let c = command(3.0);
        let a = w.check(Some(&c), 1_000_000);
        assert_eq!(
            (a.failsafe, a.wrench.f, a.transition),
            (false, 3.0, Some(false))
        );
        let a = w.check(Some(&c), 19_000_000);
        assert_eq!((a.failsafe, a.transition), (false, None));
        let a = w.check(Some(&c), 21_000_000);
        assert_eq!(
            (a.failsafe, a.wrench.f, a.transition),
            (true, 4.5, Some(true))
        );
        assert_eq!(w.entries, 2);
        let mut off = CommandWatchdog::new(Duration::from_millis(20), FailsafeMode::MotorsOff, 4.5);
        assert_eq!(off.check(None, u64::MAX).wrench.f, 0.0);
    }
}
