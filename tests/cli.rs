//! `cbfd eval` and `cbfd simulate` as other tools call them: the real binary.

use serde_json::Value;
use std::process::Command;

fn cbfd(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_cbfd"))
        .args(args)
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
    for k in [
        "episodes",
        "reached",
        "collisions",
        "min_h",
        "infeasible_steps",
        "relaxed_steps",
        "mean_time_to_goal",
    ] {
        assert!(v.get(k).is_some(), "missing {k}: {v}");
    }
    assert_eq!(v["episodes"], 4);
    assert_eq!(v["collisions"], 0);
}

#[test]
fn bad_arguments_fail_cleanly() {
    for args in [
        vec![
            "eval",
            "--config",
            "config/water_vehicle.toml",
            "--state",
            "1,2",
        ],
        vec![
            "eval",
            "--config",
            "config/water_vehicle.toml",
            "--state",
            "1,nan,2",
        ],
        vec![
            "eval",
            "--config",
            "config/water_vehicle.toml",
            "--state",
            "1,x,2",
        ],
        vec![
            "eval",
            "--config",
            "config/water_vehicle.toml",
            "--state",
            "8,8,0",
            "--w",
            "0,1",
        ],
        vec!["eval", "--config", "config/nope.toml", "--state", "8,8,0"],
        vec![
            "simulate",
            "--config",
            "config/water_vehicle.toml",
            "--policy",
            "magic",
        ],
        vec![
            "simulate",
            "--config",
            "config/water_vehicle.toml",
            "--policy",
            "exact",
            "--disturbance",
            "constant:0.5",
        ],
        vec![
            "simulate",
            "--config",
            "config/water_vehicle.toml",
            "--policy",
            "exact",
            "--disturbance",
            "gusty",
        ],
        vec![
            "simulate",
            "--config",
            "config/water_vehicle.toml",
            "--policy",
            "exact",
            "--episodes",
            "0",
        ],
    ] {
        let (code, _, err) = cbfd(&args);
        assert_ne!(code, 0, "{args:?} succeeded");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(err.contains("error"), "{args:?}: {err}");
    }
}
