//! Typed topic tools for a running stack (`se3 run`, or a driver with the
//! estimator and controller): `se3 topics` (services, publishers,
//! subscribers, rates, the instance's nodes), `se3 echo TOPIC` (decoded
//! messages, `--json` one object per line) and `se3 hz TOPIC…` (rate and
//! interval statistics from the publishers' own stamps, sequence gaps).
//!
//! Every tool subscribes with a polled subscriber (no listener, so the
//! publishers send it no wake-up) and never creates a service: it checks that
//! the topic exists first and says so if the stack is not running.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeState, NodeView};
use iceoryx2::prelude::{CallbackProgression, MessagingPattern, Service, ipc};
use se3_core::msg::{
    ActuatorCommand, ImuSample, Message, PoseFix, ProcessKind, StateEstimate, Status, VehicleTruth,
};
use se3_core::names;
use se3_core::topics::{self, Topic};
use se3_node::ports::{self, Inlet};
use se3_node::{channel, logging};
use serde::Serialize;

use crate::record::schema;

/// Which stack: instance and iceoryx2 prefix.
#[derive(Clone, Debug, clap::Args)]
pub struct Target {
    /// Stack instance.
    #[arg(long, value_name = "NAME", default_value = "default")]
    pub instance: String,
    /// iceoryx2 file prefix of the stack (default: iceoryx2's).
    #[arg(long, value_name = "PREFIX")]
    pub iceoryx_prefix: Option<String>,
}

/// `se3 topics`.
#[derive(Clone, Debug, clap::Args)]
pub struct TopicsArgs {
    #[command(flatten)]
    pub target: Target,
    /// Seconds over which the rates are measured.
    #[arg(long, value_name = "S", default_value_t = 1.0)]
    pub duration: f64,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `se3 echo`.
#[derive(Clone, Debug, clap::Args)]
pub struct EchoArgs {
    #[command(flatten)]
    pub target: Target,
    /// truth, imu, pose, estimate, command or status.
    pub topic: String,
    /// One JSON object per message and line.
    #[arg(long)]
    pub json: bool,
    /// Stop after N messages (default: until Ctrl-C).
    #[arg(short = 'n', value_name = "N")]
    pub count: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Read the topic from a Zenoh bridge instead (this Zenoh client config file, JSON5;
    /// runs `se3-bridge echo`; see docs/bridge.md).
    #[arg(long, value_name = "FILE", conflicts_with = "iceoryx_prefix")]
    pub zenoh: Option<std::path::PathBuf>,
}

/// `se3 hz`.
#[derive(Clone, Debug, clap::Args)]
pub struct HzArgs {
    #[command(flatten)]
    pub target: Target,
    /// One or more topics.
    #[arg(required = true, num_args = 1..)]
    pub topics: Vec<String>,
    /// Measure for this many seconds, then print (default 5).
    #[arg(long, value_name = "S", default_value_t = 5.0)]
    pub duration: f64,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Measure the topics as a Zenoh bridge delivers them (this Zenoh client config file,
    /// JSON5; runs `se3-bridge hz`, which also reports the latency; see docs/bridge.md).
    #[arg(long, value_name = "FILE", conflicts_with = "iceoryx_prefix")]
    pub zenoh: Option<std::path::PathBuf>,
}

/// Exit code: the stack (or the topic) is not there.
pub const EXIT_NO_STACK: i32 = 1;

/// A stack attached to (the iceoryx2 node the tools subscribe with).
pub struct Attached {
    cfg: Config,
    prefix: Option<String>,
    node: Node<ipc::Service>,
    instance: String,
}

/// Attaches to the stack `t` (a node of kind `Other`; creates no service).
pub fn attach(t: &Target) -> Result<Attached> {
    logging::quiet_iceoryx_logs();
    names::validate_instance(&t.instance)?;
    let cfg = channel::iceoryx_config(t.iceoryx_prefix.as_deref())?;
    let node = channel::create_node::<ipc::Service>(&cfg, &t.instance, ProcessKind::Other)?;
    Ok(Attached {
        cfg,
        prefix: t.iceoryx_prefix.clone(),
        node,
        instance: t.instance.clone(),
    })
}

impl Attached {
    /// Whether `topic`'s service exists (some process of the stack created it).
    pub fn exists(&self, topic: Topic) -> Result<bool> {
        let name = names::service_name(&self.instance, topic)?;
        ipc::Service::does_exist(&name, &self.cfg, MessagingPattern::PublishSubscribe)
            .map_err(|e| anyhow::anyhow!("cannot look up {}: {e:?}", name.as_str()))
    }

    fn require(&self, topic: Topic) -> Result<()> {
        if self.exists(topic)? {
            Ok(())
        } else {
            anyhow::bail!(
                "no topic {} (service {}): is a stack running with --instance {}{}?",
                topic.name(),
                names::service_name_string(&self.instance, topic),
                self.instance,
                match &self.prefix {
                    Some(p) => format!(" and --iceoryx-prefix {p}"),
                    None => String::new(),
                }
            )
        }
    }

    /// The alive nodes of the instance: (name, pid).
    fn nodes(&self) -> Vec<(String, u32)> {
        let mut v = Vec::new();
        let prefix = format!("{}/{}/", topics::SERVICE_ROOT, self.instance);
        let _ = Node::<ipc::Service>::list(&self.cfg, |state| {
            if let NodeState::Alive(view) = state
                && let Some(d) = view.details()
                && d.name().as_str().starts_with(&prefix)
            {
                v.push((d.name().as_str().to_string(), d.process_id().value() as u32));
            }
            CallbackProgression::Continue
        });
        v.sort();
        v
    }
}

/// Rate and interval statistics of one topic, from the publishers' stamps.
#[derive(Clone, Debug, Default, Serialize)]
pub struct HzStats {
    pub topic: String,
    pub messages: u64,
    /// Messages per second of wall time (publish stamps, first to last).
    pub rate_hz: Option<f64>,
    /// Messages per simulated second (sample times).
    pub sample_rate_hz: Option<f64>,
    /// Interval between consecutive publish stamps, ms.
    pub interval_min_ms: Option<f64>,
    pub interval_mean_ms: Option<f64>,
    pub interval_max_ms: Option<f64>,
    pub interval_std_ms: Option<f64>,
    /// Intervals longer than twice the median (a stalled publisher or a lost message).
    pub gaps: u64,
    /// Sequence-number gaps (messages the queue or the publisher lost).
    pub lost: u64,
    /// Messages rejected by validation (non-finite, out of range).
    pub rejected: u64,
}

/// Accumulates the publish and sample stamps of one topic.
#[derive(Clone, Debug, Default)]
pub struct HzMeter {
    publish_ns: Vec<u64>,
    sample_ns: Vec<u64>,
}

impl HzMeter {
    pub fn push(&mut self, h: &se3_core::msg::Header) {
        self.publish_ns.push(h.publish_time_ns);
        self.sample_ns.push(h.sample_time_ns);
    }

    /// The statistics (several publishers, as on `status`, are merged by time).
    pub fn stats(&self, topic: &str, lost: u64, rejected: u64) -> HzStats {
        let mut p = self.publish_ns.clone();
        p.sort_unstable();
        let n = p.len() as u64;
        let mut s = HzStats {
            topic: topic.to_string(),
            messages: n,
            lost,
            rejected,
            ..Default::default()
        };
        if p.len() < 2 {
            return s;
        }
        let span = (p[p.len() - 1] - p[0]) as f64 * 1e-9;
        if span > 0.0 {
            s.rate_hz = Some((n - 1) as f64 / span);
        }
        let (smin, smax) = (
            self.sample_ns.iter().min().copied().unwrap_or(0),
            self.sample_ns.iter().max().copied().unwrap_or(0),
        );
        if smax > smin {
            s.sample_rate_hz = Some((n - 1) as f64 / ((smax - smin) as f64 * 1e-9));
        }
        let mut d: Vec<f64> = p.windows(2).map(|w| (w[1] - w[0]) as f64 * 1e-6).collect();
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / d.len() as f64;
        s.interval_mean_ms = Some(mean);
        s.interval_std_ms = Some(var.sqrt());
        d.sort_by(f64::total_cmp);
        s.interval_min_ms = d.first().copied();
        s.interval_max_ms = d.last().copied();
        let median = d[d.len() / 2];
        s.gaps = d.iter().filter(|x| **x > 2.0 * median).count() as u64;
        s
    }
}

/// A polled subscriber of any stream topic, with its messages as their protobuf
/// mirrors ([`schema`]): as JSON ([`AnyInlet::take`]) or encoded ([`AnyInlet::take_encoded`]).
pub enum AnyInlet {
    Truth(Inlet<ipc::Service, VehicleTruth>),
    Imu(Inlet<ipc::Service, ImuSample>),
    Pose(Inlet<ipc::Service, PoseFix>),
    Estimate(Inlet<ipc::Service, StateEstimate>),
    Command(Inlet<ipc::Service, ActuatorCommand>),
    Status(Inlet<ipc::Service, Status>),
    Trajectory(Inlet<ipc::Service, se3_core::msg::TrajectoryUpload>),
    Mission(Inlet<ipc::Service, se3_core::msg::MissionStatus>),
}

/// A message taken by an [`AnyInlet`]: its header and its fields as JSON.
pub struct Taken {
    pub header: se3_core::msg::Header,
    pub json: serde_json::Value,
}

/// A message taken by [`AnyInlet::take_encoded`]: its header and its protobuf bytes
/// (the schema of [`schema_of`]).
pub struct Encoded {
    pub header: se3_core::msg::Header,
    /// Which publisher sent it where a topic has several: `status.process`; else 0.
    pub source: u32,
    pub bytes: Vec<u8>,
}

/// The protobuf schema of `topic`'s messages (as in the recordings); `None` for the
/// topics that are not streams (`control`, `operator`).
pub fn schema_of(topic: Topic) -> Option<foxglove::Schema> {
    use foxglove::Encode;
    match topic {
        Topic::Truth => schema::VehicleTruth::get_schema(),
        Topic::Imu => schema::ImuSample::get_schema(),
        Topic::Pose => schema::PoseFix::get_schema(),
        Topic::Estimate => schema::StateEstimate::get_schema(),
        Topic::Command => schema::ActuatorCommand::get_schema(),
        Topic::Status => schema::Status::get_schema(),
        Topic::Trajectory => schema::TrajectoryUpload::get_schema(),
        Topic::Mission => schema::MissionStatus::get_schema(),
        Topic::Control | Topic::Operator => None,
    }
}

fn polled<M: Message>(a: &Attached) -> Result<Inlet<ipc::Service, M>> {
    let max = M::TOPIC.qos().max_buffer_size;
    Ok(channel::open_channel::<ipc::Service, M>(&a.node, &a.instance)?.polled_inlet(max)?)
}

impl AnyInlet {
    /// A polled subscriber of `topic` (an error if the stack has no such topic).
    pub fn open(a: &Attached, topic: Topic) -> Result<Self> {
        a.require(topic)?;
        Ok(match topic {
            Topic::Truth => AnyInlet::Truth(polled(a)?),
            Topic::Imu => AnyInlet::Imu(polled(a)?),
            Topic::Pose => AnyInlet::Pose(polled(a)?),
            Topic::Estimate => AnyInlet::Estimate(polled(a)?),
            Topic::Command => AnyInlet::Command(polled(a)?),
            Topic::Status => AnyInlet::Status(polled(a)?),
            Topic::Control => anyhow::bail!(
                "the control topic is the launcher's own (start/progress); it has no typed view here"
            ),
            Topic::Trajectory => AnyInlet::Trajectory(polled(a)?),
            Topic::Mission => AnyInlet::Mission(polled(a)?),
            Topic::Operator => anyhow::bail!(
                "operator is the commander's request-response service, not a stream: send requests with se3 cmd"
            ),
        })
    }

    /// The next queued message (validated; a rejected one is counted, not returned).
    pub fn take(&self) -> Result<Option<Taken>> {
        fn wrap<M: Message, P: Serialize + for<'a> From<&'a M>>(
            m: Option<M>,
        ) -> Result<Option<Taken>> {
            Ok(match m {
                Some(m) => Some(Taken {
                    header: *m.header(),
                    json: serde_json::to_value(P::from(&m))?,
                }),
                None => None,
            })
        }
        match self {
            AnyInlet::Truth(i) => wrap::<_, schema::VehicleTruth>(i.take()?),
            AnyInlet::Imu(i) => wrap::<_, schema::ImuSample>(i.take()?),
            AnyInlet::Pose(i) => wrap::<_, schema::PoseFix>(i.take()?),
            AnyInlet::Estimate(i) => wrap::<_, schema::StateEstimate>(i.take()?),
            AnyInlet::Command(i) => wrap::<_, schema::ActuatorCommand>(i.take()?),
            AnyInlet::Status(i) => wrap::<_, schema::Status>(i.take()?),
            AnyInlet::Trajectory(i) => wrap::<_, schema::TrajectoryUpload>(i.take()?),
            AnyInlet::Mission(i) => wrap::<_, schema::MissionStatus>(i.take()?),
        }
    }

    /// The next queued message, protobuf-encoded (validated as [`AnyInlet::take`]).
    pub fn take_encoded(&self) -> Result<Option<Encoded>> {
        fn wrap<M: Message, P: foxglove::Encode + for<'a> From<&'a M>>(
            m: Option<M>,
            source: impl Fn(&M) -> u32,
        ) -> Result<Option<Encoded>> {
            Ok(match m {
                Some(m) => {
                    let mut bytes = Vec::with_capacity(256);
                    P::from(&m)
                        .encode(&mut bytes)
                        .map_err(|e| anyhow::anyhow!("cannot encode {}: {e}", M::TOPIC.name()))?;
                    Some(Encoded {
                        header: *m.header(),
                        source: source(&m),
                        bytes,
                    })
                }
                None => None,
            })
        }
        fn one<M>(_: &M) -> u32 {
            0
        }
        match self {
            AnyInlet::Truth(i) => wrap::<_, schema::VehicleTruth>(i.take()?, one),
            AnyInlet::Imu(i) => wrap::<_, schema::ImuSample>(i.take()?, one),
            AnyInlet::Pose(i) => wrap::<_, schema::PoseFix>(i.take()?, one),
            AnyInlet::Estimate(i) => wrap::<_, schema::StateEstimate>(i.take()?, one),
            AnyInlet::Command(i) => wrap::<_, schema::ActuatorCommand>(i.take()?, one),
            AnyInlet::Status(i) => wrap::<_, schema::Status>(i.take()?, |s: &Status| s.process),
            AnyInlet::Trajectory(i) => wrap::<_, schema::TrajectoryUpload>(i.take()?, one),
            AnyInlet::Mission(i) => wrap::<_, schema::MissionStatus>(i.take()?, one),
        }
    }

    /// Received, rejected and lost so far.
    pub fn counters(&self) -> ports::InletCounters {
        match self {
            AnyInlet::Truth(i) => i.counters(),
            AnyInlet::Imu(i) => i.counters(),
            AnyInlet::Pose(i) => i.counters(),
            AnyInlet::Estimate(i) => i.counters(),
            AnyInlet::Command(i) => i.counters(),
            AnyInlet::Status(i) => i.counters(),
            AnyInlet::Trajectory(i) => i.counters(),
            AnyInlet::Mission(i) => i.counters(),
        }
    }
}

/// `key.sub: value` lines of a JSON object (how `se3 echo` prints a message).
pub fn flatten(prefix: &str, v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, v) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        other => out.push(format!("{prefix}: {other}")),
    }
}

fn positive(what: &str, s: f64) -> Result<()> {
    anyhow::ensure!(
        s.is_finite() && s > 0.0,
        "{what} must be a positive number of seconds, got {s}"
    );
    Ok(())
}

/// `se3 echo`: prints messages as they come; returns the exit code.
pub fn echo(args: &EchoArgs, shutdown: &AtomicBool, out: &mut impl std::io::Write) -> Result<i32> {
    if let Some(d) = args.duration {
        positive("--duration", d)?;
    }
    let topic = parse_topic(&args.topic)?;
    let a = attach(&args.target)?;
    let inlet = match AnyInlet::open(&a, topic) {
        Ok(i) => i,
        Err(e) => {
            eprintln!("se3 echo: {e:#}");
            return Ok(EXIT_NO_STACK);
        }
    };
    let started = Instant::now();
    let mut n = 0u64;
    loop {
        while let Some(m) = inlet.take()? {
            if args.json {
                writeln!(out, "{}", m.json)?;
            } else {
                let mut lines = Vec::new();
                flatten("", &m.json, &mut lines);
                writeln!(out, "--- {} tick {}", topic.name(), m.header.tick)?;
                for l in lines {
                    writeln!(out, "{l}")?;
                }
            }
            n += 1;
            if args.count.is_some_and(|c| n >= c) {
                out.flush()?;
                return Ok(0);
            }
        }
        out.flush()?;
        if shutdown.load(Ordering::Relaxed)
            || args
                .duration
                .is_some_and(|d| started.elapsed().as_secs_f64() >= d)
        {
            return Ok(0);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Measures every topic of `topics` for `duration`.
fn measure(
    a: &Attached,
    topics: &[Topic],
    duration: f64,
    shutdown: &AtomicBool,
) -> Result<Vec<HzStats>> {
    measure_with(&open_inlets(a, topics)?, duration, shutdown)
}

/// A subscriber on each topic (while they live they count among the topics' subscribers).
fn open_inlets(a: &Attached, topics: &[Topic]) -> Result<Vec<(Topic, AnyInlet)>> {
    topics
        .iter()
        .map(|t| Ok((*t, AnyInlet::open(a, *t)?)))
        .collect()
}

fn measure_with(
    inlets: &[(Topic, AnyInlet)],
    duration: f64,
    shutdown: &AtomicBool,
) -> Result<Vec<HzStats>> {
    let mut meters = vec![HzMeter::default(); inlets.len()];
    let started = Instant::now();
    while started.elapsed().as_secs_f64() < duration && !shutdown.load(Ordering::Relaxed) {
        for ((_, i), m) in inlets.iter().zip(&mut meters) {
            while let Some(msg) = i.take()? {
                m.push(&msg.header);
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(inlets
        .iter()
        .zip(&meters)
        .map(|((t, i), m)| {
            let c = i.counters();
            m.stats(t.name(), c.lost, c.rejected)
        })
        .collect())
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.digits$}"))
}

/// `se3 hz`.
pub fn hz(args: &HzArgs, shutdown: &AtomicBool) -> Result<i32> {
    positive("--duration", args.duration)?;
    let topics = args
        .topics
        .iter()
        .map(|s| parse_topic(s))
        .collect::<Result<Vec<_>>>()?;
    let a = attach(&args.target)?;
    let stats = match measure(&a, &topics, args.duration, shutdown) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("se3 hz: {e:#}");
            return Ok(EXIT_NO_STACK);
        }
    };
    if args.json {
        crate::outln!("{}", serde_json::to_string(&stats)?)?;
    } else {
        crate::outln!(
            "{:<10} {:>8} {:>10} {:>10} {:>9} {:>9} {:>9} {:>9} {:>5} {:>5}",
            "topic",
            "msgs",
            "rate Hz",
            "sim Hz",
            "min ms",
            "mean ms",
            "max ms",
            "std ms",
            "gaps",
            "lost"
        )?;
        for s in &stats {
            crate::outln!(
                "{:<10} {:>8} {:>10} {:>10} {:>9} {:>9} {:>9} {:>9} {:>5} {:>5}",
                s.topic,
                s.messages,
                fmt_opt(s.rate_hz, 2),
                fmt_opt(s.sample_rate_hz, 2),
                fmt_opt(s.interval_min_ms, 3),
                fmt_opt(s.interval_mean_ms, 3),
                fmt_opt(s.interval_max_ms, 3),
                fmt_opt(s.interval_std_ms, 3),
                s.gaps,
                s.lost
            )?;
        }
    }
    Ok(0)
}

/// One row of `se3 topics`.
#[derive(Clone, Debug, Serialize)]
pub struct TopicInfo {
    pub topic: String,
    pub service: String,
    pub message_type: String,
    pub publishers: usize,
    /// Subscribers, not counting this tool's own.
    pub subscribers: usize,
    pub rate_hz: Option<f64>,
}

/// What `se3 topics` prints.
#[derive(Clone, Debug, Serialize)]
pub struct TopicsReport {
    pub instance: String,
    pub topics: Vec<TopicInfo>,
    /// The instance's live nodes: name → pid.
    pub nodes: BTreeMap<String, u32>,
}

fn type_label(t: Topic) -> &'static str {
    match t {
        Topic::Truth => "se3::VehicleTruth",
        Topic::Imu => "se3::ImuSample",
        Topic::Pose => "se3::PoseFix",
        Topic::Estimate => "se3::StateEstimate",
        Topic::Command => "se3::ActuatorCommand",
        Topic::Status => "se3::Status",
        Topic::Control => "se3::RunControl",
        Topic::Trajectory => "se3::TrajectoryUpload",
        Topic::Mission => "se3::MissionStatus",
        Topic::Operator => "se3::OperatorRequest",
    }
}

fn counts<M: Message>(a: &Attached) -> Result<(usize, usize)> {
    let ch = channel::open_channel::<ipc::Service, M>(&a.node, &a.instance)?;
    Ok((ch.publishers(), ch.subscribers()))
}

/// `se3 topics`.
pub fn topics(args: &TopicsArgs, shutdown: &AtomicBool) -> Result<i32> {
    positive("--duration", args.duration)?;
    let a = attach(&args.target)?;
    let present: Vec<Topic> = Topic::ALL
        .iter()
        .copied()
        .filter(|t| a.exists(*t).unwrap_or(false))
        .collect();
    if present.is_empty() {
        eprintln!(
            "se3 topics: instance {:?} has no services: is a stack running (check --instance and --iceoryx-prefix)?",
            a.instance
        );
        return Ok(EXIT_NO_STACK);
    }
    let measured: Vec<Topic> = present
        .iter()
        .copied()
        .filter(|t| *t != Topic::Control)
        .collect();
    // Our subscribers stay open while the others are counted, and are taken off the counts.
    let inlets = open_inlets(&a, &measured)?;
    let stats = measure_with(&inlets, args.duration, shutdown)?;
    let mut rows = Vec::new();
    for t in &present {
        let (publishers, subscribers) = match t {
            Topic::Truth => counts::<VehicleTruth>(&a)?,
            Topic::Imu => counts::<ImuSample>(&a)?,
            Topic::Pose => counts::<PoseFix>(&a)?,
            Topic::Estimate => counts::<StateEstimate>(&a)?,
            Topic::Command => counts::<ActuatorCommand>(&a)?,
            Topic::Status => counts::<Status>(&a)?,
            Topic::Control => counts::<se3_core::msg::RunControl>(&a)?,
            Topic::Trajectory => counts::<se3_core::msg::TrajectoryUpload>(&a)?,
            Topic::Mission => counts::<se3_core::msg::MissionStatus>(&a)?,
            Topic::Operator => (0, 0),
        };
        let ours = usize::from(measured.contains(t));
        rows.push(TopicInfo {
            topic: t.name().to_string(),
            service: names::service_name_string(&a.instance, *t),
            message_type: type_label(*t).to_string(),
            publishers,
            subscribers: subscribers.saturating_sub(ours),
            rate_hz: stats
                .iter()
                .find(|s| s.topic == t.name())
                .and_then(|s| s.rate_hz),
        });
    }
    drop(inlets);
    let report = TopicsReport {
        instance: a.instance.clone(),
        topics: rows,
        nodes: a.nodes().into_iter().collect(),
    };
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        crate::outln!(
            "{:<10} {:<28} {:<22} {:>4} {:>4} {:>9}",
            "topic",
            "service",
            "type",
            "pub",
            "sub",
            "rate Hz"
        )?;
        for r in &report.topics {
            crate::outln!(
                "{:<10} {:<28} {:<22} {:>4} {:>4} {:>9}",
                r.topic,
                r.service,
                r.message_type,
                r.publishers,
                r.subscribers,
                fmt_opt(r.rate_hz, 1)
            )?;
        }
        crate::outln!("nodes")?;
        for (name, pid) in &report.nodes {
            crate::outln!("  {name:<28} pid {pid}")?;
        }
    }
    Ok(0)
}

/// A topic name as on the command line.
pub fn parse_topic(s: &str) -> Result<Topic> {
    Topic::ALL
        .iter()
        .copied()
        .find(|t| t.name() == s.trim())
        .with_context(|| {
            format!(
                "unknown topic {s:?}: one of {}",
                Topic::ALL.map(Topic::name).join(", ")
            )
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use se3_core::msg::Header;

    fn header(seq: u64, publish_ms: f64) -> Header {
        Header {
            seq,
            tick: seq,
            sample_time_ns: seq * 2_000_000,
            publish_time_ns: (publish_ms * 1e6) as u64,
        }
    }

    #[test]
    fn hz_statistics_come_from_the_publish_stamps_and_count_long_intervals_as_gaps() {
        let mut m = HzMeter::default();
        // 2 ms apart, one 10 ms hole between the 5th and 6th message.
        let mut t = 0.0;
        for k in 0..10 {
            m.push(&header(k, t));
            t += if k == 4 { 10.0 } else { 2.0 };
        }
        let s = m.stats("imu", 0, 0);
        assert_eq!(s.messages, 10);
        assert_eq!(s.gaps, 1);
        let (min, max) = (
            s.interval_min_ms.expect("min"),
            s.interval_max_ms.expect("max"),
        );
        assert!(
            (min - 2.0).abs() < 1e-9 && (max - 10.0).abs() < 1e-9,
            "{s:?}"
        );
        // 9 intervals over 26 ms.
        assert!((s.rate_hz.expect("rate") - 9.0 / 0.026).abs() < 1e-6);
        // Sample times are 2 ms apart: 500 Hz simulated.
        assert!((s.sample_rate_hz.expect("sim rate") - 500.0).abs() < 1e-9);
    }

    #[test]
    fn a_single_message_has_no_rate() {
        let mut m = HzMeter::default();
        m.push(&header(0, 1.0));
        let s = m.stats("pose", 0, 0);
        assert_eq!(s.messages, 1);
        assert!(s.rate_hz.is_none() && s.interval_std_ms.is_none());
    }
}
