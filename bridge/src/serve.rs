//! `se3-bridge serve`: the bridge as a process of the stack. It attaches to the
//! stack's topics like `se3 echo` (polled subscribers, no publisher of its own on
//! the stack), forwards the configured topics decimated onto Zenoh, serves their
//! schemas, and passes operator requests from Zenoh to the commander through the
//! same `operator` service and checks as `se3 cmd`. It never publishes an actuator
//! command: nothing from the network reaches the stack but operator requests.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::ipc;
use se3_core::msg::{Mode, OperatorRequest, ProcessKind, RequestKind};
use se3_core::topics::Topic;
use se3_node::context::{NodeContext, NodeError};
use se3_node::scaffold::Scaffold;
use se3_tools::cmd::{OperatorClient, Sent};
use se3_tools::topics::{self as stack_topics, AnyInlet, Target};
use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::sample::SampleKind;

use crate::config::{BridgeConfig, BridgeParams};
use crate::keys::Keys;
use crate::link::{LinkAction, LinkMonitor};
use crate::rate::TokenBucket;
use crate::request::{self, Outcome, WireReply};
use crate::security::{self, RequestGate};
use crate::telemetry::Decimator;

/// How often the forwarding loop drains the topics.
const POLL: Duration = Duration::from_millis(1);
/// How often a topic that is not there yet is looked for again.
const RETRY: Duration = Duration::from_secs(1);

/// What the request side counted (reported when the bridge stops).
#[derive(Debug, Default)]
pub struct RequestCounters {
    pub accepted: AtomicU64,
    pub refused: AtomicU64,
    pub rate_limited: AtomicU64,
    pub bad: AtomicU64,
    pub unanswered: AtomicU64,
}

fn runtime(what: &str) -> impl Fn(zenoh::Error) -> NodeError + '_ {
    move |e| NodeError::Runtime(format!("{what}: {e}"))
}

/// The bridge node (`insecure`: the command line's `--insecure`).
pub fn run(ctx: &NodeContext, shutdown: &AtomicBool, insecure: bool) -> Result<(), NodeError> {
    let mut cfg: BridgeConfig = ctx.config.section("bridge")?;
    cfg.insecure |= insecure;
    let params = cfg
        .validate()
        .map_err(|e| NodeError::Config(e.to_string()))?;
    let zcfg = crate::zenoh_config::bridge(cfg.zenoh_config.as_deref())
        .map_err(|e| NodeError::Config(format!("{e:#}")))?;
    let gate = if cfg.requests.enabled {
        let exposure = crate::zenoh_config::exposure(&zcfg);
        let gate = security::request_gate(&exposure, cfg.insecure)
            .map_err(|e| NodeError::Config(format!("bridge: {e}")))?;
        match gate {
            RequestGate::Authenticated {
                access_control: false,
            } => tracing::warn!(
                "no access_control in the Zenoh config: every authenticated peer may send requests"
            ),
            RequestGate::InsecureLoopback => tracing::warn!(
                "requests without authentication (insecure, loopback only): any local process may fly the vehicle"
            ),
            RequestGate::Authenticated { .. } => {}
        }
        Some(gate)
    } else {
        None
    };
    let keys = Keys::new(&cfg.key_prefix, ctx.instance()).map_err(NodeError::Config)?;
    let session = zenoh::open(zcfg)
        .wait()
        .map_err(runtime("cannot open the Zenoh session"))?;
    let _alive = session
        .liveliness()
        .declare_token(keys.bridge())
        .wait()
        .map_err(runtime("cannot declare the bridge's liveliness token"))?;
    let _schemas = serve_schemas(&session, &keys, &params)?;
    let counters = Arc::new(RequestCounters::default());
    let target = Target {
        instance: ctx.instance().to_string(),
        iceoryx_prefix: ctx.stack.iceoryx_prefix.clone(),
    };
    let requests = match gate {
        Some(_) => {
            let (session, keys, cfg, target, counters) = (
                session.clone(),
                keys.clone(),
                cfg.clone(),
                target.clone(),
                Arc::clone(&counters),
            );
            let stop = Arc::new(AtomicBool::new(false));
            let thread_stop = Arc::clone(&stop);
            let handle = std::thread::Builder::new()
                .name("requests".to_string())
                .spawn(move || {
                    serve_requests(&session, &keys, &cfg, &target, &counters, &thread_stop)
                })
                .map_err(|e| NodeError::Runtime(format!("cannot start the request thread: {e}")))?;
            Some((stop, handle))
        }
        None => None,
    };
    tracing::info!(
        keys = %format!("{}/**", keys.root()),
        topics = %params.telemetry.iter().map(|(t, r)| format!("{} {r} Hz", t.name())).collect::<Vec<_>>().join(", "),
        requests = cfg.requests.enabled,
        "bridge up"
    );
    let forwarded = forward(ctx, shutdown, &session, &keys, &params, &target);
    let request_result = match requests {
        Some((stop, handle)) => {
            stop.store(true, Ordering::Relaxed);
            handle.join().unwrap_or_else(|_| {
                Err(NodeError::Runtime(
                    "the request thread panicked".to_string(),
                ))
            })
        }
        None => Ok(()),
    };
    let c = &counters;
    tracing::info!(
        accepted = c.accepted.load(Ordering::Relaxed),
        refused = c.refused.load(Ordering::Relaxed),
        rate_limited = c.rate_limited.load(Ordering::Relaxed),
        bad = c.bad.load(Ordering::Relaxed),
        unanswered = c.unanswered.load(Ordering::Relaxed),
        "requests"
    );
    let _ = session.close().wait();
    forwarded.and(request_result)
}

/// One forwarded topic.
struct Forwarded<'a> {
    topic: Topic,
    decimator: Decimator,
    publisher: zenoh::pubsub::Publisher<'a>,
    inlet: Option<AnyInlet>,
    published: u64,
}

/// The forwarding loop (with the bridge's heartbeat on the stack's `status`).
fn forward(
    ctx: &NodeContext,
    shutdown: &AtomicBool,
    session: &zenoh::Session,
    keys: &Keys,
    params: &BridgeParams,
    target: &Target,
) -> Result<(), NodeError> {
    let mut scaffold = Scaffold::<ipc::Service>::new(ctx, ProcessKind::Bridge)?;
    let attached =
        stack_topics::attach(target).map_err(|e| NodeError::Runtime(format!("{e:#}")))?;
    let mut out = Vec::new();
    for &(topic, rate) in &params.telemetry {
        let schema = stack_topics::schema_of(topic).ok_or_else(|| {
            NodeError::Config(format!("bridge.telemetry.{}: no schema", topic.name()))
        })?;
        let publisher = session
            .declare_publisher(keys.telemetry(topic))
            .encoding(Encoding::APPLICATION_PROTOBUF.with_schema(schema.name.clone()))
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .wait()
            .map_err(runtime("cannot declare a publisher"))?;
        out.push(Forwarded {
            topic,
            decimator: Decimator::new(rate),
            publisher,
            inlet: None,
            published: 0,
        });
    }
    scaffold
        .status
        .set_mode(Mode::Running)
        .map_err(NodeError::from)?;
    let mut last_look: Option<Instant> = None;
    while !shutdown.load(Ordering::Relaxed) {
        if last_look.is_none_or(|t| t.elapsed() >= RETRY) {
            last_look = Some(Instant::now());
            for f in out.iter_mut().filter(|f| f.inlet.is_none()) {
                if attached.exists(f.topic).unwrap_or(false) {
                    match AnyInlet::open(&attached, f.topic) {
                        Ok(i) => {
                            tracing::debug!(topic = f.topic.name(), "forwarding");
                            f.inlet = Some(i);
                        }
                        Err(e) => tracing::warn!(topic = f.topic.name(), "cannot subscribe: {e:#}"),
                    }
                }
            }
        }
        let mut received = 0;
        for f in &mut out {
            let Some(inlet) = &f.inlet else { continue };
            while let Some(m) = inlet
                .take_encoded()
                .map_err(|e| NodeError::Runtime(format!("{e:#}")))?
            {
                received += 1;
                let h = m.header;
                if !f.decimator.admit(m.source, h.sample_time_ns) {
                    continue;
                }
                scaffold.status.tick = h.tick;
                scaffold.status.sample_time_ns = h.sample_time_ns;
                match f.publisher.put(m.bytes).wait() {
                    Ok(()) => f.published += 1,
                    Err(e) => tracing::warn!(topic = f.topic.name(), "cannot publish: {e}"),
                }
            }
        }
        let s = &mut scaffold.status.status;
        s.received += received;
        s.published = out.iter().map(|f| f.published).sum();
        let (rejected, lost) = out
            .iter()
            .filter_map(|f| f.inlet.as_ref().map(AnyInlet::counters))
            .fold((0, 0), |(r, l), c| (r + c.rejected, l + c.lost));
        (s.rejected, s.lost) = (rejected, lost);
        scaffold.keep_alive(se3_core::time::monotonic_ns())?;
        std::thread::sleep(POLL);
    }
    let summary: Vec<String> = out
        .iter()
        .map(|f| format!("{} {}", f.topic.name(), f.published))
        .collect();
    scaffold.finish(None, &format!(", forwarded {}", summary.join(", ")))?;
    Ok(())
}

/// Answers `<root>/schema/<topic>` with the topic's protobuf `FileDescriptorSet`.
fn serve_schemas(
    session: &zenoh::Session,
    keys: &Keys,
    params: &BridgeParams,
) -> Result<zenoh::query::Queryable<()>, NodeError> {
    let keys2 = keys.clone();
    let topics: Vec<Topic> = params.telemetry.iter().map(|(t, _)| *t).collect();
    session
        .declare_queryable(keys.schemas())
        .callback(move |query| {
            let Some(topic) = keys2.topic_of_schema_key(query.key_expr().as_str()) else {
                return;
            };
            let Some(schema) = topics
                .contains(&topic)
                .then(|| stack_topics::schema_of(topic))
                .flatten()
            else {
                return;
            };
            let reply = query
                .reply(query.key_expr().clone(), schema.data.into_owned())
                .encoding(Encoding::APPLICATION_PROTOBUF.with_schema(schema.name))
                .wait();
            if let Err(e) = reply {
                tracing::debug!("cannot reply a schema: {e}");
            }
        })
        .wait()
        .map_err(runtime("cannot declare the schema queryable"))
}

/// The request side: the operator queryable, the rate limit and the operator link.
fn serve_requests(
    session: &zenoh::Session,
    keys: &Keys,
    cfg: &BridgeConfig,
    target: &Target,
    counters: &RequestCounters,
    stop: &AtomicBool,
) -> Result<(), NodeError> {
    let queryable = session
        .declare_queryable(keys.operator())
        .wait()
        .map_err(runtime("cannot declare the operator queryable"))?;
    let links = session
        .liveliness()
        .declare_subscriber(keys.links())
        .history(true)
        .wait()
        .map_err(runtime("cannot watch the operator links"))?;
    let started = Instant::now();
    let now = || started.elapsed().as_secs_f64();
    let timeout = Duration::from_secs_f64(cfg.requests.timeout_s);
    let mut bucket = TokenBucket::new(cfg.requests.rate_hz, cfg.requests.burst);
    let mut monitor = LinkMonitor::new(cfg.link_loss.clone());
    let mut commander = Commander::new(target.clone());
    let link_prefix = format!("{}/link/", keys.root());
    while !stop.load(Ordering::Relaxed) {
        while let Ok(Some(sample)) = links.try_recv() {
            let name = sample
                .key_expr()
                .as_str()
                .strip_prefix(&link_prefix)
                .unwrap_or("?")
                .to_string();
            let action = match sample.kind() {
                SampleKind::Put => {
                    tracing::info!(operator = %name, "operator link up");
                    monitor.token_up(&name);
                    None
                }
                SampleKind::Delete => {
                    tracing::warn!(operator = %name, "operator gone");
                    monitor.token_down(&name, now())
                }
            };
            if let Some(a) = action {
                commander.on_link_loss(a, timeout);
            }
        }
        if let Some(a) = monitor.poll(now()) {
            commander.on_link_loss(a, timeout);
        }
        let query = match queryable.recv_timeout(Duration::from_millis(5)) {
            Ok(Some(q)) => q,
            Ok(None) => continue,
            Err(e) => {
                return Err(NodeError::Runtime(format!(
                    "the operator queryable closed: {e}"
                )));
            }
        };
        let payload = query
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        let reply = if !bucket.admit(now()) {
            counters.rate_limited.fetch_add(1, Ordering::Relaxed);
            WireReply::without_commander(
                "?",
                Outcome::RateLimited,
                format!(
                    "rate-limited: more than {} requests/s (burst {})",
                    cfg.requests.rate_hz, cfg.requests.burst
                ),
            )
        } else {
            match request::parse(&payload) {
                Err(reason) => {
                    counters.bad.fetch_add(1, Ordering::Relaxed);
                    WireReply::without_commander("?", Outcome::BadRequest, reason)
                }
                Ok(wire) => match wire.to_operator_request() {
                    Err(e) => {
                        counters.bad.fetch_add(1, Ordering::Relaxed);
                        WireReply::without_commander(
                            wire.name(),
                            Outcome::BadRequest,
                            format!("{e:#}"),
                        )
                    }
                    Ok(r) => {
                        let reply = commander.send(wire.name(), r, timeout);
                        let counter = match reply.outcome {
                            Outcome::Accepted => &counters.accepted,
                            Outcome::Refused => &counters.refused,
                            _ => &counters.unanswered,
                        };
                        counter.fetch_add(1, Ordering::Relaxed);
                        reply
                    }
                },
            }
        };
        tracing::info!(
            request = %reply.reply.request,
            outcome = ?reply.outcome,
            reason = %reply.reply.reason,
            "operator request from the network"
        );
        let body = serde_json::to_vec(&reply).unwrap_or_default();
        if let Err(e) = query
            .reply(query.key_expr().clone(), body)
            .encoding(Encoding::APPLICATION_JSON)
            .wait()
        {
            tracing::warn!("cannot send the reply: {e}");
        }
    }
    Ok(())
}

/// The commander's `operator` service, connected on first use (the commander may
/// start after the bridge) and again after it went.
struct Commander {
    target: Target,
    client: Option<OperatorClient>,
}

impl Commander {
    fn new(target: Target) -> Self {
        Self {
            target,
            client: None,
        }
    }

    fn send(&mut self, name: &str, r: OperatorRequest, timeout: Duration) -> WireReply {
        if self.client.as_ref().is_none_or(|c| !c.has_commander()) {
            self.client = match OperatorClient::connect(&self.target) {
                Ok(c) => c,
                Err(e) => {
                    return WireReply::without_commander(
                        name,
                        Outcome::NoCommander,
                        format!("{e:#}"),
                    );
                }
            };
        }
        let Some(client) = &self.client else {
            return WireReply::without_commander(
                name,
                Outcome::NoCommander,
                "no commander on this stack (a mission stack: se3 run --mission FILE)",
            );
        };
        match client.send(r, timeout) {
            Ok(Sent::Reply(reply)) => WireReply::from_commander(&r, &reply),
            Ok(Sent::NoCommander) => {
                WireReply::without_commander(name, Outcome::NoCommander, "the commander is gone")
            }
            Ok(Sent::NoReply) => WireReply::without_commander(
                name,
                Outcome::NoReply,
                format!(
                    "no reply from the commander within {} s",
                    timeout.as_secs_f64()
                ),
            ),
            Err(e) => WireReply::without_commander(name, Outcome::NoReply, format!("{e:#}")),
        }
    }

    /// Hold or land because the operator link is lost.
    fn on_link_loss(&mut self, action: LinkAction, timeout: Duration) {
        let kind = match action {
            LinkAction::Hold => RequestKind::Hold,
            LinkAction::Land => RequestKind::Land,
        };
        let r = OperatorRequest {
            kind: kind.into(),
            ..Default::default()
        };
        let reply = self.send(kind.as_str(), r, timeout);
        tracing::warn!(
            request = kind.as_str(),
            outcome = ?reply.outcome,
            reason = %reply.reply.reason,
            "operator link lost"
        );
    }
}
