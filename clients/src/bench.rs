//! `cbfd bench`: what each policy costs, measured side by side in one run.
//!
//! - compute: the policy called in this process (constraint build included), one
//!   timed call per state;
//! - round trip: this process as the client of a real controller process over
//!   iceoryx2, spinning and event-driven, beside the raw transport: the same services
//!   and payloads answered by a process that computes nothing ([`cbfd_daemon::echo`]).
//!
//! States come from closed-loop expert trajectories and from X0. Percentiles come
//! from HDR histograms; the timer's own cost is measured and reported.

use crate::files::write_atomic;
use crate::plots::LatencySeries;
use crate::table::markdown;
use anyhow::Context;
use cbfd_core::certificate::Certificate;
use cbfd_core::disturbance::Disturbance;
use cbfd_core::disturbance::DisturbanceSpec;
use cbfd_core::nn::Mlp;
use cbfd_core::policy::build_policy;
use cbfd_core::policy::{ExpertPolicy, PolicyKind};
use cbfd_core::shard::episode_seed;
use cbfd_core::simulate::run_episode;
use cbfd_core::Scenario;
use cbfd_daemon::children::{ChildSpec, CommonSpec, ControllerSpec};
use cbfd_daemon::services::{self, ControllerPorts, Instance};
use cbfd_daemon::wire::*;
use hdrhistogram::Histogram;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Arc;
use std::time::{Duration, Instant};

pub struct BenchOptions {
    pub config: PathBuf,
    pub weights: Option<PathBuf>,
    /// The network's certificate, for `certified`.
    pub certificate: Option<PathBuf>,
    pub policies: Vec<PolicyKind>,
    pub samples: usize,
    pub round_trip: bool,
    pub out: Option<PathBuf>,
}

/// Percentiles of one distribution, in ns.
pub fn percentiles(h: &Histogram<u64>) -> Value {
    json!({
        "p50": h.value_at_quantile(0.50),
        "p90": h.value_at_quantile(0.90),
        "p99": h.value_at_quantile(0.99),
        "p999": h.value_at_quantile(0.999),
        "max": h.max(),
        "n": h.len(),
    })
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("static bounds")
}

/// States from closed-loop expert rollouts (under `random`) and uniform X0 draws.
pub fn bench_states(scenario: &Scenario, count: usize, seed: u64) -> anyhow::Result<Vec<Vec<f64>>> {
    let sc = &scenario.model;
    let n = sc.system.n();
    let mut states = sc.sample_initial_states(count / 2, seed);
    let mut expert = ExpertPolicy::new(sc.clone(), PolicyKind::Exact)?;
    let mut i = 0;
    while states.len() < count {
        let x0 = sc
            .sample_initial_states(1, seed ^ (i as u64 + 77))
            .remove(0);
        let d = Disturbance::new(&DisturbanceSpec::Random, &sc.system, episode_seed(seed, i))?;
        let mut k = 0;
        let want = count - states.len();
        let mut traj = Vec::new();
        run_episode(sc, scenario.run.horizon, &mut expert, d, &x0, |r| {
            if k % 7 == 0 && traj.len() < want {
                traj.push(r.x[..n].to_vec());
            }
            k += 1;
        });
        states.extend(traj);
        i += 1;
    }
    Ok(states)
}

/// The host as the reports name it: the CPU, its cores, the OS kernel, and the
/// network kernel (`cargo bench` prints it too).
pub fn machine() -> Value {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_default();
    json!({
        "cpu": cpu,
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        "kernel": std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default().trim(),
        // The network kernel: the same rounding on every CPU, no fused multiply-add;
        // the lanes it ran in here.
        "nn_kernel": cbfd_core::nn::KERNEL,
        "nn_lanes": cbfd_core::nn::simd_lanes(),
        "fma": false,
    })
}

/// The compute-only distribution of one policy over `states`, `passes` times each.
pub fn compute(
    sc: &Scenario,
    policy: PolicyKind,
    mlp: Option<&Arc<Mlp>>,
    certificate: Option<&Arc<Certificate>>,
    states: &[Vec<f64>],
    passes: usize,
) -> anyhow::Result<(Histogram<u64>, Vec<u64>)> {
    let m = sc.model.system.m();
    let margin = sc.run.dagger.label_margin;
    let (mlp, certificate) = (mlp.cloned(), certificate.cloned());
    let mut p = build_policy(policy, sc.model.clone(), mlp, certificate, 1.0, margin)?;
    let mut u = [0.0; cbfd_core::limits::MAX_INPUTS];
    // Warm-up: caches, branch predictors, lazy allocations.
    for x in states.iter().take(200) {
        p.control(x, &mut u[..m]);
    }
    let mut h = histogram();
    let mut raw = Vec::with_capacity(states.len() * passes);
    for _ in 0..passes {
        for x in states {
            let t0 = now_ns();
            p.control(std::hint::black_box(x), &mut u[..m]);
            let dt = now_ns() - t0;
            std::hint::black_box(&u);
            h.saturating_record(dt.max(1));
            raw.push(dt);
        }
    }
    Ok((h, raw))
}

/// The cost of the timer itself (two back-to-back reads).
pub fn timer_overhead() -> u64 {
    let mut h = histogram();
    for _ in 0..20_000 {
        let a = now_ns();
        let b = now_ns();
        h.saturating_record((b - a).max(1));
    }
    h.value_at_quantile(0.5)
}

/// Who answers the bench's states.
#[derive(Clone, Copy)]
enum Responder {
    Controller(PolicyKind),
    /// The raw transport: [`cbfd_daemon::echo`].
    Raw,
}

/// Round trips through a responder process started here (and stopped by its pid).
fn round_trip(
    config: &Path,
    responder: Responder,
    weights: Option<&Path>,
    certificate: Option<&Path>,
    spin: bool,
    states: &[Vec<f64>],
) -> anyhow::Result<(Histogram<u64>, Vec<u64>)> {
    let name = format!(
        "bench{}{}",
        std::process::id(),
        if spin { "s" } else { "e" }
    );
    let inst = Instance::new(&name)?;
    let common = CommonSpec {
        config: config.to_path_buf(),
        instance: name.clone(),
    };
    let controller = match responder {
        Responder::Controller(policy) => ChildSpec::Controller(
            common,
            ControllerSpec {
                index: 0,
                policy,
                weights: weights.map(Path::to_path_buf),
                certificate: certificate
                    .filter(|_| policy == PolicyKind::Certified)
                    .map(Path::to_path_buf),
                spin,
                realtime: Default::default(),
            },
        ),
        Responder::Raw => ChildSpec::Echo(common, spin),
    };
    let mut child = controller
        .spawn(Stdio::null(), true)
        .context("starting a controller for the round-trip bench")?;
    let result = (|| -> anyhow::Result<(Histogram<u64>, Vec<u64>)> {
        let node = inst.node("bench")?;
        let ports = ControllerPorts::open(&inst, &node)?;
        let client = 3;
        let mut seq = 0;
        let mut ask = |x: &[f64], timeout: Duration| -> Option<u64> {
            seq += 1;
            let msg = StateMsg::new(client, seq, 0, x);
            let sent = msg.stamp_ns;
            services::send(&ports.state, msg).ok()?;
            let _ = ports.state_event.notify();
            // Waits as the plant does.
            ports.await_reply(client, seq, sent + timeout.as_nanos() as u64, spin)?;
            Some(now_ns() - sent)
        };
        // Ready when it answers.
        let t0 = Instant::now();
        while ask(&states[0], Duration::from_millis(50)).is_none() {
            if t0.elapsed() > Duration::from_secs(15) {
                anyhow::bail!("the bench controller did not answer");
            }
        }
        for x in states.iter().take(200) {
            ask(x, Duration::from_secs(1));
        }
        let mut h = histogram();
        let mut raw = Vec::new();
        for x in states {
            if let Some(dt) = ask(x, Duration::from_secs(1)) {
                h.saturating_record(dt.max(1));
                raw.push(dt);
            }
        }
        Ok((h, raw))
    })();
    cbfd_daemon::children::terminate(&mut [&mut child], Duration::from_secs(2));
    inst.remove_stale_resources();
    result
}

/// Runs the bench; returns the JSON report and the text table.
pub fn run(opts: &BenchOptions) -> anyhow::Result<(Value, String)> {
    let sc = Scenario::from_file(&opts.config)?;
    let mlp = crate::weights::load_opt(opts.weights.as_deref(), &sc.model)?;
    let certificate = opts
        .certificate
        .as_deref()
        .map(cbfd_daemon::policies::read_certificate)
        .transpose()
        .context("argument `--certificate`")?;
    // A policy that cannot run here is skipped, and says why.
    let skip = |p: PolicyKind| {
        if p.needs_weights() && mlp.is_none() {
            Some("no --weights")
        } else if p == PolicyKind::Certified && certificate.is_none() {
            Some("no --certificate")
        } else {
            None
        }
    };
    let states = bench_states(&sc, opts.samples.max(10), 42)?;
    let passes = 1;
    let overhead = timer_overhead();
    let mut compute_json = serde_json::Map::new();
    let mut rt_json = serde_json::Map::new();
    let mut rt_p50: std::collections::BTreeMap<String, u64> = Default::default();
    let mut rows = Vec::new();
    let mut cdf = Vec::new();
    let mut p50 = std::collections::HashMap::new();
    for &p in &opts.policies {
        if let Some(why) = skip(p) {
            eprintln!("[bench] {p}: skipped ({why})");
            continue;
        }
        let (h, raw) = compute(&sc, p, mlp.as_ref(), certificate.as_ref(), &states, passes)?;
        p50.insert(p, h.value_at_quantile(0.5));
        rows.push(row(&format!("{p} (compute)"), &h));
        compute_json.insert(p.to_string(), percentiles(&h));
        cdf.push(LatencySeries {
            policy: p.to_string(),
            mode: None,
            samples: raw,
        });
    }
    if opts.round_trip {
        let rt_states: Vec<Vec<f64>> = states
            .iter()
            .take(opts.samples.clamp(10, 20_000))
            .cloned()
            .collect();
        let responders = std::iter::once(("raw", Responder::Raw)).chain(
            opts.policies
                .iter()
                .filter(|p| skip(**p).is_none())
                .map(|p| (p.as_str(), Responder::Controller(*p))),
        );
        for (name, responder) in responders {
            for spin in [true, false] {
                let mode = if spin { "spin" } else { "event" };
                let (h, raw) = round_trip(
                    &opts.config,
                    responder,
                    opts.weights.as_deref(),
                    opts.certificate.as_deref(),
                    spin,
                    &rt_states,
                )?;
                let label = match responder {
                    Responder::Raw => format!("raw transport/{mode} (round trip)"),
                    Responder::Controller(_) => format!("{name}/{mode} (round trip)"),
                };
                rows.push(row(&label, &h));
                rt_p50.insert(format!("{name}/{mode}"), h.value_at_quantile(0.5));
                rt_json.insert(format!("{name}/{mode}"), percentiles(&h));
                cdf.push(LatencySeries {
                    policy: name.to_string(),
                    mode: Some(mode),
                    samples: raw,
                });
            }
        }
    }
    let over_raw = over_raw_p50(&rt_p50);
    let ratio = |a: PolicyKind, b: PolicyKind| -> Value {
        match (p50.get(&a), p50.get(&b)) {
            (Some(x), Some(y)) if *y > 0 => json!(*x as f64 / *y as f64),
            _ => Value::Null,
        }
    };
    let nn_macs = mlp.as_ref().map(|m| m.macs());
    // Where `certified` passes the network through: the bench's states it proves.
    let proven_share = certificate.as_ref().map(|c| {
        states.iter().filter(|x| c.verified(x)).count() as f64 / states.len().max(1) as f64
    });
    let report = json!({
        "certificate_proven_share": proven_share,
        "machine": machine(),
        "states": states.len(),
        "timer_overhead_ns": overhead,
        "compute_ns": compute_json,
        "round_trip_ns": rt_json,
        "round_trip_over_raw_p50": over_raw,
        "ratios_p50": {
            "qp_over_nn": ratio(PolicyKind::Qp, PolicyKind::Nn),
            "nn_over_exact": ratio(PolicyKind::Nn, PolicyKind::Exact),
            "qp_over_exact": ratio(PolicyKind::Qp, PolicyKind::Exact),
        },
        "nn_multiply_adds": nn_macs,
    });
    let text = text_report(&report, &rows);
    if let Some(dir) = &opts.out {
        write_atomic(
            &dir.join("bench.json"),
            serde_json::to_string_pretty(&report)?.as_bytes(),
        )?;
        write_atomic(&dir.join("bench.md"), text.as_bytes())?;
        crate::plots::latency_cdf(
            &dir.join("bench.png"),
            "cbfd: policy cost, compute and round trip",
            &cdf,
        )?;
    }
    Ok((report, text))
}

/// The report as text: the table, then the machine, the timer and the ratios.
fn text_report(report: &Value, rows: &[Vec<String>]) -> String {
    let mut text = markdown(
        &["measurement", "p50 [ns]", "p90", "p99", "p99.9", "max", "n"],
        rows,
    );
    let m = &report["machine"];
    text += &format!(
        "\nCPU {}; network kernel {} ({} lanes, no FMA: the same bits on every CPU)",
        m["cpu"].as_str().unwrap_or("?"),
        cbfd_core::nn::KERNEL,
        cbfd_core::nn::simd_lanes()
    );
    text += &format!(
        "\ntimer overhead (included above) {} ns; ratios of p50: qp/nn {}, nn/exact {}, qp/exact {}\n",
        report["timer_overhead_ns"],
        fmt_ratio(&report["ratios_p50"]["qp_over_nn"]),
        fmt_ratio(&report["ratios_p50"]["nn_over_exact"]),
        fmt_ratio(&report["ratios_p50"]["qp_over_exact"]),
    );
    if let Some(share) = report["certificate_proven_share"].as_f64() {
        text += &format!(
            "the certificate proves {:.1}% of the bench's states\n",
            100.0 * share
        );
    }
    if let Some(over_raw) = report["round_trip_over_raw_p50"]
        .as_object()
        .filter(|o| !o.is_empty())
    {
        let parts: Vec<String> = over_raw
            .iter()
            // Two decimals: the targets (1.3x, 1.5x) are that close.
            .map(|(k, v)| {
                format!(
                    "{k} {}",
                    v.as_f64().map_or("-".into(), |r| format!("{r:.2}x"))
                )
            })
            .collect();
        text += &format!(
            "round trip over the raw transport (p50): {}\n",
            parts.join(", ")
        );
    }
    text
}

/// Each round trip's p50 over the raw transport's, mode by mode.
fn over_raw_p50(
    rt_p50: &std::collections::BTreeMap<String, u64>,
) -> serde_json::Map<String, Value> {
    let mut over_raw = serde_json::Map::new();
    for (key, p50) in rt_p50 {
        let mode = key.rsplit('/').next().unwrap_or("");
        if let Some(base) = rt_p50.get(&format!("raw/{mode}")).filter(|b| **b > 0) {
            if !key.starts_with("raw/") {
                over_raw.insert(key.clone(), json!(*p50 as f64 / *base as f64));
            }
        }
    }
    over_raw
}

fn fmt_ratio(v: &Value) -> String {
    v.as_f64().map_or("-".into(), |r| format!("{r:.1}x"))
}

fn row(name: &str, h: &Histogram<u64>) -> Vec<String> {
    vec![
        name.to_string(),
        h.value_at_quantile(0.5).to_string(),
        h.value_at_quantile(0.9).to_string(),
        h.value_at_quantile(0.99).to_string(),
        h.value_at_quantile(0.999).to_string(),
        h.max().to_string(),
        h.len().to_string(),
    ]
}

/// `cbfd bench`: [`run`], printed as text or JSON.
pub fn command(opts: &BenchOptions, json: bool) -> anyhow::Result<()> {
    let (report, text) = run(opts)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{text}");
    }
    Ok(())
}
