//! The clients end to end: DAgger through the daemon, the latency bench, weight
//! swaps in a running controller.

mod common;

use common::*;
use serde_json::Value;
use std::path::PathBuf;
use std::time::Duration;

/// The water vehicle with a tiny DAgger and training budget.
fn small_config(dir: &std::path::Path) -> PathBuf {
    let text = std::fs::read_to_string(root().join("config/water_vehicle.toml")).unwrap();
    let text = text
        .replace("iterations = 12", "iterations = 1")
        .replace("initial_states = 40", "initial_states = 2")
        .replace("validation_states = 200", "validation_states = 3")
        .replace("falsify_budget = 1000", "falsify_budget = 8")
        .replace("subsample = 2", "subsample = 5")
        .replace("epochs = 60", "epochs = 4")
        // Seeded disturbance and a horizon of DAgger's own: both must cross the wire.
        .replace(
            "seed = 11",
            "seed = 11\ndisturbance = \"random\"\nhorizon_s = 25.0",
        );
    assert!(text.contains("iterations = 1\n") && text.contains("epochs = 4"));
    assert!(text.contains("horizon_s = 25.0"));
    assert!(text.contains("validation_states = 3") && text.contains("falsify_budget = 8"));
    let p = dir.join("small.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// `cbfd dagger --out OUT --inproc`; its reports.
fn dagger_inproc(d: &Domain, cfg: &std::path::Path, out: &std::path::Path) -> Value {
    let (code, stdout, err) = Proc::spawn(d.command(&[
        "dagger",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--inproc",
        "--json",
    ]))
    .finish(Duration::from_secs(300));
    assert_eq!(code, Some(0), "{err}");
    serde_json::from_str(&stdout).unwrap()
}

/// `cbfd dagger --resume OUT --inproc`; its reports.
fn resume_inproc(d: &Domain, cfg: &std::path::Path, out: &std::path::Path) -> Value {
    let (code, stdout, err) = Proc::spawn(d.command(&[
        "dagger",
        "--config",
        cfg.to_str().unwrap(),
        "--resume",
        out.to_str().unwrap(),
        "--inproc",
        "--json",
    ]))
    .finish(Duration::from_secs(300));
    assert_eq!(code, Some(0), "{err}");
    serde_json::from_str(&stdout).unwrap()
}

#[test]
fn dagger_through_the_daemon_writes_every_artifact_and_resumes() {
    let d = Domain::new("dag");
    let dir = d.temp_dir();
    let cfg = small_config(&dir);
    let out = dir.join("run");
    let (code, stdout, err) = Proc::spawn(d.command(&[
        "dagger",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--instance",
        &d.instance,
        "--json",
    ]))
    .finish(Duration::from_secs(300));
    assert_eq!(code, Some(0), "{err}");
    let reports: Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(reports.as_array().unwrap().len(), 2, "{reports}");
    // Labels came back through telemetry: the first dataset is non-empty.
    assert!(reports[0]["dataset_size"].as_u64().unwrap() > 50);
    assert!(reports[1]["dataset_size"].as_u64() > reports[0]["dataset_size"].as_u64());
    for f in [
        "best.safetensors",
        "pi_hat_01.safetensors",
        "pi_hat_02.safetensors",
        "dataset.safetensors",
        "iterations.json",
        "iterations.md",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    // In process, the same algorithm gives the same table, number for number: the
    // daemon's rollouts are the same function of their seeds (only wall times differ).
    let inproc = dir.join("inproc");
    let local = dagger_inproc(&d, &cfg, &inproc);
    let without_wall = |v: &Value| -> Vec<Value> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|r| {
                let mut r = r.clone();
                r.as_object_mut().unwrap().remove("wall_s");
                r.as_object_mut().unwrap().remove("rollouts_s");
                r
            })
            .collect()
    };
    assert_eq!(without_wall(&reports), without_wall(&local));
    assert_eq!(
        std::fs::read(out.join("dataset.safetensors")).unwrap(),
        std::fs::read(inproc.join("dataset.safetensors")).unwrap(),
        "the datasets differ"
    );
    // The best network runs in simulate.
    let (code, s, err) = Proc::spawn(d.command(&[
        "simulate",
        "--config",
        cfg.to_str().unwrap(),
        "--policy",
        "shielded",
        "--weights",
        out.join("best.safetensors").to_str().unwrap(),
        "--episodes",
        "2",
        "--json",
    ]))
    .finish(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&s).unwrap();
    assert_eq!(v["collisions"], 0);
    // The paper's Figure 1 for the run.
    let (code, _, err) = Proc::spawn(d.command(&[
        "plot",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]))
    .finish(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{err}");
    for f in ["figure1a_expert.png", "figure1b_nn.png"] {
        let png = std::fs::read(out.join(f)).unwrap();
        assert_eq!(&png[1..4], b"PNG", "{f}");
    }
    // Resume with one more iteration: continues from the saved state (in process).
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("iterations = 1\n", "iterations = 2\n");
    std::fs::write(&cfg, text).unwrap();
    let reports = resume_inproc(&d, &cfg, &out);
    assert_eq!(reports.as_array().unwrap().len(), 3);
    assert!(out.join("pi_hat_03.safetensors").exists());
    let _ = std::fs::remove_dir_all(&dir);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

#[test]
fn bench_json_has_every_field() {
    let d = Domain::new("bench");
    let dir = d.temp_dir();
    let (code, stdout, err) = Proc::spawn(d.command(&[
        "bench",
        "--config",
        "config/water_vehicle.toml",
        "--policies",
        "qp,exact",
        "--samples",
        "60",
        "--out",
        dir.to_str().unwrap(),
        "--json",
    ]))
    .finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&stdout).unwrap();
    assert!(v["machine"]["cores"].as_u64().unwrap() >= 1);
    for p in ["qp", "exact"] {
        for k in ["p50", "p90", "p99", "p999", "max", "n"] {
            assert!(
                v["compute_ns"][p][k].as_u64().is_some(),
                "compute {p}.{k}: {v}"
            );
        }
        for mode in ["spin", "event"] {
            for k in ["p50", "p90", "p99", "p999", "max", "n"] {
                assert!(
                    v["round_trip_ns"][format!("{p}/{mode}")][k]
                        .as_u64()
                        .is_some(),
                    "{p}/{mode}.{k}"
                );
            }
        }
    }
    assert_eq!(v["compute_ns"]["exact"]["n"], 60);
    // The raw transport, answered by a process that computes nothing, in the same run;
    // each round trip over it, mode by mode.
    for mode in ["spin", "event"] {
        assert_eq!(v["round_trip_ns"][format!("raw/{mode}")]["n"], 60, "{v}");
        for p in ["qp", "exact"] {
            let r = v["round_trip_over_raw_p50"][format!("{p}/{mode}")]
                .as_f64()
                .unwrap_or_else(|| panic!("{p}/{mode} over raw: {v}"));
            assert!(r > 0.0 && r.is_finite(), "{p}/{mode}: {r}");
        }
    }
    for f in ["bench.json", "bench.md", "bench.png"] {
        assert!(dir.join(f).exists(), "{f}");
    }
    let png = std::fs::read(dir.join("bench.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let _ = std::fs::remove_dir_all(&dir);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

/// `cbfd certify --out` writes the lookup of its verified boxes, and `certified` runs
/// on it in process and in real controller processes (the bench's round trips); a
/// controller without it, or with a corrupt one, refuses to start and names it.
#[test]
fn certified_runs_on_the_certificate_that_certify_writes() {
    let d = Domain::new("cert");
    let dir = d.temp_dir();
    let cfg = small_config(&dir);
    let out = dir.join("run");
    dagger_inproc(&d, &cfg, &out);
    let weights = out.join("best.safetensors");
    let cert_dir = dir.join("cert");
    let (code, _, err) = Proc::spawn(d.command(&[
        "certify",
        "--config",
        cfg.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "--max-boxes",
        "2000",
        "--out",
        cert_dir.to_str().unwrap(),
    ]))
    .finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{err}");
    let lookup = cert_dir.join("certificate.safetensors");
    let bytes = std::fs::read(&lookup).unwrap();
    let cert = cbfd_core::certificate::Certificate::from_safetensors(&bytes).unwrap();
    let model = cbfd_core::Scenario::from_file(&cfg).unwrap().model;
    let mlp = cbfd_core::nn::Mlp::from_safetensors(&std::fs::read(&weights).unwrap()).unwrap();
    cert.check_against(&model, &mlp).unwrap();
    let (code, stdout, err) = Proc::spawn(d.command(&[
        "bench",
        "--config",
        cfg.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "--certificate",
        lookup.to_str().unwrap(),
        "--policies",
        "shielded,certified",
        "--samples",
        "60",
        "--json",
    ]))
    .finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&stdout).unwrap();
    for key in ["certified/spin", "certified/event", "shielded/spin"] {
        assert_eq!(v["round_trip_ns"][key]["n"], 60, "{key}: {v}");
    }
    assert_eq!(v["compute_ns"]["certified"]["n"], 60, "{v}");
    let share = v["certificate_proven_share"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&share), "{v}");
    // Refused at start, with the certificate named: none, and a truncated one.
    let truncated = dir.join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    for extra in [vec![], vec!["--certificate", truncated.to_str().unwrap()]] {
        let mut args = vec![
            "controller",
            "--config",
            cfg.to_str().unwrap(),
            "--policy",
            "certified",
            "--weights",
            weights.to_str().unwrap(),
        ];
        args.extend(extra);
        let (code, _, err) = Proc::spawn(d.command(&args)).finish(Duration::from_secs(30));
        assert_ne!(code, Some(0));
        assert!(err.contains("certificate"), "{err}");
    }
    // The claims beside it proven again by the second program; with one planted
    // (a falsified box claimed verified), `--check` refuses to serve.
    let (code, text, err) = Proc::spawn(d.command(&[
        "check-certificate",
        cert_dir.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
    ]))
    .finish(Duration::from_secs(300));
    assert_eq!(code, Some(0), "{text}{err}");
    let leaves_path = cert_dir.join("leaves.jsonl");
    let leaves = std::fs::read_to_string(&leaves_path).unwrap();
    let falsified = leaves
        .lines()
        .find(|l| l.contains("\"claim\":\"falsified\""))
        .expect("a falsified box");
    let bound =
        &falsified[falsified.find("\"bound\":").unwrap()..falsified.find(",\"margin\"").unwrap()];
    let planted = falsified
        .replace("\"claim\":\"falsified\"", "\"claim\":\"verified\"")
        .replace(bound, "\"bound\":0.0");
    std::fs::write(&leaves_path, leaves.replace(falsified, &planted)).unwrap();
    let (code, _, err) = Proc::spawn(d.command(&[
        "controller",
        "--config",
        cfg.to_str().unwrap(),
        "--policy",
        "certified",
        "--weights",
        weights.to_str().unwrap(),
        "--certificate",
        lookup.to_str().unwrap(),
        "--check",
    ]))
    .finish(Duration::from_secs(300));
    assert_ne!(code, Some(0));
    assert!(
        err.contains("not proven: leaf") && err.contains("not serving"),
        "{err}"
    );
    // `up --rate 50` steps every 0.02 s, longer than the certificate's hold (the
    // scenario's dt): refused before any process starts, naming both.
    let (code, _, err) = Proc::spawn(d.command(&[
        "up",
        "--config",
        cfg.to_str().unwrap(),
        "--policy",
        "certified",
        "--weights",
        weights.to_str().unwrap(),
        "--certificate",
        lookup.to_str().unwrap(),
        "--rate",
        "50",
        "--episodes",
        "1",
    ]))
    .finish(Duration::from_secs(30));
    assert_ne!(code, Some(0));
    assert!(err.contains("hold of") && err.contains("0.02"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

#[test]
fn a_running_controller_refuses_bad_weights_and_keeps_its_policy() {
    use cbfd_core::policy::PolicyKind;
    use cbfd_daemon::services::{self, topic};
    use cbfd_daemon::wire::*;
    use std::time::Instant;
    let d = Domain::new("wts");
    let dir = d.temp_dir();
    // A real network: one DAgger iteration in process.
    let cfg = small_config(&dir);
    let out = dir.join("run");
    dagger_inproc(&d, &cfg, &out);
    let good = out.join("best.safetensors");
    let truncated = dir.join("truncated.safetensors");
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() - 100]).unwrap();
    let ctl = start_controller(&d);
    let inst = d.instance();
    let node = inst.node("test-weights").unwrap();
    let cmd: services::Pub<ControllerCommand> =
        services::publisher(&inst, &node, topic::CONTROLLER_COMMAND).unwrap();
    let status: services::Sub<ControllerStatus> =
        services::subscriber(&inst, &node, topic::CONTROLLER_STATUS).unwrap();
    let poke = services::notifier(&inst, &node, topic::STATE_EVENT).unwrap();
    let ask = |seq: u64, policy: PolicyKind, path: &std::path::Path| -> ControllerStatus {
        services::send(
            &cmd,
            ControllerCommand::set_policy(seq, policy, 1.0, Some(path.to_str().unwrap())),
        )
        .unwrap();
        let end = Instant::now() + Duration::from_secs(5);
        while Instant::now() < end {
            let _ = poke.notify();
            if let Ok(Some(s)) = status.receive() {
                if s.command_seq == seq {
                    return *s;
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        panic!("no status");
    };
    let s = ask(1, PolicyKind::Nn, &good);
    assert_eq!((s.ok, s.policy), (1, policy_code(PolicyKind::Nn)));
    let s = ask(2, PolicyKind::Shielded, &truncated);
    assert_eq!(s.ok, 0);
    assert_eq!(
        s.policy,
        policy_code(PolicyKind::Nn),
        "the previous policy stays"
    );
    let s = ask(3, PolicyKind::Nn, &dir.join("missing.safetensors"));
    assert_eq!(s.ok, 0);
    drop((cmd, status, poke));
    drop(node);
    let _ = std::fs::remove_dir_all(&dir);
    stop_controller(ctl, &d);
}

#[test]
fn dagger_on_a_full_disk_stops_with_an_error_and_what_it_wrote_stays_readable() {
    use std::os::unix::process::CommandExt;
    let d = Domain::new("full");
    let dir = d.temp_dir();
    let cfg = small_config(&dir);
    // Two networks' data fit in a file of 200 kB, the third's does not (subsample 1,
    // no falsifier: about 80 kB per iteration).
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("iterations = 1\n", "iterations = 2\n")
        .replace("subsample = 5", "subsample = 1")
        .replace("falsify_budget = 8", "falsify_budget = 0");
    std::fs::write(&cfg, text).unwrap();
    let out = dir.join("run");
    let mut cmd = d.command(&[
        "dagger",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--inproc",
        "--json",
    ]);
    // SAFETY: between fork and exec only async-signal-safe calls: the disk is "full"
    // beyond 200 kB per file (EFBIG, with SIGXFSZ ignored so the write fails).
    unsafe {
        cmd.pre_exec(|| {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            let lim = libc::rlimit {
                rlim_cur: 200_000,
                rlim_max: 200_000,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let (code, _, err) = Proc::spawn(cmd).finish(Duration::from_secs(300));
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("dataset.safetensors") && err.contains("too large"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    // Nothing half-written, and the run up to the last good network is intact.
    let names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(!names.iter().any(|n| n.contains(".tmp-")), "{names:?}");
    let reports: Value =
        serde_json::from_slice(&std::fs::read(out.join("iterations.json")).unwrap()).unwrap();
    assert_eq!(reports.as_array().unwrap().len(), 2);
    let sc = cbfd_core::Scenario::from_file(&cfg).unwrap();
    for f in [
        "pi_hat_01.safetensors",
        "pi_hat_02.safetensors",
        "best.safetensors",
    ] {
        cbfd_clients::weights::load(&out.join(f), &sc.model)
            .unwrap_or_else(|e| panic!("{f}: {e:#}"));
    }
    let data = cbfd_learn::train::Dataset::from_safetensors(
        &std::fs::read(out.join("dataset.safetensors")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        data.len() as u64,
        reports[1]["dataset_size"].as_u64().unwrap()
    );
    // With room again, --resume finishes the run from there.
    let reports = resume_inproc(&d, &cfg, &out);
    assert_eq!(reports.as_array().unwrap().len(), 3);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A config of `name` for a quick DAgger: one iteration from two initial states, two
/// validation states, three epochs, random wind and a 15 s horizon of DAgger's own.
fn quick_dagger_config(name: &str, dir: &std::path::Path) -> PathBuf {
    let text = std::fs::read_to_string(root().join(format!("config/{name}.toml"))).unwrap();
    let mut lines = Vec::new();
    for line in text.lines() {
        let key = line.split('=').next().unwrap_or("").trim();
        let line = match key {
            "iterations" => "iterations = 1".to_string(),
            "initial_states" => "initial_states = 2".to_string(),
            "validation_states" => "validation_states = 2".to_string(),
            "epochs" => "epochs = 3".to_string(),
            // `[dagger] disturbance`, set below for every scenario.
            "disturbance" => continue,
            _ => line.to_string(),
        };
        lines.push(line);
        if lines
            .last()
            .is_some_and(|l| l.trim().starts_with("[dagger]"))
        {
            lines.push("disturbance = \"random\"".into());
            lines.push("horizon_s = 15.0".into());
        }
    }
    let text = lines.join("\n");
    for needle in ["iterations = 1", "epochs = 3", "horizon_s = 15.0"] {
        assert!(text.contains(needle), "{name}: {needle}");
    }
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, text).unwrap();
    p
}

/// Up to eight states, four inputs and two disturbance channels across the wire: DAgger
/// on every scenario written in the file through the daemon (strict lockstep) gives the
/// in-process table and dataset, number for number and byte for byte.
#[test]
fn dagger_on_every_scenario_written_in_the_file_through_the_daemon_equals_in_process() {
    let d = Domain::new("dagwritten");
    let dir = d.temp_dir();
    for name in ["unicycle_accel", "acc", "robot_team"] {
        let cfg = quick_dagger_config(name, &dir);
        let run = |out: &std::path::Path, daemon: bool| -> Value {
            // Counterexample-guided too: the certificate's witnesses join `D` alike.
            let mut args = vec![
                "dagger",
                "--config",
                cfg.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--certify",
                "300",
                "--json",
            ];
            if daemon {
                args.extend(["--instance", &d.instance]);
            } else {
                args.push("--inproc");
            }
            let (code, stdout, err) =
                Proc::spawn(d.command(&args)).finish(Duration::from_secs(300));
            assert_eq!(code, Some(0), "{name}: {err}");
            let mut v: Value = serde_json::from_str(&stdout).unwrap();
            for r in v.as_array_mut().unwrap() {
                r.as_object_mut().unwrap().remove("wall_s");
                r.as_object_mut().unwrap().remove("rollouts_s");
            }
            v
        };
        let (daemon, inproc) = (
            dir.join(format!("{name}-daemon")),
            dir.join(format!("{name}-inproc")),
        );
        let via_daemon = run(&daemon, true);
        assert!(
            via_daemon[0]["dataset_size"].as_u64().unwrap() > 50,
            "{name}: {via_daemon}"
        );
        for r in via_daemon.as_array().unwrap() {
            let share = r["certified"].as_f64().expect("certified");
            assert!((0.0..=1.0).contains(&share), "{name}: {r}");
        }
        assert_eq!(via_daemon, run(&inproc, false), "{name}");
        assert_eq!(
            std::fs::read(daemon.join("dataset.safetensors")).unwrap(),
            std::fs::read(inproc.join("dataset.safetensors")).unwrap(),
            "{name}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

/// DAgger over `up --plants 3` (three plant processes, one controller): the rollouts
/// are spread over the plants and end in any order, and the table and the dataset are
/// the in-process ones, number for number and byte for byte.
#[test]
fn dagger_over_three_plants_and_two_controllers_equals_in_process() {
    let d = Domain::new("dagplants");
    let dir = d.temp_dir();
    let cfg = quick_dagger_config("water_vehicle", &dir);
    let run = |out: &std::path::Path, plants: Option<&str>| -> Value {
        let mut args = vec![
            "dagger",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--json",
        ];
        match plants {
            // Three plants on two controllers: every swap confirmed by both.
            Some(n) => args.extend([
                "--instance",
                &d.instance,
                "--plants",
                n,
                "--controllers",
                "2",
            ]),
            None => args.push("--inproc"),
        }
        let (code, stdout, err) = Proc::spawn(d.command(&args)).finish(Duration::from_secs(300));
        assert_eq!(code, Some(0), "{err}");
        let mut v: Value = serde_json::from_str(&stdout).unwrap();
        for r in v.as_array_mut().unwrap() {
            r.as_object_mut().unwrap().remove("wall_s");
            r.as_object_mut().unwrap().remove("rollouts_s");
        }
        v
    };
    let (plants, inproc) = (dir.join("plants"), dir.join("inproc"));
    let over_plants = run(&plants, Some("3"));
    assert!(
        over_plants[0]["dataset_size"].as_u64().unwrap() > 50,
        "{over_plants}"
    );
    assert_eq!(over_plants, run(&inproc, None));
    assert_eq!(
        std::fs::read(plants.join("dataset.safetensors")).unwrap(),
        std::fs::read(inproc.join("dataset.safetensors")).unwrap()
    );
    // No plant or controller count the CLI cannot honour.
    for (more, flag) in [
        (["--plants", "2", "--controllers", "3"], "--controllers"),
        (["--plants", "2", "--controllers", "0"], "--controllers"),
        (["--plants", "2", "--record", "x.rrd"], "--plants"),
    ] {
        let mut args = vec![
            "up",
            "--config",
            "config/water_vehicle.toml",
            "--instance",
            &d.instance,
            "--episodes",
            "3",
        ];
        args.extend(more);
        let (code, _, err) = Proc::spawn(d.command(&args)).finish(Duration::from_secs(30));
        assert_eq!(code, Some(2), "{more:?}: {err}");
        assert!(err.contains(flag), "{more:?}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert!(d.leftovers().is_empty(), "{:?}", d.leftovers());
}

/// The headline of docs/status.md: the paper-size DAgger (the shipped water vehicle,
/// in process) trains a network that reaches the goal from all of 200 held-out
/// initial states with no collision under `random` (the command of docs/dagger.md),
/// whose certificate of 50 000 boxes `cbfd check-certificate` proves again.
/// About two minutes: ignored by default, run by `.ci/run`.
#[test]
#[ignore]
fn paper_size_dagger_reaches_every_held_out_goal_without_collision() {
    let d = Domain::new("paper");
    let out = d.temp_dir().join("paper");
    let (code, _, err) = Proc::spawn(d.command(&[
        "dagger",
        "--config",
        "config/water_vehicle.toml",
        "--inproc",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]))
    .finish(Duration::from_secs(1200));
    assert_eq!(code, Some(0), "{err}");
    let weights = out.join("best.safetensors");
    let (code, text, err) = Proc::spawn(d.command(&[
        "simulate",
        "--config",
        "config/water_vehicle.toml",
        "--weights",
        weights.to_str().unwrap(),
        "--policy",
        "nn",
        "--disturbance",
        "random",
        "--episodes",
        "200",
        "--seed",
        "1000",
        "--json",
    ]))
    .finish(Duration::from_secs(600));
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(
        (v["reached"].as_u64(), v["collisions"].as_u64()),
        (Some(200), Some(0)),
        "{v}"
    );
    // Its certificate over the layers, proven again by the second program.
    let cert = d.temp_dir().join("certificate");
    let (code, _, err) = Proc::spawn(d.command(&[
        "certify",
        "--config",
        "config/water_vehicle.toml",
        "--weights",
        weights.to_str().unwrap(),
        "--max-boxes",
        "50000",
        "--out",
        cert.to_str().unwrap(),
    ]))
    .finish(Duration::from_secs(600));
    assert_eq!(code, Some(0), "{err}");
    let (code, text, err) = Proc::spawn(d.command(&[
        "check-certificate",
        cert.to_str().unwrap(),
        "--config",
        "config/water_vehicle.toml",
        "--weights",
        weights.to_str().unwrap(),
        "--json",
    ]))
    .finish(Duration::from_secs(1200));
    assert_eq!(code, Some(0), "{text}{err}");
    let checked: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(checked["claims"][0]["claim"], "verified");
    assert!(
        checked["claims"][0]["listed"].as_u64().unwrap() > 0,
        "{checked}"
    );
    let _ = std::fs::remove_dir_all(d.temp_dir());
}
