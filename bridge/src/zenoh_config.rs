//! The Zenoh configuration the bridge and its clients run with: Zenoh's own file
//! (JSON5) as it is, or the loopback defaults.

use std::path::Path;

use anyhow::{Context, Result};

/// The bridge's default endpoint (a router on loopback).
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// The bridge's Zenoh configuration: `file`, or a router listening on
/// [`DEFAULT_ENDPOINT`] with multicast scouting off.
pub fn bridge(file: Option<&Path>) -> Result<zenoh::Config> {
    match file {
        Some(f) => load(f),
        None => defaults("router", "listen/endpoints"),
    }
}

/// A client's Zenoh configuration: `file`, or a client of [`DEFAULT_ENDPOINT`] with
/// multicast scouting off.
pub fn client(file: Option<&Path>) -> Result<zenoh::Config> {
    match file {
        Some(f) => load(f),
        None => defaults("client", "connect/endpoints"),
    }
}

fn load(f: &Path) -> Result<zenoh::Config> {
    zenoh::Config::from_file(f)
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("invalid Zenoh config {}", f.display()))
}

fn defaults(mode: &str, endpoints: &str) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v)
            .map_err(|e| anyhow::anyhow!("cannot set {k}: {e}"))
    };
    set(&mut c, "mode", &format!("{mode:?}"))?;
    set(&mut c, endpoints, &format!("[{DEFAULT_ENDPOINT:?}]"))?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    Ok(c)
}

/// A value of `c` as JSON (`None`: unset or not a key).
pub fn get(c: &zenoh::Config, key: &str) -> Option<serde_json::Value> {
    let text = c.get_json(key).ok()?;
    serde_json::from_str(&text).ok()
}

/// What `c` exposes (see [`crate::security`]).
pub fn exposure(c: &zenoh::Config) -> crate::security::Exposure {
    crate::security::exposure(|k| get(c, k))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::security::RequestGate;

    #[test]
    fn the_defaults_are_loopback_without_authentication() {
        let e = exposure(&bridge(None).expect("defaults"));
        assert!(e.loopback_only && !e.usrpwd, "{e:?}");
        assert_eq!(e.endpoints, [DEFAULT_ENDPOINT]);
        assert_eq!(
            crate::security::request_gate(&e, true),
            Ok(RequestGate::InsecureLoopback)
        );
        let c = exposure(&client(None).expect("defaults"));
        assert!(c.loopback_only);
    }

    #[test]
    fn a_zenoh_file_is_read_as_it_is() {
        let dir = std::env::temp_dir().join(format!("se3-bridge-zcfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let f = dir.join("z.json5");
        std::fs::write(
            &f,
            r#"{ mode: "router", listen: { endpoints: ["tcp/0.0.0.0:7999"] },
                 transport: { auth: { usrpwd: { dictionary_file: "/nonexistent/users.txt" } } },
                 access_control: { enabled: true, default_permission: "deny" } }"#,
        )
        .expect("write");
        let e = exposure(&bridge(Some(&f)).expect("valid"));
        assert!(e.usrpwd && e.access_control && !e.loopback_only, "{e:?}");
        std::fs::write(&f, "{ mode: \"router\", listn: {} }").expect("write");
        let err = bridge(Some(&f)).expect_err("unknown key");
        assert!(format!("{err:#}").contains("z.json5"), "{err:#}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
