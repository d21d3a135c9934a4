//! `cbfd simulate`: in-process Monte-Carlo of a policy under a disturbance.

use crate::table::markdown;
use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::nn::{build_policy, Mlp};
use cbfd_core::policy::ExpertPolicy;
use cbfd_core::simulate::{simulate, Summary};
use cbfd_core::Scenario;
use std::sync::Arc;

/// Runs the Monte-Carlo for a named policy (`nn`, `shielded` need `weights`).
pub fn run(
    scenario: &Arc<Scenario>,
    policy: &str,
    weights: Option<&Arc<Mlp>>,
    disturbance: &DisturbanceSpec,
    episodes: usize,
    seed: u64,
) -> anyhow::Result<Summary> {
    Ok(simulate(
        scenario,
        || build_policy(policy, scenario.clone(), weights.cloned(), 1.0),
        policy,
        disturbance,
        episodes,
        seed,
    )?)
}

/// Runs one policy serially from the same initial states and disturbance seeds as
/// [`run`] and returns the trajectory trace (CSV), for comparison with the plant's.
pub fn trace(
    scenario: &Arc<Scenario>,
    policy: &str,
    disturbance: &DisturbanceSpec,
    episodes: usize,
    seed: u64,
) -> anyhow::Result<String> {
    use cbfd_core::disturbance::Disturbance;
    use cbfd_core::simulate::{episode_seed, run_episode, trace_header, trace_line};
    let sys = &scenario.system;
    let (n, m, l) = (sys.n(), sys.m(), sys.l());
    let mut p: ExpertPolicy = cbfd_core::policy::expert(policy, scenario.clone())?;
    let mut out = trace_header(n, m, l);
    out.push('\n');
    for (i, x0) in scenario
        .sample_initial_states(episodes, seed)
        .iter()
        .enumerate()
    {
        let d = Disturbance::new(disturbance, &sys.w_box, episode_seed(seed, i))?;
        run_episode(scenario, &mut p, d, x0, |r| {
            out.push_str(&trace_line(i as u64 + 1, r, n, m, l));
            out.push('\n');
        });
    }
    Ok(out)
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
            "interventions",
            "mean time to goal [s]",
        ],
        &rows,
    )
}
