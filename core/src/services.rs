//! Service names, quality of service and the open helpers of the stack: the
//! one place where every process gets its iceoryx2 services from.
//!
//! Every topic is a publish-subscribe service `se3/<instance>/<topic>` plus an
//! event service of the same name (event id [`EVENT_DATA`] after every sample,
//! [`EVENT_PUBLISHER_DEAD`] when a dead publisher is cleaned up), so a
//! subscriber can sleep in its listener (or a WaitSet) instead of polling.
//! The nodes use plain listener waits: on this 2-vCPU VM a WaitSet wake-up
//! with a deadline attached cost about 25 µs more per hop. The instance prefix
//! lets two stacks run side by side; an iceoryx2 file prefix
//! ([`iceoryx_config`]) isolates tests completely.
//!
//! | topic      | type                         | rate            | publisher (max)      | subscribers                         | service buffer | overflow   |
//! |------------|------------------------------|-----------------|----------------------|-------------------------------------|----------------|------------|
//! | `truth`    | [`msg::VehicleTruth`]        | 500 Hz (tick)   | se3-plant (1)        | sensors, estimator¹, launcher (6)   | 8192           | safe       |
//! | `imu`      | [`msg::ImuSample`]           | 500 Hz          | se3-sensors (1)      | estimator, monitors (6)             | 8192           | safe       |
//! | `pose`     | [`msg::PoseFix`]             | 100 Hz, delayed | se3-sensors (1)      | estimator, monitors (6)             | 8192           | safe       |
//! | `estimate` | [`msg::StateEstimate`]       | 500 Hz          | se3-estimator (1)    | controller, launcher (6)            | 8192           | safe       |
//! | `command`  | [`msg::ActuatorCommand`]     | 500 Hz          | se3-controller (**1**) | plant, launcher (6)               | 8192           | safe       |
//! | `status`   | [`msg::Status`]              | 10 Hz each      | every process (8)    | launcher, monitors (4)              | 256            | safe       |
//! | `control`  | [`msg::RunControl`]          | start, 100 Hz   | launcher (2)         | plant (4)                           | 8, history 1   | safe       |
//!
//! ¹ only with estimator kind `passthrough`.
//!
//! Buffers: a subscriber chooses its own queue up to the service's maximum
//! ([`Qos::max_buffer_size`]). The recorder (launcher) asks for the maximum,
//! 8192 samples = 16 s at 500 Hz, so it loses nothing while it sleeps between
//! its drains (every 50 ms in realtime, 10 ms in lockstep); in lockstep (tens of thousands of ticks per second) the
//! plant also stays within [`msg::RECORDER_WINDOW_TICKS`] of the recorder's
//! `Progress`, so a descheduled recorder slows the run instead of losing
//! samples. The pipeline nodes ask for [`PIPELINE_BUFFER`] (they handle every
//! sample as it comes), except se3-sensors in lockstep, which asks for the
//! maximum on `truth`: with a `passthrough` estimator it is outside the loop
//! and nothing paces the plant for it. The
//! queues use safe overflow (the oldest sample is overwritten), so a stalled
//! subscriber never blocks a publisher; what it misses shows up as a
//! sequence gap, counted as lost. `command` admits exactly one publisher: a
//! second controller gets [`ContractError::PublisherLimit`].
//!
//! Contract version: every service is created with the attribute
//! `contract_version = ` [`msg::CONTRACT_VERSION`] and opened requiring it; a
//! process of another build gets [`ContractError::Incompatible`] (and a changed
//! layout also fails the versioned type names).

use std::path::Path;
use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::{event, publish_subscribe};
use serde::{Deserialize, Serialize};

use crate::msg::{self, Message, ProcessKind};

mod ports;
pub use ports::{
    Inlet, InletCounters, Outlet, PeerEvent, PeerWatch, RateLimit, RecorderPace, SilenceWatch,
    StatusReporter,
};

/// Root of every service name.
pub const SERVICE_ROOT: &str = "se3";
/// Attribute key holding [`msg::CONTRACT_VERSION`].
pub const CONTRACT_VERSION_KEY: &str = "contract_version";
/// Event id sent after every published sample.
pub const EVENT_DATA: usize = 0;
/// Event id iceoryx2 sends when it cleans up a dead notifier (= a dead publisher).
pub const EVENT_PUBLISHER_DEAD: usize = 1;
/// Queue length a pipeline node asks for on its inputs.
pub const PIPELINE_BUFFER: usize = 64;

/// The topics of the stack.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Topic {
    Truth,
    Imu,
    Pose,
    Estimate,
    Command,
    Status,
    Control,
}

/// Quality of service of one topic (the same for every process that opens it).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Qos {
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// Largest queue a subscriber may request.
    pub max_buffer_size: usize,
    /// Samples a late subscriber may request.
    pub history_size: usize,
    /// Full queue: overwrite the oldest sample (true) instead of back-pressure.
    pub safe_overflow: bool,
    /// Samples a subscriber may hold at once.
    pub max_borrowed: usize,
}

impl Topic {
    pub const ALL: [Topic; 7] = [
        Topic::Truth,
        Topic::Imu,
        Topic::Pose,
        Topic::Estimate,
        Topic::Command,
        Topic::Status,
        Topic::Control,
    ];

    /// The last component of the service name.
    pub fn name(self) -> &'static str {
        match self {
            Topic::Truth => "truth",
            Topic::Imu => "imu",
            Topic::Pose => "pose",
            Topic::Estimate => "estimate",
            Topic::Command => "command",
            Topic::Status => "status",
            Topic::Control => "control",
        }
    }

    /// The QoS table of the module doc.
    pub fn qos(self) -> Qos {
        let stream = Qos {
            max_publishers: 1,
            max_subscribers: 6,
            max_buffer_size: 8192,
            history_size: 0,
            safe_overflow: true,
            max_borrowed: 2,
        };
        match self {
            Topic::Truth | Topic::Imu | Topic::Pose | Topic::Estimate | Topic::Command => stream,
            Topic::Status => Qos {
                max_publishers: 8,
                max_subscribers: 4,
                max_buffer_size: 256,
                ..stream
            },
            Topic::Control => Qos {
                max_publishers: 2,
                max_subscribers: 4,
                max_buffer_size: 8,
                history_size: 1,
                ..stream
            },
        }
    }

    /// The process that publishes it (the only one for the streams).
    pub fn publisher(self) -> Option<ProcessKind> {
        match self {
            Topic::Truth => Some(ProcessKind::Plant),
            Topic::Imu | Topic::Pose => Some(ProcessKind::Sensors),
            Topic::Estimate => Some(ProcessKind::Estimator),
            Topic::Command => Some(ProcessKind::Controller),
            Topic::Control => Some(ProcessKind::Launcher),
            Topic::Status => None,
        }
    }
}

/// What an instance name must be (it becomes part of service and node names).
const INSTANCE_RULE: &str = "must be 1..=32 characters of [A-Za-z0-9_-]";

/// Errors of the contract layer; messages say what to do.
#[derive(Debug, thiserror::Error)]
pub enum ContractError {
    #[error("stack.instance {INSTANCE_RULE}, got {0:?}")]
    BadInstance(String),
    #[error("invalid iceoryx2 name {name:?}: {reason}")]
    BadName { name: String, reason: String },
    #[error(
        "service {service} was created by an incompatible build (contract version or message layout differs from \
         contract_version {}): {detail}; stop the other stack or use another --instance",
        msg::CONTRACT_VERSION
    )]
    Incompatible { service: String, detail: String },
    #[error("service {service} already has its maximum of {max} publisher(s){hint}")]
    PublisherLimit {
        service: String,
        max: usize,
        hint: &'static str,
    },
    #[error("service {service} has no room for another subscriber (max {max})")]
    SubscriberLimit { service: String, max: usize },
    #[error("cannot open service {service}: {detail}")]
    Open { service: String, detail: String },
    #[error("{what} on service {service} failed: {detail}")]
    Port {
        service: String,
        what: &'static str,
        detail: String,
    },
    #[error("cannot create iceoryx2 node {name}: {detail}")]
    Node { name: String, detail: String },
}

impl ContractError {
    /// `what` failed on the port of `service`; iceoryx2's error `e` is the detail.
    fn port(service: &str, what: &'static str, e: impl core::fmt::Debug) -> Self {
        ContractError::Port {
            service: service.to_string(),
            what,
            detail: format!("{e:?}"),
        }
    }
}

/// Checks an instance name (it becomes part of service and node names).
pub fn validate_instance(instance: &str) -> Result<(), ContractError> {
    let ok = !instance.is_empty()
        && instance.len() <= 32
        && instance
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(ContractError::BadInstance(instance.to_string()))
    }
}

/// `se3/<instance>/<topic>`.
pub fn service_name_string(instance: &str, topic: Topic) -> String {
    format!("{SERVICE_ROOT}/{instance}/{}", topic.name())
}

/// `se3/<instance>/<topic>` as an iceoryx2 [`ServiceName`].
pub fn service_name(instance: &str, topic: Topic) -> Result<ServiceName, ContractError> {
    validate_instance(instance)?;
    let name = service_name_string(instance, topic);
    ServiceName::new(&name).map_err(|e| ContractError::BadName {
        name,
        reason: format!("{e:?}"),
    })
}

/// Node name of a process of an instance: `se3/<instance>/<kind>`.
pub fn node_name_string(instance: &str, kind: ProcessKind) -> String {
    format!("{SERVICE_ROOT}/{instance}/{}", kind.as_str())
}

/// The process a node name belongs to, if it is one of this instance's.
pub fn kind_of_node(instance: &str, node_name: &str) -> Option<ProcessKind> {
    let rest = node_name
        .strip_prefix(SERVICE_ROOT)?
        .strip_prefix('/')?
        .strip_prefix(instance)?
        .strip_prefix('/')?;
    ProcessKind::ALL
        .iter()
        .copied()
        .find(|k| k.as_str() == rest)
}

/// An iceoryx2 config: the defaults, with `prefix` as file prefix (`None` or
/// empty keeps iceoryx2's own `iox2_`). Processes that must talk to each other
/// need the same prefix. Never reads a config file, so no warning about one.
pub fn iceoryx_config(prefix: Option<&str>) -> Result<Config, ContractError> {
    let mut cfg = Config::default();
    if let Some(p) = prefix.filter(|p| !p.is_empty()) {
        cfg.global.prefix = FileName::new(p.as_bytes()).map_err(|e| ContractError::BadName {
            name: p.to_string(),
            reason: format!("{e:?}"),
        })?;
    }
    Ok(cfg)
}

/// Where iceoryx2 keeps the shared memory of a domain (its file prefix).
const SHM_DIR: &str = "/dev/shm";

/// Removes the `global_mgmt` file of the iceoryx2 domain `prefix` (iceoryx2
/// itself never does) when no node of the domain is left, alive or dead;
/// returns whether it did. The caller has dropped its own nodes. iceoryx2's
/// default prefix is shared by every program on the machine and never
/// touched; nor is an empty one.
pub fn remove_domain_if_unused(prefix: &str) -> bool {
    if prefix.is_empty() || prefix == "iox2_" {
        return false;
    }
    let Ok(cfg) = iceoryx_config(Some(prefix)) else {
        return false;
    };
    let mut nodes = 0usize;
    if Node::<ipc::Service>::list(&cfg, |_| {
        nodes += 1;
        CallbackProgression::Continue
    })
    .is_err()
        || nodes > 0
    {
        return false;
    }
    remove_shm_files(prefix, |name| name.ends_with(".global_mgmt")) > 0
}

/// Removes the files in `/dev/shm` whose name starts with `prefix` and for
/// which `remove` says so (every one with `|_| true`); returns how many.
pub fn remove_shm_files(prefix: &str, remove: impl Fn(&str) -> bool) -> usize {
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
        return 0;
    };
    entries
        .flatten()
        .filter(|e| {
            e.file_name()
                .to_str()
                .is_some_and(|n| n.starts_with(prefix) && remove(n))
        })
        .filter(|e| std::fs::remove_file(e.path()).is_ok())
        .count()
}

/// Silences iceoryx2's own logging below `Error` (it logs a multi-KB dump
/// when it cleans up a dead node, which the stack reports itself).
pub fn quiet_iceoryx_logs() {
    set_log_level(LogLevel::Error);
}

/// Logging of a node binary: `tracing` to stderr, level from `SE3_LOG`
/// (default `info`), iceoryx2's own logging at `Error`.
pub fn init_process_logging() {
    quiet_iceoryx_logs();
    let filter = tracing_subscriber::EnvFilter::try_from_env("SE3_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(stderr_colour())
        .with_writer(std::io::stderr)
        .try_init();
}

/// Whether log lines on stderr get ANSI colours: only on a terminal, and
/// never when `NO_COLOR` is set to anything but the empty string (no-color.org).
pub fn stderr_colour() -> bool {
    colour_for(
        std::io::IsTerminal::is_terminal(&std::io::stderr()),
        std::env::var_os("NO_COLOR").as_deref(),
    )
}

fn colour_for(terminal: bool, no_color: Option<&std::ffi::OsStr>) -> bool {
    terminal && no_color.is_none_or(|v| v.is_empty())
}

/// Creates this process's iceoryx2 node `se3/<instance>/<kind>` (signals are
/// handled by the process, not by iceoryx2).
pub fn create_node<S: Service>(
    cfg: &Config,
    instance: &str,
    kind: ProcessKind,
) -> Result<Node<S>, ContractError> {
    validate_instance(instance)?;
    let name = node_name_string(instance, kind);
    let node_name = NodeName::new(&name).map_err(|e| ContractError::BadName {
        name: name.clone(),
        reason: format!("{e:?}"),
    })?;
    NodeBuilder::new()
        .name(&node_name)
        .config(cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| ContractError::Node {
            name,
            detail: format!("{e:?}"),
        })
}

fn contract_verifier() -> Result<AttributeVerifier, ContractError> {
    let bad = |what: &str| ContractError::BadName {
        name: what.to_string(),
        reason: "attribute".to_string(),
    };
    let key =
        AttributeKey::try_from(CONTRACT_VERSION_KEY).map_err(|_| bad(CONTRACT_VERSION_KEY))?;
    let version = msg::CONTRACT_VERSION.to_string();
    let value = AttributeValue::try_from(version.as_str()).map_err(|_| bad(&version))?;
    AttributeVerifier::new()
        .require(&key, &value)
        .map_err(|_| bad(CONTRACT_VERSION_KEY))
}

/// A topic's publish-subscribe service and its wake-up event service.
pub struct Channel<S: Service, M: Message> {
    pub instance: String,
    pub service: String,
    pub pubsub: publish_subscribe::PortFactory<S, M, ()>,
    pub event: event::PortFactory<S>,
}

/// Opens (or creates) the channel of message type `M` on `instance`, with the
/// topic's QoS and the contract-version check.
pub fn open_channel<S: Service, M: Message>(
    node: &Node<S>,
    instance: &str,
) -> Result<Channel<S, M>, ContractError> {
    let topic = M::TOPIC;
    let name = service_name(instance, topic)?;
    let service = name.as_str().to_string();
    let qos = topic.qos();
    let verifier = contract_verifier()?;
    let pubsub = retry_while_in_creation(pubsub_in_creation, || {
        node.service_builder(&name)
            .publish_subscribe::<M>()
            .max_publishers(qos.max_publishers)
            .max_subscribers(qos.max_subscribers)
            .subscriber_max_buffer_size(qos.max_buffer_size)
            .history_size(qos.history_size)
            .enable_safe_overflow(qos.safe_overflow)
            .subscriber_max_borrowed_samples(qos.max_borrowed)
            .open_or_create_with_attributes(&verifier)
    })
    .map_err(|e| pubsub_error(&service, e))?;
    let event = retry_while_in_creation(event_in_creation, || {
        node.service_builder(&name)
            .event()
            .max_notifiers(qos.max_publishers + 1)
            .max_listeners(qos.max_subscribers + 1)
            .notifier_dead_event(EventId::new(EVENT_PUBLISHER_DEAD))
            .open_or_create_with_attributes(&verifier)
    })
    .map_err(|e| event_error(&service, e))?;
    Ok(Channel {
        instance: instance.to_string(),
        service,
        pubsub,
        event,
    })
}

/// How long an open of a service that another process is creating (or removing) at
/// that moment is retried: iceoryx2 0.10's `open_or_create` can then report it as
/// missing, hanging in creation or in flux (seen when several stacks start at once);
/// its own creation timeout is 1 s.
pub const OPEN_RETRY_TIME: Duration = Duration::from_secs(3);

/// Runs `open` until it succeeds, fails for a reason `in_creation` does not call
/// transient, or [`OPEN_RETRY_TIME`] passes (then the last error).
fn retry_while_in_creation<T, E>(
    in_creation: fn(&E) -> bool,
    mut open: impl FnMut() -> Result<T, E>,
) -> Result<T, E> {
    let deadline = std::time::Instant::now() + OPEN_RETRY_TIME;
    loop {
        match open() {
            Err(e) if in_creation(&e) && std::time::Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(10));
            }
            other => return other,
        }
    }
}

fn pubsub_in_creation(e: &PublishSubscribeOpenOrCreateError) -> bool {
    use PublishSubscribeOpenError as O;
    matches!(
        e,
        PublishSubscribeOpenOrCreateError::SystemInFlux
            | PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                O::DoesNotExist | O::HangsInCreation | O::Interrupt
            )
    )
}

fn event_in_creation(e: &EventOpenOrCreateError) -> bool {
    matches!(
        e,
        EventOpenOrCreateError::SystemInFlux
            | EventOpenOrCreateError::EventOpenError(
                EventOpenError::DoesNotExist
                    | EventOpenError::HangsInCreation
                    | EventOpenError::Interrupt
            )
    )
}

fn pubsub_error(service: &str, e: PublishSubscribeOpenOrCreateError) -> ContractError {
    use PublishSubscribeOpenError as O;
    let service = service.to_string();
    match e {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            o @ (O::IncompatibleTypes
            | O::IncompatibleAttributes
            | O::VersionMismatch
            | O::IncompatibleOverflowBehavior),
        ) => ContractError::Incompatible {
            service,
            detail: format!("{o:?}"),
        },
        other => ContractError::Open {
            service,
            detail: format!("{other:?}"),
        },
    }
}

fn event_error(service: &str, e: EventOpenOrCreateError) -> ContractError {
    let service = service.to_string();
    match e {
        EventOpenOrCreateError::EventOpenError(
            o @ (EventOpenError::IncompatibleAttributes | EventOpenError::VersionMismatch),
        ) => ContractError::Incompatible {
            service: format!("{service} (event)"),
            detail: format!("{o:?}"),
        },
        other => ContractError::Open {
            service: format!("{service} (event)"),
            detail: format!("{other:?}"),
        },
    }
}

impl<S: Service, M: Message> Channel<S, M> {
    /// A publisher with its notifier. On `command` a second one is refused
    /// with [`ContractError::PublisherLimit`].
    pub fn outlet(&self) -> Result<Outlet<S, M>, ContractError> {
        let max = M::TOPIC.qos().max_publishers;
        let publisher = self.pubsub.publisher_builder().create().map_err(|e| {
            let detail = format!("{e:?}");
            if detail.contains("ExceedsMaxSupportedPublishers") {
                let hint = if M::TOPIC == Topic::Command {
                    ": another controller is already commanding this vehicle (stop it first)"
                } else {
                    ": another process already publishes this topic"
                };
                ContractError::PublisherLimit {
                    service: self.service.clone(),
                    max,
                    hint,
                }
            } else {
                ContractError::Port {
                    service: self.service.clone(),
                    what: "creating the publisher",
                    detail,
                }
            }
        })?;
        let notifier = self
            .event
            .notifier_builder()
            .default_event_id(EventId::new(EVENT_DATA))
            .create()
            .map_err(|e| ContractError::port(&self.service, "creating the notifier", e))?;
        Ok(Outlet::new(self.service.clone(), publisher, notifier))
    }

    /// A subscriber with a queue of `buffer` samples (at most the service's
    /// maximum) and its wake-up listener.
    pub fn inlet(&self, buffer: usize) -> Result<Inlet<S, M>, ContractError> {
        let subscriber = self.subscriber(buffer)?;
        let listener = self
            .event
            .listener_builder()
            .create()
            .map_err(|e| ContractError::port(&self.service, "creating the listener", e))?;
        Ok(Inlet::new(self.service.clone(), subscriber, Some(listener)))
    }

    /// A subscriber without a listener, for a reader that polls on its own
    /// clock (the launcher's recorder): publishers send it no wake-up, which
    /// keeps one notification per message off every stage's critical path.
    pub fn polled_inlet(&self, buffer: usize) -> Result<Inlet<S, M>, ContractError> {
        Ok(Inlet::new(
            self.service.clone(),
            self.subscriber(buffer)?,
            None,
        ))
    }

    fn subscriber(
        &self,
        buffer: usize,
    ) -> Result<iceoryx2::port::subscriber::Subscriber<S, M, ()>, ContractError> {
        let max = M::TOPIC.qos().max_subscribers;
        let buffer = buffer.clamp(1, M::TOPIC.qos().max_buffer_size);
        let subscriber = self
            .pubsub
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| {
                let detail = format!("{e:?}");
                if detail.contains("ExceedsMaxSupportedSubscribers") {
                    ContractError::SubscriberLimit {
                        service: self.service.clone(),
                        max,
                    }
                } else {
                    ContractError::Port {
                        service: self.service.clone(),
                        what: "creating the subscriber",
                        detail,
                    }
                }
            })?;
        Ok(subscriber)
    }

    pub fn publishers(&self) -> usize {
        self.pubsub.dynamic_config().number_of_publishers()
    }

    pub fn subscribers(&self) -> usize {
        self.pubsub.dynamic_config().number_of_subscribers()
    }
}

// ---------------------------------------------------------------------------
// Configuration shared by the node binaries.
// ---------------------------------------------------------------------------

/// A problem with the `[stack]` or `[run]` section, naming the field.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{field} {message}")]
    Invalid { field: String, message: String },
    #[error("cannot read config {path}: {message}")]
    Read { path: String, message: String },
    #[error("invalid config {origin}: [{section}]: {message}")]
    Parse {
        origin: String,
        section: String,
        message: String,
    },
}

fn invalid(field: &str, message: String) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_string(),
        message,
    }
}

/// What the plant applies while it has no fresh command.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailsafeMode {
    /// Collective thrust `m g` of the plant's vehicle and zero torque: the
    /// vehicle keeps its attitude rate and roughly its height (a bench
    /// failsafe; a real vehicle would also level).
    #[default]
    Hover,
    /// Zero thrust, zero torque (the vehicle falls).
    MotorsOff,
}

/// When the launcher pins the four processes onto one CPU.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CpuPinning {
    /// In lockstep only (default): the loop is a strict pipeline, one process
    /// works at a time, so one CPU loses nothing and every hop is a plain
    /// context switch instead of a cross-CPU wake-up (about 3x the throughput
    /// on a 2-vCPU VM, where waking an idle vCPU is expensive).
    #[default]
    Lockstep,
    /// In both clock modes.
    Always,
    /// Never: the scheduler places the processes.
    Never,
}

/// `[stack]`: how the processes run and watch each other.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StackConfig {
    /// Instance name: services are `se3/<instance>/<topic>` (default `default`; `--instance` overrides).
    pub instance: String,
    /// iceoryx2 file prefix; empty = iceoryx2's default `iox2_` (tests use their own).
    pub iceoryx_prefix: String,
    /// Plant: no fresh command for this long enters the failsafe, ms (default 20).
    pub command_timeout_ms: f64,
    /// Plant, lockstep: wall time to wait for command k before the failsafe, ms (default 2000).
    pub lockstep_timeout_ms: f64,
    /// What the plant applies in failsafe (default `hover`).
    pub failsafe: FailsafeMode,
    /// Realtime: an input silent for longer is reported as a silent peer, ms (default 100).
    pub peer_deadline_ms: f64,
    /// Plant, realtime: a tick waking later than this after its deadline is late, µs (default 500).
    pub late_threshold_us: f64,
    /// Heartbeat rate of every process, Hz (default 10).
    pub status_rate_hz: f64,
    /// Plant, realtime: `SCHED_FIFO` priority of the tick loop, 0 = normal scheduling (default 0).
    pub plant_realtime_priority: u32,
    /// Plant, realtime: lock memory with `mlockall` (default false).
    pub lock_memory: bool,
    /// When `se3 run` pins its four processes onto one CPU (default `lockstep`).
    pub cpu_pinning: CpuPinning,
    /// That CPU; -1 = the highest-numbered CPU the launcher may use (default -1).
    pub pinned_cpu: i32,
    /// What `se3 run` flies: `sim` (se3-plant + se3-sensors, default), `mavlink`
    /// (the se3-mavlink driver next to `se3`), or the path of a driver executable
    /// written with the driver kit (`se3 run --plant` overrides).
    pub plant: String,
    /// Extra command-line arguments for a driver (after the node arguments), e.g.
    /// its device path (default none; ignored with `plant = "sim"`).
    pub plant_args: Vec<String>,
    /// `se3 run`: wall time from starting the processes to the first recorded
    /// tick (every process connected and the vehicle ticking); past it the run
    /// stops with exit code 5, ms (default 20000).
    pub startup_timeout_ms: f64,
    /// `se3 run`: wall time without a new tick from the vehicle once it has
    /// ticked (a simulator gone, a driver stalled or hung) before the run
    /// stops as failed, exit code 6; a realtime run also fails when it is
    /// this far past its duration. ms (default 3000; more than
    /// `lockstep_timeout_ms`, which a lockstep plant may wait per tick).
    pub silence_timeout_ms: f64,
}

/// What `se3 run` starts in place of the vehicle (`stack.plant`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PlantChoice {
    /// `se3-plant` + `se3-sensors`.
    Sim,
    /// `se3-mavlink`, found next to the launcher.
    Mavlink,
    /// A driver executable (path as given).
    Driver(std::path::PathBuf),
}

impl PlantChoice {
    pub fn parse(s: &str) -> Result<Self, ConfigError> {
        match s.trim() {
            "sim" => Ok(Self::Sim),
            "mavlink" => Ok(Self::Mavlink),
            "" => Err(invalid(
                "stack.plant",
                "must be \"sim\", \"mavlink\" or the path of a driver executable, got \"\"".into(),
            )),
            path => Ok(Self::Driver(path.into())),
        }
    }
}

impl Default for StackConfig {
    fn default() -> Self {
        Self {
            instance: "default".to_string(),
            iceoryx_prefix: String::new(),
            command_timeout_ms: 20.0,
            lockstep_timeout_ms: 2000.0,
            failsafe: FailsafeMode::Hover,
            peer_deadline_ms: 100.0,
            late_threshold_us: 500.0,
            status_rate_hz: 10.0,
            plant_realtime_priority: 0,
            lock_memory: false,
            cpu_pinning: CpuPinning::Lockstep,
            pinned_cpu: -1,
            plant: "sim".to_string(),
            plant_args: Vec::new(),
            startup_timeout_ms: 20_000.0,
            silence_timeout_ms: 3000.0,
        }
    }
}

/// Validated [`StackConfig`].
#[derive(Clone, Debug, PartialEq)]
pub struct StackParams {
    pub instance: String,
    pub iceoryx_prefix: Option<String>,
    pub command_timeout: Duration,
    pub lockstep_timeout: Duration,
    pub failsafe: FailsafeMode,
    pub peer_deadline: Duration,
    pub late_threshold: Duration,
    pub status_period: Duration,
    pub plant_realtime_priority: u32,
    pub lock_memory: bool,
    pub cpu_pinning: CpuPinning,
    /// `None`: the highest-numbered allowed CPU.
    pub pinned_cpu: Option<usize>,
    pub plant: PlantChoice,
    pub plant_args: Vec<String>,
    pub startup_timeout: Duration,
    pub silence_timeout: Duration,
}

impl StackParams {
    /// The CPU the launcher pins the stack to in this clock mode, if any.
    pub fn cpu_for(&self, lockstep: bool) -> Option<usize> {
        let pin = match self.cpu_pinning {
            CpuPinning::Lockstep => lockstep,
            CpuPinning::Always => true,
            CpuPinning::Never => false,
        };
        if !pin {
            return None;
        }
        self.pinned_cpu
            .or_else(|| crate::clock::allowed_cpus().last().copied())
    }
}

fn positive_ms(field: &str, v: f64, max: f64) -> Result<Duration, ConfigError> {
    if v.is_finite() && v > 0.0 && v <= max {
        Ok(Duration::from_secs_f64(v * 1e-3))
    } else {
        Err(invalid(field, format!("must be in (0, {max}] ms, got {v}")))
    }
}

impl StackConfig {
    pub fn validate(&self) -> Result<StackParams, ConfigError> {
        validate_instance(&self.instance).map_err(|_| {
            invalid(
                "stack.instance",
                format!("{INSTANCE_RULE}, got {:?}", self.instance),
            )
        })?;
        let prefix = (!self.iceoryx_prefix.is_empty()).then(|| self.iceoryx_prefix.clone());
        if let Some(p) = &prefix
            && (p.len() > 32 || !p.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_'))
        {
            return Err(invalid(
                "stack.iceoryx_prefix",
                format!("must be up to 32 of [A-Za-z0-9_], got {p:?}"),
            ));
        }
        if !(self.status_rate_hz.is_finite()
            && self.status_rate_hz > 0.0
            && self.status_rate_hz <= 1000.0)
        {
            return Err(invalid(
                "stack.status_rate_hz",
                format!("must be in (0, 1000], got {}", self.status_rate_hz),
            ));
        }
        if self.plant_realtime_priority > 99 {
            return Err(invalid(
                "stack.plant_realtime_priority",
                format!(
                    "must be 0 (off) or 1..=99, got {}",
                    self.plant_realtime_priority
                ),
            ));
        }
        if self.pinned_cpu < -1 || self.pinned_cpu >= 1024 {
            return Err(invalid(
                "stack.pinned_cpu",
                format!("must be -1 (auto) or a CPU number, got {}", self.pinned_cpu),
            ));
        }
        if self.silence_timeout_ms <= self.lockstep_timeout_ms {
            return Err(invalid(
                "stack.silence_timeout_ms",
                format!(
                    "must be longer than stack.lockstep_timeout_ms = {} (a lockstep plant waits that long for a \
                     command before its failsafe step), got {}",
                    self.lockstep_timeout_ms, self.silence_timeout_ms
                ),
            ));
        }
        Ok(StackParams {
            instance: self.instance.clone(),
            iceoryx_prefix: prefix,
            command_timeout: positive_ms(
                "stack.command_timeout_ms",
                self.command_timeout_ms,
                60_000.0,
            )?,
            lockstep_timeout: positive_ms(
                "stack.lockstep_timeout_ms",
                self.lockstep_timeout_ms,
                600_000.0,
            )?,
            failsafe: self.failsafe,
            peer_deadline: positive_ms("stack.peer_deadline_ms", self.peer_deadline_ms, 600_000.0)?,
            late_threshold: Duration::from_secs_f64(
                positive_ms("stack.late_threshold_us", self.late_threshold_us, 1e6)?.as_secs_f64()
                    * 1e-3,
            ),
            status_period: Duration::from_secs_f64(1.0 / self.status_rate_hz),
            plant_realtime_priority: self.plant_realtime_priority,
            lock_memory: self.lock_memory,
            cpu_pinning: self.cpu_pinning,
            pinned_cpu: usize::try_from(self.pinned_cpu).ok(),
            plant: PlantChoice::parse(&self.plant)?,
            plant_args: self.plant_args.clone(),
            startup_timeout: positive_ms(
                "stack.startup_timeout_ms",
                self.startup_timeout_ms,
                3_600_000.0,
            )?,
            silence_timeout: positive_ms(
                "stack.silence_timeout_ms",
                self.silence_timeout_ms,
                3_600_000.0,
            )?,
        })
    }
}

/// The projection of the paper's printed initial attitude onto SO(3) (math doc).
pub const PAPER_INITIAL_ATTITUDE_ROWS: [[f64; 3]; 3] = [
    [-0.260629004, -0.438002551, 0.860364044],
    [0.513538781, -0.817527029, -0.260629004],
    [0.817527029, 0.373902825, 0.438002551],
];

/// `[run]`: written by the launcher into the resolved config it hands to every
/// child: the values the children cannot resolve themselves (the seed after
/// `--seed`, the duration after `--duration`, the initial state after the
/// scenario's projection onto SO(3)).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Plant tick and control rate, Hz (default 500).
    pub control_rate_hz: f64,
    /// Seed of every random number generator (default 0; < 2^63).
    pub seed: u64,
    /// The plant stops ticking after this simulated time, s (default 30).
    pub duration_s: f64,
    /// Initial position ρ(0), NED, m.
    pub initial_position_m: [f64; 3],
    /// Initial attitude R(0) by rows, a rotation (checked to 1e-9).
    pub initial_attitude_rows: [[f64; 3]; 3],
    /// Initial body velocity ν(0), m/s.
    pub initial_velocity_body_m_s: [f64; 3],
    /// Initial body angular velocity ω(0), rad/s.
    pub initial_angular_velocity_rad_s: [f64; 3],
}

impl Default for RunSection {
    fn default() -> Self {
        Self {
            control_rate_hz: 500.0,
            seed: 0,
            duration_s: 30.0,
            initial_position_m: [-1.0, 0.7, 4.0],
            initial_attitude_rows: PAPER_INITIAL_ATTITUDE_ROWS,
            initial_velocity_body_m_s: [0.1, -0.8, 0.7],
            initial_angular_velocity_rad_s: [-1.0, 0.3, -2.0],
        }
    }
}

impl RunSection {
    /// From a state (the launcher's side).
    pub fn with_initial_state(mut self, s: &crate::RigidBodyState) -> Self {
        self.initial_position_m = s.rho.into();
        self.initial_attitude_rows = [0, 1, 2].map(|i| [s.r[(i, 0)], s.r[(i, 1)], s.r[(i, 2)]]);
        self.initial_velocity_body_m_s = s.nu.into();
        self.initial_angular_velocity_rad_s = s.omega.into();
        self
    }

    /// Checks the section; returns the time base.
    pub fn validate(&self) -> Result<crate::clock::TimeBase, ConfigError> {
        if !(self.control_rate_hz.is_finite()
            && self.control_rate_hz >= 1.0
            && self.control_rate_hz <= 100_000.0)
        {
            return Err(invalid(
                "run.control_rate_hz",
                format!("must be in [1, 100000], got {}", self.control_rate_hz),
            ));
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0) {
            return Err(invalid(
                "run.duration_s",
                format!("must be positive, got {}", self.duration_s),
            ));
        }
        if self.seed > i64::MAX as u64 {
            return Err(invalid(
                "run.seed",
                format!("must be below 2^63, got {}", self.seed),
            ));
        }
        self.initial_state()?;
        Ok(crate::clock::TimeBase::from_rate_hz(self.control_rate_hz))
    }

    /// The initial rigid-body state.
    pub fn initial_state(&self) -> Result<crate::RigidBodyState, ConfigError> {
        let rows = self.initial_attitude_rows;
        let r = nalgebra::Matrix3::from_fn(|i, j| rows[i][j]);
        if !crate::so3::is_rotation(&r, 1e-9) {
            return Err(invalid(
                "run.initial_attitude_rows",
                format!("must be a rotation, got {rows:?}"),
            ));
        }
        let s = crate::RigidBodyState {
            rho: self.initial_position_m.into(),
            r,
            nu: self.initial_velocity_body_m_s.into(),
            omega: self.initial_angular_velocity_rad_s.into(),
        };
        if !s.is_finite() {
            return Err(invalid("run.initial_*", "must be finite".to_string()));
        }
        Ok(s)
    }
}

/// The resolved scenario file a node reads: each process takes the tables it
/// needs and ignores the others.
#[derive(Clone, Debug, Default)]
pub struct ResolvedConfig {
    pub origin: String,
    pub table: toml::Table,
}

impl ResolvedConfig {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let table: toml::Table = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            section: "*".to_string(),
            message: e.to_string(),
        })?;
        Ok(Self {
            origin: origin.to_string(),
            table,
        })
    }

    /// Deserialises table `name` (its `Default` when absent).
    pub fn section<T: serde::de::DeserializeOwned + Default>(
        &self,
        name: &str,
    ) -> Result<T, ConfigError> {
        match self.table.get(name) {
            None => Ok(T::default()),
            Some(v) => v
                .clone()
                .try_into()
                .map_err(|e: toml::de::Error| ConfigError::Parse {
                    origin: self.origin.clone(),
                    section: name.to_string(),
                    message: e.to_string(),
                }),
        }
    }
}

/// Exit codes of the node binaries (the launcher reports them).
pub mod exit_code {
    /// Stopped by a signal, clean shutdown.
    pub const OK: u8 = 0;
    /// A runtime failure (iceoryx2 port error, ...).
    pub const RUNTIME: u8 = 1;
    /// The configuration was refused.
    pub const CONFIG: u8 = 2;
    /// The contract refused the connection (second command publisher, other build).
    pub const CONTRACT: u8 = 3;
}

/// Why a node stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error("configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Contract(#[from] ContractError),
    #[error("{0}")]
    Runtime(String),
}

impl From<ConfigError> for NodeError {
    fn from(e: ConfigError) -> Self {
        NodeError::Config(e.to_string())
    }
}

impl NodeError {
    pub fn exit_code(&self) -> u8 {
        match self {
            NodeError::Config(_) => exit_code::CONFIG,
            NodeError::Contract(
                ContractError::PublisherLimit { .. }
                | ContractError::SubscriberLimit { .. }
                | ContractError::Incompatible { .. }
                | ContractError::BadInstance(_),
            ) => exit_code::CONTRACT,
            NodeError::Contract(_) | NodeError::Runtime(_) => exit_code::RUNTIME,
        }
    }
}

/// The options every node binary takes on its command line.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NodeOptions {
    /// The resolved scenario file (absent: every section at its default).
    pub config: Option<std::path::PathBuf>,
    /// Overrides `stack.instance`.
    pub instance: Option<String>,
    /// Overrides `stack.iceoryx_prefix`.
    pub iceoryx_prefix: Option<String>,
    /// `--lockstep` (else realtime).
    pub lockstep: bool,
    /// `--busy-poll`: poll the inputs (yielding the CPU between polls) instead of sleeping.
    pub busy_poll: bool,
    /// Plant: wait for a `Start` on the control topic before tick 0.
    pub wait_for_start: bool,
    /// Run on this CPU only (`--cpu`, set by the launcher per `stack.cpu_pinning`).
    pub cpu: Option<usize>,
}

/// Everything a node needs besides its own library's sections.
#[derive(Clone, Debug)]
pub struct NodeContext {
    pub kind: ProcessKind,
    pub config: ResolvedConfig,
    pub stack: StackParams,
    pub run: RunSection,
    pub time: crate::clock::TimeBase,
    pub clock: msg::ClockMode,
    pub busy_poll: bool,
    pub wait_for_start: bool,
    pub iceoryx: Config,
    /// Test-only fault injection for this process (`[faults]`; empty normally).
    pub faults: crate::faults::FaultPlan,
}

impl NodeContext {
    /// Reads the config file and applies the command-line overrides (and
    /// `--cpu`: pins the calling thread, a warning if refused).
    pub fn new(kind: ProcessKind, opts: &NodeOptions) -> Result<Self, ConfigError> {
        if let Some(cpu) = opts.cpu
            && !crate::clock::pin_to_cpu(cpu)
        {
            tracing::warn!(cpu, "cannot pin to the CPU; running unpinned");
        }
        let config = match &opts.config {
            Some(path) => ResolvedConfig::load(path)?,
            None => ResolvedConfig {
                origin: "(defaults)".to_string(),
                table: toml::Table::new(),
            },
        };
        let mut stack_cfg: StackConfig = config.section("stack")?;
        if let Some(i) = &opts.instance {
            stack_cfg.instance = i.clone();
        }
        if let Some(p) = &opts.iceoryx_prefix {
            stack_cfg.iceoryx_prefix = p.clone();
        }
        let stack = stack_cfg.validate()?;
        let run: RunSection = config.section("run")?;
        let time = run.validate()?;
        // Test-only: `[faults]` makes this process's outlets corrupt messages.
        let faults = crate::faults::plan_from_config(&config, kind, time.dt_ns)?;
        let iceoryx = iceoryx_config(stack.iceoryx_prefix.as_deref())
            .map_err(|e| invalid("stack.iceoryx_prefix", e.to_string()))?;
        Ok(Self {
            kind,
            config,
            stack,
            run,
            time,
            clock: if opts.lockstep {
                msg::ClockMode::Lockstep
            } else {
                msg::ClockMode::Realtime
            },
            busy_poll: opts.busy_poll,
            wait_for_start: opts.wait_for_start,
            iceoryx,
            faults,
        })
    }

    /// The last tick of the run (`duration_s / dt`, rounded as `se3 sim`).
    pub fn last_tick(&self) -> u64 {
        self.time.ticks_in(self.run.duration_s)
    }

    /// How long an input may be silent before its peer is reported: the
    /// configured deadline in realtime, the lockstep timeout in lockstep.
    pub fn input_deadline(&self) -> Duration {
        match self.clock {
            msg::ClockMode::Realtime => self.stack.peer_deadline,
            msg::ClockMode::Lockstep => self.stack.lockstep_timeout,
        }
    }

    pub fn instance(&self) -> &str {
        &self.stack.instance
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{ActuatorCommand, Header, StateEstimate, Status, VehicleTruth};

    #[test]
    fn an_open_is_retried_while_the_service_is_in_creation_and_not_for_other_errors() {
        let mut calls = 0;
        let r: Result<u32, EventOpenOrCreateError> =
            retry_while_in_creation(event_in_creation, || {
                calls += 1;
                if calls < 3 {
                    Err(EventOpenOrCreateError::EventOpenError(
                        EventOpenError::DoesNotExist,
                    ))
                } else {
                    Ok(7)
                }
            });
        assert_eq!((r.ok(), calls), (Some(7), 3));
        let mut calls = 0;
        let r: Result<u32, EventOpenOrCreateError> =
            retry_while_in_creation(event_in_creation, || {
                calls += 1;
                Err(EventOpenOrCreateError::EventOpenError(
                    EventOpenError::IncompatibleAttributes,
                ))
            });
        assert!(r.is_err());
        assert_eq!(calls, 1, "an incompatible service is refused at once");
    }

    /// A unique iceoryx2 prefix per test (processes and threads of other tests never see it).
    fn test_config(tag: &str) -> Config {
        let prefix = format!("se3t{}_{}_", std::process::id() % 100_000, tag);
        iceoryx_config(Some(&prefix)).expect("prefix")
    }

    #[test]
    fn service_names_live_under_the_instance() {
        assert_eq!(service_name_string("bench", Topic::Imu), "se3/bench/imu");
        assert!(service_name("bench-2_x", Topic::Command).is_ok());
        assert!(matches!(
            service_name("a/b", Topic::Imu),
            Err(ContractError::BadInstance(_))
        ));
        assert!(matches!(
            service_name("", Topic::Imu),
            Err(ContractError::BadInstance(_))
        ));
        assert_eq!(
            kind_of_node("bench", "se3/bench/controller"),
            Some(ProcessKind::Controller)
        );
        assert_eq!(kind_of_node("bench", "se3/other/controller"), None);
        assert_eq!(kind_of_node("bench", "se3/bench/nonsense"), None);
    }

    #[test]
    fn only_the_command_topic_is_exclusive_among_process_topics() {
        for t in Topic::ALL {
            let q = t.qos();
            assert!(q.max_buffer_size >= 8 && q.max_subscribers >= 4, "{t:?}");
            assert!(q.max_buffer_size > q.history_size);
        }
        assert_eq!(Topic::Command.qos().max_publishers, 1);
        // 4 s of 500 Hz data for the recorder.
        assert!(Topic::Truth.qos().max_buffer_size >= 2 * msg::RECORDER_WINDOW_TICKS as usize);
    }

    #[test]
    fn a_second_command_publisher_is_refused_clearly() {
        let cfg = test_config("cmd2");
        let node = create_node::<ipc::Service>(&cfg, "t1", ProcessKind::Controller).expect("node");
        let ch = open_channel::<_, ActuatorCommand>(&node, "t1").expect("channel");
        let _first = ch.outlet().expect("first publisher");
        let node2 = create_node::<ipc::Service>(&cfg, "t1", ProcessKind::Other).expect("node");
        let ch2 = open_channel::<_, ActuatorCommand>(&node2, "t1").expect("channel");
        let err = ch2
            .outlet()
            .err()
            .expect("second publisher must be refused");
        assert!(
            matches!(err, ContractError::PublisherLimit { max: 1, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("another controller"), "{err}");
        // Other topics admit monitors as extra subscribers, and statuses several publishers.
        let st = open_channel::<_, Status>(&node2, "t1").expect("status");
        let _a = st.outlet().expect("status publisher 1");
        let _b = open_channel::<_, Status>(&node, "t1")
            .expect("status")
            .outlet()
            .expect("status publisher 2");
    }

    #[test]
    fn a_mismatched_contract_version_is_a_clear_error() {
        let cfg = test_config("ver");
        let node = create_node::<ipc::Service>(&cfg, "t2", ProcessKind::Other).expect("node");
        let name = service_name("t2", Topic::Estimate).expect("name");
        let key = AttributeKey::try_from(CONTRACT_VERSION_KEY).expect("key");
        let old = AttributeValue::try_from("0").expect("value");
        let _old_build = node
            .service_builder(&name)
            .publish_subscribe::<StateEstimate>()
            .max_publishers(1)
            .max_subscribers(6)
            .subscriber_max_buffer_size(8192)
            .create_with_attributes(
                &AttributeSpecifier::new()
                    .define(&key, &old)
                    .expect("define"),
            )
            .expect("old service");
        let err = open_channel::<_, StateEstimate>(&node, "t2")
            .err()
            .expect("must refuse");
        assert!(matches!(err, ContractError::Incompatible { .. }), "{err}");
        assert!(err.to_string().contains("se3/t2/estimate"), "{err}");
        // And a different message layout under the same name is refused too.
        let err = open_channel::<_, VehicleTruthAsEstimate>(&node, "t2")
            .err()
            .expect("must refuse");
        assert!(matches!(err, ContractError::Incompatible { .. }), "{err}");
    }

    /// A foreign type posing on the estimate topic (another build's layout).
    #[repr(C)]
    #[derive(Clone, Copy, Debug, ZeroCopySend)]
    #[type_name("se3::StateEstimate/0")]
    struct VehicleTruthAsEstimate {
        header: Header,
        other: [f64; 3],
    }
    impl Message for VehicleTruthAsEstimate {
        const TOPIC: Topic = Topic::Estimate;
        fn header(&self) -> &Header {
            &self.header
        }
        fn header_mut(&mut self) -> &mut Header {
            &mut self.header
        }
        fn validate(&self) -> Result<(), msg::Invalid> {
            Ok(())
        }
    }

    #[test]
    fn inlets_count_rejected_and_lost_messages() {
        let cfg = test_config("inlet");
        let node = create_node::<ipc::Service>(&cfg, "t3", ProcessKind::Plant).expect("node");
        let ch = open_channel::<_, VehicleTruth>(&node, "t3").expect("channel");
        let mut out = ch.outlet().expect("publisher");
        let inlet = ch.inlet(16).expect("subscriber");
        let mut good = VehicleTruth::default();
        good.set_state(&crate::RigidBodyState::at_rest());
        out.publish(good, 0, 0).expect("send");
        let mut bad = good;
        bad.position_m.x = f64::NAN;
        out.publish(bad, 1, 2_000_000).expect("send");
        out.skip_sequence_numbers(2); // as if two samples were lost
        out.publish(good, 4, 8_000_000).expect("send");
        let mut ticks = Vec::new();
        while let Some(m) = inlet.take().expect("receive") {
            ticks.push(m.header.tick);
        }
        assert_eq!(ticks, vec![0, 4]);
        let c = inlet.counters();
        assert_eq!((c.received, c.rejected, c.lost), (2, 1, 2));
        assert_eq!(
            inlet.last_rejection().map(|r| r.to_string()),
            Some("truth.position_m is not finite".into())
        );
    }

    #[test]
    fn stack_config_is_validated_with_field_names() {
        assert!(StackConfig::default().validate().is_ok());
        let err = StackConfig {
            command_timeout_ms: -1.0,
            ..Default::default()
        }
        .validate()
        .expect_err("bad");
        assert!(
            err.to_string().starts_with("stack.command_timeout_ms"),
            "{err}"
        );
        let err = StackConfig {
            instance: "a b".into(),
            ..Default::default()
        }
        .validate()
        .expect_err("bad");
        assert!(err.to_string().starts_with("stack.instance"), "{err}");
        assert_eq!(
            err.to_string().matches("stack.instance").count(),
            1,
            "the field is named once: {err}"
        );
        let cfg = ResolvedConfig::parse("[stack]\ncommand_timeot_ms = 3\n", "t").expect("toml");
        let err = cfg.section::<StackConfig>("stack").expect_err("typo");
        assert!(err.to_string().contains("command_timeot_ms"), "{err}");
        let cfg =
            ResolvedConfig::parse("[stack]\nfailsafe = \"motors_off\"\n[other]\nx = 1\n", "t")
                .expect("toml");
        let s: StackConfig = cfg.section("stack").expect("valid");
        assert_eq!(s.failsafe, FailsafeMode::MotorsOff);
        let r: RunSection = cfg.section("run").expect("absent is default");
        assert_eq!(r, RunSection::default());
    }

    #[test]
    fn log_colours_only_on_a_terminal_and_never_with_no_color() {
        use std::ffi::OsStr;
        assert!(colour_for(true, None));
        assert!(
            !colour_for(false, None),
            "a pipe or file gets no ANSI codes"
        );
        assert!(!colour_for(true, Some(OsStr::new("1"))));
        assert!(
            colour_for(true, Some(OsStr::new(""))),
            "empty NO_COLOR is unset"
        );
    }

    #[test]
    fn the_launchers_wall_clock_limits_are_validated_with_their_names() {
        let p = StackConfig::default().validate().expect("defaults");
        assert_eq!(p.startup_timeout, Duration::from_secs(20));
        assert_eq!(p.silence_timeout, Duration::from_secs(3));
        for (cfg, field) in [
            (
                StackConfig {
                    startup_timeout_ms: 0.0,
                    ..Default::default()
                },
                "stack.startup_timeout_ms",
            ),
            (
                StackConfig {
                    silence_timeout_ms: f64::NAN,
                    ..Default::default()
                },
                "stack.silence_timeout_ms",
            ),
            (
                StackConfig {
                    silence_timeout_ms: 1000.0,
                    lockstep_timeout_ms: 2000.0,
                    ..Default::default()
                },
                "stack.silence_timeout_ms",
            ),
        ] {
            let err = cfg.validate().expect_err("bad");
            assert!(err.to_string().starts_with(field), "{err}");
        }
    }

    #[test]
    fn run_section_round_trips_through_toml() {
        let mut s = crate::RigidBodyState::at_rest();
        s.r = crate::so3::exp(&nalgebra::Vector3::new(0.3, -1.2, 2.0));
        s.rho.x = 0.1 + 0.2;
        let run = RunSection {
            seed: 42,
            ..Default::default()
        }
        .with_initial_state(&s);
        let text = toml::to_string(&toml::Table::from_iter([(
            "run".to_string(),
            toml::Value::try_from(&run).expect("value"),
        )]))
        .expect("toml");
        let back: RunSection = ResolvedConfig::parse(&text, "t")
            .expect("parse")
            .section("run")
            .expect("run");
        assert_eq!(back, run);
        assert_eq!(back.initial_state().expect("state"), s);
        assert!(
            RunSection {
                control_rate_hz: 0.0,
                ..Default::default()
            }
            .validate()
            .is_err()
        );
        let mut bad = RunSection::default();
        bad.initial_attitude_rows[0][0] = 2.0;
        let err = bad.validate().expect_err("not a rotation");
        assert!(
            err.to_string().starts_with("run.initial_attitude_rows"),
            "{err}"
        );
    }
}
