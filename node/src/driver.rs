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
//!   (first sample = tick 0), refusing time that runs backwards or leaps ahead;
//!   a stream that goes on consistently after a leap (a stalled device that
//!   resumes) is re-anchored on a new epoch, the gap counted as missing ticks
//!   ([`Reanchor`]).
//!   Its [`TickEpoch`] (the device time of one tick) is what a restarted
//!   driver needs to map the device's time to the same ticks again
//!   ([`DeviceClock::resume`]); [`EpochFile`] keeps it on disk.
//! - [`CommandWatchdog`]: the driver's own failsafe when commands stop
//!   (`stack.command_timeout_ms`, then the wrench of `stack.failsafe`).
//! - [`DriverArgs`]: the driver's own command line (`--wait-for-start`, and
//!   for a restart by `se3 run`: `--epoch-file`, `--resume`, `--recorded-tick`).
//!
//! A driver binary calls `crate::process::main(ProcessKind::Driver, args,
//! driver.launched(), node_loop)`, so it takes the command line every node
//! takes and `se3 run --plant <path>` can start it.
//!
//! Resuming a run (a driver restarted by the launcher's supervisor): the new
//! process does not wait for `Start` ([`DriverPorts::start`]), maps the
//! device's time with the dead process's epoch, skips the truth of ticks the
//! launcher has already recorded and does not wait for the recorder's pace
//! within a window of them. What it publishes again (the pending tick's IMU
//! sample and fix) the receivers drop as late or duplicate and count.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;
use se3_core::msg::{
    ActuatorCommand, ControlCommand, Header, ImuSample, Invalid, Message, Mode, PoseFix,
    ProcessKind, RECORDER_WINDOW_TICKS, RunControl, Status, VehicleTruth, command_flags,
};
use se3_core::time::{TimeBase, monotonic_ns};
use se3_core::topics::{PIPELINE_BUFFER, Topic};
use se3_core::{STANDARD_GRAVITY, Wrench};

use crate::config::FailsafeMode;
use crate::context::{NodeContext, NodeError};
use crate::error::ContractError;
use crate::ports::{Inlet, Outlet, RateLimit, RecorderPace};
use crate::scaffold::Scaffold;
use crate::tick::MAX_TICK_JUMP;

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
        "device time leapt {ticks} ticks ahead of tick {last} (more than {MAX_TICK_JUMP}); \
         {REANCHOR_CONFIRM} consecutive samples that go on from it re-anchor the clock"
    )]
    Leap { last: u64, ticks: u64 },
}

/// How many consecutive refused samples (backwards or leapt), each at least
/// one tick and at most [`MAX_TICK_JUMP`] ticks after the one before, confirm
/// a new epoch ([`DeviceClock::map`]). The last of them is the first sample
/// published on the new epoch; the others are lost with the gap. At 500 Hz:
/// 8 ms.
pub const REANCHOR_CONFIRM: u32 = 5;

/// The longest forward gap of device time that a re-anchor counts as a stall
/// (its ticks missing). A longer one is taken as the device's clock jumping
/// (e.g. from time since boot to UNIX time), as is a clock that went back:
/// the ticks then continue right after the last one.
pub const MAX_STALL_NS: u64 = 60_000_000_000;

/// A new epoch of a [`DeviceClock`]: the device's time stamps stopped fitting
/// the old grid (a stall longer than [`MAX_TICK_JUMP`] ticks, a clock that
/// jumped) and [`REANCHOR_CONFIRM`] consecutive samples went on consistently.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Reanchor {
    /// The last tick mapped on the old epoch.
    pub last_tick: u64,
    /// The tick of the sample that confirmed the new epoch (the first one
    /// mapped on it).
    pub tick: u64,
    /// Ticks between the two that no sample was mapped to: the gap and the
    /// confirming samples before the last one (`tick − last_tick − 1`).
    pub missing_ticks: u64,
    /// Device time from the last sample on the old epoch to the first sample
    /// of the new one, ns; `None` if the device's clock went back or jumped
    /// further than [`MAX_STALL_NS`] (then the gap is not known, and the new
    /// ticks follow right after the old ones).
    pub stall_ns: Option<u64>,
    /// The new grid.
    pub epoch: TickEpoch,
}

impl std::fmt::Display for Reanchor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.stall_ns {
            Some(ns) => write!(
                f,
                "device time resumed {:.1} ms after tick {}: re-anchored at tick {}, {} ticks missing",
                ns as f64 * 1e-6,
                self.last_tick,
                self.tick,
                self.missing_ticks
            ),
            None => write!(
                f,
                "device clock jumped after tick {}: re-anchored at tick {}, {} ticks missing",
                self.last_tick, self.tick, self.missing_ticks
            ),
        }
    }
}

/// Samples refused by a [`DeviceClock`] that go on from each other: a new
/// epoch in the making.
#[derive(Clone, Copy, Debug)]
struct Candidate {
    /// Device time of the first of them.
    first_ns: u64,
    /// Device time and tick (counted from the first, 0) of the newest.
    last_ns: u64,
    last_k: u64,
    count: u32,
}

/// Where a device clock's tick grid lies: the device time stamp of one tick
/// and the period the ticks are counted in. A restarted driver that starts
/// its [`DeviceClock`] from the dead one's epoch maps the device's time to the
/// same ticks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TickEpoch {
    /// The device's time stamp of `tick`, ns.
    pub device_ns: u64,
    pub tick: u64,
    /// The control period, ns (`1 / run.control_rate_hz`).
    pub dt_ns: u64,
}

/// A tick epoch that cannot be saved, read or used.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum EpochError {
    #[error("tick epoch file {path}: {message}")]
    Io { path: String, message: String },
    #[error("tick epoch file {path}: {message}")]
    Parse { path: String, message: String },
    #[error(
        "the saved tick epoch counts ticks of {saved_ns} ns, this run of {dt_ns} ns (an epoch of another run?)"
    )]
    Period { saved_ns: u64, dt_ns: u64 },
}

/// The device's clock in the run's time base: the first sample mapped is tick
/// 0 (or the tick given to [`DeviceClock::restart_at`], or the saved epoch's
/// grid after [`DeviceClock::resume`]). A stream that stops fitting the grid
/// and goes on consistently is re-anchored ([`DeviceClock::map`], [`Reanchor`]).
#[derive(Clone, Copy, Debug)]
pub struct DeviceClock {
    time: TimeBase,
    /// `(device_ns, tick)` of the anchor of the grid.
    anchor: Option<(u64, u64)>,
    /// The tick the next first sample gets.
    first_tick: u64,
    /// `(tick, device_ns)` of the last sample mapped.
    last: Option<(u64, u64)>,
    /// Refused samples that may become the next epoch.
    candidate: Option<Candidate>,
    /// The newest re-anchor, until [`DeviceClock::take_reanchor`].
    reanchored: Option<Reanchor>,
    reanchors: u64,
    missing_ticks: u64,
}

impl DeviceClock {
    pub fn new(time: TimeBase) -> Self {
        Self {
            time,
            anchor: None,
            first_tick: 0,
            last: None,
            candidate: None,
            reanchored: None,
            reanchors: 0,
            missing_ticks: 0,
        }
    }

    /// A clock on a saved grid: device time `epoch.device_ns` is tick
    /// `epoch.tick` (a driver restarted mid-run continues the dead one's
    /// ticks). Refused if the epoch counts ticks of another period.
    pub fn resume(time: TimeBase, epoch: TickEpoch) -> Result<Self, EpochError> {
        if epoch.dt_ns != time.dt_ns {
            return Err(EpochError::Period {
                saved_ns: epoch.dt_ns,
                dt_ns: time.dt_ns,
            });
        }
        Ok(Self {
            anchor: Some((epoch.device_ns, epoch.tick)),
            first_tick: epoch.tick,
            ..Self::new(time)
        })
    }

    /// The grid in use (`None` before the first sample).
    pub fn epoch(&self) -> Option<TickEpoch> {
        self.anchor.map(|(device_ns, tick)| TickEpoch {
            device_ns,
            tick,
            dt_ns: self.time.dt_ns,
        })
    }

    /// `(tick, device_ns)` of the last sample mapped.
    pub fn last(&self) -> Option<(u64, u64)> {
        self.last
    }

    /// Forgets the epoch (the next sample is tick 0 again), e.g. after the device rebooted.
    pub fn reset(&mut self) {
        self.restart_at(0);
    }

    /// Forgets the epoch; the next sample is tick `tick` (after the device
    /// restarted its clock within a run: pass the last published tick + 1).
    pub fn restart_at(&mut self, tick: u64) {
        self.anchor = None;
        self.first_tick = tick;
        self.last = None;
        self.candidate = None;
    }

    /// The re-anchor the last [`Self::map`] made, once (`None` if it made none
    /// since the last call).
    pub fn take_reanchor(&mut self) -> Option<Reanchor> {
        self.reanchored.take()
    }

    /// Re-anchors so far.
    pub fn reanchors(&self) -> u64 {
        self.reanchors
    }

    /// Ticks skipped by re-anchors so far (the sum of their `missing_ticks`).
    pub fn missing_ticks(&self) -> u64 {
        self.missing_ticks
    }

    /// Whole ticks in `ns`, rounded to the nearest.
    fn ticks(&self, ns: u64) -> u64 {
        let dt = self.time.dt_ns;
        ns.saturating_add(dt / 2) / dt
    }

    /// The tick of a sample the device stamped `device_ns`, and the sample time
    /// of that tick in the run's time base: `k = k₀ + round((t − t₀) / dt)`.
    /// Ticks must increase by at least one and at most [`MAX_TICK_JUMP`] per
    /// sample; a sample that breaks this is refused without moving the clock.
    ///
    /// Re-anchoring: when [`REANCHOR_CONFIRM`] consecutive samples are refused
    /// as `Backwards` or `Leap` and each is at least one tick and at most
    /// [`MAX_TICK_JUMP`] ticks after the one before (the device stalled and
    /// resumed, or its clock jumped), the last of them is accepted on a new
    /// epoch anchored at the first: after a forward gap of at most
    /// [`MAX_STALL_NS`] at the tick the old grid gives it (the gap counts as
    /// missing ticks), otherwise right after the last tick. Once a sample
    /// fits the old grid again the candidates are forgotten, so an isolated
    /// bogus stamp never moves the epoch. [`Self::take_reanchor`] reports it.
    pub fn map(&mut self, device_ns: u64) -> Result<(u64, u64), ClockFault> {
        let fault = match self.check(device_ns) {
            Ok(tick) => {
                self.candidate = None;
                self.last = Some((tick, device_ns));
                return Ok((tick, self.time.time_ns(tick)));
            }
            Err(f) => f,
        };
        let Some((last_tick, last_ns)) = self.last else {
            // Nothing mapped on this epoch yet (a resumed clock): no stream to go on from.
            return Err(fault);
        };
        if matches!(fault, ClockFault::SameTick { .. }) {
            return Err(fault);
        }
        let next = match self.candidate {
            Some(c)
                if device_ns > c.last_ns
                    && (1..=MAX_TICK_JUMP)
                        .contains(&self.ticks(device_ns - c.first_ns).saturating_sub(c.last_k)) =>
            {
                Candidate {
                    last_ns: device_ns,
                    last_k: self.ticks(device_ns - c.first_ns),
                    count: c.count + 1,
                    ..c
                }
            }
            _ => Candidate {
                first_ns: device_ns,
                last_ns: device_ns,
                last_k: 0,
                count: 1,
            },
        };
        if next.count < REANCHOR_CONFIRM {
            self.candidate = Some(next);
            return Err(fault);
        }
        // A new epoch, anchored at the first of the confirming samples.
        let stall_ns = next
            .first_ns
            .checked_sub(last_ns)
            .filter(|&gap| gap <= MAX_STALL_NS);
        let base = match stall_ns {
            Some(gap) => last_tick.saturating_add(self.ticks(gap).max(1)),
            None => last_tick.saturating_add(1),
        };
        let tick = base.saturating_add(next.last_k);
        let epoch = TickEpoch {
            device_ns: next.first_ns,
            tick: base,
            dt_ns: self.time.dt_ns,
        };
        let missing_ticks = tick - last_tick - 1;
        self.anchor = Some((epoch.device_ns, epoch.tick));
        self.candidate = None;
        self.last = Some((tick, device_ns));
        self.reanchors += 1;
        self.missing_ticks = self.missing_ticks.saturating_add(missing_ticks);
        self.reanchored = Some(Reanchor {
            last_tick,
            tick,
            missing_ticks,
            stall_ns,
            epoch,
        });
        Ok((tick, self.time.time_ns(tick)))
    }

    /// The tick of `device_ns` on the current grid, if it follows the last sample.
    fn check(&mut self, device_ns: u64) -> Result<u64, ClockFault> {
        let (anchor_ns, anchor_tick) = *self.anchor.get_or_insert((device_ns, self.first_tick));
        let Some(since) = device_ns.checked_sub(anchor_ns) else {
            return Err(ClockFault::Backwards {
                by_ns: anchor_ns - device_ns,
            });
        };
        let tick = anchor_tick.saturating_add(self.ticks(since));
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
        Ok(tick)
    }

    /// A device time (e.g. when a position was measured) in the run's time
    /// base, ns; `None` before the first sample or before the anchor.
    pub fn run_time_ns(&self, device_ns: u64) -> Option<u64> {
        let (anchor_ns, anchor_tick) = self.anchor?;
        let since = device_ns.checked_sub(anchor_ns)?;
        Some(self.time.time_ns(anchor_tick).saturating_add(since))
    }
}

const EPOCH_HEADER: &str =
    "# se3 driver tick epoch (written by the driver kit, read by a restarted driver)";

impl TickEpoch {
    /// The file's text: `key = value` lines.
    fn to_text(self) -> String {
        format!(
            "{EPOCH_HEADER}\ndevice_ns = {}\ntick = {}\ndt_ns = {}\n",
            self.device_ns, self.tick, self.dt_ns
        )
    }

    fn parse(text: &str, path: &str) -> Result<Self, EpochError> {
        let bad = |message: String| EpochError::Parse {
            path: path.to_string(),
            message,
        };
        let (mut device_ns, mut tick, mut dt_ns) = (None, None, None);
        for line in text.lines().map(str::trim) {
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let (key, value) = line
                .split_once('=')
                .ok_or_else(|| bad(format!("not `key = value`: {line:?}")))?;
            let value: u64 = value
                .trim()
                .parse()
                .map_err(|e| bad(format!("{}: {e}", key.trim())))?;
            match key.trim() {
                "device_ns" => device_ns = Some(value),
                "tick" => tick = Some(value),
                "dt_ns" => dt_ns = Some(value),
                other => return Err(bad(format!("unknown key {other:?}"))),
            }
        }
        match (device_ns, tick, dt_ns) {
            (Some(device_ns), Some(tick), Some(dt_ns)) if dt_ns > 0 => Ok(Self {
                device_ns,
                tick,
                dt_ns,
            }),
            (_, _, Some(0)) => Err(bad("dt_ns must be positive, got 0".into())),
            _ => Err(bad("needs device_ns, tick and dt_ns".into())),
        }
    }
}

/// The tick epoch on disk, next to the run's resolved config: written when it
/// is first set or changes (to a temp file, then renamed over the old one, so
/// a reader sees a whole epoch or none, even after a `kill -9` mid-write),
/// read by the driver that replaces a dead one. It survives the process, not
/// the machine (no fsync).
#[derive(Clone, Debug)]
pub struct EpochFile {
    path: PathBuf,
    saved: Option<TickEpoch>,
}

impl EpochFile {
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self {
            path: path.into(),
            saved: None,
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The saved epoch; `None` if there is no file (the dead driver had not
    /// mapped a sample yet).
    pub fn load(&mut self) -> Result<Option<TickEpoch>, EpochError> {
        let path = self.path.display().to_string();
        match std::fs::read_to_string(&self.path) {
            Ok(text) => {
                let epoch = TickEpoch::parse(&text, &path)?;
                self.saved = Some(epoch);
                Ok(Some(epoch))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(EpochError::Io {
                path,
                message: e.to_string(),
            }),
        }
    }

    /// Saves `epoch` if it differs from the one on disk (cheap to call every
    /// tick: it writes once, and again only after the clock was restarted).
    /// Returns whether it wrote. `None` (no epoch yet) leaves the file alone.
    pub fn keep(&mut self, epoch: Option<TickEpoch>) -> Result<bool, EpochError> {
        match epoch {
            Some(e) if self.saved != Some(e) => {
                self.save(e)?;
                self.saved = Some(e);
                Ok(true)
            }
            _ => Ok(false),
        }
    }

    fn save(&self, epoch: TickEpoch) -> Result<(), EpochError> {
        let io = |e: std::io::Error| EpochError::Io {
            path: self.path.display().to_string(),
            message: e.to_string(),
        };
        let mut tmp = self.path.clone().into_os_string();
        tmp.push(format!(".tmp{}", std::process::id()));
        let tmp = PathBuf::from(tmp);
        std::fs::write(&tmp, epoch.to_text()).map_err(io)?;
        std::fs::rename(&tmp, &self.path).map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            io(e)
        })
    }
}

/// The driver's own command line (flatten it next to `NodeArgs`): what
/// `se3 run` and `se3 driver-check` pass to a driver besides the node options.
#[derive(Clone, Debug, Default, PartialEq, Eq, clap::Args)]
pub struct DriverArgs {
    /// Wait for the launcher's start (se3 run and se3 driver-check pass it).
    #[arg(long)]
    pub wait_for_start: bool,
    /// Keep the tick epoch in FILE, so that a restarted driver continues the
    /// ticks (se3 run passes it when the driver may be restarted).
    #[arg(long, value_name = "FILE")]
    pub epoch_file: Option<PathBuf>,
    /// Restarted mid-run by the launcher: do not wait for the start; map the
    /// device's time with the epoch in --epoch-file.
    #[arg(long, requires = "epoch_file", conflicts_with = "wait_for_start")]
    pub resume: bool,
    /// With --resume: the newest tick the launcher has recorded without a gap
    /// (its truth is not published again).
    #[arg(long, value_name = "TICK", requires = "resume")]
    pub recorded_tick: Option<u64>,
}

impl DriverArgs {
    /// Started by a launcher (the `wait_for_start` of `process::main`): the
    /// recorder's pace applies, and the driver finishes after the duration.
    pub fn launched(&self) -> bool {
        self.wait_for_start || self.resume
    }
}

/// After a resume: how long the driver waits for the command of a tick the
/// launcher had already recorded. That command normally went out before the
/// driver subscribed (`command` keeps no history), so it never comes; if the
/// dead driver had not published the tick's IMU sample, the stack answers the
/// repeat within microseconds.
pub const RESUMED_COMMAND_WAIT: Duration = Duration::from_millis(20);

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
    /// timeout ago (`age_ns`), the failsafe's otherwise — zero when the newest
    /// command was `DISARMED` (a disarmed vehicle stays disarmed when its commands stop).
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
        let disarmed = command.is_some_and(|c| c.has_flag(command_flags::DISARMED));
        let failsafe = if disarmed {
            Wrench::zero()
        } else {
            self.failsafe
        };
        Applied {
            wrench: fresh.map_or(failsafe, ActuatorCommand::wrench),
            failsafe: self.engaged,
            transition: (self.engaged != was).then_some(self.engaged),
        }
    }
}

/// The stack side of a driver process.
pub struct DriverPorts<S: Service> {
    sc: Scaffold<S>,
    time: TimeBase,
    lockstep: bool,
    wait_for_start: bool,
    imu_out: Outlet<S, ImuSample>,
    pose_out: Outlet<S, PoseFix>,
    truth_out: Option<Outlet<S, VehicleTruth>>,
    command_in: Inlet<S, ActuatorCommand>,
    control_in: Inlet<S, RunControl>,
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
    /// Resumed mid-run ([`DriverPorts::resume_run`]): the newest tick the
    /// launcher had recorded (`None`: not resumed, or nothing recorded).
    recorded_before: Option<u64>,
    /// Truths not published again because the launcher had recorded them.
    truth_not_repeated: u64,
    /// Resumed, and the first tick's command was missed: the failsafe now,
    /// not the first command's grace.
    command_missed: bool,
    /// Device messages the driver refused ([`Self::device_input_rejected`]).
    device_rejected: u64,
    /// Re-anchors of the device clock ([`Self::reanchored`]).
    reanchors: u64,
    reanchor_log: RateLimit,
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
        let mut sc = Scaffold::<S>::new(ctx, ProcessKind::Driver)?;
        // A driver that replaces a dead one (a restart) finds its publishers
        // still registered until some node cleans them up: do it now, or the
        // single-publisher topics refuse this process.
        sc.clean_up_dead_peers();
        let imu_out = sc.outlet::<ImuSample>()?;
        let pose_out = sc.outlet::<PoseFix>()?;
        let truth_out = if publish_truth {
            Some(sc.outlet::<VehicleTruth>()?)
        } else {
            None
        };
        let command_in = sc.pipeline_inlet::<ActuatorCommand>(PIPELINE_BUFFER)?;
        let control_in = sc.inlet::<RunControl>(8)?;
        let lockstep = ctx.clock == se3_core::msg::ClockMode::Lockstep;
        let timeout = if lockstep {
            ctx.stack.lockstep_timeout
        } else {
            ctx.stack.command_timeout
        };
        let mut ports = Self {
            sc,
            time: ctx.time,
            lockstep,
            wait_for_start: ctx.wait_for_start,
            imu_out,
            pose_out,
            truth_out,
            command_in,
            control_in,
            watchdog: CommandWatchdog::new(timeout, ctx.stack.failsafe, hover_thrust_n),
            command: None,
            early: None,
            pace: RecorderPace::default(),
            outgoing_rejected: 0,
            log: RateLimit::new(1_000_000_000),
            started_ns: monotonic_ns(),
            recorded_before: None,
            truth_not_repeated: 0,
            command_missed: false,
            device_rejected: 0,
            reanchors: 0,
            reanchor_log: RateLimit::new(1_000_000_000),
        };
        ports.sc.status.publish_now()?;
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
        &self.sc.node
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

    /// Starts the run as `args` say: [`Self::resume_run`] with `--resume`,
    /// else [`Self::wait_for_start`] (false: stopped before the start).
    pub fn start(&mut self, args: &DriverArgs, shutdown: &AtomicBool) -> Result<bool, DriverError> {
        if args.resume {
            self.resume_run(args.recorded_tick)?;
            Ok(true)
        } else {
            self.wait_for_start(shutdown)
        }
    }

    /// Resumes a run that is already going (a driver restarted by the
    /// launcher): no wait for `Start` (it was sent before this process
    /// existed), mode `running`, the first command's grace period from now.
    /// `recorded_tick`: the newest tick the launcher had recorded without a
    /// gap: the truth of ticks up to it is not published again (the recorder
    /// keeps the dead driver's), and the recorder's pace is not waited for
    /// within [`RECORDER_WINDOW_TICKS`] of it.
    pub fn resume_run(&mut self, recorded_tick: Option<u64>) -> Result<(), DriverError> {
        tracing::info!(
            recorded_tick,
            "resuming the run (restarted by the launcher): not waiting for the start"
        );
        // None: nothing recorded yet, not even tick 0's truth.
        self.recorded_before = recorded_tick;
        self.truth_not_repeated = 0;
        self.started_ns = monotonic_ns();
        self.set_mode(Mode::Running)?;
        Ok(())
    }

    /// Truths not published again after a resume (the launcher had them).
    pub fn truth_not_repeated(&self) -> u64 {
        self.truth_not_repeated
    }

    /// The driver refused a message of its device (a sensor message it
    /// could not convert or map to a tick, a malformed state): counted in the
    /// status's `rejected`, beside the refused commands, so that the launcher
    /// sees it. Logging it is the driver's (rate-limited).
    pub fn device_input_rejected(&mut self) {
        self.device_rejected += 1;
    }

    /// Device messages refused so far ([`Self::device_input_rejected`]).
    pub fn device_rejected(&self) -> u64 {
        self.device_rejected
    }

    /// The device clock re-anchored ([`DeviceClock::take_reanchor`]): logged
    /// (at most once a second, with the number of re-anchors not logged), counted
    /// for the stop summary, and its missing ticks added to the status's
    /// `skipped_deadlines` (ticks the vehicle skipped after a stall, as the
    /// plant's re-anchored schedule counts them).
    pub fn reanchored(&mut self, r: &Reanchor) {
        self.reanchors += 1;
        let s = &mut self.sc.status.status;
        s.skipped_deadlines = s.skipped_deadlines.saturating_add(r.missing_ticks);
        if let Some(suppressed) = self.reanchor_log.allow(monotonic_ns()) {
            tracing::warn!(
                suppressed,
                reanchors = self.reanchors,
                epoch_device_ns = r.epoch.device_ns,
                epoch_tick = r.epoch.tick,
                "{r} (a new tick epoch)"
            );
        }
    }

    /// Re-anchors of the device clock so far ([`Self::reanchored`]).
    pub fn reanchors(&self) -> u64 {
        self.reanchors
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
        (self.sc.status.tick, self.sc.status.sample_time_ns) = (tick, t);
        Ok(self.imu_out.publish(imu, tick, t)?)
    }

    /// Validates and publishes a position fix at tick `tick`
    /// (`measured_time_ns` is the fix's own, at or before this tick).
    pub fn publish_pose(&mut self, tick: u64, mut fix: PoseFix) -> Result<Header, DriverError> {
        let t = self.checked(&mut fix, tick)?;
        Ok(self.pose_out.publish(fix, tick, t)?)
    }

    /// Validates and publishes ground truth (only if opened with
    /// `publish_truth`, and after a resume only for ticks the launcher has
    /// not recorded yet; `Ok(None)`: not sent).
    pub fn publish_truth(
        &mut self,
        tick: u64,
        mut truth: VehicleTruth,
    ) -> Result<Option<Header>, DriverError> {
        let t = self.checked(&mut truth, tick)?;
        if self.recorded_before.is_some_and(|r| tick <= r) {
            // Resumed: the dead driver's truth of this tick is on record (and
            // knew what that step applied; this process does not).
            if self.truth_not_repeated == 0 {
                tracing::info!(
                    tick,
                    "the launcher has recorded this tick's truth already: not publishing it again"
                );
            }
            self.truth_not_repeated += 1;
            return Ok(None);
        }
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
    /// After a resume, for a tick the launcher had recorded before this
    /// process had any command, at most [`RESUMED_COMMAND_WAIT`]; if it does
    /// not come, that step gets the failsafe (counted, see [`Self::wrench_to_apply`]).
    pub fn wait_command(
        &mut self,
        tick: u64,
        timeout: Duration,
        shutdown: &AtomicBool,
    ) -> Result<Option<ActuatorCommand>, DriverError> {
        let start = monotonic_ns();
        let missed_before = self.command.is_none()
            && self.early.is_none()
            && self.recorded_before.is_some_and(|r| tick <= r);
        let timeout = if missed_before {
            timeout.min(RESUMED_COMMAND_WAIT)
        } else {
            timeout
        };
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
            if self.lockstep {
                self.command_in.wait_lockstep(left)?;
            } else {
                self.command_in.wait(left)?;
            }
        }
        if missed_before && self.command.is_none() {
            tracing::warn!(
                tick,
                "resumed: the command of tick {tick} went out before this process subscribed (command keeps no history); \
                 this step gets the failsafe"
            );
            self.command_missed = true;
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
            // Resumed and the pending tick's command missed: no grace.
            None if self.command_missed => (None, u64::MAX),
            // The first command has the timeout's grace from the start.
            None => (None, now.saturating_sub(self.started_ns)),
        };
        let applied = self.watchdog.check(cmd, age);
        match applied.transition {
            Some(true) => {
                tracing::warn!(
                    tick = self.sc.status.tick,
                    "no fresh command: entering the driver failsafe (thrust {:.3} N, zero torque)",
                    applied.wrench.f
                );
                self.sc.status.status.failsafe_entries = self.watchdog.entries;
                self.set_mode(Mode::Failsafe)?;
            }
            Some(false) => {
                tracing::info!(
                    tick = self.sc.status.tick,
                    "commands resumed: leaving the failsafe"
                );
                self.set_mode(Mode::Running)?;
            }
            None => {}
        }
        Ok(applied)
    }

    /// Lockstep under a launcher: waits until the recorder is within
    /// [`se3_core::msg::RECORDER_WINDOW_TICKS`] of `tick`, so the recording loses nothing.
    /// After a resume, the tick the launcher had recorded is known: within a
    /// window of it there is nothing to wait for (and the launcher sends its
    /// next `Progress` only once this process publishes).
    pub fn pace(&mut self, tick: u64, shutdown: &AtomicBool) -> Result<(), DriverError> {
        let resumed_window = self
            .recorded_before
            .is_some_and(|r| tick < r.saturating_add(RECORDER_WINDOW_TICKS));
        if self.lockstep && self.wait_for_start && !resumed_window {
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
        let s = &mut self.sc.status.status;
        (s.received, s.rejected, s.lost) = (
            c.received,
            c.rejected.saturating_add(self.device_rejected),
            c.lost,
        );
        s.published = self.imu_out.published();
        Ok(self.sc.keep_alive(monotonic_ns())?)
    }

    pub fn mode(&self) -> Mode {
        self.sc.status.mode()
    }

    /// Sets and publishes the status mode (`finished` after the run's duration,
    /// `failsafe` for a failsafe of the driver's own, ...).
    pub fn set_mode(&mut self, mode: Mode) -> Result<(), DriverError> {
        Ok(self.sc.status.set_mode(mode)?)
    }

    /// Counters of the status heartbeat the driver owns (e.g. `late`, `deadline_misses`).
    pub fn status_mut(&mut self) -> &mut Status {
        &mut self.sc.status.status
    }

    /// The last status (`stopped`), then the summary line.
    pub fn stop(&mut self) -> Result<(), DriverError> {
        self.housekeeping()?;
        let s = self.sc.status.status;
        let details = format!(
            ", imu {}, outgoing rejected {}, failsafe entries {}, truth not repeated {}, \
             device rejected {}, re-anchors {}, ticks skipped {}",
            s.published,
            self.outgoing_rejected,
            s.failsafe_entries,
            self.truth_not_repeated,
            self.device_rejected,
            self.reanchors,
            s.skipped_deadlines
        );
        Ok(self.sc.finish(None, &details)?)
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

    const DT: u64 = 2_000_000;

    /// Device time of tick `k` of a stream that started at `t0`, with a
    /// little jitter (±0.4 ms, never enough to round to another tick).
    fn stamp(t0: u64, k: u64) -> u64 {
        let jitter = [0, 300_000, 0, 400_000, 100_000][(k % 5) as usize];
        t0 + k * DT + jitter
    }

    #[test]
    fn a_stream_that_resumes_after_a_stall_is_re_anchored_with_the_gap_as_missing_ticks() {
        let mut c = clock();
        let t0 = 1_700_000_000_000_000_000u64;
        for k in 0..=500 {
            assert_eq!(c.map(stamp(t0, k)).map(|(t, _)| t), Ok(k));
        }
        let old = c.epoch();
        // 250 ms without a sample, then the stream goes on on the device's
        // clock: the next sample is device tick 625, 125 ticks after the last.
        for k in 625..625 + u64::from(REANCHOR_CONFIRM) - 1 {
            assert!(
                matches!(c.map(stamp(t0, k)), Err(ClockFault::Leap { last: 500, .. })),
                "sample {k} is refused until the new epoch is confirmed"
            );
            assert_eq!(c.epoch(), old, "a candidate does not move the epoch");
        }
        assert_eq!(c.take_reanchor(), None);
        // The fifth consecutive one confirms it: the tick the old grid gives it.
        let k = 625 + u64::from(REANCHOR_CONFIRM) - 1;
        assert_eq!(c.map(stamp(t0, k)), Ok((629, 629 * DT)));
        let r = c.take_reanchor().expect("a re-anchor");
        assert_eq!(
            (r.last_tick, r.tick, r.missing_ticks),
            (500, 629, 128),
            "{r}"
        );
        assert_eq!(r.stall_ns, Some(stamp(t0, 625) - stamp(t0, 500)));
        assert_eq!(
            r.epoch,
            TickEpoch {
                device_ns: stamp(t0, 625),
                tick: 625,
                dt_ns: DT
            }
        );
        assert_eq!(c.epoch(), Some(r.epoch));
        assert_eq!(c.take_reanchor(), None, "reported once");
        assert_eq!((c.reanchors(), c.missing_ticks()), (1, 128));
        assert!(r.to_string().contains("128 ticks missing"), "{r}");
        // The stream goes on on the new epoch, and measurement times follow it.
        for k in 630..700 {
            assert_eq!(c.map(stamp(t0, k)).map(|(t, _)| t), Ok(k));
        }
        assert_eq!(
            c.run_time_ns(stamp(t0, 625) + 1_000),
            Some(625 * DT + 1_000)
        );
        // A driver restarted from the saved (new) epoch maps the same ticks.
        let mut resumed =
            DeviceClock::resume(TimeBase::from_rate_hz(500.0), r.epoch).expect("resume");
        assert_eq!(resumed.map(stamp(t0, 700)).map(|(t, _)| t), Ok(700));
    }

    #[test]
    fn a_single_bogus_stamp_amid_a_healthy_stream_is_refused_and_does_not_move_the_epoch() {
        let mut c = clock();
        let t0 = 40_000_000_000u64;
        let mut k = 0;
        let mut healthy = |c: &mut DeviceClock, n: u64| {
            for _ in 0..n {
                assert_eq!(c.map(stamp(t0, k)).map(|(t, _)| t), Ok(k));
                k += 1;
            }
        };
        healthy(&mut c, 100);
        let epoch = c.epoch();
        for bogus in [u64::MAX, 0, t0 + 3_600 * 1_000_000_000, t0 + 1_000 * DT] {
            assert!(c.map(bogus).is_err(), "{bogus}");
            healthy(&mut c, 3);
        }
        // One sample short of a confirmation, then the old grid again.
        let later = t0 + 10_000 * DT;
        for i in 0..u64::from(REANCHOR_CONFIRM) - 1 {
            assert!(c.map(later + i * DT).is_err());
        }
        healthy(&mut c, 3);
        // A stuck stamp (time_usec = 0 for half a second) never forms an epoch.
        for _ in 0..250 {
            assert!(c.map(0).is_err());
        }
        healthy(&mut c, 3);
        assert_eq!(c.epoch(), epoch);
        assert_eq!((c.reanchors(), c.missing_ticks()), (0, 0));
        assert_eq!(c.take_reanchor(), None);
    }

    #[test]
    fn refused_samples_that_do_not_go_on_from_each_other_start_the_count_again() {
        let mut c = clock();
        for k in 0..10 {
            c.map(k * DT).expect("healthy");
        }
        // Leapt samples 300 ticks apart from each other: never consistent.
        for i in 1..=20 {
            assert!(c.map(i * 300 * DT).is_err(), "{i}");
        }
        assert_eq!(c.reanchors(), 0);
        // Then a consistent run: confirmed at its fifth sample.
        let base = 10_000 * DT;
        for i in 0..u64::from(REANCHOR_CONFIRM) - 1 {
            assert!(c.map(base + i * DT).is_err());
        }
        let confirm = u64::from(REANCHOR_CONFIRM) - 1;
        assert_eq!(
            c.map(base + confirm * DT).map(|(t, _)| t),
            Ok(10_000 + confirm)
        );
    }

    #[test]
    fn a_device_clock_that_jumps_back_or_far_ahead_continues_right_after_the_last_tick() {
        let t0 = 1_000_000_000u64;
        let confirm = u64::from(REANCHOR_CONFIRM);
        // The device restarted its clock at 0 and streams on.
        let mut back = clock();
        for k in 0..50 {
            back.map(t0 + k * DT).expect("healthy");
        }
        for i in 0..confirm - 1 {
            assert!(matches!(
                back.map(i * DT),
                Err(ClockFault::Backwards { .. })
            ));
        }
        assert_eq!(
            back.map((confirm - 1) * DT).map(|(t, _)| t),
            Ok(49 + confirm)
        );
        let r = back.take_reanchor().expect("re-anchored");
        assert_eq!((r.stall_ns, r.missing_ticks), (None, confirm - 1));
        assert_eq!(r.epoch.device_ns, 0);
        assert!(r.to_string().contains("jumped"), "{r}");
        // From time since boot to UNIX time: far beyond any stall.
        let mut ahead = clock();
        for k in 0..50 {
            ahead.map(t0 + k * DT).expect("healthy");
        }
        let unix = 1_700_000_000_000_000_000u64;
        for i in 0..confirm {
            let _ = ahead.map(unix + i * DT);
        }
        let r = ahead.take_reanchor().expect("re-anchored");
        assert_eq!((r.tick, r.stall_ns), (49 + confirm, None));
        assert_eq!(
            ahead.map(unix + confirm * DT).map(|(t, _)| t),
            Ok(50 + confirm)
        );
    }

    #[test]
    fn a_clock_resumed_from_a_saved_epoch_maps_the_device_time_to_the_same_ticks() {
        let t0 = 1_700_000_000_123_000_000u64;
        let mut dead = clock();
        for k in 0..1000u64 {
            dead.map(t0 + k * 2_000_000 + 300_000).expect("tick");
        }
        let epoch = dead.epoch().expect("an epoch after the first sample");
        assert_eq!(
            epoch,
            TickEpoch {
                device_ns: t0 + 300_000,
                tick: 0,
                dt_ns: 2_000_000
            }
        );
        // The new process sees the device resend the pending step (tick 999)
        // and then go on: the same ticks, the same measurement times.
        let mut new = DeviceClock::resume(TimeBase::from_rate_hz(500.0), epoch).expect("resume");
        assert_eq!(
            new.map(t0 + 999 * 2_000_000 + 300_000),
            Ok((999, 1_998_000_000))
        );
        assert_eq!(
            new.map(t0 + 1000 * 2_000_000 + 310_000),
            Ok((1000, 2_000_000_000))
        );
        assert_eq!(
            new.run_time_ns(t0 + 500 * 2_000_000 + 300_000),
            dead.run_time_ns(t0 + 500 * 2_000_000 + 300_000)
        );
        assert_eq!(new.epoch(), Some(epoch));
        // Before the epoch: a device that restarted its clock, refused.
        assert!(matches!(new.map(t0 - 1), Err(ClockFault::Backwards { .. })));
        // An epoch counted at another rate is refused by name.
        let e = DeviceClock::resume(TimeBase::from_rate_hz(250.0), epoch).expect_err("rate");
        assert_eq!(
            e,
            EpochError::Period {
                saved_ns: 2_000_000,
                dt_ns: 4_000_000
            }
        );
    }

    #[test]
    fn a_clock_restarted_at_a_tick_continues_from_it_on_a_new_grid() {
        let mut c = clock();
        c.map(7_000_000).expect("first");
        c.map(9_000_000).expect("second");
        c.restart_at(2);
        assert_eq!(c.epoch(), None);
        assert_eq!(c.run_time_ns(9_000_000), None);
        // The device restarted its clock at 0.
        assert_eq!(c.map(100), Ok((2, 4_000_000)));
        assert_eq!(
            c.epoch(),
            Some(TickEpoch {
                device_ns: 100,
                tick: 2,
                dt_ns: 2_000_000
            })
        );
        assert_eq!(c.run_time_ns(1_100), Some(4_001_000));
        assert_eq!(c.run_time_ns(99), None);
        assert_eq!(c.last(), Some((2, 100)));
    }

    fn temp_path(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("se3-driver-{}-{name}", std::process::id()))
    }

    #[test]
    fn the_epoch_file_is_written_once_replaced_whole_and_read_back() {
        let path = temp_path("epoch");
        let _ = std::fs::remove_file(&path);
        let mut file = EpochFile::new(&path);
        assert_eq!(file.load(), Ok(None), "no file: nothing mapped yet");
        let e = TickEpoch {
            device_ns: u64::MAX - 5,
            tick: 3,
            dt_ns: 2_000_000,
        };
        assert_eq!(file.keep(None), Ok(false));
        assert_eq!(file.keep(Some(e)), Ok(true));
        assert_eq!(
            file.keep(Some(e)),
            Ok(false),
            "unchanged: not written again"
        );
        let later = TickEpoch { tick: 9, ..e };
        assert_eq!(file.keep(Some(later)), Ok(true));
        assert_eq!(EpochFile::new(&path).load(), Ok(Some(later)));
        // No temp file is left next to it.
        let dir: Vec<_> = std::fs::read_dir(std::env::temp_dir())
            .expect("temp dir")
            .flatten()
            .map(|d| d.file_name().to_string_lossy().to_string())
            .filter(|n| n.starts_with(&format!("se3-driver-{}-epoch.tmp", std::process::id())))
            .collect();
        assert!(dir.is_empty(), "{dir:?}");
        // A damaged file is an error naming the file, not a silent tick 0.
        std::fs::write(&path, "device_ns = 12\ntick = x\ndt_ns = 2000000\n").expect("write");
        let err = EpochFile::new(&path).load().expect_err("bad tick");
        assert!(
            err.to_string().contains("tick epoch file") && err.to_string().contains("tick"),
            "{err}"
        );
        std::fs::write(&path, "device_ns = 12\ntick = 1\n").expect("write");
        assert!(EpochFile::new(&path).load().is_err(), "dt_ns missing");
        std::fs::write(&path, "device_ns = 12\ntick = 1\ndt_ns = 2\nspeed = 3\n").expect("write");
        assert!(EpochFile::new(&path).load().is_err(), "unknown key");
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn resume_needs_an_epoch_file_and_excludes_waiting_for_the_start() {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            driver: DriverArgs,
        }
        let a = Cli::try_parse_from(["d", "--wait-for-start", "--epoch-file", "/tmp/e"])
            .expect("first start");
        assert!(a.driver.launched() && !a.driver.resume);
        let a = Cli::try_parse_from([
            "d",
            "--resume",
            "--epoch-file",
            "/tmp/e",
            "--recorded-tick",
            "41",
        ])
        .expect("restart");
        assert!(a.driver.launched());
        assert_eq!(a.driver.recorded_tick, Some(41));
        assert!(
            Cli::try_parse_from(["d", "--resume"]).is_err(),
            "no epoch file"
        );
        assert!(
            Cli::try_parse_from(["d", "--resume", "--wait-for-start", "--epoch-file", "e"])
                .is_err(),
            "a restarted driver must not wait for a start that was sent before it existed"
        );
        assert!(Cli::try_parse_from(["d", "--recorded-tick", "3"]).is_err());
        assert!(
            !Cli::try_parse_from(["d"])
                .expect("by hand")
                .driver
                .launched()
        );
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
        // A disarmed vehicle's failsafe is motors off, whatever the configured mode.
        let mut w = CommandWatchdog::new(Duration::from_millis(20), FailsafeMode::Hover, 4.5);
        let disarmed = ActuatorCommand {
            flags: command_flags::DISARMED,
            ..Default::default()
        };
        assert!(!w.check(Some(&disarmed), 1_000_000).failsafe);
        let stale = w.check(Some(&disarmed), 30_000_000);
        assert!(stale.failsafe);
        assert_eq!(stale.wrench, Wrench::zero());
    }
}
