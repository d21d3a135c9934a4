//! The network kernel computes the same bits on every path: the 8-lane AVX2 code this
//! CPU runs (`Mlp::forward`) and the portable code a CPU without AVX2, or an aarch64
//! one, runs (`Mlp::forward_portable`), on 10^5 states for a network of every shipped
//! scenario's `[nn]` shape and features, ReLU and tanh.

mod common;

use cbfd_core::nn::{Activation, FeatureMap, Layer, KERNEL};
use cbfd_core::prelude::*;
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};

#[test]
fn every_path_of_the_network_kernel_gives_the_same_bits() {
    assert_eq!(KERNEL, "f32-mul-add-in-order");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    assert!(files.len() >= 8, "{files:?}");
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(34);
    let mut compared = 0;
    for file in &files {
        let sc = Scenario::from_file(file).unwrap();
        let model = &sc.model;
        let nn = &sc.run.nn;
        let features = FeatureMap::configured(model, nn.features.as_deref()).unwrap();
        let mut widths = vec![features.dim()];
        widths.extend(&nn.hidden);
        widths.push(model.system.m());
        for activation in [Activation::Relu, Activation::Tanh] {
            let layers: Vec<Layer> = widths
                .windows(2)
                .map(|w| common::random_layer(&mut rng, w[0], w[1], 1.0))
                .collect();
            let mut mlp = common::network(model, features.clone(), layers, activation);
            // Normalizations that round, as a trained network's do.
            for v in mlp.in_mean.iter_mut().chain(&mut mlp.out_mean) {
                *v = rng.random_range(-1.0..1.0);
            }
            for v in mlp.in_std.iter_mut().chain(&mut mlp.out_std) {
                *v = rng.random_range(0.1..3.0);
            }
            let n = model.system.n();
            let (mut a, mut b) = (vec![0.0; model.system.m()], vec![0.0; model.system.m()]);
            for _ in 0..100_000 / (files.len() * 2) + 1 {
                let x: Vec<f64> = (0..n).map(|_| rng.random_range(-12.0..12.0)).collect();
                mlp.forward(&x, &mut a);
                mlp.forward_portable(&x, &mut b);
                let bits = |v: &[f64]| v.iter().map(|u| u.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&a), bits(&b), "{file:?} {activation:?} at {x:?}");
                compared += 1;
            }
        }
    }
    assert!(compared >= 100_000, "{compared}");
}
