//! Systems, barriers and references written as expressions in the scenario file:
//! the water vehicle's twin equals the built-in, and bad expressions are refused with
//! the key and the column.

use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::policy::{ExpertPolicy, PolicyKind};
use cbfd_core::prelude::*;
use cbfd_core::simulate::simulate;
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};

const WATER: &str = include_str!("../../config/water_vehicle.toml");
const TWIN: &str = include_str!("../../config/water_vehicle_expr.toml");

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * (1.0 + a.abs().max(b.abs()))
}

#[test]
fn the_expression_twin_has_the_built_in_rows() {
    let built = Scenario::from_toml(WATER).unwrap().model;
    let twin = Scenario::from_toml(TWIN).unwrap().model;
    assert!(matches!(twin.system.dynamics, Dynamics::Expr(_)));
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(41);
    let mut compared = 0;
    for _ in 0..3000 {
        let x = [
            rng.random_range(-1.0..11.0),
            rng.random_range(-1.0..12.0),
            rng.random_range(-4.0..4.0),
        ];
        let (a, b) = (built.system.at_autodiff(&x), twin.system.at_autodiff(&x));
        for i in 0..3 {
            assert!(close(a.f[i], b.f[i]), "f at {x:?}");
            for k in 0..3 {
                assert!(close(a.jf[i][k], b.jf[i][k]), "df/dx at {x:?}");
            }
            assert!(close(a.g[i][0], b.g[i][0]), "g at {x:?}");
        }
        for i in 0..built.barriers.len() {
            let (rb, rt) = (built.row(i, &x), twin.row(i, &x));
            assert!(close(rb.lg_lf_h[0], rt.lg_lf_h[0]), "{i}");
            assert!(close(rb.psi_x, rt.psi_x) && close(rb.p_lin[0], rt.p_lin[0]));
            assert!(close(rb.p_quad[0][0], rt.p_quad[0][0]));
        }
        // What the expert uses: the constraints of the two tapes.
        for robust in [true, false] {
            let (rb, rt) = (built.rows(&x, robust), twin.rows(&x, robust));
            for (cb, ct) in rb.rows().iter().zip(rt.rows()) {
                assert!(close(cb.a[0], ct.a[0]) && close(cb.b, ct.b), "{x:?}");
                compared += 1;
            }
        }
        // The references agree away from the wrap's cut at +-pi.
        let (mut ub, mut ut) = ([0.0], [0.0]);
        built.reference.control(&x, &mut ub);
        twin.reference.control(&x, &mut ut);
        if ub[0].abs() < 3.1 {
            assert!(
                close(ub[0], ut[0]),
                "u_ref at {x:?}: {} vs {}",
                ub[0],
                ut[0]
            );
        }
    }
    assert_eq!(compared, 3000 * 5 * 2);
    // Renaming nothing, rewriting everything: another model, so another hash.
    assert_ne!(built.hash, twin.hash);
}

/// Every field of the compiled rows, and the constraints the expert solves, against
/// the per-barrier rows built from num-dual's derivatives, within 1e-12, on 10^4 states
/// in and around `X0` of every shipped scenario (built-in systems and systems written
/// in the file), with and without DAgger's label margin.
#[test]
fn the_compiled_rows_equal_autodiff_on_every_shipped_scenario() {
    let configs = [
        WATER,
        TWIN,
        include_str!("../../config/double_integrator.toml"),
        include_str!("../../config/water_vehicle_switching.toml"),
        include_str!("../../config/water_vehicle_turn_limited.toml"),
        include_str!("../../config/unicycle_accel.toml"),
        include_str!("../../config/robot_team.toml"),
        include_str!("../../config/acc.toml"),
    ];
    let near = |a: f64, b: f64| (a - b).abs() <= 1e-12 * (1.0 + a.abs().max(b.abs()));
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(44);
    for text in configs {
        let base = Scenario::from_toml(text).unwrap().model;
        assert!(
            base.rows_tape().is_native(),
            "{}: the rows run as machine code",
            base.name
        );
        for model in [(*base).clone(), base.with_label_margin(0.3)] {
            let sys = &model.system;
            let (m, l) = (sys.m(), sys.l());
            for _ in 0..5000 {
                let x: Vec<f64> = (0..sys.n())
                    .map(|i| {
                        let (lo, hi) = (model.initial.lower[i], model.initial.upper[i]);
                        rng.random_range(lo - 2.0..hi + 2.0)
                    })
                    .collect();
                let mut seen = 0;
                model.for_each_row(&x, |i, fast| {
                    let auto = model.barriers[i].row_autodiff(sys, &x);
                    let name = &model.barriers[i].name;
                    assert!(
                        near(fast.h, auto.h) && near(fast.lf_h, auto.lf_h),
                        "{name} {x:?}"
                    );
                    assert!(near(fast.psi_x, auto.psi_x), "{name} Psi at {x:?}");
                    for j in 0..m {
                        assert!(near(fast.lg_h[j], auto.lg_h[j]), "{name} {x:?}");
                        assert!(near(fast.lg_lf_h[j], auto.lg_lf_h[j]), "{name} a at {x:?}");
                    }
                    for k in 0..l {
                        assert!(near(fast.lm_h[k], auto.lm_h[k]), "{name} {x:?}");
                        assert!(near(fast.p_lin[k], auto.p_lin[k]), "{name} c at {x:?}");
                        for q in 0..l {
                            assert!(near(fast.p_quad[k][q], auto.p_quad[k][q]), "{name} {x:?}");
                        }
                    }
                    assert!(near(fast.coupling, auto.coupling));
                    seen += 1;
                });
                assert_eq!(seen, model.barriers.len());
                for robust in [true, false] {
                    let rows = model.rows(&x, robust);
                    for (i, c) in rows.rows().iter().enumerate() {
                        let auto = model.barriers[i].row_autodiff(sys, &x);
                        let p = if robust {
                            auto.worst_case(&sys.w_box).1
                        } else {
                            0.0
                        };
                        let b = -auto.psi_x - p + auto.rate_term;
                        assert!(near(c.b, b), "{}: b = {} vs {b} at {x:?}", model.name, c.b);
                        for j in 0..m {
                            assert!(near(c.a[j], auto.lg_lf_h[j]), "{} a at {x:?}", model.name);
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn the_expression_twin_flies_the_built_in_episodes() {
    let built = Scenario::from_toml(WATER).unwrap();
    let twin = Scenario::from_toml(TWIN).unwrap();
    for d in ["random", "worst"] {
        let spec: DisturbanceSpec = d.parse().unwrap();
        let run = |sc: &Scenario| {
            simulate(
                &sc.model,
                sc.run.horizon,
                || ExpertPolicy::new(sc.model.clone(), PolicyKind::Exact),
                "exact",
                &spec,
                40,
                7,
            )
            .unwrap()
        };
        let (a, b) = (run(&built), run(&twin));
        assert_eq!(a.collisions, 0, "{d}");
        assert_eq!(
            (a.reached, a.collisions, a.steps, a.filtered_steps),
            (b.reached, b.collisions, b.steps, b.filtered_steps),
            "{d}"
        );
        assert!(
            (a.min_h - b.min_h).abs() < 1e-9,
            "{d}: {} vs {}",
            a.min_h,
            b.min_h
        );
    }
}

fn refused(text: &str) -> String {
    match Scenario::from_toml(text) {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => e.to_string(),
    }
}

fn twin_with(from: &str, to: &str) -> String {
    assert!(TWIN.contains(from), "fixture drifted: {from}");
    TWIN.replacen(from, to, 1)
}

#[test]
fn bad_expressions_are_refused_with_the_key_and_the_column() {
    for (text, key, says) in [
        (
            twin_with("h = \"(x1 - 7.0)^2", "h = \"(x3 - 7.0)^2"),
            "barrier[2].h",
            "unknown name \"x3\" at column 2",
        ),
        (
            twin_with("g = [[\"0\"], [\"0\"], [\"1\"]]", "g = [[\"0\"], [\"1\"]]"),
            "system.g",
            "expected 3 rows of 1",
        ),
        (
            twin_with(
                "f = [\"v*cos(theta)\", \"v*sin(theta)\", \"0\"]",
                "f = [\"v*cos(theta)\"]",
            ),
            "system.f",
            "expected 3 expressions",
        ),
        (
            twin_with("\"v*sin(theta)\"", "\"abs(v)*sin(theta)\""),
            "system.f[1]",
            "`abs` has no derivative",
        ),
        (
            twin_with("\"v*sin(theta)\"", "\"v*sin(theta) + u\""),
            "system.f[1]",
            "\"u\" is an input",
        ),
        (
            twin_with("h = \"(x1 - 4.0)^2", "h = \"ln(x1 - 8.5) + (x1 - 4.0)^2"),
            "barrier[0].h",
            "a state of X0",
        ),
        (
            twin_with(
                "params = { v = 1.0, K = 1.0 }",
                "params = { v = 1.0, K = 1.0, theta = 2.0 }",
            ),
            "system.params.theta",
            "also a state",
        ),
        (
            twin_with(
                "states = [\"x1\", \"x2\", \"theta\"]",
                "states = [\"x1\", \"x2\", \"sin\"]",
            ),
            "system.states[2]",
            "reserved",
        ),
        (
            twin_with("u = [\"K*wrap(", "u = [\"2\", \"K*wrap("),
            "reference.u",
            "expected 1 expressions (one per input), got 2",
        ),
        (
            twin_with("f = [", "force = [\"1\"]\nf = ["),
            "system.force",
            "unknown field",
        ),
    ] {
        let e = refused(&text);
        assert!(
            e.contains(&format!("`{key}`")) && e.contains(says),
            "expected `{key}` and `{says}` in: {e}"
        );
    }
}

/// The checks at load reach expression barriers: a wrong relative degree, and a
/// `psi_2` in which `u` and `w` multiply (a state-dependent input gain).
#[test]
fn relative_degree_and_u_w_coupling_are_checked_on_expressions() {
    let e = refused(&twin_with(
        "h = \"(x1 - 4.0)^2 + (x2 - 2.5)^2 - 0.7\"",
        "h = \"theta + 10\"",
    ));
    assert!(e.contains("obstacle_1") && e.contains("Lg h"), "{e}");
    // x' = (1, 0) + (x2, -x1) u + (1, 0) w, h = x1^2 + x2^2 - 1: Lg h = 0, but
    // d2 psi_2 / du dw = M' H g = 2 x2.
    let coupled = r#"
name = "coupled"
dt = 0.01
horizon_s = 1.0

[system]
kind = "expr"
states = ["x1", "x2"]
inputs = ["u"]
f = ["1", "0"]
g = [["x2"], ["-x1"]]

[disturbance]
matrix = [[1.0], [0.0]]
lower = [-0.1]
upper = [0.1]

[reference]
kind = "expr"
u = ["0"]

[initial]
lower = [2.0, 2.0]
upper = [3.0, 3.0]

[[barrier]]
name = "disc"
kind = "expr"
h = "x1^2 + x2^2 - 1"
relative_degree = 2
class_k = [1.0, 1.0]
"#;
    let e = refused(coupled);
    assert!(e.contains("couples u and w"), "{e}");
    // Without the disturbance on x1 it is a valid two-state, state-dependent-gain model.
    let ok = coupled.replace("matrix = [[1.0], [0.0]]", "matrix = [[0.0], [0.0]]");
    let sc = Scenario::from_toml(&ok).unwrap();
    assert_eq!((sc.model.system.n(), sc.model.system.m()), (2, 1));
}

/// DAgger's more cautious teacher (`dagger.label_margin`) lowers an expression
/// barrier's `h` as it grows a circle.
#[test]
fn the_label_margin_applies_to_expression_barriers() {
    let sc = Scenario::from_toml(TWIN).unwrap();
    let teacher = sc.model.with_label_margin(0.6);
    let x = [6.0, 4.0, 2.5];
    for (b, t) in sc.model.barriers.iter().zip(&teacher.barriers) {
        assert!(close(b.h(&x) - 0.6, t.h(&x)), "{}", b.name);
    }
    let built = Scenario::from_toml(WATER)
        .unwrap()
        .model
        .with_label_margin(0.6);
    for (b, t) in built.barriers.iter().zip(&teacher.barriers) {
        assert!(close(b.h(&x), t.h(&x)), "{}", b.name);
    }
}
