//! `[commander]`: the flight state machine's configuration, parsed strictly and validated
//! into SI [`CommanderParams`] (errors name the key, `commander.<key>`).
//!
//! ```toml
//! [commander]
//! ground_z_m = 0.0            # NED z of the vehicle's position when it stands on the ground
//! lead_s = 0.02
//! takeoff_speed_m_s = 0.5
//! takeoff_acceleration_m_s2 = 1.0
//! max_takeoff_height_m = 10.0
//! landing_speed_m_s = 0.3
//! landing_acceleration_m_s2 = 0.5
//! speed_m_s = 1.0
//! acceleration_m_s2 = 1.0
//! yaw_rate_deg_s = 45.0
//! yaw_acceleration_deg_s2 = 90.0
//! brake_acceleration_m_s2 = 1.0
//! brake_min_s = 1.0
//! min_height_m = 0.2
//! max_tilt_deg = 35.0
//! max_speed_m_s = 5.0
//! thrust_floor_fraction = 0.05
//! converged_position_std_m = 0.2
//! touchdown_height_m = 0.05
//! touchdown_speed_m_s = 0.1
//! touchdown_s = 0.5
//! disarm_on_landing = true
//! ```

use serde::{Deserialize, Serialize};

use crate::validate::{ConfigError, validate_positive};

/// `[commander]`, as written in the file (every key optional; defaults below).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CommanderConfig {
    /// NED `z` of the vehicle's position when it stands on the ground, m (default 0). A height
    /// `h` above the ground is `z = ground_z_m − h`; landings end here.
    pub ground_z_m: f64,
    /// A new reference starts this long after the observation that caused it, s (default
    /// 0.02), so it reaches the controller before it is due. In `[0, 1]`.
    pub lead_s: f64,
    /// Take-off: peak climb speed, m/s (default 0.5).
    pub takeoff_speed_m_s: f64,
    /// Take-off: peak acceleration, m/s² (default 1).
    pub takeoff_acceleration_m_s2: f64,
    /// Largest take-off height above the ground, m (default 10).
    pub max_takeoff_height_m: f64,
    /// Landing: peak descent speed, m/s (default 0.3).
    pub landing_speed_m_s: f64,
    /// Landing: peak acceleration of the descent, m/s² (default 0.5).
    pub landing_acceleration_m_s2: f64,
    /// Goto and waypoints without their own: peak speed of a move, m/s (default 1).
    pub speed_m_s: f64,
    /// Goto and waypoints without their own: peak acceleration of a move, m/s² (default 1).
    pub acceleration_m_s2: f64,
    /// Peak heading rate of a turn to a given yaw, deg/s (default 45): a move lasts at least
    /// as long as its turn needs.
    pub yaw_rate_deg_s: f64,
    /// Peak heading acceleration of such a turn, deg/s² (default 90).
    pub yaw_acceleration_deg_s2: f64,
    /// Hold: the peak deceleration of the stop from the current reference's velocity, m/s²
    /// (default 1). See the hold rule in [`crate::commander::plan`].
    pub brake_acceleration_m_s2: f64,
    /// Hold: the shortest stop, s (default 1): also what absorbs a reference's acceleration,
    /// jerk and snap when its velocity is (nearly) zero.
    pub brake_min_s: f64,
    /// Lowest height above the ground a goto or waypoint target may have and a goto or
    /// waypoint trajectory may reach (below its start), m (default 0.2). At least
    /// `touchdown_height_m`.
    pub min_height_m: f64,
    /// Feasibility: largest tilt of the reference thrust from the vertical, deg (default 35).
    pub max_tilt_deg: f64,
    /// Feasibility: largest reference speed, m/s (default 5).
    pub max_speed_m_s: f64,
    /// Feasibility: reference thrust floor `f_r ≥ fraction · m̂ g` (default 0.05), in `[0, 1)`.
    pub thrust_floor_fraction: f64,
    /// Arm and take-off need the estimate's position standard deviation at most this, m
    /// (default 0.2).
    pub converged_position_std_m: f64,
    /// Touch-down: the estimate within this of `ground_z_m`, m (default 0.05).
    pub touchdown_height_m: f64,
    /// Touch-down, and "at rest" for arm and for leaving an emergency: estimated speed at most
    /// this, m/s (default 0.1).
    pub touchdown_speed_m_s: f64,
    /// Touch-down: both hold this long without a break after the landing reference has ended,
    /// s (default 0.5).
    pub touchdown_s: f64,
    /// Landed means disarmed: `Landed → Disarmed` on its own, with an intent `armed: false`
    /// (default true). Otherwise the vehicle stays `Landed` (armed) until `Disarm` or `Takeoff`.
    pub disarm_on_landing: bool,
}

impl Default for CommanderConfig {
    fn default() -> Self {
        Self {
            ground_z_m: 0.0,
            lead_s: 0.02,
            takeoff_speed_m_s: 0.5,
            takeoff_acceleration_m_s2: 1.0,
            max_takeoff_height_m: 10.0,
            landing_speed_m_s: 0.3,
            landing_acceleration_m_s2: 0.5,
            speed_m_s: 1.0,
            acceleration_m_s2: 1.0,
            yaw_rate_deg_s: 45.0,
            yaw_acceleration_deg_s2: 90.0,
            brake_acceleration_m_s2: 1.0,
            brake_min_s: 1.0,
            min_height_m: 0.2,
            max_tilt_deg: 35.0,
            max_speed_m_s: 5.0,
            thrust_floor_fraction: 0.05,
            converged_position_std_m: 0.2,
            touchdown_height_m: 0.05,
            touchdown_speed_m_s: 0.1,
            touchdown_s: 0.5,
            disarm_on_landing: true,
        }
    }
}

/// Validated [`CommanderConfig`], SI units (angles in rad).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CommanderParams {
    pub ground_z_m: f64,
    pub lead_s: f64,
    pub takeoff_speed_m_s: f64,
    pub takeoff_acceleration_m_s2: f64,
    pub max_takeoff_height_m: f64,
    pub landing_speed_m_s: f64,
    pub landing_acceleration_m_s2: f64,
    pub speed_m_s: f64,
    pub acceleration_m_s2: f64,
    pub yaw_rate_rad_s: f64,
    pub yaw_acceleration_rad_s2: f64,
    pub brake_acceleration_m_s2: f64,
    pub brake_min_s: f64,
    pub min_height_m: f64,
    pub max_tilt_rad: f64,
    pub max_speed_m_s: f64,
    pub thrust_floor_fraction: f64,
    pub converged_position_std_m: f64,
    pub touchdown_height_m: f64,
    pub touchdown_speed_m_s: f64,
    pub touchdown_s: f64,
    pub disarm_on_landing: bool,
}

impl Default for CommanderParams {
    /// The validated defaults of [`CommanderConfig`].
    fn default() -> Self {
        let c = CommanderConfig::default();
        Self {
            ground_z_m: c.ground_z_m,
            lead_s: c.lead_s,
            takeoff_speed_m_s: c.takeoff_speed_m_s,
            takeoff_acceleration_m_s2: c.takeoff_acceleration_m_s2,
            max_takeoff_height_m: c.max_takeoff_height_m,
            landing_speed_m_s: c.landing_speed_m_s,
            landing_acceleration_m_s2: c.landing_acceleration_m_s2,
            speed_m_s: c.speed_m_s,
            acceleration_m_s2: c.acceleration_m_s2,
            yaw_rate_rad_s: c.yaw_rate_deg_s.to_radians(),
            yaw_acceleration_rad_s2: c.yaw_acceleration_deg_s2.to_radians(),
            brake_acceleration_m_s2: c.brake_acceleration_m_s2,
            brake_min_s: c.brake_min_s,
            min_height_m: c.min_height_m,
            max_tilt_rad: c.max_tilt_deg.to_radians(),
            max_speed_m_s: c.max_speed_m_s,
            thrust_floor_fraction: c.thrust_floor_fraction,
            converged_position_std_m: c.converged_position_std_m,
            touchdown_height_m: c.touchdown_height_m,
            touchdown_speed_m_s: c.touchdown_speed_m_s,
            touchdown_s: c.touchdown_s,
            disarm_on_landing: c.disarm_on_landing,
        }
    }
}

/// `commander.<key>`.
fn key(name: &str) -> String {
    format!("commander.{name}")
}

fn positive(name: &str, x: f64) -> Result<f64, ConfigError> {
    validate_positive(&key(name), x)
}

/// Finite and within `[lo, hi]` (`rule` says so in the message).
fn within(name: &str, x: f64, lo: f64, hi: f64, rule: &str) -> Result<f64, ConfigError> {
    if !x.is_finite() {
        return Err(ConfigError::NotFinite {
            field: key(name),
            value: x.to_string(),
        });
    }
    if x < lo || x > hi {
        return Err(ConfigError::Invalid {
            field: key(name),
            message: format!("must be {rule}, got {x}"),
        });
    }
    Ok(x)
}

impl CommanderConfig {
    /// Checks every key (finite, positive, in range) and converts to SI.
    pub fn validate(&self) -> Result<CommanderParams, ConfigError> {
        let ground_z_m = within(
            "ground_z_m",
            self.ground_z_m,
            -1e4,
            1e4,
            "in [-10000, 10000] m",
        )?;
        let lead_s = within("lead_s", self.lead_s, 0.0, 1.0, "in [0, 1] s")?;
        let max_tilt_deg = within(
            "max_tilt_deg",
            self.max_tilt_deg,
            f64::MIN_POSITIVE,
            89.0,
            "in (0, 89] deg",
        )?;
        let thrust_floor_fraction = within(
            "thrust_floor_fraction",
            self.thrust_floor_fraction,
            0.0,
            0.99,
            "in [0, 0.99]",
        )?;
        let touchdown_height_m = positive("touchdown_height_m", self.touchdown_height_m)?;
        let min_height_m = positive("min_height_m", self.min_height_m)?;
        if min_height_m < touchdown_height_m {
            return Err(ConfigError::Invalid {
                field: key("min_height_m"),
                message: format!(
                    "must be at least commander.touchdown_height_m ({touchdown_height_m} m), \
                     got {min_height_m} m (a flight that low would count as on the ground)"
                ),
            });
        }
        Ok(CommanderParams {
            ground_z_m,
            lead_s,
            takeoff_speed_m_s: positive("takeoff_speed_m_s", self.takeoff_speed_m_s)?,
            takeoff_acceleration_m_s2: positive(
                "takeoff_acceleration_m_s2",
                self.takeoff_acceleration_m_s2,
            )?,
            max_takeoff_height_m: positive("max_takeoff_height_m", self.max_takeoff_height_m)?,
            landing_speed_m_s: positive("landing_speed_m_s", self.landing_speed_m_s)?,
            landing_acceleration_m_s2: positive(
                "landing_acceleration_m_s2",
                self.landing_acceleration_m_s2,
            )?,
            speed_m_s: positive("speed_m_s", self.speed_m_s)?,
            acceleration_m_s2: positive("acceleration_m_s2", self.acceleration_m_s2)?,
            yaw_rate_rad_s: positive("yaw_rate_deg_s", self.yaw_rate_deg_s)?.to_radians(),
            yaw_acceleration_rad_s2: positive(
                "yaw_acceleration_deg_s2",
                self.yaw_acceleration_deg_s2,
            )?
            .to_radians(),
            brake_acceleration_m_s2: positive(
                "brake_acceleration_m_s2",
                self.brake_acceleration_m_s2,
            )?,
            brake_min_s: within(
                "brake_min_s",
                self.brake_min_s,
                0.05,
                60.0,
                "in [0.05, 60] s",
            )?,
            min_height_m,
            max_tilt_rad: max_tilt_deg.to_radians(),
            max_speed_m_s: positive("max_speed_m_s", self.max_speed_m_s)?,
            thrust_floor_fraction,
            converged_position_std_m: positive(
                "converged_position_std_m",
                self.converged_position_std_m,
            )?,
            touchdown_height_m,
            touchdown_speed_m_s: positive("touchdown_speed_m_s", self.touchdown_speed_m_s)?,
            touchdown_s: within("touchdown_s", self.touchdown_s, 0.0, 60.0, "in [0, 60] s")?,
            disarm_on_landing: self.disarm_on_landing,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<CommanderParams, String> {
        toml::from_str::<CommanderConfig>(text)
            .map_err(|e| e.to_string())
            .and_then(|c| c.validate().map_err(|e| e.to_string()))
    }

    #[test]
    fn an_empty_table_gives_the_documented_defaults() {
        let p = parse("").expect("defaults are valid");
        assert_eq!(p, CommanderParams::default());
        assert_eq!(p.lead_s, 0.02);
        assert_eq!(
            (p.takeoff_speed_m_s, p.takeoff_acceleration_m_s2),
            (0.5, 1.0)
        );
        assert_eq!(p.max_takeoff_height_m, 10.0);
        assert_eq!(
            (p.landing_speed_m_s, p.landing_acceleration_m_s2),
            (0.3, 0.5)
        );
        assert_eq!((p.speed_m_s, p.acceleration_m_s2), (1.0, 1.0));
        assert!((p.max_tilt_rad - 35f64.to_radians()).abs() < 1e-15);
        assert_eq!((p.max_speed_m_s, p.thrust_floor_fraction), (5.0, 0.05));
        assert_eq!(p.converged_position_std_m, 0.2);
        assert_eq!(
            (p.touchdown_height_m, p.touchdown_speed_m_s, p.touchdown_s),
            (0.05, 0.1, 0.5)
        );
        assert!(p.disarm_on_landing);
        // The documented example in the module doc is the defaults.
        let doc = include_str!("config.rs")
            .lines()
            .skip_while(|l| !l.starts_with("//! [commander]"))
            .skip(1)
            .take_while(|l| !l.starts_with("//! ```"))
            .map(|l| l.trim_start_matches("//! "))
            .collect::<Vec<_>>()
            .join("\n");
        assert_eq!(parse(&doc).expect("the example parses"), p);
    }

    #[test]
    fn unknown_and_bad_keys_are_refused_with_the_key_named() {
        let err = parse("lead_ms = 20.0").expect_err("unknown key");
        assert!(err.contains("lead_ms"), "{err}");
        for (text, start) in [
            ("lead_s = -0.1", "commander.lead_s must be in [0, 1] s"),
            ("lead_s = nan", "commander.lead_s must be finite"),
            (
                "takeoff_speed_m_s = 0.0",
                "commander.takeoff_speed_m_s must be positive",
            ),
            (
                "landing_acceleration_m_s2 = -1.0",
                "commander.landing_acceleration_m_s2 must be positive",
            ),
            (
                "max_tilt_deg = 90.0",
                "commander.max_tilt_deg must be in (0, 89]",
            ),
            (
                "thrust_floor_fraction = 1.0",
                "commander.thrust_floor_fraction must be in [0, 0.99]",
            ),
            (
                "min_height_m = 0.01",
                "commander.min_height_m must be at least commander.touchdown_height_m",
            ),
            ("touchdown_s = inf", "commander.touchdown_s must be finite"),
            (
                "converged_position_std_m = 0.0",
                "commander.converged_position_std_m must be positive",
            ),
        ] {
            let err = parse(text).expect_err(text);
            assert!(err.starts_with(start), "{text}: {err}");
        }
    }
}
