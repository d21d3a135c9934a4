//! `cbfd dagger`: Algorithm 1 as a client. By default it drives the daemon (a
//! lockstep `cbfd up` under the instance, started here when none runs): the
//! controller runs the `mix` policy with beta and the weights pushed for each
//! iteration, and the expert's labels come back in telemetry. `--inproc` runs the
//! same algorithm on parallel in-process rollouts.

use crate::files::write_atomic;
use crate::table::markdown;
use crate::weights;
use anyhow::Context;
use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::limits::*;
use cbfd_core::nn::Mlp;
use cbfd_core::policy::PolicyKind;
use cbfd_core::scenario::Select;
use cbfd_core::Scenario;
use cbfd_daemon::children::{
    ChildSpec, CommonSpec, ControllerSpec, PlantRunSpec, RecordSpec, UpSpec,
};
use cbfd_daemon::plant::Clock;
use cbfd_daemon::rt::RtOptions;
use cbfd_daemon::services::{self, topic, Instance, Pub, Sub};
use cbfd_daemon::wire::*;
use cbfd_learn::dagger::{
    self, DaggerState, Env, InProcessEnv, IterationReport, Labels, Observer, Rollouts,
};
use cbfd_learn::train::Dataset;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

pub struct DaggerOptions {
    pub config: PathBuf,
    pub out: PathBuf,
    pub inproc: bool,
    pub resume: bool,
    pub instance: String,
    /// Override of the scenario's iteration count.
    pub iterations: Option<usize>,
    /// Override `dagger.falsify_budget`.
    pub falsify: Option<usize>,
    /// Override `dagger.certify_boxes`.
    pub certify: Option<usize>,
    pub quiet: bool,
    /// A Rerun recording: through the daemon's recorder (trajectories of every
    /// iteration and the metrics), or in process (the metrics).
    pub record: Option<PathBuf>,
    /// Plant processes the daemon's rollouts are spread over.
    pub plants: usize,
    /// Controller processes serving them.
    pub controllers: usize,
}

/// Files of a run folder.
pub fn iteration_path(dir: &Path, network: usize) -> PathBuf {
    dir.join(format!("pi_hat_{network:02}.safetensors"))
}

struct FileObserver {
    dir: PathBuf,
    select: Select,
    bar: ProgressBar,
    started: Instant,
    /// In-process runs log their metrics here.
    recorder: Option<crate::record::Recorder>,
    /// Daemon runs publish them for the recorder process.
    progress: Option<(services::IpcNode, Pub<DaggerProgress>)>,
}

impl Observer for FileObserver {
    fn on_network(&mut self, state: &DaggerState, mlp: &Mlp) -> cbfd_core::Result<()> {
        let io = |e: anyhow::Error| cbfd_core::Error::Training(format!("{e:#}"));
        let r = state.reports.last().expect("a report per network");
        weights::save(&iteration_path(&self.dir, r.network), mlp).map_err(io)?;
        write_atomic(
            &self.dir.join("dataset.safetensors"),
            &state.dataset.to_safetensors()?,
        )
        .map_err(io)?;
        // X0^s grows with the falsifier's counterexamples; --resume needs all of it.
        write_atomic(
            &self.dir.join("initial_states.json"),
            serde_json::to_string(&state.x0s)
                .unwrap_or_default()
                .as_bytes(),
        )
        .map_err(io)?;
        write_atomic(
            &self.dir.join("iterations.json"),
            serde_json::to_string_pretty(&state.reports)
                .unwrap_or_default()
                .as_bytes(),
        )
        .map_err(io)?;
        write_atomic(
            &self.dir.join("iterations.md"),
            table(&state.reports, self.select).as_bytes(),
        )
        .map_err(io)?;
        if let Some(b) = dagger::best(&state.reports, self.select) {
            let best = &state.reports[b];
            let src = iteration_path(&self.dir, best.network);
            let bytes = std::fs::read(&src).map_err(|e| io(e.into()))?;
            write_atomic(&self.dir.join("best.safetensors"), &bytes).map_err(io)?;
        }
        if let Some(rec) = &self.recorder {
            rec.dagger(r).map_err(io)?;
        }
        if let Some((_, p)) = &self.progress {
            let _ = services::send(
                p,
                DaggerProgress {
                    seq: r.network as u64,
                    stamp_ns: now_ns(),
                    network: r.network as u64,
                    dataset_size: r.dataset_size as u64,
                    collisions: r.validation.collisions as u64,
                    beta: r.beta,
                    train_loss: r.train_loss,
                    val_loss: r.val_loss,
                    reach_rate: r.validation.reach_rate(),
                    imitation_rmse: r.validation.imitation_rmse,
                },
            );
        }
        self.bar.inc(1);
        self.bar.println(format!(
            "pi^_{:<2} beta {:.4}  D {:>7}  val loss {:.2e}  reached {}/{}  collisions {}  rmse {:.4}  ({:.1} s)",
            r.network,
            r.beta,
            r.dataset_size,
            r.val_loss,
            r.validation.reached,
            r.validation.episodes,
            r.validation.collisions,
            r.validation.imitation_rmse,
            self.started.elapsed().as_secs_f64()
        ));
        Ok(())
    }
    fn on_stage(&mut self, message: &str) {
        self.bar.set_message(message.to_string());
    }
    fn on_epoch(&mut self, epoch: usize, train: f64, val: f64) {
        self.bar
            .set_message(format!("epoch {epoch}: train {train:.3e} val {val:.3e}"));
    }
}

/// The per-iteration table.
pub fn table(reports: &[IterationReport], select: Select) -> String {
    let best = dagger::best(reports, select);
    let rows: Vec<Vec<String>> = reports
        .iter()
        .enumerate()
        .map(|(k, r)| {
            vec![
                format!(
                    "{}{}",
                    r.network,
                    if Some(k) == best { " (best)" } else { "" }
                ),
                format!("{:.4}", r.beta),
                r.dataset_size.to_string(),
                r.epochs.to_string(),
                format!("{:.3e}", r.val_loss),
                format!("{}/{}", r.validation.reached, r.validation.episodes),
                r.validation.collisions.to_string(),
                format!("{:.4}", r.validation.min_h),
                format!("{:.4}", r.validation.imitation_rmse),
                r.falsified_min_h.map_or("-".into(), |h| {
                    format!("{h:.4} (+{})", r.counterexample_samples)
                }),
                r.certified.map_or("-".into(), |c| {
                    format!("{:.1}% (+{})", 100.0 * c, r.witness_samples)
                }),
                format!("{:.1}", r.rollouts_s),
                format!("{:.1}", r.wall_s),
            ]
        })
        .collect();
    markdown(
        &[
            "pi^_i",
            "beta of its data",
            "\\|D\\|",
            "epochs",
            "val loss",
            "reached",
            "collisions",
            "min h",
            "imitation RMSE",
            "falsified min h (+samples)",
            "certified (+witnesses)",
            "rollouts [s]",
            "wall [s]",
        ],
        &rows,
    )
}

/// Runs (or resumes) DAgger; returns the final reports.
pub fn run(opts: &DaggerOptions) -> anyhow::Result<Vec<IterationReport>> {
    let mut sc = Scenario::from_file(&opts.config)?;
    if let Some(n) = opts.iterations {
        if n == 0 {
            anyhow::bail!("argument `--iterations`: must be >= 1");
        }
        sc.run.dagger.iterations = n;
    }
    if let Some(b) = opts.falsify {
        if b == 1 {
            anyhow::bail!("argument `--falsify`: must be 0 (off) or >= 2");
        }
        sc.run.dagger.falsify_budget = b;
    }
    if let Some(b) = opts.certify {
        sc.run.dagger.certify_boxes = b;
    }
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let resume = if opts.resume {
        Some(load_state(&opts.out, &sc)?)
    } else {
        None
    };
    let done = resume.as_ref().map_or(0, |s| s.reports.len());
    let total = sc.run.dagger.iterations as u64 + 1;
    let bar = if opts.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} networks  {elapsed}  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(done as u64);
    let mut obs = FileObserver {
        dir: opts.out.clone(),
        select: sc.run.dagger.select,
        bar: bar.clone(),
        started: Instant::now(),
        recorder: None,
        progress: None,
    };
    let state = if opts.inproc {
        if let Some(f) = &opts.record {
            obs.recorder = Some(crate::record::Recorder::new(
                sc.model.clone(),
                &crate::record::Sink::File(f.clone()),
            )?);
        }
        let mut env = InProcessEnv::new(&sc)?;
        let st = dagger::run(&sc, &mut env, resume, &mut obs)?;
        if let Some(r) = obs.recorder.take() {
            r.finish()?;
        }
        st
    } else {
        cbfd_daemon::children::check_counts(opts.plants, opts.controllers, opts.record.is_some())?;
        let mut env = DaemonEnv::connect(
            &sc,
            &opts.config,
            &opts.instance,
            &opts.out,
            opts.record.as_deref(),
            opts.plants,
            opts.controllers,
        )?;
        if opts.record.is_some() {
            let node = env.inst.node("dagger-progress")?;
            let p = services::publisher(&env.inst, &node, topic::DAGGER_PROGRESS)?;
            obs.progress = Some((node, p));
        }
        let r = dagger::run(&sc, &mut env, resume, &mut obs);
        obs.progress = None;
        env.shutdown();
        drop(env);
        r?
    };
    bar.finish_and_clear();
    Ok(state.reports)
}

/// Rebuilds the state of a stopped run from its folder.
pub fn load_state(dir: &Path, sc: &Scenario) -> anyhow::Result<DaggerState> {
    let reports: Vec<IterationReport> = serde_json::from_slice(
        &std::fs::read(dir.join("iterations.json"))
            .with_context(|| format!("--resume: no iterations.json in {}", dir.display()))?,
    )
    .context("--resume: iterations.json")?;
    let dataset = Dataset::from_safetensors(&std::fs::read(dir.join("dataset.safetensors"))?)
        .context("--resume: dataset.safetensors")?;
    let latest = match reports.last() {
        Some(r) => Some(weights::load(&iteration_path(dir, r.network), &sc.model)?),
        None => None,
    };
    if reports.len() > sc.run.dagger.iterations + 1 {
        anyhow::bail!("--resume: the run already has {} networks", reports.len());
    }
    let x0s = match std::fs::read(dir.join("initial_states.json")) {
        Ok(bytes) => {
            let x0s: Vec<Vec<f64>> =
                serde_json::from_slice(&bytes).context("--resume: initial_states.json")?;
            for x0 in &x0s {
                sc.model
                    .check_state("state", x0)
                    .context("--resume: initial_states.json")?;
            }
            x0s
        }
        // A run folder without the file: X0^s is the scenario's sample.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let cfg = &sc.run.dagger;
            sc.model.sample_initial_states(cfg.initial_states, cfg.seed)
        }
        Err(e) => return Err(e).context("--resume: initial_states.json"),
    };
    Ok(DaggerState {
        x0s,
        dataset,
        latest,
        reports,
    })
}

/// A `cbfd up` this client started: stopped by its id when dropped, on every path.
struct StartedDaemon(Option<Child>);

impl Drop for StartedDaemon {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            // `up` stops its own children first: give it their grace and its own.
            cbfd_daemon::children::terminate(&mut [&mut c], Duration::from_secs(5));
        }
    }
}

/// Rollouts through the running daemon: each episode is a strict lockstep episode
/// of the plant (every step waits for its control, no fallback), seeded and timed
/// as [`Rollouts`] says, with the controller running `mix`. So the data are those
/// of [`InProcessEnv`], number for number; an episode whose telemetry did not all
/// arrive is run again (it is the same function of its seed), and one that missed a
/// step fails the run.
struct DaemonEnv {
    rollouts: Rollouts,
    inst: Instance,
    // Owns the ports above.
    _node: services::IpcNode,
    /// Each plant's commands and telemetry.
    plants: Vec<PlantPorts>,
    ctrl_cmd: Pub<ControllerCommand>,
    ctrl_status: Sub<ControllerStatus>,
    /// Every plant announces its episodes here, and raises `episode_event` after.
    episodes: Sub<EpisodeMsg>,
    episode_event: services::IpcListener,
    /// Each controller's state event (a swap command wakes them).
    state_events: Vec<services::IpcNotifier>,
    started: StartedDaemon,
    dir: PathBuf,
    seq: u64,
    episode: u64,
    disturbance_code: u32,
    constant_w: [f64; MAX_DISTURBANCES],
}

/// Tries of one episode whose telemetry was incomplete, before the run fails.
const EPISODE_TRIES: usize = 3;

struct PlantPorts {
    cmd: Pub<PlantCommand>,
    /// Wakes the plant for the command.
    cmd_event: services::IpcNotifier,
    telemetry: Sub<TelemetryMsg>,
}

/// An episode running on a plant.
struct Running {
    index: usize,
    tries: usize,
    arrivals: Arrivals,
}

impl DaemonEnv {
    fn connect(
        sc: &Scenario,
        config: &Path,
        instance: &str,
        dir: &Path,
        record: Option<&Path>,
        plants: usize,
        controllers: usize,
    ) -> anyhow::Result<Self> {
        let rollouts = Rollouts::new(sc)?;
        let l = sc.model.system.l();
        let mut constant_w = [0.0; MAX_DISTURBANCES];
        let disturbance_code = match &rollouts.disturbance {
            DisturbanceSpec::None => disturbance_code::NONE,
            DisturbanceSpec::Random => disturbance_code::RANDOM,
            DisturbanceSpec::Worst => disturbance_code::WORST,
            DisturbanceSpec::Constant(v) => {
                for (k, w) in constant_w.iter_mut().enumerate().take(l) {
                    *w = if v.len() == 1 { v[0] } else { v[k] };
                }
                disturbance_code::CONSTANT
            }
            DisturbanceSpec::Knots { .. } => anyhow::bail!(
                "dagger.disturbance: knots signals do not fit on the wire; use --inproc"
            ),
        };
        let inst = Instance::new(instance)?;
        let mut started = StartedDaemon(None);
        let node = inst.node("dagger")?;
        // Serving means: every plant takes commands and the controller takes swaps.
        let serving = |node: &services::IpcNode| -> anyhow::Result<bool> {
            let mut plants_serving = true;
            for k in 0..plants {
                plants_serving &= services::subscriber_count::<PlantCommand>(
                    &inst,
                    node,
                    &topic::of_plant(topic::PLANT_COMMAND, k),
                )? > 0;
            }
            Ok(plants_serving
                && services::subscriber_count::<ControllerCommand>(
                    &inst,
                    node,
                    topic::CONTROLLER_COMMAND,
                )? >= controllers)
        };
        if !serving(&node)? {
            let up = ChildSpec::Up(
                CommonSpec {
                    config: config.to_path_buf(),
                    instance: instance.to_string(),
                },
                UpSpec {
                    plants,
                    controllers,
                    controller: ControllerSpec {
                        index: 0,
                        policy: PolicyKind::Mix,
                        weights: None,
                        certificate: None,
                        spin: false,
                        realtime: RtOptions::default(),
                    },
                    run: PlantRunSpec {
                        clock: Clock::Lockstep,
                        episodes: None,
                        seed: 1,
                        disturbance: rollouts.disturbance.clone(),
                        rate_hz: None,
                        // Each reset asks for a strict episode anyway.
                        strict: true,
                    },
                    spin: false,
                    // Every rollout step is kept in the trajectories; plots at 10 Hz.
                    record: record.map(|f| RecordSpec {
                        target: cbfd_daemon::children::RecordTarget::File(f.to_path_buf()),
                        every: 10,
                        no_footer: false,
                    }),
                    json: false,
                },
            );
            let child = up
                .spawn(Stdio::null(), true)
                .context("starting `cbfd up` for DAgger")?;
            // From here on, any early return stops it.
            started = StartedDaemon(Some(child));
            let t0 = Instant::now();
            while !serving(&node).unwrap_or(false) {
                if t0.elapsed() > Duration::from_secs(20) {
                    anyhow::bail!("the daemon did not come up under instance `{instance}`");
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        let plants = (0..plants)
            .map(|k| -> anyhow::Result<PlantPorts> {
                Ok(PlantPorts {
                    cmd: services::publisher(
                        &inst,
                        &node,
                        &topic::of_plant(topic::PLANT_COMMAND, k),
                    )?,
                    cmd_event: services::notifier(
                        &inst,
                        &node,
                        &topic::of_plant(topic::PLANT_COMMAND_EVENT, k),
                    )?,
                    telemetry: services::subscriber(
                        &inst,
                        &node,
                        &topic::of_plant(topic::TELEMETRY, k),
                    )?,
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let env = DaemonEnv {
            plants,
            ctrl_cmd: services::publisher(&inst, &node, topic::CONTROLLER_COMMAND)?,
            ctrl_status: services::subscriber(&inst, &node, topic::CONTROLLER_STATUS)?,
            episodes: services::subscriber(&inst, &node, topic::EPISODES)?,
            episode_event: services::listener(&inst, &node, topic::EPISODE_EVENT)?,
            state_events: (0..controllers)
                .map(|j| {
                    services::notifier(&inst, &node, &topic::of_controller(topic::STATE_EVENT, j))
                })
                .collect::<anyhow::Result<_>>()?,
            rollouts,
            inst,
            _node: node,
            started,
            dir: dir.to_path_buf(),
            seq: 0,
            episode: 1_000_000 + std::process::id() as u64 * 1000,
            disturbance_code,
            constant_w,
        };
        Ok(env)
    }

    fn set_policy(&mut self, beta: f64, nn: Option<Arc<Mlp>>) -> anyhow::Result<()> {
        let path = match &nn {
            Some(m) => {
                let p = self.dir.join("pushed.safetensors");
                weights::save(&p, m)?;
                Some(p.canonicalize()?.display().to_string())
            }
            None => None,
        };
        self.seq += 1;
        let seq = self.seq;
        services::send(
            &self.ctrl_cmd,
            ControllerCommand::set_policy(seq, PolicyKind::Mix, beta, path.as_deref()),
        )?;
        // Every controller confirms.
        let mut confirmed = vec![false; self.state_events.len()];
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(10) {
            for e in &self.state_events {
                let _ = e.notify();
            }
            while let Ok(Some(s)) = self.ctrl_status.receive() {
                if s.command_seq == seq {
                    let msg =
                        String::from_utf8_lossy(&s.message[..s.message_len as usize]).into_owned();
                    if s.ok != 1 {
                        anyhow::bail!("controller {} refused the policy: {msg}", s.controller);
                    }
                    if let Some(c) = confirmed.get_mut(s.controller as usize) {
                        *c = true;
                    }
                }
            }
            if confirmed.iter().all(|c| *c) {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        anyhow::bail!("a controller did not confirm the policy swap")
    }

    fn shutdown(&mut self) {
        drop(std::mem::replace(&mut self.started, StartedDaemon(None)));
        self.inst.remove_stale_resources();
    }

    /// Starts a strict episode of state `index` on plant `k`.
    fn start(
        &mut self,
        k: usize,
        iteration: usize,
        index: usize,
        x0: &[f64],
        tries: usize,
    ) -> anyhow::Result<Running> {
        let model = self.rollouts.model.clone();
        let (n, m) = (model.system.n(), model.system.m());
        let plant = &self.plants[k];
        while plant.telemetry.receive().ok().flatten().is_some() {}
        self.episode += 1;
        self.seq += 1;
        let mut cmd = PlantCommand {
            seq: self.seq,
            stamp_ns: now_ns(),
            kind: plant_command::RESET,
            has_x0: 1,
            episode: self.episode,
            seed: self.rollouts.episode_seed(iteration, index),
            horizon: self.rollouts.horizon as u64,
            disturbance: self.disturbance_code,
            strict: 1,
            constant_w: self.constant_w,
            x0: [0.0; MAX_STATES],
        };
        cmd.x0[..n].copy_from_slice(x0);
        services::send(&plant.cmd, cmd)?;
        let _ = plant.cmd_event.notify();
        Ok(Running {
            index,
            tries,
            arrivals: Arrivals {
                episode: self.episode,
                next_step: 0,
                complete: true,
                labels: Labels::new(&model, self.rollouts.subsample),
                n,
                m,
            },
        })
    }

    /// Every state of `x0s` as a strict episode, spread over the plants (each plant
    /// one episode at a time); the labelled states in the order of `x0s`, whatever the
    /// order the episodes ended in. An episode whose telemetry was lost runs again.
    fn episodes(&mut self, iteration: usize, x0s: &[Vec<f64>]) -> anyhow::Result<Dataset> {
        let model = self.rollouts.model.clone();
        let mut results: Vec<Option<Dataset>> = vec![None; x0s.len()];
        let mut queue: std::collections::VecDeque<(usize, usize)> =
            (0..x0s.len()).map(|i| (i, 1)).collect();
        let mut running: Vec<Option<Running>> = (0..self.plants.len()).map(|_| None).collect();
        while self.episodes.receive().ok().flatten().is_some() {}
        let mut last_progress = Instant::now();
        loop {
            for k in 0..running.len() {
                if running[k].is_none() {
                    if let Some((i, tries)) = queue.pop_front() {
                        running[k] = Some(self.start(k, iteration, i, &x0s[i], tries)?);
                    }
                }
            }
            if running.iter().all(Option::is_none) {
                break;
            }
            let mut got = false;
            for (k, r) in running.iter_mut().enumerate() {
                if let Some(r) = r {
                    got |= r.arrivals.drain(&self.plants[k].telemetry);
                }
            }
            while let Ok(Some(e)) = self.episodes.receive() {
                got = true;
                let Some(k) = running
                    .iter()
                    .position(|r| r.as_ref().is_some_and(|r| r.arrivals.episode == e.episode))
                else {
                    continue;
                };
                if e.end == 0 {
                    continue;
                }
                let mut r = running[k].take().expect("found above");
                if e.deadline_misses > 0 || e.refused_steps > 0 {
                    anyhow::bail!(
                        "episode {} (iteration {iteration}, state {}): {} steps without a \
                         well-formed control from the controller",
                        e.episode,
                        r.index,
                        e.deadline_misses.max(e.refused_steps)
                    );
                }
                // Every step's telemetry was sent before the end: what is missing
                // now was lost (a full buffer); take what is still in flight.
                r.arrivals.drain(&self.plants[k].telemetry);
                if r.arrivals.complete && r.arrivals.next_step == e.steps {
                    results[r.index] = Some(r.arrivals.labels.data);
                } else if r.tries < EPISODE_TRIES {
                    eprintln!(
                        "[dagger] episode {}: telemetry lost; running it again",
                        e.episode
                    );
                    queue.push_front((r.index, r.tries + 1));
                } else {
                    anyhow::bail!(
                        "the telemetry of state {} of iteration {iteration} was lost {EPISODE_TRIES} times",
                        r.index
                    );
                }
            }
            if got {
                last_progress = Instant::now();
            } else {
                if last_progress.elapsed() > Duration::from_secs(600) {
                    anyhow::bail!("no plant made progress within 600 s");
                }
                // Sleeps until a plant ends an episode; the timeout drains the
                // telemetry of long episodes before their buffer (8192 steps) fills.
                let _ = self
                    .episode_event
                    .timed_wait(|_| {}, Duration::from_millis(5));
            }
        }
        let mut data = Dataset::new(model.system.n(), model.system.m());
        for part in results.into_iter().flatten() {
            data.extend(&part);
        }
        Ok(data)
    }
}

/// The labelled steps of one daemon episode as they arrive in telemetry.
struct Arrivals {
    episode: u64,
    next_step: u64,
    /// No step missing or unlabelled so far.
    complete: bool,
    labels: Labels,
    n: usize,
    m: usize,
}

impl Arrivals {
    /// Takes every sample waiting; whether any was.
    fn drain(&mut self, telemetry: &Sub<TelemetryMsg>) -> bool {
        let mut got = false;
        while let Ok(Some(t)) = telemetry.receive() {
            got = true;
            if t.episode != self.episode {
                continue;
            }
            self.complete &= t.step == self.next_step && t.has_expert == 1;
            self.next_step = t.step + 1;
            self.labels.push(&t.x[..self.n], &t.expert_u[..self.m]);
        }
        got
    }
}

impl Env for DaemonEnv {
    fn rollouts(
        &mut self,
        iteration: usize,
        x0s: &[Vec<f64>],
        beta: f64,
        nn: Option<Arc<Mlp>>,
    ) -> cbfd_core::Result<Dataset> {
        let err = |e: anyhow::Error| cbfd_core::Error::Training(format!("daemon: {e:#}"));
        self.set_policy(beta, nn).map_err(err)?;
        self.episodes(iteration, x0s).map_err(err)
    }
}

/// `cbfd dagger`: runs (or resumes) DAgger and prints its table and best network, or
/// the reports as JSON.
pub fn command(opts: &DaggerOptions, json: bool) -> anyhow::Result<()> {
    let t0 = std::time::Instant::now();
    let select = crate::load_scenario(&opts.config)?.run.dagger.select;
    let reports = run(opts)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
    } else {
        print!("{}", table(&reports, select));
        println!(
            "best network: {} ({:.1} s)",
            opts.out.join("best.safetensors").display(),
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
