//! `cbfd eval`: the robust HOCBF constraint terms at one state, as JSON.

use cbfd_core::limits::*;
use cbfd_core::policy::{ExpertKind, ExpertPolicy, Policy};
use cbfd_core::Scenario;
use serde_json::{json, Value};
use std::sync::Arc;

/// The `cbfd eval` object: `psi_m = lg_lf_h . u + psi_x + p_at_w` at `w`.
pub fn eval(scenario: &Arc<Scenario>, x: &[f64], w: Option<&[f64]>) -> anyhow::Result<Value> {
    scenario.check_state("--state", x)?;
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
    scenario.reference.control(x, &mut u_ref);
    let mut expert = ExpertPolicy::new(scenario.clone(), ExpertKind::Qp)?;
    let mut u = [0.0; MAX_INPUTS];
    let control = expert.control(x, &mut u[..m]);
    let at = sys.at(x);
    let barriers: Vec<Value> = scenario
        .barriers
        .iter()
        .map(|b| {
            let row = b.row(sys, &at, x);
            let (w_opt, p_opt) = row.worst_case(&sys.w_box);
            json!({
                "name": b.name,
                "relative_degree": b.relative_degree,
                "h": row.h,
                "psi": row.psi_series(&w_at[..l]),
                "lg_lf_h": &row.lg_lf_h[..m],
                "psi_x": row.psi_x,
                "p_at_w": row.p(&w_at[..l]),
                "w_opt": &w_opt[..l],
                "p_opt": p_opt,
            })
        })
        .collect();
    Ok(json!({
        "state": x,
        "u_ref": &u_ref[..m],
        "status": control.status.as_str(),
        "u_qp": &u[..m],
        "barriers": barriers,
    }))
}
