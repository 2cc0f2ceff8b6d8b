//! `se3 replay FILE.mcap`: feeds a recording's `imu` and `pose` (the `truth`
//! with a `passthrough` estimator) through the estimator's and the
//! controller's pure cores, in-process, on the recorded time base, exactly as
//! the node loops call them (`se3_estimator::core::EstimatorCore`,
//! `se3_controller::core::ControllerCore`), and compares the new estimates
//! and commands with the recorded ones, tick by tick.
//!
//! Per IMU sample (in publish order): every recorded fix published at or
//! before its tick is queued (`on_pose`; the sensors publish a tick's fix
//! before its IMU sample), then `on_imu` gives the estimate, which gets the
//! header the estimator's outlet would give it (its own sequence number, the
//! IMU sample's tick and sample time), is validated as the controller's inlet
//! does, and goes to `on_estimate`. A lockstep recording replayed with its own
//! configuration gives the recorded commands bit for bit; a realtime one may
//! differ where the live processes lost or reordered messages, and its
//! failsafe-ladder commands (flag `FAILSAFE`) are not the law's and are not
//! compared.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, Result, bail};
use prost_reflect::{DescriptorPool, DynamicMessage, Value};
use se3_controller::core::ControllerCore;
use se3_core::msg::{
    self, ActuatorCommand, Header, ImuSample, PoseFix, StateEstimate, VehicleTruth, command_flags,
};
use se3_estimator::config::EstimatorConfig;
use se3_estimator::core::EstimatorCore;
use se3_node::config::{ResolvedConfig, RunSection};
use serde::Serialize;

use crate::cli::{ControllerChoice, ScenarioArgs};
use crate::record::{METADATA_RUN, topics};
use crate::run::resolve::{self, Overrides};

/// `se3 replay` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct ReplayArgs {
    /// The recording (`se3 run --record` or `se3 record`).
    pub file: PathBuf,
    /// Replay with this scenario instead of the recorded one (its seed is the recording's).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Replay with this control law.
    #[arg(long, value_enum)]
    pub controller: Option<ControllerChoice>,
    /// Replay without integral action.
    #[arg(long)]
    pub no_integral: bool,
    /// Print the report as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// How the replayed values compare with the recorded ones.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Comparison {
    /// Ticks with a recorded and a replayed value.
    pub compared: u64,
    /// Of those, identical bit for bit.
    pub identical: u64,
    /// The first tick that differs.
    pub first_difference_tick: Option<u64>,
    /// Recorded ticks the replay did not produce, and the other way round.
    pub only_recorded: u64,
    pub only_replayed: u64,
}

impl Comparison {
    fn push(&mut self, tick: u64, same: bool) {
        self.compared += 1;
        if same {
            self.identical += 1;
        } else if self.first_difference_tick.is_none() {
            self.first_difference_tick = Some(tick);
        }
    }
}

/// What `se3 replay` reports.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ReplayReport {
    pub file: String,
    /// `recorded` or the file passed with `--config`.
    pub config: String,
    pub controller: String,
    /// The recording's clock (`lockstep`, `realtime`, `attached`).
    pub recorded_clock: String,
    pub imu_samples: u64,
    pub pose_fixes: u64,
    pub estimates: Comparison,
    pub commands: Comparison,
    /// Every compared command identical bit for bit (and at least one compared).
    pub commands_bit_exact: bool,
    /// Largest `|Δ thrust|`, N, and `|Δ τ|`, N m, between replayed and recorded commands.
    pub max_thrust_diff_n: f64,
    pub max_torque_diff_nm: f64,
    /// Largest `|Δ ρ̂|` between replayed and recorded estimates, m.
    pub max_estimate_position_diff_m: f64,
    /// Replayed estimates the controller's inlet would reject (not fed to the law).
    pub rejected_estimates: u64,
    /// Recorded failsafe-ladder commands (not compared).
    pub failsafe_commands_skipped: u64,
}

/// A recording's messages, decoded.
#[derive(Default)]
pub struct Recorded {
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub truth: Vec<VehicleTruth>,
    pub imu: Vec<ImuSample>,
    pub pose: Vec<PoseFix>,
    pub estimate: Vec<StateEstimate>,
    pub command: Vec<ActuatorCommand>,
}

/// Named-field access to a decoded protobuf message.
struct Fields<'a> {
    m: &'a DynamicMessage,
    channel: &'a str,
}

impl<'a> Fields<'a> {
    fn get(&self, name: &str) -> Result<std::borrow::Cow<'a, Value>> {
        self.m
            .get_field_by_name(name)
            .with_context(|| format!("{}: the schema has no field {name}", self.channel))
    }
    fn f64(&self, name: &str) -> Result<f64> {
        self.get(name)?
            .as_f64()
            .with_context(|| format!("{}: {name} is not a double", self.channel))
    }
    fn u64(&self, name: &str) -> Result<u64> {
        self.get(name)?
            .as_u64()
            .with_context(|| format!("{}: {name} is not a uint64", self.channel))
    }
    fn u32(&self, name: &str) -> Result<u32> {
        self.get(name)?
            .as_u32()
            .with_context(|| format!("{}: {name} is not a uint32", self.channel))
    }
    fn sub<T>(&self, name: &str, f: impl FnOnce(&Fields<'_>) -> Result<T>) -> Result<T> {
        let v = self.get(name)?;
        let m = v
            .as_message()
            .with_context(|| format!("{}: {name} is not a message", self.channel))?;
        f(&Fields {
            m,
            channel: self.channel,
        })
    }
    fn vec3(&self, name: &str) -> Result<msg::Vec3> {
        self.sub(name, |s| {
            Ok(msg::Vec3::new(s.f64("x")?, s.f64("y")?, s.f64("z")?))
        })
    }
    fn quat(&self, name: &str) -> Result<msg::Quaternion> {
        self.sub(name, |s| {
            Ok(msg::Quaternion {
                w: s.f64("w")?,
                x: s.f64("x")?,
                y: s.f64("y")?,
                z: s.f64("z")?,
            })
        })
    }
    fn header(&self) -> Result<Header> {
        self.sub("header", |s| {
            Ok(Header {
                seq: s.u64("seq")?,
                tick: s.u64("tick")?,
                sample_time_ns: s.u64("sample_time_ns")?,
                publish_time_ns: s.u64("publish_time_ns")?,
            })
        })
    }
    fn f64x4(&self, name: &str) -> Result<[f64; 4]> {
        let v = self.get(name)?;
        let list = v
            .as_list()
            .with_context(|| format!("{}: {name} is not a list", self.channel))?;
        let mut out = [0.0; 4];
        for (o, x) in out.iter_mut().zip(list) {
            *o = x
                .as_f64()
                .with_context(|| format!("{}: {name} holds a non-double", self.channel))?;
        }
        Ok(out)
    }
}

fn decode_truth(f: &Fields<'_>) -> Result<VehicleTruth> {
    Ok(VehicleTruth {
        header: f.header()?,
        position_m: f.vec3("position_m")?,
        attitude: f.quat("attitude")?,
        velocity_body_m_s: f.vec3("velocity_body_m_s")?,
        angular_velocity_body_rad_s: f.vec3("angular_velocity_body_rad_s")?,
        specific_force_body_m_s2: f.vec3("specific_force_body_m_s2")?,
        achieved_thrust_n: f.f64("achieved_thrust_n")?,
        achieved_torque_nm: f.vec3("achieved_torque_nm")?,
        rotor_thrusts_n: f.f64x4("rotor_thrusts_n")?,
        applied_command_seq: f.u64("applied_command_seq")?,
        applied_command_tick: f.u64("applied_command_tick")?,
        flags: f.u32("flags")?,
        reserved: 0,
    })
}

fn decode_imu(f: &Fields<'_>) -> Result<ImuSample> {
    Ok(ImuSample {
        header: f.header()?,
        gyro_rad_s: f.vec3("gyro_rad_s")?,
        accel_m_s2: f.vec3("accel_m_s2")?,
        attitude: f.quat("attitude")?,
        attitude_time_ns: f.u64("attitude_time_ns")?,
        flags: f.u32("flags")?,
        reserved: 0,
    })
}

fn decode_pose(f: &Fields<'_>) -> Result<PoseFix> {
    Ok(PoseFix {
        header: f.header()?,
        measured_time_ns: f.u64("measured_time_ns")?,
        position_m: f.vec3("position_m")?,
        noise_std_m: f.f64("noise_std_m")?,
    })
}

fn decode_estimate(f: &Fields<'_>) -> Result<StateEstimate> {
    Ok(StateEstimate {
        header: f.header()?,
        position_m: f.vec3("position_m")?,
        attitude: f.quat("attitude")?,
        velocity_body_m_s: f.vec3("velocity_body_m_s")?,
        angular_velocity_body_rad_s: f.vec3("angular_velocity_body_rad_s")?,
        gyro_bias_rad_s: f.vec3("gyro_bias_rad_s")?,
        accel_bias_m_s2: f.vec3("accel_bias_m_s2")?,
        position_std_m: f.vec3("position_std_m")?,
        flags: f.u32("flags")?,
        reserved: 0,
    })
}

fn decode_command(f: &Fields<'_>) -> Result<ActuatorCommand> {
    Ok(ActuatorCommand {
        header: f.header()?,
        thrust_n: f.f64("thrust_n")?,
        torque_nm: f.vec3("torque_nm")?,
        rotor_thrusts_n: f.f64x4("rotor_thrusts_n")?,
        attitude_error_rad: f.f64("attitude_error_rad")?,
        estimate_seq: f.u64("estimate_seq")?,
        flags: f.u32("flags")?,
        reserved: 0,
    })
}

/// Reads a recording: its metadata records and the stack's topics, decoded
/// through the protobuf schemas stored in the file.
pub fn read_recording(path: &Path) -> Result<Recorded> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("cannot read the recording {}", path.display()))?;
    let mut out = Recorded::default();
    let summary = mcap::Summary::read(&bytes)
        .with_context(|| format!("{} is not a readable MCAP file", path.display()))?;
    if let Some(s) = &summary {
        for index in &s.metadata_indexes {
            let m = mcap::read::metadata(&bytes, index)
                .with_context(|| format!("cannot read the metadata {:?}", index.name))?;
            out.metadata.insert(m.name, m.metadata);
        }
    }
    let mut pools: BTreeMap<u16, prost_reflect::MessageDescriptor> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes)
        .with_context(|| format!("{} is not a readable MCAP file", path.display()))?
    {
        let m = m.with_context(|| format!("{} is damaged", path.display()))?;
        let topic = m.channel.topic.as_str();
        if ![
            topics::TRUTH,
            topics::IMU,
            topics::POSE,
            topics::ESTIMATE,
            topics::COMMAND,
        ]
        .contains(&topic)
        {
            continue;
        }
        let desc = match pools.get(&m.channel.id) {
            Some(d) => d.clone(),
            None => {
                let schema = m
                    .channel
                    .schema
                    .as_ref()
                    .with_context(|| format!("channel {topic} has no schema"))?;
                if schema.encoding != "protobuf" {
                    bail!(
                        "channel {topic}: schema encoding {:?}, expected protobuf",
                        schema.encoding
                    );
                }
                let mut pool = DescriptorPool::new();
                pool.decode_file_descriptor_set(schema.data.as_ref())
                    .with_context(|| format!("channel {topic}: invalid protobuf schema"))?;
                let d = pool.get_message_by_name(&schema.name).with_context(|| {
                    format!("channel {topic}: no message {} in its schema", schema.name)
                })?;
                pools.insert(m.channel.id, d.clone());
                d
            }
        };
        let dm = DynamicMessage::decode(desc, m.data.as_ref())
            .with_context(|| format!("channel {topic}: a message does not decode"))?;
        let f = Fields {
            m: &dm,
            channel: topic,
        };
        match topic {
            topics::TRUTH => out.truth.push(decode_truth(&f)?),
            topics::IMU => out.imu.push(decode_imu(&f)?),
            topics::POSE => out.pose.push(decode_pose(&f)?),
            topics::ESTIMATE => out.estimate.push(decode_estimate(&f)?),
            topics::COMMAND => out.command.push(decode_command(&f)?),
            _ => {}
        }
    }
    Ok(out)
}

/// The configuration to replay with: the recorded resolved scenario, or
/// `--config`, with `--controller` / `--no-integral` applied.
fn replay_config(args: &ReplayArgs, rec: &Recorded) -> Result<(ResolvedConfig, String)> {
    let run_meta = rec.metadata.get(METADATA_RUN);
    let recorded = run_meta
        .and_then(|m| m.get("scenario"))
        .filter(|s| !s.trim().is_empty());
    let recorded_table: Option<toml::Table> = match recorded {
        Some(text) => Some(toml::from_str(text).context("the recorded scenario does not parse")?),
        None => None,
    };
    let seed = recorded_table
        .as_ref()
        .and_then(|t| t.get("run"))
        .and_then(|r| r.get("seed"))
        .and_then(toml::Value::as_integer)
        .map(|s| s as u64);
    let overridden = args.config.is_some() || args.controller.is_some() || args.no_integral;
    if !overridden {
        let Some(table) = recorded_table else {
            bail!(
                "the recording carries no scenario (metadata {METADATA_RUN}.scenario): pass --config"
            );
        };
        return Ok((
            ResolvedConfig {
                origin: "(recorded)".to_string(),
                table,
            },
            "recorded".to_string(),
        ));
    }
    let (text, origin) = match &args.config {
        Some(p) => (
            std::fs::read_to_string(p)
                .with_context(|| format!("cannot read config file {}", p.display()))?,
            p.display().to_string(),
        ),
        None => {
            let mut t =
                recorded_table.context("the recording carries no scenario: pass --config")?;
            t.remove("run");
            t.remove("latency");
            (toml::to_string(&t)?, "(recorded)".to_string())
        }
    };
    let scenario_args = ScenarioArgs {
        config: None,
        duration: None,
        no_integral: args.no_integral,
        controller: args.controller,
    };
    let resolved = resolve::resolve_text(
        &text,
        &origin,
        &scenario_args,
        &Overrides {
            seed,
            ..Default::default()
        },
    )?;
    Ok((
        ResolvedConfig {
            origin: origin.clone(),
            table: resolved.table,
        },
        origin,
    ))
}

fn same_bits(a: f64, b: f64) -> bool {
    a.to_bits() == b.to_bits()
}

fn same_vec(a: &msg::Vec3, b: &msg::Vec3) -> bool {
    same_bits(a.x, b.x) && same_bits(a.y, b.y) && same_bits(a.z, b.z)
}

fn same_estimate(a: &StateEstimate, b: &StateEstimate) -> bool {
    same_vec(&a.position_m, &b.position_m)
        && same_bits(a.attitude.w, b.attitude.w)
        && same_bits(a.attitude.x, b.attitude.x)
        && same_bits(a.attitude.y, b.attitude.y)
        && same_bits(a.attitude.z, b.attitude.z)
        && same_vec(&a.velocity_body_m_s, &b.velocity_body_m_s)
        && same_vec(
            &a.angular_velocity_body_rad_s,
            &b.angular_velocity_body_rad_s,
        )
        && same_vec(&a.gyro_bias_rad_s, &b.gyro_bias_rad_s)
        && same_vec(&a.accel_bias_m_s2, &b.accel_bias_m_s2)
        && same_vec(&a.position_std_m, &b.position_std_m)
        && a.flags == b.flags
}

fn same_command(a: &ActuatorCommand, b: &ActuatorCommand) -> bool {
    same_bits(a.thrust_n, b.thrust_n)
        && same_vec(&a.torque_nm, &b.torque_nm)
        && same_bits(a.attitude_error_rad, b.attitude_error_rad)
        && a.flags == b.flags
        && a.estimate_seq == b.estimate_seq
}

/// Replays a decoded recording.
pub fn replay(args: &ReplayArgs, rec: &Recorded) -> Result<ReplayReport> {
    let (cfg, config_name) = replay_config(args, rec)?;
    let run: RunSection = cfg.section("run")?;
    let time = run.validate()?;
    let est_cfg: EstimatorConfig = cfg.section("estimator")?;
    let mut estimator = EstimatorCore::new(&est_cfg, time)
        .map_err(|e| anyhow::anyhow!("the estimator refuses the configuration: {e}"))?;
    let mut controller = ControllerCore::from_config(&cfg, time)
        .map_err(|e| anyhow::anyhow!("the controller refuses the configuration: {e}"))?;
    let mut report = ReplayReport {
        file: args.file.display().to_string(),
        config: config_name,
        controller: controller.law_name().to_string(),
        recorded_clock: rec
            .metadata
            .get(METADATA_RUN)
            .and_then(|m| m.get("clock"))
            .cloned()
            .unwrap_or_default(),
        imu_samples: rec.imu.len() as u64,
        pose_fixes: rec.pose.len() as u64,
        ..Default::default()
    };
    // The recorded values by tick (the last one of a tick wins, as the recorder's CSV).
    let mut recorded_estimates: BTreeMap<u64, StateEstimate> = BTreeMap::new();
    for e in &rec.estimate {
        recorded_estimates.insert(e.header.tick, *e);
    }
    let mut recorded_commands: BTreeMap<u64, ActuatorCommand> = BTreeMap::new();
    for c in &rec.command {
        if c.has_flag(command_flags::FAILSAFE) {
            report.failsafe_commands_skipped += 1;
            continue;
        }
        recorded_commands.insert(c.header.tick, *c);
    }
    let mut replayed_estimates: BTreeMap<u64, StateEstimate> = BTreeMap::new();
    let mut replayed_commands: BTreeMap<u64, ActuatorCommand> = BTreeMap::new();
    let mut estimate_seq = 0u64;
    let mut on_estimate =
        |mut e: StateEstimate, tick: u64, sample_time_ns: u64, report: &mut ReplayReport| {
            // The estimator's outlet stamps the header; the controller's inlet validates.
            e.header = Header {
                seq: estimate_seq,
                tick,
                sample_time_ns,
                publish_time_ns: 0,
            };
            estimate_seq += 1;
            replayed_estimates.insert(tick, e);
            if e.validate().is_err() {
                report.rejected_estimates += 1;
                return;
            }
            if let Some(mut c) = controller.on_estimate(&e) {
                c.header = Header {
                    tick,
                    sample_time_ns,
                    ..Default::default()
                };
                replayed_commands.insert(tick, c);
            }
        };
    if estimator.is_passthrough() {
        let mut truth = rec.truth.clone();
        truth.sort_by_key(|t| t.header.seq);
        for t in &truth {
            if let Some(e) = estimator.on_truth(t) {
                on_estimate(e, t.header.tick, t.header.sample_time_ns, &mut report);
            }
        }
    } else {
        let mut imu = rec.imu.clone();
        imu.sort_by_key(|m| m.header.seq);
        let mut pose = rec.pose.clone();
        pose.sort_by_key(|p| p.header.seq);
        let mut next_pose = 0;
        for m in &imu {
            while next_pose < pose.len() && pose[next_pose].header.tick <= m.header.tick {
                estimator.on_pose(pose[next_pose]);
                next_pose += 1;
            }
            if let Some(e) = estimator.on_imu(m) {
                on_estimate(e, m.header.tick, m.header.sample_time_ns, &mut report);
            }
        }
    }
    for (tick, e) in &replayed_estimates {
        match recorded_estimates.get(tick) {
            Some(r) => {
                report.estimates.push(*tick, same_estimate(e, r));
                let d = (nalgebra::Vector3::from(e.position_m)
                    - nalgebra::Vector3::from(r.position_m))
                .norm();
                report.max_estimate_position_diff_m = report.max_estimate_position_diff_m.max(d);
            }
            None => report.estimates.only_replayed += 1,
        }
    }
    report.estimates.only_recorded = recorded_estimates
        .keys()
        .filter(|k| !replayed_estimates.contains_key(k))
        .count() as u64;
    for (tick, c) in &replayed_commands {
        match recorded_commands.get(tick) {
            Some(r) => {
                report.commands.push(*tick, same_command(c, r));
                report.max_thrust_diff_n = report
                    .max_thrust_diff_n
                    .max((c.thrust_n - r.thrust_n).abs());
                let d = (nalgebra::Vector3::from(c.torque_nm)
                    - nalgebra::Vector3::from(r.torque_nm))
                .norm();
                report.max_torque_diff_nm = report.max_torque_diff_nm.max(d);
            }
            None => report.commands.only_replayed += 1,
        }
    }
    report.commands.only_recorded = recorded_commands
        .keys()
        .filter(|k| !replayed_commands.contains_key(k))
        .count() as u64;
    report.commands_bit_exact = report.commands.compared > 0
        && report.commands.identical == report.commands.compared
        && report.commands.only_recorded == 0
        && report.commands.only_replayed == 0;
    Ok(report)
}

/// `se3 replay`: reads, replays, prints; the exit code is 0 (the report says how they differ).
pub fn main(args: &ReplayArgs) -> Result<i32> {
    let rec = read_recording(&args.file)?;
    let report = replay(args, &rec)?;
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        crate::cli::print_human(
            &format!(
                "se3 replay: {} ({} controller, config {})",
                report.file, report.controller, report.config
            ),
            &report,
        )?;
    }
    Ok(0)
}
