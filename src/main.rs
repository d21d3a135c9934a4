//! `cbfd`: one binary, one subcommand per process or tool. It parses and dispatches;
//! the work lives in the `cbfd-core`, `cbfd-daemon` and `cbfd-clients` crates.

use anyhow::Context;
use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::Scenario;
use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

#[derive(Parser)]
#[command(
    name = "cbfd",
    version,
    about = "Robust CBF controllers and their NN imitators over iceoryx2"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The main job: runs cbfd end to end on the embedded paper scenarios.
    Demo {
        /// Where the run folder is created.
        #[arg(long, default_value = "runs")]
        out: PathBuf,
        /// Episodes per table cell.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
    },
    /// The robust HOCBF constraint terms at one state, as JSON.
    Eval {
        #[arg(long)]
        config: PathBuf,
        /// The state, comma-separated (e.g. 8.5,8,0.3).
        #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
        state: Floats,
        /// The disturbance at which to evaluate P(x, w) (default 0).
        #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
        w: Option<Floats>,
    },
    /// In-process Monte-Carlo of policies x disturbances.
    Simulate {
        #[arg(long)]
        config: PathBuf,
        /// qp, exact or nominal-qp; repeat for several.
        #[arg(long, required = true)]
        policy: Vec<String>,
        /// none, constant:<w>, random or worst; repeat for several.
        #[arg(long, default_value = "none", allow_hyphen_values = true)]
        disturbance: Vec<String>,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print JSON (one object, or an array when several runs).
        #[arg(long)]
        json: bool,
    },
}

/// A comma-separated list of numbers on the command line.
#[derive(Clone, Debug)]
struct Floats(Vec<f64>);

fn parse_list(s: &str) -> Result<Floats, String> {
    s.split(',')
        .map(|t| {
            t.trim()
                .parse::<f64>()
                .map_err(|e| format!("`{t}` is not a number ({e})"))
        })
        .collect::<Result<Vec<f64>, String>>()
        .map(Floats)
}

fn load(path: &Path) -> anyhow::Result<Arc<Scenario>> {
    Ok(Arc::new(
        Scenario::from_file(path).with_context(|| format!("loading {}", path.display()))?,
    ))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Demo { out, episodes } => {
            let dir = cbfd_clients::demo::run(&cbfd_clients::demo::DemoOptions {
                out_root: out,
                episodes,
            })?;
            println!("results in {}", dir.display());
        }
        Command::Eval { config, state, w } => {
            let sc = load(&config)?;
            let v = cbfd_clients::eval::eval(&sc, &state.0, w.as_ref().map(|w| w.0.as_slice()))?;
            println!("{}", serde_json::to_string_pretty(&v)?);
        }
        Command::Simulate {
            config,
            policy,
            disturbance,
            episodes,
            seed,
            json,
        } => {
            let sc = load(&config)?;
            if episodes == 0 {
                anyhow::bail!("argument `--episodes`: must be >= 1");
            }
            let specs: Vec<DisturbanceSpec> = disturbance
                .iter()
                .map(|d| d.parse())
                .collect::<Result<_, _>>()?;
            let mut out = Vec::new();
            for p in &policy {
                for d in &specs {
                    out.push(cbfd_clients::simulate::run(&sc, p, d, episodes, seed)?);
                }
            }
            if json {
                let v = if out.len() == 1 {
                    serde_json::to_value(&out[0])?
                } else {
                    serde_json::to_value(&out)?
                };
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                print!("{}", cbfd_clients::simulate::table(&out));
            }
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
