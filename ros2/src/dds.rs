//! A ROS 2 node and its topics: ros2-client's context and node (so the node takes
//! part in the ROS graph), subscriptions through it, and writers straight on
//! RustDDS, which can set the source timestamp a reply carries.

use crate::msgs::{RosMessage, Stamp};
use crate::settings::{Reliability, Ros2Settings};
use ros2_client::dds::rustdds;
use ros2_client::qos::{Durability, History, WhenFull};
pub use ros2_client::Subscription;
use ros2_client::{Context, ContextOptions, Name, Node, NodeName, NodeOptions, QosProfile};
use rustdds::no_key::DataWriterCdr;
use rustdds::Timestamp;
use std::time::Duration;

/// The QoS of the state and the control: `[ros2]`'s reliability, keep last `depth`,
/// volatile.
pub fn stream_qos(s: &Ros2Settings) -> QosProfile {
    let q = QosProfile::publisher_default()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: s.depth });
    match s.reliability {
        Reliability::BestEffort => q.reliability_best_effort(),
        Reliability::Reliable => q.reliability_reliable(WhenFull::Wait(Duration::from_millis(10))),
    }
}

/// The QoS of `diagnostics`: reliable, keep last 100 (a monitor sees every error).
pub fn diagnostics_qos() -> QosProfile {
    QosProfile::publisher_default()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 100 })
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(10)))
}

/// One node in one DDS domain, its topics under one namespace.
pub struct RosNode {
    context: Context,
    node: Node,
    namespace: String,
    publisher: rustdds::Publisher,
}

impl RosNode {
    /// Joins DDS domain `domain` as node `<namespace>/<name>`.
    pub fn new(domain: u16, namespace: &str, name: &str) -> anyhow::Result<RosNode> {
        let context = Context::with_options(ContextOptions::new().domain_id(domain))
            .map_err(|e| anyhow::anyhow!("DDS domain {domain}: {e:?}"))?;
        let node_name = NodeName::new(namespace, name)
            .map_err(|e| anyhow::anyhow!("node `{namespace}/{name}`: {e:?}"))?;
        let node = context
            .new_node(node_name, NodeOptions::new())
            .map_err(|e| anyhow::anyhow!("node `{namespace}/{name}`: {e:?}"))?;
        let publisher = context
            .domain_participant()
            .create_publisher(&rustdds::QosPolicyBuilder::new().build())
            .map_err(|e| anyhow::anyhow!("DDS publisher: {e:?}"))?;
        Ok(RosNode {
            context,
            node,
            namespace: namespace.to_string(),
            publisher,
        })
    }

    pub fn domain(&self) -> u16 {
        self.context.domain_id()
    }

    fn topic<M: RosMessage>(&self, name: &str, qos: &QosProfile) -> anyhow::Result<rustdds::Topic> {
        let topic_name = Name::new(&self.namespace, name)
            .map_err(|e| anyhow::anyhow!("topic `{}/{name}`: {e:?}", self.namespace))?;
        self.node
            .create_topic(&topic_name, M::type_name(), qos)
            .map_err(|e| anyhow::anyhow!("topic `{}/{name}`: {e:?}", self.namespace))
    }

    /// A subscription to `<namespace>/<name>`.
    pub fn subscribe<M: RosMessage>(
        &mut self,
        name: &str,
        qos: QosProfile,
    ) -> anyhow::Result<Subscription<M>> {
        let topic = self.topic::<M>(name, &qos)?;
        self.node
            .create_subscription::<M>(&topic, Some(qos))
            .map_err(|e| anyhow::anyhow!("subscription to `{name}`: {e:?}"))
    }

    /// A writer to `<namespace>/<name>`.
    pub fn writer<M: RosMessage>(&self, name: &str, qos: QosProfile) -> anyhow::Result<Writer<M>> {
        let topic = self.topic::<M>(name, &qos)?;
        let inner = self
            .publisher
            .create_datawriter_no_key_cdr::<M>(&topic, Some(qos.into()))
            .map_err(|e| anyhow::anyhow!("writer of `{name}`: {e:?}"))?;
        Ok(Writer { inner })
    }
}

/// A writer that chooses each sample's source timestamp.
pub struct Writer<M: RosMessage> {
    inner: DataWriterCdr<M>,
}

impl<M: RosMessage> Writer<M> {
    /// Writes `message` stamped now; the stamp a reader sees.
    pub fn write_now(&self, message: M) -> anyhow::Result<Stamp> {
        let ts = Timestamp::now();
        self.write_at(message, ts)?;
        Ok(stamp_of(ts))
    }

    /// Writes `message` with the source timestamp `stamp` (a reply: its state's).
    pub fn write_stamped(&self, message: M, stamp: Stamp) -> anyhow::Result<()> {
        self.write_at(message, timestamp_of(stamp))
    }

    fn write_at(&self, message: M, ts: Timestamp) -> anyhow::Result<()> {
        self.inner
            .write(message, Some(ts))
            .map_err(|e| anyhow::anyhow!("DDS write: {e:?}"))
    }
}

/// What a reader's `MessageInfo::source_timestamp` gives for `ts` (ros2-client's
/// conversion of the RTPS time, 2^-32 s ticks, to ns).
pub fn stamp_of(ts: Timestamp) -> Stamp {
    Stamp(
        ros2_client::ROSTime::try_from(ts)
            .map(|t| t.to_nanos())
            .unwrap_or(0),
    )
}

/// The RTPS time a reader sees as `stamp` ([`stamp_of`] inverted): the fraction
/// rounded up, so that `floor(fraction * 10^9 / 2^32)` gives the ns back exactly.
/// (Rounding to nearest would lose a nanosecond on some stamps.)
fn timestamp_of(stamp: Stamp) -> Timestamp {
    let ns = stamp.0.max(0) as u64;
    let (sec, nanos) = (ns / 1_000_000_000, ns % 1_000_000_000);
    let fraction = (nanos << 32).div_ceil(1_000_000_000);
    Timestamp::from_ticks((sec << 32) + fraction)
}

/// The stamp of a received sample: its DDS source timestamp.
pub fn received_stamp(info: &ros2_client::MessageInfo) -> Option<Stamp> {
    info.source_timestamp().map(|t| Stamp(t.to_nanos()))
}

/// The DDS domain of `--domain`, else `ROS_DOMAIN_ID`, else 0 (what ROS 2 does).
pub fn domain_id(flag: Option<u16>) -> anyhow::Result<u16> {
    let id = match flag {
        Some(d) => d,
        None => match std::env::var("ROS_DOMAIN_ID") {
            Ok(v) if !v.trim().is_empty() => v.trim().parse().map_err(|_| {
                anyhow::anyhow!("ROS_DOMAIN_ID `{v}` is not a domain id (0 to 232)")
            })?,
            _ => 0,
        },
    };
    if id > 232 {
        anyhow::bail!("DDS domain {id}: at most 232 (its UDP ports must fit)");
    }
    Ok(id)
}

/// Ticks of a poll that also watches the stop flag.
pub const POLL: Duration = Duration::from_millis(50);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stamp_survives_the_rtps_clock() {
        let mut ns: i64 = 1_797_513_785_425_797_035;
        for _ in 0..200_000 {
            assert_eq!(stamp_of(timestamp_of(Stamp(ns))), Stamp(ns), "{ns}");
            ns += 7_919;
        }
        for nanos in [0, 1, 999_999_999] {
            let s = Stamp(1_700_000_000_000_000_000 + nanos);
            assert_eq!(stamp_of(timestamp_of(s)), s);
        }
    }
}
