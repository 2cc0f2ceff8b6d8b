//! Test helpers: the continuous-time plant (6), written out again here (the
//! controller crate does not depend on the plant crate), and closed-loop
//! integration with classical RK4.

use nalgebra::{Matrix3, Vector3};
use se3_core::so3::{e3, skew};
use se3_core::{RigidBodyState, Wrench};

use crate::flatness::{ReferenceSample, reference_sample};
use crate::law::{ControlOutput, TrackingController};
use crate::lefeber::{IntegratorState, LefeberController, LefeberGains};
use crate::reference::{PaperTrajectory, Trajectory};

pub const M_HAT: f64 = 0.48;
pub const M_TRUE: f64 = 0.456;
pub const G: f64 = 9.81;

pub fn j_paper() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(0.0022, 0.0025, 0.0045))
}

pub fn paper_controller() -> LefeberController {
    LefeberController::new(LefeberGains::paper(&j_paper()), M_HAT, j_paper(), G)
        .expect("paper gains are valid")
}

/// The rigid body of (6) with true mass `m` and inertia `j`.
#[derive(Clone, Copy, Debug)]
pub struct Body {
    pub m: f64,
    pub j: Matrix3<f64>,
    pub j_inv: Matrix3<f64>,
}

impl Body {
    pub fn new(m: f64, j: Matrix3<f64>) -> Self {
        Self {
            m,
            j,
            j_inv: j.try_inverse().expect("invertible"),
        }
    }

    /// `(ρ', R', ν', ω')` of (6), packed in a `RigidBodyState`.
    pub fn rhs(&self, x: &RigidBodyState, w: &Wrench) -> RigidBodyState {
        let e3 = e3::<f64>();
        RigidBodyState {
            rho: x.r * x.nu,
            r: x.r * skew(&x.omega),
            nu: -x.omega.cross(&x.nu) + x.r.transpose() * e3 * G - e3 * (w.f / self.m),
            omega: self.j_inv * ((self.j * x.omega).cross(&x.omega) + w.tau),
        }
    }

    /// One RK4 step of (6) with the wrench held.
    pub fn rk4(&self, x: &RigidBodyState, w: &Wrench, h: f64) -> RigidBodyState {
        let k1 = self.rhs(x, w);
        let k2 = self.rhs(&axpy(x, h / 2.0, &k1), w);
        let k3 = self.rhs(&axpy(x, h / 2.0, &k2), w);
        let k4 = self.rhs(&axpy(x, h, &k3), w);
        combine(x, h, &k1, &k2, &k3, &k4)
    }
}

pub fn axpy(x: &RigidBodyState, h: f64, d: &RigidBodyState) -> RigidBodyState {
    RigidBodyState {
        rho: x.rho + d.rho * h,
        r: x.r + d.r * h,
        nu: x.nu + d.nu * h,
        omega: x.omega + d.omega * h,
    }
}

fn combine(
    x: &RigidBodyState,
    h: f64,
    k1: &RigidBodyState,
    k2: &RigidBodyState,
    k3: &RigidBodyState,
    k4: &RigidBodyState,
) -> RigidBodyState {
    let s = h / 6.0;
    RigidBodyState {
        rho: x.rho + (k1.rho + (k2.rho + k3.rho) * 2.0 + k4.rho) * s,
        r: x.r + (k1.r + (k2.r + k3.r) * 2.0 + k4.r) * s,
        nu: x.nu + (k1.nu + (k2.nu + k3.nu) * 2.0 + k4.nu) * s,
        omega: x.omega + (k1.omega + (k2.omega + k3.omega) * 2.0 + k4.omega) * s,
    }
}

/// State of the continuous-time closed loop: time, vehicle, controller integrators.
#[derive(Clone, Copy, Debug)]
pub struct LoopState {
    pub t: f64,
    pub x: RigidBodyState,
    pub integ: IntegratorState,
}

/// The continuous-time closed loop of the plant and [`LefeberController::evaluate`]
/// (ideal actuator, ideal sensing), `P_e, p_e` integrated as ODE states.
pub struct ClosedLoop<'a> {
    pub ctrl: LefeberController,
    pub traj: &'a dyn Trajectory,
    pub body: Body,
}

impl ClosedLoop<'_> {
    pub fn reference(&self, t: f64) -> ReferenceSample {
        reference_sample(
            &self.traj.flat_output(t),
            t,
            self.ctrl.m_hat(),
            self.ctrl.j_hat(),
            G,
        )
        .expect("feasible")
    }

    pub fn output(&self, s: &LoopState) -> ControlOutput {
        self.ctrl.evaluate(&s.x, &self.reference(s.t), &s.integ).0
    }

    fn rhs(&self, s: &LoopState) -> (RigidBodyState, IntegratorState) {
        let (out, d_integ) = self.ctrl.evaluate(&s.x, &self.reference(s.t), &s.integ);
        (self.body.rhs(&s.x, &out.wrench), d_integ)
    }

    pub fn rk4(&self, s: &LoopState, h: f64) -> LoopState {
        let shift = |d: &(RigidBodyState, IntegratorState), a: f64| LoopState {
            t: s.t + a,
            x: axpy(&s.x, a, &d.0),
            integ: IntegratorState {
                p_big: s.integ.p_big + d.1.p_big * a,
                p: s.integ.p + d.1.p * a,
            },
        };
        let k1 = self.rhs(s);
        let k2 = self.rhs(&shift(&k1, h / 2.0));
        let k3 = self.rhs(&shift(&k2, h / 2.0));
        let k4 = self.rhs(&shift(&k3, h));
        let c = h / 6.0;
        LoopState {
            t: s.t + h,
            x: combine(&s.x, h, &k1.0, &k2.0, &k3.0, &k4.0),
            integ: IntegratorState {
                p_big: s.integ.p_big
                    + (k1.1.p_big + (k2.1.p_big + k3.1.p_big) * 2.0 + k4.1.p_big) * c,
                p: s.integ.p + (k1.1.p + (k2.1.p + k3.1.p) * 2.0 + k4.1.p) * c,
            },
        }
    }

    /// Integrates from `s0` for `n` steps of `h`, calling `visit` at every step boundary (including the first).
    pub fn run(
        &self,
        s0: LoopState,
        h: f64,
        n: usize,
        mut visit: impl FnMut(&LoopState, &ControlOutput),
    ) -> LoopState {
        let mut s = s0;
        for _ in 0..n {
            visit(&s, &self.output(&s));
            s = self.rk4(&s, h);
        }
        visit(&s, &self.output(&s));
        s
    }
}

/// Runs the sampled loop (500 Hz, wrench held, plant RK4 substeps) with `law` fed the
/// true state and `twin` fed the state and reference seen from a frame rotated by `q`;
/// returns the largest differences of f and τ.
pub fn twin_run(
    mut law: impl TrackingController,
    mut twin: impl TrackingController,
    q: &Matrix3<f64>,
) -> (f64, f64) {
    let body = Body::new(M_TRUE, j_paper());
    let (dt, sub) = (2e-3, 4);
    let mut x = PaperTrajectory::vehicle_initial_state();
    let (mut df, mut dtau) = (0.0_f64, 0.0_f64);
    for k in 0..1500 {
        let t = k as f64 * dt;
        let reference = paper_reference(t);
        let out = law.step(&x, &reference, dt);
        let out_q = twin.step(&x.rotated(q), &reference.rotated(q), dt);
        df = df.max((out.wrench.f - out_q.wrench.f).abs());
        dtau = dtau.max((out.wrench.tau - out_q.wrench.tau).norm());
        for _ in 0..sub {
            x = body.rk4(&x, &out.wrench, dt / sub as f64);
        }
    }
    (df, dtau)
}

pub fn paper_reference(t: f64) -> ReferenceSample {
    crate::flatness::reference_sample(&PaperTrajectory.flat_output(t), t, M_HAT, &j_paper(), G)
        .expect("feasible")
}
