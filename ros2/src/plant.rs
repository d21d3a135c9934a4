//! `cbfd ros2 plant`: the plant as a ROS 2 node. Each step it writes the state on
//! `<ns>/state`, waits for the control and the diagnostic that carry the state's
//! stamp, and steps the disturbed dynamics with the stepper `cbfd simulate` runs
//! ([`run_episode_while`]). Realtime: on the scenario's grid, a late reply is a miss
//! and the last control is held. Lockstep: each step waits for its reply (the state
//! is written again every `resend`), so an episode is `cbfd simulate`'s.

use crate::controller::control_of;
use crate::dds::Subscription;
use crate::dds::{self, RosNode, Writer};
use crate::health::Health;
use crate::msgs::*;
use crate::settings::Ros2Settings;
use cbfd_core::disturbance::{Disturbance, DisturbanceSpec};
use cbfd_core::policy::{Control, Policy};
use cbfd_core::shard::episode_seed;
use cbfd_core::simulate::{run_episode_while, trace_header, trace_line, Summary, Tally};
use cbfd_core::Model;
use cbfd_daemon::pacing::{Clock, Exchange, Pacing};
use cbfd_daemon::signals;
use cbfd_daemon::wire::now_ns;
use hdrhistogram::Histogram;
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use std::io::Write;
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

pub struct PlantOptions {
    pub model: Arc<Model>,
    pub settings: Ros2Settings,
    pub domain: u16,
    pub clock: Clock,
    pub episodes: usize,
    pub seed: u64,
    pub disturbance: DisturbanceSpec,
    /// Episode length in steps of the model's `dt`.
    pub horizon: usize,
    /// Realtime: the fraction of a period a reply may take.
    pub deadline_fraction: f64,
    /// Lockstep: how long a step waits before it writes the state again.
    pub resend: Duration,
    /// Lockstep: how long a step waits in all before the run fails.
    pub give_up: Duration,
    pub trace: Option<PathBuf>,
    /// The node's name (`__node`) and its topics' remapping rules (`--ros-args`).
    pub node_name: String,
    pub remaps: Vec<(String, String)>,
}

/// The node's name in the ROS graph.
pub const NODE_NAME: &str = "cbfd_plant";

/// What the plant prints with `--json`: `simulate`'s summary and the loop's numbers.
#[derive(serde::Serialize)]
pub struct PlantReport {
    pub summary: Summary,
    pub clock: String,
    pub deadline_misses: u64,
    pub round_trip_p50_ns: u64,
    pub round_trip_p99_ns: u64,
    pub wall_s: f64,
}

struct Ports {
    state: Writer<Float64MultiArray>,
    control: Subscription<Float64MultiArray>,
    diagnostics: Subscription<DiagnosticArray>,
    poll: Poll,
    events: Events,
}

/// Flies `episodes` from `X0` samples (as `cbfd simulate --seed` does) and reports.
pub fn run(opts: PlantOptions) -> anyhow::Result<PlantReport> {
    signals::install();
    if !(opts.deadline_fraction > 0.0 && opts.deadline_fraction <= 1.0) {
        anyhow::bail!("argument `--deadline`: must be in (0, 1]");
    }
    if opts.episodes == 0 {
        anyhow::bail!("argument `--episodes`: must be at least 1");
    }
    let model = &*opts.model;
    let (n, m, l) = (model.system.n(), model.system.m(), model.system.l());
    let s = &opts.settings;
    let mut node = RosNode::with_remaps(
        opts.domain,
        &s.namespace,
        &opts.node_name,
        opts.remaps.clone(),
    )?;
    let mut control = node.subscribe::<Float64MultiArray>("control", dds::stream_qos(s))?;
    let mut diagnostics =
        node.subscribe::<DiagnosticArray>(crate::controller::STATUS_TOPIC, dds::diagnostics_qos())?;
    let poll = Poll::new()?;
    poll.registry()
        .register(&mut control, Token(0), Interest::READABLE)?;
    poll.registry()
        .register(&mut diagnostics, Token(1), Interest::READABLE)?;
    let mut ports = Ports {
        state: node.writer("state", dds::publish_qos(s.depth))?,
        control,
        diagnostics,
        poll,
        events: Events::with_capacity(8),
    };
    let mut health = Health::new(
        &mut node,
        &crate::controller::full_name(&s.namespace, &opts.node_name),
    )?;
    health.set(DiagnosticStatus::OK, "waiting for a controller", Vec::new());
    let mut trace = opts
        .trace
        .as_ref()
        .map(|p| open_trace(p, n, m, l))
        .transpose()?;
    eprintln!(
        "[ros2 plant] domain {}, {:?} clock, dt = {} s, {}/state",
        node.domain(),
        opts.clock,
        model.dt,
        s.namespace
    );
    let x0s = model.sample_initial_states(opts.episodes, opts.seed);
    if let Some(x0) = x0s.first() {
        // Discovery takes a few hundred ms: a realtime grid started before the
        // controller is matched would miss its first steps.
        ports.await_controller(x0, m, opts.resend, opts.give_up)?;
    }
    let mut round_trip = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)?;
    let mut misses = 0u64;
    let mut tally = Tally::default();
    let started = Instant::now();
    for (i, x0) in x0s.iter().enumerate() {
        if signals::stop_requested() {
            break;
        }
        let d = Disturbance::new(&opts.disturbance, &model.system, episode_seed(opts.seed, i))?;
        let mut remote = DdsPolicy {
            ports: &mut ports,
            opts: &opts,
            m,
            pacing: Pacing::new(
                opts.clock,
                Duration::from_secs_f64(model.dt),
                opts.deadline_fraction,
                opts.resend,
                opts.give_up,
            ),
            last_u: vec![0.0; m],
            misses: 0,
            round_trip: &mut round_trip,
            failed: None,
        };
        let mut io_error = None;
        let message = format!("episode {} of {}", i + 1, x0s.len());
        health.set(DiagnosticStatus::OK, &message, Vec::new());
        let summary = run_episode_while(model, opts.horizon, &mut remote, d, x0, |r| {
            health.tick();
            if let Some(t) = trace.as_mut() {
                if let Err(e) = writeln!(t, "{}", trace_line(i as u64 + 1, r, n, m, l)) {
                    io_error = Some(e);
                    return ControlFlow::Break(());
                }
            }
            if signals::stop_requested() {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        });
        misses += remote.misses;
        if let Some(e) = remote.failed.take() {
            health.set(
                DiagnosticStatus::ERROR,
                &format!("episode {}: {e}", i + 1),
                Vec::new(),
            );
            anyhow::bail!("episode {}: {e}", i + 1);
        }
        if let Some(e) = io_error {
            return Err(e.into());
        }
        tally.add(&summary);
    }
    if let Some(t) = trace.as_mut() {
        t.flush()?;
    }
    health.set(
        DiagnosticStatus::OK,
        &format!("{} episodes flown", tally.episodes),
        Vec::new(),
    );
    let summary = Summary::from_tally(
        "ros2",
        &opts.disturbance.to_string(),
        opts.seed,
        model.dt,
        &tally,
    );
    let q = |p| {
        if round_trip.is_empty() {
            0
        } else {
            round_trip.value_at_quantile(p)
        }
    };
    eprintln!(
        "[ros2 plant] {} episodes, {} deadline misses, round trip p50 {} us, p99 {} us",
        tally.episodes,
        misses,
        q(0.5) / 1000,
        q(0.99) / 1000
    );
    Ok(PlantReport {
        summary,
        clock: opts.clock.as_str().to_string(),
        deadline_misses: misses,
        round_trip_p50_ns: q(0.5),
        round_trip_p99_ns: q(0.99),
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// The trace file with `simulate --trace`'s header.
fn open_trace(
    path: &std::path::Path,
    n: usize,
    m: usize,
    l: usize,
) -> std::io::Result<std::io::BufWriter<std::fs::File>> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(f, "{}", trace_header(n, m, l))?;
    Ok(f)
}

/// The controller node as a [`Policy`].
struct DdsPolicy<'a> {
    ports: &'a mut Ports,
    opts: &'a PlantOptions,
    m: usize,
    pacing: Pacing,
    last_u: Vec<f64>,
    misses: u64,
    round_trip: &'a mut Histogram<u64>,
    /// Lockstep: no reply within `give_up`; the episode stops.
    failed: Option<String>,
}

/// A reply's parts as they arrive.
#[derive(Default)]
struct Reply {
    u: Option<Vec<f64>>,
    control: Option<Control>,
    /// The controller refused the state (its diagnostic says why).
    refused: Option<String>,
}

impl Policy for DdsPolicy<'_> {
    fn control(&mut self, x: &[f64], u: &mut [f64]) -> Control {
        let m = self.m;
        u[..m].copy_from_slice(&self.last_u);
        if self.failed.is_some() {
            return Control::default();
        }
        let lockstep = self.opts.clock == Clock::Lockstep;
        let due = self.pacing.next_step();
        let mut exchange = DdsExchange {
            ports: self.ports,
            x,
            m,
            stamps: Vec::new(),
            reply: Reply::default(),
        };
        let reply = self
            .pacing
            .exchange(&due, &mut exchange)
            .unwrap_or_default();
        let stamps = exchange.stamps;
        match reply {
            Reply {
                u: Some(v),
                control,
                refused: None,
            } => {
                u[..m].copy_from_slice(&v);
                self.last_u = v;
                if let Some(&s) = stamps.last() {
                    let rt = Stamp::now().0.saturating_sub(s.0).max(1) as u64;
                    self.round_trip.saturating_record(rt);
                }
                control.unwrap_or_default()
            }
            Reply { refused, .. } => {
                self.misses += 1;
                if lockstep {
                    self.failed =
                        Some(refused.unwrap_or_else(|| {
                            format!("no control within {:?}", self.opts.give_up)
                        }));
                }
                Control::default()
            }
        }
    }
}

/// One step's state and its reply over DDS: every stamp the state went out with
/// (a reply to any of them is its reply), and the reply's parts as they arrive.
struct DdsExchange<'b> {
    ports: &'b mut Ports,
    x: &'b [f64],
    m: usize,
    stamps: Vec<Stamp>,
    reply: Reply,
}

impl Exchange for DdsExchange<'_> {
    type Reply = Reply;

    fn send(&mut self) -> bool {
        match self.ports.state.write_labelled(self.x.to_vec()) {
            Ok(s) => self.stamps.push(s),
            // A lost write is a lost sample: the step waits, and sends again.
            Err(e) => eprintln!("[ros2 plant] {e:#}"),
        }
        true
    }

    fn wait(&mut self, until_ns: u64) -> Option<Reply> {
        let until = Instant::now() + Duration::from_nanos(until_ns.saturating_sub(now_ns()));
        self.ports
            .wait(&self.stamps, self.m, until, &mut self.reply)
            .then(|| std::mem::take(&mut self.reply))
    }
}

impl Ports {
    /// Writes `x` until the controller answers it (the answer is not applied).
    fn await_controller(
        &mut self,
        x: &[f64],
        m: usize,
        resend: Duration,
        give_up: Duration,
    ) -> anyhow::Result<()> {
        let end = Instant::now() + give_up;
        let mut stamps = Vec::new();
        let mut reply = Reply::default();
        while Instant::now() < end && !signals::stop_requested() {
            stamps.push(self.state.write_labelled(x.to_vec())?);
            if self.wait(&stamps, m, end.min(Instant::now() + resend), &mut reply) {
                return Ok(());
            }
        }
        anyhow::bail!("no controller answered on `state` within {give_up:?}")
    }

    /// Reads replies to `stamps` until the control and its diagnostic are in, a
    /// refusal is, or `until`; true when the reply is complete.
    fn wait(&mut self, stamps: &[Stamp], m: usize, until: Instant, reply: &mut Reply) -> bool {
        loop {
            while let Ok(Some((msg, _))) = self.control.take() {
                let ours = msg.stamp().is_some_and(|s| stamps.contains(&s));
                // Applied only when well-formed: m finite entries.
                if ours && msg.data.len() == m && msg.data.iter().all(|v| v.is_finite()) {
                    reply.u = Some(msg.data);
                }
            }
            while let Ok(Some((msg, _))) = self.diagnostics.take() {
                let Some(status) = msg.status.first() else {
                    continue;
                };
                if !stamps.iter().any(|s| s.time() == msg.header.stamp) {
                    continue;
                }
                if status.level == DiagnosticStatus::ERROR {
                    reply.refused = Some(status.message.clone());
                } else {
                    reply.control = control_of(status);
                }
            }
            if reply.refused.is_some() || (reply.u.is_some() && reply.control.is_some()) {
                return true;
            }
            let now = Instant::now();
            if now >= until {
                return false;
            }
            let _ = self.poll.poll(&mut self.events, Some(until - now));
        }
    }
}
