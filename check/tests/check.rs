//! The checker: its arithmetic against independent exact computations, its network
//! and row enclosures against the deployed code at sampled states, and whole
//! certificates proven again, then mutated and refused.

use cbfd_check::enclosure::Enclosure;
use cbfd_check::{check, network, rows::Rows, CheckError, CheckSettings};
use cbfd_core::certify::{certify, CertifyReport, CertifySettings};
use cbfd_core::leaves::{self, Claim, LeafRecord, LeavesHeader};
use cbfd_core::model::Model;
use cbfd_core::nn::{Activation, FeatureMap, Layer, Mlp};
use cbfd_core::system::BoxSet;
use cbfd_core::Scenario;
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};

fn scenario_text(name: &str) -> String {
    std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../config")
            .join(name),
    )
    .unwrap()
}

fn model_of(text: &str) -> Model {
    (*Scenario::from_toml(text).expect("loads").model).clone()
}

fn network(model: &Model, features: FeatureMap, layers: Vec<Layer>, act: Activation) -> Mlp {
    Mlp::for_model(model, features, act, layers)
}

// ---- the arithmetic ----

/// Dekker's product without a fused multiply-add (Veltkamp's split): `a b = p + e`
/// exactly, by another algorithm than the checker's.
fn dekker_product(a: f64, b: f64) -> (f64, f64) {
    let split = |v: f64| {
        let c = 134_217_729.0 * v; // 2^27 + 1
        let hi = c - (c - v);
        (hi, v - hi)
    };
    let p = a * b;
    let ((ah, al), (bh, bl)) = (split(a), split(b));
    let e = ((ah * bh - p) + ah * bl + al * bh) + al * bl;
    (p, e)
}

/// Whether `v + e` (exactly) lies in `[lo, hi]`, for `|e|` below half an ulp of `v`.
fn holds(lo: f64, hi: f64, v: f64, e: f64) -> bool {
    let above_lo = lo < v || (lo == v && e >= 0.0);
    let below_hi = v < hi || (v == hi && e <= 0.0);
    above_lo && below_hi
}

#[test]
fn sums_and_products_are_rounded_outward_by_at_most_one_ulp() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
    for _ in 0..200_000 {
        let scale = |rng: &mut Xoshiro256PlusPlus| 10f64.powi(rng.random_range(-30..30));
        let a = rng.random_range(-1.0..1.0) * scale(&mut rng);
        let b = rng.random_range(-1.0..1.0) * scale(&mut rng);
        let (pa, pb) = (Enclosure::point(a), Enclosure::point(b));
        let p = pa.times(pb);
        let (v, e) = dekker_product(a, b);
        assert!(holds(p.lo, p.hi, v, e), "{a} * {b}: {p:?}");
        assert!(p.hi <= p.lo.next_up(), "{a} * {b}: {p:?} wider than an ulp");
        // Fast two-sum, larger magnitude first (Dekker): another error-free sum.
        let (x, y) = if a.abs() >= b.abs() { (a, b) } else { (b, a) };
        let s = x + y;
        let err = y - (s - x);
        let q = pa.plus(pb);
        assert!(holds(q.lo, q.hi, s, err), "{a} + {b}: {q:?}");
        assert!(q.hi <= q.lo.next_up());
        // A quotient: q b + r = a exactly, so `a / b` lies above q when r has b's sign.
        let d = pa.divided_by(pb);
        let qt = a / b;
        let (qb, qe) = dekker_product(qt, b);
        // a - q b = (a - qb) - qe, computed exactly for a quotient's residual.
        let r = (a - qb) - qe;
        let e_q = r / b;
        assert!(holds(d.lo, d.hi, qt, e_q), "{a} / {b}: {d:?}");
    }
}

#[test]
fn products_of_f32_values_are_exact_points() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(8);
    for _ in 0..10_000 {
        let a = rng.random_range(-1e3f32..1e3) as f64;
        let b = rng.random_range(-1e3f32..1e3) as f64;
        let p = Enclosure::point(a).times(Enclosure::point(b));
        assert_eq!((p.lo, p.hi), (a * b, a * b));
    }
    let zero = Enclosure::point(0.0).times(Enclosure::new(-3.0, 7.0));
    assert!(zero.is_zero(), "0 times a finite range is exactly 0");
}

#[test]
fn the_audits_sin_crest_at_large_arguments_is_held() {
    // The adjacent floats of the audit hold a crest of sin: the bound must reach 1.
    let (a, b): (f64, f64) = (36_204_801_719.057_81, 36_204_801_719.057_816);
    assert_eq!(a.next_up(), b);
    let s = Enclosure::new(a, b).sin();
    assert_eq!(s.hi, 1.0, "{s:?}");
    // And at sampled ranges up to 1e6, every sampled value lies in the bound.
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
    for _ in 0..20_000 {
        let c = rng.random_range(-1e6..1e6);
        let w = 10f64.powi(rng.random_range(-12..1));
        let e = Enclosure::new(c, c + w);
        let (s, co) = (e.sin(), e.cos());
        for k in 0..=16 {
            let x = c + w * k as f64 / 16.0;
            let x = x.min(c + w);
            assert!(s.lo <= x.sin() && x.sin() <= s.hi, "sin {x} not in {s:?}");
            assert!(
                co.lo <= x.cos() && x.cos() <= co.hi,
                "cos {x} not in {co:?}"
            );
        }
    }
}

#[test]
fn may_be_nan_is_carried_through_every_operation() {
    let around_zero = Enclosure::new(-0.5, 0.5);
    assert!(around_zero.sqrt().nan, "sqrt of a negative");
    assert!(around_zero.ln().nan, "ln of a negative");
    assert!(Enclosure::new(-2.0, -1.0).pow(Enclosure::point(0.5)).nan);
    let unbounded = Enclosure::new(0.0, f64::INFINITY);
    assert!(
        unbounded.times(Enclosure::point(0.0)).nan,
        "0 times infinity"
    );
    assert!(unbounded.minus(unbounded).nan, "infinity minus infinity");
    assert!(Enclosure::new(f64::INFINITY, f64::INFINITY).sin().nan);
    let nan = Enclosure::new(f64::NAN, 0.0);
    for f in [
        Enclosure::tanh,
        Enclosure::exp,
        Enclosure::abs,
        Enclosure::sin,
        Enclosure::cos,
        Enclosure::atan,
        Enclosure::wrap,
    ] {
        assert!(f(nan).nan, "a NaN stays NaN");
    }
    assert!(nan.power(2).nan && nan.min(Enclosure::point(1.0)).nan);
    assert!(nan.atan2(Enclosure::point(1.0)).nan);
    assert!(Enclosure::point(1.0).divided_by(around_zero).nan);
}

#[test]
fn the_audits_nan_network_gets_a_nan_control() {
    // A tanh network on the feature sqrt(x1 - 8.5) over x1 in [8, 9]: the kernel
    // returns NaN below 8.5, so its control may be NaN.
    let text = scenario_text("water_vehicle.toml");
    let model = model_of(&text);
    let features = FeatureMap::configured(&model, Some(&["sqrt(x1 - 8.5)".to_string()])).unwrap();
    let mlp = network(
        &model,
        features,
        vec![
            Layer::new(1, 4, vec![0.1, -0.2, 0.3, 0.4], vec![0.0; 4]),
            Layer::new(4, 1, vec![0.5; 4], vec![0.0]),
        ],
        Activation::Tanh,
    );
    let x = [
        Enclosure::new(8.0, 9.0),
        Enclosure::new(5.0, 6.0),
        Enclosure::new(0.0, 1.0),
    ];
    assert!(network::control(&mlp, &x)[0].nan);
    let x_ok = [x[0].max(Enclosure::point(8.6)), x[1], x[2]];
    assert!(!network::control(&mlp, &x_ok)[0].nan, "defined above 8.5");
}

// ---- the enclosures against the deployed code ----

fn random_layer(rng: &mut Xoshiro256PlusPlus, inp: usize, out: usize, scale: f32) -> Layer {
    let w = (0..inp * out)
        .map(|_| rng.random_range(-scale..scale))
        .collect();
    let b = (0..out).map(|_| rng.random_range(-scale..scale)).collect();
    Layer::new(inp, out, w, b)
}

#[test]
fn the_network_enclosure_holds_both_kernels_at_sampled_states() {
    let text = scenario_text("water_vehicle.toml");
    let model = model_of(&text);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(11);
    let expr = FeatureMap::configured(
        &model,
        Some(&[
            "x1 / 10".into(),
            "sin(x3)^3".into(),
            "cos(x3) * x2".into(),
            "wrap(2 * x3)".into(),
        ]),
    )
    .unwrap();
    for (features, act) in [
        (FeatureMap::for_model(&model), Activation::Relu),
        (FeatureMap::for_model(&model), Activation::Tanh),
        (expr, Activation::Tanh),
    ] {
        let d = features.dim();
        let layers = vec![
            random_layer(&mut rng, d, 32, 1.0),
            random_layer(&mut rng, 32, 32, 0.5),
            random_layer(&mut rng, 32, 1, 2.0),
        ];
        let mut mlp = network(&model, features, layers, act);
        mlp.in_mean = (0..d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        mlp.in_std = (0..d).map(|_| rng.random_range(0.3f32..3.0)).collect();
        mlp.out_mean = vec![rng.random_range(-1.0f32..1.0)];
        mlp.out_std = vec![rng.random_range(1.0f32..5.0)];
        for _ in 0..300 {
            let c: Vec<f64> = (0..3)
                .map(|i| rng.random_range(-1.0..1.0) * [10.0, 12.0, 4.0][i])
                .collect();
            let w: Vec<f64> = (0..3)
                .map(|_| 10f64.powi(rng.random_range(-6..0)))
                .collect();
            let x: Vec<Enclosure> = (0..3).map(|i| Enclosure::new(c[i], c[i] + w[i])).collect();
            let u = network::control(&mlp, &x)[0];
            assert!(!u.nan);
            for _ in 0..30 {
                let s: Vec<f64> = (0..3)
                    .map(|i| c[i] + w[i] * rng.random_range(0.0..=1.0))
                    .collect();
                let (mut a, mut b) = ([0.0], [0.0]);
                mlp.forward(&s, &mut a);
                mlp.forward_portable(&s, &mut b);
                for v in [a[0], b[0]] {
                    assert!(u.lo <= v && v <= u.hi, "{act:?}: {v} not in {u:?} at {s:?}");
                }
            }
        }
    }
}

#[test]
fn the_row_pieces_hold_the_deployed_rows_at_sampled_states() {
    // Boxes of sides 0.001 to 0.2 about random states, 10 states in each.
    for name in [
        "water_vehicle.toml",
        "unicycle_accel.toml",
        "robot_team.toml",
    ] {
        let model = model_of(&scenario_text(name));
        let rows = Rows::new(&model).unwrap();
        let (n, m) = (model.system.n(), model.system.m());
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(12);
        for _ in 0..200 {
            let c: Vec<f64> = (0..n).map(|_| rng.random_range(-3.0..3.0)).collect();
            let side = rng.random_range(1e-3..0.2);
            let x: Vec<Enclosure> = c.iter().map(|v| Enclosure::new(*v, v + side)).collect();
            // The pieces alone and by their mean-value forms.
            for pieces in [rows.pieces(&x), rows.pieces_centred(&x)] {
                for _ in 0..10 {
                    let s: Vec<f64> = c
                        .iter()
                        .map(|v| v + side * rng.random_range(0.0..=1.0))
                        .collect();
                    // The deployed values are rounded: a tolerance far below any real error.
                    let near = |e: &Enclosure, v: f64| {
                        let slack = 1e-9 * (1.0 + v.abs());
                        e.nan || (e.lo - slack <= v && v <= e.hi + slack)
                    };
                    model.rows_tape().rows(&model.barriers, &s, |b, r| {
                        let p = &pieces[b];
                        assert!(near(&p.h, r.h), "{name} h");
                        assert!(near(&p.psi, r.psi_x), "{name} Psi: {:?} {}", p.psi, r.psi_x);
                        for j in 0..m {
                            assert!(near(&p.a[j], r.lg_lf_h[j]), "{name} a");
                        }
                        let l = model.system.l();
                        for k in 0..l {
                            assert!(near(&p.c[k], r.p_lin[k]), "{name} c");
                            assert!(near(&p.lm_h[k], r.lm_h[k]), "{name} LM h");
                            for q in 0..l {
                                assert!(near(&p.q[k * l + q], r.p_quad[k][q]), "{name} Q");
                            }
                        }
                    });
                }
            }
        }
    }
}

// ---- whole certificates ----

/// The paper's double integrator with a network that pushes the vehicle into the
/// obstacle for `x1 < 1.8` and away from it beyond (`u = 5 - 40 relu(1.8 - x1)`),
/// certified over `[1, 4] x [-2, 2]`.
fn planted(text: &str) -> (Model, Mlp, CertifyReport) {
    let model = model_of(text);
    let mlp = network(
        &model,
        FeatureMap::for_model(&model),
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
    let report = certify(&model, &mlp, &region, &settings).unwrap();
    (model, mlp, report)
}

fn lines(text: &str) -> (LeavesHeader, Vec<LeafRecord>) {
    leaves::parse(text).unwrap()
}

fn unparse(header: &LeavesHeader, leaves: &[LeafRecord]) -> String {
    let mut s = serde_json::to_string(header).unwrap() + "\n";
    for l in leaves {
        s += &(serde_json::to_string(l).unwrap() + "\n");
    }
    s
}

#[test]
fn a_certificate_is_proven_again_and_its_mutations_are_refused() {
    let text = scenario_text("double_integrator.toml");
    let (model, mlp, report) = planted(&text);
    assert!(
        report.verified > 0.3 && report.falsified > 0.0,
        "{report:?}"
    );
    let file = leaves::to_json_lines(&report, &model, &mlp).unwrap();
    // (12 halvings: a planted box fails within 4096 pieces)
    let settings = CheckSettings {
        split_depth: 12,
        ..Default::default()
    };
    let r = check(&model, &mlp, &file, &settings).unwrap();
    assert!(r.holds(), "{}", r.summary());
    let proven = |r: &cbfd_check::CheckReport, c: Claim| {
        let count = r.claims.iter().find(|k| k.claim == c).unwrap();
        (count.listed, count.proven)
    };
    let (listed, again) = proven(&r, Claim::Verified);
    assert!(listed > 0 && again == Some(listed));

    // One weight one ulp off: the file is for another network.
    let mut nudged = mlp.clone();
    nudged.layers[1].w[0] = nudged.layers[1].w[0].next_up();
    assert!(matches!(
        check(&model, &nudged, &file, &settings),
        Err(CheckError::Network { .. })
    ));
    // The obstacle moved by 1e-9: another scenario.
    let moved = model_of(&text.replace("center = [0.0]", "center = [1e-9]"));
    assert!(matches!(
        check(&moved, &mlp, &file, &settings),
        Err(CheckError::Scenario { .. })
    ));

    let (header, all) = lines(&file);
    let first = |c: Claim| all.iter().position(|l| l.claim == c).unwrap();
    // A verified leaf whose bound is below zero claims no proof.
    let mut bad = all.clone();
    bad[first(Claim::Verified)].bound = -1e-3;
    let r = check(&model, &mlp, &unparse(&header, &bad), &settings).unwrap();
    assert_eq!(r.failed, 1, "{}", r.summary());
    // Planted unsound leaves: every falsified box relabelled verified, an undecided
    // one cleared, a verified one outside K. None is proven.
    let mut planted = all.clone();
    let mut relabelled = 0;
    for l in planted.iter_mut().filter(|l| l.claim == Claim::Falsified) {
        l.claim = Claim::Verified;
        l.bound = 0.0;
        relabelled += 1;
    }
    // (a falsified box holds a state in a layer where the network's row fails: it
    // is neither verified nor clear)
    planted[first(Claim::Falsified)].claim = Claim::Cleared;
    let v = first(Claim::Verified);
    planted[v].claim = Claim::Outside;
    relabelled += 1;
    let r = check(&model, &mlp, &unparse(&header, &planted), &settings).unwrap();
    assert_eq!(r.failed, relabelled, "{}", r.summary());
    // A leaf left out, or listed twice, or moved: the boxes no longer tile the region.
    for mutate in [
        (|l: &mut Vec<LeafRecord>| {
            l.remove(3);
        }) as fn(&mut Vec<LeafRecord>),
        |l| {
            let d = l[3].clone();
            l.push(d)
        },
        |l| l[3].upper[1] += 1e-9,
    ] {
        let mut m = all.clone();
        mutate(&mut m);
        let r = check(&model, &mlp, &unparse(&header, &m), &settings).unwrap();
        assert!(r.tiling_error.is_some() && !r.holds(), "{}", r.summary());
    }
    // A network that pushes into the obstacle everywhere, with the file's digest
    // rewritten to match: the checker proves the rows again, so its verified boxes fail.
    let mut unsafe_net = mlp.clone();
    unsafe_net.layers[1].b[0] = -5.0;
    let mut forged = header.clone();
    forged.network_digest = format!("{:016x}", unsafe_net.digest());
    let r = check(&model, &unsafe_net, &unparse(&forged, &all), &settings).unwrap();
    assert!(r.failed > 0 && !r.holds(), "{}", r.summary());
}

/// The double integrator with `U = [-0.125, 0.125]` and a network beyond the top of
/// `U` (saturated to it): proven-infeasible and best-control boxes next to verified
/// ones, each proven again; relabelled the other way round, none is.
#[test]
fn best_control_and_proven_infeasible_boxes_are_proven_again() {
    let text = scenario_text("double_integrator.toml").replace(
        "lower = [-20.0]\nupper = [20.0]",
        "lower = [-0.125]\nupper = [0.125]",
    );
    let model = model_of(&text);
    let constant = |u: f32| {
        network(
            &model,
            FeatureMap::for_model(&model),
            vec![
                Layer::new(2, 1, vec![0.0, 0.0], vec![0.0]),
                Layer::new(1, 1, vec![0.0], vec![u]),
            ],
            Activation::Relu,
        )
    };
    let region = BoxSet::new(&[1.0, -2.0], &[4.0, 2.0]);
    let certify_settings = CertifySettings {
        max_boxes: 4000,
        ..Default::default()
    };
    let settings = CheckSettings {
        split_depth: 12,
        ..Default::default()
    };
    let mlp = constant(0.25);
    let report = certify(&model, &mlp, &region, &certify_settings).unwrap();
    assert!(
        report.best_control > 0.0 && report.proven_infeasible > 0.0,
        "{report:?}"
    );
    let file = leaves::to_json_lines(&report, &model, &mlp).unwrap();
    let r = check(&model, &mlp, &file, &settings).unwrap();
    assert!(r.holds(), "{}", r.summary());
    for c in [Claim::BestControl, Claim::ProvenInfeasible, Claim::Verified] {
        let count = r.claims.iter().find(|k| k.claim == c).unwrap();
        assert!(
            count.listed > 0 && count.proven == Some(count.listed),
            "{}",
            r.summary()
        );
    }
    // A verified box claimed infeasible (the network meets its rows there), and the
    // bottom of `U` claimed the best control: neither is proven.
    let (header, all) = lines(&file);
    let mut swapped = all.clone();
    let v = swapped
        .iter()
        .position(|l| l.claim == Claim::Verified)
        .unwrap();
    swapped[v].claim = Claim::ProvenInfeasible;
    let r = check(&model, &mlp, &unparse(&header, &swapped), &settings).unwrap();
    assert_eq!(r.failed, 1, "{}", r.summary());
    let low = constant(-0.125);
    let mut forged = header.clone();
    forged.network_digest = format!("{:016x}", low.digest());
    let r = check(&model, &low, &unparse(&forged, &all), &settings).unwrap();
    // (a box whose rows hold at the bottom of `U` too, in pieces, still is one)
    let best = r
        .claims
        .iter()
        .find(|k| k.claim == Claim::BestControl)
        .unwrap();
    assert!(best.proven.unwrap() < best.listed / 10, "{}", r.summary());
}

#[test]
fn wrap_holds_the_deployed_shift_by_whole_turns() {
    use cbfd_core::expr::Func1;
    use cbfd_core::symbolic::Scalar;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(13);
    for _ in 0..20_000 {
        let c = rng.random_range(-1e4..1e4);
        let w = 10f64.powi(rng.random_range(-12..0));
        let e = Enclosure::new(c, c + w).wrap();
        for k in 0..=8 {
            let x = (c + w * k as f64 / 8.0).min(c + w);
            let v = Scalar::call1(x, Func1::Wrap);
            assert!(e.lo <= v && v <= e.hi, "wrap {x} = {v} not in {e:?}");
        }
    }
    let sum = Enclosure::point(-f64::MAX).plus(Enclosure::point(-f64::MAX));
    assert_eq!(
        sum.hi,
        -f64::MAX,
        "an overflowed sum is bounded by the largest value"
    );
}
