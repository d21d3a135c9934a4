//! `cbfd simulate`: in-process Monte-Carlo of a policy under a disturbance.

use crate::table::markdown;
use cbfd_core::disturbance::Disturbance;
use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::nn::{build_policy, Mlp};
use cbfd_core::policy::PolicyKind;
use cbfd_core::simulate::{
    episode_seed, run_episode, simulate_shard, trace_header, trace_line, EpisodeSummary, Shard,
    StepRecord, Summary, Tally,
};
use cbfd_core::Scenario;
use std::sync::Arc;

/// Runs the Monte-Carlo for a policy (`nn`, `shielded` need `weights`).
pub fn run(
    scenario: &Scenario,
    policy: PolicyKind,
    weights: Option<&Arc<Mlp>>,
    disturbance: &DisturbanceSpec,
    episodes: usize,
    seed: u64,
) -> anyhow::Result<Summary> {
    let tally = run_shard(
        scenario,
        policy,
        weights,
        disturbance,
        episodes,
        seed,
        Shard::WHOLE,
    )?;
    Ok(Summary::from_tally(
        policy.as_str(),
        &disturbance.to_string(),
        seed,
        scenario.model.dt,
        &tally,
    ))
}

/// [`run`]'s episodes of one shard, as a tally (see [`crate::shard`]).
pub fn run_shard(
    scenario: &Scenario,
    policy: PolicyKind,
    weights: Option<&Arc<Mlp>>,
    disturbance: &DisturbanceSpec,
    episodes: usize,
    seed: u64,
    shard: Shard,
) -> anyhow::Result<Tally> {
    let model = &scenario.model;
    let margin = scenario.run.dagger.label_margin;
    Ok(simulate_shard(
        model,
        scenario.run.horizon,
        || build_policy(policy, model.clone(), weights.cloned(), None, 1.0, margin),
        disturbance,
        episodes,
        seed,
        shard,
    )?)
}

/// Runs one policy serially from the same initial states and disturbance seeds as
/// [`run`], handing every step and every episode's end to the callbacks.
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
        let d = Disturbance::new(disturbance, &sys.w_box, episode_seed(seed, i))?;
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
