//! `cbfd simulate`: in-process Monte-Carlo of a policy under a disturbance.

use crate::table::markdown;
use cbfd_core::disturbance::Disturbance;
use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::matrix::Matrix;
use cbfd_core::nn::Mlp;
use cbfd_core::policy::build_policy;
use cbfd_core::policy::PolicyKind;
use cbfd_core::shard::{episode_seed, Shard};
use cbfd_core::simulate::{
    run_episode, trace_header, trace_line, EpisodeSummary, StepRecord, Summary,
};
use cbfd_core::Scenario;
use std::path::PathBuf;
use std::sync::Arc;

/// Runs one policy serially from the same initial states and disturbance seeds as
/// [`cbfd_core::matrix::run_cell`], handing every step and every episode's end to the
/// callbacks.
#[allow(clippy::too_many_arguments)]
pub fn serial(
    scenario: &Scenario,
    policy: PolicyKind,
    weights: Option<&Arc<Mlp>>,
    disturbance: &DisturbanceSpec,
    episodes: usize,
    seed: u64,
    mut on_step: impl FnMut(u64, &StepRecord),
    mut on_end: impl FnMut(u64, &EpisodeSummary),
) -> anyhow::Result<()> {
    let model = &scenario.model;
    let sys = &model.system;
    let margin = scenario.run.dagger.label_margin;
    let mut p = build_policy(policy, model.clone(), weights.cloned(), None, 1.0, margin)?;
    for (i, x0) in model
        .sample_initial_states(episodes, seed)
        .iter()
        .enumerate()
    {
        let d = Disturbance::new(disturbance, sys, episode_seed(seed, i))?;
        let ep = i as u64 + 1;
        let e = run_episode(model, scenario.run.horizon, &mut p, d, x0, |r| {
            on_step(ep, r)
        });
        on_end(ep, &e);
    }
    Ok(())
}

/// The trajectory trace (CSV) of [`serial`], for comparison with the plant's.
pub fn trace(
    scenario: &Scenario,
    policy: PolicyKind,
    weights: Option<&Arc<Mlp>>,
    disturbance: &DisturbanceSpec,
    episodes: usize,
    seed: u64,
) -> anyhow::Result<String> {
    let sys = &scenario.model.system;
    let (n, m, l) = (sys.n(), sys.m(), sys.l());
    let mut out = trace_header(n, m, l);
    out.push('\n');
    serial(
        scenario,
        policy,
        weights,
        disturbance,
        episodes,
        seed,
        |ep, r| {
            out.push_str(&trace_line(ep, r, n, m, l));
            out.push('\n');
        },
        |_, _| {},
    )?;
    Ok(out)
}

/// Logs the episodes of [`serial`] to a Rerun recording.
pub fn record(
    scenario: &Scenario,
    policy: PolicyKind,
    weights: Option<&Arc<Mlp>>,
    disturbance: &DisturbanceSpec,
    episodes: usize,
    seed: u64,
    sink: &crate::record::Sink,
) -> anyhow::Result<crate::record::Recorder> {
    use crate::record::{Recorder, StepView};
    let sys = &scenario.model.system;
    let (n, m, l) = (sys.n(), sys.m(), sys.l());
    let mut rec = Recorder::new(scenario.model.clone(), sink)?;
    let mut failure = None;
    let cell = std::cell::RefCell::new(&mut rec);
    serial(
        scenario,
        policy,
        weights,
        disturbance,
        episodes,
        seed,
        |ep, r| {
            let v = StepView {
                episode: ep,
                step: r.step as u64,
                t: r.t,
                x: &r.x[..n],
                u: &r.u[..m],
                expert_u: None,
                w: &r.w[..l],
                compute_ns: 0,
                round_trip_ns: 0,
                deadline_miss: false,
            };
            if let Err(e) = cell.borrow_mut().step(&v) {
                failure.get_or_insert(e);
            }
        },
        |ep, e| {
            let _ = cell.borrow_mut().episode_end(
                ep,
                &format!("{:?} after {} steps, min h {:.4}", e.end, e.steps, e.min_h),
            );
        },
    )?;
    if let Some(e) = failure {
        return Err(e);
    }
    Ok(rec)
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or("-".into(), |t| format!("{t:.2}"))
}

/// The summaries as a table.
pub fn table(summaries: &[Summary]) -> String {
    let rows: Vec<Vec<String>> = summaries
        .iter()
        .map(|s| {
            vec![
                s.policy.clone(),
                s.disturbance.clone(),
                s.episodes.to_string(),
                s.reached.to_string(),
                s.collisions.to_string(),
                s.timeouts.to_string(),
                format!("{:.4}", s.min_h),
                s.relaxed_steps.to_string(),
                s.infeasible_steps.to_string(),
                s.filtered_steps.to_string(),
                s.interventions.to_string(),
                fmt_opt(s.mean_time_to_goal),
            ]
        })
        .collect();
    markdown(
        &[
            "policy",
            "disturbance",
            "episodes",
            "reached",
            "collisions",
            "timeouts",
            "min h",
            "relaxed steps",
            "infeasible steps",
            "filtered steps",
            "interventions",
            "mean time to goal [s]",
        ],
        &rows,
    )
}

/// `cbfd simulate`: every policy under every disturbance, printed as a table or JSON;
/// or one shard of it, written for `cbfd merge`.
pub struct SimulateCommand {
    pub config: PathBuf,
    pub policies: Vec<PolicyKind>,
    pub weights: Option<PathBuf>,
    pub disturbances: Vec<DisturbanceSpec>,
    pub episodes: usize,
    pub seed: u64,
    pub json: bool,
    /// Every step as CSV (one policy and disturbance only).
    pub trace: Option<PathBuf>,
    /// The episodes as a Rerun recording (one policy and disturbance only).
    pub record: Option<PathBuf>,
    /// Every episode from this state instead of a sample of X0.
    pub x0: Option<Vec<f64>>,
    /// Run only this shard and write its result into `out`.
    pub shard: Option<Shard>,
    pub out: Option<PathBuf>,
}

impl SimulateCommand {
    pub fn run(&self) -> anyhow::Result<()> {
        let mut sc = crate::load_scenario(&self.config)?;
        if let Some(x0) = &self.x0 {
            sc.model = Arc::new(sc.model.with_initial_state(x0)?);
        }
        let weights = crate::weights::load_opt(self.weights.as_deref(), &sc.model)?;
        if self.episodes == 0 {
            anyhow::bail!("argument `--episodes`: must be >= 1");
        }
        let whole_run = self.trace.is_some() || self.record.is_some();
        if whole_run && (self.policies.len() != 1 || self.disturbances.len() != 1) {
            anyhow::bail!(
                "arguments `--trace`/`--record`: need exactly one --policy and one --disturbance"
            );
        }
        let matrix = Matrix {
            scenario: &sc,
            weights: weights.as_ref(),
            policies: &self.policies,
            disturbances: &self.disturbances,
            episodes: self.episodes,
            seed: self.seed,
        };
        if let (Some(shard), Some(dir)) = (self.shard, &self.out) {
            if whole_run {
                anyhow::bail!("argument `--shard`: --trace and --record take the whole run");
            }
            let run = crate::shard::Run {
                command: "simulate",
                config: &self.config,
                weights_path: self.weights.as_deref(),
                matrix,
            };
            eprintln!("wrote {}", run.run_shard(shard, dir)?.display());
            return Ok(());
        }
        let (policy, disturbance) = (self.policies[0], &self.disturbances[0]);
        if let Some(path) = &self.trace {
            let text = trace(
                &sc,
                policy,
                weights.as_ref(),
                disturbance,
                self.episodes,
                self.seed,
            )?;
            crate::files::write_atomic(path, text.as_bytes())?;
        }
        if let Some(path) = &self.record {
            let sink = crate::record::Sink::File(path.clone());
            record(
                &sc,
                policy,
                weights.as_ref(),
                disturbance,
                self.episodes,
                self.seed,
                &sink,
            )?
            .finish()?;
        }
        let out = matrix.summaries(|_, _| Ok(()))?;
        if self.json {
            let v = if out.len() == 1 {
                serde_json::to_value(&out[0])?
            } else {
                serde_json::to_value(&out)?
            };
            println!("{}", serde_json::to_string_pretty(&v)?);
        } else {
            print!("{}", table(&out));
        }
        Ok(())
    }
}
