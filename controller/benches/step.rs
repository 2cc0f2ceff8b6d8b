//! Cost of one control step on the paper scenario at t = 1.3 s: the paper's law
//! (with the exact ω_d, ω_d' chain and the RK4 integrator update), the Lee
//! baseline, and the reference (7) from the flat output.
//!
//! The state at 1.3 s comes from flying the paper scenario (true mass 0.456 kg,
//! 500 Hz, wrench held, RK4 plant with 4 substeps) from the paper's initial state.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
mod common;

use common::{DT, G, M_HAT, j, rk4};
use se3_controller::flatness::reference_sample;
use se3_controller::reference::{PaperTrajectory, Trajectory};
use se3_controller::{
    LeeController, LeeGains, LefeberController, LefeberGains, TrackingController,
};

const T_BENCH: f64 = 1.3;

fn bench_step(c: &mut Criterion) {
    let j_hat = j();
    let j_inv = j_hat.try_inverse().expect("invertible");
    let mut law =
        LefeberController::new(LefeberGains::paper(&j_hat), M_HAT, j_hat, G).expect("paper gains");
    let lee = LeeController::new(LeeGains::matched(M_HAT, &j_hat), M_HAT, j_hat, G)
        .expect("matched gains");
    let sample = |t: f64| {
        reference_sample(&PaperTrajectory.flat_output(t), t, M_HAT, &j_hat, G).expect("feasible")
    };
    let mut x = PaperTrajectory::vehicle_initial_state();
    let n = (T_BENCH / DT).round() as usize;
    for k in 0..n {
        let out = law.step(&x, &sample(k as f64 * DT), DT);
        for _ in 0..4 {
            x = rk4(&x, &out.wrench, DT / 4.0, &j_inv);
        }
    }
    let reference = sample(T_BENCH);
    let flat = PaperTrajectory.flat_output(T_BENCH);

    c.bench_function("lefeber_step", |b| {
        let mut law = law;
        b.iter(|| law.step(black_box(&x), black_box(&reference), black_box(DT)))
    });
    c.bench_function("lefeber_evaluate", |b| {
        let integ = law.integrator();
        b.iter(|| law.evaluate(black_box(&x), black_box(&reference), black_box(&integ)))
    });
    c.bench_function("lee_step", |b| {
        let mut lee = lee;
        b.iter(|| lee.step(black_box(&x), black_box(&reference), black_box(DT)))
    });
    c.bench_function("reference_sample", |b| {
        b.iter(|| reference_sample(black_box(&flat), black_box(T_BENCH), M_HAT, &j_hat, G))
    });
}

criterion_group!(benches, bench_step);
criterion_main!(benches);
