//! `se3 montecarlo --stack`: the same starts flown through the real processes.
//!
//! Every start of the in-process experiment ([`super::in_process::starts`]: the same seeds, the
//! two upside-down starts) is flown by `se3-plant`, `se3-sensors`, `se3-estimator`
//! and `se3-controller` in lockstep, with the scenario's sensors, delays, actuator
//! limits and motor lag, through [`crate::run::launch`] called from worker threads:
//! several stacks at once, each with an instance name and an iceoryx2 prefix of its
//! own (`mc<pid>r<run>`, `se3mc<pid>r<run>_`), so that no stack can see another's
//! messages, and each pinned to a CPU of its own slot. A run's start is written
//! into the `[initial]` table of a scenario file of its own (the user's file plus
//! the start, the Monte Carlo duration and, unless `montecarlo.model_matched =
//! false`, the model-matched mass), which the launcher resolves as for `se3 run`.
//!
//! The outcome of a run is computed from the stack's per-tick truth, command and
//! reference by the same function as in-process ([`super::in_process::outcome_of`]), so the two
//! reports have the same fields. A run whose flight failed (a runaway beyond 100 m,
//! which `se3 run` exits 6 for) is an outcome like any other, with its failures
//! listed; a run whose stack did not start or whose process died is counted as not
//! flown, with its start and why. Each run has the command that replays it alone
//! (`--start`), through the stack or in-process.
//!
//! The sensor noise of random start `seed:N` is seeded with `N` (the upside-down
//! starts with 0), so a replay is the same flight bit for bit.
//!
//! Convergence: with ideal sensing (`sensors.ideal`, pass-through estimator) the
//! stack is the in-process loop (to rounding: the equivalence test) and a run has
//! converged below `montecarlo.converged_epsilon` as in-process. With real sensors
//! (config/stack.toml's, the default ones of config/tuned.toml) the noise and the
//! delayed fixes keep the true `ε` of a recovered flight at 0.02–0.05, so a stack run
//! has converged below `montecarlo.stack_converged_epsilon` (0.1); the report names
//! the threshold it used (`converged_epsilon`).
//!
//! Measured on the 2-vCPU VM (AMD EPYC, shared; README, "Through the real
//! processes"): `--config config/tuned.toml --runs 100`, 102 starts of 80 s, all
//! recovered through the stack (final `ε` 0.016–0.072), worst excursion 24.4 m
//! against 19.4 m in-process (1.52× and 1.25× the largest structural bound).
//! A lockstep stack flies at 15–25× real time there: 0.21 runs/s with one stack,
//! 0.32–0.33 with two (1.5–1.6×: the flights are as fast, but the start and stop
//! around each grow from 0.5 s to 1.5 s with two stacks, some stacks taking 4 s to
//! connect), against ≈ 5 runs/s in-process.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result};
use se3_controller::flatness::ReferenceSample;
use se3_core::RigidBodyState;
use se3_core::msg::{command_flags, truth_flags};
use se3_node::config::PlantChoice;
use serde::Serialize;

use super::in_process::{
    self, Report, RunOutcome, Start, StructuralLimits, initial_state, outcome_of, run_scenario,
    structural_limits, work_pool,
};
use crate::cli::{ControllerChoice, ScenarioArgs};
use crate::metrics::{SummaryBuilder, TickRecord};
use crate::run::recorder::ExtraRecord;
use crate::run::{self, RunArgs, resolve};
use crate::scenario::Scenario;
use crate::sim::Loop;

/// Most stacks flown at once (each is four processes).
pub const MAX_PARALLEL: usize = 64;

/// Refuses a number of parallel stacks that is zero or above [`MAX_PARALLEL`].
pub fn check_parallel(n: usize) -> Result<(), String> {
    if (1..=MAX_PARALLEL).contains(&n) {
        Ok(())
    } else {
        Err(format!(
            "--threads/--parallel must be in 1..={MAX_PARALLEL} with --stack (stacks flown at once, four processes each), got {n}"
        ))
    }
}

/// How a start fared through the stack.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    /// The stack flew it (to its end, or until its flight failed: see `failures`).
    Flown,
    /// The stack did not start, or one of its processes died: no outcome.
    Failed,
    /// Stopped by a signal while it flew: no outcome.
    Interrupted,
    /// Not started: the experiment was stopped first.
    NotFlown,
}

/// One start through the stack.
#[derive(Clone, Debug, Serialize)]
pub struct StackRun {
    pub start: Start,
    pub status: RunStatus,
    /// Paste it to fly this start alone through the stack (from the same directory).
    pub replay: String,
    /// The same start alone, in-process.
    pub replay_in_process: String,
    /// `se3 run`'s exit code for this flight (`null`: the launcher refused to start).
    pub exit_code: Option<i32>,
    /// Why the flight failed or did not fly (`se3 run`'s `failures`, or its error).
    pub failures: Vec<String>,
    /// Ticks recorded, and the ticks of the run's duration (both counting tick 0).
    pub ticks_recorded: usize,
    pub expected_ticks: u64,
    /// Largest difference between the first recorded truth state and this start
    /// (position, body velocity, body rate, attitude matrix entries).
    pub start_state_error: Option<f64>,
    pub instance: String,
    pub wall_time_s: f64,
    pub realtime_factor: f64,
    pub lost_messages: u64,
    pub rejected_messages: u64,
    pub estimator_position_rms_m: f64,
}

/// The stack's report (`--json`: under `stack`, beside `in_process`).
#[derive(Clone, Debug, Serialize)]
pub struct StackReport {
    /// The same figures as in-process, over the runs that flew (`runs` counts them).
    #[serde(flatten)]
    pub report: Report,
    /// Stacks flown at once.
    pub parallel: usize,
    /// Starts asked for.
    pub starts: usize,
    pub flown: usize,
    /// Starts whose stack did not start or lost a process.
    pub failed: usize,
    /// Starts interrupted or never started because of a stop signal.
    pub not_flown: usize,
    pub interrupted: bool,
    /// Flown runs with a line in `failures` (e.g. a position error above 100 m).
    pub runs_with_flight_failures: usize,
    /// Runs that flew per wall second.
    pub runs_per_s: f64,
    pub stack_runs: Vec<StackRun>,
}

/// What a stack Monte Carlo flies: the scenario file's table and its loaded form
/// (overrides applied, `montecarlo.duration_s` set), and the arguments it was given.
pub struct Experiment<'a> {
    /// The scenario as loaded ([`crate::cli::ScenarioArgs::apply`] applied).
    pub scenario: &'a Scenario,
    /// The file's own table, before any override.
    pub base: &'a toml::Table,
    /// Where it came from (for errors).
    pub origin: &'a str,
    /// The command line's scenario options (passed on to the launcher, and replayed).
    pub args: &'a ScenarioArgs,
    /// Directory of the stack's binaries (default: next to this executable).
    pub bin_dir: Option<PathBuf>,
    /// Stacks flown at once.
    pub parallel: usize,
}

/// Quotes `s` for a POSIX shell if it needs it.
pub fn shell_quote(s: &str) -> String {
    let plain = !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"_-./:=@%+,".contains(&b));
    if plain {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

/// The command that flies `start` alone with the same scenario options: through
/// the stack (`stack`) or in-process.
pub fn replay_command(args: &ScenarioArgs, start: Start, stack: bool) -> String {
    let mut cmd = vec!["se3".to_string(), "montecarlo".to_string()];
    if stack {
        cmd.push("--stack".into());
    }
    if let Some(c) = &args.config {
        cmd.push("--config".into());
        cmd.push(shell_quote(&c.display().to_string()));
    }
    if let Some(d) = args.duration {
        cmd.push("--duration".into());
        cmd.push(d.to_string());
    }
    if let Some(c) = args.controller {
        cmd.push("--controller".into());
        cmd.push(
            match c {
                ControllerChoice::Lefeber => "lefeber",
                ControllerChoice::Lee => "lee",
            }
            .into(),
        );
    }
    if args.no_integral {
        cmd.push("--no-integral".into());
    }
    cmd.push("--start".into());
    cmd.push(start.to_string());
    cmd.join(" ")
}

/// The seed of the sensor noise of a start's flight.
pub fn noise_seed(start: Start) -> u64 {
    match start {
        Start::Random { seed } => seed,
        Start::UpsideDownAboutX | Start::UpsideDownAboutY => 0,
    }
}

fn table_mut<'t>(t: &'t mut toml::Table, name: &str) -> Result<&'t mut toml::Table> {
    t.entry(name.to_string())
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        .as_table_mut()
        .with_context(|| format!("[{name}] must be a table"))
}

fn floats(v: &[f64]) -> toml::Value {
    toml::Value::Array(v.iter().map(|x| toml::Value::Float(*x)).collect())
}

/// The scenario file of one run: `base` with the start `x0` in `[initial]`, the
/// Monte Carlo duration in `[sim]`, the model-matched mass unless
/// `montecarlo.model_matched = false`, and `cpu` as `stack.pinned_cpu` unless the
/// file pins the stack itself.
pub fn run_table(
    base: &toml::Table,
    scenario: &Scenario,
    x0: &RigidBodyState,
    cpu: Option<usize>,
) -> Result<toml::Table> {
    let mut t = base.clone();
    let initial = table_mut(&mut t, "initial")?;
    initial.clear();
    initial.insert("position_m".into(), floats(x0.rho.as_slice()));
    initial.insert("velocity_body_m_s".into(), floats(x0.nu.as_slice()));
    initial.insert("angular_velocity_rad_s".into(), floats(x0.omega.as_slice()));
    let rows = (0..3)
        .map(|i| floats(&[x0.r[(i, 0)], x0.r[(i, 1)], x0.r[(i, 2)]]))
        .collect();
    initial.insert("attitude_rows".into(), toml::Value::Array(rows));
    table_mut(&mut t, "sim")?.insert(
        "duration_s".into(),
        toml::Value::Float(scenario.montecarlo.duration_s),
    );
    if scenario.montecarlo.model_matched {
        table_mut(&mut t, "vehicle")?.insert(
            "mass_kg".into(),
            toml::Value::Float(scenario.controller.mass_kg),
        );
    }
    let stack = table_mut(&mut t, "stack")?;
    if let Some(cpu) = cpu
        && !stack.contains_key("pinned_cpu")
    {
        stack.insert("pinned_cpu".into(), toml::Value::Integer(cpu as i64));
    }
    Ok(t)
}

/// Largest difference between two states (position, body velocity, body rate and
/// attitude matrix entries).
pub fn state_difference(a: &RigidBodyState, b: &RigidBodyState) -> f64 {
    [
        (a.rho - b.rho).amax(),
        (a.nu - b.nu).amax(),
        (a.omega - b.omega).amax(),
        (a.r - b.r).amax(),
    ]
    .into_iter()
    .fold(0.0, f64::max)
}

/// A stack run's outcome from its rows (truth, command and reference per tick, and
/// the stack's flags), as [`super::in_process::outcome_of`] computes it in-process. A run whose
/// rows stop before the end of its duration has not converged.
#[allow(clippy::too_many_arguments)]
pub fn outcome_from_rows(
    scenario: &Scenario,
    start: Start,
    x0: &RigidBodyState,
    r0: &ReferenceSample,
    records: &[TickRecord],
    extra: &[ExtraRecord],
    limits: &StructuralLimits,
    dt: f64,
) -> RunOutcome {
    let mc = &scenario.montecarlo;
    let mut summary = SummaryBuilder::with_settle_epsilon(mc.duration_s, mc.converged_epsilon);
    for (r, e) in records.iter().zip(extra) {
        summary.push(
            r,
            e.command_flags & command_flags::THRUST_FLOOR_HIT != 0,
            e.step_flags & truth_flags::SATURATED != 0,
        );
    }
    let summary = summary.finish(0.0);
    let mut outcome = outcome_of(scenario, start, x0, r0, records, &summary, limits);
    let complete = records
        .last()
        .is_some_and(|r| r.t >= mc.duration_s - 0.5 * dt);
    outcome.converged &= complete;
    outcome
}

/// The `ε` below which a stack run has converged: `montecarlo.converged_epsilon`
/// with ideal sensing (the stack is then the in-process loop), else
/// `montecarlo.stack_converged_epsilon` (noise and delays keep `ε` above the former).
pub fn stack_converged_epsilon(scenario: &Scenario) -> f64 {
    let ideal = scenario.sensors.ideal
        && scenario.estimator.kind == se3_estimator::config::EstimatorKind::Passthrough;
    if ideal {
        scenario.montecarlo.converged_epsilon
    } else {
        scenario.montecarlo.stack_converged_epsilon
    }
}

/// Everything the workers share.
struct Shared<'a> {
    exp: &'a Experiment<'a>,
    /// The scenario with the stack's convergence threshold.
    judged: &'a Scenario,
    /// The scenario a run flies ([`super::in_process::run_scenario`]).
    limits: StructuralLimits,
    r0: ReferenceSample,
    dt: f64,
    expected_ticks: u64,
    cpus: Vec<usize>,
}

/// The CPU the stack of parallel slot `slot` is pinned to: from the last CPU
/// down, as `se3 run` pins its stack to the last one, so that with fewer slots
/// than CPUs the first CPUs stay for this process (its recorders and the
/// in-process runs) and the interrupts the kernel sends there.
fn slot_cpu(cpus: &[usize], slot: usize) -> Option<usize> {
    let n = cpus.len();
    (n > 0).then(|| cpus[n - 1 - slot % n])
}

/// A start through the stack, and its outcome if it flew.
type Flight = (StackRun, Option<RunOutcome>);

/// Per-run scenario file, removed when dropped.
struct TempFile(PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

impl Shared<'_> {
    fn fly(&self, index: usize, slot: usize, start: Start, shutdown: &AtomicBool) -> Flight {
        let exp = self.exp;
        let pid = std::process::id() % 1_000_000;
        let instance = format!("mc{pid}r{index}");
        let x0 = initial_state(exp.scenario, start, self.r0.rho_r[0]);
        let mut run = StackRun {
            start,
            status: RunStatus::Failed,
            replay: replay_command(exp.args, start, true),
            replay_in_process: replay_command(exp.args, start, false),
            exit_code: None,
            failures: Vec::new(),
            ticks_recorded: 0,
            expected_ticks: self.expected_ticks,
            start_state_error: None,
            instance: instance.clone(),
            wall_time_s: 0.0,
            realtime_factor: f64::NAN,
            lost_messages: 0,
            rejected_messages: 0,
            estimator_position_rms_m: f64::NAN,
        };
        let began = Instant::now();
        let cpu = slot_cpu(&self.cpus, slot);
        let launched = run_table(exp.base, exp.scenario, &x0, cpu).and_then(|table| {
            let file =
                TempFile(std::env::temp_dir().join(format!("se3-montecarlo-{pid}-{index}.toml")));
            let text = toml::to_string(&table).context("cannot serialise a run's scenario")?;
            std::fs::write(&file.0, text)
                .with_context(|| format!("cannot write {}", file.0.display()))?;
            let args = RunArgs {
                scenario: ScenarioArgs {
                    config: Some(file.0.clone()),
                    duration: None,
                    ..exp.args.clone()
                },
                lockstep: true,
                realtime: false,
                seed: Some(noise_seed(start)),
                csv: None,
                json: false,
                instance: Some(instance.clone()),
                iceoryx_prefix: Some(format!("se3mc{pid}r{index}_")),
                busy_poll: false,
                restart: 0,
                plant: None,
                mission: None,
                bridge: None,
                bin_dir: exp.bin_dir.clone(),
                record: Default::default(),
                quiet: true,
            };
            run::launch(&args, shutdown)
        });
        run.wall_time_s = began.elapsed().as_secs_f64();
        let o = match launched {
            Ok(o) => o,
            Err(e) => {
                run.failures.push(format!("{e:#}"));
                return (run, None);
            }
        };
        let s = &o.summary;
        run.exit_code = Some(o.exit_code);
        run.failures = s.failures.clone();
        run.ticks_recorded = o.records.len();
        run.start_state_error = o.records.first().map(|r| state_difference(&r.state, &x0));
        run.realtime_factor = s.realtime_factor;
        run.lost_messages = s.lost_messages;
        run.rejected_messages = s.rejected_messages;
        run.estimator_position_rms_m = s.estimator_position_rms_m;
        // A flight that failed (exit 6: a runaway, a silent vehicle) is an outcome;
        // a stack that did not connect or lost a process (4, 5) is not.
        run.status = match o.exit_code {
            run::EXIT_INTERRUPTED => RunStatus::Interrupted,
            _ if o.records.is_empty() => RunStatus::Failed,
            0 | run::EXIT_FLIGHT_FAILED => RunStatus::Flown,
            _ => RunStatus::Failed,
        };
        let outcome = (run.status == RunStatus::Flown).then(|| {
            outcome_from_rows(
                self.judged,
                start,
                &x0,
                &self.r0,
                &o.records,
                &o.extra,
                &self.limits,
                self.dt,
            )
        });
        (run, outcome)
    }
}

/// Flies `starts` through the stack, `exp.parallel` at once, calling
/// `progress(done, total)` after each; `shutdown` (a stop signal) stops it: the
/// flights under way end, no other starts, and the report covers what flew.
pub fn run(
    exp: &Experiment<'_>,
    starts: &[Start],
    seed: u64,
    shutdown: &AtomicBool,
    progress: impl Fn(usize, usize) + Sync,
) -> Result<StackReport> {
    check_parallel(exp.parallel).map_err(anyhow::Error::msg)?;
    let began = Instant::now();
    // The outcomes are judged with the stack's threshold.
    let mut judged = exp.scenario.clone();
    judged.montecarlo.converged_epsilon = stack_converged_epsilon(exp.scenario);
    let scenario = &judged;
    let sc = run_scenario(scenario);
    let lp = Loop::new(&sc)?;
    let limits = structural_limits(&lp, sc.vehicle.mass_kg)?;
    let r0 = lp.reference(0.0)?;
    // Refuse what every run would fail on before starting any: the first run's
    // file, resolved as the launcher will.
    if let Some(&first) = starts.first() {
        let x0 = initial_state(scenario, first, r0.rho_r[0]);
        let table = run_table(exp.base, scenario, &x0, None)?;
        let text = toml::to_string(&table).context("cannot serialise a run's scenario")?;
        let resolved = resolve::resolve_text(
            &text,
            exp.origin,
            &ScenarioArgs {
                duration: None,
                ..exp.args.clone()
            },
            &resolve::Overrides::default(),
        )?;
        anyhow::ensure!(
            resolved.stack.plant == PlantChoice::Sim,
            "se3 montecarlo --stack flies the simulator (stack.plant = \"sim\"): the start is the plant's \
             initial state; {} has stack.plant = {:?}",
            exp.origin,
            resolved.stack.plant
        );
        let bin_dir = match &exp.bin_dir {
            Some(d) => d.clone(),
            None => run::children::own_bin_dir()?,
        };
        run::children::check_binaries_for(&bin_dir, &PlantChoice::Sim, &run::children::STACK)?;
    }
    let shared = Shared {
        exp,
        judged: scenario,
        limits,
        r0,
        dt: lp.dt,
        expected_ticks: lp.ticks + 1,
        cpus: se3_node::os::allowed_cpus(),
    };
    let total = starts.len();
    let results = work_pool(
        total,
        exp.parallel,
        shutdown,
        |slot, i| shared.fly(i, slot, starts[i], shutdown),
        progress,
    );
    let mut stack_runs = Vec::with_capacity(total);
    let mut outcomes = Vec::new();
    for (i, r) in results.into_iter().enumerate() {
        match r {
            Some((run, outcome)) => {
                stack_runs.push(run);
                outcomes.extend(outcome);
            }
            None => stack_runs.push(StackRun {
                start: starts[i],
                status: RunStatus::NotFlown,
                replay: replay_command(exp.args, starts[i], true),
                replay_in_process: replay_command(exp.args, starts[i], false),
                exit_code: None,
                failures: Vec::new(),
                ticks_recorded: 0,
                expected_ticks: shared.expected_ticks,
                start_state_error: None,
                instance: String::new(),
                wall_time_s: 0.0,
                realtime_factor: f64::NAN,
                lost_messages: 0,
                rejected_messages: 0,
                estimator_position_rms_m: f64::NAN,
            }),
        }
    }
    let wall = began.elapsed().as_secs_f64();
    let count = |s: RunStatus| stack_runs.iter().filter(|r| r.status == s).count();
    let flown = count(RunStatus::Flown);
    Ok(StackReport {
        parallel: exp.parallel.min(total.max(1)),
        starts: total,
        flown,
        failed: count(RunStatus::Failed),
        not_flown: count(RunStatus::Interrupted) + count(RunStatus::NotFlown),
        interrupted: shutdown.load(Ordering::Relaxed),
        runs_with_flight_failures: stack_runs
            .iter()
            .filter(|r| r.status == RunStatus::Flown && !r.failures.is_empty())
            .count(),
        runs_per_s: flown as f64 / wall.max(1e-9),
        report: in_process::report(scenario, seed, outcomes, wall),
        stack_runs,
    })
}

/// A report's value for the human table.
fn cell(v: Option<&serde_json::Value>) -> String {
    match v {
        None | Some(serde_json::Value::Null) => "-".into(),
        Some(serde_json::Value::Number(n)) => match n.as_f64() {
            Some(x) if n.is_f64() => format!("{x:.6}"),
            _ => n.to_string(),
        },
        Some(serde_json::Value::Array(a)) => format!("{} listed", a.len()),
        Some(other) => other.to_string(),
    }
}

fn short(o: Option<&RunOutcome>) -> String {
    o.map_or("-".into(), |o| {
        format!(
            "{:<3} ε {:<9.3e} exc {:>7.2} m",
            if o.converged { "yes" } else { "no" },
            o.final_epsilon,
            o.max_position_excursion_m
        )
    })
}

/// The human output: the two reports side by side, then one line per start.
pub fn print_comparison(
    out: &mut impl Write,
    in_process: &Report,
    stack: &StackReport,
) -> Result<()> {
    let a = serde_json::to_value(in_process)?;
    let b = serde_json::to_value(stack)?;
    writeln!(
        out,
        "se3 montecarlo --stack: {} controller, {} starts, {} stacks at once",
        in_process.controller, stack.starts, stack.parallel
    )?;
    writeln!(out, "  {:<34} {:>18} {:>18}", "", "in-process", "stack")?;
    for key in [
        "runs",
        "converged_epsilon",
        "fraction_converged",
        "worst_convergence_time_s",
        "worst_attitude_below_90deg_s",
        "min_thrust_n",
        "max_position_excursion_m",
        "max_excursion_bound_m",
        "excursion_over_bound",
        "worst_run_excursion_over_bound",
        "runs_with_thrust_at_floor",
        "runs_with_rotor_limits",
        "rotor_limited_tick_fraction",
        "non_converged",
        "wall_time_s",
    ] {
        writeln!(
            out,
            "  {key:<34} {:>18} {:>18}",
            cell(a.get(key)),
            cell(b.get(key))
        )?;
    }
    for key in [
        "flown",
        "failed",
        "not_flown",
        "runs_with_flight_failures",
        "runs_per_s",
    ] {
        writeln!(out, "  {key:<34} {:>18} {:>18}", "", cell(b.get(key)))?;
    }
    writeln!(out, "runs (converged, final ε, largest excursion; replay)")?;
    for r in &stack.stack_runs {
        let find = |outcomes: &[RunOutcome]| outcomes.iter().find(|o| o.start == r.start).cloned();
        let status = match r.status {
            RunStatus::Flown => String::new(),
            RunStatus::Failed => "  NOT FLOWN (failed)".into(),
            RunStatus::Interrupted => "  interrupted".into(),
            RunStatus::NotFlown => "  not started".into(),
        };
        writeln!(
            out,
            "  {:<16} in-process {}  stack {}{status}",
            r.start.to_string(),
            short(find(&in_process.outcomes).as_ref()),
            short(find(&stack.report.outcomes).as_ref()),
        )?;
        for f in &r.failures {
            writeln!(out, "      {f}")?;
        }
        writeln!(out, "      {}", r.replay)?;
    }
    Ok(())
}

/// The scenario text `se3 montecarlo --stack` flies: the file, or `se3 run`'s
/// default (config/stack.toml), and where it came from.
pub fn scenario_text(config: Option<&Path>) -> Result<(String, String)> {
    Ok(match config {
        Some(path) => (
            crate::scenario::read_config_text(path)?,
            path.display().to_string(),
        ),
        None => (
            resolve::DEFAULT_STACK_CONFIG.to_string(),
            "(built-in default: config/stack.toml)".to_string(),
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Vector3};

    #[test]
    fn parallel_slots_take_the_cpus_from_the_last_one_down() {
        assert_eq!(slot_cpu(&[0, 1], 0), Some(1));
        assert_eq!(slot_cpu(&[0, 1], 1), Some(0));
        assert_eq!(slot_cpu(&[0, 1], 2), Some(1));
        assert_eq!(slot_cpu(&[3, 5, 7], 1), Some(5));
        assert_eq!(slot_cpu(&[], 0), None);
    }

    fn args(config: Option<&str>) -> ScenarioArgs {
        ScenarioArgs {
            config: config.map(PathBuf::from),
            duration: None,
            no_integral: false,
            controller: None,
        }
    }

    #[test]
    fn a_start_prints_as_the_value_that_selects_it() {
        for s in [
            Start::Random { seed: 17 },
            Start::UpsideDownAboutX,
            Start::UpsideDownAboutY,
        ] {
            let back: Start = s.to_string().parse().expect("parses");
            assert_eq!(back, s);
        }
        assert_eq!(Start::Random { seed: 3 }.to_string(), "seed:3");
        for bad in ["", "seed:", "seed:-1", "seed:x", "upside-down", "17"] {
            let e = bad.parse::<Start>().expect_err(bad);
            assert!(e.contains("seed:N"), "{e}");
        }
    }

    #[test]
    fn the_replay_command_flies_that_start_alone_with_the_same_options() {
        let mut a = args(Some("config/tuned.toml"));
        assert_eq!(
            replay_command(&a, Start::Random { seed: 42 }, true),
            "se3 montecarlo --stack --config config/tuned.toml --start seed:42"
        );
        a.duration = Some(20.0);
        a.controller = Some(ControllerChoice::Lee);
        a.no_integral = true;
        a.config = Some(PathBuf::from("my runs/it's.toml"));
        assert_eq!(
            replay_command(&a, Start::UpsideDownAboutY, false),
            r"se3 montecarlo --config 'my runs/it'\''s.toml' --duration 20 --controller lee --no-integral --start upside-down-y"
        );
        assert_eq!(
            replay_command(&args(None), Start::UpsideDownAboutX, true),
            "se3 montecarlo --stack --start upside-down-x"
        );
    }

    #[test]
    fn the_number_of_parallel_stacks_is_checked() {
        assert!(check_parallel(1).is_ok());
        assert!(check_parallel(MAX_PARALLEL).is_ok());
        for n in [0, MAX_PARALLEL + 1] {
            let e = check_parallel(n).expect_err("refused");
            assert!(e.contains("--parallel"), "{e}");
        }
    }

    #[test]
    fn a_runs_file_holds_its_start_and_resolves_to_it() {
        let text = resolve::DEFAULT_STACK_CONFIG;
        let base: toml::Table = toml::from_str(text).expect("stack.toml");
        let scenario = Scenario::from_toml(text, "stack.toml").expect("valid");
        let x0 = super::super::in_process::initial_state(
            &scenario,
            Start::Random { seed: 5 },
            Vector3::new(0.0, 0.0, 0.0),
        );
        let table = run_table(&base, &scenario, &x0, Some(1)).expect("table");
        let text = toml::to_string(&table).expect("toml");
        let resolved =
            resolve::resolve_text(&text, "run", &args(None), &Default::default()).expect("valid");
        let s = &resolved.scenario;
        let back = s.initial.state().expect("a state");
        assert!(state_difference(&back, &x0) < 1e-12, "{back:?} vs {x0:?}");
        assert_eq!(s.sim.duration_s, scenario.montecarlo.duration_s);
        assert_eq!(s.vehicle.mass_kg, scenario.controller.mass_kg);
        assert_eq!(resolved.stack.pinned_cpu, Some(1));
        // The sensors are the file's, not the in-process loop's ideal feedback.
        assert!(!s.sensors.ideal);
        // A file that pins the stack keeps its CPU.
        let pinned: toml::Table = toml::from_str("[stack]\npinned_cpu = 0\n").expect("toml");
        let t = run_table(&pinned, &scenario, &x0, Some(1)).expect("table");
        assert_eq!(t["stack"]["pinned_cpu"].as_integer(), Some(0));
        // Without model matching the vehicle's mass stays.
        let mut other = scenario.clone();
        other.montecarlo.model_matched = false;
        let t = run_table(&base, &other, &x0, None).expect("table");
        assert!(t.get("vehicle").and_then(|v| v.get("mass_kg")).is_none());
    }

    fn record(t: f64, eps: f64, rho: Vector3<f64>, f: f64) -> TickRecord {
        TickRecord {
            t,
            state: RigidBodyState {
                rho,
                r: Matrix3::identity(),
                nu: Vector3::zeros(),
                omega: Vector3::zeros(),
            },
            rho_r: Vector3::zeros(),
            command: se3_core::Wrench {
                f,
                tau: Vector3::zeros(),
            },
            achieved: se3_core::Wrench {
                f,
                tau: Vector3::zeros(),
            },
            eps,
            att_err_rad: 0.0,
            att_ref_err_rad: if t < 0.5 { 3.0 } else { 0.1 },
        }
    }

    fn extra(floor: bool, saturated: bool) -> ExtraRecord {
        ExtraRecord {
            estimate: None,
            estimate_error_m: f64::NAN,
            step_flags: if saturated { truth_flags::SATURATED } else { 0 },
            command_flags: if floor {
                command_flags::THRUST_FLOOR_HIT
            } else {
                0
            },
        }
    }

    #[test]
    fn the_outcome_of_a_stack_run_comes_from_its_rows() {
        let mut scenario = Scenario::from_toml("", "paper").expect("paper");
        scenario.montecarlo.duration_s = 1.0;
        scenario.montecarlo.converged_epsilon = 0.1;
        let sc = super::super::in_process::run_scenario(&scenario);
        let lp = Loop::new(&sc).expect("loop");
        let limits =
            super::super::in_process::structural_limits(&lp, sc.vehicle.mass_kg).expect("limits");
        let r0 = lp.reference(0.0).expect("r0");
        let x0 = RigidBodyState::at_rest();
        let dt = 0.25;
        // ε falls below 0.1 at 0.5 s and stays; the largest excursion is 7 m at 0.25 s.
        let rows = [
            record(0.0, 2.0, Vector3::new(1.0, 0.0, 0.0), 4.0),
            record(0.25, 1.0, Vector3::new(0.0, 7.0, 0.0), 2.0),
            record(0.5, 0.05, Vector3::new(0.0, 0.0, 0.5), 5.0),
            record(0.75, 0.2, Vector3::zeros(), 4.5),
            record(1.0, 0.01, Vector3::zeros(), 4.4),
        ];
        let flags = [
            extra(false, true),
            extra(true, true),
            extra(false, false),
            extra(false, false),
            extra(false, false),
        ];
        let o = outcome_from_rows(
            &scenario,
            Start::UpsideDownAboutX,
            &x0,
            &r0,
            &rows,
            &flags,
            &limits,
            dt,
        );
        assert!(o.converged);
        assert_eq!(o.final_epsilon, 0.01);
        assert_eq!(o.convergence_time_s, Some(1.0));
        assert_eq!(o.attitude_below_90deg_s, Some(0.5));
        assert_eq!(o.min_thrust_n, 2.0);
        assert_eq!(o.max_position_excursion_m, 7.0);
        assert_eq!(o.thrust_floor_ticks, 1);
        assert_eq!(o.saturated_ticks, 2);
        // Rows that stop before the end: not converged, whatever the last ε.
        let o = outcome_from_rows(
            &scenario,
            Start::UpsideDownAboutX,
            &x0,
            &r0,
            &rows[..3],
            &flags[..3],
            &limits,
            dt,
        );
        assert!(!o.converged);
        assert_eq!(o.final_epsilon, 0.05);
    }

    #[test]
    fn real_sensing_is_judged_with_the_stack_threshold_and_ideal_sensing_as_in_process() {
        let stack =
            Scenario::from_toml(resolve::DEFAULT_STACK_CONFIG, "stack.toml").expect("valid");
        assert_eq!(stack_converged_epsilon(&stack), 0.1);
        let ideal = Scenario::from_toml(
            "[sensors]\nideal = true\n[estimator]\nkind = \"passthrough\"\n[montecarlo]\nconverged_epsilon = 0.002\n",
            "ideal",
        )
        .expect("valid");
        assert_eq!(stack_converged_epsilon(&ideal), 0.002);
    }

    #[test]
    fn shell_quoting_leaves_plain_words_alone() {
        assert_eq!(shell_quote("config/tuned.toml"), "config/tuned.toml");
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote(""), "''");
        assert_eq!(shell_quote("$HOME"), "'$HOME'");
    }
}
