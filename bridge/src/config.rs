//! `[bridge]`: what the bridge publishes, whether and how it takes requests, and
//! what a lost operator link does. Parsed strictly (an unknown key is an error);
//! every key has a documented default.
//!
//! ```toml
//! [bridge]
//! zenoh_config = "zenoh.json5" # Zenoh's own configuration, passed through
//! key_prefix = "se3"           # keys <key_prefix>/<instance>/<topic>
//! insecure = false             # requests without authentication (loopback only)
//! [bridge.telemetry]           # topic = decimated rate, Hz (0: off)
//! estimate = 50.0
//! [bridge.requests]
//! enabled = true
//! rate_hz = 10.0
//! burst = 10
//! [bridge.link_loss]
//! action = "hold-then-land"
//! land_after_s = 10.0
//! ```

use std::collections::BTreeMap;
use std::path::PathBuf;

use se3_core::topics::Topic;
use serde::Deserialize;

/// The whole `[bridge]` table.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BridgeConfig {
    /// Zenoh's configuration file (JSON5, Zenoh's own format: mode, endpoints, TLS,
    /// `transport.auth.usrpwd`, `access_control`), passed to Zenoh as it is. None: a
    /// router listening on `tcp/127.0.0.1:7447` with multicast scouting off.
    pub zenoh_config: Option<PathBuf>,
    /// The first chunk of every key: `<key_prefix>/<instance>/<topic>`.
    pub key_prefix: String,
    /// Open the request interface without authentication: only allowed when every
    /// endpoint is on loopback.
    pub insecure: bool,
    /// Published topics and their largest rate, Hz (by the messages' sample times), over
    /// the defaults — estimate 50, mission 10, status 2, truth 10 — key by key: `imu = 100.0`
    /// adds a topic, `truth = 0.0` switches one off.
    pub telemetry: BTreeMap<String, f64>,
    pub requests: RequestsConfig,
    pub link_loss: LinkLossConfig,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        Self {
            zenoh_config: None,
            key_prefix: "se3".to_string(),
            insecure: false,
            telemetry: BTreeMap::new(),
            requests: RequestsConfig::default(),
            link_loss: LinkLossConfig::default(),
        }
    }
}

/// `[bridge.requests]`: the operator's queryable.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RequestsConfig {
    /// Serve operator requests at `<key_prefix>/<instance>/operator`.
    pub enabled: bool,
    /// Sustained requests per second passed to the commander (a token bucket).
    pub rate_hz: f64,
    /// Requests that may come at once (the bucket's size).
    pub burst: u32,
    /// Longest wait for the commander's reply, s.
    pub timeout_s: f64,
}

impl Default for RequestsConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            rate_hz: 10.0,
            burst: 10,
            timeout_s: 2.0,
        }
    }
}

/// What a lost operator link does (the link: the operators' liveliness tokens at
/// `<key_prefix>/<instance>/link/<name>`; lost when the last one goes).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LinkLossAction {
    /// Hold at once; land if the link is not back within `land_after_s`.
    #[default]
    HoldThenLand,
    /// Hold until the link is back.
    Hold,
    /// Land at once.
    Land,
    /// Nothing (the vehicle goes on with what it flies).
    None,
}

/// `[bridge.link_loss]`.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkLossConfig {
    pub action: LinkLossAction,
    /// `hold-then-land`: how long the vehicle holds before it lands, s.
    pub land_after_s: f64,
}

impl Default for LinkLossConfig {
    fn default() -> Self {
        Self {
            action: LinkLossAction::HoldThenLand,
            land_after_s: 10.0,
        }
    }
}

/// The topics published without a `[bridge.telemetry]` table, and their rates, Hz.
pub const DEFAULT_TELEMETRY: [(Topic, f64); 4] = [
    (Topic::Estimate, 50.0),
    (Topic::Mission, 10.0),
    (Topic::Status, 2.0),
    (Topic::Truth, 10.0),
];

/// A refused `[bridge]` table.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("bridge.{key}: {reason}")]
pub struct ConfigError {
    pub key: String,
    pub reason: String,
}

fn invalid(key: impl Into<String>, reason: impl Into<String>) -> ConfigError {
    ConfigError {
        key: key.into(),
        reason: reason.into(),
    }
}

/// A checked [`BridgeConfig`]: the telemetry as topics.
#[derive(Clone, Debug, PartialEq)]
pub struct BridgeParams {
    pub config: BridgeConfig,
    /// Each published topic and its largest rate, Hz (> 0).
    pub telemetry: Vec<(Topic, f64)>,
}

impl BridgeConfig {
    /// Checks every value; the telemetry keys must be stream topics.
    pub fn validate(&self) -> Result<BridgeParams, ConfigError> {
        crate::keys::check_chunk(&self.key_prefix).map_err(|e| invalid("key_prefix", e))?;
        let mut rates: BTreeMap<&str, f64> = DEFAULT_TELEMETRY
            .iter()
            .map(|(t, r)| (t.name(), *r))
            .collect();
        for (name, rate) in &self.telemetry {
            rates.insert(name.as_str(), *rate);
        }
        let mut telemetry = Vec::new();
        for (name, rate) in rates {
            let topic = Topic::ALL
                .iter()
                .copied()
                .find(|t| t.name() == name)
                .filter(|t| *t != Topic::Control)
                .ok_or_else(|| {
                    invalid(
                        format!("telemetry.{name}"),
                        format!(
                            "not a topic the bridge publishes: one of {}",
                            Topic::ALL
                                .iter()
                                .filter(|t| **t != Topic::Control)
                                .map(|t| t.name())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    )
                })?;
            if !(rate.is_finite() && (0.0..=1000.0).contains(&rate)) {
                return Err(invalid(
                    format!("telemetry.{name}"),
                    format!("a rate from 0 (off) to 1000 Hz, got {rate}"),
                ));
            }
            if rate > 0.0 {
                telemetry.push((topic, rate));
            }
        }
        let r = &self.requests;
        if !(r.rate_hz.is_finite() && r.rate_hz > 0.0) {
            return Err(invalid(
                "requests.rate_hz",
                format!("positive, got {}", r.rate_hz),
            ));
        }
        if r.burst == 0 {
            return Err(invalid("requests.burst", "at least 1"));
        }
        if !(r.timeout_s.is_finite() && r.timeout_s > 0.0) {
            return Err(invalid(
                "requests.timeout_s",
                format!("positive, got {}", r.timeout_s),
            ));
        }
        let l = &self.link_loss;
        if !(l.land_after_s.is_finite() && l.land_after_s >= 0.0) {
            return Err(invalid(
                "link_loss.land_after_s",
                format!("zero or more seconds, got {}", l.land_after_s),
            ));
        }
        Ok(BridgeParams {
            config: self.clone(),
            telemetry,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<BridgeConfig, toml::de::Error> {
        toml::from_str(text)
    }

    #[test]
    fn the_defaults_publish_the_estimate_status_mission_and_truth() {
        let p = BridgeConfig::default().validate().expect("valid");
        let topics: Vec<_> = p.telemetry.iter().map(|(t, _)| t.name()).collect();
        assert_eq!(topics, ["estimate", "mission", "status", "truth"]);
        assert!(p.config.requests.enabled);
        assert_eq!(p.config.link_loss.action, LinkLossAction::HoldThenLand);
    }

    #[test]
    fn unknown_keys_and_topics_are_refused_by_name() {
        let e = parse("insecur = true\n").expect_err("typo");
        assert!(e.to_string().contains("insecur"), "{e}");
        let e = parse("[requests]\nrate = 3.0\n").expect_err("typo");
        assert!(e.to_string().contains("rate"), "{e}");
        let c = parse("[telemetry]\nestimates = 5.0\n").expect("parses");
        let e = c.validate().expect_err("no such topic");
        assert!(
            e.to_string().starts_with("bridge.telemetry.estimates"),
            "{e}"
        );
        let c = parse("[telemetry]\ncontrol = 5.0\n").expect("parses");
        assert!(
            c.validate().is_err(),
            "the launcher's control topic is not published"
        );
        let e = parse("[link_loss]\naction = \"hover\"\n").expect_err("bad action");
        assert!(e.to_string().contains("hover"), "{e}");
    }

    #[test]
    fn a_zero_rate_switches_a_topic_off_and_bad_numbers_are_refused() {
        let c = parse("[telemetry]\nestimate = 0.0\nimu = 100.0\nstatus = 1.0\n").expect("parses");
        let p = c.validate().expect("valid");
        assert!(p.telemetry.iter().all(|(t, _)| *t != Topic::Estimate));
        assert!(p.telemetry.contains(&(Topic::Imu, 100.0)));
        assert!(p.telemetry.contains(&(Topic::Status, 1.0)), "overridden");
        assert!(
            p.telemetry.contains(&(Topic::Mission, 10.0)),
            "the defaults stay"
        );
        for bad in [
            "[telemetry]\nestimate = -1.0\n",
            "[telemetry]\nestimate = nan\n",
            "[requests]\nrate_hz = 0.0\n",
            "[requests]\nburst = 0\n",
            "[requests]\ntimeout_s = inf\n",
            "[link_loss]\nland_after_s = -1.0\n",
            "key_prefix = \"se3/**\"\n",
        ] {
            let c = parse(bad).expect("parses");
            assert!(c.validate().is_err(), "{bad}");
        }
    }
}
