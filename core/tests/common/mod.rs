//! Helpers of the certificate's tests: the shipped scenarios, and networks built by hand.
#![allow(dead_code)]

use cbfd_core::nn::{Activation, FeatureMap, Layer, Mlp};
use cbfd_core::prelude::*;
use rand::rngs::Xoshiro256PlusPlus;
use rand::RngExt;

pub fn model(name: &str) -> Model {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../config")
            .join(name),
    )
    .unwrap();
    (*Scenario::from_toml(&text).expect("loads").model).clone()
}

/// The shipped scenario `name` with the one text `from` replaced by `to` (an
/// obstacle moved, say).
pub fn model_moved(name: &str, from: &str, to: &str) -> Model {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../config")
            .join(name),
    )
    .unwrap();
    assert_eq!(
        text.matches(from).count(),
        1,
        "`{from}` is not once in {name}"
    );
    (*Scenario::from_toml(&text.replace(from, to))
        .expect("loads")
        .model)
        .clone()
}

/// A network for `model` with the given layers (identity-normalized).
pub fn network(model: &Model, features: FeatureMap, layers: Vec<Layer>, act: Activation) -> Mlp {
    Mlp::for_model(model, features, act, layers)
}

pub fn random_layer(rng: &mut Xoshiro256PlusPlus, inp: usize, out: usize, scale: f32) -> Layer {
    let w = (0..inp * out)
        .map(|_| rng.random_range(-scale..scale))
        .collect();
    let b = (0..out).map(|_| rng.random_range(-scale..scale)).collect();
    Layer::new(inp, out, w, b)
}

/// A ReLU network for `model` on its own feature map, with random layers of the
/// given widths (inputs and outputs added) and scales.
pub fn random_relu_network(
    model: &Model,
    rng: &mut Xoshiro256PlusPlus,
    hidden: &[usize],
    scales: &[f32],
) -> Mlp {
    let features = FeatureMap::for_model(model);
    let mut widths = vec![features.dim()];
    widths.extend(hidden);
    widths.push(model.system.m());
    let layers = widths
        .windows(2)
        .zip(scales)
        .map(|(w, s)| random_layer(rng, w[0], w[1], *s))
        .collect();
    network(model, features, layers, Activation::Relu)
}
