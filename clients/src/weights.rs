//! Reading and writing weights files (the I/O around `cbfd_core::nn`): the daemon
//! reads them (so the Python module, which links no client, reads them too), the
//! clients write them.

use crate::files::write_atomic;
use cbfd_core::nn::Mlp;
use std::path::Path;

pub use cbfd_daemon::policies::{load_weights as load, load_weights_opt as load_opt};

pub fn save(path: &Path, mlp: &Mlp) -> anyhow::Result<()> {
    write_atomic(path, &mlp.to_safetensors()?)
}
