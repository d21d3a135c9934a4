//! Trajectories to Rerun: the `cbfd record` process (a telemetry subscriber that is
//! never on the real-time path) and the recorder that `simulate` and `dagger` also
//! use directly.

use crate::map::{Map, Outline};
use anyhow::Context;
use cbfd_core::limits::*;
use cbfd_core::Model;
use cbfd_learn::dagger::IterationReport;
use rerun::RecordingStream;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

/// Where a recording goes.
#[derive(Clone, Debug)]
pub enum Sink {
    /// An `.rrd` file (written completely when the recorder finishes).
    File(PathBuf),
    /// An `.rrd` file without the footer's chunk manifest, for recordings of any
    /// length: Rerun's file sink keeps that manifest in memory until the file closes
    /// (about 30 % of what is written, rerun-io/rerun#12623). The file is valid RRD;
    /// `rerun rrd optimize` adds the footer afterwards.
    Stream(PathBuf),
    /// A viewer spawned for it.
    Spawn,
    /// A running viewer at this gRPC address.
    Connect(String),
}

/// Log a trajectory strip every this many steps (and at the episode's end): re-logging a
/// growing strip every step would be quadratic.
const STRIP_EVERY: u64 = 50;

/// One step, from telemetry or from an in-process rollout.
pub struct StepView<'a> {
    pub episode: u64,
    pub step: u64,
    pub t: f64,
    pub x: &'a [f64],
    pub u: &'a [f64],
    pub expert_u: Option<&'a [f64]>,
    pub w: &'a [f64],
    pub compute_ns: u64,
    pub round_trip_ns: u64,
    pub deadline_miss: bool,
}

pub struct Recorder {
    rec: RecordingStream,
    sc: Arc<Model>,
    map: Map,
    inputs: Vec<String>,
    /// Per episode, the trajectory in each plane of the map.
    strips: HashMap<u64, Vec<Vec<[f32; 2]>>>,
    last_step: HashMap<u64, u64>,
    tick: u64,
    /// Steps missing from the telemetry stream (a slow recorder loses the oldest).
    pub dropped: u64,
    pub steps: u64,
    /// Time series and the vehicle pose are logged every `every`-th step; the
    /// trajectory keeps every step.
    every: u64,
}

impl Recorder {
    pub fn new(sc: Arc<Model>, sink: &Sink) -> anyhow::Result<Recorder> {
        Self::with_decimation(sc, sink, 1)
    }

    /// A recorder that logs time series every `every`-th step (long DAgger runs).
    pub fn with_decimation(sc: Arc<Model>, sink: &Sink, every: u64) -> anyhow::Result<Recorder> {
        let builder = rerun::RecordingStreamBuilder::new("cbfd");
        let rec = match sink {
            Sink::File(p) => {
                if let Some(d) = p.parent() {
                    std::fs::create_dir_all(d).ok();
                }
                builder
                    .save(p)
                    .with_context(|| format!("recording to {}", p.display()))?
            }
            Sink::Stream(p) => {
                if let Some(d) = p.parent() {
                    std::fs::create_dir_all(d).ok();
                }
                let sink = rerun::sink::FileSink::with_options(
                    p,
                    rerun::sink::FileSinkOptions {
                        write_footer: false,
                    },
                )
                .with_context(|| format!("recording to {}", p.display()))?;
                builder
                    .set_sinks((sink,))
                    .with_context(|| format!("recording to {}", p.display()))?
            }
            Sink::Spawn => builder.spawn().context("spawning a Rerun viewer")?,
            Sink::Connect(addr) => builder
                .connect_grpc_opts(addr.clone())
                .with_context(|| format!("connecting to {addr}"))?,
        };
        // Reproducible files: no wall-clock timeline.
        rec.set_log_time_enabled(false);
        let r = Recorder {
            rec,
            map: Map::of(&sc),
            inputs: sc.input_names(),
            sc,
            strips: HashMap::new(),
            last_step: HashMap::new(),
            tick: 0,
            dropped: 0,
            steps: 0,
            every: every.max(1),
        };
        r.scene()?;
        r.blueprint()?;
        Ok(r)
    }

    fn scene(&self) -> anyhow::Result<()> {
        let sc = &self.sc;
        // Rerun's 2-D views draw their y axis downward, as images do; the paper's
        // Figure 1 draws x2 upward. The map's view looks at the root, and `world`
        // is mirrored into it: every entity under it is drawn x2-up, its data as
        // logged.
        self.rec
            .log_static("world", &rerun::Transform3D::from_scale([1.0, -1.0, 1.0]))?;
        let map = &self.map;
        let f32s = |p: [f64; 2]| [p[0] as f32, p[1] as f32];
        let (mut centers, mut radii) = (Vec::new(), Vec::new());
        for b in &map.boundaries {
            match &b.outline {
                Outline::Circle { center, radius } => {
                    centers.push(f32s(*center));
                    radii.push(*radius as f32);
                }
                traced => self.rec.log_static(
                    format!("world/barriers/{}", b.barrier),
                    &rerun::LineStrips2D::new(
                        traced
                            .polylines()
                            .into_iter()
                            .map(|l| l.into_iter().map(f32s).collect::<Vec<_>>()),
                    )
                    .with_colors([rerun::Color::from_rgb(150, 20, 20)]),
                )?,
            }
        }
        if !centers.is_empty() {
            self.rec.log_static(
                "world/obstacles",
                &rerun::Points2D::new(centers.clone())
                    .with_radii(radii.clone())
                    .with_colors([rerun::Color::from_rgb(220, 70, 70)]),
            )?;
            self.rec.log_static(
                "world/obstacles/outline",
                &rerun::Ellipses2D::from_centers_and_half_sizes(
                    centers,
                    radii.iter().map(|r| [*r, *r]),
                )
                .with_colors([rerun::Color::from_rgb(150, 20, 20)]),
            )?;
        }
        if !map.goals.is_empty() {
            self.rec.log_static(
                "world/goal",
                &rerun::Points2D::new(map.goals.iter().map(|(c, _)| f32s(*c)))
                    .with_radii(map.goals.iter().map(|(_, r)| *r as f32))
                    .with_colors([rerun::Color::from_rgb(70, 180, 70)]),
            )?;
        }
        self.rec.log_static(
            "world/x0",
            &rerun::Boxes2D::from_mins_and_sizes(
                map.initial.iter().map(|(lo, _)| f32s(*lo)),
                map.initial
                    .iter()
                    .map(|(lo, hi)| [(hi[0] - lo[0]) as f32, (hi[1] - lo[1]) as f32]),
            )
            .with_colors([rerun::Color::from_rgb(70, 70, 200)]),
        )?;
        for b in &sc.barriers {
            self.rec.log_static(
                format!("plots/h/{}", b.name),
                &rerun::SeriesLines::new().with_names([b.name.as_str()]),
            )?;
        }
        Ok(())
    }

    fn blueprint(&self) -> anyhow::Result<()> {
        use rerun::blueprint::{
            Blueprint, BlueprintActivation, Horizontal, Spatial2DView, TextLogView, TimeSeriesView,
            Vertical,
        };
        // One plot per input, then the barriers, the disturbance, the latency.
        let mut views: Vec<_> = self
            .inputs
            .iter()
            .map(|name| {
                TimeSeriesView::new(format!("control {name}: u, u_ref, expert u"))
                    .with_origin(format!("plots/control/{name}"))
                    .into()
            })
            .collect();
        views.extend([
            TimeSeriesView::new("barriers: h_min and each h")
                .with_origin("plots/h")
                .into(),
            TimeSeriesView::new("disturbance w")
                .with_origin("plots/w")
                .into(),
            TimeSeriesView::new("latency [us]")
                .with_origin("plots/latency_us")
                .into(),
            TextLogView::new("events").with_origin("events").into(),
        ]);
        let plots = Vertical::new(views);
        let bp = Blueprint::new(
            Horizontal::new([
                Spatial2DView::new("map")
                    .with_origin("/")
                    .with_contents(["/world/**"])
                    .into(),
                plots.into(),
            ])
            .with_column_shares([0.55, 0.45]),
        );
        bp.send(
            &self.rec,
            BlueprintActivation {
                make_active: true,
                make_default: true,
            },
        )?;
        Ok(())
    }

    pub fn event(&self, text: &str) {
        let _ = self.rec.log("events", &rerun::TextLog::new(text));
    }

    /// Logs one step.
    pub fn step(&mut self, s: &StepView) -> anyhow::Result<()> {
        let rec = &self.rec;
        if let Some(last) = self.last_step.get(&s.episode) {
            if s.step > last + 1 {
                self.dropped += s.step - last - 1;
            }
        }
        self.last_step.insert(s.episode, s.step);
        self.tick += 1;
        self.steps += 1;
        let points: Vec<[f32; 2]> = self
            .map
            .points(s.x)
            .into_iter()
            .map(|p| [p[0] as f32, p[1] as f32])
            .collect();
        let strips = self
            .strips
            .entry(s.episode)
            .or_insert_with(|| vec![Vec::new(); points.len()]);
        for (strip, p) in strips.iter_mut().zip(&points) {
            strip.push(*p);
        }
        if !s.step.is_multiple_of(self.every) && !s.deadline_miss {
            return Ok(());
        }
        rec.set_time_sequence("step", self.tick as i64);
        rec.set_duration_secs("sim_time", s.t);
        rec.log(
            "world/vehicle",
            &rerun::Points2D::new(points.clone()).with_radii([0.08]),
        )?;
        if let cbfd_core::system::Dynamics::Unicycle { .. } = self.sc.system.dynamics {
            let th = s.x[2];
            rec.log(
                "world/vehicle/heading",
                &rerun::Arrows2D::from_vectors([[0.4 * th.cos() as f32, 0.4 * th.sin() as f32]])
                    .with_origins([points[0]]),
            )?;
        }
        if s.step.is_multiple_of(STRIP_EVERY * self.every) {
            if let Some(strips) = self.strips.get(&s.episode) {
                rec.log(
                    format!("world/trajectory/{}", s.episode),
                    &rerun::LineStrips2D::new(strips.clone()),
                )?;
            }
        }
        let mut u_ref = [0.0; MAX_INPUTS];
        self.sc.reference.control(s.x, &mut u_ref);
        for (j, name) in self.inputs.iter().enumerate() {
            rec.log(
                format!("plots/control/{name}/u"),
                &rerun::Scalars::single(s.u[j]),
            )?;
            rec.log(
                format!("plots/control/{name}/u_ref"),
                &rerun::Scalars::single(u_ref[j]),
            )?;
            if let Some(e) = s.expert_u {
                rec.log(
                    format!("plots/control/{name}/expert_u"),
                    &rerun::Scalars::single(e[j]),
                )?;
            }
        }
        rec.log("plots/w", &rerun::Scalars::new(s.w.iter().copied()))?;
        let (h_min, _) = self.sc.min_h(s.x);
        rec.log("plots/h/h_min", &rerun::Scalars::single(h_min))?;
        for b in &self.sc.barriers {
            rec.log(
                format!("plots/h/{}", b.name),
                &rerun::Scalars::single(b.h(s.x)),
            )?;
        }
        rec.log(
            "plots/latency_us/compute",
            &rerun::Scalars::single(s.compute_ns as f64 / 1e3),
        )?;
        if s.round_trip_ns > 0 {
            rec.log(
                "plots/latency_us/round_trip",
                &rerun::Scalars::single(s.round_trip_ns as f64 / 1e3),
            )?;
        }
        if s.deadline_miss {
            rec.log(
                "events",
                &rerun::TextLog::new(format!(
                    "episode {}: deadline miss at step {}",
                    s.episode, s.step
                )),
            )?;
        }
        Ok(())
    }

    /// Logs the episode's whole trajectory and how it ended.
    pub fn episode_end(&mut self, episode: u64, how: &str) -> anyhow::Result<()> {
        if let Some(strips) = self.strips.remove(&episode) {
            self.rec.log(
                format!("world/trajectory/{episode}"),
                &rerun::LineStrips2D::new(strips),
            )?;
        }
        self.last_step.remove(&episode);
        self.event(&format!("episode {episode} ended: {how}"));
        Ok(())
    }

    /// A certificate's boxes as a static layer of the map, projected onto its first
    /// plane: `world/certificate/{verified,best_control,undecided,proven_infeasible,falsified}`, and the
    /// witnesses.
    pub fn certificate(
        &self,
        leaves: &[cbfd_core::certify::Leaf],
        witnesses: &[[f64; 2]],
    ) -> anyhow::Result<()> {
        use cbfd_core::certify::Verdict;
        let [a, b] = self.map.planes[0];
        for (verdict, name, colour) in [
            (
                Verdict::Verified,
                "verified",
                rerun::Color::from_unmultiplied_rgba(40, 170, 60, 70),
            ),
            (
                Verdict::BestControl,
                "best_control",
                rerun::Color::from_unmultiplied_rgba(40, 110, 220, 80),
            ),
            (
                Verdict::Undecided,
                "undecided",
                rerun::Color::from_unmultiplied_rgba(120, 120, 120, 70),
            ),
            (
                Verdict::ProvenInfeasible,
                "proven_infeasible",
                rerun::Color::from_unmultiplied_rgba(230, 140, 0, 120),
            ),
            (
                Verdict::Falsified,
                "falsified",
                rerun::Color::from_unmultiplied_rgba(210, 0, 0, 170),
            ),
        ] {
            let boxes: Vec<_> = leaves.iter().filter(|l| l.verdict == verdict).collect();
            if boxes.is_empty() {
                continue;
            }
            self.rec.log_static(
                format!("world/certificate/{name}"),
                &rerun::Boxes2D::from_mins_and_sizes(
                    boxes.iter().map(|l| [l.lower[a] as f32, l.lower[b] as f32]),
                    boxes.iter().map(|l| {
                        [
                            (l.upper[a] - l.lower[a]) as f32,
                            (l.upper[b] - l.lower[b]) as f32,
                        ]
                    }),
                )
                .with_colors([colour]),
            )?;
        }
        if !witnesses.is_empty() {
            self.rec.log_static(
                "world/certificate/witnesses",
                &rerun::Points2D::new(witnesses.iter().map(|p| [p[0] as f32, p[1] as f32]))
                    .with_radii([0.05])
                    .with_colors([rerun::Color::from_rgb(120, 0, 0)]),
            )?;
        }
        Ok(())
    }

    /// DAgger's per-iteration metrics, on the `dagger_network` timeline.
    pub fn dagger(&self, r: &IterationReport) -> anyhow::Result<()> {
        self.dagger_values(
            r.network as u64,
            &[
                ("beta", r.beta),
                ("dataset_size", r.dataset_size as f64),
                ("train_loss", r.train_loss),
                ("val_loss", r.val_loss),
                ("reach_rate", r.validation.reach_rate()),
                ("collisions", r.validation.collisions as f64),
                ("imitation_rmse", r.validation.imitation_rmse),
            ],
        )
    }

    pub fn dagger_values(&self, network: u64, values: &[(&str, f64)]) -> anyhow::Result<()> {
        let rec = &self.rec;
        rec.set_time_sequence("dagger_network", network as i64);
        for (name, v) in values {
            rec.log(format!("dagger/{name}"), &rerun::Scalars::single(*v))?;
        }
        rec.log(
            "events",
            &rerun::TextLog::new(format!("DAgger: network {network} trained and validated")),
        )?;
        Ok(())
    }

    /// Writes everything out (a file's footer included).
    pub fn finish(self) -> anyhow::Result<()> {
        if self.dropped > 0 {
            self.event(&format!(
                "{} telemetry steps were dropped (the recorder fell behind)",
                self.dropped
            ));
        }
        self.rec
            .flush_blocking()
            .context("flushing the recording")?;
        drop(self.rec);
        Ok(())
    }
}

/// `cbfd record`: subscribes to the plant's telemetry and episodes of an instance and
/// logs them until SIGINT/SIGTERM. It only reads; the plant never waits for it.
pub fn run_process(
    sc: Arc<Model>,
    instance: &str,
    sink: &Sink,
    every: u64,
) -> anyhow::Result<(u64, u64)> {
    use cbfd_daemon::services::{self, topic, Instance, Sub};
    use cbfd_daemon::signals;
    use cbfd_daemon::wire::*;
    signals::install();
    let inst = Instance::new(instance)?;
    let node = inst.node("record")?;
    let telemetry: Sub<TelemetryMsg> = services::subscriber(&inst, &node, topic::TELEMETRY)?;
    let episodes: Sub<EpisodeMsg> = services::subscriber(&inst, &node, topic::EPISODES)?;
    let progress: Sub<DaggerProgress> = services::subscriber(&inst, &node, topic::DAGGER_PROGRESS)?;
    let mut r = Recorder::with_decimation(sc.clone(), sink, every)?;
    eprintln!("[record] instance `{instance}`, recording");
    let (n, m, l) = (sc.system.n(), sc.system.m(), sc.system.l());
    loop {
        // Read the flag first: after a stop, one more pass drains what was sent.
        let stop = signals::stop_requested();
        let mut any = false;
        while let Ok(Some(t)) = telemetry.receive() {
            any = true;
            let t = *t;
            r.step(&StepView {
                episode: t.episode,
                step: t.step,
                t: t.t,
                x: &t.x[..n],
                u: &t.u[..m],
                expert_u: (t.has_expert == 1).then_some(&t.expert_u[..m]),
                w: &t.w[..l],
                compute_ns: t.compute_ns,
                round_trip_ns: t.round_trip_ns,
                deadline_miss: t.flags & flags::DEADLINE_MISS != 0,
            })?;
        }
        while let Ok(Some(p)) = progress.receive() {
            any = true;
            r.dagger_values(
                p.network,
                &[
                    ("beta", p.beta),
                    ("dataset_size", p.dataset_size as f64),
                    ("train_loss", p.train_loss),
                    ("val_loss", p.val_loss),
                    ("reach_rate", p.reach_rate),
                    ("collisions", p.collisions as f64),
                    ("imitation_rmse", p.imitation_rmse),
                ],
            )?;
        }
        while let Ok(Some(e)) = episodes.receive() {
            any = true;
            if let Some(end) = end_from_code(e.end) {
                r.episode_end(
                    e.episode,
                    &format!(
                        "{end:?} after {} steps, min h {:.4}, {} deadline misses",
                        e.steps, e.min_h, e.deadline_misses
                    ),
                )?;
            }
        }
        if stop {
            break;
        }
        if !any {
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
    }
    let (steps, dropped) = (r.steps, r.dropped);
    eprintln!("[record] {steps} steps recorded, {dropped} dropped");
    let finished = r.finish();
    drop((telemetry, episodes, progress));
    drop(node);
    finished.map(|()| (steps, dropped))
}

/// Parses `--out FILE | --spawn | --connect ADDR` into a sink.
pub fn sink_from(
    out: Option<PathBuf>,
    spawn: bool,
    connect: Option<String>,
    no_footer: bool,
) -> anyhow::Result<Sink> {
    if no_footer && (spawn || connect.is_some()) {
        anyhow::bail!("argument `--no-footer`: only for a file (--out)");
    }
    match (out, spawn, connect) {
        (Some(p), false, None) if no_footer => Ok(Sink::Stream(p)),
        (Some(p), false, None) => Ok(Sink::File(p)),
        (None, true, None) => Ok(Sink::Spawn),
        (None, false, Some(a)) => Ok(Sink::Connect(a)),
        (None, false, None) => Ok(Sink::File(PathBuf::from("runs").join(format!(
            "record-{}.rrd",
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0)
        )))),
        _ => anyhow::bail!("give one of --out FILE, --spawn, --connect ADDR"),
    }
}
