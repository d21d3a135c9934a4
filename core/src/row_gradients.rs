//! The rows' pieces differentiated once more: the gradients of `a`, `Psi`, `c`, `Q` and
//! `LM h` over a box of states, symbolically from the same graph as
//! [`crate::barrier::RowsTape`], evaluated in [`Interval`]s. Two bounds integrate them
//! along a segment of states:
//! - the held step's margin ([`crate::held_step`]): the row's rate along the flow;
//! - the mean-value form of each piece over a box
//!   ([`crate::barrier::RowEnclosure::tighten_centred`]).
//!
//! Both need each piece continuous where its gradient is finite. `atan2` jumps across
//! its branch cut while its symbolic derivative does not, so a barrier whose pieces
//! are computed from an `atan2` has no gradients here (its held rows verify nothing).

use crate::barrier::{RowsGraph, RowsTape};
use crate::expr::Func2;
use crate::interval::Interval;
use crate::limits::*;
use crate::symbolic::{Graph, Node, NodeId, SymbolicError, Tape};
use std::ops::Range;

/// Most values [`RowGradients::over`] writes: every piece by every axis.
pub const MAX_GRADIENTS: usize =
    MAX_STATES * (MAX_INPUTS + 1 + 2 * MAX_DISTURBANCES + MAX_DISTURBANCES * MAX_DISTURBANCES);

/// Whether the value of `id` may jump where its symbolic derivative is finite: it is
/// computed from an `atan2` (its branch cut).
pub fn may_jump(graph: &Graph, id: NodeId) -> bool {
    graph.reaches(id, |node| matches!(node, Node::Call2(Func2::Atan2, ..)))
}

/// One barrier's tapes, each over a range of state axes.
type AxisTapes = Vec<(Tape, Range<usize>)>;

/// Per barrier, tapes over ranges of state axes, each writing, axis by axis, the
/// derivatives of the pieces in order; `None` for a barrier whose pieces may jump.
#[derive(Clone, Debug)]
pub struct RowGradients {
    m: usize,
    l: usize,
    tapes: Vec<Option<AxisTapes>>,
}

/// The pieces of a row whose gradients are taken: `a` (m), `Psi`, `c` (l), `Q` (l x l),
/// `LM h` (l), as offsets into one barrier's outputs of [`RowsGraph`].
fn pieces(m: usize, l: usize) -> Vec<usize> {
    let lm_h = 2;
    let a = 2 + l + m;
    let psi = a + m;
    let c = psi + 1;
    let q = c + l;
    let mut p: Vec<usize> = (a..a + m).collect();
    p.push(psi);
    p.extend(c..c + l);
    p.extend(q..q + l * l);
    p.extend(lm_h..lm_h + l);
    p
}

impl RowGradients {
    /// From the rows' graph of `barriers` barriers over `n` states, `m` inputs and `l`
    /// disturbance channels.
    pub fn new(
        rows: &mut RowsGraph,
        barriers: usize,
        n: usize,
        m: usize,
        l: usize,
    ) -> std::result::Result<RowGradients, SymbolicError> {
        let per = RowsTape::per_barrier(m, l);
        let wanted = pieces(m, l);
        let mut tapes = Vec::with_capacity(barriers);
        for b in 0..barriers {
            if wanted
                .iter()
                .any(|p| may_jump(&rows.graph, rows.outputs[b * per + p]))
            {
                tapes.push(None);
                continue;
            }
            let of = |axes: Range<usize>, rows: &mut RowsGraph| {
                let mut out = Vec::new();
                for i in axes.clone() {
                    for p in &wanted {
                        out.push(rows.graph.derivative(rows.outputs[b * per + p], i)?);
                    }
                }
                Ok::<_, SymbolicError>((rows.graph.tape(&out), axes))
            };
            // One tape for all axes; one per axis when that does not fit.
            let (whole, axes) = of(0..n, rows)?;
            let barrier = match whole {
                Ok(t) => vec![(t, axes)],
                Err(SymbolicError::TooLarge(_)) => (0..n)
                    .map(|i| {
                        let (t, axes) = of(i..i + 1, rows)?;
                        Ok((t?, axes))
                    })
                    .collect::<std::result::Result<_, SymbolicError>>()?,
                Err(e) => return Err(e),
            };
            tapes.push(Some(barrier));
        }
        Ok(RowGradients { m, l, tapes })
    }

    /// Values per axis: `a` (m), `Psi`, `c` (l), `Q` (l x l), `LM h` (l).
    pub fn per_axis(&self) -> usize {
        let (m, l) = (self.m, self.l);
        m + 1 + l + l * l + l
    }

    /// The gradients of barrier `b`'s pieces over the box `x`, axis-major
    /// (`out[i * per_axis + p]`: piece `p` differentiated by `x_i`); `false` (and
    /// `out` untouched) when the barrier has none.
    pub fn over(&self, b: usize, x: &[Interval], out: &mut [Interval]) -> bool {
        let Some(tapes) = &self.tapes[b] else {
            return false;
        };
        let per_axis = self.per_axis();
        for (tape, axes) in tapes {
            tape.with_outputs(x, |d| {
                for (slot, i) in axes.clone().enumerate() {
                    for p in 0..per_axis {
                        out[i * per_axis + p] = d.get(slot * per_axis + p);
                    }
                }
            });
        }
        true
    }
}
