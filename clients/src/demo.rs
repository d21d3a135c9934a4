//! `cbfd demo`: the main job on embedded defaults. It starts the daemon, trains the
//! NN with DAgger against it (Algorithm 1, the paper's settings), benchmarks the
//! policies side by side, evaluates them under disturbances, draws the paper's
//! Figure 1, and leaves everything in `runs/demo-<time>/`.

use crate::files::write_atomic;
use crate::plots::{trajectories, Track};
use crate::{bench, dagger, simulate, weights};
use cbfd_core::disturbance::{Disturbance, DisturbanceSpec};
use cbfd_core::policy::build_policy;
use cbfd_core::policy::PolicyKind;
use cbfd_core::shard::episode_seed;
use cbfd_core::simulate::{run_episode, EpisodeEnd};
use cbfd_core::Scenario;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// The shipped scenarios, embedded so the demo needs no files.
pub const WATER_VEHICLE: &str = include_str!("../../config/water_vehicle.toml");
pub const DOUBLE_INTEGRATOR: &str = include_str!("../../config/double_integrator.toml");
/// Systems written in the scenario file (no Rust), with several inputs.
pub const WRITTEN_IN_THE_FILE: [(&str, &str); 3] = [
    (
        "unicycle_accel",
        include_str!("../../config/unicycle_accel.toml"),
    ),
    ("acc", include_str!("../../config/acc.toml")),
    ("robot_team", include_str!("../../config/robot_team.toml")),
];

pub struct DemoOptions {
    pub out_root: PathBuf,
    /// Episodes per cell of the evaluation table.
    pub episodes: usize,
    /// Bench samples per policy.
    pub bench_samples: usize,
}

fn stage(t0: &Instant, msg: &str) {
    eprintln!("[demo {:>6.1} s] {msg}", t0.elapsed().as_secs_f64());
}

/// Rollouts of `policy` from `x0s` for a figure.
fn tracks(
    scenario: &Scenario,
    policy: PolicyKind,
    mlp: Option<&Arc<cbfd_core::nn::Mlp>>,
    spec: &DisturbanceSpec,
    x0s: &[Vec<f64>],
) -> anyhow::Result<Vec<Track>> {
    let sc = &scenario.model;
    let mut p = build_policy(policy, sc.clone(), mlp.cloned(), None, 1.0, 0.0)?;
    let mut out = Vec::new();
    for (i, x0) in x0s.iter().enumerate() {
        let d = Disturbance::new(spec, &sc.system, episode_seed(99, i))?;
        let mut pts = Vec::new();
        let e = run_episode(sc, scenario.run.horizon, &mut p, d, x0, |r| {
            if r.step % 5 == 0 {
                pts.push(r.x.to_vec());
            }
        });
        out.push(Track {
            states: pts,
            collided: e.end == EpisodeEnd::Collision,
        });
    }
    Ok(out)
}

/// The paper's Figure 1 for a trained network: (a) the expert with `w = 0`, (b) the
/// NN under random disturbance, from the `X0^s` of the scenario's DAgger settings.
pub fn figure1(
    sc: &Scenario,
    mlp: &Arc<cbfd_core::nn::Mlp>,
    dir: &Path,
) -> anyhow::Result<(PathBuf, PathBuf)> {
    let cfg = &sc.run.dagger;
    let x0s = sc.model.sample_initial_states(cfg.initial_states, cfg.seed);
    let (fa, fb) = (dir.join("figure1a_expert.png"), dir.join("figure1b_nn.png"));
    let expert = PolicyKind::Exact;
    let a = tracks(sc, expert, None, &DisturbanceSpec::None, &x0s)?;
    trajectories(&fa, "(a) the robust CBF-QP expert, w = 0", &sc.model, &a)?;
    let b = tracks(
        sc,
        PolicyKind::Nn,
        Some(mlp),
        &DisturbanceSpec::Random,
        &x0s,
    )?;
    trajectories(&fb, "(b) the trained NN, random disturbance", &sc.model, &b)?;
    Ok((fa, fb))
}

/// `cbfd plot`: the heat map again for a folder of `evaluate`, else Figure 1 for a
/// run folder of `dagger` or `demo` (its best network, on the scenario at `config`);
/// prints the files it drew.
pub fn plot(run: &Path, config: &Path) -> anyhow::Result<()> {
    if let Some(png) = crate::evaluate::redraw(run)? {
        println!("{}", png.display());
        return Ok(());
    }
    let sc = crate::load_scenario(config)?;
    let weights = [
        run.join("best.safetensors"),
        run.join("dagger/best.safetensors"),
    ]
    .into_iter()
    .find(|p| p.exists())
    .ok_or_else(|| anyhow::anyhow!("argument `RUN`: no best.safetensors in {}", run.display()))?;
    let mlp = crate::weights::load(&weights, &sc.model)?;
    let (a, b) = figure1(&sc, &mlp, run)?;
    println!("{}\n{}", a.display(), b.display());
    Ok(())
}

/// Runs the demo and returns the run folder.
pub fn run(opts: &DemoOptions) -> anyhow::Result<PathBuf> {
    let t0 = Instant::now();
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let dir = opts.out_root.join(format!("demo-{stamp}"));
    std::fs::create_dir_all(&dir)?;
    let config = dir.join("water_vehicle.toml");
    write_atomic(&config, WATER_VEHICLE.as_bytes())?;
    write_atomic(
        &dir.join("double_integrator.toml"),
        DOUBLE_INTEGRATOR.as_bytes(),
    )?;
    let sc = Scenario::from_toml(WATER_VEHICLE)?;
    let mut report = String::from("# cbfd demo\n\n");

    stage(
        &t0,
        "DAgger (Algorithm 1) against the daemon: plant and controller processes over iceoryx2",
    );
    let instance = format!("demo{}", std::process::id());
    let dagger_dir = dir.join("dagger");
    let reports = dagger::run(&dagger::DaggerOptions {
        config: config.clone(),
        out: dagger_dir.clone(),
        inproc: false,
        resume: false,
        instance,
        iterations: None,
        falsify: None,
        certify: None,
        quiet: false,
        record: Some(dir.join("dagger.rrd")),
        // One plant: the recorder follows one plant's telemetry.
        plants: 1,
        controllers: 1,
    })?;
    let best_path = dagger_dir.join("best.safetensors");
    let mlp = weights::load(&best_path, &sc.model)?;
    report += &format!(
        "## DAgger (`dagger/`)\n\n{}\n",
        dagger::table(&reports, sc.run.dagger.select)
    );

    stage(
        &t0,
        "latency bench: compute in process, round trips through controller processes",
    );
    let (_, bench_text) = bench::run(&bench::BenchOptions {
        config: config.clone(),
        weights: Some(best_path.clone()),
        certificate: None,
        policies: vec![
            PolicyKind::Qp,
            PolicyKind::Exact,
            PolicyKind::Nn,
            PolicyKind::Shielded,
        ],
        samples: opts.bench_samples,
        round_trip: true,
        out: Some(dir.clone()),
    })?;
    report += &format!("## Latency (`bench.png`)\n\n{bench_text}\n");

    stage(&t0, "evaluation: every policy under every disturbance");
    let mut rows = Vec::new();
    for policy in [
        PolicyKind::Exact,
        PolicyKind::NominalQp,
        PolicyKind::Nn,
        PolicyKind::Shielded,
    ] {
        for spec in [
            DisturbanceSpec::None,
            DisturbanceSpec::Random,
            DisturbanceSpec::Worst,
        ] {
            let w = policy.needs_weights().then_some(&mlp);
            rows.push(cbfd_core::matrix::run_cell(
                &sc,
                policy,
                w,
                &spec,
                opts.episodes,
                sc.run.seed,
            )?);
        }
    }
    write_atomic(
        &dir.join("evaluation.json"),
        serde_json::to_string_pretty(&rows)?.as_bytes(),
    )?;
    report += &format!(
        "## Evaluation, {} episodes per row\n\n{}\n",
        opts.episodes,
        simulate::table(&rows)
    );

    stage(
        &t0,
        "systems written in the scenario file: robust and nominal expert under the worst w",
    );
    let mut rows = Vec::new();
    for (name, text) in WRITTEN_IN_THE_FILE {
        write_atomic(&dir.join(format!("{name}.toml")), text.as_bytes())?;
        let other = Scenario::from_toml(text)?;
        for policy in [PolicyKind::Exact, PolicyKind::NominalQp] {
            let mut summary = cbfd_core::matrix::run_cell(
                &other,
                policy,
                None,
                &DisturbanceSpec::Worst,
                opts.episodes / 5,
                other.run.seed,
            )?;
            summary.policy = format!("{name}: {}", summary.policy);
            rows.push(summary);
        }
    }
    report += &format!(
        "## Systems written in the scenario file, {} episodes per row, worst w\n\n{}\n",
        opts.episodes / 5,
        simulate::table(&rows)
    );

    stage(&t0, "figures: the paper's Figure 1");
    figure1(&sc, &mlp, &dir)?;
    report += "## Figures\n\n![expert](figure1a_expert.png) ![nn](figure1b_nn.png)\n";

    write_atomic(&dir.join("report.md"), report.as_bytes())?;
    print!("{report}");
    stage(&t0, "done");
    print_index(&dir);
    Ok(dir)
}

fn print_index(dir: &Path) {
    println!("\nresults in {}:", dir.display());
    for (f, what) in [
        ("report.md", "everything below, as Markdown"),
        (
            "dagger.rrd",
            "Rerun recording of every DAgger rollout and metric (rerun dagger.rrd)",
        ),
        (
            "dagger/best.safetensors",
            "the best network (weights + metadata)",
        ),
        ("dagger/iterations.md", "the DAgger table"),
        ("bench.md", "the latency table (bench.json, bench.png)"),
        ("evaluation.json", "the evaluation table"),
        ("figure1a_expert.png", "trajectories of the expert"),
        ("figure1b_nn.png", "trajectories of the NN"),
    ] {
        println!("  {:<28} {what}", f);
    }
}
