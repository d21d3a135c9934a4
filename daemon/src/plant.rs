//! `cbfd plant`: owns the simulated vehicle. Each tick it publishes the state, waits
//! for the control with the same sequence number until the deadline, else applies
//! the fallback and counts a miss, then steps the disturbed dynamics with the same
//! [`Stepper`] as `cbfd simulate`. Telemetry goes out on a service that no
//! subscriber can stall.

use crate::pacing::{Exchange, Pacing};
use crate::rt;
use crate::services::{self, topic, ControllerPorts, Instance, Pub, Sub};
use crate::signals;
use crate::wire::*;
use cbfd_core::disturbance::{Disturbance, DisturbanceSpec};
use cbfd_core::limits::*;
use cbfd_core::policy::{Control, Policy};
use cbfd_core::qp::QpStatus;
use cbfd_core::shard::{episode_seed, Shard};
use cbfd_core::simulate::{
    run_episode_while, trace_header, trace_line, ControlCounts, EpisodeEnd, EpisodeSummary,
    Stepper, Summary, Tally,
};
use cbfd_core::Model;
use hdrhistogram::Histogram;
use iceoryx2::port::update_connections::UpdateConnections;
use std::cell::Cell;
use std::io::Write;
use std::ops::ControlFlow;
use std::sync::Arc;
use std::time::Duration;

/// The first plant's client id in `StateMsg::client`.
pub const PLANT_CLIENT: u64 = 1;

/// The client id of plant `index` of `up --plants N` (the controller answers by it).
pub fn plant_client(index: usize) -> u64 {
    if index == 0 {
        PLANT_CLIENT
    } else {
        1000 + index as u64
    }
}

pub use crate::pacing::Clock;

#[derive(Clone, Debug)]
pub enum Fallback {
    /// Hold the last control that arrived.
    Hold,
    /// Apply this control.
    Constant(Vec<f64>),
}

pub struct PlantOptions {
    pub instance: Instance,
    /// Which plant of `up --plants N` this is: its client id and its own command and
    /// telemetry services ([`topic::of_plant`]).
    pub index: usize,
    /// How many plants share `episodes`: this one flies those whose index is `index`
    /// mod `plants`, each seeded from its index as if one plant flew them all.
    pub plants: usize,
    /// The controller of `up --controllers M` it asks (its services).
    pub controller: usize,
    pub model: Arc<Model>,
    /// Episode length in steps of the model's `dt` (a reset may ask for another).
    pub horizon: usize,
    pub clock: Clock,
    /// Step length override (s); the scenario's `dt` otherwise.
    pub rate_hz: Option<f64>,
    pub spin: bool,
    /// Fraction of a realtime period the plant waits for the control.
    pub deadline_fraction: f64,
    /// How long a lockstep step waits for the control before the fallback (strict:
    /// before it sends the state again).
    pub lockstep_timeout: Duration,
    /// Every episode strict (lockstep only): each step waits for its control, no
    /// fallback, so an episode is the same function of its seed as `cbfd simulate`'s
    /// however loaded the machine. A reset command can ask for it per episode.
    pub strict: bool,
    pub fallback: Fallback,
    /// Run this many episodes from X0 samples and exit (else serve commands).
    pub episodes: Option<usize>,
    pub seed: u64,
    pub disturbance: DisturbanceSpec,
    pub trace: Option<std::path::PathBuf>,
    pub realtime: rt::RtOptions,
}

struct Ports {
    /// Its controller's (`up --controllers M`).
    controller: ControllerPorts,
    telemetry: Pub<TelemetryMsg>,
    episodes: Pub<EpisodeMsg>,
    /// Raised after every episode announcement: a client waiting for an episode's
    /// end sleeps on it instead of polling.
    episode_event: services::IpcNotifier,
    commands: Sub<PlantCommand>,
    /// Raised by a client after it sends a command: an idle plant sleeps on it.
    command_event: services::IpcListener,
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

/// Why [`PlantOptions::check`] refused the options.
#[derive(Debug, thiserror::Error)]
pub enum OptionError {
    /// `option` (named as on the command line, without dashes) is out of range.
    #[error("{option}: {message}")]
    Invalid {
        option: &'static str,
        message: String,
    },
    /// The disturbance does not fit the model's `W`.
    #[error(transparent)]
    Model(#[from] cbfd_core::Error),
}

impl PlantOptions {
    /// Refuses options no plant can run with; each error names its option.
    pub fn check(&self) -> Result<(), OptionError> {
        let invalid = |option, message: String| Err(OptionError::Invalid { option, message });
        if !(self.deadline_fraction > 0.0 && self.deadline_fraction <= 1.0) {
            return invalid(
                "deadline",
                format!(
                    "a fraction of the period in (0, 1], got {}",
                    self.deadline_fraction
                ),
            );
        }
        check_run(
            self.clock,
            self.episodes,
            &self.disturbance,
            self.rate_hz,
            self.strict,
            &self.model,
        )?;
        if let Fallback::Constant(u) = &self.fallback {
            let m = self.model.system.m();
            if u.len() != m || u.iter().any(|v| !v.is_finite()) {
                return invalid(
                    "fallback",
                    format!("expected `hold` or {m} finite values, got {u:?}"),
                );
            }
        }
        if self.plants == 0 || (self.episodes.is_some() && self.index >= self.plants) {
            return invalid(
                "plants",
                format!(
                    "plant index {} of {} plants: the index must be below it",
                    self.index, self.plants
                ),
            );
        }
        Ok(())
    }
}

/// Refuses a run no plant can fly on `model`, naming the option (`up` asks this of
/// its plants' run before it starts any).
pub fn check_run(
    clock: Clock,
    episodes: Option<usize>,
    disturbance: &DisturbanceSpec,
    rate_hz: Option<f64>,
    strict: bool,
    model: &Model,
) -> Result<(), OptionError> {
    let invalid = |option, message: String| Err(OptionError::Invalid { option, message });
    if let Some(r) = rate_hz {
        if !(r.is_finite() && r > 0.0) {
            return invalid("rate", format!("must be a positive rate in Hz, got {r}"));
        }
    }
    if episodes == Some(0) {
        return invalid("episodes", "must be >= 1".into());
    }
    if strict && clock != Clock::Lockstep {
        return invalid("strict", "needs the lockstep clock".into());
    }
    Disturbance::new(disturbance, &model.system, 0)?;
    Ok(())
}

impl std::str::FromStr for Fallback {
    type Err = String;

    /// `hold`, or a control, comma-separated.
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "hold" {
            return Ok(Fallback::Hold);
        }
        cbfd_core::disturbance::parse_numbers(s).map(Fallback::Constant)
    }
}

/// Runs the plant. With `episodes`, returns the report of the episodes it flew.
pub fn run(opts: PlantOptions) -> anyhow::Result<Option<PlantReport>> {
    opts.check()?;
    signals::install();
    rt::apply(&opts.realtime, "plant");
    let inst = &opts.instance;
    let node = inst.node("plant")?;
    let ports = Ports::open(&opts, &node)?;
    // A rate override changes the integration step too (same horizon in seconds).
    let (model, horizon) = match opts.rate_hz {
        Some(r) => {
            let mut s = (*opts.model).clone();
            let horizon_s = opts.horizon as f64 * s.dt;
            s.dt = 1.0 / r;
            let horizon = cbfd_core::scenario::steps(horizon_s, s.dt);
            (Arc::new(s), horizon)
        }
        None => (opts.model.clone(), opts.horizon),
    };
    let sc = &*model;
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
        lateness: histogram(&[]),
        round_trip: histogram(&[]),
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
        model: &model,
        horizon,
        ports: &ports,
        dt,
        seq: &mut seq,
        stats: &mut stats,
        trace: trace.as_mut(),
    };
    let started = std::time::Instant::now();
    match opts.episodes {
        Some(count) => {
            let x0s = sc.sample_initial_states(count, opts.seed);
            let mine = Shard {
                index: opts.index,
                count: opts.plants,
            };
            for (i, x0) in x0s.iter().enumerate().filter(|(i, _)| mine.holds(*i)) {
                if signals::stop_requested() {
                    break;
                }
                let d =
                    Disturbance::new(&opts.disturbance, &sc.system, episode_seed(opts.seed, i))?;
                let (s, e) = ctx.episode(i as u64 + 1, x0, d, horizon, opts.strict)?;
                summaries.push(s);
                extras.push(e);
            }
        }
        None => serve(&mut ctx, &ports)?,
    }
    if let Some(t) = trace.as_mut() {
        t.flush()?;
    }
    log_stats(&opts, &stats);
    let lat = &stats.lateness;
    Ok(opts.episodes.map(|_| {
        let mut tally = Tally::default();
        for e in &summaries {
            tally.add(e);
        }
        PlantReport {
            disturbance: opts.disturbance.to_string(),
            seed: opts.seed,
            dt: model.dt,
            clock: opts.clock.as_str().to_string(),
            tally,
            deadline_misses: extras.iter().map(|e| e.misses).sum(),
            refused_steps: extras.iter().map(|e| e.refused).sum(),
            round_trip_ns: counts(&stats.round_trip),
            lateness_ns: if opts.clock == Clock::Realtime {
                counts(lat)
            } else {
                Vec::new()
            },
            wall_s: started.elapsed().as_secs_f64(),
        }
    }))
}

impl Ports {
    /// The plant's services: its controller's, its telemetry and commands, and the
    /// episodes' history.
    fn open(opts: &PlantOptions, node: &services::IpcNode) -> anyhow::Result<Ports> {
        let inst = &opts.instance;
        Ok(Ports {
            controller: ControllerPorts::open_for(inst, node, opts.controller)?,
            telemetry: services::publisher(
                inst,
                node,
                &topic::of_plant(topic::TELEMETRY, opts.index),
            )?,
            episodes: services::publisher(inst, node, topic::EPISODES)?,
            episode_event: services::notifier(inst, node, topic::EPISODE_EVENT)?,
            commands: services::subscriber(
                inst,
                node,
                &topic::of_plant(topic::PLANT_COMMAND, opts.index),
            )?,
            command_event: services::listener(
                inst,
                node,
                &topic::of_plant(topic::PLANT_COMMAND_EVENT, opts.index),
            )?,
        })
    }
}

/// Serves: flies an episode for each reset command, until shutdown or a signal.
fn serve(ctx: &mut Ctx, ports: &Ports) -> anyhow::Result<()> {
    while !signals::stop_requested() {
        let mut started = false;
        while let Ok(Some(cmd)) = ports.commands.receive() {
            let cmd = *cmd;
            match cmd.kind {
                plant_command::SHUTDOWN => signals::request_stop(),
                plant_command::RESET => match ctx.accept(&cmd) {
                    Ok((x0, d, steps, strict)) => {
                        ctx.episode(cmd.episode, &x0, d, steps, strict)?;
                        started = true;
                    }
                    Err(e) => eprintln!("[plant] refused reset {}: {e}", cmd.episode),
                },
                _ => {}
            }
        }
        if !started {
            // A command's sender raises the event; the timeout serves one
            // that does not, and the stop signal.
            let _ = ports
                .command_event
                .timed_wait(|_| {}, Duration::from_millis(1));
        }
    }
    Ok(())
}

/// The run's timing, on stderr.
fn log_stats(opts: &PlantOptions, stats: &PlantStats) {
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
}

/// A histogram's recorded buckets as `(value, count)`: recorded again into a histogram
/// of the same bounds, they give the same buckets (so plants' histograms merge exactly).
fn counts(h: &Histogram<u64>) -> Vec<(u64, u64)> {
    h.iter_recorded()
        .map(|v| (v.value_iterated_to(), v.count_at_value()))
        .collect()
}

/// A histogram of ns up to a minute, with `counts` recorded.
fn histogram(counts: &[(u64, u64)]) -> Histogram<u64> {
    let mut h = Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid bounds");
    for &(v, c) in counts {
        let _ = h.record_n(v, c);
    }
    h
}

/// What a plant that flew `--episodes` prints: exact tallies and histograms, so that
/// the plants of `up --plants N --episodes E` merge ([`PlantReport::merge`]) into what
/// one plant flying all `E` would have counted.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct PlantReport {
    pub disturbance: String,
    pub seed: u64,
    pub dt: f64,
    pub clock: String,
    pub tally: Tally,
    pub deadline_misses: u64,
    pub refused_steps: u64,
    /// State sent -> control received, ns: `(value, count)` per bucket.
    pub round_trip_ns: Vec<(u64, u64)>,
    /// Realtime ticks' lateness, ns, the same way (empty in lockstep).
    pub lateness_ns: Vec<(u64, u64)>,
    /// From its first episode's start to its last one's end.
    pub wall_s: f64,
}

impl PlantReport {
    /// The plants of one run, side by side: counts and histograms added, the wall
    /// time the longest plant's.
    pub fn merge(reports: &[PlantReport]) -> Option<PlantReport> {
        let (first, rest) = reports.split_first()?;
        let mut all = first.clone();
        let (mut rt, mut lat) = (histogram(&all.round_trip_ns), histogram(&all.lateness_ns));
        for r in rest {
            all.tally.merge(&r.tally);
            all.deadline_misses += r.deadline_misses;
            all.refused_steps += r.refused_steps;
            let _ = rt.add(histogram(&r.round_trip_ns));
            let _ = lat.add(histogram(&r.lateness_ns));
            all.wall_s = all.wall_s.max(r.wall_s);
        }
        all.round_trip_ns = counts(&rt);
        all.lateness_ns = counts(&lat);
        Some(all)
    }

    /// The summary `cbfd up --episodes` prints: `cbfd simulate`'s fields, the misses,
    /// the clock, the round trip's and the lateness' percentiles, and steps per second.
    pub fn to_json(&self, policy: &str) -> serde_json::Value {
        let s = Summary::from_tally(policy, &self.disturbance, self.seed, self.dt, &self.tally);
        let mut v = serde_json::to_value(&s).unwrap_or_default();
        v["deadline_misses"] = self.deadline_misses.into();
        v["refused_steps"] = self.refused_steps.into();
        v["clock"] = self.clock.clone().into();
        v["wall_s"] = self.wall_s.into();
        v["steps_per_s"] = (self.tally.steps as f64 / self.wall_s.max(1e-9)).into();
        let percentiles = |h: &Histogram<u64>| {
            serde_json::json!({
                "p50": h.value_at_quantile(0.5) as f64 / 1e3,
                "p99": h.value_at_quantile(0.99) as f64 / 1e3,
                "max": h.max() as f64 / 1e3,
                "n": h.len(),
            })
        };
        let rt = histogram(&self.round_trip_ns);
        if !rt.is_empty() {
            v["round_trip_us"] = percentiles(&rt);
        }
        let lat = histogram(&self.lateness_ns);
        if !lat.is_empty() {
            v["lateness_us"] = percentiles(&lat);
        }
        v
    }
}

struct Ctx<'a> {
    opts: &'a PlantOptions,
    model: &'a Model,
    horizon: usize,
    ports: &'a Ports,
    dt: f64,
    seq: &'a mut u64,
    stats: &'a mut PlantStats,
    trace: Option<&'a mut std::io::BufWriter<std::fs::File>>,
}

/// How long a strict step waits in all before the episode is given up (an error the
/// client sees: misses > 0); meanwhile it sends the state again every lockstep timeout.
const STRICT_GIVE_UP: Duration = Duration::from_secs(60);

impl Ctx<'_> {
    /// The initial state, disturbance, horizon and strictness of a `RESET`.
    fn accept(&self, cmd: &PlantCommand) -> Result<(Vec<f64>, Disturbance, usize, bool), String> {
        let (x0, d) = cmd.reset(self.model, &self.opts.disturbance)?;
        let strict = cmd.strict != 0 || self.opts.strict;
        if strict && self.opts.clock != Clock::Lockstep {
            return Err("a strict episode needs the lockstep clock".into());
        }
        let horizon = match cmd.horizon {
            0 => self.horizon,
            h => usize::try_from(h).map_err(|_| format!("horizon {h} steps is too long"))?,
        };
        Ok((x0, d, horizon, strict))
    }

    /// One episode: [`run_episode_while`], the loop `cbfd simulate` runs, with the
    /// controller process as the policy ([`RemotePolicy`]).
    fn episode(
        &mut self,
        episode: u64,
        x0: &[f64],
        disturbance: Disturbance,
        horizon: usize,
        strict: bool,
    ) -> anyhow::Result<(EpisodeSummary, EpisodeExtra)> {
        let Ctx {
            opts,
            model: sc,
            ports,
            dt,
            seq,
            stats,
            trace,
            ..
        } = self;
        let (n, m, l) = (sc.system.n(), sc.system.m(), sc.system.l());
        **seq += 1;
        let start = Stepper::new(sc, horizon, disturbance.clone(), x0);
        services::send(
            &ports.episodes,
            episode_msg(
                **seq,
                episode,
                None,
                &start.summary(&ControlCounts::default()),
                0,
                0,
            ),
        )?;
        let info = Cell::new(StepInfo::default());
        let mut remote = RemotePolicy {
            opts,
            ports,
            seq,
            stats,
            info: &info,
            episode,
            m,
            pacing: Pacing::new(
                opts.clock,
                Duration::from_secs_f64(*dt),
                opts.deadline_fraction,
                opts.lockstep_timeout,
                // Strict: sent again every lockstep timeout, for up to a minute.
                if strict {
                    STRICT_GIVE_UP
                } else {
                    opts.lockstep_timeout
                },
            ),
            steps: 0,
            last_u: match &opts.fallback {
                Fallback::Constant(c) => {
                    let mut u = [0.0; MAX_INPUTS];
                    u[..m].copy_from_slice(&c[..m]);
                    u
                }
                Fallback::Hold => [0.0; MAX_INPUTS],
            },
            strict,
            misses: 0,
            refused: 0,
        };
        let mut io_error = None;
        let mut steps = 0u64;
        let summary = run_episode_while(sc, horizon, &mut remote, disturbance, x0, |r| {
            let i = info.get();
            steps += 1;
            let x = &r.x[..n];
            let mut flags = i.flags;
            flags |= match r.control.status {
                QpStatus::Solved => 0,
                QpStatus::Relaxed => flags::RELAXED,
                QpStatus::Infeasible => flags::INFEASIBLE,
            };
            if r.control.intervened {
                flags |= flags::INTERVENED;
            }
            if r.control.filtered {
                flags |= flags::FILTERED;
            }
            let mut tel = TelemetryMsg {
                seq: i.seq,
                episode,
                step: r.step as u64,
                stamp_ns: now_ns(),
                compute_ns: i.compute_ns,
                round_trip_ns: i.round_trip_ns,
                lateness_ns: i.lateness_ns,
                t: r.t,
                h_min: r.h_min,
                n: n as u32,
                m: m as u32,
                l: l as u32,
                nb: sc.barriers.len() as u32,
                policy: i.policy,
                flags,
                has_expert: r.label.is_some() as u32,
                end: end_code(r.end),
                x: r.x,
                u: r.u,
                expert_u: r.label.unwrap_or([0.0; MAX_INPUTS]),
                w: r.w,
                h: [0.0; MAX_BARRIERS],
            };
            for (k, b) in sc.barriers.iter().enumerate() {
                tel.h[k] = b.h(x);
            }
            // Never blocks: a full subscriber loses its oldest sample.
            let _ = services::send(&ports.telemetry, tel);
            if let Some(tr) = trace.as_mut() {
                if let Err(e) = writeln!(tr, "{}", trace_line(episode, r, n, m, l)) {
                    io_error = Some(e);
                    return ControlFlow::Break(());
                }
            }
            if i.given_up || signals::stop_requested() {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        });
        let (misses, refused) = (remote.misses, remote.refused);
        if let Some(e) = io_error {
            return Err(e.into());
        }
        stats.steps += steps;
        stats.deadline_misses += misses;
        stats.refused += refused;
        **seq += 1;
        services::send(
            &ports.episodes,
            episode_msg(**seq, episode, Some(summary.end), &summary, misses, refused),
        )?;
        let _ = ports.episode_event.notify();
        Ok((summary, EpisodeExtra { misses, refused }))
    }
}

/// What the step's reply carried besides the control, for telemetry.
#[derive(Clone, Copy, Debug, Default)]
struct StepInfo {
    seq: u64,
    flags: u32,
    policy: u32,
    compute_ns: u64,
    round_trip_ns: u64,
    lateness_ns: i64,
    label: Option<[f64; MAX_INPUTS]>,
    /// A strict step got no well-formed reply at all: the episode stops.
    given_up: bool,
}

/// The controller process as a [`Policy`]: each `control` publishes the state (on
/// the realtime grid, or at once in lockstep), waits for the reply with the same
/// sequence number until the deadline, and applies it if it is well-formed, else the
/// fallback (a miss). Strict: no deadline, the state is sent again until answered.
struct RemotePolicy<'a> {
    opts: &'a PlantOptions,
    ports: &'a Ports,
    seq: &'a mut u64,
    stats: &'a mut PlantStats,
    info: &'a Cell<StepInfo>,
    episode: u64,
    m: usize,
    pacing: Pacing,
    steps: u64,
    last_u: [f64; MAX_INPUTS],
    strict: bool,
    misses: u64,
    refused: u64,
}

/// One step's state and its reply over the controller's iceoryx2 services.
struct IoxExchange<'b> {
    ports: &'b Ports,
    client: u64,
    seq: u64,
    episode: u64,
    x: &'b [f64],
    spin: bool,
}

impl Exchange for IoxExchange<'_> {
    type Reply = ControlMsg;

    fn send(&mut self) -> bool {
        let req = StateMsg::new(self.client, self.seq, self.episode, self.x);
        if services::send(&self.ports.controller.state, req).is_err() {
            return false;
        }
        let _ = self.ports.controller.state_event.notify();
        true
    }

    fn wait(&mut self, until_ns: u64) -> Option<ControlMsg> {
        self.ports
            .controller
            .await_reply(self.client, self.seq, until_ns, self.spin)
    }

    fn before_resend(&mut self) {
        // A controller started since may not know this plant yet.
        let _ = self.ports.episodes.update_connections();
    }
}

impl Policy for RemotePolicy<'_> {
    fn control(&mut self, x: &[f64], u: &mut [f64]) -> Control {
        let m = self.m;
        let mut info = StepInfo {
            policy: FALLBACK_CODE,
            ..StepInfo::default()
        };
        let due = self.pacing.next_step();
        if self.opts.clock == Clock::Realtime {
            info.lateness_ns = due.lateness_ns;
            self.stats
                .lateness
                .saturating_record(info.lateness_ns.max(0) as u64);
        }
        self.steps += 1;
        if self.steps % 16 == 1 {
            // Hands the episode history to subscribers that joined since (a
            // restarted controller learns the running episode from it).
            let _ = self.ports.episodes.update_connections();
        }
        *self.seq += 1;
        info.seq = *self.seq;
        let reply = self.pacing.exchange(
            &due,
            &mut IoxExchange {
                ports: self.ports,
                client: plant_client(self.opts.index),
                seq: info.seq,
                episode: self.episode,
                x,
                spin: self.opts.spin,
            },
        );
        let mut control = Control::default();
        u[..m].copy_from_slice(&self.last_u[..m]);
        // A reply is applied only when it is well-formed: a controller that sends
        // NaN or the wrong dimension gets the fallback, never the dynamics.
        match reply {
            Some(r) if r.control(m).is_some() => {
                u[..m].copy_from_slice(&r.u[..m]);
                if matches!(self.opts.fallback, Fallback::Hold) {
                    self.last_u[..m].copy_from_slice(&r.u[..m]);
                }
                info.policy = r.policy;
                control.status = status_from_code(r.status);
                control.intervened = r.intervened != 0;
                control.filtered = r.filtered != 0;
                info.compute_ns = r.compute_ns;
                info.round_trip_ns = now_ns().saturating_sub(r.state_stamp_ns);
                self.stats.round_trip.saturating_record(info.round_trip_ns);
                info.label = r.label(m);
            }
            Some(_) => {
                self.refused += 1;
                self.misses += 1;
                info.flags |= flags::REFUSED | flags::DEADLINE_MISS;
                info.given_up = self.strict;
            }
            None => {
                self.misses += 1;
                info.flags |= flags::DEADLINE_MISS;
                info.given_up = self.strict;
            }
        }
        self.info.set(info);
        control
    }

    fn expert_label(&self) -> Option<[f64; MAX_INPUTS]> {
        self.info.get().label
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
