//! The exact closed-form expert against a real Clarabel solve, and closed-loop safety.

use cbfd_core::disturbance::Disturbance;
use cbfd_core::prelude::*;
use cbfd_core::qp::{safe_window, solve_exact, ClarabelQp};
use cbfd_core::simulate::{run_episode, simulate, EpisodeEnd, Summary};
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
    .expect("shipped scenario loads")
}

fn model(name: &str) -> Arc<Model> {
    scenario(name).model
}

/// `episodes` episodes of the expert `kind` on the shipped scenario `name`.
fn expert_episodes(name: &str, kind: PolicyKind, d: &str, episodes: usize, seed: u64) -> Summary {
    let Scenario { model: sc, run } = scenario(name);
    simulate(
        &sc,
        run.horizon,
        || ExpertPolicy::new(sc.clone(), kind),
        kind.as_str(),
        &d.parse().unwrap(),
        episodes,
        seed,
    )
    .unwrap()
}

fn random_safe_state(sc: &Model, rng: &mut Xoshiro256PlusPlus) -> Vec<f64> {
    loop {
        let x = match sc.system.n() {
            3 => vec![
                rng.random_range(0.0..10.0),
                rng.random_range(0.0..12.0),
                rng.random_range(-3.2..3.2),
            ],
            _ => vec![rng.random_range(-4.0..4.0), rng.random_range(-3.0..3.0)],
        };
        if sc.min_h(&x).0 > 0.0 {
            return x;
        }
    }
}

#[test]
fn exact_equals_clarabel_where_both_are_feasible() {
    for (name, robust) in [
        ("water_vehicle.toml", true),
        ("water_vehicle.toml", false),
        ("double_integrator.toml", true),
    ] {
        let sc = model(name);
        let clarabel = ClarabelQp::new();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let (mut compared, mut relaxed) = (0, 0);
        for _ in 0..3000 {
            let x = random_safe_state(&sc, &mut rng);
            let rows = sc.rows(&x, robust);
            let mut u_ref = [0.0];
            sc.reference.control(&x, &mut u_ref);
            let (ue, se) = solve_exact(u_ref[0], &rows, sc.system.u_box.as_ref());
            let mut uc = [0.0];
            let sq = clarabel.solve(&u_ref, &rows, sc.system.u_box.as_ref(), &mut uc);
            assert_ne!(sq, QpStatus::Infeasible, "Clarabel failed at {x:?}");
            assert_eq!(se, sq, "{name}: statuses differ at {x:?}");
            // The window of safe controls is empty exactly where the QP is relaxed; its
            // finite ends meet every row, and a step beyond either end does not.
            let window = safe_window(&rows, sc.system.u_box.as_ref());
            assert_eq!(window.is_some(), se == QpStatus::Solved, "{x:?}");
            if let Some((lo, hi)) = window {
                assert!(lo <= ue && ue <= hi, "{ue} outside [{lo}, {hi}] at {x:?}");
                for (end, beyond) in [(lo, -1.0), (hi, 1.0)] {
                    if end.is_finite() {
                        assert!(rows.violation(&[end]) <= 1e-9, "{end} at {x:?}");
                        let out = end + beyond * 1e-6 * (1.0 + end.abs());
                        let outside_u = sc
                            .system
                            .u_box
                            .as_ref()
                            .is_some_and(|b| out < b.lower[0] || out > b.upper[0]);
                        assert!(rows.violation(&[out]) > 0.0 || outside_u, "{out} at {x:?}");
                    }
                }
            }
            if se == QpStatus::Solved {
                assert!(
                    (ue - uc[0]).abs() <= 1e-6,
                    "{name}: exact {ue} vs Clarabel {} at {x:?}",
                    uc[0]
                );
                assert!(rows.violation(&[ue]) <= 1e-9);
                compared += 1;
            } else {
                // Both solve the same slack-relaxed problem.
                assert!(
                    (ue - uc[0]).abs() <= 1e-4 * (1.0 + ue.abs()),
                    "relaxed {ue} vs {}",
                    uc[0]
                );
                relaxed += 1;
            }
        }
        assert!(
            compared > 2500,
            "{name}: only {compared} feasible ({relaxed} relaxed)"
        );
    }
}

#[test]
fn infeasible_rows_are_relaxed_not_panicked() {
    let sc = model("water_vehicle.toml");
    // Heading straight at obstacle 3's centre from close by: Lg Lf h = 0 and the
    // row asks for more than any u can give.
    let x = [7.8, 4.75, std::f64::consts::PI];
    let rows = sc.rows(&x, true);
    let (u, status) = solve_exact(0.0, &rows, None);
    assert!(u.is_finite());
    let mut uc = [0.0];
    let sq = ClarabelQp::new().solve(&[0.0], &rows, None, &mut uc);
    assert_eq!(status, QpStatus::Relaxed);
    assert_eq!(sq, QpStatus::Relaxed);
    assert!(uc[0].is_finite());
    // Both minimize the relaxed objective; the exact one is at least as good as
    // Clarabel's interior-point answer (which stops near the optimum of a problem
    // weighted by RHO = 1e6).
    let objective = |u: f64| {
        u * u
            + cbfd_core::qp::RHO
                * rows
                    .rows()
                    .iter()
                    .map(|c| (c.b - c.a[0] * u).max(0.0).powi(2))
                    .sum::<f64>()
    };
    assert!(
        objective(u) <= objective(uc[0]) * (1.0 + 1e-9) + 1e-12,
        "exact {u} ({}) vs Clarabel {} ({})",
        objective(u),
        uc[0],
        objective(uc[0])
    );
    assert!((u - uc[0]).abs() <= 1e-3, "relaxed {u} vs {}", uc[0]);
}

/// The robust expert from 100 sampled X0 states under
/// worst, random and constant +-0.1: zero collisions, every episode at the goal.
#[test]
fn robust_expert_is_safe_and_reaches_the_goal_under_every_disturbance() {
    for d in ["worst", "random", "constant:0.1", "constant:-0.1"] {
        let s = expert_episodes("water_vehicle.toml", PolicyKind::Exact, d, 100, 3);
        assert_eq!(s.collisions, 0, "{d}: {s:?}");
        assert_eq!(s.reached, 100, "{d}: {s:?}");
        assert!(s.min_h > 0.0);
    }
}

/// The worst disturbance really is worse than none for the nominal expert: it
/// pushes the vehicle closer to the obstacles (the reason the robust rows exist).
#[test]
fn worst_case_disturbance_erodes_the_nominal_margin() {
    let Scenario { model: sc, run } = scenario("water_vehicle.toml");
    let run = |kind, d: &str| {
        simulate(
            &sc,
            run.horizon,
            || ExpertPolicy::new(sc.clone(), kind),
            "p",
            &d.parse().unwrap(),
            30,
            9,
        )
        .unwrap()
        .min_h
    };
    assert!(run(PolicyKind::NominalQp, "worst") < run(PolicyKind::NominalQp, "none"));
    assert!(run(PolicyKind::Exact, "worst") > run(PolicyKind::NominalQp, "worst"));
}

#[test]
fn double_integrator_stays_out_of_the_unit_interval() {
    let Scenario { model: sc, run } = scenario("double_integrator.toml");
    for d in ["worst", "random", "constant:0.1", "constant:-0.1"] {
        let mut policy = ExpertPolicy::new(sc.clone(), PolicyKind::Exact).unwrap();
        for (i, x0) in sc.sample_initial_states(20, 4).iter().enumerate() {
            let dist = Disturbance::new(&d.parse().unwrap(), &sc.system, i as u64).unwrap();
            let mut min_x1 = f64::INFINITY;
            let e = run_episode(&sc, run.horizon, &mut policy, dist, x0, |r| {
                min_x1 = min_x1.min(r.x[0])
            });
            assert_ne!(e.end, EpisodeEnd::Collision, "{d} from {x0:?}");
            assert!(min_x1 >= 1.0, "{d}: x1 reached {min_x1}");
            if d == "worst" {
                assert!(
                    min_x1 < 1.05,
                    "{d}: the worst w should press it against the barrier"
                );
            }
        }
    }
}

/// The exact active-set solver against a real Clarabel solve at 3000 states drawn by
/// `draw` clear of every barrier: the same `u` within 1e-6 where the rows admit one
/// (and then on the rows and in `U`), and the relaxed problem where they do not; the
/// rows and the box bind at enough of them for the comparison to mean something.
fn exact_equals_clarabel(
    sc: &Model,
    seed: u64,
    mut draw: impl FnMut(&mut Xoshiro256PlusPlus) -> Vec<f64>,
) {
    use cbfd_core::qp::solve_exact_inputs;
    let m = sc.system.m();
    let clarabel = ClarabelQp::new();
    let u_box = sc.system.u_box.as_ref();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let (mut compared, mut on_a_face, mut relaxed) = (0, 0, 0);
    for _ in 0..3000 {
        let x = loop {
            let x = draw(&mut rng);
            if sc.min_h(&x).0 > 0.0 {
                break x;
            }
        };
        let rows = sc.rows(&x, true);
        let mut u_ref = [0.0; MAX_INPUTS];
        sc.reference.control(&x, &mut u_ref);
        let (mut ue, mut uc) = ([0.0; MAX_INPUTS], [0.0; MAX_INPUTS]);
        let exact = solve_exact_inputs(&u_ref[..m], &rows, u_box, &mut ue[..m]);
        let sq = clarabel.solve(&u_ref[..m], &rows, u_box, &mut uc[..m]);
        match exact {
            Some(s) => {
                assert_eq!(s, QpStatus::Solved);
                assert_eq!(sq, QpStatus::Solved, "Clarabel finds no u at {x:?}");
                let d: f64 = (0..m).map(|j| (ue[j] - uc[j]).powi(2)).sum::<f64>().sqrt();
                assert!(d <= 1e-6, "exact {ue:?} vs Clarabel {uc:?} at {x:?}");
                let size: f64 = ue[..m].iter().map(|v| v.abs()).sum();
                assert!(rows.violation(&ue[..m]) <= 1e-9 * (1.0 + size));
                assert!(u_box.unwrap().contains(&ue[..m]));
                on_a_face += (ue[..m] != u_ref[..m]) as usize;
                compared += 1;
            }
            None => {
                assert_eq!(
                    sq,
                    QpStatus::Relaxed,
                    "exact found no u, Clarabel did at {x:?}"
                );
                relaxed += 1;
            }
        }
    }
    assert!(compared > 2500, "{compared} compared, {relaxed} relaxed");
    assert!(on_a_face > 200, "{on_a_face} of {compared} on a constraint");
}

/// Two inputs (turn rate and acceleration) in a box, two wind channels.
#[test]
fn exact_equals_clarabel_for_two_inputs() {
    let sc = model("unicycle_accel.toml");
    assert_eq!((sc.system.m(), sc.system.l()), (2, 2));
    exact_equals_clarabel(&sc, 17, |rng| {
        vec![
            rng.random_range(0.0..10.0),
            rng.random_range(0.0..12.0),
            rng.random_range(-3.2..3.2),
            rng.random_range(0.0..2.5),
        ]
    });
}

/// Four inputs (the robot team): positions anywhere in the field, speeds within the
/// limit.
#[test]
fn exact_equals_clarabel_for_four_inputs() {
    let sc = model("robot_team.toml");
    assert_eq!((sc.system.n(), sc.system.m(), sc.system.l()), (8, 4, 2));
    exact_equals_clarabel(&sc, 18, |rng| {
        let mut x = vec![0.0; 8];
        for robot in 0..2 {
            let (speed, dir) = (
                rng.random_range(0.0..1.0f64),
                rng.random_range(-3.2..3.2f64),
            );
            x[4 * robot] = rng.random_range(0.0..10.0);
            x[4 * robot + 1] = rng.random_range(0.0..10.0);
            x[4 * robot + 2] = speed * dir.cos();
            x[4 * robot + 3] = speed * dir.sin();
        }
        x
    });
}

/// The robust expert with two inputs keeps the vehicle out of every obstacle and
/// reaches the goal, under every disturbance of `W`. (Reaching needs the scenario's
/// speed floor: without it the expert brakes through zero near an obstacle and
/// reverses away from the goal until the horizon, safely.)
#[test]
fn the_two_input_expert_is_safe_under_every_disturbance() {
    for d in ["worst", "random", "constant:0.1,-0.1", "constant:-0.1,0.1"] {
        let s = expert_episodes("unicycle_accel.toml", PolicyKind::Exact, d, 60, 5);
        assert_eq!(s.collisions, 0, "{d}: {s:?}");
        assert!(s.min_h >= 0.0, "{d}: {s:?}");
        assert!(s.reached >= 57, "{d}: {s:?}");
    }
}

/// Adaptive cruise control (`config/acc.toml`): the robust expert keeps the gap under
/// every disturbance of the lead car's speed; the nominal HOCBF, which ignores it, does
/// not under the adversary.
#[test]
fn acc_keeps_its_gap_only_when_robust() {
    let run_with = |kind, d: &str| expert_episodes("acc.toml", kind, d, 100, 2);
    for d in ["worst", "random", "constant:-1", "constant:1"] {
        let s = run_with(PolicyKind::Exact, d);
        assert_eq!(s.collisions, 0, "{d}: {s:?}");
        assert!(s.min_h > 0.0, "{d}: {s:?}");
    }
    assert!(run_with(PolicyKind::NominalQp, "worst").collisions > 50);
}
