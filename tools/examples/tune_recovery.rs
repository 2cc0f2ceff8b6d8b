//! The tuning run behind `config/tuned.toml`: a grid search over the position
//! gains of the paper's law, with the recovery thrust shaping and the
//! integrator hold, that minimises the worst excursion over the two upside-down
//! starts and `--runs` random ones, among the gain sets whose worst excursion is
//! within 1.5× of the largest structural bound (docs/controller-math.md (R7)) —
//! the bound moves with the attitude history, so the ratio alone is not the
//! score. Random seeds start at `--seed` (20001 by default: not
//! the seeds of the evaluation `se3 montecarlo --seed 1`), each flown for
//! `--duration` seconds (the excursion happens in the first ~10 s).
//!
//! Fixed: thrust shaping within 30° with a 0.25 N floor, integrator hold above
//! 45°, the paper's attitude gains. Admissible: Remark 11's thrust floor
//! `f_r_min − m̂ u_bound ≥ --min-floor` N (0.1 N) and `K_ν ≥ k_ρ` (the return is
//! not faster than the braking).
//! Every candidate is printed; the best is printed last as a config table.
//! The 30 s runs say nothing about convergence: check a pick with
//! `se3 montecarlo --runs 1000 --seed 1` (80 s) before using it (a small `k_pp`
//! brakes well but its slow integrator pole can leave runs unconverged at 80 s).
//!
//! ```sh
//! cargo run --release --example tune_recovery -- [--runs 40] [--seed 20001] [--duration 30] [--min-floor 0.1]
//! ```

use se3_tools::montecarlo;
use se3_tools::scenario::Scenario;

fn arg(args: &[String], name: &str, default: f64) -> f64 {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

struct Candidate {
    k_rho: f64,
    k_nu: f64,
    k_pp: f64,
    k_pi: f64,
    hold_deg: f64,
    shaping_deg: f64,
    floor_n: f64,
}

impl Candidate {
    fn toml(&self, duration: f64) -> String {
        format!(
            "[controller.lefeber]\nk_rho = {}\nk_nu = [{k}, {k}, {k}]\nk_pp = [{p}, {p}, {p}]\nk_pi = [{i}, {i}, {i}]\n\
             integrator_hold_deg = {}\nthrust_shaping_deg = {}\nthrust_shaping_floor_n = {}\n\
             [montecarlo]\nduration_s = {duration}\n",
            self.k_rho,
            self.hold_deg,
            self.shaping_deg,
            self.floor_n,
            k = self.k_nu,
            p = self.k_pp,
            i = self.k_pi,
        )
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let runs = arg(&args, "--runs", 40.0) as usize;
    let seed = arg(&args, "--seed", 20001.0) as u64;
    let duration = arg(&args, "--duration", 30.0);
    let min_floor = arg(&args, "--min-floor", 0.1);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut grid = Vec::new();
    for &(k_pp, k_pi) in &[(0.4, 1.0), (0.2, 1.0), (0.1, 1.0)] {
        for &k_rho in &[2.6, 3.0, 3.5, 4.0] {
            for &k_nu in &[4.0, 4.5, 5.0, 5.5] {
                grid.push(Candidate {
                    k_rho,
                    k_nu,
                    k_pp,
                    k_pi,
                    hold_deg: 45.0,
                    shaping_deg: 30.0,
                    floor_n: 0.25,
                });
            }
        }
    }
    println!(
        "{:>6} {:>5} {:>5} {:>5} {:>5} {:>6} | {:>8} {:>8} | {:>9} {:>9} {:>7} {:>9} {:>9}",
        "k_rho",
        "k_nu",
        "k_pp",
        "k_pi",
        "hold",
        "shape",
        "u_bound",
        "f_floor",
        "excursion",
        "bound",
        "ratio",
        "worst_run",
        "min_f_N"
    );
    let mut best: Option<(f64, String)> = None;
    for c in &grid {
        let s = Scenario::from_toml(&c.toml(duration), "tuning candidate")?;
        let law = s.controller.build_lefeber()?;
        let lp = se3_tools::sim::Loop::new(&montecarlo::run_scenario(&s))?;
        let f_floor = lp.preflight.f_r_min_n - s.controller.mass_kg * law.u_bound();
        let admissible = f_floor >= min_floor && c.k_nu >= c.k_rho;
        let head = format!(
            "{:>6} {:>5} {:>5} {:>5} {:>5} {:>6} | {:>8.3} {:>8.3} |",
            c.k_rho,
            c.k_nu,
            c.k_pp,
            c.k_pi,
            c.hold_deg,
            c.shaping_deg,
            law.u_bound(),
            f_floor
        );
        if !admissible {
            println!("{head} (not admissible)");
            continue;
        }
        let r = montecarlo::run(&s, runs, seed, threads, |_, _| {})?;
        println!(
            "{head} {:>9.2} {:>9.2} {:>7.3} {:>9.3} {:>9.3}",
            r.max_position_excursion_m,
            r.max_excursion_bound_m,
            r.excursion_over_bound,
            r.worst_run_excursion_over_bound,
            r.min_thrust_n
        );
        let score = r.max_position_excursion_m;
        if r.excursion_over_bound <= 1.5 && best.as_ref().is_none_or(|b| score < b.0) {
            best = Some((score, c.toml(duration)));
        }
    }
    match best {
        Some((score, toml)) => {
            println!("\nbest (worst excursion {score:.2} m, within 1.5x of the bound):\n{toml}")
        }
        None => println!("\nno admissible candidate"),
    }
    Ok(())
}
