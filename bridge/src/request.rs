//! The operator requests as they come over Zenoh: one JSON object per query,
//! `{"request": "goto", "x": 1.0, "y": 0.0, "z": -1.5, "yaw": 0.5, "speed": 1.0}`,
//! turned into the same [`OperatorRequest`] (and checked the same way) as `se3 cmd`'s
//! arguments, and the reply the bridge sends back.
//!
//! | request | fields |
//! |---|---|
//! | `arm`, `hold`, `land`, `disarm`, `estop` | none |
//! | `takeoff` | `height_m` |
//! | `goto` | `x`, `y`, `z` (NED, m), optional `yaw` (rad), `speed` (m/s) |
//! | `waypoints` | `waypoints: [{position_m: [x, y, z], yaw_rad?, hold_s?}]`, optional `speed_m_s`, `acceleration_m_s2` |

use anyhow::{Context, Result};
use se3_core::msg::{OperatorRequest, RequestReply};
use se3_tools::cmd::{self, CmdRequest, WaypointsFile};
use serde::{Deserialize, Serialize};

/// A request as sent over Zenoh.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(tag = "request", rename_all = "lowercase", deny_unknown_fields)]
pub enum WireRequest {
    // The field-less requests are empty structs, not unit variants: serde does not refuse
    // unknown fields beside the tag of an internally tagged unit variant.
    Arm {},
    Takeoff {
        height_m: f64,
    },
    Goto {
        x: f64,
        y: f64,
        z: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        yaw: Option<f64>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        speed: Option<f64>,
    },
    Waypoints {
        waypoints: Vec<WireWaypoint>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        speed_m_s: Option<f64>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        acceleration_m_s2: Option<f64>,
    },
    Hold {},
    Land {},
    Disarm {},
    Estop {},
}

/// One waypoint of a `waypoints` request (as in a `se3 cmd waypoints` file).
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WireWaypoint {
    pub position_m: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub yaw_rad: Option<f64>,
    #[serde(default)]
    pub hold_s: f64,
}

impl WireRequest {
    /// From `se3 cmd`'s arguments (`file_text`: a waypoints file's contents).
    pub fn from_cmd(r: &CmdRequest, file_text: Option<&str>) -> Result<Self> {
        Ok(match r {
            CmdRequest::Arm => WireRequest::Arm {},
            CmdRequest::Takeoff { height_m } => WireRequest::Takeoff {
                height_m: *height_m,
            },
            CmdRequest::Goto {
                x,
                y,
                z,
                yaw,
                speed,
            } => WireRequest::Goto {
                x: *x,
                y: *y,
                z: *z,
                yaw: *yaw,
                speed: *speed,
            },
            CmdRequest::Waypoints { file } => {
                let text = file_text.context("no waypoints file text")?;
                let f: WaypointsFile = toml::from_str(text)
                    .with_context(|| format!("invalid waypoints file {}", file.display()))?;
                WireRequest::Waypoints {
                    waypoints: f
                        .waypoints
                        .iter()
                        .map(|w| WireWaypoint {
                            position_m: w.position_m,
                            yaw_rad: w.yaw_rad,
                            hold_s: w.hold_s,
                        })
                        .collect(),
                    speed_m_s: f.speed_m_s,
                    acceleration_m_s2: f.acceleration_m_s2,
                }
            }
            CmdRequest::Hold => WireRequest::Hold {},
            CmdRequest::Land => WireRequest::Land {},
            CmdRequest::Disarm => WireRequest::Disarm {},
            CmdRequest::Estop => WireRequest::Estop {},
        })
    }

    /// The request's name (`goto`, ...).
    pub fn name(&self) -> &'static str {
        match self {
            WireRequest::Arm {} => "arm",
            WireRequest::Takeoff { .. } => "takeoff",
            WireRequest::Goto { .. } => "goto",
            WireRequest::Waypoints { .. } => "waypoints",
            WireRequest::Hold {} => "hold",
            WireRequest::Land {} => "land",
            WireRequest::Disarm {} => "disarm",
            WireRequest::Estop {} => "estop",
        }
    }

    /// The commander's request, checked exactly as `se3 cmd` checks its own.
    pub fn to_operator_request(&self) -> Result<OperatorRequest> {
        let cmd_request = match self {
            WireRequest::Arm {} => CmdRequest::Arm,
            WireRequest::Takeoff { height_m } => CmdRequest::Takeoff {
                height_m: *height_m,
            },
            WireRequest::Goto {
                x,
                y,
                z,
                yaw,
                speed,
            } => CmdRequest::Goto {
                x: *x,
                y: *y,
                z: *z,
                yaw: *yaw,
                speed: *speed,
            },
            WireRequest::Waypoints {
                waypoints,
                speed_m_s,
                acceleration_m_s2,
            } => {
                return cmd::waypoints_request(&WaypointsFile {
                    waypoints: waypoints
                        .iter()
                        .map(|w| cmd::WaypointEntry {
                            position_m: w.position_m,
                            yaw_rad: w.yaw_rad,
                            hold_s: w.hold_s,
                        })
                        .collect(),
                    speed_m_s: *speed_m_s,
                    acceleration_m_s2: *acceleration_m_s2,
                });
            }
            WireRequest::Hold {} => CmdRequest::Hold,
            WireRequest::Land {} => CmdRequest::Land,
            WireRequest::Disarm {} => CmdRequest::Disarm,
            WireRequest::Estop {} => CmdRequest::Estop,
        };
        cmd::build_request(&cmd_request, None)
    }
}

/// What became of a request, as the bridge replies it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    Accepted,
    /// The commander refused it (the reason says why).
    Refused,
    /// Not JSON, not a request, or a bad argument: never reached the commander.
    BadRequest,
    /// Over the bridge's request rate: never reached the commander.
    RateLimited,
    NoCommander,
    /// The commander did not answer within `requests.timeout_s`.
    NoReply,
}

/// The bridge's reply (JSON): `se3 cmd --json`'s fields plus the outcome.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
pub struct WireReply {
    /// The request's name, accepted, the flight state after it (`?` when the commander
    /// did not answer) and the reason.
    #[serde(flatten)]
    pub reply: cmd::Reply,
    pub outcome: Outcome,
}

impl WireReply {
    /// A reply the bridge gives itself (the commander never saw the request).
    pub fn without_commander(request: &str, outcome: Outcome, reason: impl Into<String>) -> Self {
        Self {
            reply: cmd::Reply {
                request: request.to_string(),
                accepted: false,
                state: "?".to_string(),
                reason: reason.into(),
            },
            outcome,
        }
    }

    /// The commander's reply.
    pub fn from_commander(request: &OperatorRequest, reply: &RequestReply) -> Self {
        let reply = cmd::Reply::from_commander(request, reply);
        let outcome = if reply.accepted {
            Outcome::Accepted
        } else {
            Outcome::Refused
        };
        Self { reply, outcome }
    }

    /// `se3 cmd`'s exit code for this reply.
    pub fn exit_code(&self) -> i32 {
        match self.outcome {
            Outcome::Accepted => 0,
            Outcome::NoCommander => cmd::EXIT_NO_COMMANDER,
            Outcome::BadRequest => 2,
            Outcome::Refused | Outcome::RateLimited => cmd::EXIT_REFUSED,
            Outcome::NoReply => cmd::EXIT_NO_REPLY,
        }
    }
}

/// Parses a query's payload; the error is the reply's reason.
pub fn parse(payload: &[u8]) -> Result<WireRequest, String> {
    let text = std::str::from_utf8(payload).map_err(|_| "the payload is not UTF-8".to_string())?;
    serde_json::from_str(text)
        .map_err(|e| format!("not a request ({e}): e.g. {{\"request\": \"hold\"}}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use se3_core::msg::{RequestKind, Vec3};

    #[test]
    fn a_goto_is_the_same_request_as_se3_cmds() {
        let w = parse(br#"{"request": "goto", "x": 1.0, "y": -2.0, "z": -1.5, "yaw": 0.5}"#)
            .expect("parses");
        let r = w.to_operator_request().expect("valid");
        let c = cmd::build_request(
            &CmdRequest::Goto {
                x: 1.0,
                y: -2.0,
                z: -1.5,
                yaw: Some(0.5),
                speed: None,
            },
            None,
        )
        .expect("valid");
        assert_eq!(r, c);
        assert_eq!(
            r.position_m,
            Vec3 {
                x: 1.0,
                y: -2.0,
                z: -1.5
            }
        );
    }

    #[test]
    fn every_request_round_trips_through_json() {
        let all = [
            WireRequest::Arm {},
            WireRequest::Takeoff { height_m: 1.5 },
            WireRequest::Goto {
                x: 1.0,
                y: 2.0,
                z: -3.0,
                yaw: None,
                speed: Some(1.0),
            },
            WireRequest::Waypoints {
                waypoints: vec![WireWaypoint {
                    position_m: [1.0, 0.0, -1.5],
                    yaw_rad: Some(0.3),
                    hold_s: 1.0,
                }],
                speed_m_s: None,
                acceleration_m_s2: Some(1.0),
            },
            WireRequest::Hold {},
            WireRequest::Land {},
            WireRequest::Disarm {},
            WireRequest::Estop {},
        ];
        for w in all {
            let text = serde_json::to_string(&w).expect("json");
            assert_eq!(parse(text.as_bytes()).expect("parses"), w, "{text}");
            let r = w.to_operator_request().expect("valid");
            assert_eq!(
                RequestKind::try_from(r.kind).map(|k| k.as_str()),
                Ok(w.name())
            );
        }
    }

    #[test]
    fn bad_requests_are_refused_with_a_reason() {
        assert!(parse(b"\xff").is_err());
        assert!(
            parse(b"goto 1 2 3")
                .expect_err("not json")
                .contains("not a request")
        );
        assert!(parse(br#"{"request": "fly"}"#).is_err());
        assert!(
            parse(br#"{"request": "hold", "now": true}"#).is_err(),
            "unknown field"
        );
        assert!(
            parse(br#"{"request": "takeoff"}"#).is_err(),
            "missing height"
        );
        let nan = WireRequest::Takeoff { height_m: f64::NAN };
        assert!(nan.to_operator_request().is_err());
        let none = WireRequest::Waypoints {
            waypoints: vec![],
            speed_m_s: None,
            acceleration_m_s2: None,
        };
        let e = none.to_operator_request().expect_err("empty");
        assert!(format!("{e:#}").contains("0 waypoints"), "{e:#}");
    }

    #[test]
    fn outcomes_map_to_se3_cmds_exit_codes() {
        let r = |o| WireReply::without_commander("hold", o, "").exit_code();
        assert_eq!(r(Outcome::Accepted), 0);
        assert_eq!(r(Outcome::NoCommander), 1);
        assert_eq!(r(Outcome::BadRequest), 2);
        assert_eq!(r(Outcome::Refused), 3);
        assert_eq!(r(Outcome::RateLimited), 3);
        assert_eq!(r(Outcome::NoReply), 4);
    }
}
