//! `cbfd eval`: the robust HOCBF constraint terms at one state, as JSON.

use anyhow::Context;
use cbfd_core::limits::*;
use cbfd_core::policy::{ExpertPolicy, PolicyKind};
use cbfd_core::qp::{admits_control, safe_window};
use cbfd_core::Model;
use serde_json::{json, Value};
use std::sync::Arc;

/// The `cbfd eval` object: `psi_m = lg_lf_h . u + psi_x + p_at_w` at `w`, and the
/// expert's QP (Clarabel's `u_qp` and the exact `u_exact`) for the nominal control
/// `u_ref` (default: the scenario's reference).
pub fn eval(
    scenario: &Arc<Model>,
    x: &[f64],
    w: Option<&[f64]>,
    nominal: Option<&[f64]>,
) -> anyhow::Result<Value> {
    scenario
        .check_state("state", x)
        .context("argument `--state`")?;
    let sys = &scenario.system;
    let (m, l) = (sys.m(), sys.l());
    let mut w_at = [0.0; MAX_DISTURBANCES];
    if let Some(w) = w {
        if w.len() != l {
            anyhow::bail!(
                "argument `--w`: expected {l} values (the disturbance dimension), got {}",
                w.len()
            );
        }
        if let Some(i) = w.iter().position(|v| !v.is_finite()) {
            anyhow::bail!("argument `--w`: entry {i} is not finite");
        }
        w_at[..l].copy_from_slice(w);
    }
    let mut u_ref = [0.0; MAX_INPUTS];
    match nominal {
        None => scenario.reference.control(x, &mut u_ref),
        Some(v) if v.len() != m => anyhow::bail!(
            "argument `--u-ref`: expected {m} values (the inputs), got {}",
            v.len()
        ),
        Some(v) => {
            if let Some(i) = v.iter().position(|u| !u.is_finite()) {
                anyhow::bail!("argument `--u-ref`: entry {i} is not finite");
            }
            u_ref[..m].copy_from_slice(v);
        }
    }
    let qp = ExpertPolicy::new(scenario.clone(), PolicyKind::Qp)?;
    let mut u = [0.0; MAX_INPUTS];
    let (status, _) = qp.solve(x, &u_ref[..m], &mut u[..m]);
    let exact = ExpertPolicy::new(scenario.clone(), PolicyKind::Exact)?;
    let mut u_exact = [0.0; MAX_INPUTS];
    let (exact_status, _) = exact.solve(x, &u_ref[..m], &mut u_exact[..m]);
    let rows = scenario.rows(x, true);
    let admits = admits_control(&rows, sys.u_box.as_ref(), m);
    let mut barriers: Vec<Value> = Vec::new();
    scenario.for_each_row(x, |i, row| {
        let b = &scenario.barriers[i];
        let (w_opt, p_opt) = row.worst_case(&sys.w_box);
        barriers.push(json!({
                "name": b.name,
                "relative_degree": b.relative_degree,
                "h": row.h,
                "psi": row.psi_series(&w_at[..l]),
                "lg_lf_h": &row.lg_lf_h[..m],
                "psi_x": row.psi_x,
                "p_at_w": row.p(&w_at[..l]),
                "w_opt": &w_opt[..l],
                "p_opt": p_opt,
                "rate_term": row.rate_term,
        }));
    });
    Ok(json!({
        "state": x,
        "u_ref": &u_ref[..m],
        "status": status.as_str(),
        "u_qp": &u[..m],
        "exact_status": exact_status.as_str(),
        "u_exact": &u_exact[..m],
        "admits_control": admits,
        // One input: the interval of controls in U that meet every robust row (an
        // infinite side is null); null when there is none.
        "safe_controls": (m == 1).then(|| safe_window(&rows, sys.u_box.as_ref())).flatten(),
        "barriers": barriers,
    }))
}

/// The [`eval`] object as a table for people: the expert's answer, then one row per
/// barrier.
pub fn table(v: &Value) -> String {
    let nums = |v: &Value| -> String {
        match v {
            Value::Array(a) => a.iter().map(num).collect::<Vec<_>>().join(", "),
            other => num(other),
        }
    };
    let mut out = format!(
        "state {}: u_ref {}, expert QP {} ({})\n\n",
        nums(&v["state"]),
        nums(&v["u_ref"]),
        nums(&v["u_qp"]),
        v["status"].as_str().unwrap_or("?"),
    );
    out += &match (&v["safe_controls"], v["admits_control"].as_bool()) {
        // JSON writes an infinite side as null.
        (Value::Array(w), _) => format!(
            "safe controls {}\n\n",
            window(
                w[0].as_f64().unwrap_or(f64::NEG_INFINITY),
                w[1].as_f64().unwrap_or(f64::INFINITY)
            )
        ),
        (_, Some(false)) => "no control in U meets every robust row\n\n".to_string(),
        _ => String::new(),
    };
    let rows: Vec<Vec<String>> = v["barriers"]
        .as_array()
        .map(|bs| {
            bs.iter()
                .map(|b| {
                    vec![
                        b["name"].as_str().unwrap_or("?").to_string(),
                        b["relative_degree"].to_string(),
                        num(&b["h"]),
                        nums(&b["psi"]),
                        nums(&b["lg_lf_h"]),
                        num(&b["psi_x"]),
                        num(&b["p_at_w"]),
                        nums(&b["w_opt"]),
                        num(&b["p_opt"]),
                    ]
                })
                .collect()
        })
        .unwrap_or_default();
    out += &crate::table::markdown(
        &[
            "barrier",
            "m",
            "h",
            "psi_0..psi_{m-1}",
            "Lg Lf^{m-1} h",
            "Psi(x)",
            "P(x, w)",
            "w_opt",
            "P(x, w_opt)",
        ],
        &rows,
    );
    out
}

/// A window of safe controls for people: `[lo, hi] (width w)`.
pub(crate) fn window(lo: f64, hi: f64) -> String {
    format!("[{lo:.6}, {hi:.6}] (width {:.6})", hi - lo)
}

fn num(v: &Value) -> String {
    v.as_f64()
        .map_or_else(|| v.to_string(), |x| format!("{x:.6}"))
}

/// `cbfd eval`: the terms at `x` (at `w`), with the network's control when `weights`
/// are given, printed as a table or JSON.
pub fn command(
    config: &std::path::Path,
    x: &[f64],
    w: Option<&[f64]>,
    u_ref: Option<&[f64]>,
    weights: Option<&std::path::Path>,
    json: bool,
) -> anyhow::Result<()> {
    let sc = crate::load_scenario(config)?;
    let mlp = crate::weights::load_opt(weights, &sc.model)?;
    let mut v = eval(&sc.model, x, w, u_ref)?;
    if let Some(mlp) = mlp {
        let mut u = vec![0.0; sc.model.system.m()];
        mlp.forward(x, &mut u);
        v["network_u"] = u.into();
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print!("{}", table(&v));
    }
    Ok(())
}
