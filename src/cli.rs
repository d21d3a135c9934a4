//! The command line: one clap type per command, and the pure conversions of what was
//! parsed into the specs the crates take (`cbfd_daemon::children` renders those specs
//! back into this command line; a test here parses every rendering back).

use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::policy::PolicyKind;
use cbfd_core::shard::Shard;
use cbfd_daemon::children::{
    CommonSpec, ControllerSpec, PlantRunSpec, RecordSpec, RecordTarget, UpSpec,
};
use cbfd_daemon::plant::{Clock, Fallback};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "cbfd",
    version,
    about = "Robust CBF controllers and their NN imitators over iceoryx2"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// The main job: runs cbfd end to end on the embedded paper scenarios.
    Demo(DemoArgs),
    /// Supervisor: starts the controller and the plant, restarts a crashed controller.
    Up(UpArgs),
    /// The plant process: steps the disturbed dynamics, talks to the controller.
    Plant(PlantArgs),
    /// The bench's baseline: answers each state on the controller's services with an
    /// empty control, computing nothing (started by `cbfd bench`).
    #[command(hide = true)]
    Echo(EchoArgs),
    /// The controller process: answers each state with a control.
    Controller(ControllerArgs),
    /// Algorithm 1 of the paper: trains the NN to imitate the expert with DAgger.
    Dagger(DaggerArgs),
    /// Trains one network on a dataset (a DAgger run's `dataset.safetensors`) with the
    /// scenario's `[nn]` settings, from fresh weights or from `--warm`.
    Train(TrainArgs),
    /// Latency bench: compute cost per policy and round trips over iceoryx2.
    Bench(BenchArgs),
    /// Records the plant's telemetry of an instance to Rerun (never on the real-time path).
    Record(RecordArgs),
    /// The paper's Figure 1 (PNG) for a run folder of `dagger` or `demo`; the heat
    /// map again for a folder of `evaluate`.
    Plot(PlotArgs),
    /// The robust HOCBF constraint terms at one state: a table, or JSON with --json.
    Eval(EvalArgs),
    /// In-process Monte-Carlo of policies x disturbances.
    Simulate(SimulateArgs),
    /// The safety matrix: policies x disturbances, as a table, JSON and a PNG heat map.
    Evaluate(EvaluateArgs),
    /// Merges the shards of a `simulate`, `evaluate`, `falsify` or `certify` run
    /// (files, or folders of shard-*.json): the unsharded run's output, bit for bit.
    Merge(MergeArgs),
    /// Proves (or refutes) the network's robust CBF condition over a region, box by box.
    Certify(CertifyArgs),
    /// Proves a certificate's boxes again on an arithmetic of its own (a second
    /// program sharing only the file formats); fails if a claimed proof does not hold.
    CheckCertificate(CheckCertificateArgs),
    /// Searches initial states and disturbance signals for a policy's worst case.
    Falsify(FalsifyArgs),
    /// Reads a network trained in PyTorch (an nn.Sequential's state_dict, saved with
    /// safetensors) into a weights file for the scenario, which every command runs.
    ImportTorch(ImportTorchArgs),
    /// The controller and the plant as ROS 2 nodes (DDS; no ROS installation needed).
    #[command(subcommand)]
    Ros2(Ros2Command),
}

#[derive(clap::Subcommand)]
pub enum Ros2Command {
    /// Answers each state on <namespace>/state with a control on <namespace>/control,
    /// and a diagnostic on <namespace>/diagnostics.
    Controller(Ros2ControllerArgs),
    /// Steps the disturbed dynamics, writes <namespace>/state, applies <namespace>/control.
    Plant(Ros2PlantArgs),
    /// The state-to-control round trip over DDS against a controller node it starts.
    Bench(Ros2BenchArgs),
    /// A safety filter: the robust CBF QP between a planner's cmd_vel_nominal and the
    /// robot's cmd_vel, for each state on odom (docs/ros2.md).
    Filter(Ros2FilterArgs),
}

/// Where a ROS 2 node is: its scenario, DDS domain and namespace.
#[derive(clap::Args, Clone)]
pub struct Ros2Common {
    #[arg(long)]
    pub config: PathBuf,
    /// The DDS domain (default: ROS_DOMAIN_ID, else 0).
    #[arg(long)]
    pub domain: Option<u16>,
    /// The topics' namespace (default: the file's [ros2] namespace, else /cbfd).
    #[arg(long)]
    pub namespace: Option<String>,
    /// ROS 2 arguments, last on the line: `-r from:=to`, `-r __node:=name`,
    /// `-r __ns:=/ns`, `-p name:=value`.
    #[arg(long = "ros-args", num_args = 0.., allow_hyphen_values = true, value_name = "ARGS")]
    pub ros_args: Option<Vec<String>>,
}

#[derive(clap::Args)]
pub struct Ros2ControllerArgs {
    #[command(flatten)]
    pub common: Ros2Common,
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// DAgger's beta, for --policy mix.
    #[arg(long, default_value_t = 1.0)]
    pub beta: f64,
    /// States with an entry beyond this magnitude are refused.
    #[arg(long, default_value_t = 1e6)]
    pub state_limit: f64,
}

#[derive(clap::Args)]
pub struct Ros2PlantArgs {
    #[command(flatten)]
    pub common: Ros2Common,
    /// realtime (an absolute-time grid at dt) or lockstep (each step as soon as its
    /// control arrives).
    #[arg(long, default_value = "realtime")]
    pub clock: Clock,
    #[arg(long, default_value_t = 1)]
    pub episodes: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// none, constant:<w>, random, worst or knots:..
    #[arg(long, default_value = "none", allow_hyphen_values = true)]
    pub disturbance: DisturbanceSpec,
    /// Fraction of the period to wait for the control (realtime clock).
    #[arg(long, default_value_t = 0.5)]
    pub deadline: f64,
    /// Lockstep: a step writes its state again after this many ms without a reply.
    #[arg(long, default_value_t = 200)]
    pub resend_ms: u64,
    /// Lockstep: a step without a reply for this many s ends the run with an error.
    #[arg(long, default_value_t = 60)]
    pub give_up_s: u64,
    /// Write every step as CSV (the columns of `simulate --trace`).
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct Ros2FilterArgs {
    #[command(flatten)]
    pub common: Ros2Common,
    /// The expert that filters: exact, qp or nominal-qp (`-p policy:=` too).
    #[arg(long, default_value = "exact")]
    pub policy: PolicyKind,
    /// States with an entry beyond this magnitude are refused (and the robot stopped).
    #[arg(long, default_value_t = 1e6)]
    pub state_limit: f64,
}

#[derive(clap::Args)]
pub struct Ros2BenchArgs {
    #[command(flatten)]
    pub common: Ros2Common,
    #[arg(long, default_value = "exact")]
    pub policy: PolicyKind,
    /// The trained network (for nn, shielded, certified and mix).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[arg(long, default_value_t = 20000)]
    pub samples: usize,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct DemoArgs {
    /// Where the run folder is created.
    #[arg(long, default_value = "runs")]
    pub out: PathBuf,
    /// Episodes per table cell.
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Bench samples per policy.
    #[arg(long, default_value_t = 20000)]
    pub bench_samples: usize,
}

/// What every daemon process is told.
#[derive(clap::Args, Clone)]
pub struct Common {
    #[arg(long)]
    pub config: PathBuf,
    /// The instance: its services are cbfd/<instance>/*.
    #[arg(long, default_value = "cbfd")]
    pub instance: String,
}

impl Common {
    pub fn spec(&self) -> CommonSpec {
        CommonSpec {
            config: self.config.clone(),
            instance: self.instance.clone(),
        }
    }
}

/// The policy a controller runs, and the network files it reads.
#[derive(clap::Args, Clone)]
pub struct PolicyArgs {
    #[arg(long, default_value = "exact")]
    pub policy: PolicyKind,
    #[command(flatten)]
    pub network: NetworkArgs,
}

/// The trained network's files.
#[derive(clap::Args, Clone)]
pub struct NetworkArgs {
    /// The trained network (for nn, shielded, certified and mix).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// The network's certificate (`cbfd certify --out DIR` writes
    /// DIR/certificate.safetensors), for --policy certified.
    #[arg(long)]
    pub certificate: Option<PathBuf>,
}

/// What the plant runs; `up` forwards it to the plant it starts.
#[derive(clap::Args, Clone)]
pub struct PlantRun {
    /// realtime (an absolute-time grid at dt) or lockstep (each step as soon as its
    /// control arrives).
    #[arg(long, default_value = "realtime")]
    pub clock: Clock,
    /// Run N episodes from X0 samples, print the summary and exit (else serve commands).
    #[arg(long)]
    pub episodes: Option<usize>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, default_value = "random", allow_hyphen_values = true)]
    pub disturbance: DisturbanceSpec,
    /// Plant rate override in Hz (the integration step follows).
    #[arg(long)]
    pub rate: Option<f64>,
    /// Lockstep only: every step waits for its control (no deadline, no fallback).
    #[arg(long)]
    pub strict: bool,
}

impl PlantRun {
    pub fn spec(&self) -> PlantRunSpec {
        PlantRunSpec {
            clock: self.clock,
            episodes: self.episodes,
            seed: self.seed,
            disturbance: self.disturbance.clone(),
            rate_hz: self.rate,
            strict: self.strict,
        }
    }
}

#[derive(clap::Args, Clone)]
pub struct RtArgs {
    /// Pin to this CPU (fails soft).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (fails soft).
    #[arg(long)]
    pub fifo: Option<i32>,
    /// mlockall (fails soft).
    #[arg(long)]
    pub mlock: bool,
}

impl RtArgs {
    pub fn options(&self) -> cbfd_daemon::rt::RtOptions {
        cbfd_daemon::rt::RtOptions {
            cpu: self.cpu,
            fifo_priority: self.fifo,
            mlockall: self.mlock,
        }
    }
}

#[derive(clap::Args)]
pub struct UpArgs {
    #[command(flatten)]
    pub common: Common,
    #[command(flatten)]
    pub policy: PolicyArgs,
    #[command(flatten)]
    pub run: PlantRun,
    /// Busy-poll in both processes (lowest latency, one core each).
    #[arg(long)]
    pub spin: bool,
    /// SCHED_FIFO (priority 50) and mlockall in plant and controller; fails soft.
    #[arg(long)]
    pub rt: bool,
    /// Also start `cbfd record` writing this .rrd file.
    #[arg(long, conflicts_with = "record_connect")]
    pub record: Option<PathBuf>,
    /// Also start `cbfd record` streaming to this Rerun gRPC server
    /// (rerun+http://HOST:9876/proxy: a viewer, or `rerun --serve-grpc` elsewhere).
    #[arg(long)]
    pub record_connect: Option<String>,
    /// The recorder logs time series every N-th step.
    #[arg(long, default_value_t = 1)]
    pub record_every: u64,
    /// The recorder leaves out the footer's chunk index (long recordings).
    #[arg(long)]
    pub record_no_footer: bool,
    #[arg(long)]
    pub json: bool,
    /// Extra plant options, e.g. --plant-arg=--trace --plant-arg=FILE.
    #[arg(long = "plant-arg", allow_hyphen_values = true)]
    pub plant_args: Vec<String>,
    /// Plant processes, each with its own commands and telemetry, all served by
    /// the one controller (DAgger spreads its rollouts over them).
    #[arg(long, default_value_t = 1)]
    pub plants: usize,
    /// Controller processes; plant k asks controller k mod M (at most --plants).
    #[arg(long, default_value_t = 1)]
    pub controllers: usize,
}

impl UpArgs {
    pub fn spec(&self) -> UpSpec {
        let realtime = if self.rt {
            cbfd_daemon::children::up_realtime()
        } else {
            cbfd_daemon::rt::RtOptions::default()
        };
        let target = (self.record.clone().map(RecordTarget::File))
            .or(self.record_connect.clone().map(RecordTarget::Connect));
        UpSpec {
            plants: self.plants,
            controllers: self.controllers,
            controller: ControllerSpec {
                index: 0,
                policy: self.policy.policy,
                weights: self.policy.network.weights.clone(),
                certificate: self.policy.network.certificate.clone(),
                spin: self.spin,
                realtime,
            },
            run: self.run.spec(),
            spin: self.spin,
            record: target.map(|target| RecordSpec {
                target,
                every: self.record_every,
                no_footer: self.record_no_footer,
            }),
            json: self.json,
        }
    }
}

#[derive(clap::Args)]
pub struct PlantArgs {
    #[command(flatten)]
    pub common: Common,
    /// Which plant of `up --plants N` this is (its client id and its own services).
    #[arg(long, default_value_t = 0)]
    pub plant_index: usize,
    /// N of `up --plants N`: with `--episodes`, this plant flies the episodes whose
    /// index is its index mod N.
    #[arg(long, default_value_t = 1)]
    pub plants: usize,
    /// Which controller of `up --controllers M` it asks.
    #[arg(long, default_value_t = 0)]
    pub controller_index: usize,
    #[command(flatten)]
    pub run: PlantRun,
    #[arg(long)]
    pub spin: bool,
    /// Fraction of the period to wait for the control (realtime clock).
    #[arg(long, default_value_t = 0.5)]
    pub deadline: f64,
    /// How long a lockstep step waits for the control, in ms.
    #[arg(long, default_value_t = 50)]
    pub timeout_ms: u64,
    /// `hold` (the last control) or a control, comma-separated.
    #[arg(long, default_value = "hold", allow_hyphen_values = true)]
    pub fallback: Fallback,
    /// Write every step as CSV.
    #[arg(long)]
    pub trace: Option<PathBuf>,
    #[command(flatten)]
    pub rt: RtArgs,
}

#[derive(clap::Args)]
pub struct EchoArgs {
    #[command(flatten)]
    pub common: Common,
    #[arg(long)]
    pub spin: bool,
}

#[derive(clap::Args)]
pub struct ControllerArgs {
    #[command(flatten)]
    pub common: Common,
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// DAgger's beta, for --policy mix.
    #[arg(long, default_value_t = 1.0)]
    pub beta: f64,
    #[arg(long)]
    pub spin: bool,
    /// States with an entry beyond this magnitude are refused.
    #[arg(long, default_value_t = 1e6)]
    pub state_limit: f64,
    #[command(flatten)]
    pub rt: RtArgs,
    /// Which controller of `up --controllers M` this is (its own services).
    #[arg(long, default_value_t = 0)]
    pub controller_index: usize,
    /// With --policy certified: before serving, prove the certificate's claims again
    /// (`cbfd check-certificate` on the leaves.jsonl beside it), and refuse to start
    /// unless every one holds.
    #[arg(long, requires = "certificate", requires = "weights")]
    pub check: bool,
}

impl ControllerArgs {
    pub fn spec(&self) -> ControllerSpec {
        ControllerSpec {
            index: self.controller_index,
            policy: self.policy.policy,
            weights: self.policy.network.weights.clone(),
            certificate: self.policy.network.certificate.clone(),
            spin: self.spin,
            realtime: self.rt.options(),
        }
    }
}

#[derive(clap::Args)]
#[command(group = clap::ArgGroup::new("folder").required(true).args(["out", "resume"]))]
pub struct DaggerArgs {
    #[arg(long)]
    pub config: PathBuf,
    /// The run folder (weights per iteration, dataset, table, best.safetensors).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the stopped run in this folder.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Parallel in-process rollouts instead of the daemon.
    #[arg(long)]
    pub inproc: bool,
    #[arg(long, default_value = "cbfd")]
    pub instance: String,
    /// Override the scenario's iteration count N.
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Falsify every network with this many episodes and train on its worst
    /// cases (overrides dagger.falsify_budget; 0 turns it off).
    #[arg(long)]
    pub falsify: Option<usize>,
    /// Certify every network with this many boxes, report the verified share,
    /// and train on the witnesses (overrides dagger.certify_boxes; 0 turns it off).
    #[arg(long)]
    pub certify: Option<usize>,
    /// Write a Rerun recording (with the daemon: every rollout and the metrics).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Plant processes the daemon's rollouts are spread over (starts
    /// `up --plants N` when none serves the instance).
    #[arg(long, default_value_t = 1)]
    pub plants: usize,
    /// Controller processes serving them (`up --controllers M`).
    #[arg(long, default_value_t = 1)]
    pub controllers: usize,
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct BenchArgs {
    #[arg(long)]
    pub config: PathBuf,
    #[command(flatten)]
    pub network: NetworkArgs,
    /// Comma-separated policies.
    #[arg(long, default_value = "qp,exact,nn,shielded", value_delimiter = ',')]
    pub policies: Vec<PolicyKind>,
    #[arg(long, default_value_t = 20000)]
    pub samples: usize,
    /// Compute only, no controller processes.
    #[arg(long)]
    pub no_round_trip: bool,
    /// Folder for bench.json, bench.md and bench.png.
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct RecordArgs {
    #[command(flatten)]
    pub common: Common,
    /// The .rrd file (default runs/record-<time>.rrd).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Spawn a Rerun viewer instead.
    #[arg(long)]
    pub spawn: bool,
    /// Stream to a viewer at this gRPC address.
    #[arg(long)]
    pub connect: Option<String>,
    /// Log time series every N-th step (the trajectory keeps every step).
    #[arg(long, default_value_t = 1)]
    pub every: u64,
    /// Leave out the footer's chunk index, which Rerun keeps in memory until the
    /// file closes: for long recordings (`rerun rrd optimize` adds it later).
    #[arg(long)]
    pub no_footer: bool,
}

#[derive(clap::Args)]
pub struct PlotArgs {
    /// The run folder (holds best.safetensors, dagger/best.safetensors or evaluate.json).
    pub run: PathBuf,
    /// The scenario (default: the water vehicle).
    #[arg(long, default_value = "config/water_vehicle.toml")]
    pub config: PathBuf,
}

#[derive(clap::Args)]
pub struct EvalArgs {
    #[arg(long)]
    pub config: PathBuf,
    /// The state, comma-separated (e.g. 8.5,8,0.3).
    #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
    pub state: Floats,
    /// The disturbance at which to evaluate P(x, w) (default 0).
    #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
    pub w: Option<Floats>,
    /// The nominal control the QP filters (default: the scenario's reference).
    #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
    pub u_ref: Option<Floats>,
    /// Also the control of this network (the deployed f32 kernel) at the state.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Print the JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct SimulateArgs {
    #[arg(long)]
    pub config: PathBuf,
    /// qp, exact, nominal-qp, nn, shielded or mix; repeat for several.
    #[arg(long, required = true)]
    pub policy: Vec<PolicyKind>,
    /// The trained network (for nn and shielded).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// none, constant:<w>, random, worst or knots:..; repeat for several.
    #[arg(long, default_value = "none", allow_hyphen_values = true)]
    pub disturbance: Vec<DisturbanceSpec>,
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print JSON (one object, or an array when several runs).
    #[arg(long)]
    pub json: bool,
    /// Also write every step as CSV (one policy and disturbance only).
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// Also write the episodes to a Rerun recording (one policy and disturbance only).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Start every episode from this state instead of sampling X0 (to replay a case).
    #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
    pub x0: Option<Floats>,
    /// Run only the episodes whose index is K mod N (K/N, or auto/N from
    /// JOB_COMPLETION_INDEX or SLURM_ARRAY_TASK_ID) and write shard-K-of-N.json
    /// into --out, for `cbfd merge`.
    #[arg(long, value_parser = cbfd_clients::shard::parse, requires = "out")]
    pub shard: Option<Shard>,
    /// Where a shard's result goes (with --shard).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(clap::Args)]
pub struct EvaluateArgs {
    #[arg(long)]
    pub config: PathBuf,
    /// The trained network; adds nn and shielded to the matrix.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Episodes per cell.
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Repeat to choose (default: qp, exact, nominal-qp, and nn, shielded with --weights).
    #[arg(long)]
    pub policy: Vec<PolicyKind>,
    /// Repeat to choose (default: none, constant at both ends of W, random, worst).
    #[arg(long, allow_hyphen_values = true)]
    pub disturbance: Vec<DisturbanceSpec>,
    /// Where evaluate.md, evaluate.json and evaluate.png go (with --shard, the
    /// shard's result).
    #[arg(long, default_value = "runs/evaluate")]
    pub out: PathBuf,
    /// Print the cells as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Run only the episodes whose index is K mod N of every cell (K/N, or auto/N
    /// from JOB_COMPLETION_INDEX or SLURM_ARRAY_TASK_ID) and write
    /// shard-K-of-N.json into --out, for `cbfd merge`.
    #[arg(long, value_parser = cbfd_clients::shard::parse)]
    pub shard: Option<Shard>,
}

#[derive(clap::Args)]
pub struct MergeArgs {
    #[arg(required = true)]
    pub paths: Vec<PathBuf>,
    /// Where the merged run's files go: evaluate.{md,json,png} (default
    /// runs/evaluate), certify.{json,md,png} (default runs/certify), falsify.json
    /// (none by default).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct TrainArgs {
    /// The scenario: its model and its `[nn]` table (layers, loss, epochs, seed).
    #[arg(long)]
    pub config: PathBuf,
    /// The states and the expert's labels (`dataset.safetensors` of `cbfd dagger`).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Start from this network's weights and scaling (its layers, activation and
    /// inputs must be `[nn]`'s).
    #[arg(long)]
    pub warm: Option<PathBuf>,
    /// The weights file written.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct ImportTorchArgs {
    #[arg(long)]
    pub config: PathBuf,
    /// The state_dict: `safetensors.torch.save_file(net.state_dict(), PATH)` of an
    /// nn.Sequential of nn.Linear layers, f32.
    #[arg(long)]
    pub state_dict: PathBuf,
    /// The activation between the layers (default: the scenario's nn.activation).
    #[arg(long)]
    pub activation: Option<String>,
    /// The features' normalization, `(feature - mean) / std`, comma-separated
    /// (default: identity).
    #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
    pub input_mean: Option<Floats>,
    #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
    pub input_std: Option<Floats>,
    /// The control is `mean + std * output` (default: identity).
    #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
    pub output_mean: Option<Floats>,
    #[arg(long, value_parser = parse_list, allow_hyphen_values = true)]
    pub output_std: Option<Floats>,
    /// The weights file written (atomically).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(clap::Args)]
pub struct CertifyArgs {
    #[arg(long)]
    pub config: PathBuf,
    #[arg(long)]
    pub weights: PathBuf,
    /// The workspace, LOWER..UPPER with comma-separated bounds (default: the
    /// scenario's [certify] box, else X0 widened to the obstacle field and the goal):
    /// the rows are proven in its barriers' layers, and nothing is claimed outside it.
    #[arg(long, value_parser = parse_region, allow_hyphen_values = true)]
    pub region: Option<Region>,
    /// Ask every barrier's row in every box of the union set K, not only in the
    /// barriers' layers (no box is cleared).
    #[arg(long)]
    pub everywhere: bool,
    /// Also bound the network's Lipschitz constant per state over the leaves (JSON
    /// `lipschitz`; about a third more work per box).
    #[arg(long)]
    pub lipschitz_bound: bool,
    /// Boxes to evaluate at most.
    #[arg(long, default_value_t = 20_000)]
    pub max_boxes: usize,
    /// States drawn per box (a witness, the box's share of the union set K).
    #[arg(long, default_value_t = 16)]
    pub samples_per_box: usize,
    /// A box with a witness is falsified once every side is at most this share of
    /// the region's; a wider one is split, to localize the witnesses.
    #[arg(long, default_value_t = 1.0 / 32.0, value_parser = parse_share)]
    pub falsified_width: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seconds the controller holds its control, whose sampled-data margin the
    /// proof includes (default: the scenario's dt; 0: the continuous-time rows).
    #[arg(long)]
    pub hold: Option<f64>,
    /// Where certify.json, certify.md and certify.png go.
    #[arg(long, default_value = "runs/certify")]
    pub out: PathBuf,
    /// Also write the boxes as a layer of the map to this Rerun recording.
    #[arg(long)]
    pub record: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
    /// Cut the region into this many equal slabs, each its own branch and bound
    /// with its share of the boxes, run in parallel (default 1; with --shard, N).
    #[arg(long)]
    pub parts: Option<usize>,
    /// Run only the parts whose index is K mod N (K/N, or auto/N from
    /// JOB_COMPLETION_INDEX or SLURM_ARRAY_TASK_ID) and write shard-K-of-N.json
    /// into --out, for `cbfd merge`.
    #[arg(long, value_parser = cbfd_clients::shard::parse, conflicts_with = "record")]
    pub shard: Option<Shard>,
    /// Do not write leaves.jsonl (every box's claim, about 150 bytes a box), which
    /// `cbfd check-certificate` reads.
    #[arg(long)]
    pub no_leaves: bool,
}

#[derive(clap::Args)]
pub struct CheckCertificateArgs {
    /// The folder `cbfd certify --out` wrote (its leaves.jsonl).
    pub dir: PathBuf,
    /// The scenario and the weights that were certified.
    #[arg(long)]
    pub config: PathBuf,
    #[arg(long)]
    pub weights: PathBuf,
    /// How many times a box may be halved to prove it again.
    #[arg(long, default_value_t = 18)]
    pub split_depth: u32,
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct FalsifyArgs {
    #[arg(long)]
    pub config: PathBuf,
    #[arg(long)]
    pub policy: PolicyKind,
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Episodes to run in all.
    #[arg(long, default_value_t = 2000)]
    pub budget: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seconds between the knots of the disturbance signal.
    #[arg(long, default_value_t = 0.5)]
    pub knot_period: f64,
    /// Bound on |dw/dt| (default: the scenario's disturbance.rate_bound, else twice
    /// the width of W per second).
    #[arg(long)]
    pub lipschitz: Option<f64>,
    /// How many random candidates are refined.
    #[arg(long, default_value_t = 4)]
    pub elites: usize,
    /// Search all of X0, also the states outside the safe set C_1 n .. n C_m
    /// from which the robust CBF guarantees nothing.
    #[arg(long)]
    pub anywhere: bool,
    /// Write the report, with the replay command, to this JSON file (with
    /// --shard: the folder of the shard's result).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
    /// Split the budget into this many independent searches, each with its own
    /// seed and elites; the report keeps the worst of all (default 1; with
    /// --shard, N).
    #[arg(long)]
    pub islands: Option<usize>,
    /// Run only the islands whose index is K mod N (K/N, or auto/N from
    /// JOB_COMPLETION_INDEX or SLURM_ARRAY_TASK_ID) and write shard-K-of-N.json
    /// into --out, for `cbfd merge`.
    #[arg(long, value_parser = cbfd_clients::shard::parse, requires = "out")]
    pub shard: Option<Shard>,
}

/// A comma-separated list of finite numbers on the command line.
#[derive(Clone, Debug)]
pub struct Floats(pub Vec<f64>);

fn parse_list(s: &str) -> Result<Floats, String> {
    cbfd_core::disturbance::parse_numbers(s).map(Floats)
}

/// A share of a side: a number in (0, 1].
fn parse_share(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v <= 1.0 => Ok(v),
        _ => Err(format!("`{s}` is not a number in (0, 1]")),
    }
}

/// `LOWER..UPPER`, each a comma-separated list: a box of states.
#[derive(Clone, Debug)]
pub struct Region(pub cbfd_core::system::BoxSet);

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
    // Only `lo <= hi` passes (the lists are finite already).
    if let Some(i) =
        (0..lo.len()).find(|i| !(lo[*i].is_finite() && hi[*i].is_finite()) || lo[*i] > hi[*i])
    {
        return Err(format!(
            "bound {i}: {} .. {} is not a finite range",
            lo[i], hi[i]
        ));
    }
    Ok(Region(cbfd_core::system::BoxSet::new(&lo, &hi)))
}

#[cfg(test)]
mod tests {
    //! Every child spec, rendered by `cbfd_daemon::children` and parsed back by this
    //! command line, is the spec it was: the one renderer and the parser agree.
    use super::*;
    use cbfd_daemon::children::{ChildSpec, PlantSpec};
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
        let Command::Controller(a) = parse(&ChildSpec::Controller(common(), controller.clone()))
        else {
            panic!("not a controller")
        };
        assert_eq!((a.common.spec(), a.spec()), (common(), controller.clone()));
        for spin in [false, true] {
            let Command::Echo(a) = parse(&ChildSpec::Echo(common(), spin)) else {
                panic!("not an echo")
            };
            assert_eq!((a.common.spec(), a.spin), (common(), spin));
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
        let Command::Plant(a) = parse(&ChildSpec::Plant(common(), plant.clone())) else {
            panic!("not a plant")
        };
        assert_eq!(a.common.spec(), common());
        assert_eq!((a.plant_index, a.plants, a.controller_index), (3, 4, 1));
        assert_eq!(a.run.spec(), plant.run);
        assert_eq!(
            (a.spin, a.rt.options(), a.timeout_ms),
            (true, rt.clone(), 70)
        );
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
            let Command::Record(a) = parse(&ChildSpec::Record(common(), r.clone())) else {
                panic!("not a recorder")
            };
            assert_eq!(a.common.spec(), common());
            let target = (a.out.map(RecordTarget::File)).or(a.connect.map(RecordTarget::Connect));
            assert_eq!((target, a.every, a.no_footer), (Some(r.target), 10, true));
        }
        let up = UpSpec {
            plants: 1,
            controllers: 1,
            controller: ControllerSpec {
                index: 0,
                realtime: cbfd_daemon::children::up_realtime(),
                ..controller
            },
            run: run_spec(),
            spin: true,
            record: Some(record),
            json: true,
        };
        let streaming = UpSpec {
            record: Some(RecordSpec {
                target: RecordTarget::Connect(url),
                every: 1,
                no_footer: false,
            }),
            ..up.clone()
        };
        let many = UpSpec {
            plants: 4,
            controllers: 2,
            record: None,
            ..streaming.clone()
        };
        for spec in [up, streaming, many] {
            let Command::Up(a) = parse(&ChildSpec::Up(common(), spec.clone())) else {
                panic!("not up")
            };
            assert_eq!((a.common.spec(), a.spec()), (common(), spec));
        }
    }

    #[test]
    fn the_ros2_bench_s_controller_child_parses_back_to_itself() {
        for weights in [None, Some("runs/x/best.safetensors".into())] {
            let child = cbfd_ros2::controller::ControllerChild {
                config: "config/water_vehicle.toml".into(),
                domain: 17,
                namespace: "/robot_1/cbfd".into(),
                policy: PolicyKind::Shielded,
                weights,
            };
            let args = std::iter::once("cbfd".into()).chain(child.args());
            let Command::Ros2(Ros2Command::Controller(a)) =
                Cli::try_parse_from(args).unwrap().command
            else {
                panic!("not `ros2 controller`");
            };
            let back = cbfd_ros2::controller::ControllerChild {
                config: a.common.config,
                domain: a.common.domain.unwrap(),
                namespace: a.common.namespace.unwrap(),
                policy: a.policy.policy,
                weights: a.policy.network.weights,
            };
            assert_eq!(back, child);
        }
    }
}
