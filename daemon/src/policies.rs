//! Building a controller's policy by name: the experts now; the NN policies load
//! their weights file here (the only I/O they need).

use cbfd_core::policy::{self, Policy};
use cbfd_core::Scenario;
use std::sync::Arc;

/// The factory the controller uses at start and on every swap command.
pub fn build(
    name: &str,
    scenario: Arc<Scenario>,
    weights: Option<&str>,
    _beta: f64,
) -> anyhow::Result<Box<dyn Policy>> {
    match name {
        "qp" | "exact" | "nominal-qp" => Ok(Box::new(policy::expert(name, scenario)?)),
        "nn" | "shielded" | "mix" => match weights {
            None => anyhow::bail!("policy `{name}` needs trained weights (--weights FILE): no weights given"),
            Some(w) => anyhow::bail!("policy `{name}`: cannot load `{w}`: NN policies are not available in this build"),
        },
        _ => anyhow::bail!(
            "argument `--policy`: unknown policy `{name}` (qp, exact, nominal-qp, nn, shielded, mix)"
        ),
    }
}
