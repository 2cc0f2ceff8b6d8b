//! Cost of the piecewise-polynomial reference: minimum-snap generation through 10
//! waypoints, and one control step of the paper's law with the polynomial reference next to
//! the same step with the paper's reference (flat output, the flatness map (7), the law).
//!
//! Each step is benched at t = 1.3 s of its own reference, in the state reached by flying
//! that reference from its start (the paper's initial state for the paper's reference; at
//! rest on the first point for the polynomial) with the paper's controller at 500 Hz
//! (true mass 0.456 kg, wrench held, RK4 plant with 4 substeps).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;
use se3_controller::flatness::reference_sample;
mod common;

use common::{DT, G, M_HAT, j, rk4};
use se3_controller::reference::{Hover, PaperTrajectory, Trajectory};
use se3_controller::trajectory::{PiecewisePolynomial, Timing, Waypoint, min_snap};
use se3_controller::{LefeberController, LefeberGains, TrackingController};
use se3_core::RigidBodyState;

const T_BENCH: f64 = 1.3;

/// Ten waypoints of a survey pattern at 1.5–2.5 m, a few with a heading, one with a hold.
fn waypoints() -> Vec<Waypoint> {
    (1..=10_usize)
        .map(|i| {
            let x = i as f64;
            Waypoint {
                position: Vector3::new(2.0 * (x * 0.9).sin(), 1.5 * x, -1.5 - 0.1 * x),
                yaw: i.is_multiple_of(3).then_some(0.3 * x),
                velocity: None,
                hold_s: if i == 5 { 1.0 } else { 0.0 },
            }
        })
        .collect()
}

fn plan() -> PiecewisePolynomial {
    let start = Hover {
        position: Vector3::new(0.0, 0.0, -1.5),
    }
    .flat_output(0.0);
    let timing = Timing::Limits {
        speed_m_s: 2.0,
        acceleration_m_s2: 2.0,
    };
    min_snap(0.0, &start, &waypoints(), &timing).expect("plannable")
}

/// The paper's law after flying `traj` from `x` to `T_BENCH`, and the state there.
fn flown(traj: &dyn Trajectory, mut x: RigidBodyState) -> (LefeberController, RigidBodyState) {
    let j_hat = j();
    let j_inv = j_hat.try_inverse().expect("invertible");
    let mut law =
        LefeberController::new(LefeberGains::paper(&j_hat), M_HAT, j_hat, G).expect("paper gains");
    for k in 0..(T_BENCH / DT).round() as usize {
        let t = k as f64 * DT;
        let r = reference_sample(&traj.flat_output(t), t, M_HAT, &j_hat, G).expect("feasible");
        let out = law.step(&x, &r, DT);
        for _ in 0..4 {
            x = rk4(&x, &out.wrench, DT / 4.0, &j_inv);
        }
    }
    (law, x)
}

fn bench_trajectory(c: &mut Criterion) {
    let start = Hover {
        position: Vector3::new(0.0, 0.0, -1.5),
    }
    .flat_output(0.0);
    let wps = waypoints();
    let timing = Timing::Limits {
        speed_m_s: 2.0,
        acceleration_m_s2: 2.0,
    };
    c.bench_function("min_snap_10_waypoints", |b| {
        b.iter(|| min_snap(black_box(0.0), black_box(&start), black_box(&wps), &timing))
    });

    let j_hat = j();
    let poly = plan();
    let paper_start = PaperTrajectory::vehicle_initial_state();
    let poly_start = RigidBodyState {
        rho: start.rho[0],
        ..RigidBodyState::at_rest()
    };
    let references: [(&str, &dyn Trajectory, RigidBodyState); 2] = [
        ("paper", &PaperTrajectory, paper_start),
        ("min_snap", &poly, poly_start),
    ];
    for (name, traj, x0) in references {
        let (law, x) = flown(traj, x0);
        c.bench_function(&format!("flat_output_{name}"), |b| {
            b.iter(|| traj.flat_output(black_box(T_BENCH)))
        });
        // One control step as the node does it: the flat output, the flatness map, the law.
        c.bench_function(&format!("reference_and_lefeber_step_{name}"), |b| {
            let mut law = law;
            b.iter(|| {
                let t = black_box(T_BENCH);
                let r =
                    reference_sample(&traj.flat_output(t), t, M_HAT, &j_hat, G).expect("feasible");
                law.step(black_box(&x), &r, DT)
            })
        });
    }
}

criterion_group!(benches, bench_trajectory);
criterion_main!(benches);
