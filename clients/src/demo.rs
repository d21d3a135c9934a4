//! `cbfd demo`: the main job on embedded defaults. It runs everything cbfd can do
//! on the paper's scenarios and leaves the results in `runs/demo-<time>/`.

use crate::files::write_atomic;
use crate::simulate;
use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::Scenario;
use std::path::PathBuf;
use std::sync::Arc;

/// The shipped scenarios, embedded so the demo needs no files.
pub const WATER_VEHICLE: &str = include_str!("../../config/water_vehicle.toml");
pub const DOUBLE_INTEGRATOR: &str = include_str!("../../config/double_integrator.toml");

/// Options of the demo.
pub struct DemoOptions {
    pub out_root: PathBuf,
    pub episodes: usize,
}

/// Runs the demo and returns the run folder.
pub fn run(opts: &DemoOptions) -> anyhow::Result<PathBuf> {
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let dir = opts.out_root.join(format!("demo-{stamp}"));
    std::fs::create_dir_all(&dir)?;
    let mut report = String::from("# cbfd demo\n\n");
    for (label, text) in [
        ("water vehicle", WATER_VEHICLE),
        ("double integrator", DOUBLE_INTEGRATOR),
    ] {
        let sc = Arc::new(Scenario::from_toml(text)?);
        eprintln!(
            "[demo] {label}: robust vs nominal expert, {} episodes per cell",
            opts.episodes
        );
        let mut rows = Vec::new();
        for policy in ["exact", "nominal-qp"] {
            for d in ["none", "constant:0.1", "constant:-0.1", "random", "worst"] {
                let spec: DisturbanceSpec = d.parse()?;
                rows.push(simulate::run(
                    &sc,
                    policy,
                    None,
                    &spec,
                    opts.episodes,
                    sc.seed,
                )?);
            }
        }
        report += &format!("## {label}\n\n{}\n", simulate::table(&rows));
        write_atomic(
            &dir.join(format!("{}_summary.json", sc.name)),
            serde_json::to_string_pretty(&rows)?.as_bytes(),
        )?;
    }
    write_atomic(&dir.join("report.md"), report.as_bytes())?;
    print!("{report}");
    Ok(dir)
}
