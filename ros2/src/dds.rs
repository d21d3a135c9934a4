//! A ROS 2 node and its topics: ros2-client's context and node, every publisher and
//! subscription made through the node (so a ROS graph query lists them under its
//! name), topic names resolved and remapped as ROS 2 does ([`crate::args`]).

use crate::args;
use crate::msgs::{RosMessage, Stamp};
use crate::settings::{Reliability, Ros2Settings};
use ros2_client::dds::rustdds::Topic;
use ros2_client::qos::{Durability, History, WhenFull};
pub use ros2_client::Subscription;
use ros2_client::{
    Context, ContextOptions, Name, Node, NodeName, NodeOptions, Publisher, QosProfile,
};
use std::time::Duration;

/// The QoS cbfd subscribes to the state and the control with: `[ros2]`'s
/// reliability, keep last `depth`, volatile. Best effort (the default) also matches a
/// reliable publisher.
pub fn stream_qos(s: &Ros2Settings) -> QosProfile {
    let q = QosProfile::publisher_default()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: s.depth });
    match s.reliability {
        Reliability::BestEffort => q.reliability_best_effort(),
        Reliability::Reliable => q.reliability_reliable(WhenFull::Wait(Duration::from_millis(10))),
    }
}

/// The QoS cbfd publishes with: reliable, keep last `depth`, volatile. A reliable
/// publisher matches a subscriber of either reliability, so `ros2 topic echo` and
/// a node with ROS's default QoS get every topic; keep last never blocks the writer.
pub fn publish_qos(depth: usize) -> QosProfile {
    QosProfile::publisher_default()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth })
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(10)))
}

/// The QoS of the status records and `/diagnostics`: reliable, keep last 100 (a
/// monitor sees every error).
pub fn diagnostics_qos() -> QosProfile {
    publish_qos(100)
}

/// ROS's default QoS (`rmw_qos_profile_default`): reliable, keep last 10, volatile.
/// `cmd_vel` uses it, as teleop and nav2 do.
pub fn default_qos() -> QosProfile {
    publish_qos(10)
}

/// One node in one DDS domain, its relative topics under its namespace.
pub struct RosNode {
    context: Context,
    node: Node,
    namespace: String,
    name: String,
    remaps: Vec<(String, String)>,
}

impl RosNode {
    /// Joins DDS domain `domain` as node `<namespace>/<name>`.
    pub fn new(domain: u16, namespace: &str, name: &str) -> anyhow::Result<RosNode> {
        RosNode::with_remaps(domain, namespace, name, Vec::new())
    }

    /// [`RosNode::new`] with `--ros-args` remapping rules for its topics.
    pub fn with_remaps(
        domain: u16,
        namespace: &str,
        name: &str,
        remaps: Vec<(String, String)>,
    ) -> anyhow::Result<RosNode> {
        let context = Context::with_options(ContextOptions::new().domain_id(domain))
            .map_err(|e| anyhow::anyhow!("DDS domain {domain}: {e:?}"))?;
        let node_name = NodeName::new(namespace, name)
            .map_err(|e| anyhow::anyhow!("node `{namespace}/{name}`: {e:?}"))?;
        // No parameter services: their replies need a spinner thread, and cbfd's
        // parameters are set at start (`-p`).
        let options = NodeOptions::new().start_parameter_services(false);
        let node = context
            .new_node(node_name, options)
            .map_err(|e| anyhow::anyhow!("node `{namespace}/{name}`: {e:?}"))?;
        Ok(RosNode {
            context,
            node,
            namespace: namespace.to_string(),
            name: name.to_string(),
            remaps,
        })
    }

    pub fn domain(&self) -> u16 {
        self.context.domain_id()
    }

    /// The full name topic `name` has for this node, after remapping.
    pub fn topic_name(&self, name: &str) -> String {
        args::remapped(&self.remaps, &self.namespace, &self.name, name)
    }

    fn topic<M: RosMessage>(&self, name: &str, qos: &QosProfile) -> anyhow::Result<Topic> {
        let full = self.topic_name(name);
        let topic_name =
            Name::parse(&full).map_err(|e| anyhow::anyhow!("topic `{full}`: {e:?}"))?;
        self.node
            .create_topic(&topic_name, M::type_name(), qos)
            .map_err(|e| anyhow::anyhow!("topic `{full}`: {e:?}"))
    }

    /// A subscription to topic `name` (relative: under the namespace).
    pub fn subscribe<M: RosMessage>(
        &mut self,
        name: &str,
        qos: QosProfile,
    ) -> anyhow::Result<Subscription<M>> {
        let topic = self.topic::<M>(name, &qos)?;
        self.node
            .create_subscription::<M>(&topic, Some(qos))
            .map_err(|e| anyhow::anyhow!("subscription to `{}`: {e:?}", self.topic_name(name)))
    }

    /// A publisher on topic `name` (relative: under the namespace).
    pub fn writer<M: RosMessage>(
        &mut self,
        name: &str,
        qos: QosProfile,
    ) -> anyhow::Result<Writer<M>> {
        let topic = self.topic::<M>(name, &qos)?;
        let inner = self
            .node
            .create_publisher::<M>(&topic, Some(qos))
            .map_err(|e| anyhow::anyhow!("publisher of `{}`: {e:?}", self.topic_name(name)))?;
        Ok(Writer { inner })
    }
}

impl Writer<crate::msgs::Float64MultiArray> {
    /// Writes the vector `data` labelled with the stamp now ([`Stamp::label`]), which
    /// a controller's reply carries back; returns that stamp.
    pub fn write_labelled(&self, data: Vec<f64>) -> anyhow::Result<Stamp> {
        let stamp = Stamp::now();
        self.write(crate::msgs::Float64MultiArray::vector(stamp.label(), data))?;
        Ok(stamp)
    }
}

/// A publisher; its samples carry the time they are written as their source
/// timestamp, and cbfd's stamps travel in the messages (a header, or a label).
pub struct Writer<M: RosMessage> {
    inner: Publisher<M>,
}

impl<M: RosMessage> Writer<M> {
    pub fn write(&self, message: M) -> anyhow::Result<()> {
        self.inner
            .publish(message)
            .map_err(|e| anyhow::anyhow!("DDS write: {e:?}"))
    }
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
