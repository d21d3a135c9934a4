//! The robust HOCBF rows against the formulas the paper prints, against the
//! autodiff path, and against finite differences of the psi series.

use cbfd_core::barrier::{minimize_box_quadratic, BarrierAt, RobustRow, Shape};
use cbfd_core::prelude::*;
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use std::path::Path;

fn scenario(name: &str) -> Model {
    let sc = Scenario::from_file(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../config")
            .join(name),
    )
    .expect("shipped scenario loads");
    (*sc.model).clone()
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
}

/// The paper's psi-dot_{2,1} for obstacle 1 (p = (4, 2.5), r = 0.7), written out, and
/// the same expression with each obstacle's p and r (the constant -0.8 is 2 - 4r).
#[test]
fn water_vehicle_rows_equal_the_papers_formula() {
    let sc = scenario("water_vehicle.toml");
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
    for _ in 0..2000 {
        let x = [
            rng.random_range(-1.0..11.0),
            rng.random_range(-1.0..12.0),
            rng.random_range(-4.0..4.0),
        ];
        let (x1, x2, th) = (x[0], x[1], x[2]);
        let w = rng.random_range(-0.1..0.1);
        let u = rng.random_range(-5.0..5.0);
        let row = sc.row(0, &x);
        // Printed in the paper, obstacle 1:
        let lg_lf = -(2.0 * th.sin() * (x1 - 4.0) - 2.0 * th.cos() * (x2 - 2.5));
        let p = 4.0 * w * w + 4.0 * (th.cos() + th.sin() + 2.0 * ((x1 - 4.0) + (x2 - 2.5))) * w;
        let rest = 4.0 * (x1 - 4.0).powi(2)
            + 4.0 * (x2 - 2.5).powi(2)
            + 4.0 * th.cos() * (2.0 * x1 - 8.0)
            + 4.0 * th.sin() * (2.0 * x2 - 5.0)
            - 0.8;
        assert!(close(row.lg_lf_h[0], lg_lf, 1e-12), "Lg Lf h at {x:?}");
        assert!(close(row.p(&[w]), p, 1e-12), "P(x, w) at {x:?}, w = {w}");
        assert!(close(row.psi_x, rest, 1e-12), "Psi(x) at {x:?}");
        assert!(close(row.psi_m(&[u], &[w]), lg_lf * u + p + rest, 1e-12));
        for (i, b) in sc.barriers.iter().enumerate() {
            let Shape::Circle {
                center, radius_sq, ..
            } = &b.shape
            else {
                panic!("circles")
            };
            let (p1, p2, r) = (center[0], center[1], *radius_sq);
            let row = sc.row(i, &x);
            let lg_lf = -(2.0 * th.sin() * (x1 - p1) - 2.0 * th.cos() * (x2 - p2));
            let p = 4.0 * w * w + 4.0 * (th.cos() + th.sin() + 2.0 * ((x1 - p1) + (x2 - p2))) * w;
            let rest = 4.0 * (x1 - p1).powi(2)
                + 4.0 * (x2 - p2).powi(2)
                + 4.0 * th.cos() * (2.0 * x1 - 2.0 * p1)
                + 4.0 * th.sin() * (2.0 * x2 - 2.0 * p2)
                + 2.0
                - 4.0 * r;
            assert!(
                close(row.psi_m(&[u], &[w]), lg_lf * u + p + rest, 1e-12),
                "{}",
                b.name
            );
        }
    }
}

/// The paper's Example: psi_2 = 2 x1 u + (4 x2 + 4 x1) w + 2 w^2 + 2 x2^2 + 4 x1 x2 + x1^2 - 1.
#[test]
fn double_integrator_psi2_equals_the_papers_formula() {
    let sc = scenario("double_integrator.toml");
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(2);
    for _ in 0..2000 {
        let x = [rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)];
        let (x1, x2) = (x[0], x[1]);
        let w = rng.random_range(-0.1..0.1);
        let u = rng.random_range(-20.0..20.0);
        let row = sc.row(0, &x);
        assert!(close(row.lg_lf_h[0], 2.0 * x1, 1e-12));
        assert!(close(
            row.p(&[w]),
            (4.0 * x2 + 4.0 * x1) * w + 2.0 * w * w,
            1e-12
        ));
        assert!(close(
            row.psi_x,
            2.0 * x2 * x2 + 4.0 * x1 * x2 + x1 * x1 - 1.0,
            1e-12
        ));
        let expected = 2.0 * x1 * u
            + (4.0 * x2 + 4.0 * x1) * w
            + 2.0 * w * w
            + 2.0 * x2 * x2
            + 4.0 * x1 * x2
            + x1 * x1
            - 1.0;
        assert!(close(row.psi_m(&[u], &[w]), expected, 1e-12));
        // w_opt = argmin over [-0.1, 0.1] of 2 w^2 + (4 x2 + 4 x1) w: a clamp of -(x1 + x2).
        let (w_opt, _) = row.worst_case(&sc.system.w_box);
        assert!(close(w_opt[0], (-(x1 + x2)).clamp(-0.1, 0.1), 1e-12));
    }
}

#[test]
fn the_compiled_rows_equal_autodiff() {
    for name in ["water_vehicle.toml", "double_integrator.toml"] {
        let sc = scenario(name);
        let n = sc.system.n();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        for _ in 0..500 {
            let x: Vec<f64> = (0..n).map(|_| rng.random_range(-6.0..10.0)).collect();
            for (i, b) in sc.barriers.iter().enumerate() {
                let fast = sc.row(i, &x);
                let auto = b.row_autodiff(&sc.system, &x);
                for (f, a) in [
                    (fast.h, auto.h),
                    (fast.lf_h, auto.lf_h),
                    (fast.lg_lf_h[0], auto.lg_lf_h[0]),
                    (fast.psi_x, auto.psi_x),
                    (fast.p_lin[0], auto.p_lin[0]),
                    (fast.p_quad[0][0], auto.p_quad[0][0]),
                    (fast.lm_h[0], auto.lm_h[0]),
                    (fast.lg_h[0], auto.lg_h[0]),
                    (fast.rate_term, auto.rate_term),
                ] {
                    assert!(close(f, a, 1e-12), "{name} {}: {f} vs {a} at {x:?}", b.name);
                }
            }
        }
    }
}

/// psi_i = d/dt psi_{i-1} + k_i psi_{i-1} along x' = f + g u + M w (w, u held),
/// by central differences of the lower members along the flow.
#[test]
fn psi_series_agrees_with_finite_differences() {
    for name in ["water_vehicle.toml", "double_integrator.toml"] {
        let sc = scenario(name);
        let sys = &sc.system;
        let n = sys.n();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(4);
        for _ in 0..300 {
            let x: Vec<f64> = (0..n).map(|_| rng.random_range(-3.0..9.0)).collect();
            let u = [rng.random_range(-3.0..3.0)];
            let w = [rng.random_range(-0.1..0.1)];
            let mut v = vec![0.0; n];
            sys.vector_field(&x, &u, &w, &mut v);
            let eps = 1e-5;
            let shifted =
                |s: f64| -> Vec<f64> { x.iter().zip(&v).map(|(a, d)| a + s * d).collect() };
            for (i, b) in sc.barriers.iter().enumerate() {
                let (xp, xm) = (shifted(eps), shifted(-eps));
                let psi = |y: &[f64]| sc.row(i, y).psi_series(&w);
                let (pp, pm, p0) = (psi(&xp), psi(&xm), psi(&x));
                let row = sc.row(i, &x);
                // psi_1 from h
                let dh = (pp[0] - pm[0]) / (2.0 * eps);
                assert!(close(p0[1], dh + b.gains[0] * p0[0], 1e-6), "{name} psi_1");
                // psi_2 from psi_1
                let dpsi1 = (pp[1] - pm[1]) / (2.0 * eps);
                let psi2 = dpsi1 + b.gains[1] * p0[1];
                assert!(
                    close(row.psi_m(&u, &w), psi2, 1e-6),
                    "{name} {}: psi_2 {} vs FD {psi2} at {x:?}",
                    b.name,
                    row.psi_m(&u, &w)
                );
            }
        }
    }
}

/// The exact box minimizer against a dense grid, for 1-3 channels and indefinite Q:
/// every other problem has a diagonal Q (the separable case, solved per coordinate).
#[test]
fn worst_case_disturbance_is_the_exact_box_minimum() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
    for l in 1..=3usize {
        for trial in 0..400 {
            let mut c = [0.0; MAX_DISTURBANCES];
            let mut q = [[0.0; MAX_DISTURBANCES]; MAX_DISTURBANCES];
            for k in 0..l {
                c[k] = rng.random_range(-2.0..2.0);
                for j in 0..=k {
                    let coupled = j == k || trial % 2 == 0;
                    let v = if coupled {
                        rng.random_range(-3.0..3.0)
                    } else {
                        0.0
                    };
                    q[k][j] = v;
                    q[j][k] = v;
                }
            }
            let lo: Vec<f64> = (0..l).map(|_| rng.random_range(-1.0..0.0)).collect();
            let hi: Vec<f64> = lo.iter().map(|a| a + rng.random_range(0.1..1.5)).collect();
            let w_box = BoxSet::new(&lo, &hi);
            let (w, p) = minimize_box_quadratic(&c, &q, &w_box);
            assert!(w_box.contains(&w[..l]));
            let grid = if l == 3 { 24 } else { 60 };
            let mut best = f64::INFINITY;
            let mut idx = vec![0usize; l];
            loop {
                let pt: Vec<f64> = (0..l)
                    .map(|k| lo[k] + (hi[k] - lo[k]) * idx[k] as f64 / grid as f64)
                    .collect();
                let val: f64 = (0..l)
                    .map(|k| c[k] * pt[k] + (0..l).map(|j| pt[k] * q[k][j] * pt[j]).sum::<f64>())
                    .sum();
                best = best.min(val);
                let mut k = 0;
                while k < l {
                    idx[k] += 1;
                    if idx[k] <= grid {
                        break;
                    }
                    idx[k] = 0;
                    k += 1;
                }
                if k == l {
                    break;
                }
            }
            assert!(
                p <= best + 1e-12,
                "l = {l}: exact {p} worse than grid {best}"
            );
        }
    }
}

/// A barrier whose psi_2 multiplies u by w is flagged (the check refuses it).
#[test]
fn u_w_coupling_is_detected() {
    let sc = scenario("double_integrator.toml");
    let x = [2.0, 0.5];
    let mut b = BarrierAt {
        h: 3.0,
        grad: [0.0; MAX_STATES],
        hess: [[0.0; MAX_STATES]; MAX_STATES],
    };
    b.grad[0] = 4.0;
    b.hess[0][0] = 2.0;
    let ok =
        RobustRow::from_derivatives(&sc.barriers[0], &sc.system, &sc.system.at_autodiff(&x), &b);
    assert_eq!(ok.coupling, 0.0);
    // d2h/dx1dx2 != 0 with w entering x1 and u entering x2: psi_2 has a u*w term.
    b.hess[0][1] = 1.0;
    b.hess[1][0] = 1.0;
    let coupled =
        RobustRow::from_derivatives(&sc.barriers[0], &sc.system, &sc.system.at_autodiff(&x), &b);
    assert!(coupled.coupling > 0.5);
}

/// The real-time constraints (the compiled rows at the worst case) equal the rows
/// assembled from autodiff derivatives.
#[test]
fn the_compiled_constraints_equal_the_autodiff_rows() {
    for name in ["water_vehicle.toml", "double_integrator.toml"] {
        let sc = scenario(name);
        let n = sc.system.n();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(8);
        for _ in 0..500 {
            let x: Vec<f64> = (0..n).map(|_| rng.random_range(-6.0..10.0)).collect();
            for (i, b) in sc.barriers.iter().enumerate() {
                let row = b.row_autodiff(&sc.system, &x);
                for robust in [true, false] {
                    let c = sc.rows(&x, robust).rows()[i];
                    let p = if robust {
                        row.worst_case(&sc.system.w_box).1
                    } else {
                        0.0
                    };
                    assert!(close(c.a[0], row.lg_lf_h[0], 1e-12), "{name}");
                    assert!(
                        close(c.b, -row.psi_x - p, 1e-12),
                        "{name}: {} vs {}",
                        c.b,
                        -row.psi_x - p
                    );
                }
            }
        }
    }
}

#[test]
fn wrap_angle_lands_in_minus_pi_to_pi() {
    use cbfd_core::system::wrap_angle;
    use std::f64::consts::PI;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(12);
    for _ in 0..10000 {
        let a = rng.random_range(-50.0..50.0);
        let w = wrap_angle(a);
        assert!((-PI..PI).contains(&w), "{a} -> {w}");
        let k = ((a - w) / (2.0 * PI)).round();
        assert!((a - w - k * 2.0 * PI).abs() < 1e-9, "{a} -> {w}");
    }
}

/// Branches no shipped file reaches: two disturbance channels (the box minimizer
/// over faces), half-spaces, and relative degree 1 (a circle over a state that the
/// input drives directly, and a half-space on the velocity).
const BRANCHES: &str = r#"
name = "branches"
dt = 0.01
horizon_s = 5.0

[system]
kind = "double_integrator"

[disturbance]
matrix = [[1.0, 0.5], [0.0, 1.0]]
lower = [-0.1, -0.2]
upper = [0.1, 0.05]

[input]
lower = [-20.0]
upper = [20.0]

[reference]
kind = "pd"

[initial]
lower = [2.0, -0.5]
upper = [4.0, 0.0]

[[barrier]]
name = "unit_interval"
kind = "circle"
states = [0]
center = [0.0]
radius_sq = 1.0
relative_degree = 2
class_k = [1.0, 1.5]

[[barrier]]
name = "wall"
kind = "halfspace"
normal = [1.0, 0.0]
offset = -5.0
relative_degree = 2
class_k = [2.0, 1.0]

[[barrier]]
name = "speed_limit"
kind = "halfspace"
normal = [0.0, -1.0]
offset = -3.0
relative_degree = 1
class_k = [3.0]

[[barrier]]
name = "disc"
kind = "circle"
states = [0, 1]
center = [-3.0, 3.0]
radius_sq = 1.0
relative_degree = 1
class_k = [1.0]
"#;

fn branches() -> Model {
    (*Scenario::from_toml(BRANCHES).expect("loads").model).clone()
}

#[test]
fn the_untested_branches_equal_autodiff_and_finite_differences() {
    let sc = branches();
    let sys = &sc.system;
    assert_eq!((sys.n(), sys.m(), sys.l()), (2, 1, 2));
    let degrees: Vec<usize> = sc.barriers.iter().map(|b| b.relative_degree).collect();
    assert_eq!(degrees, [2, 2, 1, 1]);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(31);
    for _ in 0..500 {
        let x = [rng.random_range(-6.0..6.0), rng.random_range(-4.0..4.0)];
        let u = [rng.random_range(-5.0..5.0)];
        let w = [rng.random_range(-0.1..0.1), rng.random_range(-0.2..0.05)];
        let mut v = [0.0; 2];
        sys.vector_field(&x, &u, &w, &mut v);
        let eps = 1e-5;
        let xp = [x[0] + eps * v[0], x[1] + eps * v[1]];
        let xm = [x[0] - eps * v[0], x[1] - eps * v[1]];
        for (i, b) in sc.barriers.iter().enumerate() {
            let row = sc.row(i, &x);
            let auto = b.row_autodiff(sys, &x);
            assert!(
                close(row.psi_m(&u, &w), auto.psi_m(&u, &w), 1e-12),
                "{}",
                b.name
            );
            // The real-time constraint is the row at the exact worst case.
            let c = sc.rows(&x, true).rows()[i];
            let (_, p) = row.worst_case(&sys.w_box);
            assert!(close(c.a[0], row.lg_lf_h[0], 1e-12) && close(c.b, -row.psi_x - p, 1e-12));
            // psi_m = d/dt psi_{m-1} + k_m psi_{m-1}, by central differences.
            let m = b.relative_degree;
            let psi = |y: &[f64]| sc.row(i, y).psi_series(&w);
            let d = (psi(&xp)[m - 1] - psi(&xm)[m - 1]) / (2.0 * eps);
            let expected = d + b.gains[m - 1] * psi(&x)[m - 1];
            assert!(
                close(row.psi_m(&u, &w), expected, 1e-6),
                "{}: psi_{m} {} vs FD {expected} at {x:?}",
                b.name,
                row.psi_m(&u, &w)
            );
        }
    }
}

/// The minimum over `W` that a row reports is `P` at the `w_opt` it returns, and no
/// `w` of `W` (random points, every vertex) gives less.
#[test]
fn the_reported_minimum_is_p_at_the_returned_w_opt() {
    for sc in [
        branches(),
        scenario("water_vehicle.toml"),
        scenario("double_integrator.toml"),
    ] {
        let sys = &sc.system;
        let (n, l) = (sys.n(), sys.l());
        let w_box = &sys.w_box;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(32);
        for _ in 0..400 {
            let x: Vec<f64> = (0..n).map(|_| rng.random_range(-6.0..10.0)).collect();
            for i in 0..sc.barriers.len() {
                let row = sc.row(i, &x);
                let (w_opt, p) = row.worst_case(w_box);
                assert!(w_box.contains(&w_opt[..l]));
                assert!(
                    close(row.p(&w_opt), p, 1e-12),
                    "{}: {} vs {p}",
                    sc.name,
                    row.p(&w_opt)
                );
                let mut probes: Vec<[f64; MAX_DISTURBANCES]> = (0..(1usize << l))
                    .map(|mask| {
                        let mut w = [0.0; MAX_DISTURBANCES];
                        for k in 0..l {
                            w[k] = if mask >> k & 1 == 1 {
                                w_box.upper[k]
                            } else {
                                w_box.lower[k]
                            };
                        }
                        w
                    })
                    .collect();
                for _ in 0..20 {
                    let mut w = [0.0; MAX_DISTURBANCES];
                    for k in 0..l {
                        w[k] = rng.random_range(w_box.lower[k]..=w_box.upper[k]);
                    }
                    probes.push(w);
                }
                for w in &probes {
                    assert!(
                        p <= row.p(w) + 1e-12,
                        "{}: P({w:?}) = {} < {p}",
                        sc.name,
                        row.p(w)
                    );
                }
            }
        }
    }
}

/// `worst` takes, at the applied `u`, the `w` that minimizes the smallest `psi_m` over
/// every barrier, not the `w` of the barrier with the smallest `h`.
#[test]
fn worst_minimizes_the_smallest_psi_m_over_all_barriers() {
    let sc = scenario("water_vehicle.toml");
    let sys = &sc.system;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(33);
    let mut differs_from_smallest_h = 0;
    for _ in 0..3000 {
        let x = [
            rng.random_range(2.0..9.0),
            rng.random_range(1.0..8.0),
            rng.random_range(-3.1..3.1),
        ];
        if sc.min_h(&x).0 < 0.0 {
            continue;
        }
        let u = [rng.random_range(-3.0..3.0)];
        let smallest_psi = |w: &[f64]| {
            (0..sc.barriers.len())
                .map(|i| sc.row(i, &x).psi_m(&u, w))
                .fold(f64::INFINITY, f64::min)
        };
        let w = sc.worst_disturbance(&x, &u);
        let at_worst = smallest_psi(&w);
        for k in 0..=40 {
            let probe = [-0.1 + 0.2 * k as f64 / 40.0];
            assert!(at_worst <= smallest_psi(&probe) + 1e-12, "{x:?}: {w:?}");
        }
        let i = sc.min_h(&x).1;
        let by_h = sc.row(i, &x).worst_case(&sys.w_box).0;
        if smallest_psi(&by_h) > at_worst + 1e-9 {
            differs_from_smallest_h += 1;
        }
    }
    // The rule "the smallest h's barrier" is beaten somewhere in the field.
    assert!(differs_from_smallest_h > 0);
}

/// A shipped scenario with `disturbance.rate_bound` set: the line goes right after the
/// `[disturbance]` header.
fn with_rate_bound(name: &str, rates: &str) -> Model {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../config")
            .join(name),
    )
    .unwrap();
    let mut out = String::new();
    for line in text.lines() {
        out.push_str(line);
        out.push('\n');
        if line.starts_with("[disturbance]") {
            out.push_str(&format!("rate_bound = {rates}\n"));
        }
    }
    (*Scenario::from_toml(&out).expect("loads").model).clone()
}

/// With `|dw_k/dt| <= L_k`, the row of relative degree 2 is the exact worst case of
/// `psi_2 = d/dt psi_1(x(t), w(t)) + k2 psi_1` over `w` in `W` and the rates. The
/// derivative is a central difference along the flow `x' = f + g u + M w` with `w`
/// moving at `r` (every vertex of the rate box, and random rates inside it): it equals
/// `a . u + Psi + P(x, w) + L_M h . r`, is never below the row's bound, and meets it at
/// `w_opt` with `r_k = -L_k sign(L_{M_k} h)`. On the built-in water vehicle (the scalar
/// circle path) and on `unicycle_accel` (two channels, the rows tape).
#[test]
fn rate_bounded_rows_are_the_worst_case_along_varying_disturbances() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(21);
    for (name, rates) in [
        ("water_vehicle.toml", "[0.05]"),
        ("unicycle_accel.toml", "[0.05, 0.2]"),
    ] {
        let sc = with_rate_bound(name, rates);
        let plain = scenario(name);
        assert_ne!(sc.hash, plain.hash, "the rate bound is part of the model");
        let sys = &sc.system;
        let (n, m, l) = (sys.n(), sys.m(), sys.l());
        let mut checked = 0;
        for _ in 0..400 {
            let x: Vec<f64> = (0..n)
                .map(|i| rng.random_range(sc.initial.lower[i] - 6.0..sc.initial.upper[i] + 1.0))
                .collect();
            let u: Vec<f64> = (0..m).map(|_| rng.random_range(-1.0..1.0)).collect();
            let rows = sc.rows(&x, true);
            let plain_rows = plain.rows(&x, true);
            sc.for_each_row(&x, |i, row| {
                if row.relative_degree != 2 {
                    assert_eq!(row.rate_term, 0.0);
                    return;
                }
                let psi1 = |y: &[f64], w: &[f64]| -> f64 {
                    let mut r = None;
                    sc.for_each_row(y, |j, row| {
                        if j == i {
                            r = Some(row.psi_series(w)[1]);
                        }
                    });
                    r.unwrap()
                };
                let c = rows.rows()[i];
                let au: f64 = (0..m).map(|j| c.a[j] * u[j]).sum();
                let bound = au - c.b;
                // The rate term is exactly what the bound loses against constant `w`.
                let lost = rows.rows()[i].b - plain_rows.rows()[i].b;
                assert!(
                    close(lost, row.rate_term, 1e-12),
                    "{name}: {lost} vs {}",
                    row.rate_term
                );
                let (w_opt, _) = row.worst_case(&sys.w_box);
                let mut tries: Vec<([f64; MAX_DISTURBANCES], [f64; MAX_DISTURBANCES])> = Vec::new();
                for corner in 0..(1usize << l) {
                    let mut w = [0.0; MAX_DISTURBANCES];
                    let mut r = [0.0; MAX_DISTURBANCES];
                    for k in 0..l {
                        w[k] = rng.random_range(sys.w_box.lower[k]..=sys.w_box.upper[k]);
                        let sign = if corner >> k & 1 == 1 { 1.0 } else { -1.0 };
                        r[k] = sign * sys.rate_bound[k];
                    }
                    tries.push((w, r));
                }
                let mut worst_r = [0.0; MAX_DISTURBANCES];
                for k in 0..l {
                    worst_r[k] = -sys.rate_bound[k] * row.lm_h[k].signum();
                }
                tries.push((w_opt, worst_r));
                for (w, r) in &tries {
                    let mut dx = vec![0.0; n];
                    sys.vector_field(&x, &u, &w[..l], &mut dx);
                    let eps = 1e-5;
                    let shift = |s: f64| -> (Vec<f64>, Vec<f64>) {
                        (
                            (0..n).map(|i| x[i] + s * eps * dx[i]).collect(),
                            (0..l).map(|k| w[k] + s * eps * r[k]).collect(),
                        )
                    };
                    let ((xp, wp), (xm, wm)) = (shift(1.0), shift(-1.0));
                    let d = (psi1(&xp, &wp) - psi1(&xm, &wm)) / (2.0 * eps);
                    let psi2 = d + row.gains[1] * psi1(&x, &w[..l]);
                    let lm_r: f64 = (0..l).map(|k| row.lm_h[k] * r[k]).sum();
                    let predicted = au + row.psi_x + row.p(&w[..l]) + lm_r;
                    assert!(
                        close(psi2, predicted, 1e-5),
                        "{name} {x:?}: finite differences {psi2} vs {predicted}"
                    );
                    assert!(
                        psi2 >= bound - 1e-5 * (1.0 + bound.abs()),
                        "{name}: {psi2} < {bound}"
                    );
                    checked += 1;
                }
                // The worst pair attains the bound.
                let lm_r: f64 = (0..l).map(|k| row.lm_h[k] * worst_r[k]).sum();
                let at_worst = au + row.psi_x + row.p(&w_opt[..l]) + lm_r;
                assert!(
                    close(at_worst, bound, 1e-9),
                    "{name}: {at_worst} vs {bound}"
                );
            });
        }
        assert!(checked > 1000, "{name}: {checked}");
    }
}
