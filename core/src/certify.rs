//! A certificate for a trained network against its robust CBF condition, about what
//! users fear: no collision. Branch and bound over boxes of the workspace. In each
//! box, for each barrier, a sound lower bound of the robust row at the network's
//! control, `Lg Lf^{m-1} h(x) . pi(x) + Psi(x) + min_W P(x, w) - rate term`, from
//! interval enclosures of the row's pieces (the rows tape over [`Interval`]s) and of
//! the deployed `f32` kernel's output ([`Mlp::output_bounds`]), less the sampled-data
//! margin of the held control ([`HeldStep`]). A box is
//! - dropped when it provably lies outside the union set
//!   `K = {h >= 0, max_W psi_1 >= 0}`, where no trajectory the theorem speaks of goes;
//! - *cleared* when no barrier asks its row there: from every state of it, each
//!   barrier's `min_W psi_1` is at least what `psi_1` can lose in one hold under any
//!   control in `U` (the hold's enclosure). The boxes where a barrier is not clear
//!   are its *layer*;
//! - *verified* when every row its layers ask holds with its margin: the network's
//!   held control satisfies those rows at every state the system passes through
//!   during the hold from any state of the box;
//! - *proven infeasible* when an interval bound shows that no `u` in `U` meets those
//!   rows anywhere in the box;
//! - *falsified* when one of a few states drawn in it lies in a layer and the
//!   kernel's control violates that barrier's row there although some `u` in `U`
//!   meets every row (the witness: not a proof, a state to look at), once the box is
//!   small (a larger box with a witness is split, to localize it);
//! - otherwise split along its widest side (relative to the region), until the budget
//!   of boxes is spent: then *best control* when the network's held control is the
//!   best in `U` for each row it does not prove (each input at the bound of `U` the
//!   row's coefficient points to), so that it meets the row wherever any control
//!   does; else *undecided*.
//!
//! Nothing whose value may be NaN is proven. Only *cleared*, *verified*, *best
//! control* and *proven infeasible* are proofs; with them, docs/math.md proves that
//! no trajectory from `C(w(0))` collides while it stays in the workspace and its
//! samples in the layers lie in verified boxes (or in best-control boxes where some
//! control meets the row). Volumes are of the layers: each box counts the share of the
//! states drawn in it that lie in `K` and in some layer.

use crate::barrier::{RowEnclosure, RowsGraph, RowsTape};
use crate::error::{Error, Result};
use crate::held_step::HeldStep;
use crate::interval::Interval;
use crate::limits::*;
use crate::model::Model;
use crate::nn::Mlp;
use crate::qp::{admits_control, safe_window};
use crate::row_gradients::{RowGradients, MAX_GRADIENTS};
use crate::shard::Shard;
use crate::symbolic::Scalar;
use crate::system::BoxSet;
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use rayon::prelude::*;
use std::time::Instant;

/// What a box came to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    Verified,
    Falsified,
    /// No control in `U` meets the rows at any state of the box (an interval proof).
    #[serde(rename = "proven_infeasible")]
    ProvenInfeasible,
    Undecided,
    /// Every row the box's layers ask is verified, or the network's held control is
    /// that row's best in `U` at every state of the box (each input at the bound of
    /// `U` that the row's coefficient points to): wherever some control meets the
    /// row with the box's held-step margin, the network's does.
    #[serde(rename = "best_control")]
    BestControl,
    /// No barrier asks its row anywhere in the box: from every state of it, each
    /// `psi_1` stays `>= 0` over one hold under any control in `U` (outside every layer).
    Cleared,
}

/// A decided or undecided box.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Leaf {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    pub verdict: Verdict,
    /// The smallest certified lower bound over the barriers, less its held-step
    /// margin where that was computed (verified boxes: `>= 0`; cleared: infinite).
    #[serde(with = "extended")]
    pub bound: f64,
    /// The largest held-step margin over the barriers (0: not computed).
    #[serde(default, with = "extended")]
    pub margin: f64,
    /// The estimated share of the box in `K` and in some barrier's layer (what the
    /// report's shares weigh).
    pub safe_share: f64,
    /// A state drawn in the box has no control in `U` that meets every robust row
    /// (looked for in infeasible and falsified boxes).
    #[serde(default)]
    pub no_control_seen: bool,
    /// Per barrier: the estimated share of the box in `K` and in the barrier's layer.
    #[serde(default)]
    pub layer_shares: Vec<f64>,
    /// Per barrier: `None` when the box is clear of its layer, else the bound of what
    /// `psi_1` can lose in one hold from the box (the barrier asks its row there;
    /// infinite where it has no bound).
    #[serde(default, with = "extended_options")]
    pub losses: Vec<Option<f64>>,
    /// Per barrier: its row is proven over the box (or not asked).
    #[serde(default)]
    pub rows_verified: Vec<bool>,
}

/// One barrier's part of a report: the shares of its layer's volume.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BarrierShares {
    pub barrier: String,
    /// `epsilon_j`: the largest bound of what `psi_1` can lose in one hold among the
    /// boxes where the barrier asked its row (of the finite ones: a box whose hold's
    /// enclosure does not close, or whose values may be NaN, asks every row). Every box where the barrier's
    /// `min_W psi_1` is provably at least its loss was cleared, so the layer lies
    /// within `{min_W psi_1 < epsilon_j}` up to the boxes' width.
    pub epsilon: Option<f64>,
    /// The layer's share of the layers' volume (the layers overlap, so these add up
    /// to at least 1).
    pub volume: f64,
    pub verified: f64,
    pub proven_infeasible: f64,
    pub best_control: f64,
    pub falsified: f64,
    pub undecided: f64,
}

/// A state where the network violates a robust row (in `infeasible_witnesses`: a state
/// where every control violates one).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Witness {
    pub state: Vec<f64>,
    pub barrier: String,
    /// `a . pi(x) - b` of the violated row (negative).
    pub row_value: f64,
    pub control: Vec<f64>,
    /// One input: the controls in `U` that meet every robust row there
    /// ([`safe_window`]; `None`: none does, or several inputs). How narrow it is, and
    /// how far the network's control lies from it, says why the network fails there.
    #[serde(default, with = "window_json")]
    pub safe_controls: Option<(f64, f64)>,
}

/// An `f64` that may be infinite or NaN, which JSON has no number for: those as the
/// strings `"inf"`, `"-inf"` and `"nan"`, so that a shard's leaves read back bit for
/// bit through `cbfd merge`.
pub(crate) mod extended {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    #[serde(untagged)]
    pub(crate) enum Number {
        Finite(f64),
        Named(String),
    }

    pub(crate) fn to_number(v: f64) -> Number {
        if v.is_finite() {
            Number::Finite(v)
        } else if v.is_nan() {
            Number::Named("nan".into())
        } else if v > 0.0 {
            Number::Named("inf".into())
        } else {
            Number::Named("-inf".into())
        }
    }

    pub(crate) fn from_number<E: serde::de::Error>(n: Number) -> Result<f64, E> {
        match n {
            Number::Finite(v) => Ok(v),
            Number::Named(s) => match s.as_str() {
                "inf" => Ok(f64::INFINITY),
                "-inf" => Ok(f64::NEG_INFINITY),
                "nan" => Ok(f64::NAN),
                other => Err(E::custom(format!("`{other}` is not a number"))),
            },
        }
    }

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        to_number(*v).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        from_number(Number::deserialize(d)?)
    }
}

/// [`extended`] for a list of optional numbers (`null`: none).
mod extended_options {
    use super::extended::{from_number, to_number, Number};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &[Option<f64>], s: S) -> Result<S::Ok, S::Error> {
        let v: Vec<Option<Number>> = v.iter().map(|o| o.map(to_number)).collect();
        v.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Option<f64>>, D::Error> {
        let v: Vec<Option<Number>> = Vec::deserialize(d)?;
        v.into_iter()
            .map(|o| o.map(from_number).transpose())
            .collect()
    }
}

/// A window's infinite side is `null` in JSON (which has no infinity), and reads back
/// as infinite: a shard's witnesses survive `cbfd merge`.
mod window_json {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(w: &Option<(f64, f64)>, s: S) -> Result<S::Ok, S::Error> {
        w.map(|(lo, hi)| [lo.is_finite().then_some(lo), hi.is_finite().then_some(hi)])
            .serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<(f64, f64)>, D::Error> {
        let w: Option<[Option<f64>; 2]> = Option::deserialize(d)?;
        Ok(w.map(|[lo, hi]| (lo.unwrap_or(f64::NEG_INFINITY), hi.unwrap_or(f64::INFINITY))))
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct CertifyReport {
    pub region_lower: Vec<f64>,
    pub region_upper: Vec<f64>,
    /// Seconds the controller holds its control, whose sampled-data margin the
    /// verified boxes include (0: the continuous-time rows alone).
    pub hold: f64,
    /// Shares of the volume of the union set `K` within the region. Only `verified`
    /// and `proven_infeasible` are proofs.
    pub verified: f64,
    pub falsified: f64,
    pub proven_infeasible: f64,
    /// Boxes where the network gives each unproven row its best control
    /// ([`Verdict::BestControl`]).
    pub best_control: f64,
    pub undecided: f64,
    /// The share of `K`'s volume in falsified boxes that neither hold nor touch a
    /// proven-infeasible box: the failures that the obstruction next to those states
    /// (docs/certify.md) does not explain.
    pub falsified_apart: f64,
    /// `delta`: how far the farthest falsified box lies from a proven-infeasible box,
    /// the largest gap along a side as a share of the region's side (1 when nothing
    /// is proven infeasible; `None`: nothing falsified).
    pub falsified_gap: Option<f64>,
    /// The network's Lipschitz bound along each state over the leaves (every box not
    /// dropped: the largest local bound, [`Mlp::gradient_bounds`]); `None` when a
    /// feature has no derivative everywhere.
    pub lipschitz: Option<Vec<f64>>,
    /// The smallest lower bound among verified boxes (`None`: none verified).
    pub worst_certified_bound: Option<f64>,
    /// The largest held-step margin among verified boxes.
    pub largest_margin: Option<f64>,
    /// Per barrier: its layer's shares and `epsilon_j`.
    pub barriers: Vec<BarrierShares>,
    /// Whether the disturbance class is rate-bounded (`disturbance.rate_bound`):
    /// without it the guarantee covers only a constant `w`.
    pub rate_bounded: bool,
    pub boxes: usize,
    pub dropped_outside_union_set: usize,
    /// Boxes outside every layer (no row asked).
    pub cleared: usize,
    pub seconds: f64,
    pub boxes_per_second: f64,
    pub witnesses: Vec<Witness>,
    /// States where no `u` in `U` meets every row (drawn in boxes not proven), the
    /// worst first.
    pub infeasible_witnesses: Vec<Witness>,
    #[serde(skip)]
    pub leaves: Vec<Leaf>,
    /// The boxes dropped outside `K`, and the parts' root boxes, in the parts' order:
    /// what the leaves file needs to show that the boxes tile the region.
    #[serde(skip)]
    pub outside: Vec<(Vec<f64>, Vec<f64>)>,
    #[serde(skip)]
    pub roots: Vec<(Vec<f64>, Vec<f64>)>,
}

/// Settings of [`certify`].
#[derive(Clone, Debug)]
pub struct CertifySettings {
    /// Boxes to evaluate at most (each split counts its two halves).
    pub max_boxes: usize,
    /// States drawn per box to look for a witness and to estimate its safe share.
    pub samples_per_box: usize,
    pub seed: u64,
    /// A box with a witness is falsified once every side is at most this share of the
    /// region's; a larger one is split.
    pub falsified_width: f64,
    /// Witnesses kept in the report, the worst first.
    pub max_witnesses: usize,
    /// Independent branch and bounds the region is cut into: equal slabs along the
    /// side the first split would cut, each with its share of the boxes and its own
    /// seed, run in parallel. Parts are what `--shard K/N` spreads over processes.
    pub parts: usize,
    /// Seconds the controller holds its control (`None`: the model's `dt`; `0`: the
    /// continuous-time rows, with no margin).
    pub hold: Option<f64>,
    /// Ask every barrier's row in every box of `K`, not only in the barriers' layers
    /// (no box is cleared): a proof of the rows over the whole region.
    pub everywhere: bool,
    /// Also bound the network's Lipschitz constant over the leaves (a third of the
    /// work per box: off unless asked).
    pub lipschitz: bool,
}

impl Default for CertifySettings {
    fn default() -> Self {
        CertifySettings {
            max_boxes: 20_000,
            samples_per_box: 16,
            seed: 1,
            falsified_width: 1.0 / 32.0,
            max_witnesses: 10,
            parts: 1,
            hold: None,
            everywhere: false,
            lipschitz: false,
        }
    }
}

/// The region of a scenario's certificate: its `[certify]` box, else [`default_region`].
pub fn scenario_region(sc: &crate::Scenario) -> BoxSet {
    sc.run
        .certify_region
        .clone()
        .unwrap_or_else(|| default_region(&sc.model))
}

/// The default region: `X0` widened to hold every circle barrier (its disc and a
/// margin of its radius) and the goal, in the states they constrain.
pub fn default_region(model: &Model) -> BoxSet {
    use crate::barrier::Shape;
    let n = model.system.n();
    let mut lo = model.initial.lower;
    let mut hi = model.initial.upper;
    let mut grow = |s: usize, a: f64, b: f64| {
        lo[s] = lo[s].min(a);
        hi[s] = hi[s].max(b);
    };
    for b in &model.barriers {
        if let Shape::Circle {
            states,
            center,
            radius_sq,
        } = &b.shape
        {
            let r = radius_sq.sqrt();
            for (s, c) in states.iter().zip(center) {
                grow(*s, c - 2.0 * r, c + 2.0 * r);
            }
        }
    }
    if let Some(g) = &model.goal {
        let r = g.radius_sq.sqrt();
        for (s, c) in g.states.iter().zip(&g.center) {
            grow(*s, c - r, c + r);
        }
    }
    BoxSet::new(&lo[..n], &hi[..n])
}

/// Branch and bound over `region` (see the module docs): every part of
/// `settings.parts`, in parallel, as one report ([`CertifyReport::from_parts`]).
pub fn certify(
    model: &Model,
    mlp: &Mlp,
    region: &BoxSet,
    settings: &CertifySettings,
) -> Result<CertifyReport> {
    let start = Instant::now();
    let parts = certify_parts(model, mlp, region, settings, Shard::WHOLE)?;
    Ok(CertifyReport::from_parts(
        &parts,
        settings.max_witnesses,
        start.elapsed().as_secs_f64(),
    ))
}

/// One part's branch and bound: its leaves and witnesses, all of them.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct CertifyPart {
    /// The whole region's, not the part's: volumes are shares of it.
    pub region_lower: Vec<f64>,
    pub region_upper: Vec<f64>,
    pub hold: f64,
    pub boxes: usize,
    pub dropped_outside_union_set: usize,
    pub seconds: f64,
    pub leaves: Vec<Leaf>,
    /// The boxes dropped outside the union set `K`: with the leaves, they tile the
    /// part's root box.
    #[serde(default)]
    pub outside: Vec<(Vec<f64>, Vec<f64>)>,
    /// The part's own box, where its splitting starts.
    #[serde(default)]
    pub root_lower: Vec<f64>,
    #[serde(default)]
    pub root_upper: Vec<f64>,
    pub witnesses: Vec<Witness>,
    pub infeasible_witnesses: Vec<Witness>,
    /// The largest local Lipschitz bound per state over the part's leaves.
    #[serde(default)]
    pub lipschitz: Option<Vec<f64>>,
    /// The barriers' names, in the model's order.
    #[serde(default)]
    pub barriers: Vec<String>,
    #[serde(default)]
    pub rate_bounded: bool,
}

/// The parts `shard` holds, each with its index, run in parallel. Part `p` of `P`
/// is the `p`-th of `P` equal slabs of the region, with `max_boxes / P` boxes (the
/// remainder to the first ones) and its own seed; one part is the whole region with
/// `settings.seed` itself.
pub fn certify_parts(
    model: &Model,
    mlp: &Mlp,
    region: &BoxSet,
    settings: &CertifySettings,
    shard: Shard,
) -> Result<Vec<(usize, CertifyPart)>> {
    mlp.check_against(model)?;
    let n = model.system.n();
    if region.dim != n {
        return Err(Error::argument(
            "certify region",
            format!("expected {n} bounds per side, got {}", region.dim),
        ));
    }
    let p_count = settings.parts;
    if p_count == 0 || settings.max_boxes / p_count == 0 {
        return Err(Error::argument(
            "parts",
            format!(
                "must be >= 1, with at least one box each ({} boxes for {p_count})",
                settings.max_boxes
            ),
        ));
    }
    let fw = settings.falsified_width;
    if !(fw > 0.0 && fw <= 1.0) {
        return Err(Error::argument(
            "falsified width",
            format!("must be in (0, 1] (a share of the region's side), got {fw}"),
        ));
    }
    // The model's one tape of the rows, here over intervals.
    let tape = model.rows_tape();
    let hold = settings.hold.unwrap_or(model.dt);
    if !(hold.is_finite() && hold >= 0.0) {
        return Err(Error::argument(
            "hold",
            format!("must be finite and >= 0 seconds, got {hold}"),
        ));
    }
    let held_step = if hold > 0.0 {
        Some(
            HeldStep::new(&model.system, &model.barriers, hold).map_err(|e| {
                Error::argument("config", format!("the held step's gradients: {e}"))
            })?,
        )
    } else {
        None
    };
    let config_error = |e: crate::symbolic::SymbolicError| {
        Error::argument("config", format!("the rows' gradients: {e}"))
    };
    let own_gradients;
    let gradients = match &held_step {
        Some(h) => h.gradients(),
        None => {
            let (m, l) = (model.system.m(), model.system.l());
            let mut rows = RowsGraph::new(&model.system, &model.barriers).map_err(config_error)?;
            own_gradients = RowGradients::new(&mut rows, model.barriers.len(), n, m, l)
                .map_err(config_error)?;
            &own_gradients
        }
    };
    let width: Vec<f64> = (0..n)
        .map(|i| (region.upper[i] - region.lower[i]).max(1e-12))
        .collect();
    let axis = widest_side(&region.lower[..n], &region.upper[..n], &width);
    let held: Vec<usize> = (0..p_count).filter(|p| shard.holds(*p)).collect();
    held.par_iter()
        .map(|&p| {
            let (mut lo, mut hi) = (region.lower[..n].to_vec(), region.upper[..n].to_vec());
            if p_count > 1 {
                let (a, b) = (region.lower[axis], region.upper[axis]);
                let at = |k: usize| a + (b - a) * k as f64 / p_count as f64;
                lo[axis] = at(p);
                hi[axis] = if p + 1 == p_count { b } else { at(p + 1) };
            }
            let (max_boxes, seed) =
                crate::shard::piece(settings.max_boxes, settings.seed, p_count, p);
            let part = PartSettings { max_boxes, seed };
            let mut r = branch_and_bound(
                model,
                mlp,
                tape,
                held_step.as_ref(),
                gradients,
                &width,
                lo,
                hi,
                settings,
                &part,
            )?;
            r.region_lower = region.lower[..n].to_vec();
            r.region_upper = region.upper[..n].to_vec();
            r.barriers = model.barriers.iter().map(|b| b.name.clone()).collect();
            r.rate_bounded = model.system.rate_bound[..model.system.l()]
                .iter()
                .any(|v| *v > 0.0);
            Ok((p, r))
        })
        .collect()
}

/// Per-state Lipschitz bounds, the larger of each; `None` when either has none.
fn largest_each(a: Option<Vec<f64>>, b: Option<Vec<f64>>) -> Option<Vec<f64>> {
    a.zip(b)
        .map(|(a, b)| a.iter().zip(&b).map(|(x, y)| x.max(*y)).collect())
}

/// The side of `[lo, hi]` widest relative to the region (the last of equals).
fn widest_side(lo: &[f64], hi: &[f64], width: &[f64]) -> usize {
    (0..lo.len())
        .max_by(|a, b| ((hi[*a] - lo[*a]) / width[*a]).total_cmp(&((hi[*b] - lo[*b]) / width[*b])))
        .unwrap_or(0)
}

/// What differs between the parts of one certificate.
struct PartSettings {
    max_boxes: usize,
    seed: u64,
}

/// The proven-infeasible leaves in an R*-tree of their boxes (padded to
/// [`MAX_STATES`] coordinates), so that the report finds the ones near a falsified box
/// without comparing every pair.
struct ProvenIndex<'a> {
    tree: rstar::RTree<
        rstar::primitives::GeomWithData<rstar::primitives::Rectangle<[f64; MAX_STATES]>, usize>,
    >,
    leaves: Vec<&'a Leaf>,
}

impl<'a> ProvenIndex<'a> {
    fn new(leaves: impl Iterator<Item = &'a Leaf>) -> ProvenIndex<'a> {
        use rstar::primitives::{GeomWithData, Rectangle};
        let leaves: Vec<&Leaf> = leaves.collect();
        let rectangles = leaves
            .iter()
            .enumerate()
            .map(|(k, l)| {
                let (lo, hi) = (padded(&l.lower, &[], -1.0), padded(&l.upper, &[], 1.0));
                GeomWithData::new(Rectangle::from_corners(lo, hi), k)
            })
            .collect();
        ProvenIndex {
            tree: rstar::RTree::bulk_load(rectangles),
            leaves,
        }
    }

    /// The leaves that meet the box `lower..upper` widened by `by` on each side (none
    /// where `by` is short; closed boxes: a shared face or corner meets), and maybe a
    /// few more.
    fn within(&self, lower: &[f64], upper: &[f64], by: &[f64]) -> Vec<&'a Leaf> {
        // One ulp more, so that no rounding of the widening loses a box; the callers
        // test each leaf exactly.
        let envelope = rstar::AABB::from_corners(
            padded(lower, by, -1.0).map(f64::next_down),
            padded(upper, by, 1.0).map(f64::next_up),
        );
        self.tree
            .locate_in_envelope_intersecting(&envelope)
            .map(|r| self.leaves[r.data])
            .collect()
    }

    fn all<'s>(&'s self) -> impl Iterator<Item = &'a Leaf> + 's {
        self.leaves.iter().copied()
    }
}

/// `v` moved by `sign * by` (where given), then padded with zeros.
fn padded(v: &[f64], by: &[f64], sign: f64) -> [f64; MAX_STATES] {
    let mut p = [0.0; MAX_STATES];
    for (i, x) in v.iter().enumerate() {
        p[i] = x + sign * by.get(i).copied().unwrap_or(0.0);
    }
    p
}

impl CertifyReport {
    /// The parts of one certificate, in their order, as one report: shares of the
    /// safe volume of all their leaves, counts added, the worst `max_witnesses` of
    /// each kind (the earlier part's first on a tie). One part's report is its own.
    pub fn from_parts(
        parts: &[(usize, CertifyPart)],
        max_witnesses: usize,
        seconds: f64,
    ) -> CertifyReport {
        let mut order: Vec<&(usize, CertifyPart)> = parts.iter().collect();
        order.sort_by_key(|(p, _)| *p);
        let (region_lower, region_upper) = order
            .first()
            .map(|(_, r)| (r.region_lower.clone(), r.region_upper.clone()))
            .unwrap_or_default();
        let n = region_lower.len();
        let width: Vec<f64> = (0..n)
            .map(|i| (region_upper[i] - region_lower[i]).max(1e-12))
            .collect();
        let leaves: Vec<Leaf> = order
            .iter()
            .flat_map(|(_, r)| r.leaves.iter().cloned())
            .collect();
        let volume = |l: &Leaf| -> f64 {
            (0..n)
                .map(|i| (l.upper[i] - l.lower[i]) / width[i])
                .product::<f64>()
                * l.safe_share
        };
        let total: f64 = leaves.iter().map(volume).sum();
        let share_of = |pick: &dyn Fn(&Leaf) -> bool| -> f64 {
            if total <= 0.0 {
                return 0.0;
            }
            leaves.iter().filter(|l| pick(l)).map(volume).sum::<f64>() / total
                // An empty sum is -0.0.
                + 0.0
        };
        let share = |v: Verdict| share_of(&|l: &Leaf| l.verdict == v);
        // Closed boxes: sharing a face or a corner is touching.
        let touches = |a: &Leaf, b: &Leaf| {
            (0..n).all(|i| a.lower[i] <= b.upper[i] && b.lower[i] <= a.upper[i])
        };
        let proven = ProvenIndex::new(
            leaves
                .iter()
                .filter(|l| l.verdict == Verdict::ProvenInfeasible),
        );
        let falsified: Vec<&Leaf> = leaves
            .iter()
            .filter(|l| l.verdict == Verdict::Falsified)
            .collect();
        let apart: Vec<bool> = falsified
            .par_iter()
            .map(|l| {
                !proven
                    .within(&l.lower, &l.upper, &[])
                    .into_iter()
                    .any(|b| touches(l, b))
            })
            .collect();
        let apart_volume: f64 = falsified
            .iter()
            .zip(&apart)
            .filter(|(_, a)| **a)
            .map(|(l, _)| volume(l))
            .sum();
        let falsified_apart = if total > 0.0 {
            apart_volume / total + 0.0
        } else {
            0.0
        };
        // 0 where boxes touch (or overlap), the widest gap between them otherwise.
        let gap = |a: &Leaf, b: &Leaf| {
            (0..n)
                .map(|i| {
                    (b.lower[i] - a.upper[i])
                        .max(a.lower[i] - b.upper[i])
                        .max(0.0)
                        / width[i]
                })
                .fold(0.0, f64::max)
        };
        // The nearest proven box (1 when none is nearer): searched in envelopes
        // widened by doubling shares `d` of each side; once one holds a box, every box
        // within `d` lies in the envelope widened by `2 d`, and the nearest is among them.
        let nearest = |l: &Leaf| -> f64 {
            let mut d = 1.0 / 1024.0;
            while d < 1.0 {
                let widened = |d: f64| width.iter().map(|w| d * w).collect::<Vec<f64>>();
                if !proven.within(&l.lower, &l.upper, &widened(d)).is_empty() {
                    return proven
                        .within(&l.lower, &l.upper, &widened(2.0 * d))
                        .into_iter()
                        .map(|b| gap(l, b))
                        .fold(1.0, f64::min);
                }
                d *= 2.0;
            }
            proven.all().map(|b| gap(l, b)).fold(1.0, f64::min)
        };
        let falsified_gap = falsified
            .par_iter()
            .map(|l| nearest(l))
            .reduce_with(f64::max);
        let worst = |pick: fn(&CertifyPart) -> &Vec<Witness>| {
            let mut w: Vec<Witness> = order.iter().flat_map(|(_, r)| pick(r).clone()).collect();
            w.sort_by(|a, b| a.row_value.total_cmp(&b.row_value));
            w.truncate(max_witnesses);
            w
        };
        let boxes = order.iter().map(|(_, r)| r.boxes).sum();
        let lipschitz = order
            .iter()
            .map(|(_, r)| r.lipschitz.clone())
            .reduce(largest_each)
            .flatten();
        let names = order
            .first()
            .map(|(_, r)| r.barriers.clone())
            .unwrap_or_default();
        let barriers = names
            .iter()
            .enumerate()
            .map(|(j, name)| {
                let in_layer = |l: &Leaf| {
                    (0..n)
                        .map(|i| (l.upper[i] - l.lower[i]) / width[i])
                        .product::<f64>()
                        * l.layer_shares.get(j).copied().unwrap_or(0.0)
                };
                let layer: f64 = leaves.iter().map(in_layer).sum();
                let part = |pick: &dyn Fn(&Leaf) -> bool| {
                    if layer <= 0.0 {
                        0.0
                    } else {
                        leaves.iter().filter(|l| pick(l)).map(in_layer).sum::<f64>() / layer + 0.0
                    }
                };
                let row_ok = |l: &Leaf| l.rows_verified.get(j).copied().unwrap_or(false);
                BarrierShares {
                    barrier: name.clone(),
                    epsilon: leaves
                        .iter()
                        .filter_map(|l| l.losses.get(j).copied().flatten())
                        .filter(|v| v.is_finite())
                        .reduce(f64::max),
                    volume: if total > 0.0 { layer / total } else { 0.0 },
                    verified: part(&|l| row_ok(l)),
                    proven_infeasible: part(&|l| {
                        !row_ok(l) && l.verdict == Verdict::ProvenInfeasible
                    }),
                    best_control: part(&|l| !row_ok(l) && l.verdict == Verdict::BestControl),
                    falsified: part(&|l| !row_ok(l) && l.verdict == Verdict::Falsified),
                    undecided: part(&|l| !row_ok(l) && l.verdict == Verdict::Undecided),
                }
            })
            .collect();
        CertifyReport {
            barriers,
            rate_bounded: order.first().is_some_and(|(_, r)| r.rate_bounded),
            cleared: leaves
                .iter()
                .filter(|l| l.verdict == Verdict::Cleared)
                .count(),
            hold: order.first().map_or(0.0, |(_, r)| r.hold),
            verified: share(Verdict::Verified),
            falsified: share(Verdict::Falsified),
            proven_infeasible: share(Verdict::ProvenInfeasible),
            best_control: share(Verdict::BestControl),
            undecided: share(Verdict::Undecided),
            lipschitz,
            largest_margin: leaves
                .iter()
                .filter(|l| l.verdict == Verdict::Verified)
                .map(|l| l.margin)
                .reduce(f64::max),
            falsified_apart,
            falsified_gap,
            worst_certified_bound: leaves
                .iter()
                .filter(|l| l.verdict == Verdict::Verified)
                .map(|l| l.bound)
                .reduce(f64::min),
            boxes,
            dropped_outside_union_set: order.iter().map(|(_, r)| r.dropped_outside_union_set).sum(),
            seconds,
            boxes_per_second: boxes as f64 / seconds.max(1e-9),
            witnesses: worst(|r| &r.witnesses),
            infeasible_witnesses: worst(|r| &r.infeasible_witnesses),
            region_lower,
            region_upper,
            leaves,
            outside: order
                .iter()
                .flat_map(|(_, r)| r.outside.iter().cloned())
                .collect(),
            roots: order
                .iter()
                .map(|(_, r)| (r.root_lower.clone(), r.root_upper.clone()))
                .collect(),
        }
    }
}

/// One part's branch and bound over `[lo, hi]`: each box is judged ([`judge_box`]),
/// and an undecided one is split along its widest side while the budget lasts.
#[allow(clippy::too_many_arguments)]
fn branch_and_bound(
    model: &Model,
    mlp: &Mlp,
    tape: &RowsTape,
    held: Option<&HeldStep>,
    gradients: &RowGradients,
    width: &[f64],
    lo: Vec<f64>,
    hi: Vec<f64>,
    settings: &CertifySettings,
    part: &PartSettings,
) -> Result<CertifyPart> {
    let n = model.system.n();
    let judge = Judge {
        model,
        mlp,
        tape,
        held,
        gradients,
        features: mlp.features.bounds()?,
        u_box: model.system.u_box.as_ref().map(|b| {
            (0..model.system.m())
                .map(|j| Interval::new(b.lower[j], b.upper[j]))
                .collect()
        }),
        samples: settings.samples_per_box,
        everywhere: settings.everywhere,
    };
    let start = Instant::now();
    // Breadth first: boxes are refined generation by generation, so a budget that runs
    // out leaves the region evenly split, not one corner finely and the rest whole.
    // Each generation is judged in chunks on every core; the fates are then settled
    // in breadth-first order, and each box draws from its own seed (its ordinal), so
    // the certificate is the same for any number of threads.
    let (root_lower, root_upper) = (lo.clone(), hi.clone());
    let mut level: Vec<(Vec<f64>, Vec<f64>)> = vec![(lo, hi)];
    let (mut boxes, mut dropped) = (0usize, 0usize);
    let mut leaves = Vec::new();
    let mut outside = Vec::new();
    let mut witnesses: Vec<Witness> = Vec::new();
    let mut infeasible_witnesses: Vec<Witness> = Vec::new();
    let mut lipschitz: Option<Vec<f64>> = settings.lipschitz.then(|| vec![0.0; n]);
    let small = |lo: &[f64], hi: &[f64]| {
        (0..n).all(|i| (hi[i] - lo[i]) / width[i] <= settings.falsified_width)
    };
    while !level.is_empty() {
        // Box k of the generation may still split (in breadth-first order) while
        // `boxes + k + 1` judged and `q - k - 1 + 2 * splits` queued, plus its two
        // halves, fit the budget: while `splits <= (max - boxes - q - 2) / 2`.
        let q = level.len();
        let splits_allowed = part
            .max_boxes
            .checked_sub(boxes + q + 2)
            .map_or(0, |r| r / 2 + 1);
        let mut splits = 0usize;
        let mut next = Vec::new();
        for (c, chunk) in level.chunks(JUDGED_AT_ONCE).enumerate() {
            let first = boxes + c * JUDGED_AT_ONCE;
            let budget_at_start = splits < splits_allowed;
            let judged: Vec<(bool, Option<Judged>)> = chunk
                .par_iter()
                .enumerate()
                .map(|(k, (lo, hi))| {
                    // A witness decides a small box; a large one is split further, so
                    // that the falsified volume is where the witnesses are, not the
                    // box they were found in.
                    let deciding = small(lo, hi) || !budget_at_start;
                    let mut rng = box_rng(part.seed, first + k);
                    let last = !budget_at_start;
                    (last, judge.judge_box(lo, hi, deciding, last, &mut rng))
                })
                .collect();
            let mut new_leaves = Vec::new();
            for (k, ((lo, hi), (last, judged))) in chunk.iter().zip(judged).enumerate() {
                let budget_left = splits < splits_allowed;
                // Judged as if the budget lasted, and it ran out within the chunk.
                let judged = match judged {
                    Some(j) if j.verdict.is_none() && !budget_left && !last => {
                        judge.judge_box(lo, hi, true, true, &mut box_rng(part.seed, first + k))
                    }
                    j => j,
                };
                let Some(mut judged) = judged else {
                    dropped += 1;
                    outside.push((lo.clone(), hi.clone()));
                    continue;
                };
                let verdict = match judged.verdict {
                    Some(Verdict::Falsified) => {
                        witnesses.extend(judged.witness.take());
                        Verdict::Falsified
                    }
                    Some(v) => v,
                    None if budget_left => {
                        splits += 1;
                        let i = widest_side(lo, hi, width);
                        let mid = 0.5 * (lo[i] + hi[i]);
                        let (mut hi_left, mut lo_right) = (hi.clone(), lo.clone());
                        hi_left[i] = mid;
                        lo_right[i] = mid;
                        next.push((lo.clone(), hi_left));
                        next.push((lo_right, hi.clone()));
                        continue;
                    }
                    None => {
                        infeasible_witnesses.extend(judged.infeasible.take());
                        Verdict::Undecided
                    }
                };
                new_leaves.push(Leaf {
                    lower: lo.clone(),
                    upper: hi.clone(),
                    verdict,
                    bound: judged.bound,
                    margin: judged.margin,
                    safe_share: judged.layer_share,
                    no_control_seen: judged.no_control_seen,
                    layer_shares: judged.layer_shares,
                    losses: judged.losses,
                    rows_verified: judged.rows_verified,
                });
            }
            // The largest of each is the same in any order.
            let of_chunk = lipschitz.is_some().then(|| {
                new_leaves
                    .par_iter()
                    .filter(|leaf| leaf.verdict != Verdict::Cleared)
                    .map(|leaf| {
                        let x: Vec<Interval> = (0..n)
                            .map(|i| Interval::new(leaf.lower[i], leaf.upper[i]))
                            .collect();
                        mlp.gradient_bounds(&judge.features, &x)
                    })
                    .reduce(|| Some(vec![0.0; n]), largest_each)
            });
            lipschitz = largest_each(lipschitz, of_chunk.flatten());
            leaves.append(&mut new_leaves);
        }
        boxes += q;
        level = next;
    }
    Ok(CertifyPart {
        region_lower: Vec::new(),
        region_upper: Vec::new(),
        hold: held.map_or(0.0, |h| h.hold()),
        boxes,
        dropped_outside_union_set: dropped,
        seconds: start.elapsed().as_secs_f64(),
        leaves,
        outside,
        root_lower,
        root_upper,
        witnesses,
        infeasible_witnesses,
        lipschitz,
        barriers: Vec::new(),
        rate_bounded: false,
    })
}

/// Boxes judged in parallel before their fates are settled: enough for every core,
/// few enough that their verdicts stay small beside the generation.
const JUDGED_AT_ONCE: usize = 4096;

/// Box `ordinal`'s own draws (in breadth-first order within its part).
fn box_rng(seed: u64, ordinal: usize) -> Xoshiro256PlusPlus {
    Xoshiro256PlusPlus::seed_from_u64(seed ^ (ordinal as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// What judging one box needs, fixed for a part.
struct Judge<'a> {
    model: &'a Model,
    mlp: &'a Mlp,
    tape: &'a RowsTape,
    held: Option<&'a HeldStep>,
    /// The rows' gradients, for the mean-value form of their pieces over a box.
    gradients: &'a RowGradients,
    features: crate::nn::FeatureBounds,
    /// `U` as intervals (`None`: unbounded).
    u_box: Option<Vec<Interval>>,
    samples: usize,
    everywhere: bool,
}

/// One box, judged: `verdict` `None` when it is to be split (or, with no budget,
/// left undecided).
struct Judged {
    verdict: Option<Verdict>,
    bound: f64,
    margin: f64,
    /// The share of the states drawn that lie in `K` and in some barrier's layer.
    layer_share: f64,
    layer_shares: Vec<f64>,
    losses: Vec<Option<f64>>,
    rows_verified: Vec<bool>,
    no_control_seen: bool,
    witness: Option<Witness>,
    infeasible: Option<Witness>,
}

impl Judge<'_> {
    /// `None`: the box lies outside the union set `K` (dropped). Otherwise which
    /// barriers ask their row (the layers the box may meet), whether the network
    /// meets those rows over the box with the held-step margin, whether no control
    /// can, and a witness from the states drawn in it. `deciding`: a witness decides
    /// the box; `last`: the box will not be split (the budget is spent).
    fn judge_box(
        &self,
        lo: &[f64],
        hi: &[f64],
        deciding: bool,
        last: bool,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Option<Judged> {
        let model = self.model;
        let (n, m) = (model.system.n(), model.system.m());
        let w_box = &model.system.w_box;
        let x: Vec<Interval> = (0..n).map(|i| Interval::new(lo[i], hi[i])).collect();
        let mut enclosures = self.enclose(&x);
        let mut nan = enclosures.iter().any(RowEnclosure::may_be_nan);
        // Each piece also by its mean-value form about the box's centre.
        if !nan {
            let mid: Vec<f64> = (0..n).map(|i| 0.5 * (lo[i] + hi[i])).collect();
            let at_mid: Vec<Interval> = mid.iter().map(|c| Interval::point(*c)).collect();
            let centre = self.enclose(&at_mid);
            let mut gradient = [Interval::point(0.0); MAX_GRADIENTS];
            // The form's segments start at the centre, which must lie in the box (it
            // does unless `lo + hi` overflows).
            let inside = (0..n).all(|i| lo[i] <= mid[i] && mid[i] <= hi[i]);
            let offsets: Vec<Interval> = x.iter().zip(&at_mid).map(|(xi, c)| xi.sub(*c)).collect();
            for (b, e) in enclosures.iter_mut().enumerate() {
                if inside && self.gradients.over(b, &x, &mut gradient) {
                    e.tighten_centred(&centre[b], &offsets, &gradient);
                }
            }
        }
        // Only a number below zero drops a box (NaN proves nothing).
        if !nan
            && enclosures
                .iter()
                .any(|e| e.union_set_margin_upper(w_box) < 0.0)
        {
            return None;
        }
        let mut u = [Interval::point(0.0); MAX_INPUTS];
        let relaxation = self.mlp.output_relaxation(&self.features, &x, &mut u[..m]);
        nan |= u[..m].iter().any(Interval::is_nan);
        let losses = self.losses(&x, &enclosures, &u[..m], nan);
        let asked: Vec<usize> = (0..enclosures.len())
            .filter(|j| losses[*j].is_some())
            .collect();
        let barriers = enclosures.len();
        if asked.is_empty() {
            return Some(Judged {
                verdict: Some(Verdict::Cleared),
                bound: f64::INFINITY,
                margin: 0.0,
                layer_share: 0.0,
                layer_shares: vec![0.0; barriers],
                losses,
                rows_verified: vec![true; barriers],
                no_control_seen: false,
                witness: None,
                infeasible: None,
            });
        }
        // The rows the layers ask, at the network's control; with several inputs also
        // from one joint bound of `a . u`, the larger of the two.
        let rows: Vec<f64> = enclosures
            .iter()
            .enumerate()
            .map(|(j, e)| {
                let mut b = e.row_lower(&u[..m], w_box);
                if b.is_nan() || !e.structure_holds() {
                    return f64::NEG_INFINITY;
                }
                if let (Some(r), true, true) = (&relaxation, m > 1, losses[j].is_some()) {
                    let joint =
                        e.row_lower_given(self.mlp.linear_form_lower(r, &e.a[..m], &u[..m]), w_box);
                    if joint > b {
                        b = joint;
                    }
                }
                b
            })
            .collect();
        // Per asked row: the network's control is the row's best in `U` over the box.
        let best: Vec<bool> = enclosures
            .iter()
            .enumerate()
            .map(|(j, e)| {
                losses[j].is_some()
                    && !nan
                    && !e.may_be_nan()
                    && e.structure_holds()
                    && gives_best_control(e, &u[..m], model.system.u_box.as_ref())
            })
            .collect();
        // The held step's margin, only where each row holds or has the best control.
        let mut margins = vec![0.0; barriers];
        let candidate = asked.iter().all(|j| rows[*j] >= 0.0 || best[*j]);
        if let (Some(h), true) = (self.held, candidate) {
            h.margins(&x, &u[..m], &mut margins);
        }
        // Without its margin a row is not verified (its box is not either).
        let margins_known = self.held.is_none() || candidate;
        let mut rows_verified = vec![true; barriers];
        let mut bound = f64::INFINITY;
        for &j in &asked {
            let b = Interval::point(rows[j]).sub(Interval::point(margins[j])).lo;
            rows_verified[j] = !nan && margins_known && b >= 0.0;
            bound = bound.min(if nan { f64::NEG_INFINITY } else { b });
        }
        let margin = asked.iter().map(|j| margins[*j]).fold(0.0, f64::max);
        let asked_rows: Vec<RowEnclosure> = asked.iter().map(|j| enclosures[*j].clone()).collect();
        let proven_infeasible = !nan
            && bound < 0.0
            && no_control_meets_the_rows(&asked_rows, model.system.u_box.as_ref(), w_box, m);
        let best_control = !nan && candidate && asked.iter().all(|j| rows_verified[*j] || best[*j]);
        let drawn = self.draw(
            lo,
            hi,
            &losses,
            bound >= 0.0 || proven_infeasible || best_control,
            deciding,
            rng,
        );
        let verdict = if bound >= 0.0 {
            Some(Verdict::Verified)
        } else if proven_infeasible {
            Some(Verdict::ProvenInfeasible)
        } else if best_control && last {
            // It decides a box only once the budget is spent: until then the box is
            // refined into what is verified and what has no control.
            Some(Verdict::BestControl)
        } else if drawn.witness.is_some() && deciding {
            Some(Verdict::Falsified)
        } else {
            None
        };
        Some(Judged {
            verdict,
            bound,
            margin,
            layer_share: drawn.layer_share,
            layer_shares: drawn.layer_shares,
            losses,
            rows_verified,
            no_control_seen: drawn.no_control_seen,
            witness: drawn.witness,
            infeasible: drawn.infeasible,
        })
    }

    fn enclose(&self, x: &[Interval]) -> Vec<RowEnclosure> {
        let mut out = Vec::with_capacity(self.model.barriers.len());
        self.tape
            .enclose(&self.model.barriers, x, |_, e| out.push(e.clone()));
        out
    }

    /// Per barrier, `None` when the box is clear of its layer: from every state of
    /// the box, `min_W psi_1` is at least what `psi_1` can lose in one hold under any
    /// control in `U` (the network's bounds when `U` is unbounded), so `psi_1` stays
    /// `>= 0` over the hold whatever its row does. Otherwise `Some(loss)`: that bound
    /// of the loss (`0` for the continuous-time rows, infinite when the hold's
    /// enclosure does not close), and the barrier asks its row in the box.
    fn losses(
        &self,
        x: &[Interval],
        enclosures: &[RowEnclosure],
        network: &[Interval],
        nan: bool,
    ) -> Vec<Option<f64>> {
        let w_box = &self.model.system.w_box;
        if nan {
            return vec![Some(f64::INFINITY); enclosures.len()];
        }
        let u = self.u_box.as_deref().unwrap_or(network);
        // Over the states one hold can reach from the box.
        let reach = match self.held {
            None => None,
            Some(h) => match h.enclosure(x, u) {
                Some(e) => Some(self.enclose(&e)),
                None => return vec![Some(f64::INFINITY); enclosures.len()],
            },
        };
        enclosures
            .iter()
            .enumerate()
            .map(|(j, e)| {
                let least = e.psi_1(w_box).lo;
                let loss = match (&reach, self.held) {
                    (Some(r), Some(h)) => {
                        // The rate below needs the row's structure over the reach.
                        if r[j].may_be_nan() || !r[j].structure_holds() {
                            return Some(f64::INFINITY);
                        }
                        let rate = r[j].psi_1_rate_lower(u, w_box);
                        Interval::point(h.hold())
                            .mul(Interval::point((-rate).max(0.0)))
                            .hi
                    }
                    _ => 0.0,
                };
                let clear = !self.everywhere
                    && if loss == 0.0 {
                        least > 0.0
                    } else {
                        least >= loss
                    };
                // A NaN loss or bound clears nothing.
                (!clear).then_some(if loss.is_nan() { f64::INFINITY } else { loss })
            })
            .collect()
    }

    /// States drawn in the box (its centre first): the share in `K` and in some
    /// asked barrier's layer (`min_W psi_1 <= loss` there), and, unless the box is
    /// already decided, a witness: a state of a layer where the network's control
    /// violates that barrier's row although some control in `U` meets every row.
    fn draw(
        &self,
        lo: &[f64],
        hi: &[f64],
        losses: &[Option<f64>],
        decided: bool,
        deciding: bool,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Drawn {
        let model = self.model;
        let (n, m) = (model.system.n(), model.system.m());
        let w_box = &model.system.w_box;
        let u_box = model.system.u_box.as_ref();
        let mut counts = vec![0usize; losses.len()];
        let mut in_layers = 0usize;
        let mut no_control_seen = false;
        let mut witness = None;
        let mut infeasible = None;
        let mut minimum = vec![0.0; losses.len()];
        for k in 0..self.samples {
            let s: Vec<f64> = (0..n)
                .map(|i| {
                    if k == 0 {
                        0.5 * (lo[i] + hi[i])
                    } else if lo[i] < hi[i] {
                        rng.random_range(lo[i]..hi[i])
                    } else {
                        lo[i]
                    }
                })
                .collect();
            // NaN is outside K.
            let in_k = model.union_set_margin(&s);
            if in_k.is_nan() || in_k < 0.0 {
                continue;
            }
            model.for_each_row(&s, |j, row| minimum[j] = row.min_psi_1(w_box));
            let layer: Vec<bool> = losses
                .iter()
                .zip(&minimum)
                // A NaN value counts as in the layer.
                .map(|(loss, v)| loss.is_some_and(|l| self.everywhere || v.is_nan() || *v <= l))
                .collect();
            if !layer.iter().any(|b| *b) {
                continue;
            }
            in_layers += 1;
            for (c, b) in counts.iter_mut().zip(&layer) {
                *c += *b as usize;
            }
            if decided || (witness.is_some() && (no_control_seen || !deciding)) {
                continue;
            }
            let mut control = vec![0.0; m];
            self.mlp.forward(&s, &mut control);
            let rows = model.rows(&s, true);
            let violated = rows.rows().iter().enumerate().find_map(|(i, c)| {
                let au: f64 = (0..m).map(|j| c.a[j] * control[j]).sum();
                let value = au - c.b;
                (layer[i] && value < -1e-9 * (1.0 + c.b.abs())).then_some((i, value))
            });
            if let Some((i, row_value)) = violated {
                let feasible = admits_control(&rows, u_box, m);
                no_control_seen |= !feasible;
                if feasible && witness.is_some() {
                    continue;
                }
                let found = Witness {
                    state: s,
                    barrier: model.barriers[i].name.clone(),
                    row_value,
                    control,
                    safe_controls: (m == 1).then(|| safe_window(&rows, u_box)).flatten(),
                };
                if feasible {
                    witness = Some(found);
                } else if infeasible.is_none() {
                    infeasible = Some(found);
                }
            }
        }
        let total = self.samples.max(1) as f64;
        Drawn {
            layer_share: in_layers as f64 / total,
            layer_shares: counts.iter().map(|c| *c as f64 / total).collect(),
            no_control_seen,
            witness,
            infeasible,
        }
    }
}

/// Whether the control in the intervals `u` is the best in `U` for the row
/// `a(x) . u + d(x)` at every state of the box: each input at the bound of `U` its
/// coefficient points to (`a_k > 0`: at or above `U`'s upper end; `a_k < 0`: at or
/// below its lower end; `a_k = 0`: any). Then `a . u >= max_{v in U} a . v` there.
fn gives_best_control(e: &RowEnclosure, u: &[Interval], u_box: Option<&BoxSet>) -> bool {
    let Some(b) = u_box else {
        return false;
    };
    u.iter().enumerate().all(|(k, uk)| {
        let a = e.a[k];
        if a.lo > 0.0 {
            uk.lo >= b.upper[k]
        } else if a.hi < 0.0 {
            uk.hi <= b.lower[k]
        } else {
            a.lo == 0.0 && a.hi == 0.0
        }
    })
}

/// What the states drawn in a box showed.
struct Drawn {
    layer_share: f64,
    layer_shares: Vec<f64>,
    no_control_seen: bool,
    witness: Option<Witness>,
    infeasible: Option<Witness>,
}

/// Whether an interval bound proves that no `u` in `U` meets every robust row at any
/// state of the box, from the rows' enclosures `a(x) . u + d(x) >= 0`
/// (`d = Psi + min_W P - rate term`, [`RowEnclosure::drift`]):
/// - one row alone: `max_{u in U} a . u + d < 0` over the whole box;
/// - one input: every row whose `a` keeps one sign asks `u >= t(x)` (`a > 0`) or
///   `u <= t(x)` (`a < 0`) with `t = -d / a`; if the least lower threshold over the
///   box lies above the greatest upper one (or past `U`'s edge), no `u` is left at
///   any state.
pub fn no_control_meets_the_rows(
    enclosures: &[RowEnclosure],
    u_box: Option<&BoxSet>,
    w_box: &BoxSet,
    m: usize,
) -> bool {
    let u: Vec<Interval> = (0..m)
        .map(|j| match u_box {
            Some(b) => Interval::new(b.lower[j], b.upper[j]),
            None => Interval::ENTIRE,
        })
        .collect();
    let (mut need_above, mut need_below) = (u[0].lo, u[0].hi);
    for e in enclosures {
        let d = e.drift(w_box);
        let mut reach = Interval::point(d.hi);
        for j in 0..m {
            reach = reach.add(e.a[j].mul(u[j]));
        }
        if reach.hi < 0.0 {
            return true;
        }
        if m == 1 {
            let t = d.neg().div(e.a[0]);
            if e.a[0].lo > 0.0 {
                need_above = need_above.max(t.lo);
            } else if e.a[0].hi < 0.0 {
                need_below = need_below.min(t.hi);
            }
        }
    }
    m == 1 && need_above > need_below
}
