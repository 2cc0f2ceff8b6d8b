//! The stack beyond the host: `se3 run --bridge FILE` with se3-bridge, and a
//! third-party Zenoh peer — the Python `eclipse-zenoh` package (`.ci/run`'s venv)
//! running `tests/python/ground_station.py` — as the ground station. Loopback only,
//! multicast scouting off.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use se3_core::topics::Topic;
use se3_tests::python::{python, run_python, script};
use se3_tests::stack::{self, config, config_with, run_args, wait_for};
use se3_tools::run;
use se3_tools::topics::{self, AnyInlet, Target};

/// A mission stack without a mission, standing on its pad: it waits for the operator.
const ON_THE_PAD: &str = "[reference]\nkind = \"commander\"\n[plant.ground]\nenabled = true\n\
     [initial]\nposition_m = [0.0, 0.0, 0.0]\nvelocity_body_m_s = [0.0, 0.0, 0.0]\n\
     angular_velocity_rad_s = [0.0, 0.0, 0.0]\n\
     attitude_rows = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n";

/// A free TCP port on loopback (free when asked; the bridge takes it moments later).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn dir_for(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(stack::unique(tag));
    std::fs::create_dir_all(&d).expect("test dir");
    d
}

/// The router's Zenoh config: `listen` on loopback, user/password logins and the access
/// rules of docs/bridge.md (observers read, operators also send requests and hold the link).
fn secure_zenoh_config(dir: &Path, port: u16) -> PathBuf {
    let users = dir.join("users.txt");
    std::fs::write(&users, "operator:op-secret\nobserver:obs-secret\n").expect("users");
    let text =
        std::fs::read_to_string(stack::workspace_dir().join("config/bridge/zenoh-secure.json5"))
            .expect("config/bridge/zenoh-secure.json5")
            .replace("tcp/0.0.0.0:7447", &format!("tcp/127.0.0.1:{port}"))
            .replace(
                "\"config/bridge/users.txt\"",
                &format!("{:?}", users.display().to_string()),
            );
    let f = dir.join("zenoh.json5");
    std::fs::write(&f, text).expect("zenoh config");
    f
}

/// Waits until something listens on `port`.
fn wait_for_listener(port: u16) {
    wait_for(Duration::from_secs(20), || {
        std::net::TcpStream::connect(("127.0.0.1", port)).ok()
    })
    .unwrap_or_else(|| panic!("no bridge listening on port {port}"));
}

/// The commander's flight state as the stack publishes it locally.
struct StateWatch {
    inlet: AnyInlet,
    _attached: topics::Attached,
    last: Option<String>,
}

impl StateWatch {
    fn open(target: &Target) -> Self {
        let attached = topics::attach(target).expect("attach");
        let inlet = wait_for(Duration::from_secs(20), || {
            AnyInlet::open(&attached, Topic::Mission).ok()
        })
        .expect("the mission topic");
        Self {
            inlet,
            _attached: attached,
            last: None,
        }
    }

    /// The newest state.
    fn state(&mut self) -> Option<String> {
        self.next_states();
        self.last.clone()
    }

    /// The states published since the last look, in order.
    fn next_states(&mut self) -> Vec<String> {
        let mut v = Vec::new();
        while let Some(m) = self.inlet.take().expect("mission") {
            if let Some(s) = m.json["state_name"].as_str() {
                v.push(s.to_string());
            }
        }
        if let Some(s) = v.last() {
            self.last = Some(s.clone());
        }
        v
    }

    /// When the commander was first seen in `state` from now on (waiting up to `within`).
    fn wait_for(&mut self, state: &str, within: Duration) -> Option<Instant> {
        wait_for(within, || {
            self.next_states()
                .iter()
                .any(|s| s == state)
                .then(Instant::now)
        })
    }
}

#[test]
fn over_zenoh_only_an_operator_flies_the_vehicle_and_a_cut_operator_link_ends_in_hold_then_landing()
{
    let Some(py) = python() else { return };
    let _one_stack_at_a_time = stack::exclusive();
    let dir = dir_for("br1");
    let port = free_port();
    let zenoh = secure_zenoh_config(&dir, port);
    let bridge = dir.join("bridge.toml");
    std::fs::write(
        &bridge,
        format!(
            "zenoh_config = {:?}\n[requests]\nrate_hz = 5.0\nburst = 5\n[link_loss]\nland_after_s = 2.0\n",
            zenoh.display().to_string()
        ),
    )
    .expect("bridge file");
    let mut args = run_args(&config("stack.toml"), "br1");
    (args.lockstep, args.realtime, args.quiet) = (false, true, true);
    args.scenario.config = Some(config_with("br1", ON_THE_PAD));
    args.scenario.duration = Some(60.0);
    args.bridge = Some(bridge);
    let target = Target {
        instance: args.instance.clone().expect("instance"),
        iceoryx_prefix: args.iceoryx_prefix.clone(),
    };
    let shutdown = Arc::new(AtomicBool::new(false));
    let flag = shutdown.clone();
    let stack_args = args.clone();
    let stack = std::thread::spawn(move || run::launch(&stack_args, &flag));
    wait_for_listener(port);
    let mut watch = StateWatch::open(&target);
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let gs = script("ground_station.py");
    let gs = gs.to_str().expect("path");
    let common = ["--endpoint", &endpoint, "--instance", &target.instance];

    // A wrong password: no session (or, if one opened, nothing of the stack in it).
    let wrong = run_python(
        &py,
        &[
            &[gs, "wrong-password"][..],
            &common,
            &["--user", "operator", "--password", "guess"],
        ]
        .concat(),
    );
    assert!(
        wrong["opened"] == false || wrong["estimates"] == 0,
        "a wrong password got in: {wrong}"
    );

    // An observer reads the telemetry, decoded with the schema the bridge serves, but the
    // access rules drop its request: no reply, and the vehicle stays disarmed.
    let obs = run_python(
        &py,
        &[
            &[gs, "observer"][..],
            &common,
            &["--user", "observer", "--password", "obs-secret"],
        ]
        .concat(),
    );
    assert!(obs["estimates"].as_u64() >= Some(20), "{obs}");
    assert_eq!(
        obs["encoding"].as_str(),
        Some("application/protobuf;stateestimate.StateEstimate"),
        "{obs}"
    );
    assert!(
        obs["request_reply"].is_null(),
        "an observer's request was answered: {obs}"
    );
    assert_eq!(watch.state().as_deref(), Some("disarmed"));

    // The operator: a volley over the rate limit, then arm, take off, go to a point.
    let op = run_python(
        &py,
        &[
            &[gs, "operator"][..],
            &common,
            &["--user", "operator", "--password", "op-secret"],
            &[
                "--volley",
                "12",
                "--volley-pause",
                "1.5",
                "--goto",
                "1.0",
                "0.0",
                "-1.0",
                "--cut",
            ],
        ]
        .concat(),
    );
    let cut = Instant::now();
    let volley: Vec<&str> = op["volley"]
        .as_array()
        .expect("volley")
        .iter()
        .map(|v| v.as_str().unwrap_or("none"))
        .collect();
    let limited = volley.iter().filter(|o| **o == "rate-limited").count();
    assert!(
        (5..=6).contains(&(volley.len() - limited)) && limited >= 6,
        "burst 5 at 5/s: {volley:?}"
    );
    assert!(
        volley
            .iter()
            .all(|o| *o == "rate-limited" || *o == "accepted" || *o == "refused"),
        "{volley:?}"
    );
    for step in ["arm", "takeoff", "goto"] {
        assert_eq!(op[step]["outcome"], "accepted", "{step}: {op}");
    }
    assert_eq!(op["reached"], true, "the go-to was not flown: {op}");
    let p: Vec<f64> = op["position"]
        .as_array()
        .expect("position")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect();
    let err = ((p[0] - 1.0).powi(2) + p[1].powi(2) + (p[2] + 1.0).powi(2)).sqrt();
    assert!(err < 0.15, "{p:?}");

    // The ground station ended without a word (its link cut): hold, then, after
    // land_after_s = 2 s without the link, land.
    let landing = watch
        .wait_for("landing", Duration::from_secs(10))
        .expect("no landing after the link was cut");
    let held = landing.duration_since(cut);
    assert!(
        held >= Duration::from_millis(1500),
        "landed after {held:?}: the hold came first"
    );
    assert!(
        watch.wait_for("landed", Duration::from_secs(20)).is_some(),
        "never landed: {:?}",
        watch.state()
    );
    shutdown.store(true, Ordering::Relaxed);
    let outcome = stack
        .join()
        .expect("the stack thread")
        .expect("the stack ran");
    let bridge = &outcome.summary.processes["se3-bridge"];
    assert_eq!(bridge.exit, "exit code 0", "{:?}", bridge.exit);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Starts a realtime stack with an insecure telemetry-only bridge on `port` (and
/// connected to `join`, a bridge already up).
fn bridged_stack(
    tag: &str,
    scenario: PathBuf,
    port: u16,
    join: Option<u16>,
) -> (
    Arc<AtomicBool>,
    std::thread::JoinHandle<anyhow::Result<run::RunOutcome>>,
) {
    let dir = dir_for(tag);
    let connect = join.map_or(String::new(), |p| {
        format!(", connect: {{ endpoints: [\"tcp/127.0.0.1:{p}\"] }}")
    });
    let zenoh = dir.join("zenoh.json5");
    std::fs::write(
        &zenoh,
        format!(
            "{{ mode: \"router\", listen: {{ endpoints: [\"tcp/127.0.0.1:{port}\"] }}{connect},\n\
             scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }} }}"
        ),
    )
    .expect("zenoh config");
    let bridge = dir.join("bridge.toml");
    std::fs::write(
        &bridge,
        format!(
            "zenoh_config = {:?}\n[requests]\nenabled = false\n",
            zenoh.display().to_string()
        ),
    )
    .expect("bridge file");
    let mut args = run_args(&config("stack.toml"), tag);
    (args.lockstep, args.realtime, args.quiet) = (false, true, true);
    args.scenario.config = Some(scenario);
    args.scenario.duration = Some(20.0);
    args.bridge = Some(bridge);
    let shutdown = Arc::new(AtomicBool::new(false));
    let flag = shutdown.clone();
    (
        shutdown,
        std::thread::spawn(move || run::launch(&args, &flag)),
    )
}

#[test]
fn two_bridged_stacks_are_seen_side_by_side_under_their_instances_and_never_mix() {
    let Some(py) = python() else { return };
    let _these_two_stacks_only = stack::exclusive();
    let (port_a, port_b) = (free_port(), free_port());
    // `a` flies the paper's trajectory; `b` stands on its pad.
    let (stop_a, a) = bridged_stack("br2a", config("stack.toml"), port_a, None);
    wait_for_listener(port_a);
    let (stop_b, b) = bridged_stack(
        "br2b",
        config_with("br2b", ON_THE_PAD),
        port_b,
        Some(port_a),
    );
    wait_for_listener(port_b);
    let (ia, ib) = (stack::unique("br2a"), stack::unique("br2b"));
    let endpoint = format!("tcp/127.0.0.1:{port_a}");
    // Give both stacks time to fly (the bridge of `b` reaches the client through `a`'s).
    std::thread::sleep(Duration::from_secs(4));
    let seen = run_python(
        &py,
        &[
            script("ground_station.py").to_str().expect("path"),
            "watch",
            "--endpoint",
            &endpoint,
            "--instances",
            &ia,
            &ib,
            "--duration",
            "3",
        ],
    );
    stop_a.store(true, Ordering::Relaxed);
    stop_b.store(true, Ordering::Relaxed);
    let (ka, kb) = (format!("se3/{ia}/estimate"), format!("se3/{ib}/estimate"));
    let keys: Vec<&String> = seen.as_object().expect("object").keys().collect();
    assert_eq!(keys.len(), 2, "exactly the two stacks: {keys:?}");
    // 50 Hz each for 3 s.
    for k in [&ka, &kb] {
        assert!(seen[k]["n"].as_u64() >= Some(100), "{k}: {seen}");
    }
    assert!(
        seen[&ka]["max_speed"].as_f64() > Some(0.5),
        "a flies the paper's trajectory: {seen}"
    );
    assert!(
        seen[&kb]["max_speed"].as_f64() < Some(0.1),
        "b stands on its pad; a's estimates under its key would move: {seen}"
    );
    let last = seen[&kb]["last"].as_array().expect("last");
    assert!(
        last.iter()
            .all(|v| v.as_f64().is_some_and(|x| x.abs() < 0.1)),
        "{seen}"
    );
    for h in [a, b] {
        h.join().expect("thread").expect("the stack ran");
    }
}

/// `se3-bridge serve` with the given `[bridge]` and Zenoh config; its exit code and stderr.
fn serve_once(tag: &str, bridge: &str, zenoh: &str, extra: &[&str]) -> (Option<i32>, String) {
    let dir = dir_for(tag);
    let z = dir.join("zenoh.json5");
    std::fs::write(&z, zenoh).expect("zenoh config");
    let cfg = dir.join("scenario.toml");
    std::fs::write(
        &cfg,
        format!(
            "[bridge]\nzenoh_config = {:?}\n{bridge}",
            z.display().to_string()
        ),
    )
    .expect("config");
    let out = std::process::Command::new(stack::ensure_binaries().join("se3-bridge"))
        .args(["serve", "--config"])
        .arg(&cfg)
        .args(["--instance", &stack::unique(tag)])
        .args(extra)
        .output()
        .expect("se3-bridge runs");
    let _ = std::fs::remove_dir_all(&dir);
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn the_request_interface_does_not_open_without_authentication_unless_insecure_on_loopback() {
    let wide = "{ mode: \"router\", listen: { endpoints: [\"tcp/0.0.0.0:0\"] }, scouting: { multicast: { enabled: false } } }";
    let (code, err) = serve_once("br3a", "", wide, &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("needs authentication"), "{err}");
    // --insecure is not enough off loopback.
    let (code, err) = serve_once("br3b", "", wide, &["--insecure"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("only allowed with every endpoint on loopback"),
        "{err}"
    );
    // A misspelt key of [bridge] is named.
    let (code, err) = serve_once("br3c", "[bridge.requests]\nrate = 3.0\n", wide, &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("rate"), "{err}");
}

/// A test CA and certificates signed by it (`openssl`), in `dir`: `ca.pem`, and
/// `<name>.pem` / `<name>.key` for each name (the server's: `localhost`).
fn certificates(dir: &Path, names: &[&str]) -> bool {
    let openssl = |args: &[&str]| {
        std::process::Command::new("openssl")
            .current_dir(dir)
            .args(args)
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if !openssl(&["version"]) {
        assert!(
            std::env::var_os("CI").is_none(),
            "openssl is missing: .ci/run installs it"
        );
        eprintln!("SKIPPED: no openssl to make the test certificates");
        return false;
    }
    std::fs::write(
        dir.join("ext"),
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n",
    )
    .expect("ext");
    let days = ["-days", "2"];
    assert!(openssl(
        &[
            &[
                "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key"
            ][..],
            &["-out", "ca.pem", "-subj", "/CN=se3-test-ca"],
            &days
        ]
        .concat()
    ));
    for n in names {
        let (key, csr, pem, subj) = (
            format!("{n}.key"),
            format!("{n}.csr"),
            format!("{n}.pem"),
            format!("/CN={n}"),
        );
        assert!(openssl(&[
            "req", "-newkey", "rsa:2048", "-nodes", "-keyout", &key, "-out", &csr, "-subj", &subj
        ]));
        assert!(openssl(
            &[
                &[
                    "x509", "-req", "-in", &csr, "-CA", "ca.pem", "-CAkey", "ca.key"
                ][..],
                &["-CAcreateserial", "-out", &pem, "-extfile", "ext"],
                &days
            ]
            .concat()
        ));
    }
    true
}

#[test]
fn with_mutual_tls_only_certified_peers_get_in_and_their_common_names_decide_who_may_request() {
    let Some(py) = python() else { return };
    let dir = dir_for("br4");
    if !certificates(&dir, &["localhost", "operator", "observer"]) {
        return;
    }
    let port = free_port();
    let file = |n: &str| dir.join(n).display().to_string();
    // Mutual TLS, no passwords: the certificate's common name is the subject of the rules.
    let zenoh = format!(
        "{{ mode: \"router\", listen: {{ endpoints: [\"tls/localhost:{port}\"] }},\n\
         scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},\n\
         transport: {{ link: {{ tls: {{ listen_certificate: {:?}, listen_private_key: {:?},\n\
           root_ca_certificate: {:?}, enable_mtls: true }} }} }},\n\
         access_control: {{ enabled: true, default_permission: \"deny\",\n\
           rules: [ {{ id: \"operate\", permission: \"allow\", flows: [\"ingress\", \"egress\"],\n\
                      messages: [\"query\", \"reply\"], key_exprs: [\"se3/*/operator\"] }} ],\n\
           subjects: [ {{ id: \"operators\", cert_common_names: [\"operator\"] }} ],\n\
           policies: [ {{ rules: [\"operate\"], subjects: [\"operators\"] }} ] }} }}",
        file("localhost.pem"),
        file("localhost.key"),
        file("ca.pem"),
    );
    std::fs::write(dir.join("zenoh.json5"), zenoh).expect("zenoh config");
    let cfg = dir.join("scenario.toml");
    std::fs::write(
        &cfg,
        format!("[bridge]\nzenoh_config = {:?}\n", file("zenoh.json5")),
    )
    .expect("config");
    // The bridge alone (no stack): a request that gets through is answered `no-commander`.
    let instance = stack::unique("br4");
    let mut bridge = std::process::Command::new(stack::ensure_binaries().join("se3-bridge"))
        .args(["serve", "--config"])
        .arg(&cfg)
        .args(["--instance", &instance])
        .env("SE3_LOG", "error")
        .spawn()
        .expect("se3-bridge runs");
    wait_for_listener(port);
    let endpoint = format!("tls/localhost:{port}");
    let gs = script("ground_station.py");
    let ask = |who: Option<&str>| {
        let mut a = vec![
            gs.to_str().expect("path").to_string(),
            "request".into(),
            "--endpoint".into(),
            endpoint.clone(),
            "--instance".into(),
            instance.clone(),
            "--ca".into(),
            file("ca.pem"),
        ];
        if let Some(w) = who {
            a.extend(["--cert".into(), file(&format!("{w}.pem"))]);
            a.extend(["--key".into(), file(&format!("{w}.key"))]);
        }
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        run_python(&py, &a)
    };
    // Zenoh may take a moment after it listens before the queryable is declared.
    let operator = wait_for(Duration::from_secs(10), || {
        let r = ask(Some("operator"));
        (!r["reply"].is_null()).then_some(r)
    })
    .expect("the operator's request was never answered");
    assert_eq!(operator["reply"]["outcome"], "no-commander", "{operator}");
    let observer = ask(Some("observer"));
    assert_eq!(
        observer["opened"], true,
        "a certified observer gets in: {observer}"
    );
    assert!(
        observer["reply"].is_null(),
        "but may not request: {observer}"
    );
    let anonymous = ask(None);
    assert_eq!(
        anonymous["opened"], false,
        "no certificate, no session: {anonymous}"
    );
    stack::signal(bridge.id() as i32, libc::SIGINT);
    let status = bridge.wait().expect("the bridge stops");
    assert_eq!(status.code(), Some(0), "{status}");
    let _ = std::fs::remove_dir_all(&dir);
}
