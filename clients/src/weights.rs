//! Reading and writing weights files (the I/O around `cbfd_core::nn`).

use crate::files::write_atomic;
use anyhow::Context;
use cbfd_core::nn::Mlp;
use cbfd_core::Model;
use std::path::Path;
use std::sync::Arc;

/// Loads a weights file (the daemon's reader) and checks it against the model.
pub fn load(path: &Path, sc: &Model) -> anyhow::Result<Arc<Mlp>> {
    let mlp = cbfd_daemon::policies::read_weights(path)?;
    mlp.check_against(sc)
        .with_context(|| format!("weights {}", path.display()))?;
    Ok(Arc::new(mlp))
}

/// [`load`] for an optional path (the `--weights` of most commands).
pub fn load_opt(path: Option<&Path>, sc: &Model) -> anyhow::Result<Option<Arc<Mlp>>> {
    path.map(|p| load(p, sc)).transpose()
}

pub fn save(path: &Path, mlp: &Mlp) -> anyhow::Result<()> {
    write_atomic(path, &mlp.to_safetensors()?)
}
