//! Telemetry: which messages the bridge forwards (a decimator per topic and
//! publisher), and how a remote client reads them back (protobuf by the schema, as
//! the recordings; [`to_json`] gives the same fields `se3 echo --json` prints).

use std::collections::BTreeMap;

use anyhow::{Context, Result};
use prost_reflect::{DescriptorPool, DynamicMessage, MessageDescriptor, ReflectMessage, Value};
use se3_core::topics::Topic;

/// Forwards at most `rate_hz` messages per second of sample time, separately for each
/// publisher of the topic (`source`: the status topic has one per process).
#[derive(Clone, Debug)]
pub struct Decimator {
    interval_ns: u64,
    next_ns: BTreeMap<u32, u64>,
}

impl Decimator {
    pub fn new(rate_hz: f64) -> Self {
        Self {
            interval_ns: (1e9 / rate_hz).round() as u64,
            next_ns: BTreeMap::new(),
        }
    }

    /// Whether the message of `source` sampled at `sample_time_ns` is forwarded. The
    /// next slot starts one interval after the forwarded one (a late message does not
    /// shift the grid by more than it is late), so the rate holds on average.
    pub fn admit(&mut self, source: u32, sample_time_ns: u64) -> bool {
        let t = sample_time_ns;
        let Some(next) = self.next_ns.get_mut(&source) else {
            self.next_ns.insert(source, t + self.interval_ns);
            return true;
        };
        if t < *next && *next - t <= 4 * self.interval_ns {
            return false;
        }
        // Forwarded; a jump back by more than a few intervals (a restarted run) restarts the grid.
        *next = if t >= *next && t - *next < self.interval_ns {
            *next + self.interval_ns
        } else {
            t + self.interval_ns
        };
        true
    }
}

/// The message descriptor of `topic` (from the same schema the bridge publishes with).
pub fn descriptor(topic: Topic) -> Result<MessageDescriptor> {
    let schema = se3_tools::topics::schema_of(topic)
        .with_context(|| format!("{} has no schema", topic.name()))?;
    let pool = DescriptorPool::decode(schema.data.as_ref())
        .with_context(|| format!("bad schema of {}", topic.name()))?;
    pool.get_message_by_name(&schema.name)
        .with_context(|| format!("no message {} in its schema", schema.name))
}

/// Decodes one telemetry payload.
pub fn decode(desc: &MessageDescriptor, bytes: &[u8]) -> Result<DynamicMessage> {
    DynamicMessage::decode(desc.clone(), bytes).context("not a message of the topic's schema")
}

/// A decoded message as JSON, fields in schema order (the `se3 echo --json` form).
pub fn to_json(m: &DynamicMessage) -> serde_json::Value {
    let mut out = serde_json::Map::new();
    for f in m.descriptor().fields() {
        out.insert(f.name().to_string(), value_json(&m.get_field(&f)));
    }
    serde_json::Value::Object(out)
}

fn value_json(v: &Value) -> serde_json::Value {
    match v {
        Value::Bool(b) => (*b).into(),
        Value::I32(x) => (*x).into(),
        Value::I64(x) => (*x).into(),
        Value::U32(x) => (*x).into(),
        Value::U64(x) => (*x).into(),
        Value::F32(x) => {
            serde_json::Number::from_f64(f64::from(*x)).map_or(serde_json::Value::Null, Into::into)
        }
        Value::F64(x) => {
            serde_json::Number::from_f64(*x).map_or(serde_json::Value::Null, Into::into)
        }
        Value::String(s) => s.clone().into(),
        Value::Bytes(b) => b.iter().map(|x| serde_json::Value::from(*x)).collect(),
        Value::EnumNumber(n) => (*n).into(),
        Value::Message(m) => to_json(m),
        Value::List(l) => l.iter().map(value_json).collect(),
        Value::Map(m) => m
            .iter()
            .map(|(k, v)| (format!("{k:?}"), value_json(v)))
            .collect::<serde_json::Map<_, _>>()
            .into(),
    }
}

/// The message's header (`seq`, `tick`, `sample_time_ns`, `publish_time_ns`).
pub fn header_of(m: &DynamicMessage) -> Option<se3_core::msg::Header> {
    let h = m.get_field_by_name("header")?;
    let h = h.as_message()?;
    let u = |name: &str| h.get_field_by_name(name).and_then(|v| v.as_u64());
    Some(se3_core::msg::Header {
        seq: u("seq")?,
        tick: u("tick")?,
        sample_time_ns: u("sample_time_ns")?,
        publish_time_ns: u("publish_time_ns")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_500_hz_stream_is_forwarded_at_the_configured_rate() {
        let mut d = Decimator::new(50.0);
        let n = (0..5000u64).filter(|k| d.admit(0, k * 2_000_000)).count();
        assert_eq!(n, 500, "10 s at 50 Hz");
    }

    #[test]
    fn each_publisher_has_its_own_slots() {
        let mut d = Decimator::new(1.0);
        assert!(d.admit(1, 0));
        assert!(d.admit(2, 0), "another process's status at the same time");
        assert!(!d.admit(1, 500_000_000));
        assert!(d.admit(1, 1_000_000_000));
        assert!(d.admit(1, 10_000_000_000));
        // A clock that starts again (a new run) is forwarded at once.
        assert!(d.admit(1, 0));
    }

    proptest! {
        /// Never more than rate x span + 1 messages of one publisher pass.
        #[test]
        fn the_rate_is_an_upper_bound(
            rate in 1.0f64..200.0,
            gaps in proptest::collection::vec(1u64..20_000_000, 1..500),
        ) {
            let mut d = Decimator::new(rate);
            let mut t = 0u64;
            let mut n = 0u64;
            for g in &gaps {
                t += g;
                n += u64::from(d.admit(0, t));
            }
            let span = (t - gaps[0]) as f64 * 1e-9;
            prop_assert!(n as f64 <= rate * span + 1.0 + 1e-9, "{n} in {span} s at {rate} Hz");
        }
    }

    #[test]
    fn an_encoded_estimate_decodes_to_the_fields_se3_echo_prints() {
        use foxglove::Encode;
        let mut m = se3_core::msg::StateEstimate::default();
        m.header.tick = 42;
        m.header.publish_time_ns = 7;
        m.position_m.z = -1.5;
        let mirror = se3_tools::record::schema::StateEstimate::from(&m);
        let mut bytes = Vec::new();
        mirror.encode(&mut bytes).expect("encodes");
        let d = decode(&descriptor(Topic::Estimate).expect("schema"), &bytes).expect("decodes");
        assert_eq!(to_json(&d), serde_json::to_value(&mirror).expect("json"));
        assert_eq!(
            header_of(&d).map(|h| (h.tick, h.publish_time_ns)),
            Some((42, 7))
        );
    }
}
