//! The robust rows over a box, on the checker's arithmetic: the rows' pieces are the
//! scenario's expressions (the graph the scenario loader derives, `RowsGraph`), run
//! by the interpreter over [`Enclosure`]s. From them, per barrier: the row's lower
//! bound at a range of controls, `psi_1`, the union set's margin, and the held
//! step's enclosure, margin and loss (docs/math.md, "The held control").

use crate::enclosure::Enclosure;
use cbfd_core::barrier::{RowsGraph, RowsTape};
use cbfd_core::model::Model;
use cbfd_core::row_gradients::may_jump;
use cbfd_core::symbolic::{NodeId, SymbolicError, Tape};

/// One barrier's pieces over a box, in the order of [`RowsTape::per_barrier`].
#[derive(Clone, Debug)]
pub struct Pieces {
    pub h: Enclosure,
    pub lf_h: Enclosure,
    pub lm_h: Vec<Enclosure>,
    pub lg_h: Vec<Enclosure>,
    pub a: Vec<Enclosure>,
    pub psi: Enclosure,
    pub c: Vec<Enclosure>,
    /// `l x l`, row-major.
    pub q: Vec<Enclosure>,
    /// `m x l`, input-major.
    pub coupling: Vec<Enclosure>,
}

impl Pieces {
    fn read(v: &[Enclosure], m: usize, l: usize) -> Pieces {
        let mut at = 0;
        let mut take = |k: usize| {
            at += k;
            v[at - k..at].to_vec()
        };
        let (h, lf_h) = (take(1)[0], take(1)[0]);
        let (lm_h, lg_h, a) = (take(l), take(m), take(m));
        let psi = take(1)[0];
        let (c, q, coupling) = (take(l), take(l * l), take(m * l));
        Pieces {
            h,
            lf_h,
            lm_h,
            lg_h,
            a,
            psi,
            c,
            q,
            coupling,
        }
    }

    pub fn may_be_nan(&self) -> bool {
        [self.h, self.lf_h, self.psi]
            .iter()
            .chain(&self.lm_h)
            .chain(&self.lg_h)
            .chain(&self.a)
            .chain(&self.c)
            .chain(&self.q)
            .chain(&self.coupling)
            .any(|e| e.nan)
    }
}

/// A row's pieces over an enclosure of states, and the terms of one barrier.
pub struct Rows<'a> {
    model: &'a Model,
    pieces: Tape,
    /// `f` (n), then `g` row-major (n x m).
    field: Tape,
    /// Per barrier: the derivatives along each state (axis-major) of `a` (m), `Psi`,
    /// `c` (l), `Q` (l x l), `LM h` (l); `None` where a piece is computed from an
    /// `atan2`, which jumps across its branch cut while its derivative does not.
    gradients: Vec<Option<Vec<Tape>>>,
    w: Vec<Enclosure>,
}

impl<'a> Rows<'a> {
    pub fn new(model: &'a Model) -> Result<Rows<'a>, SymbolicError> {
        let sys = &model.system;
        let (n, m, l) = (sys.n(), sys.m(), sys.l());
        let mut rows = RowsGraph::new(sys, &model.barriers)?;
        let pieces = rows.graph.tape(&rows.outputs)?;
        let mut field_nodes: Vec<NodeId> = rows.f.clone();
        for i in 0..n {
            for j in 0..m {
                field_nodes.push(rows.gain[j][i]);
            }
        }
        let field = rows.graph.tape(&field_nodes)?;
        let per = RowsTape::per_barrier(m, l);
        let (a_at, psi_at) = (2 + l + m, 2 + l + 2 * m);
        let mut wanted: Vec<usize> = (a_at..a_at + m).collect();
        wanted.extend(psi_at..psi_at + 1 + l + l * l);
        wanted.extend(2..2 + l);
        let mut gradients = Vec::new();
        for b in 0..model.barriers.len() {
            if wanted
                .iter()
                .any(|p| may_jump(&rows.graph, rows.outputs[b * per + p]))
            {
                gradients.push(None);
                continue;
            }
            // One tape per axis: each stays within the tape's size limit.
            let mut axes = Vec::new();
            for i in 0..n {
                let mut d = Vec::new();
                for p in &wanted {
                    d.push(rows.graph.derivative(rows.outputs[b * per + p], i)?);
                }
                axes.push(rows.graph.tape(&d)?);
            }
            gradients.push(Some(axes));
        }
        let w = (0..l)
            .map(|k| Enclosure::new(sys.w_box.lower[k], sys.w_box.upper[k]))
            .collect();
        Ok(Rows {
            model,
            pieces,
            field,
            gradients,
            w,
        })
    }

    fn dims(&self) -> (usize, usize, usize) {
        let s = &self.model.system;
        (s.n(), s.m(), s.l())
    }

    /// Every barrier's pieces over the states `x`.
    pub fn pieces(&self, x: &[Enclosure]) -> Vec<Pieces> {
        let (_, m, l) = self.dims();
        let mut out = vec![Enclosure::point(0.0); self.pieces.outputs()];
        self.pieces.eval(x, &mut out);
        let per = RowsTape::per_barrier(m, l);
        out.chunks(per).map(|c| Pieces::read(c, m, l)).collect()
    }

    /// Every barrier's pieces over the box `x`, with `a`, `Psi`, `c`, `Q` and `LM h`
    /// also by their mean-value forms about the box's centre `mid`,
    /// `p(mid) + sum_i (dp/dx_i)(x) (x_i - mid_i)`, each met with its own enclosure
    /// (docs/certify.md, "How the bounds are sound").
    pub fn pieces_centred(&self, x: &[Enclosure]) -> Vec<Pieces> {
        let (n, m, l) = self.dims();
        let mut pieces = self.pieces(x);
        let mid: Vec<f64> = x.iter().map(|e| 0.5 * (e.lo + e.hi)).collect();
        if mid.iter().zip(x).any(|(c, e)| !(e.lo <= *c && *c <= e.hi)) {
            return pieces;
        }
        let at_mid: Vec<Enclosure> = mid.iter().map(|c| Enclosure::point(*c)).collect();
        let centre = self.pieces(&at_mid);
        let offsets: Vec<Enclosure> = x.iter().zip(&at_mid).map(|(e, c)| e.minus(*c)).collect();
        let meet = |own: Enclosure, form: Enclosure| {
            if own.nan || form.nan || own.lo.max(form.lo) > own.hi.min(form.hi) {
                own
            } else {
                Enclosure::new(own.lo.max(form.lo), own.hi.min(form.hi))
            }
        };
        for (b, p) in pieces.iter_mut().enumerate() {
            let Some(axes) = &self.gradients[b] else {
                continue;
            };
            let d: Vec<Vec<Enclosure>> = axes
                .iter()
                .map(|t| {
                    let mut d = vec![Enclosure::point(0.0); t.outputs()];
                    t.eval(x, &mut d);
                    d
                })
                .collect();
            let form =
                |k: usize, at: Enclosure| (0..n).fold(at, |v, i| v.plus(d[i][k].times(offsets[i])));
            let c = &centre[b];
            for j in 0..m {
                p.a[j] = meet(p.a[j], form(j, c.a[j]));
            }
            p.psi = meet(p.psi, form(m, c.psi));
            for k in 0..l {
                p.c[k] = meet(p.c[k], form(m + 1 + k, c.c[k]));
            }
            for kq in 0..l * l {
                p.q[kq] = meet(p.q[kq], form(m + 1 + l + kq, c.q[kq]));
            }
            for k in 0..l {
                p.lm_h[k] = meet(p.lm_h[k], form(m + 1 + l + l * l + k, c.lm_h[k]));
            }
        }
        pieces
    }

    fn relative_degree(&self, b: usize) -> usize {
        self.model.barriers[b].relative_degree
    }

    /// `psi_1` over the box and `W` (`h` for relative degree 1).
    pub fn psi_1(&self, b: usize, p: &Pieces) -> Enclosure {
        if self.relative_degree(b) != 2 {
            return p.h;
        }
        let k1 = Enclosure::point(self.model.barriers[b].gains[0]);
        let mut v = p.lf_h.plus(k1.times(p.h));
        for (lm, w) in p.lm_h.iter().zip(&self.w) {
            v = v.plus(lm.times(*w));
        }
        v
    }

    /// Relative degree 2 asks that the input reach neither `psi_1` nor the product
    /// with `w`: `Lg h` and `L_g L_M h` exactly zero over the box.
    pub fn structure_holds(&self, b: usize, p: &Pieces) -> bool {
        self.relative_degree(b) != 2 || p.lg_h.iter().chain(&p.coupling).all(Enclosure::is_zero)
    }

    /// `P(x, w) - sum_k L_k |L_{M_k} h|` over the box and `W`.
    fn disturbance(&self, b: usize, p: &Pieces) -> Enclosure {
        self.disturbance_at(b, p, &self.w)
    }

    /// `P(x, w) - sum_k L_k |L_{M_k} h|` over the box and the disturbances `w`.
    fn disturbance_at(&self, b: usize, p: &Pieces, w: &[Enclosure]) -> Enclosure {
        let l = w.len();
        let mut v = Enclosure::point(0.0);
        for k in 0..l {
            v = v.plus(p.c[k].times(w[k]));
            for q in 0..l {
                let ww = if k == q {
                    w[k].power(2)
                } else {
                    w[k].times(w[q])
                };
                v = v.plus(p.q[k * l + q].times(ww));
            }
        }
        if self.relative_degree(b) == 2 {
            let rate = &self.model.system.rate_bound;
            for k in 0..l {
                v = v.minus(p.lm_h[k].abs().times(Enclosure::point(rate[k])));
            }
        }
        v
    }

    /// The row `a . u + Psi + min_W P - rate term` over the box, at controls in `u`.
    pub fn row(&self, b: usize, p: &Pieces, u: &[Enclosure]) -> Enclosure {
        let mut v = p.psi.plus(self.disturbance(b, p));
        for (a, u) in p.a.iter().zip(u) {
            v = v.plus(a.times(*u));
        }
        v
    }

    /// `Psi + min_W P - rate term` over the box: the lower end from `P` over all of
    /// `W`, the upper from `min_W P <= P(x, w0)` at the least of `W`'s vertices and
    /// centre.
    pub fn drift(&self, b: usize, p: &Pieces) -> Enclosure {
        let l = self.w.len();
        let lower = p.psi.plus(self.disturbance(b, p)).lo;
        let mut least = f64::INFINITY;
        // Vertex `v` takes `w_k` at its low or high end by bit `k`; `2^l` is the centre.
        for v in 0..=(1usize << l) {
            let w: Vec<Enclosure> = (0..l)
                .map(|k| {
                    let (lo, hi) = (self.w[k].lo, self.w[k].hi);
                    // (any point of `W` serves: the rounded centre lies in it)
                    Enclosure::point(if v == 1 << l {
                        0.5 * (lo + hi)
                    } else if v >> k & 1 == 1 {
                        hi
                    } else {
                        lo
                    })
                })
                .collect();
            least = least.min(self.disturbance_at(b, p, &w).hi);
        }
        let upper = p.psi.plus(Enclosure::point(least)).hi;
        if lower.is_nan() || upper.is_nan() || p.may_be_nan() {
            return Enclosure::new(f64::NAN, 0.0);
        }
        Enclosure::new(lower, upper.max(lower))
    }

    /// `x' = f + g u + M w` over the states `x`, controls `u` and `W`.
    fn velocity(&self, x: &[Enclosure], u: &[Enclosure]) -> Vec<Enclosure> {
        let (n, m, _) = self.dims();
        let mut out = vec![Enclosure::point(0.0); n + n * m];
        self.field.eval(x, &mut out);
        let dm = &self.model.system.disturbance_matrix;
        (0..n)
            .map(|i| {
                let mut v = out[i];
                for j in 0..m {
                    v = v.plus(out[n + i * m + j].times(u[j]));
                }
                for (k, w) in self.w.iter().enumerate() {
                    v = v.plus(Enclosure::point(dm[i][k]).times(*w));
                }
                v
            })
            .collect()
    }

    /// A box that holds every state of one hold from `x` with a control in `u` held
    /// and any `w(t)` in `W`: `E` with `x + [0, hold] F(E) ⊆ E` (Picard-Lindelöf).
    /// Each guess is the last one's reach inflated by a tenth of what the hold adds
    /// to the box (an epsilon-inflation, Lohner 1987) until one closes.
    pub fn held_states(
        &self,
        x: &[Enclosure],
        u: &[Enclosure],
        hold: f64,
    ) -> Option<Vec<Enclosure>> {
        let step = Enclosure::new(0.0, hold);
        let reach = |e: &[Enclosure]| -> Vec<Enclosure> {
            let v = self.velocity(e, u);
            x.iter()
                .zip(&v)
                .map(|(xi, vi)| xi.plus(step.times(*vi)))
                .collect()
        };
        let mut guess = reach(x);
        for _ in 0..16 {
            let r = reach(&guess);
            if r.iter()
                .any(|e| e.nan || !e.lo.is_finite() || !e.hi.is_finite())
            {
                return None;
            }
            if r.iter()
                .zip(&guess)
                .all(|(r, g)| g.lo <= r.lo && r.hi <= g.hi)
            {
                return Some(guess);
            }
            guess = r
                .iter()
                .zip(x)
                .map(|(r, xi)| {
                    let grow = 0.1 * ((r.hi - r.lo) - (xi.hi - xi.lo)) + 1e-12 * (1.0 + r.mag());
                    Enclosure::new(r.lo - grow, r.hi + grow)
                })
                .collect();
        }
        None
    }

    /// How far barrier `b`'s row can fall during one hold from a state of `x` with a
    /// control in `u`, over the held states `e`: `hold (max(0, -D) + sum_k L_k D_k)`,
    /// `D` the least rate of the row along the flow (`sum_i (d row / d x_i) x_i'`,
    /// signed), `D_k` the largest `|d LM_k h / dt|`. Infinite when unbounded or when
    /// the barrier has no gradients.
    pub fn margin(&self, b: usize, e: &[Enclosure], u: &[Enclosure], hold: f64) -> f64 {
        let (n, m, l) = self.dims();
        let Some(axes) = &self.gradients[b] else {
            return f64::INFINITY;
        };
        let velocity = self.velocity(e, u);
        let rate_bound = &self.model.system.rate_bound;
        let mut rate = Enclosure::point(0.0);
        let mut lm_rate = vec![Enclosure::point(0.0); l];
        for i in 0..n {
            let tape = &axes[i];
            let mut d = vec![Enclosure::point(0.0); tape.outputs()];
            tape.eval(e, &mut d);
            let mut g = d[m];
            for j in 0..m {
                g = g.plus(d[j].times(u[j]));
            }
            for k in 0..l {
                g = g.plus(d[m + 1 + k].times(self.w[k]));
                for q in 0..l {
                    let ww = if k == q {
                        self.w[k].power(2)
                    } else {
                        self.w[k].times(self.w[q])
                    };
                    g = g.plus(d[m + 1 + l + k * l + q].times(ww));
                }
            }
            rate = rate.plus(g.times(velocity[i]));
            for (k, r) in lm_rate.iter_mut().enumerate() {
                *r = r.plus(d[m + 1 + l + l * l + k].times(velocity[i]));
            }
        }
        if rate.nan || rate.lo.is_nan() || lm_rate.iter().any(|r| r.nan) {
            return f64::INFINITY;
        }
        let mut fall = Enclosure::point(if rate.lo < 0.0 { -rate.lo } else { 0.0 });
        if self.relative_degree(b) == 2 {
            for (k, r) in lm_rate.iter().enumerate() {
                fall = fall.plus(Enclosure::point(rate_bound[k]).times(Enclosure::point(r.mag())));
            }
        }
        let margin = fall.times(Enclosure::point(hold));
        if margin.nan || margin.hi.is_nan() {
            f64::INFINITY
        } else {
            margin.hi
        }
    }

    /// Whether barrier `b` is clear over the box (its row not needed there): `psi_1`'s
    /// least value over the box and `W` is at least what `psi_1` can lose in one hold
    /// under any control in `u_any`, bounded over the held states `reach` (positive
    /// when there is no hold).
    pub fn clear(
        &self,
        b: usize,
        p: &Pieces,
        reach: Option<&[Pieces]>,
        u_any: &[Enclosure],
        hold: f64,
    ) -> bool {
        let least = self.psi_1(b, p);
        if least.nan || p.may_be_nan() {
            return false;
        }
        let Some(reach) = reach else {
            return hold == 0.0 && least.lo > 0.0;
        };
        let r = &reach[b];
        if r.may_be_nan() || !self.structure_holds(b, r) {
            return false;
        }
        // d psi_1/dt = psi_2 - alpha_2(psi_1) >= its lower bound over the reach.
        let last_gain =
            self.model.barriers[b].gains[if self.relative_degree(b) == 2 { 1 } else { 0 }];
        let rate = self
            .row(b, r, u_any)
            .minus(Enclosure::point(last_gain).times(self.psi_1(b, r)));
        if rate.nan {
            return false;
        }
        let loss = Enclosure::point(hold).times(Enclosure::point((-rate.lo).max(0.0)));
        if loss.hi == 0.0 {
            least.lo > 0.0
        } else {
            least.lo >= loss.hi
        }
    }

    /// Whether the box lies outside the union set `K` by barrier `b`: `h < 0`, or
    /// `max_W psi_1 < 0`, everywhere in it.
    pub fn outside(&self, b: usize, p: &Pieces) -> bool {
        if p.h.nan {
            return false;
        }
        let mut upper = p.h.hi;
        if self.relative_degree(b) == 2 {
            let psi_1 = self.psi_1(b, p);
            if psi_1.nan {
                return false;
            }
            upper = upper.min(psi_1.hi);
        }
        upper < 0.0
    }
}
