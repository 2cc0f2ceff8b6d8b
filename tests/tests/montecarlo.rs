//! Almost-global convergence: random starts on the model-matched vehicle, and
//! the two upside-down starts, all come back; the thrust never nears zero.

use se3_tools::montecarlo::{self, Start};
use se3_tools::scenario::Scenario;

#[test]
fn fifty_random_and_upside_down_starts_all_converge_with_thrust_away_from_zero() {
    let s = Scenario::from_toml("", "paper").expect("valid");
    assert!(s.montecarlo.model_matched && s.montecarlo.upside_down_starts);
    let report = montecarlo::run(&s, 48, 7, 2, |_, _| {}).expect("runs");
    assert_eq!(report.runs, 50);
    assert_eq!(
        report.fraction_converged, 1.0,
        "not converged: {:?}",
        report.non_converged
    );
    assert!(
        report.min_thrust_n > 1.0,
        "min thrust over all runs {}",
        report.min_thrust_n
    );
    for o in &report.outcomes {
        if matches!(o.start, Start::UpsideDownAboutX | Start::UpsideDownAboutY) {
            assert!(o.initial_attitude_error_deg > 150.0, "{o:?}");
            let t90 = o.attitude_below_90deg_s.expect("attitude recovers");
            assert!(
                t90 < 3.0,
                "{:?}: attitude error below 90° only at {t90} s",
                o.start
            );
        }
    }
}

#[test]
fn a_run_replays_from_its_seed() {
    let s = Scenario::from_toml(
        "[montecarlo]\nduration_s = 5\nupside_down_starts = false\n",
        "t",
    )
    .expect("valid");
    let all = montecarlo::run(&s, 3, 100, 2, |_, _| {}).expect("runs");
    let third = montecarlo::run(&s, 1, 102, 1, |_, _| {}).expect("runs");
    assert_eq!(
        all.outcomes[2].final_epsilon,
        third.outcomes[0].final_epsilon
    );
    assert_ne!(all.outcomes[0].final_epsilon, all.outcomes[1].final_epsilon);
}

/// The contrast the paper draws: the Lee baseline also recovers from these
/// starts, but only by letting its thrust fall to zero (clipped), which the
/// paper's law provably avoids.
#[test]
fn the_lee_baseline_drops_its_thrust_to_zero_from_upside_down_starts() {
    let mut s = Scenario::from_toml("", "paper").expect("valid");
    s.controller.kind = se3_controller::config::ControllerKind::Lee;
    let lee = montecarlo::run(&s, 0, 0, 2, |_, _| {}).expect("runs");
    assert_eq!(lee.runs, 2);
    assert_eq!(lee.runs_with_thrust_at_floor, 2, "{:?}", lee.outcomes);
    s.controller.kind = se3_controller::config::ControllerKind::Lefeber;
    let lefeber = montecarlo::run(&s, 0, 0, 2, |_, _| {}).expect("runs");
    assert_eq!(lefeber.runs_with_thrust_at_floor, 0);
    assert!(lefeber.min_thrust_n > 1.0, "{}", lefeber.min_thrust_n);
}

fn tuned() -> Scenario {
    Scenario::load(&se3_tests::stack::config("tuned.toml")).expect("config/tuned.toml is valid")
}

/// The recovery-tuned gains (config/tuned.toml) bring both upside-down starts back,
/// with the thrust above zero, far closer than the paper's gains and within 1.5× of
/// the least excursion the law's structure allows along each run's attitude history.
#[test]
fn the_tuned_gains_recover_from_both_upside_down_starts_within_the_excursion_bound() {
    let tuned = montecarlo::run(&tuned(), 0, 0, 2, |_, _| {}).expect("runs");
    let paper = montecarlo::run(
        &Scenario::from_toml("", "paper").expect("valid"),
        0,
        0,
        2,
        |_, _| {},
    )
    .expect("runs");
    assert_eq!(tuned.runs, 2);
    for (t, p) in tuned.outcomes.iter().zip(&paper.outcomes) {
        eprintln!(
            "{:?}: tuned excursion {:.2} m (bound {:.2} m, two-phase {:.2} m), converged in {:?} s, min f {:.3} N; paper {:.2} m",
            t.start,
            t.max_position_excursion_m,
            t.excursion_bound_m,
            t.two_phase_bound_m,
            t.convergence_time_s,
            t.min_thrust_n,
            p.max_position_excursion_m
        );
        assert!(t.converged, "{t:?}");
        assert!(t.min_thrust_n > 0.0 && t.thrust_floor_ticks == 0, "{t:?}");
        assert!(
            t.max_position_excursion_m <= 1.5 * t.excursion_bound_m,
            "{t:?}"
        );
        assert!(t.max_position_excursion_m < 0.5 * p.max_position_excursion_m);
        // The bound is a lower bound: no run beats it.
        assert!(p.max_position_excursion_m >= p.excursion_bound_m, "{p:?}");
    }
}
