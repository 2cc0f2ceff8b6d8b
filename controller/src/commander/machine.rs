//! The flight state machine: [`Commander::request`] validates an operator's (or a mission's)
//! [`Request`] against the state and its preconditions, [`Commander::observe`] makes the
//! autonomous transitions; both return the new [`Intent`] when the reference changes. The
//! states, the transitions and their preconditions are tabulated in [`crate::commander`].

use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

use crate::commander::config::CommanderParams;
use crate::commander::plan;
use crate::config::ControllerConfig;
use crate::flat_output::{FlatOutput, Trajectory};
use crate::trajectory::feasibility::{
    FeasibilityError, FeasibilityReport, Limit, Limits, RotorLimits, check_trajectory,
};
use crate::trajectory::min_snap::{MinSnapError, Waypoint};
use crate::trajectory::polynomial::PiecewisePolynomial;
use crate::validate::{ConfigError, fmt_vec, validate_positive, validate_spd};

/// The states of the flight.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FlightState {
    /// Zero thrust at the actuators (the start).
    Disarmed,
    /// On the ground, armed: a constant reference where the vehicle stands.
    Armed,
    /// Flying the take-off reference.
    TakingOff,
    /// Airborne, the reference ends (or has ended) at rest.
    Holding,
    /// Flying a goto or waypoint reference.
    Flying,
    /// Flying the landing reference (and waiting for touch-down after its end).
    Landing,
    /// Touched down, still armed.
    Landed,
    /// Emergency stop: zero thrust, latched until `Disarm` at rest.
    Emergency,
}

impl FlightState {
    /// Every state, in the order of a flight.
    pub const ALL: [FlightState; 8] = [
        FlightState::Disarmed,
        FlightState::Armed,
        FlightState::TakingOff,
        FlightState::Holding,
        FlightState::Flying,
        FlightState::Landing,
        FlightState::Landed,
        FlightState::Emergency,
    ];

    /// `snake_case` name, as in messages and logs.
    pub fn as_str(self) -> &'static str {
        match self {
            FlightState::Disarmed => "disarmed",
            FlightState::Armed => "armed",
            FlightState::TakingOff => "taking_off",
            FlightState::Holding => "holding",
            FlightState::Flying => "flying",
            FlightState::Landing => "landing",
            FlightState::Landed => "landed",
            FlightState::Emergency => "emergency",
        }
    }

    /// In the air: taking off, holding, flying or landing.
    pub fn airborne(self) -> bool {
        matches!(
            self,
            FlightState::TakingOff
                | FlightState::Holding
                | FlightState::Flying
                | FlightState::Landing
        )
    }
}

impl std::fmt::Display for FlightState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What the operator (or a mission) asks for.
#[derive(Clone, Debug, PartialEq)]
pub enum Request {
    /// Constant reference where the vehicle stands; motors on.
    Arm,
    /// Straight up to `height_m` above the ground (m, in `(0, max_takeoff_height_m]`).
    Takeoff { height_m: f64 },
    /// To `position` (NED, m), optionally turning to `yaw` (rad), at a peak speed `speed` (m/s;
    /// default `speed_m_s`).
    Goto {
        position: Vector3<f64>,
        yaw: Option<f64>,
        speed: Option<f64>,
    },
    /// Through `waypoints` (the last one without a velocity: every reference ends at rest),
    /// each move at the peak speed and acceleration given (defaults `speed_m_s`,
    /// `acceleration_m_s2`).
    Waypoints {
        waypoints: Vec<Waypoint>,
        speed_m_s: Option<f64>,
        acceleration_m_s2: Option<f64>,
    },
    /// Stop where the braking rule says.
    Hold,
    /// Stop if moving, then straight down to the ground.
    Land,
    /// Motors off, on the ground (or leaving an emergency at rest).
    Disarm,
    /// Emergency stop: zero thrust at once, latched.
    Estop,
}

impl Request {
    /// Its name in messages.
    pub fn name(&self) -> &'static str {
        match self {
            Request::Arm => "arm",
            Request::Takeoff { .. } => "takeoff",
            Request::Goto { .. } => "goto",
            Request::Waypoints { .. } => "waypoints",
            Request::Hold => "hold",
            Request::Land => "land",
            Request::Disarm => "disarm",
            Request::Estop => "estop",
        }
    }
}

/// The estimator's output, as the commander needs it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EstimateView {
    /// NED, m.
    pub position: Vector3<f64>,
    /// NED, m/s.
    pub velocity: Vector3<f64>,
    /// Heading, rad.
    pub yaw: f64,
    /// Standard deviation of the position (largest axis), m.
    pub position_std_m: f64,
    /// The estimator has initialised (otherwise the rest is not to be used).
    pub initialized: bool,
}

/// What the commander sees at one instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    /// Time of the estimate, s (the stack's time base).
    pub t_s: f64,
    /// `None`: stale or lost.
    pub estimate: Option<EstimateView>,
    /// The controller's failsafe ladder is active.
    pub failsafe_active: bool,
}

/// What the controller must fly from `t0_s` on: the newest intent replaces every earlier one
/// (pending or not) from its `t0_s`.
#[derive(Clone, Debug, PartialEq)]
pub struct Intent {
    /// Increases by one per new intent, from 1.
    pub id: u64,
    /// `false`: zero thrust at the actuators (the trajectory then only says where).
    pub armed: bool,
    /// From when, s (the stack's time base).
    pub t0_s: f64,
    pub trajectory: PiecewisePolynomial,
}

/// A change of state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition {
    pub from: FlightState,
    pub to: FlightState,
    /// Observation time, s.
    pub t_s: f64,
    /// The request's name, or what happened (`"take-off reference ended"`, …).
    pub cause: &'static str,
}

/// Rotor thrust limits with the vehicle's allocation: rotor thrusts (N) =
/// `allocation · [f, τ_x, τ_y, τ_z]` (N, N m; the inverse of the mixer).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RotorModel {
    pub allocation: Matrix4<f64>,
    pub min_n: f64,
    pub max_n: f64,
}

/// The controller's model of the vehicle, for the feasibility check of every reference.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CommanderModel {
    /// Nominal mass `m̂`, kg.
    pub m_hat: f64,
    /// Nominal inertia `Ĵ`, kg m².
    pub j: Matrix3<f64>,
    /// Gravity, m/s².
    pub g: f64,
    /// Remark 11's bound on `|u|`, m/s² ([`crate::AnyController::u_bound`]; `None` for a law
    /// without it).
    pub u_bound: Option<f64>,
    /// Rotor limits, if checked.
    pub rotors: Option<RotorModel>,
}

impl CommanderModel {
    /// `m̂`, `Ĵ`, `g` and the Remark 11 bound of the law `cfg` builds (none for Lee); no rotors.
    pub fn from_controller(cfg: &ControllerConfig) -> Result<Self, ConfigError> {
        let law = cfg.build()?;
        let u = law.u_bound();
        Ok(Self {
            m_hat: cfg.m_hat()?,
            j: cfg.j_hat()?,
            g: cfg.g()?,
            u_bound: u.is_finite().then_some(u),
            rotors: None,
        })
    }

    /// Checks every value (errors name `model.<field>`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        validate_positive("model.m_hat", self.m_hat)?;
        validate_positive("model.g", self.g)?;
        validate_spd("model.j", &self.j)?;
        if let Some(u) = self.u_bound
            && !(u.is_finite() && u >= 0.0)
        {
            return Err(ConfigError::Invalid {
                field: "model.u_bound".into(),
                message: format!("must be finite and not negative, got {u}"),
            });
        }
        if let Some(r) = &self.rotors {
            if !r.allocation.iter().all(|x| x.is_finite()) {
                return Err(ConfigError::NotFinite {
                    field: "model.rotors.allocation".into(),
                    value: fmt_vec(r.allocation.as_slice()),
                });
            }
            if !(r.min_n.is_finite() && r.max_n.is_finite() && r.max_n > r.min_n) {
                return Err(ConfigError::Invalid {
                    field: "model.rotors".into(),
                    message: format!(
                        "needs finite min_n < max_n, got {} and {}",
                        r.min_n, r.max_n
                    ),
                });
            }
        }
        Ok(())
    }
}

/// Why a request was refused: the one precondition that failed, and what would make it pass.
#[derive(Clone, Debug, PartialEq)]
pub enum Refusal {
    /// Not in this state.
    State {
        request: &'static str,
        state: FlightState,
        hint: &'static str,
    },
    /// Not while the vehicle is in the air.
    Flying {
        request: &'static str,
        hint: &'static str,
    },
    /// A failsafe is active.
    Failsafe {
        request: &'static str,
        hint: &'static str,
    },
    /// The estimate was lost in flight: the commander lands when it returns.
    EstimateLost { request: &'static str },
    /// No estimate (stale or lost), or one with non-finite values.
    NoEstimate { request: &'static str },
    /// The estimator has not initialised.
    NotInitialized { request: &'static str },
    /// The position standard deviation is above `converged_position_std_m`.
    NotConverged {
        request: &'static str,
        std_m: f64,
        limit_m: f64,
    },
    /// The estimated speed is above `touchdown_speed_m_s`.
    NotAtRest {
        request: &'static str,
        speed_m_s: f64,
        limit_m_s: f64,
        hint: &'static str,
    },
    /// The observation's time is not finite.
    BadTime { request: &'static str, t_s: f64 },
    /// An argument of the request is out of range.
    Invalid {
        request: &'static str,
        field: String,
        message: String,
    },
    /// No trajectory could be made.
    Plan {
        request: &'static str,
        error: MinSnapError,
    },
    /// The trajectory goes too near the ground.
    TooLow {
        request: &'static str,
        height_m: f64,
        t_s: f64,
        min_m: f64,
    },
    /// The trajectory fails the feasibility check.
    Infeasible {
        request: &'static str,
        error: FeasibilityError,
    },
}

impl Refusal {
    /// The request refused.
    pub fn request(&self) -> &'static str {
        match self {
            Refusal::State { request, .. }
            | Refusal::Flying { request, .. }
            | Refusal::Failsafe { request, .. }
            | Refusal::EstimateLost { request }
            | Refusal::NoEstimate { request }
            | Refusal::NotInitialized { request }
            | Refusal::NotConverged { request, .. }
            | Refusal::NotAtRest { request, .. }
            | Refusal::BadTime { request, .. }
            | Refusal::Invalid { request, .. }
            | Refusal::Plan { request, .. }
            | Refusal::TooLow { request, .. }
            | Refusal::Infeasible { request, .. } => request,
        }
    }
}

/// A failed feasibility limit in the operator's units.
fn describe_infeasible(e: &FeasibilityError) -> String {
    match *e {
        FeasibilityError::Exceeded {
            limit,
            t,
            value,
            bound,
            ..
        } => match limit {
            Limit::Tilt => format!(
                "tilt {:.1}° > {:.1}° at t = {t:.2} s (lower the speed or acceleration, or \
                 raise commander.max_tilt_deg)",
                value.to_degrees(),
                bound.to_degrees()
            ),
            Limit::Speed => format!(
                "speed {value:.2} m/s > {bound:.2} m/s at t = {t:.2} s (lower the speed, or \
                 raise commander.max_speed_m_s)"
            ),
            Limit::ThrustFloor => format!(
                "reference thrust {value:.3} N < the floor {bound:.3} N at t = {t:.2} s (a \
                 gentler descent: lower the acceleration)"
            ),
            Limit::RotorMin => format!(
                "rotor thrust {value:.3} N < {bound:.3} N at t = {t:.2} s (lower the \
                 acceleration)"
            ),
            Limit::RotorMax => format!(
                "rotor thrust {value:.3} N > {bound:.3} N at t = {t:.2} s (lower the \
                 acceleration)"
            ),
        },
        ref other => other.to_string(),
    }
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} refused: ", self.request())?;
        match self {
            Refusal::State { state, hint, .. } => write!(f, "state is {state} ({hint})"),
            Refusal::Flying { hint, .. } => write!(f, "the vehicle is flying ({hint})"),
            Refusal::Failsafe { hint, .. } => write!(f, "a failsafe is active ({hint})"),
            Refusal::EstimateLost { .. } => write!(
                f,
                "the estimate was lost in flight (the commander lands when it returns; only \
                 land and estop are accepted until then)"
            ),
            Refusal::NoEstimate { .. } => write!(
                f,
                "no usable estimate (stale, lost or not finite; wait for the estimator)"
            ),
            Refusal::NotInitialized { .. } => {
                write!(f, "the estimator has not initialised (wait for it)")
            }
            Refusal::NotConverged { std_m, limit_m, .. } => write!(
                f,
                "the estimate has not converged (position std {std_m} m > {limit_m} m; wait, or \
                 raise commander.converged_position_std_m)"
            ),
            Refusal::NotAtRest {
                speed_m_s,
                limit_m_s,
                hint,
                ..
            } => write!(
                f,
                "the vehicle is not at rest (speed {speed_m_s:.3} m/s > {limit_m_s} m/s; {hint})"
            ),
            Refusal::BadTime { t_s, .. } => write!(
                f,
                "the observation time is not finite ({t_s}); pass the estimate's time"
            ),
            Refusal::Invalid { field, message, .. } => write!(f, "{field} {message}"),
            Refusal::Plan { error, .. } => write!(f, "no trajectory: {error}"),
            Refusal::TooLow {
                height_m,
                t_s,
                min_m,
                ..
            } => write!(
                f,
                "the trajectory goes down to {height_m:.3} m above the ground at t = {t_s:.2} s, \
                 below commander.min_height_m = {min_m} m (higher targets, or land)"
            ),
            Refusal::Infeasible { error, .. } => {
                write!(
                    f,
                    "the trajectory is infeasible: {}",
                    describe_infeasible(error)
                )
            }
        }
    }
}

impl std::error::Error for Refusal {}

/// How a request fares in a state.
enum Gate {
    /// Goes on to its preconditions.
    Open,
    /// Accepted without any change.
    NoOp,
    /// Refused.
    Shut(Refusal),
}

/// The state × request table (the first precondition of every request).
fn gate(state: FlightState, request: &Request) -> Gate {
    use FlightState as S;
    let name = request.name();
    let shut = |hint| {
        Gate::Shut(Refusal::State {
            request: name,
            state,
            hint,
        })
    };
    let flying = |hint| {
        Gate::Shut(Refusal::Flying {
            request: name,
            hint,
        })
    };
    match (request, state) {
        (Request::Estop, S::Emergency) => Gate::NoOp,
        (Request::Estop, _) => Gate::Open,
        (_, S::Emergency) if !matches!(request, Request::Disarm) => {
            shut("the emergency stop is latched: disarm once the vehicle is at rest")
        }
        (Request::Arm, S::Disarmed) => Gate::Open,
        (Request::Arm, S::Armed | S::Landed) => Gate::NoOp,
        (Request::Arm, _) => flying("it is armed already"),
        (Request::Takeoff { .. }, S::Armed | S::Landed) => Gate::Open,
        (Request::Takeoff { .. }, S::Disarmed) => shut("arm first"),
        (Request::Takeoff { .. }, S::TakingOff) => shut("already taking off"),
        (Request::Takeoff { .. }, S::Landing) => shut("hold first, then goto"),
        (Request::Takeoff { .. }, _) => shut("already airborne: goto or waypoints"),
        (Request::Goto { .. } | Request::Waypoints { .. }, S::Holding | S::Flying) => Gate::Open,
        (Request::Goto { .. } | Request::Waypoints { .. }, S::Disarmed) => {
            shut("arm and take off first")
        }
        (Request::Goto { .. } | Request::Waypoints { .. }, S::Armed | S::Landed) => {
            shut("take off first")
        }
        (Request::Goto { .. } | Request::Waypoints { .. }, S::TakingOff) => {
            shut("wait until the take-off ends, or hold")
        }
        (Request::Goto { .. } | Request::Waypoints { .. }, _) => shut("hold first"),
        (Request::Hold, S::TakingOff | S::Flying | S::Landing) => Gate::Open,
        (Request::Hold, S::Holding) => Gate::NoOp,
        (Request::Hold, S::Disarmed) => shut("nothing to hold: arm and take off first"),
        (Request::Hold, _) => shut("on the ground: take off first"),
        (Request::Land, S::TakingOff | S::Holding | S::Flying) => Gate::Open,
        (Request::Land, S::Landing | S::Landed) => Gate::NoOp,
        (Request::Land, S::Disarmed) => shut("on the ground already"),
        (Request::Land, _) => shut("on the ground: disarm instead"),
        (Request::Disarm, S::Disarmed) => Gate::NoOp,
        (Request::Disarm, S::Armed | S::Landed | S::Emergency) => Gate::Open,
        (Request::Disarm, _) => flying("land first, or estop"),
    }
}

/// The estimate if it can be used: present, initialised, finite.
fn usable(obs: &Observation) -> Option<&EstimateView> {
    obs.estimate.as_ref().filter(|e| {
        e.initialized
            && e.position.iter().all(|x| x.is_finite())
            && e.velocity.iter().all(|x| x.is_finite())
            && e.yaw.is_finite()
    })
}

/// The flight state machine (pure: time comes in with each [`Observation`]).
#[derive(Clone, Debug)]
pub struct Commander {
    params: CommanderParams,
    model: CommanderModel,
    state: FlightState,
    intent: Option<Intent>,
    next_id: u64,
    estimate_lost: bool,
    touchdown_since_s: Option<f64>,
    last_transition: Option<Transition>,
}

impl Commander {
    /// Disarmed, no intent yet. Refuses a model with bad values.
    pub fn new(params: CommanderParams, model: CommanderModel) -> Result<Self, ConfigError> {
        model.validate()?;
        Ok(Self {
            params,
            model,
            state: FlightState::Disarmed,
            intent: None,
            next_id: 1,
            estimate_lost: false,
            touchdown_since_s: None,
            last_transition: None,
        })
    }

    pub fn state(&self) -> FlightState {
        self.state
    }

    /// The newest intent (what the controller flies from its `t0_s` on).
    pub fn intent(&self) -> Option<&Intent> {
        self.intent.as_ref()
    }

    pub fn params(&self) -> &CommanderParams {
        &self.params
    }

    pub fn model(&self) -> &CommanderModel {
        &self.model
    }

    /// The estimate was lost while airborne and has not come back since.
    pub fn estimate_lost(&self) -> bool {
        self.estimate_lost
    }

    /// The last change of state.
    pub fn last_transition(&self) -> Option<&Transition> {
        self.last_transition.as_ref()
    }

    /// Validates `request` against the state and its preconditions (in this order: the state
    /// table, a lost estimate, a failsafe, the estimate, the arguments, the plan, the ground
    /// clearance, the feasibility check) and, if it passes, makes the new state and — when the
    /// reference changes — the new intent. A refusal changes nothing.
    pub fn request(
        &mut self,
        request: &Request,
        obs: &Observation,
    ) -> Result<Option<Intent>, Refusal> {
        let name = request.name();
        match gate(self.state, request) {
            Gate::NoOp => return Ok(None),
            Gate::Shut(refusal) => return Err(refusal),
            Gate::Open => {}
        }
        if let Request::Estop = request {
            return Ok(Some(self.estop(obs)));
        }
        if !obs.t_s.is_finite() {
            return Err(Refusal::BadTime {
                request: name,
                t_s: obs.t_s,
            });
        }
        if self.estimate_lost
            && self.state.airborne()
            && !matches!(request, Request::Land | Request::Estop)
        {
            return Err(Refusal::EstimateLost { request: name });
        }
        let gated_by_failsafe = matches!(
            request,
            Request::Arm
                | Request::Takeoff { .. }
                | Request::Goto { .. }
                | Request::Waypoints { .. }
        );
        if obs.failsafe_active && gated_by_failsafe {
            let hint = if self.state.airborne() {
                "only land, hold or estop until it clears"
            } else {
                "wait until it clears"
            };
            return Err(Refusal::Failsafe {
                request: name,
                hint,
            });
        }
        let t0 = self.start_time(obs.t_s);
        let p = self.params;
        match request {
            Request::Arm => {
                let e = self.estimate_for(name, obs, true)?;
                self.at_rest(name, e, "wait until it is at rest")?;
                let planned = plan::constant(t0, &e.position, e.yaw).map_err(Into::into);
                let traj = self.checked(name, planned, None)?;
                Ok(Some(self.issue(
                    true,
                    t0,
                    traj,
                    FlightState::Armed,
                    obs.t_s,
                    name,
                )))
            }
            Request::Takeoff { height_m } => {
                self.estimate_for(name, obs, true)?;
                let h = *height_m;
                if !(h.is_finite() && h > 0.0 && h <= p.max_takeoff_height_m) {
                    return Err(Refusal::Invalid {
                        request: name,
                        field: "height_m".into(),
                        message: format!(
                            "must be in (0, {}] m (commander.max_takeoff_height_m), got {h} m",
                            p.max_takeoff_height_m
                        ),
                    });
                }
                let start = self.reference_at(t0, obs);
                let now = p.ground_z_m - start.rho[0].z;
                if h <= now {
                    return Err(Refusal::Invalid {
                        request: name,
                        field: "height_m".into(),
                        message: format!(
                            "{h} m is not above the reference ({now:.3} m above the ground): \
                             give a greater height"
                        ),
                    });
                }
                let traj = self.checked(name, plan::takeoff(t0, &start, h, &p), None)?;
                Ok(Some(self.issue(
                    true,
                    t0,
                    traj,
                    FlightState::TakingOff,
                    obs.t_s,
                    name,
                )))
            }
            Request::Goto {
                position,
                yaw,
                speed,
            } => {
                self.estimate_for(name, obs, false)?;
                let speed = self.option_positive(name, "speed", *speed, p.speed_m_s)?;
                self.target_height(name, "position", position)?;
                let start = self.reference_at(t0, obs);
                let planned =
                    plan::goto(t0, &start, position, *yaw, speed, p.acceleration_m_s2, &p);
                let traj = self.checked(name, planned, Some(&start))?;
                Ok(Some(self.issue(
                    true,
                    t0,
                    traj,
                    FlightState::Flying,
                    obs.t_s,
                    name,
                )))
            }
            Request::Waypoints {
                waypoints,
                speed_m_s,
                acceleration_m_s2,
            } => {
                self.estimate_for(name, obs, false)?;
                let speed = self.option_positive(name, "speed_m_s", *speed_m_s, p.speed_m_s)?;
                let acceleration = self.option_positive(
                    name,
                    "acceleration_m_s2",
                    *acceleration_m_s2,
                    p.acceleration_m_s2,
                )?;
                let Some(last) = waypoints.last() else {
                    return Err(Refusal::Invalid {
                        request: name,
                        field: "waypoints".into(),
                        message: "is empty: give at least one".into(),
                    });
                };
                if last.velocity.is_some() {
                    return Err(Refusal::Invalid {
                        request: name,
                        field: format!("waypoints[{}].velocity", waypoints.len() - 1),
                        message: "is not allowed on the last waypoint: every reference ends at \
                                  rest (drop it)"
                            .into(),
                    });
                }
                for (i, w) in waypoints.iter().enumerate() {
                    self.target_height(name, &format!("waypoints[{i}].position"), &w.position)?;
                }
                let start = self.reference_at(t0, obs);
                let planned = plan::waypoints(t0, &start, waypoints, speed, acceleration, &p);
                let traj = self.checked(name, planned, Some(&start))?;
                Ok(Some(self.issue(
                    true,
                    t0,
                    traj,
                    FlightState::Flying,
                    obs.t_s,
                    name,
                )))
            }
            Request::Hold => {
                let start = self.reference_at(t0, obs);
                let traj = self.checked(name, plan::brake(t0, &start, &p), None)?;
                Ok(Some(self.issue(
                    true,
                    t0,
                    traj,
                    FlightState::Holding,
                    obs.t_s,
                    name,
                )))
            }
            Request::Land => {
                let traj = self.plan_landing(t0, obs)?;
                Ok(Some(self.issue(
                    true,
                    t0,
                    traj,
                    FlightState::Landing,
                    obs.t_s,
                    name,
                )))
            }
            Request::Disarm => {
                if self.state == FlightState::Emergency {
                    let e = usable(obs).ok_or(Refusal::NoEstimate { request: name })?;
                    self.at_rest(
                        name,
                        e,
                        "the emergency stop stays latched until it is at rest",
                    )?;
                    // The emergency's intent is unarmed already.
                    self.transition(FlightState::Disarmed, obs.t_s, name);
                    return Ok(None);
                }
                Ok(Some(self.disarm(t0, obs, name)))
            }
            Request::Estop => Ok(Some(self.estop(obs))),
        }
    }

    /// The autonomous transitions, on every estimate (see the module doc): a reference that
    /// ended, touch-down, landed → disarmed, an estimate lost and back. At most one transition
    /// per call; the new intent if the reference changes.
    pub fn observe(&mut self, obs: &Observation) -> Option<Intent> {
        if !obs.t_s.is_finite() {
            return None;
        }
        let t = obs.t_s;
        if self.state == FlightState::Landed {
            if self.params.disarm_on_landing {
                let t0 = self.start_time(t);
                return Some(self.disarm(t0, obs, "landed and disarm_on_landing"));
            }
            return None;
        }
        if !self.state.airborne() {
            return None;
        }
        let Some(e) = usable(obs).copied() else {
            // The controller's failsafe ladder acts meanwhile; nothing to do here.
            self.estimate_lost = true;
            self.touchdown_since_s = None;
            return None;
        };
        if self.estimate_lost {
            if self.state == FlightState::Landing {
                self.estimate_lost = false;
            } else {
                let t0 = self.start_time(t);
                // A landing that cannot be planned is tried again at the next estimate.
                let traj = self.plan_landing(t0, obs).ok()?;
                self.estimate_lost = false;
                return Some(self.issue(
                    true,
                    t0,
                    traj,
                    FlightState::Landing,
                    t,
                    "the estimate came back after a loss in flight",
                ));
            }
        }
        let ended = self
            .intent
            .as_ref()
            .is_none_or(|i| t >= i.trajectory.t_end());
        match self.state {
            FlightState::TakingOff if ended => {
                self.transition(FlightState::Holding, t, "take-off reference ended");
            }
            FlightState::Flying if ended => {
                self.transition(FlightState::Holding, t, "trajectory ended");
            }
            FlightState::Landing if ended => {
                let p = &self.params;
                let down = (e.position.z - p.ground_z_m).abs() <= p.touchdown_height_m
                    && e.velocity.norm() <= p.touchdown_speed_m_s;
                if !down {
                    self.touchdown_since_s = None;
                    return None;
                }
                let since = *self.touchdown_since_s.get_or_insert(t);
                if t - since >= p.touchdown_s {
                    self.transition(FlightState::Landed, t, "touch-down");
                }
            }
            _ => {}
        }
        None
    }

    /// `t_s + lead_s`, and never before the newest intent's start.
    fn start_time(&self, t_s: f64) -> f64 {
        let t0 = t_s + self.params.lead_s;
        self.intent.as_ref().map_or(t0, |i| t0.max(i.t0_s))
    }

    /// The current reference at `t0`: the newest intent's flat output there if it is armed;
    /// otherwise standing still where the estimate (or the ground below the origin) is.
    fn reference_at(&self, t0: f64, obs: &Observation) -> FlatOutput {
        match &self.intent {
            Some(i) if i.armed => i.trajectory.flat_output(t0),
            _ => {
                let (position, yaw) = match usable(obs) {
                    Some(e) => (e.position, e.yaw),
                    None => (Vector3::new(0.0, 0.0, self.params.ground_z_m), 0.0),
                };
                plan::rest_at(&FlatOutput {
                    rho: [position; 5],
                    psi: [yaw; 3],
                })
            }
        }
    }

    /// The estimate a request needs: usable, and converged if `converged`.
    fn estimate_for<'a>(
        &self,
        request: &'static str,
        obs: &'a Observation,
        converged: bool,
    ) -> Result<&'a EstimateView, Refusal> {
        match &obs.estimate {
            Some(e) if !e.initialized => return Err(Refusal::NotInitialized { request }),
            _ => {}
        }
        let e = usable(obs).ok_or(Refusal::NoEstimate { request })?;
        let limit = self.params.converged_position_std_m;
        if converged && (e.position_std_m.is_nan() || e.position_std_m > limit) {
            return Err(Refusal::NotConverged {
                request,
                std_m: e.position_std_m,
                limit_m: limit,
            });
        }
        Ok(e)
    }

    fn at_rest(
        &self,
        request: &'static str,
        e: &EstimateView,
        hint: &'static str,
    ) -> Result<(), Refusal> {
        let (speed, limit) = (e.velocity.norm(), self.params.touchdown_speed_m_s);
        if speed <= limit {
            Ok(())
        } else {
            Err(Refusal::NotAtRest {
                request,
                speed_m_s: speed,
                limit_m_s: limit,
                hint,
            })
        }
    }

    /// `value` if given (positive and finite), else `default`.
    fn option_positive(
        &self,
        request: &'static str,
        field: &str,
        value: Option<f64>,
        default: f64,
    ) -> Result<f64, Refusal> {
        match value {
            None => Ok(default),
            Some(v) if v.is_finite() && v > 0.0 => Ok(v),
            Some(v) => Err(Refusal::Invalid {
                request,
                field: field.into(),
                message: format!("must be positive and finite, got {v}"),
            }),
        }
    }

    /// A target finite and at least `min_height_m` above the ground.
    fn target_height(
        &self,
        request: &'static str,
        field: &str,
        position: &Vector3<f64>,
    ) -> Result<(), Refusal> {
        if !position.iter().all(|x| x.is_finite()) {
            return Err(Refusal::Invalid {
                request,
                field: field.into(),
                message: format!("must be finite, got {}", fmt_vec(position.as_slice())),
            });
        }
        let (h, min) = (
            self.params.ground_z_m - position.z,
            self.params.min_height_m,
        );
        if h < min {
            return Err(Refusal::Invalid {
                request,
                field: field.into(),
                message: format!(
                    "is {h:.3} m above the ground, below commander.min_height_m = {min} m \
                     (higher, or land)"
                ),
            });
        }
        Ok(())
    }

    /// The trajectory stays at least `min_height_m` above the ground (or no lower than its
    /// start, if that is lower).
    fn clearance(
        &self,
        request: &'static str,
        traj: &PiecewisePolynomial,
        start: &FlatOutput,
    ) -> Result<(), Refusal> {
        let p = &self.params;
        let (h, t) = plan::lowest_height(traj, p.ground_z_m);
        let floor = p.min_height_m.min(p.ground_z_m - start.rho[0].z) - 1e-9;
        if h < floor {
            return Err(Refusal::TooLow {
                request,
                height_m: h,
                t_s: t,
                min_m: p.min_height_m,
            });
        }
        Ok(())
    }

    /// The feasibility check with the configured limits and the model.
    pub fn check(&self, traj: &PiecewisePolynomial) -> Result<FeasibilityReport, FeasibilityError> {
        let m = &self.model;
        let allocation = m.rotors.map(|r| {
            move |f: f64, tau: Vector3<f64>| -> [f64; 4] {
                let thrusts = r.allocation * Vector4::new(f, tau.x, tau.y, tau.z);
                [thrusts[0], thrusts[1], thrusts[2], thrusts[3]]
            }
        });
        let rotors = match (&allocation, &m.rotors) {
            (Some(a), Some(r)) => Some(RotorLimits {
                allocation: a,
                min_n: r.min_n,
                max_n: r.max_n,
            }),
            _ => None,
        };
        let limits = Limits {
            f_r_floor_fraction: self.params.thrust_floor_fraction,
            max_tilt_rad: self.params.max_tilt_rad,
            max_speed_m_s: self.params.max_speed_m_s,
            rotors,
            u_bound_m_s2: m.u_bound,
        };
        check_trajectory(traj, m.m_hat, &m.j, m.g, &limits)
    }

    fn feasible(&self, request: &'static str, traj: &PiecewisePolynomial) -> Result<(), Refusal> {
        self.check(traj)
            .map(|_| ())
            .map_err(|error| Refusal::Infeasible { request, error })
    }

    /// The landing from the current reference at `t0`, checked.
    fn plan_landing(&self, t0: f64, obs: &Observation) -> Result<PiecewisePolynomial, Refusal> {
        let start = self.reference_at(t0, obs);
        self.checked("land", plan::land(t0, &start, &self.params), None)
    }

    /// A planned trajectory, or the refusal: the plan failed, it goes too near the ground
    /// (`clearance_from`: checked against the reference it starts from), or it is
    /// infeasible.
    fn checked(
        &self,
        request: &'static str,
        planned: Result<PiecewisePolynomial, MinSnapError>,
        clearance_from: Option<&FlatOutput>,
    ) -> Result<PiecewisePolynomial, Refusal> {
        let traj = planned.map_err(|error| Refusal::Plan { request, error })?;
        if let Some(start) = clearance_from {
            self.clearance(request, &traj, start)?;
        }
        self.feasible(request, &traj)?;
        Ok(traj)
    }

    /// An unarmed intent at `t0`, standing where the reference (or the estimate) is.
    fn unarmed(&self, t0: f64, obs: &Observation) -> PiecewisePolynomial {
        let at = self.reference_at(t0, obs);
        let (position, yaw) = if at.rho[0].iter().all(|x| x.is_finite()) && at.psi[0].is_finite() {
            (at.rho[0], at.psi[0])
        } else {
            (Vector3::new(0.0, 0.0, self.params.ground_z_m), 0.0)
        };
        let fallback = || {
            plan::constant(0.0, &Vector3::new(0.0, 0.0, self.params.ground_z_m), 0.0)
                .expect("a constant at finite values is a trajectory")
        };
        plan::constant(t0, &position, yaw).unwrap_or_else(|_| fallback())
    }

    fn disarm(&mut self, t0: f64, obs: &Observation, cause: &'static str) -> Intent {
        let traj = self.unarmed(t0, obs);
        self.issue(false, t0, traj, FlightState::Disarmed, obs.t_s, cause)
    }

    /// Zero thrust at once: `t0` is the observation time (no lead), or the newest intent's
    /// start for an observation without a finite time.
    fn estop(&mut self, obs: &Observation) -> Intent {
        let t0 = if obs.t_s.is_finite() {
            obs.t_s
        } else {
            self.intent.as_ref().map_or(0.0, |i| i.t0_s)
        };
        let traj = self.unarmed(t0, obs);
        self.estimate_lost = false;
        self.issue(false, t0, traj, FlightState::Emergency, obs.t_s, "estop")
    }

    fn issue(
        &mut self,
        armed: bool,
        t0_s: f64,
        trajectory: PiecewisePolynomial,
        to: FlightState,
        t_s: f64,
        cause: &'static str,
    ) -> Intent {
        let intent = Intent {
            id: self.next_id,
            armed,
            t0_s,
            trajectory,
        };
        self.next_id += 1;
        self.intent = Some(intent.clone());
        self.transition(to, t_s, cause);
        intent
    }

    fn transition(&mut self, to: FlightState, t_s: f64, cause: &'static str) {
        if to != self.state {
            self.last_transition = Some(Transition {
                from: self.state,
                to,
                t_s,
                cause,
            });
        }
        self.touchdown_since_s = None;
        if !to.airborne() {
            self.estimate_lost = false;
        }
        self.state = to;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::commander::flight::{DT, PerfectFlight, commander, commander_with, run_until};
    use proptest::prelude::*;

    /// Issues `r` at `t` with the flight's observation; the outcome, and the intent into the
    /// flight.
    fn ask(
        cmd: &mut Commander,
        fl: &mut PerfectFlight,
        t: f64,
        r: &Request,
    ) -> Result<Option<Intent>, Refusal> {
        let obs = fl.observe(t);
        let out = cmd.request(r, &obs);
        if let Ok(i) = &out {
            fl.push(i.clone());
        }
        out
    }

    /// Every kind of request, with neutral arguments.
    fn kinds() -> [Request; 8] {
        [
            Request::Arm,
            Request::Takeoff { height_m: 1.5 },
            Request::Goto {
                position: Vector3::new(1.0, 0.0, -1.5),
                yaw: None,
                speed: None,
            },
            Request::Waypoints {
                waypoints: vec![Waypoint::at(Vector3::new(1.0, 1.0, -1.5))],
                speed_m_s: None,
                acceleration_m_s2: None,
            },
            Request::Hold,
            Request::Land,
            Request::Disarm,
            Request::Estop,
        ]
    }

    fn goto(x: f64, y: f64, z: f64) -> Request {
        Request::Goto {
            position: Vector3::new(x, y, z),
            yaw: None,
            speed: None,
        }
    }

    /// A commander brought into `state` by a perfectly tracking flight from the origin on the
    /// ground; the flight and the time.
    fn fly_to(state: FlightState) -> (Commander, PerfectFlight, f64) {
        use FlightState as S;
        let mut cmd = commander();
        let mut fl = PerfectFlight::new(Vector3::zeros());
        let mut t = 1.0;
        let step = |cmd: &mut Commander, fl: &mut PerfectFlight, t: &mut f64, r: Request| {
            ask(cmd, fl, *t, &r).unwrap_or_else(|e| panic!("{e}"));
        };
        if state == S::Disarmed {
            return (cmd, fl, t);
        }
        step(&mut cmd, &mut fl, &mut t, Request::Arm);
        if state == S::Armed {
            return (cmd, fl, t);
        }
        step(
            &mut cmd,
            &mut fl,
            &mut t,
            Request::Takeoff { height_m: 1.5 },
        );
        if state == S::TakingOff {
            run_until(&mut cmd, &mut fl, &mut t, 1.0, |_| false);
            return (cmd, fl, t);
        }
        assert!(run_until(&mut cmd, &mut fl, &mut t, 30.0, |c| c.state() == S::Holding));
        match state {
            S::Holding => {}
            S::Emergency => step(&mut cmd, &mut fl, &mut t, Request::Estop),
            S::Flying => {
                step(&mut cmd, &mut fl, &mut t, goto(2.0, 0.0, -1.5));
                run_until(&mut cmd, &mut fl, &mut t, 1.0, |_| false);
            }
            S::Landing | S::Landed => {
                step(&mut cmd, &mut fl, &mut t, Request::Land);
                let until = |c: &Commander| c.state() == S::Landed;
                let secs = if state == S::Landing { 1.0 } else { 60.0 };
                let reached = run_until(&mut cmd, &mut fl, &mut t, secs, until);
                assert_eq!(reached, state == S::Landed);
            }
            _ => unreachable!(),
        }
        assert_eq!(cmd.state(), state);
        (cmd, fl, t)
    }

    /// `b` equals `a` through the snap and `ψ''`: to 1e-9 relative, and exactly where `a` is 0
    /// to 1e-9 absolute.
    fn assert_same_start(a: &FlatOutput, b: &FlatOutput, what: &str) {
        let close = |x: f64, y: f64| {
            if x == 0.0 {
                y.abs() <= 1e-9
            } else {
                (x - y).abs() <= 1e-9 * x.abs()
            }
        };
        for k in 0..5 {
            for i in 0..3 {
                assert!(
                    close(a.rho[k][i], b.rho[k][i]),
                    "{what}: rho[{k}][{i}] {} vs {}",
                    a.rho[k][i],
                    b.rho[k][i]
                );
            }
        }
        for k in 0..3 {
            assert!(
                close(a.psi[k], b.psi[k]),
                "{what}: psi[{k}] {} vs {}",
                a.psi[k],
                b.psi[k]
            );
        }
    }

    #[derive(Clone, Copy, Debug, PartialEq)]
    enum Expect {
        /// Accepted with a new intent, into this state.
        To(FlightState),
        /// Accepted, into this state, no new intent.
        Quietly(FlightState),
        /// Accepted, nothing changes.
        NoOp,
        /// Refused with this message.
        No(&'static str),
    }

    #[test]
    fn every_request_in_every_state_is_accepted_or_refused_as_the_table_says() {
        use Expect::*;
        use FlightState as S;
        const LATCHED: &str = "the emergency stop is latched: disarm once the vehicle is at rest";
        let flying = |r: &str| format!("{r} refused: the vehicle is flying (it is armed already)");
        // Per state: arm, takeoff, goto, waypoints, hold, land, disarm, estop.
        let table: [(S, [Expect; 8]); 8] = [
            (
                S::Disarmed,
                [
                    To(S::Armed),
                    No("takeoff refused: state is disarmed (arm first)"),
                    No("goto refused: state is disarmed (arm and take off first)"),
                    No("waypoints refused: state is disarmed (arm and take off first)"),
                    No("hold refused: state is disarmed (nothing to hold: arm and take off first)"),
                    No("land refused: state is disarmed (on the ground already)"),
                    NoOp,
                    To(S::Emergency),
                ],
            ),
            (
                S::Armed,
                [
                    NoOp,
                    To(S::TakingOff),
                    No("goto refused: state is armed (take off first)"),
                    No("waypoints refused: state is armed (take off first)"),
                    No("hold refused: state is armed (on the ground: take off first)"),
                    No("land refused: state is armed (on the ground: disarm instead)"),
                    To(S::Disarmed),
                    To(S::Emergency),
                ],
            ),
            (
                S::TakingOff,
                [
                    No("arm"),
                    No("takeoff refused: state is taking_off (already taking off)"),
                    No("goto refused: state is taking_off (wait until the take-off ends, or hold)"),
                    No(
                        "waypoints refused: state is taking_off (wait until the take-off ends, or hold)",
                    ),
                    To(S::Holding),
                    To(S::Landing),
                    No("disarm refused: the vehicle is flying (land first, or estop)"),
                    To(S::Emergency),
                ],
            ),
            (
                S::Holding,
                [
                    No("arm"),
                    No("takeoff refused: state is holding (already airborne: goto or waypoints)"),
                    To(S::Flying),
                    To(S::Flying),
                    NoOp,
                    To(S::Landing),
                    No("disarm refused: the vehicle is flying (land first, or estop)"),
                    To(S::Emergency),
                ],
            ),
            (
                S::Flying,
                [
                    No("arm"),
                    No("takeoff refused: state is flying (already airborne: goto or waypoints)"),
                    To(S::Flying),
                    To(S::Flying),
                    To(S::Holding),
                    To(S::Landing),
                    No("disarm refused: the vehicle is flying (land first, or estop)"),
                    To(S::Emergency),
                ],
            ),
            (
                S::Landing,
                [
                    No("arm"),
                    No("takeoff refused: state is landing (hold first, then goto)"),
                    No("goto refused: state is landing (hold first)"),
                    No("waypoints refused: state is landing (hold first)"),
                    To(S::Holding),
                    NoOp,
                    No("disarm refused: the vehicle is flying (land first, or estop)"),
                    To(S::Emergency),
                ],
            ),
            (
                S::Landed,
                [
                    NoOp,
                    To(S::TakingOff),
                    No("goto refused: state is landed (take off first)"),
                    No("waypoints refused: state is landed (take off first)"),
                    No("hold refused: state is landed (on the ground: take off first)"),
                    NoOp,
                    To(S::Disarmed),
                    To(S::Emergency),
                ],
            ),
            (
                S::Emergency,
                [
                    No("arm"),
                    No("takeoff"),
                    No("goto"),
                    No("waypoints"),
                    No("hold"),
                    No("land"),
                    Quietly(S::Disarmed),
                    NoOp,
                ],
            ),
        ];
        let mut checked = 0;
        for (state, row) in table {
            for (request, expect) in kinds().iter().zip(row) {
                let (mut cmd, mut fl, t) = fly_to(state);
                let before = (cmd.intent().cloned(), cmd.state());
                let obs = fl.observe(t);
                let out = cmd.request(request, &obs);
                let what = format!("{state} × {}", request.name());
                match (expect, out) {
                    (To(to), Ok(Some(intent))) => {
                        assert_eq!(cmd.state(), to, "{what}");
                        let last = before.0.as_ref().map_or(0, |i| i.id);
                        assert_eq!(intent.id, last + 1, "{what}");
                        assert_eq!(cmd.intent(), Some(&intent), "{what}");
                        assert_eq!(
                            intent.armed,
                            !matches!(to, S::Disarmed | S::Emergency),
                            "{what}"
                        );
                    }
                    (Quietly(to), Ok(None)) => {
                        assert_eq!(cmd.state(), to, "{what}");
                        assert_eq!(cmd.intent(), before.0.as_ref(), "{what}");
                    }
                    (NoOp, Ok(None)) => {
                        assert_eq!((cmd.intent().cloned(), cmd.state()), before, "{what}");
                    }
                    (No(message), Err(refusal)) => {
                        let text = refusal.to_string();
                        let expected = match message {
                            "arm" if state != S::Emergency => flying("arm"),
                            m if !m.contains(' ') => {
                                format!("{m} refused: state is emergency ({LATCHED})")
                            }
                            m => m.to_string(),
                        };
                        assert_eq!(text, expected, "{what}");
                        assert_eq!((cmd.intent().cloned(), cmd.state()), before, "{what}");
                    }
                    (expect, out) => panic!("{what}: expected {expect:?}, got {out:?}"),
                }
                checked += 1;
            }
        }
        assert_eq!(checked, 64);
    }

    #[test]
    fn estop_cuts_the_thrust_at_once_from_every_state_and_stays_latched_until_a_disarm_at_rest() {
        for state in FlightState::ALL {
            let (mut cmd, mut fl, t) = fly_to(state);
            let obs = fl.observe(t);
            let out = cmd
                .request(&Request::Estop, &obs)
                .expect("estop is never refused");
            assert_eq!(cmd.state(), FlightState::Emergency, "{state}");
            let Some(intent) = out else {
                assert_eq!(
                    state,
                    FlightState::Emergency,
                    "only a repeated estop makes no intent"
                );
                continue;
            };
            assert!(!intent.armed && intent.t0_s == t, "{state}: no lead");
            fl.push(Some(intent.clone()));
            // Latched: autonomous transitions and other requests leave it.
            run_until(&mut cmd, &mut fl, &mut 0.0_f64.max(t), 1.0, |_| false);
            assert_eq!(cmd.state(), FlightState::Emergency);
            let err = cmd
                .request(&Request::Land, &fl.observe(t + 1.0))
                .expect_err("latched");
            assert!(err.to_string().contains("latched"), "{err}");
            // Disarm: refused while moving, accepted at rest.
            let mut moving = fl.observe(t + 1.0);
            if let Some(e) = moving.estimate.as_mut() {
                e.velocity = Vector3::new(0.0, 0.0, 2.0);
            }
            let err = cmd.request(&Request::Disarm, &moving).expect_err("moving");
            assert_eq!(
                err.to_string(),
                "disarm refused: the vehicle is not at rest (speed 2.000 m/s > 0.1 m/s; the \
                 emergency stop stays latched until it is at rest)"
            );
            let lost = Observation {
                estimate: None,
                ..moving
            };
            assert!(matches!(
                cmd.request(&Request::Disarm, &lost),
                Err(Refusal::NoEstimate { .. })
            ));
            let at_rest = fl.observe(t + 1.0);
            assert_eq!(cmd.request(&Request::Disarm, &at_rest), Ok(None));
            assert_eq!(cmd.state(), FlightState::Disarmed);
            assert_eq!(cmd.intent().map(|i| i.armed), Some(false));
            let again = cmd
                .request(&Request::Arm, &at_rest)
                .expect("arm after the emergency");
            assert!(again.is_some_and(|i| i.armed && i.id == intent.id + 1));
        }
    }

    #[test]
    fn a_replan_in_flight_starts_exactly_at_the_old_reference_through_snap_and_yaw_acceleration() {
        let (mut cmd, mut fl, mut t) = fly_to(FlightState::Holding);
        let square = Request::Waypoints {
            waypoints: vec![
                Waypoint {
                    yaw: Some(0.8),
                    ..Waypoint::at(Vector3::new(2.0, 0.0, -1.5))
                },
                Waypoint::at(Vector3::new(2.0, 2.0, -2.0)),
                Waypoint::at(Vector3::new(0.0, 2.0, -1.5)),
            ],
            speed_m_s: Some(1.5),
            acceleration_m_s2: None,
        };
        let old = ask(&mut cmd, &mut fl, t, &square)
            .expect("accepted")
            .expect("an intent");
        // Into the second move: moving, turning, accelerating.
        run_until(&mut cmd, &mut fl, &mut t, 5.3, |_| false);
        assert_eq!(cmd.state(), FlightState::Flying);
        let request = Request::Goto {
            position: Vector3::new(-1.0, 3.0, -2.5),
            yaw: Some(-1.0),
            speed: Some(1.2),
        };
        let new = ask(&mut cmd, &mut fl, t, &request)
            .expect("accepted")
            .expect("an intent");
        assert_eq!(new.id, old.id + 1);
        assert!((new.t0_s - (t + cmd.params().lead_s)).abs() < 1e-12);
        let (a, b) = (
            old.trajectory.flat_output(new.t0_s),
            new.trajectory.flat_output(new.t0_s),
        );
        assert!(
            a.rho[1].norm() > 0.3 && a.rho[2].norm() > 0.01 && a.psi[1].abs() > 1e-3,
            "{a:?}"
        );
        assert_same_start(&a, &b, "goto from a waypoint trajectory");
        // Through the flatness map: the reference the law reads is continuous too.
        let m = cmd.model();
        let sample = |f: &FlatOutput| {
            crate::flatness::reference_sample(f, new.t0_s, m.m_hat, &m.j, m.g).expect("feasible")
        };
        let (ra, rb) = (sample(&a), sample(&b));
        assert!(
            (ra.r_r - rb.r_r).norm() < 1e-12 && (ra.omega_r_dot - rb.omega_r_dot).norm() < 1e-9
        );
        assert!((ra.tau_r - rb.tau_r).norm() < 1e-12 && (ra.f_r - rb.f_r).abs() < 1e-12);
        // And it gets there.
        assert!(run_until(&mut cmd, &mut fl, &mut t, 60.0, |c| c.state()
            == FlightState::Holding));
        let end = new.trajectory.flat_output(t);
        assert!((end.rho[0] - Vector3::new(-1.0, 3.0, -2.5)).norm() < 1e-9);
        assert!((end.psi[0] - (-1.0)).abs() < 1e-9);
    }

    #[test]
    fn an_infeasible_goto_is_refused_naming_the_limit_and_the_old_intent_stays() {
        let (mut cmd, mut fl, t) = fly_to(FlightState::Holding);
        let before = cmd.intent().cloned();
        // 100 m away at up to 100 m/s: peaks at 8 m/s against the 5 m/s limit.
        let far = Request::Goto {
            position: Vector3::new(100.0, 0.0, -1.5),
            yaw: None,
            speed: Some(100.0),
        };
        let err = ask(&mut cmd, &mut fl, t, &far).expect_err("too fast");
        let text = err.to_string();
        assert!(
            text.starts_with("goto refused: the trajectory is infeasible: speed 8.0"),
            "{text}"
        );
        assert!(text.contains("> 5.00 m/s at t = "), "{text}");
        assert!(matches!(
            err,
            Refusal::Infeasible {
                error: FeasibilityError::Exceeded {
                    limit: Limit::Speed,
                    ..
                },
                ..
            }
        ));
        // 3 m at 20 m/s²: a tilt of atan(20/9.81) = 64°.
        let sharp = Request::Waypoints {
            waypoints: vec![Waypoint::at(Vector3::new(3.0, 0.0, -1.5))],
            speed_m_s: Some(50.0),
            acceleration_m_s2: Some(20.0),
        };
        let text = ask(&mut cmd, &mut fl, t, &sharp)
            .expect_err("too sharp")
            .to_string();
        assert!(
            text.starts_with("waypoints refused: the trajectory is infeasible: tilt 6"),
            "{text}"
        );
        assert!(text.contains("° > 35.0° at t = "), "{text}");
        assert_eq!(cmd.intent().cloned(), before);
        assert_eq!(cmd.state(), FlightState::Holding);
        // A dive into the ground and a target under the floor are refused before that.
        let low = ask(&mut cmd, &mut fl, t, &goto(1.0, 0.0, -0.1)).expect_err("too low");
        assert_eq!(
            low.to_string(),
            "goto refused: position is 0.100 m above the ground, below commander.min_height_m = \
             0.2 m (higher, or land)"
        );
        // What remains is flyable.
        assert!(ask(&mut cmd, &mut fl, t, &goto(3.0, 0.0, -1.5)).is_ok_and(|i| i.is_some()));
    }

    #[test]
    fn an_estimate_lost_in_flight_is_left_to_the_controller_and_lands_when_it_returns() {
        let (mut cmd, mut fl, mut t) = fly_to(FlightState::Flying);
        let old = cmd.intent().cloned().expect("flying");
        fl.lost = true;
        run_until(&mut cmd, &mut fl, &mut t, 0.5, |_| false);
        assert_eq!(cmd.state(), FlightState::Flying);
        assert!(cmd.estimate_lost());
        assert_eq!(cmd.intent(), Some(&old), "nothing is done while it is lost");
        let err = ask(&mut cmd, &mut fl, t, &goto(0.0, 0.0, -2.0)).expect_err("lost");
        assert!(matches!(err, Refusal::EstimateLost { .. }), "{err}");
        // Back (the goto's reference still runs): a landing from the current reference.
        fl.lost = false;
        t += DT;
        let obs = fl.observe(t);
        let landing = cmd.observe(&obs).expect("a landing intent");
        fl.push(Some(landing.clone()));
        assert_eq!(cmd.state(), FlightState::Landing);
        assert!(!cmd.estimate_lost());
        assert_eq!(
            cmd.last_transition().map(|x| x.cause),
            Some("the estimate came back after a loss in flight")
        );
        assert_same_start(
            &old.trajectory.flat_output(landing.t0_s),
            &landing.trajectory.flat_output(landing.t0_s),
            "landing after the loss",
        );
        assert!(run_until(&mut cmd, &mut fl, &mut t, 60.0, |c| c.state()
            == FlightState::Disarmed));
        let end = fl.estimate(t);
        assert!((end.position.z - cmd.params().ground_z_m).abs() < 1e-9);
    }

    #[test]
    fn a_failsafe_allows_only_land_hold_and_estop_and_arm_waits_for_the_estimate() {
        let (mut cmd, mut fl, t) = fly_to(FlightState::Disarmed);
        fl.std_m = 0.8;
        let err = ask(&mut cmd, &mut fl, t, &Request::Arm).expect_err("not converged");
        assert_eq!(
            err.to_string(),
            "arm refused: the estimate has not converged (position std 0.8 m > 0.2 m; wait, or \
             raise commander.converged_position_std_m)"
        );
        fl.std_m = 0.05;
        fl.failsafe = true;
        let err = ask(&mut cmd, &mut fl, t, &Request::Arm).expect_err("failsafe");
        assert_eq!(
            err.to_string(),
            "arm refused: a failsafe is active (wait until it clears)"
        );
        fl.failsafe = false;
        let mut uninitialised = fl.observe(t);
        if let Some(e) = uninitialised.estimate.as_mut() {
            e.initialized = false;
        }
        let err = cmd
            .request(&Request::Arm, &uninitialised)
            .expect_err("not initialised");
        assert_eq!(
            err.to_string(),
            "arm refused: the estimator has not initialised (wait for it)"
        );
        let (mut cmd, mut fl, t) = fly_to(FlightState::Holding);
        fl.failsafe = true;
        let err = ask(&mut cmd, &mut fl, t, &goto(1.0, 0.0, -1.5)).expect_err("failsafe");
        assert_eq!(
            err.to_string(),
            "goto refused: a failsafe is active (only land, hold or estop until it clears)"
        );
        assert!(ask(&mut cmd, &mut fl, t, &Request::Land).is_ok_and(|i| i.is_some()));
        assert!(ask(&mut cmd, &mut fl, t + 0.5, &Request::Hold).is_ok_and(|i| i.is_some()));
        assert_eq!(cmd.state(), FlightState::Holding);
    }

    #[test]
    fn takeoff_heights_out_of_range_are_refused_with_the_limit() {
        let (mut cmd, mut fl, t) = fly_to(FlightState::Armed);
        for (h, text) in [
            (
                0.0,
                "takeoff refused: height_m must be in (0, 10] m (commander.max_takeoff_height_m), got 0 m",
            ),
            (
                12.0,
                "takeoff refused: height_m must be in (0, 10] m (commander.max_takeoff_height_m), got 12 m",
            ),
            (
                f64::NAN,
                "takeoff refused: height_m must be in (0, 10] m (commander.max_takeoff_height_m), got NaN m",
            ),
        ] {
            let err =
                ask(&mut cmd, &mut fl, t, &Request::Takeoff { height_m: h }).expect_err("refused");
            assert_eq!(err.to_string(), text);
        }
        let intent = ask(&mut cmd, &mut fl, t, &Request::Takeoff { height_m: 10.0 })
            .expect("the largest height")
            .expect("an intent");
        let end = intent.trajectory.flat_output(intent.trajectory.t_end());
        assert!((end.rho[0] - Vector3::new(0.0, 0.0, -10.0)).norm() < 1e-9);
        // The climb peaks at exactly the take-off speed (rest to rest).
        let v_max = (0..=4000)
            .map(|i| {
                let tt =
                    intent.t0_s + (intent.trajectory.t_end() - intent.t0_s) * i as f64 / 4000.0;
                intent.trajectory.flat_output(tt).rho[1].norm()
            })
            .fold(0.0, f64::max);
        assert!(
            (v_max - cmd.params().takeoff_speed_m_s).abs() < 1e-6,
            "{v_max}"
        );
    }

    #[test]
    fn touch_down_needs_the_ground_and_rest_for_the_configured_time_after_the_landing_ends() {
        let params = CommanderParams {
            disarm_on_landing: false,
            ..CommanderParams::default()
        };
        let mut cmd = commander_with(params);
        let mut fl = PerfectFlight::new(Vector3::zeros());
        let mut t = 0.0;
        for r in [Request::Arm, Request::Takeoff { height_m: 1.0 }] {
            ask(&mut cmd, &mut fl, t, &r).expect("accepted");
        }
        assert!(run_until(&mut cmd, &mut fl, &mut t, 30.0, |c| c.state()
            == FlightState::Holding));
        let land = ask(&mut cmd, &mut fl, t, &Request::Land)
            .expect("accepted")
            .expect("intent");
        let t_end = land.trajectory.t_end();
        assert!(run_until(&mut cmd, &mut fl, &mut t, 60.0, |c| c.state()
            == FlightState::Landed));
        // Exactly touchdown_s after the reference's end (to a step).
        assert!(
            (t - t_end - params.touchdown_s).abs() <= 1.5 * DT,
            "{t} vs {t_end}"
        );
        // Without disarm_on_landing it stays landed, armed; a new take-off is allowed.
        assert!(!run_until(&mut cmd, &mut fl, &mut t, 2.0, |c| c.state()
            != FlightState::Landed));
        assert!(cmd.intent().is_some_and(|i| i.armed));
        assert!(ask(&mut cmd, &mut fl, t, &Request::Takeoff { height_m: 1.0 }).is_ok());
        // The estimate off the ground (a higher ground than configured): no touch-down.
        assert!(run_until(&mut cmd, &mut fl, &mut t, 30.0, |c| c.state()
            == FlightState::Holding));
        ask(&mut cmd, &mut fl, t, &Request::Land).expect("accepted");
        let mut seen = false;
        let end = t + 40.0;
        while t < end {
            t += DT;
            let mut obs = fl.observe(t);
            if let Some(e) = obs.estimate.as_mut() {
                e.position.z = e.position.z.min(-0.2);
            }
            cmd.observe(&obs);
            seen |= cmd.state() != FlightState::Landing;
        }
        assert!(!seen, "no touch-down 0.2 m above the ground");
    }

    #[test]
    fn a_rotor_model_refuses_what_its_rotors_cannot_fly() {
        // An X quad (arm 0.13 m, drag-to-thrust 0.016 m): rotor thrusts from (f, τ).
        let (l, c) = (0.13, 0.016);
        let allocation = Matrix4::from_fn(|i, j| {
            let signs = [
                (1.0, 1.0, 1.0),
                (-1.0, -1.0, 1.0),
                (1.0, -1.0, -1.0),
                (-1.0, 1.0, -1.0),
            ];
            let (sx, sy, sz) = signs[i];
            [0.25, sx / (4.0 * l), sy / (4.0 * l), sz / (4.0 * c)][j]
        });
        let mut model = *commander().model();
        model.rotors = Some(RotorModel {
            allocation,
            min_n: 0.05,
            max_n: 1.2,
        });
        let mut cmd = Commander::new(CommanderParams::default(), model).expect("valid");
        let mut fl = PerfectFlight::new(Vector3::zeros());
        ask(&mut cmd, &mut fl, 0.0, &Request::Arm).expect("hover needs 1.18 N per rotor");
        let err = ask(&mut cmd, &mut fl, 0.0, &Request::Takeoff { height_m: 1.5 })
            .expect_err("the climb's 0.26 m/s² needs 1.21 N per rotor");
        assert!(
            err.to_string().contains("rotor thrust") && err.to_string().contains("> 1.200 N"),
            "{err}"
        );
        let mut bad = model;
        bad.rotors = Some(RotorModel {
            allocation,
            min_n: 2.0,
            max_n: 1.0,
        });
        let err = Commander::new(CommanderParams::default(), bad).expect_err("min above max");
        assert!(
            err.to_string()
                .starts_with("model.rotors needs finite min_n < max_n"),
            "{err}"
        );
        bad.rotors = None;
        bad.m_hat = -1.0;
        let err = Commander::new(CommanderParams::default(), bad).expect_err("negative mass");
        assert!(
            err.to_string().starts_with("model.m_hat must be positive"),
            "{err}"
        );
    }

    #[derive(Clone, Debug)]
    enum Op {
        Wait(f64),
        Ask(Request),
        /// No estimate for this long (s), then back.
        Lose(f64),
        /// A failsafe for this long (s), then cleared.
        Failsafe(f64),
        Std(f64),
        /// A request with a non-finite time or a non-finite estimate.
        Garbage(Request, bool),
    }

    fn arb_request() -> impl Strategy<Value = Request> {
        let position = (-6.0..6.0_f64, -6.0..6.0_f64, -5.0..0.5_f64)
            .prop_map(|(x, y, z)| Vector3::new(x, y, z));
        let waypoint = (
            position.clone(),
            proptest::option::of(-4.0..4.0_f64),
            prop_oneof![3 => Just(0.0), 1 => 0.1..1.5_f64],
        )
            .prop_map(|(p, yaw, hold_s)| Waypoint {
                yaw,
                hold_s,
                ..Waypoint::at(p)
            });
        prop_oneof![
            1 => Just(Request::Arm),
            1 => prop_oneof![3 => Just(1.5), 1 => -1.0..12.0_f64]
                .prop_map(|height_m| Request::Takeoff { height_m }),
            5 => (
                position,
                proptest::option::of(-4.0..4.0_f64),
                proptest::option::of(-1.0..8.0_f64)
            )
                .prop_map(|(position, yaw, speed)| Request::Goto {
                    position,
                    yaw,
                    speed
                }),
            3 => (
                proptest::collection::vec(waypoint, 0..5),
                proptest::option::of(0.1..4.0_f64),
                proptest::option::of(0.1..6.0_f64),
            )
                .prop_map(|(waypoints, speed_m_s, acceleration_m_s2)| Request::Waypoints {
                    waypoints,
                    speed_m_s,
                    acceleration_m_s2,
                }),
            2 => Just(Request::Hold),
            2 => Just(Request::Land),
            1 => Just(Request::Disarm),
        ]
    }

    fn arb_op() -> impl Strategy<Value = Op> {
        prop_oneof![
            8 => prop_oneof![3 => 0.002..1.0_f64, 1 => 1.0..15.0_f64].prop_map(Op::Wait),
            12 => arb_request().prop_map(Op::Ask),
            1 => Just(Op::Ask(Request::Estop)),
            1 => (0.002..2.0_f64).prop_map(Op::Lose),
            1 => (0.002..2.0_f64).prop_map(Op::Failsafe),
            1 => prop_oneof![0.01..0.19_f64, 0.3..1.0_f64].prop_map(Op::Std),
            1 => (arb_request(), any::<bool>()).prop_map(|(r, t)| Op::Garbage(r, t)),
        ]
    }

    /// Most runs start by taking off (so that the random part happens in the air).
    fn arb_ops() -> impl Strategy<Value = Vec<Op>> {
        (
            prop_oneof![4 => Just(true), 1 => Just(false)],
            proptest::collection::vec(arb_op(), 1..30),
        )
            .prop_map(|(airborne, rest)| {
                let mut ops = Vec::new();
                if airborne {
                    ops.extend([
                        Op::Ask(Request::Arm),
                        Op::Ask(Request::Takeoff { height_m: 2.0 }),
                        Op::Wait(10.0),
                    ]);
                }
                ops.extend(rest);
                ops
            })
    }

    /// An intent is finite, its ids follow on, and an armed one after an armed one starts at
    /// the previous one's value at its `t0`.
    fn check_intent(last: &mut Option<Intent>, intent: &Intent) -> Result<(), TestCaseError> {
        let traj = &intent.trajectory;
        prop_assert!(intent.t0_s.is_finite() && traj.t_end().is_finite());
        for seg in traj.segments() {
            prop_assert!(seg.coefficients.iter().flatten().all(|c| c.is_finite()));
        }
        for i in 0..=20 {
            let t = traj.t0() + (traj.t_end() - traj.t0()) * i as f64 / 20.0;
            let f = traj.flat_output(t);
            prop_assert!(f.rho.iter().all(|v| v.iter().all(|x| x.is_finite())));
            prop_assert!(f.psi.iter().all(|x| x.is_finite()));
        }
        if let Some(prev) = last.as_ref() {
            prop_assert_eq!(intent.id, prev.id + 1);
            if prev.armed && intent.armed {
                assert_same_start(
                    &prev.trajectory.flat_output(intent.t0_s),
                    &traj.flat_output(intent.t0_s),
                    "consecutive armed intents",
                );
                prop_assert!(intent.t0_s >= prev.t0_s);
            }
        } else {
            prop_assert_eq!(intent.id, 1);
        }
        *last = Some(intent.clone());
        Ok(())
    }

    /// Observes every step for `secs`, checking every intent.
    fn step(
        cmd: &mut Commander,
        fl: &mut PerfectFlight,
        t: &mut f64,
        secs: f64,
        last: &mut Option<Intent>,
    ) -> Result<(), TestCaseError> {
        let end = *t + secs;
        while *t < end {
            *t += DT;
            let obs = fl.observe(*t);
            if let Some(i) = cmd.observe(&obs) {
                check_intent(last, &i)?;
                fl.push(Some(i));
            }
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn no_sequence_of_requests_and_observations_breaks_the_commander(ops in arb_ops()) {
            let mut cmd = commander();
            let mut fl = PerfectFlight::new(Vector3::zeros());
            let mut t = 0.0_f64;
            let mut last: Option<Intent> = None;
            for op in ops {
                match op {
                    Op::Wait(secs) => step(&mut cmd, &mut fl, &mut t, secs, &mut last)?,
                    Op::Ask(r) => {
                        let obs = fl.observe(t);
                        match cmd.request(&r, &obs) {
                            Ok(Some(i)) => {
                                check_intent(&mut last, &i)?;
                                fl.push(Some(i));
                            }
                            Ok(None) => {}
                            Err(refusal) => {
                                let text = refusal.to_string();
                                prop_assert!(text.starts_with(&format!("{} refused: ", r.name())), "{}", text);
                                prop_assert_eq!(cmd.intent(), last.as_ref());
                            }
                        }
                    }
                    Op::Lose(secs) => {
                        fl.lost = true;
                        step(&mut cmd, &mut fl, &mut t, secs, &mut last)?;
                        fl.lost = false;
                    }
                    Op::Failsafe(secs) => {
                        fl.failsafe = true;
                        step(&mut cmd, &mut fl, &mut t, secs, &mut last)?;
                        fl.failsafe = false;
                    }
                    Op::Std(s) => fl.std_m = s,
                    Op::Garbage(r, bad_time) => {
                        let mut obs = fl.observe(t);
                        if bad_time {
                            obs.t_s = f64::NAN;
                        } else if let Some(e) = obs.estimate.as_mut() {
                            e.position.x = f64::INFINITY;
                        }
                        if let Some(i) = cmd.observe(&obs) {
                            check_intent(&mut last, &i)?;
                            fl.push(Some(i));
                        }
                        if let Ok(Some(i)) = cmd.request(&r, &obs) {
                            check_intent(&mut last, &i)?;
                            fl.push(Some(i));
                        }
                    }
                }
                // The state and the newest intent agree.
                let armed = cmd.intent().map(|i| i.armed);
                match cmd.state() {
                    FlightState::Disarmed => prop_assert!(armed != Some(true)),
                    FlightState::Emergency => prop_assert_eq!(armed, Some(false)),
                    _ => prop_assert_eq!(armed, Some(true)),
                }
                prop_assert_eq!(cmd.intent(), last.as_ref());
            }
        }
    }
}
