//! The clients of cbfd: in-process tools over the math library (`eval`,
//! `simulate`) and the clients of the running daemon.

pub mod bench;
pub mod certify;
pub mod dagger;
pub mod demo;
pub mod eval;
pub mod evaluate;
pub mod falsify;
pub mod files;
pub mod map;
pub mod merge;
pub mod plots;
pub mod record;
pub mod shard;
pub mod simulate;
pub mod table;
pub mod train;
pub mod up;
pub mod weights;

/// Reads a scenario file; an error names the file.
pub fn load_scenario(path: &std::path::Path) -> anyhow::Result<cbfd_core::Scenario> {
    use anyhow::Context;
    cbfd_core::Scenario::from_file(path).with_context(|| format!("loading {}", path.display()))
}
