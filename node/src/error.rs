//! What can go wrong when a process opens or uses the contract's services.

use se3_core::msg;
use se3_core::names::NameError;

/// Errors of the contract layer; messages say what to do.
#[derive(Debug, thiserror::Error)]
pub enum ContractError {
    /// An instance or iceoryx2 name the bus refuses.
    #[error(transparent)]
    Name(#[from] NameError),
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
    pub(crate) fn port(service: &str, what: &'static str, e: impl core::fmt::Debug) -> Self {
        ContractError::Port {
            service: service.to_string(),
            what,
            detail: format!("{e:?}"),
        }
    }
}
