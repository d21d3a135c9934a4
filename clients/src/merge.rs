//! `cbfd merge`: the shards of one run merged into the unsharded run's output, bit
//! for bit, and written where the unsharded command writes it.

use crate::shard::Merged;
use anyhow::Context;
use cbfd_core::policy::PolicyKind;
use std::path::{Path, PathBuf};

/// Merges the shards among `paths` (files, or folders of `shard-*.json`) and prints
/// and writes what the unsharded command would (`out`: its output folder).
pub fn run(paths: &[PathBuf], out: Option<PathBuf>, json: bool) -> anyhow::Result<()> {
    let (run, merged) = crate::shard::merge(paths)?;
    let config = PathBuf::from(&run.config_path);
    match merged {
        Merged::Cells(cells) => {
            let out = out.unwrap_or_else(|| "runs/evaluate".into());
            let evaluate = run.command == "evaluate";
            if evaluate {
                crate::evaluate::write(&out, &cells)?;
            }
            if json {
                // As the unsharded command prints it.
                let v = if run.command == "simulate" && cells.len() == 1 {
                    serde_json::to_value(&cells[0])?
                } else {
                    serde_json::to_value(&cells)?
                };
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                print!("{}", crate::simulate::table(&cells));
                if evaluate {
                    eprintln!("wrote {}/evaluate.{{md,json,png}}", out.display());
                }
            }
        }
        Merged::Falsify(report) => {
            let policy: PolicyKind = run.cells[0]
                .0
                .parse()
                .map_err(|e| anyhow::anyhow!("the shards' policy: {e}"))?;
            let weights = run.weights_path.as_ref().map(PathBuf::from);
            let out = out.map(|d| d.join("falsify.json"));
            crate::falsify::print(
                &config,
                policy,
                weights.as_deref(),
                &report,
                out.as_deref(),
                json,
            )?;
        }
        Merged::Certify(report) => {
            let out = out.unwrap_or_else(|| "runs/certify".into());
            // The picture draws the scenario: its file must be the shards' own.
            let digest = crate::shard::digest_file(&config)
                .with_context(|| format!("the certificate's scenario `{}`", config.display()))?;
            if digest != run.config_digest {
                anyhow::bail!(
                    "{}: not the scenario file the shards ran (its digest differs)",
                    config.display()
                );
            }
            let sc = crate::load_scenario(&config)?;
            // The lookup file needs the network: the shards' weights file, if it is
            // still the one they certified.
            let unchanged = |path: &Path, digest: &String| {
                crate::shard::digest_file(path).ok().as_ref() == Some(digest)
            };
            let mlp = match (&run.weights_path, &run.weights_digest) {
                (Some(path), Some(digest)) if unchanged(Path::new(path), digest) => {
                    Some(crate::weights::load(Path::new(path), &sc.model)?)
                }
                _ => {
                    eprintln!(
                        "no certificate.safetensors: the shards' weights file is gone or changed"
                    );
                    None
                }
            };
            let v = crate::certify::write(&config, &sc, mlp.as_deref(), &report, &out, None, true)?;
            crate::certify::print(&config, &report, &v, &out, mlp.is_some(), json)?;
        }
    }
    Ok(())
}
