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
//! driver = "on_failure"     # only a resumable driver (below)
//! driver_resumable = false  # a driver at a path takes the kit's --resume (se3_node::driver::DriverArgs)
//! ```
//!
//! `policy` and `--restart N` (short for `policy = "on_failure"`,
//! `max_restarts = N`) cover `sensors`, `estimator` and `controller`. The
//! vehicle process is the clock of the run: it is restarted only when named,
//! `per_process.driver = "on_failure"`, and only a driver that can resume
//! the run (continue the dead one's ticks from its saved tick epoch):
//! `se3-mavlink` (`stack.plant = "mavlink"`) can, a driver at a path when
//! `driver_resumable = true` declares that it takes `--resume`,
//! `--epoch-file` and `--recorded-tick`. `se3-plant` and `se3-sim-driver`
//! never are (their simulated state dies with them): naming them is refused.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use se3_core::msg::ProcessKind;
use se3_node::config::PlantChoice;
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
    /// Every process but the vehicle (default `never`).
    pub policy: RestartPolicy,
    /// Policies by process: `sensors`, `estimator`, `controller`, and `driver`
    /// for a resumable driver (see the module doc).
    pub per_process: BTreeMap<String, RestartPolicy>,
    /// Restarts per process over the run (default 3).
    pub max_restarts: u32,
    /// Wait before the first restart, ms (default 100; each next one doubles).
    pub backoff_initial_ms: f64,
    /// Longest wait before a restart, ms (default 2000).
    pub backoff_max_ms: f64,
    /// The driver at `stack.plant = <path>` can resume a run: it takes the
    /// kit's `--epoch-file`, `--resume` and `--recorded-tick` (default false;
    /// `se3-mavlink` can, whatever this says).
    pub driver_resumable: bool,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        Self {
            policy: RestartPolicy::Never,
            per_process: BTreeMap::new(),
            max_restarts: 3,
            backoff_initial_ms: 100.0,
            backoff_max_ms: 2000.0,
            driver_resumable: false,
        }
    }
}

/// A bad `[supervisor]` value, named.
#[derive(Debug, thiserror::Error)]
pub enum SupervisorError {
    #[error(
        "supervisor.per_process.{0}: no such restartable process (sensors, estimator, controller, driver)"
    )]
    UnknownProcess(String),
    #[error(
        "supervisor.per_process.plant: se3-plant is never restarted: the simulated vehicle's state \
         dies with it (only a resumable driver is: stack.plant = \"mavlink\" and per_process.driver)"
    )]
    Plant,
    #[error(
        "supervisor.per_process.driver: stack.plant = \"sim\" flies no driver (its vehicle, se3-plant, is never restarted)"
    )]
    NoDriver,
    #[error(
        "supervisor.per_process.driver: se3-sim-driver is never restarted: its plant model's state dies with it"
    )]
    SimDriver,
    #[error(
        "supervisor.per_process.driver: the driver {0} is not declared resumable; set \
         supervisor.driver_resumable = true if it takes the driver kit's --epoch-file, --resume and \
         --recorded-tick (se3_node::driver::DriverArgs)"
    )]
    NotResumable(String),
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

/// Whether `plant`'s driver can resume a run (see the module doc).
fn driver_resumable(plant: &PlantChoice, declared: bool) -> Result<(), SupervisorError> {
    match plant {
        PlantChoice::Sim => Err(SupervisorError::NoDriver),
        PlantChoice::Mavlink => Ok(()),
        PlantChoice::Driver(path) if path.file_name().is_some_and(|n| n == "se3-sim-driver") => {
            Err(SupervisorError::SimDriver)
        }
        PlantChoice::Driver(_) if declared => Ok(()),
        PlantChoice::Driver(path) => Err(SupervisorError::NotResumable(path.display().to_string())),
    }
}

impl SupervisorConfig {
    /// Validates for the stack flying `plant`; `restart_flag` is `--restart N`
    /// (N > 0 turns `on_failure` on, N restarts).
    pub fn validate(
        &self,
        restart_flag: u32,
        plant: &PlantChoice,
    ) -> Result<Supervisor, SupervisorError> {
        let mut per_process = Vec::new();
        for (name, policy) in &self.per_process {
            let restarts = *policy == RestartPolicy::OnFailure;
            match kind_of(name) {
                None => return Err(SupervisorError::UnknownProcess(name.clone())),
                Some(ProcessKind::Plant) if restarts => return Err(SupervisorError::Plant),
                Some(ProcessKind::Driver) if restarts => {
                    driver_resumable(plant, self.driver_resumable)?;
                    per_process.push((ProcessKind::Driver, *policy));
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
    /// The policy is `never` (the vehicle's unless named, see the module doc).
    GiveUp,
    /// `max_restarts` reached.
    Exhausted,
}

impl Supervisor {
    pub fn policy(&self, kind: ProcessKind) -> RestartPolicy {
        let named = self.per_process.iter().find(|(k, _)| *k == kind);
        match kind {
            ProcessKind::Plant => RestartPolicy::Never,
            // Only by name: validate() allowed it for a resumable driver.
            ProcessKind::Driver => named.map_or(RestartPolicy::Never, |(_, p)| *p),
            _ => named.map_or(self.default, |(_, p)| *p),
        }
    }

    /// The driver may be restarted (it then needs its tick epoch kept: `--epoch-file`).
    pub fn restarts_driver(&self) -> bool {
        self.policy(ProcessKind::Driver) == RestartPolicy::OnFailure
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
        let s = SupervisorConfig::default()
            .validate(0, &PlantChoice::Sim)
            .expect("defaults");
        let now = Instant::now();
        assert_eq!(s.decide(ProcessKind::Controller, 0, now), Decision::GiveUp);
        let s = SupervisorConfig::default()
            .validate(2, &PlantChoice::Mavlink)
            .expect("--restart 2");
        assert_eq!(
            s.decide(ProcessKind::Controller, 0, now),
            Decision::RestartAt(now + Duration::from_millis(100))
        );
        assert_eq!(
            s.decide(ProcessKind::Controller, 2, now),
            Decision::Exhausted
        );
        // The vehicle never, whatever the flag says (a driver only by name).
        assert_eq!(s.decide(ProcessKind::Plant, 0, now), Decision::GiveUp);
        assert_eq!(s.decide(ProcessKind::Driver, 0, now), Decision::GiveUp);
        assert!(!s.restarts_driver());
    }

    fn driver_on_failure(declared: bool) -> SupervisorConfig {
        let mut c = SupervisorConfig {
            driver_resumable: declared,
            ..Default::default()
        };
        c.per_process
            .insert("driver".into(), RestartPolicy::OnFailure);
        c
    }

    #[test]
    fn a_resumable_driver_named_on_failure_is_restarted() {
        let now = Instant::now();
        let s = driver_on_failure(false)
            .validate(0, &PlantChoice::Mavlink)
            .expect("se3-mavlink resumes");
        assert!(s.restarts_driver());
        assert_eq!(
            s.decide(ProcessKind::Driver, 0, now),
            Decision::RestartAt(now + Duration::from_millis(100))
        );
        assert_eq!(s.decide(ProcessKind::Driver, 3, now), Decision::Exhausted);
        // The others keep the global policy (never).
        assert_eq!(s.decide(ProcessKind::Controller, 0, now), Decision::GiveUp);
        let path = PlantChoice::Driver("/opt/my-driver".into());
        assert!(
            driver_on_failure(true)
                .validate(0, &path)
                .expect("declared")
                .restarts_driver()
        );
    }

    #[test]
    fn restarting_a_vehicle_that_cannot_resume_is_refused_by_name() {
        let message = |c: &SupervisorConfig, plant: &PlantChoice| {
            c.validate(0, plant).expect_err("refused").to_string()
        };
        let e = message(
            &driver_on_failure(true),
            &PlantChoice::Driver("target/release/se3-sim-driver".into()),
        );
        assert!(e.contains("se3-sim-driver is never restarted"), "{e}");
        let e = message(
            &driver_on_failure(false),
            &PlantChoice::Driver("/opt/my-driver".into()),
        );
        assert!(
            e.contains("/opt/my-driver is not declared resumable")
                && e.contains("supervisor.driver_resumable = true"),
            "{e}"
        );
        let e = message(&driver_on_failure(false), &PlantChoice::Sim);
        assert!(e.contains("flies no driver"), "{e}");
        let mut c = SupervisorConfig::default();
        c.per_process
            .insert("plant".into(), RestartPolicy::OnFailure);
        let e = message(&c, &PlantChoice::Sim);
        assert!(
            e.contains("se3-plant is never restarted") && e.contains("state"),
            "{e}"
        );
        // Saying "never" is always allowed.
        let mut c = SupervisorConfig::default();
        c.per_process.insert("plant".into(), RestartPolicy::Never);
        c.per_process.insert("driver".into(), RestartPolicy::Never);
        assert!(c.validate(0, &PlantChoice::Sim).is_ok());
    }

    #[test]
    fn the_back_off_doubles_up_to_its_cap() {
        let s = SupervisorConfig {
            policy: RestartPolicy::OnFailure,
            max_restarts: 10,
            ..Default::default()
        }
        .validate(0, &PlantChoice::Sim)
        .expect("valid");
        let ms: Vec<u128> = (1..=7).map(|n| s.backoff(n).as_millis()).collect();
        assert_eq!(ms, [100, 200, 400, 800, 1600, 2000, 2000]);
    }

    #[test]
    fn per_process_policies_override_and_bad_names_are_refused() {
        let mut c = SupervisorConfig::default();
        c.per_process
            .insert("estimator".into(), RestartPolicy::OnFailure);
        let s = c.validate(0, &PlantChoice::Sim).expect("valid");
        assert_eq!(s.policy(ProcessKind::Estimator), RestartPolicy::OnFailure);
        assert_eq!(s.policy(ProcessKind::Controller), RestartPolicy::Never);
        c.per_process
            .insert("contoller".into(), RestartPolicy::Never);
        let e = c.validate(0, &PlantChoice::Sim).expect_err("typo");
        assert!(
            e.to_string().contains("supervisor.per_process.contoller"),
            "{e}"
        );
        let mut c = SupervisorConfig::default();
        c.per_process
            .insert("plant".into(), RestartPolicy::OnFailure);
        assert!(
            c.validate(0, &PlantChoice::Sim)
                .expect_err("vehicle")
                .to_string()
                .contains("never restarted")
        );
        let c = SupervisorConfig {
            backoff_max_ms: -1.0,
            ..Default::default()
        };
        assert!(
            c.validate(0, &PlantChoice::Sim)
                .expect_err("negative")
                .to_string()
                .contains("backoff_max_ms")
        );
    }
}
