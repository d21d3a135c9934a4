//! `--shard K/N` and `cbfd merge` as a cluster runs them: each shard its own process,
//! the merge equal to the unsharded run bit for bit, and every shard set that is not
//! one whole run refused with the culprit named.

use std::path::{Path, PathBuf};
use std::process::Command;

fn cbfd(args: &[&str], env: &[(&str, &str)]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_cbfd"))
        .args(args)
        .env_remove("JOB_COMPLETION_INDEX")
        .env_remove("SLURM_ARRAY_TASK_ID")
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

fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("cbfd-shards-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The evaluate matrix of the test: two experts under two disturbances; 31 episodes,
/// so the three shards hold 11, 10 and 10.
const EVALUATE: &[&str] = &[
    "evaluate",
    "--config",
    "config/water_vehicle.toml",
    "--episodes",
    "31",
    "--seed",
    "5",
    "--policy",
    "exact",
    "--policy",
    "nominal-qp",
    "--disturbance",
    "random",
    "--disturbance",
    "worst",
];

fn with(base: &[&str], more: &[&str]) -> Vec<String> {
    base.iter().chain(more).map(|s| s.to_string()).collect()
}

fn run(args: &[String], env: &[(&str, &str)]) -> String {
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    let (code, out, err) = cbfd(&a, env);
    assert_eq!(code, 0, "{args:?}: {err}");
    out
}

/// The three shards of [`EVALUATE`] into `dir`, started at once as separate processes;
/// shard 1 reads its index from a Kubernetes Indexed Job's variable, shard 2 from a
/// Slurm array task's.
fn evaluate_shards(dir: &Path) {
    let out = dir.to_str().unwrap();
    let children: Vec<_> = [
        ("0/3", None),
        ("auto/3", Some(("JOB_COMPLETION_INDEX", "1"))),
        ("auto/3", Some(("SLURM_ARRAY_TASK_ID", "2"))),
    ]
    .into_iter()
    .map(|(shard, var)| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_cbfd"));
        c.args(with(EVALUATE, &["--shard", shard, "--out", out]))
            .env_remove("JOB_COMPLETION_INDEX")
            .env_remove("SLURM_ARRAY_TASK_ID")
            .current_dir(env!("CARGO_MANIFEST_DIR"));
        if let Some((k, v)) = var {
            c.env(k, v);
        }
        c.output()
    })
    .collect();
    for c in children {
        let c = c.expect("run cbfd");
        assert!(c.status.success(), "{}", String::from_utf8_lossy(&c.stderr));
    }
    for k in 0..3 {
        assert!(
            dir.join(format!("shard-{k}-of-3.json")).exists(),
            "shard {k}"
        );
    }
}

#[test]
fn three_evaluate_shards_merge_to_the_unsharded_run_bit_for_bit() {
    let root = scratch("evaluate");
    let whole_dir = root.join("whole");
    let whole = run(
        &with(EVALUATE, &["--out", whole_dir.to_str().unwrap(), "--json"]),
        &[],
    );
    let parts = root.join("parts");
    evaluate_shards(&parts);
    let merged_dir = root.join("merged");
    let merged = run(
        &with(
            &["merge", parts.to_str().unwrap()],
            &["--out", merged_dir.to_str().unwrap(), "--json"],
        ),
        &[],
    );
    assert_eq!(merged, whole);
    assert_eq!(
        std::fs::read(merged_dir.join("evaluate.json")).unwrap(),
        std::fs::read(whole_dir.join("evaluate.json")).unwrap()
    );
    assert_eq!(
        std::fs::read(merged_dir.join("evaluate.md")).unwrap(),
        std::fs::read(whole_dir.join("evaluate.md")).unwrap()
    );
    assert!(merged_dir.join("evaluate.png").exists());
    // Each shard flew its own share of every cell.
    for (k, share) in [(0, 11), (1, 10), (2, 10)] {
        let v: serde_json::Value = serde_json::from_slice(
            &std::fs::read(parts.join(format!("shard-{k}-of-3.json"))).unwrap(),
        )
        .unwrap();
        for t in v["tallies"].as_array().unwrap() {
            assert_eq!(t["episodes"], share, "shard {k}: {t}");
        }
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn simulate_shards_merge_to_simulate_json_bit_for_bit() {
    let root = scratch("simulate");
    let base = [
        "simulate",
        "--config",
        "config/double_integrator.toml",
        "--policy",
        "exact",
        "--disturbance",
        "random",
        "--episodes",
        "40",
    ];
    let whole = run(&with(&base, &["--json"]), &[]);
    let out = root.to_str().unwrap();
    for k in ["0/2", "1/2"] {
        run(&with(&base, &["--shard", k, "--out", out]), &[]);
    }
    let merged = run(&with(&["merge", out], &["--json"]), &[]);
    assert_eq!(merged, whole);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_missing_duplicated_or_foreign_shard_is_refused_by_name() {
    let root = scratch("refused");
    let parts = root.join("parts");
    evaluate_shards(&parts);
    let shard = |k: usize| parts.join(format!("shard-{k}-of-3.json"));
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let merge = |files: &[String]| {
        let mut a = vec!["merge".to_string()];
        a.extend(files.iter().cloned());
        a.extend(["--out".into(), s(&root.join("merged"))]);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        let (code, _, err) = cbfd(&a, &[]);
        assert_ne!(code, 0, "{files:?} merged");
        assert!(!err.contains("panicked"), "{err}");
        err
    };
    let err = merge(&[s(&shard(0)), s(&shard(2))]);
    assert!(err.contains("missing shard 1/3"), "{err}");
    let err = merge(&[s(&parts), s(&shard(1))]);
    assert!(err.contains("shard 1/3 is given twice"), "{err}");

    // Another seed, another config, another version: a shard of another run.
    let foreign = root.join("foreign");
    let mut args = with(EVALUATE, &["--shard", "1/3", "--out"]);
    args.push(s(&foreign));
    assert_eq!(args[5], "--seed");
    args[6] = "6".into();
    run(&args, &[]);
    let err = merge(&[
        s(&shard(0)),
        s(&foreign.join("shard-1-of-3.json")),
        s(&shard(2)),
    ]);
    assert!(err.contains("its seed differs"), "{err}");
    assert!(
        err.contains(&s(&foreign.join("shard-1-of-3.json"))),
        "{err}"
    );

    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/water_vehicle.toml"),
    )
    .unwrap();
    let other_config = root.join("water_vehicle_longer.toml");
    std::fs::write(
        &other_config,
        text.replacen("horizon_s = 40.0", "horizon_s = 41.0", 1),
    )
    .unwrap();
    let mut args = with(EVALUATE, &["--shard", "1/3", "--out"]);
    args.push(s(&root.join("other")));
    args[2] = s(&other_config);
    run(&args, &[]);
    let err = merge(&[
        s(&shard(0)),
        s(&root.join("other/shard-1-of-3.json")),
        s(&shard(2)),
    ]);
    assert!(err.contains("its config (config_digest) differs"), "{err}");

    let old = root.join("old-version.json");
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(shard(1)).unwrap()).unwrap();
    v["run"]["version"] = "0.0.1".into();
    std::fs::write(&old, v.to_string()).unwrap();
    let err = merge(&[s(&shard(0)), s(&old), s(&shard(2))]);
    assert!(err.contains("its version differs"), "{err}");

    let err = merge(&[s(&root.join("no-such-file.json"))]);
    assert!(err.contains("no-such-file.json"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn bad_shard_arguments_are_refused_with_the_flag_named() {
    for (shard, env, needle) in [
        ("3/3", None, "not below N = 3"),
        ("1/0", None, "N must be >= 1"),
        ("x/3", None, "K must be a whole number"),
        ("2", None, "expected K/N"),
        ("auto/3", None, "JOB_COMPLETION_INDEX"),
        (
            "auto/3",
            Some(("SLURM_ARRAY_TASK_ID", "7")),
            "7 (from SLURM_ARRAY_TASK_ID)",
        ),
    ] {
        let env: Vec<(&str, &str)> = env.into_iter().collect();
        let (code, _, err) = cbfd(
            &with(EVALUATE, &["--shard", shard])
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>(),
            &env,
        );
        assert_eq!(code, 2, "{shard}: {err}");
        assert!(
            err.contains("--shard") && err.contains(needle),
            "{shard}: {err}"
        );
    }
    // A simulate shard needs somewhere to write.
    let (code, _, err) = cbfd(
        &[
            "simulate",
            "--config",
            "config/water_vehicle.toml",
            "--policy",
            "exact",
            "--shard",
            "0/2",
        ],
        &[],
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--out"), "{err}");
}

/// A small fixed network for the water vehicle (8 ReLU units, weights from a formula),
/// written by `Mlp::to_safetensors` into `dir`: rough enough that the certificate has
/// boxes of every verdict and the falsifier something to find.
fn network(dir: &Path) -> PathBuf {
    use cbfd_core::nn::{Activation, FeatureMap, Layer, Mlp};
    let sc = cbfd_core::Scenario::from_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("config/water_vehicle.toml"),
    )
    .unwrap();
    let model = &sc.model;
    let features = FeatureMap::for_model(model);
    let (inp, hidden) = (features.dim(), 8);
    let w = |k: usize, a: f32| ((k as f32 * a).sin() * 0.8, (k as f32 * a).cos() * 0.5);
    let mlp = Mlp::for_model(
        model,
        features,
        Activation::Relu,
        vec![
            Layer::new(
                inp,
                hidden,
                (0..inp * hidden).map(|k| w(k, 1.7).0).collect(),
                (0..hidden).map(|k| w(k, 0.9).1).collect(),
            ),
            Layer::new(
                hidden,
                1,
                (0..hidden).map(|k| w(k, 2.3).0).collect(),
                vec![0.1],
            ),
        ],
    );
    let path = dir.join("net.safetensors");
    std::fs::write(&path, mlp.to_safetensors().unwrap()).unwrap();
    path
}

/// `base` with `--shard K/3 --out dir` for K = 0, 1, 2, as three processes at once.
fn three_shards(base: &[&str], dir: &Path) {
    let out = dir.to_str().unwrap();
    let children: Vec<_> = (0..3)
        .map(|k| {
            Command::new(env!("CARGO_BIN_EXE_cbfd"))
                .args(with(base, &["--shard", &format!("{k}/3"), "--out", out]))
                .env_remove("JOB_COMPLETION_INDEX")
                .env_remove("SLURM_ARRAY_TASK_ID")
                .current_dir(env!("CARGO_MANIFEST_DIR"))
                .stderr(std::process::Stdio::piped())
                .spawn()
                .expect("start a shard")
        })
        .collect();
    for c in children {
        let o = c.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
}

fn json(s: &str) -> serde_json::Value {
    serde_json::from_str(s).unwrap_or_else(|e| panic!("{e}: {s}"))
}

#[test]
fn falsify_islands_sharded_merge_to_the_unsharded_search_bit_for_bit() {
    let dir = scratch("falsify");
    let net = scratch("falsify-net");
    let weights = network(&net);
    let base = [
        "falsify",
        "--config",
        "config/water_vehicle.toml",
        "--policy",
        "nn",
        "--weights",
        weights.to_str().unwrap(),
        "--budget",
        "61",
        "--elites",
        "2",
        "--seed",
        "3",
    ];
    three_shards(&base, &dir);
    let merged = json(&run(
        &with(&["merge", dir.to_str().unwrap(), "--json"], &[]),
        &[],
    ));
    let whole = json(&run(&with(&base, &["--islands", "3", "--json"]), &[]));
    assert_eq!(merged, whole);
    assert_eq!(whole["evaluated"], 61);
    assert_eq!(whole["findings"].as_array().unwrap().len(), 2);
    // Three islands are another search than one: the shards are not the one-island run.
    let one = json(&run(&with(&base, &["--json"]), &[]));
    assert_ne!(one["findings"], whole["findings"]);
    // A certificate's shard is not one of this run.
    let other = scratch("falsify-mixed");
    std::fs::copy(
        dir.join("shard-0-of-3.json"),
        other.join("shard-0-of-3.json"),
    )
    .unwrap();
    std::fs::copy(
        dir.join("shard-1-of-3.json"),
        other.join("shard-1-of-3.json"),
    )
    .unwrap();
    let (code, _, err) = cbfd(&["merge", other.to_str().unwrap()], &[]);
    assert_eq!(code, 2);
    assert!(err.contains("missing shard 2/3"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&other);
    let _ = std::fs::remove_dir_all(&net);
    let _ = std::fs::remove_dir_all(&net);
}

#[test]
fn certify_parts_sharded_merge_to_the_unsharded_certificate_bit_for_bit() {
    let dir = scratch("certify");
    let weights = network(&dir);
    let base = [
        "certify",
        "--config",
        "config/water_vehicle.toml",
        "--weights",
        weights.to_str().unwrap(),
        "--max-boxes",
        "900",
        "--seed",
        "2",
        // Next to obstacle 3, so that its layer has boxes of several verdicts.
        "--region",
        "6,3.5,-3.2..9,6.5,3.2",
    ];
    three_shards(&base, &dir.join("shards"));
    let merged_out = dir.join("merged");
    let whole_out = dir.join("whole");
    let untimed = |mut v: serde_json::Value| {
        let o = v.as_object_mut().unwrap();
        assert!(o.remove("seconds").is_some() && o.remove("boxes_per_second").is_some());
        v
    };
    let merged = untimed(json(&run(
        &with(
            &[
                "merge",
                dir.join("shards").to_str().unwrap(),
                "--json",
                "--out",
            ],
            &[merged_out.to_str().unwrap()],
        ),
        &[],
    )));
    let whole = untimed(json(&run(
        &with(
            &base,
            &[
                "--parts",
                "3",
                "--json",
                "--out",
                whole_out.to_str().unwrap(),
            ],
        ),
        &[],
    )));
    assert_eq!(merged, whole);
    let boxes = whole["boxes"].as_u64().unwrap();
    assert!((300..=900).contains(&boxes), "{boxes} boxes");
    // Boxes of several verdicts, from every part.
    assert!(
        whole["worst_certified_bound"].is_number(),
        "some box verified: {whole}"
    );
    assert!(whole["falsified"].as_f64().unwrap() > 0.01, "{whole}");
    assert!(whole["undecided"].as_f64().unwrap() > 0.01, "{whole}");
    assert!(whole["cleared"].as_u64().unwrap() > 10, "{whole}");
    let file = |d: &Path| {
        untimed(json(
            &std::fs::read_to_string(d.join("certify.json")).unwrap(),
        ))
    };
    assert_eq!(file(&merged_out), file(&whole_out));
    assert!(merged_out.join("certify.png").is_file());
    // The leaves too, and a second program proves every claim of the merged ones
    // again: three parts' root boxes, each split into its boxes.
    let leaves = |d: &Path| std::fs::read(d.join("leaves.jsonl")).unwrap();
    assert_eq!(leaves(&merged_out), leaves(&whole_out));
    let checked = json(&run(
        &with(
            &[
                "check-certificate",
                merged_out.to_str().unwrap(),
                "--json",
                "--weights",
            ],
            &[
                weights.to_str().unwrap(),
                "--config",
                "config/water_vehicle.toml",
            ],
        ),
        &[],
    ));
    assert_eq!(checked["failed"], 0, "{checked}");
    assert!(checked["tiling_error"].is_null(), "{checked}");
    let verified = &checked["claims"][0];
    assert_eq!(verified["claim"], "verified");
    assert!(verified["listed"].as_u64().unwrap() > 0, "{checked}");
    assert_eq!(verified["proven"], verified["listed"], "{checked}");
    // A falsifier's shard among them is refused, its file named.
    let falsify = scratch("certify-foreign");
    three_shards(
        &[
            "falsify",
            "--config",
            "config/water_vehicle.toml",
            "--policy",
            "exact",
            "--budget",
            "6",
            "--elites",
            "1",
        ],
        &falsify,
    );
    std::fs::copy(
        falsify.join("shard-2-of-3.json"),
        dir.join("shards").join("shard-2-of-3.json"),
    )
    .unwrap();
    let (code, _, err) = cbfd(&["merge", dir.join("shards").to_str().unwrap()], &[]);
    assert_eq!(code, 2);
    assert!(
        err.contains("shard-2-of-3.json") && err.contains("command differs"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&falsify);
}

/// Shard files carry floats (minima, leaf bounds, findings) that the merge must read
/// back to the same bits. serde_json parses some shortest decimal forms an ulp off
/// unless its `float_roundtrip` feature is on (the workspace turns it on).
#[test]
fn shard_files_read_every_float_back_to_the_same_bits() {
    for v in [
        97.45365320034685_f64,
        0.30000000000000004,
        5e-324,
        1.7976931348623157e308,
    ] {
        let text = serde_json::to_string(&v).unwrap();
        let back: f64 = serde_json::from_str(&text).unwrap();
        assert_eq!(back.to_bits(), v.to_bits(), "{text}");
    }
    let tally = cbfd_core::simulate::Tally {
        min_h: Some(97.45365320034685),
        ..Default::default()
    };
    let back: cbfd_core::simulate::Tally =
        serde_json::from_str(&serde_json::to_string(&tally).unwrap()).unwrap();
    assert_eq!(back, tally);
}
