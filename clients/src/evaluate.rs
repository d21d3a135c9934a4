//! `cbfd evaluate`: the safety matrix, policies x disturbances, each cell a
//! Monte-Carlo of `cbfd simulate` (parallel over the cores), as a table, JSON and
//! a PNG heat map.

use crate::files::write_atomic;
use crate::plots::{heat_maps, HeatPanel};
use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::matrix::Matrix;
use cbfd_core::policy::PolicyKind;
use cbfd_core::simulate::Summary;
use cbfd_core::Model;
use std::path::Path;

/// The matrix's policies: the experts, and the NN policies when there are weights.
pub fn default_policies(weights: bool) -> Vec<PolicyKind> {
    let mut v = vec![PolicyKind::Qp, PolicyKind::Exact, PolicyKind::NominalQp];
    if weights {
        v.extend([PolicyKind::Nn, PolicyKind::Shielded]);
    }
    v
}

/// none, constant at both ends of `W`, random and worst.
pub fn default_disturbances(sc: &Model) -> Vec<DisturbanceSpec> {
    let w = &sc.system.w_box;
    vec![
        DisturbanceSpec::None,
        DisturbanceSpec::Constant(w.upper().to_vec()),
        DisturbanceSpec::Constant(w.lower().to_vec()),
        DisturbanceSpec::Random,
        DisturbanceSpec::Worst,
    ]
}

/// Writes `evaluate.md`, `evaluate.json` and `evaluate.png` into `dir`.
pub fn write(dir: &Path, cells: &[Summary]) -> anyhow::Result<()> {
    write_atomic(
        &dir.join("evaluate.md"),
        crate::simulate::table(cells).as_bytes(),
    )?;
    write_atomic(
        &dir.join("evaluate.json"),
        serde_json::to_string_pretty(cells)?.as_bytes(),
    )?;
    heat_map(&dir.join("evaluate.png"), cells)
}

/// Draws `evaluate.png` again from the `evaluate.json` in `dir`, if there is one.
pub fn redraw(dir: &Path) -> anyhow::Result<Option<std::path::PathBuf>> {
    use anyhow::Context;
    let json = dir.join("evaluate.json");
    if !json.exists() {
        return Ok(None);
    }
    let bytes = std::fs::read(&json).with_context(|| format!("reading {}", json.display()))?;
    let cells: Vec<Summary> =
        serde_json::from_slice(&bytes).with_context(|| format!("{}", json.display()))?;
    let png = dir.join("evaluate.png");
    heat_map(&png, &cells)?;
    Ok(Some(png))
}

/// Collision and reach rates per cell.
pub fn heat_map(path: &Path, cells: &[Summary]) -> anyhow::Result<()> {
    let mut rows: Vec<String> = Vec::new();
    let mut cols: Vec<String> = Vec::new();
    for c in cells {
        if !rows.contains(&c.policy) {
            rows.push(c.policy.clone());
        }
        if !cols.contains(&c.disturbance) {
            cols.push(c.disturbance.clone());
        }
    }
    let rate = |f: fn(&Summary) -> usize| -> Vec<Vec<Option<f64>>> {
        rows.iter()
            .map(|r| {
                cols.iter()
                    .map(|c| {
                        cells
                            .iter()
                            .find(|s| &s.policy == r && &s.disturbance == c)
                            .map(|s| f(s) as f64 / s.episodes.max(1) as f64)
                    })
                    .collect()
            })
            .collect()
    };
    heat_maps(
        path,
        &rows,
        &cols,
        &[
            HeatPanel {
                title: "collisions",
                values: rate(|s| s.collisions),
                good: 0.0,
                bad: 0.05,
            },
            HeatPanel {
                title: "reached the goal",
                values: rate(|s| s.reached),
                good: 1.0,
                bad: 0.9,
            },
        ],
    )
}

/// `cbfd evaluate`: the matrix (default: [`default_policies`] x
/// [`default_disturbances`]), printed and written into `out`; or one shard of it.
pub struct EvaluateCommand {
    pub config: std::path::PathBuf,
    pub weights: Option<std::path::PathBuf>,
    pub episodes: usize,
    pub seed: u64,
    pub policies: Vec<PolicyKind>,
    pub disturbances: Vec<DisturbanceSpec>,
    pub out: std::path::PathBuf,
    pub json: bool,
    pub shard: Option<cbfd_core::shard::Shard>,
}

impl EvaluateCommand {
    pub fn run(&self) -> anyhow::Result<()> {
        let sc = crate::load_scenario(&self.config)?;
        if self.episodes == 0 {
            anyhow::bail!("argument `--episodes`: must be >= 1");
        }
        let weights = crate::weights::load_opt(self.weights.as_deref(), &sc.model)?;
        let policies = if self.policies.is_empty() {
            default_policies(weights.is_some())
        } else {
            self.policies.clone()
        };
        let disturbances = if self.disturbances.is_empty() {
            default_disturbances(&sc.model)
        } else {
            self.disturbances.clone()
        };
        let matrix = Matrix {
            scenario: &sc,
            weights: weights.as_ref(),
            policies: &policies,
            disturbances: &disturbances,
            episodes: self.episodes,
            seed: self.seed,
        };
        if let Some(shard) = self.shard {
            let run = crate::shard::Run {
                command: "evaluate",
                config: &self.config,
                weights_path: self.weights.as_deref(),
                matrix,
            };
            eprintln!("wrote {}", run.run_shard(shard, &self.out)?.display());
            return Ok(());
        }
        let cells = matrix.summaries(|s, secs| {
            eprintln!(
                "{} x {}: {} reached, {} collisions ({secs:.1} s)",
                s.policy, s.disturbance, s.reached, s.collisions
            );
            Ok(())
        })?;
        write(&self.out, &cells)?;
        if self.json {
            println!("{}", serde_json::to_string_pretty(&cells)?);
        } else {
            print!("{}", crate::simulate::table(&cells));
            eprintln!("wrote {}/evaluate.{{md,json,png}}", self.out.display());
        }
        Ok(())
    }
}
