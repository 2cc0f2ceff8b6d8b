//! A MAVLink link that misbehaves the way a realtime PX4-style simulator
//! does, scripted here in Rust: `se3 run --plant mavlink` (realtime: the
//! estimator, the controller and `se3-mavlink`) against a fake simulator on a
//! free TCP port that streams `HIL_STATE_QUATERNION` + `HIL_SENSOR` at 500 Hz
//! on the wall clock (absolute deadlines, `time_usec` = the deadline's wall
//! time), steps the project's plant under the latest `HIL_ACTUATOR_CONTROLS`
//! (zero-order hold, as a realtime simulator does) and, per test:
//!
//! - stalls 250 ms and resumes with `time_usec` advanced by the stall;
//! - sends 0.5 s of frames with `fields_updated = 0`, `time_usec = 0` or
//!   `time_usec = u64::MAX`, then healthy ones (advanced by that half second);
//! - never sends `HIL_STATE_QUATERNION`.
//!
//! What the stack must do: after a stall or a bad half second the driver's
//! clock re-anchors on a new epoch (logged, counted in its status's
//! `skipped_deadlines`, the gap missing from the recording), the ticks go on
//! to the run's duration and the controller ends in `running`. Without state
//! messages the driver names the missing message in a warning and counts a
//! deadline miss. A single bogus stamp amid a healthy stream is a unit test
//! of `DeviceClock` (node/src/driver.rs).
//!
//! Realtime on a shared 2-vCPU machine: the bounds are on counts (ticks
//! missing near the gap's length, a handful of refused messages), never on
//! times.

use std::io::Read;
use std::net::TcpListener;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use iceoryx2::prelude::ipc;
use mavlink::dialects::common::{HIL_ACTUATOR_CONTROLS_DATA, HilSensorUpdatedFlags, MavMessage};
use se3_core::msg::{ActuatorCommand, Header, Mode, ProcessKind, Status};
use se3_mavlink::config::MavlinkConfig;
use se3_mavlink::sim::{self, SimMotors};
use se3_mavlink::transport::{Link, Received};
use se3_node::channel;
use se3_node::config::{FailsafeMode, ResolvedConfig};
use se3_node::ports::Inlet;
use se3_plant::core::PlantCore;
use se3_tests::stack;

const DURATION_S: f64 = 4.0;
const DT_US: u64 = 2_000;
/// The first message's `time_usec` (a simulator's clock since its start).
const T0_US: u64 = 1_000_000;
/// The step at which the fault starts: 1.5 s into the stream.
const FAULT_STEP: u64 = 750;

/// What goes wrong on the simulator's side.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Fault {
    /// No frame for this long, then the stream goes on, its clock advanced by it.
    Stall(Duration),
    /// Half a second of frames with this defect, then healthy ones.
    Bogus(Bogus),
    /// `HIL_SENSOR` only, from the start.
    NoState,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Bogus {
    NoFieldsUpdated,
    TimeZero,
    TimeMax,
}

const BOGUS_STEPS: u64 = 250;

/// What the fake simulator saw.
#[derive(Debug, Default)]
struct SimReport {
    steps: u64,
    answers: u64,
    /// `time_usec` of the last frame before the fault and of the first after it.
    around_fault: Option<(u64, u64)>,
}

/// Streams on the wall clock until `stop`; see the module doc.
fn fake_simulator(
    listener: TcpListener,
    config: &Path,
    fault: Fault,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<SimReport> {
    let cfg = ResolvedConfig::load(config).expect("scenario");
    let mav: MavlinkConfig = cfg.section("mavlink").expect("[mavlink]");
    let params = mav.validate().expect("valid [mavlink]");
    let plant = se3_plant::core::plant_params(&cfg).expect("plant params");
    let run = se3_mavlink::hil_sim::run_section(&cfg).expect("run section");
    let time = run.validate().expect("time base");
    let initial = run.initial_state().expect("initial state");
    let motors = SimMotors::new(&params, plant.actuator());
    let home = params.origin;
    let mut core = PlantCore::new(plant, initial, time, FailsafeMode::Hover).expect("plant");
    std::thread::spawn(move || {
        let mut report = SimReport::default();
        listener.set_nonblocking(true).expect("nonblocking");
        let stream = loop {
            if stop.load(Ordering::Relaxed) {
                return report;
            }
            match listener.accept() {
                Ok((s, _)) => break s,
                Err(_) => std::thread::sleep(Duration::from_millis(10)),
            }
        };
        stream.set_nonblocking(false).expect("blocking");
        let tx = Link::from_tcp(stream.try_clone().expect("clone"), 1, 51).expect("link");
        let mut rx = Link::from_tcp(stream, 1, 51).expect("link");
        // PX4's simulators start streaming once the autopilot's HEARTBEAT came.
        loop {
            if stop.load(Ordering::Relaxed) {
                return report;
            }
            match rx.recv() {
                Ok(Received::Message(_, MavMessage::HEARTBEAT(_))) => break,
                Ok(_) => {}
                Err(_) => return report,
            }
        }
        // The answers, read on their own thread: a realtime simulator does not wait.
        let latest: Arc<Mutex<(Option<HIL_ACTUATOR_CONTROLS_DATA>, u64)>> =
            Arc::new(Mutex::new((None, 0)));
        let reader = {
            let (latest, stop) = (latest.clone(), stop.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    match rx.recv() {
                        Ok(Received::Message(_, MavMessage::HIL_ACTUATOR_CONTROLS(c))) => {
                            let mut l = latest.lock().expect("lock");
                            *l = (Some(c), l.1 + 1);
                        }
                        Ok(_) => {}
                        Err(_) => break,
                    }
                }
            })
        };
        let start = Instant::now();
        let mut k = 0u64; // the wall-clock step (its deadline is start + k dt)
        let mut stalled = false;
        let mut last_good_usec = 0;
        while !stop.load(Ordering::Relaxed) {
            if let Fault::Stall(d) = fault
                && !stalled
                && k == FAULT_STEP
            {
                stalled = true;
                std::thread::sleep(d);
                // Resume on the wall clock: the steps of the stall never happen.
                k = (start.elapsed().as_micros() as u64).div_ceil(DT_US);
            }
            let deadline = start + Duration::from_micros(k * DT_US);
            if let Some(wait) = deadline.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
            let mut time_usec = T0_US + k * DT_US;
            let bogus = match fault {
                Fault::Bogus(b) if (FAULT_STEP..FAULT_STEP + BOGUS_STEPS).contains(&k) => Some(b),
                _ => None,
            };
            match bogus {
                Some(Bogus::TimeZero) => time_usec = 0,
                Some(Bogus::TimeMax) => time_usec = u64::MAX,
                _ => {}
            }
            if bogus.is_none() {
                if last_good_usec > 0 && time_usec - last_good_usec > 10 * DT_US {
                    report.around_fault = Some((last_good_usec, time_usec));
                }
                last_good_usec = time_usec;
            }
            let truth = core.truth();
            let mut sensor = sim::hil_sensor(&truth, time_usec);
            if bogus == Some(Bogus::NoFieldsUpdated) {
                sensor.fields_updated = HilSensorUpdatedFlags::empty();
            }
            let sent = if fault == Fault::NoState {
                Ok(())
            } else {
                tx.send(&MavMessage::HIL_STATE_QUATERNION(sim::hil_state(
                    &truth, &home, time_usec,
                )))
            }
            .and_then(|()| tx.send(&MavMessage::HIL_SENSOR(sensor)));
            if sent.is_err() {
                break; // the driver closed the link (the run is over)
            }
            report.steps += 1;
            // Zero-order hold of the newest answer over this step.
            let answer = latest.lock().expect("lock").0.clone();
            let command = answer.map(|a| {
                let mut c = ActuatorCommand {
                    header: Header {
                        tick: k,
                        ..Default::default()
                    },
                    ..Default::default()
                };
                c.set_wrench(&motors.wrench(&motors.thrusts(&a)));
                c
            });
            core.step(command.as_ref());
            k += 1;
        }
        stop.store(true, Ordering::Relaxed);
        let _ = reader.join();
        report.answers = latest.lock().expect("lock").1;
        report
    })
}

/// The controller's and the driver's statuses, read from the status topic
/// while the run goes on.
struct ControllerWatch {
    _node: iceoryx2::node::Node<ipc::Service>,
    status: Inlet<ipc::Service, Status>,
    /// `(publish_time_ns, mode)` of every controller status.
    controller: Vec<(u64, Mode)>,
    /// When the driver first reported `finished` (its last tick went out).
    driver_finished_ns: Option<u64>,
}

impl ControllerWatch {
    fn open(prefix: &str, instance: &str) -> Self {
        let cfg = channel::iceoryx_config(Some(prefix)).expect("iceoryx config");
        let node =
            channel::create_node::<ipc::Service>(&cfg, instance, ProcessKind::Other).expect("node");
        let status = channel::open_channel::<ipc::Service, Status>(&node, instance)
            .expect("status")
            .inlet(256)
            .expect("inlet");
        Self {
            _node: node,
            status,
            controller: Vec::new(),
            driver_finished_ns: None,
        }
    }

    fn poll(&mut self) {
        while let Ok(Some(s)) = self.status.take() {
            let (t, mode) = (s.header.publish_time_ns, s.mode_kind());
            match (s.process_kind(), mode) {
                (Ok(ProcessKind::Controller), Ok(m)) => self.controller.push((t, m)),
                (Ok(ProcessKind::Driver), Ok(Mode::Finished)) => {
                    self.driver_finished_ns = Some(self.driver_finished_ns.map_or(t, |d| d.min(t)));
                }
                _ => {}
            }
        }
    }

    /// The controller's modes in the order it reported them, repeats collapsed.
    fn modes(&self) -> Vec<Mode> {
        let mut sorted = self.controller.clone();
        sorted.sort_by_key(|(t, _)| *t);
        let mut modes: Vec<Mode> = Vec::new();
        for (_, m) in sorted {
            if modes.last() != Some(&m) {
                modes.push(m);
            }
        }
        modes
    }

    /// The controller's mode when the driver's last tick went out (after it,
    /// the estimates stop and the controller holds until it is stopped).
    fn mode_at_the_end(&self) -> Option<Mode> {
        let end = self.driver_finished_ns?;
        self.controller
            .iter()
            .filter(|(t, _)| *t <= end)
            .max_by_key(|(t, _)| *t)
            .map(|(_, m)| *m)
    }
}

/// One realtime `se3 run --plant mavlink --json` against the fake simulator.
struct Flight {
    exit_code: Option<i32>,
    summary: serde_json::Value,
    stderr: String,
    sim: SimReport,
    controller_modes: Vec<Mode>,
    controller_last: Option<Mode>,
}

impl Flight {
    fn u64(&self, pointer: &str) -> u64 {
        self.summary
            .pointer(pointer)
            .and_then(serde_json::Value::as_u64)
            .unwrap_or_else(|| panic!("{pointer} in {}", self.summary))
    }

    /// Log lines of the driver that contain `text`.
    fn log_lines(&self, text: &str) -> Vec<&str> {
        self.stderr.lines().filter(|l| l.contains(text)).collect()
    }

    fn report(&self, name: &str) {
        let s = &self.summary;
        eprintln!(
            "{name}: exit {:?}, ticks {}, ticks_missing {}, driver skipped_deadlines {}, rejected {} (driver {}), \
             driver deadline_misses {}, final position error {} m; simulator: {} steps, {} answers, gap {:?}; \
             controller modes {:?}; failures {}",
            self.exit_code,
            s["ticks"],
            s["ticks_missing"],
            s["skipped_deadlines"],
            s["rejected_messages"],
            s["processes"]["driver"]["rejected"],
            s["processes"]["driver"]["deadline_misses"],
            s["final_position_error_m"],
            self.sim.steps,
            self.sim.answers,
            self.sim.around_fault,
            self.controller_modes,
            s["failures"]
        );
        for l in self.log_lines("WARN").iter().take(40) {
            eprintln!("  | {l}");
        }
        for l in self.log_lines("se3-mavlink link summary") {
            eprintln!("  | {l}");
        }
    }
}

fn fly(tag: &str, fault: Fault) -> Flight {
    let _one_at_a_time = stack::exclusive();
    // Asserts every binary, se3-mavlink included, is there.
    let dir = stack::ensure_binaries();
    let listener = TcpListener::bind("127.0.0.1:0").expect("a free port");
    let port = listener.local_addr().expect("addr").port();
    let config = stack::mavlink_scenario(tag, port, DURATION_S, |_| {}, |_| {});
    let stop = Arc::new(AtomicBool::new(false));
    let simulator = fake_simulator(listener, &config, fault, stop.clone());
    let (name, prefix) = (stack::unique(tag), stack::prefix_of(&stack::unique(tag)));
    let mut child = Command::new(dir.join("se3"))
        .current_dir(stack::workspace_dir())
        .arg("run")
        .arg("--config")
        .arg(&config)
        .args(["--plant", "mavlink", "--json"])
        .args(["--instance", &name, "--iceoryx-prefix", &prefix])
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start se3 run");
    let mut err = child.stderr.take().expect("stderr");
    let stderr = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    let mut watch = stack::wait_for(Duration::from_secs(30), || {
        stack::pid_of(&prefix, &name, ProcessKind::Controller)
    })
    .map(|_| ControllerWatch::open(&prefix, &name));
    // The run ends by itself at its duration; 60 s of wall time is far beyond it.
    let started = Instant::now();
    while child.try_wait().expect("wait").is_none() && started.elapsed() < Duration::from_secs(60) {
        if let Some(w) = &mut watch {
            w.poll();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    if child.try_wait().expect("wait").is_none() {
        let _ = child.kill();
    }
    if let Some(w) = &mut watch {
        w.poll();
    }
    let out = child.wait_with_output().expect("se3 run");
    stop.store(true, Ordering::Relaxed);
    let sim = simulator.join().expect("the fake simulator");
    let stderr = stderr.join().expect("stderr");
    let text = String::from_utf8_lossy(&out.stdout);
    let summary = text
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("no JSON summary ({}); stderr:\n{stderr}", out.status));
    let _ = std::fs::remove_file(&config);
    let (controller_modes, controller_last) = watch
        .map(|w| (w.modes(), w.mode_at_the_end()))
        .unwrap_or_default();
    Flight {
        exit_code: out.status.code(),
        summary,
        stderr,
        sim,
        controller_modes,
        controller_last,
    }
}

/// The flight went on through the fault: see the module doc. `gap_ticks`:
/// how long the fault kept ticks from the stack.
fn assert_flew_through(f: &Flight, gap_ticks: u64) {
    let last = (DURATION_S * 500.0).round() as u64;
    assert_ne!(
        f.exit_code,
        Some(4),
        "a child died: {}",
        f.summary["failures"]
    );
    assert_ne!(f.exit_code, Some(5), "the stack did not connect");
    // Recorded ticks and missing ones: every tick up to the run's last.
    assert_eq!(
        f.u64("/ticks") + f.u64("/ticks_missing"),
        last + 1,
        "the run reached its duration"
    );
    assert!(
        !f.summary["failures"].as_array().is_some_and(|a| a
            .iter()
            .any(|x| x.as_str().is_some_and(|s| s.contains("never arrived")))),
        "{}",
        f.summary["failures"]
    );
    // The gap is missing from the recording, and little else is (a loaded
    // host may cost a few more ticks); the driver counted it as skipped.
    let missing = f.u64("/ticks_missing");
    let skipped = f.u64("/skipped_deadlines");
    assert!(
        (gap_ticks..gap_ticks + 60).contains(&skipped),
        "the driver skipped {skipped} ticks, the gap is {gap_ticks}"
    );
    assert!(
        missing >= skipped && missing < skipped + 200,
        "{missing} ticks missing, {skipped} skipped by the driver"
    );
    let reanchors = f.log_lines("re-anchored");
    assert_eq!(reanchors.len(), 1, "one re-anchor logged: {reanchors:?}");
    assert!(
        f.log_lines("se3-mavlink link summary")
            .iter()
            .any(|l| l.contains("reanchors=1")),
        "the link summary counts the re-anchor"
    );
    // The controller went to its failsafe during the gap and came back:
    // it was tracking when the last tick went out.
    assert!(
        f.controller_modes.contains(&Mode::Hold),
        "{:?}",
        f.controller_modes
    );
    assert_eq!(
        f.controller_last,
        Some(Mode::Running),
        "{:?}",
        f.controller_modes
    );
}

#[test]
fn a_simulator_that_stalls_250_ms_is_re_anchored_and_the_flight_goes_on() {
    let f = fly("lfs", Fault::Stall(Duration::from_millis(250)));
    f.report("stall 250 ms");
    let (before, after) = f.sim.around_fault.expect("the stall happened");
    let gap_ticks = (after - before) / DT_US - 1;
    assert!(gap_ticks >= 124, "stalled {gap_ticks} ticks");
    assert_flew_through(&f, gap_ticks);
    // Only the samples that confirmed the new epoch were refused.
    let rejected = f.u64("/processes/driver/rejected");
    assert!(rejected < 10, "the driver refused {rejected} messages");
}

/// Half a second of bad frames: what the driver refuses, then the re-anchor.
fn bad_half_second(tag: &str, bogus: Bogus) {
    let f = fly(tag, Fault::Bogus(bogus));
    f.report(&format!("0.5 s of {bogus:?}"));
    assert_flew_through(&f, BOGUS_STEPS);
    // Every bad sensor message was refused and counted (each also answered).
    let rejected = f.u64("/processes/driver/rejected");
    assert!(
        (BOGUS_STEPS..3 * BOGUS_STEPS).contains(&rejected),
        "{bogus:?}: the driver refused {rejected} messages"
    );
}

#[test]
fn half_a_second_of_sensor_frames_without_the_imu_flags_is_re_anchored() {
    bad_half_second("lfn", Bogus::NoFieldsUpdated);
}

#[test]
fn half_a_second_of_frames_stamped_zero_is_re_anchored() {
    bad_half_second("lfz", Bogus::TimeZero);
}

#[test]
fn half_a_second_of_frames_stamped_u64_max_is_re_anchored() {
    bad_half_second("lfm", Bogus::TimeMax);
}

#[test]
fn a_simulator_that_sends_no_state_messages_is_named_in_a_warning_and_counted() {
    let f = fly("lfq", Fault::NoState);
    f.report("no HIL_STATE_QUATERNION");
    let warned = f.log_lines("no usable HIL_STATE_QUATERNION");
    assert_eq!(warned.len(), 1, "one warning per silence: {warned:?}");
    assert!(
        warned[0].contains("estimator cannot initialise"),
        "{}",
        warned[0]
    );
    // Seen by the launcher: a deadline miss of the driver, and every tick missing.
    assert_eq!(f.u64("/processes/driver/deadline_misses"), 1);
    assert!(f.u64("/deadline_misses") >= 1);
    assert!(
        f.log_lines("se3-mavlink link summary")
            .iter()
            .any(|l| l.contains("state_silences=1")),
        "the link summary counts it"
    );
    assert!(f.sim.steps > 0);
}
