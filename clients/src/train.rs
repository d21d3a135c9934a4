//! `cbfd train`: one network trained on a dataset with the scenario's `[nn]`
//! settings, the training DAgger runs for each of its networks. It retrains a run's
//! data with other layers, losses or budgets without running DAgger again.

use crate::weights;
use cbfd_learn::train::{train, warm_start_mismatch, Dataset};
use std::path::Path;
use std::time::Instant;

pub fn command(
    config: &Path,
    dataset: &Path,
    warm: Option<&Path>,
    out: &Path,
    json: bool,
) -> anyhow::Result<()> {
    let sc = crate::load_scenario(config)?;
    let bytes = std::fs::read(dataset)
        .map_err(|e| anyhow::anyhow!("dataset `{}`: {e}", dataset.display()))?;
    let data = Dataset::from_safetensors(&bytes)
        .map_err(|e| anyhow::anyhow!("dataset `{}`: {e}", dataset.display()))?;
    let (n, m) = (sc.model.system.n(), sc.model.system.m());
    if (data.n, data.m) != (n, m) {
        anyhow::bail!(
            "dataset `{}` has {} states and {} inputs per sample; scenario `{}` has {n} and {m}",
            dataset.display(),
            data.n,
            data.m,
            sc.model.name
        );
    }
    let warm = weights::load_opt(warm, &sc.model)?;
    if let Some(w) = &warm {
        if let Some(why) = warm_start_mismatch(&sc.model, &sc.run.nn, w)? {
            anyhow::bail!("argument `--warm`: its {why}");
        }
    }
    let start = Instant::now();
    let mut progress = |epoch: usize, train_loss: f64, val_loss: f64| {
        if !json {
            eprintln!("epoch {epoch}: train loss {train_loss:.4e}, validation loss {val_loss:.4e}");
        }
    };
    let (mlp, report) = train(
        &sc.model,
        &data,
        &sc.run.nn,
        warm.as_deref(),
        sc.run.nn.seed,
        &mut progress,
    )?;
    weights::save(out, &mlp)?;
    let seconds = start.elapsed().as_secs_f64();
    if json {
        let mut v = serde_json::to_value(&report)?;
        v["seconds"] = seconds.into();
        v["weights"] = out.display().to_string().into();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "{}: {} samples, {} epochs, train loss {:.4e}, validation loss {:.4e}, {seconds:.0} s",
            out.display(),
            report.samples,
            report.epochs,
            report.train_loss,
            report.val_loss
        );
    }
    Ok(())
}
