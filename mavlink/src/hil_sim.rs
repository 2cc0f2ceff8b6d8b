//! `se3-hil-sim`: the project's plant behind the PX4 simulator interface, the
//! CI peer of `se3-mavlink`. It plays the simulator's side exactly as
//! jMAVSim / Gazebo classic do towards PX4 SITL: listens on TCP, waits for
//! the autopilot's HEARTBEAT, then in lockstep per step `k`:
//! `HIL_STATE_QUATERNION` (+ `HIL_GPS` at 10 Hz) and `HIL_SENSOR` of state
//! `k`, waits for the `HIL_ACTUATOR_CONTROLS` answer, turns its commands into
//! rotor thrusts with its own motor model ([`crate::sim::SimMotors`], same
//! `[mavlink]` table) and steps the plant ([`PlantCore`]) under the wrench of
//! those thrusts. After `run.duration_s` it closes the link and reports.
//!
//! When the link drops (the autopilot died or closed it), it does what a
//! lockstep simulator does while it waits for its answer: it holds the
//! step, accepts the next autopilot that connects (within
//! `--reconnect-timeout-s`), waits for its HEARTBEAT and sends the pending
//! step's messages again, with the same `time_usec`. The plant never steps
//! without an answer.
//!
//! The scenario is read as the plant reads it: `[vehicle]`, `[actuator]`,
//! `[disturbance]`, `[plant]` through `se3_plant::core::plant_params`, the
//! time base and initial state from `[run]` (a resolved file), or, in a plain
//! scenario file, from `[sim]` and `[initial]` with the launcher's rule (the
//! attitude projected onto SO(3)).

use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use mavlink::dialects::common::MavMessage;
use se3_core::msg::{ActuatorCommand, Header};
use se3_node::config::{FailsafeMode, ResolvedConfig, RunSection};
use se3_plant::core::PlantCore;
use serde::Deserialize;

use crate::config::MavlinkConfig;
use crate::sim::{self, SimMotors};
use crate::transport::{Link, Received};

/// Command line of `se3-hil-sim`.
#[derive(Clone, Debug)]
pub struct SimArgs {
    pub config: Option<PathBuf>,
    /// `HOST:PORT` to listen on.
    pub listen: String,
    /// How long to wait for the autopilot to connect and send its HEARTBEAT.
    pub connect_timeout: Duration,
    /// How long to wait for each answer before giving up.
    pub step_timeout: Duration,
    /// After the link dropped: how long to wait for an autopilot to connect
    /// again (zero: a dropped link ends the run).
    pub reconnect_timeout: Duration,
}

/// A reconnection: the step that was pending and how long the link was down.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reconnection {
    pub step: u64,
    pub down_s: f64,
}

/// What a finished run did.
#[derive(Clone, Debug, PartialEq)]
pub struct SimSummary {
    pub steps: u64,
    pub simulated_s: f64,
    pub wall_s: f64,
    pub final_position_m: [f64; 3],
    pub answers: u64,
    /// Answers for another step than the one waited for (ignored).
    pub stray_answers: u64,
    pub lost_frames: u64,
    /// Times the autopilot connected again after the link dropped.
    pub reconnections: Vec<Reconnection>,
}

impl std::fmt::Display for SimSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let p = self.final_position_m;
        write!(
            f,
            "se3-hil-sim: {} steps ({:.3} s simulated) in {:.2} s wall, {} answers ({} stray), \
             {} frames lost, {} reconnections",
            self.steps,
            self.simulated_s,
            self.wall_s,
            self.answers,
            self.stray_answers,
            self.lost_frames,
            self.reconnections.len(),
        )?;
        for r in &self.reconnections {
            write!(f, " (step {} after {:.3} s)", r.step, r.down_s)?;
        }
        write!(
            f,
            ", final position [{:.4}, {:.4}, {:.4}] m",
            p[0], p[1], p[2]
        )
    }
}

/// `[initial]` of a plain scenario file (as `se3 run` reads it).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Initial {
    position_m: Option<[f64; 3]>,
    velocity_body_m_s: Option<[f64; 3]>,
    angular_velocity_rad_s: Option<[f64; 3]>,
    attitude_rows: Option<[[f64; 3]; 3]>,
}

/// The durations of `[sim]` (its other keys are the launcher's).
#[derive(Debug, Deserialize)]
struct SimTable {
    duration_s: Option<f64>,
    control_rate_hz: Option<f64>,
}

/// `[run]` of a resolved file, or the launcher's resolution of `[sim]` + `[initial]`.
pub fn run_section(cfg: &ResolvedConfig) -> Result<RunSection, String> {
    if cfg.table.contains_key("run") {
        return cfg.section("run").map_err(|e| e.to_string());
    }
    let mut run = RunSection::default();
    if let Some(v) = cfg.table.get("sim") {
        let s: SimTable = v.clone().try_into().map_err(|e| format!("[sim]: {e}"))?;
        run.duration_s = s.duration_s.unwrap_or(run.duration_s);
        run.control_rate_hz = s.control_rate_hz.unwrap_or(run.control_rate_hz);
    }
    if let Some(v) = cfg.table.get("initial") {
        let i: Initial = v
            .clone()
            .try_into()
            .map_err(|e| format!("[initial]: {e}"))?;
        run.initial_position_m = i.position_m.unwrap_or(run.initial_position_m);
        run.initial_velocity_body_m_s =
            i.velocity_body_m_s.unwrap_or(run.initial_velocity_body_m_s);
        run.initial_angular_velocity_rad_s = i
            .angular_velocity_rad_s
            .unwrap_or(run.initial_angular_velocity_rad_s);
        if let Some(rows) = i.attitude_rows {
            let m = nalgebra::Matrix3::from_fn(|r, c| rows[r][c]);
            let r = se3_core::so3::nearest_rotation(&m)
                .filter(|_| m.determinant() > 0.0)
                .ok_or_else(|| format!("initial.attitude_rows is not near a rotation: {rows:?}"))?;
            run.initial_attitude_rows = [0, 1, 2].map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)]]);
        }
    }
    Ok(run)
}

/// Runs one simulation against one autopilot connection.
pub fn run(args: &SimArgs, shutdown: &AtomicBool) -> Result<SimSummary, String> {
    let cfg = match &args.config {
        Some(p) => ResolvedConfig::load(p).map_err(|e| e.to_string())?,
        None => ResolvedConfig::default(),
    };
    let mav: MavlinkConfig = cfg.section("mavlink").map_err(|e| e.to_string())?;
    let params = mav.validate().map_err(|e| e.to_string())?;
    let plant = se3_plant::core::plant_params(&cfg).map_err(|e| e.to_string())?;
    let run = run_section(&cfg)?;
    let time = run.validate().map_err(|e| e.to_string())?;
    if !time.dt_ns.is_multiple_of(1000) {
        return Err(format!(
            "run.control_rate_hz = {} gives a period of {} ns, not a whole number of µs (HIL time_usec)",
            run.control_rate_hz, time.dt_ns
        ));
    }
    let dt_us = time.dt_ns / 1000;
    let initial = run.initial_state().map_err(|e| e.to_string())?;
    let motors = SimMotors::new(&params, plant.actuator());
    let home = params.origin;
    let mut core =
        PlantCore::new(plant, initial, time, FailsafeMode::Hover).map_err(|e| e.to_string())?;
    let last = time.ticks_in(run.duration_s);
    let gps_every = (1.0 / (10.0 * time.dt_s)).round().max(1.0) as u64;

    let listener = TcpListener::bind(&args.listen)
        .map_err(|e| format!("cannot listen on {}: {e}", args.listen))?;
    listener.set_nonblocking(true).map_err(|e| e.to_string())?;
    tracing::info!(listen = %args.listen, steps = last + 1, "se3-hil-sim: waiting for the autopilot");
    let mut link = accept_autopilot(&listener, args.connect_timeout, shutdown)?;

    let start = Instant::now();
    let t0_us = 1_000_000u64;
    let (mut answers, mut stray, mut lost_frames) = (0u64, 0u64, 0u64);
    let mut reconnections = Vec::new();
    for k in 0..=last {
        let truth = core.truth();
        let step = StepMessages {
            k,
            time_usec: t0_us + k * dt_us,
            gps: k.is_multiple_of(gps_every),
        };
        // Lockstep: the answer to this step's sensor message, over whichever
        // link is up (a dropped one is replaced and the step sent again).
        let answer = loop {
            match exchange(&mut link, &step, &truth, &home, args, shutdown, &mut stray) {
                Ok(a) => break a,
                Err(Failure::Fatal(e)) => return Err(e),
                Err(Failure::Lost(e)) => {
                    if args.reconnect_timeout.is_zero() {
                        return Err(format!("link lost at step {k}: {e}"));
                    }
                    tracing::warn!(
                        "link lost at step {k}: {e}; holding the step, waiting up to {:?} for the autopilot to reconnect",
                        args.reconnect_timeout
                    );
                    let down = Instant::now();
                    lost_frames += link.lost_frames();
                    link = accept_autopilot(&listener, args.reconnect_timeout, shutdown)?;
                    let down_s = down.elapsed().as_secs_f64();
                    tracing::info!(
                        step = k,
                        "autopilot reconnected after {down_s:.3} s: sending step {k} again"
                    );
                    reconnections.push(Reconnection { step: k, down_s });
                }
            }
        };
        answers += 1;
        if k == last {
            break;
        }
        let thrusts = motors.thrusts(&answer);
        let w = motors.wrench(&thrusts);
        let mut command = ActuatorCommand {
            header: Header {
                tick: k,
                ..Default::default()
            },
            ..Default::default()
        };
        command.set_wrench(&w);
        core.step(Some(&command));
    }
    lost_frames += link.lost_frames();
    let p = core.state().rho;
    Ok(SimSummary {
        steps: last + 1,
        simulated_s: time.time_s(last),
        wall_s: start.elapsed().as_secs_f64(),
        final_position_m: [p.x, p.y, p.z],
        answers,
        stray_answers: stray,
        lost_frames,
        reconnections,
    })
}

/// Accepts one autopilot within `timeout` and waits for its HEARTBEAT (PX4's
/// simulators start sending once it arrived).
fn accept_autopilot(
    listener: &TcpListener,
    timeout: Duration,
    shutdown: &AtomicBool,
) -> Result<Link, String> {
    let deadline = Instant::now() + timeout;
    let addr = listener
        .local_addr()
        .map_or_else(|_| "?".to_string(), |a| a.to_string());
    let stream = loop {
        if shutdown.load(Ordering::Relaxed) {
            return Err("stopped while waiting for the autopilot".into());
        }
        match listener.accept() {
            Ok((s, peer)) => {
                tracing::info!(%peer, "autopilot connected");
                break s;
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if Instant::now() > deadline {
                    return Err(format!(
                        "no autopilot connected to {addr} within {timeout:?}"
                    ));
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            Err(e) => return Err(format!("accept: {e}")),
        }
    };
    stream.set_nonblocking(false).map_err(|e| e.to_string())?;
    let mut link = Link::from_tcp(stream, 1, 51).map_err(|e| e.to_string())?;
    loop {
        if shutdown.load(Ordering::Relaxed) || Instant::now() > deadline {
            return Err("no HEARTBEAT from the autopilot".into());
        }
        let got = link
            .recv()
            .map_err(|e| format!("link lost before the autopilot's HEARTBEAT: {e}"))?;
        if let Received::Message(_, MavMessage::HEARTBEAT(_)) = got {
            return Ok(link);
        }
    }
}

/// What one step sends.
struct StepMessages {
    k: u64,
    time_usec: u64,
    gps: bool,
}

/// Why a step got no answer.
enum Failure {
    /// The link is gone: reconnect and send the step again.
    Lost(String),
    /// Stopped, or no answer within the step timeout.
    Fatal(String),
}

/// Sends step `k` (state, GPS when due, sensor) and waits for its answer.
fn exchange(
    link: &mut Link,
    step: &StepMessages,
    truth: &se3_core::msg::VehicleTruth,
    home: &crate::config::Geodetic,
    args: &SimArgs,
    shutdown: &AtomicBool,
    stray: &mut u64,
) -> Result<mavlink::dialects::common::HIL_ACTUATOR_CONTROLS_DATA, Failure> {
    let k = step.k;
    let send = |link: &Link, m: MavMessage| {
        link.send(&m)
            .map_err(|e| Failure::Lost(format!("send: {e}")))
    };
    send(
        link,
        MavMessage::HIL_STATE_QUATERNION(sim::hil_state(truth, home, step.time_usec)),
    )?;
    if step.gps {
        send(
            link,
            MavMessage::HIL_GPS(sim::hil_gps(truth, home, step.time_usec)),
        )?;
    }
    send(
        link,
        MavMessage::HIL_SENSOR(sim::hil_sensor(truth, step.time_usec)),
    )?;
    let step_deadline = Instant::now() + args.step_timeout;
    loop {
        if shutdown.load(Ordering::Relaxed) {
            return Err(Failure::Fatal(format!("stopped at step {k}")));
        }
        if Instant::now() > step_deadline {
            return Err(Failure::Fatal(format!(
                "no HIL_ACTUATOR_CONTROLS for step {k} within {:?}",
                args.step_timeout
            )));
        }
        match link.recv().map_err(|e| Failure::Lost(e.to_string()))? {
            Received::Message(_, MavMessage::HIL_ACTUATOR_CONTROLS(c)) => {
                if c.time_usec == step.time_usec {
                    return Ok(c);
                }
                *stray += 1;
            }
            Received::Message(..) | Received::Nothing => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Transport;
    use mavlink::dialects::common::{HEARTBEAT_DATA, HIL_ACTUATOR_CONTROLS_DATA};

    fn sim_args(tag: &str, reconnect_timeout: Duration) -> SimArgs {
        let cfg =
            std::env::temp_dir().join(format!("se3-hil-sim-{}-{tag}.toml", std::process::id()));
        // 0.1 s: steps 0..=50.
        std::fs::write(&cfg, "[sim]\nduration_s = 0.1\n").expect("config");
        let port = TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        SimArgs {
            config: Some(cfg),
            listen: format!("127.0.0.1:{port}"),
            connect_timeout: Duration::from_secs(10),
            step_timeout: Duration::from_secs(10),
            reconnect_timeout,
        }
    }

    /// Connects as the autopilot (retrying while the simulator starts) and says hello.
    fn autopilot(args: &SimArgs) -> Link {
        let t = Transport::TcpOut(args.listen.clone());
        for _ in 0..500 {
            if let Ok(link) = Link::open(&t, 1, 1) {
                link.send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()))
                    .expect("heartbeat");
                return link;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        panic!("the simulator does not listen on {}", args.listen);
    }

    fn answer(link: &Link, time_usec: u64) {
        link.send(&MavMessage::HIL_ACTUATOR_CONTROLS(
            HIL_ACTUATOR_CONTROLS_DATA {
                time_usec,
                ..Default::default()
            },
        ))
        .expect("answer");
    }

    #[test]
    fn a_dropped_autopilot_is_replaced_and_gets_the_pending_step_again() {
        let args = sim_args("reconnect", Duration::from_secs(10));
        let shutdown = AtomicBool::new(false);
        std::thread::scope(|scope| {
            let sim = scope.spawn(|| run(&args, &shutdown));
            let mut link = autopilot(&args);
            let (mut answered, mut dropped, mut resent) = (0u64, None, None);
            let mut state_after_reconnect = None;
            loop {
                match link.recv() {
                    // The simulator closes the link after its last step.
                    Err(_) => break,
                    Ok(Received::Message(_, MavMessage::HIL_STATE_QUATERNION(q))) => {
                        if dropped.is_some() && state_after_reconnect.is_none() {
                            state_after_reconnect = Some(q.time_usec);
                        }
                    }
                    Ok(Received::Message(_, MavMessage::HIL_SENSOR(s))) => {
                        if answered == 20 && dropped.is_none() {
                            // Die with step 20 unanswered, as a killed driver does.
                            dropped = Some(s);
                            drop(link);
                            link = autopilot(&args);
                            continue;
                        }
                        if dropped.is_some() && resent.is_none() {
                            resent = Some(s.clone());
                        }
                        answer(&link, s.time_usec);
                        answered += 1;
                    }
                    Ok(_) => {}
                }
            }
            let summary = sim
                .join()
                .expect("the simulator thread")
                .expect("the run completes");
            let dropped = dropped.expect("the link was dropped");
            assert_eq!(
                resent.as_ref(),
                Some(&dropped),
                "the pending step, sent again unchanged"
            );
            assert_eq!(state_after_reconnect, Some(dropped.time_usec));
            assert_eq!(
                (summary.steps, summary.answers, summary.stray_answers),
                (51, 51, 0)
            );
            assert_eq!(answered, 51);
            assert_eq!(summary.reconnections.len(), 1);
            assert_eq!(summary.reconnections[0].step, 20);
            assert!(
                summary
                    .to_string()
                    .contains("1 reconnections (step 20 after"),
                "{summary}"
            );
        });
        let _ = std::fs::remove_file(args.config.as_ref().expect("config"));
    }

    #[test]
    fn without_a_reconnect_timeout_a_dropped_link_ends_the_run() {
        let args = sim_args("noreconnect", Duration::ZERO);
        let shutdown = AtomicBool::new(false);
        std::thread::scope(|scope| {
            let sim = scope.spawn(|| run(&args, &shutdown));
            let mut link = autopilot(&args);
            let mut answered = 0;
            while answered < 5 {
                if let Ok(Received::Message(_, MavMessage::HIL_SENSOR(s))) = link.recv() {
                    answer(&link, s.time_usec);
                    answered += 1;
                }
            }
            drop(link);
            let err = sim
                .join()
                .expect("the simulator thread")
                .expect_err("link lost");
            assert!(err.contains("link lost at step 5"), "{err}");
        });
        let _ = std::fs::remove_file(args.config.as_ref().expect("config"));
    }

    #[test]
    fn a_plain_scenario_file_resolves_like_the_launcher() {
        let cfg = ResolvedConfig::parse(
            "[sim]\nduration_s = 2.5\nstrict_remark11 = true\n[initial]\nposition_m = [1.0, 2.0, 3.0]\n\
             attitude_rows = [[1.01, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.99]]\n",
            "test",
        )
        .expect("parse");
        let run = run_section(&cfg).expect("run");
        assert_eq!(run.duration_s, 2.5);
        assert_eq!(run.initial_position_m, [1.0, 2.0, 3.0]);
        assert!(
            run.validate().is_ok(),
            "the attitude is projected onto SO(3)"
        );
        let cfg = ResolvedConfig::parse("[initial]\nspeed = 3\n", "test").expect("parse");
        assert!(run_section(&cfg).is_err());
    }
}
