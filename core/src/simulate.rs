//! The one stepper (used by `cbfd simulate`, DAgger rollouts and the plant) and the
//! Monte-Carlo runner.

use crate::disturbance::{Disturbance, DisturbanceSpec};
use crate::error::Result;
use crate::limits::*;
use crate::model::Model;
use crate::policy::{Control, Policy};
use crate::qp::QpStatus;
use crate::shard::{episode_seed, Shard};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::ops::ControlFlow;

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeEnd {
    Goal,
    Collision,
    Horizon,
}

/// One step as it happened: the state before it and what was applied.
#[derive(Clone, Debug)]
pub struct StepRecord {
    pub step: usize,
    pub t: f64,
    pub x: [f64; MAX_STATES],
    pub u: [f64; MAX_INPUTS],
    pub w: [f64; MAX_DISTURBANCES],
    pub h_min: f64,
    pub control: Control,
    /// The expert's control at `x`, when the policy computed it (DAgger's label).
    pub label: Option<[f64; MAX_INPUTS]>,
    /// How the episode ended with this step, if it did.
    pub end: Option<EpisodeEnd>,
}

/// Steps one episode of the disturbed system: `w` from the generator, RK4 at `dt`,
/// the end at the goal, a collision (`h_i < 0`) or the horizon.
pub struct Stepper<'a> {
    model: ModelRef<'a>,
    horizon: usize,
    disturbance: Disturbance,
    x: [f64; MAX_STATES],
    step: usize,
    min_h: f64,
    end: Option<EpisodeEnd>,
}

/// The stepper's model: borrowed by the loops here, shared by a stepper that outlives
/// its caller's frame (the Python environment's).
enum ModelRef<'a> {
    Borrowed(&'a Model),
    Shared(std::sync::Arc<Model>),
}

impl std::ops::Deref for ModelRef<'_> {
    type Target = Model;
    fn deref(&self) -> &Model {
        match self {
            ModelRef::Borrowed(m) => m,
            ModelRef::Shared(m) => m,
        }
    }
}

impl Stepper<'static> {
    /// [`Stepper::new`] over a shared model: a stepper with no borrow.
    pub fn shared(
        model: std::sync::Arc<Model>,
        horizon: usize,
        disturbance: Disturbance,
        x0: &[f64],
    ) -> Self {
        Stepper::start(ModelRef::Shared(model), horizon, disturbance, x0)
    }
}

impl<'a> Stepper<'a> {
    /// An episode from `x0` of at most `horizon` steps.
    pub fn new(model: &'a Model, horizon: usize, disturbance: Disturbance, x0: &[f64]) -> Self {
        Stepper::start(ModelRef::Borrowed(model), horizon, disturbance, x0)
    }

    fn start(model: ModelRef<'a>, horizon: usize, disturbance: Disturbance, x0: &[f64]) -> Self {
        let mut x = [0.0; MAX_STATES];
        x[..x0.len()].copy_from_slice(x0);
        let mut s = Stepper {
            model,
            horizon,
            disturbance,
            x,
            step: 0,
            min_h: f64::INFINITY,
            end: None,
        };
        s.end = s.classify();
        s
    }

    pub fn state(&self) -> &[f64] {
        &self.x[..self.model.system.n()]
    }
    pub fn step_index(&self) -> usize {
        self.step
    }
    pub fn time(&self) -> f64 {
        self.step as f64 * self.model.dt
    }
    pub fn min_h(&self) -> f64 {
        self.min_h
    }
    pub fn end(&self) -> Option<EpisodeEnd> {
        self.end
    }

    /// Applies `u` (and `w`, if given, else the generator's) over one step.
    /// Returns the applied `w` and the episode's end, if this step ended it.
    pub fn advance(
        &mut self,
        u: &[f64],
        w: Option<&[f64; MAX_DISTURBANCES]>,
    ) -> ([f64; MAX_DISTURBANCES], Option<EpisodeEnd>) {
        let n = self.model.system.n();
        let w = match w {
            Some(w) => *w,
            None => {
                let x = &self.x[..n];
                let model = &*self.model;
                self.disturbance
                    .value(self.time(), || model.worst_disturbance(x, u))
            }
        };
        if self.end.is_some() {
            return (w, self.end);
        }
        self.model
            .system
            .rk4_step(&mut self.x[..n], u, &w, self.model.dt);
        self.step += 1;
        self.end = self.classify();
        (w, self.end)
    }

    fn classify(&mut self) -> Option<EpisodeEnd> {
        let x = &self.x[..self.model.system.n()];
        let (h, _) = self.model.min_h(x);
        self.min_h = self.min_h.min(h);
        if h < 0.0 {
            Some(EpisodeEnd::Collision)
        } else if self.model.goal.as_ref().is_some_and(|g| g.contains(x)) {
            Some(EpisodeEnd::Goal)
        } else if self.step >= self.horizon {
            Some(EpisodeEnd::Horizon)
        } else {
            None
        }
    }
}

/// How the controls of an episode were obtained, counted step by step.
#[derive(Clone, Copy, Debug, Default)]
pub struct ControlCounts {
    pub relaxed: usize,
    pub infeasible: usize,
    pub interventions: usize,
    pub filtered: usize,
}

impl ControlCounts {
    pub fn count(&mut self, c: &Control) {
        match c.status {
            QpStatus::Solved => {}
            QpStatus::Relaxed => self.relaxed += 1,
            QpStatus::Infeasible => self.infeasible += 1,
        }
        self.interventions += c.intervened as usize;
        self.filtered += c.filtered as usize;
    }
}

impl Stepper<'_> {
    /// The summary of the episode so far.
    pub fn summary(&self, counts: &ControlCounts) -> EpisodeSummary {
        EpisodeSummary {
            end: self.end.unwrap_or(EpisodeEnd::Horizon),
            steps: self.step,
            time: self.time(),
            min_h: self.min_h,
            infeasible_steps: counts.infeasible,
            relaxed_steps: counts.relaxed,
            interventions: counts.interventions,
            filtered_steps: counts.filtered,
        }
    }
}

/// What one episode did.
#[derive(Clone, Debug, Serialize)]
pub struct EpisodeSummary {
    pub end: EpisodeEnd,
    pub steps: usize,
    pub time: f64,
    pub min_h: f64,
    pub infeasible_steps: usize,
    pub relaxed_steps: usize,
    /// Steps where a shield replaced the network's control (`shielded` only).
    pub interventions: usize,
    /// Steps where the safety filter changed the nominal control, for every policy:
    /// the expert QP moved `u_ref`, or the shield moved the network's output.
    pub filtered_steps: usize,
}

/// Runs one episode of `policy` from `x0`; `on_step` sees every step.
pub fn run_episode(
    model: &Model,
    horizon: usize,
    policy: &mut dyn Policy,
    disturbance: Disturbance,
    x0: &[f64],
    mut on_step: impl FnMut(&StepRecord),
) -> EpisodeSummary {
    run_episode_while(model, horizon, policy, disturbance, x0, |r| {
        on_step(r);
        ControlFlow::Continue(())
    })
}

/// The episode loop, the one every runner uses (`simulate`, DAgger, the falsifier,
/// and the plant, whose policy is the controller process behind iceoryx2):
/// `policy` at the state, the step, `on_step`, until the episode ends or `on_step`
/// breaks (the summary then ends at the horizon).
pub fn run_episode_while(
    model: &Model,
    horizon: usize,
    policy: &mut dyn Policy,
    disturbance: Disturbance,
    x0: &[f64],
    mut on_step: impl FnMut(&StepRecord) -> ControlFlow<()>,
) -> EpisodeSummary {
    let (n, m) = (model.system.n(), model.system.m());
    let mut stepper = Stepper::new(model, horizon, disturbance, x0);
    let mut counts = ControlCounts::default();
    while stepper.end().is_none() {
        let mut u = [0.0; MAX_INPUTS];
        let mut x = [0.0; MAX_STATES];
        x[..n].copy_from_slice(stepper.state());
        let control = policy.control(&x[..n], &mut u[..m]);
        counts.count(&control);
        let (h_min, _) = model.min_h(&x[..n]);
        let (step, t) = (stepper.step_index(), stepper.time());
        let label = policy.expert_label();
        let (w, end) = stepper.advance(&u[..m], None);
        let record = StepRecord {
            step,
            t,
            x,
            u,
            w,
            h_min,
            control,
            label,
            end,
        };
        if on_step(&record).is_break() {
            break;
        }
    }
    stepper.summary(&counts)
}

/// The Monte-Carlo summary (the `cbfd simulate --json` object).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct Summary {
    pub policy: String,
    pub disturbance: String,
    pub seed: u64,
    pub episodes: usize,
    pub reached: usize,
    pub collisions: usize,
    pub timeouts: usize,
    pub min_h: f64,
    pub infeasible_steps: usize,
    pub relaxed_steps: usize,
    /// Steps where a shield replaced the network's control (`shielded` only).
    pub interventions: usize,
    /// Steps where the safety filter changed the nominal control (every policy).
    pub filtered_steps: usize,
    pub steps: usize,
    /// Mean over the episodes that reached the goal, in seconds (null when none did).
    pub mean_time_to_goal: Option<f64>,
}

impl Summary {
    pub fn from_episodes(
        policy: &str,
        disturbance: &DisturbanceSpec,
        seed: u64,
        dt: f64,
        eps: &[EpisodeSummary],
    ) -> Summary {
        let mut tally = Tally::default();
        for e in eps {
            tally.add(e);
        }
        Summary::from_tally(policy, &disturbance.to_string(), seed, dt, &tally)
    }

    /// The summary of a tally (of one run, or merged from its shards: the same bits).
    pub fn from_tally(policy: &str, disturbance: &str, seed: u64, dt: f64, t: &Tally) -> Summary {
        Summary {
            policy: policy.to_string(),
            disturbance: disturbance.to_string(),
            seed,
            episodes: t.episodes,
            reached: t.reached,
            collisions: t.collisions,
            timeouts: t.timeouts,
            min_h: t.min_h.unwrap_or(f64::INFINITY),
            infeasible_steps: t.infeasible_steps,
            relaxed_steps: t.relaxed_steps,
            interventions: t.interventions,
            filtered_steps: t.filtered_steps,
            steps: t.steps,
            // Integer steps, so the mean does not depend on the order episodes are added.
            mean_time_to_goal: (t.reached > 0).then(|| t.goal_steps as f64 * dt / t.reached as f64),
        }
    }
}

/// What a Monte-Carlo counts, in a form that merges exactly: integer counts and sums,
/// and a minimum. Shards of a run merged in any order give the run's own tally.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Tally {
    pub episodes: usize,
    pub reached: usize,
    pub collisions: usize,
    pub timeouts: usize,
    /// `None` before the first episode.
    pub min_h: Option<f64>,
    pub infeasible_steps: usize,
    pub relaxed_steps: usize,
    pub interventions: usize,
    pub filtered_steps: usize,
    pub steps: usize,
    /// Steps of the episodes that reached the goal.
    pub goal_steps: usize,
}

impl Tally {
    pub fn add(&mut self, e: &EpisodeSummary) {
        self.merge(&Tally {
            episodes: 1,
            reached: (e.end == EpisodeEnd::Goal) as usize,
            collisions: (e.end == EpisodeEnd::Collision) as usize,
            timeouts: (e.end == EpisodeEnd::Horizon) as usize,
            min_h: Some(e.min_h),
            infeasible_steps: e.infeasible_steps,
            relaxed_steps: e.relaxed_steps,
            interventions: e.interventions,
            filtered_steps: e.filtered_steps,
            steps: e.steps,
            goal_steps: if e.end == EpisodeEnd::Goal {
                e.steps
            } else {
                0
            },
        });
    }

    pub fn merge(&mut self, o: &Tally) {
        self.episodes += o.episodes;
        self.reached += o.reached;
        self.collisions += o.collisions;
        self.timeouts += o.timeouts;
        self.min_h = match (self.min_h, o.min_h) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        self.infeasible_steps += o.infeasible_steps;
        self.relaxed_steps += o.relaxed_steps;
        self.interventions += o.interventions;
        self.filtered_steps += o.filtered_steps;
        self.steps += o.steps;
        self.goal_steps += o.goal_steps;
    }
}

/// Runs `episodes` episodes from initial states sampled with `seed`, in parallel;
/// `make_policy` builds one policy per worker.
pub fn simulate<P: Policy>(
    model: &Model,
    horizon: usize,
    make_policy: impl Fn() -> Result<P> + Sync,
    policy_name: &str,
    spec: &DisturbanceSpec,
    episodes: usize,
    seed: u64,
) -> Result<Summary> {
    let tally = simulate_shard(
        model,
        horizon,
        make_policy,
        spec,
        episodes,
        seed,
        Shard::WHOLE,
    )?;
    Ok(Summary::from_tally(
        policy_name,
        &spec.to_string(),
        seed,
        model.dt,
        &tally,
    ))
}

/// [`simulate`]'s episodes of one shard, as a tally to merge with the others'.
pub fn simulate_shard<P: Policy>(
    model: &Model,
    horizon: usize,
    make_policy: impl Fn() -> Result<P> + Sync,
    spec: &DisturbanceSpec,
    episodes: usize,
    seed: u64,
    shard: Shard,
) -> Result<Tally> {
    // Every shard draws all the initial states, so episode `i` starts where it does in
    // the whole run; it flies only its own.
    let x0s: Vec<(usize, Vec<f64>)> = model
        .sample_initial_states(episodes, seed)
        .into_iter()
        .enumerate()
        .filter(|(i, _)| shard.holds(*i))
        .collect();
    // Validate the disturbance once, up front, so workers cannot fail on it.
    Disturbance::new(spec, &model.system, 0)?;
    make_policy()?;
    let eps: Vec<EpisodeSummary> = x0s
        .par_iter()
        .map_init(
            || make_policy().expect("validated above"),
            |policy, (i, x0)| {
                let d = Disturbance::new(spec, &model.system, episode_seed(seed, *i))
                    .expect("validated above");
                run_episode(model, horizon, policy, d, x0, |_| {})
            },
        )
        .collect();
    let mut tally = Tally::default();
    for e in &eps {
        tally.add(e);
    }
    Ok(tally)
}

/// The header of a trajectory trace (CSV), for `n` states, `m` inputs, `l` channels.
pub fn trace_header(n: usize, m: usize, l: usize) -> String {
    let mut cols = vec!["episode".to_string(), "step".into(), "t".into()];
    cols.extend((0..n).map(|i| format!("x{i}")));
    cols.extend((0..m).map(|j| format!("u{j}")));
    cols.extend((0..l).map(|k| format!("w{k}")));
    cols.join(",")
}

/// One trace line; floats in their shortest exact form, so equal lines mean equal bits.
pub fn trace_line(episode: u64, r: &StepRecord, n: usize, m: usize, l: usize) -> String {
    let mut s = format!("{episode},{},{:?}", r.step, r.t);
    for v in r.x[..n].iter().chain(&r.u[..m]).chain(&r.w[..l]) {
        s.push_str(&format!(",{v:?}"));
    }
    s
}
