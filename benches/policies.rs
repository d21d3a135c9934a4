//! Criterion benches of the policies' compute cost (constraint build included) and
//! of the raw iceoryx2 round trip through a controller process.
//!
//! `cargo bench --bench policies`; the NN is benched when `CBFD_WEIGHTS` names a
//! weights file (e.g. `runs/demo-*/dagger/best.safetensors`).

use cbfd_core::limits::*;
use cbfd_core::nn::Mlp;
use cbfd_core::policy::build_policy;
use cbfd_core::policy::PolicyKind;
use cbfd_core::{Model, Scenario};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use std::sync::Arc;

fn scenario(name: &str) -> Arc<Model> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("config/{name}.toml"));
    Scenario::from_file(&p).expect("the shipped scenario").model
}

/// Every policy on every shipped scenario, per state, rows included.
fn policies(c: &mut Criterion) {
    // What the figures below depend on, as `cbfd bench` prints it.
    let m = cbfd_clients::bench::machine();
    eprintln!(
        "CPU {}; network kernel {} ({} lanes, no FMA); timer overhead {} ns (not in criterion's figures)",
        m["cpu"].as_str().unwrap_or("?"),
        m["nn_kernel"].as_str().unwrap_or("?"),
        m["nn_lanes"].as_str().unwrap_or("?"),
        cbfd_clients::bench::timer_overhead()
    );
    let mlp: Option<Arc<Mlp>> = std::env::var("CBFD_WEIGHTS").ok().and_then(|p| {
        let bytes = std::fs::read(p).ok()?;
        Mlp::from_safetensors(&bytes).ok().map(Arc::new)
    });
    for name in [
        "water_vehicle",
        "water_vehicle_expr",
        "unicycle_accel",
        "acc",
        "robot_team",
    ] {
        let sc = scenario(name);
        let states = sc.sample_initial_states(256, 5);
        let mut group = c.benchmark_group(format!("policy/{name}"));
        for kind in [
            PolicyKind::Exact,
            PolicyKind::Qp,
            PolicyKind::Nn,
            PolicyKind::Shielded,
        ] {
            // The network is benched on the scenario it was trained for.
            let fits = mlp.as_ref().is_some_and(|m| m.check_against(&sc).is_ok());
            if kind.needs_weights() && !fits {
                continue;
            }
            let weights = mlp.clone().filter(|_| kind.needs_weights());
            let mut p = build_policy(kind, sc.clone(), weights, None, 1.0, 0.0).expect("policy");
            let (mut i, m) = (0, sc.system.m());
            group.bench_function(BenchmarkId::from_parameter(kind), |b| {
                b.iter(|| {
                    let mut u = [0.0; MAX_INPUTS];
                    i = (i + 1) % states.len();
                    p.control(std::hint::black_box(&states[i]), &mut u[..m]);
                    u
                })
            });
        }
        group.finish();
    }
}

/// The water vehicle's exact expert written out by hand for this one scenario (the
/// reference the general path is measured against): five circle rows of relative
/// degree 2 with `v = 1`, `k = (2, 2)`, `M = (1, 1, 0)`, `W = [-0.1, 0.1]`, and the
/// heading reference, as the paper prints them. `P(w) = 4 w^2 + c w` with
/// `c = 4 (cos + sin) + 8 (dx + dy)` is minimized at `w = clamp(-c / 8, W)`.
fn water_vehicle_by_hand(x: &[f64]) -> f64 {
    const OBSTACLES: [(f64, f64, f64); 5] = [
        (4.0, 2.5, 0.7),
        (5.0, 6.5, 0.5),
        (7.0, 4.75, 0.4),
        (2.5, 5.0, 0.3),
        (7.5, 2.5, 0.5),
    ];
    let (s, c) = x[2].sin_cos();
    let mut heading = (1.0 - x[1]).atan2(1.0 - x[0]) - x[2];
    heading =
        (heading + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    let u_ref = heading;
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    for (p1, p2, r) in OBSTACLES {
        let (dx, dy) = (x[0] - p1, x[1] - p2);
        let h = dx * dx + dy * dy - r;
        let lf = 2.0 * (dx * c + dy * s);
        let a = 2.0 * (dy * c - dx * s);
        let psi = 2.0 + 4.0 * lf + 4.0 * h;
        let cw = 4.0 * (c + s) + 8.0 * (dx + dy);
        let w = (-cw / 8.0).clamp(-0.1, 0.1);
        let b = -(psi + 4.0 * w * w + cw * w);
        if a > 1e-12 {
            lo = lo.max(b / a);
        } else if a < -1e-12 {
            hi = hi.min(b / a);
        }
    }
    u_ref.clamp(lo, hi.max(lo))
}

/// `exact` on the water vehicle beside [`water_vehicle_by_hand`], on the same states
/// of `X0` where the rows admit a control (checked equal first).
fn exact_against_by_hand(c: &mut Criterion) {
    let sc = scenario("water_vehicle");
    let states = sc.sample_initial_states(256, 5);
    let mut exact =
        build_policy(PolicyKind::Exact, sc.clone(), None, None, 1.0, 0.0).expect("exact");
    // Where the rows admit no `u` the expert solves the relaxed problem, which the
    // reference does not: both are timed where the rows admit one.
    let states: Vec<Vec<f64>> = states
        .into_iter()
        .filter(|x| exact.control(x, &mut [0.0]).status == cbfd_core::qp::QpStatus::Solved)
        .collect();
    assert!(states.len() > 200, "{} feasible states", states.len());
    for x in &states {
        let mut u = [0.0];
        exact.control(x, &mut u);
        let by_hand = water_vehicle_by_hand(x);
        assert!(
            (u[0] - by_hand).abs() <= 1e-9 * (1.0 + by_hand.abs()),
            "the reference disagrees at {x:?}: {} against {by_hand}",
            u[0]
        );
    }
    let mut group = c.benchmark_group("exact_vs_by_hand/water_vehicle");
    let mut i = 0;
    group.bench_function("exact", |b| {
        b.iter(|| {
            let mut u = [0.0];
            i = (i + 1) % states.len();
            exact.control(std::hint::black_box(&states[i]), &mut u);
            u
        })
    });
    group.bench_function("by_hand", |b| {
        b.iter(|| {
            i = (i + 1) % states.len();
            water_vehicle_by_hand(std::hint::black_box(&states[i]))
        })
    });
    group.finish();
}

/// `shielded` against the shield that skips the check where the certificate proves
/// the network (`CBFD_WEIGHTS` a water-vehicle network; the certificate over `X0`,
/// 100 000 boxes, built before timing), on 256 states of `X0`.
fn certified_shield(c: &mut Criterion) {
    use cbfd_core::certificate::Certificate;
    use cbfd_core::certify::{certify, CertifySettings};
    use cbfd_core::policy::Policy;
    use cbfd_core::policy::ShieldedPolicy;
    let sc = scenario("water_vehicle");
    let Some(mlp) = std::env::var("CBFD_WEIGHTS").ok().and_then(|p| {
        let bytes = std::fs::read(p).ok()?;
        let m = Mlp::from_safetensors(&bytes).ok()?;
        m.check_against(&sc).is_ok().then(|| Arc::new(m))
    }) else {
        eprintln!("skipping the certified shield: CBFD_WEIGHTS names no water-vehicle network");
        return;
    };
    let settings = CertifySettings {
        max_boxes: 100_000,
        ..Default::default()
    };
    let report = certify(&sc, &mlp, &sc.initial, &settings).expect("certify");
    let cert = Arc::new(Certificate::new(&report, &sc, &mlp, 22));
    let states = sc.sample_initial_states(256, 5);
    let proven = states.iter().filter(|x| cert.verified(x)).count();
    eprintln!(
        "certificate: {:.1}% of X0's safe volume verified, {proven} of 256 bench states proven",
        100.0 * report.verified
    );
    let mut group = c.benchmark_group("shield");
    for (name, with) in [("shielded", false), ("shielded_certified", true)] {
        let mut p = ShieldedPolicy::new(mlp.clone(), sc.clone());
        if with {
            p = p.with_certificate(cert.clone()).expect("the held step");
        }
        let mut i = 0;
        group.bench_function(name, |b| {
            b.iter(|| {
                let mut u = [0.0];
                i = (i + 1) % states.len();
                p.control(std::hint::black_box(&states[i]), &mut u);
                u
            })
        });
    }
    group.finish();
}

/// The exact solver alone for two inputs and ten rows, in the box `U` of
/// `unicycle_accel`: 256 random problems, each strictly feasible at `u = 0`, with
/// `u_ref` anywhere in `[-3, 3]^2`, so that zero, one or two constraints are active.
fn exact_two_inputs_ten_rows(c: &mut Criterion) {
    use cbfd_core::barrier::{Constraint, RowSet};
    use cbfd_core::qp::solve_exact_inputs;
    use cbfd_core::system::BoxSet;
    use rand::rngs::Xoshiro256PlusPlus;
    use rand::{RngExt, SeedableRng};
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(10);
    let u_box = BoxSet::new(&[-4.0, -2.0], &[4.0, 2.0]);
    let problems: Vec<([f64; 2], RowSet)> = (0..256)
        .map(|_| {
            let mut set = RowSet {
                len: 10,
                rows: [Constraint::default(); MAX_BARRIERS],
            };
            for row in &mut set.rows[..10] {
                let t: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                row.a[0] = t.cos();
                row.a[1] = t.sin();
                row.b = -rng.random_range(0.2..2.0);
            }
            let u_ref = [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0)];
            (u_ref, set)
        })
        .collect();
    let mut i = 0;
    c.bench_function("exact_solver/m2_rows10", |b| {
        b.iter(|| {
            i = (i + 1) % problems.len();
            let (u_ref, rows) = &problems[i];
            let mut u = [0.0; 2];
            let status =
                solve_exact_inputs(u_ref, std::hint::black_box(rows), Some(&u_box), &mut u);
            (status, u)
        })
    });
}

/// The controller this bench started, stopped by its pid (and its domain cleaned) when
/// the bench ends, panics included.
struct BenchController {
    child: std::process::Child,
    inst: cbfd_daemon::services::Instance,
}

impl Drop for BenchController {
    fn drop(&mut self) {
        cbfd_daemon::children::terminate(&mut [&mut self.child], std::time::Duration::from_secs(2));
        self.inst.remove_stale_resources();
    }
}

fn ipc_round_trip(c: &mut Criterion) {
    use cbfd_daemon::services::{self, ControllerPorts, Instance};
    use cbfd_daemon::wire::{now_ns, StateMsg};
    let name = format!("crit{}", std::process::id());
    // The binary of this very build (a fixed path may hold a stale one).
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_cbfd"))
        .args([
            "controller",
            "--config",
            "config/water_vehicle.toml",
            "--instance",
            &name,
            "--policy",
            "exact",
            "--spin",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("controller");
    let controller = BenchController {
        child,
        inst: Instance::new(&name).unwrap(),
    };
    let inst = &controller.inst;
    let node = inst.node("criterion").unwrap();
    let ports = ControllerPorts::open(inst, &node).unwrap();
    let x = [8.5, 8.0, 0.3];
    let mut seq = 0u64;
    let mut ask = |wait_ms: u64| -> bool {
        seq += 1;
        services::send(&ports.state, StateMsg::new(9, seq, 0, &x)).unwrap();
        // Spinning: the controller spins too.
        ports
            .await_reply(9, seq, now_ns() + wait_ms * 1_000_000, true)
            .is_some()
    };
    let t0 = std::time::Instant::now();
    while !ask(50) {
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(15),
            "the bench controller did not answer"
        );
    }
    c.bench_function("ipc_round_trip/exact_spin", |b| b.iter(|| ask(1000)));
    drop(ports);
    drop(node);
}

criterion_group!(
    benches,
    policies,
    exact_against_by_hand,
    exact_two_inputs_ten_rows,
    certified_shield,
    ipc_round_trip
);
criterion_main!(benches);
