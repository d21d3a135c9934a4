//! `cbfd`: one binary, one subcommand per process or tool. It parses ([`cli`]) and
//! dispatches: each command is one call into `cbfd-clients` or `cbfd-daemon`. It
//! also names the flag behind a library error (the libraries do not know the
//! command line).

mod cli;

use clap::Parser;
use cli::*;
use std::process::ExitCode;
use std::time::Duration;

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", user_message(&e));
            ExitCode::from(2)
        }
    }
}

fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Demo(a) => demo(a),
        Command::Up(a) => cbfd_clients::up::run(&a.common.spec(), &a.spec(), &a.plant_args),
        Command::Plant(a) => plant(a),
        Command::Echo(a) => cbfd_daemon::echo::run(&instance(&a.common)?, a.spin),
        Command::Controller(a) => controller(a),
        Command::Dagger(a) => dagger(a),
        Command::Train(a) => {
            cbfd_clients::train::command(&a.config, &a.dataset, a.warm.as_deref(), &a.out, a.json)
        }
        Command::Bench(a) => bench(a),
        Command::Record(a) => record(a),
        Command::Plot(a) => cbfd_clients::demo::plot(&a.run, &a.config),
        Command::Eval(a) => cbfd_clients::eval::command(
            &a.config,
            &a.state.0,
            a.w.as_ref().map(|w| w.0.as_slice()),
            a.u_ref.as_ref().map(|u| u.0.as_slice()),
            a.weights.as_deref(),
            a.json,
        ),
        Command::Simulate(a) => simulate(a),
        Command::Evaluate(a) => evaluate(a),
        Command::Merge(a) => cbfd_clients::merge::run(&a.paths, a.out, a.json),
        Command::Certify(a) => certify(a),
        Command::CheckCertificate(a) => check_certificate(a),
        Command::Falsify(a) => falsify(a),
        Command::ImportTorch(a) => cbfd_clients::weights::import_torch(
            &a.config,
            &a.state_dict,
            a.activation.as_deref(),
            [a.input_mean, a.input_std, a.output_mean, a.output_std].map(|v| v.map(|f| f.0)),
            &a.out,
        ),
        Command::Ros2(c) => ros2(c),
    }
}

/// Where a ROS 2 node runs: its scenario, `[ros2]` settings (with `--namespace`,
/// `__ns` and the `-p` settings applied), DDS domain, name and remapping rules, and
/// the `-p` parameters left for the node itself.
struct Ros2Place {
    sc: cbfd_core::Scenario,
    settings: cbfd_ros2::settings::Ros2Settings,
    domain: u16,
    node_name: String,
    remaps: Vec<(String, String)>,
    args: cbfd_ros2::args::RosArgs,
}

fn ros2_place(c: &Ros2Common, default_name: &str) -> anyhow::Result<Ros2Place> {
    let sc = cbfd_clients::load_scenario(&c.config)?;
    let mut settings = cbfd_ros2::settings::Ros2Settings::of(&sc)?;
    if let Some(ns) = &c.namespace {
        settings
            .set_namespace(ns)
            .map_err(|m| anyhow::anyhow!("argument `--namespace`: {m}"))?;
    }
    let mut args = cbfd_ros2::args::RosArgs::parse(c.ros_args.as_deref().unwrap_or_default())
        .map_err(anyhow::Error::msg)?;
    if let Some(ns) = &args.namespace {
        settings.set_namespace(ns).map_err(anyhow::Error::msg)?;
    }
    settings
        .take_parameters(&mut args)
        .map_err(anyhow::Error::msg)?;
    let domain = cbfd_ros2::dds::domain_id(c.domain)?;
    Ok(Ros2Place {
        sc,
        settings,
        domain,
        node_name: args.node_name.clone().unwrap_or(default_name.into()),
        remaps: std::mem::take(&mut args.remaps),
        args,
    })
}

/// Takes `-p policy:=` over `flag`, then refuses any other parameter.
fn ros2_policy(
    p: &mut Ros2Place,
    flag: cbfd_core::policy::PolicyKind,
    extra: &[&str],
) -> anyhow::Result<cbfd_core::policy::PolicyKind> {
    let policy = p
        .args
        .take("policy", |v| {
            v.parse::<cbfd_core::policy::PolicyKind>()
                .map_err(|e| e.to_string())
        })
        .map_err(anyhow::Error::msg)?
        .unwrap_or(flag);
    let mut known = cbfd_ros2::settings::Ros2Settings::PARAMETERS.to_vec();
    known.extend(extra);
    p.args.finish(&known).map_err(anyhow::Error::msg)?;
    Ok(policy)
}

fn ros2(command: Ros2Command) -> anyhow::Result<()> {
    match command {
        Ros2Command::Controller(a) => {
            let mut p = ros2_place(&a.common, cbfd_ros2::controller::NODE_NAME)?;
            let policy = ros2_policy(&mut p, a.policy.policy, &["policy"])?;
            cbfd_ros2::controller::run(cbfd_ros2::controller::ControllerOptions {
                model: p.sc.model.clone(),
                settings: p.settings,
                domain: p.domain,
                policy,
                weights: a.policy.network.weights,
                certificate: a.policy.network.certificate,
                beta: a.beta,
                label_margin: p.sc.run.dagger.label_margin,
                state_limit: a.state_limit,
                node_name: p.node_name,
                remaps: p.remaps,
            })
        }
        Ros2Command::Filter(a) => {
            let mut p = ros2_place(&a.common, cbfd_ros2::filter::NODE_NAME)?;
            let policy = ros2_policy(&mut p, a.policy, &["policy"])?;
            cbfd_ros2::filter::run(cbfd_ros2::filter::FilterOptions {
                model: p.sc.model.clone(),
                settings: p.settings,
                domain: p.domain,
                policy,
                state_limit: a.state_limit,
                node_name: p.node_name,
                remaps: p.remaps,
            })
        }
        Ros2Command::Plant(a) => {
            let p = ros2_place(&a.common, cbfd_ros2::plant::NODE_NAME)?;
            p.args
                .finish(&cbfd_ros2::settings::Ros2Settings::PARAMETERS)
                .map_err(anyhow::Error::msg)?;
            let sc = p.sc;
            let report = cbfd_ros2::plant::run(cbfd_ros2::plant::PlantOptions {
                model: sc.model.clone(),
                settings: p.settings,
                domain: p.domain,
                node_name: p.node_name,
                remaps: p.remaps,
                clock: a.clock,
                episodes: a.episodes,
                seed: a.seed,
                disturbance: a.disturbance,
                horizon: sc.run.horizon,
                deadline_fraction: a.deadline,
                resend: Duration::from_millis(a.resend_ms),
                give_up: Duration::from_secs(a.give_up_s),
                trace: a.trace,
            })?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            }
            Ok(())
        }
        Ros2Command::Bench(a) => {
            let p = ros2_place(&a.common, cbfd_ros2::bench::NODE_NAME)?;
            p.args
                .finish(&cbfd_ros2::settings::Ros2Settings::PARAMETERS)
                .map_err(anyhow::Error::msg)?;
            let (sc, settings, domain) = (p.sc, p.settings, p.domain);
            let child = cbfd_ros2::controller::ControllerChild {
                config: a.common.config.clone(),
                domain,
                namespace: settings.namespace.clone(),
                policy: a.policy,
                weights: a.weights.clone(),
            };
            let mut controller = std::process::Command::new(std::env::current_exe()?);
            controller.args(child.args());
            let report = cbfd_ros2::bench::run(cbfd_ros2::bench::BenchOptions {
                model: sc.model.clone(),
                settings,
                domain,
                samples: a.samples,
                warmup: 200,
                discovery: Duration::from_secs(20),
                controller: Some(controller),
            })?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("{report}");
            }
            Ok(())
        }
    }
}

fn instance(common: &Common) -> anyhow::Result<cbfd_daemon::services::Instance> {
    cbfd_daemon::services::Instance::new(&common.instance)
}

fn demo(a: DemoArgs) -> anyhow::Result<()> {
    cbfd_clients::demo::run(&cbfd_clients::demo::DemoOptions {
        out_root: a.out,
        episodes: a.episodes,
        bench_samples: a.bench_samples,
    })?;
    Ok(())
}

fn plant(a: PlantArgs) -> anyhow::Result<()> {
    let sc = cbfd_clients::load_scenario(&a.common.config)?;
    let options = cbfd_daemon::plant::PlantOptions {
        instance: instance(&a.common)?,
        index: a.plant_index,
        plants: a.plants,
        controller: a.controller_index,
        model: sc.model.clone(),
        horizon: sc.run.horizon,
        clock: a.run.clock,
        rate_hz: a.run.rate,
        spin: a.spin,
        deadline_fraction: a.deadline,
        lockstep_timeout: Duration::from_millis(a.timeout_ms),
        strict: a.run.strict,
        fallback: a.fallback,
        episodes: a.run.episodes,
        seed: a.run.seed,
        disturbance: a.run.disturbance,
        trace: a.trace,
        realtime: a.rt.options(),
    };
    options
        .check()
        .map_err(cbfd_clients::up::plant_option_error)?;
    if let Some(report) = cbfd_daemon::plant::run(options)? {
        // The summary, and the exact report `up` merges over its plants.
        let mut v = report.to_json("daemon");
        v["report"] = serde_json::to_value(&report)?;
        println!("{}", serde_json::to_string(&v)?);
    }
    Ok(())
}

fn controller(a: ControllerArgs) -> anyhow::Result<()> {
    let sc = cbfd_clients::load_scenario(&a.common.config)?;
    cbfd_daemon::rt::apply(&a.rt.options(), "controller");
    let spec = a.spec();
    if let (true, Some(cert), Some(weights)) = (a.check, &spec.certificate, &spec.weights) {
        let dir = cert.parent().unwrap_or(std::path::Path::new("."));
        let settings = cbfd_check::CheckSettings::default();
        let report = cbfd_check::check_folder(dir, &a.common.config, weights, &settings)?;
        eprint!("{}", report.summary());
        if !report.holds() {
            anyhow::bail!(
                "--check: {} of the certificate's claimed proofs do not hold; not serving",
                report.failed
            );
        }
    }
    let factory = cbfd_daemon::policies::factory(
        sc.model.clone(),
        spec.certificate,
        sc.run.dagger.label_margin,
    );
    cbfd_daemon::controller::run(
        cbfd_daemon::controller::ControllerOptions {
            instance: instance(&a.common)?,
            model: sc.model.clone(),
            policy: spec.policy,
            weights: spec.weights,
            beta: a.beta,
            spin: spec.spin,
            index: spec.index,
            state_limit: a.state_limit,
        },
        &factory,
    )
}

fn dagger(a: DaggerArgs) -> anyhow::Result<()> {
    // The clap group makes exactly one of --out and --resume present.
    let (out, resume) = match (a.out, a.resume) {
        (_, Some(dir)) => (dir, true),
        (Some(dir), None) => (dir, false),
        (None, None) => anyhow::bail!("argument `--out DIR` (or `--resume DIR`) is required"),
    };
    let options = cbfd_clients::dagger::DaggerOptions {
        config: a.config,
        out,
        inproc: a.inproc,
        resume,
        instance: a.instance,
        iterations: a.iterations,
        falsify: a.falsify,
        certify: a.certify,
        quiet: a.json,
        record: a.record,
        plants: a.plants,
        controllers: a.controllers,
    };
    cbfd_clients::dagger::command(&options, a.json)
}

fn bench(a: BenchArgs) -> anyhow::Result<()> {
    let options = cbfd_clients::bench::BenchOptions {
        config: a.config,
        weights: a.network.weights,
        certificate: a.network.certificate,
        policies: a.policies,
        samples: a.samples,
        round_trip: !a.no_round_trip,
        out: a.out,
    };
    cbfd_clients::bench::command(&options, a.json)
}

fn record(a: RecordArgs) -> anyhow::Result<()> {
    let sc = cbfd_clients::load_scenario(&a.common.config)?;
    let sink = cbfd_clients::record::sink_from(a.out, a.spawn, a.connect, a.no_footer)?;
    cbfd_clients::record::run_process(sc.model, &a.common.instance, &sink, a.every)?;
    Ok(())
}

fn simulate(a: SimulateArgs) -> anyhow::Result<()> {
    cbfd_clients::simulate::SimulateCommand {
        config: a.config,
        policies: a.policy,
        weights: a.weights,
        disturbances: a.disturbance,
        episodes: a.episodes,
        seed: a.seed,
        json: a.json,
        trace: a.trace,
        record: a.record,
        x0: a.x0.map(|x| x.0),
        shard: a.shard,
        out: a.out,
    }
    .run()
}

fn evaluate(a: EvaluateArgs) -> anyhow::Result<()> {
    cbfd_clients::evaluate::EvaluateCommand {
        config: a.config,
        weights: a.weights,
        episodes: a.episodes,
        seed: a.seed,
        policies: a.policy,
        disturbances: a.disturbance,
        out: a.out,
        json: a.json,
        shard: a.shard,
    }
    .run()
}

fn certify(a: CertifyArgs) -> anyhow::Result<()> {
    let settings = cbfd_core::certify::CertifySettings {
        max_boxes: a.max_boxes,
        samples_per_box: a.samples_per_box,
        seed: a.seed,
        hold: a.hold,
        everywhere: a.everywhere,
        lipschitz: a.lipschitz_bound,
        falsified_width: a.falsified_width,
        parts: a.parts.unwrap_or(a.shard.map_or(1, |s| s.count)),
        ..Default::default()
    };
    cbfd_clients::certify::CertifyCommand {
        config: a.config,
        weights: a.weights,
        region: a.region.map(|r| r.0),
        settings,
        out: a.out,
        record: a.record,
        json: a.json,
        shard: a.shard,
        leaves: !a.no_leaves,
    }
    .run()
}

fn check_certificate(a: CheckCertificateArgs) -> anyhow::Result<()> {
    let settings = cbfd_check::CheckSettings {
        split_depth: a.split_depth,
        ..Default::default()
    };
    let report = cbfd_check::check_folder(&a.dir, &a.config, &a.weights, &settings)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.summary());
    }
    if !report.holds() {
        anyhow::bail!(
            "{} of the boxes claimed proven were not proven again{}",
            report.failed,
            if report.tiling_error.is_some() {
                ", and the boxes do not tile the region"
            } else {
                ""
            }
        );
    }
    Ok(())
}

fn falsify(a: FalsifyArgs) -> anyhow::Result<()> {
    let settings = cbfd_core::falsify::FalsifySettings::builder()
        .budget(a.budget)
        .seed(a.seed)
        .knot_period(a.knot_period)
        .lipschitz(a.lipschitz)
        .elites(a.elites)
        .anywhere(a.anywhere)
        .islands(a.islands.unwrap_or(a.shard.map_or(1, |s| s.count)))
        .build();
    cbfd_clients::falsify::FalsifyCommand {
        config: a.config,
        policy: a.policy,
        weights: a.weights,
        settings,
        out: a.out,
        json: a.json,
        shard: a.shard,
    }
    .run()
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
    ("falsified width", "--falsified-width"),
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
