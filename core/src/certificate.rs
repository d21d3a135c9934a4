//! The certificate's lookup: the verified boxes of a [`CertifyReport`] as a bit grid
//! that a shield reads on the hot path, bound to the model and the network it proves,
//! and its file.

use crate::certify::{CertifyReport, Leaf, Verdict};
use crate::error::{Error, Result};
use crate::limits::MAX_STATES;
use crate::model::Model;
use crate::nn::Mlp;

/// The verified boxes of a report as a lookup a shield can afford on the hot path: a
/// bit per cell of a uniform grid over the region, set when the cell lies inside a
/// verified box (so a set bit is a proof; a cell that only partly overlaps one is not
/// set). The grid is as fine as the smallest verified box on each axis, at most
/// `2^max_bits` cells in all (coarser otherwise: fewer cells set, never a wrong one).
///
/// It is bound to the model whose rows it proves and to the network it proves them
/// for ([`Certificate::check_against`]): a certificate of other weights would let the
/// shield skip the check where nothing was proven.
#[derive(Clone, Debug, PartialEq)]
pub struct Certificate {
    lower: Vec<f64>,
    cell: Vec<f64>,
    cells: Vec<usize>,
    bits: Vec<u64>,
    model_hash: u64,
    network_digest: u64,
    /// Seconds the control is held, whose sampled-data margin the proven boxes include
    /// (0: the continuous-time rows alone).
    hold: f64,
}

/// The format tag in a certificate file's safetensors metadata (v2 binds the hold).
const CERTIFICATE_FORMAT: &str = "cbfd-certificate-v2";
/// Most cells a certificate file may hold (`2^32`: 512 MiB of bits).
const MAX_CERTIFICATE_BITS: u32 = 32;

impl Certificate {
    /// The lookup of `report`, a certificate of `mlp` against `model`'s rows.
    pub fn new(report: &CertifyReport, model: &Model, mlp: &Mlp, max_bits: u32) -> Certificate {
        let n = report.region_lower.len();
        let width: Vec<f64> = (0..n)
            .map(|i| (report.region_upper[i] - report.region_lower[i]).max(1e-12))
            .collect();
        // A cleared box asks no row: the network's control is as safe there as the
        // expert's, so the shield may pass it through.
        let verified: Vec<&Leaf> = report
            .leaves
            .iter()
            .filter(|l| matches!(l.verdict, Verdict::Verified | Verdict::Cleared))
            .collect();
        // Cells per axis: a power of two at least as fine as every verified box.
        let mut level = vec![0u32; n];
        for l in &verified {
            for i in 0..n {
                let share = (l.upper[i] - l.lower[i]) / width[i];
                level[i] = level[i].max((1.0 / share).log2().ceil().max(0.0) as u32);
            }
        }
        while level.iter().sum::<u32>() > max_bits {
            let i = (0..n).max_by_key(|i| level[*i]).unwrap_or(0);
            level[i] -= 1;
        }
        let cells: Vec<usize> = level.iter().map(|b| 1usize << b).collect();
        let cell: Vec<f64> = (0..n).map(|i| width[i] / cells[i] as f64).collect();
        let total: usize = cells.iter().product();
        let mut c = Certificate {
            lower: report.region_lower.clone(),
            cell,
            cells,
            bits: vec![0; total.div_ceil(64)],
            model_hash: model.hash,
            network_digest: mlp.digest(),
            hold: report.hold,
        };
        for l in verified {
            // The cells every state of which, as [`Certificate::verified`] maps states
            // to cells (rounding included), lies in the box: the map is monotone, so
            // cell `k` is inside when the float just below the box maps below `k` and
            // the float just above it maps to `k + 1` or beyond.
            let range: Vec<(usize, usize)> = (0..n)
                .map(|i| {
                    let below = c.cell_coordinate(i, l.lower[i].next_down());
                    let above = c.cell_coordinate(i, l.upper[i].next_up());
                    let a = (below.floor() + 1.0).max(0.0) as usize;
                    let b = above.floor().max(0.0) as usize;
                    (a, b.min(c.cells[i]))
                })
                .collect();
            if range.iter().any(|(a, b)| a >= b) {
                continue;
            }
            let mut idx: Vec<usize> = range.iter().map(|r| r.0).collect();
            loop {
                let flat = c.flat(&idx);
                c.bits[flat / 64] |= 1 << (flat % 64);
                let mut k = 0;
                loop {
                    if k == n {
                        break;
                    }
                    idx[k] += 1;
                    if idx[k] < range[k].1 {
                        break;
                    }
                    idx[k] = range[k].0;
                    k += 1;
                }
                if k == n {
                    break;
                }
            }
        }
        c
    }

    /// Where `v` lies along axis `i`, in cells from the grid's corner: the one map
    /// from states to cells, for building the lookup and for reading it.
    fn cell_coordinate(&self, i: usize, v: f64) -> f64 {
        (v - self.lower[i]) / self.cell[i]
    }

    fn flat(&self, idx: &[usize]) -> usize {
        idx.iter()
            .zip(&self.cells)
            .rev()
            .fold(0, |acc, (i, n)| acc * n + i)
    }

    /// The hold the certificate was proven for, in seconds.
    pub fn hold(&self) -> f64 {
        self.hold
    }

    /// Refuses a certificate proven for a hold shorter than `period`, the seconds
    /// between the samples the controller answers: its margin would not cover the
    /// states the system passes through while a control is held.
    pub fn check_period(&self, period: f64) -> Result<()> {
        if self.hold < period {
            return Err(Error::argument(
                "certificate",
                format!(
                    "proven for a hold of {} s, shorter than the controller's period of {period} s \
                     (certify again with `--hold {period}` or longer)",
                    self.hold
                ),
            ));
        }
        Ok(())
    }

    /// Refuses a certificate of another model or another network.
    pub fn check_against(&self, model: &Model, mlp: &Mlp) -> Result<()> {
        if self.model_hash != model.hash {
            return Err(Error::argument(
                "certificate",
                format!(
                    "proven for another scenario ({:016x}), not this `{}` ({:016x})",
                    self.model_hash, model.name, model.hash
                ),
            ));
        }
        if self.network_digest != mlp.digest() {
            return Err(Error::argument(
                "certificate",
                format!(
                    "proven for another network ({:016x}), not these weights ({:016x})",
                    self.network_digest,
                    mlp.digest()
                ),
            ));
        }
        if self.lower.len() != model.system.n() {
            return Err(Error::argument(
                "certificate",
                "its grid does not have the system's dimension",
            ));
        }
        Ok(())
    }

    /// The certificate as safetensors bytes: the grid's `lower` corner, `cell` sizes,
    /// `cells` per axis and `bits`, with the model hash and network digest it is bound
    /// to in the metadata.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        use safetensors::tensor::{Dtype, TensorView};
        let n = self.lower.len();
        let f64s = |v: &[f64]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let cells: Vec<u8> = self
            .cells
            .iter()
            .flat_map(|c| (*c as u64).to_le_bytes())
            .collect();
        let bits: Vec<u8> = self.bits.iter().flat_map(|w| w.to_le_bytes()).collect();
        let named = [
            ("lower", Dtype::F64, vec![n], f64s(&self.lower)),
            ("cell", Dtype::F64, vec![n], f64s(&self.cell)),
            ("cells", Dtype::U64, vec![n], cells),
            ("bits", Dtype::U64, vec![self.bits.len()], bits),
        ];
        let views: Vec<(String, TensorView)> = named
            .iter()
            .map(|(name, dtype, shape, bytes)| {
                TensorView::new(*dtype, shape.clone(), bytes)
                    .map(|v| (name.to_string(), v))
                    .map_err(|e| Error::argument("certificate", e.to_string()))
            })
            .collect::<Result<_>>()?;
        let meta = std::collections::HashMap::from([
            ("format".to_string(), CERTIFICATE_FORMAT.to_string()),
            (
                "scenario_hash".to_string(),
                format!("{:016x}", self.model_hash),
            ),
            (
                "network_digest".to_string(),
                format!("{:016x}", self.network_digest),
            ),
            ("hold".to_string(), format!("{:016x}", self.hold.to_bits())),
        ]);
        safetensors::serialize(views, Some(meta))
            .map_err(|e| Error::argument("certificate", e.to_string()))
    }

    /// Parses and validates bytes written by [`Certificate::to_safetensors`].
    pub fn from_safetensors(bytes: &[u8]) -> Result<Certificate> {
        use safetensors::Dtype;
        let bad = |m: String| Error::argument("certificate", m);
        let (st, meta) = crate::nn::open_tagged(bytes, "certificate", CERTIFICATE_FORMAT)?;
        let hex = |k: &str| -> Result<u64> {
            let v = meta
                .get(k)
                .ok_or_else(|| bad(format!("metadata `{k}` missing")))?;
            u64::from_str_radix(v, 16).map_err(|_| bad(format!("bad `{k}`")))
        };
        let words = |name: &str, dtype: Dtype| -> Result<Vec<[u8; 8]>> {
            let t = st
                .tensor(name)
                .map_err(|_| bad(format!("tensor `{name}` missing")))?;
            if t.dtype() != dtype || t.shape().len() != 1 {
                return Err(bad(format!("tensor `{name}` is not a vector of {dtype:?}")));
            }
            Ok(t.data()
                .chunks_exact(8)
                .map(|c| c.try_into().expect("chunks of 8"))
                .collect())
        };
        let floats = |name: &str| -> Result<Vec<f64>> {
            Ok(words(name, Dtype::F64)?
                .into_iter()
                .map(f64::from_le_bytes)
                .collect())
        };
        let integers = |name: &str| -> Result<Vec<u64>> {
            Ok(words(name, Dtype::U64)?
                .into_iter()
                .map(u64::from_le_bytes)
                .collect())
        };
        let (lower, cell) = (floats("lower")?, floats("cell")?);
        let (cells, bits) = (integers("cells")?, integers("bits")?);
        let n = lower.len();
        if n == 0 || n > MAX_STATES || cell.len() != n || cells.len() != n {
            return Err(bad(format!(
                "grid of {n} lower, {} cell and {} cells entries",
                cell.len(),
                cells.len()
            )));
        }
        if lower.iter().any(|v| !v.is_finite()) || cell.iter().any(|c| !(c.is_finite() && *c > 0.0))
        {
            return Err(bad(
                "grid corner or cell size not finite and positive".into()
            ));
        }
        // Each axis a power of two, and at most 2^MAX_CERTIFICATE_BITS cells in all.
        if cells.iter().any(|c| !c.is_power_of_two())
            || cells.iter().map(|c| c.trailing_zeros()).sum::<u32>() > MAX_CERTIFICATE_BITS
        {
            return Err(bad(format!("cells per axis {cells:?}")));
        }
        let total: u64 = cells.iter().product();
        if bits.len() as u64 != total.div_ceil(64) {
            return Err(bad(format!(
                "{} words of bits for {total} cells",
                bits.len()
            )));
        }
        Ok(Certificate {
            lower,
            cell,
            cells: cells.into_iter().map(|c| c as usize).collect(),
            bits,
            model_hash: hex("scenario_hash")?,
            network_digest: hex("network_digest")?,
            hold: {
                let hold = f64::from_bits(hex("hold")?);
                if !(hold.is_finite() && hold >= 0.0) {
                    return Err(bad(format!("hold {hold} s is not finite and >= 0")));
                }
                hold
            },
        })
    }

    /// Whether `x` lies in a cell proven by the certificate. No allocation.
    pub fn verified(&self, x: &[f64]) -> bool {
        let mut flat = 0usize;
        for i in (0..self.cells.len()).rev() {
            let t = self.cell_coordinate(i, x[i]);
            // Outside the region (or NaN): not proven.
            if !(t >= 0.0 && t < self.cells[i] as f64) {
                return false;
            }
            flat = flat * self.cells[i] + t as usize;
        }
        self.bits[flat / 64] >> (flat % 64) & 1 == 1
    }

    /// The share of the grid's cells that are proven.
    pub fn proven_share(&self) -> f64 {
        let set: u32 = self.bits.iter().map(|w| w.count_ones()).sum();
        set as f64 / self.cells.iter().product::<usize>() as f64
    }
}
