//! The `se3-mavlink` process: the driver kit's ports on the stack side, a
//! MAVLink link on the other, [`LinkCore`] in between. The only module of the
//! driver that does I/O.
//!
//! 1. Opens [`DriverPorts`] (`imu`, `pose`, `truth` if `publish_truth`,
//!    `command`, `status`) and waits for the launcher's start; restarted by
//!    the launcher (`--resume`), it does not wait and takes the dead
//!    driver's tick grid from `--epoch-file` instead (see `resume`).
//! 2. Connects the transport, retrying every 0.5 s with a log line
//!    ("waiting for the simulator at tcpout:127.0.0.1:4560") until connected
//!    or stopped; then sends HEARTBEAT (1 Hz from then on) and asks for
//!    HIL_STATE_QUATERNION every control period, as PX4 does.
//! 3. Per `HIL_SENSOR`: publishes pose, truth and imu of its tick, waits for
//!    command `k` (`mavlink.command_timeout_ms`), applies the driver's
//!    failsafe if it is stale, mixes it and answers with exactly one
//!    `HIL_ACTUATOR_CONTROLS` (also for an unusable sensor message, with the
//!    last command or the failsafe).
//! 4. Started by the launcher, it stops publishing after `run.duration_s`
//!    (mode `finished`) but keeps answering, then exits when stopped.
//!
//! Bad link input (a NaN, time going backwards, an undecodable frame, a CRC
//! error seen as a sequence gap) is logged at most once a second, counted
//! (sensor, state and GPS messages refused go into the status's `rejected`)
//! and skipped. A simulator that resumes after a stall gets a new tick epoch
//! (logged, its missing ticks in the status's `skipped_deadlines`, written to
//! the epoch file); a stream the driver needs that stays silent while
//! `HIL_SENSOR` goes on (`HIL_STATE_QUATERNION`, `HIL_GPS` with `pose_source =
//! "gps"`) is a warning naming it and a `deadline_misses` in the status. A dropped link is reconnected; the step the simulator resends
//! is answered without publishing it again, and ticks continue on the same
//! grid (after the last one, if the simulator's clock restarted).
//!
//! With `--epoch-file` the tick grid goes to that file (once, before the
//! first tick is published, and again if it changes), so that a driver
//! started with `--resume` maps the simulator's time to the same ticks.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;
use mavlink::dialects::common::{COMMAND_LONG_DATA, MavCmd, MavMessage};
use se3_core::msg::{ClockMode, Mode, command_flags};
use se3_core::time::monotonic_ns;
use se3_node::context::{NodeContext, NodeError};
use se3_node::driver::{DriverArgs, DriverPorts, EpochFile};
use se3_node::ports::RateLimit;

use crate::config::{MavlinkConfig, MavlinkParams};
use crate::link::{self, LinkCore, SensorError, Silence};
use crate::motor::{CHANNELS, MotorModel};
use crate::transport::{Link, Received};

/// Validated `[mavlink]` of the resolved scenario.
pub fn mavlink_params(ctx: &NodeContext) -> Result<MavlinkParams, NodeError> {
    let cfg: MavlinkConfig = ctx.config.section("mavlink")?;
    cfg.validate().map_err(|e| NodeError::Config(e.to_string()))
}

/// `m g` of `[vehicle]` (what the hover failsafe applies).
fn hover_thrust(ctx: &NodeContext) -> Result<f64, NodeError> {
    let v: se3_plant::VehicleConfig = ctx.config.section("vehicle")?;
    let v = v.validate().map_err(|e| NodeError::Config(e.to_string()))?;
    Ok(v.mass() * v.gravity())
}

struct Driver<S: Service> {
    ports: DriverPorts<S>,
    core: LinkCore,
    motors: MotorModel,
    params: MavlinkParams,
    lockstep: bool,
    command_wait: Duration,
    last_tick: u64,
    stop_at_end: bool,
    finished: bool,
    /// The last answer sent, held for messages after the end.
    controls: [f32; CHANNELS],
    armed: bool,
    /// The newest command carried `DISARMED` (the commander's intent).
    disarmed_by_command: bool,
    heartbeat_due_ns: u64,
    bad_input: RateLimit,
    link_errors: u64,
    /// Where the tick grid is kept for a restarted driver (`--epoch-file`).
    epoch_file: Option<EpochFile>,
}

/// Restarted by the launcher: the dead driver's tick grid (`--epoch-file`),
/// if it had mapped a sample; without one the run starts at tick 0.
fn resume(core: &mut LinkCore, file: &mut EpochFile, args: &DriverArgs) -> Result<(), NodeError> {
    let failed =
        |e: se3_node::driver::EpochError| NodeError::Runtime(format!("cannot resume the run: {e}"));
    match file.load().map_err(failed)? {
        Some(epoch) => {
            core.resume(epoch, args.recorded_tick).map_err(failed)?;
            tracing::info!(
                epoch_device_ns = epoch.device_ns,
                epoch_tick = epoch.tick,
                recorded_tick = args.recorded_tick,
                "resuming on the dead driver's tick grid ({})",
                file.path().display()
            );
        }
        None => tracing::warn!(
            "no saved tick epoch in {} (the dead driver had not mapped a sensor message): starting at tick 0",
            file.path().display()
        ),
    }
    Ok(())
}

/// Runs the driver until `shutdown` is set (`args`: its own command line).
pub fn run<S: Service>(
    ctx: &NodeContext,
    args: &DriverArgs,
    shutdown: &AtomicBool,
) -> Result<(), NodeError> {
    let params = mavlink_params(ctx)?;
    let hover = hover_thrust(ctx)?;
    let lockstep = ctx.clock == ClockMode::Lockstep;
    let command_wait = params.command_timeout.unwrap_or(if lockstep {
        ctx.stack.lockstep_timeout
    } else {
        ctx.stack.command_timeout
    });
    let ports = DriverPorts::<S>::open(ctx, params.publish_truth, hover)?;
    tracing::info!(
        instance = ctx.instance(),
        transport = %params.transport,
        pose_source = ?params.pose_source,
        clock = %ctx.clock,
        ticks = ctx.last_tick(),
        "se3-mavlink ready: HIL_SENSOR -> imu/pose, command -> HIL_ACTUATOR_CONTROLS"
    );
    let mut d = Driver {
        ports,
        core: LinkCore::new(&params, ctx.time),
        motors: MotorModel::new(&params),
        params,
        lockstep,
        command_wait,
        last_tick: ctx.last_tick(),
        stop_at_end: ctx.wait_for_start,
        finished: false,
        controls: [0.0; CHANNELS],
        armed: false,
        disarmed_by_command: false,
        heartbeat_due_ns: 0,
        bad_input: RateLimit::new(1_000_000_000),
        link_errors: 0,
        epoch_file: args.epoch_file.as_ref().map(EpochFile::new),
    };
    if args.resume
        && let Some(file) = &mut d.epoch_file
    {
        resume(&mut d.core, file, args)?;
    }
    if !d.ports.start(args, shutdown)? {
        d.ports.stop()?;
        return Ok(());
    }
    let result = d.run_link(ctx, shutdown);
    let c = d.core.counters;
    tracing::info!(
        sensors = c.sensors,
        bad_sensors = c.bad_sensors,
        clock_faults = c.clock_faults,
        bad_states = c.bad_states,
        bad_gps = c.bad_gps,
        saturated = c.saturated,
        resent = c.resent,
        reanchors = c.reanchors,
        missing_ticks = c.missing_ticks,
        state_silences = c.state_silences,
        sensors_without_state = c.sensors_without_state,
        gps_silences = c.gps_silences,
        link_errors = d.link_errors,
        "se3-mavlink link summary"
    );
    d.ports.stop()?;
    result
}

impl<S: Service> Driver<S> {
    /// Connects (retrying) until connected; `None` if stopped first.
    fn connect(&mut self, shutdown: &AtomicBool) -> Result<Option<Link>, NodeError> {
        let mut next_log = 0u64;
        while !shutdown.load(Ordering::Relaxed) {
            match Link::open(
                &self.params.transport,
                self.params.system_id,
                self.params.component_id,
            ) {
                Ok(link) => {
                    tracing::info!(transport = %self.params.transport, "connected to the simulator");
                    return Ok(Some(link));
                }
                Err(e) => {
                    let now = monotonic_ns();
                    if now >= next_log {
                        tracing::info!(
                            "waiting for the simulator at {} ({e})",
                            self.params.transport
                        );
                        next_log = now + 5_000_000_000;
                    }
                }
            }
            // Sleep 0.5 s in small steps, keeping the heartbeat going.
            for _ in 0..10 {
                if shutdown.load(Ordering::Relaxed) {
                    break;
                }
                self.ports.housekeeping()?;
                std::thread::sleep(Duration::from_millis(50));
            }
        }
        Ok(None)
    }

    fn send(&mut self, link: &Link, msg: &MavMessage) {
        if let Err(e) = link.send(msg) {
            self.link_errors += 1;
            if let Some(suppressed) = self.bad_input.allow(monotonic_ns()) {
                tracing::warn!(suppressed, "cannot send to the simulator: {e}");
            }
        }
    }

    fn greet(&mut self, link: &Link, ctx: &NodeContext) {
        self.send(link, &MavMessage::HEARTBEAT(link::heartbeat(self.armed)));
        // Ask for the ground truth every control period (PX4 asks for 200 Hz).
        let interval_us = (ctx.time.dt_s * 1e6) as f32;
        self.send(
            link,
            &MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: 115.0, // HIL_STATE_QUATERNION
                param2: interval_us,
                command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                ..Default::default()
            }),
        );
        self.heartbeat_due_ns = monotonic_ns() + (self.params.heartbeat_period_s * 1e9) as u64;
    }

    fn run_link(&mut self, ctx: &NodeContext, shutdown: &AtomicBool) -> Result<(), NodeError> {
        let Some(mut link) = self.connect(shutdown)? else {
            return Ok(());
        };
        self.greet(&link, ctx);
        let mut idle_after_loss = false;
        while !shutdown.load(Ordering::Relaxed) {
            let now = monotonic_ns();
            if now >= self.heartbeat_due_ns && !idle_after_loss {
                self.send(&link, &MavMessage::HEARTBEAT(link::heartbeat(self.armed)));
                self.heartbeat_due_ns = now + (self.params.heartbeat_period_s * 1e9) as u64;
            }
            if idle_after_loss {
                self.ports.housekeeping()?;
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
            match link.recv() {
                Err(e) => {
                    self.link_errors += 1;
                    if self.finished {
                        tracing::info!("the simulator closed the link after the run ({e})");
                        idle_after_loss = true;
                        continue;
                    }
                    tracing::warn!(tick = ?self.core.last_tick(), "link lost: {e}; reconnecting");
                    self.ports.set_mode(Mode::PeerLost)?;
                    let Some(l) = self.connect(shutdown)? else {
                        break;
                    };
                    link = l;
                    self.core.restart();
                    self.ports.set_mode(Mode::Running)?;
                    self.greet(&link, ctx);
                }
                Ok(Received::Nothing) => self.ports.housekeeping()?,
                Ok(Received::Message(_, m)) => match m {
                    MavMessage::HIL_SENSOR(s) => self.on_sensor(&link, &s, shutdown)?,
                    MavMessage::HIL_STATE_QUATERNION(s) => {
                        if let Err(e) = self.core.on_state(&s) {
                            self.ports.device_input_rejected();
                            self.bad(&format!("skipping HIL_STATE_QUATERNION: {e}"));
                        }
                    }
                    MavMessage::HIL_GPS(g) => {
                        if let Err(e) = self.core.on_gps(&g) {
                            self.ports.device_input_rejected();
                            self.bad(&format!("skipping HIL_GPS: {e}"));
                        }
                    }
                    _ => {}
                },
            }
        }
        if link.lost_frames() + link.parse_errors() > 0 {
            tracing::warn!(
                lost_frames = link.lost_frames(),
                parse_errors = link.parse_errors(),
                duplicate_frames = link.duplicate_frames(),
                reordered_frames = link.reordered_frames(),
                "frames lost on the link (gaps in the simulator's sequence: bad CRC or loss)"
            );
        } else if link.duplicate_frames() + link.reordered_frames() > 0 {
            tracing::info!(
                duplicate_frames = link.duplicate_frames(),
                reordered_frames = link.reordered_frames(),
                "frames repeated or out of order on the link (none lost)"
            );
        }
        Ok(())
    }

    /// Saves the tick grid before its first tick goes out (and after it
    /// changed). A failure is logged once: the run goes on, a restart would not resume.
    fn keep_epoch(&mut self) {
        let epoch = self.core.epoch();
        if let Some(file) = &mut self.epoch_file
            && let Err(e) = file.keep(epoch)
        {
            tracing::error!("{e}: a restarted driver could not resume this run");
            self.epoch_file = None;
        }
    }

    /// Reports a stream that went missing (a warning, a deadline miss in the
    /// status) or came back.
    fn watch_streams(&mut self) {
        match self.core.take_silence() {
            Some(change @ Silence::Missing { .. }) => {
                tracing::warn!(tick = ?self.core.last_tick(), "{change}");
                self.ports.status_mut().deadline_misses += 1;
            }
            Some(change @ Silence::Back { .. }) => {
                tracing::info!(tick = ?self.core.last_tick(), "{change}");
            }
            None => {}
        }
    }

    fn bad(&mut self, what: &str) {
        if let Some(suppressed) = self.bad_input.allow(monotonic_ns()) {
            tracing::warn!(suppressed, "{what}");
        }
    }

    /// One simulator step: publish, wait for the command, answer exactly once.
    fn on_sensor(
        &mut self,
        link: &Link,
        s: &mavlink::dialects::common::HIL_SENSOR_DATA,
        shutdown: &AtomicBool,
    ) -> Result<(), NodeError> {
        if self.finished {
            let m = link::actuator_controls(s.time_usec, &self.controls, self.armed, self.lockstep);
            self.send(link, &MavMessage::HIL_ACTUATOR_CONTROLS(m));
            return Ok(self.ports.housekeeping()?);
        }
        let step = self.core.on_sensor(s);
        self.watch_streams();
        let (tick, published) = match step {
            Ok(step) => {
                if let Some(r) = &step.reanchor {
                    self.ports.reanchored(r);
                }
                self.keep_epoch();
                if step.saturated {
                    self.bad("HIL_SENSOR beyond the contract's IMU range (±35 rad/s, ±160 m/s²): clamped");
                }
                self.ports.pace(step.tick, shutdown)?;
                // Ordering rule: the fix before the IMU sample of its tick.
                if let Some(fix) = step.pose
                    && let Err(e) = self.ports.publish_pose(step.tick, fix)
                {
                    self.bad(&e.to_string());
                }
                if let Some(t) = step.truth
                    && let Err(e) = self.ports.publish_truth(step.tick, t)
                {
                    self.bad(&e.to_string());
                }
                let published = match self.ports.publish_imu(step.tick, step.imu) {
                    Ok(_) => true,
                    Err(e) => {
                        self.bad(&e.to_string());
                        false
                    }
                };
                (Some(step.tick), published)
            }
            Err(SensorError::Resent { tick }) => {
                tracing::info!(
                    tick,
                    "the simulator resent its pending step: answering with the command of tick {tick}"
                );
                (None, false)
            }
            Err(e) => {
                self.ports.device_input_rejected();
                self.bad(&format!("skipping {e}; answering with the last command"));
                (None, false)
            }
        };
        let k = tick.or(self.core.last_tick()).unwrap_or(0);
        let command = if published {
            self.ports.wait_command(k, self.command_wait, shutdown)?
        } else {
            self.ports.poll_command(k)?
        };
        let applied = self.ports.wrench_to_apply()?;
        let (controls, allocation) = self.motors.controls(&applied.wrench);
        // The commander's disarm (flag DISARMED on the newest command) and motors off (the
        // failsafe's zero wrench) disarm, as PX4 would.
        if let Some(c) = &command {
            self.disarmed_by_command = c.has_flag(command_flags::DISARMED);
        }
        let motors_off = applied.failsafe && applied.wrench.f <= 0.0;
        self.armed = !(self.disarmed_by_command || motors_off);
        self.controls = controls;
        let (seq, cmd_tick) = match command {
            Some(c) if !applied.failsafe => (c.header.seq, c.header.tick),
            _ => (u64::MAX, u64::MAX),
        };
        self.core.set_applied(allocation, seq, cmd_tick);
        let m = link::actuator_controls(s.time_usec, &controls, self.armed, self.lockstep);
        self.send(link, &MavMessage::HIL_ACTUATOR_CONTROLS(m));
        if self.stop_at_end && tick.is_some_and(|t| t >= self.last_tick) {
            self.finished = true;
            self.ports.set_mode(Mode::Finished)?;
            tracing::info!(
                ticks = k,
                "duration reached: finished (still answering the simulator)"
            );
        }
        Ok(self.ports.housekeeping()?)
    }
}
