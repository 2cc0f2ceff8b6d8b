//! Opening the contract's services: the iceoryx2 config and node of a process,
//! and [`Channel`] (a topic's publish-subscribe service with its wake-up event
//! service, opened with the topic's QoS and the contract-version check), from
//! which its typed ports ([`crate::ports`]) are made.

use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::builder::request_response::{
    RequestResponseOpenError, RequestResponseOpenOrCreateError,
};
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use se3_core::msg::{self, Message, ProcessKind};
use se3_core::names::{NameError, node_name_string, service_name, validate_instance};
use se3_core::topics::{CONTRACT_VERSION_KEY, EVENT_DATA, EVENT_PUBLISHER_DEAD, Topic};

use crate::error::ContractError;
use crate::ports::{Inlet, Outlet};

/// An iceoryx2 config: the defaults, with `prefix` as file prefix (`None` or
/// empty keeps iceoryx2's own `iox2_`). Processes that must talk to each other
/// need the same prefix. Never reads a config file, so no warning about one.
pub fn iceoryx_config(prefix: Option<&str>) -> Result<Config, ContractError> {
    let mut cfg = Config::default();
    if let Some(p) = prefix.filter(|p| !p.is_empty()) {
        cfg.global.prefix = FileName::new(p.as_bytes()).map_err(|e| {
            ContractError::Name(NameError::BadName {
                name: p.to_string(),
                reason: format!("{e:?}"),
            })
        })?;
    }
    Ok(cfg)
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
    let node_name = NodeName::new(&name).map_err(|e| {
        ContractError::Name(NameError::BadName {
            name: name.clone(),
            reason: format!("{e:?}"),
        })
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
    let bad = |what: &str| {
        ContractError::Name(NameError::BadName {
            name: what.to_string(),
            reason: "attribute".to_string(),
        })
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

/// The operator's request-response service (`se3/<instance>/operator`): requests
/// [`msg::OperatorRequest`], one reply [`msg::RequestReply`] each; one server (the
/// commander), up to 8 clients (`se3 cmd`, bridges), one request in flight per client.
pub type OperatorService<S> =
    request_response::PortFactory<S, msg::OperatorRequest, (), msg::RequestReply, ()>;

/// Opens (or creates) the operator service of `instance` with the contract-version check.
pub fn open_operator<S: Service>(
    node: &Node<S>,
    instance: &str,
) -> Result<OperatorService<S>, ContractError> {
    let topic = Topic::Operator;
    let name = service_name(instance, topic)?;
    let service = name.as_str().to_string();
    let qos = topic.qos();
    let verifier = contract_verifier()?;
    retry_while_in_creation(request_response_in_creation, || {
        node.service_builder(&name)
            .request_response::<msg::OperatorRequest, msg::RequestReply>()
            .max_servers(qos.max_subscribers)
            .max_clients(qos.max_publishers)
            .max_active_requests_per_client(1)
            .max_response_buffer_size(qos.max_buffer_size)
            .max_borrowed_responses_per_pending_response(qos.max_borrowed)
            .open_or_create_with_attributes(&verifier)
    })
    .map_err(|e| {
        use RequestResponseOpenError as O;
        match e {
            RequestResponseOpenOrCreateError::RequestResponseOpenError(
                o @ (O::IncompatibleRequestOrResponseType | O::IncompatibleAttributes),
            ) => ContractError::Incompatible {
                service,
                detail: format!("{o:?}"),
            },
            other => ContractError::Open {
                service,
                detail: format!("{other:?}"),
            },
        }
    })
}

fn request_response_in_creation(e: &RequestResponseOpenOrCreateError) -> bool {
    use RequestResponseOpenError as O;
    matches!(
        e,
        RequestResponseOpenOrCreateError::SystemInFlux
            | RequestResponseOpenOrCreateError::RequestResponseOpenError(
                O::DoesNotExist | O::HangsInCreation | O::Interrupt
            )
    )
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

    /// A lockstep pipeline input: a subscriber without a listener while it polls,
    /// which makes one only to sleep through a stall ([`Inlet::wait_lockstep`]).
    pub fn lockstep_inlet(self, buffer: usize) -> Result<Inlet<S, M>, ContractError> {
        let inlet = self.polled_inlet(buffer)?;
        Ok(inlet.with_listener_on_demand(self.event))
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

#[cfg(test)]
mod tests {
    use super::*;
    use se3_core::msg::{ActuatorCommand, Header, StateEstimate, Status, VehicleTruth};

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
    fn a_lockstep_input_polls_without_a_listener_and_sleeps_through_a_stall_in_one() {
        let cfg = test_config("lockstep");
        let listeners = |node: &Node<ipc::Service>| {
            open_channel::<_, VehicleTruth>(node, "t4")
                .expect("channel")
                .event
                .dynamic_config()
                .number_of_listeners()
        };
        let mut truth = VehicleTruth::default();
        truth.set_state(&se3_core::RigidBodyState::at_rest());
        let node = create_node::<ipc::Service>(&cfg, "t4", ProcessKind::Sensors).expect("node");
        let inlet = open_channel::<_, VehicleTruth>(&node, "t4")
            .expect("channel")
            .lockstep_inlet(16)
            .expect("subscriber");
        assert_eq!(listeners(&node), 0, "polling: nobody to wake");
        // A stall: nothing comes within the polling time, so the inlet sleeps in a
        // listener of its own, which the publisher's sample wakes.
        let publisher = {
            let cfg = cfg.clone();
            std::thread::spawn(move || {
                let node =
                    create_node::<ipc::Service>(&cfg, "t4", ProcessKind::Plant).expect("node");
                let mut out = open_channel::<_, VehicleTruth>(&node, "t4")
                    .expect("channel")
                    .outlet()
                    .expect("publisher");
                let t0 = std::time::Instant::now();
                while listeners(&node) == 0 {
                    assert!(
                        t0.elapsed() < Duration::from_secs(5),
                        "no listener for the stall"
                    );
                    std::thread::sleep(Duration::from_millis(1));
                }
                std::thread::sleep(Duration::from_millis(20));
                out.publish(truth, 0, 0).expect("send");
                // Then one within the polling time of the next wait.
                std::thread::sleep(Duration::from_millis(50));
                out.publish(truth, 1, 2_000_000).expect("send");
                std::thread::sleep(Duration::from_millis(200));
            })
        };
        let t0 = std::time::Instant::now();
        inlet.wait_lockstep(Duration::from_secs(10)).expect("wait");
        let waited = t0.elapsed();
        assert!(
            waited >= Duration::from_millis(20) && waited < Duration::from_secs(5),
            "slept until the sample woke it: {waited:?}"
        );
        assert_eq!(inlet.take().expect("take").map(|t| t.header.tick), Some(0));
        assert_eq!(listeners(&node), 1, "kept until polling keeps up again");
        // Sample 1 is queued by the time this polls again: the listener goes.
        std::thread::sleep(Duration::from_millis(100));
        inlet.wait_lockstep(Duration::from_secs(1)).expect("wait");
        assert_eq!(inlet.take().expect("take").map(|t| t.header.tick), Some(1));
        assert_eq!(listeners(&node), 0, "polling again: nobody to wake");
        // With nothing to come, the wait ends at its timeout.
        let t0 = std::time::Instant::now();
        inlet
            .wait_lockstep(Duration::from_millis(30))
            .expect("wait");
        assert!(t0.elapsed() >= Duration::from_millis(30));
        assert!(inlet.take().expect("take").is_none());
        publisher.join().expect("publisher");
    }

    #[test]
    fn inlets_count_rejected_and_lost_messages() {
        let cfg = test_config("inlet");
        let node = create_node::<ipc::Service>(&cfg, "t3", ProcessKind::Plant).expect("node");
        let ch = open_channel::<_, VehicleTruth>(&node, "t3").expect("channel");
        let mut out = ch.outlet().expect("publisher");
        let inlet = ch.inlet(16).expect("subscriber");
        let mut good = VehicleTruth::default();
        good.set_state(&se3_core::RigidBodyState::at_rest());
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
}
