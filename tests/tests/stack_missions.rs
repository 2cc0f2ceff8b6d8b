//! Missions through the whole stack with se3-commander: from the ground, armed, a take-off,
//! waypoints, a landing and the disarm, flown by the commander's mission script in lockstep
//! (on the simulated plant, and through se3-mavlink against se3-hil-sim); and the operator's
//! requests (`se3 cmd`'s library call) to a realtime stack, each answered accepted or refused
//! with the precondition that failed.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use nalgebra::Vector3;
use se3_core::msg::{
    FlightMode, MissionStatus, OperatorRequest, ProcessKind, RequestKind, Vec3, command_flags,
};
use se3_node::channel;
use se3_tests::stack::{config, run_args};
use se3_tools::cmd::{self, Sent};
use se3_tools::run;
use se3_tools::topics::Target;

/// The waypoints of config/missions/square.toml (NED, m).
const SQUARE: [[f64; 3]; 4] = [
    [2.0, 0.0, -1.5],
    [2.0, 2.0, -1.5],
    [0.0, 2.0, -1.5],
    [0.0, 0.0, -1.5],
];

/// Every waypoint of the square in order within `tolerance_m` of the recorded positions;
/// the index of the last one's closest tick.
fn assert_square_flown(states: &[se3_core::RigidBodyState], tolerance_m: f64) -> usize {
    let mut from = 0;
    for (i, w) in SQUARE.iter().enumerate() {
        let w = Vector3::from(*w);
        let (k, d) = states[from..]
            .iter()
            .enumerate()
            .map(|(k, s)| (from + k, (s.rho - w).norm()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .expect("samples");
        assert!(
            d < tolerance_m,
            "waypoint {i} {w:?}: closest {d:.3} m at tick {k}"
        );
        from = k;
    }
    from
}

fn mission_run(tag: &str) -> run::RunOutcome {
    let mut args = run_args(&config("stack.toml"), tag);
    args.mission = Some(config("missions/square.toml"));
    args.scenario.duration = Some(46.0);
    let shutdown = AtomicBool::new(false);
    run::launch(&args, &shutdown).expect("the mission stack runs")
}

#[test]
fn a_mission_takes_off_from_the_ground_passes_every_waypoint_lands_on_its_pad_and_repeats_exactly()
{
    let first = mission_run("ms1");
    assert_eq!(first.exit_code, 0, "{:?}", first.summary.failures);
    let states: Vec<_> = first.records.iter().map(|r| r.state).collect();
    assert_eq!(states.len(), 23_001, "every tick recorded");
    // Landed and disarmed at the start: on the ground, zero thrust.
    assert_eq!(states[0].rho, Vector3::zeros());
    assert!(first.extra[0].command_flags & command_flags::DISARMED != 0);
    // Every waypoint, in order, within 10 cm (the estimate's noise and the stack's delays).
    let from = assert_square_flown(&states, 0.10);
    // Never below the ground, never above the take-off height by more than 20 cm.
    let highest = states.iter().map(|s| -s.rho.z).fold(f64::MIN, f64::max);
    assert!(states.iter().all(|s| s.rho.z <= 0.0), "no penetration");
    assert!((1.4..1.7).contains(&highest), "highest {highest:.3} m");
    // The touch-down: descending at no more than the landing speed (0.3 m/s) plus 0.1 m/s
    // within 10 cm of the ground, and then resting on the pad.
    let touchdown_speed = states[from..]
        .iter()
        .filter(|s| s.rho.z > -0.10)
        .map(|s| (s.r * s.nu).z)
        .fold(0.0, f64::max);
    assert!(
        touchdown_speed < 0.4,
        "touch-down at {touchdown_speed:.3} m/s"
    );
    let last = states.last().expect("states");
    assert!(
        last.rho.z == 0.0 && last.nu.norm() < 1e-9,
        "resting: {last:?}"
    );
    assert!(
        last.rho.xy().norm() < 0.10,
        "on the pad: {:?}",
        last.rho.xy()
    );
    let end = first.extra.last().expect("extra");
    assert!(
        end.command_flags & command_flags::DISARMED != 0,
        "disarmed at the end"
    );
    // The reference the figures are taken against is the commander's: the tracking error
    // stays small along the whole mission.
    let worst = first.summary.base.max_position_error_m.expect("measured");
    assert!(worst < 0.3, "worst tracking error {worst:.3} m");
    // Lockstep: the same mission, bit for bit.
    let second = mission_run("ms2");
    assert_eq!(second.exit_code, 0, "{:?}", second.summary.failures);
    assert!(
        first
            .records
            .iter()
            .zip(&second.records)
            .all(|(a, b)| a.state == b.state && a.command == b.command),
        "the second run differs"
    );
}

#[test]
fn the_square_mission_flies_through_se3_mavlink_against_se3_hil_sim() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port");
    // The simulator's vehicle stands on its pad; the driver's side gets the same from --mission.
    let landed = |t: &mut toml::Table| {
        let ground: toml::Table = toml::from_str("enabled = true").expect("toml");
        t.get_mut("plant")
            .and_then(toml::Value::as_table_mut)
            .expect("[plant]")
            .insert("ground".into(), toml::Value::Table(ground));
        let initial: toml::Table = toml::from_str(
            "position_m = [0.0, 0.0, 0.0]\nvelocity_body_m_s = [0.0, 0.0, 0.0]\n\
             angular_velocity_rad_s = [0.0, 0.0, 0.0]\n\
             attitude_rows = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
        )
        .expect("toml");
        t.insert("initial".into(), toml::Value::Table(initial));
    };
    let simulator = se3_tests::stack::mavlink_scenario("msms", port, 46.0, |_| {}, landed);
    let driver = se3_tests::stack::mavlink_scenario("msmd", port, 46.0, |_| {}, |_| {});
    let dir = se3_tests::stack::ensure_binaries();
    let mut sim = std::process::Command::new(dir.join("se3-hil-sim"))
        .arg("--config")
        .arg(&simulator)
        .arg("--listen")
        .arg(format!("127.0.0.1:{port}"))
        .args(["--connect-timeout-s", "60", "--step-timeout-s", "20"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("start se3-hil-sim");
    let mut args = run_args(&driver, "msm");
    args.plant = Some("mavlink".into());
    args.mission = Some(config("missions/square.toml"));
    let out = run::launch(&args, &AtomicBool::new(false)).expect("runs");
    let status = sim.wait().expect("se3-hil-sim exits");
    let mut line = String::new();
    if let Some(mut s) = sim.stdout.take() {
        std::io::Read::read_to_string(&mut s, &mut line).expect("summary");
    }
    assert!(status.success(), "se3-hil-sim: {line}");
    assert_eq!(out.exit_code, 0, "{:?}", out.summary.failures);
    let states: Vec<_> = out.records.iter().map(|r| r.state).collect();
    assert_square_flown(&states, 0.10);
    // Landed on the pad in the simulator (its own state) and disarmed at the end.
    let last = states.last().expect("states");
    assert!(
        last.rho.z.abs() < 1e-3 && last.rho.xy().norm() < 0.10,
        "{last:?}"
    );
    assert!(line.contains("0 frames lost"), "{line}");
    assert!(
        line.trim_end().ends_with("0.0000] m"),
        "on the ground: {line}"
    );
    let end = out.extra.last().expect("extra");
    assert!(end.command_flags & command_flags::DISARMED != 0);
}

#[test]
fn an_estimate_lost_in_flight_ends_in_a_landing_where_the_vehicle_is_when_it_returns() {
    // Realtime (the controller's failsafe ladder holds while estimates are missing): the
    // estimator's output is NaN for 0.4 s from 12 s, while the square's first leg is flown.
    let cfg = se3_tests::stack::config_with(
        "ms4",
        "[[faults.inject]]\ntopic = \"estimate\"\nkind = \"nan\"\nfrom_tick = 6000\ncount = 200\n",
    );
    let mut args = run_args(&cfg, "ms4");
    (args.lockstep, args.realtime, args.quiet) = (false, true, true);
    args.mission = Some(config("missions/square.toml"));
    args.scenario.duration = Some(28.0);
    let out = run::launch(&args, &AtomicBool::new(false)).expect("runs");
    let states: Vec<_> = out.records.iter().map(|r| r.state).collect();
    assert!(
        out.summary.failsafe_entries >= 1 || out.summary.rejected_messages >= 100,
        "the outage was seen: {:?}",
        out.summary.failures
    );
    // The square was left on its first leg: its third waypoint never reached.
    let third = Vector3::from(SQUARE[2]);
    let closest = states
        .iter()
        .map(|s| (s.rho - third).norm())
        .fold(f64::MAX, f64::min);
    assert!(
        closest > 1.0,
        "the mission went on to {third:?} ({closest:.2} m)"
    );
    // Landed (on the ground, at rest) and disarmed well before the mission's own landing
    // (about 42 s), where the vehicle was: away from the pad, near the first leg.
    let last = states.last().expect("states");
    assert!(
        last.rho.z == 0.0 && last.nu.norm() < 1e-9,
        "not landed: {last:?}"
    );
    assert!(last.rho.x > 0.5, "landed where it flew: {:?}", last.rho);
    let end = out.extra.last().expect("extra");
    assert!(end.command_flags & command_flags::DISARMED != 0, "disarmed");
}

/// The commander's newest state on `mission`.
struct MissionWatch {
    _node: iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
    inlet: se3_node::ports::Inlet<iceoryx2::prelude::ipc::Service, MissionStatus>,
    last: Option<MissionStatus>,
}

impl MissionWatch {
    fn open(target: &Target) -> Self {
        let cfg = channel::iceoryx_config(target.iceoryx_prefix.as_deref()).expect("config");
        let node = channel::create_node(&cfg, &target.instance, ProcessKind::Other).expect("node");
        let inlet = channel::open_channel::<_, MissionStatus>(&node, &target.instance)
            .expect("mission")
            .polled_inlet(64)
            .expect("inlet");
        Self {
            _node: node,
            inlet,
            last: None,
        }
    }

    fn wait_for(&mut self, mode: FlightMode, within: Duration) -> bool {
        let start = Instant::now();
        while start.elapsed() < within {
            while let Some(m) = self.inlet.take().expect("take") {
                self.last = Some(m);
            }
            if self.last.and_then(|m| m.flight_mode().ok()) == Some(mode) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        false
    }
}

fn request(kind: RequestKind) -> OperatorRequest {
    OperatorRequest {
        kind: kind.into(),
        ..Default::default()
    }
}

/// Sends `r`; (accepted, state, reason).
fn ask(target: &Target, r: OperatorRequest) -> (bool, FlightMode, String) {
    match cmd::send(target, r, Duration::from_secs(2)).expect("sent") {
        Sent::Reply(reply) => (
            reply.accepted == 1,
            FlightMode::try_from(reply.state).expect("state"),
            reply.reason().to_string(),
        ),
        Sent::NoCommander => panic!("no commander"),
        Sent::NoReply => panic!("no reply"),
    }
}

#[test]
fn operator_requests_are_answered_refused_out_of_order_with_their_reason_and_flown_when_accepted() {
    let mut args = run_args(&config("stack.toml"), "ms3");
    args.lockstep = false;
    args.realtime = true;
    args.quiet = true;
    // A mission stack without a mission: it waits for the operator.
    args.scenario.duration = Some(30.0);
    let target = Target {
        instance: args.instance.clone().expect("instance"),
        iceoryx_prefix: args.iceoryx_prefix.clone(),
    };
    let stack_args = {
        let mut a = args.clone();
        a.scenario.config = Some(se3_tests::stack::config_with(
            "ms3",
            "[reference]\nkind = \"commander\"\n[plant.ground]\nenabled = true\n\
             [initial]\nposition_m = [0.0, 0.0, 0.0]\nvelocity_body_m_s = [0.0, 0.0, 0.0]\n\
             angular_velocity_rad_s = [0.0, 0.0, 0.0]\n\
             attitude_rows = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n",
        ));
        a
    };
    let shutdown = Arc::new(AtomicBool::new(false));
    let flag = shutdown.clone();
    let stack = std::thread::spawn(move || run::launch(&stack_args, &flag));

    // The commander answers once the stack is up: a take-off before arming is refused.
    let start = Instant::now();
    let (accepted, state, reason) = loop {
        match cmd::send(
            &target,
            request(RequestKind::Takeoff),
            Duration::from_secs(1),
        )
        .expect("sent")
        {
            Sent::Reply(r) => {
                break (
                    r.accepted == 1,
                    FlightMode::try_from(r.state).expect("state"),
                    r.reason().to_string(),
                );
            }
            _ if start.elapsed() < Duration::from_secs(20) => {
                std::thread::sleep(Duration::from_millis(50))
            }
            _ => panic!("the commander never answered"),
        }
    };
    assert!(!accepted && state == FlightMode::Disarmed, "{reason}");
    assert!(reason.contains("arm first"), "{reason}");
    // The same through the `se3 cmd` command line: the refusal printed, exit code 3.
    let out = std::process::Command::new(se3_tests::stack::ensure_binaries().join("se3"))
        .args(["cmd", "takeoff", "1.0", "--instance", &target.instance])
        .args([
            "--iceoryx-prefix",
            target.iceoryx_prefix.as_deref().expect("prefix"),
        ])
        .output()
        .expect("se3 cmd runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(cmd::EXIT_REFUSED), "{text}");
    assert!(
        text.starts_with("takeoff: refused (state disarmed): "),
        "{text}"
    );
    let mut watch = MissionWatch::open(&target);
    // Disarm while disarmed, land on the ground: refused and named.
    let (accepted, _, reason) = ask(&target, request(RequestKind::Land));
    assert!(!accepted && reason.starts_with("land refused"), "{reason}");
    // Arm: accepted once the estimate has converged (retried for a few seconds).
    let start = Instant::now();
    loop {
        let (accepted, state, reason) = ask(&target, request(RequestKind::Arm));
        if accepted {
            assert_eq!(state, FlightMode::Armed);
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "never armed: {reason}"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    // Take off to 1 m; disarm while flying is refused.
    let mut takeoff = request(RequestKind::Takeoff);
    takeoff.height_m = 1.0;
    let (accepted, state, reason) = ask(&target, takeoff);
    assert!(accepted && state == FlightMode::TakingOff, "{reason}");
    let (accepted, _, reason) = ask(&target, request(RequestKind::Disarm));
    assert!(!accepted && reason.contains("flying"), "{reason}");
    assert!(
        watch.wait_for(FlightMode::Holding, Duration::from_secs(10)),
        "never held after the take-off: {:?}",
        watch.last
    );
    // An infeasible goto (50 m away at 20 m/s) is refused, the hold goes on.
    let mut far = request(RequestKind::Goto);
    far.position_m = Vec3 {
        x: 50.0,
        y: 0.0,
        z: -1.0,
    };
    far.speed_m_s = 20.0;
    let (accepted, state, reason) = ask(&target, far);
    assert!(!accepted && state == FlightMode::Holding, "{reason}");
    assert!(reason.contains("infeasible"), "{reason}");
    // A feasible goto is flown, then the landing and the disarm on landing.
    let mut goto = request(RequestKind::Goto);
    goto.position_m = Vec3 {
        x: 1.0,
        y: 0.0,
        z: -1.0,
    };
    let (accepted, state, reason) = ask(&target, goto);
    assert!(accepted && state == FlightMode::Flying, "{reason}");
    assert!(watch.wait_for(FlightMode::Holding, Duration::from_secs(10)));
    let (accepted, state, reason) = ask(&target, request(RequestKind::Land));
    assert!(accepted && state == FlightMode::Landing, "{reason}");
    assert!(
        watch.wait_for(FlightMode::Disarmed, Duration::from_secs(15)),
        "never landed and disarmed: {:?}",
        watch.last
    );
    // The disarmed vehicle settles onto the ground (the landing ends within 5 cm of it).
    std::thread::sleep(Duration::from_millis(500));
    shutdown.store(true, std::sync::atomic::Ordering::Relaxed);
    let outcome = stack.join().expect("no panic").expect("ran");
    let last = outcome.records.last().expect("records").state;
    assert!(last.rho.z == 0.0, "on the ground: {:?}", last.rho);
    assert!(
        (last.rho.xy() - Vector3::new(1.0, 0.0, 0.0).xy()).norm() < 0.15,
        "landed under the goto: {:?}",
        last.rho
    );
}
