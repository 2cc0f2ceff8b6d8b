//! The `se3-commander` process: the flight state machine ([`super::machine::Commander`])
//! on the node scaffold. On every estimate it serves the operator's requests (the
//! `operator` request-response service: `se3 cmd`, bridges), runs the mission script when
//! the scenario has a `[mission]`, lets the commander make its own transitions, publishes
//! every new intent on `trajectory` and its state on `mission` (in lockstep after every
//! estimate: the controller waits for it; in realtime at the status rate and on changes).
//! A failsafe is active for the commander while the controller's ladder (its status mode `hold`,
//! `descend`, `motors_off`) or the plant's or driver's own failsafe (`failsafe`, `motors_off`) is.
//! The only module of the commander that does I/O.
//!
//! Without estimates (lost, or not yet there) it still answers requests every
//! [`IDLE_WAIT`], observing "no estimate" at the time extrapolated from the last one.

use std::sync::atomic::AtomicBool;
use std::time::Duration;

use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use se3_core::msg::{
    FlightMode, Header, Message, MissionStatus, Mode, OperatorRequest, ProcessKind, RequestKind,
    RequestReply, StateEstimate, Status, TrajectoryUpload,
};
use se3_core::time::TimeBase;
use se3_core::topics::PIPELINE_BUFFER;
use se3_node::context::{NodeContext, NodeError};
use se3_node::ports::{Inlet, InletCounters, Outlet, RateLimit};
use se3_node::scaffold::{self, Scaffold, Stage};
use se3_node::{channel, timing};

use super::config::CommanderConfig;
use super::machine::{
    Commander, CommanderModel, EstimateView, FlightState, Intent, Observation, Refusal, Request,
};
use super::mission::{MissionFile, MissionScript};
use crate::config::ControllerConfig;
use crate::schedule;
use crate::trajectory::Waypoint;

/// Longest sleep without an estimate: requests are answered at least this often.
pub const IDLE_WAIT: Duration = Duration::from_millis(20);

/// An estimate older than this (wall clock) is lost for the commander.
pub const ESTIMATE_STALE: Duration = Duration::from_millis(200);

/// The wire state of a commander state.
pub fn flight_mode(s: FlightState) -> FlightMode {
    match s {
        FlightState::Disarmed => FlightMode::Disarmed,
        FlightState::Armed => FlightMode::Armed,
        FlightState::TakingOff => FlightMode::TakingOff,
        FlightState::Holding => FlightMode::Holding,
        FlightState::Flying => FlightMode::Flying,
        FlightState::Landing => FlightMode::Landing,
        FlightState::Landed => FlightMode::Landed,
        FlightState::Emergency => FlightMode::Emergency,
    }
}

/// The commander's request of an operator's (validated) request.
pub fn request_of(r: &OperatorRequest) -> Result<Request, se3_core::msg::Invalid> {
    let positive = |x: f64| (x > 0.0).then_some(x);
    Ok(match r.request_kind()? {
        RequestKind::Arm => Request::Arm,
        RequestKind::Takeoff => Request::Takeoff {
            height_m: r.height_m,
        },
        RequestKind::Goto => Request::Goto {
            position: r.position_m.into(),
            yaw: (r.has_yaw == 1).then_some(r.yaw_rad),
            speed: positive(r.speed_m_s),
        },
        RequestKind::Waypoints => Request::Waypoints {
            waypoints: r
                .used_waypoints()
                .iter()
                .map(|w| Waypoint {
                    position: w.position_m.into(),
                    yaw: (w.has_yaw == 1).then_some(w.yaw_rad),
                    velocity: None,
                    hold_s: w.hold_s,
                })
                .collect(),
            speed_m_s: positive(r.speed_m_s),
            acceleration_m_s2: positive(r.acceleration_m_s2),
        },
        RequestKind::Hold => Request::Hold,
        RequestKind::Land => Request::Land,
        RequestKind::Disarm => Request::Disarm,
        RequestKind::Estop => Request::Estop,
    })
}

/// The commander's view of an estimate.
pub fn estimate_view(e: &StateEstimate) -> EstimateView {
    let s = e.state();
    let p = e.position_std_m;
    EstimateView {
        position: s.rho,
        velocity: s.r * s.nu,
        yaw: s.r[(1, 0)].atan2(s.r[(0, 0)]),
        position_std_m: p.x.max(p.y).max(p.z),
        initialized: e.usable(),
    }
}

/// The upload of a commander's intent (`t0` on the stack's time base, to the ns).
pub fn upload_of(i: &Intent) -> TrajectoryUpload {
    schedule::to_upload(&schedule::Intent {
        id: i.id,
        t0_ns: (i.t0_s.max(0.0) * 1e9).round() as u64,
        armed: i.armed,
        trajectory: i.trajectory.clone(),
    })
}

struct CommanderStage<S: Service> {
    commander: Commander,
    script: Option<MissionScript>,
    time: TimeBase,
    lockstep: bool,
    server: Server<S, OperatorRequest, (), RequestReply, ()>,
    trajectory_out: Outlet<S, TrajectoryUpload>,
    mission_out: Outlet<S, MissionStatus>,
    status_in: Inlet<S, Status>,
    /// The controller's failsafe ladder is active (from its status).
    controller_failsafe: bool,
    /// The plant's or driver's own failsafe is active (from its status).
    vehicle_failsafe: bool,
    /// The newest estimate: its tick, time and when it arrived (wall clock).
    last: Option<(u64, f64, u64)>,
    last_state: FlightState,
    mission_rate: RateLimit,
    accepted: u64,
    refused: u64,
    requests_rejected: u64,
    intents: u64,
}

impl<S: Service> CommanderStage<S> {
    /// What the commander sees now: `estimate`, or none at the time extrapolated from the
    /// last one; a failsafe as the statuses drained last reported it.
    fn observation(&self, estimate: Option<&StateEstimate>, now_ns: u64) -> Observation {
        let t_s = match (estimate, self.last) {
            (Some(e), _) => self.time.time_s(e.header.tick),
            (None, Some((_, t, at))) => t + now_ns.saturating_sub(at) as f64 * 1e-9,
            (None, None) => 0.0,
        };
        Observation {
            t_s,
            estimate: estimate.map(estimate_view),
            failsafe_active: self.controller_failsafe || self.vehicle_failsafe,
        }
    }

    /// The controller's and the vehicle's failsafes from their statuses.
    fn drain_statuses(&mut self) -> Result<(), NodeError> {
        while let Some(s) = self.status_in.take()? {
            match s.process_kind() {
                Ok(ProcessKind::Controller) => {
                    self.controller_failsafe = matches!(
                        s.mode_kind(),
                        Ok(Mode::Hold | Mode::Descend | Mode::MotorsOff)
                    );
                }
                Ok(ProcessKind::Plant | ProcessKind::Driver) => {
                    self.vehicle_failsafe =
                        matches!(s.mode_kind(), Ok(Mode::Failsafe | Mode::MotorsOff));
                }
                _ => {}
            }
        }
        Ok(())
    }

    fn publish(&mut self, intent: Option<Intent>, tick: u64) -> Result<(), NodeError> {
        if let Some(i) = intent {
            let up = upload_of(&i);
            tracing::info!(
                id = i.id,
                armed = i.armed,
                t0_s = i.t0_s,
                segments = up.n_segments,
                state = %self.commander.state(),
                "new intent"
            );
            self.trajectory_out
                .publish(up, tick, self.time.time_ns(tick))?;
            self.intents += 1;
        }
        Ok(())
    }

    fn decide(
        &mut self,
        req: &Request,
        obs: &Observation,
        tick: u64,
    ) -> Result<Result<(), Refusal>, NodeError> {
        let out = self.commander.request(req, obs);
        if let Some(script) = &mut self.script {
            script.report(obs, &out);
        }
        match out {
            Ok(intent) => {
                self.accepted += 1;
                self.publish(intent, tick)?;
                Ok(Ok(()))
            }
            Err(r) => {
                self.refused += 1;
                tracing::warn!("{} refused: {r}", req.name());
                Ok(Err(r))
            }
        }
    }

    /// Everything of one instant (`estimate`: a new one, or none): the failsafes, the
    /// operator's requests, the mission's next step, the commander's own transitions, the
    /// mission status.
    fn step(
        &mut self,
        estimate: Option<&StateEstimate>,
        tick: u64,
        now_ns: u64,
    ) -> Result<(), NodeError> {
        self.drain_statuses()?;
        let obs = &self.observation(estimate, now_ns);
        while let Some(active) = self
            .server
            .receive()
            .map_err(|e| NodeError::Runtime(format!("operator service: {e:?}")))?
        {
            let msg = *active.payload();
            let reply = match msg.validate().and_then(|()| request_of(&msg)) {
                Err(e) => {
                    self.requests_rejected += 1;
                    tracing::warn!("an invalid operator request was refused: {e}");
                    RequestReply::new(
                        false,
                        flight_mode(self.commander.state()),
                        &format!("invalid request: {e}"),
                    )
                }
                Ok(req) => {
                    tracing::info!(request = req.name(), "operator request");
                    let result = self.decide(&req, obs, tick)?;
                    let state = flight_mode(self.commander.state());
                    match result {
                        Ok(()) => RequestReply::new(true, state, &format!("now {state}")),
                        Err(r) => RequestReply::new(false, state, &r.to_string()),
                    }
                }
            };
            if let Err(e) = active.send_copy(reply) {
                tracing::warn!("the reply to an operator request was lost: {e:?}");
            }
        }
        if let Some(script) = &mut self.script
            && let Some(req) = script.next(&self.commander, obs)
        {
            tracing::info!(request = req.name(), "mission step");
            // A refusal is logged and counted; the script retries or aborts (its policy).
            let _refused = self.decide(&req, obs, tick)?;
        }
        let intent = self.commander.observe(obs);
        self.publish(intent, tick)?;
        let state = self.commander.state();
        let changed = state != self.last_state;
        if changed {
            let t = self.commander.last_transition();
            tracing::info!(
                from = %self.last_state,
                to = %state,
                t_s = obs.t_s,
                cause = t.map_or("", |t| t.cause),
                "flight state"
            );
            self.last_state = state;
        }
        if self.lockstep || changed || self.mission_rate.allow(now_ns).is_some() {
            self.mission_out
                .publish(self.mission_status(), tick, self.time.time_ns(tick))?;
        }
        Ok(())
    }

    fn mission_status(&self) -> MissionStatus {
        MissionStatus {
            state: flight_mode(self.commander.state()).into(),
            armed: u32::from(self.commander.intent().is_some_and(|i| i.armed)),
            trajectory_id: self.commander.intent().map_or(0, |i| i.id),
            accepted: self.accepted,
            refused: self.refused,
            ..Default::default()
        }
    }
}

impl<S: Service> Stage<S> for CommanderStage<S> {
    type Input = StateEstimate;

    fn upstream(&self) -> &'static str {
        "se3-estimator (estimate)"
    }

    fn wait_timeout(&self) -> Duration {
        IDLE_WAIT
    }

    fn on_input(
        &mut self,
        est: &StateEstimate,
        received_ns: u64,
        _sc: &mut Scaffold<S>,
    ) -> Result<Option<Header>, NodeError> {
        let k = est.header.tick;
        if self.last.is_some_and(|(last, _, _)| k <= last) {
            return Ok(None);
        }
        self.last = Some((k, self.time.time_s(k), received_ns));
        self.step(Some(est), k, received_ns)?;
        Ok(None)
    }

    /// Without a fresh estimate: requests are still answered, the estimate observed lost.
    fn after_inputs(&mut self, now_ns: u64, _sc: &mut Scaffold<S>) -> Result<(), NodeError> {
        let stale = self
            .last
            .is_none_or(|(_, _, at)| now_ns.saturating_sub(at) > ESTIMATE_STALE.as_nanos() as u64);
        if stale && !self.lockstep {
            let tick = self.last.map_or(0, |(k, _, _)| k);
            self.step(None, tick, now_ns)?;
        }
        Ok(())
    }

    fn report(&self, c: &InletCounters, s: &mut Status) {
        scaffold::report_input(s, c, 0, 0);
        s.received += self.accepted + self.refused;
        s.rejected += self.requests_rejected;
        s.published = self.intents;
    }

    fn summary(&self) -> String {
        format!(
            ", state {}, intents {}, requests accepted {}, refused {}, invalid {}",
            self.commander.state(),
            self.intents,
            self.accepted,
            self.refused,
            self.requests_rejected
        )
    }
}

/// Runs the commander node until `shutdown` is set.
pub fn run<S: Service>(ctx: &NodeContext, shutdown: &AtomicBool) -> Result<(), NodeError>
where
    iceoryx2::port::listener::Listener<S>: FileDescriptorBased,
{
    let config_error = |e: crate::ConfigError| NodeError::Config(e.to_string());
    let cc: ControllerConfig = ctx.config.section("controller")?;
    let params = ctx
        .config
        .section::<CommanderConfig>("commander")?
        .validate()
        .map_err(config_error)?;
    let model = CommanderModel::from_controller(&cc).map_err(config_error)?;
    let commander = Commander::new(params, model).map_err(config_error)?;
    let script = match ctx.config.section::<Option<MissionFile>>("mission")? {
        Some(file) => Some(MissionScript::new(file.validate().map_err(config_error)?)),
        None => None,
    };
    let scaffold = Scaffold::<S>::new(ctx, ProcessKind::Commander)?;
    let operator = channel::open_operator(&scaffold.node, ctx.instance())?;
    let server = operator.server_builder().create().map_err(|e| {
        NodeError::Runtime(format!(
            "cannot serve the operator service: {e:?} (another commander on this instance?)"
        ))
    })?;
    let trajectory_out = scaffold.outlet::<TrajectoryUpload>()?;
    let mission_out = scaffold.outlet::<MissionStatus>()?;
    let status_in = scaffold
        .channel::<Status>()?
        .polled_inlet(Status::TOPIC.qos().max_buffer_size)?;
    let estimate_in = scaffold.pipeline_inlet::<StateEstimate>(PIPELINE_BUFFER)?;
    let timing = timing::PipelineTiming::new(ctx, "commander")?;
    let lockstep = ctx.clock == se3_core::msg::ClockMode::Lockstep;
    tracing::info!(
        instance = ctx.instance(),
        mission = script.is_some(),
        clock = %ctx.clock,
        "se3-commander ready: estimate + operator -> trajectory, mission"
    );
    let stage = CommanderStage {
        last_state: commander.state(),
        commander,
        script,
        time: ctx.time,
        lockstep,
        server,
        trajectory_out,
        mission_out,
        status_in,
        controller_failsafe: false,
        vehicle_failsafe: false,
        last: None,
        mission_rate: RateLimit::new(ctx.stack.status_period.as_nanos() as u64),
        accepted: 0,
        refused: 0,
        requests_rejected: 0,
        intents: 0,
    };
    scaffold::run_stage(ctx, scaffold, estimate_in, stage, timing, shutdown)
}
