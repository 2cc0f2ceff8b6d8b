//! The launcher's recorder: subscribes to `truth`, `estimate`, `command` and
//! `status` with the largest queues the contract allows, drains them every
//! few milliseconds, and keeps one slot per tick (no allocation while
//! running). At the end it joins the three streams by tick into the rows
//! of `se3 sim`'s CSV ([`TickRecord`]) plus the stack's own columns.

use iceoryx2::node::Node;
use iceoryx2::prelude::Service;
use se3_core::msg::{
    ActuatorCommand, ImuSample, MissionStatus, PoseFix, ProcessKind, StateEstimate, Status,
    TrajectoryUpload, VehicleTruth, command_flags, truth_flags,
};
use se3_core::{so3, topics};
use se3_node::ports::{Inlet, InletCounters};
use se3_node::{channel, error};

use crate::metrics::{self, SummaryBuilder, TickRecord};
use crate::record::{Sample, Tap};
use crate::sim::Loop;
use se3_controller::Trajectory;

/// Extra CSV columns of `se3 run` (after the 24 of `se3 sim`).
pub const EXTRA_CSV_HEADER: &str = "est_x,est_y,est_z,est_vx_body,est_vy_body,est_vz_body,est_err_m,\
est_initialized,failsafe,stale_command,saturated,hold";

/// The stack's own per-tick values.
#[derive(Clone, Copy, Debug)]
pub struct ExtraRecord {
    pub estimate: Option<StateEstimate>,
    /// `|ρ̂ − ρ|`, m (NaN without an estimate).
    pub estimate_error_m: f64,
    /// Truth flags of the step `[t_k, t_k+1]` (from truth `k+1`).
    pub step_flags: u32,
    pub command_flags: u32,
}

impl ExtraRecord {
    pub fn csv_fields(&self) -> String {
        let (p, v, init) = match &self.estimate {
            Some(e) => (
                e.position_m,
                e.velocity_body_m_s,
                f64::from(u8::from(e.initialized())),
            ),
            None => {
                let nan = se3_core::msg::Vec3::new(f64::NAN, f64::NAN, f64::NAN);
                (nan, nan, f64::NAN)
            }
        };
        let flag = |bits: u32, f: u32| f64::from(u8::from(bits & f != 0));
        let v = [
            p.x,
            p.y,
            p.z,
            v.x,
            v.y,
            v.z,
            self.estimate_error_m,
            init,
            flag(self.step_flags, truth_flags::FAILSAFE),
            flag(self.step_flags, truth_flags::STALE_COMMAND),
            flag(self.step_flags, truth_flags::SATURATED),
            flag(self.command_flags, command_flags::HOLD),
        ];
        v.iter()
            .map(|x| format!("{x:e}"))
            .collect::<Vec<_>>()
            .join(",")
    }
}

/// Subscriptions and per-tick storage.
pub struct Recorder<S: Service> {
    pub truth_in: Inlet<S, VehicleTruth>,
    pub estimate_in: Inlet<S, StateEstimate>,
    pub command_in: Inlet<S, ActuatorCommand>,
    pub status_in: Inlet<S, Status>,
    truths: Vec<Option<VehicleTruth>>,
    estimates: Vec<Option<StateEstimate>>,
    commands: Vec<Option<ActuatorCommand>>,
    statuses: [Option<Status>; 8],
    /// When the last status of each process arrived (`CLOCK_MONOTONIC`, ns).
    status_rx_ns: [u64; 8],
    newest_truth: Option<VehicleTruth>,
    /// Every truth up to this tick is recorded (`None`: not even tick 0).
    contiguous: Option<u64>,
    /// The truth of the latest failsafe entry (flag set, previous truth without it).
    pub last_failsafe_entry: Option<VehicleTruth>,
    /// Whether the newest truth taken carried the failsafe flag.
    in_failsafe: bool,
    /// No vehicle truth exists (a hardware driver): the estimate stands in for it.
    truth_from_estimate: bool,
    /// `--record`/`--foxglove`: every message taken also goes to the recording.
    tap: Option<Tap>,
    /// The sensor topics, subscribed only while recording.
    imu_in: Option<Inlet<S, ImuSample>>,
    pose_in: Option<Inlet<S, PoseFix>>,
    /// A mission stack's commander topics ([`Recorder::watch_mission`]).
    trajectory_in: Option<Inlet<S, TrajectoryUpload>>,
    mission_in: Option<Inlet<S, MissionStatus>>,
    /// Every upload, in the order published: the reference the controller flew.
    uploads: Vec<TrajectoryUpload>,
    /// The commander's newest status.
    pub mission: Option<MissionStatus>,
}

fn slot(kind: ProcessKind) -> usize {
    kind as usize % 8
}

impl<S: Service> Recorder<S> {
    /// Subscribes on `instance`; `last_tick` sizes the storage.
    pub fn new(
        node: &Node<S>,
        instance: &str,
        last_tick: u64,
    ) -> Result<Self, error::ContractError> {
        let n = last_tick as usize + 1;
        let max = |t: topics::Topic| t.qos().max_buffer_size;
        Ok(Self {
            truth_in: channel::open_channel::<S, VehicleTruth>(node, instance)?
                .polled_inlet(max(topics::Topic::Truth))?,
            estimate_in: channel::open_channel::<S, StateEstimate>(node, instance)?
                .polled_inlet(max(topics::Topic::Estimate))?,
            command_in: channel::open_channel::<S, ActuatorCommand>(node, instance)?
                .polled_inlet(max(topics::Topic::Command))?,
            status_in: channel::open_channel::<S, Status>(node, instance)?
                .polled_inlet(max(topics::Topic::Status))?,
            truths: vec![None; n],
            estimates: vec![None; n],
            commands: vec![None; n],
            statuses: [None; 8],
            status_rx_ns: [0; 8],
            newest_truth: None,
            contiguous: None,
            last_failsafe_entry: None,
            in_failsafe: false,
            truth_from_estimate: false,
            tap: None,
            imu_in: None,
            pose_in: None,
            trajectory_in: None,
            mission_in: None,
            uploads: Vec::new(),
            mission: None,
        })
    }

    /// A mission stack: subscribes to the commander's uploads (the tracking figures are
    /// against the intents flown, not `[reference]`) and its status.
    pub fn watch_mission(
        &mut self,
        node: &Node<S>,
        instance: &str,
    ) -> Result<(), error::ContractError> {
        let max = |t: topics::Topic| t.qos().max_buffer_size;
        self.trajectory_in = Some(
            channel::open_channel::<S, TrajectoryUpload>(node, instance)?
                .polled_inlet(max(topics::Topic::Trajectory))?,
        );
        self.mission_in = Some(
            channel::open_channel::<S, MissionStatus>(node, instance)?
                .polled_inlet(max(topics::Topic::Mission))?,
        );
        Ok(())
    }

    /// Sends every message taken from now on to `tap` as well, the sensor
    /// topics included (subscribed here, polled like the others).
    pub fn attach_tap(
        &mut self,
        node: &Node<S>,
        instance: &str,
        tap: Tap,
    ) -> Result<(), error::ContractError> {
        let max = |t: topics::Topic| t.qos().max_buffer_size;
        self.imu_in = Some(
            channel::open_channel::<S, ImuSample>(node, instance)?
                .polled_inlet(max(topics::Topic::Imu))?,
        );
        self.pose_in = Some(
            channel::open_channel::<S, PoseFix>(node, instance)?
                .polled_inlet(max(topics::Topic::Pose))?,
        );
        self.tap = Some(tap);
        Ok(())
    }

    /// Stops sending to the tap; returns the recorder's own losses per topic.
    pub fn detach_tap(&mut self) -> Vec<(topics::Topic, u64)> {
        self.tap = None;
        let mut lost = vec![
            (topics::Topic::Truth, self.truth_in.counters().lost),
            (topics::Topic::Estimate, self.estimate_in.counters().lost),
            (topics::Topic::Command, self.command_in.counters().lost),
            (topics::Topic::Status, self.status_in.counters().lost),
        ];
        if let Some(i) = &self.imu_in {
            lost.push((topics::Topic::Imu, i.counters().lost));
        }
        if let Some(i) = &self.pose_in {
            lost.push((topics::Topic::Pose, i.counters().lost));
        }
        if let Some(i) = &self.trajectory_in {
            lost.push((topics::Topic::Trajectory, i.counters().lost));
        }
        if let Some(i) = &self.mission_in {
            lost.push((topics::Topic::Mission, i.counters().lost));
        }
        lost
    }

    fn offer(&self, s: Sample) {
        if let Some(t) = &self.tap {
            t.offer(s);
        }
    }

    /// Records the estimate as the truth of its tick (a driver without ground
    /// truth: the tracking figures are then against the estimate).
    pub fn set_truth_from_estimate(&mut self, on: bool) {
        self.truth_from_estimate = on;
    }

    fn store_truth(&mut self, t: VehicleTruth) {
        let failsafe = t.has_flag(truth_flags::FAILSAFE);
        if failsafe && !self.in_failsafe {
            self.last_failsafe_entry = Some(t);
        }
        self.in_failsafe = failsafe;
        if let Some(s) = self.truths.get_mut(t.header.tick as usize) {
            *s = Some(t);
        }
        if self
            .newest_truth
            .is_none_or(|n| t.header.tick >= n.header.tick)
        {
            self.newest_truth = Some(t);
        }
    }

    /// Takes everything queued.
    /// The inlets are polled (no listener): publishers send the recorder no wake-ups.
    pub fn drain(&mut self) -> Result<(), error::ContractError> {
        while let Some(t) = self.truth_in.take()? {
            self.offer(Sample::Truth(t));
            self.store_truth(t);
        }
        if let Some(i) = &self.pose_in {
            while let Some(p) = i.take()? {
                self.offer(Sample::Pose(p));
            }
        }
        if let Some(i) = &self.imu_in {
            while let Some(m) = i.take()? {
                self.offer(Sample::Imu(m));
            }
        }
        while let Some(e) = self.estimate_in.take()? {
            self.offer(Sample::Estimate(e));
            if let Some(s) = self.estimates.get_mut(e.header.tick as usize) {
                *s = Some(e);
            }
            if self.truth_from_estimate {
                let mut t = VehicleTruth {
                    header: e.header,
                    ..Default::default()
                };
                t.set_state(&e.state());
                self.store_truth(t);
            }
        }
        let mut next = self.contiguous.map_or(0, |c| c + 1) as usize;
        while self.truths.get(next).is_some_and(Option::is_some) {
            next += 1;
        }
        self.contiguous = next.checked_sub(1).map(|c| c as u64);
        while let Some(c) = self.command_in.take()? {
            self.offer(Sample::Command(c));
            if let Some(s) = self.commands.get_mut(c.header.tick as usize) {
                *s = Some(c);
            }
        }
        if let Some(i) = &self.trajectory_in {
            while let Some(t) = i.take()? {
                self.offer(Sample::Trajectory(Box::new(t)));
                self.uploads.push(t);
            }
        }
        if let Some(i) = &self.mission_in {
            while let Some(m) = i.take()? {
                self.offer(Sample::Mission(m));
                self.mission = Some(m);
            }
        }
        while let Some(s) = self.status_in.take()? {
            self.offer(Sample::Status(s));
            if let Ok(kind) = s.process_kind() {
                self.statuses[slot(kind)] = Some(s);
                self.status_rx_ns[slot(kind)] = se3_core::time::monotonic_ns();
            }
        }
        Ok(())
    }

    /// Every truth up to this tick is recorded.
    pub fn contiguous(&self) -> Option<u64> {
        self.contiguous
    }

    /// When the last status of `kind` arrived (0: never), ns.
    pub fn status_rx_ns(&self, kind: ProcessKind) -> u64 {
        self.status_rx_ns[slot(kind)]
    }

    pub fn status(&self, kind: ProcessKind) -> Option<&Status> {
        self.statuses[slot(kind)].as_ref()
    }

    pub fn newest_truth(&self) -> Option<&VehicleTruth> {
        self.newest_truth.as_ref()
    }

    /// The last tick has its truth and its command.
    pub fn complete(&self) -> bool {
        self.truths.last().is_some_and(Option::is_some)
            && self.commands.last().is_some_and(Option::is_some)
    }

    /// The newest command before `t_ns` (publish time), for the failsafe latency.
    pub fn last_command_before(&self, t_ns: u64) -> Option<&ActuatorCommand> {
        self.commands
            .iter()
            .flatten()
            .filter(|c| c.header.publish_time_ns < t_ns)
            .max_by_key(|c| c.header.publish_time_ns)
    }

    /// Own inlet counters, summed over the recorded topics.
    pub fn own_counters(&self) -> InletCounters {
        let mut sum = InletCounters::default();
        for c in [
            self.truth_in.counters(),
            self.estimate_in.counters(),
            self.command_in.counters(),
        ] {
            sum.received += c.received;
            sum.rejected += c.rejected;
            sum.lost += c.lost;
        }
        sum
    }

    /// Publish times of truth 0 and of the newest truth, and the number of ticks between.
    pub fn tick_span(&self) -> Option<(u64, u64, u64)> {
        let first = self.truths.iter().flatten().next()?;
        let last = self.truths.iter().flatten().last()?;
        Some((
            first.header.publish_time_ns,
            last.header.publish_time_ns,
            last.header.tick - first.header.tick,
        ))
    }

    /// Wall latency from truth `k` to command `k`, µs, over every tick that has both.
    pub fn loop_latencies_us(&self) -> Vec<f64> {
        self.truths
            .iter()
            .zip(&self.commands)
            .filter_map(|(t, c)| {
                let (t, c) = (t.as_ref()?, c.as_ref()?);
                Some(
                    c.header
                        .publish_time_ns
                        .saturating_sub(t.header.publish_time_ns) as f64
                        * 1e-3,
                )
            })
            .collect()
    }

    /// Median wall time of each hop of the loop, µs: truth → estimate (sensors and
    /// estimator), estimate → command (controller), command → next truth (plant).
    pub fn hop_latencies_us(&self) -> HopLatencies {
        let median = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            if v.is_empty() {
                f64::NAN
            } else {
                v[v.len() / 2]
            }
        };
        let us = |a: u64, b: u64| b.saturating_sub(a) as f64 * 1e-3;
        let n = self.truths.len();
        let (mut te, mut ec, mut ct) = (
            Vec::with_capacity(n),
            Vec::with_capacity(n),
            Vec::with_capacity(n),
        );
        for k in 0..n {
            let (t, e, c) = (&self.truths[k], &self.estimates[k], &self.commands[k]);
            if let (Some(t), Some(e)) = (t, e) {
                te.push(us(t.header.publish_time_ns, e.header.publish_time_ns));
            }
            if let (Some(e), Some(c)) = (e, c) {
                ec.push(us(e.header.publish_time_ns, c.header.publish_time_ns));
            }
            if let (Some(c), Some(Some(next))) = (c, self.truths.get(k + 1)) {
                ct.push(us(c.header.publish_time_ns, next.header.publish_time_ns));
            }
        }
        HopLatencies {
            truth_to_estimate_p50_us: median(te),
            estimate_to_command_p50_us: median(ec),
            command_to_truth_p50_us: median(ct),
        }
    }

    /// Joins the streams into the CSV rows and the summary. Ticks missing a
    /// truth or a command (lost, or a run cut short) are left out and counted.
    pub fn records(&self, lp: &Loop) -> Built {
        let mut out = Built {
            ticks_missing: 0,
            ..Default::default()
        };
        let n = self.truths.len();
        let mut summary = SummaryBuilder::new((n.saturating_sub(1)) as f64 * lp.dt);
        let (mut sq, mut count) = (0.0, 0u64);
        // A mission: the intents as the controller flew them (offered at the tick the
        // commander decided them, switched at their start).
        let mut schedule = se3_controller::schedule::IntentSchedule::new();
        let mut next_upload = 0;
        let dt_ns = (lp.dt * 1e9).round() as u64;
        for k in 0..n {
            let (Some(truth), Some(cmd)) = (&self.truths[k], &self.commands[k]) else {
                out.ticks_missing += 1;
                continue;
            };
            let t = k as f64 * lp.dt;
            let reference = if self.trajectory_in.is_some() {
                while let Some(u) = self.uploads.get(next_upload)
                    && u.header.tick <= k as u64
                {
                    let _ = schedule.offer(u);
                    next_upload += 1;
                }
                schedule.advance(k as u64 * dt_ns);
                // Before the first intent: where the vehicle stands.
                let flat = schedule.current().map_or_else(
                    || {
                        se3_controller::reference::Hover {
                            position: truth.state().rho,
                        }
                        .flat_output(t)
                    },
                    |i| i.trajectory.flat_output(t),
                );
                lp.reference_of(&flat, t)
            } else {
                lp.reference(t)
            };
            let Ok(reference) = reference else {
                out.ticks_missing += 1;
                continue;
            };
            let x = truth.state();
            let next = self.truths.get(k + 1).and_then(Option::as_ref);
            let command = cmd.wrench();
            let achieved = next.map_or(command, VehicleTruth::achieved);
            let step_flags = next.map_or(0, |n| n.flags);
            let record = TickRecord {
                t,
                state: x,
                rho_r: reference.rho_r[0],
                command,
                achieved,
                eps: metrics::epsilon(
                    &x,
                    &reference.rho_r[0],
                    &reference.r_r,
                    &reference.nu_r,
                    &reference.omega_r,
                ),
                att_err_rad: cmd.attitude_error_rad,
                att_ref_err_rad: so3::angle(&(reference.r_r.transpose() * x.r)),
            };
            summary.push(
                &record,
                cmd.has_flag(command_flags::THRUST_FLOOR_HIT),
                step_flags & truth_flags::SATURATED != 0,
            );
            let estimate = self.estimates[k];
            let estimate_error_m = estimate.map_or(f64::NAN, |e| {
                (nalgebra::Vector3::from(e.position_m) - x.rho).norm()
            });
            if let Some(e) = &estimate
                && e.initialized()
            {
                sq += estimate_error_m * estimate_error_m;
                count += 1;
            }
            out.records.push(record);
            out.extra.push(ExtraRecord {
                estimate,
                estimate_error_m,
                step_flags,
                command_flags: cmd.flags,
            });
        }
        out.summary = Some(summary);
        out.estimator_position_rms_m = if count > 0 {
            (sq / count as f64).sqrt()
        } else {
            f64::NAN
        };
        out
    }
}

/// Median hop latencies of the loop (wall time between the publish stamps), µs.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct HopLatencies {
    /// Truth `k` → estimate `k`: sensors and estimator (two hops).
    pub truth_to_estimate_p50_us: f64,
    /// Estimate `k` → command `k`: the controller.
    pub estimate_to_command_p50_us: f64,
    /// Command `k` → truth `k+1`: the plant (in realtime this includes the wait for the next tick).
    pub command_to_truth_p50_us: f64,
}

/// What [`Recorder::records`] builds.
#[derive(Default)]
pub struct Built {
    pub records: Vec<TickRecord>,
    pub extra: Vec<ExtraRecord>,
    pub summary: Option<SummaryBuilder>,
    pub ticks_missing: u64,
    pub estimator_position_rms_m: f64,
}
