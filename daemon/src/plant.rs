//! `cbfd plant`: owns the simulated vehicle. Each tick it publishes the state, waits
//! for the control with the same sequence number until the deadline, else applies
//! the fallback and counts a miss, then steps the disturbed dynamics with the same
//! [`Stepper`] as `cbfd simulate`. Telemetry goes out on a service that no
//! subscriber can stall.

use crate::rt;
use crate::services::{self, topic, Instance, Pub, Sub};
use crate::signals;
use crate::wire::*;
use cbfd_core::disturbance::{Disturbance, DisturbanceSpec};
use cbfd_core::limits::*;
use cbfd_core::policy::Control;
use cbfd_core::qp::QpStatus;
use cbfd_core::simulate::{
    episode_seed, trace_header, trace_line, ControlCounts, EpisodeEnd, EpisodeSummary, StepRecord,
    Stepper, Summary,
};
use cbfd_core::Scenario;
use hdrhistogram::Histogram;
use iceoryx2::port::update_connections::UpdateConnections;
use std::io::Write;
use std::sync::Arc;
use std::time::Duration;

/// The plant's own client id in `StateMsg::client`.
pub const PLANT_CLIENT: u64 = 1;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Clock {
    /// Absolute-time grid at `dt`.
    Realtime,
    /// The next step as soon as the control arrives: as fast as possible, deterministic.
    Lockstep,
}

#[derive(Clone, Debug)]
pub enum Fallback {
    /// Hold the last control that arrived.
    Hold,
    /// Apply this control.
    Constant(Vec<f64>),
}

pub struct PlantOptions {
    pub instance: Instance,
    pub scenario: Arc<Scenario>,
    pub clock: Clock,
    /// Step length override (s); the scenario's `dt` otherwise.
    pub rate_hz: Option<f64>,
    pub spin: bool,
    /// Fraction of a realtime period the plant waits for the control.
    pub deadline_fraction: f64,
    /// How long a lockstep step waits for the control before the fallback.
    pub lockstep_timeout: Duration,
    pub fallback: Fallback,
    /// Run this many episodes from X0 samples and exit (else serve commands).
    pub episodes: Option<usize>,
    pub seed: u64,
    pub disturbance: DisturbanceSpec,
    pub trace: Option<std::path::PathBuf>,
    pub realtime: rt::RtOptions,
}

struct Ports {
    state: Pub<StateMsg>,
    state_event: iceoryx2::port::notifier::Notifier<services::Svc>,
    control: Sub<ControlMsg>,
    control_event: iceoryx2::port::listener::Listener<services::Svc>,
    telemetry: Pub<TelemetryMsg>,
    episodes: Pub<EpisodeMsg>,
    commands: Sub<PlantCommand>,
}

/// What the plant measured over its life.
pub struct PlantStats {
    pub lateness: Histogram<u64>,
    /// State sent -> control received, as the plant sees it.
    pub round_trip: Histogram<u64>,
    pub deadline_misses: u64,
    pub refused: u64,
    pub steps: u64,
}

struct EpisodeExtra {
    misses: u64,
    refused: u64,
}

/// Runs the plant. With `episodes`, returns the summary of those episodes as JSON.
pub fn run(opts: PlantOptions) -> anyhow::Result<Option<serde_json::Value>> {
    signals::install();
    rt::apply(&opts.realtime, "plant");
    let inst = &opts.instance;
    let node = inst.node("plant")?;
    let ports = Ports {
        state: services::publisher(inst, &node, topic::STATE)?,
        state_event: services::notifier(inst, &node, topic::STATE_EVENT)?,
        control: services::subscriber(inst, &node, topic::CONTROL)?,
        control_event: services::listener(inst, &node, topic::CONTROL_EVENT)?,
        telemetry: services::publisher(inst, &node, topic::TELEMETRY)?,
        episodes: services::publisher(inst, &node, topic::EPISODES)?,
        commands: services::subscriber(inst, &node, topic::PLANT_COMMAND)?,
    };
    // A rate override changes the integration step too (same horizon in seconds).
    let scenario = match opts.rate_hz {
        Some(r) => {
            let mut s = (*opts.scenario).clone();
            let horizon_s = s.horizon as f64 * s.dt;
            s.dt = 1.0 / r;
            s.horizon = (horizon_s / s.dt).round().max(1.0) as usize;
            Arc::new(s)
        }
        None => opts.scenario.clone(),
    };
    let sc = &*scenario;
    let dt = sc.dt;
    // Sleep precisely: the default 50 us timer slack is a 50 us late wake-up.
    // SAFETY: prctl on this thread with a plain integer argument.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };
    let mut trace = match &opts.trace {
        Some(p) => {
            let mut f = std::io::BufWriter::new(std::fs::File::create(p)?);
            writeln!(
                f,
                "{}",
                trace_header(sc.system.n(), sc.system.m(), sc.system.l())
            )?;
            Some(f)
        }
        None => None,
    };
    let mut stats = PlantStats {
        lateness: Histogram::new_with_bounds(1, 60_000_000_000, 3)?,
        round_trip: Histogram::new_with_bounds(1, 60_000_000_000, 3)?,
        deadline_misses: 0,
        refused: 0,
        steps: 0,
    };
    let mut seq = 0u64;
    let mut summaries = Vec::new();
    let mut extras = Vec::new();
    eprintln!(
        "[plant] instance `{}`, {:?} clock, dt = {dt} s, {}",
        inst.name,
        opts.clock,
        if opts.spin {
            "spinning"
        } else {
            "event-driven"
        }
    );
    let mut ctx = Ctx {
        opts: &opts,
        scenario: &scenario,
        ports: &ports,
        dt,
        seq: &mut seq,
        stats: &mut stats,
        trace: trace.as_mut(),
    };
    match opts.episodes {
        Some(count) => {
            let x0s = sc.sample_initial_states(count, opts.seed);
            for (i, x0) in x0s.iter().enumerate() {
                if signals::stop_requested() {
                    break;
                }
                let d = Disturbance::new(
                    &opts.disturbance,
                    &sc.system.w_box,
                    episode_seed(opts.seed, i),
                )?;
                let (s, e) = ctx.episode(i as u64 + 1, x0, d)?;
                summaries.push(s);
                extras.push(e);
            }
        }
        None => {
            // Serve: wait for reset commands.
            while !signals::stop_requested() {
                let mut started = false;
                while let Ok(Some(cmd)) = ports.commands.receive() {
                    let cmd = *cmd;
                    match cmd.kind {
                        plant_command::SHUTDOWN => signals::request_stop(),
                        plant_command::RESET => match cmd.reset(sc, &opts.disturbance) {
                            Ok((x0, d)) => {
                                ctx.episode(cmd.episode, &x0, d)?;
                                started = true;
                            }
                            Err(e) => eprintln!("[plant] refused reset {}: {e}", cmd.episode),
                        },
                        _ => {}
                    }
                }
                if !started {
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
        }
    }
    if let Some(t) = trace.as_mut() {
        t.flush()?;
    }
    let lat = &stats.lateness;
    if opts.clock == Clock::Realtime && !lat.is_empty() {
        eprintln!(
            "[plant] tick lateness p50 {:.1} us, p99 {:.1} us, max {:.1} us over {} ticks; {} deadline misses",
            lat.value_at_quantile(0.5) as f64 / 1e3,
            lat.value_at_quantile(0.99) as f64 / 1e3,
            lat.max() as f64 / 1e3,
            lat.len(),
            stats.deadline_misses
        );
    } else {
        eprintln!(
            "[plant] {} steps, {} deadline misses, {} refused",
            stats.steps, stats.deadline_misses, stats.refused
        );
    }
    Ok(opts.episodes.map(|_| {
        let s = Summary::from_episodes("daemon", &opts.disturbance, opts.seed, &summaries);
        let mut v = serde_json::to_value(&s).unwrap_or_default();
        v["deadline_misses"] = extras.iter().map(|e| e.misses).sum::<u64>().into();
        v["refused_steps"] = extras.iter().map(|e| e.refused).sum::<u64>().into();
        v["clock"] = format!("{:?}", opts.clock).to_lowercase().into();
        let rt = &stats.round_trip;
        if !rt.is_empty() {
            v["round_trip_us"] = serde_json::json!({
                "p50": rt.value_at_quantile(0.5) as f64 / 1e3,
                "p99": rt.value_at_quantile(0.99) as f64 / 1e3,
                "max": rt.max() as f64 / 1e3,
                "n": rt.len(),
            });
        }
        if opts.clock == Clock::Realtime && !lat.is_empty() {
            v["lateness_us"] = serde_json::json!({
                "p50": lat.value_at_quantile(0.5) as f64 / 1e3,
                "p99": lat.value_at_quantile(0.99) as f64 / 1e3,
                "max": lat.max() as f64 / 1e3,
            });
        }
        v
    }))
}

struct Ctx<'a> {
    opts: &'a PlantOptions,
    scenario: &'a Scenario,
    ports: &'a Ports,
    dt: f64,
    seq: &'a mut u64,
    stats: &'a mut PlantStats,
    trace: Option<&'a mut std::io::BufWriter<std::fs::File>>,
}

impl Ctx<'_> {
    fn episode(
        &mut self,
        episode: u64,
        x0: &[f64],
        disturbance: Disturbance,
    ) -> anyhow::Result<(EpisodeSummary, EpisodeExtra)> {
        let sc = self.scenario;
        let (n, m, l) = (sc.system.n(), sc.system.m(), sc.system.l());
        let mut stepper = Stepper::new(sc, disturbance, x0);
        *self.seq += 1;
        services::send(
            &self.ports.episodes,
            episode_msg(
                *self.seq,
                episode,
                None,
                &stepper.summary(&ControlCounts::default()),
                0,
                0,
            ),
        )?;
        let mut last_u = [0.0; MAX_INPUTS];
        if let Fallback::Constant(c) = &self.opts.fallback {
            last_u[..m].copy_from_slice(&c[..m]);
        }
        let mut counts = ControlCounts::default();
        let (mut misses, mut refused) = (0u64, 0u64);
        let period = Duration::from_secs_f64(self.dt);
        let start = now_ns();
        let mut tick = 0u64;
        while stepper.end().is_none() && !signals::stop_requested() {
            let mut lateness = 0i64;
            let deadline_ns = if self.opts.clock == Clock::Realtime {
                let due = start + tick * period.as_nanos() as u64;
                sleep_until(due);
                let woke = now_ns();
                lateness = woke as i64 - due as i64;
                self.stats
                    .lateness
                    .saturating_record(lateness.max(0) as u64);
                due + (period.as_nanos() as f64 * self.opts.deadline_fraction) as u64
            } else {
                now_ns() + self.opts.lockstep_timeout.as_nanos() as u64
            };
            tick += 1;
            if tick % 16 == 1 {
                // Hands the episode history to subscribers that joined since (a
                // restarted controller learns the running episode from it).
                let _ = self.ports.episodes.update_connections();
            }
            *self.seq += 1;
            let seq = *self.seq;
            // The state before the step, on the stack (no allocation per tick).
            let mut x_buf = [0.0; MAX_STATES];
            x_buf[..n].copy_from_slice(stepper.state());
            let x = &x_buf[..n];
            let req = StateMsg::new(PLANT_CLIENT, seq, episode, x);
            services::send(&self.ports.state, req)?;
            let _ = self.ports.state_event.notify();
            let reply = self.await_reply(seq, deadline_ns);
            let mut flags = 0u32;
            let mut telemetry_policy = PolicyCode::Fallback as u32;
            let mut u = last_u;
            let mut control = Control::default();
            let (mut compute_ns, mut round_trip_ns) = (0, 0);
            let mut expert = None;
            // A reply is applied only when it is well-formed: a controller that sends
            // NaN or the wrong dimension gets the fallback, never the dynamics.
            match reply {
                Some(r) if r.control(m).is_some() => {
                    u[..m].copy_from_slice(&r.u[..m]);
                    if matches!(self.opts.fallback, Fallback::Hold) {
                        last_u = u;
                    }
                    telemetry_policy = r.policy;
                    control.status = status_from_code(r.status);
                    control.intervened = r.intervened != 0;
                    compute_ns = r.compute_ns;
                    round_trip_ns = now_ns().saturating_sub(r.state_stamp_ns);
                    self.stats.round_trip.saturating_record(round_trip_ns);
                    expert = r.label(m);
                }
                Some(_) => {
                    refused += 1;
                    misses += 1;
                    flags |= flags::REFUSED | flags::DEADLINE_MISS;
                }
                None => {
                    misses += 1;
                    flags |= flags::DEADLINE_MISS;
                }
            }
            counts.count(&control);
            flags |= match control.status {
                QpStatus::Solved => 0,
                QpStatus::Relaxed => flags::RELAXED,
                QpStatus::Infeasible => flags::INFEASIBLE,
            };
            if control.intervened {
                flags |= flags::INTERVENED;
            }
            let (h_min, _) = sc.min_h(x);
            let (step, t) = (stepper.step_index(), stepper.time());
            let (w, end) = stepper.advance(&u[..m], None);
            self.stats.steps += 1;
            let mut tel = TelemetryMsg {
                seq,
                episode,
                step: step as u64,
                stamp_ns: now_ns(),
                compute_ns,
                round_trip_ns,
                lateness_ns: lateness,
                t,
                h_min,
                n: n as u32,
                m: m as u32,
                l: l as u32,
                nb: sc.barriers.len() as u32,
                policy: telemetry_policy,
                flags,
                has_expert: expert.is_some() as u32,
                end: end_code(end),
                x: [0.0; MAX_STATES],
                u,
                expert_u: expert.unwrap_or([0.0; MAX_INPUTS]),
                w,
                h: [0.0; MAX_BARRIERS],
            };
            tel.x[..n].copy_from_slice(x);
            for (i, b) in sc.barriers.iter().enumerate() {
                tel.h[i] = b.h(x);
            }
            // Never blocks: a full subscriber loses its oldest sample.
            let _ = services::send(&self.ports.telemetry, tel);
            if let Some(tr) = self.trace.as_mut() {
                let mut rec = StepRecord {
                    step,
                    t,
                    x: [0.0; MAX_STATES],
                    u,
                    w,
                    h_min,
                    control,
                    label: expert,
                };
                rec.x[..n].copy_from_slice(x);
                writeln!(tr, "{}", trace_line(episode, &rec, n, m, l))?;
            }
        }
        self.stats.deadline_misses += misses;
        self.stats.refused += refused;
        let summary = stepper.summary(&counts);
        *self.seq += 1;
        services::send(
            &self.ports.episodes,
            episode_msg(
                *self.seq,
                episode,
                Some(summary.end),
                &summary,
                misses,
                refused,
            ),
        )?;
        Ok((summary, EpisodeExtra { misses, refused }))
    }

    /// The reply to `seq`, or `None` once the deadline has passed. Event-driven, it
    /// polls for a short while first: a reply within that window costs no wake-up.
    fn await_reply(&self, seq: u64, deadline_ns: u64) -> Option<ControlMsg> {
        const POLL_FIRST_NS: u64 = 30_000;
        let poll_until = now_ns() + POLL_FIRST_NS;
        loop {
            while let Ok(Some(sample)) = self.ports.control.receive() {
                let r = *sample;
                if r.client == PLANT_CLIENT && r.seq == seq {
                    return Some(r);
                }
            }
            let now = now_ns();
            if now >= deadline_ns || signals::stop_requested() {
                return None;
            }
            if self.opts.spin || now < poll_until {
                std::hint::spin_loop();
            } else {
                let left = Duration::from_nanos(deadline_ns - now);
                let _ = self
                    .ports
                    .control_event
                    .timed_wait(|_| {}, left.min(Duration::from_millis(100)));
            }
        }
    }
}

fn episode_msg(
    seq: u64,
    episode: u64,
    end: Option<EpisodeEnd>,
    s: &EpisodeSummary,
    misses: u64,
    refused: u64,
) -> EpisodeMsg {
    EpisodeMsg {
        seq,
        stamp_ns: now_ns(),
        episode,
        end: end_code(end),
        _pad: 0,
        steps: s.steps as u64,
        deadline_misses: misses,
        relaxed_steps: s.relaxed_steps as u64,
        infeasible_steps: s.infeasible_steps as u64,
        refused_steps: refused,
        time: s.time,
        min_h: s.min_h,
    }
}

/// Sleeps until `due` (monotonic ns): the kernel for all but the last 50 us, then a spin.
fn sleep_until(due: u64) {
    const SPIN_NS: u64 = 100_000;
    let now = now_ns();
    if due > now + SPIN_NS {
        std::thread::sleep(Duration::from_nanos(due - now - SPIN_NS));
    }
    while now_ns() < due {
        std::hint::spin_loop();
    }
}
