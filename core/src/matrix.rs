//! The one loop over a run's cells, policies x disturbances: each cell a Monte-Carlo
//! from the same initial states and disturbance seeds. `simulate`, `evaluate` and
//! their shards all run it.

use crate::disturbance::DisturbanceSpec;
use crate::nn::Mlp;
use crate::policy::build_policy;
use crate::policy::PolicyKind;
use crate::shard::Shard;
use crate::simulate::{simulate_shard, Summary, Tally};
use crate::{Error, Result, Scenario};
use std::sync::Arc;

/// A run's cells and what each cell runs.
#[derive(Clone, Copy)]
pub struct Matrix<'a> {
    pub scenario: &'a Scenario,
    /// The trained network (for the NN policies).
    pub weights: Option<&'a Arc<Mlp>>,
    pub policies: &'a [PolicyKind],
    pub disturbances: &'a [DisturbanceSpec],
    pub episodes: usize,
    pub seed: u64,
}

impl<'a> Matrix<'a> {
    /// The cells in the run's order: each policy under each disturbance.
    pub fn cells(&self) -> impl Iterator<Item = (PolicyKind, &'a DisturbanceSpec)> + 'a {
        let disturbances = self.disturbances;
        self.policies
            .iter()
            .flat_map(move |p| disturbances.iter().map(move |d| (*p, d)))
    }

    /// `shard`'s episodes of every cell, as tallies; `on_cell` hears of each cell as it
    /// ends, with its seconds, and an error it returns ends the run there (Python's
    /// Ctrl-C between cells).
    pub fn tallies(
        &self,
        shard: Shard,
        mut on_cell: impl FnMut(PolicyKind, &DisturbanceSpec, &Tally, f64) -> Result<()>,
    ) -> Result<Vec<Tally>> {
        self.cells()
            .map(|(policy, disturbance)| {
                let t0 = std::time::Instant::now();
                let tally = cell(
                    self.scenario,
                    policy,
                    self.weights,
                    disturbance,
                    self.episodes,
                    self.seed,
                    shard,
                )?;
                on_cell(policy, disturbance, &tally, t0.elapsed().as_secs_f64())?;
                Ok(tally)
            })
            .collect()
    }

    /// Every cell's summary of the whole run; `on_cell` hears of each as it ends (and
    /// may end the run, as in [`Matrix::tallies`]).
    pub fn summaries(
        &self,
        mut on_cell: impl FnMut(&Summary, f64) -> Result<()>,
    ) -> Result<Vec<Summary>> {
        let mut out = Vec::new();
        self.tallies(Shard::WHOLE, |policy, disturbance, tally, secs| {
            let s = Summary::from_tally(
                policy.as_str(),
                &disturbance.to_string(),
                self.seed,
                self.scenario.model.dt,
                tally,
            );
            on_cell(&s, secs)?;
            out.push(s);
            Ok(())
        })?;
        Ok(out)
    }
}

/// One cell: `shard`'s episodes of `policy` under `disturbance`, as a tally.
fn cell(
    scenario: &Scenario,
    policy: PolicyKind,
    weights: Option<&Arc<Mlp>>,
    disturbance: &DisturbanceSpec,
    episodes: usize,
    seed: u64,
    shard: Shard,
) -> Result<Tally> {
    let model = &scenario.model;
    let margin = scenario.run.dagger.label_margin;
    simulate_shard(
        model,
        scenario.run.horizon,
        || build_policy(policy, model.clone(), weights.cloned(), None, 1.0, margin),
        disturbance,
        episodes,
        seed,
        shard,
    )
}

/// One policy under one disturbance over the whole run: its summary (`cbfd simulate`
/// of one cell, and Python's `Scenario.simulate`).
pub fn run_cell(
    scenario: &Scenario,
    policy: PolicyKind,
    weights: Option<&Arc<Mlp>>,
    disturbance: &DisturbanceSpec,
    episodes: usize,
    seed: u64,
) -> Result<Summary> {
    let mut cells = Matrix {
        scenario,
        weights,
        policies: std::slice::from_ref(&policy),
        disturbances: std::slice::from_ref(disturbance),
        episodes,
        seed,
    }
    .summaries(|_, _| Ok(()))?;
    // One policy under one disturbance: one cell.
    cells
        .pop()
        .ok_or_else(|| Error::argument("policy", "the run has no cell"))
}
