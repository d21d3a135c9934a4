//! A node's health on `/diagnostics`, as ROS's diagnostic tools read it: one
//! `DiagnosticStatus` named after the node, sent once a second, and at once when its
//! level or message changes or an input is refused (an event). The per-state records
//! a plant pairs with its states go on a topic of their own (`<ns>/control_status`),
//! so the control protocol does not depend on `/diagnostics`.

use crate::dds::{self, RosNode, Writer};
use crate::msgs::{DiagnosticArray, DiagnosticStatus, Header, KeyValue, Stamp};
use std::time::{Duration, Instant};

/// The topic ROS's diagnostic aggregator and `rqt_runtime_monitor` read.
pub const TOPIC: &str = "/diagnostics";

/// How often the status is sent when nothing changes.
pub const PERIOD: Duration = Duration::from_secs(1);

pub struct Health {
    writer: Writer<DiagnosticArray>,
    name: String,
    level: u8,
    message: String,
    values: Vec<(String, String)>,
    sent: Option<Instant>,
}

impl Health {
    /// The health of `node`, named `name` (its fully qualified name).
    pub fn new(node: &mut RosNode, name: &str) -> anyhow::Result<Health> {
        Ok(Health {
            writer: node.writer(TOPIC, dds::diagnostics_qos())?,
            name: name.to_string(),
            level: DiagnosticStatus::OK,
            message: "starting".into(),
            values: Vec::new(),
            sent: None,
        })
    }

    /// The node's state now; sent at once if its level or message changed.
    pub fn set(&mut self, level: u8, message: &str, values: Vec<(String, String)>) {
        let changed = level != self.level || message != self.message;
        self.level = level;
        if changed {
            self.message = message.to_string();
        }
        self.values = values;
        if changed {
            self.send();
        }
    }

    /// One event (a refused input): sent at once, the state unchanged.
    pub fn event(&mut self, level: u8, message: String, values: &[(&str, String)]) {
        let event = status(&self.name, level, message, values);
        let _ = self.writer.write(array(Stamp::now(), event));
    }

    /// Sends the state if a period has passed since the last.
    pub fn tick(&mut self) {
        if self.sent.is_none_or(|t| t.elapsed() >= PERIOD) {
            self.send();
        }
    }

    fn send(&mut self) {
        let values: Vec<(&str, String)> = self
            .values
            .iter()
            .map(|(k, v)| (k.as_str(), v.clone()))
            .collect();
        let now = status(&self.name, self.level, self.message.clone(), &values);
        // A lost status is sent again within a period.
        let _ = self.writer.write(array(Stamp::now(), now));
        self.sent = Some(Instant::now());
    }
}

/// One status of node (or record) `name`.
pub fn status(
    name: &str,
    level: u8,
    message: String,
    values: &[(&str, String)],
) -> DiagnosticStatus {
    DiagnosticStatus {
        level,
        name: name.to_string(),
        message,
        hardware_id: String::new(),
        values: values
            .iter()
            .map(|(k, v)| KeyValue {
                key: (*k).to_string(),
                value: v.clone(),
            })
            .collect(),
    }
}

/// One status in an array stamped `stamp`.
pub fn array(stamp: Stamp, status: DiagnosticStatus) -> DiagnosticArray {
    DiagnosticArray {
        header: Header {
            stamp: stamp.time(),
            frame_id: String::new(),
        },
        status: vec![status],
    }
}
