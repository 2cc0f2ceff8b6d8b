//! The commander: the flight state machine of `se3-commander` and its mission script, pure
//! logic (no I/O, no clock: time comes in with each [`Observation`]). The node that runs it
//! feeds it every estimate ([`Commander::observe`]) and every operator request
//! ([`Commander::request`]) and sends each new [`Intent`] to the controller.
//!
//! - [`config`]: `[commander]` ([`CommanderConfig`] → [`CommanderParams`]).
//! - [`machine`]: [`Commander`], [`FlightState`], [`Request`], [`Observation`], [`Intent`],
//!   [`Refusal`].
//! - [`plan`]: the rules that make each new reference (stop, take-off, land, goto, waypoints).
//! - [`mission`]: a mission file ([`MissionFile`] → [`Mission`]) and the [`MissionScript`]
//!   that flies it one request at a time.
//!
//! # States
//!
//! | state | the vehicle | the reference (the newest intent) |
//! |---|---|---|
//! | `disarmed` | on the ground, motors off | unarmed |
//! | `armed` | on the ground, motors on | constant where it stands |
//! | `taking_off` | climbing | straight up, rest to rest |
//! | `holding` | airborne | ends (or has ended) at rest |
//! | `flying` | airborne | a goto or waypoints, ends at rest |
//! | `landing` | descending | a stop if it moved, then straight down to the ground |
//! | `landed` | on the ground, motors on | the landing's end, on the ground |
//! | `emergency` | motors off, latched | unarmed |
//!
//! # Requests ([`Commander::request`])
//!
//! Preconditions are checked in the order of the table's columns and the first one that fails
//! is the [`Refusal`] (its `Display` names it and what would make it pass: `"takeoff refused:
//! state is disarmed (arm first)"`); a refusal changes nothing, the current intent included.
//! "Estimate" means present, initialised and finite; "converged" adds a position standard
//! deviation of at most `converged_position_std_m`; "at rest" an estimated speed of at most
//! `touchdown_speed_m_s`. Every trajectory passes the feasibility check
//! ([`check_trajectory`](crate::trajectory::check_trajectory): thrust floor, Remark 11 with the
//! law's `u_bound`, tilt, rotors if modelled, speed) before it is accepted.
//!
//! | request | from | to | failsafe | estimate | arguments and plan | new reference |
//! |---|---|---|---|---|---|---|
//! | `Arm` | disarmed | armed | refused | converged, at rest | — | constant at the estimated position and yaw |
//! | `Takeoff { height_m }` | armed, landed | taking_off | refused | converged | `0 < height_m ≤ max_takeoff_height_m`, above the reference | rest to rest to `height_m` above the ground at the reference's `x, y` |
//! | `Goto { position, yaw, speed }` | holding, flying | flying | refused | estimate | speed positive; target at least `min_height_m` up; the trajectory no lower than that (or its start) | minimum snap to the point |
//! | `Waypoints { … }` | holding, flying | flying | refused | estimate | not empty, the last without a velocity; as goto | minimum snap through them |
//! | `Hold` | taking_off, flying, landing | holding | allowed | — | — | the stop (hold rule, [`plan`]) |
//! | `Land` | taking_off, holding, flying | landing | allowed | — | — | the stop if moving, then down to `ground_z_m` at the landing speed |
//! | `Disarm` | armed, landed | disarmed | allowed | — | — | unarmed |
//! | `Disarm` | emergency | disarmed | allowed | at rest | — | (unarmed already) |
//! | `Estop` | every state but emergency | emergency | allowed | — | — | unarmed at once: `t0` = the observation time, no lead |
//!
//! Accepted without any change: `Arm` in armed or landed, `Hold` in holding, `Land` in landing
//! or landed, `Disarm` in disarmed, `Estop` in emergency. Every other pair is refused naming
//! the state (`Disarm` and `Arm` in the air: "the vehicle is flying"); in an emergency only
//! `Disarm` (at rest) leaves it. While the estimate is lost in flight (below) only `Land` and
//! `Estop` are accepted.
//!
//! # Autonomous transitions ([`Commander::observe`], on every estimate; at most one per call)
//!
//! | from | to | when | intent |
//! |---|---|---|---|
//! | taking_off | holding | the take-off reference has ended (`t_s ≥ t_end`) | — |
//! | flying | holding | the trajectory has ended | — |
//! | landing | landed | the landing reference has ended and the estimate has stayed within `touchdown_height_m` of `ground_z_m` at most at `touchdown_speed_m_s` for `touchdown_s` | — |
//! | landed | disarmed | `disarm_on_landing` (at the next observation) | unarmed |
//! | taking_off, holding, flying, landing | (unchanged) | no usable estimate: the loss is remembered and nothing else is done (the controller's failsafe ladder acts meanwhile) | — |
//! | taking_off, holding, flying | landing | the estimate is back after such a loss (a landing that fails its check is tried again at the next estimate) | the landing |
//!
//! A landing during which the estimate was lost carries on when it returns.
//!
//! # How a new reference starts
//!
//! An intent made at observation time `t_s` starts at `t0 = t_s + lead_s` (never before the
//! newest intent's own `t0`), so that it reaches the controller before it is due. Its
//! trajectory is planned from `F`, the newest armed intent's flat output at `t0` — `ρ_r` through
//! the snap, `ψ_r` through `ψ_r''` —, and [`min_snap`](crate::trajectory::min_snap()) makes the
//! new polynomial's value and derivatives at `t0` exactly `F`'s (its first coefficients are
//! `F`'s derivatives), so the reference sample (7) and everything the law reads are
//! continuous at `t0`: a change in flight never makes a jump (`docs/controller-math.md`, "A
//! re-plan makes no jump"). The newest intent replaces every earlier one from its `t0` on (the
//! controller flies the previous one until then). `Arm` starts from the estimate (the
//! intent before it was unarmed); `Estop` starts at once.

pub mod config;
pub mod machine;
pub mod mission;
pub mod node;
pub mod plan;

#[cfg(test)]
mod flight;

pub use config::{CommanderConfig, CommanderParams};
pub use machine::{
    Commander, CommanderModel, EstimateView, FlightState, Intent, Observation, Refusal, Request,
    RotorModel, Transition,
};
pub use mission::{
    Mission, MissionEvent, MissionFile, MissionScript, MissionStatus, MissionStep, MissionWaypoint,
};
