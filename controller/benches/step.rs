//! Cost of one control step on the paper scenario at t = 1.3 s: the paper's law
//! (with the exact ω_d, ω_d' chain and the RK4 integrator update), the Lee
//! baseline, and the reference (7) from the flat output.
//!
//! The state at 1.3 s comes from flying the paper scenario (true mass 0.456 kg,
//! 500 Hz, wrench held, RK4 plant with 4 substeps) from the paper's initial state.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Matrix3, Vector3};
use se3_controller::flatness::reference_sample;
use se3_controller::reference::{PaperTrajectory, Trajectory};
use se3_controller::{
    LeeController, LeeGains, LefeberController, LefeberGains, TrackingController,
};
use se3_core::so3::{e3, skew};
use se3_core::{RigidBodyState, Wrench};

const M_TRUE: f64 = 0.456;
const M_HAT: f64 = 0.48;
const G: f64 = 9.81;
const DT: f64 = 2e-3;
const T_BENCH: f64 = 1.3;

fn j() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(0.0022, 0.0025, 0.0045))
}

/// The rigid body (6) with the true mass.
fn rhs(x: &RigidBodyState, w: &Wrench, j_inv: &Matrix3<f64>) -> RigidBodyState {
    let e3 = e3::<f64>();
    RigidBodyState {
        rho: x.r * x.nu,
        r: x.r * skew(&x.omega),
        nu: -x.omega.cross(&x.nu) + x.r.transpose() * e3 * G - e3 * (w.f / M_TRUE),
        omega: j_inv * ((j() * x.omega).cross(&x.omega) + w.tau),
    }
}

fn axpy(x: &RigidBodyState, h: f64, d: &RigidBodyState) -> RigidBodyState {
    RigidBodyState {
        rho: x.rho + d.rho * h,
        r: x.r + d.r * h,
        nu: x.nu + d.nu * h,
        omega: x.omega + d.omega * h,
    }
}

fn rk4(x: &RigidBodyState, w: &Wrench, h: f64, j_inv: &Matrix3<f64>) -> RigidBodyState {
    let k1 = rhs(x, w, j_inv);
    let k2 = rhs(&axpy(x, h / 2.0, &k1), w, j_inv);
    let k3 = rhs(&axpy(x, h / 2.0, &k2), w, j_inv);
    let k4 = rhs(&axpy(x, h, &k3), w, j_inv);
    let d = RigidBodyState {
        rho: k1.rho + (k2.rho + k3.rho) * 2.0 + k4.rho,
        r: k1.r + (k2.r + k3.r) * 2.0 + k4.r,
        nu: k1.nu + (k2.nu + k3.nu) * 2.0 + k4.nu,
        omega: k1.omega + (k2.omega + k3.omega) * 2.0 + k4.omega,
    };
    axpy(x, h / 6.0, &d)
}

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
