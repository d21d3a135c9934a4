//! `cbfd up`: refuses what it cannot run before it starts any process, runs the
//! supervisor, and with `--episodes` merges the plants' reports into one summary.

use anyhow::Context;
use cbfd_daemon::children::{check_counts, CommonSpec, PlantSpec, UpSpec};
use cbfd_daemon::plant::PlantReport;
use cbfd_daemon::supervisor::{UpOptions, UpReport};
use std::time::Duration;

/// Runs `up` for `spec`; `plant_args` go to every plant as given.
pub fn run(common: &CommonSpec, spec: &UpSpec, plant_args: &[String]) -> anyhow::Result<()> {
    let sc = crate::load_scenario(&common.config)?;
    check_counts(spec.plants, spec.controllers, spec.record.is_some())?;
    spec.run.check(&sc.model).map_err(plant_option_error)?;
    // Fail here, with the real message, rather than in a restart loop. The plants
    // step at `--rate` when it is given: a certificate must cover that period.
    let c = &spec.controller;
    let at_rate = match spec.run.rate_hz {
        Some(r) => {
            let mut m = (*sc.model).clone();
            m.dt = 1.0 / r;
            std::sync::Arc::new(m)
        }
        None => sc.model.clone(),
    };
    cbfd_daemon::policies::build(
        c.policy,
        at_rate,
        c.weights.as_deref(),
        c.certificate.as_deref(),
        1.0,
        sc.run.dagger.label_margin,
    )?;
    let report = cbfd_daemon::supervisor::run(
        UpOptions {
            instance: cbfd_daemon::services::Instance::new(&common.instance)?,
            common: common.clone(),
            controller: c.clone(),
            controllers: spec.controllers,
            plant: PlantSpec {
                index: 0,
                count: spec.plants,
                controller: 0,
                run: spec.run.clone(),
                spin: spec.spin,
                realtime: c.realtime.clone(),
                extra: plant_args.to_vec(),
            },
            plants: spec.plants,
            recorder: spec.record.clone(),
            ready_timeout: Duration::from_secs(10),
        },
        sc.model.system.n(),
    )?;
    if spec.run.episodes.is_some() {
        let v = summary(spec, &report)?;
        if spec.json {
            println!("{}", serde_json::to_string_pretty(&v)?);
        } else {
            let s: cbfd_core::simulate::Summary = serde_json::from_value(v.clone())?;
            print!("{}", crate::simulate::table(&[s]));
            println!(
                "deadline misses {}, refused steps {}, controller restarts {}, {:.0} steps/s over {} plant(s)",
                v["deadline_misses"],
                v["refused_steps"],
                v["controller_restarts"],
                v["steps_per_s"].as_f64().unwrap_or(0.0),
                spec.plants
            );
        }
    }
    Ok(())
}

/// A plant option `up` forwards, named as `up` takes it.
pub fn plant_option_error(e: cbfd_daemon::plant::OptionError) -> anyhow::Error {
    match e {
        cbfd_daemon::plant::OptionError::Invalid { option, message } => {
            anyhow::anyhow!("argument `--{option}`: {message}")
        }
        other => other.into(),
    }
}

/// One summary of a finite run over every plant: their reports merged, with the
/// supervisor's counts.
fn summary(spec: &UpSpec, report: &UpReport) -> anyhow::Result<serde_json::Value> {
    let reports = report
        .plant_outputs
        .iter()
        .enumerate()
        .map(|(k, out)| {
            serde_json::from_str::<serde_json::Value>(out.trim())
                .ok()
                .and_then(|v| serde_json::from_value(v["report"].clone()).ok())
                .with_context(|| {
                    format!(
                        "plant {k} ended ({:?}) without a summary",
                        report.plant_status
                    )
                })
        })
        .collect::<anyhow::Result<Vec<PlantReport>>>()?;
    let all = PlantReport::merge(&reports).context("no plant ran")?;
    let mut v = all.to_json(spec.controller.policy.as_str());
    v["plants"] = spec.plants.into();
    v["controllers"] = spec.controllers.into();
    v["controller_restarts"] = report.controller_restarts.into();
    v["stale_nodes_cleaned"] = report.stale_nodes_cleaned.into();
    Ok(v)
}
