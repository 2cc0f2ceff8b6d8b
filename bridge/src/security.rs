//! Whether the bridge may open its request interface: read from the Zenoh
//! configuration it runs with (pure; the values come through a getter so the rule
//! is tested without Zenoh).
//!
//! The rule: requests need authentication — Zenoh's user/password
//! (`transport.auth.usrpwd.dictionary_file`: the peers it accepts) or mutual TLS
//! (`transport.link.tls.enable_mtls` with only `tls/` listeners) — unless the bridge
//! is told `insecure` *and* every endpoint it listens on or connects to is on
//! loopback. Who may send requests once authenticated is Zenoh's access control
//! (`access_control`): without it, every authenticated peer may.

use serde_json::Value;

/// What the Zenoh configuration exposes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Exposure {
    /// Peers must log in with a user and password from a dictionary.
    pub usrpwd: bool,
    /// Peers must show a certificate of the configured CA on every listener.
    pub mutual_tls: bool,
    /// `access_control.enabled`.
    pub access_control: bool,
    /// The listen and connect endpoints (Zenoh's defaults when none: every interface
    /// for a peer or router).
    pub endpoints: Vec<String>,
    /// Every endpoint is on loopback (127.0.0.0/8, ::1, localhost) and there is no
    /// listener on Zenoh's default (every interface).
    pub loopback_only: bool,
}

/// Reads the [`Exposure`] through `get(key)` (a Zenoh config key such as
/// `"transport/auth/usrpwd/dictionary_file"`, its value as JSON).
pub fn exposure(get: impl Fn(&str) -> Option<Value>) -> Exposure {
    let mode = get("mode")
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_else(|| "peer".to_string());
    let listen = endpoints(get("listen/endpoints"), &mode);
    let connect = endpoints(get("connect/endpoints"), &mode).unwrap_or_default();
    let usrpwd = get("transport/auth/usrpwd/dictionary_file").is_some_and(|v| !v.is_null());
    let mtls_on = get("transport/link/tls/enable_mtls").is_some_and(|v| v == Value::Bool(true));
    let default_listener = listen.is_none() && mode != "client";
    let listen = listen.unwrap_or_default();
    let mutual_tls = mtls_on && !default_listener && listen.iter().all(|e| e.starts_with("tls/"));
    let access_control = get("access_control/enabled").is_some_and(|v| v == Value::Bool(true));
    let all: Vec<String> = listen.iter().chain(&connect).cloned().collect();
    let loopback_only = !default_listener && all.iter().all(|e| is_loopback(e));
    Exposure {
        usrpwd,
        mutual_tls,
        access_control,
        endpoints: all,
        loopback_only,
    }
}

/// Endpoints as a list, or Zenoh's mode-dependent form (`{router: [...], peer: [...]}`).
fn endpoints(v: Option<Value>, mode: &str) -> Option<Vec<String>> {
    let v = match v? {
        Value::Object(m) => m.get(mode)?.clone(),
        other => other,
    };
    let list = v.as_array()?;
    Some(
        list.iter()
            .filter_map(|e| e.as_str().map(str::to_string))
            .collect(),
    )
}

/// `tcp/127.0.0.1:7447`, `tls/[::1]:7447`, `tcp/localhost:7447` (metadata after `?` or `#` ignored).
pub fn is_loopback(endpoint: &str) -> bool {
    let Some((_, address)) = endpoint.split_once('/') else {
        return false;
    };
    let address = address.split(['?', '#']).next().unwrap_or("");
    let host = match address.rsplit_once(':') {
        Some((h, _)) => h,
        None => address,
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// How the request interface opens.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum RequestGate {
    /// Authenticated peers only (`access_control`: the rules say which may send requests).
    Authenticated { access_control: bool },
    /// Without authentication, on loopback only (`insecure`).
    InsecureLoopback,
}

/// Whether the request interface may open (the refusal says what to change).
pub fn request_gate(e: &Exposure, insecure: bool) -> Result<RequestGate, String> {
    if e.usrpwd || e.mutual_tls {
        return Ok(RequestGate::Authenticated {
            access_control: e.access_control,
        });
    }
    if !insecure {
        return Err(
            "the request interface needs authentication: set transport.auth.usrpwd.dictionary_file \
             (or mutual TLS) in the Zenoh config, or bridge.insecure = true with every endpoint on \
             loopback; bridge.requests.enabled = false publishes telemetry only"
                .to_string(),
        );
    }
    if !e.loopback_only {
        return Err(format!(
            "insecure requests are only allowed with every endpoint on loopback; endpoints: {}",
            if e.endpoints.is_empty() {
                "Zenoh's default (every interface)".to_string()
            } else {
                e.endpoints.join(", ")
            }
        ));
    }
    Ok(RequestGate::InsecureLoopback)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn from(v: Value) -> Exposure {
        exposure(|key| {
            let mut cur = &v;
            for part in key.split('/') {
                cur = cur.get(part)?;
            }
            Some(cur.clone())
        })
    }

    #[test]
    fn loopback_endpoints_are_recognised() {
        for e in [
            "tcp/127.0.0.1:7447",
            "tcp/127.3.2.1:1",
            "tls/[::1]:7447",
            "tcp/localhost:7447",
            "tcp/127.0.0.1:7447?iface=lo",
        ] {
            assert!(is_loopback(e), "{e}");
        }
        for e in [
            "tcp/0.0.0.0:7447",
            "tcp/[::]:7447",
            "tcp/192.168.1.2:7447",
            "tls/example.com:7447",
            "nonsense",
        ] {
            assert!(!is_loopback(e), "{e}");
        }
    }

    #[test]
    fn requests_need_authentication_unless_insecure_on_loopback() {
        let open = from(json!({"mode": "router", "listen": {"endpoints": ["tcp/127.0.0.1:7447"]}}));
        assert!(open.loopback_only && !open.usrpwd);
        assert!(request_gate(&open, false).is_err());
        assert_eq!(request_gate(&open, true), Ok(RequestGate::InsecureLoopback));
        let wide = from(json!({"mode": "router", "listen": {"endpoints": ["tcp/0.0.0.0:7447"]}}));
        let e = request_gate(&wide, true).expect_err("not loopback");
        assert!(e.contains("tcp/0.0.0.0:7447"), "{e}");
        // No listen endpoints: Zenoh's default listener is on every interface.
        let default = from(json!({"mode": "peer"}));
        assert!(!default.loopback_only);
        assert!(request_gate(&default, true).is_err());
        // Connecting out to a router elsewhere is not loopback either.
        let out = from(json!({"mode": "client", "connect": {"endpoints": ["tcp/10.0.0.1:7447"]}}));
        assert!(request_gate(&out, true).is_err());
    }

    #[test]
    fn a_password_dictionary_or_mutual_tls_opens_requests_anywhere() {
        let pw = from(json!({
            "mode": "router",
            "listen": {"endpoints": ["tcp/0.0.0.0:7447"]},
            "transport": {"auth": {"usrpwd": {"dictionary_file": "users.txt"}}},
            "access_control": {"enabled": true},
        }));
        assert_eq!(
            request_gate(&pw, false),
            Ok(RequestGate::Authenticated {
                access_control: true
            })
        );
        let mtls = from(json!({
            "mode": "router",
            "listen": {"endpoints": {"router": ["tls/0.0.0.0:7448"]}},
            "transport": {"link": {"tls": {"enable_mtls": true}}},
        }));
        assert!(mtls.mutual_tls);
        assert_eq!(
            request_gate(&mtls, false),
            Ok(RequestGate::Authenticated {
                access_control: false
            })
        );
        // Mutual TLS does not cover a plain TCP listener beside it.
        let mixed = from(json!({
            "mode": "router",
            "listen": {"endpoints": ["tls/0.0.0.0:7448", "tcp/0.0.0.0:7447"]},
            "transport": {"link": {"tls": {"enable_mtls": true}}},
        }));
        assert!(!mixed.mutual_tls);
        assert!(request_gate(&mixed, false).is_err());
    }
}
