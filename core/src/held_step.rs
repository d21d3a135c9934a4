//! The held control. The controller samples the state every `hold` seconds and
//! holds its control until the next sample, while the robust rows are continuous-time
//! conditions: a row met at the sample can fail later in the step. This module bounds
//! how much it can fail (a sampled-data margin, as in Breeden, Garg and Panagou,
//! "Control barrier functions in sampled-data systems", IEEE L-CSS 2021):
//!
//! - an a-priori enclosure `E` of every state the system passes through during one
//!   hold from a box `B`, with the held control in `U_B` and any `w` in `W`: the box
//!   `E` with `B + [0, hold] F(E) ⊆ E`, `F(E) = f(E) + g(E) U_B + M W`, which holds
//!   the solution by the Picard-Lindelöf argument (Lohner 1987; Nedialkov, Jackson
//!   and Corliss 1999, "Validated solutions of initial value problems", section 3);
//! - the margin `hold * max(0, -inf dr/dt) + hold * sum_k L_k sup |d LM_k h / dt|`,
//!   with `dr/dt = sum_i (d r / d x_i) x_i'` enclosed over `E`, every `u` in `U_B`
//!   and `w` in `W` (signed: a row that rises along the flow loses nothing). The
//!   robust row is a minimum over `w` of such `r`, less the rate term
//!   (`sum_k L_k |L_{M_k} h|`), so along the step it stays within the margin of its
//!   value at the sample.
//!
//! A row whose lower bound over `B` is at least its margin therefore holds at every
//! state of the step (docs/math.md derives it). The gradients are the rows' pieces
//! differentiated once more, symbolically, from the same graph as [`RowsTape`]; every
//! number is an [`Interval`] rounded outward.
//!
//! [`RowsTape`]: crate::barrier::RowsTape

use crate::barrier::{Barrier, RowsGraph};
use crate::interval::Interval;
use crate::limits::*;
use crate::row_gradients::{RowGradients, MAX_GRADIENTS};
use crate::symbolic::{NodeId, Scalar, SymbolicError, Tape};
use crate::system::{BoxSet, System};

/// Gradients of the rows' pieces and the vector field, compiled for one system and
/// its barriers, with the hold they are used at.
#[derive(Clone, Debug)]
pub struct HeldStep {
    hold: f64,
    n: usize,
    m: usize,
    l: usize,
    /// `f` (n), then `g` row-major (n x m).
    dynamics: Tape,
    gradients: RowGradients,
    relative_degree: Vec<usize>,
    disturbance_matrix: [[f64; MAX_DISTURBANCES]; MAX_STATES],
    w_box: BoxSet,
    rate_bound: [f64; MAX_DISTURBANCES],
}

impl HeldStep {
    /// `hold`: seconds between samples (`> 0`).
    pub fn new(
        system: &System,
        barriers: &[Barrier],
        hold: f64,
    ) -> std::result::Result<HeldStep, SymbolicError> {
        let (n, m, l) = (system.n(), system.m(), system.l());
        let mut rows = RowsGraph::new(system, barriers)?;
        let mut field: Vec<NodeId> = rows.f.clone();
        for i in 0..n {
            for j in 0..m {
                field.push(rows.gain[j][i]);
            }
        }
        let dynamics = rows.graph.tape(&field)?;
        let gradients = RowGradients::new(&mut rows, barriers.len(), n, m, l)?;
        Ok(HeldStep {
            hold,
            n,
            m,
            l,
            dynamics,
            gradients,
            relative_degree: barriers.iter().map(|b| b.relative_degree).collect(),
            disturbance_matrix: system.disturbance_matrix,
            w_box: system.w_box.clone(),
            rate_bound: system.rate_bound,
        })
    }

    pub fn hold(&self) -> f64 {
        self.hold
    }

    fn w(&self) -> Vec<Interval> {
        (0..self.l)
            .map(|k| Interval::new(self.w_box.lower[k], self.w_box.upper[k]))
            .collect()
    }

    /// `f(x) + g(x) u + M w` over the box `x`, the controls `u` and every `w` in `W`.
    fn velocity(&self, x: &[Interval], u: &[Interval], w: &[Interval]) -> Vec<Interval> {
        let (n, m) = (self.n, self.m);
        self.dynamics.with_outputs(x, |out| {
            (0..n)
                .map(|i| {
                    let mut v = out.get(i);
                    for j in 0..m {
                        v = v.add(out.get(n + i * m + j).mul(u[j]));
                    }
                    for (k, wk) in w.iter().enumerate() {
                        v = v.add(Interval::point(self.disturbance_matrix[i][k]).mul(*wk));
                    }
                    v
                })
                .collect()
        })
    }

    /// A box holding every state of the system during one hold from a state in `x`,
    /// with a control in `u` held and any `w(t)` in `W`; `None` when the iteration
    /// does not close (a hold too long for the box's dynamics).
    pub fn enclosure(&self, x: &[Interval], u: &[Interval]) -> Option<Vec<Interval>> {
        let w = self.w();
        let step = Interval::new(0.0, self.hold);
        let mut e: Vec<Interval> = x.to_vec();
        for attempt in 0..12 {
            let v = self.velocity(&e, u, &w);
            let reach: Vec<Interval> = x
                .iter()
                .zip(&v)
                .map(|(xi, vi)| xi.add(step.mul(*vi)))
                .collect();
            if attempt > 0
                && reach
                    .iter()
                    .zip(&e)
                    .all(|(r, ei)| ei.lo <= r.lo && r.hi <= ei.hi)
            {
                return Some(e);
            }
            // The next guess: the reach widened beyond the box by a tenth of its growth,
            // so that a slowly varying field closes on the next attempt.
            e = reach
                .iter()
                .zip(x)
                .map(|(r, xi)| {
                    let grow = 0.1 * (r.width() - xi.width()) + 1e-12 * (1.0 + r.mag());
                    r.widen(grow)
                })
                .collect();
            if e.iter().any(|ei| !(ei.lo.is_finite() && ei.hi.is_finite())) {
                return None;
            }
        }
        None
    }

    /// The rows' gradients the margin is taken from.
    pub fn gradients(&self) -> &RowGradients {
        &self.gradients
    }

    /// Each barrier's margin (into `out`): how far below its value at the sample the
    /// robust row can fall during the hold, from a state in `x` with a control in `u`.
    /// Infinite when the enclosure does not close.
    pub fn margins(&self, x: &[Interval], u: &[Interval], out: &mut [f64]) {
        let Some(e) = self.enclosure(x, u) else {
            out.iter_mut().for_each(|o| *o = f64::INFINITY);
            return;
        };
        let (m, l) = (self.m, self.l);
        let w = self.w();
        let velocity = self.velocity(&e, u, &w);
        let per_axis = self.gradients.per_axis();
        let mut d = [Interval::point(0.0); MAX_GRADIENTS];
        for b in 0..out.len() {
            if !self.gradients.over(b, &e, &mut d) {
                out[b] = f64::INFINITY;
                continue;
            }
            // `d r / dt` along the flow (signed: only a fall costs margin), and
            // `d LM_k h / dt` for the rate term.
            let mut rate = Interval::point(0.0);
            let mut lm_rate = [Interval::point(0.0); MAX_DISTURBANCES];
            for (i, v) in velocity.iter().enumerate() {
                let at = |p: usize| d[i * per_axis + p];
                let mut g = at(m);
                for j in 0..m {
                    g = g.add(at(j).mul(u[j]));
                }
                for k in 0..l {
                    g = g.add(at(m + 1 + k).mul(w[k]));
                    for q in 0..l {
                        let ww = if k == q { w[k].powi(2) } else { w[k].mul(w[q]) };
                        g = g.add(at(m + 1 + l + k * l + q).mul(ww));
                    }
                }
                rate = rate.add(g.mul(*v));
                for (k, r) in lm_rate[..l].iter_mut().enumerate() {
                    *r = r.add(at(m + 1 + l + l * l + k).mul(*v));
                }
            }
            // NaN anywhere proves nothing (and `f64::max` would hide it).
            if rate.is_nan() || lm_rate[..l].iter().any(Interval::is_nan) {
                out[b] = f64::INFINITY;
                continue;
            }
            let mut fall = Interval::point((-rate.lo).max(0.0));
            if self.relative_degree[b] == 2 {
                for (k, r) in lm_rate[..l].iter().enumerate() {
                    let lk = Interval::point(self.rate_bound[k]);
                    fall = fall.add(lk.mul(Interval::point(r.mag())));
                }
            }
            let margin = fall.mul(Interval::point(self.hold)).hi;
            out[b] = if margin.is_nan() {
                f64::INFINITY
            } else {
                margin
            };
        }
    }
}
