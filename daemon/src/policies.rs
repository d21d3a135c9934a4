//! Building a controller's policy. The NN policies read their weights file here (the
//! only I/O they need); every check is `cbfd_core::policy`'s.

use cbfd_core::certificate::Certificate;
use cbfd_core::nn::Mlp;
use cbfd_core::policy::build_policy;
use cbfd_core::policy::{Policy, PolicyKind};
use cbfd_core::Model;
use std::path::{Path, PathBuf};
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
    weights: Option<&Path>,
    certificate: Option<&Path>,
    beta: f64,
    label_margin: f64,
) -> anyhow::Result<Box<dyn Policy>> {
    let mlp = weights.map(read_weights).transpose()?.map(Arc::new);
    // Only `certified` reads it: a swap to another policy needs no certificate.
    let certificate = certificate
        .filter(|_| kind == PolicyKind::Certified)
        .map(read_certificate)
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

/// A weights file (what `cbfd dagger` writes), parsed and validated: the one reader
/// of weights files; an error names the file.
pub fn read_weights(path: &Path) -> anyhow::Result<Mlp> {
    let named = |e: &dyn std::fmt::Display| anyhow::anyhow!("weights `{}`: {e}", path.display());
    let bytes = std::fs::read(path).map_err(|e| named(&e))?;
    Mlp::from_safetensors(&bytes).map_err(|e| {
        if cbfd_core::torch::is_state_dict(&bytes) {
            named(&"a PyTorch state_dict, not cbfd weights: `cbfd import-torch` reads it")
        } else {
            named(&e)
        }
    })
}

/// A weights file, read ([`read_weights`]) and checked against `model`: the network
/// must be the one trained for this scenario.
pub fn load_weights(path: &Path, model: &Model) -> anyhow::Result<Arc<Mlp>> {
    let mlp = read_weights(path)?;
    mlp.check_against(model)
        .map_err(|e| anyhow::anyhow!("weights {}: {e}", path.display()))?;
    Ok(Arc::new(mlp))
}

/// [`load_weights`] for an optional path (the `--weights` of most commands).
pub fn load_weights_opt(path: Option<&Path>, model: &Model) -> anyhow::Result<Option<Arc<Mlp>>> {
    path.map(|p| load_weights(p, model)).transpose()
}

/// A certificate file (`cbfd certify --out DIR` writes `DIR/certificate.safetensors`),
/// parsed and validated; an error names the file.
pub fn read_certificate(path: &Path) -> anyhow::Result<Arc<Certificate>> {
    let named =
        |e: &dyn std::fmt::Display| anyhow::anyhow!("certificate `{}`: {e}", path.display());
    let bytes = std::fs::read(path).map_err(|e| named(&e))?;
    Ok(Arc::new(
        Certificate::from_safetensors(&bytes).map_err(|e| named(&e))?,
    ))
}

/// The controller's factory: [`build`] over `model`, with the certificate it was
/// started with (a swap names only the weights).
pub fn factory(
    model: Arc<Model>,
    certificate: Option<PathBuf>,
    label_margin: f64,
) -> impl Fn(PolicyKind, Option<&Path>, f64) -> anyhow::Result<Box<dyn Policy>> {
    move |kind, weights, beta| {
        build(
            kind,
            model.clone(),
            weights,
            certificate.as_deref(),
            beta,
            label_margin,
        )
    }
}
