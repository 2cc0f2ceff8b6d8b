//! The paper's scenario with noise and delay (config/stack.toml:
//! 5 % mass error, position fixes at 100 Hz delayed 0.1 s with 1 cm noise, IMU
//! noise and biases, AR.Drone-like rotor limits), lockstep, 30 s.
//!
//! Bounds and why:
//! - With ideal sensing the paper law with integral action leaves a ±0.023 m
//!   ripple per axis at 1 rad/s (the mass error acts as a partly periodic
//!   disturbance): `se3 sim` gives a position RMS of 0.029 m over the last
//!   10 s. Noise (1 cm fixes, filtered) and the 0.1 s delay (compensated by
//!   the estimator's replay) add about 1 cm: measured 0.039 m. Bound: 0.06 m.
//! - The mean altitude offset with integral action: ≈ 3.5 mm ideal, measured
//!   ≈ 7 mm; bound 3 cm. Without integral action the offset solves
//!   `k_ρ σ(x) = g (1 − m/m̂)`: x ≈ 0.192 m (math doc); bound [0.15, 0.25] m
//!   for the last-10-s mean (1.6 periods of the ±0.02 m ripple).
//! - The estimator's position error RMS: measured ≈ 1 cm (1 cm fixes); bound 3 cm.

use se3_tests::stack;

#[test]
fn noisy_delayed_paper_scenario_tracks_and_integral_action_removes_the_altitude_offset() {
    let config = stack::config("stack.toml");
    let with = stack::launch(&stack::run_args(&config, "pi"));
    let mut args = stack::run_args(&config, "pn");
    args.scenario.no_integral = true;
    let without = stack::launch(&args);
    for (name, run) in [("integral", &with), ("no integral", &without)] {
        let s = &run.summary;
        eprintln!(
            "{name}: position RMS (last 10 s) {:.4} m, altitude offset {:+.4} m, estimator RMS {:.4} m, {:.1}x real time",
            s.base.position_rms_last10s_m,
            s.base.altitude_offset_m,
            s.estimator_position_rms_m,
            s.realtime_factor
        );
        assert_eq!(run.exit_code, 0, "{name}: {:?}", s.failures);
        assert_eq!(s.ticks_missing, 0, "{name}");
        assert_eq!(s.base.ticks, 15001, "{name}");
        assert_eq!((s.lost_messages, s.rejected_messages), (0, 0), "{name}");
        assert!(
            s.estimator_position_rms_m < 0.03,
            "{name}: estimator RMS {}",
            s.estimator_position_rms_m
        );
    }
    let s = &with.summary.base;
    assert!(
        s.position_rms_last10s_m < 0.06,
        "position RMS {}",
        s.position_rms_last10s_m
    );
    assert!(
        s.altitude_offset_m.abs() < 0.03,
        "altitude offset {}",
        s.altitude_offset_m
    );
    let offset = without.summary.base.altitude_offset_m;
    assert!(
        (0.15..0.25).contains(&offset),
        "offset without integral action {offset}"
    );
}
