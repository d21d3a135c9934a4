//! The NN: it learns, its f32 inference equals the training graph, its file format
//! round-trips and refuses what it should, and the shield never lets a violation by.

use cbfd_core::dagger::{self, InProcessEnv, Observer};
use cbfd_core::nn::{build_policy, satisfies_rows, Mlp};
use cbfd_core::policy::Policy;
use cbfd_core::prelude::*;
use cbfd_core::train::{reference_forward, train, Dataset};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use std::path::Path;
use std::sync::Arc;

fn scenario(name: &str) -> Scenario {
    Scenario::from_file(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../config")
            .join(name),
    )
    .unwrap()
}

fn smooth_dataset(count: usize, seed: u64) -> Dataset {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut d = Dataset::new(2, 1);
    for _ in 0..count {
        let x = [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)];
        d.push(&x, &[x[0].sin() + 0.5 * x[1] * x[1]]);
    }
    d
}

fn quick_cfg(sc: &Scenario) -> cbfd_core::scenario::NnConfig {
    let mut cfg = sc.nn.clone();
    cfg.hidden = vec![32, 32];
    cfg.epochs = 150;
    cfg.patience = 30;
    cfg.learning_rate = 1e-2;
    cfg.batch_size = 128;
    cfg
}

#[test]
fn the_mlp_learns_a_smooth_function() {
    let sc = scenario("double_integrator.toml");
    let data = smooth_dataset(3000, 1);
    let (mlp, rep) = train(&sc, &data, &quick_cfg(&sc), None, 7, &mut |_, _, _| {}).unwrap();
    assert!(rep.val_loss < 0.02, "{rep:?}");
    let test = smooth_dataset(500, 2);
    let mut se = 0.0;
    for i in 0..test.len() {
        let mut u = [0.0];
        mlp.forward(test.state(i), &mut u);
        se += (u[0] - test.label(i)[0]).powi(2);
    }
    let rmse = (se / test.len() as f64).sqrt();
    assert!(rmse < 0.1, "rmse {rmse}");
}

#[test]
fn f32_inference_equals_the_training_forward_pass() {
    for (name, act) in [
        ("water_vehicle.toml", "relu"),
        ("water_vehicle.toml", "tanh"),
        ("double_integrator.toml", "relu"),
    ] {
        let mut sc = scenario(name);
        sc.nn.activation = act.into();
        sc.nn.epochs = 3;
        let n = sc.system.n();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let mut d = Dataset::new(n, 1);
        for _ in 0..500 {
            let x: Vec<f64> = (0..n).map(|_| rng.random_range(-3.0..9.0)).collect();
            d.push(&x, &[rng.random_range(-2.0..2.0)]);
        }
        let (mlp, _) = train(&sc, &d, &sc.nn, None, 1, &mut |_, _, _| {}).unwrap();
        for _ in 0..300 {
            let x: Vec<f64> = (0..n).map(|_| rng.random_range(-3.0..9.0)).collect();
            let mut u = [0.0];
            mlp.forward(&x, &mut u);
            let r = reference_forward(&mlp, &x).unwrap();
            assert!(
                (u[0] - r[0]).abs() <= 1e-5 * (1.0 + r[0].abs()),
                "{name}/{act}: {} vs {}",
                u[0],
                r[0]
            );
        }
    }
}

fn trained_small(sc: &Scenario) -> Mlp {
    let mut cfg = sc.nn.clone();
    cfg.epochs = 2;
    let n = sc.system.n();
    let mut d = Dataset::new(n, 1);
    for i in 0..64 {
        let x: Vec<f64> = (0..n).map(|k| (i * (k + 1)) as f64 * 0.1).collect();
        d.push(&x, &[i as f64 * 0.01]);
    }
    train(sc, &d, &cfg, None, 2, &mut |_, _, _| {}).unwrap().0
}

#[test]
fn weights_round_trip_and_bad_files_are_refused() {
    let sc = scenario("water_vehicle.toml");
    let mlp = trained_small(&sc);
    let bytes = mlp.to_safetensors().unwrap();
    let back = Mlp::from_safetensors(&bytes).unwrap();
    assert_eq!(back, mlp);
    back.check_against(&sc).unwrap();
    // truncated
    let e = Mlp::from_safetensors(&bytes[..bytes.len() / 2])
        .unwrap_err()
        .to_string();
    assert!(e.contains("weights"), "{e}");
    // garbage
    assert!(Mlp::from_safetensors(b"definitely not safetensors").is_err());
    // corrupt header
    let mut bad = bytes.clone();
    for b in bad.iter_mut().skip(8).take(40) {
        *b = b'#';
    }
    assert!(Mlp::from_safetensors(&bad).is_err());
    // another scenario (same architecture: the DI's identity features differ too)
    let di = scenario("double_integrator.toml");
    let e = back.check_against(&di).unwrap_err().to_string();
    assert!(e.contains("trained for scenario `water_vehicle`"), "{e}");
    // a scenario with the same system but other obstacles
    let mut moved = sc.clone();
    moved.hash ^= 1;
    assert!(back.check_against(&moved).is_err());
    // NaN in a weight
    let mut nan = mlp.clone();
    let l0 = nan.layers[0].clone();
    let mut w = l0.w.clone();
    w[0] = f32::NAN;
    nan.layers[0] = cbfd_core::nn::Layer::new(l0.inp, l0.out, w, l0.b);
    let e = Mlp::from_safetensors(&nan.to_safetensors().unwrap())
        .unwrap_err()
        .to_string();
    assert!(e.contains("non-finite"), "{e}");
    // another architecture than its tensors: the header claims other hidden widths
    let key = b"\"hidden\":\"";
    let at = bytes.windows(key.len()).position(|w| w == key).unwrap() + key.len();
    let mut other = bytes.clone();
    other[at] = if other[at] == b'9' {
        b'8'
    } else {
        other[at] + 1
    };
    let e = Mlp::from_safetensors(&other).unwrap_err().to_string();
    assert!(e.contains("shape"), "{e}");
    // every truncation is refused, and no flipped byte panics
    for len in (0..bytes.len()).step_by(53) {
        assert!(
            Mlp::from_safetensors(&bytes[..len]).is_err(),
            "accepted {len} bytes"
        );
    }
    for i in (0..bytes.len()).step_by(7) {
        let mut flipped = bytes.clone();
        flipped[i] ^= 0x5a;
        if let Ok(m) = Mlp::from_safetensors(&flipped) {
            // a flip in the weights is still a network: finite, of the same shape
            assert_eq!(m.layers.len(), mlp.layers.len());
        }
    }
    // the policy factory refuses a mismatched network
    assert!(build_policy("nn", Arc::new(di), Some(Arc::new(mlp)), 1.0).is_err());
}

#[test]
fn shielded_never_violates_a_robust_row() {
    let sc = Arc::new(scenario("water_vehicle.toml"));
    // An untrained network proposes arbitrary controls: the hardest case for a shield.
    let mlp = Arc::new(trained_small(&sc));
    let mut shielded = build_policy("shielded", sc.clone(), Some(mlp.clone()), 1.0).unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
    let (mut checked, mut interventions) = (0, 0);
    for _ in 0..5000 {
        let x = [
            rng.random_range(0.0..10.0),
            rng.random_range(0.0..12.0),
            rng.random_range(-3.2..3.2),
        ];
        if sc.min_h(&x).0 <= 0.0 {
            continue;
        }
        let mut u = [0.0];
        let c = shielded.control(&x, &mut u);
        interventions += c.intervened as usize;
        if c.status == QpStatus::Solved {
            assert!(
                satisfies_rows(&sc, &x, &u),
                "violated at {x:?}: u = {}",
                u[0]
            );
            checked += 1;
        }
    }
    assert!(checked > 4000, "{checked}");
    assert!(
        interventions > 100,
        "the shield should have had work: {interventions}"
    );
}

struct Quiet;
impl Observer for Quiet {
    fn on_network(&mut self, _: &dagger::DaggerState, _: &Mlp) -> cbfd_core::Result<()> {
        Ok(())
    }
}

#[test]
fn a_small_dagger_run_improves_on_behaviour_cloning() {
    let mut sc = scenario("water_vehicle.toml");
    sc.dagger.iterations = 3;
    sc.dagger.initial_states = 10;
    sc.dagger.validation_states = 12;
    sc.dagger.subsample = 3;
    sc.dagger.falsify_budget = 48;
    sc.dagger.counterexamples = 2;
    sc.nn.epochs = 40;
    let sc = Arc::new(sc);
    let mut env = InProcessEnv::new(sc.clone()).unwrap();
    let state = dagger::run(&sc, &mut env, None, &mut Quiet).unwrap();
    assert_eq!(state.reports.len(), 4);
    // The falsifier ran against every network but the last; its two worst cases
    // joined D (labelled) and X0^s.
    for r in &state.reports[..3] {
        assert!(
            r.counterexample_samples > 0 && r.falsified_min_h.is_some(),
            "{r:?}"
        );
    }
    assert!(state.reports[3].falsified_min_h.is_none());
    assert_eq!(state.x0s.len(), 10 + 3 * 2);
    // Aggregation: the dataset grows every iteration.
    for w in state.reports.windows(2) {
        assert!(w[1].dataset_size > w[0].dataset_size);
    }
    let bc = &state.reports[0].validation;
    let best = &state.reports[dagger::best(&state.reports).unwrap()].validation;
    assert!(!bc.better_than(best), "best {best:?} worse than BC {bc:?}");
    assert!(best.reach_rate() >= 0.5, "{best:?}");
}
