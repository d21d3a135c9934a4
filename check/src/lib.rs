//! `cbfd check-certificate`: a second program that proves a certificate's claims
//! again, box by box, on a path of its own. It shares with the certifier only the
//! file formats (the leaves file, the weights, the scenario) and the scenario
//! loader with its symbolic derivation of the rows' pieces. Its arithmetic is its
//! own ([`enclosure`]): directed rounding by error-free transformations and the
//! `pxfm` library's elementary functions, not `cbfd_core::interval`. The network is
//! bounded by plain interval propagation that follows the `f32` kernel operation by
//! operation ([`network`]), not by the certifier's relaxations; the rows are run
//! by the interpreter, never the JIT ([`rows`]). A box it cannot prove whole is
//! split, by the certifier's rule, up to [`CheckSettings::split_depth`] times.
//!
//! Proven again: every verified box (each barrier clear, or its row at the network's
//! control at least its held-step margin), every best-control box (the same, or the
//! network's control the row's best in `U`), every cleared box (each barrier clear),
//! every box dropped outside the union set `K`, every proven-infeasible box (no
//! control of `U` meets the rows its layers ask); and that the boxes tile the region
//! ([`tiling`]). Falsified and undecided boxes are counted: they claim no proof.

pub mod enclosure;
pub mod network;
pub mod rows;
pub mod tiling;

use cbfd_core::leaves::{Claim, LeafRecord, LeavesHeader};
use cbfd_core::model::Model;
use cbfd_core::nn::Mlp;
use enclosure::Enclosure;
use rayon::prelude::*;
use rows::Rows;
use std::time::Instant;

/// Why a leaves file is not about this scenario and network.
#[derive(Debug, thiserror::Error)]
pub enum CheckError {
    #[error(transparent)]
    Format(#[from] cbfd_core::error::Error),
    #[error("the leaves are for scenario {file}, not this one ({here})")]
    Scenario { file: String, here: String },
    #[error("the leaves are for network {file}, not these weights ({here})")]
    Network { file: String, here: String },
    #[error("the leaves name barriers {file:?}, the scenario {here:?}")]
    Barriers {
        file: Vec<String>,
        here: Vec<String>,
    },
    #[error("the leaves' {what} is malformed: {why}")]
    Malformed { what: &'static str, why: String },
    #[error("the rows' expressions")]
    Symbolic(#[from] cbfd_core::symbolic::SymbolicError),
}

#[derive(Clone, Debug)]
pub struct CheckSettings {
    /// How many times a box may be halved to prove it (`2^depth` pieces at most).
    pub split_depth: u32,
    /// At most this many failures are listed in the report.
    pub max_listed: usize,
}

impl Default for CheckSettings {
    fn default() -> Self {
        CheckSettings {
            split_depth: 18,
            max_listed: 20,
        }
    }
}

/// A box whose claim was not proven again, and why.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Failure {
    /// Its line among the leaves (0: the first leaf after the header).
    pub leaf: usize,
    pub claim: Claim,
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    pub reason: String,
}

/// One claim's count.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ClaimCount {
    pub claim: Claim,
    pub listed: usize,
    /// Proven again (whole or in pieces); `None` for claims the checker does not prove.
    pub proven: Option<usize>,
    /// Of those, proven only in pieces.
    pub proven_split: Option<usize>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct CheckReport {
    pub scenario: String,
    pub hold: f64,
    pub leaves: usize,
    pub claims: Vec<ClaimCount>,
    /// Boxes claimed proven (every claim but falsified and undecided) that were not
    /// proven again.
    pub failed: usize,
    /// `None`: the boxes tile the region; else what is wrong.
    pub tiling_error: Option<String>,
    pub failures: Vec<Failure>,
    pub seconds: f64,
}

impl CheckReport {
    /// Every claim proven again, and the boxes tile the region.
    pub fn holds(&self) -> bool {
        self.failed == 0 && self.tiling_error.is_none()
    }
}

/// What a box came to.
enum Proof {
    Whole,
    Split,
    Failed(String),
}

struct Checker<'a> {
    model: &'a Model,
    mlp: &'a Mlp,
    rows: Rows<'a>,
    hold: f64,
    /// `U` as enclosures (`None`: unbounded).
    u_box: Option<Vec<Enclosure>>,
    width: Vec<f64>,
}

impl Checker<'_> {
    fn enclose(lo: &[f64], hi: &[f64]) -> Vec<Enclosure> {
        lo.iter()
            .zip(hi)
            .map(|(a, b)| Enclosure::new(*a, *b))
            .collect()
    }

    /// The network's control over the box, refused where it may be NaN.
    fn control(&self, x: &[Enclosure]) -> Result<Vec<Enclosure>, String> {
        let u = network::control(self.mlp, x);
        if u.iter().any(|e| e.nan) {
            return Err("the network's control may be NaN".into());
        }
        Ok(u)
    }

    /// Each barrier clear (`cleared`); or, where one is not, its row at the network's
    /// control at least its held-step margin (`verified`), or, failing that, the
    /// network's control the row's best in `U` over the box (`best_control`).
    fn prove_rows(&self, x: &[Enclosure], claim: Claim) -> Result<(), String> {
        let pieces = self.rows.pieces_centred(x);
        if pieces.iter().any(rows::Pieces::may_be_nan) {
            return Err("a row's piece may be NaN".into());
        }
        let mut network: Option<Vec<Enclosure>> = None;
        let mut network_u = || -> Result<Vec<Enclosure>, String> {
            if network.is_none() {
                network = Some(self.control(x)?);
            }
            Ok(network.clone().unwrap_or_default())
        };
        let u_any = match &self.u_box {
            Some(u) => u.clone(),
            None => network_u()?,
        };
        let reach = if self.hold > 0.0 {
            self.rows
                .held_states(x, &u_any, self.hold)
                .map(|e| self.rows.pieces(&e))
        } else {
            None
        };
        // The states of one hold under the network's control (for the margins).
        let mut held: Option<Option<Vec<Enclosure>>> = None;
        for (b, p) in pieces.iter().enumerate() {
            if self.rows.clear(b, p, reach.as_deref(), &u_any, self.hold) {
                continue;
            }
            let name = &self.model.barriers[b].name;
            if claim == Claim::Cleared {
                return Err(format!("barrier `{name}` is not clear"));
            }
            if !self.rows.structure_holds(b, p) {
                return Err(format!(
                    "barrier `{name}`: Lg h and L_g L_M h not proven zero"
                ));
            }
            let u = network_u()?;
            let margin = if self.hold > 0.0 {
                if held.is_none() {
                    held = Some(self.rows.held_states(x, &u, self.hold));
                }
                match held.as_ref().and_then(Option::as_ref) {
                    Some(e) => self.rows.margin(b, e, &u, self.hold),
                    None => f64::INFINITY,
                }
            } else {
                0.0
            };
            let row = self.rows.row(b, p, &u);
            let bound = Enclosure::point(row.lo).minus(Enclosure::point(margin));
            if row.nan || bound.nan || bound.lo.is_nan() || bound.lo < 0.0 {
                if claim == Claim::BestControl && margin.is_finite() && self.best_control(p, &u) {
                    continue;
                }
                return Err(format!(
                    "barrier `{name}`: row >= {:.3e}, held-step margin {margin:.3e}",
                    row.lo
                ));
            }
        }
        Ok(())
    }

    /// Whether the network's control is the row's best in `U` over the box: each input
    /// at the bound of `U` its coefficient's proven sign points to (a coefficient
    /// exactly zero leaves it free), so `a . pi(x) >= a . u` for every `u` in `U`.
    fn best_control(&self, p: &rows::Pieces, u: &[Enclosure]) -> bool {
        let Some(bounds) = &self.u_box else {
            return false;
        };
        u.iter().zip(&p.a).zip(bounds).all(|((u, a), b)| {
            if a.nan {
                false
            } else if a.lo > 0.0 {
                u.lo >= b.hi
            } else if a.hi < 0.0 {
                u.hi <= b.lo
            } else {
                a.is_zero()
            }
        })
    }

    /// No control in `U` meets the continuous-time rows that the box's layers ask
    /// (`asked`, less any barrier proven clear): one row whose largest value over `U`
    /// is below zero over the box, or, for one input, rows whose thresholds
    /// `u >= -d/a` and `u <= -d/a` leave no room in `U` at any state.
    fn prove_infeasible(&self, x: &[Enclosure], asked: &[bool]) -> Result<(), String> {
        let pieces = self.rows.pieces_centred(x);
        if pieces.iter().any(rows::Pieces::may_be_nan) {
            return Err("a row's piece may be NaN".into());
        }
        let m = self.model.system.m();
        let u: Vec<Enclosure> = match &self.u_box {
            Some(u) => u.clone(),
            None => vec![Enclosure::new(f64::NEG_INFINITY, f64::INFINITY); m],
        };
        let reach = if self.hold > 0.0 {
            self.rows
                .held_states(x, &u, self.hold)
                .map(|e| self.rows.pieces(&e))
        } else {
            None
        };
        let (mut at_least, mut at_most) = (u[0].lo, u[0].hi);
        for (b, p) in pieces.iter().enumerate() {
            if !asked.get(b).copied().unwrap_or(false)
                || self.rows.clear(b, p, reach.as_deref(), &u, self.hold)
            {
                continue;
            }
            let d = self.rows.drift(b, p);
            if d.nan {
                return Err("a row's drift may be NaN".into());
            }
            let mut best = Enclosure::point(d.hi);
            for (a, u) in p.a.iter().zip(&u) {
                best = best.plus(a.times(*u));
            }
            if !best.nan && best.hi < 0.0 {
                return Ok(());
            }
            if m == 1 {
                let threshold = d.negated().divided_by(p.a[0]);
                if threshold.nan {
                    continue;
                }
                if p.a[0].lo > 0.0 {
                    at_least = at_least.max(threshold.lo);
                } else if p.a[0].hi < 0.0 {
                    at_most = at_most.min(threshold.hi);
                }
            }
        }
        if m == 1 && at_least > at_most {
            Ok(())
        } else {
            Err("some control of U may meet the rows somewhere in the box".into())
        }
    }

    fn prove_outside(&self, x: &[Enclosure]) -> Result<(), String> {
        let pieces = self.rows.pieces_centred(x);
        if pieces
            .iter()
            .enumerate()
            .any(|(b, p)| self.rows.outside(b, p))
        {
            Ok(())
        } else {
            Err("not proven outside K: no barrier has h < 0 or max_W psi_1 < 0 over it".into())
        }
    }

    fn prove_once(
        &self,
        claim: Claim,
        lo: &[f64],
        hi: &[f64],
        asked: &[bool],
    ) -> Result<(), String> {
        let x = Self::enclose(lo, hi);
        match claim {
            Claim::Verified | Claim::Cleared | Claim::BestControl => self.prove_rows(&x, claim),
            Claim::Outside => self.prove_outside(&x),
            Claim::ProvenInfeasible => self.prove_infeasible(&x, asked),
            Claim::Falsified | Claim::Undecided => Ok(()),
        }
    }

    /// The claim over `[lo, hi]`, whole or in halves (the certifier's split).
    fn prove(
        &self,
        leaf: &LeafRecord,
        lo: &[f64],
        hi: &[f64],
        depth: u32,
        max_depth: u32,
    ) -> Proof {
        let why = match self.prove_once(leaf.claim, lo, hi, &leaf.asked) {
            Ok(()) => return Proof::Whole,
            Err(why) => why,
        };
        if depth >= max_depth {
            return Proof::Failed(why);
        }
        let n = lo.len();
        let mut i = 0;
        for k in 0..n {
            if (hi[k] - lo[k]) / self.width[k] >= (hi[i] - lo[i]) / self.width[i] {
                i = k;
            }
        }
        let mid = 0.5 * (lo[i] + hi[i]);
        let (mut hi_left, mut lo_right) = (hi.to_vec(), lo.to_vec());
        hi_left[i] = mid;
        lo_right[i] = mid;
        for (a, b) in [(lo, &hi_left[..]), (&lo_right[..], hi)] {
            if let Proof::Failed(w) = self.prove(leaf, a, b, depth + 1, max_depth) {
                return Proof::Failed(w);
            }
        }
        Proof::Split
    }
}

fn bind(header: &LeavesHeader, model: &Model, mlp: &Mlp) -> Result<(), CheckError> {
    let here = format!("{:016x}", model.hash);
    if header.scenario_hash != here {
        return Err(CheckError::Scenario {
            file: header.scenario_hash.clone(),
            here,
        });
    }
    let here = format!("{:016x}", mlp.digest());
    if header.network_digest != here {
        return Err(CheckError::Network {
            file: header.network_digest.clone(),
            here,
        });
    }
    mlp.check_against(model)?;
    let names: Vec<String> = model.barriers.iter().map(|b| b.name.clone()).collect();
    if header.barriers != names {
        return Err(CheckError::Barriers {
            file: header.barriers.clone(),
            here: names,
        });
    }
    let n = model.system.n();
    if header.region_lower.len() != n || header.region_upper.len() != n {
        return Err(CheckError::Malformed {
            what: "region",
            why: format!("{n} bounds per side expected"),
        });
    }
    if !(header.hold.is_finite() && header.hold >= 0.0) {
        return Err(CheckError::Malformed {
            what: "hold",
            why: format!("{} is not a finite duration >= 0", header.hold),
        });
    }
    Ok(())
}

/// Proves the leaves file `text` again for `mlp` in `model`.
pub fn check(
    model: &Model,
    mlp: &Mlp,
    text: &str,
    settings: &CheckSettings,
) -> Result<CheckReport, CheckError> {
    let start = Instant::now();
    let (header, leaves) = cbfd_core::leaves::parse(text)?;
    bind(&header, model, mlp)?;
    let n = model.system.n();
    let m = model.system.m();
    let checker = Checker {
        model,
        mlp,
        rows: Rows::new(model)?,
        hold: header.hold,
        u_box: model.system.u_box.as_ref().map(|b| {
            (0..m)
                .map(|j| Enclosure::new(b.lower[j], b.upper[j]))
                .collect()
        }),
        width: (0..n)
            .map(|i| (header.region_upper[i] - header.region_lower[i]).max(1e-12))
            .collect(),
    };
    let proofs: Vec<Option<Proof>> = leaves
        .par_iter()
        .map(|leaf: &LeafRecord| {
            if !leaf.claim.claims_proof() {
                return None;
            }
            if leaf.lower.len() != n || leaf.upper.len() != n {
                return Some(Proof::Failed(format!("{n} bounds per side expected")));
            }
            if leaf.claim == Claim::Verified && (leaf.bound.is_nan() || leaf.bound < 0.0) {
                return Some(Proof::Failed(format!(
                    "claimed verified with a bound of {}",
                    leaf.bound
                )));
            }
            Some(checker.prove(leaf, &leaf.lower, &leaf.upper, 0, settings.split_depth))
        })
        .collect();
    let claims = [
        Claim::Verified,
        Claim::Cleared,
        Claim::Outside,
        Claim::BestControl,
        Claim::ProvenInfeasible,
        Claim::Falsified,
        Claim::Undecided,
    ]
    .into_iter()
    .map(|claim| {
        let of: Vec<&Option<Proof>> = leaves
            .iter()
            .zip(&proofs)
            .filter(|(l, _)| l.claim == claim)
            .map(|(_, p)| p)
            .collect();
        let count = |f: fn(&Proof) -> bool| of.iter().filter(|p| p.as_ref().is_some_and(f)).count();
        ClaimCount {
            claim,
            listed: of.len(),
            proven: claim
                .claims_proof()
                .then(|| count(|p| matches!(p, Proof::Whole | Proof::Split))),
            proven_split: claim
                .claims_proof()
                .then(|| count(|p| matches!(p, Proof::Split))),
        }
    })
    .collect();
    let mut failures = Vec::new();
    let mut failed = 0;
    for (k, (leaf, proof)) in leaves.iter().zip(&proofs).enumerate() {
        if let Some(Proof::Failed(reason)) = proof {
            failed += 1;
            if failures.len() < settings.max_listed {
                failures.push(Failure {
                    leaf: k,
                    claim: leaf.claim,
                    lower: leaf.lower.clone(),
                    upper: leaf.upper.clone(),
                    reason: reason.clone(),
                });
            }
        }
    }
    let boxes: Vec<(Vec<f64>, Vec<f64>)> = leaves
        .iter()
        .map(|l| (l.lower.clone(), l.upper.clone()))
        .collect();
    let region = (header.region_lower.clone(), header.region_upper.clone());
    let tiling_error = tiling::check(&region, &header.roots, &boxes).err();
    Ok(CheckReport {
        scenario: header.scenario,
        hold: header.hold,
        leaves: leaves.len(),
        claims,
        failed,
        tiling_error,
        failures,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Why a certificate's folder could not be checked.
#[derive(Debug, thiserror::Error)]
pub enum CheckFolderError {
    #[error("{path}: {why}")]
    Read { path: String, why: String },
    #[error(transparent)]
    Check(#[from] CheckError),
}

/// Reads `dir/leaves.jsonl`, the scenario at `config` and the weights at `weights`
/// (the scenario loader and the weights format are the certifier's), and checks.
pub fn check_folder(
    dir: &std::path::Path,
    config: &std::path::Path,
    weights: &std::path::Path,
    settings: &CheckSettings,
) -> Result<CheckReport, CheckFolderError> {
    let read = |p: &std::path::Path| {
        std::fs::read(p).map_err(|e| CheckFolderError::Read {
            path: p.display().to_string(),
            why: e.to_string(),
        })
    };
    let named = |p: &std::path::Path, e: &dyn std::fmt::Display| CheckFolderError::Read {
        path: p.display().to_string(),
        why: e.to_string(),
    };
    let leaves_path = dir.join(LEAVES_FILE);
    let text = String::from_utf8(read(&leaves_path)?).map_err(|e| named(&leaves_path, &e))?;
    let sc = cbfd_core::Scenario::from_file(config).map_err(|e| named(config, &e))?;
    let mlp = Mlp::from_safetensors(&read(weights)?).map_err(|e| named(weights, &e))?;
    Ok(check(&sc.model, &mlp, &text, settings)?)
}

pub use cbfd_core::leaves::FILE as LEAVES_FILE;

impl CheckReport {
    /// A few lines for a terminal.
    pub fn summary(&self) -> String {
        let mut s = format!(
            "check-certificate: {} boxes of `{}` (hold {} s), in {:.1} s\n",
            self.leaves, self.scenario, self.hold, self.seconds
        );
        for c in self.claims.iter().filter(|c| c.listed > 0) {
            let name = serde_json::to_value(c.claim)
                .ok()
                .and_then(|v| v.as_str().map(String::from))
                .unwrap_or_default();
            match (c.proven, c.proven_split) {
                (Some(p), Some(split)) => s.push_str(&format!(
                    "  {name:<18} {:>9} listed, {p} proven again ({split} in pieces)\n",
                    c.listed
                )),
                _ => s.push_str(&format!(
                    "  {name:<18} {:>9} listed, not a claim it proves\n",
                    c.listed
                )),
            }
        }
        match &self.tiling_error {
            None => s.push_str("  the boxes tile the region\n"),
            Some(e) => s.push_str(&format!("  the boxes do not tile the region: {e}\n")),
        }
        for f in &self.failures {
            s.push_str(&format!(
                "  not proven: leaf {} ({:?}) {:?}..{:?}: {}\n",
                f.leaf, f.claim, f.lower, f.upper, f.reason
            ));
        }
        if self.failed > self.failures.len() {
            s.push_str(&format!(
                "  ... {} more not proven\n",
                self.failed - self.failures.len()
            ));
        }
        s
    }
}
