//! Test-only fault injection: a *real* process publishes bad data on its own
//! topic. The streams admit one publisher each, so an external injector
//! cannot; instead the `[faults]` table of the resolved scenario tells the
//! publishing process's [`Outlet`](crate::ports::Outlet) to corrupt
//! matching messages just before it sends them (outside the control law and
//! the node loops).
//!
//! ```toml
//! [[faults.inject]]
//! topic = "imu"          # truth | imu | pose | estimate | command | status | control
//! kind = "future_time"   # nan | garbage | future_time | past_time | saturated_accel
//! from_tick = 1500       # first header tick eligible (default 0)
//! count = 3              # messages corrupted (default 1)
//! stride = 50            # corrupt one message, pass stride − 1 (default 1: consecutive)
//! process = ""           # only this process kind corrupts (default "": whoever publishes)
//! shift_ticks = 1000000  # time kinds: how far the stamps move (default 10⁶ ticks)
//! ```
//!
//! | kind          | what the outlet does to the message |
//! |---------------|-------------------------------------|
//! | `nan`         | the first physical field becomes NaN (truth/estimate/pose position x, imu gyro x, command thrust); refused for `status` and `control`, which carry no floats |
//! | `garbage`     | every payload field gets random bits (seeded, reproducible), flags and enums an undefined bit, so `validate()` always refuses it |
//! | `future_time` | `tick` and `sample_time_ns` move `shift_ticks` ahead, and with them the message's own measurement times (`pose.measured_time_ns`, `imu.attitude_time_ns` when valid), so the message stays self-consistent: only tick order can catch it |
//! | `past_time`   | the same, backwards (saturating at 0): a sample from the far past |
//! | `saturated_accel` | `imu` only: every accelerometer axis at the contract's full scale, `+limits::SPECIFIC_FORCE_M_S2` (160 m/s²), as a 16 g accelerometer that clips; the message stays valid, so only the estimator's own consistency checks can catch it |
//!
//! [`NodeContext::new`](crate::context::NodeContext::new) reads the table,
//! keeps the entries for its process kind and logs every one at `warn`
//! ([`plan_from_config`]); each node's outlets take the entries of their topic
//! with [`Outlet::with_faults`](crate::ports::Outlet::with_faults). Without
//! a `[faults]` table the plan is empty and an outlet holds `None`: one branch
//! per message.

use se3_core::msg::{
    ActuatorCommand, ImuSample, Message, PoseFix, ProcessKind, Quaternion, RunControl,
    StateEstimate, Status, Vec3, VehicleTruth, imu_flags,
};
use se3_core::topics::Topic;
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, ResolvedConfig};

/// What an injected fault does to a message.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// A NaN in the message's first physical field.
    #[default]
    Nan,
    /// Random bits in every payload field.
    Garbage,
    /// Stamps moved far into the future.
    FutureTime,
    /// Stamps moved into the far past.
    PastTime,
    /// `imu` only: the accelerometer clipped at full scale on every axis (valid data).
    SaturatedAccel,
}

impl FaultKind {
    pub fn as_str(self) -> &'static str {
        match self {
            FaultKind::Nan => "nan",
            FaultKind::Garbage => "garbage",
            FaultKind::FutureTime => "future_time",
            FaultKind::PastTime => "past_time",
            FaultKind::SaturatedAccel => "saturated_accel",
        }
    }
}

/// One `[[faults.inject]]` entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultSpec {
    /// The topic whose publisher corrupts (no default: required).
    pub topic: String,
    /// What it does (default `nan`).
    pub kind: FaultKind,
    /// First header tick eligible (default 0).
    pub from_tick: u64,
    /// Messages corrupted (default 1).
    pub count: u64,
    /// One message in `stride` is corrupted (default 1: consecutive messages).
    pub stride: u64,
    /// Only this process kind corrupts (`"controller"`, ...; default `""`:
    /// whoever publishes the topic).
    pub process: String,
    /// `future_time` / `past_time`: how far the stamps move, ticks (default 1 000 000).
    pub shift_ticks: u64,
}

impl Default for FaultSpec {
    fn default() -> Self {
        Self {
            topic: String::new(),
            kind: FaultKind::Nan,
            from_tick: 0,
            count: 1,
            stride: 1,
            process: String::new(),
            shift_ticks: 1_000_000,
        }
    }
}

/// `[faults]`: test-only fault injection (absent: none).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultsConfig {
    /// The faults (default: none).
    pub inject: Vec<FaultSpec>,
    /// Seed of the `garbage` bits (default 0).
    pub seed: u64,
}

/// A validated [`FaultSpec`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fault {
    pub topic: Topic,
    pub kind: FaultKind,
    pub from_tick: u64,
    pub count: u64,
    pub stride: u64,
    pub process: Option<ProcessKind>,
    pub shift_ticks: u64,
}

/// The faults one process injects, and what the time kinds need.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct FaultPlan {
    pub faults: Vec<Fault>,
    /// Tick period, ns (to move `sample_time_ns` with the tick).
    pub dt_ns: u64,
    pub seed: u64,
}

const TOPIC_NAMES: &str = "truth, imu, pose, estimate, command, status, control";

/// At most this many faults per topic (and per outlet).
pub const MAX_FAULTS_PER_TOPIC: usize = 8;

fn invalid(field: String, message: String) -> ConfigError {
    ConfigError::Invalid { field, message }
}

impl FaultsConfig {
    /// Checks every entry; `dt_ns` is the run's tick period.
    pub fn validate(&self, dt_ns: u64) -> Result<FaultPlan, ConfigError> {
        let mut faults = Vec::with_capacity(self.inject.len());
        for (i, s) in self.inject.iter().enumerate() {
            let field = |name: &str| format!("faults.inject[{i}].{name}");
            let topic = Topic::ALL
                .iter()
                .copied()
                .find(|t| t.name() == s.topic)
                .ok_or_else(|| {
                    invalid(
                        field("topic"),
                        format!("must be one of {TOPIC_NAMES}; got {:?}", s.topic),
                    )
                })?;
            if s.kind == FaultKind::Nan && matches!(topic, Topic::Status | Topic::Control) {
                return Err(invalid(
                    field("kind"),
                    format!(
                        "nan has no field to act on in {} (no floats); use garbage",
                        s.topic
                    ),
                ));
            }
            if s.kind == FaultKind::SaturatedAccel && topic != Topic::Imu {
                return Err(invalid(
                    field("kind"),
                    format!(
                        "saturated_accel acts on the accelerometer of imu only, got topic {}",
                        s.topic
                    ),
                ));
            }
            if s.count == 0 {
                return Err(invalid(field("count"), "must be at least 1, got 0".into()));
            }
            if s.stride == 0 {
                return Err(invalid(field("stride"), "must be at least 1, got 0".into()));
            }
            if matches!(s.kind, FaultKind::FutureTime | FaultKind::PastTime) && s.shift_ticks == 0 {
                return Err(invalid(
                    field("shift_ticks"),
                    "must be at least 1 for a time fault, got 0".into(),
                ));
            }
            let process = if s.process.is_empty() {
                None
            } else {
                Some(
                    ProcessKind::ALL
                        .iter()
                        .copied()
                        .find(|k| k.as_str() == s.process)
                        .ok_or_else(|| {
                            invalid(
                                field("process"),
                                format!("is not a process kind, got {:?}", s.process),
                            )
                        })?,
                )
            };
            faults.push(Fault {
                topic,
                kind: s.kind,
                from_tick: s.from_tick,
                count: s.count,
                stride: s.stride,
                process,
                shift_ticks: s.shift_ticks,
            });
        }
        for t in Topic::ALL {
            let n = faults.iter().filter(|f| f.topic == t).count();
            if n > MAX_FAULTS_PER_TOPIC {
                return Err(invalid(
                    "faults.inject".into(),
                    format!(
                        "at most {MAX_FAULTS_PER_TOPIC} faults per topic, got {n} on {}",
                        t.name()
                    ),
                ));
            }
        }
        Ok(FaultPlan {
            faults,
            dt_ns,
            seed: self.seed,
        })
    }
}

impl FaultPlan {
    /// The faults that process `kind` injects.
    pub fn for_process(&self, kind: ProcessKind) -> FaultPlan {
        FaultPlan {
            faults: self
                .faults
                .iter()
                .copied()
                .filter(|f| f.process.is_none_or(|p| p == kind))
                .collect(),
            ..*self
        }
    }

    /// The injector of an outlet of `topic` (`None`: no fault on that topic).
    pub fn injector(&self, topic: Topic) -> Option<Injector> {
        let mut slots = [None; MAX_FAULTS_PER_TOPIC];
        let mut n = 0;
        for f in self.faults.iter().filter(|f| f.topic == topic) {
            slots[n] = Some(Slot {
                fault: *f,
                done: 0,
                skip: 0,
            });
            n += 1;
        }
        (n > 0).then_some(Injector {
            slots,
            dt_ns: self.dt_ns,
            rng: SplitMix64(self.seed ^ ((topic as u64 + 1) << 40)),
        })
    }
}

/// Reads `[faults]` of `config` and returns the entries of process `kind`
/// (empty without a `[faults]` table), logging each at `warn`. The plan
/// lives in the process's [`crate::context::NodeContext`]; outlets take
/// theirs with [`crate::ports::Outlet::with_faults`].
pub fn plan_from_config(
    config: &ResolvedConfig,
    kind: ProcessKind,
    dt_ns: u64,
) -> Result<FaultPlan, ConfigError> {
    if !config.table.contains_key("faults") {
        return Ok(FaultPlan::default());
    }
    let cfg: FaultsConfig = config.section("faults")?;
    let plan = cfg.validate(dt_ns)?.for_process(kind);
    for f in &plan.faults {
        tracing::warn!(
            process = kind.as_str(),
            topic = f.topic.name(),
            kind = f.kind.as_str(),
            from_tick = f.from_tick,
            count = f.count,
            stride = f.stride,
            "FAULT INJECTION configured: this process will publish corrupted messages"
        );
    }
    Ok(plan)
}

#[derive(Clone, Copy, Debug)]
struct Slot {
    fault: Fault,
    /// Messages corrupted so far.
    done: u64,
    /// Eligible messages to pass before the next corruption.
    skip: u64,
}

/// SplitMix64: reproducible bits for `garbage`.
#[derive(Clone, Copy, Debug)]
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn f64(&mut self) -> f64 {
        f64::from_bits(self.next())
    }

    fn vec3(&mut self) -> Vec3 {
        Vec3::new(self.f64(), self.f64(), self.f64())
    }

    fn quaternion(&mut self) -> Quaternion {
        Quaternion {
            w: self.f64(),
            x: self.f64(),
            y: self.f64(),
            z: self.f64(),
        }
    }

    /// Random flags with an undefined bit set (bit 31 is defined nowhere).
    fn bad_u32(&mut self) -> u32 {
        (self.next() as u32) | (1 << 31)
    }
}

/// The faults of one outlet: corrupts matching messages in place.
#[derive(Clone, Debug)]
pub struct Injector {
    slots: [Option<Slot>; MAX_FAULTS_PER_TOPIC],
    dt_ns: u64,
    rng: SplitMix64,
}

impl Injector {
    /// Applies every due fault to `msg` and to the stamps the outlet will
    /// write (`tick`, `sample_time_ns`); true if anything was corrupted.
    pub fn apply<M: Message>(
        &mut self,
        msg: &mut M,
        tick: &mut u64,
        sample_time_ns: &mut u64,
    ) -> bool {
        let k = *tick;
        let mut any = false;
        for slot in self.slots.iter_mut().flatten() {
            let f = slot.fault;
            if slot.done >= f.count || k < f.from_tick {
                continue;
            }
            if slot.skip > 0 {
                slot.skip -= 1;
                continue;
            }
            slot.done += 1;
            slot.skip = f.stride - 1;
            if slot.done == 1 {
                tracing::warn!(
                    topic = f.topic.name(),
                    kind = f.kind.as_str(),
                    tick = k,
                    "FAULT INJECTION: publishing the first of {} corrupted message(s)",
                    f.count
                );
            }
            corrupt(f, self.dt_ns, &mut self.rng, msg, tick, sample_time_ns);
            any = true;
            if slot.done == f.count {
                tracing::warn!(
                    topic = f.topic.name(),
                    kind = f.kind.as_str(),
                    tick = k,
                    "FAULT INJECTION: done, {} message(s) corrupted",
                    f.count
                );
            }
        }
        any
    }

    /// Messages corrupted so far (over every fault of this outlet).
    pub fn corrupted(&self) -> u64 {
        self.slots.iter().flatten().map(|s| s.done).sum()
    }
}

fn corrupt<M: Message>(
    f: Fault,
    dt_ns: u64,
    rng: &mut SplitMix64,
    msg: &mut M,
    tick: &mut u64,
    sample_time_ns: &mut u64,
) {
    let any: &mut dyn std::any::Any = msg;
    match f.kind {
        FaultKind::Nan => nan(any),
        FaultKind::Garbage => garbage(any, rng),
        FaultKind::SaturatedAccel => {
            if let Some(i) = any.downcast_mut::<ImuSample>() {
                let full_scale = se3_core::msg::limits::SPECIFIC_FORCE_M_S2;
                i.accel_m_s2 = Vec3::new(full_scale, full_scale, full_scale);
            }
        }
        FaultKind::FutureTime | FaultKind::PastTime => {
            let shift_ns = f.shift_ticks.saturating_mul(dt_ns);
            let future = f.kind == FaultKind::FutureTime;
            let mv = |t: u64, by: u64| {
                if future {
                    t.saturating_add(by)
                } else {
                    t.saturating_sub(by)
                }
            };
            *tick = mv(*tick, f.shift_ticks);
            *sample_time_ns = mv(*sample_time_ns, shift_ns);
            if let Some(p) = any.downcast_mut::<PoseFix>() {
                p.measured_time_ns = mv(p.measured_time_ns, shift_ns);
            } else if let Some(i) = any.downcast_mut::<ImuSample>()
                && i.flags & imu_flags::ATTITUDE_VALID != 0
            {
                i.attitude_time_ns = mv(i.attitude_time_ns, shift_ns);
            }
        }
    }
}

fn nan(any: &mut dyn std::any::Any) {
    if let Some(m) = any.downcast_mut::<VehicleTruth>() {
        m.position_m.x = f64::NAN;
    } else if let Some(m) = any.downcast_mut::<ImuSample>() {
        m.gyro_rad_s.x = f64::NAN;
    } else if let Some(m) = any.downcast_mut::<PoseFix>() {
        m.position_m.x = f64::NAN;
    } else if let Some(m) = any.downcast_mut::<StateEstimate>() {
        m.position_m.x = f64::NAN;
    } else if let Some(m) = any.downcast_mut::<ActuatorCommand>() {
        m.thrust_n = f64::NAN;
    }
}

fn garbage(any: &mut dyn std::any::Any, r: &mut SplitMix64) {
    if let Some(m) = any.downcast_mut::<VehicleTruth>() {
        m.position_m = r.vec3();
        m.attitude = r.quaternion();
        m.velocity_body_m_s = r.vec3();
        m.angular_velocity_body_rad_s = r.vec3();
        m.specific_force_body_m_s2 = r.vec3();
        m.achieved_thrust_n = r.f64();
        m.achieved_torque_nm = r.vec3();
        m.rotor_thrusts_n = [r.f64(), r.f64(), r.f64(), r.f64()];
        m.applied_command_seq = r.next();
        m.applied_command_tick = r.next();
        m.flags = r.bad_u32();
    } else if let Some(m) = any.downcast_mut::<ImuSample>() {
        m.gyro_rad_s = r.vec3();
        m.accel_m_s2 = r.vec3();
        m.attitude = r.quaternion();
        m.attitude_time_ns = r.next();
        m.flags = r.bad_u32();
    } else if let Some(m) = any.downcast_mut::<PoseFix>() {
        m.position_m = r.vec3();
        m.noise_std_m = r.f64();
        // The top bit: measured after any sample time a run can reach.
        m.measured_time_ns = r.next() | (1 << 63);
    } else if let Some(m) = any.downcast_mut::<StateEstimate>() {
        m.position_m = r.vec3();
        m.attitude = r.quaternion();
        m.velocity_body_m_s = r.vec3();
        m.angular_velocity_body_rad_s = r.vec3();
        m.gyro_bias_rad_s = r.vec3();
        m.accel_bias_m_s2 = r.vec3();
        m.position_std_m = r.vec3();
        m.flags = r.bad_u32();
    } else if let Some(m) = any.downcast_mut::<ActuatorCommand>() {
        m.thrust_n = r.f64();
        m.torque_nm = r.vec3();
        m.rotor_thrusts_n = [r.f64(), r.f64(), r.f64(), r.f64()];
        m.attitude_error_rad = r.f64();
        m.estimate_seq = r.next();
        m.flags = r.bad_u32();
    } else if let Some(m) = any.downcast_mut::<Status>() {
        m.process = r.bad_u32();
        m.mode = r.bad_u32();
        m.clock = r.bad_u32();
        m.received = r.next();
        m.rejected = r.next();
        m.lost = r.next();
        m.failsafe_entries = r.next();
    } else if let Some(m) = any.downcast_mut::<RunControl>() {
        m.command = r.bad_u32();
        m.tick = r.next();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use se3_core::msg::Header;
    use se3_core::msg::Mode;

    fn plan(text: &str) -> Result<FaultPlan, ConfigError> {
        let cfg = ResolvedConfig::parse(text, "test").expect("toml");
        cfg.section::<FaultsConfig>("faults")?.validate(2_000_000)
    }

    fn good_imu(tick: u64) -> ImuSample {
        ImuSample {
            header: Header {
                tick,
                sample_time_ns: tick * 2_000_000,
                ..Default::default()
            },
            accel_m_s2: Vec3::new(0.0, 0.0, -9.81),
            attitude_time_ns: tick * 2_000_000,
            flags: imu_flags::ATTITUDE_VALID,
            ..Default::default()
        }
    }

    /// Publishes `n` messages through the injector as an outlet would; the ticks
    /// and validity of what went out.
    fn send<M: Message>(
        inj: &mut Injector,
        mut make: impl FnMut(u64) -> M,
        n: u64,
    ) -> Vec<(u64, bool)> {
        (0..n)
            .map(|k| {
                let mut m = make(k);
                let (mut tick, mut t_ns) = (k, k * 2_000_000);
                inj.apply(&mut m, &mut tick, &mut t_ns);
                *m.header_mut() = Header {
                    tick,
                    sample_time_ns: t_ns,
                    ..Default::default()
                };
                (tick, m.validate().is_ok())
            })
            .collect()
    }

    #[test]
    fn nan_faults_hit_count_messages_from_the_first_tick_with_the_stride() {
        let p = plan(concat!(
            "[[faults.inject]]\ntopic = \"imu\"\nkind = \"nan\"\n",
            "from_tick = 10\ncount = 3\nstride = 4\n"
        ))
        .expect("valid");
        let mut inj = p.injector(Topic::Imu).expect("an imu fault");
        assert!(p.injector(Topic::Pose).is_none(), "nothing on other topics");
        let out = send(&mut inj, good_imu, 40);
        let bad: Vec<u64> = out.iter().filter(|(_, ok)| !ok).map(|(k, _)| *k).collect();
        assert_eq!(bad, vec![10, 14, 18]);
        assert_eq!(inj.corrupted(), 3);
    }

    #[test]
    fn garbage_is_always_refused_by_validation() {
        let p = plan(concat!(
            "[faults]\nseed = 7\n[[faults.inject]]\n",
            "topic = \"truth\"\nkind = \"garbage\"\ncount = 100000\n"
        ))
        .expect("valid");
        let every = |topic: Topic| {
            let mut f = p.faults[0];
            f.topic = topic;
            FaultPlan {
                faults: vec![f],
                ..p.clone()
            }
            .injector(topic)
            .expect("injector")
        };
        let n = 20_000;
        let refused = |out: Vec<(u64, bool)>| out.iter().filter(|(_, ok)| !ok).count() as u64;
        let mut truth = VehicleTruth::default();
        truth.set_state(&se3_core::RigidBodyState::at_rest());
        assert_eq!(truth.validate(), Ok(()));
        assert_eq!(refused(send(&mut every(Topic::Truth), |_| truth, n)), n);
        assert_eq!(refused(send(&mut every(Topic::Imu), good_imu, n)), n);
        assert_eq!(
            refused(send(&mut every(Topic::Pose), |_| PoseFix::default(), n)),
            n
        );
        assert_eq!(
            refused(send(
                &mut every(Topic::Estimate),
                |_| StateEstimate::default(),
                n
            )),
            n
        );
        assert_eq!(
            refused(send(
                &mut every(Topic::Command),
                |_| ActuatorCommand::default(),
                n
            )),
            n
        );
        let status = Status {
            process: ProcessKind::Plant.into(),
            mode: Mode::Running.into(),
            clock: 1,
            ..Default::default()
        };
        assert_eq!(status.validate(), Ok(()));
        assert_eq!(refused(send(&mut every(Topic::Status), |_| status, n)), n);
        let control = RunControl {
            command: 1,
            ..Default::default()
        };
        assert_eq!(refused(send(&mut every(Topic::Control), |_| control, n)), n);
    }

    #[test]
    fn time_faults_move_the_stamps_and_keep_the_message_consistent() {
        let p = plan(concat!(
            "[[faults.inject]]\ntopic = \"imu\"\nkind = \"future_time\"\n",
            "from_tick = 5\nshift_ticks = 1000\n",
            "[[faults.inject]]\ntopic = \"pose\"\nkind = \"past_time\"\n",
            "from_tick = 5\nshift_ticks = 1000000\n"
        ))
        .expect("valid");
        let mut imu = p.injector(Topic::Imu).expect("imu");
        let out = send(&mut imu, good_imu, 8);
        assert_eq!(
            out.iter().map(|(k, _)| *k).collect::<Vec<_>>(),
            vec![0, 1, 2, 3, 4, 1005, 6, 7]
        );
        assert!(out.iter().all(|(_, ok)| *ok), "self-consistent: {out:?}");
        let mut m = good_imu(9);
        let (mut k, mut t) = (9, 18_000_000);
        assert!(!imu.apply(&mut m, &mut k, &mut t), "count = 1 is spent");
        assert_eq!((k, imu.corrupted()), (9, 1));

        let mut pose = p.injector(Topic::Pose).expect("pose");
        let mut fix = PoseFix {
            measured_time_ns: 9_000_000,
            ..Default::default()
        };
        let (mut k, mut t) = (6, 12_000_000);
        assert!(pose.apply(&mut fix, &mut k, &mut t));
        assert_eq!(
            (k, t, fix.measured_time_ns),
            (0, 0, 0),
            "saturates at the start of time"
        );
        fix.header.sample_time_ns = t;
        assert_eq!(fix.validate(), Ok(()));
    }

    #[test]
    fn saturated_accel_clips_the_accelerometer_of_count_samples_and_keeps_them_valid() {
        let p = plan(concat!(
            "[[faults.inject]]\ntopic = \"imu\"\nkind = \"saturated_accel\"\n",
            "from_tick = 3\ncount = 4\n"
        ))
        .expect("valid");
        let mut inj = p.injector(Topic::Imu).expect("imu");
        let full_scale = se3_core::msg::limits::SPECIFIC_FORCE_M_S2;
        for k in 0..10u64 {
            let mut m = good_imu(k);
            let (mut tick, mut t_ns) = (k, k * 2_000_000);
            let hit = inj.apply(&mut m, &mut tick, &mut t_ns);
            assert_eq!(hit, (3..7).contains(&k), "tick {k}");
            let expected = if hit {
                Vec3::new(full_scale, full_scale, full_scale)
            } else {
                good_imu(k).accel_m_s2
            };
            assert_eq!(m.accel_m_s2, expected, "tick {k}");
            assert_eq!((tick, t_ns), (k, k * 2_000_000), "stamps untouched");
            m.header.sample_time_ns = t_ns;
            assert_eq!(m.validate(), Ok(()), "still a valid sample at tick {k}");
            assert_eq!(m.gyro_rad_s, good_imu(k).gyro_rad_s);
        }
        assert_eq!(inj.corrupted(), 4);
        let err = plan("[[faults.inject]]\ntopic = \"pose\"\nkind = \"saturated_accel\"\n")
            .expect_err("not on pose");
        assert!(
            err.to_string().starts_with("faults.inject[0].kind"),
            "{err}"
        );
    }

    #[test]
    fn bad_fault_entries_are_refused_with_their_field() {
        let err = plan("[[faults.inject]]\ntopic = \"imus\"\n").expect_err("topic");
        assert!(
            err.to_string().starts_with("faults.inject[0].topic"),
            "{err}"
        );
        let err =
            plan("[[faults.inject]]\ntopic = \"imu\"\n[[faults.inject]]\ntopic = \"status\"\n")
                .expect_err("nan on status");
        assert!(
            err.to_string().starts_with("faults.inject[1].kind"),
            "{err}"
        );
        let err = plan("[[faults.inject]]\ntopic = \"imu\"\nstride = 0\n").expect_err("stride");
        assert!(
            err.to_string().starts_with("faults.inject[0].stride"),
            "{err}"
        );
        let err = plan("[[faults.inject]]\ntopic = \"imu\"\ncount = 0\n").expect_err("count");
        assert!(
            err.to_string().starts_with("faults.inject[0].count"),
            "{err}"
        );
        let err =
            plan("[[faults.inject]]\ntopic = \"imu\"\nprocess = \"pilot\"\n").expect_err("process");
        assert!(
            err.to_string().starts_with("faults.inject[0].process"),
            "{err}"
        );
        let err = plan("[[faults.inject]]\ntopic = \"imu\"\nknd = \"nan\"\n").expect_err("typo");
        assert!(err.to_string().contains("knd"), "{err}");
    }

    #[test]
    fn faults_are_kept_only_by_the_named_process() {
        let p = plan(
            "[[faults.inject]]\ntopic = \"status\"\nkind = \"garbage\"\nprocess = \"controller\"\n\
             [[faults.inject]]\ntopic = \"command\"\n",
        )
        .expect("valid");
        let c = p.for_process(ProcessKind::Controller);
        assert!(c.injector(Topic::Status).is_some() && c.injector(Topic::Command).is_some());
        let e = p.for_process(ProcessKind::Estimator);
        assert!(e.injector(Topic::Status).is_none());
        assert!(
            e.injector(Topic::Command).is_some(),
            "no process: whoever publishes"
        );
        assert!(plan("").expect("no faults").faults.is_empty());
    }
}
