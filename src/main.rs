//! `cbfd`: one binary, one subcommand per process or tool. It parses and dispatches;
//! the work lives in the `cbfd-core`, `cbfd-learn`, `cbfd-daemon` and `cbfd-clients`
//! crates. It also names the flag behind a library error (the libraries do not know
//! the command line).

use anyhow::Context;
use cbfd_clients::shard::Merged;
use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::policy::PolicyKind;
use cbfd_core::Scenario;
use cbfd_daemon::children::{
    CommonSpec, ControllerSpec, PlantRunSpec, PlantSpec, RecordSpec, RecordTarget,
};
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
        /// Bench samples per policy.
        #[arg(long, default_value_t = 20000)]
        bench_samples: usize,
    },
    /// Supervisor: starts the controller and the plant, restarts a crashed controller.
    Up {
        #[command(flatten)]
        common: Common,
        #[arg(long, default_value = "exact")]
        policy: PolicyKind,
        #[arg(long)]
        weights: Option<String>,
        /// The network's certificate, for --policy certified.
        #[arg(long)]
        certificate: Option<String>,
        #[command(flatten)]
        run: PlantRun,
        /// Busy-poll in both processes (lowest latency, one core each).
        #[arg(long)]
        spin: bool,
        /// SCHED_FIFO (priority 50) and mlockall in plant and controller; fails soft.
        #[arg(long)]
        rt: bool,
        /// Also start `cbfd record` writing this .rrd file.
        #[arg(long, conflicts_with = "record_connect")]
        record: Option<PathBuf>,
        /// Also start `cbfd record` streaming to this Rerun gRPC server
        /// (rerun+http://HOST:9876/proxy: a viewer, or `rerun --serve-grpc` elsewhere).
        #[arg(long)]
        record_connect: Option<String>,
        /// The recorder logs time series every N-th step.
        #[arg(long, default_value_t = 1)]
        record_every: u64,
        /// The recorder leaves out the footer's chunk index (long recordings).
        #[arg(long)]
        record_no_footer: bool,
        #[arg(long)]
        json: bool,
        /// Extra plant options, e.g. --plant-arg=--trace --plant-arg=FILE.
        #[arg(long = "plant-arg", allow_hyphen_values = true)]
        plant_args: Vec<String>,
        /// Plant processes, each with its own commands and telemetry, all served by
        /// the one controller (DAgger spreads its rollouts over them).
        #[arg(long, default_value_t = 1)]
        plants: usize,
        /// Controller processes; plant k asks controller k mod M (at most --plants).
        #[arg(long, default_value_t = 1)]
        controllers: usize,
    },
    /// The plant process: steps the disturbed dynamics, talks to the controller.
    Plant {
        #[command(flatten)]
        common: Common,
        /// Which plant of `up --plants N` this is (its client id and its own services).
        #[arg(long, default_value_t = 0)]
        plant_index: usize,
        /// N of `up --plants N`: with `--episodes`, this plant flies the episodes whose
        /// index is its index mod N.
        #[arg(long, default_value_t = 1)]
        plants: usize,
        /// Which controller of `up --controllers M` it asks.
        #[arg(long, default_value_t = 0)]
        controller_index: usize,
        #[command(flatten)]
        run: PlantRun,
        #[arg(long)]
        spin: bool,
        /// Fraction of the period to wait for the control (realtime clock).
        #[arg(long, default_value_t = 0.5)]
        deadline: f64,
        /// How long a lockstep step waits for the control, in ms.
        #[arg(long, default_value_t = 50)]
        timeout_ms: u64,
        /// `hold` (the last control) or a control, comma-separated.
        #[arg(long, default_value = "hold", allow_hyphen_values = true)]
        fallback: String,
        /// Write every step as CSV.
        #[arg(long)]
        trace: Option<PathBuf>,
        #[command(flatten)]
        rt: RtArgs,
    },
    /// The bench's baseline: answers each state on the controller's services with an
    /// empty control, computing nothing (started by `cbfd bench`).
    #[command(hide = true)]
    Echo {
        #[command(flatten)]
        common: Common,
        #[arg(long)]
        spin: bool,
    },
    /// The controller process: answers each state with a control.
    Controller {
        #[command(flatten)]
        common: Common,
        #[arg(long, default_value = "exact")]
        policy: PolicyKind,
        #[arg(long)]
        weights: Option<String>,
        /// The network's certificate (`cbfd certify --out DIR` writes
        /// DIR/certificate.safetensors), for --policy certified.
        #[arg(long)]
        certificate: Option<String>,
        /// DAgger's beta, for --policy mix.
        #[arg(long, default_value_t = 1.0)]
        beta: f64,
        #[arg(long)]
        spin: bool,
        /// States with an entry beyond this magnitude are refused.
        #[arg(long, default_value_t = 1e6)]
        state_limit: f64,
        #[command(flatten)]
        rt: RtArgs,
        /// Which controller of `up --controllers M` this is (its own services).
        #[arg(long, default_value_t = 0)]
        controller_index: usize,
    },
    /// Algorithm 1 of the paper: trains the NN to imitate the expert with DAgger.
    Dagger {
        #[arg(long)]
        config: PathBuf,
        /// The run folder (weights per iteration, dataset, table, best.safetensors).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Continue the stopped run in this folder.
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Parallel in-process rollouts instead of the daemon.
        #[arg(long)]
        inproc: bool,
        #[arg(long, default_value = "cbfd")]
        instance: String,
        /// Override the scenario's iteration count N.
        #[arg(long)]
        iterations: Option<usize>,
        /// Falsify every network with this many episodes and train on its worst
        /// cases (overrides dagger.falsify_budget; 0 turns it off).
        #[arg(long)]
        falsify: Option<usize>,
        /// Certify every network with this many boxes, report the verified share,
        /// and train on the witnesses (overrides dagger.certify_boxes; 0 turns it off).
        #[arg(long)]
        certify: Option<usize>,
        /// Write a Rerun recording (with the daemon: every rollout and the metrics).
        #[arg(long)]
        record: Option<PathBuf>,
        /// Plant processes the daemon's rollouts are spread over (starts
        /// `up --plants N` when none serves the instance).
        #[arg(long, default_value_t = 1)]
        plants: usize,
        /// Controller processes serving them (`up --controllers M`).
        #[arg(long, default_value_t = 1)]
        controllers: usize,
        #[arg(long)]
        json: bool,
    },
    /// Latency bench: compute cost per policy and round trips over iceoryx2.
    Bench {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        weights: Option<PathBuf>,
        /// The network's certificate, for the `certified` policy.
        #[arg(long)]
        certificate: Option<PathBuf>,
        /// Comma-separated policies.
        #[arg(long, default_value = "qp,exact,nn,shielded", value_delimiter = ',')]
        policies: Vec<PolicyKind>,
        #[arg(long, default_value_t = 20000)]
        samples: usize,
        /// Compute only, no controller processes.
        #[arg(long)]
        no_round_trip: bool,
        /// Folder for bench.json, bench.md and bench.png.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Records the plant's telemetry of an instance to Rerun (never on the real-time path).
    Record {
        #[command(flatten)]
        common: Common,
        /// The .rrd file (default runs/record-<time>.rrd).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Spawn a Rerun viewer instead.
        #[arg(long)]
        spawn: bool,
        /// Stream to a viewer at this gRPC address.
        #[arg(long)]
        connect: Option<String>,
        /// Log time series every N-th step (the trajectory keeps every step).
        #[arg(long, default_value_t = 1)]
        every: u64,
        /// Leave out the footer's chunk index, which Rerun keeps in memory until the
        /// file closes: for long recordings (`rerun rrd optimize` adds it later).
        #[arg(long)]
        no_footer: bool,
    },
    /// The paper's Figure 1 (PNG) for a run folder of `dagger` or `demo`; the heat
    /// map again for a folder of `evaluate`.
    Plot {
        /// The run folder (holds best.safetensors, dagger/best.safetensors or evaluate.json).
        run: PathBuf,
        /// The scenario (default: the water vehicle).
        #[arg(long, default_value = "config/water_vehicle.toml")]
        config: PathBuf,
    },
    /// The robust HOCBF constraint terms at one state: a table, or JSON with --json.
    Eval {
        #[arg(long)]
        config: PathBuf,
        /// The state, comma-separated (e.g. 8.5,8,0.3).
        #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
        state: Floats,
        /// The disturbance at which to evaluate P(x, w) (default 0).
        #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
        w: Option<Floats>,
        /// Also the control of this network (the deployed f32 kernel) at the state.
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Print the JSON object instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// In-process Monte-Carlo of policies x disturbances.
    Simulate {
        #[arg(long)]
        config: PathBuf,
        /// qp, exact, nominal-qp, nn, shielded or mix; repeat for several.
        #[arg(long, required = true)]
        policy: Vec<PolicyKind>,
        /// The trained network (for nn and shielded).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// none, constant:<w>, random, worst or knots:..; repeat for several.
        #[arg(long, default_value = "none", allow_hyphen_values = true)]
        disturbance: Vec<DisturbanceSpec>,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print JSON (one object, or an array when several runs).
        #[arg(long)]
        json: bool,
        /// Also write every step as CSV (one policy and disturbance only).
        #[arg(long)]
        trace: Option<PathBuf>,
        /// Also write the episodes to a Rerun recording (one policy and disturbance only).
        #[arg(long)]
        record: Option<PathBuf>,
        /// Start every episode from this state instead of sampling X0 (to replay a case).
        #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
        x0: Option<Floats>,
        /// Run only the episodes whose index is K mod N (K/N, or auto/N from
        /// JOB_COMPLETION_INDEX or SLURM_ARRAY_TASK_ID) and write shard-K-of-N.json
        /// into --out, for `cbfd merge`.
        #[arg(long, value_parser = cbfd_clients::shard::parse, requires = "out")]
        shard: Option<cbfd_core::simulate::Shard>,
        /// Where a shard's result goes (with --shard).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The safety matrix: policies x disturbances, as a table, JSON and a PNG heat map.
    Evaluate {
        #[arg(long)]
        config: PathBuf,
        /// The trained network; adds nn and shielded to the matrix.
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Episodes per cell.
        #[arg(long, default_value_t = 1000)]
        episodes: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Repeat to choose (default: qp, exact, nominal-qp, and nn, shielded with --weights).
        #[arg(long)]
        policy: Vec<PolicyKind>,
        /// Repeat to choose (default: none, constant at both ends of W, random, worst).
        #[arg(long, allow_hyphen_values = true)]
        disturbance: Vec<DisturbanceSpec>,
        /// Where evaluate.md, evaluate.json and evaluate.png go (with --shard, the
        /// shard's result).
        #[arg(long, default_value = "runs/evaluate")]
        out: PathBuf,
        /// Print the cells as JSON instead of the table.
        #[arg(long)]
        json: bool,
        /// Run only the episodes whose index is K mod N of every cell (K/N, or auto/N
        /// from JOB_COMPLETION_INDEX or SLURM_ARRAY_TASK_ID) and write
        /// shard-K-of-N.json into --out, for `cbfd merge`.
        #[arg(long, value_parser = cbfd_clients::shard::parse)]
        shard: Option<cbfd_core::simulate::Shard>,
    },
    /// Merges the shards of a `simulate`, `evaluate`, `falsify` or `certify` run
    /// (files, or folders of shard-*.json): the unsharded run's output, bit for bit.
    Merge {
        #[arg(required = true)]
        paths: Vec<PathBuf>,
        /// Where the merged run's files go: evaluate.{md,json,png} (default
        /// runs/evaluate), certify.{json,md,png} (default runs/certify), falsify.json
        /// (none by default).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Proves (or refutes) the network's robust CBF condition over a region, box by box.
    Certify {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        weights: PathBuf,
        /// The region, LOWER..UPPER with comma-separated bounds (default: the scenario's
        /// [certify] box, else X0 widened to the obstacle field and the goal).
        #[arg(long, value_parser = parse_region, allow_hyphen_values = true)]
        region: Option<Region>,
        /// Boxes to evaluate at most.
        #[arg(long, default_value_t = 20_000)]
        max_boxes: usize,
        /// States drawn per box (a witness, the box's share of the union set K).
        #[arg(long, default_value_t = 16)]
        samples_per_box: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Seconds the controller holds its control, whose sampled-data margin the
        /// proof includes (default: the scenario's dt; 0: the continuous-time rows).
        #[arg(long)]
        hold: Option<f64>,
        /// Where certify.json, certify.md and certify.png go.
        #[arg(long, default_value = "runs/certify")]
        out: PathBuf,
        /// Also write the boxes as a layer of the map to this Rerun recording.
        #[arg(long)]
        record: Option<PathBuf>,
        #[arg(long)]
        json: bool,
        /// Cut the region into this many equal slabs, each its own branch and bound
        /// with its share of the boxes, run in parallel (default 1; with --shard, N).
        #[arg(long)]
        parts: Option<usize>,
        /// Run only the parts whose index is K mod N (K/N, or auto/N from
        /// JOB_COMPLETION_INDEX or SLURM_ARRAY_TASK_ID) and write shard-K-of-N.json
        /// into --out, for `cbfd merge`.
        #[arg(long, value_parser = cbfd_clients::shard::parse, conflicts_with = "record")]
        shard: Option<cbfd_core::simulate::Shard>,
    },
    /// Searches initial states and disturbance signals for a policy's worst case.
    Falsify {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        policy: PolicyKind,
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Episodes to run in all.
        #[arg(long, default_value_t = 2000)]
        budget: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Seconds between the knots of the disturbance signal.
        #[arg(long, default_value_t = 0.5)]
        knot_period: f64,
        /// Bound on |dw/dt| (default: the scenario's disturbance.rate_bound, else twice
        /// the width of W per second).
        #[arg(long)]
        lipschitz: Option<f64>,
        /// How many random candidates are refined.
        #[arg(long, default_value_t = 4)]
        elites: usize,
        /// Search all of X0, also the states outside the safe set C_1 n .. n C_m
        /// from which the robust CBF guarantees nothing.
        #[arg(long)]
        anywhere: bool,
        /// Write the report, with the replay command, to this JSON file (with
        /// --shard: the folder of the shard's result).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
        /// Split the budget into this many independent searches, each with its own
        /// seed and elites; the report keeps the worst of all (default 1; with
        /// --shard, N).
        #[arg(long)]
        islands: Option<usize>,
        /// Run only the islands whose index is K mod N (K/N, or auto/N from
        /// JOB_COMPLETION_INDEX or SLURM_ARRAY_TASK_ID) and write shard-K-of-N.json
        /// into --out, for `cbfd merge`.
        #[arg(long, value_parser = cbfd_clients::shard::parse, requires = "out")]
        shard: Option<cbfd_core::simulate::Shard>,
    },
}

/// What every daemon process is told.
#[derive(clap::Args, Clone)]
struct Common {
    #[arg(long)]
    config: PathBuf,
    /// The instance: its services are cbfd/<instance>/*.
    #[arg(long, default_value = "cbfd")]
    instance: String,
}

impl Common {
    fn spec(&self) -> CommonSpec {
        CommonSpec {
            config: self.config.clone(),
            instance: self.instance.clone(),
        }
    }
}

/// What the plant runs; `up` forwards it to the plant it starts.
#[derive(clap::Args, Clone)]
struct PlantRun {
    #[arg(long, default_value = "realtime", value_parser = ["realtime", "lockstep"])]
    clock: String,
    /// Run N episodes from X0 samples, print the summary and exit (else serve commands).
    #[arg(long)]
    episodes: Option<usize>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value = "random", allow_hyphen_values = true)]
    disturbance: DisturbanceSpec,
    /// Plant rate override in Hz (the integration step follows).
    #[arg(long)]
    rate: Option<f64>,
    /// Lockstep only: every step waits for its control (no deadline, no fallback).
    #[arg(long)]
    strict: bool,
}

impl PlantRun {
    fn spec(&self) -> PlantRunSpec {
        PlantRunSpec {
            clock: parse_clock(&self.clock),
            episodes: self.episodes,
            seed: self.seed,
            disturbance: self.disturbance.clone(),
            rate_hz: self.rate,
            strict: self.strict,
        }
    }
}

#[derive(clap::Args, Clone)]
struct RtArgs {
    /// Pin to this CPU (fails soft).
    #[arg(long)]
    cpu: Option<usize>,
    /// SCHED_FIFO priority (fails soft).
    #[arg(long)]
    fifo: Option<i32>,
    /// mlockall (fails soft).
    #[arg(long)]
    mlock: bool,
}

impl RtArgs {
    fn options(&self) -> cbfd_daemon::rt::RtOptions {
        cbfd_daemon::rt::RtOptions {
            cpu: self.cpu,
            fifo_priority: self.fifo,
            mlockall: self.mlock,
        }
    }
}

fn parse_clock(s: &str) -> cbfd_daemon::plant::Clock {
    if s == "lockstep" {
        cbfd_daemon::plant::Clock::Lockstep
    } else {
        cbfd_daemon::plant::Clock::Realtime
    }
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

#[derive(Clone, Debug)]
struct Region(Vec<f64>, Vec<f64>);

fn parse_region(s: &str) -> Result<Region, String> {
    let (lo, hi) = s
        .split_once("..")
        .ok_or_else(|| format!("`{s}` is not LOWER..UPPER"))?;
    let (lo, hi) = (parse_list(lo)?.0, parse_list(hi)?.0);
    if lo.len() != hi.len() {
        return Err(format!("{} lower bounds, {} upper", lo.len(), hi.len()));
    }
    if lo.len() > cbfd_core::limits::MAX_STATES {
        return Err(format!("at most {} states", cbfd_core::limits::MAX_STATES));
    }
    // NaN bounds are refused too: only finite `lo <= hi` passes.
    if let Some(i) =
        (0..lo.len()).find(|i| !(lo[*i].is_finite() && hi[*i].is_finite()) || lo[*i] > hi[*i])
    {
        return Err(format!(
            "bound {i}: {} .. {} is not a finite range",
            lo[i], hi[i]
        ));
    }
    Ok(Region(lo, hi))
}

fn load(path: &Path) -> anyhow::Result<Scenario> {
    Scenario::from_file(path).with_context(|| format!("loading {}", path.display()))
}

/// The flag behind each name a library gives a malformed value
/// ([`cbfd_core::Error::Argument`]).
const FLAGS: &[(&str, &str)] = &[
    ("budget", "--budget"),
    ("knot period", "--knot-period"),
    ("lipschitz", "--lipschitz"),
    ("elites", "--elites"),
    ("region", "--anywhere"),
    ("certify region", "--region"),
    ("x0", "--x0"),
    ("state", "--state"),
    ("weights", "--weights"),
    ("policy", "--policy"),
    ("disturbance", "--disturbance"),
    ("beta", "--beta"),
];

/// The message for the user: a library's argument error gets its flag.
fn user_message(e: &anyhow::Error) -> String {
    let arg = e
        .chain()
        .find_map(|c| match c.downcast_ref::<cbfd_core::Error>() {
            Some(cbfd_core::Error::Argument { what, .. }) => FLAGS
                .iter()
                .find(|(name, _)| name == what)
                .map(|(_, flag)| *flag),
            _ => None,
        });
    match arg {
        Some(flag) => format!("argument `{flag}`: {e:#}"),
        None => format!("{e:#}"),
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Demo {
            out,
            episodes,
            bench_samples,
        } => {
            cbfd_clients::demo::run(&cbfd_clients::demo::DemoOptions {
                out_root: out,
                episodes,
                bench_samples,
            })?;
        }
        Command::Up {
            common,
            policy,
            weights,
            certificate,
            run,
            spin,
            rt,
            record,
            record_connect,
            record_every,
            record_no_footer,
            json,
            plant_args,
            plants,
            controllers,
        } => {
            let sc = load(&common.config)?;
            let episodes = run.episodes;
            cbfd_daemon::children::check_counts(
                plants,
                controllers,
                record.is_some() || record_connect.is_some(),
            )?;
            // Fail here, with the real message, rather than in a restart loop.
            cbfd_daemon::policies::build(
                policy,
                sc.model.clone(),
                weights.as_deref(),
                certificate.as_deref(),
                1.0,
                sc.run.dagger.label_margin,
            )?;
            let realtime = if rt {
                cbfd_daemon::children::up_realtime()
            } else {
                cbfd_daemon::rt::RtOptions::default()
            };
            let report = cbfd_daemon::supervisor::run(
                cbfd_daemon::supervisor::UpOptions {
                    instance: cbfd_daemon::services::Instance::new(&common.instance)?,
                    common: common.spec(),
                    controller: ControllerSpec {
                        index: 0,
                        policy,
                        weights,
                        certificate,
                        spin,
                        realtime: realtime.clone(),
                    },
                    controllers,
                    plant: PlantSpec {
                        index: 0,
                        count: plants,
                        controller: 0,
                        run: run.spec(),
                        spin,
                        realtime,
                        extra: plant_args,
                    },
                    plants,
                    recorder: record
                        .map(RecordTarget::File)
                        .or(record_connect.map(RecordTarget::Connect))
                        .map(|target| RecordSpec {
                            target,
                            every: record_every,
                            no_footer: record_no_footer,
                        }),
                    ready_timeout: std::time::Duration::from_secs(10),
                },
                sc.model.system.n(),
            )?;
            if episodes.is_some() {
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
                    .collect::<anyhow::Result<Vec<_>>>()?;
                let all =
                    cbfd_daemon::plant::PlantReport::merge(&reports).context("no plant ran")?;
                let mut v = all.to_json(policy.as_str());
                v["plants"] = plants.into();
                v["controllers"] = controllers.into();
                v["controller_restarts"] = report.controller_restarts.into();
                v["stale_nodes_cleaned"] = report.stale_nodes_cleaned.into();
                if json {
                    println!("{}", serde_json::to_string_pretty(&v)?);
                } else {
                    let s: cbfd_core::simulate::Summary = serde_json::from_value(v.clone())?;
                    print!("{}", cbfd_clients::simulate::table(&[s]));
                    println!(
                        "deadline misses {}, refused steps {}, controller restarts {}, {:.0} steps/s over {plants} plant(s)",
                        v["deadline_misses"], v["refused_steps"], v["controller_restarts"],
                        v["steps_per_s"].as_f64().unwrap_or(0.0)
                    );
                }
            }
        }
        Command::Plant {
            common,
            plant_index,
            plants,
            controller_index,
            run,
            spin,
            deadline,
            timeout_ms,
            fallback,
            trace,
            rt,
        } => {
            let PlantRun {
                clock,
                episodes,
                seed,
                disturbance,
                rate,
                strict,
            } = run;
            let sc = load(&common.config)?;
            let fallback = if fallback == "hold" {
                cbfd_daemon::plant::Fallback::Hold
            } else {
                let u = parse_list(&fallback)
                    .map_err(|e| anyhow::anyhow!("argument `--fallback`: {e}"))?
                    .0;
                cbfd_daemon::plant::Fallback::Constant(u)
            };
            let options = cbfd_daemon::plant::PlantOptions {
                instance: cbfd_daemon::services::Instance::new(&common.instance)?,
                index: plant_index,
                plants,
                controller: controller_index,
                model: sc.model.clone(),
                horizon: sc.run.horizon,
                clock: parse_clock(&clock),
                rate_hz: rate,
                spin,
                deadline_fraction: deadline,
                lockstep_timeout: std::time::Duration::from_millis(timeout_ms),
                strict,
                fallback,
                episodes,
                seed,
                disturbance,
                trace,
                realtime: rt.options(),
            };
            options.check().map_err(|e| match e {
                cbfd_daemon::plant::OptionError::Invalid { option, message } => {
                    anyhow::anyhow!("argument `--{option}`: {message}")
                }
                other => other.into(),
            })?;
            if let Some(report) = cbfd_daemon::plant::run(options)? {
                // The summary, and the exact report `up` merges over its plants.
                let mut v = report.to_json("daemon");
                v["report"] = serde_json::to_value(&report)?;
                println!("{}", serde_json::to_string(&v)?);
            }
        }
        Command::Echo { common, spin } => {
            cbfd_daemon::echo::run(
                &cbfd_daemon::services::Instance::new(&common.instance)?,
                spin,
            )?;
        }
        Command::Controller {
            common,
            policy,
            weights,
            certificate,
            beta,
            spin,
            state_limit,
            rt,
            controller_index,
        } => {
            let sc = load(&common.config)?;
            cbfd_daemon::rt::apply(&rt.options(), "controller");
            let (model, margin) = (sc.model.clone(), sc.run.dagger.label_margin);
            let factory = move |kind, weights: Option<&str>, beta| {
                let certificate = certificate.as_deref();
                cbfd_daemon::policies::build(
                    kind,
                    model.clone(),
                    weights,
                    certificate,
                    beta,
                    margin,
                )
            };
            cbfd_daemon::controller::run(
                cbfd_daemon::controller::ControllerOptions {
                    instance: cbfd_daemon::services::Instance::new(&common.instance)?,
                    model: sc.model.clone(),
                    policy,
                    weights,
                    beta,
                    spin,
                    index: controller_index,
                    state_limit,
                },
                &factory,
            )?;
        }
        Command::Dagger {
            config,
            out,
            resume,
            inproc,
            instance,
            iterations,
            falsify,
            certify,
            record,
            plants,
            controllers,
            json,
        } => {
            let (dir, resuming) = match (out, resume) {
                (_, Some(r)) => (r, true),
                (Some(o), None) => (o, false),
                (None, None) => {
                    anyhow::bail!("argument `--out DIR` (or `--resume DIR`) is required")
                }
            };
            let t0 = std::time::Instant::now();
            let select = cbfd_core::Scenario::from_file(&config)?.run.dagger.select;
            let reports = cbfd_clients::dagger::run(&cbfd_clients::dagger::DaggerOptions {
                config,
                out: dir.clone(),
                inproc,
                resume: resuming,
                instance,
                iterations,
                falsify,
                certify,
                quiet: json,
                record,
                plants,
                controllers,
            })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&reports)?);
            } else {
                print!("{}", cbfd_clients::dagger::table(&reports, select));
                println!(
                    "best network: {} ({:.1} s)",
                    dir.join("best.safetensors").display(),
                    t0.elapsed().as_secs_f64()
                );
            }
        }
        Command::Bench {
            config,
            weights,
            certificate,
            policies,
            samples,
            no_round_trip,
            out,
            json,
        } => {
            let (report, text) = cbfd_clients::bench::run(&cbfd_clients::bench::BenchOptions {
                config,
                weights,
                certificate,
                policies,
                samples,
                round_trip: !no_round_trip,
                out,
            })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{text}");
            }
        }
        Command::Record {
            common,
            out,
            spawn,
            connect,
            every,
            no_footer,
        } => {
            let sc = load(&common.config)?;
            let sink = cbfd_clients::record::sink_from(out, spawn, connect, no_footer)?;
            cbfd_clients::record::run_process(sc.model, &common.instance, &sink, every)?;
        }
        Command::Plot { run, config } => {
            if let Some(png) = cbfd_clients::evaluate::redraw(&run)? {
                println!("{}", png.display());
                return Ok(());
            }
            let sc = load(&config)?;
            let weights = [
                run.join("best.safetensors"),
                run.join("dagger/best.safetensors"),
            ]
            .into_iter()
            .find(|p| p.exists())
            .ok_or_else(|| {
                anyhow::anyhow!("argument `RUN`: no best.safetensors in {}", run.display())
            })?;
            let mlp = cbfd_clients::weights::load(&weights, &sc.model)?;
            let (a, b) = cbfd_clients::demo::figure1(&sc, &mlp, &run)?;
            println!("{}\n{}", a.display(), b.display());
        }
        Command::Eval {
            config,
            state,
            w,
            weights,
            json,
        } => {
            let sc = load(&config)?;
            let mlp = cbfd_clients::weights::load_opt(weights.as_deref(), &sc.model)?;
            let mut v =
                cbfd_clients::eval::eval(&sc.model, &state.0, w.as_ref().map(|w| w.0.as_slice()))?;
            if let Some(mlp) = mlp {
                let mut u = vec![0.0; sc.model.system.m()];
                mlp.forward(&state.0, &mut u);
                v["network_u"] = u.into();
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                print!("{}", cbfd_clients::eval::table(&v));
            }
        }
        Command::Simulate {
            config,
            policy,
            disturbance,
            episodes,
            seed,
            json,
            trace,
            record,
            weights,
            x0,
            shard,
            out: shard_out,
        } => {
            let mut sc = load(&config)?;
            if let Some(x0) = &x0 {
                sc.model = Arc::new(sc.model.with_initial_state(&x0.0)?);
            }
            let weights_path = weights;
            let weights = cbfd_clients::weights::load_opt(weights_path.as_deref(), &sc.model)?;
            if episodes == 0 {
                anyhow::bail!("argument `--episodes`: must be >= 1");
            }
            if (trace.is_some() || record.is_some())
                && (policy.len() != 1 || disturbance.len() != 1)
            {
                anyhow::bail!("arguments `--trace`/`--record`: need exactly one --policy and one --disturbance");
            }
            if let (Some(shard), Some(dir)) = (shard, &shard_out) {
                if trace.is_some() || record.is_some() {
                    anyhow::bail!("argument `--shard`: --trace and --record take the whole run");
                }
                let path = cbfd_clients::shard::Run {
                    command: "simulate",
                    config: &config,
                    scenario: &sc,
                    weights_path: weights_path.as_deref(),
                    weights: weights.as_ref(),
                    policies: &policy,
                    disturbances: &disturbance,
                    episodes,
                    seed,
                }
                .run_shard(shard, dir)?;
                eprintln!("wrote {}", path.display());
                return Ok(());
            }
            if let Some(path) = &trace {
                let text = cbfd_clients::simulate::trace(
                    &sc,
                    policy[0],
                    weights.as_ref(),
                    &disturbance[0],
                    episodes,
                    seed,
                )?;
                cbfd_clients::files::write_atomic(path, text.as_bytes())?;
            }
            if let Some(path) = &record {
                cbfd_clients::simulate::record(
                    &sc,
                    policy[0],
                    weights.as_ref(),
                    &disturbance[0],
                    episodes,
                    seed,
                    &cbfd_clients::record::Sink::File(path.clone()),
                )?
                .finish()?;
            }
            let mut out = Vec::new();
            for &p in &policy {
                for d in &disturbance {
                    out.push(cbfd_clients::simulate::run(
                        &sc,
                        p,
                        weights.as_ref(),
                        d,
                        episodes,
                        seed,
                    )?);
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
        Command::Evaluate {
            config,
            weights,
            episodes,
            seed,
            policy,
            disturbance,
            out,
            json,
            shard,
        } => {
            let sc = load(&config)?;
            if episodes == 0 {
                anyhow::bail!("argument `--episodes`: must be >= 1");
            }
            let weights_path = weights;
            let weights = cbfd_clients::weights::load_opt(weights_path.as_deref(), &sc.model)?;
            let policies = if policy.is_empty() {
                cbfd_clients::evaluate::default_policies(weights.is_some())
            } else {
                policy
            };
            let specs = if disturbance.is_empty() {
                cbfd_clients::evaluate::default_disturbances(&sc.model)
            } else {
                disturbance
            };
            if let Some(shard) = shard {
                let path = cbfd_clients::shard::Run {
                    command: "evaluate",
                    config: &config,
                    scenario: &sc,
                    weights_path: weights_path.as_deref(),
                    weights: weights.as_ref(),
                    policies: &policies,
                    disturbances: &specs,
                    episodes,
                    seed,
                }
                .run_shard(shard, &out)?;
                eprintln!("wrote {}", path.display());
                return Ok(());
            }
            let cells = cbfd_clients::evaluate::run(
                &sc,
                &policies,
                &specs,
                weights.as_ref(),
                episodes,
                seed,
                |s, secs| {
                    eprintln!(
                        "{} x {}: {} reached, {} collisions ({secs:.1} s)",
                        s.policy, s.disturbance, s.reached, s.collisions
                    )
                },
            )?;
            cbfd_clients::evaluate::write(&out, &cells)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&cells)?);
            } else {
                print!("{}", cbfd_clients::simulate::table(&cells));
                eprintln!("wrote {}/evaluate.{{md,json,png}}", out.display());
            }
        }
        Command::Merge { paths, out, json } => {
            let (run, merged) = cbfd_clients::shard::merge(&paths)?;
            let config = PathBuf::from(&run.config_path);
            match merged {
                Merged::Cells(cells) => {
                    let out = out.unwrap_or_else(|| "runs/evaluate".into());
                    if run.command == "evaluate" {
                        cbfd_clients::evaluate::write(&out, &cells)?;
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
                        print!("{}", cbfd_clients::simulate::table(&cells));
                        if run.command == "evaluate" {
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
                    print_falsify(&config, policy, weights.as_deref(), &report, out, json)?;
                }
                Merged::Certify(report) => {
                    let out = out.unwrap_or_else(|| "runs/certify".into());
                    // The picture draws the scenario: its file must be the shards' own.
                    let digest = cbfd_clients::shard::digest_file(&config).with_context(|| {
                        format!("the certificate's scenario `{}`", config.display())
                    })?;
                    if digest != run.config_digest {
                        anyhow::bail!(
                            "{}: not the scenario file the shards ran (its digest differs)",
                            config.display()
                        );
                    }
                    let sc = load(&config)?;
                    // The lookup file needs the network: the shards' weights file, if it
                    // is still the one they certified.
                    let mlp = match (&run.weights_path, &run.weights_digest) {
                        (Some(path), Some(digest))
                            if cbfd_clients::shard::digest_file(Path::new(path))
                                .ok()
                                .as_ref()
                                == Some(digest) =>
                        {
                            Some(cbfd_clients::weights::load(Path::new(path), &sc.model)?)
                        }
                        _ => {
                            eprintln!(
                                "no certificate.safetensors: the shards' weights file is gone or changed"
                            );
                            None
                        }
                    };
                    let v = cbfd_clients::certify::write(
                        &config,
                        &sc,
                        mlp.as_deref(),
                        &report,
                        &out,
                        None,
                    )?;
                    print_certify(&config, &report, &v, &out, mlp.is_some(), json)?;
                }
            }
        }
        Command::Certify {
            config,
            weights,
            region,
            max_boxes,
            samples_per_box,
            seed,
            hold,
            out,
            record,
            json,
            parts,
            shard,
        } => {
            let sc = load(&config)?;
            let mlp = cbfd_clients::weights::load(&weights, &sc.model)?;
            let region = region.map(|Region(lo, hi)| cbfd_core::system::BoxSet::new(&lo, &hi));
            let settings = cbfd_core::certify::CertifySettings {
                max_boxes,
                samples_per_box,
                seed,
                hold,
                parts: parts.unwrap_or(shard.map_or(1, |s| s.count)),
                ..Default::default()
            };
            if let Some(shard) = shard {
                let path = cbfd_clients::certify::run_shard(
                    &config, &sc, &weights, &mlp, region, &settings, shard, &out,
                )?;
                eprintln!("wrote {}", path.display());
                return Ok(());
            }
            let (report, v) = cbfd_clients::certify::run(
                &config,
                &sc,
                &mlp,
                region,
                &settings,
                &out,
                record.as_deref(),
            )?;
            print_certify(&config, &report, &v, &out, true, json)?;
        }
        Command::Falsify {
            config,
            policy,
            weights,
            budget,
            seed,
            knot_period,
            lipschitz,
            elites,
            anywhere,
            out,
            json,
            islands,
            shard,
        } => {
            let sc = load(&config)?;
            let mlp = cbfd_clients::weights::load_opt(weights.as_deref(), &sc.model)?;
            let settings = cbfd_core::falsify::FalsifySettings::builder()
                .budget(budget)
                .seed(seed)
                .knot_period(knot_period)
                .lipschitz(lipschitz)
                .elites(elites)
                .anywhere(anywhere)
                .islands(islands.unwrap_or(shard.map_or(1, |s| s.count)))
                .build();
            if let (Some(shard), Some(dir)) = (shard, &out) {
                let path = cbfd_clients::falsify::run_shard(
                    &config,
                    &sc,
                    policy,
                    weights.as_deref(),
                    mlp.as_ref(),
                    &settings,
                    shard,
                    dir,
                )?;
                eprintln!("wrote {}", path.display());
                return Ok(());
            }
            let report = cbfd_clients::falsify::run(&sc, policy, mlp.as_ref(), &settings)?;
            print_falsify(&config, policy, weights.as_deref(), &report, out, json)?;
        }
    }
    Ok(())
}

/// What `cbfd falsify` prints (and writes to `out`), also for merged shards.
fn print_falsify(
    config: &Path,
    policy: PolicyKind,
    weights: Option<&Path>,
    report: &cbfd_core::falsify::FalsifyReport,
    out: Option<PathBuf>,
    json: bool,
) -> anyhow::Result<()> {
    let replay =
        cbfd_clients::falsify::replay_command(config, policy, weights, &report.findings[0]);
    let v = cbfd_clients::falsify::report_json(policy, report, &replay)?;
    if let Some(path) = &out {
        cbfd_clients::files::write_atomic(path, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print!("{}", cbfd_clients::falsify::summary(policy, report));
        println!("replay: {replay}");
    }
    Ok(())
}

/// What `cbfd certify` prints, also for merged shards.
fn print_certify(
    config: &Path,
    report: &cbfd_core::certify::CertifyReport,
    v: &serde_json::Value,
    out: &Path,
    wrote_lookup: bool,
    json: bool,
) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(v)?);
    } else {
        print!("{}", cbfd_clients::certify::summary(config, report));
        let lookup = if wrote_lookup {
            " and certificate.safetensors"
        } else {
            ""
        };
        println!("\nwrote {}/certify.{{json,md,png}}{lookup}", out.display());
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", user_message(&e));
            ExitCode::from(2)
        }
    }
}

#[cfg(test)]
mod tests {
    //! Every child spec, rendered by `cbfd_daemon::children` and parsed back by this
    //! CLI, is the spec it was: the one renderer and the parser agree.
    use super::*;
    use cbfd_daemon::children::{ChildSpec, UpSpec};
    use cbfd_daemon::plant::Clock;
    use cbfd_daemon::rt::RtOptions;

    fn parse(spec: &ChildSpec) -> Command {
        let args = std::iter::once("cbfd".into()).chain(spec.args());
        match Cli::try_parse_from(args) {
            Ok(cli) => cli.command,
            Err(e) => panic!("{spec:?} does not parse: {e}"),
        }
    }

    fn common() -> CommonSpec {
        CommonSpec {
            config: "config/water_vehicle.toml".into(),
            instance: "spec-test".into(),
        }
    }

    fn run_spec() -> PlantRunSpec {
        PlantRunSpec {
            clock: Clock::Lockstep,
            episodes: Some(7),
            seed: 42,
            disturbance: "knots:0.5:0.1,-0.033333333333333333,0.05".parse().unwrap(),
            rate_hz: Some(333.3),
            strict: true,
        }
    }

    #[test]
    fn every_child_spec_parses_back_to_itself() {
        let rt = RtOptions {
            cpu: Some(1),
            fifo_priority: Some(50),
            mlockall: true,
        };
        let controller = ControllerSpec {
            index: 2,
            policy: PolicyKind::Certified,
            weights: Some("runs/x/best.safetensors".into()),
            certificate: Some("runs/x/certificate.safetensors".into()),
            spin: true,
            realtime: rt.clone(),
        };
        match parse(&ChildSpec::Controller(common(), controller.clone())) {
            Command::Controller {
                common: c,
                policy,
                weights,
                certificate,
                spin,
                rt: r,
                controller_index,
                ..
            } => {
                assert_eq!(c.spec(), common());
                let back = ControllerSpec {
                    index: controller_index,
                    policy,
                    weights,
                    certificate,
                    spin,
                    realtime: r.options(),
                };
                assert_eq!(back, controller);
            }
            _ => panic!("not a controller"),
        }
        for spin in [false, true] {
            match parse(&ChildSpec::Echo(common(), spin)) {
                Command::Echo { common: c, spin: s } => {
                    assert_eq!((c.spec(), s), (common(), spin));
                }
                _ => panic!("not an echo"),
            }
        }
        let plant = PlantSpec {
            index: 3,
            count: 4,
            controller: 1,
            run: run_spec(),
            spin: true,
            realtime: rt.clone(),
            extra: vec!["--timeout-ms".into(), "70".into()],
        };
        match parse(&ChildSpec::Plant(common(), plant.clone())) {
            Command::Plant {
                common: c,
                plant_index,
                plants,
                controller_index,
                run,
                spin,
                rt: r,
                timeout_ms,
                ..
            } => {
                assert_eq!(c.spec(), common());
                assert_eq!((plant_index, plants, controller_index), (3, 4, 1));
                assert_eq!(run.spec(), plant.run);
                assert_eq!((spin, r.options(), timeout_ms), (true, rt.clone(), 70));
            }
            _ => panic!("not a plant"),
        }
        let record = RecordSpec {
            target: RecordTarget::File("runs/r.rrd".into()),
            every: 10,
            no_footer: true,
        };
        let url = "rerun+http://10.0.0.2:9876/proxy".to_string();
        for target in [record.target.clone(), RecordTarget::Connect(url.clone())] {
            let r = RecordSpec {
                target,
                ..record.clone()
            };
            match parse(&ChildSpec::Record(common(), r.clone())) {
                Command::Record {
                    common: c,
                    out,
                    connect,
                    every,
                    no_footer,
                    ..
                } => {
                    assert_eq!(c.spec(), common());
                    let target = out
                        .map(RecordTarget::File)
                        .or(connect.map(RecordTarget::Connect));
                    assert_eq!((target, every, no_footer), (Some(r.target), 10, true));
                }
                _ => panic!("not a recorder"),
            }
        }
        let up = UpSpec {
            plants: 1,
            controllers: 1,
            controller: ControllerSpec {
                realtime: cbfd_daemon::children::up_realtime(),
                ..controller
            },
            run: run_spec(),
            spin: true,
            record: Some(record),
            json: true,
        };
        match parse(&ChildSpec::Up(common(), up.clone())) {
            Command::Up {
                common: c,
                policy,
                weights,
                certificate,
                run,
                spin,
                rt,
                record,
                record_every,
                record_no_footer,
                json,
                ..
            } => {
                assert_eq!(c.spec(), common());
                assert_eq!(
                    (policy, weights, certificate),
                    (
                        up.controller.policy,
                        up.controller.weights.clone(),
                        up.controller.certificate.clone()
                    )
                );
                assert_eq!(run.spec(), up.run);
                assert!(spin && rt && json && record_no_footer);
                let r = up.record.clone().unwrap();
                assert_eq!(
                    (record.map(RecordTarget::File), record_every),
                    (Some(r.target), r.every)
                );
            }
            _ => panic!("not up"),
        }
        let streaming = UpSpec {
            record: Some(RecordSpec {
                target: RecordTarget::Connect(url.clone()),
                every: 1,
                no_footer: false,
            }),
            ..up
        };
        match parse(&ChildSpec::Up(common(), streaming.clone())) {
            Command::Up {
                record,
                record_connect,
                plants,
                ..
            } => assert_eq!((record, record_connect, plants), (None, Some(url), 1)),
            _ => panic!("not up"),
        }
        let many = UpSpec {
            plants: 4,
            controllers: 2,
            record: None,
            ..streaming
        };
        match parse(&ChildSpec::Up(common(), many)) {
            Command::Up {
                plants,
                controllers,
                ..
            } => assert_eq!((plants, controllers), (4, 2)),
            _ => panic!("not up"),
        }
    }
}
