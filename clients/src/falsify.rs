//! `cbfd falsify`: the falsifier of `cbfd_core::falsify` for a named policy, its
//! report as text or JSON, and the command that replays the worst case.

use crate::shard::{Partial, RunId};
use cbfd_core::falsify::{falsify, falsify_islands, FalsifyReport, FalsifySettings, Finding};
use cbfd_core::nn::Mlp;
use cbfd_core::policy::build_policy;
use cbfd_core::policy::PolicyKind;
use cbfd_core::shard::Shard;
use cbfd_core::Scenario;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Searches for the worst case of `policy` (`nn`, `shielded` need `weights`).
pub fn run(
    sc: &Scenario,
    policy: PolicyKind,
    weights: Option<&Arc<Mlp>>,
    settings: &FalsifySettings,
) -> anyhow::Result<FalsifyReport> {
    let model = &sc.model;
    let margin = sc.run.dagger.label_margin;
    Ok(falsify(
        model,
        sc.run.horizon,
        || build_policy(policy, model.clone(), weights.cloned(), None, 1.0, margin),
        settings,
    )?)
}

/// The islands of the search that `shard` holds, written to `shard-K-of-N.json` in
/// `dir` for `cbfd merge`; returns its path.
#[allow(clippy::too_many_arguments)]
pub fn run_shard(
    config: &Path,
    sc: &Scenario,
    policy: PolicyKind,
    weights_path: Option<&Path>,
    weights: Option<&Arc<Mlp>>,
    settings: &FalsifySettings,
    shard: Shard,
    dir: &Path,
) -> anyhow::Result<PathBuf> {
    let model = &sc.model;
    let margin = sc.run.dagger.label_margin;
    let islands = falsify_islands(
        model,
        sc.run.horizon,
        || build_policy(policy, model.clone(), weights.cloned(), None, 1.0, margin),
        settings,
        shard,
    )?;
    let mut run = RunId::new(
        "falsify",
        config,
        sc,
        weights_path,
        settings.budget,
        settings.seed,
    )?;
    run.cells = vec![(policy.as_str().to_string(), String::new())];
    run.settings = format!(
        "knot period {:?}, lipschitz {:?}, anywhere {}, random share {:?}, children per elite {}",
        settings.knot_period,
        settings.lipschitz,
        settings.anywhere,
        settings.random_share,
        settings.children_per_elite
    );
    run.parts = settings.islands;
    run.kept = settings.elites;
    Partial {
        islands,
        ..Partial::new(run, shard)
    }
    .write(dir)
}

/// The `cbfd simulate` command that steps `finding` again, bit for bit.
pub fn replay_command(
    config: &Path,
    policy: PolicyKind,
    weights: Option<&Path>,
    finding: &Finding,
) -> String {
    let x0: Vec<String> = finding.x0.iter().map(|v| format!("{v:?}")).collect();
    let mut cmd = format!(
        "cbfd simulate --config {} --policy {policy}",
        config.display()
    );
    if let Some(w) = weights {
        cmd.push_str(&format!(" --weights {}", w.display()));
    }
    cmd.push_str(&format!(
        " --episodes 1 --x0 {} --disturbance '{}'",
        x0.join(","),
        finding.disturbance
    ));
    cmd
}

/// The report as `cbfd falsify --json` prints it: with the policy and the replay command.
pub fn report_json(
    policy: PolicyKind,
    report: &FalsifyReport,
    replay: &str,
) -> anyhow::Result<serde_json::Value> {
    let mut v = serde_json::to_value(report)?;
    v["policy"] = policy.as_str().into();
    v["replay"] = replay.into();
    Ok(v)
}

/// A few lines for people.
pub fn summary(policy: PolicyKind, r: &FalsifyReport) -> String {
    let worst = &r.findings[0];
    let mut s = format!(
        "{policy}: {} episodes searched from the {}, {} collided, {} violated a robust row\n\
         worst case: min h {:.5} ({:?} after {} steps), {} steps with a violated row\n\
         x0 = {:?}\n",
        r.evaluated,
        if r.region == "X0" {
            "whole of X0"
        } else {
            "safe set (X0 n C)"
        },
        r.collisions,
        r.with_row_violations,
        worst.outcome.min_h,
        worst.outcome.end,
        worst.outcome.steps,
        worst.outcome.row_violations,
        worst.x0,
    );
    if let Some(w) = &r.worst_row {
        s.push_str(&format!(
            "largest robust-row violation: {:.4} at x0 = {:?}\n",
            w.outcome.max_row_violation, w.x0
        ));
    }
    s
}

/// What `cbfd falsify` prints (and writes to `out`), also for merged shards.
pub fn print(
    config: &Path,
    policy: PolicyKind,
    weights: Option<&Path>,
    report: &FalsifyReport,
    out: Option<&Path>,
    json: bool,
) -> anyhow::Result<()> {
    let replay = replay_command(config, policy, weights, &report.findings[0]);
    let v = report_json(policy, report, &replay)?;
    if let Some(path) = out {
        crate::files::write_atomic(path, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print!("{}", summary(policy, report));
        println!("replay: {replay}");
    }
    Ok(())
}

/// `cbfd falsify`: the worst case of a policy, printed (and written to `out`); or
/// one shard of its islands, written into the folder `out`.
pub struct FalsifyCommand {
    pub config: PathBuf,
    pub policy: PolicyKind,
    pub weights: Option<PathBuf>,
    pub settings: FalsifySettings,
    pub out: Option<PathBuf>,
    pub json: bool,
    pub shard: Option<Shard>,
}

impl FalsifyCommand {
    pub fn run(&self) -> anyhow::Result<()> {
        let sc = crate::load_scenario(&self.config)?;
        let mlp = crate::weights::load_opt(self.weights.as_deref(), &sc.model)?;
        if let (Some(shard), Some(dir)) = (self.shard, &self.out) {
            let path = run_shard(
                &self.config,
                &sc,
                self.policy,
                self.weights.as_deref(),
                mlp.as_ref(),
                &self.settings,
                shard,
                dir,
            )?;
            eprintln!("wrote {}", path.display());
            return Ok(());
        }
        let report = run(&sc, self.policy, mlp.as_ref(), &self.settings)?;
        print(
            &self.config,
            self.policy,
            self.weights.as_deref(),
            &report,
            self.out.as_deref(),
            self.json,
        )
    }
}
