//! The rows' gradients and what is built on them: the mean-value form of each row piece
//! over a box holds every value of the piece in the box, and a barrier whose pieces are
//! computed from an `atan2` (which jumps where its derivative does not) has no
//! gradients, so neither the form nor a held step's margin is taken from them.

use cbfd_core::barrier::{RowEnclosure, RowsGraph, RowsTape};
use cbfd_core::held_step::HeldStep;
use cbfd_core::interval::Interval;
use cbfd_core::prelude::*;
use cbfd_core::row_gradients::{RowGradients, MAX_GRADIENTS};
use cbfd_core::symbolic::Scalar;
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};

mod common;
use common::{model, model_moved};

fn gradients(sc: &Model) -> RowGradients {
    let (n, m, l) = (sc.system.n(), sc.system.m(), sc.system.l());
    let mut rows = RowsGraph::new(&sc.system, &sc.barriers).unwrap();
    RowGradients::new(&mut rows, sc.barriers.len(), n, m, l).unwrap()
}

/// The pieces the form tightens, at a state or over a box, in one order.
fn pieces_at(r: &RobustRow) -> Vec<f64> {
    let (m, l) = (r.m, r.l);
    let mut v: Vec<f64> = r.lg_lf_h[..m].to_vec();
    v.push(r.psi_x);
    v.extend(&r.p_lin[..l]);
    (0..l).for_each(|k| v.extend(&r.p_quad[k][..l]));
    v.extend(&r.lm_h[..l]);
    v
}

fn pieces_over(e: &RowEnclosure) -> Vec<Interval> {
    let (m, l) = (e.m, e.l);
    let mut v: Vec<Interval> = e.a[..m].to_vec();
    v.push(e.psi_x);
    v.extend(&e.p_lin[..l]);
    (0..l).for_each(|k| v.extend(&e.p_quad[k][..l]));
    v.extend(&e.lm_h[..l]);
    v
}

// 300 random boxes per system (the built-in water vehicle, its turn-limited and
// expression forms, systems of one, two and four inputs), 50 states in each: every
// piece's value lies in its tightened enclosure, and the form narrows `Psi` over the
// boxes of the water vehicle (sides up to 0.7 m, where the natural extension's first
// order still competes with the form's second) by a twentieth of its width in total.
#[test]
fn the_centred_pieces_hold_every_value_in_their_box() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
    for name in [
        "water_vehicle.toml",
        "water_vehicle_turn_limited.toml",
        "water_vehicle_expr.toml",
        "unicycle_accel.toml",
        "acc.toml",
        "robot_team.toml",
        "double_integrator.toml",
    ] {
        let sc = model(name);
        let n = sc.system.n();
        let tape = RowsTape::new(&sc.system, &sc.barriers).unwrap();
        let grads = gradients(&sc);
        let (mut natural_width, mut centred_width) = (0.0, 0.0);
        for _ in 0..300 {
            let (lo, hi): (Vec<f64>, Vec<f64>) = (0..n)
                .map(|i| {
                    let (a, b) = (sc.initial.lower[i] - 1.0, sc.initial.upper[i] + 1.0);
                    let c = rng.random_range(a..b);
                    let r = rng.random_range(0.0..0.03) * (b - a).max(1.0);
                    (c - r, c + r)
                })
                .unzip();
            let x: Vec<Interval> = (0..n).map(|i| Interval::new(lo[i], hi[i])).collect();
            let mid: Vec<f64> = (0..n).map(|i| 0.5 * (lo[i] + hi[i])).collect();
            let at_mid: Vec<Interval> = mid.iter().map(|c| Interval::point(*c)).collect();
            let mut boxes: Vec<RowEnclosure> = Vec::new();
            tape.enclose(&sc.barriers, &x, |_, e| boxes.push(e.clone()));
            let mut centres: Vec<RowEnclosure> = Vec::new();
            tape.enclose(&sc.barriers, &at_mid, |_, e| centres.push(e.clone()));
            let offsets: Vec<Interval> = x.iter().zip(&at_mid).map(|(xi, c)| xi.sub(*c)).collect();
            let mut d = [Interval::point(0.0); MAX_GRADIENTS];
            let mut tightened = boxes.clone();
            for (b, e) in tightened.iter_mut().enumerate() {
                assert!(
                    grads.over(b, &x, &mut d),
                    "{name}: barrier {b} has no gradients"
                );
                e.tighten_centred(&centres[b], &offsets, &d);
                natural_width += boxes[b].psi_x.width();
                centred_width += e.psi_x.width();
            }
            for _ in 0..50 {
                let s: Vec<f64> = (0..n).map(|i| rng.random_range(lo[i]..=hi[i])).collect();
                tape.rows(&sc.barriers, &s, |b, row| {
                    for (p, (v, e)) in pieces_at(row)
                        .iter()
                        .zip(pieces_over(&tightened[b]))
                        .enumerate()
                    {
                        let tol = 1e-9 * (1.0 + v.abs());
                        assert!(
                            e.lo - tol <= *v && *v <= e.hi + tol,
                            "{name}: barrier {b}'s piece {p} = {v} at {s:?} is outside its \
                             centred enclosure {e:?} over {lo:?} .. {hi:?}"
                        );
                    }
                });
            }
        }
        assert!(centred_width <= natural_width, "{name}");
        if name.starts_with("water_vehicle") {
            assert!(
                centred_width <= 0.95 * natural_width,
                "{name}: the form narrows Psi from {natural_width} to {centred_width} only"
            );
        }
    }
}

// A barrier with `atan2(x2 - 2.5, x1 - 4)` in `h` jumps across the branch cut (the
// half-line `x1 < 4`, `x2 = 2.5`), while its symbolic gradients are finite there. Its
// pieces get no gradients, its held step's margin is infinite (so no box asking its
// row is verified with a hold), and the other barriers keep theirs.
#[test]
fn a_barrier_computed_from_atan2_has_no_gradients() {
    let sc = model_moved(
        "water_vehicle_expr.toml",
        "h = \"(x1 - 4.0)^2 + (x2 - 2.5)^2 - 0.7\"",
        "h = \"(x1 - 4.0)^2 + (x2 - 2.5)^2 - 0.7 + 0.01 * atan2(x2 - 2.5, x1 - 4.0)\"",
    );
    let grads = gradients(&sc);
    let x = [
        Interval::new(3.0, 3.01),
        Interval::new(2.49, 2.51),
        Interval::new(0.1, 0.11),
    ];
    let mut d = [Interval::point(0.0); MAX_GRADIENTS];
    assert!(!grads.over(0, &x, &mut d));
    assert!((1..sc.barriers.len()).all(|b| grads.over(b, &x, &mut d)));
    let held = HeldStep::new(&sc.system, &sc.barriers, sc.dt).unwrap();
    let mut margins = vec![0.0; sc.barriers.len()];
    held.margins(&x, &[Interval::point(0.5)], &mut margins);
    assert!(margins[0].is_infinite(), "{margins:?}");
    assert!(margins[1..].iter().all(|g| g.is_finite()), "{margins:?}");
}
