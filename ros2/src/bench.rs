//! `cbfd ros2 bench`: the state-to-control round trip over DDS. A peer node writes a
//! state, waits for the control that carries its stamp, and writes the next
//! (closed loop, so the rate it reaches is the rate the loop sustains).

use crate::dds::{self, RosNode};
use crate::msgs::Float64MultiArray;
use crate::msgs::Stamp;

use crate::settings::Ros2Settings;
use cbfd_core::Model;
use cbfd_daemon::signals;
use hdrhistogram::Histogram;
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The node's name in the ROS graph.
pub const NODE_NAME: &str = "cbfd_bench";

pub struct BenchOptions {
    pub model: Arc<Model>,
    pub settings: Ros2Settings,
    pub domain: u16,
    /// Round trips measured, after `warmup` unmeasured ones.
    pub samples: usize,
    pub warmup: usize,
    /// How long the first reply (the controller's discovery) may take.
    pub discovery: Duration,
    /// The controller node to start for the run and stop after it (else one must
    /// be serving already).
    pub controller: Option<std::process::Command>,
}

#[derive(Debug, serde::Serialize)]
pub struct BenchReport {
    pub samples: usize,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub max_ns: u64,
    /// Closed-loop round trips per second.
    pub rate_hz: f64,
    /// States with no control within a second (best effort can lose one).
    pub lost: usize,
}

/// Measures against a controller serving `settings.namespace` in `domain`.
pub fn run(mut opts: BenchOptions) -> anyhow::Result<BenchReport> {
    signals::install();
    let mut child = match opts.controller.take() {
        Some(mut c) => Some(c.spawn()?),
        None => None,
    };
    let report = measure(&opts);
    if let Some(c) = child.as_mut() {
        cbfd_daemon::children::terminate(&mut [c], Duration::from_secs(5));
    }
    report
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "DDS round trip ({} samples): p50 {:.1} us, p99 {:.1} us, max {:.1} us; {:.0} round trips/s closed loop; {} lost",
            self.samples,
            self.p50_ns as f64 / 1e3,
            self.p99_ns as f64 / 1e3,
            self.max_ns as f64 / 1e3,
            self.rate_hz,
            self.lost
        )
    }
}

fn measure(opts: &BenchOptions) -> anyhow::Result<BenchReport> {
    let s = &opts.settings;
    let mut node = RosNode::new(opts.domain, &s.namespace, NODE_NAME)?;
    let state = node.writer::<Float64MultiArray>("state", dds::stream_qos(s))?;
    let mut control = node.subscribe::<Float64MultiArray>("control", dds::stream_qos(s))?;
    let mut poll = Poll::new()?;
    poll.registry()
        .register(&mut control, Token(0), Interest::READABLE)?;
    let mut events = Events::with_capacity(4);
    let states = opts.model.sample_initial_states(64, 1);
    let mut h = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
    let mut lost = 0;
    // Until the controller answers: discovery takes a few hundred ms.
    let first = Instant::now() + opts.discovery;
    let mut measured_since = None;
    let mut k = 0usize;
    while h.len() < opts.samples as u64 && !signals::stop_requested() {
        if k == opts.warmup {
            measured_since = Some(Instant::now());
        }
        let x = &states[k % states.len()];
        let sent = state.write_labelled(x.clone())?;
        let until = Instant::now() + Duration::from_secs(1);
        let mut answered = false;
        'wait: loop {
            while let Ok(Some((msg, _))) = control.take() {
                if msg.stamp() == Some(sent) {
                    answered = true;
                    break 'wait;
                }
            }
            let now = Instant::now();
            if now >= until {
                break;
            }
            let _ = poll.poll(&mut events, Some(until - now));
        }
        if !answered {
            if k == 0 && Instant::now() < first {
                continue;
            }
            if k == 0 {
                anyhow::bail!(
                    "no controller answered on {}/state in domain {} within {:?}",
                    s.namespace,
                    opts.domain,
                    opts.discovery
                );
            }
            lost += 1;
        } else if k >= opts.warmup {
            h.saturating_record(Stamp::now().0.saturating_sub(sent.0).max(1) as u64);
        }
        k += 1;
    }
    let elapsed = measured_since.map_or(0.0, |t| t.elapsed().as_secs_f64());
    Ok(BenchReport {
        samples: h.len() as usize,
        p50_ns: h.value_at_quantile(0.5),
        p99_ns: h.value_at_quantile(0.99),
        max_ns: h.max(),
        rate_hz: if elapsed > 0.0 {
            (k - opts.warmup) as f64 / elapsed
        } else {
            0.0
        },
        lost,
    })
}
