//! `se3 cmd`: one operator request to the commander of a running stack (arm, take off,
//! go to, fly waypoints, hold, land, disarm, emergency stop), answered with accepted or
//! refused and the reason, over the `operator` request-response service
//! (docs/message-contract.md).
//!
//! Exit codes: 0 accepted; 1 no commander on this instance; 2 a bad request (arguments,
//! a waypoints file); 3 refused by the commander (the reason is printed); 4 no reply within
//! `--timeout`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use iceoryx2::node::Node;
use iceoryx2::prelude::*;
use se3_core::msg::{
    FlightMode, OperatorRequest, ProcessKind, REQUEST_MAX_WAYPOINTS, RequestKind, RequestReply,
    RequestWaypoint, Vec3,
};
use se3_core::names;
use se3_core::topics::Topic;
use se3_node::{channel, logging};
use serde::{Deserialize, Serialize};

use crate::topics::Target;

/// Exit code: no commander answers on this instance.
pub const EXIT_NO_COMMANDER: i32 = 1;
/// Exit code: the commander refused the request.
pub const EXIT_REFUSED: i32 = 3;
/// Exit code: no reply within the timeout.
pub const EXIT_NO_REPLY: i32 = 4;

/// `se3 cmd [--instance NAME] REQUEST`.
#[derive(Clone, Debug, clap::Args)]
pub struct CmdArgs {
    /// Stack instance.
    #[arg(long, value_name = "NAME", default_value = "default", global = true)]
    pub instance: String,
    /// iceoryx2 file prefix of the stack (default: iceoryx2's).
    #[arg(long, value_name = "PREFIX", global = true)]
    pub iceoryx_prefix: Option<String>,
    /// Longest wait for the commander's reply, s.
    #[arg(long, value_name = "S", default_value_t = 2.0, global = true)]
    pub timeout: f64,
    /// The reply as one JSON object.
    #[arg(long, global = true)]
    pub json: bool,
    /// Send the request through a Zenoh bridge instead (this Zenoh client config file,
    /// JSON5, with the operator's credentials; runs `se3-bridge cmd`; see docs/bridge.md).
    #[arg(
        long,
        value_name = "FILE",
        global = true,
        conflicts_with = "iceoryx_prefix"
    )]
    pub zenoh: Option<PathBuf>,
    #[command(subcommand)]
    pub request: CmdRequest,
}

/// What to ask the commander for.
#[derive(Clone, Debug, PartialEq, clap::Subcommand)]
pub enum CmdRequest {
    /// Arm the vehicle on the ground (needs a converged estimate and no failsafe).
    Arm,
    /// Take off to a height above the ground, m.
    Takeoff {
        #[arg(value_name = "HEIGHT_M")]
        height_m: f64,
    },
    /// Fly to a point (NED, m: z is down, so 1.5 m up is -1.5).
    Goto {
        #[arg(allow_negative_numbers = true)]
        x: f64,
        #[arg(allow_negative_numbers = true)]
        y: f64,
        #[arg(allow_negative_numbers = true)]
        z: f64,
        /// Heading there, rad (default: keep the current one).
        #[arg(long, allow_negative_numbers = true)]
        yaw: Option<f64>,
        /// Peak speed, m/s (default: the commander's).
        #[arg(long)]
        speed: Option<f64>,
    },
    /// Fly through the waypoints of a TOML file (`[[waypoints]]` with `position_m`, optional
    /// `yaw_rad` and `hold_s`; optional top-level `speed_m_s`, `acceleration_m_s2`).
    Waypoints { file: PathBuf },
    /// Stop and hold where the reference can stop.
    Hold,
    /// Land where the vehicle is.
    Land,
    /// Disarm on the ground.
    Disarm,
    /// Emergency stop: zero thrust at once, in any state.
    Estop,
}

/// A `se3 cmd waypoints` file.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaypointsFile {
    pub waypoints: Vec<WaypointEntry>,
    #[serde(default)]
    pub speed_m_s: Option<f64>,
    #[serde(default)]
    pub acceleration_m_s2: Option<f64>,
}

/// One `[[waypoints]]` entry of a [`WaypointsFile`].
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaypointEntry {
    /// NED, m.
    pub position_m: [f64; 3],
    #[serde(default)]
    pub yaw_rad: Option<f64>,
    #[serde(default)]
    pub hold_s: f64,
}

/// The reply as printed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Reply {
    pub request: String,
    pub accepted: bool,
    pub state: String,
    pub reason: String,
}

impl Reply {
    /// The commander's `reply` to `request`.
    pub fn from_commander(request: &OperatorRequest, reply: &RequestReply) -> Self {
        Self {
            request: RequestKind::try_from(request.kind)
                .map_or("?", |k| k.as_str())
                .to_string(),
            accepted: reply.accepted == 1,
            state: FlightMode::try_from(reply.state).map_or("?".to_string(), |m| m.to_string()),
            reason: reply.reason().to_string(),
        }
    }

    /// The line `se3 cmd` prints: `takeoff: refused (state disarmed): <reason>`.
    pub fn line(&self) -> String {
        format!(
            "{}: {} (state {}){}",
            self.request,
            if self.accepted { "accepted" } else { "refused" },
            self.state,
            if self.reason.is_empty() {
                String::new()
            } else {
                format!(": {}", self.reason)
            }
        )
    }
}

/// The wire form of `request` (`file_text`: the waypoints file's contents, if any).
pub fn build_request(request: &CmdRequest, file_text: Option<&str>) -> Result<OperatorRequest> {
    let mut r = OperatorRequest::default();
    let kind = match request {
        CmdRequest::Arm => RequestKind::Arm,
        CmdRequest::Takeoff { height_m } => {
            r.height_m = *height_m;
            RequestKind::Takeoff
        }
        CmdRequest::Goto {
            x,
            y,
            z,
            yaw,
            speed,
        } => {
            r.position_m = Vec3 {
                x: *x,
                y: *y,
                z: *z,
            };
            if let Some(yaw) = yaw {
                (r.yaw_rad, r.has_yaw) = (*yaw, 1);
            }
            r.speed_m_s = speed.unwrap_or(0.0);
            RequestKind::Goto
        }
        CmdRequest::Waypoints { file } => {
            let text = file_text.context("no waypoints file text")?;
            let f: WaypointsFile = toml::from_str(text)
                .with_context(|| format!("invalid waypoints file {}", file.display()))?;
            fill_waypoints(&mut r, &f).with_context(|| file.display().to_string())?;
            RequestKind::Waypoints
        }
        CmdRequest::Hold => RequestKind::Hold,
        CmdRequest::Land => RequestKind::Land,
        CmdRequest::Disarm => RequestKind::Disarm,
        CmdRequest::Estop => RequestKind::Estop,
    };
    r.kind = kind.into();
    r.validate()
        .map_err(|e| anyhow::anyhow!("invalid {} request: {e}", kind.as_str()))?;
    Ok(r)
}

/// A waypoints request from its parsed file (also the form a remote operator sends).
pub fn waypoints_request(f: &WaypointsFile) -> Result<OperatorRequest> {
    let mut r = OperatorRequest::default();
    fill_waypoints(&mut r, f)?;
    r.kind = RequestKind::Waypoints.into();
    r.validate()
        .map_err(|e| anyhow::anyhow!("invalid waypoints request: {e}"))?;
    Ok(r)
}

fn fill_waypoints(r: &mut OperatorRequest, f: &WaypointsFile) -> Result<()> {
    if f.waypoints.is_empty() || f.waypoints.len() > REQUEST_MAX_WAYPOINTS {
        anyhow::bail!(
            "{} waypoints; give 1 to {REQUEST_MAX_WAYPOINTS}",
            f.waypoints.len()
        );
    }
    for (w, e) in r.waypoints.iter_mut().zip(&f.waypoints) {
        *w = RequestWaypoint {
            position_m: nalgebra::Vector3::from(e.position_m).into(),
            yaw_rad: e.yaw_rad.unwrap_or(0.0),
            hold_s: e.hold_s,
            has_yaw: u32::from(e.yaw_rad.is_some()),
            reserved: 0,
        };
    }
    r.n_waypoints = f.waypoints.len() as u32;
    r.speed_m_s = f.speed_m_s.unwrap_or(0.0);
    r.acceleration_m_s2 = f.acceleration_m_s2.unwrap_or(0.0);
    Ok(())
}

/// `se3 cmd`: sends the request, prints the reply; returns the exit code.
pub fn main(args: &CmdArgs) -> Result<i32> {
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        anyhow::bail!("--timeout must be positive, got {}", args.timeout);
    }
    let text = match &args.request {
        CmdRequest::Waypoints { file } => Some(
            std::fs::read_to_string(file)
                .with_context(|| format!("cannot read {}", file.display()))?,
        ),
        _ => None,
    };
    let request = build_request(&args.request, text.as_deref())?;
    let name = RequestKind::try_from(request.kind).map_or("?", |k| k.as_str());
    let target = Target {
        instance: args.instance.clone(),
        iceoryx_prefix: args.iceoryx_prefix.clone(),
    };
    let reply = match send(&target, request, Duration::from_secs_f64(args.timeout))? {
        Sent::NoCommander => {
            eprintln!(
                "se3 cmd: no commander on instance {:?}{}: is a mission stack running (se3 run --mission FILE)?",
                args.instance,
                args.iceoryx_prefix
                    .as_ref()
                    .map_or(String::new(), |p| format!(" (iceoryx prefix {p})"))
            );
            return Ok(EXIT_NO_COMMANDER);
        }
        Sent::NoReply => {
            eprintln!(
                "se3 cmd: {name}: no reply from the commander within {} s",
                args.timeout
            );
            return Ok(EXIT_NO_REPLY);
        }
        Sent::Reply(r) => r,
    };
    let out = Reply::from_commander(&request, &reply);
    if args.json {
        crate::outln!("{}", serde_json::to_string(&out)?)?;
    } else {
        crate::outln!("{}", out.line())?;
    }
    Ok(if out.accepted { 0 } else { EXIT_REFUSED })
}

/// What became of a request.
pub enum Sent {
    NoCommander,
    NoReply,
    Reply(Box<RequestReply>),
}

/// Sends `request` to the commander of `target` and waits up to `timeout` for its reply.
pub fn send(target: &Target, request: OperatorRequest, timeout: Duration) -> Result<Sent> {
    match OperatorClient::connect(target)? {
        None => Ok(Sent::NoCommander),
        Some(client) => client.send(request, timeout),
    }
}

/// A client of the commander's `operator` service, kept for many requests (a
/// bridge's); [`send`] is one request with a client of its own.
pub struct OperatorClient {
    _node: Node<ipc::Service>,
    service: channel::OperatorService<ipc::Service>,
    client: iceoryx2::port::client::Client<ipc::Service, OperatorRequest, (), RequestReply, ()>,
}

impl OperatorClient {
    /// A client of `target`'s commander; `None` when no commander serves there.
    pub fn connect(target: &Target) -> Result<Option<Self>> {
        logging::quiet_iceoryx_logs();
        names::validate_instance(&target.instance)?;
        let cfg = channel::iceoryx_config(target.iceoryx_prefix.as_deref())?;
        let name = names::service_name(&target.instance, Topic::Operator)?;
        let exists = ipc::Service::does_exist(&name, &cfg, MessagingPattern::RequestResponse)
            .map_err(|e| anyhow::anyhow!("cannot look up {}: {e:?}", name.as_str()))?;
        if !exists {
            return Ok(None);
        }
        let node =
            channel::create_node::<ipc::Service>(&cfg, &target.instance, ProcessKind::Other)?;
        let service = channel::open_operator(&node, &target.instance)?;
        if service.dynamic_config().number_of_servers() == 0 {
            return Ok(None);
        }
        let client = service
            .client_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("cannot create the operator client: {e:?}"))?;
        Ok(Some(Self {
            _node: node,
            service,
            client,
        }))
    }

    /// Whether a commander still serves the requests.
    pub fn has_commander(&self) -> bool {
        self.service.dynamic_config().number_of_servers() > 0
    }

    /// Sends `request` and waits up to `timeout` for the reply.
    pub fn send(&self, mut request: OperatorRequest, timeout: Duration) -> Result<Sent> {
        if !self.has_commander() {
            return Ok(Sent::NoCommander);
        }
        request.header.publish_time_ns = se3_core::time::monotonic_ns();
        let pending = self
            .client
            .send_copy(request)
            .map_err(|e| anyhow::anyhow!("cannot send the request: {e:?}"))?;
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Some(r) = pending
                .receive()
                .map_err(|e| anyhow::anyhow!("cannot receive the reply: {e:?}"))?
            {
                let reply = *r.payload();
                reply
                    .validate()
                    .map_err(|e| anyhow::anyhow!("the commander's reply is invalid: {e}"))?;
                return Ok(Sent::Reply(Box::new(reply)));
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        Ok(Sent::NoReply)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_are_encoded_with_their_arguments() {
        let r = build_request(&CmdRequest::Takeoff { height_m: 1.5 }, None).expect("valid");
        assert_eq!((r.kind, r.height_m), (u32::from(RequestKind::Takeoff), 1.5));
        let g = CmdRequest::Goto {
            x: 1.0,
            y: -2.0,
            z: -1.5,
            yaw: Some(0.5),
            speed: None,
        };
        let r = build_request(&g, None).expect("valid");
        assert_eq!(
            r.position_m,
            Vec3 {
                x: 1.0,
                y: -2.0,
                z: -1.5
            }
        );
        assert_eq!((r.has_yaw, r.yaw_rad, r.speed_m_s), (1, 0.5, 0.0));
        let r = build_request(&CmdRequest::Estop, None).expect("valid");
        assert_eq!(r.kind, u32::from(RequestKind::Estop));
    }

    #[test]
    fn a_waypoints_file_is_parsed_strictly() {
        let file = CmdRequest::Waypoints {
            file: "w.toml".into(),
        };
        let text = "speed_m_s = 1.0\n[[waypoints]]\nposition_m = [1.0, 0.0, -1.5]\nhold_s = 0.5\n\
                    [[waypoints]]\nposition_m = [1.0, 1.0, -1.5]\nyaw_rad = 1.0\n";
        let r = build_request(&file, Some(text)).expect("valid");
        assert_eq!(r.n_waypoints, 2);
        assert_eq!(r.used_waypoints()[0].hold_s, 0.5);
        assert_eq!((r.used_waypoints()[1].has_yaw, r.speed_m_s), (1, 1.0));
        let typo = "[[waypoints]]\nposition = [1.0, 0.0, -1.5]\n";
        let e = build_request(&file, Some(typo)).expect_err("unknown key");
        assert!(format!("{e:#}").contains("position"), "{e:#}");
        let e = build_request(&file, Some("waypoints = []\n")).expect_err("empty");
        assert!(format!("{e:#}").contains("0 waypoints"), "{e:#}");
    }

    #[test]
    fn a_non_finite_argument_is_refused_before_sending() {
        let e =
            build_request(&CmdRequest::Takeoff { height_m: f64::NAN }, None).expect_err("refused");
        assert!(format!("{e:#}").contains("request.height_m"), "{e:#}");
    }
}
