//! The certificate: its bounds are sound at random points of random boxes, a planted
//! unsafe network is falsified where it is unsafe, and the double integrator's
//! Example with a constant network is certified with numbers checked by hand.

use cbfd_core::barrier::RowsTape;
use cbfd_core::certify::{certify, CertifySettings, Verdict};
use cbfd_core::interval::Interval;
use cbfd_core::nn::{Activation, FeatureMap, Layer, Mlp};
use cbfd_core::prelude::*;
use cbfd_core::qp::admits_control;
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};

mod common;
use common::{model, model_moved, network, random_layer, random_relu_network};

// 10^5 random states inside 1000 random boxes, on every kind of system (built-in
// with the paper's feature map, expression systems with one, two and four inputs) and
// both activations: each barrier's enclosed pieces, the network's bounds and the
// certified row bound hold the values the real-time code computes at the state.
#[test]
fn the_certified_bounds_hold_at_every_sampled_state() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
    let mut points = 0;
    for (name, act) in [
        ("water_vehicle.toml", Activation::Relu),
        ("unicycle_accel.toml", Activation::Tanh),
        ("acc.toml", Activation::Relu),
        ("robot_team.toml", Activation::Tanh),
    ] {
        let sc = model(name);
        let (n, m) = (sc.system.n(), sc.system.m());
        let features = FeatureMap::for_model(&sc);
        let d = features.dim();
        let scale = if name == "acc.toml" { 0.05 } else { 1.0 };
        let mut mlp = network(
            &sc,
            features,
            vec![
                random_layer(&mut rng, d, 64, scale),
                random_layer(&mut rng, 64, 64, 1.0),
                random_layer(&mut rng, 64, m, 1.0),
            ],
            act,
        );
        if name == "acc.toml" {
            // Newtons: outputs of the order of the input box.
            mlp.out_std = vec![2000.0];
        }
        let fb = mlp.features.bounds().unwrap();
        let tape = RowsTape::new(&sc.system, &sc.barriers).unwrap();
        let w_box = &sc.system.w_box;
        for _ in 0..250 {
            let (lo, hi): (Vec<f64>, Vec<f64>) = (0..n)
                .map(|i| {
                    let (a, b) = (sc.initial.lower[i] - 3.0, sc.initial.upper[i] + 3.0);
                    let c = rng.random_range(a..b);
                    // One box in five is a single state: there the bounds are as tight
                    // as they get, and the f32 kernel's rounding is what they must cover.
                    let r = if rng.random_range(0..5) == 0 {
                        0.0
                    } else {
                        rng.random_range(0.0..0.3) * (b - a).max(1.0) * 0.1
                    };
                    (c - r, c + r)
                })
                .unzip();
            let x: Vec<Interval> = (0..n).map(|i| Interval::new(lo[i], hi[i])).collect();
            let mut u = [Interval::point(0.0); MAX_INPUTS];
            mlp.output_bounds(&fb, &x, &mut u[..m]);
            let mut enclosures = Vec::new();
            tape.enclose(&sc.barriers, &x, |_, e| enclosures.push(e.clone()));
            for _ in 0..100 {
                let s: Vec<f64> = (0..n).map(|i| rng.random_range(lo[i]..=hi[i])).collect();
                let mut control = [0.0; MAX_INPUTS];
                mlp.forward(&s, &mut control[..m]);
                for j in 0..m {
                    assert!(
                        u[j].contains(control[j]),
                        "{name}: network output {j} = {} outside {:?} at {s:?}",
                        control[j],
                        u[j]
                    );
                }
                let rows = sc.rows(&s, true);
                sc.for_each_row(&s, |i, row| {
                    let e = &enclosures[i];
                    let tol = |v: f64| 1e-9 * (1.0 + v.abs());
                    // The closed form and the tape round differently: a hair of slack.
                    let holds = |iv: &Interval, v: f64| iv.lo - tol(v) <= v && v <= iv.hi + tol(v);
                    assert!(holds(&e.h, row.h), "{name} h");
                    assert!(
                        holds(&e.psi_x, row.psi_x),
                        "{name} Psi {:?} vs {}",
                        e.psi_x,
                        row.psi_x
                    );
                    for j in 0..m {
                        assert!(holds(&e.a[j], row.lg_lf_h[j]), "{name} a");
                    }
                    let c = rows.rows()[i];
                    let value: f64 = (0..m).map(|j| c.a[j] * control[j]).sum::<f64>() - c.b;
                    let bound = e.row_lower(&u[..m], w_box);
                    assert!(
                        value >= bound - tol(value),
                        "{name} barrier {i}: row {value} below the certified {bound} at {s:?}"
                    );
                });
                points += 1;
            }
        }
    }
    assert_eq!(points, 100_000);
}

/// The double integrator, `h = x1^2 - 1`, `k = (1, 1)`, `W = [-0.1, 0.1]` on `x1'`, and a
/// network that always answers `u = 1`, over the box `x1 in [2, 3]`, `x2 in [0, 1]`.
/// By hand, interval arithmetic on the row's pieces gives
/// `a = 2 x1 in [4, 6]`, `Psi = 2 x2^2 + 2 (2 x1 x2) + (x1^2 - 1) in [0 + 0 + 3, ..]`,
/// so `a u + Psi >= 7`; `P = (4 x2 + 4 x1) w + 2 w^2 >= [8, 16] [-0.1, 0.1] = -1.6`:
/// the certified bound is 5.4 (less the network's rounding bound), and the true minimum
/// (at `(2, 0)`, `w = -0.1`) is 4 + 3 - 0.8 + 0.02 = 6.22.
#[test]
fn a_constant_network_on_the_example_is_certified_by_hand() {
    let sc = model("double_integrator.toml");
    let mlp = network(
        &sc,
        FeatureMap::for_model(&sc),
        vec![
            Layer::new(2, 1, vec![0.0, 0.0], vec![0.0]),
            Layer::new(1, 1, vec![0.0], vec![1.0]),
        ],
        Activation::Relu,
    );
    let region = BoxSet::new(&[2.0, 0.0], &[3.0, 1.0]);
    // The continuous-time rows, which the hand computation bounds.
    let continuous = CertifySettings {
        hold: Some(0.0),
        everywhere: true,
        ..Default::default()
    };
    let r = certify(&sc, &mlp, &region, &continuous).unwrap();
    assert_eq!(r.boxes, 1, "one box suffices");
    assert_eq!(r.verified, 1.0);
    let bound = r.worst_certified_bound.unwrap();
    assert!(
        (5.4 - 1e-5..=5.4).contains(&bound),
        "certified {bound}, by hand 5.4"
    );
    assert!(bound <= 6.22);
    // Held for the scenario's `dt`, the bound drops by the sampled-data margin, which
    // is positive and still leaves the box verified.
    let everywhere = CertifySettings {
        everywhere: true,
        ..Default::default()
    };
    let held = certify(&sc, &mlp, &region, &everywhere).unwrap();
    assert_eq!((held.boxes, held.verified, held.hold), (1, 1.0, sc.dt));
    let margin = held.largest_margin.unwrap();
    assert!(margin > 0.0, "{held:?}");
    assert!((held.worst_certified_bound.unwrap() - (bound - margin)).abs() < 1e-9);
}

/// The double integrator's Example with a network that pushes the vehicle into the
/// obstacle for `x1 < 1.8` (`u = 5 - 40 relu(1.8 - x1)`) and away from it beyond, and
/// its certificate over `[1, 4] x [-2, 2]` with 4000 boxes.
fn planted() -> (Model, Mlp, cbfd_core::certify::CertifyReport) {
    let sc = model("double_integrator.toml");
    let mlp = network(
        &sc,
        FeatureMap::for_model(&sc),
        vec![
            Layer::new(2, 1, vec![-1.0, 0.0], vec![1.8]),
            Layer::new(1, 1, vec![-40.0], vec![5.0]),
        ],
        Activation::Relu,
    );
    let region = BoxSet::new(&[1.0, -2.0], &[4.0, 2.0]);
    let settings = CertifySettings {
        max_boxes: 4000,
        ..Default::default()
    };
    let report = certify(&sc, &mlp, &region, &settings).unwrap();
    (sc, mlp, report)
}

/// A network that pushes the Example's vehicle into the obstacle for `x1 < 1.8`
/// (`u = 5 - 40 relu(1.8 - x1)`) and away from it beyond: the certificate finds
/// witnesses only there, each a real violation, and no verified box is unsound.
#[test]
fn a_planted_unsafe_network_is_falsified_where_it_is_unsafe() {
    let (sc, mlp, r) = planted();
    assert!(r.falsified > 0.0 && !r.witnesses.is_empty(), "{r:?}");
    // With `U` unbounded a control meets the one row everywhere: every falsified box
    // is apart from states without one.
    assert_eq!(r.proven_infeasible, 0.0);
    assert_eq!(r.falsified_apart, r.falsified);
    for w in &r.witnesses {
        assert!(
            w.state[0] < 1.8,
            "a witness where the network is safe: {w:?}"
        );
        let mut u = [0.0];
        mlp.forward(&w.state, &mut u);
        let c = sc.rows(&w.state, true).rows()[0];
        assert!(c.a[0] * u[0] - c.b < 0.0, "{w:?}");
        // The witness's window of safe controls: the row holds at its finite end, and
        // the network's control lies outside it.
        let (lo, hi) = w.safe_controls.expect("one input, a control meets the row");
        assert!(u[0] < lo || u[0] > hi, "{w:?}");
        let end = if lo.is_finite() { lo } else { hi };
        assert!(c.a[0] * end - c.b >= -1e-9 * (1.0 + c.b.abs()), "{w:?}");
    }
    // Every verified box holds: no state drawn in one violates the row.
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
    let verified: Vec<_> = r
        .leaves
        .iter()
        .filter(|l| l.verdict == Verdict::Verified)
        .collect();
    assert!(!verified.is_empty());
    for l in verified {
        for _ in 0..20 {
            let s: Vec<f64> = (0..2)
                .map(|i| rng.random_range(l.lower[i]..=l.upper[i]))
                .collect();
            let mut u = [0.0];
            mlp.forward(&s, &mut u);
            let c = sc.rows(&s, true).rows()[0];
            assert!(
                c.a[0] * u[0] - c.b >= -1e-9,
                "verified box {l:?} violated at {s:?}"
            );
        }
    }
}

/// The Example with `U = [-0.125, 0.125]`: where the row asks for more than `U` gives, no
/// control meets it. A network at the top of `U` (the most any control can give, as
/// `Lg Lf h = 2 x1 > 0` here) violates the row only there: those boxes are proven
/// infeasible or undecided, none falsified, and every state drawn in a proven box has
/// no control. A network at the bottom of `U` is falsified where the top would have
/// met the row.
#[test]
fn where_no_control_meets_the_rows_the_box_is_infeasible_not_falsified() {
    let mut sc = model("double_integrator.toml");
    sc.system.u_box = Some(BoxSet::new(&[-0.125], &[0.125]));
    let constant = |u: f32| {
        network(
            &sc,
            FeatureMap::for_model(&sc),
            vec![
                Layer::new(2, 1, vec![0.0, 0.0], vec![0.0]),
                Layer::new(1, 1, vec![0.0], vec![u]),
            ],
            Activation::Relu,
        )
    };
    let region = BoxSet::new(&[1.0, -2.0], &[4.0, 2.0]);
    let settings = CertifySettings {
        max_boxes: 4000,
        ..Default::default()
    };
    let u_box = sc.system.u_box.clone();
    // Beyond the top of `U`: saturated to it, whatever the rounding.
    let best = certify(&sc, &constant(0.25), &region, &settings).unwrap();
    assert_eq!(best.falsified, 0.0, "{best:?}");
    assert!(
        best.proven_infeasible > 0.0 && best.verified > 0.0,
        "{best:?}"
    );
    for w in &best.infeasible_witnesses {
        let rows = sc.rows(&w.state, true);
        assert!(sc.union_set_margin(&w.state) >= 0.0, "{w:?}");
        assert!(!admits_control(&rows, u_box.as_ref(), 1), "{w:?}");
    }
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(4);
    for l in best
        .leaves
        .iter()
        .filter(|l| l.verdict == Verdict::ProvenInfeasible)
    {
        for _ in 0..20 {
            let s: Vec<f64> = (0..2)
                .map(|i| rng.random_range(l.lower[i]..=l.upper[i]))
                .collect();
            let rows = sc.rows(&s, true);
            assert!(!admits_control(&rows, u_box.as_ref(), 1), "{l:?} at {s:?}");
        }
    }
    // The top of `U` is the row's best control everywhere: what the budget leaves
    // unproven, next to the states without a control, is decided as best control,
    // and there the network's row is at least any control's.
    assert!(best.best_control > 0.0 && best.undecided == 0.0, "{best:?}");
    for l in best
        .leaves
        .iter()
        .filter(|l| l.verdict == Verdict::BestControl)
    {
        for _ in 0..20 {
            let s: Vec<f64> = (0..2)
                .map(|i| rng.random_range(l.lower[i]..=l.upper[i]))
                .collect();
            let c = sc.rows(&s, true).rows()[0];
            let mut u = [0.0];
            constant(0.25).forward(&s, &mut u);
            for v in [-0.125, 0.0, 0.125] {
                assert!(c.a[0] * u[0] >= c.a[0] * v - 1e-12, "{l:?} at {s:?}");
            }
        }
    }
    let worst = certify(&sc, &constant(-0.125), &region, &settings).unwrap();
    assert!(worst.falsified > 0.0, "{worst:?}");
    assert_eq!(worst.best_control, 0.0, "{worst:?}");
    // The falsified states (where `0.125` meets the row) border the infeasible ones:
    // the boxes along the border touch them, those further off do not.
    assert!(
        0.0 < worst.falsified_apart && worst.falsified_apart < worst.falsified,
        "{} of {}",
        worst.falsified_apart,
        worst.falsified
    );
    for w in &worst.witnesses {
        let c = sc.rows(&w.state, true).rows()[0];
        assert!(
            c.a[0] * -0.125 - c.b < 0.0 && c.a[0] * 0.125 - c.b >= 0.0,
            "{w:?}"
        );
    }
}

/// Where `f32` arithmetic cancels catastrophically (`y = 1000.1 x1 - 1000 x2` near
/// `x1 = x2`, each term rounded at 6e-5 and the difference near 0), the network's
/// bounds still hold the kernel's answer (a relative slack on the result alone would
/// not: the answer is near 0 and its error is not).
#[test]
fn the_network_bounds_cover_f32_cancellation() {
    let sc = model("double_integrator.toml");
    let mlp = network(
        &sc,
        FeatureMap::for_model(&sc),
        vec![
            Layer::new(2, 2, vec![1000.1, 0.0, 0.0, 1000.0], vec![0.0, 0.0]),
            Layer::new(2, 1, vec![1.0, -1.0], vec![0.0]),
        ],
        Activation::Relu,
    );
    let fb = mlp.features.bounds().unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(12);
    let mut off_exact = 0;
    for _ in 0..20_000 {
        let x1: f64 = rng.random_range(0.5..2.0);
        let x = [x1, x1 * 1.0001 + rng.random_range(-1e-6..1e-6)];
        let mut u = [0.0];
        mlp.forward(&x, &mut u);
        let mut b = [Interval::point(0.0)];
        mlp.output_bounds(&fb, &[Interval::point(x[0]), Interval::point(x[1])], &mut b);
        assert!(
            b[0].contains(u[0]),
            "kernel {} outside {:?} at {x:?}",
            u[0],
            b[0]
        );
        let exact = 1000.1f32 as f64 * (x[0] as f32 as f64) - 1000.0 * (x[1] as f32 as f64);
        off_exact += ((u[0] - exact).abs() > 1e-9) as usize;
    }
    // The kernel's rounding is real here: most answers differ from the exact value.
    assert!(off_exact > 10_000, "{off_exact}");
}

/// The certificate as a shield's lookup: a state it calls proven lies in a verified
/// box, the network meets the row there, and the certified shield passes the network's
/// control through without building a row; elsewhere it shields as `shielded` does.
#[test]
fn the_lookup_proves_only_states_of_verified_boxes() {
    use cbfd_core::certificate::Certificate;
    use cbfd_core::policy::Policy;
    use cbfd_core::policy::ShieldedPolicy;
    use std::sync::Arc;
    let (sc, mlp, report) = planted();
    let cert = Arc::new(Certificate::new(&report, &sc, &mlp, 20));
    assert!(cert.proven_share() > 0.1, "{}", cert.proven_share());
    let model = Arc::new(sc.clone());
    let mlp = Arc::new(mlp);
    let mut plain = ShieldedPolicy::new(mlp.clone(), model.clone());
    let mut certified = ShieldedPolicy::new(mlp.clone(), model)
        .with_certificate(cert.clone())
        .unwrap();
    let step = cbfd_core::held_step::HeldStep::new(&sc.system, &sc.barriers, cert.hold()).unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(31);
    let (mut proven, mut solved) = (0, 0);
    for _ in 0..20_000 {
        let x = [rng.random_range(0.5..4.5), rng.random_range(-2.5..2.5)];
        let (mut a, mut b) = ([0.0], [0.0]);
        let (ca, cb) = (plain.control(&x, &mut a), certified.control(&x, &mut b));
        if !cert.verified(&x) {
            // Elsewhere the certified shield answers over the sampled-data rows: its
            // control, when solved, meets each row grown by the held-step margin at
            // that control (the margin of a box holding it is at least that).
            if cb.status == QpStatus::Solved {
                let mut rows = sc.rows(&x, true);
                let point: Vec<Interval> = x.iter().map(|v| Interval::point(*v)).collect();
                let mut g = [0.0];
                step.margins(&point, &[Interval::point(b[0])], &mut g);
                rows.rows[0].b += g[0];
                assert!(rows.violation(&b) <= 1e-7, "{x:?}: {b:?} {g:?}");
                solved += 1;
            }
            let _ = ca;
            continue;
        }
        proven += 1;
        let in_a = |v: Verdict| {
            report
                .leaves
                .iter()
                .any(|l| l.verdict == v && (0..2).all(|i| l.lower[i] <= x[i] && x[i] <= l.upper[i]))
        };
        let (verified, cleared) = (in_a(Verdict::Verified), in_a(Verdict::Cleared));
        assert!(
            verified || cleared,
            "{x:?} proven outside every verified or cleared box"
        );
        // The network's own control, unchecked.
        let mut nn = [0.0];
        mlp.forward(&x, &mut nn);
        assert!(!cb.intervened && b == nn, "{x:?}");
        if verified && !cleared {
            let c = sc.rows(&x, true).rows()[0];
            assert!(c.a[0] * b[0] - c.b >= -1e-9, "{x:?}");
        }
    }
    assert!(proven > 1000 && solved > 1000, "{proven} {solved}");
    // Outside the region, or NaN: never proven.
    assert!(!cert.verified(&[10.0, 0.0]) && !cert.verified(&[f64::NAN, 0.0]));
}

/// The lookup is a proof to the last float: over a region whose bounds and cells are
/// not dyadic (so box edges and cell edges differ by rounding), every state next to a
/// verified box's faces, inside by a float or outside by one, that the lookup proves
/// lies in a verified box.
#[test]
fn the_lookup_proves_nothing_across_a_box_edge() {
    use cbfd_core::certificate::Certificate;
    let (sc, mlp, _) = planted();
    let region = BoxSet::new(&[0.9, -2.1], &[4.1, 2.3]);
    let settings = CertifySettings {
        max_boxes: 4000,
        ..Default::default()
    };
    let report = certify(&sc, &mlp, &region, &settings).unwrap();
    let cert = Certificate::new(&report, &sc, &mlp, 20);
    let verified: Vec<_> = report
        .leaves
        .iter()
        .filter(|l| matches!(l.verdict, Verdict::Verified | Verdict::Cleared))
        .collect();
    let inside_some = |x: &[f64]| {
        verified
            .iter()
            .any(|l| (0..2).all(|i| l.lower[i] <= x[i] && x[i] <= l.upper[i]))
    };
    let (mut probes, mut proven) = (0, 0);
    for l in &verified {
        let mid: Vec<f64> = (0..2).map(|i| 0.5 * (l.lower[i] + l.upper[i])).collect();
        for i in 0..2 {
            let edges = [l.lower[i], l.upper[i]];
            for v in edges
                .into_iter()
                .flat_map(|e| [e.next_down(), e, e.next_up()])
            {
                let mut x = mid.clone();
                x[i] = v;
                probes += 1;
                if cert.verified(&x) {
                    proven += 1;
                    assert!(inside_some(&x), "{x:?} proven next to {l:?}");
                }
            }
        }
    }
    assert!(probes > 300 && proven > probes / 4, "{proven} of {probes}");
}

/// The turn-limited water vehicle (`config/water_vehicle_turn_limited.toml`) keeps the
/// paper's robust safe set: `alpha_2` and `U` do not enter `h` or `psi_1`.
#[test]
fn the_turn_limited_water_vehicle_has_the_papers_robust_safe_set() {
    let (paper, limited) = (
        model("water_vehicle.toml"),
        model("water_vehicle_turn_limited.toml"),
    );
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(4);
    for _ in 0..10_000 {
        let x: Vec<f64> = vec![
            rng.random_range(0.0..10.0),
            rng.random_range(0.0..12.0),
            rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
        ];
        assert_eq!(
            paper.safe_set_margin(&x).to_bits(),
            limited.safe_set_margin(&x).to_bits(),
            "{x:?}"
        );
    }
}

/// `config/water_vehicle_switching.toml` is the turn-limited water vehicle (the same
/// robust rows, bit for bit) with a switching input per obstacle: feature `4 + i` has
/// the sign of `Lg Lf h_i`, the row's coefficient of the turn, wherever it is not
/// within the switch's millimetre of zero.
#[test]
fn the_switching_inputs_are_the_signs_of_the_rows_turn_coefficients() {
    let load = |name: &str| {
        let text = std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../config")
                .join(name),
        )
        .unwrap();
        Scenario::from_toml(&text).expect("loads")
    };
    let (limited, switching) = (
        load("water_vehicle_turn_limited.toml"),
        load("water_vehicle_switching.toml"),
    );
    let features =
        FeatureMap::configured(&switching.model, switching.run.nn.features.as_deref()).unwrap();
    assert_eq!(features.dim(), 4 + switching.model.barriers.len());
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
    let mut out = vec![0.0f32; features.dim()];
    let mut decided = 0;
    for _ in 0..10_000 {
        let x = [
            rng.random_range(0.0..10.0),
            rng.random_range(0.0..12.0),
            rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
        ];
        let (rows, same) = (switching.model.rows(&x, true), limited.model.rows(&x, true));
        for (r, q) in rows.rows().iter().zip(same.rows()) {
            assert_eq!(
                (r.a[0].to_bits(), r.b.to_bits()),
                (q.a[0].to_bits(), q.b.to_bits())
            );
        }
        features.apply(&x, &mut out);
        let speed = 1.0;
        for (i, r) in rows.rows().iter().enumerate() {
            // `tanh(1000 z)` is within 1e-6 of its sign for |z| >= 7.3 mm.
            if r.a[0].abs() >= 2.0 * speed * 0.0073 {
                decided += 1;
                assert!(
                    (out[4 + i] as f64 - r.a[0].signum()).abs() < 1e-6,
                    "{x:?}: obstacle {i}, a = {}, feature {}",
                    r.a[0],
                    out[4 + i]
                );
            }
        }
    }
    assert!(decided > 45_000, "{decided}");
}

/// The obstruction of docs/certify.md: on the line `x1 = 8, x2 = 6` of `X0`, heading
/// almost at obstacle 3's centre, the states a little to the right of it need a hard
/// right turn and those a little to the left a hard left turn, with states between
/// where no control in `U` meets obstacle 3's row. A continuous controller cannot jump
/// between the two, so next to such a band it misses one side.
#[test]
fn next_to_heading_at_an_obstacle_the_safe_turn_changes_sign() {
    use cbfd_core::qp::safe_window;
    let sc = model("water_vehicle_turn_limited.toml");
    let window = |theta: f64| {
        let x = [8.0, 6.0, theta];
        assert!(sc.safe_set_margin(&x) > 0.0, "{x:?} outside the safe set");
        safe_window(&sc.rows(&x, true), sc.system.u_box.as_ref())
    };
    let (_, right_hi) = window(-2.29).expect("a control meets the rows");
    let (left_lo, _) = window(-2.21).expect("a control meets the rows");
    assert!(right_hi < -1.0 && left_lo > 1.5, "{right_hi} {left_lo}");
    assert!(window(-2.25).is_none());
}

/// The lookup as a file: it reads back equal, it is refused for another network or
/// another model (the shield would otherwise skip the check where nothing was
/// proven), and corrupt or truncated bytes are refused with the certificate named,
/// never a panic.
#[test]
fn a_certificate_file_reads_back_and_is_refused_for_other_weights() {
    use cbfd_core::certificate::Certificate;
    let (sc, mlp, report) = planted();
    let cert = Certificate::new(&report, &sc, &mlp, 20);
    let bytes = cert.to_safetensors().unwrap();
    let back = Certificate::from_safetensors(&bytes).unwrap();
    assert_eq!(back, cert);
    back.check_against(&sc, &mlp).unwrap();
    // One weight changed by one ulp is another network.
    let mut other = mlp.clone();
    other.layers[0].w[0] = f32::from_bits(other.layers[0].w[0].to_bits() + 1);
    let err = back.check_against(&sc, &other).unwrap_err().to_string();
    assert!(
        err.contains("certificate") && err.contains("another network"),
        "{err}"
    );
    // The same network against the same file with its obstacle moved: another
    // model's rows, so another hash.
    let moved = model_moved(
        "double_integrator.toml",
        "center = [0.0]",
        "center = [0.25]",
    );
    assert_ne!(moved.hash, sc.hash);
    let err = back.check_against(&moved, &mlp).unwrap_err().to_string();
    assert!(err.contains("another scenario"), "{err}");
    for cut in [0, 8, bytes.len() / 2, bytes.len() - 1] {
        let err = Certificate::from_safetensors(&bytes[..cut])
            .unwrap_err()
            .to_string();
        assert!(err.contains("certificate"), "{err}");
    }
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(12);
    for _ in 0..2000 {
        let mut flipped = bytes.clone();
        let i = rng.random_range(0..flipped.len());
        flipped[i] ^= 1 << rng.random_range(0..8);
        // Either refused, or a well-formed grid (a flip in the bits or a hash).
        if let Ok(c) = Certificate::from_safetensors(&flipped) {
            c.verified(&[1.0, 0.0]);
        }
    }
}

/// `falsified_apart` and `delta` by hand, over two parts of `[0, 6]` cut at 3: of the
/// falsified boxes `[0, 1]` touches the proven-infeasible `[1, 2]`; `[3, 4]` has a
/// state without a control drawn in it, which proves nothing, so it is apart, as is
/// `[5, 6]` (together a third of the volume); the farthest, `[5, 6]`, lies 3 from
/// `[1, 2]`, half the region's side. Touching is across parts too: `[2, 3]`,
/// falsified in the second variant, touches `[1, 2]`.
#[test]
fn falsified_apart_counts_the_boxes_that_touch_no_proven_infeasible_box() {
    use cbfd_core::certify::{CertifyPart, CertifyReport, Leaf};
    let leaf = |lo: f64, verdict: Verdict, no_control_seen: bool| Leaf {
        lower: vec![lo],
        upper: vec![lo + 1.0],
        verdict,
        bound: -1.0,
        margin: 0.0,
        safe_share: 1.0,
        no_control_seen,
        layer_shares: vec![1.0],
        losses: vec![Some(0.25 * lo)],
        rows_verified: vec![verdict == Verdict::Verified],
    };
    let part = |leaves: Vec<Leaf>| CertifyPart {
        region_lower: vec![0.0],
        region_upper: vec![6.0],
        hold: 0.01,
        boxes: leaves.len(),
        dropped_outside_union_set: 0,
        seconds: 0.0,
        leaves,
        outside: Vec::new(),
        root_lower: vec![0.0],
        root_upper: vec![6.0],
        witnesses: Vec::new(),
        infeasible_witnesses: Vec::new(),
        lipschitz: None,
        barriers: vec!["disc".to_string()],
        rate_bounded: false,
    };
    use Verdict::*;
    let report = |middle: Verdict| {
        CertifyReport::from_parts(
            &[
                (
                    1,
                    part(vec![
                        leaf(3.0, Falsified, true),
                        leaf(4.0, Verified, false),
                        leaf(5.0, Falsified, false),
                    ]),
                ),
                (
                    0,
                    part(vec![
                        leaf(0.0, Falsified, false),
                        leaf(1.0, ProvenInfeasible, true),
                        leaf(2.0, middle, false),
                    ]),
                ),
            ],
            10,
            1.0,
        )
    };
    let near = |a: f64, b: f64| (a - b).abs() < 1e-12;
    let r = report(Verified);
    // One barrier, in every leaf's layer: its shares are the report's, and its
    // epsilon the largest loss among the leaves (that of [5, 6]).
    let b = &r.barriers[0];
    assert_eq!(b.barrier, "disc");
    assert!(near(b.volume, 1.0) && near(b.verified, r.verified) && near(b.falsified, r.falsified));
    assert!(near(b.proven_infeasible, r.proven_infeasible) && b.epsilon == Some(1.25));
    assert!(
        near(r.falsified, 0.5) && near(r.falsified_apart, 2.0 / 6.0),
        "{r:?}"
    );
    assert!(near(r.proven_infeasible, 1.0 / 6.0) && near(r.falsified_gap.unwrap(), 0.5));
    assert_eq!(r.hold, 0.01);
    let r = report(Falsified);
    assert!(
        near(r.falsified, 4.0 / 6.0) && near(r.falsified_apart, 2.0 / 6.0),
        "{r:?}"
    );
}

/// The report's `falsified_apart` and `delta` (found through an index of the
/// proven-infeasible boxes) against every pair compared, on 20 random tilings of a 3-D
/// region into about 3000 boxes each.
#[test]
fn falsified_apart_and_delta_agree_with_every_pair_compared() {
    use cbfd_core::certify::{CertifyPart, CertifyReport, Leaf};
    // Sides of powers of two: every coordinate and centre is exact.
    let (lower, upper) = (vec![0.0, 0.0, -4.0], vec![8.0, 16.0, 4.0]);
    let width: Vec<f64> = (0..3).map(|i| upper[i] - lower[i]).collect();
    let mut with_boxes_apart = 0;
    for seed in 0..20 {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut open = vec![(lower.clone(), upper.clone(), 0)];
        let mut leaves = Vec::new();
        while let Some((lo, hi, depth)) = open.pop() {
            if open.len() + leaves.len() > 3000 || (depth > 4 && rng.random_range(0.0..1.0) < 0.3) {
                let verdict = match rng.random_range(0..10) {
                    0 => Verdict::Falsified,
                    1 | 2 => Verdict::ProvenInfeasible,
                    _ => Verdict::Verified,
                };
                leaves.push(Leaf {
                    lower: lo,
                    upper: hi,
                    verdict,
                    bound: -1.0,
                    margin: 0.0,
                    safe_share: 1.0,
                    no_control_seen: false,
                    layer_shares: vec![1.0],
                    losses: vec![Some(0.0)],
                    rows_verified: vec![verdict == Verdict::Verified],
                });
                continue;
            }
            let i = rng.random_range(0..3);
            let mid = 0.5 * (lo[i] + hi[i]);
            let (mut left_hi, mut right_lo) = (hi.clone(), lo.clone());
            left_hi[i] = mid;
            right_lo[i] = mid;
            open.push((lo.clone(), left_hi, depth + 1));
            open.push((right_lo, hi, depth + 1));
        }
        let part = CertifyPart {
            region_lower: lower.clone(),
            region_upper: upper.clone(),
            hold: 0.01,
            boxes: leaves.len(),
            dropped_outside_union_set: 0,
            seconds: 0.0,
            leaves: leaves.clone(),
            outside: Vec::new(),
            root_lower: lower.clone(),
            root_upper: upper.clone(),
            witnesses: Vec::new(),
            infeasible_witnesses: Vec::new(),
            lipschitz: None,
            barriers: vec!["disc".to_string()],
            rate_bounded: false,
        };
        let r = CertifyReport::from_parts(&[(0, part)], 10, 1.0);
        let volume = |l: &Leaf| {
            (0..3)
                .map(|i| (l.upper[i] - l.lower[i]) / width[i])
                .product::<f64>()
        };
        // The distance of the centres less the half widths, the widest over the sides.
        let gap = |a: &Leaf, b: &Leaf| {
            let side = |i: usize| {
                let centre = |l: &Leaf| 0.5 * (l.lower[i] + l.upper[i]);
                let half = |l: &Leaf| 0.5 * (l.upper[i] - l.lower[i]);
                ((centre(a) - centre(b)).abs() - half(a) - half(b)).max(0.0) / width[i]
            };
            side(0).max(side(1)).max(side(2))
        };
        let of = |v: Verdict| leaves.iter().filter(move |l| l.verdict == v);
        let apart: f64 = of(Verdict::Falsified)
            .filter(|l| of(Verdict::ProvenInfeasible).all(|b| gap(l, b) > 0.0))
            .map(volume)
            .sum();
        let delta = of(Verdict::Falsified)
            .map(|l| {
                of(Verdict::ProvenInfeasible)
                    .map(|b| gap(l, b))
                    .fold(1.0, f64::min)
            })
            .reduce(f64::max);
        let total: f64 = leaves.iter().map(volume).sum();
        assert!(
            (r.falsified_apart - apart / total).abs() < 1e-12,
            "seed {seed}: {} vs {}",
            r.falsified_apart,
            apart / total
        );
        assert!(
            matches!((r.falsified_gap, delta), (Some(a), Some(b)) if (a - b).abs() < 1e-12)
                || r.falsified_gap == delta,
            "seed {seed}: {:?} vs {delta:?}",
            r.falsified_gap
        );
        with_boxes_apart += (delta.is_some_and(|d| d > 0.0) && apart > 0.0) as usize;
    }
    assert!(
        with_boxes_apart >= 10,
        "{with_boxes_apart} of 20 tilings with boxes apart"
    );
}

/// Under a constant `w*` a trajectory from the robust safe set stays in
/// `C_1 n C_2(w*)`, which reaches past the robust safe set: the certificate asks the
/// rows on the union `K = {h >= 0, max_W psi_1 >= 0}`. Every state of `K` drawn in the
/// region lies in a leaf (no box holding one is dropped), and some of them lie outside
/// the robust safe set, where a certificate of that set alone would prove nothing.
#[test]
fn the_leaves_cover_the_union_set() {
    let sc = model("water_vehicle_turn_limited.toml");
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(12);
    let mlp = random_relu_network(&sc, &mut rng, &[16], &[1.0, 1.0]);
    let region = cbfd_core::certify::default_region(&sc);
    let settings = CertifySettings {
        max_boxes: 4000,
        ..Default::default()
    };
    let r = certify(&sc, &mlp, &region, &settings).unwrap();
    assert!(
        r.dropped_outside_union_set > 0,
        "{}",
        r.dropped_outside_union_set
    );
    let (mut in_k, mut beyond_s) = (0, 0);
    for _ in 0..10_000 {
        let s: Vec<f64> = (0..3)
            .map(|i| rng.random_range(region.lower[i]..=region.upper[i]))
            .collect();
        if sc.union_set_margin(&s) < 0.0 {
            continue;
        }
        in_k += 1;
        beyond_s += usize::from(sc.safe_set_margin(&s) < 0.0);
        assert!(
            r.leaves
                .iter()
                .any(|l| (0..3).all(|i| l.lower[i] <= s[i] && s[i] <= l.upper[i])),
            "{s:?} in K lies in a dropped box"
        );
    }
    assert!(
        in_k > 1000 && beyond_s > 10,
        "{in_k} in K, {beyond_s} outside S"
    );
}

/// A system written in the file whose barrier uses `ln` and whose drift uses `sqrt`,
/// certified (continuous-time rows) over a region that reaches past the edge of their
/// domains (`x1, x2 < 0`): where the rows are NaN no box is verified or proven
/// infeasible (the intervals there are the whole line), and every state drawn in a
/// verified box has finite rows that the network meets.
#[test]
fn where_ln_or_sqrt_is_nan_nothing_is_proven() {
    let text = r#"
name = "edges"
dt = 0.01
horizon_s = 1.0

[system]
kind = "expr"
states = ["x1", "x2"]
inputs = ["u"]
f = ["sqrt(x2) - 1", "0"]
g = [["1"], ["0"]]

[disturbance]
matrix = [[1.0], [0.0]]
lower = [-0.1]
upper = [0.1]

[reference]
kind = "expr"
u = ["0"]

[initial]
lower = [1.0, 1.0]
upper = [2.0, 2.0]

[[barrier]]
name = "edge"
kind = "expr"
h = "ln(x1) + x2 - 0.5"
relative_degree = 1
class_k = [1.0]
"#;
    let sc = (*Scenario::from_toml(text).expect("loads").model).clone();
    let mlp = network(
        &sc,
        FeatureMap::for_model(&sc),
        vec![
            Layer::new(2, 1, vec![0.0, 0.0], vec![0.0]),
            Layer::new(1, 1, vec![0.0], vec![2.0]),
        ],
        Activation::Relu,
    );
    let region = BoxSet::new(&[-0.5, -0.5], &[3.0, 3.0]);
    let settings = CertifySettings {
        max_boxes: 4000,
        hold: Some(0.0),
        everywhere: true,
        ..Default::default()
    };
    let r = certify(&sc, &mlp, &region, &settings).unwrap();
    assert!(r.verified > 0.5, "{}", r.verified);
    for l in &r.leaves {
        if matches!(
            l.verdict,
            Verdict::Verified | Verdict::ProvenInfeasible | Verdict::Cleared
        ) {
            assert!(
                l.lower[0] >= 0.0 && l.lower[1] >= 0.0,
                "{:?} proven where the rows are NaN: {l:?}",
                l.verdict
            );
        }
    }
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(13);
    for l in r.leaves.iter().filter(|l| l.verdict == Verdict::Verified) {
        for _ in 0..10 {
            let s: Vec<f64> = (0..2)
                .map(|i| rng.random_range(l.lower[i]..=l.upper[i]))
                .collect();
            let c = sc.rows(&s, true).rows()[0];
            let value = c.a[0] * 2.0 - c.b;
            assert!(value.is_finite() && value >= 0.0, "{l:?} at {s:?}: {value}");
        }
    }
}

/// The output's de-normalization `fl(fl(o s) + m)` under cancellation: a network whose
/// output `o` is its bias (no rounding before), `s = 1.5e6` and `m` close to `-o s`, so
/// that `|o s + m|` is far below `|o s|`. The rounding of `o s` is then many times
/// `3u |o s + m|`, and the bounds must still hold the kernel's answer.
#[test]
fn the_output_bounds_cover_the_denormalization_under_cancellation() {
    let sc = model("double_integrator.toml");
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(14);
    let fb = FeatureMap::for_model(&sc).bounds().unwrap();
    let x = [Interval::point(2.0), Interval::point(0.5)];
    let mut beyond_old = 0;
    for _ in 0..2000 {
        let o: f32 = rng.random_range(0.5..2.0);
        let s = 1.5e6f32;
        let mean = -(o as f64 * s as f64) as f32 + rng.random_range(-1.0f32..1.0);
        let mut mlp = network(
            &sc,
            FeatureMap::for_model(&sc),
            vec![Layer::new(2, 1, vec![0.0, 0.0], vec![o])],
            Activation::Relu,
        );
        mlp.out_std = vec![s];
        mlp.out_mean = vec![mean];
        let mut u = [0.0];
        mlp.forward(&[2.0, 0.5], &mut u);
        let mut b = [Interval::point(0.0)];
        mlp.output_bounds(&fb, &x, &mut b);
        assert!(
            b[0].contains(u[0]),
            "o {o}, m {mean}: {} outside {:?}",
            u[0],
            b[0]
        );
        let exact = o as f64 * s as f64 + mean as f64;
        let old = 3.0 / 16_777_216.0 * exact.abs() + f32::from_bits(1) as f64;
        beyond_old += usize::from((u[0] - exact).abs() > old);
    }
    // A case that the allowance `3u |o s + m|` misses.
    assert!(beyond_old > 100, "{beyond_old}");
}

/// The audit's NaN case, end to end: a tanh network whose first feature is
/// `sqrt(x1 - 8.5)`, over `x1` in `[8, 9]`. The kernel returns NaN left of 8.5
/// (`tanhf(NaN)`, then `f32::clamp(NaN)`), so its output bound there is NaN (not a
/// finite interval inside `U`), and no box that reaches left of 8.5 is verified,
/// cleared, dropped or proven infeasible; boxes right of it can be.
#[test]
fn a_network_that_may_be_nan_proves_nothing() {
    let sc = model("water_vehicle_turn_limited.toml");
    let features = FeatureMap::configured(
        &sc,
        Some(&[
            "sqrt(x1 - 8.5)".to_string(),
            "x2".to_string(),
            "sin(x3)".to_string(),
            "cos(x3)".to_string(),
        ]),
    )
    .unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(30);
    let mlp = network(
        &sc,
        features,
        vec![
            random_layer(&mut rng, 4, 16, 0.5),
            random_layer(&mut rng, 16, 1, 0.5),
        ],
        Activation::Tanh,
    );
    let mut u = [0.0];
    mlp.forward(&[8.2, 5.5, 0.3], &mut u);
    assert!(u[0].is_nan(), "the kernel at x1 = 8.2: {u:?}");
    let fb = mlp.features.bounds().unwrap();
    let x = [
        Interval::new(8.0, 9.0),
        Interval::new(5.0, 6.0),
        Interval::new(0.0, 1.0),
    ];
    let mut bound = [Interval::point(0.0)];
    mlp.output_bounds(&fb, &x, &mut bound);
    assert!(bound[0].is_nan(), "{bound:?}");
    // Next to obstacle 3 (centre (7, 4.75)), where its layer is.
    let region = BoxSet::new(&[8.0, 4.0, -3.2], &[9.0, 5.5, 3.2]);
    let settings = CertifySettings {
        max_boxes: 3000,
        ..Default::default()
    };
    let r = certify(&sc, &mlp, &region, &settings).unwrap();
    let mut proven_right = 0;
    for l in &r.leaves {
        let proven = matches!(
            l.verdict,
            Verdict::Verified | Verdict::Cleared | Verdict::ProvenInfeasible
        );
        if l.lower[0] < 8.5 {
            assert!(
                !proven,
                "{:?} where the network may be NaN: {l:?}",
                l.verdict
            );
        } else {
            proven_right += proven as usize;
        }
    }
    assert!(proven_right > 0, "{r:?}");
    // No box that reaches left of 8.5 was dropped either: the leaves cover it.
    for _ in 0..2000 {
        let s = [
            rng.random_range(8.0..8.5),
            rng.random_range(4.0..5.5),
            rng.random_range(-3.2..3.2),
        ];
        if sc.union_set_margin(&s) >= 0.0 {
            assert!(
                r.leaves
                    .iter()
                    .any(|l| (0..3).all(|i| l.lower[i] <= s[i] && s[i] <= l.upper[i])),
                "{s:?} dropped"
            );
        }
    }
}

/// The structural hypotheses are proven per box, not sampled: a barrier whose `h` has
/// a term `1e-12 x3` passes the loader's check at sampled states (its `Lg h` is
/// 1e-12), but its `Lg h` is not `{0}` over any box, so no box asking its row is
/// verified. Without the term the same network has verified boxes.
#[test]
fn a_row_whose_structure_is_not_proven_over_the_box_is_not_verified() {
    let text = |extra: &str| {
        format!(
            r#"
name = "structure"
dt = 0.01
horizon_s = 1.0

[system]
kind = "expr"
states = ["x1", "x2", "x3"]
inputs = ["u"]
f = ["cos(x3)", "sin(x3)", "0"]
g = [["0"], ["0"], ["1"]]

[disturbance]
matrix = [[1.0], [1.0], [0.0]]
lower = [-0.1]
upper = [0.1]

[input]
lower = [-5.0]
upper = [5.0]

[reference]
kind = "expr"
u = ["0"]

[initial]
lower = [8.0, 5.0, -3.14]
upper = [9.0, 6.0, 3.14]

[[barrier]]
name = "disc"
kind = "expr"
h = "(x1 - 7)^2 + (x2 - 4.75)^2 - 0.4{extra}"
relative_degree = 2
class_k = [2.0, 8.0]
"#
        )
    };
    let certify_with = |extra: &str| {
        let sc = (*Scenario::from_toml(&text(extra)).expect("loads").model).clone();
        // A network that turns away hard: the row holds on much of the layer.
        let mlp = network(
            &sc,
            FeatureMap::for_model(&sc),
            vec![
                Layer::new(3, 1, vec![0.0, 0.0, 0.0], vec![0.0]),
                Layer::new(1, 1, vec![0.0], vec![5.0]),
            ],
            Activation::Relu,
        );
        let region = BoxSet::new(&[6.0, 3.5, -3.2], &[8.0, 6.0, 3.2]);
        let settings = CertifySettings {
            max_boxes: 4000,
            ..Default::default()
        };
        certify(&sc, &mlp, &region, &settings).unwrap()
    };
    let exact = certify_with("");
    assert!(exact.verified > 0.0, "{exact:?}");
    let tilted = certify_with(" + 1e-12 * x3");
    assert_eq!(tilted.verified, 0.0);
    assert!(tilted.leaves.iter().all(|l| l.verdict != Verdict::Verified));
}

/// The hold is bound to the certificate: it reads back from the file, and a
/// certificate proven for a hold shorter than the plant's `dt` (the continuous-time
/// rows, `--hold 0`) is refused by the `certified` policy with both numbers named.
#[test]
fn a_certificate_for_a_shorter_hold_than_the_period_is_refused() {
    use cbfd_core::certificate::Certificate;
    use cbfd_core::policy::{build_policy, PolicyKind};
    let (sc, mlp, _) = planted();
    let region = BoxSet::new(&[1.0, -2.0], &[4.0, 2.0]);
    for (hold, accepted) in [(0.0, false), (0.005, false), (sc.dt, true), (0.02, true)] {
        let settings = CertifySettings {
            max_boxes: 500,
            hold: Some(hold),
            ..Default::default()
        };
        let report = certify(&sc, &mlp, &region, &settings).unwrap();
        let cert = Certificate::new(&report, &sc, &mlp, 16);
        let back = Certificate::from_safetensors(&cert.to_safetensors().unwrap()).unwrap();
        assert_eq!(back.hold(), hold);
        let built = build_policy(
            PolicyKind::Certified,
            std::sync::Arc::new(sc.clone()),
            Some(std::sync::Arc::new(mlp.clone())),
            Some(std::sync::Arc::new(back)),
            1.0,
            0.0,
        );
        match (built, accepted) {
            (Ok(_), true) => {}
            (Err(e), false) => {
                let e = e.to_string();
                assert!(
                    e.contains(&format!("{hold} s")) && e.contains(&format!("{} s", sc.dt)),
                    "{e}"
                );
            }
            (Ok(_), false) => panic!("a certificate for a hold of {hold} s was accepted"),
            (Err(e), true) => panic!("hold {hold}: {e}"),
        }
    }
}

/// The audit's counterexample: at `x0 = (7.4528, 5.2028, 2.5139)`, next to obstacle 3
/// with `h = 0.01` and `psi_1(x0, +0.1) = 0`, the exact expert meets every robust row
/// at every sample. With `w` held at `+0.1` the vehicle keeps `h >= 0`; with `w`
/// jumping to `-0.1` (outside every rate-bounded class) `psi_1` falls below zero at
/// once and `h` goes negative: a collision. With `w` turning from `+0.1` toward `-0.1`
/// at the file's rate bound, `h` stays `>= 0`, as the theorem says.
#[test]
fn a_jump_of_w_collides_where_a_rate_bounded_turn_does_not() {
    use cbfd_core::policy::{ExpertPolicy, Policy, PolicyKind};
    use cbfd_core::simulate::Stepper;
    let sc = std::sync::Arc::new(model("water_vehicle_turn_limited.toml"));
    let x0 = [7.4528, 5.2028, 2.5139];
    let row = sc.row(2, &x0);
    assert!((row.h - 0.01).abs() < 2e-4, "h = {}", row.h);
    let psi_1 = |w: f64| row.psi_series(&[w, 0.0, 0.0, 0.0])[1];
    assert!(
        psi_1(0.1).abs() < 2e-3 && psi_1(-0.1) < -0.3,
        "{} {}",
        psi_1(0.1),
        psi_1(-0.1)
    );
    let rate = sc.system.rate_bound[0];
    assert!(rate > 0.0, "the file declares the rate bound");
    let fly = |w_at: &dyn Fn(usize, f64) -> f64| {
        let mut expert = ExpertPolicy::new(sc.clone(), PolicyKind::Exact).unwrap();
        let disturbance = cbfd_core::disturbance::Disturbance::new(
            &cbfd_core::disturbance::DisturbanceSpec::None,
            &sc.system,
            0,
        )
        .unwrap();
        let mut stepper = Stepper::new(&sc, 300, disturbance, &x0);
        let mut w = 0.1;
        let mut least = f64::INFINITY;
        for k in 0..300 {
            w = w_at(k, w);
            let mut u = [0.0];
            expert.control(stepper.state(), &mut u);
            let mut ww = [0.0; MAX_DISTURBANCES];
            ww[0] = w;
            stepper.advance(&u, Some(&ww));
            least = least.min(sc.min_h(stepper.state()).0);
        }
        least
    };
    let held = fly(&|_, _| 0.1);
    let jump = fly(&|k, _| if k == 0 { 0.1 } else { -0.1 });
    let turn = fly(&|k, w: f64| {
        if k == 0 {
            0.1
        } else {
            (w - rate * sc.dt).max(-0.1)
        }
    });
    assert!(held >= 0.0, "held at +0.1: min h {held}");
    assert!(jump < 0.0, "a jump to -0.1: min h {jump}");
    assert!(turn >= 0.0, "a turn at the rate bound: min h {turn}");
}

/// The certified shield's theorem, flown: a network (small and random, so that the
/// shield both passes it through and falls back), its certificate over the
/// workspace, and 10 000 episodes of `certified` at the certificate's hold from states
/// of the robust safe set drawn in the layers (some barrier's `min_W psi_1 <= 1`),
/// 5 000 under the worst rate-bounded `w` and 5 000 under random rate-bounded `w`.
/// No episode collides unless the shield's sampled-data QP relaxed at some step
/// before (no control of `U` met the rows grown by the margin); those are counted.
/// The bare network, from the same states, collides: the states are not harmless.
#[test]
fn the_certified_shield_never_collides_from_the_robust_safe_set() {
    use cbfd_core::certificate::Certificate;
    use cbfd_core::policy::ShieldedPolicy;
    use cbfd_core::simulate::{run_episode, EpisodeEnd};
    use rayon::prelude::*;
    use std::sync::Arc;
    let sc = Arc::new(model("water_vehicle_turn_limited.toml"));
    assert!(sc.system.rate_bound[0] > 0.0);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(40);
    let features = FeatureMap::for_model(&sc);
    let mlp = Arc::new(network(
        &sc,
        features,
        vec![
            random_layer(&mut rng, 4, 16, 1.0),
            random_layer(&mut rng, 16, 1, 1.0),
        ],
        Activation::Relu,
    ));
    let region = BoxSet::new(
        &[0.0, 0.0, -std::f64::consts::PI],
        &[10.0, 12.0, std::f64::consts::PI],
    );
    let settings = CertifySettings {
        max_boxes: 20_000,
        parts: 2,
        ..Default::default()
    };
    let report = certify(&sc, &mlp, &region, &settings).unwrap();
    let cert = Arc::new(Certificate::new(&report, &sc, &mlp, 22));
    assert!(cert.proven_share() > 0.1, "{}", cert.proven_share());
    let w_box = sc.system.w_box.clone();
    let mut starts = Vec::new();
    while starts.len() < 10_000 {
        let x: Vec<f64> = (0..3)
            .map(|i| rng.random_range(region.lower[i]..region.upper[i]))
            .collect();
        let mut in_layer = false;
        sc.for_each_row(&x, |_, row| in_layer |= row.min_psi_1(&w_box) <= 1.0);
        if sc.safe_set_margin(&x) >= 0.0 && in_layer {
            starts.push(x);
        }
    }
    let tally: Vec<(bool, bool, bool, bool)> = starts
        .par_iter()
        .enumerate()
        .map(|(i, x0)| {
            let spec = if i % 2 == 0 {
                DisturbanceSpec::Worst
            } else {
                DisturbanceSpec::Random
            };
            let d = Disturbance::new(&spec, &sc.system, i as u64).unwrap();
            let mut shield = ShieldedPolicy::new(mlp.clone(), sc.clone())
                .with_certificate(cert.clone())
                .unwrap();
            let mut relaxed_before_end = false;
            let mut passed_through = false;
            let e = run_episode(&sc, 150, &mut shield, d.clone(), x0, |r| {
                relaxed_before_end |= r.control.status != QpStatus::Solved;
                passed_through |= !r.control.intervened;
            });
            let mut bare = cbfd_core::policy::NnPolicy { mlp: mlp.clone() };
            let alone = run_episode(&sc, 150, &mut bare, d, x0, |_| {});
            (
                e.end == EpisodeEnd::Collision,
                relaxed_before_end,
                passed_through,
                alone.end == EpisodeEnd::Collision,
            )
        })
        .collect();
    let bare_collisions = tally.iter().filter(|t| t.3).count();
    let collided = tally.iter().filter(|t| t.0).count();
    let unexplained = tally.iter().filter(|t| t.0 && !t.1).count();
    let relaxed = tally.iter().filter(|t| t.1).count();
    let network_steps = tally.iter().filter(|t| t.2).count();
    eprintln!(
        "10 000 episodes of `certified`: {collided} collided, {unexplained} of them without a \
         relaxed step; {relaxed} episodes had a relaxed step; the network flew in {network_steps}; \
         the bare network collided in {bare_collisions}"
    );
    assert_eq!(unexplained, 0, "{collided} collisions, {relaxed} relaxed");
    assert!(network_steps > 1000, "{network_steps}");
    assert!(bare_collisions > 1000, "{bare_collisions}");
}

/// Each generation of boxes is judged on every core: the certificate (every leaf,
/// witness and share) is the same on one thread, two and three, also when the budget
/// runs out inside a chunk of a generation (here generations of more than 4096 boxes,
/// cut by a budget that is not a power of two).
#[test]
fn the_certificate_is_the_same_on_one_thread_two_and_three() {
    let sc = model("water_vehicle.toml");
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
    let mlp = random_relu_network(&sc, &mut rng, &[16], &[0.5, 0.5]);
    let region = BoxSet::new(
        &[0.0, 0.0, -std::f64::consts::PI],
        &[10.0, 12.0, std::f64::consts::PI],
    );
    let settings = CertifySettings {
        max_boxes: 30_001,
        lipschitz: true,
        ..Default::default()
    };
    let on = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let mut r = pool.install(|| certify(&sc, &mlp, &region, &settings).unwrap());
        r.seconds = 0.0;
        r.boxes_per_second = 0.0;
        let leaves: Vec<String> = r.leaves.iter().map(|l| format!("{l:?}")).collect();
        (serde_json::to_string(&r).unwrap(), leaves)
    };
    let one = on(1);
    assert!(one.1.len() > 4096, "{} leaves", one.1.len());
    assert!(
        one.0.contains("\"witnesses\":[{"),
        "nothing falsified: {}",
        one.0
    );
    for threads in [2, 3] {
        let other = on(threads);
        assert!(one.0 == other.0, "the report on {threads} threads differs");
        assert!(one.1 == other.1, "the leaves on {threads} threads differ");
    }
}

/// With several inputs, the joint bound of `a(x) . u(x)` (one backward pass of the
/// relaxation for all outputs) holds at every sampled state, on unicycle_accel (2
/// inputs) and robot_team (4, saturated to `U`), and it is tighter than the sum of
/// per-output bounds on some boxes (else it would be work for nothing).
#[test]
fn the_joint_bound_of_several_inputs_holds_and_is_tighter() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(12);
    let (mut points, mut tighter, mut asked) = (0, 0, 0);
    for name in ["unicycle_accel.toml", "robot_team.toml"] {
        let sc = model(name);
        let (n, m) = (sc.system.n(), sc.system.m());
        let mlp = random_relu_network(&sc, &mut rng, &[32, 32], &[1.0, 1.0, 0.3]);
        let fb = mlp.features.bounds().unwrap();
        let tape = RowsTape::new(&sc.system, &sc.barriers).unwrap();
        let w_box = &sc.system.w_box;
        for _ in 0..300 {
            let (lo, hi): (Vec<f64>, Vec<f64>) = (0..n)
                .map(|i| {
                    let (a, b) = (sc.initial.lower[i] - 1.0, sc.initial.upper[i] + 1.0);
                    let c = rng.random_range(a..b);
                    let r = rng.random_range(0.0..0.05) * (b - a).max(1.0);
                    (c - r, c + r)
                })
                .unzip();
            let x: Vec<Interval> = (0..n).map(|i| Interval::new(lo[i], hi[i])).collect();
            let mut u = [Interval::point(0.0); MAX_INPUTS];
            let relaxation = mlp.output_relaxation(&fb, &x, &mut u[..m]).unwrap();
            let mut enclosures = Vec::new();
            tape.enclose(&sc.barriers, &x, |_, e| enclosures.push(e.clone()));
            let joint: Vec<f64> = enclosures
                .iter()
                .map(|e| {
                    let b = e.row_lower_given(
                        mlp.linear_form_lower(&relaxation, &e.a[..m], &u[..m]),
                        w_box,
                    );
                    asked += 1;
                    tighter += (b > e.row_lower(&u[..m], w_box)) as usize;
                    b
                })
                .collect();
            for _ in 0..50 {
                let s: Vec<f64> = (0..n).map(|i| rng.random_range(lo[i]..=hi[i])).collect();
                let mut control = [0.0; MAX_INPUTS];
                mlp.forward(&s, &mut control[..m]);
                let rows = sc.rows(&s, true);
                for (i, c) in rows.rows().iter().enumerate() {
                    let value: f64 = (0..m).map(|j| c.a[j] * control[j]).sum::<f64>() - c.b;
                    // The closed form and the tape round differently: a hair of slack.
                    assert!(
                        joint[i].is_nan() || value >= joint[i] - 1e-9 * (1.0 + value.abs()),
                        "{name} barrier {i}: row {value} below the joint bound {} at {s:?}",
                        joint[i]
                    );
                }
                points += 1;
            }
        }
    }
    assert_eq!(points, 30_000);
    assert!(tighter * 20 > asked, "tighter on {tighter} of {asked} rows");
}
