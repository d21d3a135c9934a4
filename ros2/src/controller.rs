//! `cbfd ros2 controller`: a ROS 2 node that answers each state on `<ns>/state` with
//! the control of the same policy code the iceoryx2 controller runs, on
//! `<ns>/control` (and `<ns>/cmd_vel` with `[ros2.twist]`), and one diagnostic on
//! `<ns>/diagnostics`. A bad state gets an error diagnostic and no control.

use crate::dds::{self, RosNode, Writer};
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
    let mut node = RosNode::new(opts.domain, &s.namespace, NODE_NAME)?;
    let mut states = node.subscribe::<Float64MultiArray>("state", dds::stream_qos(s))?;
    let ports = Ports {
        control: node.writer("control", dds::stream_qos(s))?,
        twist: match (&s.twist, s.stamped_twist) {
            (None, _) => None,
            (Some(_), false) => Some(TwistWriter::Plain(
                node.writer("cmd_vel", dds::stream_qos(s))?,
            )),
            (Some(_), true) => Some(TwistWriter::Stamped(
                node.writer("cmd_vel", dds::stream_qos(s))?,
            )),
        },
        diagnostics: node.writer("diagnostics", dds::diagnostics_qos())?,
    };
    let mut poll = Poll::new()?;
    poll.registry()
        .register(&mut states, Token(0), Interest::READABLE)?;
    let mut events = Events::with_capacity(4);
    eprintln!(
        "[ros2 controller] domain {}, {}/state -> {}/control, policy {}",
        node.domain(),
        s.namespace,
        s.namespace,
        opts.policy
    );
    let mut answered = 0u64;
    while !signals::stop_requested() {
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
                    let stamp = dds::received_stamp(&info).unwrap_or(Stamp(0));
                    // A write that fails loses this reply only: the node keeps serving.
                    match answer(&msg.data, stamp, &mut *policy, &opts, &ports) {
                        Ok(()) => answered += 1,
                        Err(e) => eprintln!("[ros2 controller] {e:#}"),
                    }
                }
                Ok(None) => break,
                // A sample that does not decode: not this type, or truncated.
                Err(e) => {
                    let why = format!("a state that does not decode: {e:?}");
                    let d = diagnostic(Stamp(0), DiagnosticStatus::ERROR, why, &[]);
                    let _ = ports.diagnostics.write_now(d);
                }
            }
        }
    }
    eprintln!("[ros2 controller] stopped after {answered} states");
    Ok(())
}

struct Ports {
    control: Writer<Float64MultiArray>,
    twist: Option<TwistWriter>,
    diagnostics: Writer<DiagnosticArray>,
}

/// `cmd_vel`, as `[ros2] stamped_twist` says.
enum TwistWriter {
    Plain(Writer<Twist>),
    Stamped(Writer<TwistStamped>),
}

impl TwistWriter {
    fn write(&self, twist: Twist, stamp: Stamp) -> anyhow::Result<()> {
        match self {
            TwistWriter::Plain(w) => w.write_stamped(twist, stamp),
            TwistWriter::Stamped(w) => {
                let header = Header {
                    stamp: stamp.time(),
                    frame_id: String::new(),
                };
                w.write_stamped(TwistStamped { header, twist }, stamp)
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
    ports: &Ports,
) -> anyhow::Result<()> {
    let model = &opts.model;
    let (n, m) = (model.system.n(), model.system.m());
    if let Err(e) = check_state(x, n, opts.state_limit) {
        let why = refusal(e, x, n, opts.state_limit);
        let d = diagnostic(
            stamp,
            DiagnosticStatus::ERROR,
            why,
            &[("error", refusal_code(e).into())],
        );
        return ports.diagnostics.write_stamped(d, stamp);
    }
    let mut u = vec![0.0; m];
    let t0 = Instant::now();
    let control = policy.control(x, &mut u);
    let compute_ns = t0.elapsed().as_nanos() as u64;
    if u.iter().any(|v| !v.is_finite()) {
        let d = diagnostic(
            stamp,
            DiagnosticStatus::ERROR,
            "the policy produced a non-finite control".into(),
            &[("error", "policy_failed".into())],
        );
        return ports.diagnostics.write_stamped(d, stamp);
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
        .write_stamped(Float64MultiArray::vector(stamp.label(), u), stamp)?;
    let level = match control.status {
        cbfd_core::qp::QpStatus::Solved => DiagnosticStatus::OK,
        _ => DiagnosticStatus::WARN,
    };
    let d = diagnostic(
        stamp,
        level,
        control.status.as_str().into(),
        &control_values(&control, h_min, compute_ns),
    );
    ports.diagnostics.write_stamped(d, stamp)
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

fn diagnostic(
    stamp: Stamp,
    level: u8,
    message: String,
    values: &[(&str, String)],
) -> DiagnosticArray {
    DiagnosticArray {
        header: Header {
            stamp: stamp.time(),
            frame_id: String::new(),
        },
        status: vec![DiagnosticStatus {
            level,
            name: NODE_NAME.into(),
            message,
            hardware_id: String::new(),
            values: values
                .iter()
                .map(|(k, v)| KeyValue {
                    key: (*k).into(),
                    value: v.clone(),
                })
                .collect(),
        }],
    }
}

/// Why a state was refused, in words.
fn refusal(e: ReplyError, x: &[f64], n: usize, limit: f64) -> String {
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
fn refusal_code(e: ReplyError) -> &'static str {
    match e {
        ReplyError::BadDimension => "bad_dimension",
        ReplyError::NotFinite => "not_finite",
        ReplyError::OutOfRange => "out_of_range",
        _ => "refused",
    }
}
