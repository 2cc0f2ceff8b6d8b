//! Configuration shared by the node binaries: the `[stack]` and `[run]`
//! sections of the resolved scenario file, and reading that file.

use std::path::Path;
use std::time::Duration;

use se3_core::names::{INSTANCE_RULE, validate_instance};
use serde::{Deserialize, Serialize};

/// A problem with the `[stack]` or `[run]` section, naming the field.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{field} {message}")]
    Invalid { field: String, message: String },
    #[error("cannot read config {path}: {message}")]
    Read { path: String, message: String },
    #[error("invalid config {origin}: [{section}]: {message}")]
    Parse {
        origin: String,
        section: String,
        message: String,
    },
}

pub(crate) fn invalid(field: &str, message: String) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_string(),
        message,
    }
}

/// What the plant applies while it has no fresh command.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailsafeMode {
    /// Collective thrust `m g` of the plant's vehicle and zero torque: the
    /// vehicle keeps its attitude rate and roughly its height (a bench
    /// failsafe; a real vehicle would also level).
    #[default]
    Hover,
    /// Zero thrust, zero torque (the vehicle falls).
    MotorsOff,
}

/// When the launcher pins the four processes onto one CPU.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CpuPinning {
    /// In lockstep only (default): the loop is a strict pipeline, one process
    /// works at a time, so one CPU loses nothing and every hop is a plain
    /// context switch instead of a cross-CPU wake-up (about 3x the throughput
    /// on a 2-vCPU VM, where waking an idle vCPU is expensive).
    #[default]
    Lockstep,
    /// In both clock modes.
    Always,
    /// Never: the scheduler places the processes.
    Never,
}

/// `[stack]`: how the processes run and watch each other.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StackConfig {
    /// Instance name: services are `se3/<instance>/<topic>` (default `default`; `--instance` overrides).
    pub instance: String,
    /// iceoryx2 file prefix; empty = iceoryx2's default `iox2_` (tests use their own).
    pub iceoryx_prefix: String,
    /// Plant: no fresh command for this long enters the failsafe, ms (default 20).
    pub command_timeout_ms: f64,
    /// Plant, lockstep: wall time to wait for command k before the failsafe, ms (default 2000).
    pub lockstep_timeout_ms: f64,
    /// What the plant applies in failsafe (default `hover`).
    pub failsafe: FailsafeMode,
    /// Realtime: an input silent for longer is reported as a silent peer, ms (default 100).
    pub peer_deadline_ms: f64,
    /// Plant, realtime: a tick waking later than this after its deadline is late, µs (default 500).
    pub late_threshold_us: f64,
    /// Heartbeat rate of every process, Hz (default 10).
    pub status_rate_hz: f64,
    /// Plant, realtime: `SCHED_FIFO` priority of the tick loop, 0 = normal scheduling (default 0).
    pub plant_realtime_priority: u32,
    /// Plant, realtime: lock memory with `mlockall` (default false).
    pub lock_memory: bool,
    /// When `se3 run` pins its four processes onto one CPU (default `lockstep`).
    pub cpu_pinning: CpuPinning,
    /// That CPU; -1 = the highest-numbered CPU the launcher may use (default -1).
    pub pinned_cpu: i32,
    /// What `se3 run` flies: `sim` (se3-plant + se3-sensors, default), `mavlink`
    /// (the se3-mavlink driver next to `se3`), or the path of a driver executable
    /// written with the driver kit (`se3 run --plant` overrides).
    pub plant: String,
    /// Extra command-line arguments for a driver (after the node arguments), e.g.
    /// its device path (default none; ignored with `plant = "sim"`).
    pub plant_args: Vec<String>,
    /// `se3 run`: wall time from starting the processes to the first recorded
    /// tick (every process connected and the vehicle ticking); past it the run
    /// stops with exit code 5, ms (default 20000).
    pub startup_timeout_ms: f64,
    /// `se3 run`: wall time without a new tick from the vehicle once it has
    /// ticked (a simulator gone, a driver stalled or hung) before the run
    /// stops as failed, exit code 6; a realtime run also fails when it is
    /// this far past its duration. ms (default 3000; more than
    /// `lockstep_timeout_ms`, which a lockstep plant may wait per tick).
    pub silence_timeout_ms: f64,
}

/// What `se3 run` starts in place of the vehicle (`stack.plant`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PlantChoice {
    /// `se3-plant` + `se3-sensors`.
    Sim,
    /// `se3-mavlink`, found next to the launcher.
    Mavlink,
    /// A driver executable (path as given).
    Driver(std::path::PathBuf),
}

impl PlantChoice {
    pub fn parse(s: &str) -> Result<Self, ConfigError> {
        match s.trim() {
            "sim" => Ok(Self::Sim),
            "mavlink" => Ok(Self::Mavlink),
            "" => Err(invalid(
                "stack.plant",
                "must be \"sim\", \"mavlink\" or the path of a driver executable, got \"\"".into(),
            )),
            path => Ok(Self::Driver(path.into())),
        }
    }
}

impl Default for StackConfig {
    fn default() -> Self {
        Self {
            instance: "default".to_string(),
            iceoryx_prefix: String::new(),
            command_timeout_ms: 20.0,
            lockstep_timeout_ms: 2000.0,
            failsafe: FailsafeMode::Hover,
            peer_deadline_ms: 100.0,
            late_threshold_us: 500.0,
            status_rate_hz: 10.0,
            plant_realtime_priority: 0,
            lock_memory: false,
            cpu_pinning: CpuPinning::Lockstep,
            pinned_cpu: -1,
            plant: "sim".to_string(),
            plant_args: Vec::new(),
            startup_timeout_ms: 20_000.0,
            silence_timeout_ms: 3000.0,
        }
    }
}

/// Validated [`StackConfig`].
#[derive(Clone, Debug, PartialEq)]
pub struct StackParams {
    pub instance: String,
    pub iceoryx_prefix: Option<String>,
    pub command_timeout: Duration,
    pub lockstep_timeout: Duration,
    pub failsafe: FailsafeMode,
    pub peer_deadline: Duration,
    pub late_threshold: Duration,
    pub status_period: Duration,
    pub plant_realtime_priority: u32,
    pub lock_memory: bool,
    pub cpu_pinning: CpuPinning,
    /// `None`: the highest-numbered allowed CPU.
    pub pinned_cpu: Option<usize>,
    pub plant: PlantChoice,
    pub plant_args: Vec<String>,
    pub startup_timeout: Duration,
    pub silence_timeout: Duration,
}

impl StackParams {
    /// The CPU the launcher pins the stack to in this clock mode, if any.
    pub fn cpu_for(&self, lockstep: bool) -> Option<usize> {
        let pin = match self.cpu_pinning {
            CpuPinning::Lockstep => lockstep,
            CpuPinning::Always => true,
            CpuPinning::Never => false,
        };
        if !pin {
            return None;
        }
        self.pinned_cpu
            .or_else(|| crate::os::allowed_cpus().last().copied())
    }
}

fn positive_ms(field: &str, v: f64, max: f64) -> Result<Duration, ConfigError> {
    if v.is_finite() && v > 0.0 && v <= max {
        Ok(Duration::from_secs_f64(v * 1e-3))
    } else {
        Err(invalid(field, format!("must be in (0, {max}] ms, got {v}")))
    }
}

impl StackConfig {
    pub fn validate(&self) -> Result<StackParams, ConfigError> {
        validate_instance(&self.instance).map_err(|_| {
            invalid(
                "stack.instance",
                format!("{INSTANCE_RULE}, got {:?}", self.instance),
            )
        })?;
        let prefix = (!self.iceoryx_prefix.is_empty()).then(|| self.iceoryx_prefix.clone());
        if let Some(p) = &prefix
            && (p.len() > 32 || !p.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_'))
        {
            return Err(invalid(
                "stack.iceoryx_prefix",
                format!("must be up to 32 of [A-Za-z0-9_], got {p:?}"),
            ));
        }
        if !(self.status_rate_hz.is_finite()
            && self.status_rate_hz > 0.0
            && self.status_rate_hz <= 1000.0)
        {
            return Err(invalid(
                "stack.status_rate_hz",
                format!("must be in (0, 1000], got {}", self.status_rate_hz),
            ));
        }
        if self.plant_realtime_priority > 99 {
            return Err(invalid(
                "stack.plant_realtime_priority",
                format!(
                    "must be 0 (off) or 1..=99, got {}",
                    self.plant_realtime_priority
                ),
            ));
        }
        if self.pinned_cpu < -1 || self.pinned_cpu >= 1024 {
            return Err(invalid(
                "stack.pinned_cpu",
                format!("must be -1 (auto) or a CPU number, got {}", self.pinned_cpu),
            ));
        }
        if self.silence_timeout_ms <= self.lockstep_timeout_ms {
            return Err(invalid(
                "stack.silence_timeout_ms",
                format!(
                    "must be longer than stack.lockstep_timeout_ms = {} (a lockstep plant waits that long for a \
                     command before its failsafe step), got {}",
                    self.lockstep_timeout_ms, self.silence_timeout_ms
                ),
            ));
        }
        Ok(StackParams {
            instance: self.instance.clone(),
            iceoryx_prefix: prefix,
            command_timeout: positive_ms(
                "stack.command_timeout_ms",
                self.command_timeout_ms,
                60_000.0,
            )?,
            lockstep_timeout: positive_ms(
                "stack.lockstep_timeout_ms",
                self.lockstep_timeout_ms,
                600_000.0,
            )?,
            failsafe: self.failsafe,
            peer_deadline: positive_ms("stack.peer_deadline_ms", self.peer_deadline_ms, 600_000.0)?,
            late_threshold: Duration::from_secs_f64(
                positive_ms("stack.late_threshold_us", self.late_threshold_us, 1e6)?.as_secs_f64()
                    * 1e-3,
            ),
            status_period: Duration::from_secs_f64(1.0 / self.status_rate_hz),
            plant_realtime_priority: self.plant_realtime_priority,
            lock_memory: self.lock_memory,
            cpu_pinning: self.cpu_pinning,
            pinned_cpu: usize::try_from(self.pinned_cpu).ok(),
            plant: PlantChoice::parse(&self.plant)?,
            plant_args: self.plant_args.clone(),
            startup_timeout: positive_ms(
                "stack.startup_timeout_ms",
                self.startup_timeout_ms,
                3_600_000.0,
            )?,
            silence_timeout: positive_ms(
                "stack.silence_timeout_ms",
                self.silence_timeout_ms,
                3_600_000.0,
            )?,
        })
    }
}

/// The projection of the paper's printed initial attitude onto SO(3) (math doc).
pub const PAPER_INITIAL_ATTITUDE_ROWS: [[f64; 3]; 3] = [
    [-0.260629004, -0.438002551, 0.860364044],
    [0.513538781, -0.817527029, -0.260629004],
    [0.817527029, 0.373902825, 0.438002551],
];

/// `[run]`: written by the launcher into the resolved config it hands to every
/// child: the values the children cannot resolve themselves (the seed after
/// `--seed`, the duration after `--duration`, the initial state after the
/// scenario's projection onto SO(3)).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Plant tick and control rate, Hz (default 500).
    pub control_rate_hz: f64,
    /// Seed of every random number generator (default 0; < 2^63).
    pub seed: u64,
    /// The plant stops ticking after this simulated time, s (default 30).
    pub duration_s: f64,
    /// Initial position ρ(0), NED, m.
    pub initial_position_m: [f64; 3],
    /// Initial attitude R(0) by rows, a rotation (checked to 1e-9).
    pub initial_attitude_rows: [[f64; 3]; 3],
    /// Initial body velocity ν(0), m/s.
    pub initial_velocity_body_m_s: [f64; 3],
    /// Initial body angular velocity ω(0), rad/s.
    pub initial_angular_velocity_rad_s: [f64; 3],
}

impl Default for RunSection {
    fn default() -> Self {
        Self {
            control_rate_hz: 500.0,
            seed: 0,
            duration_s: 30.0,
            initial_position_m: [-1.0, 0.7, 4.0],
            initial_attitude_rows: PAPER_INITIAL_ATTITUDE_ROWS,
            initial_velocity_body_m_s: [0.1, -0.8, 0.7],
            initial_angular_velocity_rad_s: [-1.0, 0.3, -2.0],
        }
    }
}

impl RunSection {
    /// From a state (the launcher's side).
    pub fn with_initial_state(mut self, s: &se3_core::RigidBodyState) -> Self {
        self.initial_position_m = s.rho.into();
        self.initial_attitude_rows = [0, 1, 2].map(|i| [s.r[(i, 0)], s.r[(i, 1)], s.r[(i, 2)]]);
        self.initial_velocity_body_m_s = s.nu.into();
        self.initial_angular_velocity_rad_s = s.omega.into();
        self
    }

    /// Checks the section; returns the time base.
    pub fn validate(&self) -> Result<se3_core::time::TimeBase, ConfigError> {
        if !(self.control_rate_hz.is_finite()
            && self.control_rate_hz >= 1.0
            && self.control_rate_hz <= 100_000.0)
        {
            return Err(invalid(
                "run.control_rate_hz",
                format!("must be in [1, 100000], got {}", self.control_rate_hz),
            ));
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0) {
            return Err(invalid(
                "run.duration_s",
                format!("must be positive, got {}", self.duration_s),
            ));
        }
        if self.seed > i64::MAX as u64 {
            return Err(invalid(
                "run.seed",
                format!("must be below 2^63, got {}", self.seed),
            ));
        }
        self.initial_state()?;
        Ok(se3_core::time::TimeBase::from_rate_hz(self.control_rate_hz))
    }

    /// The initial rigid-body state.
    pub fn initial_state(&self) -> Result<se3_core::RigidBodyState, ConfigError> {
        let rows = self.initial_attitude_rows;
        let r = nalgebra::Matrix3::from_fn(|i, j| rows[i][j]);
        if !se3_core::so3::is_rotation(&r, 1e-9) {
            return Err(invalid(
                "run.initial_attitude_rows",
                format!("must be a rotation, got {rows:?}"),
            ));
        }
        let s = se3_core::RigidBodyState {
            rho: self.initial_position_m.into(),
            r,
            nu: self.initial_velocity_body_m_s.into(),
            omega: self.initial_angular_velocity_rad_s.into(),
        };
        if !s.is_finite() {
            return Err(invalid("run.initial_*", "must be finite".to_string()));
        }
        Ok(s)
    }
}

/// The resolved scenario file a node reads: each process takes the tables it
/// needs and ignores the others.
#[derive(Clone, Debug, Default)]
pub struct ResolvedConfig {
    pub origin: String,
    pub table: toml::Table,
}

impl ResolvedConfig {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let table: toml::Table = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            section: "*".to_string(),
            message: e.to_string(),
        })?;
        Ok(Self {
            origin: origin.to_string(),
            table,
        })
    }

    /// Deserialises table `name` (its `Default` when absent).
    pub fn section<T: serde::de::DeserializeOwned + Default>(
        &self,
        name: &str,
    ) -> Result<T, ConfigError> {
        match self.table.get(name) {
            None => Ok(T::default()),
            Some(v) => v
                .clone()
                .try_into()
                .map_err(|e: toml::de::Error| ConfigError::Parse {
                    origin: self.origin.clone(),
                    section: name.to_string(),
                    message: e.to_string(),
                }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stack_config_is_validated_with_field_names() {
        assert!(StackConfig::default().validate().is_ok());
        let err = StackConfig {
            command_timeout_ms: -1.0,
            ..Default::default()
        }
        .validate()
        .expect_err("bad");
        assert!(
            err.to_string().starts_with("stack.command_timeout_ms"),
            "{err}"
        );
        let err = StackConfig {
            instance: "a b".into(),
            ..Default::default()
        }
        .validate()
        .expect_err("bad");
        assert!(err.to_string().starts_with("stack.instance"), "{err}");
        assert_eq!(
            err.to_string().matches("stack.instance").count(),
            1,
            "the field is named once: {err}"
        );
        let cfg = ResolvedConfig::parse("[stack]\ncommand_timeot_ms = 3\n", "t").expect("toml");
        let err = cfg.section::<StackConfig>("stack").expect_err("typo");
        assert!(err.to_string().contains("command_timeot_ms"), "{err}");
        let cfg =
            ResolvedConfig::parse("[stack]\nfailsafe = \"motors_off\"\n[other]\nx = 1\n", "t")
                .expect("toml");
        let s: StackConfig = cfg.section("stack").expect("valid");
        assert_eq!(s.failsafe, FailsafeMode::MotorsOff);
        let r: RunSection = cfg.section("run").expect("absent is default");
        assert_eq!(r, RunSection::default());
    }

    #[test]
    fn the_launchers_wall_clock_limits_are_validated_with_their_names() {
        let p = StackConfig::default().validate().expect("defaults");
        assert_eq!(p.startup_timeout, Duration::from_secs(20));
        assert_eq!(p.silence_timeout, Duration::from_secs(3));
        for (cfg, field) in [
            (
                StackConfig {
                    startup_timeout_ms: 0.0,
                    ..Default::default()
                },
                "stack.startup_timeout_ms",
            ),
            (
                StackConfig {
                    silence_timeout_ms: f64::NAN,
                    ..Default::default()
                },
                "stack.silence_timeout_ms",
            ),
            (
                StackConfig {
                    silence_timeout_ms: 1000.0,
                    lockstep_timeout_ms: 2000.0,
                    ..Default::default()
                },
                "stack.silence_timeout_ms",
            ),
        ] {
            let err = cfg.validate().expect_err("bad");
            assert!(err.to_string().starts_with(field), "{err}");
        }
    }

    #[test]
    fn run_section_round_trips_through_toml() {
        let mut s = se3_core::RigidBodyState::at_rest();
        s.r = se3_core::so3::exp(&nalgebra::Vector3::new(0.3, -1.2, 2.0));
        s.rho.x = 0.1 + 0.2;
        let run = RunSection {
            seed: 42,
            ..Default::default()
        }
        .with_initial_state(&s);
        let text = toml::to_string(&toml::Table::from_iter([(
            "run".to_string(),
            toml::Value::try_from(&run).expect("value"),
        )]))
        .expect("toml");
        let back: RunSection = ResolvedConfig::parse(&text, "t")
            .expect("parse")
            .section("run")
            .expect("run");
        assert_eq!(back, run);
        assert_eq!(back.initial_state().expect("state"), s);
        assert!(
            RunSection {
                control_rate_hz: 0.0,
                ..Default::default()
            }
            .validate()
            .is_err()
        );
        let mut bad = RunSection::default();
        bad.initial_attitude_rows[0][0] = 2.0;
        let err = bad.validate().expect_err("not a rotation");
        assert!(
            err.to_string().starts_with("run.initial_attitude_rows"),
            "{err}"
        );
    }
}
