//! `cbfd eval` and `cbfd simulate` as other tools call them: the real binary.

mod common;

use serde_json::Value;
use std::process::Command;

fn cbfd(args: &[&str]) -> (i32, String, String) {
    cbfd_with(args, &[])
}

fn cbfd_with(args: &[&str], env: &[(&str, &str)]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_cbfd"))
        .args(args)
        .envs(env.iter().copied())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("run cbfd");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn eval_prints_the_constraint_terms() {
    let (code, out, err) = cbfd(&[
        "eval",
        "--config",
        "config/water_vehicle.toml",
        "--state",
        "6,4,2.5",
        "--w",
        "0.05",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["status"], "solved");
    let (x1, x2, th, w) = (6.0f64, 4.0f64, 2.5f64, 0.05f64);
    let b = &v["barriers"][0];
    assert_eq!(b["name"], "obstacle_1");
    assert_eq!(b["relative_degree"], 2);
    let lg = b["lg_lf_h"][0].as_f64().unwrap();
    assert!((lg + (2.0 * th.sin() * (x1 - 4.0) - 2.0 * th.cos() * (x2 - 2.5))).abs() < 1e-12);
    let p = 4.0 * w * w + 4.0 * (th.cos() + th.sin() + 2.0 * ((x1 - 4.0) + (x2 - 2.5))) * w;
    assert!((b["p_at_w"].as_f64().unwrap() - p).abs() < 1e-12);
    assert_eq!(b["psi"].as_array().unwrap().len(), 2);
    assert_eq!(v["barriers"].as_array().unwrap().len(), 5);
    // psi_m = lg_lf_h . u + psi_x + p_at_w >= 0 at the QP's u and the worst w
    let u = v["u_qp"][0].as_f64().unwrap();
    for b in v["barriers"].as_array().unwrap() {
        let robust = b["lg_lf_h"][0].as_f64().unwrap() * u
            + b["psi_x"].as_f64().unwrap()
            + b["p_opt"].as_f64().unwrap();
        assert!(robust >= -1e-7, "{b}");
    }
    // The window of safe controls: every row holds at its ends and the QP's u lies in
    // it (the paper's water vehicle has no input bound, so the rows alone bound it).
    assert_eq!(v["admits_control"], true);
    let window: Vec<Option<f64>> = v["safe_controls"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e.as_f64())
        .collect();
    let (lo, hi) = (
        window[0].unwrap_or(f64::NEG_INFINITY),
        window[1].unwrap_or(f64::INFINITY),
    );
    assert!(lo <= u && u <= hi, "{window:?} {u}");
    for end in [lo, hi].into_iter().filter(|e| e.is_finite()) {
        for b in v["barriers"].as_array().unwrap() {
            let row = b["lg_lf_h"][0].as_f64().unwrap() * end
                + b["psi_x"].as_f64().unwrap()
                + b["p_opt"].as_f64().unwrap();
            assert!(row >= -1e-7, "{b} at {end}");
        }
    }
}

#[test]
fn simulate_json_has_the_interface_fields() {
    let (code, out, err) = cbfd(&[
        "simulate",
        "--config",
        "config/water_vehicle.toml",
        "--policy",
        "exact",
        "--disturbance",
        "worst",
        "--episodes",
        "4",
        "--seed",
        "2",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    // Every field docs/interfaces.md lists for `cbfd simulate --json`.
    for k in [
        "episodes",
        "reached",
        "collisions",
        "timeouts",
        "min_h",
        "infeasible_steps",
        "relaxed_steps",
        "mean_time_to_goal",
        "policy",
        "disturbance",
        "seed",
        "steps",
        "interventions",
        "filtered_steps",
    ] {
        assert!(v.get(k).is_some(), "missing {k}: {v}");
    }
    assert_eq!(
        (v["policy"].as_str(), v["disturbance"].as_str()),
        (Some("exact"), Some("worst"))
    );
    assert_eq!(v["episodes"], 4);
    assert_eq!(v["collisions"], 0);
}

#[test]
fn bad_arguments_fail_cleanly_and_name_what_is_wrong() {
    // Each command line (split at spaces; CFG is the water vehicle) and what its
    // error must name.
    let cases = [
        ("eval --config CFG --state 1,2", "--state"),
        ("eval --config CFG --state 1,nan,2", "--state"),
        ("eval --config CFG --state 1,x,2", "--state"),
        ("eval --config CFG --state 8,8,0 --w 0,1", "--w"),
        ("eval --config config/nope.toml --state 8,8,0", "nope.toml"),
        ("simulate --config CFG --policy magic", "magic"),
        (
            "simulate --config CFG --policy exact --disturbance constant:0.5",
            "outside W",
        ),
        (
            "simulate --config CFG --policy exact --disturbance gusty",
            "--disturbance",
        ),
        (
            "simulate --config CFG --policy exact --disturbance knots:0.5:0.2",
            "outside W",
        ),
        (
            "simulate --config CFG --policy exact --episodes 0",
            "--episodes",
        ),
        (
            "simulate --config CFG --policy exact --episodes=-3",
            "--episodes",
        ),
        ("simulate --config CFG --policy exact --seed x", "--seed"),
        ("simulate --config CFG --policy exact --x0 8,8", "--x0"),
        ("simulate --config CFG --policy exact --x0 8,inf,0", "--x0"),
        ("simulate --config CFG --policy nn", "--weights"),
        ("simulate --config CFG --policy nn --weights CFG", "weights"),
        ("evaluate --config CFG --episodes 0", "--episodes"),
        (
            "evaluate --config CFG --policy nn --episodes 1",
            "--weights",
        ),
        ("falsify --config CFG --policy exact --budget 1", "--budget"),
        (
            "falsify --config CFG --policy exact --knot-period 0",
            "--knot-period",
        ),
        (
            "falsify --config CFG --policy exact --lipschitz nan",
            "--lipschitz",
        ),
        ("falsify --config CFG --policy exact --elites 0", "--elites"),
        ("falsify --config CFG --policy teleport", "teleport"),
        (
            "certify --config CFG --weights CFG --falsified-width 0",
            "--falsified-width",
        ),
        (
            "import-torch --config CFG --state-dict CFG --out /tmp/cbfd-never-written",
            "not a safetensors file",
        ),
        ("dagger --config CFG --inproc", "--out"),
        (
            "dagger --config CFG --inproc --out /tmp/x --iterations 0",
            "--iterations",
        ),
        (
            "dagger --config CFG --inproc --out /tmp/x --falsify 1",
            "--falsify",
        ),
        ("up --config CFG --clock sundial", "--clock"),
        ("up --config CFG --rate fast", "--rate"),
        // Refused by `up` itself, before it starts any process.
        ("up --config CFG --rate 0", "--rate"),
        ("up --config CFG --episodes 0", "--episodes"),
        ("up --config CFG --strict", "--strict"),
        ("up --config CFG --disturbance constant:0.5", "outside W"),
        ("bench --config CFG --policies warp --no-round-trip", "warp"),
    ];
    for (line, names) in cases {
        let args: Vec<&str> = line
            .split(' ')
            .map(|a| {
                if a == "CFG" {
                    "config/water_vehicle.toml"
                } else {
                    a
                }
            })
            .collect();
        let (code, _, err) = cbfd(&args);
        assert_ne!(code, 0, "{line} succeeded");
        assert!(!err.contains("panicked"), "{line}: {err}");
        assert!(!err.contains("started"), "{line} started a process: {err}");
        assert!(
            err.contains("error") && err.contains(names),
            "{line}: `{names}` not in: {err}"
        );
    }
}

#[test]
fn outputs_into_a_place_that_cannot_be_written_fail_cleanly() {
    // A regular file where a folder should be: no folder can be created under it
    // (root ignores permission bits, so read-only folders would prove nothing).
    let blocker = std::env::temp_dir().join(format!("cbfd-blocker-{}", std::process::id()));
    std::fs::write(&blocker, b"not a folder").unwrap();
    let under = |name: &str| blocker.join(name).display().to_string();
    let (trace, eval_dir, case) = (under("t.csv"), under("eval"), under("case.json"));
    let cfg = "config/water_vehicle.toml";
    for args in [
        vec![
            "simulate",
            "--config",
            cfg,
            "--policy",
            "exact",
            "--episodes",
            "1",
            "--trace",
            &trace,
        ],
        vec![
            "evaluate",
            "--config",
            cfg,
            "--episodes",
            "1",
            "--policy",
            "exact",
            "--disturbance",
            "none",
            "--out",
            &eval_dir,
        ],
        vec![
            "falsify", "--config", cfg, "--policy", "exact", "--budget", "4", "--out", &case,
        ],
    ] {
        let (code, _, err) = cbfd(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(
            (err.contains("Not a directory") || err.contains("File exists"))
                && err.contains("cbfd-blocker"),
            "{args:?}: {err}"
        );
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
    std::fs::remove_file(&blocker).unwrap();
}

#[test]
fn a_falsified_case_replays_through_simulate_to_the_same_min_h() {
    let (code, out, err) = cbfd(&[
        "falsify",
        "--config",
        "config/water_vehicle.toml",
        "--policy",
        "exact",
        "--budget",
        "12",
        "--elites",
        "2",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["evaluated"], 12);
    let worst = v["findings"][0]["min_h"].as_f64().unwrap();
    // The printed command, as a shell would split it (the one quoted argument has no spaces).
    let replay = v["replay"].as_str().unwrap();
    let args: Vec<String> = replay
        .strip_prefix("cbfd ")
        .unwrap()
        .split(' ')
        .map(|a| a.trim_matches('\'').to_string())
        .chain(["--json".to_string()])
        .collect();
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let (code, out, err) = cbfd(&args);
    assert_eq!(code, 0, "{replay}: {err}");
    let s: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(s["episodes"], 1);
    assert_eq!(
        s["min_h"].as_f64().unwrap().to_bits(),
        worst.to_bits(),
        "{replay}"
    );
}

#[test]
fn evaluate_writes_the_table_the_json_and_the_heat_map() {
    let dir = std::env::temp_dir().join(format!("cbfd-evaluate-{}", std::process::id()));
    let (code, out, err) = cbfd(&[
        "evaluate",
        "--config",
        "config/water_vehicle.toml",
        "--episodes",
        "3",
        "--policy",
        "exact",
        "--policy",
        "nominal-qp",
        "--out",
        dir.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let cells: Value = serde_json::from_str(&out).unwrap();
    // two policies x the five default disturbances
    assert_eq!(cells.as_array().unwrap().len(), 10);
    let on_disk: Value =
        serde_json::from_slice(&std::fs::read(dir.join("evaluate.json")).unwrap()).unwrap();
    assert_eq!(on_disk, cells);
    assert!(std::fs::read_to_string(dir.join("evaluate.md"))
        .unwrap()
        .contains("nominal-qp"));
    let png = std::fs::read(dir.join("evaluate.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_without_json_prints_a_table_of_the_same_terms() {
    let args = [
        "eval",
        "--config",
        "config/water_vehicle.toml",
        "--state",
        "6,4,2.5",
    ];
    let (code, table, err) = cbfd(&args);
    assert_eq!(code, 0, "{err}");
    let (_, json, _) = cbfd(&[&args[..], &["--json"]].concat());
    let v: Value = serde_json::from_str(&json).unwrap();
    for b in v["barriers"].as_array().unwrap() {
        let name = b["name"].as_str().unwrap();
        let line = table
            .lines()
            .find(|l| l.contains(name))
            .unwrap_or_else(|| panic!("{name} not in {table}"));
        assert!(
            line.contains(&format!("{:.6}", b["psi_x"].as_f64().unwrap())),
            "{line}"
        );
    }
    assert!(table.contains(v["status"].as_str().unwrap()));
    assert!(table.contains("safe controls ["), "{table}");
    // Where no control meets every row (heading at obstacle 3's centre from close by),
    // the table says so.
    let (code, table, err) = cbfd(&[
        "eval",
        "--config",
        "config/water_vehicle.toml",
        "--state",
        "7.8,4.75,3.141592653589793",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        table.contains("relaxed") && table.contains("no control in U meets every robust row"),
        "{table}"
    );
}

/// Same numbers on any machine: the falsifier's and the evaluation's JSON do not
/// depend on how many threads rayon has.
#[test]
fn falsify_and_evaluate_print_the_same_json_on_one_thread_and_on_two() {
    let dir = std::env::temp_dir().join(format!("cbfd-threads-{}", std::process::id()));
    let out_dir = dir.to_str().unwrap().to_string();
    let cases: [Vec<&str>; 2] = [
        vec![
            "falsify",
            "--config",
            "config/water_vehicle.toml",
            "--policy",
            "exact",
            "--budget",
            "40",
            "--elites",
            "3",
            "--json",
        ],
        vec![
            "evaluate",
            "--config",
            "config/water_vehicle.toml",
            "--episodes",
            "6",
            "--policy",
            "exact",
            "--disturbance",
            "random",
            "--disturbance",
            "worst",
            "--out",
            &out_dir,
            "--json",
        ],
    ];
    for args in &cases {
        let (c1, one, e1) = cbfd_with(args, &[("RAYON_NUM_THREADS", "1")]);
        let (c2, two, e2) = cbfd_with(args, &[("RAYON_NUM_THREADS", "2")]);
        assert_eq!((c1, c2), (0, 0), "{e1}\n{e2}");
        assert_eq!(one, two, "{}", args[0]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn simulate_counts_the_steps_the_safety_filter_changed_for_every_expert() {
    let run = |policy: &str| -> Value {
        let (code, out, err) = cbfd(&[
            "simulate",
            "--config",
            "config/water_vehicle.toml",
            "--policy",
            policy,
            "--episodes",
            "3",
            "--json",
        ]);
        assert_eq!(code, 0, "{err}");
        serde_json::from_str(&out).unwrap()
    };
    for policy in ["exact", "qp", "nominal-qp"] {
        let v = run(policy);
        // The QP moves u_ref near the obstacles; no shield runs, so no interventions.
        assert!(v["filtered_steps"].as_u64().unwrap() > 0, "{policy}: {v}");
        assert!(
            v["filtered_steps"].as_u64() < v["steps"].as_u64(),
            "{policy}: {v}"
        );
        assert_eq!(v["interventions"], 0, "{policy}: {v}");
    }
}

/// The water vehicle written as expressions flies the built-in's episodes, as other
/// tools see them: `simulate --json` with every count equal and every number within
/// 1e-9 (the rows differ by rounding only: closed form against the symbolic tape).
#[test]
fn the_expression_twin_prints_the_built_in_simulate_json() {
    let run = |config: &str, disturbance: &str| -> Value {
        let (code, out, err) = cbfd(&[
            "simulate",
            "--config",
            config,
            "--policy",
            "exact",
            "--disturbance",
            disturbance,
            "--episodes",
            "4",
            "--json",
        ]);
        assert_eq!(code, 0, "{err}");
        serde_json::from_str(&out).unwrap()
    };
    for disturbance in ["random", "worst"] {
        let built = run("config/water_vehicle.toml", disturbance);
        let twin = run("config/water_vehicle_expr.toml", disturbance);
        let (b, t) = (built.as_object().unwrap(), twin.as_object().unwrap());
        assert_eq!(b.keys().collect::<Vec<_>>(), t.keys().collect::<Vec<_>>());
        for (key, bv) in b {
            let tv = &t[key];
            match (bv.as_f64(), tv.as_f64()) {
                (Some(x), Some(y)) if bv.is_f64() || tv.is_f64() => assert!(
                    (x - y).abs() <= 1e-9 * (1.0 + x.abs()),
                    "{disturbance} {key}: {x} vs {y}"
                ),
                _ => assert_eq!(bv, tv, "{disturbance} {key}"),
            }
        }
    }
}

/// `cbfd certify` as a user runs it: a weights file written by `Mlp::to_safetensors`
/// (the double integrator's constant network `u = 1`, certified by hand in
/// `core/tests/certify.rs`), the JSON report, the three files, and bad regions refused
/// with the flag named.
#[test]
fn certify_reports_fractions_writes_its_files_and_refuses_bad_regions() {
    use cbfd_core::nn::{Activation, FeatureMap, Layer, Mlp};
    let sc = cbfd_core::Scenario::from_file(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/double_integrator.toml"
    )))
    .unwrap();
    let model = &sc.model;
    let mlp = Mlp::for_model(
        model,
        FeatureMap::for_model(model),
        Activation::Relu,
        vec![
            Layer::new(2, 1, vec![0.0, 0.0], vec![0.0]),
            Layer::new(1, 1, vec![0.0], vec![1.0]),
        ],
    );
    let dir = std::env::temp_dir().join(format!("cbfd-certify-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let weights = dir.join("constant.safetensors");
    std::fs::write(&weights, mlp.to_safetensors().unwrap()).unwrap();
    let out = dir.join("out");
    let rrd = dir.join("certificate.rrd");
    // `certify` on the box `[2, 3] x [0, 1]` with `extra` flags: its JSON.
    let certify_box = |extra: &[&str]| -> Value {
        let mut args = vec![
            "certify",
            "--config",
            "config/double_integrator.toml",
            "--weights",
            weights.to_str().unwrap(),
            "--region",
            "2,0..3,1",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(extra);
        let (code, stdout, err) = cbfd(&args);
        assert_eq!(code, 0, "{err}");
        serde_json::from_str(&stdout).unwrap()
    };
    // The box lies outside the obstacle's layer (psi_1 cannot reach 0 within one
    // hold from it): cleared, with no layer volume to share.
    let v = certify_box(&[]);
    assert_eq!(
        (v["cleared"].as_u64(), v["boxes"].as_u64()),
        (Some(1), Some(1)),
        "{v}"
    );
    assert_eq!(v["barriers"][0]["volume"], 0.0, "{v}");
    assert_eq!(v["rate_bounded"], false, "{v}");
    // `--everywhere` asks the row there too.
    let v = certify_box(&["--everywhere", "--record", rrd.to_str().unwrap()]);
    assert_eq!(v["verified"], 1.0, "{v}");
    assert_eq!(v["falsified"], 0.0, "{v}");
    assert_eq!(v["proven_infeasible"], 0.0, "{v}");
    // The hand bound 5.4 less the margin of the scenario's 0.01 s hold.
    assert_eq!(v["hold"], 0.01, "{v}");
    let bound = v["worst_certified_bound"].as_f64().unwrap();
    assert!(0.0 < bound && bound < 5.4, "{v}");
    for f in ["certify.json", "certify.md", "certify.png"] {
        assert!(out.join(f).exists(), "{f}");
    }
    // The boxes as a layer of the map, read back by Rerun's own decoder.
    let rows = common::decode(&rrd);
    assert_eq!(
        rows.get("/world/certificate/verified"),
        Some(&1),
        "{rows:?}"
    );
    assert!(!rows.contains_key("/world/certificate/falsified"));
    // Without `--region`, the scenario's `[certify]` box (a run setting: the weights
    // of the scenario without it still fit).
    let with_region = dir.join("with_region.toml");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/double_integrator.toml"
    ))
    .unwrap();
    std::fs::write(
        &with_region,
        format!("{text}\n[certify]\nlower = [2.0, 0.0]\nupper = [3.0, 1.0]\n"),
    )
    .unwrap();
    let (code, stdout, err) = cbfd(&[
        "certify",
        "--config",
        with_region.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "--everywhere",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["region_lower"], serde_json::json!([2.0, 0.0]), "{v}");
    assert_eq!(v["region_upper"], serde_json::json!([3.0, 1.0]), "{v}");
    assert_eq!(v["verified"], 1.0, "{v}");
    for (region, needle) in [
        ("2,0..3", "--region"),
        ("3,0..2,1", "--region"),
        ("2,0,0..3,1,1", "--region"),
        ("nan,0..3,1", "--region"),
    ] {
        let (code, _, err) = cbfd(&[
            "certify",
            "--config",
            "config/double_integrator.toml",
            "--weights",
            weights.to_str().unwrap(),
            "--region",
            region,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(code, 2, "{region}: {err}");
        assert!(err.contains(needle), "{region}: {err}");
        assert!(!err.contains("panicked"), "{region}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `cbfd check-certificate` as a user runs it on what `cbfd certify` wrote: every
/// claim proven again (exit 0); a falsified box relabelled verified in leaves.jsonl
/// is named and fails the command; other weights are refused.
#[test]
fn check_certificate_proves_the_leaves_again_and_fails_on_a_planted_one() {
    use cbfd_core::nn::{Activation, FeatureMap, Layer, Mlp};
    let sc = cbfd_core::Scenario::from_file(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/double_integrator.toml"
    )))
    .unwrap();
    let model = &sc.model;
    // Into the obstacle for x1 < 1.8, away from it beyond: u = 5 - 40 relu(1.8 - x1).
    let mut mlp = Mlp::for_model(
        model,
        FeatureMap::for_model(model),
        Activation::Relu,
        vec![
            Layer::new(2, 1, vec![-1.0, 0.0], vec![1.8]),
            Layer::new(1, 1, vec![-40.0], vec![5.0]),
        ],
    );
    let dir = std::env::temp_dir().join(format!("cbfd-check-certificate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let weights = dir.join("planted.safetensors");
    std::fs::write(&weights, mlp.to_safetensors().unwrap()).unwrap();
    let out = dir.join("out");
    let (code, _, err) = cbfd(&[
        "certify",
        "--config",
        "config/double_integrator.toml",
        "--weights",
        weights.to_str().unwrap(),
        "--region",
        "1,-2..4,2",
        "--max-boxes",
        "4000",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let check = |w: &std::path::Path| {
        cbfd(&[
            "check-certificate",
            out.to_str().unwrap(),
            "--config",
            "config/double_integrator.toml",
            "--weights",
            w.to_str().unwrap(),
        ])
    };
    let (code, text, err) = check(&weights);
    assert_eq!(code, 0, "{text}{err}");
    assert!(
        text.contains("proven again") && text.contains("the boxes tile the region"),
        "{text}"
    );
    // A falsified box claimed verified.
    let path = out.join("leaves.jsonl");
    let leaves = std::fs::read_to_string(&path).unwrap();
    let (at, line) = leaves
        .lines()
        .enumerate()
        .find(|(_, l)| l.contains("\"claim\":\"falsified\""))
        .unwrap();
    let planted = line
        .replace("\"claim\":\"falsified\"", "\"claim\":\"verified\"")
        .replace(
            &line[line.find("\"bound\":").unwrap()..line.find(",\"margin\"").unwrap()],
            "\"bound\":0.0",
        );
    std::fs::write(&path, leaves.replace(line, &planted)).unwrap();
    let (code, text, err) = check(&weights);
    assert_ne!(code, 0, "{text}");
    assert!(
        text.contains(&format!("not proven: leaf {}", at - 1))
            && err.contains("1 of the boxes claimed proven were not proven again"),
        "{text}{err}"
    );
    // Weights one ulp away are another network.
    mlp.layers[1].b[0] = mlp.layers[1].b[0].next_up();
    let other = dir.join("other.safetensors");
    std::fs::write(&other, mlp.to_safetensors().unwrap()).unwrap();
    let (code, _, err) = check(&other);
    assert_ne!(code, 0);
    assert!(err.contains("not these weights"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `cbfd train` is DAgger's training call on the given data: the network it writes is
/// `train(model, D, [nn], warm, nn.seed)`'s, bit for bit, from fresh weights or from
/// `--warm`; a dataset of another system and a warm start of other layers are refused.
#[test]
fn train_writes_the_training_calls_network_and_refuses_mismatches() {
    use cbfd_core::nn::Mlp;
    use cbfd_learn::train::{train, Dataset};
    let dir = std::env::temp_dir().join(format!("cbfd-train-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let config = "config/water_vehicle.toml";
    let sc = cbfd_core::Scenario::from_file(&common::root().join(config)).unwrap();
    let mut data = Dataset::new(3, 1);
    for x0 in sc.model.sample_initial_states(600, 5) {
        data.push(&x0, &[(x0[0] - x0[1]).sin() + x0[2].cos()]);
    }
    let dataset = dir.join("dataset.safetensors");
    std::fs::write(&dataset, data.to_safetensors().unwrap()).unwrap();
    let parameters = |mlp: &Mlp| -> Vec<u32> {
        let layers = mlp.layers.iter().flat_map(|l| [&l.w, &l.b]);
        [&mlp.in_mean, &mlp.in_std, &mlp.out_mean, &mlp.out_std]
            .into_iter()
            .chain(layers)
            .flatten()
            .map(|v| v.to_bits())
            .collect()
    };
    let read =
        |path: &std::path::Path| Mlp::from_safetensors(&std::fs::read(path).unwrap()).unwrap();
    let (cold, warm) = (dir.join("cold.safetensors"), dir.join("warm.safetensors"));
    let path = |p: &std::path::Path| p.to_str().unwrap().to_owned();
    let cbfd_train = |dataset: &std::path::Path, warm: Option<&std::path::Path>, out| {
        let (dataset, out) = (path(dataset), path(out));
        let mut args = vec![
            "train",
            "--config",
            config,
            "--dataset",
            &dataset,
            "--out",
            &out,
        ];
        let warm = warm.map(path);
        if let Some(w) = &warm {
            args.extend(["--warm", w]);
        }
        args.push("--json");
        cbfd(&args)
    };
    let (code, out, err) = cbfd_train(&dataset, None, &cold);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["samples"], 600);
    assert!(v["epochs"].as_u64().unwrap() >= 1 && v["val_loss"].as_f64().unwrap().is_finite());
    let nn = &sc.run.nn;
    let (expected, _) = train(&sc.model, &data, nn, None, nn.seed, &mut |_, _, _| {}).unwrap();
    assert!(
        parameters(&read(&cold)) == parameters(&expected),
        "not the training call's network"
    );
    let (code, _, err) = cbfd_train(&dataset, Some(&cold), &warm);
    assert_eq!(code, 0, "{err}");
    let (expected, _) = train(
        &sc.model,
        &data,
        nn,
        Some(&read(&cold)),
        nn.seed,
        &mut |_, _, _| {},
    )
    .unwrap();
    assert!(
        parameters(&read(&warm)) == parameters(&expected),
        "not the warm start's network"
    );
    assert!(parameters(&read(&warm)) != parameters(&read(&cold)));
    // Another system's data (4 states) and a NaN label.
    let mut other = Dataset::new(4, 1);
    other.push(&[0.0; 4], &[0.0]);
    other.push(&[1.0; 4], &[1.0]);
    let other_path = dir.join("other.safetensors");
    std::fs::write(&other_path, other.to_safetensors().unwrap()).unwrap();
    let (code, _, err) = cbfd_train(&other_path, None, &warm);
    assert_ne!(code, 0);
    assert!(
        err.contains("other.safetensors") && err.contains("4 states"),
        "{err}"
    );
    let mut nan = Dataset::new(3, 1);
    nan.push(&[7.0, 4.0, 0.5], &[f64::NAN]);
    nan.push(&[7.0, 4.0, 0.6], &[0.0]);
    std::fs::write(&other_path, nan.to_safetensors().unwrap()).unwrap();
    let (code, _, err) = cbfd_train(&other_path, None, &warm);
    assert_ne!(code, 0);
    assert!(
        err.contains("`labels` has a non-finite value (NaN)"),
        "{err}"
    );
    let mut narrow = sc.run.nn.clone();
    narrow.hidden = vec![8];
    let (small, _) = train(&sc.model, &data, &narrow, None, 1, &mut |_, _, _| {}).unwrap();
    // A warm start of other layers, another activation, or other inputs.
    let refused_warm = |mlp: &Mlp, says: &str| {
        let file = dir.join("other_warm.safetensors");
        std::fs::write(&file, mlp.to_safetensors().unwrap()).unwrap();
        let (code, _, err) = cbfd_train(&dataset, Some(&file), &warm);
        assert_ne!(code, 0);
        assert!(err.contains("--warm") && err.contains(says), "{err}");
    };
    refused_warm(&small, "[8]");
    let mut tanh = read(&cold);
    tanh.activation = cbfd_core::nn::Activation::Tanh;
    refused_warm(&tanh, "Tanh");
    let mut inputs = read(&cold);
    let four: Vec<String> = ["x1", "x2", "x3", "cos(x3)"].map(String::from).into();
    inputs.features = cbfd_core::nn::FeatureMap::configured(&sc.model, Some(&four)).unwrap();
    refused_warm(&inputs, "nn.features");
    std::fs::remove_dir_all(&dir).unwrap();
}
