//! The motor model: the stack's wrench → per-rotor thrust → rotor speed →
//! normalised `HIL_ACTUATOR_CONTROLS` command per channel, and back.
//!
//! 1. Mixing: [`se3_plant::Mixer`] (PX4 quad-X, rotors 1 front-right CCW,
//!    2 back-left CCW, 3 front-left CW, 4 back-right CW) allocates the wrench
//!    with the plant's saturation policy (roll/pitch, then thrust, then yaw)
//!    into the thrust range the motors can give,
//!    `[k_f ω₀², k_f ω_max²]`. Reusing the simulator crate's mixer keeps one
//!    implementation of the geometry and of the saturation policy; the cost is
//!    that the driver links the plant library (pure code, no I/O). A vehicle
//!    whose props are all reversed (`spin` mirrored) is mixed with `−τ_z`.
//! 2. Rotor speed: `f = k_f ω²` ⇒ `ω = √(f / k_f)`.
//! 3. Command (Gazebo's motor model): `ω = u (ω_max − ω₀) + ω₀` ⇒
//!    `u = (ω − ω₀)/(ω_max − ω₀)`, clamped to `[0, 1]`.
//! 4. Channel: rotor `i` goes to channel `motor_order[i]`; unused channels are 0.

use nalgebra::Vector3;
use se3_core::Wrench;
use se3_plant::{Allocation, Mixer};

use crate::config::{MavlinkParams, MotorParams};

/// Number of channels in `HIL_ACTUATOR_CONTROLS.controls`.
pub const CHANNELS: usize = 16;

/// The driver's motor model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotorModel {
    mixer: Mixer,
    p: MotorParams,
}

impl MotorModel {
    pub fn new(params: &MavlinkParams) -> Self {
        Self {
            mixer: Mixer::new(&params.actuator),
            p: params.motor,
        }
    }

    pub fn params(&self) -> &MotorParams {
        &self.p
    }

    /// Step 1: per-rotor thrusts (PX4 quad-X order) for `desired`, within the motors' range.
    pub fn allocate(&self, desired: &Wrench) -> Allocation {
        let w = Wrench {
            f: desired.f,
            tau: Vector3::new(
                desired.tau.x,
                desired.tau.y,
                self.p.yaw_sign * desired.tau.z,
            ),
        };
        let mut a = self.mixer.allocate(&w);
        a.achieved.tau.z *= self.p.yaw_sign;
        a
    }

    /// Step 2: `ω = √(f / k_f)`, rad/s (0 for `f ≤ 0`).
    pub fn rotor_speed(&self, thrust_n: f64) -> f64 {
        if thrust_n > 0.0 {
            (thrust_n / self.p.thrust_coefficient).sqrt()
        } else {
            0.0
        }
    }

    /// Step 3: `u = (ω − ω₀)/(ω_max − ω₀)` clamped to `[0, 1]` (NaN → 0).
    pub fn command_of_speed(&self, omega: f64) -> f64 {
        let u = (omega - self.p.speed_offset) / self.p.speed_scale();
        if u.is_nan() { 0.0 } else { u.clamp(0.0, 1.0) }
    }

    /// Steps 1–4: the `controls` array for `desired`, and the allocation behind it.
    pub fn controls(&self, desired: &Wrench) -> ([f32; CHANNELS], Allocation) {
        let a = self.allocate(desired);
        let mut controls = [0.0f32; CHANNELS];
        for (i, &f) in a.rotor_thrusts.iter().enumerate() {
            controls[self.p.channel_of_rotor[i]] =
                self.command_of_speed(self.rotor_speed(f)) as f32;
        }
        (controls, a)
    }

    /// The inverse (what a simulator with this motor model does): rotor thrusts,
    /// PX4 quad-X order, of a `controls` array; all zero when not armed.
    pub fn rotor_thrusts_of_controls(&self, controls: &[f32; CHANNELS], armed: bool) -> [f64; 4] {
        std::array::from_fn(|i| {
            if !armed {
                return 0.0;
            }
            let u = f64::from(controls[self.p.channel_of_rotor[i]]);
            let u = if u.is_nan() { 0.0 } else { u.clamp(0.0, 1.0) };
            let omega = u * self.p.speed_scale() + self.p.speed_offset;
            self.p.thrust_coefficient * omega * omega
        })
    }

    /// The wrench those rotor thrusts produce on the vehicle.
    pub fn wrench_of_thrusts(&self, thrusts: &[f64; 4]) -> Wrench {
        let mut w = self.mixer.wrench(thrusts);
        w.tau.z *= self.p.yaw_sign;
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{MavlinkConfig, Spin};
    use approx::assert_relative_eq;

    fn model(cfg: MavlinkConfig) -> MotorModel {
        MotorModel::new(&cfg.validate().expect("valid"))
    }

    fn wrench(f: f64, tx: f64, ty: f64, tz: f64) -> Wrench {
        Wrench {
            f,
            tau: Vector3::new(tx, ty, tz),
        }
    }

    #[test]
    fn hover_thrust_gives_the_iris_hover_command() {
        let m = model(MavlinkConfig::default());
        // m g = 0.456 · 9.81 = 4.473 N: 1.118 N per rotor, ω = √(1.118 / 5.84e-6) = 437.6 rad/s,
        // u = (437.6 − 100) / 1000 = 0.3376.
        let (c, _) = m.controls(&wrench(0.456 * 9.81, 0.0, 0.0, 0.0));
        for &u in &c[..4] {
            assert_relative_eq!(f64::from(u), 0.33760, epsilon = 1e-4);
        }
        assert!(c[4..].iter().all(|&u| u == 0.0));
    }

    #[test]
    fn wrench_to_controls_and_back_is_the_identity_within_limits() {
        let m = model(MavlinkConfig::default());
        for w in [
            wrench(4.5, 0.0, 0.0, 0.0),
            wrench(6.0, 0.05, -0.03, 0.01),
            wrench(3.0, -0.05, 0.05, -0.005),
        ] {
            let (c, a) = m.controls(&w);
            assert!(!a.saturation.any(), "{w:?}: {:?}", a.saturation);
            let back = m.wrench_of_thrusts(&m.rotor_thrusts_of_controls(&c, true));
            // f32 commands: about 1e-7 relative.
            assert_relative_eq!(back.f, w.f, epsilon = 1e-5);
            assert_relative_eq!(back.tau, w.tau, epsilon = 1e-5);
        }
    }

    #[test]
    fn a_positive_roll_torque_raises_the_left_rotors() {
        // Roll right (τ_x > 0) needs lift on the left: rotors 2 (back left) and 3 (front left).
        let m = model(MavlinkConfig::default());
        let (c, _) = m.controls(&wrench(4.5, 0.05, 0.0, 0.0));
        assert!(c[1] > c[0] && c[2] > c[3], "{c:?}");
        assert_relative_eq!(c[1], c[2], epsilon = 1e-6);
        // Pitch up (τ_y > 0): front rotors 1 and 3.
        let (c, _) = m.controls(&wrench(4.5, 0.0, 0.05, 0.0));
        assert!(c[0] > c[1] && c[2] > c[3], "{c:?}");
        // Yaw right (τ_z > 0): the CCW rotors 1 and 2.
        let (c, _) = m.controls(&wrench(4.5, 0.0, 0.0, 0.01));
        assert!(c[0] > c[2] && c[1] > c[3], "{c:?}");
        // Mirrored props: yaw right needs the (now CCW) rotors 3 and 4.
        let mirrored = model(MavlinkConfig {
            spin: [Spin::Cw, Spin::Cw, Spin::Ccw, Spin::Ccw],
            ..MavlinkConfig::default()
        });
        let (c, _) = mirrored.controls(&wrench(4.5, 0.0, 0.0, 0.01));
        assert!(c[2] > c[0] && c[3] > c[1], "{c:?}");
    }

    #[test]
    fn motor_order_routes_rotors_to_channels() {
        let m = model(MavlinkConfig {
            motor_order: [5, 3, 1, 8],
            ..MavlinkConfig::default()
        });
        let (c, _) = m.controls(&wrench(4.5, 0.05, 0.0, 0.0));
        let plain = model(MavlinkConfig::default())
            .controls(&wrench(4.5, 0.05, 0.0, 0.0))
            .0;
        assert_eq!(
            [c[4], c[2], c[0], c[7]],
            [plain[0], plain[1], plain[2], plain[3]]
        );
        assert_eq!(c.iter().filter(|&&u| u != 0.0).count(), 4);
    }

    #[test]
    fn commands_stay_in_zero_to_one_and_disarmed_means_no_thrust() {
        let m = model(MavlinkConfig::default());
        let (c, a) = m.controls(&wrench(100.0, 0.0, 0.0, 0.0));
        assert!(a.saturation.thrust_clipped);
        assert!(c[..4].iter().all(|&u| u == 1.0));
        let (c, _) = m.controls(&wrench(0.0, 0.0, 0.0, 0.0));
        assert!(c[..4].iter().all(|&u| u == 0.0));
        let (c, _) = m.controls(&wrench(f64::NAN, 0.0, 0.0, 0.0));
        assert!(c.iter().all(|u| u.is_finite() && (0.0..=1.0).contains(u)));
        assert_eq!(
            m.rotor_thrusts_of_controls(&[0.5; CHANNELS], false),
            [0.0; 4]
        );
        // Armed at zero command: the idle floor k_f ω₀².
        let idle = m.rotor_thrusts_of_controls(&[0.0; CHANNELS], true);
        assert_relative_eq!(idle[0], 5.84e-6 * 100.0 * 100.0, epsilon = 1e-12);
    }
}
