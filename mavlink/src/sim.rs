//! The simulator side of the HIL link (`se3-hil-sim`): the plant's truth →
//! `HIL_SENSOR` / `HIL_STATE_QUATERNION` / `HIL_GPS`, and
//! `HIL_ACTUATOR_CONTROLS` → rotor thrusts. Pure logic.
//!
//! Written separately from the driver's [`crate::convert`] and
//! [`crate::motor`] and tested against the same spec fixtures, not against
//! them: a sign, unit or axis slip shared by both ends would cancel out in
//! the closed loop and go unnoticed.
//!
//! Geodetic position (the forward direction of the driver's flat earth on
//! PX4's sphere): `lat = lat₀ + (north / R)`, `lon = lon₀ + east / (R cos lat₀)`
//! (radians), `alt = alt₀ − down`; then degE7 and mm, rounded.

use mavlink::dialects::common::{
    HIL_ACTUATOR_CONTROLS_DATA, HIL_GPS_DATA, HIL_SENSOR_DATA, HIL_STATE_QUATERNION_DATA,
    HilSensorUpdatedFlags, MavModeFlag,
};
use nalgebra::Vector3;
use se3_core::Wrench;
use se3_core::msg::VehicleTruth;
use se3_plant::Mixer;

use crate::config::{Geodetic, MavlinkParams};

/// Mean earth radius PX4 projects with, m.
const R_EARTH_M: f64 = 6_371_000.0;
/// Standard gravity for the mG fields.
const G0: f64 = 9.80665;

fn saturate_i32(x: f64) -> i32 {
    x.round().clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
}

fn saturate_i16(x: f64) -> i16 {
    x.round().clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
}

/// WGS84 position (degE7, degE7, mm AMSL up) of a local NED position around `home`.
pub fn geodetic_of_ned(home: &Geodetic, ned_m: &Vector3<f64>) -> (i32, i32, i32) {
    let lat_rad = home.lat_deg.to_radians() + ned_m.x / R_EARTH_M;
    let lon_rad =
        home.lon_deg.to_radians() + ned_m.y / (R_EARTH_M * home.lat_deg.to_radians().cos());
    let alt_m = home.alt_m - ned_m.z;
    (
        saturate_i32(lat_rad.to_degrees() * 1e7),
        saturate_i32(lon_rad.to_degrees() * 1e7),
        saturate_i32(alt_m * 1e3),
    )
}

/// NED velocity of the truth (`R ν`), m/s.
fn velocity_ned(truth: &VehicleTruth) -> Vector3<f64> {
    let r = truth.attitude.to_rotation_matrix();
    r * Vector3::from(truth.velocity_body_m_s)
}

/// `HIL_SENSOR`: the ideal IMU (specific force and body rate, FRD, SI).
pub fn hil_sensor(truth: &VehicleTruth, time_usec: u64) -> HIL_SENSOR_DATA {
    let f = truth.specific_force_body_m_s2;
    let w = truth.angular_velocity_body_rad_s;
    HIL_SENSOR_DATA {
        time_usec,
        xacc: f.x as f32,
        yacc: f.y as f32,
        zacc: f.z as f32,
        xgyro: w.x as f32,
        ygyro: w.y as f32,
        zgyro: w.z as f32,
        fields_updated: HilSensorUpdatedFlags::from_bits_truncate(0b11_1111),
        ..Default::default()
    }
}

/// `HIL_STATE_QUATERNION`: the ground truth.
pub fn hil_state(
    truth: &VehicleTruth,
    home: &Geodetic,
    time_usec: u64,
) -> HIL_STATE_QUATERNION_DATA {
    let q = truth.attitude;
    let w = truth.angular_velocity_body_rad_s;
    let (lat, lon, alt) = geodetic_of_ned(home, &Vector3::from(truth.position_m));
    let v_cm = velocity_ned(truth) * 100.0;
    let a_mg = Vector3::from(truth.specific_force_body_m_s2) * (1000.0 / G0);
    HIL_STATE_QUATERNION_DATA {
        time_usec,
        attitude_quaternion: [q.w as f32, q.x as f32, q.y as f32, q.z as f32],
        rollspeed: w.x as f32,
        pitchspeed: w.y as f32,
        yawspeed: w.z as f32,
        lat,
        lon,
        alt,
        vx: saturate_i16(v_cm.x),
        vy: saturate_i16(v_cm.y),
        vz: saturate_i16(v_cm.z),
        ind_airspeed: 0,
        true_airspeed: 0,
        xacc: saturate_i16(a_mg.x),
        yacc: saturate_i16(a_mg.y),
        zacc: saturate_i16(a_mg.z),
    }
}

/// `HIL_GPS`: a perfect 3D fix.
pub fn hil_gps(truth: &VehicleTruth, home: &Geodetic, time_usec: u64) -> HIL_GPS_DATA {
    let (lat, lon, alt) = geodetic_of_ned(home, &Vector3::from(truth.position_m));
    let v = velocity_ned(truth);
    let ground = v.xy().norm();
    let cog_deg = v.y.atan2(v.x).to_degrees().rem_euclid(360.0);
    HIL_GPS_DATA {
        time_usec,
        lat,
        lon,
        alt,
        eph: 100,
        epv: 100,
        vel: (ground * 100.0).round().clamp(0.0, 65534.0) as u16,
        vn: saturate_i16(v.x * 100.0),
        ve: saturate_i16(v.y * 100.0),
        vd: saturate_i16(v.z * 100.0),
        cog: (cog_deg * 100.0).round().clamp(0.0, 35999.0) as u16,
        fix_type: 3,
        satellites_visible: 10,
    }
}

/// The simulator's own motor model (same `[mavlink]` table as the driver).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimMotors {
    /// Channel (0-based) of PX4 quad-X rotor i.
    channels: [usize; 4],
    /// −1 for props mirrored against PX4 quad-X.
    yaw_sign: f64,
    k_f: f64,
    omega_min: f64,
    omega_max: f64,
    /// The true vehicle's geometry (the plant's `[actuator]`).
    mixer: Mixer,
}

impl SimMotors {
    pub fn new(params: &MavlinkParams, vehicle: &se3_plant::ActuatorParams) -> Self {
        Self {
            channels: params.motor.channel_of_rotor,
            yaw_sign: params.motor.yaw_sign,
            k_f: params.motor.thrust_coefficient,
            omega_min: params.motor.speed_offset,
            omega_max: params.motor.max_rotor_speed,
            mixer: Mixer::new(vehicle),
        }
    }

    /// Rotor thrusts (PX4 quad-X order) for a `HIL_ACTUATOR_CONTROLS`:
    /// disarmed → 0; else `ω = ω₀ + u (ω_max − ω₀)` for `u ∈ [0, 1]`, `f = k_f ω²`.
    pub fn thrusts(&self, m: &HIL_ACTUATOR_CONTROLS_DATA) -> [f64; 4] {
        let armed = m.mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
        let mut out = [0.0; 4];
        if armed {
            for (rotor, f) in out.iter_mut().enumerate() {
                let u = m.controls[self.channels[rotor]];
                let u = if u.is_finite() {
                    f64::from(u).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let omega = self.omega_min + u * (self.omega_max - self.omega_min);
                *f = self.k_f * omega.powi(2);
            }
        }
        out
    }

    /// The wrench of the rotor thrusts on the true vehicle.
    pub fn wrench(&self, thrusts: &[f64; 4]) -> Wrench {
        let mut w = self.mixer.wrench(thrusts);
        w.tau.z *= self.yaw_sign;
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::MavlinkConfig;
    use approx::assert_relative_eq;
    use se3_core::msg::{Quaternion, Vec3};

    const HOME: Geodetic = Geodetic {
        lat_deg: 47.397742,
        lon_deg: 8.545594,
        alt_m: 488.0,
    };

    fn level() -> VehicleTruth {
        VehicleTruth {
            attitude: Quaternion::IDENTITY,
            specific_force_body_m_s2: Vec3::new(0.0, 0.0, -9.81),
            ..Default::default()
        }
    }

    #[test]
    fn a_level_vehicle_at_rest_reads_minus_g_and_sits_at_home() {
        let s = hil_sensor(&level(), 7);
        assert_eq!((s.xacc, s.yacc, s.zacc), (0.0, 0.0, -9.81));
        assert_eq!(s.time_usec, 7);
        assert_eq!(s.fields_updated.bits() & 0x3f, 0x3f);
        let q = hil_state(&level(), &HOME, 7);
        assert_eq!(q.attitude_quaternion, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!((q.lat, q.lon, q.alt), (473_977_420, 85_455_940, 488_000));
        // −1 g on body z in mG.
        assert_eq!(q.zacc, -1000);
    }

    #[test]
    fn one_metre_up_is_a_thousand_millimetres_and_north_is_latitude() {
        let mut t = level();
        t.position_m = Vec3::new(0.0, 0.0, -1.0);
        assert_eq!(hil_state(&t, &HOME, 0).alt, 489_000);
        // 11.1195 m north: 1e-4 deg = 1000 degE7; 7.5268 m east at 47.4°: also 1000.
        t.position_m = Vec3::new(11.1195, 7.5268, 0.0);
        let q = hil_state(&t, &HOME, 0);
        assert!((q.lat - 473_978_420).abs() <= 1, "{}", q.lat);
        assert!((q.lon - 85_456_940).abs() <= 2, "{}", q.lon);
    }

    #[test]
    fn yaw_east_climbing_forward_gives_the_ned_velocity_in_centimetres() {
        let mut t = level();
        // Nose east (yaw +90°), flying forward at 2 m/s and climbing at 0.5 m/s.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        t.attitude = Quaternion {
            w: h,
            x: 0.0,
            y: 0.0,
            z: h,
        };
        t.velocity_body_m_s = Vec3::new(2.0, 0.0, -0.5);
        let q = hil_state(&t, &HOME, 0);
        assert_eq!((q.vx, q.vy, q.vz), (0, 200, -50));
        assert_relative_eq!(f64::from(q.attitude_quaternion[3]), h, epsilon = 1e-7);
        let g = hil_gps(&t, &HOME, 0);
        assert_eq!((g.vn, g.ve, g.vd, g.vel, g.cog), (0, 200, -50, 200, 9000));
        assert_eq!(g.fix_type, 3);
    }

    fn controls(us: [f32; 4], armed: bool) -> HIL_ACTUATOR_CONTROLS_DATA {
        let mut c = [0.0f32; 16];
        c[..4].copy_from_slice(&us);
        HIL_ACTUATOR_CONTROLS_DATA {
            controls: c,
            mode: if armed {
                MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
            } else {
                MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            },
            ..Default::default()
        }
    }

    fn motors(cfg: MavlinkConfig) -> SimMotors {
        let p = cfg.validate().expect("valid");
        let vehicle = se3_plant::ActuatorConfig::default()
            .validate()
            .expect("actuator");
        SimMotors::new(&p, &vehicle)
    }

    #[test]
    fn commands_become_iris_rotor_thrusts_and_disarmed_is_zero() {
        let m = motors(MavlinkConfig::default());
        // u = 0.5: ω = 100 + 500 = 600 rad/s, f = 5.84e-6 · 600² = 2.1024 N.
        let f = m.thrusts(&controls([0.5, 0.0, 1.0, f32::NAN], true));
        assert_relative_eq!(f[0], 2.1024, epsilon = 1e-9);
        assert_relative_eq!(f[1], 0.0584, epsilon = 1e-9);
        assert_relative_eq!(f[2], 7.0664, epsilon = 1e-9);
        assert_relative_eq!(f[3], 0.0584, epsilon = 1e-9);
        assert_eq!(m.thrusts(&controls([0.5; 4], false)), [0.0; 4]);
    }

    #[test]
    fn the_left_rotors_roll_right_and_the_ccw_rotors_yaw_right() {
        let m = motors(MavlinkConfig::default());
        let w = m.wrench(&[1.0, 1.2, 1.2, 1.0]);
        assert!(w.tau.x > 0.0 && w.tau.y.abs() < 1e-12, "{w:?}");
        let w = m.wrench(&[1.2, 1.2, 1.0, 1.0]);
        assert!(w.tau.z > 0.0 && w.tau.x.abs() < 1e-12, "{w:?}");
        // Channel 2 drives rotor 1 with motor_order [2, 1, 3, 4].
        let swapped = motors(MavlinkConfig {
            motor_order: [2, 1, 3, 4],
            ..MavlinkConfig::default()
        });
        let f = swapped.thrusts(&controls([0.0, 0.5, 0.0, 0.0], true));
        assert_relative_eq!(f[0], 2.1024, epsilon = 1e-9);
    }
}
