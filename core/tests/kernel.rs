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

/// The kernel's saturation keeps its output in `U` where `U`'s bounds are not `f32`
/// values: `0.3 as f32` is above `0.3`, so the bounds are rounded inward, to the
/// nearest `f32` inside.
#[test]
fn the_saturation_keeps_the_output_inside_u_rounded_inward() {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/double_integrator.toml"),
    )
    .unwrap()
    .replace("lower = [-20.0]", "lower = [-0.3]")
    .replace("upper = [20.0]", "upper = [0.1]");
    let model = Scenario::from_toml(&text).unwrap().model;
    assert!((0.3f32 as f64) > 0.3 && (0.1f32 as f64) > 0.1);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(35);
    let features = FeatureMap::for_model(&model);
    let layers = vec![
        common::random_layer(&mut rng, features.dim(), 8, 1.0),
        common::random_layer(&mut rng, 8, 1, 1.0),
    ];
    let mut mlp = common::network(&model, features, layers, Activation::Tanh);
    mlp.out_std = vec![100.0];
    let (lo, hi) = (
        mlp.u_lower.clone().unwrap()[0],
        mlp.u_upper.clone().unwrap()[0],
    );
    assert_eq!((lo, hi), ((-0.3f32).next_up(), 0.1f32.next_down()));
    let (mut at_lo, mut at_hi) = (0, 0);
    for _ in 0..10_000 {
        let x = [rng.random_range(-12.0..12.0), rng.random_range(-12.0..12.0)];
        let mut u = [0.0];
        mlp.forward(&x, &mut u);
        assert!((-0.3..=0.1).contains(&u[0]), "{} at {x:?}", u[0]);
        at_lo += usize::from(u[0] == lo as f64);
        at_hi += usize::from(u[0] == hi as f64);
    }
    assert!(at_lo > 100 && at_hi > 100, "{at_lo} {at_hi}");
}
