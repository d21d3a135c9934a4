//! The leaves file of a certificate, `leaves.jsonl`: what `cbfd certify` claims box
//! by box, for a second program (`cbfd check-certificate`) to prove again. JSON
//! lines: a [`LeavesHeader`], then one [`LeafRecord`] per box. The boxes tile the
//! region: each part's root box is split in two at `0.5 (lo + hi)` along the side
//! widest relative to the region (the last of equal ones), down to the boxes
//! listed. Numbers are JSON numbers, or the strings `"inf"`, `"-inf"`, `"nan"`.
//! Formatting and parsing only; the files are read and written by the callers.

use crate::certify::{CertifyReport, Leaf, Verdict};
use crate::error::{Error, Result};
use crate::model::Model;
use crate::nn::Mlp;

pub const FORMAT: &str = "cbfd-leaves-1";

/// Its name in a certificate's folder.
pub const FILE: &str = "leaves.jsonl";

/// The first line: what the leaves are about.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LeavesHeader {
    pub format: String,
    pub scenario: String,
    /// [`Model::hash`] and [`Mlp::digest`], in hexadecimal.
    pub scenario_hash: String,
    pub network_digest: String,
    /// Seconds the control is held: the margins are for this hold (0: none).
    pub hold: f64,
    pub region_lower: Vec<f64>,
    pub region_upper: Vec<f64>,
    /// The parts' root boxes, slabs of the region in order along one side.
    pub roots: Vec<(Vec<f64>, Vec<f64>)>,
    pub barriers: Vec<String>,
}

/// What a box is claimed to be.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Claim {
    Verified,
    Cleared,
    /// Outside the union set `K`: dropped.
    Outside,
    BestControl,
    ProvenInfeasible,
    Falsified,
    Undecided,
}

impl From<Verdict> for Claim {
    fn from(v: Verdict) -> Claim {
        match v {
            Verdict::Verified => Claim::Verified,
            Verdict::Cleared => Claim::Cleared,
            Verdict::BestControl => Claim::BestControl,
            Verdict::ProvenInfeasible => Claim::ProvenInfeasible,
            Verdict::Falsified => Claim::Falsified,
            Verdict::Undecided => Claim::Undecided,
        }
    }
}

impl Claim {
    /// Whether the claim is a proof (falsified and undecided boxes claim none).
    pub fn claims_proof(self) -> bool {
        !matches!(self, Claim::Falsified | Claim::Undecided)
    }
}

/// One box and its claim.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LeafRecord {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    pub claim: Claim,
    /// Per barrier, whether its row is asked in the box (the box meets its layer);
    /// empty for an outside box.
    #[serde(default)]
    pub asked: Vec<bool>,
    /// The certifier's smallest lower bound of an asked row less its margin
    /// (verified: `>= 0`), and its largest margin.
    #[serde(with = "crate::certify::extended")]
    pub bound: f64,
    #[serde(with = "crate::certify::extended")]
    pub margin: f64,
}

impl LeafRecord {
    fn of_leaf(l: &Leaf) -> LeafRecord {
        LeafRecord {
            lower: l.lower.clone(),
            upper: l.upper.clone(),
            claim: l.verdict.into(),
            asked: l.losses.iter().map(Option::is_some).collect(),
            bound: l.bound,
            margin: l.margin,
        }
    }
}

/// The leaves file of `report`, certified for `mlp` in `model`.
pub fn to_json_lines(report: &CertifyReport, model: &Model, mlp: &Mlp) -> Result<String> {
    let header = LeavesHeader {
        format: FORMAT.into(),
        scenario: model.name.clone(),
        scenario_hash: format!("{:016x}", model.hash),
        network_digest: format!("{:016x}", mlp.digest()),
        hold: report.hold,
        region_lower: report.region_lower.clone(),
        region_upper: report.region_upper.clone(),
        roots: report.roots.clone(),
        barriers: model.barriers.iter().map(|b| b.name.clone()).collect(),
    };
    let json = |e: serde_json::Error| Error::argument("leaves", e.to_string());
    let mut out = serde_json::to_string(&header).map_err(json)?;
    out.push('\n');
    let outside = report.outside.iter().map(|(lo, hi)| LeafRecord {
        lower: lo.clone(),
        upper: hi.clone(),
        claim: Claim::Outside,
        asked: Vec::new(),
        bound: f64::NEG_INFINITY,
        margin: 0.0,
    });
    for r in report.leaves.iter().map(LeafRecord::of_leaf).chain(outside) {
        out.push_str(&serde_json::to_string(&r).map_err(json)?);
        out.push('\n');
    }
    Ok(out)
}

/// Parses a leaves file; errors name the line.
pub fn parse(text: &str) -> Result<(LeavesHeader, Vec<LeafRecord>)> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let bad = |i: usize, e: &dyn std::fmt::Display| {
        Error::argument(format!("leaves line {}", i + 1), e.to_string())
    };
    let (i, first) = lines.next().ok_or_else(|| bad(0, &"empty file"))?;
    let header: LeavesHeader = serde_json::from_str(first).map_err(|e| bad(i, &e))?;
    if header.format != FORMAT {
        return Err(bad(
            i,
            &format!("format `{}`, expected `{FORMAT}`", header.format),
        ));
    }
    let leaves = lines
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| bad(i, &e)))
        .collect::<Result<Vec<LeafRecord>>>()?;
    Ok((header, leaves))
}
