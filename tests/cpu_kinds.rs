//! An episode is the same on every CPU: on x86-64, glibc picks FMA variants of
//! `sin`, `cos`, `atan2`, `exp` and `pow` at run time, and
//! `GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX` makes it run the variants a
//! CPU without them runs. cbfd's arithmetic takes none of them (`cbfd_core::math`), so
//! `cbfd simulate`'s traces of the expert, the network and the shield are the same
//! file either way.

mod common;

use cbfd_core::nn::{Activation, FeatureMap, Layer, Mlp};
use common::root;
use std::process::Command;

/// Without AVX, AVX2, FMA and FMA4, as glibc sees the CPU.
const OLDER_CPU: &str = "glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX";

/// A network for `config` (its feature map, 32 x 32 ReLU), with weights from a
/// fixed stream.
fn network(config: &std::path::Path) -> Mlp {
    let sc = cbfd_core::Scenario::from_file(config).unwrap();
    let model = &sc.model;
    let features = FeatureMap::configured(model, sc.run.nn.features.as_deref()).unwrap();
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 1.5
    };
    let widths = [features.dim(), 32, 32, model.system.m()];
    let layers = widths
        .windows(2)
        .map(|w| {
            let weights = (0..w[0] * w[1]).map(|_| next()).collect();
            Layer::new(w[0], w[1], weights, (0..w[1]).map(|_| next()).collect())
        })
        .collect();
    let d = features.dim();
    let m = model.system.m();
    Mlp {
        features,
        activation: Activation::Relu,
        in_mean: vec![5.0; d],
        in_std: vec![3.0; d],
        out_mean: vec![0.0; m],
        out_std: vec![2.0; m],
        layers,
        u_lower: None,
        u_upper: None,
        scenario_name: model.name.clone(),
        scenario_hash: model.hash,
        iteration: 0,
        metrics: String::new(),
    }
}

fn trace(
    config: &str,
    policy: &str,
    weights: &std::path::Path,
    out: &std::path::Path,
    env: Option<&str>,
) -> Vec<u8> {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cbfd"));
    c.current_dir(root())
        .args([
            "simulate",
            "--config",
            config,
            "--policy",
            policy,
            "--weights",
        ])
        .arg(weights)
        .args([
            "--episodes",
            "3",
            "--seed",
            "4",
            "--disturbance",
            "random",
            "--json",
        ])
        .arg("--trace")
        .arg(out);
    if let Some(e) = env {
        c.env("GLIBC_TUNABLES", e);
    }
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::read(out).unwrap()
}

#[test]
fn an_episode_is_the_same_on_a_cpu_without_fma() {
    let dir = std::env::temp_dir().join(format!("cbfd-cpu-kinds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for config in ["config/water_vehicle.toml", "config/unicycle_accel.toml"] {
        let weights = dir.join("net.safetensors");
        std::fs::write(
            &weights,
            network(&root().join(config)).to_safetensors().unwrap(),
        )
        .unwrap();
        for policy in ["exact", "nn", "shielded"] {
            let here = trace(config, policy, &weights, &dir.join("here.csv"), None);
            let older = trace(
                config,
                policy,
                &weights,
                &dir.join("older.csv"),
                Some(OLDER_CPU),
            );
            assert!(here.len() > 2_000, "{config} {policy}: a short trace");
            assert!(
                here == older,
                "{config} {policy}: the traces differ with {OLDER_CPU}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
