//! The controller's per-estimate logic, no I/O: the reference at the estimate's tick,
//! the configured law, the `HOLD` command until the estimate is initialised (or, with
//! `attitude_before_fix`, only until it has an attitude, and then the law with its
//! position loop open, `ATTITUDE_ONLY`), and the commands of the failsafe ladder. The node
//! ([`crate::node`]) wires it to the stack.
//!
//! The reference is the configured one (`[reference]`), or with `kind = "commander"` the
//! commander's intents ([`crate::schedule`]): disarmed (zero thrust, flag `DISARMED`, the
//! law's integrators reset) until an armed intent is due, then its trajectory.

use nalgebra::{Matrix3, Vector3};
use se3_core::msg::{ActuatorCommand, StateEstimate, TrajectoryUpload, command_flags};
use se3_core::time::TimeBase;
use se3_core::{RigidBodyState, Wrench, so3};
use se3_node::config::ResolvedConfig;
use se3_node::context::NodeError;
use se3_node::tick::{MAX_TICK_JUMP, TickGate};

use crate::any::AnyController;
use crate::config::ControllerConfig;
use crate::flatness::{self, ReferenceSample};
use crate::law::TrackingController;
use crate::reference::{ReferenceConfig, Trajectory};
use crate::schedule::{IntentSchedule, UploadError};

/// Where the reference comes from.
enum Source {
    /// `[reference]`, fixed before the run.
    Configured(Box<dyn Trajectory>),
    /// The commander's intents.
    Commanded(Box<IntentSchedule>),
}

/// The controller's per-message logic.
pub struct ControllerCore {
    law: AnyController,
    source: Source,
    m_hat: f64,
    j_hat: Matrix3<f64>,
    g: f64,
    time: TimeBase,
    last_tick: Option<u64>,
    ticks: TickGate,
    /// Estimates for a tick not newer than one already handled.
    pub late: u64,
    /// Commands published as `HOLD`.
    pub holds: u64,
    /// `[controller] attitude_before_fix`: the law flies the attitude before the first fix.
    attitude_before_fix: bool,
    /// Commands published as `ATTITUDE_ONLY` (attitude estimated, position not yet).
    pub attitude_only: u64,
    /// Reference evaluations that failed (a `HOLD` was published instead).
    pub reference_failures: u64,
    /// Commands published as `DISARMED`.
    pub disarmed: u64,
}

impl ControllerCore {
    /// Builds the law and the reference from `[controller]` and `[reference]`.
    pub fn from_config(cfg: &ResolvedConfig, time: TimeBase) -> Result<Self, NodeError> {
        let cc: ControllerConfig = cfg.section("controller")?;
        let rc: ReferenceConfig = cfg.section("reference")?;
        let law = cc.build().map_err(|e| NodeError::Config(e.to_string()))?;
        let trajectory = rc.build().map_err(|e| NodeError::Config(e.to_string()))?;
        let source = if rc.is_commanded() {
            Source::Commanded(Box::default())
        } else {
            Source::Configured(trajectory)
        };
        let m_hat = cc.m_hat().map_err(|e| NodeError::Config(e.to_string()))?;
        let j_hat = cc.j_hat().map_err(|e| NodeError::Config(e.to_string()))?;
        let g = cc.g().map_err(|e| NodeError::Config(e.to_string()))?;
        Ok(Self {
            law,
            source,
            m_hat,
            j_hat,
            g,
            time,
            last_tick: None,
            ticks: TickGate::new(),
            late: 0,
            holds: 0,
            attitude_before_fix: cc.attitude_before_fix,
            attitude_only: 0,
            reference_failures: 0,
            disarmed: 0,
        })
    }

    /// The reference comes from the commander.
    pub fn commanded(&self) -> bool {
        matches!(self.source, Source::Commanded(_))
    }

    /// Queues a commander's upload until its start time (refused: counted, nothing changes;
    /// without a commander every upload is refused).
    pub fn on_upload(&mut self, up: &TrajectoryUpload) -> Result<(), UploadError> {
        match &mut self.source {
            Source::Commanded(s) => s.offer(up),
            Source::Configured(_) => Err(UploadError::NotCommanded { id: up.id }),
        }
    }

    /// The commander's current intent is disarmed (or there is none yet).
    pub fn disarmed_now(&self) -> bool {
        self.schedule().is_some_and(|s| !s.armed())
    }

    /// The commander's schedule (`None`: a configured reference).
    pub fn schedule(&self) -> Option<&IntentSchedule> {
        match &self.source {
            Source::Commanded(s) => Some(s),
            Source::Configured(_) => None,
        }
    }

    /// The command of a disarmed vehicle: zero thrust and torque (flag `DISARMED`).
    fn disarmed_command(&mut self) -> ActuatorCommand {
        self.disarmed += 1;
        ActuatorCommand {
            flags: command_flags::DISARMED,
            ..Default::default()
        }
    }

    /// Estimates refused as bogus jumps far ahead of the stream.
    pub fn rejected_jumps(&self) -> u64 {
        self.ticks.rejected_jumps
    }

    /// The run's time base.
    pub fn time(&self) -> TimeBase {
        self.time
    }

    pub fn law_name(&self) -> &'static str {
        self.law.name()
    }

    /// Hover thrust of the controller's model, `m̂ g`, N.
    pub fn hover_thrust_n(&self) -> f64 {
        self.m_hat * self.g
    }

    /// A command of the failsafe ladder (flag `FAILSAFE`), for the wrench `w`
    /// of the current rung; `estimate_seq` is that of the last estimate.
    pub fn failsafe_command(&self, w: &Wrench, estimate_seq: u64) -> ActuatorCommand {
        let mut cmd = ActuatorCommand {
            flags: command_flags::FAILSAFE,
            estimate_seq,
            ..Default::default()
        };
        cmd.set_wrench(w);
        cmd
    }

    /// Before the first estimate after a failsafe episode: the law steps by one
    /// period on it (not by the gap), and `reset_law` clears its integrators.
    pub fn resume(&mut self, reset_law: bool) {
        self.last_tick = None;
        if reset_law {
            self.law.reset();
        }
    }

    fn hold(&mut self) -> ActuatorCommand {
        self.holds += 1;
        ActuatorCommand {
            thrust_n: self.m_hat * self.g,
            torque_nm: Vector3::zeros().into(),
            flags: command_flags::HOLD,
            ..Default::default()
        }
    }

    /// The command for a (validated) estimate; `None` if the estimate is not
    /// newer than the last one handled. The law is stepped with
    /// `dt = (k − k_prev) · dt`, exactly `dt` in a lossless run, as `se3 sim`.
    pub fn on_estimate(&mut self, est: &StateEstimate) -> Option<ActuatorCommand> {
        let k = est.header.tick;
        if !self.ticks.accept(k, &mut self.late) {
            return None;
        }
        if self.ticks.take_reverted() {
            // The estimates of a bogus tick jump stepped the law with far-future
            // references: start it over from this estimate.
            tracing::warn!(
                tick = k,
                "the estimate stream went back from a bogus tick jump: the law restarts"
            );
            self.resume(true);
        }
        // Accepted ticks increase; after a (confirmed) jump, step the integrators
        // by at most MAX_TICK_JUMP periods rather than by the whole gap.
        let steps = self
            .last_tick
            .map_or(1, |last| k.saturating_sub(last).clamp(1, MAX_TICK_JUMP));
        self.last_tick = Some(k);
        let ready = est.usable();
        let t = self.time.time_s(k);
        let flat = match &mut self.source {
            Source::Configured(trajectory) => Some(trajectory.flat_output(t)),
            Source::Commanded(schedule) => {
                if let Some(id) = schedule.advance(self.time.time_ns(k)) {
                    tracing::debug!(tick = k, id, armed = schedule.armed(), "new intent");
                }
                schedule.armed().then(|| schedule.flat_output(t)).flatten()
            }
        };
        let Some(flat) = flat else {
            // Disarmed: nothing integrates while the vehicle sits on the ground.
            self.law.reset();
            let mut cmd = self.disarmed_command();
            cmd.estimate_seq = est.header.seq;
            return Some(cmd);
        };
        let reference = flatness::reference_sample(&flat, t, self.m_hat, &self.j_hat, self.g);
        let dt = self.time.dt_s * steps as f64;
        let mut cmd = match (ready, reference) {
            (true, Ok(reference)) => {
                let out = self.law.step(&est.state(), &reference, dt);
                law_command(&out)
            }
            (false, Ok(reference)) if self.attitude_before_fix && est.attitude_usable() => {
                // The fixes lag the attitude (0.1 s in the paper's scenario): until the
                // first one, fly the attitude the law would fly on the reference, with
                // its thrust (floored above zero) and no integral action.
                let on_reference = position_on_reference(&est.state(), &reference);
                let out = self.law.step(&on_reference, &reference, dt);
                self.law.reset();
                self.attitude_only += 1;
                let mut cmd = law_command(&out);
                cmd.flags |= command_flags::ATTITUDE_ONLY;
                cmd
            }
            (false, _) => self.hold(),
            (true, Err(_)) => {
                self.reference_failures += 1;
                self.hold()
            }
        };
        cmd.estimate_seq = est.header.seq;
        Some(cmd)
    }
}

/// The command of one step of the law.
fn law_command(out: &crate::law::ControlOutput) -> ActuatorCommand {
    let mut cmd = ActuatorCommand::default();
    cmd.set_wrench(&out.wrench);
    cmd.attitude_error_rad = so3::angle(&out.diag.r_e);
    if out.diag.thrust_floor_hit {
        cmd.flags |= command_flags::THRUST_FLOOR_HIT;
    }
    cmd
}

/// The state the law sees with its position loop open: the position and the inertial
/// velocity on the reference (`ρ = ρ_r`, `ν = Rᵀ ρ_r'`, so `ρ̃ = 0` and `ν̃ = 0` in (8)),
/// the estimated attitude and angular velocity.
pub fn position_on_reference(x: &RigidBodyState, reference: &ReferenceSample) -> RigidBodyState {
    RigidBodyState {
        rho: reference.rho_r[0],
        r: x.r,
        nu: x.r.transpose() * reference.rho_r[1],
        omega: x.omega,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use se3_core::msg::Header;
    use se3_core::msg::estimate_flags;

    fn core() -> ControllerCore {
        let cfg = ResolvedConfig::default();
        ControllerCore::from_config(&cfg, TimeBase::from_rate_hz(500.0)).expect("defaults")
    }

    fn estimate(tick: u64, flags: u32) -> StateEstimate {
        let mut e = StateEstimate {
            header: Header {
                tick,
                seq: tick,
                ..Default::default()
            },
            flags,
            ..Default::default()
        };
        e.set_state(&crate::reference::PaperTrajectory::vehicle_initial_state());
        e
    }

    fn commanded_core() -> ControllerCore {
        let cfg =
            ResolvedConfig::parse("[reference]\nkind = \"commander\"\n", "test").expect("parses");
        ControllerCore::from_config(&cfg, TimeBase::from_rate_hz(500.0)).expect("valid")
    }

    /// Hover at the paper's initial position from `t0_ns`, armed or not.
    fn hover_upload(id: u64, t0_ns: u64, armed: bool) -> TrajectoryUpload {
        let p = crate::reference::PaperTrajectory::vehicle_initial_state().rho;
        let intent = crate::schedule::Intent {
            id,
            t0_ns,
            armed,
            trajectory: crate::trajectory::PiecewisePolynomial::new(
                t0_ns as f64 * 1e-9,
                &[crate::trajectory::Segment::constant(&p, 0.0, 10.0)],
            )
            .expect("valid"),
        };
        crate::schedule::to_upload(&intent)
    }

    #[test]
    fn a_commanded_controller_is_disarmed_until_an_armed_intent_is_due() {
        let mut c = commanded_core();
        assert!(c.commanded() && c.disarmed_now());
        let ready = estimate_flags::INITIALIZED;
        let cmd = c.on_estimate(&estimate(0, ready)).expect("command");
        assert!(cmd.has_flag(command_flags::DISARMED));
        assert_eq!((cmd.thrust_n, cmd.torque_nm.x), (0.0, 0.0));
        assert_eq!(cmd.validate(), Ok(()));
        // Armed from tick 10 (20 ms at 500 Hz): disarmed before, the law's command from then.
        c.on_upload(&hover_upload(1, 20_000_000, true))
            .expect("queued");
        let before = c.on_estimate(&estimate(9, ready)).expect("command");
        assert!(before.has_flag(command_flags::DISARMED));
        let after = c.on_estimate(&estimate(10, ready)).expect("command");
        assert!(!after.has_flag(command_flags::DISARMED));
        assert!(after.thrust_n > 0.0);
        // Disarmed again from tick 20.
        c.on_upload(&hover_upload(2, 40_000_000, false))
            .expect("queued");
        assert!(
            c.on_estimate(&estimate(20, ready))
                .expect("command")
                .has_flag(command_flags::DISARMED)
        );
        assert_eq!(c.disarmed, 3);
        assert_eq!(c.schedule().map(|s| s.switches), Some(2));
    }

    #[test]
    fn a_configured_reference_refuses_uploads() {
        let mut c = core();
        assert!(!c.commanded() && !c.disarmed_now());
        assert!(matches!(
            c.on_upload(&hover_upload(1, 0, true)),
            Err(UploadError::NotCommanded { id: 1 })
        ));
        let cmd = c
            .on_estimate(&estimate(0, estimate_flags::INITIALIZED))
            .expect("command");
        assert!(!cmd.has_flag(command_flags::DISARMED));
    }

    #[test]
    fn an_initialized_estimate_gives_the_laws_command() {
        let mut c = core();
        let cmd = c
            .on_estimate(&estimate(0, estimate_flags::INITIALIZED))
            .expect("command");
        assert_eq!(cmd.validate(), Ok(()));
        assert!(!cmd.has_flag(command_flags::HOLD));
        assert!(cmd.thrust_n > 0.0);
        assert!(cmd.attitude_error_rad > 0.0);
        assert_eq!(cmd.estimate_seq, 0);
    }

    #[test]
    fn the_controller_holds_until_the_estimator_is_initialized() {
        let mut c = core();
        let cmd = c.on_estimate(&estimate(0, 0)).expect("command");
        assert!(cmd.has_flag(command_flags::HOLD));
        assert!((cmd.thrust_n - 0.48 * 9.81).abs() < 1e-12);
        assert_eq!(Vector3::from(cmd.torque_nm), Vector3::zeros());
        assert_eq!(c.holds, 1);
    }

    /// The reference of a configured core at tick `k`.
    fn reference_at(c: &mut ControllerCore, k: u64) -> ReferenceSample {
        let t = c.time.time_s(k);
        let Source::Configured(trajectory) = &mut c.source else {
            panic!("a configured reference");
        };
        let flat = trajectory.flat_output(t);
        flatness::reference_sample(&flat, t, c.m_hat, &c.j_hat, c.g).expect("evaluates")
    }

    #[test]
    fn an_attitude_without_a_position_is_flown_by_the_law_as_if_on_the_reference() {
        let with = |extra: &str| {
            let cfg = ResolvedConfig::parse(
                &format!("[controller]\nattitude_before_fix = true\n{extra}"),
                "test",
            )
            .expect("parses");
            ControllerCore::from_config(&cfg, TimeBase::from_rate_hz(500.0)).expect("valid")
        };
        attitude_only_flight(|| with(""), None);
        // With thrust shaping (config/tuned.toml) the law's thrust upside down is its
        // floor: it no longer pushes the vehicle towards the ground while it turns.
        let toml =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../config/tuned.toml"))
                .expect("config/tuned.toml");
        attitude_only_flight(|| with(&toml), Some(0.25));
    }

    #[test]
    fn by_default_an_attitude_without_a_position_is_held() {
        let mut c = core();
        let cmd = c
            .on_estimate(&estimate(0, estimate_flags::ATTITUDE_VALID))
            .expect("command");
        assert!(cmd.has_flag(command_flags::HOLD));
        assert!(!cmd.has_flag(command_flags::ATTITUDE_ONLY));
        assert_eq!((c.holds, c.attitude_only), (1, 0));
    }

    /// Five estimates with an attitude but no position, then the first fix; `floor_n`:
    /// the thrust the law must command upside down.
    fn attitude_only_flight(core: impl Fn() -> ControllerCore, floor_n: Option<f64>) {
        // Nearly upside down and spinning, the position far off and not yet estimated.
        let upside_down = so3::exp(&Vector3::new(2.8, 0.3, 0.0));
        let mut c = core();
        let mut open_loop = Vec::new();
        for k in 0..5 {
            let mut e = estimate(k, estimate_flags::ATTITUDE_VALID);
            let mut x = e.state();
            x.r = upside_down;
            x.omega = Vector3::new(1.0, -0.5, 0.2);
            x.rho = Vector3::new(300.0, -40.0, 7.0) * (k as f64 + 1.0);
            e.set_state(&x);
            let cmd = c.on_estimate(&e).expect("command");
            assert_eq!(cmd.validate(), Ok(()));
            assert!(cmd.has_flag(command_flags::ATTITUDE_ONLY));
            assert!(!cmd.has_flag(command_flags::HOLD));
            open_loop.push((x, cmd));
        }
        assert_eq!((c.attitude_only, c.holds), (5, 0));
        for (k, (x, cmd)) in open_loop.iter().enumerate() {
            // What a fresh law commands with position and velocity on the reference:
            // the position never entered, and no integral action was built up.
            let mut fresh = core();
            let on_reference = position_on_reference(x, &reference_at(&mut fresh, k as u64));
            let mut e = estimate(k as u64, estimate_flags::INITIALIZED);
            e.set_state(&on_reference);
            let expected = fresh.on_estimate(&e).expect("command");
            let (a, b) = (cmd.wrench(), expected.wrench());
            assert!(
                (a.f - b.f).abs() < 1e-9 && (a.tau - b.tau).norm() < 1e-9,
                "{a:?} vs {b:?}"
            );
            // The thrust stays above zero; the torque turns the vehicle upright.
            assert!(a.f > 0.0, "f = {}", a.f);
            if let Some(floor) = floor_n {
                assert!((a.f - floor).abs() < 1e-9, "f = {}", a.f);
            }
            assert!(a.tau.norm() > 0.1, "τ = {}", a.tau);
        }
        // With the first fix the law takes over from zero integrators.
        let e = estimate(
            5,
            estimate_flags::INITIALIZED | estimate_flags::ATTITUDE_VALID,
        );
        let after = c.on_estimate(&e).expect("command");
        let fresh = core().on_estimate(&e).expect("command");
        assert!(!after.has_flag(command_flags::ATTITUDE_ONLY));
        assert_eq!(after.wrench(), fresh.wrench());
    }

    #[test]
    fn failsafe_commands_are_flagged_valid_and_torque_free() {
        let c = core();
        let w = Wrench {
            f: 0.9 * c.hover_thrust_n(),
            tau: Vector3::zeros(),
        };
        let cmd = c.failsafe_command(&w, 41);
        assert_eq!(cmd.validate(), Ok(()));
        assert!(cmd.has_flag(command_flags::FAILSAFE));
        assert!(!cmd.has_flag(command_flags::HOLD));
        assert!((cmd.thrust_n - 0.9 * 0.48 * 9.81).abs() < 1e-12);
        assert_eq!(cmd.estimate_seq, 41);
        assert_eq!(Vector3::from(cmd.torque_nm), Vector3::zeros());
    }

    #[test]
    fn a_bogus_tick_jump_undone_by_the_estimate_stream_restarts_the_law() {
        let flags = estimate_flags::PASSTHROUGH;
        let mut c = core();
        for k in 0..200 {
            c.on_estimate(&estimate(k, flags)).expect("command");
        }
        // Two estimates from a bad clock confirm a jump and step the law ...
        assert!(c.on_estimate(&estimate(900_000, flags)).is_none(), "held");
        assert!(c.on_estimate(&estimate(900_001, flags)).is_some());
        // ... until the genuine stream goes on: the law starts over, like a fresh one.
        assert!(c.on_estimate(&estimate(202, flags)).is_none(), "late");
        let after = c.on_estimate(&estimate(203, flags)).expect("command");
        let fresh = core().on_estimate(&estimate(203, flags)).expect("command");
        assert_eq!(after.wrench(), fresh.wrench());
    }

    #[test]
    fn resuming_after_motors_off_restarts_the_law_from_scratch() {
        let flags = estimate_flags::PASSTHROUGH;
        let mut flown = core();
        for k in 0..200 {
            flown.on_estimate(&estimate(k, flags)).expect("command");
        }
        let mut kept = core();
        for k in 0..200 {
            kept.on_estimate(&estimate(k, flags)).expect("command");
        }
        let mut fresh = core();
        flown.resume(true);
        kept.resume(false);
        let after = estimate(250, flags);
        let a = flown.on_estimate(&after).expect("command");
        let b = fresh.on_estimate(&after).expect("command");
        let c = kept.on_estimate(&after).expect("command");
        assert_eq!(
            a.thrust_n, b.thrust_n,
            "reset: the same as a new controller"
        );
        assert_eq!(a.torque_nm, b.torque_nm);
        assert_ne!(
            c.thrust_n, b.thrust_n,
            "kept: the integrators remember the flight"
        );
    }

    #[test]
    fn old_or_repeated_estimates_are_ignored_as_late() {
        let mut c = core();
        assert!(
            c.on_estimate(&estimate(5, estimate_flags::PASSTHROUGH))
                .is_some()
        );
        assert!(
            c.on_estimate(&estimate(5, estimate_flags::PASSTHROUGH))
                .is_none()
        );
        assert!(
            c.on_estimate(&estimate(3, estimate_flags::PASSTHROUGH))
                .is_none()
        );
        assert_eq!(c.late, 2);
        assert!(
            c.on_estimate(&estimate(6, estimate_flags::PASSTHROUGH))
                .is_some()
        );
    }

    #[test]
    fn one_estimate_from_the_far_future_is_rejected_and_the_stream_goes_on() {
        let mut c = core();
        for k in 1..5 {
            assert!(
                c.on_estimate(&estimate(k, estimate_flags::PASSTHROUGH))
                    .is_some()
            );
        }
        assert!(
            c.on_estimate(&estimate(u64::MAX / 2, estimate_flags::PASSTHROUGH))
                .is_none()
        );
        for k in 5..10 {
            let cmd = c
                .on_estimate(&estimate(k, estimate_flags::PASSTHROUGH))
                .expect("handled");
            assert!(cmd.thrust_n.is_finite() && cmd.thrust_n > 0.0);
        }
        assert_eq!(c.ticks.rejected_jumps, 1);
        assert_eq!(c.late, 0);
    }
}
