//! Ground contact: a horizontal plane the vehicle rests on, slides on, takes
//! off from and lands on. Plain functions; [`crate::Plant`] calls
//! [`substep`] once per integrator substep when `[plant.ground]` is enabled.
//!
//! # The plane and the contact state
//!
//! The ground is the plane `ρ_z = z_g` of the NED inertial frame (`z_g` is
//! `plant.ground.height_m`): `ρ_z = z_g` is on the ground, `ρ_z < z_g` above
//! it, `ρ_z > z_g` would be inside it and never happens after a substep. The
//! vehicle is a rigid body whose centre of mass sits on the plane when it
//! rests (the legs' length is folded into `z_g`). While in contact the legs
//! keep it level and on the plane:
//!
//! ```text
//! ρ_z = z_g,   R = R_z(ψ),   (R ν)_z = ν_z = 0,   ω = (0, 0, ω_z)          (C)
//! ```
//!
//! so only the horizontal position, the yaw `ψ` and their rates move.
//!
//! # Contact forces
//!
//! Everything but the ground that acts on the centre of mass (gravity, the
//! thrust along body `-e3`, the disturbance; inertial, N) is
//!
//! ```text
//! F_a = m g e3 - f R e3 + F_d                                             (G1)
//! ```
//!
//! The normal force cancels what pushes the vehicle into the plane, and
//! cannot pull:
//!
//! ```text
//! N = e3ᵀ F_a = m g - f + F_d,z      (R level)                            (G2)
//! N < 0  ⇔  f > m g + F_d,z:  lift-off, the contact ends
//! ```
//!
//! Coulomb friction with coefficient `μ` acts on the horizontal velocity
//! `v_t = (Rν)_xy` against the horizontal applied force `F_t = (F_a)_xy`:
//!
//! ```text
//! F_f = -F_t                   if v_t = 0 and |F_t| ≤ μ N   (static: held)
//! F_f = -μ N F_t / |F_t|       if v_t = 0 and |F_t| > μ N   (break-away)
//! F_f = -μ N v_t / |v_t|       if v_t ≠ 0                   (kinetic)     (G3)
//! ```
//!
//! and the same law about the vertical, with the applied yaw torque
//! `τ_a = τ_z + τ_d,z`, the yaw rate `ω_z` and the bound `μ N r_f`
//! (`r_f` = `plant.ground.yaw_friction_radius_m`) gives the friction torque
//! `τ_f`. The legs take the roll and pitch torques. The ground's wrench is
//!
//! ```text
//! F_c = -N e3 + (F_f, 0)                         (inertial)
//! τ_c = (-(τ + τ_d)_x, -(τ + τ_d)_y, τ_f)       (body)                   (G4)
//! ```
//!
//! and the model (6) (see [`crate::dynamics`]) holds with `F_d + F_c` and
//! `τ_d + τ_c` in place of `F_d` and `τ_d`. With (C) and (G2) it keeps
//! `ρ_z' = ν_z' = 0` and `ω_x' = ω_y' = 0` (the gyroscopic term `Jω × ω`
//! vanishes for `ω` along the principal axis `e3`).
//!
//! # Integration (how contact enters RKMK4)
//!
//! Like the rotor wrench, the contact wrench (G2)–(G4) is evaluated at the
//! start of each substep and held over it; it enters the unchanged RKMK4 step
//! ([`crate::integrator::rkmk4_step`]) as part of the external wrench: the
//! disturbance force becomes `F_d + F_c`, and the roll/pitch torques that the
//! legs cancel are left out (set to 0, so `ω_x, ω_y` stay exactly 0 and `R`
//! stays exactly level instead of up to round-off). After the step:
//!
//! - the round-off of the vertical balance is projected out: `ρ_z ← z_g`,
//!   `ν_z ← 0`, `ω_x = ω_y ← 0`, `R` level;
//! - friction stops, it never reverses: if the horizontal velocity `v1` at
//!   the end of a sliding substep points against `v0` at its start
//!   (`v1·v0 ≤ 0`), the vehicle stopped at `t* = h |v0|² / (|v0|² - v1·v0)`
//!   (where the velocity along `v0`, linear in `t`, vanishes) at
//!   `ρ0 + v0 t*/2`, and rests from there (`v = 0`); likewise for `ω_z` and
//!   the yaw. Under a horizontal force above `μ N` the next substep breaks
//!   away again from rest;
//! - static friction does not integrate at all: a held translation keeps
//!   `ρ_xy` and `v = 0` bit for bit, a held yaw keeps `R` and `ω_z = 0`. A
//!   vehicle at rest under small thrust therefore stays exactly where it is.
//!
//! Why not a spring-damper (penalty) contact: a stiff spring needs steps far
//! below the 0.5 ms substep, a soft one sinks in and rings, and neither
//! comes to rest exactly. The constraint (C) with the force balance (G2) is
//! exact for this single flat contact and costs one extra evaluation.
//!
//! Lift-off: when (G2) gives `N < 0` at the start of a substep the contact
//! ends and that substep is the ordinary free RKMK4 step of (6), so a
//! take-off follows the free-flight integrator bit for bit.
//!
//! # Touch-down
//!
//! A free substep that ends below the plane (`ρ_z > z_g`) ends with a
//! perfectly inelastic impact, then the contact (C) holds:
//!
//! ```text
//! ρ_z ← z_g,   v_z ← 0 (inertial),   v_t kept,
//! R ← R_z(ψ), ψ = atan2(R₂₁, R₁₁),   ω ← (0, 0, ω_z)                      (T)
//! ```
//!
//! - No numerical bounce: the vertical velocity is removed, not reflected;
//!   the vehicle rests from the next substep on.
//! - The reported impact speed ([`Touchdown::speed_m_s`]) is the downward
//!   velocity removed, at the end of the substep: it exceeds the speed at
//!   the crossing by at most `|ρ_z''| h` (0.1 % for a 1 m drop at 0.5 ms).
//! - The horizontal velocity is kept: no friction impulse at the impact (a
//!   simplification; kinetic friction acts from the next substep on).
//! - A tilted touch-down: the legs level the vehicle at once, keeping its
//!   heading `ψ` (that of body x, or of body y when body x is vertical) and
//!   its body yaw rate `ω_z`; roll and pitch rates are removed. The tilt at
//!   the impact (the angle between body z and the vertical,
//!   `atan2(√(R₁₃² + R₂₃²), R₃₃)`) is reported ([`Touchdown::tilt_rad`]) so
//!   that a check can call a tilt above its limit a crash; the plant itself
//!   does not model tipping over.
//!
//! A substep that passes through the plane and ends above it is not seen
//! (it would need an upward acceleration that reverses the descent within
//! 0.5 ms); "after every substep `ρ_z ≤ z_g`" holds regardless.
//!
//! # Energy
//!
//! The contact never adds kinetic energy `½ m |v|² + ½ ωᵀ J ω` (tested): `N`
//! acts on `v_z = 0`, (G3) opposes the motion or holds it, the stop rule
//! only removes velocity, and (T) and the projections remove components of
//! `v` and of `ω` (`J` is diagonal).
//!
//! # The accelerometer
//!
//! In contact the specific force includes the ground's force:
//! `a_s = -(f/m) e3 + Rᵀ (F_d + F_c) / m`; at rest on level ground it is
//! `-g e3`, the same as in hover (an estimator sees a resting vehicle, not
//! free fall).

use nalgebra::{Matrix3, SVector, Vector1, Vector2, Vector3};
use se3_core::{RigidBodyState, Wrench, so3};

use crate::config::{Disturbance, GroundParams, VehicleParams};
use crate::integrator::rkmk4_step;

/// One touch-down: how hard and how tilted the vehicle met the ground.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Touchdown {
    /// Plant time at the end of the substep in which the vehicle reached the
    /// plane, s.
    pub time_s: f64,
    /// Downward inertial speed removed by the impact, m/s (≥ 0).
    pub speed_m_s: f64,
    /// Angle between the body z axis and the vertical at the impact, rad, in
    /// `[0, π]` (0 = level). The vehicle is levelled (see the module doc).
    pub tilt_rad: f64,
}

/// The ground's reaction (G2)–(G4) during one contact substep.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContactWrench {
    /// Normal force `N ≥ 0`, N (acting upwards, along `-e3`).
    pub normal_n: f64,
    /// Force on the centre of mass, inertial NED, N: `-N e3` plus friction.
    pub force: Vector3<f64>,
    /// Torque, FRD body, N m: the legs' reaction to the roll and pitch
    /// torques and the friction torque about the vertical.
    pub torque: Vector3<f64>,
    /// Static friction holds the translation (`v_t = 0` and stays 0).
    pub translation_held: bool,
    /// Static friction holds the yaw (`ω_z = 0` and stays 0).
    pub yaw_held: bool,
}

/// The outcome of one substep ([`substep`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Substep {
    /// The state at the end of the substep.
    pub state: RigidBodyState,
    /// In contact with the ground at the end of the substep.
    pub on_ground: bool,
    /// The vehicle reached the ground in this substep.
    pub touchdown: Option<Touchdown>,
}

/// `F_a = m g e3 - f R e3 + F_d` (G1): gravity, thrust and the disturbance
/// force on the centre of mass, inertial NED, N.
pub fn applied_force(
    vehicle: &VehicleParams,
    r: &Matrix3<f64>,
    wrench: &Wrench,
    disturbance: &Disturbance,
) -> Vector3<f64> {
    let e3 = so3::e3::<f64>();
    e3 * (vehicle.mass() * vehicle.gravity()) - r * e3 * wrench.f + disturbance.force
}

/// Coulomb friction (G3) on a contact moving at `v` under the applied force
/// `f_t`, with the bound `limit = μ N`: the friction and whether static
/// friction holds. A velocity whose norm underflows to 0 counts as at rest.
fn coulomb<const D: usize>(
    v: &SVector<f64, D>,
    f_t: &SVector<f64, D>,
    limit: f64,
) -> (SVector<f64, D>, bool) {
    let speed = v.norm();
    if speed > 0.0 {
        // Kinetic.
        (v * (-limit / speed), false)
    } else {
        let push = f_t.norm();
        if push <= limit {
            // Static: holds whatever pushes up to μ N.
            (-f_t, true)
        } else {
            // Break-away (push > limit ≥ 0): kinetic, along the push.
            (f_t * (-limit / push), false)
        }
    }
}

/// The ground's reaction (G2)–(G4) on a vehicle in contact (state satisfying
/// (C)) under `wrench` and `disturbance`, or `None` when the normal force
/// would be negative: lift-off.
pub fn contact_wrench(
    vehicle: &VehicleParams,
    ground: &GroundParams,
    state: &RigidBodyState,
    wrench: &Wrench,
    disturbance: &Disturbance,
) -> Option<ContactWrench> {
    let f_a = applied_force(vehicle, &state.r, wrench, disturbance);
    // (G2); a NaN (overflowed command) counts as lift-off: the free step
    // then overflows and the plant rejects the command.
    let normal = f_a.z;
    if normal.is_nan() || normal < 0.0 {
        return None;
    }
    let mu_n = ground.friction() * normal;
    let v = state.velocity();
    // (G3) on the horizontal velocity.
    let (friction, translation_held) =
        coulomb(&Vector2::new(v.x, v.y), &Vector2::new(f_a.x, f_a.y), mu_n);
    // (G3) about the vertical (body z is vertical when level).
    let tau_a = wrench.tau + disturbance.torque;
    let (tau_f, yaw_held) = coulomb(
        &Vector1::new(state.omega.z),
        &Vector1::new(tau_a.z),
        mu_n * ground.yaw_friction_radius(),
    );
    // (G4)
    Some(ContactWrench {
        normal_n: normal,
        force: Vector3::new(friction.x, friction.y, -normal),
        torque: Vector3::new(-tau_a.x, -tau_a.y, tau_f.x),
        translation_held,
        yaw_held,
    })
}

/// The disturbance with the ground's force and yaw torque added, for the
/// model (6): `F_d + F_c`, `τ_d + τ_c` (the roll/pitch reaction is applied by
/// leaving those torques out, see [`contact_step`]).
pub fn with_contact(disturbance: &Disturbance, contact: &ContactWrench) -> Disturbance {
    Disturbance {
        force: disturbance.force + contact.force,
        torque: disturbance.torque + contact.torque,
    }
}

/// The level attitude `R_z(ψ)` with the heading of `r`: `ψ = atan2(R₂₁, R₁₁)`
/// (body x's heading), or body y's heading minus 90° when body x is within
/// 1e-6 rad of vertical. A level `r` is returned bit for bit.
pub fn level_keeping_yaw(r: &Matrix3<f64>) -> Matrix3<f64> {
    if is_level(r) {
        return *r;
    }
    let (c, s) = (r[(0, 0)], r[(1, 0)]);
    let psi = if c.hypot(s) > 1e-6 {
        s.atan2(c)
    } else {
        r[(1, 1)].atan2(r[(0, 1)]) - std::f64::consts::FRAC_PI_2
    };
    so3::rot_z(psi)
}

/// `r` is exactly a rotation about the vertical (third row and column `e3`).
fn is_level(r: &Matrix3<f64>) -> bool {
    r[(2, 2)] == 1.0 && r[(0, 2)] == 0.0 && r[(1, 2)] == 0.0 && r[(2, 0)] == 0.0 && r[(2, 1)] == 0.0
}

/// Tilt of the body z axis from the vertical, rad, in `[0, π]`.
pub fn tilt(r: &Matrix3<f64>) -> f64 {
    r[(0, 2)].hypot(r[(1, 2)]).atan2(r[(2, 2)])
}

/// Puts `x` on the plane in contact (C) as the impact (T) does: `ρ_z = z_g`,
/// vertical velocity removed, levelled keeping the heading, roll and pitch
/// rates removed.
pub fn set_down(ground: &GroundParams, x: &RigidBodyState) -> RigidBodyState {
    let v = x.velocity();
    let r = level_keeping_yaw(&x.r);
    // R level: (Rᵀ (v_x, v_y, 0))_z = 0 exactly.
    let v_t = Vector3::new(v.x, v.y, 0.0);
    RigidBodyState {
        rho: Vector3::new(x.rho.x, x.rho.y, ground.height()),
        r,
        nu: r.tr_mul(&v_t),
        omega: Vector3::new(0.0, 0.0, x.omega.z),
    }
}

/// The perfectly inelastic impact (T) of a vehicle that ended a substep (at
/// plant time `t_end`) below the plane: the state in contact and the report.
pub fn touch_down(
    ground: &GroundParams,
    x: &RigidBodyState,
    t_end: f64,
) -> (RigidBodyState, Touchdown) {
    let report = Touchdown {
        time_s: t_end,
        speed_m_s: x.velocity().z.max(0.0),
        tilt_rad: tilt(&x.r),
    };
    (set_down(ground, x), report)
}

/// One substep of a vehicle in contact (state `x0` satisfying (C)) under
/// the ground's reaction `contact` (from [`contact_wrench`]): see the module
/// doc, "Integration". The result satisfies (C).
pub fn contact_step(
    vehicle: &VehicleParams,
    ground: &GroundParams,
    x0: &RigidBodyState,
    wrench: &Wrench,
    disturbance: &Disturbance,
    contact: &ContactWrench,
    h: f64,
) -> RigidBodyState {
    if contact.translation_held && contact.yaw_held {
        // Static friction everywhere and N balancing the rest: nothing moves.
        return *x0;
    }
    // The legs cancel the roll and pitch torques exactly: left out.
    let w = Wrench {
        f: wrench.f,
        tau: Vector3::new(0.0, 0.0, wrench.tau.z),
    };
    let d = Disturbance {
        force: disturbance.force + contact.force,
        torque: Vector3::new(0.0, 0.0, disturbance.torque.z + contact.torque.z),
    };
    let mut x1 = rkmk4_step(vehicle, x0, &w, &d, h);
    // (C): remove the round-off of the vertical balance. R stays exactly
    // level by construction (ω along e3 throughout); the entries are reset
    // only to make that independent of the arithmetic.
    x1.rho.z = ground.height();
    x1.nu.z = 0.0;
    x1.omega.x = 0.0;
    x1.omega.y = 0.0;
    for (i, j) in [(0, 2), (1, 2), (2, 0), (2, 1)] {
        x1.r[(i, j)] = 0.0;
    }
    x1.r[(2, 2)] = 1.0;
    // Yaw: held, or stopped (not reversed) by friction within the substep.
    let w0 = x0.omega.z;
    if contact.yaw_held {
        x1.r = x0.r;
        x1.omega.z = 0.0;
    } else if w0 != 0.0 && x1.omega.z * w0 <= 0.0 {
        let t_stop = h * w0 * w0 / (w0 * w0 - x1.omega.z * w0);
        let v1 = x1.r * x1.nu;
        x1.r = x0.r * so3::rot_z(w0 * 0.5 * t_stop);
        x1.nu = x1.r.tr_mul(&v1);
        x1.omega.z = 0.0;
    }
    // Translation: held, or stopped (not reversed) by friction.
    if contact.translation_held {
        x1.rho.x = x0.rho.x;
        x1.rho.y = x0.rho.y;
        x1.nu = Vector3::zeros();
    } else {
        let v0 = x0.velocity();
        let v1 = x1.velocity();
        let s0 = v0.x * v0.x + v0.y * v0.y;
        let dot = v1.x * v0.x + v1.y * v0.y;
        if s0 > 0.0 && dot <= 0.0 {
            let half_t_stop = 0.5 * h * s0 / (s0 - dot);
            x1.rho.x = x0.rho.x + v0.x * half_t_stop;
            x1.rho.y = x0.rho.y + v0.y * half_t_stop;
            x1.nu = Vector3::zeros();
        }
    }
    x1
}

/// One substep of `h` seconds (ending at plant time `t_end`) with the ground
/// `ground`: free flight, contact, lift-off or touch-down (module doc).
/// Without a ground (`enabled = false`) it is exactly
/// [`rkmk4_step`]. `on_ground` says whether `x0` is in contact (C).
#[allow(clippy::too_many_arguments)]
pub fn substep(
    vehicle: &VehicleParams,
    ground: &GroundParams,
    x0: &RigidBodyState,
    on_ground: bool,
    wrench: &Wrench,
    disturbance: &Disturbance,
    h: f64,
    t_end: f64,
) -> Substep {
    if !ground.enabled() {
        return Substep {
            state: rkmk4_step(vehicle, x0, wrench, disturbance, h),
            on_ground: false,
            touchdown: None,
        };
    }
    if on_ground && let Some(contact) = contact_wrench(vehicle, ground, x0, wrench, disturbance) {
        return Substep {
            state: contact_step(vehicle, ground, x0, wrench, disturbance, &contact, h),
            on_ground: true,
            touchdown: None,
        };
    }
    // In the air, or lifting off: the free dynamics (6).
    let x1 = rkmk4_step(vehicle, x0, wrench, disturbance, h);
    if x1.rho.z > ground.height() {
        let (state, touchdown) = touch_down(ground, &x1, t_end);
        Substep {
            state,
            on_ground: true,
            touchdown: Some(touchdown),
        }
    } else {
        Substep {
            state: x1,
            on_ground: false,
            touchdown: None,
        }
    }
}

/// Kinetic energy `½ m |v|² + ½ ωᵀ J ω`, J.
pub fn kinetic_energy(vehicle: &VehicleParams, state: &RigidBodyState) -> f64 {
    0.5 * vehicle.mass() * state.nu.norm_squared()
        + crate::dynamics::rotational_kinetic_energy(vehicle, &state.omega)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{GroundConfig, VehicleConfig};
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    const H: f64 = 5e-4;
    const Z_G: f64 = 0.5;

    fn vehicle() -> VehicleParams {
        VehicleConfig::default()
            .validate()
            .expect("default vehicle")
    }

    fn ground_with(friction: f64) -> GroundParams {
        GroundConfig {
            enabled: true,
            height_m: Z_G,
            friction,
            ..GroundConfig::default()
        }
        .validate()
        .expect("valid ground")
    }

    fn ground() -> GroundParams {
        ground_with(0.6)
    }

    /// In contact (C): on the plane, level with yaw `psi`, inertial horizontal
    /// velocity `v`, yaw rate `omega_z`.
    fn in_contact(psi: f64, v: [f64; 2], omega_z: f64) -> RigidBodyState {
        let r = so3::rot_z(psi);
        RigidBodyState {
            rho: Vector3::new(1.0, -2.0, Z_G),
            r,
            nu: r.tr_mul(&Vector3::new(v[0], v[1], 0.0)),
            omega: Vector3::new(0.0, 0.0, omega_z),
        }
    }

    fn thrust(f: f64, tau: [f64; 3]) -> Wrench {
        Wrench {
            f,
            tau: Vector3::from(tau),
        }
    }

    fn force(f: [f64; 3]) -> Disturbance {
        Disturbance {
            force: Vector3::from(f),
            torque: Vector3::zeros(),
        }
    }

    fn satisfies_contact(x: &RigidBodyState) -> bool {
        x.rho.z == Z_G
            && is_level(&x.r)
            && x.nu.z == 0.0
            && x.velocity().z == 0.0
            && x.omega.x == 0.0
            && x.omega.y == 0.0
    }

    #[test]
    fn the_normal_force_cancels_gravity_thrust_and_a_downward_disturbance() {
        let v = vehicle();
        let mg = v.mass() * v.gravity();
        let d = force([0.0, 0.0, 0.2]);
        let c = contact_wrench(
            &v,
            &ground(),
            &in_contact(0.4, [0.0, 0.0], 0.0),
            &thrust(0.3 * mg, [0.01, -0.02, 0.0]),
            &d,
        )
        .expect("in contact");
        assert_relative_eq!(c.normal_n, 0.7 * mg + 0.2, epsilon = 1e-14);
        assert_eq!(c.force, Vector3::new(-0.0, -0.0, -c.normal_n));
        assert!(c.translation_held && c.yaw_held);
        // The legs take the roll and pitch torques.
        assert_eq!(c.torque, Vector3::new(-0.01, 0.02, -0.0));
        // Applied plus contact force: nothing left.
        let r = so3::rot_z(0.4);
        let total = applied_force(&v, &r, &thrust(0.3 * mg, [0.0; 3]), &d) + c.force;
        assert!(total.amax() < 1e-14, "{total:?}");
    }

    #[test]
    fn thrust_above_the_weight_and_the_downward_disturbance_lifts_off() {
        let v = vehicle();
        let mg = v.mass() * v.gravity();
        let x = in_contact(0.0, [0.0, 0.0], 0.0);
        let g = ground();
        let none = Disturbance::zero();
        assert!(contact_wrench(&v, &g, &x, &thrust(mg * 0.999_999, [0.0; 3]), &none).is_some());
        assert!(contact_wrench(&v, &g, &x, &thrust(mg * 1.000_001, [0.0; 3]), &none).is_none());
        // Pressed down by 0.5 N, the vehicle needs 0.5 N more to leave.
        let down = force([0.0, 0.0, 0.5]);
        assert!(contact_wrench(&v, &g, &x, &thrust(mg + 0.49, [0.0; 3]), &down).is_some());
        assert!(contact_wrench(&v, &g, &x, &thrust(mg + 0.51, [0.0; 3]), &down).is_none());
        // A NaN balance (an overflowed command) is not a contact.
        assert!(contact_wrench(&v, &g, &x, &thrust(f64::NAN, [0.0; 3]), &none).is_none());
    }

    #[test]
    fn static_friction_holds_a_push_below_mu_n_and_kinetic_friction_opposes_the_motion() {
        let v = vehicle();
        let mu_n = 0.6 * v.mass() * v.gravity();
        let g = ground();
        let rest = in_contact(1.0, [0.0, 0.0], 0.0);
        let push = |scale: f64| force([0.6 * scale * mu_n, -0.8 * scale * mu_n, 0.0]);
        let f0 = thrust(0.0, [0.0; 3]);
        // Below μN: held, friction equal and opposite.
        let c = contact_wrench(&v, &g, &rest, &f0, &push(0.99)).expect("contact");
        assert!(c.translation_held);
        assert_relative_eq!(c.force.xy(), -push(0.99).force.xy(), epsilon = 1e-15);
        // Above μN: breaks away, friction μN against the push.
        let c = contact_wrench(&v, &g, &rest, &f0, &push(1.01)).expect("contact");
        assert!(!c.translation_held);
        assert_relative_eq!(c.force.xy().norm(), mu_n, epsilon = 1e-14);
        assert_relative_eq!(
            c.force.xy().normalize(),
            Vector2::new(-0.6, 0.8),
            epsilon = 1e-14
        );
        // Sliding: μN against the velocity, whatever pushes.
        let sliding = in_contact(1.0, [3.0, 4.0], 0.0);
        let c = contact_wrench(&v, &g, &sliding, &f0, &push(0.5)).expect("contact");
        assert!(!c.translation_held);
        assert_relative_eq!(
            c.force.xy(),
            Vector2::new(-0.6, -0.8) * mu_n,
            epsilon = 1e-14
        );
        // Without friction nothing holds a push.
        let c = contact_wrench(&v, &ground_with(0.0), &rest, &f0, &push(0.01)).expect("contact");
        assert!(!c.translation_held && c.force.xy() == Vector2::zeros());
    }

    #[test]
    fn yaw_friction_holds_a_small_yaw_torque_and_brakes_a_spin() {
        let v = vehicle();
        let g = ground();
        let bound = 0.6 * v.mass() * v.gravity() * g.yaw_friction_radius();
        let none = Disturbance::zero();
        let rest = in_contact(0.0, [0.0, 0.0], 0.0);
        let c = contact_wrench(&v, &g, &rest, &thrust(0.0, [0.0, 0.0, 0.9 * bound]), &none)
            .expect("contact");
        assert!(c.yaw_held && c.torque.z == -0.9 * bound);
        let c = contact_wrench(&v, &g, &rest, &thrust(0.0, [0.0, 0.0, 1.1 * bound]), &none)
            .expect("contact");
        assert!(!c.yaw_held);
        assert_relative_eq!(c.torque.z, -bound, epsilon = 1e-15);
        let spinning = in_contact(0.0, [0.0, 0.0], -2.0);
        let c = contact_wrench(&v, &g, &spinning, &thrust(0.0, [0.0; 3]), &none).expect("contact");
        assert!(!c.yaw_held);
        assert_relative_eq!(c.torque.z, bound, epsilon = 1e-15);
    }

    #[test]
    fn a_held_contact_step_changes_nothing_at_all() {
        let v = vehicle();
        let g = ground();
        let x = in_contact(0.3, [0.0, 0.0], 0.0);
        let w = thrust(1.0, [0.02, -0.01, 0.001]);
        let d = force([0.3, 0.1, 0.2]);
        let c = contact_wrench(&v, &g, &x, &w, &d).expect("contact");
        assert!(c.translation_held && c.yaw_held);
        assert_eq!(contact_step(&v, &g, &x, &w, &d, &c, H), x);
        let out = substep(&v, &g, &x, true, &w, &d, H, 1.0);
        assert_eq!((out.state, out.on_ground, out.touchdown), (x, true, None));
    }

    #[test]
    fn kinetic_friction_decelerates_at_mu_g_and_stops_without_reversing() {
        let v = vehicle();
        let g = ground();
        let a = 0.6 * v.gravity();
        let none = Disturbance::zero();
        let w = thrust(0.0, [0.0; 3]);
        // One substep of sliding: Δv = -μ g h along the motion, exactly enough.
        let x = in_contact(0.7, [0.8, -0.6], 0.0);
        let c = contact_wrench(&v, &g, &x, &w, &none).expect("contact");
        let x1 = contact_step(&v, &g, &x, &w, &none, &c, H);
        assert!(satisfies_contact(&x1));
        let dv = x1.velocity() - x.velocity();
        assert_relative_eq!(dv, Vector3::new(-0.8, 0.6, 0.0) * (a * H), epsilon = 1e-14);
        // Slower than μ g h: stops inside the substep, at v0²/(2 μ g), at rest.
        let slow = in_contact(0.7, [0.8e-3, -0.6e-3], 0.0);
        let x1 = contact_step(&v, &g, &slow, &w, &none, &c, H);
        assert_eq!(x1.nu, Vector3::zeros());
        let travelled = x1.rho - slow.rho;
        let expected = Vector3::new(0.8, -0.6, 0.0) * (1e-6 / (2.0 * a));
        assert_relative_eq!(travelled, expected, epsilon = 1e-15);
        // A yaw spin stops the same way: no reversal.
        let spin = in_contact(0.2, [0.0, 0.0], 1e-3);
        let c = contact_wrench(&v, &g, &spin, &w, &none).expect("contact");
        let x1 = contact_step(&v, &g, &spin, &w, &none, &c, H);
        assert_eq!(x1.omega, Vector3::zeros());
        let j_z = v.inertia()[(2, 2)];
        let yaw_decel = 0.6 * v.mass() * v.gravity() * g.yaw_friction_radius() / j_z;
        let turned = so3::log(&(spin.r.transpose() * x1.r)).z;
        assert_relative_eq!(turned, 1e-6 / (2.0 * yaw_decel), epsilon = 1e-13);
        assert!(satisfies_contact(&x1));
    }

    #[test]
    fn touch_down_removes_the_vertical_velocity_levels_keeping_the_heading_and_reports_the_tilt() {
        let r = so3::rot_z(0.7) * so3::exp(&Vector3::new(0.2, 0.0, 0.0));
        let x = RigidBodyState {
            rho: Vector3::new(3.0, 4.0, Z_G + 1e-3),
            r,
            nu: r.tr_mul(&Vector3::new(1.0, -0.5, 3.0)),
            omega: Vector3::new(0.4, -0.3, 0.25),
        };
        let (x1, td) = touch_down(&ground(), &x, 1.25);
        assert!(satisfies_contact(&x1));
        assert_eq!((x1.rho.x, x1.rho.y), (3.0, 4.0));
        assert_relative_eq!(x1.velocity(), Vector3::new(1.0, -0.5, 0.0), epsilon = 1e-14);
        assert_relative_eq!(x1.r, so3::rot_z(0.7), epsilon = 1e-15);
        assert_eq!(x1.omega, Vector3::new(0.0, 0.0, 0.25));
        assert_eq!(td.time_s, 1.25);
        assert_relative_eq!(td.speed_m_s, 3.0, epsilon = 1e-14);
        assert_relative_eq!(td.tilt_rad, 0.2, epsilon = 1e-15);
    }

    #[test]
    fn levelling_keeps_the_heading_even_with_body_x_vertical() {
        for psi in [0.0, 0.4, -2.5, 3.1] {
            // Nose straight up: body x vertical; body y still gives the heading.
            let nose_up =
                so3::rot_z(psi) * so3::exp(&Vector3::new(0.0, std::f64::consts::FRAC_PI_2, 0.0));
            assert_relative_eq!(
                level_keeping_yaw(&nose_up),
                so3::rot_z(psi),
                epsilon = 1e-12
            );
            let rolled = so3::rot_z(psi) * so3::exp(&Vector3::new(1.0, 0.0, 0.0));
            assert_relative_eq!(level_keeping_yaw(&rolled), so3::rot_z(psi), epsilon = 1e-12);
            assert_relative_eq!(tilt(&rolled), 1.0, epsilon = 1e-12);
        }
        let level = so3::rot_z(0.123);
        assert_eq!(level_keeping_yaw(&level), level);
    }

    #[test]
    fn without_a_ground_a_substep_is_the_plain_rkmk4_step() {
        let v = vehicle();
        let off = GroundParams::disabled();
        let x = RigidBodyState {
            rho: Vector3::new(0.0, 0.0, 100.0),
            ..in_contact(0.3, [1.0, 2.0], 0.5)
        };
        let w = thrust(0.0, [0.01, 0.0, 0.0]);
        let d = force([0.1, 0.0, 0.0]);
        let out = substep(&v, &off, &x, true, &w, &d, H, 0.0);
        assert_eq!(out.state, rkmk4_step(&v, &x, &w, &d, H));
        assert!(!out.on_ground && out.touchdown.is_none());
    }

    fn vec3(scale: f64) -> impl Strategy<Value = Vector3<f64>> {
        (-scale..scale, -scale..scale, -scale..scale).prop_map(|(a, b, c)| Vector3::new(a, b, c))
    }

    /// A contact state; a third of the components exactly zero (held cases).
    fn contact_state() -> impl Strategy<Value = RigidBodyState> {
        let zero_or = |s: f64| prop_oneof![Just(0.0), -s..s];
        (-4.0..4.0f64, zero_or(3.0), zero_or(3.0), zero_or(5.0))
            .prop_map(|(psi, vx, vy, wz)| in_contact(psi, [vx, vy], wz))
    }

    fn command() -> impl Strategy<Value = (Wrench, Disturbance)> {
        let mg = 0.456 * 9.81;
        (0.0..1.5 * mg, vec3(0.05), vec3(2.0), vec3(0.02)).prop_map(|(f, tau, fd, td)| {
            (
                Wrench { f, tau },
                Disturbance {
                    force: fd,
                    torque: td,
                },
            )
        })
    }

    proptest! {
        #[test]
        fn friction_only_ever_removes_kinetic_energy(
            x in contact_state(), (w, d) in command(), mu in 0.0..1.5f64
        ) {
            // Same step with and without friction: the normal force does no
            // work (v_z = 0), so any difference is friction's.
            let v = vehicle();
            let (rough, smooth) = (ground_with(mu), ground_with(0.0));
            if let (Some(c), Some(c0)) = (
                contact_wrench(&v, &rough, &x, &w, &d),
                contact_wrench(&v, &smooth, &x, &w, &d),
            ) {
                let e = kinetic_energy(&v, &contact_step(&v, &rough, &x, &w, &d, &c, H));
                let e0 = kinetic_energy(&v, &contact_step(&v, &smooth, &x, &w, &d, &c0, H));
                prop_assert!(e <= e0 * (1.0 + 1e-12) + 1e-15, "{e} > {e0}");
            }
        }

        #[test]
        fn contact_never_adds_kinetic_energy(
            x in contact_state(), (w, d) in command(), mu in 0.0..1.5f64
        ) {
            // Without a horizontal force or a yaw torque nothing but the
            // ground acts along the free directions: the energy cannot grow.
            let v = vehicle();
            let g = ground_with(mu);
            let w = Wrench { tau: Vector3::new(w.tau.x, w.tau.y, 0.0), ..w };
            let d = Disturbance {
                force: Vector3::new(0.0, 0.0, d.force.z),
                torque: Vector3::new(d.torque.x, d.torque.y, 0.0),
            };
            let e_before = kinetic_energy(&v, &x);
            let out = substep(&v, &g, &x, true, &w, &d, H, 0.0);
            if out.on_ground {
                let e = kinetic_energy(&v, &out.state);
                prop_assert!(e <= e_before * (1.0 + 1e-12) + 1e-15, "{e} > {e_before}");
                prop_assert!(satisfies_contact(&out.state));
            }
        }

        #[test]
        fn the_impact_never_adds_kinetic_energy(
            rot in vec3(3.0), nu in vec3(5.0), omega in vec3(5.0), dz in 0.0..0.01f64
        ) {
            let v = vehicle();
            let x = RigidBodyState {
                rho: Vector3::new(0.3, 0.2, Z_G + dz),
                r: so3::exp(&rot),
                nu,
                omega,
            };
            let (x1, td) = touch_down(&ground(), &x, 0.0);
            prop_assert!(kinetic_energy(&v, &x1) <= kinetic_energy(&v, &x) * (1.0 + 1e-12));
            prop_assert!(satisfies_contact(&x1));
            prop_assert!(td.speed_m_s >= 0.0 && (0.0..=std::f64::consts::PI).contains(&td.tilt_rad));
            prop_assert!(so3::is_rotation(&x1.r, 1e-12));
        }

        #[test]
        fn no_substep_ends_below_the_plane(
            rot in vec3(3.0), nu in vec3(5.0), omega in vec3(5.0), above in 0.0..0.05f64,
            (w, d) in command(), f in -5.0..15.0f64, start_in_contact in any::<bool>()
        ) {
            let v = vehicle();
            let g = ground();
            let w = Wrench { f, ..w };
            let x = if start_in_contact {
                set_down(&g, &RigidBodyState { rho: Vector3::new(0.0, 0.0, Z_G), r: so3::exp(&rot), nu, omega })
            } else {
                RigidBodyState { rho: Vector3::new(0.0, 0.0, Z_G - above), r: so3::exp(&rot), nu, omega }
            };
            let out = substep(&v, &g, &x, start_in_contact, &w, &d, H, 0.0);
            prop_assert!(out.state.is_finite());
            prop_assert!(out.state.rho.z <= Z_G);
            if out.on_ground {
                prop_assert!(satisfies_contact(&out.state));
            }
            // A touch-down puts it on the ground; landing from the air is one.
            prop_assert!(out.touchdown.is_none() || out.on_ground);
            prop_assert!(start_in_contact || out.on_ground == out.touchdown.is_some());
        }
    }
}
