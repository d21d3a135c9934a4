//! Building a controller's policy. The NN policies read their weights file here (the
//! only I/O they need); every check is `cbfd_core::nn`'s.

use cbfd_core::certify::Certificate;
use cbfd_core::nn::{build_policy, Mlp};
use cbfd_core::policy::{Policy, PolicyKind};
use cbfd_core::Model;
use std::sync::Arc;

/// The factory the controller uses at start and on every swap command. A file that
/// is unreadable, corrupt, truncated or of another model is refused; the caller
/// keeps its previous policy. `mix` labels with the model grown by `label_margin`.
/// `certified` reads the network's certificate from `certificate` (what
/// `cbfd certify` writes as `certificate.safetensors`), and refuses one of other
/// weights.
pub fn build(
    kind: PolicyKind,
    model: Arc<Model>,
    weights: Option<&str>,
    certificate: Option<&str>,
    beta: f64,
    label_margin: f64,
) -> anyhow::Result<Box<dyn Policy>> {
    let read = |what: &str, path: &str| {
        std::fs::read(path).map_err(|e| anyhow::anyhow!("{what} `{path}`: {e}"))
    };
    let mlp = match weights {
        Some(path) => {
            let mlp = Mlp::from_safetensors(&read("weights", path)?)
                .map_err(|e| anyhow::anyhow!("weights `{path}`: {e}"))?;
            Some(Arc::new(mlp))
        }
        None => None,
    };
    // Only `certified` reads it: a swap to another policy needs no certificate.
    let certificate = match certificate.filter(|_| kind == PolicyKind::Certified) {
        Some(path) => {
            let c = Certificate::from_safetensors(&read("certificate", path)?)
                .map_err(|e| anyhow::anyhow!("certificate `{path}`: {e}"))?;
            Some(Arc::new(c))
        }
        None => None,
    };
    Ok(build_policy(
        kind,
        model,
        mlp,
        certificate,
        beta,
        label_margin,
    )?)
}
