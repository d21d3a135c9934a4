//! `cbfd ros2 filter`: the robust CBF QP as a safety filter between a planner (or a
//! joystick) and a robot. It reads the robot's state (`odom`, a `nav_msgs/Odometry`
//! mapped by `[ros2.state]`, or `state`, a `Float64MultiArray`) and the nominal
//! command (`cmd_vel_nominal`, a Twist mapped to `u_ref` by `[ros2.nominal]`), and
//! answers each state with the QP's control for the latest nominal command that is
//! not stale: on `cmd_vel` (mapped by `[ros2.twist]`), on `control`, and a record on
//! `control_status`.
//!
//! It fails safe: with no good state for `state_timeout`, with a stale nominal
//! command, or for a state or command that is not finite or out of range, it sends
//! `[ros2.stop]` (a zero Twist unless the file says otherwise), never an old command.

use crate::controller::{full_name, refusal, refusal_code, TwistWriter, STATUS_TOPIC};
use crate::dds::{self, RosNode, Subscription, Writer};
use crate::health::{self, Health};
use crate::msgs::*;
use crate::settings::{NominalMessage, Ros2Settings, StateMessage};
use cbfd_core::limits::MAX_INPUTS;
use cbfd_core::policy::{ExpertPolicy, PolicyKind};
use cbfd_core::qp::QpStatus;
use cbfd_core::Model;
use cbfd_daemon::signals;
use cbfd_daemon::wire::check_state;
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The node's default name in the ROS graph.
pub const NODE_NAME: &str = "cbfd_filter";

/// How often the filter checks its timeouts, and sends the stop command while it
/// has no good state: the "one period" of its fail-safe.
pub const WATCHDOG: Duration = Duration::from_millis(20);

pub struct FilterOptions {
    pub model: Arc<Model>,
    /// `[ros2]`, with `--ros-args` parameters applied.
    pub settings: Ros2Settings,
    pub domain: u16,
    /// The expert that filters: `exact` (the default), `qp` or `nominal-qp`.
    pub policy: PolicyKind,
    /// States with an entry beyond this magnitude are refused.
    pub state_limit: f64,
    pub node_name: String,
    pub remaps: Vec<(String, String)>,
}

/// The topics the filter reads.
pub const ODOMETRY_TOPIC: &str = "odom";
pub const STATE_TOPIC: &str = "state";
pub const NOMINAL_TOPIC: &str = "cmd_vel_nominal";

enum States {
    Odometry(Subscription<Odometry>),
    Array(Subscription<Float64MultiArray>),
}

enum Nominals {
    Plain(Subscription<Twist>),
    Stamped(Subscription<TwistStamped>),
}

/// The latest nominal command: its Twist fields and when it arrived.
#[derive(Clone, Copy)]
struct Nominal {
    fields: [f64; 6],
    at: Instant,
}

struct Filter {
    model: Arc<Model>,
    expert: ExpertPolicy,
    s: Ros2Settings,
    state_limit: f64,
    twist: TwistWriter,
    control: Writer<Float64MultiArray>,
    status: Writer<DiagnosticArray>,
    health: Health,
    nominal: Option<Nominal>,
    /// When the last good state arrived (the start, before the first).
    state_at: Instant,
    stop_sent: Option<Instant>,
    answered: u64,
}

/// Checks that the file says how to read and write the topics; errors name the key.
fn check_settings(s: &Ros2Settings) -> anyhow::Result<()> {
    if s.twist.is_none() {
        anyhow::bail!("ros2.twist: the filter writes cmd_vel; map the control to a Twist (e.g. angular_z = \"u\")");
    }
    if s.nominal.is_none() {
        anyhow::bail!("ros2.nominal: the filter reads the nominal command as a Twist; map it to each input (e.g. u = \"angular_z\")");
    }
    if s.state_message == StateMessage::Odometry && s.state.is_none() {
        anyhow::bail!("ros2.state: the filter reads nav_msgs/msg/Odometry; map it to each state (e.g. x1 = \"position_x\", x3 = \"yaw\"), or set ros2.state_message = \"array\"");
    }
    Ok(())
}

/// Runs until SIGINT/SIGTERM.
pub fn run(opts: FilterOptions) -> anyhow::Result<()> {
    signals::install();
    let s = opts.settings;
    check_settings(&s)?;
    match opts.policy {
        PolicyKind::Exact | PolicyKind::Qp | PolicyKind::NominalQp => {}
        k => anyhow::bail!(
            "argument `policy`: the filter is an expert (exact, qp or nominal-qp), not `{k}`"
        ),
    }
    let expert = ExpertPolicy::new(opts.model.clone(), opts.policy)?;
    let name = full_name(&s.namespace, &opts.node_name);
    let mut node = RosNode::with_remaps(opts.domain, &s.namespace, &opts.node_name, opts.remaps)?;
    // Best effort takes what a publisher of either reliability sends; keep last 1:
    // only the newest state and command matter.
    let input_qos = dds::stream_qos(&Ros2Settings {
        reliability: crate::settings::Reliability::BestEffort,
        depth: 1,
        ..Ros2Settings::default()
    });
    let mut states = match s.state_message {
        StateMessage::Odometry => {
            States::Odometry(node.subscribe(ODOMETRY_TOPIC, input_qos.clone())?)
        }
        StateMessage::Array => States::Array(node.subscribe(STATE_TOPIC, input_qos.clone())?),
    };
    let mut nominals = match s.nominal_message {
        NominalMessage::Twist => Nominals::Plain(node.subscribe(NOMINAL_TOPIC, input_qos)?),
        NominalMessage::TwistStamped => {
            Nominals::Stamped(node.subscribe(NOMINAL_TOPIC, input_qos)?)
        }
    };
    let poll = Poll::new()?;
    match &mut states {
        States::Odometry(sub) => poll
            .registry()
            .register(sub, Token(0), Interest::READABLE)?,
        States::Array(sub) => poll
            .registry()
            .register(sub, Token(0), Interest::READABLE)?,
    }
    match &mut nominals {
        Nominals::Plain(sub) => poll
            .registry()
            .register(sub, Token(1), Interest::READABLE)?,
        Nominals::Stamped(sub) => poll
            .registry()
            .register(sub, Token(1), Interest::READABLE)?,
    }
    let state_topic = node.topic_name(match s.state_message {
        StateMessage::Odometry => ODOMETRY_TOPIC,
        StateMessage::Array => STATE_TOPIC,
    });
    eprintln!(
        "[ros2 filter] domain {}, node {name}, {state_topic} + {} -> {}, policy {}",
        node.domain(),
        node.topic_name(NOMINAL_TOPIC),
        node.topic_name("cmd_vel"),
        opts.policy
    );
    let mut filter = Filter {
        model: opts.model,
        expert,
        twist: TwistWriter::on(&mut node, s.stamped_twist)?,
        control: node.writer("control", dds::publish_qos(s.depth))?,
        status: node.writer(STATUS_TOPIC, dds::diagnostics_qos())?,
        health: Health::new(&mut node, &name)?,
        s,
        state_limit: opts.state_limit,
        nominal: None,
        state_at: Instant::now(),
        stop_sent: None,
        answered: 0,
    };
    filter
        .health
        .set(DiagnosticStatus::WARN, "waiting for a state", Vec::new());
    let mut poll = poll;
    let mut events = Events::with_capacity(4);
    while !signals::stop_requested() {
        if let Err(e) = poll.poll(&mut events, Some(WATCHDOG)) {
            if e.kind() != std::io::ErrorKind::Interrupted {
                return Err(e.into());
            }
        }
        // The command first: a state that arrived with it is answered with it.
        filter.take_nominals(&nominals);
        filter.take_states(&states);
        filter.watchdog();
        filter.health.tick();
    }
    eprintln!("[ros2 filter] stopped after {} states", filter.answered);
    Ok(())
}

impl Filter {
    fn take_nominals(&mut self, nominals: &Nominals) {
        loop {
            let fields = match nominals {
                Nominals::Plain(sub) => match sub.take() {
                    Ok(Some((t, _))) => Ok(t.fields()),
                    Ok(None) => return,
                    Err(e) => Err(format!("{e:?}")),
                },
                Nominals::Stamped(sub) => match sub.take() {
                    Ok(Some((t, _))) => Ok(t.twist.fields()),
                    Ok(None) => return,
                    Err(e) => Err(format!("{e:?}")),
                },
            };
            match fields {
                Ok(f) if f.iter().all(|v| v.is_finite()) => {
                    self.nominal = Some(Nominal {
                        fields: f,
                        at: Instant::now(),
                    })
                }
                // A bad command replaces the last good one: the robot stops rather
                // than keep an older order.
                Ok(f) => {
                    self.nominal = None;
                    let k = f.iter().position(|v| !v.is_finite()).unwrap_or(0);
                    let why = format!(
                        "nominal command refused: field {} is {}",
                        crate::settings::TWIST_FIELDS[k],
                        f[k]
                    );
                    self.health.event(
                        DiagnosticStatus::ERROR,
                        why,
                        &[("error", "not_finite".into())],
                    );
                }
                Err(e) => {
                    self.nominal = None;
                    let why = format!("a nominal command that does not decode: {e}");
                    self.health.event(DiagnosticStatus::ERROR, why, &[]);
                }
            }
        }
    }

    fn take_states(&mut self, states: &States) {
        let n = self.model.system.n();
        loop {
            let mut x = vec![0.0; n];
            let read = match states {
                States::Odometry(sub) => match sub.take() {
                    Ok(Some((odom, info))) => {
                        let stamp = Stamp(
                            i64::from(odom.header.stamp.sec) * 1_000_000_000
                                + i64::from(odom.header.stamp.nanosec),
                        );
                        let stamp = if stamp.0 == 0 {
                            dds::received_stamp(&info).unwrap_or(Stamp(0))
                        } else {
                            stamp
                        };
                        let fields = odom.fields();
                        self.s
                            .state
                            .as_ref()
                            .expect("checked at start")
                            .eval(&fields, &mut x);
                        Ok(stamp)
                    }
                    Ok(None) => return,
                    Err(e) => Err(format!("{e:?}")),
                },
                States::Array(sub) => match sub.take() {
                    Ok(Some((msg, info))) => {
                        x = msg.data.clone();
                        Ok(msg
                            .stamp()
                            .or_else(|| dds::received_stamp(&info))
                            .unwrap_or(Stamp(0)))
                    }
                    Ok(None) => return,
                    Err(e) => Err(format!("{e:?}")),
                },
            };
            match read {
                Ok(stamp) => self.answer(&x, stamp),
                Err(e) => {
                    let why = format!("a state that does not decode: {e}");
                    self.send_stop(Stamp::now());
                    self.health.event(DiagnosticStatus::ERROR, why, &[]);
                }
            }
        }
    }

    /// Answers one state: the QP's control for the fresh nominal command, else the
    /// stop command.
    fn answer(&mut self, x: &[f64], stamp: Stamp) {
        let (n, m) = (self.model.system.n(), self.model.system.m());
        if let Err(e) = check_state(x, n, self.state_limit) {
            let why = refusal(e, x, n, self.state_limit);
            let values = [("error", refusal_code(e).to_string())];
            return self.refuse(stamp, why, &values);
        }
        self.state_at = Instant::now();
        let fresh = self
            .nominal
            .filter(|c| c.at.elapsed().as_secs_f64() <= self.s.nominal_timeout);
        let Some(nominal) = fresh else {
            let why = format!("no nominal command for {} s: stop", self.s.nominal_timeout);
            self.send_stop(stamp);
            self.record(
                stamp,
                DiagnosticStatus::WARN,
                &why,
                &[("error", "nominal_timeout".into())],
            );
            self.health.set(DiagnosticStatus::WARN, &why, Vec::new());
            return;
        };
        let mut u_ref = [0.0; MAX_INPUTS];
        self.s.nominal.as_ref().expect("checked at start").eval(
            x,
            &nominal.fields,
            &mut u_ref[..m],
        );
        if let Some(k) = u_ref[..m].iter().position(|v| !v.is_finite()) {
            let why = format!("the nominal command maps to input {k} = {}: stop", u_ref[k]);
            let values = [("error", "nominal_not_finite".to_string())];
            return self.refuse(stamp, why, &values);
        }
        let mut u = [0.0; MAX_INPUTS];
        let t0 = Instant::now();
        let (status, _) = self.expert.solve(x, &u_ref[..m], &mut u[..m]);
        let compute_ns = t0.elapsed().as_nanos() as u64;
        let twist = self
            .s
            .twist
            .as_ref()
            .expect("checked at start")
            .eval(x, &u[..m]);
        if u[..m].iter().chain(&twist).any(|v| !v.is_finite()) {
            let why = "the QP produced a non-finite control: stop".to_string();
            let values = [("error", "policy_failed".to_string())];
            return self.refuse(stamp, why, &values);
        }
        let _ = self.twist.write(Twist::from_fields(twist), stamp);
        let _ = self
            .control
            .write(Float64MultiArray::vector(stamp.label(), u[..m].to_vec()));
        self.stop_sent = None;
        self.answered += 1;
        let h_min = self
            .model
            .barriers
            .iter()
            .map(|b| b.h(x))
            .fold(f64::INFINITY, f64::min);
        let intervention = u[..m]
            .iter()
            .zip(&u_ref[..m])
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f64>()
            .sqrt();
        let level = if status == QpStatus::Solved {
            DiagnosticStatus::OK
        } else {
            DiagnosticStatus::WARN
        };
        let values = vec![
            ("qp_status".to_string(), status.as_str().to_string()),
            ("intervention".to_string(), format!("{intervention:?}")),
            ("h_min".to_string(), format!("{h_min:?}")),
            ("compute_ns".to_string(), compute_ns.to_string()),
            ("u_ref".to_string(), format!("{:?}", &u_ref[..m])),
            ("u".to_string(), format!("{:?}", &u[..m])),
        ];
        let pairs: Vec<(&str, String)> = values
            .iter()
            .map(|(k, v)| (k.as_str(), v.clone()))
            .collect();
        self.record(stamp, level, status.as_str(), &pairs);
        let message = if status == QpStatus::Solved {
            "filtering"
        } else {
            status.as_str()
        };
        self.health.set(level, message, values);
    }

    /// Without a good state for `state_timeout`: the stop command, once a period.
    fn watchdog(&mut self) {
        let quiet = self.state_at.elapsed().as_secs_f64();
        if quiet <= self.s.state_timeout {
            return;
        }
        if self.stop_sent.is_none_or(|t| t.elapsed() >= WATCHDOG) {
            self.send_stop(Stamp::now());
        }
        let why = format!("no state for {} s: stop", self.s.state_timeout);
        self.health.set(DiagnosticStatus::WARN, &why, Vec::new());
    }

    /// A state the filter cannot answer: the stop command, an `ERROR` record and event.
    fn refuse(&mut self, stamp: Stamp, why: String, values: &[(&str, String)]) {
        self.send_stop(stamp);
        self.record(stamp, DiagnosticStatus::ERROR, &why, values);
        self.health.event(DiagnosticStatus::ERROR, why, values);
    }

    fn send_stop(&mut self, stamp: Stamp) {
        let _ = self.twist.write(Twist::from_fields(self.s.stop), stamp);
        self.stop_sent = Some(Instant::now());
    }

    fn record(&self, stamp: Stamp, level: u8, message: &str, values: &[(&str, String)]) {
        let record = health::status(NODE_NAME, level, message.to_string(), values);
        let _ = self.status.write(health::array(stamp, record));
    }
}
