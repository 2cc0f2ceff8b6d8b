//! Names on the bus: services `se3/<instance>/<topic>` and nodes
//! `se3/<instance>/<process>`, and the rule an instance name follows.

use iceoryx2::prelude::ServiceName;

use crate::msg::ProcessKind;
use crate::topics::{SERVICE_ROOT, Topic};

/// What an instance name must be (it becomes part of service and node names).
pub const INSTANCE_RULE: &str = "must be 1..=32 characters of [A-Za-z0-9_-]";

/// A name the bus refuses.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum NameError {
    /// The instance breaks [`INSTANCE_RULE`].
    BadInstance(String),
    /// iceoryx2 refuses the name (`reason` is its error).
    BadName { name: String, reason: String },
}

impl core::fmt::Display for NameError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            NameError::BadInstance(got) => write!(f, "stack.instance {INSTANCE_RULE}, got {got:?}"),
            NameError::BadName { name, reason } => {
                write!(f, "invalid iceoryx2 name {name:?}: {reason}")
            }
        }
    }
}

impl std::error::Error for NameError {}

/// Checks an instance name (it becomes part of service and node names).
pub fn validate_instance(instance: &str) -> Result<(), NameError> {
    let ok = !instance.is_empty()
        && instance.len() <= 32
        && instance
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(NameError::BadInstance(instance.to_string()))
    }
}

/// `se3/<instance>/<topic>`.
pub fn service_name_string(instance: &str, topic: Topic) -> String {
    format!("{SERVICE_ROOT}/{instance}/{}", topic.name())
}

/// `se3/<instance>/<topic>` as an iceoryx2 [`ServiceName`].
pub fn service_name(instance: &str, topic: Topic) -> Result<ServiceName, NameError> {
    validate_instance(instance)?;
    let name = service_name_string(instance, topic);
    ServiceName::new(&name).map_err(|e| NameError::BadName {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn service_names_live_under_the_instance() {
        assert_eq!(service_name_string("bench", Topic::Imu), "se3/bench/imu");
        assert!(service_name("bench-2_x", Topic::Command).is_ok());
        assert!(matches!(
            service_name("a/b", Topic::Imu),
            Err(NameError::BadInstance(_))
        ));
        assert!(matches!(
            service_name("", Topic::Imu),
            Err(NameError::BadInstance(_))
        ));
        assert_eq!(
            kind_of_node("bench", "se3/bench/controller"),
            Some(ProcessKind::Controller)
        );
        assert_eq!(kind_of_node("bench", "se3/other/controller"), None);
        assert_eq!(kind_of_node("bench", "se3/bench/nonsense"), None);
    }
}
