//! `[mavlink]` of the scenario file: the link, the pose source, the local
//! frame and the motor model, parsed strictly and validated into
//! [`MavlinkParams`] with an error that names the offending key.
//!
//! The same table configures both ends of the link: `se3-mavlink` (the
//! driver, PX4's side) and `se3-hil-sim` (the simulator peer), so a test that
//! gives them different tables (a wrong `motor_order`) shows what a wrong
//! driver configuration does to the flight.

use serde::{Deserialize, Serialize};

/// A `[mavlink]` value that cannot be used; the message names the key.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{field} must be finite, got {value}")]
    NotFinite { field: &'static str, value: f64 },
    #[error("{field} must be positive, got {value}")]
    NotPositive { field: &'static str, value: f64 },
    #[error("{field} must be non-negative, got {value}")]
    Negative { field: &'static str, value: f64 },
    #[error("{field} must be in [{min}, {max}], got {value}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error(
        "mavlink.transport must be tcpout:HOST:PORT, tcpin:HOST:PORT, udpin:HOST:PORT, \
         udpout:HOST:PORT or serial:DEVICE:BAUD, got {0:?}"
    )]
    Transport(String),
    #[error(
        "mavlink.motor_order must name four distinct HIL_ACTUATOR_CONTROLS channels in 1..=16 \
         (entry i drives PX4 quad-X rotor i), got {0:?}"
    )]
    MotorOrder([u8; 4]),
    #[error(
        "mavlink.spin must be the PX4 quad-X pattern [\"ccw\", \"ccw\", \"cw\", \"cw\"] or its mirror \
         [\"cw\", \"cw\", \"ccw\", \"ccw\"] (diagonal rotors spin alike), got {0:?}"
    )]
    Spin([Spin; 4]),
    #[error(
        "mavlink.max_rotor_speed_rad_s must be greater than mavlink.speed_offset_rad_s, got max {max} <= offset {offset}"
    )]
    SpeedRange { max: f64, offset: f64 },
}

/// Where the driver's position fixes come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseSource {
    /// `HIL_STATE_QUATERNION` (the simulator's ground truth): a motion-capture stand-in.
    #[default]
    State,
    /// `HIL_GPS`, converted to the local NED frame.
    Gps,
}

/// Where the local NED frame (the frame of the reference trajectory) has its origin.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LocalOrigin {
    /// At `origin_lat_deg`, `origin_lon_deg`, `origin_alt_m` (the simulator's home).
    #[default]
    Fixed,
    /// At the first position received (PX4's convention for its local frame).
    FirstFix,
}

/// A rotor's spin direction seen from above.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Spin {
    /// Counter-clockwise: its reaction torque yaws the body right (+z FRD).
    Ccw,
    /// Clockwise.
    Cw,
}

/// PX4 quad-X spin directions, rotors 1–4.
pub const QUAD_X_SPIN: [Spin; 4] = [Spin::Ccw, Spin::Ccw, Spin::Cw, Spin::Cw];

/// `[mavlink]`. Defaults: PX4 SITL against a simulator on TCP 4560 with the
/// Gazebo-classic Iris motor constants, pose from the state message.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MavlinkConfig {
    /// MAVLink address (default `tcpout:127.0.0.1:4560`: connect to the simulator, as PX4 does).
    pub transport: String,
    /// `state` (HIL_STATE_QUATERNION, default) or `gps` (HIL_GPS).
    pub pose_source: PoseSource,
    /// Largest rate of position fixes, Hz (default 100).
    pub pose_rate_hz: f64,
    /// Rate of the AHRS attitude taken from HIL_STATE_QUATERNION, Hz (default 100).
    pub ahrs_rate_hz: f64,
    /// Publish HIL_STATE_QUATERNION as `truth` for the recording (default true).
    pub publish_truth: bool,
    /// Lockstep wait for the stack's command per sensor message, ms. Absent:
    /// `stack.lockstep_timeout_ms` with `--lockstep`, `stack.command_timeout_ms` otherwise.
    pub command_timeout_ms: Option<f64>,
    /// `noise_std_m` of the published fixes, m (default 0.01; the estimator uses its own).
    pub pose_noise_std_m: f64,
    /// `fixed` (default: origin_* below) or `first_fix`.
    pub local_origin: LocalOrigin,
    /// Latitude of the local NED origin, deg (default 47.397742, PX4/Gazebo's default home).
    pub origin_lat_deg: f64,
    /// Longitude of the local NED origin, deg (default 8.545594).
    pub origin_lon_deg: f64,
    /// Altitude (AMSL, up) of the local NED origin, m (default 488).
    pub origin_alt_m: f64,
    /// MAVLink system id of this end (default 1).
    pub system_id: u8,
    /// MAVLink component id of this end (default 1, autopilot).
    pub component_id: u8,
    /// HEARTBEAT rate, Hz (default 1).
    pub heartbeat_rate_hz: f64,
    /// The HIL_ACTUATOR_CONTROLS channel (1-based) that drives PX4 quad-X rotor i (default [1, 2, 3, 4]).
    pub motor_order: [u8; 4],
    /// Spin direction of PX4 quad-X rotors 1–4, seen from above (default ["ccw", "ccw", "cw", "cw"]).
    pub spin: [Spin; 4],
    /// Rotor thrust coefficient k_f: thrust = k_f ω², N/(rad/s)² (default 5.84e-6, Iris).
    pub thrust_coefficient_n_s2: f64,
    /// Rotor speed at a command of 1, rad/s (default 1100, Iris).
    pub max_rotor_speed_rad_s: f64,
    /// Rotor speed at a command of 0 while armed, rad/s (default 100, Iris `zeroPositionArmed`).
    pub speed_offset_rad_s: f64,
    /// Arm length l of the driver's mixer, m (default 0.18, as `[actuator]`).
    pub arm_length_m: f64,
    /// Yaw moment coefficient c of the driver's mixer, m (default 0.016, as `[actuator]`).
    pub yaw_moment_coefficient_m: f64,
}

impl Default for MavlinkConfig {
    fn default() -> Self {
        Self {
            transport: "tcpout:127.0.0.1:4560".to_string(),
            pose_source: PoseSource::State,
            pose_rate_hz: 100.0,
            ahrs_rate_hz: 100.0,
            publish_truth: true,
            command_timeout_ms: None,
            pose_noise_std_m: 0.01,
            local_origin: LocalOrigin::Fixed,
            origin_lat_deg: 47.397742,
            origin_lon_deg: 8.545594,
            origin_alt_m: 488.0,
            system_id: 1,
            component_id: 1,
            heartbeat_rate_hz: 1.0,
            motor_order: [1, 2, 3, 4],
            spin: QUAD_X_SPIN,
            thrust_coefficient_n_s2: 5.84e-6,
            max_rotor_speed_rad_s: 1100.0,
            speed_offset_rad_s: 100.0,
            arm_length_m: 0.18,
            yaw_moment_coefficient_m: 0.016,
        }
    }
}

/// A parsed MAVLink address (the syntax of `mavlink::connect`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Transport {
    /// Connect to a TCP server (PX4 SITL's side of a simulator link).
    TcpOut(String),
    /// Listen for one TCP client (the simulator's side).
    TcpIn(String),
    /// Listen for UDP datagrams; answer their sender.
    UdpIn(String),
    /// Send UDP datagrams to an address.
    UdpOut(String),
    /// A serial port at a baud rate.
    Serial { device: String, baud: u32 },
}

impl Transport {
    pub fn parse(s: &str) -> Result<Self, ConfigError> {
        let bad = || ConfigError::Transport(s.to_string());
        let (kind, rest) = s.split_once(':').ok_or_else(bad)?;
        let host_port = |rest: &str| -> Result<String, ConfigError> {
            let (host, port) = rest.rsplit_once(':').ok_or_else(bad)?;
            if host.is_empty() || port.parse::<u16>().is_err() {
                return Err(bad());
            }
            Ok(rest.to_string())
        };
        match kind {
            "tcpout" => Ok(Self::TcpOut(host_port(rest)?)),
            "tcpin" => Ok(Self::TcpIn(host_port(rest)?)),
            "udpin" => Ok(Self::UdpIn(host_port(rest)?)),
            "udpout" => Ok(Self::UdpOut(host_port(rest)?)),
            "serial" => {
                let (device, baud) = rest.rsplit_once(':').ok_or_else(bad)?;
                let baud = baud.parse::<u32>().map_err(|_| bad())?;
                if device.is_empty() || baud == 0 {
                    return Err(bad());
                }
                Ok(Self::Serial {
                    device: device.to_string(),
                    baud,
                })
            }
            _ => Err(bad()),
        }
    }
}

impl std::fmt::Display for Transport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::TcpOut(a) => write!(f, "tcpout:{a}"),
            Self::TcpIn(a) => write!(f, "tcpin:{a}"),
            Self::UdpIn(a) => write!(f, "udpin:{a}"),
            Self::UdpOut(a) => write!(f, "udpout:{a}"),
            Self::Serial { device, baud } => write!(f, "serial:{device}:{baud}"),
        }
    }
}

/// The motor model of one end of the link (see [`crate::motor`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotorParams {
    /// Channel index (0-based) of PX4 quad-X rotor i.
    pub channel_of_rotor: [usize; 4],
    /// +1: the spin pattern of PX4 quad-X; −1: its mirror (every yaw torque reversed).
    pub yaw_sign: f64,
    /// k_f, N/(rad/s)².
    pub thrust_coefficient: f64,
    /// ω at command 1, rad/s.
    pub max_rotor_speed: f64,
    /// ω at command 0 (armed), rad/s.
    pub speed_offset: f64,
}

impl MotorParams {
    /// `ω = u · scale + offset`: the speed per unit command, rad/s.
    pub fn speed_scale(&self) -> f64 {
        self.max_rotor_speed - self.speed_offset
    }

    /// Thrust of a rotor at command 0 while armed, N (the idle floor).
    pub fn min_thrust(&self) -> f64 {
        self.thrust_coefficient * self.speed_offset * self.speed_offset
    }

    /// Thrust of a rotor at command 1, N.
    pub fn max_thrust(&self) -> f64 {
        self.thrust_coefficient * self.max_rotor_speed * self.max_rotor_speed
    }
}

/// The geodetic origin of the local NED frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Geodetic {
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Altitude AMSL, up, m.
    pub alt_m: f64,
}

/// Validated `[mavlink]` (SI).
#[derive(Clone, Debug, PartialEq)]
pub struct MavlinkParams {
    pub transport: Transport,
    pub pose_source: PoseSource,
    pub pose_period_s: f64,
    pub ahrs_period_s: f64,
    pub publish_truth: bool,
    pub command_timeout: Option<std::time::Duration>,
    pub pose_noise_std_m: f64,
    pub local_origin: LocalOrigin,
    pub origin: Geodetic,
    pub system_id: u8,
    pub component_id: u8,
    pub heartbeat_period_s: f64,
    pub motor: MotorParams,
    /// The driver's mixer geometry and the motor model's thrust range.
    pub actuator: se3_plant::ActuatorParams,
}

fn finite(field: &'static str, value: f64) -> Result<f64, ConfigError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(ConfigError::NotFinite { field, value })
    }
}

fn positive(field: &'static str, value: f64) -> Result<f64, ConfigError> {
    if finite(field, value)? > 0.0 {
        Ok(value)
    } else {
        Err(ConfigError::NotPositive { field, value })
    }
}

fn non_negative(field: &'static str, value: f64) -> Result<f64, ConfigError> {
    if finite(field, value)? >= 0.0 {
        Ok(value)
    } else {
        Err(ConfigError::Negative { field, value })
    }
}

fn within(field: &'static str, value: f64, min: f64, max: f64) -> Result<f64, ConfigError> {
    if (min..=max).contains(&finite(field, value)?) {
        Ok(value)
    } else {
        Err(ConfigError::OutOfRange {
            field,
            value,
            min,
            max,
        })
    }
}

impl MavlinkConfig {
    pub fn validate(&self) -> Result<MavlinkParams, ConfigError> {
        let transport = Transport::parse(&self.transport)?;
        let pose_rate = within("mavlink.pose_rate_hz", self.pose_rate_hz, 0.1, 10_000.0)?;
        let ahrs_rate = within("mavlink.ahrs_rate_hz", self.ahrs_rate_hz, 0.1, 10_000.0)?;
        let command_timeout = match self.command_timeout_ms {
            Some(ms) => Some(std::time::Duration::from_secs_f64(
                within("mavlink.command_timeout_ms", ms, 0.0, 600_000.0)? * 1e-3,
            )),
            None => None,
        };
        let pose_noise_std_m = within("mavlink.pose_noise_std_m", self.pose_noise_std_m, 0.0, 1e4)?;
        let origin = Geodetic {
            lat_deg: within("mavlink.origin_lat_deg", self.origin_lat_deg, -89.0, 89.0)?,
            lon_deg: within("mavlink.origin_lon_deg", self.origin_lon_deg, -180.0, 180.0)?,
            alt_m: within("mavlink.origin_alt_m", self.origin_alt_m, -1e4, 1e5)?,
        };
        let heartbeat_rate = within(
            "mavlink.heartbeat_rate_hz",
            self.heartbeat_rate_hz,
            0.01,
            100.0,
        )?;
        let order = self.motor_order;
        let distinct = (0..4).all(|i| (i + 1..4).all(|j| order[i] != order[j]));
        if !distinct || order.iter().any(|&c| !(1..=16).contains(&c)) {
            return Err(ConfigError::MotorOrder(order));
        }
        let mirrored = QUAD_X_SPIN.map(|s| match s {
            Spin::Ccw => Spin::Cw,
            Spin::Cw => Spin::Ccw,
        });
        let yaw_sign = if self.spin == QUAD_X_SPIN {
            1.0
        } else if self.spin == mirrored {
            -1.0
        } else {
            return Err(ConfigError::Spin(self.spin));
        };
        let k_f = positive(
            "mavlink.thrust_coefficient_n_s2",
            self.thrust_coefficient_n_s2,
        )?;
        let max = positive("mavlink.max_rotor_speed_rad_s", self.max_rotor_speed_rad_s)?;
        let offset = non_negative("mavlink.speed_offset_rad_s", self.speed_offset_rad_s)?;
        if max <= offset {
            return Err(ConfigError::SpeedRange { max, offset });
        }
        let motor = MotorParams {
            channel_of_rotor: order.map(|c| usize::from(c) - 1),
            yaw_sign,
            thrust_coefficient: k_f,
            max_rotor_speed: max,
            speed_offset: offset,
        };
        let arm = positive("mavlink.arm_length_m", self.arm_length_m)?;
        let c = positive(
            "mavlink.yaw_moment_coefficient_m",
            self.yaw_moment_coefficient_m,
        )?;
        // The driver mixes into the rotor-thrust range its motor model can give.
        let actuator = se3_plant::ActuatorConfig {
            arm_length_m: arm,
            yaw_moment_coefficient_m: c,
            rotor_thrust_min_n: motor.min_thrust(),
            rotor_thrust_max_n: motor.max_thrust(),
            motor_time_constant_ms: 0.0,
            limits_enabled: true,
        }
        .validate()
        .map_err(|_| ConfigError::NotPositive {
            field: "mavlink.max_rotor_speed_rad_s",
            value: max,
        })?;
        Ok(MavlinkParams {
            transport,
            pose_source: self.pose_source,
            pose_period_s: 1.0 / pose_rate,
            ahrs_period_s: 1.0 / ahrs_rate,
            publish_truth: self.publish_truth,
            command_timeout,
            pose_noise_std_m,
            local_origin: self.local_origin,
            origin,
            system_id: self.system_id,
            component_id: self.component_id,
            heartbeat_period_s: 1.0 / heartbeat_rate,
            motor,
            actuator,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<MavlinkConfig, toml::de::Error> {
        toml::from_str(text)
    }

    #[test]
    fn defaults_validate_to_px4_sitl_against_tcp_4560() {
        let p = MavlinkConfig::default().validate().expect("defaults");
        assert_eq!(p.transport, Transport::TcpOut("127.0.0.1:4560".into()));
        assert_eq!(p.motor.channel_of_rotor, [0, 1, 2, 3]);
        assert_eq!(p.motor.yaw_sign, 1.0);
        assert!((p.motor.speed_scale() - 1000.0).abs() < 1e-12);
        // Iris: 5.84e-6 · 1100² ≈ 7.07 N per rotor at full command.
        assert!((p.motor.max_thrust() - 7.0664).abs() < 1e-3);
        assert!((p.pose_period_s - 0.01).abs() < 1e-15);
        assert_eq!(p.command_timeout, None);
    }

    #[test]
    fn unknown_keys_are_refused() {
        assert!(parse("transprot = \"tcpout:1.2.3.4:5\"").is_err());
        let c = parse("pose_source = \"gps\"\nmotor_order = [2, 1, 3, 4]").expect("parse");
        assert_eq!(c.pose_source, PoseSource::Gps);
        assert!(parse("pose_source = \"vicon\"").is_err());
    }

    #[test]
    fn every_transport_of_the_crate_parses_and_nonsense_is_named() {
        for s in [
            "tcpout:127.0.0.1:4560",
            "tcpin:0.0.0.0:4560",
            "udpin:0.0.0.0:14560",
            "udpout:192.168.1.2:14560",
            "serial:/dev/ttyACM0:921600",
        ] {
            let t = Transport::parse(s).expect(s);
            assert_eq!(t.to_string(), s);
        }
        for s in [
            "tcp:1.2.3.4:5",
            "tcpout:1.2.3.4",
            "serial:/dev/ttyS0:fast",
            "tcpout::5",
        ] {
            let e = Transport::parse(s).expect_err(s);
            assert!(e.to_string().contains("mavlink.transport"), "{e}");
        }
    }

    #[test]
    fn errors_name_the_offending_key() {
        let bad = |c: MavlinkConfig, key: &str| {
            let e = c.validate().expect_err(key);
            assert!(e.to_string().contains(key), "{e} does not name {key}");
        };
        let d = MavlinkConfig::default;
        bad(
            MavlinkConfig {
                motor_order: [1, 1, 3, 4],
                ..d()
            },
            "mavlink.motor_order",
        );
        bad(
            MavlinkConfig {
                motor_order: [0, 1, 2, 3],
                ..d()
            },
            "mavlink.motor_order",
        );
        bad(
            MavlinkConfig {
                spin: [Spin::Ccw, Spin::Cw, Spin::Ccw, Spin::Cw],
                ..d()
            },
            "mavlink.spin",
        );
        bad(
            MavlinkConfig {
                thrust_coefficient_n_s2: -1.0,
                ..d()
            },
            "mavlink.thrust_coefficient_n_s2",
        );
        bad(
            MavlinkConfig {
                speed_offset_rad_s: 2000.0,
                ..d()
            },
            "mavlink.max_rotor_speed_rad_s",
        );
        bad(
            MavlinkConfig {
                pose_rate_hz: f64::NAN,
                ..d()
            },
            "mavlink.pose_rate_hz",
        );
        bad(
            MavlinkConfig {
                origin_lat_deg: 95.0,
                ..d()
            },
            "mavlink.origin_lat_deg",
        );
        bad(
            MavlinkConfig {
                command_timeout_ms: Some(-1.0),
                ..d()
            },
            "mavlink.command_timeout_ms",
        );
    }

    #[test]
    fn the_mirrored_spin_pattern_reverses_yaw() {
        let p = MavlinkConfig {
            spin: [Spin::Cw, Spin::Cw, Spin::Ccw, Spin::Ccw],
            ..MavlinkConfig::default()
        }
        .validate()
        .expect("mirror");
        assert_eq!(p.motor.yaw_sign, -1.0);
    }
}
