//! A mission file and the script that flies it through the commander.
//!
//! ```toml
//! takeoff_height_m = 1.5
//! speed_m_s = 1.0               # optional: the commander's speed_m_s
//! acceleration_m_s2 = 1.0       # optional: the commander's acceleration_m_s2
//! land = true                   # default true
//! arm_after_s = 0.5             # default 0.5: let the estimator converge first
//! max_attempts = 3              # default 3: attempts per step before the mission aborts
//! retry_after_s = 1.0           # default 1: between two attempts
//!
//! [[waypoints]]
//! position_m = [2.0, 0.0, -1.5] # NED, m (world frame)
//! yaw_rad = 0.0                 # optional: free
//! hold_s = 0.0                  # default 0
//! # velocity_m_s = [0.5, 0.0, 0.0]   optional, not on the last waypoint
//! ```
//!
//! The file is parsed strictly (`toml::from_str::<MissionFile>`, unknown keys refused) and
//! validated into a [`Mission`] (errors name the key). A [`MissionScript`] then issues one
//! request at a time, each when the previous one has completed:
//!
//! | step | issued | completed when the commander is |
//! |---|---|---|
//! | arm | `arm_after_s` after the script's first observation | `armed` |
//! | takeoff | at once | `holding` (after `taking_off`) |
//! | waypoints (if any) | at once | `holding` (after `flying`) |
//! | land (if `land`) | at once | `disarmed` (`landed` without `disarm_on_landing`) |
//!
//! **Retry policy.** The caller passes each request to [`crate::commander::Commander::request`]
//! and its outcome to [`MissionScript::report`]. A refused step is recorded (a
//! [`MissionEvent::Refused`] with the commander's reason) and issued again `retry_after_s`
//! later, at most `max_attempts` times in all; then the mission aborts: airborne (taking off,
//! holding, flying) it asks for `Land` once, armed on the ground for `Disarm`, otherwise for
//! nothing. A state the mission did not lead to (a landing after an estimate loss, an
//! emergency stop, an operator's disarm or re-plan — another intent while a step flies) aborts
//! it without a request: the commander's own transition stands. An outcome not reported by the
//! next call is taken from the commander's state (accepted if it is in the step's state).

use serde::{Deserialize, Serialize};

use crate::commander::machine::{Commander, FlightState, Intent, Observation, Refusal, Request};
use crate::trajectory::min_snap::Waypoint;
use crate::trajectory::polynomial::MAX_SEGMENTS;
use crate::validate::{ConfigError, fmt_vec, validate_positive};

fn default_true() -> bool {
    true
}
fn default_arm_after_s() -> f64 {
    0.5
}
fn default_max_attempts() -> u32 {
    3
}
fn default_retry_after_s() -> f64 {
    1.0
}

/// A mission file, as written (see the module doc).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MissionFile {
    /// Take-off height above the ground, m (required).
    pub takeoff_height_m: f64,
    /// The waypoints, in order (default none: take off and land).
    #[serde(default)]
    pub waypoints: Vec<MissionWaypoint>,
    /// Peak speed of every move, m/s (default: the commander's `speed_m_s`).
    #[serde(default)]
    pub speed_m_s: Option<f64>,
    /// Peak acceleration of every move, m/s² (default: the commander's `acceleration_m_s2`).
    #[serde(default)]
    pub acceleration_m_s2: Option<f64>,
    /// Land at the end (default true); otherwise the mission ends holding at the last waypoint.
    #[serde(default = "default_true")]
    pub land: bool,
    /// Delay from the script's first observation to the arm request, s (default 0.5).
    #[serde(default = "default_arm_after_s")]
    pub arm_after_s: f64,
    /// Attempts per step before the mission aborts (default 3).
    #[serde(default = "default_max_attempts")]
    pub max_attempts: u32,
    /// Time between two attempts of a refused step, s (default 1).
    #[serde(default = "default_retry_after_s")]
    pub retry_after_s: f64,
}

/// One `[[waypoints]]` entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MissionWaypoint {
    /// NED, m.
    pub position_m: [f64; 3],
    /// Heading there, rad (default: free).
    #[serde(default)]
    pub yaw_rad: Option<f64>,
    /// Time standing still there, s (default 0).
    #[serde(default)]
    pub hold_s: f64,
    /// Velocity there, NED, m/s (default: free; not on the last waypoint, not with a hold).
    #[serde(default)]
    pub velocity_m_s: Option<[f64; 3]>,
}

/// A validated mission.
#[derive(Clone, Debug, PartialEq)]
pub struct Mission {
    pub takeoff_height_m: f64,
    pub waypoints: Vec<Waypoint>,
    pub speed_m_s: Option<f64>,
    pub acceleration_m_s2: Option<f64>,
    pub land: bool,
    pub arm_after_s: f64,
    pub max_attempts: u32,
    pub retry_after_s: f64,
}

fn finite3(field: String, v: [f64; 3]) -> Result<nalgebra::Vector3<f64>, ConfigError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(v.into())
    } else {
        Err(ConfigError::NotFinite {
            field,
            value: fmt_vec(&v),
        })
    }
}

impl MissionFile {
    /// Checks every key; the commander checks the rest (heights, the plan, feasibility).
    pub fn validate(&self) -> Result<Mission, ConfigError> {
        let invalid = |field: String, message: String| ConfigError::Invalid { field, message };
        let takeoff_height_m = validate_positive("takeoff_height_m", self.takeoff_height_m)?;
        let optional =
            |field: &str, v: Option<f64>| v.map(|x| validate_positive(field, x)).transpose();
        let speed_m_s = optional("speed_m_s", self.speed_m_s)?;
        let acceleration_m_s2 = optional("acceleration_m_s2", self.acceleration_m_s2)?;
        let a = self.arm_after_s;
        if !(a.is_finite() && (0.0..=3600.0).contains(&a)) {
            return Err(invalid(
                "arm_after_s".into(),
                format!("must be in [0, 3600] s, got {a}"),
            ));
        }
        if self.max_attempts == 0 {
            return Err(invalid(
                "max_attempts".into(),
                "must be at least 1, got 0".into(),
            ));
        }
        let retry_after_s = validate_positive("retry_after_s", self.retry_after_s)?;
        let mut waypoints = Vec::with_capacity(self.waypoints.len());
        let n = self.waypoints.len();
        for (i, w) in self.waypoints.iter().enumerate() {
            let field = |key: &str| format!("waypoints[{i}].{key}");
            if let Some(y) = w.yaw_rad
                && !y.is_finite()
            {
                return Err(ConfigError::NotFinite {
                    field: field("yaw_rad"),
                    value: y.to_string(),
                });
            }
            if !(w.hold_s.is_finite() && w.hold_s >= 0.0) {
                return Err(invalid(
                    field("hold_s"),
                    format!("must be finite and not negative, got {}", w.hold_s),
                ));
            }
            let velocity = w
                .velocity_m_s
                .map(|v| finite3(field("velocity_m_s"), v))
                .transpose()?;
            if velocity.is_some() && i + 1 == n {
                return Err(invalid(
                    field("velocity_m_s"),
                    "is not allowed on the last waypoint: the flight ends at rest there".into(),
                ));
            }
            if velocity.is_some() && w.hold_s > 0.0 {
                return Err(invalid(
                    field("velocity_m_s"),
                    "is not allowed with a hold (the vehicle stands still there)".into(),
                ));
            }
            waypoints.push(Waypoint {
                position: finite3(field("position_m"), w.position_m)?,
                yaw: w.yaw_rad,
                velocity,
                hold_s: w.hold_s,
            });
        }
        let segments = n + self.waypoints.iter().filter(|w| w.hold_s > 0.0).count();
        if segments > MAX_SEGMENTS {
            return Err(invalid(
                "waypoints".into(),
                format!(
                    "need {segments} segments (a move per waypoint and one per hold), at most \
                     {MAX_SEGMENTS} fit: split the mission"
                ),
            ));
        }
        Ok(Mission {
            takeoff_height_m,
            waypoints,
            speed_m_s,
            acceleration_m_s2,
            land: self.land,
            arm_after_s: a,
            max_attempts: self.max_attempts,
            retry_after_s,
        })
    }
}

/// A step of the mission.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MissionStep {
    Arm,
    Takeoff,
    Waypoints,
    Land,
}

impl MissionStep {
    pub fn as_str(self) -> &'static str {
        match self {
            MissionStep::Arm => "arm",
            MissionStep::Takeoff => "takeoff",
            MissionStep::Waypoints => "waypoints",
            MissionStep::Land => "land",
        }
    }
}

/// Where the mission is.
#[derive(Clone, Debug, PartialEq)]
pub enum MissionStatus {
    /// At this step: its request to issue (again), or its completion to wait for.
    Running(MissionStep),
    /// Every step completed.
    Completed,
    /// Aborted: the abort request (if any) is issued by the next call.
    Aborting { reason: String },
    /// Aborted; nothing more is issued.
    Aborted { reason: String },
}

/// What happened, in order (times are observation times, s).
#[derive(Clone, Debug, PartialEq)]
pub enum MissionEvent {
    Issued {
        step: MissionStep,
        attempt: u32,
        t_s: f64,
    },
    Refused {
        step: MissionStep,
        attempt: u32,
        t_s: f64,
        reason: String,
    },
    Completed {
        step: MissionStep,
        t_s: f64,
    },
    Aborted {
        t_s: f64,
        reason: String,
        request: Option<&'static str>,
    },
    Finished {
        t_s: f64,
    },
}

/// Flies a [`Mission`] through a [`Commander`] (see the module doc).
#[derive(Clone, Debug)]
pub struct MissionScript {
    mission: Mission,
    status: MissionStatus,
    started_s: Option<f64>,
    /// The request of this step is out, its outcome not reported yet.
    pending: bool,
    /// This step's request was accepted: waiting for its completion (with the intent it made).
    accepted: Option<Option<u64>>,
    attempts: u32,
    retry_at_s: f64,
    events: Vec<MissionEvent>,
}

impl MissionScript {
    pub fn new(mission: Mission) -> Self {
        Self {
            mission,
            status: MissionStatus::Running(MissionStep::Arm),
            started_s: None,
            pending: false,
            accepted: None,
            attempts: 0,
            retry_at_s: f64::NEG_INFINITY,
            events: Vec::new(),
        }
    }

    pub fn mission(&self) -> &Mission {
        &self.mission
    }

    pub fn status(&self) -> &MissionStatus {
        &self.status
    }

    /// Everything that happened, in order.
    pub fn events(&self) -> &[MissionEvent] {
        &self.events
    }

    /// Completed or aborted: nothing more to issue.
    pub fn finished(&self) -> bool {
        matches!(
            self.status,
            MissionStatus::Completed | MissionStatus::Aborted { .. }
        )
    }

    /// The next request, if one is due: call on every observation, pass the request to
    /// [`Commander::request`] and its outcome to [`MissionScript::report`].
    pub fn next(&mut self, commander: &Commander, obs: &Observation) -> Option<Request> {
        let t = obs.t_s;
        if !t.is_finite() {
            return None;
        }
        let started = *self.started_s.get_or_insert(t);
        if self.pending {
            // No outcome reported: take it from the state.
            let state = commander.state();
            let result = match &self.status {
                MissionStatus::Running(step) if accepted_states(*step).contains(&state) => Ok(()),
                _ => Err(format!(
                    "the outcome was not reported and the commander is {state}"
                )),
            };
            self.settle(t, result, commander.intent().map(|i| i.id));
        }
        let step = match self.status.clone() {
            MissionStatus::Running(step) => step,
            MissionStatus::Aborting { reason } => return self.abort_request(commander, t, reason),
            MissionStatus::Completed | MissionStatus::Aborted { .. } => return None,
        };
        if let Some(intent_id) = self.accepted {
            let state = commander.state();
            let done = match step {
                MissionStep::Arm => state == FlightState::Armed,
                MissionStep::Takeoff | MissionStep::Waypoints => state == FlightState::Holding,
                MissionStep::Land => {
                    state == FlightState::Disarmed
                        || (state == FlightState::Landed && !commander.params().disarm_on_landing)
                }
            };
            if !done && !waiting_states(step).contains(&state) {
                return self.abort(
                    t,
                    format!(
                        "the commander left the mission during {}: it is {state}",
                        step.as_str()
                    ),
                );
            }
            let replaced = matches!(step, MissionStep::Takeoff | MissionStep::Waypoints)
                && intent_id.is_some()
                && commander.intent().map(|i| i.id) != intent_id;
            if replaced {
                return self.abort(
                    t,
                    format!(
                        "another request replaced the {} reference (the commander is {state})",
                        step.as_str()
                    ),
                );
            }
            if !done {
                return None;
            }
            self.events.push(MissionEvent::Completed { step, t_s: t });
            match self.step_after(step) {
                Some(next) => {
                    self.status = MissionStatus::Running(next);
                    self.accepted = None;
                    self.attempts = 0;
                    self.retry_at_s = f64::NEG_INFINITY;
                }
                None => {
                    self.status = MissionStatus::Completed;
                    self.events.push(MissionEvent::Finished { t_s: t });
                    return None;
                }
            }
        }
        let MissionStatus::Running(step) = self.status else {
            return None;
        };
        if t < self.retry_at_s
            || (step == MissionStep::Arm && t < started + self.mission.arm_after_s)
        {
            return None;
        }
        self.pending = true;
        self.attempts += 1;
        self.events.push(MissionEvent::Issued {
            step,
            attempt: self.attempts,
            t_s: t,
        });
        Some(self.request_of(step))
    }

    /// The outcome of the request the last [`MissionScript::next`] returned.
    pub fn report(&mut self, obs: &Observation, result: &Result<Option<Intent>, Refusal>) {
        if !self.pending {
            return;
        }
        let (result, id) = match result {
            Ok(intent) => (Ok(()), intent.as_ref().map(|i| i.id)),
            Err(refusal) => (Err(refusal.to_string()), None),
        };
        self.settle(obs.t_s, result, id);
    }

    /// Records an outcome: accepted (waiting for completion, with the intent made) or
    /// refused (retry later, or abort after `max_attempts`).
    fn settle(&mut self, t: f64, result: Result<(), String>, intent_id: Option<u64>) {
        self.pending = false;
        let MissionStatus::Running(step) = self.status else {
            return;
        };
        match result {
            Ok(()) => self.accepted = Some(intent_id),
            Err(reason) => {
                self.events.push(MissionEvent::Refused {
                    step,
                    attempt: self.attempts,
                    t_s: t,
                    reason: reason.clone(),
                });
                if self.attempts >= self.mission.max_attempts {
                    self.status = MissionStatus::Aborting {
                        reason: format!(
                            "{} refused {} times, last: {reason}",
                            step.as_str(),
                            self.attempts
                        ),
                    };
                } else {
                    self.retry_at_s = t + self.mission.retry_after_s;
                }
            }
        }
    }

    /// Aborts without a request (the commander's own transition stands).
    fn abort(&mut self, t: f64, reason: String) -> Option<Request> {
        self.events.push(MissionEvent::Aborted {
            t_s: t,
            reason: reason.clone(),
            request: None,
        });
        self.status = MissionStatus::Aborted { reason };
        None
    }

    /// The abort: `Land` airborne, `Disarm` armed on the ground, nothing otherwise.
    fn abort_request(&mut self, commander: &Commander, t: f64, reason: String) -> Option<Request> {
        let request = match commander.state() {
            FlightState::TakingOff | FlightState::Holding | FlightState::Flying => {
                Some(Request::Land)
            }
            FlightState::Armed | FlightState::Landed => Some(Request::Disarm),
            _ => None,
        };
        self.events.push(MissionEvent::Aborted {
            t_s: t,
            reason: reason.clone(),
            request: request.as_ref().map(Request::name),
        });
        self.status = MissionStatus::Aborted { reason };
        request
    }

    fn step_after(&self, step: MissionStep) -> Option<MissionStep> {
        let m = &self.mission;
        match step {
            MissionStep::Arm => Some(MissionStep::Takeoff),
            MissionStep::Takeoff if !m.waypoints.is_empty() => Some(MissionStep::Waypoints),
            MissionStep::Takeoff | MissionStep::Waypoints if m.land => Some(MissionStep::Land),
            _ => None,
        }
    }

    fn request_of(&self, step: MissionStep) -> Request {
        let m = &self.mission;
        match step {
            MissionStep::Arm => Request::Arm,
            MissionStep::Takeoff => Request::Takeoff {
                height_m: m.takeoff_height_m,
            },
            MissionStep::Waypoints => Request::Waypoints {
                waypoints: m.waypoints.clone(),
                speed_m_s: m.speed_m_s,
                acceleration_m_s2: m.acceleration_m_s2,
            },
            MissionStep::Land => Request::Land,
        }
    }
}

/// The states a step's request leads to when it is accepted.
fn accepted_states(step: MissionStep) -> &'static [FlightState] {
    match step {
        MissionStep::Arm => &[FlightState::Armed],
        MissionStep::Takeoff => &[FlightState::TakingOff],
        MissionStep::Waypoints => &[FlightState::Flying],
        MissionStep::Land => &[
            FlightState::Landing,
            FlightState::Landed,
            FlightState::Disarmed,
        ],
    }
}

/// The states a step passes through between its acceptance and its completion.
fn waiting_states(step: MissionStep) -> &'static [FlightState] {
    match step {
        MissionStep::Arm => &[],
        MissionStep::Takeoff => &[FlightState::TakingOff],
        MissionStep::Waypoints => &[FlightState::Flying],
        MissionStep::Land => &[FlightState::Landing, FlightState::Landed],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::commander::flight::{DT, PerfectFlight, commander};
    use crate::flat_output::Trajectory;
    use nalgebra::Vector3;

    /// `config/missions/square.toml` (a directory of its own: every `config/*.toml` is a scenario).
    const SHIPPED: &str = include_str!("../../../config/missions/square.toml");

    fn parse(text: &str) -> Result<Mission, String> {
        toml::from_str::<MissionFile>(text)
            .map_err(|e| e.to_string())
            .and_then(|f| f.validate().map_err(|e| e.to_string()))
    }

    /// A flight of `script` through `cmd` with a perfectly tracking vehicle: every state the
    /// commander passes through (in order, without repeats), and the end time.
    struct Run {
        states: Vec<FlightState>,
        t: f64,
    }

    fn fly(
        script: &mut MissionScript,
        cmd: &mut Commander,
        fl: &mut PerfectFlight,
        report: bool,
        max_s: f64,
        mut each: impl FnMut(f64, &Commander, &mut PerfectFlight),
    ) -> Run {
        let mut run = Run {
            states: vec![cmd.state()],
            t: 0.0,
        };
        while run.t < max_s {
            run.t += DT;
            each(run.t, cmd, fl);
            let obs = fl.observe(run.t);
            let intent = cmd.observe(&obs);
            fl.push(intent);
            let mut record = |cmd: &Commander| {
                if run.states.last() != Some(&cmd.state()) {
                    run.states.push(cmd.state());
                }
            };
            record(cmd);
            if let Some(request) = script.next(cmd, &obs) {
                let out = cmd.request(&request, &obs);
                if report {
                    script.report(&obs, &out);
                }
                if let Ok(intent) = out {
                    fl.push(intent);
                }
            }
            record(cmd);
            if script.finished() && cmd.state() == FlightState::Disarmed {
                break;
            }
        }
        run
    }

    #[test]
    fn the_shipped_mission_is_a_takeoff_a_two_metre_square_and_a_landing() {
        let m = parse(SHIPPED).expect("config/missions/square.toml is valid");
        assert_eq!(m.takeoff_height_m, 1.5);
        assert!(m.land && m.arm_after_s == 0.5 && m.max_attempts == 3);
        let corners: Vec<[f64; 2]> = m
            .waypoints
            .iter()
            .map(|w| [w.position.x, w.position.y])
            .collect();
        assert_eq!(corners, [[2.0, 0.0], [2.0, 2.0], [0.0, 2.0], [0.0, 0.0]]);
        assert!(m.waypoints.iter().all(|w| w.position.z == -1.5));
    }

    #[test]
    fn the_whole_mission_flies_through_every_state_passes_every_waypoint_and_ends_on_the_ground() {
        let mission = parse(SHIPPED).expect("valid");
        let mut script = MissionScript::new(mission.clone());
        let mut cmd = commander();
        let mut fl = PerfectFlight::new(Vector3::zeros());
        let mut nearest = vec![f64::INFINITY; mission.waypoints.len()];
        let mut highest = 0.0_f64;
        let run = fly(&mut script, &mut cmd, &mut fl, true, 120.0, |t, _, fl| {
            let p = fl.estimate(t).position;
            for (n, w) in nearest.iter_mut().zip(&mission.waypoints) {
                *n = n.min((p - w.position).norm());
            }
            highest = highest.max(-p.z);
        });
        use FlightState as S;
        assert_eq!(
            run.states,
            [
                S::Disarmed,
                S::Armed,
                S::TakingOff,
                S::Holding,
                S::Flying,
                S::Holding,
                S::Landing,
                S::Landed,
                S::Disarmed
            ]
        );
        assert_eq!(script.status(), &MissionStatus::Completed);
        assert!(
            !script
                .events()
                .iter()
                .any(|e| matches!(e, MissionEvent::Refused { .. })),
            "{:?}",
            script.events()
        );
        // Every waypoint: within a step's travel of the samples, and exactly at its joint.
        eprintln!(
            "nearest samples to the waypoints: {nearest:?} m; mission {:.1} s",
            run.t
        );
        assert!(nearest.iter().all(|d| *d < 1.5e-3), "{nearest:?}");
        let flying = fl
            .intents
            .iter()
            .find(|i| i.trajectory.segments().len() >= mission.waypoints.len())
            .expect("the waypoint intent")
            .clone();
        let mut joints = flying.trajectory.joint_times().skip(1);
        for w in &mission.waypoints {
            let at = joints.next().expect("a joint per move");
            let f = flying.trajectory.flat_output(at);
            assert!((f.rho[0] - w.position).norm() < 1e-9, "{w:?}");
            if let Some(y) = w.yaw {
                assert!((f.psi[0] - y).abs() < 1e-9);
            }
            if w.hold_s > 0.0 {
                joints.next();
            }
        }
        assert!((highest - 1.5).abs() < 1e-9, "{highest}");
        // On the ground, at rest, disarmed.
        let end = fl.estimate(run.t);
        assert!(
            (end.position - Vector3::zeros()).norm() < 1e-9,
            "{:?}",
            end.position
        );
        assert_eq!(end.velocity, Vector3::zeros());
        assert!(fl.intents.last().is_some_and(|i| !i.armed));
        // Consecutive intents start where the one before is at their t0.
        for pair in fl.intents.windows(2) {
            if pair[0].armed && pair[1].armed {
                let (a, b) = (
                    pair[0].trajectory.flat_output(pair[1].t0_s),
                    pair[1].trajectory.flat_output(pair[1].t0_s),
                );
                assert!(
                    (a.rho[0] - b.rho[0]).norm() < 1e-12 && (a.rho[1] - b.rho[1]).norm() < 1e-12
                );
            }
        }
    }

    #[test]
    fn an_unreported_outcome_is_taken_from_the_commanders_state() {
        let mission = parse("takeoff_height_m = 1.0\narm_after_s = 0.0\n").expect("valid");
        let mut script = MissionScript::new(mission);
        let mut cmd = commander();
        let mut fl = PerfectFlight::new(Vector3::zeros());
        let run = fly(&mut script, &mut cmd, &mut fl, false, 60.0, |_, _, _| {});
        assert_eq!(script.status(), &MissionStatus::Completed);
        assert_eq!(run.states.last(), Some(&FlightState::Disarmed));
        assert_eq!(run.states.len(), 7, "no waypoints: {:?}", run.states);
    }

    #[test]
    fn a_refused_step_is_retried_and_after_the_last_attempt_the_mission_lands() {
        // Arm: refused while the estimate converges, accepted at the retry. Waypoints: far too
        // fast, refused three times, then the mission aborts to a landing.
        let text = "takeoff_height_m = 1.0\nspeed_m_s = 100.0\n\
                    [[waypoints]]\nposition_m = [100.0, 0.0, -1.0]\n";
        let mut script = MissionScript::new(parse(text).expect("valid"));
        let mut cmd = commander();
        let mut fl = PerfectFlight::new(Vector3::zeros());
        fl.std_m = 0.5;
        let run = fly(&mut script, &mut cmd, &mut fl, true, 120.0, |t, _, fl| {
            if t > 1.0 {
                fl.std_m = 0.05;
            }
        });
        let refused: Vec<(MissionStep, u32, f64)> = script
            .events()
            .iter()
            .filter_map(|e| match e {
                MissionEvent::Refused {
                    step, attempt, t_s, ..
                } => Some((*step, *attempt, *t_s)),
                _ => None,
            })
            .collect();
        assert_eq!(refused.len(), 4, "{refused:?}");
        assert_eq!((refused[0].0, refused[0].1), (MissionStep::Arm, 1));
        assert!(refused[1..].iter().map(|r| r.1).eq(1..=3));
        assert!(refused[1..].iter().all(|r| r.0 == MissionStep::Waypoints));
        // One retry interval apart.
        assert!((refused[2].2 - refused[1].2 - 1.0).abs() < 1.5 * DT);
        let MissionStatus::Aborted { reason } = script.status() else {
            panic!("{:?}", script.status());
        };
        assert!(
            reason.starts_with("waypoints refused 3 times, last: waypoints refused: the trajectory is infeasible: speed"),
            "{reason}"
        );
        assert!(matches!(
            script.events().last(),
            Some(MissionEvent::Aborted {
                request: Some("land"),
                ..
            })
        ));
        use FlightState as S;
        assert_eq!(
            run.states,
            [
                S::Disarmed,
                S::Armed,
                S::TakingOff,
                S::Holding,
                S::Landing,
                S::Landed,
                S::Disarmed
            ]
        );
    }

    #[test]
    fn a_landing_after_an_estimate_loss_aborts_the_mission_without_a_request() {
        let mut script = MissionScript::new(parse(SHIPPED).expect("valid"));
        let mut cmd = commander();
        let mut fl = PerfectFlight::new(Vector3::zeros());
        let mut lost_at = None;
        let run = fly(&mut script, &mut cmd, &mut fl, true, 120.0, |t, cmd, fl| {
            if cmd.state() == FlightState::Flying && lost_at.is_none() {
                lost_at = Some(t + 2.0);
            }
            fl.lost = lost_at.is_some_and(|at| t > at && t < at + 0.3);
        });
        let MissionStatus::Aborted { reason } = script.status() else {
            panic!("{:?}", script.status());
        };
        assert_eq!(
            reason,
            "the commander left the mission during waypoints: it is landing"
        );
        assert!(matches!(
            script.events().last(),
            Some(MissionEvent::Aborted { request: None, .. })
        ));
        assert_eq!(run.states.last(), Some(&FlightState::Disarmed));
        assert!(!run.states.contains(&FlightState::Emergency));
    }

    #[test]
    fn bad_mission_files_are_refused_with_the_key_named() {
        let wp = "[[waypoints]]\nposition_m = [1.0, 0.0, -1.0]\n";
        for (text, start) in [
            ("", "missing field `takeoff_height_m`"),
            (
                "takeoff_height_m = 1.0\nland_now = true\n",
                "unknown field `land_now`",
            ),
            (
                "takeoff_height_m = -1.0\n",
                "takeoff_height_m must be positive, got -1",
            ),
            (
                "takeoff_height_m = 1.0\nspeed_m_s = 0.0\n",
                "speed_m_s must be positive",
            ),
            (
                "takeoff_height_m = 1.0\narm_after_s = -1.0\n",
                "arm_after_s must be in [0, 3600] s",
            ),
            (
                "takeoff_height_m = 1.0\nmax_attempts = 0\n",
                "max_attempts must be at least 1",
            ),
            (
                "takeoff_height_m = 1.0\n[[waypoints]]\nposition_m = [1.0, nan, -1.0]\n",
                "waypoints[0].position_m must be finite, got [1, NaN, -1]",
            ),
            (
                &format!("takeoff_height_m = 1.0\n{wp}hold_s = -2.0\n"),
                "waypoints[0].hold_s must be finite and not negative",
            ),
            (
                &format!("takeoff_height_m = 1.0\n{wp}{wp}velocity_m_s = [1.0, 0.0, 0.0]\n"),
                "waypoints[1].velocity_m_s is not allowed on the last waypoint",
            ),
            (
                &format!(
                    "takeoff_height_m = 1.0\n{wp}velocity_m_s = [1.0, 0.0, 0.0]\nhold_s = 1.0\n{wp}"
                ),
                "waypoints[0].velocity_m_s is not allowed with a hold",
            ),
            (
                &format!(
                    "takeoff_height_m = 1.0\n{}",
                    format!("{wp}hold_s = 1.0\n").repeat(17)
                ),
                "waypoints need 34 segments",
            ),
        ] {
            let err = parse(text).expect_err(text);
            assert!(err.contains(start), "{text}: {err}");
        }
    }
}
