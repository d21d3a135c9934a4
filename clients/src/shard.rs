//! `--shard K/N` and `cbfd merge`: a run split into `N` processes (or cluster tasks).
//! Shard `K` writes `shard-K-of-N.json`; the merge checks that the shards are one run,
//! all of it, once each, and gives the unsharded run's result, bit for bit.
//! - `simulate`, `evaluate`: the episodes whose global index is `K` mod `N`, as
//!   tallies (integers and a minimum: see [`cbfd_core::simulate::Tally`]);
//! - `falsify`: the islands of the search whose index is `K` mod `N`
//!   ([`cbfd_core::falsify::falsify_islands`]);
//! - `certify`: the parts of the region whose index is `K` mod `N`
//!   ([`cbfd_core::certify::certify_parts`]).

use crate::files::write_atomic;
use anyhow::{bail, Context};
use cbfd_core::certify::{CertifyPart, CertifyReport};
use cbfd_core::falsify::FalsifyReport;
use cbfd_core::matrix::Matrix;
use cbfd_core::shard::Shard;
use cbfd_core::simulate::{Summary, Tally};
use cbfd_core::Scenario;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The environment variables `--shard auto/N` reads, in order: a Kubernetes Indexed
/// Job's and a Slurm array task's index.
pub const INDEX_VARIABLES: [&str; 2] = ["JOB_COMPLETION_INDEX", "SLURM_ARRAY_TASK_ID"];

/// Parses `K/N`, or `auto/N` (`K` from [`INDEX_VARIABLES`]).
pub fn parse(s: &str) -> Result<Shard, String> {
    parse_with(s, |name| std::env::var(name).ok())
}

/// [`parse`] with the environment given (for tests).
pub fn parse_with(s: &str, env: impl Fn(&str) -> Option<String>) -> Result<Shard, String> {
    let (k, n) = s
        .split_once('/')
        .ok_or_else(|| format!("expected K/N or auto/N, got `{s}`"))?;
    let count: usize = n
        .trim()
        .parse()
        .map_err(|_| format!("N must be a whole number, got `{n}`"))?;
    if count == 0 {
        return Err("N must be >= 1".into());
    }
    let (index, from) = if k.trim() == "auto" {
        let (name, value) = INDEX_VARIABLES
            .iter()
            .find_map(|name| env(name).map(|v| (*name, v)))
            .ok_or_else(|| format!("auto/N needs one of {} set", INDEX_VARIABLES.join(", ")))?;
        let index = value
            .trim()
            .parse()
            .map_err(|_| format!("{name}={value} is not a whole number"))?;
        (index, format!(" (from {name})"))
    } else {
        let index = k
            .trim()
            .parse()
            .map_err(|_| format!("K must be a whole number or `auto`, got `{k}`"))?;
        (index, String::new())
    };
    if index >= count {
        return Err(format!("shard {index}{from} is not below N = {count}"));
    }
    Ok(Shard { index, count })
}

/// What every shard of one run has in common; a merge refuses shards that differ in
/// any of it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunId {
    /// `simulate` or `evaluate`.
    pub command: String,
    /// The version of cbfd that ran it.
    pub version: String,
    pub scenario: String,
    /// FNV-1a of the scenario file's bytes.
    pub config_digest: String,
    /// FNV-1a of the weights file's bytes, when one was given.
    pub weights_digest: Option<String>,
    pub episodes: usize,
    pub seed: u64,
    pub dt: f64,
    /// The cells, `(policy, disturbance)`, in the run's order.
    pub cells: Vec<(String, String)>,
    /// The command's other settings, as text (falsify, certify).
    #[serde(default)]
    pub settings: String,
    /// The islands (falsify) or parts (certify) the run is made of.
    #[serde(default)]
    pub parts: usize,
    /// The findings (falsify's elites) or witnesses (certify) its report keeps.
    #[serde(default)]
    pub kept: usize,
    /// The files as given to the command (not compared: digests are).
    #[serde(default)]
    pub config_path: String,
    #[serde(default)]
    pub weights_path: Option<String>,
}

impl RunId {
    /// The identity of a run of `command` over these files.
    pub fn new(
        command: &str,
        config: &Path,
        scenario: &Scenario,
        weights: Option<&Path>,
        episodes: usize,
        seed: u64,
    ) -> anyhow::Result<RunId> {
        Ok(RunId {
            command: command.to_string(),
            version: env!("CARGO_PKG_VERSION").to_string(),
            scenario: scenario.model.name.clone(),
            config_digest: digest_file(config)?,
            weights_digest: weights.map(digest_file).transpose()?,
            episodes,
            seed,
            dt: scenario.model.dt,
            cells: Vec::new(),
            settings: String::new(),
            parts: 0,
            kept: 0,
            config_path: config.display().to_string(),
            weights_path: weights.map(|w| w.display().to_string()),
        })
    }
}

/// One shard's result.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Partial {
    pub run: RunId,
    pub shard: Shard,
    /// `simulate`, `evaluate`: one per cell of `run.cells`.
    #[serde(default)]
    pub tallies: Vec<Tally>,
    /// `falsify`: the shard's islands, with their indices.
    #[serde(default)]
    pub islands: Vec<(usize, FalsifyReport)>,
    /// `certify`: the shard's parts, with their indices.
    #[serde(default)]
    pub parts: Vec<(usize, CertifyPart)>,
}

impl Partial {
    /// A shard of `run` with nothing in it yet.
    pub fn new(run: RunId, shard: Shard) -> Partial {
        Partial {
            run,
            shard,
            tallies: Vec::new(),
            islands: Vec::new(),
            parts: Vec::new(),
        }
    }

    /// Writes `shard-K-of-N.json` into `dir`; returns its path.
    pub fn write(&self, dir: &Path) -> anyhow::Result<PathBuf> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(format!(
            "shard-{}-of-{}.json",
            self.shard.index, self.shard.count
        ));
        // Compact: a certificate's shard holds every leaf box.
        write_atomic(&path, serde_json::to_string(self)?.as_bytes())?;
        Ok(path)
    }
}

/// What a merge gives: the unsharded command's result.
pub enum Merged {
    /// `simulate`, `evaluate`: one summary per cell.
    Cells(Vec<Summary>),
    Falsify(FalsifyReport),
    Certify(CertifyReport),
}

/// FNV-1a of a file's bytes, as hex.
pub fn digest_file(path: &Path) -> anyhow::Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    Ok(format!("{h:016x}"))
}

/// What a sharded run is: its command, files and cells.
pub struct Run<'a> {
    pub command: &'a str,
    pub config: &'a Path,
    pub weights_path: Option<&'a Path>,
    pub matrix: Matrix<'a>,
}

impl Run<'_> {
    fn id(&self) -> anyhow::Result<RunId> {
        let m = &self.matrix;
        let mut id = RunId::new(
            self.command,
            self.config,
            m.scenario,
            self.weights_path,
            m.episodes,
            m.seed,
        )?;
        id.cells = m
            .cells()
            .map(|(p, d)| (p.as_str().to_string(), d.to_string()))
            .collect();
        Ok(id)
    }

    /// Runs this shard's episodes of every cell and writes `shard-K-of-N.json` into
    /// `dir`; returns its path.
    pub fn run_shard(&self, shard: Shard, dir: &Path) -> anyhow::Result<PathBuf> {
        let id = self.id()?;
        let tallies = self.matrix.tallies(shard, |_, _, _, _| Ok(()))?;
        Partial {
            tallies,
            ..Partial::new(id, shard)
        }
        .write(dir)
    }
}

/// The shard files among `paths`: a folder stands for its `shard-*.json`.
fn shard_files(paths: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    f.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("shard-") && n.ends_with(".json"))
                })
                .collect();
            if found.is_empty() {
                bail!("{}: no shard-*.json in this folder", p.display());
            }
            found.sort();
            files.extend(found);
        } else {
            files.push(p.clone());
        }
    }
    Ok(files)
}

/// Reads the shards, checks that they are every shard of one run once, and merges
/// them: the run's identity and its result.
pub fn merge(paths: &[PathBuf]) -> anyhow::Result<(RunId, Merged)> {
    let files = shard_files(paths)?;
    let mut shards: Vec<(PathBuf, Partial)> = Vec::with_capacity(files.len());
    for f in files {
        let bytes = std::fs::read(&f).with_context(|| format!("reading {}", f.display()))?;
        let p: Partial = serde_json::from_slice(&bytes)
            .with_context(|| format!("{}: not a cbfd shard result", f.display()))?;
        let tallied = matches!(p.run.command.as_str(), "simulate" | "evaluate");
        if tallied && p.tallies.len() != p.run.cells.len() {
            bail!(
                "{}: {} tallies for {} cells",
                f.display(),
                p.tallies.len(),
                p.run.cells.len()
            );
        }
        shards.push((f, p));
    }
    let Some((first_path, first)) = shards.first() else {
        bail!("no shard files given");
    };
    let count = first.shard.count;
    let mut seen: Vec<Option<&PathBuf>> = vec![None; count];
    for (path, p) in &shards {
        if let Some(field) = differing_field(&first.run, &p.run) {
            bail!(
                "{} is not a shard of the run of {}: its {field} differs",
                path.display(),
                first_path.display()
            );
        }
        if p.shard.count != count {
            bail!(
                "{} is shard {}/{}, but {} is one of {count}",
                path.display(),
                p.shard.index,
                p.shard.count,
                first_path.display()
            );
        }
        let slot = seen
            .get_mut(p.shard.index)
            .with_context(|| format!("{}: shard index out of range", path.display()))?;
        if let Some(other) = slot {
            bail!(
                "shard {}/{count} is given twice: {} and {}",
                p.shard.index,
                other.display(),
                path.display()
            );
        }
        *slot = Some(path);
    }
    let missing: Vec<String> = (0..count)
        .filter(|k| seen[*k].is_none())
        .map(|k| format!("{k}/{count}"))
        .collect();
    if !missing.is_empty() {
        bail!("missing shard {} of the run", missing.join(", "));
    }
    let run = first.run.clone();
    let indices = |of: &dyn Fn(&Partial) -> Vec<usize>| -> anyhow::Result<()> {
        let mut all: Vec<usize> = shards.iter().flat_map(|(_, p)| of(p)).collect();
        all.sort_unstable();
        if all != (0..run.parts).collect::<Vec<_>>() {
            bail!(
                "the shards hold parts {all:?} of the run's {}: not each once",
                run.parts
            );
        }
        Ok(())
    };
    let merged = match run.command.as_str() {
        "falsify" => {
            indices(&|p| p.islands.iter().map(|(i, _)| *i).collect())?;
            let islands: Vec<(usize, FalsifyReport)> = shards
                .iter()
                .flat_map(|(_, p)| p.islands.iter().cloned())
                .collect();
            Merged::Falsify(FalsifyReport::merge(&islands, run.kept))
        }
        "certify" => {
            indices(&|p| p.parts.iter().map(|(i, _)| *i).collect())?;
            let parts: Vec<(usize, CertifyPart)> = shards
                .iter()
                .flat_map(|(_, p)| p.parts.iter().cloned())
                .collect();
            // Compute time over all parts (they may have run on as many hosts).
            let seconds = parts.iter().map(|(_, p)| p.seconds).sum();
            Merged::Certify(CertifyReport::from_parts(&parts, run.kept, seconds))
        }
        _ => Merged::Cells(
            run.cells
                .iter()
                .enumerate()
                .map(|(c, (policy, disturbance))| {
                    let mut t = Tally::default();
                    for (_, p) in &shards {
                        t.merge(&p.tallies[c]);
                    }
                    Summary::from_tally(policy, disturbance, run.seed, run.dt, &t)
                })
                .collect(),
        ),
    };
    Ok((run, merged))
}

/// The first field in which two runs differ, by name.
fn differing_field(a: &RunId, b: &RunId) -> Option<&'static str> {
    [
        ("command", a.command == b.command),
        ("version", a.version == b.version),
        ("scenario", a.scenario == b.scenario),
        ("config (config_digest)", a.config_digest == b.config_digest),
        (
            "weights (weights_digest)",
            a.weights_digest == b.weights_digest,
        ),
        ("episodes", a.episodes == b.episodes),
        ("seed", a.seed == b.seed),
        ("dt", a.dt.to_bits() == b.dt.to_bits()),
        ("cells (policies x disturbances)", a.cells == b.cells),
        ("settings", a.settings == b.settings),
        ("parts (islands, parts)", a.parts == b.parts),
        ("kept (elites, witnesses)", a.kept == b.kept),
    ]
    .into_iter()
    .find(|(_, same)| !same)
    .map(|(name, _)| name)
}
