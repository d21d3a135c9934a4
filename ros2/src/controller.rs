//! `cbfd ros2 controller`: a ROS 2 node that answers each state on `<ns>/state` with
//! the control of the same policy code the iceoryx2 controller runs, on
//! `<ns>/control` (and `<ns>/cmd_vel` with `[ros2.twist]`), and one record on
//! `<ns>/control_status`. A bad state gets an error record and no control. Its
//! health goes to `/diagnostics` ([`crate::health`]).

use crate::dds::{self, RosNode, Writer};
use crate::health::{self, Health};
use crate::msgs::*;
use crate::settings::Ros2Settings;
use cbfd_core::policy::{Control, Policy, PolicyKind};
use cbfd_core::Model;
use cbfd_daemon::signals;
use cbfd_daemon::wire::{check_state, ReplyError};
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

pub struct ControllerOptions {
    pub model: Arc<Model>,
    /// `[ros2]`, its namespace already the one to use.
    pub settings: Ros2Settings,
    pub domain: u16,
    pub policy: PolicyKind,
    pub weights: Option<PathBuf>,
    pub certificate: Option<PathBuf>,
    /// DAgger's beta, for `mix`.
    pub beta: f64,
    pub label_margin: f64,
    /// States with an entry beyond this magnitude are refused.
    pub state_limit: f64,
    /// The node's name (`__node`) and its topics' remapping rules (`--ros-args`).
    pub node_name: String,
    pub remaps: Vec<(String, String)>,
}

/// A controller node to start as a child process (`cbfd ros2 bench`): its command
/// line is rendered here only, and the CLI's tests parse it back.
#[derive(Clone, Debug, PartialEq)]
pub struct ControllerChild {
    pub config: PathBuf,
    pub domain: u16,
    pub namespace: String,
    pub policy: PolicyKind,
    pub weights: Option<PathBuf>,
}

impl ControllerChild {
    /// The arguments after the executable's name.
    pub fn args(&self) -> Vec<std::ffi::OsString> {
        let mut a: Vec<std::ffi::OsString> = vec!["ros2".into(), "controller".into()];
        a.extend(["--config".into(), self.config.clone().into_os_string()]);
        a.extend(["--domain".into(), self.domain.to_string().into()]);
        a.extend(["--namespace".into(), self.namespace.clone().into()]);
        a.extend(["--policy".into(), self.policy.to_string().into()]);
        if let Some(w) = &self.weights {
            a.extend(["--weights".into(), w.clone().into_os_string()]);
        }
        a
    }
}

/// The node's name in the ROS graph.
pub const NODE_NAME: &str = "cbfd_controller";

/// Runs until SIGINT/SIGTERM.
pub fn run(opts: ControllerOptions) -> anyhow::Result<()> {
    signals::install();
    let mut policy = cbfd_daemon::policies::build(
        opts.policy,
        opts.model.clone(),
        opts.weights.as_deref(),
        opts.certificate.as_deref(),
        opts.beta,
        opts.label_margin,
    )?;
    let s = &opts.settings;
    let mut node = RosNode::with_remaps(
        opts.domain,
        &s.namespace,
        &opts.node_name,
        opts.remaps.clone(),
    )?;
    let mut states = node.subscribe::<Float64MultiArray>("state", dds::stream_qos(s))?;
    let mut ports = Ports {
        control: node.writer("control", dds::publish_qos(s.depth))?,
        twist: TwistWriter::new(&mut node, s)?,
        status: node.writer(STATUS_TOPIC, dds::diagnostics_qos())?,
        health: Health::new(&mut node, &full_name(&s.namespace, &opts.node_name))?,
    };
    let mut poll = Poll::new()?;
    poll.registry()
        .register(&mut states, Token(0), Interest::READABLE)?;
    let mut events = Events::with_capacity(4);
    eprintln!(
        "[ros2 controller] domain {}, node {}, {} -> {}, policy {}",
        node.domain(),
        full_name(&s.namespace, &opts.node_name),
        node.topic_name("state"),
        node.topic_name("control"),
        opts.policy
    );
    let mut answered = 0u64;
    ports
        .health
        .set(DiagnosticStatus::OK, "waiting for states", Vec::new());
    while !signals::stop_requested() {
        ports.health.tick();
        // An interrupted poll (the stop signal) is not an error.
        if let Err(e) = poll.poll(&mut events, Some(dds::POLL)) {
            if e.kind() != std::io::ErrorKind::Interrupted {
                return Err(e.into());
            }
        }
        // Edge-triggered: take all that arrived.
        loop {
            match states.take() {
                Ok(Some((msg, info))) => {
                    // The stamp a plant wrote in the state's label, else the sample's
                    // source timestamp (a bare state from any ROS 2 node).
                    let stamp = msg
                        .stamp()
                        .or_else(|| dds::received_stamp(&info))
                        .unwrap_or(Stamp(0));
                    // A write that fails loses this reply only: the node keeps serving.
                    match answer(&msg.data, stamp, &mut *policy, &opts, &mut ports) {
                        Ok(()) => answered += 1,
                        Err(e) => eprintln!("[ros2 controller] {e:#}"),
                    }
                }
                Ok(None) => break,
                // A sample that does not decode: not this type, or truncated.
                Err(e) => {
                    let why = format!("a state that does not decode: {e:?}");
                    let d = record(Stamp(0), DiagnosticStatus::ERROR, why.clone(), &[]);
                    let _ = ports.status.write(d);
                    ports.health.event(DiagnosticStatus::ERROR, why, &[]);
                }
            }
        }
    }
    eprintln!("[ros2 controller] stopped after {answered} states");
    Ok(())
}

/// The topic of the per-state records (relative: under the namespace).
pub const STATUS_TOPIC: &str = "control_status";

/// `<namespace>/<name>`, the node's fully qualified name.
pub fn full_name(namespace: &str, name: &str) -> String {
    format!("{}/{name}", namespace.trim_end_matches('/'))
}

struct Ports {
    control: Writer<Float64MultiArray>,
    twist: Option<TwistWriter>,
    status: Writer<DiagnosticArray>,
    health: Health,
}

/// `cmd_vel` (ROS's default QoS), as `[ros2] stamped_twist` says.
pub enum TwistWriter {
    Plain(Writer<Twist>),
    Stamped(Writer<TwistStamped>),
}

impl TwistWriter {
    /// The writer `[ros2.twist]` asks for, if any.
    pub fn new(node: &mut RosNode, s: &Ros2Settings) -> anyhow::Result<Option<TwistWriter>> {
        Ok(match (&s.twist, s.stamped_twist) {
            (None, _) => None,
            (Some(_), stamped) => Some(TwistWriter::on(node, stamped)?),
        })
    }

    /// A writer of `cmd_vel`.
    pub fn on(node: &mut RosNode, stamped: bool) -> anyhow::Result<TwistWriter> {
        Ok(if stamped {
            TwistWriter::Stamped(node.writer("cmd_vel", dds::default_qos())?)
        } else {
            TwistWriter::Plain(node.writer("cmd_vel", dds::default_qos())?)
        })
    }

    /// Writes `twist`; a stamped one carries `stamp` in its header.
    pub fn write(&self, twist: Twist, stamp: Stamp) -> anyhow::Result<()> {
        match self {
            TwistWriter::Plain(w) => w.write(twist),
            TwistWriter::Stamped(w) => {
                let header = Header {
                    stamp: stamp.time(),
                    frame_id: String::new(),
                };
                w.write(TwistStamped { header, twist })
            }
        }
    }
}

/// The control of one state, or the reason there is none, each with its diagnostic.
fn answer(
    x: &[f64],
    stamp: Stamp,
    policy: &mut dyn Policy,
    opts: &ControllerOptions,
    ports: &mut Ports,
) -> anyhow::Result<()> {
    let model = &opts.model;
    let (n, m) = (model.system.n(), model.system.m());
    if let Err(e) = check_state(x, n, opts.state_limit) {
        let why = refusal(e, x, n, opts.state_limit);
        let values = [("error", refusal_code(e).into())];
        return refuse(ports, stamp, why, &values);
    }
    let mut u = vec![0.0; m];
    let t0 = Instant::now();
    let control = policy.control(x, &mut u);
    let compute_ns = t0.elapsed().as_nanos() as u64;
    if u.iter().any(|v| !v.is_finite()) {
        let why = "the policy produced a non-finite control".to_string();
        let values = [("error", "policy_failed".into())];
        return refuse(ports, stamp, why, &values);
    }
    let h_min = model
        .barriers
        .iter()
        .map(|b| b.h(x))
        .fold(f64::INFINITY, f64::min);
    if let (Some(w), Some(map)) = (&ports.twist, &opts.settings.twist) {
        w.write(Twist::from_fields(map.eval(x, &u)), stamp)?;
    }
    ports
        .control
        .write(Float64MultiArray::vector(stamp.label(), u))?;
    let level = match control.status {
        cbfd_core::qp::QpStatus::Solved => DiagnosticStatus::OK,
        _ => DiagnosticStatus::WARN,
    };
    let values = control_values(&control, h_min, compute_ns);
    ports.health.set(
        level,
        control.status.as_str(),
        values
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect(),
    );
    let d = record(stamp, level, control.status.as_str().into(), &values);
    ports.status.write(d)
}

/// A state the controller does not answer: an `ERROR` event and record, no control.
fn refuse(
    ports: &mut Ports,
    stamp: Stamp,
    why: String,
    values: &[(&str, String)],
) -> anyhow::Result<()> {
    ports
        .health
        .event(DiagnosticStatus::ERROR, why.clone(), values);
    ports
        .status
        .write(record(stamp, DiagnosticStatus::ERROR, why, values))
}

/// The diagnostic's values of an answered state.
fn control_values(c: &Control, h_min: f64, compute_ns: u64) -> [(&'static str, String); 5] {
    [
        ("h_min", format!("{h_min:?}")),
        ("qp_status", c.status.as_str().into()),
        ("compute_ns", compute_ns.to_string()),
        ("filtered", c.filtered.to_string()),
        ("intervened", c.intervened.to_string()),
    ]
}

/// The control a diagnostic reports (what the plant counts, as `simulate` does).
pub fn control_of(d: &DiagnosticStatus) -> Option<Control> {
    let status = cbfd_core::qp::QpStatus::from_name(d.value("qp_status")?)?;
    Some(Control {
        status,
        filtered: d.value("filtered")?.parse().ok()?,
        intervened: d.value("intervened")?.parse().ok()?,
    })
}

/// The per-state record of `<ns>/control_status`, stamped with the state's stamp.
fn record(stamp: Stamp, level: u8, message: String, values: &[(&str, String)]) -> DiagnosticArray {
    health::array(stamp, health::status(NODE_NAME, level, message, values))
}

/// Why a state was refused, in words.
pub fn refusal(e: ReplyError, x: &[f64], n: usize, limit: f64) -> String {
    match e {
        ReplyError::BadDimension => format!(
            "state refused: it has {} entries, the scenario has {n} states",
            x.len()
        ),
        ReplyError::NotFinite => {
            let i = x.iter().position(|v| !v.is_finite()).unwrap_or(0);
            format!("state refused: entry {i} is {}", x[i])
        }
        ReplyError::OutOfRange => {
            let i = x.iter().position(|v| v.abs() > limit).unwrap_or(0);
            format!(
                "state refused: entry {i} ({}) exceeds the state limit {limit}",
                x[i]
            )
        }
        other => format!("state refused: {other:?}"),
    }
}

/// The `error` value of a refused state's diagnostic.
pub fn refusal_code(e: ReplyError) -> &'static str {
    match e {
        ReplyError::BadDimension => "bad_dimension",
        ReplyError::NotFinite => "not_finite",
        ReplyError::OutOfRange => "out_of_range",
        _ => "refused",
    }
}
