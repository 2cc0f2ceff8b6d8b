//! The bridge's Zenoh keys, all under `<prefix>/<instance>/`:
//!
//! | key | what |
//! |---|---|
//! | `<prefix>/<instance>/<topic>` | telemetry: one topic's messages, protobuf (encoding `application/protobuf;<schema>`) |
//! | `<prefix>/<instance>/schema/<topic>` | queryable: the topic's protobuf schema (a `FileDescriptorSet`) |
//! | `<prefix>/<instance>/operator` | queryable: operator requests (JSON), each answered with the commander's reply |
//! | `<prefix>/<instance>/link/<name>` | liveliness tokens of the operators' ground stations (the operator link) |
//! | `<prefix>/<instance>/bridge` | the bridge's own liveliness token |

use se3_core::topics::Topic;

/// Checks one key chunk (a prefix or an instance): non-empty, no `/` and none of
/// Zenoh's wildcard or reserved characters.
pub fn check_chunk(s: &str) -> Result<(), String> {
    if s.is_empty() {
        return Err("empty".to_string());
    }
    if let Some(c) = s
        .chars()
        .find(|c| matches!(c, '/' | '*' | '$' | '?' | '#' | '@'))
    {
        return Err(format!("{s:?} has {c:?} (a key chunk has no / * $ ? # @)"));
    }
    Ok(())
}

/// The keys of one bridged stack.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Keys {
    root: String,
}

impl Keys {
    /// The keys of `instance` under `prefix`.
    pub fn new(prefix: &str, instance: &str) -> Result<Self, String> {
        check_chunk(prefix)?;
        check_chunk(instance)?;
        Ok(Self {
            root: format!("{prefix}/{instance}"),
        })
    }

    /// `<prefix>/<instance>`.
    pub fn root(&self) -> &str {
        &self.root
    }

    pub fn telemetry(&self, topic: Topic) -> String {
        format!("{}/{}", self.root, topic.name())
    }

    pub fn schema(&self, topic: Topic) -> String {
        format!("{}/schema/{}", self.root, topic.name())
    }

    /// Every schema key (the bridge's schema queryable).
    pub fn schemas(&self) -> String {
        format!("{}/schema/*", self.root)
    }

    pub fn operator(&self) -> String {
        format!("{}/operator", self.root)
    }

    /// An operator's liveliness token.
    pub fn link(&self, name: &str) -> String {
        format!("{}/link/{name}", self.root)
    }

    /// Every operator's liveliness token.
    pub fn links(&self) -> String {
        format!("{}/link/*", self.root)
    }

    pub fn bridge(&self) -> String {
        format!("{}/bridge", self.root)
    }

    /// The topic a schema key names (`None`: not one of this stack's schema keys).
    pub fn topic_of_schema_key(&self, key: &str) -> Option<Topic> {
        let name = key.strip_prefix(&self.root)?.strip_prefix("/schema/")?;
        Topic::ALL.iter().copied().find(|t| t.name() == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_under_the_prefix_and_instance() {
        let k = Keys::new("se3", "alpha").expect("valid");
        assert_eq!(k.telemetry(Topic::Estimate), "se3/alpha/estimate");
        assert_eq!(k.operator(), "se3/alpha/operator");
        assert_eq!(k.link("gcs"), "se3/alpha/link/gcs");
        assert_eq!(k.schema(Topic::Status), "se3/alpha/schema/status");
        assert_eq!(
            k.topic_of_schema_key("se3/alpha/schema/status"),
            Some(Topic::Status)
        );
        assert_eq!(k.topic_of_schema_key("se3/beta/schema/status"), None);
        assert_eq!(k.topic_of_schema_key("se3/alpha/schema/nope"), None);
    }

    #[test]
    fn wildcards_and_slashes_are_refused_in_a_chunk() {
        for bad in ["", "a/b", "*", "a**", "$x", "q?", "#", "@adm"] {
            assert!(Keys::new(bad, "i").is_err(), "{bad:?}");
            assert!(Keys::new("se3", bad).is_err(), "{bad:?}");
        }
    }
}
