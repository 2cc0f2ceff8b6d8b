//! The restart policies of `se3 run` (`[supervisor]`): which child is
//! restarted when it dies, how often, and after what back-off.
//!
//! ```toml
//! [supervisor]
//! policy = "never"          # every process: "never" (default) | "on_failure"
//! max_restarts = 3          # per process, over the run
//! backoff_initial_ms = 100  # the first restart waits this long after the death,
//! backoff_max_ms = 2000     # each next one twice as long, up to this
//! [supervisor.per_process]  # optional: a policy per process
//! controller = "on_failure"
//! ```
//!
//! The vehicle (`se3-plant` or the driver) is never restarted: it is the clock
//! of the run (a new one would start again at tick 0) and a simulated plant
//! would lose its state. Its death ends the run. `--restart N` is short for
//! `policy = "on_failure"`, `max_restarts = N`.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use se3_core::msg::ProcessKind;
use serde::{Deserialize, Serialize};

/// When a dead child is started again.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RestartPolicy {
    /// A death ends the run (exit code 4).
    #[default]
    Never,
    /// A death other than the launcher's own stop restarts it, with back-off.
    OnFailure,
}

/// `[supervisor]` of the scenario file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorConfig {
    pub policy: RestartPolicy,
    /// Policies by process: `sensors`, `estimator`, `controller` (the vehicle: see the module doc).
    pub per_process: BTreeMap<String, RestartPolicy>,
    pub max_restarts: u32,
    pub backoff_initial_ms: f64,
    pub backoff_max_ms: f64,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        Self {
            policy: RestartPolicy::Never,
            per_process: BTreeMap::new(),
            max_restarts: 3,
            backoff_initial_ms: 100.0,
            backoff_max_ms: 2000.0,
        }
    }
}

/// A bad `[supervisor]` value, named.
#[derive(Debug, thiserror::Error)]
pub enum SupervisorError {
    #[error(
        "supervisor.per_process.{0}: no such restartable process (sensors, estimator, controller)"
    )]
    UnknownProcess(String),
    #[error(
        "supervisor.per_process.{0}: the vehicle process is never restarted (it is the run's clock)"
    )]
    Vehicle(String),
    #[error("supervisor.{field} must be in [0, 600000] ms, got {value}")]
    Backoff { field: &'static str, value: f64 },
}

/// The validated policies.
#[derive(Clone, Debug, PartialEq)]
pub struct Supervisor {
    default: RestartPolicy,
    per_process: Vec<(ProcessKind, RestartPolicy)>,
    pub max_restarts: u32,
    backoff_initial: Duration,
    backoff_max: Duration,
}

fn kind_of(name: &str) -> Option<ProcessKind> {
    match name {
        "sensors" => Some(ProcessKind::Sensors),
        "estimator" => Some(ProcessKind::Estimator),
        "controller" => Some(ProcessKind::Controller),
        "plant" => Some(ProcessKind::Plant),
        "driver" => Some(ProcessKind::Driver),
        _ => None,
    }
}

fn ms(field: &'static str, value: f64) -> Result<Duration, SupervisorError> {
    if value.is_finite() && (0.0..=600_000.0).contains(&value) {
        Ok(Duration::from_secs_f64(value * 1e-3))
    } else {
        Err(SupervisorError::Backoff { field, value })
    }
}

impl SupervisorConfig {
    /// Validates; `restart_flag` is `--restart N` (N > 0 turns `on_failure` on, N restarts).
    pub fn validate(&self, restart_flag: u32) -> Result<Supervisor, SupervisorError> {
        let mut per_process = Vec::new();
        for (name, policy) in &self.per_process {
            match kind_of(name) {
                None => return Err(SupervisorError::UnknownProcess(name.clone())),
                Some(ProcessKind::Plant | ProcessKind::Driver) => {
                    return Err(SupervisorError::Vehicle(name.clone()));
                }
                Some(kind) => {
                    per_process.push((kind, *policy));
                }
            }
        }
        let (default, max_restarts) = if restart_flag > 0 {
            (RestartPolicy::OnFailure, restart_flag)
        } else {
            (self.policy, self.max_restarts)
        };
        Ok(Supervisor {
            default,
            per_process,
            max_restarts,
            backoff_initial: ms("backoff_initial_ms", self.backoff_initial_ms)?,
            backoff_max: ms("backoff_max_ms", self.backoff_max_ms)?,
        })
    }
}

/// What to do about a child that died.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Decision {
    /// Start it again at this instant (the back-off).
    RestartAt(Instant),
    /// The policy is `never`, or it is the vehicle.
    GiveUp,
    /// `max_restarts` reached.
    Exhausted,
}

impl Supervisor {
    pub fn policy(&self, kind: ProcessKind) -> RestartPolicy {
        if matches!(kind, ProcessKind::Plant | ProcessKind::Driver) {
            return RestartPolicy::Never;
        }
        self.per_process
            .iter()
            .find(|(k, _)| *k == kind)
            .map_or(self.default, |(_, p)| *p)
    }

    /// The back-off before restart number `n` (1-based): `initial · 2^(n−1)`, capped.
    pub fn backoff(&self, n: u32) -> Duration {
        let factor = 2u32.saturating_pow(n.saturating_sub(1).min(20));
        self.backoff_initial
            .saturating_mul(factor)
            .min(self.backoff_max)
    }

    /// `kind` died at `at` after `restarts_so_far` restarts.
    pub fn decide(&self, kind: ProcessKind, restarts_so_far: u32, at: Instant) -> Decision {
        match self.policy(kind) {
            RestartPolicy::Never => Decision::GiveUp,
            RestartPolicy::OnFailure if restarts_so_far >= self.max_restarts => Decision::Exhausted,
            RestartPolicy::OnFailure => Decision::RestartAt(at + self.backoff(restarts_so_far + 1)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn by_default_nothing_is_restarted_and_the_restart_flag_turns_it_on() {
        let s = SupervisorConfig::default().validate(0).expect("defaults");
        let now = Instant::now();
        assert_eq!(s.decide(ProcessKind::Controller, 0, now), Decision::GiveUp);
        let s = SupervisorConfig::default()
            .validate(2)
            .expect("--restart 2");
        assert_eq!(
            s.decide(ProcessKind::Controller, 0, now),
            Decision::RestartAt(now + Duration::from_millis(100))
        );
        assert_eq!(
            s.decide(ProcessKind::Controller, 2, now),
            Decision::Exhausted
        );
        // The vehicle never, whatever the flag says.
        assert_eq!(s.decide(ProcessKind::Plant, 0, now), Decision::GiveUp);
        assert_eq!(s.decide(ProcessKind::Driver, 0, now), Decision::GiveUp);
    }

    #[test]
    fn the_back_off_doubles_up_to_its_cap() {
        let s = SupervisorConfig {
            policy: RestartPolicy::OnFailure,
            max_restarts: 10,
            ..Default::default()
        }
        .validate(0)
        .expect("valid");
        let ms: Vec<u128> = (1..=7).map(|n| s.backoff(n).as_millis()).collect();
        assert_eq!(ms, [100, 200, 400, 800, 1600, 2000, 2000]);
    }

    #[test]
    fn per_process_policies_override_and_bad_names_are_refused() {
        let mut c = SupervisorConfig::default();
        c.per_process
            .insert("estimator".into(), RestartPolicy::OnFailure);
        let s = c.validate(0).expect("valid");
        assert_eq!(s.policy(ProcessKind::Estimator), RestartPolicy::OnFailure);
        assert_eq!(s.policy(ProcessKind::Controller), RestartPolicy::Never);
        c.per_process
            .insert("contoller".into(), RestartPolicy::Never);
        let e = c.validate(0).expect_err("typo");
        assert!(
            e.to_string().contains("supervisor.per_process.contoller"),
            "{e}"
        );
        let mut c = SupervisorConfig::default();
        c.per_process
            .insert("plant".into(), RestartPolicy::OnFailure);
        assert!(
            c.validate(0)
                .expect_err("vehicle")
                .to_string()
                .contains("never restarted")
        );
        let c = SupervisorConfig {
            backoff_max_ms: -1.0,
            ..Default::default()
        };
        assert!(
            c.validate(0)
                .expect_err("negative")
                .to_string()
                .contains("backoff_max_ms")
        );
    }
}
