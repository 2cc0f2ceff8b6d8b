//! HIL messages → the stack's contract types (the driver's side). Units and
//! frames from MAVLink's `common.xml` (mavlink 0.21.0) and from how PX4's
//! `SimulatorMavlink` reads them:
//!
//! | message | field | MAVLink unit, frame | contract |
//! |---|---|---|---|
//! | `HIL_SENSOR` | `xacc..zacc` | m/s², body FRD, specific force (≈ (0, 0, −g) level at rest) | `ImuSample.accel_m_s2` as is |
//! | `HIL_SENSOR` | `xgyro..zgyro` | rad/s, body FRD | `ImuSample.gyro_rad_s` as is |
//! | any | `time_usec` | µs (since boot or UNIX epoch) | ns, mapped by `DeviceClock` |
//! | `HIL_STATE_QUATERNION` | `attitude_quaternion` | `[w, x, y, z]`, body FRD → NED | `Quaternion {w, x, y, z}` (same convention) |
//! | `HIL_STATE_QUATERNION` | `rollspeed..yawspeed` | rad/s, body FRD | truth ω |
//! | `HIL_STATE_QUATERNION`, `HIL_GPS` | `lat`, `lon` | degE7 (WGS84) | local NED m, flat earth around the origin |
//! | `HIL_STATE_QUATERNION`, `HIL_GPS` | `alt` | mm, AMSL, **up** | NED z = −(alt − alt₀) |
//! | `HIL_STATE_QUATERNION` | `vx, vy, vz` | cm/s, NED (north, east, down) | truth ν = Rᵀ v |
//! | `HIL_GPS` | `vn, ve, vd` | cm/s, NED | (not used: fixes carry position only) |
//!
//! The local frame is flat earth on a sphere of radius [`EARTH_RADIUS_M`]
//! (PX4's `CONSTANTS_RADIUS_OF_EARTH`): `north = Δlat R`,
//! `east = Δlon R cos lat₀`. Over a flight area of a few hundred metres the
//! error against a geodesic is far below the 1e-7 deg (≈ 1.1 cm) resolution
//! of the messages.

use mavlink::dialects::common::{
    HIL_GPS_DATA, HIL_SENSOR_DATA, HIL_STATE_QUATERNION_DATA, HilSensorUpdatedFlags,
};
use nalgebra::{UnitQuaternion, Vector3};

use crate::config::Geodetic;

/// PX4's earth radius for its local projections, m.
pub const EARTH_RADIUS_M: f64 = 6_371_000.0;

/// A HIL message whose content cannot be used.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum ConvertError {
    #[error("{0} is not finite")]
    NotFinite(&'static str),
    #[error("HIL_SENSOR does not flag accelerometer and gyro as updated (fields_updated {0:#x})")]
    NotImu(u32),
    #[error("HIL_STATE_QUATERNION.attitude_quaternion has norm {0}, not 1")]
    NotUnit(f64),
    #[error("HIL_GPS has no 3D fix (fix_type {0})")]
    NoFix(u8),
    #[error("time_usec {0} µs is too large")]
    Time(u64),
}

/// The accelerometer and gyro flags of `HIL_SENSOR.fields_updated`.
pub fn imu_flags() -> HilSensorUpdatedFlags {
    HilSensorUpdatedFlags::HIL_SENSOR_UPDATED_XACC
        | HilSensorUpdatedFlags::HIL_SENSOR_UPDATED_YACC
        | HilSensorUpdatedFlags::HIL_SENSOR_UPDATED_ZACC
        | HilSensorUpdatedFlags::HIL_SENSOR_UPDATED_XGYRO
        | HilSensorUpdatedFlags::HIL_SENSOR_UPDATED_YGYRO
        | HilSensorUpdatedFlags::HIL_SENSOR_UPDATED_ZGYRO
}

/// Device time of a message, ns.
pub fn device_ns(time_usec: u64) -> Result<u64, ConvertError> {
    time_usec
        .checked_mul(1000)
        .ok_or(ConvertError::Time(time_usec))
}

fn vec3(field: &'static str, x: f32, y: f32, z: f32) -> Result<Vector3<f64>, ConvertError> {
    let v = Vector3::new(f64::from(x), f64::from(y), f64::from(z));
    if v.iter().all(|c| c.is_finite()) {
        Ok(v)
    } else {
        Err(ConvertError::NotFinite(field))
    }
}

/// One IMU sample of `HIL_SENSOR`, body FRD.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuReading {
    pub time_usec: u64,
    /// Angular velocity, rad/s.
    pub gyro_rad_s: Vector3<f64>,
    /// Specific force, m/s².
    pub accel_m_s2: Vector3<f64>,
}

/// `HIL_SENSOR` → gyro and accelerometer (both body FRD, SI: no conversion).
pub fn imu_from_hil_sensor(m: &HIL_SENSOR_DATA) -> Result<ImuReading, ConvertError> {
    if !m.fields_updated.contains(imu_flags()) {
        return Err(ConvertError::NotImu(m.fields_updated.bits()));
    }
    device_ns(m.time_usec)?;
    Ok(ImuReading {
        time_usec: m.time_usec,
        gyro_rad_s: vec3("HIL_SENSOR.xgyro..zgyro", m.xgyro, m.ygyro, m.zgyro)?,
        accel_m_s2: vec3("HIL_SENSOR.xacc..zacc", m.xacc, m.yacc, m.zacc)?,
    })
}

/// Local NED position of a WGS84 position (degE7, degE7, mm AMSL up) around `origin`
/// (flat earth, see the module doc).
pub fn ned_from_geodetic(origin: &Geodetic, lat_e7: i32, lon_e7: i32, alt_mm: i32) -> Vector3<f64> {
    let lat = f64::from(lat_e7) * 1e-7;
    let lon = f64::from(lon_e7) * 1e-7;
    // Wrap the longitude difference into [-180, 180) deg.
    let dlon = (lon - origin.lon_deg + 540.0).rem_euclid(360.0) - 180.0;
    let north = (lat - origin.lat_deg).to_radians() * EARTH_RADIUS_M;
    let east = dlon.to_radians() * EARTH_RADIUS_M * origin.lat_deg.to_radians().cos();
    let down = -(f64::from(alt_mm) * 1e-3 - origin.alt_m);
    Vector3::new(north, east, down)
}

/// The geodetic position of a message, for a `first_fix` origin.
pub fn geodetic(lat_e7: i32, lon_e7: i32, alt_mm: i32) -> Geodetic {
    Geodetic {
        lat_deg: f64::from(lat_e7) * 1e-7,
        lon_deg: f64::from(lon_e7) * 1e-7,
        alt_m: f64::from(alt_mm) * 1e-3,
    }
}

/// `HIL_STATE_QUATERNION` in SI, with the position still geodetic.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StateReading {
    pub time_usec: u64,
    /// Body FRD → NED.
    pub attitude: UnitQuaternion<f64>,
    /// Body FRD, rad/s.
    pub omega_body_rad_s: Vector3<f64>,
    pub lat_e7: i32,
    pub lon_e7: i32,
    pub alt_mm: i32,
    /// NED, m/s.
    pub velocity_ned_m_s: Vector3<f64>,
}

/// Quaternions further than this from unit norm are refused (f32 rounding is ~1e-7).
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// `HIL_STATE_QUATERNION` → attitude, body rates, NED velocity (cm/s → m/s).
pub fn state_from_hil(m: &HIL_STATE_QUATERNION_DATA) -> Result<StateReading, ConvertError> {
    device_ns(m.time_usec)?;
    let [w, x, y, z] = m.attitude_quaternion.map(f64::from);
    let q = nalgebra::Quaternion::new(w, x, y, z);
    if !q.coords.iter().all(|c| c.is_finite()) {
        return Err(ConvertError::NotFinite(
            "HIL_STATE_QUATERNION.attitude_quaternion",
        ));
    }
    let norm = q.norm();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(ConvertError::NotUnit(norm));
    }
    Ok(StateReading {
        time_usec: m.time_usec,
        attitude: UnitQuaternion::from_quaternion(q),
        omega_body_rad_s: vec3(
            "HIL_STATE_QUATERNION.rollspeed..yawspeed",
            m.rollspeed,
            m.pitchspeed,
            m.yawspeed,
        )?,
        lat_e7: m.lat,
        lon_e7: m.lon,
        alt_mm: m.alt,
        velocity_ned_m_s: Vector3::new(f64::from(m.vx), f64::from(m.vy), f64::from(m.vz)) * 0.01,
    })
}

/// `HIL_GPS` with a 3D fix.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GpsReading {
    pub time_usec: u64,
    pub lat_e7: i32,
    pub lon_e7: i32,
    pub alt_mm: i32,
    /// NED, m/s.
    pub velocity_ned_m_s: Vector3<f64>,
}

/// `HIL_GPS` → position (still geodetic) and NED velocity; refuses fixes below 3D.
pub fn gps_from_hil(m: &HIL_GPS_DATA) -> Result<GpsReading, ConvertError> {
    device_ns(m.time_usec)?;
    if m.fix_type < 3 {
        return Err(ConvertError::NoFix(m.fix_type));
    }
    Ok(GpsReading {
        time_usec: m.time_usec,
        lat_e7: m.lat,
        lon_e7: m.lon,
        alt_mm: m.alt,
        velocity_ned_m_s: Vector3::new(f64::from(m.vn), f64::from(m.ve), f64::from(m.vd)) * 0.01,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    const HOME: Geodetic = Geodetic {
        lat_deg: 47.397742,
        lon_deg: 8.545594,
        alt_m: 488.0,
    };

    fn e7(deg: f64) -> i32 {
        (deg * 1e7).round() as i32
    }

    #[test]
    fn level_hover_reads_minus_g_on_body_z() {
        let m = HIL_SENSOR_DATA {
            time_usec: 1_000_000,
            zacc: -9.81,
            xgyro: 0.1,
            fields_updated: imu_flags(),
            ..Default::default()
        };
        let r = imu_from_hil_sensor(&m).expect("valid");
        assert_relative_eq!(r.accel_m_s2, Vector3::new(0.0, 0.0, -9.81), epsilon = 1e-6);
        assert_relative_eq!(r.gyro_rad_s, Vector3::new(0.1, 0.0, 0.0), epsilon = 1e-7);
    }

    #[test]
    fn a_nan_or_a_sensor_without_imu_flags_is_refused() {
        let mut m = HIL_SENSOR_DATA {
            zacc: f32::NAN,
            fields_updated: imu_flags(),
            ..Default::default()
        };
        assert!(matches!(
            imu_from_hil_sensor(&m),
            Err(ConvertError::NotFinite(_))
        ));
        m.zacc = -9.8;
        m.fields_updated = HilSensorUpdatedFlags::HIL_SENSOR_UPDATED_XMAG;
        assert!(matches!(
            imu_from_hil_sensor(&m),
            Err(ConvertError::NotImu(_))
        ));
        m.fields_updated = imu_flags();
        m.time_usec = u64::MAX;
        assert!(matches!(
            imu_from_hil_sensor(&m),
            Err(ConvertError::Time(_))
        ));
    }

    #[test]
    fn nose_east_is_yaw_plus_90_degrees() {
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let m = HIL_STATE_QUATERNION_DATA {
            attitude_quaternion: [h, 0.0, 0.0, h],
            ..Default::default()
        };
        let s = state_from_hil(&m).expect("valid");
        let (roll, pitch, yaw) = s.attitude.euler_angles();
        assert_relative_eq!(yaw, std::f64::consts::FRAC_PI_2, epsilon = 1e-6);
        assert_relative_eq!(roll, 0.0, epsilon = 1e-9);
        assert_relative_eq!(pitch, 0.0, epsilon = 1e-9);
        // Body forward (FRD x) points east (NED y).
        assert_relative_eq!(s.attitude * Vector3::x(), Vector3::y(), epsilon = 1e-6);
        // Right wing down by 30° (roll +30°): body right (y) points down-ish.
        let (c, sn) = (15f32.to_radians().cos(), 15f32.to_radians().sin());
        let m = HIL_STATE_QUATERNION_DATA {
            attitude_quaternion: [c, sn, 0.0, 0.0],
            ..Default::default()
        };
        let s = state_from_hil(&m).expect("valid");
        assert!((s.attitude * Vector3::y()).z > 0.49);
    }

    #[test]
    fn climbing_is_negative_vz_and_velocities_are_centimetres_per_second() {
        let m = HIL_STATE_QUATERNION_DATA {
            attitude_quaternion: [1.0, 0.0, 0.0, 0.0],
            vx: 150,
            vy: -20,
            vz: -100,
            rollspeed: 0.5,
            ..Default::default()
        };
        let s = state_from_hil(&m).expect("valid");
        assert_relative_eq!(
            s.velocity_ned_m_s,
            Vector3::new(1.5, -0.2, -1.0),
            epsilon = 1e-12
        );
        assert_relative_eq!(s.omega_body_rad_s.x, 0.5, epsilon = 1e-7);
    }

    #[test]
    fn a_quaternion_that_is_not_unit_is_refused() {
        let m = HIL_STATE_QUATERNION_DATA {
            attitude_quaternion: [0.9, 0.0, 0.0, 0.0],
            ..Default::default()
        };
        assert!(matches!(state_from_hil(&m), Err(ConvertError::NotUnit(_))));
        let m = HIL_STATE_QUATERNION_DATA {
            attitude_quaternion: [f32::NAN, 0.0, 0.0, 0.0],
            ..Default::default()
        };
        assert!(matches!(
            state_from_hil(&m),
            Err(ConvertError::NotFinite(_))
        ));
    }

    #[test]
    fn one_metre_higher_is_ned_z_minus_one() {
        let p = ned_from_geodetic(&HOME, e7(HOME.lat_deg), e7(HOME.lon_deg), 489_000);
        assert_relative_eq!(p, Vector3::new(0.0, 0.0, -1.0), epsilon = 1e-2);
        assert_relative_eq!(p.z, -1.0, epsilon = 1e-12);
    }

    #[test]
    fn latitude_is_north_and_longitude_is_east_scaled_by_cos_lat() {
        // 1e-4 deg of latitude = 11.1195 m on PX4's sphere; of longitude at 47.4° N: 7.5268 m.
        let p = ned_from_geodetic(&HOME, e7(HOME.lat_deg + 1e-4), e7(HOME.lon_deg), 488_000);
        assert_relative_eq!(p.x, 11.1195, epsilon = 2e-2);
        assert_relative_eq!(p.y, 0.0, epsilon = 1e-2);
        let p = ned_from_geodetic(&HOME, e7(HOME.lat_deg), e7(HOME.lon_deg - 1e-4), 488_000);
        assert_relative_eq!(p.y, -7.5268, epsilon = 2e-2);
        // Across the antimeridian the short way.
        let o = Geodetic {
            lat_deg: 0.0,
            lon_deg: 179.99999,
            alt_m: 0.0,
        };
        let p = ned_from_geodetic(&o, 0, e7(-179.99999), 0);
        assert_relative_eq!(
            p.y,
            2.0 * 1e-5f64.to_radians() * EARTH_RADIUS_M,
            epsilon = 2e-2
        );
    }

    #[test]
    fn gps_needs_a_3d_fix() {
        let m = HIL_GPS_DATA {
            fix_type: 2,
            ..Default::default()
        };
        assert_eq!(gps_from_hil(&m), Err(ConvertError::NoFix(2)));
        let m = HIL_GPS_DATA {
            fix_type: 3,
            vd: -50,
            lat: 473_977_420,
            ..Default::default()
        };
        let g = gps_from_hil(&m).expect("fix");
        assert_relative_eq!(g.velocity_ned_m_s.z, -0.5, epsilon = 1e-12);
        assert_eq!(g.lat_e7, 473_977_420);
    }
}
