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
    let certificate = certificate
        .filter(|_| kind == PolicyKind::Certified)
        .map(|path| read_certificate(std::path::Path::new(path)))
        .transpose()?;
    Ok(build_policy(
        kind,
        model,
        mlp,
        certificate,
        beta,
        label_margin,
    )?)
}

/// A certificate file (`cbfd certify --out DIR` writes `DIR/certificate.safetensors`),
/// parsed and validated; an error names the file.
pub fn read_certificate(path: &std::path::Path) -> anyhow::Result<Arc<Certificate>> {
    let named =
        |e: &dyn std::fmt::Display| anyhow::anyhow!("certificate `{}`: {e}", path.display());
    let bytes = std::fs::read(path).map_err(|e| named(&e))?;
    Ok(Arc::new(
        Certificate::from_safetensors(&bytes).map_err(|e| named(&e))?,
    ))
}
