//! The remote clients: `se3 echo|hz|cmd --zenoh` (run as `se3-bridge echo|hz|cmd`)
//! read a bridged stack's telemetry and send it operator requests from any host
//! that reaches the bridge, and `se3-bridge link` holds an operator link.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use se3_core::topics::Topic;
use se3_tools::cmd::CmdRequest;
use se3_tools::topics::{HzMeter, HzStats, flatten, parse_topic};
use serde::Serialize;
use zenoh::Wait;
use zenoh::bytes::Encoding;

use crate::keys::Keys;
use crate::request::{WireReply, WireRequest};

/// Exit code: no Zenoh connection, or no bridge for the instance.
pub const EXIT_NO_BRIDGE: i32 = 1;

/// Which bridged stack, and how to reach it.
#[derive(Clone, Debug, clap::Args)]
pub struct Remote {
    /// Zenoh client configuration (JSON5, Zenoh's format: `connect.endpoints`, TLS, the
    /// user and password). Default: a client of tcp/127.0.0.1:7447.
    #[arg(long = "zenoh", value_name = "FILE", global = true)]
    pub zenoh_config: Option<PathBuf>,
    /// Stack instance.
    #[arg(long, value_name = "NAME", default_value = "default", global = true)]
    pub instance: String,
    /// The bridge's key prefix (`bridge.key_prefix`).
    #[arg(long, value_name = "PREFIX", default_value = "se3", global = true)]
    pub key_prefix: String,
}

/// An open session with the stack's keys.
struct Connected {
    session: zenoh::Session,
    keys: Keys,
}

fn connect(r: &Remote) -> Result<Option<Connected>> {
    let keys = Keys::new(&r.key_prefix, &r.instance).map_err(anyhow::Error::msg)?;
    let cfg = crate::zenoh_config::client(r.zenoh_config.as_deref())?;
    let session = match zenoh::open(cfg).wait() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("se3: cannot connect to Zenoh: {e}");
            return Ok(None);
        }
    };
    // The bridge's liveliness token says whether it is there.
    let replies = session
        .liveliness()
        .get(keys.bridge())
        .timeout(Duration::from_secs(3))
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot query the bridge's liveliness: {e}"))?;
    if replies.recv().is_err() {
        eprintln!(
            "se3: no bridge for instance {:?} (no {}): is se3-bridge running, and may this user see it?",
            r.instance,
            keys.bridge()
        );
        return Ok(None);
    }
    Ok(Some(Connected { session, keys }))
}

impl Connected {
    /// Whether the bridge publishes `topic` (it serves the schemas of those it does).
    fn publishes(&self, topic: Topic) -> Result<bool> {
        let replies = self
            .session
            .get(self.keys.schema(topic))
            .timeout(Duration::from_secs(3))
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot query the bridge's schemas: {e}"))?;
        Ok(std::iter::from_fn(|| replies.recv().ok()).any(|r| r.result().is_ok()))
    }

    /// [`Connected::publishes`], said when not.
    fn require(&self, topic: Topic) -> Result<bool> {
        let yes = self.publishes(topic)?;
        if !yes {
            eprintln!(
                "se3: the bridge of {:?} does not publish {} (add it to [bridge.telemetry])",
                self.keys.root(),
                topic.name()
            );
        }
        Ok(yes)
    }
}

/// `se3 echo --zenoh`: prints a topic's messages as `se3 echo` does.
pub fn echo(
    r: &Remote,
    topic: &str,
    json: bool,
    count: Option<u64>,
    duration: Option<f64>,
    shutdown: &AtomicBool,
    out: &mut impl Write,
) -> Result<i32> {
    let topic = parse_topic(topic)?;
    let desc = crate::telemetry::descriptor(topic)?;
    let Some(c) = connect(r)? else {
        return Ok(EXIT_NO_BRIDGE);
    };
    if !c.require(topic)? {
        return Ok(EXIT_NO_BRIDGE);
    }
    let sub = c
        .session
        .declare_subscriber(c.keys.telemetry(topic))
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot subscribe: {e}"))?;
    let started = Instant::now();
    let mut n = 0u64;
    while !shutdown.load(Ordering::Relaxed)
        && duration.is_none_or(|d| started.elapsed().as_secs_f64() < d)
    {
        let Ok(Some(sample)) = sub.recv_timeout(Duration::from_millis(50)) else {
            continue;
        };
        let m = crate::telemetry::decode(&desc, &sample.payload().to_bytes())?;
        let v = crate::telemetry::to_json(&m);
        if json {
            writeln!(out, "{v}")?;
        } else {
            let mut lines = Vec::new();
            flatten("", &v, &mut lines);
            let tick = crate::telemetry::header_of(&m).map_or(0, |h| h.tick);
            writeln!(out, "--- {} tick {tick}", topic.name())?;
            for l in lines {
                writeln!(out, "{l}")?;
            }
        }
        out.flush()?;
        n += 1;
        if count.is_some_and(|c| n >= c) {
            break;
        }
    }
    Ok(0)
}

/// One topic's rate, as `se3 hz` measures it, and the latency from the stack's
/// publish to receipt here (meaningful on the vehicle's host only: one clock).
#[derive(Clone, Debug, Serialize)]
pub struct RemoteHz {
    #[serde(flatten)]
    pub stats: HzStats,
    pub latency_p50_ms: Option<f64>,
    pub latency_p99_ms: Option<f64>,
    pub latency_max_ms: Option<f64>,
}

/// `se3 hz --zenoh`.
pub fn hz(
    r: &Remote,
    topics: &[String],
    duration: f64,
    json: bool,
    shutdown: &AtomicBool,
) -> Result<i32> {
    anyhow::ensure!(
        duration.is_finite() && duration > 0.0,
        "--duration must be positive, got {duration}"
    );
    let topics: Vec<Topic> = topics
        .iter()
        .map(|t| parse_topic(t))
        .collect::<Result<_>>()?;
    let Some(c) = connect(r)? else {
        return Ok(EXIT_NO_BRIDGE);
    };
    for t in &topics {
        if !c.require(*t)? {
            return Ok(EXIT_NO_BRIDGE);
        }
    }
    let hz = measure(&c, &topics, duration, shutdown)?;
    if json {
        se3_tools::outln!("{}", serde_json::to_string(&hz)?)?;
    } else {
        se3_tools::outln!(
            "{:<11} {:>8} {:>9} {:>11} {:>11} {:>11} {:>6}",
            "topic",
            "messages",
            "rate Hz",
            "lat p50 ms",
            "lat p99 ms",
            "lat max ms",
            "gaps"
        )?;
        let f = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |x| format!("{x:.d$}"));
        for h in &hz {
            se3_tools::outln!(
                "{:<11} {:>8} {:>9} {:>11} {:>11} {:>11} {:>6}",
                h.stats.topic,
                h.stats.messages,
                f(h.stats.rate_hz, 1),
                f(h.latency_p50_ms, 3),
                f(h.latency_p99_ms, 3),
                f(h.latency_max_ms, 3),
                h.stats.gaps
            )?;
        }
    }
    Ok(0)
}

fn measure(
    c: &Connected,
    topics: &[Topic],
    duration: f64,
    shutdown: &AtomicBool,
) -> Result<Vec<RemoteHz>> {
    let mut subs = Vec::new();
    for &t in topics {
        let sub = c
            .session
            .declare_subscriber(c.keys.telemetry(t))
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot subscribe: {e}"))?;
        let latency = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)
            .context("histogram")?;
        subs.push((
            t,
            crate::telemetry::descriptor(t)?,
            sub,
            HzMeter::default(),
            latency,
        ));
    }
    let started = Instant::now();
    while started.elapsed().as_secs_f64() < duration && !shutdown.load(Ordering::Relaxed) {
        let mut any = false;
        for (_, desc, sub, meter, latency) in &mut subs {
            while let Ok(Some(sample)) = sub.try_recv() {
                let now = se3_core::time::monotonic_ns();
                any = true;
                let m = crate::telemetry::decode(desc, &sample.payload().to_bytes())?;
                if let Some(h) = crate::telemetry::header_of(&m) {
                    meter.push(&h);
                    let _ = latency.record(now.saturating_sub(h.publish_time_ns).max(1));
                }
            }
        }
        if !any {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    Ok(subs
        .iter()
        .map(|(t, _, _, meter, lat)| {
            let ms = |q: f64| (!lat.is_empty()).then(|| lat.value_at_quantile(q) as f64 * 1e-6);
            RemoteHz {
                stats: meter.stats(t.name(), 0, 0),
                latency_p50_ms: ms(0.5),
                latency_p99_ms: ms(0.99),
                latency_max_ms: (!lat.is_empty()).then(|| lat.max() as f64 * 1e-6),
            }
        })
        .collect())
}

/// `se3 cmd --zenoh`: one request through the bridge; `se3 cmd`'s exit codes.
pub fn cmd(r: &Remote, request: &CmdRequest, timeout: f64, json: bool) -> Result<i32> {
    anyhow::ensure!(
        timeout.is_finite() && timeout > 0.0,
        "--timeout must be positive, got {timeout}"
    );
    let text = match request {
        CmdRequest::Waypoints { file } => Some(
            std::fs::read_to_string(file)
                .with_context(|| format!("cannot read {}", file.display()))?,
        ),
        _ => None,
    };
    let wire = WireRequest::from_cmd(request, text.as_deref())?;
    // The same checks as the bridge makes, before anything is sent.
    wire.to_operator_request()?;
    let Some(c) = connect(r)? else {
        return Ok(EXIT_NO_BRIDGE);
    };
    let reply = match send(&c.session, &c.keys, &wire, Duration::from_secs_f64(timeout))? {
        Some(reply) => reply,
        None => {
            eprintln!(
                "se3 cmd: {}: no reply within {timeout} s (does this user's access allow requests?)",
                wire.name()
            );
            return Ok(se3_tools::cmd::EXIT_NO_REPLY);
        }
    };
    if json {
        se3_tools::outln!("{}", serde_json::to_string(&reply)?)?;
    } else {
        se3_tools::outln!("{}", reply.reply.line())?;
    }
    Ok(reply.exit_code())
}

/// Sends one request; the bridge's reply, or `None` when none came within `timeout`.
pub fn send(
    session: &zenoh::Session,
    keys: &Keys,
    wire: &WireRequest,
    timeout: Duration,
) -> Result<Option<WireReply>> {
    let replies = session
        .get(keys.operator())
        .payload(serde_json::to_vec(wire)?)
        .encoding(Encoding::APPLICATION_JSON)
        .timeout(timeout)
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot send the request: {e}"))?;
    while let Ok(reply) = replies.recv() {
        match reply.result() {
            Ok(sample) => {
                let r: WireReply = serde_json::from_slice(&sample.payload().to_bytes())
                    .context("the bridge's reply is not a reply")?;
                return Ok(Some(r));
            }
            Err(e) => tracing::warn!("error reply: {:?}", e.payload().try_to_string()),
        }
    }
    Ok(None)
}

/// `se3-bridge link`: holds an operator link (a liveliness token) until Ctrl-C; when it
/// goes, the bridge reacts per `[bridge.link_loss]`.
pub fn link(r: &Remote, name: &str, shutdown: &AtomicBool) -> Result<i32> {
    crate::keys::check_chunk(name).map_err(anyhow::Error::msg)?;
    let Some(c) = connect(r)? else {
        return Ok(EXIT_NO_BRIDGE);
    };
    let _token = c
        .session
        .liveliness()
        .declare_token(c.keys.link(name))
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot declare the link token: {e}"))?;
    eprintln!(
        "se3: operator link {} up; Ctrl-C ends it",
        c.keys.link(name)
    );
    while !shutdown.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(0)
}
