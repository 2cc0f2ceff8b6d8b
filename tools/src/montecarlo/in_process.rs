//! The in-process experiment: random starts, one run through the in-process loop
//! ([`crate::sim::Loop`]), its outcome and the report; the stack variant
//! ([`super::stack`]) flies the same starts through the processes.

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use nalgebra::{Matrix3, UnitQuaternion, Vector3, Vector4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use se3_controller::recovery::{
    self, AttitudeHistoryBound, RecoveryLimits, RecoveryStart, TiltIntegrals,
};
use se3_core::{RigidBodyState, so3};
use serde::Serialize;

use crate::scenario::Scenario;
use crate::sim::{Loop, SimError};

/// Most random starts one `se3 montecarlo` flies: the report keeps every
/// outcome in memory (about 300 bytes a run with its bookkeeping, so 30 MB
/// here; 10^5 runs of 80 s take hours on two cores).
pub const MAX_RUNS: usize = 100_000;

/// Refuses a run count that is zero or above [`MAX_RUNS`], naming the flag.
pub fn check_runs(runs: usize) -> Result<(), String> {
    if (1..=MAX_RUNS).contains(&runs) {
        Ok(())
    } else {
        Err(format!(
            "--runs must be in 1..={MAX_RUNS} (every outcome is kept in memory), got {runs}"
        ))
    }
}

/// Where a run starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Start {
    /// Random initial conditions from this seed.
    Random { seed: u64 },
    /// The paper's initial state with `R = diag(1,−1,−1)`.
    UpsideDownAboutX,
    /// The paper's initial state with `R = diag(−1,1,−1)`.
    UpsideDownAboutY,
}

impl std::fmt::Display for Start {
    /// The value of `--start` that flies this start alone.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Start::Random { seed } => write!(f, "seed:{seed}"),
            Start::UpsideDownAboutX => f.write_str("upside-down-x"),
            Start::UpsideDownAboutY => f.write_str("upside-down-y"),
        }
    }
}

impl std::str::FromStr for Start {
    type Err = String;

    /// `seed:N` (random start `N`), `upside-down-x` or `upside-down-y`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "upside-down-x" => Ok(Start::UpsideDownAboutX),
            "upside-down-y" => Ok(Start::UpsideDownAboutY),
            _ => match s.strip_prefix("seed:").map(str::parse::<u64>) {
                Some(Ok(seed)) => Ok(Start::Random { seed }),
                _ => Err(format!(
                    "a start is seed:N (the random start of seed N), upside-down-x or upside-down-y, got {s:?}"
                )),
            },
        }
    }
}

/// The starts of `runs` random runs from `seed` (run `i` uses `seed + i`), then the
/// two upside-down ones unless `montecarlo.upside_down_starts = false`.
pub fn starts(scenario: &Scenario, runs: usize, seed: u64) -> Vec<Start> {
    let mut starts: Vec<Start> = (0..runs)
        .map(|i| Start::Random {
            seed: seed.wrapping_add(i as u64),
        })
        .collect();
    if scenario.montecarlo.upside_down_starts {
        starts.extend([Start::UpsideDownAboutX, Start::UpsideDownAboutY]);
    }
    starts
}

/// One run's outcome.
#[derive(Clone, Debug, Serialize)]
pub struct RunOutcome {
    pub start: Start,
    pub converged: bool,
    pub final_epsilon: f64,
    /// Time after which ε stayed below the convergence threshold.
    pub convergence_time_s: Option<f64>,
    /// First time the attitude error `|log R_rᵀR|` fell below 90°.
    pub attitude_below_90deg_s: Option<f64>,
    pub min_thrust_n: f64,
    pub max_position_excursion_m: f64,
    pub initial_attitude_error_deg: f64,
    /// Control ticks at which the law's thrust hit its floor (`f ≤ 0` clipped).
    pub thrust_floor_ticks: u64,
    /// Control ticks at which the actuator limited a rotor (limits enabled only).
    pub saturated_ticks: u64,
    /// The least excursion any gains of the law's structure allow from this start along
    /// this run's attitude history (docs/controller-math.md (R7), structural limits), m.
    pub excursion_bound_m: f64,
    /// The two-phase closed form (R6) of the same (weaker: full braking from `t_r` on), m.
    pub two_phase_bound_m: f64,
    /// How long the thrust axis stayed at or below the horizontal from the start, s (`t_r`).
    pub thrust_axis_down_s: f64,
}

/// The report (`--json`).
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub controller: String,
    pub runs: usize,
    pub seed: u64,
    pub duration_s: f64,
    pub converged_epsilon: f64,
    pub fraction_converged: f64,
    pub worst_convergence_time_s: Option<f64>,
    pub worst_attitude_below_90deg_s: Option<f64>,
    pub min_thrust_n: f64,
    pub max_position_excursion_m: f64,
    /// The largest structural excursion bound over the runs (R7), m.
    pub max_excursion_bound_m: f64,
    /// `max_position_excursion_m / max_excursion_bound_m`.
    pub excursion_over_bound: f64,
    /// The largest ratio of a run's excursion to its own bound, and that run's start.
    pub worst_run_excursion_over_bound: f64,
    pub worst_run_excursion_over_bound_start: Option<Start>,
    /// Runs in which the law's thrust hit its floor at least once.
    pub runs_with_thrust_at_floor: usize,
    /// Runs in which the actuator limited a rotor at least once, and the fraction of
    /// all control ticks at which it did.
    pub runs_with_rotor_limits: usize,
    pub rotor_limited_tick_fraction: f64,
    /// The starts that did not converge (random ones with their seed).
    pub non_converged: Vec<Start>,
    /// Seeds of the random runs that did not converge (replay: `--seed <seed> --runs 1`).
    pub non_converged_seeds: Vec<u64>,
    pub wall_time_s: f64,
    pub outcomes: Vec<RunOutcome>,
}

/// The initial state of a run; `rho_r0` is the reference's start.
pub fn initial_state(scenario: &Scenario, start: Start, rho_r0: Vector3<f64>) -> RigidBodyState {
    let flipped = |d: [f64; 3]| {
        // The paper's initial position and velocities; only the attitude is turned over.
        let paper = scenario
            .initial
            .state()
            .unwrap_or_else(|_| RigidBodyState::at_rest());
        RigidBodyState {
            r: Matrix3::from_diagonal(&Vector3::from(d)),
            ..paper
        }
    };
    let seed = match start {
        Start::Random { seed } => seed,
        Start::UpsideDownAboutX => return flipped([1.0, -1.0, -1.0]),
        Start::UpsideDownAboutY => return flipped([-1.0, 1.0, -1.0]),
    };
    let mc = &scenario.montecarlo;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut ball = |radius: f64| -> Vector3<f64> {
        loop {
            let v = Vector3::new(
                rng.random_range(-1.0..=1.0),
                rng.random_range(-1.0..=1.0),
                rng.random_range(-1.0..=1.0),
            );
            if v.norm_squared() <= 1.0 {
                return v * radius;
            }
        }
    };
    let rho = rho_r0 + ball(mc.position_offset_m);
    let nu = ball(mc.velocity_m_s);
    let omega = ball(mc.angular_velocity_rad_s);
    let r = uniform_rotation(&mut rng);
    RigidBodyState { rho, r, nu, omega }
}

/// A rotation uniformly distributed on SO(3) (Haar measure).
pub fn uniform_rotation(rng: &mut impl Rng) -> Matrix3<f64> {
    loop {
        let g = Vector4::from_fn(|_, _| {
            // Box–Muller: a standard normal from two uniforms.
            let (u1, u2): (f64, f64) = (rng.random_range(f64::EPSILON..1.0), rng.random());
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        });
        if g.norm() > 1e-6 {
            let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(g));
            return *q.to_rotation_matrix().matrix();
        }
    }
}

/// The scenario a Monte Carlo run flies: the run duration, and the model-matched
/// vehicle unless `montecarlo.model_matched = false`.
pub fn run_scenario(scenario: &Scenario) -> Scenario {
    let mut sc = scenario.clone();
    sc.sim.duration_s = scenario.montecarlo.duration_s;
    if scenario.montecarlo.model_matched {
        sc.vehicle.mass_kg = sc.controller.mass_kg;
    }
    sc
}

/// The structural limits of the excursion bounds over a run of the reference,
/// with Remark 11's limit `u_bound = f_r_min / m̂` and no thrust floor (`f_min = 0`).
#[derive(Clone, Debug)]
pub struct StructuralLimits {
    /// `ḡ` (R2) and `a_b` (R5) for (R6).
    pub limits: RecoveryLimits,
    /// Per control tick: `g − ρ_r''_z` and `f_max / m = (f_r + m̂ u_bound)/m` for (R7).
    pub per_tick: Vec<[f64; 2]>,
}

/// Samples the reference at every control tick of `lp`'s run for [`StructuralLimits`].
pub fn structural_limits(lp: &Loop, mass_kg: f64) -> Result<StructuralLimits, SimError> {
    let u_limit = lp.preflight.u_limit_m_s2;
    let (mut g_bar, mut brake) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut per_tick = Vec::with_capacity(lp.ticks as usize + 1);
    for k in 0..=lp.ticks {
        let r = lp.reference(k as f64 * lp.dt)?;
        let g_rel = lp.g - r.rho_r[2].z;
        g_bar = g_bar.min(g_rel);
        brake = brake.max(recovery::brake_at(
            r.f_r,
            r.r_r[(2, 2)],
            u_limit,
            lp.m_hat,
            mass_kg,
        ));
        per_tick.push([g_rel, (r.f_r + lp.m_hat * u_limit) / mass_kg]);
    }
    Ok(StructuralLimits {
        limits: RecoveryLimits {
            g_bar_m_s2: g_bar.max(0.0),
            f_min_per_mass_m_s2: 0.0,
            brake_m_s2: brake,
        },
        per_tick,
    })
}

/// The structural excursion bounds of a run from its records: (R6), (R7) and `t_r`.
pub fn excursion_bounds(
    records: &[crate::metrics::TickRecord],
    rho_r_dot0: &Vector3<f64>,
    structural: &StructuralLimits,
) -> (f64, f64, f64) {
    let Some(first) = records.first() else {
        return (0.0, 0.0, 0.0);
    };
    let x0 = &first.state;
    let (e0, w0) = (x0.rho - first.rho_r, x0.r * x0.nu - rho_r_dot0);
    let mut history = AttitudeHistoryBound::new(&e0, &w0);
    for (r, [g_rel, f_max]) in records.iter().zip(&structural.per_tick) {
        history.push(
            r.t,
            AttitudeHistoryBound::alpha(r.state.r[(2, 2)], *g_rel, 0.0, *f_max),
        );
    }
    let limits = &structural.limits;
    let mut tilt = TiltIntegrals::default();
    for r in records {
        tilt.push(r.t, r.state.r[(2, 2)]);
        if r.state.r[(2, 2)] > 0.0 {
            break;
        }
    }
    let start = RecoveryStart {
        e0,
        w0,
        t_r: tilt.t_r,
        tilt_integral_s: tilt.integral,
        tilt_moment_s2: tilt.moment(),
    };
    (
        recovery::least_excursion(&start, limits).bound_m,
        history.bound_m,
        tilt.t_r,
    )
}

/// Runs one start and reports its outcome.
pub fn run_one(scenario: &Scenario, start: Start) -> Result<RunOutcome, SimError> {
    let sc = run_scenario(scenario);
    let lp = Loop::new(&sc)?;
    let limits = structural_limits(&lp, sc.vehicle.mass_kg)?;
    run_one_with(scenario, start, lp, &limits)
}

fn run_one_with(
    scenario: &Scenario,
    start: Start,
    mut lp: Loop,
    limits: &StructuralLimits,
) -> Result<RunOutcome, SimError> {
    let r0 = lp.reference(0.0)?;
    let x0 = initial_state(scenario, start, r0.rho_r[0]);
    lp.plant.set_state(x0);
    let run = lp.run(true, scenario.montecarlo.converged_epsilon, |_| {})?;
    Ok(outcome_of(
        scenario,
        start,
        &x0,
        &r0,
        &run.records,
        &run.summary,
        limits,
    ))
}

/// A run's outcome from its per-tick records and their summary (with the settle
/// threshold `montecarlo.converged_epsilon`), for the start `x0` of `start`; `r0` is
/// the reference at `t = 0`. The same for the in-process loop and for the stack.
pub fn outcome_of(
    scenario: &Scenario,
    start: Start,
    x0: &RigidBodyState,
    r0: &se3_controller::flatness::ReferenceSample,
    records: &[crate::metrics::TickRecord],
    summary: &crate::metrics::Summary,
    limits: &StructuralLimits,
) -> RunOutcome {
    let initial_attitude_error_deg = so3::angle(&(r0.r_r.transpose() * x0.r)).to_degrees();
    let attitude_below_90deg_s = records
        .iter()
        .find(|r| r.att_ref_err_rad < std::f64::consts::FRAC_PI_2)
        .map(|r| r.t);
    let (two_phase_bound_m, excursion_bound_m, thrust_axis_down_s) =
        excursion_bounds(records, &r0.rho_r[1], limits);
    let s = summary;
    RunOutcome {
        start,
        converged: s.final_epsilon < scenario.montecarlo.converged_epsilon,
        final_epsilon: s.final_epsilon,
        convergence_time_s: s.settle_time_s,
        attitude_below_90deg_s,
        min_thrust_n: s.min_thrust_n,
        max_position_excursion_m: s.max_position_error_m.unwrap_or(f64::NAN),
        initial_attitude_error_deg,
        thrust_floor_ticks: s.thrust_floor_ticks,
        saturated_ticks: s.saturated_ticks,
        excursion_bound_m,
        two_phase_bound_m,
        thrust_axis_down_s,
    }
}

/// Runs `runs` random starts (and the fixed ones) on `threads` threads,
/// calling `progress(done, total)`.
///
/// `runs` must pass [`check_runs`] (the caller refuses a larger count first).
pub fn run(
    scenario: &Scenario,
    runs: usize,
    seed: u64,
    threads: usize,
    progress: impl Fn(usize, usize) + Sync,
) -> Result<Report, SimError> {
    run_starts(
        scenario,
        &starts(scenario, runs, seed),
        seed,
        threads,
        progress,
    )
}

/// Flies `starts` in-process on `threads` threads, calling `progress(done, total)`;
/// `seed` is the report's.
pub fn run_starts(
    scenario: &Scenario,
    starts: &[Start],
    seed: u64,
    threads: usize,
    progress: impl Fn(usize, usize) + Sync,
) -> Result<Report, SimError> {
    let start = std::time::Instant::now();
    // Fail fast on a bad scenario before spawning threads; the limits of the
    // bound are the same for every run.
    Loop::new(scenario)?;
    let sc = run_scenario(scenario);
    let limits = structural_limits(&Loop::new(&sc)?, sc.vehicle.mass_kg)?;
    let total = starts.len();
    // Nothing stops an in-process Monte Carlo early.
    let never = AtomicBool::new(false);
    let results = work_pool(
        total,
        threads,
        &never,
        |_, i| Loop::new(&sc).and_then(|lp| run_one_with(scenario, starts[i], lp, &limits)),
        progress,
    );
    let mut outcomes = Vec::with_capacity(total);
    for r in results.into_iter().flatten() {
        outcomes.push(r?);
    }
    Ok(report(
        scenario,
        seed,
        outcomes,
        start.elapsed().as_secs_f64(),
    ))
}

/// Runs `work(slot, i)` for every `i` in `0..total` on `workers` threads (clamped
/// to `1..=total`; worker `slot` takes the next index until none is left or `stop`
/// is set), calling `progress(done, total)` after each. Entry `i` of the result is
/// item `i`'s result, `None` if it was not run.
pub(crate) fn work_pool<T: Send>(
    total: usize,
    workers: usize,
    stop: &AtomicBool,
    work: impl Fn(usize, usize) -> T + Sync,
    progress: impl Fn(usize, usize) + Sync,
) -> Vec<Option<T>> {
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<T>>> = Mutex::new((0..total).map(|_| None).collect());
    std::thread::scope(|s| {
        for slot in 0..workers.clamp(1, total.max(1)) {
            let (next, done, results, work, progress) = (&next, &done, &results, &work, &progress);
            s.spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= total {
                        break;
                    }
                    let result = work(slot, i);
                    if let Ok(mut r) = results.lock() {
                        r[i] = Some(result);
                    }
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
                }
            });
        }
    });
    results.into_inner().unwrap_or_default()
}

/// The report over `outcomes` (every run that flew), `wall_time_s` the whole experiment's.
pub fn report(
    scenario: &Scenario,
    seed: u64,
    outcomes: Vec<RunOutcome>,
    wall_time_s: f64,
) -> Report {
    let total = outcomes.len();
    let converged = outcomes.iter().filter(|o| o.converged).count();
    // A converged run always has a convergence time (ε ended below the threshold).
    let max_opt = |it: &mut dyn Iterator<Item = Option<f64>>| it.flatten().reduce(f64::max);
    let max_position_excursion_m = outcomes
        .iter()
        .map(|o| o.max_position_excursion_m)
        .fold(0.0, f64::max);
    let max_excursion_bound_m = outcomes
        .iter()
        .map(|o| o.excursion_bound_m)
        .fold(0.0, f64::max);
    let worst_ratio = outcomes
        .iter()
        .map(|o| (o.max_position_excursion_m / o.excursion_bound_m, o.start))
        .filter(|(r, _)| r.is_finite())
        .reduce(|a, b| if b.0 > a.0 { b } else { a });
    Report {
        controller: scenario.controller.kind_name().to_string(),
        runs: total,
        seed,
        duration_s: scenario.montecarlo.duration_s,
        converged_epsilon: scenario.montecarlo.converged_epsilon,
        fraction_converged: converged as f64 / total.max(1) as f64,
        worst_convergence_time_s: max_opt(
            &mut outcomes
                .iter()
                .filter(|o| o.converged)
                .map(|o| o.convergence_time_s),
        ),
        worst_attitude_below_90deg_s: max_opt(
            &mut outcomes.iter().map(|o| o.attitude_below_90deg_s),
        ),
        min_thrust_n: outcomes
            .iter()
            .map(|o| o.min_thrust_n)
            .fold(f64::INFINITY, f64::min),
        max_position_excursion_m,
        max_excursion_bound_m,
        excursion_over_bound: max_position_excursion_m / max_excursion_bound_m,
        worst_run_excursion_over_bound: worst_ratio.map_or(f64::NAN, |w| w.0),
        worst_run_excursion_over_bound_start: worst_ratio.map(|w| w.1),
        runs_with_thrust_at_floor: outcomes.iter().filter(|o| o.thrust_floor_ticks > 0).count(),
        runs_with_rotor_limits: outcomes.iter().filter(|o| o.saturated_ticks > 0).count(),
        rotor_limited_tick_fraction: outcomes.iter().map(|o| o.saturated_ticks).sum::<u64>() as f64
            / (total.max(1) as f64
                * (scenario.montecarlo.duration_s / scenario.control_period_s())
                    .round()
                    .max(1.0)),
        non_converged: outcomes
            .iter()
            .filter(|o| !o.converged)
            .map(|o| o.start)
            .collect(),
        non_converged_seeds: outcomes
            .iter()
            .filter(|o| !o.converged)
            .filter_map(|o| match o.start {
                Start::Random { seed } => Some(seed),
                _ => None,
            })
            .collect(),
        wall_time_s,
        outcomes,
    }
}
