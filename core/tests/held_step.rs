//! The held control's sampled-data margin: along every step of a held control from a
//! state of a box, the state stays in the a-priori enclosure and the robust row stays
//! above its certified lower bound less the margin; the margin shrinks with the hold;
//! and a network certified for its hold keeps simulated trajectories in `C(w)`, where
//! one certified for the continuous rows alone does not keep its rows.

use cbfd_core::barrier::{RowEnclosure, RowsTape};
use cbfd_core::certify::{certify, CertifyReport, CertifySettings, Verdict};
use cbfd_core::held_step::HeldStep;
use cbfd_core::interval::Interval;
use cbfd_core::nn::{Activation, FeatureMap, Layer, Mlp};
use cbfd_core::prelude::*;
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};

mod common;
use common::{model, random_layer};

fn network(model: &Model, layers: Vec<Layer>, act: Activation) -> Mlp {
    common::network(model, FeatureMap::for_model(model), layers, act)
}

/// One RK4 step of `f + g u + M w(t)` without the plant's normalization (a wrapped
/// heading would leave the enclosure, which follows the unwrapped flow).
fn rk4(sys: &System, x: &mut [f64], u: &[f64], w: impl Fn(f64) -> Vec<f64>, t: f64, h: f64) {
    let n = sys.n();
    let field = |x: &[f64], t: f64| {
        let mut dx = vec![0.0; n];
        sys.vector_field(x, u, &w(t), &mut dx);
        dx
    };
    let shift = |k: &[f64], c: f64| -> Vec<f64> { (0..n).map(|i| x[i] + c * k[i]).collect() };
    let k1 = field(x, t);
    let k2 = field(&shift(&k1, 0.5 * h), t + 0.5 * h);
    let k3 = field(&shift(&k2, 0.5 * h), t + 0.5 * h);
    let k4 = field(&shift(&k3, h), t + h);
    for i in 0..n {
        x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
}

// 10^5 states in 1000 random boxes, on every kind of system (the built-in water vehicle
// with and without a rate bound on `w`, expression systems with one, two and four
// inputs): with the network's control held and `w` constant or moving at its rate
// bound, every state along the step (20 RK4 substeps) lies in the enclosure, each
// barrier's robust row there is at least the box's certified bound less its margin,
// and it has fallen from its value at the sample by at most the sample's own margin.
#[test]
fn the_held_step_margin_bounds_the_row_along_every_step() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(21);
    let mut points = 0;
    let mut closed = 0;
    for (name, act, rate) in [
        ("water_vehicle.toml", Activation::Relu, 0.0),
        ("water_vehicle.toml", Activation::Relu, 0.4),
        ("unicycle_accel.toml", Activation::Tanh, 0.0),
        ("acc.toml", Activation::Relu, 0.0),
        ("robot_team.toml", Activation::Tanh, 0.0),
    ] {
        let mut sc = model(name);
        sc.system.rate_bound[0] = rate;
        let (n, m, l) = (sc.system.n(), sc.system.m(), sc.system.l());
        let d = FeatureMap::for_model(&sc).dim();
        let scale = if name == "acc.toml" { 0.05 } else { 1.0 };
        let mut mlp = network(
            &sc,
            vec![
                random_layer(&mut rng, d, 32, scale),
                random_layer(&mut rng, 32, 32, 1.0),
                random_layer(&mut rng, 32, m, 1.0),
            ],
            act,
        );
        if name == "acc.toml" {
            mlp.out_std = vec![2000.0];
        }
        let fb = mlp.features.bounds().unwrap();
        let tape = RowsTape::new(&sc.system, &sc.barriers).unwrap();
        let held = HeldStep::new(&sc.system, &sc.barriers, sc.dt).unwrap();
        let w_box = sc.system.w_box.clone();
        for _ in 0..200 {
            let (lo, hi): (Vec<f64>, Vec<f64>) = (0..n)
                .map(|i| {
                    let (a, b) = (sc.initial.lower[i] - 1.0, sc.initial.upper[i] + 1.0);
                    let c = rng.random_range(a..b);
                    let r = rng.random_range(0.0..0.02) * (b - a).max(1.0);
                    (c - r, c + r)
                })
                .unzip();
            let x: Vec<Interval> = (0..n).map(|i| Interval::new(lo[i], hi[i])).collect();
            let mut u = [Interval::point(0.0); MAX_INPUTS];
            mlp.output_bounds(&fb, &x, &mut u[..m]);
            let mut enclosures: Vec<RowEnclosure> = Vec::new();
            tape.enclose(&sc.barriers, &x, |_, e| enclosures.push(e.clone()));
            let mut margins = vec![0.0; sc.barriers.len()];
            held.margins(&x, &u[..m], &mut margins);
            let Some(e) = held.enclosure(&x, &u[..m]) else {
                assert!(margins.iter().all(|g| g.is_infinite()));
                continue;
            };
            closed += 1;
            for _ in 0..100 {
                let mut s: Vec<f64> = (0..n).map(|i| rng.random_range(lo[i]..=hi[i])).collect();
                let mut u0 = [0.0; MAX_INPUTS];
                mlp.forward(&s, &mut u0[..m]);
                let w0: Vec<f64> = (0..l)
                    .map(|k| rng.random_range(w_box.lower[k]..=w_box.upper[k]))
                    .collect();
                let up = rng.random_range(0..2) == 0;
                let w = |t: f64| -> Vec<f64> {
                    (0..l)
                        .map(|k| {
                            let v = w0[k] + if up { rate * t } else { -rate * t };
                            v.clamp(w_box.lower[k], w_box.upper[k])
                        })
                        .collect()
                };
                // The margin of the sample alone (a point box, its own control): the
                // row may fall from its value at the sample by no more than that.
                let point: Vec<Interval> = s.iter().map(|v| Interval::point(*v)).collect();
                let held_u: Vec<Interval> = u0[..m].iter().map(|v| Interval::point(*v)).collect();
                let mut own = vec![0.0; sc.barriers.len()];
                held.margins(&point, &held_u, &mut own);
                let row_value = |s: &[f64]| -> Vec<f64> {
                    let rows = sc.rows(s, true);
                    rows.rows()
                        .iter()
                        .map(|c| (0..m).map(|j| c.a[j] * u0[j]).sum::<f64>() - c.b)
                        .collect()
                };
                let at_sample = row_value(&s);
                let steps = 20;
                let h = sc.dt / steps as f64;
                for k in 0..=steps {
                    if k > 0 {
                        rk4(&sc.system, &mut s, &u0[..m], w, (k - 1) as f64 * h, h);
                    }
                    for i in 0..n {
                        let tol = 1e-9 * (1.0 + s[i].abs());
                        assert!(
                            e[i].lo - tol <= s[i] && s[i] <= e[i].hi + tol,
                            "{name}: state {i} = {} left the enclosure {:?}",
                            s[i],
                            e[i]
                        );
                    }
                    for (b, value) in row_value(&s).iter().enumerate() {
                        let fall = at_sample[b] - value;
                        assert!(
                            fall <= own[b] + 1e-9 * (1.0 + value.abs()),
                            "{name}: row {b} fell by {fall} from its sample, past the \
                             sample's margin {} at step {k}",
                            own[b]
                        );
                    }
                    let rows = sc.rows(&s, true);
                    for (b, c) in rows.rows().iter().enumerate() {
                        let value: f64 = (0..m).map(|j| c.a[j] * u0[j]).sum::<f64>() - c.b;
                        let bound = enclosures[b].row_lower(&u[..m], &w_box) - margins[b];
                        assert!(
                            value >= bound - 1e-9 * (1.0 + value.abs()),
                            "{name}: row {b} = {value} below the held bound {bound} \
                             (margin {}) at step {k}",
                            margins[b]
                        );
                    }
                }
                points += 1;
            }
        }
    }
    assert_eq!(points, 100 * closed);
    assert!(
        closed >= 900,
        "the enclosure closed for {closed} of 1000 boxes"
    );
}

/// The margin is the row's possible change over one hold: it shrinks about linearly as
/// the hold goes to 0 (the enclosure shrinks to the box, the speed bound stays).
#[test]
fn the_held_step_margin_shrinks_with_the_hold() {
    let sc = model("water_vehicle_turn_limited.toml");
    let x = [
        Interval::new(8.4, 8.41),
        Interval::new(6.0, 6.01),
        Interval::new(-2.5, -2.49),
    ];
    let u = [Interval::new(-1.0, 1.0)];
    let margin = |hold: f64| {
        let held = HeldStep::new(&sc.system, &sc.barriers, hold).unwrap();
        let mut g = vec![0.0; sc.barriers.len()];
        held.margins(&x, &u, &mut g);
        g.iter().copied().fold(0.0, f64::max)
    };
    let ms: Vec<f64> = [1e-2, 1e-3, 1e-4, 1e-5]
        .iter()
        .map(|h| margin(*h))
        .collect();
    for w in ms.windows(2) {
        assert!(
            0.0 < w[1] && w[1] <= 0.11 * w[0],
            "margins {ms:?} do not shrink with the hold"
        );
    }
}

/// The planted network of the Example (`u = 5 - 40 relu(1.8 - x1)`), certified for a
/// hold of 0.1 s. From states drawn in its verified boxes inside `C(w)`, under a
/// constant `w` at a vertex of `W` or inside it, the held control keeps every row
/// met along the step, and the trajectory stays in `C(w)` (`h >= 0`, `psi_1 >= 0`)
/// for as long as its samples lie in verified boxes. Certified for the continuous
/// rows alone (no margin), some verified states break a row within the step: the
/// test would catch a certificate without the margin.
#[test]
fn a_network_certified_for_its_hold_keeps_its_rows_along_every_step() {
    let sc = model("double_integrator.toml");
    let mlp = network(
        &sc,
        vec![
            Layer::new(2, 1, vec![-1.0, 0.0], vec![1.8]),
            Layer::new(1, 1, vec![-40.0], vec![5.0]),
        ],
        Activation::Relu,
    );
    let hold = 0.1;
    let region = BoxSet::new(&[1.0, -4.0], &[4.0, 2.0]);
    // The rows on all of K (not only the layers): every verified box asks them.
    let settings = |hold: f64| CertifySettings {
        max_boxes: 20_000,
        hold: Some(hold),
        everywhere: true,
        ..Default::default()
    };
    let held = certify(&sc, &mlp, &region, &settings(hold)).unwrap();
    let continuous = certify(&sc, &mlp, &region, &settings(0.0)).unwrap();
    assert!(held.verified > 0.3, "{}", held.verified);
    let w_box = sc.system.w_box.clone();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(8);
    // (row broken within a step, left C(w), steps checked)
    let mut run = |report: &CertifyReport, trajectories: usize| {
        let verified: Vec<_> = report
            .leaves
            .iter()
            .filter(|l| l.verdict == Verdict::Verified)
            .collect();
        let in_verified = |s: &[f64]| {
            verified
                .iter()
                .any(|l| (0..2).all(|i| l.lower[i] <= s[i] && s[i] <= l.upper[i]))
        };
        let (mut broken, mut left, mut steps) = (0, 0, 0);
        for _ in 0..trajectories {
            let leaf = verified[rng.random_range(0..verified.len())];
            let mut s: Vec<f64> = (0..2)
                .map(|i| rng.random_range(leaf.lower[i]..=leaf.upper[i]))
                .collect();
            let w = match rng.random_range(0..3) {
                0 => w_box.lower[0],
                1 => w_box.upper[0],
                _ => rng.random_range(w_box.lower[0]..=w_box.upper[0]),
            };
            let in_c = |s: &[f64]| {
                let mut ok = true;
                sc.for_each_row(s, |_, row| {
                    let psi = row.psi_series(&[w]);
                    ok &= psi.iter().all(|p| *p >= -1e-9);
                });
                ok
            };
            if !in_c(&s) {
                continue;
            }
            for _ in 0..30 {
                if !in_verified(&s) {
                    break;
                }
                let mut u = [0.0];
                mlp.forward(&s, &mut u);
                let substeps = 50;
                let h = hold / substeps as f64;
                let mut row_broken = false;
                for k in 0..substeps {
                    rk4(&sc.system, &mut s, &u, |_| vec![w], k as f64 * h, h);
                    let c = sc.rows(&s, true).rows()[0];
                    row_broken |= c.a[0] * u[0] - c.b < -1e-9 * (1.0 + c.b.abs());
                    left += usize::from(!in_c(&s));
                }
                broken += usize::from(row_broken);
                steps += 1;
            }
        }
        (broken, left, steps)
    };
    let (broken, left, steps) = run(&held, 2000);
    assert!(steps > 5000, "{steps} steps checked");
    assert_eq!((broken, left), (0, 0), "over {steps} held steps");
    let (broken, _, steps) = run(&continuous, 2000);
    assert!(
        broken > 0,
        "no row broken within {steps} steps from the continuous-time certificate's boxes"
    );
}
