//! `cbfd certify`: the certificate of `cbfd_core::certify` for a weights file, as a
//! table or JSON, with `certify.{json,md,png}` in the output folder.

use crate::files::write_atomic;
use crate::plots::certificate;
use crate::record::{Recorder, Sink};
use crate::shard::{Partial, RunId};
use cbfd_core::certificate::Certificate;
use cbfd_core::certify::{certify, certify_parts, scenario_region, CertifyReport, CertifySettings};
use cbfd_core::nn::Mlp;
use cbfd_core::shard::Shard;
use cbfd_core::system::BoxSet;
use cbfd_core::Scenario;
use std::path::{Path, PathBuf};

/// Certifies `mlp` over `region` (default: the scenario's `[certify]` box, else `X0`
/// widened to the obstacle field) and writes the report and the picture into `out`.
#[allow(clippy::too_many_arguments)]
pub fn run(
    config: &Path,
    sc: &Scenario,
    mlp: &Mlp,
    region: Option<BoxSet>,
    settings: &CertifySettings,
    out: &Path,
    record: Option<&Path>,
    leaves: bool,
) -> anyhow::Result<(CertifyReport, serde_json::Value)> {
    let region = region.unwrap_or_else(|| scenario_region(sc));
    let report = certify(&sc.model, mlp, &region, settings)?;
    let v = write(config, sc, Some(mlp), &report, out, record, leaves)?;
    Ok((report, v))
}

/// The parts of the certificate that `shard` holds, written to `shard-K-of-N.json` in
/// `dir` for `cbfd merge`; returns its path.
#[allow(clippy::too_many_arguments)]
pub fn run_shard(
    config: &Path,
    sc: &Scenario,
    weights_path: &Path,
    mlp: &Mlp,
    region: Option<BoxSet>,
    settings: &CertifySettings,
    shard: Shard,
    dir: &Path,
) -> anyhow::Result<PathBuf> {
    let region = region.unwrap_or_else(|| scenario_region(sc));
    let parts = certify_parts(&sc.model, mlp, &region, settings, shard)?;
    let mut run = RunId::new(
        "certify",
        config,
        sc,
        Some(weights_path),
        settings.max_boxes,
        settings.seed,
    )?;
    run.settings = format!(
        "region {:?}..{:?}, samples per box {}, falsified width {:?}, hold {:?}",
        &region.lower[..region.dim],
        &region.upper[..region.dim],
        settings.samples_per_box,
        settings.falsified_width,
        settings.hold.unwrap_or(sc.model.dt)
    );
    run.parts = settings.parts;
    run.kept = settings.max_witnesses;
    Partial {
        parts,
        ..Partial::new(run, shard)
    }
    .write(dir)
}

/// Cells of the lookup in `certificate.safetensors`: `2^24`, 2 MiB of bits.
pub const CERTIFICATE_BITS: u32 = 24;

/// Writes `certify.{json,md,png}` of `report` into `out`, with `mlp` (the network it
/// certifies) the lookup of its verified boxes, `certificate.safetensors`, that the
/// `certified` policy reads, and with `leaves` every box's claim, `leaves.jsonl`, that
/// `cbfd check-certificate` proves again (and the Rerun layer to `record`); returns
/// the JSON.
#[allow(clippy::too_many_arguments)]
pub fn write(
    config: &Path,
    sc: &Scenario,
    mlp: Option<&Mlp>,
    report: &CertifyReport,
    out: &Path,
    record: Option<&Path>,
    leaves: bool,
) -> anyhow::Result<serde_json::Value> {
    let mut v = serde_json::to_value(report)?;
    let witnesses: Vec<String> = report
        .witnesses
        .iter()
        .map(|w| eval_command(config, &w.state))
        .collect();
    v["witness_commands"] = witnesses.into();
    let infeasible: Vec<String> = report
        .infeasible_witnesses
        .iter()
        .map(|w| eval_command(config, &w.state))
        .collect();
    v["infeasible_witness_commands"] = infeasible.into();
    std::fs::create_dir_all(out)?;
    write_atomic(
        &out.join("certify.json"),
        serde_json::to_string_pretty(&v)?.as_bytes(),
    )?;
    write_atomic(&out.join("certify.md"), summary(config, report).as_bytes())?;
    if let Some(mlp) = mlp {
        let lookup = Certificate::new(report, &sc.model, mlp, CERTIFICATE_BITS);
        write_atomic(
            &out.join("certificate.safetensors"),
            &lookup.to_safetensors()?,
        )?;
        if leaves {
            let text = cbfd_core::leaves::to_json_lines(report, &sc.model, mlp)?;
            write_atomic(&out.join(cbfd_core::leaves::FILE), text.as_bytes())?;
        }
    }
    certificate(
        &out.join("certify.png"),
        &format!(
            "verified {:.0}%, best control {:.0}%, infeasible {:.0}%, falsified {:.2}%, undecided {:.1}%",
            100.0 * report.verified,
            100.0 * report.best_control,
            100.0 * report.proven_infeasible,
            100.0 * report.falsified,
            100.0 * report.undecided
        ),
        &sc.model,
        &report.leaves,
    )?;
    if let Some(path) = record {
        let recorder = Recorder::new(sc.model.clone(), &Sink::File(path.to_path_buf()))?;
        let [a, b] = sc.model.map_positions[0];
        let witnesses: Vec<[f64; 2]> = report
            .witnesses
            .iter()
            .map(|w| [w.state[a], w.state[b]])
            .collect();
        recorder.certificate(&report.leaves, &witnesses)?;
        recorder.finish()?;
    }
    Ok(v)
}

/// What disturbance the guarantee covers, in one line.
pub fn disturbance_line(r: &CertifyReport) -> &'static str {
    if r.rate_bounded {
        "disturbance: any w(t) in W with |w_k'| <= L_k (disturbance.rate_bound)"
    } else {
        "disturbance: the guarantee covers only a constant w (the file declares no disturbance.rate_bound)"
    }
}

/// The `cbfd eval` command that shows the rows at a witness state.
pub fn eval_command(config: &Path, state: &[f64]) -> String {
    let x: Vec<String> = state.iter().map(|v| format!("{v:?}")).collect();
    format!(
        "cbfd eval --config {} --state {}",
        config.display(),
        x.join(",")
    )
}

/// The report for people.
pub fn summary(config: &Path, r: &CertifyReport) -> String {
    let mut s = format!(
        "| verified | proven infeasible | best control | falsified | undecided | worst certified bound | largest held-step margin | boxes | outside K | cleared | time [s] | boxes/s |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n\
         | {:.3}% | {:.3}% | {:.3}% | {:.3}% | {:.3}% | {} | {} | {} | {} | {} | {:.1} | {:.0} |\n",
        100.0 * r.verified,
        100.0 * r.proven_infeasible,
        100.0 * r.best_control,
        100.0 * r.falsified,
        100.0 * r.undecided,
        r.worst_certified_bound
            .map_or("-".to_string(), |b| format!("{b:.4}")),
        r.largest_margin.map_or("-".to_string(), |b| format!("{b:.4}")),
        r.boxes,
        r.dropped_outside_union_set,
        r.cleared,
        r.seconds,
        r.boxes_per_second,
    );
    s += &format!(
        "\n(shares of the volume of the layers, the states of K = {{h >= 0, max_W psi_1 >= 0}} \
         where some barrier's psi_1 can reach 0 within one hold, in the workspace {:?} .. {:?}; \
         the control held for {} s)\n",
        r.region_lower, r.region_upper, r.hold
    );
    s += &format!("\n{}\n", disturbance_line(r));
    s += "\n| barrier | epsilon | layer's share | verified | proven infeasible | best control | falsified | undecided |\n\
          | --- | --- | --- | --- | --- | --- | --- | --- |\n";
    for b in &r.barriers {
        s += &format!(
            "| {} | {} | {:.3}% | {:.3}% | {:.3}% | {:.3}% | {:.3}% | {:.3}% |\n",
            b.barrier,
            b.epsilon.map_or("-".to_string(), |e| format!("{e:.4}")),
            100.0 * b.volume,
            100.0 * b.verified,
            100.0 * b.proven_infeasible,
            100.0 * b.best_control,
            100.0 * b.falsified,
            100.0 * b.undecided
        );
    }
    if let Some(gap) = r.falsified_gap {
        s += &format!(
            "\nfalsified apart from the proven-infeasible boxes: {:.4}% (in boxes that \
             touch none); delta, the farthest falsified box from one: {:.2}% of the region's side\n",
            100.0 * r.falsified_apart,
            100.0 * gap
        );
    }
    if let Some(l) = &r.lipschitz {
        let l: Vec<String> = l.iter().map(|v| format!("{v:.4}")).collect();
        s += &format!(
            "\nthe network's Lipschitz bound along each state over the boxes: [{}]\n",
            l.join(", ")
        );
    }
    let kinds = [
        ("witness", &r.witnesses),
        ("no control meets every row", &r.infeasible_witnesses),
    ];
    for (kind, witnesses) in kinds {
        for w in witnesses {
            let safe = w.safe_controls.map_or(String::new(), |(lo, hi)| {
                format!(" (safe controls {})", crate::eval::window(lo, hi))
            });
            s += &format!(
                "\n{kind}: {} violated by {:.3e} at the network's control {:?}{safe}: {}\n",
                w.barrier,
                w.row_value,
                w.control,
                eval_command(config, &w.state)
            );
        }
    }
    s
}

/// What `cbfd certify` prints, also for merged shards: `v` is the report's JSON,
/// `wrote_lookup` whether `certificate.safetensors` was written.
pub fn print(
    config: &Path,
    report: &CertifyReport,
    v: &serde_json::Value,
    out: &Path,
    wrote_lookup: bool,
    json: bool,
) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(v)?);
        if !report.rate_bounded {
            eprintln!("{}", disturbance_line(report));
        }
    } else {
        print!("{}", summary(config, report));
        let lookup = if wrote_lookup {
            " and certificate.safetensors"
        } else {
            ""
        };
        println!("\nwrote {}/certify.{{json,md,png}}{lookup}", out.display());
    }
    Ok(())
}

/// `cbfd certify`: the certificate of a weights file over a region, printed and
/// written into `out`; or one shard of its parts.
pub struct CertifyCommand {
    pub config: PathBuf,
    pub weights: PathBuf,
    /// Default: the scenario's `[certify]` box, else `X0` widened to the obstacle field.
    pub region: Option<BoxSet>,
    pub settings: CertifySettings,
    pub out: PathBuf,
    pub record: Option<PathBuf>,
    pub json: bool,
    pub shard: Option<Shard>,
    /// Write `leaves.jsonl` (about 150 bytes a box).
    pub leaves: bool,
}

impl CertifyCommand {
    pub fn run(&self) -> anyhow::Result<()> {
        let sc = crate::load_scenario(&self.config)?;
        let mlp = crate::weights::load(&self.weights, &sc.model)?;
        let region = self.region.clone();
        if let Some(shard) = self.shard {
            let path = run_shard(
                &self.config,
                &sc,
                &self.weights,
                &mlp,
                region,
                &self.settings,
                shard,
                &self.out,
            )?;
            eprintln!("wrote {}", path.display());
            return Ok(());
        }
        let (report, v) = run(
            &self.config,
            &sc,
            &mlp,
            region,
            &self.settings,
            &self.out,
            self.record.as_deref(),
            self.leaves,
        )?;
        print(&self.config, &report, &v, &self.out, true, self.json)
    }
}
