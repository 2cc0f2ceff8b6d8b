//! The actuator: X-configuration mixer with per-rotor thrust limits, a
//! saturation policy that keeps attitude authority first, and first-order
//! motor lag.
//!
//! # Geometry and numbering (PX4 "quad X")
//!
//! FRD body frame (x forward, y right, z down). The four rotors sit at
//! `(±a, ±a, 0)` with `a = l/√2` (`l` the arm length), numbered as PX4's
//! generic quadrotor X, spin direction seen from above:
//!
//! ```text
//!            x (forward)
//!      3 CW    ^    1 CCW          rotor  position     spin
//!         \    |    /              1      (+a, +a)     CCW   front right
//!          \   |   /               2      (-a, -a)     CCW   back left
//!           +--+--+---> y (right)  3      (+a, -a)     CW    front left
//!          /       \               4      (-a, +a)     CW    back right
//!         /         \
//!      2 CCW       4 CW
//! ```
//!
//! Rotor `i` produces thrust `f_i ≥ 0` along body `-z` and, by reaction to
//! its drag, a yaw torque `+c f_i` if it spins counter-clockwise (seen from
//! above its angular velocity points up, the reaction on the body points down,
//! i.e. along +z_FRD) and `-c f_i` if clockwise. With `p_i × (-f_i e3)`:
//!
//! ```text
//! f   =      f1 + f2 + f3 + f4
//! τ_x = a (-f1 + f2 + f3 - f4)      (rotors on the right lift: roll left)
//! τ_y = a ( f1 - f2 + f3 - f4)      (front rotors lift: pitch up)
//! τ_z = c ( f1 + f2 - f3 - f4)      (CCW rotors: yaw right)
//! ```
//!
//! These are PX4's quad-X mixer signs (roll, pitch, yaw scales of rotor 1:
//! -, +, +). The rows are orthogonal, so the exact inverse is
//! `f_i = f/4 + s^x_i τ_x/(4a) + s^y_i τ_y/(4a) + s^z_i τ_z/(4c)`.
//!
//! # Saturation policy (when limits are enabled)
//!
//! Each rotor's thrust must stay in `[min, max]`. Write the exact inverse as
//! `f_i = t + r_i + y_i` with the collective share `t = f/4`, the roll/pitch
//! differential `r_i` and the yaw differential `y_i`. Attitude authority comes
//! first, then collective thrust, then yaw:
//!
//! 1. if the spread `max_i r_i - min_i r_i` exceeds `max - min`, scale
//!    `(τ_x, τ_y)` down until it fits (its direction is kept);
//! 2. move `t` to the nearest value for which every `t + r_i + λ y_i` fits
//!    for some `λ ∈ [0, 1]` (collective thrust is clipped only as far as
//!    roll/pitch needs; a yaw demand that happens to help is used);
//! 3. at that `t`, take the largest such `λ` (yaw is scaled, keeping its sign).
//!
//! Steps 2–3 solve the small linear programme exactly: with the CCW pair at
//! `t + r_i + z` and the CW pair at `t + r_i - z` (`z = λ y_1`), the feasible
//! `t` form an interval computed in closed form, and so do the feasible `z`
//! at the chosen `t`. The result is the lexicographic optimum: roll/pitch,
//! then thrust, then yaw.
//!
//! Within limits nothing is touched and allocation is the exact inverse. The
//! [`SaturationReport`] says which step acted and which rotors' exact-inverse
//! demand was outside `[min, max]`. With limits disabled (the ideal actuator)
//! the commanded wrench is achieved exactly, and the rotor thrusts reported
//! are the exact inverse (possibly outside the limits, even negative).
//!
//! # Motor lag
//!
//! Each rotor's thrust follows its command through `τ_m ẋ = u - x`. Over a
//! step `h` with the command held, the exact discretisation is
//! `x ← x + (u - x)(1 - exp(-h/τ_m))`, and the exact mean thrust over the step
//! is `u + (x - u) τ_m/h (1 - exp(-h/τ_m))` ([`lag_factors`]). `τ_m = 0`
//! means no lag.

use nalgebra::Vector3;
use se3_core::Wrench;

use crate::config::ActuatorParams;

/// Sign of each rotor's thrust in `τ_x / a` (`-y_i / a`), rotors 1–4.
pub const ROLL_SIGNS: [f64; 4] = [-1.0, 1.0, 1.0, -1.0];
/// Sign of each rotor's thrust in `τ_y / a` (`x_i / a`), rotors 1–4.
pub const PITCH_SIGNS: [f64; 4] = [1.0, -1.0, 1.0, -1.0];
/// Sign of each rotor's thrust in `τ_z / c`: +1 counter-clockwise, -1 clockwise.
pub const YAW_SIGNS: [f64; 4] = [1.0, 1.0, -1.0, -1.0];

/// Rotor hub positions in the FRD body frame for arm length `l`, m, rotors 1–4.
pub fn rotor_positions(arm_length: f64) -> [Vector3<f64>; 4] {
    let a = arm_length * std::f64::consts::FRAC_1_SQRT_2;
    [
        Vector3::new(a, a, 0.0),
        Vector3::new(-a, -a, 0.0),
        Vector3::new(a, -a, 0.0),
        Vector3::new(-a, a, 0.0),
    ]
}

/// What the saturation policy had to do for one allocation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SaturationReport {
    /// Rotors whose exact-inverse thrust demand was outside `[min, max]`.
    pub rotors: [bool; 4],
    /// Step 1: `(τ_x, τ_y)` was scaled down (direction kept).
    pub roll_pitch_scaled: bool,
    /// Step 2: the collective thrust was moved to make roll/pitch fit.
    pub thrust_clipped: bool,
    /// Step 3: only a fraction of the yaw torque fitted.
    pub yaw_scaled: bool,
}

impl SaturationReport {
    /// Whether any limit acted.
    pub fn any(&self) -> bool {
        self.rotors.iter().any(|&r| r)
            || self.roll_pitch_scaled
            || self.thrust_clipped
            || self.yaw_scaled
    }
}

/// The result of [`Mixer::allocate`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Allocation {
    /// Rotor thrust commands, N, rotors 1–4 (within limits when enabled).
    pub rotor_thrusts: [f64; 4],
    /// The wrench these thrusts produce.
    pub achieved: Wrench,
    pub saturation: SaturationReport,
}

/// The X-configuration mixer (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mixer {
    /// `a = l/√2`, m.
    a: f64,
    /// Yaw moment coefficient `c`, m.
    c: f64,
    min: f64,
    max: f64,
    limits_enabled: bool,
}

impl Mixer {
    pub fn new(params: &ActuatorParams) -> Self {
        Self {
            a: params.arm_length() * std::f64::consts::FRAC_1_SQRT_2,
            c: params.yaw_moment_coefficient(),
            min: params.rotor_thrust_min(),
            max: params.rotor_thrust_max(),
            limits_enabled: params.limits_enabled(),
        }
    }

    /// Per-rotor thrust range `(min, max)`, N.
    pub fn limits(&self) -> (f64, f64) {
        (self.min, self.max)
    }

    /// Whether [`Mixer::allocate`] applies the limits.
    pub fn limits_enabled(&self) -> bool {
        self.limits_enabled
    }

    /// The wrench produced by the rotor thrusts (the mixer equations above).
    pub fn wrench(&self, rotor_thrusts: &[f64; 4]) -> Wrench {
        let t = rotor_thrusts;
        let dot = |s: &[f64; 4]| s[0] * t[0] + s[1] * t[1] + s[2] * t[2] + s[3] * t[3];
        Wrench {
            f: t[0] + t[1] + t[2] + t[3],
            tau: Vector3::new(
                self.a * dot(&ROLL_SIGNS),
                self.a * dot(&PITCH_SIGNS),
                self.c * dot(&YAW_SIGNS),
            ),
        }
    }

    /// The exact inverse of [`Mixer::wrench`], ignoring limits.
    pub fn inverse(&self, desired: &Wrench) -> [f64; 4] {
        let (t, rp, y) = self.split(desired);
        std::array::from_fn(|i| t + rp[i] + y[i])
    }

    /// Collective share, roll/pitch differentials and yaw differentials of the inverse.
    fn split(&self, w: &Wrench) -> (f64, [f64; 4], [f64; 4]) {
        let (kx, ky, kz) = (
            w.tau.x / (4.0 * self.a),
            w.tau.y / (4.0 * self.a),
            w.tau.z / (4.0 * self.c),
        );
        (
            w.f / 4.0,
            std::array::from_fn(|i| ROLL_SIGNS[i] * kx + PITCH_SIGNS[i] * ky),
            std::array::from_fn(|i| YAW_SIGNS[i] * kz),
        )
    }

    /// Rotor thrusts for `desired` under the saturation policy of the module
    /// doc. A non-finite `desired` is treated as the zero wrench. No allocation.
    pub fn allocate(&self, desired: &Wrench) -> Allocation {
        let desired = if desired.is_finite() {
            *desired
        } else {
            Wrench::zero()
        };
        let (t0, mut rp, y) = self.split(&desired);
        if !self.limits_enabled {
            return Allocation {
                rotor_thrusts: std::array::from_fn(|i| t0 + rp[i] + y[i]),
                achieved: desired,
                saturation: SaturationReport::default(),
            };
        }
        let (min, max) = (self.min, self.max);
        let demand: [f64; 4] = std::array::from_fn(|i| t0 + rp[i] + y[i]);
        let mut sat = SaturationReport {
            rotors: demand.map(|d| !(min..=max).contains(&d)),
            ..Default::default()
        };
        if !sat.rotors.iter().any(|&r| r) {
            // Within limits: the exact inverse.
            return Allocation {
                rotor_thrusts: demand,
                achieved: self.wrench(&demand),
                saturation: sat,
            };
        }
        // (1) Scale roll/pitch into the available range, keeping its direction.
        let (rp_lo, rp_hi) = min_max(&rp);
        let spread = rp_hi - rp_lo;
        if spread > max - min {
            let k = (max - min) / spread;
            rp.iter_mut().for_each(|r| *r *= k);
            sat.roll_pitch_scaled = true;
        }
        // The CCW pair (yaw sign +1) must satisfy t + z ∈ [a_lo, a_hi], the CW
        // pair t - z ∈ [b_lo, b_hi], with the yaw share z between 0 and Y.
        let yaw = y[0];
        let (a_lo, a_hi) = (min - rp[0].min(rp[1]), max - rp[0].max(rp[1]));
        let (b_lo, b_hi) = (min - rp[2].min(rp[3]), max - rp[2].max(rp[3]));
        let (z_lo, z_hi) = (yaw.min(0.0), yaw.max(0.0));
        // (2) The collective share nearest to t0 for which some yaw share in
        // [z_lo, z_hi] fits (no `clamp`: the interval may be empty by an ulp).
        let t_lo = (0.5 * (a_lo + b_lo)).max(a_lo - z_hi).max(b_lo + z_lo);
        let t_hi = (0.5 * (a_hi + b_hi)).min(b_hi + z_hi).min(a_hi - z_lo);
        let t = t0.max(t_lo).min(t_hi);
        sat.thrust_clipped = t != t0;
        // (3) The yaw share nearest to Y that fits at this collective share.
        let (zf_lo, zf_hi) = (
            (a_lo - t).max(t - b_hi).max(z_lo),
            (a_hi - t).min(t - b_lo).min(z_hi),
        );
        let z = yaw.max(zf_lo).min(zf_hi);
        sat.yaw_scaled = z != yaw;
        let rotor_thrusts: [f64; 4] =
            std::array::from_fn(|i| (t + rp[i] + YAW_SIGNS[i] * z).max(min).min(max));
        Allocation {
            rotor_thrusts,
            achieved: self.wrench(&rotor_thrusts),
            saturation: sat,
        }
    }
}

fn min_max(v: &[f64; 4]) -> (f64, f64) {
    v.iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
            (lo.min(x), hi.max(x))
        })
}

/// Motor-lag factors for a step `h` and time constant `tau_m` (s):
/// `(α, β)` with `x(h) = x + (u - x) α` (exact discretisation of
/// `τ_m ẋ = u - x`) and mean thrust over the step `u + (x - u) β`,
/// `α = 1 - exp(-h/τ_m)`, `β = τ_m/h · α`. No lag (`tau_m = 0`): `(1, 0)`.
pub fn lag_factors(h: f64, tau_m: f64) -> (f64, f64) {
    if tau_m > 0.0 && h > 0.0 {
        let alpha = -(-h / tau_m).exp_m1();
        (alpha, tau_m / h * alpha)
    } else {
        (1.0, 0.0)
    }
}

/// One exact motor-lag step for the four rotors: returns the mean thrusts over
/// the step and updates `thrusts` to their values at its end.
pub fn lag_step(
    thrusts: &mut [f64; 4],
    commands: &[f64; 4],
    (alpha, beta): (f64, f64),
) -> [f64; 4] {
    let mean = std::array::from_fn(|i| commands[i] + (thrusts[i] - commands[i]) * beta);
    for (x, u) in thrusts.iter_mut().zip(commands) {
        *x += (u - *x) * alpha;
    }
    mean
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ActuatorConfig;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    const MIN: f64 = 0.1;
    const MAX: f64 = 2.5;

    fn mixer() -> Mixer {
        let cfg = ActuatorConfig {
            rotor_thrust_min_n: MIN,
            rotor_thrust_max_n: MAX,
            limits_enabled: true,
            ..ActuatorConfig::ar_drone_2()
        };
        Mixer::new(&cfg.validate().expect("valid"))
    }

    fn wrench(f: f64, tx: f64, ty: f64, tz: f64) -> Wrench {
        Wrench {
            f,
            tau: Vector3::new(tx, ty, tz),
        }
    }

    fn assert_within_limits(a: &Allocation) {
        for &t in &a.rotor_thrusts {
            assert!(
                (MIN..=MAX).contains(&t),
                "rotor thrust {t} outside [{MIN}, {MAX}]"
            );
        }
    }

    /// Roll/pitch of `achieved` is a non-negative multiple of that of `desired`.
    fn assert_roll_pitch_direction_kept(desired: &Wrench, achieved: &Wrench) {
        let (d, a) = (desired.tau.xy(), achieved.tau.xy());
        let cross = d.x * a.y - d.y * a.x;
        assert!(
            cross.abs() <= 1e-12 * (1.0 + d.norm() * a.norm()),
            "direction changed: {d:?} -> {a:?}"
        );
        assert!(d.dot(&a) >= -1e-15, "direction reversed: {d:?} -> {a:?}");
    }

    #[test]
    fn mixer_matches_the_cross_products_of_the_rotor_positions() {
        let m = mixer();
        let l = ActuatorConfig::ar_drone_2().arm_length_m;
        let thrusts = [0.3, 0.9, 1.4, 2.0];
        let w = m.wrench(&thrusts);
        let mut tau = Vector3::zeros();
        for (i, p) in rotor_positions(l).iter().enumerate() {
            // Force along body -z, plus the reaction yaw torque of the spin direction.
            tau += p.cross(&Vector3::new(0.0, 0.0, -thrusts[i]));
            tau.z += YAW_SIGNS[i] * 0.016 * thrusts[i];
        }
        assert_relative_eq!(w.tau, tau, epsilon = 1e-15);
        assert_relative_eq!(w.f, 4.6, epsilon = 1e-15);
        // Front-right rotor alone: roll left (negative), pitch up, yaw right (CCW).
        let w1 = m.wrench(&[1.0, 0.0, 0.0, 0.0]);
        assert!(w1.tau.x < 0.0 && w1.tau.y > 0.0 && w1.tau.z > 0.0);
    }

    proptest! {
        #[test]
        fn allocation_inverts_the_mixer_within_limits(
            t in prop::array::uniform4(MIN + 1e-9..MAX - 1e-9)
        ) {
            let m = mixer();
            let desired = m.wrench(&t);
            let a = m.allocate(&desired);
            prop_assert!(!a.saturation.any(), "{:?}", a.saturation);
            for i in 0..4 {
                prop_assert!((a.rotor_thrusts[i] - t[i]).abs() < 1e-12, "{:?} vs {:?}", a.rotor_thrusts, t);
            }
            assert_relative_eq!(a.achieved.f, desired.f, epsilon = 1e-12);
            assert_relative_eq!(a.achieved.tau, desired.tau, epsilon = 1e-12);
        }

        #[test]
        fn allocation_always_respects_limits_and_reports_what_it_achieved(
            f in -5.0..20.0f64, tx in -1.0..1.0f64, ty in -1.0..1.0f64, tz in -0.2..0.2f64
        ) {
            let m = mixer();
            let desired = wrench(f, tx, ty, tz);
            let a = m.allocate(&desired);
            assert_within_limits(&a);
            let w = m.wrench(&a.rotor_thrusts);
            prop_assert_eq!(a.achieved, w);
            assert_roll_pitch_direction_kept(&desired, &a.achieved);
            // Yaw keeps its sign and never grows.
            prop_assert!(a.achieved.tau.z * tz >= -1e-15 && a.achieved.tau.z.abs() <= tz.abs() + 1e-12);
            // If roll/pitch fits on its own it is achieved exactly.
            let r = (tx - ty).abs().max((tx + ty).abs()) / (4.0 * m.a);
            if 2.0 * r <= MAX - MIN - 1e-9 {
                prop_assert!(!a.saturation.roll_pitch_scaled);
                assert_relative_eq!(a.achieved.tau.xy(), desired.tau.xy(), epsilon = 1e-12);
            }
            // Any unreported change is round-off.
            if !a.saturation.any() {
                assert_relative_eq!(a.achieved.f, f, epsilon = 1e-12);
                assert_relative_eq!(a.achieved.tau, desired.tau, epsilon = 1e-12);
            }
        }
    }

    #[test]
    fn a_roll_pitch_demand_too_large_is_scaled_keeping_its_direction() {
        let m = mixer();
        let desired = wrench(4.0, 0.6, -0.3, 0.05);
        let a = m.allocate(&desired);
        assert!(
            a.saturation.roll_pitch_scaled
                && a.saturation.yaw_scaled
                && !a.saturation.thrust_clipped
        );
        assert_within_limits(&a);
        assert_roll_pitch_direction_kept(&desired, &a.achieved);
        // The full range is used: the two extreme rotors sit on the limits.
        let (lo, hi) = min_max(&a.rotor_thrusts);
        assert_relative_eq!(lo, MIN, epsilon = 1e-12);
        assert_relative_eq!(hi, MAX, epsilon = 1e-12);
        // The largest achievable roll/pitch: spread (MAX - MIN) across the diagonal.
        let expected_scale = (MAX - MIN) / (2.0 * 0.9 / (4.0 * m.a));
        assert_relative_eq!(a.achieved.tau.x, 0.6 * expected_scale, epsilon = 1e-12);
        // Thrust is kept; the CCW pair is pinned at (MIN, MAX), so yaw can only
        // lower the CW pair: the scaled differentials are (-1.2, 1.2, 0.4, -0.4) N
        // around 1 N, leaving a yaw share of 0.3 N (the CW rotor 3 at 1.1 N).
        assert_relative_eq!(a.achieved.f, 4.0, epsilon = 1e-12);
        assert_relative_eq!(a.achieved.tau.z, 0.016 * 4.0 * 0.3, epsilon = 1e-12);
    }

    #[test]
    fn roll_pitch_has_priority_over_collective_thrust() {
        let m = mixer();
        // Full thrust requested plus a modest roll: thrust gives way, roll is exact.
        let desired = wrench(4.0 * MAX, 0.05, 0.0, 0.0);
        let a = m.allocate(&desired);
        assert!(a.saturation.thrust_clipped && !a.saturation.roll_pitch_scaled);
        assert_within_limits(&a);
        assert_relative_eq!(a.achieved.tau.x, 0.05, epsilon = 1e-14);
        assert!(a.achieved.f < desired.f);
        // The rotors that roll needs at the top are there; only two rotors saturate in demand.
        assert_eq!(a.saturation.rotors, [false, true, true, false]);
        // Zero thrust with a roll request: the collective rises to make room.
        let a = m.allocate(&wrench(0.0, -0.05, 0.02, 0.0));
        assert!(a.saturation.thrust_clipped && a.achieved.f > 4.0 * MIN);
        assert_relative_eq!(
            a.achieved.tau.xy(),
            Vector3::new(-0.05, 0.02, 0.0).xy(),
            epsilon = 1e-14
        );
    }

    #[test]
    fn collective_thrust_has_priority_over_yaw() {
        let m = mixer();
        // Near-full thrust leaves almost no room for yaw: yaw shrinks, thrust is exact.
        let desired = wrench(4.0 * MAX - 0.2, 0.0, 0.0, 0.05);
        let a = m.allocate(&desired);
        assert!(a.saturation.yaw_scaled && !a.saturation.thrust_clipped);
        assert_within_limits(&a);
        assert_relative_eq!(a.achieved.f, desired.f, epsilon = 1e-12);
        // The yaw differential can only add 0.05 N to the two CCW rotors.
        assert_relative_eq!(a.achieved.tau.z, 0.016 * 4.0 * 0.05, epsilon = 1e-12);
        assert!(a.achieved.tau.z > 0.0 && a.achieved.tau.z < 0.05);
        // Yaw in the other sense saturates against the floor at low thrust.
        let a = m.allocate(&wrench(4.0 * MIN + 0.1, 0.0, 0.0, -0.05));
        assert!(a.saturation.yaw_scaled);
        assert_relative_eq!(a.achieved.tau.z, -0.016 * 4.0 * 0.025, epsilon = 1e-12);
        assert_relative_eq!(a.achieved.f, 4.0 * MIN + 0.1, epsilon = 1e-12);
    }

    #[test]
    fn non_finite_demands_become_the_zero_wrench() {
        let m = mixer();
        let a = m.allocate(&wrench(f64::NAN, 0.0, 0.0, 0.0));
        assert_eq!(a.rotor_thrusts, [MIN; 4]);
        assert!(a.saturation.thrust_clipped);
        let ideal = Mixer::new(&ActuatorConfig::default().validate().expect("valid"));
        let a = ideal.allocate(&wrench(1.0, f64::INFINITY, 0.0, 0.0));
        assert_eq!(a.achieved, Wrench::zero());
    }

    #[test]
    fn the_ideal_actuator_passes_any_wrench_through() {
        let m = Mixer::new(&ActuatorConfig::default().validate().expect("valid"));
        let desired = wrench(50.0, 0.3, -0.4, 2.0);
        let a = m.allocate(&desired);
        assert_eq!(a.achieved, desired);
        assert!(!a.saturation.any());
        let w = m.wrench(&a.rotor_thrusts);
        assert_relative_eq!(w.tau, desired.tau, epsilon = 1e-12);
        // The yaw demand needs a negative thrust on the CW rotors: reported as is.
        assert!(a.rotor_thrusts[2] < 0.0);
    }

    #[test]
    fn motor_lag_steps_follow_the_exponential() {
        let tau_m = 0.03;
        let h = 0.002;
        let factors = lag_factors(h, tau_m);
        let mut x = [0.0; 4];
        let u = [1.0, 2.0, 0.5, 0.0];
        for k in 1..=100 {
            let mean = lag_step(&mut x, &u, factors);
            let t = k as f64 * h;
            for i in 0..4 {
                let expected = u[i] * (1.0 - (-t / tau_m).exp());
                assert_relative_eq!(x[i], expected, epsilon = 1e-13);
                // The mean over the step is the integral of the exponential over it.
                let integral = u[i] * (h - tau_m * ((-(t - h) / tau_m).exp() - (-t / tau_m).exp()));
                assert_relative_eq!(mean[i] * h, integral, epsilon = 1e-15);
            }
        }
        assert_eq!(lag_factors(h, 0.0), (1.0, 0.0));
    }
}
